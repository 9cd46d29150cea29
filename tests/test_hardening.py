"""Issue 24: every bad input a named warpsoft error (what, where, what to do), checked before the
work; no silent wrong result; nothing that ends the process. One test per case of the issue,
each asserting the error class and part of its message (or the flag)."""
import sys
import warnings
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from _systems import beam, make_chain

import warpsoft as ws
from warpsoft import cli
from warpsoft.errors import (FileFormatError, InvertedElementsError, MeshError, ModelError, USDExportError,
                             WarpsoftError)
from warpsoft.linear.linear_model import LinearModel

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def small():
    return ws.mesh.beam(size=(0.05, 0.01, 0.01), cells=(3, 1, 1))


def clamped(mesh, **kw):
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0), **kw)
    robot.fix_nodes(mesh.nodes[:, 0] < 1e-12)
    return robot


# ----------------------------------------------------------------------------- 1. mesh files
def test_an_empty_mesh_file_is_a_mesh_error(tmp_path):
    p = tmp_path / "empty.vtk"
    p.write_bytes(b"")
    with pytest.raises(MeshError, match="is empty"):
        ws.TetMesh.load(p)


@pytest.mark.parametrize("ext, frac", [("vtk", 0.1), ("vtk", 0.9), ("vtu", 0.5), ("msh", 0.5)])
def test_a_truncated_mesh_file_is_a_mesh_error_not_an_exit(tmp_path, small, ext, frac):
    """meshio calls sys.exit(1) on some of these: the process must not end."""
    good = tmp_path / f"good.{ext}"
    small.save(good)
    data = good.read_bytes()
    bad = tmp_path / f"cut.{ext}"
    bad.write_bytes(data[: int(len(data) * frac)])
    try:
        ws.TetMesh.load(bad)
    except MeshError as exc:
        assert "could not read" in str(exc) and "cut." in str(exc)
    except SystemExit:  # pragma: no cover - the bug
        pytest.fail("TetMesh.load let meshio's SystemExit through")
    else:  # pragma: no cover
        pytest.fail("a truncated mesh file was accepted")


def test_a_garbage_vtk_names_meshios_reason(tmp_path):
    p = tmp_path / "junk.vtk"
    p.write_text("not a mesh\n")
    with pytest.raises(MeshError, match=r"meshio gave up on it \(exit status 1: .*VTK"):
        ws.TetMesh.load(p)


# ----------------------------------------------------------------------------- 2. inverted elements
def test_huge_tensions_that_invert_elements_raise_naming_step_count_and_element(device):
    sim = ws.Simulator(beam(), dt=0.01, device=device)
    with pytest.raises(InvertedElementsError, match=r"tetrahedra are inverted \(det F <= 0\) after step 0 .*"
                                                    r"worst .* element \d+") as ei:
        sim.run(0.5, tensions=[1000.0])
    assert ei.value.step == 0 and ei.value.count > 0 and 0 <= ei.value.worst < sim.robot.mesh.num_tets
    assert "on_inversion='warn'" in str(ei.value)


def test_on_inversion_warn_runs_on_and_the_trajectory_counts_per_sample(device):
    sim = ws.Simulator(beam(), dt=0.01, on_inversion="warn", device=device)
    with pytest.warns(RuntimeWarning, match="inverted"):
        tr = sim.run(0.1, tensions=[1000.0], record_every=2)
    assert tr.inverted_elements.shape == tr.times.shape
    assert tr.inverted_elements[0] == 0 and tr.inverted_elements.max() > 0
    assert tr.info["inverted_steps"] > 0 and tr.info["first_inverted_step"] == 0
    assert tr.info["max_inverted_elements"] == tr.inverted_elements.max()


def test_a_valid_run_counts_no_inverted_element(tmp_path):
    sim = ws.Simulator(beam(), dt=0.01)
    tr = sim.run(0.05, tensions=[0.05], record_every=2)
    assert tr.inverted_elements.tolist() == [0] * tr.num_frames
    assert tr.info["inverted_steps"] == 0 and tr.info["first_inverted_step"] is None
    tr.save(tmp_path / "t.npz")
    back = ws.Trajectory.load(tmp_path / "t.npz")
    assert back.inverted_elements.tolist() == tr.inverted_elements.tolist()
    with pytest.raises(ModelError, match="on_inversion must be 'raise' or 'warn'"):
        ws.Simulator(beam(), dt=0.01, on_inversion="ignore")


