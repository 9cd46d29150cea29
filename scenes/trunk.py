"""The paper's trunk experiment (Thieffry et al., ECC 2018, sections III-C and IV-C).

A cable-driven trunk (SoftRobots-like, 195 mm, 8 cables) is linearised at its
static equilibrium under gravity, reduced by structure-preserving POD
(r = 3 + 3 by default, as the paper), and controlled by reduced state feedback
u = u0 + L xi_r whose stability is proven on the full-order linear model. It
starts from a deformed shape (the equilibrium with a cable pulled, then
released) and returns to the equilibrium. Runs, all from the same start:

    open_loop      u = u0 (its certificate: the best rate L = 0 proves in the Lyapunov family)
    energy         the energy design (eq. 31): certified V' <= 0 (added damping)
    extended       the sampled-loop design at the run's dt (warpsoft.control.sampled): the Lyapunov
                   member with the largest certifiable rate, the smallest gain at a backed-off rate
    extended_lqr   the gain certified at that rate nearest a reduced LQR gain
    lqr            the reduced LQR gain itself (no guarantee; a baseline)

Every controller runs as the causal sampled loop that the certificates cover: u_k from the state
at the start of step k, held over the step.

Outputs in --out: metrics.json, PNG figures (the analogues of the paper's
figures 3-8), one USD file per run, and a printed summary table.

    python scenes/trunk.py [--device cpu] [--out out/trunk] [--duration 10]
    warpsoft run scenes/trunk.py --mesh ../shared/meshes/softrobots-trunk/trunk.vtk
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import warpsoft as ws
from warpsoft.io import metrics
from warpsoft.io import plots
from warpsoft.io import usd as wsusd
from warpsoft.robots import read_sofa_cables
from warpsoft.cli import check_scene_args, json_default, scene_main
from warpsoft.control.design import design_controller, lqr_gain, open_loop_certificate
from warpsoft.control.feedback import StateFeedback
from warpsoft.control.lyapunov import Lyapunov

RUNS = ("open_loop", "energy", "extended", "extended_lqr", "lqr")
QUICK_RESOLUTION = (2, 12)  # (n_radial, n_axial) of the --quick trunk


def parser():
    p = argparse.ArgumentParser(prog="trunk", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="Warp device: cpu (default) or cuda:0")
    p.add_argument("--out", default="out/trunk", help="output folder (created)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated time of each run [s]")
    p.add_argument("--dt", type=float, default=0.01, help="time step [s]")
    p.add_argument("--mesh", default=None, help="a volume mesh (.vtk/.vtu/.msh/.mesh) instead of the generated trunk")
    p.add_argument("--scale", type=float, default=None,
                   help="metres per unit of --mesh and --cables (default 1: metres; 1e-3 for millimetres)")
    p.add_argument("--cables", default=None, help="JSON of cable routings {name: {all_points, indices_used}} [mesh units]")
    p.add_argument("--preset", default="softrobots", help="generated trunk resolution: softrobots (~700 nodes) or paper (~1550)")
    p.add_argument("--r-v", type=int, default=3, help="POD velocity modes")
    p.add_argument("--r-d", type=int, default=3, help="POD displacement modes")
    p.add_argument("--release-cable", type=int, default=0, help="cable pulled for the initial shape")
    p.add_argument("--release-tension", type=float, default=0.3, help="its extra tension [N]")
    p.add_argument("--pretension", type=float, default=0.0, help="u0 on every cable [N] (linearisation point)")
    p.add_argument("--pull-only", action="store_true", help="clamp tensions at 0 (cables only pull)")
    p.add_argument("--pod-inner-product", default="mass", choices=["mass", "euclidean"],
                   help="POD inner product: mass-weighted (default: its Galerkin reduced model is stable on the "
                        "trunk, which the reduced LQR baseline needs) or euclidean (the paper's plain POD)")
    p.add_argument("--snapshot-amplitude", type=float, default=0.2, help="tension amplitude of the POD excitations [N]")
    p.add_argument("--fps", type=float, default=30.0, help="USD frame rate")
    p.add_argument("--quick", action="store_true", help="a small, fast version (coarse mesh, short snapshots)")
    p.add_argument("--no-progress", action="store_true")
    return p


def build_robot(args) -> ws.SoftRobot:
    """The trunk (warpsoft.robots.trunk_robot: SoftRobots' material, damping, base and cables, lumped
    mass) on the generated mesh (default) or on --mesh with --cables."""
    cables = None
    if args.mesh:
        mesh = ws.TetMesh.load(args.mesh, scale=args.scale)  # SoftRobot warns if the size or mass is implausible
        if args.cables:
            cables = read_sofa_cables(args.cables, scale=mesh.metadata["scale"])
    else:
        mesh = ws.mesh.trunk(resolution=QUICK_RESOLUTION) if args.quick else ws.mesh.trunk(preset=args.preset)
    return ws.trunk_robot(mesh, cables=cables)


def _x_history(tr, lin):
    """(T, n) velocity and displacement histories on the free DOFs."""
    T = len(tr.times)
    v = tr.velocities.reshape(T, -1)[:, lin.free_dofs]
    d = (tr.positions.reshape(T, -1) - lin.q0[None])[:, lin.free_dofs]
    return v, d


def _lyapunov_V(lyap, lin, v, d):
    """V(x) = x^T P x of the certificates' Lyapunov member along (T, n) histories."""
    x = np.hstack([v, d])
    return np.einsum("ti,ti->t", x, (lyap.P(lin) @ x.T).T)


