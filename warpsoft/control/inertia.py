"""Exact inertia decisions for the certificates (used by warpsoft.control.lmi).

The sign pattern of a symmetric matrix's eigenvalues (its inertia) decided by an LDL^T
factorisation without pivoting whose backward error is bounded (Higham, Thm 9.3), sparse or
dense (`factor_symmetric`); positive definiteness with a relative shift (`is_positive_definite`);
the inertia of a factored matrix plus a low-rank term by the bordered Schur complement
(`lowrank_inertia`, `pd_plus_lowrank`, `pd_minus_feedback`). docs/theory.md gives the derivation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.errors import Undecided

_U = np.finfo(float).eps / 2.0


# ----------------------------------------------------------------------------------------------
# Exact symmetric inertia from a sparse LDL^T (SuperLU without pivoting)
# ----------------------------------------------------------------------------------------------
@dataclass
class Factorization:
    """A_hat - shift*I + E = L D L^T, A_hat = diag(scale) A diag(scale).

    ``pos, neg, zero`` are the exact inertia of A_hat - shift I + E; ``err`` bounds ||E||_2.
    ``solve(b)`` applies (A_hat - shift I)^-1 (the computed factors' inverse) in scaled coordinates.
    """

    size: int
    scale: np.ndarray
    shift: float
    pos: int
    neg: int
    zero: int
    err: float
    min_abs_pivot: float
    method: str
    _solve: object = field(repr=False, default=None)
    growth: float = 1.0
    matrix: object = field(repr=False, default=None)   # the factored A_hat - shift I (sparse)

    def solve(self, b):
        return self._solve(b)

    def solve_original(self, b):
        """(A - shift diag(scale)^-2)^-1 b in A's own coordinates (A^-1 b for shift 0):
        diag(scale) solve(diag(scale) b), b a vector or a matrix of columns."""
        sc = self.scale[:, None] if np.ndim(b) == 2 else self.scale
        return sc * self._solve(sc * b)

    def refined_solve(self, b, steps=2):
        """(A_hat - shift I)^-1 b with `steps` of iterative refinement on the factored matrix
        (residual b - A x, correction from the factors). Returns (x, relative correction of the
        last step): the correction estimates the solve's remaining error."""
        x = self._solve(b)
        rel = 0.0
        if self.matrix is None:
            return x, float("nan")
        for _ in range(steps):
            r = b - self.matrix @ x
            dx = self._solve(r)
            x = x + dx
            rel = float(np.linalg.norm(dx) / max(np.linalg.norm(x), 1e-300))
        return x, rel

    @property
    def decided_pd(self):
        return self.neg == 0 and self.zero == 0 and self.err < self.shift


def _unit_scale(A):
    d = np.abs(A.diagonal())
    if not np.all(np.isfinite(d)):
        raise Undecided("matrix has non-finite diagonal entries")
    fallback = d.max() if d.max() > 0 else 1.0
    d = np.where(d > 1e-300, d, fallback)
    return 1.0 / np.sqrt(d)


def _ldl_sparse(Ah, shift, rigorous):
    n = Ah.shape[0]
    At = (Ah - shift * sp.identity(n, format="csc")).tocsc() if shift else Ah.tocsc()
    try:
        lu = spla.splu(At, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
    except RuntimeError:          # exactly singular
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return None               # an off-diagonal pivot was taken: not an LDL^T
    L, U = lu.L, lu.U
    d = U.diagonal()
    if not np.all(np.isfinite(d)):
        return None
    cols = np.repeat(np.arange(n), np.diff(L.indptr))
    s1 = float(np.sum(L.data ** 2 * np.abs(d)[cols]))     # || |L| |D| |L^T| ||_2 bound
    k = int(np.bincount(L.indices, minlength=n).max()) + 1
    gam = k * _U / (1.0 - k * _U)
    err = gam * s1
    if rigorous:
        # the LU-vs-LDL^T mismatch F = U - D L^T (zero in exact arithmetic)
        Lr = L.tocsr()            # CSR of L = CSC of L^T
        U = U.tocsc(copy=True)
        U.sort_indices()
        Lr.sort_indices()
        if np.array_equal(Lr.indptr, U.indptr) and np.array_equal(Lr.indices, U.indices):
            fdata = U.data - d[U.indices] * Lr.data       # U_ij - d_i L_ji
        else:
            fdata = (U - sp.diags(d) @ L.T).data
        nF = float(np.sqrt(np.sum(fdata ** 2)))
        nL = float(np.sqrt(np.sum(L.data ** 2)))
        err = gam * s1 + (1.0 + gam) * nL * nF
    pos, neg = int(np.sum(d > 0)), int(np.sum(d < 0))
    f = Factorization(n, None, shift, pos, neg, n - pos - neg, err, float(np.min(np.abs(d))),
                      "sparse LDL^T (SuperLU, symmetric minimum-degree ordering, no pivoting)",
                      lu.solve)
    f.growth = s1 / max(float(np.sum(np.abs(At.diagonal()))), 1e-300)
    return f


def _ldl_dense(Ah, shift):
    A = Ah.toarray() if sp.issparse(Ah) else np.asarray(Ah)
    n = A.shape[0]
    w, V = np.linalg.eigh(A - shift * np.eye(n))
    err = 20.0 * n * _U * max(np.max(np.abs(w)), 1.0)
    tol = err
    pos, neg = int(np.sum(w > tol)), int(np.sum(w < -tol))
    # a dense eigen-decomposition is backward stable: A - tI + E = V diag(w) V^T, ||E|| <= err;
    # eigenvalues within err of 0 are reported as "zero" (undecided sign)
    wi = np.where(np.abs(w) > 0, w, np.inf)
    return Factorization(n, None, shift, pos, neg, n - pos - neg, err, float(np.min(np.abs(w))),
                         "dense symmetric eigen-decomposition (numpy eigh)",
                         lambda b: V @ ((V.T @ b) / (wi[:, None] if np.ndim(b) == 2 else wi)))


def factor_symmetric(A, shift_rel=0.0, dense_max=1500, force_dense=False, max_err_rel=1e-6,
                     rigorous=False):
    """Exact inertia of a symmetric matrix from a factorisation (see the module docstring).

    A is scaled to unit diagonal (A_hat = S A S), then A_hat - shift_rel I is factored by a
    no-pivoting sparse LDL^T (dense eigh if ``force_dense`` or as a fallback for size <=
    ``dense_max`` when the sparse one breaks down or its backward-error bound exceeds
    ``max_err_rel``). Raises :class:`Undecided` if neither decides.

    rigorous=False bounds ||E|| by its main term gamma_k sum L_ij^2 |d_j| only (cheap; used for
    bisections); rigorous=True adds the LU-vs-LDL^T mismatch term (used by certificates).
    """
    A = sp.csc_matrix(A)
    n = A.shape[0]
    s = _unit_scale(A)
    S = sp.diags(s)
    Ah = (S @ A @ S).tocsc()
    Ah = ((Ah + Ah.T) * 0.5).tocsc()
    f = None
    if not force_dense:
        f = _ldl_sparse(Ah, shift_rel, rigorous)
        if f is not None and not (f.err <= max_err_rel and np.isfinite(f.err)):
            f = None
    if f is None:
        if n > dense_max and not force_dense:
            raise Undecided(f"the no-pivoting LDL^T of a {n} x {n} matrix broke down or had a "
                            "large backward error, and it is too large for the dense fallback")
        f = _ldl_dense(Ah, shift_rel)
    f.scale = s
    f.matrix = (Ah - shift_rel * sp.identity(n, format="csc")).tocsr() if shift_rel else Ah.tocsr()
    return f


def is_positive_definite(A, rigorous=True, shift_rel=1e-9, **kw):
    """Decide A > 0 from a factorisation. Returns (bool, Factorization).

    rigorous=True: factor A_hat - t I (t = shift_rel) and require all pivots > 0 and the
    backward-error bound < t (then A_hat > (t - ||E||) I > 0); a bound that is not below t makes
    one retry with t = 4 * bound (if that is <= 1e-5).
    rigorous=False: all pivots of A_hat's LDL^T positive (A_hat + E > 0 with ||E|| of the order of
    the rounding error, the classical Cholesky test), for bisections near a boundary.
    """
    if not rigorous:
        f = factor_symmetric(A, shift_rel=0.0, rigorous=False, **kw)
        return bool(f.neg == 0 and f.zero == 0), f
    f = factor_symmetric(A, shift_rel=shift_rel, rigorous=True, **kw)
    if f.neg == 0 and f.zero == 0 and f.err >= f.shift and 4 * f.err <= 1e-5:
        f = factor_symmetric(A, shift_rel=4 * f.err, rigorous=True, **kw)
    return bool(f.decided_pd), f


def lowrank_inertia(f, U, C, rel_tol=None):
    """Inertia of A_hat - t I + E + U C U^T from a :class:`Factorization` f of A_hat - t I.

    U (size x k, scaled coordinates), C (k x k symmetric, nonsingular). Bordered matrix and
    Haynsworth: In(A0 + U C U^T) = In(A0) + In(-C^-1 - U^T A0^-1 U) - In(-C^-1). Returns
    (pos, neg, zero, schur_eigs); "zero" counts Schur eigenvalues within rel_tol (default
    64 k u, relative to ||C^-1|| + ||U|| ||A0^-1 U||) of 0: undecided signs.
    """
    if U.shape[1] == 0:
        return f.pos, f.neg, f.zero, np.zeros(0)
    Ci = np.linalg.inv(C)
    Ci = 0.5 * (Ci + Ci.T)
    Y, corr = f.refined_solve(U)
    UY = U.T @ Y
    Sc = -Ci - UY
    Sc = 0.5 * (Sc + Sc.T)
    w = np.linalg.eigvalsh(Sc)
    # rounding in forming -C^-1 - U^T A0^-1 U and in eigvalsh (the solve itself is backward
    # stable: it is the exact Schur complement of a matrix within the factorisation's error)
    if rel_tol is None:
        rel_tol = 64 * U.shape[1] * _U
    scale = np.linalg.norm(Ci, 2) + np.linalg.norm(U, 2) * np.linalg.norm(Y, 2)
    # rounding in forming the complement, plus the solve's remaining error estimated by the last
    # refinement step's correction (residual-based; it bounds ||U^T (Y - A0^-1 U)|| to first order)
    corr = 0.0 if not np.isfinite(corr) else corr
    tol = rel_tol * scale + corr * np.linalg.norm(U, 2) * np.linalg.norm(Y, 2)
    wc = np.linalg.eigvalsh(-Ci)
    pos = f.pos + int(np.sum(w > tol)) - int(np.sum(wc > 0))
    neg = f.neg + int(np.sum(w < -tol)) - int(np.sum(wc < 0))
    zero = f.zero + int(np.sum(np.abs(w) <= tol))
    return pos, neg, zero, w


def pd_plus_lowrank(A0, N, C0, shift_rel=1e-9, drop_rel=1e-13, **kw):
    """Decide A0 + N C0 N^T > 0 exactly (A0 sparse symmetric, N dense, C0 small symmetric).

    C0 = Q diag(theta) Q^T; eigenvalues below drop_rel * max|theta| are dropped and their
    effect (<= |theta| ||N_hat||^2) is added to the error budget. Returns (bool, details).
    """
    shift = shift_rel
    for _ in range(2):
        f = factor_symmetric(A0, shift_rel=shift, rigorous=True, **kw)
        Nh = f.scale[:, None] * N
        th, Q = np.linalg.eigh(0.5 * (C0 + C0.T))
        tmax = np.max(np.abs(th)) if th.size else 0.0
        keep = np.abs(th) > drop_rel * tmax
        dropped = float(np.max(np.abs(th[~keep]), initial=0.0)) * float(np.linalg.norm(Nh, 2) ** 2)
        U = Nh @ Q[:, keep]
        pos, neg, zero, w = lowrank_inertia(f, U, np.diag(th[keep]))
        err = f.err + dropped
        if err < shift or 2 * err > 1e-5:
            break
        shift = 2 * err           # bound < shift is all the test needs; a larger shift costs resolution
    ok = (pos == f.size) and neg == 0 and zero == 0 and err < shift
    details = dict(size=f.size, shift=shift, backward_error_bound=err, pivots_pos=f.pos,
                   pivots_neg=f.neg, rank_of_feedback_term=int(keep.sum()),
                   schur_eigs=w.tolist(), inertia=(pos, neg, zero), factorization=f.method)
    return bool(ok), details


def pd_minus_feedback(A0, G, F, L, shift_rel=1e-9, lift=None, **kw):
    """Decide X = A0 - (G L F^T + F L^T G^T) > 0 exactly (A0 sparse, G: k x m, F: k x r, L: m x r).

    The feedback term is written without inverting anything small: with U = [G_n, F_n L_n^T]
    (G_n, F_n: unit columns in the unit-diagonal scaling, L_n the gain in those units),
        G L F^T + F L^T G^T + G_n B G_n^T = -U C U^T,   C = -[[B, I], [I, 0]],
    so X = (A0 + G_n B G_n^T) + U C U^T and :func:`lowrank_inertia` applies with a well
    conditioned C (C^-1 = -[[0, I], [I, -B]]). The "lift" B = diag(beta) adds the actuator
    directions to the sparse part (sparse when H is): a slow mode that makes A0 nearly singular
    and that the feedback rescues is necessarily seen by the actuators (G^T x != 0), so the lift
    keeps the factored matrix well conditioned and the small Schur complement accurate.
    lift=None uses it when G G^T is sparse enough. Returns (bool, details).
    """
    L = np.atleast_2d(np.asarray(L, float))
    m, r = L.shape
    A0 = sp.csc_matrix(A0)
    Gs = sp.csc_matrix(G)
    G = np.asarray(G.toarray() if sp.issparse(G) else G, float)
    if lift is None:
        cnt = np.diff(Gs.indptr).astype(float)
        lift = float(np.sum(cnt ** 2)) <= max(4.0 * A0.nnz, 2e5)
    lift = bool(lift) and bool(np.any(L))  # the lift is taken back through U C U^T: only with a feedback term
    beta = np.zeros(m)
    if lift:
        s0 = _unit_scale(A0)
        g0 = np.linalg.norm(s0[:, None] * G, axis=0)
        g0 = np.where(g0 > 0, g0, 1.0)
        Gl = Gs @ sp.diags(1.0 / g0)
        A0 = (A0 + Gl @ Gl.T).tocsc()           # + (beta = 1 in the unit scaling of A0)
    shift = shift_rel
    for _ in range(2):
        f = factor_symmetric(A0, shift_rel=shift, rigorous=True, **kw)
        Gh, Fh = f.scale[:, None] * G, f.scale[:, None] * F
        sG = np.where(np.linalg.norm(Gh, axis=0) > 0, np.linalg.norm(Gh, axis=0), 1.0)
        sF = np.where(np.linalg.norm(Fh, axis=0) > 0, np.linalg.norm(Fh, axis=0), 1.0)
        Gn, Fn, Ln = Gh / sG, Fh / sF, sG[:, None] * L * sF[None, :]
        if lift:
            beta = (sG / g0) ** 2                 # the added term G_l G_l^T in these units
        if np.any(L):
            U = np.hstack([Gn, Fn @ Ln.T])
            C = -np.block([[np.diag(beta), np.eye(m)], [np.eye(m), np.zeros((m, m))]])
        else:
            U, C = Gn[:, :0], np.zeros((0, 0))
        pos, neg, zero, w = lowrank_inertia(f, U, C)
        err = f.err
        if err < shift or 2 * err > 1e-5:
            break
        shift = 2 * err           # bound < shift is all the test needs; a larger shift costs resolution
    ok = (pos == f.size) and neg == 0 and zero == 0 and err < shift
    details = dict(size=f.size, shift=shift, backward_error_bound=err, pivots_pos=f.pos,
                   pivots_neg=f.neg, border=int(U.shape[1]), lift=bool(lift),
                   schur_eigs=w.tolist(), inertia=(pos, neg, zero), factorization=f.method)
    return bool(ok), details


# ----------------------------------------------------------------------------------------------
# The model's pieces in x-space
# ----------------------------------------------------------------------------------------------
