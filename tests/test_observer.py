"""Reduced observer with a full-order certificate of the augmented sampled loop (issue 25 part 2).

Every truth here is dense and built in this file from M, K, D, H and M^-1: the (4n + 2r) LMI matrix
of the augmented condition (its inertia against the exact small reduction), the augmented closed
loop z = (x, xi) from the implicit-Euler step (I - h A) x+ = x + h B u (its spectral radius and the
rate of V along it), the reduced discrete model, the Kalman gain by the Riccati recursion, and the
reduced model's eigenvectors (for the unobservable sensors)."""
import copy
import dataclasses
import math
import os
import sys
import types

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

sys.path.insert(0, os.path.dirname(__file__))
from _systems import dense_A_B, pod_like_basis, tet_beam  # noqa: E402

from warpsoft.control import observer as ob  # noqa: E402
from warpsoft.control.design import design_controller  # noqa: E402
from warpsoft.control.lyapunov import Lyapunov  # noqa: E402
from warpsoft.errors import ModelError, Unobservable  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_blas_thread")     # dense matrices of a few hundred rows

H_STEP = 0.01


# ----------------------------------------------------------------------------------------------
# dense truths
# ----------------------------------------------------------------------------------------------
def dense_P(lin, ly):
    """P = s [[M, c M], [c M, (1 + z_k) K + c D + z_m M]] from its definition."""
    M, K, D = (a.toarray() for a in (lin.M, lin.K, lin.D))
    return ly.scale * np.block([[M, ly.c * M], [ly.c * M, (1 + ly.z_k) * K + ly.c * D + ly.z_m * M]])


def dense_reduced(lin, V, W, h):
    """A_d = (I - h W^T A V)^-1, B_d = h (I - h W^T A V)^-1 W^T B, with A, B from M^-1."""
    A, B = dense_A_B(lin)
    T = np.eye(V.shape[1]) - h * W.T @ A @ V
    return np.linalg.inv(T), h * np.linalg.solve(T, W.T @ B)


def dense_loop(lin, ofb, C, h):
    """z_{k+1} = A_z z_k, z = (x, xi): (I - h A) x+ = x + h B L xi, xi+ = A_d xi + B_d L xi + G (C x - C_r xi)."""
    A, B = dense_A_B(lin)
    T = np.eye(A.shape[0]) - h * A
    top = np.linalg.solve(T, np.hstack([np.eye(A.shape[0]), h * B @ ofb.L]))
    bottom = np.hstack([ofb.G @ C, ofb.A_d + ofb.B_d @ ofb.L - ofb.G @ ofb.C_r])
    return np.vstack([top, bottom])


def spectral_radius(A):
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def dense_V_rate(lin, ofb, C, h, Q):
    """The rate of V(x, e) = x^T P x + e^T Q e along the dense loop: -ln(max gen. eig of (A_z^T P_z A_z, P_z)) / h."""
    P = dense_P(lin, Lyapunov(**ofb.lyapunov))
    W = ofb.W
    Pz = np.block([[P + W @ Q @ W.T, -W @ Q], [-Q @ W.T, Q]])
    Az = dense_loop(lin, ofb, C, h)
    g = sla.eigh(Az.T @ Pz @ Az, Pz, eigvals_only=True)[-1]
    return -math.log(g) / h


def dense_lmi(lin, ly, L, W, C, A_d, B_d, C_r, Q, Y, Z, lam, h):
    """The (4n + 2r) LMI matrix [[Psi_aug - N^T Q N, (Q N_Z)^T], [Q N_Z, -Q]], rows (x, e, w, s), with the
    error equation on the step's pairs Q N_Z = Q N + Z W^T [-J, -h B L, T]."""
    A, B = dense_A_B(lin)
    P = dense_P(lin, ly)
    n2, r = W.shape
    rho2 = math.exp(-lam * h)
    J = np.eye(n2) + h * B @ L @ W.T
    PBL = P @ B @ L
    F0 = A_d + B_d @ L
    QF = Q @ F0 - Y @ C_r
    T = np.eye(n2) - h * A
    QN = np.hstack([Y @ C + QF @ W.T, QF, -Q @ W.T]) + Z @ W.T @ np.hstack([-J, -h * B @ L, T])
    Z = np.zeros
    psi = np.block([[-rho2 * P, Z((n2, r)), J.T @ P],
                    [Z((r, n2)), -rho2 * Q, h * PBL.T],
                    [P @ J, h * PBL, -P + h * (A.T @ P + P @ A)]])
    X = np.block([[psi, QN.T], [QN, -Q]])
    return 0.5 * (X + X.T)


