"""TetMesh: validation, geometry, point location, I/O and tetrahedralisation.

Truths used: exact volumes of boxes, the divergence theorem, topology (Euler
characteristic), exact distances to a box, brute-force searches, and the facts of
the shared SoftRobots trunk (README of ../shared/meshes/softrobots-trunk).
"""

import logging
import re
from pathlib import Path

import numpy as np
import pytest

from warpsoft.mesh import generators as meshes
from warpsoft.errors import MeshError
from warpsoft.mesh.tetmesh import TetMesh

SHARED = Path(__file__).resolve().parents[2] / "shared"
TRUNK_DIR = SHARED / "meshes" / "softrobots-trunk"


def need_shared(name):
    path = TRUNK_DIR / name
    if not path.exists():
        pytest.skip(f"shared reference data {path} is absent (a user's checkout without ../shared); CI provides it")
    return path


UNIT_TET_NODES = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])


def closed_surface_checks(mesh):
    """Edges of the boundary each shared by two faces; returns the Euler characteristic."""
    F = mesh.surface_triangles()
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    assert np.all(c == 2), f"{np.sum(c != 2)} boundary edges not shared by exactly two faces"
    return len(np.unique(F)) - len(u) + len(F)


def divergence_volume(mesh):
    """Volume from the boundary faces: sum of (area * outward normal . centroid) / 3."""
    x = mesh.nodes[mesh.surface_triangles()]
    n2a = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])  # 2 * area * unit normal
    return float(np.sum(np.einsum("ij,ij->i", n2a, x.mean(axis=1))) / 6.0)


# ----------------------------------------------------------------------------- basics


def test_single_tet_geometry():
    m = TetMesh(UNIT_TET_NODES * 0.01, [[0, 1, 2, 3]])
    assert m.num_nodes == 4 and m.num_tets == 1
    assert m.volume == pytest.approx(1e-6 / 6, rel=1e-14)
    assert m.volumes().shape == (1,)
    lo, hi = m.bounds()
    np.testing.assert_allclose(lo, 0)
    np.testing.assert_allclose(hi, 0.01)
    assert m.surface_triangles().shape == (4, 3)
    assert divergence_volume(m) == pytest.approx(m.volume, rel=1e-12)
    assert m.report == []


def test_element_size_of_regular_tet_is_its_edge():
    a = 0.003
    reg = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) * a / (2 * np.sqrt(2))
    m = TetMesh(reg, [[0, 1, 2, 3]])
    assert m.element_size()[0] == pytest.approx(a, rel=1e-12)
    assert m.quality()[0] == pytest.approx(1.0, rel=1e-12)


def test_arrays_are_read_only_copies():
    nodes = UNIT_TET_NODES.copy()
    m = TetMesh(nodes, [[0, 1, 2, 3]])
    nodes[0] = 5.0
    assert np.all(m.nodes[0] == 0)
    with pytest.raises(ValueError):
        m.nodes[0, 0] = 1.0


# ----------------------------------------------------------------------------- validation


def _two_tets():
    nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    if np.linalg.det(nodes[[2, 3, 4]] - nodes[1]) < 0:
        tets[1] = [1, 3, 2, 4]
    return nodes, tets


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_raise_naming_node_and_element(bad):
    nodes, tets = _two_tets()
    nodes[4, 1] = bad
    with pytest.raises(MeshError) as ei:
        TetMesh(nodes, tets)
    msg = str(ei.value)
    assert "node 4" in msg and "NaN or infinite" in msg
    assert re.search(r"tetrahedra \[1\]", msg), msg


@pytest.mark.parametrize("idx", [5, 17, -1])
def test_out_of_range_index_raises_naming_element(idx):
    nodes, tets = _two_tets()
    tets[1, 2] = idx
    with pytest.raises(MeshError, match=r"tetrahedra \[1\] .*outside \[0, 4\].*element 1"):
        TetMesh(nodes, tets)


def test_repeated_index_raises_naming_element():
    nodes, tets = _two_tets()
    tets = np.concatenate([tets, [[0, 1, 1, 3]]])
    with pytest.raises(MeshError, match=r"tetrahedra \[2\] .*repeat a node index.*element 2"):
        TetMesh(nodes, tets)


