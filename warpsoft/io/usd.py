"""USD export of a recorded simulation, for offline rendering.

`write(trajectory, "run.usda")` (or ``.usdc``, binary) writes one stage::

    /<name>                  Xform, the stage's defaultPrim, kind = component
        surface              Mesh: the boundary triangles of the tet mesh
        fixed                Points: the fixed (Dirichlet) nodes
        cables               Xform
            <cable name>     BasisCurves (linear, one curve): the cable's routing points
        markers              Xform (only with `markers=`)
            <marker name>    Points: given points (targets, references), static or per sample

Stage metadata: ``upAxis``, ``metersPerUnit``, ``timeCodesPerSecond`` =
``framesPerSecond`` = `fps`, ``startTimeCode`` / ``endTimeCode``, a comment and
``customLayerData["warpsoft"]`` (version, dt, fps, the simulation start time,
the sampling rule, ...).

Frames
------
Time code ``k`` is the simulation time ``times[0] + k / fps`` (see
`sample_frames`). The frames run from ``k = 0`` to the last ``k`` whose time is
within the trajectory (``floor(duration * fps)``), or over `frame_range`. The
positions at a frame are the **linear interpolation** between the two
simulation samples that bracket its time (``interpolation="nearest"`` takes the
closer sample instead); a frame that falls on a sample takes that sample
exactly. Points are stored as float3 (float32), so they match the trajectory to
float32 precision.

Surface mesh
------------
Only the nodes that the boundary triangles use are written (in increasing node
order: `surface_node_map` gives the trajectory node of each mesh vertex), and
the triangle indices are remapped to them. Topology (``faceVertexCounts``,
``faceVertexIndices``) is written once, as default values; ``points`` and
``extent`` have one time sample per frame. ``orientation = rightHanded``:
the trajectory's triangles are outward with counter-clockwise vertex order, so
their right-hand normals point out of the body. ``subdivisionScheme = none``
(a polygonal FEM surface, not a subdivision cage). A constant
``primvars:displayColor`` and a vertex ``primvars:fixed`` (int: 1 on fixed
nodes that lie on the surface, else 0) are written.

Fixed region
------------
The fixed nodes are a ``UsdGeom.Points`` prim ``/<name>/fixed`` (all fixed
nodes, interior ones included) with per-point widths (1% of the surface's
bounding-box diagonal) and a red displayColor.
Its points are **static** (a default value, no time samples) when the fixed
nodes do not move over the trajectory (the usual case), time-sampled like the
surface otherwise. The prim is omitted when there are no fixed nodes.

Cables
------
One ``UsdGeom.BasisCurves`` prim per cable (``type = linear``, a single curve
through its routing points, pull point included), named after
``trajectory.cable_names`` (made valid USD identifiers), with time-sampled
points and extent, constant ``widths`` and, when the trajectory has one tension
per cable, a time-sampled constant ``primvars:tension`` [N] sampled like the
points. Cables with fewer than two points are skipped.

Markers
-------
``markers={"targets": (k, 3), "reference": (T, k, 3), ...}`` adds one ``UsdGeom.Points`` prim
per entry under ``/<name>/markers`` (e.g. a tracking experiment's targets, apart from the
robot): a (k, 3) array [m] is static (a default value), a (T, k, 3) array gives the points at
the trajectory's T samples and is resampled at the frames like the surface. Widths 1.5% of the
surface's bounding-box diagonal, a constant displayColor (`marker_colors` per name, default
green), ``customData["warpsoft:marker"]`` = the name.

Units: the trajectory is in metres; points are written in stage units, i.e.
divided by `meters_per_unit` (``meters_per_unit=0.01`` writes centimetres).
`up_axis` is metadata only: coordinates are written as they are, so give the
simulation's up axis.

One concept, the USD file of a run (writing, reading back, validating), in one module (~650
lines): the three share the stage layout described above.
"""
from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

from warpsoft.errors import MissingFolderError, USDExportError
from warpsoft.sim.trajectory import Trajectory

__all__ = [
    "USDExportError",
    "MissingFolderError",
    "write",
    "read_points",
    "surface_node_map",
    "sample_frames",
    "frame_codes",
    "validate",
]

