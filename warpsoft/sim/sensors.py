"""Sensors on a soft robot: what they read, their linearisation (rows of C) and their noise.

Two kinds, each with a unique `name`; every reading is in SI units:

- `Marker(name, point)`: a point of the body (given in the rest shape [m], embedded
  barycentrically in its tetrahedron as cable points are, `warpsoft.sim.points`). It reads its
  3-D position x(q) = sum_i w_i q[n_i] [m] (outputs "name.x", "name.y", "name.z") and, with
  `measure_velocity=True`, its velocity sum_i w_i v[n_i] [m/s] ("name.vx", "name.vy", "name.vz").
- `CableLength(name, cable)`: the encoder of the robot's cable named `cable`: its length l(q) [m]
  (the polyline through its routing points, pull point included; output "name.length").

A sensor is declared here and bound to a robot by `SoftRobot.add_sensor` (or `add_marker`,
`add_cable_sensor`), which embeds a marker's point in the mesh and resolves a cable sensor's
cable; the robot keeps the bound copy in `robot.sensors`, in the order they were added. The
outputs of a robot are its sensors' outputs stacked in that order (p rows in all).

Linearisation at an equilibrium q0, on the state x = (v, d) over the free DOFs (d = q - q0):
    y = y0 + C x,   y0 = measure(q0, 0),
a marker's position rows [0, J_free] (J the constant barycentric Jacobian dx/dq), its velocity
rows [J_free, 0], a cable length's row [0, dl/dq(q0)_free] (= -H's row of that cable).

Noise: each sensor has a standard deviation `noise_std` in its units (m for a marker position or
a cable length; a marker's velocity has its own `velocity_noise_std` [m/s]). A noisy reading is
the noise-free one plus independent Gaussian noise of that standard deviation per output. The
simulator draws it from `numpy.random.default_rng((seed, step))` (`reading_noise`): the noise of
the reading at a step depends on the seed and the step number only.

Host-side numpy/scipy only: a marker touches 4 nodes, a cable length its routing points' nodes.
"""
from __future__ import annotations

import copy
import hashlib
import json

import numpy as np
import scipy.sparse as sp

from warpsoft.errors import ModelError
from warpsoft.sim.points import check_tolerance, embed_points

__all__ = ["Sensor", "Marker", "CableLength", "output_names", "output_units", "noise_std", "measure_all",
           "measure_samples", "linearize_sensors", "reading_noise", "sensor_signature"]


def _check_name(name) -> str:
    if not isinstance(name, str) or not name.strip():
        raise ModelError(f"sensor: the name must be a non-empty string (it names the sensor's outputs, e.g. "
                         f"'tip' -> 'tip.x'); got {name!r}")
    return name


def _check_std(value, name, what, units) -> float:
    """A noise standard deviation as a float >= 0 (finite); ModelError naming the sensor otherwise."""
    try:
        s = float(value)
    except (TypeError, ValueError):
        s = float("nan")
    if not (np.isfinite(s) and s >= 0.0):
        raise ModelError(f"sensor {name!r}: {what} must be a finite standard deviation >= 0 [{units}] (0: no "
                         f"noise); got {value!r}")
    return s


def _node_array(a, num_nodes, what, name):
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-2:] != (num_nodes, 3):
        raise ModelError(f"sensor {name!r}: {what} must be node arrays of shape (..., {num_nodes}, 3) [SI]; got "
                         f"shape {a.shape}")
    return a


