"""The reduced observer in the loop as device kernels (warpsoft.control.output_feedback, issue 25).

Truths: the host reference of the observer (OutputFeedback.tensions / update, numpy) fed with the
readings the Simulator records (traj.outputs without noise, traj.measurements with it, both computed
on the host from the recorded states by warpsoft.sim.sensors); the applied tensions are the
trajectory's record. A small two-cable beam with two markers and a cable encoder."""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from _systems import TWO_CABLE_H, TWO_CABLE_L, modal_basis, two_cable_beam  # noqa: E402

import warpsoft as ws  # noqa: E402
from warpsoft.control.design import design_controller  # noqa: E402
from warpsoft.control.observer import design_observer  # noqa: E402
from warpsoft.control.output_feedback import ObserverFeedback  # noqa: E402
from warpsoft.errors import ModelError  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_blas_thread")

DT = 0.01
STD = 2e-5      # [m]: visible against the ~1e-3 m deflections


def sensed_beam(markers=(("tip", 1.0), ("mid", 0.5)), encoder=True, std=STD):
    """tests/_systems.two_cable_beam with markers on its axis at the given fractions of its length and
    an encoder on the top cable."""
    L, H = TWO_CABLE_L, TWO_CABLE_H
    robot = two_cable_beam()
    for name, f in markers:
        robot.add_marker(name, [f * L, 0.5 * H, 0.5 * H], noise_std=std)
    if encoder:
        robot.add_cable_sensor("enc_top", "top", noise_std=std)
    return robot


@pytest.fixture(scope="module")
def design():
    robot = sensed_beam()
    lin = robot.linearize([0.1, 0.1])
    proj = modal_basis(lin, 2, 2)
    ctrl = design_controller(lin, proj, dt=DT)
    ofb = design_observer(lin, proj, ctrl)
    assert ofb.certificate.verified
    start = robot.equilibrium([0.25, 0.05], guess=lin.q0.reshape(-1, 3)).positions
    return robot, lin, ofb, start


def host_loop(ofb, readings, xi0):
    """xi_k and u_k of the host reference driven by the recorded readings."""
    xi, xis, us = np.asarray(xi0, float), [np.asarray(xi0, float)], []
    for y in readings:
        us.append(ofb.tensions(xi))
        xi = ofb.update(xi, y)
        xis.append(xi)
    return np.array(xis), np.array(us)


@pytest.mark.parametrize("noisy", [False, True])
def test_device_observer_matches_host_reference(design, noisy, device):
    robot, lin, ofb, start = design
    steps = 60
    sim = ws.Simulator(robot, dt=DT, initial_positions=start, sensor_seed=7, device=device, graph=False)
    obs = ObserverFeedback(sim, ofb, noisy=noisy, history=steps)
    tr = sim.run(steps * DT, tensions=obs)
    assert tr.measurements is not None                      # the sensors are noisy: the record has both
    readings = (tr.measurements if noisy else tr.outputs)[:steps]
    # the device read exactly the recorded readings (noise drawn from default_rng((seed, step)))
    np.testing.assert_allclose(obs.readings(), readings, rtol=0, atol=1e-12)
    if noisy:
        assert np.abs(tr.measurements - tr.outputs).max() > 0.5 * STD   # the noise is really there
    xis, us = host_loop(ofb, readings, np.zeros(ofb.r))
    est = obs.estimates()
    assert est.shape == xis.shape
    scale = np.abs(xis).max()
    assert scale > 1e-4                                     # the estimate moves (the start is off equilibrium)
    np.testing.assert_allclose(est, xis, rtol=0, atol=1e-10 * scale)
    # recorded tensions: sample 0 is u(xi_0), sample k + 1 the tension held over step k
    np.testing.assert_allclose(tr.tensions[1:], us, rtol=0, atol=1e-10)
    np.testing.assert_allclose(tr.tensions[0], ofb.tensions(np.zeros(ofb.r)), rtol=0, atol=1e-12)
    assert tr.info["observer_steps"] == steps


def test_estimate_converges_in_closed_loop(design):
    """The certified loop: the estimate's error e = xi - W^T x shrinks (noise-free), against the state
    computed from the recorded trajectory."""
    robot, lin, ofb, start = design
    steps = 150
    sim = ws.Simulator(robot, dt=DT, initial_positions=start)
    obs = ObserverFeedback(sim, ofb, noisy=False, history=steps)
    tr = sim.run(steps * DT, tensions=obs)
    T = len(tr.times)
    v = tr.velocities.reshape(T, -1)[:, lin.free_dofs]
    d = (tr.positions.reshape(T, -1) - lin.q0[None])[:, lin.free_dofs]
    err = np.linalg.norm(obs.estimates() - np.hstack([v, d]) @ ofb.W, axis=1)
    assert err[0] > 0 and err[-1] < 0.1 * err[0]


