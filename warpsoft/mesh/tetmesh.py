"""Linear tetrahedral meshes (SI units: metres).

:class:`TetMesh` holds the rest positions of the nodes, shape (N, 3) [m], and the
tetrahedra, shape (T, 4) indices into the nodes. It validates what it is given:

* NaN or infinite coordinates, out-of-range indices, repeated indices within a
  tetrahedron, duplicated tetrahedra and tetrahedra of zero or near-zero volume
  raise :class:`warpsoft.errors.MeshError`, naming the offending nodes/elements
  (the first few indices and the count) and what to do;
* coincident nodes (two nodes closer than ``coincident_tol`` times the shortest
  edge at either: a crack, the body would fall apart there) raise MeshError naming
  the pairs, or with ``merge=True`` are merged into one node (reported);
* tetrahedra wound the other way (negative signed volume) are re-oriented by
  swapping two of their indices, and nodes that no tetrahedron uses are dropped
  (the tetrahedra renumbered; ``mesh.kept_nodes`` maps new to original node
  indices). Each is counted in ``mesh.report`` and logged at INFO on the
  ``"warpsoft"`` logger. Elements are never dropped;
* separate pieces (connected components, nodes joined through tetrahedra) are
  reported; ``mesh.components()`` labels them (an equilibrium or linearisation
  then needs each piece held by fixed nodes).

Reading and writing go through meshio (``TetMesh.load`` / ``TetMesh.save``);
closed surfaces are tetrahedralised by ``TetMesh.from_surface`` (see
:mod:`warpsoft.mesh.tetrahedralize`).
"""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path

import numpy as np

from warpsoft.errors import MeshError

log = logging.getLogger("warpsoft")

__all__ = ["TetMesh"]

# Outward faces of a positively oriented tetrahedron (a, b, c, d) with
# det[b - a, c - a, d - a] > 0: face k is opposite vertex k.
_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
# Volume of a regular tetrahedron of edge length a is a^3 / (6 sqrt 2).
_REGULAR = 1.0 / (6.0 * np.sqrt(2.0))
#: metres per unit of the length units that TetMesh.load and TetMesh.from_surface take
UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}


