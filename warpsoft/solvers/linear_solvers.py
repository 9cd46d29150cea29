"""The linear solvers of the implicit step, A dv = rhs, as option objects (Newton style).

Each class is first a set of options with a short signature; `ImplicitEuler` binds it
(`bind(integrator)`: a copy with the solver's scratch, made once) and calls it every step.

On the CPU:
- `LaggedCholesky` (the CPU default): CG preconditioned by the sparse Cholesky factor of an
  earlier step's matrix turned by the nodal rotations since (z = Q F^{-1} Q^T r), refreshed by a
  renewal rule on the CG iteration counts (every step where a refresh costs less than a lag-one
  solve). The factor is a 3x3-block Cholesky in Warp kernels on an ordering analysed once
  (warpsoft.solvers.factorizations; qdldl, cholespy or SuperLU as options), and a whole CG solve is
  one kernel launch; the result is converged to `tol` like any CG solve.
- `Cholesky`: a fresh numeric factorisation every solve on the same analysis (exact).
- `LaggedLU`: the former default, CG on a lagged SuperLU factor refactored after
  `refactor_iterations` failed iterations (the Warp-assembled BSR matrix handed to scipy).
- `Direct`: a fresh sparse LU (SuperLU) every solve (exact); the reference.
- `ScipyCG`: CG with a block-Jacobi preconditioner.

On a Warp device (the whole step stays there, so it can be captured in a CUDA graph):
- `FusedCG` (the CUDA default): preconditioned CG in three kernel launches per iteration
  (warpsoft.solvers.fused_cg), with a device-side stopping test;
- `WarpCG`: warp.optim.linear's CG with the same preconditioners.

Soft robots make the step matrix stiffness-dominated (about 1700 block-Jacobi CG iterations per
step on the SoftRobots trunk at h = 0.01 s and a relative tolerance of 1e-8), which is why the CPU
default leans on a rotated factorisation and the device one on a rotation-corrected dense inverse
(warpsoft.solvers.preconditioners). docs/solvers.md lists every option with its measured effect.
"""
from __future__ import annotations

import copy
import inspect
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import warp as wp
import warp.sparse as wsp

from warpsoft.errors import ModelError
from warpsoft.kernels.preconditioner_products import count_solve
from warpsoft.solvers.factorizations import FACTOR_BACKENDS, StepFactor
from warpsoft.solvers.initial_guess import as_guess
from warpsoft.solvers.preconditioners import NodalRotations, as_preconditioner


@runtime_checkable
class LinearSolver(Protocol):
    """What ImplicitEuler needs of a linear solver.

    `name` (str), `on_device` (the solve runs on the Warp device, without host synchronisation
    when asked: capturable), `guess` (where an iterative solve starts: a name of
    warpsoft.solvers.initial_guess.INITIAL_GUESSES, a ProjectionGuess, or None for solvers that
    take none); `bind(integrator)` returns a copy bound to one ImplicitEuler; a bound solver has
    `prepare(h)`, `solve(device_side=False, b=None, x=None) -> iterations` (A dv = rhs into the
    integrator's dv) and, on the CPU, `solve_many(rhs_list) -> (solutions, iterations)`.
    """

    name: str
    on_device: bool

    def bind(self, integrator) -> "LinearSolver": ...

    def solve(self, device_side: bool = False, b=None, x=None) -> int: ...


class _Solver:
    """Shared plumbing: options, binding, and the counters the integrator reports."""

    name = "?"
    on_device = False
    guess = None  # the direct solves overwrite dv without reading it: no guess to make
    tol = None
    max_iterations = None
    default_tol = None  # {dtype: tol} where an iterative solve's tol=None stands for a default

    def bind(self, integrator):
        """A copy of these options bound to `integrator` (an ImplicitEuler), its scratch made."""
        bound = copy.copy(self)
        bound.integrator = integrator
        if bound.tol is None and self.default_tol is not None:
            bound.tol = self.default_tol[integrator.model.dtype]
        bound._setup()
        return bound

    def _setup(self):
        pass

    def prepare(self, h):
        """Build what a step of h [s] needs (no-op on the host)."""

    def solve_many(self, rhs_list):
        raise ModelError(f"{self.name}: solve_many solves on the host; use a scipy solver on the cpu device")

    def _check_cpu(self):
        if not self.integrator.model.device.is_cpu:
            raise ModelError(f"linear_solver {self.name!r} needs the cpu device; use WarpCG() or FusedCG() on "
                             f"{self.integrator.model.device}")

    def __repr__(self):
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.options().items())})"

    def options(self):
        return {}


