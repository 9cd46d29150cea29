r"""One gain certified for every robot in a box of uncertain material parameters.

The uncertain parameters are per-robot scalars, given as factors on the nominal linear model's
(a box :class:`ParameterBox`): Young's modulus E (K scales with it), density rho (M scales with
it) and the Rayleigh coefficients a [1/s], b [s] of D = a M + b K_co. At the nominal
equilibrium configuration, with theta = (e, r, f_a, f_b) those factors,

    M(theta) = r M_0,   K(theta) = e K_0,   D(theta) = f_a a_0 r M_0 + f_b e (D_0 - a_0 M_0)

(D_0 - a_0 M_0 = b_0 K_co: the corotated stiffness, linear in E at a fixed configuration, like the
whole tangent K, geometric term included, since every stress there is linear in E). Each entry
is *multi-affine* in theta: of degree at most one in each parameter separately (the products
f_a r and f_b e are bilinear, never quadratic).

The Lyapunov function is the family member V = x^T P(theta) x of warpsoft.control.lyapunov with
fixed (c, z_m, z_k, s), built from each model's own M, K, D: a parameter-dependent V, valid for a
robot whose parameters are unknown but constant. P(theta), sym(P(theta) A(theta)) and hence the
continuous condition Phi(theta, lambda) = sym(P A) + lambda P and the sampled condition Psi_0'
(warpsoft.control.sampled) are multi-affine in theta, and P B = s [H^T; c H^T] does not depend on
theta at all. With the common gain L the matrix

    Phi(theta) + (P B) L W^T + W L^T (P B)^T

is multi-affine in theta, so for every fixed x the quadratic form x^T (...) x is affine in each
parameter with the others fixed: its largest value over the box is attained at a vertex. Hence

    the condition holds at the 2^k vertices  =>  it holds for every theta in the box

(exactly; no gridding, no extra condition). The same argument gives P(theta) > 0 from the
vertices. The design is one small SDP over the shared gain: at each vertex the exact reduction of
warpsoft.control.lmi turns the 2n x 2n condition into an inertia count (one sparse factorisation)
plus the (m + r) x (m + r) LMI S_j + J(L) < 0 in the vertex's scaling; the gain must satisfy all
of them at once. The certificate re-checks every vertex independently (``certify``).

What it does not cover: the equilibrium itself moves with rho / E under gravity (a softer trunk
sags more), so each robot's own linearisation differs from the vertex model at the nominal
configuration by that shift. The box certificate is for the models at the nominal configuration;
:func:`certify_robust` also takes given models (``models=``, e.g. each vertex robot linearised at
its own equilibrium) and then states the models it checked, not the box (the dependence on theta
is no longer multi-affine).
"""
from __future__ import annotations

import copy
import itertools
import time
from dataclasses import asdict, dataclass

import numpy as np

from warpsoft.control import lmi, sampled, search
from warpsoft.control.design import (DEEPEN_BLENDS, FALLBACK_BACKOFFS, Certificate, Controller, _attach, _jsonable,
                                     _proj_parts, certify)
from warpsoft.control.lyapunov import Lyapunov, as_lyapunov
from warpsoft.errors import InvalidEps, LMIInfeasible, ModelError

__all__ = ["ParameterBox", "vertex_models", "scaled_model", "robust_design", "certify_robust", "RobustTest",
           "robust_test"]

PARAMETERS = ("young", "density", "rayleigh_mass", "rayleigh_stiffness")


