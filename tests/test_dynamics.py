"""Implicit Euler: energy behaviour, Newton iterations, float32, divergence detection."""
import numpy as np
import pytest

import warpsoft as ws
from warpsoft.sim import forces as fem
from warpsoft.solvers import make

from _systems import exact

L, H = 0.05, 0.01


def beam_robot(alpha=0.0, beta=0.0, gravity=(0.0, -9.81, 0.0), **kw):
    mesh = ws.mesh.beam(size=(L, H, H), cells=(10, 2, 2))
    robot = ws.SoftRobot(mesh, ws.Material(2e5, 0.3, 1000.0), rayleigh_mass=alpha, rayleigh_stiffness=beta,
                         gravity=gravity, **kw)
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[0.2 * L, 0.8 * H, 0.5 * H], [L, 0.8 * H, 0.5 * H]], name="top")
    return robot


def total_energy(robot, model, q, v):
    """Kinetic + elastic + gravity potential [J]."""
    M = fem.mass_matrix(model)
    ke = 0.5 * v.ravel() @ (M @ v.ravel())
    return ke + fem.elastic_forces(model, q)["energy"].sum() - np.sum(robot.external_forces() * q)


def released(robot, device, dt, duration, **opts):
    q0 = robot.equilibrium(u0=[0.3]).positions  # deformed by the cable
    sim = ws.Simulator(robot, dt=dt, device=device, initial_positions=q0, **exact(device), **opts)
    tr = sim.run(duration)
    model = sim.model
    return np.array([total_energy(robot, model, q, v) for q, v in zip(tr.positions, tr.velocities)]), tr


def test_damped_release_never_gains_energy(device):
    robot = beam_robot(alpha=2.0, beta=0.01)
    E, tr = released(robot, device, 0.005, 0.5)
    assert np.all(np.diff(E) <= 1e-10 * abs(E[0])), np.diff(E).max()
    assert E[-1] < E[0]
    assert np.abs(tr.velocities[-1]).max() < np.abs(tr.velocities).max()


def test_undamped_dissipation_is_numerical_and_shrinks_with_dt(device):
    # a smooth start (the gravity sag, nearly the first bending mode), released without gravity:
    # backward Euler damps a mode of frequency w by about w^2 h per unit time
    q0 = beam_robot().equilibrium().positions
    loss = []
    for dt in (1e-3, 5e-4):
        robot = beam_robot(gravity=(0.0, 0.0, 0.0))
        sim = ws.Simulator(robot, dt=dt, device=device, initial_positions=q0, **exact(device))
        tr = sim.run(0.05)
        E = np.array([total_energy(robot, sim.model, q, v) for q, v in zip(tr.positions, tr.velocities)])
        assert np.all(np.diff(E) <= 1e-10 * abs(E[0]))  # backward Euler dissipates
        loss.append(E[0] - E[-1])
        assert 0 < loss[-1] < 0.5 * E[0]
    # first-order method: the numerical dissipation is roughly proportional to dt
    assert 0.3 < loss[1] / loss[0] < 0.7, loss


def test_newton_iterations_solve_backward_euler(device):
    """With Newton iterations, M (v1 - v0) = h f(q1, v1) and q1 = q0 + h v1 hold (the exact implicit step)."""
    robot = beam_robot(alpha=0.5, beta=0.01)
    h = 0.01
    q0 = robot.equilibrium(u0=[0.3]).positions
    results = {}
    for iters in (1, 10):
        sim = ws.Simulator(robot, dt=h, device=device, initial_positions=q0, newton_iterations=iters,
                           **exact(device))
        sim.step(np.zeros(1))
        results[iters] = (sim.positions(), sim.velocities())
    model = robot.host_model()
    free = robot.free_dofs
    M = fem.mass_matrix(model).tocsr()
    res = {}
    for iters, (q1, v1) in results.items():
        out = fem.elastic_forces(model, q1, w=v1)
        f = out["f"] + robot.external_forces() - (robot.rayleigh_mass * (M @ v1.ravel())).reshape(-1, 3) \
            - robot.rayleigh_stiffness * out["Kw"]
        r = (M @ v1.ravel() - h * f.ravel())[free]
        res[iters] = np.linalg.norm(r) / np.linalg.norm(h * robot.external_forces().ravel()[free] + 1e-30)
        np.testing.assert_allclose(q1, q0 + h * v1, atol=1e-14)
    assert res[10] < 1e-9 and res[10] < 1e-8 * res[1], res


