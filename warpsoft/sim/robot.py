"""`SoftRobot`: the builder of a soft robot (mesh, material, mass, damping,
gravity, fixed nodes, cables). It is mutable until a simulator, an equilibrium
or a linearisation uses it; then it is frozen and `model()` builds the
immutable device-side `Model`. SI units throughout (m, kg, s, N, Pa).
"""
from __future__ import annotations

import logging

import numpy as np

from warpsoft.sim.cable import Cable, actuation_matrix, embed_cable
from warpsoft.errors import ModelError
from warpsoft.sim.material import Material

log = logging.getLogger("warpsoft")

MASS_KINDS = ("lumped", "consistent", "uniform")


class SoftRobot:
    """A soft robot meshed into tetrahedra, simulated with corotated linear FEM.

    Args:
        mesh: a `TetMesh` (node positions in metres).
        material: a `Material` (scalar or per-element parameters).
        rayleigh_mass, rayleigh_stiffness: Rayleigh damping D = a M + b K(q)
            with a [1/s] and b [s], K the corotated stiffness of the step.
        gravity: acceleration [m/s^2].
        mass: "lumped" (from element volumes, default), "consistent", or
            "uniform" (SOFA's UniformMass: `total_mass` [kg] split equally over
            all nodes, to match SOFA scenes).
        total_mass: [kg], required with mass="uniform".
        polar_iterations: Newton refinements of the polar rotation after Warp's
            SVD (2-3 reach float64 round-off).
    """

    def __init__(self, mesh, material: Material | None = None, *, rayleigh_mass=0.0, rayleigh_stiffness=0.0,
                 gravity=(0.0, -9.81, 0.0), mass="lumped", total_mass=None, polar_iterations=4):
        self.mesh = mesh
        self.material = material if material is not None else Material()
        T = mesh.num_tets
        self.mu, self.lam = self.material.lame(T)
        self.density = self.material.per_element(T)[2]
        for name, val in (("rayleigh_mass", rayleigh_mass), ("rayleigh_stiffness", rayleigh_stiffness)):
            if not np.isfinite(val) or val < 0:
                raise ModelError(f"{name} must be a finite value >= 0; got {val!r}")
        self.rayleigh_mass = float(rayleigh_mass)
        self.rayleigh_stiffness = float(rayleigh_stiffness)
        g = np.asarray(gravity, dtype=np.float64)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ModelError(f"gravity must be 3 finite numbers [m/s^2]; got {gravity!r}")
        self.gravity = g
        if mass not in MASS_KINDS:
            raise ModelError(f"mass must be one of {MASS_KINDS}; got {mass!r}")
        if mass == "uniform" and (total_mass is None or not total_mass > 0):
            raise ModelError("mass='uniform' needs total_mass > 0 [kg] (SOFA's UniformMass totalMass)")
        if mass != "uniform" and total_mass is not None:
            raise ModelError("total_mass is only used with mass='uniform'; for the other kinds set the density")
        self.mass_kind = mass
        self.total_mass = None if total_mass is None else float(total_mass)
        self.polar_iterations = int(polar_iterations)
        self.volumes = mesh.volumes()
        self.fixed_mask = np.zeros(mesh.num_nodes, dtype=bool)
        self.cables: list[Cable] = []
        self.report: list[str] = list(getattr(mesh, "report", []))
        self._frozen = False
        self._host = None
        self.batch_layout = None  # set by warpsoft.sim.batch.batch for a joined robot

    # ------------------------------------------------------------------ builder
    def _check_mutable(self, what):
        if self._frozen:
            raise ModelError(
                f"SoftRobot.{what}: the robot is frozen (a simulator, equilibrium or linearisation already uses it); "
                "build a new SoftRobot for a changed design"
            )

    def fix_nodes(self, indices) -> np.ndarray:
        """Fix the given nodes (zero displacement). Returns the indices."""
        self._check_mutable("fix_nodes")
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        bad = idx[(idx < 0) | (idx >= self.num_nodes)]
        if bad.size:
            raise ModelError(f"fix_nodes: node indices {bad[:5].tolist()} are out of range [0, {self.num_nodes})")
        self.fixed_mask[idx] = True
        return idx

    def fix_box(self, lo, hi) -> np.ndarray:
        """Fix every node inside the axis-aligned box [lo, hi] [m]. Returns their indices."""
        self._check_mutable("fix_box")
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        X = self.mesh.nodes
        inside = np.all((X >= lo) & (X <= hi), axis=1)
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            b0, b1 = self.mesh.nodes.min(0), self.mesh.nodes.max(0)
            raise ModelError(f"fix_box: no node lies in the box {lo.tolist()}-{hi.tolist()} m; "
                             f"the mesh spans {b0.tolist()}-{b1.tolist()} m")
        self.fixed_mask[idx] = True
        return idx

    def add_cable(self, points, *, pull_point=False, name=None, tolerance=None) -> int:
        """Add a force-driven cable through `points` (k, 3) [m] in the rest shape.

        `pull_point=True` makes the first point a fixed point in space (the
        cable is pulled from there); otherwise every point is embedded.
        `tolerance` [m]: how far outside the mesh a point may lie (default: the
        local element size). Returns the cable's index (its row of H, eq. 1).
        """
        self._check_mutable("add_cable")
        name = f"cable{len(self.cables)}" if name is None else str(name)
        cab = embed_cable(self.mesh, points, name=name, pull_point=pull_point, tolerance=tolerance)
        self.cables.append(cab)
        self.report.extend(cab.report)
        return len(self.cables) - 1

    # --------------------------------------------------------------- properties
    @property
    def num_nodes(self) -> int:
        return self.mesh.num_nodes

    @property
    def num_cables(self) -> int:
        return len(self.cables)

    @property
    def fixed_nodes(self) -> np.ndarray:
        return np.flatnonzero(self.fixed_mask)

    @property
    def free_dofs(self) -> np.ndarray:
        """Indices into the 3N DOFs (3 * node + axis) of the nodes that are not fixed."""
        return np.flatnonzero(np.repeat(~self.fixed_mask, 3))

    @property
    def lumped_masses(self) -> np.ndarray:
        """(N,) node masses [kg]: the row sums of M (gravity acts on these)."""
        N = self.num_nodes
        if self.mass_kind == "uniform":
            return np.full(N, self.total_mass / N)
        m = np.zeros(N)
        np.add.at(m, self.mesh.tets.ravel(), np.repeat(self.density * self.volumes / 4.0, 4))
        return m

    @property
    def total_mass_kg(self) -> float:
        return float(self.lumped_masses.sum())

    def mass_blocks(self, rows, cols) -> np.ndarray:
        """Values (nnzb, 3, 3) of M on the block pattern (rows, cols) [kg]."""
        out = np.zeros((len(rows), 3, 3))
        if self.mass_kind in ("lumped", "uniform"):
            diag = rows == cols
            out[diag] = self.lumped_masses[rows[diag], None, None] * np.eye(3)
            return out
        # consistent: rho V / 20 (1 + delta_jk) I per element pair
        N = self.num_nodes
        keys = rows * N + cols
        tets = self.mesh.tets
        r = np.repeat(tets, 4, axis=1).ravel()
        c = np.tile(tets, (1, 4)).ravel()
        coef = (self.density * self.volumes / 20.0)[:, None] * (1.0 + np.eye(4)).ravel()[None, :]
        pos = np.searchsorted(keys, r * N + c)
        s = np.zeros(len(rows))
        np.add.at(s, pos, coef.ravel())
        out[:] = s[:, None, None] * np.eye(3)
        return out

    def external_forces(self) -> np.ndarray:
        """(N, 3) gravity forces m_i g [N] (the paper's constant P)."""
        return self.lumped_masses[:, None] * self.gravity[None, :]

    def actuation_matrix(self, positions=None) -> np.ndarray:
        """H(q) (m x 3N, dense): the cable force is H^T u (eq. 1); row c = -dl_c/dq."""
        q = self.mesh.nodes if positions is None else positions
        return actuation_matrix(self.cables, q)

    def cable_lengths(self, positions=None) -> np.ndarray:
        """Cable lengths l(q) [m], one per cable."""
        q = self.mesh.nodes if positions is None else positions
        return np.array([c.length(q) for c in self.cables])

    # ----------------------------------------------------------------- models
    def freeze(self):
        """Make the robot immutable (called by everything that builds on it)."""
        if not self._frozen:
            if self.cables and not self.fixed_mask.any():
                log.info("robot has cables but no fixed node: it floats freely")
            self._frozen = True
        return self

    def model(self, device=None, dtype="float64"):
        """Build the device-side `Model` (freezes the robot)."""
        from warpsoft.sim.model import Model

        self.freeze()
        return Model(self, device=device, dtype=dtype)

    def host_model(self):
        """A cached float64 Model on the CPU, for host-side solves and linearisation."""
        if self._host is None:
            self._host = self.model("cpu", "float64")
        return self._host

    def equilibrium(self, u0=None, **kwargs):
        """Static equilibrium f(q) + P + H(q)^T u0 = 0 (eq. 2); see `warpsoft.linear.equilibrium.solve_equilibrium`."""
        from warpsoft.linear.equilibrium import solve_equilibrium

        return solve_equilibrium(self, u0=u0, **kwargs)

    def linearize(self, u0=None, **kwargs):
        """Linear model around the static equilibrium (eq. 7-9); see `warpsoft.linear.linearize.linearize`."""
        from warpsoft.linear.linearize import linearize

        return linearize(self, u0=u0, **kwargs)

    def check_tensions(self, u, where="tensions") -> np.ndarray:
        """Validate a tension vector: (m,) finite [N]."""
        u = np.asarray(u, dtype=np.float64)
        if u.ndim == 0 and self.num_cables == 1:
            u = u.reshape(1)
        if u.shape != (self.num_cables,):
            raise ModelError(f"{where}: expected {self.num_cables} tension(s), one per cable [N]; got shape {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ModelError(f"{where}: tensions must be finite; got {u.tolist()}")
        return u
