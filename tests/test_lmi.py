"""Tests of warpsoft.control.lmi and warpsoft.control.design on synthetic second-order systems.

Every check compares against an independent truth: dense eigen-decompositions built with M^-1,
the direct full-size LMI (cvxpy), matrix exponentials of the closed loop, scipy's CARE.
"""
import os
import sys

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

sys.path.insert(0, os.path.dirname(__file__))
from _systems import (dense_A_B, make_proj, modal_basis, pod_like_basis, random_basis,  # noqa: E402
                      random_system, spring_chain, tet_beam)

from warpsoft.control import lmi
from warpsoft.control.design import (Controller, choose_eps, closed_loop_stability,  # noqa: E402
                                     design_controller, lqr_gain, open_loop_decay, reduced_model)
from warpsoft.errors import LMIInfeasible  # noqa: E402

cvxpy = pytest.importorskip("cvxpy")
HAVE_CVXOPT = "CVXOPT" in cvxpy.installed_solvers()


# ---------------------------------------------------------------------------------------------
# independent dense truths
def dense_P(lin, eps):
    M, K, D = (a.toarray() for a in (lin.M, lin.K, lin.D))
    if eps == 0:
        return sla.block_diag(M, K)
    return np.block([[(1 + eps) * M, eps * M], [eps * M, (1 + eps) * K + eps * D]])


def dense_rate(lin, eps, L, W):
    """Largest lambda with A_cl^T P + P A_cl + lambda P <= 0 (dense, M^-1 explicit)."""
    A, B = dense_A_B(lin)
    Acl = A + B @ L @ W.T
    P = dense_P(lin, eps)
    X = Acl.T @ P + P @ Acl
    return sla.eigh(-0.5 * (X + X.T), P, eigvals_only=True)[0]


def systems():
    out = []
    for seed in range(3):
        lin = random_system(24 + 6 * seed, 3, seed=seed, alpha=0.3, beta=0.05)
        proj = random_basis(lin.n, 2, 2, seed=seed) if seed % 2 else modal_basis(lin, 3, 2)
        out.append((f"random{seed}", lin, proj, 0.1))
    lin = spring_chain(40, m=2, alpha=0.2, beta=0.01, seed=1)
    out.append(("chain", lin, pod_like_basis(lin, 3, 3, seed=1), 0.05))
    lin = tet_beam(2, 2, 6, size=(0.02, 0.02, 0.1), m=3, seed=2)
    out.append(("beam", lin, modal_basis(lin, 2, 3), 0.5))
    return out


SYSTEMS = systems()


def _chain240():
    lin = spring_chain(120, m=3, alpha=0.2, beta=0.01, seed=3)
    return ("chain240", lin, pod_like_basis(lin, 3, 3, seed=3), 0.05)


# the direct LMI: CVXOPT (interior point) on all, SCS (first order, slow and inaccurate on the
# stiffer ones) only on the two smallest when CVXOPT is not installed
FULL_CASES = list(range(len(SYSTEMS) + 1)) if HAVE_CVXOPT else [0, 1]


# ---------------------------------------------------------------------------------------------
def test_sparse_ldl_inertia_matches_dense_and_pencil_count():
    lin = SYSTEMS[0][1]
    eps = 0.1
    mus = sla.eigh(-lmi.sym_PA(lin, eps).toarray(), lmi.lyapunov_matrix(lin, eps).toarray(),
                   eigvals_only=True)
    for lam in (0.5 * mus[0], 0.5 * (mus[0] + mus[1]), 0.5 * (mus[2] + mus[3]),
                0.5 * (mus[5] + mus[6])):
        Phi = lmi.phi(lin, eps, lam)
        f = lmi.factor_symmetric(Phi, rigorous=True)
        assert f.method.startswith("sparse")
        w = np.linalg.eigvalsh(Phi.toarray())
        assert (f.pos, f.neg) == (int(np.sum(w > 0)), int(np.sum(w < 0)))
        assert f.pos == int(np.sum(mus < lam))          # pos(Phi) = #{mu < lambda}
        assert f.err < 1e-9
    fd = lmi.factor_symmetric(Phi, force_dense=True)
    assert (fd.pos, fd.neg) == (f.pos, f.neg)


