"""USD export: compliance, metadata, read-back of positions, topology, extents, errors."""
import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdUtils  # noqa: E402

import warpsoft.io.usd as wsusd  # noqa: E402
from warpsoft.sim.trajectory import Trajectory  # noqa: E402
from warpsoft.io.usd import MissingFolderError, USDExportError, read_points, surface_node_map, write  # noqa: E402

FPS = 60.0
EXTS = ["usda", "usdc"]


# ---------------------------------------------------------------------------
# hand-built trajectories


def box_mesh(n=3, size=(0.04, 0.04, 0.12)):
    """Nodes of an n x n x n grid over a box and its outward boundary triangles."""
    ax = [np.linspace(0.0, s, n) for s in size]
    X = np.array([[ax[0][i], ax[1][j], ax[2][k]] for i in range(n) for j in range(n) for k in range(n)])

    def idx(ijk):
        return ijk[0] * n * n + ijk[1] * n + ijk[2]

    tris = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for side in (0, n - 1):
            for i in range(n - 1):
                for j in range(n - 1):
                    corners = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        ijk = [0, 0, 0]
                        ijk[a], ijk[b], ijk[c] = side, i + di, j + dj
                        corners.append(idx(ijk))
                    p00, p10, p11, p01 = corners
                    quad = [(p00, p10, p11), (p00, p11, p01)]
                    if side == 0:  # e_b x e_c = +e_a: reverse on the low side
                        quad = [(t[0], t[2], t[1]) for t in quad]
                    tris += quad
    return X, np.array(tris, dtype=np.int64)


