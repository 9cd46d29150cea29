"""Per-step cost of the observer in the loop (warpsoft.control.output_feedback.ObserverFeedback) against
the state feedback's (StateFeedback) on the generated trunk (~700 nodes) on the CPU.

The per-step cost does not depend on the gains' values, so the observer here is the reduced model of a
modal basis (r = 3 + 3) with a fixed small gain (not designed: no LMI, seconds instead of a minute);
the markers are scenes/trunk_output_feedback.py's three (p = 9, noise 0.1 mm). Medians of `--steps`
steps (after 5 warm-up steps), each run `--repeats` times interleaved:

- step: one Simulator.step(feedback=...) (assembly, solve, the feedback's kernels);
- kernels: the feedback's update_tensions(first=True) alone, as the integrator calls it.

    python scripts/bench_output_feedback.py [--steps 200] [--repeats 3]
"""
import argparse
import os
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "scenes"))
import warpsoft as ws  # noqa: E402
from warpsoft.cli import quiet_warp  # noqa: E402
from warpsoft.control.feedback import StateFeedback  # noqa: E402
from warpsoft.control.observer import OutputFeedback, discrete_reduced_model  # noqa: E402
from warpsoft.control.output_feedback import ObserverFeedback  # noqa: E402
import trunk_output_feedback as scene  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    quiet_warp()
    robot = ws.trunk_robot()
    for name, point in scene.marker_points(robot):
        robot.add_marker(name, point, noise_std=1e-4)
    m = robot.num_cables
    lin = robot.linearize(np.zeros(m))
    proj = scene.modal_projection(lin)
    dt = 0.01
    A_d, B_d = discrete_reduced_model(lin, proj, dt)
    V = np.zeros((2 * lin.n, 6))
    W = np.zeros_like(V)
    V[:lin.n, :3], V[lin.n:, 3:] = proj.Vv, proj.Vd
    W[:lin.n, :3], W[lin.n:, 3:] = proj.Wv, proj.Wd
    C = lin.C.toarray()
    L = 1e-3 * np.random.default_rng(0).standard_normal((m, 6))
    G = 1e-3 * np.random.default_rng(1).standard_normal((6, C.shape[0]))
    ofb = OutputFeedback(A_d, B_d, C @ V, G, L, np.zeros(m), lin.y0, W, V, dt, {}, output_names=lin.output_names,
                         sensor_signature=robot.sensor_signature())
    q_start = robot.equilibrium(np.r_[0.3, np.zeros(m - 1)], guess=lin.q0.reshape(-1, 3)).positions
    print(f"# generated trunk: {robot.num_nodes} nodes, m = {m}, p = {C.shape[0]}, r = 6, dt = {dt}, {args.device}, "
          f"{args.steps} steps x {args.repeats}, {time.strftime('%Y-%m-%d %H:%M')}, load {os.getloadavg()[0]:.2f}")
    res = {}
    for rep in range(args.repeats):
        for name in ("state_feedback", "observer_noisy", "observer_noise_free"):
            sim = ws.Simulator(robot, dt=dt, device=args.device, initial_positions=q_start)
            if name == "state_feedback":
                fb = StateFeedback(sim, L, proj.Wv, proj.Wd, lin.free_dofs, lin.q0, np.zeros(m))
            else:
                fb = ObserverFeedback(sim, ofb, noisy=(name == "observer_noisy"))
            for _ in range(5):
                sim.step(feedback=fb)
            st, kt = [], []
            for _ in range(args.steps):
                t = time.perf_counter()
                sim.step(feedback=fb)
                wp.synchronize_device(sim.device)
                st.append(time.perf_counter() - t)
            for _ in range(args.steps):
                t = time.perf_counter()
                fb.update_tensions(sim.state.q, sim.state.v, dt, sim.control.tensions, first=True)
                wp.synchronize_device(sim.device)
                kt.append(time.perf_counter() - t)
            res.setdefault(name, []).append((np.median(st), np.median(kt)))
    base = np.median([s for s, _ in res["state_feedback"]])
    print(f"{'feedback':22s} {'step [ms]':>10s} {'kernels [ms]':>12s} {'kernels / SF step':>17s}")
    for name, v in res.items():
        s, k = np.median([a for a, _ in v]), np.median([b for _, b in v])
        print(f"{name:22s} {1e3 * s:10.3f} {1e3 * k:12.4f} {100 * k / base:16.1f}%")


if __name__ == "__main__":
    main()
