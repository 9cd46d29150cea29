"""Robust certificates over a box of material parameters (issue 27), against independent truths:
the vertex models against beams assembled from scratch with the scaled material, and the
certificates against dense eigenvalues of A_cl (built from M^-1) at the vertices and inside the box."""
import math
import os
import sys

import numpy as np
import pytest
import scipy.linalg as sla

sys.path.insert(0, os.path.dirname(__file__))
from _systems import dense_A_B, pod_like_basis, tet_beam  # noqa: E402

from warpsoft.control.lyapunov import Lyapunov  # noqa: E402
from warpsoft.control.robust import ParameterBox, certify_robust, robust_design, scaled_model  # noqa: E402
from warpsoft.errors import ModelError  # noqa: E402

E0, RHO0, A0, B0 = 200e3, 1070.0, 0.2, 0.02
BOX = ParameterBox.relative(young=0.2, density=0.1, rayleigh_mass=0.5, rayleigh_stiffness=0.5)
H_STEP = 0.01


def beam_model(e=1.0, r=1.0, fa=1.0, fb=1.0):
    lin = tet_beam(2, 2, 6, E=E0 * e, rho=RHO0 * r, alpha=A0 * fa, beta=B0 * fb, m=2)
    lin.info = dict(rayleigh_mass=A0 * fa, rayleigh_stiffness=B0 * fb)
    return lin


@pytest.fixture(scope="module")
def nominal():
    lin = beam_model()
    return lin, pod_like_basis(lin, 3, 3)


def dense_rate_of_V(lin, L, W, P):
    """The exact continuous rate of V = x^T P x along A_cl: min eig of (-(A_cl^T P + P A_cl), P)."""
    A, B = dense_A_B(lin)
    Acl = A + B @ L @ W.T
    X = Acl.T @ P + P @ Acl
    return float(sla.eigh(-0.5 * (X + X.T), P, eigvals_only=True)[0])


def spectral_abscissa(lin, L, W):
    A, B = dense_A_B(lin)
    return float(np.linalg.eigvals(A + B @ L @ W.T).real.max())


def test_vertex_models_are_the_beams_built_with_the_scaled_material(nominal):
    """scaled_model (M = r M0, K = e K0, D = f_a a0 r M0 + f_b e (D0 - a0 M0)) against the beam
    assembled from scratch with E, rho, a, b scaled."""
    lin, _ = nominal
    for f in BOX.sample(3, seed=4) + BOX.vertices()[:2]:
        mdl = scaled_model(lin, f)
        ref = beam_model(f["young"], f["density"], f["rayleigh_mass"], f["rayleigh_stiffness"])
        for k in ("M", "K", "D", "H"):
            a, b = getattr(mdl, k).toarray(), getattr(ref, k).toarray()
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())


def test_the_box_has_its_vertices_and_refuses_bad_bounds():
    assert len(BOX.vertices()) == 16
    assert len(ParameterBox.relative(young=0.2).vertices()) == 2
    assert BOX.contains(dict(young=1.1, density=1.0)) and not BOX.contains(dict(young=1.3))
    with pytest.raises(ModelError, match="lower bound 1.2 is above the upper bound 0.8"):
        ParameterBox(young=(1.2, 0.8))
    with pytest.raises(ModelError, match="non-positive modulus"):
        ParameterBox(young=(0.0, 1.2))
    with pytest.raises(ModelError, match="non-positive modulus"):
        ParameterBox.relative(young=1.5)
    with pytest.raises(ModelError, match="negative damping"):
        ParameterBox(rayleigh_stiffness=(-0.1, 1.0))
    with pytest.raises(ModelError, match="unknown parameter"):
        scaled_model(beam_model(), dict(poisson=1.1))
    lin = beam_model()
    lin.info = {}
    with pytest.raises(ModelError, match="rayleigh=\\(a, b\\)"):
        scaled_model(lin, dict(young=1.1))


@pytest.fixture(scope="module")
def robust(nominal):
    lin, proj = nominal
    return {dt: robust_design(lin, proj, BOX, dt=dt) for dt in (None, H_STEP)}


