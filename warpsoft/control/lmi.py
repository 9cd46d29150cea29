r"""LMI algebra of the reduced-order controllers (paper sections III-B and IV, eqs. 24-41).

On the full-order linear model (9), x = (v, d), A = [[-M^-1 D, -M^-1 K], [I, 0]],
B = [[M^-1 H^T], [0]], with the reduced feedback (26) u = L xi_r, xi_r = W^T x: the Lyapunov
matrices P = blkdiag(M, K) (energy, eq. 24/31) and P_eps of Theorems 1-2 (eq. 32, 37); the decrease
condition (34)-(35) written with P A and P B multiplied out (no M^-1); its exact reduction, by a
congruence and Haynsworth's inertia additivity, to an inertia count of a sparse matrix plus an
(m + r) x (m + r) LMI in L (`reduced_test`, `max_decay`, `solve_gain_lmi`); inertia decided by
no-pivoting LDL^T with a backward-error bound (`factor_symmetric`, `is_positive_definite`) and
the independent full-order checks (`check_extended`, `check_energy`). ``lambda`` is the decay rate
of V (the state's norm decays at lambda / 2). The derivation is in docs/theory.md. One concept,
the full-order decrease condition and its exact reduction, kept in one module (~750 lines) so that
the algebra reads in one place; its inertia decisions are in warpsoft.control.inertia.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.control.lyapunov import Lyapunov, as_lyapunov, system_matrices
from warpsoft.errors import CertificateFailed, InvalidEps, LMIInfeasible, Undecided

__all__ = [
    "InvalidEps", "Undecided", "CertificateFailed", "full_energy_design", "Factorization",
    "factor_symmetric", "is_positive_definite", "lowrank_inertia", "pd_minus_feedback",
    "system_matrices", "lyapunov_matrix", "sym_PA", "input_matrix", "phi",
    "check_p_eps", "open_loop_decay", "pencil_eigs", "ReducedTest", "reduced_test", "max_decay",
    "MaxDecay", "reduced_gain", "solve_gain_lmi", "full_max_decay", "full_design", "full_feasible",
    "ClosedLoopCheck", "check_extended", "check_energy", "energy_design", "pd_plus_lowrank",
    "check_lyapunov", "Lyapunov", "as_lyapunov",
]

from warpsoft.control.inertia import (_U, Factorization, factor_symmetric, is_positive_definite,  # noqa: F401
                                       lowrank_inertia, pd_minus_feedback, pd_plus_lowrank)


def _W_of(proj):
    if getattr(proj, "W", None) is not None:
        return np.asarray(proj.W, float)
    Wv, Wd = np.asarray(proj.Wv, float), np.asarray(proj.Wd, float)
    n = Wv.shape[0]
    W = np.zeros((2 * n, Wv.shape[1] + Wd.shape[1]))
    W[:n, :Wv.shape[1]] = Wv
    W[n:, Wv.shape[1]:] = Wd
    return W


def lyapunov_matrix(lin, p):
    """P of V = x^T P x for a :class:`Lyapunov` (or the paper's eps: P_eps of eq. 32/37 for eps > 0,
    blkdiag(M, K) of eq. 24 for eps = 0)."""
    return as_lyapunov(p).P(lin)


def sym_PA(lin, p):
    """P A + A^T P (eq. 34 for P_eps): s [[-2 (D - c M), z_k K + z_m M], [., -2 c K]]."""
    return as_lyapunov(p).sym_PA(lin)


def input_matrix(lin, p):
    """G = P B = s [H^T; c H^T] (dense 2n x m)."""
    return as_lyapunov(p).PB(lin)


def phi(lin, p, lam):
    """Phi(lambda) = sym(P A) + lambda P (sparse 2n x 2n)."""
    lyap = as_lyapunov(p)
    return (lyap.sym_PA(lin) + lam * lyap.P(lin)).tocsc()


# ----------------------------------------------------------------------------------------------
# eps: P_eps > 0 exactly, open-loop rate
# ----------------------------------------------------------------------------------------------
def check_lyapunov(lin, p, find_limit=False):
    """Check P > 0 exactly (V must be positive definite); raise :class:`InvalidEps` otherwise.

    P > 0 iff M > 0 and its Schur complement K_t - c^2 M > 0 (exact: the off-diagonal block is
    c M, so M^-1 cancels and the complement stays sparse; for the paper's P_eps it is
    ((1+eps) K + eps D - eps^2/(1+eps) M) / (1 + eps)). Both n x n tests are positive-pivot
    LDL^T tests with a shift above the backward-error bound (:func:`is_positive_definite`).
    The energy (c = 0) needs K > 0 too, and is checked the same way. Returns the evidence.
    """
    lyap = as_lyapunov(p)
    M, K, D, _ = system_matrices(lin)
    okM, fM = is_positive_definite(M)
    if not okM:
        raise InvalidEps("M is not positive definite: no Lyapunov function of this family is > 0")
    ok, f = is_positive_definite(lyap.schur(lin))
    what = "K" if lyap.is_energy else "its Schur complement (1 + z_k) K + c D + z_m M - c^2 M"
    if not ok:
        msg = (f"P is not positive definite for {lyap.describe()}: {what} has {f.neg + f.zero} "
               "non-positive pivot(s) in an LDL^T factorisation (or its backward-error bound is not "
               "below the shift), so V = x^T P x is not a Lyapunov function.")
        eps = lyap.eps
        if find_limit and eps is not None and eps > 0:
            lo, hi = 0.0, float(eps)
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                good = is_positive_definite(Lyapunov.paper(mid).schur(lin), rigorous=False)[0]
                lo, hi = (mid, hi) if good else (lo, mid)
                if hi - lo < 1e-3 * hi:
                    break
            msg += f" P_eps > 0 holds for 0 < eps <= {lo:.4g} (checked); choose eps there."
        raise InvalidEps(msg)
    return dict(lyapunov=lyap.as_dict(), eps=lyap.eps, schur_shift=f.shift, schur_err=f.err,
                mass_shift=fM.shift, mass_err=fM.err, method=f.method)


def check_p_eps(lin, eps, find_limit=True):
    """:func:`check_lyapunov` for the paper's P_eps (eps > 0), naming the admissible eps on failure."""
    if not (isinstance(eps, (int, float, np.floating)) and np.isfinite(eps)) or eps <= 0:
        raise InvalidEps(f"eps must be a finite number > 0 (got {eps!r}); Theorem 2's V is "
                         "x^T P_eps x with eps > 0; eps = 0 is the energy design (31)")
    return check_lyapunov(lin, Lyapunov.paper(eps), find_limit=find_limit)


