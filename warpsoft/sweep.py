"""Parameter sweeps on Dask: `sweep(fn, params, client)` maps a function over a table of rows.

Each row of `params` is a dict of parameters; `fn(**row)` builds and runs a robot and returns a
dict of results. The rows go to Dask workers in tasks of `batch_size` rows (a task is the unit a
worker runs; with `batched=True`, `fn(rows)` takes the task's rows at once, e.g. to run them as one
`warpsoft.batch` on a GPU). The result is a pandas DataFrame in the rows' order.

Where it runs (`client`):

- None: a `distributed.LocalCluster` of processes on this machine, one thread each, started for
  the call and closed after it;
- a `distributed.Client`: any Dask cluster (a scheduler address, dask-jobqueue on SLURM,
  dask-kubernetes), used as it is and left open;
- "serial": in this process, without Dask (debugging; the same table).

Contract:

- the table has a `row` column (the row's 0-based index in `params`), the row's parameters, the
  fields `fn` returned, and an `error` column: None, or the traceback of the row's failure. A row
  whose `fn` raises fails alone (for `batched=True` every row of the task gets the traceback);
  the sweep warns with the failed rows' indices and goes on with the others;
- a worker that dies mid-task costs that task a retry: Dask runs it again on a live worker
  (`retries` times in the embedded cluster; a cluster of your own allows its scheduler's
  `distributed.scheduler.allowed-failures`). A task has one key per row range and one result, so
  no row is lost or duplicated; a task whose workers died too often gets its rows' error;
- with `out=DIR`, each finished task's rows are written to `DIR/part-<first>-<last>.csv` (or
  .parquet) atomically by the calling process (the workers need no shared disk), `DIR/params.json`
  describes the sweep, and `DIR/results.csv` holds the final table. A sweep started again on the
  same folder runs only the tasks without a part file (resume); a folder of another sweep (other
  parameters, batch size or format) is refused.

dask, distributed and pandas are optional dependencies: `pip install "warpsoft[sweep]"`.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import traceback
import uuid
import warnings
from collections.abc import Mapping
from pathlib import Path

from warpsoft.errors import FileFormatError

RESERVED = ("row", "error")
FORMATS = ("csv", "parquet")
_PART = re.compile(r"^part-(\d{6,})-(\d{6,})\.(csv|parquet)$")
_INSTALL = 'pip install "warpsoft[sweep]"'


def sweep(fn, params, client=None, *, batch_size=1, batched=False, out=None, retries=2, progress=True, fmt="csv",
          n_workers=None, worker_setup=None):
    """Run `fn` on every row of `params` and return one table of parameters and results.

    Args:
        fn: with `batched=False`, `fn(**row) -> dict` of result fields for one row; with
            `batched=True`, `fn(rows) -> list of dicts`, one per row of `rows` (a list of the
            task's `batch_size` row dicts), in their order. Result field names are strings other
            than the row's parameters and "row" / "error". On a Dask cluster `fn` is pickled once
            (cloudpickle) and sent with every task: a function of a module the workers can import,
            or one defined in __main__, a lambda or a functools.partial (sent by value); keep large
            data out of its closure (read it from a path in fn instead).
        params: the rows: a list of dicts (string keys), a pandas DataFrame (one row each) or a
            dict of equally long lists (a column each). Rows may have different keys. With
            `out`, values must be numbers, strings, booleans, None or lists of them (numpy values
            are converted): params.json records their hash.
        client: None (a LocalCluster started for this call), a `distributed.Client` (any Dask
            cluster, left open), or "serial" (this process, without Dask).
        batch_size: rows per task (>= 1). A task is what a worker runs at once: a GPU worker
            takes a large batch; the sweep's overhead is per task.
        batched: call `fn` once per task with the list of its rows (see `fn`).
        out: a folder for the part files, params.json and results.csv (created if missing);
            a folder of an interrupted sweep with the same params, batch_size, batched and fmt
            resumes. None: nothing is written.
        retries: how many times a task runs again after a worker running it (or holding it
            queued) died: the embedded LocalCluster's `distributed.scheduler.allowed-failures`.
            On a cluster of your own its scheduler's allowed-failures counts the deaths (Dask's
            default: 3), and `retries` (passed to `Client.submit`) reruns a task that failed
            outside fn.
        progress: show a progress bar over the tasks (tqdm).
        fmt: "csv" (default) or "parquet" (needs pyarrow) for the part and result files.
        n_workers: worker processes of the embedded LocalCluster (default os.cpu_count()); only
            with client=None.
        worker_setup: a callable run once in every worker process (and again in a restarted
            one) before its tasks, e.g. to pick a GPU or to load Warp modules; "serial" runs it
            once here.

    Returns:
        pandas.DataFrame in the rows' order: `row`, the parameters, the result fields (missing
        where a row failed), `error` (None or the failure's text).

    Raises:
        ValueError: bad params or options (the message names the row or the option), or an
            `out` folder that holds another sweep.
        FileFormatError: a part file in `out` whose rows are not its name's row range.
        ImportError: dask, distributed, pandas (or pyarrow for parquet) not installed.
    """
    pd = _require("pandas")
    rows = _as_rows(params)
    if not callable(fn):
        raise ValueError(f"sweep: fn must be callable; got {type(fn).__name__}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"sweep: batch_size must be an integer >= 1 (rows per task); got {batch_size!r}")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"sweep: retries must be an integer >= 0; got {retries!r}")
    if fmt not in FORMATS:
        raise ValueError(f"sweep: fmt must be one of {FORMATS}; got {fmt!r}")
    if fmt == "parquet":
        _require("pyarrow", 'fmt="parquet" writes Parquet files with pyarrow: pip install pyarrow, or use fmt="csv"')
    if worker_setup is not None and not callable(worker_setup):
        raise ValueError(f"sweep: worker_setup must be callable or None; got {type(worker_setup).__name__}")
    serial = isinstance(client, str)
    if serial and client != "serial":
        raise ValueError(f"sweep: client must be None, a distributed.Client or 'serial'; got {client!r}")
    if n_workers is not None and client is not None:
        raise ValueError("sweep: n_workers sets the embedded LocalCluster's size; it applies to client=None only")
    if n_workers is not None and (isinstance(n_workers, bool) or not isinstance(n_workers, int) or n_workers < 1):
        raise ValueError(f"sweep: n_workers must be an integer >= 1; got {n_workers!r}")
    if client is not None and not serial and not isinstance(client, _require("distributed").Client):
        raise ValueError(f"sweep: client must be None, a distributed.Client or 'serial'; got {type(client).__name__}")

    tasks = [(a, min(a + batch_size, len(rows))) for a in range(0, len(rows), batch_size)]
    folder = None if out is None else _open_folder(Path(out), rows, batch_size, batched, fmt)
    done = set() if folder is None else _finished_parts(folder, tasks, fmt)
    todo = [t for t in tasks if t not in done]

    records = {}  # task -> its rows' records, for the tasks run now
    bar = _progress(len(tasks), len(done), progress)
    try:
        if todo and serial:
            if worker_setup is not None:
                worker_setup()
            for task in todo:
                records[task] = _run_task(fn, _task_rows(rows, task), batched)
                _finish(task, records[task], rows, folder, fmt, bar)
        elif todo:
            _run_on_dask(fn, rows, todo, batched, client, n_workers, retries, worker_setup, folder, fmt, records, bar)
    finally:
        bar.close()

    keys = _param_keys(rows)
    if folder is None:
        table = _table(pd, [rec for task in tasks for rec in records[task]], keys)
    else:
        parts = [_read_part(pd, folder, task, fmt) if task in done or _part_path(folder, task, fmt).exists()
                 else _table(pd, records[task], keys) for task in tasks]
        table = _order(pd.concat(parts, ignore_index=True), keys)
        _check_rows(table, len(rows), folder)
        _write_atomic(table, folder / f"results.{fmt}", fmt)
    _warn_failures(table, folder)
    return table


# ----------------------------------------------------------------------------- running tasks
def _run_task(fn, task_rows, batched):
    """Run one task's rows (a list of (index, row dict)) and return their records; a failure of
    `fn` becomes the failed rows' `error`, never an exception."""
    if not batched:
        out = []
        for i, row in task_rows:
            try:
                result = fn(**row)
            except Exception:
                out.append(_failed(i, row, traceback.format_exc()))
                continue
            out.append(_record(i, row, result))
        return out
    try:
        results = fn([dict(row) for _, row in task_rows])
    except Exception:
        text = traceback.format_exc()
        return [_failed(i, row, text) for i, row in task_rows]
    first, last = task_rows[0][0], task_rows[-1][0]
    if not isinstance(results, (list, tuple)) or len(results) != len(task_rows):
        got = f"{len(results)} results" if isinstance(results, (list, tuple)) else f"a {type(results).__name__}"
        text = (f"batched fn returned {got} for the {len(task_rows)} rows {first}-{last}; a batched fn returns a "
                "list of one dict per row, in the rows' order")
        return [_failed(i, row, text) for i, row in task_rows]
    return [_record(i, row, result) for (i, row), result in zip(task_rows, results)]


def _record(i, row, result):
    if not isinstance(result, Mapping):
        return _failed(i, row, f"fn returned a {type(result).__name__} for row {i}; it must return a dict of "
                               "result fields")
    bad = [k for k in result if not isinstance(k, str)]
    if bad:
        return _failed(i, row, f"fn returned non-string field names {bad!r} for row {i}; name the fields with "
                               "strings")
    clash = [k for k in result if k in row or k in RESERVED]
    if clash:
        return _failed(i, row, f"fn returned the fields {clash} for row {i}, which are the row's parameters or the "
                               f"table's own columns {RESERVED}; rename them")
    return {"row": i, **row, **result, "error": None}


def _failed(i, row, text):
    return {"row": i, **row, "error": text}


def _run_on_dask(fn, rows, todo, batched, client, n_workers, retries, worker_setup, folder, fmt, records, bar):
    """Submit the tasks to Dask (an embedded LocalCluster when `client` is None) and collect them
    as they finish."""
    dask = _require("dask")
    distributed = _require("distributed")
    cluster = None
    if client is None:
        # the scheduler reads allowed-failures when it starts: `retries` deaths of a task's workers
        with dask.config.set({"distributed.scheduler.allowed-failures": retries}):
            # a free port for the scheduler's HTTP server; the caller's default client stays its default
            cluster = distributed.LocalCluster(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1,
                                               processes=True, dashboard_address=":0")
            client = distributed.Client(cluster, set_as_default=False)
    call = uuid.uuid4().hex[:12]  # one sweep's keys: a stale result of another call is never reused
    plugin = f"warpsoft-sweep-setup-{call}"
    futures = {}
    try:
        if worker_setup is not None:
            client.register_plugin(_setup_plugin(worker_setup), name=plugin)
        # fn pickled once here; every task carries the bytes (no task depends on another, so the
        # scheduler hands tasks to whichever worker is free instead of the one holding fn)
        blob = _require("cloudpickle").dumps(fn)
        error = client.submit(_load, blob, key=f"sweep-{call}-fn", pure=False).exception()  # waits for it
        if error is not None:
            raise ValueError(f"sweep: the workers could not load fn ({error!r}); a function must be importable on "
                             "the workers (its module installed there) or defined in __main__ / as a lambda (sent "
                             "by value)") from error
        for task in todo:
            fut = client.submit(_run_pickled, blob, _task_rows(rows, task), batched,
                                key=f"sweep-{call}-{task[0]:06d}-{task[1] - 1:06d}", pure=False, retries=retries)
            futures[fut.key] = (fut, task)
        for fut in distributed.as_completed([f for f, _ in futures.values()], loop=client.loop):
            task = futures[fut.key][1]
            if fut.status == "error":
                records[task] = _task_failed(rows, task, fut.exception(), fut.traceback(), retries)
                _finish(task, records[task], rows, None, fmt, bar)  # no part: a resumed sweep runs it again
            else:
                records[task] = fut.result()
                _finish(task, records[task], rows, folder, fmt, bar)
            fut.release()
    finally:
        if futures:
            client.cancel([f for f, _ in futures.values()])
        if worker_setup is not None and cluster is None:
            client.unregister_worker_plugin(plugin)
        if cluster is not None:
            client.close()
            cluster.close()


def _load(blob):
    _require("cloudpickle").loads(blob)


def _run_pickled(blob, task_rows, batched):
    """A Dask task: `_run_task` of the pickled fn."""
    return _run_task(_require("cloudpickle").loads(blob), task_rows, batched)


def _task_failed(rows, task, exc, tb, retries):
    """The records of a task that failed outside fn (its workers died, or it could not run)."""
    text = "".join(traceback.format_exception(type(exc), exc, tb))  # tb None: the exception's lines alone
    text = (f"the task of rows {task[0]}-{task[1] - 1} failed outside fn (its workers died more often than the "
            f"scheduler allows, or it could not run; retries={retries}):\n{text}")
    return [_failed(i, row, text) for i, row in _task_rows(rows, task)]


def _setup_plugin(setup):
    distributed = _require("distributed")

    class WorkerSetup(distributed.WorkerPlugin):
        """Runs the sweep's worker_setup in every worker, restarted ones included."""

        def __init__(self, fn):
            self.fn = fn

        def setup(self, worker):
            self.fn()

    return WorkerSetup(setup)


def _finish(task, records, rows, folder, fmt, bar):
    """A task is done: write its part file (when `folder` is given) and advance the bar."""
    if folder is not None:
        pd = _require("pandas")
        table = _table(pd, records, _param_keys(rows[slice(*task)]))
        _write_atomic(table, _part_path(folder, task, fmt), fmt)
    bar.update(1)


def _progress(total, initial, enabled):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="sweep", unit="task", disable=not enabled)


