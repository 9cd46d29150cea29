"""Tracking (issue 26 part 2, warpsoft.control.tracking) against independent truths: dense static
solves and dense step matrices built here from M, K, D, H, brute-force nearest points, forward
equilibria, finite differences, and the steady state of the linear loop solved directly.

The system is a small clamped beam with two cables (top and bottom), the tip's vertical
coordinate y controlled; the "true" robot has a Young's modulus 0.8 x the design's."""
import copy
import dataclasses
import os
import sys

import numpy as np
import pytest
import scipy.sparse.linalg as spla

sys.path.insert(0, os.path.dirname(__file__))
from _systems import modal_basis  # noqa: E402

import warpsoft as ws  # noqa: E402
from warpsoft.control import tracking as trk  # noqa: E402
from warpsoft.control.inverse_statics import effector_sensitivity  # noqa: E402
from warpsoft.control.lyapunov import sampled_system  # noqa: E402
from warpsoft.errors import ModelError  # noqa: E402
from warpsoft.io import metrics  # noqa: E402

H_STEP = 0.01
LEN, THK = 0.05, 0.01
AXES = np.array([[0.0, 1.0, 0.0]])      # the tip's vertical coordinate
PRE = 0.05                               # the design points' least tension [N]

pytestmark = pytest.mark.usefixtures("one_blas_thread")


