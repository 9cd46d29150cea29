"""Tests of warpsoft.reduction (eq. 17-23): POD, modal and balanced bases, reduced models."""
import importlib.util
import sys

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from _systems import make_chain
from warpsoft.reduction.projection import Projection, ReducedModel
from warpsoft.errors import ReductionError
from warpsoft.reduction.snapshots import Snapshots
from warpsoft.reduction.reductors import modal, pod, sobt

HAS_PYMOR = importlib.util.find_spec("pymor") is not None
HAS_CONTROL = importlib.util.find_spec("control") is not None


pytestmark = pytest.mark.usefixtures("one_blas_thread")


# ----------------------------------------------------------------------------- synthetic model
def chain(N=12, lumped=False, m=2, seed=0, fixed_first=True):
    """The mass-spring chain of _systems with the tip as output. Node 0 is clamped (unless
    fixed_first=False, which leaves only the tip's y fixed: K is singular, rigid-body modes)."""
    fixed = (((0, 0), (0, 1), (0, 2)) if fixed_first else ()) + (("last", 1),)
    return make_chain(N, lumped, m, seed, fixed=fixed)[0]


T_END, STEPS = 1.0, 500


def step_snapshots(lin, t):
    """Snapshots of the full linear model: a step of each cable and a release from a deformed shape."""
    items = []
    for j in range(lin.m):
        r = lin.step_response(t, input_index=j, return_state=True)
        items.append(Snapshots(r.x[:, :lin.n].T, r.x[:, lin.n:].T, t, f"step{j}"))
    d0 = np.linalg.solve(lin.K.toarray(), lin.H.T @ np.ones(lin.m))
    r = lin.simulate(t, 0.0, np.r_[np.zeros(lin.n), d0], return_state=True)
    items.append(Snapshots(r.x[:, :lin.n].T, r.x[:, lin.n:].T, t, "release"))
    return Snapshots.concatenate(items)


@pytest.fixture(scope="module")
def model():
    lin = chain()
    t = np.linspace(0.0, T_END, STEPS + 1)
    snaps = step_snapshots(lin, t)
    ref = lin.step_response(t, input_index=0)  # the cable step to reproduce (trapezoid)
    return lin, t, snaps, ref


def rel_err(rom, t, ref, input_index=0):
    y = rom.step_response(t, input_index=input_index, method="trapezoid").y
    return np.linalg.norm(y - ref.y) / np.linalg.norm(ref.y)


def span_angle(A, B):
    return float(np.max(sla.subspace_angles(A, B)))