def test_lowrank_inertia_matches_dense():
    rng = np.random.default_rng(3)
    n, k = 60, 4
    A0 = sp.random(n, n, density=0.1, random_state=rng)
    A0 = sp.csr_matrix(A0 + A0.T + sp.diags(rng.uniform(-3, 5, n)))
    N = rng.standard_normal((n, k))
    for trial in range(4):
        C0 = rng.standard_normal((k, k))
        C0 = C0 + C0.T
        f = lmi.factor_symmetric(A0)
        Nh = f.scale[:, None] * N
        th, Q = np.linalg.eigh(C0)
        pos, neg, zero, _ = lmi.lowrank_inertia(f, Nh @ Q, np.diag(th))
        w = np.linalg.eigvalsh(A0.toarray() + N @ C0 @ N.T)
        assert (pos, neg, zero) == (int(np.sum(w > 0)), int(np.sum(w < 0)), 0)
    # positive definiteness decided exactly for a PD sparse + low-rank matrix and a non-PD one
    B0 = sp.csr_matrix(A0 @ A0.T + sp.identity(n))
    C = np.diag([1.0, 0.5, -1e-3, 2.0])
    ok, _ = lmi.pd_plus_lowrank(B0, N, C)
    assert ok == bool(np.linalg.eigvalsh(B0.toarray() + N @ C @ N.T).min() > 0)
    ok, _ = lmi.pd_plus_lowrank(B0, N, -100.0 * np.eye(k))
    assert not ok


def test_p_eps_check_and_bad_eps():
    lin = spring_chain(30, m=2, alpha=0.05, beta=0.002)
    info = lmi.check_p_eps(lin, 0.02)
    assert np.linalg.eigvalsh(dense_P(lin, 0.02)).min() > 0 and info["eps"] == 0.02
    # eps = 1: the Schur complement 2K + D - M/2 is indefinite for this soft chain
    assert np.linalg.eigvalsh(dense_P(lin, 1.0)).min() < 0
    with pytest.raises(LMIInfeasible, match="not positive definite"):
        lmi.check_p_eps(lin, 1.0)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(LMIInfeasible):
            lmi.check_p_eps(lin, bad)
    with pytest.raises(LMIInfeasible):
        design_controller(lin, modal_basis(lin, 2, 2), eps=1.0)
    # the admissible limit in the message is correct: P_eps > 0 just below it
    try:
        lmi.check_p_eps(lin, 1.0)
    except lmi.InvalidEps as e:
        lim = float(str(e).split("eps <= ")[1].split(" ")[0])
    assert np.linalg.eigvalsh(dense_P(lin, 0.99 * lim)).min() > 0
    assert np.linalg.eigvalsh(dense_P(lin, 1.05 * lim)).min() < 0


@pytest.mark.parametrize("eps", [0.05, 0.3])
def test_open_loop_decay_matches_dense(eps):
    name, lin, proj, _ = SYSTEMS[3]
    mu1 = sla.eigh(-lmi.sym_PA(lin, eps).toarray(), dense_P(lin, eps), eigvals_only=True)[0]
    rate = open_loop_decay(lin, eps)
    assert rate <= mu1 and rate == pytest.approx(mu1, rel=1e-5)
    # dense truth of the definition: L = 0 certifies exactly this rate
    assert dense_rate(lin, eps, np.zeros((lin.m, proj.r)), proj.W) == pytest.approx(mu1, rel=1e-9)


