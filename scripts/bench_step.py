"""Benchmark: milliseconds per implicit step of the trunk, every linear solver of the device.

Trunks: the shared SoftRobots trunk ("shared": 709 nodes, 1972 tets, 8 cables; needs ../shared)
and the generated paper-size trunk ("paper": ws.trunk_robot(preset="paper"), 1577 nodes and 5103
tets at this commit's mesh generator, 8 cables).
Regimes, dt = 0.01 s, float64:

- "rest": released from the rest shape under gravity, every cable at 0.05 N (large motion);
- "equilibrium": from the static equilibrium without tension, cable 0 at 0.3 N and the others
  at 0.05 N (small motion).

Each repeat runs every solver in turn for --steps steps from the same start (a new simulator,
so a repeat includes its solver's first factorisation); ms/step is a repeat's wall time over
its steps, median over --repeats repeats, and each solver's ratio to scipy-direct of the same
repeat (median too): the ratios hold on a busy machine where the times do not. "dev" is the
largest, over the repeats, of ||q - q_direct|| / ||q_direct - q_0|| after the run (positions
against the direct solve's). Block-Jacobi CG (scipy-cg, ~1700 iterations a step) runs
--slow-steps steps only. `--markdown` prints the table for BENCHMARKS.md.

    python scripts/bench_step.py [--device cpu|cuda:0] [--steps 50] [--repeats 3] [--slow-steps 10]
                                 [--solvers A,B] [--regimes rest,equilibrium] [--trunks shared,paper] [--markdown]
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.solvers import Cholesky, Direct, LaggedCholesky, LaggedLU, ScipyCG, make

from _common import SHARED, generated_trunk, have_shared, shared_trunk

#: label -> the solver object's factory (the CPU default first); labels are what --solvers takes
CPU_SOLVERS = {
    "lagged-cholesky": lambda: LaggedCholesky(),
    "lagged-cholesky:qdldl": lambda: LaggedCholesky(backend="qdldl"),
    "lagged-cholesky:cholespy": lambda: LaggedCholesky(backend="cholespy"),
    "lagged-cholesky:unrotated": lambda: LaggedCholesky(rotate=False),
    "lagged-cholesky:never": lambda: LaggedCholesky(refresh="never"),
    "lagged-cholesky:refresh=12": lambda: LaggedCholesky(refresh=12),
    "cholesky": lambda: Cholesky(),
    "cholesky:qdldl": lambda: Cholesky(backend="qdldl"),
    "cholesky:cholespy": lambda: Cholesky(backend="cholespy"),
    "scipy-lagged-lu": lambda: LaggedLU(),
    "scipy-direct": lambda: Direct(),
    "scipy-cg": lambda: ScipyCG(),
}
REFERENCE = "scipy-direct"
REGIMES = ("rest", "equilibrium")
#: solvers too slow for --steps steps per repeat: they run --slow-steps (no "dev" then)
SLOW = ("scipy-cg",)
#: solvers that need a library outside the dependencies (skipped where it does not import)
NEEDS = {"lagged-cholesky:cholespy": "cholespy", "cholesky:cholespy": "cholespy"}


def start(robot, regime, eq_cache):
    """(initial positions or None, tensions [N]) of a regime."""
    u = np.full(robot.num_cables, 0.05)
    if regime == "rest":
        return None, u
    if id(robot) not in eq_cache:
        eq_cache[id(robot)] = robot.equilibrium().positions
    u[0] = 0.3
    return eq_cache[id(robot)], u


def run_once(robot, q0, u, device, dtype, solver, steps):
    """(seconds per step, CG iterations per step, factorisations per step, final positions) of one
    run of `steps` steps on a new simulator."""
    sim = ws.Simulator(robot, dt=0.01, device=device, dtype=dtype, linear_solver=solver, initial_positions=q0)
    s = sim.solver
    wp.synchronize_device(sim.device)
    t = time.perf_counter()
    for _ in range(steps):
        sim.step(u)
    wp.synchronize_device(sim.device)
    sec = (time.perf_counter() - t) / steps
    return sec, s.total_iterations / steps, s.factorizations / steps, sim.positions()


def bench_case(robot, regime, device, dtype, labels, factories, steps, slow_steps, repeats, eq_cache):
    q0, u = start(robot, regime, eq_cache)
    q_start = robot.mesh.nodes if q0 is None else q0
    # warm-up: kernel compilation and loading, every solver once
    for label in labels:
        run_once(robot, q0, u, device, dtype, factories[label](), 2)
    runs = {label: [] for label in labels}
    for _ in range(repeats):
        for label in labels:
            n = slow_steps if label in SLOW else steps
            runs[label].append(run_once(robot, q0, u, device, dtype, factories[label](), n))
    ref = runs.get(REFERENCE)
    out = {}
    for label, rs in runs.items():
        sec = np.array([r[0] for r in rs])
        row = dict(ms=1e3 * float(np.median(sec)), iterations=float(np.median([r[1] for r in rs])),
                   factorizations=float(np.median([r[2] for r in rs])), ratio=None, dev=None)
        if ref is not None:
            row["ratio"] = float(np.median(sec / np.array([r[0] for r in ref])))
            if label not in SLOW or slow_steps == steps:
                row["dev"] = max(float(np.linalg.norm(r[3] - f[3]) / np.linalg.norm(f[3] - q_start))
                                 for r, f in zip(rs, ref))
        out[label] = row
    return out


def importable(name):
    try:
        __import__(name)
        return True
    except ImportError:
        return False


def fmt(x, spec, none="-"):
    return none if x is None else format(x, spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--slow-steps", type=int, default=10, help=f"steps of each repeat of {', '.join(SLOW)}")
    ap.add_argument("--solvers", default=None, help=f"comma-separated labels (default: all of {', '.join(CPU_SOLVERS)})")
    ap.add_argument("--regimes", default=",".join(REGIMES))
    ap.add_argument("--trunks", default="shared,paper", help="shared (the SoftRobots mesh), paper (the generated preset)")
    ap.add_argument("--markdown", action="store_true")
    a = ap.parse_args(argv)
    if a.device == "cpu":
        factories = CPU_SOLVERS
    else:
        factories = {"fused-cg": lambda: make("fused-cg", a.device), "warp-cg": lambda: make("warp-cg", a.device)}
    labels = list(factories) if a.solvers is None else a.solvers.split(",")
    unknown = [s for s in labels if s not in factories]
    if unknown:
        ap.error(f"unknown solvers {unknown}; known: {list(factories)}")
    missing = [s for s in labels if s in NEEDS and not importable(NEEDS[s])]
    for s in missing:
        print(f"# {s}: {NEEDS[s]} not installed, skipped", file=sys.stderr)
    labels = [s for s in labels if s not in missing]
    cases = []
    trunks = a.trunks.split(",")
    if "shared" in trunks:
        if have_shared():
            cases.append(("SoftRobots (shared)", shared_trunk))
        else:
            print(f"# {SHARED} not found: skipping the shared trunk", file=sys.stderr)
    if "paper" in trunks:
        cases.append(("preset 'paper'", lambda: generated_trunk("paper")))
    rows = []
    eq_cache = {}
    for name, build in cases:
        robot = build()
        for regime in a.regimes.split(","):
            res = bench_case(robot, regime, a.device, a.dtype, labels, factories, a.steps, a.slow_steps, a.repeats,
                             eq_cache)
            for label in labels:
                r = res[label]
                rows.append((name, robot.num_nodes, robot.mesh.num_tets, regime, label, r))
                print(f"{name:20s} {robot.num_nodes:5d} nodes {regime:11s} {label:27s} {r['ms']:8.2f} ms/step  "
                      f"{r['iterations']:7.1f} it/step  {r['factorizations']:.2f} fact/step  "
                      f"x{fmt(r['ratio'], '.2f')} of {REFERENCE}  dev {fmt(r['dev'], '.1e')}", flush=True)
    if a.markdown:
        print(f"\n{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()} ({os.cpu_count()} cores), "
              f"{a.device}, {a.dtype}, "
              f"warp {wp.__version__}, {a.steps} steps ({', '.join(SLOW)}: {a.slow_steps}), median of {a.repeats} "
              f"repeats\n")
        print(f"| mesh | nodes | regime | solver | ms/step | CG it/step | factorisations/step | x {REFERENCE} | dev |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, n, t, regime, label, r in rows:
            print(f"| {name} | {n} | {regime} | {label} | {r['ms']:.2f} | {r['iterations']:.1f} | "
                  f"{r['factorizations']:.2f} | {fmt(r['ratio'], '.2f')} | {fmt(r['dev'], '.0e')} |")


if __name__ == "__main__":
    main()