def positive_count(X):
    """Number of positive eigenvalues (inertia is invariant under the unit-diagonal congruence)."""
    s = 1.0 / np.sqrt(np.abs(np.diag(X)))
    w = np.linalg.eigvalsh(s[:, None] * X * s[None, :])
    return int(np.sum(w > 0)), float(np.min(np.abs(w)))


# ----------------------------------------------------------------------------------------------
# fixtures: the small beam of tests/test_certified.py, its sampled state feedback, tip sensors
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def beam():
    lin = tet_beam(3, 3, 7, E=200e3, alpha=0.2, beta=0.02, m=2)
    return lin, pod_like_basis(lin, 3, 3)


@pytest.fixture(scope="module")
def ctrl(beam):
    lin, proj = beam
    return design_controller(lin, proj, dt=H_STEP)


@pytest.fixture(scope="module")
def C_tip(beam):
    """The displacements (x, y, z) of the node at the centre of the free end: p = 3 rows over (v, d)."""
    lin, _ = beam
    pts, n = lin.points, lin.n
    tip = np.flatnonzero(np.isclose(pts[:, 2], pts[:, 2].max()))
    j = tip[np.argmin(np.linalg.norm(pts[tip, :2] - pts[tip, :2].mean(axis=0), axis=1))]
    C = np.zeros((3, 2 * n))
    C[np.arange(3), n + 3 * j + np.arange(3)] = 1.0
    return C


@pytest.fixture(scope="module")
def sensed(beam, C_tip):
    """The beam's model as a robot with a tip marker linearises it: lin.C, y0, output names, signature."""
    lin, _ = beam
    out = types.SimpleNamespace(**vars(lin))
    out.C = sp.csr_matrix(C_tip)
    out.y0 = np.array([0.015, 0.015, 0.2])
    out.output_names = ["tip.x", "tip.y", "tip.z"]
    out.info = dict(sensor_signature="0123456789abcdef")
    return out


@pytest.fixture(scope="module")
def ofb(beam, sensed, ctrl):
    _, proj = beam
    return ob.design_observer(sensed, proj, ctrl)           # C = lin.C


def condition(lin, ctrl, ofb, C):
    return ob.AugmentedCondition(lin, Lyapunov(**ctrl.certificate.lyapunov), H_STEP, ctrl.W, ctrl.L, C,
                                 ofb.A_d, ofb.B_d, ofb.C_r)


# ----------------------------------------------------------------------------------------------
def test_the_small_reduction_has_the_inertia_of_the_dense_augmented_lmi(beam, ctrl, ofb, C_tip):
    """(1) #positive eigenvalues of the dense (4n + 2r) matrix = those of D - Theta^T R Theta
    (Haynsworth, Psi(L) < 0), for the designed (Q, Y), perturbations of it and random ones."""
    lin, _ = beam
    cond = condition(lin, ctrl, ofb, C_tip)
    lam = ofb.certificate.rate
    red = cond.reduce(lam)
    assert red.ok
    n2, r = ctrl.W.shape
    ly = Lyapunov(**ctrl.certificate.lyapunov)
    Q0, Y0, Z0 = ofb.Q, ofb.Q @ ofb.G, ofb.Z
    # the (x, w) block alone is the state feedback's Psi(L): negative definite at this rate
    X0 = dense_lmi(lin, ly, ctrl.L, ctrl.W, C_tip, ofb.A_d, ofb.B_d, ofb.C_r, Q0, Y0, Z0, lam, H_STEP)
    xw = np.r_[0:n2, n2 + r:2 * n2 + r]
    assert positive_count(X0[np.ix_(xw, xw)])[0] == 0
    rng = np.random.default_rng(3)
    cases = [(Q0, Y0, Z0), (Q0, Y0, np.zeros_like(Z0))]
    for s in (1e-3, 3e-2, 0.3, 1.0, 3.0):
        E = rng.standard_normal((r, r))
        cases.append((Q0 + s * np.abs(Q0).max() * (E + E.T) / 2,
                      Y0 + s * np.abs(Y0).max() * rng.standard_normal(Y0.shape),
                      Z0 + s * np.abs(Z0).max() * rng.standard_normal(Z0.shape)))
    for _ in range(3):
        E = rng.standard_normal((r, r))
        cases.append((E @ E.T, 10.0 * rng.standard_normal(Y0.shape), rng.standard_normal(Z0.shape)))
    counts = []
    for Q, Y, Z in cases:
        dense_pos, gap = positive_count(dense_lmi(lin, ly, ctrl.L, ctrl.W, C_tip, ofb.A_d, ofb.B_d, ofb.C_r, Q, Y, Z,
                                                  lam, H_STEP))
        assert gap > 1e-10                      # no eigenvalue at the rounding level: the count is decided
        S = cond.small_matrix(red, Q, Y, Z)
        small_pos = int(np.sum(np.linalg.eigvalsh(S) > 0))
        assert dense_pos == small_pos
        counts.append(small_pos)
    assert counts[0] == 0                       # the designed point is inside
    assert max(counts) > 0 and len(set(counts)) >= 3   # and the cases cross the boundary in several ways


