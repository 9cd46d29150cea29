"""CG iterations of block Jacobi and of the rotated two-level preconditioner on the large trunks
(CPU, scipy), where the dense rotated rest inverse is too big and block Jacobi is the fallback.

The generated trunk (a bench_gpu size key) starts at its static equilibrium and cable 0 pulls with
`--tension` N (dt = 0.01 s, the CPU's lagged-LU solver steps it). At steps 0, 20 and 39 the step
matrix A and right-hand side b are taken and A x = b is solved by scipy's CG to 1e-6 with
- block Jacobi (the 3x3 diagonal blocks of A);
- the two-level preconditioner D^{-1} + R V Lambda^{-1} V^T R^T, V, Lambda the k softest
  eigenpairs of the rest-shape matrix A_0 (scipy eigsh) and R the nodal rotations, written out
  here in numpy and scipy, independently of warpsoft.preconditioner.RotatedTwoLevel.

    python scripts/bench_two_level.py [--sizes 20k-tets 100k-tets] [--coarse 64 256]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import warpsoft as ws
from warpsoft.preconditioner import rest_matrix

from bench_gpu import equilibrium_positions, robot_for
from bench_preconditioner import MAX_ITERATIONS, cg_iterations, nodal_rotations


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=["20k-tets"])
    ap.add_argument("--coarse", type=int, nargs="*", default=[64, 256])
    ap.add_argument("--tension", type=float, default=2.0)
    ap.add_argument("--equilibrium-cache", default=None)
    a = ap.parse_args(argv)
    h = 0.01
    print(f"# {time.strftime('%Y-%m-%d')}, cable 0 at {a.tension} N, dt = {h} s, CG to 1e-6")
    print("| trunk | DOFs | step | block Jacobi | " + " | ".join(f"two-level k={k}" for k in a.coarse) + " |")
    print("| --- | --- | --- | --- |" + " --- |" * len(a.coarse), flush=True)
    for key in a.sizes:
        robot = robot_for(key)
        q = equilibrium_positions(robot, key, a.equilibrium_cache)
        sim = ws.Simulator(robot, dt=h, linear_solver="scipy-lagged-lu", initial_positions=q)
        s = sim.solver
        lam, vec = spla.eigsh(rest_matrix(s, h, robot.num_nodes).tocsc(), k=max(a.coarse), sigma=0.0, which="LM")
        order = np.argsort(lam)  # the softest first
        lam, vec = lam[order], vec[:, order]
        sim.reset(positions=q)
        u = np.zeros(robot.num_cables)
        u[0] = a.tension
        n = 3 * robot.num_nodes
        for i in range(40):
            sim.step(u)
            if i not in (0, 20, 39):
                continue
            A = s._scipy_matrix().tocsr()
            b = s.rhs.numpy().ravel().copy()
            Rb = sp.block_diag(list(nodal_rotations(robot, s.rot.numpy())), format="csr")
            blocks = np.stack([A[3 * j:3 * j + 3, 3 * j:3 * j + 3].toarray() for j in range(n // 3)])
            Dinv = sp.block_diag(list(np.linalg.inv(blocks)), format="csr")
            its = [cg_iterations(A, b, lambda x: Dinv @ x)]
            for k in a.coarse:
                V, li = vec[:, :k], 1.0 / lam[:k]
                its.append(cg_iterations(A, b, lambda x: Dinv @ x + Rb @ (V @ (li * (V.T @ (Rb.T @ x))))))
            cells = [f">= {k} (cap)" if k >= MAX_ITERATIONS else str(k) for k in its]
            print(f"| ~{key} | {n} | {i} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
