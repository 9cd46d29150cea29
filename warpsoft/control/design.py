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
import logging
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.control import deflation, lmi, sampled
from warpsoft.control.deflation import DeflatedLyapunov
from warpsoft.control.lyapunov import Lyapunov, as_lyapunov
from warpsoft.control.search import choose_eps, choose_lyapunov
from warpsoft.errors import InvalidEps, LMIInfeasible, ModelError, Undecided

log = logging.getLogger("warpsoft")

__all__ = ["Certificate", "Controller", "design_controller", "open_loop_decay", "open_loop_certificate",
           "choose_eps", "choose_lyapunov", "lqr_gain", "certify", "closed_loop_stability", "reduced_model",
           "check_sampling", "OBJECTIVES"]


@dataclass
class Certificate:
    """What a controller is proved to do.

    kind: "extended (37)" (V = x^T P x with P of the Lyapunov family, continuous time),
        "sampled" (the same V along the sampled loop at dt), "energy (31)", "open loop" (L = 0),
        or "none" (LQR baseline).
    lam: the certified decay rate lambda of V (V' <= -lam V, or V(x_{k+1}) <= e^{-lam dt} V(x_k)
        for the sampled loop; the state norm decays at lam / 2); 0.0 for the energy design.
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
    dt: float | None = None          # the sampling time [s] the certificate is for (None: continuous)
    lyapunov: dict | None = None     # the Lyapunov member (warpsoft.control.lyapunov.Lyapunov.as_dict())

    @property
    def rate(self):
        """The certified rate of V including the checked margin: lam + margin (0 for the energy)."""
        return 0.0 if self.kind.startswith("energy") else float(self.lam + self.margin)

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
    at decay / 2. eps: the paper's parameter of eq. (32) when V is a P_eps (0 for the energy
    design), else None; the Lyapunov member is ``certificate.lyapunov``. ``dt``: the sampling time
    [s] the certificate is for (None: a continuous-time certificate).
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

    @property
    def dt(self):
        return self.certificate.dt

    def feedback_for(self, simulator, implicit=False, u_min=-np.inf, u_max=np.inf, allow_other_dt=False,
                     allow_mismatch=False):
        """The per-step device feedback of this controller in `simulator` (so that
        ``simulator.run(T, tensions=ctrl)`` runs the closed loop); see warpsoft.control.feedback.

        Causal by default: u_k from the state at the start of the step, held over it (the loop the
        sampled certificate covers). ``implicit=True`` applies the law at the step's own end state
        (non-causal: no real controller can). A controller certified for one dt is refused in a
        simulator at another (``ModelError``) unless ``allow_other_dt=True`` (then a warning); one
        designed for another robot (its fingerprint: mesh, material, damping, gravity, masses, fixed
        nodes, cables) is refused unless ``allow_mismatch=True`` (a deliberate robustness run; a
        warning says the certificate does not apply)."""
        from warpsoft.control.feedback import StateFeedback

        if self.free_dofs is None or self.q_eq is None:
            raise ValueError("this controller does not know its linear model's free_dofs and q0 (it was designed "
                             "from a model without them); build ws.StateFeedback(sim, L, Wv, Wd, free_dofs, q0, u0)")
        check_sampling(self, simulator.dt, implicit, allow_other_dt)
        fp = self.info.get("robot_fingerprint")
        if fp is not None and fp != simulator.robot.fingerprint():
            msg = ("this controller was designed for another robot (its design model's fingerprint differs: mesh, "
                   "material, damping, gravity, masses, fixed nodes or cables changed)")
            if not allow_mismatch:
                raise ModelError(msg + "; its certificate does not apply here. Pass allow_mismatch=True for a deliberate "
                                       "robustness run")
            log.warning("%s: the run is NOT covered by the certificate", msg)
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
                 decay=np.nan if self.decay is None else self.decay, eps=np.nan if self.eps is None else self.eps,
                 free_dofs=np.zeros(0, int) if self.free_dofs is None else self.free_dofs,
                 q_eq=np.zeros(0) if self.q_eq is None else self.q_eq,
                 meta=json.dumps(_jsonable(dict(certificate=self.certificate.as_dict(),
                                                lyapunov=self.lyapunov, info=self.info))))

    @classmethod
    def load(cls, path, lin=None):
        """A saved controller. With `lin` (the linear model it is to be trusted on) the certificate
        is re-checked on it by :func:`certify`; without, it is marked unchecked (``verified`` False,
        ``details["unchecked"]`` says why): a file is not a proof. Non-finite gains or bases are a
        ``FileFormatError``."""
        from warpsoft.errors import FileFormatError

        z = np.load(path, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        c = dict(meta["certificate"])
        c["lam"] = c.pop("lambda")
        decay = float(z["decay"])
        for k in ("L", "Wv", "Wd", "Vv", "Vd", "u0"):
            if not np.all(np.isfinite(z[k])):
                raise FileFormatError(f"{path}: the controller's {k} has non-finite entries; the file is damaged")
        ctrl = cls(L=z["L"], Vv=z["Vv"], Vd=z["Vd"], Wv=z["Wv"], Wd=z["Wd"], u0=z["u0"],
                   decay=None if math.isnan(decay) else decay,
                   eps=None if math.isnan(float(z["eps"])) else float(z["eps"]),
                   certificate=Certificate(**c), lyapunov=meta["lyapunov"], info=meta["info"],
                   free_dofs=z["free_dofs"] if "free_dofs" in z.files and z["free_dofs"].size else None,
                   q_eq=z["q_eq"] if "q_eq" in z.files and z["q_eq"].size else None)
        cert = ctrl.certificate
        if cert.kind in ("none",):
            return ctrl
        if lin is None:
            cert.verified = False
            cert.details["unchecked"] = "loaded from a file: pass Controller.load(path, lin) to re-check it on a model"
            return ctrl
        ly = Lyapunov(**cert.lyapunov) if cert.lyapunov else ("energy" if cert.kind.startswith("energy") else None)
        if ly is None:
            raise FileFormatError(f"{path}: the certificate does not name its Lyapunov function; it cannot be re-checked")
        ctrl.certificate = certify(lin, ctrl, ctrl.L, ly, decay=cert.lam, margin=cert.margin, dt=cert.dt)
        ctrl.certificate.details["rechecked_on_load"] = True
        return ctrl


def check_sampling(ctrl, dt, implicit=False, allow_other_dt=False):
    """Refuse (ModelError) a controller certified for the sampled loop at one dt run at another
    dt, or run implicitly (a loop its certificate does not cover); warn instead with
    allow_other_dt=True."""
    cdt = getattr(ctrl.certificate, "dt", None)
    if cdt is None:
        return
    problem = None
    if abs(float(dt) - cdt) > 1e-9 * cdt:
        problem = (f"this controller's certificate is for the sampled loop at dt = {cdt:g} s, and the simulator "
                   f"steps at dt = {float(dt):g} s")
    elif implicit:
        problem = (f"this controller's certificate is for the causal sampled loop at dt = {cdt:g} s, not for the "
                   "implicit (non-causal) feedback")
    if problem is None:
        return
    if not allow_other_dt:
        raise ModelError(problem + ": design it for this dt (design_controller(..., dt=...)) or pass "
                                   "allow_other_dt=True to run it uncertified")
    log.warning("%s: the run is NOT covered by the certificate", problem)


def _attach(ctrl, lin):
    """Record the linear model's free DOFs and equilibrium (what the in-simulation feedback needs)."""
    free, q0 = getattr(lin, "free_dofs", None), getattr(lin, "q0", None)
    fp = (getattr(lin, "info", None) or {}).get("robot_fingerprint")
    if fp is not None:
        ctrl.info["robot_fingerprint"] = fp
    ctrl.free_dofs = None if free is None else np.asarray(free)
    ctrl.q_eq = None if q0 is None else np.asarray(q0, float).ravel()
    return ctrl


