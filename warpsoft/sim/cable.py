"""Cable actuators: routing points embedded in the mesh, length, actuation matrix.

A cable (SoftRobots' force-driven CableConstraint) is a polyline of k routing
points given in the rest shape [m]. Each point is embedded in a tetrahedron by
barycentric weights (x_p = sum_i w_i x_{n_i}); a point just outside the surface
is mapped to the nearest tetrahedron (coordinates extrapolated, as SOFA's
barycentric mapping does). The first point may be a fixed pull point off the
body. With tension u [N] the potential is u l(q) (l the cable length [m]), so
the force is -u dl/dq = H(q)^T u, H's row c = -dl_c/dq (paper eq. 1).

Host-side (numpy/scipy) evaluation lives here: it serves the linearisation
(H and the cable term u d^2l/dq^2 of the tangent) and checks the Warp kernel of
`kernels/cable_forces.py` as a second formulation.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from warpsoft.errors import ModelError
from warpsoft.sim.points import check_tolerance, locate_in_mesh

log = logging.getLogger("warpsoft")


@dataclass
class Cable:
    """One embedded cable. `nodes` (k, 4) node indices per point (-1 for a fixed
    pull point), `weights` (k, 4) barycentric weights, `rest` (k, 3) the given
    routing points [m], `distance` (k,) how far outside the mesh each point was [m]."""

    name: str
    rest: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    distance: np.ndarray
    pull_point: bool = False
    report: list = field(default_factory=list)

    @property
    def num_points(self) -> int:
        return len(self.rest)

    def positions(self, q: np.ndarray) -> np.ndarray:
        """(k, 3) world positions of the routing points for node positions q (N, 3)."""
        q = np.asarray(q).reshape(-1, 3)
        out = np.einsum("pk,pkj->pj", self.weights, q[np.maximum(self.nodes, 0)])
        fixed = self.nodes[:, 0] < 0
        out[fixed] = self.rest[fixed]
        return out

    def length(self, q: np.ndarray) -> float:
        """Cable length l(q) [m]: the polyline through the routing points."""
        x = self.positions(q)
        return float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum())

    def _segment_coefficients(self):
        """For each point, its (nodes, weights); fixed points have none."""
        return self.nodes, np.where(self.nodes >= 0, self.weights, 0.0)

    def length_gradient(self, q: np.ndarray) -> np.ndarray:
        """dl/dq as a (N, 3) array (rows of nodes that carry no cable point are 0)."""
        q = np.asarray(q).reshape(-1, 3)
        x = self.positions(q)
        d = np.diff(x, axis=0)
        t = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        g_pts = np.zeros_like(x)  # dl/dx_p
        g_pts[:-1] -= t
        g_pts[1:] += t
        nodes, w = self._segment_coefficients()
        g = np.zeros_like(q)
        np.add.at(g, np.maximum(nodes, 0).ravel(), (w[:, :, None] * g_pts[:, None, :]).reshape(-1, 3))
        return g

    def length_hessian(self, q: np.ndarray) -> sp.csr_matrix:
        """d^2 l / dq^2 (3N x 3N, sparse, symmetric PSD): per segment (I - t t^T)/l_s
        mapped to the nodes of its two end points."""
        q = np.asarray(q).reshape(-1, 3)
        N = q.shape[0]
        x = self.positions(q)
        nodes, w = self._segment_coefficients()
        rows, cols, vals = [], [], []
        for s in range(self.num_points - 1):
            d = x[s + 1] - x[s]
            ls = np.linalg.norm(d)
            if ls <= 0:
                continue
            t = d / ls
            Hs = (np.eye(3) - np.outer(t, t)) / ls
            idx = np.concatenate([nodes[s], nodes[s + 1]])
            coef = np.concatenate([-w[s], w[s + 1]])
            keep = idx >= 0
            idx, coef = idx[keep], coef[keep]
            C = np.outer(coef, coef)
            for a in range(len(idx)):
                for b in range(len(idx)):
                    r = 3 * idx[a] + np.arange(3)
                    c = 3 * idx[b] + np.arange(3)
                    rows.append(np.repeat(r, 3))
                    cols.append(np.tile(c, 3))
                    vals.append((C[a, b] * Hs).ravel())
        if not rows:
            return sp.csr_matrix((3 * N, 3 * N))
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * N, 3 * N))


def embed_cable(mesh, points, *, name: str, pull_point: bool = False, tolerance=None) -> Cable:
    """Embed routing points (k, 3) [m] in `mesh` (a TetMesh).

    Points inside the mesh get their tetrahedron's barycentric weights. A point
    outside is mapped to the nearest tetrahedron and reported; one farther than
    `tolerance` [m] (default: the local element size, i.e. the nearest
    tetrahedron's edge length; >= 0, inf for no limit, NaN refused) raises ModelError naming the point. With
    `pull_point=True` the first point is a fixed point in space (not embedded).
    """
    tolerance = check_tolerance(tolerance, f"cable {name!r}", "routing point")
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"cable {name!r}: points must be a (k, 3) array of routing points in metres ({exc})") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ModelError(f"cable {name!r}: points must be a (k, 3) array of routing points in metres; got shape {pts.shape}")
    if len(pts) < 2:
        raise ModelError(f"cable {name!r}: a cable needs at least two routing points; got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
        raise ModelError(f"cable {name!r}: routing points {bad.tolist()} are not finite")
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if np.any(seg <= 0):
        i = int(np.flatnonzero(seg <= 0)[0])
        raise ModelError(f"cable {name!r}: routing points {i} and {i + 1} coincide; remove the duplicate")
    k = len(pts)
    nodes = np.full((k, 4), -1, dtype=np.int64)
    weights = np.zeros((k, 4))
    distance = np.zeros(k)
    first = 1 if pull_point else 0
    report = []
    if first < k:
        tet_ids, bary, dist, limit = locate_in_mesh(mesh, pts[first:], tolerance)
        for j, p in enumerate(range(first, k)):
            tol = limit[j]
            if dist[j] > tol:
                hint = " (is it a pull point off the body? pass pull_point=True)" if p == 0 else ""
                raise ModelError(
                    f"cable {name!r}: routing point {p} at {pts[p].tolist()} m lies {dist[j]:.3g} m outside the mesh, "
                    f"farther than the tolerance {tol:.3g} m{hint}; move it inside or raise `tolerance`"
                )
            nodes[p] = mesh.tets[tet_ids[j]]
            weights[p] = bary[j]
            distance[p] = dist[j]
        outside = np.flatnonzero(distance > 0)
        if outside.size:
            msg = (f"cable {name!r}: {outside.size} routing point(s) {outside.tolist()} lie outside the mesh "
                   f"(at most {distance.max():.3g} m) and were mapped to the nearest tetrahedron")
            report.append(msg)
            log.info(msg)
    if pull_point:
        weights[0] = 0.0
    return Cable(name=name, rest=pts, nodes=nodes, weights=weights, distance=distance,
                 pull_point=bool(pull_point), report=report)


def actuation_matrix(cables, q: np.ndarray) -> np.ndarray:
    """H(q), (m, 3N) dense: row c = -dl_c/dq, so the cable force is H^T u (eq. 1)."""
    q = np.asarray(q).reshape(-1, 3)
    H = np.zeros((len(cables), q.size))
    for c, cab in enumerate(cables):
        H[c] = -cab.length_gradient(q).ravel()
    return H
