r"""The certificate of the sampled loop that runs: implicit-Euler steps with the tension held.

The simulator's step at dt = h, linearised at the equilibrium, with u_k = L W^T x_k computed at
the start of the step and held over it (zero-order hold), is

    T x_{k+1} = J x_k,    T = I - h A,   J = I + h B L W^T

(the same as E x_{k+1} = (F + G L W^T) x_k of warpsoft.control.lyapunov.sampled_system:
E = F T, G = F h B). The certificate is

    V(x_{k+1}) <= rho^2 V(x_k),   rho^2 = exp(-lambda h),   V = x^T P x,

P a member of the Lyapunov family (warpsoft.control.lyapunov). It is proven by the sparse,
affine-in-L condition (4n x 4n)

    Psi(L) = [[-rho^2 P,  J^T P], [P J,  -P + h sym(P A)]] < 0,     P J = P + h (P B) L W^T.

Why it suffices: with z = (x, w) and C = [-J, T], the pairs of one step are ker C, and
Psi = blkdiag(-rho^2 P, P) + X C + C^T X^T for the multiplier X = [0; -P] (T = I - h A gives
-P T - T^T P + P = -P + h sym(P A)); so z^T Psi z < 0 on ker C reads V(w) < rho^2 V(x) for every
step (Finsler / the projection lemma, in the direction that needs no condition on X).
Equivalently rho^2 P > J^T P (P - h sym(P A))^-1 P J, which differs from the exact condition
rho^2 P > J^T T^-T P T^-1 J only by the positive semidefinite h^2 A P^-1 A^T in
(T^-T P T^-1)^-1 = P^-1 - h (A P^-1 + P^-1 A^T) + h^2 A P^-1 A^T: it keeps the first-order
effect of the implicit step and drops the rest of its numerical damping, and as h -> 0 it is the
continuous condition sym(P A_cl) + lambda P < 0. Its blocks are P, sym(P A) and P B only: no
M^-1, no step matrix inverse, and no products of stiff matrices (the exact form carries
h^2 K M^-1 K, whose stiff modes put it beyond what a double-precision factorisation can decide).

Psi(L) = Psi_0 + N_1 L N_2^T + N_2 L^T N_1^T with N_1 = [0; h P B], N_2 = [W; 0]: the form of the
continuous condition. It is decided in the coordinates (a, b) with x = a + b, w = b (a congruence,
so the same inertia), where

    Psi_0' = [[-rho^2 P, (1 - rho^2) P], [(1 - rho^2) P, (1 - rho^2) P + h sym(P A)]],
    N_1' = [0; h P B],   N_2' = [W; W]:

the (2, 2) block is h times the continuous Phi at the rate (1 - rho^2) / h and the coupling is
O(lambda h), whereas Psi_0 itself nearly cancels in its Schur complement and defeats a
no-pivoting factorisation. The same exact reduction (an inertia count of Psi_0 plus an
(m + r)-sized LMI, warpsoft.control.lmi.reduced_test_phi) decides it and gives the gains. The
open loop certifies exactly lambda = ln(1 + h mu_1) / h, mu_1 its continuous rate
((P - h sym(P A))^-1 P has the eigenvalues 1 / (1 + h mu_i)).

The independent check (:func:`check_sampled`) assembles Psi_0 from P A built as
P[:, v] M^-1 [-D, -K] + P[:, d] [I, 0], takes the feedback as a low-rank term, decides
-Psi(L) > 0 by a sparse LDL^T inertia count plus the bordered low-rank update, and for small
models cross-checks against the dense closed loop E^-1 (F + G L W^T) built from the simulator's
step matrices (its spectral radius and the exact rate of V).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from warpsoft.control.inertia import Factorization, factor_symmetric, pd_minus_feedback
from warpsoft.control.lmi import (ClosedLoopCheck, ReducedTest, _margin, _pa_independent, open_loop_decay,
                                  reduced_test_phi, threshold)
from warpsoft.control.lyapunov import as_lyapunov, sampled_system
from warpsoft.errors import LMIInfeasible, Undecided

__all__ = ["SampledCondition", "sampled_condition", "sampled_open_loop_decay", "sampled_max_decay",
           "check_sampled", "dense_sampled_closed_loop", "sampled_rate", "continuous_rate"]


def continuous_rate(lam, h):
    """lambda' = (e^{lambda h} - 1) / h: the continuous rate with the same open-loop certificate."""
    return math.expm1(lam * h) / h


