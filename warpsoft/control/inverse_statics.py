"""Inverse statics: the cable tensions whose static equilibrium puts effector points on targets.

Given effector points of the body (`warpsoft.sim.points.EmbeddedPoints`, or rest-shape points
embedded here) and a target position for each [m], find tensions u [N] in [u_min, u_max]
(pull-only by default: u_min = 0) that minimise

    F(u) = sum_p ||A (x_p(q(u)) - t_p)||^2 + w ||u||^2      [m^2]

(A = I, all three coordinates, unless `axes` names fewer: then only the components of the
effector positions along those directions are matched and the others follow, e.g. a tip held
across its axis with its axial coordinate free) over the *nonlinear* static equilibrium q(u) of eq. (2), f(q) + P + H(q)^T u = 0, with a small
Tikhonov weight w on the tensions. As SoftRobots.Inverse does per step, each iteration
linearises the equilibrium map at the current equilibrium (q, u),

    dq/du = K_t(q, u)^-1 H(q)^T,      S = J_x dq/du   (3k x m) [m/N],

(K_t the tangent stiffness with the cable term u d^2 l/dq^2, `total_tangent`; J_x the constant
Jacobian of the embedded points), solves the box-constrained least-squares QP

    min_du ||x + S du - t||^2 + w ||u + du||^2    s.t.  u_min <= u + du <= u_max

(cvxpy with Clarabel; m variables, scaled to O(1); its interior-point solution is polished
to the exact solution of its active set, checked by the KKT signs), and Newton-solves the
equilibrium at the new tensions (`robot.equilibrium(u, guess=...)`), warm-started from the
linear prediction q + dq/du du (from the current q where that fails). A backtracking line
search on the true F (Armijo against the QP's predicted decrease) keeps every accepted step a
decrease; a step whose equilibrium does not converge is halved too. This is projected
Gauss-Newton: at a zero residual it converges quadratically, at an unreachable target linearly.
Its fixed points satisfy the KKT conditions of the nonlinear problem.

A target that cannot be reached gives the nearest reachable equilibrium (a local minimum of F)
with `reached=False` and a message; a NaN target, or one far outside the workspace, raises
ModelError.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from warpsoft.errors import ConvergenceError, ModelError
from warpsoft.linear.equilibrium import Equilibrium, total_tangent
from warpsoft.sim.points import EmbeddedPoints, embed_points

log = logging.getLogger("warpsoft")


@dataclass
class InverseStaticsResult:
    """The outcome of `inverse_statics`.

    Fields:
        u: (m,) the tensions [N]; `equilibrium`: the static equilibrium at u (an `Equilibrium`).
        cable_names, effector_names: the names of the cables (order of u) and of the effectors.
        effector_positions: (k, 3) where the effectors are at that equilibrium [m]; `targets` (k, 3) [m].
        residual_m: (k,) each effector's distance to its target [m]; `residual_rms_m`, `residual_max_m`
            their RMS and largest [m].
        active_lower, active_upper: names of the cables whose tension sits at u_min / u_max.
        gradient: (m,) dF/du at u [m^2/N] (KKT: >= 0 at an active lower bound, <= 0 at an active upper
            bound, about 0 in between); `sensitivity`: (3k, m) d(effector positions)/du there [m/N].
        objective: F(u) [m^2]; `regularization_weight`: w [m^2/N^2].
        reached: the largest residual is at most `reach_tol` [m]; `converged`: the iteration met its
            stopping test (else it ran out of iterations or the line search stalled: see `message`).
        message: what happened, in words ("reached: ...", "unreachable: nearest reachable equilibrium at ...").
        iterations: accepted QP steps; `equilibrium_solves`, `newton_iterations`: the equilibrium work
            (the first solve, from the rest shape or `guess`, included).
        timings: seconds, {"total", "equilibrium", "sensitivity", "qp"}.
        history: one dict per iteration (objective [m^2], step [N], alpha, residual_max_m).
        axes: (c, 3) the directions matched (None: all three); then residual_m, the gradient and the
            objective are of the components A (x_p - t_p), and `sensitivity` is still the full (3k, m).
    """

    u: np.ndarray
    equilibrium: Equilibrium
    cable_names: list
    effector_names: list
    effector_positions: np.ndarray
    targets: np.ndarray
    residual_m: np.ndarray
    residual_rms_m: float
    residual_max_m: float
    active_lower: list
    active_upper: list
    gradient: np.ndarray
    sensitivity: np.ndarray
    objective: float
    regularization_weight: float
    reached: bool
    converged: bool
    message: str
    iterations: int
    equilibrium_solves: int
    newton_iterations: int
    timings: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    axes: np.ndarray | None = None


# ----------------------------------------------------------------------------- building blocks
def effector_sensitivity(robot, effectors: EmbeddedPoints, q, u) -> np.ndarray:
    """d(effector positions)/du along the equilibrium map at the static equilibrium (q, u):
    S = J_x K_t(q, u)^-1 H(q)^T over the free DOFs, (3k x m) [m/N], row 3 p + axis.

    K_t is the exact tangent with the cable term (`total_tangent`), the derivative of minus the
    total force; H(q)^T the derivative of the cable force with respect to u. Raises
    ConvergenceError where K_t is singular (no unique equilibrium nearby).
    """
    return _sensitivities(robot, effectors, q, u)[0]


def _sensitivities(robot, effectors, q, u):
    """(S (3k x m) [m/N], dq/du over the free DOFs (n x m) [m/N]) at the equilibrium (q, u)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
    u = np.asarray(u, dtype=np.float64)
    free = robot.free_dofs
    K = total_tangent(robot, q, u, "tangent")[free][:, free].tocsc()
    H = robot.actuation_matrix(q)[:, free]
    try:
        dq_du = spla.splu(K).solve(np.ascontiguousarray(H.T))
    except RuntimeError as exc:
        raise ConvergenceError(f"inverse statics: the tangent stiffness at the equilibrium for u = {u.tolist()} N is "
                               f"singular ({exc}), so the equilibrium does not move smoothly with the tensions; "
                               "start from other tensions (u_init)") from None
    J = effectors.jacobian().tocsc()[:, free]
    return np.asarray(J @ dq_du), dq_du


