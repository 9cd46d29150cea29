"""Overhead of `ws.sweep` per task on a LocalCluster of worker processes.

Each task is a batch of --robots small beams (81 nodes each, Young's modulus and cable tension
varying per robot) joined by `ws.batch` and simulated for --steps implicit steps on the Warp cpu
device (`batched=True`, one `fn(rows)` call per task). Inside the task, the function records its
own start and end (wall clock, the same clock in every process of one machine). Figures:

- busy: the sum of the tasks' in-task times; the median task time;
- overhead per task = (sweep wall time x workers - busy) / tasks: every worker-second the sweep
  held that did not run a task (scheduling, shipping rows and results, the driver's part files,
  the wait for the last task), spread over the tasks;
- gap: on each worker, the time between the end of one task and the start of its next (the
  steady-state dispatch cost), median over all such pairs;
- warm-up: the first task of each worker against the later ones (the worker's imports and its
  Warp module loads happen once per worker process).

The cluster is started before the clock (its start is reported apart): `--embedded` also times
`client=None`, cluster start and close included. "serial" runs the same tasks in this process
(`client="serial"`) for the in-process cost of the sweep itself.

    python scripts/bench_sweep.py [--tasks 16] [--robots 16] [--steps 80] [--workers 2] [--embedded]
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # warpsoft from a checkout
import warpsoft as ws  # noqa: E402
from warpsoft.cli import quiet_warp  # noqa: E402


def beam(young, cells=(8, 2, 2), length=0.05):
    """A cantilever beam [m] with one cable along its top (the batch tests' beam)."""
    mesh = ws.mesh.beam(size=(length, 0.01, 0.01), cells=cells)
    robot = ws.SoftRobot(mesh, ws.Material(young, 0.3, 1000.0), rayleigh_mass=0.5, rayleigh_stiffness=0.01,
                         gravity=(0.0, -9.81, 0.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[-0.01, 0.008, 0.005], [0.3 * length, 0.008, 0.005], [length, 0.008, 0.005]], pull_point=True)
    return robot


def run_batch(rows, steps, dt=0.01):
    """One task: the rows' robots as one ws.batch, `steps` steps; per row the tip's vertical
    displacement [m] and the task's own timing."""
    quiet_warp()
    start = time.time()
    robots = [beam(r["young"]) for r in rows]
    joined, layout = ws.batch(robots)
    sim = ws.Simulator(joined, dt=dt, device="cpu")
    traj = sim.run(steps * dt, tensions=layout.join([[r["tension"]] for r in rows]))
    out = []
    for robot, t in zip(robots, layout.split(traj, robots)):
        tip = int(np.argmax(robot.mesh.nodes.sum(axis=1)))
        out.append({"tip_y": float(t.positions[-1, tip, 1] - t.positions[0, tip, 1]), "pid": os.getpid()})
    end = time.time()
    return [dict(r, start=start, end=end) for r in out]


def figures(table, wall, workers, robots):
    """The overhead figures of one sweep's table (one line per row; a task's rows share its times)."""
    tasks = table.groupby(table["row"] // robots).first()
    durations = (tasks["end"] - tasks["start"]).to_numpy()
    busy = float(durations.sum())
    gaps, firsts, laters = [], [], []
    for _, w in tasks.sort_values("start").groupby("pid"):
        s, e = w["start"].to_numpy(), w["end"].to_numpy()
        gaps += list(s[1:] - e[:-1])
        firsts.append(e[0] - s[0])
        laters += list(e[1:] - s[1:])
    return dict(tasks=len(tasks), wall=wall, busy=busy, median_task=float(np.median(durations)),
                overhead=(wall * workers - busy) / len(tasks), gap=float(np.median(gaps)) if gaps else float("nan"),
                first=float(np.median(firsts)), later=float(np.median(laters)) if laters else float("nan"),
                workers_used=tasks["pid"].nunique())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", type=int, default=16)
    ap.add_argument("--robots", type=int, default=16, help="robots per task (batch_size)")
    ap.add_argument("--steps", type=int, default=80, help="implicit steps of dt = 0.01 s per task")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="sweeps on the started cluster; medians")
    ap.add_argument("--embedded", action="store_true", help="also time client=None (cluster start included)")
    a = ap.parse_args(argv)
    quiet_warp()
    import functools

    import distributed

    n = a.tasks * a.robots
    rng = np.random.default_rng(0)
    params = [{"young": float(E), "tension": float(u)}  # [Pa], [N]
              for E, u in zip(rng.uniform(2e5, 5e5, n), rng.uniform(0, 0.3, n))]
    fn = functools.partial(run_batch, steps=a.steps)
    common = dict(batch_size=a.robots, batched=True, progress=False)

    t = time.perf_counter()
    cluster = distributed.LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True,
                                       dashboard_address=":0")
    client = distributed.Client(cluster)
    start_s = time.perf_counter() - t
    rows = []
    results = []
    try:
        for k in range(a.repeats):
            with tempfile.TemporaryDirectory() as out:
                t = time.perf_counter()
                table = ws.sweep(fn, params, client, out=out, **common)
                wall = time.perf_counter() - t
            results.append(table)
            rows.append((f"{a.workers} workers, started cluster, out= (sweep {k + 1})",
                         figures(table, wall, a.workers, a.robots)))
    finally:
        client.close()
        cluster.close()
    if a.embedded:
        t = time.perf_counter()
        table = ws.sweep(fn, params, None, n_workers=a.workers, **common)
        wall = time.perf_counter() - t
        results.append(table)
        rows.append((f"{a.workers} workers, client=None (start and close included)",
                     figures(table, wall, a.workers, a.robots)))
    t = time.perf_counter()
    table = ws.sweep(fn, params, "serial", **common)
    wall = time.perf_counter() - t
    rows.append(("serial (this process)", figures(table, wall, 1, a.robots)))
    same = all(np.array_equal(r["tip_y"].to_numpy(), table["tip_y"].to_numpy()) for r in results)

    load = os.getloadavg()
    print(f"# {time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()} ({os.cpu_count()} cores), "
          f"load average {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}; {a.tasks} tasks of {a.robots} robots "
          f"(81 nodes each), {a.steps} steps a task; LocalCluster start {start_s:.2f} s; distributed tip_y equal to "
          f"serial: {same}")
    print("| run | wall s | busy s | median task s | overhead/task ms | % of median task | median gap ms | "
          "first task s | later tasks s | workers used |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, f in rows:
        print(f"| {name} | {f['wall']:.2f} | {f['busy']:.2f} | {f['median_task']:.3f} | {1e3 * f['overhead']:.1f} | "
              f"{100 * f['overhead'] / f['median_task']:.1f} | {1e3 * f['gap']:.1f} | {f['first']:.3f} | "
              f"{f['later']:.3f} | {f['workers_used']} |")
    dist = [f for name, f in rows if name.endswith(")") and "started cluster" in name]
    med = statistics.median(f["overhead"] / f["median_task"] for f in dist)
    print(f"\nmedian over the {len(dist)} sweeps on the started cluster: overhead {100 * med:.1f}% of the median "
          f"task (target < 5%)")


if __name__ == "__main__":
    main()
