"""The generated trunk against the SOFA SoftRobots trunk mesh: linear dynamics and open loop.

For the SOFA mesh (../shared/meshes/softrobots-trunk, loaded as `scenes/trunk.py --mesh ... --cables
...` loads it) and each generated preset, all through `ws.trunk_robot` (the scene's silicone, lumped
mass, Rayleigh 0.1/0.1, the base box z in [0, 20] mm, gravity along -y, 8 cables), this prints:

- the first six eigenfrequencies [Hz] of the model linearised at the gravity equilibrium (u0 = 0):
  generalised eigenvalues of (K, M), K the tangent stiffness, M the lumped mass, on the free DOFs;
- total mass [kg], volume [mm^3], node count and state dimension 2n;
- the open loop of the scene's release: the equilibrium with cable 0 pulled by an extra 0.3 N,
  released at u0 = 0, implicit Euler at dt 0.01 s for 10 s; settling time (2% of ||d(0)||) and
  oscillations (sign changes of <d(t), d(0)>) from `warpsoft.io.metrics.summary`, as the scene
  computes them;

each with its difference relative to the SOFA mesh.

    python scripts/compare_trunks.py [--presets softrobots paper] [--no-release] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

import warpsoft as ws
from warpsoft.cli import quiet_warp
from warpsoft.io import metrics
from warpsoft.robots import read_sofa_cables

# ../shared beside the repository (as CI has it), or WARPSOFT_SHARED
SHARED = Path(os.environ.get("WARPSOFT_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "meshes" / "softrobots-trunk"
N_MODES = 6


def sofa_trunk(folder=SHARED):
    """The SOFA mesh as the scene builds it from --mesh/--cables (mm -> m): ws.trunk_robot, lumped mass."""
    mesh = ws.TetMesh.load(Path(folder) / "trunk.vtk", scale=1e-3)
    return ws.trunk_robot(mesh, cables=read_sofa_cables(Path(folder) / "trunk_cables.json", scale=1e-3))


def eigenfrequencies(lin, k=N_MODES):
    """The k lowest eigenfrequencies [Hz] of K x = w^2 M x (shift-invert Lanczos about 0)."""
    w = spla.eigsh(lin.K.tocsc(), k=k, M=lin.M.tocsc(), sigma=0.0, which="LM", return_eigenvectors=False)
    return np.sort(np.sqrt(w)) / (2 * np.pi)


def release(robot, lin, *, cable=0, tension=0.3, dt=0.01, duration=10.0, device="cpu"):
    """The scene's open loop: start at the equilibrium with `cable` pulled by `tension` [N], run at u0."""
    u0 = lin.u0
    u_pull = u0.copy()
    u_pull[cable] += tension
    q_start = robot.equilibrium(u_pull, guess=lin.q0.reshape(-1, 3)).positions
    sim = ws.Simulator(robot, dt=dt, device=device, initial_positions=q_start)
    tr = sim.run(duration, tensions=u0, progress=False)
    T = len(tr.times)
    v = tr.velocities.reshape(T, -1)[:, lin.free_dofs]
    d = (tr.positions.reshape(T, -1) - lin.q0[None])[:, lin.free_dofs]
    return metrics.summary(tr.times, d, v, tr.tensions, u0=u0)


def measure(name, robot, *, with_release=True, **release_options):
    t0 = time.perf_counter()
    lin = robot.linearize(np.zeros(robot.num_cables))
    row = dict(name=name, nodes=robot.num_nodes, tets=robot.mesh.num_tets, states=2 * lin.n,
               mass_kg=float(robot.total_mass_kg), volume_mm3=float(robot.mesh.volume * 1e9),
               freqs_hz=eigenfrequencies(lin).tolist())
    if with_release:
        s = release(robot, lin, **release_options)
        row.update(settling_time_s=s["settling_time_s"], settled=s["settled"], oscillations=s["oscillations"],
                   overshoot=s["overshoot"])
    row["wall_s"] = time.perf_counter() - t0
    return row


def rel(a, b):
    return (a - b) / b


def table(rows):
    ref = rows[0]
    lines = []
    cols = ["f1", "f2", "f3", "f4", "f5", "f6"]
    head = f"| {'trunk':22s} | " + " | ".join(f"{c:>13s}" for c in cols)
    head += " | mass [g] | volume [mm^3] | nodes | 2n | settle [s] | osc. |"
    lines.append(head)
    lines.append("|" + "|".join("-" * (len(p)) for p in head.split("|")[1:-1]) + "|")
    for r in rows:
        f = np.asarray(r["freqs_hz"])
        if r is ref:
            fs = [f"{x:13.3f}" for x in f]
            m = f"{r['mass_kg'] * 1e3:8.2f}"
            v = f"{r['volume_mm3']:13.0f}"
            st = f"{r['settling_time_s']:10.2f}" if "settling_time_s" in r else f"{'-':>10s}"
            osc = f"{r['oscillations']:4d}" if "oscillations" in r else f"{'-':>4s}"
        else:
            fr = np.asarray(ref["freqs_hz"])
            fs = [f"{x:6.3f} ({100 * rel(x, y):+4.1f}%)" for x, y in zip(f, fr)]
            m = f"{r['mass_kg'] * 1e3:5.2f} ({100 * rel(r['mass_kg'], ref['mass_kg']):+.1f}%)"
            v = f"{r['volume_mm3']:6.0f} ({100 * rel(r['volume_mm3'], ref['volume_mm3']):+.1f}%)"
            if "settling_time_s" in r and "settling_time_s" in ref:
                st = f"{r['settling_time_s']:4.2f} ({100 * rel(r['settling_time_s'], ref['settling_time_s']):+.0f}%)"
                osc = f"{r['oscillations']} ({100 * rel(r['oscillations'], ref['oscillations']):+.0f}%)"
            else:
                st, osc = "-", "-"
        lines.append(f"| {r['name']:22s} | " + " | ".join(fs) + f" | {m} | {v} | {r['nodes']:5d} | {r['states']:5d} | {st} | {osc} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared", default=str(SHARED), help="folder of the SOFA trunk (trunk.vtk, trunk_cables.json)")
    p.add_argument("--presets", nargs="+", default=["softrobots", "paper"], help="generated presets to compare")
    p.add_argument("--no-release", action="store_true", help="eigenfrequencies only (no 10 s open-loop runs)")
    p.add_argument("--duration", type=float, default=10.0, help="open-loop run [s]")
    p.add_argument("--dt", type=float, default=0.01, help="time step [s]")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    quiet_warp()
    if not (Path(args.shared) / "trunk.vtk").exists():
        raise SystemExit(f"compare_trunks: {args.shared}/trunk.vtk not found; pass --shared or set WARPSOFT_SHARED")
    opts = dict(with_release=not args.no_release, dt=args.dt, duration=args.duration, device=args.device)
    rows = [measure("SOFA mesh", sofa_trunk(args.shared), **opts)]
    for preset in args.presets:
        rows.append(measure(f"generated {preset!r}", ws.trunk_robot(preset=preset), **opts))
    print(f"# {platform.machine()}, {os.cpu_count()} CPUs; eigenfrequencies [Hz] at the gravity equilibrium "
          f"(u0 = 0); open loop: release of cable 0 (+0.3 N), dt {args.dt} s, {args.duration} s")
    print(table(rows))
    for r in rows:
        print(f"# {r['name']}: {r['tets']} tets, overshoot {r.get('overshoot', float('nan')):.3f}, {r['wall_s']:.1f} s wall")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