# ----------------------------------------------------------------------------- 3. fix_nodes
def test_fix_nodes_takes_a_boolean_mask(small):
    robot = ws.SoftRobot(small)
    mask = small.nodes[:, 0] < 1e-12
    assert robot.fix_nodes(mask).tolist() == np.flatnonzero(mask).tolist()
    assert robot.fixed_nodes.tolist() == np.flatnonzero(mask).tolist()
    with pytest.raises(ModelError, match=r"boolean mask needs one entry per node"):
        robot.fix_nodes(mask[:-1])


def test_fix_nodes_refuses_non_integer_indices(small):
    robot = ws.SoftRobot(small)
    with pytest.raises(ModelError, match=r"node indices must be integers; got 1.7 at position 0"):
        robot.fix_nodes([1.7])
    with pytest.raises(ModelError, match="integers"):
        robot.fix_nodes([0, np.nan])
    assert not robot.fixed_mask.any()
    assert robot.fix_nodes([2.0]).tolist() == [2]


# ----------------------------------------------------------------------------- 4. LinearModel files
@pytest.fixture
def lin_file(tmp_path):
    lin, _ = make_chain(N=5)
    return lin, Path(lin.save(tmp_path / "c1"))


def test_linear_model_save_and_load_take_the_same_name(lin_file, tmp_path):
    lin, path = lin_file
    assert path.name == "c1.npz"
    back = LinearModel.load(tmp_path / "c1")
    assert (back.K != lin.K).nnz == 0


def _rewrite(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(path, **arrays)


def test_a_corrupt_sparse_index_array_is_a_named_error_not_a_crash(lin_file):
    lin, path = lin_file
    bad = lin.K.indices.copy()
    bad[3] = 10 ** 9
    _rewrite(path, K_indices=bad)
    with pytest.raises(FileFormatError, match=r"matrix K has column index 1000000000 \(entry 3\) outside"):
        LinearModel.load(path)
    _rewrite(path, K_indices=lin.K.indices, M_indptr=lin.M.indptr[::-1].copy())
    with pytest.raises(FileFormatError, match="matrix M has row pointers"):
        LinearModel.load(path)


def test_truncated_and_foreign_files_are_named_errors(lin_file, tmp_path):
    _, path = lin_file
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match="truncated"):
        LinearModel.load(cut)
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(FileFormatError, match="not a readable LinearModel file"):
        LinearModel.load(text)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(FileFormatError, match="not a warpsoft LinearModel file"):
        LinearModel.load(other)
    np.savez(other, format_version=np.array(1))
    with pytest.raises(FileFormatError, match=r"it lacks \['M_data'"):
        LinearModel.load(other)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LinearModel.load(tmp_path / "missing.npz")
    assert issubclass(FileFormatError, WarpsoftError) and issubclass(FileFormatError, ValueError)
    assert zipfile.is_zipfile(path)


def test_an_inconsistent_model_file_says_so(lin_file):
    lin, path = lin_file
    _rewrite(path, u0=np.zeros(lin.m + 3))
    with pytest.raises(FileFormatError, match=r"content is inconsistent \(u0 must have one tension"):
        LinearModel.load(path)


# ----------------------------------------------------------------------------- 5. cracks, pieces, rigid motions
def _cracked(mesh):
    """The mesh with node 5 duplicated for one of its elements: a crack."""
    nodes = np.vstack([mesh.nodes, mesh.nodes[5:6]])
    tets = mesh.tets.copy()
    e = int(np.flatnonzero((tets == 5).any(axis=1))[0])
    tets[e][tets[e] == 5] = len(nodes) - 1
    return nodes, tets


def test_coincident_nodes_are_an_error_naming_them(small):
    nodes, tets = _cracked(small)
    with pytest.raises(MeshError, match=r"1 pair\(s\) of coincident nodes \(5-\d+; .*crack.*merge=True"):
        ws.TetMesh(nodes, tets)


def test_coincident_nodes_relative_to_the_local_edge_length(small):
    nodes, tets = _cracked(small)
    h = small.edge_lengths().min()
    nodes[-1] += [1e-4 * h, 0.0, 0.0]  # 1e-4 of an edge: apart at the default 1e-6, coincident at 1e-3
    ws.TetMesh(nodes, tets)
    with pytest.raises(MeshError, match="coincident"):
        ws.TetMesh(nodes, tets, coincident_tol=1e-3)


