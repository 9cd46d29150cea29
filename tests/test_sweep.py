"""Sweeps (warpsoft.sweep): a table of robot runs, the same on 2 Dask worker processes as in one
process; a worker killed mid-task costs a retry, never a row; a failing row fails alone; an
interrupted sweep resumes from its part files.

The functions the workers run are this module's (the worker processes import it: they inherit
this process's sys.path)."""
import functools
import os
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

pd = pytest.importorskip("pandas", reason='the sweep tests need pip install "warpsoft[sweep]"')
distributed = pytest.importorskip("distributed", reason='the sweep tests need pip install "warpsoft[sweep]"')

import warpsoft as ws  # noqa: E402
from warpsoft.solvers import Cholesky  # noqa: E402

from _systems import batch_beam  # noqa: E402

CELLS = (8, 2, 2)  # 81 nodes, 243 DOFs
DT, STEPS = 0.01, 10
PARAMS = [{"young": E, "tension": u}  # [Pa], [N]
          for E, u in zip([2e5, 3e5, 4e5, 5e5, 2.5e5, 3.5e5], [0.1, 0.2, 0.3, 0.1, 0.2, 0.3])]


# ----------------------------------------------------------------------------- the functions swept
def _tip(robot, traj):
    tip = int(np.argmax(robot.mesh.nodes[:, 0] + robot.mesh.nodes[:, 1] + robot.mesh.nodes[:, 2]))
    d = traj.positions[-1, tip] - traj.positions[0, tip]
    return {"tip_x": float(d[0]), "tip_y": float(d[1]), "tip_z": float(d[2])}


def beam_tip(young, tension):
    """One robot: the beam's tip displacement [m] after STEPS implicit steps under gravity and a
    cable tension [N] (exact solves: the batched run must agree to round-off)."""
    robot = batch_beam(young, CELLS)
    sim = ws.Simulator(robot, dt=DT, device="cpu", linear_solver=Cholesky())
    return _tip(robot, sim.run(STEPS * DT, tensions=[tension]))


def beam_tips_batched(rows):
    """The task's rows as one ws.batch of robots (one simulation), one result per row."""
    robots = [batch_beam(r["young"], CELLS) for r in rows]
    joined, layout = ws.batch(robots)
    sim = ws.Simulator(joined, dt=DT, device="cpu", linear_solver=Cholesky())
    traj = sim.run(STEPS * DT, tensions=layout.join([[r["tension"]] for r in rows]))
    return [_tip(r, t) for r, t in zip(robots, layout.split(traj, robots))]


def square(a, calls=None, interrupt_at=None, **labels):
    """a^2, counting its calls in `calls` (a folder, one file per call). `interrupt_at`: raise
    KeyboardInterrupt at that row while calls/interrupt exists (a Ctrl-C mid-sweep). Other
    parameters (`labels`) only label the row."""
    if calls is not None:
        (Path(calls) / f"call-{a:03d}-{uuid.uuid4().hex}").touch()
        if a == interrupt_at and (Path(calls) / "interrupt").exists():
            raise KeyboardInterrupt
    return {"sq": a * a}


def dies(a, calls, once=True):
    """a^2, but the worker running row 2 dies (os._exit, as a crash or an out-of-memory kill):
    on its first attempt only (`once`), or on every attempt."""
    (Path(calls) / f"call-{a:03d}-{uuid.uuid4().hex}").touch()
    if a == 2 and not (once and (Path(calls) / "killed").exists()):
        (Path(calls) / "killed").touch()
        os._exit(1)
    return {"sq": a * a}


def fails_at_2(a):
    if a == 2:
        raise ValueError("no robot for a = 2")
    return {"sq": a * a}


def batched_fails_if_2(rows):
    if any(r["a"] == 2 for r in rows):
        raise ValueError("a batch with a = 2")
    return [{"sq": r["a"] ** 2} for r in rows]


def pid(a):
    return {"pid": os.getpid()}


def note_setup(folder):
    (Path(folder) / f"setup-{os.getpid()}").touch()


def calls_per_row(folder, n):
    names = [p.name for p in Path(folder).glob("call-*")]
    return [sum(name.startswith(f"call-{a:03d}-") for name in names) for a in range(n)]


# ----------------------------------------------------------------------------- the cluster
@pytest.fixture(scope="module")
def two_workers():
    """A Client of a 2-worker LocalCluster of processes (one thread each), shared by the module."""
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=":0") as cluster, distributed.Client(cluster) as client:
        yield client


