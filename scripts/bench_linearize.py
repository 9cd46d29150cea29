"""Benchmark: static equilibrium + linearisation + POD for the paper-size trunk.

The generated trunk with preset "paper" (~1577 nodes, ~4700 DOFs, about 9000
states), 8 cables. Times (median of --repeat runs, each on a fresh robot so
nothing is cached): the static equilibrium from the rest shape, the
linearisation at it, and the POD of a snapshot set (the snapshot simulations
themselves are excluded: they are recorded once, before timing).

    python scripts/bench_linearize.py [--repeat 3] [--preset paper]
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.reduction.snapshots import chirp, step_release

from _common import generated_trunk as make_robot  # the same trunk scene as the step benchmark


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    robot = make_robot(a.preset)
    lin = robot.linearize()
    m = robot.num_cables
    snaps = ws.collect_snapshots(robot, lin, excitations=[step_release(0, m, 0.2, 0.5, 0.5), chirp(m, 0.2, 1.0)],
                                 progress=False)
    rows = {"equilibrium": [], "linearize (at the equilibrium)": [], "POD r = 3+3": [], "total": []}
    for _ in range(a.repeat):
        r = make_robot(a.preset)
        r.host_model()  # device arrays and kernels are set-up, not the measured work
        t0 = time.perf_counter()
        eq = r.equilibrium()
        t1 = time.perf_counter()
        lin = r.linearize(equilibrium=eq)
        t2 = time.perf_counter()
        ws.pod(snaps, r_v=3, r_d=3)
        t3 = time.perf_counter()
        rows["equilibrium"].append(t1 - t0)
        rows["linearize (at the equilibrium)"].append(t2 - t1)
        rows["POD r = 3+3"].append(t3 - t2)
        rows["total"].append(t3 - t0)
    print(f"# {time.strftime('%Y-%m-%d')}, {platform.machine()}, warp {wp.__version__}; trunk preset {a.preset!r}: "
          f"{robot.num_nodes} nodes, {robot.mesh.num_tets} tets, n = {lin.n} ({2 * lin.n} states), "
          f"{snaps.num_snapshots} snapshots, {eq.iterations} Newton iterations; median of {a.repeat}")
    print("| step | median [s] |")
    print("| --- | --- |")
    for k, v in rows.items():
        print(f"| {k} | {np.median(v):.2f} |")


if __name__ == "__main__":
    main()
