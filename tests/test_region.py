"""Pull-only cables with a guarantee (issue 26 part 3): the certified region Omega = {V <= gamma} in
which no commanded tension leaves [u_min, u_max], against independent truths: the dense linear
implicit-Euler loop with the clamp, built here from M, K, D, H, and the exact maximiser of a linear
function over an ellipsoid, from a dense P built here from the Lyapunov member's formula."""
import dataclasses
import json
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from _systems import pod_like_basis, robot_and_basis, tet_beam  # noqa: E402

import warpsoft as ws  # noqa: E402
from warpsoft.control.design import design_controller, lqr_gain  # noqa: E402
from warpsoft.control.lyapunov import Lyapunov  # noqa: E402
from warpsoft.control.region import certified_region  # noqa: E402

H_STEP = 0.01
U0 = 0.5          # the pretension of the beam's two cables [N]
STEPS = 300       # 3 s of the sampled loop

pytestmark = pytest.mark.usefixtures("one_blas_thread")     # small dense matrices: one BLAS thread is fastest


@pytest.fixture(scope="module")
def beam():
    """The 162-DOF test beam, a sampled design at dt = 0.01 s with a pretension of 0.5 N."""
    lin = tet_beam(3, 3, 7, E=200e3, alpha=0.2, beta=0.02, m=2)
    proj = pod_like_basis(lin, 3, 3)
    ctrl = design_controller(lin, proj, lyapunov=Lyapunov(3.9, 1.4, -0.08), dt=H_STEP, u0=np.full(lin.m, U0))
    assert ctrl.certificate.verified and ctrl.certificate.dt == H_STEP
    return lin, proj, ctrl


def dense_P(lin, ly):
    """P = s [[M, c M], [c M, (1 + z_k) K + c D + z_m M]] from the member's parameters."""
    M, K, D = (a.toarray() for a in (lin.M, lin.K, lin.D))
    c, s = ly["c"], ly["scale"]
    return s * np.block([[M, c * M], [c * M, (1 + ly["z_k"]) * K + c * D + ly["z_m"] * M]])


def dense_step(lin, h):
    """(Phi, Gam) of the implicit-Euler step with the input held: (I - h A) x+ = x + h B du."""
    M, K, D, H = (a.toarray() for a in (lin.M, lin.K, lin.D, lin.H))
    n = M.shape[0]
    Mi = np.linalg.inv(M)
    A = np.block([[-Mi @ D, -Mi @ K], [np.eye(n), np.zeros((n, n))]])
    B = np.vstack([Mi @ H.T, np.zeros((n, H.shape[0]))])
    T = np.eye(2 * n) - h * A
    return np.linalg.solve(T, np.eye(2 * n)), np.linalg.solve(T, h * B)


def clamped_loop(step, L, W, u0, X0, steps, u_min=0.0, u_max=np.inf, clamp=True):
    """The linear sampled loop x+ = Phi x + Gam (clamp(u0 + L W^T x) - u0) from the starts X0 (2n, S).
    Returns the states (steps + 1, 2n, S), the commanded tensions (steps, m, S) and the number of
    clamped steps per start."""
    Phi, Gam = step
    X = [X0]
    cmd = []
    for _ in range(steps):
        u = u0[:, None] + L @ (W.T @ X[-1])
        cmd.append(u)
        ua = np.clip(u, u_min, u_max) if clamp else u
        X.append(Phi @ X[-1] + Gam @ (ua - u0[:, None]))
    cmd = np.array(cmd)
    return np.array(X), cmd, np.sum(np.any((cmd < u_min) | (cmd > u_max), axis=1), axis=0)


def V_hist(P, X):
    """V along (steps + 1, 2n, S) histories: (steps + 1, S)."""
    return np.einsum("kis,kis->ks", X, P @ X)


