"""Reduced state feedback as a per-step kernel, and its implicit treatment."""
import numpy as np

import warpsoft as ws
from warpsoft.control.feedback import StateFeedback

from _systems import collocated_damping, robot_and_basis


def test_kernel_tensions_match_numpy(device, rng):
    robot, lin, Wb = robot_and_basis()
    Wv = np.c_[Wb, rng.standard_normal((lin.n, 1))]
    Wd = rng.standard_normal((lin.n, 2))
    Lg = rng.standard_normal((2, 5))
    sim = ws.Simulator(robot, dt=0.01, device=device)
    fb = StateFeedback(sim, Lg, Wv, Wd, lin.free_dofs, lin.q0, lin.u0, u_min=-0.5, u_max=0.6)
    import warp as wp
    out = wp.zeros(2, dtype=sim.model.scalar, device=sim.model.device)
    for _ in range(5):
        q = lin.q0.reshape(-1, 3) + 1e-3 * rng.standard_normal((robot.num_nodes, 3))
        v = 1e-2 * rng.standard_normal((robot.num_nodes, 3))
        q[robot.fixed_mask] = lin.q0.reshape(-1, 3)[robot.fixed_mask]
        v[robot.fixed_mask] = 0.0
        qa = wp.array(q, dtype=sim.model.vec3, device=sim.model.device)
        va = wp.array(v, dtype=sim.model.vec3, device=sim.model.device)
        fb.evaluate(qa, va, 0.0, out)
        ref = fb.reference_tensions(q, v)
        # the numpy formula with the reduced state written out: u0 + L [Wv^T v_f; Wd^T d_f]
        xi = np.r_[Wv.T @ v.ravel()[lin.free_dofs], Wd.T @ (q.ravel() - lin.q0)[lin.free_dofs]]
        np.testing.assert_allclose(ref, np.clip(lin.u0 + Lg @ xi, -0.5, 0.6), atol=1e-12)
        np.testing.assert_allclose(out.numpy(), ref, atol=1e-10)


def test_implicit_feedback_solves_the_coupled_step_exactly():
    robot, lin, Wb = robot_and_basis()
    Lg = collocated_damping(lin, Wb, 5.0)
    q_start = robot.equilibrium([0.3, 0.1]).positions
    sim = ws.Simulator(robot, dt=0.01, initial_positions=q_start, linear_solver="scipy-direct")
    fb = StateFeedback(sim, Lg, Wb, Wb, lin.free_dofs, lin.q0, lin.u0, implicit=True)
    v_n = sim.velocities()
    sim.step(feedback=fb)
    v1 = sim.velocities()
    # the applied tension is the feedback of the new velocity and the new position (implicit)
    u_expect = fb.reference_tensions(sim.positions(), v1)
    np.testing.assert_allclose(fb.last_tensions(), u_expect, rtol=1e-9, atol=1e-12)
    # and the step is the backward-Euler step under those tensions
    sim2 = ws.Simulator(robot, dt=0.01, initial_positions=q_start, linear_solver="scipy-direct")
    sim2.step(u_expect)
    np.testing.assert_allclose(sim2.velocities(), v1, atol=1e-9 * np.abs(v1).max())
    assert np.abs(v_n).max() == 0.0


def test_stiff_feedback_explicit_diverges_implicit_converges():
    robot, lin, Wb = robot_and_basis()
    Lg = collocated_damping(lin, Wb, 200.0)  # far faster than 1/dt
    q_start = robot.equilibrium([0.3, 0.1]).positions
    runs = {}
    for implicit in (True, False):
        sim = ws.Simulator(robot, dt=0.01, initial_positions=q_start, max_speed=10.0)
        fb = StateFeedback(sim, Lg, Wb, Wb, lin.free_dofs, lin.q0, lin.u0, implicit=implicit)
        try:
            runs[implicit] = sim.run(1.0, tensions=fb)
        except ws.SimulationError:
            runs[implicit] = None
    assert runs[False] is None  # explicit feedback at dt = 0.01 s runs away
    tr = runs[True]
    d = np.linalg.norm((tr.positions - lin.q0.reshape(-1, 3)).reshape(len(tr.times), -1), axis=1)
    assert d[-1] < 0.5 * d[0]
    # resolved: a run at a ten times smaller step gives nearly the same trajectory
    sim = ws.Simulator(robot, dt=0.001, initial_positions=q_start)
    fine = sim.run(1.0, tensions=StateFeedback(sim, Lg, Wb, Wb, lin.free_dofs, lin.q0, lin.u0, implicit=True),
                   record_every=10)
    df = np.linalg.norm((fine.positions - lin.q0.reshape(-1, 3)).reshape(len(fine.times), -1), axis=1)
    assert np.max(np.abs(df - d)) < 0.1 * d[0]