def _bounds(robot, u_min, u_max):
    """(lo, hi), (m,) each [N]: scalars broadcast to every cable; NaN and lo > hi refused."""
    m = robot.num_cables
    names = [c.name for c in robot.cables]
    out = []
    for label, val, default in (("u_min", u_min, 0.0), ("u_max", u_max, np.inf)):
        val = default if val is None else val
        try:
            b = np.broadcast_to(np.asarray(val, dtype=np.float64), (m,)).copy()
        except (TypeError, ValueError):
            raise ModelError(f"inverse statics: {label} must be a number or one per cable ({m}: {names}) [N]; "
                             f"got {val!r}") from None
        if np.isnan(b).any():
            raise ModelError(f"inverse statics: {label} is NaN for cable(s) "
                             f"{[names[i] for i in np.flatnonzero(np.isnan(b))]}; give a tension bound in newtons")
        out.append(b)
    lo, hi = out
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        what = ", ".join(f"{names[i]!r}: u_min {lo[i]:g} N > u_max {hi[i]:g} N" for i in bad)
        raise ModelError(f"inverse statics: the tension bounds are empty for cable(s) {what}; give u_min <= u_max")
    if np.any(lo == np.inf) or np.any(hi == -np.inf):
        raise ModelError("inverse statics: u_min cannot be +inf nor u_max -inf; give finite tensions [N]")
    return lo, hi


