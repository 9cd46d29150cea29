"""The linear second-order model of a soft robot around a static equilibrium.

The paper (eq. 7) linearises the FEM dynamics around an equilibrium q0 under the
tensions u0:

    M dv/dt = -K d - D v + H^T u,        dd/dt = v,        d = q - q0,

with ``M``, ``K``, ``D`` evaluated at (q0, 0) and ``u`` the deviation of the cable
tensions from ``u0``. In first-order form (eq. 9), with the state x = (v, d) in R^{2n}:

    dx/dt = A x + B u,   y = C x,
    A = [[-M^-1 D, -M^-1 K], [I, 0]],   B = [[M^-1 H^T], [0]].

The total energy (eq. 10-12) is E(x) = 1/2 v^T M v + 1/2 d^T K d.

Every vector and matrix here is over the *free* DOFs only (node-major numbering:
global dof = 3 * node + axis; ``free_dofs`` lists the global indices that are
free, in the order of the rows of ``M``). SI units throughout: kilograms (M),
newtons per metre (K), newton-seconds per metre (D), metres (d, q0), metres per
second (v), newtons (u, u0), seconds (t).

The A and B operators apply M^-1 through one cached sparse LU factorisation of M
(``scipy.sparse.linalg.splu``); M^-1 is never formed.

One concept, the LinearModel with its matrices, responses, conversions and files, in one module
(~700 lines) so that its file format and its checks sit beside the class they serve.
"""
from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.errors import FileFormatError, ModelError

__all__ = ["LinearModel", "LinearResponse", "position_output_matrix"]

_FORMAT_VERSION = 1
_SPARSE_NAMES = ("M", "K", "D", "H", "C")


# ----------------------------------------------------------------------------- helpers
def _as_csr(name, A, shape=None):
    """Convert ``A`` to a float64 CSR matrix and check its shape and finiteness."""
    if A is None:
        raise ModelError(f"{name} is required (got None)")
    if sp.issparse(A):
        A = sp.csr_matrix(A, dtype=np.float64)
    else:
        arr = np.asarray(A, dtype=np.float64)
        if arr.ndim != 2:
            raise ModelError(f"{name} must be a 2-D matrix, got an array of shape {arr.shape}")
        A = sp.csr_matrix(arr)
    if shape is not None:
        for want, got in zip(shape, A.shape):
            if want is not None and want != got:
                raise ModelError(f"{name} must have shape {_fmt_shape(shape)}, got {A.shape}")
    if A.nnz and not np.all(np.isfinite(A.data)):
        bad = int(np.count_nonzero(~np.isfinite(A.data)))
        raise ModelError(f"{name} has {bad} non-finite (NaN or inf) entries")
    A.sum_duplicates()
    A.sort_indices()
    return A


def _fmt_shape(shape):
    return "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"


def _asymmetry(A):
    """max |A - A^T| / max |A| (0 for a zero matrix)."""
    scale = abs(A).max() if A.nnz else 0.0
    if scale == 0.0:
        return 0.0
    diff = A - A.T
    return float(abs(diff).max() / scale) if diff.nnz else 0.0


def position_output_matrix(nodes, free_dofs, num_nodes):
    """Output matrix selecting the displacements of ``nodes``.

    Returns ``(C, dofs)``: ``C`` is a CSR matrix of shape (3k, 2n) acting on the
    state x = (v, d) (eq. 9), with row 3*i + axis giving the displacement d [m]
    of ``nodes[i]`` along ``axis``; ``dofs`` are the global DOF indices
    3*node + axis of the rows. The rows of fixed DOFs have no entries (the
    displacement of a fixed DOF is zero), so ``y.reshape(k, 3)`` is always the
    displacement of the k nodes.
    """
    free_dofs = np.asarray(free_dofs, dtype=np.int64)
    n = free_dofs.size
    nodes = np.atleast_1d(np.asarray(nodes))
    if nodes.ndim != 1 or nodes.size == 0:
        raise ModelError(f"output nodes must be a non-empty 1-D list of node indices, got shape {nodes.shape}")
    if not np.issubdtype(nodes.dtype, np.integer):
        if np.issubdtype(nodes.dtype, np.floating) and np.all(nodes == np.round(nodes)):
            nodes = nodes.astype(np.int64)
        else:
            raise ModelError(f"output nodes must be integer node indices, got dtype {nodes.dtype}")
    bad = nodes[(nodes < 0) | (nodes >= num_nodes)]
    if bad.size:
        raise ModelError(f"output node {int(bad[0])} is out of range: the model has {num_nodes} nodes")
    dofs = (3 * nodes[:, None] + np.arange(3)[None, :]).ravel()
    position = np.full(3 * num_nodes, -1, dtype=np.int64)
    position[free_dofs] = np.arange(n)
    cols = position[dofs]
    rows = np.arange(dofs.size)
    keep = cols >= 0
    if not np.any(keep):
        warnings.warn(f"all DOFs of the output nodes {nodes.tolist()} are fixed: the output is always zero",
                      stacklevel=3)
    C = sp.csr_matrix((np.ones(int(keep.sum())), (rows[keep], n + cols[keep])), shape=(dofs.size, 2 * n))
    return C, dofs


