"""Tetrahedralisation of closed triangulated surfaces (SI units: metres).

Choice of tetrahedraliser
-------------------------
warpsoft uses **fTetWild** (Hu et al., "Fast Tetrahedral Meshing in the Wild",
ACM TOG 2020) when it is installed, through its Python bindings ``wildmeshing``
(published by the fTetWild authors: ``pip install wildmeshing``) or ``pytetwild``.
Why fTetWild: it is robust by design (it meshes imperfect, nearly degenerate or
self-intersecting surfaces within a set envelope, using exact/rational
predicates), returns quality-optimised, positively oriented tetrahedra (checked
anyway) for a target edge length, is maintained, ships prebuilt wheels (Linux,
macOS, Windows; CPython 3.10-3.13) that need only numpy, and is MPL-2.0 (a weak,
file-level copyleft: fine for a BSD project to depend on; the wheel links GMP,
LGPL, dynamically). ``wildmeshing`` is the recommended binding because
``pytetwild`` >= 0.3 imports pyvista (and so VTK) on import. Not chosen: TetGen
(AGPL, and so its ``tetgen`` wrapper), Gmsh (GPL) and CGAL/pygalmesh (GPL): their
licences would bind warpsoft's users, so they may only ever be optional extras.
Measured on the shared SoftRobots trunk surface at size 4 mm: wildmeshing gives
1502 nodes / 5851 tets, volume within 0.2 % of the surface's, worst quality 0.33,
in about 2.5 s on a 2-core CPU.

Without them, a fallback needs only numpy, scipy and trimesh: points on the
surface (its sharp feature edges first, then an even sampling thinned to a
spacing of 0.6 `size`), a body-centred-cubic lattice of spacing `size` inside
(kept at least size/2 from the surface), scipy's Delaunay tetrahedralisation of
all of them, the tetrahedra whose centroid is inside the surface (generalised
winding number, robust for any closed surface), flat Delaunay artefacts flipped
away, boundary slivers peeled off, and non-manifold edges/vertices repaired with
the neighbouring Delaunay tetrahedra. Its boundary approximates the input
surface (the volume within ~1 % on the trunk at 3-5 mm, exact for boxes) but does
not follow the input triangles exactly, its worst elements are poorer (quality
~0.01-0.03 against fTetWild's ~0.3), the inside test costs O(points x surface
triangles), and features thinner than about `size` may come out non-manifold
(counted in the report). Use fTetWild for production meshes.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from warpsoft.errors import MeshError

__all__ = ["tetrahedralize", "load_surface", "winding_numbers", "available_methods"]

_EXTERNAL = ("wildmeshing", "pytetwild")


def available_methods() -> list[str]:
    """Tetrahedralisers that can run here: installed fTetWild bindings, then "fallback"."""
    import importlib.util

    out = []
    for name in _EXTERNAL:
        try:
            if importlib.util.find_spec(name) is not None:
                out.append(name)
        except (ImportError, ValueError):
            pass
    return out + ["fallback"]


def load_surface(path_or_trimesh, scale: float = 1.0):
    """A closed triangle surface as a trimesh.Trimesh in metres (a scaled copy).

    Raises MeshError if it is not watertight or not consistently wound."""
    import trimesh

    if isinstance(path_or_trimesh, trimesh.Trimesh):
        surf = path_or_trimesh.copy()
        where = "the given surface"
    else:
        path = Path(path_or_trimesh)
        if not path.exists():
            raise FileNotFoundError(f"surface file {str(path)!r} does not exist")
        where = repr(str(path))
        try:
            surf = trimesh.load(str(path), force="mesh")
        except Exception as exc:
            raise MeshError(f"could not read {where} as a triangle surface through trimesh ({type(exc).__name__}: {exc}); "
                            "use STL, OBJ, PLY or another format trimesh reads") from exc
        if not isinstance(surf, trimesh.Trimesh) or len(surf.faces) == 0:
            raise MeshError(f"{where} holds no triangles; from_surface needs a closed triangle surface "
                            "(a volume mesh is read with TetMesh.load)")
    s = float(scale)
    if not np.isfinite(s) or s <= 0:
        raise MeshError(f"scale must be a positive finite number (e.g. 1e-3 for millimetres); got {scale!r}")
    if not np.all(np.isfinite(surf.vertices)):
        raise MeshError(f"{where} has NaN or infinite vertex coordinates; fix the surface file")
    surf.apply_scale(s)
    surf.merge_vertices()
    if not surf.is_watertight:
        _, counts = np.unique(surf.edges_sorted, axis=0, return_counts=True)
        holes, many = int(np.sum(counts == 1)), int(np.sum(counts > 2))
        raise MeshError(
            f"{where} is not a closed (watertight) surface: {holes} edges bound a single triangle (holes)"
            + (f" and {many} edges are shared by more than two triangles (non-manifold)" if many else "")
            + "; only a closed surface encloses a volume to tetrahedralise: repair it first "
            "(e.g. trimesh.repair.fill_holes(surface), or in a mesh editor) or export it closed"
        )
    if not surf.is_winding_consistent:
        raise MeshError(f"{where} has inconsistently wound triangles (some normals point in, some out); "
                        "fix it first, e.g. trimesh.repair.fix_winding(surface)")
    return surf


def winding_numbers(points, triangles, chunk: int = 1_000_000) -> np.ndarray:
    """Generalised winding numbers (k,) of points (k, 3) w.r.t. a closed surface
    given as triangles (F, 3, 3): ~ +-1 inside, ~0 outside (Van Oosterom &
    Strackee solid angles). Cost O(k F), evaluated in chunks of `chunk` pairs."""
    p = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.float64)
    F = len(tri)
    out = np.empty(len(p))
    step = max(1, chunk // max(F, 1))
    (Ax, Ay, Az), (Bx, By, Bz), (Cx, Cy, Cz) = (tri[:, i].T for i in range(3))
    for s in range(0, len(p), step):
        qx, qy, qz = (p[s:s + step, i, None] for i in range(3))
        ax, ay, az = Ax - qx, Ay - qy, Az - qz
        bx, by, bz = Bx - qx, By - qy, Bz - qz
        cx, cy, cz = Cx - qx, Cy - qy, Cz - qz
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb
               + (bx * cx + by * cy + bz * cz) * la)
        out[s:s + step] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out


def tetrahedralize(path_or_trimesh, size: float, *, scale: float = 1.0, method: str = "auto", **opts):
    """Tetrahedralise a closed surface with target edge length `size` [m].

    Returns (nodes (N, 3) [m], tets (T, 4), notes (list of str), method used).
    `method`: "auto" (fTetWild if installed, else the fallback), "fallback",
    "wildmeshing" or "pytetwild". Other keyword options go to the method
    (fallback: ``seed``, ``feature_angle`` [deg], ``sliver_quality``;
    wildmeshing: ``epsilon``, ``stop_quality``, ``max_its``; pytetwild:
    ``epsilon``, ``optimize``...).
    """
    h = float(size)
    if not np.isfinite(h) or h <= 0:
        raise MeshError(f"from_surface: size (target element edge length) must be a positive length in metres; got {size!r}")
    valid = ("auto", "fallback") + _EXTERNAL
    if method not in valid:
        raise MeshError(f"from_surface: method must be one of {valid}; got {method!r}")
    surf = load_surface(path_or_trimesh, scale)
    V = np.asarray(surf.vertices, dtype=np.float64)
    F = np.asarray(surf.faces, dtype=np.int64)
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    if h > diag:
        raise MeshError(f"from_surface: size {h:.3g} m exceeds the surface's bounding-box diagonal {diag:.3g} m "
                        "(check the units: `scale` converts the file's units to metres)")
    if method == "auto":
        avail = available_methods()
        method = avail[0]
    notes = [f"tetrahedralised {len(F)} surface triangles (volume {abs(surf.volume):.4g} m^3) with {method}, size {h:.3g} m"]
    if method == "fallback":
        nodes, tets, more = _fallback(V, F, h, **opts)
    elif method == "wildmeshing":
        nodes, tets, more = _wildmeshing(V, F, h, diag, **opts)
    else:
        nodes, tets, more = _pytetwild(V, F, h, **opts)
    return nodes, tets, notes + more, method


# ---------------------------------------------------------------------------- fTetWild


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level stdout (fTetWild's logger) for the duration."""
    try:
        fd = os.dup(1)
    except OSError:  # no usable stdout
        yield
        return
    try:
        import sys

        sys.stdout.flush()
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


