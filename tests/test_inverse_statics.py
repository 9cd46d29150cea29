"""Inverse statics and embedded points: a target made by known tensions gives those tensions back,
an unreachable target the nearest reachable equilibrium with the right active bounds (against
brute-force scans of forward equilibria), the effector sensitivity against finite differences of
forward equilibria, the points' embedding and Jacobian, and the refusals of bad input."""
import numpy as np
import pytest

import warpsoft as ws
from warpsoft.control.inverse_statics import effector_sensitivity, inverse_statics
from warpsoft.sim.points import embed_points

pytestmark = pytest.mark.usefixtures("one_blas_thread")

L, H = 0.05, 0.01
TIP = [L, 0.5 * H, 0.5 * H]


@pytest.fixture(scope="module")
def robot():
    """A clamped beam (81 nodes) under gravity with three pulling cables: 'top' (bends the tip up,
    +y), 'bottom' (down, -y) and 'side' (towards +z)."""
    mesh = ws.mesh.beam(size=(L, H, H), cells=(8, 2, 2))
    r = ws.SoftRobot(mesh, ws.Material(2e5, 0.35, 1000.0), gravity=(0.0, -9.81, 0.0))
    r.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    for name, y, z in (("top", 0.8 * H, 0.5 * H), ("bottom", 0.2 * H, 0.5 * H), ("side", 0.5 * H, 0.8 * H)):
        r.add_cable([[-0.01, y, z], [0.3 * L, y, z], [L, y, z]], pull_point=True, name=name)
    return r


@pytest.fixture(scope="module")
def tip(robot):
    return embed_points(robot.mesh, [TIP], names=["tip"])


def forward(robot, points, u):
    """Effector positions (k, 3) [m] at the equilibrium under u, solved from the rest shape."""
    return points.positions(robot.equilibrium(np.asarray(u, dtype=float)).positions)


def objective(robot, points, target, u):
    return float(np.sum((forward(robot, points, u) - target) ** 2))


# ----------------------------------------------------------------------------- embedded points
def test_embedded_points_sit_at_the_given_points_and_their_jacobian_is_the_derivative(robot, rng):
    mesh = robot.mesh
    pts = np.array([TIP, [0.3 * L, 0.2 * H, 0.7 * H], [0.61 * L, H + 2e-4, 0.5 * H]])  # the last 0.2 mm outside
    e = embed_points(mesh, pts, names=["tip", "inner", "graze"])
    np.testing.assert_allclose(e.positions(mesh.nodes), pts, atol=1e-15)
    np.testing.assert_allclose(e.weights.sum(axis=1), 1.0, atol=1e-14)
    assert e.distance[:2].tolist() == [0.0, 0.0] and e.distance[2] == pytest.approx(2e-4, rel=1e-6)
    assert any("'graze'" in msg for msg in e.report)
    # each point moves with its tetrahedron: a rigid translation moves it alike
    np.testing.assert_allclose(e.positions(mesh.nodes + [1e-3, -2e-3, 5e-4]), pts + [1e-3, -2e-3, 5e-4], atol=1e-15)
    q = mesh.nodes + 1e-3 * rng.standard_normal(mesh.nodes.shape)
    J = e.jacobian()
    assert J.shape == (9, 3 * mesh.num_nodes)
    np.testing.assert_allclose(J @ q.ravel(), e.positions(q).ravel(), atol=1e-15)
    h = 1e-6
    fd = np.empty((9, q.size))
    for j in range(q.size):
        qp, qm = q.ravel().copy(), q.ravel().copy()
        qp[j] += h
        qm[j] -= h
        fd[:, j] = (e.positions(qp) - e.positions(qm)).ravel() / (2 * h)
    np.testing.assert_allclose(J.toarray(), fd, atol=1e-8)


