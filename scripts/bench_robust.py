"""Robust design over a box of materials against the nominal design, on a trunk, in one run.

The generated trunk (or the SOFA mesh), linearised at its equilibrium, with a modal basis (r = 3 + 3,
m = 8 cables): design_controller (the nominal sampled design at --dt) and robust_design over the box
E +-20%, density +-10%, Rayleigh a, b +-50% (2^4 vertices; change them with the options), each with its
wall time, its sparse factorisations of the 2n x 2n pencil's size or larger, and its certified rate;
the ratios robust / nominal are the issue's figures (time: within 6x; rate: at least 0.7). The least-
damped vertex's own design is measured too: what the family certifies at the box's weakest corner
alone bounds what one gain can certify over the whole box.

    python scripts/bench_robust.py [--sofa] [--dt 0.01] [--young 0.2 --density 0.1 --damping 0.5]
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import generated_trunk, modal_projection, shared_trunk, timed_factorisations as timed  # noqa: E402

from warpsoft.cli import quiet_warp  # noqa: E402
from warpsoft.control.design import design_controller  # noqa: E402
from warpsoft.control.robust import ParameterBox, robust_design, scaled_model  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sofa", action="store_true", help="the SOFA trunk mesh from ../shared instead")
    ap.add_argument("--dt", type=float, default=0.01, help="the sampled designs' step [s]")
    ap.add_argument("--young", type=float, default=0.2)
    ap.add_argument("--density", type=float, default=0.1)
    ap.add_argument("--damping", type=float, default=0.5, help="relative uncertainty of Rayleigh a and b")
    ap.add_argument("--modes", type=int, default=3, help="modal basis size per block (r = 2 x modes)")
    ap.add_argument("--backoff", type=float, default=None, help="the robust design's backoff (default its own)")
    args = ap.parse_args(argv)
    quiet_warp()
    robot = shared_trunk() if args.sofa else generated_trunk()
    lin = robot.linearize(np.zeros(robot.num_cables))
    proj = modal_projection(lin, args.modes, args.modes)
    box = ParameterBox.relative(young=args.young, density=args.density, rayleigh_mass=args.damping,
                                rayleigh_stiffness=args.damping)
    n2 = 2 * lin.n
    name = "SOFA trunk mesh" if args.sofa else "generated trunk"
    print(f"# {name}: {robot.num_nodes} nodes, 2n = {n2}, m = {robot.num_cables}, r = {2 * args.modes}, dt = {args.dt:g} s; box "
          f"{box.as_dict()} ({len(box.vertices())} vertices); {platform.machine()} {platform.processor() or ''}, "
          f"{time.strftime('%Y-%m-%d')}")
    nominal, t_nom, f_nom = timed(lambda: design_controller(lin, proj, dt=args.dt), n2)
    kw = {} if args.backoff is None else dict(backoff=args.backoff)
    robust, t_rob, f_rob = timed(lambda: robust_design(lin, proj, box, dt=args.dt, nominal=nominal, **kw), n2)
    weak = scaled_model(lin, box.vertices()[box.least_damped()])
    corner, t_w, f_w = timed(lambda: design_controller(weak, proj, dt=args.dt), n2)
    print(f"{'design':28s} {'wall [s]':>9s} {'factorisations':>14s} {'certified [1/s]':>15s} {'lambda* [1/s]':>13s} "
          f"{'verified':>8s}")
    for label, c, t, f in (("nominal (nominal robot)", nominal, t_nom, f_nom), ("robust (whole box)", robust, t_rob, f_rob),
                           ("least-damped vertex alone", corner, t_w, f_w)):
        print(f"{label:28s} {t:9.1f} {f:14d} {c.certificate.rate:15.4g} {c.info['max_decay']['lower']:13.4g} "
              f"{str(c.certificate.verified):>8s}")
    print(f"# robust / nominal: time {t_rob / t_nom:.2f}x, certified rate {robust.certificate.rate / nominal.certificate.rate:.2f}; "
          f"least-damped vertex alone / nominal rate {corner.certificate.rate / nominal.certificate.rate:.2f}")
    return dict(nominal=(t_nom, f_nom, nominal.certificate.rate), robust=(t_rob, f_rob, robust.certificate.rate))


if __name__ == "__main__":
    main()