def test_the_region_is_invariant_for_the_linear_clamped_loop(beam):
    """Starts on Omega's boundary (the exact worst states of each cable, random directions in P's
    metric and in coordinates) and inside it: the clamped loop stays in Omega, never clamps, is the
    linear loop, and V decays at least at the certified rate at every step."""
    lin, proj, ctrl = beam
    region = certified_region(ctrl, lin)
    gamma, n = region.gamma, lin.n
    assert 0 < gamma < np.inf and region.binding_bound == "u_min" and region.certificate_verified
    W, L, u0 = proj.W, ctrl.L, ctrl.u0
    P = dense_P(lin, ctrl.certificate.lyapunov)
    rng = np.random.default_rng(0)
    C = np.linalg.cholesky(P)

    def to_level(Z, levels):
        return Z * np.sqrt(levels / np.einsum("is,ij,js->s", Z, P, Z))

    worst = np.column_stack([s * region.worst_state(i) for i in range(lin.m) for s in (1.0, -1.0)])
    worst = to_level(worst, gamma * (1 - 1e-9))          # the binding cable's reaches u_min there
    uniform = np.linalg.solve(C.T, rng.standard_normal((2 * n, 30)))   # uniform directions on the ellipsoid
    X0 = np.hstack([worst, to_level(uniform, gamma * (1 - 1e-9)),
                    to_level(rng.standard_normal((2 * n, 20)), gamma * (1 - 1e-9)),
                    to_level(rng.standard_normal((2 * n, 30)), gamma * rng.random(30))])
    step = dense_step(lin, H_STEP)
    X, cmd, clamped = clamped_loop(step, L, W, u0, X0, STEPS)
    # at its worst state the binding cable is commanded (nearly) exactly its bound
    assert cmd[0, region.binding, 2 * region.binding] == pytest.approx(0.0, abs=1e-8 * U0)
    assert np.all(clamped == 0) and cmd.min() >= 0.0          # the clamp never acts
    Vk = V_hist(P, X)
    assert np.all(Vk <= gamma * (1 + 1e-9))                   # it stays in Omega
    rho2 = math.exp(-ctrl.certificate.rate * H_STEP)
    assert np.all(Vk[1:] <= rho2 * Vk[:-1] * (1 + 1e-9) + 1e-13 * gamma)   # at the certified rate
    assert np.all(Vk[-1] <= math.exp(-ctrl.certificate.rate * STEPS * H_STEP) * Vk[0] * (1 + 1e-6) + 1e-12 * gamma)
    # the clamped loop is the linear loop (the certificate's)
    Xl, _, _ = clamped_loop(step, L, W, u0, X0, STEPS, clamp=False)
    assert np.max(np.abs(X - Xl)) <= 1e-12 * np.max(np.abs(X0))
    # the region's own bookkeeping agrees
    np.testing.assert_allclose(region.V(X[:, :, 0]), Vk[:, 0], rtol=1e-10, atol=1e-14 * gamma)
    for s in (0, 5, 40, 83):
        chk = region.check(X[:, :n, s], X[:, n:, s], saturated_steps=int(clamped[s]))
        assert chk.stayed_in_region and chk.first_exit is None and chk.certificate_applies, chk.reason
        assert chk.max_V_over_gamma <= 1 + 1e-9


@pytest.mark.parametrize("u_max, bound", [(np.inf, "u_min"), (U0 + 0.05, "u_max")])
def test_gamma_is_exact(beam, u_max, bound):
    """gamma = min_i margin_i^2 / (l_i^T P^-1 l_i) by a dense solve; its maximiser commands the
    binding cable's bound exactly, and 0.1% more of V commands beyond it (the clamp acts)."""
    lin, proj, ctrl = beam
    region = certified_region(ctrl, lin, u_min=0.0, u_max=u_max)
    P = dense_P(lin, ctrl.certificate.lyapunov)
    l = proj.W @ ctrl.L.T                                     # u - u0 = l_i^T x
    y = np.linalg.solve(P, l)
    q = np.einsum("ij,ij->j", l, y)
    margins = np.minimum(ctrl.u0 - 0.0, u_max - ctrl.u0)
    g = margins ** 2 / q
    b = int(np.argmin(g))
    assert region.binding == b and region.binding_bound == bound
    assert region.gamma == pytest.approx(g[b], rel=1e-9)
    np.testing.assert_allclose(region.gamma_per_cable, g, rtol=1e-9)
    sign = -1.0 if bound == "u_min" else 1.0
    x_star = sign * np.sqrt(g[b] / q[b]) * y[:, b]
    target = 0.0 if bound == "u_min" else u_max
    assert ctrl.u0[b] + l[:, b] @ x_star == pytest.approx(target, abs=1e-9 * margins[b])
    assert x_star @ P @ x_star == pytest.approx(region.gamma, rel=1e-9)
    np.testing.assert_allclose(region.worst_state(), x_star, rtol=0, atol=1e-9 * np.abs(x_star).max())
    assert region.commanded(x_star)[b] == pytest.approx(target, abs=1e-9 * margins[b])
    assert region.contains((1 - 1e-9) * x_star)
    bigger = math.sqrt(1 + 1e-3) * x_star                      # V = 1.001 gamma
    assert not region.contains(bigger)
    beyond = (ctrl.u0[b] + l[:, b] @ bigger - target) * sign
    assert beyond == pytest.approx((math.sqrt(1 + 1e-3) - 1) * margins[b], rel=1e-6) and beyond > 0
    _, cmd, clamped = clamped_loop(dense_step(lin, H_STEP), ctrl.L, proj.W, ctrl.u0, bigger[:, None], 1,
                                   u_max=u_max)
    assert clamped[0] == 1                                    # the clamp acts at once