def sampled_rate(lam_c, h):
    """The inverse of :func:`continuous_rate`: lambda = ln(1 + h lambda') / h; -inf where 1 + h lambda' <= 0
    (a continuous rate at or below -1/h: the sampled condition with L = 0 then holds at no rate)."""
    if lam_c * h <= -1.0:
        return -math.inf
    return math.log1p(lam_c * h) / h


def _psi0(P, S, h, rho2):
    """Psi_0' (module docstring) for P and S = sym(P A)."""
    g = 1.0 - rho2
    return sp.bmat([[-rho2 * P, g * P], [g * P, g * P + h * S]]).tocsc()


@dataclass
class SampledCondition:
    """The pieces of Psi(L) for one Lyapunov member and dt (module docstring)."""

    h: float
    P: sp.csr_matrix
    SPA: sp.csr_matrix
    N1: np.ndarray      # [0; h P B]  (4n x m)
    N2: np.ndarray      # [W; W]      (4n x r)
    _fP: object = None  # the LDL^T of P, made once (the Schur-complement solves need P^-1)

    def phi(self, lam):
        return _psi0(self.P, self.SPA, self.h, math.exp(-lam * self.h))

    def factor(self, lam) -> Factorization:
        """Psi_0'(lam) factored through its Schur complement (module docstring): eliminating the
        (1, 1) block -rho^2 P < 0 leaves (g / rho^2) P + h sym(P A) = h Phi(lambda'), the continuous
        condition's matrix at lambda' = (e^(lambda h) - 1) / h (g = 1 - rho^2), so
        In(Psi_0') = (0, 2n, 0) + In(h Phi(lambda')): one 2n-row LDL^T per rate instead of a 4n-row one,
        and solves with Psi_0' from it and from P's (made once). A :class:`Factorization` of the
        unit-diagonal scaled Psi_0' (no shift) for `reduced_test_phi`."""
        h, P, S = self.h, self.P, self.SPA
        rho2 = math.exp(-lam * h)
        g = 1.0 - rho2
        n2 = P.shape[0]
        if self._fP is None:
            self._fP = factor_symmetric(P)
        fP = self._fP
        c = g / rho2
        fS = factor_symmetric(c * P + h * S)
        psi = self.phi(lam)
        d = np.abs(psi.diagonal())
        s = 1.0 / np.sqrt(np.where(d > 1e-300, d, max(float(d.max()), 1.0)))

        def psi_solve(b):
            b1, b2 = b[:n2], b[n2:]
            x2 = fS.solve_original(b2 + c * b1)
            x1 = -fP.solve_original(b1) / rho2 + c * x2
            return np.concatenate([x1, x2])

        def solve_hat(bh):                          # (S Psi_0' S)^-1 = S^-1 Psi_0'^-1 S^-1
            bh = np.asarray(bh, float)
            inv = (1.0 / s)[:, None] if bh.ndim == 2 else 1.0 / s
            return inv * psi_solve(inv * bh)

        Sd = sp.diags(s)
        return Factorization(2 * n2, s, 0.0, fS.pos, fS.neg + n2, fS.zero, fS.err, fS.min_abs_pivot,
                             f"Schur complement h Phi(lambda') of -rho^2 P: {fS.method}", solve_hat,
                             fS.growth, (Sd @ psi @ Sd).tocsr())

    def test(self, lam, **kw) -> ReducedTest:
        """Exact test: is there L with Psi(L) < 0 at the rate lam [1/s]? (Psi_0' factored through its
        Schur complement, :meth:`factor`.)"""
        try:
            f = self.factor(lam)
        except Undecided:
            return reduced_test_phi(self.phi(lam), self.N1, self.N2, lam=lam, **kw)
        return reduced_test_phi(None, self.N1, self.N2, lam=lam, factorization=f, **kw)


def sampled_condition(lin, p, h, W):
    """The :class:`SampledCondition` of the Lyapunov member `p` at dt = h [s]."""
    lyap = as_lyapunov(p)
    if lyap.is_energy:
        raise LMIInfeasible("the sampled-loop certificate needs an extended Lyapunov function (c > 0): the "
                            "energy proves no rate")
    sampled_system(lin, h)               # validates h
    W = np.asarray(W, float)
    PB = lyap.PB(lin)
    N1 = np.vstack([np.zeros_like(PB), h * PB])
    N2 = np.vstack([W, W])
    return SampledCondition(float(h), lyap.P(lin), lyap.sym_PA(lin), N1, N2)


