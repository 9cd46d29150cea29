r"""Spectral deflation: a Lyapunov function that treats the slowest modes of A exactly.

One member P_b of the family P(c, z_m, z_k) (warpsoft.control.lyapunov) has one c for every mode:
where the slowest modes decay at different rates it cannot certify the true rate 2 alpha
(alpha = -max Re eig A). On the SOFA trunk mesh the family reaches 0.75-0.79 of it. Deflation splits
the state along the slow invariant subspace of A. With Vr (2n x q) a real basis of the q slowest
eigen-directions (Re and Im of each complex eigenvector), Vl (2n x q) the matching left basis
(Vl^T A = Lambda Vl^T, Vl^T Vr = I) and Pi = Vr Vl^T the spectral projector (Pi A = A Pi):

    V(x) = V_b((I - Pi) x) + beta |Vl^T x|^2
    P    = (I - Pi)^T P_b (I - Pi) + beta Vl Vl^T  =  P_b + N C N^T,
    N    = [Vl, P_b Vr],   C = [[Vr^T P_b Vr + beta I, -I], [-I, 0]].

The two parts evolve separately (x_f = (I - Pi) x obeys x_f' = A x_f), and in the basis of Re and Im
of an eigenvector Lambda's 2 x 2 block is [[s, w], [-w, s]], so Lambda + Lambda^T = 2 s I: the slow
part decays exactly at -2 max Re(lambda_slow) = 2 alpha, and V at
min(2 alpha, the rate of P_b on the fast invariant subspace). A plain P_c with the slow modes
removed serves the rest easily, so the certified rate is 2 alpha up to the proof's resolution.
P > 0 because P_b > 0 and the two terms are positive semidefinite with no common null vector.

Without M^-1: the eigen-directions come from the quadratic eigenproblem
(lambda^2 M + lambda D + K) phi = 0, with right eigenvector r = [lambda phi; phi] and left eigenvector
w = [M phi; -K phi / lambda] (w^T A = lambda w^T, because M, D and K are symmetric). (A - sigma I)^-1
needs one factorisation of sigma^2 M + sigma D + K. Every column of N has the form [M a; b], so
A^T N = [-D a + b; -K a] and N^T B = a^T H^T.

The proof uses the same rigorous inertia as every certificate (warpsoft.control.inertia):
P = P_b + N C N^T > 0, and -(sym(P A) + lambda P) = -Phi_b(lambda) - Z Y Z^T > 0 with
Z = [N, A^T N], Y = [[lambda C, C], [C, 0]], each a sparse LDL^T plus a small bordered Schur
complement (:func:`check_deflated`, which also takes a feedback L). docs/theory.md has the derivation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.control.inertia import pd_plus_lowrank
from warpsoft.control.lmi import ClosedLoopCheck, check_lyapunov, dense_closed_loop_matrix
from warpsoft.control.lyapunov import Lyapunov, system_matrices
from warpsoft.control.search import choose_fast_base, modal_surrogate, surrogate_state_matrix
from warpsoft.errors import LMIInfeasible, Undecided

__all__ = ["SlowModes", "slow_modes", "DeflatedLyapunov", "deflated_lyapunov", "deflated_open_loop_decay",
           "check_deflated", "DEFLATE_RATIO", "DEFLATE_MAX_DIMS"]

# deflate the eigenvalues of A that decay at most DEFLATE_RATIO times slower than the slowest one,
# at most DEFLATE_MAX_DIMS real directions (a complex pair counts two)
DEFLATE_RATIO = 2.0
DEFLATE_MAX_DIMS = 8
# the slow part's weight beta in units of its balanced column size: larger lifts the slow directions of
# -Phi above the proof's shift (any beta > 0 gives the same rate in exact arithmetic)
DEFLATE_WEIGHT = 100.0
# back-offs below the slow part's rate tried by the proof, relative
PROOF_BACKOFFS = (1e-6, 1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 0.6)


@dataclass(eq=False)
class SlowModes:
    """The q slowest eigen-directions of A as real bases (see the module docstring).

    eigenvalues: complex (one per real eigenvalue, one per complex pair, Im > 0), slowest first;
    Vr, Vl: 2n x q right and left real bases with Vl^T Vr = I; residual: the largest relative
    eigen-residual ||(lambda^2 M + lambda D + K) phi|| / (|lambda|^2 ||M phi|| + ...)."""

    eigenvalues: np.ndarray
    Vr: np.ndarray
    Vl: np.ndarray
    residual: float

    @property
    def dims(self):
        return int(self.Vr.shape[1])

    @property
    def rate(self):
        """-2 max Re over the deflated eigenvalues [1/s]: the slow part's exact rate."""
        return float(-2.0 * np.max(self.eigenvalues.real))