def _effectors(robot, effectors) -> EmbeddedPoints:
    """`effectors` as EmbeddedPoints of this robot's mesh (rest-shape points are embedded here)."""
    if isinstance(effectors, EmbeddedPoints):
        if effectors.num_nodes != robot.num_nodes:
            raise ModelError(f"inverse statics: the effectors are embedded in a mesh of {effectors.num_nodes} nodes, "
                             f"the robot's has {robot.num_nodes}; embed them in robot.mesh")
        lo, hi = robot.mesh.bounds()
        dev = np.abs(effectors.positions(robot.mesh.nodes) - effectors.rest).max()
        if dev > 1e-9 * max(float(np.linalg.norm(hi - lo)), 1e-300):
            raise ModelError(f"inverse statics: the effectors' rest positions differ by {dev:.3g} m from where their "
                             "embedding puts them in the robot's rest shape: they were embedded in another mesh; "
                             "embed them in robot.mesh")
        return effectors
    pts = np.asarray(effectors, dtype=np.float64)
    k = 1 if pts.shape == (3,) else (len(pts) if pts.ndim == 2 else 0)
    return embed_points(robot.mesh, pts, names=[f"effector{i}" for i in range(k)] if k else None)


def _targets(effectors: EmbeddedPoints, targets) -> np.ndarray:
    k = len(effectors)
    try:
        t = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"inverse statics: targets must be a ({k}, 3) array of positions [m] ({exc})") from None
    if t.shape == (3,) and k == 1:
        t = t.reshape(1, 3)
    if t.shape != (k, 3):
        raise ModelError(f"inverse statics: {k} effector(s) {effectors.names} need {k} target(s), a ({k}, 3) array "
                         f"of positions [m]; got shape {t.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(t), axis=1))
    if bad.size:
        what = ", ".join(f"{effectors.names[i]!r}: {t[i].tolist()}" for i in bad)
        raise ModelError(f"inverse statics: the target(s) of {what} are NaN or infinite; give positions in metres")
    return t


def _check_workspace(robot, effectors, targets, factor):
    """ModelError for a target farther from its effector's rest position than `factor` times the
    robot's size (the diagonal of its rest bounding box): no equilibrium of the body gets there."""
    lo, hi = robot.mesh.bounds()
    size = float(np.linalg.norm(hi - lo))
    d = np.linalg.norm(targets - effectors.rest, axis=1)
    far = np.flatnonzero(d > factor * size)
    if far.size:
        what = "; ".join(f"{effectors.names[i]!r}: target {targets[i].tolist()} m is {d[i]:.3g} m from its rest "
                         f"position {effectors.rest[i].tolist()} m" for i in far)
        raise ModelError(f"inverse statics: target(s) far outside the workspace ({what}; the limit is "
                         f"workspace_factor {factor:g} x the robot's size {size:.3g} m = {factor * size:.3g} m); "
                         "give targets in metres near the robot, or raise workspace_factor")


def _axes(axes) -> np.ndarray | None:
    """`axes` as (c, 3) orthonormal rows, 1 <= c <= 3 (None: all three coordinates)."""
    if axes is None:
        return None
    try:
        A = np.atleast_2d(np.asarray(axes, dtype=np.float64))
    except (TypeError, ValueError):
        raise ModelError(f"inverse statics: axes must be (c, 3) directions (c = 1, 2 or 3); got {axes!r}") from None
    if A.ndim != 2 or A.shape[1] != 3 or not 1 <= A.shape[0] <= 3 or not np.all(np.isfinite(A)):
        raise ModelError(f"inverse statics: axes must be (c, 3) finite directions, c = 1, 2 or 3 (the components of "
                         f"the effector positions to match); got shape {A.shape}")
    dev = float(np.abs(A @ A.T - np.eye(A.shape[0])).max())
    if dev > 1e-9:
        raise ModelError(f"inverse statics: axes must be orthonormal rows (A A^T = I; off by {dev:.3g}); "
                         "orthonormalise them, e.g. numpy.linalg.qr(A.T)[0].T")
    return A


def _positive(name, val, allow_zero=False, allow_inf=False):
    try:
        x = float(val)
    except (TypeError, ValueError):
        x = float("nan")
    ok = (x >= 0.0 if allow_zero else x > 0.0) and (allow_inf or np.isfinite(x))
    if not ok:
        raise ModelError(f"inverse statics: {name} must be a number {'>=' if allow_zero else '>'} 0; got {val!r}")
    return x


def _solve_box_qp(G, h, lo_x, hi_x):
    """argmin ||G x - h||^2 over lo_x <= x <= hi_x (infinite bounds absent): Clarabel through
    cvxpy (at 1e-9, then at its default tolerances if that fails)."""
    import cvxpy as cp

    x = cp.Variable(G.shape[1])
    cons = []
    fl, fh = np.flatnonzero(np.isfinite(lo_x)), np.flatnonzero(np.isfinite(hi_x))
    if fl.size:
        cons.append(x[fl] >= lo_x[fl])
    if fh.size:
        cons.append(x[fh] <= hi_x[fh])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(G @ x - h)), cons)
    status = None
    for opts in (dict(tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9), {}):
        try:
            prob.solve(solver=cp.CLARABEL, **opts)
        except cp.error.SolverError as exc:
            status = f"solver error: {exc}"
            continue
        status = prob.status
        if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and x.value is not None:
            return np.clip(np.asarray(x.value, dtype=np.float64), lo_x, hi_x)
    raise ConvergenceError(f"inverse statics: the QP step failed in Clarabel ({status}); try max_step= (a smaller "
                           "step) or other u_init")