def test_pencil_eigs_sparse_path_matches_dense():
    lin = tet_beam(2, 2, 16, size=(0.02, 0.02, 0.16), m=2)      # 2n = 360, forced sparse path
    eps = 0.5
    w_sparse = lmi.pencil_eigs(lin, eps, 4, dense_max=0)
    w_dense = sla.eigh(-lmi.sym_PA(lin, eps).toarray(), dense_P(lin, eps), eigvals_only=True,
                       subset_by_index=[0, 3])
    np.testing.assert_allclose(w_sparse, w_dense, rtol=1e-7)


def test_open_loop_bracket_on_the_sparse_path_is_proved_below_the_dense_rate():
    """The sparse path (a P_c+ member with z != 0: the shifted pencil factored by LDL^T) proves a rate
    just below the dense mu_1, in one or two factorisations after the pencil's."""
    from warpsoft.control.lyapunov import Lyapunov
    lin = tet_beam(2, 2, 16, size=(0.02, 0.02, 0.16), m=2)
    ly = Lyapunov(c=3.0, z_m=20.0, z_k=-0.3)
    mu1 = sla.eigh(-lmi.sym_PA(lin, ly).toarray(), lmi.lyapunov_matrix(lin, ly).toarray(), eigvals_only=True)[0]
    w, X, err = lmi.pencil_eigs(lin, ly, 2, dense_max=0, vectors=True)
    assert w[0] == pytest.approx(mu1, rel=1e-8) and np.isfinite(err)
    calls = []
    orig = lmi.is_positive_definite

    def counted(A, **kw):
        calls.append(kw.get("shift_rel"))
        return orig(A, **kw)
    lmi.is_positive_definite = counted
    try:
        lo, hi = lmi._open_loop_bracket(lin, ly, 1e-6, mu_est=float(w[0]), x_est=X[:, 0], err_est=err)
    finally:
        lmi.is_positive_definite = orig
    assert lo <= mu1 <= hi and lo == pytest.approx(mu1, rel=1e-4)
    assert len(calls) <= 2
    # the definition, densely: -(sym(P A) + lo P) > 0
    assert np.linalg.eigvalsh(-(lmi.sym_PA(lin, ly) + lo * lmi.lyapunov_matrix(lin, ly)).toarray()).min() > 0


@pytest.mark.parametrize("t, kind", [(0.37, "linear"), (0.9, "pole"), (0.5, "undefined_above")])
def test_threshold_brackets_a_known_threshold_in_fewer_probes_than_bisection(t, kind):
    """lmi.threshold on tests whose threshold t is known: a linear margin, one that blows up past t
    (like the reduced test's S near a pencil eigenvalue), one that is missing above t (condition (i)
    failing there). The bracket holds t, is at most tol wide, and the test passes/fails at its ends."""
    probes = []

    def test(x):
        probes.append(x)
        ok = x < t
        if kind == "linear":
            f = x - t
        elif kind == "pole":
            f = (x - t) / max(1.0 - x, 1e-3) ** 3
        else:
            f = (x - t) if ok else None
        return ok, f

    tol = 1e-4
    bisection = int(np.ceil(np.log2(1.0 / tol)))        # 14 probes
    for est in (None, 0.5 * (t + 1.0)):                 # without and with a first guess (above t)
        probes.clear()
        lo, hi = lmi.threshold(test, 0.0, 1.0, tol, f_lo=test(0.0)[1], f_hi=test(1.0)[1], est=est)
        assert lo < t <= hi and hi - lo <= tol
        assert lo in probes and hi in probes
        assert len(probes) - 2 < bisection