def _shift_invert(M, K, D, sigma):
    """x -> (A - sigma I)^-1 x for A = [[-M^-1 D, -M^-1 K], [I, 0]] (sigma complex), without M^-1:
    (sigma^2 M + sigma D + K) d = -M y1 - (D + sigma M) y2, v = y2 + sigma d."""
    n = M.shape[0]
    lu = spla.splu((sigma * sigma * M + sigma * D + K).astype(complex).tocsc())
    DsM = (D + sigma * M).astype(complex).tocsr()

    def mv(y):
        y = np.asarray(y).ravel()
        y1, y2 = y[:n], y[n:]
        d = lu.solve(-(M @ y1) - DsM @ y2)
        return np.concatenate([y2 + sigma * d, d])
    return spla.LinearOperator((2 * n, 2 * n), matvec=mv, dtype=complex)


def _candidates(sur, count):
    """Estimates of the slowest eigenvalues of A (Im >= 0, slowest first) from the modal surrogate
    `sur` (warpsoft.control.search): its A is the Galerkin model on the lowest modes of (K, M) and the
    actuation directions, where the slow modes of a soft robot live."""
    lam = np.linalg.eigvals(surrogate_state_matrix(sur))
    lam = lam[lam.imag >= 0]
    return lam[np.argsort(-lam.real)][:count]


def slow_modes(lin, ratio=DEFLATE_RATIO, max_dims=DEFLATE_MAX_DIMS, dense_max=400, candidates=8, surrogate=None):
    """The slowest eigen-directions of the open loop A (:class:`SlowModes`): those whose decay
    -Re(lambda) is at most `ratio` times the slowest one's, at most `max_dims` real directions,
    complex pairs kept whole. Dense for 2n <= dense_max; else each of the modal surrogate's
    `candidates` slowest eigenvalues is refined on the full model by shift-invert Arnoldi at it
    (one sparse LU of sigma^2 M + sigma D + K each; the eigenvalue nearest the estimate). `surrogate`:
    the model's :class:`~warpsoft.control.search.ModalSurrogate` where one is at hand."""
    M, K, D, _ = system_matrices(lin)
    n = M.shape[0]
    for name, X in (("M", M), ("K", K), ("D", D)):
        if abs(X - X.T).max() > 1e-9 * max(abs(X).max(), 1e-300):
            raise ValueError(f"deflation needs symmetric M, K, D (lin.{name} is not symmetric)")
    if 2 * n <= dense_max:
        Md = M.toarray()
        A = np.block([[-np.linalg.solve(Md, D.toarray()), -np.linalg.solve(Md, K.toarray())],
                      [np.eye(n), np.zeros((n, n))]])
        lam, X = np.linalg.eig(A)
    else:
        lam, X = [], []
        v0 = np.random.default_rng(0).standard_normal(2 * n).astype(complex)
        for est in _candidates(surrogate or modal_surrogate(lin), candidates):
            sigma = complex(est) if abs(est.imag) > 1e-9 * abs(est) else complex(est.real)
            nu, x = spla.eigs(_shift_invert(M, K, D, sigma), k=1, which="LM", tol=1e-13, v0=v0)
            li = sigma + 1.0 / nu[0]
            if np.any(np.abs(np.array(lam) - li) <= 1e-8 * abs(li)):
                continue                        # two estimates converged to the same eigenvalue
            lam.append(li.real if abs(li.imag) <= 1e-10 * abs(li) else li)
            X.append(x[:, 0])
        lam, X = np.array(lam, complex), np.array(X).T
    keep = lam.imag >= 0                        # one of each conjugate pair
    lam, X = lam[keep], X[:, keep]
    order = np.argsort(-lam.real)
    lam, X = lam[order], X[:, order]
    if not np.all(lam.real < 0):
        raise LMIInfeasible(f"the open loop is not asymptotically stable (an eigenvalue of A at {lam[0]:.6g}): "
                            "no Lyapunov function certifies a rate")
    slowest = -lam[0].real
    Vr, Vl, chosen, res = [], [], [], 0.0
    for li, x in zip(lam, X.T):
        dims = 1 if li.imag == 0 else 2
        if -li.real > ratio * slowest or len(Vr) + dims > max_dims:
            break
        phi = x[n:] / np.linalg.norm(x[n:])
        if dims == 1:
            phi = phi.real / np.linalg.norm(phi.real) if np.linalg.norm(phi.real) > 0.5 else phi.imag / np.linalg.norm(phi.imag)
            li = complex(li.real, 0.0)
        r = np.concatenate([li * phi, phi])
        w = np.concatenate([M @ phi, -(K @ phi) / li])
        q = li * li * (M @ phi) + li * (D @ phi) + K @ phi
        sc = abs(li) ** 2 * np.linalg.norm(M @ phi) + abs(li) * np.linalg.norm(D @ phi) + np.linalg.norm(K @ phi)
        res = max(res, float(np.linalg.norm(q) / sc))
        if dims == 1:
            Vr.append(r.real)
            Vl.append(w.real)
        else:
            Vr += [r.real, r.imag]
            Vl += [w.real, w.imag]
        chosen.append(li)
    Vr, Vl = np.array(Vr).T, np.array(Vl).T
    Vl = Vl @ np.linalg.inv(Vr.T @ Vl)          # biorthogonal: Vl^T Vr = I
    return SlowModes(np.array(chosen), Vr, Vl, res)


