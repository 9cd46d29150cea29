"""Certified performance (issue 23): the uncapped Lyapunov family, the sampled-loop certificate,
and the edge cases of the design, each against an independent truth (dense eigenvalues of the
state matrix or of the simulator's step map, built here from M, K, D, H and M^-1)."""
import math
import os
import sys

import numpy as np
import pytest
import scipy.linalg as sla

sys.path.insert(0, os.path.dirname(__file__))
from _systems import certified_test_beam, dense_A_B, make_proj, robot_and_basis, tet_beam  # noqa: E402

import warpsoft as ws  # noqa: E402
from warpsoft.control import lmi, sampled  # noqa: E402
from warpsoft.control.design import certify, design_controller, open_loop_decay  # noqa: E402
from warpsoft.control.lyapunov import Lyapunov  # noqa: E402
from warpsoft.errors import LMIInfeasible, ModelError  # noqa: E402

H_STEP = 0.01


@pytest.fixture(scope="module")
def beam():
    return certified_test_beam()


def true_rate(A):
    """2 alpha, alpha = -max Re eig A: the best rate any quadratic V can certify."""
    return 2.0 * -np.linalg.eigvals(A).real.max()


def dense_step(lin, L, W, h):
    """The implicit-Euler step with u held, from its definition: (I - h A) x+ = (I + h B L W^T) x."""
    A, B = dense_A_B(lin)
    I = np.eye(A.shape[0])
    return np.linalg.solve(I - h * A, I + h * B @ np.atleast_2d(L) @ W.T)


def test_the_paper_family_is_a_member():
    lin = tet_beam(2, 2, 5, m=2)
    M, K, D = (a.toarray() for a in (lin.M, lin.K, lin.D))
    eps = 0.7
    P_eps = np.block([[(1 + eps) * M, eps * M], [eps * M, (1 + eps) * K + eps * D]])   # eq. (32)
    np.testing.assert_allclose(Lyapunov.paper(eps).P(lin).toarray(), P_eps, rtol=1e-14)
    assert Lyapunov.paper(eps).eps == pytest.approx(eps)
    A, _ = dense_A_B(lin)
    for ly in (Lyapunov.paper(eps), Lyapunov(5.0, 3.0, -0.2)):
        P = ly.P(lin).toarray()
        np.testing.assert_allclose(ly.sym_PA(lin).toarray(), A.T @ P + P @ A, atol=1e-8 * np.abs(P @ A).max())


def test_open_loop_rate_reaches_the_true_rate_on_the_beam(beam):
    """The paper's family is capped (c < 1 1/s); the default family reaches 2 alpha."""
    lin, _ = beam
    A, _ = dense_A_B(lin)
    two_alpha = true_rate(A)
    rate = open_loop_decay(lin)                     # the default family, no argument
    assert 0.9 * two_alpha <= rate <= two_alpha * (1 + 1e-9)
    assert open_loop_decay(lin, 1000.0) < 0.3 * two_alpha     # the paper's P_eps at eps = 1000


@pytest.fixture(scope="module")
def designs(beam):
    lin, proj = beam
    return {dt: design_controller(lin, proj, dt=dt) for dt in (None, H_STEP)}


@pytest.mark.parametrize("dt", [None, H_STEP])
def test_designed_closed_loop_beats_the_open_loop_and_its_certificate_is_true(beam, designs, dt):
    lin, proj = beam
    W = proj.W
    ctrl = designs[dt]
    cert = ctrl.certificate
    assert cert.verified and cert.dt == dt
    assert cert.rate > ctrl.info["open_loop_decay"]       # feedback certifies more than L = 0 does
    if dt is None:
        A, B = dense_A_B(lin)
        truth = true_rate(A + B @ ctrl.L @ W.T)
        assert 0.9 * truth <= cert.rate <= truth * (1 + 1e-9)
    else:
        rho = np.abs(np.linalg.eigvals(dense_step(lin, ctrl.L, W, dt))).max()
        truth = -2.0 * math.log(rho) / dt
        assert cert.rate <= truth                        # the certificate never overstates
        # V itself decreases at the certified rate along the dense step map
        P = Lyapunov(**cert.lyapunov).P(lin).toarray()
        X = dense_step(lin, ctrl.L, W, dt)
        g = sla.eigh(X.T @ P @ X, P, eigvals_only=True)[-1]
        assert g <= math.exp(-cert.rate * dt)


