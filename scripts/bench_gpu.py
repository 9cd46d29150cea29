"""Benchmark of the step loop across mesh sizes and batch sizes (run it through the device tool
for CUDA figures; on the CPU it runs the small cases).

Part 1, one robot: the generated trunk at several resolutions (709 nodes / 2052 tets, 1577 / 5103,
about 20 000 and 100 000 tetrahedra): ms per step (median), CG iterations per step, ms per CG iteration, and, on
CUDA, the floor that memory bandwidth sets for one CG iteration: the bytes one iteration must
move (the BSR values and column indices once, the vector gathers and the CG vector updates) over
the card's copy bandwidth measured here (a large device-to-device copy, bytes read + written).

Part 2, batches: B copies of the 709- and 1577-node trunks (per-robot tensions) as one
block-diagonal system (warpsoft.batch): robot-steps per second for each B.

    python scripts/bench_gpu.py --device cuda:0 [--dtype float64] [--steps 20] [--sizes ...] [--batches ...]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.batch import batch

from bench_step import generated_trunk, time_steps

# key -> preset or (n_radial, n_axial, sectors) of the generated trunk: 709 nodes / 2052 tets,
# 1577 nodes / 5103 tets, then about 20 000 and 100 000 tetrahedra
RESOLUTIONS = {"700": None, "1550": "paper", "20k-tets": (4, 80, 7), "100k-tets": (6, 160, 8)}


def copy_bandwidth(device, nbytes=1 << 28):
    """Device-to-device copy bandwidth [B/s], counting bytes read plus bytes written."""
    a = wp.zeros(nbytes // 4, dtype=wp.float32, device=device)
    b = wp.zeros_like(a)
    wp.copy(b, a)
    wp.synchronize_device(device)
    ts = []
    for _ in range(10):
        t = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(device)
        ts.append(time.perf_counter() - t)
    return 2 * nbytes / float(np.median(ts))


def cg_iteration_bytes(model):
    """Bytes one CG iteration must move: BSR values + columns, the gathered x, y, and ~6 vector passes."""
    s = 8 if model.dtype == "float64" else 4
    n3 = 3 * model.num_nodes
    return model.nnzb * (9 * s + 4) + model.nnzb * 3 * s + n3 * s + 6 * 2 * n3 * s


def warm_time_steps(sim, u, steps):
    """One warm-up step (kernel compilation, first factorisation), then bench_step.time_steps."""
    sim.step(u)
    wp.synchronize_device(sim.device)
    sec, its, _ = time_steps(sim, u, steps)
    return sec, its


def robot_for(key):
    res = RESOLUTIONS[key]
    if res is None:
        return generated_trunk("softrobots")
    if isinstance(res, str):
        return generated_trunk(res)
    return generated_trunk(resolution=res)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--tol", type=float, default=1e-6, help="relative CG tolerance (the issue's 1e-6)")
    ap.add_argument("--sizes", nargs="*", default=["700", "1550", "20k-tets"], choices=list(RESOLUTIONS))
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 16])
    ap.add_argument("--batch-meshes", nargs="*", default=["700", "1550"], choices=["700", "1550"])
    a = ap.parse_args(argv)
    dev = wp.get_device(a.device)
    bw = None if dev.is_cpu else copy_bandwidth(dev)
    print(f"# {time.strftime('%Y-%m-%d')}, device {dev.name} ({a.device}), {a.dtype}, warp {wp.__version__}, "
          f"CG tol {a.tol:g}, median of {a.steps} steps" + (f", copy bandwidth {bw / 1e9:.0f} GB/s" if bw else ""))
    print("| trunk | nodes | tets | solver | ms/step | CG it/step | step ms / CG it | floor per CG it [ms] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for key in a.sizes:
        robot = robot_for(key)
        eq = robot.equilibrium()
        u = np.full(robot.num_cables, 0.05)
        sim = ws.Simulator(robot, dt=0.01, device=a.device, dtype=a.dtype, tol=a.tol, initial_positions=eq.positions)
        ms, its = warm_time_steps(sim, u, a.steps)
        floor = "-" if bw is None else f"{1e3 * cg_iteration_bytes(sim.model) / bw:.4f}"
        per_it = f"{1e3 * ms / its:.3f}" if its else "-"
        print(f"| ~{key} | {robot.num_nodes} | {robot.mesh.num_tets} | {sim.solver.linear_solver} | {1e3 * ms:.2f} | "
              f"{its:.1f} | {per_it} | {floor} |", flush=True)
    print("\n| trunk | B | nodes in batch | ms/step | robot-steps/s | CG it/step |")
    print("| --- | --- | --- | --- | --- | --- |")
    for key in a.batch_meshes:
        q_eq = robot_for(key).equilibrium().positions  # every robot starts at its equilibrium
        for B in a.batches:
            robots = [robot_for(key) for _ in range(B)]
            joined, layout = batch(robots)
            rng = np.random.default_rng(B)
            u = rng.uniform(0.0, 0.1, joined.num_cables)
            sim = ws.Simulator(joined, dt=0.01, device=a.device, dtype=a.dtype, tol=a.tol,
                               initial_positions=layout.join([q_eq] * B))
            ms, its = warm_time_steps(sim, u, a.steps)
            print(f"| ~{key} | {B} | {joined.num_nodes} | {1e3 * ms:.2f} | {B / ms:.0f} | {its:.1f} |", flush=True)


if __name__ == "__main__":
    main()