def test_zero_volume_tet_raises_naming_element():
    nodes, tets = _two_tets()
    nodes = np.concatenate([nodes, [[0.5, 0.5, 0.0]]])  # coplanar with nodes 0, 1, 2
    tets = np.concatenate([tets, [[0, 1, 2, 5]]])
    with pytest.raises(MeshError, match=r"tetrahedra \[2\] .*zero or near-zero volume.*element 2"):
        TetMesh(nodes, tets)


def test_near_zero_volume_tet_raises_and_tolerance_is_a_parameter():
    nodes, tets = _two_tets()
    nodes = np.concatenate([nodes, [[0.5, 0.5, 1e-11]]])  # a sliver of relative volume ~1e-11
    tets = np.concatenate([tets, [[0, 1, 2, 5]]])
    with pytest.raises(MeshError, match=r"tetrahedra \[2\]"):
        TetMesh(nodes, tets)
    m = TetMesh(nodes, tets, volume_tol=1e-13)  # accepted when the user lowers the tolerance
    assert m.num_tets == 3


def test_duplicate_tets_raise():
    nodes, tets = _two_tets()
    tets = np.concatenate([tets, tets[[0]][:, [1, 0, 3, 2]]])
    with pytest.raises(MeshError, match=r"duplicate.*elements 0 and 2"):
        TetMesh(nodes, tets)


def test_bad_shapes_raise():
    with pytest.raises(MeshError, match=r"\(N, 3\)"):
        TetMesh(np.zeros((4, 2)), [[0, 1, 2, 3]])
    with pytest.raises(MeshError, match=r"\(T, 4\)"):
        TetMesh(UNIT_TET_NODES, [[0, 1, 2]])
    with pytest.raises(MeshError, match="no tetrahedra"):
        TetMesh(UNIT_TET_NODES, np.zeros((0, 4), int))
    with pytest.raises(MeshError, match="integer"):
        TetMesh(UNIT_TET_NODES, [[0, 1, 2, 3.5]])


def test_inverted_tets_are_reoriented_and_counted(caplog):
    b = meshes.beam((0.04, 0.01, 0.01), (4, 1, 1))
    tets = b.tets.copy()
    flip = np.array([0, 3, 7, 11, 20])
    tets[flip] = tets[flip][:, [1, 0, 2, 3]]
    with caplog.at_level(logging.INFO, logger="warpsoft"):
        m = TetMesh(b.nodes, tets)
    assert any("re-oriented 5 of 24" in r for r in m.report), m.report
    assert any("re-oriented 5" in r.getMessage() for r in caplog.records)
    assert np.all(m.volumes() > 0)
    assert m.num_tets == b.num_tets  # nothing dropped
    assert m.volume == pytest.approx(0.04 * 0.01 * 0.01, rel=1e-12)
    # the same elements, only wound the other way
    np.testing.assert_array_equal(np.sort(m.tets, axis=1), np.sort(b.tets, axis=1))


def test_unused_nodes_are_dropped_counted_and_mapped():
    b = meshes.beam((0.02, 0.01, 0.01), (2, 1, 1))
    extra = np.array([[1.0, 1, 1], [2.0, 2, 2], [3.0, 3, 3]])
    # put unused nodes at the front, the middle and the end
    nodes = np.concatenate([extra[:1], b.nodes[:5], extra[1:2], b.nodes[5:], extra[2:]])
    old = np.arange(b.num_nodes)
    newpos = np.where(old < 5, old + 1, old + 2)
    m = TetMesh(nodes, newpos[b.tets])
    assert m.num_nodes == b.num_nodes
    assert any("dropped 3 of" in r for r in m.report), m.report
    np.testing.assert_array_equal(m.kept_nodes, newpos)
    np.testing.assert_array_equal(m.nodes, nodes[m.kept_nodes])
    np.testing.assert_array_equal(m.tets, b.tets)
    assert m.num_tets == b.num_tets


def test_validate_false_takes_arrays_as_given():
    m = TetMesh(UNIT_TET_NODES, [[1, 0, 2, 3]], validate=False)
    assert m.volumes()[0] < 0 and m.report == []