# ----------------------------------------------------------------------------- params and tables
def _as_rows(params):
    """params (list of mappings, DataFrame, dict of columns) as a list of plain dicts, checked."""
    if params is None:
        raise ValueError("sweep: params is None; give a list of dicts, a DataFrame or a dict of lists")
    if hasattr(params, "to_dict") and hasattr(params, "columns"):  # a pandas DataFrame
        bad = [c for c in params.columns if not isinstance(c, str)]
        if bad:
            raise ValueError(f"sweep: params' columns must be strings (parameter names); got {bad!r}")
        rows = params.to_dict(orient="records")
    elif isinstance(params, Mapping):
        keys = list(params)
        for k in keys:
            if not isinstance(k, str):
                raise ValueError(f"sweep: params' keys must be strings (parameter names); got {k!r}")
            if isinstance(params[k], (str, bytes, Mapping)) or not hasattr(params[k], "__len__"):
                raise ValueError(f"sweep: params[{k!r}] is a {type(params[k]).__name__}; a dict of params holds a "
                                 "list of values per parameter (a column)")
        lengths = {k: len(params[k]) for k in keys}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"sweep: params' columns differ in length: {lengths}; give every parameter one value "
                             "per row")
        rows = [dict(zip(keys, values)) for values in zip(*(params[k] for k in keys))]
    elif isinstance(params, (str, bytes)):
        raise ValueError("sweep: params is a string; give a list of dicts, a DataFrame or a dict of lists")
    else:
        try:
            rows = list(params)
        except TypeError:
            raise ValueError(f"sweep: params is a {type(params).__name__}; give a list of dicts, a DataFrame or a "
                             "dict of lists") from None
    if not rows:
        raise ValueError("sweep: params has no rows; give at least one")
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise ValueError(f"sweep: row {i} of params is a {type(row).__name__}, not a mapping of parameter names "
                             "to values")
        bad = [k for k in row if not isinstance(k, str)]
        if bad:
            raise ValueError(f"sweep: row {i} has non-string parameter names {bad!r}")
        reserved = [k for k in row if k in RESERVED]
        if reserved:
            raise ValueError(f"sweep: row {i} has the parameters {reserved}, which are the table's own columns "
                             f"{RESERVED}; rename them")
    return [dict(row) for row in rows]