def test_merge_joins_coincident_nodes_and_reports_it(small, tmp_path):
    nodes, tets = _cracked(small)
    m = ws.TetMesh(nodes, tets, merge=True)
    assert m.num_nodes == small.num_nodes and m.components()[0] == 1
    assert any("merged 1 coincident node(s)" in r for r in m.report)
    assert ws.TetMesh(nodes, tets, coincident_tol=0).num_nodes == small.num_nodes + 1  # a deliberate cut
    path = tmp_path / "cracked.vtu"
    import meshio

    meshio.write_points_cells(str(path), nodes, [("tetra", tets)])
    assert ws.TetMesh.load(path, merge=True).num_nodes == small.num_nodes


def _two_pieces(mesh):
    nodes = np.vstack([mesh.nodes, mesh.nodes + [0.0, 0.05, 0.0]])
    return ws.TetMesh(nodes, np.vstack([mesh.tets, mesh.tets + mesh.num_nodes]))


def test_separate_pieces_are_reported_and_an_unfixed_one_named_at_equilibrium(small):
    two = _two_pieces(small)
    k, labels = two.components()
    assert k == 2 and np.bincount(labels).tolist() == [small.num_nodes] * 2
    assert any("2 separate pieces" in r for r in two.report)
    robot = ws.SoftRobot(two, ws.Material(1e5, 0.3, 1000.0))
    robot.fix_nodes(np.flatnonzero((two.nodes[:, 0] < 1e-12) & (labels == 0)))
    with pytest.raises(ModelError, match=r"equilibrium: piece 1 of 2 \(nodes \[\d+.*has no fixed node.*6 rigid"):
        robot.equilibrium()
    with pytest.raises(ModelError, match=r"linearize: piece 1 of 2"):
        robot.linearize()


def test_one_or_two_fixed_nodes_name_the_free_rotation(small):
    one = ws.SoftRobot(small, ws.Material(1e5, 0.3, 1000.0))
    one.fix_nodes([0])
    with pytest.raises(ModelError, match=r"held at a single point \(fixed node\(s\) \[0\].*3 rigid motions"):
        one.equilibrium()
    two = ws.SoftRobot(small, ws.Material(1e5, 0.3, 1000.0))
    two.fix_nodes([0, 1])
    with pytest.raises(ModelError, match=r"on one line .*rotate about that line \(1 rigid motion\)"):
        two.equilibrium()


def test_zero_gravity_linearize_with_a_free_rotation_is_an_error_and_clamped_is_regular(small):
    robot = ws.SoftRobot(small, ws.Material(1e5, 0.3, 1000.0), gravity=(0.0, 0.0, 0.0))
    robot.fix_nodes([0])
    with pytest.raises(ModelError, match="linearize: the robot is held at a single point"):
        robot.linearize()
    lin = clamped(small, gravity=(0.0, 0.0, 0.0)).linearize()
    assert np.linalg.eigvalsh(lin.K.toarray()).min() > 0


# ----------------------------------------------------------------------------- 6. raw errors
def test_linearize_with_every_node_fixed(small):
    robot = ws.SoftRobot(small)
    robot.fix_nodes(np.arange(small.num_nodes))
    with pytest.raises(ModelError, match="linearize: every node is fixed"):
        robot.linearize()


def test_reset_with_nan_positions(small):
    sim = ws.Simulator(clamped(small), dt=0.01)
    q = small.nodes.copy()
    q[4, 1] = np.nan
    with pytest.raises(ModelError, match=r"Simulator.reset: positions of nodes \[4\] .*NaN or infinite"):
        sim.reset(q)
    with pytest.raises(ModelError, match=r"velocities"):
        sim.reset(velocities=np.full((small.num_nodes, 3), np.inf))


@pytest.mark.parametrize("k", [0, -1, 2.5, "2"])
def test_record_every_must_be_a_positive_integer(small, k):
    sim = ws.Simulator(clamped(small), dt=0.01)
    with pytest.raises(ModelError, match="record_every must be an integer >= 1"):
        sim.run(0.05, record_every=k)
    assert sim.steps == 0  # checked before any step


def test_cli_release_cable_out_of_range():
    robot = beam()
    args = SimpleNamespace(release_cable=99, duration=1.0, dt=0.01)
    with pytest.raises(ModelError, match=r"--release-cable 99 is not a cable of the robot: give 0..0 \(top\)"):
        cli.check_scene_args(args, robot)
    cli.check_scene_args(SimpleNamespace(release_cable=0), robot)


