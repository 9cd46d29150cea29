"""The deflated Lyapunov function (warpsoft.control.deflation, issue 23): its slow modes against a
dense eigen-decomposition of A, its P against a second construction from numpy's eigenvectors, its
certified open-loop rate against the true 2 alpha (dense on the test beam; on the SOFA trunk mesh
from eigenvalues found here by shift-invert at the lowest undamped frequencies), and its checks
against dense closed-loop and step-map truths."""
import math
import os
import sys

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, os.path.dirname(__file__))
from _systems import certified_test_beam, dense_A_B, shared_trunk_robot  # noqa: E402

from warpsoft.control import deflation  # noqa: E402
from warpsoft.control.design import certify, open_loop_certificate, open_loop_decay  # noqa: E402

H_STEP = 0.01


@pytest.fixture(scope="module")
def beam():
    return certified_test_beam()


@pytest.fixture(scope="module")
def beam_member(beam):
    return deflation.deflated_lyapunov(beam[0])


def test_slow_modes_are_the_slowest_eigenvalues_of_A(beam):
    lin, _ = beam
    A, _ = dense_A_B(lin)
    lam = np.linalg.eigvals(A)
    lam = lam[np.argsort(-lam.real)]
    modes = deflation.slow_modes(lin, ratio=3.0, max_dims=6)
    assert modes.eigenvalues[0].real == pytest.approx(lam[0].real, rel=1e-9)
    assert modes.rate == pytest.approx(-2 * lam[0].real, rel=1e-9)
    # an invariant subspace: A Vr = Vr Lambda with Lambda = Vl^T A Vr, and a projector Pi = Vr Vl^T with Pi A = A Pi
    Vr, Vl = modes.Vr, modes.Vl
    np.testing.assert_allclose(Vl.T @ Vr, np.eye(modes.dims), atol=1e-9)
    Pi = Vr @ Vl.T
    np.testing.assert_allclose(Pi @ A, A @ Pi, atol=1e-8 * np.abs(A).max())


def test_deflated_P_is_the_spectral_split_built_from_numpys_eigenvectors(beam, beam_member):
    """Second construction: P = (I - Pi)^T P_b (I - Pi) + beta Vl Vl^T with Pi from scipy's left and
    right eigenvectors of the dense A; and sym(P A) from that A."""
    lin, _ = beam
    ly = beam_member
    A, _ = dense_A_B(lin)
    w, VL, VR = sla.eig(A, left=True, right=True)
    idx = [int(np.argmin(np.abs(w - e))) for e in ly.modes.eigenvalues]
    Vr = np.column_stack([v for i in idx for v in ((VR[:, i].real, VR[:, i].imag) if w[i].imag else (VR[:, i].real,))])
    Vl = np.column_stack([v for i in idx for v in ((VL[:, i].real, VL[:, i].imag) if w[i].imag else (VL[:, i].real,))])
    Vl = Vl @ np.linalg.inv(Vr.T @ Vl)
    Pi = Vr @ Vl.T
    np.testing.assert_allclose(Pi, ly.modes.Vr @ ly.modes.Vl.T, atol=1e-7 * np.abs(Pi).max())
    I = np.eye(A.shape[0])
    Pb = ly.base.P(lin).toarray()
    # the balanced Vl differs from numpy's by a scale per eigenvalue: take the library's for the weight
    Vl_lib = ly.modes.Vl
    P2 = (I - Pi).T @ Pb @ (I - Pi) + ly.beta * Vl_lib @ Vl_lib.T
    P = ly.P_dense(lin)
    np.testing.assert_allclose(P, P2, atol=1e-8 * np.abs(P).max())
    N, C, AtN, _ = ly.lowrank(lin)
    np.testing.assert_allclose(AtN, A.T @ N, atol=1e-8 * np.abs(A.T @ N).max())


def test_deflated_open_loop_rate_reaches_the_true_rate_on_the_beam(beam, beam_member):
    lin, _ = beam
    A, _ = dense_A_B(lin)
    two_alpha = 2.0 * -np.linalg.eigvals(A).real.max()
    rate, chk = deflation.deflated_open_loop_decay(lin, beam_member)
    assert chk.ok and 0.99 * two_alpha <= rate <= two_alpha * (1 + 1e-9)
    # the dense pencil of the deflated P: its rate is 2 alpha itself
    P = beam_member.P_dense(lin)
    X = A.T @ P + P @ A
    mu = sla.eigh(-0.5 * (X + X.T), P, eigvals_only=True, subset_by_index=[0, 0])[0]
    assert mu == pytest.approx(two_alpha, rel=1e-6)
    assert open_loop_decay(lin) == pytest.approx(rate, rel=1e-12)            # the default family