# ----------------------------------------------------------------------------------------------
def open_loop_decay(lin, eps=None, *, family="deflated", dt=None, lyapunov=None):
    """The largest rate lambda [1/s] that L = 0 certifies: V' <= -lambda V (or, with dt, the
    sampled V(x_{k+1}) <= e^{-lambda dt} V(x_k)).

    With no argument: the best certified rate of the default family, "deflated"
    (warpsoft.control.deflation: the slowest eigen-directions of A deflated, a member of "P_c+" for
    the rest), proved on the full model by :func:`warpsoft.control.deflation.deflated_open_loop_decay`;
    where that proves nothing (or M, K, D are not symmetric) the "P_c+" family's member
    (warpsoft.control.lyapunov; parameters from :func:`warpsoft.control.search.choose_lyapunov`).
    ``family="P_c+"`` or ``"P_c"``: that family alone. ``eps``: the paper's P_eps (eq. 32; eps = 0 the
    energy, rate 0). ``lyapunov``: a given :class:`Lyapunov` or
    :class:`~warpsoft.control.deflation.DeflatedLyapunov`. The rate is that of V; the state's norm
    decays at lambda / 2. For a member of the family: the smallest generalised eigenvalue of
    (-sym(P A), P) (eq. 34), estimated by the pencil's eigenvalue and proved from below by rigorous
    factorisation tests as close as they resolve (``warpsoft.control.lmi.open_loop_decay``). With dt,
    ln(1 + dt lambda_c) / dt of the continuous rate lambda_c: for L = 0 the sampled condition is the
    continuous one at (e^(lambda dt) - 1) / dt, for any P.
    """
    if lyapunov is None and eps is None and family == "deflated":
        lyapunov, rate = default_open_loop(lin)
        if rate is not None:
            return rate if dt is None else sampled.sampled_rate(rate, float(dt))
    if isinstance(lyapunov, DeflatedLyapunov):
        rate = deflation.deflated_open_loop_decay(lin, lyapunov)[0]
        return rate if dt is None else sampled.sampled_rate(rate, float(dt))
    if lyapunov is None:
        lyapunov = Lyapunov.paper(eps) if eps is not None else choose_lyapunov(lin, family=family,
                                                                                closed_loop=False).lyapunov
    if dt is not None:
        return sampled.sampled_open_loop_decay(lin, lyapunov, float(dt))
    return lmi.open_loop_decay(lin, lyapunov)


