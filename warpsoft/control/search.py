r"""Choosing the Lyapunov function's parameters (warpsoft.control.lyapunov) for a certificate.

The rate a member P(c, z_m, z_k) certifies is decided exactly on the full model, but searching
the parameters with exact tests would cost a sparse factorisation per trial. The search runs on a
*modal surrogate* instead (:func:`modal_surrogate`): the lowest modes of (K, M), their projected
damping and actuation and the reduced basis in their coordinates, plus synthetic decoupled modes
spanning the rest of the spectrum with the fitted Rayleigh damping (they stand for the stiff
modes, which the feedback hardly moves and whose slow roots tend to 1 / b). Its rates are dense
and cheap (tens of states). The surrogate only guides the search: every rate reported is then
decided on the full model.

:func:`choose_lyapunov` maximises the surrogate's open-loop rate (for ``open_loop_decay``) or the
largest rate any gain certifies (for a design), continuous or sampled at dt.
:func:`choose_eps` is the paper's one-parameter search over P_eps, kept for that family.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from threadpoolctl import threadpool_limits

from warpsoft.control import lmi
from warpsoft.control.lyapunov import Lyapunov, system_matrices
from warpsoft.errors import InvalidEps, LMIInfeasible, Undecided

__all__ = ["ModalSurrogate", "modal_surrogate", "rayleigh_fit", "choose", "choose_lyapunov", "LyapunovChoice",
           "choose_eps", "EpsChoice", "choose_fast_base", "surrogate_fast_basis",
           "surrogate_state_matrix"]

# surrogate size: computed modes and synthetic stiff modes
SURROGATE_MODES = 16
SURROGATE_SYNTHETIC = 16


@dataclass
class ModalSurrogate:
    """A small dense model standing in for the full one during the parameter search.

    lin: an object with M, K, D, H (dense, M = I: modal coordinates); F: the basis W in its
    coordinates (2k x r) or None; modes: the k computed modes' omega^2 [1/s^2]; rayleigh: (a, b)
    fitted; omega2_max: the bound on the largest omega^2 used for the synthetic modes."""

    lin: object
    F: np.ndarray | None
    omega2: np.ndarray
    rayleigh: tuple
    omega2_max: float


class _Small:
    def __init__(self, M, K, D, H):
        self.M, self.K, self.D, self.H = (sp.csr_matrix(a) for a in (M, K, D, H))
        self.n = self.M.shape[0]


def rayleigh_fit(lin):
    """(a, b) minimising ||D - a M - b K||_F (the model's own values when it records them)."""
    info = getattr(lin, "info", None) or {}
    if "rayleigh_mass" in info and "rayleigh_stiffness" in info:
        return float(info["rayleigh_mass"]), float(info["rayleigh_stiffness"])
    M, K, D, _ = system_matrices(lin)
    ip = lambda X, Y: float(X.multiply(Y).sum())
    G = np.array([[ip(M, M), ip(M, K)], [ip(K, M), ip(K, K)]])
    rhs = np.array([ip(D, M), ip(D, K)])
    a, b = np.linalg.lstsq(G, rhs, rcond=None)[0]
    return float(a), float(b)


def modal_surrogate(lin, W=None, k=SURROGATE_MODES, synthetic=SURROGATE_SYNTHETIC, V=None):
    """The :class:`ModalSurrogate` of `lin`: a Galerkin model on the span of its k lowest modes
    (one shift-invert Lanczos, or dense for small n), the actuation directions M^-1 H^T and the
    right basis V (n x r', the columns the feedback moves; optional), M-orthonormalised, with M, K,
    D and H projected; plus `synthetic` decoupled unactuated modes at omega^2 log-spaced from the
    k-th mode to a Gershgorin bound of the largest, damped by the fitted a + b omega^2: they stand
    for the rest of the spectrum, which the feedback hardly moves. W (2n x r): the reduced basis, in the surrogate's
    coordinates as F."""
    M, K, D, H = system_matrices(lin)
    n = M.shape[0]
    k = int(min(k, n - 1))
    if n <= 400:
        w, Phi = sla.eigh(K.toarray(), M.toarray(), subset_by_index=[0, k - 1])
    else:
        v0 = np.random.default_rng(0).standard_normal(n)
        w, Phi = spla.eigsh(K.tocsc(), k=k, M=M.tocsc(), sigma=0.0, which="LM", v0=v0)
        o = np.argsort(w)
        w, Phi = w[o], Phi[:, o]
    cols = [Phi, spla.splu(M.tocsc()).solve(H.T.toarray())]
    if V is not None:
        cols.append(np.asarray(V, float))
    Q = _m_orthonormal(np.hstack(cols), M)
    q = Q.shape[1]
    a, b = rayleigh_fit(lin)
    md = M.diagonal()
    if np.all(md > 0) and (M - sp.diags(md)).count_nonzero() == 0:
        w_max = float(np.max(np.asarray(abs(K).sum(axis=1)).ravel() / md))
    else:
        w_max = float(spla.eigsh(K.tocsc(), k=1, M=M.tocsc(), which="LA", return_eigenvectors=False)[0])
    w_syn = np.geomspace(max(w[-1], 1e-12), max(w_max, w[-1] * 1.0001), synthetic) if synthetic else np.zeros(0)
    d_syn = a + b * w_syn
    ks = q + w_syn.size
    Ks, Ds = np.zeros((ks, ks)), np.zeros((ks, ks))
    Ks[:q, :q], Ds[:q, :q] = Q.T @ (K @ Q), Q.T @ (D @ Q)
    Ks[q:, q:], Ds[q:, q:] = np.diag(w_syn), np.diag(d_syn)
    Hs = np.zeros((H.shape[0], ks))
    Hs[:, :q] = H @ Q
    small = _Small(np.eye(ks), 0.5 * (Ks + Ks.T), 0.5 * (Ds + Ds.T), Hs)
    F = None
    if W is not None:
        W = np.asarray(W, float)
        F = np.zeros((2 * ks, W.shape[1]))
        F[:q], F[ks:ks + q] = Q.T @ W[:n], Q.T @ W[n:]      # xi = W^T x, x = blkdiag(Q, Q) y
    return ModalSurrogate(small, F, w, (a, b), w_max)


def _m_orthonormal(X, M, tol=1e-10):
    """An M-orthonormal basis of span(X) (Gram-Schmidt twice, dropping dependent columns)."""
    out = []
    for j in range(X.shape[1]):
        x = X[:, j].astype(float).copy()
        nx = np.sqrt(x @ (M @ x))
        for _ in range(2):
            for qv in out:
                x -= (qv @ (M @ x)) * qv
        nn = np.sqrt(max(x @ (M @ x), 0.0))
        if nn > tol * max(nx, 1e-300):
            out.append(x / nn)
    return np.column_stack(out)


def _params(t, family):
    c = math.exp(t[0])
    if family == "P_c":
        return Lyapunov(c)
    return Lyapunov(c, float(t[1]) * c * c, float(t[2]))


def choose(rate, family="P_c+", n_grid=25, c_range=(1e-3, 1e4), maxiter=400, restarts=2, step=0.7):
    """Parameters of the family maximising ``rate(lyapunov)`` (a cheap rate, e.g. on the modal
    surrogate; -inf where P is not > 0): a log grid in c, then Nelder-Mead over
    (log c, z_m / c^2, z_k) for the "P_c+" family (log c only for "P_c"), restarted from its
    result with a fresh simplex of size `step`. Returns (Lyapunov, best rate, evaluations)."""
    from scipy.optimize import minimize

    if family not in ("P_c", "P_c+"):
        raise ValueError(f"unknown Lyapunov family {family!r}: use 'P_c' or 'P_c+'")
    evals = []

    def f(t):
        try:
            val = rate(_params(t, family))
        except (InvalidEps, LMIInfeasible, np.linalg.LinAlgError, ValueError):
            val = -np.inf
        evals.append((tuple(float(x) for x in t), float(val)))
        return -val if np.isfinite(val) else 1e300

    grid = np.geomspace(*c_range, n_grid)
    tz = [0.0, 0.0] if family == "P_c+" else []
    t = np.asarray(min(([math.log(c)] + tz for c in grid), key=f), float)
    ft = f(t)
    for _ in range(1 + restarts):
        simplex = np.vstack([t] + [t + step * e for e in np.eye(t.size)])
        res = minimize(f, t, method="Nelder-Mead",
                       options=dict(maxiter=maxiter, xatol=1e-5, fatol=1e-7, initial_simplex=simplex))
        if res.fun < ft - 1e-9 * abs(ft):
            t, ft = res.x, res.fun
        else:
            break
    return _params(t, family), -ft, evals


def _open_loop(sur, lyap):
    """(rate, P, sym(P A)) of `lyap` on the surrogate, dense; rate -inf where P is not > 0."""
    P, SPA = lyap.P(sur.lin).toarray(), lyap.sym_PA(sur.lin).toarray()
    if np.linalg.eigvalsh(P).min() <= 0:
        return -np.inf, P, SPA
    return float(sla.eigh(-SPA, P, eigvals_only=True, subset_by_index=[0, 0])[0]), P, SPA


def surrogate_open_loop_rate(sur, lyap):
    """The open-loop rate of `lyap` on the surrogate (dense pencil; -inf where P is not > 0)."""
    return _open_loop(sur, lyap)[0]


def _dense_feasible(Phi, N, m):
    """The exact reduced test (conditions (i) and (ii), warpsoft.control.lmi.reduced_test_phi) on a
    small dense Phi: is there L with Phi + sym(N[:, :m] L N[:, m:]^T) < 0?"""
    d = np.abs(np.diag(Phi))
    s = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))
    w, V = np.linalg.eigh(Phi * s[:, None] * s[None, :])
    if np.min(np.abs(w)) <= 1e-12 * np.max(np.abs(w)):
        return False
    Nh = s[:, None] * N
    Nh = Nh / np.linalg.norm(Nh, axis=0)
    Y = V.T @ Nh
    R = (Y / w[:, None]).T @ Y
    wR, VR = np.linalg.eigh(0.5 * (R + R.T))
    if np.min(np.abs(wR)) <= 1e-12 * np.max(np.abs(wR)) or int(np.sum(wR > 0)) != int(np.sum(w > 0)):
        return False
    S = (VR / wR) @ VR.T
    return bool(np.linalg.eigvalsh(S[:m, :m]).max() < 0 and np.linalg.eigvalsh(S[m:, m:]).max() < 0)


