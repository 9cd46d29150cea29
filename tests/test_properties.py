"""Property-based (hypothesis): random corruptions of a valid tiny mesh (NaN and huge coordinates,
swapped and wrong indices, duplicated nodes, truncated files) and of tension inputs give either a
warpsoft error (warpsoft/errors.py) or a valid result, never another exception nor a crash.
Few examples on tiny meshes, derandomized (the same examples every run), no example database."""
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings, strategies as st  # noqa: E402

import warpsoft as ws  # noqa: E402
from warpsoft.errors import WarpsoftError  # noqa: E402

SETTINGS = dict(max_examples=30, deadline=None, derandomize=True, database=None)
BASE = ws.mesh.beam(size=(0.03, 0.01, 0.01), cells=(2, 1, 1))
N, T = BASE.num_nodes, BASE.num_tets


def _is_valid(mesh):
    assert np.all(np.isfinite(mesh.nodes))
    assert mesh.tets.min() >= 0 and mesh.tets.max() < mesh.num_nodes
    assert np.all(mesh.volumes() > 0)
    assert np.all(np.sort(mesh.tets, axis=1)[:, 1:] != np.sort(mesh.tets, axis=1)[:, :-1])


@st.composite
def corrupted(draw):
    """(nodes, tets) of the base mesh with a few random corruptions."""
    nodes, tets = BASE.nodes.copy(), BASE.tets.copy()
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["nan", "huge", "swap", "index", "duplicate", "move", "drop"]))
        if kind == "nan":
            nodes[draw(st.integers(0, len(nodes) - 1)), draw(st.integers(0, 2))] = draw(
                st.sampled_from([np.nan, np.inf, -np.inf]))
        elif kind == "huge":
            nodes[draw(st.integers(0, len(nodes) - 1))] *= draw(st.sampled_from([1e40, 1e-40, -1.0, 0.0]))
        elif kind == "swap":  # two indices of one element (a flip) or of two elements
            e, f = draw(st.integers(0, len(tets) - 1)), draw(st.integers(0, len(tets) - 1))
            i, j = draw(st.integers(0, 3)), draw(st.integers(0, 3))
            tets[e, i], tets[f, j] = tets[f, j], tets[e, i]
        elif kind == "index":
            tets[draw(st.integers(0, len(tets) - 1)), draw(st.integers(0, 3))] = draw(st.integers(-3, len(nodes) + 3))
        elif kind == "duplicate":  # a copy of a node that some element uses instead (a crack)
            k = draw(st.integers(0, len(nodes) - 1))
            nodes = np.vstack([nodes, nodes[k:k + 1] + draw(st.sampled_from([0.0, 1e-9, 1e-3]))])
            users = np.argwhere(tets == k)
            if len(users):
                e, i = users[draw(st.integers(0, len(users) - 1))]
                tets[e, i] = len(nodes) - 1
        elif kind == "move":
            nodes[draw(st.integers(0, len(nodes) - 1))] += draw(st.floats(-0.02, 0.02))
        elif kind == "drop" and len(tets) > 1:
            tets = np.delete(tets, draw(st.integers(0, len(tets) - 1)), axis=0)
    return nodes, tets


@settings(**SETTINGS)
@given(corrupted(), st.booleans())
def test_corrupted_meshes_give_a_warpsoft_error_or_a_valid_mesh(data, merge):
    nodes, tets = data
    try:
        mesh = ws.TetMesh(nodes, tets, merge=merge)
    except WarpsoftError:
        return
    _is_valid(mesh)
    # a robot on it either builds or names what is wrong (an unfixed piece, a free rotation)
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0))
    robot.fix_nodes(mesh.nodes[:, 0] <= mesh.nodes[:, 0].min() + 1e-12)
    try:
        robot.check_supports()
    except WarpsoftError:
        pass


@settings(**SETTINGS)
@given(st.sampled_from(["vtk", "vtu", "msh"]), st.floats(0.0, 1.0), st.integers(0, 255), st.booleans())
def test_truncated_or_damaged_mesh_files_give_a_warpsoft_error_or_a_valid_mesh(ext, frac, byte, flip):
    with tempfile.TemporaryDirectory() as tmp:
        good = Path(tmp) / f"m.{ext}"
        BASE.save(good)
        data = bytearray(good.read_bytes())
        cut = int(len(data) * frac)
        if flip and cut < len(data):  # one byte changed instead of a cut
            data[cut] = byte
        else:
            data = data[:cut]
        bad = Path(tmp) / f"bad.{ext}"
        bad.write_bytes(bytes(data))
        try:
            mesh = ws.TetMesh.load(bad)
        except WarpsoftError:
            return
        _is_valid(mesh)


def _robot():
    robot = ws.SoftRobot(BASE, ws.Material(1e5, 0.3, 1000.0), rayleigh_mass=0.1, rayleigh_stiffness=0.01)
    robot.fix_nodes(BASE.nodes[:, 0] < 1e-12)
    robot.add_cable([[0.002, 0.008, 0.005], [0.028, 0.008, 0.005]], name="top")
    return robot


ROBOT = _robot()
SIM = ws.Simulator(ROBOT, dt=0.01)

tension_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, -2.0, 1e3, 1e30, -1e30]),
)
tension_inputs = st.one_of(
    tension_values,
    st.lists(tension_values, min_size=0, max_size=3),
    st.lists(st.lists(tension_values, max_size=2), max_size=2),
    st.sampled_from(["1.0", None, "abc", object()]),
)


@settings(**SETTINGS)
@given(tension_inputs, st.booleans())
def test_tension_inputs_give_a_warpsoft_error_or_a_valid_step(u, pull_only):
    SIM.pull_only = pull_only
    SIM.reset()
    try:
        u_checked = ROBOT.check_tensions(u) if u is not None else None
        tr = SIM.run(0.02, tensions=u_checked)
    except WarpsoftError:
        return
    assert np.all(np.isfinite(tr.positions)) and np.all(np.isfinite(tr.tensions))
    assert tr.info["max_inverted_elements"] == 0  # on_inversion="raise" lets no inverted state through
    if pull_only:
        assert np.all(tr.tensions >= 0)


@settings(**SETTINGS)
@given(tension_inputs)
def test_tension_callbacks_give_a_warpsoft_error_or_a_valid_run(u):
    SIM.pull_only = False
    SIM.reset()
    try:
        tr = SIM.run(0.02, tensions=lambda t, state: u)
    except WarpsoftError:
        return
    assert np.all(np.isfinite(tr.positions))


@settings(**SETTINGS)
@given(st.floats(0.0, 1.0), st.integers(0, 255), st.booleans())
def test_damaged_linear_model_files_give_a_warpsoft_error_or_a_model(frac, byte, flip):
    from _systems import make_chain

    from warpsoft.linear.linear_model import LinearModel

    lin, _ = make_chain(N=4)
    with tempfile.TemporaryDirectory() as tmp:
        data = bytearray(Path(lin.save(Path(tmp) / "lin")).read_bytes())
        cut = int(len(data) * frac)
        if flip and cut < len(data):
            data[cut] = byte
        else:
            data = data[:cut]
        bad = Path(tmp) / "bad.npz"
        bad.write_bytes(bytes(data))
        try:
            back = LinearModel.load(bad)
        except WarpsoftError:
            return
        assert back.n == lin.n and back.m == lin.m
