"""Sensors (issue 25 part 1): markers and cable encoders, their linearisation C checked by central
finite differences of the nonlinear readings at a deformed equilibrium, y0, recorded outputs
against the recorded states, the noise's statistics and reproducibility, file round trips, and
the refusals (a marker outside the body, duplicate names, bad noise levels)."""
import numpy as np
import pytest
import scipy.io
import scipy.sparse as sp

import warpsoft as ws
from warpsoft.errors import ModelError
from warpsoft.linear.linear_model import LinearModel, position_output_matrix
from warpsoft.linear.linearize import default_output_nodes
from warpsoft.sim import sensors as S

from _systems import TWO_CABLE_H as H, TWO_CABLE_L as L, two_cable_beam

U0 = [0.3, 0.05]  # N: unequal tensions bend the beam up and twist nothing: a deformed equilibrium


def tip_node(robot):
    X = robot.mesh.nodes
    return int(np.flatnonzero((X[:, 0] > L - 1e-12) & (X[:, 1] > H - 1e-12) & (X[:, 2] > H - 1e-12))[0])


def sensed_robot(cells=(8, 2, 2), noise=(0.0, 0.0, 0.0)):
    """The beam with: an interior marker near the tip reading position and velocity, a marker at a
    node's rest position, and both cables' encoders. `noise`: (position [m], velocity [m/s], length [m])."""
    robot = two_cable_beam(cells)
    robot.add_marker("tip", [0.93 * L, 0.55 * H, 0.4 * H], measure_velocity=True, noise_std=noise[0],
                     velocity_noise_std=noise[1])
    robot.add_marker("corner", robot.mesh.nodes[tip_node(robot)], noise_std=noise[0])
    robot.add_cable_sensor("top_enc", "top", noise_std=noise[2])
    robot.add_cable_sensor("bottom_enc", "bottom", noise_std=noise[2])
    return robot


@pytest.fixture(scope="module")
def sensed():
    robot = sensed_robot()
    return robot, robot.linearize(U0)


def reading(robot, lin, x):
    """The nonlinear readings at the state x = (v, d) around the equilibrium."""
    v, d = x[:lin.n], x[lin.n:]
    return S.measure_all(robot.sensors, lin.full_dofs(d, add_q0=True), lin.full_dofs(v))


# ----------------------------------------------------------------------------- C, y0
def test_C_matches_central_finite_differences_at_a_deformed_equilibrium(sensed):
    robot, lin = sensed
    q0 = lin.q0.reshape(-1, 3)
    assert np.abs(q0 - robot.mesh.nodes).max() > 1e-3  # the cables bent the beam by more than a millimetre
    assert lin.C.format == "csr" and lin.C.shape == (3 + 3 + 3 + 1 + 1, 2 * lin.n)
    assert lin.output_names == ["tip.x", "tip.y", "tip.z", "tip.vx", "tip.vy", "tip.vz", "corner.x", "corner.y",
                                "corner.z", "top_enc.length", "bottom_enc.length"]
    h = 1e-6  # m, m/s
    I = np.eye(2 * lin.n)
    C_fd = np.column_stack([(reading(robot, lin, h * e) - reading(robot, lin, -h * e)) / (2 * h) for e in I])
    C = lin.C.toarray()
    for rows, what in ((slice(0, 3), "marker position"), (slice(3, 6), "marker velocity"),
                       (slice(6, 9), "node marker"), (slice(9, 11), "cable lengths")):
        scale = np.abs(C_fd[rows]).max()
        assert scale > 0.1, what
        err = np.abs(C[rows] - C_fd[rows]).max() / scale
        assert err < 1e-6, f"{what}: relative error {err:.2e}"
    # positions and lengths depend on d only, velocities on v only
    n = lin.n
    assert np.all(C[[0, 1, 2, 6, 7, 8, 9, 10], :n] == 0) and np.all(C[3:6, n:] == 0)
    # a cable's length row is minus its row of H (the force is -u dl/dq)
    np.testing.assert_allclose(C[9:, n:], -lin.H.toarray(), atol=1e-12)


