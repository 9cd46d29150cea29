"""Time-response metrics of a return-to-equilibrium experiment.

All functions take a displacement history ``d`` of shape ``(T, n)`` (or
``(T, N, 3)``, flattened to ``(T, 3N)``): the state minus the equilibrium,
``d(t) = x(t) - x_eq``, sampled at ``times`` (T,) [s]. ``d(0)`` is the first
sample. Norms are Euclidean over all components.

Definitions (those of the experiment's ``metrics.json``):

- settling time: the last sample time at which ``||d(t)|| > fraction * ||d(0)||``,
  measured from ``times[0]``; 0 if that never happens (only possible when
  ``d(0) = 0`` or ``fraction >= 1``). It is a sample time, so it is at most one
  sample before the continuous-time crossing. If the last sample is still above
  the threshold, the run has not settled within the record: the function then
  returns the record's duration (a lower bound), and `summary` says
  ``settled = False``.
- overshoot: ``max_t -<d(t), d(0)> / ||d(0)||^2``, clipped at 0: how far, as a
  fraction of the initial deflection, the body swings past the equilibrium
  against its initial direction.
- oscillations: the number of sign changes of ``p(t) = <d(t), d(0)>``, where
  samples with ``|p(t)| <= tol * ||d(0)||^2`` are ignored (neither sign), so
  numerical noise around the equilibrium does not count. A lobe counts only if
  it reaches beyond the tolerance band.
"""
from __future__ import annotations

import numpy as np

__all__ = ["settling_time", "overshoot", "oscillations", "projection", "norms", "summary", "trajectory_summary", "decay_rate",
           "band_settling_time", "window_mean", "window_rms"]


def _flat(d, name="d") -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    if d.ndim == 1:
        d = d[:, None]
    if d.ndim < 2 or d.shape[0] == 0:
        raise ValueError(f"{name} must have shape (T, n) or (T, N, 3) with T >= 1 samples; got {d.shape}")
    d = d.reshape(d.shape[0], -1)
    if not np.all(np.isfinite(d)):
        bad = int(np.flatnonzero(~np.isfinite(d).all(axis=1))[0])
        raise ValueError(f"{name} is not finite at sample {bad}")
    return d


def _times(times, T) -> np.ndarray:
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(times) != T:
        raise ValueError(f"times has {len(times)} samples but the history has {T}")
    if T > 1 and np.any(np.diff(times) <= 0):
        raise ValueError("times must be strictly increasing")
    return times


def norms(x) -> np.ndarray:
    """(T,) Euclidean norm of each sample of a (T, n) or (T, N, 3) history."""
    return np.linalg.norm(_flat(x, "x"), axis=1)


def projection(d) -> np.ndarray:
    """(T,) ``<d(t), d(0)> / ||d(0)||^2`` (zeros if d(0) = 0)."""
    d = _flat(d)
    n0 = float(d[0] @ d[0])
    if n0 == 0.0:
        return np.zeros(len(d))
    return (d @ d[0]) / n0


def settling_time(times, d, fraction: float = 0.02) -> float:
    """Last time [s, from times[0]] at which ||d(t)|| > fraction * ||d(0)||; 0 if never.

    If the final sample is still above the threshold, this is the record's
    duration (a lower bound on the true settling time).
    """
    d = _flat(d)
    times = _times(times, len(d))
    if not fraction > 0:
        raise ValueError(f"fraction must be positive; got {fraction}")
    nd = np.linalg.norm(d, axis=1)
    above = np.flatnonzero(nd > fraction * nd[0])
    if len(above) == 0:
        return 0.0
    return float(times[above[-1]] - times[0])


def overshoot(d) -> float:
    """max_t -<d(t), d(0)> / ||d(0)||^2, clipped at 0 (0 if d(0) = 0)."""
    p = projection(d)
    return float(max(0.0, -p.min()))


def oscillations(d, tol: float = 1e-3) -> int:
    """Sign changes of <d(t), d(0)>, ignoring samples with |<d(t), d(0)>| <= tol ||d(0)||^2."""
    if not tol >= 0:
        raise ValueError(f"tol must be >= 0; got {tol}")
    p = projection(d)
    s = np.sign(p[np.abs(p) > tol])
    if len(s) < 2:
        return 0
    return int(np.count_nonzero(s[1:] != s[:-1]))