@dataclass(frozen=True)
class ParameterBox:
    """Intervals (low, high) of factors on the nominal parameters (1.0 = nominal).

    young: Young's modulus E (K scales with it); density: rho (M scales with it);
    rayleigh_mass: a of D = a M + b K_co; rayleigh_stiffness: b. ``ParameterBox.relative(young=0.2,
    rayleigh_mass=0.5, rayleigh_stiffness=0.5)`` is E +-20%, a and b +-50%.
    """

    young: tuple = (1.0, 1.0)
    density: tuple = (1.0, 1.0)
    rayleigh_mass: tuple = (1.0, 1.0)
    rayleigh_stiffness: tuple = (1.0, 1.0)

    def __post_init__(self):
        for name in PARAMETERS:
            iv = getattr(self, name)
            try:
                lo, hi = (float(x) for x in iv)
            except (TypeError, ValueError):
                raise ModelError(f"ParameterBox.{name} must be a pair (low, high) of factors, got {iv!r}") from None
            if not (np.isfinite(lo) and np.isfinite(hi)):
                raise ModelError(f"ParameterBox.{name} = ({lo}, {hi}) is not finite")
            if lo > hi:
                raise ModelError(f"ParameterBox.{name}: the lower bound {lo:g} is above the upper bound {hi:g}; "
                                 "give (low, high)")
            positive = name in ("young", "density")
            if (positive and lo <= 0) or (not positive and lo < 0):
                what = "a non-positive modulus" if name == "young" else (
                    "a non-positive density" if name == "density" else "negative damping")
                raise ModelError(f"ParameterBox.{name} = ({lo:g}, {hi:g}) has {what} at its vertices (factor "
                                 f"{lo:g} on the nominal); the factors must be {'> 0' if positive else '>= 0'}")
            object.__setattr__(self, name, (lo, hi))

    @classmethod
    def relative(cls, young=0.0, density=0.0, rayleigh_mass=0.0, rayleigh_stiffness=0.0):
        """The box nominal * (1 -+ fraction) for each parameter (e.g. young=0.2 is E +-20%)."""
        return cls(*((1.0 - float(f), 1.0 + float(f)) for f in (young, density, rayleigh_mass, rayleigh_stiffness)))

    @property
    def uncertain(self):
        """The names of the parameters with a non-degenerate interval."""
        return [k for k in PARAMETERS if getattr(self, k)[0] != getattr(self, k)[1]]

    def vertices(self):
        """The 2^k vertices (k uncertain parameters) as dicts of factors; degenerate intervals once."""
        axes = [sorted(set(getattr(self, k))) for k in PARAMETERS]
        return [dict(zip(PARAMETERS, v)) for v in itertools.product(*axes)]

    def least_damped(self):
        """The index in :meth:`vertices` of the vertex whose modes are least damped: the lowest a and b
        factors, the lowest modulus and the highest density (modal damping a + b omega^2, omega^2 ~ E / rho)."""
        want = dict(young=self.young[0], density=self.density[1], rayleigh_mass=self.rayleigh_mass[0],
                    rayleigh_stiffness=self.rayleigh_stiffness[0])
        return self.vertices().index(want)

    def most_damped(self):
        """The index in :meth:`vertices` of the vertex whose modes are most damped (the opposite corner of
        :meth:`least_damped`: there the stiff modes are overdamped and slowest, near 1 / b)."""
        want = dict(young=self.young[1], density=self.density[0], rayleigh_mass=self.rayleigh_mass[1],
                    rayleigh_stiffness=self.rayleigh_stiffness[1])
        return self.vertices().index(want)

    def contains(self, factors, tol=1e-12):
        """Whether a dict of factors lies in the box."""
        return all(getattr(self, k)[0] - tol <= float(factors.get(k, 1.0)) <= getattr(self, k)[1] + tol
                   for k in PARAMETERS)

    def sample(self, n, seed=0, spread=1.0):
        """n factor dicts drawn uniformly in the box (``spread`` > 1 widens it about its centre,
        to sample outside the certified box; factors are kept > 0)."""
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(int(n)):
            row = {}
            for k in PARAMETERS:
                lo, hi = getattr(self, k)
                mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * spread
                row[k] = float(max(rng.uniform(mid - half, mid + half), 1e-3))
            out.append(row)
        return out

    def as_dict(self):
        return {k: list(v) for k, v in asdict(self).items()}


def _nominal_rayleigh(lin, rayleigh):
    if rayleigh is not None:
        a, b = (float(x) for x in rayleigh)
    else:
        info = getattr(lin, "info", None) or {}
        if "rayleigh_mass" not in info or "rayleigh_stiffness" not in info:
            raise ModelError("the linear model does not record its Rayleigh coefficients (lin.info['rayleigh_mass'], "
                             "['rayleigh_stiffness']): pass rayleigh=(a, b), D = a M + b K_co")
        a, b = float(info["rayleigh_mass"]), float(info["rayleigh_stiffness"])
    if a < 0 or b < 0 or not (np.isfinite(a) and np.isfinite(b)):
        raise ModelError(f"the nominal Rayleigh coefficients must be finite and >= 0 (a = {a!r}, b = {b!r})")
    return a, b


