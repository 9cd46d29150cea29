"""Robot-steps per second of the batched Monte Carlo over materials (issue 27), on the CPU or a GPU.

B trunks whose Young's modulus, density and Rayleigh a, b are drawn in the robust design's box
(E +-20%, density +-10%, a, b +-50%) run as one batch (`ws.batch`: per-robot materials and damping)
under the certified robust gain (`StateFeedback.batched`, causal, held over each step), from the
same bent start. For each B: the median wall time of a step over --steps timed steps (after
--warmup), robot-steps per second, CG iterations per step and, on CUDA, the floor that memory
bandwidth sets for one CG iteration (the bytes it must move over the card's copy bandwidth, both
measured here; `_common.cg_iteration_bytes`). The simulator's defaults for the device (on CUDA the
fused CG with the rotated rest inverse and the projected guess, replayed as a CUDA graph).

The gain, bases and start come from --design: the designs.npz that scenes/trunk_robustness.py
writes, or one that --save-design writes here (the GPU machine then runs no design).

    python scripts/bench_monte_carlo.py --design out/trunk_robustness/designs.npz --robots 16 64
    python scripts/bench_monte_carlo.py --device cuda:0 --design ... --robots 1024 4096
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cg_iteration_bytes, copy_bandwidth, time_steps  # noqa: E402

import warpsoft as ws  # noqa: E402
from warpsoft.cli import quiet_warp  # noqa: E402
from warpsoft.control.feedback import StateFeedback  # noqa: E402

BOX = dict(young=0.2, density=0.1, rayleigh_mass=0.5, rayleigh_stiffness=0.5)


def save_design(path, dt):
    from warpsoft.control.design import design_controller
    from warpsoft.control.robust import ParameterBox, robust_design
    robot = ws.trunk_robot()
    lin = robot.linearize(np.zeros(robot.num_cables))
    snaps = ws.collect_snapshots(robot, lin, amplitude=0.2, dt=dt, progress=False)
    proj = ws.pod(snaps, r_v=3, r_d=3, inner_product="mass", M=lin.M)
    nominal = design_controller(lin, proj, dt=dt)
    robust = robust_design(lin, proj, ParameterBox.relative(**BOX), dt=dt, nominal=nominal)
    u = np.zeros(robot.num_cables)
    u[0] = 0.3
    q_start = robot.equilibrium(u, guess=lin.q0.reshape(-1, 3)).positions
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, L=robust.L, L_nominal=nominal.L, Wv=robust.Wv, Wd=robust.Wd, free=lin.free_dofs, q_eq=lin.q0,
             q_start=q_start,
             dt=dt, rate=robust.certificate.rate, verified=robust.certificate.verified)
    print(f"saved {path}: robust certified {robust.certificate.rate:.3f} 1/s (verified {robust.certificate.verified})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--design", default="out/trunk_robustness/designs.npz")
    ap.add_argument("--save-design", default=None, help="design here and write the .npz, then exit")
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--robots", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--settle", type=float, default=None, metavar="SECONDS",
                    help="then release the largest B for this long under each gain (open loop, nominal, robust; "
                         "1/16 of the robots outside the box) and tabulate the settle-time distributions")
    ap.add_argument("--record-every", type=int, default=5, help="steps between the --settle run's samples")
    ap.add_argument("--csv", default=None, help="write the --settle run's per-robot table here")
    a = ap.parse_args(argv)
    quiet_warp()
    if a.save_design:
        save_design(a.save_design, a.dt)
        return None
    d = np.load(a.design)
    dt = float(d["dt"])
    robot = ws.trunk_robot()
    box = ws.ParameterBox.relative(**BOX)
    dev = wp.get_device(a.device)
    bw = None if dev.is_cpu else copy_bandwidth(dev)
    print(f"# {time.strftime('%Y-%m-%d')}, device {dev.name} ({a.device}), warp {wp.__version__}; the trunk "
          f"({robot.num_nodes} nodes) x B, materials in {box.as_dict()}, robust gain certified "
          f"{float(d['rate']):.3f} 1/s, dt {dt:g} s, median of {a.steps} steps"
          + (f"; copy bandwidth {bw / 1e9:.0f} GB/s" if bw else ""), flush=True)
    print("| B | nodes | build [s] | ms/step | robot-steps/s | CG it/step | ms per CG it | floor per CG it [ms] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    for B in (a.robots if a.steps > 0 else []):     # --steps 0: only the --settle run
        t = time.perf_counter()
        robots = [robot.scaled(**f) for f in box.sample(B, seed=a.seed)]
        joined, layout = ws.batch(robots)
        sim = ws.Simulator(joined, dt=dt, device=a.device, initial_positions=layout.join([d["q_start"]] * B))
        fb = StateFeedback.batched(sim, layout, [d["L"]] * B, d["Wv"], d["Wd"], d["free"], d["q_eq"],
                                   np.zeros(robot.num_cables))
        build = time.perf_counter() - t
        stepper = _FeedbackSteps(sim, fb)
        for _ in range(max(1, a.warmup)):
            stepper.step(None)
        wp.synchronize_device(dev)
        sec, its, _ = time_steps(stepper, None, a.steps)
        ms = 1e3 * sec
        floor = None if bw is None else 1e3 * cg_iteration_bytes(sim.solver) / bw
        rows.append(dict(B=B, ms_per_step=ms, robot_steps_per_s=1e3 * B / ms, cg_its=its, floor=floor))
        per_it = f"{ms / its:.4f}" if its else "-"          # the CPU's lagged Cholesky counts no CG iterations here
        print(f"| {B} | {joined.num_nodes} | {build:.1f} | {ms:.2f} | {1e3 * B / ms:.0f} | {its:.1f} | {per_it} | "
              f"{'-' if floor is None else f'{floor:.4f}'} |", flush=True)
        del sim, fb, stepper
    if a.settle:
        settle(d, box, max(a.robots), a.settle, a.device, a.seed, a.record_every, a.csv)
    return rows


def settle(d, box, B, duration, device, seed, record_every, csv):
    """The Monte Carlo of scenes/trunk_robustness.py at B robots a gain, each gain one batch on `device`."""
    import pandas as pd
    scene = _scene()
    gains = dict(open_loop=np.zeros_like(d["L"]), nominal=d["L_nominal"], robust=d["L"])
    dt = float(d["dt"])
    run = scene.make_runner(False, gains, d["Wv"], d["Wd"], d["free"], d["q_eq"], d["q_start"], dt, duration,
                            device, record_every=record_every)
    rows = scene.monte_carlo_rows(box, B - B // 16, B // 16, seed)
    out = []
    for gain in scene.GAINS:
        mine = [r for r in rows if r["gain"] == gain]
        t = time.perf_counter()
        res = run(mine)
        out += [dict(r, **m) for r, m in zip(mine, res)]
        print(f"# {gain}: {len(mine)} robots x {int(round(duration / dt))} steps in {time.perf_counter() - t:.1f} s "
              f"(simulation {res[0]['batch_wall_s']:.1f} s)", flush=True)
    table = pd.DataFrame(out)
    if csv:
        table.to_csv(csv, index=False)
    print(f"\n| gain / robots | robots | converged | settle median [s] | p90 [s] | max [s] |")
    print("| --- | --- | --- | --- | --- | --- |")
    for k, s in scene.summarize(table).items():
        print(f"| {k} | {s['robots']} | {s['converged']:.1%} | {s['settle_median_s']:.2f} | {s['settle_p90_s']:.2f} | "
              f"{s['settle_max_s']:.2f} |")
    return table


def _scene():
    """scenes/trunk_robustness.py as a module (its runner, rows and summary)."""
    import importlib.util
    path = Path(__file__).resolve().parent.parent / "scenes" / "trunk_robustness.py"
    spec = importlib.util.spec_from_file_location("trunk_robustness", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _FeedbackSteps:
    """`time_steps` steps a simulator with tensions; this one steps it under the device feedback."""

    def __init__(self, sim, fb):
        self.sim, self.fb = sim, fb
        self.solver, self.device = sim.solver, sim.device

    def step(self, _u):
        self.sim.step(feedback=self.fb)


if __name__ == "__main__":
    main()
