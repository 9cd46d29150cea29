"""The HODLR form of a symmetric matrix (warpsoft.solvers.experimental.hodlr) against matrices whose off-diagonal
ranks are known, and its stacked layout against the plain product."""
import numpy as np
import pytest

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.errors import ModelError
from warpsoft.solvers import FusedCG, RotatedRestInverse
from warpsoft.solvers.experimental.hodlr import HODLRRestInverse, hodlr, truncated_svd

from _systems import beam


def inverse_laplacian(n):
    """The inverse of the 1D Dirichlet Laplacian: semiseparable, every off-diagonal block rank 1."""
    T = 2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    return np.linalg.inv(T)


@pytest.mark.parametrize("n,levels,granule", [(243, 3, 8), (100, 2, 4), (50, 4, 16)])
def test_semiseparable_matrix_has_rank_one_blocks_and_is_reproduced(n, levels, granule):
    P = inverse_laplacian(n)
    form = hodlr(P, levels=levels, tol=1e-12, granule=granule)
    assert form.max_rank() == 1
    np.testing.assert_allclose(form.dense(), P, atol=1e-12 * np.abs(P).max())
    assert sum(form.leaf_size) == n and form.leaf_off[0] == 0
    assert all(o % granule == 0 for o in form.leaf_off)
    # multiply-adds: the leaves' squares plus (rows + columns) for each of a pair's two rank-1 blocks
    expect = sum(s * s for s in form.leaf_size) + sum(2 * (rs + cs) for lv in form.levels
                                                        for rs, cs in zip(lv.r_size, lv.c_size))
    assert form.multiply_adds() == expect < n * n


def test_truncation_error_is_bounded_by_the_tolerance():
    rng = np.random.default_rng(0)
    n = 120
    x = np.linspace(0.0, 1.0, n)
    P = np.exp(-np.abs(x[:, None] - x[None, :]) * 3.0) + 1e-3 * np.eye(n)  # smooth kernel: fast-decaying ranks
    tol = 1e-6
    form = hodlr(P, levels=3, tol=tol, granule=8)
    err = np.linalg.norm(form.dense() - P, 2)
    assert err <= 2 * 3 * tol * np.linalg.norm(P, 2)  # each level's blocks within tol ||P||; two blocks per pair
    assert form.max_rank() < 20
    X = rng.standard_normal((5, n))
    # the stacked layout, multiplied as the grouped gemm does (padded blocks, outputs added)
    leaves, levels, width = form.stacked()
    G = form.granule
    Xp = np.zeros((5, n + 4 * G + max(width, 1)))
    Xp[:, :n] = X

    def grouped(A, a_col, B, rows, out, c_col, cols):
        for p, (a, c) in enumerate(zip(a_col, c_col)):
            Ablk = np.zeros((A.shape[0], rows))
            w = min(rows, A.shape[1] - a)
            Ablk[:, :w] = A[:, a:a + w]
            prod = Ablk @ B[p * rows:(p + 1) * rows]
            w = min(cols, out.shape[1] - c)
            out[:, c:c + w] += prod[:, :w]

    Y = np.zeros((5, n))
    T = np.zeros((5, max(width, 1)))
    a_col, c_col, D = leaves
    grouped(X, a_col, D, D.shape[1], Y, c_col, D.shape[1])
    for (ra, rc, Br, Sl, K), (pa, pc, Bp, K2, Sl2) in levels:
        grouped(X, ra, Br, Sl, T, rc, K)
        grouped(T, pa, Bp, K2, Y, pc, Sl2)
    np.testing.assert_allclose(Y, X @ form.dense(), atol=1e-12 * np.abs(X @ P).max())