def surrogate_max_rate(sur, lyap, dt=None, rtol=1e-3):
    """The largest rate any gain certifies with `lyap` on the surrogate (continuous, or sampled at
    dt), by bisection of the dense exact test; -inf where P is not > 0."""
    mu1, P, SPA = _open_loop(sur, lyap)
    if not np.isfinite(mu1):
        return -np.inf
    PB, F = lyap.PB(sur.lin), sur.F
    m = PB.shape[1]
    if dt is None:
        N = np.hstack([PB, F])
        phi = lambda lam: SPA + lam * P
        lo = mu1
    else:
        if mu1 <= -1.0 / dt:
            return -np.inf
        N = np.hstack([np.vstack([np.zeros_like(PB), dt * PB]), np.vstack([F, F])])

        def phi(lam):
            rho2 = math.exp(-lam * dt)
            g = 1.0 - rho2
            return np.block([[-rho2 * P, g * P], [g * P, g * P + dt * SPA]])
        lo = math.log1p(dt * mu1) / dt
    ok = lambda lam: _dense_feasible(phi(lam), N, m)
    step = max(abs(lo), 1.0)
    hi = lo + step
    while ok(hi):
        lo, hi = hi, hi + 2.0 * (hi - lo)
        if hi > 1e6:
            return hi
    while hi - lo > rtol * max(abs(lo), 1.0):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