def scaled_model(lin, factors, rayleigh=None):
    """The linear model with E, rho, a, b scaled by ``factors`` at the nominal configuration (module
    docstring): M = r M_0, K = e K_0, D = f_a a_0 r M_0 + f_b e (D_0 - a_0 M_0). H, q0, u0, C unchanged."""
    a0, _ = _nominal_rayleigh(lin, rayleigh)
    f = {k: float(factors.get(k, 1.0)) for k in PARAMETERS}
    for k in factors:
        if k not in PARAMETERS:
            raise ModelError(f"unknown parameter {k!r}: use {PARAMETERS}")
    e, r, fa, fb = f["young"], f["density"], f["rayleigh_mass"], f["rayleigh_stiffness"]
    M0, K0, D0 = (lin.M.tocsr(), lin.K.tocsr(), lin.D.tocsr())
    out = copy.copy(lin)
    out.M = (r * M0).tocsr()
    out.K = (e * K0).tocsr()
    out.D = (fa * a0 * r * M0 + fb * e * (D0 - a0 * M0)).tocsr()
    out._lu = None
    info = dict(getattr(lin, "info", None) or {})
    info.update(parameter_factors=f)
    if "rayleigh_mass" in info:
        info["rayleigh_mass"] = fa * a0
        info["rayleigh_stiffness"] = fb * info["rayleigh_stiffness"]
    out.info = info
    return out


def vertex_models(lin, box, rayleigh=None):
    """[(factors, model)] for the box's vertices, each model from :func:`scaled_model`."""
    return [(v, scaled_model(lin, v, rayleigh)) for v in box.vertices()]


# ----------------------------------------------------------------------------------------------
@dataclass
class RobustTest:
    """The exact test at one rate over all vertices: feasible when one gain satisfies every vertex's
    reduced LMI (depth > 0)."""

    lam: float
    feasible: bool
    depth: float                  # max over L of min_j depth_j(L) / tau_j (> 0: a common gain exists)
    L_deep: np.ndarray | None     # the gain that attains it (true units)
    tests: list                   # the vertices' lmi.ReducedTest
    reason: str


def _vertex_conditions(models, W, lyap, dt):
    if dt is None:
        return [None] * len(models)
    return [sampled.sampled_condition(mdl, lyap, dt, W) for mdl in models]


def _vertex_test(mdl, W, lyap, lam, cond):
    return cond.test(lam) if cond is not None else lmi.reduced_test(mdl, W, lyap, lam)


def _inv_sqrt(S):
    """(-S)^(-1/2) for a negative definite S (eigen-decomposition)."""
    w, V = np.linalg.eigh(-0.5 * (S + S.T))
    return (V / np.sqrt(w)) @ V.T


def _whitened(test):
    """(A, B, S12): S + J(Lh) < 0  <=>  ||A (S12 + Lh) B||_2 < 1, A = (-S11)^-1/2, B = (-S22)^-1/2.

    (the Schur complement of S22 < 0.) The certified set of a trunk is thin (the blocks' largest
    eigenvalues are ~1e-6 of their norms), and in this form the SDP sees it at unit scale."""
    m = test.m
    S = test.S_hat
    return _inv_sqrt(S[:m, :m]), _inv_sqrt(S[m:, m:]), S[:m, m:]


def _vertex_norms(whitened, ratios, Lh):
    return [float(np.linalg.norm(A @ (S12 + ratio * Lh) @ B, 2)) for (A, B, S12), ratio in zip(whitened, ratios)]