@pytest.mark.parametrize("idx", FULL_CASES)
def test_reduced_and_full_lmi_agree_on_max_decay_and_feasibility(idx):
    name, lin, proj, eps = SYSTEMS[idx] if idx < len(SYSTEMS) else _chain240()
    solver = "CVXOPT" if HAVE_CVXOPT else "SCS"
    md = lmi.max_decay(lin, proj.W, eps, rtol=1e-8)
    lam_full, L_full, status = lmi.full_max_decay(lin, proj.W, eps, solver=solver)
    assert status == "optimal"
    tol = 1e-5 if HAVE_CVXOPT else 1e-3
    assert lam_full == pytest.approx(md.lower, rel=tol, abs=1e-9)
    assert md.lower >= md.open_loop - 1e-12
    # both methods agree on feasibility just below and just above lambda*
    gap = 20 * tol * max(abs(md.lower), 1e-3)
    for lam, expect in ((md.lower - gap, True), (md.upper + gap, False)):
        t = lmi.reduced_test(lin, proj.W, eps, lam)
        tf, _ = lmi.full_feasible(lin, proj.W, eps, lam, solver=solver)
        assert t.feasible is expect
        assert (tf > 0) is expect


def test_feedback_can_beat_the_open_loop_and_the_gain_is_certified_densely():
    name, lin, proj, eps = SYSTEMS[0]
    md = lmi.max_decay(lin, proj.W, eps, rtol=1e-9)
    mu1 = md.open_loop
    assert md.lower > mu1 * (1 + 1e-4)               # this system's feedback moves the rate
    lam = mu1 + 0.5 * (md.lower - mu1)                # not certifiable with L = 0
    assert dense_rate(lin, eps, np.zeros((lin.m, proj.r)), proj.W) < lam
    t = lmi.reduced_test(lin, proj.W, eps, lam)
    assert t.feasible and t.pos_phi >= 1               # Phi(lambda) is indefinite here
    for objective in ("min_gain", "gain_bound"):
        L, _ = lmi.reduced_gain(t, objective, gain_bound=1e3)
        assert dense_rate(lin, eps, L, proj.W) > lam
    # L = -S_12 (scaled) is a solution of (ii)
    L12 = t.from_hat(-t.S_hat[:lin.m, lin.m:])
    assert dense_rate(lin, eps, L12, proj.W) > lam


def test_bad_gain_certificate_fails():
    name, lin, proj, eps = SYSTEMS[3]
    rng = np.random.default_rng(0)
    Lbad = 50.0 * rng.standard_normal((lin.m, proj.r))
    assert dense_rate(lin, eps, Lbad, proj.W) < 0       # truth: not even V' < 0
    chk = lmi.check_extended(lin, proj.W, Lbad, eps, 0.0, 0.0)
    assert not chk.ok
    chk = lmi.check_extended(lin, proj.W, Lbad, eps, 0.0, 0.0, dense_max=0)   # sparse path only
    assert not chk.ok
    # a good gain checked above its true rate fails, just below passes (sparse path only)
    ctrl = design_controller(lin, proj, eps=eps)
    rate = dense_rate(lin, eps, ctrl.L, proj.W)
    assert lmi.check_extended(lin, proj.W, ctrl.L, eps, rate * 0.999, 0.0, dense_max=0).ok
    assert not lmi.check_extended(lin, proj.W, ctrl.L, eps, rate * 1.001, 0.0, dense_max=0).ok


def test_design_max_certificate_and_decay_along_trajectory():
    name, lin, proj, eps = SYSTEMS[0]
    md = lmi.max_decay(lin, proj.W, eps, rtol=1e-9)
    lam = md.open_loop + 0.4 * (md.lower - md.open_loop)
    ctrl = design_controller(lin, proj, eps=eps, decay=lam, margin=1e-4, rtol=1e-9)
    cert = ctrl.certificate
    assert cert.verified and cert.kind.startswith("extended") and cert.lam == pytest.approx(lam)
    assert np.linalg.norm(ctrl.L) > 0
    rate = dense_rate(lin, eps, ctrl.L, proj.W)
    assert rate > lam + cert.margin * (1 - 1e-6)
    # V(t) <= V(0) exp(-lam t) along the exact linear closed loop
    A, B = dense_A_B(lin)
    Acl = A + B @ ctrl.L @ proj.W.T
    P = dense_P(lin, eps)
    dt = 0.05
    E = sla.expm(Acl * dt)
    rng = np.random.default_rng(1)
    for _ in range(3):
        x = rng.standard_normal(2 * lin.n)
        V0 = x @ P @ x
        for k in range(1, 400):
            x = E @ x
            assert x @ P @ x <= V0 * np.exp(-lam * k * dt) * (1 + 1e-9)
    # the unconditioned open loop does not satisfy this rate for every initial state
    assert dense_rate(lin, eps, np.zeros_like(ctrl.L), proj.W) < lam


