"""Design + certificate cost of the reduced observer against the sampled state feedback's.

The generated trunk (ws.trunk_robot, preset softrobots by default) with three position markers on
its axis (at 1/3, 2/3 and 99% of its length: p = 9 outputs), linearised at u = 0, with a modal
basis (r = 3 + 3, m = 8 cables). Times, in one run on one model:

- design_controller(lin, proj, dt): the sampled state feedback (the member's search, the exact
  lambda* bisection, the gain, its independent certificate);
- design_observer(lin, proj, ctrl): the lambda* bisection of the augmented condition's small SDP
  (one factorisation of the 4n-row Psi_0 per rate), the gain, and certify_output_feedback (two
  factorisations: the state feedback's block and the lifted one for the small Schur complement);
- kalman_observer(...): the baseline's gain and the check of its full-order loop.

Sparse LDL^T factorisations of 2n rows or more are counted (FactorCounter).

    python scripts/bench_observer.py [--preset softrobots] [--dt 0.01]
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import generated_trunk, modal_projection, timed_factorisations as timed  # noqa: E402

from warpsoft.cli import quiet_warp  # noqa: E402
from warpsoft.control.design import design_controller  # noqa: E402
from warpsoft.control.observer import design_observer, kalman_observer  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="softrobots", help="generated trunk preset (softrobots or paper)")
    ap.add_argument("--dt", type=float, default=0.01, help="the loop's step [s]")
    args = ap.parse_args(argv)
    quiet_warp()
    robot = generated_trunk(args.preset)
    length = float(robot.mesh.nodes[:, 2].max())
    for name, frac in (("mid1", 1 / 3), ("mid2", 2 / 3), ("tip", 0.99)):
        robot.add_marker(name, [0.0, 0.0, frac * length])
    lin = robot.linearize(np.zeros(robot.num_cables))
    proj = modal_projection(lin)
    n2 = 2 * lin.n
    print(f"# generated trunk ({args.preset}): {robot.num_nodes} nodes, 2n = {n2} states, m = {robot.num_cables}, "
          f"p = {lin.C.shape[0]} ({', '.join(lin.output_names)}), r = 6, dt = {args.dt:g} s; "
          f"{platform.machine()} {platform.processor() or ''}, {time.strftime('%Y-%m-%d')}")
    import cvxpy  # noqa: F401,E401  (imported before the clocks)

    ctrl, t_sf, f_sf = timed(lambda: design_controller(lin, proj, dt=args.dt), n2)
    ofb, t_ob, f_ob = timed(lambda: design_observer(lin, proj, ctrl), n2)
    kal, t_k, f_k = timed(lambda: kalman_observer(lin, proj, ctrl, process_noise=1e-8, measurement_noise=1e-8), n2)
    print(f"{'design':28s} {'wall [s]':>9s} {'factorisations':>14s} {'certified rate [1/s]':>21s} {'verified':>8s}")
    print(f"{'state feedback (sampled)':28s} {t_sf:9.2f} {f_sf:14d} {ctrl.certificate.rate:21.4g} "
          f"{str(ctrl.certificate.verified):>8s}")
    c = ofb.certificate
    print(f"{'observer (design_observer)':28s} {t_ob:9.2f} {f_ob:14d} {c.rate:21.4g} {str(c.verified):>8s}")
    c = kal.certificate
    print(f"{'Kalman baseline + check':28s} {t_k:9.2f} {f_k:14d} {c.rate:21.4g} {str(c.verified):>8s}"
          + ("" if c.verified else f"  ({c.details.get('reason')})"))
    i = ofb.info
    print(f"# observer: lambda* in [{i['max_decay']['lower']:.4g}, {i['max_decay']['upper']:.4g}] by "
          f"{i['max_decay']['tests']} small SDPs ({i['time_max_decay_s']:.2f} s), design + check "
          f"{i['time_design_s']:.2f} s; ||G||_2 = {np.linalg.norm(ofb.G, 2):.4g}; Kalman ||G||_2 = "
          f"{np.linalg.norm(kal.G, 2):.4g}")
    print(f"# observer (design + certificate) / state feedback design: {t_ob / t_sf:.2f}")
    return dict(state_feedback=t_sf, observer=t_ob, kalman=t_k)


if __name__ == "__main__":
    main()