_EXTENSIONS = (".usda", ".usdc")
_SURFACE_COLOR = (0.85, 0.55, 0.35)
_FIXED_COLOR = (0.8, 0.1, 0.1)
_CABLE_COLOR = (0.1, 0.2, 0.8)
_MARKER_COLOR = (0.1, 0.7, 0.2)


# ---------------------------------------------------------------------------
# frames


def frame_codes(trajectory: Trajectory, fps: float = 60.0, frame_range=None) -> np.ndarray:
    """The integer time codes that `write` exports.

    By default ``0 .. floor(duration * fps)`` (all frames whose time
    ``times[0] + k / fps`` lies within the trajectory). `frame_range` =
    ``(first, last)`` (inclusive integer time codes) selects a sub-range; it
    must lie within those.
    """
    fps = _check_fps(fps)
    times = _check_times(trajectory)
    duration = float(times[-1] - times[0])
    # Tolerance so that a frame landing on the last sample up to round-off counts.
    last = int(math.floor(duration * fps + 1e-6))
    if frame_range is None:
        return np.arange(0, last + 1, dtype=np.int64)
    try:
        first_k, last_k = (int(v) for v in frame_range)
        if (first_k, last_k) != tuple(frame_range):
            raise ValueError
    except (TypeError, ValueError):
        raise USDExportError(
            f"frame_range must be a pair of integer time codes (first, last); got {frame_range!r}"
        ) from None
    if not (0 <= first_k <= last_k <= last):
        raise USDExportError(
            f"frame_range {frame_range!r} is outside the trajectory's frames 0..{last} at {fps:g} fps "
            f"(duration {duration:g} s from t = {times[0]:g} s); give 0 <= first <= last <= {last}"
        )
    return np.arange(first_k, last_k + 1, dtype=np.int64)


def _interp_weights(times: np.ndarray, t: np.ndarray, interpolation: str):
    """Indices i0, i1 and weights w so that x(t) = (1 - w) x[i0] + w x[i1]."""
    T = len(times)
    if T == 1:
        z = np.zeros(len(t), dtype=np.int64)
        return z, z, np.zeros(len(t))
    t = np.clip(t, times[0], times[-1])
    i1 = np.searchsorted(times, t, side="left")
    i1 = np.clip(i1, 1, T - 1)
    i0 = i1 - 1
    w = (t - times[i0]) / (times[i1] - times[i0])
    w = np.clip(w, 0.0, 1.0)
    # Snap frames that land on a sample (up to round-off) onto it exactly.
    span = times[i1] - times[i0]
    w[np.abs(w * span) <= 1e-9 * max(span.max(), 1.0)] = 0.0
    w[np.abs((1.0 - w) * span) <= 1e-9 * max(span.max(), 1.0)] = 1.0
    if interpolation == "nearest":
        w = (w > 0.5).astype(np.float64)
    return i0, i1, w


def _interp(values: np.ndarray, i0, i1, w) -> np.ndarray:
    shape = (len(w),) + (1,) * (values.ndim - 1)
    w = w.reshape(shape)
    return (1.0 - w) * values[i0] + w * values[i1]


def sample_frames(trajectory: Trajectory, fps: float = 60.0, frame_range=None, interpolation: str = "linear"):
    """The frames `write` exports: ``(codes (K,), times (K,) [s], positions (K, N, 3) [m])``.

    ``times[k] = trajectory.times[0] + codes[k] / fps``; positions are
    interpolated between the bracketing simulation samples (``"linear"``) or
    taken from the nearer one (``"nearest"``).
    """
    _check_interpolation(interpolation)
    codes = frame_codes(trajectory, fps, frame_range)
    t = trajectory.times[0] + codes / float(fps)
    i0, i1, w = _interp_weights(trajectory.times, t, interpolation)
    return codes, t, _interp(trajectory.positions, i0, i1, w)


def surface_node_map(trajectory: Trajectory) -> np.ndarray:
    """(n_s,) trajectory node index of each vertex of the exported surface mesh.

    ``read_points(path)[1][k] ~= positions_at_frame_k[surface_node_map(traj)]``.
    """
    surface = np.asarray(trajectory.surface, dtype=np.int64).reshape(-1, 3)
    return np.unique(surface.ravel())