@contextlib.contextmanager
def _in_temp_dir():
    """Run in a fresh temporary working directory (removed afterwards)."""
    import tempfile

    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="warpsoft-tetwild-") as d:
        os.chdir(d)
        try:
            yield
        finally:
            os.chdir(cwd)


def _wildmeshing(V, F, h, diag, epsilon=1e-3, stop_quality=10.0, max_its=80, quiet=True, **extra):
    try:
        import wildmeshing
    except ImportError as exc:
        raise MeshError("method='wildmeshing' needs the fTetWild bindings: pip install wildmeshing "
                        "(or use method='fallback')") from exc
    if extra:
        raise MeshError(f"from_surface(method='wildmeshing'): unknown options {sorted(extra)}")
    # fTetWild writes a scratch file (__tracked_surface.stl) into the working
    # directory: run it in a temporary one
    with _quiet_stdout() if quiet else contextlib.nullcontext(), _in_temp_dir():
        tet = wildmeshing.Tetrahedralizer(stop_quality=stop_quality, max_its=max_its, epsilon=epsilon,
                                          edge_length_r=min(1.0, h / diag), coarsen=False)
        tet.set_mesh(V, F.astype(np.int32))
        tet.tetrahedralize()
        res = tet.get_tet_mesh()
    nodes, tets = np.asarray(res[0], dtype=np.float64), np.asarray(res[1], dtype=np.int64)
    return nodes, tets, []