def default_open_loop(lin):
    """The default family's member for L = 0 and its proved continuous rate: (the deflated V, rate)
    where its proof passes, else (the "P_c+" member best for the open loop, None: not yet proved)."""
    try:
        ly = deflation.deflated_lyapunov(lin)
        return ly, deflation.deflated_open_loop_decay(lin, ly)[0]
    except (Undecided, LMIInfeasible, InvalidEps, ValueError) as e:
        log.info("deflated V not used for the open loop (%s); the P_c+ member instead", e)
        return choose_lyapunov(lin, family="P_c+", closed_loop=False).lyapunov, None


# ----------------------------------------------------------------------------------------------
def certify(lin, proj, L, lyapunov="extended", eps=None, decay=0.0, margin=0.0, *, dt=None, dense=False,
            shift_rel=None):
    """Independent full-order check of a given gain; returns a :class:`Certificate` (no raise).

    lyapunov: a :class:`Lyapunov` member, "extended" with the paper's ``eps``, or "energy".
    extended: P > 0 (re-checked exactly) and A_cl^T P + P A_cl + (decay + margin) P < 0 (eq. 37 for
    P_eps), decided by ``lmi.check_extended``; with ``dt``: the sampled loop's
    V(x_{k+1}) <= e^{-(decay + margin) dt} V(x_k) (``sampled.check_sampled``).
    energy: K > 0, L_d = 0 and 2(1 - margin) D - sym(H^T L_v Wv^T) > 0 (``lmi.check_energy``);
    decay must be 0. ``dense=True``: also the dense cross-check at any size (2n x 2n in memory).
    shift_rel: the first shift of the rigorous definiteness test (unit-diagonal units; default 1e-9),
    e.g. 1.5x the backward-error bound of an earlier check of a like matrix: the test must shift by
    more than its bound and refactors once (at twice the bound) where the first shift is too small.
    """
    Wv = np.asarray(proj.Wv, float)
    L = np.atleast_2d(np.asarray(L, float))
    rv = Wv.shape[1]
    dense_max = np.inf if dense else 800
    if not np.isfinite(decay) or decay < 0 or not np.isfinite(margin) or margin < 0:
        return Certificate("none", float(decay), float(margin), False, "not checked",
                           dict(reason=f"decay and margin must be finite and >= 0 (got {decay!r}, {margin!r}): a "
                                       "certificate of decrease, not of growth"))
    if not np.all(np.isfinite(L)):
        return Certificate("none", float(decay), float(margin), False, "not checked",
                           dict(reason="the gain has non-finite entries"))
    if isinstance(lyapunov, str) and lyapunov == "energy":
        lyap = Lyapunov.energy()
    elif isinstance(lyapunov, str) and lyapunov == "extended":
        if eps is None:
            raise ValueError("certify(lyapunov='extended') needs eps= (the paper's P_eps) or pass a Lyapunov member")
        lyap = Lyapunov.paper(eps)
    elif isinstance(lyapunov, DeflatedLyapunov):
        return _certify_deflated(lin, proj, L, lyapunov, float(decay), float(margin), dt, dense_max, shift_rel)
    elif isinstance(lyapunov, Lyapunov):
        lyap = lyapunov
    else:
        raise ValueError(f"lyapunov must be a Lyapunov member, a DeflatedLyapunov, 'extended' or 'energy', "
                         f"got {lyapunov!r}")
    try:
        pcheck = lmi.check_lyapunov(lin, lyap)
    except InvalidEps as e:
        return Certificate("none", float(decay), float(margin), False, "P > 0 failed", dict(reason=str(e)),
                           dt, lyap.as_dict())
    if lyap.is_energy:
        if decay:
            return Certificate("energy (31)", float(decay), float(margin), False,
                               "not checked", dict(reason="(31) certifies no rate > 0"), None, lyap.as_dict())
        chk = lmi.check_energy(lin, Wv, L[:, :rv], L[:, rv:], margin)
        return Certificate(
            "energy (31)", 0.0, float(margin), chk.ok, chk.method + "; K > 0 by a positive-pivot LDL^T",
            dict(chk.details, positive_definite=pcheck, statement=(
                "V = energy (eq. 24): V' = -v^T (2D - sym(H^T L_v Wv^T)) v <= "
                f"-{2 * margin:.3g} v^T D v <= 0 (added damping; L_d = 0). Asymptotic stability "
                "by LaSalle (V' = 0 forces v = 0, then K d = 0). No decay rate is certified: "
                "V' has no d-d term.")), None, lyap.as_dict())
    rate = decay + margin
    if dt is None:
        chk = lmi.check_extended(lin, lmi._W_of(proj), L, lyap, decay, margin, dense_max=dense_max,
                                 shift_rel=shift_rel)
        statement = (f"{lyap.describe()}: V' <= -{rate:.6g} V along the full-order linear closed loop; the state "
                     f"norm decays at {rate / 2:.6g} 1/s")
        kind = "extended (37)"
    else:
        if not np.any(L):
            # L = 0: Psi_0 < 0 is exactly the continuous condition at lambda' = (e^{lambda dt} - 1) / dt
            # ((P - dt sym(P A))^-1 P has the eigenvalues 1 / (1 + dt mu_i)), decided on 2n states
            lam_c = sampled.continuous_rate(rate, float(dt))
            chk = lmi.check_extended(lin, lmi._W_of(proj), L, lyap, lam_c, 0.0, dense_max=dense_max,
                                     shift_rel=shift_rel)
            chk.method = (f"L = 0: the sampled condition at {rate:.6g} is the continuous one at "
                          f"(e^(lambda dt) - 1)/dt = {lam_c:.6g}; " + chk.method)
        else:
            chk = sampled.check_sampled(lin, lmi._W_of(proj), L, lyap, float(dt), decay, margin, dense_max=dense_max,
                                        shift_rel=shift_rel)
        statement = (f"{lyap.describe()}: V(x_(k+1)) <= exp(-{rate:.6g} * {float(dt):g}) V(x_k) along the full-order "
                     "linearised implicit-Euler loop with u_k = u0 + L W^T x_k held over each step")
        kind = "sampled"
    method = chk.method + "; P > 0 by positive-pivot LDL^T of M and of the Schur complement"
    return Certificate(kind, float(decay), float(margin), chk.ok, method,
                       dict(chk.details, eps=lyap.eps, positive_definite=pcheck, statement=statement),
                       None if dt is None else float(dt), lyap.as_dict())


