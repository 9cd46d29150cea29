"""Static equilibrium of a soft robot (paper eq. 2): f(q) + P + H(q)^T u0 = 0.

Newton's method on the exact tangent J = K_tan(q) + sum_c u0_c d^2 l_c/dq^2
(the elastic tangent with rotation terms, and the cable term of the
conservative cable potential u l(q)). The problem is conservative, so the line
search backtracks on the total potential energy
    Pi(q) = E_el(q) - P . q + u0 . l(q),    grad Pi = -(f(q) + P + H(q)^T u0),
(Armijo condition); where the exact tangent gives no descent direction (far
from rest it can be indefinite) the SPD corotated stiffness is used for that
step instead. Soft robots sag far under gravity (the SoftRobots trunk's linear
tip deflection is about three times its length): the energy line search is what
makes Newton converge from the rest shape.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.sim import forces as fem
from warpsoft.errors import ConvergenceError, ModelError

log = logging.getLogger("warpsoft")


@dataclass
class Equilibrium:
    """A static equilibrium: positions (N, 3) [m], Newton iterations, residual
    norm [N] (free DOFs), the residual relative to the load, and the tensions u0 [N]."""

    positions: np.ndarray
    iterations: int
    residual: float
    relative_residual: float
    u0: np.ndarray


def residual(robot, q, u0):
    """Total force f_el(q) + P + H(q)^T u0 (N, 3) [N], on all nodes."""
    model = robot.host_model()
    r = fem.elastic_forces(model, q)["f"] + robot.external_forces()
    if robot.num_cables:
        r += (robot.actuation_matrix(q).T @ u0).reshape(-1, 3)
    return r


def potential(robot, q, u0) -> float:
    """Total potential energy Pi(q) = E_el(q) - P . q + u0 . l(q) [J] (its gradient is minus `residual`)."""
    e = fem.elastic_forces(robot.host_model(), q)["energy"].sum()
    e -= float(np.sum(robot.external_forces() * q))
    if robot.num_cables:
        e += float(np.dot(u0, robot.cable_lengths(q)))
    return float(e)


def total_tangent(robot, q, u0, kind="tangent") -> sp.csr_matrix:
    """-d(total force)/dq at q (3N x 3N): K_tan (or the corotated K) + sum_c u0_c d^2 l_c/dq^2."""
    model = robot.host_model()
    K = (fem.tangent_stiffness(model, q) if kind == "tangent" else fem.corotated_stiffness(model, q)).tocsr()
    for c, cab in enumerate(robot.cables):
        if u0[c] != 0.0:
            K = K + u0[c] * cab.length_hessian(q)
    return K.tocsr()


def check_options(*, tol, step_tol, max_iterations, max_halvings):
    """ModelError for equilibrium options out of range (before any work)."""
    for name, val in (("tol", tol), ("step_tol", step_tol)):
        try:
            ok = np.isfinite(float(val)) and 0.0 < float(val) < 1.0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ModelError(f"equilibrium: {name} must be a relative tolerance in (0, 1); got {val!r}")
    for name, val in (("max_iterations", max_iterations), ("max_halvings", max_halvings)):
        if isinstance(val, (bool, np.bool_)) or not isinstance(val, (int, np.integer)) or val < 1:
            raise ModelError(f"equilibrium: {name} must be an integer >= 1; got {val!r}")


def solve_equilibrium(robot, u0=None, *, guess=None, tol=1e-9, step_tol=1e-10, max_iterations=100,
                      max_halvings=30) -> Equilibrium:
    """Solve eq. (2) by Newton with line search from the rest shape (or `guess`).

    Args:
        u0: cable tensions (m,) [N]; default zero.
        guess: starting positions (N, 3) [m].
        tol: convergence when ||r_free|| <= tol * (||P|| + ||H^T u0||) [relative],
        step_tol: or when a full Newton step moves no node by more than step_tol
            times the largest displacement (the residual's round-off floor).
    Raises ConvergenceError (with iterations and residual) when it does not converge.
    """
    robot.freeze()
    if not robot.fixed_mask.any():
        raise ModelError("equilibrium: no node is fixed, so the stiffness is singular (rigid motions); "
                         "fix the base with robot.fix_box(...) or robot.fix_nodes(...)")
    check_options(tol=tol, step_tol=step_tol, max_iterations=max_iterations, max_halvings=max_halvings)
    robot.check_supports("equilibrium")
    u0 = np.zeros(robot.num_cables) if u0 is None else robot.check_tensions(u0, "equilibrium u0")
    free = robot.free_dofs
    q = (robot.mesh.nodes if guess is None else np.asarray(guess, dtype=np.float64)).copy()
    if q.shape != (robot.num_nodes, 3):
        raise ModelError(f"equilibrium: guess must have shape ({robot.num_nodes}, 3); got {q.shape}")
    load = np.linalg.norm(robot.external_forces().ravel()[free])
    if robot.num_cables:
        load += np.linalg.norm((robot.actuation_matrix(q).T @ u0)[free])
    # round-off floor of the elastic forces: about eps * E * h^2 per DOF (h the element size)
    floor = 1e-12 * float(np.mean(robot.material.per_element(robot.mesh.num_tets)[0])) \
        * float(np.mean(robot.mesh.element_size())) ** 2 * np.sqrt(free.size)
    scale = max(load, floor / tol)
    r = residual(robot, q, u0).ravel()[free]
    norm = np.linalg.norm(r)
    it = 0
    step_norm = np.inf
    while norm > tol * scale:
        # below the round-off floor of the forces the residual stagnates: a full
        # Newton step that moves no node by more than step_tol of the displacement converges too
        if step_norm <= step_tol * max(np.abs(q - robot.mesh.nodes).max(), 1e-300):
            break
        if it >= max_iterations:
            raise ConvergenceError(
                f"equilibrium did not converge in {max_iterations} Newton iterations: residual {norm:.3e} N "
                f"(relative {norm / scale:.3e}, tolerance {tol:g}); raise max_iterations, give a closer guess, "
                "or apply the load in steps", iterations=it, residual=norm)
        it += 1
        accepted = False
        pi = potential(robot, q, u0)
        for kind in ("tangent", "corotated"):
            J = total_tangent(robot, q, u0, kind)[free][:, free]
            try:
                step = spla.spsolve(J.tocsc(), r)
            except RuntimeError:
                continue
            slope = float(np.dot(r, step))  # -dPi/dalpha at alpha = 0
            if not np.all(np.isfinite(step)) or slope <= 0.0:
                continue
            alpha = 1.0
            for _ in range(max_halvings):
                qt = q.copy()
                qt.reshape(-1)[free] += alpha * step
                pit = potential(robot, qt, u0)
                rt = residual(robot, qt, u0).ravel()[free]
                nt = np.linalg.norm(rt)
                # Armijo on the energy; near the solution the energy change drowns in
                # round-off, and a decrease of the residual norm is accepted instead
                if pit <= pi - 1e-4 * alpha * slope or nt <= (1.0 - 1e-4 * alpha) * norm:
                    q, r, norm, accepted = qt, rt, nt, True
                    step_norm = np.abs(step).max() if alpha == 1.0 else np.inf
                    break
                alpha *= 0.5
            if accepted:
                break
        log.debug("equilibrium: iteration %d, step %s, residual %.3e N", it, kind, norm)
        if not accepted:
            raise ConvergenceError(
                f"equilibrium: the line search found no decrease at Newton iteration {it} (residual {norm:.3e} N, "
                f"relative {norm / scale:.3e}); the load may exceed what the structure carries, or apply it in steps",
                iterations=it, residual=norm)
    log.info("equilibrium: %d Newton iterations, residual %.3e N", it, norm)
    return Equilibrium(positions=q, iterations=it, residual=float(norm), relative_residual=float(norm / scale), u0=u0)