class Sensor:
    """The interface of a sensor (`Marker`, `CableLength`). Attributes: `name`, `kind`; `size` its
    number of outputs; `output_names`, `units` and `noise_stds` one per output."""

    kind = "sensor"
    name: str

    @property
    def size(self) -> int:
        return len(self.output_names)

    @property
    def output_names(self) -> list:
        raise NotImplementedError

    @property
    def units(self) -> list:
        raise NotImplementedError

    @property
    def noise_stds(self) -> np.ndarray:
        raise NotImplementedError

    def bind(self, robot) -> "Sensor":
        """A copy bound to `robot` (embedded / resolved); called by `SoftRobot.add_sensor`."""
        raise NotImplementedError

    def measure_samples(self, Q, V) -> np.ndarray:
        """(T, size) noise-free readings at T states: node positions Q (T, N, 3) [m] and velocities
        V (T, N, 3) [m/s]."""
        raise NotImplementedError

    def measure(self, q, v=None) -> np.ndarray:
        """(size,) noise-free reading at node positions q (N, 3) [m] and velocities v (N, 3) [m/s]
        (None: at rest)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
        v = np.zeros_like(q) if v is None else np.asarray(v, dtype=np.float64).reshape(q.shape)
        return self.measure_samples(q[None], v[None])[0]

    def output_rows(self, q0, free_dofs) -> sp.csr_matrix:
        """(size, 2n) rows of C on x = (v, d) over the free DOFs, at the equilibrium q0 (N, 3) [m]."""
        raise NotImplementedError

    def describe(self) -> dict:
        """A JSON-friendly description: kind, name, outputs, units, noise and what it is attached to."""
        raise NotImplementedError


class Marker(Sensor):
    """A point of the body measuring its 3-D position [m] (and, optionally, its velocity [m/s]).

    Args:
        name: the marker's name; its outputs are "name.x", "name.y", "name.z" (then "name.vx",
            "name.vy", "name.vz" with `measure_velocity`).
        point: (3,) its position in the rest shape, world coordinates [m]; embedded in its
            tetrahedron (barycentric weights) when added to a robot.
        measure_velocity: also read the point's velocity sum_i w_i v[n_i] [m/s].
        noise_std: standard deviation of the position noise [m] (0: none).
        velocity_noise_std: standard deviation of the velocity noise [m/s] (0: none).
        tolerance: how far outside the body the point may lie [m] (default: the local element
            size; a point within it is mapped to the nearest tetrahedron); a farther one is refused
            with the marker's name and its distance.

    Once bound (`robot.add_marker`), `embedding` is its `EmbeddedPoints` (one point: nodes,
    weights, distance outside the body).
    """

    kind = "marker"

    def __init__(self, name, point, measure_velocity=False, noise_std=0.0, tolerance=None, *,
                 velocity_noise_std=0.0):
        self.name = _check_name(name)
        try:
            p = np.asarray(point, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"marker {name!r}: point must be 3 numbers, a rest-shape position [m] ({exc})") from None
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ModelError(f"marker {name!r}: point must be 3 finite numbers, a rest-shape position [m]; got "
                             f"{point!r}")
        self.point = p
        self.measure_velocity = bool(measure_velocity)
        self.noise_std = _check_std(noise_std, name, "noise_std", "m")
        self.velocity_noise_std = _check_std(velocity_noise_std, name, "velocity_noise_std", "m/s")
        if self.velocity_noise_std > 0 and not self.measure_velocity:
            raise ModelError(f"marker {name!r}: velocity_noise_std = {self.velocity_noise_std:g} m/s but the marker "
                             "does not measure its velocity; pass measure_velocity=True or drop velocity_noise_std")
        self.tolerance = check_tolerance(tolerance, f"marker {name!r}")
        self.embedding = None

    def __repr__(self):
        return (f"Marker({self.name!r}, point={self.point.tolist()}, measure_velocity={self.measure_velocity}, "
                f"noise_std={self.noise_std:g})")

    @property
    def output_names(self) -> list:
        names = [f"{self.name}.{a}" for a in "xyz"]
        return names + ([f"{self.name}.v{a}" for a in "xyz"] if self.measure_velocity else [])

    @property
    def units(self) -> list:
        return ["m"] * 3 + (["m/s"] * 3 if self.measure_velocity else [])

    @property
    def noise_stds(self) -> np.ndarray:
        return np.array([self.noise_std] * 3 + ([self.velocity_noise_std] * 3 if self.measure_velocity else []))

    def bind(self, robot) -> "Marker":
        try:
            emb = embed_points(robot.mesh, self.point, [self.name], self.tolerance)
        except ModelError as exc:
            raise ModelError(f"marker {self.name!r}: {str(exc).replace('embed_points: ', '', 1)}") from None
        bound = copy.copy(self)
        bound.embedding = emb
        return bound

    def _embedded(self):
        if self.embedding is None:
            raise ModelError(f"marker {self.name!r} is not embedded in a robot yet: add it with "
                             "robot.add_sensor(marker) or robot.add_marker(...) and use the one in robot.sensors")
        return self.embedding

    def measure_samples(self, Q, V) -> np.ndarray:
        emb = self._embedded()
        Q = _node_array(Q, emb.num_nodes, "positions", self.name)
        nodes, w = emb.nodes[0], emb.weights[0]
        out = [np.einsum("k,tkj->tj", w, Q[:, nodes])]
        if self.measure_velocity:
            V = _node_array(V, emb.num_nodes, "velocities", self.name)
            out.append(np.einsum("k,tkj->tj", w, V[:, nodes]))
        return np.concatenate(out, axis=1)

    def output_rows(self, q0, free_dofs) -> sp.csr_matrix:
        J = self._embedded().jacobian().tocsc()[:, np.asarray(free_dofs)]  # (3, n): d position / d d
        Z = sp.csr_matrix(J.shape)
        rows = [sp.hstack([Z, J])]
        if self.measure_velocity:
            rows.append(sp.hstack([J, Z]))
        return sp.vstack(rows, format="csr")

    def describe(self) -> dict:
        d = dict(kind=self.kind, name=self.name, outputs=self.output_names, units=self.units,
                 noise_std=self.noise_stds.tolist(), point=self.point.tolist(), measure_velocity=self.measure_velocity)
        if self.embedding is not None:
            e = self.embedding
            d.update(tet=int(e.tets[0]), nodes=e.nodes[0].tolist(), weights=e.weights[0].tolist(),
                     distance=float(e.distance[0]))
        return d


class CableLength(Sensor):
    """The encoder of a cable: its length l(q) [m], output "name.length".

    Args:
        name: the sensor's name.
        cable: the name of the robot's cable it reads (`SoftRobot.add_cable(..., name=...)`).
        noise_std: standard deviation of the length noise [m] (0: none).

    Once bound (`robot.add_cable_sensor`), `cable_index` is the cable's row of H and `cable_object`
    the `Cable`.
    """

    kind = "cable_length"

    def __init__(self, name, cable, noise_std=0.0):
        self.name = _check_name(name)
        if not isinstance(cable, str):
            raise ModelError(f"cable sensor {name!r}: cable must be the name of one of the robot's cables (a "
                             f"string); got {cable!r}")
        self.cable = cable
        self.noise_std = _check_std(noise_std, name, "noise_std", "m")
        self.cable_index = None
        self.cable_object = None

    def __repr__(self):
        return f"CableLength({self.name!r}, cable={self.cable!r}, noise_std={self.noise_std:g})"

    @property
    def output_names(self) -> list:
        return [f"{self.name}.length"]

    @property
    def units(self) -> list:
        return ["m"]

    @property
    def noise_stds(self) -> np.ndarray:
        return np.array([self.noise_std])

    def bind(self, robot) -> "CableLength":
        names = [c.name for c in robot.cables]
        if self.cable not in names:
            raise ModelError(f"cable sensor {self.name!r}: the robot has no cable named {self.cable!r}; its cables are "
                             f"{names} (add the cable first, robot.add_cable(..., name={self.cable!r}))")
        bound = copy.copy(self)
        bound.cable_index = names.index(self.cable)
        bound.cable_object = robot.cables[bound.cable_index]
        return bound

    def _cable(self):
        if self.cable_object is None:
            raise ModelError(f"cable sensor {self.name!r} is not bound to a robot yet: add it with "
                             "robot.add_sensor(sensor) or robot.add_cable_sensor(...) and use the one in robot.sensors")
        return self.cable_object

    def measure_samples(self, Q, V) -> np.ndarray:
        cab = self._cable()
        Q = np.asarray(Q, dtype=np.float64)
        if Q.ndim != 3 or Q.shape[2] != 3 or (cab.nodes.size and Q.shape[1] <= cab.nodes.max()):
            raise ModelError(f"cable sensor {self.name!r}: positions must be node arrays of shape (T, N, 3) [m] of "
                             f"the robot; got shape {Q.shape}")
        x = np.einsum("pk,tpkj->tpj", cab.weights, Q[:, np.maximum(cab.nodes, 0)])  # (T, k, 3) routing points
        fixed = cab.nodes[:, 0] < 0
        x[:, fixed] = cab.rest[fixed]
        return np.linalg.norm(np.diff(x, axis=1), axis=2).sum(axis=1)[:, None]

    def output_rows(self, q0, free_dofs) -> sp.csr_matrix:
        g = self._cable().length_gradient(np.asarray(q0, dtype=np.float64).reshape(-1, 3)).ravel()
        n = len(free_dofs)
        row = sp.csr_matrix(g[np.asarray(free_dofs)].reshape(1, n))
        return sp.hstack([sp.csr_matrix((1, n)), row], format="csr")

    def describe(self) -> dict:
        return dict(kind=self.kind, name=self.name, outputs=self.output_names, units=self.units,
                    noise_std=self.noise_stds.tolist(), cable=self.cable, cable_index=self.cable_index)


# ----------------------------------------------------------------------------- a robot's sensors together
def output_names(sensors) -> list:
    """The p output names of `sensors`, stacked in order."""
    return [s for sen in sensors for s in sen.output_names]


def output_units(sensors) -> list:
    """The p outputs' units ("m", "m/s")."""
    return [u for sen in sensors for u in sen.units]


