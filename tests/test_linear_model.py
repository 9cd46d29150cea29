"""Tests of warpsoft.linear.linear_model.LinearModel on synthetic mass-spring systems (eq. 7-12)."""
import numpy as np
import pytest
import scipy.io
import scipy.sparse as sp

from warpsoft.errors import ModelError
from warpsoft.linear.linear_model import LinearModel, position_output_matrix


pytestmark = pytest.mark.usefixtures("one_blas_thread")


# ----------------------------------------------------------------------------- synthetic model
from _systems import chain_matrices, make_chain  # noqa: E402


def dense_A_B(d):
    """Independent dense construction of eq. (9) (explicit inverse: test-only)."""
    Minv = np.linalg.inv(d["M"])
    n = d["M"].shape[0]
    A = np.block([[-Minv @ d["D"], -Minv @ d["K"]], [np.eye(n), np.zeros((n, n))]])
    B = np.vstack([Minv @ d["H"].T, np.zeros((n, d["H"].shape[0]))])
    return A, B


# ----------------------------------------------------------------------------- construction
def test_shapes_and_properties():
    lin, d = make_chain()
    n = d["free"].size
    assert (lin.n, lin.m, lin.p) == (n, 2, 3)
    assert lin.num_nodes == 12 and lin.q0.shape == (36,)
    for name in ("M", "K", "D", "H", "C"):
        assert sp.isspmatrix_csr(getattr(lin, name)) or getattr(lin, name).format == "csr"
    assert lin.C.shape == (3, 2 * n)
    np.testing.assert_array_equal(np.sort(np.r_[lin.free_dofs, lin.fixed_dofs]), np.arange(36))
    assert "n=%d" % n in repr(lin)


def test_default_C_is_all_free_displacements():
    d = chain_matrices()
    lin = LinearModel(d["M"], d["K"], d["D"], d["H"], d["free"], d["q0"], None)  # dense inputs accepted
    n = lin.n
    np.testing.assert_array_equal(lin.C.toarray(), np.hstack([np.zeros((n, n)), np.eye(n)]))
    np.testing.assert_array_equal(lin.u0, np.zeros(2))
    np.testing.assert_array_equal(lin.output_offset, d["q0"][d["free"]])


def test_position_output_selects_d_and_leaves_fixed_rows_empty():
    lin, d = make_chain(output_nodes=[11, 0, 5])
    n = lin.n
    assert lin.p == 9
    x = np.random.default_rng(1).standard_normal(2 * n)
    y = lin.C @ x
    full_d = lin.full_dofs(x[n:])  # (N, 3), zeros at fixed DOFs
    np.testing.assert_allclose(y.reshape(3, 3), full_d[[11, 0, 5]])
    assert np.all(y[3:6] == 0.0)  # node 0 is fixed
    assert y[1] == 0.0  # the last node's y is fixed
    assert lin.C[:, :n].nnz == 0  # velocities do not enter
    np.testing.assert_array_equal(lin.output_dofs, [33, 34, 35, 0, 1, 2, 15, 16, 17])
    np.testing.assert_allclose(lin.output_offset, d["q0"][lin.output_dofs])
    C2 = lin.position_output([5])
    np.testing.assert_allclose(C2 @ x, full_d[5])
    with pytest.raises(ModelError, match="out of range"):
        lin.position_output([12])
    with pytest.warns(UserWarning, match="fixed"):
        C0, _ = position_output_matrix([0], lin.free_dofs, lin.num_nodes)
    assert C0.nnz == 0