def _pytetwild(V, F, h, epsilon=1e-3, optimize=True, **extra):
    try:
        import pytetwild
    except ImportError as exc:
        raise MeshError("method='pytetwild' needs pytetwild (pip install pytetwild; versions >= 0.3 also need pyvista); "
                        "or use method='wildmeshing' or 'fallback'") from exc
    with _in_temp_dir():
        nodes, tets = pytetwild.tetrahedralize(V, F.astype(np.int32), edge_length_abs=h, epsilon=epsilon,
                                               optimize=optimize, quiet=True, **extra)
    return np.asarray(nodes, dtype=np.float64), np.asarray(tets, dtype=np.int64), []


# ---------------------------------------------------------------------------- fallback


def _thin(points, r):
    """Greedy thinning in the given (priority) order: keep a point unless a kept
    point lies within r. Vectorised: the lexicographically-first maximal
    independent set of the conflict graph, found in parallel rounds."""
    from scipy.spatial import cKDTree

    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(r, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n)
    i, j = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    alive = np.ones(n, dtype=bool)
    keep = np.zeros(n, dtype=bool)
    while alive.any():
        both = alive[i] & alive[j]
        blocked = np.zeros(n, dtype=bool)
        blocked[j[both]] = True  # a live, higher-priority neighbour exists
        acc = alive & ~blocked
        keep |= acc
        alive &= ~acc
        kill = np.zeros(n, dtype=bool)
        kill[j[acc[i]]] = True
        kill[i[acc[j]]] = True
        alive &= ~kill
    return np.flatnonzero(keep)


def _bcc_lattice(lo, hi, a):
    """Body-centred cubic lattice of cube edge a covering [lo, hi]."""
    axes = [np.arange(lo[d] - a, hi[d] + 1.5 * a, a) for d in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.concatenate([g, g + 0.5 * a])


def _quality(nodes, tets):
    x = nodes[tets]
    e = [x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0], x[:, 2] - x[:, 1], x[:, 3] - x[:, 1], x[:, 3] - x[:, 2]]
    lrms = np.sqrt(np.mean([np.einsum("ij,ij->i", v, v) for v in e], axis=0))
    vol = np.einsum("ij,ij->i", np.cross(e[0], e[1]), e[2]) / 6.0
    return 6 * np.sqrt(2) * vol / lrms**3, vol


def _boundary_face_count(tets):
    """(T,) number of faces of each tetrahedron that no other tetrahedron shares."""
    faces = np.sort(tets[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3), axis=1)
    _, inv, cnt = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
    return (cnt[inv.ravel()] == 1).reshape(-1, 4).sum(axis=1)


