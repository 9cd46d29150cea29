"""How small a relative residual a float32 solution of the step's system can have at all.

A CG in float32 stops when its recursively updated residual r_k falls below tol ||b||, but the
true residual b - A x_k of a float32 iterate cannot fall below that of the exact solution
rounded to float32, fl32(x*). This script takes a step of the trunk from its static equilibrium
under `--tension` per cable (float64, exact sparse LU), and prints for that step's system
A dv = b (ImplicitEuler's, kernels/fem.py):

- ||b - A fl32(x*)|| / ||b||, in float64 arithmetic: the floor set by rounding the solution;
- the same with A, b rounded to float32 and the product taken in float32: what a float32 CG
  computes for its best possible iterate;
- ||(fl32(A) - A) x*|| / ||b||: the floor of a float64 CG whose matrix alone is stored in float32
  (half the sparse product's bytes), equal to the true residual of fl32(A)'s own exact solution
  to first order; printed with that solution's relative distance to x*.

Where the floor is above the solver's tolerance (the issue's 1e-6), the float32 CG's last
iterations reduce r_k below what its iterates can represent, and no initial guess can save them:
a guess is itself a float32 vector (BENCHMARKS.md, the projected guess in float32).

    python scripts/check_float32_floor.py [--sizes 700 1550] [--steps 5]
"""
from __future__ import annotations

import argparse

import numpy as np
import scipy.sparse.linalg as spla

from bench_gpu import pulled_step_system


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=["700", "1550"], choices=["1k-tets", "700", "1550"])
    ap.add_argument("--steps", type=int, default=5, help="steps taken before the system is read")
    ap.add_argument("--tension", type=float, default=0.05, help="per cable [N]")
    ap.add_argument("--equilibrium-cache", default=None)
    a = ap.parse_args(argv)
    print("| trunk | nodes | DOFs | steps | rel. residual of fl32(x*) (float64 product) "
          "| the same, A, b and product in float32 | float32-stored A: rel. residual of x* "
          "| its exact solution's rel. distance to x* |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for key in a.sizes:
        sim, A, b = pulled_step_system(key, a.steps, a.tension, a.equilibrium_cache, linear_solver="scipy-direct")
        robot = sim.robot
        x = spla.spsolve(A.tocsc(), b)
        nb = np.linalg.norm(b)
        x32 = x.astype(np.float32)
        floor64 = np.linalg.norm(b - A @ x32.astype(np.float64)) / nb
        r32 = b.astype(np.float32) - A.astype(np.float32) @ x32
        floor32 = np.linalg.norm(r32.astype(np.float64)) / nb
        A_fl32 = A.astype(np.float32).astype(np.float64)
        stored32 = np.linalg.norm(A_fl32 @ x - A @ x) / nb
        x_fl32 = spla.spsolve(A_fl32.tocsc(), b)
        dist = np.linalg.norm(x_fl32 - x) / np.linalg.norm(x)
        print(f"| ~{key} | {robot.num_nodes} | {3 * robot.num_nodes} | {a.steps} | {floor64:.2e} | {floor32:.2e} "
              f"| {stored32:.2e} | {dist:.2e} |", flush=True)


if __name__ == "__main__":
    main()