# ----------------------------------------------------------------------------- POD
def test_pod_euclidean_bases_orthonormal_and_biorthogonal(model):
    lin, _, snaps, _ = model
    proj = pod(snaps, r_v=4, r_d=3)
    n = lin.n
    assert (proj.r_v, proj.r_d, proj.r, proj.n) == (4, 3, 7, n)
    np.testing.assert_allclose(proj.Vv.T @ proj.Vv, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(proj.Vd.T @ proj.Vd, np.eye(3), atol=1e-12)
    assert proj.W.shape == proj.V.shape == (2 * n, 7)
    np.testing.assert_allclose(proj.W.T @ proj.V, np.eye(7), atol=1e-12)
    # eq. (23): block structure
    assert np.all(proj.V[:n, 4:] == 0) and np.all(proj.V[n:, :4] == 0)
    assert np.all(proj.W[:n, 4:] == 0) and np.all(proj.W[n:, :4] == 0)
    np.testing.assert_array_equal(proj.Wv, proj.Vv)
    assert proj.orthonormality_error() < 1e-12 and proj.biorthogonality_error() < 1e-12
    # singular values, descending, and the captured energy at the kept ranks
    sv, sd = proj.singular_values_v, proj.singular_values_d
    assert np.all(np.diff(sv) <= 1e-12 * sv[0]) and np.all(np.diff(sd) <= 1e-12 * sd[0])
    Ev, Ed = proj.captured_energy()
    np.testing.assert_allclose(Ev, np.sum(sv[:4] ** 2) / np.sum(snaps.velocities**2), rtol=1e-10)
    np.testing.assert_allclose(Ed, np.sum(sd[:3] ** 2) / np.sum(snaps.displacements**2), rtol=1e-10)
    cv, cd = proj.captured_energy(cumulative=True)
    assert cv[-1] == pytest.approx(1.0) and np.all(np.diff(cd) >= -1e-15)
    # the leading displacement mode is the best rank-1 approximation (Eckart-Young)
    Sd = snaps.displacements
    u1 = proj.Vd[:, :1]
    assert np.linalg.norm(Sd - u1 @ (u1.T @ Sd)) ** 2 == pytest.approx(np.sum(sd[1:] ** 2), rel=1e-8)


@pytest.mark.parametrize("lumped, method", [(False, "auto"), (False, "svd"), (False, "gram"), (True, "auto"),
                                           (True, "gram")])
def test_pod_mass_inner_product(lumped, method):
    lin = chain(N=10, lumped=lumped)
    t = np.linspace(0.0, 0.5, 201)
    snaps = step_snapshots(lin, t)
    proj = pod(snaps, 3, 4, inner_product="mass", M=lin.M, method=method)
    M = lin.M
    np.testing.assert_allclose(proj.Vv.T @ (M @ proj.Vv), np.eye(3), atol=1e-11)
    np.testing.assert_allclose(proj.Vd.T @ (M @ proj.Vd), np.eye(4), atol=1e-11)
    np.testing.assert_allclose(proj.Wv, M @ proj.Vv, atol=1e-15)
    np.testing.assert_allclose(proj.W.T @ proj.V, np.eye(7), atol=1e-11)
    assert proj.orthonormality_error(M) < 1e-11
    # optimality in the M-norm: same subspace as the Euclidean POD of L^T S, M = L L^T
    L = np.linalg.cholesky(M.toarray())
    U = np.linalg.svd(L.T @ snaps.displacements, full_matrices=False)[0][:, :4]
    assert span_angle(proj.Vd, np.linalg.solve(L.T, U)) < 1e-6
    # passing the model works as well
    proj2 = pod(snaps, 3, 4, inner_product="mass", M=lin, method=method)
    assert span_angle(proj.Vv, proj2.Vv) < 1e-10


def test_pod_gram_and_svd_agree(model):
    lin, _, snaps, _ = model
    a = pod(snaps, 5, 5, method="svd")
    b = pod(snaps, 5, 5, method="gram")
    c = pod(snaps, 5, 5, method="gram", n_singular_values=20)
    for p in (b, c):
        assert span_angle(a.Vv, p.Vv) < 1e-6 and span_angle(a.Vd, p.Vd) < 1e-6
        np.testing.assert_allclose(p.singular_values_d[:5], a.singular_values_d[:5], rtol=1e-8)
        assert p.captured_energy() == pytest.approx(a.captured_energy(), rel=1e-10)
    assert c.singular_values_v.size == 20


def test_pod_recovers_snapshots_of_a_known_subspace():
    """Free decay from a combination of k modes stays in their span (A-invariant under
    Rayleigh damping, and under the trapezoidal rule): POD must recover it exactly."""
    lin = chain()
    w2, Phi = sla.eigh(lin.K.toarray(), lin.M.toarray())
    k = 4
    sub = Phi[:, [0, 2, 3, 6]]
    rng = np.random.default_rng(5)
    x0 = np.r_[sub @ rng.standard_normal(k), sub @ rng.standard_normal(k)] * 1e-3
    t = np.linspace(0.0, 0.6, 301)
    r = lin.simulate(t, 0.0, x0, return_state=True)
    snaps = Snapshots(r.x[:, :lin.n].T, r.x[:, lin.n:].T, t, "modes")
    for ip in ("euclidean", "mass"):
        proj = pod(snaps, k, k, inner_product=ip, M=lin.M if ip == "mass" else None)
        assert span_angle(proj.Vv, sub) < 1e-8
        assert span_angle(proj.Vd, sub) < 1e-8
        # the snapshots are reproduced exactly by V W^T
        X = r.x.T
        np.testing.assert_allclose(proj.lift(proj.project(X)), X, atol=1e-10 * np.abs(X).max())
        # the tolerance picks exactly k
        proj_tol = pod(snaps, tol=1e-12, inner_product=ip, M=lin.M if ip == "mass" else None)
        assert (proj_tol.r_v, proj_tol.r_d) == (k, k)
        # more than the rank is refused
        with pytest.raises(ReductionError, match="exceeds the numerical rank 4"):
            pod(snaps, k + 1, k, inner_product=ip, M=lin.M if ip == "mass" else None)


def test_pod_tolerance_selection(model):
    _, _, snaps, _ = model
    proj = pod(snaps, tol=(1e-2, 1e-4))
    cv, cd = proj.captured_energy(cumulative=True)
    assert cv[proj.r_v - 1] >= 1 - 1e-2 and (proj.r_v == 1 or cv[proj.r_v - 2] < 1 - 1e-2)
    assert cd[proj.r_d - 1] >= 1 - 1e-4 and (proj.r_d == 1 or cd[proj.r_d - 2] < 1 - 1e-4)
    assert pod(snaps, tol=1e-6).r_d >= proj.r_d
    assert pod(snaps, tol=1e-9, max_r=2).r == 4
    with pytest.raises(ReductionError, match=r"tol must lie in \(0, 1\)"):
        pod(snaps, tol=1.5)


def test_pod_bad_inputs(model):
    lin, _, snaps, _ = model
    n = lin.n
    with pytest.raises(ReductionError, match="empty"):
        pod(Snapshots(np.zeros((n, 0)), np.zeros((n, 0))))
    with pytest.raises(ReductionError, match="all zero"):
        pod(Snapshots(np.zeros((n, 3)), np.ones((n, 3))), 1, 1)
    with pytest.raises(ReductionError, match="same shape"):
        Snapshots(np.zeros((n, 3)), np.zeros((n + 1, 3)))
    with pytest.raises(ReductionError, match="non-finite"):
        Snapshots(np.full((n, 2), np.nan), np.zeros((n, 2)))
    with pytest.raises(ReductionError, match="r_v must be >= 1"):
        pod(snaps, 0, 2)
    with pytest.raises(ReductionError, match="positive integer"):
        pod(snaps, 2.5, 2)
    with pytest.raises(ReductionError, match="needs the mass matrix"):
        pod(snaps, inner_product="mass")
    with pytest.raises(ReductionError, match="M has shape"):
        pod(snaps, inner_product="mass", M=sp.identity(n + 2))
    with pytest.raises(ReductionError, match="inner_product"):
        pod(snaps, inner_product="energy")
    with pytest.raises(ReductionError, match="numerical rank"):
        pod(Snapshots(snaps.velocities[:, :3], snaps.displacements[:, :3]), 4, 2)
    with pytest.raises(ReductionError, match="unknown method"):
        pod(snaps, method="qr")
    with pytest.raises(ReductionError, match="times has"):
        Snapshots(np.zeros((n, 3)), np.zeros((n, 3)), times=[0.0])
    with pytest.raises(ReductionError, match="pod\\(\\) needs Snapshots"):
        pod(np.zeros((n, 3)))
    with pytest.raises(ReductionError, match="projection is for n="):
        pod(snaps, 2, 2).reduce(chain(N=8))


# ----------------------------------------------------------------------------- reduce
def test_reduce_matches_dense_petrov_galerkin(model):
    lin, _, snaps, _ = model
    A, B, C = lin.state_space(dense=True)
    for proj in (pod(snaps, 3, 5), pod(snaps, 4, 2, inner_product="mass", M=lin.M), modal(lin, 2, 5)):
        rom = proj.reduce(lin)
        V, W = proj.V, proj.W
        np.testing.assert_allclose(rom.A, W.T @ A @ V, rtol=1e-9, atol=1e-9 * np.abs(rom.A).max())
        np.testing.assert_allclose(rom.B, W.T @ B, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(rom.C, C @ V, atol=1e-15)
        assert (rom.r, rom.m, rom.p, rom.r_v, rom.r_d) == (proj.r, 2, 3, proj.r_v, proj.r_d)
        # reduced energy = energy of the lifted state (eq. 12, 24)
        xi = np.random.default_rng(0).standard_normal(rom.r)
        assert rom.energy(xi) == pytest.approx(lin.energy(proj.lift(xi)), rel=1e-10)
    # mass-weighted POD: A_r = [[-Vv^T D Vv, -Vv^T K Vd], [Vd^T M Vv, 0]], B_r = [Vv^T H^T; 0]
    proj = pod(snaps, 3, 3, inner_product="mass", M=lin.M)
    rom = proj.reduce(lin)
    Vv, Vd = proj.Vv, proj.Vd
    np.testing.assert_allclose(rom.A[:3, :3], -Vv.T @ lin.D @ Vv, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(rom.A[:3, 3:], -Vv.T @ lin.K @ Vd, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(rom.B[:3], Vv.T @ lin.H.T.toarray(), rtol=1e-9, atol=1e-12)


def test_reduced_step_error_decreases_with_r(model):
    lin, t, snaps, ref = model
    ranks = [1, 2, 3, 4, 6, 8, 12, 20, lin.n]
    errs = {"pod": [], "pod-mass": [], "modal": []}
    for r in ranks:
        errs["pod"].append(rel_err(pod(snaps, r, r).reduce(lin), t, ref))
        errs["pod-mass"].append(rel_err(pod(snaps, r, r, inner_product="mass", M=lin.M).reduce(lin), t, ref))
        errs["modal"].append(rel_err(modal(lin, r, r).reduce(lin), t, ref))
    for name, e in errs.items():
        e = np.array(e)
        # monotone-ish: never much worse than the best so far, a large overall drop, exact at r = n
        assert np.all(e[1:] <= 2.5 * np.minimum.accumulate(e)[:-1]), (name, e)
        assert e[ranks.index(12)] < 0.1 * e[0], (name, e)
        assert e[-1] < 1e-9, (name, e)
    assert errs["pod-mass"][ranks.index(12)] < 1e-2


def test_modal_with_all_modes_reproduces_the_full_model(model):
    lin, t, _, ref = model
    n = lin.n
    proj = modal(lin, n, n)
    rom = proj.reduce(lin)
    assert rel_err(rom, t, ref) < 1e-9
    w = np.array([0.0, 5.0, 40.0, 300.0])
    np.testing.assert_allclose(rom.frequency_response(w), lin.frequency_response(w), rtol=1e-8, atol=1e-13)
    np.testing.assert_allclose(rom.static_gain(), lin.static_gain(), rtol=1e-8, atol=1e-14)
    A = lin.state_space(dense=True)[0]
    np.testing.assert_allclose(np.sort_complex(rom.poles()), np.sort_complex(np.linalg.eigvals(A)), rtol=1e-8)


def test_modal_basis_properties_and_eigsh_path(model):
    lin = model[0]
    proj = modal(lin, 4, 6)
    M, K = lin.M, lin.K
    Phi = proj.Vd
    np.testing.assert_allclose(Phi.T @ (M @ Phi), np.eye(6), atol=1e-11)
    np.testing.assert_allclose(proj.W.T @ proj.V, np.eye(10), atol=1e-11)
    np.testing.assert_array_equal(proj.Vv, Phi[:, :4])
    lam = proj.info["eigenvalues"]
    np.testing.assert_allclose(K @ Phi, (M @ Phi) * lam[None, :], atol=1e-8 * np.abs(K @ Phi).max())
    ref = sla.eigh(K.toarray(), M.toarray(), eigvals_only=True)[:6]
    np.testing.assert_allclose(lam, ref, rtol=1e-10)
    sparse = modal(lin, 4, 6, dense_below=0)  # eigsh, shift-invert about 0
    np.testing.assert_allclose(sparse.info["eigenvalues"], ref, rtol=1e-9)
    assert span_angle(sparse.Vd, Phi) < 1e-7
    np.testing.assert_allclose(proj.info["frequencies_hz"], np.sqrt(ref) / (2 * np.pi), rtol=1e-10)
    with pytest.raises(ReductionError, match="not energy-ranked"):
        proj.captured_energy()
    with pytest.raises(ReductionError, match="only n="):
        modal(lin, lin.n + 1, 2)


def test_modal_refuses_a_singular_stiffness():
    lin = chain(N=8, fixed_first=False)  # only one DOF fixed: rigid-body modes
    for kw in ({}, {"dense_below": 0}):
        with pytest.raises(ReductionError, match="positive definite"):
            modal(lin, 3, 3, **kw)


# ----------------------------------------------------------------------------- SOBT
def test_sobt_dense(model):
    lin, t, _, ref = model
    errs = []
    for r in (1, 2, 3, 4, 6, 8):
        proj = sobt(lin, r)
        assert proj.biorthogonality_error() < 1e-9
        assert (proj.r_v, proj.r_d) == (r, r)
        errs.append(rel_err(proj.reduce(lin), t, ref))
    errs = np.array(errs)
    assert np.all(errs[1:] <= 1.5 * np.minimum.accumulate(errs)[:-1]), errs
    assert errs[-1] < 1e-2 and errs[-1] < 0.05 * errs[0]
    s_p, s_v = proj.singular_values_d, proj.singular_values_v
    assert np.all(s_p > 0) and np.all(np.diff(s_p) <= 1e-12 * s_p[0]) and np.all(np.diff(s_v) <= 1e-12 * s_v[0])
    # free-velocity variant: Galerkin in the M inner product, stability preserved
    for r in (2, 4, 6):
        fv = sobt(lin, r, variant="fv")
        assert fv.orthonormality_error(lin.M) < 1e-10
        assert fv.reduce(lin).is_stable()
    with pytest.raises(ReductionError, match="max_dense_n"):
        sobt(lin, 2, backend="dense", max_dense_n=10)
    with pytest.raises(ReductionError, match="variant"):
        sobt(lin, 2, variant="xyz")


@pytest.mark.skipif(not HAS_PYMOR, reason="pyMOR (optional extra) is not installed")
def test_sobt_matches_pymor(model):
    from pymor.models.iosys import SecondOrderModel
    from pymor.reductors.sobt import SOBTReductor

    lin = model[0]
    n = lin.n
    C = lin.C.toarray()
    fom = SecondOrderModel.from_matrices(lin.M.toarray(), lin.D.toarray(), lin.K.toarray(), lin.H.T.toarray(),
                                         C[:, n:], Cv=C[:, :n])
    w = np.array([0.5, 9.0, 30.0, 200.0])
    for r in (3, 5):
        rom_pm = SOBTReductor(fom).reduce(r)
        G_pm = np.stack([rom_pm.transfer_function.eval_tf(1j * wk) for wk in w])
        for backend in ("dense", "pymor"):
            rom = sobt(lin, r, backend=backend).reduce(lin)
            np.testing.assert_allclose(rom.frequency_response(w), G_pm, rtol=1e-6, atol=1e-9 * np.abs(G_pm).max())
    fv = sobt(lin, 4, variant="fv", backend="pymor")
    fv_dense = sobt(lin, 4, variant="fv", backend="dense")
    np.testing.assert_allclose(fv.reduce(lin).frequency_response(w), fv_dense.reduce(lin).frequency_response(w),
                               rtol=1e-6, atol=1e-12)


def test_sobt_without_pymor_for_large_models(model, monkeypatch):
    lin = model[0]
    monkeypatch.setitem(sys.modules, "pymor", None)
    monkeypatch.setitem(sys.modules, "pymor.models.iosys", None)
    with pytest.raises(ImportError, match="pip install pymor"):
        sobt(lin, 2, max_dense_n=10)  # auto -> pymor


# ----------------------------------------------------------------------------- containers & I/O
def test_snapshots_containers_and_io(tmp_path, model):
    _, _, snaps, _ = model
    assert snaps.num_snapshots == len(snaps) == 3 * (STEPS + 1)
    assert list(snaps.unique_labels()) == ["step0", "step1", "release"]
    s1 = snaps.select("step1")
    assert len(s1) == STEPS + 1 and set(s1.labels) == {"step1"}
    both = s1 + snaps.select(["release"])
    assert len(both) == 2 * (STEPS + 1)
    snaps = Snapshots(snaps.velocities, snaps.displacements, snaps.times, snaps.labels,
                      {"excitations": {"step0": {"cable": 0, "amplitude_N": 1.0}}})
    path = snaps.save(tmp_path / "snaps")
    back = Snapshots.load(path)
    np.testing.assert_array_equal(back.velocities, snaps.velocities)
    np.testing.assert_array_equal(back.displacements, snaps.displacements)
    np.testing.assert_array_equal(back.times, snaps.times)
    np.testing.assert_array_equal(back.labels, snaps.labels)
    assert back.info == snaps.info
    with pytest.raises(ReductionError, match="not a warpsoft Projection"):
        Projection.load(path)


def test_projection_and_reduced_model_io(tmp_path, model):
    lin, t, snaps, _ = model
    proj = pod(snaps, 3, 4, inner_product="mass", M=lin.M)
    back = Projection.load(proj.save(tmp_path / "proj"))
    for k in ("Vv", "Vd", "Wv", "Wd", "singular_values_v", "singular_values_d"):
        np.testing.assert_array_equal(getattr(back, k), getattr(proj, k))
    assert back.inner_product == "mass" and back.method == "pod"
    assert back.captured_energy() == proj.captured_energy()
    rom = proj.reduce(lin)
    rom2 = ReducedModel.load(rom.save(tmp_path / "rom.npz"))
    for k in ("A", "B", "C", "energy_matrix", "u0"):
        np.testing.assert_array_equal(getattr(rom2, k), getattr(rom, k))
    np.testing.assert_array_equal(rom2.projection.Vd, proj.Vd)
    m = modal(lin, 2, 3)
    assert Projection.load(m.save(tmp_path / "modal")).singular_values_v is None


def test_project_lift_and_projection_validation(model):
    lin, _, snaps, _ = model
    proj = pod(snaps, 3, 2)
    n = lin.n
    X = np.random.default_rng(0).standard_normal((2 * n, 4))
    xi = proj.project(X)
    assert xi.shape == (5, 4) and proj.project(X[:, 0]).shape == (5,)
    np.testing.assert_allclose(proj.project(proj.lift(xi)), xi, atol=1e-12)  # W^T V = I
    rom = proj.reduce(lin)
    r = rom.step_response(np.linspace(0, 0.1, 11), input_index=1)
    assert r.x.shape == (11, 5) and rom.lift(r.x).shape == (11, 2 * n)
    r0 = rom.simulate(np.linspace(0, 0.1, 11), 0.0, x0=X[:, 0])
    np.testing.assert_allclose(r0.x[0], proj.project(X[:, 0]))
    with pytest.raises(ReductionError, match="2n="):
        proj.project(np.zeros(n))
    with pytest.raises(ReductionError, match="W\\^T V deviates"):
        Projection(proj.Vv, proj.Vd, 2 * proj.Vv, proj.Vd)
    with pytest.raises(ReductionError, match="rows"):
        Projection(proj.Vv, proj.Vd[:-1])
    tr = pod(snaps, 5, 5).truncate(3, 2)
    assert span_angle(tr.Vv, proj.Vv) < 1e-10 and span_angle(tr.Vd, proj.Vd) < 1e-10
    # default test bases are the left inverses
    Q = Projection(2.0 * proj.Vv, proj.Vd)
    np.testing.assert_allclose(Q.Wv, proj.Vv / 2.0)


@pytest.mark.skipif(not HAS_CONTROL, reason="python-control (optional extra) is not installed")
def test_to_statespace_with_python_control(model):
    import control

    lin, t, snaps, _ = model
    rom = pod(snaps, 3, 3).reduce(lin)
    ss = rom.to_statespace()
    assert isinstance(ss, control.StateSpace)
    np.testing.assert_array_equal(ss.A, rom.A)
    resp = control.forced_response(ss, T=t, U=np.tile([[1.0], [0.0]], (1, t.size)))
    ours = rom.step_response(t, input_index=0, method="zoh").y
    np.testing.assert_allclose(np.asarray(resp.outputs).T, ours, rtol=1e-6, atol=1e-9 * np.abs(ours).max())


def test_to_statespace_without_python_control(model, monkeypatch):
    lin, _, snaps, _ = model
    rom = pod(snaps, 2, 2).reduce(lin)
    monkeypatch.setitem(sys.modules, "control", None)
    with pytest.raises(ImportError, match="pip install control"):
        rom.to_statespace()