@dataclass
class LyapunovChoice:
    """Result of :func:`choose_lyapunov`: the member, its surrogate rate, the search's record."""

    lyapunov: Lyapunov
    surrogate_rate: float
    objective: str
    evaluations: int
    seconds: float
    surrogate: dict
    open_loop_rate: float = float("nan")     # the member's open-loop rate on the surrogate

    def as_dict(self):
        return dict(lyapunov=self.lyapunov.as_dict(), surrogate_rate=self.surrogate_rate, objective=self.objective,
                    evaluations=self.evaluations, seconds=self.seconds, surrogate=self.surrogate,
                    surrogate_open_loop_rate=self.open_loop_rate)


def choose_lyapunov(lin, W=None, dt=None, family="P_c+", closed_loop=None, surrogate=None, V=None):
    """The family member with the best certified rate on the modal surrogate.

    closed_loop (default: whether W is given): maximise the largest rate any gain L on the basis W
    certifies (a design), else the open-loop rate (L = 0). dt: the sampled loop at that step
    [s] (closed loop only; the open-loop sampled rate is a monotone function of the continuous
    one). family: "P_c+" (c, z_m, z_k; default) or "P_c" (c only). V: the right basis
    (n x r', e.g. [Vv, Vd]) added to the surrogate's Galerkin space.
    """
    t0 = time.perf_counter()
    closed_loop = (W is not None) if closed_loop is None else bool(closed_loop)
    if closed_loop and W is None:
        raise ValueError("choose_lyapunov(closed_loop=True) needs the reduced basis W")
    sur = surrogate or modal_surrogate(lin, W, V=V)
    with threadpool_limits(limits=1):      # tens-of-states dense algebra: threads only cost here
        lyap, best, ev, objective = _search(sur, closed_loop, dt, family)
    if not np.isfinite(best):
        raise LMIInfeasible(f"no member of the {family} Lyapunov family certifies a rate on this model's modal "
                            "surrogate (is the model stable, with M, K > 0 and D >= 0?)")
    info = dict(modes=int(sur.omega2.size), states=int(2 * sur.lin.n), rayleigh=list(sur.rayleigh),
                omega2_max=float(sur.omega2_max))
    ol = float(best) if not closed_loop else surrogate_open_loop_rate(sur, lyap)
    return LyapunovChoice(lyap, float(best), objective, len(ev), time.perf_counter() - t0, info, float(ol))


