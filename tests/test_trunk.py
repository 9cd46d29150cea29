"""The shared SoftRobots trunk scene (../shared): loads, embeds its cables, is
stable at dt = 0.01 s, and its static shape is an equilibrium of the dynamics."""
import numpy as np

from _systems import shared_trunk_robot

import warpsoft as ws


def test_shared_trunk_scene_runs_stably():
    robot = shared_trunk_robot()
    assert robot.num_nodes == 709 and robot.mesh.num_tets == 1972
    assert len(robot.fixed_nodes) == 86
    assert robot.num_cables == 8
    assert np.isclose(robot.total_mass_kg, 0.042)
    # cable points up to ~0.8 mm outside the grooved surface are mapped, and reported
    assert max(c.distance.max() for c in robot.cables) < 1e-3
    assert any("outside the mesh" in r for r in robot.report)
    eq = robot.equilibrium()
    assert eq.relative_residual < 1e-7
    sag = (eq.positions - robot.mesh.nodes)[:, 1].min()
    assert sag < -0.05  # this soft trunk hangs far under gravity (large rotations)
    # started at its static shape the dynamics stay there; under tension they stay bounded
    sim = ws.Simulator(robot, dt=0.01, initial_positions=eq.positions)
    tr = sim.run(0.3)
    assert np.abs(tr.positions[-1] - eq.positions).max() < 1e-6 * abs(sag)
    sim.reset(eq.positions)
    u = np.zeros(8)
    u[0] = 0.3
    tr = sim.run(1.0, tensions=u)
    assert np.all(np.isfinite(tr.positions))
    assert np.abs(tr.positions[-1] - eq.positions).max() > 1e-3