def test_refuses_other_dt_and_other_sensors(design):
    robot, lin, ofb, start = design
    with pytest.raises(ModelError, match="dt"):
        ObserverFeedback(ws.Simulator(robot, dt=2 * DT), ofb)
    other = sensed_beam(encoder=False)                        # other outputs (no encoder)
    with pytest.raises(ModelError, match="outputs"):
        ObserverFeedback(ws.Simulator(other, dt=DT), ofb)
    moved = sensed_beam(markers=(("tip", 1.0), ("mid", 0.4)))  # same names, the marker elsewhere
    with pytest.raises(ModelError, match="signature"):
        ObserverFeedback(ws.Simulator(moved, dt=DT), ofb)
    bare = sensed_beam(markers=(), encoder=False)
    with pytest.raises(ModelError, match="no sensors"):
        ObserverFeedback(ws.Simulator(bare, dt=DT), ofb)


def test_device_readings_equal_host_sensors_at_random_states():
    """The measurement kernel (markers' positions and velocities, cable lengths with the pull point) against
    warpsoft.sim.sensors' host measurement at perturbed states."""
    import warp as wp

    from warpsoft.control.output_feedback import sensor_tables
    from warpsoft.kernels.observer_law import observer_kernels
    from warpsoft.sim import sensors as sen

    robot = sensed_beam()
    robot.add_marker("vel", [0.03, 0.005, 0.005], measure_velocity=True)
    robot.add_cable_sensor("enc_bottom", "bottom")
    rng = np.random.default_rng(0)
    t = sensor_tables(robot.sensors)
    p = len(sen.output_names(robot.sensors))
    S, vec3, vec4 = wp.float64, wp.types.vector(3, wp.float64), wp.types.vector(4, wp.float64)
    k = observer_kernels(S)["measure_innovation"]
    for _ in range(3):
        q = robot.mesh.nodes + 1e-3 * rng.standard_normal(robot.mesh.nodes.shape)
        v = rng.standard_normal(q.shape)
        y, nu = wp.zeros(p, dtype=S), wp.zeros(p, dtype=S)
        i32 = lambda a: wp.array(a, dtype=wp.int32)  # noqa: E731
        wp.launch(k, p, inputs=[wp.array(q, dtype=vec3), wp.array(v, dtype=vec3), i32(t["kind"]), i32(t["point"]),
                                i32(t["axis"]), i32(t["seg_start"]), i32(t["seg_end"]), wp.array(t["nodes"], dtype=wp.int32),
                                wp.array(t["weights"], dtype=vec4), wp.array(t["rest"], dtype=vec3), wp.zeros(p, dtype=S),
                                wp.zeros(p, dtype=S), wp.zeros((p, 1), dtype=S), wp.zeros(1, dtype=S), y, nu])
        truth = sen.measure_all(robot.sensors, q, v)
        assert np.abs(truth).max() > 0
        np.testing.assert_allclose(y.numpy(), truth, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(nu.numpy(), truth, rtol=1e-14, atol=1e-15)


def test_cuda_graph_noise_free_observer_and_refusals(design):
    """Under CUDA graph capture a noise-free observer without history replays the same loop as the uncaptured
    one; a noisy one, or one with a history, is refused."""
    import warp as wp

    if not wp.is_cuda_available() or not wp.is_conditional_graph_supported():
        pytest.skip("needs CUDA with conditional graph nodes")
    robot, lin, ofb, start = design
    runs = []
    for graph in (False, True):
        sim = ws.Simulator(robot, dt=DT, initial_positions=start, device="cuda:0", graph=graph)
        assert sim.graph == graph
        obs = ObserverFeedback(sim, ofb, noisy=False)
        runs.append(sim.run(40 * DT, tensions=obs).tensions)
    assert np.abs(runs[0] - runs[0][0]).max() > 1e-4
    np.testing.assert_allclose(runs[1], runs[0], rtol=0, atol=1e-8)
    sim = ws.Simulator(robot, dt=DT, device="cuda:0", graph=True)
    with pytest.raises(ModelError, match="graph=False"):
        ObserverFeedback(sim, ofb)
    with pytest.raises(ModelError, match="graph=False"):
        ObserverFeedback(sim, ofb, noisy=False, history=10)


def test_simulator_runs_the_observer_given_as_tensions(design):
    """sim.run(T, tensions=ofb) builds the device observer (OutputFeedback.feedback_for): the same loop as an
    explicit ObserverFeedback."""
    robot, lin, ofb, start = design
    runs = []
    for explicit in (True, False):
        sim = ws.Simulator(robot, dt=DT, initial_positions=start, sensor_seed=3)
        runs.append(sim.run(20 * DT, tensions=ObserverFeedback(sim, ofb) if explicit else ofb))
    assert runs[1].info["feedback"] == "observer (explicit)"
    np.testing.assert_array_equal(runs[1].tensions, runs[0].tensions)
    with pytest.raises(ModelError, match="dt"):
        ws.Simulator(robot, dt=0.005).run(0.01, tensions=ofb)
