"""Design + certificate cost of the certified controllers, continuous and sampled.

For a trunk (the generated one at a preset, or the SOFA mesh), linearised at its equilibrium,
with a modal basis (r = r_v + r_d = 3 + 3, m = 8 cables): the wall time of design_controller
(the Lyapunov member's search on the surrogate, the exact lambda* bisection, the gain, the
independent certificate) and the number of sparse factorisations of the 2n x 2n pencil's size
or larger it makes, beside one scipy `splu` of the 2n x 2n Lyapunov matrix measured in the same
run (the unit the issue's budget counts in). Medians of --repeats.

    python scripts/bench_certified.py [--preset paper] [--sofa] [--dt 0.01] [--repeats 1]
"""
from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FactorCounter, generated_trunk, modal_projection, shared_trunk  # noqa: E402

from warpsoft.cli import quiet_warp  # noqa: E402
from warpsoft.control.design import design_controller  # noqa: E402
from warpsoft.control.lyapunov import Lyapunov  # noqa: E402


def measure(lin, proj, dt, repeats):
    n2 = 2 * lin.n
    P = Lyapunov(5.0).P(lin).tocsc()
    t_splu = statistics.median(_timed(lambda: spla.splu(P)) for _ in range(3))
    walls, counts, ctrl = [], [], None
    for _ in range(repeats):
        with FactorCounter(n2) as fc:
            t = time.perf_counter()
            ctrl = design_controller(lin, proj, dt=dt)
            walls.append(time.perf_counter() - t)
        counts.append(fc.count)
    return dict(wall=statistics.median(walls), factorisations=int(statistics.median(counts)), splu=t_splu,
                search=ctrl.info["lyapunov_choice"]["seconds"], rate=ctrl.certificate.rate,
                open_loop=ctrl.info["open_loop_decay"], verified=ctrl.certificate.verified)


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="softrobots", help="generated trunk preset (softrobots or paper)")
    ap.add_argument("--sofa", action="store_true", help="the SOFA trunk mesh from ../shared instead")
    ap.add_argument("--dt", type=float, default=0.01, help="the sampled design's step [s]")
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)
    quiet_warp()
    robot = shared_trunk() if args.sofa else generated_trunk(args.preset)
    lin = robot.linearize(np.zeros(robot.num_cables))
    proj = modal_projection(lin)
    name = "SOFA trunk mesh" if args.sofa else f"generated trunk ({args.preset})"
    print(f"# {name}: {robot.num_nodes} nodes, 2n = {2 * lin.n} states, m = {robot.num_cables}, r = 6; "
          f"{platform.machine()} {platform.processor() or ''}, {time.strftime('%Y-%m-%d')}")
    print(f"{'design':12s} {'wall [s]':>9s} {'search [s]':>10s} {'factorisations':>14s} {'splu [s]':>9s} "
          f"{'wall/splu':>9s} {'certified':>9s} {'open loop':>9s} {'verified':>8s}")
    rows = {}
    for label, dt in (("continuous", None), (f"dt={args.dt:g}", args.dt)):
        r = rows[label] = measure(lin, proj, dt, args.repeats)
        print(f"{label:12s} {r['wall']:9.2f} {r['search']:10.2f} {r['factorisations']:14d} {r['splu']:9.3f} "
              f"{r['wall'] / r['splu']:9.0f} {r['rate']:9.4g} {r['open_loop']:9.4g} {str(r['verified']):>8s}")
    c, s = rows["continuous"], rows[f"dt={args.dt:g}"]
    print(f"# sampled / continuous wall time: {s['wall'] / c['wall']:.2f}")
    return rows


if __name__ == "__main__":
    main()