@dataclass(eq=False)
class DeflatedLyapunov:
    """V(x) = V_b((I - Pi) x) + beta |Vl^T x|^2 (module docstring): P = P_b + N C N^T.

    base: the member P_b (a :class:`Lyapunov`); modes: the deflated :class:`SlowModes`; beta: the
    slow part's weight (any beta > 0 gives the same rate; the default balances it with P_b)."""

    base: Lyapunov
    modes: SlowModes
    beta: float
    family: str = "deflated"
    _cache: dict = field(default_factory=dict, repr=False)

    def describe(self):
        ev = ", ".join(f"{e.real:.4g}{e.imag:+.4g}j" for e in self.modes.eigenvalues)
        return (f"V = V_b((I - Pi) x) + beta |Vl^T x|^2: the {self.modes.dims} slowest eigen-directions of A "
                f"deflated (eigenvalues {ev} 1/s), V_b: {self.base.describe()}")

    def as_dict(self):
        return dict(family=self.family, base=self.base.as_dict(), beta=float(self.beta),
                    deflated_eigenvalues=[[float(e.real), float(e.imag)] for e in self.modes.eigenvalues],
                    deflated_dims=self.modes.dims, slow_rate=self.modes.rate,
                    eigen_residual=self.modes.residual)

    # ------------------------------------------------------------------ the low-rank parts
    def lowrank(self, lin):
        """(N, C, A^T N, N^T B): P = P_b + N C N^T (module docstring); N is 2n x 2q."""
        if self._cache.get("lin") is lin:       # the model itself is kept: its id cannot be reused
            return self._cache["parts"]
        M, K, D, H = system_matrices(lin)
        n = M.shape[0]
        Vr, Vl = self.modes.Vr, self.modes.Vl
        q = Vr.shape[1]
        b = self.base
        s, c = b.scale, b.c
        Kt = b.K_t(lin)
        Y = s * np.vstack([M @ (Vr[:n] + c * Vr[n:]), c * (M @ Vr[:n]) + Kt @ Vr[n:]])     # P_b Vr
        # the M-form of the columns, [M a; b]: a for Vl (its v-part is M phi) and for Y
        a_l = spla.splu(M.tocsc()).solve(Vl[:n])
        a = np.hstack([a_l, s * (Vr[:n] + c * Vr[n:])])
        N = np.hstack([Vl, Y])
        bN = N[n:]
        AtN = np.vstack([-(D @ a) + bN, -(K @ a)])
        NB = a.T @ H.T.toarray()
        G = Vr.T @ Y
        I = np.eye(q)
        C = np.block([[0.5 * (G + G.T) + self.beta * I, -I], [-I, np.zeros((q, q))]])
        out = (N, C, AtN, NB)
        self._cache.update(lin=lin, parts=out)
        return out

    def PB(self, lin):
        """P B = P_b B + N C N^T B (dense 2n x m)."""
        N, C, _, NB = self.lowrank(lin)
        return self.base.PB(lin) + N @ (C @ NB)

    def P_dense(self, lin):
        N, C, _, _ = self.lowrank(lin)
        return self.base.P(lin).toarray() + N @ C @ N.T


