"""Structure-preserving projection-based model reduction (paper section III-A, eq. 17-23).

pyMOR style: a *reductor* takes data (snapshots or a :class:`~warpsoft.linear_model.LinearModel`)
and returns a :class:`Projection` holding the bases; ``Projection.reduce(lin)``
gives the :class:`ReducedModel`.

The full state x = (v, d) in R^{2n} (velocities and displacements on the free
DOFs, eq. 9) is approximated block-wise (eq. 22-23):

    v ~ Vv xi_v,   d ~ Vd xi_d,      V = blkdiag(Vv, Vd),   W = blkdiag(Wv, Wd),

with W^T V = I (eq. 17-19), so xi = W^T x (eq. 19) and x ~ V xi (eq. 21). The
reduced first-order model is xi' = A_r xi + B_r u, y = C_r xi with

    A_r = W^T A V = [[-Wv^T M^-1 D Vv, -Wv^T M^-1 K Vd], [Wd^T Vv, 0]],
    B_r = W^T B   = [[Wv^T M^-1 H^T], [0]],          C_r = C V,

computed with r_v sparse solves with M (``lin.solve_M``), never a dense M^-1.

Reductors:

* :func:`pod` - proper orthogonal decomposition of velocity and displacement
  snapshots (:class:`Snapshots`), separately, in the Euclidean or the mass
  inner product.
* :func:`modal` - the lowest eigenmodes of (K, M).
* :func:`sobt` - second-order balanced truncation (Chahlaoui et al. 2006 /
  Reis & Stykel 2008, the paper's ref. [17] family), dense for small n, or
  through pyMOR (optional extra) for large sparse models.

SI units: the bases are dimensionless; snapshots are in m/s (velocities) and m
(displacements); times in s; inputs in N.

Example::

    from warpsoft.reduction import Snapshots, pod, modal, sobt
    snaps = Snapshots(V, D, times, labels)          # (n, s) each, free DOFs
    proj = pod(snaps, r_v=3, r_d=3)                  # or tol=1e-3, inner_product="mass", M=lin.M
    rom = proj.reduce(lin)                           # dense A_r, B_r, C_r
    t = np.linspace(0, 2, 2001)
    err = rom.step_response(t, input_index=0, method="trapezoid").y \\
        - lin.step_response(t, input_index=0).y      # same scheme: the reduction error alone
    xi0 = proj.project(x0); x = proj.lift(xi)        # eq. (19) and (21)
"""
from __future__ import annotations

import json
import os
import warnings

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.errors import WarpsoftError
from warpsoft.linear_model import LinearModel, _json_default, _simulate_dense, _step_input

__all__ = ["ReductionError", "Snapshots", "Projection", "ReducedModel", "pod", "modal", "sobt"]

_FORMAT_VERSION = 1
_INNER_PRODUCTS = ("euclidean", "mass", "oblique")


class ReductionError(WarpsoftError, ValueError):
    """Invalid input to a reductor (bad ranks, sizes, empty or rank-deficient data)."""


# ============================================================================ snapshots
class Snapshots:
    """Velocity and displacement snapshots of simulations (columns), for :func:`pod`.

    Args:
        velocities: (n, s) free-DOF velocities v [m/s], one snapshot per column.
        displacements: (n, s) free-DOF displacements d = q - q0 [m] (eq. 6).
        times: (s,) sample times [s] within their run (NaN when unknown).
        labels: (s,) which excitation produced each snapshot (strings; "" by default).
        info: free-form metadata (e.g. the excitation parameters); JSON-serialisable
            values survive :meth:`save`.
    """

    def __init__(self, velocities, displacements, times=None, labels=None, info=None):
        V = np.asarray(velocities, dtype=np.float64)
        D = np.asarray(displacements, dtype=np.float64)
        if V.ndim == 1:
            V = V.reshape(-1, 1)
        if D.ndim == 1:
            D = D.reshape(-1, 1)
        if V.ndim != 2 or D.ndim != 2:
            raise ReductionError(f"snapshots must be (n, s) matrices, got velocities {V.shape}, "
                                 f"displacements {D.shape}")
        if V.shape != D.shape:
            raise ReductionError(f"velocity snapshots {V.shape} and displacement snapshots {D.shape} must have "
                                 "the same shape (n DOFs x s snapshots)")
        s = V.shape[1]
        if not (np.all(np.isfinite(V)) and np.all(np.isfinite(D))):
            raise ReductionError("snapshots contain non-finite values (NaN or inf): did a simulation diverge?")
        self.velocities = V
        self.displacements = D
        if times is None:
            times = np.full(s, np.nan)
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if times.size != s:
            raise ReductionError(f"times has {times.size} entries for {s} snapshots")
        self.times = times
        if labels is None:
            labels = [""] * s
        elif isinstance(labels, str):
            labels = [labels] * s
        labels = np.asarray(labels, dtype=str).reshape(-1)
        if labels.size != s:
            raise ReductionError(f"labels has {labels.size} entries for {s} snapshots")
        self.labels = labels
        self.info = dict(info) if info else {}

    @property
    def n(self) -> int:
        """Number of free DOFs (rows)."""
        return self.velocities.shape[0]

    @property
    def num_snapshots(self) -> int:
        """Number of snapshots s (columns)."""
        return self.velocities.shape[1]

    def __len__(self):
        return self.num_snapshots

    def __repr__(self):
        return f"Snapshots(n={self.n}, s={self.num_snapshots}, labels={list(self.unique_labels())})"

    def unique_labels(self):
        """The distinct labels, in order of first appearance."""
        _, idx = np.unique(self.labels, return_index=True)
        return self.labels[np.sort(idx)]

    def select(self, label):
        """The snapshots whose label is ``label`` (or in ``label`` if a list)."""
        labels = [label] if isinstance(label, str) else list(label)
        mask = np.isin(self.labels, labels)
        return Snapshots(self.velocities[:, mask], self.displacements[:, mask], self.times[mask],
                         self.labels[mask], self.info)

    @classmethod
    def concatenate(cls, items):
        """Join several :class:`Snapshots` (same n) column-wise."""
        items = list(items)
        if not items:
            raise ReductionError("nothing to concatenate")
        n = items[0].n
        for it in items:
            if it.n != n:
                raise ReductionError(f"cannot concatenate snapshots of {it.n} and {n} DOFs")
        info = {}
        for it in items:
            info.update(it.info)
        return cls(np.hstack([it.velocities for it in items]), np.hstack([it.displacements for it in items]),
                   np.concatenate([it.times for it in items]), np.concatenate([it.labels for it in items]), info)

    def __add__(self, other):
        return Snapshots.concatenate([self, other])

    def save(self, path):
        """Write to ``.npz``. Returns the path written."""
        path = _npz_path(path)
        np.savez(path, format_version=np.array(_FORMAT_VERSION), kind=np.array("Snapshots"),
                 velocities=self.velocities, displacements=self.displacements, times=self.times,
                 labels=self.labels, info_json=np.array(json.dumps(self.info, default=_json_default)))
        return path

    @classmethod
    def load(cls, path):
        """Read snapshots written by :meth:`save`."""
        with np.load(os.fspath(path), allow_pickle=False) as f:
            _check_kind(f, "Snapshots", path)
            return cls(f["velocities"], f["displacements"], f["times"], f["labels"],
                       json.loads(str(f["info_json"])))


