"""Implicit (backward) Euler, as SOFA's EulerImplicitSolver (paper section II-A).

With h the time step, M the mass, K the corotated stiffness R K_e R^T at the
linearisation point y and D = a M + b K (Rayleigh; a and b per robot of a batch, the
model's per-node and per-element arrays: D = diag(a) M + diag(b) K), one step solves

    (M + h D + h^2 K) dv = h (f(y, v_k) - K (q_n + h v_k - y)) - M (v_k - v_n)
    v_{k+1} = v_k + dv,   y_{k+1} = q_{n+1} = q_n + h v_{k+1}

f = elastic + gravity + cable forces - D v. The first iteration (y = q_n,
v_k = v_n) is SOFA's single linearised solve, the right-hand side becoming
h (f_n - h K v_n); further iterations (`newton_iterations` > 1) are Newton
corrections of the backward-Euler residual with the same SPD matrix, refreshed
at each iterate. Fixed DOFs are projected (identity rows, zero right-hand side).

The linear solve is a linear-solver object (warpsoft.solvers.linear_solvers: LaggedCholesky,
Cholesky, LaggedLU, Direct, ScipyCG on the CPU; FusedCG, WarpCG on a Warp device), its initial guess part of its options
(warpsoft.solvers.initial_guess) and, on a device, its preconditioner too
(warpsoft.solvers.preconditioners).

Linear state feedback u = u0 + G_v v + G_q (q - q_eq) can be treated inside the
implicit solve (`feedback=`): with u(v) linear in v_{k+1}, the system becomes
(A - h H^T G) dv = rhs, G = G_v + h G_q (m x 3N, rank m), solved exactly by the
Woodbury identity with m extra solves of A (warpsoft.control.feedback).
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import warp as wp
import warp.sparse as wsp

from warpsoft.errors import ModelError
from warpsoft.solvers.initial_guess import INITIAL_GUESSES, PROJECTION, ProjectionGuess, resolve_guess
from warpsoft.solvers.linear_solvers import as_linear_solver

log = logging.getLogger("warpsoft")


class ImplicitEuler:
    """Backward-Euler solver of one `Model` (Newton's `Solver.step` shape).

    Args:
        model: the device-side Model (warpsoft.sim.model).
        linear_solver: a linear-solver object (warpsoft.solvers: LaggedCholesky(), Cholesky(),
            LaggedLU(), Direct(), ScipyCG(), WarpCG(...), FusedCG(...)) or its name ("auto":
            LaggedCholesky on the cpu device, FusedCG on CUDA; "lagged-cholesky", "cholesky",
            "scipy-lagged-lu", "scipy-direct", "scipy-cg", "warp-cg", "fused-cg": that solver with
            default options).
        newton_iterations: 1 = one linearised solve per step (SOFA); more = Newton iterations on
            the backward-Euler residual.
        max_speed: a node faster than this [m/s] (or NaN) means the step ran away.
        assembly: how the step matrix's 3x3 blocks are summed each step: None (default: each tet
            adds its 16 blocks by atomics in the force kernel) or an experimental assembly object
            (warpsoft.solvers.experimental.GatherAssembly).
    """

    def __init__(self, model, linear_solver="auto", *, newton_iterations=1, max_speed=1.0e3, assembly=None):
        if int(newton_iterations) < 1:
            raise ModelError(f"newton_iterations must be >= 1; got {newton_iterations}")
        if isinstance(assembly, str):
            if assembly != "atomic":
                raise ModelError(f"assembly must be None ('atomic') or an assembly object such as "
                                 f"warpsoft.solvers.experimental.GatherAssembly(); got {assembly!r}")
            assembly = None
        self.model = model
        self.newton_iterations = int(newton_iterations)
        self.max_speed = float(max_speed)
        m, dev, N = model, model.device, model.num_nodes
        self.A = model.new_matrix()  # the step matrix, on the model's block pattern
        z = lambda: wp.zeros(N, dtype=m.vec3, device=dev)
        self.f_el, self.Kw, self.f_c, self.Mv, self.Mv_n = z(), z(), z(), z(), z()
        self.w, self.rhs, self.dv, self.y, self.v_k = z(), z(), z(), z(), z()
        self.rot = wp.zeros(m.num_tets, dtype=m.mat33, device=dev)
        self.energy = wp.zeros(m.num_tets, dtype=m.scalar, device=dev)
        self.lengths = wp.zeros(max(m.num_cables, 1), dtype=m.scalar, device=dev)
        self.flag = wp.array([np.iinfo(np.int32).max], dtype=wp.int32, device=dev)
        # on the device: steps since reset_counter, solutions since reset_history (kernels/corotated.py advance_step)
        self.step_counter = wp.zeros(2, dtype=wp.int32, device=dev)
        # iterations and unconverged solves of device-side solves (read only when asked)
        self.device_counts = wp.zeros(2, dtype=wp.int64, device=dev)
        self.consistent_mass = bool(np.any(m.M.values.numpy().reshape(-1, 9)[m.block_row.numpy() != m.block_col.numpy()]))
        self.last_iterations = 0
        self._host_iterations = 0
        self._host_unconverged = 0
        self.assembly = assembly.bind(self) if assembly is not None else None
        self.linear = as_linear_solver(linear_solver, dev).bind(self)
        guess = resolve_guess(self.linear.guess, model.dtype)  # None for the solvers that take none
        self.initial_guess = None if guess is None else (PROJECTION if isinstance(guess, ProjectionGuess) else guess)
        self.dv_1, self.dv_2 = z(), z()  # the solutions of the two steps before the last (polynomial guesses)
        self.guess = None  # the projector of a ProjectionGuess
        if isinstance(guess, ProjectionGuess):
            self.guess = guess.build(self, block_dim=getattr(self.linear, "block_dim", 256))

    # ------------------------------------------------------------ the linear solver's options, read through
    @property
    def linear_solver(self) -> str:
        """The linear solver's name ("lagged-cholesky", "fused-cg", ...)."""
        return self.linear.name

    @property
    def tol(self):
        """The iterative solve's relative tolerance (None for the direct solve)."""
        return self.linear.tol

    @property
    def max_iterations(self):
        return self.linear.max_iterations

    @property
    def preconditioner(self):
        """The device solver's bound preconditioner (built by prepare(h)), or None."""
        return getattr(getattr(self, "linear", None), "preconditioner", None)

    @preconditioner.setter
    def preconditioner(self, bound):
        self.linear.preconditioner = bound

    @property
    def factorizations(self) -> int:
        """Sparse factorisations so far (the host solvers; 0 for the others)."""
        return getattr(self.linear, "factorizations", 0)

    @property
    def on_device(self) -> bool:
        """Whether the linear solve runs on the Warp device: the step can then run without host
        synchronisation and be captured in a CUDA graph."""
        return self.linear.on_device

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
        """Forget the earlier steps' solutions that the initial guess extrapolates from (after the state
        was set anew): the next two steps start from the last solution, the third from the line
        through the last two, the later ones from the full extrapolation. A lagged host solver
        forgets its factor too (its next solve refactors), so that a run after a reset repeats the
        first one's solves."""
        self.step_counter[1:2].fill_(0)
        forget = getattr(getattr(self, "linear", None), "forget", None)
        if forget is not None:
            forget()

    def prepare(self, h):
        """Build what a step of h [s] needs before it can run on the device alone (a device
        solver's preconditioner, from the rest-shape matrix at this h). Synchronises; a no-op
        once done for this h."""
        self.linear.prepare(h)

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
        gather = self.assembly is not None
        if not gather:  # (1 + h a_i) M
            wp.launch(k["mass_step_blocks"], m.nnzb, inputs=[m.M.values, m.block_row, S(h), m.rayleigh_a,
                                                             self.A.values], device=dev)
        self.f_el.zero_()
        self.Kw.zero_()
        wp.launch(k["damping_work_vector"], m.num_nodes, inputs=[v_k, q_n, y, S(h), m.rayleigh_b, self.w], device=dev)
        wp.launch(k["corotated_forces"], m.num_tets, device=dev, inputs=[
            y, self.w, m.tets, m.Bm, m.vol, m.mu, m.lam, m.polar_iterations, S(h), S(h * h), m.rayleigh_b_tet,
            m.block_index, 0 if gather else 1, self.f_el, self.Kw, self.rot, self.energy, self.A.values])
        if gather:  # the blocks from the element rotations just written, mass and fixed nodes included
            self.assembly.assemble(h)
        # the elastic kernel scales the blocks it writes by h b_e + h^2; Kw holds K w unscaled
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
            self.f_el, m.f_ext, self.f_c, self.Kw, self.Mv, self.Mv_n, m.fixed, S(h), m.rayleigh_a, self.rhs])
        if not gather:
            wp.launch(k["project_fixed_blocks"], m.nnzb, inputs=[m.block_row, m.block_col, m.fixed, self.A.values],
                      device=dev)
        if self.preconditioner is not None:
            self.preconditioner.update()

    # ---------------------------------------------------------------- solves
    def step_matrix(self, block_rows=None) -> sp.bsr_matrix:
        """The step matrix A on the host (scipy BSR, float64) as last assembled; with `block_rows`
        only its leading block_rows x block_rows part (the first robot of a batch: only those
        blocks are copied)."""
        m = self.model
        N = m.num_nodes if block_rows is None else int(block_rows)
        k = int(m.offsets_np[N])
        vals = self.A.values[:k].numpy().reshape(-1, 3, 3).astype(np.float64, copy=False)
        return sp.bsr_matrix((vals, m.columns_np[:k], m.offsets_np[:N + 1]), shape=(3 * N, 3 * N))

    def solve(self, device_side=False, b=None, x=None):
        """Solve A dv = rhs in place (self.dv); returns the iteration count. `device_side` (device
        solvers): no host synchronisation; the iterations go to `device_counts` and 0 is returned;
        `b`, `x` (device arrays like rhs, dv) replace rhs and dv there."""
        return self.linear.solve(device_side=device_side, b=b, x=x)

    def solve_many(self, rhs_list):
        """Solutions of A x = b for several host vectors b (float64, 3N each) with the CPU solvers,
        and the iterations they took: (solutions, iterations)."""
        return self.linear.solve_many(rhs_list)

    def record_unconverged(self, iterations, rel_residual, tol):
        """Count an iterative solve that stopped above its tolerance (warned once)."""
        if self._host_unconverged == 0:
            log.warning("linear solve not converged: %d iterations, relative residual %.2e above tol %.1e; "
                        "raise max_iterations or loosen tol", iterations, rel_residual, tol)
        self._host_unconverged += 1

    # ---------------------------------------------------------------- step
    def step(self, state_in, state_out, control, dt, feedback=None, device_side=False):
        """Advance state_in by dt [s] into state_out under control.tensions [N].

        `feedback` (optional): an object with `update_tensions(q, v, h, tensions)`
        (a device-side kernel launch writing u) and, for the implicit treatment,
        `implicit_solve(solver, h, device_side)`. `device_side=True` (device solvers):
        the step launches device work only, no host synchronisation, so that it
        can be captured in a CUDA graph; call `prepare(dt)` first.
        Returns the linear-solve iteration count (0 when device_side: see total_iterations).
        """
        m, k, dev = self.model, self.model.kernels, self.model.device
        h = float(dt)
        implicit_fb = feedback is not None and getattr(feedback, "implicit", False)
        if device_side and not self.on_device:
            raise ModelError(f"a device-side step needs a device linear solver (FusedCG, WarpCG); got {self.linear_solver!r}")
        self.prepare(h)
        wp.copy(self.v_k, state_in.v)
        wp.copy(self.y, state_in.q)
        if self.initial_guess in INITIAL_GUESSES and self.initial_guess != "previous":
            wp.launch(k["extrapolate_guess"], m.num_nodes, device=dev,
                      inputs=[self.dv, self.dv_1, self.dv_2, INITIAL_GUESSES[self.initial_guess], self.step_counter])
        its = 0
        for it in range(self.newton_iterations):
            if feedback is not None:
                feedback.update_tensions(state_in.q, self.v_k, h, control.tensions, first=(it == 0))
            self.assemble(state_in.q, self.v_k, self.y, control.tensions, h, first=(it == 0))
            if it == 0 and self.guess is not None:
                self.guess.project(self.A, self.rhs, self.dv)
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

