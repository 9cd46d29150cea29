"""Linearisation of a soft robot around a static equilibrium (paper eq. 4-9).

At q0 (eq. 2, under gravity and tensions u0):
    M dv/dt = -K d - D v + H^T (u - u0),  d = q - q0        (eq. 7)
with, over the free DOFs (node-major, 3 * node + axis):
    K = -d(f_el + P + H(q)^T u0)/dq at q0 = K_tan(q0) + sum_c u0_c d^2 l_c/dq^2
        (the exact corotated tangent; a constant-tension cable is conservative
        with potential u l(q), hence the cable term);
    D = -d(damping force)/dv at (q0, 0) = a M + b K_co(q0), Rayleigh with the
        SPD corotated stiffness that the time step uses (a batch of robots of
        different coefficients: diag(a) M + diag(b) K_co, each DOF its robot's);
    H = -dl/dq at q0 (m x n; the force is H^T u).
The output y = y0 + C x: with sensors on the robot (`warpsoft.sim.sensors`) their stacked rows
(C = d(readings)/dx at (q0, 0), y0 the readings there); without, C selects the displacements of
the output nodes (y0 None).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from warpsoft.sim import forces as fem
from warpsoft.linear.equilibrium import Equilibrium, total_tangent
from warpsoft.errors import ModelError
from warpsoft.linear.linear_model import LinearModel
from warpsoft.sim.sensors import linearize_sensors, output_names


def default_output_nodes(robot) -> np.ndarray:
    """The node farthest from the fixed nodes' centroid (a robot's 'tip')."""
    X = robot.mesh.nodes
    c = X[robot.fixed_mask].mean(axis=0) if robot.fixed_mask.any() else X.mean(axis=0)
    return np.array([int(np.argmax(np.linalg.norm(X - c, axis=1)))])


def linearize(robot, u0=None, *, equilibrium: Equilibrium | None = None, output_nodes=None, **equilibrium_options):
    """Linear model of `robot` at its static equilibrium under tensions u0 [N].

    Args:
        u0: (m,) tensions at the equilibrium (default zero).
        equilibrium: a solved `Equilibrium` to reuse (its u0 must match).
        output_nodes: nodes whose displacements form the output y = C x
            (default: the node farthest from the fixed region). A robot with sensors has their
            outputs instead: C (p x 2n) their linearisation, `lin.y0` their readings at the
            equilibrium, `lin.output_names` one name per row; output_nodes is then refused.
        **equilibrium_options: passed to `robot.equilibrium`.
    Returns a `LinearModel` (M, K, D, H as scipy CSR over the free DOFs).
    """
    robot.freeze()
    if not robot.fixed_mask.any():
        raise ModelError("linearize: no node is fixed, so K is singular (rigid motions); fix the base first "
                         "(robot.fix_box or robot.fix_nodes)")
    robot.check_supports("linearize")
    u0 = np.zeros(robot.num_cables) if u0 is None else robot.check_tensions(u0, "linearize u0")
    if equilibrium is None:
        equilibrium = robot.equilibrium(u0, **equilibrium_options)
    elif not np.allclose(equilibrium.u0, u0):
        raise ModelError(f"linearize: the given equilibrium is for u0 = {equilibrium.u0.tolist()}, not {u0.tolist()}")
    q0 = equilibrium.positions
    model = robot.host_model()
    free = robot.free_dofs
    K = total_tangent(robot, q0, u0, "tangent")[free][:, free]
    asym = abs(K - K.T).max() / max(abs(K).max(), 1e-300)
    K = ((K + K.T) * 0.5).tocsr()
    Kco = fem.corotated_stiffness(model, q0).tocsr()[free][:, free]
    M = fem.mass_matrix(model).tocsr()[free][:, free]
    info = dict(equilibrium_iterations=equilibrium.iterations, equilibrium_residual=equilibrium.residual,
                tangent_asymmetry=float(asym))
    if robot.uniform_rayleigh:
        D = (robot.rayleigh_mass * M + robot.rayleigh_stiffness * Kco).tocsr()
        info.update(rayleigh_mass=robot.rayleigh_mass, rayleigh_stiffness=robot.rayleigh_stiffness)
    else:  # a batch of robots of different (a, b): M and K_co are block-diagonal over the robots
        a, b = (np.repeat(c, 3)[free] for c in robot.rayleigh_per_node())
        D = (sp.diags(a) @ M + sp.diags(b) @ Kco).tocsr()
        layout = robot.batch_layout
        # no one (a, b) to record: per robot instead (warpsoft.control's rayleigh_fit then fits one)
        info.update(rayleigh_mass_per_robot=np.asarray(layout.rayleigh_mass).tolist(),
                    rayleigh_stiffness_per_robot=np.asarray(layout.rayleigh_stiffness).tolist(),
                    batch_node_offsets=np.asarray(layout.node_offsets).tolist())
    H = sp.csr_matrix(robot.actuation_matrix(q0)[:, free])
    info.update(cable_names=[c.name for c in robot.cables], robot_fingerprint=robot.fingerprint())
    if robot.sensors:
        if output_nodes is not None:
            raise ModelError(f"linearize: the robot's sensors {[s.name for s in robot.sensors]} define the outputs "
                             "(C); output_nodes would replace them: drop output_nodes (lin.position_output(nodes) "
                             "gives the displacement rows of any nodes)")
        C, y0 = linearize_sensors(robot.sensors, q0, free)
        info.update(sensors=[s.describe() for s in robot.sensors], sensor_signature=robot.sensor_signature())
        return LinearModel(M, K, D, H, free, q0, u0, C, num_nodes=robot.num_nodes, y0=y0,
                           output_names=output_names(robot.sensors), info=info)
    if output_nodes is None:
        output_nodes = default_output_nodes(robot)
    return LinearModel(M, K, D, H, free, q0, u0, num_nodes=robot.num_nodes, output_nodes=output_nodes, info=info)