# ----------------------------------------------------------------------------- surface


def test_beam_surface_is_closed_outward_and_has_the_box_area():
    L, W, H = 0.12, 0.02, 0.03
    m = meshes.beam((L, W, H), (6, 2, 3), origin=(0.1, -0.2, 0.3))
    assert closed_surface_checks(m) == 2
    assert divergence_volume(m) == pytest.approx(L * W * H, rel=1e-12)  # outward normals
    x = m.nodes[m.surface_triangles()]
    area = 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1).sum()
    assert area == pytest.approx(2 * (L * W + L * H + W * H), rel=1e-12)
    # each boundary face lies on one of the six box planes
    c = x.mean(axis=1)
    lo, hi = m.bounds()
    on = np.isclose(c, lo, atol=1e-12) | np.isclose(c, hi, atol=1e-12)
    assert np.all(on.any(axis=1))


# ----------------------------------------------------------------------------- locate


def test_locate_recovers_interior_points_and_barycentrics():
    rng = np.random.default_rng(0)
    m = meshes.beam((0.1, 0.02, 0.03), (10, 2, 3))
    # random points given by random barycentrics in random tets: known truth
    t_true = rng.integers(0, m.num_tets, 200)
    b_true = rng.dirichlet(np.ones(4), 200)
    p = np.einsum("kj,kjd->kd", b_true, m.nodes[m.tets[t_true]])
    ids, bary, dist = m.locate(p)
    assert np.all(dist == 0)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    assert bary.min() >= -1e-10
    np.testing.assert_allclose(np.einsum("kj,kjd->kd", bary, m.nodes[m.tets[ids]]), p, atol=1e-14)
    # a point strictly inside one tet is found in that tet with its barycentrics
    strict = b_true.min(axis=1) > 1e-6
    np.testing.assert_array_equal(ids[strict], t_true[strict])
    np.testing.assert_allclose(bary[strict], b_true[strict], atol=1e-9)


def test_locate_nodes_and_face_points_count_as_inside():
    m = meshes.beam((0.1, 0.02, 0.03), (5, 2, 2))
    ids, bary, dist = m.locate(m.nodes)
    assert np.all(dist == 0)
    np.testing.assert_allclose(np.einsum("kj,kjd->kd", bary, m.nodes[m.tets[ids]]), m.nodes, atol=1e-15)
    ids, bary, dist = m.locate(np.array([0.05, 0.01, 0.015]))  # a single (3,) point
    assert ids.shape == (1,) and bary.shape == (1, 4) and dist[0] == 0


def test_locate_outside_points_get_the_nearest_tet_and_exact_distance():
    rng = np.random.default_rng(1)
    lo, hi = np.zeros(3), np.array([0.1, 0.02, 0.03])
    m = meshes.beam(tuple(hi), (10, 2, 3))
    p = rng.uniform(lo - 0.03, hi + 0.03, (300, 3))
    p = p[np.any((p < lo) | (p > hi), axis=1)]
    ids, bary, dist = m.locate(p)
    truth = np.linalg.norm(p - np.clip(p, lo, hi), axis=1)  # distance to the box
    np.testing.assert_allclose(dist, truth, rtol=1e-10, atol=1e-15)
    # barycentrics of the point itself, unclipped: they reproduce it and some are negative
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("kj,kjd->kd", bary, m.nodes[m.tets[ids]]), p, atol=1e-14)
    assert np.all(bary.min(axis=1) < 0)
    # the nearest point of the box lies in (or on) the chosen tet
    q = np.clip(p, lo, hi)
    bq = m.barycentric(ids, q)
    assert bq.min() > -1e-9