def test_a_designed_observer_is_certified_and_the_dense_augmented_loop_agrees(beam, ctrl, ofb, C_tip):
    """(2) certified; the dense loop from M, K, D, H has spectral radius < 1 and V decreases at least at
    the certified rate, which is below the state feedback's."""
    lin, proj = beam
    cert = ofb.certificate
    assert cert.verified and cert.kind == "output feedback (sampled)" and cert.dt == H_STEP
    assert 0 < cert.rate < ctrl.certificate.rate
    assert "e^T Q e" in cert.details["statement"] and np.allclose(cert.details["Q"], ofb.Q)
    # the sensors it was designed for are recorded, with their operating readings
    assert ofb.output_names == ["tip.x", "tip.y", "tip.z"] and ofb.sensor_signature == "0123456789abcdef"
    np.testing.assert_array_equal(ofb.y0, [0.015, 0.015, 0.2])
    V, W = proj.V, proj.W
    A_d, B_d = dense_reduced(lin, V, W, H_STEP)
    np.testing.assert_allclose(ofb.A_d, A_d, rtol=1e-9, atol=1e-9 * np.abs(A_d).max())
    np.testing.assert_allclose(ofb.B_d, B_d, rtol=1e-9, atol=1e-9 * np.abs(B_d).max())
    np.testing.assert_allclose(ofb.C_r, C_tip @ V, rtol=1e-12)
    assert np.max(np.abs(np.linalg.eigvals(A_d))) > 1    # the POD-like reduced model is unstable: G must correct it
    Az = dense_loop(lin, ofb, C_tip, H_STEP)
    assert spectral_radius(Az) < 1.0
    assert dense_V_rate(lin, ofb, C_tip, H_STEP, ofb.Q) >= cert.rate
    assert cert.details["dense_spectral_radius"] == pytest.approx(spectral_radius(Az), rel=1e-9)
    # the object's run-time equations are the certified loop: the dense plant step driven by
    # ofb.tensions and ofb.update from the readings reproduces A_z^k z_0
    A, B = dense_A_B(lin)
    T = np.eye(A.shape[0]) - H_STEP * A
    x = np.random.default_rng(0).standard_normal(A.shape[0]) * 1e-3
    xi = ofb.initial_estimate(x) + 1e-4
    z = np.concatenate([x, xi])
    for _ in range(20):
        u = ofb.tensions(xi) - ofb.u0
        y = ofb.y0 + C_tip @ x
        x, xi = np.linalg.solve(T, x + H_STEP * B @ u), ofb.update(xi, y)
        z = Az @ z
    np.testing.assert_allclose(np.concatenate([x, xi]), z, rtol=1e-8, atol=1e-12 * np.abs(z).max())


def test_the_min_gain_objective_gives_a_smaller_gain_at_the_same_certified_rate(beam, sensed, ctrl, ofb, C_tip):
    """objective='min_gain' (the smallest ||G||_F at the deepest point's Q, Z): a smaller gain, certified at
    the same rate, and its dense augmented loop is stable with V decreasing at least at that rate."""
    lin, proj = beam
    small = ob.design_observer(sensed, proj, ctrl, objective="min_gain")
    assert small.certificate.verified and small.certificate.rate == pytest.approx(ofb.certificate.rate, rel=1e-12)
    assert np.linalg.norm(small.G) < 0.8 * np.linalg.norm(ofb.G)
    assert spectral_radius(dense_loop(lin, small, C_tip, H_STEP)) < 1.0
    assert dense_V_rate(lin, small, C_tip, H_STEP, small.Q) >= small.certificate.rate