def test_float32_trajectory_matches_float64(device):
    robot = beam_robot(alpha=1.0, beta=0.01)
    out = {}
    for dtype in ("float64", "float32"):
        sim = ws.Simulator(robot, dt=0.01, device=device, dtype=dtype, linear_solver="auto")
        out[dtype] = sim.run(0.2, tensions=[0.2]).positions[-1] - robot.mesh.nodes
    err = np.linalg.norm(out["float32"] - out["float64"]) / np.linalg.norm(out["float64"])
    assert err < 1e-3, err


@pytest.mark.parametrize("solver", ["scipy-direct", "scipy-lagged-lu", "scipy-cg", "warp-cg"])
def test_linear_solvers_agree(solver):
    robot = beam_robot(alpha=1.0, beta=0.01)
    ref = ws.Simulator(robot, dt=0.01, linear_solver="scipy-direct").run(0.1, tensions=[0.2]).positions[-1]
    sim = ws.Simulator(robot, dt=0.01, linear_solver=make(solver, tol=1e-12))
    tr = sim.run(0.1, tensions=[0.2])
    d = ref - robot.mesh.nodes
    assert np.linalg.norm(tr.positions[-1] - ref) < 1e-8 * np.linalg.norm(d)
    if solver in ("scipy-cg", "warp-cg"):
        assert tr.info["linear_iterations"] > 0
    assert tr.info["unconverged_solves"] == 0


def test_divergence_raises_simulation_error(device):
    robot = beam_robot()
    sim = ws.Simulator(robot, dt=0.01, device=device, max_speed=1e-9)
    with pytest.raises(ws.SimulationError, match=r"step 0 \(t = 0.01 s\)"):
        sim.run(0.05)


def test_trajectory_records_state_and_cables(device):
    robot = beam_robot(alpha=1.0)
    sim = ws.Simulator(robot, dt=0.01, device=device)
    tr = sim.run(0.1, tensions=lambda t, s: [0.1 * t], record_every=2)
    assert tr.positions.shape == (6, robot.num_nodes, 3)
    np.testing.assert_allclose(tr.times, np.arange(6) * 0.02, atol=1e-12)
    np.testing.assert_allclose(tr.positions[0], robot.mesh.nodes)
    assert len(tr.cable_paths) == 1 and tr.cable_paths[0].shape == (6, 2, 3)
    np.testing.assert_allclose(tr.cable_paths[0][-1], robot.cables[0].positions(tr.positions[-1]))
    # the fixed base does not move
    assert np.abs(tr.positions[:, robot.fixed_nodes] - robot.mesh.nodes[robot.fixed_nodes]).max() == 0.0


def test_tension_callback_sees_the_current_state(device):
    """A host callback u(t, state) gets the state the step starts from (read lazily from the
    device): here a numpy damping law of the tip's vertical velocity, checked against the record."""
    robot = beam_robot(alpha=0.1, beta=0.01)
    tip = int(np.argmax(robot.mesh.nodes[:, 0]))
    seen = []

    def u(t, state):
        seen.append((t, state.step, state.positions.copy(), state.velocities[tip, 1]))
        return [0.1 - 2.0 * state.velocities[tip, 1]]

    sim = ws.Simulator(robot, dt=0.01, device=device, **exact(device))
    tr = sim.run(0.1, tensions=u)
    assert len(seen) == 10  # the first sample's u is reused by the first step
    for k, (t, step, q, vy) in enumerate(seen):
        assert step == k and np.isclose(t, tr.times[k])
        np.testing.assert_allclose(q, tr.positions[k], rtol=0, atol=1e-15)
        # the sample after a step records the tensions applied over it
        np.testing.assert_allclose(tr.tensions[k + 1], [0.1 - 2.0 * vy])
    # the law's tension [N] changed with the motion, so each step's state was read anew
    assert np.ptp(tr.tensions[:, 0]) > 1e-6