def _polish(G, h, lo_x, hi_x, x, detect=(1e-8, 1e-6, 1e-4, 1e-2), kkt_tol=1e-9):
    """The exact minimiser on the face of the box that `x` (an interior-point solution) points
    to: the bounds within `detect` (relative, tried in turn) of x held, the rest solved by least
    squares. Returned with the masks of the held bounds when it is feasible and meets the KKT
    signs (then it is the QP's exact solution, the problem being convex), else None."""
    for d in detect:
        at_lo = np.isfinite(lo_x) & (x - lo_x <= d * (1.0 + np.abs(lo_x)))
        at_hi = ~at_lo & np.isfinite(hi_x) & (hi_x - x <= d * (1.0 + np.abs(hi_x)))
        free = ~(at_lo | at_hi)
        xp = np.where(at_lo, lo_x, np.where(at_hi, hi_x, 0.0))
        if free.any():
            xp[free] = np.linalg.lstsq(G[:, free], h - G[:, ~free] @ xp[~free], rcond=None)[0]
        g = G.T @ (G @ xp - h)  # half the gradient
        tol = kkt_tol * max(float(np.abs(G.T @ h).max()), float(np.abs(G.T @ (G @ xp)).max()), 1e-300)
        if (np.all(xp[free] >= lo_x[free]) and np.all(xp[free] <= hi_x[free])
                and np.all(g[at_lo] >= -tol) and np.all(g[at_hi] <= tol)):
            return xp, at_lo, at_hi
    return None