def _few(idx, n=8) -> str:
    """'[i0, i1, ...] (count k)' for an index array, for error messages."""
    idx = np.asarray(idx).ravel()
    head = ", ".join(str(int(i)) for i in idx[:n])
    more = ", ..." if idx.size > n else ""
    return f"[{head}{more}] ({idx.size} in all)"


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes [m^3] of tetrahedra, det[x1 - x0, x2 - x0, x3 - x0] / 6."""
    x = nodes[tets]
    e1, e2, e3 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    return np.einsum("ij,ij->i", np.cross(e1, e2), e3) / 6.0


def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (M, 3) (Ericson's method)."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # interior of the face
        # Voronoi regions, applied from the lowest priority to the highest.
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)  # edge BC
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        out = np.where(m[:, None], b + (c - b) * t[:, None], out)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)  # edge AC
        t = d2 / (d2 - d6)
        out = np.where(m[:, None], a + ac * t[:, None], out)
        m = (d6 >= 0) & (d5 <= d6)  # vertex C
        out = np.where(m[:, None], c, out)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)  # edge AB
        t = d1 / (d1 - d3)
        out = np.where(m[:, None], a + ab * t[:, None], out)
        m = (d3 >= 0) & (d4 <= d3)  # vertex B
        out = np.where(m[:, None], b, out)
        m = (d1 <= 0) & (d2 <= 0)  # vertex A
        out = np.where(m[:, None], a, out)
    return out


class TetMesh:
    """A linear tetrahedral mesh in metres.

    Parameters
    ----------
    nodes : array_like, (N, 3)
        Rest positions [m] (converted to float64).
    tets : array_like, (T, 4)
        Node indices of each tetrahedron (converted to int64).
    validate : bool
        Check and repair as described in the module docstring (default). With
        ``validate=False`` the arrays are taken as they are (for callers that
        built a valid, positively oriented mesh themselves).
    volume_tol : float
        A tetrahedron is degenerate when ``|V_e| <= volume_tol * max(mean |V|,
        a_e^3 / (6 sqrt 2))`` with ``a_e`` its longest edge: near-zero volume
        either relative to the mesh's typical element or to its own size (a
        sliver). Default 1e-9.
    coincident_tol : float
        Two nodes are coincident when they lie closer than ``coincident_tol``
        times the shortest edge at either of them (default 1e-6; 0 turns the
        check off, for a deliberate crack).
    merge : bool
        Merge coincident nodes into one (the lowest index; reported) instead of
        raising MeshError (default False).

    Attributes
    ----------
    nodes : (N, 3) float64, read-only
    tets : (T, 4) int64, read-only, every tetrahedron positively oriented
    kept_nodes : (N,) int64
        Index, in the array given, of each node kept.
    report : list of str
        What validation changed (re-oriented elements, dropped nodes) and,
        for meshes from files or surfaces, where they came from.
    metadata : dict
        Free-form information (e.g. the parameters of a generated trunk).
    """

    def __init__(self, nodes, tets, *, validate: bool = True, volume_tol: float = 1e-9,
                 coincident_tol: float = 1e-6, merge: bool = False):
        self.report: list[str] = []
        self.metadata: dict = {}
        nodes = np.array(nodes, dtype=np.float64, copy=True)
        tets_in = np.asarray(tets)
        if nodes.ndim != 2 or nodes.shape[1] != 3:
            raise MeshError(f"nodes must be an (N, 3) array of positions in metres; got shape {nodes.shape}")
        if tets_in.ndim != 2 or tets_in.shape[1] != 4:
            raise MeshError(f"tets must be a (T, 4) array of node indices; got shape {tets_in.shape}")
        if tets_in.shape[0] == 0:
            raise MeshError("the mesh has no tetrahedra; give at least one (T, 4) element")
        if not np.issubdtype(tets_in.dtype, np.integer):
            as_int = np.rint(tets_in.astype(np.float64)) if np.issubdtype(tets_in.dtype, np.number) else None
            if as_int is None or not np.all(np.isfinite(as_int)) or np.any(as_int != tets_in):
                raise MeshError(f"tets must hold integer node indices; got dtype {tets_in.dtype} with non-integer values")
            tets_in = as_int
        tets = np.array(tets_in, dtype=np.int64, copy=True)
        self.kept_nodes = np.arange(len(nodes), dtype=np.int64)
        ctol = float(coincident_tol)
        if not (np.isfinite(ctol) and 0.0 <= ctol < 1.0):
            raise MeshError(f"coincident_tol must be a fraction of the local edge length in [0, 1) (0: no check); "
                            f"got {coincident_tol!r}")
        if validate:
            nodes, tets = self._validate(nodes, tets, float(volume_tol), ctol, bool(merge))
        nodes.setflags(write=False)
        tets.setflags(write=False)
        self._nodes, self._tets = nodes, tets
        self._cache: dict = {}

    # ------------------------------------------------------------------ validation
    def _note(self, msg: str) -> None:
        self.report.append(msg)
        log.info(msg)

    def _validate(self, nodes, tets, volume_tol, coincident_tol=0.0, merge=False):
        N, T = len(nodes), len(tets)
        bad = np.flatnonzero(~np.all(np.isfinite(nodes), axis=1))
        if bad.size:
            badmask = np.zeros(N, dtype=bool)
            badmask[bad] = True
            inrange = np.all((tets >= 0) & (tets < N), axis=1)
            users = np.flatnonzero(inrange & badmask[np.where(inrange[:, None], tets, 0)].any(axis=1))
            used = f"used by tetrahedra {_few(users)}" if users.size else "used by no tetrahedron"
            raise MeshError(
                f"nodes {_few(bad)} have NaN or infinite coordinates (first: node {int(bad[0])} at "
                f"{nodes[bad[0]].tolist()}), {used}; fix or remove these nodes (and the tetrahedra that use them) "
                "before building the mesh"
            )
        bad = np.flatnonzero(np.any((tets < 0) | (tets >= N), axis=1))
        if bad.size:
            e = int(bad[0])
            raise MeshError(
                f"tetrahedra {_few(bad)} use node indices outside [0, {N - 1}] (first: element {e} = {tets[e].tolist()}); "
                "indices are 0-based into the node array: check the node count or an off-by-one (1-based) index"
            )
        s = np.sort(tets, axis=1)
        bad = np.flatnonzero(np.any(s[:, 1:] == s[:, :-1], axis=1))
        if bad.size:
            e = int(bad[0])
            raise MeshError(
                f"tetrahedra {_few(bad)} repeat a node index (first: element {e} = {tets[e].tolist()}); "
                "each tetrahedron needs four distinct nodes: remove these elements or fix their connectivity"
            )
        _check_duplicates(tets)
        vol = signed_volumes(nodes, tets)
        x = nodes[tets]
        longest = np.sqrt(np.max(np.sum((x[:, _EDGES[:, 0]] - x[:, _EDGES[:, 1]]) ** 2, axis=2), axis=1))
        ref = np.maximum(np.mean(np.abs(vol)), _REGULAR * longest**3)
        bad = np.flatnonzero(np.abs(vol) <= volume_tol * ref)
        if bad.size:
            e = int(bad[0])
            raise MeshError(
                f"tetrahedra {_few(bad)} have zero or near-zero volume (|V| <= {volume_tol:g} x the mean element volume "
                f"or x the volume of a regular tetrahedron of their longest edge; first: element {e} = {tets[e].tolist()}, "
                f"V = {vol[e]:.3g} m^3); remove or re-mesh these flat elements (or lower `volume_tol`)"
            )
        if coincident_tol > 0:
            tets, merged = _coincident(nodes, tets, coincident_tol, merge)
            if merged:
                self._note(merged)
                _check_duplicates(tets, " after merging coincident nodes")
                vol = signed_volumes(nodes, tets)
        neg = np.flatnonzero(vol < 0)
        if neg.size:
            tets[neg] = tets[neg][:, [0, 1, 3, 2]]
            self._note(f"re-oriented {neg.size} of {T} tetrahedra wound the other way (negative volume): elements {_few(neg)}")
        used = np.zeros(N, dtype=bool)
        used[tets.ravel()] = True
        if not used.all():
            unused = np.flatnonzero(~used)
            kept = np.flatnonzero(used)
            remap = np.full(N, -1, dtype=np.int64)
            remap[kept] = np.arange(kept.size)
            tets = remap[tets]
            nodes = nodes[kept]
            self.kept_nodes = kept.astype(np.int64)
            self._note(
                f"dropped {unused.size} of {N} nodes that no tetrahedron uses: original nodes {_few(unused)}; "
                "mesh.kept_nodes maps the new node indices to the original ones"
            )
        k, labels = _components(len(nodes), tets)
        if k > 1:
            sizes = np.bincount(labels)
            self._note(
                f"the mesh has {k} separate pieces (nodes joined through tetrahedra) of "
                f"{', '.join(str(int(n)) for n in sizes[:8])}{', ...' if k > 8 else ''} nodes; mesh.components() labels them. Each piece needs fixed nodes of its own for an equilibrium "
                "or a linearisation; if the pieces should be one body, merge their coincident nodes (merge=True) "
                "or re-mesh"
            )
        return np.ascontiguousarray(nodes), np.ascontiguousarray(tets)

    # ------------------------------------------------------------------ basics
    @property
    def nodes(self) -> np.ndarray:
        """(N, 3) rest positions [m] (read-only)."""
        return self._nodes

    @property
    def tets(self) -> np.ndarray:
        """(T, 4) node indices, positively oriented (read-only)."""
        return self._tets

    @property
    def num_nodes(self) -> int:
        return int(self._nodes.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self._tets.shape[0])

    def __repr__(self) -> str:
        lo, hi = self.bounds()
        return (f"TetMesh({self.num_nodes} nodes, {self.num_tets} tets, volume {self.volume:.4g} m^3, "
                f"bounds {np.round(lo, 6).tolist()}..{np.round(hi, 6).tolist()} m)")

    def _cached(self, key, fn):
        if key not in self._cache:
            val = fn()
            if isinstance(val, np.ndarray):
                val.setflags(write=False)
            self._cache[key] = val
        return self._cache[key]

    def volumes(self) -> np.ndarray:
        """(T,) element volumes [m^3] (positive once validated)."""
        return self._cached("volumes", lambda: signed_volumes(self._nodes, self._tets))

    @property
    def volume(self) -> float:
        """Total volume [m^3]."""
        return float(np.sum(self.volumes()))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): the axis-aligned bounding box of the nodes [m], each (3,)."""
        return self._nodes.min(axis=0), self._nodes.max(axis=0)

    def centroids(self) -> np.ndarray:
        """(T, 3) element centroids [m]."""
        return self._cached("centroids", lambda: self._nodes[self._tets].mean(axis=1))

    def edge_lengths(self) -> np.ndarray:
        """(T, 6) lengths [m] of each element's edges (01, 02, 03, 12, 13, 23)."""
        def f():
            x = self._nodes[self._tets]
            return np.linalg.norm(x[:, _EDGES[:, 0]] - x[:, _EDGES[:, 1]], axis=2)
        return self._cached("edges", f)

    def element_size(self) -> np.ndarray:
        """(T,) typical local size [m] of each element: the edge length of the
        regular tetrahedron of the same volume, cbrt(6 sqrt(2) V)."""
        return self._cached("size", lambda: np.cbrt(6.0 * np.sqrt(2.0) * np.abs(self.volumes())))

    def quality(self) -> np.ndarray:
        """(T,) shape quality in (0, 1]: 6 sqrt(2) V / l_rms^3 (1 for a regular tetrahedron, -> 0 for slivers)."""
        def f():
            lrms = np.sqrt(np.mean(self.edge_lengths() ** 2, axis=1))
            return 6.0 * np.sqrt(2.0) * self.volumes() / lrms**3
        return self._cached("quality", f)

    def components(self) -> tuple[int, np.ndarray]:
        """(k, labels): the number of separate pieces (nodes joined through tetrahedra) and
        the piece of each node, (N,) int64 in 0..k-1 (pieces numbered by their lowest node)."""
        return self._cached("components", lambda: _components(self.num_nodes, self._tets))

    # ------------------------------------------------------------------ surface
    def surface_triangles(self) -> np.ndarray:
        """(F, 3) boundary faces (faces used by exactly one tetrahedron), each
        wound so that its normal (x1 - x0) x (x2 - x0) points out of the body."""
        def f():
            faces = self._tets[:, _FACES].reshape(-1, 3)
            key = np.sort(faces, axis=1)
            _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
            return np.ascontiguousarray(faces[cnt[inv.ravel()] == 1])
        return self._cached("surface", f)

    # ------------------------------------------------------------------ point location
    def _locator(self):
        def f():
            from scipy.spatial import cKDTree
            x = self._nodes[self._tets]
            X = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)  # columns
            Xinv = np.linalg.inv(X)
            c = self.centroids()
            rho = np.max(np.linalg.norm(x - c[:, None, :], axis=2), axis=1)
            return cKDTree(c), Xinv, rho
        return self._cached("locator", f)

    def barycentric(self, tet_ids, points) -> np.ndarray:
        """(k, 4) barycentric coordinates of `points` (k, 3) [m] in tetrahedra `tet_ids` (k,).

        Unclipped: sum(b * x_nodes) reproduces the point, inside or not."""
        _, Xinv, _ = self._locator()
        tet_ids = np.asarray(tet_ids, dtype=np.int64)
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        l123 = np.einsum("kij,kj->ki", Xinv[tet_ids], p - self._nodes[self._tets[tet_ids, 0]])
        return np.concatenate([1.0 - l123.sum(axis=1, keepdims=True), l123], axis=1)

    def _distances(self, tet_ids, points, bary, inside_tol):
        """Euclidean distance [m] from points to tetrahedra (0 where inside)."""
        d = np.zeros(len(tet_ids))
        out = np.flatnonzero(bary.min(axis=1) < -inside_tol)
        if out.size:
            x = self._nodes[self._tets[tet_ids[out]]]  # (m, 4, 3)
            p = points[out]
            best = np.full(out.size, np.inf)
            for f in _FACES:
                q = _closest_on_triangles(p, x[:, f[0]], x[:, f[1]], x[:, f[2]])
                best = np.minimum(best, np.linalg.norm(p - q, axis=1))
            d[out] = best
        return d

    def locate(self, points, *, inside_tol: float = 1e-10, k: int = 12):
        """Find the tetrahedron that contains each point, or the nearest one.

        Parameters
        ----------
        points : array_like, (k, 3) or (3,)
            Positions [m].
        inside_tol : float
            A point is inside a tetrahedron when all its barycentric coordinates
            are >= -inside_tol (so points on faces and at nodes count as inside).
        k : int
            Nearest element centroids tried first (an exact search follows for
            points not found among them).

        Returns
        -------
        tet_ids : (k,) int64
            The containing tetrahedron, or for a point outside the mesh the
            tetrahedron nearest to it (smallest Euclidean distance).
        bary : (k, 4) float64
            Barycentric coordinates of the point itself in that tetrahedron
            (they sum to 1 and reproduce the point exactly; for outside points
            some are slightly negative: they are not clipped).
        distance : (k,) float64
            Distance [m] from the point to that tetrahedron, 0 for inside points.
        """
        p = np.asarray(points, dtype=np.float64)
        p = p.reshape(1, 3) if p.shape == (3,) else p
        if p.ndim != 2 or p.shape[1] != 3:
            raise MeshError(f"locate: points must be a (k, 3) array of positions in metres; got shape {np.shape(points)}")
        if not np.all(np.isfinite(p)):
            bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
            raise MeshError(f"locate: points {_few(bad)} are NaN or infinite")
        P = len(p)
        if P == 0:
            return np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0)
        tree, _, rho = self._locator()
        T = self.num_tets
        k = int(max(1, min(k, T)))
        _, cand = tree.query(p, k=k)
        cand = np.asarray(cand, dtype=np.int64).reshape(P, k)
        flat = cand.ravel()
        pp = np.repeat(p, k, axis=0)
        bary = self.barycentric(flat, pp)
        dist = self._distances(flat, pp, bary, inside_tol).reshape(P, k)
        minb = bary.min(axis=1).reshape(P, k)
        # best: smallest distance, then the most interior (largest smallest barycentric)
        pick = _argbest(dist, minb)
        tet_ids = cand[np.arange(P), pick]
        best_d = dist[np.arange(P), pick]
        # Exact search for points not found inside: any element within best_d of
        # the point has its centroid within best_d + rho_e <= best_d + rho_max.
        todo = np.flatnonzero(best_d > 0)
        if todo.size:
            rmax = float(rho.max())
            c = self.centroids()
            for i in todo:
                ids = np.asarray(tree.query_ball_point(p[i], best_d[i] * (1 + 1e-12) + rmax), dtype=np.int64)
                ids = ids[np.linalg.norm(c[ids] - p[i], axis=1) - rho[ids] <= best_d[i] * (1 + 1e-12)]
                if ids.size == 0:
                    continue
                pi = np.broadcast_to(p[i], (ids.size, 3))
                b = self.barycentric(ids, pi)
                d = self._distances(ids, pi, b, inside_tol)
                j = _argbest(d[None, :], b.min(axis=1)[None, :])[0]
                if d[j] < best_d[i] or (d[j] == best_d[i] and ids[j] != tet_ids[i]):
                    tet_ids[i], best_d[i] = ids[j], d[j]
        bary = self.barycentric(tet_ids, p)
        return tet_ids, bary, best_d

    # ------------------------------------------------------------------ I/O
    @classmethod
    def load(cls, path, scale: float | None = None, *, units: str | None = None, **kw) -> "TetMesh":
        """Read a volume mesh through meshio (.vtk, .vtu, .msh, .mesh, ...).

        All "tetra" cell blocks are taken; triangles, lines and vertices (which
        Gmsh writes alongside) are ignored and counted in ``report``. Quadratic
        tetrahedra ("tetra10") are reduced to their corner nodes (reported).

        Parameters
        ----------
        path : str or Path
        scale : float
            Multiplies the coordinates, e.g. 1e-3 for a file in millimetres.
        units : {"m", "cm", "mm"}
            The file's length unit (instead of `scale`): "mm" is scale 1e-3.
            Neither given: metres (``mesh.metadata["units"]`` says what was assumed).
        **kw
            Passed to :class:`TetMesh` (``validate``, ``volume_tol``, ``coincident_tol``, ``merge``).

        An empty, truncated or corrupt file raises MeshError naming the file (meshio's own
        exits and errors are caught), never ends the process.
        """
        import meshio

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"mesh file {str(path)!r} does not exist")
        scale, unit_name = _units_scale(scale, units)
        if path.is_dir():
            raise MeshError(f"{str(path)!r} is a folder, not a mesh file")
        if path.stat().st_size == 0:
            raise MeshError(f"mesh file {str(path)!r} is empty (0 bytes); write the mesh again or pick another file")
        said = io.StringIO()  # what meshio prints on the way (its reasons for giving up)
        try:
            with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
                m = meshio.read(str(path))
        except SystemExit as exc:  # meshio 5.3 calls sys.exit(1) on some empty or truncated files
            why = "; ".join(line.strip() for line in said.getvalue().splitlines() if line.strip())
            raise MeshError(
                f"could not read {str(path)!r} as a volume mesh: meshio gave up on it (exit status {exc.code}"
                + (f": {why}" if why else "") + "), which it does for an empty, truncated or corrupt file; write "
                "the mesh again or check the file"
            ) from None
        except Exception as exc:  # meshio raises a variety of errors
            raise MeshError(
                f"could not read {str(path)!r} as a volume mesh through meshio ({type(exc).__name__}: {exc}); "
                "the file may be truncated or corrupt; use a .vtk, .vtu, .msh or .mesh file (or a surface through "
                "TetMesh.from_surface)"
            ) from exc
        if said.getvalue().strip():
            log.info("meshio reading %s: %s", path, said.getvalue().strip())
        points = np.asarray(m.points)
        if points.ndim != 2 or points.shape[0] == 0 or not np.issubdtype(points.dtype, np.number):
            raise MeshError(f"{str(path)!r} holds no node coordinates (points of shape {points.shape}); "
                            "the file may be truncated or corrupt")
        blocks = [(c.type, np.asarray(c.data)) for c in m.cells]
        tets = [d for t, d in blocks if t == "tetra"]
        quad = [d[:, :4] for t, d in blocks if t == "tetra10"]
        other: dict[str, int] = {}
        for t, d in blocks:
            if t not in ("tetra", "tetra10"):
                other[t] = other.get(t, 0) + len(d)
        if not tets and not quad:
            what = ", ".join(f"{n} {t}" for t, n in other.items()) or "no cells at all"
            hint = (" It looks like a surface mesh: tetrahedralise it with TetMesh.from_surface(path, size=...)."
                    if any(t in other for t in ("triangle", "quad", "polygon")) else "")
            raise MeshError(f"{str(path)!r} holds no tetrahedra ({what}).{hint}")
        try:
            all_tets = np.concatenate(tets + quad, axis=0)
        except ValueError as exc:
            raise MeshError(f"{str(path)!r}: its tetrahedron blocks cannot be joined ({exc}); the file may be "
                            "truncated or corrupt") from None
        mesh = cls(_pad3(points) * scale, all_tets, **kw)
        notes = [f"read {len(all_tets)} tetrahedra from {str(path)!r}"
                 + (f" in {unit_name} (scaled by {scale:g})" if scale != 1.0 else "")]
        if quad:
            notes.append(f"reduced {sum(len(q) for q in quad)} quadratic tetrahedra (tetra10) to their corner nodes")
        if other:
            notes.append("ignored non-tetrahedral cells: " + ", ".join(f"{n} {t}" for t, n in other.items()))
        for n in notes:
            log.info(n)
        mesh.report[:0] = notes
        mesh.metadata["source"] = str(path)
        mesh.metadata["units"] = unit_name
        mesh.metadata["scale"] = scale
        return mesh

    def save(self, path, file_format: str | None = None, scale: float = 1.0) -> None:
        """Write the mesh through meshio (format from the file extension unless
        `file_format` is given). Coordinates are written times `scale` (e.g.
        1e3 to write millimetres)."""
        import meshio

        scale = _check_scale(scale)
        meshio.write_points_cells(str(path), np.asarray(self._nodes) * scale,
                                  [("tetra", np.asarray(self._tets))], file_format=file_format)

    @classmethod
    def from_surface(cls, path_or_trimesh, size: float, scale: float | None = None, method: str = "auto", *,
                     units: str | None = None, **kw) -> "TetMesh":
        """Tetrahedralise a closed triangulated surface.

        Parameters
        ----------
        path_or_trimesh : str, Path or trimesh.Trimesh
            A closed (watertight) surface: STL, OBJ, PLY, ... read by trimesh.
        size : float
            Target element edge length [m], after scaling.
        scale : float
            Multiplies the surface coordinates (1e-3 for millimetres).
        units : {"m", "cm", "mm"}
            The surface's length unit, instead of `scale` (default metres).
        method : {"auto", "fallback", "wildmeshing", "pytetwild"}
            "auto" uses fTetWild (through wildmeshing or pytetwild) when one is
            installed, else the fallback that needs only numpy/scipy/trimesh.
        **kw
            ``volume_tol`` and ``validate`` go to :class:`TetMesh`; the rest to
            the tetrahedraliser (see :func:`warpsoft.mesh.tetrahedralize.tetrahedralize`).
        """
        from warpsoft.mesh.tetrahedralize import tetrahedralize

        mesh_kw = {k: kw.pop(k) for k in ("volume_tol", "validate", "coincident_tol", "merge") if k in kw}
        scale, unit_name = _units_scale(scale, units)
        nodes, tets, notes, used = tetrahedralize(path_or_trimesh, size, scale=scale, method=method, **kw)
        mesh = cls(nodes, tets, **mesh_kw)
        for n in notes:
            log.info(n)
        mesh.report[:0] = notes
        mesh.metadata["tetrahedraliser"] = used
        mesh.metadata["units"] = unit_name
        return mesh