def _balanced(modes, base, lin, weight):
    """The same slow subspace with each eigenvalue's block of columns rescaled, Vl t and Vr / t (which
    keeps Vl^T Vr = I and Pi), so that its columns have the same size in the metric of P_b
    (Vl^T P_b^-1 Vl) as P_b Vr has (Vr^T P_b Vr); and beta = `weight` times that common size. Any
    t and beta > 0 give the same rate; balanced, the small Schur complements of the proof hold no
    large terms that cancel, so its rounding does not swamp beta."""
    M, K, D, _ = system_matrices(lin)
    n = M.shape[0]
    Vr, Vl = modes.Vr, modes.Vl
    s, c = base.scale, base.c
    # P_b^-1 Vl by the Schur complement K_t - c^2 M of P_b's M block; Vl's v-part is M a
    a = spla.splu(M.tocsc()).solve(Vl[:n])
    y2 = spla.splu(base.schur(lin).tocsc()).solve(Vl[n:] - c * (M @ a)) / s
    y1 = a / s - c * y2
    Hd = np.einsum("ij,ij->j", Vl, np.vstack([y1, y2]))          # diag(Vl^T P_b^-1 Vl)
    P_b = base.P(lin)
    Gd = np.einsum("ij,ij->j", Vr, P_b @ Vr)                     # diag(Vr^T P_b Vr)
    t = np.ones(Vr.shape[1])
    j = 0
    for e in modes.eigenvalues:
        k = 1 if e.imag == 0 else 2
        t[j:j + k] = (np.sum(Gd[j:j + k]) / np.sum(Hd[j:j + k])) ** 0.25
        j += k
    size = float(np.mean(np.sqrt(Gd * Hd)))
    out = SlowModes(modes.eigenvalues, Vr / t, Vl * t, modes.residual)
    return out, weight * size


def deflated_lyapunov(lin, base=None, ratio=DEFLATE_RATIO, max_dims=DEFLATE_MAX_DIMS, modes=None, surrogate=None,
                      weight=DEFLATE_WEIGHT):
    """The deflated member for `lin`: its slow modes (:func:`slow_modes`) and a base P_b chosen to
    maximise the rate of P_b on the fast invariant subspace of the modal surrogate
    (warpsoft.control.search), unless `base` is given; the slow part's weight beta is `weight`
    times the balanced size of its columns (:func:`_balanced`)."""
    sur = surrogate if surrogate is not None or (modes is not None and base is not None) else modal_surrogate(lin)
    modes = modes or slow_modes(lin, ratio=ratio, max_dims=max_dims, surrogate=sur)
    if base is None:
        base = choose_fast_base(lin, modes.dims, surrogate=sur)
    check_lyapunov(lin, base)                   # P_b > 0: the deflated P is then > 0 too
    modes, beta = _balanced(modes, base, lin, weight)
    return DeflatedLyapunov(base, modes, beta)


# ----------------------------------------------------------------------------------------------
# The certificate
# ----------------------------------------------------------------------------------------------
def _phi_b(lin, base, lam):
    """-(sym(P_b A) + lam P_b) assembled afresh: P_b A = [[-D + c M, -K], [-c D + K_t, -c K]] s."""
    M, K, D, _ = system_matrices(lin)
    s, c = base.scale, base.c
    PA = s * sp.bmat([[-D + c * M, -K], [-c * D + base.K_t(lin), -c * K]])
    return -(PA + PA.T + lam * base.P(lin)).tocsc()


