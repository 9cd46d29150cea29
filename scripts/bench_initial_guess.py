"""CG iterations per step for each initial guess of the iterative solve (ImplicitEuler
initial_guess): the generated trunks from their static equilibrium under 0.05 N per cable,
fused-cg (the CUDA default's algorithm, here on the CPU) with the packed rotated rest inverse,
relative tolerance 1e-6; 3 steps to fill the guess's history, then the mean over 20 steps.
Iteration counts, not times: they hold on any device up to the order of floating-point sums.

    python scripts/bench_initial_guess.py [--sizes 700 1550] [--dtypes float64 float32]
        [--equilibrium-cache .gpu/eq]
"""
from __future__ import annotations

import argparse

import numpy as np

import warpsoft as ws

from bench_gpu import equilibrium_positions, robot_for

GUESSES = ("zero", "previous", "linear", "quadratic", "projection")


def iterations_per_step(robot, q_eq, dtype, guess, steps=20, warmup=3, tol=1e-6):
    u = np.full(robot.num_cables, 0.05)
    sim = ws.Simulator(robot, dt=0.01, dtype=dtype, linear_solver="fused-cg", tol=tol,
                       preconditioner="rotated-rest-inverse", preconditioner_product="packed",
                       initial_guess=guess, initial_positions=q_eq)
    for _ in range(warmup):
        sim.step(u)
    i0 = sim.solver.total_iterations
    for _ in range(steps):
        sim.step(u)
    return (sim.solver.total_iterations - i0) / steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=["700", "1550"], choices=["700", "1550"])
    ap.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--equilibrium-cache", default=None)
    a = ap.parse_args(argv)
    print("| trunk | nodes | dtype | " + " | ".join(GUESSES) + " |")
    print("| --- | --- | --- | " + " | ".join("---" for _ in GUESSES) + " |")
    for key in a.sizes:
        robot = robot_for(key)
        q_eq = equilibrium_positions(robot, key, a.equilibrium_cache)
        for dtype in a.dtypes:
            its = [iterations_per_step(robot, q_eq, dtype, g, a.steps) for g in GUESSES]
            print(f"| ~{key} | {robot.num_nodes} | {dtype} | " + " | ".join(f"{x:.1f}" for x in its) + " |", flush=True)


if __name__ == "__main__":
    main()