def _npz_path(path):
    path = os.fspath(path)
    return path if path.endswith(".npz") else path + ".npz"


def _check_kind(f, kind, path):
    if "kind" not in f or str(f["kind"]) != kind:
        raise ReductionError(f"{path} is not a warpsoft {kind} file")
    if int(f["format_version"]) > _FORMAT_VERSION:
        raise ReductionError(f"{path} was written by a newer warpsoft (format {int(f['format_version'])})")


# ============================================================================ projection
class Projection:
    """Block-structured projection bases (eq. 17-23).

    Args:
        Vv: (n, r_v) velocity basis.
        Vd: (n, r_d) displacement basis.
        Wv, Wd: test bases of the same shapes, with Wv^T Vv = I and Wd^T Vd = I.
            Default: the Euclidean left inverses V (V^T V)^-1 (= V for orthonormal V).
        inner_product: "euclidean" (V^T V = I, W = V), "mass" (V^T M V = I, W = M V)
            or "oblique" (Petrov-Galerkin, e.g. balanced truncation).
        singular_values_v, singular_values_d: the singular values behind the bases
            (POD: of the snapshot matrices; SOBT: velocity / position singular
            values), for a captured-energy plot. None for modal bases.
        method: name of the reductor ("pod", "modal", "sobt", ...).
        info: free-form metadata.

    Attributes ``Vv, Vd, Wv, Wd`` are dense float64 arrays.
    """

    def __init__(self, Vv, Vd, Wv=None, Wd=None, *, inner_product="euclidean", singular_values_v=None,
                 singular_values_d=None, method="", info=None, biorth_tol=1e-6):
        Vv = _as_basis("Vv", Vv)
        Vd = _as_basis("Vd", Vd)
        if Vv.shape[0] != Vd.shape[0]:
            raise ReductionError(f"Vv has {Vv.shape[0]} rows but Vd has {Vd.shape[0]}: both must span R^n")
        Wv = _left_inverse(Vv) if Wv is None else _as_basis("Wv", Wv)
        Wd = _left_inverse(Vd) if Wd is None else _as_basis("Wd", Wd)
        if Wv.shape != Vv.shape:
            raise ReductionError(f"Wv must have the shape of Vv {Vv.shape}, got {Wv.shape}")
        if Wd.shape != Vd.shape:
            raise ReductionError(f"Wd must have the shape of Vd {Vd.shape}, got {Wd.shape}")
        if inner_product not in _INNER_PRODUCTS:
            raise ReductionError(f"inner_product must be one of {_INNER_PRODUCTS}, got {inner_product!r}")
        self.Vv, self.Vd, self.Wv, self.Wd = Vv, Vd, Wv, Wd
        self.inner_product = inner_product
        self.singular_values_v = None if singular_values_v is None else np.asarray(singular_values_v, float)
        self.singular_values_d = None if singular_values_d is None else np.asarray(singular_values_d, float)
        self.method = method
        self.info = dict(info) if info else {}
        err = self.biorthogonality_error()
        if err > biorth_tol:
            raise ReductionError(f"W^T V deviates from the identity by {err:.2e} (> {biorth_tol:g}): "
                                 "the test bases must satisfy Wv^T Vv = I and Wd^T Vd = I (eq. 17)")

    # ------------------------------------------------------------------ sizes
    @property
    def n(self) -> int:
        """Number of free DOFs (the full state has 2n entries)."""
        return self.Vv.shape[0]

    @property
    def r_v(self) -> int:
        return self.Vv.shape[1]

    @property
    def r_d(self) -> int:
        return self.Vd.shape[1]

    @property
    def r(self) -> int:
        """Reduced order r = r_v + r_d."""
        return self.r_v + self.r_d

    def __repr__(self):
        return (f"Projection(method={self.method!r}, n={self.n}, r_v={self.r_v}, r_d={self.r_d}, "
                f"inner_product={self.inner_product!r})")

    @property
    def V(self) -> np.ndarray:
        """(2n, r) trial basis blkdiag(Vv, Vd) (eq. 23, retained columns)."""
        return _blkdiag(self.Vv, self.Vd)

    @property
    def W(self) -> np.ndarray:
        """(2n, r) test basis blkdiag(Wv, Wd): xi = W^T x (eq. 19, 23)."""
        return _blkdiag(self.Wv, self.Wd)

    # ------------------------------------------------------------------ checks
    def biorthogonality_error(self) -> float:
        """max |W^T V - I| over both blocks."""
        ev = np.abs(self.Wv.T @ self.Vv - np.eye(self.r_v)).max() if self.r_v else 0.0
        ed = np.abs(self.Wd.T @ self.Vd - np.eye(self.r_d)).max() if self.r_d else 0.0
        return float(max(ev, ed))

    def orthonormality_error(self, M=None) -> float:
        """max |V^T G V - I| over both blocks, with G = I (M None) or G = M (mass inner product)."""
        errs = []
        for V in (self.Vv, self.Vd):
            G = V.T @ (V if M is None else M @ V)
            errs.append(np.abs(G - np.eye(V.shape[1])).max() if V.shape[1] else 0.0)
        return float(max(errs))

    def captured_energy(self, cumulative=False):
        """Captured energy of the retained bases: sum_{i<=r} s_i^2 / sum_i s_i^2 per block.

        Returns ``(E_v, E_d)``: floats at r_v and r_d, or with ``cumulative=True``
        the arrays of the captured energy against the rank (1, 2, ...) for a plot.
        For POD the singular values are those of the snapshot matrices (the
        denominators use all of them, i.e. the squared Frobenius norm); the
        curves then run up to the number of computed singular values.
        """
        if self.singular_values_v is None or self.singular_values_d is None:
            raise ReductionError(f"this {self.method or 'projection'} basis has no singular values "
                                 "(modal bases are not energy-ranked)")
        out = []
        for s, r, key in ((self.singular_values_v, self.r_v, "total_energy_v"),
                          (self.singular_values_d, self.r_d, "total_energy_d")):
            total = float(self.info.get(key, np.sum(s**2)))
            curve = np.cumsum(s**2) / total if total > 0 else np.zeros_like(s)
            out.append(curve if cumulative else float(curve[r - 1]) if r else 0.0)
        return tuple(out)

    # ------------------------------------------------------------------ maps
    def project(self, x):
        """xi = W^T x (eq. 19): (2n,) -> (r,), or (2n, k) -> (r, k)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[0] != 2 * self.n:
            raise ReductionError(f"x must have shape (2n={2 * self.n},) or (2n, k), got {x.shape}")
        n = self.n
        return np.concatenate([self.Wv.T @ x[:n], self.Wd.T @ x[n:]], axis=0)

    def lift(self, xi):
        """x = V xi (eq. 21 without the neglected part): (r,) -> (2n,), or (r, k) -> (2n, k)."""
        xi = np.asarray(xi, dtype=np.float64)
        if xi.ndim not in (1, 2) or xi.shape[0] != self.r:
            raise ReductionError(f"xi must have shape (r={self.r},) or (r, k), got {xi.shape}")
        return np.concatenate([self.Vv @ xi[: self.r_v], self.Vd @ xi[self.r_v:]], axis=0)

    def truncate(self, r_v=None, r_d=None):
        """The projection restricted to the leading r_v / r_d columns (for rank sweeps).

        Only valid for bases whose leading columns are themselves biorthogonal
        (POD, modal, and balanced bases built per rank are recomputed instead).
        """
        r_v = self.r_v if r_v is None else int(r_v)
        r_d = self.r_d if r_d is None else int(r_d)
        if not (1 <= r_v <= self.r_v and 1 <= r_d <= self.r_d):
            raise ReductionError(f"truncate needs 1 <= r_v <= {self.r_v} and 1 <= r_d <= {self.r_d}")
        if self.method == "sobt":
            raise ReductionError("balanced-truncation bases cannot be truncated: call sobt(lin, r) again")
        return Projection(self.Vv[:, :r_v], self.Vd[:, :r_d], self.Wv[:, :r_v], self.Wd[:, :r_d],
                          inner_product=self.inner_product, singular_values_v=self.singular_values_v,
                          singular_values_d=self.singular_values_d, method=self.method, info=self.info)

    # ------------------------------------------------------------------ reduction
    def reduce(self, lin: LinearModel) -> "ReducedModel":
        """Petrov-Galerkin reduction of the linear model (eq. 9, 18): dense A_r, B_r, C_r.

        A_r = W^T A V, B_r = W^T B, C_r = C V, with Wv^T M^-1 obtained from r_v
        sparse solves M^T Z = Wv through the model's cached factorisation.
        Also returns the reduced energy matrix P_r = V^T blkdiag(M, K) V, so that
        E(V xi) = 1/2 xi^T P_r xi (eq. 12, 24).
        """
        if not isinstance(lin, LinearModel):
            raise ReductionError(f"reduce() needs a LinearModel, got {type(lin).__name__}")
        if lin.n != self.n:
            raise ReductionError(f"the projection is for n={self.n} free DOFs but the model has n={lin.n}")
        rv, rd, r, m = self.r_v, self.r_d, self.r, lin.m
        Vv, Vd = self.Vv, self.Vd
        Z = lin.solve_M(self.Wv, transpose=True)  # Z^T = Wv^T M^-1
        A = np.zeros((r, r))
        A[:rv, :rv] = -Z.T @ (lin.D @ Vv)
        A[:rv, rv:] = -Z.T @ (lin.K @ Vd)
        A[rv:, :rv] = self.Wd.T @ Vv
        B = np.zeros((r, m))
        if m:
            B[:rv] = np.asarray(lin.H @ Z).T
        C = np.asarray(lin.C @ self.V)
        P = _blkdiag(Vv.T @ (lin.M @ Vv), Vd.T @ (lin.K @ Vd))
        P = 0.5 * (P + P.T)
        info = {"method": self.method, "n": lin.n, "inner_product": self.inner_product}
        poles = np.linalg.eigvals(A)
        if poles.size and poles.real.max() > 1e-8 * np.abs(poles).max():
            warnings.warn(f"the reduced model ({self.method}, r_v={rv}, r_d={rd}) is unstable (pole with real "
                          f"part {poles.real.max():.3g} 1/s): Petrov-Galerkin projection does not preserve "
                          "stability in general; try other ranks, inner_product='mass', modal or sobt(variant='fv')",
                          stacklevel=2)
        return ReducedModel(A, B, C, rv, rd, projection=self, energy_matrix=P, u0=lin.u0, info=info)

    # ------------------------------------------------------------------ I/O
    def _arrays(self, prefix=""):
        a = {f"{prefix}{k}": getattr(self, k) for k in ("Vv", "Vd", "Wv", "Wd")}
        for k in ("singular_values_v", "singular_values_d"):
            val = getattr(self, k)
            a[f"{prefix}{k}"] = np.zeros(0) if val is None else val
            a[f"{prefix}has_{k}"] = np.array(val is not None)
        a[f"{prefix}inner_product"] = np.array(self.inner_product)
        a[f"{prefix}method"] = np.array(self.method)
        a[f"{prefix}info_json"] = np.array(json.dumps(self.info, default=_json_default))
        return a

    @classmethod
    def _from_arrays(cls, f, prefix=""):
        sv = {k: (f[f"{prefix}{k}"] if bool(f[f"{prefix}has_{k}"]) else None)
              for k in ("singular_values_v", "singular_values_d")}
        return cls(f[f"{prefix}Vv"], f[f"{prefix}Vd"], f[f"{prefix}Wv"], f[f"{prefix}Wd"],
                   inner_product=str(f[f"{prefix}inner_product"]), method=str(f[f"{prefix}method"]),
                   info=json.loads(str(f[f"{prefix}info_json"])), **sv)

    def save(self, path):
        """Write the bases to ``.npz``. Returns the path written."""
        path = _npz_path(path)
        np.savez(path, format_version=np.array(_FORMAT_VERSION), kind=np.array("Projection"), **self._arrays())
        return path

    @classmethod
    def load(cls, path):
        """Read bases written by :meth:`save`."""
        with np.load(os.fspath(path), allow_pickle=False) as f:
            _check_kind(f, "Projection", path)
            return cls._from_arrays(f)


def _as_basis(name, V):
    if sp.issparse(V):
        V = V.toarray()
    V = np.asarray(V, dtype=np.float64)
    if V.ndim == 1:
        V = V.reshape(-1, 1)
    if V.ndim != 2:
        raise ReductionError(f"{name} must be an (n, r) matrix, got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ReductionError(f"{name} has non-finite entries")
    return V


def _left_inverse(V):
    G = V.T @ V
    try:
        return V @ np.linalg.inv(G).T
    except np.linalg.LinAlgError as exc:
        raise ReductionError("the basis has linearly dependent columns") from exc


def _blkdiag(A, B):
    out = np.zeros((A.shape[0] + B.shape[0], A.shape[1] + B.shape[1]))
    out[: A.shape[0], : A.shape[1]] = A
    out[A.shape[0]:, A.shape[1]:] = B
    return out


# ============================================================================ reduced model
class ReducedModel:
    """Reduced linear model xi' = A xi + B u, y = C xi, xi = (xi_v, xi_d) (eq. 18, 22).

    Attributes:
        A: (r, r), B: (r, m), C: (p, r) dense arrays.
        r_v, r_d: sizes of the velocity and displacement blocks (r = r_v + r_d).
        projection: the :class:`Projection` it came from (or None).
        energy_matrix: (r, r) P_r = V^T blkdiag(M, K) V, E(V xi) = 1/2 xi^T P_r xi (eq. 12, 24).
        u0: (m,) equilibrium tensions [N] (u is the deviation from u0).
        info: metadata.
    """

    def __init__(self, A, B, C, r_v, r_d, *, projection=None, energy_matrix=None, u0=None, info=None):
        A = np.atleast_2d(np.asarray(A, dtype=np.float64))
        r = A.shape[0]
        if A.shape != (r, r):
            raise ReductionError(f"A must be square, got {A.shape}")
        B = np.asarray(B, dtype=np.float64).reshape(r, -1)
        C = np.asarray(C, dtype=np.float64)
        if C.ndim != 2 or C.shape[1] != r:
            raise ReductionError(f"C must have shape (p, r={r}), got {C.shape}")
        if int(r_v) + int(r_d) != r:
            raise ReductionError(f"r_v + r_d = {int(r_v) + int(r_d)} does not match A's size {r}")
        self.A, self.B, self.C = A, B, C
        self.r_v, self.r_d = int(r_v), int(r_d)
        self.projection = projection
        self.energy_matrix = None if energy_matrix is None else np.asarray(energy_matrix, dtype=np.float64)
        self.u0 = np.zeros(B.shape[1]) if u0 is None else np.asarray(u0, dtype=np.float64).reshape(-1)
        self.info = dict(info) if info else {}

    @property
    def r(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @property
    def n(self):
        """Free DOFs of the full model (None without a projection)."""
        return None if self.projection is None else self.projection.n

    def __repr__(self):
        return (f"ReducedModel(r={self.r} (r_v={self.r_v}, r_d={self.r_d}), m={self.m}, p={self.p}, "
                f"method={self.info.get('method', '')!r})")

    # ------------------------------------------------------------------ maps
    def _proj(self):
        if self.projection is None:
            raise ReductionError("this reduced model has no projection bases attached")
        return self.projection

    def project(self, x):
        """xi = W^T x (eq. 19)."""
        return self._proj().project(x)

    def lift(self, xi):
        """x = V xi (eq. 21): (r,) or (r, k), or a (T, r) state history -> (T, 2n)."""
        xi = np.asarray(xi, dtype=np.float64)
        if xi.ndim == 2 and xi.shape[1] == self.r and xi.shape[0] != self.r:
            return self._proj().lift(xi.T).T
        return self._proj().lift(xi)

    def energy(self, xi):
        """Energy of the lifted state, 1/2 xi^T P_r xi [J] (eq. 12); xi (r,) or (r, k)."""
        if self.energy_matrix is None:
            raise ReductionError("this reduced model has no energy matrix")
        xi = np.asarray(xi, dtype=np.float64)
        E = 0.5 * np.sum(xi * (self.energy_matrix @ xi), axis=0)
        return float(E) if np.ndim(E) == 0 else E

    # ------------------------------------------------------------------ analysis
    def poles(self):
        """Eigenvalues of A_r [1/s]."""
        return np.linalg.eigvals(self.A)

    def is_stable(self, tol=0.0):
        """True if every pole has real part < -tol."""
        return bool(np.all(self.poles().real < -tol))

    def frequency_response(self, omega):
        """C_r (i w I - A_r)^-1 B_r at ``omega`` [rad/s]: complex (len(omega), p, m)."""
        omega = np.atleast_1d(np.asarray(omega, dtype=np.float64))
        I = np.eye(self.r)
        return np.stack([self.C @ np.linalg.solve(1j * w * I - self.A, self.B) for w in omega])

    def static_gain(self):
        """-C_r A_r^-1 B_r (p x m): the steady-state output per unit input step."""
        return -self.C @ np.linalg.solve(self.A, self.B)

    def to_statespace(self):
        """The model as a ``control.StateSpace`` (needs python-control)."""
        try:
            import control
        except ImportError as exc:
            raise ImportError("ReducedModel.to_statespace() needs python-control, which is not installed: "
                              "pip install control (warpsoft's optional extra 'control')") from exc
        return control.ss(self.A, self.B, self.C, np.zeros((self.p, self.m)))

    # ------------------------------------------------------------------ responses
    def simulate(self, t, u=0.0, xi0=None, *, x0=None, method="zoh", return_state=True):
        """Time response to input deviations ``u`` (scalar, (m,) or (T, m)) [N].

        ``method``: "zoh" (default: exact for inputs held between samples, via the
        matrix exponential) or "trapezoid" (the same scheme as
        ``LinearModel.simulate``, for a like-for-like comparison). Initial state:
        ``xi0`` (r,) or a full ``x0`` (2n,) projected with W^T. Returns a
        :class:`~warpsoft.linear_model.LinearResponse` (x = reduced states (T, r)).
        """
        if xi0 is not None and x0 is not None:
            raise ReductionError("give xi0 or x0, not both")
        if x0 is not None:
            xi0 = self.project(x0)
        return _simulate_dense(self.A, self.B, self.C, t, u, xi0, method, return_state)

    def step_response(self, t, u_step=None, *, input_index=0, amplitude=1.0, xi0=None, x0=None, method="zoh",
                      return_state=True):
        """Response to a cable step at t[0]: u = ``u_step`` (m,), or ``amplitude`` [N] on actuator
        ``input_index``. See :meth:`simulate`."""
        us = _step_input(self.m, u_step, input_index, amplitude)
        return self.simulate(t, us, xi0, x0=x0, method=method, return_state=return_state)

    simulate_step = step_response

    # ------------------------------------------------------------------ I/O
    def save(self, path):
        """Write to ``.npz`` (with the projection bases when attached). Returns the path written."""
        path = _npz_path(path)
        a = dict(format_version=np.array(_FORMAT_VERSION), kind=np.array("ReducedModel"), A=self.A, B=self.B,
                 C=self.C, r_v=np.array(self.r_v), r_d=np.array(self.r_d), u0=self.u0,
                 has_energy_matrix=np.array(self.energy_matrix is not None),
                 energy_matrix=np.zeros((0, 0)) if self.energy_matrix is None else self.energy_matrix,
                 has_projection=np.array(self.projection is not None),
                 info_json=np.array(json.dumps(self.info, default=_json_default)))
        if self.projection is not None:
            a.update(self.projection._arrays(prefix="proj_"))
        np.savez(path, **a)
        return path

    @classmethod
    def load(cls, path):
        """Read a reduced model written by :meth:`save`."""
        with np.load(os.fspath(path), allow_pickle=False) as f:
            _check_kind(f, "ReducedModel", path)
            proj = Projection._from_arrays(f, prefix="proj_") if bool(f["has_projection"]) else None
            P = f["energy_matrix"] if bool(f["has_energy_matrix"]) else None
            return cls(f["A"], f["B"], f["C"], int(f["r_v"]), int(f["r_d"]), projection=proj, energy_matrix=P,
                       u0=f["u0"], info=json.loads(str(f["info_json"])))


# ============================================================================ helpers
def _sign_fix(V):
    """Make the largest-magnitude entry of every column positive (reproducible bases)."""
    if V.size == 0:
        return V
    idx = np.argmax(np.abs(V), axis=0)
    s = np.sign(V[idx, np.arange(V.shape[1])])
    s[s == 0] = 1.0
    return V * s


def _orthonormalize(V, M=None):
    """Re-orthonormalise the columns of V in the Euclidean or the M inner product
    (V <- V R^-1 with R^T R = V^T G V; keeps the span and, for nearly orthonormal V, the columns)."""
    for _ in range(2):
        G = V.T @ (V if M is None else M @ V)
        G = 0.5 * (G + G.T)
        R = sla.cholesky(G, lower=False)
        V = sla.solve_triangular(R, V.T, trans="T", lower=False).T
    return V


def _pair(value, name):
    if value is None:
        return None, None
    if np.ndim(value) == 0:
        return value, value
    value = tuple(value)
    if len(value) != 2:
        raise ReductionError(f"{name} must be a scalar or a (velocity, displacement) pair, got {value!r}")
    return value


def _check_rank_arg(r, name):
    if r is None:
        raise ReductionError(f"{name} is required when tol is not given")
    if isinstance(r, (bool, np.bool_)) or not float(r).is_integer():
        raise ReductionError(f"{name} must be a positive integer, got {r!r}")
    r = int(r)
    if r < 1:
        raise ReductionError(f"{name} must be >= 1, got {r}")
    return r


def _get_mass(M, n):
    if M is None:
        raise ReductionError("inner_product='mass' needs the mass matrix: pass M=lin.M (or M=lin)")
    if isinstance(M, LinearModel):
        M = M.M
    M = sp.csr_matrix(M, dtype=np.float64) if sp.issparse(M) else sp.csr_matrix(np.asarray(M, dtype=np.float64))
    if M.shape != (n, n):
        raise ReductionError(f"M has shape {M.shape} but the snapshots have n={n} rows")
    return M


def _is_diagonal(M):
    M = M.tocoo()
    return bool(np.all(M.row[M.data != 0] == M.col[M.data != 0]))


# ============================================================================ POD (eq. 17-23)
def _choose_rank(s, total, r, tol, r_max, rank, name, block):
    """The retained rank: fixed r, or the smallest r with captured energy >= 1 - tol."""
    if tol is not None:
        tol = float(tol)
        if not 0.0 < tol < 1.0:
            raise ReductionError(f"tol must lie in (0, 1), got {tol}")
        curve = np.cumsum(s**2) / total
        hits = np.flatnonzero(curve >= 1.0 - tol)
        r = int(hits[0]) + 1 if hits.size else s.size
        r = min(r, rank)
    else:
        r = _check_rank_arg(r, name)
    if r_max is not None:
        r = min(r, _check_rank_arg(r_max, "max_r"))
    if r > rank:
        shown = ", ".join(f"{x:.3g}" for x in s[: min(s.size, rank + 2)])
        raise ReductionError(f"{name}={r} exceeds the numerical rank {rank} of the {block} snapshots "
                             f"(leading singular values {shown}): lower {name} or add snapshots")
    return r


def _pod_block(S, r, tol, r_max, M, name, block, method, n_values):
    """POD basis of one block: (V (n, r), singular values, total energy)."""
    n, s = S.shape
    MS = S if M is None else np.asarray(M @ S)  # the weighted snapshots, for the energy and the Gram matrix
    total = float(np.einsum("ij,ij->", S, MS))
    if total == 0.0:
        raise ReductionError(f"the {block} snapshots are all zero: nothing to build a basis from")
    diag = None
    if M is not None and _is_diagonal(M):
        diag = M.diagonal()
        if np.any(diag <= 0):
            raise ReductionError("the lumped mass matrix has non-positive entries: it is not positive definite")
    if method == "auto":
        small = min(n, s) <= 500 and (M is None or diag is not None or n <= 2000)
        method = "svd" if small else "gram"
    eps = np.finfo(float).eps
    if method == "svd":
        # weighted snapshots L^T S with M = L L^T: their left singular vectors U give V = L^-T U
        if M is None:
            St = S
        elif diag is not None:
            St = S * np.sqrt(diag)[:, None]
        else:
            try:
                L = np.linalg.cholesky(M.toarray())
            except np.linalg.LinAlgError as exc:
                raise ReductionError("the mass matrix is not positive definite (Cholesky failed)") from exc
            St = L.T @ S
        U, sv, _ = np.linalg.svd(St, full_matrices=False)
        rank = int(np.sum(sv > max(n, s) * eps * 10 * sv[0]))
        r = _choose_rank(sv, total, r, tol, r_max, rank, name, block)
        V = U[:, :r]
        if diag is not None:
            V = V / np.sqrt(diag)[:, None]
        elif M is not None:
            V = sla.solve_triangular(L.T, V, lower=False)
    elif method == "gram":
        # method of snapshots: G = S^T M S (s x s), top eigenpairs (lam, y) -> basis S y / sqrt(lam)
        G = S.T @ MS
        G = 0.5 * (G + G.T)
        if n_values is None:
            lam, Y = sla.eigh(G, driver="evd")  # all s eigenpairs (divide and conquer: fast, predictable)
        else:
            k = min(s, max(int(n_values), 1 if tol is not None else _check_rank_arg(r, name)))
            lam, Y = sla.eigh(G, subset_by_index=[s - k, s - 1], driver="evr")
            if tol is not None and k < s and np.sum(lam) < (1.0 - float(tol)) * total:
                lam, Y = sla.eigh(G, driver="evd")  # the requested energy lies beyond the first k values
        lam, Y = lam[::-1], Y[:, ::-1]
        sv = np.sqrt(np.clip(lam, 0.0, None))
        rank = int(np.sum(lam > max(n, s) * eps * 100 * lam[0]))
        r = _choose_rank(sv, total, r, tol, r_max, rank, name, block)
        V = (S @ Y[:, :r]) / sv[:r]
    else:
        raise ReductionError(f"unknown method {method!r}: use 'auto', 'svd' or 'gram'")
    V = _orthonormalize(V, M)
    return _sign_fix(V), sv, total


def _snapshot_matrices(snapshots):
    if isinstance(snapshots, Snapshots):
        return snapshots.velocities, snapshots.displacements
    if isinstance(snapshots, (tuple, list)) and len(snapshots) == 2:
        s = Snapshots(snapshots[0], snapshots[1])
        return s.velocities, s.displacements
    raise ReductionError(f"pod() needs Snapshots or a (velocities, displacements) pair, got "
                         f"{type(snapshots).__name__}")


def pod(snapshots, r_v=3, r_d=3, *, tol=None, max_r=None, inner_product="euclidean", M=None, method="auto",
        n_singular_values=None) -> Projection:
    """Structure-preserving POD: separate bases for velocities and displacements (eq. 22-23).

    Args:
        snapshots: :class:`Snapshots` (or a (velocities, displacements) pair of (n, s) arrays).
        r_v, r_d: retained ranks (ignored when ``tol`` is given).
        tol: captured-energy tolerance: per block, the smallest r with
            sum_{i<=r} s_i^2 / sum_i s_i^2 >= 1 - tol. A scalar or a (tol_v, tol_d) pair.
        max_r: optional cap on the ranks chosen by ``tol`` (scalar or pair).
        inner_product: "euclidean" (Vv^T Vv = I, Wv = Vv) or "mass" (Vv^T M Vv = I,
            Wv = M Vv, so W^T V = I; the singular values are those of the
            M-weighted snapshots L^T S, M = L L^T).
        M: the (n, n) mass matrix [kg] (or a LinearModel), required for "mass".
        method: "svd" (LAPACK thin SVD of the weighted snapshots L^T S, M = L L^T;
            L = sqrt(M) for a lumped M, a dense Cholesky factor otherwise, so n must
            be moderate), "gram" (method of snapshots: top eigenpairs of the s x s
            matrix S^T M S; any sparse SPD M, nothing of size n x n is formed) or
            "auto" (svd when min(n, s) <= 500 and M is the identity, diagonal or
            n <= 2000; else gram, which for n ~ 4600, s ~ 3000 takes about 2 s per
            block against about 15 s for the SVD).
        n_singular_values: with method "gram", compute only this many leading
            eigenpairs of the s x s matrix (default: all, by divide and conquer; all
            are computed anyway when ``tol`` needs more).
            The captured-energy denominator always uses all of them (the squared
            M-weighted Frobenius norm of the snapshots).

    Returns:
        :class:`Projection` with ``singular_values_v`` / ``singular_values_d``.

    Raises:
        ReductionError: empty or all-zero snapshots, mismatched sizes, a rank
            larger than the numerical rank of the snapshots, a bad M.
    """
    Sv, Sd = _snapshot_matrices(snapshots)
    n, s = Sv.shape
    if n == 0 or s == 0:
        raise ReductionError(f"the snapshots are empty (n={n} DOFs, s={s} snapshots)")
    if inner_product not in ("euclidean", "mass"):
        raise ReductionError(f"inner_product must be 'euclidean' or 'mass', got {inner_product!r}")
    Mm = _get_mass(M, n) if inner_product == "mass" else None
    if inner_product == "euclidean" and M is not None:
        warnings.warn("M is ignored with inner_product='euclidean'", stacklevel=2)
    tol_v, tol_d = _pair(tol, "tol")
    cap_v, cap_d = _pair(max_r, "max_r")
    Vv, sv, tv = _pod_block(Sv, r_v, tol_v, cap_v, Mm, "r_v", "velocity", method, n_singular_values)
    Vd, sd, td = _pod_block(Sd, r_d, tol_d, cap_d, Mm, "r_d", "displacement", method, n_singular_values)
    if Mm is None:
        Wv, Wd = Vv, Vd
    else:
        Wv, Wd = np.asarray(Mm @ Vv), np.asarray(Mm @ Vd)
    info = {"num_snapshots": s, "total_energy_v": tv, "total_energy_d": td, "tol": tol}
    return Projection(Vv, Vd, Wv, Wd, inner_product=inner_product, singular_values_v=sv, singular_values_d=sd,
                      method="pod", info=info)


# ============================================================================ modal
def modal(lin: LinearModel, r_v=3, r_d=3, *, dense_below=400) -> Projection:
    """Modal basis: the lowest eigenmodes of K phi = w^2 M phi, M-orthonormal.

    The same modes serve both blocks: Vv = Phi[:, :r_v], Vd = Phi[:, :r_d],
    W = M V (so W^T V = I, inner product "mass"). Uses
    ``scipy.sparse.linalg.eigsh`` in shift-invert mode about sigma = 0 on the
    generalised problem (needs K positive definite on the free DOFs), or a dense
    ``scipy.linalg.eigh`` when n <= ``dense_below`` or nearly all modes are asked
    for. ``info`` holds the eigenvalues w^2 [rad^2/s^2] and frequencies [Hz].
    K and M are symmetrised ((K + K^T) / 2) first.

    With r_v = r_d = n the projection is a change of coordinates and the reduced
    model reproduces the full one exactly.
    """
    if not isinstance(lin, LinearModel):
        raise ReductionError(f"modal() needs a LinearModel, got {type(lin).__name__}")
    r_v = _check_rank_arg(r_v, "r_v")
    r_d = _check_rank_arg(r_d, "r_d")
    n = lin.n
    k = max(r_v, r_d)
    if k > n:
        raise ReductionError(f"asked for {k} modes but the model has only n={n} free DOFs")
    K = (0.5 * (lin.K + lin.K.T)).tocsc()
    M = (0.5 * (lin.M + lin.M.T)).tocsc()
    if n <= dense_below or k >= n - 1:
        try:
            lam, Phi = sla.eigh(K.toarray(), M.toarray(), subset_by_index=[0, k - 1])
        except np.linalg.LinAlgError as exc:
            raise ReductionError(f"the eigenproblem (K, M) failed ({exc}): M must be positive definite") from exc
    else:
        try:
            lam, Phi = spla.eigsh(K, k=k, M=M, sigma=0.0, which="LM")
        except (RuntimeError, spla.ArpackError, spla.ArpackNoConvergence) as exc:
            raise ReductionError(f"shift-invert eigsh about 0 failed ({exc}): K must be positive definite "
                                 "(fix some nodes) and M positive definite") from exc
    order = np.argsort(lam)
    lam, Phi = lam[order], Phi[:, order]
    scale = max(spla.norm(K, np.inf) / max(spla.norm(M, np.inf), 1e-300), 1e-300)
    if lam[0] <= 1e-12 * scale:
        raise ReductionError(f"K is not positive definite on the free DOFs (lowest eigenvalue w^2 = {lam[0]:.3e}): "
                             "the model has rigid-body or unstable modes; fix some nodes or check the equilibrium")
    Phi = Phi / np.sqrt(np.einsum("ij,ij->j", Phi, M @ Phi))[None, :]
    if np.abs(Phi.T @ (M @ Phi) - np.eye(k)).max() > 1e-10:  # repeated eigenvalues
        Phi = _orthonormalize(Phi, M)
    Phi = _sign_fix(Phi)
    MPhi = np.asarray(M @ Phi)
    info = {"eigenvalues": lam, "omega": np.sqrt(lam), "frequencies_hz": np.sqrt(lam) / (2 * np.pi)}
    return Projection(Phi[:, :r_v], Phi[:, :r_d], MPhi[:, :r_v], MPhi[:, :r_d], inner_product="mass",
                      method="modal", info=info)


# ============================================================================ SOBT
def _psd_factor(X, rtol=1e-13):
    """L with L L^T = X for a symmetric positive semi-definite X (eigen-decomposition, tiny modes dropped)."""
    X = 0.5 * (X + X.T)
    lam, U = np.linalg.eigh(X)
    keep = lam > rtol * max(lam.max(), 0.0)
    if not np.any(keep):
        raise ReductionError("a Gramian is zero: the system is not controllable / observable from the chosen "
                             "inputs / outputs")
    return U[:, keep] * np.sqrt(lam[keep])[None, :]


def _balanced_pair(Rc, Lo, r, name):
    """Balanced trial / test bases of one block from Gramian factors (square-root method,
    balancing-free: orthonormalised then biorthogonalised W <- W (V^T W)^-1)."""
    U, s, VT = np.linalg.svd(Lo.T @ Rc, full_matrices=False)
    rank = int(np.sum(s > s[0] * 1e-12))
    if r > rank:
        raise ReductionError(f"r={r} exceeds the {rank} non-negligible {name} singular values "
                             f"({', '.join(f'{x:.3g}' for x in s[:rank + 1])})")
    V, _ = np.linalg.qr(Rc @ VT[:r].T)
    W, _ = np.linalg.qr(Lo @ U[:, :r])
    G = V.T @ W
    if np.linalg.cond(G) > 1e12:
        raise ReductionError(f"the {name} balanced bases are (nearly) orthogonal to each other: lower r")
    return V, W @ np.linalg.inv(G), s


def _sobt_dense(lin, r, variant):
    n = lin.n
    A, B, C = lin.state_space(dense=True)
    if np.linalg.eigvals(A).real.max() >= 0:
        raise ReductionError("the linear model is not asymptotically stable: balanced truncation needs "
                             "a damped model (D positive definite) with K positive definite")
    try:
        P = sla.solve_continuous_lyapunov(A, -B @ B.T)
        Q = sla.solve_continuous_lyapunov(A.T, -C.T @ C)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ReductionError(f"the Lyapunov equations could not be solved ({exc}): is the model stable "
                             "(D positive definite, K positive definite)?") from exc
    # position (d) and velocity (v) blocks of the Gramians of eq. (9); for the standard form
    # these equal the E-form Gramians of pyMOR up to M (vo_std = M vo_E M)
    Rp, Lp = _psd_factor(P[n:, n:]), _psd_factor(Q[n:, n:])
    V1, W1, sp_ = _balanced_pair(Rp, Lp, r, "position")
    if variant == "fv":
        V = _orthonormalize(V1, lin.M)
        W = np.asarray(lin.M @ V)
        return V, V, W, W, sp_, sp_
    Rv, Lv = _psd_factor(P[:n, :n]), _psd_factor(Q[:n, :n])
    V2, W2, sv_ = _balanced_pair(Rv, Lv, r, "velocity")
    return V2, V1, W2, W1, sv_, sp_


def _pymor_va(va):
    a = np.asarray(va.to_numpy())
    if a.shape == (va.dim, len(va)):
        return a
    return a.T


def _sobt_pymor(lin, r, variant):
    try:
        from pymor.models.iosys import SecondOrderModel
        from pymor.reductors.sobt import SOBTfvReductor, SOBTReductor
    except ImportError as exc:
        raise ImportError("sobt(backend='pymor') needs pyMOR, which is not installed: pip install pymor "
                          "(or use backend='dense' for small models)") from exc
    n = lin.n
    C = lin.C.tocsr()
    fom = SecondOrderModel.from_matrices(lin.M.tocsc(), lin.D.tocsc(), lin.K.tocsc(), lin.H.T.toarray(),
                                         C[:, n:].toarray(), Cv=C[:, :n].toarray())
    if variant == "fv":
        red = SOBTfvReductor(fom)
        red.reduce(r)
        V = _orthonormalize(_pymor_va(red.V), lin.M)
        W = np.asarray(lin.M @ V)
        s = np.asarray(fom.psv())
        return V, V, W, W, s, s
    red = SOBTReductor(fom)
    red.reduce(r)
    V1, W1 = _pymor_va(red.V1), _pymor_va(red.W1)  # positions
    V2, W2 = _pymor_va(red.V2), _pymor_va(red.W2)  # velocities (W2 in pyMOR's E-form: multiply by M)
    Wd = W1 @ np.linalg.inv(V1.T @ W1)
    MW2 = np.asarray(lin.M @ W2)
    Wv = MW2 @ np.linalg.inv(V2.T @ MW2)
    return V2, V1, Wv, Wd, np.asarray(fom.vsv()), np.asarray(fom.psv())


def sobt(lin: LinearModel, r, *, variant="sobt", backend="auto", max_dense_n=600) -> Projection:
    """Second-order balanced truncation (the paper's ref. [17] family), structure-preserving.

    ``variant="sobt"`` (default): Chahlaoui, Lemonnier, Vandendorpe & Van Dooren
    (2006), as pyMOR's ``SOBTReductor``: the position Gramians (the d blocks of
    the controllability and observability Gramians of eq. 9) are balanced for the
    displacement basis (Vd, Wd), the velocity Gramians for the velocity basis
    (Vv, Wv), each truncated to r. The reduced model keeps the block structure of
    eq. (22-23): A_r = [[-Wv^T M^-1 D Vv, -Wv^T M^-1 K Vd], [Wd^T Vv, 0]], which is
    the pyMOR reduced second-order model up to a change of coordinates.
    ``variant="fv"``: free-velocity balancing (Meyer & Srinivasan 1996): one
    position-balanced basis V for both blocks, made M-orthonormal, Galerkin in the
    M inner product (W = M V), which keeps the reduced M (= I), D, K symmetric
    positive definite and hence the reduced model stable.

    ``backend``: "dense" (our implementation: dense Gramians from
    ``scipy.linalg.solve_continuous_lyapunov`` (Bartels-Stewart) on the 2n x 2n
    standard form of eq. 9; O((2n)^3): about 1 s for n = 300, minutes for
    n = 1000 on one core; n <= ``max_dense_n``), "pymor" (pyMOR's low-rank ADI
    Gramians on the sparse matrices; needs ``pip install pymor`` and few outputs;
    ADI can converge slowly for lightly damped models) or "auto" (dense when
    n <= max_dense_n, else pyMOR). Needs an asymptotically stable
    model (D and K positive definite) with an input-output map (H, C) that is
    not zero. Bases are computed by the balancing-free square-root method, so W^T V = I.

    Returns a :class:`Projection` (r_v = r_d = r, inner product "oblique";
    singular_values_v / _d are the velocity / position singular values).
    """
    if not isinstance(lin, LinearModel):
        raise ReductionError(f"sobt() needs a LinearModel, got {type(lin).__name__}")
    r = _check_rank_arg(r, "r")
    if variant not in ("sobt", "fv"):
        raise ReductionError(f"variant must be 'sobt' or 'fv', got {variant!r}")
    if r >= lin.n:
        raise ReductionError(f"r={r} must be smaller than n={lin.n}")
    if lin.m == 0 or lin.p == 0:
        raise ReductionError("balanced truncation needs at least one input (row of H) and one output (row of C)")
    if backend == "auto":
        backend = "dense" if lin.n <= max_dense_n else "pymor"
    if backend == "dense":
        if lin.n > max_dense_n:
            raise ReductionError(f"dense SOBT with n={lin.n} > max_dense_n={max_dense_n} costs O((2n)^3): use "
                                 "backend='pymor' (pip install pymor) or raise max_dense_n")
        Vv, Vd, Wv, Wd, sv, sd = _sobt_dense(lin, r, variant)
    elif backend == "pymor":
        Vv, Vd, Wv, Wd, sv, sd = _sobt_pymor(lin, r, variant)
    else:
        raise ReductionError(f"backend must be 'auto', 'dense' or 'pymor', got {backend!r}")
    return Projection(Vv, Vd, Wv, Wd, inner_product="oblique" if variant == "sobt" else "mass",
                      singular_values_v=sv, singular_values_d=sd, method="sobt",
                      info={"variant": variant, "backend": backend})