def _task_rows(rows, task):
    return [(i, rows[i]) for i in range(*task)]


def _param_keys(rows):
    keys = {}
    for row in rows:
        keys.update(dict.fromkeys(k for k in row if k not in RESERVED))
    return list(keys)


def _table(pd, records, param_keys):
    """The records as a table: row, the parameters, the result fields (first seen first), error."""
    fixed = {"row", "error", *param_keys}
    results = {}
    for rec in records:
        results.update(dict.fromkeys(k for k in rec if k not in fixed))
    table = pd.DataFrame.from_records(records, columns=["row", *param_keys, *results, "error"])
    table["error"] = pd.Series([rec["error"] for rec in records], dtype=object, index=table.index)
    return table


def _order(table, param_keys):
    others = [c for c in table.columns if c not in ("row", "error", *param_keys)]
    return table[["row", *param_keys, *others, "error"]]


def _warn_failures(table, folder):
    failed = table[table["error"].notna()]
    if failed.empty:
        return
    rows = failed["row"].tolist()
    shown = ", ".join(map(str, rows[:20])) + (f" and {len(rows) - 20} more" if len(rows) > 20 else "")
    lines = [ln for ln in str(failed["error"].iloc[0]).splitlines() if ln.strip()]
    first = lines[-1].strip() if lines else "?"
    hint = "" if folder is None else (f"; a row whose fn failed keeps its error in its part file in {folder}: delete "
                                      "that file to run its task again on the next call")
    warnings.warn(f"sweep: {len(rows)} of {len(table)} rows failed (rows {shown}); row {rows[0]}: {first}; the "
                  f"'error' column holds each traceback{hint}", UserWarning, stacklevel=3)