def _check_duplicates(tets, when=""):
    """MeshError for tetrahedra with the same four nodes as others."""
    s = np.sort(tets, axis=1)
    order = np.lexsort(s.T[::-1])
    ss = s[order]
    dup = np.flatnonzero(np.all(ss[1:] == ss[:-1], axis=1))
    if dup.size:
        pairs = np.stack([order[dup], order[dup + 1]], axis=1)
        first = sorted(pairs[0].tolist())
        raise MeshError(
            f"tetrahedra {_few(np.unique(pairs[:, 1]))} duplicate other tetrahedra{when} (same four nodes; first: "
            f"elements {first[0]} and {first[1]} = {tets[first[0]].tolist()}); remove the duplicates"
        )


def _coincident(nodes, tets, tol, merge):
    """Find nodes closer than `tol` x the shortest edge at either (both used by tetrahedra).

    Returns (tets, note): with `merge`, tets renumbered onto the lowest node of each group
    and a note of what was merged (None when nothing was); else MeshError naming the pairs."""
    from scipy.spatial import cKDTree

    N = len(nodes)
    a, b = tets[:, _EDGES[:, 0]].ravel(), tets[:, _EDGES[:, 1]].ravel()
    length = np.linalg.norm(nodes[a] - nodes[b], axis=1)
    h = np.full(N, np.inf)
    np.minimum.at(h, a, length)
    np.minimum.at(h, b, length)
    used = np.flatnonzero(np.isfinite(h))
    if used.size < 2:
        return tets, None
    radius = tol * float(h[used].max())
    pairs = cKDTree(nodes[used]).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return tets, None
    pairs = np.sort(used[pairs], axis=1)
    dist = np.linalg.norm(nodes[pairs[:, 0]] - nodes[pairs[:, 1]], axis=1)
    keep = dist <= tol * np.minimum(h[pairs[:, 0]], h[pairs[:, 1]])
    pairs, dist = pairs[keep], dist[keep]
    if len(pairs) == 0:
        return tets, None
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs, dist = pairs[order], dist[order]
    i, j = (int(v) for v in pairs[0])
    if not merge:
        shown = ", ".join(f"{int(p)}-{int(q)}" for p, q in pairs[:6]) + (", ..." if len(pairs) > 6 else "")
        raise MeshError(
            f"{len(pairs)} pair(s) of coincident nodes ({shown}; first: nodes {i} and {j} at {nodes[i].tolist()}, "
            f"{dist[0]:.3g} m apart, the shortest edge there {min(h[i], h[j]):.3g} m): the elements meeting there use "
            "different copies of one point, so the body is cut (a crack) there and comes apart in a simulation; pass "
            "merge=True "
            "to join them (TetMesh(..., merge=True) or TetMesh.load(path, merge=True)), or coincident_tol=0 to "
            "keep a deliberate cut"
        )
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(N, N))
    _, lab = connected_components(g, directed=False)
    rep = np.full(lab.max() + 1, N, dtype=np.int64)
    np.minimum.at(rep, lab, np.arange(N))
    remap = rep[lab]
    gone = np.flatnonzero(remap != np.arange(N))
    note = (f"merged {gone.size} coincident node(s) {_few(gone)} into nodes {_few(np.unique(remap[gone]))} "
            f"(closer than {tol:g} x the shortest edge there; first: node {j} into node {i}, {dist[0]:.3g} m apart)")
    return remap[tets], note


