"""CG iterations of the implicit step under several preconditioners (CPU, scipy), to choose the GPU's.

The generated trunk (preset "softrobots" or "paper") starts at its static equilibrium, cable 0 pulls
with `--tension` N for 40 steps and is released for 20 (dt = 0.01 s). At a few steps the step
matrix A and right-hand side b are taken from the simulation and A x = b is solved by scipy's CG
to a relative residual of 1e-6 with:
- Jacobi (diagonal of A);
- the step-0 inverse (a lagged factorisation that is never refreshed);
- the rest-shape inverse A_0^{-1};
- the rotated rest-shape inverse R A_0^{-1} R^T, R one rotation per node (the polar factor of the
  volume-weighted sum of the rotations of its tetrahedra), computed here in numpy, independently
  of warpsoft.solvers.preconditioners, which implements it on the device;
- two-level (on the device: warpsoft.solvers.experimental.RotatedTwoLevel; for batches, whose dense product
  costs 2 n^2 flops per robot and iteration): block Jacobi of A plus a rotated coarse correction on the k lowest
  eigenvectors V of A_0, M = D^{-1} + R V Lambda^{-1} V^T R^T, 4 n k + 15 n flops per iteration.

    python scripts/bench_preconditioner.py [--preset softrobots] [--tension 2.0]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp

import warpsoft as ws

from _common import cg_iterations, generated_trunk, nodal_rotations


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="softrobots")
    ap.add_argument("--tension", type=float, default=2.0)
    ap.add_argument("--coarse", type=int, nargs="*", default=[64, 256],
                    help="coarse-space sizes k of the two-level preconditioner")
    a = ap.parse_args(argv)
    robot = generated_trunk(a.preset)
    eq = robot.equilibrium()
    h = 0.01
    sim = ws.Simulator(robot, dt=h, linear_solver="scipy-direct", initial_positions=eq.positions)
    s, m = sim.solver, sim.model
    s.assemble(m.X, sim.state.v, m.X, sim.control.tensions, h, first=True)
    A_rest = s.step_matrix().toarray()
    A_rest_inv = np.linalg.inv(A_rest)
    lam, vec = np.linalg.eigh(A_rest)  # ascending: the soft modes first
    u = np.zeros(robot.num_cables)
    u[0] = a.tension
    lagged = None
    print(f"# {time.strftime('%Y-%m-%d')}, generated trunk '{a.preset}' ({robot.num_nodes} nodes), cable 0 at "
          f"{a.tension} N for 40 steps then released, dt = {h} s, CG to 1e-6")
    n = A_rest.shape[0]
    print("| step | max nodal rotation [deg] | Jacobi | step-0 inverse | rest inverse | rotated rest inverse | "
          + " | ".join(f"two-level k={k}" for k in a.coarse) + " |")
    print("| --- | --- | --- | --- | --- | --- |" + " --- |" * len(a.coarse))
    print(f"| flops per iteration (n = {n}) | | {n} | {2 * n * n} | {2 * n * n} | {2 * n * n + 10 * n} | "
          + " | ".join(str(4 * n * k + 15 * n) for k in a.coarse) + " |")
    for i in range(60):
        sim.step(u if i < 40 else np.zeros_like(u))
        if i not in (0, 10, 20, 39, 45, 59):
            continue
        A = s.step_matrix().tocsr()
        b = s.rhs.numpy().ravel().copy()
        if lagged is None:
            lagged = np.linalg.inv(A.toarray())
        R = nodal_rotations(robot, s.rot.numpy())
        Rb = sp.block_diag(list(R), format="csr")
        d = A.diagonal()
        angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))).max()
        its = [cg_iterations(A, b, lambda x: x / d), cg_iterations(A, b, lambda x: lagged @ x),
               cg_iterations(A, b, lambda x: A_rest_inv @ x),
               cg_iterations(A, b, lambda x: Rb @ (A_rest_inv @ (Rb.T @ x)))]
        N = n // 3
        diag = np.linalg.inv(A.toarray().reshape(N, 3, N, 3)[np.arange(N), :, np.arange(N), :])
        Dinv = sp.block_diag(list(diag), format="csr")
        for k in a.coarse:
            V, li = vec[:, :k], 1.0 / lam[:k]
            its.append(cg_iterations(A, b, lambda x: Dinv @ x + Rb @ (V @ (li * (V.T @ (Rb.T @ x))))))
        print(f"| {i} | {angle:.0f} | " + " | ".join(str(k) for k in its) + " |", flush=True)


if __name__ == "__main__":
    main()