#: the relative tolerance of an iterative solve given tol=None, per dtype of the state
ITERATIVE_TOL = {"float64": 1e-8, "float32": 1e-5}


def _check_tol(tol, max_iterations):
    if tol is not None and not (np.isfinite(tol) and 0 < tol < 1):
        raise ModelError(f"tol must be a relative residual in (0, 1); got {tol!r}")
    if max_iterations is not None and int(max_iterations) < 1:
        raise ModelError(f"max_iterations must be >= 1; got {max_iterations!r}")


class _HostSolver(_Solver):
    """The scipy solvers: the step matrix on the host, float64."""

    def _setup(self):
        self._check_cpu()
        self.factorizations = 0
        self._lu = None

    def factor(self, A):
        """A fresh sparse LU of A (counted in `factorizations`)."""
        self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options=dict(SymmetricMode=True))
        self.factorizations += 1
        return self._lu

    def solve(self, device_side=False, b=None, x=None):
        if device_side or b is not None or x is not None:
            raise ModelError(f"{self.name} solves on the host: no device-side solve")
        integ = self.integrator
        # the solvers that take a guess start from dv (the integrator wrote it there); the others overwrite it
        x0 = None if self.guess is None else integ.dv.numpy().ravel().astype(np.float64)
        xs, its = self.solve_many([integ.rhs.numpy().ravel().astype(np.float64)], x0=x0)
        integ.dv.assign(xs[0].reshape(-1, 3).astype(integ.model.np_dtype))
        return its


class Direct(_HostSolver):
    """A fresh sparse LU (SuperLU, minimum-degree ordering) of every step's matrix: exact, no
    tolerance; the reference the other solvers are tested against."""

    name = "scipy-direct"

    def solve_many(self, rhs_list, x0=None):
        """Solutions of A x = b for each host vector b, by one fresh factorisation (0 iterations)."""
        lu = self.factor(self.integrator.step_matrix())
        return list(lu.solve(np.column_stack(rhs_list)).T), 0


class LaggedLU(_HostSolver):
    """CG preconditioned by the sparse LU of an earlier step's matrix (the CPU default before
    LaggedCholesky; BENCHMARKS.md compares them).

    Args:
        refactor_iterations: refactor (and solve exactly) when CG needs more iterations than this.
        tol: relative residual tolerance of the CG solve (default 1e-8 in float64, 1e-5 in float32).
    """

    name = "scipy-lagged-lu"
    default_tol = ITERATIVE_TOL

    def __init__(self, refactor_iterations=20, tol=None):
        if int(refactor_iterations) < 1:
            raise ModelError(f"refactor_iterations must be >= 1; got {refactor_iterations!r}")
        _check_tol(tol, None)
        self.refactor_iterations, self.tol = int(refactor_iterations), tol

    def options(self):
        return dict(refactor_iterations=self.refactor_iterations, tol=self.tol)

    def forget(self):
        """Drop the lagged factor: the next solve refactors (after the state was set anew)."""
        self._lu = None

    def solve_many(self, rhs_list, x0=None, fresh=None):
        """Solutions of A x = b for each host vector b and the CG iterations they took. With more
        than one right-hand side (`fresh` None) or `fresh=True`, one fresh factorisation solves
        them all directly (0 iterations): cheaper than m lagged CG solves."""
        integ = self.integrator
        A = integ.step_matrix()
        fresh = len(rhs_list) > 1 if fresh is None else fresh
        if fresh or self._lu is None:
            lu = self.factor(A)
            return list(lu.solve(np.column_stack(rhs_list)).T), 0
        P = spla.LinearOperator(A.shape, matvec=self._lu.solve, dtype=np.float64)
        xs, its = [], 0
        for b in rhs_list:
            if integ.model.batch_dof_offsets is not None:
                x, k, ok = batched_pcg(A.tocsr(), b, self._lu.solve, integ.model.batch_dof_offsets, self.tol,
                                       self.refactor_iterations)
                its += k
                info = 0 if ok else 1
            else:
                count = [0]
                x, info = spla.cg(A, b, rtol=self.tol, atol=0.0, maxiter=self.refactor_iterations, M=P,
                                  callback=lambda _: count.__setitem__(0, count[0] + 1))
                its += count[0]
            if info != 0:  # the lagged factor is too old: refactor, solve exactly
                x = self.factor(A).solve(b)
            xs.append(x)
        return xs, its