def test_C_predicts_the_reading_to_second_order(sensed):
    """y(x) - y0 - C x = O(|x|^2): halving a random state quarters the remainder (the lengths curve)."""
    robot, lin = sensed
    x = np.random.default_rng(0).standard_normal(2 * lin.n) * 2e-4
    rem = [np.abs(reading(robot, lin, s * x) - lin.y0 - lin.C @ (s * x)).max() for s in (1.0, 0.5)]
    assert rem[0] > 0 and 3.5 < rem[0] / rem[1] < 4.5


def test_y0_is_the_reading_at_the_equilibrium(sensed):
    robot, lin = sensed
    q0 = lin.q0.reshape(-1, 3)
    np.testing.assert_allclose(lin.y0, S.measure_all(robot.sensors, q0), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(lin.y0[3:6], 0.0)  # at rest
    np.testing.assert_allclose(lin.y0[6:9], q0[tip_node(robot)], rtol=0, atol=1e-15)
    np.testing.assert_allclose(lin.y0[9:], robot.cable_lengths(q0), rtol=1e-14)
    assert lin.output_offset is lin.y0
    assert lin.info["sensor_signature"] == robot.sensor_signature()
    assert [s["name"] for s in lin.info["sensors"]] == ["tip", "corner", "top_enc", "bottom_enc"]


def test_markers_read_node_positions_and_affine_motions():
    robot = sensed_robot()
    tip, corner = robot.sensors[0], robot.sensors[1]
    X = robot.mesh.nodes
    rng = np.random.default_rng(2)
    q = X + 1e-3 * rng.standard_normal(X.shape)
    v = rng.standard_normal(X.shape)
    np.testing.assert_allclose(corner.measure(q, v), q[tip_node(robot)], rtol=0, atol=1e-15)
    np.testing.assert_allclose(corner.measure(X), X[tip_node(robot)], rtol=0, atol=1e-15)
    # barycentric interpolation reproduces an affine map exactly: the interior point moves with it
    A = np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    b = rng.standard_normal(3) * 0.01
    W = rng.standard_normal((3, 3))
    got = tip.measure(X @ A.T + b, X @ W.T)
    np.testing.assert_allclose(got[:3], A @ tip.point + b, rtol=0, atol=1e-14)
    np.testing.assert_allclose(got[3:], W @ tip.point, rtol=0, atol=1e-14)
    # the encoders read the cables' lengths (Cable.length, the polyline through the routing points)
    np.testing.assert_allclose([s.measure(q)[0] for s in robot.sensors[2:]], robot.cable_lengths(q), rtol=1e-14)


# ----------------------------------------------------------------------------- refusals
def test_a_marker_outside_the_body_is_refused_with_its_name_and_distance():
    robot = two_cable_beam()
    with pytest.raises(ModelError, match=r"marker 'far'.*'far'.* 0\.05 m outside the body"):
        robot.add_marker("far", [2 * L, 0.5 * H, 0.5 * H])
    with pytest.raises(ModelError, match=r"marker 'near'.*0\.001 m outside"):
        robot.add_marker("near", [L + 1e-3, 0.5 * H, 0.5 * H], tolerance=1e-4)
    m = robot.add_marker("near", [L + 1e-3, 0.5 * H, 0.5 * H], tolerance=2e-3)  # within the tolerance: snapped
    assert m.embedding.distance[0] == pytest.approx(1e-3) and any("'near'" in r for r in robot.report)
    assert [s.name for s in robot.sensors] == ["near"]


def test_bad_sensors_are_refused_with_what_and_where():
    robot = two_cable_beam()
    robot.add_marker("tip", [0.9 * L, 0.5 * H, 0.5 * H])
    with pytest.raises(ModelError, match="already has a sensor named 'tip'"):
        robot.add_marker("tip", [0.5 * L, 0.5 * H, 0.5 * H])
    with pytest.raises(ModelError, match="already has a sensor named 'tip'"):
        robot.add_cable_sensor("tip", "top")
    with pytest.raises(ModelError, match=r"'enc'.*no cable named 'middle'.*\['top', 'bottom'\]"):
        robot.add_cable_sensor("enc", "middle")
    for bad in (-1e-3, float("nan"), float("inf"), "x"):
        with pytest.raises(ModelError, match="sensor 'm2': noise_std must be a finite standard deviation >= 0"):
            robot.add_marker("m2", [0.5 * L, 0.5 * H, 0.5 * H], noise_std=bad)
        with pytest.raises(ModelError, match="sensor 'e2': noise_std"):
            robot.add_cable_sensor("e2", "top", noise_std=bad)
    with pytest.raises(ModelError, match="velocity_noise_std .* does not measure its velocity"):
        robot.add_marker("m3", [0.5 * L, 0.5 * H, 0.5 * H], velocity_noise_std=0.1)
    with pytest.raises(ModelError, match="not embedded in a robot yet"):
        ws.Marker("loose", [0.0, 0.0, 0.0]).measure(robot.mesh.nodes)
    with pytest.raises(ModelError, match="name must be a non-empty string"):
        ws.Marker("", [0.0, 0.0, 0.0])
    assert [s.name for s in robot.sensors] == ["tip"]  # nothing refused was added
    lin = robot.linearize([0.1, 0.1])
    with pytest.raises(ModelError, match="frozen"):
        robot.add_marker("late", [0.5 * L, 0.5 * H, 0.5 * H])
    with pytest.raises(ModelError, match="sensors .* define the outputs"):
        robot.linearize([0.1, 0.1], output_nodes=[5])
    assert lin.output_names == ["tip.x", "tip.y", "tip.z"]


def test_sensor_signature_tells_sensor_sets_apart_and_fingerprint_ignores_sensors():
    def robot_with(*markers, noise=0.0):
        r = two_cable_beam()
        for name, x in markers:
            r.add_marker(name, [x, 0.5 * H, 0.5 * H], noise_std=noise)
        return r
    a = robot_with(("tip", 0.9 * L))
    assert a.sensor_signature() == robot_with(("tip", 0.9 * L), noise=1e-3).sensor_signature()
    assert a.sensor_signature() != robot_with(("tip", 0.8 * L)).sensor_signature()
    assert a.sensor_signature() != robot_with(("end", 0.9 * L)).sensor_signature()
    assert a.sensor_signature() != robot_with(("tip", 0.9 * L), ("mid", 0.5 * L)).sensor_signature()
    assert a.fingerprint() == two_cable_beam().fingerprint()  # a controller of the bare robot still fits


# ----------------------------------------------------------------------------- files
def test_npz_and_mat_round_trip_C_y0_and_names(sensed, tmp_path):
    robot, lin = sensed
    back = LinearModel.load(lin.save(tmp_path / "lin"))
    assert (back.C != lin.C).nnz == 0 and back.C.shape == lin.C.shape
    np.testing.assert_array_equal(back.y0, lin.y0)
    assert back.output_names == lin.output_names and back.info["sensor_signature"] == robot.sensor_signature()
    data = scipy.io.loadmat(lin.to_mat(tmp_path / "lin.mat"))
    assert sp.issparse(data["C"])
    np.testing.assert_array_equal(data["C"].toarray(), lin.C.toarray())
    np.testing.assert_array_equal(data["y0"].ravel(), lin.y0)
    assert [str(c[0]) for c in data["output_names"].ravel()] == lin.output_names


def test_a_file_without_sensor_parts_still_loads(sensed, tmp_path):
    """Files written before sensors have no y0 / output names."""
    _, lin = sensed
    with np.load(lin.save(tmp_path / "new")) as f:
        old = {k: f[k] for k in f.files if k not in ("y0", "has_y0", "output_names", "has_output_names")}
    np.savez(tmp_path / "old.npz", **old)
    back = LinearModel.load(tmp_path / "old.npz")
    assert back.y0 is None and back.output_names is None and (back.C != lin.C).nnz == 0


def test_a_robot_without_sensors_keeps_the_old_outputs(tmp_path):
    robot = two_cable_beam()
    lin = robot.linearize([0.1, 0.1])
    C_old, _ = position_output_matrix(default_output_nodes(robot), lin.free_dofs, lin.num_nodes)
    assert (lin.C != C_old).nnz == 0
    np.testing.assert_array_equal(lin.output_nodes, default_output_nodes(robot))
    assert lin.y0 is None and lin.output_names is None and "sensors" not in lin.info
    np.testing.assert_array_equal(lin.output_offset, lin.q0[lin.output_dofs])
    back = LinearModel.load(lin.save(tmp_path / "lin"))
    assert back.y0 is None and back.output_names is None
    assert "y0" not in scipy.io.loadmat(lin.to_mat(tmp_path / "lin.mat"))
    sim = ws.Simulator(robot, dt=0.01)
    tr = sim.run(0.03, tensions=[0.1, 0.1])
    assert tr.outputs.shape == (tr.num_frames, 0) and tr.output_names == [] and tr.measurements is None
    with pytest.raises(ModelError, match="no sensors"):
        sim.measure()


# ----------------------------------------------------------------------------- the simulator's record
def test_recorded_outputs_are_the_readings_of_the_recorded_states(tmp_path):
    robot = sensed_robot(noise=(1e-4, 1e-3, 1e-5))
    sim = ws.Simulator(robot, dt=0.01, sensor_seed=5)
    tr = sim.run(0.2, tensions=U0, record_every=3)
    assert tr.output_names == sim.output_names and len(tr.output_names) == 11
    assert tr.output_units == ["m"] * 3 + ["m/s"] * 3 + ["m"] * 5
    assert tr.outputs.shape == (tr.num_frames, 11) and tr.measurements.shape == tr.outputs.shape
    assert np.abs(tr.velocities).max() > 1e-3  # the beam moves: the velocity readings are not trivially 0
    node = tip_node(robot)
    for k in range(tr.num_frames):
        q, v = tr.positions[k], tr.velocities[k]
        np.testing.assert_allclose(tr.outputs[k], S.measure_all(robot.sensors, q, v), rtol=0, atol=1e-15)
        np.testing.assert_allclose(tr.outputs[k, 6:9], q[node], rtol=0, atol=1e-15)
        np.testing.assert_allclose(tr.outputs[k, 9:], robot.cable_lengths(q), rtol=1e-14)
    # the reading at the current step is the one the trajectory recorded for it
    assert tr.sample_steps[-1] == sim.steps
    np.testing.assert_allclose(sim.measure(noisy=False), tr.outputs[-1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(sim.measure(), tr.measurements[-1], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(sim.measure(), sim.measure())  # one reading per step
    path = tmp_path / "t.npz"
    tr.save(path)
    back = ws.Trajectory.load(path)
    for name in ("outputs", "measurements", "sample_steps"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tr, name))
    assert back.output_names == tr.output_names and back.output_units == tr.output_units


def test_noise_has_each_sensors_std_and_is_reproducible():
    std = (1e-3, 2e-2, 5e-4)  # m, m/s, m
    robot = sensed_robot(cells=(4, 1, 1), noise=std)
    tr = ws.Simulator(robot, dt=0.01, sensor_seed=11).run(15.0, tensions=U0)
    assert tr.num_frames == 1501
    e = tr.measurements - tr.outputs
    groups = ((np.r_[0:3, 6:9], std[0]), (np.r_[3:6], std[1]), (np.r_[9:11], std[2]))
    for cols, s in groups:
        x = e[:, cols].ravel()  # >= 3000 draws: the sample std is within 1.3 % (1 sigma) of s
        assert abs(x.std() / s - 1) < 0.05
        assert abs(x.mean()) < 4 * s / np.sqrt(x.size)
    assert abs(np.corrcoef(e[:, 0], e[:, 9])[0, 1]) < 0.1  # independent sensors
    same = ws.Simulator(robot, dt=0.01, sensor_seed=11).run(0.3, tensions=U0)
    other = ws.Simulator(robot, dt=0.01, sensor_seed=12).run(0.3, tensions=U0)
    np.testing.assert_array_equal(same.measurements, tr.measurements[:31])
    np.testing.assert_array_equal(other.outputs, same.outputs)
    assert np.all(other.measurements != same.measurements)
    with pytest.raises(ModelError, match="sensor_seed must be an integer >= 0"):
        ws.Simulator(robot, dt=0.01, sensor_seed=-1)