def _search(sur, closed_loop, dt, family):
    if closed_loop:
        rate = lambda ly: surrogate_max_rate(sur, ly, dt)
        lyap, best, ev = choose(rate, family, n_grid=7, maxiter=60, restarts=0)
        objective = "largest rate any gain certifies" + ("" if dt is None else f" (sampled, dt = {dt:g} s)")
    else:
        lyap, best, ev = choose(lambda ly: surrogate_open_loop_rate(sur, ly), family, maxiter=200, restarts=1)
        objective = "open-loop rate"
    return lyap, best, ev, objective


def surrogate_state_matrix(sur):
    """The surrogate's A = [[-D, -K], [I, 0]] (dense; M = I: modal coordinates)."""
    K, D = sur.lin.K.toarray(), sur.lin.D.toarray()
    ns = K.shape[0]
    return np.block([[-D, -K], [np.eye(ns), np.zeros((ns, ns))]])


def surrogate_fast_basis(lam, X, q):
    """An orthonormal real basis of the surrogate's fast invariant subspace, from its A's eigenvalues
    lam and eigenvectors X: the span of every eigen-direction but the q slowest
    (warpsoft.control.deflation deflates those)."""
    order = np.argsort(-lam.real, kind="stable")
    X = X[:, order[q:]]
    U, s, _ = np.linalg.svd(np.hstack([X.real, X.imag]), full_matrices=False)
    return U[:, s > 1e-10 * s[0]]


