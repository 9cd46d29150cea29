"""Snapshots of the nonlinear simulation for POD (paper section III-A).

`collect_snapshots` runs the nonlinear simulation from the equilibrium q0
under a set of cable excitations and records, like SOFA's
ModelOrderReduction, both the velocities v and the displacements d = q - q0 on
the free DOFs. Tensions are absolute [N]: u(t) = u0 + excitation(t), clipped to
the user's bounds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ModelError
from .reduction import Snapshots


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
    from .simulator import Simulator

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