def _pcg(A, b, apply_P, tol, max_iterations):
    """Preconditioned CG from zero to ||r|| <= tol ||b|| (scipy's test): (x, iterations, converged)."""
    x = np.zeros_like(b)
    limit = (tol * tol) * float(b @ b)
    if limit == 0.0:
        return x, 0, True
    r = b.copy()
    z = apply_P(r)
    p = z.copy()
    rz = float(r @ z)
    for k in range(1, max_iterations + 1):
        Ap = A @ p
        alpha = rz / float(p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        if float(r @ r) <= limit:
            return x, k, True
        z = apply_P(r)
        rz_new = float(r @ z)
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x, max_iterations, False


class _FactorSolver(_HostSolver):
    """The solvers on a StepFactor (warpsoft.solvers.factorizations): the step matrix's pattern
    analysed once, the numeric factorisation repeated."""

    backend = "auto"

    def _setup(self):
        self._check_cpu()
        self.factorizations = 0
        self.step_factor = StepFactor(self.integrator.model, self.backend)

    def refactor(self):
        """Factor the step matrix as last assembled (counted in `factorizations`)."""
        self.step_factor.refactor(self.integrator.A.values)
        self.factorizations += 1

    def _warp_vectors(self):
        """(rhs, dv) as float64 Warp arrays: the integrator's own in a float64 model, else copies
        (dv copied back by `_warp_done`)."""
        integ = self.integrator
        if integ.model.np_dtype == np.float64:
            return integ.rhs, integ.dv
        if getattr(self, "_rhs64", None) is None:
            self._rhs64 = wp.zeros(integ.model.num_nodes, dtype=wp.vec3d, device=integ.model.device)
            self._dv64 = wp.zeros_like(self._rhs64)
        self._rhs64.assign(integ.rhs.numpy().astype(np.float64))
        return self._rhs64, self._dv64

    def _warp_done(self, dv):
        integ = self.integrator
        if dv is not integ.dv:
            integ.dv.assign(dv.numpy().astype(integ.model.np_dtype))


class Cholesky(_FactorSolver):
    """A fresh numeric factorisation of every step's matrix on the pattern analysed once (the
    block Cholesky in Warp kernels, or another backend of warpsoft.solvers.factorizations):
    exact, no tolerance, like Direct.

    Args:
        backend: "auto" = "warp" (the block Cholesky in Warp kernels), "qdldl", "cholespy" or
            "superlu" (warpsoft.solvers.factorizations; a library that does not import falls back to
            "superlu" with a warning).
    """

    name = "cholesky"

    def __init__(self, backend="auto"):
        if backend not in FACTOR_BACKENDS:
            raise ModelError(f"Cholesky: backend must be one of {FACTOR_BACKENDS}; got {backend!r}")
        self.backend = backend

    def options(self):
        return dict(backend=self.backend)

    def solve(self, device_side=False, b=None, x=None):
        if self.step_factor.block is None or device_side or b is not None or x is not None:
            return super().solve(device_side, b, x)
        self.refactor()
        rhs, dv = self._warp_vectors()
        self.step_factor.block.solve_into(rhs, dv)
        self._warp_done(dv)
        return 0

    def solve_many(self, rhs_list, x0=None):
        self.refactor()
        xs = self.step_factor.solve(np.column_stack(rhs_list))
        return list(xs.T), 0


#: Newton steps of the nodal rotations' polar factor in LaggedCholesky's preconditioner
POLAR_NEWTON_STEPS = 4

#: LaggedCholesky(refresh="auto") refreshing every step lets CG measure a lag-one solve again after this many
PROBE_REFRESHES = 8

#: the refresh policies of LaggedCholesky besides an iteration threshold
REFRESH_POLICIES = ("auto", "never")

#: the time of a numeric factorisation's multiply-add over a CG iteration's, for the backends that
#: show their factor's operation counts; measured on the 709-node and a 1628-node trunk (the warp
#: backend: 0.86 and 0.56; qdldl: 0.58)
FACTOR_RATE = {"warp": 0.7, "qdldl": 0.6}


class LaggedCholesky(_FactorSolver):
    """CG preconditioned by an earlier step's sparse factor, rotated to the current step (the CPU
    default).

    The step matrix changes mostly by the rotation of its elements, so the factor F of the step
    matrix A_s of step s is turned to step t by the nodal rotations R (warpsoft.solvers.
    preconditioners.NodalRotations): z = Q F^{-1} Q^T r with Q the block diagonal of R_t,i
    R_s,i^T. A refresh factors the current matrix and solves with it exactly (0 iterations).

    Args:
        refresh: when to refactor. "auto" (default): when the last solve's CG iterations exceed
            the mean cost per step since the last refresh, the refresh counted as `refactor_cost`
            iterations (the renewal rule: a cycle is ended where its next step would cost more
            than its average); every step where a solve right after a refresh took more
            iterations than a refresh costs (small meshes: then it is `Cholesky`, re-measured
            every PROBE_REFRESHES steps). An integer K: when the last solve took more than K
            iterations. "never": only where CG fails to converge in `max_iterations`.
        refactor_cost: a numeric factorisation's cost in CG iterations (None: from the operation
            counts of the factor and the backend's FACTOR_RATE, or 10 where the backend does not
            show its factor).
        rotate: turn the factor by the nodal rotations (False: the plain lagged factor).
        backend: the factorisation (warpsoft.solvers.factorizations: "auto" = "warp", "qdldl",
            "cholespy", "superlu").
        tol: relative residual tolerance of the CG solve (default 1e-8 in float64, 1e-5 in float32).
        max_iterations: a CG solve that has not converged after this many iterations is
            abandoned: refactor, solve exactly.
    """

    name = "lagged-cholesky"
    default_tol = ITERATIVE_TOL

    def __init__(self, refresh="auto", refactor_cost=None, rotate=True, backend="auto", tol=None, max_iterations=100):
        if not (refresh in REFRESH_POLICIES or (isinstance(refresh, (int, np.integer)) and not isinstance(refresh, bool)
                                                and refresh >= 1)):
            raise ModelError(f"LaggedCholesky: refresh must be one of {REFRESH_POLICIES} or an iteration count >= 1; "
                             f"got {refresh!r}")
        if refactor_cost is not None and not (np.isfinite(refactor_cost) and refactor_cost > 0):
            raise ModelError(f"LaggedCholesky: refactor_cost must be a positive number of CG iterations; got "
                             f"{refactor_cost!r}")
        if backend not in FACTOR_BACKENDS:
            raise ModelError(f"LaggedCholesky: backend must be one of {FACTOR_BACKENDS}; got {backend!r}")
        _check_tol(tol, max_iterations)
        self.refresh = refresh if isinstance(refresh, str) else int(refresh)
        self.refactor_cost = None if refactor_cost is None else float(refactor_cost)
        self.rotate, self.backend, self.tol, self.max_iterations = bool(rotate), backend, tol, int(max_iterations)

    def options(self):
        return dict(refresh=self.refresh, refactor_cost=self.refactor_cost, rotate=self.rotate, backend=self.backend,
                    tol=self.tol, max_iterations=self.max_iterations)

    def _setup(self):
        super()._setup()
        integ = self.integrator
        m = integ.model
        # the preconditioner's rotations need not be exact: a few Newton steps of the polar factor, no SVD
        self.rotations = NodalRotations(integ, newton=POLAR_NEWTON_STEPS) if self.rotate else None
        self._R_factor = None  # the nodal rotations at the factored step (host, float64)
        self._cost = self.refactor_cost
        self._cycle_steps = 0  # solves since the last refresh
        self._cycle_iterations = 0  # their CG iterations
        self._last = None  # CG iterations per right-hand side of the last solve (None: refreshed)
        self._first = None  # CG iterations of the last solve right after a refresh (lag one)
        self._streak = 0  # refreshes in a row
        self._stale = False  # forget() was called: refactor at the next solve
        # the whole CG in one Warp launch (the warp backend, one robot)
        self._fast = self.step_factor.block is not None and m.batch_dof_offsets is None
        if self.step_factor.block is not None:
            N, dev = m.num_nodes, m.device
            self._work = [wp.zeros(N, dtype=wp.vec3d, device=dev) for _ in range(4)]
            self._result = wp.zeros(2, dtype=wp.int32, device=dev)
            self._Rs = wp.zeros(N, dtype=wp.mat33d, device=dev)
            self._R64 = None if m.np_dtype == np.float64 else wp.zeros(N, dtype=wp.mat33d, device=dev)

    def forget(self):
        """Drop the lagged factor and the refresh rule's counts: the next solve refactors, as the
        first one did (after the state was set anew)."""
        self._stale = True
        self._cycle_steps = self._cycle_iterations = 0
        self._last = self._first = None
        self._streak = 0

    def _estimate_cost(self):
        """refactor_cost=None: the factorisation's multiply-adds over a CG iteration's, at the
        backend's FACTOR_RATE."""
        counts = self.step_factor.operation_counts()
        if counts is None:
            return 10.0
        flops, nnz_l = counts
        m = self.integrator.model
        iteration = 2.0 * nnz_l + 9.0 * int(m.offsets_np[-1]) + 30.0 * 3 * m.num_nodes
        return max(1.0, FACTOR_RATE[self.step_factor.backend] * flops / iteration)

    def _due(self, solves):
        """Whether to refresh before `solves` solves of the current matrix (see `refresh`)."""
        if self._stale or not self.step_factor.ready:
            return True
        last = self._last
        if self.refresh == "never":
            return False
        if self.refresh != "auto":
            return last is not None and last > self.refresh
        if last is None:  # right after a refresh: expect the iterations of the last lag-one solve
            if self._first is None or (solves == 1 and self._streak >= PROBE_REFRESHES):
                return False  # let CG measure them (again; one right-hand side is a cheap probe)
            expected = self._first
        else:
            expected = last
        if solves > 1:  # m CG solves at about `expected` iterations each, or one factorisation and m exact solves
            return solves * expected > self._cost + 0.5 * solves
        if last is None:  # a cycle of one step (a refresh) against one of two (a refresh and a lag-one solve)
            return expected > self._cost
        return last > (self._cost + self._cycle_iterations) / (self._cycle_steps + 1)

    def _rotations_now(self):
        """The current nodal rotations as a float64 Warp array (None unrotated)."""
        if self.rotations is None:
            return None
        if self._R64 is None:
            return self.rotations.R
        self._R64.assign(self.rotations.R.numpy().astype(np.float64))
        return self._R64

    def _fresh(self):
        self._streak = self._streak + 1 if self._last is None and self.step_factor.ready and not self._stale else 0
        self._stale = False
        self.refactor()
        if self._cost is None:
            self._cost = self._estimate_cost()
        if self.rotations is not None:
            self._R_factor = self.rotations.R.numpy().astype(np.float64)
            if self.step_factor.block is not None:
                self._Rs.assign(self._R_factor)
        self._cycle_steps = self._cycle_iterations = 0
        self._last = None

    def _record(self, iterations, solves):
        if self._cycle_steps == 0:
            self._first = iterations / solves
        self._cycle_steps += 1
        self._cycle_iterations += iterations
        self._last = iterations / solves

    def solve(self, device_side=False, b=None, x=None):
        if not self._fast or device_side or b is not None or x is not None:
            return super().solve(device_side, b, x)
        integ = self.integrator
        if self.rotations is not None:
            self.rotations.update()
        block = self.step_factor.block
        rhs, dv = self._warp_vectors()
        its = 0
        if not self._due(1):
            R = self._rotations_now()
            block.pcg(self.step_factor.values64(integ.A.values), integ.A.offsets, integ.A.columns, rhs, dv, self._work,
                      R, self._Rs if R is not None else None, self.tol, self.max_iterations, self._result)
            its, ok = (int(v) for v in self._result.numpy())
            if ok:
                self._record(its, 1)
                self._warp_done(dv)
                return its
        self._fresh()  # due, or the factor too old for this matrix: refresh, solve exactly
        block.solve_into(rhs, dv)
        self._warp_done(dv)
        return its

    def _preconditioner(self):
        """z = Q F^{-1} Q^T r (Q = R_t R_s^T per node), or F^{-1} r unrotated, on host vectors."""
        solve = self.step_factor.solve
        if self.rotations is None:
            return solve
        R = self.rotations.R.numpy().astype(np.float64)
        Q = np.matmul(R, self._R_factor.transpose(0, 2, 1))
        N = Q.shape[0]
        idx, ptr = np.arange(N, dtype=np.int32), np.arange(N + 1, dtype=np.int32)
        Qb = sp.bsr_matrix((Q, idx, ptr), shape=(3 * N, 3 * N))
        QTb = sp.bsr_matrix((np.ascontiguousarray(Q.transpose(0, 2, 1)), idx, ptr), shape=(3 * N, 3 * N))
        return lambda r: Qb @ solve(QTb @ r)

    def solve_many(self, rhs_list, x0=None):
        """Solutions of A x = b for each host vector b and the CG iterations they took."""
        integ = self.integrator
        if self.rotations is not None:
            self.rotations.update()
        if self._due(len(rhs_list)):
            self._fresh()
            return list(self.step_factor.solve(np.column_stack(rhs_list)).T), 0
        A = integ.step_matrix()
        P = self._preconditioner()
        xs, its = [], 0
        offsets = integ.model.batch_dof_offsets
        for b in rhs_list:
            if offsets is not None:
                x, k, ok = batched_pcg(A.tocsr(), b, P, offsets, self.tol, self.max_iterations)
            else:
                x, k, ok = _pcg(A, b, P, self.tol, self.max_iterations)
            its += k
            if not ok:  # the factor is too old for this matrix: refresh, solve exactly
                self._fresh()
                return list(self.step_factor.solve(np.column_stack(rhs_list)).T), its
            xs.append(x)
        self._record(its, len(rhs_list))
        return xs, its


class ScipyCG(_HostSolver):
    """scipy's CG with a block-Jacobi preconditioner (the 3x3 diagonal blocks).

    Args:
        tol: relative residual tolerance (default 1e-8 in float64, 1e-5 in float32).
        max_iterations: iteration cap of one solve.
        guess: where each solve starts (warpsoft.solvers.initial_guess; "auto": the projection in
            float64, the linear extrapolation in float32).
    """

    name = "scipy-cg"
    default_tol = ITERATIVE_TOL

    def __init__(self, tol=None, max_iterations=20000, guess="auto"):
        _check_tol(tol, max_iterations)
        self.tol, self.max_iterations, self.guess = tol, int(max_iterations), as_guess(guess)

    def options(self):
        return dict(tol=self.tol, max_iterations=self.max_iterations, guess=self.guess)

    def solve_many(self, rhs_list, x0=None):
        integ = self.integrator
        A = integ.step_matrix()
        inv = np.linalg.inv(A.data[integ.model.diagonal_blocks_np])
        P = spla.LinearOperator(A.shape, matvec=lambda v: np.einsum("nij,nj->ni", inv, v.reshape(-1, 3)).ravel(),
                                dtype=np.float64)
        count = [0]

        def cb(_):
            count[0] += 1

        xs = []
        for b in rhs_list:
            if not np.any(b):
                xs.append(np.zeros_like(b))
                continue
            x, info = spla.cg(A, b, x0=x0 if len(rhs_list) == 1 else None, rtol=self.tol, atol=0.0,
                              maxiter=self.max_iterations, M=P, callback=cb)
            if info != 0:
                integ.record_unconverged(count[0], np.linalg.norm(A @ x - b) / np.linalg.norm(b), self.tol)
            xs.append(x)
        return xs, count[0]


class _DeviceCG(_Solver):
    """Options shared by the device CG solvers."""

    on_device = True
    default_tol = ITERATIVE_TOL

    def __init__(self, preconditioner="auto", tol=None, max_iterations=20000, guess="auto"):
        _check_tol(tol, max_iterations)
        self.preconditioner = as_preconditioner(preconditioner)
        self.tol, self.max_iterations, self.guess = tol, int(max_iterations), as_guess(guess)

    def options(self):
        return dict(preconditioner=self.preconditioner, tol=self.tol, max_iterations=self.max_iterations,
                    guess=self.guess)

    def _setup(self):
        self.spec = self.preconditioner  # the options; `preconditioner` becomes the bound one in prepare
        self.preconditioner = None
        self._reset()

    def prepare(self, h):
        """Build the preconditioner for steps of h [s] (from the rest-shape matrix; synchronises),
        a no-op once done for this h."""
        p = self.preconditioner
        if p is not None and getattr(p, "h", h) == h:
            return
        self.preconditioner = None  # not refreshed by the rest-shape assembly the new one makes
        self.preconditioner = self.spec.build(self.integrator, h)
        self._reset()

    def _reset(self):
        pass

    def _ready(self):
        if self.preconditioner is None:
            raise ModelError(f"ImplicitEuler.prepare(h) must run before a {self.name} solve")


class WarpCG(_DeviceCG):
    """warp.optim.linear's preconditioned CG on the Warp device.

    Args:
        preconditioner: "auto" (AutoPreconditioner: the rotated rest inverse up to 12000 DOFs
            per robot, block Jacobi above), "block-jacobi", "rotated-rest-inverse" or a
            preconditioner object (warpsoft.solvers.preconditioners).
        tol: relative residual tolerance, per robot of a batch (default 1e-8 in float64, 1e-5 in
            float32).
        max_iterations: iteration cap of one solve.
        guess: where each solve starts (warpsoft.solvers.initial_guess).
    """

    name = "warp-cg"

    def _reset(self):
        self._cg = {}  # check_every -> warp.optim.linear.CG functor
        self._batched_op = None

    def _functor(self, check_every):
        """The CG solver state of warp.optim.linear, allocated once per check_every."""
        cg = self._cg.get(check_every)
        if cg is None:
            import warp.optim.linear as wla

            integ = self.integrator
            cg = self._cg[check_every] = wla.cg(
                self._operator(), integ.rhs, integ.dv, tol=self.tol, atol=0.0, maxiter=self.max_iterations,
                M=self.preconditioner.operator, check_every=check_every, run=False)
        return cg

    def _operator(self):
        """The step matrix for warp.optim.linear: the BSR itself, or, for a batch of robots, an
        operator with per-robot CG scalars (batch_offsets) so the robots do not couple."""
        integ = self.integrator
        m = integ.model
        if m.batch_dof_offsets is None:
            return integ.A
        if self._batched_op is None:
            import warp.optim.linear as wla

            A = integ.A

            def matvec(x, y, z, alpha, beta):
                if z.ptr != y.ptr:
                    wp.copy(z, y)
                wsp.bsr_mv(A, x, z, alpha=alpha, beta=beta)

            offs = m.batch_dof_offsets
            self._batched_op = wla.LinearOperator(
                (3 * m.num_nodes, 3 * m.num_nodes), m.scalar, m.device, matvec,
                batch_offsets=wp.array(offs.astype(np.int32), dtype=wp.int32, device=m.device),
                max_batch_length=int(np.diff(offs).max()))
        return self._batched_op

    def solve(self, device_side=False, b=None, x=None):
        self._ready()
        integ = self.integrator
        if device_side:
            its, r_sq, atol_sq = self._functor(0)(b=b, x=x)
            wp.launch(count_solve, atol_sq.shape[0], device=integ.model.device,
                      inputs=[its, r_sq, atol_sq, integ.device_counts])
            return 0
        its, res, tol = self._functor(10)()
        if float(res) > float(tol):
            integ.record_unconverged(int(its), float(res) / max(float(tol), 1e-300) * self.tol, self.tol)
        return int(its)


class FusedCG(_DeviceCG):
    """Preconditioned CG in three kernel launches per iteration (warpsoft.solvers.fused_cg), the
    CUDA default.

    Args:
        preconditioner, tol, max_iterations, guess: as WarpCG's.
        unroll: CG iterations per test of the device loop's condition (2: the fastest of 1, 2, 4
            for the 1577-node trunk on an H100, BENCHMARKS.md).
        matvec: the matrix product, "rows" (a thread per node) or "blocks" (a thread per nonzero
            3x3 block: for meshes too small to fill the GPU).
        block_dim: CUDA threads per block of the per-node kernels.
    """

    name = "fused-cg"
    matvecs = ("rows", "blocks")

    def __init__(self, preconditioner="auto", tol=None, max_iterations=20000, guess="auto", unroll=2, matvec="rows",
                 block_dim=256):
        super().__init__(preconditioner, tol, max_iterations, guess)
        if matvec not in self.matvecs:
            raise ModelError(f"FusedCG: matvec must be one of {self.matvecs}; got {matvec!r}")
        if int(unroll) < 1:
            raise ModelError(f"FusedCG: unroll must be >= 1 iterations per test; got {unroll}")
        self.unroll, self.matvec, self.block_dim = int(unroll), matvec, int(block_dim)

    def options(self):
        return dict(super().options(), unroll=self.unroll, matvec=self.matvec)

    def _reset(self):
        self._loop = None

    def solve(self, device_side=False, b=None, x=None):
        self._ready()
        integ = self.integrator
        if self._loop is None:
            from warpsoft.solvers.fused_cg import FusedCGLoop

            self._loop = FusedCGLoop(integ, self.tol, self.max_iterations, unroll=self.unroll, matvec=self.matvec,
                                     block_dim=self.block_dim)
        b = integ.rhs if b is None else b
        x = integ.dv if x is None else x
        if device_side:
            self._loop.solve(b, x, counts=integ.device_counts)
            return 0
        its, unconverged, rel = self._loop.solve(b, x)
        if unconverged:
            integ.record_unconverged(its, rel, self.tol)
        return its


#: the string shortcuts of the linear solvers
LINEAR_SOLVERS = {"lagged-cholesky": LaggedCholesky, "cholesky": Cholesky, "scipy-lagged-lu": LaggedLU,
                  "scipy-direct": Direct, "scipy-cg": ScipyCG, "warp-cg": WarpCG, "fused-cg": FusedCG}


def make(name="auto", device=None, **options) -> LinearSolver:
    """The linear solver `name` (a key of LINEAR_SOLVERS, or "auto": LaggedCholesky on the cpu
    device, FusedCG on CUDA) with `options` for its class, e.g. make("warp-cg", tol=1e-10). Direct
    and Cholesky are exact: a `tol` given to them is ignored."""
    if name == "auto":
        cuda = device is not None and not wp.get_device(device).is_cpu
        name = "fused-cg" if cuda else "lagged-cholesky"
    if name not in LINEAR_SOLVERS:
        raise ModelError(f"linear_solver must be 'auto', one of {tuple(LINEAR_SOLVERS)} or a linear-solver object "
                         f"(warpsoft.solvers: LaggedCholesky(), Cholesky(), LaggedLU(), Direct(), ScipyCG(), WarpCG(), "
                         f"FusedCG()); got {name!r}")
    cls = LINEAR_SOLVERS[name]
    if cls in (Direct, Cholesky):  # exact: a tolerance (as for the solvers they stand in for in a comparison) is moot
        options.pop("tol", None)
    unknown = sorted(set(options) - set(inspect.signature(cls).parameters))
    if unknown:
        raise ModelError(f"{cls.__name__} takes {tuple(inspect.signature(cls).parameters)}; got {unknown}")
    return cls(**options)


def as_linear_solver(spec, device) -> LinearSolver:
    """A linear-solver object from `spec`: an object (returned as is) or a name for `make`."""
    if isinstance(spec, str):
        return make(spec, device)
    if not callable(getattr(spec, "bind", None)):
        raise ModelError(f"linear_solver must be a name or a linear-solver object (the LinearSolver protocol of "
                         f"warpsoft.solvers.linear_solvers); got {type(spec).__name__}")
    return spec


def batched_pcg(A, b, apply_P, dof_offsets, tol, max_iterations, x0=None):
    """CG with per-robot scalars and convergence (a batch's robots stay independent): the dot
    products are taken per block of `dof_offsets`; a converged block stops. Returns (x,
    iterations, converged)."""
    offs = dof_offsets
    starts = offs[:-1]
    seg = lambda v: np.add.reduceat(v, starts)
    rep = lambda s: np.repeat(s, np.diff(offs))
    x = np.zeros_like(b) if x0 is None else x0.copy()
    r = b - A @ x
    bnorm = np.sqrt(seg(b * b))
    active = np.sqrt(seg(r * r)) > tol * bnorm
    z = apply_P(r)
    p = z.copy()
    rz = seg(r * z)
    its = 0
    while active.any() and its < max_iterations:
        its += 1
        Ap = A @ p
        pAp = seg(p * Ap)
        alpha = np.where(active, rz / np.where(pAp != 0, pAp, 1.0), 0.0)
        x += rep(alpha) * p
        r -= rep(alpha) * Ap
        active &= np.sqrt(seg(r * r)) > tol * bnorm
        z = apply_P(r)
        rz_new = seg(r * z)
        beta = np.where(active, rz_new / np.where(rz != 0, rz, 1.0), 0.0)
        p = np.where(rep(active), z + rep(beta) * p, p)
        rz = rz_new
    return x, its, not active.any()