def test_locate_outside_matches_brute_force_on_the_trunk():
    m = meshes.trunk("softrobots")
    rng = np.random.default_rng(2)
    # points near the grooved surface, outside it
    surf = m.nodes[m.surface_triangles()].mean(axis=1)
    pick = surf[rng.choice(len(surf), 60, replace=False)]
    p = pick + rng.normal(scale=0.002, size=pick.shape)
    ids, bary, dist = m.locate(p)
    allt = np.arange(m.num_tets)
    for i in range(len(p)):
        b = m.barycentric(allt, np.broadcast_to(p[i], (m.num_tets, 3)))
        d = m._distances(allt, np.broadcast_to(p[i], (m.num_tets, 3)), b, 1e-10)
        assert dist[i] == pytest.approx(d.min(), rel=1e-9, abs=1e-15)
        assert d[ids[i]] == pytest.approx(d.min(), rel=1e-9, abs=1e-15)
    assert np.any(dist > 0) and np.any(dist == 0)


def test_locate_is_fast_on_a_20k_tet_mesh():
    import time

    m = meshes.beam((0.3, 0.1, 0.1), (30, 10, 11))  # 19 800 tets
    assert m.num_tets > 19000
    p = np.random.default_rng(3).uniform(-0.02, 0.32, (100, 3))
    m.locate(p[:2])  # build the search structures
    t0 = time.perf_counter()
    m.locate(p)
    assert time.perf_counter() - t0 < 1.0


def test_locate_rejects_bad_points():
    m = TetMesh(UNIT_TET_NODES, [[0, 1, 2, 3]])
    with pytest.raises(MeshError, match=r"\(k, 3\)"):
        m.locate(np.zeros((2, 2)))
    with pytest.raises(MeshError, match="NaN"):
        m.locate([[np.nan, 0, 0]])


# ----------------------------------------------------------------------------- I/O


@pytest.mark.parametrize("ext", [".vtu", ".msh", ".vtk", ".mesh"])
def test_save_load_round_trip(tmp_path, ext):
    m = meshes.beam((0.05, 0.01, 0.02), (5, 1, 2))
    path = tmp_path / f"beam{ext}"
    m.save(path)
    r = TetMesh.load(path)
    np.testing.assert_allclose(r.nodes, m.nodes, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(r.tets, m.tets)
    assert r.volume == pytest.approx(m.volume, rel=1e-12)


def test_load_scale_and_save_scale(tmp_path):
    m = meshes.beam((0.05, 0.01, 0.02), (5, 1, 2))
    path = tmp_path / "beam_mm.vtu"
    m.save(path, scale=1e3)  # write millimetres
    r = TetMesh.load(path, scale=1e-3)
    np.testing.assert_allclose(r.nodes, m.nodes, atol=1e-15)
    with pytest.raises(MeshError, match="scale"):
        TetMesh.load(path, scale=0.0)


def test_load_takes_tetra_blocks_and_ignores_other_cells(tmp_path):
    import meshio

    m = meshes.beam((0.02, 0.01, 0.01), (2, 1, 1))
    half = m.num_tets // 2
    F = m.surface_triangles()
    cells = [("triangle", F), ("tetra", m.tets[:half]), ("line", F[:, :2]), ("tetra", m.tets[half:]),
             ("vertex", np.arange(3)[:, None])]
    path = tmp_path / "mixed.vtu"
    meshio.write_points_cells(str(path), m.nodes, cells)
    r = TetMesh.load(path)
    assert r.num_tets == m.num_tets and r.volume == pytest.approx(m.volume, rel=1e-12)
    assert any("ignored" in s and "triangle" in s and "line" in s and "vertex" in s for s in r.report), r.report


def test_load_surface_only_file_gives_a_clear_error(tmp_path):
    import meshio

    m = meshes.beam((0.02, 0.01, 0.01), (2, 1, 1))
    path = tmp_path / "surface.vtu"
    meshio.write_points_cells(str(path), m.nodes, [("triangle", m.surface_triangles())])
    with pytest.raises(MeshError, match=r"no tetrahedra \(\d+ triangle\).*from_surface"):
        TetMesh.load(path)


def test_load_missing_file():
    with pytest.raises(FileNotFoundError):
        TetMesh.load("/nonexistent/robot.vtk")


def test_load_shared_trunk_vtk():
    path = need_shared("trunk.vtk")
    m = TetMesh.load(path, scale=1e-3)
    assert m.num_nodes == 709 and m.num_tets == 1972
    assert m.volume == pytest.approx(38.9e-6, rel=0.01)
    lo, hi = m.bounds()
    np.testing.assert_allclose([lo[2], hi[2]], [0.0, 0.195], atol=1e-9)
    assert np.all(m.volumes() > 0)
    assert not any("re-oriented" in r for r in m.report)  # README: all positively oriented
    assert any("ignored" in r and "triangle" in r for r in m.report)
    # README: 86 nodes inside the fixed box [-20,-20,0]-[20,20,20] mm
    inside = np.all((m.nodes >= [-0.02, -0.02, 0.0]) & (m.nodes <= [0.02, 0.02, 0.02]), axis=1)
    assert inside.sum() == 86


def test_load_stl_surface_suggests_from_surface():
    path = need_shared("trunk.stl")
    with pytest.raises(MeshError, match="from_surface"):
        TetMesh.load(path)


# ----------------------------------------------------------------------------- from_surface


def test_from_surface_fallback_on_shared_trunk_stl():
    import trimesh

    path = need_shared("trunk.stl")
    surface_volume = abs(trimesh.load(path).volume) * 1e-9
    m = TetMesh.from_surface(path, 0.005, scale=1e-3, method="fallback")
    assert m.metadata["tetrahedraliser"] == "fallback"
    assert np.all(m.volumes() > 0)
    assert m.volume == pytest.approx(surface_volume, rel=0.10)
    lo, hi = m.bounds()
    np.testing.assert_allclose(hi[2] - lo[2], 0.195, rtol=0.02)
    assert closed_surface_checks(m) == 2
    assert any("fallback" in r for r in m.report)


def test_from_surface_fallback_box_is_exact_and_closed():
    import trimesh

    box = trimesh.creation.box(extents=(0.06, 0.02, 0.03))
    m = TetMesh.from_surface(box, 0.008, method="fallback")
    assert m.volume == pytest.approx(0.06 * 0.02 * 0.03, rel=1e-9)
    assert closed_surface_checks(m) == 2
    assert divergence_volume(m) == pytest.approx(m.volume, rel=1e-9)


def test_from_surface_sphere_volume_and_scale():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=50.0)  # millimetres
    m = TetMesh.from_surface(sphere, 0.012, scale=1e-3, method="fallback")
    assert m.volume == pytest.approx(abs(sphere.volume) * 1e-9, rel=0.03)
    r = np.linalg.norm(m.nodes, axis=1)
    assert r.max() <= 0.05 + 1e-9