def test_usd_into_a_folder_that_cannot_be_written(tmp_path, monkeypatch):
    tr = ws.Simulator(beam(), dt=0.01).run(0.02)
    from pxr import Sdf, Tf

    def refuse(self, path, *a, **k):
        raise Tf.ErrorException("Error in 'TfSafeOutputFile::Replace' at line 1 in file x.cpp : "
                                "'Unable to create temporary file: Permission denied'")

    monkeypatch.setattr(Sdf.Layer, "Export", refuse)
    with pytest.raises(USDExportError, match=r"USD could not write .*Permission denied.*writable"):
        ws.usd.write(tr, tmp_path / "run.usda")
    assert not list(tmp_path.iterdir())  # no half-written file left


def test_usd_into_a_read_only_filesystem():
    if not (Path("/proc").is_dir() and sys.platform.startswith("linux")):
        pytest.skip("needs Linux's /proc (a folder no one can create files in)")
    tr = ws.Simulator(beam(), dt=0.01).run(0.02)
    with pytest.raises(USDExportError, match="/proc"):
        ws.usd.write(tr, "/proc/warpsoft_test.usda")


# ----------------------------------------------------------------------------- 8. silent oddities
def test_a_duration_shorter_than_a_step_is_an_error(small):
    sim = ws.Simulator(clamped(small), dt=0.01)
    with pytest.raises(ModelError, match="shorter than half a step"):
        sim.run(0.004)


def test_a_duration_that_is_not_a_whole_number_of_steps_warns(small):
    sim = ws.Simulator(clamped(small), dt=0.01)
    with pytest.warns(RuntimeWarning, match=r"not a whole number of steps .* running 2 steps \(0.02 s\)"):
        tr = sim.run(0.015)
    assert tr.info["steps"] == 2 and np.isclose(tr.info["duration"], 0.02)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sim.run(0.3)  # 29.999... steps in floating point: a whole number


@pytest.mark.parametrize("kw, match", [
    (dict(tol=-1.0), "tol must be a relative tolerance"), (dict(tol=float("nan")), "tol must be"),
    (dict(max_iterations=0), "max_iterations must be an integer >= 1"),
    (dict(max_iterations=2.5), "max_iterations must be an integer"), (dict(step_tol=2.0), "step_tol"),
])
def test_equilibrium_options_are_checked(small, kw, match):
    with pytest.raises(ModelError, match=match):
        clamped(small).equilibrium(**kw)


@pytest.mark.parametrize("value", [-3, 2.5, float("nan")])
def test_polar_iterations_must_be_a_non_negative_integer(small, value):
    with pytest.raises(ModelError, match="polar_iterations must be an integer >= 0"):
        ws.SoftRobot(small, polar_iterations=value)


@pytest.mark.parametrize("kw, match", [
    (dict(newton_iterations=1.5), "newton_iterations must be an integer >= 1"),
    (dict(max_speed=-1.0), "max_speed must be a speed > 0"), (dict(max_speed=float("nan")), "max_speed"),
    (dict(dtype="float16"), "dtype must be 'float64' or 'float32'"),
    (dict(device="tpu"), "device 'tpu' is not a Warp device here"),
])
def test_simulator_options_are_checked_before_any_work(small, kw, match):
    robot = clamped(small)
    with pytest.raises(ModelError, match=match):
        ws.Simulator(robot, dt=0.01, **kw)
    robot.fix_nodes([1])  # still mutable: nothing was built
    sim = ws.Simulator(robot, dt=0.01)
    with pytest.raises(ModelError, match="max_speed must be"):
        sim.configure_solver(max_speed=0.0)


def test_a_nan_cable_tolerance_is_refused(small):
    robot = ws.SoftRobot(small)
    with pytest.raises(ModelError, match=r"cable 'c': tolerance must be a distance >= 0"):
        robot.add_cable([[0.01, 0.005, 0.005], [0.03, 0.5, 0.005]], tolerance=float("nan"), name="c")
    with pytest.raises(ModelError, match="tolerance must be"):
        robot.add_cable([[0.01, 0.005, 0.005], [0.03, 0.005, 0.005]], tolerance=-1.0)
    assert robot.num_cables == 0