def test_decay_max_backoff_margin_and_open_loop_report():
    name, lin, proj, eps = SYSTEMS[4]
    ctrl = design_controller(lin, proj, eps=eps, decay="max", objective="min_gain")
    lam_star = ctrl.info["max_decay"]["lower"]
    assert ctrl.decay == pytest.approx(0.9 * lam_star)
    assert ctrl.certificate.margin == pytest.approx(0.025 * lam_star)   # half the design margin
    assert ctrl.info["open_loop_decay"] == pytest.approx(open_loop_decay(lin, eps), rel=1e-6)
    assert dense_rate(lin, eps, ctrl.L, proj.W) > ctrl.decay + ctrl.certificate.margin * 0.999
    assert ctrl.certificate.details["dense_agrees"]


def test_infeasible_decay_raises_with_achievable():
    name, lin, proj, eps = SYSTEMS[1]
    md = lmi.max_decay(lin, proj.W, eps)
    with pytest.raises(LMIInfeasible, match="achievable"):
        design_controller(lin, proj, eps=eps, decay=1.1 * md.upper)
    with pytest.raises(LMIInfeasible, match="no certified gain"):
        design_controller(lin, proj, eps=eps, decay=md.open_loop + 0.5 * (md.lower - md.open_loop),
                          margin=1e-4, objective="min_gain", gain_bound=1e-9)


def test_objectives_nearest_lqr():
    name, lin, proj, eps = SYSTEMS[3]
    lq = lqr_gain(lin, proj)
    c = design_controller(lin, proj, eps=eps, objective="nearest", target=lq.L)
    assert c.certificate.verified
    assert np.linalg.norm(c.L - lq.L) <= np.linalg.norm(lq.L)   # L = 0 is feasible
    assert dense_rate(lin, eps, c.L, proj.W) > c.decay
    cb = design_controller(lin, proj, eps=eps, objective="gain_bound", gain_bound=0.1)
    assert np.linalg.norm(cb.L, 2) <= 0.1 * (1 + 1e-6) and cb.certificate.verified
    c0 = design_controller(lin, proj, eps=eps, objective="min_gain", backoff_from="zero")
    assert np.all(c0.L == 0)       # 0.9 lambda* < mu_1 here: the open loop already certifies
    c1 = design_controller(lin, proj, eps=eps, objective="min_gain")  # backs off from mu_1
    md = c1.info["max_decay"]
    assert c1.certificate.verified and c1.decay > c1.info["open_loop_decay"]
    assert np.linalg.norm(c1.L) > 0 and dense_rate(lin, eps, c1.L, proj.W) > c1.decay
    assert c1.decay < md["lower"]


@pytest.mark.skipif(not HAVE_CVXOPT, reason="the direct 2n x 2n LMI needs CVXOPT to be fast")
def test_full_method_matches_reduced_objective():
    name, lin, proj, eps = SYSTEMS[3]
    lq = lqr_gain(lin, proj)
    # the same convex problem in two formulations; backed off from zero, away from lambda*, where
    # the interior-point SDP of the direct LMI is accurate
    c = design_controller(lin, proj, eps=eps, objective="nearest", target=lq.L, backoff_from="zero")
    cf = design_controller(lin, proj, eps=eps, objective="nearest", target=lq.L, method="full",
                           backoff_from="zero")
    assert cf.certificate.verified
    d_red, d_full = (np.linalg.norm(x.L - lq.L) for x in (c, cf))
    assert d_red == pytest.approx(d_full, rel=0.05)    # same convex problem, two formulations
    assert dense_rate(lin, eps, cf.L, proj.W) > cf.decay
    ce = design_controller(lin, proj, lyapunov="energy", objective="nearest", target=lq.L,
                           method="full")
    cn = design_controller(lin, proj, lyapunov="energy", objective="nearest", target=lq.L)
    assert ce.certificate.verified
    assert np.linalg.norm(ce.L - lq.L) == pytest.approx(np.linalg.norm(cn.L - lq.L), rel=0.05)