def test_sampled_certificate_false_for_an_unstable_loop_true_for_a_stable_one(beam, designs):
    lin, proj = beam
    W = proj.W
    ly = Lyapunov(**designs[H_STEP].certificate.lyapunov)
    m, r = lin.m, W.shape[1]
    # a strong positive position feedback: the held tension pushes the beam away
    L_bad = np.zeros((m, r))
    L_bad[:, proj.Vv.shape[1]:] = 1e4
    rho_bad = np.abs(np.linalg.eigvals(dense_step(lin, L_bad, W, H_STEP))).max()
    assert rho_bad > 1.0
    assert not certify(lin, proj, L_bad, ly, decay=0.0, dt=H_STEP).verified
    # a mild gain keeps the sampled loop stable, and is certified at a rate below the true one
    L_ok = 1e-3 * np.ones((m, r))
    rho_ok = np.abs(np.linalg.eigvals(dense_step(lin, L_ok, W, H_STEP))).max()
    assert rho_ok < 1.0
    mu = sampled.sampled_open_loop_decay(lin, ly, H_STEP)
    c = certify(lin, proj, L_ok, ly, decay=0.5 * mu, dt=H_STEP)
    assert c.verified and c.details["dense_spectral_radius"] == pytest.approx(rho_ok, rel=1e-9)


def test_the_sampled_open_loop_rate_is_log1p_of_the_continuous_one(beam):
    lin, proj = beam
    ly = Lyapunov(3.9, 1.4, -0.08)
    mu = lmi.open_loop_decay(lin, ly)
    lam = sampled.sampled_open_loop_decay(lin, ly, H_STEP)
    assert lam == pytest.approx(math.log1p(H_STEP * mu) / H_STEP, rel=1e-12)
    zero = np.zeros((lin.m, proj.W.shape[1]))
    assert certify(lin, proj, zero, ly, decay=0.999 * lam, dt=H_STEP).verified
    assert not certify(lin, proj, zero, ly, decay=1.001 * lam, dt=H_STEP).verified


def test_a_decay_at_or_below_the_open_loop_rate_is_granted(beam):
    lin, proj = beam
    ly = Lyapunov(3.9, 1.4, -0.08)
    mu = lmi.open_loop_decay(lin, ly)
    ctrl = design_controller(lin, proj, lyapunov=ly, decay=0.99 * mu)
    assert ctrl.certificate.verified and np.abs(ctrl.L).max() == 0.0        # min_gain: L = 0 certifies
    assert ctrl.certificate.rate >= 0.99 * mu
    with pytest.raises(ValueError, match="decrease"):
        design_controller(lin, proj, lyapunov=ly, decay=-1.0)


def test_certify_rechecks_p_and_refuses_growth(beam):
    lin, proj = beam
    zero = np.zeros((lin.m, proj.W.shape[1]))
    bad = Lyapunov(50.0)                      # K + c D - c^2 M is indefinite for so large a c
    c = certify(lin, proj, zero, bad, decay=0.0)
    assert not c.verified and "not positive definite" in c.details["reason"]
    assert not certify(lin, proj, zero, Lyapunov(3.9), decay=-1.0).verified
    assert not certify(lin, proj, np.full_like(zero, np.nan), Lyapunov(3.9)).verified


@pytest.fixture(scope="module")
def small():
    robot, lin, Wb = robot_and_basis()
    proj = make_proj(Wb, Wb)
    return robot, lin, proj, design_controller(lin, proj, dt=0.01)


def test_simulator_refuses_a_controller_certified_for_another_dt(small):
    robot, lin, proj, ctrl = small
    assert ctrl.certificate.verified and ctrl.dt == 0.01
    with pytest.raises(ModelError, match="dt = 0.01 s"):
        ws.Simulator(robot, dt=0.005).run(0.01, tensions=ctrl)
    with pytest.raises(ModelError, match="implicit"):
        ctrl.feedback_for(ws.Simulator(robot, dt=0.01), implicit=True)
    tr = ws.Simulator(robot, dt=0.01).run(0.05, tensions=ctrl)       # the certified loop runs
    assert np.all(np.isfinite(tr.positions))


def test_a_controller_for_another_robot_is_refused_unless_told(small):
    robot, lin, proj, ctrl = small
    stiffer = ws.SoftRobot(robot.mesh, ws.Material(2e6, 0.35, 1000.0), rayleigh_mass=0.5, rayleigh_stiffness=0.01,
                           gravity=(0.0, -9.81, 0.0))
    stiffer.fix_nodes(robot.fixed_nodes)
    for c in robot.cables:
        stiffer.add_cable(c.rest, pull_point=c.pull_point, name=c.name)
    sim = ws.Simulator(stiffer, dt=0.01)
    with pytest.raises(ModelError, match="another robot"):
        sim.run(0.02, tensions=ctrl)
    tr = sim.run(0.02, tensions=ctrl.feedback_for(sim, allow_mismatch=True))   # a deliberate robustness run
    assert np.all(np.isfinite(tr.positions))


