"""Sparse factorisations of the step matrix on the host, its pattern analysed once.

The step matrix keeps one block pattern for a whole run (the model's BSR), so the symbolic
analysis (the fill-reducing ordering and the pattern of the factor) is done once per solver and
only the numeric factorisation is repeated. `StepFactor(model, backend)` holds the gather maps from
the Warp-assembled BSR values straight into the backend's triangle (no scipy conversion per
refresh) and offers `refactor(values)` and `solve(b)`.

Backends (`FACTOR_BACKENDS`):

- "warp": `BlockCholesky`, a left-looking Cholesky factorisation in 3x3 node blocks in a Warp kernel
  on the CPU (kernels/block_cholesky.py), on a node ordering by AMD (QDLDL's, on the node graph)
  or, where qdldl does not import, reverse Cuthill-McKee; its solves and a whole CG solve
  preconditioned by it are one kernel launch each. No library beyond Warp (and qdldl's AMD).
- "qdldl": LDL^T of the upper triangle (QDLDL, Apache-2.0; a cvxpy dependency, prebuilt wheels for
  every platform cvxpy has): AMD ordering and elimination tree at the first factorisation, then
  `update` refactors numerically on the same pattern (2-3.5x the warp backend's time).
- "cholespy": CHOLMOD's supernodal Cholesky of the lower triangle (BSD); it has no numeric-only
  refactorisation (each refresh orders anew), but solves faster.
- "superlu": scipy's SuperLU (symmetric mode, minimum-degree ordering), always available: the
  fallback, a fresh LU (ordering included) per refresh.

"auto" takes "warp" (the fastest measured, BENCHMARKS.md). A named library that does not import
falls back to SuperLU with a one-line warning.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.errors import ModelError

log = logging.getLogger("warpsoft")

FACTOR_BACKENDS = ("auto", "warp", "qdldl", "cholespy", "superlu")
_warned = set()


def _importable(name):
    try:
        __import__(name)
        return True
    except ImportError:
        return False


def resolve_backend(backend):
    """The backend `backend` names ("auto": warp); a named library that does not import falls back
    to SuperLU, with a warning."""
    if backend not in FACTOR_BACKENDS:
        raise ModelError(f"factorisation backend must be one of {FACTOR_BACKENDS}; got {backend!r}")
    want = "warp" if backend == "auto" else backend
    if want in ("qdldl", "cholespy") and not _importable(want):
        if want not in _warned:
            _warned.add(want)
            log.warning("%s does not import here (no wheel for this platform?): the step's sparse factorisation "
                        "falls back to scipy's SuperLU (pip install %s for the faster one)", want, want)
        return "superlu"
    return want


def _pattern_map(offsets, columns, n_blocks_rows, triangle):
    """(indptr, indices, take) of the CSC form of one triangle ("upper", "lower" or "full") of the
    BSR pattern (3x3 blocks, offsets/columns), `take` the positions in the flat BSR values
    (nnzb * 9) of each stored entry."""
    nnzb = int(offsets[n_blocks_rows])
    n = 3 * n_blocks_rows
    ids = np.arange(1, 9 * nnzb + 1, dtype=np.float64).reshape(-1, 3, 3)
    B = sp.bsr_matrix((ids, columns[:nnzb], offsets[: n_blocks_rows + 1]), shape=(n, n))
    C = B.tocsc()
    if triangle == "upper":
        C = sp.triu(C, format="csc")
    elif triangle == "lower":
        C = sp.tril(C, format="csc")
    C.sort_indices()
    return C.indptr.astype(np.int32), C.indices.astype(np.int32), C.data.astype(np.int64) - 1


def node_ordering(rows, cols, N):
    """A fill-reducing ordering of the N nodes of a block pattern (block (rows[k], cols[k]) stored):
    perm[j] is the node eliminated j-th. AMD (QDLDL's, on the node graph) where qdldl imports, else
    reverse Cuthill-McKee (scipy)."""
    off = rows != cols
    if not _importable("qdldl") and "ordering" not in _warned:
        _warned.add("ordering")
        log.warning("qdldl does not import here (no wheel for this platform?): the block Cholesky orders the nodes "
                    "by scipy's reverse Cuthill-McKee instead of AMD (more fill: pip install qdldl)")
    if _importable("qdldl"):
        import qdldl

        deg = np.bincount(rows[off], minlength=N).astype(np.float64)
        upper = off & (rows < cols)
        M = sp.csc_matrix((np.concatenate([-np.ones(int(upper.sum())), deg + 1.0]),
                           (np.concatenate([rows[upper], np.arange(N)]), np.concatenate([cols[upper], np.arange(N)]))),
                          shape=(N, N))
        return np.asarray(qdldl.Solver(M, upper=True).factors()[2], dtype=np.int64)
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    G = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(N, N))
    return np.asarray(reverse_cuthill_mckee(G, symmetric_mode=True), dtype=np.int64)


class BlockCholesky:
    """Sparse Cholesky factorisation in 3x3 node blocks of an SPD block matrix of fixed pattern, by
    the Warp kernels of kernels/block_cholesky.py on the CPU. The symbolic analysis (ordering,
    elimination tree, pattern of L, row structure, the map from the matrix's blocks) is done here
    once.

    Args:
        offsets, columns: the BSR pattern (block row offsets, block columns; every diagonal block
            stored); N: the block rows taken (the leading N x N blocks).
    """

    def __init__(self, offsets, columns, N, device="cpu"):
        import warp as wp

        from warpsoft.kernels.block_cholesky import block_cholesky_kernels

        self.kernels = block_cholesky_kernels()
        self.device = wp.get_device(device)
        N = int(N)
        nnzb = int(offsets[N])
        rows = np.repeat(np.arange(N), np.diff(offsets[: N + 1]))
        cols = np.asarray(columns[:nnzb], dtype=np.int64)
        perm = node_ordering(rows, cols, N)
        inv = np.empty(N, dtype=np.int64)
        inv[perm] = np.arange(N)
        pr, pc = inv[rows], inv[cols]
        low = pr > pc
        # the pattern of L by columns: struct(j) = A's rows below j in column j, and the children's
        lower = [[] for _ in range(N)]
        for r, c in zip(pr[low].tolist(), pc[low].tolist()):
            lower[c].append(r)
        children = [[] for _ in range(N)]  # of the elimination tree
        structs = []
        for j in range(N):
            st = set(lower[j])
            for c in children[j]:
                st.update(structs[c])
            st.discard(j)
            st = sorted(st)
            structs.append(st)
            if st:
                children[st[0]].append(j)
        counts = np.array([len(st) for st in structs], dtype=np.int64)
        colptr = np.zeros(N + 1, dtype=np.int64)
        colptr[1:] = np.cumsum(counts)
        rowind = np.fromiter((i for st in structs for i in st), dtype=np.int64, count=int(colptr[-1]))
        nnzl = rowind.size
        col_of = np.repeat(np.arange(N), counts)
        order = np.lexsort((col_of, rowind))  # by row, then column
        rowptr = np.zeros(N + 1, dtype=np.int64)
        rowptr[1:] = np.cumsum(np.bincount(rowind, minlength=N))
        # the BSR block at each position of L (-1: fill-in) and at each diagonal
        keys_l = col_of * N + rowind
        source = np.full(nnzl, -1, dtype=np.int64)
        blocks = np.flatnonzero(low)
        source[np.searchsorted(keys_l, pc[low] * N + pr[low])] = blocks
        diag = np.flatnonzero(rows == cols)
        diag_source = np.empty(N, dtype=np.int64)
        diag_source[inv[rows[diag]]] = diag
        i32 = lambda a: wp.array(np.asarray(a, dtype=np.int32), dtype=wp.int32, device=self.device)
        self.N, self.n, self.nnzl, self.perm_np = N, 3 * N, nnzl, perm
        self.perm, self.colptr, self.rowind = i32(perm), i32(colptr), i32(rowind)
        self.source, self.diag_source = i32(source), i32(diag_source)
        self.rowptr, self.row_col, self.row_pos = i32(rowptr), i32(col_of[order]), i32(order)
        mat33, vec3 = self.kernels["mat33"], self.kernels["vec3"]
        self.L = wp.zeros(max(nnzl, 1), dtype=mat33, device=self.device)
        self.dinv = wp.zeros(N, dtype=mat33, device=self.device)
        self.W = wp.zeros(N, dtype=mat33, device=self.device)
        self.y = wp.zeros(N, dtype=vec3, device=self.device)
        self.info = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._no_rotation = wp.zeros(1, dtype=mat33, device=self.device)
        self._many = None  # the several-right-hand-side solve's (B, X, Y)
        self.factor_blocks = float(np.sum(counts * (counts + 1) / 2.0))  # block products of one factorisation
        self.factored = False

    def refactor(self, values):
        """Factor the matrix of BSR blocks `values` (a float64 mat33 Warp array on this device)."""
        import warp as wp

        wp.launch(self.kernels["factor"], 1, device=self.device, inputs=[
            values, self.N, self.colptr, self.rowind, self.source, self.diag_source, self.rowptr, self.row_col,
            self.row_pos, self.W, self.L, self.dinv, self.info])
        bad = int(self.info.numpy()[0])
        if bad:
            raise ModelError(f"the step matrix is not positive definite (block Cholesky pivot at node "
                             f"{int(self.perm_np[bad - 1])}); check the material, the mass and the fixed nodes")
        self.factored = True

    def solve_into(self, b, x, R=None, Rs=None):
        """x = Q A^{-1} Q^T b on Warp arrays (vec3, float64), Q = blockdiag(R_i Rs_i^T) if given."""
        import warp as wp

        rot = R is not None
        wp.launch(self.kernels["solve"], 1, device=self.device, inputs=[
            b, x, self.y, self.N, self.perm, self.colptr, self.rowind, self.L, self.dinv,
            R if rot else self._no_rotation, Rs if rot else self._no_rotation, 1 if rot else 0])

    def solve(self, b):
        """x = A^{-1} b for host vectors: b of shape (n,) or (n, k) (one launch for all columns)."""
        import warp as wp

        b = np.asarray(b, dtype=np.float64)
        cols = b.reshape(self.n, -1)
        k = cols.shape[1]
        if self._many is None or self._many[0].shape[0] != k:
            vec3 = self.kernels["vec3"]
            self._many = [wp.zeros((k, self.N), dtype=vec3, device=self.device) for _ in range(3)]
        B, X, Y = self._many
        B.numpy().reshape(k, self.n)[:] = cols.T
        wp.launch(self.kernels["solve_columns"], k, device=self.device, inputs=[
            B, X, Y, self.N, self.perm, self.colptr, self.rowind, self.L, self.dinv])
        return np.ascontiguousarray(X.numpy().reshape(k, self.n).T).reshape(b.shape)

    def pcg(self, A, offsets, columns, b, x, work, R, Rs, tol, max_iterations, result):
        """A whole CG solve on Warp arrays (see kernels/block_cholesky.py `pcg`); `work`: four vec3
        arrays (r, z, p, Ap)."""
        import warp as wp

        rot = R is not None
        wp.launch(self.kernels["pcg"], 1, device=self.device, inputs=[
            A, offsets, columns, b, x, *work, self.y, self.N, self.perm, self.colptr, self.rowind, self.L,
            self.dinv, R if rot else self._no_rotation, Rs if rot else self._no_rotation, 1 if rot else 0,
            float(tol), int(max_iterations), result])


class StepFactor:
    """A sparse factorisation of the step matrix on the model's block pattern (analysed once),
    refactored numerically from the Warp-assembled blocks (see the module docstring)."""

    def __init__(self, model, backend="auto"):
        self.backend = resolve_backend(backend)
        N = model.num_nodes
        self.n = 3 * N
        self.block = None
        self._solver = None
        self._values64 = None  # float64 blocks of a float32 model's matrix (the warp backend)
        if self.backend == "warp":
            self.block = BlockCholesky(model.offsets_np, model.columns_np, N, model.device)
            return
        triangle = {"qdldl": "upper", "cholespy": "lower", "superlu": "full"}[self.backend]
        self.indptr, self.indices, self.take = _pattern_map(model.offsets_np, model.columns_np, N, triangle)
        self._matrix = sp.csc_matrix((np.zeros(self.take.size), self.indices, self.indptr), shape=(self.n, self.n))

    @property
    def ready(self):
        return self._solver is not None or (self.block is not None and self.block.factored)

    def values64(self, values):
        """The step matrix's blocks as a float64 Warp array (`values` itself in a float64 model)."""
        import warp as wp

        if values.dtype == wp.mat33d:
            return values
        if self._values64 is None or self._values64.shape != values.shape:
            self._values64 = wp.zeros(values.shape, dtype=wp.mat33d, device=values.device)
        self._values64.assign(values.numpy().astype(np.float64))
        return self._values64

    def refactor(self, values):
        """Factor the matrix of BSR blocks `values` (the integrator's A.values, a Warp array)."""
        if self.block is not None:
            self.block.refactor(self.values64(values))
            return
        data = values.numpy().reshape(-1).astype(np.float64, copy=False)[self.take]
        if self.backend == "qdldl":
            import qdldl

            self._matrix.data = data
            if self._solver is None:
                self._solver = qdldl.Solver(self._matrix, upper=True)
            else:
                self._solver.update(self._matrix, upper=True)
        elif self.backend == "cholespy":
            import cholespy

            self._solver = cholespy.CholeskySolverD(self.n, self.indptr, self.indices, data, cholespy.MatrixType.CSC)
        else:
            self._matrix.data = data
            self._solver = spla.splu(self._matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                     options=dict(SymmetricMode=True))

    def solve(self, b):
        """x = A^{-1} b for the last factored A; b of shape (n,) or (n, k)."""
        b = np.asarray(b, dtype=np.float64)
        if self.block is not None:
            return self.block.solve(b)
        if self.backend == "qdldl":
            if b.ndim == 1:
                return self._solver.solve(b)
            return np.column_stack([self._solver.solve(np.ascontiguousarray(c)) for c in b.T])
        if self.backend == "cholespy":
            b = np.ascontiguousarray(b)
            x = np.empty_like(b)
            self._solver.solve(b, x)
            return x
        return self._solver.solve(b)

    def operation_counts(self):
        """(multiply-adds of one numeric factorisation, nonzeros of the factor L) where the backend
        shows its factor (warp, qdldl), else None."""
        if self.block is not None:
            return 27.0 * self.block.factor_blocks, 9 * self.block.nnzl + 6 * self.block.N
        if self.backend != "qdldl" or self._solver is None:
            return None
        L = self._solver.factors()[0]
        counts = np.diff(sp.csc_matrix(L).indptr).astype(np.float64)
        return float(np.sum(counts * counts)), int(counts.sum())