def check_deflated(lin, W, L, lyap, lam, margin=0.0, dense_max=800, shift_rel=None):
    """Independent certificate of A_cl^T P + P A_cl + (lam + margin) P < 0 and P > 0 for the
    deflated V (module docstring), with the feedback u = L W^T x (L = 0: the open loop): the sparse
    part -Phi_b from M, K, D, the deflation and the feedback as one low-rank term, definiteness by
    :func:`warpsoft.control.inertia.pd_plus_lowrank`; dense cross-check for 2n <= dense_max.
    Returns a warpsoft.control.lmi.ClosedLoopCheck."""
    W = np.asarray(W, float)
    L = np.atleast_2d(np.asarray(L, float))
    N, C, AtN, NB = lyap.lowrank(lin)
    shift = 1e-9 if shift_rel is None else shift_rel
    try:
        okP, detP = pd_plus_lowrank(lyap.base.P(lin), N, C, shift_rel=shift)
    except Undecided as e:
        okP, detP = False, dict(reason=str(e))
    lt = lam + margin
    q2 = N.shape[1]
    Z = [N, AtN]
    blocks = [[lt * C, C], [C, np.zeros((q2, q2))]]
    Y = np.block(blocks)
    if np.any(L):
        PB = lyap.PB(lin)
        m, r = L.shape
        Z += [PB, W]
        k = Y.shape[0]
        Yb = np.zeros((k + m + r, k + m + r))
        Yb[:k, :k] = Y
        Yb[k:k + m, k + m:] = L
        Yb[k + m:, k:k + m] = L.T
        Y = Yb
    Z = np.hstack(Z)
    try:
        ok, det = pd_plus_lowrank(_phi_b(lin, lyap.base, lt), Z, -Y, shift_rel=shift)
    except Undecided as e:                      # the sparse factorisation broke down: not proved
        ok, det = False, dict(reason=str(e))
    det = dict(det, P_positive_definite=bool(okP), P_check=detP, lyapunov=lyap.as_dict())
    method = ("deflated V: P = P_b + N C N^T > 0 and -(sym(P A_cl) + (lambda+margin) P) > 0 by sparse LDL^T "
              "inertia of P_b and of -(sym(P_b A) + (lambda+margin) P_b) (no pivoting, backward-error-bounded "
              "shift) + the bordered/Haynsworth update for the deflation and the feedback")
    ok = bool(ok and okP)
    n2 = N.shape[0]
    if n2 <= dense_max:
        Acl = dense_closed_loop_matrix(lin, L, W)
        Pd = lyap.P_dense(lin)
        X = Acl.T @ Pd + Pd @ Acl
        rate = float(sla.eigh(-0.5 * (X + X.T), 0.5 * (Pd + Pd.T), eigvals_only=True, subset_by_index=[0, 0])[0])
        det["dense_closed_loop_rate"] = rate
        method += "; cross-checked by a dense eigen-decomposition (A from M^-1)"
        if ok and not rate > lt:
            ok = False
            det["disagreement"] = True
    return ClosedLoopCheck(ok, float(lam), float(margin), method, det)


def deflated_open_loop_decay(lin, lyap, refine=1.05, shift_rel=None):
    """The open-loop rate the deflated V proves (L = 0), and its check: (rate, ClosedLoopCheck).

    The upper end is the slow part's exact rate 2 alpha_slow (the fast part is at or above it when
    P_b serves it); the proof backs off from it by PROOF_BACKOFFS until :func:`check_deflated`
    passes, then bisects (geometrically) between the last failed and the passing back-off until
    their ratio is below `refine` (refine=0: the first passing one). Raises Undecided where none passes."""
    m = system_matrices(lin)[3].shape[0]
    W = np.zeros((lyap.modes.Vr.shape[0], 1))
    zero = np.zeros((m, 1))
    top = lyap.modes.rate
    failed = 0.0
    for d in PROOF_BACKOFFS:
        chk = check_deflated(lin, W, zero, lyap, top * (1.0 - d), dense_max=0, shift_rel=shift_rel)
        if chk.ok:
            while refine > 1.0 and failed > 0 and d > refine * failed:
                mid = math.sqrt(d * failed)
                c2 = check_deflated(lin, W, zero, lyap, top * (1.0 - mid), dense_max=0, shift_rel=shift_rel)
                if c2.ok:
                    d, chk = mid, c2
                else:
                    failed = mid
            return top * (1.0 - d), chk
        failed = d
    raise Undecided(f"the deflated V proved no open-loop rate down to {top * (1 - PROOF_BACKOFFS[-1]):.4g} 1/s "
                    f"(slow part {top:.6g} 1/s): its base member does not serve the fast modes")