def _certify_deflated(lin, proj, L, lyap, decay, margin, dt, dense_max, shift_rel):
    """certify() for the deflated V (warpsoft.control.deflation.check_deflated): the continuous loop
    with any L, the sampled loop with L = 0 (the continuous condition at (e^(lambda dt) - 1) / dt)."""
    rate = decay + margin
    if dt is not None and np.any(L):
        return Certificate("none", decay, margin, False, "not checked",
                           dict(reason="the deflated V is certified for the continuous loop (any L) and for the "
                                       "sampled open loop (L = 0) only"), float(dt), lyap.as_dict())
    lam = rate if dt is None else sampled.continuous_rate(rate, float(dt))
    chk = deflation.check_deflated(lin, lmi._W_of(proj), L, lyap, lam, 0.0, dense_max=dense_max, shift_rel=shift_rel)
    if dt is None:
        statement = (f"{lyap.describe()}: V' <= -{rate:.6g} V along the full-order linear closed loop; the state "
                     f"norm decays at {rate / 2:.6g} 1/s")
        kind = "extended (37)"
    else:
        statement = (f"{lyap.describe()}: V(x_(k+1)) <= exp(-{rate:.6g} * {float(dt):g}) V(x_k) along the full-order "
                     "linearised implicit-Euler open loop (the continuous condition at "
                     f"(e^(lambda dt) - 1)/dt = {lam:.6g})")
        kind = "sampled"
    return Certificate(kind, decay, margin, chk.ok, chk.method, dict(chk.details, statement=statement),
                       None if dt is None else float(dt), lyap.as_dict())