def test_a_loaded_controller_is_rechecked_or_marked_unchecked(small, tmp_path):
    robot, lin, proj, ctrl = small
    path = tmp_path / "ctrl.npz"
    ctrl.save(path)
    assert not ws.Controller.load(path).certificate.verified                  # a file is not a proof
    assert ws.Controller.load(path, lin).certificate.verified                 # re-checked on the model
    z = dict(np.load(path, allow_pickle=False))
    z["L"] = 1e6 * z["L"] + 1e3                                              # an edited gain
    np.savez(path, **z)
    assert not ws.Controller.load(path, lin).certificate.verified
    z["L"] = np.full_like(z["L"], np.nan)
    np.savez(path, **z)
    with pytest.raises(ws.FileFormatError, match="non-finite"):
        ws.Controller.load(path, lin)


def test_the_energy_design_has_no_sampled_version(beam):
    lin, proj = beam
    with pytest.raises(ValueError, match="sampled"):
        design_controller(lin, proj, lyapunov="energy", dt=H_STEP)
    with pytest.raises(LMIInfeasible):
        sampled.sampled_condition(lin, Lyapunov.energy(), H_STEP, proj.W)


def test_cli_design_dt_certifies_the_sampled_loop(small, tmp_path, capsys):
    """`warpsoft design model.npz proj.npz -o c.npz --dt 0.01`: a controller certified for the sampled
    loop at that dt, refused by a simulator at another dt."""
    from warpsoft import cli
    from warpsoft.control.design import Controller, check_sampling

    robot, lin, proj, _ = small
    lin.save(tmp_path / "model.npz")
    ws.Projection(proj.Vv, proj.Vd, proj.Wv, proj.Wd).save(tmp_path / "proj.npz")
    out = tmp_path / "ctrl.npz"
    cli.main(["design", str(tmp_path / "model.npz"), str(tmp_path / "proj.npz"), "-o", str(out), "--dt", "0.01"])
    assert "sampled" in capsys.readouterr().out
    ctrl = Controller.load(out, lin=lin)
    assert ctrl.certificate.dt == pytest.approx(0.01) and ctrl.certificate.verified
    check_sampling(ctrl, 0.01)
    with pytest.raises(ModelError, match="dt = 0.01 s"):
        check_sampling(ctrl, 0.005)


def test_the_sampled_rate_of_a_continuous_rate_below_minus_one_over_dt_is_minus_infinity():
    """(P - h sym(P A))^-1 P has the eigenvalue 1 / (1 + h mu): for mu <= -1/h no rate is certified (the
    design then searches the gains' rates from 0 instead of failing on log1p's domain)."""
    assert sampled.sampled_rate(-100.0, 0.01) == -math.inf
    assert sampled.sampled_rate(-150.0, 0.01) == -math.inf
    assert sampled.sampled_rate(sampled.continuous_rate(3.0, 0.01), 0.01) == pytest.approx(3.0, rel=1e-12)


def test_the_sampled_test_through_the_schur_complement_equals_the_4n_factorisation(beam):
    """SampledCondition.test factors Psi_0' through its 2n Schur complement h Phi(lambda'); the same
    reduced test with the 4n matrix factored directly is the second formulation: the same inertia,
    verdict and S (the small LMI's data) at rates below, near and above the largest certified one."""
    lin, proj = beam
    ly = Lyapunov(3.9, 1.4, -0.08)
    cond = sampled.sampled_condition(lin, ly, H_STEP, proj.W)
    lo, hi, _ = sampled.sampled_max_decay(lin, proj.W, ly, H_STEP, sampled.sampled_open_loop_decay(lin, ly, H_STEP))
    for lam in (0.5 * lo, lo, hi, 1.5 * hi):
        a = cond.test(lam)
        b = lmi.reduced_test_phi(cond.phi(lam), cond.N1, cond.N2, lam=lam)
        assert (a.feasible, a.cond_i, a.cond_ii, a.pos_phi, a.pos_R) == (b.feasible, b.cond_i, b.cond_ii, b.pos_phi,
                                                                          b.pos_R), lam
        if b.S_hat is not None:
            np.testing.assert_allclose(a.S_hat, b.S_hat, rtol=1e-6, atol=1e-9 * np.abs(b.S_hat).max())
    # the Schur factorisation's solve is Psi_0'^-1 (in the scaled coordinates)
    f = cond.factor(lo)
    x = np.random.default_rng(0).standard_normal(f.size)
    np.testing.assert_allclose(f.matrix @ f.solve(x), x, rtol=0, atol=1e-8 * np.abs(x).max())
    assert lo < hi and cond.test(lo).feasible and not cond.test(hi).feasible
