"""CG iterations of block Jacobi and of the rotated two-level preconditioner on the large trunks
(CPU, scipy), where the dense rotated rest inverse is too big and block Jacobi is the fallback.

The generated trunk (a size key of scripts/_common.py RESOLUTIONS) starts at its static equilibrium and cable 0 pulls with
`--tension` N (dt = 0.01 s, the CPU's lagged-LU solver steps it). At steps 0, 20 and 39 the step
matrix A and right-hand side b are taken and A x = b is solved by scipy's CG to 1e-6 with
- block Jacobi (the 3x3 diagonal blocks of A);
- the two-level preconditioner D^{-1} + R V Lambda^{-1} V^T R^T, V, Lambda the k softest
  eigenpairs of the rest-shape matrix A_0 (scipy eigsh) and R the nodal rotations, written out
  here in numpy and scipy, independently of warpsoft.solvers.experimental.RotatedTwoLevel;
- with `--rest-inverse`, the rotated rest inverse R A_0^{-1} R^T (the dense inverse, which the
  device gives only robots of up to `dense_max_dofs` DOFs) and, for each `--hodlr LEVELS:TOL`, the
  same with A_0^{-1} in HODLR form (warpsoft.solvers.experimental.hodlr, exact bisections: granule 1), whose product
  costs the multiply-adds printed as a fraction of the dense n^2. Above `--dense-max-dofs` (the
  100k-tet trunk's dense inverse would take 35 GB) A_0^{-1} is applied by a sparse LU of A_0
  instead, the same operator, and each `--hodlr` tolerance prints only the rank of the first
  level's off-diagonal block, found by the same randomized range finder (warpsoft.solvers.experimental.hodlr
  truncated_svd) over sparse solves.

    python scripts/bench_two_level.py [--sizes 20k-tets 100k-tets] [--coarse 64 256]
        [--rest-inverse] [--hodlr 4:1e-7 6:1e-7] [--dense-max-dofs 20000]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import warpsoft as ws
from warpsoft.solvers.experimental.hodlr import hodlr, truncated_svd
from warpsoft.solvers.preconditioners import RotatedRestInverse, rest_matrix

from _common import MAX_ITERATIONS, cg_iterations, equilibrium_positions, nodal_rotations, robot_for


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=["20k-tets"])
    ap.add_argument("--coarse", type=int, nargs="*", default=[64, 256])
    ap.add_argument("--tension", type=float, default=2.0)
    ap.add_argument("--equilibrium-cache", default=None)
    ap.add_argument("--rest-inverse", action="store_true",
                    help="add the rotated rest inverse, dense (and in HODLR form: --hodlr)")
    ap.add_argument("--hodlr", nargs="*", default=[], metavar="LEVELS:TOL",
                    help="with --rest-inverse: HODLR forms of A_0^{-1} (levels, truncation tolerance)")
    ap.add_argument("--dense-max-dofs", type=int, default=20000,
                    help="with --rest-inverse: above this many DOFs A_0^{-1} is applied by a sparse LU")
    a = ap.parse_args(argv)
    hodlrs = [(int(lv), float(t)) for lv, t in (spec.split(":") for spec in a.hodlr)]
    if hodlrs and not a.rest_inverse:
        ap.error("--hodlr needs --rest-inverse")
    h = 0.01
    print(f"# {time.strftime('%Y-%m-%d')}, cable 0 at {a.tension} N, dt = {h} s, CG to 1e-6")
    names = [f"two-level k={k}" for k in a.coarse]
    if a.rest_inverse:
        names += ["rotated rest inverse"] + [f"HODLR {lv}:{t:g}" for lv, t in hodlrs]
    print("| trunk | DOFs | step | block Jacobi | " + " | ".join(names) + " |")
    print("| --- | --- | --- | --- |" + " --- |" * len(names), flush=True)
    for key in a.sizes:
        robot = robot_for(key)
        q = equilibrium_positions(robot, key, a.equilibrium_cache)
        sim = ws.Simulator(robot, dt=h, linear_solver="scipy-lagged-lu", initial_positions=q)
        s = sim.solver
        A0 = rest_matrix(s, h, robot.num_nodes)
        lam, vec = spla.eigsh(A0.tocsc(), k=max(a.coarse), sigma=0.0, which="LM")
        order = np.argsort(lam)  # the softest first
        lam, vec = lam[order], vec[:, order]
        inverses = rest_inverses(A0, robot, hodlrs, key, a.dense_max_dofs, lam[0]) if a.rest_inverse else []
        sim.reset(positions=q)
        u = np.zeros(robot.num_cables)
        u[0] = a.tension
        n = 3 * robot.num_nodes
        for i in range(40):
            sim.step(u)
            if i not in (0, 20, 39):
                continue
            A = s.step_matrix().tocsr()
            b = s.rhs.numpy().ravel().copy()
            Rb = sp.block_diag(list(nodal_rotations(robot, s.rot.numpy())), format="csr")
            blocks = np.stack([A[3 * j:3 * j + 3, 3 * j:3 * j + 3].toarray() for j in range(n // 3)])
            Dinv = sp.block_diag(list(np.linalg.inv(blocks)), format="csr")
            its = [cg_iterations(A, b, lambda x: Dinv @ x)]
            for k in a.coarse:
                V, li = vec[:, :k], 1.0 / lam[:k]
                its.append(cg_iterations(A, b, lambda x: Dinv @ x + Rb @ (V @ (li * (V.T @ (Rb.T @ x))))))
            for P in inverses:
                its.append(None if P is None else cg_iterations(A, b, lambda x: Rb @ (P @ (Rb.T @ x))))
            cells = ["-" if k is None else f">= {k} (cap)" if k >= MAX_ITERATIONS else str(k) for k in its]
            print(f"| ~{key} | {n} | {i} | " + " | ".join(cells) + " |", flush=True)


def rest_inverses(A0, robot, hodlrs, key, dense_max_dofs, lam_min):
    """[A0^{-1}, then each HODLR form of it as a dense matrix] (float64) of the rest-shape step matrix
    A0 (scipy sparse), with a line per form on what it costs: its largest off-diagonal rank and its
    product's multiply-adds over n^2. Above dense_max_dofs: [A0^{-1} as an operator (sparse LU
    solves)], with the first level's rank of each form (lam_min: A0's smallest eigenvalue,
    1 / ||A0^{-1}||_2)."""
    t0 = time.perf_counter()
    n = A0.shape[0]
    axis = abs(np.corrcoef(np.arange(robot.num_nodes), robot.mesh.nodes[:, 2])[0, 1])
    if n > dense_max_dofs:
        lu = spla.splu(A0.tocsc())
        P = spla.LinearOperator((n, n), matvec=lu.solve, matmat=lu.solve, rmatvec=lu.solve, rmatmat=lu.solve)
        print(f"# ~{key}: sparse LU of A_0, n = {n}, in {time.perf_counter() - t0:.0f} s; "
              f"|corr(node index, z)| = {axis:.2f}", flush=True)
        half = 3 * (robot.num_nodes // 2)

        def solve_at(X, row):  # A_0^{-1} [0; X; 0], X placed from `row` on
            Z = np.zeros((n, X.shape[1]))
            Z[row:row + X.shape[0]] = X
            return lu.solve(Z)

        # the first level's off-diagonal block A_0^{-1}[:half, half:] and its transpose, by solves
        B = spla.LinearOperator((half, n - half), dtype=np.float64,
                                matvec=lambda x: solve_at(x.reshape(-1, 1), half)[:half, 0],
                                matmat=lambda X: solve_at(X, half)[:half],
                                rmatmat=lambda Y: solve_at(Y, 0)[half:])
        for tol in sorted({t for _, t in hodlrs}, reverse=True):
            t0 = time.perf_counter()
            U, _ = truncated_svd(B, tol / lam_min, np.random.default_rng(0))
            print(f"# HODLR at {tol:g}: the first level's off-diagonal rank {U.shape[1]} of {half} "
                  f"(its two blocks: {2 * U.shape[1] * n / n ** 2:.4f} n^2 multiply-adds), "
                  f"in {time.perf_counter() - t0:.0f} s", flush=True)
        return [P] + [None] * len(hodlrs)  # no HODLR form without the dense inverse: "-" in its columns
    P = RotatedRestInverse.dense_inverse(A0.toarray())
    print(f"# ~{key}: dense A_0^{{-1}}, n = {n}, in {time.perf_counter() - t0:.0f} s; "
          f"|corr(node index, z)| = {axis:.2f}", flush=True)
    out = [P]
    for levels, tol in hodlrs:
        t0 = time.perf_counter()
        form = hodlr(P, levels=levels, tol=tol, granule=1)
        print(f"# HODLR {levels}:{tol:g}: largest rank {form.max_rank()}, multiply-adds / n^2 "
              f"{form.multiply_adds() / n ** 2:.3f}, built in {time.perf_counter() - t0:.0f} s", flush=True)
        out.append(form.dense())
    return out

if __name__ == "__main__":
    main()