# ---------------------------------------------------------------------------
# checks


def _check_fps(fps) -> float:
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise USDExportError(f"fps must be a positive number of frames per second; got {fps!r}") from None
    if not (math.isfinite(fps) and fps > 0):
        raise USDExportError(f"fps must be a positive number of frames per second; got {fps!r}")
    return fps


def _check_interpolation(interpolation):
    if interpolation not in ("linear", "nearest"):
        raise USDExportError(f"interpolation must be 'linear' or 'nearest'; got {interpolation!r}")


def _check_times(trajectory: Trajectory) -> np.ndarray:
    times = np.asarray(trajectory.times, dtype=np.float64)
    if times.ndim != 1 or len(times) == 0:
        raise USDExportError(
            "the trajectory has zero frames (times is empty): nothing to export; "
            "run the simulation for at least one step"
        )
    if not np.all(np.isfinite(times)):
        bad = int(np.flatnonzero(~np.isfinite(times))[0])
        raise USDExportError(f"trajectory.times[{bad}] is {times[bad]}: sample times must be finite")
    if len(times) > 1:
        dts = np.diff(times)
        if np.any(dts <= 0):
            bad = int(np.flatnonzero(dts <= 0)[0])
            raise USDExportError(
                f"trajectory.times must be strictly increasing; times[{bad}] = {times[bad]:g} s "
                f"and times[{bad + 1}] = {times[bad + 1]:g} s"
            )
    return times


def _check_path(path) -> Path:
    path = Path(os.fspath(path))
    ext = path.suffix.lower()
    if ext not in _EXTENSIONS:
        raise USDExportError(
            f"cannot write {str(path)!r}: the extension must be .usda (text) or .usdc (binary); got "
            f"{ext or 'no extension'!r}"
        )
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        what = "is not a folder" if folder.exists() else "does not exist"
        raise MissingFolderError(
            f"cannot write {str(path)!r}: the folder {str(folder.resolve())!r} {what}; create it first"
        )
    if path.is_dir():
        raise USDExportError(f"cannot write {str(path)!r}: it is a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise USDExportError(f"cannot write {str(path)!r}: the folder {str(folder.resolve())!r} is not writable; "
                             "pick another folder or change its permissions")
    return path


def _check_range(trajectory: Trajectory, scale: float, samples):
    """USDExportError for positions of the exported `samples` beyond what float32 USD points
    hold (they would become inf)."""
    limit = float(np.finfo(np.float32).max)
    times = trajectory.times
    for what, arr in [("positions", trajectory.positions)] + [
            (f"cable_paths[{c}]", np.asarray(p)) for c, p in enumerate(trajectory.cable_paths)]:
        big = np.abs(arr[samples]) * scale > limit
        if big.any():
            j, i, _ = (int(v) for v in np.argwhere(big)[0])
            k = int(samples[j])
            point = "node" if what == "positions" else "point"
            raise USDExportError(
                f"trajectory.{what} at sample {k} (t = {times[k]:g} s), {point} {i}, is {arr[k, i].tolist()} m: beyond "
                f"the float32 range ({limit:.3g}) that USD points hold (it would be written as inf); the simulation "
                "ran away there: export the samples before it (frame_range) or fix the run"
            )


def _check_trajectory(trajectory: Trajectory):
    if not isinstance(trajectory, Trajectory):
        raise USDExportError(f"expected a warpsoft.sim.trajectory.Trajectory; got {type(trajectory).__name__}")
    times = _check_times(trajectory)
    T, N = trajectory.positions.shape[:2]
    surface = np.asarray(trajectory.surface, dtype=np.int64).reshape(-1, 3)
    if len(surface) == 0:
        raise USDExportError("the trajectory has no surface triangles (trajectory.surface is empty): nothing to render")
    if surface.min() < 0 or surface.max() >= N:
        bad = int(np.flatnonzero((surface < 0).any(1) | (surface >= N).any(1))[0])
        raise USDExportError(
            f"surface triangle {bad} = {surface[bad].tolist()} indexes a node outside 0..{N - 1}"
        )
    fixed = np.asarray(trajectory.fixed_nodes, dtype=np.int64).reshape(-1)
    if len(fixed) and (fixed.min() < 0 or fixed.max() >= N):
        bad = int(fixed[(fixed < 0) | (fixed >= N)][0])
        raise USDExportError(f"fixed node {bad} is outside 0..{N - 1}")
    finite = np.isfinite(trajectory.positions).reshape(T, -1).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise USDExportError(
            f"trajectory.positions at sample {bad} (t = {times[bad]:g} s) is not finite: the simulation diverged there"
        )
    for c, p in enumerate(trajectory.cable_paths):
        p = np.asarray(p)
        if p.ndim != 3 or p.shape[0] != T or p.shape[2] != 3:
            raise USDExportError(
                f"trajectory.cable_paths[{c}] must have shape (T = {T}, k, 3); got {p.shape}"
            )
        if not np.all(np.isfinite(p)):
            raise USDExportError(f"trajectory.cable_paths[{c}] has non-finite points")
    return surface, fixed


