"""Mesh generators (SI units: metres).

* :func:`beam`: a box split into hexahedra, each cut into 6 tetrahedra
  (Kuhn/Freudenthal subdivision: conforming, all positively oriented).
* :func:`trunk`: a tapered, grooved trunk like the SoftRobots "Trunk", built as a
  structured mesh (no tetrahedraliser needed), and :func:`trunk_cables`, its 8
  cable routings.

The trunk
---------
Axis +z from the base (z = 0) to the tip (z = `length`), circular cross-section
whose radius falls linearly from `radius_base` to `radius_tip` (195 mm, 13 mm,
5 mm by default). Each axial layer carries the same polar grid: a centre node and
`n_radial` rings, ring k holding `sectors` * k nodes (radii evenly spaced inside
the groove core and outside it), triangulated ring by ring; successive layers
are joined by prisms, each cut into 3 tetrahedra with the diagonals chosen by
node index so that neighbouring prisms conform.

The SoftRobots mesh is grooved (38 900 mm^3 where the smooth cone has 52 900).
This one is too, and matches that volume by its grooves (the radii stay 13 and
5 mm): by default 9 annular grooves, one midway between each two successive
cable-point pairs of :func:`trunk_cables` (centred at z = 32.74 + 17.485 j mm,
j = 0..8), cut down to `core` = half the local radius, with flat walls
z = const that are mesh layers (so the geometry is exact at every resolution).
Every cable routing point therefore lies inside a solid disc, at least 1.6 mm
from a groove wall, while the cables cross the grooves as on the real robot.
The groove width is solved so that the meshed volume is exactly
`volume_fraction` (38 900 / 52 889) of the smooth cone of the given radii, i.e.
38 900 mm^3 for the default dimensions, whatever the resolution: 6.80 mm for
the "softrobots" preset, 7.54 mm for "paper" (the polygonal sections differ), and
towards 8.2 mm as the section becomes circular.

Presets (measured, default dimensions):

==============  ===================  =====  =====  ============
preset          resolution           nodes  tets   volume
==============  ===================  =====  =====  ============
"softrobots"    (2, 30), 6 sectors   709    2052   38 900 mm^3
"paper"         (3, 32), 7 sectors   1577   5103   38 900 mm^3
==============  ===================  =====  =====  ============

(the shared SoftRobots mesh: 709 nodes, 1972 tets; the paper's: 1557 / 5157).

`resolution` may also be given as ``(n_radial, n_axial[, sectors])``:
`n_radial` rings in the cross-section (>= 2 with grooves), ring k holding
``sectors * k`` nodes (6 by default), and an axial spacing of at most
length / `n_axial` (each interval between groove walls is split evenly, at least
once); or as a float target element size h [m]: n_radial = round(radius_base / h),
n_axial = round(length / h).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import permutations

import numpy as np

from warpsoft.errors import MeshError
from warpsoft.mesh.tetmesh import TetMesh, signed_volumes

__all__ = ["beam", "trunk", "trunk_cables", "TrunkGrooves", "TRUNK_PRESETS"]

# -------------------------------------------------------------------------- beam


def beam(size=(0.1, 0.01, 0.01), cells=(20, 2, 2), origin=(0.0, 0.0, 0.0)) -> TetMesh:
    """A box [origin, origin + size] [m] meshed with nx*ny*nz hexahedra, each cut
    into 6 tetrahedra along its (+x, +y, +z) diagonal (Kuhn/Freudenthal): a
    conforming mesh of (nx+1)(ny+1)(nz+1) nodes and 6 nx ny nz tetrahedra, all
    positively oriented. Node (i, j, k) has index i + (nx+1) (j + (ny+1) k).
    """
    size = np.asarray(size, dtype=np.float64).reshape(-1)
    origin = np.asarray(origin, dtype=np.float64).reshape(-1)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise MeshError(f"beam: size must be three positive lengths (L, W, H) in metres; got {size.tolist()}")
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise MeshError(f"beam: origin must be a finite 3-vector in metres; got {origin.tolist()}")
    c = np.asarray(cells).reshape(-1)
    if c.shape != (3,) or np.any(c != np.round(c)) or np.any(c < 1):
        raise MeshError(f"beam: cells must be three positive integers (nx, ny, nz); got {list(np.asarray(cells).ravel())}")
    nx, ny, nz = (int(v) for v in c)
    xs = [origin[d] + size[d] * np.linspace(0.0, 1.0, n + 1) for d, n in enumerate((nx, ny, nz))]
    X, Y, Z = np.meshgrid(*xs, indexing="ij")
    nodes = np.stack([X.ravel(order="F"), Y.ravel(order="F"), Z.ravel(order="F")], axis=1)
    sx, sy = 1, nx + 1
    sz = (nx + 1) * (ny + 1)
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    base = (i * sx + j * sy + k * sz).ravel()
    step = np.array([sx, sy, sz])
    tets = []
    for perm in permutations(range(3)):
        offs = np.cumsum([0] + [step[a] for a in perm])  # 000 -> e_p0 -> e_p0+e_p1 -> 111
        t = base[:, None] + offs[None, :]
        parity = np.linalg.det(np.eye(3)[list(perm)])  # sign of the permutation
        if parity < 0:
            t = t[:, [0, 2, 1, 3]]
        tets.append(t)
    tets = np.concatenate(tets, axis=0).astype(np.int64)
    mesh = TetMesh(nodes, tets)
    mesh.metadata.update(kind="beam", size=tuple(size), cells=(nx, ny, nz), origin=tuple(origin))
    return mesh


# -------------------------------------------------------------------------- trunk

_SOFA_LENGTH = 0.195  # the SoftRobots trunk, metres
_SOFA_RB, _SOFA_RT = 0.013, 0.005
_SOFA_CABLE_R0, _SOFA_CABLE_R1 = 0.010, 0.002  # cable line: radius 10 mm at z = 0 to 2 mm at z = 195 mm
_SOFA_Z0, _SOFA_DZ, _SOFA_STEP = 0.021, 0.006, 0.0175  # first point, pair offset, step along the cable line
#: volume of the shared SoftRobots mesh over that of the smooth cone of the same radii
SOFTROBOTS_VOLUME_FRACTION = 38.9e-6 / (np.pi * _SOFA_LENGTH / 3 * (_SOFA_RB**2 + _SOFA_RB * _SOFA_RT + _SOFA_RT**2))

#: preset name -> (n_radial, n_axial, sectors)
TRUNK_PRESETS = {"softrobots": (2, 30, 6), "paper": (3, 32, 7)}


@dataclass(frozen=True)
class TrunkGrooves:
    """Annular grooves of the trunk.

    centres : z of the groove centres [m]; None: midway between successive
        cable-point pairs (9 grooves, like the SoftRobots trunk's 10 between
        its discs).
    width : axial width [m]; None: solved so that the meshed volume is
        `volume_fraction` times the smooth cone's.
    core : radius of the groove bottom over the local outer radius, in (0, 1).
    volume_fraction : target volume over the smooth cone's (38 900 / 52 889 by
        default, the shared SoftRobots mesh's ratio); used when width is None.
    """

    centres: tuple | None = None
    width: float | None = None
    core: float = 0.5
    volume_fraction: float = field(default=float(SOFTROBOTS_VOLUME_FRACTION))


def _cable_layout(length, radius_base, radius_tip, n_pairs):
    """z [m] and radius [m] of the first `n_pairs` routing-point pairs, (n_pairs, 2) each,
    the SoftRobots pattern scaled to the given trunk."""
    s = length / _SOFA_LENGTH
    r0 = radius_base * _SOFA_CABLE_R0 / _SOFA_RB
    r1 = radius_tip * _SOFA_CABLE_R1 / _SOFA_RT
    d = np.array([r1 - r0, length])
    d /= np.linalg.norm(d)
    j = np.arange(n_pairs, dtype=np.float64)
    along = _SOFA_STEP * s * j
    z = np.stack([_SOFA_Z0 * s + d[1] * along, (_SOFA_Z0 + _SOFA_DZ) * s + d[1] * along], axis=1)
    r = np.repeat((r0 + d[0] * along)[:, None], 2, axis=1)
    return z, r, r0


def _ring_fractions(n_radial, core):
    """Radius fractions of the rings: uniform inside the groove core, uniform outside it."""
    if core is None:
        return np.arange(1, n_radial + 1) / n_radial, n_radial
    n_core = int(np.clip(np.floor(core * n_radial + 1e-9), 1, n_radial - 1))
    inner = core * np.arange(1, n_core + 1) / n_core
    outer = core + (1.0 - core) * np.arange(1, n_radial - n_core + 1) / (n_radial - n_core)
    return np.concatenate([inner, outer]), n_core


def _cross_section(fractions, sectors=6):
    """Polar grid of a unit disc, ring k holding sectors*k nodes: (n, 2) points,
    (m, 3) triangles, (m,) ring of each triangle (1-based)."""
    pts = [np.zeros((1, 2))]
    first = [0]
    angles = [np.zeros(1)]
    for k, rho in enumerate(fractions, start=1):
        a = 2 * np.pi * np.arange(sectors * k) / (sectors * k)
        pts.append(rho * np.stack([np.cos(a), np.sin(a)], axis=1))
        first.append(first[-1] + len(angles[-1]))
        angles.append(a)
    tris, ring = [], []
    for k in range(1, len(fractions) + 1):
        o0, no = first[k], sectors * k
        if k == 1:
            for j in range(no):
                tris.append((0, o0 + j, o0 + (j + 1) % no))
                ring.append(k)
            continue
        i0, ni = first[k - 1], sectors * (k - 1)
        ai = np.append(angles[k - 1], 2 * np.pi)
        ao = np.append(angles[k], 2 * np.pi)
        i = j = 0
        while i < ni or j < no:  # merge the two rings by angle
            if j < no and (i == ni or ao[j + 1] <= ai[i + 1] + 1e-12):
                tris.append((i0 + i % ni, o0 + j, o0 + (j + 1) % no))
                j += 1
            else:
                tris.append((i0 + i, o0 + j % no, i0 + (i + 1) % ni))
                i += 1
            ring.append(k)
    return np.concatenate(pts), np.array(tris, dtype=np.int64), np.array(ring)


def _polygon_coeff(n, rho):
    """Area of a regular n-gon inscribed in the circle of radius rho (unit outer radius)."""
    return 0.5 * n * np.sin(2 * np.pi / n) * rho**2


def _int_r2(z1, z2, rb, rt, L):
    """Integral of R(z)^2 dz over [z1, z2], R linear from rb (z = 0) to rt (z = L)."""
    a = (rt - rb) / L
    R1, R2 = rb + a * z1, rb + a * z2
    if abs(a) < 1e-15:
        return rb**2 * (z2 - z1)
    return (R2**3 - R1**3) / (3 * a)


def _parse_resolution(preset, resolution, length, radius_base):
    if resolution is None:
        if preset not in TRUNK_PRESETS:
            raise MeshError(f"trunk: unknown preset {preset!r}; use one of {sorted(TRUNK_PRESETS)} or give resolution=(n_radial, n_axial)")
        return TRUNK_PRESETS[preset]
    if np.isscalar(resolution):
        h = float(resolution)
        if not np.isfinite(h) or h <= 0:
            raise MeshError(f"trunk: a resolution given as a size must be a positive length in metres; got {resolution!r}")
        return max(2, int(round(radius_base / h))), max(2, int(round(length / h))), 6
    r = tuple(resolution)
    if len(r) == 2:
        r = r + (6,)
    if len(r) != 3 or any(int(v) != v or v < 1 for v in r) or r[2] < 3:
        raise MeshError(f"trunk: resolution must be (n_radial, n_axial[, sectors >= 3]) positive integers or a size in "
                        f"metres; got {resolution!r}")
    return int(r[0]), int(r[1]), int(r[2])


def trunk(preset: str = "softrobots", *, resolution=None, length: float = 0.195, radius_base: float = 0.013,
          radius_tip: float = 0.005, grooves="softrobots") -> TetMesh:
    """A tapered, grooved trunk like the SoftRobots one (see the module docstring).

    Parameters
    ----------
    preset : {"softrobots", "paper"}
        "softrobots": about 700 nodes (the shared mesh has 709); "paper": about
        1557 nodes / 5157 tetrahedra (the paper's mesh). Ignored when
        `resolution` is given.
    resolution : (n_radial, n_axial[, sectors]) or float, optional
        Rings in the cross-section, layers along the axis (about) and nodes of
        the first ring (6), or a target element size [m].
    length, radius_base, radius_tip : float
        Axial length [m] (base at z = 0, tip at z = length) and outer radii [m].
    grooves : "softrobots", None, or TrunkGrooves
        The default grooves (volume 38 900 mm^3 at the default dimensions),
        none (a smooth tapered cylinder), or explicit ones.

    Returns
    -------
    TetMesh
        In metres; ``mesh.metadata`` holds the parameters (used by
        :func:`trunk_cables`), including the groove centres and width.
    """
    for name, v in (("length", length), ("radius_base", radius_base), ("radius_tip", radius_tip)):
        if not np.isfinite(v) or v <= 0:
            raise MeshError(f"trunk: {name} must be a positive length in metres; got {v!r}")
    L, rb, rt = float(length), float(radius_base), float(radius_tip)
    n_radial, n_axial, sectors = _parse_resolution(preset, resolution, L, rb)
    if grooves is False or grooves is None:
        g = None
    elif isinstance(grooves, str):
        if grooves != "softrobots":
            raise MeshError(f"trunk: grooves must be 'softrobots', None or a TrunkGrooves; got {grooves!r}")
        g = TrunkGrooves()
    elif isinstance(grooves, TrunkGrooves):
        g = grooves
    else:
        raise MeshError(f"trunk: grooves must be 'softrobots', None or a TrunkGrooves; got {type(grooves).__name__}")

    if g is not None:
        if not 0 < g.core < 1:
            raise MeshError(f"trunk: grooves.core (groove bottom radius / outer radius) must lie in (0, 1); got {g.core}")
        if n_radial < 2:
            raise MeshError("trunk: a grooved trunk needs n_radial >= 2 rings (one inside the groove core); raise the resolution or pass grooves=None")
    fractions, n_core = _ring_fractions(n_radial, None if g is None else g.core)
    pts2, tris, tri_ring = _cross_section(fractions, sectors)

    centres = np.zeros(0)
    width = 0.0
    if g is not None:
        if g.centres is None:
            zc, _, _ = _cable_layout(L, rb, rt, 10)
            centres = 0.5 * (zc[:-1, 1] + zc[1:, 0])
            gap = float(np.min(zc[1:, 0] - zc[:-1, 1]))  # free length between successive pairs
            w_cap = 0.72 * gap  # keeps every cable point >= 14% of the gap (1.6 mm) from a groove wall
        else:
            centres = np.sort(np.asarray(g.centres, dtype=np.float64).ravel())
            if centres.size == 0 or not np.all(np.isfinite(centres)) or centres[0] <= 0 or centres[-1] >= L:
                raise MeshError(f"trunk: groove centres must be finite and inside (0, length={L}) m; got {centres.tolist()}")
            w_cap = np.inf
        w_max = min(w_cap, 2 * centres[0], 2 * (L - centres[-1]),
                    float(np.min(np.diff(centres))) if centres.size > 1 else np.inf)
        a_out = _polygon_coeff(sectors * n_radial, 1.0)
        a_core = _polygon_coeff(sectors * n_core, fractions[n_core - 1])

        def vol(w):
            cut = sum(_int_r2(c - w / 2, c + w / 2, rb, rt, L) for c in centres)
            return a_out * _int_r2(0, L, rb, rt, L) - (a_out - a_core) * cut

        if g.width is None:
            target = g.volume_fraction * np.pi * _int_r2(0, L, rb, rt, L)
            if not vol(0.0) > target > vol(w_max):
                raise MeshError(
                    f"trunk: cannot reach {g.volume_fraction:.3f} of the smooth volume with these grooves: the volume "
                    f"ranges over [{vol(w_max) * 1e9:.0f}, {vol(0.0) * 1e9:.0f}] mm^3 for widths 0..{w_max * 1e3:.2f} mm, "
                    f"target {target * 1e9:.0f} mm^3; change grooves.core, volume_fraction or centres"
                )
            from scipy.optimize import brentq
            width = brentq(lambda w: vol(w) - target, 0.0, w_max, xtol=1e-14, rtol=1e-13)
        else:
            width = float(g.width)
            if not 0 < width < w_max:
                raise MeshError(f"trunk: groove width must be in (0, {w_max:.4g}) m so that grooves stay apart and inside the trunk; got {g.width!r}")

    # axial layers: breakpoints at the ends and the groove walls, each interval split evenly
    brk = np.unique(np.concatenate([[0.0, L], centres - width / 2, centres + width / 2]))
    h = L / n_axial
    zs = [np.array([0.0])]
    for a, b in zip(brk[:-1], brk[1:]):
        n = max(1, int(np.ceil((b - a) / h - 1e-9)))
        zs.append(a + (b - a) * np.arange(1, n + 1) / n)
    z = np.concatenate(zs)
    z[-1] = L
    mid = 0.5 * (z[:-1] + z[1:])
    in_groove = np.zeros(len(mid), dtype=bool)
    for c in centres:
        in_groove |= np.abs(mid - c) < width / 2

    n_loc = len(pts2)
    R = rb + (rt - rb) * z / L
    nodes = np.empty((len(z), n_loc, 3))
    nodes[:, :, :2] = pts2[None, :, :] * R[:, None, None]
    nodes[:, :, 2] = z[:, None]
    nodes = nodes.reshape(-1, 3)

    t = np.sort(tris, axis=1)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    core_tri = tri_ring <= n_core
    blocks = []
    for s in range(len(mid)):
        sel = core_tri if in_groove[s] else slice(None)
        A, B, C = a[sel] + s * n_loc, b[sel] + s * n_loc, c[sel] + s * n_loc
        A1, B1, C1 = A + n_loc, B + n_loc, C + n_loc
        blocks += [np.stack(q, axis=1) for q in ((A, B, C, C1), (A, B, B1, C1), (A, A1, B1, C1))]
    tets = np.concatenate(blocks).astype(np.int64)
    neg = signed_volumes(nodes, tets) < 0
    tets[neg] = tets[neg][:, [0, 1, 3, 2]]
    # drop the outer-ring nodes of layers inside grooves (used by no tetrahedron)
    used = np.zeros(len(nodes), dtype=bool)
    used[tets.ravel()] = True
    remap = np.cumsum(used) - 1
    nodes, tets = nodes[used], remap[tets]

    mesh = TetMesh(nodes, tets)
    mesh.metadata.update(
        kind="trunk", length=L, radius_base=rb, radius_tip=rt, resolution=(n_radial, n_axial, sectors),
        layers=z, groove_centres=centres, groove_width=width,
        groove_core=None if g is None else float(fractions[n_core - 1]),
    )
    return mesh


def trunk_cables(mesh: TetMesh | None = None, *, length: float | None = None, radius_base: float | None = None,
                 radius_tip: float | None = None, long_points: int = 21, short_points: int = 10,
                 check: bool = True) -> list[tuple[str, np.ndarray]]:
    """The 8 cable routings of the SoftRobots trunk, scaled to a generated trunk.

    As in the SoftRobots scene (README of the shared data), in millimetres for
    the default 195 mm trunk: cable i (i = 0..3) lies in the half-plane at angle
    pi/2 * (i + 1) from +x (L0/S0 along +y, L1/S1 along -x, ...). Its first point
    is the pull point on the base (z = 0) at radius 10; the others come in pairs
    at z = 21 + 17.485 j and 27 + 17.485 j, on the line from radius 10 at z = 0
    to radius 2 at z = 195 (direction (0, -8, 195)), i.e. radius 10 - 0.7173 j.
    Long cables L0..L3 take `long_points` points (21: up to z = 184.37), short
    ones S0..S3 `short_points` (10: up to z = 90.94). For other dimensions the
    axial positions scale with length / 0.195 m and the cable radii with the
    trunk's radii (10/13 of the base radius, 2/5 of the tip radius).

    Parameters
    ----------
    mesh : TetMesh, optional
        A mesh from :func:`trunk`: its dimensions are used and (with `check`)
        every point is verified to lie inside it (``mesh.locate`` distance 0).
    length, radius_base, radius_tip : float, optional
        Dimensions [m] (override the mesh's; default 0.195, 0.013, 0.005).

    Returns
    -------
    list of (name, (k, 3) ndarray [m])
        [("L0", ...), ..., ("L3", ...), ("S0", ...), ..., ("S3", ...)].
    """
    meta = mesh.metadata if mesh is not None else {}
    if mesh is not None and meta.get("kind") != "trunk" and None in (length, radius_base, radius_tip):
        raise MeshError("trunk_cables: this mesh was not made by warpsoft.mesh.trunk; give length, radius_base and radius_tip")
    L = float(length if length is not None else meta.get("length", _SOFA_LENGTH))
    rb = float(radius_base if radius_base is not None else meta.get("radius_base", _SOFA_RB))
    rt = float(radius_tip if radius_tip is not None else meta.get("radius_tip", _SOFA_RT))
    for name, n in (("long_points", long_points), ("short_points", short_points)):
        if int(n) != n or n < 2:
            raise MeshError(f"trunk_cables: {name} must be an integer >= 2 (the pull point and at least one routing point); got {n!r}")
    n_max = max(int(long_points), int(short_points))
    n_pairs = (n_max - 1 + 1) // 2
    zc, rc, r0 = _cable_layout(L, rb, rt, n_pairs)
    z_all = np.concatenate([[0.0], zc.ravel()])
    r_all = np.concatenate([[r0], rc.ravel()])
    if z_all[n_max - 1] > L:
        raise MeshError(f"trunk_cables: {n_max} points would run to z = {z_all[n_max - 1]:.4g} m, past the tip at {L:.4g} m; use fewer points")
    cables = []
    for kind, n in (("L", int(long_points)), ("S", int(short_points))):
        for i in range(4):
            th = np.pi / 2 * (i + 1)
            pts = np.stack([r_all[:n] * np.cos(th), r_all[:n] * np.sin(th), z_all[:n]], axis=1)
            pts[np.abs(pts) < 1e-15] = 0.0
            cables.append((f"{kind}{i}", pts))
    if mesh is not None and check:
        allp = np.concatenate([p for _, p in cables])
        _, _, dist = mesh.locate(allp)
        if np.any(dist > 0):
            k = int(np.argmax(dist))
            offs = np.cumsum([0] + [len(p) for _, p in cables])
            ci = int(np.searchsorted(offs, k, side="right") - 1)
            raise MeshError(
                f"trunk_cables: point {k - offs[ci]} of cable {cables[ci][0]} at {allp[k].tolist()} m lies {dist[k]:.3g} m "
                f"outside the mesh ({int(np.sum(dist > 0))} points outside); the grooves or radii cut the cable paths: "
                "use the default grooves or move them between the cable-point pairs"
            )
    return cables
