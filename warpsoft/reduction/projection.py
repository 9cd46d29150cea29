"""Block-structured projection bases and the reduced model they give (paper eq. 17-23).

The full state x = (v, d) in R^{2n} (velocities and displacements on the free
DOFs, eq. 9) is approximated block-wise (eq. 22-23):

    v ~ Vv xi_v,   d ~ Vd xi_d,      V = blkdiag(Vv, Vd),   W = blkdiag(Wv, Wd),

with W^T V = I (eq. 17-19), so xi = W^T x (eq. 19) and x ~ V xi (eq. 21). The
reduced first-order model is xi' = A_r xi + B_r u, y = C_r xi with

    A_r = W^T A V = [[-Wv^T M^-1 D Vv, -Wv^T M^-1 K Vd], [Wd^T Vv, 0]],
    B_r = W^T B   = [[Wv^T M^-1 H^T], [0]],          C_r = C V,

computed with r_v sparse solves with M (``lin.solve_M``), never a dense M^-1.
The bases are dimensionless.
"""
from __future__ import annotations

import json
import os
import warnings

import numpy as np
import scipy.sparse as sp

from warpsoft.errors import ReductionError
from warpsoft.linear.linear_model import LinearModel, _json_default, _simulate_dense, _step_input
from warpsoft.reduction.snapshots import _FORMAT_VERSION, _check_kind, _npz_path

_INNER_PRODUCTS = ("euclidean", "mass", "oblique")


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
        :class:`~warpsoft.linear.linear_model.LinearResponse` (x = reduced states (T, r)).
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