def _common_gain_sdp(tests, objective="deepest", depth_rel=0.05, solver="CLARABEL"):
    """The common gain: the vertex j condition is ||A_j (S12_j + G_j o L) B_j||_2 < 1 (:func:`_whitened`,
    G_j o L the gain in vertex j's scaling). "deepest": max t with every norm <= 1 - t; "min_gain":
    min ||L||_F with every norm <= 1 - depth_rel t*. The variable is the gain in the first vertex's
    scaling. Returns (t* (> 0: a common gain exists), the deepest gain, the objective's gain or None)."""
    import cvxpy as cp

    t0 = tests[0]
    m, r = t0.m, t0.r
    base = np.outer(t0.sG, t0.sF)
    ratios = [np.outer(tj.sG, tj.sF) / base for tj in tests]
    try:
        white = [_whitened(tj) for tj in tests]
    except np.linalg.LinAlgError:
        return -np.inf, None, None
    if any(not np.all(np.isfinite(A)) or not np.all(np.isfinite(B)) for A, B, _ in white):
        return -np.inf, None, None
    Lh = cp.Variable((m, r))
    t = cp.Variable()

    def norms_at_most(level):
        return [cp.sigma_max(A @ (S12 + cp.multiply(ratio, Lh)) @ B) <= level
                for (A, B, S12), ratio in zip(white, ratios)]

    prob = cp.Problem(cp.Maximize(t), norms_at_most(1 - t) + [t <= 1.0])
    try:
        prob.solve(solver=solver)
    except cp.error.SolverError as e:
        raise LMIInfeasible(f"the robust gain SDP failed ({e})") from e
    if prob.status not in ("optimal", "optimal_inaccurate") or Lh.value is None:
        return -np.inf, None, None
    Lh_deep = np.array(Lh.value)
    tstar = 1.0 - max(_vertex_norms(white, ratios, Lh_deep))      # exact, not the solver's t
    L_deep = Lh_deep / base
    if objective == "deepest" or tstar <= 0:
        return float(tstar), L_deep, L_deep
    prob2 = cp.Problem(cp.Minimize(cp.norm(cp.multiply(Lh, 1.0 / base), "fro")), norms_at_most(1 - depth_rel * tstar))
    try:
        prob2.solve(solver=solver)
    except cp.error.SolverError:
        return float(tstar), L_deep, None
    if prob2.status not in ("optimal", "optimal_inaccurate") or Lh.value is None:
        return float(tstar), L_deep, None
    return float(tstar), L_deep, np.array(Lh.value) / base


def robust_test(models, W, lyap, lam, dt=None, conds=None, objective="deepest"):
    """:class:`RobustTest` of the rate ``lam`` [1/s] over the vertex models (one factorisation each)."""
    conds = conds if conds is not None else _vertex_conditions(models, W, lyap, dt)
    tests = []
    for k, (mdl, cond) in enumerate(zip(models, conds)):
        t = _vertex_test(mdl, W, lyap, lam, cond)
        tests.append(t)
        if not t.feasible:
            return RobustTest(lam, False, -np.inf, None, tests, f"vertex {k}: {t.reason}")
    depth, Ldeep, _ = _common_gain_sdp(tests, "deepest")
    ok = bool(depth > 0)
    return RobustTest(lam, ok, depth, Ldeep, tests,
                      "feasible" if ok else f"no common gain (best depth {depth:.3g})")


def certify_robust(lin, proj, L, box, lyapunov, decay=0.0, margin=0.0, *, dt=None, rayleigh=None, models=None,
                   dense=False, first_failure_stops=False):
    """Independent check of a gain over the box: :func:`warpsoft.control.design.certify` at every vertex
    (module docstring: the vertices suffice for the box). Returns a :class:`Certificate` whose details list
    each vertex's verdict; ``verified`` only if every vertex is. ``models``: [(label, linear model)] checked
    instead of the box's vertex models (e.g. robots linearised at their own equilibria); the statement then
    names those models, not the box. ``first_failure_stops``: check the least-damped vertex first and stop
    at the first failure (the design's trial gains; the details then list the vertices checked)."""
    lyap = as_lyapunov(lyapunov)
    vm = models if models is not None else vertex_models(lin, box, rayleigh)
    order = list(range(len(vm)))
    if first_failure_stops and models is None:
        k0 = box.least_damped()
        order = [k0] + [k for k in order if k != k0]
    per_vertex, ok = [], True
    for k in order:
        factors, mdl = vm[k]
        c = certify(mdl, proj, L, lyap, decay=decay, margin=margin, dt=dt, dense=dense)
        per_vertex.append(dict(vertex=k, factors=factors, verified=bool(c.verified), method=c.method,
                               reason=c.details.get("reason"),
                               dense_spectral_radius=c.details.get("dense_spectral_radius"),
                               dense_closed_loop_rate=c.details.get("dense_closed_loop_rate")))
        ok = ok and c.verified
        if first_failure_stops and not ok:
            break
    rate = decay + margin
    failed = [v["vertex"] for v in per_vertex if not v["verified"]]
    what = (f"V(x_(k+1)) <= exp(-{rate:.6g} * {dt:g}) V(x_k) along the sampled loop" if dt is not None
            else f"V' <= -{rate:.6g} V along the continuous closed loop")
    statement = (f"{lyap.describe()} built from each model's own M, K, D: {what}, for every model in the box "
                 f"{box.as_dict()} (factors on the nominal E, rho, a, b) at the nominal configuration, "
                 f"because the condition is multi-affine in the factors and holds at all {len(vm)} vertices")
    if models is not None:
        statement = f"{lyap.describe()}: {what} at each of the {len(vm)} given models (their own linearisations)"
    kind = "robust sampled" if dt is not None else "robust extended (37)"
    method = ("design.certify at every vertex (sparse LDL^T inertia + low-rank update; P > 0 re-checked at "
              "each vertex)")
    details = dict(box=box.as_dict(), vertices=per_vertex, failed_vertices=failed,
                   statement=statement if ok else f"NOT certified: vertices {failed} fail")
    return Certificate(kind, float(decay), float(margin), bool(ok), method, _jsonable(details),
                       None if dt is None else float(dt), lyap.as_dict())


