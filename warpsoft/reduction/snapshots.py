"""Snapshots of the nonlinear simulation for POD (paper section III-A): the `Snapshots`
container and `collect_snapshots`, which fills it.

`collect_snapshots` runs the nonlinear simulation from the equilibrium q0
under a set of cable excitations and records, like SOFA's
ModelOrderReduction, both the velocities v and the displacements d = q - q0 on
the free DOFs. Tensions are absolute [N]: u(t) = u0 + excitation(t), clipped to
the user's bounds.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from warpsoft.errors import ModelError, ReductionError
from warpsoft.linear.linear_model import _json_default


_FORMAT_VERSION = 1


class Snapshots:
    """Velocity and displacement snapshots of simulations (columns), for :func:`pod`.

    Args:
        velocities: (n, s) free-DOF velocities v [m/s], one snapshot per column.
        displacements: (n, s) free-DOF displacements d = q - q0 [m] (eq. 6).
        times: (s,) sample times [s] within their run (NaN when unknown).
        labels: (s,) which excitation produced each snapshot (strings; "" by default).
        info: free-form metadata (e.g. the excitation parameters); JSON-serialisable
            values survive :meth:`save`.
    """

    def __init__(self, velocities, displacements, times=None, labels=None, info=None):
        V = np.asarray(velocities, dtype=np.float64)
        D = np.asarray(displacements, dtype=np.float64)
        if V.ndim == 1:
            V = V.reshape(-1, 1)
        if D.ndim == 1:
            D = D.reshape(-1, 1)
        if V.ndim != 2 or D.ndim != 2:
            raise ReductionError(f"snapshots must be (n, s) matrices, got velocities {V.shape}, "
                                 f"displacements {D.shape}")
        if V.shape != D.shape:
            raise ReductionError(f"velocity snapshots {V.shape} and displacement snapshots {D.shape} must have "
                                 "the same shape (n DOFs x s snapshots)")
        s = V.shape[1]
        if not (np.all(np.isfinite(V)) and np.all(np.isfinite(D))):
            raise ReductionError("snapshots contain non-finite values (NaN or inf): did a simulation diverge?")
        self.velocities = V
        self.displacements = D
        if times is None:
            times = np.full(s, np.nan)
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if times.size != s:
            raise ReductionError(f"times has {times.size} entries for {s} snapshots")
        self.times = times
        if labels is None:
            labels = [""] * s
        elif isinstance(labels, str):
            labels = [labels] * s
        labels = np.asarray(labels, dtype=str).reshape(-1)
        if labels.size != s:
            raise ReductionError(f"labels has {labels.size} entries for {s} snapshots")
        self.labels = labels
        self.info = dict(info) if info else {}

    @property
    def n(self) -> int:
        """Number of free DOFs (rows)."""
        return self.velocities.shape[0]

    @property
    def num_snapshots(self) -> int:
        """Number of snapshots s (columns)."""
        return self.velocities.shape[1]

    def __len__(self):
        return self.num_snapshots

    def __repr__(self):
        return f"Snapshots(n={self.n}, s={self.num_snapshots}, labels={list(self.unique_labels())})"

    def unique_labels(self):
        """The distinct labels, in order of first appearance."""
        _, idx = np.unique(self.labels, return_index=True)
        return self.labels[np.sort(idx)]

    def select(self, label):
        """The snapshots whose label is ``label`` (or in ``label`` if a list)."""
        labels = [label] if isinstance(label, str) else list(label)
        mask = np.isin(self.labels, labels)
        return Snapshots(self.velocities[:, mask], self.displacements[:, mask], self.times[mask],
                         self.labels[mask], self.info)

    @classmethod
    def concatenate(cls, items):
        """Join several :class:`Snapshots` (same n) column-wise."""
        items = list(items)
        if not items:
            raise ReductionError("nothing to concatenate")
        n = items[0].n
        for it in items:
            if it.n != n:
                raise ReductionError(f"cannot concatenate snapshots of {it.n} and {n} DOFs")
        info = {}
        for it in items:
            info.update(it.info)
        return cls(np.hstack([it.velocities for it in items]), np.hstack([it.displacements for it in items]),
                   np.concatenate([it.times for it in items]), np.concatenate([it.labels for it in items]), info)

    def __add__(self, other):
        return Snapshots.concatenate([self, other])

    def save(self, path):
        """Write to ``.npz``. Returns the path written."""
        path = _npz_path(path)
        np.savez(path, format_version=np.array(_FORMAT_VERSION), kind=np.array("Snapshots"),
                 velocities=self.velocities, displacements=self.displacements, times=self.times,
                 labels=self.labels, info_json=np.array(json.dumps(self.info, default=_json_default)))
        return path

    @classmethod
    def load(cls, path):
        """Read snapshots written by :meth:`save`."""
        with np.load(os.fspath(path), allow_pickle=False) as f:
            _check_kind(f, "Snapshots", path)
            return cls(f["velocities"], f["displacements"], f["times"], f["labels"],
                       json.loads(str(f["info_json"])))


def _npz_path(path):
    path = os.fspath(path)
    return path if path.endswith(".npz") else path + ".npz"


def _check_kind(f, kind, path):
    if "kind" not in f or str(f["kind"]) != kind:
        raise ReductionError(f"{path} is not a warpsoft {kind} file")
    if int(f["format_version"]) > _FORMAT_VERSION:
        raise ReductionError(f"{path} was written by a newer warpsoft (format {int(f['format_version'])})")


@dataclass
class Excitation:
    """A tension deviation profile: `offset(t) -> (m,)` [N] over `duration` [s]."""

    label: str
    duration: float
    offset: object  # callable t -> (m,)


def step_release(cable: int, num_cables: int, amplitude: float, t_on: float = 1.0, t_off: float = 1.0) -> Excitation:
    """Pull cable `cable` by `amplitude` [N] for t_on [s], then release it for t_off [s]."""
    e = np.zeros(num_cables)
    e[cable] = amplitude
    return Excitation(f"step{cable}", t_on + t_off, lambda t: e if t < t_on else 0.0 * e)


def chirp(num_cables: int, amplitude: float, duration: float = 2.0, f0: float = 0.2, f1: float = 5.0,
          seed: int = 0) -> Excitation:
    """All cables at once: linear frequency sweep f0 -> f1 [Hz] with random phases, amplitude [N]."""
    phases = np.random.default_rng(seed).uniform(0, 2 * np.pi, num_cables)
    k = (f1 - f0) / duration

    def offset(t):
        return amplitude * np.sin(2 * np.pi * (f0 * t + 0.5 * k * t * t) + phases)

    return Excitation("chirp", duration, offset)


def default_excitations(num_cables: int, amplitude: float) -> list[Excitation]:
    """One step-and-release per cable, then one chirp of all cables."""
    return [step_release(c, num_cables, amplitude) for c in range(num_cables)] + [chirp(num_cables, amplitude)]


def collect_snapshots(robot, lin=None, *, excitations=None, amplitude=0.1, bounds=(-np.inf, np.inf), dt=0.01,
                      every=1, device="cpu", progress=True, **simulator_options) -> Snapshots:
    """Run the nonlinear simulation under `excitations` and store (v, d) snapshots.

    Args:
        robot: the SoftRobot.
        lin: its LinearModel (q0, u0 and the free DOFs); default robot.linearize().
        excitations: list of `Excitation` (default `default_excitations`).
        amplitude: tension amplitude of the default excitations [N].
        bounds: (u_min, u_max) [N]: the applied tensions are clipped to them.
        dt: time step [s]; every: keep one snapshot every `every` steps.
    Returns `Snapshots` (n x s velocities [m/s] and displacements [m]).
    """
    from warpsoft.sim.simulator import Simulator

    if lin is None:
        lin = robot.linearize()
    m = robot.num_cables
    if m == 0 and excitations is None:
        raise ModelError("collect_snapshots: the robot has no cable; give `excitations` or add cables")
    excitations = default_excitations(m, amplitude) if excitations is None else list(excitations)
    lo, hi = bounds
    q0 = lin.q0.reshape(-1, 3)
    sim = Simulator(robot, dt=dt, device=device, **simulator_options)
    V, D, T, L = [], [], [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(excitations), desc="snapshots", unit="run", leave=False)
    for ex in excitations:
        sim.reset(q0)

        def tensions(t, state, ex=ex):
            return np.clip(lin.u0 + np.asarray(ex.offset(t)), lo, hi)

        tr = sim.run(ex.duration, tensions=tensions, record_every=every)
        V.append(lin.to_free(tr.velocities))
        D.append(lin.to_free(tr.positions, subtract_q0=True))
        T.append(tr.times)
        L += [ex.label] * len(tr.times)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return Snapshots(np.hstack(V), np.hstack(D), np.concatenate(T), L,
                     info=dict(dt=dt, amplitude=amplitude, excitations=[e.label for e in excitations]))