# ---------------------------------------------------------------------------
# writing


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("warpsoft")
    except Exception:  # not installed: read the source tree's pyproject
        try:
            import tomllib

            with open(Path(__file__).resolve().parents[1] / "pyproject.toml", "rb") as f:
                return str(tomllib.load(f)["project"]["version"])
        except Exception:
            return "unknown"


def _json_scalars(d: dict) -> dict:
    """The entries of `d` that are plain scalars/strings (for customLayerData)."""
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, (bool, np.bool_)):
            out[str(k)] = bool(v)
        elif isinstance(v, (int, np.integer)) and abs(int(v)) < 2**31:
            out[str(k)] = int(v)
        elif isinstance(v, (float, np.floating)) and math.isfinite(float(v)):
            out[str(k)] = float(v)
        elif isinstance(v, str) and len(v) < 1000:
            out[str(k)] = v
    return out


def _unique_names(names, count):
    from pxr import Tf

    out, seen = [], set()
    for i in range(count):
        base = Tf.MakeValidIdentifier(str(names[i])) if i < len(names) and str(names[i]) else f"cable_{i}"
        name, j = base, 1
        while name in seen or name in ("surface", "fixed"):
            name, j = f"{base}_{j}", j + 1
        seen.add(name)
        out.append(name)
    return out


def _extent(pts32: np.ndarray, half_width: float = 0.0):
    from pxr import Gf, Vt

    lo = pts32.min(axis=0).astype(np.float64) - half_width
    hi = pts32.max(axis=0).astype(np.float64) + half_width
    # Round outwards in float32 so the stored extent contains the stored points.
    lo32 = np.nextafter(lo.astype(np.float32), np.float32(-np.inf)) if half_width else lo.astype(np.float32)
    hi32 = np.nextafter(hi.astype(np.float32), np.float32(np.inf)) if half_width else hi.astype(np.float32)
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo32)), Gf.Vec3f(*map(float, hi32))])