def test_deflated_check_agrees_with_the_dense_closed_loop(beam, beam_member):
    """With a feedback L: granted below the closed loop's true rate of V, refused above it."""
    lin, proj = beam
    W = proj.W
    m, r = lin.m, W.shape[1]
    A, B = dense_A_B(lin)
    P = beam_member.P_dense(lin)
    L = 1e-3 * np.random.default_rng(3).standard_normal((m, r))
    Acl = A + B @ L @ W.T
    X = Acl.T @ P + P @ Acl
    truth = sla.eigh(-0.5 * (X + X.T), P, eigvals_only=True, subset_by_index=[0, 0])[0]
    assert truth > 0
    assert certify(lin, proj, L, beam_member, decay=0.98 * truth).verified
    assert not certify(lin, proj, L, beam_member, decay=1.02 * truth).verified
    unstable = []
    for g in (1e4, 1e5, 1e6, -1e4, -1e5, -1e6):       # strong position feedback of either sign
        bad = np.zeros((m, r))
        bad[:, proj.Vv.shape[1]:] = g
        if np.linalg.eigvals(A + B @ bad @ W.T).real.max() > 0:
            unstable.append(bad)
    assert unstable
    bad = unstable[0]
    assert not certify(lin, proj, bad, beam_member, decay=0.0).verified


def test_deflated_sampled_open_loop_against_the_step_map(beam, beam_member):
    lin, proj = beam
    cert = open_loop_certificate(lin, proj, lyapunov=beam_member, dt=H_STEP)
    assert cert.verified and cert.dt == H_STEP
    A, _ = dense_A_B(lin)
    T = np.linalg.inv(np.eye(A.shape[0]) - H_STEP * A)          # the implicit-Euler step, u = 0
    P = beam_member.P_dense(lin)
    g = sla.eigh(T.T @ P @ T, P, eigvals_only=True)[-1]
    assert g <= math.exp(-cert.rate * H_STEP)
    # a gain on the sampled loop is not what the deflated V is for: refused with the reason
    c = certify(lin, proj, np.ones((lin.m, proj.W.shape[1])), beam_member, decay=0.0, dt=H_STEP)
    assert not c.verified and "sampled open loop" in c.details["reason"]


def test_deflation_refuses_an_unstable_open_loop(beam):
    lin, _ = beam

    class Unstable:                                   # negative damping: the slow modes grow
        M, K, H = lin.M, lin.K, lin.H
        D = -lin.D
    with pytest.raises(Exception, match="not asymptotically stable"):
        deflation.slow_modes(Unstable)


def _true_two_alpha_sparse(lin, k_modes=6):
    """2 alpha of the SOFA mesh's linear model, found here: the eigenvalues of the quadratic
    eigenproblem (lambda^2 M + lambda D + K) phi = 0 nearest i omega_j for the k lowest undamped
    frequencies omega_j, by shift-invert Arnoldi on the companion pencil (dense eig would take minutes)."""
    M, K, D = (sp.csc_matrix(x) for x in (lin.M, lin.K, lin.D))
    n = M.shape[0]
    w2 = spla.eigsh(K, k=k_modes, M=M, sigma=0.0, which="LM", return_eigenvectors=False)
    found = []
    Aop = sp.bmat([[-D, -K], [sp.identity(n), None]]).tocsc().astype(complex)
    E = sp.bmat([[M, None], [None, sp.identity(n)]]).tocsc().astype(complex)
    for om in np.sqrt(np.sort(w2)):
        sigma = 1j * om
        lu = spla.splu((Aop - sigma * E).tocsc())
        op = spla.LinearOperator(Aop.shape, matvec=lambda x: lu.solve(E @ x), dtype=complex)
        nu = spla.eigs(op, k=2, which="LM", return_eigenvectors=False)
        found += list(sigma + 1.0 / nu)
    return 2.0 * -max(z.real for z in found)


@pytest.mark.slow
def test_deflated_open_loop_rate_on_the_sofa_trunk_mesh():
    lin = shared_trunk_robot().linearize()            # uniform mass, 3738 states
    two_alpha = _true_two_alpha_sparse(lin)
    rate = open_loop_decay(lin)
    assert 0.9 * two_alpha <= rate <= two_alpha * (1 + 1e-9)
    # the P_c+ family alone stays below 0.8 of it on this mesh (its single c serves both slow modes badly)
    assert open_loop_decay(lin, family="P_c+") < 0.8 * two_alpha