def _block_pd_solver(lin, p):
    """If -sym(P A) is block diagonal (z = 0), s blkdiag(2 (D - c M), 2 c K), and PD (all LDL^T
    pivots of both blocks positive), return a solver for it built on those two factorisations."""
    lyap = as_lyapunov(p)
    M, K, D, _ = system_matrices(lin)
    n = M.shape[0]
    if lyap.c == 0 or lyap.z_m or lyap.z_k:
        return None
    fs = []
    for B in (2.0 * lyap.scale * (D - lyap.c * M), 2.0 * lyap.scale * lyap.c * K):
        try:
            f = factor_symmetric(B)
        except Undecided:
            return None
        if f.neg or f.zero:
            return None
        fs.append(f)
    (f1, f2) = fs

    def solve(b):
        b = np.asarray(b).ravel()
        return np.concatenate([f1.solve_original(b[:n]), f2.solve_original(b[n:])])
    return solve


def pencil_eigs(lin, eps, k, dense_max=400, vectors=False, estimate=None):
    """The k smallest generalised eigenvalues mu of (-sym(P A), P) (estimates, ascending), and with
    ``vectors`` their eigenvectors (2n x k, columns in the same order) and the backward-error bound
    of the shift's factorisation (unit-diagonal units; nan where none was made): (mu, X, err).

    pos(Phi(lambda)) = #{mu < lambda}. Dense for 2n <= dense_max, else shift-invert Lanczos
    (eigsh) around a shift sigma0 < mu_1: sigma0 = 0 when -sym(P A) > 0 (checked exactly), else the
    first of a decreasing sequence at which -Phi(sigma0) > 0 (an LDL^T each, whose factors then
    serve the shift-invert solves), starting below `estimate` (an estimate of mu_1, e.g. the modal
    surrogate's) where one is given, else at -1.
    """
    P = lyapunov_matrix(lin, eps).tocsc()
    A = (-sym_PA(lin, eps)).tocsc()
    n2 = P.shape[0]
    k = int(min(k, n2 - 2))
    if n2 <= dense_max:
        w, V = sla.eigh(A.toarray(), P.toarray())
        order = np.argsort(w)[:k]
        return (w[order], V[:, order], float("nan")) if vectors else w[order]
    solve = _block_pd_solver(lin, eps)
    sigma, err = 0.0, float("nan")
    if solve is None:
        # find sigma0 < mu_1 by exact PD tests of -Phi(sigma0), decreasing sigma0
        sigma = -1.0
        if estimate is not None and np.isfinite(estimate):
            sigma = 0.8 * float(estimate) if estimate > 0 else 1.25 * float(estimate) - 1.0
        for _ in range(60):
            pd, f = is_positive_definite(A - sigma * P, rigorous=False)
            if pd:
                break
            sigma = 4.0 * sigma if sigma < -0.5 else -1.0
        err = f.err
        solve = f.solve_original                   # (A - sigma P)^-1 from the same LDL^T
    op = spla.LinearOperator((n2, n2), matvec=solve, dtype=float)
    v0 = np.random.default_rng(0).standard_normal(n2)   # deterministic start vector
    if not vectors:
        return np.sort(spla.eigsh(A, k=k, M=P, sigma=sigma, which="LM", OPinv=op, return_eigenvectors=False,
                                  tol=1e-10, v0=v0))
    w, V = spla.eigsh(A, k=k, M=P, sigma=sigma, which="LM", OPinv=op, tol=1e-10, v0=v0)
    order = np.argsort(w)
    return w[order], V[:, order], float(err)


def open_loop_decay(lin, p, rtol=1e-6, estimate=None, refine=1.05):
    """The largest rate lambda that L = 0 certifies with V = x^T P x (eq. 34, 37 for P_eps).

    mu_1 = sup{lambda : sym(P A) + lambda P < 0}, the smallest generalised eigenvalue of
    (-sym(P A), P). Estimated by :func:`pencil_eigs` (an eigenvalue of the pencil, so at or
    above mu_1) and then proved from below: -Phi(lambda) > 0 by a rigorous positive-pivot
    factorisation at lambda = mu_1 (1 - rtol), or, where the factorisation's error bound does not
    resolve that, as close below as it does (:func:`_open_loop_bracket`, refined until the proved and
    the unproved back-offs are within the factor `refine`; refine=0: the first proved one, as the
    designs' searches use it). Returns the proved rate. lambda is the rate of V; the state norm decays at lambda / 2.
    The energy (eq. 31, eps = 0): returns 0.0 (the d-d block of V' is identically zero).
    """
    lyap = as_lyapunov(p)
    if lyap.is_energy:
        return 0.0
    check_lyapunov(lin, lyap)
    return _open_loop_bracket(lin, lyap, rtol, estimate=estimate, refine=refine)[0]


