"""CPU/CUDA parity of the trunk simulation.

The trunk (the shared SoftRobots mesh if found, else the generated one with
preset "softrobots") is started at its static equilibrium and pulled by cable 0
for `--steps` implicit steps, on the CPU (scipy sparse LU, exact) and on CUDA
(each of `--solvers` at a tight tolerance), in float64 and float32. Prints the relative
difference of the final positions: targets 1e-9 (float64) and 1e-4 (float32). Against the
float64 LU reference a float32 run also carries float32's own error (on the CPU with an exact LU
of the float32 matrix, 2.6e-4 after 100 steps on the SoftRobots trunk, from the element kernels'
float32 arithmetic: BENCHMARKS.md), so with `--same-on-cpu` the same solver, dtype and tolerance
also run on the CPU and the device is compared with that too.

    python scripts/check_cuda.py [--steps 100] [--tol64 1e-14] [--tol32 1e-6] [--solvers warp-cg fused-cg]

`--cpu-cache DIR` keeps the CPU runs' final positions there (one .npz per solver, dtype, tolerance
and step count) and reads them back when present: run it once with `--device cpu` to fill DIR,
then pass the same DIR to the CUDA run, which then skips the CPU runs. The table's header says
where the CPU figures come from.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.solvers import make

from _common import generated_trunk, have_shared, shared_trunk


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--tol64", type=float, default=1e-14)
    ap.add_argument("--tol32", type=float, default=1e-6)
    ap.add_argument("--solvers", nargs="*", default=["fused-cg", "warp-cg"], choices=["fused-cg", "warp-cg"])
    ap.add_argument("--device", default="cuda:0", help="the device compared with the CPU reference")
    ap.add_argument("--same-on-cpu", action="store_true",
                    help="also run each solver and dtype on the CPU and compare the device with it")
    ap.add_argument("--cpu-cache", default=None, help="read (or write) the CPU runs' final positions here")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    robot = shared_trunk() if have_shared() else generated_trunk("softrobots")
    eq = robot.equilibrium()
    u = np.zeros(robot.num_cables)
    u[0] = 0.3
    dur = a.steps * 0.01

    def run(device, dtype, solver, tol):
        linear = make(solver, device) if tol is None else make(solver, device, tol=tol)
        sim = ws.Simulator(robot, dt=0.01, device=device, dtype=dtype, linear_solver=linear,
                           initial_positions=eq.positions)
        t = time.perf_counter()
        tr = sim.run(dur, tensions=u, record_every=a.steps)
        return tr.positions[-1], time.perf_counter() - t, tr.info

    import pathlib
    import platform

    def cache_path(dtype, solver, tol):
        name = f"cpu-{solver}-{dtype}-{tol if tol is None else f'{tol:g}'}-{a.steps}.npz"
        return None if a.cpu_cache is None else pathlib.Path(a.cpu_cache) / name

    def save(dtype, solver, tol, q):
        path = cache_path(dtype, solver, tol)
        machine = f"{platform.node()} ({platform.processor() or platform.machine()}), {time.strftime('%Y-%m-%d')}"
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, q=q, machine=machine)
        return machine

    def run_cpu(dtype, solver, tol):
        """The CPU run's final positions, wall time (NaN when read from --cpu-cache) and machine."""
        path = cache_path(dtype, solver, tol)
        if path is not None and path.exists():
            z = np.load(path)
            return z["q"], float("nan"), str(z["machine"])
        q, t, _ = run("cpu", dtype, solver, tol)
        return q, t, save(dtype, solver, tol, q)

    run_cpu.save = save

    ref, t_ref, cpu_machine = run_cpu("float64", "scipy-direct", None)
    disp = np.linalg.norm(ref - eq.positions)
    # each row is printed as it comes
    print(f"trunk: {robot.num_nodes} nodes, {robot.mesh.num_tets} tets; {a.steps} steps from the equilibrium, "
          f"cable 0 at 0.3 N; CPU reference (scipy LU) {t_ref:.1f} s, run on {cpu_machine}; "
          f"device {wp.get_device(a.device).name}")
    print("| solver | dtype | CG tol | rel. diff. positions | rel. diff. displacement | target | pass | CG it/step "
          "| unconverged | wall [s] | rel. diff. to the same run on the CPU |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
    rows = []
    for solver, (dtype, tol, target) in [(s, c) for c in (("float64", a.tol64, 1e-9), ("float32", a.tol32, 1e-4))
                                         for s in a.solvers]:
        q, t, info = run(a.device, dtype, solver, tol)
        if a.same_on_cpu and wp.get_device(a.device).is_cpu and a.cpu_cache is not None:
            run_cpu.save(dtype, solver, tol, q)  # filling the cache: this run is the CPU run
        rel = float(np.linalg.norm(q - ref) / np.linalg.norm(ref))
        rel_d = float(np.linalg.norm(q - ref) / disp)
        r = dict(solver=solver, dtype=dtype, tol=tol, rel_positions=rel, rel_displacement=rel_d, target=target,
                 passed=rel <= target, wall_s=t, cg_iterations_per_step=info["linear_iterations"] / a.steps,
                 unconverged=info["unconverged_solves"])
        if a.same_on_cpu:
            q_cpu = run_cpu(dtype, solver, tol)[0]
            r["rel_positions_to_cpu"] = float(np.linalg.norm(q - q_cpu) / np.linalg.norm(q_cpu))
        rows.append(r)
        print(f"| {solver} | {r['dtype']} | {r['tol']:.0e} | {r['rel_positions']:.2e} | {r['rel_displacement']:.2e} | "
              f"{r['target']:.0e} | {r['passed']} | {r['cg_iterations_per_step']:.0f} | {r['unconverged']} | "
              f"{r['wall_s']:.1f} | {r.get('rel_positions_to_cpu', float('nan')):.2e} |", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