def test_pull_only_records_the_applied_tension():
    sim = ws.Simulator(beam(), dt=0.01, pull_only=True)
    tr = sim.run(0.03, tensions=[-2.0])
    assert np.all(tr.tensions == 0.0)
    assert tr.info["clamped_steps"] == 3


def test_positions_beyond_float32_are_not_written_to_usd_as_inf(tmp_path):
    tr = ws.Simulator(beam(), dt=0.01).run(0.03)
    tr.positions[2, 7] = 1e40
    with pytest.raises(USDExportError, match=r"positions at sample 2 .*node 7.*float32 range"):
        ws.usd.write(tr, tmp_path / "big.usda")
    ws.usd.write(tr, tmp_path / "ok.usda", frame_range=(0, 0))  # the samples before it are fine


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(argv)
    return ei.value.code, capsys.readouterr().err


def test_cli_checks_the_duration_before_any_work(capsys):
    code, err = _cli(["run", str(ROOT / "scenes" / "trunk.py"), "--duration", "-1"], capsys)
    assert code == 2 and err.strip() == "warpsoft run: error: --duration must be a positive number; got -1.0"


def test_cli_a_bad_mesh_is_one_line_not_a_traceback(tmp_path, capsys):
    code, err = _cli(["run", str(ROOT / "scenes" / "trunk.py"), "--mesh", str(tmp_path / "none.vtk")], capsys)
    assert code == 2 and "no such file" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    junk = tmp_path / "junk.vtk"
    junk.write_text("junk\n")
    code, err = _cli(["run", str(ROOT / "scenes" / "trunk.py"), "--mesh", str(junk)], capsys)
    assert code == 2 and "could not read" in err and len(err.strip().splitlines()) == 1


def test_scene_main_reports_errors_in_one_line(capsys):
    import argparse

    p = argparse.ArgumentParser(prog="scene")
    p.add_argument("--dt", type=float, default=0.01)

    def run(args):
        raise ws.ModelError("something named\nover two lines")

    with pytest.raises(SystemExit) as ei:
        cli.scene_main(p, run, ["--dt", "0.01"])
    assert ei.value.code == 2 and capsys.readouterr().err == "scene: error: something named over two lines\n"
    with pytest.raises(SystemExit):
        cli.scene_main(p, lambda a: None, ["--dt", "0"])
    assert "--dt must be a positive number" in capsys.readouterr().err


@pytest.mark.parametrize("units, scale", [("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)])
def test_load_takes_units(tmp_path, small, units, scale):
    path = tmp_path / "m.vtu"
    small.save(path, scale=1.0 / scale)
    m = ws.TetMesh.load(path, units=units)
    assert np.allclose(m.nodes, small.nodes) and m.metadata["units"] == units
    assert m.metadata["scale"] == scale


def test_load_units_errors(tmp_path, small):
    path = tmp_path / "m.vtu"
    small.save(path)
    with pytest.raises(MeshError, match=r"units must be one of \['cm', 'm', 'mm'\]"):
        ws.TetMesh.load(path, units="inch")
    with pytest.raises(MeshError, match="give one of them"):
        ws.TetMesh.load(path, units="mm", scale=1.0)
    assert ws.TetMesh.load(path, units="mm", scale=1e-3).metadata["units"] == "mm"
    assert ws.TetMesh.load(path).metadata["units"] == "m"


def test_a_mesh_in_millimetres_read_as_metres_warns_with_the_units_assumed(tmp_path, small):
    path = tmp_path / "mm.vtu"
    small.save(path, scale=1e3)  # a 50 mm beam written in millimetres
    mesh = ws.TetMesh.load(path)
    with pytest.warns(UserWarning, match=r"implausible size 50 m .*mesh in m .*units='mm'"):
        robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0))
    assert any("implausible" in r for r in robot.report)
    with pytest.warns(UserWarning, match=r"implausible mass 5e-07 kg \(outside 1 g - 1 t\).*density 0.1"):
        ws.SoftRobot(small, ws.Material(1e5, 0.3, 0.1))  # a density in g/cm^3 taken as kg/m^3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ws.SoftRobot(ws.TetMesh.load(path, units="mm"), ws.Material(1e5, 0.3, 1000.0))


def test_new_errors_are_warpsoft_errors():
    assert issubclass(InvertedElementsError, ws.SimulationError) and issubclass(InvertedElementsError, RuntimeError)
    assert ws.InvertedElementsError is InvertedElementsError and ws.FileFormatError is FileFormatError