def run_experiment(args, log=print):
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    timings = {}
    t0 = time.perf_counter()
    robot = build_robot(args)
    check_scene_args(args, robot)                      # --release-cable 99 etc. before the linearisation
    m = robot.num_cables
    u0 = np.full(m, args.pretension)
    lin = robot.linearize(u0)
    timings["linearize_s"] = time.perf_counter() - t0
    log(f"trunk: {robot.num_nodes} nodes, {robot.mesh.num_tets} tets, {m} cables, "
        f"n = {lin.n} free DOFs ({2 * lin.n} states), total mass {robot.total_mass_kg * 1e3:.1f} g")

    t = time.perf_counter()
    amp = args.snapshot_amplitude
    if args.quick:
        from warpsoft.reduction.snapshots import chirp, step_release
        exc = [step_release(args.release_cable, m, amp, 0.5, 0.5), chirp(m, amp, duration=1.0)]
    else:
        exc = None
    lo = 0.0 if args.pull_only else -np.inf
    snaps = ws.collect_snapshots(robot, lin, excitations=exc, amplitude=amp, bounds=(lo, np.inf), dt=args.dt,
                                 device=args.device, progress=progress)
    proj = ws.pod(snaps, r_v=args.r_v, r_d=args.r_d, inner_product=args.pod_inner_product,
                  M=lin.M if args.pod_inner_product == "mass" else None)
    timings["snapshots_s"] = time.perf_counter() - t

    designs = {}
    t = time.perf_counter()
    designs["lqr"] = lqr_gain(lin, proj, check=False)
    designs["lqr"].u0 = u0
    timings["lmi_lqr_s"] = time.perf_counter() - t
    lqr_L = designs["lqr"].L
    t = time.perf_counter()
    # (31): the certified added damping nearest the LQR gain's velocity part (L = 0 also certifies V' <= 0)
    designs["energy"] = design_controller(lin, proj, lyapunov="energy", objective="nearest", target=lqr_L, u0=u0)
    timings["lmi_energy_s"] = time.perf_counter() - t
    t = time.perf_counter()
    # the loop that runs: sampled at dt, u held over each step; the Lyapunov member is searched
    designs["extended"] = design_controller(lin, proj, decay="max", u0=u0, dt=args.dt)
    timings["lmi_extended_s"] = time.perf_counter() - t
    lyap = Lyapunov(**designs["extended"].certificate.lyapunov)
    t = time.perf_counter()
    designs["extended_lqr"] = design_controller(lin, proj, lyapunov=lyap, decay=designs["extended"].decay,
                                                objective="nearest", target=lqr_L, u0=u0, dt=args.dt)
    timings["lmi_extended_lqr_s"] = time.perf_counter() - t
    t = time.perf_counter()
    ol_cert = open_loop_certificate(lin, proj, dt=args.dt)   # the member best for L = 0
    timings["open_loop_certificate_s"] = time.perf_counter() - t

    # the start: the equilibrium with one cable pulled, then released
    u_pull = u0.copy()
    u_pull[args.release_cable] += args.release_tension
    q_start = robot.equilibrium(u_pull, guess=lin.q0.reshape(-1, 3)).positions

    trajs, results = {}, {}
    for name in RUNS:
        sim = ws.Simulator(robot, dt=args.dt, device=args.device, pull_only=args.pull_only,
                           initial_positions=q_start, on_inversion="warn" if name == "lqr" else "raise")
        if name == "open_loop":
            source = u0
        else:
            c = designs[name]
            source = StateFeedback(sim, c.L, c.Wv, c.Wd, lin.free_dofs, lin.q0, u0)  # causal, held over the step
        t = time.perf_counter()
        tr = sim.run(args.duration, tensions=source, progress=progress)
        wall = time.perf_counter() - t
        trajs[name] = tr
        v, d = _x_history(tr, lin)
        s = metrics.summary(tr.times, d, v, tr.tensions, u0=u0)
        cc = ol_cert if name == "open_loop" else designs[name].certificate
        cert = dict(kind=cc.kind, lam=cc.rate if cc.kind != "none" else None, verified=bool(cc.verified),
                    method=cc.method, margin=cc.margin, dt=cc.dt)
        saturated = tr.info.get("saturated_steps", 0) + tr.info.get("clamped_steps", 0)
        usd_path = out / f"{name}.usdc"
        wsusd.write(tr, usd_path, fps=args.fps, name="trunk")
        results[name] = dict(
            settling_time_s=s["settling_time_s"], settled=s["settled"], overshoot=s["overshoot"],
            oscillations=s["oscillations"], peak_abs_u_N=s.get("peak_abs_u_N"), mean_abs_u_N=s.get("mean_abs_u_N"),
            peak_abs_du_N=s.get("peak_abs_du_N"), mean_abs_du_N=s.get("mean_abs_du_N"),
            certified_decay=cert["lam"], certificate_verified=cert["verified"], certificate=cert,
            certificate_applies=bool(cert["verified"] and saturated == 0), limit_active_steps=int(saturated),
            negative_tension_steps=int(tr.info.get("negative_tension_steps", 0)),
            gain_norm=0.0 if name == "open_loop" else float(np.linalg.norm(designs[name].L)),
            lmi_wall_s=timings.get(f"lmi_{name}_s", 0.0), simulation_wall_s=wall, usd=str(usd_path),
            V0=None, d0_norm_m=s["d0_norm_m"], final_d_norm_m=s["final_d_norm_m"],
        )
        Vt = _lyapunov_V(lyap, lin, v, d)
        results[name]["V0"] = float(Vt[0])
        results[name]["V_final_over_V0"] = float(Vt[-1] / Vt[0])
        results[name]["measured_decay"] = metrics.decay_rate(tr.times, Vt)
        results[name]["measured_over_certified"] = (
            results[name]["measured_decay"] / cert["lam"] if cert["lam"] and results[name]["measured_decay"] else None)
        results[name]["inverted_steps"] = int(tr.info.get("inverted_steps", 0))
        log(f"  {name:13s} settles in {s['settling_time_s']:6.2f} s ({wall:.1f} s wall)")

    # figures
    runs_plot = {}
    for name, tr in trajs.items():
        v, d = _x_history(tr, lin)
        runs_plot[name] = dict(times=tr.times, d_norm=np.linalg.norm(d, axis=1), v_norm=np.linalg.norm(v, axis=1),
                               xi_v=v @ proj.Wv, xi_d=d @ proj.Wd, tensions=tr.tensions)
    # the uncertified LQR baseline may leave the linear regime (its full-order loop can be
    # unstable): it is in metrics.json, and in the figures only if it stayed bounded
    shown = {k: r for k, r in runs_plot.items()
             if k != "lqr" or r["d_norm"].max() <= 2 * runs_plot["open_loop"]["d_norm"].max()}
    plots.plot_norms(shown, out / "norms.png", log=True)
    plots.plot_reduced_states(shown, out / "reduced_states.png")
    plots.plot_tensions(shown, out / "tensions.png")
    plots.plot_captured_energy(proj.singular_values_v, proj.singular_values_d, out / "captured_energy.png", r=(args.r_v, args.r_d))

    summary = dict(
        runs=results,
        model=dict(nodes=robot.num_nodes, tets=robot.mesh.num_tets, cables=m, n=lin.n, states=2 * lin.n,
                   r_v=args.r_v, r_d=args.r_d, mesh=args.mesh or f"ws.mesh.trunk(preset={args.preset!r})",
                   dt=args.dt, duration=args.duration, device=args.device, u0=u0.tolist(),
                   release=dict(cable=robot.cables[args.release_cable].name, tension=args.release_tension)),
        lmi=dict(lyapunov=lyap.as_dict(), open_loop_decay=ol_cert.rate, unknowns=int(m * (args.r_v + args.r_d)),
                 dt=args.dt, max_decay=designs["extended"].info.get("max_decay"),
                 lyapunov_choice=designs["extended"].info.get("lyapunov_choice")),
        pod=dict(inner_product=args.pod_inner_product, captured_energy=[float(c) for c in proj.captured_energy()]),
        timings=timings,
    )
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=json_default))
    table = summary_table(results)
    log(table)
    log(f"outputs in {out}/: metrics.json, norms.png, reduced_states.png, tensions.png, captured_energy.png, *.usdc")
    return summary


def summary_table(results) -> str:
    head = f"{'run':14s} {'settle [s]':>10s} {'overshoot':>9s} {'osc.':>5s} {'peak|du| [N]':>12s} " \
           f"{'certified lambda':>16s} {'measured':>8s} {'verified':>8s}"
    lines = [head, "-" * len(head)]
    for name, r in results.items():
        lam = r["certified_decay"]
        lines.append(f"{name:14s} {r['settling_time_s']:10.2f} {r['overshoot']:9.3f} {r['oscillations']:5d} "
                     f"{(r['peak_abs_du_N'] or 0.0):12.4f} {('%.4g' % lam) if lam is not None else 'none':>16s} "
                     f"{('%.4g' % r['measured_decay']) if r.get('measured_decay') else '-':>8s} "
                     f"{str(r['certificate_verified']):>8s}")
    return "\n".join(lines)


def main(argv=None):
    return scene_main(parser(), run_experiment, argv)   # one-line errors, options checked up front


if __name__ == "__main__":
    main()