def test_the_robust_continuous_certificate_holds_inside_the_box(nominal, robust):
    """The vertex argument: the certified rate holds at every vertex and at interior points, by
    dense eigenvalues of (-sym(P(theta) A_cl(theta)), P(theta))."""
    lin, proj = nominal
    ctrl = robust[None]
    cert = ctrl.certificate
    assert cert.verified and cert.kind == "robust extended (37)"
    assert len(cert.details["vertices"]) == 16 and cert.details["failed_vertices"] == []
    ly = Lyapunov(**cert.lyapunov)
    for f in BOX.vertices() + BOX.sample(6, seed=1):
        mdl = scaled_model(lin, f)
        P = ly.P(mdl).toarray()
        assert dense_rate_of_V(mdl, ctrl.L, proj.W, P) >= cert.rate * (1 - 1e-9)
    assert 0 < cert.rate < ctrl.info["max_decay"]["upper"]


def test_the_robust_sampled_certificate_holds_inside_the_box(nominal, robust):
    lin, proj = nominal
    ctrl = robust[H_STEP]
    cert = ctrl.certificate
    assert cert.verified and cert.kind == "robust sampled" and cert.dt == H_STEP
    ly = Lyapunov(**cert.lyapunov)
    W = proj.W
    for f in BOX.vertices()[::3] + BOX.sample(4, seed=2):
        mdl = scaled_model(lin, f)
        A, B = dense_A_B(mdl)
        I = np.eye(A.shape[0])
        X = np.linalg.solve(I - H_STEP * A, I + H_STEP * B @ ctrl.L @ W.T)   # the implicit-Euler step, u held
        P = ly.P(mdl).toarray()
        g = sla.eigh(X.T @ P @ X, P, eigvals_only=True)[-1]
        assert g <= math.exp(-cert.rate * H_STEP)


def test_a_gain_that_destabilises_one_vertex_is_refused_one_that_stabilises_all_is_granted(nominal, robust):
    """Positive velocity feedback (negative damping through the cables): strong enough to make the
    least-damped vertex unstable while the nominal robot stays stable."""
    lin, proj = nominal
    W, rv = proj.W, proj.Vv.shape[1]
    weak = scaled_model(lin, dict(young=0.8, density=1.1, rayleigh_mass=0.5, rayleigh_stiffness=0.5))
    Hv = lin.H.toarray() @ proj.Vv                     # m x r_v: the cables' pull on the velocity modes
    direction = np.zeros((lin.m, W.shape[1]))
    direction[:, :rv] = Hv / np.linalg.norm(Hv)
    # the anti-damping gain where the weakest vertex turns unstable, found by bisection on dense eigenvalues
    lo, hi = 0.0, 1.0
    while spectral_abscissa(weak, hi * direction, W) < 0:
        hi *= 2.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spectral_abscissa(weak, mid * direction, W) < 0 else (lo, mid)
    L_bad = 1.05 * hi * direction
    assert spectral_abscissa(weak, L_bad, W) > 0            # unstable at a vertex of the box
    assert spectral_abscissa(lin, L_bad, W) < 0             # ... and stable at the nominal robot
    ly = Lyapunov(**robust[None].certificate.lyapunov)
    bad = certify_robust(lin, proj, L_bad, BOX, ly, decay=0.0)
    assert not bad.verified
    weak_index = [k for k, v in enumerate(BOX.vertices()) if v == dict(young=0.8, density=1.1, rayleigh_mass=0.5,
                                                                         rayleigh_stiffness=0.5)][0]
    assert weak_index in bad.details["failed_vertices"]
    assert "NOT certified" in bad.details["statement"]
    # the robust design's gain stabilises every vertex (dense) and is granted
    good = robust[None]
    for f in BOX.vertices():
        assert spectral_abscissa(scaled_model(lin, f), good.L, W) < 0
    again = certify_robust(lin, proj, good.L, BOX, ly, decay=good.certificate.lam, margin=good.certificate.margin)
    assert again.verified