def _open_loop_bracket(lin, p, rtol, mu_est=None, x_est=None, grow=4.0, max_probes=30, estimate=None,
                       err_est=float("nan"), refine=0.0):
    """(lo, hi): -Phi(lo) > 0 proved (rigorous positive-definiteness test), hi = mu_est (1 + rtol) an
    upper end of mu_1 from the pencil's eigenvalue estimate (a computed eigenvalue of the pencil, so
    never below mu_1 up to its tolerance), not a proof.

    The proof's resolution is finite: -Phi(lambda), scaled to unit diagonal, must exceed the
    factorisation's backward-error bound, which for a stiff model needs lambda a fraction of a
    percent below mu_1. So the first probe is mu_est (1 - rtol); where it is not proved, the next
    probe backs off to where the scaled matrix's smallest eigenvalue, (mu_1 - lambda) g with g the
    Rayleigh quotient of the scaled P along mu_1's eigenvector x_est, clears twice the test's shift
    plus the failed factorisation's error bound, and by `grow` times the last step beyond that. One to
    three factorisations instead of a bisection to rtol. The first probe already backs off by the
    error bound `err_est` of a like factorisation (the pencil's shift's) where it is known.
    `estimate`: a rough mu_1 (the modal surrogate's) for the pencil's shift. refine > 1: then bisect
    the back-off (geometrically) between the last one not proved and the proved one until their ratio
    is below `refine`: the proof's own resolution, at a few more factorisations."""
    if mu_est is None:
        w, X, err_est = pencil_eigs(lin, p, 1, vectors=True, estimate=estimate)
        mu_est, x_est = float(w[0]), X[:, 0]
    SPA, P = sym_PA(lin, p), lyapunov_matrix(lin, p)
    scale = max(abs(mu_est), 1e-12)
    hi = mu_est + rtol * scale
    g = 0.0                                      # without the eigenvector: geometric back-off only
    if x_est is not None:
        x = np.asarray(x_est, float).ravel()
        s = 1.0 / np.sqrt(np.maximum(np.abs((SPA + mu_est * P).diagonal()), 1e-300))
        xh = x / s                               # the eigenvector in the unit-diagonal coordinates
        g = float(x @ (P @ x)) / max(float(xh @ xh), 1e-300)
    delta, shift = rtol * scale, 1e-9
    if np.isfinite(err_est):
        # the pencil's shift was factored with the same sparsity: its error bound predicts this one's
        shift = max(shift, 1.5 * err_est)
        if g > 0:
            delta = max(delta, 2.0 * (shift + err_est) / g)

    def proved(lam):
        # rigorous: an all-positive-pivot factorisation of a nearly singular indefinite matrix is not
        # evidence by itself (its growth can hide a negative eigenvalue); the bound must be below the shift
        try:
            return is_positive_definite(-(SPA + lam * P), rigorous=True, shift_rel=shift)
        except Undecided:                        # the factorisation broke down: not proved
            return False, None

    failed = 0.0                                 # the largest back-off not proved
    for _ in range(max_probes):
        lo = mu_est - delta
        ok, f = proved(lo)
        if ok:
            # refine: the proof's resolution lies between the failed and the proved back-off
            while refine > 1.0 and delta > refine * max(failed, rtol * scale):
                mid = math.sqrt(delta * max(failed, rtol * scale))
                if proved(mu_est - mid)[0]:
                    delta, lo = mid, mu_est - mid
                else:
                    failed = mid
            return lo, hi
        failed = delta
        ferr = f.err if f is not None else shift
        shift = max(shift, 1.5 * ferr)
        need = 2.0 * (shift + ferr) / g if g > 0 else 0.0
        delta = max(grow * delta, need) if need <= delta else need
    raise Undecided(f"the open-loop rate of {as_lyapunov(p).describe()}: no rate up to {delta:.3g} below the "
                    f"pencil's estimate {mu_est:.6g} was proved (-Phi(lambda) > 0)")


def threshold(test, lo, hi, tol, f_lo=None, f_hi=None, est=None):
    """Bracket the threshold of a test that passes below it and fails above it to width `tol`:
    returns (lo, hi), the test passing at lo and failing at hi (given so on entry).

    test(lam) -> (passes, margin): margin a continuous measure that is negative where the test
    passes, or None where it is not defined. Brent's method (scipy's brentq: inverse quadratic
    interpolation safeguarded by bisection) on asinh(margin / s), s the first passing margin's size (a
    log-like scale: the margin can grow by orders of magnitude past the threshold); where a margin is missing, the probe
    counts as a large positive one (a failing test), and where it disagrees with the test's verdict
    the verdict decides. The bracket returned is the largest passing and the smallest failing
    probe. `est` (inside the bracket) is probed first to narrow the bracket Brent starts from."""
    from scipy.optimize import brentq

    # margins are compressed by asinh(f / s), s the first one's size: a margin blows up towards a pencil
    # eigenvalue (the reduction's S = R^-1), which would stall the interpolation on the other side
    big = 40.0                             # the squashed value of a missing or disagreeing margin
    sc = [abs(f_lo) if f_lo is not None and f_lo < 0 else None]
    ends = {"lo": lo, "hi": hi}

    def squash(f):
        if sc[0] is None and f < 0:
            sc[0] = -f
        if sc[0] is None:                  # no passing margin yet to scale by: a failing one counts as large
            return big
        return float(np.arcsinh(f / sc[0]))

    def probe(x):
        ok, f = test(x)
        if ok:
            ends["lo"] = max(ends["lo"], x)
        else:
            ends["hi"] = min(ends["hi"], x)
        if f is None or (f < 0) != ok:
            return -big if ok else big
        return squash(f)

    a = squash(f_lo) if f_lo is not None and f_lo < 0 else -big       # the ends' squashed margins
    b = squash(f_hi) if f_hi is not None and f_hi > 0 else big
    if est is not None and lo < est < hi and hi - lo > tol:
        g = probe(est)
        if g < 0:
            lo, a = est, g
        else:
            hi, b = est, g
    if hi - lo <= tol:
        return ends["lo"], ends["hi"]
    vals = {lo: a, hi: b}
    try:
        brentq(lambda x: vals[x] if x in vals else probe(x), lo, hi, xtol=tol / 2, rtol=4 * np.finfo(float).eps,
               maxiter=200)
    except RuntimeError:
        pass
    # Brent stops on its own estimate; close the bracket to tol by bisection where it is still wider
    while ends["hi"] - ends["lo"] > tol:
        probe(0.5 * (ends["lo"] + ends["hi"]))
    return ends["lo"], ends["hi"]


