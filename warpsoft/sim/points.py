"""Points of the body: embedded in the mesh, followed through any configuration.

A point of the body is given by its position in the rest shape, in world
coordinates [m]. It is located in a tetrahedron and stored barycentrically (the
tetrahedron's 4 nodes and 4 weights), so at node positions q (N, 3) it lies at
    x(q) = sum_i w_i q[n_i],
linear in q: its Jacobian dx/dq is a constant sparse matrix. This is how cable
routing points are embedded (`warpsoft.sim.cable`): a point just outside the
surface is mapped to the nearest tetrahedron (its coordinates extrapolated, as
SOFA's barycentric mapping does), one farther than the tolerance is refused.

Embedded points serve as effectors (inverse statics, `warpsoft.control.inverse_statics`)
and as position markers (sensors) of a robot. Host-side numpy/scipy only.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from warpsoft.errors import ModelError

log = logging.getLogger("warpsoft")


def check_tolerance(tolerance, where: str, what: str = "point"):
    """The snapping tolerance [m] as a float (None stays None: the local element size);
    ModelError for anything but a distance >= 0 (NaN too: it would turn the distance check off)."""
    if tolerance is None:
        return None
    try:
        tol = float(tolerance)
    except (TypeError, ValueError):
        tol = float("nan")
    if not tol >= 0.0:
        raise ModelError(f"{where}: tolerance must be a distance >= 0 [m] (how far outside the mesh a {what} "
                         f"may lie; None: the local element size, inf: no limit); got {tolerance!r}")
    return tol


def locate_in_mesh(mesh, points, tolerance=None):
    """Locate points (k, 3) [m] of the rest shape in `mesh` (a TetMesh).

    Returns (tet_ids (k,), barycentric weights (k, 4), distance (k,) [m] outside the mesh, 0
    inside, limit (k,) [m]): the containing tetrahedron or, for a point outside, the nearest
    one; `limit` is the distance each point may lie outside: `tolerance` (a checked float, see
    `check_tolerance`) or, for None, the element size of its tetrahedron. The callers refuse
    the points with distance > limit, in their own words.
    """
    tet_ids, bary, dist = mesh.locate(points)
    limit = mesh.element_size()[tet_ids] if tolerance is None else np.full(len(tet_ids), float(tolerance))
    return tet_ids, bary, dist, limit


@dataclass
class EmbeddedPoints:
    """k points of the body, embedded in a mesh of `num_nodes` nodes.

    Fields: `names` (k,) str; `rest` (k, 3) the given rest-shape positions [m]; `tets` (k,)
    their tetrahedra; `nodes` (k, 4) those tetrahedra's nodes; `weights` (k, 4) barycentric
    weights (sum 1; some negative for a point just outside the surface); `distance` (k,) how
    far outside the mesh each point was [m] (0 inside); `report` notes on snapped points.
    """

    names: list
    rest: np.ndarray
    tets: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    distance: np.ndarray
    num_nodes: int
    report: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name) -> int:
        """The row of the point called `name`."""
        try:
            return self.names.index(str(name))
        except ValueError:
            raise ModelError(f"no embedded point named {name!r}; the points are {self.names}") from None

    def positions(self, q) -> np.ndarray:
        """(k, 3) world positions [m] of the points at node positions q (N, 3)."""
        q = np.asarray(q, dtype=np.float64)
        if q.size != 3 * self.num_nodes:
            raise ModelError(f"embedded points: expected positions of {self.num_nodes} nodes ({self.num_nodes}, 3) "
                             f"[m], the mesh they are embedded in; got shape {q.shape}")
        q = q.reshape(-1, 3)
        return np.einsum("pk,pkj->pj", self.weights, q[self.nodes])

    def jacobian(self) -> sp.csr_matrix:
        """d(positions)/dq, (3k x 3N) sparse and constant: row 3 p + a, column 3 n + a holds
        point p's weight on node n (a the axis), so positions(q).ravel() = J @ q.ravel()."""
        k = len(self)
        rows = (3 * np.arange(k)[:, None, None] + np.arange(3)[None, None, :]).repeat(4, axis=1)  # (k, 4, 3)
        cols = 3 * self.nodes[:, :, None] + np.arange(3)[None, None, :]
        vals = np.broadcast_to(self.weights[:, :, None], (k, 4, 3))
        return sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * k, 3 * self.num_nodes))


def embed_points(mesh, points, names=None, tolerance=None) -> EmbeddedPoints:
    """Embed points of the body, (k, 3) or (3,) in world coordinates at the rest shape [m], in
    `mesh` (a TetMesh).

    Args:
        names: one name per point (default "point0", "point1", ...); they name the points in
            reports and errors.
        tolerance: how far outside the mesh a point may lie [m] (default: the local element size,
            the edge length of its nearest tetrahedron; inf for no limit). A point outside within
            it is mapped to the nearest tetrahedron (coordinates extrapolated) and reported; one
            farther raises ModelError with its name and distance.
    """
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"embed_points: points must be a (k, 3) array of positions in metres ({exc})") from None
    if pts.shape == (3,):
        pts = pts.reshape(1, 3)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ModelError(f"embed_points: points must be a (k, 3) array of positions in metres, k >= 1; "
                         f"got shape {pts.shape}")
    k = len(pts)
    if names is None:
        names = [f"point{i}" for i in range(k)]
    elif isinstance(names, str):
        names = [names]
    names = [str(n) for n in names]
    if len(names) != k:
        raise ModelError(f"embed_points: {len(names)} name(s) {names} for {k} point(s); give one name per point")
    if len(set(names)) != k:
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ModelError(f"embed_points: the names {dup} are used more than once; give each point its own name")
    if not np.all(np.isfinite(pts)):
        bad = [names[i] for i in np.flatnonzero(~np.all(np.isfinite(pts), axis=1))]
        raise ModelError(f"embed_points: the point(s) {bad} are NaN or infinite; give positions in metres")
    tol = check_tolerance(tolerance, "embed_points")
    tet_ids, bary, dist, limit = locate_in_mesh(mesh, pts, tol)
    far = np.flatnonzero(dist > limit)
    if far.size:
        lo, hi = mesh.bounds()
        what = "; ".join(f"point {names[i]!r} at {pts[i].tolist()} m lies {dist[i]:.3g} m outside the body "
                         f"(tolerance {limit[i]:.3g} m)" for i in far)
        raise ModelError(f"embed_points: {what}; the mesh spans {np.round(lo, 6).tolist()}..{np.round(hi, 6).tolist()} "
                         "m in the rest shape: give points of the body (rest-shape world coordinates, metres) or "
                         "raise `tolerance`")
    report = []
    outside = np.flatnonzero(dist > 0)
    if outside.size:
        msg = (f"embed_points: {outside.size} point(s) {[names[i] for i in outside]} lie outside the mesh (at most "
               f"{dist.max():.3g} m) and were mapped to the nearest tetrahedron")
        report.append(msg)
        log.info(msg)
    tets = np.asarray(tet_ids, dtype=np.int64)
    return EmbeddedPoints(names=names, rest=pts, tets=tets, nodes=np.asarray(mesh.tets[tets], dtype=np.int64),
                          weights=np.asarray(bary, dtype=np.float64), distance=np.asarray(dist, dtype=np.float64),
                          num_nodes=int(mesh.num_nodes), report=report)
