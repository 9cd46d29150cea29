"""Figures of the experiment, written as PNG with matplotlib's Agg renderer.

No display is needed and pyplot's global state is not touched (figures are
``matplotlib.figure.Figure`` objects rendered by the Agg canvas), so these are
safe to call from scripts, tests and worker threads.

A *run* is a mapping (or a `warpsoft.sim.trajectory.Trajectory`, where it makes
sense) keyed by a display name; the accepted keys are listed per function.
Displacements are plotted in millimetres and velocities in mm/s for
readability; the inputs are SI (metres, m/s, newtons).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["plot_norms", "plot_reduced_states", "plot_tensions", "plot_captured_energy", "plot_tracking_path",
           "plot_tracking_error"]

_MM = 1e3


def _figure(nrows=1, ncols=1, *, width=7.0, row_height=2.6, sharex=True):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, max(2.8, row_height * nrows + 0.8)), layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig, path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(os.fspath(path))
    if path.suffix.lower() != ".png":
        raise ValueError(f"cannot write {str(path)!r}: the figures are PNG, give a .png path")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot write {str(path)!r}: the folder {str(folder.resolve())!r} does not exist")
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120, format="png")
    return path


def _get(run, *keys):
    """The first present key's value (as an array), or None."""
    for k in keys:
        if isinstance(run, dict):
            if k in run and run[k] is not None:
                return np.asarray(run[k], dtype=np.float64)
        elif getattr(run, k, None) is not None:
            return np.asarray(getattr(run, k), dtype=np.float64)
    return None


def _norm_history(run, norm_key, hist_key):
    h = _get(run, norm_key)
    if h is not None:
        return h.reshape(-1)
    x = _get(run, hist_key)
    if x is None:
        return None
    return np.linalg.norm(x.reshape(x.shape[0], -1), axis=1)


def _check_runs(runs, what):
    if not runs:
        raise ValueError(f"{what}: no runs to plot (give a dict name -> run)")


def _times(run, name, n=None):
    t = _get(run, "times")
    if t is None:
        raise ValueError(f"run {name!r} has no 'times'")
    t = t.reshape(-1)
    if n is not None and len(t) != n:
        raise ValueError(f"run {name!r}: 'times' has {len(t)} samples but the data has {n}")
    return t


def plot_norms(runs: dict, path, *, log: bool = False, title: str | None = None) -> Path:
    """||d(t)|| and ||v(t)|| against time, all runs on shared axes (two panels).

    Each run: ``times`` (T,) [s] and ``d_norm`` (T,) [m] (or ``d`` (T, ...)
    to take the norm of) and optionally ``v_norm`` [m/s] (or ``v``).
    `log` uses a logarithmic y axis (decay rates read as slopes).
    """
    _check_runs(runs, "plot_norms")
    has_v = any(_norm_history(r, "v_norm", "v") is not None for r in runs.values())
    fig, axes = _figure(2 if has_v else 1, 1)
    ax_d = axes[0, 0]
    ax_v = axes[1, 0] if has_v else None
    for name, run in runs.items():
        dn = _norm_history(run, "d_norm", "d")
        if dn is None:
            raise ValueError(f"run {name!r} has neither 'd_norm' nor 'd'")
        t = _times(run, name, len(dn))
        (line,) = ax_d.plot(t, dn * _MM, label=str(name))
        vn = _norm_history(run, "v_norm", "v")
        if ax_v is not None and vn is not None:
            ax_v.plot(_times(run, name, len(vn)), vn * _MM, color=line.get_color(), label=str(name))
    ax_d.set_ylabel(r"$\|d(t)\|$ [mm]")
    if ax_v is not None:
        ax_v.set_ylabel(r"$\|v(t)\|$ [mm/s]")
    for ax in axes[:, 0]:
        ax.grid(True, alpha=0.3)
        if log:
            ax.set_yscale("log")
    axes[-1, 0].set_xlabel("time [s]")
    ax_d.legend(loc="best")
    ax_d.set_title(title or "Displacement and velocity norms")
    return _save(fig, path)


