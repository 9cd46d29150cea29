"""Would a float32 CG inside float64 refinement cut the batch's bytes at the same accuracy? A CPU study.

At the issue's 1e-6 tolerance a float32 CG cannot do the job alone: no float32 vector has a true
residual below 5e-5 to 2e-4 of ||b||, and a float32-stored matrix solves another system 44-76
times the tolerance away (check_float32_floor.py, BENCHMARKS.md). Mixed-precision iterative
refinement gets round both: the residual r = b - A x is formed in float64, the correction d of
A d = r is solved in float32 to a loose relative tolerance `--inner-tol` (matrix, rotated rest
inverse, vectors and products all float32), and x += d in float64, until ||b - A x|| <= `--tol`
||b||. Each correction only has to be right to a few digits, which float32 can give, while the
float32 iterations move half the bytes of float64 ones (the sparse blocks, the vectors and the
dense product's inverse).

This script takes the step system of the trunk after `--steps` steps under `--tension` per cable
(bench_gpu.pulled_step_system, float64) and runs, from each initial guess (zero; the previous
step's solution; the linear extrapolation of the last two), the float64 PCG (textbook
recurrences, numpy, preconditioner R P R^T with the float64-stored rest inverse, fused-cg's stop
test on the recursive residual) and the refinement, and prints the iterations of each and the
true residual it ends at. `float64 equivalents` prices the refinement in float64 iterations:
half an iteration per float32 one and `--residual-cost` per float64 residual (one sparse
product; 0.3 of an iteration by session 7's H100 breakdown of the 1024-robot batch: 0.60 ms of
2.06 ms). Iteration counts, not timings.

    python scripts/study_refinement.py [--sizes 700 1550] [--inner-tol 1e-2 1e-3 1e-4] [--steps 5]
"""
from __future__ import annotations

import argparse

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from bench_gpu import pulled_step_system


def pcg(A, b, apply_M, x0, tol, cap=5000):
    """Textbook PCG in the dtype of b (numpy), from x0, until the recursive residual <= tol ||b||.
    Returns (x, iterations)."""
    x = x0.copy()
    r = b - A @ x
    nb = np.linalg.norm(b)
    if np.linalg.norm(r) <= tol * nb:
        return x, 0
    z = apply_M(r)
    p = z.copy()
    rz = r @ z
    for it in range(1, cap + 1):
        Ap = A @ p
        alpha = rz / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        if np.linalg.norm(r) <= tol * nb:
            return x, it
        z = apply_M(r)
        rz_new = r @ z
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, cap


def refine(A, A32, b, apply_M32, x0, tol, inner_tol, max_outer=20):
    """Mixed-precision refinement: float64 residuals, float32 PCG corrections to inner_tol.
    Returns (x, float32 iterations, float64 residuals formed, per-correction iterations)."""
    x = x0.astype(np.float64).copy()
    nb = np.linalg.norm(b)
    inner, counts = 0, []
    for outer in range(1, max_outer + 1):
        r = b - A @ x
        if np.linalg.norm(r) <= tol * nb:
            return x, inner, outer, counts
        r32 = r.astype(np.float32)
        d, its = pcg(A32, r32, apply_M32, np.zeros_like(r32), np.float32(inner_tol))
        inner += its
        counts.append(its)
        x += d.astype(np.float64)
    return x, inner, max_outer, counts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=["700", "1550"], choices=["1k-tets", "700", "1550"])
    ap.add_argument("--steps", type=int, default=5, help="steps under the pull before the system is read")
    ap.add_argument("--tension", type=float, default=0.05, help="per cable [N]")
    ap.add_argument("--tol", type=float, default=1e-6, help="relative tolerance of the true float64 residual")
    ap.add_argument("--inner-tol", type=float, nargs="*", default=[1e-1, 1e-2, 1e-3, 1e-4])
    ap.add_argument("--residual-cost", type=float, default=0.3,
                    help="a float64 residual's cost in float64 CG iterations (float64 equivalents column)")
    ap.add_argument("--equilibrium-cache", default=None)
    a = ap.parse_args(argv)
    print("| trunk | guess | solver | inner tol | float32 it | float64 it | float64 residuals | "
          "float64 equivalents | rel. true residual | corrections' iterations |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for key in a.sizes:
        sim, A, b = pulled_step_system(key, a.steps, a.tension, a.equilibrium_cache, linear_solver="fused-cg",
                                       preconditioner_storage="float64", tol=1e-10)
        s = sim.solver
        R = sp.block_diag(list(s.preconditioner.R.numpy().astype(np.float64)), format="csr")
        P = s.preconditioner.dense().astype(np.float64)
        R32, P32, A32 = R.astype(np.float32), P.astype(np.float32), A.astype(np.float32)
        M64 = lambda r: R @ (P @ (R.T @ r))
        M32 = lambda r: R32 @ (P32 @ (R32.T @ r))
        last = s.dv.numpy().astype(np.float64).ravel()  # the last step's solution
        before = s.dv_1.numpy().astype(np.float64).ravel()
        guesses = {"zero": np.zeros_like(b), "previous": last, "linear": 2 * last - before}
        nb = np.linalg.norm(b)
        for name, x0 in guesses.items():
            x, its = pcg(A, b, M64, x0, a.tol)
            res = np.linalg.norm(b - A @ x) / nb
            print(f"| ~{key} | {name} | float64 PCG | - | 0 | {its} | - | {its:.1f} | {res:.1e} | - |", flush=True)
            for tau in a.inner_tol:
                x, inner, outer, counts = refine(A, A32, b, M32, x0, a.tol, tau)
                res = np.linalg.norm(b - A @ x) / nb
                eq = 0.5 * inner + a.residual_cost * outer
                print(f"| ~{key} | {name} | refinement | {tau:g} | {inner} | 0 | {outer} | {eq:.1f} | {res:.1e} "
                      f"| {' + '.join(map(str, counts)) or '-'} |", flush=True)


if __name__ == "__main__":
    main()