def beam(young=2e5):
    """tests/_systems.robot_and_basis's two-cable beam, with its Young's modulus given."""
    mesh = ws.mesh.beam(size=(LEN, THK, THK), cells=(8, 2, 2))
    robot = ws.SoftRobot(mesh, ws.Material(young, 0.35, 1000.0), rayleigh_mass=0.5, rayleigh_stiffness=0.01,
                         gravity=(0.0, -9.81, 0.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    for name, y in (("top", 0.8 * THK), ("bottom", 0.2 * THK)):
        robot.add_cable([[-0.01, y, 0.5 * THK], [0.3 * LEN, y, 0.5 * THK], [LEN, y, 0.5 * THK]], pull_point=True,
                        name=name)
    return robot


@pytest.fixture(scope="module")
def system():
    """The design beam, its tip, and two certified design points 1 mm above and below the tip at
    the equilibrium with every cable at 0.1 N."""
    robot = beam()
    tip = ws.embed_points(robot.mesh, [[LEN, 0.5 * THK, 0.5 * THK]], names=["tip"])
    q0 = robot.equilibrium([0.1, 0.1]).positions
    p0 = tip.positions(q0)[0]
    proj = lambda lin: modal_basis(lin, 2, 2)  # noqa: E731
    points = trk.design_points(robot, tip, [(p0 + dy * AXES[0]).reshape(1, 3) for dy in (1e-3, -1e-3)], proj,
                               dt=H_STEP, pretension=PRE, axes=AXES, names=["p0", "p1"])
    return robot, tip, points


# ----------------------------------------------------------------------------- design points
def test_design_points_are_certified_pull_only_equilibria_on_their_targets(system):
    robot, tip, points = system
    # the second point tried the first one's Lyapunov member first
    assert points[1].info["design_options"] != "design_controller's defaults"
    assert "lyapunov" in points[1].info["design_options"] or points[1].info["design_failures"]
    for p in points:
        assert p.reached and p.controller.certificate.verified and p.controller.certificate.dt == H_STEP
        assert np.all(p.u >= PRE - 1e-12) and p.region.gamma > 0       # a margin to u_min = 0
        # a forward equilibrium at the point's tensions puts the tip on the target's y
        q = robot.equilibrium(p.u).positions
        assert abs((tip.positions(q)[0] - p.target[0]) @ AXES[0]) < 1e-7
        assert np.abs(q.ravel() - p.positions).max() < 1e-9


def test_sensitivities_match_a_dense_static_solve_and_inverse_statics(system):
    robot, tip, points = system
    p = points[0]
    lin, ctrl = p.lin, p.controller
    K, Ht = lin.K.toarray(), lin.H.toarray().T
    J = tip.jacobian().toarray()[:, lin.free_dofs]
    Kcl = K - Ht @ ctrl.L_d @ ctrl.Wd.T                       # the closed loop's static stiffness
    assert np.allclose(p.sensitivity, AXES @ J @ np.linalg.solve(Kcl, Ht), rtol=1e-9, atol=1e-15)
    assert np.allclose(p.open_loop_sensitivity, AXES @ J @ np.linalg.solve(K, Ht), rtol=1e-9, atol=1e-15)
    # the open-loop one is inverse statics' dp/du (its own tangent, not the linear model's)
    S_is = effector_sensitivity(robot, tip, p.positions.reshape(-1, 3), p.u)
    assert np.allclose(p.open_loop_sensitivity, AXES @ S_is, rtol=1e-6)
    assert np.allclose(p.integral_map, np.linalg.pinv(p.sensitivity))


def test_inverse_statics_along_axes_matches_only_those_components():
    robot = beam()
    tip = ws.embed_points(robot.mesh, [[LEN, 0.5 * THK, 0.5 * THK]], names=["tip"])
    p_rest = tip.positions(robot.equilibrium([0.1, 0.1]).positions)[0]
    target = p_rest + np.array([0.02, 1e-3, -0.01])         # x and z far off: not reachable in 3-D
    res = ws.inverse_statics(robot, tip, target, axes=AXES, regularization=0)
    assert res.reached and res.converged and res.residual_max_m < 1e-7
    q = robot.equilibrium(res.u).positions                    # an independent forward solve
    assert abs(tip.positions(q)[0, 1] - target[1]) < 1e-7
    assert abs(tip.positions(q)[0, 0] - target[0]) > 1e-2     # x followed, it was not matched
    full = ws.inverse_statics(robot, tip, target, regularization=0)
    assert not full.reached
    for bad in ([[1.0, 1.0, 0.0]], [[0.0, 1.0]], [[np.nan, 1.0, 0.0]]):
        with pytest.raises(ModelError, match="axes"):
            ws.inverse_statics(robot, tip, target, axes=bad)


# ----------------------------------------------------------------------------- the schedule
def _moved(point, dy, name):
    """A copy of a design point whose target is dy [m] higher (the same controller): for the
    selection rule only."""
    q = copy.copy(point)
    q.target = point.target + dy * AXES
    q.name = name
    return q


def test_the_schedule_picks_the_nearest_point_and_breaks_ties_low(system, rng):
    robot, tip, points = system
    pts = points + [_moved(points[0], 2e-3, "p2"), _moved(points[1], -3e-3, "p3")]
    sch = trk.GainSchedule(pts, tip, AXES)
    ys = np.array([(p.target[0] @ AXES[0]) for p in pts])
    for y in rng.uniform(ys.min() - 2e-3, ys.max() + 2e-3, 200):
        t = np.array([[rng.normal(), y, rng.normal()]])       # the other coordinates do not count
        best = min(range(len(pts)), key=lambda j: (abs(ys[j] - y), j))
        assert sch.nearest(t) == best
    mid = 0.5 * (ys[0] + ys[1])                               # equidistant from points 0 and 1
    assert sch.nearest(np.array([[0.0, mid, 0.0]])) == 0
    assert sch.all_verified and len(sch.certificates()) == 4


def test_the_schedule_refuses_inconsistent_inputs(system):
    robot, tip, points = system
    p0, p1 = points
    with pytest.raises(ModelError, match="no design points"):
        trk.GainSchedule([], tip, AXES)
    with pytest.raises(ModelError, match="same target"):
        trk.GainSchedule([p0, _moved(p0, 0.0, "twin")], tip, AXES)
    other_dt = copy.copy(p1)
    other_dt.controller = copy.copy(p1.controller)
    other_dt.controller.certificate = dataclasses.replace(p1.controller.certificate, dt=0.02)
    with pytest.raises(ModelError, match="dt"):
        trk.GainSchedule([p0, other_dt], tip, AXES)
    wrong_u = copy.copy(p1)
    wrong_u.u = p1.u + 0.01
    with pytest.raises(ModelError, match="u0"):
        trk.GainSchedule([p0, wrong_u], tip, AXES)
    wrong_q = copy.copy(p1)
    wrong_q.positions = p1.positions + 1e-6
    with pytest.raises(ModelError, match="another equilibrium"):
        trk.GainSchedule([p0, wrong_q], tip, AXES)
    flat = copy.copy(p1)
    flat.sensitivity = np.zeros_like(p1.sensitivity)
    with pytest.raises(ModelError, match="rank"):
        trk.GainSchedule([p0, flat], tip, AXES)
    bad_target = copy.copy(p1)
    bad_target.target = np.zeros((2, 3))
    with pytest.raises(ModelError, match="target"):
        trk.GainSchedule([p0, bad_target], tip, AXES)
    with pytest.raises(ModelError, match="orthonormal"):
        trk.GainSchedule([p0], tip, [[0.0, 2.0, 0.0]])
    with pytest.raises(ModelError, match="pretension"):
        trk.design_point(robot, tip, p0.target, lambda lin: modal_basis(lin, 2, 2), dt=H_STEP, pretension=0.0,
                         axes=AXES)


# ----------------------------------------------------------------------------- the law
class _State:
    def __init__(self, q, v, step):
        self.positions, self.velocities, self.step = q, v, step


def test_the_clamp_never_goes_below_u_min_and_freezes_the_integral(system):
    robot, tip, points = system
    p0 = points[0]
    sch = trk.GainSchedule([p0], tip, AXES)
    ref = trk.Reference([trk.Hold(trk.Knot.of(p0), 1.0)])
    ctl = trk.TrackingController(sch, ref, H_STEP, integral_rate=5.0, u_min=0.0, u_max=0.3)
    q = p0.positions.reshape(-1, 3)
    rng = np.random.default_rng(0)
    for k in range(40):        # large random deviations: commanded tensions far outside [0, 0.3] N
        v = rng.normal(scale=2.0, size=q.shape)
        dq = rng.normal(scale=2e-3, size=q.shape)
        z_before = ctl.z.copy()
        _, commanded, _, _, _ = ctl.evaluate(0.0, q + dq, v)    # before the step's update
        u = ctl(0.0, _State(q + dq, v, k))
        assert np.all(u >= 0.0) and np.all(u <= 0.3)
        assert np.allclose(u, np.clip(commanded, 0.0, 0.3))
        if np.any(commanded < 0.0) or np.any(commanded > 0.3):
            assert np.array_equal(ctl.z, z_before)            # anti-windup: no integration while clamped
    h = ctl.history()
    assert h["clamped_steps"] > 0 and np.all(h["u"] >= 0.0)
    # the same step asked twice integrates once
    ctl.reset()
    s = _State(q, np.zeros_like(q), 0)
    ref_target_error = ctl.evaluate(0.0, q, np.zeros_like(q))[3]
    ctl(0.0, s)
    z1 = ctl.z.copy()
    ctl(0.0, s)
    assert np.array_equal(ctl.z, z1)
    assert np.allclose(z1, H_STEP * 5.0 * p0.integral_map @ ref_target_error)


def _augmented_dense(lin, ctrl, C, Sp, ki, h):
    """The augmented step matrix built here from the simulator's linearised step E x+ = F x + G u."""
    E, F, G = sampled_system(lin, h)
    n2 = E.shape[0]
    c = C.shape[0]
    n = n2 // 2
    top = np.linalg.solve(E.toarray(), np.hstack([F.toarray() + G @ ctrl.L @ ctrl.W.T, G @ Sp]))
    Cd = np.hstack([np.zeros((c, n)), C])
    return np.vstack([top, np.hstack([-h * ki * Cd, np.eye(c)])])


def test_the_integral_loop_check_matches_the_dense_augmented_step(system):
    robot, tip, points = system
    p = points[0]
    C = AXES @ tip.jacobian().toarray()[:, p.lin.free_dofs]
    for ki in (0.0, 3.0):
        dense = trk.integral_loop_check(p, tip, AXES, ki, H_STEP, dense_max=10 ** 6)
        arnoldi = trk.integral_loop_check(p, tip, AXES, ki, H_STEP, dense_max=0)
        truth = np.abs(np.linalg.eigvals(_augmented_dense(p.lin, p.controller, C, p.integral_map, ki, H_STEP))).max()
        assert abs(dense["spectral_radius"] - truth) < 1e-10
        assert abs(arnoldi["spectral_radius"] - truth) < 1e-7
        assert not dense["covered_by_certificate"]
        if ki == 0.0:       # the integrator never moves: its eigenvalue 1 beside the certified loop's
            assert truth == pytest.approx(1.0, abs=1e-12) and dense["spectral_radius_without_integral"] < 1.0
            rho0 = dense["spectral_radius_without_integral"]
        else:               # stable, and slower than the loop without it
            assert dense["stable"] and rho0 < truth < 1.0


def test_the_integral_removes_a_constant_error_of_the_linear_loop_under_a_model_error(system):
    """The sampled linear loop of the true robot (E x 0.8) under the design's gain: the
    steady state without the integral, solved directly, misses the target; with it, the loop
    converges to the steady state with zero error, also solved directly."""
    robot, tip, points = system
    p = points[0]
    ctrl, u0 = p.controller, p.u
    true = beam(0.8 * 2e5)
    eq_t = true.equilibrium(u0, guess=p.positions.reshape(-1, 3))
    lin_t = true.linearize(u0, equilibrium=eq_t)
    free = lin_t.free_dofs
    n = free.size
    delta = eq_t.positions.ravel()[free] - p.positions[free]  # the true equilibrium's offset from the design's
    C = AXES @ tip.jacobian().toarray()[:, free]
    e0 = AXES @ (p.target[0] - tip.positions(eq_t.positions)[0])   # the error at the true equilibrium
    assert abs(e0[0]) > 1e-4                                   # the model error moves the tip by > 0.1 mm
    K, Ht = lin_t.K.toarray(), lin_t.H.toarray().T
    Ld, Wd, Sp = ctrl.L_d, ctrl.Wd, p.integral_map
    # without the integral: K d = H^T L_d Wd^T (d + delta)
    d_P = np.linalg.solve(K - Ht @ Ld @ Wd.T, Ht @ Ld @ Wd.T @ delta)
    e_P = e0 - C @ d_P
    assert abs(e_P[0]) > 0.3 * abs(e0[0])
    # with it, the steady state (d, w): K d = H^T (L_d Wd^T (d + delta) + S^+ w), C d = e0
    A = np.block([[K - Ht @ Ld @ Wd.T, -Ht @ Sp], [C, np.zeros((1, 1))]])
    sol = np.linalg.solve(A, np.concatenate([Ht @ Ld @ Wd.T @ delta, e0]))
    d_I, w_I = sol[:n], sol[n:]
    # the loop itself: E x+ = F x + G u, u = L W^T (x + (0, delta)) + S^+ w, w+ = w + h k_i (e0 - C d)
    E, F, G = sampled_system(lin_t, H_STEP)
    luE = spla.splu(E.tocsc())
    x, w = np.zeros(2 * n), np.zeros(1)
    off = np.concatenate([np.zeros(n), delta])
    ki = 3.0
    for _ in range(1500):                                     # 15 s
        u = ctrl.L @ (ctrl.W.T @ (x + off)) + Sp @ w
        e = e0 - C @ x[n:]
        x, w = luE.solve(F @ x + G @ u), w + H_STEP * ki * e
    assert abs(e0[0] - C[0] @ x[n:]) < 1e-6 * abs(e_P[0])
    assert np.allclose(x[n:], d_I, atol=1e-6 * np.abs(d_I).max())
    assert np.allclose(w, w_I, rtol=1e-5)


def test_the_integral_removes_the_steady_error_of_the_nonlinear_robot(system):
    """On the nonlinear true robot (E x 0.8), held at a design point: the feedback alone leaves
    an error, with the integral action it falls below 1% of that."""
    robot, tip, points = system
    p = points[0]
    true = beam(0.8 * 2e5)
    sch = trk.GainSchedule([p], tip, AXES)
    ref = trk.Reference([trk.Hold(trk.Knot.of(p), 4.0)])
    q_start = true.equilibrium(p.u, guess=p.positions.reshape(-1, 3)).positions
    errors = {}
    for ki in (0.0, 3.0):
        ctl = trk.TrackingController(sch, ref, H_STEP, integral_rate=ki)
        sim = ws.Simulator(true, dt=H_STEP, pull_only=True, initial_positions=q_start)
        tr = sim.run(4.0, tensions=ctl)
        errors[ki] = abs((p.target[0] - tip.positions(tr.positions[-1])[0]) @ AXES[0])
        assert tr.tensions.min() >= 0.0
    assert errors[0.0] > 1e-4
    assert errors[3.0] < 0.01 * errors[0.0]


# ----------------------------------------------------------------------------- reference, metrics, USD
def test_reference_segments_are_continuous_and_their_velocity_is_the_derivative(rng):
    N, m = 5, 2
    knots = [trk.Knot(rng.normal(size=(1, 3)), rng.uniform(0.1, 0.3, m), rng.normal(size=3 * N)) for _ in range(4)]
    segs = [trk.Hold(knots[0], 0.5), trk.Move(knots[0], knots[1], 0.4), trk.Loop(knots[1:], 2.0)]
    ref = trk.Reference(segs)
    assert ref.duration == pytest.approx(2.9)
    for t in (0.5, 0.9):                                      # segment boundaries
        a, b = ref(t - 1e-9), ref(t + 1e-9)
        assert np.allclose(a.positions, b.positions, atol=1e-6) and np.allclose(a.u, b.u, atol=1e-6)
    loop_start, loop_end = ref(0.9), ref(2.9)                 # once around: back to the start
    assert np.allclose(loop_start.positions, knots[1].positions) and np.allclose(loop_end.positions,
                                                                               knots[1].positions)
    assert np.allclose(ref(0.9 + 2.0 / 3).positions, knots[2].positions)   # through its knots
    for t in (0.6, 0.75, 1.3, 2.2):
        fd = (ref(t + 1e-6).positions - ref(t - 1e-6).positions) / 2e-6
        assert np.allclose(ref(t).velocities, fd, rtol=1e-5, atol=1e-6)
    assert np.allclose(ref(0.5 + 1e-12).velocities, 0, atol=1e-9)        # a move starts at rest
    assert [ref(t).integrate for t in (0.2, 0.7, 1.5)] == [True, False, True]
    assert np.allclose(ref(10.0).velocities, 0.0)


def test_band_settling_time_and_windows_against_brute_force(rng):
    t = np.arange(0, 2.0001, 0.01)
    e = np.exp(-3 * t) * 1e-2 + 1e-5 * rng.random(t.size)
    tol = 1e-3
    st = metrics.band_settling_time(t, e, tol, 0.2, 2.0)
    brute = next(tt for tt in t if tt >= 0.2 - 1e-12 and np.all(e[(t >= tt) & (t <= 2.0)] <= tol)) - 0.2
    assert st == pytest.approx(brute)
    assert metrics.band_settling_time(t, 1 + 0 * t, tol, 0.0, 2.0) is None
    w = (t >= 1.5 - 1e-12)
    assert metrics.window_mean(t, e, 1.5, 2.0) == pytest.approx(e[w].mean())
    assert metrics.window_rms(t, e, 1.5, 2.0) == pytest.approx(np.sqrt(np.mean(e[w] ** 2)))


def test_usd_markers_are_written_as_separate_prims(tmp_path):
    robot = beam()
    tr = ws.Simulator(robot, dt=H_STEP).run(0.05, tensions=[0.1, 0.1])
    targets = np.array([[0.05, 0.0, 0.0], [0.05, 0.01, 0.0]])
    moving = np.stack([[[0.05, 0.001 * k, 0.0]] for k in range(len(tr.times))])
    path = ws.usd.write(tr, tmp_path / "run.usda", fps=100.0, markers=dict(targets=targets, reference=moving))
    _, pts = ws.usd.read_points(path, "/robot/markers/targets")
    assert np.allclose(pts[0], targets, atol=1e-7)
    times, ref = ws.usd.read_points(path, "/robot/markers/reference")
    assert np.allclose(ref[:, 0, 1], 0.001 * np.round(times / H_STEP), atol=1e-7)
    with pytest.raises(ws.USDExportError, match="marker"):
        ws.usd.write(tr, tmp_path / "bad.usda", markers=dict(targets=np.zeros((3, 2))))


def test_the_scene_refuses_bad_options_before_any_work(capsys, tmp_path):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "scenes"))
    import trunk_tracking

    for argv, what in ((["--circle-knots", "12", "--waypoints", "8"], "multiple of --waypoints"),
                       (["--transition", "2.5"], "shorter than --hold"), (["--radius", "-0.03"], "--radius"),
                       (["--integral-rate", "nan"], "--integral-rate")):
        with pytest.raises(SystemExit) as ei:
            trunk_tracking.main(argv + ["--out", str(tmp_path / "out")])
        assert ei.value.code == 2 and what in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
