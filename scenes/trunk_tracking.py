"""Tracking with the cable-driven trunk (issue 26): waypoints, then a circle, under a model error.

The tip (the point on the trunk's axis at its free end) visits `--waypoints` points on a circle
of `--radius` (3 cm) in the plane across the tip's axis, holding each for `--hold` s, then follows
the circle once in `--circle-period` s. The trunk hangs under gravity (its base axis is +z,
gravity -y: the tip's axis at the home posture points nearly along -y), so "the plane across
the axis" is the plane across the *tip's* axis at the home equilibrium (all cables at
`--pretension`), centred at the home tip: bending moves the tip in that plane, and the third,
axial coordinate cannot be held there by cables that only pull (the tip rises by the bending's
foreshortening, about 3-7 mm at 3 cm), so the two in-plane coordinates are controlled and the
axial one follows (inverse statics with `axes`). Errors are in-plane distances [m].

The path: `--home-hold` s at home (the integral action learns the model error there), then for
each waypoint a `--transition` s move (the smoothstep blend of the two equilibria, the integral
frozen: the tip's dynamic lag there is no model error) and the rest of `--hold` s at it, then the
circle from the last waypoint once around. Runs, all from the home equilibrium of the simulated
robot:

    feedforward_nominal   u = u_ff(t): open-loop inverse statics along the path, on the design robot
    feedback_nominal      u = clamp(u_ff + L_j W_j^T (x - x_ref) + z): gain-scheduled certified state
                          feedback with integral action on the tip error (warpsoft.control.tracking)
    feedforward_mismatch  the same feedforward on a robot whose Young's modulus is --mismatch (0.8) x
                          the design's
    feedback_mismatch     the same controller on that robot

Design (warpsoft.control.tracking): each waypoint is a design point: inverse statics (pull-only,
every cable >= --pretension), linearisation at that equilibrium (u0 != 0, the cable term in K),
reduction on one POD basis (collected once at the home equilibrium; the certificate is
full-order whatever the basis), a certified sampled controller at dt and its certified region
(u_min = 0); the points share the first point's Lyapunov member where it serves
(`tracking.design_points`). The circle's feedforward and reference come from inverse statics at
--circle-knots points (periodic cubic splines between them). Switching: the design point
nearest the current target. The integral action (rate --integral-rate) is NOT covered by the
certificates: the augmented linear loop's spectral radius at each design point is reported.

Outputs in --out: metrics.json ({"runs": {name: {...}}, "design_points": [...], ...}), figures
(tracking_path.png, tracking_error.png, tensions.png), one USD file per run (the targets and
the moving reference as a separate prim, /trunk/markers), and a printed table.

    python scenes/trunk_tracking.py [--out out/trunk_tracking] [--quick]
    warpsoft run scenes/trunk_tracking.py --quick --out out/tracking_quick
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

import warpsoft as ws
from warpsoft.cli import json_default, scene_main
from warpsoft.control import tracking as trk
from warpsoft.errors import ModelError
from warpsoft.io import metrics
from warpsoft.io import plots
from warpsoft.io import usd as wsusd
from warpsoft.robots import TRUNK_MATERIAL

RUNS = ("feedforward_nominal", "feedback_nominal", "feedforward_mismatch", "feedback_mismatch")
QUICK_RESOLUTION = (2, 12)  # (n_radial, n_axial) of the --quick trunk


def parser():
    p = argparse.ArgumentParser(prog="trunk_tracking", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="Warp device: cpu (default) or cuda:0")
    p.add_argument("--out", default="out/trunk_tracking", help="output folder (created)")
    p.add_argument("--dt", type=float, default=0.01, help="time step [s] (the certified sampled loop's)")
    p.add_argument("--preset", default="softrobots", help="generated trunk resolution: softrobots (~700 nodes) or paper")
    p.add_argument("--radius", type=float, default=0.03, help="radius of the circle of waypoints [m]")
    p.add_argument("--waypoints", type=int, default=8, help="number of waypoints on the circle")
    p.add_argument("--home-hold", type=float, default=2.0,
                   help="time at the home posture before the first waypoint [s] (the integral learns the model "
                        "error there)")
    p.add_argument("--hold", type=float, default=2.0, help="time at each waypoint, its move included [s]")
    p.add_argument("--transition", type=float, default=0.5,
                   help="the reference's move to a waypoint (smoothstep blend of the equilibria) [s]")
    p.add_argument("--circle-period", type=float, default=8.0, help="time once around the circle [s]")
    p.add_argument("--circle-knots", type=int, default=16,
                   help="inverse statics points on the circle for its feedforward (a multiple of --waypoints)")
    p.add_argument("--pretension", type=float, default=0.1,
                   help="least tension of every cable at a design point [N] (the margin to u_min = 0)")
    p.add_argument("--mismatch", type=float, default=0.8, help="Young's modulus of the simulated robot / the design's")
    p.add_argument("--integral-rate", type=float, default=2.0,
                   help="k_i [1/s]: the rate at which the integral action removes a constant error")
    p.add_argument("--settle-tol", type=float, default=1e-3, help="settling band of the tip error [m]")
    p.add_argument("--steady-window", type=float, default=0.5, help="steady-state window at a hold's end [s]")
    p.add_argument("--goal-error", type=float, default=5e-4, help="goal: steady-state error with feedback [m]")
    p.add_argument("--goal-rms-ratio", type=float, default=3.0, help="goal: circle RMS feedforward / feedback")
    p.add_argument("--design-rtol", type=float, default=1e-2,
                   help="relative bracket of the largest certifiable rate lambda* (design_controller's rtol)")
    p.add_argument("--r-v", type=int, default=3, help="POD velocity modes")
    p.add_argument("--r-d", type=int, default=3, help="POD displacement modes")
    p.add_argument("--snapshot-amplitude", type=float, default=0.1, help="tension amplitude of the POD excitations [N]")
    p.add_argument("--fps", type=float, default=30.0, help="USD frame rate")
    p.add_argument("--quick", action="store_true",
                   help="a small, fast version (coarse mesh, 4 waypoints, short holds and snapshots)")
    p.add_argument("--no-progress", action="store_true")
    return p


def apply_quick(args):
    """--quick: the coarse trunk, 4 waypoints held 1.2 s, a 4 s circle, short snapshots."""
    if args.quick:
        args.waypoints, args.hold, args.circle_period, args.circle_knots, args.home_hold = 4, 1.2, 4.0, 8, 1.0
    return args


def check_args(args):
    for name in ("radius", "hold", "home_hold", "transition", "circle_period", "pretension", "mismatch", "settle_tol",
                 "steady_window", "goal_error", "goal_rms_ratio"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ModelError(f"--{name.replace('_', '-')} must be a positive number; got {v!r}")
    if not (math.isfinite(args.integral_rate) and args.integral_rate >= 0):
        raise ModelError(f"--integral-rate must be a rate >= 0 [1/s]; got {args.integral_rate!r}")
    if args.waypoints < 3:
        raise ModelError(f"--waypoints must be at least 3; got {args.waypoints}")
    if args.circle_knots < args.waypoints or args.circle_knots % args.waypoints:
        raise ModelError(f"--circle-knots ({args.circle_knots}) must be a multiple of --waypoints ({args.waypoints}): "
                         "the waypoints are knots of the circle")
    if not args.transition < args.hold:
        raise ModelError(f"--transition ({args.transition} s) must be shorter than --hold ({args.hold} s)")
    if not args.steady_window <= args.hold - args.transition:
        raise ModelError(f"--steady-window ({args.steady_window} s) must fit in the hold after the move "
                         f"({args.hold - args.transition:g} s)")


def build_robot(args, young_factor=1.0) -> ws.SoftRobot:
    """The generated trunk (warpsoft.robots.trunk_robot) with its Young's modulus scaled."""
    mesh = ws.mesh.trunk(resolution=QUICK_RESOLUTION) if args.quick else ws.mesh.trunk(preset=args.preset)
    mat = ws.Material(young=TRUNK_MATERIAL["young"] * young_factor, poisson=TRUNK_MATERIAL["poisson"],
                      density=TRUNK_MATERIAL["density"])
    return ws.trunk_robot(mesh, material=mat)