@pytest.mark.parametrize("m,n,rank", [(400, 300, 25), (600, 500, 90), (40, 30, 12)])
def test_truncated_svd_keeps_the_singular_values_above_the_cut(m, n, rank):
    """A matrix of known singular values 0.9^i, cut between two of them: the randomized range finder
    (the first two cases; the second doubles its sketch several times) and the full SVD it falls
    back to (the last, too small to sketch) keep exactly those above the cut, within 2 cut."""
    rng = np.random.default_rng(3)
    U0 = np.linalg.qr(rng.standard_normal((m, n)))[0]
    V0 = np.linalg.qr(rng.standard_normal((n, n)))[0]
    s0 = 0.9 ** np.arange(n, dtype=float)
    B = (U0 * s0) @ V0.T
    cut = 0.5 * (s0[rank - 1] + s0[rank])
    U, V = truncated_svd(B, cut, np.random.default_rng(0))
    assert U.shape == (m, rank) and V.shape == (n, rank)
    assert np.linalg.norm(B - U @ V.T, 2) <= 2 * cut
    np.testing.assert_allclose(np.linalg.svd(U @ V.T, compute_uv=False)[:rank], s0[:rank], rtol=1e-8)


def test_bad_arguments_are_refused():
    with pytest.raises(ModelError, match="square"):
        hodlr(np.zeros((3, 4)))
    with pytest.raises(ModelError, match="levels >= 1"):
        hodlr(np.eye(8), levels=0)


def test_fused_cg_with_the_hodlr_product_converges_like_the_dense_one(device):
    joined, layout = batch([beam(E) for E in (2e5, 3e5, 4e5)])
    u = layout.join([[0.2], [0.1], [0.3]])
    runs = {}
    for product, pre in (("gemm", RotatedRestInverse(product="gemm", storage="float64", tile=(8, 8, 8), block_dim=32)),
                         ("hodlr", HODLRRestInverse(levels=3, tol=1e-10, storage="float64", tile=(8, 8, 8),
                                                    block_dim=32))):
        sim = ws.Simulator(joined, dt=0.01, device=device,
                           linear_solver=FusedCG(tol=1e-9, guess="zero", preconditioner=pre))
        runs[product] = (sim.run(0.1, tensions=u).positions, sim.solver.total_iterations)
        assert sim.solver.preconditioner.product == product
    (q_g, it_g), (q_h, it_h) = runs["gemm"], runs["hodlr"]
    d = np.abs(q_g[-1] - q_g[0]).max()
    assert np.abs(q_h - q_g).max() <= 1e-6 * d
    assert abs(it_h - it_g) <= 0.05 * it_g + 2


def test_axis_order_sorts_points_along_their_principal_axis():
    rng = np.random.default_rng(1)
    t = rng.permutation(200) / 200.0
    direction = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    X = t[:, None] * direction * 0.3 + 1e-5 * rng.standard_normal((200, 3))  # a thin rod, shuffled
    from warpsoft.solvers.experimental.hodlr import axis_order

    s = t[axis_order(X)]
    assert np.all(np.diff(s) > 0) or np.all(np.diff(s) < 0)


def test_hodlr_product_uses_the_axis_order_where_the_numbering_is_worse(device):
    """For the beam the axis order gives the cheaper form, so the preconditioner builds it there;
    its matrix, back in the mesh's numbering, is the rest inverse to the truncation's accuracy
    (and test_preconditioner checks the permuted product against it)."""
    joined, _ = batch([beam(E) for E in (2e5, 3e5)])
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver="warp-cg")
    P = HODLRRestInverse(storage="float64", tile=(8, 2, 4)).build(sim.solver, sim.dt)
    assert P.hodlr_order is not None
    exact = RotatedRestInverse(storage="float64", product="gemm").build(sim.solver, sim.dt).dense()
    Q = P.dense()  # in the mesh's numbering again
    assert np.linalg.norm(Q - exact, 2) <= 10 * P.hodlr_tol * np.linalg.norm(exact, 2)
    with pytest.raises(ModelError, match="max_k_tiles must be"):
        HODLRRestInverse(tile=(8, 2, 4), max_k_tiles=-1)
