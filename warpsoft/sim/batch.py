"""Many robots in one simulation: a block-diagonal system.

`batch(robots)` joins B SoftRobots (the same mesh with per-robot materials and
Rayleigh damping, or different meshes) into one SoftRobot whose nodes,
tetrahedra and cables are the robots' own, offset: the FEM assembly then gives
a block-diagonal step matrix, and one launch sequence per step advances all of
them. Each robot keeps its own damping D_k = a_k M_k + b_k K_k: the model
carries every node's a and b and every tetrahedron's b (warpsoft.sim.model),
so the batch's D = diag(a) M + diag(b) K is the robots' own, block by block
(for Monte Carlo over material and damping: sample E, density, a, b per robot
and run them as one batch).

The robots do not couple through the solver either: the direct CPU solve is
exact per block, and the iterative solves keep per-robot CG scalars
(`batch_offsets` of warp.optim.linear on every device; one CG per block for
the lagged CPU solvers), so robot k of a batch follows the trajectory it
follows alone.

Per-robot initial states go in `Simulator(initial_positions=layout.join(...))`,
per-robot tensions are the concatenation of the robots' tensions, and
`layout.split(trajectory, robots)` returns one Trajectory per robot.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from warpsoft.errors import ModelError
from warpsoft.sim.material import Material
from warpsoft.mesh.tetmesh import TetMesh
from warpsoft.sim.robot import SoftRobot
from warpsoft.sim.trajectory import Trajectory


@dataclass
class BatchLayout:
    """Where each robot sits in a batch: node, cable and tetrahedron offsets (B + 1 each), and
    each robot's Rayleigh coefficients `rayleigh_mass` a [1/s] and `rayleigh_stiffness` b [s]
    (B each; None in a layout made by hand: the joined robot's own scalars hold)."""

    node_offsets: np.ndarray
    cable_offsets: np.ndarray
    tet_offsets: np.ndarray
    rayleigh_mass: np.ndarray | None = None
    rayleigh_stiffness: np.ndarray | None = None

    @property
    def size(self) -> int:
        return len(self.node_offsets) - 1

    def nodes(self, k: int) -> slice:
        return slice(int(self.node_offsets[k]), int(self.node_offsets[k + 1]))

    def cables(self, k: int) -> slice:
        return slice(int(self.cable_offsets[k]), int(self.cable_offsets[k + 1]))

    def join(self, per_robot) -> np.ndarray:
        """Concatenate per-robot (N_k, 3) node arrays (positions, velocities) or (m_k,) tensions."""
        return np.concatenate([np.asarray(a, dtype=np.float64) for a in per_robot], axis=0)

    def split(self, traj: Trajectory, robots) -> list[Trajectory]:
        """One Trajectory per robot from a batched run."""
        out = []
        for k, r in enumerate(robots):
            nk, ck = self.nodes(k), self.cables(k)
            out.append(Trajectory(
                times=traj.times, positions=traj.positions[:, nk], velocities=traj.velocities[:, nk],
                tensions=traj.tensions[:, ck], surface=r.mesh.surface_triangles(), fixed_nodes=r.fixed_nodes,
                cable_paths=traj.cable_paths[ck], cable_names=traj.cable_names[ck], dt=traj.dt,
                info=dict(traj.info, batch_index=k, batch_size=self.size)))
        return out


def batch(robots) -> tuple[SoftRobot, BatchLayout]:
    """Join robots into one block-diagonal SoftRobot.

    Each robot keeps its material and its Rayleigh coefficients (a [1/s], b [s]; they may differ
    from robot to robot: `layout.rayleigh_mass`, `layout.rayleigh_stiffness`, one value per
    robot). The robots must share gravity and polar_iterations (scalars of the step) and one mass
    kind, lumped or consistent. Where every robot has the same (a, b) the joined robot has them
    as its scalars `rayleigh_mass`, `rayleigh_stiffness`, as before; else those are None and
    `joined.rayleigh_per_node()` gives each node its robot's.
    """
    robots = list(robots)
    if not robots:
        raise ModelError("batch: give at least one robot")
    r0 = robots[0]
    for k, r in enumerate(robots):
        if not r.uniform_rayleigh:
            raise ModelError(f"batch: robot {k} is itself a batch of robots with different Rayleigh coefficients; "
                             "batch the original robots instead (a batch of batches keeps one level)")
        if not np.array_equal(r.gravity, r0.gravity):
            raise ModelError(f"batch: robot {k} has gravity {r.gravity.tolist()} m/s^2, robot 0 {r0.gravity.tolist()}; "
                             "a batch shares gravity (a scalar of the step): give every robot the same")
        if r.mass_kind != r0.mass_kind or r.mass_kind == "uniform":
            raise ModelError(f"batch: robot {k} uses mass={r.mass_kind!r}; a batch needs one kind, lumped or "
                             "consistent (set the density for SOFA's uniform total mass)")
        if r.polar_iterations != r0.polar_iterations:
            raise ModelError(f"batch: robot {k} has polar_iterations={r.polar_iterations}, robot 0 "
                             f"{r0.polar_iterations}; a batch shares them: give every robot the same")
    a = np.array([r.rayleigh_mass for r in robots])
    b = np.array([r.rayleigh_stiffness for r in robots])
    uniform = bool(np.all(a == a[0]) and np.all(b == b[0]))
    node_off = np.cumsum([0] + [r.num_nodes for r in robots])
    tet_off = np.cumsum([0] + [r.mesh.num_tets for r in robots])
    cab_off = np.cumsum([0] + [r.num_cables for r in robots])
    nodes = np.concatenate([r.mesh.nodes for r in robots])
    tets = np.concatenate([r.mesh.tets + node_off[k] for k, r in enumerate(robots)])
    E, nu, rho = (np.concatenate([r.material.per_element(r.mesh.num_tets)[i] for r in robots]) for i in range(3))
    # each robot's mesh is valid already and the join is disjoint: no second validation
    joined = SoftRobot(TetMesh(nodes, tets, validate=False), Material(young=E, poisson=nu, density=rho),
                       rayleigh_mass=r0.rayleigh_mass, rayleigh_stiffness=r0.rayleigh_stiffness,
                       gravity=tuple(r0.gravity), mass=r0.mass_kind, polar_iterations=r0.polar_iterations)
    if not uniform:  # no one pair: the per-robot values on the layout hold (rayleigh_per_node)
        joined.rayleigh_mass = joined.rayleigh_stiffness = None
    joined.fixed_mask = np.concatenate([r.fixed_mask for r in robots])
    for k, r in enumerate(robots):
        for cab in r.cables:
            c = copy.deepcopy(cab)
            c.nodes = np.where(c.nodes >= 0, c.nodes + node_off[k], -1)
            c.name = f"{k}:{cab.name}"
            joined.cables.append(c)
    layout = BatchLayout(node_offsets=node_off, cable_offsets=cab_off, tet_offsets=tet_off,
                         rayleigh_mass=a, rayleigh_stiffness=b)
    joined.batch_layout = layout
    return joined, layout
