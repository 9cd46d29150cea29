"""CG iterations per step for each initial guess of the iterative solve (the linear solver's
`guess`, warpsoft.solvers.initial_guess): the generated trunks from their static equilibrium, fused-cg (the CUDA
default's algorithm, here on the CPU) with the packed rotated rest inverse, relative tolerance
1e-6; 3 steps to fill the guess's history, then the mean over 20 steps. Iteration counts, not
times: they hold on any device up to the order of floating-point sums.

Scenarios (the cable tensions u(t) [N]): "constant", 0.05 N per cable from t = 0 (bench_gpu's
single-robot case); "sine", cable 0 at 0.1 (1 + sin(2 pi 2 t)); "jumps", every cable drawn
anew in [0, 0.2] every 5 steps (a motion the history predicts badly).

With `--batch B` (B > 1) the trunk is copied B times into one block-diagonal system, as in
bench_gpu's batches: scenario "constant" then draws each cable's tension once, uniform in
[0, 0.1] N, and the count is the batch's (its CG runs until its slowest robot converges), with
the rotated rest inverse's batch product ("auto") and the inverse stored in the state's type
(bench_gpu's batch default). `--warmup` and `--steps` choose the window:
bench_gpu times steps 4-8 or 4-13 after the pull starts (3 warm-up steps).

    python scripts/bench_initial_guess.py [--sizes 700 1550] [--dtypes float64 float32]
        [--scenarios constant sine jumps] [--batch B] [--warmup 3] [--history 8] [--equilibrium-cache out/eq]
"""
from __future__ import annotations

import argparse

import numpy as np

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.solvers import FusedCG, ProjectionGuess, RotatedRestInverse

from _common import equilibrium_positions, robot_for

GUESSES = ("zero", "previous", "linear", "quadratic", "projection")


def tensions(scenario, num_cables, step, dt=0.01, robots=1):
    """The cable tensions [N] of `scenario` at step `step` (see the module docstring); `num_cables`
    of the whole batch when `robots` > 1."""
    if scenario == "constant":
        if robots > 1:
            return np.random.default_rng(robots).uniform(0.0, 0.1, num_cables)
        return np.full(num_cables, 0.05)
    if scenario == "sine":
        u = np.zeros(num_cables)
        u[0] = 0.1 * (1.0 + np.sin(2.0 * np.pi * 2.0 * step * dt))
        return u
    if scenario == "jumps":
        return np.random.default_rng(step // 5).uniform(0.0, 0.2, num_cables)
    raise ValueError(f"unknown scenario {scenario!r}")


def iterations_per_step(robot, q_eq, dtype, guess, steps=20, warmup=3, tol=1e-6, scenario="constant", robots=1,
                        history=8):
    pre = RotatedRestInverse(product="packed")
    if robots > 1:  # bench_gpu's batch default: the batch product, the inverse stored in the state's type
        robot, layout = batch([robot] * robots)
        q_eq = layout.join([q_eq] * robots)
        pre = RotatedRestInverse(product="auto", storage=dtype)
    guess = ProjectionGuess(history) if guess == "projection" else guess
    sim = ws.Simulator(robot, dt=0.01, dtype=dtype, linear_solver=FusedCG(preconditioner=pre, guess=guess, tol=tol),
                       initial_positions=q_eq)
    for k in range(warmup):
        sim.step(tensions(scenario, robot.num_cables, k, robots=robots))
    i0 = sim.solver.total_iterations
    for k in range(warmup, warmup + steps):
        sim.step(tensions(scenario, robot.num_cables, k, robots=robots))
    return (sim.solver.total_iterations - i0) / steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=["700", "1550"], choices=["700", "1550"])
    ap.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3, help="steps before the counted ones")
    ap.add_argument("--batch", type=int, default=1, help="robots in one block-diagonal system")
    ap.add_argument("--scenarios", nargs="*", default=["constant"], choices=["constant", "sine", "jumps"])
    ap.add_argument("--guesses", nargs="*", default=list(GUESSES), choices=list(GUESSES))
    ap.add_argument("--history", type=int, default=8, help="the solutions the projection keeps (ProjectionGuess history)")
    ap.add_argument("--equilibrium-cache", default=None)
    a = ap.parse_args(argv)
    print(f"# CG iterations per step, mean over steps {a.warmup + 1}-{a.warmup + a.steps}, batch of {a.batch}, "
          f"projection over the last {a.history} solutions")
    print("| trunk | nodes | scenario | dtype | " + " | ".join(a.guesses) + " |")
    print("| --- | --- | --- | --- | " + " | ".join("---" for _ in a.guesses) + " |")
    for key in a.sizes:
        robot = robot_for(key)
        q_eq = equilibrium_positions(robot, key, a.equilibrium_cache)
        for scenario in a.scenarios:
            for dtype in a.dtypes:
                its = [iterations_per_step(robot, q_eq, dtype, g, a.steps, a.warmup, scenario=scenario, robots=a.batch,
                                           history=a.history)
                       for g in a.guesses]
                print(f"| ~{key} | {robot.num_nodes} | {scenario} | {dtype} | " + " | ".join(f"{x:.1f}" for x in its)
                      + " |", flush=True)


if __name__ == "__main__":
    main()