def test_a_point_outside_the_body_is_refused_with_its_name_and_distance(robot):
    # the default tolerance: the edge of the regular tetrahedron of the element's volume (a sixth
    # of a cell of the 8 x 2 x 2 grid)
    size = np.cbrt(6 * np.sqrt(2) * (L / 8) * (H / 2) * (H / 2) / 6)
    with pytest.raises(ws.ModelError, match=rf"point 'far' .* lies 0\.01 m outside the body \(tolerance {size:.3g} m"):
        embed_points(robot.mesh, [TIP, [0.5 * L, H + 0.01, 0.5 * H]], names=["tip", "far"])
    with pytest.raises(ws.ModelError, match=r"\['p'\] are used more than once"):
        embed_points(robot.mesh, [TIP, TIP], names=["p", "p"])
    with pytest.raises(ws.ModelError, match="tolerance must be a distance"):
        embed_points(robot.mesh, [TIP], tolerance=float("nan"))
    # a larger tolerance admits it, mapped to the nearest tetrahedron
    e = embed_points(robot.mesh, [[0.5 * L, H + 0.01, 0.5 * H]], names=["far"], tolerance=0.02)
    np.testing.assert_allclose(e.positions(robot.mesh.nodes), [[0.5 * L, H + 0.01, 0.5 * H]], atol=1e-15)