def test_lqr_baseline_and_full_order_stability():
    name, lin, proj, eps = SYSTEMS[3]
    lq = lqr_gain(lin, proj, R=1e-2 * np.eye(lin.m))
    Ar, Br = reduced_model(lin, proj)
    # truth: reduced model = W^T A V with dense M^-1; CARE residual; sign convention L = -K
    A, B = dense_A_B(lin)
    np.testing.assert_allclose(Ar, proj.W.T @ A @ proj.V, atol=1e-9 * np.abs(Ar).max())
    np.testing.assert_allclose(Br, proj.W.T @ B, atol=1e-9 * np.abs(Br).max())
    Q = sla.block_diag(proj.Vv.T @ lin.M @ proj.Vv, proj.Vd.T @ lin.K @ proj.Vd)
    X = sla.solve_continuous_are(Ar, Br, Q, 1e-2 * np.eye(lin.m))
    np.testing.assert_allclose(lq.L, -np.linalg.solve(1e-2 * np.eye(lin.m), Br.T @ X))
    assert lq.certificate.kind == "none" and not lq.certificate.verified
    w = np.linalg.eigvals(A + B @ lq.L @ proj.W.T)
    assert lq.certificate.details["full_order_stable"] == bool(w.real.max() < 0)
    assert lq.certificate.details["spectral_abscissa"] == pytest.approx(w.real.max(), rel=1e-6)
    # the sparse (Cayley + Woodbury) path: its eigenvalues are true ones, led by the rightmost
    # (for a stable, lightly damped loop the Cayley eigenvalues cluster at the unit circle and
    # ARPACK may converge to none: "unknown", never "unstable")
    st = closed_loop_stability(lin, lq.L, proj.W, dense_max=0, k=6, maxiter=3000)
    assert st["stable"] in (True, None)
    for lam in st["eigs"]:
        assert np.min(np.abs(w - lam)) <= 1e-6 * max(abs(lam), 1.0)
    if len(st["eigs"]):
        assert st["spectral_abscissa"] <= w.real.max() + 1e-9
    # a destabilising gain is flagged by both paths
    Lbad = lq.L.copy()
    Lbad[:, : proj.r_v] *= -30.0
    wb = np.linalg.eigvals(A + B @ Lbad @ proj.W.T)
    assert wb.real.max() > 0
    sb = closed_loop_stability(lin, Lbad, proj.W, dense_max=0, k=6)
    assert not sb["stable"] and sb["spectral_abscissa"] == pytest.approx(wb.real.max(), rel=1e-6)
    assert not closed_loop_stability(lin, Lbad, proj.W)["stable"]