# ----------------------------------------------------------------------------------------------
# The reduced (exact) feasibility test and the largest rate
# ----------------------------------------------------------------------------------------------
@dataclass
class ReducedTest:
    """Result of the exact test (i) + (ii) at one lambda (see the module docstring)."""

    lam: float
    feasible: bool
    cond_i: bool
    cond_ii: bool
    pos_phi: int
    pos_R: int
    S_hat: np.ndarray | None      # S in scaled coordinates (q x q)
    sG: np.ndarray | None         # L_hat = diag(sG) L diag(sF)
    sF: np.ndarray | None
    m: int
    r: int
    reason: str
    details: dict = field(default_factory=dict)

    def to_hat(self, L):
        return self.sG[:, None] * np.asarray(L) * self.sF[None, :]

    def from_hat(self, Lh):
        return np.asarray(Lh) / self.sG[:, None] / self.sF[None, :]


def _normalised_N(f, G, F):
    Gh, Fh = f.scale[:, None] * G, f.scale[:, None] * F
    sG, sF = np.linalg.norm(Gh, axis=0), np.linalg.norm(Fh, axis=0)
    if np.any(sG == 0) or np.any(sF == 0):
        raise ValueError("a column of G = P B or of F = W is zero")
    Nh = np.hstack([Gh / sG, Fh / sF])
    sv = np.linalg.svd(Nh, compute_uv=False)
    if sv[-1] < 1e-10 * sv[0]:
        raise ValueError("N = [P B, W] is (numerically) rank deficient: the reformulation needs "
                         "independent actuator directions and basis vectors")
    return Nh, sG, sF


def reduced_test_phi(Phi, G, F, lam=float("nan"), rel_tol=None, factorization=None, **kw):
    """The exact test of Phi + G L F^T + F L^T G^T < 0 for some L (conditions (i), (ii)).
    `factorization`: a :class:`Factorization` of Phi made otherwise (e.g. through a Schur
    complement, warpsoft.control.sampled), used instead of factoring Phi (which may then be None)."""
    m, r = G.shape[1], F.shape[1]
    try:
        f = factorization if factorization is not None else factor_symmetric(Phi, **kw)
    except Undecided as e:
        return ReducedTest(lam, False, False, False, -1, -1, None, None, None, m, r,
                           f"undecided: {e}")
    if f.zero:
        return ReducedTest(lam, False, False, False, f.pos, -1, None, None, None, m, r,
                           "Phi(lambda) is singular (a pencil eigenvalue sits at lambda)")
    Nh, sG, sF = _normalised_N(f, G, F)
    Rh = Nh.T @ f.refined_solve(Nh)[0]      # iterative refinement: R must be accurate at the set's thin edge
    Rh = 0.5 * (Rh + Rh.T)
    wR, VR = np.linalg.eigh(Rh)
    # numerical singularity only: R is legitimately ill-conditioned next to a pencil eigenvalue
    # (a rank-one part ~ 1/(lambda - mu)), which does not spoil S = R^-1 or the sign count
    if rel_tol is None:
        rel_tol = 64 * len(wR) * _U
    tol = rel_tol * np.max(np.abs(wR))
    details = dict(err=f.err, method=f.method, R_eigs=wR.tolist())
    if np.any(np.abs(wR) <= tol):
        return ReducedTest(lam, False, False, False, f.pos, -1, None, sG, sF, m, r,
                           "N^T Phi^-1 N is singular: condition (i) fails", details)
    pos_R = int(np.sum(wR > 0))
    cond_i = pos_R == f.pos
    Sh = (VR / wR) @ VR.T
    Sh = 0.5 * (Sh + Sh.T)
    e11 = np.linalg.eigvalsh(Sh[:m, :m]).max()
    e22 = np.linalg.eigvalsh(Sh[m:, m:]).max()
    cond_ii = bool(e11 < 0 and e22 < 0)
    details.update(S11_max_eig=float(e11), S22_max_eig=float(e22))
    if not cond_i:
        reason = (f"condition (i) fails: Phi has {f.pos} positive eigenvalue(s), "
                  f"N^T Phi^-1 N has {pos_R}")
    elif not cond_ii:
        reason = "condition (ii) fails: S_11 or S_22 is not negative definite"
    else:
        reason = "feasible"
    return ReducedTest(lam, bool(cond_i and cond_ii), bool(cond_i), cond_ii, f.pos, pos_R, Sh,
                       sG, sF, m, r, reason, details)


def reduced_test(lin, W, p, lam, **kw):
    """Exact test: is there L with sym(P A_cl) + lambda P < 0 (eq. 37, or 31 for the energy)?"""
    lyap = as_lyapunov(p)
    if lyap.is_energy:
        raise ValueError("the reformulation does not apply to the energy design (Phi is singular); "
                         "use energy_design")
    return reduced_test_phi(phi(lin, lyap, lam), lyap.PB(lin), np.asarray(W, float),
                            lam=lam, **kw)


def _margin(t):
    """The reduced test's continuous margin: max eig of S_11, S_22 (negative where feasible), or None
    where condition (i) fails (S is not the reduction's there)."""
    if not t.cond_i or "S11_max_eig" not in t.details:
        return None
    return max(t.details["S11_max_eig"], t.details["S22_max_eig"])


@dataclass
class MaxDecay:
    """lambda* = sup of the certified rates: lower <= lambda* <= upper; lower is certified."""

    lower: float
    upper: float
    open_loop: float
    mus: np.ndarray
    history: list
    open_loop_upper: float = float("nan")

    @property
    def lam(self):
        return self.lower


