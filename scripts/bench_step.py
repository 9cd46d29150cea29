"""Benchmark: milliseconds per implicit step (median) of the trunk.

Cases: the shared SoftRobots trunk (709 nodes, 1972 tets, its 8 cables under
tension; needs ../shared) and the generated paper-size trunk
(ws.meshes.trunk(preset="paper"), ~1550 nodes, 8 cables), each started from its
static equilibrium, on every linear solver of the device. Prints a table;
`--markdown` prints rows for BENCHMARKS.md.

    python scripts/bench_step.py [--device cpu|cuda:0] [--steps 100] [--dtype float64]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import warpsoft as ws

# ../shared beside the repository (as CI has it), or WARPSOFT_SHARED
SHARED = Path(os.environ.get("WARPSOFT_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "meshes" / "softrobots-trunk"


def shared_trunk():
    mesh = ws.TetMesh.load(SHARED / "trunk.vtk", scale=1e-3)
    robot = ws.SoftRobot(mesh, ws.Material(450e3, 0.45, 1080.0), rayleigh_mass=0.1, rayleigh_stiffness=0.1,
                         gravity=(0, -9.81, 0), mass="uniform", total_mass=0.042)
    robot.fix_box((-0.02, -0.02, 0.0), (0.02, 0.02, 0.02))
    for name, c in json.loads((SHARED / "trunk_cables.json").read_text()).items():
        robot.add_cable(np.asarray(c["all_points"])[c["indices_used"]] * 1e-3, name=name)
    return robot


def generated_trunk(preset="softrobots", resolution=None):
    """The generated trunk with the SoftRobots scene's material, damping, base and cables."""
    mesh = ws.meshes.trunk(preset=preset) if resolution is None else ws.meshes.trunk(resolution=tuple(resolution))
    robot = ws.SoftRobot(mesh, ws.Material(450e3, 0.45, 1080.0), rayleigh_mass=0.1, rayleigh_stiffness=0.1,
                         gravity=(0, -9.81, 0))
    robot.fix_box((-0.02, -0.02, 0.0), (0.02, 0.02, 0.02))
    for name, pts in ws.meshes.trunk_cables(mesh):
        robot.add_cable(pts, name=name)
    return robot


def time_steps(sim, u, steps):
    """Median wall time of one step [s] (device synchronised), CG iterations and factorisations per step."""
    s = sim.solver
    it0, f0 = s.total_iterations, s.factorizations
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        sim.step(u)
        wp.synchronize_device(sim.device)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), (s.total_iterations - it0) / steps, (s.factorizations - f0) / steps


def bench(robot, eq, device, dtype, solver, steps, tol):
    u = np.full(robot.num_cables, 0.05)
    u[0] = 0.3
    sim = ws.Simulator(robot, dt=0.01, device=device, dtype=dtype, linear_solver=solver, tol=tol,
                       initial_positions=eq.positions)
    sim.run(0.05, tensions=u)  # warm-up: kernel compilation, first factorisation
    sec, its, lus = time_steps(sim, u, steps)
    return dict(ms=1e3 * sec, iterations=its, factorizations=lus, tol=sim.solver.tol)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--tol", type=float, default=None, help="relative solve tolerance (default: the solver's)")
    ap.add_argument("--markdown", action="store_true")
    a = ap.parse_args(argv)
    solvers = ["scipy-lagged-lu", "scipy-direct", "scipy-cg"] if a.device == "cpu" else ["warp-cg"]
    cases = []
    if (SHARED / "trunk.vtk").exists():
        cases.append(("SoftRobots trunk (shared)", shared_trunk))
    else:
        print(f"# {SHARED} not found: skipping the shared trunk", file=sys.stderr)
    cases.append(("generated trunk, preset 'paper'", lambda: generated_trunk("paper")))
    rows = []
    for name, make in cases:
        robot = make()
        eq = robot.equilibrium()
        for solver in solvers:
            r = bench(robot, eq, a.device, a.dtype, solver, a.steps, a.tol)
            rows.append((name, robot.num_nodes, robot.mesh.num_tets, solver, r))
            print(f"{name:34s} {robot.num_nodes:6d} nodes {robot.mesh.num_tets:6d} tets  {solver:16s} "
                  f"{r['ms']:8.2f} ms/step  tol {r['tol']:.0e}  {r['iterations']:7.1f} it/step  "
                  f"{r['factorizations']:.2f} LU/step", flush=True)
    if a.markdown:
        print(f"\n{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
              f"{a.device}, {a.dtype}, warp {wp.__version__}, median of {a.steps} steps\n")
        print("| mesh | nodes | tets | solver | ms/step | tol | CG it/step | LU/step |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, n, t, solver, r in rows:
            print(f"| {name} | {n} | {t} | {solver} | {r['ms']:.2f} | {r['tol']:.0e} | {r['iterations']:.1f} | "
                  f"{r['factorizations']:.2f} |")


if __name__ == "__main__":
    main()