def write(
    trajectory: Trajectory,
    path,
    *,
    fps: float = 60.0,
    name: str = "robot",
    up_axis: str = "Z",
    meters_per_unit: float = 1.0,
    frame_range=None,
    interpolation: str = "linear",
    cable_width: float | None = None,
    color=_SURFACE_COLOR,
    markers: dict | None = None,
    marker_colors: dict | None = None,
) -> Path:
    """Write `trajectory` as a USD stage at `path` (``.usda`` text or ``.usdc`` binary).

    Args:
        trajectory: the recorded simulation.
        path: output file; its folder must exist.
        fps: frames per second of the export (also timeCodesPerSecond).
        name: name of the root Xform (the defaultPrim), a valid identifier.
        up_axis: ``"Y"`` or ``"Z"`` (metadata; coordinates are not rotated).
        meters_per_unit: stage unit in metres; points are divided by it.
        frame_range: ``(first, last)`` inclusive integer time codes to write
            (default: all frames within the trajectory, see `frame_codes`).
        interpolation: ``"linear"`` (default) or ``"nearest"`` sampling of
            the simulation samples at the frame times.
        cable_width: cable curve width in metres (default: 0.5% of the
            diagonal of the surface's bounding box at the first frame).
        color: the surface's displayColor (linear RGB in [0, 1]).
        markers: {name: points [m]}, each (k, 3) (static) or (T, k, 3) (one set per trajectory
            sample), written as Points prims under ``/<name>/markers`` (module docstring).
        marker_colors: {name: RGB} for the markers (default green).

    Returns:
        The written path.

    Raises:
        USDExportError: zero frames, bad extension, bad arguments or a
            trajectory that cannot be rendered (non-finite positions, ...).
        MissingFolderError: the output folder does not exist.
    """
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, Vt

    path = _check_path(path)
    surface, fixed = _check_trajectory(trajectory)
    fps = _check_fps(fps)
    _check_interpolation(interpolation)
    if up_axis not in ("Y", "Z", "y", "z"):
        raise USDExportError(f"up_axis must be 'Y' or 'Z'; got {up_axis!r}")
    up_axis = up_axis.upper()
    try:
        meters_per_unit = float(meters_per_unit)
    except (TypeError, ValueError):
        meters_per_unit = float("nan")
    if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise USDExportError(f"meters_per_unit must be a positive number; got {meters_per_unit!r}")
    if not isinstance(name, str) or not Sdf.Path.IsValidIdentifier(name):
        raise USDExportError(f"name must be a valid USD prim name (letters, digits, '_', not starting with a digit); got {name!r}")

    marker_arrays = {}
    for mname, pts_ in (markers or {}).items():
        if not isinstance(mname, str) or not Sdf.Path.IsValidIdentifier(mname):
            raise USDExportError(f"marker name {mname!r} is not a valid USD prim name (letters, digits, '_')")
        try:
            a = np.asarray(pts_, dtype=np.float64)
        except (TypeError, ValueError):
            raise USDExportError(f"marker {mname!r}: points must be an array of numbers") from None
        T_ = len(trajectory.times)
        if not (a.ndim == 2 and a.shape[1] == 3 or a.ndim == 3 and a.shape[0] == T_ and a.shape[2] == 3) or \
                a.shape[-2] == 0:
            raise USDExportError(f"marker {mname!r}: points must be (k, 3) (static) or ({T_}, k, 3) (one set per "
                                 f"trajectory sample) [m]; got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise USDExportError(f"marker {mname!r}: points must be finite")
        marker_arrays[mname] = a

    if cable_width is not None:
        try:
            ok = math.isfinite(float(cable_width)) and float(cable_width) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise USDExportError(f"cable_width must be a positive length in metres; got {cable_width!r}")

    times = trajectory.times
    codes = frame_codes(trajectory, fps, frame_range)
    t_frames = times[0] + codes / fps
    i0, i1, w = _interp_weights(times, t_frames, interpolation)
    scale = 1.0 / meters_per_unit
    _check_range(trajectory, scale, np.unique(np.concatenate([np.ravel(i0), np.ravel(i1)])))

    node_map = surface_node_map(trajectory)
    remap = np.searchsorted(node_map, surface)
    surf_pts = _interp(trajectory.positions[:, node_map, :], i0, i1, w) * scale
    surf_pts32 = np.ascontiguousarray(surf_pts, dtype=np.float32)

    stage = Usd.Stage.CreateInMemory()
    layer = stage.GetRootLayer()
    root = UsdGeom.Xform.Define(stage, f"/{name}")
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_axis == "Y" else UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(float(codes[0]))
    stage.SetEndTimeCode(float(codes[-1]))
    version = _version()
    layer.comment = (
        f"Written by warpsoft {version}: soft-robot simulation, {len(times)} samples "
        f"(dt = {trajectory.dt:g} s) resampled at {fps:g} fps ({interpolation}); "
        f"time code k <-> t = {times[0]:g} s + k / {fps:g}."
    )
    meta = {
        "generator": "warpsoft",
        "version": version,
        "dt": float(trajectory.dt),
        "fps": fps,
        "t0": float(times[0]),
        "t_end": float(times[-1]),
        "num_samples": int(len(times)),
        "num_nodes": int(trajectory.num_nodes),
        "num_frames": int(len(codes)),
        "interpolation": interpolation,
        "time_code_rule": "t = t0 + code / fps",
        "units": "SI: positions in metres before division by metersPerUnit; tensions in newtons",
        "cable_names": json.dumps([str(n) for n in trajectory.cable_names]),
    }
    info = _json_scalars(trajectory.info)
    if info:
        meta["info"] = info
    layer.customLayerData = {"warpsoft": meta}

    # -- surface mesh ----------------------------------------------------
    mesh = UsdGeom.Mesh.Define(stage, f"/{name}/surface")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(surface), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(remap.reshape(-1).astype(np.int32)))
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateDoubleSidedAttr(False)
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
        Vt.Vec3fArray([Gf.Vec3f(*map(float, color))])
    )
    fixed_flag = np.isin(node_map, fixed).astype(np.int32)
    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("fixed", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex).Set(
        Vt.IntArray.FromNumpy(fixed_flag)
    )
    points_attr = mesh.CreatePointsAttr()
    extent_attr = mesh.CreateExtentAttr()
    for k, code in enumerate(codes):
        tc = Usd.TimeCode(float(code))
        points_attr.Set(Vt.Vec3fArray.FromNumpy(surf_pts32[k]), tc)
        extent_attr.Set(_extent(surf_pts32[k]), tc)

    # -- fixed nodes -----------------------------------------------------
    diag = float(np.linalg.norm(surf_pts32[0].max(0) - surf_pts32[0].min(0)))
    if len(fixed):
        fpts = trajectory.positions[:, fixed, :] * scale
        moving = bool(np.any(fpts != fpts[:1]))
        pts = UsdGeom.Points.Define(stage, f"/{name}/fixed")
        width = max(0.01 * diag, 1e-6)
        # Per-point widths: UsdGeom's Points extent computation ignores constant ones.
        pts.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(len(fixed), width, dtype=np.float32)))
        pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        pts.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([Gf.Vec3f(*_FIXED_COLOR)])
        )
        pts.GetPrim().SetCustomDataByKey("warpsoft:nodeIndices", Vt.IntArray.FromNumpy(fixed.astype(np.int32)))
        pts.GetPrim().SetCustomDataByKey("warpsoft:static", not moving)
        p_attr, e_attr = pts.CreatePointsAttr(), pts.CreateExtentAttr()
        if moving:
            f32 = np.ascontiguousarray(_interp(fpts, i0, i1, w), dtype=np.float32)
            for k, code in enumerate(codes):
                tc = Usd.TimeCode(float(code))
                p_attr.Set(Vt.Vec3fArray.FromNumpy(f32[k]), tc)
                e_attr.Set(_extent(f32[k], 0.5 * width), tc)
        else:
            f32 = np.ascontiguousarray(fpts[0], dtype=np.float32)
            p_attr.Set(Vt.Vec3fArray.FromNumpy(f32))
            e_attr.Set(_extent(f32, 0.5 * width))

    # -- cables ----------------------------------------------------------
    n_cables = len(trajectory.cable_paths)
    if n_cables:
        UsdGeom.Xform.Define(stage, f"/{name}/cables")
        width = float(cable_width) / meters_per_unit if cable_width is not None else max(0.005 * diag, 1e-6)
        tensions = np.asarray(trajectory.tensions, dtype=np.float64).reshape(len(times), -1)
        with_tension = tensions.shape[1] == n_cables and np.all(np.isfinite(tensions))
        if with_tension:
            u_frames = _interp(tensions, i0, i1, w)
        for c, cname in enumerate(_unique_names(trajectory.cable_names, n_cables)):
            p = np.asarray(trajectory.cable_paths[c], dtype=np.float64)
            if p.shape[1] < 2:
                warnings.warn(f"cable {c} ({cname}) has {p.shape[1]} routing point(s): not exported (a curve needs 2)")
                continue
            curves = UsdGeom.BasisCurves.Define(stage, f"/{name}/cables/{cname}")
            curves.CreateTypeAttr(UsdGeom.Tokens.linear)
            curves.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
            curves.CreateCurveVertexCountsAttr(Vt.IntArray([int(p.shape[1])]))
            curves.CreateWidthsAttr(Vt.FloatArray([width]))
            curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            curves.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
                Vt.Vec3fArray([Gf.Vec3f(*_CABLE_COLOR)])
            )
            name_c = str(trajectory.cable_names[c]) if c < len(trajectory.cable_names) else cname
            curves.GetPrim().SetCustomDataByKey("warpsoft:cableName", name_c)
            curves.GetPrim().SetCustomDataByKey("warpsoft:cableIndex", c)
            c32 = np.ascontiguousarray(_interp(p, i0, i1, w) * scale, dtype=np.float32)
            p_attr, e_attr = curves.CreatePointsAttr(), curves.CreateExtentAttr()
            if with_tension:
                tv = UsdGeom.PrimvarsAPI(curves).CreatePrimvar(
                    "tension", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.constant
                )
                tv.GetAttr().SetCustomDataByKey("units", "N")
            for k, code in enumerate(codes):
                tc = Usd.TimeCode(float(code))
                p_attr.Set(Vt.Vec3fArray.FromNumpy(c32[k]), tc)
                e_attr.Set(_extent(c32[k], 0.5 * width), tc)
                if with_tension:
                    tv.Set(Vt.FloatArray([float(u_frames[k, c])]), tc)

    # -- markers ---------------------------------------------------------
    if marker_arrays:
        UsdGeom.Xform.Define(stage, f"/{name}/markers")
        width = max(0.015 * diag, 1e-6)
        for mname, a in marker_arrays.items():
            mp = UsdGeom.Points.Define(stage, f"/{name}/markers/{mname}")
            k = a.shape[-2]
            mp.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(k, width, dtype=np.float32)))
            mp.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
            rgb = (marker_colors or {}).get(mname, _MARKER_COLOR)
            mp.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, rgb))]))
            mp.GetPrim().SetCustomDataByKey("warpsoft:marker", mname)
            p_attr, e_attr = mp.CreatePointsAttr(), mp.CreateExtentAttr()
            if a.ndim == 2:
                m32 = np.ascontiguousarray(a * scale, dtype=np.float32)
                p_attr.Set(Vt.Vec3fArray.FromNumpy(m32))
                e_attr.Set(_extent(m32, 0.5 * width))
            else:
                m32 = np.ascontiguousarray(_interp(a, i0, i1, w) * scale, dtype=np.float32)
                for kk, code in enumerate(codes):
                    tc = Usd.TimeCode(float(code))
                    p_attr.Set(Vt.Vec3fArray.FromNumpy(m32[kk]), tc)
                    e_attr.Set(_extent(m32[kk], 0.5 * width), tc)

    # Write to a temporary file in the same folder, then move it into place,
    # so that a failure never leaves a truncated file behind.
    tmp = str(path.with_name(f".{path.stem}.{os.getpid()}.{id(stage):x}.tmp{path.suffix}"))
    try:
        try:
            ok = layer.Export(tmp)
        except Exception as exc:  # pxr.Tf.ErrorException: the folder is read-only, the disk full, ...
            detail = "; ".join(part.rsplit(" : ", 1)[-1].strip() for part in str(exc).strip().splitlines()
                               if part.strip()) or type(exc).__name__
            raise USDExportError(f"USD could not write {str(path)!r} ({detail}); check that its folder is writable "
                                 "and the disk has room") from None
        if not ok:
            raise USDExportError(f"USD could not write {str(path)!r}")
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise USDExportError(f"could not move the written file into place at {str(path)!r}: {exc}") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    # A layer of that path already open in this process would be stale.
    open_layer = Sdf.Layer.Find(str(path))
    if open_layer:
        open_layer.Reload(force=True)
    return path


