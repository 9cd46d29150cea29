"""Output feedback on the trunk: the certified reduced observer in the loop (issue 25 parts 2-4).

The trunk of scenes/trunk.py (generated, or --mesh/--cables), linearised at u0 = 0, reduced
(r = 3 + 3) on its lowest modes (default; --basis pod: scenes/trunk.py's POD), its certified sampled state feedback (design_controller(..., dt)) and, on top, reduced
observers certified on the full-order augmented loop (warpsoft.control.observer.design_observer),
run as per-step device kernels (warpsoft.control.output_feedback.ObserverFeedback). The release of
scenes/trunk.py: the equilibrium with cable 0 pulled by 0.3 N, then released. Runs from that start:

    open_loop                  u = u0
    state_feedback             the certified sampled state feedback (it reads the full state)
    output_feedback            the observer on a tip marker and two markers along the body (0.1 mm noise)
    output_feedback_encoders   the observer on the eight cable encoders alone (0.05 mm noise), or its
                               refusal (unobservable reduced modes, or no certified gain: then the
                               weakest-seen modes, PBH sigma < 1e-3, are in metrics.json)
    output_feedback_noise10x   the markers' observer with ten times the noise (1 mm)
    kalman                     the steady-state Kalman gain of the reduced model on the markers (if
                               its augmented loop is certified; else reported as refused, not run)

Each observer starts from xi_0 = 0 (it does not know the start). Its estimation error is
e_k = xi_k - W^T x_k, x_k the true (simulated) state. metrics.json, a table, norms.png (||d||,
||v||) and estimation_error.png.

    python scenes/trunk_output_feedback.py [--quick] [--out out/trunk_output_feedback]
    python scenes/trunk_output_feedback.py --mesh ../shared/meshes/softrobots-trunk/trunk.vtk \
        --cables ../shared/meshes/softrobots-trunk/trunk_cables.json --scale 1e-3
    --bench: also the per-step cost of the observer's kernels against the state feedback's step
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import warpsoft as ws
from warpsoft.cli import check_scene_args, json_default, scene_main
from warpsoft.control.design import design_controller
from warpsoft.control.feedback import StateFeedback
from warpsoft.control.observer import design_observer, kalman_observer
from warpsoft.control.output_feedback import ObserverFeedback
from warpsoft.errors import CertificateFailed, LMIInfeasible, Unobservable
from warpsoft.io import metrics
from warpsoft.io import plots
from warpsoft.robots import read_sofa_cables

QUICK_RESOLUTION = (2, 12)
MARKER_FRACTIONS = (("tip", 1.0), ("upper", 2.0 / 3.0), ("lower", 1.0 / 3.0))

RUNS = ("open_loop", "state_feedback", "output_feedback", "output_feedback_encoders", "output_feedback_noise10x",
        "kalman")


def parser():
    p = argparse.ArgumentParser(prog="trunk_output_feedback", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="Warp device: cpu (default) or cuda:0")
    p.add_argument("--out", default="out/trunk_output_feedback", help="output folder (created)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated time of each run [s]")
    p.add_argument("--dt", type=float, default=0.01, help="time step [s] (the controllers' sampling time)")
    p.add_argument("--mesh", default=None, help="a volume mesh (.vtk/.vtu/.msh/.mesh) instead of the generated trunk")
    p.add_argument("--scale", type=float, default=None, help="metres per unit of --mesh and --cables")
    p.add_argument("--cables", default=None, help="JSON of cable routings {name: {all_points, indices_used}}")
    p.add_argument("--preset", default="softrobots", help="generated trunk resolution: softrobots (~700 nodes) or paper")
    p.add_argument("--r-v", type=int, default=3, help="POD velocity modes")
    p.add_argument("--r-d", type=int, default=3, help="POD displacement modes")
    p.add_argument("--release-cable", type=int, default=0, help="cable pulled for the initial shape")
    p.add_argument("--release-tension", type=float, default=0.3, help="its extra tension [N]")
    p.add_argument("--marker-noise", type=float, default=1e-4, help="markers' noise std [m]")
    p.add_argument("--encoder-noise", type=float, default=5e-5, help="encoders' noise std [m]")
    p.add_argument("--basis", default="modal", choices=["modal", "pod"],
                   help="reduced basis: the lowest modes of (K, M), M-orthonormal (default; the observer's certificate "
                        "needs the error equation's basis residual small) or scenes/trunk.py's mass POD")
    p.add_argument("--snapshot-amplitude", type=float, default=0.2, help="tension amplitude of the POD excitations [N]")
    p.add_argument("--no-kalman", action="store_true", help="skip the Kalman baseline")
    p.add_argument("--bench", action="store_true", help="also time the observer's per-step kernels (200 steps)")
    p.add_argument("--seed", type=int, default=0, help="the sensors' noise seed")
    p.add_argument("--quick", action="store_true", help="a small, fast version (coarse mesh, short snapshots)")
    p.add_argument("--no-progress", action="store_true")
    return p


def build_robot(args, sensors=None, noise=0.0):
    """scenes/trunk.py's trunk, with `sensors`: "markers" (tip and two along the body) or "encoders" (one
    per cable), each with noise std `noise` [m]."""
    cables = None
    if args.mesh:
        mesh = ws.TetMesh.load(args.mesh, scale=args.scale)
        if args.cables:
            cables = read_sofa_cables(args.cables, scale=mesh.metadata["scale"])
    else:
        mesh = ws.mesh.trunk(resolution=QUICK_RESOLUTION) if args.quick else ws.mesh.trunk(preset=args.preset)
    robot = ws.trunk_robot(mesh, cables=cables)
    if sensors == "markers":
        for name, point in marker_points(robot):
            robot.add_marker(name, point, noise_std=noise)
    elif sensors == "encoders":
        for c in robot.cables:
            robot.add_cable_sensor(f"enc_{c.name}", c.name, noise_std=noise)
    return robot


def marker_points(robot):
    """Rest positions of the markers: the mesh node nearest the body's axis at each fraction of its length
    (the axis from the fixed base's centroid to the farthest node; a node is always inside the body)."""
    X = robot.mesh.nodes
    base = X[robot.fixed_nodes].mean(axis=0)
    far = X[np.argmax(np.linalg.norm(X - base, axis=1))]
    axis = (far - base) / np.linalg.norm(far - base)
    s = (X - base) @ axis
    length = s.max()
    out = []
    for name, f in MARKER_FRACTIONS:
        sl = np.abs(s - f * length) <= 0.05 * length
        centre = X[sl].mean(axis=0) if sl.any() else base + f * length * axis
        if f == 1.0:
            centre = X[s >= 0.97 * length].mean(axis=0)
        out.append((name, X[np.argmin(np.linalg.norm(X - centre, axis=1))].copy()))
    return out


def modal_projection(lin, r_v=3, r_d=3):
    """The lowest r_v, r_d modes of (K, M), M-orthonormal, as a mass-inner-product Projection (as
    scripts/bench_observer.py)."""
    import scipy.sparse.linalg as spla
    w, Phi = spla.eigsh(lin.K.tocsc(), k=max(r_v, r_d), M=lin.M.tocsc(), sigma=0.0, which="LM",
                        v0=np.random.default_rng(0).standard_normal(lin.n))
    Phi = Phi[:, np.argsort(w)]
    Phi = Phi / np.sqrt(np.einsum("ij,ij->j", Phi, lin.M @ Phi))
    Vv, Vd = Phi[:, :r_v], Phi[:, :r_d]
    return ws.Projection(Vv, Vd, lin.M @ Vv, lin.M @ Vd, inner_product="mass")


def weak_modes(lin, proj, dt, tol=1e-3):
    """The reduced modes the sensors see least (PBH sigma below `tol`; Unobservable's test is 1e-8): for
    a refusal that is not unobservability, which modes are nearly so."""
    from warpsoft.control.observer import discrete_reduced_model, unobservable_modes
    A_d, _ = discrete_reduced_model(lin, proj, dt)
    rv, rd = proj.Vv.shape[1], proj.Vd.shape[1]
    V = np.zeros((2 * lin.n, rv + rd))
    V[:lin.n, :rv], V[lin.n:, rv:] = proj.Vv, proj.Vd
    C = lin.C.toarray()
    names = [f"v{i + 1}" for i in range(rv)] + [f"d{i + 1}" for i in range(rd)]
    modes = unobservable_modes(A_d, C @ V, dt, tol=tol, coordinate_names=names,
                               row_scale=np.linalg.norm(C, axis=1) * np.linalg.norm(V, 2))
    return [dict(continuous=[md["continuous"].real, md["continuous"].imag], sigma=float(md["sigma"]),
                 coordinates=md["coordinates"]) for md in modes]


def _x_history(tr, lin):
    T = len(tr.times)
    v = tr.velocities.reshape(T, -1)[:, lin.free_dofs]
    d = (tr.positions.reshape(T, -1) - lin.q0[None])[:, lin.free_dofs]
    return v, d


def run_experiment(args, log=print):
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    timings = {}
    t0 = time.perf_counter()
    robot_m = build_robot(args, "markers", args.marker_noise)
    check_scene_args(args, robot_m)
    robot_e = build_robot(args, "encoders", args.encoder_noise)
    robot_10 = build_robot(args, "markers", 10 * args.marker_noise)
    m = robot_m.num_cables
    u0 = np.zeros(m)
    lin = robot_m.linearize(u0)
    lin_e = robot_e.linearize(u0)
    timings["linearize_s"] = time.perf_counter() - t0
    log(f"trunk: {robot_m.num_nodes} nodes, {robot_m.mesh.num_tets} tets, {m} cables, n = {lin.n} free DOFs; "
        f"markers {[s.name for s in robot_m.sensors]} (noise {args.marker_noise:g} m), {m} encoders "
        f"(noise {args.encoder_noise:g} m)")

    t = time.perf_counter()
    if args.basis == "modal":
        proj = modal_projection(lin, args.r_v, args.r_d)
    else:
        amp = args.snapshot_amplitude
        exc = None
        if args.quick:
            from warpsoft.reduction.snapshots import chirp, step_release
            exc = [step_release(args.release_cable, m, amp, 0.5, 0.5), chirp(m, amp, duration=1.0)]
        snaps = ws.collect_snapshots(robot_m, lin, excitations=exc, amplitude=amp, dt=args.dt, device=args.device,
                                     progress=progress)
        proj = ws.pod(snaps, r_v=args.r_v, r_d=args.r_d, inner_product="mass", M=lin.M)
    timings["basis_s"] = time.perf_counter() - t

    t = time.perf_counter()
    ctrl = design_controller(lin, proj, decay="max", u0=u0, dt=args.dt)
    timings["design_state_feedback_s"] = time.perf_counter() - t
    log(f"state feedback: certified rate {ctrl.certificate.rate:.4g} 1/s (verified {ctrl.certificate.verified}), "
        f"{timings['design_state_feedback_s']:.1f} s")
    observers, refusals = {}, {}
    t = time.perf_counter()
    observers["output_feedback"] = design_observer(lin, proj, ctrl)
    timings["design_output_feedback_s"] = time.perf_counter() - t
    t = time.perf_counter()
    try:
        observers["output_feedback_encoders"] = design_observer(lin_e, proj, ctrl)
    except Unobservable as e:
        refusals["output_feedback_encoders"] = dict(reason="unobservable", message=str(e), modes=[
            dict(eigenvalue=[mm["eigenvalue"].real, mm["eigenvalue"].imag], coordinates=mm["coordinates"],
                 sigma=mm["sigma"]) for mm in (e.args[1] if len(e.args) > 1 else [])])
    except (LMIInfeasible, CertificateFailed) as e:
        refusals["output_feedback_encoders"] = dict(reason=type(e).__name__, message=str(e),
                                                    weakly_observable_modes=weak_modes(lin_e, proj, args.dt))
    timings["design_output_feedback_encoders_s"] = time.perf_counter() - t
    observers["output_feedback_noise10x"] = observers["output_feedback"]   # same sensors, same certified design
    if not args.no_kalman:
        t = time.perf_counter()
        r = proj.Wv.shape[1] + proj.Wd.shape[1]
        k = kalman_observer(lin, proj, ctrl, process_noise=np.full(r, 1e-8),
                            measurement_noise=np.full(lin.C.shape[0], args.marker_noise ** 2))
        timings["design_kalman_s"] = time.perf_counter() - t
        if k.certificate.verified:
            observers["kalman"] = k
        else:
            refusals["kalman"] = dict(reason="not certified", message=k.certificate.method,
                                      details=k.certificate.details.get("reason"))
    for name, o in observers.items():
        log(f"  {name}: certified rate {o.certificate.rate:.4g} 1/s (verified {o.certificate.verified}), "
            f"||G|| = {np.linalg.norm(o.G):.3g}")
    for name, rr in refusals.items():
        log(f"  {name}: refused ({rr['reason']}): {rr['message'][:300]}")

    u_pull = u0.copy()
    u_pull[args.release_cable] += args.release_tension
    q_start = robot_m.equilibrium(u_pull, guess=lin.q0.reshape(-1, 3)).positions
    n_steps = int(round(args.duration / args.dt))
    robots = dict(open_loop=robot_m, state_feedback=robot_m, output_feedback=robot_m,
                  output_feedback_encoders=robot_e, output_feedback_noise10x=robot_10, kalman=robot_m)
    results, plot_runs, err_runs = {}, {}, {}
    for name in RUNS:
        if name in refusals:
            results[name] = dict(refused=True, **refusals[name])
            continue
        if name == "kalman" and args.no_kalman:
            continue
        sim = ws.Simulator(robots[name], dt=args.dt, device=args.device, initial_positions=q_start,
                           sensor_seed=args.seed)
        obs = None
        if name == "open_loop":
            source = u0
        elif name == "state_feedback":
            source = StateFeedback(sim, ctrl.L, ctrl.Wv, ctrl.Wd, lin.free_dofs, lin.q0, u0)
        else:
            source = obs = ObserverFeedback(sim, observers[name], history=n_steps)
        t = time.perf_counter()
        tr = sim.run(args.duration, tensions=source, progress=progress)
        wall = time.perf_counter() - t
        v, d = _x_history(tr, lin)
        s = metrics.summary(tr.times, d, v, tr.tensions, u0=u0)
        res = dict(settling_time_s=s["settling_time_s"], settled=s["settled"], overshoot=s["overshoot"],
                   oscillations=s["oscillations"], peak_abs_du_N=s.get("peak_abs_du_N"),
                   d0_norm_m=s["d0_norm_m"], final_d_norm_m=s["final_d_norm_m"], simulation_wall_s=wall,
                   saturated_steps=int(tr.info.get("saturated_steps", 0)))
        if name == "state_feedback":
            res.update(certified_rate=ctrl.certificate.rate, certificate_verified=bool(ctrl.certificate.verified))
        elif name == "open_loop":
            res.update(certified_rate=None, certificate_verified=None)
        else:
            o = observers[name]
            xt = np.hstack([v, d]) @ o.W                          # W^T x_k, the true reduced state
            est = obs.estimates()
            e = np.linalg.norm(est - xt, axis=1)
            xn = np.linalg.norm(xt, axis=1)
            res.update(certified_rate=o.certificate.rate, certificate_verified=bool(o.certificate.verified),
                       observer_kind=o.kind, gain_norm=float(np.linalg.norm(o.G)),
                       estimation_error=dict(initial=float(e[0]), peak=float(e.max()), final=float(e[-1]),
                                             final_over_state=float(e[-1] / max(xn[-1], 1e-300)),
                                             mean_last_second=float(e[-int(round(1 / args.dt)):].mean()),
                                             history_every_10=e[::10].tolist()),
                       noise_std_m=float(ws.sim.sensors.noise_std(robots[name].sensors).max()))
            err_runs[name] = (tr.times, e, xn)
        results[name] = res
        plot_runs[name] = dict(times=tr.times, d_norm=np.linalg.norm(d, axis=1), v_norm=np.linalg.norm(v, axis=1))
        log(f"  {name:26s} settles in {s['settling_time_s']:6.2f} s ({wall:.1f} s wall)")

    plots.plot_norms(plot_runs, out / "norms.png", log=True)
    _plot_errors(err_runs, out / "estimation_error.png")
    goals = _goals(results)
    summary = dict(runs=results, goals=goals, timings=timings,
                   model=dict(basis=args.basis, nodes=robot_m.num_nodes, tets=robot_m.mesh.num_tets, cables=m, n=lin.n,
                              r_v=args.r_v, r_d=args.r_d, dt=args.dt, duration=args.duration, device=args.device,
                              mesh=args.mesh or ("quick" if args.quick else f"ws.mesh.trunk(preset={args.preset!r})"),
                              markers={s.name: s.point.tolist() for s in robot_m.sensors},
                              marker_noise_m=args.marker_noise, encoder_noise_m=args.encoder_noise,
                              release=dict(cable=args.release_cable, tension=args.release_tension)))
    if args.bench:
        summary["per_step_cost"] = bench(robot_m, lin, ctrl, observers["output_feedback"], q_start, args, log)
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=json_default))
    log(summary_table(results))
    log(f"goals: {json.dumps(goals)}")
    return summary