def max_decay(lin, W, eps, rtol=1e-4, mus=None, open_loop=None, estimate=None, open_loop_estimate=None):
    """The largest rate lambda* that any gain L certifies with P_eps fixed (exact bisection).

    All lambda < mu_1 are feasible (L = 0, proved by a factorisation in
    :func:`open_loop_decay`); lambda >= mu_{min(m,r)+1} is impossible. The first probe is just
    above mu_1 (where lambda* usually sits: the gain barely moves the certified rate), then
    :func:`threshold` on the exact test :func:`reduced_test` to relative width rtol (its margin: the
    largest eigenvalue of the reduction's S_11 and S_22 blocks, negative where feasible), from
    `estimate` (e.g. the modal surrogate's lambda*) when it is given. `open_loop`: mu_1's bracket
    (lo, hi) when it is already proved (a refinement of an earlier result); `open_loop_estimate`: a
    rough mu_1 for the pencil's shift (:func:`pencil_eigs`).
    """
    W = np.asarray(W, float)
    m = system_matrices(lin)[3].shape[0]
    r = W.shape[1]
    k = min(m, r) + 1
    x1, err1 = None, float("nan")
    if mus is None:
        mus, X, err1 = pencil_eigs(lin, eps, k + 1, vectors=True, estimate=open_loop_estimate)
        x1 = X[:, 0]
    if open_loop is None:
        open_loop = _open_loop_bracket(lin, eps, min(rtol, 1e-6), mu_est=float(mus[0]), x_est=x1, err_est=err1)
    mu1_lo, mu1_hi = open_loop
    mus = np.array(mus, float)
    mus[0] = 0.5 * (mu1_lo + mu1_hi)
    scale = max(abs(mus[0]), 1e-12)
    history = []

    def test(lam):
        # keep away from the pencil eigenvalues, where Phi is singular
        for mu in mus:
            if abs(lam - mu) < 1e-8 * scale:
                lam = mu + 2e-8 * scale
        t = reduced_test(lin, W, eps, lam)
        history.append((lam, t.feasible, t.reason))
        return t.feasible, _margin(t)

    lo, f_lo, f_hi = mu1_lo, None, None
    hi = float(mus[k - 1]) if len(mus) >= k else np.inf
    probe = mu1_hi + max(rtol, 1e-7) * scale
    if not np.isfinite(hi) or probe < hi:
        ok, f = test(probe)
        if not ok:
            hi, f_hi = probe, f
        else:
            lo, f_lo = probe, f
            # a computed mu_k is an eigenvalue of the pencil, so at or above the true one: no gain certifies
            # it and it needs no test; without one, expand until a probe fails
            if not np.isfinite(hi):
                hi = lo + scale
                while True:
                    ok, f = test(hi)
                    if not ok:
                        f_hi = f
                        break
                    lo, hi, f_lo = hi, hi + 2 * (hi - lo), f
    lo, hi = threshold(test, lo, hi, rtol * max(abs(lo), scale), f_lo, f_hi,
                       est=estimate if estimate is not None and estimate > lo else None)
    return MaxDecay(float(lo), float(hi), float(mu1_lo), mus, history, float(mu1_hi))


# ----------------------------------------------------------------------------------------------
# Objectives over the certified set (small SDPs)
# ----------------------------------------------------------------------------------------------
def solve_gain_lmi(S_hat, m, r, to_true, objective="min_gain", target_hat=None, gain_bound=None,
                   tau_rel=1e-3, solver="CLARABEL"):
    """Pick L_hat in {S_hat + J(L_hat) <= -tau I} by a convex objective (small SDP).

    S_hat: q x q (scaled); to_true(Lh_expr_or_array) maps scaled -> true gain (elementwise
    scaling, works on cvxpy expressions). objective: "min_gain" (min ||L||_F), "nearest" (min
    ||L - target||_F; target_hat is the target's *true* gain here), "gain_bound" (max depth tau
    subject to ||L||_2 <= gain_bound). gain_bound also constrains the other objectives.
    tau = tau_rel * tau_max, with tau_max = min(-eig_max(S_11), -eig_max(S_22)) the deepest
    depth (attained by L_hat = -S_12). Returns (L_hat, info).
    """
    import cvxpy as cp

    q = m + r
    S11, S22, S12 = S_hat[:m, :m], S_hat[m:, m:], S_hat[:m, m:]
    tau_max = float(min(-np.linalg.eigvalsh(S11).max(), -np.linalg.eigvalsh(S22).max()))
    if tau_max <= 0:
        raise LMIInfeasible("the certified set is empty at this lambda (S_11 or S_22 not < 0)")
    tau = tau_rel * tau_max

    def depth(Lh):
        J = np.zeros((q, q))
        J[:m, m:] = Lh
        J[m:, :m] = Lh.T
        return -np.linalg.eigvalsh(S_hat + J).max()

    Lh = cp.Variable((m, r))
    J = cp.bmat([[np.zeros((m, m)), Lh], [Lh.T, np.zeros((r, r))]])
    Ltrue = to_true(Lh)
    cons = []
    t = None
    if objective == "gain_bound":
        if gain_bound is None:
            raise ValueError("objective='gain_bound' needs gain_bound=")
        t = cp.Variable()
        cons.append(S_hat + J << -t * np.eye(q))
        obj = cp.Maximize(t)
    else:
        cons.append(S_hat + J << -tau * np.eye(q))
        if objective == "min_gain":
            obj = cp.Minimize(cp.norm(Ltrue, "fro"))
        elif objective == "nearest":
            if target_hat is None:
                raise ValueError("objective='nearest' needs target=")
            obj = cp.Minimize(cp.norm(Ltrue - target_hat, "fro"))
        else:
            raise ValueError(f"unknown objective {objective!r}")
    if gain_bound is not None:
        cons.append(cp.sigma_max(Ltrue) <= gain_bound)
    # exact shortcuts: L = 0 / L = target already certified
    if objective == "min_gain" and depth(np.zeros((m, r))) >= tau:
        return np.zeros((m, r)), dict(status="L = 0 is certified (exact)", tau=tau,
                                      tau_max=tau_max, depth=depth(np.zeros((m, r))))
    prob = cp.Problem(obj, cons)
    try:
        prob.solve(solver=solver)
    except cp.error.SolverError as e:
        bound = f"no certified gain with ||L||_2 <= {gain_bound:g} was found at this lambda: " if gain_bound else ""
        raise LMIInfeasible(f"{bound}the gain SDP failed ({e})") from e
    if prob.status not in ("optimal", "optimal_inaccurate") or Lh.value is None:
        if gain_bound is not None:
            raise LMIInfeasible(f"no certified gain with ||L||_2 <= {gain_bound:g} at this "
                                f"lambda (SDP status {prob.status})")
        raise LMIInfeasible(f"the gain SDP returned {prob.status}")
    Lv = np.array(Lh.value)
    # safeguard: move towards the deepest point -S_12 until strictly inside
    need = tau if objective != "gain_bound" else 0.5 * max(float(t.value), 0.0)
    if objective == "gain_bound" and float(t.value) <= 0:
        raise LMIInfeasible(f"no certified gain with ||L||_2 <= {gain_bound:g} at this lambda")
    gain_norm = lambda Lh: float(np.linalg.norm(to_true(Lh), 2))
    Lv, blend = deepen_gain(Lv, -S12, depth, 0.5 * need, gain_norm, gain_bound)
    return Lv, dict(status=prob.status, tau=tau, tau_max=tau_max, depth=depth(Lv), blend=blend)