# ---------------------------------------------------------------------------
# reading and checking


def read_points(path, prim: str | None = None):
    """Read the time-sampled points of a prim of a stage `write` wrote.

    Args:
        path: the ``.usda``/``.usdc`` file.
        prim: prim path (default ``/<defaultPrim>/surface``, i.e.
            ``/robot/surface`` for the default name).

    Returns:
        ``(times (K,) [s], points (K, n, 3) [m])``: the simulation times of the
        time codes (``t0 + code / timeCodesPerSecond``, t0 from the stage's
        warpsoft metadata, 0 if absent) and the points in metres (stage units
        times metersPerUnit), float64. A prim with static points gives K = 1 at
        the start time.
    """
    from pxr import Usd, UsdGeom

    path = Path(os.fspath(path))
    if not path.is_file():
        raise FileNotFoundError(f"no USD file at {str(path)!r}")
    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise USDExportError(f"USD could not open {str(path)!r}")
    if prim is None:
        dp = stage.GetDefaultPrim()
        if not dp:
            raise USDExportError(f"{str(path)!r} has no defaultPrim; pass prim= explicitly")
        prim = f"{dp.GetPath()}/surface"
    p = stage.GetPrimAtPath(prim)
    if not p or not p.IsA(UsdGeom.PointBased):
        found = [str(q.GetPath()) for q in stage.Traverse() if q.IsA(UsdGeom.PointBased)]
        raise USDExportError(f"{str(path)!r} has no point-based prim at {prim!r}; point-based prims: {found}")
    attr = UsdGeom.PointBased(p).GetPointsAttr()
    tcps = stage.GetTimeCodesPerSecond()
    meta = stage.GetRootLayer().customLayerData.get("warpsoft", {})
    t0 = float(meta.get("t0", 0.0))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    samples = attr.GetTimeSamples()
    if samples:
        codes = np.asarray(samples, dtype=np.float64)
        pts = np.stack([np.asarray(attr.Get(Usd.TimeCode(c)), dtype=np.float64) for c in samples])
    else:
        codes = np.array([stage.GetStartTimeCode()], dtype=np.float64)
        pts = np.asarray(attr.Get(), dtype=np.float64)[None]
    return t0 + codes / tcps, pts.reshape(len(codes), -1, 3) * mpu