@pytest.mark.parametrize("change, match", [
    (dict(u0=np.zeros(3)), "u0 must have one tension per actuator"),
    (dict(H="3N"), "restrict it to the free DOFs"),
    (dict(K="wrong"), "K must have shape"),
    (dict(M="rect"), "M must be square"),
    (dict(free="dup"), "repeated"),
    (dict(free="range"), r"free_dofs must lie in"),
    (dict(free="short"), "free_dofs has"),
    (dict(q0="bad"), "q0"),
    (dict(C="bad"), "C must have shape"),
    (dict(both=True), "either C or output_nodes"),
    (dict(nan=True), "non-finite"),
    (dict(D=None), "D is required"),
])
def test_bad_inputs_raise_clearly(change, match):
    d = chain_matrices()
    n = d["free"].size
    args = dict(M=d["M"], K=d["K"], D=d["D"], H=d["H"], free_dofs=d["free"], q0=d["q0"], u0=np.zeros(2))
    kw = {}
    if "u0" in change:
        args["u0"] = change["u0"]
    if change.get("H") == "3N":
        args["H"] = np.zeros((2, 36))
    if change.get("K") == "wrong":
        args["K"] = np.eye(n + 1)
    if change.get("M") == "rect":
        args["M"] = np.ones((n, n + 1))
    if change.get("free") == "dup":
        f = d["free"].copy()
        f[1] = f[0]
        args["free_dofs"] = f
    if change.get("free") == "range":
        f = d["free"].copy()
        f[-1] = 36
        args["free_dofs"] = f
    if change.get("free") == "short":
        args["free_dofs"] = d["free"][:-1]
    if change.get("q0") == "bad":
        args["q0"] = d["q0"][:-1]
    if change.get("C") == "bad":
        kw["C"] = np.zeros((2, n))
    if change.get("both"):
        kw["C"] = np.zeros((2, 2 * n))
        kw["output_nodes"] = [3]
    if change.get("nan"):
        K = d["K"].copy()
        K[0, 0] = np.nan
        args["K"] = K
    if "D" in change:
        args["D"] = None
    with pytest.raises(ModelError, match=match):
        LinearModel(args["M"], args["K"], args["D"], args["H"], args["free_dofs"], args["q0"], args["u0"], **kw)


def test_asymmetric_mass_warns():
    d = chain_matrices()
    M = d["M"].copy()
    M[0, 1] += 1e-3
    with pytest.warns(UserWarning, match="M is not symmetric"):
        LinearModel(M, d["K"], d["D"], d["H"], d["free"], d["q0"], None)


# ----------------------------------------------------------------------------- energy (eq. 12)
def test_energy_against_hand_formula():
    lin, d = make_chain()
    n = lin.n
    rng = np.random.default_rng(2)
    X = rng.standard_normal((2 * n, 4))
    for k in range(4):
        v, dd = X[:n, k], X[n:, k]
        Ek = 0.5 * sum(v[i] * d["M"][i, j] * v[j] for i in range(n) for j in range(n))
        Ep = 0.5 * sum(dd[i] * d["K"][i, j] * dd[j] for i in range(n) for j in range(n))
        assert lin.energy(X[:, k]) == pytest.approx(Ek + Ep, rel=1e-12)
        assert isinstance(lin.energy(X[:, k]), float)
    E = lin.energy(X)
    assert E.shape == (4,)
    np.testing.assert_allclose(E, [lin.energy(X[:, k]) for k in range(4)], rtol=1e-12)
    assert lin.energy(np.zeros(2 * n)) == 0.0
    assert np.all(lin.energy(X) > 0)  # eq. (13)
    with pytest.raises(ModelError, match=r"2n="):
        lin.energy(np.zeros(n))