def _goals(results):
    sf, ol, of = (results.get(k, {}) for k in ("state_feedback", "open_loop", "output_feedback"))
    g = {}
    if "settling_time_s" in of and "settling_time_s" in sf and "settling_time_s" in ol:
        g["output_over_state_feedback_settling"] = of["settling_time_s"] / sf["settling_time_s"]
        g["within_25pct_of_state_feedback"] = bool(of["settling_time_s"] <= 1.25 * sf["settling_time_s"])
        g["open_loop_over_output_feedback_settling"] = ol["settling_time_s"] / of["settling_time_s"]
        g["at_least_1.5x_faster_than_open_loop"] = bool(ol["settling_time_s"] >= 1.5 * of["settling_time_s"])
    return g


def _plot_errors(err_runs, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if not err_runs:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, (t, e, xn) in err_runs.items():
        ax.semilogy(t, np.maximum(e, 1e-16), label=f"{name}: ||xi - W^T x||")
    t, e, xn = next(iter(err_runs.values()))
    ax.semilogy(t, np.maximum(xn, 1e-16), "k--", lw=0.8, label="||W^T x|| (output_feedback run)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("reduced coordinates")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bench(robot, lin, ctrl, ofb, q_start, args, log, steps=200):
    """Median per-step wall time of 200 steps with the state feedback and with the observer on the same
    robot and start, and of the observer's kernels alone (update_tensions)."""
    import warp as wp
    out = {}
    for name in ("state_feedback", "observer", "observer_noisefree"):
        sim = ws.Simulator(robot, dt=args.dt, device=args.device, initial_positions=q_start, sensor_seed=args.seed)
        if name == "state_feedback":
            fb = StateFeedback(sim, ctrl.L, ctrl.Wv, ctrl.Wd, lin.free_dofs, lin.q0, np.zeros(robot.num_cables))
        else:
            fb = ObserverFeedback(sim, ofb, noisy=(name == "observer"))
        for _ in range(5):
            sim.step(feedback=fb)
        ts = []
        for _ in range(steps):
            t = time.perf_counter()
            sim.step(feedback=fb)
            wp.synchronize_device(sim.device)
            ts.append(time.perf_counter() - t)
        out[f"{name}_step_median_s"] = float(np.median(ts))
        # the controller's own kernels, called as the integrator does (first=True), alone
        ks = []
        for _ in range(steps):
            t = time.perf_counter()
            fb.update_tensions(sim.state.q, sim.state.v, args.dt, sim.control.tensions, first=True)
            wp.synchronize_device(sim.device)
            ks.append(time.perf_counter() - t)
        out[f"{name}_kernels_median_s"] = float(np.median(ks))
    out["observer_kernels_over_step"] = out["observer_kernels_median_s"] / out["state_feedback_step_median_s"]
    out["observer_step_over_state_feedback_step"] = (out["observer_step_median_s"]
                                                     / out["state_feedback_step_median_s"])
    out["device"] = args.device
    log("per-step cost: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                      for k, v in out.items()))
    return out


def summary_table(results) -> str:
    head = (f"{'run':26s} {'settle [s]':>10s} {'overshoot':>9s} {'osc.':>5s} {'cert. rate':>10s} {'verified':>8s} "
            f"{'err peak':>9s} {'err final':>9s} {'err/|xi|':>8s}")
    lines = [head, "-" * len(head)]
    for name, r in results.items():
        if r.get("refused"):
            lines.append(f"{name:26s} refused: {r['reason']}")
            continue
        e = r.get("estimation_error")
        lam = r.get("certified_rate")
        lines.append(f"{name:26s} {r['settling_time_s']:10.2f} {r['overshoot']:9.3f} {r['oscillations']:5d} "
                     f"{('%.4g' % lam) if lam is not None else '-':>10s} {str(r.get('certificate_verified', '-')):>8s} "
                     + (f"{e['peak']:9.2e} {e['final']:9.2e} {e['final_over_state']:8.2g}" if e else
                        f"{'-':>9s} {'-':>9s} {'-':>8s}"))
    return "\n".join(lines)


def main(argv=None):
    return scene_main(parser(), run_experiment, argv)


if __name__ == "__main__":
    main()
