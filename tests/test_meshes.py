"""Mesh generators: beam, trunk and the trunk's cables.

Truths: exact box volumes and topology; the shared SoftRobots trunk's facts
(README: 38 900 mm^3, 709 nodes; the paper: 1557 nodes) and its cable routing
formula; the cable points of the shared scene (trunk_cables.json); the trunk's
profile (exact polygon areas, grooves between the cable-point pairs). Its
dynamics against the SOFA mesh: test_trunk_dynamics.py.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from warpsoft.mesh import generators as meshes
from warpsoft.errors import MeshError
from warpsoft.mesh.tetmesh import TetMesh

SHARED = Path(__file__).resolve().parents[2] / "shared"
TRUNK_DIR = SHARED / "meshes" / "softrobots-trunk"

TRUNK_VOLUME = 38.9e-6  # m^3, the shared SoftRobots mesh


def euler_of_closed_surface(mesh):
    F = mesh.surface_triangles()
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    assert np.all(c == 2), "boundary not closed"
    return len(np.unique(F)) - len(u) + len(F)


def interior_faces_shared_by_two(mesh):
    f = np.sort(mesh.tets[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3), axis=1)
    _, c = np.unique(f, axis=0, return_counts=True)
    return np.all(c <= 2)


# ----------------------------------------------------------------------------- beam


@pytest.mark.parametrize("size,cells", [((1.0, 2.0, 3.0), (1, 1, 1)), ((0.1, 0.01, 0.02), (10, 2, 3)),
                                        ((0.3, 0.05, 0.05), (7, 3, 4))])
def test_beam_volume_counts_and_orientation(size, cells):
    m = meshes.beam(size, cells, origin=(-0.5, 0.25, 1.0))
    L, W, H = size
    nx, ny, nz = cells
    assert m.num_nodes == (nx + 1) * (ny + 1) * (nz + 1)
    assert m.num_tets == 6 * nx * ny * nz
    assert m.volume == pytest.approx(L * W * H, rel=1e-12)
    assert np.all(m.volumes() > 0) and m.report == []  # generated positively oriented
    # all elements of one hexahedron have the same volume (Kuhn: 1/6 of the cell)
    np.testing.assert_allclose(m.volumes(), L * W * H / m.num_tets, rtol=1e-9)
    lo, hi = m.bounds()
    np.testing.assert_allclose(lo, [-0.5, 0.25, 1.0], atol=1e-15)
    np.testing.assert_allclose(hi, np.array([-0.5, 0.25, 1.0]) + size, atol=1e-12)
    assert interior_faces_shared_by_two(m)  # conforming
    assert euler_of_closed_surface(m) == 2


def test_beam_bad_arguments():
    with pytest.raises(MeshError, match="size"):
        meshes.beam((0.1, 0.0, 0.01))
    with pytest.raises(MeshError, match="cells"):
        meshes.beam((0.1, 0.01, 0.01), (2, 0, 1))
    with pytest.raises(MeshError, match="cells"):
        meshes.beam((0.1, 0.01, 0.01), (2.5, 1, 1))


# ----------------------------------------------------------------------------- trunk


@pytest.fixture(scope="module")
def trunk_sr():
    return meshes.trunk("softrobots")


@pytest.fixture(scope="module")
def trunk_paper():
    return meshes.trunk("paper")


def test_trunk_softrobots_preset(trunk_sr):
    m = trunk_sr
    assert isinstance(m, TetMesh)
    assert abs(m.num_nodes - 709) <= 0.05 * 709
    assert m.volume == pytest.approx(TRUNK_VOLUME, rel=0.05)
    assert np.all(m.volumes() > 0) and m.report == []


def test_trunk_paper_preset(trunk_paper):
    m = trunk_paper
    # the paper's size: 1557 nodes, 9342 = 6 x 1557 states. A structured prism mesh has more
    # tetrahedra per node (4.2) than the paper's Delaunay mesh (3.3, 5157 tets), so only the node
    # count, which sets the model's dimension, is held to the paper's
    assert abs(m.num_nodes - 1557) <= 0.05 * 1557
    assert abs(6 * m.num_nodes - 9342) <= 0.05 * 9342
    assert m.num_tets < 4.5 * m.num_nodes
    assert m.volume == pytest.approx(TRUNK_VOLUME, rel=0.05)
    assert np.all(m.volumes() > 0) and m.report == []


def _polygon_area(m, z):
    """Area of the section polygon at layer height z (its outer ring: the largest-radius nodes)."""
    nodes = m.nodes[np.isclose(m.nodes[:, 2], z, rtol=0, atol=1e-12)]
    r = np.hypot(nodes[:, 0], nodes[:, 1])
    ring = nodes[np.isclose(r, r.max(), rtol=1e-9)]
    a = np.sort(np.arctan2(ring[:, 1], ring[:, 0]))
    n = len(a)
    np.testing.assert_allclose(np.diff(np.r_[a, a[0] + 2 * np.pi]), 2 * np.pi / n, atol=1e-9)  # regular
    return 0.5 * n * r.max() ** 2 * np.sin(2 * np.pi / n)


@pytest.mark.parametrize("which", ["trunk_sr", "trunk_paper"])
def test_trunk_shape(which, request):
    m = request.getfixturevalue(which)
    lo, hi = m.bounds()
    np.testing.assert_allclose([lo[2], hi[2]], [0.0, 0.195], atol=1e-12)
    # each section is a regular polygon with the area of the circle of the profile's radius:
    # 13 mm at the base, 5 mm at the tip, linear in between outside the grooves
    assert _polygon_area(m, 0.0) == pytest.approx(np.pi * 0.013**2, rel=1e-12)
    assert _polygon_area(m, 0.195) == pytest.approx(np.pi * 0.005**2, rel=1e-12)
    md = m.metadata
    rims = md["groove_rims"]
    disc_layers = [z for z in md["layers"] if not np.any((rims[:, 0] < z - 1e-12) & (z + 1e-12 < rims[:, 1]))]
    for z in disc_layers:
        assert _polygon_area(m, z) == pytest.approx(np.pi * (0.013 - 0.008 * z / 0.195) ** 2, rel=1e-9)
    # the grooves: 10 necks centred between the points of each cable pair (24 + 17.485 j mm), their
    # layers cut down to the neck radius
    j = np.arange(10)
    np.testing.assert_allclose(md["groove_centres"], 0.024 + 0.0175 * 195 / np.hypot(8.0, 195.0) * j, rtol=0, atol=1e-12)
    np.testing.assert_allclose(md["groove_neck_radii"], meshes.SOFTROBOTS_NECK_RADII, rtol=1e-12)
    for c, rn in zip(md["groove_centres"], md["groove_neck_radii"]):
        assert _polygon_area(m, c - 0.5 * meshes.SOFTROBOTS_NECK_LENGTH) == pytest.approx(np.pi * rn**2, rel=1e-9)
    r = np.hypot(m.nodes[:, 0], m.nodes[:, 1])
    assert np.all(r <= (0.013 - 0.008 * m.nodes[:, 2] / 0.195) * 1.06)  # within the (area-scaled) cone
    assert interior_faces_shared_by_two(m)
    assert euler_of_closed_surface(m) == 2  # one closed surface, no holes
    # mirror-symmetric about x = 0 (the plane of gravity and of cables L0, L2)
    mirrored = m.nodes * np.array([-1.0, 1.0, 1.0])
    d = np.linalg.norm(mirrored[:, None, :] - m.nodes[None, ::7, :], axis=2).min(axis=0)
    assert d.max() < 1e-12


def test_trunk_smooth_matches_the_cone_volume():
    # no grooves: the cone's pi L (rb^2 + rb rt + rt^2) / 3 (52 900 mm^3), exactly (area-scaled polygons)
    cone = np.pi * 0.195 / 3 * (0.013**2 + 0.013 * 0.005 + 0.005**2)
    for res in ((3, 10, 16), (1, 4, 4)):
        m = meshes.trunk(resolution=res, grooves=None)
        assert m.volume == pytest.approx(cone, rel=1e-9)


def test_trunk_explicit_resolutions_and_dimensions(trunk_sr):
    m1 = meshes.trunk(resolution=(2, 20))
    m2 = meshes.trunk(resolution=(4, 60))
    assert m2.num_nodes > 2 * m1.num_nodes
    for m in (m1, m2):  # the same shape: the same volume
        assert m.volume == pytest.approx(trunk_sr.volume, rel=1e-9)
    m3 = meshes.trunk(resolution=0.004)  # a target size in metres
    assert np.median(m3.element_size()) == pytest.approx(0.004, rel=0.5)
    # the default grooves scale with the trunk: a trunk scaled by k is the same mesh scaled by k
    k = 0.5
    m4 = meshes.trunk(length=0.195 * k, radius_base=0.013 * k, radius_tip=0.005 * k)
    np.testing.assert_allclose(m4.nodes, trunk_sr.nodes * k, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(m4.tets, trunk_sr.tets)
    # and other proportions
    L, rb, rt = 0.1, 0.01, 0.004
    m5 = meshes.trunk(length=L, radius_base=rb, radius_tip=rt)
    assert m5.bounds()[1][2] == pytest.approx(L)
    assert m5.volume < np.pi * L / 3 * (rb**2 + rb * rt + rt**2)
    # one element layer per groove flank and neck unless asked otherwise
    m6 = meshes.trunk(groove_layers=2)
    assert len(m6.metadata["layers"]) == len(trunk_sr.metadata["layers"]) + 30
    assert m6.volume == pytest.approx(trunk_sr.volume, rel=1e-9)


def test_trunk_bad_arguments():
    with pytest.raises(MeshError, match="preset"):
        meshes.trunk("octopus")
    with pytest.raises(MeshError, match="resolution"):
        meshes.trunk(resolution=(2,))
    with pytest.raises(MeshError, match="length"):
        meshes.trunk(length=-1.0)
    with pytest.raises(MeshError, match="not inside the outer radius"):
        meshes.trunk(grooves=meshes.TrunkGrooves(neck_radius=0.02))
    with pytest.raises(MeshError, match="neck_length"):
        meshes.trunk(grooves=meshes.TrunkGrooves(neck_length=0.007))
    with pytest.raises(MeshError, match="neck_radius"):
        meshes.trunk(grooves=meshes.TrunkGrooves(neck_radius=(0.002, 0.003)))
    with pytest.raises(MeshError, match="overlap"):
        meshes.trunk(grooves=meshes.TrunkGrooves(flank_slope=0.3))
    with pytest.raises(MeshError, match="groove_layers"):
        meshes.trunk(groove_layers=0)


# ----------------------------------------------------------------------------- cables


def test_trunk_cables_follow_the_softrobots_formula(trunk_sr):
    cables = meshes.trunk_cables(trunk_sr)
    names = [n for n, _ in cables]
    assert names == ["L0", "L1", "L2", "L3", "S0", "S1", "S2", "S3"]
    d = np.array([-8.0, 195.0]) / np.hypot(8.0, 195.0)  # (radial, axial) direction from the README
    for name, p in cables:
        k = 21 if name[0] == "L" else 10
        assert p.shape == (k, 3)
        i = int(name[1])
        pmm = p * 1e3
        # first point: the pull point on the base, radius 10 mm at angle pi/2 * i from +y
        np.testing.assert_allclose(pmm[0], [-10 * np.sin(np.pi / 2 * i), 10 * np.cos(np.pi / 2 * i), 0.0], atol=1e-9)
        j = np.arange((k - 1 + 1) // 2)
        z = np.stack([21 + 17.5 * d[1] * j, 27 + 17.5 * d[1] * j], axis=1).ravel()[: k - 1]
        r = np.repeat(10 + 17.5 * d[0] * j, 2)[: k - 1]
        np.testing.assert_allclose(pmm[1:, 2], z, atol=1e-9)
        np.testing.assert_allclose(np.hypot(pmm[1:, 0], pmm[1:, 1]), r, atol=1e-9)
        # each cable stays in its half-plane
        ang = np.arctan2(pmm[:, 1], pmm[:, 0])
        np.testing.assert_allclose(np.cos(ang - np.pi / 2 * (i + 1)), 1.0, atol=1e-12)
    last = {n: p[-1, 2] * 1e3 for n, p in cables}
    assert last["L0"] == pytest.approx(184.37, abs=0.01) and last["S0"] == pytest.approx(90.94, abs=0.01)


@pytest.mark.parametrize("which", ["trunk_sr", "trunk_paper"])
def test_trunk_cable_points_lie_inside_the_mesh(which, request):
    m = request.getfixturevalue(which)
    pts = np.concatenate([p for _, p in meshes.trunk_cables(m)])
    _, _, dist = m.locate(pts)
    assert np.all(dist == 0)


def test_trunk_cables_match_the_shared_scene():
    path = TRUNK_DIR / "trunk_cables.json"
    if not path.exists():
        pytest.skip(f"shared reference data {path} is absent (a user's checkout without ../shared); CI provides it")
    ref = json.loads(path.read_text())
    ours = dict(meshes.trunk_cables())
    for name, p in ours.items():
        r = ref[f"cable{name}"]
        pts = np.asarray(r["all_points"])[r["indices_used"]] * 1e-3
        # the scene rotates by 1.57 rad, not pi/2: 8e-3 mm at 10 mm radius
        np.testing.assert_allclose(p, pts, atol=5e-5)


def test_trunk_cables_scale_with_the_trunk():
    m = meshes.trunk(length=0.1, radius_base=0.01, radius_tip=0.004)
    cables = meshes.trunk_cables(m)
    p = dict(cables)["L0"]
    assert p[0, 1] == pytest.approx(0.01 * 10 / 13)
    assert p[1, 2] == pytest.approx(0.021 * 0.1 / 0.195)
    assert p[:, 2].max() < 0.1
    _, _, dist = m.locate(np.concatenate([q for _, q in cables]))
    assert np.all(dist == 0)


def test_trunk_cables_errors(trunk_sr):
    with pytest.raises(MeshError, match="past the tip"):
        meshes.trunk_cables(trunk_sr, long_points=25)
    with pytest.raises(MeshError, match="not made by"):
        meshes.trunk_cables(meshes.beam())
    with pytest.raises(MeshError, match="long_points"):
        meshes.trunk_cables(long_points=1)
    # grooves centred on the cable points cut them: the check names the point
    zc = 0.021 + 0.017485 * np.arange(10)
    cut = meshes.trunk(grooves=meshes.TrunkGrooves(centres=tuple(zc), neck_radius=0.002, neck_length=0.001,
                                                   flank_slope=2.0))
    with pytest.raises(MeshError, match="outside the mesh"):
        meshes.trunk_cables(cut)
