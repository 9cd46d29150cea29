"""Kernel launches per CG iteration of the device-side step (warp-cg and fused-cg), counted on the CPU device.

The launch count of a step does not depend on the device: the same Python code records the
same launches into a CUDA graph. One device-side step of the generated ~1k-tet trunk (from its
static equilibrium, 0.05 N per cable) is run three times per preconditioner while every
`wp.launch` and recorded `wp.Launch` is counted; launches per CG iteration = the difference of
two counts over the difference of their iteration counts where those differ, and the
launches / iterations ratio is printed beside. fused-cg runs with one iteration per test of its
loop (FusedCG unroll=1), so that every iteration is a counted one.

    python scripts/count_launches.py
"""
from __future__ import annotations

import argparse

import numpy as np
import warp as wp
import warp._src.context as ctx

import warpsoft as ws

from warpsoft.solvers import BlockJacobi, FusedCG, RotatedRestInverse, WarpCG
from warpsoft.solvers.experimental import RotatedTwoLevel

from _common import generated_trunk


def count_step(sim):
    """(CG iterations, kernel launches) of one device-side step."""
    count = [0]
    launch, recorded = ctx.launch, ctx.Launch.launch

    def counting_launch(*a, **k):
        count[0] += 1
        return launch(*a, **k)

    def counting_recorded(self, *a, **k):
        count[0] += 1
        return recorded(self, *a, **k)

    wp.launch = ctx.launch = counting_launch
    ctx.Launch.launch = counting_recorded
    try:
        it0 = sim.solver.total_iterations
        sim.solver.step(sim._states[0], sim._states[1], sim.control, sim.dt, device_side=True)
        sim._states.reverse()
        return sim.solver.total_iterations - it0, count[0]
    finally:
        wp.launch = ctx.launch = launch
        ctx.Launch.launch = recorded


def main(argv=None):
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    robot = generated_trunk(resolution=(2, 8, 6))
    q = robot.equilibrium().positions
    u = np.full(robot.num_cables, 0.05)
    print("| solver | preconditioner | (CG iterations, launches) of 3 steps | launches per iteration |")
    print("| --- | --- | --- | --- |")
    preconditioners = {"block-jacobi": BlockJacobi, "rotated-rest-inverse": RotatedRestInverse,
                       "rotated-two-level": RotatedTwoLevel}
    solvers = {"warp-cg": lambda p: WarpCG(preconditioner=p, tol=1e-6),
               "fused-cg": lambda p: FusedCG(preconditioner=p, tol=1e-6, unroll=1)}
    for solver, pre in [(s, p) for s in solvers for p in preconditioners]:
        sim = ws.Simulator(robot, dt=0.01, linear_solver=solvers[solver](preconditioners[pre]()),
                           initial_positions=q, graph=False)
        for _ in range(2):
            sim.step(u)
        rows = [count_step(sim) for _ in range(3)]
        diffs = [(l1 - l0) / (i1 - i0) for (i0, l0), (i1, l1) in zip(rows, rows[1:]) if i1 != i0]
        per_it = f"{diffs[0]:.1f} (difference)" if diffs else f"{rows[0][1] / rows[0][0]:.1f} (ratio)"
        print(f"| {solver} | {pre} | {rows} | {per_it} |", flush=True)


if __name__ == "__main__":
    main()