def signed_volume(X, tris):
    a, b, c = X[tris[:, 0]], X[tris[:, 1]], X[tris[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def make_trajectory(dt=1.0 / 120.0, duration=0.5, motion="bend", n=3):
    """A box clamped at z = 0 whose nodes move by a smooth, known displacement field.

    motion="bend": x = X + a(t) z^2 e_x (fixed nodes at z = 0 stay put);
    motion="rigid": a rigid rotation about z plus a translation (fixed nodes move);
    motion="linear": x = X + t * velocity (exact under linear interpolation).
    """
    X, tris = box_mesh(n)
    times = np.arange(int(round(duration / dt)) + 1) * dt
    T = len(times)
    if motion == "bend":
        a = 2.0 * np.sin(2 * np.pi * 1.5 * times) * np.exp(-times)
        disp = np.zeros((T,) + X.shape)
        disp[:, :, 0] = a[:, None] * X[None, :, 2] ** 2
        pos = X[None] + disp
    elif motion == "rigid":
        th = 0.8 * times
        R = np.stack([np.stack([np.cos(th), -np.sin(th), 0 * th], -1),
                      np.stack([np.sin(th), np.cos(th), 0 * th], -1),
                      np.stack([0 * th, 0 * th, 1 + 0 * th], -1)], -2)
        pos = np.einsum("tij,nj->tni", R, X) + np.array([0.01, -0.02, 0.03]) * times[:, None, None]
    elif motion == "linear":
        vel = np.array([0.05, -0.02, 0.01])
        pos = X[None] + vel * times[:, None, None]
    else:
        raise ValueError(motion)
    vel = np.gradient(pos, times, axis=0) if T > 1 else np.zeros_like(pos)
    fixed = np.flatnonzero(X[:, 2] == 0.0)
    # Two cables: routing points = chosen nodes (the last one is the pull point).
    c1 = list(np.flatnonzero(np.isclose(X[:, 0], X[:, 0].max()) & np.isclose(X[:, 1], 0.0)))
    c2 = list(np.flatnonzero(np.isclose(X[:, 0], 0.0) & np.isclose(X[:, 1], X[:, 1].max())))
    paths = [pos[:, c1, :], pos[:, c2, :]]
    tensions = np.stack([1.0 + times, 2.0 + 0.5 * np.sin(times)], axis=1)
    return Trajectory(
        times=times, positions=pos, velocities=vel, tensions=tensions, surface=tris,
        fixed_nodes=fixed, cable_paths=paths, cable_names=["cable 0", "cable-1"], dt=dt,
        info={"solver": "test", "steps": T - 1},
    )


@pytest.fixture(scope="module")
def traj():
    return make_trajectory()


@pytest.fixture(scope="module", params=EXTS)
def written(request, traj, tmp_path_factory):
    path = tmp_path_factory.mktemp("usd") / f"run.{request.param}"
    write(traj, path, fps=FPS)
    return path


def test_box_fixture_is_outward():
    X, tris = box_mesh()
    assert signed_volume(X, tris) == pytest.approx(0.04 * 0.04 * 0.12)


# ---------------------------------------------------------------------------
# compliance


def _usdchecker_problems(path):
    """What usdchecker reports as errors for `path` with the installed usd-core.

    Recent usd-core (26.11 here) has no Python `UsdUtils.ComplianceChecker`; its
    usdchecker runs the UsdValidation framework (all registered validators but
    the root-package one). Use the legacy checker where it exists, the
    framework otherwise, both where both exist.
    """
    problems = []
    if hasattr(UsdUtils, "ComplianceChecker"):
        checker = UsdUtils.ComplianceChecker()
        checker.CheckCompliance(str(path))
        problems += list(checker.GetErrors()) + list(checker.GetFailedChecks())
    try:
        from pxr import UsdValidation
    except ImportError:
        assert hasattr(UsdUtils, "ComplianceChecker"), "neither ComplianceChecker nor UsdValidation in this usd-core"
        return problems
    reg = UsdValidation.ValidationRegistry()
    names = [m.name for m in reg.GetAllValidatorMetadata()
             if not m.isSuite and not str(m.name).endswith("RootPackageValidator")]
    assert len(names) > 10  # the validators are really registered
    ctx = UsdValidation.ValidationContext([reg.GetOrLoadValidatorByName(n) for n in names])
    stage = Usd.Stage.Open(str(path))
    for e in ctx.Validate(stage):
        if e.GetType() != UsdValidation.ValidationErrorType.Info:  # errors and warnings
            problems.append(e.GetErrorAsString())
    return problems


def test_compliance(written):
    assert _usdchecker_problems(written) == []
    assert wsusd.validate(written) == []
    assert wsusd.validate(written, strict=True, all_time_samples=True) == []


def test_checker_is_not_vacuous(tmp_path):
    """The same checks flag a stage without defaultPrim, upAxis and metersPerUnit."""
    bad = tmp_path / "bad.usda"
    stage = Usd.Stage.CreateNew(str(bad))
    UsdGeom.Mesh.Define(stage, "/m")
    stage.GetRootLayer().Save()
    del stage
    assert len(_usdchecker_problems(bad)) >= 2
    assert len(wsusd.validate(bad)) >= 2


# ---------------------------------------------------------------------------
# metadata and structure


def test_stage_metadata(written, traj):
    stage = Usd.Stage.Open(str(written))
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/robot")
    assert stage.GetDefaultPrim().IsA(UsdGeom.Xform)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == FPS
    assert stage.GetFramesPerSecond() == FPS
    assert stage.GetStartTimeCode() == 0.0
    assert stage.GetEndTimeCode() == pytest.approx(np.floor(traj.duration * FPS + 1e-6))
    meta = stage.GetRootLayer().customLayerData["warpsoft"]
    assert meta["generator"] == "warpsoft"
    assert meta["dt"] == pytest.approx(traj.dt)
    assert meta["fps"] == FPS and meta["interpolation"] == "linear"
    assert isinstance(meta["version"], str) and meta["version"]
    assert "warpsoft" in stage.GetRootLayer().comment


def test_read_back_positions(written, traj):
    times, pts = read_points(written)
    nmap = surface_node_map(traj)
    K = int(np.floor(traj.duration * FPS + 1e-6)) + 1
    assert times.shape == (K,) and pts.shape == (K, len(nmap), 3)
    np.testing.assert_allclose(times, traj.times[0] + np.arange(K) / FPS, rtol=0, atol=1e-12)
    # dt = 1/120: frame k is simulation sample 2k exactly.
    expected = traj.positions[2 * np.arange(K)][:, nmap, :]
    np.testing.assert_allclose(pts, expected, rtol=0, atol=1e-7)  # float32 of ~0.1 m
    np.testing.assert_array_equal(pts, expected.astype(np.float32).astype(np.float64))
    # sample_frames gives the same
    codes, tf, xf = wsusd.sample_frames(traj, FPS)
    np.testing.assert_allclose(xf[:, nmap], expected, atol=1e-15)


def test_surface_only_nodes_and_topology_once(written, traj):
    stage = Usd.Stage.Open(str(written))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/robot/surface"))
    assert mesh
    nmap = surface_node_map(traj)
    assert len(nmap) == traj.num_nodes - 1  # the interior node of the 3x3x3 grid is not written
    counts = mesh.GetFaceVertexCountsAttr()
    indices = mesh.GetFaceVertexIndicesAttr()
    assert counts.GetNumTimeSamples() == 0 and indices.GetNumTimeSamples() == 0
    assert mesh.GetPointsAttr().GetNumTimeSamples() == int(stage.GetEndTimeCode()) + 1
    np.testing.assert_array_equal(np.asarray(counts.Get()), 3)
    idx = np.asarray(indices.Get()).reshape(-1, 3)
    assert idx.min() == 0 and idx.max() == len(nmap) - 1
    np.testing.assert_array_equal(nmap[idx], traj.surface)  # remapped, same order and winding
    assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    # rightHanded + stored winding give outward normals: positive enclosed volume at every frame
    _, pts = read_points(written)
    for P in pts[:: max(1, len(pts) // 5)]:
        assert signed_volume(P, idx) > 0
    assert UsdGeom.Primvar(mesh.GetDisplayColorAttr()).GetInterpolation() == UsdGeom.Tokens.constant
    flag = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("fixed")
    assert flag.GetInterpolation() == UsdGeom.Tokens.vertex
    np.testing.assert_array_equal(np.asarray(flag.Get()), np.isin(nmap, traj.fixed_nodes).astype(int))


def test_extents_contain_points(written):
    stage = Usd.Stage.Open(str(written))
    checked = 0
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.PointBased):
            continue
        pb = UsdGeom.PointBased(prim)
        ext_attr = pb.GetExtentAttr()
        pts_attr = pb.GetPointsAttr()
        codes = pts_attr.GetTimeSamples() or [Usd.TimeCode.Default()]
        assert ext_attr.GetNumTimeSamples() == pts_attr.GetNumTimeSamples()
        for c in codes:
            tc = Usd.TimeCode(c) if not isinstance(c, Usd.TimeCode) else c
            P = np.asarray(pts_attr.Get(tc), dtype=np.float64)
            lo, hi = (np.asarray(v, dtype=np.float64) for v in ext_attr.Get(tc))
            assert np.all(P >= lo) and np.all(P <= hi)
            # usd's own extent computation (widths included for curves/points) agrees
            ref = UsdGeom.Boundable.ComputeExtentFromPlugins(UsdGeom.Boundable(prim), tc)
            np.testing.assert_allclose([lo, hi], np.asarray(ref, dtype=np.float64), rtol=0, atol=1e-6)
            checked += 1
    assert checked > 10


def test_cables(written, traj):
    stage = Usd.Stage.Open(str(written))
    names = ["cable_0", "cable_1"]
    _, tf, _ = wsusd.sample_frames(traj, FPS)
    for c, name in enumerate(names):
        curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(f"/robot/cables/{name}"))
        assert curves, name
        assert curves.GetTypeAttr().Get() == UsdGeom.Tokens.linear
        k = traj.cable_paths[c].shape[1]
        assert list(curves.GetCurveVertexCountsAttr().Get()) == [k]
        assert curves.GetCurveVertexCountsAttr().GetNumTimeSamples() == 0
        assert curves.GetPrim().GetCustomDataByKey("warpsoft:cableName") == traj.cable_names[c]
        assert curves.GetWidthsInterpolation() == UsdGeom.Tokens.constant
        assert curves.GetWidthsAttr().Get()[0] > 0
        _, P = read_points(written, f"/robot/cables/{name}")
        np.testing.assert_allclose(P, traj.cable_paths[c][::2], atol=1e-7)
        tension = UsdGeom.PrimvarsAPI(curves).GetPrimvar("tension")
        u = np.array([tension.Get(Usd.TimeCode(i))[0] for i in range(len(tf))])
        np.testing.assert_allclose(u, traj.tensions[::2, c], rtol=1e-6)


def test_fixed_region_static(written, traj):
    stage = Usd.Stage.Open(str(written))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/robot/fixed"))
    assert pts
    assert pts.GetPointsAttr().GetNumTimeSamples() == 0  # the clamp does not move: static
    np.testing.assert_allclose(np.asarray(pts.GetPointsAttr().Get()), traj.positions[0, traj.fixed_nodes], atol=1e-7)
    np.testing.assert_array_equal(
        np.asarray(pts.GetPrim().GetCustomDataByKey("warpsoft:nodeIndices")), traj.fixed_nodes
    )


def test_rigid_motion_interpolated_and_fixed_time_sampled(tmp_path):
    """dt not a multiple of 1/fps: linear interpolation, checked on an affine-in-time motion."""
    traj = make_trajectory(dt=0.013, duration=0.4, motion="linear")
    path = tmp_path / "lin.usdc"
    write(traj, path, fps=FPS)
    times, pts = read_points(path)
    X = traj.positions[0]
    expected = X[None] + np.array([0.05, -0.02, 0.01]) * (times - traj.times[0])[:, None, None]
    np.testing.assert_allclose(pts, expected[:, surface_node_map(traj)], atol=2e-7)
    assert times[-1] <= traj.times[-1] + 1e-12 and traj.times[-1] - times[-1] < 1 / FPS
    # the fixed nodes move here, so they are time-sampled
    stage = Usd.Stage.Open(str(path))
    fixed_attr = UsdGeom.Points(stage.GetPrimAtPath("/robot/fixed")).GetPointsAttr()
    assert fixed_attr.GetNumTimeSamples() == len(times)
    assert wsusd.validate(path) == []
    # nearest: each frame equals one simulation sample
    path2 = tmp_path / "near.usda"
    write(traj, path2, fps=FPS, interpolation="nearest")
    t2, p2 = read_points(path2)
    nearest = np.abs(traj.times[None, :] - t2[:, None]).argmin(axis=1)
    np.testing.assert_allclose(p2, traj.positions[nearest][:, surface_node_map(traj)], atol=1e-7)


def test_rigid_rotation_compliant_usdc(tmp_path):
    traj = make_trajectory(motion="rigid", duration=0.25)
    path = tmp_path / "rigid.usdc"
    write(traj, path, fps=30.0, name="trunk", up_axis="Y")
    stage = Usd.Stage.Open(str(path))
    assert stage.GetDefaultPrim().GetName() == "trunk"
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetTimeCodesPerSecond() == 30.0 and stage.GetFramesPerSecond() == 30.0
    times, pts = read_points(path)  # default prim: /trunk/surface
    np.testing.assert_allclose(pts, traj.positions[::4][:, surface_node_map(traj)], atol=1e-7)
    assert _usdchecker_problems(path) == []


def test_units_frame_range_and_overwrite(tmp_path, traj):
    path = tmp_path / "cm.usda"
    write(traj, path, fps=FPS, meters_per_unit=0.01, frame_range=(3, 10))
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (3.0, 10.0)
    raw = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/robot/surface")).GetPointsAttr().Get(3.0))
    nmap = surface_node_map(traj)
    np.testing.assert_allclose(raw, 100.0 * traj.positions[6, nmap], rtol=1e-6, atol=1e-6)  # centimetres
    del stage
    times, pts = read_points(path)  # back in metres
    np.testing.assert_allclose(times, np.arange(3, 11) / FPS, atol=1e-12)
    np.testing.assert_allclose(pts, traj.positions[2 * np.arange(3, 11)][:, nmap], atol=1e-7)
    assert wsusd.validate(path) == []
    # writing again to a path whose layer was opened gives the new content
    traj2 = make_trajectory(motion="linear", dt=1 / 120, duration=0.1)
    write(traj2, path, fps=FPS)
    times2, pts2 = read_points(path)
    assert len(times2) == 7
    np.testing.assert_allclose(pts2, traj2.positions[::2][:, surface_node_map(traj2)], atol=1e-7)
    with pytest.raises(USDExportError, match="frame_range"):
        write(traj, tmp_path / "x.usda", frame_range=(0, 10_000))


def test_single_sample(tmp_path):
    traj = make_trajectory(duration=0.0)
    assert traj.num_frames == 1
    path = tmp_path / "one.usda"
    write(traj, path)
    times, pts = read_points(path)
    assert times.shape == (1,) and pts.shape[0] == 1
    assert wsusd.validate(path) == []


# ---------------------------------------------------------------------------
# errors


def _zero_frames(traj):
    # Trajectory's constructor cannot reshape an empty tensions array, so strip a valid one.
    z = make_trajectory(duration=0.0)
    z.times = z.times[:0]
    z.positions = z.positions[:0]
    z.velocities = z.velocities[:0]
    z.tensions = z.tensions[:0]
    z.cable_paths = [p[:0] for p in z.cable_paths]
    return z


def test_zero_frames_raise(tmp_path, traj):
    with pytest.raises(USDExportError, match="zero frames"):
        write(_zero_frames(traj), tmp_path / "empty.usda")
    assert not (tmp_path / "empty.usda").exists()


def test_missing_folder_raises(tmp_path, traj):
    missing = tmp_path / "no" / "such"
    with pytest.raises(FileNotFoundError) as e:
        write(traj, missing / "run.usda")
    assert isinstance(e.value, MissingFolderError)
    assert str(missing) in str(e.value) and "does not exist" in str(e.value)
    assert not missing.exists()


@pytest.mark.parametrize("name", ["run.usd", "run.usdz", "run.txt", "run"])
def test_bad_extension_raises(tmp_path, traj, name):
    with pytest.raises(USDExportError, match=r"\.usda.*\.usdc"):
        write(traj, tmp_path / name)
    assert not (tmp_path / name).exists()


def test_bad_arguments_raise(tmp_path, traj):
    with pytest.raises(USDExportError, match="fps"):
        write(traj, tmp_path / "a.usda", fps=0)
    with pytest.raises(USDExportError, match="up_axis"):
        write(traj, tmp_path / "a.usda", up_axis="X")
    with pytest.raises(USDExportError, match="name"):
        write(traj, tmp_path / "a.usda", name="1 robot")
    bad = make_trajectory(duration=0.1)
    bad.positions[3, 5, 0] = np.nan
    with pytest.raises(USDExportError, match="sample 3"):
        write(bad, tmp_path / "a.usda")
    assert not any(tmp_path.iterdir())  # nothing (not even a temporary file) left behind
