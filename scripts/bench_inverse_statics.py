"""Benchmark: one inverse-statics solve against one static equilibrium, for the ~700-node trunk.

The generated trunk (`ws.trunk_robot()`, preset "softrobots": 702 nodes, 8 cables) and, with
--trunk shared or both, the SoftRobots trunk of ../shared (709 nodes, `ws.softrobots_trunk`),
each with one effector on its axis at the tip. The target is where the tip sits at the equilibrium under known
tensions u_true (so it is reachable). Timed, each the median of --repeat runs on the same robot
(its host model built before the clock):

- one static equilibrium `robot.equilibrium(u_true)` from the rest shape;
- one inverse-statics solve `ws.inverse_statics(robot, tip, target, u_max=...)` from u = 0 (its
  first equilibrium, from the rest shape, included);
- for reference, one static equilibrium at u = 0 from the rest shape (cheaper: no cable term in
  the tangent).

The goal (issue 26) is an inverse solve within 10 equilibrium solves' time.

    python scripts/bench_inverse_statics.py [--trunk generated|shared|both] [--repeat 3] [--u-max 2.0]
"""
from __future__ import annotations

import argparse
import importlib
import os
import platform
import subprocess
import time

import numpy as np
import warp as wp

import warpsoft as ws

#: the tensions that make the target [N] (cables L0..L3, S0..S3 of the SoftRobots layout)
U_TRUE = (0.3, 0.1, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0)


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(os.path.abspath(__file__)), check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def bench(robot, label, repeat, u_max):
    """Time the solves of the module docstring on `robot`; print the markdown rows."""
    robot.host_model()
    lo, hi = robot.mesh.bounds()
    centre = 0.5 * (lo + hi)
    tip = ws.embed_points(robot.mesh, [[centre[0], centre[1], lo[2] + 0.999 * (hi[2] - lo[2])]], names=["tip"])
    u_true = np.asarray(U_TRUE[:robot.num_cables], dtype=np.float64)
    eq_times, eq_its, rest_times, rest_its, inv_times, results = [], [], [], [], [], []
    target = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        eq = robot.equilibrium(u_true)
        eq_times.append(time.perf_counter() - t0)
        eq_its.append(eq.iterations)
        if target is None:
            target = tip.positions(eq.positions)
        t0 = time.perf_counter()
        res = ws.inverse_statics(robot, tip, target, u_max=u_max)
        inv_times.append(time.perf_counter() - t0)
        results.append(res)
        t0 = time.perf_counter()
        rest_its.append(robot.equilibrium().iterations)
        rest_times.append(time.perf_counter() - t0)
    t_eq, t_inv, t_rest = (float(np.median(t)) for t in (eq_times, inv_times, rest_times))
    res = results[int(np.argsort(inv_times)[len(inv_times) // 2])]
    tm = res.timings
    name = f"{label}, {robot.num_nodes} nodes"
    print(f"| {name} | equilibrium at u_true from rest | {t_eq:.2f} | {int(np.median(eq_its))} | 1 | **1.00** |")
    print(f"| {name} | inverse statics: {res.iterations} QP steps (equilibria {tm['equilibrium']:.2f} s, "
          f"sensitivities {tm['sensitivity']:.2f} s, QPs {tm['qp']:.2f} s); residual {res.residual_max_m:.2g} m | "
          f"{t_inv:.2f} | {res.newton_iterations} | {res.equilibrium_solves} | **{t_inv / t_eq:.2f}** |")
    print(f"| {name} | equilibrium at u = 0 from rest (reference) | {t_rest:.2f} | {int(np.median(rest_its))} | 1 | "
          f"{t_rest / t_eq:.2f} |")
    return dict(label=name, ratio=t_inv / t_eq, result=res)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trunk", choices=["generated", "shared", "both"], default="generated")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--u-max", type=float, default=2.0, help="upper tension bound of every cable [N]")
    a = ap.parse_args(argv)
    importlib.import_module("cvxpy")  # before the clock: a one-off cost of the first QP

    robots = []
    if a.trunk in ("generated", "both"):
        robots.append(("generated trunk", ws.trunk_robot()))
    if a.trunk in ("shared", "both"):
        from _common import have_shared, shared_trunk

        if have_shared():
            robots.append(("SoftRobots trunk (shared)", shared_trunk()))
        else:
            print("# the SoftRobots trunk of ../shared is not there: skipped")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"# {time.strftime('%Y-%m-%d')}, {platform.machine()} ({os.cpu_count()} cores, load average "
          f"{load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}), warp {wp.__version__}, commit {commit()}; "
          f"u_true = {list(U_TRUE)} N, u_max = {a.u_max:g} N; median of {a.repeat}")
    print("| trunk | solve | median [s] | Newton iterations | equilibrium solves | x equilibrium at u_true |")
    print("| --- | --- | --- | --- | --- | --- |")
    out = [bench(robot, label, a.repeat, a.u_max) for label, robot in robots]
    for o in out:
        r = o["result"]
        print(f"# {o['label']}: {r.message}; u = {np.round(r.u, 6).tolist()} N; goal <= 10 equilibrium solves: "
              f"{'met' if o['ratio'] <= 10 else 'MISSED'} ({o['ratio']:.2f})")


if __name__ == "__main__":
    main()
