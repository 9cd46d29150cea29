"""Reduction error of the cable-to-tip step response: POD, modal and second-order
balanced truncation (SOBT), at several reduced orders.

Error = ||y_r - y|| / ||y|| over t in [0, T], y the tip displacement of the full
linear model under a 0.1 N step on cable 0 (trapezoid rule, dt = 0.01 s), y_r
the reduced model's with the same scheme. POD comes from nonlinear snapshots
(step-and-release of each cable, one chirp). SOBT is dense and runs only where
n <= --sobt-max (it needs the full Gramians).

    python scripts/bench_reduction.py [--preset paper | --resolution 2 12] [--orders 2 3 4 6]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import warpsoft as ws
from warpsoft.reduction.snapshots import chirp, step_release

from _common import generated_trunk as trunk_robot


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="softrobots")
    ap.add_argument("--resolution", type=int, nargs=2, default=None)
    ap.add_argument("--orders", type=int, nargs="*", default=[1, 2, 3, 4, 6])
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--sobt-max", type=int, default=600)
    a = ap.parse_args(argv)
    robot = trunk_robot(a.preset, a.resolution)
    lin = robot.linearize()
    m = robot.num_cables
    snaps = ws.collect_snapshots(robot, lin, progress=False,
                                 excitations=[step_release(c, m, 0.2, 0.5, 0.5) for c in range(m)] + [chirp(m, 0.2, 2.0)])
    t = np.arange(0.0, a.duration + 1e-12, 0.01)
    y = lin.step_response(t, amplitude=0.1).y
    ny = np.linalg.norm(y)
    print(f"# {time.strftime('%Y-%m-%d')}; trunk {robot.num_nodes} nodes, n = {lin.n}, output: tip node "
          f"{lin.output_nodes.tolist()}, 0.1 N step on cable 0 for {a.duration} s; {snaps.num_snapshots} snapshots")
    print("| r_v = r_d | POD (euclidean) | POD (mass) | modal | SOBT |")
    print("| --- | --- | --- | --- | --- |")
    for r in a.orders:
        errs = []
        for make in (lambda: ws.pod(snaps, r, r), lambda: ws.pod(snaps, r, r, inner_product="mass", M=lin.M),
                     lambda: ws.modal(lin, r, r), lambda: ws.sobt(lin, r) if lin.n <= a.sobt_max else None):
            try:
                proj = make()
                if proj is None:
                    errs.append("n > --sobt-max")
                    continue
                red = proj.reduce(lin)
                yr = red.step_response(t, amplitude=0.1, method="trapezoid").y
                errs.append(f"{np.linalg.norm(yr - y) / ny:.3g}")
            except Exception as exc:  # report, keep going: a reductor may refuse an order
                errs.append(f"error: {type(exc).__name__}")
        print(f"| {r} | " + " | ".join(errs) + " |")


if __name__ == "__main__":
    main()