def tip_points(robot):
    """The tip (on the axis at the free end) and a point 1 cm behind it on the axis (rest shape) [m]."""
    lo, hi = robot.mesh.bounds()
    L = float(hi[2] - lo[2])
    return np.array([[0.0, 0.0, hi[2]], [0.0, 0.0, hi[2] - 0.05 * L]])


def run_experiment(args, log=print):
    args = apply_quick(args)
    check_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    timings = {}
    t_all = time.perf_counter()
    h = args.dt
    W = args.waypoints

    # ------------------------------------------------------------------ robots, home, plane
    t = time.perf_counter()
    robot = build_robot(args)
    robot_mis = build_robot(args, args.mismatch)
    m = robot.num_cables
    pts = tip_points(robot)
    eff = ws.embed_points(robot.mesh, pts[:1], names=["tip"])
    both = ws.embed_points(robot.mesh, pts, names=["tip", "behind"])
    u_home = np.full(m, args.pretension)
    eq_home = robot.equilibrium(u_home)
    lin_home = robot.linearize(u_home, equilibrium=eq_home)
    x2 = both.positions(eq_home.positions)
    tangent = (x2[0] - x2[1]) / np.linalg.norm(x2[0] - x2[1])
    axes = trk.axes_across(tangent, (1.0, 0.0, 0.0))       # e1 ~ x (sideways), e2 completes the frame
    centre = x2[0]
    timings["home_s"] = time.perf_counter() - t
    log(f"trunk: {robot.num_nodes} nodes, {m} cables, n = {lin_home.n}; home tip {np.round(centre * 1e3, 2).tolist()} "
        f"mm, tip axis {np.round(tangent, 3).tolist()}")

    # ------------------------------------------------------------------ one POD basis at home
    t = time.perf_counter()
    amp = args.snapshot_amplitude
    exc = None
    if args.quick:
        from warpsoft.reduction.snapshots import chirp, step_release
        exc = [step_release(0, m, amp, 0.5, 0.5), step_release(1, m, amp, 0.5, 0.5), chirp(m, amp, duration=1.0)]
    snaps = ws.collect_snapshots(robot, lin_home, excitations=exc, amplitude=amp, bounds=(0.0, np.inf), dt=h,
                                 device=args.device, progress=progress)
    proj = ws.pod(snaps, r_v=args.r_v, r_d=args.r_d, inner_product="mass", M=lin_home.M)
    timings["snapshots_pod_s"] = time.perf_counter() - t

    # ------------------------------------------------------------------ design points (waypoints)
    def circle_point(theta):
        return (centre + args.radius * (math.cos(theta) * axes[0] + math.sin(theta) * axes[1])).reshape(1, 3)

    thetas = 2 * math.pi * np.arange(W) / W
    t = time.perf_counter()
    points = trk.design_points(robot, eff, [circle_point(th) for th in thetas], proj, dt=h, u_min=0.0,
                               pretension=args.pretension, axes=axes, u_init=u_home, guess=eq_home.positions,
                               names=[f"waypoint{j}" for j in range(W)], design_options=dict(rtol=args.design_rtol),
                               log_fn=log)
    timings["design_points_s"] = time.perf_counter() - t
    schedule = trk.GainSchedule(points, eff, axes)

    # the augmented (integral) loops: not certified, their spectral radius instead
    t = time.perf_counter()
    loops = [trk.integral_loop_check(p, eff, axes, args.integral_rate, h) for p in points]
    timings["integral_loop_checks_s"] = time.perf_counter() - t

    # ------------------------------------------------------------------ circle knots
    t = time.perf_counter()
    Kc = args.circle_knots
    per = Kc // W
    start = W - 1                                  # the circle starts at the last waypoint, once around
    knots = []
    u_prev, q_prev = points[start].u, points[start].positions.reshape(-1, 3)
    circle_info = []
    for i in range(Kc):
        th = thetas[start] + 2 * math.pi * i / Kc
        if i % per == 0:
            p = points[(start + i // per) % W]
            knots.append(trk.Knot.of(p))
            circle_info.append(dict(theta=th, waypoint=(start + i // per) % W, reached=p.reached))
        else:
            res = ws.inverse_statics(robot, eff, circle_point(th), u_min=args.pretension, axes=axes, u_init=u_prev,
                                     guess=q_prev, max_step=0.1)
            knots.append(trk.Knot(res.targets, res.u, res.equilibrium.positions.ravel()))
            circle_info.append(dict(theta=th, reached=bool(res.reached), residual_m=res.residual_max_m,
                                    iterations=res.iterations))
        u_prev, q_prev = knots[-1].u, knots[-1].positions.reshape(-1, 3)
    timings["circle_inverse_statics_s"] = time.perf_counter() - t

    # ------------------------------------------------------------------ the reference
    home = trk.Knot(centre.reshape(1, 3), u_home, eq_home.positions.ravel())
    segs, prev = [trk.Hold(home, args.home_hold)], home
    for j in range(W):
        kj = trk.Knot.of(points[j])
        segs += [trk.Move(prev, kj, args.transition), trk.Hold(kj, args.hold - args.transition)]
        prev = kj
    th0 = thetas[start]
    segs.append(trk.Loop(knots, args.circle_period, target_fn=lambda phi: circle_point(th0 + 2 * math.pi * phi)))
    reference = trk.Reference(segs)
    wp_start = reference.starts[1:1 + 2 * W:2]      # each waypoint's move starts here
    wp_end = wp_start + args.hold
    circle_t0, circle_t1 = reference.starts[1 + 2 * W], reference.duration
    duration = reference.duration

    # ------------------------------------------------------------------ runs
    trajs, results, hists = {}, {}, {}
    eq_mis = robot_mis.equilibrium(u_home, guess=eq_home.positions)     # the mismatched robot's home
    for name in RUNS:
        rob = robot_mis if name.endswith("mismatch") else robot
        fb = name.startswith("feedback")
        eq0 = eq_home if rob is robot else eq_mis
        ctl = trk.TrackingController(schedule, reference, h, integral_rate=args.integral_rate, feedback=fb,
                                     integral=fb, u_min=0.0)
        sim = ws.Simulator(rob, dt=h, device=args.device, pull_only=True, initial_positions=eq0.positions)
        t = time.perf_counter()
        tr = sim.run(duration, tensions=ctl, progress=progress)
        wall = time.perf_counter() - t
        trajs[name], hists[name] = tr, ctl.history()
        results[name] = evaluate_run(name, tr, ctl, schedule, reference, eff, axes, args, wp_start, wp_end,
                                     circle_t0, circle_t1, fb, wall)
        r = results[name]
        log(f"  {name:21s} waypoint error max {max(r['waypoint_error_m']) * 1e3:7.3f} mm, circle RMS "
            f"{r['circle_rms_m'] * 1e3:6.3f} mm ({wall:.1f} s wall)")
        usd_path = out / f"{name}.usdc"
        refs = np.stack([reference(tt).target.reshape(-1, 3) for tt in tr.times])
        wsusd.write(tr, usd_path, fps=args.fps, name="trunk",
                    markers=dict(waypoints=np.concatenate([p.target for p in points]),
                                 circle=np.concatenate([circle_point(a) for a in np.linspace(0, 2 * math.pi, 64,
                                                                                              endpoint=False)]),
                                 reference=refs),
                    marker_colors=dict(waypoints=(0.1, 0.7, 0.2), circle=(0.6, 0.6, 0.6), reference=(0.9, 0.8, 0.1)))
        r["usd"] = str(usd_path)

    # ------------------------------------------------------------------ figures
    t = time.perf_counter()
    def coords(tr):
        p = np.stack([eff.positions(q) for q in tr.positions])[:, 0]
        return (p - centre) @ axes.T
    runs_plot = {k: dict(coords=coords(tr)) for k, tr in trajs.items()}
    wp_xy = np.stack([(p.target[0] - centre) @ axes.T for p in points])
    circ = np.stack([(circle_point(a)[0] - centre) @ axes.T for a in np.linspace(0, 2 * math.pi, 200)])
    plots.plot_tracking_path(runs_plot, out / "tracking_path.png", targets=wp_xy, reference=circ,
                             groups={"nominal robot": ["feedforward_nominal", "feedback_nominal"],
                                     f"E x {args.mismatch:g}": ["feedforward_mismatch", "feedback_mismatch"]},
                             labels=("e1 (across the tip axis, ~x)", "e2 (across the tip axis)"),
                             title="Tip path against the targets")
    plots.plot_tracking_error({k: dict(times=trajs[k].times, error=results[k]["_error"]) for k in RUNS},
                              out / "tracking_error.png", marks=list(reference.starts), tol=args.goal_error)
    plots.plot_tensions({k: trajs[k] for k in RUNS}, out / "tensions.png")
    timings["figures_s"] = time.perf_counter() - t
    for r in results.values():
        r.pop("_error")

    # ------------------------------------------------------------------ summary
    fbm, ffm = results["feedback_mismatch"], results["feedforward_mismatch"]
    fbn, ffn = results["feedback_nominal"], results["feedforward_nominal"]
    goals = dict(
        steady_state_error_mismatch_feedback_m=max(fbm["waypoint_error_m"]),
        steady_state_error_mismatch_feedforward_m=max(ffm["waypoint_error_m"]),
        steady_state_goal_m=args.goal_error,
        steady_state_goal_met=bool(max(fbm["waypoint_error_m"]) < args.goal_error),
        circle_rms_ratio_mismatch=ffm["circle_rms_m"] / fbm["circle_rms_m"],
        circle_rms_ratio_nominal=ffn["circle_rms_m"] / fbn["circle_rms_m"],
        circle_rms_goal_ratio=args.goal_rms_ratio,
        circle_rms_goal_met=bool(ffm["circle_rms_m"] / fbm["circle_rms_m"] >= args.goal_rms_ratio
                                 and ffn["circle_rms_m"] / fbn["circle_rms_m"] >= args.goal_rms_ratio),
        min_tension_at_least_u_min=bool(min(r["min_tension_n"] for r in results.values()) >= 0.0),
    )
    timings["total_s"] = time.perf_counter() - t_all
    summary = dict(
        runs=results,
        goals=goals,
        design_points=[dict(p.certificate_dict(), reached=p.reached, integral_loop=lp,
                            effector_position_m=p.effector_positions.tolist(),
                            axial_offset_m=float((p.effector_positions[0] - centre) @ tangent),
                            sensitivity_m_per_N=p.sensitivity.tolist(), timings=p.info["timings"])
                       for p, lp in zip(points, loops)],
        schedule=dict(
            rule="the design point nearest the reference's current target (in-plane distance; ties to the lower "
                 "index); the integral state is kept across switches",
            integral=("z_{k+1} = z_k + h k_i S_j^+ A (p_ref - p_tip), S_j the closed-loop static sensitivity at the "
                      "active design point; frozen in a step where the clamp acts"),
            integral_rate_per_s=args.integral_rate, certificate_covers_integral=False,
            certificate_covers_switching=False, all_certificates_verified=schedule.all_verified),
        circle=dict(knots=circle_info, radius_m=args.radius, period_s=args.circle_period),
        model=dict(nodes=robot.num_nodes, tets=robot.mesh.num_tets, cables=m, n=lin_home.n,
                   mesh=f"ws.mesh.trunk(resolution={QUICK_RESOLUTION})" if args.quick else
                   f"ws.mesh.trunk(preset={args.preset!r})", dt=h, duration=duration, device=args.device,
                   pretension_N=args.pretension, mismatch_young_factor=args.mismatch, r_v=args.r_v, r_d=args.r_d,
                   home_tip_m=centre.tolist(), tip_axis=tangent.tolist(), plane_axes=axes.tolist(),
                   waypoints=W, hold_s=args.hold, transition_s=args.transition, settle_tol_m=args.settle_tol,
                   steady_window_s=args.steady_window,
                   error_definition="in-plane distance |A (p_target - p_tip)| across the tip's axis; the axial "
                                    "coordinate follows (not controlled)"),
        pod=dict(captured_energy=[float(c) for c in proj.captured_energy()], snapshots=int(snaps.num_snapshots)),
        timings=timings,
    )
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=json_default))
    log(summary_table(results))
    log(f"goals: steady-state error with feedback under E x {args.mismatch:g}: "
        f"{goals['steady_state_error_mismatch_feedback_m'] * 1e3:.3f} mm (goal < {args.goal_error * 1e3:g} mm: "
        f"{'met' if goals['steady_state_goal_met'] else 'NOT met'}; feedforward alone "
        f"{goals['steady_state_error_mismatch_feedforward_m'] * 1e3:.3f} mm); circle RMS feedforward / feedback "
        f"{goals['circle_rms_ratio_nominal']:.2f} (nominal), {goals['circle_rms_ratio_mismatch']:.2f} (mismatch) "
        f"(goal >= {args.goal_rms_ratio:g}: {'met' if goals['circle_rms_goal_met'] else 'NOT met'})")
    log(f"total {timings['total_s']:.1f} s; outputs in {out}/: metrics.json, tracking_path.png, tracking_error.png, "
        "tensions.png, *.usdc")
    return summary


def evaluate_run(name, tr, ctl, schedule, reference, eff, axes, args, wp_start, wp_end, c0, c1, fb, wall):
    """The run's metrics (module docstring; errors are in-plane distances [m])."""
    times = tr.times
    p = np.stack([eff.positions(q) for q in tr.positions])[:, 0]            # (T, 3)
    tg = np.stack([reference(t).target.reshape(-1, 3)[0] for t in times])
    err = np.linalg.norm((tg - p) @ axes.T, axis=1)
    settle, steady, steady_max = [], [], []
    for j, (a, b) in enumerate(zip(wp_start, wp_end)):
        target = schedule.points[j].target[0]
        ej = np.linalg.norm((target - p) @ axes.T, axis=1)
        settle.append(metrics.band_settling_time(times, ej, args.settle_tol, a, b))
        steady.append(metrics.window_mean(times, ej, b - args.steady_window, b))
        steady_max.append(float(np.max(ej[(times >= b - args.steady_window - 1e-12) & (times <= b + 1e-12)])))
    hist = ctl.history()
    reg = trk.region_history(schedule, reference, tr)
    u = tr.tensions
    verified = schedule.all_verified if fb else None
    reasons = ["the integral action is not covered by the design points' certificates",
               "nor the switching between design points, nor the path between them",
               "nor the nonlinear robot away from the design equilibria"]
    if name.endswith("mismatch"):
        reasons.append(f"the simulated robot is not the design model (E x {args.mismatch:g})")
    if not reg["stayed_in_region"]:
        reasons.append(f"the error state left the active point's certified region (first at t = "
                       f"{reg['first_exit_time_s']:.3g} s)")
    if hist["clamped_steps"]:
        reasons.append(f"the clamp acted in {hist['clamped_steps']} step(s)")
    return dict(
        waypoint_settle_s=settle, waypoint_error_m=steady, waypoint_error_max_m=steady_max,
        circle_rms_m=metrics.window_rms(times, err, c0, c1),
        circle_max_error_m=float(np.max(err[(times >= c0 - 1e-12) & (times <= c1 + 1e-12)])),
        peak_tension_n=float(u.max()), min_tension_n=float(u.min()),
        stayed_in_region=reg["stayed_in_region"], region={k: v for k, v in reg.items() if k != "V_over_gamma"},
        certificate_verified=verified,
        certificate=("the design points' certificates (each its own linearised sampled loop at dt)" if fb else
                     "none: feedforward only, no feedback to certify"),
        certificate_covers_integral=False,
        certificate_applies=False if fb else None,
        certificate_not_applying_because=reasons if fb else None,
        clamped_steps=int(hist["clamped_steps"]),
        integral_final_N=hist["z"][-1].tolist() if len(hist["z"]) else None,
        switches=int(np.count_nonzero(np.diff(hist["point"]))) if fb else 0,
        simulation_wall_s=wall, inverted_steps=int(tr.info.get("inverted_steps", 0)),
        _error=err,
    )


def summary_table(results) -> str:
    head = (f"{'run':22s} {'max steady err [mm]':>19s} {'mean steady [mm]':>16s} {'max settle [s]':>14s} "
            f"{'circle RMS [mm]':>15s} {'peak u [N]':>10s} {'min u [N]':>9s} {'in region':>9s} {'verified':>8s}")
    lines = [head, "-" * len(head)]
    for name, r in results.items():
        st = [s for s in r["waypoint_settle_s"]]
        smax = "never" if any(s is None for s in st) else f"{max(st):.2f}"
        lines.append(f"{name:22s} {max(r['waypoint_error_m']) * 1e3:19.3f} {np.mean(r['waypoint_error_m']) * 1e3:16.3f} "
                     f"{smax:>14s} {r['circle_rms_m'] * 1e3:15.3f} {r['peak_tension_n']:10.3f} "
                     f"{r['min_tension_n']:9.3f} {str(r['stayed_in_region']):>9s} {str(r['certificate_verified']):>8s}")
    return "\n".join(lines)


def main(argv=None):
    return scene_main(parser(), run_experiment, argv)   # one-line errors, options checked up front


if __name__ == "__main__":
    main()