def plot_reduced_states(runs: dict, path, *, title: str | None = None) -> Path:
    """The reduced state xi_r = W^T (x - x_eq) against time, one row of panels per run.

    Each run: ``times`` (T,) and either ``xi_d`` (T, r) [m] and/or ``xi_v``
    (T, r) [m/s] (the displacement and velocity blocks of a
    structure-preserving basis with orthonormal columns: plotted in mm and mm/s,
    one panel each), or ``xi`` (T, q) (all components in one panel, in the
    units of the basis). Optional ``labels``: one name per component.
    """
    _check_runs(runs, "plot_reduced_states")
    blocks = []
    for name, run in runs.items():
        xd, xv, xi = _get(run, "xi_d"), _get(run, "xi_v"), _get(run, "xi", "xi_r")
        if xd is None and xv is None and xi is None:
            raise ValueError(f"run {name!r} has none of 'xi_d', 'xi_v', 'xi'")
        panels = []
        if xd is not None or xv is not None:
            if xd is not None:
                panels.append((xd.reshape(len(xd), -1) * _MM, r"$\xi_d$ [mm]", "d"))
            if xv is not None:
                panels.append((xv.reshape(len(xv), -1) * _MM, r"$\xi_v$ [mm/s]", "v"))
        else:
            panels.append((xi.reshape(len(xi), -1), r"$\xi_r$ (reduced coordinates)", ""))
        blocks.append((name, run, panels))
    ncols = max(len(p) for _, _, p in blocks)
    fig, axes = _figure(len(blocks), ncols, width=5.0 * ncols if ncols > 1 else 7.0, row_height=2.4)
    for i, (name, run, panels) in enumerate(blocks):
        labels = run.get("labels") if isinstance(run, dict) else None
        for j in range(ncols):
            ax = axes[i, j]
            if j >= len(panels):
                ax.set_visible(False)
                continue
            data, ylabel, sub = panels[j]
            t = _times(run, name, len(data))
            for c in range(data.shape[1]):
                lab = labels[c] if labels is not None and c < len(labels) else (
                    rf"$\xi_{{{sub},{c + 1}}}$" if sub else rf"$\xi_{{{c + 1}}}$"
                )
                ax.plot(t, data[:, c], label=lab, linewidth=1.2)
            ax.set_ylabel(ylabel)
            ax.set_title(str(name), fontsize="medium")
            ax.grid(True, alpha=0.3)
            if data.shape[1] <= 12:
                ax.legend(loc="upper right", fontsize="x-small", ncols=min(3, data.shape[1]))
    for j in range(ncols):
        axes[-1, j].set_xlabel("time [s]")
    fig.suptitle(title or r"Reduced states $\xi_r = W^T (x - x_{eq})$")
    return _save(fig, path)


def plot_tensions(runs: dict, path, *, title: str | None = None) -> Path:
    """Cable tensions against time: one panel per cable, the runs overlaid.

    Each run: ``times`` (T,) [s] and ``tensions`` (or ``u``) (T, m) [N], or a
    `Trajectory`; optional ``cable_names`` (the first run that has them names
    the panels).
    """
    _check_runs(runs, "plot_tensions")
    data, names, m = [], None, 0
    for name, run in runs.items():
        u = _get(run, "tensions", "u")
        if u is None:
            raise ValueError(f"run {name!r} has neither 'tensions' nor 'u'")
        u = u.reshape(len(u), -1)
        t = _times(run, name, len(u))
        data.append((name, t, u))
        m = max(m, u.shape[1])
        cn = run.get("cable_names") if isinstance(run, dict) else getattr(run, "cable_names", None)
        if names is None and cn is not None and len(cn):
            names = [str(c) for c in cn]
    if m == 0:
        raise ValueError("plot_tensions: the runs have no cables (tensions with 0 columns)")
    fig, axes = _figure(m, 1, row_height=2.0)
    colors = {}
    for c in range(m):
        ax = axes[c, 0]
        for name, t, u in data:
            if c < u.shape[1]:
                (line,) = ax.plot(t, u[:, c], label=str(name), color=colors.get(name))
                colors[name] = line.get_color()
        label = names[c] if names is not None and c < len(names) else f"cable {c}"
        ax.set_ylabel(f"{label}\ntension [N]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best")
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title(title or "Cable tensions")
    return _save(fig, path)