@pytest.mark.slow
def test_two_workers_give_the_serial_table(two_workers):
    """Robots run on 2 worker processes give the serial run's table, bit for bit, per row and as
    ws.batch batches of 3 robots per task; the batched robots follow their runs alone."""
    serial = ws.sweep(beam_tip, PARAMS, "serial", batch_size=2, progress=False)
    remote = ws.sweep(beam_tip, PARAMS, two_workers, batch_size=2, progress=False)
    pd.testing.assert_frame_equal(remote, serial, check_exact=True)
    assert list(serial.columns) == ["row", "young", "tension", "tip_x", "tip_y", "tip_z", "error"]
    assert serial["row"].tolist() == list(range(len(PARAMS))) and serial["error"].isna().all()
    assert serial["young"].tolist() == [p["young"] for p in PARAMS]
    alone = [beam_tip(**p) for p in PARAMS]  # the rows' order: the row's own run
    np.testing.assert_array_equal(serial["tip_y"], [r["tip_y"] for r in alone])
    assert np.abs(serial["tip_y"]).min() > 1e-5  # the tips moved (by 0.1-1.2 mm)

    serial_b = ws.sweep(beam_tips_batched, PARAMS, "serial", batch_size=3, batched=True, progress=False)
    remote_b = ws.sweep(beam_tips_batched, PARAMS, two_workers, batch_size=3, batched=True, progress=False)
    pd.testing.assert_frame_equal(remote_b, serial_b, check_exact=True)
    tips = ["tip_x", "tip_y", "tip_z"]
    scale = np.abs(serial[tips].to_numpy()).max()
    np.testing.assert_allclose(serial_b[tips].to_numpy(), serial[tips].to_numpy(), rtol=0, atol=1e-9 * scale)


@pytest.mark.slow
def test_a_killed_worker_loses_no_row_and_duplicates_none(tmp_path):
    """The worker running row 2 dies mid-task (os._exit); its nanny starts a new one and the
    task runs again: every row is in the table once, with its value, and in one part file."""
    calls = tmp_path / "calls"
    calls.mkdir()
    params = [{"a": a} for a in range(8)]
    table = ws.sweep(functools.partial(dies, calls=str(calls)), params, None, n_workers=2, retries=2, batch_size=2,
                     out=tmp_path / "out", progress=False)
    assert (calls / "killed").exists()  # the worker did die
    n = calls_per_row(calls, 8)
    assert n[2] >= 2 and min(n) >= 1, n  # row 2's task ran again
    assert table["row"].tolist() == list(range(8))
    assert table["sq"].tolist() == [a * a for a in range(8)]
    assert table["error"].isna().all()
    parts = sorted(p.name for p in (tmp_path / "out").glob("part-*"))
    assert parts == [f"part-{a:06d}-{a + 1:06d}.csv" for a in range(0, 8, 2)]
    on_disk = pd.concat([pd.read_csv(tmp_path / "out" / p) for p in parts])
    assert on_disk["row"].tolist() == list(range(8))
    results = pd.read_csv(tmp_path / "out" / "results.csv")
    assert results["row"].tolist() == list(range(8)) and results["sq"].tolist() == table["sq"].tolist()


@pytest.mark.slow
def test_a_task_whose_workers_keep_dying_fails_its_rows_and_resumes(tmp_path):
    """With retries=0 the task of row 2, whose worker dies on every attempt, fails with Dask's
    KilledWorker in its rows' error and writes no part; a task queued on the dying worker may
    fail so too, never silently. The next call runs only the tasks without a part."""
    calls = tmp_path / "calls"
    calls.mkdir()
    params = [{"a": a} for a in range(6)]
    with pytest.warns(UserWarning, match=r"rows failed \(rows 2"):
        table = ws.sweep(functools.partial(dies, calls=str(calls), once=False), params, None, n_workers=2, retries=0,
                         batch_size=2, out=tmp_path / "out", progress=False)
    assert table["row"].tolist() == list(range(6))
    assert "KilledWorker" in table.loc[2, "error"] and "KilledWorker" in table.loc[3, "error"]
    ok = table["error"].isna()
    assert table.loc[ok, "sq"].tolist() == [a * a for a in table.loc[ok, "row"]]
    assert all("KilledWorker" in e for e in table.loc[~ok, "error"])
    assert not (tmp_path / "out" / "part-000002-000003.csv").exists()
    before = calls_per_row(calls, 6)
    again = ws.sweep(functools.partial(square, calls=str(calls)), params, "serial", batch_size=2,
                     out=tmp_path / "out", progress=False)
    ran = [b - a for a, b in zip(before, calls_per_row(calls, 6))]
    assert ran == [0 if e else 1 for e in ok], ran  # only the failed tasks ran again
    assert again["sq"].tolist() == [a * a for a in range(6)] and again["error"].isna().all()


