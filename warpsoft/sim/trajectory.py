"""A recorded simulation: the plain-numpy record that `Simulator.run` returns.

Everything here is host memory (numpy), SI units: seconds, metres, metres per
second, newtons. It is what plots, metrics and the USD exporter consume.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """Samples of one simulation.

    Attributes:
        times: (T,) sample times [s].
        positions: (T, N, 3) node positions [m].
        velocities: (T, N, 3) node velocities [m/s].
        tensions: (T, m) cable tensions applied during the step that ends at
            each sample [N] (the first row is the tension at t = times[0]).
        surface: (F, 3) boundary triangles of the tetrahedral mesh (node
            indices, outward-oriented), for rendering.
        fixed_nodes: (k,) indices of the fixed nodes.
        cable_paths: one (T, k_c, 3) array per cable: the world positions of
            its routing points at each sample [m] (the pull point included).
        cable_names: one name per cable.
        dt: the simulation time step [s].
        info: free-form run information (solver iterations, wall time, the
            number of steps in which a tension limit was active, the steps with
            inverted elements, ...).
        inverted_elements: (T,) the number of inverted tetrahedra (det F <= 0) at
            each sample, the largest over the steps since the previous sample
            (all zero for a valid run; default zeros).
        outputs: (T, p) the robot's sensor outputs at each sample, noise-free, in SI units
            (m for positions and cable lengths, m/s for velocities; `warpsoft.sim.sensors`);
            (T, 0) without sensors.
        output_names: one name per column of `outputs` (e.g. "tip.x", "top.length").
        output_units: one unit per column ("m", "m/s").
        measurements: (T, p) the noisy readings, outputs + Gaussian noise of each sensor's
            noise_std, or None when no sensor has noise.
        sample_steps: (T,) the simulator's step number at each sample (the noise of a reading
            depends on it and the simulator's sensor_seed), or None.
    """

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    tensions: np.ndarray
    surface: np.ndarray
    fixed_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cable_paths: list = field(default_factory=list)
    cable_names: list = field(default_factory=list)
    dt: float = 0.0
    info: dict = field(default_factory=dict)
    inverted_elements: np.ndarray | None = None
    outputs: np.ndarray | None = None
    output_names: list = field(default_factory=list)
    output_units: list = field(default_factory=list)
    measurements: np.ndarray | None = None
    sample_steps: np.ndarray | None = None

    def __post_init__(self):
        self.times = np.asarray(self.times, dtype=np.float64)
        self.positions = np.asarray(self.positions, dtype=np.float64)
        self.velocities = np.asarray(self.velocities, dtype=np.float64)
        u = np.asarray(self.tensions, dtype=np.float64)
        self.tensions = u.reshape(len(self.times), -1) if len(self.times) else u.reshape(0, u.shape[-1] if u.ndim == 2 else 0)
        self.surface = np.asarray(self.surface, dtype=np.int64).reshape(-1, 3)
        self.fixed_nodes = np.asarray(self.fixed_nodes, dtype=np.int64).reshape(-1)
        T = len(self.times)
        if self.positions.shape[0] != T or self.positions.ndim != 3 or self.positions.shape[2] != 3:
            raise ValueError(
                f"Trajectory.positions must have shape (T, N, 3) with T = {T} samples; got {self.positions.shape}"
            )
        if self.velocities.shape != self.positions.shape:
            raise ValueError(
                f"Trajectory.velocities must have the shape of positions {self.positions.shape}; got {self.velocities.shape}"
            )
        if self.inverted_elements is None:
            self.inverted_elements = np.zeros(T, dtype=np.int64)
        self.inverted_elements = np.asarray(self.inverted_elements, dtype=np.int64).reshape(-1)
        if self.inverted_elements.shape != (T,):
            raise ValueError(f"Trajectory.inverted_elements must have one count per sample ({T},); got "
                             f"{self.inverted_elements.shape}")
        self.output_names = [str(s) for s in self.output_names]
        self.output_units = [str(s) for s in self.output_units]
        p = len(self.output_names)
        self.outputs = np.zeros((T, 0)) if self.outputs is None else np.asarray(self.outputs, dtype=np.float64)
        if self.outputs.shape != (T, p):
            raise ValueError(f"Trajectory.outputs must have shape (T, p) = ({T}, {p}), one column per output name; "
                             f"got {self.outputs.shape}")
        if self.output_units and len(self.output_units) != p:
            raise ValueError(f"Trajectory.output_units must give one unit per output ({p}); got {len(self.output_units)}")
        if self.measurements is not None:
            self.measurements = np.asarray(self.measurements, dtype=np.float64)
            if self.measurements.shape != (T, p):
                raise ValueError(f"Trajectory.measurements must have the shape of outputs ({T}, {p}); got "
                                 f"{self.measurements.shape}")
        if self.sample_steps is not None:
            self.sample_steps = np.asarray(self.sample_steps, dtype=np.int64).reshape(-1)
            if self.sample_steps.shape != (T,):
                raise ValueError(f"Trajectory.sample_steps must have one step number per sample ({T},); got "
                                 f"{self.sample_steps.shape}")

    @property
    def num_frames(self) -> int:
        return len(self.times)

    @property
    def num_nodes(self) -> int:
        return self.positions.shape[1]

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0]) if len(self.times) else 0.0

    def save(self, path):
        """Save as a compressed .npz (arrays only; `info` as a JSON string)."""
        import json

        arrays = dict(
            times=self.times, positions=self.positions, velocities=self.velocities,
            tensions=self.tensions, surface=self.surface, fixed_nodes=self.fixed_nodes,
            dt=np.array(self.dt), info=np.array(json.dumps(self.info, default=str)),
            cable_names=np.array(self.cable_names, dtype=str), inverted_elements=self.inverted_elements,
            outputs=self.outputs, output_names=np.array(self.output_names, dtype=str),
            output_units=np.array(self.output_units, dtype=str),
        )
        if self.measurements is not None:
            arrays["measurements"] = self.measurements
        if self.sample_steps is not None:
            arrays["sample_steps"] = self.sample_steps
        for i, p in enumerate(self.cable_paths):
            arrays[f"cable_path_{i}"] = p
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path) -> "Trajectory":
        import json

        with np.load(path, allow_pickle=False) as z:
            n_cables = len([k for k in z.files if k.startswith("cable_path_")])
            return cls(
                times=z["times"], positions=z["positions"], velocities=z["velocities"],
                tensions=z["tensions"], surface=z["surface"], fixed_nodes=z["fixed_nodes"],
                cable_paths=[z[f"cable_path_{i}"] for i in range(n_cables)],
                cable_names=[str(s) for s in z["cable_names"]], dt=float(z["dt"]),
                info=json.loads(str(z["info"])),
                inverted_elements=z["inverted_elements"] if "inverted_elements" in z.files else None,
                # the sensor parts are absent from files written before sensors
                outputs=z["outputs"] if "outputs" in z.files else None,
                output_names=[str(s) for s in z["output_names"]] if "output_names" in z.files else [],
                output_units=[str(s) for s in z["output_units"]] if "output_units" in z.files else [],
                measurements=z["measurements"] if "measurements" in z.files else None,
                sample_steps=z["sample_steps"] if "sample_steps" in z.files else None,
            )