def _qp_step(S, r, u, w, lo, hi, max_step):
    """The tensions v = u + du minimising ||S du - r||^2 + w ||u + du||^2 over lo <= v <= hi (and
    |du| <= max_step), with the model's decrease F0 - model(du) [m^2] (F0 its value at du = 0).

    Solved in scaled variables x = c du / L (c the columns' norms, L = sqrt(F0)), so the QP is
    O(1) whatever the units; a proximal term 1e-12 ||x||^2 keeps it strictly convex (a cable
    without effect and w = 0) and vanishes at a fixed point. Clarabel's solution is polished
    to the exact one of its active set (`_polish`), so tensions at a bound sit on it exactly.
    """
    m = len(u)
    F0 = float(r @ r + w * (u @ u))
    if F0 <= 0.0:
        return u.copy(), 0.0
    L = np.sqrt(F0)
    cn = np.linalg.norm(S, axis=0)
    cmax = float(cn.max())
    c = np.where(cn > 1e-12 * cmax, cn, cmax)
    A = S / c
    sw = np.sqrt(w)
    G = np.vstack([A, np.diag(sw / c), np.sqrt(1e-12) * np.eye(m)])
    h = np.concatenate([r / L, -sw * u / L, np.zeros(m)])
    bound_lo, bound_hi = c * (lo - u) / L, c * (hi - u) / L
    lo_x, hi_x = bound_lo, bound_hi
    if max_step is not None:
        lo_x = np.maximum(lo_x, -c * max_step / L)
        hi_x = np.minimum(hi_x, c * max_step / L)
    xv = _solve_box_qp(G, h, lo_x, hi_x)
    polished = _polish(G, h, lo_x, hi_x, xv)
    if polished is None:
        at_lo = at_hi = np.zeros(m, dtype=bool)
    else:
        xv, at_lo, at_hi = polished
    v = u + L * xv / c
    # where the QP's bound is the tension bound (not the trust region), put v on it exactly
    v = np.where(at_lo & (lo_x == bound_lo), lo, v)
    v = np.where(at_hi & (hi_x == bound_hi), hi, v)
    v = np.clip(v, lo, hi)
    model = np.sum((A @ xv - r / L) ** 2) + np.sum((sw * (u / L + xv / c)) ** 2)
    return v, float(F0 * max(1.0 - model, 0.0))