@pytest.mark.slow
@pytest.mark.parametrize("where", ["serial", "cluster"])
def test_a_row_that_raises_fails_alone_with_its_traceback(where, request):
    client = "serial" if where == "serial" else request.getfixturevalue("two_workers")
    params = [{"a": a} for a in range(5)]
    with pytest.warns(UserWarning, match=r"1 of 5 rows failed \(rows 2\); row 2: ValueError: no robot for a = 2"):
        table = ws.sweep(fails_at_2, params, client, batch_size=2, progress=False)
    assert table["row"].tolist() == list(range(5))
    error = table.loc[2, "error"]
    assert error.startswith("Traceback") and "in fails_at_2" in error and "no robot for a = 2" in error
    assert np.isnan(table.loc[2, "sq"])
    others = table.drop(index=2)
    assert others["error"].isna().all() and others["sq"].tolist() == [0, 1, 9, 16]
    # batched: every row of the failing task gets the traceback, the other tasks complete
    with pytest.warns(UserWarning, match=r"2 of 5 rows failed \(rows 2, 3\)"):
        table = ws.sweep(batched_fails_if_2, params, client, batch_size=2, batched=True, progress=False)
    assert all("a batch with a = 2" in table.loc[i, "error"] for i in (2, 3))
    assert table.loc[[0, 1, 4], "sq"].tolist() == [0, 1, 16] and table.loc[[0, 1, 4], "error"].isna().all()


@pytest.mark.slow
def test_worker_setup_runs_in_every_worker_before_its_tasks(two_workers, tmp_path):
    table = ws.sweep(pid, [{"a": a} for a in range(6)], two_workers, worker_setup=functools.partial(
        note_setup, str(tmp_path)), progress=False)
    pids = set(table["pid"])
    assert len(list(tmp_path.glob("setup-*"))) == 2  # once in each of the 2 workers
    assert pids and all((tmp_path / f"setup-{p}").exists() for p in pids)
    ws.sweep(pid, [{"a": 0}], "serial", worker_setup=functools.partial(note_setup, str(tmp_path)), progress=False)
    assert (tmp_path / f"setup-{os.getpid()}").exists()


# ----------------------------------------------------------------------------- resume and files
def test_an_interrupted_sweep_resumes_from_its_parts(tmp_path):
    """Ctrl-C at row 5 leaves the parts of rows 0-3; the next call runs rows 4-7 only and gives
    the uninterrupted sweep's table; a folder of another sweep is refused."""
    calls = tmp_path / "calls"
    calls.mkdir()
    (calls / "interrupt").touch()
    params = [{"a": a, "name": f"robot {a}"} for a in range(8)]
    fn = functools.partial(square, calls=str(calls), interrupt_at=5)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        ws.sweep(fn, params, "serial", batch_size=2, out=out, progress=False)
    assert sorted(p.name for p in out.glob("part-*")) == ["part-000000-000001.csv", "part-000002-000003.csv"]
    assert calls_per_row(calls, 8) == [1, 1, 1, 1, 1, 1, 0, 0]
    (calls / "interrupt").unlink()
    table = ws.sweep(fn, params, "serial", batch_size=2, out=out, progress=False)
    assert calls_per_row(calls, 8) == [1, 1, 1, 1, 2, 2, 1, 1]  # rows 0-3 came from their parts
    whole = ws.sweep(square, params, "serial", batch_size=2, out=tmp_path / "whole", progress=False)
    pd.testing.assert_frame_equal(table, whole, check_exact=True)
    assert table["sq"].tolist() == [a * a for a in range(8)] and table["name"].tolist() == [p["name"] for p in params]
    pd.testing.assert_frame_equal(pd.read_csv(out / "results.csv"), pd.read_csv(tmp_path / "whole" / "results.csv"))
    # a finished sweep called again reads its parts and runs nothing
    again = ws.sweep(fn, params, "serial", batch_size=2, out=out, progress=False)
    assert calls_per_row(calls, 8) == [1, 1, 1, 1, 2, 2, 1, 1]
    pd.testing.assert_frame_equal(again, table)
    # another sweep's folder
    with pytest.raises(ValueError, match="holds another sweep.*params_sha256"):
        ws.sweep(fn, [{"a": a + 1, "name": "x"} for a in range(8)], "serial", batch_size=2, out=out, progress=False)
    with pytest.raises(ValueError, match="holds another sweep.*batch_size 2 there, 4 here"):
        ws.sweep(fn, params, "serial", batch_size=4, out=out, progress=False)
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "part-000000-000001.csv").write_text("row,error\n0,\n1,\n")
    with pytest.raises(ValueError, match="part files but no params.json"):
        ws.sweep(square, params, "serial", batch_size=2, out=stray, progress=False)
    (out / "part-000001-000002.csv").write_text("row,error\n1,\n2,\n")
    with pytest.raises(ws.FileFormatError, match="part-000001-000002.csv is not a part of this sweep"):
        ws.sweep(fn, params, "serial", batch_size=2, out=out, progress=False)