def test_a_run_that_leaves_the_region_does_not_claim_the_certificate(beam):
    lin, proj, ctrl = beam
    region = certified_region(ctrl, lin)
    n, P, step = lin.n, dense_P(lin, ctrl.certificate.lyapunov), dense_step(lin, H_STEP)
    times = H_STEP * np.arange(STEPS + 1)
    # outside: three times the worst state (V = 9 gamma) commands the binding cable below 0
    x0 = 3.0 * region.worst_state()
    X, cmd, clamped = clamped_loop(step, ctrl.L, proj.W, ctrl.u0, x0[:, None], STEPS)
    assert clamped[0] > 0 and cmd[0, region.binding, 0] < 0
    Xl, _, _ = clamped_loop(step, ctrl.L, proj.W, ctrl.u0, x0[:, None], STEPS, clamp=False)
    assert np.max(np.abs(X - Xl)) > 1e-6 * np.max(np.abs(x0))     # the clamp changed the loop
    chk = region.check(X[:, :n, 0], X[:, n:, 0], times=times, saturated_steps=int(clamped[0]))
    assert not chk.stayed_in_region and chk.first_exit == 0 and chk.first_exit_time == 0.0
    assert not chk.certificate_applies and "left the region at sample 0" in chk.reason and "clamp acted" in chk.reason
    assert chk.max_V_over_gamma == pytest.approx(9.0, rel=1e-9)
    # inside, but driven out by an uncertified gain (strong positive position feedback): flagged at the
    # sample it leaves, although the clamp never acted
    L_bad = np.zeros_like(ctrl.L)
    L_bad[:, proj.Vv.shape[1]:] = 1e4
    x0 = 0.3 * region.worst_state()
    X, _, _ = clamped_loop(step, L_bad, proj.W, ctrl.u0, x0[:, None], 60, clamp=False)
    Vk = V_hist(P, X)[:, 0]
    k_out = int(np.flatnonzero(Vk > region.gamma)[0])
    assert k_out > 0
    chk = region.check(X[:, :n, 0], X[:, n:, 0], times=times[:61], saturated_steps=0)
    assert chk.first_exit == k_out and chk.first_exit_time == pytest.approx(times[k_out])
    assert not chk.stayed_in_region and not chk.certificate_applies
    # not every step recorded, or no word on the clamp: not claimed either
    x_in = 0.5 * region.worst_state()
    assert not region.check(x_in[None, :n], x_in[None, n:], saturated_steps=0, every_step_checked=False).certificate_applies
    assert not region.check(x_in[None, :n], x_in[None, n:]).certificate_applies
    assert region.check(x_in[None, :n], x_in[None, n:], saturated_steps=0).certificate_applies


def test_zero_pretension_gives_an_empty_region(beam):
    lin, proj, ctrl = beam
    slack = dataclasses.replace(ctrl, u0=np.zeros(lin.m))
    region = certified_region(slack, lin)
    assert region.gamma == 0.0 and region.empty and region.binding_bound == "u_min"
    assert "pretension" in region.message and "gamma = 0" in region.message
    # any state, however small, in the direction that asks for less tension is clamped
    y = np.linalg.solve(dense_P(lin, ctrl.certificate.lyapunov), proj.W @ ctrl.L[region.binding])
    x = -1e-9 * y / np.abs(y).max()
    _, cmd, clamped = clamped_loop(dense_step(lin, H_STEP), ctrl.L, proj.W, slack.u0, x[:, None], 1)
    assert clamped[0] == 1 and not region.contains(x)
    assert not region.check(x[None, :lin.n], x[None, lin.n:], saturated_steps=0).stayed_in_region
    with pytest.raises(ValueError, match="outside"):
        certified_region(dataclasses.replace(ctrl, u0=np.full(lin.m, -0.1)), lin)
    with pytest.raises(ValueError, match="names no Lyapunov"):
        certified_region(lqr_gain(lin, proj), lin)


def test_the_region_is_recorded_and_survives_save_and_load(beam, tmp_path):
    lin, proj, ctrl = beam
    ctrl = dataclasses.replace(ctrl, info=dict(ctrl.info))
    region = certified_region(ctrl, lin, record=True)
    json.dumps(region.as_dict())                              # plain JSON types
    assert ctrl.info["region"]["gamma"] == region.gamma
    path = tmp_path / "ctrl.npz"
    ctrl.save(path)
    loaded = ws.Controller.load(path)                        # not re-checked: nothing is proven
    assert loaded.info["region"]["gamma"] == region.gamma
    unproven = certified_region(loaded, lin)
    assert not unproven.certificate_verified and "NOT verified" in unproven.message
    x_in = 0.5 * region.worst_state()
    assert not unproven.check(x_in[None, :lin.n], x_in[None, lin.n:], saturated_steps=0).certificate_applies
    rechecked = certified_region(ws.Controller.load(path, lin), lin)
    assert rechecked.certificate_verified and rechecked.gamma == pytest.approx(region.gamma, rel=1e-12)