def deepen_gain(L, L_deep, depth, need, gain_norm=None, gain_bound=None,
                blends=(1e-6, 1e-4, 1e-3, 1e-2, 0.1, 0.5, 1.0)):
    """The SDP's safeguard: L itself if depth(L) >= need, else the first (1 - b) L + b L_deep of
    `blends` that is (L_deep: the set's deepest point) and, with gain_bound, keeps gain_norm
    within the bound (to the SDP's accuracy, 1e-6 relative, or L's own norm if that is larger).
    Returns (gain, b); raises LMIInfeasible when no blend is both deep enough and within the
    bound (an inaccurate SDP solution near a tight bound)."""
    if depth(L) >= need:
        return L, 0.0
    limit = None if gain_bound is None else max(gain_bound * (1 + 1e-6), gain_norm(L))

    def fits(Lb):
        return limit is None or gain_norm(Lb) <= limit

    for b in blends:
        Lb = (1 - b) * L + b * L_deep
        if depth(Lb) >= need and fits(Lb):
            return Lb, b
    raise LMIInfeasible(f"the gain SDP's solution is not certified deep enough (depth {depth(L):.3g} < {need:.3g})"
                        + ("" if gain_bound is None else
                           f" and moving it deeper breaks ||L||_2 <= {gain_bound:g}: loosen gain_bound or lambda"))


def reduced_gain(test, objective="min_gain", target=None, gain_bound=None, tau_rel=1e-3):
    """A certified gain (true units, m x r) from a feasible :class:`ReducedTest`."""
    if not test.feasible:
        raise LMIInfeasible(f"no gain certifies lambda = {test.lam:g}: {test.reason}")
    scl = 1.0 / np.outer(test.sG, test.sF)
    import cvxpy as cp

    def to_true(Lh):
        return cp.multiply(Lh, scl) if isinstance(Lh, cp.Expression) else Lh * scl
    tgt = None if target is None else np.asarray(target, float)
    if tgt is not None and tgt.shape != (test.m, test.r):
        raise ValueError(f"target has shape {tgt.shape}, expected {(test.m, test.r)}")
    if objective == "nearest" and tgt is not None:
        Th = test.to_hat(tgt)
        J = np.zeros((test.m + test.r,) * 2)
        J[:test.m, test.m:] = Th
        J[test.m:, :test.m] = Th.T
        tau_max = float(min(-np.linalg.eigvalsh(test.S_hat[:test.m, :test.m]).max(),
                            -np.linalg.eigvalsh(test.S_hat[test.m:, test.m:]).max()))
        inside = -np.linalg.eigvalsh(test.S_hat + J).max() >= tau_rel * tau_max
        if inside and (gain_bound is None or np.linalg.norm(tgt, 2) <= gain_bound):
            return tgt.copy(), dict(status="the target is certified (exact)", tau_max=tau_max)
    Lh, info = solve_gain_lmi(test.S_hat, test.m, test.r, to_true, objective, tgt, gain_bound,
                              tau_rel)
    return test.from_hat(Lh), info


# ----------------------------------------------------------------------------------------------
# The energy design (31): added damping only
# ----------------------------------------------------------------------------------------------
def energy_design(lin, Wv, theta=0.05, objective="min_gain", target_v=None, gain_bound=None,
                  tau_rel=1e-3):
    """Velocity gain L_v (m x r_v) with 2(1 - theta) D - (H^T L_v Wv^T + Wv L_v^T H) > 0.

    This is all that eq. (31) can certify (see the module docstring): V' = -v^T (2D -
    sym(H^T L_v Wv^T)) v <= -2 theta v^T D v, no rate, L_d = 0. Reduced exactly like (37):
    Phi_e = -2(1 - theta) D < 0, N = [H^T, Wv], S_e = (N^T Phi_e^-1 N)^-1 < 0.
    """
    M, K, D, H = system_matrices(lin)
    Phi_e = (-2.0 * (1.0 - theta)) * D
    t = reduced_test_phi(Phi_e, H.T.toarray(), np.asarray(Wv, float), lam=0.0)
    if not t.feasible:
        raise LMIInfeasible(f"energy design: {t.reason} (is D positive definite?)")
    return reduced_gain(t, objective, target_v, gain_bound, tau_rel)


# ----------------------------------------------------------------------------------------------
# The independent closed-loop check
# ----------------------------------------------------------------------------------------------
@dataclass
class ClosedLoopCheck:
    ok: bool
    lam: float
    margin: float
    method: str
    details: dict


def _pa_independent(lin, p):
    """P A assembled as P[:, v] M^-1 [-D, -K] + P[:, d] [I, 0] (M^-1 cancels: P[:, v] = s [M; c M])."""
    M, K, D, H = system_matrices(lin)
    n = M.shape[0]
    I = sp.identity(n, format="csr")
    Cv, Pd = as_lyapunov(p).P_columns(lin)
    PA = Cv @ sp.hstack([-D, -K]) + Pd @ sp.hstack([I, sp.csr_matrix((n, n))])
    PB = Cv @ H.T
    return sp.csr_matrix(PA), sp.csc_matrix(PB)


