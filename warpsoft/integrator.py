"""Implicit (backward) Euler, as SOFA's EulerImplicitSolver (paper section II-A).

With h the time step, M the mass, K the corotated stiffness R K_e R^T at the
linearisation point y and D = a M + b K (Rayleigh), one step solves

    (M + h D + h^2 K) dv = h (f(y, v_k) - K (q_n + h v_k - y)) - M (v_k - v_n)
    v_{k+1} = v_k + dv,   y_{k+1} = q_{n+1} = q_n + h v_{k+1}

f = elastic + gravity + cable forces - D v. The first iteration (y = q_n,
v_k = v_n) is SOFA's single linearised solve, the right-hand side becoming
h (f_n - h K v_n); further iterations (`newton_iterations` > 1) are Newton
corrections of the backward-Euler residual with the same SPD matrix, refreshed
at each iterate. Fixed DOFs are projected (identity rows, zero right-hand side).

Linear solvers (the BSR matrix assembled by Warp is handed to scipy zero-copy
on the CPU):
- "scipy-lagged-lu" (the CPU default): CG preconditioned by the sparse LU of
  an earlier step's matrix, refactored when CG needs more than
  `refactor_iterations` iterations. The matrix changes only through the
  element rotations, so the lagged factor is an excellent preconditioner and
  the step pays a factorisation only now and then; the result is converged to
  `tol` like any CG solve.
- "scipy-direct": a fresh sparse LU every solve (exact).
- "scipy-cg": CG with a block-Jacobi preconditioner.
- "warp-cg": warp.optim.linear CG, preconditioned by the
  rotated rest-shape inverse or block Jacobi (warpsoft.preconditioner); the
  whole step stays on the device. With `device_side=True` a step makes no host
  synchronisation at all (CG stops on a device-side test, iterations and
  unconverged solves are counted on the device), so it can be captured in a
  CUDA graph (Simulator(graph=...)).
- "fused-cg" (the CUDA default): the same preconditioned CG in three kernel launches per iteration
  (warpsoft.fused_cg: Chronopoulos-Gear recurrences, the preconditioner's
  rotations folded into the vector kernels); device-side and capturable as warp-cg.
Soft robots make M + h D + h^2 K stiffness-dominated (the SoftRobots trunk at
h = 0.01 s needs about 1700 block-Jacobi CG iterations at a relative tolerance
of 1e-8), which is why the CPU default leans on a factorisation and the GPU
one on a rotation-corrected dense inverse.

Linear state feedback u = u0 + G_v v + G_q (q - q_eq) can be treated inside the
implicit solve (`feedback=`): with u(v) linear in v_{k+1}, the system becomes
(A - h H^T G) dv = rhs, G = G_v + h G_q (m x 3N, rank m), solved exactly by the
Woodbury identity with m extra solves of A.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import warp as wp
import warp.sparse as wsp

from kernels.precond import count_solve

from .errors import ModelError
from .preconditioner import PRECONDITIONERS, make_preconditioner

log = logging.getLogger("warpsoft")

LINEAR_SOLVERS = ("auto", "scipy-lagged-lu", "scipy-direct", "scipy-cg", "warp-cg", "fused-cg")
# initial guess -> solutions it extrapolates from (kernels/fem.py extrapolate_guess; 0: none, from zero)
INITIAL_GUESSES = {"zero": 0, "previous": 1, "linear": 2, "quadratic": 3}
PROJECTION = "projection"  # warpsoft.guess.ProjectionGuess: the Galerkin projection on the last solutions
GUESSLESS_SOLVERS = ("scipy-direct", "scipy-lagged-lu")  # overwrite dv without reading it: no guess to make
ASSEMBLIES = ("atomic", "gather")  # how ImplicitEuler.assemble sums the step matrix's blocks
DEVICE_SOLVERS = ("warp-cg", "fused-cg")  # the solvers whose step stays on the Warp device (capturable)


class ImplicitEuler:
    """Backward-Euler solver of one `Model` (Newton's `Solver.step` shape).

    Args:
        model: the device-side Model.
        newton_iterations: 1 = one linearised solve per step (SOFA); more =
            Newton iterations on the backward-Euler residual.
        linear_solver: one of LINEAR_SOLVERS ("auto": scipy-lagged-lu on cpu, fused-cg on cuda).
        refactor_iterations: with "scipy-lagged-lu", refactor when CG needs more.
        tol: relative residual tolerance of the iterative solve (default 1e-8
            in float64, 1e-5 in float32).
        max_iterations: iteration cap of the iterative solve.
        max_speed: a node faster than this [m/s] (or NaN) means the step ran away.
        preconditioner: of "warp-cg" and "fused-cg", one of warpsoft.preconditioner.PRECONDITIONERS
            ("auto": the rotated rest-shape inverse up to `dense_max_dofs` DOFs per robot,
            block Jacobi above).
        preconditioner_storage: "float32" (default) or "float64" storage of the dense inverse.
        dense_max_dofs: the largest robot (in DOFs) "auto" gives the dense preconditioner.
        preconditioner_product: the dense preconditioner's product, one of
            warpsoft.preconditioner.DENSE_PRODUCTS ("auto", "gemv", "packed": half the bytes,
            "gemm": a tiled matrix-matrix product over the robots of a batch, "hodlr": the same
            over the inverse's hierarchically compressed form, "blas": the matrix-matrix product
            by a library GEMM, cuBLAS on CUDA, numpy's on the CPU (warpsoft.blas); see
            warpsoft.preconditioner.RotatedRestInverse).
        cg_unroll: of "fused-cg", CG iterations per test of its device loop's condition
            (warpsoft.fused_cg.FusedCG; 2: the fastest of 1, 2, 4 for the 1577-node trunk on an H100).
        coarse_modes: the coarse space of preconditioner="rotated-two-level"
            (warpsoft.preconditioner.RotatedTwoLevel).
        cg_matvec, cg_block_dim: of "fused-cg", its matrix product ("rows": a thread per node,
            "blocks": a thread per nonzero block, "upper": a thread per block on or above the
            diagonal, adding its transpose too: warpsoft.fused_cg.FusedCG) and its threads per
            block on CUDA.
        initial_guess: where each step's iterative solve starts (the direct and lagged-LU solves
            take none): "zero", "previous" (the last step's solution), "linear" or "quadratic"
            (the polynomial through the last two or three steps' solutions, extrapolated one
            step), "projection" (the combination of the last `guess_history` solutions nearest
            the new one in the step matrix's norm: warpsoft.guess), or "auto" (default:
            projection in float64, about half the CG iterations of the quadratic on the trunks
            under smooth pulls and about 12 % fewer under jumps; linear in float32, where the
            projection saves 11-14 % under changing pulls but costs 1-4 % more under constant
            ones: BENCHMARKS.md). The solution is the same to the solve's tolerance.
        guess_history: the solutions "projection" keeps (1 to 16).
        assembly: how the step matrix's 3x3 blocks are summed each step: "atomic" (default:
            each tet adds its 16 blocks by atomics in the force kernel) or "gather" (one thread per
            nonzero block sums the tets that touch it, no atomics: kernels/fem.py gather_blocks;
            the same matrix to rounding, for large batches whose 16 atomics per tet are most of the
            assembly's time on a GPU: 8.2 ms of a 1024-robot step on an H100, BENCHMARKS.md).
        preconditioner_options: further keyword arguments of the preconditioner's class
            (warpsoft.preconditioner; e.g. {"tile": (128, 64, 32), "block_dim": 256} for
            RotatedRestInverse's gemm product, {"packed_block": 64} for its packed one). With
            preconditioner="auto" they go to the rotated rest inverse only.
    """

    def __init__(self, model, *, newton_iterations=1, linear_solver="auto", tol=None, max_iterations=20000,
                 max_speed=1.0e3, refactor_iterations=20, preconditioner="auto", preconditioner_storage="float32",
                 dense_max_dofs=12000, preconditioner_product="auto", cg_unroll=2, cg_matvec="rows",
                 cg_block_dim=256, coarse_modes=64, preconditioner_options=None, initial_guess="auto",
                 guess_history=8, assembly="atomic"):
        if preconditioner not in PRECONDITIONERS:
            raise ModelError(f"preconditioner must be one of {PRECONDITIONERS}; got {preconditioner!r}")
        if linear_solver not in LINEAR_SOLVERS:
            raise ModelError(f"linear_solver must be one of {LINEAR_SOLVERS}; got {linear_solver!r}")
        if linear_solver == "auto":
            linear_solver = "scipy-lagged-lu" if model.device.is_cpu else "fused-cg"
        if linear_solver.startswith("scipy") and not model.device.is_cpu:
            raise ModelError(f"linear_solver={linear_solver!r} needs the cpu device; use 'warp-cg' on {model.device}")
        if initial_guess == "auto":
            initial_guess = PROJECTION if model.dtype == "float64" else "linear"
        if initial_guess not in INITIAL_GUESSES and initial_guess != PROJECTION:
            raise ModelError(f"initial_guess must be 'auto', {PROJECTION!r} or one of {tuple(INITIAL_GUESSES)}; "
                             f"got {initial_guess!r}")
        if assembly not in ASSEMBLIES:
            raise ModelError(f"assembly must be one of {ASSEMBLIES}; got {assembly!r}")
        if int(newton_iterations) < 1:
            raise ModelError(f"newton_iterations must be >= 1; got {newton_iterations}")
        self.model = model
        self.newton_iterations = int(newton_iterations)
        self.linear_solver = linear_solver
        self.tol = float(tol) if tol is not None else (1e-8 if model.dtype == "float64" else 1e-5)
        self.max_iterations = int(max_iterations)
        self.max_speed = float(max_speed)
        m, dev, N = model, model.device, model.num_nodes
        z = lambda: wp.zeros(N, dtype=m.vec3, device=dev)
        self.f_el, self.Kw, self.f_c, self.Mv, self.Mv_n = z(), z(), z(), z(), z()
        self.w, self.rhs, self.dv, self.y, self.v_k = z(), z(), z(), z(), z()
        self.rot = wp.zeros(m.num_tets, dtype=m.mat33, device=dev)
        self.assembly = assembly
        if assembly == "gather":  # the (tet, local pair) of each nonzero block, blocks in order
            bi = m.block_index.numpy().ravel()  # entry 16 e + 4 j + k: block of (tets[e, j], tets[e, k])
            order = np.argsort(bi, kind="stable").astype(np.int32)
            offsets = np.concatenate([[0], np.cumsum(np.bincount(bi, minlength=m.nnzb))]).astype(np.int32)
            self.contrib = wp.array(order, dtype=wp.int32, device=dev)
            self.contrib_offsets = wp.array(offsets, dtype=wp.int32, device=dev)
        self.energy = wp.zeros(m.num_tets, dtype=m.scalar, device=dev)
        self.lengths = wp.zeros(max(m.num_cables, 1), dtype=m.scalar, device=dev)
        self.flag = wp.array([np.iinfo(np.int32).max], dtype=wp.int32, device=dev)
        # on the device: steps since reset_counter, solutions since reset_history (kernels/fem.py advance_step)
        self.step_counter = wp.zeros(2, dtype=wp.int32, device=dev)
        self.initial_guess = initial_guess
        self.dv_1, self.dv_2 = z(), z()  # the solutions of the two steps before the last (initial_guess)
        self.guess = None
        if initial_guess == PROJECTION and linear_solver not in GUESSLESS_SOLVERS:
            from .guess import ProjectionGuess

            self.guess = ProjectionGuess(self, history=guess_history, block_dim=cg_block_dim)
        # iterations and unconverged solves of device-side solves (read only when asked)
        self.device_counts = wp.zeros(2, dtype=wp.int64, device=dev)
        self.preconditioner_name = preconditioner
        self.preconditioner_storage = preconditioner_storage
        self.dense_max_dofs = int(dense_max_dofs)
        self.coarse_modes = int(coarse_modes)
        self.preconditioner_product = preconditioner_product
        self.preconditioner_options = dict(preconditioner_options or {})
        self.preconditioner = None  # built by prepare(h) for warp-cg
        self._cg = {}  # check_every -> warp.optim.linear.CG functor
        self._fused = None  # the FusedCG of "fused-cg", built with the preconditioner
        self.cg_unroll = int(cg_unroll)
        self.cg_matvec = cg_matvec
        self.cg_block_dim = int(cg_block_dim)
        self.consistent_mass = bool(np.any(m.M.values.numpy().reshape(-1, 9)[m.block_row.numpy() != m.block_col.numpy()]))
        self.last_iterations = 0
        self._host_iterations = 0
        self._host_unconverged = 0
        self.refactor_iterations = int(refactor_iterations)
        self._lu = None
        self.factorizations = 0

    @property
    def on_device(self) -> bool:
        """Whether the linear solve runs on the Warp device (one of DEVICE_SOLVERS): the step can
        then run without host synchronisation and be captured in a CUDA graph."""
        return self.linear_solver in DEVICE_SOLVERS

    @property
    def total_iterations(self) -> int:
        """Linear-solve iterations so far (reads the device counter: synchronises)."""
        return self._host_iterations + int(self.device_counts.numpy()[0])

    @property
    def unconverged_solves(self) -> int:
        """Iterative solves (per robot of a batch on the device) that hit max_iterations above tol."""
        return self._host_unconverged + int(self.device_counts.numpy()[1])

    def reset_counter(self, step=0):
        """Set the device step counter (the step index check_finite reports)."""
        self.step_counter[0:1].fill_(int(step))

    def reset_history(self):
        """Forget the earlier steps' solutions that initial_guess extrapolates from (after the state
        was set anew): the next two steps start from the last solution, the third from the line
        through the last two, the later ones from the full extrapolation."""
        self.step_counter[1:2].fill_(0)

    def prepare(self, h):
        """Build what a step of h [s] needs before it can run on the device alone (the
        preconditioner of warp-cg and fused-cg, from the rest-shape matrix at this h).
        Synchronises; a no-op once done for this h."""
        if not self.on_device:
            return
        p = self.preconditioner
        if p is not None and getattr(p, "h", h) == h:
            return
        self.preconditioner = None  # not refreshed by the rest-shape assembly the new one makes
        self.preconditioner = make_preconditioner(self.preconditioner_name, self, h,
                                                  dense_max_dofs=self.dense_max_dofs,
                                                  storage=self.preconditioner_storage,
                                                  product=self.preconditioner_product,
                                                  coarse_modes=self.coarse_modes,
                                                  options=self.preconditioner_options)
        self._cg = {}
        self._fused = None

    # ---------------------------------------------------------------- pieces
    def _mass_times(self, v, out):
        m = self.model
        if self.consistent_mass:
            wsp.bsr_mv(m.M, v, out, alpha=1.0, beta=0.0)
        else:
            wp.launch(m.kernels["lumped_mass_times"], m.num_nodes, inputs=[m.mass, v, out], device=m.device)

    def assemble(self, q_n, v_k, y, tensions, h, first):
        """Fill self.model.A and self.rhs for the iterate (y, v_k); `first`: v_k is v_n."""
        m, k, dev = self.model, self.model.kernels, self.model.device
        S = m.scalar
        gather = self.assembly == "gather"
        if not gather:
            wp.launch(k["set_scaled"], m.nnzb, inputs=[m.M.values, S(1.0 + h * m.alpha), m.A.values], device=dev)
        self.f_el.zero_()
        self.Kw.zero_()
        wp.launch(k["damping_work_vector"], m.num_nodes, inputs=[v_k, q_n, y, S(h), S(m.beta), self.w], device=dev)
        wp.launch(k["corotated_forces"], m.num_tets, device=dev, inputs=[
            y, self.w, m.tets, m.Bm, m.vol, m.mu, m.lam, m.polar_iterations, S(h * m.beta + h * h),
            m.block_index, 0 if gather else 1, self.f_el, self.Kw, self.rot, self.energy, m.A.values])
        if gather:  # the blocks from the element rotations just written, mass and fixed nodes included
            wp.launch(k["gather_blocks"], m.nnzb, device=dev, inputs=[
                m.M.values, S(1.0 + h * m.alpha), S(h * m.beta + h * h), self.contrib_offsets, self.contrib,
                m.Bm, m.vol, m.mu, m.lam, self.rot, m.block_row, m.block_col, m.fixed, m.A.values])
        # the elastic kernel scales the blocks it writes by h b + h^2; Kw holds K w unscaled
        self.f_c.zero_()
        self.lengths.zero_()
        if m.num_segments:
            wp.launch(m.cable_kernels["cable_forces"], m.num_segments, device=dev, inputs=[
                y, m.seg_a, m.seg_b, m.seg_cable, m.point_nodes, m.point_weights, m.point_rest,
                tensions, self.f_c, self.lengths])
        self._mass_times(v_k, self.Mv)
        if first:
            wp.copy(self.Mv_n, self.Mv)
        wp.launch(k["step_rhs"], m.num_nodes, device=dev, inputs=[
            self.f_el, m.f_ext, self.f_c, self.Kw, self.Mv, self.Mv_n, m.fixed, S(h), S(m.alpha), self.rhs])
        if not gather:
            wp.launch(k["project_fixed_blocks"], m.nnzb, inputs=[m.block_row, m.block_col, m.fixed, m.A.values],
                      device=dev)
        if self.preconditioner is not None:
            self.preconditioner.update()

    # ---------------------------------------------------------------- solves
    def _scipy_matrix(self, block_rows=None):
        """The step matrix A on the host (scipy BSR, float64); with `block_rows` only its leading
        block_rows x block_rows part (the first robot of a batch: only those blocks are copied)."""
        m = self.model
        N = m.num_nodes if block_rows is None else int(block_rows)
        k = int(m.offsets_np[N])
        vals = m.A.values[:k].numpy().reshape(-1, 3, 3).astype(np.float64, copy=False)
        return sp.bsr_matrix((vals, m.columns_np[:k], m.offsets_np[:N + 1]), shape=(3 * N, 3 * N))

    def _block_jacobi(self, A):
        inv = np.linalg.inv(A.data[self.model.diagonal_blocks_np])

        def apply(x):
            return np.einsum("nij,nj->ni", inv, x.reshape(-1, 3)).ravel()

        return spla.LinearOperator(A.shape, matvec=apply, dtype=np.float64)

    def solve(self, rhs_np_list=None, device_side=False, b=None, x=None):
        """Solve A dv = rhs in place (self.dv); returns the iteration count.

        With `rhs_np_list` (host vectors, cpu solvers only) solves for those
        instead and returns (solutions, iterations). `device_side` (warp-cg):
        no host synchronisation; the iterations go to `device_counts` and 0 is returned;
        `b`, `x` (device arrays like rhs, dv) replace rhs and dv there."""
        m = self.model
        if self.on_device:
            return self._warp_solve(device_side, b, x)
        A = self._scipy_matrix()
        if self.linear_solver in ("scipy-direct", "scipy-lagged-lu"):
            return self._solve_lu(A, rhs_np_list)
        P = self._block_jacobi(A)
        count = [0]

        def cb(_):
            count[0] += 1

        def cg(b, x0):
            if not np.any(b):
                return np.zeros_like(b)
            x, info = spla.cg(A, b, x0=x0, rtol=self.tol, atol=0.0, maxiter=self.max_iterations, M=P, callback=cb)
            if info != 0:
                self._unconverged(count[0], np.linalg.norm(A @ x - b) / np.linalg.norm(b))
            return x

        if rhs_np_list is not None:
            return [cg(r, None) for r in rhs_np_list], count[0]
        x = cg(self.rhs.numpy().ravel().astype(np.float64), self.dv.numpy().ravel().astype(np.float64))
        self.dv.assign(x.reshape(-1, 3).astype(m.np_dtype))
        return count[0]

    def _cg_functor(self, check_every):
        """The CG solver state of warp.optim.linear, allocated once per check_every."""
        cg = self._cg.get(check_every)
        if cg is None:
            import warp.optim.linear as wla

            cg = self._cg[check_every] = wla.cg(
                self._warp_operator(), self.rhs, self.dv, tol=self.tol, atol=0.0, maxiter=self.max_iterations,
                M=self.preconditioner.operator, check_every=check_every, run=False)
        return cg

    def _warp_solve(self, device_side, b=None, x=None):
        if self.preconditioner is None:
            raise ModelError(f"ImplicitEuler.prepare(h) must run before a {self.linear_solver} solve")
        if self.linear_solver == "fused-cg":
            return self._fused_solve(device_side, b, x)
        if device_side:
            its, r_sq, atol_sq = self._cg_functor(0)(b=b, x=x)
            wp.launch(count_solve, atol_sq.shape[0], device=self.model.device,
                      inputs=[its, r_sq, atol_sq, self.device_counts])
            return 0
        its, res, tol = self._cg_functor(10)()
        if float(res) > float(tol):
            self._unconverged(int(its), float(res) / max(float(tol), 1e-300) * self.tol)
        return int(its)

    def _fused_solve(self, device_side, b, x):
        if self._fused is None:
            from .fused_cg import FusedCG

            self._fused = FusedCG(self, self.tol, self.max_iterations, unroll=self.cg_unroll,
                                  matvec=self.cg_matvec, block_dim=self.cg_block_dim)
        b = self.rhs if b is None else b
        x = self.dv if x is None else x
        if device_side:
            self._fused.solve(b, x, counts=self.device_counts)
            return 0
        its, unconverged, rel = self._fused.solve(b, x)
        if unconverged:
            self._unconverged(its, rel)
        return its

    def _warp_operator(self):
        """The step matrix for warp.optim.linear: the BSR itself, or, for a batch of robots, an
        operator with per-robot CG scalars (batch_offsets) so the robots do not couple."""
        m = self.model
        if m.batch_dof_offsets is None:
            return m.A
        if getattr(self, "_batched_op", None) is None:
            import warp.optim.linear as wla

            A = m.A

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

    def _batched_pcg(self, A, b, apply_P, x0=None):
        """CG with per-robot scalars and convergence (a batch's robots stay independent):
        the dot products are taken per block of `batch_dof_offsets`; a converged block stops."""
        offs = self.model.batch_dof_offsets
        starts = offs[:-1]
        seg = lambda v: np.add.reduceat(v, starts)
        rep = lambda s: np.repeat(s, np.diff(offs))
        x = np.zeros_like(b) if x0 is None else x0.copy()
        r = b - A @ x
        bnorm = np.sqrt(seg(b * b))
        active = np.sqrt(seg(r * r)) > self.tol * bnorm
        z = apply_P(r)
        p = z.copy()
        rz = seg(r * z)
        its = 0
        while active.any() and its < self.refactor_iterations:
            its += 1
            Ap = A @ p
            pAp = seg(p * Ap)
            alpha = np.where(active, rz / np.where(pAp != 0, pAp, 1.0), 0.0)
            x += rep(alpha) * p
            r -= rep(alpha) * Ap
            active &= np.sqrt(seg(r * r)) > self.tol * bnorm
            z = apply_P(r)
            rz_new = seg(r * z)
            beta = np.where(active, rz_new / np.where(rz != 0, rz, 1.0), 0.0)
            p = np.where(rep(active), z + rep(beta) * p, p)
            rz = rz_new
        return x, its, not active.any()

    def _unconverged(self, iterations, rel_residual):
        if self._host_unconverged == 0:
            log.warning("linear solve not converged: %d iterations, relative residual %.2e above tol %.1e; "
                        "raise max_iterations or loosen tol", iterations, rel_residual, self.tol)
        self._host_unconverged += 1

    def _factor(self, A):
        self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options=dict(SymmetricMode=True))
        self.factorizations += 1

    def _solve_lu(self, A, rhs_np_list):
        """Direct (fresh LU) or lagged-LU-preconditioned CG solves of A x = b."""
        m = self.model
        single = rhs_np_list is None
        bs = [self.rhs.numpy().ravel().astype(np.float64)] if single else list(rhs_np_list)
        if self.linear_solver == "scipy-direct" or self._lu is None:
            self._factor(A)
            xs = list(self._lu.solve(np.column_stack(bs)).T)
            its = 0
        else:
            P = spla.LinearOperator(A.shape, matvec=self._lu.solve, dtype=np.float64)
            xs, its = [], 0
            for b in bs:
                if m.batch_dof_offsets is not None:
                    x, k, ok = self._batched_pcg(A.tocsr(), b, self._lu.solve)
                    its += k
                    info = 0 if ok else 1
                else:
                    count = [0]
                    x, info = spla.cg(A, b, rtol=self.tol, atol=0.0, maxiter=self.refactor_iterations, M=P,
                                      callback=lambda _: count.__setitem__(0, count[0] + 1))
                    its += count[0]
                if info != 0:  # the lagged factor is too old: refactor, solve exactly
                    self._factor(A)
                    x = self._lu.solve(b)
                xs.append(x)
        if single:
            self.dv.assign(xs[0].reshape(-1, 3).astype(m.np_dtype))
            return its
        return xs, its

    # ---------------------------------------------------------------- step
    def step(self, state_in, state_out, control, dt, feedback=None, device_side=False):
        """Advance state_in by dt [s] into state_out under control.tensions [N].

        `feedback` (optional): an object with `update_tensions(q, v, h, tensions)`
        (a device-side kernel launch writing u) and, for the implicit treatment,
        `implicit_solve(solver, h, device_side)`. `device_side=True` (warp-cg):
        the step launches device work only, no host synchronisation, so that it
        can be captured in a CUDA graph; call `prepare(dt)` first.
        Returns the linear-solve iteration count (0 when device_side: see total_iterations).
        """
        m, k, dev = self.model, self.model.kernels, self.model.device
        h = float(dt)
        implicit_fb = feedback is not None and getattr(feedback, "implicit", False)
        if device_side and not self.on_device:
            raise ModelError(f"a device-side step needs linear_solver in {DEVICE_SOLVERS}; got {self.linear_solver!r}")
        self.prepare(h)
        wp.copy(self.v_k, state_in.v)
        wp.copy(self.y, state_in.q)
        if self.initial_guess in INITIAL_GUESSES and self.initial_guess != "previous" \
                and self.linear_solver not in GUESSLESS_SOLVERS:
            wp.launch(k["extrapolate_guess"], m.num_nodes, device=dev,
                      inputs=[self.dv, self.dv_1, self.dv_2, INITIAL_GUESSES[self.initial_guess], self.step_counter])
        its = 0
        for it in range(self.newton_iterations):
            if feedback is not None:
                feedback.update_tensions(state_in.q, self.v_k, h, control.tensions)
            self.assemble(state_in.q, self.v_k, self.y, control.tensions, h, first=(it == 0))
            if it == 0 and self.guess is not None:
                self.guess.project(m.A, self.rhs, self.dv)
            if implicit_fb:
                its += feedback.implicit_solve(self, h, device_side=device_side)
            else:
                its += self.solve(device_side=device_side)
            if it == 0 and self.guess is not None:
                self.guess.record(self.dv)
            wp.launch(k["update_state"], m.num_nodes, device=dev,
                      inputs=[self.v_k, self.dv, state_in.q, m.fixed, m.scalar(h), state_out.v, state_out.q])
            if it + 1 < self.newton_iterations:
                wp.copy(self.v_k, state_out.v)
                wp.copy(self.y, state_out.q)
        wp.launch(k["check_finite"], m.num_nodes, device=dev,
                  inputs=[state_out.v, m.scalar(self.max_speed), self.step_counter, self.flag])
        wp.launch(k["advance_step"], 1, device=dev, inputs=[self.step_counter])
        self.last_iterations = None if device_side else its
        self._host_iterations += its
        return its

    def failed_step(self):
        """The first step index at which the state was NaN or ran away, or None."""
        s = int(self.flag.numpy()[0])
        return None if s == np.iinfo(np.int32).max else s