def robust_design(lin, proj, box, *, dt=None, lyapunov=None, objective="min_gain", decay="max", backoff=0.9,
                  margin=0.05, rtol=0.05, rayleigh=None, u0=None, nominal=None, first_guess=None):
    """One gain L with V(theta) decreasing at the rate lambda for every model in ``box`` (module docstring).

    lyapunov: the family member: None (default) chooses it for the least-damped vertex
        (:meth:`ParameterBox.least_damped`, :func:`warpsoft.control.search.choose_lyapunov`); "nominal" takes
        ``nominal.certificate.lyapunov``; or a :class:`Lyapunov`. P(theta) > 0 is checked at every vertex.
    dt: None for the continuous loop, or the sampled loop's step [s] (as design_controller).
    decay: "max" (the largest rate lambda*_box a common gain certifies, bisected to ``rtol`` relative, then
        backed off to backoff * lambda*_box, and further (0.7, 0.5, 0.3) where a vertex's check cannot decide
        the gain there, ``info["backoff"]["used"]``) or a rate [1/s].
        The bisection starts from ``first_guess`` [1/s], else the nominal's lambda*, else the least-damped
        vertex's open-loop rate.
    objective: "min_gain" (the smallest ||L||_F at the rate) or "deepest" (the deepest common gain).
    nominal: optionally the nominal design (a :class:`Controller`): its lambda* is the first upper guess of
        the bisection (an upper bound when the member is the same: the box contains the nominal model).
    Returns a :class:`Controller` whose certificate (kind "robust ...") names the box, the rate and
    each vertex's independent verdict; ``info`` has the bisection record (``max_decay``), the backoff used,
    the member's choice, the factorisations counted and the timings.
    """
    t0 = time.perf_counter()
    Vv, Vd, Wv, Wd = _proj_parts(proj)
    W = lmi._W_of(proj)
    m = lmi.system_matrices(lin)[3].shape[0]
    if objective not in ("min_gain", "deepest"):
        raise ValueError(f"robust_design: objective must be 'min_gain' or 'deepest', got {objective!r}")
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite step > 0 [s] or None (got {dt!r})")
    if not (0 < backoff and 0 < margin and backoff + margin < 1):
        raise ValueError("robust_design needs 0 < backoff, 0 < margin and backoff + margin < 1")
    if u0 is None:
        u0 = getattr(lin, "u0", None)
    u0 = np.zeros(m) if u0 is None else np.asarray(u0, float).reshape(m)
    vm = vertex_models(lin, box, rayleigh)
    if lyapunov is None:
        # the member chosen for the least-damped vertex: the nominal's member can fail to be a Lyapunov
        # function at all where the damping is halved (its c exceeds what D - c M > 0 allows). (Maximising
        # the smaller surrogate rate of the least- and most-damped corners certified less on the trunks.)
        choice = search.choose_lyapunov(vm[box.least_damped()][1], W, dt=dt, closed_loop=True,
                                        V=np.hstack([Vv, Vd]))
        lyap, info_choice = choice.lyapunov, choice.as_dict()
    elif isinstance(lyapunov, str) and lyapunov == "nominal":
        if nominal is None or not nominal.certificate.lyapunov:
            raise ValueError("lyapunov='nominal' needs nominal= (a Controller with a Lyapunov member)")
        lyap = Lyapunov(**nominal.certificate.lyapunov)
    else:
        lyap = as_lyapunov(lyapunov)
    k0 = box.least_damped()           # tested first: the vertex most likely to fail a rate
    models = [vm[k0][1]] + [mdl for k, (_, mdl) in enumerate(vm) if k != k0]
    for k, (factors, mdl) in enumerate(vm):
        try:
            lmi.check_lyapunov(mdl, lyap)
        except InvalidEps as e:
            raise LMIInfeasible(f"robust_design: V is not positive definite at vertex {k} {factors}: {e}") from None
    conds = _vertex_conditions(models, W, lyap, dt)
    info = dict(box=box.as_dict(), vertices=len(vm), lyapunov=lyap.as_dict(), dt=dt, objective=objective)
    if lyapunov is None:
        info["lyapunov_choice"] = info_choice
    factorizations = 0

    history = []
    t1 = time.perf_counter()

    def test(lam):
        nonlocal factorizations
        rt = robust_test(models, W, lyap, lam, dt, conds)
        factorizations += len(rt.tests)
        history.append(dict(lam=float(lam), feasible=rt.feasible, depth=float(rt.depth), reason=rt.reason))
        return rt

    # lambda*_box: expand from a first guess while feasible, then bisect to rtol (every probe costs one
    # factorisation per vertex, stopping at the first vertex that fails)
    lo = 0.0
    hi = float(first_guess) if first_guess is not None else None
    if hi is None and nominal is not None and "max_decay" in nominal.info:
        hi = float(nominal.info["max_decay"].get("upper", nominal.info["max_decay"]["lower"]))
    if hi is None or not hi > 0:
        hi = max(lmi.open_loop_decay(models[0], lyap, rtol=1e-2), 1.0)
    while test(hi).feasible:
        lo, hi = hi, 2.0 * hi
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if test(mid).feasible else (lo, mid)
    lam_star = lo
    info["max_decay"] = dict(lower=lo, upper=hi, tests=len(history), history=history)
    info["time_max_decay_s"] = time.perf_counter() - t1
    if lam_star <= 0:
        raise LMIInfeasible(f"robust_design: no common gain certifies a positive rate over the box with "
                            f"{lyap.describe()} (tested {[h['lam'] for h in history]}: {history[-1]['reason']})")
    if decay != "max":
        lam_c = float(decay)
        if not (np.isfinite(lam_c) and 0 <= lam_c < lam_star):
            raise LMIInfeasible(f"robust_design: decay {decay!r} is not certifiable over the box: any rate < "
                                f"{lam_star:.6g} is")
    backoffs = [backoff] + ([b for b in FALLBACK_BACKOFFS if b < backoff] if decay == "max" else [])
    t2 = time.perf_counter()
    checks = 0
    for bo in backoffs:
        if decay == "max":
            span = lam_star
            lam_c = bo * span
        else:
            span = hi - lam_c
        delta = margin * span
        lam_d = lam_c + delta
        rt = robust_test(models, W, lyap, lam_d, dt, conds)
        factorizations += len(rt.tests)
        if not rt.feasible:
            raise LMIInfeasible(f"robust_design: the rate {lam_d:.6g} is not certifiable over the box: {rt.reason}")
        _, L_deep, L_obj = _common_gain_sdp(rt.tests, objective)
        L = L_obj if L_obj is not None else L_deep
        check = dict(decay=lam_c, margin=delta / 2, dt=dt, rayleigh=rayleigh, first_failure_stops=True)
        cert = certify_robust(lin, proj, L, box, lyap, **check)
        checks += len(cert.details["vertices"])
        blend = 0.0
        if not cert.verified and objective != "deepest":
            # the objective's gain sits at the set's edge, where a vertex's margin can be below what its check's
            # error bound resolves: move towards the deepest common gain until every vertex's check decides
            for b in DEEPEN_BLENDS:
                Lb = (1.0 - b) * L + b * L_deep
                cert = certify_robust(lin, proj, Lb, box, lyap, **check)
                checks += len(cert.details["vertices"])
                if cert.verified:
                    L, blend = Lb, b
                    break
        if cert.verified:
            break
    info["backoff"] = dict(backoff=backoff, used=bo, margin=margin)
    factorizations += 2 * checks       # each vertex check: P > 0 and the decrease condition
    info["blend_towards_deepest"] = blend
    info["time_design_and_certificate_s"] = time.perf_counter() - t2
    info["factorizations"] = factorizations
    info["time_s"] = time.perf_counter() - t0
    cert.details.update(max_decay=lam_star)
    if not cert.verified:
        raise lmi.CertificateFailed(f"the robust gain failed its own check at lambda = {lam_c:.6g}: "
                                    f"vertices {cert.details['failed_vertices']}")
    ctrl = Controller(np.asarray(L, float), Vv, Vd, Wv, Wd, u0, float(lam_c), lyap.eps, cert, "extended",
                      _jsonable(dict(info, robust=True)))
    return _attach(ctrl, lin)