def dense_closed_loop_matrix(lin, L, W):
    """Dense A_cl = A + B L W^T with A and B built from M^-1 explicitly (small n only: cross-checks)."""
    M, K, D, H = (a.toarray() for a in system_matrices(lin))
    n = M.shape[0]
    Mi = np.linalg.inv(M)
    A = np.block([[-Mi @ D, -Mi @ K], [np.eye(n), np.zeros((n, n))]])
    B = np.vstack([Mi @ H.T, np.zeros((n, H.shape[0]))])
    return A + B @ np.atleast_2d(L) @ np.asarray(W, float).T


def _dense_closed_loop(lin, eps, L, W):
    """Dense A_cl^T P + P A_cl and P, with A built from M^-1 explicitly (small n only)."""
    Acl = dense_closed_loop_matrix(lin, L, W)
    P = lyapunov_matrix(lin, eps).toarray()
    return Acl.T @ P + P @ Acl, P


def check_extended(lin, W, L, eps, lam, margin, dense_max=800, shift_rel=None):
    """Independent certificate of eq. (37): A_cl^T P + P A_cl + (lam + margin) P < 0.

    The sparse part -(sym(P A) + (lam + margin) P) is assembled afresh from M, K, D (without the
    formula used by the design), the feedback -(P B L W^T + W L^T B^T P) enters as a low-rank
    term (rank <= 2 min(m, r)) and the definiteness is decided by :func:`pd_plus_lowrank`. For
    2n <= dense_max it is cross-checked by a dense eigen-decomposition of A_cl^T P + P A_cl with
    A formed from M^-1, and the exact closed-loop rate of V is reported.
    """
    W = np.asarray(W, float)
    L = np.atleast_2d(np.asarray(L, float))
    PA, PB = _pa_independent(lin, eps)
    P = lyapunov_matrix(lin, eps)
    lt = lam + margin
    A0 = -(PA + PA.T + lt * P)
    ok, det = pd_minus_feedback(A0, PB, W, L, shift_rel=1e-9 if shift_rel is None else shift_rel)
    method = ("sparse LDL^T inertia of -(sym(P A) + (lambda+margin) P) (no pivoting, "
              "backward-error-bounded shift) + bordered/Haynsworth low-rank update for the "
              "feedback P B L W^T")
    n2 = P.shape[0]
    if n2 <= dense_max:
        X, Pd = _dense_closed_loop(lin, eps, L, W)
        X = 0.5 * (X + X.T)
        # closed-loop rate of V: smallest eigenvalue of (-X, P)
        rate = float(sla.eigh(-X, Pd, eigvals_only=True, subset_by_index=[0, 0])[0])
        det["dense_closed_loop_rate"] = rate
        det["dense_agrees"] = bool((rate > lt) == ok)
        method += "; cross-checked by a dense eigen-decomposition (A from M^-1)"
        if (rate > lt) != ok and abs(rate - lt) > 1e-6 * max(abs(lt), 1e-12):
            ok = False
            det["disagreement"] = True
    return ClosedLoopCheck(bool(ok), float(lam), float(margin), method, det)


def check_energy(lin, Wv, Lv, Ld, theta, dense_max=800):
    """Independent certificate of eq. (31): L_d = 0 and 2(1 - theta) D - sym(H^T L_v Wv^T) > 0."""
    M, K, D, H = system_matrices(lin)
    Lv = np.atleast_2d(np.asarray(Lv, float))
    Wv = np.asarray(Wv, float)
    m, rv = Lv.shape
    Ld_zero = bool(Ld is None or np.all(np.asarray(Ld) == 0))
    A0 = 2.0 * (1.0 - theta) * D
    ok, det = pd_minus_feedback(A0, sp.csc_matrix(H.T), Wv, Lv)
    method = ("L_d == 0 exactly; sparse LDL^T of 2(1-theta) D + bordered/Haynsworth low-rank "
              "update for the velocity feedback")
    if D.shape[0] <= dense_max:
        Xd = 2.0 * D.toarray() - (H.T @ Lv @ Wv.T + Wv @ Lv.T @ H).astype(float)
        Xd = 0.5 * (Xd + Xd.T)
        w = sla.eigh(Xd, 2.0 * D.toarray(), eigvals_only=True, subset_by_index=[0, 0])[0]
        det["dense_damping_fraction"] = float(w)   # largest theta with X >= 2 theta D
        method += "; cross-checked densely"
    det["L_d_zero"] = Ld_zero
    return ClosedLoopCheck(bool(ok and Ld_zero), 0.0, float(theta), method, det)


# ----------------------------------------------------------------------------------------------
# The direct full-size LMI (cvxpy; small models only)
# ----------------------------------------------------------------------------------------------
def _sdp_solver():
    import cvxpy as cp
    return "CVXOPT" if "CVXOPT" in cp.installed_solvers() else "SCS"


def _solve(prob, solver, scs_eps=1e-7):
    """Solve with CVXOPT (interior point) or SCS; a CVXOPT failure falls back to SCS."""
    import cvxpy as cp
    if solver == "CVXOPT":
        try:
            prob.solve(solver="CVXOPT", abstol=1e-9, reltol=1e-9, feastol=1e-9)
            if prob.status in ("optimal", "optimal_inaccurate", "infeasible"):
                return prob.status
        except cp.error.SolverError:
            pass
        solver = "SCS"
    if solver == "SCS":
        prob.solve(solver="SCS", eps_abs=scs_eps, eps_rel=scs_eps, max_iters=200000)
    else:
        prob.solve(solver=solver)
    return prob.status


