r"""Reduced-order state feedback with a full-order Lyapunov guarantee (paper sections III-B, IV).

The feedback is eq. (26)::

    u = u0 + L xi_r,   xi_r = W^T x = (Wv^T v, Wd^T d),   L = [L_v  L_d]  (m x r).

Sign convention: ``L`` *adds* to the tensions (u = +L xi_r). python-control's ``lqr`` returns K
with u = -K x; the same law here is L = -K (see :func:`lqr_gain`).

Guarantees (``Controller.certificate``):

* ``lyapunov="extended"`` (Theorem 2, eq. 37): V = x^T P_eps x with
  P_eps = [[(1+eps) M, eps M], [eps M, (1+eps) K + eps D]] > 0 (checked exactly), and
  V' <= -lambda V along the *full-order* linear closed loop (9)+(26). lambda is the rate of V;
  the state's norm (in the P_eps metric) decays at lambda / 2: ||x(t)||_P <= e^{-lambda t / 2}
  ||x(0)||_P.
* ``lyapunov="energy"`` (eq. 31): V = energy (eq. 24). Its derivative has no d-d term, so no
  rate lambda > 0 is possible and the displacement gain must vanish: L_d = 0 exactly. What (31)
  certifies is added damping by velocity feedback: 2 D - sym(H^T L_v Wv^T) >= 2 theta D, so
  V' <= -2 theta v^T D v <= 0; with theta > 0 the damping stays positive definite and LaSalle's
  principle gives asymptotic stability (V' = 0 forces v = 0, then K d = 0, d = 0), but V proves
  no rate.

Every controller that :func:`design_controller` returns carries a certificate computed by a
method independent of the design (see :func:`certify` and ``warpsoft.control.lmi``): the full-order
matrix inequality is re-assembled from M, K, D, H and decided by a sparse LDL^T inertia count
plus a low-rank (bordered, Haynsworth) update for the feedback; never a dense 2n x 2n matrix
for large n, never a Lanczos estimate.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.control import lmi
from warpsoft.errors import LMIInfeasible

__all__ = ["Certificate", "Controller", "EpsChoice", "design_controller", "open_loop_decay",
           "choose_eps", "lqr_gain", "certify", "closed_loop_stability", "reduced_model"]


@dataclass
class Certificate:
    """What a controller is proved to do.

    kind: "extended (37)", "energy (31)", or "none" (LQR baseline).
    lam: the certified decay rate lambda of V (V' <= -lam V; the state norm decays at lam / 2);
        0.0 for the energy design.
    margin: extended: the check passed at lam + margin (V' <= -(lam + margin) V); energy: the
        fraction theta of the damping kept (V' <= -2 theta v^T D v).
    verified: whether the independent full-order check passed.
    method: how it was checked.
    details: evidence (pivot counts, backward-error bound, shift, ...).
    """

    kind: str
    lam: float
    margin: float
    verified: bool
    method: str
    details: dict = field(default_factory=dict)

    def __post_init__(self):
        self.details = _jsonable(self.details)     # plain JSON types: save/load round-trips

    def as_dict(self):
        d = asdict(self)
        d["lambda"] = d.pop("lam")
        return d


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


@dataclass
class Controller:
    """u = u0 + L @ xi_r, xi_r = W^T x = (Wv^T v, Wd^T d) (eq. 26). L: (m, r).

    Sign: u = +L xi_r (python-control's u = -K x corresponds to L = -K).
    decay: the certified rate lambda of V (None for the LQR baseline); the state's norm decays
    at decay / 2. eps: the Lyapunov parameter of eq. (32) (0 for the energy design).
    """

    L: np.ndarray
    Vv: np.ndarray
    Vd: np.ndarray
    Wv: np.ndarray
    Wd: np.ndarray
    u0: np.ndarray
    decay: float | None
    eps: float
    certificate: Certificate
    lyapunov: str = "extended"
    info: dict = field(default_factory=dict)
    free_dofs: np.ndarray | None = None  # the linear model's free DOFs (3 * node + axis)
    q_eq: np.ndarray | None = None  # (3N,) equilibrium positions [m] where the model was linearised

    def feedback_for(self, simulator, implicit=True, u_min=-np.inf, u_max=np.inf):
        """The per-step device feedback of this controller in `simulator` (so that
        ``simulator.run(T, tensions=ctrl)`` runs the closed loop); see warpsoft.control.feedback."""
        from warpsoft.control.feedback import StateFeedback

        if self.free_dofs is None or self.q_eq is None:
            raise ValueError("this controller does not know its linear model's free_dofs and q0 (it was designed "
                             "from a model without them); build ws.StateFeedback(sim, L, Wv, Wd, free_dofs, q0, u0)")
        return StateFeedback(simulator, self.L, self.Wv, self.Wd, self.free_dofs, self.q_eq, self.u0,
                             u_min=u_min, u_max=u_max, implicit=implicit)

    @property
    def W(self):
        n = self.Wv.shape[0]
        W = np.zeros((2 * n, self.r))
        W[:n, :self.r_v] = self.Wv
        W[n:, self.r_v:] = self.Wd
        return W

    @property
    def r_v(self):
        return self.Wv.shape[1]

    @property
    def r(self):
        return self.Wv.shape[1] + self.Wd.shape[1]

    @property
    def m(self):
        return self.L.shape[0]

    @property
    def L_v(self):
        return self.L[:, :self.r_v]

    @property
    def L_d(self):
        return self.L[:, self.r_v:]

    def reduced_state(self, v, d):
        """xi_r = (Wv^T v, Wd^T d); v, d: (n,) (or (..., 3) node arrays, flattened), or (T, n)."""
        n = self.Wv.shape[0]
        v, d = np.asarray(v, float), np.asarray(d, float)
        if v.shape[-1] != n and v.size % n == 0:
            v = v.reshape(-1, n) if v.size > n else v.reshape(n)
            d = d.reshape(-1, n) if d.size > n else d.reshape(n)
        return np.concatenate([v @ self.Wv, d @ self.Wd], axis=-1)

    def tensions(self, v, d):
        """u = u0 + L (Wv^T v, Wd^T d) (numpy). Batched over a leading axis if v is (T, n)."""
        xi = self.reduced_state(v, d)
        return self.u0 + xi @ self.L.T

    def save(self, path):
        np.savez(path, L=self.L, Vv=self.Vv, Vd=self.Vd, Wv=self.Wv, Wd=self.Wd, u0=self.u0,
                 decay=np.nan if self.decay is None else self.decay, eps=self.eps,
                 free_dofs=np.zeros(0, int) if self.free_dofs is None else self.free_dofs,
                 q_eq=np.zeros(0) if self.q_eq is None else self.q_eq,
                 meta=json.dumps(_jsonable(dict(certificate=self.certificate.as_dict(),
                                                lyapunov=self.lyapunov, info=self.info))))

    @classmethod
    def load(cls, path):
        z = np.load(path, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        c = dict(meta["certificate"])
        c["lam"] = c.pop("lambda")
        decay = float(z["decay"])
        return cls(L=z["L"], Vv=z["Vv"], Vd=z["Vd"], Wv=z["Wv"], Wd=z["Wd"], u0=z["u0"],
                   decay=None if math.isnan(decay) else decay, eps=float(z["eps"]),
                   certificate=Certificate(**c), lyapunov=meta["lyapunov"], info=meta["info"],
                   free_dofs=z["free_dofs"] if "free_dofs" in z.files and z["free_dofs"].size else None,
                   q_eq=z["q_eq"] if "q_eq" in z.files and z["q_eq"].size else None)


def _attach(ctrl, lin):
    """Record the linear model's free DOFs and equilibrium (what the in-simulation feedback needs)."""
    free, q0 = getattr(lin, "free_dofs", None), getattr(lin, "q0", None)
    ctrl.free_dofs = None if free is None else np.asarray(free)
    ctrl.q_eq = None if q0 is None else np.asarray(q0, float).ravel()
    return ctrl


# ----------------------------------------------------------------------------------------------
def open_loop_decay(lin, eps):
    """The largest rate lambda that L = 0 certifies: V' <= -lambda V with V = x^T P_eps x.

    The smallest generalised eigenvalue of (-sym(P_eps A), P_eps) (eq. 34), bracketed by exact
    factorisation tests (``warpsoft.control.lmi.open_loop_decay``). lambda is the rate of V; the state's
    norm decays at lambda / 2. eps = 0 (energy) gives 0.
    """
    return lmi.open_loop_decay(lin, eps)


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
        except (lmi.InvalidEps, lmi.Undecided, ValueError, RuntimeError):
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


# ----------------------------------------------------------------------------------------------
def certify(lin, proj, L, lyapunov="extended", eps=None, decay=0.0, margin=0.0):
    """Independent full-order check of a given gain; returns a :class:`Certificate` (no raise).

    extended: A_cl^T P_eps + P_eps A_cl + (decay + margin) P_eps < 0 (eq. 37 at decay, with the
    margin), decided by ``lmi.check_extended``. energy: L_d = 0 and 2(1 - margin) D -
    sym(H^T L_v Wv^T) > 0 (``lmi.check_energy``); decay must be 0.
    """
    Wv = np.asarray(proj.Wv, float)
    L = np.atleast_2d(np.asarray(L, float))
    rv = Wv.shape[1]
    if lyapunov == "extended":
        chk = lmi.check_extended(lin, lmi._W_of(proj), L, eps, decay, margin)
        return Certificate("extended (37)", float(decay), float(margin), chk.ok, chk.method,
                           dict(chk.details, eps=float(eps),
                                statement=f"V = x^T P_eps x, V' <= -{decay + margin:.6g} V along "
                                          "the full-order linear closed loop; the state norm "
                                          f"decays at {(decay + margin) / 2:.6g}"))
    if lyapunov == "energy":
        if decay:
            return Certificate("energy (31)", float(decay), float(margin), False,
                               "not checked", dict(reason="(31) certifies no rate > 0"))
        chk = lmi.check_energy(lin, Wv, L[:, :rv], L[:, rv:], margin)
        return Certificate(
            "energy (31)", 0.0, float(margin), chk.ok, chk.method,
            dict(chk.details, statement=(
                "V = energy (eq. 24): V' = -v^T (2D - sym(H^T L_v Wv^T)) v <= "
                f"-{2 * margin:.3g} v^T D v <= 0 (added damping; L_d = 0). Asymptotic stability "
                "by LaSalle (V' = 0 forces v = 0, then K d = 0). No decay rate is certified: "
                "V' has no d-d term.")))
    raise ValueError(f"lyapunov must be 'extended' or 'energy', got {lyapunov!r}")


def _proj_parts(proj):
    Vv, Vd = np.asarray(proj.Vv, float), np.asarray(proj.Vd, float)
    Wv = np.asarray(getattr(proj, "Wv", None) if getattr(proj, "Wv", None) is not None else Vv,
                    float)
    Wd = np.asarray(getattr(proj, "Wd", None) if getattr(proj, "Wd", None) is not None else Vd,
                    float)
    return Vv, Vd, Wv, Wd


def design_controller(lin, proj, lyapunov="extended", eps=None, decay="max",
                      objective="min_gain", target=None, gain_bound=None, method="reduced",
                      backoff=0.9, margin=0.05, rtol=1e-3, u0=None, backoff_from="open_loop"):
    """Design u = u0 + L xi_r with a full-order Lyapunov certificate (eq. 26, 31, 37).

    lyapunov: "extended" (Theorem 2, eq. 37, V = x^T P_eps x) or "energy" (eq. 31).
    eps: Lyapunov parameter of eq. (32); None picks it by :func:`choose_eps` (reported in
        ``ctrl.info["eps_choice"]``). Any eps > 0 with P_eps > 0 (checked exactly) is accepted;
        otherwise ``lmi.InvalidEps`` (an ``LMIInfeasible``) says which eps are admissible.
    decay: "max" or a rate lambda (the rate of V; the state norm decays at lambda / 2).
        "max": lambda* (the largest rate any gain certifies with this P_eps, bracketed exactly,
        ``ctrl.info["max_decay"]``) sits where Phi(lambda) turns singular and a gain found there
        is a numerical accident, so the design backs off. With ``backoff_from="open_loop"``
        (default) it backs off within the interval that feedback adds, (mu, lambda*], mu the
        rate that L = 0 already certifies: lambda = mu + backoff * (lambda* - mu), so the
        certified rate is strictly above the open loop's and the gain does something (backing
        off from zero, ``backoff_from="zero"``, lambda = backoff * lambda*, usually lands below
        mu, where min_gain returns L = 0). "The span" below is lambda* - mu (or lambda*).
        The gain is designed at lambda + margin * span (default margin 0.05; backoff + margin
        < 1) and the independent check verifies V' <= -(lambda + margin/2 * span) V
        (``certificate.margin`` = margin/2 * span): the half-margin between design and check
        keeps the check off the boundary of the certified set. A float lambda needs
        lambda + margin * span < lambda*.
    objective over the convex set of certified gains (a small SDP, Clarabel):
        "min_gain": the smallest ||L||_F (L = 0 whenever the open loop already certifies);
        "gain_bound": the most robustly certified gain (deepest in the reduced LMI) with
            ||L||_2 <= gain_bound;
        "nearest": the certified gain nearest ``target`` (m x r, e.g. :func:`lqr_gain`'s) in
            Frobenius norm. ``gain_bound`` also bounds ||L||_2 for the other objectives.
    method: "reduced" (exact small reformulation, any size) or "full" (the direct 2n x 2n LMI
        with cvxpy/SCS or CVXOPT; small models only).
    energy: only velocity feedback, L_d = 0; decay must be "max" or 0 (certified lambda = 0);
        ``margin`` is then the fraction theta of the damping kept by the design, and the check
        verifies V' <= -2 (theta/2) v^T D v (``certificate.margin`` = theta / 2).

    u0: the tensions the feedback adds to (default ``lin.u0`` if the model has it, else 0).

    Raises LMIInfeasible (with what is achievable) for impossible requests and
    lmi.CertificateFailed if the designed gain fails its own independent check.
    Returns a :class:`Controller`; ``ctrl.info["open_loop_decay"]`` is the rate L = 0 certifies.
    """
    t0 = time.perf_counter()
    Vv, Vd, Wv, Wd = _proj_parts(proj)
    W = lmi._W_of(proj)
    M, K, D, H = lmi.system_matrices(lin)
    m, rv, rd = H.shape[0], Wv.shape[1], Wd.shape[1]
    if u0 is None:
        u0 = getattr(lin, "u0", None)              # the operating tensions of the linearisation
    u0 = np.zeros(m) if u0 is None else np.asarray(u0, float).reshape(m)
    if method not in ("reduced", "full"):
        raise ValueError(f"method must be 'reduced' or 'full', got {method!r}")
    if objective not in ("min_gain", "gain_bound", "nearest"):
        raise ValueError(f"unknown objective {objective!r}")
    if objective == "nearest" and target is None:
        raise ValueError("objective='nearest' needs target= (an m x r gain)")
    if target is not None:
        target = np.asarray(target, float)
        if target.shape != (m, rv + rd):
            raise ValueError(f"target has shape {target.shape}, expected {(m, rv + rd)}")
    info = dict(objective=objective, method=method)

    if lyapunov == "energy":
        if decay != "max" and float(decay) != 0.0:
            raise LMIInfeasible(
                f"the energy Lyapunov function (31) certifies no decay rate > 0 (requested "
                f"{decay}): V' has no d-d term. Achievable: lambda = 0 with velocity feedback "
                "(added damping), or use lyapunov='extended' (Theorem 2) for a rate.")
        theta = float(margin)
        if not 0.0 <= theta < 1.0:
            raise ValueError("for the energy design margin is the damping fraction kept, in [0, 1)")
        tv = None if target is None else target[:, :rv]
        if target is not None:
            info["target_L_d_dropped_norm"] = float(np.linalg.norm(target[:, rv:]))
        if method == "reduced":
            Lv, dinfo = lmi.energy_design(lin, Wv, theta, objective, tv, gain_bound)
        else:
            Lv, dinfo = lmi.full_energy_design(lin, Wv, min(theta + 0.01 * max(theta, 0.01), 0.999),
                                               objective, tv, gain_bound)
        L = np.hstack([Lv, np.zeros((m, rd))])
        info["design"] = dinfo
        cert = certify(lin, proj, L, "energy", 0.0, 0.0, theta / 2)
        info["open_loop_decay"] = 0.0
        info["time_s"] = time.perf_counter() - t0
        if not cert.verified:
            raise lmi.CertificateFailed(f"the energy design failed its own check: {cert.details}")
        return _attach(Controller(L, Vv, Vd, Wv, Wd, u0, 0.0, 0.0, cert, "energy", _jsonable(info)), lin)

    if lyapunov != "extended":
        raise ValueError(f"lyapunov must be 'extended' or 'energy', got {lyapunov!r}")
    if eps is None:
        ch = choose_eps(lin)
        eps = ch.eps
        info["eps_choice"] = dict(eps=ch.eps, open_loop_rate=ch.rate, at_bound=ch.at_bound,
                                  evaluated=ch.evaluated)
    else:
        eps = float(eps)
    info["p_eps_check"] = lmi.check_p_eps(lin, eps)
    if decay == "max" and not (0 < backoff and backoff + margin < 1 and margin > 0):
        raise ValueError("decay='max' needs 0 < backoff, 0 < margin and backoff + margin < 1")

    t1 = time.perf_counter()
    if method == "reduced":
        md = lmi.max_decay(lin, W, eps, rtol=rtol)
        lam_star, lam_up, mu1 = md.lower, md.upper, md.open_loop
        info["max_decay"] = dict(lower=md.lower, upper=md.upper, tests=len(md.history),
                                 pencil_eigs=md.mus.tolist())
    else:
        mu1 = lmi.open_loop_decay(lin, eps)
        lam_star, _, status = lmi.full_max_decay(lin, W, eps)
        lam_up = lam_star
        info["max_decay"] = dict(lower=lam_star, upper=lam_star, sdp_status=status)
    info["open_loop_decay"] = mu1
    info["time_max_decay_s"] = time.perf_counter() - t1
    if lam_star <= 0:
        raise LMIInfeasible(f"no gain certifies any positive rate with eps = {eps:g} (largest "
                            f"certified rate {lam_star:.4g}, open loop {mu1:.4g}); try another eps")
    if backoff_from not in ("open_loop", "zero"):
        raise ValueError(f"backoff_from must be 'open_loop' or 'zero', got {backoff_from!r}")
    base = mu1 if (backoff_from == "open_loop" and lam_star > mu1) else 0.0
    if base > 0 and method == "reduced" and (lam_up - lam_star) > 0.02 * (lam_star - base):
        # the bracket of lambda* must be narrow against the span the design works in
        md = lmi.max_decay(lin, W, eps, rtol=0.01 * (lam_star - base) / lam_star, mus=md.mus)
        lam_star, lam_up = md.lower, md.upper
        info["max_decay"].update(lower=md.lower, upper=md.upper, refined=True)
    span = lam_star - base
    info["backoff"] = dict(base=base, span=span, backoff=backoff, margin=margin, backoff_from=backoff_from)
    delta = margin * span
    if decay == "max":
        lam_c = base + backoff * span
    else:
        lam_c = float(decay)
    lam_d = lam_c + delta
    msg = (f"decay {lam_c:.6g} (+ margin {delta:.3g}) is not certifiable with eps = {eps:g}: "
           f"the largest certified rate lambda* is in [{lam_star:.6g}, {lam_up:.6g}]; "
           f"achievable: decay < {lam_star - delta:.6g} (margin {margin:g} of the span); the open "
           f"loop alone certifies {mu1:.6g}.")
    if lam_d >= lam_up or (method == "full" and lam_d >= lam_star):
        raise LMIInfeasible(msg)
    t2 = time.perf_counter()
    if method == "reduced":
        test = lmi.reduced_test(lin, W, eps, lam_d)      # exact, also inside (lower, upper)
        if not test.feasible:
            raise LMIInfeasible(msg + f" (exact test at {lam_d:.6g}: {test.reason})")
        L, dinfo = lmi.reduced_gain(test, objective, target, gain_bound)
    else:
        L, dinfo = lmi.full_design(lin, W, eps, lam_d, objective, target, gain_bound)
    info["design"] = dinfo
    info["time_design_s"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    cert = certify(lin, proj, L, "extended", eps, lam_c, delta / 2)
    info["time_certificate_s"] = time.perf_counter() - t3
    cert.details["open_loop_decay"] = mu1
    cert.details["max_decay"] = lam_star
    info["time_s"] = time.perf_counter() - t0
    if not cert.verified:
        raise lmi.CertificateFailed(f"the designed gain failed its own check at lambda = "
                                    f"{lam_c:.6g} + {delta / 2:.3g}: {cert.details}")
    return _attach(Controller(np.asarray(L, float), Vv, Vd, Wv, Wd, u0, float(lam_c), float(eps), cert,
                              "extended", _jsonable(info)), lin)


# ----------------------------------------------------------------------------------------------
# LQR baseline on the reduced model (no guarantee) and a full-order stability check
# ----------------------------------------------------------------------------------------------
def reduced_model(lin, proj):
    """xi' = A_r xi + B_r u with A_r = W^T A V, B_r = W^T B (eq. 18, structure preserving).

    A_r = [[-Wv^T M^-1 D Vv, -Wv^T M^-1 K Vd], [Wd^T Vv, 0]], B_r = [[Wv^T M^-1 H^T], [0]];
    M^-1 is applied by a sparse factorisation to the few columns only."""
    Vv, Vd, Wv, Wd = _proj_parts(proj)
    M, K, D, H = lmi.system_matrices(lin)
    lu = spla.splu(M.tocsc())
    rv, rd, m = Vv.shape[1], Vd.shape[1], H.shape[0]
    X = lu.solve(np.hstack([D @ Vv, K @ Vd, H.T.toarray()]))
    MiDV, MiKV, MiH = X[:, :rv], X[:, rv:rv + rd], X[:, rv + rd:]
    Ar = np.block([[-Wv.T @ MiDV, -Wv.T @ MiKV], [Wd.T @ Vv, np.zeros((rd, rd))]])
    Br = np.vstack([Wv.T @ MiH, np.zeros((rd, m))])
    return Ar, Br


def closed_loop_stability(lin, L, W, dense_max=1500, k=10, maxiter=1000):
    """Eigenvalues of the full-order closed loop E x' = (A_E + B_E L W^T) x, E = blkdiag(M, I).

    2n <= dense_max: all eigenvalues (dense generalised eig): ``stable`` is exact up to
    rounding. Larger: the k eigenvalues nearest 0 by shift-invert Arnoldi (the slow modes of a
    damped structure; a Woodbury update for the low-rank feedback): an estimate, not a proof.
    Returns dict(stable (None if the sparse estimate did not converge), spectral_abscissa,
    method, eigs).
    """
    M, K, D, H = lmi.system_matrices(lin)
    n, m = M.shape[0], H.shape[0]
    L = np.atleast_2d(np.asarray(L, float))
    W = np.asarray(W, float)
    Bh = np.vstack([H.T.toarray(), np.zeros((n, m))])
    I = sp.identity(n, format="csr")
    A0 = sp.bmat([[-D, -K], [I, None]], format="csc")
    E = sp.block_diag([M, I], format="csc")
    if 2 * n <= dense_max:
        AE = A0.toarray() + Bh @ L @ W.T
        w = sla.eigvals(AE, E.toarray())
        w = w[np.isfinite(w)]
        a = float(np.max(w.real))
        return dict(stable=bool(a < 0), spectral_abscissa=a, eigs=w,
                    method="dense generalised eigenvalues of (A_E + B L W^T, blkdiag(M, I))")
    # Cayley transform: theta = (lambda + s) / (lambda - s) maps Re lambda < 0 into the unit disk,
    # so unstable eigenvalues are the largest |theta| (shift-invert at 0 would instead find the
    # accumulation point -1/beta of Rayleigh-overdamped stiff modes). s = 10 omega_1.
    w1 = spla.eigsh(K.tocsc(), k=1, M=M.tocsc(), sigma=0.0, which="LM", return_eigenvectors=False)
    s = 10.0 * float(np.sqrt(abs(w1[0])))
    BL = Bh @ L                                   # 2n x r
    lu = spla.splu((A0 - s * E).tocsc())
    Xi_B = lu.solve(BL)
    cap = np.eye(W.shape[1]) + W.T @ Xi_B

    def opinv(b):                                 # (A0 - sE + BL W^T)^-1 b (Woodbury)
        y = lu.solve(np.asarray(b).ravel())
        return y - Xi_B @ np.linalg.solve(cap, W.T @ y)

    def cay(x):
        x = np.ravel(x)
        return opinv(A0 @ x + BL @ (W.T @ x) + s * (E @ x))
    k = int(min(k, 2 * n - 2))
    Cop = spla.LinearOperator((2 * n, 2 * n), matvec=cay, dtype=float)
    note = ""
    try:
        th = spla.eigs(Cop, k=k, which="LM", ncv=min(2 * n - 1, max(2 * k + 1, 40)), tol=1e-8,
                       maxiter=maxiter, return_eigenvectors=False,
                       v0=np.random.default_rng(0).standard_normal(2 * n))
    except spla.ArpackNoConvergence as e:
        th = e.eigenvalues
        note = f" ({len(th)} of {k} converged)"
    th = th[np.abs(th - 1) > 0]
    w = s * (th + 1) / (th - 1)
    a = float(np.max(w.real)) if w.size else float("nan")
    if not w.size:
        note += "; nothing converged: stability unknown"
    return dict(stable=bool(a < 0) if w.size else None, spectral_abscissa=a, eigs=w,
                method=f"the {len(w)} eigenvalues of largest Cayley modulus "
                       f"|(lambda + s)/(lambda - s)| (s = {s:.3g}; Arnoldi, Woodbury for the "
                       f"feedback){note}: unstable eigenvalues come first, but this is an "
                       "estimate, not a proof")


def lqr_gain(lin, proj, Q=None, R=None, check=True):
    """LQR on the reduced model (:func:`reduced_model`): the baseline, with no guarantee.

    Q defaults to the reduced energy blkdiag(Vv^T M Vv, Vd^T K Vd), R to 1e-2 I. scipy's CARE
    gives K_lqr = R^-1 B_r^T X (u = -K_lqr xi, python-control's convention), so L = -K_lqr.
    The returned :class:`Controller` has certificate kind "none"; its details say whether the
    *full-order* closed loop is stable (:func:`closed_loop_stability`).
    """
    Vv, Vd, Wv, Wd = _proj_parts(proj)
    M, K, D, H = lmi.system_matrices(lin)
    m = H.shape[0]
    Ar, Br = reduced_model(lin, proj)
    if Q is None:
        Q = sla.block_diag(Vv.T @ (M @ Vv), Vd.T @ (K @ Vd))
    if R is None:
        R = 1e-2 * np.eye(m)
    R = np.atleast_2d(np.asarray(R, float))
    Q = np.asarray(Q, float)
    Q, R = 0.5 * (Q + Q.T), 0.5 * (R + R.T)
    X = sla.solve_continuous_are(Ar, Br, Q, R)
    Klqr = np.linalg.solve(R, Br.T @ X)
    L = -Klqr
    W = lmi._W_of(proj)
    details = dict(reduced_closed_loop_abscissa=float(np.max(np.linalg.eigvals(Ar + Br @ L).real)))
    method = "no certificate (LQR on the reduced model)"
    if check:
        st = closed_loop_stability(lin, L, W)
        details.update(full_order_stable=st["stable"], spectral_abscissa=st["spectral_abscissa"],
                       stability_method=st["method"])
        method += "; full-order stability: " + st["method"]
    cert = Certificate("none", 0.0, 0.0, False, method, details)
    u0 = getattr(lin, "u0", None)
    u0 = np.zeros(m) if u0 is None else np.asarray(u0, float).reshape(m)
    return _attach(Controller(L, Vv, Vd, Wv, Wd, u0, None, 0.0, cert, "lqr",
                              dict(Q=np.asarray(Q).tolist(), R=R.tolist())), lin)
