"""Benchmark: the direct full-size LMI (37) against the exact reduced method (warpsoft.control.lmi).

Part 1 (scaling curve): the largest certified rate lambda* of Theorem 2 on mass-spring chains of
2n = 100, 200, 400 states (m = 8 tendons, r = 3 + 3), by the direct 2n x 2n SDP (cvxpy; CVXOPT
if installed, else SCS) and by the reduced method (bisection with the exact test), medians of
--repeats runs, plus the reduced method's whole design (decay="max") with its certificate.

Part 2 (paper size): the reduced method alone, one design with decay="max" and its independent
certificate, on a linear model: ``--model model.npz`` (keys M_data, M_indices, M_indptr, M_shape
and the same for K, D, H: CSR parts; optional Vv, Vd, Wv, Wd) or, by default, a synthetic
clamped tetrahedral beam of 9288 states (m = 8 cables, r = 3 + 3). ``bench_model(lin,
proj)`` is the entry point for other scripts.

    python scripts/bench_lmi.py                      # both parts
    python scripts/bench_lmi.py --skip-full          # part 2 only
    python scripts/bench_lmi.py --model trunk.npz --eps 0.1
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import types

import numpy as np
import scipy.sparse as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

from warpsoft.control import lmi
from warpsoft.control.design import choose_eps, design_controller, lqr_gain  # noqa: E402


def _timed(f, *a, **k):
    t = time.perf_counter()
    out = f(*a, **k)
    return out, time.perf_counter() - t


def _median_time(f, repeats):
    times, out = [], None
    for _ in range(repeats):
        out, dt = _timed(f)
        times.append(dt)
    return out, statistics.median(times)


def load_model(path):
    """A linear model from an .npz of CSR parts (M_data, M_indices, M_indptr, M_shape, ...)."""
    z = np.load(path)
    mats = {}
    for k in ("M", "K", "D", "H"):
        if f"{k}_data" in z:
            mats[k] = sp.csr_matrix((z[f"{k}_data"], z[f"{k}_indices"], z[f"{k}_indptr"]),
                                    shape=tuple(z[f"{k}_shape"]))
        else:
            mats[k] = sp.csr_matrix(z[k])
    lin = types.SimpleNamespace(**mats, n=mats["M"].shape[0], m=mats["H"].shape[0])
    proj = None
    if all(k in z for k in ("Vv", "Vd")):
        from _systems import make_proj
        proj = make_proj(z["Vv"], z["Vd"], z["Wv"] if "Wv" in z else None,
                         z["Wd"] if "Wd" in z else None)
    return lin, proj


def bench_model(lin, proj, eps=None, backoff=0.9, margin=0.05, lqr=True, verbose=True):
    """The reduced method alone on one model: decay="max" design + certificate, timed.

    eps=None times :func:`choose_eps` separately and uses its choice. Returns a dict of
    timings and results (and prints a table when verbose)."""
    import cvxpy  # noqa: F401  (import cost is not the method's: ~1.5 s once per process)
    res = dict(n_states=2 * lin.n, m=lin.H.shape[0], r=proj.W.shape[1])
    if eps is None:
        ch, res["t_choose_eps"] = _timed(choose_eps, lin)
        eps = ch.eps
        res["eps_at_search_bound"] = ch.at_bound
    res["eps"] = eps
    ctrl, res["t_design_total"] = _timed(design_controller, lin, proj, eps=eps, decay="max",
                                         backoff=backoff, margin=margin)
    c = ctrl.certificate
    res.update(open_loop=ctrl.info["open_loop_decay"], lam_star=ctrl.info["max_decay"]["lower"],
               lam_star_upper=ctrl.info["max_decay"]["upper"], certified=ctrl.decay,
               margin=c.margin, verified=c.verified, t_max_decay=ctrl.info["time_max_decay_s"],
               t_gain=ctrl.info["time_design_s"], t_certificate=ctrl.info["time_certificate_s"],
               backward_error=c.details.get("backward_error_bound"), gain_norm=float(
                   np.linalg.norm(ctrl.L)))
    md, res["t_max_decay_fine"] = _timed(lmi.max_decay, lin, proj.W, eps, rtol=1e-6)
    res["lam_star_fine"] = (md.lower, md.upper)
    if lqr:
        lq, res["t_lqr"] = _timed(lqr_gain, lin, proj)
        res["lqr_full_order_stable"] = lq.certificate.details.get("full_order_stable")
        res["lqr_abscissa"] = lq.certificate.details.get("spectral_abscissa")
        res["lqr_stability_method"] = lq.certificate.details.get("stability_method")
        near, res["t_nearest"] = _timed(design_controller, lin, proj, eps=eps, decay="max",
                                        objective="nearest", target=lq.L, backoff=backoff,
                                        margin=margin)
        res["nearest_distance"] = float(np.linalg.norm(near.L - lq.L))
        res["lqr_norm"] = float(np.linalg.norm(lq.L))
        res["nearest_verified"] = near.certificate.verified
    if verbose:
        print(f"\nreduced method on a {res['n_states']}-state model (m = {res['m']}, "
              f"r = {res['r']}), eps = {eps:.4g}")
        rows = [("choose_eps (1-D search)", res.get("t_choose_eps")),
                ("lambda* (exact bracket)", res["t_max_decay"]),
                ("gain at backed-off lambda (SDP)", res["t_gain"]),
                ("independent certificate", res["t_certificate"]),
                ("design_controller total (decay='max')", res["t_design_total"])]
        for name, t in rows:
            if t is not None:
                print(f"  {name:40s} {t:8.3f} s")
        print("  (design_controller total includes the lambda* bracket, the gain and the "
              "certificate)")
        print(f"  open-loop rate {res['open_loop']:.6g}, lambda* in [{res['lam_star']:.6g}, "
              f"{res['lam_star_upper']:.6g}], certified {res['certified']:.6g} + margin "
              f"{res['margin']:.3g}, verified {res['verified']} (backward-error bound "
              f"{res['backward_error']:.2g})")
        lo, hi = res["lam_star_fine"]
        print(f"  lambda* to rtol 1e-6: [{lo:.8g}, {hi:.8g}] in {res['t_max_decay_fine']:.3f} s "
              f"(the design itself brackets it to rtol 1e-3 only)")
        if lqr:
            print(f"  LQR on the reduced model ({res['t_lqr']:.2f} s with its full-order check): "
                  f"full-order stable {res['lqr_full_order_stable']} (abscissa "
                  f"{res['lqr_abscissa']:.4g}) "
                  f"({res['lqr_stability_method']})")
            print(f"  nearest certified gain ({res['t_nearest']:.2f} s): distance "
                  f"{res['nearest_distance']:.3g} to the LQR gain (||L_lqr|| = "
                  f"{res['lqr_norm']:.3g}), verified {res['nearest_verified']}")
    return res


def part1(sizes, repeats, solver, full_max):
    from _systems import pod_like_basis, spring_chain
    import cvxpy  # noqa: F401
    print(f"direct full-size LMI ({solver}) vs the reduced method; medians of {repeats} runs")
    hdr = (f"{'2n':>5} {'full SDP [s]':>12} {'lambda* full':>14} {'reduced [s]':>12} "
           f"{'lambda* reduced':>16} {'rel diff':>9} {'design+cert [s]':>16}")
    print(hdr)
    rows = []
    for n2 in sizes:
        n = n2 // 2
        lin = spring_chain(n, m=8, alpha=0.2, beta=0.01, seed=n)
        proj = pod_like_basis(lin, 3, 3, seed=n)
        eps = 0.05
        md, t_red = _median_time(lambda: lmi.max_decay(lin, proj.W, eps, rtol=1e-7), repeats)
        if n2 <= full_max:
            (lam_f, _, st), t_full = _median_time(
                lambda: lmi.full_max_decay(lin, proj.W, eps, solver=solver, max_size=10 ** 6),
                1 if n2 >= 400 else repeats)
        else:
            lam_f, t_full, st = float("nan"), float("nan"), "skipped"
        _, t_des = _median_time(lambda: design_controller(lin, proj, eps=eps, decay="max"),
                                repeats)
        rel = abs(lam_f - md.lower) / abs(md.lower)
        print(f"{n2:5d} {t_full:12.3f} {lam_f:14.8g} {t_red:12.3f} {md.lower:16.8g} {rel:9.1e} "
              f"{t_des:16.3f}   ({st}; open loop {md.open_loop:.6g})")
        rows.append(dict(n_states=n2, t_full=t_full, lam_full=lam_f, t_reduced=t_red,
                         lam_reduced=md.lower, rel_diff=rel, t_design=t_des, status=st))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 200, 400])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--solver", default=None, help="CVXOPT or SCS (default: CVXOPT if installed)")
    ap.add_argument("--full-max", type=int, default=400, help="largest 2n for the direct SDP")
    ap.add_argument("--skip-full", action="store_true", help="part 2 only")
    ap.add_argument("--model", default=None, help=".npz of CSR parts (M, K, D, H)")
    ap.add_argument("--eps", type=float, default=None, help="eps (default: choose_eps)")
    ap.add_argument("--beam", type=int, nargs=3, default=[6, 6, 44],
                    help="synthetic beam nodes nx ny nz (default 9288 states)")
    ap.add_argument("--no-lqr", action="store_true")
    ap.add_argument("--skip-model", action="store_true", help="part 1 only")
    ap.add_argument("--trunk", default=None, metavar="PRESET",
                    help="part 2 on the generated trunk (e.g. 'paper': ~1550 nodes), POD 3+3 from nonlinear "
                         "snapshots (their simulation is not timed)")
    args = ap.parse_args(argv)
    solver = args.solver or lmi._sdp_solver()
    if not args.skip_full:
        part1(args.sizes, args.repeats, solver, args.full_max)
    if args.skip_model:
        return
    if args.trunk:
        import warpsoft as ws
        from _common import generated_trunk
        from warpsoft.reduction.snapshots import chirp, step_release
        robot = generated_trunk(args.trunk)
        lin = robot.linearize()
        m = robot.num_cables
        snaps = ws.collect_snapshots(robot, lin, progress=False, excitations=[
            step_release(c, m, 0.2, 0.5, 0.5) for c in range(m)] + [chirp(m, 0.2, 2.0)])
        proj = ws.pod(snaps, 3, 3)
        print(f"trunk preset {args.trunk!r}: {robot.num_nodes} nodes, {robot.mesh.num_tets} tets, "
              f"{snaps.num_snapshots} snapshots")
    elif args.model:
        lin, proj = load_model(args.model)
    else:
        from _systems import tet_beam
        nx, ny, nz = args.beam
        lin = tet_beam(nx, ny, nz, size=(0.03, 0.03, 0.03 * (nz - 1) / (nx - 1)), m=8, seed=0)
        proj = None
    if proj is None:
        from _systems import pod_like_basis
        proj = pod_like_basis(lin, 3, 3)
    bench_model(lin, proj, eps=args.eps, lqr=not args.no_lqr)


if __name__ == "__main__":
    main()
