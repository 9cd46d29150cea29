"""Reading warpsoft's .npz files defensively: a truncated, corrupt or foreign file raises
`FileFormatError` naming the file and the part, never a raw zipfile/numpy error or a crash
(sparse matrices are checked before scipy rebuilds them: a corrupt index array would
otherwise make scipy read out of bounds).

`open_npz(path, what)` opens a file that `save` wrote (adding the ".npz" that numpy's savez
adds, as `save("c1")` writes c1.npz); `NpzReader.array / .scalar / .csr` read its parts with
checks. Only numpy, scipy and the errors module: any layer may use it.
"""
from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from warpsoft.errors import FileFormatError

__all__ = ["open_npz", "NpzReader", "npz_path"]

#: what reading a part of a damaged zip archive may raise
READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError, TypeError)


def npz_path(path) -> Path:
    """The file `save(path)` wrote: `path` itself, or `path` + ".npz" when only that exists."""
    p = Path(os.fspath(path))
    if not p.exists() and p.suffix != ".npz" and p.with_name(p.name + ".npz").exists():
        return p.with_name(p.name + ".npz")
    return p


def open_npz(path, what: str) -> "NpzReader":
    """Open `path` (or `path`.npz) as the .npz file of a `what` (e.g. "LinearModel")."""
    p = npz_path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} file {str(p)!r} does not exist")
    if p.is_dir():
        raise FileFormatError(f"{str(p)!r} is a folder, not a {what} file")
    if p.stat().st_size == 0:
        raise FileFormatError(f"{str(p)!r} is empty (0 bytes), not a {what} file; save the {what} again")
    fh = open(p, "rb")  # ours to close, also when numpy fails on it
    try:
        f = np.load(fh, allow_pickle=False)
    except READ_ERRORS as exc:
        fh.close()
        raise FileFormatError(
            f"{str(p)!r} is not a readable {what} file (.npz written by its save): {_why(exc)}; the file may be "
            "truncated, corrupt or of another kind; save it again"
        ) from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        fh.close()
        raise FileFormatError(f"{str(p)!r} holds a single numpy array, not a {what} file (.npz written by its save)")
    return NpzReader(f, p, what, fh)


def _why(exc) -> str:
    msg = str(exc)
    if "pickled" in msg:
        msg = "it is not a zip archive of arrays"
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


class NpzReader:
    """The parts of an open .npz file, read with checks (a context manager that closes it)."""

    def __init__(self, f, path: Path, what: str, handle=None):
        self.f, self.path, self.what, self._handle = f, path, what, handle
        self.files = set(f.files)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()
        if self._handle is not None:
            self._handle.close()

    def __contains__(self, key):
        return key in self.files

    def fail(self, part, problem) -> FileFormatError:
        return FileFormatError(f"{str(self.path)!r} ({self.what} file): {part} {problem}; the file is corrupt, "
                               f"truncated or not written by {self.what}.save; save it again")

    def require(self, keys):
        missing = [k for k in keys if k not in self.files]
        if missing:
            found = sorted(self.files)
            raise FileFormatError(
                f"{str(self.path)!r} is not a {self.what} file: it lacks {missing[:6]}"
                f"{' ...' if len(missing) > 6 else ''} (it holds {found[:8]}{' ...' if len(found) > 8 else ''})"
            )

    def array(self, key, *, kind=None, ndim=None) -> np.ndarray:
        """The array `key`; `kind` "int", "float" or "bool" checks its dtype, `ndim` its rank."""
        if key not in self.files:
            raise self.fail(f"part {key!r}", "is missing")
        try:
            a = self.f[key]
        except READ_ERRORS as exc:
            raise self.fail(f"part {key!r}", f"cannot be read ({_why(exc)})") from None
        if ndim is not None and a.ndim != ndim:
            raise self.fail(f"part {key!r}", f"has shape {a.shape}, not {ndim}-D")
        ok = {None: True, "int": np.issubdtype(a.dtype, np.integer),
              "float": np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer),
              "bool": a.dtype == bool or np.issubdtype(a.dtype, np.integer),
              "str": a.dtype.kind in "US"}[kind]
        if not ok:
            raise self.fail(f"part {key!r}", f"has dtype {a.dtype}, not {kind}")
        return a

    def scalar(self, key, kind="int"):
        a = self.array(key, kind=kind)
        if a.shape != ():
            raise self.fail(f"part {key!r}", f"has shape {a.shape}, not a single value")
        return {"int": int, "float": float, "bool": bool, "str": str}[kind](a)

    def csr(self, name, prefix=None) -> sp.csr_matrix:
        """The CSR matrix stored as `{prefix}_data`, `_indices`, `_indptr`, `_shape`, checked
        before scipy builds it (shape, monotone indptr, indices in range, matching lengths)."""
        pre = name if prefix is None else prefix
        data = self.array(f"{pre}_data", kind="float", ndim=1)
        indices = self.array(f"{pre}_indices", kind="int", ndim=1)
        indptr = self.array(f"{pre}_indptr", kind="int", ndim=1)
        shape = self.array(f"{pre}_shape", kind="int", ndim=1)
        part = f"matrix {name}"
        if shape.shape != (2,) or np.any(shape < 0):
            raise self.fail(part, f"has shape {shape.tolist()}, not two sizes >= 0")
        rows, cols = (int(v) for v in shape)
        if indptr.size != rows + 1:
            raise self.fail(part, f"has {indptr.size} row pointers for {rows} rows (needs {rows + 1})")
        if indptr[0] != 0 or np.any(np.diff(indptr) < 0):
            raise self.fail(part, "has row pointers that do not start at 0 and increase")
        if indptr[-1] != indices.size or indices.size != data.size:
            raise self.fail(part, f"has {data.size} values, {indices.size} column indices and a last row pointer "
                                  f"{int(indptr[-1])} (all three must match)")
        if indices.size and (indices.min() < 0 or indices.max() >= cols):
            bad = int(np.flatnonzero((indices < 0) | (indices >= cols))[0])
            raise self.fail(part, f"has column index {int(indices[bad])} (entry {bad}) outside [0, {cols})")
        if not np.all(np.isfinite(data)):
            raise self.fail(part, f"has {int(np.count_nonzero(~np.isfinite(data)))} non-finite values")
        return sp.csr_matrix((data.astype(np.float64), indices.astype(np.int64), indptr.astype(np.int64)),
                             shape=(rows, cols))