def test_an_observer_whose_augmented_loop_is_unstable_is_refused_and_a_stable_one_accepted(beam, ofb, C_tip):
    """(3) a large gain of the wrong sign: dense spectral radius > 1, refused (with the designed Q and
    with Q searched); a nearby stable gain: accepted with a searched Q."""
    lin, proj = beam
    bad = dataclasses.replace(ofb, G=-20.0 * ofb.G, certificate=None)
    assert spectral_radius(dense_loop(lin, bad, C_tip, H_STEP)) > 1.0
    c1 = ob.certify_output_feedback(lin, proj, bad, decay=0.0, margin=0.0, C=C_tip)
    assert not c1.verified and c1.details["dense_spectral_radius"] > 1.0
    c2 = ob.certify_output_feedback(lin, proj, dataclasses.replace(bad, Q=None), decay=0.0, margin=0.0, C=C_tip)
    assert not c2.verified and "no error weight Q" in c2.details["reason"]
    good = dataclasses.replace(ofb, G=0.9 * ofb.G, Q=None, certificate=None)
    assert spectral_radius(dense_loop(lin, good, C_tip, H_STEP)) < 1.0
    c3 = ob.certify_output_feedback(lin, proj, good, decay=0.5 * ofb.certificate.rate, margin=0.0, C=C_tip)
    assert c3.verified and c3.details["Q_found_by_sdp"]
    assert dense_V_rate(lin, good, C_tip, H_STEP, np.array(c3.details["Q"])) >= c3.rate
    # the designed observer's certificate re-checks, and fails above the state feedback's rate
    assert ob.certify_output_feedback(lin, proj, ofb, C=C_tip).verified
    over = ob.certify_output_feedback(lin, proj, ofb, decay=1.05 * ob_rate_top(ofb), margin=0.0, C=C_tip)
    assert not over.verified


def ob_rate_top(ofb):
    return ofb.info["state_feedback_rate"]


def riccati_gain(A, C, Wn, Rn, steps=4000):
    """The predictor Kalman gain by iterating the Riccati recursion to its fixed point."""
    S = np.eye(A.shape[0])
    for _ in range(steps):
        G = A @ S @ C.T @ np.linalg.inv(C @ S @ C.T + Rn)
        S = A @ S @ A.T - G @ C @ S @ A.T + Wn
        S = 0.5 * (S + S.T)
    return A @ S @ C.T @ np.linalg.inv(C @ S @ C.T + Rn)


@pytest.mark.parametrize("noise", [(1e-6, 1e-8), (1e-2, 1e-8)])
def test_the_kalman_baseline_is_checked_certified_or_refused(beam, ctrl, C_tip, noise):
    """(4) the steady-state Kalman gain of the reduced model (checked against the Riccati recursion); its
    full-order loop is certified (then the dense loop is stable and V decreases at the rate) or refused
    with a reason (always when the dense loop is unstable)."""
    lin, proj = beam
    k = ob.kalman_observer(lin, proj, ctrl, C_tip, process_noise=noise[0], measurement_noise=noise[1])
    G = riccati_gain(k.A_d, k.C_r, noise[0] * np.eye(k.r), noise[1] * np.eye(k.p))
    np.testing.assert_allclose(k.G, G, rtol=1e-6, atol=1e-8 * np.abs(G).max())
    rad = spectral_radius(dense_loop(lin, k, C_tip, H_STEP))
    cert = k.certificate
    assert k.kind == "kalman" and cert.dt == H_STEP
    if cert.verified:
        assert rad < 1.0 and 0 < cert.rate < ctrl.certificate.rate
        assert dense_V_rate(lin, k, C_tip, H_STEP, k.Q) >= cert.rate
    else:
        assert cert.details["reason"] and cert.details["dense_spectral_radius"] == pytest.approx(rad, rel=1e-9)
    if rad >= 1.0:
        assert not cert.verified
    # the record of this run: the low-noise baseline is certified, the high-process-noise one refused
    assert cert.verified == (noise[0] < 1e-3)