def test_parts_keep_tracebacks_and_floats_exactly(tmp_path):
    """A part file round-trips a multi-line traceback and every float bit for bit."""
    params = [{"a": a, "x": x} for a, x in enumerate([0.1, 1 / 3, np.pi * 1e-7])]
    def fn(a, x):
        return fails_at_2(a) | {"y": x / 7}

    with pytest.warns(UserWarning, match="row 2: ValueError"):
        table = ws.sweep(fn, params, "serial", out=tmp_path, progress=False)
    with pytest.warns(UserWarning, match="row 2: ValueError"):
        memory = ws.sweep(fn, params, "serial", progress=False)
    pd.testing.assert_frame_equal(table, memory, check_exact=True)  # the parts' table is the one computed
    assert table["y"].tolist()[:2] == [0.1 / 7, (1 / 3) / 7]
    assert table["x"].tolist() == [p["x"] for p in params]
    assert table.loc[2, "error"].count("\n") > 2 and "no robot for a = 2" in table.loc[2, "error"]
    assert table.loc[0, "error"] is None


def test_missing_optional_dependencies_name_their_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if it were not installed
    with pytest.raises(ImportError, match="pip install pyarrow"):
        ws.sweep(square, [{"a": 1}], "serial", fmt="parquet", out=tmp_path, progress=False)
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r'needs pandas: pip install "warpsoft\[sweep\]"'):
        ws.sweep(square, [{"a": 1}], "serial", progress=False)


# ----------------------------------------------------------------------------- bad input
def test_params_as_rows_a_table_or_columns_give_one_table():
    rows = [{"a": 1, "b": "x"}, {"a": 2, "b": "y"}]
    fn = functools.partial(lambda a, b: {"s": f"{b}{a}"})
    want = ws.sweep(fn, rows, "serial", progress=False)
    assert want["s"].tolist() == ["x1", "y2"]
    pd.testing.assert_frame_equal(ws.sweep(fn, pd.DataFrame(rows), "serial", progress=False), want)
    pd.testing.assert_frame_equal(ws.sweep(fn, {"a": [1, 2], "b": ["x", "y"]}, "serial", progress=False), want)


def test_bad_input_says_what_and_where(tmp_path):
    ok = [{"a": 1}]
    for params, match in [([], "no rows"), ({"a": []}, "no rows"), (None, "params is None"),
                          ([{"a": 1}, 3], "row 1 of params is a int, not a mapping"),
                          ([{"a": 1}, {2: 1}], "row 1 has non-string parameter names"),
                          ([{"row": 1}], "row 0 has the parameters \\['row'\\]"),
                          ({"a": [1, 2], "b": [1]}, "differ in length"), ({"a": 1}, "params\\['a'\\] is a int"),
                          ("abc", "params is a string")]:
        with pytest.raises(ValueError, match=match):
            ws.sweep(square, params, "serial", progress=False)
    for kw, match in [(dict(batch_size=0), "batch_size"), (dict(retries=-1), "retries"), (dict(fmt="xlsx"), "fmt"),
                      (dict(client="local"), "client must be"), (dict(client=3), "client must be"),
                      (dict(client="serial", n_workers=2), "n_workers"), (dict(worker_setup=1), "worker_setup")]:
        kw.setdefault("client", "serial")
        with pytest.raises(ValueError, match=match):
            ws.sweep(square, ok, progress=False, **kw)
    with pytest.raises(ValueError, match="row 0's 'robot' is a object"):
        ws.sweep(square, [{"a": 1, "robot": object()}], "serial", out=tmp_path, progress=False)
    # results that break the contract fail their rows, with the reason
    cases = [(lambda rows: [{"sq": 1}], "batched fn returned 1 results for the 2 rows 0-1"),
             (lambda rows: {"sq": 1}, "batched fn returned a dict for the 2 rows 0-1")]
    for fn, match in cases:
        with pytest.warns(UserWarning, match="2 of 2 rows failed"):
            table = ws.sweep(fn, [{"a": 1}, {"a": 2}], "serial", batch_size=2, batched=True, progress=False)
        assert all(match in e for e in table["error"])
    for fn, match in [(lambda a: 3, "fn returned a int for row 0; it must return a dict"),
                      (lambda a: {"a": 2}, "fields ['a'] for row 0"), (lambda a: {"error": 2}, "fields ['error']")]:
        with pytest.warns(UserWarning, match="1 of 1 rows failed"):
            table = ws.sweep(fn, [{"a": 1}], "serial", progress=False)
        assert match in table.loc[0, "error"]