def _full_scaled(lin, W, eps):
    P = lyapunov_matrix(lin, eps)
    s = 1.0 / np.sqrt(P.diagonal())
    S = sp.diags(s)
    PA = (S @ sym_PA(lin, eps) @ S).toarray()
    Ph = (S @ P @ S).toarray()
    G = s[:, None] * input_matrix(lin, eps)
    F = s[:, None] * np.asarray(W, float)
    return PA, Ph, G, F


def full_max_decay(lin, W, eps, solver=None, max_size=800):
    """The direct LMI (37): maximise lambda s.t. sym(P A) + lambda P + G L W^T + W L^T G^T <= 0.

    P fixed makes lambda enter linearly, so the largest rate is one SDP (2n x 2n constraint,
    m r + 1 unknowns), solved in the congruence-scaled coordinates diag(P)^-1/2. Returns
    (lambda, L, status). Small models only (2n <= max_size).
    """
    import cvxpy as cp
    if 2 * system_matrices(lin)[0].shape[0] > max_size:
        raise ValueError("the direct full-size LMI is for small models only; use method='reduced'")
    PA, Ph, G, F = _full_scaled(lin, W, eps)
    m, r = G.shape[1], F.shape[1]
    L = cp.Variable((m, r))
    lam = cp.Variable()
    T = G @ L @ F.T
    X = PA + lam * Ph + T + T.T
    prob = cp.Problem(cp.Maximize(lam), [0.5 * (X + X.T) << 0])
    solver = solver or _sdp_solver()
    status = _solve(prob, solver)
    if lam.value is None:
        raise LMIInfeasible(f"the full-size SDP returned {status}")
    return float(lam.value), np.array(L.value), status


def full_feasible(lin, W, eps, lam, solver=None, max_size=800):
    """Direct LMI feasibility at a fixed lambda: max t s.t. Phi(lam) + sym(G L W^T) <= -t P.

    Returns (t, L): feasible (strictly) iff t > 0 (up to the solver's accuracy)."""
    import cvxpy as cp
    PA, Ph, G, F = _full_scaled(lin, W, eps)
    m, r = G.shape[1], F.shape[1]
    L = cp.Variable((m, r))
    t = cp.Variable()
    T = G @ L @ F.T
    X = PA + lam * Ph + T + T.T + t * Ph
    prob = cp.Problem(cp.Maximize(t), [0.5 * (X + X.T) << 0, t <= 1.0 + abs(lam)])
    status = _solve(prob, solver or _sdp_solver())
    if t.value is None:
        raise LMIInfeasible(f"the full-size SDP returned {status}")
    return float(t.value), np.array(L.value)


def full_design(lin, W, eps, lam, objective="min_gain", target=None, gain_bound=None,
                solver=None, slack=0.01):
    """A gain from the direct LMI at lambda (2n x 2n constraint; small models only).

    The constraint is Phi(lam (1 + slack)) + sym(G L W^T) <= 0 (a small lambda-slack keeps the
    solution strictly inside at lam). Objectives as in :func:`solve_gain_lmi`."""
    import cvxpy as cp
    PA, Ph, G, F = _full_scaled(lin, W, eps)
    m, r = G.shape[1], F.shape[1]
    L = cp.Variable((m, r))
    T = G @ L @ F.T
    lt = lam + slack * abs(lam) if lam else slack
    X = PA + lt * Ph + T + T.T
    # X << 0, or X << -t Ph for the most robust gain
    L_val, status = _solve_gain_sdp(L, -0.5 * (X + X.T), Ph, objective, target, gain_bound, solver,
                                    f"the full-size SDP at lambda = {lam:g}")
    return L_val, dict(status=status, solver=solver or _sdp_solver())


def _solve_gain_sdp(L, Y, Pnorm, objective, target, gain_bound, solver, what):
    """Solve over gains L with the LMI Y(L) >> 0 (or Y >> t Pnorm, t maximised, for objective
    'gain_bound'): the smallest ||L||_F or the nearest `target`, optionally ||L||_2 <= gain_bound."""
    import cvxpy as cp
    cons = []
    if objective == "gain_bound":
        if gain_bound is None:
            raise ValueError("objective='gain_bound' needs gain_bound=")
        t = cp.Variable()
        cons.append(Y >> t * Pnorm)
        obj = cp.Maximize(t)
    else:
        cons.append(Y >> 0)
        if objective == "min_gain":
            obj = cp.Minimize(cp.norm(L, "fro"))
        elif objective == "nearest":
            if target is None:
                raise ValueError("objective='nearest' needs target=")
            obj = cp.Minimize(cp.norm(L - np.asarray(target, float), "fro"))
        else:
            raise ValueError(f"unknown objective {objective!r}")
    if gain_bound is not None:
        cons.append(cp.sigma_max(L) <= gain_bound)
    status = _solve(cp.Problem(obj, cons), solver or _sdp_solver())
    if L.value is None or status not in ("optimal", "optimal_inaccurate"):
        raise LMIInfeasible(f"{what} returned {status}")
    return np.array(L.value), status


def full_energy_design(lin, Wv, theta=0.05, objective="min_gain", target_v=None, gain_bound=None,
                       solver=None):
    """The energy design as a direct n x n LMI (small models only; cross-check of
    :func:`energy_design`): 2(1 - theta) D - sym(H^T L_v Wv^T) >= 0 with an objective."""
    import cvxpy as cp
    M, K, D, H = system_matrices(lin)
    s = 1.0 / np.sqrt(D.diagonal())
    Dh = (sp.diags(s) @ D @ sp.diags(s)).toarray()
    Gh = s[:, None] * H.T.toarray()
    Fh = s[:, None] * np.asarray(Wv, float)
    m, rv = Gh.shape[1], Fh.shape[1]
    L = cp.Variable((m, rv))
    T = Gh @ L @ Fh.T
    X = 2.0 * (1.0 - theta) * Dh - T - T.T
    L_val, status = _solve_gain_sdp(L, 0.5 * (X + X.T), Dh, objective, target_v, gain_bound, solver,
                                    "the full-size energy LMI")
    return L_val, dict(status=status)