def noise_std(sensors) -> np.ndarray:
    """(p,) the outputs' noise standard deviations [their units]."""
    return np.concatenate([sen.noise_stds for sen in sensors]) if sensors else np.zeros(0)


def measure_samples(sensors, Q, V) -> np.ndarray:
    """(T, p) noise-free readings at positions Q (T, N, 3) [m] and velocities V (T, N, 3) [m/s]."""
    Q = np.asarray(Q, dtype=np.float64)
    if not sensors:
        return np.zeros((len(Q), 0))
    return np.concatenate([sen.measure_samples(Q, V) for sen in sensors], axis=1)


def measure_all(sensors, q, v=None) -> np.ndarray:
    """(p,) noise-free readings at positions q (N, 3) [m] and velocities v (N, 3) [m/s] (None: 0)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
    v = np.zeros_like(q) if v is None else np.asarray(v, dtype=np.float64).reshape(q.shape)
    return measure_samples(sensors, q[None], v[None])[0]


def linearize_sensors(sensors, q0, free_dofs):
    """(C, y0): C (p, 2n) CSR on x = (v, d) over the free DOFs at the equilibrium q0 (N, 3) [m],
    and y0 (p,) = the readings at (q0, v = 0); y = y0 + C x to first order."""
    q0 = np.asarray(q0, dtype=np.float64).reshape(-1, 3)
    C = sp.vstack([sen.output_rows(q0, free_dofs) for sen in sensors], format="csr")
    C.eliminate_zeros()
    return C, measure_all(sensors, q0)


def reading_noise(sensors, seed, steps) -> np.ndarray:
    """(len(steps), p) Gaussian noise of the readings at the given step numbers: for step k the
    draw `numpy.random.default_rng((seed, k)).standard_normal(p)` times each output's standard
    deviation. It depends on (seed, k) only, so a controller reading the sensors at step k and the
    trajectory's record of step k see the same noisy value."""
    std = noise_std(sensors)
    steps = np.asarray(steps, dtype=np.int64).reshape(-1)
    out = np.zeros((len(steps), std.size))
    if std.size and np.any(std > 0):
        for i, k in enumerate(steps):
            out[i] = np.random.default_rng((int(seed), int(k))).standard_normal(std.size) * std
    return out


def sensor_signature(sensors) -> str:
    """A short hash of what `sensors` measure: their kinds, names, outputs and attachment (a marker's
    tetrahedron, nodes and weights; a cable sensor's cable and its routing points' embedding). The
    noise levels are not part of it. Code built for one set of sensors (an observer) records it and
    can tell another set apart."""
    h = hashlib.sha256()
    for sen in sensors:
        d = sen.describe()
        d.pop("noise_std", None)
        h.update(json.dumps(d, sort_keys=True).encode())
        if isinstance(sen, CableLength) and sen.cable_object is not None:
            for a in (sen.cable_object.nodes, sen.cable_object.weights, sen.cable_object.rest):
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]