# ----------------------------------------------------------------------------- the out folder
def _open_folder(folder, rows, batch_size, batched, fmt):
    """Create or check `folder` and its params.json (a resumed sweep must be the same sweep)."""
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {"rows": len(rows), "batch_size": batch_size, "batched": bool(batched), "fmt": fmt,
                "params_sha256": _params_hash(rows), "parameters": _param_keys(rows)}
    path = folder / "params.json"
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise FileFormatError(f"sweep: {path} is not a sweep's params.json ({e}); use another folder") from None
        diff = [f"{k} {old.get(k)!r} there, {manifest[k]!r} here" for k in manifest if old.get(k) != manifest[k]]
        if diff:
            raise ValueError(f"sweep: {folder} holds another sweep ({'; '.join(diff)}); resume with the same params, "
                             "batch_size, batched and fmt, or give another folder (or delete this one to start "
                             "again)")
    else:
        if any(_PART.match(p.name) for p in folder.iterdir()):
            raise ValueError(f"sweep: {folder} holds part files but no params.json; give an empty or new folder")
        _write_text_atomic(path, json.dumps(manifest, indent=1) + "\n")
    for p in folder.glob(".part-*.tmp"):  # left by an interrupted write
        p.unlink()
    return folder


def _params_hash(rows):
    for i, row in enumerate(rows):
        for k, v in row.items():
            try:
                json.dumps(v, default=_plain)
            except (TypeError, ValueError):
                raise ValueError(f"sweep: row {i}'s {k!r} is a {type(v).__name__}; with out= the params are "
                                 "recorded in params.json, so they must be numbers, strings, booleans, None or "
                                 "lists of them (pass a name or a path and build the object in fn)") from None
    text = json.dumps(rows, default=_plain, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _plain(value):
    if hasattr(value, "tolist") and hasattr(value, "dtype"):  # numpy scalars and arrays
        return value.tolist()
    raise TypeError(type(value).__name__)


def _part_path(folder, task, fmt):
    return folder / f"part-{task[0]:06d}-{task[1] - 1:06d}.{fmt}"


def _finished_parts(folder, tasks, fmt):
    """The tasks whose part file exists; any other part file means the folder is not this sweep's."""
    done = set()
    expected = set(tasks)
    for p in sorted(folder.iterdir()):
        m = _PART.match(p.name)
        if m is None:
            continue
        task = (int(m.group(1)), int(m.group(2)) + 1)
        if task not in expected or m.group(3) != fmt:
            raise FileFormatError(f"sweep: {p} is not a part of this sweep's tasks (rows {tasks[0][0]}-"
                                  f"{tasks[-1][1] - 1} in tasks of {tasks[0][1] - tasks[0][0]}, fmt={fmt!r}); "
                                  "remove it or give another folder")
        done.add(task)
    return done


def _read_part(pd, folder, task, fmt):
    path = _part_path(folder, task, fmt)
    if fmt == "csv":
        # pandas 3 parses floats exactly by default (and deprecates the option); pandas 2 needs it
        exact = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
        table = pd.read_csv(path, **exact)
    else:
        table = pd.read_parquet(path, engine="pyarrow")
    if "row" not in table or "error" not in table or table["row"].tolist() != list(range(*task)):
        raise FileFormatError(f"sweep: {path} does not hold rows {task[0]}-{task[1] - 1} with 'row' and 'error' "
                              "columns; delete it to run that task again")
    error = table["error"].astype(object)
    table["error"] = error.where(error.notna(), None)
    return table


def _check_rows(table, n, folder):
    rows = table["row"].tolist()
    if rows != list(range(n)):
        counts = {}
        for r in rows:
            counts[r] = counts.get(r, 0) + 1
        missing = [r for r in range(n) if r not in counts]
        twice = [r for r, c in counts.items() if c > 1]
        raise FileFormatError(f"sweep: the parts in {folder} do not hold every row once (missing {missing[:20]}, "
                              f"repeated {twice[:20]}); delete the folder and run the sweep again")


def _write_atomic(table, path, fmt):
    """Write the table to a temporary file beside `path`, then rename it: a reader (or a resumed
    sweep) sees the whole file or none."""
    fd, tmp = tempfile.mkstemp(prefix=".part-", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        if fmt == "csv":
            table.to_csv(tmp, index=False)
        else:
            table.to_parquet(tmp, engine="pyarrow", index=False)
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, Exception):
            raise ValueError(f"sweep: could not write {path}: {e!r} (fmt='csv' writes any value as text)") from e
        raise


def _write_text_atomic(path, text):
    fd, tmp = tempfile.mkstemp(prefix=".part-", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _require(name, message=None):
    try:
        return __import__(name)
    except ImportError:
        raise ImportError(message or f"warpsoft.sweep needs {name}: {_INSTALL}") from None


__all__ = ["sweep"]