def _components(num_nodes, tets):
    """(k, labels (N,)): connected pieces of the mesh, nodes joined through tetrahedra."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    rows = np.repeat(tets[:, :1], 3, axis=1).ravel()
    cols = tets[:, 1:].ravel()
    g = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(num_nodes, num_nodes))
    k, labels = connected_components(g, directed=False)
    return int(k), labels.astype(np.int64)


def _argbest(dist, minb):
    """Row-wise index of the smallest distance; ties broken by the largest min barycentric."""
    dmin = dist.min(axis=1, keepdims=True)
    tie = dist <= dmin
    score = np.where(tie, minb, -np.inf)
    return np.argmax(score, axis=1)


def _units_scale(scale, units):
    """(scale, unit name) from `scale` [m per file unit] or `units` ("m", "cm", "mm")."""
    if units is not None:
        if units not in UNITS:
            raise MeshError(f"units must be one of {sorted(UNITS)} (the file's length unit); got {units!r}")
        if scale is not None and not np.isclose(_check_scale(scale), UNITS[units]):
            raise MeshError(f"units={units!r} means scale {UNITS[units]:g}, but scale={scale!r} was given too; "
                            "give one of them")
        return UNITS[units], units
    s = 1.0 if scale is None else _check_scale(scale)
    name = next((u for u, f in UNITS.items() if np.isclose(s, f, rtol=1e-12, atol=0.0)), f"units of {s:g} m")
    return s, name


def _check_scale(scale) -> float:
    try:
        s = float(scale)
    except (TypeError, ValueError):
        s = float("nan")
    if not np.isfinite(s) or s <= 0:
        raise MeshError(f"scale must be a positive finite number (e.g. 1e-3 for millimetres); got {scale!r}")
    return s


def _pad3(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    out = np.zeros((len(p), 3))
    out[:, : min(3, p.shape[1])] = p[:, :3]
    return out