# ----------------------------------------------------------------------------- sensitivity
def test_sensitivity_is_the_derivative_of_the_forward_equilibria(robot, tip):
    u = np.array([0.02, 0.01, 0.015])
    eq = robot.equilibrium(u)
    S = effector_sensitivity(robot, tip, eq.positions, u)
    h = 1e-4  # [N]
    fd = np.empty((3, 3))
    for c in range(3):
        du = np.zeros(3)
        du[c] = h
        fd[:, c] = (forward(robot, tip, u + du) - forward(robot, tip, u - du)).ravel() / (2 * h)
    np.testing.assert_allclose(S, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # the cables do what their names say at the tip: top lifts it (+y), bottom lowers it, side pushes it to +z
    assert S[1, 0] > 0 > S[1, 1] and S[2, 2] > 0


# ----------------------------------------------------------------------------- the QP step
def test_the_qp_step_is_the_exact_box_constrained_least_squares_solution(rng):
    from scipy.optimize import lsq_linear

    from warpsoft.control.inverse_statics import _qp_step

    for trial in range(6):
        m = 2 + trial % 3
        S = 1e-2 * rng.standard_normal((3 + trial, m))  # [m/N]
        r = 1e-3 * rng.standard_normal(3 + trial)  # [m]
        u = 0.05 * rng.random(m)
        w = [0.0, 1e-6][trial % 2]
        lo = np.zeros(m)
        hi = np.where(rng.random(m) < 0.5, np.inf, 0.05 + 0.05 * rng.random(m))
        v, pred = _qp_step(S, r, u, w, lo, hi, None)
        # independent truth: scipy's bounded-variable least squares in v, [S; sqrt(w) I] v = [r + S u; 0]
        ref = lsq_linear(np.vstack([S, np.sqrt(w) * np.eye(m)]), np.concatenate([r + S @ u, np.zeros(m)]),
                         bounds=(lo, hi), method="bvls", tol=1e-14).x
        np.testing.assert_allclose(v, ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())
        assert np.all(v >= lo) and np.all(v <= hi)
        F = lambda x: np.sum((S @ (x - u) - r) ** 2) + w * x @ x  # noqa: E731
        assert pred == pytest.approx(F(u) - F(v), rel=1e-6, abs=1e-12 * F(u))
    # a trust region caps the step
    v, _ = _qp_step(S, r, u, w, lo, hi, 1e-3)
    assert np.abs(v - u).max() <= 1e-3 * (1 + 1e-12)


# ----------------------------------------------------------------------------- inverse statics
def test_a_target_made_by_known_tensions_gives_them_back(robot, tip):
    # well posed: 3 cables, 3 independent coordinates of one effector (S has full column rank),
    # and no regularisation, so the least-squares minimiser is u_true itself
    u_true = np.array([0.03, 0.01, 0.02])  # all strictly inside [0, 0.1] N
    target = forward(robot, tip, u_true)
    res = inverse_statics(robot, tip, target, u_max=0.1, regularization=0.0)
    assert res.reached and res.converged, res.message
    np.testing.assert_allclose(res.u, u_true, rtol=1e-6)
    assert res.residual_max_m < 1e-9
    assert res.active_lower == [] and res.active_upper == []
    assert res.message.startswith("reached")
    assert np.linalg.matrix_rank(res.sensitivity, tol=1e-6 * np.abs(res.sensitivity).max()) == 3
    # the reported equilibrium is the forward equilibrium at the returned tensions
    np.testing.assert_allclose(res.effector_positions, forward(robot, tip, res.u), atol=1e-12)
    assert res.equilibrium_solves == 1 + res.iterations  # full steps, no halvings, on this mild problem
    # the same with the target given as rest-shape points (embedded on the fly) and two effectors
    mid = [0.5 * L, 0.5 * H, 0.5 * H]
    both = embed_points(robot.mesh, [mid, TIP], names=["mid", "tip"])
    res2 = inverse_statics(robot, [mid, TIP], forward(robot, both, u_true), u_max=0.1, regularization=0.0)
    assert res2.reached and res2.effector_names == ["effector0", "effector1"]
    np.testing.assert_allclose(res2.u, u_true, rtol=1e-6)


def test_the_default_regularisation_only_slightly_biases_a_reachable_target(robot, tip):
    u_true = np.array([0.03, 0.01, 0.02])
    res = inverse_statics(robot, tip, forward(robot, tip, u_true), u_max=0.1)  # regularization=1e-6
    assert res.reached and res.converged
    np.testing.assert_allclose(res.u, u_true, rtol=1e-3)
    # w = regularization * sigma_max(S)^2 at the start (u = 0)
    S0 = effector_sensitivity(robot, tip, robot.equilibrium().positions, np.zeros(3))
    assert res.regularization_weight == pytest.approx(1e-6 * np.linalg.norm(S0, 2) ** 2, rel=1e-9)
    # cut short, it says so and still returns its best equilibrium
    short = inverse_statics(robot, tip, forward(robot, tip, u_true), u_max=0.1, max_iterations=1)
    assert not short.converged and short.iterations == 1
    assert short.message.startswith("not converged in 1 iteration(s)")
    assert short.residual_max_m > res.residual_max_m
    np.testing.assert_allclose(short.effector_positions, forward(robot, tip, short.u), atol=1e-12)


def check_kkt(robot, points, target, res, h=1e-4):
    """The KKT conditions of min F(u) over the box at res.u, by finite differences of forward
    equilibria (independent of the solver's sensitivity): F grows when a cable at a bound leaves
    it, and F is stationary along the free cables. Returns the one-sided slopes of the bound cables."""
    F = lambda u: objective(robot, points, target, u)  # noqa: E731
    F0, names = F(res.u), [c.name for c in robot.cables]
    slopes, free = {}, []
    for c, name in enumerate(names):
        e = np.zeros(len(names))
        e[c] = h
        if name in res.active_lower:
            slopes[name] = (F(res.u + e) - F0) / h
        elif name in res.active_upper:
            slopes[name] = (F(res.u - e) - F0) / h
        else:
            free.append((F(res.u + e) - F(res.u - e)) / (2 * h))
    assert slopes and min(slopes.values()) > 0, slopes
    assert all(abs(g) < 1e-3 * min(slopes.values()) for g in free), (free, slopes)
    return slopes


def scan(robot, points, target, u, cable, grid):
    """F(u) with one cable's tension replaced by each value of grid (brute force)."""
    vals = []
    for s in grid:
        v = u.copy()
        v[cable] = s
        vals.append(objective(robot, points, target, v))
    return np.array(vals)


def test_an_unreachable_target_gives_the_nearest_equilibrium_and_its_active_bounds(robot, tip):
    # the target needs top = 0.08 N > u_max = 0.05 N: top stops at its bound, bottom (which would
    # only pull the tip further down) at zero, and side matches what it can in between
    u_max = np.array([0.05, 0.1, 0.1])
    target = forward(robot, tip, [0.08, 0.0, 0.02])
    res = inverse_statics(robot, tip, target, u_max=u_max)
    assert not res.reached and res.converged
    assert res.message.startswith("unreachable: nearest reachable equilibrium at")
    assert res.active_upper == ["top"] and res.active_lower == ["bottom"]
    assert res.u[0] == u_max[0] and res.u[1] == 0.0 and 0.0 < res.u[2] < 0.1
    # the nearest reachable equilibrium: the forward equilibrium at u, and the reported distance
    x = forward(robot, tip, res.u)
    np.testing.assert_allclose(res.effector_positions, x, atol=1e-12)
    assert res.residual_max_m == pytest.approx(np.linalg.norm(x - target), rel=1e-9)
    assert res.residual_max_m > 1e-4
    # brute force over each bound cable's whole range, the others at the result: smallest at the bound
    F0 = objective(robot, tip, target, res.u)
    top = scan(robot, tip, target, res.u, 0, np.linspace(0.0, 0.05, 6))
    bottom = scan(robot, tip, target, res.u, 1, np.linspace(0.0, 0.02, 5))
    assert np.argmin(top) == 5 and np.argmin(bottom) == 0
    assert top.min() == pytest.approx(F0, rel=1e-9) and bottom.min() == pytest.approx(F0, rel=1e-9)
    side = scan(robot, tip, target, res.u, 2, res.u[2] + np.array([-2e-3, -5e-4, 5e-4, 2e-3]))
    assert side.min() > F0
    check_kkt(robot, tip, target, res)
    # the solver's own gradient has the same signs
    assert res.gradient[0] < 0 < res.gradient[1]
    assert abs(res.gradient[2]) < 1e-3 * min(-res.gradient[0], res.gradient[1])


def test_a_lateral_target_that_needs_pushing_leaves_the_side_cable_at_zero(robot, tip):
    # from the gravity equilibrium towards -z: only a pushing (negative) side tension moves the tip
    # there; pull-only, side stays at zero and top and bottom do the little they can
    x0 = forward(robot, tip, [0.0, 0.0, 0.0])
    target = x0 + [0.0, 0.0, -1e-3]
    res = inverse_statics(robot, tip, target)
    assert not res.reached and res.converged and "unreachable" in res.message
    assert res.active_lower == ["side"] and res.active_upper == [] and res.u[2] == 0.0
    assert res.residual_max_m < 1e-3  # no worse than staying at rest
    side = scan(robot, tip, target, res.u, 2, np.linspace(0.0, 0.02, 5))
    assert np.argmin(side) == 0
    check_kkt(robot, tip, target, res)
    # with pushing allowed the same target is reached, with a negative side tension
    pushed = inverse_statics(robot, tip, target, u_min=-1.0, regularization=0.0)
    assert pushed.reached and pushed.u[2] < 0
    np.testing.assert_allclose(forward(robot, tip, pushed.u), target, atol=1e-9)


def test_bad_input_is_refused_with_what_was_wrong(robot, tip):
    x0 = TIP
    with pytest.raises(ws.ModelError, match=r"target\(s\) of 'tip': \[nan, .*NaN or infinite"):
        inverse_statics(robot, tip, [np.nan, 0.0, 0.0])
    with pytest.raises(ws.ModelError, match=r"far outside the workspace \('tip': target .* is 1 m from its rest"):
        inverse_statics(robot, tip, np.add(x0, [0.0, 1.0, 0.0]))
    with pytest.raises(ws.ModelError, match=r"'bottom': u_min 0\.2 N > u_max 0\.1 N"):
        inverse_statics(robot, tip, x0, u_min=[0.0, 0.2, 0.0], u_max=0.1)
    with pytest.raises(ws.ModelError, match=r"1 effector\(s\) \['tip'\] need 1 target"):
        inverse_statics(robot, tip, [x0, x0])
    with pytest.raises(ws.ModelError, match="u_min is NaN"):
        inverse_statics(robot, tip, x0, u_min=np.nan)
    with pytest.raises(ws.ModelError, match="regularization must be"):
        inverse_statics(robot, tip, x0, regularization=-1.0)
    with pytest.raises(ws.ModelError, match="point 'effector0' .* outside the body"):
        inverse_statics(robot, [0.5 * L, 3 * H, 0.5 * H], x0)
    fixed = embed_points(robot.mesh, [[0.0, 0.5 * H, 0.5 * H]], names=["root"])  # on the clamped face
    with pytest.raises(ws.ModelError, match=r"no cable moves the effectors \['root'\]"):
        inverse_statics(robot, fixed, [0.0, 0.5 * H, 0.5 * H])