def _uniform_dt(t):
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.size < 2:
        raise ModelError(f"t must be a 1-D array of at least 2 sample times [s], got shape {t.shape}")
    dts = np.diff(t)
    dt = float(dts.mean())
    if not np.all(dts > 0):
        raise ModelError("t must be strictly increasing")
    if np.max(np.abs(dts - dt)) > 1e-6 * dt:
        raise ModelError("t must be uniformly spaced (the time stepping uses one constant step)")
    return t, dt


def _input_samples(u, T, m):
    """Broadcast ``u`` (scalar, (m,) or (T, m)) to a (T, m) array."""
    u = np.asarray(u, dtype=np.float64)
    if u.ndim == 0:
        u = np.full((T, m), float(u))
    elif u.ndim == 1:
        if u.size == m and not (u.size == T and m == 1):
            u = np.broadcast_to(u, (T, m)).copy()
        elif m == 1 and u.size == T:
            u = u.reshape(T, 1)
        else:
            raise ModelError(f"u must be a scalar, a ({m},) vector or a ({T}, {m}) array, got shape {u.shape}")
    elif u.shape != (T, m):
        raise ModelError(f"u must be a scalar, a ({m},) vector or a ({T}, {m}) array, got shape {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ModelError("u has non-finite entries")
    return u


def _step_input(m, u_step, input_index, amplitude):
    if u_step is not None:
        u_step = np.asarray(u_step, dtype=np.float64).reshape(-1)
        if u_step.size != m:
            raise ModelError(f"u_step must have one entry per actuator (m={m}), got {u_step.size}")
        return u_step
    if m == 0:
        raise ModelError("the model has no actuators: there is no input to step")
    if not 0 <= int(input_index) < m:
        raise ModelError(f"input_index {input_index} is out of range: the model has m={m} actuators")
    e = np.zeros(m)
    e[int(input_index)] = float(amplitude)
    return e


def _zoh_matrices(A, B, dt):
    """Exact zero-order-hold discretisation: x_{k+1} = Ad x_k + Bd u_k."""
    r, m = A.shape[0], B.shape[1]
    aug = np.zeros((r + m, r + m))
    aug[:r, :r] = A * dt
    aug[:r, r:] = B * dt
    E = sla.expm(aug)
    return E[:r, :r], E[:r, r:]


def _simulate_dense(A, B, C, t, u, x0, method, return_state):
    """Time-step dx/dt = A x + B u, y = C x with dense matrices (small systems)."""
    t, dt = _uniform_dt(t)
    r, m = A.shape[0], B.shape[1]
    T = t.size
    u = _input_samples(u, T, m)
    x = np.zeros(r) if x0 is None else np.asarray(x0, dtype=np.float64).reshape(-1)
    if x.size != r:
        raise ModelError(f"x0 must have {r} entries, got {x.size}")
    X = np.empty((T, r))
    X[0] = x
    if method == "zoh":
        Ad, Bd = _zoh_matrices(A, B, dt)
        for k in range(T - 1):
            X[k + 1] = Ad @ X[k] + Bd @ u[k]
    elif method == "trapezoid":
        I = np.eye(r)
        lu = sla.lu_factor(I - 0.5 * dt * A)
        Ap = I + 0.5 * dt * A
        Bu = 0.5 * dt * (u[:-1] + u[1:]) @ B.T
        for k in range(T - 1):
            X[k + 1] = sla.lu_solve(lu, Ap @ X[k] + Bu[k])
    else:
        raise ModelError(f"unknown method {method!r}: use 'zoh' (exact for piecewise-constant u) or 'trapezoid'")
    Y = X @ np.asarray(C).T
    return LinearResponse(t=t, u=u, y=Y, x=X if return_state else None, method=method)


@dataclass
class LinearResponse:
    """Time response of a linear (full or reduced) model.

    Attributes:
        t: (T,) sample times [s].
        u: (T, m) input deviations from u0 [N].
        y: (T, p) outputs y = C x (deviations from the equilibrium) [m for position outputs].
        x: (T, 2n) (or (T, r) for a reduced model) states, or None when not requested.
        method: the time stepping used ("zoh" or "trapezoid").
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    x: np.ndarray | None = None
    method: str = ""


class _BlockOperator(spla.LinearOperator):
    """A LinearOperator with a ``to_dense()`` method (for small systems)."""

    def __init__(self, shape, matmat, rmatmat, dense):
        super().__init__(dtype=np.float64, shape=shape)
        self._mm = matmat
        self._rmm = rmatmat
        self._dense = dense

    def _matvec(self, x):
        return self._mm(np.asarray(x).reshape(-1, 1)).reshape(-1)

    def _matmat(self, X):
        return self._mm(np.asarray(X))

    def _rmatvec(self, x):
        return self._rmm(np.asarray(x).reshape(-1, 1)).reshape(-1)

    def _rmatmat(self, X):
        return self._rmm(np.asarray(X))

    def _adjoint(self):
        return _BlockOperator((self.shape[1], self.shape[0]), self._rmm, self._mm,
                              lambda: self._dense().T)

    def to_dense(self):
        """The operator as a dense numpy array (costs O(n^2) memory: small systems only)."""
        return np.asarray(self._dense())


# ----------------------------------------------------------------------------- the model
class LinearModel:
    """Linear second-order model of a soft robot at a static equilibrium (eq. 7-9, 12).

    Args:
        M: (n, n) mass matrix over the free DOFs [kg], symmetric positive definite.
        K: (n, n) stiffness matrix (tangent of minus the total force at q0) [N/m].
        D: (n, n) damping matrix (derivative of minus the damping force) [N s/m].
        H: (m, n) actuation matrix; the actuator force is H^T u [N] (eq. 7).
        free_dofs: (n,) indices of the free DOFs into the 3N node-major DOFs
            (dof = 3 * node + axis), in the order of the rows of M.
        q0: (3N,) or (N, 3) equilibrium node positions [m] (all DOFs, fixed ones included).
        u0: (m,) actuator tensions at the equilibrium [N] (None: zeros).
        C: (p, 2n) output matrix acting on x = (v, d) (eq. 9). Default: the
            displacements of ``output_nodes``; when neither is given, all free
            displacements (C = [0, I]).
        num_nodes: N (default len(q0) / 3).
        output_nodes: node indices whose displacements form the output
            (see :meth:`position_output`); exclusive with ``C``.
        y0: (p,) the outputs at the equilibrium [their units], so the output is y0 + C x to first
            order (a robot's sensors: `warpsoft.sim.sensors`); None (default) for displacement outputs.
        output_names: one name per row of C (e.g. "tip.x", "cable_1.length"), or None.
        info: free-form metadata (JSON-serialisable values survive :meth:`save`).

    All matrices are stored as float64 CSR. Sparse or dense inputs are accepted.
    The state is x = (v, d) (velocities first, as in eq. 8-9); u, y and x are
    deviations from the equilibrium (u = tension - u0).
    """

    def __init__(self, M, K, D, H, free_dofs, q0, u0, C=None, *, num_nodes=None, output_nodes=None,
                 y0=None, output_names=None, info=None):
        M = _as_csr("M", M)
        if M.shape[0] != M.shape[1]:
            raise ModelError(f"M must be square (n x n), got shape {M.shape}")
        n = M.shape[0]
        if n == 0:
            raise ModelError("M is empty: the model has no free DOFs")
        self.M = M
        self.K = _as_csr("K", K, (n, n))
        self.D = _as_csr("D", D, (n, n))

        q0 = np.asarray(q0, dtype=np.float64)
        if q0.ndim == 2 and q0.shape[1] == 3:
            q0 = q0.reshape(-1)
        if q0.ndim != 1 or q0.size % 3:
            raise ModelError(f"q0 must be the (3N,) or (N, 3) equilibrium positions, got shape {q0.shape}")
        if not np.all(np.isfinite(q0)):
            raise ModelError("q0 has non-finite entries")
        if num_nodes is None:
            num_nodes = q0.size // 3
        num_nodes = int(num_nodes)
        if q0.size != 3 * num_nodes:
            raise ModelError(f"q0 has {q0.size} entries but num_nodes={num_nodes} needs 3 * {num_nodes}")
        self.q0 = q0
        self.num_nodes = num_nodes

        free = np.asarray(free_dofs)
        if free.ndim != 1 or not (np.issubdtype(free.dtype, np.integer) or free.size == 0):
            raise ModelError(f"free_dofs must be a 1-D integer array, got shape {free.shape}, dtype {free.dtype}")
        free = free.astype(np.int64)
        if free.size != n:
            raise ModelError(f"free_dofs has {free.size} entries but M is {n} x {n}")
        if free.size and (free.min() < 0 or free.max() >= 3 * num_nodes):
            raise ModelError(f"free_dofs must lie in [0, {3 * num_nodes}) (3 DOFs for each of {num_nodes} nodes)")
        if np.unique(free).size != free.size:
            raise ModelError("free_dofs has repeated entries")
        self.free_dofs = free

        H = _as_csr("H", H)
        if H.shape[1] != n:
            hint = (f" (it has 3N = {3 * num_nodes} columns: restrict it to the free DOFs, H[:, free_dofs])"
                    if H.shape[1] == 3 * num_nodes else "")
            raise ModelError(f"H must have shape (m, n={n}), got {H.shape}{hint}")
        self.H = H
        m = H.shape[0]
        if u0 is None:
            u0 = np.zeros(m)
        u0 = np.asarray(u0, dtype=np.float64).reshape(-1)
        if u0.size != m:
            raise ModelError(f"u0 must have one tension per actuator (m={m}, the rows of H), got {u0.size}")
        if not np.all(np.isfinite(u0)):
            raise ModelError("u0 has non-finite entries")
        self.u0 = u0

        self.output_nodes = None
        self.output_dofs = None
        if C is not None and output_nodes is not None:
            raise ModelError("give either C or output_nodes, not both")
        if C is not None:
            self.C = _as_csr("C", C, (None, 2 * n))
        elif output_nodes is not None:
            self.C = self.position_output(output_nodes, _set=True)
        else:
            self.C = sp.hstack([sp.csr_matrix((n, n)), sp.identity(n, format="csr")], format="csr")
            self.output_dofs = free.copy()
        p = self.C.shape[0]
        self.y0 = None
        if y0 is not None:
            self.y0 = np.asarray(y0, dtype=np.float64).reshape(-1)
            if self.y0.size != p:
                raise ModelError(f"y0 must give the outputs at the equilibrium, one per row of C ({p}); got "
                                 f"{self.y0.size} value(s)")
            if not np.all(np.isfinite(self.y0)):
                raise ModelError("y0 has non-finite entries")
        self.output_names = None
        if output_names is not None:
            names = [str(s) for s in output_names]
            if len(names) != p:
                raise ModelError(f"output_names must give one name per row of C ({p}); got {len(names)}")
            if len(set(names)) != p:
                raise ModelError(f"output_names must be unique; {sorted({s for s in names if names.count(s) > 1})} "
                                 "repeat")
            self.output_names = names

        self.info = dict(info) if info else {}
        for name in ("M", "K", "D"):
            a = _asymmetry(getattr(self, name))
            if a > 1e-8:
                warnings.warn(f"{name} is not symmetric (max |{name} - {name}^T| / max |{name}| = {a:.2e})",
                              stacklevel=2)
        self._lu = None

    # ------------------------------------------------------------------ sizes
    @property
    def n(self) -> int:
        """Number of free DOFs (the state has 2n entries)."""
        return self.M.shape[0]

    @property
    def m(self) -> int:
        """Number of actuators (rows of H)."""
        return self.H.shape[0]

    @property
    def p(self) -> int:
        """Number of outputs (rows of C)."""
        return self.C.shape[0]

    @property
    def fixed_dofs(self) -> np.ndarray:
        """Global indices of the fixed DOFs (complement of ``free_dofs``)."""
        mask = np.ones(3 * self.num_nodes, dtype=bool)
        mask[self.free_dofs] = False
        return np.flatnonzero(mask)

    @property
    def output_offset(self):
        """What y = C x is a deviation from: ``y0`` when set (sensor outputs), else q0 at the output
        DOFs (so y + output_offset is the position [m]), or None for a custom C."""
        if self.y0 is not None:
            return self.y0
        return None if self.output_dofs is None else self.q0[self.output_dofs]

    def __repr__(self):
        return f"LinearModel(n={self.n}, m={self.m}, p={self.p}, nodes={self.num_nodes})"

    # ------------------------------------------------------------------ outputs
    def position_output(self, nodes, *, _set=False):
        """C (3k x 2n, CSR) selecting the displacements d of ``nodes`` (eq. 9's y = C x).

        Row 3*i + axis is the displacement [m] of ``nodes[i]`` along ``axis``;
        rows of fixed DOFs have no entries. Does not modify the model (assign
        ``lin.C`` yourself, or pass ``output_nodes`` to the constructor).
        """
        C, dofs = position_output_matrix(nodes, self.free_dofs, self.num_nodes)
        if _set:
            self.output_nodes = np.atleast_1d(np.asarray(nodes)).astype(np.int64)
            self.output_dofs = dofs
        return C

    # ------------------------------------------------------------------ DOF scatter/gather
    def full_dofs(self, x_free, *, add_q0=False, fill=0.0):
        """Scatter free-DOF vectors to node arrays.

        Args:
            x_free: (n,) or (n, k) values on the free DOFs (e.g. d or v, or
                snapshot columns).
            add_q0: add the equilibrium positions (turns displacements d into
                positions q = q0 + d [m]).
            fill: value of the fixed DOFs (before adding q0).

        Returns:
            (N, 3) for a vector, (k, N, 3) for k columns (time-major, like
            ``Trajectory.positions``).
        """
        x = np.asarray(x_free, dtype=np.float64)
        single = x.ndim == 1
        X = x.reshape(-1, 1) if single else x
        if X.ndim != 2 or X.shape[0] != self.n:
            raise ModelError(f"x_free must have shape (n={self.n},) or (n, k), got {x.shape}")
        out = np.full((X.shape[1], 3 * self.num_nodes), float(fill))
        out[:, self.free_dofs] = X.T
        if add_q0:
            out += self.q0[None, :]
        out = out.reshape(X.shape[1], self.num_nodes, 3)
        return out[0] if single else out

    def to_free(self, x_full, *, subtract_q0=False):
        """Gather node arrays onto the free DOFs (inverse of :meth:`full_dofs`).

        ``x_full`` is (3N,), (N, 3) -> (n,), or (k, N, 3) -> (n, k).
        ``subtract_q0`` turns positions q into displacements d = q - q0 (eq. 6).
        """
        x = np.asarray(x_full, dtype=np.float64)
        N3 = 3 * self.num_nodes
        if x.shape in ((N3,), (self.num_nodes, 3)):
            flat = x.reshape(1, N3)
            single = True
        elif x.ndim == 3 and x.shape[1:] == (self.num_nodes, 3):
            flat = x.reshape(x.shape[0], N3)
            single = False
        else:
            raise ModelError(f"x_full must have shape ({N3},), ({self.num_nodes}, 3) or (k, {self.num_nodes}, 3), "
                             f"got {x.shape}")
        if subtract_q0:
            flat = flat - self.q0[None, :]
        out = flat[:, self.free_dofs].T
        return out[:, 0].copy() if single else np.ascontiguousarray(out)

    # ------------------------------------------------------------------ energy (eq. 10-12)
    def _split_state(self, x, name="x"):
        x = np.asarray(x, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[0] != 2 * self.n:
            raise ModelError(f"{name} must have shape (2n={2 * self.n},) or (2n, k) (x = (v, d)), got {x.shape}")
        return x[: self.n], x[self.n:]

    def energy(self, x):
        """Total energy E = 1/2 v^T M v + 1/2 d^T K d [J] (eq. 10-12).

        ``x`` = (v, d) of shape (2n,) -> float, or (2n, k) -> (k,) energies of the columns.
        """
        v, d = self._split_state(x)
        Ek = 0.5 * np.sum(v * (self.M @ v), axis=0)
        Ep = 0.5 * np.sum(d * (self.K @ d), axis=0)
        E = Ek + Ep
        return float(E) if np.ndim(E) == 0 else E

    # ------------------------------------------------------------------ M^-1 (cached factorisation)
    @property
    def mass_factorization(self):
        """The cached sparse LU factorisation of M (scipy.sparse.linalg.SuperLU)."""
        if self._lu is None:
            try:
                self._lu = spla.splu(self.M.tocsc(), permc_spec="MMD_AT_PLUS_A")
            except RuntimeError as exc:
                raise ModelError(f"M is singular and cannot be factorised ({exc}): "
                                 "every free DOF needs a positive mass") from exc
        return self._lu

    def solve_M(self, rhs, *, transpose=False):
        """M^-1 rhs (or M^-T rhs) through the cached sparse factorisation; rhs (n,) or (n, k)."""
        rhs = np.asarray(rhs, dtype=np.float64)
        if rhs.shape[0] != self.n:
            raise ModelError(f"the right-hand side must have n={self.n} rows, got shape {rhs.shape}")
        if rhs.ndim == 2 and rhs.shape[1] == 0:
            return np.zeros_like(rhs)
        out = self.mass_factorization.solve(np.ascontiguousarray(rhs), trans="T" if transpose else "N")
        if not np.all(np.isfinite(out)):
            raise ModelError("solving with M produced non-finite values: M is singular or badly conditioned")
        return out

    # ------------------------------------------------------------------ state space (eq. 9)
    def state_space(self, dense=False, *, max_dense_n=5000):
        """A, B, C of eq. (9) for x = (v, d).

        Returns ``(A, B, C)`` as ``scipy.sparse.linalg.LinearOperator`` of shapes
        (2n, 2n), (2n, m) and (p, 2n); A and B apply M^-1 through the cached
        sparse LU of M (no inverse is formed). Each has ``.to_dense()``.
        With ``dense=True`` numpy arrays are returned instead (n <= ``max_dense_n``).
        """
        n, m = self.n, self.m
        M, K, D, H, C = self.M, self.K, self.D, self.H, self.C
        KT, DT, HT = K.T.tocsr(), D.T.tocsr(), H.T.tocsr()

        def a_mm(X):
            V, Dd = X[:n], X[n:]
            top = self.solve_M(-(D @ V) - (K @ Dd))
            return np.vstack([top, V])

        def a_rmm(Y):  # A^T = [[-D^T M^-T, I], [-K^T M^-T, 0]]
            Z = self.solve_M(Y[:n], transpose=True)
            return np.vstack([-(DT @ Z) + Y[n:], -(KT @ Z)])

        def a_dense():
            top = -self.solve_M(np.hstack([D.toarray(), K.toarray()]))
            bottom = np.hstack([np.eye(n), np.zeros((n, n))])
            return np.vstack([top, bottom])

        def b_mm(U):
            return np.vstack([self.solve_M(HT @ U), np.zeros((n, U.shape[1]))])

        def b_rmm(Y):
            return H @ self.solve_M(Y[:n], transpose=True)

        def b_dense():
            return np.vstack([self.solve_M(H.T.toarray()), np.zeros((n, m))])

        A = _BlockOperator((2 * n, 2 * n), a_mm, a_rmm, a_dense)
        B = _BlockOperator((2 * n, m), b_mm, b_rmm, b_dense)
        Cop = _BlockOperator(C.shape, lambda X: C @ X, lambda Y: C.T @ Y, C.toarray)
        if dense:
            if n > max_dense_n:
                raise ModelError(f"dense=True with n={n} > max_dense_n={max_dense_n} would need "
                                 f"{(2 * n) ** 2 * 8 / 2**30:.1f} GiB; use the operators, or raise max_dense_n")
            return A.to_dense(), B.to_dense(), Cop.to_dense()
        return A, B, Cop

    # ------------------------------------------------------------------ responses
    def simulate(self, t, u=0.0, x0=None, *, method="trapezoid", return_state=False, max_dense_n=1000):
        """Time response of eq. (9) to the input deviations ``u``.

        Args:
            t: (T,) uniformly spaced sample times [s].
            u: scalar, (m,) (held constant) or (T, m) input deviations from u0 [N].
            x0: (2n,) initial state (v, d) (default: the equilibrium, zeros).
            method: "trapezoid" (default; implicit trapezoidal rule on the sparse
                second-order form, one sparse LU of M + dt/2 D + dt^2/4 K,
                A-stable, second order in dt, input linear between samples) or
                "zoh" (exact for inputs held constant between samples, via a
                dense matrix exponential; n <= ``max_dense_n``).
            return_state: also return the (T, 2n) states.

        Returns:
            :class:`LinearResponse` with y (T, p).

        The trapezoidal rule commutes with Petrov-Galerkin projection, so a
        :class:`~warpsoft.reduction.ReducedModel` simulated with the same method
        and step measures the reduction error alone.
        """
        if method == "zoh":
            if self.n > max_dense_n:
                raise ModelError(f"method='zoh' needs a dense 2n x 2n exponential; n={self.n} > "
                                 f"max_dense_n={max_dense_n}: use method='trapezoid'")
            A, B, C = self.state_space(dense=True)
            return _simulate_dense(A, B, C, t, u, x0, "zoh", return_state)
        if method != "trapezoid":
            raise ModelError(f"unknown method {method!r}: use 'trapezoid' or 'zoh'")
        t, dt = _uniform_dt(t)
        n, T = self.n, t.size
        u = _input_samples(u, T, self.m)
        if x0 is None:
            v = np.zeros(n)
            d = np.zeros(n)
        else:
            v, d = self._split_state(np.asarray(x0, dtype=np.float64).reshape(-1), "x0")
            v, d = v.copy(), d.copy()
        h = 0.5 * dt
        S_plus = (self.M + h * self.D + h * h * self.K).tocsc()
        S_minus = (self.M - h * self.D - h * h * self.K).tocsr()
        lu = spla.splu(S_plus)  # COLAMD ordering: less fill than MMD(A^T+A) on 3-D FEM-like stencils
        f = h * (self.H.T @ (u[:-1] + u[1:]).T).T if self.m else np.zeros((T - 1, n))
        Cv = self.C[:, :n].tocsr()
        Cd = self.C[:, n:].tocsr()
        Y = np.empty((T, self.p))
        X = np.empty((T, 2 * n)) if return_state else None
        Y[0] = Cv @ v + Cd @ d
        if return_state:
            X[0, :n], X[0, n:] = v, d
        for k in range(T - 1):
            v_new = lu.solve(S_minus @ v - dt * (self.K @ d) + f[k])
            d = d + h * (v + v_new)
            v = v_new
            Y[k + 1] = Cv @ v + Cd @ d
            if return_state:
                X[k + 1, :n], X[k + 1, n:] = v, d
        if not np.all(np.isfinite(Y)):
            raise ModelError("the linear response became non-finite")
        return LinearResponse(t=t, u=u, y=Y, x=X, method="trapezoid")

    def step_response(self, t, u_step=None, *, input_index=0, amplitude=1.0, x0=None, method="trapezoid",
                      return_state=False):
        """Response to a cable step applied at t[0]: u = ``u_step`` (m,), or ``amplitude`` [N] on
        actuator ``input_index``. See :meth:`simulate` for the other arguments."""
        us = _step_input(self.m, u_step, input_index, amplitude)
        return self.simulate(t, us, x0, method=method, return_state=return_state)

    simulate_step = step_response

    def frequency_response(self, omega):
        """Transfer function G(i w) = C (i w I - A)^-1 B at the angular frequencies ``omega`` [rad/s].

        Solved on the second-order form, (K + i w D - w^2 M) X = H^T, one sparse
        complex LU per frequency. Returns a complex (len(omega), p, m) array.
        """
        omega = np.atleast_1d(np.asarray(omega, dtype=np.float64))
        n = self.n
        Cv = self.C[:, :n].tocsr()
        Cd = self.C[:, n:].tocsr()
        HT = self.H.T.toarray().astype(np.complex128)
        G = np.empty((omega.size, self.p, self.m), dtype=np.complex128)
        for i, w in enumerate(omega):
            s = 1j * w
            Z = (self.K + s * self.D + (s * s) * self.M).tocsc().astype(np.complex128)
            try:
                X = spla.splu(Z).solve(HT)
            except RuntimeError as exc:
                raise ModelError(f"K + i w D - w^2 M is singular at w = {w} rad/s ({exc})") from exc
            G[i] = s * (Cv @ X) + Cd @ X
        return G

    def static_gain(self):
        """Steady-state output per unit input, C_d K^-1 H^T (p x m): the w = 0 frequency response."""
        return self.frequency_response([0.0])[0].real

    # ------------------------------------------------------------------ I/O
    def save(self, path):
        """Write the model to a ``.npz`` file (sparse parts as CSR arrays). Returns the path written."""
        path = os.fspath(path)
        if not path.endswith(".npz"):
            path += ".npz"
        arrays = {"format_version": np.array(_FORMAT_VERSION)}
        for name in _SPARSE_NAMES:
            A = getattr(self, name)
            arrays[f"{name}_data"] = A.data
            arrays[f"{name}_indices"] = A.indices
            arrays[f"{name}_indptr"] = A.indptr
            arrays[f"{name}_shape"] = np.array(A.shape, dtype=np.int64)
        arrays["free_dofs"] = self.free_dofs
        arrays["q0"] = self.q0
        arrays["u0"] = self.u0
        arrays["num_nodes"] = np.array(self.num_nodes)
        arrays["output_nodes"] = (np.array([], dtype=np.int64) if self.output_nodes is None
                                  else self.output_nodes)
        arrays["has_output_nodes"] = np.array(self.output_nodes is not None)
        arrays["output_dofs"] = (np.array([], dtype=np.int64) if self.output_dofs is None else self.output_dofs)
        arrays["has_output_dofs"] = np.array(self.output_dofs is not None)
        arrays["y0"] = np.zeros(0) if self.y0 is None else self.y0
        arrays["has_y0"] = np.array(self.y0 is not None)
        arrays["output_names"] = np.array([] if self.output_names is None else self.output_names, dtype=str)
        arrays["has_output_names"] = np.array(self.output_names is not None)
        arrays["info_json"] = np.array(json.dumps(self.info, default=_json_default))
        np.savez(path, **arrays)
        return path

    @classmethod
    def load(cls, path):
        """Read a model written by :meth:`save` (``load("c1")`` reads the ``c1.npz`` that
        ``save("c1")`` wrote). A truncated, corrupt or foreign file raises FileFormatError
        naming the part; the sparse matrices are checked before they are rebuilt."""
        from warpsoft.npz import open_npz

        with open_npz(path, "LinearModel") as f:
            if "format_version" not in f:
                raise FileFormatError(f"{str(f.path)!r} is not a warpsoft LinearModel file (no format_version; it "
                                      f"holds {sorted(f.files)[:8]})")
            version = f.scalar("format_version")
            if version > _FORMAT_VERSION:
                raise FileFormatError(f"{str(f.path)!r} is a LinearModel file of format {version}, newer than this "
                                      f"warpsoft reads ({_FORMAT_VERSION}); update warpsoft")
            f.require([f"{n}_{p}" for n in _SPARSE_NAMES for p in ("data", "indices", "indptr", "shape")]
                      + ["free_dofs", "q0", "u0", "num_nodes", "info_json", "has_output_nodes", "output_nodes",
                         "has_output_dofs", "output_dofs"])
            mats = {name: f.csr(name) for name in _SPARSE_NAMES}
            try:
                info = json.loads(f.scalar("info_json", "str"))
            except json.JSONDecodeError as exc:
                raise f.fail("part 'info_json'", f"is not JSON ({exc})") from None
            if not isinstance(info, dict):
                raise f.fail("part 'info_json'", f"holds a {type(info).__name__}, not a JSON object")
            # y0 and the output names (sensor outputs) are optional: files written before them lack them
            y0 = f.array("y0", kind="float", ndim=1) if "has_y0" in f and f.scalar("has_y0", "bool") else None
            names = (f.array("output_names", kind="str", ndim=1).tolist()
                     if "has_output_names" in f and f.scalar("has_output_names", "bool") else None)
            try:
                lin = cls(mats["M"], mats["K"], mats["D"], mats["H"], f.array("free_dofs", kind="int", ndim=1),
                          f.array("q0", kind="float"), f.array("u0", kind="float"), C=mats["C"],
                          num_nodes=f.scalar("num_nodes"), y0=y0, output_names=names, info=info)
            except ModelError as exc:
                raise f.fail("content", f"is inconsistent ({exc})") from None
            if f.scalar("has_output_nodes", "bool"):
                lin.output_nodes = f.array("output_nodes", kind="int", ndim=1).astype(np.int64)
            lin.output_dofs = (f.array("output_dofs", kind="int", ndim=1).astype(np.int64)
                               if f.scalar("has_output_dofs", "bool") else None)
        return lin

    def to_mat(self, path):
        """Write the model for MATLAB (scipy.io.savemat, MATLAB 5 format; M, K, D, H, C as sparse).

        Variables: M, K, D, H, C, q0, u0, num_nodes, free_dofs (0-based, as in
        Python) and free_dofs_1based (MATLAB indexing); with sensor outputs also y0 (p x 1, the
        outputs at the equilibrium: y = y0 + C x) and output_names (a p x 1 cell array of strings).
        Returns the path written.
        """
        from scipy.io import savemat

        path = os.fspath(path)
        if not path.endswith(".mat"):
            path += ".mat"
        data = {name: getattr(self, name).tocsc() for name in _SPARSE_NAMES}
        data.update(q0=self.q0.reshape(-1, 1), u0=self.u0.reshape(-1, 1),
                    free_dofs=self.free_dofs.reshape(-1, 1).astype(np.float64),
                    free_dofs_1based=(self.free_dofs + 1).reshape(-1, 1).astype(np.float64),
                    num_nodes=float(self.num_nodes),
                    description="x = (v, d); dx/dt = [-M\\D, -M\\K; I, 0] x + [M\\H'; 0] u; y = C x")
        if self.output_nodes is not None:
            data["output_nodes"] = self.output_nodes.reshape(-1, 1).astype(np.float64)
        if self.y0 is not None:
            data["y0"] = self.y0.reshape(-1, 1)
        if self.output_names is not None:
            cell = np.empty((len(self.output_names), 1), dtype=object)  # object arrays are written as cells
            cell[:, 0] = self.output_names
            data["output_names"] = cell
        savemat(path, data, do_compression=True)
        return path


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return repr(obj)