def open_loop_certificate(lin, proj, lyapunov=None, dt=None, family="deflated"):
    """The certificate of L = 0: the open loop's rate with this member (default: the member of
    `family` best for the open loop, :func:`open_loop_decay`), checked like a gain's (sampled at dt
    if given) at 0.95 of the proved rate."""
    rate = None
    if lyapunov is None and family == "deflated":
        lyapunov, rate = default_open_loop(lin)
    elif lyapunov is None:
        lyapunov = choose_lyapunov(lin, family=family, closed_loop=False).lyapunov
    lyap = lyapunov if isinstance(lyapunov, DeflatedLyapunov) else as_lyapunov(lyapunov)
    if rate is None:
        rate = open_loop_decay(lin, lyapunov=lyap, dt=dt)
    elif dt is not None:
        rate = sampled.sampled_rate(rate, float(dt))
    m = lmi.system_matrices(lin)[3].shape[0]
    r = proj.Wv.shape[1] + proj.Wd.shape[1]
    # 5% below the bracketed rate: at the rate itself the matrix is singular and no check decides, and
    # close to it the smallest eigenvalue can be below what the backward-error bound resolves
    cert = certify(lin, proj, np.zeros((m, r)), lyap, decay=OPEN_LOOP_CERTIFIED_FRACTION * rate, dt=dt)
    cert.kind = "open loop" if dt is None else "open loop (sampled)"
    return cert


def _proj_parts(proj):
    Vv, Vd = np.asarray(proj.Vv, float), np.asarray(proj.Vd, float)
    Wv = np.asarray(getattr(proj, "Wv", None) if getattr(proj, "Wv", None) is not None else Vv,
                    float)
    Wd = np.asarray(getattr(proj, "Wd", None) if getattr(proj, "Wd", None) is not None else Vd,
                    float)
    return Vv, Vd, Wv, Wd


OPEN_LOOP_CERTIFIED_FRACTION = 0.95
OBJECTIVES = ("min_gain", "gain_bound", "nearest", "deepest")
# blends (1 - b) L + b L_deep tried when an objective's gain at the set's edge is not decided by the check
DEEPEN_BLENDS = (0.05, 0.2, 0.5, 1.0)
# with decay='max', the backoffs tried (below the requested one) when the check cannot decide a gain
FALLBACK_BACKOFFS = (0.7, 0.5, 0.3)