def test_a_continuous_certificate_is_not_claimed_for_a_sampled_run(beam):
    lin, proj, ctrl = beam
    cont = design_controller(lin, proj, lyapunov=Lyapunov(3.9, 1.4, -0.08), u0=np.full(lin.m, U0))
    region = certified_region(cont, lin)
    assert region.dt is None and region.certificate_verified and region.gamma > 0
    x = 0.5 * region.worst_state()
    n = lin.n
    assert region.check(x[None, :n], x[None, n:], saturated_steps=0).certificate_applies
    chk = region.check(x[None, :n], x[None, n:], saturated_steps=0, run_dt=H_STEP)
    assert chk.stayed_in_region and not chk.certificate_applies and "continuous-time" in chk.reason
    chk = certified_region(ctrl, lin).check(x[None, :n], x[None, n:], saturated_steps=0, run_dt=0.005)
    assert not chk.certificate_applies and "dt = 0.01 s" in chk.reason


@pytest.fixture(scope="module")
def robot_design():
    robot, lin, Wb = robot_and_basis()                       # linearised at u0 = [0.1, 0.1] N
    ctrl = design_controller(lin, ws.Projection(Wb, Wb), dt=H_STEP)
    assert ctrl.certificate.verified and np.all(ctrl.u0 == 0.1)
    return robot, lin, ctrl, certified_region(ctrl, lin)


def _start(robot, lin, x):
    """A simulator (pull-only cables) started at the state x = (v, d) over the free DOFs."""
    n = lin.n
    q, v = lin.q0.copy(), np.zeros_like(lin.q0)
    q[lin.free_dofs] += x[n:]
    v[lin.free_dofs] = x[:n]
    return ws.Simulator(robot, dt=H_STEP, pull_only=True, initial_positions=q.reshape(-1, 3),
                        initial_velocities=v.reshape(-1, 3))


def test_nonlinear_robot_small_release_stays_in_large_release_is_flagged(robot_design):
    """The nonlinear beam in the simulator (pull-only cables), released at rest from a scaled static
    deflection (the equilibrium under tensions [0.3, 0.1] N): at a tenth of Omega's level it stays
    inside, no cable is clamped, and the certificate applies; at four times the level it is flagged.
    Started with the velocity of the binding cable's worst state, doubled (outside Omega), the clamp
    acts and the run is flagged."""
    robot, lin, ctrl, region = robot_design
    n, b = lin.n, region.binding
    assert region.binding_bound == "u_min" and 0 < region.gamma < np.inf
    shape = np.r_[np.zeros(n), (robot.equilibrium([0.3, 0.1]).positions.ravel() - lin.q0)[lin.free_dofs]]
    runs = {}
    for level in (0.1, 4.0):
        x0 = shape * np.sqrt(level * region.gamma / region.V(shape))
        tr = _start(robot, lin, x0).run(1.0, tensions=ctrl)
        runs[level] = tr, region.check_trajectory(tr)
    tr, chk = runs[0.1]
    assert chk.V[0] == pytest.approx(0.1 * region.gamma, rel=1e-9)
    assert chk.stayed_in_region and chk.certificate_applies, chk.reason
    assert region.check_trajectory(tr, lin).as_dict() == chk.as_dict()
    assert tr.info["saturated_steps_per_cable"] == [0, 0] and tr.tensions.min() > 0
    assert chk.V[-1] < 1e-6 * chk.V[0]                        # it converges
    tr, chk = runs[4.0]
    assert not chk.stayed_in_region and chk.first_exit == 0 and not chk.certificate_applies
    assert "left the region" in chk.reason
    # a kick: the worst state of the binding cable, doubled, commands it 0.1 N below 0
    x0 = 2.0 * region.worst_state()
    assert region.commanded(x0)[b] == pytest.approx(ctrl.u0[b] - 2.0 * region.margins[b], abs=1e-9)
    tr = _start(robot, lin, x0).run(1.0, tensions=ctrl)
    chk = region.check_trajectory(tr)
    assert not chk.stayed_in_region and chk.first_exit == 0 and not chk.certificate_applies
    assert chk.saturated_steps >= 1 and tr.info["saturated_steps_per_cable"][b] >= 1 and "clamp acted" in chk.reason
    assert tr.tensions[0, b] == 0.0                           # clamped at 0 (pull-only)