def summary(times, d, v=None, u=None, *, fraction: float = 0.02, tol: float = 1e-3, u0=None,
            histories: bool = False) -> dict:
    """All metrics of one run as a JSON-ready dict.

    Args:
        times: (T,) [s].
        d: (T, n) or (T, N, 3) displacement from the equilibrium [m].
        v: optional (T, n) or (T, N, 3) velocities [m/s].
        u: optional (T, m) cable tensions [N].
        fraction: settling band, as a fraction of ||d(0)||.
        tol: oscillation tolerance, as a fraction of ||d(0)||^2.
        u0: optional (m,) pretension [N]: adds the peak and mean of |u - u0|.
        histories: also return the ``d_norm`` and ``v_norm`` histories (lists).

    Keys: ``settling_time_s``, ``settled`` (the last sample is within the
    band), ``overshoot``, ``oscillations``, ``d0_norm_m``, ``final_d_norm_m``,
    ``peak_d_norm_m``, ``duration_s``, ``fraction``, ``tol``, and with `v`:
    ``peak_v_norm_m_s``, ``final_v_norm_m_s``; with `u`: ``peak_abs_u_N``
    (max over cables and samples of |u|) and ``mean_abs_u_N`` (mean of |u| over
    cables and samples; samples are assumed evenly spaced), and with `u0`:
    ``peak_abs_du_N``, ``mean_abs_du_N``; with `histories`: ``times_s``,
    ``d_norm_m`` (and ``v_norm_m_s``).
    """
    d = _flat(d)
    times = _times(times, len(d))
    nd = np.linalg.norm(d, axis=1)
    out = {
        "settling_time_s": settling_time(times, d, fraction),
        "settled": bool(nd[-1] <= fraction * nd[0]),
        "overshoot": overshoot(d),
        "oscillations": oscillations(d, tol),
        "d0_norm_m": float(nd[0]),
        "final_d_norm_m": float(nd[-1]),
        "peak_d_norm_m": float(nd.max()),
        "duration_s": float(times[-1] - times[0]),
        "fraction": float(fraction),
        "tol": float(tol),
    }
    nv = None
    if v is not None:
        v = _flat(v, "v")
        if len(v) != len(d):
            raise ValueError(f"v has {len(v)} samples but d has {len(d)}")
        nv = np.linalg.norm(v, axis=1)
        out["peak_v_norm_m_s"] = float(nv.max())
        out["final_v_norm_m_s"] = float(nv[-1])
    if u is not None:
        u = np.asarray(u, dtype=np.float64).reshape(len(d), -1)
        if u.size:
            out["peak_abs_u_N"] = float(np.abs(u).max())
            out["mean_abs_u_N"] = float(np.abs(u).mean())
            if u0 is not None:
                du = u - np.asarray(u0, dtype=np.float64).reshape(1, -1)
                out["peak_abs_du_N"] = float(np.abs(du).max())
                out["mean_abs_du_N"] = float(np.abs(du).mean())
        else:
            out["peak_abs_u_N"] = 0.0
            out["mean_abs_u_N"] = 0.0
    if histories:
        out["times_s"] = times.tolist()
        out["d_norm_m"] = nd.tolist()
        if nv is not None:
            out["v_norm_m_s"] = nv.tolist()
    return out


def trajectory_summary(trajectory, x_eq, *, v_eq=None, **kwargs) -> dict:
    """`summary` of a `warpsoft.sim.trajectory.Trajectory` about the equilibrium positions `x_eq` (N, 3).

    d = positions - x_eq, v = velocities (- v_eq if given), u = tensions.
    """
    x_eq = np.asarray(x_eq, dtype=np.float64).reshape(1, -1, 3)
    if x_eq.shape[1] != trajectory.num_nodes:
        raise ValueError(f"x_eq has {x_eq.shape[1]} nodes; the trajectory has {trajectory.num_nodes}")
    v = trajectory.velocities
    if v_eq is not None:
        v = v - np.asarray(v_eq, dtype=np.float64).reshape(1, -1, 3)
    return summary(trajectory.times, trajectory.positions - x_eq, v, trajectory.tensions, **kwargs)


def decay_rate(times, V, band=(1e-8, 1e-2), min_samples=5):
    """The measured decay rate [1/s] of a Lyapunov function along a run: minus the least-squares
    slope of log V(t) over the samples with V / V(0) inside `band` (the linear-regime tail: past
    the large initial motion, above the round-off floor). None when fewer than `min_samples` samples
    lie in the band (the run did not decay that far, or decayed in a few steps)."""
    times = np.asarray(times, dtype=np.float64).ravel()
    V = np.asarray(V, dtype=np.float64).ravel()
    if V.size != times.size or V.size == 0 or not V[0] > 0:
        return None
    r = V / V[0]
    keep = (r >= band[0]) & (r <= band[1]) & np.isfinite(r)
    if int(keep.sum()) < min_samples:
        return None
    slope = np.polyfit(times[keep], np.log(r[keep]), 1)[0]
    return float(-slope)


# ----------------------------------------------------------------------------- tracking
def _window(times, values, start, end, what):
    times = np.asarray(times, dtype=np.float64).ravel()
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size != times.size:
        raise ValueError(f"{what}: {values.size} values for {times.size} times")
    if not end > start:
        raise ValueError(f"{what}: the window [{start}, {end}] s is empty; give start < end")
    keep = (times >= start - 1e-12) & (times <= end + 1e-12)
    if not keep.any():
        raise ValueError(f"{what}: no sample in [{start:g}, {end:g}] s (the record spans [{times[0]:g}, "
                         f"{times[-1]:g}] s)")
    return times[keep], values[keep]


def band_settling_time(times, error, tol, start, end):
    """The settling time [s, from `start`] of an error history (T,) [m] into the band
    error <= tol over the window [start, end]: the first sample time after which every sample
    of the window is within the band, minus `start` (0 if all are). None when the window's last
    sample is outside the band (it did not settle within the window)."""
    if not tol > 0:
        raise ValueError(f"band_settling_time: tol must be positive; got {tol}")
    t, e = _window(times, error, start, end, "band_settling_time")
    out = np.flatnonzero(e > tol)
    if out.size == 0:
        return 0.0
    if out[-1] == len(e) - 1:
        return None
    return float(t[out[-1] + 1] - start)


def window_mean(times, values, start, end):
    """The mean of the samples (T,) in the window [start, end] [s] (evenly spaced samples)."""
    return float(np.mean(_window(times, values, start, end, "window_mean")[1]))


def window_rms(times, values, start, end):
    """The root mean square of the samples (T,) in the window [start, end] [s]."""
    v = _window(times, values, start, end, "window_rms")[1]
    return float(np.sqrt(np.mean(v ** 2)))
