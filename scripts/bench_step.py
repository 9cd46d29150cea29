"""Benchmark: milliseconds per implicit step (median) of the trunk.

Cases: the shared SoftRobots trunk (709 nodes, 1972 tets, its 8 cables under
tension; needs ../shared) and the generated paper-size trunk
(ws.trunk_robot(preset="paper"), ~1550 nodes, 8 cables), each started from its
static equilibrium, on every linear solver of the device. Prints a table;
`--markdown` prints rows for BENCHMARKS.md.

    python scripts/bench_step.py [--device cpu|cuda:0] [--steps 100] [--dtype float64]
"""
from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.solvers import make

from _common import SHARED, generated_trunk, have_shared, shared_trunk, time_steps


def tol_label(tol):
    return "exact" if tol is None else f"{tol:.0e}"


def bench(robot, eq, device, dtype, solver, steps, tol):
    u = np.full(robot.num_cables, 0.05)
    u[0] = 0.3
    linear = make(solver, device) if tol is None else make(solver, device, tol=tol)
    sim = ws.Simulator(robot, dt=0.01, device=device, dtype=dtype, linear_solver=linear,
                       initial_positions=eq.positions)
    sim.run(0.05, tensions=u)  # warm-up: kernel compilation, first factorisation
    sec, its, lus = time_steps(sim, u, steps)
    return dict(ms=1e3 * sec, iterations=its, factorizations=lus, tol=sim.solver.tol)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--tol", type=float, default=None, help="relative solve tolerance (default: the solver's)")
    ap.add_argument("--markdown", action="store_true")
    a = ap.parse_args(argv)
    solvers = ["scipy-lagged-lu", "scipy-direct", "scipy-cg"] if a.device == "cpu" else ["warp-cg"]
    cases = []
    if have_shared():
        cases.append(("SoftRobots trunk (shared)", shared_trunk))
    else:
        print(f"# {SHARED} not found: skipping the shared trunk", file=sys.stderr)
    cases.append(("generated trunk, preset 'paper'", lambda: generated_trunk("paper")))
    rows = []
    for name, build in cases:
        robot = build()
        eq = robot.equilibrium()
        for solver in solvers:
            r = bench(robot, eq, a.device, a.dtype, solver, a.steps, a.tol)
            rows.append((name, robot.num_nodes, robot.mesh.num_tets, solver, r))
            print(f"{name:34s} {robot.num_nodes:6d} nodes {robot.mesh.num_tets:6d} tets  {solver:16s} "
                  f"{r['ms']:8.2f} ms/step  tol {tol_label(r['tol'])}  {r['iterations']:7.1f} it/step  "
                  f"{r['factorizations']:.2f} LU/step", flush=True)
    if a.markdown:
        print(f"\n{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
              f"{a.device}, {a.dtype}, warp {wp.__version__}, median of {a.steps} steps\n")
        print("| mesh | nodes | tets | solver | ms/step | tol | CG it/step | LU/step |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, n, t, solver, r in rows:
            print(f"| {name} | {n} | {t} | {solver} | {r['ms']:.2f} | {tol_label(r['tol'])} | {r['iterations']:.1f} | "
                  f"{r['factorizations']:.2f} |")


if __name__ == "__main__":
    main()
