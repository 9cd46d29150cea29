"""`SoftRobot`: the builder of a soft robot (mesh, material, mass, damping,
gravity, fixed nodes, cables, sensors). It is mutable until a simulator, an equilibrium
or a linearisation uses it; then it is frozen and `model()` builds the
immutable device-side `Model`. SI units throughout (m, kg, s, N, Pa).
"""
from __future__ import annotations

import logging
import warnings

import numpy as np

from warpsoft.sim.cable import Cable, actuation_matrix, embed_cable
from warpsoft.errors import ModelError
from warpsoft.sim.material import Material
from warpsoft.sim.sensors import CableLength, Marker, Sensor, sensor_signature

log = logging.getLogger("warpsoft")

MASS_KINDS = ("lumped", "consistent", "uniform")


def _is_integer(x) -> bool:
    """True for an integral number (3, 3.0, np.int64(3)); False for 2.5, NaN, True, strings."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        return False
    try:
        return float(x) == int(x)
    except (TypeError, ValueError, OverflowError):
        return False


def _few(idx, n=8) -> str:
    idx = np.asarray(idx).ravel()
    return "[" + ", ".join(str(int(i)) for i in idx[:n]) + (", ..." if idx.size > n else "") + f"] ({idx.size} in all)"


class SoftRobot:
    """A soft robot meshed into tetrahedra, simulated with corotated linear FEM.

    Args:
        mesh: a `TetMesh` (node positions in metres).
        material: a `Material` (scalar or per-element parameters).
        rayleigh_mass, rayleigh_stiffness: Rayleigh damping D = a M + b K(q)
            with a [1/s] and b [s], K the corotated stiffness of the step. (A robot joined by
            `warpsoft.batch` from robots of different coefficients has None here and the
            per-robot values on its `batch_layout`: see `rayleigh_per_node`.)
        gravity: acceleration [m/s^2].
        mass: "lumped" (from element volumes, default), "consistent", or
            "uniform" (SOFA's UniformMass: `total_mass` [kg] split equally over
            all nodes, to match SOFA scenes).
        total_mass: [kg], required with mass="uniform".
        polar_iterations: Newton refinements of the polar rotation after Warp's
            SVD (2-3 reach float64 round-off), an integer >= 0.

    A robot whose size or mass is implausible for a soft robot (outside 1 mm - 10 m, 1 g - 1 t)
    gets a warning naming the length unit its mesh was read in (a file in millimetres or
    centimetres read as metres, say): `TetMesh.load(path, units="mm")` reads it right.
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
        if not _is_integer(polar_iterations) or int(polar_iterations) < 0:
            raise ModelError(f"polar_iterations must be an integer >= 0 (Newton refinements of the polar rotation; "
                             f"2-3 reach float64 round-off); got {polar_iterations!r}")
        self.polar_iterations = int(polar_iterations)
        self.volumes = mesh.volumes()
        self.fixed_mask = np.zeros(mesh.num_nodes, dtype=bool)
        self.cables: list[Cable] = []
        self.sensors: list[Sensor] = []  # bound sensors, in the order added (warpsoft.sim.sensors)
        self.report: list[str] = list(getattr(mesh, "report", []))
        self._frozen = False
        self._host = None
        self.batch_layout = None  # set by warpsoft.sim.batch.batch for a joined robot
        self._check_plausible()

    def _check_plausible(self):
        """Warn when the size or the mass is implausible for a soft robot (wrong length units)."""
        extent = float(np.ptp(self.mesh.nodes, axis=0).max())
        mass = self.total_mass_kg
        odd = []
        if not 1e-3 <= extent <= 10.0:
            odd.append(f"size {extent:.3g} m (outside 1 mm - 10 m)")
        if not 1e-3 <= mass <= 1e3:
            odd.append(f"mass {mass:.3g} kg (outside 1 g - 1 t)")
        if not odd:
            return
        units = getattr(self.mesh, "metadata", {}).get("units", "m")
        msg = (f"SoftRobot: implausible {' and '.join(odd)} for a soft robot, with the mesh in {units} and density "
               f"{float(np.mean(self.density)):.4g} kg/m^3; if its file is in millimetres or centimetres, load it "
               "with TetMesh.load(path, units='mm') or units='cm' (or scale=...); check the density's units too")
        self.report.append(msg)
        log.warning(msg)
        warnings.warn(msg, UserWarning, stacklevel=3)

    # ------------------------------------------------------------------ builder
    def _check_mutable(self, what):
        if self._frozen:
            raise ModelError(
                f"SoftRobot.{what}: the robot is frozen (a simulator, equilibrium or linearisation already uses it); "
                "build a new SoftRobot for a changed design"
            )

    def fix_nodes(self, indices) -> np.ndarray:
        """Fix the given nodes (zero displacement): integer indices, or a boolean mask of one
        entry per node. Returns the indices."""
        self._check_mutable("fix_nodes")
        idx = self._node_indices(indices, "fix_nodes")
        bad = idx[(idx < 0) | (idx >= self.num_nodes)]
        if bad.size:
            raise ModelError(f"fix_nodes: node indices {bad[:5].tolist()} are out of range [0, {self.num_nodes})")
        self.fixed_mask[idx] = True
        return idx

    def _node_indices(self, indices, where) -> np.ndarray:
        """(k,) int64 node indices from integer indices or an (N,) boolean mask."""
        a = np.asarray(indices)
        N = self.num_nodes
        if a.dtype == bool:
            if a.shape != (N,):
                raise ModelError(f"{where}: a boolean mask needs one entry per node, shape ({N},); got shape {a.shape}; "
                                 "or pass integer node indices")
            return np.flatnonzero(a).astype(np.int64)
        a = a.reshape(-1)
        if a.size == 0:
            return np.zeros(0, dtype=np.int64)
        if np.issubdtype(a.dtype, np.integer):
            return a.astype(np.int64)
        if np.issubdtype(a.dtype, np.floating):
            bad = np.flatnonzero(~np.isfinite(a) | (a != np.rint(np.where(np.isfinite(a), a, 0.0))))
            if bad.size == 0:
                return np.rint(a).astype(np.int64)
            raise ModelError(f"{where}: node indices must be integers; got {float(a[bad[0]])!r} at position {int(bad[0])} "
                             f"({bad.size} non-integer value(s)); pass integer indices or a boolean mask of {N} entries")
        raise ModelError(f"{where}: node indices must be integers or a boolean mask of {N} entries; got dtype {a.dtype}")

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

    def add_sensor(self, sensor: Sensor) -> Sensor:
        """Add a sensor (`Marker`, `CableLength` of warpsoft.sim.sensors): a marker's point is
        embedded in the mesh, a cable sensor's cable resolved by name. Names are unique among the
        robot's sensors. Returns the bound sensor (the one kept in `robot.sensors`, whose outputs
        follow those of the sensors added before it)."""
        self._check_mutable("add_sensor")
        if not isinstance(sensor, Sensor):
            raise ModelError(f"add_sensor: expected a sensor (warpsoft.Marker or warpsoft.CableLength); got "
                             f"{type(sensor).__name__}")
        taken = [s.name for s in self.sensors]
        if sensor.name in taken:
            raise ModelError(f"add_sensor: the robot already has a sensor named {sensor.name!r} (its sensors are "
                             f"{taken}); give each sensor its own name")
        bound = sensor.bind(self)
        self.sensors.append(bound)
        if isinstance(bound, Marker):
            self.report.extend(f"marker {bound.name!r}: {r}" for r in bound.embedding.report)
        return bound

    def add_marker(self, name, point, *, measure_velocity=False, noise_std=0.0, velocity_noise_std=0.0,
                   tolerance=None) -> Marker:
        """Add a marker: the point `point` (3,) of the body [m, rest shape] reading its position [m]
        (and with `measure_velocity` its velocity [m/s]), with Gaussian noise of `noise_std` [m]
        (`velocity_noise_std` [m/s]) in simulation. A point farther than `tolerance` [m] (default the
        local element size) outside the body is refused. See `warpsoft.sim.sensors.Marker`."""
        return self.add_sensor(Marker(name, point, measure_velocity, noise_std, tolerance,
                                      velocity_noise_std=velocity_noise_std))

    def add_cable_sensor(self, name, cable_name, *, noise_std=0.0) -> CableLength:
        """Add the encoder of the cable named `cable_name`: it reads the cable's length l(q) [m],
        with Gaussian noise of `noise_std` [m] in simulation. See `warpsoft.sim.sensors.CableLength`."""
        return self.add_sensor(CableLength(name, cable_name, noise_std))

    def scaled(self, *, young=1.0, density=1.0, rayleigh_mass=1.0, rayleigh_stiffness=1.0) -> "SoftRobot":
        """A new robot with its Young's modulus, density and Rayleigh a, b multiplied by these factors
        [-] (per-element values keep their pattern), and the same mesh, supports, cables and sensors:
        one member of a `ParameterBox` (warpsoft.control.robust, whose `sample` and `vertices` give
        these keywords), without rebuilding the mesh or re-embedding the cables. With mass="uniform"
        the total mass scales with the density factor. The new robot is not frozen."""
        f = dict(young=young, density=density, rayleigh_mass=rayleigh_mass, rayleigh_stiffness=rayleigh_stiffness)
        for k, v in f.items():
            if not (np.isfinite(v) and v > 0):
                raise ModelError(f"SoftRobot.scaled: the factor {k}={v!r} must be a finite value > 0")
        if not self.uniform_rayleigh:
            raise ModelError("SoftRobot.scaled: this robot was joined by warpsoft.batch from robots of different "
                             "damping; scale the robots before joining them")
        mat = self.material
        new = SoftRobot(self.mesh, Material(young=np.asarray(mat.young) * young, poisson=mat.poisson,
                                            density=np.asarray(mat.density) * density),
                        rayleigh_mass=self.rayleigh_mass * rayleigh_mass,
                        rayleigh_stiffness=self.rayleigh_stiffness * rayleigh_stiffness, gravity=tuple(self.gravity),
                        mass=self.mass_kind, polar_iterations=self.polar_iterations,
                        total_mass=None if self.total_mass is None else self.total_mass * density)
        new.fixed_mask = self.fixed_mask.copy()
        new.cables = list(self.cables)      # embeddings of the rest shape: independent of the material
        new.sensors = list(self.sensors)
        return new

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
    def uniform_rayleigh(self) -> bool:
        """Whether one (a, b) holds for every node (False only for a batch of robots of different
        Rayleigh coefficients)."""
        return self.rayleigh_mass is not None and self.rayleigh_stiffness is not None

    def rayleigh_per_node(self) -> tuple[np.ndarray, np.ndarray]:
        """(a, b): the Rayleigh coefficients of every node's robot, (N,) each, a [1/s] and b [s]
        (D = diag(a) M + diag(b) K, exact since M and K are block-diagonal over a batch's robots).
        Constant for one robot; per robot for a batch (`batch_layout.rayleigh_mass` and
        `.rayleigh_stiffness`, one value per robot)."""
        N = self.num_nodes
        if self.uniform_rayleigh:
            return np.full(N, self.rayleigh_mass), np.full(N, self.rayleigh_stiffness)
        layout = self.batch_layout
        if layout is None or layout.rayleigh_mass is None or layout.rayleigh_stiffness is None:
            raise ModelError("SoftRobot: rayleigh_mass / rayleigh_stiffness is None, but the robot is no batch with "
                             "per-robot values (batch_layout.rayleigh_mass, .rayleigh_stiffness); give both as "
                             "numbers >= 0 (a [1/s], b [s])")
        counts = np.diff(np.asarray(layout.node_offsets))
        return (np.repeat(np.asarray(layout.rayleigh_mass, dtype=np.float64), counts),
                np.repeat(np.asarray(layout.rayleigh_stiffness, dtype=np.float64), counts))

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

    def check_supports(self, where="equilibrium"):
        """ModelError unless the fixed nodes hold every piece of the mesh against every rigid motion
        (a piece without a fixed node, or held only at one node or along one line, has a singular
        stiffness: no static equilibrium, no linearisation). Names the piece and the motion."""
        free = self.free_dofs
        if free.size == 0:
            raise ModelError(f"{where}: every node is fixed, so there is no free DOF to solve for; fix only the "
                             "supported region (robot.fix_box(...) or robot.fix_nodes(...))")
        k, labels = self.mesh.components()
        X = self.mesh.nodes
        order = np.argsort(labels, kind="stable")  # the nodes of each piece, piece by piece
        ends = np.cumsum(np.bincount(labels, minlength=k))
        for c in range(k):
            members = order[ends[c - 1] if c else 0:ends[c]]
            fixed = members[self.fixed_mask[members]]
            what = (f"piece {c} of {k} (nodes {_few(members)}, within {np.round(X[members].min(0), 6).tolist()}-"
                    f"{np.round(X[members].max(0), 6).tolist()} m)" if k > 1 else "the robot")
            fix_hint = ("fix nodes of that piece too (robot.fix_nodes / robot.fix_box), or join it to the rest (merge "
                        "coincident nodes with TetMesh(..., merge=True), or re-mesh)" if k > 1 else
                        "fix at least three nodes not on one line (robot.fix_box(...) over the base)")
            if fixed.size == 0:
                raise ModelError(f"{where}: {what} has no fixed node, so it moves freely (6 rigid motions: its stiffness "
                                 f"is singular); {fix_hint}")
            p = X[fixed] - X[fixed].mean(axis=0)
            size = max(float(np.ptp(X[members], axis=0).max()), 1e-300)
            # u = t + w x p vanishes at every fixed node: A [t; w / size] = 0, A = [I, -[p]_x size]
            A = np.zeros((3 * fixed.size, 6))
            A[:, :3] = np.tile(np.eye(3), (fixed.size, 1))
            px = np.zeros((fixed.size, 3, 3))
            px[:, 0, 1], px[:, 0, 2], px[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
            px[:, 1, 0], px[:, 2, 0], px[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
            A[:, 3:] = -px.reshape(-1, 3) / size
            sv = np.linalg.svd(A, compute_uv=False)
            rank = int(np.sum(sv > 1e-8 * sv[0]))
            if rank < 6:
                if np.ptp(p, axis=0).max() <= 1e-8 * size:
                    how = (f"is held at a single point (fixed node(s) {_few(fixed)}), so it can rotate about it "
                           f"({6 - rank} rigid motions)")
                else:
                    d = np.linalg.svd(p, full_matrices=False)[2][0]
                    how = (f"is held only by fixed nodes on one line ({_few(fixed)}, along {np.round(d, 4).tolist()}), "
                           f"so it can rotate about that line ({6 - rank} rigid motion)")
                raise ModelError(f"{where}: {what} {how}: its stiffness is singular there; {fix_hint}")

    def fingerprint(self) -> str:
        """A short hash of what the linear model depends on: rest nodes, elements, material per
        element, Rayleigh coefficients (one pair, or a batch's per-robot pairs where they differ),
        gravity, node masses, fixed nodes and the cables' force directions at rest. A controller
        records its design robot's, and a simulator of a robot with another fingerprint refuses it
        unless told (`Controller.feedback_for(allow_mismatch=True)`). The sensors are not part of
        it (a state feedback does not depend on them): see `sensor_signature`."""
        import hashlib

        h = hashlib.sha256()
        # one pair (a single robot's fingerprint is unchanged by per-robot damping), else (2, N) per node
        rayleigh = (self.rayleigh_mass, self.rayleigh_stiffness) if self.uniform_rayleigh else self.rayleigh_per_node()
        parts = (self.mesh.nodes, self.mesh.tets, self.mu, self.lam, self.density, self.gravity, self.fixed_mask,
                 rayleigh, self.lumped_masses, self.actuation_matrix())
        for a in parts:
            a = np.asarray(a)
            h.update(str(a.shape).encode())
            h.update(np.ascontiguousarray(a, dtype=np.float64 if a.dtype.kind == "f" else np.int64).tobytes())
        return h.hexdigest()[:16]

    def sensor_signature(self) -> str:
        """A short hash of the robot's sensors: kinds, names, outputs (their order) and where each is
        attached (a marker's nodes and weights, a cable sensor's cable); not their noise. A linear
        model records it (`lin.info["sensor_signature"]`), so code built on its outputs (an observer)
        can tell a robot with other sensors."""
        return sensor_signature(self.sensors)

    def check_tensions(self, u, where="tensions") -> np.ndarray:
        """Validate a tension vector: (m,) finite [N]."""
        try:
            u = np.asarray(u, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"{where}: expected {self.num_cables} tension(s), one per cable [N], as numbers ({exc})") \
                from None
        if u.ndim == 0 and self.num_cables == 1:
            u = u.reshape(1)
        if u.shape != (self.num_cables,):
            raise ModelError(f"{where}: expected {self.num_cables} tension(s), one per cable [N]; got shape {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ModelError(f"{where}: tensions must be finite; got {u.tolist()}")
        return u
