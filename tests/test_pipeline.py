"""A small version of the whole pipeline (coarse trunk, short runs) on the CPU:
linearise, POD from nonlinear snapshots, certified designs, the closed loop in
the nonlinear simulation, and the scene script end to end."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import warpsoft as ws
from warpsoft.reduction.snapshots import chirp, step_release

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def coarse():
    mesh = ws.mesh.trunk(resolution=(2, 12))
    robot = ws.SoftRobot(mesh, ws.Material(450e3, 0.45, 1080.0), rayleigh_mass=0.1, rayleigh_stiffness=0.1,
                         gravity=(0.0, -9.81, 0.0))
    robot.fix_box((-0.02, -0.02, 0.0), (0.02, 0.02, 0.02))
    for name, pts in ws.mesh.trunk_cables(mesh):
        robot.add_cable(pts, name=name)
    lin = robot.linearize()
    m = robot.num_cables
    snaps = ws.collect_snapshots(robot, lin, excitations=[step_release(0, m, 0.2, 0.5, 0.5), chirp(m, 0.2, 1.0)],
                                 progress=False)
    proj = ws.pod(snaps, 3, 3)
    return robot, lin, proj


def V_of(lyap, lin, v, d):
    """V = s (v^T M v + 2 c v^T M d + d^T ((1 + z_k) K + c D + z_m M) d), written out here."""
    s, c, zm, zk = (lyap[k] for k in ("scale", "c", "z_m", "z_k"))
    Mv, Md, Kd, Dd = lin.M @ v, lin.M @ d, lin.K @ d, lin.D @ d
    return s * (v @ Mv + 2 * c * (v @ Md) + d @ ((1 + zk) * Kd + c * Dd + zm * Md))


def test_nonlinear_closed_loop_follows_the_certified_decay(coarse, tmp_path):
    robot, lin, proj = coarse
    dt = 0.01
    ctrl = ws.design_controller(lin, proj, lyapunov="extended", dt=dt)  # the sampled loop that runs
    lam = ctrl.certificate.lam
    assert ctrl.certificate.verified and lam > 0
    # a small initial deformation, where the linear model holds
    u = np.zeros(robot.num_cables)
    u[0] = 0.01
    q_start = robot.equilibrium(u, guess=lin.q0.reshape(-1, 3)).positions
    sim = ws.Simulator(robot, dt=dt, initial_positions=q_start)
    tr = sim.run(2.0, tensions=ctrl)  # the controller runs as a per-step device kernel
    T = len(tr.times)
    v = tr.velocities.reshape(T, -1)[:, lin.free_dofs]
    d = (tr.positions.reshape(T, -1) - lin.q0)[:, lin.free_dofs]
    V = np.array([V_of(ctrl.certificate.lyapunov, lin, v[k], d[k]) for k in range(T)])
    bound = V[0] * np.exp(-lam * tr.times)
    # tolerance: 10% for the nonlinearity and backward Euler's (1 + lam h)^-k in place of exp(-lam t)
    assert np.all(V <= 1.10 * bound), np.max(V / bound)
    assert V[-1] < V[0]
    # the saved controller runs the same closed loop
    ctrl.save(tmp_path / "ctrl.npz")
    again = ws.Controller.load(tmp_path / "ctrl.npz")
    np.testing.assert_array_equal(again.free_dofs, lin.free_dofs)
    sim.reset(q_start)
    np.testing.assert_allclose(sim.run(0.1, tensions=again).positions[-1], tr.positions[10], rtol=0, atol=1e-12)


def test_energy_design_certifies_added_damping(coarse):
    robot, lin, proj = coarse
    ctrl = ws.design_controller(lin, proj, lyapunov="energy")
    assert ctrl.certificate.verified
    assert np.abs(ctrl.L_d).max() == 0.0  # eq. (31) forces L_d = 0
    assert ctrl.certificate.lam == 0.0


def test_scene_runs_end_to_end(tmp_path):
    out = tmp_path / "trunk"
    cmd = [sys.executable, str(ROOT / "scenes" / "trunk.py"), "--quick", "--duration", "1.0", "--out", str(out),
           "--no-progress"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["runs"]) == {"open_loop", "energy", "extended", "extended_lqr", "lqr"}
    for name, r in metrics["runs"].items():
        assert Path(r["usd"]).exists()
        for key in ("settling_time_s", "overshoot", "oscillations", "certified_decay", "certificate_verified"):
            assert key in r
        if name in ("energy", "extended", "extended_lqr"):
            assert r["certificate_verified"] is True
    assert metrics["runs"]["lqr"]["certificate_verified"] is False
    for png in ("norms.png", "reduced_states.png", "tensions.png", "captured_energy.png"):
        assert (out / png).stat().st_size > 1000
    assert "settle" in res.stdout


def test_reduced_tip_response_converges_with_r(coarse):
    """The cable-to-tip step response of the mass-POD reduced model approaches the full linear
    model's as r grows (the trunk's r = 6 error is reported in BENCHMARKS.md)."""
    robot, lin, _ = coarse
    m = robot.num_cables
    snaps = ws.collect_snapshots(robot, lin, progress=False,
                                 excitations=[step_release(c, m, 0.2, 0.5, 0.5) for c in range(m)])
    t = np.arange(0.0, 2.0, 0.01)
    y = lin.step_response(t, amplitude=0.1).y
    errs = []
    for r in (1, 3, 8):
        red = ws.pod(snaps, r, r, inner_product="mass", M=lin.M).reduce(lin)
        errs.append(np.linalg.norm(red.step_response(t, amplitude=0.1, method="trapezoid").y - y) / np.linalg.norm(y))
    # POD is optimal for the snapshots, not for this response. The trunk has the SOFA mesh's
    # lightly damped dynamics (its tip rings through several bending pairs), so the error falls by
    # an order of magnitude from r = 1 only by r = 8: measured 1.00, 0.22, 0.068 (r = 2, 4, 6:
    # 0.22, 0.22, 0.14); on the SOFA mesh itself 1.00, 0.51, 0.039 (r = 6: 0.13)
    assert errs[1] < 0.5 * errs[0], errs
    assert errs[2] < 0.1 * errs[0] and errs[2] < errs[1], errs


def test_cli_linearize_passes_the_scenes_own_options_through(tmp_path):
    """`warpsoft linearize scene -o model.npz --out dir`: --out is the scene's option, not an
    abbreviation of linearize's --output."""
    from warpsoft import cli

    scene = tmp_path / "scene.py"
    scene.write_text(
        "import argparse\nimport numpy as np\nimport warpsoft as ws\nSEEN = []\n"
        "def parser():\n    p = argparse.ArgumentParser()\n    p.add_argument('--out')\n    return p\n"
        "def build_robot(args):\n    SEEN.append(args.out)\n"
        "    mesh = ws.mesh.beam(size=(0.05, 0.01, 0.01), cells=(4, 1, 1))\n"
        "    r = ws.SoftRobot(mesh, ws.Material(2e5, 0.3, 1000.0))\n"
        "    r.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))\n"
        "    r.add_cable([[0.01, 0.008, 0.005], [0.05, 0.008, 0.005]])\n    return r\n")
    out = tmp_path / "model.npz"
    cli.main(["linearize", str(scene), "-o", str(out), "--out", str(tmp_path / "scene_out")])
    assert out.exists() and not (tmp_path / "scene_out").exists()
    assert ws.LinearModel.load(out).m == 1