# ----------------------------------------------------------------------------- state space (eq. 9)
def test_state_space_operators_match_dense_construction():
    lin, d = make_chain()
    n, m = lin.n, lin.m
    A_ref, B_ref = dense_A_B(d)
    A, B, C = lin.state_space()
    assert A.shape == (2 * n, 2 * n) and B.shape == (2 * n, m) and C.shape == (3, 2 * n)
    rng = np.random.default_rng(3)
    x = rng.standard_normal(2 * n)
    X = rng.standard_normal((2 * n, 3))
    u = rng.standard_normal(m)
    np.testing.assert_allclose(A @ x, A_ref @ x, rtol=1e-10, atol=1e-10 * np.abs(A_ref @ x).max())
    np.testing.assert_allclose(A @ X, A_ref @ X, rtol=1e-10, atol=1e-10 * np.abs(A_ref @ X).max())
    np.testing.assert_allclose(A.T @ x, A_ref.T @ x, rtol=1e-10, atol=1e-10 * np.abs(A_ref.T @ x).max())
    np.testing.assert_allclose(A.rmatvec(x), A_ref.T @ x, rtol=1e-10, atol=1e-10 * np.abs(A_ref.T @ x).max())
    np.testing.assert_allclose(B @ u, B_ref @ u, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(B.T @ x, B_ref.T @ x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(C @ x, lin.C.toarray() @ x)
    np.testing.assert_allclose(A.to_dense(), A_ref, rtol=1e-10, atol=1e-10 * np.abs(A_ref).max())
    Ad, Bd, Cd = lin.state_space(dense=True)
    np.testing.assert_allclose(Ad, A_ref, rtol=1e-10, atol=1e-10 * np.abs(A_ref).max())
    np.testing.assert_allclose(Bd, B_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(Cd, lin.C.toarray())
    # the factorisation of M is computed once and cached
    lu = lin.mass_factorization
    A @ x
    assert lin.mass_factorization is lu
    with pytest.raises(ModelError, match="max_dense_n"):
        lin.state_space(dense=True, max_dense_n=5)


def test_singular_mass_gives_clear_error():
    d = chain_matrices()
    M = d["M"].copy()
    M[0, :] = 0.0
    M[:, 0] = 0.0
    lin = LinearModel(M, d["K"], d["D"], d["H"], d["free"], d["q0"], None)
    A, _, _ = lin.state_space()
    with pytest.raises(ModelError, match="M is singular"):
        A @ np.ones(2 * lin.n)


# ----------------------------------------------------------------------------- I/O
def test_save_load_roundtrip(tmp_path):
    lin, _ = make_chain(output_nodes=[11, 7])
    lin.u0 = np.array([0.5, 0.25])
    path = lin.save(tmp_path / "m")
    assert path.endswith(".npz")
    lin2 = LinearModel.load(path)
    for name in ("M", "K", "D", "H", "C"):
        a, b = getattr(lin, name), getattr(lin2, name)
        assert b.format == "csr" and a.shape == b.shape
        assert (a != b).nnz == 0
    for name in ("free_dofs", "q0", "u0", "output_nodes", "output_dofs"):
        np.testing.assert_array_equal(getattr(lin, name), getattr(lin2, name))
    assert lin2.num_nodes == lin.num_nodes and lin2.info == lin.info
    x = np.random.default_rng(0).standard_normal(2 * lin.n)
    assert lin2.energy(x) == lin.energy(x)


def test_to_mat_roundtrip(tmp_path):
    lin, _ = make_chain()
    path = lin.to_mat(tmp_path / "m.mat")
    data = scipy.io.loadmat(path)
    for name in ("M", "K", "D", "H", "C"):
        assert sp.issparse(data[name])
        np.testing.assert_allclose(data[name].toarray(), getattr(lin, name).toarray())
    np.testing.assert_array_equal(data["free_dofs"].ravel().astype(int), lin.free_dofs)
    np.testing.assert_array_equal(data["free_dofs_1based"].ravel().astype(int), lin.free_dofs + 1)
    np.testing.assert_allclose(data["q0"].ravel(), lin.q0)
    assert int(data["num_nodes"].squeeze()) == lin.num_nodes


def test_full_dofs_and_to_free_roundtrip():
    lin, d = make_chain()
    n = lin.n
    rng = np.random.default_rng(4)
    x = rng.standard_normal(n)
    full = lin.full_dofs(x)
    assert full.shape == (12, 3)
    assert np.all(full.reshape(-1)[lin.fixed_dofs] == 0.0)
    np.testing.assert_array_equal(lin.to_free(full), x)
    X = rng.standard_normal((n, 5))
    F = lin.full_dofs(X, add_q0=True)
    assert F.shape == (5, 12, 3)
    np.testing.assert_allclose(F.reshape(5, -1)[:, lin.fixed_dofs], np.tile(d["q0"][lin.fixed_dofs], (5, 1)))
    np.testing.assert_allclose(lin.to_free(F, subtract_q0=True), X, atol=1e-15)
    with pytest.raises(ModelError):
        lin.full_dofs(np.zeros(n + 1))
    with pytest.raises(ModelError):
        lin.to_free(np.zeros((5, 3)))


# ----------------------------------------------------------------------------- responses
def test_step_response_static_gain_and_frequency_response():
    lin, d = make_chain()
    G0 = lin.static_gain()
    ref = (lin.C[:, lin.n:] @ np.linalg.solve(d["K"], d["H"].T))
    np.testing.assert_allclose(G0, ref, rtol=1e-10, atol=1e-14)
    # the step response settles at the static gain (slowest mode: Rayleigh-damped, settles within ~2 s)
    t = np.linspace(0.0, 6.0, 3001)
    resp = lin.step_response(t, input_index=1, amplitude=2.0)
    assert resp.y.shape == (t.size, 3) and resp.x is None
    np.testing.assert_allclose(resp.y[-1], 2.0 * G0[:, 1], rtol=1e-4, atol=1e-9)
    # frequency response against the dense transfer function
    A_ref, B_ref = dense_A_B(d)
    C = lin.C.toarray()
    w = np.array([0.0, 3.0, 80.0])
    G = lin.frequency_response(w)
    for k, wk in enumerate(w):
        np.testing.assert_allclose(G[k], C @ np.linalg.solve(1j * wk * np.eye(2 * lin.n) - A_ref, B_ref),
                                   rtol=1e-8, atol=1e-12)


def test_trapezoid_converges_to_exact_zoh_response():
    lin, _ = make_chain(N=8)
    t_ref = np.linspace(0.0, 0.25, 101)
    ex = lin.step_response(t_ref, input_index=0, method="zoh", return_state=True)  # exact for a step
    assert ex.x.shape == (t_ref.size, 2 * lin.n)
    ref = ex.y
    errs = []
    for steps in (100, 200, 400):
        t = np.linspace(0.0, 0.25, steps + 1)
        tr = lin.step_response(t, input_index=0)
        errs.append(np.abs(tr.y[:: steps // 100] - ref).max() / np.abs(ref).max())
    # second order in dt
    assert 3.0 < errs[0] / errs[1] < 5.0 and 3.0 < errs[1] / errs[2] < 5.0
    assert errs[2] < 1e-2


def test_simulate_input_checks_and_initial_state():
    lin, _ = make_chain(N=6)
    t = np.linspace(0.0, 0.1, 51)
    with pytest.raises(ModelError, match="uniformly"):
        lin.simulate(np.r_[t, 0.5])
    with pytest.raises(ModelError, match="u must be"):
        lin.simulate(t, np.zeros((10, 2)))
    with pytest.raises(ModelError, match="input_index"):
        lin.step_response(t, input_index=5)
    with pytest.raises(ModelError, match="unknown method"):
        lin.simulate(t, method="rk4")
    # free decay: energy (eq. 12) never increases (dE/dt = -v^T D v, eq. 25); the trapezoid rule keeps it
    x0 = np.r_[np.zeros(lin.n), lin.solve_M(lin.H.T @ np.ones(2)) * 1e-3]
    r = lin.simulate(t, 0.0, x0, return_state=True)
    E = lin.energy(r.x.T)
    assert np.all(np.diff(E) <= 1e-12 * E[0])
    assert E[-1] < E[0]