def validate(path, *, strict: bool = False, all_time_samples: bool = False) -> list:
    """Check a USD file as ``usdchecker`` does; return the problems (empty: compliant).

    Uses the UsdValidation framework with every registered validator except
    the root-package one (what ``usdchecker`` runs in recent usd-core; 26.11
    has no Python ``UsdUtils.ComplianceChecker``), and the legacy
    ``UsdUtils.ComplianceChecker`` too where the installed usd-core still has it. Errors are always reported; warnings only with `strict`
    (``usdchecker --strict``). `all_time_samples` validates every time sample
    instead of the default time range usdchecker uses.

    Returns:
        A list of strings, one per problem.
    """
    from pxr import Gf, Usd, UsdUtils

    path = Path(os.fspath(path))
    if not path.is_file():
        raise FileNotFoundError(f"no USD file at {str(path)!r}")
    problems = []
    try:
        from pxr import UsdValidation
    except ImportError:  # older usd-core
        UsdValidation = None
    if UsdValidation is not None:
        registry = UsdValidation.ValidationRegistry()
        metadata = [m for m in registry.GetAllValidatorMetadata() if not str(m.name).endswith(":RootPackageValidator")]
        validators, seen = [], set()
        for m in metadata:
            if m.isSuite:
                contained = registry.GetOrLoadValidatorSuiteByName(m.name).GetContainedValidators()
            else:
                contained = [registry.GetOrLoadValidatorByName(m.name)]
            for v in contained:
                vname = str(v.GetMetadata().name)
                if vname not in seen and not vname.endswith(":RootPackageValidator"):
                    seen.add(vname)
                    validators.append(v)
        ctx = UsdValidation.ValidationContext(validators)
        stage = Usd.Stage.Open(str(path))
        if stage is None:
            return [f"USD could not open {str(path)!r}"]
        if all_time_samples:
            rng = UsdValidation.ValidationTimeRange(
                Gf.Interval(stage.GetStartTimeCode(), stage.GetEndTimeCode()), True
            )
            errors = ctx.Validate(stage, rng)
        else:
            errors = ctx.Validate(stage)
        for e in errors:
            etype = e.GetType()
            if etype == UsdValidation.ValidationErrorType.Error or (
                strict and etype == UsdValidation.ValidationErrorType.Warn
            ):
                problems.append(e.GetErrorAsString())
    checker_cls = getattr(UsdUtils, "ComplianceChecker", None)
    if checker_cls is not None:
        checker = checker_cls()
        checker.CheckCompliance(str(path))
        problems += [f"ComplianceChecker error: {s}" for s in checker.GetErrors()]
        problems += [f"ComplianceChecker failed check: {s}" for s in checker.GetFailedChecks()]
        if strict:
            problems += [f"ComplianceChecker warning: {s}" for s in checker.GetWarnings()]
    return problems