def test_sensors_that_miss_reduced_modes_are_refused_naming_the_modes(beam, ctrl):
    """(5) C = 0, a C that sees only what the basis leaves out, and a C blind to one reduced mode."""
    lin, proj = beam
    V, W = proj.V, proj.W
    A_d, _ = dense_reduced(lin, V, W, H_STEP)
    mus, X = np.linalg.eig(A_d)
    with pytest.raises(Unobservable, match="do not see") as e:
        ob.design_observer(lin, proj, ctrl, C=np.zeros((3, 2 * lin.n)))
    named = [m["eigenvalue"] for m in e.value.modes]
    for mu in mus:                                   # every mode is named (a complex pair once)
        assert min(min(abs(mu - x), abs(mu.conjugate() - x)) for x in named) < 1e-9 * abs(mu)
    rng = np.random.default_rng(5)
    C_out = rng.standard_normal((3, 2 * lin.n)) @ (np.eye(2 * lin.n) - V @ W.T)    # C V = 0
    with pytest.raises(Unobservable):
        ob.kalman_observer(lin, proj, ctrl, C_out, process_noise=1e-6, measurement_noise=1e-8)
    # blind to the real unstable mode only: C_r = C V annihilates its eigenvector
    i = int(np.argmax(np.abs(mus)))
    assert abs(mus[i].imag) < 1e-12
    x = X[:, i].real
    Cr = rng.standard_normal((3, V.shape[1])) @ (np.eye(V.shape[1]) - np.outer(x, x) / (x @ x))
    with pytest.raises(Unobservable) as e:
        ob.design_observer(lin, proj, ctrl, C=Cr @ W.T)
    assert len(e.value.modes) == 1 and abs(e.value.modes[0]["eigenvalue"] - mus[i]) < 1e-9 * abs(mus[i])
    assert f"{mus[i].real:.6g}" in str(e.value)
    s = (1 - 1 / mus[i].real) / H_STEP                # its continuous rate, > 0: the unstable reduced mode
    assert e.value.modes[0]["continuous"].real == pytest.approx(s, rel=1e-9) and s > 0


def test_bad_input_and_mismatched_sampling_or_sensors_are_refused(beam, ctrl, ofb, C_tip):
    """(6) C of the wrong shape, another dt, a continuous state feedback, another projection; and an
    observer run at another dt or on other sensors (check_observer)."""
    lin, proj = beam
    with pytest.raises(ValueError, match="p x 2n"):
        ob.design_observer(lin, proj, ctrl, C=C_tip[:, :lin.n])
    with pytest.raises(ValueError, match="non-finite"):
        ob.design_observer(lin, proj, ctrl, C=np.full_like(C_tip, np.nan))
    with pytest.raises(ModelError, match="dt = 0.01 s"):
        ob.design_observer(lin, proj, ctrl, C=C_tip, dt=0.02)
    cont = copy.deepcopy(ctrl)
    cont.certificate.dt = None
    with pytest.raises(ModelError, match="sampled"):
        ob.design_observer(lin, proj, cont, C=C_tip)
    other = pod_like_basis(lin, 3, 3, seed=7)
    with pytest.raises(ValueError, match="projection"):
        ob.design_observer(lin, other, ctrl, C=C_tip)
    with pytest.raises(ValueError, match="covariance"):
        ob.kalman_observer(lin, proj, ctrl, C_tip, process_noise=np.eye(2), measurement_noise=1e-8)
    # the object refuses other sampling and other sensors
    ob.check_observer(ofb, 0.01, ["tip.x", "tip.y", "tip.z"], "0123456789abcdef")     # the same: accepted
    with pytest.raises(ModelError, match="dt = 0.01 s"):
        ob.check_observer(ofb, 0.005)
    with pytest.raises(ModelError, match="outputs"):
        ob.check_observer(ofb, 0.01, ["tip.x", "tip.y", "mid.z"])
    with pytest.raises(ModelError, match="signature"):
        ob.check_observer(ofb, 0.01, ["tip.x", "tip.y", "tip.z"], "fedcba9876543210")
    # a damaged observer is refused by the check, not raised
    nan = dataclasses.replace(ofb, G=np.full_like(ofb.G, np.nan))
    assert not ob.certify_output_feedback(lin, proj, nan, decay=1.0, C=C_tip).verified
