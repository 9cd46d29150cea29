"""Robustness of the trunk's certified controllers to uncertain materials: Monte Carlo on batches.

One gain is certified for every trunk in a box of material parameters (Young's modulus, density,
Rayleigh a and b, as factors on the nominal: warpsoft.control.robust), beside the nominal design
certified for the nominal trunk only. N trunks are sampled in the box (and a few outside it, to
show the certificate's edge) and released from the same bent shape, with no feedback, the nominal
gain and the robust gain. The robots run as batches (`ws.batch`: one block-diagonal simulation per
task of --batch robots) on Dask workers (`ws.sweep`; a LocalCluster on this machine by default).

Outputs in --out: metrics.json (the designs, their certificates and one row per robot and gain),
robots.csv (the sweep's table), settling.png (the settle-time distributions), designs.npz (the gains,
bases and start, for scripts/bench_monte_carlo.py). Settling is measured
against each robot's own final state (a robot whose material differs from the nominal settles
somewhere slightly different: the controller regulates to the nominal equilibrium): the last time
the displacement from it leaves 2% of the initial one; a robot has converged when it stayed inside
that band for the last 0.5 s of the run.

    python scenes/trunk_robustness.py                 # N = 64 on the CPU (a few minutes)
    python scenes/trunk_robustness.py --quick         # a coarse trunk, N = 8 (a smoke test)
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

import warpsoft as ws
from warpsoft.control.design import design_controller
from warpsoft.control.feedback import StateFeedback
from warpsoft.control.lyapunov import Lyapunov
from warpsoft.control.robust import ParameterBox, certify_robust, robust_design
from warpsoft.io import metrics

GAINS = ("open_loop", "nominal", "robust")
QUICK_RESOLUTION = (2, 12)


def parser():
    p = argparse.ArgumentParser(prog="trunk_robustness", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/trunk_robustness", help="output folder (created)")
    p.add_argument("--device", default="cpu", help="Warp device of the simulations (cpu, cuda:0)")
    p.add_argument("--n", type=int, default=64, help="robots sampled (inside the box, plus --outside)")
    p.add_argument("--outside", type=int, default=8, help="of which sampled outside the box (a wider box)")
    p.add_argument("--young", type=float, default=0.2, help="relative uncertainty of E (0.2: +-20%%)")
    p.add_argument("--density", type=float, default=0.1, help="relative uncertainty of the density")
    p.add_argument("--damping", type=float, default=0.5, help="relative uncertainty of Rayleigh a and b")
    p.add_argument("--duration", type=float, default=4.0, help="simulated time of each run [s]")
    p.add_argument("--dt", type=float, default=0.01, help="time step [s] (the sampled loop's)")
    p.add_argument("--batch", type=int, default=16, help="robots per batch (one Dask task)")
    p.add_argument("--workers", type=int, default=None, help="local Dask workers (default: the CPU count)")
    p.add_argument("--serial", action="store_true", help="run in this process, without Dask")
    p.add_argument("--release-tension", type=float, default=0.3, help="extra tension of cable 0 for the start [N]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="keep the finished tasks of an interrupted sweep in "
                   "--out/sweep (default: start afresh)")
    p.add_argument("--quick", action="store_true", help="a coarse trunk and N = 8")
    return p


def nominal_trunk(quick):
    """The nominal trunk of warpsoft.robots.trunk_robot (the coarse one with `quick`)."""
    mesh = ws.mesh.trunk(resolution=QUICK_RESOLUTION) if quick else ws.mesh.trunk(preset="softrobots")
    return ws.trunk_robot(mesh)


def make_runner(quick, gains, Wv, Wd, free, q_eq, q_start, dt, duration, device, hold=0.5, record_every=1):
    """The sweep's batched function: rows (factors + gain name) -> one metrics dict per row. The
    trajectory is sampled every `record_every` steps (the settling time's resolution)."""

    base = {}       # the nominal trunk, built at this runner's first batch; each robot is it scaled

    def run_batch(rows):
        if "robot" not in base:
            base["robot"] = nominal_trunk(quick)
        robots = [base["robot"].scaled(**{k: row[k] for k in ("young", "density", "rayleigh_mass",
                                                              "rayleigh_stiffness")}) for row in rows]
        joined, layout = ws.batch(robots)
        B = len(rows)
        sim = ws.Simulator(joined, dt=dt, device=device, initial_positions=layout.join([q_start] * B),
                           on_inversion="warn")
        fb = StateFeedback.batched(sim, layout, [gains[row["gain"]] for row in rows], Wv, Wd, free, q_eq,
                                   np.zeros(robots[0].num_cables))
        t0 = time.perf_counter()
        tr = sim.run(duration, tensions=fb, record_every=record_every)
        wall = time.perf_counter() - t0
        out = []
        for row, r_tr in zip(rows, layout.split(tr, robots)):
            T = len(r_tr.times)
            q = r_tr.positions.reshape(T, -1)
            d = (q - q[-1])[:, free]             # from the robot's own final state
            s = metrics.summary(r_tr.times, d, u=r_tr.tensions)
            finite = bool(np.all(np.isfinite(q)))
            # converged: inside the 2% band of its own final state for the last `hold` seconds of the run
            converged = finite and s["settling_time_s"] <= r_tr.times[-1] - hold
            out.append(dict(settling_time_s=s["settling_time_s"], settled=bool(converged),
                            overshoot=s["overshoot"], oscillations=s["oscillations"],
                            peak_abs_u_N=s.get("peak_abs_u_N"), final_offset_m=float(np.linalg.norm(q[-1] - q_eq)),
                            batch_wall_s=wall, batch_size=B))
        return out

    return run_batch


def main(argv=None):
    args = parser().parse_args(argv)
    if args.quick:
        args.n, args.outside = min(args.n, 8), min(args.outside, 2)
    if not 0 <= args.outside < args.n:
        raise SystemExit(f"--outside must be in [0, --n) (got {args.outside}, --n {args.n})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    t0 = time.perf_counter()
    robot = nominal_trunk(args.quick)
    lin = robot.linearize(np.zeros(robot.num_cables))
    snaps = ws.collect_snapshots(robot, lin, amplitude=0.2, dt=args.dt, device=args.device, progress=False)
    proj = ws.pod(snaps, r_v=3, r_d=3, inner_product="mass", M=lin.M)
    timings["model_s"] = time.perf_counter() - t0
    print(f"trunk: {robot.num_nodes} nodes, {2 * lin.n} states; box: E +-{args.young:.0%}, density "
          f"+-{args.density:.0%}, Rayleigh a, b +-{args.damping:.0%}")

    box = ParameterBox.relative(young=args.young, density=args.density, rayleigh_mass=args.damping,
                                rayleigh_stiffness=args.damping)
    t = time.perf_counter()
    nominal = design_controller(lin, proj, dt=args.dt)
    timings["nominal_design_s"] = time.perf_counter() - t
    t = time.perf_counter()
    robust = robust_design(lin, proj, box, dt=args.dt, nominal=nominal)
    timings["robust_design_s"] = time.perf_counter() - t
    # does the nominal gain have a certificate over the box? (with the robust design's Lyapunov member, at a
    # tenth of the robust rate: stability over the box with a margin)
    t = time.perf_counter()
    nominal_box = certify_robust(lin, proj, nominal.L, box, Lyapunov(**robust.certificate.lyapunov),
                                 decay=0.1 * robust.certificate.rate, dt=args.dt)
    timings["nominal_over_box_check_s"] = time.perf_counter() - t
    for name, c in (("nominal", nominal), ("robust", robust)):
        print(f"  {name:8s} certified {c.certificate.rate:.3f} 1/s ({c.certificate.kind}, verified "
              f"{c.certificate.verified}), ||L|| = {np.linalg.norm(c.L):.3g}, design {timings[name + '_design_s']:.0f} s")

    print(f"  nominal gain over the box (V of the robust design, rate {0.1 * robust.certificate.rate:.3f} 1/s): "
          f"{'certified' if nominal_box.verified else 'not certified'} (failed vertices "
          f"{nominal_box.details['failed_vertices']})")

    u_pull = np.zeros(robot.num_cables)
    u_pull[0] = args.release_tension
    q_start = robot.equilibrium(u_pull, guess=lin.q0.reshape(-1, 3)).positions
    # the designs, for scripts/bench_monte_carlo.py (the batched Monte Carlo on a GPU runs no design)
    np.savez(out / "designs.npz", L=robust.L, L_nominal=nominal.L, Wv=robust.Wv, Wd=robust.Wd, free=lin.free_dofs,
             q_eq=lin.q0, q_start=q_start, dt=args.dt, rate=robust.certificate.rate,
             verified=robust.certificate.verified)
    n_in = args.n - args.outside
    params = monte_carlo_rows(box, n_in, args.outside, args.seed)
    gains = dict(open_loop=np.zeros_like(nominal.L), nominal=nominal.L, robust=robust.L)
    runner = make_runner(args.quick, gains, proj.Wv, proj.Wd, lin.free_dofs, lin.q0, q_start, args.dt,
                         args.duration, args.device)
    t = time.perf_counter()
    client = "serial" if args.serial else None
    if client is None and args.workers:
        from distributed import Client, LocalCluster
        client = Client(LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True))
    if not args.resume:
        shutil.rmtree(out / "sweep", ignore_errors=True)
    table = ws.sweep(runner, params, client=client, batch_size=args.batch, batched=True, out=out / "sweep")
    if table.error.notna().any():
        bad = table[table.error.notna()]
        raise SystemExit(f"{len(bad)} of {len(table)} robots failed; the first (row {int(bad.row.iloc[0])}):\n"
                         f"{bad.error.iloc[0]}")
    timings["monte_carlo_s"] = time.perf_counter() - t
    table.to_csv(out / "robots.csv", index=False)

    summary = summarize(table)
    steps = int(round(args.duration / args.dt)) * len(params)
    result = dict(
        box=box.as_dict(), model=dict(nodes=robot.num_nodes, states=2 * lin.n, dt=args.dt, duration=args.duration,
                                      device=args.device, batch=args.batch),
        designs={name: dict(certified_rate=c.certificate.rate, kind=c.certificate.kind,
                            verified=c.certificate.verified, statement=c.certificate.details.get("statement"),
                            gain_norm=float(np.linalg.norm(c.L)), lyapunov=c.certificate.lyapunov,
                            max_decay=c.info.get("max_decay", {}).get("lower"))
                 for name, c in (("nominal", nominal), ("robust", robust))},
        robust_over_nominal_rate=robust.certificate.rate / nominal.certificate.rate,
        nominal_gain_over_box=dict(verified=nominal_box.verified, rate=0.1 * robust.certificate.rate,
                                   failed_vertices=nominal_box.details["failed_vertices"]),
        summary=summary, timings=timings, robot_steps_per_s=steps / timings["monte_carlo_s"])
    (out / "metrics.json").write_text(json.dumps(result, indent=2, default=float))
    plot_settling(table, out / "settling.png")
    print(f"{'gain / robots':22s} {'converged':>9s} {'settle median':>13s} {'p90':>7s} {'max':>7s}")
    for k, s in summary.items():
        print(f"{k:22s} {s['converged']:9.0%} {s['settle_median_s']:11.2f} s {s['settle_p90_s']:5.2f} s "
              f"{s['settle_max_s']:5.2f} s")
    print(f"robust certified rate / nominal: {result['robust_over_nominal_rate']:.2f}; "
          f"{result['robot_steps_per_s']:.0f} robot-steps/s; outputs in {out}/")
    return result


def monte_carlo_rows(box, inside, outside, seed):
    """The sweep's rows: `inside` factor samples in the box and `outside` ones outside it (drawn in a box
    twice as wide about the same centre, kept where outside the box), each under every gain of GAINS."""
    samples = box.sample(inside, seed=seed)
    rng_seed, far = seed + 1, []
    while len(far) < outside:
        cand = box.sample(4 * outside, seed=rng_seed, spread=2.0)
        far += [c for c in cand if not box.contains(c)][:outside - len(far)]
        rng_seed += 1
    return [dict(gain=gain, sample=i, in_box=i < inside, **f) for gain in GAINS for i, f in enumerate(samples + far)]


def summarize(table):
    """Per gain and inside / outside the box: robots, fraction converged, settling-time median, p90, max."""
    summary = {}
    for gain in GAINS:
        for where, sel in (("in_box", True), ("outside", False)):
            rows = table[(table.gain == gain) & (table.in_box == sel)]
            if not len(rows):
                continue
            st = rows.settling_time_s.to_numpy(float)
            summary[f"{gain}/{where}"] = dict(
                robots=int(len(rows)), converged=float(rows.settled.mean()),
                settle_median_s=float(np.median(st)), settle_p90_s=float(np.percentile(st, 90)),
                settle_max_s=float(st.max()), oscillations_median=float(np.median(rows.oscillations)),
                errors=int(rows.error.notna().sum()) if "error" in rows else 0)
    return summary


def plot_settling(table, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3))
    bins = np.linspace(0, float(table.settling_time_s.max()) * 1.05 + 1e-9, 30)
    for gain in GAINS:
        rows = table[(table.gain == gain) & table.in_box]
        ax.hist(rows.settling_time_s, bins=bins, alpha=0.5, label=f"{gain} (in the box)")
    ax.set_xlabel("settling time [s]")
    ax.set_ylabel("robots")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