def _face_neighbours(tets):
    """(T, 4) index of the tetrahedron across face k (opposite vertex k), -1 on the boundary."""
    T = len(tets)
    faces = np.sort(tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    order = np.lexsort(faces.T[::-1])
    fs = faces[order]
    same = np.all(fs[1:] == fs[:-1], axis=1)
    nb = np.full(4 * T, -1, dtype=np.int64)
    i, j = order[:-1][same], order[1:][same]
    nb[i], nb[j] = j // 4, i // 4
    return nb.reshape(T, 4)


def _flip_flat(pts, tets, q, inside, nbr, tri):
    """Remove flat (zero-volume) tetrahedra inside the body that Qhull leaves
    between two triangulations of a planar, cocircular quadrilateral: where the
    two tetrahedra on one side share an apex, re-split them like the other side.
    Returns the updated (tets, q, inside, neighbours, count)."""
    flat = np.flatnonzero(inside & (q < 1e-6))
    if flat.size == 0:
        return tets, q, inside, nbr, 0
    tets = tets.copy()
    dead = np.zeros(len(tets), dtype=bool)
    touched = np.zeros(len(tets), dtype=bool)
    changed = []
    for f in flat:
        nb = nbr[f]
        if np.any(nb < 0) or touched[nb].any() or touched[f]:
            continue
        t = tets[f]
        other = [np.setdiff1d(tets[nb[k]], np.delete(t, k)) for k in range(4)]
        if any(o.size != 1 for o in other):
            continue
        apex = np.array([o[0] for o in other])
        for (a1, a2), (b1, b2) in (((0, 1), (2, 3)), ((0, 2), (1, 3)), ((0, 3), (1, 2))):
            if apex[a1] == apex[a2] and apex[b1] == apex[b2]:
                break
        else:
            continue
        # side A keeps faces opposite a1, a2; side B (apex r) is re-split on them
        r = apex[b1]
        tets[nb[b1]] = np.append(np.delete(t, a1), r)
        tets[nb[b2]] = np.append(np.delete(t, a2), r)
        dead[f] = True
        touched[[f, *nb]] = True
        changed += [nb[b1], nb[b2]]
    if not dead.any():
        return tets, q, inside, nbr, 0
    changed = np.array(changed)
    qc, vc = _quality(pts, tets[changed])
    tets[changed[vc < 0]] = tets[changed[vc < 0]][:, [0, 1, 3, 2]]
    q = q.copy()
    q[changed] = np.abs(qc)
    inside = inside.copy()
    inside[changed] = np.abs(winding_numbers(pts[tets[changed]].mean(axis=1), tri)) > 0.5
    alive = ~dead
    tets, q, inside = tets[alive], q[alive], inside[alive]
    # neighbours of the new set (the hull's outside stays -1)
    return tets, q, inside, _face_neighbours(tets), int(dead.sum())


def _nonmanifold(tets):
    """Non-manifold places of the boundary of a tetrahedral set: (k, 2) sorted
    edges used by more than two boundary faces, and (m,) vertices around which
    the boundary faces form more than one fan (parts touching at a vertex)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = tets[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3)
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    bf = faces[cnt[inv.ravel()] == 1]
    nf = len(bf)
    e = np.concatenate([bf[:, [0, 1]], bf[:, [1, 2]], bf[:, [2, 0]]])  # edge r of face f at row r*nf + f
    es = np.sort(e, axis=1)
    u, einv, ec = np.unique(es, axis=0, return_inverse=True, return_counts=True)
    einv = einv.ravel()
    bad_e = u[ec > 2]
    # corners (face f, local vertex i) -> id 3 f + i; join the corners of two faces
    # that share a manifold edge, at each end of the edge
    rows = np.arange(3 * nf)
    f_of = rows % nf
    man = ec[einv] == 2
    order = np.argsort(einv[man], kind="stable")
    rr = rows[man][order]
    first, second = rr[0::2], rr[1::2]  # the two face-edges of each manifold edge
    ii, jj = [], []
    for end in (0, 1):
        va = e[first, end]
        # local index of vertex va in each face
        la = np.argmax(bf[f_of[first]] == va[:, None], axis=1)
        lb = np.argmax(bf[f_of[second]] == va[:, None], axis=1)
        ii.append(3 * f_of[first] + la)
        jj.append(3 * f_of[second] + lb)
    ii, jj = np.concatenate(ii), np.concatenate(jj)
    g = coo_matrix((np.ones(len(ii)), (ii, jj)), shape=(3 * nf, 3 * nf))
    _, lab = connected_components(g, directed=False)
    vert = bf.ravel()  # corner 3 f + i is vertex bf[f, i]
    pairs = np.unique(np.stack([vert, lab]), axis=1)
    vv, nfans = np.unique(pairs[0], return_counts=True)
    return bad_e, vv[nfans > 1]


def _fallback(V, F, h, seed=0, feature_angle=30.0, sliver_quality=0.05, **extra):
    if extra:
        raise MeshError(f"from_surface(method='fallback'): unknown options {sorted(extra)}")
    import trimesh
    from scipy.spatial import Delaunay, cKDTree

    rng = np.random.default_rng(seed)
    surf = trimesh.Trimesh(V, F, process=False)
    tri = V[F]
    # --- surface points: sharp feature edges first, then an even area sampling
    adj_e = surf.face_adjacency_edges[surf.face_adjacency_angles > np.radians(feature_angle)]
    corners = np.unique(adj_e.ravel())
    # points along the feature edges at spacing <= h/4 (vectorised over edges)
    nseg = np.ceil(np.linalg.norm(V[adj_e[:, 1]] - V[adj_e[:, 0]], axis=1) / (0.25 * h)).astype(np.int64)
    nseg = np.maximum(nseg, 1)
    e_id = np.repeat(np.arange(len(adj_e)), nseg - 1)
    step = np.arange(len(e_id)) - np.repeat(np.cumsum(nseg - 1) - (nseg - 1), nseg - 1) + 1
    t = (step / nseg[e_id])[:, None]
    seg = V[adj_e[e_id, 0]] + t * (V[adj_e[e_id, 1]] - V[adj_e[e_id, 0]])
    feat = np.concatenate([V[corners], seg]) if len(corners) else np.zeros((0, 3))
    if len(feat):
        feat = feat[np.concatenate([np.arange(len(corners)), len(corners) + rng.permutation(len(feat) - len(corners))])]
    area = float(surf.area)
    n_dense = int(np.ceil(12.0 * area / h**2))
    fa = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    fid = rng.choice(len(F), size=n_dense, p=fa / fa.sum())
    u, v = rng.random(n_dense), rng.random(n_dense)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    dense = tri[fid, 0] + u[:, None] * (tri[fid, 1] - tri[fid, 0]) + v[:, None] * (tri[fid, 2] - tri[fid, 0])
    cand = np.concatenate([feat, dense])
    spts = cand[_thin(cand, 0.6 * h)]
    # --- interior: BCC lattice at least h/2 from the surface (distance from the dense samples)
    lo, hi = V.min(axis=0), V.max(axis=0)
    lat = _bcc_lattice(lo, hi, h)
    lat = lat[np.all((lat > lo) & (lat < hi), axis=1)]
    dtree = cKDTree(np.concatenate([dense, V, feat]))
    d_lat, _ = dtree.query(lat)
    keep = d_lat > 0.5 * h
    lat, d_lat = lat[keep], d_lat[keep]
    # the BCC lattice's Delaunay tetrahedralisation is unique (no four cospherical
    # points), but where points were removed near the surface, cube faces become
    # cospherical: jitter the points near the surface to make them generic.
    near = d_lat < 2.0 * h
    lat[near] += rng.uniform(-0.1 * h, 0.1 * h, size=(int(near.sum()), 3))
    if len(lat):
        lat = lat[np.abs(winding_numbers(lat, tri)) > 0.5]
    pts = np.concatenate([spts, lat])
    if len(pts) < 4:
        raise MeshError(f"from_surface: size {h:.3g} m is too coarse for this surface (only {len(pts)} points); use a smaller size")
    # --- Delaunay, keep tetrahedra whose centroid is inside
    dt = Delaunay(pts)
    all_t = np.asarray(dt.simplices, dtype=np.int64)
    nbr = np.asarray(dt.neighbors, dtype=np.int64)  # across the face opposite vertex k
    q_all, vol = _quality(pts, all_t)
    all_t[vol < 0] = all_t[vol < 0][:, [0, 1, 3, 2]]
    nbr[vol < 0] = nbr[vol < 0][:, [0, 1, 3, 2]]
    q_all = np.abs(q_all)
    inside = np.abs(winding_numbers(pts[all_t].mean(axis=1), tri)) > 0.5
    all_t, q_all, inside, nbr, n_flipped = _flip_flat(pts, all_t, q_all, inside, nbr, tri)
    flat = inside & (q_all < 1e-6)
    keep = inside & ~flat
    # --- peel slivers off the boundary
    peeled = 0
    for _ in range(8):
        idx = np.flatnonzero(keep)
        bad = idx[(q_all[idx] < sliver_quality) & (_boundary_face_count(all_t[idx]) > 0)]
        if bad.size == 0:
            break
        peeled += bad.size
        keep[bad] = False
    # --- non-manifold boundary edges (two parts touching along an edge): add the
    # well-shaped Delaunay tetrahedra around them that were left out, else remove
    # the loosely attached ones (two or more boundary faces) around them
    n = len(pts)
    edge_key = np.sort(all_t[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]], axis=2)
    edge_key = edge_key[..., 0] * n + edge_key[..., 1]  # (T, 6)
    added = removed = 0
    for _ in range(12):
        nm_e, nm_v = _nonmanifold(all_t[keep])
        if len(nm_e):
            inc = np.isin(edge_key, nm_e[:, 0] * n + nm_e[:, 1]).any(axis=1)
        elif len(nm_v):
            inc = np.isin(all_t, nm_v).any(axis=1)
        else:
            break
        add = inc & ~keep & ~flat & (q_all >= sliver_quality)
        if add.any():
            keep |= add
            added += int(add.sum())
            continue
        idx = np.flatnonzero(keep & inc)
        rem = idx[_boundary_face_count(all_t[keep])[np.searchsorted(np.flatnonzero(keep), idx)] >= 2]
        if rem.size == 0:
            break
        keep[rem] = False
        removed += rem.size
    # --- fill enclosed voids: left-out tetrahedra not connected to the outside
    out = np.flatnonzero(~keep)
    filled = 0
    if out.size:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        nb = nbr[out]  # -1: the convex hull's outside
        pos = np.full(len(all_t) + 1, -1)
        pos[out] = np.arange(out.size)
        pos[-1] = out.size  # a node for "outside the hull"
        nbp = pos[nb]  # -1 where the neighbour is kept
        r, c = np.nonzero(nbp >= 0)
        g = coo_matrix((np.ones(r.size), (r, nbp[r, c])), shape=(out.size + 1, out.size + 1))
        _, lab = connected_components(g, directed=False)
        void = lab[:-1] != lab[-1]
        fill = out[void & ~flat[out]]
        keep[fill] = True
        filled = fill.size
    tets = all_t[keep]
    q = q_all[keep]
    if len(tets) == 0:
        raise MeshError(f"from_surface: no tetrahedra left inside the surface at size {h:.3g} m; use a smaller size")
    nm_e, nm_v = _nonmanifold(tets)
    n_nm = len(nm_e) + len(nm_v)
    notes = [f"fallback: {len(spts)} surface and {len(lat)} interior points, {len(all_t)} Delaunay tetrahedra, "
             f"{int(inside.sum())} with the centroid inside ({n_flipped} flat ones flipped away, {int(flat.sum())} "
             f"dropped), {peeled} boundary "
             f"slivers (quality < {sliver_quality:g}) peeled, {added} added and {removed} removed to make the boundary "
             f"manifold, {filled} filling enclosed voids" + (f" ({len(nm_e)} non-manifold edges and {len(nm_v)} vertices remain: a smaller size resolves "
                "them)" if n_nm else "")
             + f"; worst quality {q.min():.3g}, median {np.median(q):.3g}"]
    used = np.zeros(len(pts), dtype=bool)
    used[tets.ravel()] = True
    remap = np.cumsum(used) - 1
    return pts[used], remap[tets], notes