def sampled_open_loop_decay(lin, p, h, rtol=1e-6, estimate=None, refine=1.05):
    """The largest rate lambda [1/s] that L = 0 certifies for the sampled loop: ln(1 + h mu_1) / h,
    mu_1 the continuous open-loop rate (exactly bracketed; `estimate`: a rough mu_1, see
    :func:`lmi.pencil_eigs`; `refine` as in :func:`lmi.open_loop_decay`)."""
    return sampled_rate(open_loop_decay(lin, p, rtol=rtol, estimate=estimate, refine=refine), h)


def sampled_max_decay(lin, W, p, h, lower, estimate=None, rtol=1e-3, cond=None):
    """The largest sampled rate any gain certifies with this member, from a certified `lower` (e.g. the
    open loop's rate): expansion from `estimate` until a test fails, then :func:`lmi.threshold` on
    the exact test's margin. Returns (lo, hi, history)."""
    cond = cond or sampled_condition(lin, p, h, W)
    history = []

    def ok(lam):
        t = cond.test(lam)
        history.append((float(lam), bool(t.feasible), t.reason))
        return t.feasible, _margin(t)

    lo = float(lower) if np.isfinite(lower) else 0.0     # an open loop certifying no rate: search from 0
    scale = max(abs(lo), 1e-9)
    hi = float(estimate) if estimate is not None and estimate > lo else lo + scale
    f_lo = None
    while True:
        passed, f = ok(hi)
        if not passed:
            f_hi = f
            break
        lo, f_lo, hi = hi, f, hi + 2.0 * (hi - lo)
        if hi > 50.0 / h:
            f_hi = None
            break
    lo, hi = threshold(ok, lo, hi, rtol * max(abs(lo), scale), f_lo, f_hi)
    return lo, hi, history


def dense_sampled_closed_loop(lin, L, W, h):
    """Dense E^-1 (F + G L W^T) from the simulator's step matrices (small models; for checks)."""
    E, F, G = sampled_system(lin, h)
    L = np.atleast_2d(np.asarray(L, float))
    return np.linalg.solve(E.toarray(), F.toarray() + G @ L @ np.asarray(W, float).T)


def check_sampled(lin, W, L, p, h, lam, margin, dense_max=800, shift_rel=None):
    """Independent certificate of V(x_{k+1}) <= exp(-(lam + margin) h) V(x_k), V = x^T P x, along
    the sampled loop T x_{k+1} = (I + h B L W^T) x_k, by -Psi(L) > 0 (module docstring)."""
    lyap = as_lyapunov(p)
    W = np.asarray(W, float)
    L = np.atleast_2d(np.asarray(L, float))
    rho2 = math.exp(-(lam + margin) * h)
    P = lyap.P(lin)
    PA, PB = _pa_independent(lin, lyap)
    A0 = -_psi0(P, PA + PA.T, h, rho2)
    PB = PB.toarray()
    n2 = P.shape[0]
    G = np.vstack([np.zeros_like(PB), h * PB])
    F = np.vstack([W, W])
    ok, det = pd_minus_feedback(A0, G, F, L, shift_rel=1e-9 if shift_rel is None else shift_rel)  # -Psi(L) = -Psi_0 - sym(G L F^T)
    det.update(dt=float(h), rho2=rho2, lyapunov=lyap.as_dict())
    method = ("-Psi(L) = -[[-rho^2 P, J^T P], [P J, -P + h sym(P A)]] > 0 (it implies V(x+) <= rho^2 V(x) along "
              "the sampled loop), in the coordinates x = a + b, w = b; P A from P[:, v] M^-1 [-D, -K] + P[:, d] [I, 0]; sparse LDL^T inertia count "
              "(no pivoting, backward-error-bounded shift) plus the bordered low-rank update for the feedback")
    if n2 <= dense_max:
        Acl = dense_sampled_closed_loop(lin, L, W, h)
        Pd = P.toarray()
        X = Acl.T @ Pd @ Acl
        g = float(sla.eigh(0.5 * (X + X.T), Pd, eigvals_only=True, subset_by_index=[n2 - 1] * 2)[0])
        rad = float(np.max(np.abs(np.linalg.eigvals(Acl))))
        det.update(dense_spectral_radius=rad, dense_rate=float(-math.log(g) / h) if g > 0 else float("inf"))
        method += "; cross-checked by the dense closed loop E^-1 (F + G L W^T)"
        if ok and not g < rho2:         # the sufficient condition can only be stricter than the exact one
            ok = False
            det["disagreement"] = True
    return ClosedLoopCheck(bool(ok), float(lam), float(margin), method, det)
