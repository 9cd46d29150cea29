"""The rest inverse in HODLR form (hierarchically off-diagonal low-rank), for the batch's product.

A_0^{-1} of a slender robot whose nodes are numbered along its length couples two halves of the
body through a thin cross-section, so its off-diagonal blocks are numerically of low rank
(ranks 57 and 123 of 1063 and 2365 at 1e-7 of the norm on the 709- and
1577-node trunks). `hodlr(P, levels, tol, granule)` bisects the index range `levels` times and
keeps the diagonal leaves dense and every off-diagonal block as the truncated SVD

    P[r, c] ~= U V^T  (U = U_svd S, its singular values folded in),  P[c, r] = V U^T  (P symmetric).

The product Y = X P of the batch (rows of X: robots) is then, per level, X_c V -> U^T into Y_r and
X_r U -> V^T into Y_c, plus the leaves' dense products: `HODLR.stacked` lays every level out for
a grouped tile gemm (kernels/preconditioner_products.py grouped_gemm_kernel), each piece zero-padded to a multiple
of `granule` rows and columns, so that a padded tile reads neighbours' entries only against zero
rows and adds only zeros to neighbours' outputs. `HODLRRestInverse` is the rotated rest inverse
multiplied in that form. Experimental: not yet measured on a GPU.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from math import lcm

import numpy as np
import warp as wp

from warpsoft.errors import ModelError
from warpsoft.kernels.preconditioner_products import gather_columns_kernel, grouped_gemm_kernel, grouped_problems
from warpsoft.solvers.preconditioners import RotatedRestInverse


@dataclass
class Level:
    """The off-diagonal pairs of one bisection level: pair p couples rows r_off[p]:+r_size[p] with
    columns c_off[p]:+c_size[p], P[r, c] ~= U[p] V[p]^T."""
    r_off: list = field(default_factory=list)
    r_size: list = field(default_factory=list)
    c_off: list = field(default_factory=list)
    c_size: list = field(default_factory=list)
    U: list = field(default_factory=list)
    V: list = field(default_factory=list)


@dataclass
class HODLR:
    n: int
    granule: int
    leaf_off: list
    leaf_size: list
    leaves: list
    levels: list

    def dense(self):
        """The n x n matrix this form stands for (numpy, the factors' type)."""
        dtype = self.leaves[0].dtype
        Q = np.zeros((self.n, self.n), dtype=dtype)
        for o, s, D in zip(self.leaf_off, self.leaf_size, self.leaves):
            Q[o:o + s, o:o + s] = D
        for lv in self.levels:
            for ro, rs, co, cs, U, V in zip(lv.r_off, lv.r_size, lv.c_off, lv.c_size, lv.U, lv.V):
                B = U @ V.T
                Q[ro:ro + rs, co:co + cs] = B
                Q[co:co + cs, ro:ro + rs] = B.T  # exactly symmetric
        return Q

    def multiply_adds(self):
        """Multiply-adds of one product x -> P x without padding (the dense one: n^2): the leaves'
        squares, and per pair both of its blocks, U (V^T x_c) and V (U^T x_r)."""
        total = sum(s * s for s in self.leaf_size)
        for lv in self.levels:
            total += sum(2 * U.shape[1] * (rs + cs) for rs, cs, U in zip(lv.r_size, lv.c_size, lv.U))
        return total

    def padded_multiply_adds(self):
        """Multiply-adds of the grouped products of `stacked()`, padding included."""
        leaves, levels, _ = self.stacked()
        total = len(leaves[0]) * leaves[2].shape[1] ** 2
        for (ra, _, _, Sl, K), (pa, _, _, _, _) in levels:
            total += len(ra) * Sl * K + len(pa) * K * Sl
        return total

    def max_rank(self):
        return max([U.shape[1] for lv in self.levels for U in lv.U], default=0)

    def stacked(self):
        """The grouped gemm's operands, each a list of problems (column offset read from the input,
        column offset written in the output) with its stacked, zero-padded right factor:

        leaves: (a_col, c_col, B of shape (L leaves * S, S)), S the padded leaf size;
        per level: restrict (X columns -> T columns: X_c V and X_r U, B = [V_p; U_p] rows) and
        prolong (T columns -> Y columns: U^T into r, V^T into c), with T's width per level
        2 P K (K the padded rank). Returns (leaves, [(restrict, prolong), ...], width of T)."""
        G = self.granule
        pad = lambda k: max(G, -(-k // G) * G)
        dtype = self.leaves[0].dtype
        S = pad(max(self.leaf_size))
        D = np.zeros((len(self.leaves) * S, S), dtype=dtype)
        for i, (s, L) in enumerate(zip(self.leaf_size, self.leaves)):
            D[i * S:i * S + s, :s] = L
        leaves = (list(self.leaf_off), list(self.leaf_off), D)
        out, t_off = [], 0
        for lv in self.levels:
            P = len(lv.U)
            Sl = pad(max(max(lv.r_size), max(lv.c_size)))
            K = pad(max(U.shape[1] for U in lv.U))
            Br = np.zeros((2 * P * Sl, K), dtype=dtype)   # restrict: [V_p; U_p]
            Bp = np.zeros((2 * P * K, Sl), dtype=dtype)   # prolong: [U_p^T; V_p^T]
            ra, rc, pa, pc = [], [], [], []
            for p, (ro, rs, co, cs, U, V) in enumerate(zip(lv.r_off, lv.r_size, lv.c_off, lv.c_size, lv.U, lv.V)):
                k = U.shape[1]
                Br[(2 * p) * Sl:(2 * p) * Sl + cs, :k] = V
                Br[(2 * p + 1) * Sl:(2 * p + 1) * Sl + rs, :k] = U
                Bp[(2 * p) * K:(2 * p) * K + k, :rs] = U.T
                Bp[(2 * p + 1) * K:(2 * p + 1) * K + k, :cs] = V.T
                ra += [co, ro]
                rc += [t_off + 2 * p * K, t_off + (2 * p + 1) * K]
                pa += [t_off + 2 * p * K, t_off + (2 * p + 1) * K]
                pc += [ro, co]
            out.append(((ra, rc, Br, Sl, K), (pa, pc, Bp, K, Sl)))
            t_off += 2 * P * K
        return leaves, out, t_off


def axis_order(X):
    """Node order along the principal axis of the points X (N x 3) [m]: sorting a slender body's
    nodes by it puts the two halves of every bisection on either side of a cross-section, where
    A_0^{-1}'s off-diagonal blocks have low rank. Returns the permutation (node indices)."""
    X = np.asarray(X, dtype=np.float64)
    C = X - X.mean(axis=0)
    axis = np.linalg.eigh(C.T @ C)[1][:, -1]
    return np.argsort(C @ axis, kind="stable")


def hodlr(P, levels=4, tol=1e-7, granule=64, seed=0):
    """The HODLR form of the symmetric matrix P (n x n numpy array): `levels` bisections of its
    index range at multiples of `granule` (a range shorter than two granules stays one leaf),
    each off-diagonal block truncated to the singular values above tol * ||P||_2 (truncated_svd,
    its random sketches drawn from `seed`: the same P gives the same form)."""
    P = np.asarray(P)
    n = P.shape[0]
    if P.shape != (n, n):
        raise ModelError(f"hodlr: P must be square; got shape {P.shape}")
    if int(levels) < 1 or not (0.0 < float(tol) < 1.0) or int(granule) < 1:
        raise ModelError(f"hodlr: levels >= 1, 0 < tol < 1 and granule >= 1 needed; got {levels}, {tol}, {granule}")
    G = int(granule)
    rng = np.random.default_rng(seed)
    cut = float(tol) * _norm2(P, rng)
    form = HODLR(n=n, granule=G, leaf_off=[], leaf_size=[], leaves=[], levels=[Level() for _ in range(int(levels))])

    def split(lo, hi, depth):
        if depth == int(levels) or hi - lo < 2 * G:
            form.leaf_off.append(lo)
            form.leaf_size.append(hi - lo)
            form.leaves.append(P[lo:hi, lo:hi].copy())
            return
        mid = lo + max(1, int(round((hi - lo) / (2 * G)))) * G
        U, V = truncated_svd(P[lo:mid, mid:hi].astype(np.float64), cut, rng)
        lv = form.levels[depth]
        lv.r_off.append(lo)
        lv.r_size.append(mid - lo)
        lv.c_off.append(mid)
        lv.c_size.append(hi - mid)
        lv.U.append(U.astype(P.dtype))
        lv.V.append(V.astype(P.dtype))
        split(lo, mid, depth + 1)
        split(mid, hi, depth + 1)

    split(0, n, 0)
    form.levels = [lv for lv in form.levels if lv.U]
    return form


def _norm2(P, rng):
    """||P||_2 of the symmetric matrix P: its largest |eigenvalue|, by scipy's Lanczos (eigsh, from a
    random start drawn from rng) where P is large, LAPACK below; an n^3 SVD of the whole matrix
    would cost more than its HODLR form."""
    P = np.asarray(P, dtype=np.float64)
    if P.shape[0] <= 512:
        return float(np.linalg.norm(P, 2))
    import scipy.sparse.linalg as spla

    return float(np.abs(spla.eigsh(P, k=1, which="LM", v0=rng.standard_normal(P.shape[0]))[0]).max())


def truncated_svd(B, cut, rng, start=32, oversample=10, power=1, probes=8):
    """(U, V) with B ~= U V^T, U = U_svd S: the singular triplets of B above `cut`, at least one.

    A randomized range finder (Halko, Martinsson & Tropp 2011, alg. 4.4 with `power` subspace
    iterations) on a sketch of k + `oversample` columns, k doubled from `start` until the range Q
    holds B to `cut`: ||(I - Q Q^T) B||_2 is bounded, with probability 1 - 10^-probes, by
    10 sqrt(2/pi) max_i ||(I - Q Q^T) B w_i|| over `probes` Gaussian w_i (ibid., eq. 4.3). Then the
    SVD of Q^T B is truncated at `cut`, so ||B - U V^T||_2 <= 2 cut. Costs O(m n k) against the
    full SVD's O(m n min(m, n)), which it falls back to when the sketch would reach half of min(m, n).
    B is a numpy array or anything with B @ X and B.T @ Y for matrices X, Y (a
    scipy.sparse.linalg.LinearOperator: a block of an inverse applied by sparse solves, say)."""
    m, n = B.shape
    full = min(m, n)
    k = start
    while k + oversample < full // 2:
        Y = B @ rng.standard_normal((n, k + oversample))
        for _ in range(power):
            Q = np.linalg.qr(Y)[0]
            Y = B @ (B.T @ Q)
        Q = np.linalg.qr(Y)[0]
        W = B @ rng.standard_normal((n, probes))
        residual = 10.0 * np.sqrt(2.0 / np.pi) * np.linalg.norm(W - Q @ (Q.T @ W), axis=0).max()
        if residual <= cut:
            Uc, s, Vt = np.linalg.svd((B.T @ Q).T, full_matrices=False)  # Q^T B
            r = max(1, int(np.sum(s > cut)))
            return (Q @ Uc[:, :r]) * s[:r], Vt[:r].T
        k *= 2
    if not isinstance(B, np.ndarray):
        B = B @ np.eye(n)
    U, s, Vt = np.linalg.svd(B, full_matrices=False)
    r = max(1, int(np.sum(s > cut)))
    return U[:, :r] * s[:r], Vt[:r].T


class HODLRRestInverse(RotatedRestInverse):
    """The rotated rest inverse with A_0^{-1} in HODLR form (`hodlr`: `levels` bisections of the
    DOFs, off-diagonal blocks truncated at `tol` times its norm), its pieces multiplied over the
    robots of a batch by grouped tile products (the row layout of the gemm product, with its tile
    and threads; each piece padded to multiples of the tile). The DOFs are taken in the mesh's
    numbering or, where that gives the cheaper form, in the order of their nodes along the rest
    shape's principal axis (`axis_order`; the robots' rows are then permuted into it and back).

    Args:
        levels, tol: of the HODLR form (3 levels at 1e-7: the same CG iterations as the dense
            inverse on the trunks, BENCHMARKS.md).
        max_k_tiles: the most inner tiles one thread block of a grouped product sums; a piece
            with more is split into near-equal parts added by tile atomics (0 or None: no split).
        storage, tile, block_dim: as RotatedRestInverse's.

    Experimental: not yet measured on a GPU.
    """

    products = ("hodlr",)

    def __init__(self, *, levels=3, tol=1e-7, max_k_tiles=8, storage="float32", tile=(64, 64, 32), block_dim=128):
        super().__init__(storage=storage, product="hodlr", tile=tile, block_dim=block_dim)
        if max_k_tiles is not None and int(max_k_tiles) < 0:
            raise ModelError(f"max_k_tiles must be a number of inner tiles >= 1, or 0 or None for no split; got "
                             f"{max_k_tiles}")
        self.hodlr_levels, self.hodlr_tol, self.hodlr_max_k_tiles = int(levels), float(tol), int(max_k_tiles or 0)

    def options(self):
        return dict(levels=self.hodlr_levels, tol=self.hodlr_tol, storage=self.storage)

    @property
    def row_layout(self):
        return True

    def _store(self, A0inv, pscalar):
        self._build_hodlr(A0inv, pscalar, self.tile, self.hodlr_levels, self.hodlr_tol)

    def _build_hodlr(self, A0inv, pscalar, tile, levels, tol):
        """The HODLR form of A0inv, for grouped products in `tile`s, and their operands on the device."""
        from warpsoft.solvers.experimental.hodlr import axis_order, hodlr

        m, dev = self.model, self.model.device
        tm, tn, tk = tile
        G = lcm(tn, tk)
        nodes = axis_order(m.X.numpy()[:self.robot_nodes])
        dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
        form = hodlr(A0inv, levels=levels, tol=tol, granule=G)  # in the mesh's own numbering
        form_axis = hodlr(A0inv[np.ix_(dofs, dofs)], levels=levels, tol=tol, granule=G)
        self.hodlr_order = None  # the DOF order the form is built and multiplied in (None: the mesh's)
        if form_axis.padded_multiply_adds() < form.padded_multiply_adds():
            form, self.hodlr_order = form_axis, dofs
            B, n = self.num_robots, dofs.size
            self.hodlr_perm = (wp.array(dofs.astype(np.int32), dtype=wp.int32, device=dev),
                               wp.array(np.argsort(dofs).astype(np.int32), dtype=wp.int32, device=dev),
                               wp.zeros((B, n), dtype=pscalar, device=dev), wp.zeros((B, n), dtype=pscalar, device=dev),
                               gather_columns_kernel(pscalar))
        self.hodlr_form = form
        self.hodlr_levels, self.hodlr_tol = len(form.levels), float(tol)
        leaves, levels_, t_width = form.stacked()
        i32 = lambda a: wp.array(np.asarray(a, dtype=np.int32), dtype=wp.int32, device=dev)
        arr = lambda a: wp.array(a, dtype=pscalar, device=dev)
        a_col, c_col, D = leaves
        S = D.shape[1]
        self.P = arr(D)

        def launch(src, a, c, B, rows, width, dst):
            # (input "x" or "T", its problems (a_col, b_row, k_tiles, c_col), right factors, output width, "y" or "T")
            return (src, tuple(i32(v) for v in grouped_problems(a, c, rows, tk, self.hodlr_max_k_tiles)), B, width, dst)

        self.hodlr_launches = [launch("x", a_col, c_col, self.P, S, S, "y")]
        for (ra, rc, Br, Sl, K), (pa, pc, Bp, K2, Sl2) in levels_:
            self.hodlr_launches.append(launch("x", ra, rc, arr(Br), Sl, K, "T"))
            self.hodlr_launches.append(launch("T", pa, pc, arr(Bp), K2, Sl2, "y"))
        self.hodlr_T = wp.zeros((self.num_robots, max(t_width, 1)), dtype=pscalar, device=dev)
        self.gemm = grouped_gemm_kernel(pscalar, tm, tn, tk)


    def stored_arrays(self):
        """The HODLR form's leaves and factors, read each CG iteration."""
        return [B for _, _, B, _, _ in self.hodlr_launches]

    def dense(self):
        """The HODLR form as a dense n x n matrix, in the mesh's DOF order."""
        Q = self.hodlr_form.dense()
        if self.hodlr_order is None:
            return Q
        inverse = np.argsort(self.hodlr_order)
        return Q[np.ix_(inverse, inverse)]

    def _row_product(self, x, y):
        """y = x H, every piece adding into y (and T) by tile atomics."""
        m, (tm, tn, _) = self.model, self.tile
        xo, yo = x, y
        if self.hodlr_order is not None:  # into the form's DOF order and back
            order, inverse, x, y, gather = self.hodlr_perm
            wp.launch(gather, x.shape, device=m.device, inputs=[xo, order, x])
        y.zero_()
        self.hodlr_T.zero_()
        io = dict(x=x, y=y, T=self.hodlr_T)
        for src, (a_col, b_row, k_tiles, c_col), B, width, dst in self.hodlr_launches:
            wp.launch_tiled(self.gemm, dim=[-(-self.num_robots // tm), width // tn, a_col.shape[0]],
                            block_dim=self.block_dim, device=m.device,
                            inputs=[io[src], a_col, B, b_row, k_tiles, io[dst], c_col])
        if self.hodlr_order is not None:
            wp.launch(gather, y.shape, device=m.device, inputs=[y, inverse, yo])