def test_energy_design_added_damping_only():
    name, lin, proj, eps = SYSTEMS[3]
    lq = lqr_gain(lin, proj)
    for objective, kw in (("min_gain", {}), ("nearest", dict(target=lq.L)),
                          ("gain_bound", dict(gain_bound=0.5))):
        c = design_controller(lin, proj, lyapunov="energy", objective=objective, **kw)
        cert = c.certificate
        assert cert.verified and cert.lam == 0.0 and "LaSalle" in cert.details["statement"]
        assert "No decay rate" in cert.details["statement"]
        assert np.all(c.L_d == 0)
        Dd, Ht = lin.D.toarray(), lin.H.T.toarray()
        Xd = 2 * Dd - (Ht @ c.L_v @ proj.Wv.T + proj.Wv @ c.L_v.T @ Ht.T)
        theta = sla.eigh(0.5 * (Xd + Xd.T), 2 * Dd, eigvals_only=True)[0]
        assert theta >= 2 * cert.margin * (1 - 1e-6)      # the design margin theta
    assert np.linalg.norm(c.L_v, 2) <= 0.5 * (1 + 1e-6)
    with pytest.raises(LMIInfeasible, match="no decay rate"):
        design_controller(lin, proj, lyapunov="energy", decay=0.01)
    cn = design_controller(lin, proj, lyapunov="energy", objective="nearest", target=lq.L)
    # energy is non-increasing along the closed loop (dense expm)
    A, B = dense_A_B(lin)
    E = sla.expm((A + B @ cn.L @ proj.W.T) * 0.1)
    P = dense_P(lin, 0)
    x = np.random.default_rng(2).standard_normal(2 * lin.n)
    V = [x @ P @ x]
    for _ in range(200):
        x = E @ x
        V.append(x @ P @ x)
    assert np.all(np.diff(V) <= 1e-12 * V[0])


def test_choose_eps_beats_grid_and_is_reported():
    name, lin, proj, _ = SYSTEMS[3]
    ch = choose_eps(lin, eps_range=(1e-3, 10.0), n_grid=9)
    for e, rate in ch.evaluated:
        if rate is not None:
            assert ch.rate >= rate * (1 - 1e-5)
    P_ok = np.linalg.eigvalsh(dense_P(lin, ch.eps)).min() > 0
    assert P_ok
    mu = sla.eigh(-lmi.sym_PA(lin, ch.eps).toarray(), dense_P(lin, ch.eps), eigvals_only=True)[0]
    assert ch.rate == pytest.approx(mu, rel=1e-5)
    c = design_controller(lin, proj, eps="choose")     # the paper's search, reported
    assert "eps_choice" in c.info and c.eps == pytest.approx(c.info["eps_choice"]["eps"])


def test_save_load_and_tensions(tmp_path):
    name, lin, proj, eps = SYSTEMS[3]
    lq = lqr_gain(lin, proj)
    c = design_controller(lin, proj, eps=eps, objective="nearest", target=lq.L)
    c.u0 = np.arange(lin.m, dtype=float)
    p = tmp_path / "ctrl.npz"
    c.save(p)
    raw = Controller.load(p)            # without a model: the same statement, marked unchecked
    same = lambda a, b: all(getattr(a, k) == getattr(b, k) for k in ("kind", "lam", "margin", "dt", "lyapunov"))
    assert same(raw.certificate, c.certificate) and not raw.certificate.verified
    assert "unchecked" in raw.certificate.details
    c2 = Controller.load(p, lin)        # re-checked on the model
    np.testing.assert_array_equal(c2.L, c.L)
    np.testing.assert_array_equal(c2.W, proj.W)
    assert same(c2.certificate, c.certificate) and c2.certificate.verified == c.certificate.verified
    assert c2.decay == c.decay and c2.eps == c.eps
    rng = np.random.default_rng(5)
    v, d = rng.standard_normal(lin.n), rng.standard_normal(lin.n)
    u = c2.tensions(v, d)
    np.testing.assert_allclose(u, c.u0 + c.L @ (proj.W.T @ np.concatenate([v, d])))
    U = c2.tensions(np.stack([v, 2 * v]), np.stack([d, 2 * d]))
    np.testing.assert_allclose(U[1] - c.u0, 2 * (u - c.u0))


def test_rank_deficient_N_is_reported():
    name, lin, proj, eps = SYSTEMS[3]
    Wv = np.column_stack([proj.Wv[:, 0], proj.Wv[:, 0]])
    bad = make_proj(Wv, proj.Vd)
    with pytest.raises(ValueError, match="rank deficient"):
        lmi.reduced_test(lin, bad.W, eps, 0.0)


