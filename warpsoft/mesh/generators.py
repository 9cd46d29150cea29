"""Mesh generators (SI units: metres).

* :func:`beam`: a box split into hexahedra, each cut into 6 tetrahedra
  (Kuhn/Freudenthal subdivision: conforming, all positively oriented).
* :func:`trunk`: a tapered, grooved trunk like the SoftRobots "Trunk", built as a
  structured mesh (no tetrahedraliser needed), and :func:`trunk_cables`, its 8
  cable routings.

The trunk
---------
Axis +z from the base (z = 0) to the tip (z = `length`), solid circular
cross-section whose outer radius falls linearly from `radius_base` to
`radius_tip` (195 mm, 13 mm and 5 mm by default: the SoftRobots trunk's length,
radii and taper). Ten annular grooves cut it into discs, one groove centred
between the two points of each cable-point pair of :func:`trunk_cables`
(z = 24 + 17.485 j mm, j = 0..9; the SoftRobots mesh's grooves sit at 24 + 17.5 j).
Each groove (:class:`TrunkGrooves`) is a cylindrical neck of radius
``neck_radius`` and axial length ``neck_length`` (5.5 mm) between two steep
conical flanks that pass ``clearance`` (0.25 mm) outside the cable routing
points beside the groove: every routing point lies inside the material, at the
edge of a disc, and the cables cross the grooves free (the SoftRobots mesh's
points lie on or up to 0.9 mm outside its groove flanks).

Why this shape: the SoftRobots mesh's grooves are V-shaped and narrow to 2.5 mm
(the first four) or 2 mm (the others) from radii of 12 to 5.5 mm, so nearly all
of the trunk's bending and torsional compliance sits in ten short, thin necks.
The earlier generated trunk (nine flat-walled grooves between the cable pairs,
cut down to half the local radius, 5.8 to 3.0 mm) had first six eigenfrequencies
34 to 73% above the SOFA mesh's. Linear
tetrahedra at these resolutions are not converged on thin necks, neither the
SOFA mesh's (coarse Gmsh tets, a neck of four nodes) nor these, so the neck radii
(SOFTROBOTS_NECK_RADII, 3.0 to 2.6 mm) are calibrated: they give the generated
presets the SOFA mesh's first six eigenfrequencies at the gravity equilibrium
(within 4%), its static sag, and its open loop after a cable release (settling
time within 2%, the same 9 oscillations); BENCHMARKS.md, "Generated trunk against
the SOFA mesh". The neck length sets the ratio of torsional to bending compliance
(a V-groove in this discretisation is two to three times softer in torsion than
the SOFA mesh at the base, and its torsion mode falls among the first six).

The mesh: each axial layer carries the same polar grid, a centre node and
`n_radial` rings, ring k holding `sectors` * k nodes, one of them on the +y axis,
scaled to the layer's section radius and to the circle's area (so that volume,
mass and second moments do not depend on the resolution). Layers sit at every
kink of the profile (the grooves' rims, neck ends), so the geometry is exact at
every resolution; each flank and each neck is `groove_layers` (1) element layer,
the discs, base and tip are split to an axial spacing of at most length /
`n_axial`. Successive layers are joined by prisms, each cut into 3 tetrahedra
(conforming); the cut pattern runs through the grid's mirror and rotation images
from layer to layer, so the mesh has no handedness and bends alike in every
direction.

Presets (measured, default dimensions; the SOFA SoftRobots mesh has 709 nodes,
1972 tets and 38 900 mm^3, the paper's 1557 nodes and 5157 tets):

==============  ==========================  =====  =====  ============
preset          (n_radial, n_axial, sect.)  nodes  tets   volume
==============  ==========================  =====  =====  ============
"softrobots"    (2, 20, 4)                  702    2544   39 207 mm^3
"paper"         (3, 35, 4)                  1550   6588   39 207 mm^3
==============  ==========================  =====  =====  ============

Both have the SOFA mesh's linear dynamics (same material, lumped mass, base
box). The calibration holds for 4 sectors and one element layer per flank and
neck: `n_radial` and `n_axial` may change (the discs are nearly rigid), but more
sectors or `groove_layers` > 1 resolve the necks better and give a softer trunk
(torsion first).

`resolution` may also be given as ``(n_radial, n_axial[, sectors])`` (4 sectors
by default) or as a float target element size h [m]: n_radial =
round(radius_base / h), n_axial = round(length / h).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np

from warpsoft.errors import MeshError
from warpsoft.mesh.tetmesh import TetMesh, signed_volumes

__all__ = ["beam", "trunk", "trunk_cables", "TrunkGrooves", "TRUNK_PRESETS", "TRUNK_SECTORS", "SOFTROBOTS_NECK_RADII",
           "SOFTROBOTS_NECK_LENGTH", "SOFTROBOTS_FLANK_CLEARANCE"]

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

#: number of grooves of the SoftRobots trunk: one per cable-point pair (z = 24 + 17.485 j mm, j = 0..9)
SOFTROBOTS_GROOVES = 10
#: neck radii [m] of the default trunk's grooves, base to tip, calibrated (module docstring) so that
#: the generated presets have the SOFA SoftRobots mesh's first six eigenfrequencies at the gravity
#: equilibrium and its open-loop release (that mesh's V-grooves narrow to 2.5 mm, the first four, and
#: 2 mm). Scaled by the local outer radius for other trunk dimensions.
SOFTROBOTS_NECK_RADII = (3.01e-3, 2.92e-3, 2.87e-3, 3.05e-3, 2.90e-3, 2.59e-3, 2.56e-3, 2.56e-3, 2.75e-3, 2.84e-3)
#: axial length [m] of each groove's cylindrical neck (scaled with the trunk's length), just under the
#: 6 mm between a pair's cable points; it sets the ratio of torsional to bending compliance (shorter:
#: softer in torsion)
SOFTROBOTS_NECK_LENGTH = 5.5e-3
#: radial clearance [m] of the groove flanks over the cable routing points beside them
SOFTROBOTS_FLANK_CLEARANCE = 0.25e-3
#: nodes of the first ring of the section grid (4: the calibrated cross-section)
TRUNK_SECTORS = 4

#: preset name -> (n_radial, n_axial, sectors)
TRUNK_PRESETS = {"softrobots": (2, 20, TRUNK_SECTORS), "paper": (3, 35, TRUNK_SECTORS)}


@dataclass(frozen=True)
class TrunkGrooves:
    """Annular grooves of the trunk (SI units).

    Groove j is centred on the plane z = ``centres[j]``: a cylindrical neck of
    radius ``neck_radius[j]`` over ``|z - centres[j]| <= neck_length[j] / 2``,
    between two conical flanks along which the section radius rises, with slope
    ``flank_slope[j]`` (radius gained per unit of axial length), back to the
    outer (tapered) radius. ``neck_length = 0`` gives a V-groove.

    centres : z of the groove centres [m]; None: the SoftRobots pattern, one
        groove centred between the two points of each cable-point pair of
        :func:`trunk_cables` (10 grooves, z = 24 + 17.485 j mm for the
        default 195 mm trunk; scaled with the length otherwise).
    neck_radius : radius of the groove bottom [m], one value or one per groove;
        None: SOFTROBOTS_NECK_RADII (scaled by the local outer radius for other
        trunk dimensions).
    neck_length : axial length of the neck [m], one value or one per groove,
        shorter than the pair offset (6 mm) when flank_slope is None; None:
        SOFTROBOTS_NECK_LENGTH (scaled with the trunk's length).
    flank_slope : radius gained per axial length along a flank (dimensionless,
        > 0), one value or one per groove; None: each flank rises just steeply
        enough to pass `clearance` outside the cable routing point beside it
        at the end of the pair offset (z = centre -+ 3 mm, the lower point's
        radius for both flanks), so every routing point lies inside the mesh,
        at the edge of a disc, and the cable crosses the groove free.
    clearance : [m], used when flank_slope is None; None: SOFTROBOTS_FLANK_CLEARANCE
        (scaled with the trunk's base radius).
    """

    centres: tuple | None = None
    neck_radius: float | tuple | None = None
    neck_length: float | tuple | None = None
    flank_slope: float | tuple | None = None
    clearance: float | None = None


def _cable_layout(length, radius_base, radius_tip, n_pairs):
    """z [m] and radius [m] of the first `n_pairs` routing-point pairs, (n_pairs, 2) each,
    the SoftRobots pattern scaled to the given trunk, and the radius of the pull point."""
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


def _cable_radius_at(z, length, radius_base, radius_tip):
    """Radius [m] of the routing points of a pair whose lower point is at height z [m]: the
    SoftRobots pattern (both points of pair j at radius r0 - 0.7173 j mm, the lower one at
    z = 21 + 17.485 j mm), scaled to the given trunk and read as a linear function of z."""
    s = length / _SOFA_LENGTH
    r0 = radius_base * _SOFA_CABLE_R0 / _SOFA_RB
    r1 = radius_tip * _SOFA_CABLE_R1 / _SOFA_RT
    return r0 + (r1 - r0) / length * (np.asarray(z, dtype=np.float64) - _SOFA_Z0 * s)


def _cross_section(fractions, sectors=TRUNK_SECTORS):
    """Polar grid of a unit disc, ring k at radius fractions[k - 1] holding sectors*k nodes: (n, 2) points,
    (m, 3) triangles, (m,) ring of each triangle (1-based).

    Every ring has a node on the +y axis (angle pi/2, where the cables L0 and
    S0 run). Two successive rings are joined by consuming their segments in the
    order of their mid-angles (no two coincide), so the triangulation has the
    grid's mirror symmetries: about every sector boundary and bisector, among
    them the y axis (x -> -x) for any number of sectors."""
    pts = [np.zeros((1, 2))]
    first = [0]
    angles = [np.zeros(1)]
    for k, rho in enumerate(fractions, start=1):
        a = 2 * np.pi * np.arange(sectors * k) / (sectors * k)
        pts.append(rho * np.stack([np.cos(a + np.pi / 2), np.sin(a + np.pi / 2)], axis=1))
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
        while i < ni or j < no:  # merge the two rings' segments by mid-angle
            if j < no and (i == ni or ao[j] + ao[j + 1] < ai[i] + ai[i + 1]):
                tris.append((i0 + i % ni, o0 + j, o0 + (j + 1) % no))
                j += 1
            else:
                tris.append((i0 + i, o0 + j % no, i0 + (i + 1) % ni))
                i += 1
            ring.append(k)
    return np.concatenate(pts), np.array(tris, dtype=np.int64), np.array(ring)


def _parse_resolution(preset, resolution, length, radius_base):
    if resolution is None:
        if preset not in TRUNK_PRESETS:
            raise MeshError(f"trunk: unknown preset {preset!r}; use one of {sorted(TRUNK_PRESETS)} or give resolution=(n_radial, n_axial)")
        return TRUNK_PRESETS[preset]
    if np.isscalar(resolution):
        h = float(resolution)
        if not np.isfinite(h) or h <= 0:
            raise MeshError(f"trunk: a resolution given as a size must be a positive length in metres; got {resolution!r}")
        return max(1, int(round(radius_base / h))), max(2, int(round(length / h))), TRUNK_SECTORS
    r = tuple(resolution)
    if len(r) == 2:
        r = r + (TRUNK_SECTORS,)
    if len(r) != 3 or any(int(v) != v or v < 1 for v in r) or r[2] < 3:
        raise MeshError(f"trunk: resolution must be (n_radial, n_axial[, sectors >= 3]) positive integers or a size in "
                        f"metres; got {resolution!r}")
    return int(r[0]), int(r[1]), int(r[2])


def _per_groove(value, n, name):
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size == 1:
        v = np.full(n, v[0])
    if v.size != n or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise MeshError(f"trunk: grooves.{name} must be one positive value or one per groove ({n}); got {np.asarray(value).tolist()}")
    return v


def _groove_geometry(g, L, rb, rt):
    """The grooves' centres, neck radii, flank slopes, rims (lo, hi) and neck ends (n0, n1) [m], checked."""
    if g.centres is None:
        zc, _, _ = _cable_layout(L, rb, rt, SOFTROBOTS_GROOVES)
        centres = zc.mean(axis=1)
        centres = centres[centres < L]
    else:
        centres = np.sort(np.asarray(g.centres, dtype=np.float64).ravel())
        if centres.size == 0 or not np.all(np.isfinite(centres)) or centres[0] <= 0 or centres[-1] >= L:
            raise MeshError(f"trunk: groove centres must be finite and inside (0, length={L}) m; got {centres.tolist()}")
    n = centres.size
    outer = rb + (rt - rb) * centres / L
    if g.neck_radius is None:
        # the SoftRobots values, scaled by the local outer radius of this trunk
        t = centres / L
        neck = np.asarray(SOFTROBOTS_NECK_RADII[:n]) if n <= len(SOFTROBOTS_NECK_RADII) else np.full(n, SOFTROBOTS_NECK_RADII[-1])
        neck = neck * outer / (_SOFA_RB + (_SOFA_RT - _SOFA_RB) * t)
    else:
        neck = _per_groove(g.neck_radius, n, "neck_radius")
    if np.any(neck >= outer):
        j = int(np.argmax(neck >= outer))
        raise MeshError(f"trunk: groove {j}'s neck radius {neck[j]:.4g} m is not inside the outer radius {outer[j]:.4g} m there")
    ell = SOFTROBOTS_NECK_LENGTH * L / _SOFA_LENGTH if g.neck_length is None else g.neck_length
    ell = np.asarray(ell, dtype=np.float64).reshape(-1)
    ell = np.full(n, ell[0]) if ell.size == 1 else ell
    if ell.size != n or not np.all(np.isfinite(ell)) or np.any(ell < 0):
        raise MeshError(f"trunk: grooves.neck_length must be one length >= 0 [m] or one per groove ({n}); got {g.neck_length!r}")
    if g.flank_slope is None:
        clearance = SOFTROBOTS_FLANK_CLEARANCE * rb / _SOFA_RB if g.clearance is None else float(g.clearance)
        if not np.isfinite(clearance) or clearance < 0:
            raise MeshError(f"trunk: grooves.clearance must be a length >= 0 in metres; got {g.clearance!r}")
        half = 0.5 * _SOFA_DZ * L / _SOFA_LENGTH  # half the pair offset, along z
        r_point = _cable_radius_at(centres - half, L, rb, rt)  # the outer (lower) point of each pair
        if np.any(ell >= 2 * half):
            raise MeshError(f"trunk: grooves.neck_length must be shorter than the pair offset {2 * half:.4g} m to clear the cable points")
        slope = (r_point + clearance - neck) / (half - ell / 2)
        if np.any(slope <= 0):
            j = int(np.argmax(slope <= 0))
            raise MeshError(f"trunk: groove {j}'s neck radius {neck[j]:.4g} m reaches beyond the cable points beside it; "
                            "give a smaller neck_radius or an explicit flank_slope")
    else:
        slope = _per_groove(g.flank_slope, n, "flank_slope")
    # where each flank meets the outer cone: neck + s (n0 - z) = rb + a z below, neck + s (z - n1) above
    a = (rt - rb) / L
    n0, n1 = centres - ell / 2, centres + ell / 2
    lo = (neck + slope * n0 - rb) / (slope + a)
    hi = np.minimum((rb - neck + slope * n1) / (slope - a), L)
    if lo[0] <= 0 or np.any(hi[:-1] >= lo[1:]):
        raise MeshError(f"trunk: the grooves overlap or reach the base (their rims span "
                        f"{np.round(np.stack([lo, hi], 1) * 1e3, 2).tolist()} mm); use steeper flanks or fewer grooves")
    return centres, neck, slope, lo, hi, n0, n1


def trunk(preset: str = "softrobots", *, resolution=None, length: float = 0.195, radius_base: float = 0.013,
          radius_tip: float = 0.005, grooves="softrobots", groove_layers: int | None = 1) -> TetMesh:
    """A tapered, grooved trunk like the SoftRobots one (see the module docstring).

    Parameters
    ----------
    preset : {"softrobots", "paper"}
        "softrobots": about 700 nodes (the shared mesh has 709); "paper": about
        1550 nodes (the paper's mesh has 1557, i.e. 9342 states). Both have the
        SOFA mesh's linear dynamics. Ignored when `resolution` is given.
    resolution : (n_radial, n_axial[, sectors]) or float, optional
        Rings in the cross-section, the largest axial spacing of the discs, base
        and tip as length / n_axial, and nodes of the first ring (4); or a
        target element size [m].
    length, radius_base, radius_tip : float
        Axial length [m] (base at z = 0, tip at z = length) and outer radii [m]
        (default 195, 13 and 5 mm, the SoftRobots trunk's).
    grooves : "softrobots", None, or TrunkGrooves
        The default grooves (SoftRobots pattern, calibrated), none (a smooth
        tapered cylinder), or explicit ones.
    groove_layers : int or None
        Element layers in each groove flank and neck (1: the calibrated mesh);
        None: split like the rest, to the axial spacing.

    Returns
    -------
    TetMesh
        In metres; ``mesh.metadata`` holds the parameters (used by
        :func:`trunk_cables`), including the grooves' centres, neck radii and
        flank slopes.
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

    a = (rt - rb) / L
    if g is None:
        centres = neck = slope = lo = hi = n0 = n1 = np.zeros(0)
    else:
        centres, neck, slope, lo, hi, n0, n1 = _groove_geometry(g, L, rb, rt)

    def radius(z):
        """Section radius [m] at height z: the cone, cut by every groove."""
        r = rb + a * z
        for b0, b1, n, s in zip(n0, n1, neck, slope):
            r = np.minimum(r, n + s * np.maximum(0.0, np.maximum(b0 - z, z - b1)))
        return r

    # axial layers: breakpoints at the ends and the grooves' rims and necks (the profile's kinks,
    # so the geometry is exact at every resolution), each interval split evenly
    brk = np.unique(np.concatenate([[0.0, L], lo, n0, n1, hi]))
    h = L / n_axial
    if groove_layers is not None and (int(groove_layers) != groove_layers or groove_layers < 1):
        raise MeshError(f"trunk: groove_layers must be a positive integer or None; got {groove_layers!r}")
    in_groove = {(round(float(z0), 12), round(float(z1), 12)) for z0, z1 in zip(np.r_[lo, n0, n1], np.r_[n0, n1, hi])}
    zs = [np.array([0.0])]
    for z0, z1 in zip(brk[:-1], brk[1:]):
        n = max(1, int(np.ceil((z1 - z0) / h - 1e-9)))
        if groove_layers is not None and (round(float(z0), 12), round(float(z1), 12)) in in_groove:
            n = int(groove_layers)
        zs.append(z0 + (z1 - z0) * np.arange(1, n + 1) / n)
    z = np.concatenate(zs)
    z[-1] = L

    pts2, tris, _ = _cross_section(np.arange(1, n_radial + 1) / n_radial, sectors)
    # the section polygon (n_out sides) is scaled to the area of the circle of the profile's radius,
    # so that areas, volume and mass (and, within 0.3% for n_out >= 8, second moments) do not
    # depend on the resolution
    n_out = sectors * n_radial
    pts2 = pts2 / np.sqrt(n_out * np.sin(2 * np.pi / n_out) / (2 * np.pi))
    n_loc = len(pts2)
    R = radius(z)
    nodes = np.empty((len(z), n_loc, 3))
    nodes[:, :, :2] = pts2[None, :, :] * R[:, None, None]
    nodes[:, :, 2] = z[:, None]
    nodes = nodes.reshape(-1, 3)

    # successive layers joined by prisms, each cut into 3 tetrahedra with the diagonals chosen by
    # one order of the section's nodes (every side face is cut from its first node at the bottom to
    # its last one at the top) so that neighbouring prisms conform. Layer by layer the order runs
    # through the images of the node index under the grid's symmetries (rotations by 2 pi / sectors,
    # each with and without the mirror x -> -x): successive layers are mirror images, so the mesh
    # has no handedness (one fixed order makes the trunk bend sideways under a load in its plane of
    # symmetry x = 0), and the rotations make its bending stiffness the same in every direction.
    def node_map(angle, flip):
        c, s_ = np.cos(angle), np.sin(angle)
        q = pts2 * np.array([-1.0 if flip else 1.0, 1.0])
        q = q @ np.array([[c, s_], [-s_, c]])
        return np.linalg.norm(q[:, None, :] - pts2[None, :, :], axis=2).argmin(axis=1)

    images = [node_map(2 * np.pi * j / sectors, flip) for j in range(sectors) for flip in (False, True)]
    blocks = []
    for s in range(len(z) - 1):
        t = np.take_along_axis(tris, np.argsort(images[s % len(images)][tris], axis=1), axis=1)
        A, B, C = t[:, 0] + s * n_loc, t[:, 1] + s * n_loc, t[:, 2] + s * n_loc
        A1, B1, C1 = A + n_loc, B + n_loc, C + n_loc
        blocks += [np.stack(q, axis=1) for q in ((A, B, C, C1), (A, B, B1, C1), (A, A1, B1, C1))]
    tets = np.concatenate(blocks).astype(np.int64)
    neg = signed_volumes(nodes, tets) < 0
    tets[neg] = tets[neg][:, [0, 1, 3, 2]]

    mesh = TetMesh(nodes, tets)
    mesh.metadata.update(
        kind="trunk", length=L, radius_base=rb, radius_tip=rt, resolution=(n_radial, n_axial, sectors),
        layers=z, groove_centres=centres, groove_neck_radii=neck, groove_neck_lengths=n1 - n0,
        groove_flank_slopes=slope, groove_rims=np.stack([lo, hi], axis=1), groove_layers=groove_layers,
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
                "use the default grooves (centred between the points of each pair, flank_slope=None keeps the points "
                "inside) or pass check=False to map outside points to the nearest element"
            )
    return cables