def plot_captured_energy(singular_values_v, singular_values_d, path, *, r=None,
                         title: str | None = None) -> Path:
    """POD: the snapshot energy captured by the first k modes, for the velocity and displacement blocks.

    Captured energy = ``sum_{i<=k} s_i^2 / sum_i s_i^2`` (left panel, %); the
    normalised singular values ``s_k / s_1`` (right panel, log scale). `r`
    marks the chosen reduced order: one int, or (r_v, r_d).
    """
    sv = {"velocity": np.asarray(singular_values_v, dtype=np.float64).reshape(-1),
          "displacement": np.asarray(singular_values_d, dtype=np.float64).reshape(-1)}
    for k, s in sv.items():
        if s.size == 0 or not np.all(np.isfinite(s)) or np.any(s < 0) or s.max() == 0:
            raise ValueError(f"{k} singular values must be finite, non-negative and not all zero")
    rs = dict(zip(sv, r)) if isinstance(r, (tuple, list)) else {k: r for k in sv}  # one r, or (r_v, r_d)
    fig, axes = _figure(1, 2, width=10.0, sharex=False)
    ax_e, ax_s = axes[0, 0], axes[0, 1]
    for label, s in sv.items():
        r = rs[label]
        s = np.sort(s)[::-1]
        k = np.arange(1, len(s) + 1)
        energy = np.cumsum(s**2) / np.sum(s**2)
        (line,) = ax_e.plot(k, 100 * energy, marker="o", markersize=3, label=label)
        pos = s > 0
        ax_s.semilogy(k[pos], s[pos] / s[0], marker="o", markersize=3, color=line.get_color(), label=label)
        if r is not None and 1 <= r <= len(s):
            ax_e.annotate(f"{100 * energy[r - 1]:.2f}%", (r, 100 * energy[r - 1]), textcoords="offset points",
                          xytext=(6, -12 if label == "velocity" else 4), fontsize="small", color=line.get_color())
        if r is not None:
            for ax in (ax_e, ax_s):
                ax.axvline(r, color=line.get_color(), linestyle="--", linewidth=1,
                           label=f"r = {r} ({label})" if ax is ax_e else None)
    ax_e.set_xlabel("number of modes k")
    ax_e.set_ylabel("captured energy [%]")
    ax_e.set_title("Captured snapshot energy")
    ax_s.set_xlabel("mode index k")
    ax_s.set_ylabel(r"$\sigma_k / \sigma_1$")
    ax_s.set_title("Normalised singular values")
    for ax in (ax_e, ax_s):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_tracking_path(runs: dict, path, *, targets=None, reference=None, groups=None, labels=("e1", "e2"),
                       title: str | None = None) -> Path:
    """The effector's path in a plane (two coordinates, e.g. across the tip's axis) against
    its targets: one panel per group of runs.

    Each run: ``coords`` (T, 2) [m]. targets: (W, 2) [m] (drawn as numbered crosses);
    reference: (P, 2) [m] a path drawn as a dashed line (e.g. the circle). groups: {panel title:
    [run names]} (default one panel with every run). labels: the coordinates' names.
    """
    _check_runs(runs, "plot_tracking_path")
    groups = groups or {"": list(runs)}
    for g, names in groups.items():
        missing = [n for n in names if n not in runs]
        if missing:
            raise ValueError(f"plot_tracking_path: group {g!r} names runs {missing} that are not given")
    fig, axes = _figure(1, len(groups), width=5.0 * len(groups), row_height=4.6, sharex=False)
    for ax, (g, names) in zip(axes[0], groups.items()):
        if reference is not None:
            r = np.asarray(reference, dtype=np.float64).reshape(-1, 2) * _MM
            ax.plot(r[:, 0], r[:, 1], "k--", lw=0.8, label="reference path")
        for name in names:
            c = _get(runs[name], "coords")
            if c is None:
                raise ValueError(f"run {name!r} has no 'coords' (T, 2)")
            c = c.reshape(len(c), -1)[:, :2] * _MM
            ax.plot(c[:, 0], c[:, 1], lw=1.0, label=str(name))
        if targets is not None:
            tg = np.asarray(targets, dtype=np.float64).reshape(-1, 2) * _MM
            ax.plot(tg[:, 0], tg[:, 1], "kx", ms=8, mew=2, label="waypoints")
            for i, (x, y) in enumerate(tg):
                ax.annotate(str(i), (x, y), textcoords="offset points", xytext=(5, 5), fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{labels[0]} [mm]")
        ax.set_ylabel(f"{labels[1]} [mm]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7)
        if g:
            ax.set_title(g)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_tracking_error(runs: dict, path, *, marks=None, tol=None, title: str | None = None) -> Path:
    """The tracking error against time (log scale), runs overlaid.

    Each run: ``times`` (T,) [s] and ``error`` (T,) [m]. marks: times [s] drawn as vertical
    lines (e.g. the segments' starts); tol: a band [m] drawn as a horizontal line."""
    _check_runs(runs, "plot_tracking_error")
    fig, axes = _figure(1, 1, row_height=3.4)
    ax = axes[0, 0]
    for name, run in runs.items():
        e = _get(run, "error")
        if e is None:
            raise ValueError(f"run {name!r} has no 'error'")
        e = e.reshape(-1)
        t = _times(run, name, len(e))
        ax.plot(t, np.maximum(e, 1e-6) * _MM, lw=1.0, label=str(name))   # floor 1 um: zeros on a log axis
    for m in marks or ():
        ax.axvline(float(m), color="0.7", lw=0.6)
    if tol is not None:
        ax.axhline(float(tol) * _MM, color="k", ls=":", lw=1.0, label=f"{float(tol) * _MM:g} mm")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tracking error [mm]")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(loc="best", fontsize=7)
    ax.set_title(title or "Tracking error")
    return _save(fig, path)