def test_design_beyond_open_loop_rate_sparse_certificate():
    """2n = 400, m = 8: the design point lies above mu_1 (Phi indefinite), so min_gain needs a
    nonzero gain; the sparse certificate alone (no dense cross-check) must verify it."""
    lin = spring_chain(200, m=8, alpha=0.2, beta=0.01, seed=200)
    proj = pod_like_basis(lin, 3, 3, seed=200)
    eps = 0.05
    ctrl = design_controller(lin, proj, eps=eps, objective="min_gain")
    mu1 = ctrl.info["open_loop_decay"]
    lam_star = ctrl.info["max_decay"]["lower"]
    assert ctrl.decay + 0.05 * lam_star > mu1           # designed beyond the open loop
    assert np.linalg.norm(ctrl.L) > 0 and ctrl.certificate.verified
    cert_margin = ctrl.certificate.margin
    chk = lmi.check_extended(lin, proj.W, ctrl.L, eps, ctrl.decay, cert_margin, dense_max=0)
    assert chk.ok and chk.details["lift"]
    assert dense_rate(lin, eps, ctrl.L, proj.W) > ctrl.decay + cert_margin
    # and just above the gain's true rate the sparse check refuses
    rate = dense_rate(lin, eps, ctrl.L, proj.W)
    assert not lmi.check_extended(lin, proj.W, ctrl.L, eps, rate * 1.0005, 0.0, dense_max=0).ok
    assert lmi.check_extended(lin, proj.W, ctrl.L, eps, rate * 0.9995, 0.0, dense_max=0).ok


@pytest.mark.parametrize("lift", [None, True, False])
def test_pd_minus_feedback_without_feedback_decides_a0_itself(lift):
    """With L = 0 the test is the definiteness of A0 alone, whatever the lift: an A0 with one
    negative direction that G G^T (the lift) would cover is still not positive definite."""
    from warpsoft.control.lmi import pd_minus_feedback

    n = 30
    d = np.linspace(1.0, 3.0, n)
    d[7] = -0.5
    A0 = sp.diags(d).tocsc()
    G = sp.csc_matrix(np.eye(n)[:, [7]] * 2.0)  # G G^T adds 4 on the negative direction
    F = np.eye(n)[:, :2]
    L = np.zeros((1, 2))
    ok, _ = pd_minus_feedback(A0, G, F, L, lift=lift)
    assert not ok
    d[7] = 0.5
    ok, _ = pd_minus_feedback(sp.diags(d).tocsc(), G, F, L, lift=lift)
    assert ok


def test_deepen_gain_restores_depth_without_breaking_the_gain_bound():
    """The SDP safeguard (lmi.deepen_gain) on a 1 x 1 certified set S + J(L) <= -depth, S = [[-1, s],
    [s, -1]]: depth(L) = 1 - |s + L| exactly, the deepest point L = -s. A shallow L moves towards
    -s just far enough; with a gain bound that -s breaks, the move stops inside the bound or,
    when no move is both deep enough and bounded, fails with the bound named."""
    s12 = 0.9
    depth = lambda L: 1.0 - abs(s12 + float(np.asarray(L).ravel()[0]))
    norm = lambda L: abs(float(np.asarray(L).ravel()[0]))
    L0 = np.array([[0.0]])  # depth 0.1
    assert lmi.deepen_gain(L0, np.array([[-s12]]), depth, 0.05)[1] == 0.0  # deep enough already
    L, b = lmi.deepen_gain(L0, np.array([[-s12]]), depth, 0.5)
    assert depth(L) >= 0.5 and b == 0.5 and np.isclose(L[0, 0], -0.45)
    L, b = lmi.deepen_gain(L0, np.array([[-s12]]), depth, 0.5, norm, gain_bound=0.46)
    assert depth(L) >= 0.5 and norm(L) <= 0.46
    with pytest.raises(lmi.LMIInfeasible, match=r"breaks \|\|L\|\|_2 <= 0.2"):
        lmi.deepen_gain(L0, np.array([[-s12]]), depth, 0.5, norm, gain_bound=0.2)