def design_controller(lin, proj, lyapunov="extended", eps=None, decay="max",
                      objective="min_gain", target=None, gain_bound=None, method="reduced",
                      backoff=None, margin=0.05, rtol=1e-3, u0=None, backoff_from="open_loop", *,
                      dt=None, family="P_c+", dense=False):
    """Design u = u0 + L xi_r with a full-order Lyapunov certificate (eq. 26, 31, 37).

    lyapunov: "extended" (V = x^T P x with P of the Lyapunov family, warpsoft.control.lyapunov),
        "energy" (eq. 31), or a given :class:`Lyapunov` member.
    eps: with "extended", the paper's P_eps (eq. 32; any eps > 0 with P_eps > 0, checked exactly,
        else ``InvalidEps`` names the admissible eps); eps="choose" picks it by
        :func:`warpsoft.control.search.choose_eps`. Default (None): the member of ``family``
        ("P_c+": c, z_m, z_k; or "P_c") with the largest rate any gain certifies, searched on the
        modal surrogate (``ctrl.info["lyapunov_choice"]``). The paper's family caps c below 1 1/s.
    dt: None designs and certifies the continuous closed loop; a step h [s] designs and certifies
        the sampled loop that runs (warpsoft.control.sampled): u_k = u0 + L W^T x_k held over each
        implicit-Euler step, V(x_{k+1}) <= e^{-lambda h} V(x_k). The simulator refuses the
        controller at another dt.
    decay: "max" or a rate lambda >= 0 [1/s] (the rate of V; the state norm decays at lambda / 2).
        "max": lambda* (the largest rate any gain certifies with this P, bracketed exactly,
        ``ctrl.info["max_decay"]``) sits where Phi(lambda) turns singular and a gain found there
        is a numerical accident, so the design backs off: with ``backoff_from="open_loop"``
        (default) within the interval that feedback adds, (mu, lambda*], mu the rate that L = 0
        certifies, lambda = mu + backoff * (lambda* - mu) (backoff default 0.9; 0.7 with dt: the
        sampled condition's certified set is thinner near lambda*, and gains there are too close
        to its edge for the independent check to decide); when the check cannot decide the gain
        there, the design backs off further (0.7, 0.5, 0.3 of the span; ``info["backoff"]["used"]``) (from zero if mu < 0 or
        ``backoff_from="zero"``). A float lambda below lambda* is granted, also at or below mu (with
        L = 0 under "min_gain"). The gain is designed at lambda + margin * span (span: lambda* minus
        the base, or the bracket's upper end minus lambda for a float) and the independent check verifies
        V' <= -(lambda + margin/2 * span) V (``certificate.margin``).
    objective over the convex set of certified gains (a small SDP, Clarabel):
        "min_gain": the smallest ||L||_F (L = 0 whenever the open loop already certifies);
        "deepest": the gain deepest inside the certified set (-S_12 of the exact reduction: the
            largest margin at this rate, and the most damping);
        "gain_bound": the most robustly certified gain with ||L||_2 <= gain_bound;
        "nearest": the certified gain nearest ``target`` (m x r, e.g. :func:`lqr_gain`'s) in
            Frobenius norm. ``gain_bound`` also bounds ||L||_2 for the other objectives.
    method: "reduced" (exact small reformulation, any size) or "full" (the direct 2n x 2n LMI
        with cvxpy/SCS or CVXOPT; small continuous models only).
    energy: only velocity feedback, L_d = 0; decay must be "max" or 0 (certified lambda = 0);
        ``margin`` is then the fraction theta of the damping kept by the design, and the check
        verifies V' <= -2 (theta/2) v^T D v (``certificate.margin`` = theta / 2).
    u0: the tensions the feedback adds to (default ``lin.u0`` if the model has it, else 0).
    dense: also cross-check the certificate densely at any size.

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
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}: use one of {OBJECTIVES}")
    if objective == "nearest" and target is None:
        raise ValueError("objective='nearest' needs target= (an m x r gain)")
    if target is not None:
        target = np.asarray(target, float)
        if target.shape != (m, rv + rd):
            raise ValueError(f"target has shape {target.shape}, expected {(m, rv + rd)}")
        if not np.all(np.isfinite(target)):
            raise ValueError("target has non-finite entries")
    if decay != "max":
        try:
            decay = float(decay)
        except (TypeError, ValueError):
            raise ValueError(f"decay must be 'max' or a number >= 0 [1/s], got {decay!r}") from None
        if not np.isfinite(decay) or decay < 0:
            raise ValueError(f"decay must be 'max' or a finite rate >= 0 [1/s] (got {decay!r}): a certificate of "
                             "decrease V' <= -decay V, not of growth")
    if dt is not None:
        dt = float(dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite step > 0 [s] or None (got {dt!r})")
        if method == "full":
            raise ValueError("method='full' is the continuous direct LMI; the sampled design (dt=) is 'reduced' only")
    if backoff is None:
        backoff = 0.9 if dt is None else 0.7
    info = dict(objective=objective, method=method, dt=dt)

    if isinstance(lyapunov, str) and lyapunov == "energy":
        return _design_energy(lin, proj, decay, margin, objective, target, gain_bound, method, u0, info, t0)
    if isinstance(lyapunov, Lyapunov):
        lyap = lyapunov
    elif isinstance(lyapunov, str) and lyapunov == "extended":
        if eps == "choose":
            ch = choose_eps(lin)
            info["eps_choice"] = dict(eps=ch.eps, open_loop_rate=ch.rate, at_bound=ch.at_bound, evaluated=ch.evaluated)
            lyap = Lyapunov.paper(ch.eps)
        elif eps is not None:
            lyap = Lyapunov.paper(float(eps))
        else:
            ch = choose_lyapunov(lin, W, dt=dt, family=family, closed_loop=True, V=np.hstack([Vv, Vd]))
            info["lyapunov_choice"] = ch.as_dict()
            lyap = ch.lyapunov
    else:
        raise ValueError(f"lyapunov must be 'extended', 'energy' or a Lyapunov member, got {lyapunov!r}")
    info["lyapunov"] = lyap.as_dict()
    info["p_check"] = lmi.check_lyapunov(lin, lyap, find_limit=True)
    if decay == "max" and not (0 < backoff and backoff + margin < 1 and margin > 0):
        raise ValueError("decay='max' needs 0 < backoff, 0 < margin and backoff + margin < 1")
    if not 0 < margin < 1:
        raise ValueError(f"margin must be in (0, 1), got {margin!r}")
    if backoff_from not in ("open_loop", "zero"):
        raise ValueError(f"backoff_from must be 'open_loop' or 'zero', got {backoff_from!r}")

    # lambda*: the largest certified rate with this P, bracketed exactly
    t1 = time.perf_counter()
    est = info.get("lyapunov_choice", {}).get("surrogate_rate")
    est_ol = info.get("lyapunov_choice", {}).get("surrogate_open_loop_rate")
    mu1, lam_star, lam_up, cond, md, info["max_decay"] = _largest_rate(lin, W, lyap, dt, method, rtol, est, est_ol)
    if "lyapunov_choice" in info and lam_star <= max(mu1, 0.0) * (1 + 1e-9):
        # the surrogate misjudged what feedback adds with this member: take the member with the best
        # open-loop rate instead (its lambda* is at least its certified open-loop rate)
        alt = choose_lyapunov(lin, family=family, closed_loop=False).lyapunov
        info["lyapunov_choice"]["fallback"] = dict(rejected=lyap.as_dict(), lambda_star=lam_star)
        lyap = alt
        info["lyapunov"] = lyap.as_dict()
        info["p_check"] = lmi.check_lyapunov(lin, lyap)
        mu1, lam_star, lam_up, cond, md, info["max_decay"] = _largest_rate(lin, W, lyap, dt, method, rtol)
    info["open_loop_decay"] = mu1
    info["time_max_decay_s"] = time.perf_counter() - t1
    if lam_star <= 0:
        raise LMIInfeasible(f"no gain certifies any positive rate with {lyap.describe()} (largest certified rate "
                            f"{lam_star:.4g}, open loop {mu1:.4g}); try another Lyapunov member or eps")
    base = mu1 if (backoff_from == "open_loop" and lam_star > mu1 and mu1 > 0) else 0.0
    if dt is None and method == "reduced" and (lam_up - lam_star) > 0.02 * (lam_star - base):
        # the bracket of lambda* must be narrow against the span the design works in
        md = lmi.max_decay(lin, W, lyap, rtol=0.01 * (lam_star - base) / lam_star, mus=md.mus,
                           open_loop=(md.open_loop, md.open_loop_upper))
        lam_star, lam_up = md.lower, md.upper
        info["max_decay"].update(lower=md.lower, upper=md.upper, refined=True)
    if decay == "max":
        span = lam_star - base
        lam_c = base + backoff * span
    else:
        lam_c = decay
        span = lam_up - lam_c        # the exact test decides inside the bracket (lower, upper)
    info["backoff"] = dict(base=base, span=span, backoff=backoff, margin=margin, backoff_from=backoff_from)
    delta = margin * span
    lam_d = lam_c + delta
    msg = (f"decay {lam_c:.6g} is not certifiable with {lyap.describe()}: the largest certified rate lambda* is in "
           f"[{lam_star:.6g}, {lam_up:.6g}]; achievable: any decay < {lam_star:.6g} (the open loop alone certifies "
           f"{mu1:.6g}).")
    if span <= 0 or lam_d >= lam_up or (method == "full" and lam_d >= lam_star):
        raise LMIInfeasible(msg)
    t2 = time.perf_counter()
    backoffs = [backoff] + ([b for b in FALLBACK_BACKOFFS if b < backoff] if decay == "max" else [])
    shift = None
    for k, bo in enumerate(backoffs):
        if k:                                   # the check did not decide: back off further
            lam_c = base + bo * span
            lam_d = lam_c + delta
            info["backoff"]["used"] = bo
        L, dinfo, test = _gain_at(lin, W, lyap, lam_d, cond, dt, method, objective, target, gain_bound, m, msg)
        info["design"] = dinfo
        info["time_design_s"] = time.perf_counter() - t2
        t3 = time.perf_counter()
        if shift is None and test is not None and np.isfinite(test.details.get("err", np.nan)):
            # the check's matrix is like the test's Phi (continuous); the sampled test's 2n Schur factor
            # has a smaller bound than the 4n check's, which then refactors once
            shift = max(1e-9, 4.4 * test.details["err"])
        cert = certify(lin, proj, L, lyap, decay=lam_c, margin=delta / 2, dt=dt, dense=dense, shift_rel=shift)
        shift = _next_shift(cert, shift)
        if not cert.verified and method == "reduced" and objective != "deepest":
            # the objective's gain sits at the certified set's edge, where the full-order matrix's margin
            # can be below what the check's backward-error bound resolves: move towards the set's deepest
            # point (-S_12) until the independent check decides (the blends are recorded)
            L_deep = test.from_hat(-test.S_hat[:m, m:])
            for b in DEEPEN_BLENDS:
                Lb = (1.0 - b) * L + b * L_deep
                if gain_bound is not None and np.linalg.norm(Lb, 2) > gain_bound * (1 + 1e-9):
                    continue
                cert = certify(lin, proj, Lb, lyap, decay=lam_c, margin=delta / 2, dt=dt, dense=dense,
                               shift_rel=shift)
                shift = _next_shift(cert, shift)
                if cert.verified:
                    L = Lb
                    info["design"]["blend_towards_deepest"] = b
                    break
        if cert.verified:
            break
    info["time_certificate_s"] = time.perf_counter() - t3
    cert.details["open_loop_decay"] = mu1
    cert.details["max_decay"] = lam_star
    info["time_s"] = time.perf_counter() - t0
    if not cert.verified:
        raise lmi.CertificateFailed(f"the designed gain failed its own check at lambda = "
                                    f"{lam_c:.6g} + {delta / 2:.3g}: {cert.details}")
    return _attach(Controller(np.asarray(L, float), Vv, Vd, Wv, Wd, u0, float(lam_c), lyap.eps, cert,
                              "extended", _jsonable(info)), lin)


def _next_shift(cert, shift):
    """The first shift for the next check: 1.5x the last check's backward-error bound where known (the
    next check's matrix differs only in the low-rank feedback term, and its bound by about 1%). The
    test needs only bound < shift; a larger shift than that costs resolution."""
    err = cert.details.get("backward_error_bound")
    return max(1e-9, 1.5 * err) if err is not None and np.isfinite(err) else shift


def _largest_rate(lin, W, lyap, dt, method, rtol, estimate=None, open_loop_estimate=None):
    """lambda* with this member: (mu1, lower, upper, sampled condition or None, lmi.MaxDecay or None,
    its record). mu1 is the open loop's certified rate; the bracket [lower, upper] of lambda* is
    exact for method "reduced" (continuous or sampled at dt), the SDP's value for "full"."""
    if dt is not None:
        # the search's lower end: the first proved rate (the certified open loop is open_loop_certificate's)
        mu1 = sampled.sampled_open_loop_decay(lin, lyap, dt, estimate=open_loop_estimate, refine=0.0)
        cond = sampled.sampled_condition(lin, lyap, dt, W)
        lo, hi, hist = sampled.sampled_max_decay(lin, W, lyap, dt, mu1, estimate=estimate, rtol=rtol, cond=cond)
        return mu1, lo, hi, cond, None, dict(lower=lo, upper=hi, tests=len(hist))
    if method == "reduced":
        md = lmi.max_decay(lin, W, lyap, rtol=rtol, estimate=estimate, open_loop_estimate=open_loop_estimate)
        return (md.open_loop, md.lower, md.upper, None, md,
                dict(lower=md.lower, upper=md.upper, tests=len(md.history), pencil_eigs=md.mus.tolist()))
    mu1 = lmi.open_loop_decay(lin, lyap)
    lam, _, status = lmi.full_max_decay(lin, W, lyap)
    return mu1, lam, lam, None, None, dict(lower=lam, upper=lam, sdp_status=status)


