r"""Cables that only pull, with a guarantee: the certified region where the clamp never acts.

A certified controller u = u0 + L W^T x (warpsoft.control.design) proves that V = x^T P x
decreases along the *linear* closed loop (continuous time, or the sampled loop at dt). A real
cable only pulls, and its motor has a limit, so the simulator (``pull_only=True``) and
``StateFeedback(..., u_min=, u_max=)`` clamp the commanded tension to [u_min, u_max]; where the
clamp acts, the loop is no longer the one the certificate is about.

:func:`certified_region` computes the largest sublevel set

    Omega = {x : V(x) <= gamma}

on which no commanded tension leaves its bounds. Cable i commands u_i = u0_i + l_i^T x with
l_i = W L[i, :]^T (a 2n vector: x = (v, d) is the full state over the free DOFs), and over the
ellipsoid Omega

    max_{x in Omega} |l_i^T x| = sqrt(gamma * l_i^T P^-1 l_i),

reached at x* = -+ sqrt(gamma / (l_i^T P^-1 l_i)) P^-1 l_i. So, with the margins
u0_i - u_min_i and u_max_i - u0_i,

    gamma = min_i  min(u0_i - u_min_i, u_max_i - u0_i)^2 / (l_i^T P^-1 l_i)

(exact for the ellipsoid: a larger gamma contains a state that commands a tension outside the
bounds). P^-1 l_i is solved by the block structure of P = s [[M, c M], [c M, K_t]]: with
S = K_t - c^2 M (positive definite exactly when P is), P [a; b] = [f; g] is
b = S^-1 (g - c f) / s, a = M^-1 f / s - c b: one sparse factorisation of M and one of S.

The guarantee (for the linearised model). Along the certified linear loop V does not increase
(V' <= -lambda V, or V(x_{k+1}) <= e^{-lambda dt} V(x_k) at the samples of the sampled loop,
where the commanded tension is computed and held), so a state that starts in Omega stays in it;
in Omega every commanded tension is inside [u_min, u_max], so the clamp never acts and the
clamped loop is the linear loop. Hence: from any x_0 in Omega the clamped linear loop stays in
Omega, never saturates, and V decays at the certified rate.

Its limits:

* The proof is for the linear model (M, K, D, H at the equilibrium q0, u0). The nonlinear robot
  is covered only to the extent that the linear model describes it near q0: a run reports
  whether its state stayed in Omega (:meth:`Region.check_trajectory`), and a run that left it,
  or in which the clamp acted, does not claim the certificate.
* Omega is an ellipsoid in the full 2n state x = (v, d) over the free DOFs, not in the reduced
  state xi_r = W^T x: the reduced state alone does not say whether x is in Omega.
* It is a sufficient region, not the region of attraction: states outside Omega may well
  converge with the clamp acting; they are just not covered.
* With no pretension (u0_i = u_min_i for a cable whose commanded tension depends on the state),
  gamma = 0: any state that asks that cable for less tension is clamped. Pull-only cables need
  a pretension u0 > u_min, at which the robot is linearised and the controller designed.
* A continuous-time certificate covers the continuous loop; a run of the simulator is the
  sampled loop at its dt, which only a certificate for that dt (``design_controller(..., dt=)``)
  covers.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from warpsoft.control.lyapunov import Lyapunov, system_matrices

log = logging.getLogger("warpsoft")

__all__ = ["Region", "RegionCheck", "certified_region"]

# relative tolerance of the region tests V(x) <= gamma (1 + rtol): round-off of V only
REGION_RTOL = 1e-12


@dataclass
class RegionCheck:
    """Whether a recorded state history stayed in a :class:`Region` (``Region.check``).

    stayed_in_region: V(x_k) <= gamma at every sample (to ``REGION_RTOL``).
    first_exit: the first sample with V(x_k) > gamma (None if none); first_exit_time [s] likewise.
    V: (T,) V along the history; max_V_over_gamma: its largest value over gamma.
    every_step_checked: whether every step of the run was a sample (else the unrecorded steps
        were not checked, and the certificate is not claimed).
    saturated_steps: the steps in which the clamp acted (None: not known).
    certificate_applies: the certificate is verified, for the loop that ran (its dt), the state
        stayed in the region at every step and the clamp never acted. reason: why not, when not.
    """

    stayed_in_region: bool
    first_exit: int | None
    first_exit_time: float | None
    V: np.ndarray
    gamma: float
    max_V_over_gamma: float
    samples: int
    every_step_checked: bool
    saturated_steps: int | None
    certificate_verified: bool
    certificate_applies: bool
    reason: str = ""

    def as_dict(self):
        """Plain JSON types, without the history V."""
        return dict(stayed_in_region=self.stayed_in_region, first_exit=self.first_exit,
                    first_exit_time=self.first_exit_time, gamma=self.gamma, max_V_over_gamma=self.max_V_over_gamma,
                    V0=float(self.V[0]) if self.V.size else None, samples=self.samples,
                    every_step_checked=self.every_step_checked, saturated_steps=self.saturated_steps,
                    certificate_verified=self.certificate_verified, certificate_applies=self.certificate_applies,
                    reason=self.reason)


@dataclass
class Region:
    """Omega = {x : V(x) <= gamma}, V = x^T P x, x = (v, d) over the free DOFs (module docstring):
    inside it every commanded tension u0 + L W^T x stays in [u_min, u_max].

    gamma: the level of V (0: only the equilibrium; inf: no cable's tension depends on the state).
    gamma_per_cable: (m,) the level each cable alone allows; binding: the cable with the smallest
        (None if gamma is inf), binding_bound: "u_min" or "u_max", the bound it reaches.
    margins: (m,) min(u0 - u_min, u_max - u0) [N]; sigma: (m,) sqrt(l_i^T P^-1 l_i) [N per unit
        sqrt(V)]: the largest tension deviation of cable i over Omega is sqrt(gamma) sigma_i.
    l: (2n, m) the columns l_i = W L[i, :]^T (commanded deviation l_i^T x); Pinv_l: P^-1 l.
    certificate_verified, certificate_kind, certificate_rate, dt: of the controller's certificate
        (the region is proven invariant only when it is verified; for the loop it certifies:
        continuous if dt is None, else sampled at dt).
    message: what the region is, or why it is empty.
    """

    gamma: float
    gamma_per_cable: np.ndarray
    binding: int | None
    binding_bound: str | None
    margins: np.ndarray
    sigma: np.ndarray
    u0: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    lyapunov: Lyapunov
    P: object                      # scipy.sparse (2n x 2n)
    l: np.ndarray
    Pinv_l: np.ndarray
    certificate_verified: bool
    certificate_kind: str
    certificate_rate: float
    dt: float | None
    message: str
    free_dofs: np.ndarray | None = None
    q0: np.ndarray | None = None
    details: dict = field(default_factory=dict)

    @property
    def n(self):
        return self.P.shape[0] // 2

    @property
    def empty(self):
        """True when Omega is the equilibrium alone (gamma = 0)."""
        return self.gamma == 0.0

    # ------------------------------------------------------------------ the region
    def _x(self, x):
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1] != 2 * self.n:
            raise ValueError(f"a state x = (v, d) over the {self.n} free DOFs has {2 * self.n} entries; got shape "
                             f"{x.shape}")
        return x

    def V(self, x):
        """V(x) = x^T P x for x (2n,) or a history (T, 2n)."""
        x = self._x(x)
        if x.ndim == 1:
            return float(x @ (self.P @ x))
        return np.einsum("ti,ti->t", x, (self.P @ x.T).T)

    def V_of(self, v, d):
        """V along velocity and displacement histories over the free DOFs, (n,) or (T, n)."""
        return self.V(np.concatenate([np.asarray(v, float), np.asarray(d, float)], axis=-1))

    def contains(self, x, rtol=REGION_RTOL):
        """V(x) <= gamma (1 + rtol) for x (2n,) (a bool) or (T, 2n) (a bool array)."""
        return self.V(x) <= self.gamma * (1.0 + rtol)

    def commanded(self, x):
        """The commanded tensions u0 + L W^T x before any clamp [N], for x (2n,) or (T, 2n)."""
        return self.u0 + self._x(x) @ self.l

    def worst_state(self, cable=None):
        """The state of Omega's boundary at which `cable` (default the binding one) commands the
        tension nearest its bound: x* = -+ sqrt(gamma / (l_i^T P^-1 l_i)) P^-1 l_i (the exact
        maximiser of the deviation over the ellipsoid; its tension is on the bound when the
        cable binds)."""
        i = self.binding if cable is None else int(cable)
        if i is None:
            raise ValueError("no cable's tension depends on the state (gamma is inf): there is no worst state")
        q = self.sigma[i] ** 2
        if q == 0 or not np.isfinite(self.gamma):
            raise ValueError(f"cable {i}'s tension does not depend on the state: there is no worst state")
        low = (self.u0[i] - self.u_min[i]) <= (self.u_max[i] - self.u0[i])
        sign = -1.0 if low else 1.0
        return sign * np.sqrt(self.gamma / q) * self.Pinv_l[:, i]

    # ------------------------------------------------------------------ recorded runs
    def check(self, v, d, *, times=None, saturated_steps=None, every_step_checked=True, run_dt=None):
        """Whether the histories v, d (T, n) [m/s, m] over the free DOFs stayed in Omega.

        saturated_steps: the steps in which the clamp acted (from the run; None if unknown, which
        does not claim the certificate). every_step_checked: whether every step is a sample.
        run_dt: the step of the loop that ran [s] (None: taken to be the certificate's loop).
        Returns a :class:`RegionCheck`; ``certificate_applies`` needs a verified certificate for
        the loop that ran, V(x_k) <= gamma at every sample, every step a sample, and no
        saturated step."""
        v, d = np.atleast_2d(np.asarray(v, float)), np.atleast_2d(np.asarray(d, float))
        if v.shape != d.shape or v.shape[1] != self.n:
            raise ValueError(f"v and d must be (T, {self.n}) histories over the free DOFs; got {v.shape} and "
                             f"{d.shape}")
        Vt = self.V_of(v, d)
        inside = Vt <= self.gamma * (1.0 + REGION_RTOL)
        stayed = bool(np.all(inside))
        first = None if stayed else int(np.flatnonzero(~inside)[0])
        t_first = None if (first is None or times is None) else float(np.asarray(times)[first])
        if self.gamma > 0 and np.isfinite(self.gamma):
            ratio = float(np.max(Vt) / self.gamma)
        else:
            ratio = 0.0 if np.isinf(self.gamma) or not np.any(Vt) else float("inf")
        reasons = []
        if not self.certificate_verified:
            reasons.append(f"the certificate ({self.certificate_kind}) is not verified")
        if run_dt is not None:
            if self.dt is None:
                reasons.append(f"the certificate is for the continuous-time loop, and the run is the sampled loop at "
                               f"dt = {float(run_dt):g} s (design with dt= for a certificate of the loop that runs)")
            elif abs(float(run_dt) - self.dt) > 1e-9 * self.dt:
                reasons.append(f"the certificate is for the sampled loop at dt = {self.dt:g} s, and the run stepped at "
                               f"dt = {float(run_dt):g} s")
        if not stayed:
            where = f"sample {first}" + ("" if t_first is None else f" (t = {t_first:.4g} s)")
            reasons.append(f"the state left the region at {where}: V = {Vt[first]:.4g} > gamma = {self.gamma:.4g}")
        if not every_step_checked:
            reasons.append("not every step was recorded, so the unrecorded steps were not checked (run with "
                           "record_every=1)")
        if saturated_steps is None:
            reasons.append("the run does not say whether the clamp acted")
        elif saturated_steps > 0:
            reasons.append(f"the clamp acted in {int(saturated_steps)} step(s)")
        return RegionCheck(stayed, first, t_first, Vt, float(self.gamma), ratio, int(len(Vt)), bool(every_step_checked),
                           None if saturated_steps is None else int(saturated_steps), bool(self.certificate_verified),
                           not reasons, "; ".join(reasons))

    def check_trajectory(self, traj, lin=None):
        """:meth:`check` of a ``Simulator.run`` trajectory: v and d = q - q0 on the free DOFs of
        `lin` (default: the model the region was computed on), the clamp's activity from the
        run's counters (``saturated_steps`` of a StateFeedback, ``clamped_steps`` of host
        tensions under pull_only), its dt, and whether every step was recorded."""
        free = getattr(lin, "free_dofs", None) if lin is not None else self.free_dofs
        q0 = getattr(lin, "q0", None) if lin is not None else self.q0
        if free is None or q0 is None:
            raise ValueError("check_trajectory needs the linear model's free_dofs and q0: pass lin= (a "
                             "warpsoft.LinearModel), or call Region.check(v, d) with the histories")
        free = np.asarray(free)
        T = len(traj.times)
        v = traj.velocities.reshape(T, -1)[:, free]
        d = (traj.positions.reshape(T, -1) - np.asarray(q0, float).ravel()[None])[:, free]
        info = traj.info or {}
        if "saturated_steps" in info or "clamped_steps" in info:
            sat = int(info.get("saturated_steps", 0)) + int(info.get("clamped_steps", 0))
        else:
            sat = None
        steps = info.get("steps")
        every = steps is None or T == int(steps) + 1
        return self.check(v, d, times=traj.times, saturated_steps=sat, every_step_checked=every,
                          run_dt=traj.dt if traj.dt else None)

    def as_dict(self):
        """Plain JSON types (for metrics and ``ctrl.info["region"]``)."""
        f = lambda a: [float(x) for x in np.asarray(a, float)]
        return dict(gamma=float(self.gamma), gamma_per_cable=f(self.gamma_per_cable), binding=self.binding,
                    binding_bound=self.binding_bound, margins_N=f(self.margins), sigma_N=f(self.sigma),
                    max_tension_deviation_N=f(np.sqrt(self.gamma) * self.sigma) if np.isfinite(self.gamma) else None,
                    u0_N=f(self.u0), u_min_N=f(self.u_min), u_max_N=f(self.u_max), lyapunov=self.lyapunov.as_dict(),
                    certificate_verified=bool(self.certificate_verified), certificate_kind=self.certificate_kind,
                    certificate_rate=float(self.certificate_rate), dt=self.dt, message=self.message,
                    details=dict(self.details))


def _solve_P(lin, lyap):
    """A function y = P^-1 f for f (2n, k), by the block structure of P (module docstring)."""
    M = system_matrices(lin)[0]
    S = lyap.schur(lin)
    luM, luS = spla.splu(M.tocsc()), spla.splu(S.tocsc())
    n, s, c = M.shape[0], lyap.scale, lyap.c

    def solve(F):
        f, g = F[:n], F[n:]
        b = luS.solve(g - c * f) / s
        a = luM.solve(f) / s - c * b
        return np.vstack([a, b])
    return solve


def certified_region(ctrl, lin, u_min=0.0, u_max=np.inf, *, record=False):
    """The largest sublevel set Omega = {x : V(x) <= gamma} of the controller's certified V on
    which every commanded tension u0 + L W^T x stays in [u_min, u_max] (module docstring: the
    formula, the guarantee and its limits).

    ctrl: a :class:`~warpsoft.control.design.Controller` with a certificate that names its
        Lyapunov member (extended, sampled or energy; the LQR baseline has none). Its u0 is the
        pretension the region is about.
    lin: the linear model it was designed on (M, K, D, H; free_dofs and q0 are kept for
        :meth:`Region.check_trajectory` when it has them).
    u_min, u_max: the tension bounds [N], scalars or (m,); default pull-only, unbounded above.
    record: also store ``region.as_dict()`` in ``ctrl.info["region"]`` (saved with the controller).

    An unverified certificate still gives the region's level, flagged (``certificate_verified``
    False: nothing is proven). u0 outside the bounds is a ValueError (the equilibrium itself
    would be clamped).
    """
    cert = ctrl.certificate
    if not cert.lyapunov:
        raise ValueError(f"this controller's certificate (kind {cert.kind!r}) names no Lyapunov function, so it "
                         "proves no invariant set: design it with design_controller (a certified V) for a region")
    lyap = Lyapunov(**cert.lyapunov)
    M, K, D, H = system_matrices(lin)
    n, m = M.shape[0], H.shape[0]
    L = np.atleast_2d(np.asarray(ctrl.L, float))
    if ctrl.Wv.shape[0] != n or ctrl.Wd.shape[0] != n:
        raise ValueError(f"the controller's bases have {ctrl.Wv.shape[0]} rows and the model has {n} free DOFs: pass "
                         "the linear model the controller was designed on")
    if L.shape[0] != m:
        raise ValueError(f"the controller has {L.shape[0]} cables and the model {m}: pass the linear model the "
                         "controller was designed on")
    u0 = np.asarray(ctrl.u0, float).reshape(m)
    bound = lambda b: np.broadcast_to(np.asarray(b, float), (m,)).copy() if np.size(b) in (1, m) else None
    lo, hi = bound(u_min), bound(u_max)
    if lo is None or hi is None:
        raise ValueError(f"u_min and u_max must be scalars or {m} values [N]; got {np.shape(u_min)} and "
                         f"{np.shape(u_max)}")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or not np.all(np.isfinite(u0)):
        raise ValueError("u_min, u_max and the controller's u0 must not be NaN (u0 finite)")
    outside = np.flatnonzero((u0 < lo) | (u0 > hi))
    if outside.size:
        i = int(outside[0])
        raise ValueError(f"cable {i}'s pretension u0 = {u0[i]:g} N is outside [u_min, u_max] = [{lo[i]:g}, {hi[i]:g}] "
                         "N: the equilibrium itself would be clamped. Linearise and design at tensions inside the "
                         "bounds")

    l = ctrl.W @ L.T                                    # (2n, m): u_i - u0_i = l_i^T x
    solve = _solve_P(lin, lyap)
    P = lyap.P(lin)
    Pinv_l = solve(l)
    Pinv_l += solve(l - P @ Pinv_l)                    # one step of iterative refinement
    # the solve's normwise backward error |P y - l| / (|P| |y| + |l|) (infinity norms, worst column)
    Pnorm = float(abs(P).sum(axis=1).max())
    den = Pnorm * np.abs(Pinv_l).max(axis=0) + np.abs(l).max(axis=0)
    resid = float(np.max(np.abs(P @ Pinv_l - l).max(axis=0) / np.where(den > 0, den, 1.0))) if m else 0.0
    q = np.einsum("ij,ij->j", l, Pinv_l)               # l_i^T P^-1 l_i >= 0
    depends = np.any(l != 0.0, axis=0)
    low, high = u0 - lo, hi - u0
    margins = np.minimum(low, high)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(depends, margins ** 2 / np.where(depends, q, 1.0), np.inf)
    g = np.where(depends & (margins == 0.0), 0.0, g)
    gamma = float(np.min(g)) if m else np.inf
    binding = int(np.argmin(g)) if m and np.isfinite(gamma) else None
    side = None if binding is None else ("u_min" if low[binding] <= high[binding] else "u_max")
    rate = cert.rate
    loop = "the continuous-time loop" if cert.dt is None else f"the sampled loop at dt = {cert.dt:g} s"

    decays = f"V decays at {rate:.4g} 1/s" if rate > 0 else "V does not increase"
    if binding is None:
        why = ("no cable's commanded tension depends on the state (L W^T = 0)" if not np.any(depends) else
               "every cable whose commanded tension depends on the state is unbounded")
        msg = (f"{why} and u0 is inside the bounds: the clamp never acts, and every sublevel set of V is invariant "
               "(gamma = inf)")
    elif gamma == 0.0:
        b = lo[binding] if side == "u_min" else hi[binding]
        msg = (f"gamma = 0: cable {binding} has no margin to its {side} (u0 = {u0[binding]:g} N = {side} = {b:g} N), so "
               f"any state that commands {'less' if side == 'u_min' else 'more'} tension of it is clamped and the region "
               "is the equilibrium alone. Pull-only cables need a pretension: linearise and design at u0 > u_min "
               "(e.g. robot.linearize(u0) with u0 > 0)")
        log.warning("certified_region: %s", msg)
    else:
        msg = (f"Omega = {{x : V(x) <= {gamma:.6g}}}: inside it every commanded tension stays in [u_min, u_max], so "
               f"the clamp never acts and the certificate of {loop} ({decays}) holds for the "
               f"clamped loop of the linear model; cable {binding} binds at its {side} (margin {margins[binding]:.4g} N)")
    if not cert.verified:
        msg += (f". The certificate ({cert.kind}) is NOT verified, so nothing is proven: re-check it "
                "(Controller.load(path, lin) or certify)")
    region = Region(gamma, g, binding, side, margins, np.sqrt(np.maximum(q, 0.0)), u0, lo, hi, lyap, P, l, Pinv_l,
                    bool(cert.verified), cert.kind, float(rate), cert.dt, msg,
                    None if getattr(lin, "free_dofs", None) is None else np.asarray(lin.free_dofs),
                    None if getattr(lin, "q0", None) is None else np.asarray(lin.q0, float).ravel(),
                    dict(solve_backward_error=resid, loop=loop,
                         method="gamma = min_i min(u0_i - u_min_i, u_max_i - u0_i)^2 / (l_i^T P^-1 l_i), "
                                "l_i = W L[i, :]^T; P^-1 by sparse LU of M and of K_t - c^2 M"))
    if record:
        ctrl.info["region"] = region.as_dict()
    return region
