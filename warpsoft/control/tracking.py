r"""Tracking by gain scheduling: feedforward, certified state feedback and integral action.

A path of effector targets (waypoints, or a slow closed path) is tracked by

    u_k = clamp(u_ff(t_k) + L_j W_j^T (x_k - x_ref(t_k)) + z_k,  u_min, u_max),
    z_{k+1} = z_k + h k_i S_j^+ A (p_ref(t_k) - p(x_k))        (not while the clamp acts),

computed from the state x_k = (v_k, q_k) at the start of step k and held over it (the causal
sampled loop of ``design_controller(..., dt=h)``):

* **Design points** (:class:`DesignPoint`, :func:`design_point`): at each target p_j, inverse
  statics (``warpsoft.control.inverse_statics``) gives the tensions u_j >= pretension (pull-only
  with a margin) whose nonlinear equilibrium q_j puts the effector there; the robot is
  linearised at (q_j, u_j) (u0 != 0: the cable term u_j d^2 l/dq^2 is in K), reduced on a basis,
  and a certified sampled controller u = u_j + L_j W_j^T (x - x_eq_j) is designed there, with its
  certified region Omega_j (``warpsoft.control.region``: where no commanded tension leaves
  [u_min, u_max]).
* **Feedforward and reference** (:class:`Reference`): u_ff(t) and x_ref(t) = (v_ref, q_ref) come
  from equilibria along the path (:class:`Knot`: target, tensions, positions) in segments:
  :class:`Hold` (one equilibrium), :class:`Move` (the blend of two, smoothstep in time, so that
  the reference starts and stops at rest) and :class:`Loop` (a closed path through K equilibria,
  periodic cubic splines in its phase, at constant speed). A blend of two nearby equilibria is,
  to first order, an equilibrium of the linear model at either: the feedback acts on the error
  from a (nearly) static reference.
* **Gain schedule** (:class:`GainSchedule`): the switching rule is: at every step, the design
  point whose target is nearest the reference's current target (distance in the controlled
  coordinates; a tie goes to the lower index). A waypoint's own design point is therefore active
  once the reference has passed the midpoint towards it, and it stays active while it is held.
  The integral state z (a tension vector) is kept across a switch; feedforward and reference
  come from the path, so only the feedback gain changes at a switch.
* **Integral action**: the error e = A (p_ref - p) in the controlled coordinates (the rows of
  `axes`, e.g. the two directions across the tip's axis) is integrated into tensions through
  S_j^+, the pseudo-inverse of the *closed-loop* static sensitivity at the design point,

      S_j = A J (K_j - H_j^T L_dj Wd_j^T)^-1 H_j^T       (:func:`closed_loop_sensitivity`),

  (J the effectors' Jacobian; the displacement gain L_d stiffens the loop, so the open-loop
  dp/du of inverse statics would mis-scale it). In the quasi-static limit the error then obeys
  e' = -k_i e: k_i [1/s] is the rate at which a constant model error is removed, chosen slow
  against the certified loop (time-scale separation). z is frozen (conditional integration) in
  a step in which the clamp acts (anti-windup) and while the reference makes a fast move between
  waypoints (:class:`Move`; the dynamic lag there is not a model error).

What is proven, and what is not:

* Each design point's certificate (``DesignPoint.controller.certificate``, verified by the
  independent full-order check) covers its own linearised sampled loop u = u_j + L_j W_j^T
  (x - x_eq_j) at dt, and its region Omega_j says where that loop never clamps.
* The certificate does NOT cover the integral action (the integrator-augmented loop is not
  certified; :func:`integral_loop_check` computes the spectral radius of the augmented sampled
  linear loop instead: numerically, dense on small models and by Arnoldi (an estimate) on large
  ones, plus on the reduced model), nor the switching between design points (no dwell-time
  argument), nor the path between design points, nor a robot other than the design model
  (e.g. with another Young's modulus), nor the nonlinear robot away from q_j.
* With z != 0 the tension margins of Omega_j shrink by |z_i|: a state in Omega_j no longer
  implies that no tension is clamped; :meth:`TrackingController.history` counts the clamped steps.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.errors import CertificateFailed, LMIInfeasible, ModelError, Undecided

log = logging.getLogger("warpsoft")

__all__ = ["DesignPoint", "design_point", "design_points", "closed_loop_sensitivity", "axes_across", "GainSchedule",
           "Knot", "Hold", "Move", "Loop", "Reference", "ReferencePoint", "TrackingController", "integral_loop_check",
           "region_history"]


# ----------------------------------------------------------------------------- helpers
def _check_axes(axes, k=1):
    """(c, 3) orthonormal rows (None: the identity) and the (k c, 3 k) matrix acting on k effectors."""
    from warpsoft.control.inverse_statics import _axes

    A = _axes(axes)
    A = np.eye(3) if A is None else A
    return A, np.kron(np.eye(k), A)


def axes_across(direction, reference=(1.0, 0.0, 0.0)) -> np.ndarray:
    """(2, 3) orthonormal axes of the plane across `direction`: the first is `reference`
    projected on the plane (normalised), the second completes a right-handed frame
    (e1 x e2 = direction / |direction|). ModelError for a zero direction or a reference along it."""
    t = np.asarray(direction, dtype=np.float64).reshape(3)
    nt = float(np.linalg.norm(t))
    if not (np.isfinite(nt) and nt > 0):
        raise ModelError(f"axes_across: direction must be a finite non-zero vector; got {t.tolist()}")
    t = t / nt
    r = np.asarray(reference, dtype=np.float64).reshape(3)
    e1 = r - t * (t @ r)
    n1 = float(np.linalg.norm(e1))
    if not n1 > 1e-6 * max(float(np.linalg.norm(r)), 1e-300):
        raise ModelError(f"axes_across: the reference {r.tolist()} is along the direction {t.tolist()}; give another "
                         "reference direction")
    e1 /= n1
    return np.stack([e1, np.cross(t, e1)])


def _free_jacobian(effectors, free):
    return effectors.jacobian().tocsr()[:, free]


def closed_loop_sensitivity(lin, effectors, axes=None, ctrl=None) -> np.ndarray:
    """The static sensitivity of the controlled coordinates to added tensions, (k c, m) [m/N]:

        S = A J (K - H^T L_d Wd^T)^-1 H^T

    over the free DOFs of the linear model `lin` (K with the cable term), J the Jacobian of the
    k effectors (``EmbeddedPoints``), A the `axes` per effector (default all three coordinates).
    With `ctrl` (a Controller designed on `lin`) the state feedback's displacement gain is in the
    loop (its velocity gain has no static effect); without, it is the open-loop dp/du of inverse
    statics. (K - H^T L_d Wd^T)^-1 is applied by one sparse LU of K and the Woodbury identity.
    ModelError if the closed loop has no unique static equilibrium (singular)."""
    A, Ak = _check_axes(axes, len(effectors))
    free = np.asarray(lin.free_dofs)
    K = lin.K.tocsc()
    Ht = lin.H.toarray().T                            # (n, m)
    try:
        lu = spla.splu(K)
    except RuntimeError as exc:
        raise ModelError(f"closed_loop_sensitivity: the stiffness K is singular ({exc}); no static equilibrium") \
            from None
    Y = lu.solve(Ht)                                  # K^-1 H^T
    if ctrl is not None:
        Ld = np.asarray(ctrl.L_d, dtype=np.float64)   # (m, r_d)
        Wd = np.asarray(ctrl.Wd, dtype=np.float64)    # (n, r_d)
        if Wd.shape[0] != Y.shape[0] or Ld.shape[0] != Y.shape[1]:
            raise ModelError(f"closed_loop_sensitivity: the controller's basis has {Wd.shape[0]} rows and gain "
                             f"{Ld.shape[0]} cables, the model {Y.shape[0]} free DOFs and {Y.shape[1]} cables: pass "
                             "the linear model it was designed on")
        cap = np.eye(Wd.shape[1]) - Wd.T @ Y @ Ld
        if not np.isfinite(np.linalg.cond(cap)) or np.linalg.cond(cap) > 1e12:
            raise ModelError("closed_loop_sensitivity: K - H^T L_d Wd^T is singular: the closed loop has no unique "
                             "static equilibrium (is the controller stabilising?)")
        Y = Y + Y @ Ld @ np.linalg.solve(cap, Wd.T @ Y)
    J = _free_jacobian(effectors, free)
    return Ak @ np.asarray(J @ Y)


# ----------------------------------------------------------------------------- design points
@dataclass
class DesignPoint:
    """One point of a gain schedule: a certified controller at the equilibrium of one target.

    name: a label. target: (k, 3) the effectors' targets [m] (the reference there).
    u: (m,) the equilibrium tensions [N] (the design's u0 and the feedforward there).
    positions: (3N,) the equilibrium q_j [m]. lin: the LinearModel at (q_j, u_j) (cable term in K).
    controller: the certified Controller (u = u_j + L_j W_j^T (x - x_eq_j)), its certificate for
        the sampled loop at its dt. region: its certified Region (None if not computed).
    sensitivity: (k c, m) the closed-loop static sensitivity S_j [m/N] (:func:`closed_loop_sensitivity`);
        open_loop_sensitivity: the same without the feedback (inverse statics' dp/du).
    integral_map: (m, k c) S_j^+ [N/m], the integral term's tensions per unit of error.
    reached: whether inverse statics reached the target (within its reach_tol, along the axes).
    effector_positions: (k, 3) where the effectors are at q_j [m] (the full position, axial
        component included). info: timings and the inverse statics' message.
    """

    name: str
    target: np.ndarray
    u: np.ndarray
    positions: np.ndarray
    lin: object
    controller: object
    region: object
    sensitivity: np.ndarray
    open_loop_sensitivity: np.ndarray
    integral_map: np.ndarray
    reached: bool = True
    effector_positions: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def certificate_dict(self) -> dict:
        """The certificate and region of this point as plain JSON types."""
        c = self.controller.certificate
        out = dict(name=self.name, kind=c.kind, rate=float(c.rate), dt=c.dt, verified=bool(c.verified),
                   method=c.method, u0_N=[float(x) for x in self.u], target_m=np.asarray(self.target).tolist(),
                   gain_norm=float(np.linalg.norm(self.controller.L)))
        if self.region is not None:
            r = self.region
            out["region"] = dict(gamma=float(r.gamma), binding=r.binding, binding_bound=r.binding_bound,
                                 max_tension_deviation_N=(np.sqrt(r.gamma) * r.sigma).tolist()
                                 if np.isfinite(r.gamma) else None, message=r.message)
        return out


def design_point(robot, effectors, target, proj, *, dt, u_min=0.0, u_max=np.inf, pretension=0.1, axes=None,
                 u_init=None, guess=None, name="", inverse_options=None, design_options=None,
                 region=True) -> DesignPoint:
    """Design the certified controller of one target (the module docstring's design point).

    robot: the design model (a SoftRobot with cables). effectors: ``EmbeddedPoints`` of its mesh
        (``warpsoft.embed_points``). target: (k, 3) their targets [m].
    proj: the reduction basis (a Projection) or a function ``proj(lin) -> Projection`` (a POD per
        point); the certificate is full-order whatever the basis.
    dt: the step [s] of the sampled loop to certify (the simulator's). u_min, u_max: the actuator's
        tension bounds [N] (pull-only: u_min = 0). pretension: the least tension of any cable at
        the design point [N] (inverse statics' lower bound, > u_min): the margin the certified
        region needs below u0 (with u0_i = u_min the region is empty).
    axes: (c, 3) the controlled directions (default all three coordinates); inverse statics
        matches the target along them only, the other components follow.
    u_init, guess: inverse statics' start (tensions [N], positions (N, 3) [m]), e.g. a neighbour's.
    inverse_options: further options of ``inverse_statics`` (default a trust region max_step =
        0.1 N). design_options: further options of ``design_controller`` (e.g. a given Lyapunov
        member: ``lyapunov=``), or a list of such dicts tried in turn until one gives a verified
        design (the failures are recorded in ``info["design_failures"]``; if all fail,
        LMIInfeasible lists why).
    region: compute the certified region (``certified_region(ctrl, lin, u_min, u_max)``).
    """
    from warpsoft.control.design import design_controller
    from warpsoft.control.inverse_statics import inverse_statics
    from warpsoft.control.region import certified_region

    if not (np.isfinite(pretension) and pretension > float(np.max(u_min))):
        raise ModelError(f"design_point: pretension must exceed u_min ({float(np.max(u_min)):g} N) for a certified "
                         f"region with a margin; got {pretension!r} N")
    if not (dt is not None and np.isfinite(dt) and dt > 0):
        raise ModelError(f"design_point: dt must be the simulator's step [s] (> 0), the sampled loop to certify; got "
                         f"{dt!r}")
    t0 = time.perf_counter()
    opts = dict(max_step=0.1)
    opts.update(inverse_options or {})
    res = inverse_statics(robot, effectors, target, u_min=pretension, u_max=u_max, axes=axes, u_init=u_init,
                          guess=guess, **opts)
    t1 = time.perf_counter()
    if not res.reached:
        log.warning("design_point %s: %s", name, res.message)
    lin = robot.linearize(res.u, equilibrium=res.equilibrium)
    basis = proj(lin) if callable(proj) else proj
    t2 = time.perf_counter()
    attempts = list(design_options) if isinstance(design_options, (list, tuple)) else [design_options or {}]
    failures, ctrl = [], None
    for opts in attempts:
        try:
            ctrl = design_controller(lin, basis, dt=dt, u0=res.u, **opts)
            used = opts
            break
        except DESIGN_FAILURES as exc:
            failures.append(f"{_describe(opts)}: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}")
            log.info("design_point %s: %s", name, failures[-1])
    if ctrl is None:
        raise LMIInfeasible(f"design_point {name!r}: no certified design at this equilibrium: " + "; ".join(failures))
    t3 = time.perf_counter()
    reg = certified_region(ctrl, lin, u_min=u_min, u_max=u_max) if region else None
    S_cl = closed_loop_sensitivity(lin, effectors, axes, ctrl)
    S_ol = closed_loop_sensitivity(lin, effectors, axes)
    t4 = time.perf_counter()
    info = dict(inverse_statics=res.message, inverse_iterations=res.iterations, design_options=_describe(used),
                design_failures=failures,
                timings=dict(inverse_statics_s=t1 - t0, linearize_s=t2 - t1, design_s=t3 - t2, region_s=t4 - t3))
    return DesignPoint(name=name, target=np.asarray(res.targets, float), u=np.asarray(res.u, float).copy(),
                       positions=np.asarray(res.equilibrium.positions, float).ravel().copy(), lin=lin, controller=ctrl,
                       region=reg, sensitivity=S_cl, open_loop_sensitivity=S_ol, integral_map=np.linalg.pinv(S_cl),
                       reached=bool(res.reached), effector_positions=np.asarray(res.effector_positions, float),
                       info=info)


# what a design attempt may fail with (a ValueError too: a Lyapunov member whose open-loop rate is
# below -1/dt makes the sampled rate's logarithm fail), before the next attempt is tried
DESIGN_FAILURES = (LMIInfeasible, CertificateFailed, Undecided, ValueError)


def _describe(opts):
    out = {}
    for k, v in (opts or {}).items():
        out[k] = v.as_dict() if hasattr(v, "as_dict") else v
    return out or "design_controller's defaults"


def design_points(robot, effectors, targets, proj, *, dt, u_min=0.0, u_max=np.inf, pretension=0.1, axes=None,
                  u_init=None, guess=None, names=None, share_lyapunov=True, design_options=None, log_fn=None):
    """Design points along a sequence of targets (each (k, 3) [m]), each warm-started from the
    previous one's equilibrium (inverse statics from `u_init`, `guess` for the first).

    share_lyapunov: the first point searches its Lyapunov member (``design_controller``'s
    default, the costly part of a design); each next point tries the member of the point before
    it first, then its own search, then the "P_c" family's search (a member that fails at one
    equilibrium, e.g. not positive definite there, may serve at the next). design_options: further options of every
    attempt (e.g. ``rtol``). log_fn: called with a line per point. Returns the DesignPoints.
    """
    targets = list(targets)
    names = names or [f"point{j}" for j in range(len(targets))]
    base = dict(design_options or {})
    points, lyap = [], None
    u_prev, q_prev = u_init, guess
    for j, target in enumerate(targets):
        attempts = [dict(base)]
        if share_lyapunov and lyap is not None:
            attempts.insert(0, dict(base, lyapunov=lyap))
        attempts.append(dict(base, family="P_c"))
        p = design_point(robot, effectors, target, proj, dt=dt, u_min=u_min, u_max=u_max, pretension=pretension,
                         axes=axes, u_init=u_prev, guess=q_prev, name=names[j], design_options=attempts)
        if share_lyapunov:
            from warpsoft.control.lyapunov import Lyapunov

            lyap = Lyapunov(**p.controller.certificate.lyapunov)
        points.append(p)
        u_prev, q_prev = p.u, p.positions.reshape(-1, 3)
        if log_fn is not None:
            c = p.controller.certificate
            log_fn(f"  {p.name}: u = {np.round(p.u, 3).tolist()} N, certified rate {c.rate:.3g} 1/s (verified "
                   f"{c.verified}), region gamma {p.region.gamma:.3g}, ||L|| {np.linalg.norm(p.controller.L):.3g}, "
                   f"{'reached' if p.reached else 'NOT reached'} ({sum(p.info['timings'].values()):.1f} s"
                   f"{'; after ' + str(len(p.info['design_failures'])) + ' failed attempt(s)' if p.info['design_failures'] else ''})")
    return points


class GainSchedule:
    """Design points and the rule that picks one (module docstring: the switching rule).

    points: the :class:`DesignPoint` s (their order breaks ties). effectors: the
    ``EmbeddedPoints`` the targets are of. axes: the controlled directions (c, 3) (default all
    three coordinates).

    Refused (ModelError), with what is wrong: no points; points of different robots (free DOFs,
    cables, fingerprint), sampling times or bases' shapes; a controller whose u0 or equilibrium is
    not its point's; a target of the wrong shape; two points with the same target (the nearest
    would be ambiguous); a sensitivity without full row rank (the cables cannot move the
    controlled coordinates independently, so the integral action cannot remove an error there).
    """

    def __init__(self, points, effectors, axes=None):
        points = list(points)
        if not points:
            raise ModelError("GainSchedule: no design points; give at least one DesignPoint")
        self.points, self.effectors = points, effectors
        k = len(effectors)
        self.axes, self.Ak = _check_axes(axes, k)
        c = k * self.axes.shape[0]
        p0 = points[0]
        ctrl0 = p0.controller
        self.free_dofs = np.asarray(p0.lin.free_dofs)
        self.m = int(p0.u.size)
        self.dt = ctrl0.certificate.dt
        fp0 = (ctrl0.info or {}).get("robot_fingerprint")
        for j, p in enumerate(points):
            where = f"GainSchedule: design point {j} ({p.name!r})"
            ctrl = p.controller
            if not np.array_equal(np.asarray(p.lin.free_dofs), self.free_dofs):
                raise ModelError(f"{where} has other free DOFs than point 0: the points must be of one robot")
            if p.u.shape != (self.m,) or ctrl.L.shape[0] != self.m:
                raise ModelError(f"{where} has {p.u.size} tensions and a gain for {ctrl.L.shape[0]} cables; point 0 has "
                                 f"{self.m}: the points must be of one robot")
            fp = (ctrl.info or {}).get("robot_fingerprint")
            if fp0 is not None and fp is not None and fp != fp0:
                raise ModelError(f"{where} was designed for another robot than point 0 (fingerprints differ)")
            cdt = ctrl.certificate.dt
            if (cdt is None) != (self.dt is None) or (cdt is not None and abs(cdt - self.dt) > 1e-12 * self.dt):
                raise ModelError(f"{where} is certified for dt = {cdt} s, point 0 for dt = {self.dt} s: design every "
                                 "point for the step the simulator runs")
            if ctrl.Wv.shape[0] != self.free_dofs.size or ctrl.Wd.shape[0] != self.free_dofs.size:
                raise ModelError(f"{where}: its controller's bases have {ctrl.Wv.shape[0]} rows, the robot "
                                 f"{self.free_dofs.size} free DOFs")
            if not np.allclose(np.asarray(ctrl.u0, float), p.u, rtol=1e-9, atol=1e-12):
                raise ModelError(f"{where}: its controller's u0 {np.asarray(ctrl.u0).tolist()} N is not the point's "
                                 f"tensions {p.u.tolist()} N: design the controller at the point's equilibrium")
            if ctrl.q_eq is not None and np.abs(np.asarray(ctrl.q_eq, float).ravel() - p.positions).max() > 1e-9:
                raise ModelError(f"{where}: its controller was linearised at another equilibrium than the point's")
            t = np.asarray(p.target, dtype=np.float64)
            if t.shape == (3,) and k == 1:
                t = t.reshape(1, 3)
            if t.shape != (k, 3) or not np.all(np.isfinite(t)):
                raise ModelError(f"{where}: its target must be {k} finite point(s) (shape ({k}, 3)) [m]; got "
                                 f"{np.shape(p.target)}")
            p.target = t
            if p.integral_map.shape != (self.m, c) or p.sensitivity.shape != (c, self.m):
                raise ModelError(f"{where}: sensitivity {p.sensitivity.shape} and integral map {p.integral_map.shape} "
                                 f"must be ({c}, {self.m}) and ({self.m}, {c}) for {c} controlled coordinates")
            sv = np.linalg.svd(p.sensitivity, compute_uv=False)
            if c > self.m or sv[-1] <= 1e-9 * sv[0]:
                raise ModelError(f"{where}: its static sensitivity has rank < {c} (singular values {sv.tolist()} m/N): "
                                 "the cables cannot move the controlled coordinates independently; control fewer axes")
        self.targets = np.stack([(p.target @ self.axes.T).ravel() for p in points])     # (J, k c)
        if len(points) > 1:
            dist = np.linalg.norm(self.targets[:, None] - self.targets[None], axis=2)
            dist[np.diag_indices(len(points))] = np.inf
            i, j = np.unravel_index(np.argmin(dist), dist.shape)
            scale = max(float(np.abs(self.targets).max()), 1e-300)
            if dist[i, j] <= 1e-9 * scale:
                raise ModelError(f"GainSchedule: design points {min(i, j)} and {max(i, j)} have the same target (in the "
                                 "controlled coordinates), so the nearest one is ambiguous: remove one")

    def __len__(self):
        return len(self.points)

    def coordinates(self, p) -> np.ndarray:
        """The controlled coordinates (k c,) of effector positions p (k, 3) [m]."""
        p = np.asarray(p, dtype=np.float64).reshape(len(self.effectors), 3)
        return (p @ self.axes.T).ravel()

    def nearest(self, target) -> int:
        """The index of the design point whose target is nearest `target` (k, 3) [m] in the
        controlled coordinates (the switching rule); a tie goes to the lower index."""
        d = np.linalg.norm(self.targets - self.coordinates(target)[None], axis=1)
        return int(np.flatnonzero(d <= d.min())[0])

    def certificates(self) -> list:
        """Each design point's certificate and region (plain JSON types)."""
        return [p.certificate_dict() for p in self.points]

    @property
    def all_verified(self) -> bool:
        return all(bool(p.controller.certificate.verified) for p in self.points)


# ----------------------------------------------------------------------------- reference
@dataclass
class Knot:
    """An equilibrium along the path: the effectors' target (k, 3) [m], the tensions (m,) [N]
    that hold it and the positions (3N,) [m] there."""

    target: np.ndarray
    u: np.ndarray
    positions: np.ndarray

    @classmethod
    def of(cls, point: DesignPoint) -> "Knot":
        return cls(np.asarray(point.target, float), np.asarray(point.u, float), np.asarray(point.positions, float))


@dataclass
class ReferencePoint:
    """The reference at one time: target (k, 3) [m], feedforward tensions (m,) [N], positions
    and velocities (3N,) [m, m/s], the segment's index, and whether the integral action runs
    there (the segment's `integrate`)."""

    target: np.ndarray
    u: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    segment: int
    integrate: bool = True


def _positive_duration(d, what):
    try:
        d = float(d)
    except (TypeError, ValueError):
        d = float("nan")
    if not (np.isfinite(d) and d > 0):
        raise ModelError(f"{what}: duration must be a positive time [s]; got {d!r}")
    return d


class Hold:
    """Stay at one equilibrium (a Knot) for `duration` [s] (the integral action runs: `integrate`)."""

    def __init__(self, knot: Knot, duration, integrate=True):
        self.knot, self.duration = knot, _positive_duration(duration, "Hold")
        self.integrate = bool(integrate)

    def at(self, tau):
        k = self.knot
        return k.target, k.u, k.positions, np.zeros_like(k.positions)


class Move:
    """From equilibrium `a` to `b` in `duration` [s]: the blend (1 - s) a + s b of targets,
    tensions and positions, s(tau) = 3 r^2 - 2 r^3 (r = tau / duration: zero speed at both ends;
    shape="linear": s = r, constant speed). By default the integral action is frozen during a
    move (`integrate=False`): the tip lags a fast move dynamically, and integrating that lag
    winds the integrator up (an overshoot after the move); the model error is integrated at the
    holds and on slow paths."""

    def __init__(self, a: Knot, b: Knot, duration, shape="smooth", integrate=False):
        if shape not in ("smooth", "linear"):
            raise ModelError(f"Move: shape must be 'smooth' or 'linear'; got {shape!r}")
        self.a, self.b, self.shape = a, b, shape
        self.integrate = bool(integrate)
        self.duration = _positive_duration(duration, "Move")

    def at(self, tau):
        r = min(max(tau / self.duration, 0.0), 1.0)
        if self.shape == "smooth":
            s, ds = r * r * (3.0 - 2.0 * r), 6.0 * r * (1.0 - r) / self.duration
        else:
            s, ds = r, 1.0 / self.duration
        a, b = self.a, self.b
        q = (1.0 - s) * a.positions + s * b.positions
        return ((1.0 - s) * a.target + s * b.target, (1.0 - s) * a.u + s * b.u, q, ds * (b.positions - a.positions))


class Loop:
    """Once around a closed path through the equilibria `knots` (the first is not repeated at
    the end) in `duration` [s], at constant phase speed: tensions and positions are periodic
    cubic splines of the phase phi = tau / duration in [0, 1) (knot i at phi = i / K), the
    velocity their phase derivative over the duration; the target is ``target_fn(phi)`` (k, 3)
    [m] when given (the exact path), else the spline of the knots' targets. The integral action
    runs along it (`integrate`): a slow path is quasi-static."""

    def __init__(self, knots, duration, target_fn=None, integrate=True):
        from scipy.interpolate import CubicSpline

        knots = list(knots)
        if len(knots) < 3:
            raise ModelError(f"Loop: a closed path needs at least 3 knots; got {len(knots)}")
        self.duration = _positive_duration(duration, "Loop")
        K = len(knots)
        phi = np.arange(K + 1) / K
        close = lambda a: np.concatenate([a, a[:1]])  # noqa: E731
        self._u = CubicSpline(phi, close(np.stack([k.u for k in knots])), bc_type="periodic")
        self._q = CubicSpline(phi, close(np.stack([k.positions for k in knots])), bc_type="periodic")
        self._t = CubicSpline(phi, close(np.stack([np.asarray(k.target, float).ravel() for k in knots])),
                              bc_type="periodic")
        self._dq = self._q.derivative()
        self._shape = np.asarray(knots[0].target).shape
        self.target_fn = target_fn
        self.knots = knots
        self.integrate = bool(integrate)

    def at(self, tau):
        phi = min(max(tau / self.duration, 0.0), 1.0)
        target = (np.asarray(self.target_fn(phi), float).reshape(self._shape) if self.target_fn is not None
                  else self._t(phi).reshape(self._shape))
        return target, self._u(phi), self._q(phi), self._dq(phi) / self.duration


class Reference:
    """A path of segments (:class:`Hold`, :class:`Move`, :class:`Loop`) run one after the other
    from t = 0; after the last, its end holds (at zero velocity).

    ``reference(t)`` gives a :class:`ReferencePoint`; ``starts`` the segments' start times [s]."""

    def __init__(self, segments):
        self.segments = list(segments)
        if not self.segments:
            raise ModelError("Reference: no segments; give Hold, Move or Loop segments")
        self.starts = np.concatenate([[0.0], np.cumsum([s.duration for s in self.segments])])
        self.duration = float(self.starts[-1])

    def segment_at(self, t) -> int:
        i = int(np.searchsorted(self.starts, float(t), side="right") - 1)
        return min(max(i, 0), len(self.segments) - 1)

    def __call__(self, t) -> ReferencePoint:
        i = self.segment_at(t)
        seg = self.segments[i]
        tau = float(t) - self.starts[i]
        target, u, q, v = seg.at(min(tau, seg.duration))
        if tau > seg.duration:                      # after the end: hold the end at rest
            v = np.zeros_like(v)
        return ReferencePoint(np.asarray(target, float), np.asarray(u, float), np.asarray(q, float),
                              np.asarray(v, float), i, bool(getattr(seg, "integrate", True)))


# ----------------------------------------------------------------------------- the controller
class TrackingController:
    """The tracking law of the module docstring as a host callback ``tensions(t, state)`` for
    ``Simulator.run`` (u_k from the state at the start of step k, held over the step).

    schedule: the :class:`GainSchedule`; reference: the :class:`Reference`; dt: the simulator's
    step [s] (the integrator's step; it must be the schedule's certified dt when feedback is on).
    integral_rate: k_i [1/s], the rate at which the integral action removes a constant error in
    the quasi-static limit (0 or integral=False: none). feedback: False gives the feedforward
    u_ff(t) alone (open-loop inverse statics; the integral needs the feedback's schedule only for
    its map S_j^+). u_min, u_max: the clamp [N]. anti_windup: freeze z in a clamped step.

    The integral action and the switching are not covered by the design points' certificates
    (module docstring). ``history()`` returns what each step did.
    """

    def __init__(self, schedule: GainSchedule, reference: Reference, dt, *, integral_rate=2.0, feedback=True,
                 integral=True, u_min=0.0, u_max=np.inf, anti_windup=True):
        self.schedule, self.reference = schedule, reference
        self.dt = float(dt)
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ModelError(f"TrackingController: dt must be the simulator's step [s] (> 0); got {dt!r}")
        if feedback and schedule.dt is not None and abs(schedule.dt - self.dt) > 1e-9 * self.dt:
            raise ModelError(f"TrackingController: the design points are certified for the sampled loop at dt = "
                             f"{schedule.dt:g} s, and the loop runs at dt = {self.dt:g} s: design them for this dt")
        ki = float(integral_rate)
        if not (np.isfinite(ki) and ki >= 0):
            raise ModelError(f"TrackingController: integral_rate must be a rate >= 0 [1/s]; got {integral_rate!r}")
        self.ki = ki if integral else 0.0
        self.feedback = bool(feedback)
        m = schedule.m
        self.u_min = np.broadcast_to(np.asarray(u_min, float), (m,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, float), (m,)).copy()
        if np.any(self.u_min > self.u_max):
            raise ModelError("TrackingController: u_min > u_max for some cable")
        self.anti_windup = bool(anti_windup)
        self.free = schedule.free_dofs
        self.reset()

    @property
    def integral(self) -> bool:
        return self.ki > 0

    def reset(self, z=None):
        """Clear the history and set the integral state z [N] (default zero)."""
        self.z = np.zeros(self.schedule.m) if z is None else np.asarray(z, float).reshape(self.schedule.m).copy()
        self._log = dict(time=[], step=[], point=[], error=[], z=[], commanded=[], u=[], clamped=[])
        self._last = None

    def evaluate(self, t, positions, velocities):
        """(u (m,), commanded (m,) before the clamp, design point index, error (k c,), whether the
        reference integrates here) at the state (positions, velocities) (N, 3) and time t, without
        updating z."""
        sch = self.schedule
        ref = self.reference(t)
        j = sch.nearest(ref.target)
        u = ref.u.copy()
        if self.feedback:
            ctrl = sch.points[j].controller
            q = np.asarray(positions, float).ravel()
            v = np.asarray(velocities, float).ravel()
            xi = np.concatenate([ctrl.Wv.T @ (v[self.free] - ref.velocities[self.free]),
                                 ctrl.Wd.T @ (q[self.free] - ref.positions[self.free])])
            u = u + ctrl.L @ xi
        u = u + self.z
        p = sch.effectors.positions(np.asarray(positions, float).reshape(-1, 3))
        e = sch.Ak @ (ref.target - p).ravel()
        return np.clip(u, self.u_min, self.u_max), u, j, e, ref.integrate

    def __call__(self, t, state):
        step = getattr(state, "step", None)
        if step is not None and self._last is not None and self._last[0] == step:
            return self._last[1].copy()               # the same step asked twice: no second integration
        uc, u, j, e, integrate = self.evaluate(t, state.positions, state.velocities)
        clamped = bool(np.any(uc != u))
        lg = self._log
        for key, val in (("time", float(t)), ("step", step), ("point", j), ("error", e), ("z", self.z.copy()),
                         ("commanded", u), ("u", uc), ("clamped", clamped)):
            lg[key].append(val)
        if self.ki > 0 and integrate and not (self.anti_windup and clamped):
            self.z = self.z + self.dt * self.ki * (self.schedule.points[j].integral_map @ e)
        self._last = (step, uc.copy())
        return uc

    def history(self) -> dict:
        """Per step: time [s], point (active design point), error (k c) [m], z (m) [N] (before the
        step's update), commanded (before the clamp) and u [N], clamped; and clamped_steps."""
        out = {k: np.asarray(v) for k, v in self._log.items()}
        out["clamped_steps"] = int(np.count_nonzero(out["clamped"])) if len(out["clamped"]) else 0
        return out


# ----------------------------------------------------------------------------- checks
def region_history(schedule: GainSchedule, reference: Reference, traj, points=None) -> dict:
    """Whether a run's error state x_k - x_ref(t_k) stayed in the certified region Omega_j of the
    design point j active at each sample (during a hold at a design point, x_ref = x_eq_j: the
    region's own question). `points`: the active index per sample (default: the switching rule at
    each sample's reference). Returns stayed_in_region, first_exit_time [s], max_V_over_gamma,
    fraction_inside, per design point the largest V / gamma while it was active, and per kind of
    segment (Hold, Move, Loop) whether the state stayed in the region there and its largest
    V / gamma; ``V_over_gamma`` (T,) is the history."""
    T = len(traj.times)
    free = schedule.free_dofs
    Q = traj.positions.reshape(T, -1)
    Vel = traj.velocities.reshape(T, -1)
    refs = [reference(t) for t in traj.times]
    idx = np.array([schedule.nearest(r.target) for r in refs]) if points is None else np.asarray(points)
    ratio = np.zeros(T)
    per_point = {}
    for j in np.unique(idx):
        region = schedule.points[j].region
        if region is None:
            raise ModelError(f"region_history: design point {j} has no certified region (design it with region=True)")
        ks = np.flatnonzero(idx == j)
        E = np.hstack([np.stack([Vel[k, free] - refs[k].velocities[free] for k in ks]),
                       np.stack([Q[k, free] - refs[k].positions[free] for k in ks])])
        V = region.V(E)
        g = region.gamma
        ratio[ks] = V / g if g > 0 and np.isfinite(g) else (0.0 if np.isinf(g) else np.where(V > 0, np.inf, 0.0))
        per_point[int(j)] = float(ratio[ks].max())
    inside = ratio <= 1.0 + 1e-12
    first = None if inside.all() else float(traj.times[np.flatnonzero(~inside)[0]])
    kinds = np.array([type(reference.segments[r.segment]).__name__ for r in refs])
    per_kind = {str(kd): dict(stayed_in_region=bool(inside[kinds == kd].all()),
                              max_V_over_gamma=float(ratio[kinds == kd].max())) for kd in np.unique(kinds)}
    return dict(stayed_in_region=bool(inside.all()), first_exit_time_s=first, max_V_over_gamma=float(ratio.max()),
                fraction_inside=float(np.mean(inside)), max_V_over_gamma_per_point=per_point, per_segment_kind=per_kind,
                V_over_gamma=ratio,
                definition="V_j(x_k - x_ref(t_k)) <= gamma_j of the design point j active at sample k")


def integral_loop_check(point: DesignPoint, effectors, axes, integral_rate, dt, *, dense_max=1200, k=8,
                        tol=1e-10) -> dict:
    r"""The spectral radius of the sampled *linear* loop with the integrator (not a certificate).

    At the design point, the linearised simulator step with u held (``sampled_system``):
    E x+ = F x + G u, u = L W^T x + S^+ w, and w+ = w - h k_i A J d (the in-plane error of a
    deviation d is -A J d; z = S^+ w is the integral term, which the update keeps in the range
    of S^+: the other directions of z never move, and are left out). The augmented step
    X = (x, w) -> X+ is stable iff its spectral radius is < 1. Computed densely for
    2n + c <= dense_max (all eigenvalues), else by Arnoldi on the step operator (the k
    eigenvalues of largest modulus, ARPACK; one sparse LU of M + h D + h^2 K): an estimate, not
    a proof. Also without the integrator (the certified loop) and on the reduced model (Galerkin
    with the controller's basis V, W: xi+ = (I - h A_r)^-1 (xi + h B_r u)) for comparison; the
    reduced check means little where the basis misses the static deflections that the integral
    term makes (``reduced_static_gain_error`` = ||C_r (-A_r)^-1 B_r S^+ - I||, 0 when exact).
    """
    from warpsoft.control.design import reduced_model
    from warpsoft.control.lmi import system_matrices

    lin, ctrl = point.lin, point.controller
    M, K, D, H = system_matrices(lin)
    n = M.shape[0]
    A, Ak = _check_axes(axes, len(effectors))
    J = _free_jacobian(effectors, np.asarray(lin.free_dofs))
    C = np.asarray((sp.csr_matrix(Ak) @ J).todense())                  # (c, n): e = -C d
    c = C.shape[0]
    ki = float(integral_rate)
    Sp = np.asarray(point.integral_map, float)                          # (m, c)
    LW = ctrl.L @ ctrl.W.T                                              # (m, 2n)
    Ht = H.T.tocsr()
    S = (M + dt * D + dt * dt * K).tocsc()
    out = dict(integral_rate=ki, dt=float(dt), integrator_states=int(c))
    t0 = time.perf_counter()
    lu = spla.splu(S)

    def step(X, with_w=True):
        v, d = X[:n], X[n:2 * n]
        u = LW @ X[:2 * n]
        if with_w:
            u = u + Sp @ X[2 * n:]
        v1 = lu.solve(M @ v - dt * (K @ d) + dt * (Ht @ u))
        parts = [v1, d + dt * v1]
        if with_w:
            parts.append(X[2 * n:] - dt * ki * (C @ d))
        return np.concatenate(parts)

    N = 2 * n + c
    if N <= dense_max:
        I = np.eye(N)
        Phi = np.column_stack([step(I[:, i]) for i in range(N)])
        w = np.linalg.eigvals(Phi)
        w0 = np.linalg.eigvals(Phi[:2 * n, :2 * n])
        out.update(method="dense eigenvalues of the augmented step matrix", spectral_radius=float(np.abs(w).max()),
                   spectral_radius_without_integral=float(np.abs(w0).max()))
    else:
        def radius(size, with_w):
            op = spla.LinearOperator((size, size), matvec=lambda x: step(np.ravel(x), with_w), dtype=float)
            ncv = min(size - 1, max(4 * k + 1, 40))
            v0 = np.random.default_rng(0).standard_normal(size)
            try:
                ev = spla.eigs(op, k=k, which="LM", ncv=ncv, tol=tol, maxiter=20000, v0=v0, return_eigenvectors=False)
                note = ""
            except spla.ArpackNoConvergence as exc:
                ev, note = exc.eigenvalues, f" ({len(exc.eigenvalues)} of {k} converged)"
            return (float(np.abs(ev).max()) if len(ev) else float("nan")), note
        r1, n1 = radius(N, True)
        r0, n0 = radius(2 * n, False)
        out.update(method=f"Arnoldi (ARPACK, the {k} eigenvalues of largest modulus of the augmented step operator): "
                          f"an estimate, not a proof{n1}{n0}", spectral_radius=r1, spectral_radius_without_integral=r0)
    out["time_s"] = time.perf_counter() - t0
    # the reduced model's augmented loop (x = V xi)
    Ar, Br = reduced_model(lin, ctrl)
    r = Ar.shape[0]
    Cr = np.hstack([np.zeros((c, ctrl.r_v)), C @ ctrl.Vd])              # e = -Cr xi
    Ti = np.linalg.inv(np.eye(r) - dt * Ar)
    Pr = Ti @ (np.eye(r) + dt * Br @ ctrl.L)
    Phr = np.block([[Pr, Ti @ (dt * Br @ Sp)], [-dt * ki * Cr, np.eye(c)]])
    # how well the reduced model reproduces the integrator's static loop gain (I when exact)
    Gr = Cr @ np.linalg.solve(-Ar, Br @ Sp)
    out["reduced_static_gain_error"] = float(np.linalg.norm(Gr - np.eye(c), 2))
    out["spectral_radius_reduced"] = float(np.abs(np.linalg.eigvals(Phr)).max())
    out["spectral_radius_reduced_without_integral"] = float(np.abs(np.linalg.eigvals(Pr)).max())
    rho = out["spectral_radius"]
    out["stable"] = bool(rho < 1.0) if np.isfinite(rho) else None
    rate = lambda x: float(-math.log(x) / dt) if np.isfinite(x) and 0 < x < 1 else None  # noqa: E731
    out["slowest_rate_per_s"] = rate(rho)
    out["slowest_rate_without_integral_per_s"] = rate(out["spectral_radius_without_integral"])
    out["covered_by_certificate"] = False
    return out