# ----------------------------------------------------------------------------- the solver
def inverse_statics(robot, effectors, targets, *, u_min=0.0, u_max=None, regularization=1e-6, u_init=None,
                    guess=None, tol=1e-7, objective_tol=1e-12, max_iterations=30, max_halvings=12,
                    max_step=None, reach_tol=1e-4, bound_tol=1e-6, workspace_factor=2.0,
                    equilibrium_options=None, axes=None) -> InverseStaticsResult:
    """Tensions in [u_min, u_max] whose nonlinear static equilibrium puts the effectors nearest the
    targets (least squares, regularised); see the module docstring for the method.

    Args:
        robot: a `SoftRobot` with cables and a fixed base.
        effectors: `EmbeddedPoints` of robot.mesh (`warpsoft.embed_points`), or (k, 3) points of the
            body in the rest shape [m] (embedded here, named "effector0", ...).
        targets: (k, 3) target positions [m], one per effector ((3,) for one effector).
        u_min, u_max: tension bounds [N], a number or one per cable; default pull-only, no upper
            bound (u_max = inf). u_min = u_max holds a cable at that tension.
        regularization: the weight of ||u||^2 relative to the largest squared sensitivity at the
            start: w = regularization * sigma_max(S_0)^2 [m^2/N^2] (dimensionless; 0 for none). It
            picks one solution among redundant cables; it biases u by about regularization *
            cond(S)^2 relative, so give 0 where the problem is well posed and u must be exact.
        u_init: starting tensions [N] (default zero), clipped to the bounds.
        guess: node positions (N, 3) [m] from which the first equilibrium is solved (default rest).
        tol: stop when a QP step changes no tension by more than tol times the largest tension.
        objective_tol: or when a step would decrease F by less than objective_tol times F.
        max_iterations: QP steps at most (then the result says it did not converge).
        max_halvings: line-search halvings of a step at most.
        max_step: largest change of any tension per step [N] (a trust region; default none).
        reach_tol: the target is reached when every effector is within reach_tol of it [m].
        bound_tol: a tension within bound_tol times the tension scale (the largest |u| or finite
            bound) of a bound counts as at that bound.
        workspace_factor: a target farther than workspace_factor times the robot's size (its rest
            bounding-box diagonal) from its effector's rest position is refused (ModelError).
        equilibrium_options: dict of options for `robot.equilibrium` (tol, max_iterations, ...).
        axes: (c, 3) orthonormal directions: match only the components of every effector's position
            along them (the residual, the reach test and the objective are of A (x_p - t_p)); the
            other components follow. Default None: all three coordinates.
    Returns an `InverseStaticsResult`. Raises ModelError for bad input, ConvergenceError where
    the first equilibrium or a QP fails.
    """
    t_start = time.perf_counter()
    robot.freeze()
    m = robot.num_cables
    if m == 0:
        raise ModelError("inverse statics: the robot has no cable to actuate; add cables with robot.add_cable(...)")
    names = [c.name for c in robot.cables]
    eff = _effectors(robot, effectors)
    tgt = _targets(eff, targets)
    lo, hi = _bounds(robot, u_min, u_max)
    A = _axes(axes)
    Ak = np.eye(3 * len(eff)) if A is None else np.kron(np.eye(len(eff)), A)   # the matched components
    reg = _positive("regularization", regularization, allow_zero=True)
    tol = _positive("tol", tol)
    objective_tol = _positive("objective_tol", objective_tol, allow_zero=True)
    reach_tol = _positive("reach_tol", reach_tol, allow_zero=True)
    bound_tol = _positive("bound_tol", bound_tol, allow_zero=True)
    workspace_factor = _positive("workspace_factor", workspace_factor, allow_inf=True)
    if max_step is not None:
        max_step = _positive("max_step", max_step)
    for name, val in (("max_iterations", max_iterations), ("max_halvings", max_halvings)):
        if isinstance(val, (bool, np.bool_)) or not isinstance(val, (int, np.integer)) or val < 0:
            raise ModelError(f"inverse statics: {name} must be an integer >= 0; got {val!r}")
    _check_workspace(robot, eff, tgt, workspace_factor)
    eq_opts = dict(equilibrium_options or {})
    if "guess" in eq_opts or "u0" in eq_opts:
        raise ModelError("inverse statics: equilibrium_options cannot set guess or u0; pass guess= or u_init=")
    u = np.zeros(m) if u_init is None else robot.check_tensions(u_init, "inverse statics u_init").copy()
    u = np.clip(u, lo, hi)

    timings = dict(equilibrium=0.0, sensitivity=0.0, qp=0.0)
    work = dict(solves=0, newton=0)

    def equilibrium(v, start):
        t0 = time.perf_counter()
        try:
            return robot.equilibrium(v, guess=start, **eq_opts)
        finally:
            timings["equilibrium"] += time.perf_counter() - t0
            work["solves"] += 1

    def along(dx):      # (k, 3) -> (k, c): the matched components
        return dx if A is None else dx @ A.T

    def objective(x, v, w):
        return float(np.sum(along(x - tgt) ** 2) + w * float(v @ v))

    free = robot.free_dofs
    eq = equilibrium(u, guess)
    work["newton"] += eq.iterations
    q = eq.positions
    x = eff.positions(q)
    w = None
    history = []
    converged, stalled = False, False
    step_rel = np.inf
    it = 0
    while True:
        t0 = time.perf_counter()
        S, dq_du = _sensitivities(robot, eff, q, u)
        SA = Ak @ S
        timings["sensitivity"] += time.perf_counter() - t0
        if w is None:
            smax = float(np.linalg.norm(SA, 2))
            if smax == 0.0:
                raise ModelError(f"inverse statics: no cable moves the effectors {eff.names} (their sensitivity to "
                                 "the tensions is zero: are they on fixed nodes?); choose points that the cables move")
            w = reg * smax ** 2
        F = objective(x, u, w)
        if it >= max_iterations:
            break
        t0 = time.perf_counter()
        v, pred = _qp_step(SA, along(tgt - x).ravel(), u, w, lo, hi, max_step)
        timings["qp"] += time.perf_counter() - t0
        scale = max(float(np.abs(u).max()), float(np.abs(v).max()))
        step = float(np.abs(v - u).max())
        step_rel = step / scale if scale > 0.0 else 0.0
        if step_rel <= tol or pred <= objective_tol * F:
            converged = True
            break
        alpha, accepted = 1.0, False
        for _ in range(max_halvings + 1):
            ut = v if alpha == 1.0 else np.clip(u + alpha * (v - u), lo, hi)
            # Newton from the linear prediction q + dq/du (ut - u); from q itself where that fails
            predicted = q.copy()
            predicted.reshape(-1)[free] += dq_du @ (ut - u)
            eqt = None
            for start in (predicted, q):
                try:
                    eqt = equilibrium(ut, start)
                    break
                except ConvergenceError as exc:
                    log.debug("inverse statics: the equilibrium at alpha %.3g failed (%s)", alpha, exc)
            if eqt is not None:
                work["newton"] += eqt.iterations
                xt = eff.positions(eqt.positions)
                Ft = objective(xt, ut, w)
                if Ft <= F - 1e-4 * alpha * pred:
                    u, eq, q, x, accepted = ut, eqt, eqt.positions, xt, True
                    break
            alpha *= 0.5
        if not accepted:
            stalled = True
            break
        it += 1
        history.append(dict(objective=Ft, step=step * alpha, alpha=alpha,
                            residual_max_m=float(np.linalg.norm(along(x - tgt), axis=1).max())))
        log.debug("inverse statics: iteration %d, alpha %.3g, objective %.3e m^2", it, alpha, Ft)

    res = np.linalg.norm(along(x - tgt), axis=1)
    res_max, res_rms = float(res.max()), float(np.sqrt(np.mean(res ** 2)))
    gradient = 2.0 * SA.T @ along(x - tgt).ravel() + 2.0 * w * u
    finite = np.concatenate([lo[np.isfinite(lo)], hi[np.isfinite(hi)]])
    tscale = max(float(np.abs(u).max()), float(np.abs(finite).max()) if finite.size else 0.0, 1e-300)
    active_lower = [names[i] for i in np.flatnonzero(u - lo <= bound_tol * tscale)]
    active_upper = [names[i] for i in np.flatnonzero(hi - u <= bound_tol * tscale)]
    reached = bool(res_max <= reach_tol)
    worst = eff.names[int(np.argmax(res))]
    bounds_txt = f"tensions at their bounds: lower {active_lower}, upper {active_upper}"
    if A is not None:
        bounds_txt += f" (distances along the {len(A)} given axes; the other components follow)"
    if reached:
        status = (f"reached: every effector is within {res_max:.3g} m of its target (reach_tol {reach_tol:g} m); "
                  f"{bounds_txt}")
    else:
        status = (f"unreachable: nearest reachable equilibrium at {res_max:.3g} m from the target(s) (largest at "
                  f"{worst!r}, RMS {res_rms:.3g} m; reach_tol {reach_tol:g} m); {bounds_txt}")
        if active_upper or active_lower:
            status += "; widen those bounds, or move the targets towards the robot's reachable set"
    if converged:
        message = status
    elif stalled:
        message = (f"stopped after {it} iteration(s): the line search found no decrease of the residual (step "
                   f"{step_rel:.3g} of the tensions; equilibria not accurate enough for tol {tol:g}?); {status}")
    else:
        message = (f"not converged in {max_iterations} iteration(s) (last step {step_rel:.3g} of the tensions, tol "
                   f"{tol:g}): the best equilibrium found is not certain to be the nearest; {status}")
    (log.info if reached and converged else log.warning)("inverse statics: %s", message)
    timings["total"] = time.perf_counter() - t_start
    return InverseStaticsResult(
        u=u, equilibrium=eq, cable_names=names, effector_names=list(eff.names), effector_positions=x, targets=tgt,
        residual_m=res, residual_rms_m=res_rms, residual_max_m=res_max, active_lower=active_lower,
        active_upper=active_upper, gradient=gradient, sensitivity=S, objective=F, regularization_weight=float(w),
        reached=reached, converged=converged, message=message, iterations=it, equilibrium_solves=work["solves"],
        newton_iterations=work["newton"], timings=timings, history=history, axes=A)