def test_from_surface_non_watertight_raises():
    import trimesh

    box = trimesh.creation.box(extents=(0.06, 0.02, 0.03))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-1], process=False)
    with pytest.raises(MeshError, match="not a closed.*1 edges|not a closed.*edges bound"):
        TetMesh.from_surface(open_box, 0.01, method="fallback")


def test_from_surface_inconsistent_winding_raises():
    import trimesh

    box = trimesh.creation.box(extents=(0.06, 0.02, 0.03))
    faces = box.faces.copy()
    faces[0] = faces[0][::-1]
    with pytest.raises(MeshError, match="inconsistently wound"):
        TetMesh.from_surface(trimesh.Trimesh(box.vertices, faces, process=False), 0.01, method="fallback")


def test_from_surface_bad_arguments():
    import trimesh

    box = trimesh.creation.box(extents=(0.06, 0.02, 0.03))
    with pytest.raises(MeshError, match="size"):
        TetMesh.from_surface(box, -1.0)
    with pytest.raises(MeshError, match="method"):
        TetMesh.from_surface(box, 0.01, method="tetgen")
    with pytest.raises(MeshError, match="bounding-box|units"):
        TetMesh.from_surface(box, 5.0)


def test_from_surface_wildmeshing_when_installed():
    pytest.importorskip("wildmeshing", reason="optional extra (pip install wildmeshing) not installed")
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    m = TetMesh.from_surface(sphere, 0.015, method="wildmeshing")
    assert m.metadata["tetrahedraliser"] == "wildmeshing"
    assert m.volume == pytest.approx(abs(sphere.volume), rel=0.03)
    assert closed_surface_checks(m) == 2
