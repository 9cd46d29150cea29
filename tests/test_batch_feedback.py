"""StateFeedback.batched: robot k of a batch under its own gain follows the trajectory it follows
alone under StateFeedback (the Monte Carlo of scenes/trunk_robustness.py runs this way)."""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from _systems import collocated_damping, robot_and_basis  # noqa: E402

import warpsoft as ws  # noqa: E402
from warpsoft.control.feedback import StateFeedback  # noqa: E402
from warpsoft.errors import ModelError  # noqa: E402


def variant(robot, young, a):
    """The same beam and cables with another modulus and mass damping."""
    other = ws.SoftRobot(robot.mesh, ws.Material(young, 0.35, 1000.0), rayleigh_mass=a, rayleigh_stiffness=0.01,
                         gravity=(0.0, -9.81, 0.0))
    other.fix_nodes(np.flatnonzero(robot.fixed_mask))
    for c in robot.cables:
        other.cables.append(c)
    return other


def test_a_batch_under_its_own_gains_follows_each_robot_alone(device):
    robot, lin, Wb = robot_and_basis()
    robots = [variant(robot, 2e5, 0.5), variant(robot, 3e5, 0.2), variant(robot, 1.5e5, 0.8)]
    gains = [collocated_damping(lin, Wb, c) for c in (0.0, 0.3, 0.6)]
    gains[2][:, Wb.shape[1]:] = -0.05 * lin.H.toarray() @ Wb         # some displacement feedback too
    q_start = lin.q0.reshape(-1, 3) + 1e-3 * np.sin(np.arange(lin.q0.size)).reshape(-1, 3) * ~robot.fixed_mask[:, None]
    u0 = lin.u0
    alone = []
    for r, L in zip(robots, gains):
        sim = ws.Simulator(r, dt=0.01, device=device, initial_positions=q_start)
        fb = StateFeedback(sim, L, Wb, Wb, lin.free_dofs, lin.q0, u0)
        alone.append(sim.run(0.2, tensions=fb))
    joined, layout = ws.batch(robots)
    sim = ws.Simulator(joined, dt=0.01, device=device, initial_positions=layout.join([q_start] * 3))
    fb = StateFeedback.batched(sim, layout, gains, Wb, Wb, lin.free_dofs, lin.q0, u0)
    parts = layout.split(sim.run(0.2, tensions=fb), robots)
    for k, (a, b) in enumerate(zip(alone, parts)):
        scale = np.abs(a.positions - a.positions[0]).max()
        assert np.abs(b.positions - a.positions).max() < 1e-7 * scale, k
        np.testing.assert_allclose(b.tensions, a.tensions, rtol=1e-6, atol=1e-9)
    # the gains differ, so the robots' tensions do: the test sees a wrong assignment
    assert np.abs(parts[1].tensions - parts[2].tensions).max() > 1e-4


def test_batched_feedback_refuses_a_wrong_number_of_gains():
    robot, lin, Wb = robot_and_basis()
    joined, layout = ws.batch([variant(robot, 2e5, 0.5), variant(robot, 3e5, 0.5)])
    sim = ws.Simulator(joined, dt=0.01, device="cpu")
    L = collocated_damping(lin, Wb, 1.0)
    with pytest.raises(ModelError, match="1 gains for a batch of 2"):
        StateFeedback.batched(sim, layout, [L], Wb, Wb, lin.free_dofs, lin.q0, lin.u0)
    with pytest.raises(ModelError, match="q_eq must be"):
        StateFeedback.batched(sim, layout, [L, L], Wb, Wb, lin.free_dofs, lin.q0[:5], lin.u0)