def _gain_at(lin, W, lyap, lam_d, cond, dt, method, objective, target, gain_bound, m, msg):
    """The objective's gain at the design rate lam_d (exact reduced test, or the direct LMI)."""
    test = None
    if method == "reduced":
        test = cond.test(lam_d) if dt is not None else lmi.reduced_test(lin, W, lyap, lam_d)
        if not test.feasible:
            raise LMIInfeasible(msg + f" (exact test at {lam_d:.6g}: {test.reason})")
        if objective == "deepest":
            return test.from_hat(-test.S_hat[:m, m:]), dict(status="deepest point -S_12 (exact)"), test
        L, dinfo = lmi.reduced_gain(test, objective, target, gain_bound)
        return L, dinfo, test
    if objective == "deepest":
        raise ValueError("objective='deepest' is defined by the reduced test: use method='reduced'")
    L, dinfo = lmi.full_design(lin, W, lyap, lam_d, objective, target, gain_bound)
    return L, dinfo, test


def _design_energy(lin, proj, decay, margin, objective, target, gain_bound, method, u0, info, t0):
    """The energy design (eq. 31): velocity feedback only, certified added damping."""
    Vv, Vd, Wv, Wd = _proj_parts(proj)
    m, rv, rd = lin.H.shape[0], Wv.shape[1], Wd.shape[1]
    if decay != "max" and float(decay) != 0.0:
        raise LMIInfeasible(
            f"the energy Lyapunov function (31) certifies no decay rate > 0 (requested "
            f"{decay}): V' has no d-d term. Achievable: lambda = 0 with velocity feedback "
            "(added damping), or use lyapunov='extended' for a rate.")
    if info.get("dt") is not None:
        raise ValueError("the energy design certifies no rate, so there is no sampled version of it: use "
                         "lyapunov='extended' with dt=")
    if objective == "deepest":
        raise ValueError("objective='deepest' is for the extended design")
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