def choose_fast_base(lin, q, surrogate=None, cap=1.25):
    """The base member of a deflated V (warpsoft.control.deflation): the P(c, z_m, z_k) with the best
    rate on the surrogate's fast invariant subspace (all but its q slowest eigen-directions), capped
    at `cap` times the surrogate's own 2 alpha (more buys no rate, and the cap keeps c moderate)."""
    sur = surrogate or modal_surrogate(lin)
    lam, X = np.linalg.eig(surrogate_state_matrix(sur))
    Vf = surrogate_fast_basis(lam, X, q)
    two_alpha = -2.0 * lam.real.max()

    def rate(ly):
        P, SPA = ly.P(sur.lin).toarray(), ly.sym_PA(sur.lin).toarray()
        if np.linalg.eigvalsh(P).min() <= 0:
            return -np.inf
        mu = sla.eigh(-(Vf.T @ SPA @ Vf), Vf.T @ P @ Vf, eigvals_only=True, subset_by_index=[0, 0])[0]
        return float(min(mu, cap * two_alpha))

    with threadpool_limits(limits=1):
        lyap, best, _ = choose(rate, "P_c+", maxiter=200, restarts=1)
    if not np.isfinite(best):
        raise LMIInfeasible("no base member serves the fast modes on the modal surrogate")
    return lyap


# ----------------------------------------------------------------------------------------------
# The paper's family
# ----------------------------------------------------------------------------------------------
@dataclass
class EpsChoice:
    """Result of :func:`choose_eps`: the eps with the best open-loop certified rate."""

    eps: float
    rate: float
    evaluated: list          # (eps, rate estimate or None where P_eps is not > 0)
    at_bound: bool


def choose_eps(lin, eps_range=(1e-3, 1e3), n_grid=13, refine_iter=8):
    """1-D search for the eps whose V = x^T P_eps x certifies the best rate (default eps).

    Any eps > 0 with P_eps > 0 is admissible for Theorem 2 (the appendix's bound (33) is only
    sufficient). With P_eps fixed the feedback barely moves the certified rate, so the search
    maximises the open-loop rate mu_1(eps) (:func:`open_loop_decay`): a log-spaced grid over
    ``eps_range`` (points with P_eps not > 0 are skipped, checked exactly), then a bounded
    golden-section refinement in log(eps) around the best point; the returned rate is the
    exactly bracketed one at the chosen eps. ``at_bound`` tells when the best is at the end of
    the range.
    """
    from scipy.optimize import minimize_scalar

    evaluated = []
    cache = {}

    def rate(e):
        if e in cache:
            return cache[e]
        try:
            lmi.check_p_eps(lin, e, find_limit=False)
            val = float(lmi.pencil_eigs(lin, e, 1)[0])
        except (InvalidEps, Undecided, ValueError, RuntimeError):
            val = None
        cache[e] = val
        evaluated.append((float(e), val))
        return val

    grid = np.geomspace(eps_range[0], eps_range[1], n_grid)
    vals = [rate(e) for e in grid]
    ok = [i for i, v in enumerate(vals) if v is not None]
    if not ok:
        raise LMIInfeasible(f"no eps in {eps_range} gives P_eps > 0")
    i = max(ok, key=lambda j: vals[j])
    at_bound = i in (0, n_grid - 1)
    best_e, best_v = grid[i], vals[i]
    if not at_bound and refine_iter > 0:
        lo, hi = math.log(grid[i - 1]), math.log(grid[i + 1])

        def f(t):
            v = rate(math.exp(t))
            return np.inf if v is None else -v
        res = minimize_scalar(f, bounds=(lo, hi), method="bounded",
                              options=dict(maxiter=refine_iter, xatol=0.02))
        if np.isfinite(res.fun) and -res.fun > best_v:
            best_e, best_v = math.exp(res.x), -res.fun
    exact = lmi.open_loop_decay(lin, float(best_e))
    return EpsChoice(float(best_e), float(exact), evaluated, bool(at_bound))


