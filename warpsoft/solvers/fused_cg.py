"""Preconditioned CG in three kernel launches per iteration: the loop behind `FusedCG`.

warp.optim.linear's CG (`WarpCG`) is general: a matrix product, a
preconditioner product, two dot products with their reductions and the vector updates are
separate launches, about 7 per iteration with block Jacobi and 10 with the rotated rest
inverse (scripts/count_launches.py). On a GPU, for the few thousand DOFs of a soft robot,
those launches cost more than the bytes they move (BENCHMARKS.md). This solver fuses them,
knowing the step matrix (the BSR of ImplicitEuler) and the preconditioner
(warpsoft.solvers.preconditioners):

- Chronopoulos-Gear CG: both dot products of an iteration come from one pass, so an
  iteration has a single reduction phase (kernels/conjugate_gradient.py gives the recurrences);
- the preconditioner's rotations are folded into the vector kernels: u_i = R_i y_i is formed
  where it is read, R^T r where r is updated; block Jacobi's D^{-1} r likewise, with no
  product kernel at all;
- per robot of a batch: its own scalars and stopping test (robots never couple), the
  test and the scalar bookkeeping taken by one thread of the product kernel;
- the loop is `wp.capture_while` on a device flag, so a step captured in a CUDA graph
  iterates on the device alone; outside a capture the host reads the flag after each body.
  A body may hold `unroll` iterations: a conditional graph node costs about as much as
  several kernels, and iterations after convergence change nothing (kernels/conjugate_gradient.py).

In exact arithmetic the iterates are those of preconditioned CG (same A, same M, same
x_0); the stopping test is ||r_k|| <= tol ||b|| per robot, as warp-cg's.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from warpsoft.kernels.conjugate_gradient import BB, LAYOUT_INTERLEAVED, MATVEC_BLOCKS, MATVEC_ROWS, MATVECS, NUM_SCALARS, RR_LAST, cg_kernels

from warpsoft.errors import ModelError


class FusedCGLoop:
    """CG for A dv = rhs of one ImplicitEuler, preconditioned by its bound `preconditioner`
    (the options are warpsoft.solvers.linear_solvers.FusedCG's).

    Args:
        solver: the ImplicitEuler (its model's BSR matrix A and its preconditioner).
        tol: relative residual tolerance, per robot (||b - A x|| <= tol ||b||).
        max_iterations: iteration cap of one solve.
        block_dim: threads per block of the per-node kernels on CUDA (their dot products are
            summed per block first); the cpu device runs blocks of one thread.
        unroll: iterations per test of the loop condition (up to unroll - 1 iterations after
            convergence are run as no-ops, and not counted).
        matvec: "rows" (one thread per node), "blocks" (one thread per nonzero 3x3 block of
            A, about 15 times the threads: for meshes too small to fill the GPU) or "upper" (one
            thread per block on or above the diagonal, each adding itself and its transpose: half
            the blocks' bytes read, twice the atomics per block; A must be symmetric, as the step
            matrix of ImplicitEuler is).
    """

    def __init__(self, solver, tol, max_iterations, block_dim=256, unroll=1, matvec=MATVEC_ROWS):
        m = self.model = solver.model
        self.P = solver.preconditioner
        self.A = solver.A
        if self.P is None:
            raise ModelError("the fused CG needs the solver's preconditioner: call ImplicitEuler.prepare(h) first")
        self.tol = float(tol)
        self.max_iterations = int(max_iterations)
        self.unroll = int(unroll)
        if self.unroll < 1:
            raise ModelError(f"FusedCG: unroll must be >= 1 iterations per test; got {unroll}")
        if matvec not in MATVECS:
            raise ModelError(f"FusedCG: matvec must be one of {MATVECS}; got {matvec!r}")
        self.matvec = matvec
        dev, N = m.device, m.num_nodes
        self.block_dim = 1 if dev.is_cpu else int(block_dim)
        self.blocks = -(-N // self.block_dim)
        node_offsets, robot = m.robot_nodes()
        self.num_robots = len(node_offsets) - 1
        self.node_robot = wp.array(robot, dtype=wp.int32, device=dev)
        if matvec != MATVEC_ROWS:  # the blocks of cg_matvec_blocks (all, or those on or above the diagonal)
            rows = m.block_row.numpy()
            items = np.arange(len(rows)) if matvec == MATVEC_BLOCKS else np.flatnonzero(m.columns_np[:len(rows)] >= rows)
            self.num_items = len(items)
            self.item_robot = wp.array(robot[rows[items]], dtype=wp.int32, device=dev)
            # the list is read for MATVEC_UPPER only: with MATVEC_BLOCKS the block is the thread's own index
            self.items = wp.array(items if matvec != MATVEC_BLOCKS else [0], dtype=wp.int32, device=dev)
        self.robot_start = wp.array(node_offsets[:-1].astype(np.int32), dtype=wp.int32, device=dev)
        io = self.P.fused_buffers()  # the product's input and output, in the preconditioner's layout
        layout = self.P.fused_layout
        RB = io.get("robots_per_group", 1) if layout == LAYOUT_INTERLEAVED else 1
        two_terms = self.P.fused_PB is not None
        self.kernels = cg_kernels(m.scalar, layout, RB, matvec, two_terms)
        z = lambda: wp.zeros(N, dtype=m.vec3, device=dev)
        self.r, self.w, self.p, self.s = z(), z(), z(), z()
        self.S = wp.zeros((self.num_robots, NUM_SCALARS), dtype=m.scalar, device=dev)
        self.F = wp.zeros(self.num_robots + 3, dtype=wp.int32, device=dev)
        self.condition = wp.zeros(1, dtype=wp.int32, device=dev)
        empty_s = wp.zeros(1, dtype=m.scalar, device=dev)
        empty_v = wp.zeros(1, dtype=m.vec3, device=dev)
        # u_i = PA_i Y_i (+ PB_i YB_i); a Y of None is the CG's own residual
        self.PA = self.P.fused_PA
        self.Y = self.r if self.P.fused_Y is None else self.P.fused_Y
        self.PB, self.YB = self.PA, self.Y  # unread unless two_terms
        if two_terms:
            self.PB = self.P.fused_PB
            self.YB = self.r if self.P.fused_YB is None else self.P.fused_YB
        # the product's output (zeroed by the CG where it accumulates) and input
        self.y = io.get("y", empty_v)
        self.inp_flat = io.get("inp_flat", empty_s)
        self.inp_nodes = io.get("inp_nodes", empty_v)
        self.nodes_per_robot = io.get("nodes_per_robot", N)
        self.groups = io.get("groups", 1)

    def _launch_nodes(self, name, inputs, items=None):
        """Launch a per-node (or per-`items`) kernel in whole thread blocks of block_dim."""
        blocks = self.blocks if items is None else -(-items // self.block_dim)
        wp.launch(self.kernels[name], (blocks, self.block_dim), block_dim=self.block_dim,
                  device=self.model.device, inputs=inputs)

    def _precondition(self):
        """The product (or nothing, block Jacobi) and the robots' step (kernels/conjugate_gradient.py robot_step)."""
        m = self.model
        if not self.P.fused_product(self.S, self.F, self.tol ** 2):
            wp.launch(self.kernels["cg_robot_step"], self.num_robots, device=m.device,
                      inputs=[self.S, self.F, m.scalar(self.tol ** 2), self.num_robots])

    def _matvec(self):
        m = self.model
        A = self.A
        if self.matvec != MATVEC_ROWS:
            self._launch_nodes("cg_matvec_blocks", [self.items, m.block_row, A.columns, A.values, self.PA, self.Y,
                                                    self.PB, self.YB, self.r, self.w, self.item_robot, self.S,
                                                    self.F, self.condition, self.max_iterations, self.num_robots,
                                                    self.num_items], items=self.num_items)
            return
        self._launch_nodes("cg_matvec", [A.offsets, A.columns, A.values, self.PA, self.Y, self.PB, self.YB,
                                         self.r, self.w,
                                         self.node_robot, self.S, self.F, self.condition,
                                         self.max_iterations, self.num_robots, m.num_nodes])

    def _update(self, x):
        """The recurrences (kernels/conjugate_gradient.py cg_update) and the preconditioner's input."""
        self._launch_nodes("cg_update", [self.PA, self.Y, self.PB, self.YB, self.w, x, self.r, self.p, self.s,
                                         self.y,
                                         self.node_robot, self.robot_start, self.S, self.F, self.max_iterations,
                                         self.num_robots, self.nodes_per_robot, self.groups, self.model.num_nodes,
                                         self.inp_flat, self.inp_nodes])

    def iteration(self, x):
        """One CG iteration's launches (update, product, matrix product; no loop test of its own)."""
        self._update(x)
        self._precondition()
        self._matvec()

    def _iterations(self, x):
        for _ in range(self.unroll):
            self.iteration(x)

    def solve(self, b, x, counts=None):
        """Solve A x = b in place from the initial guess x (device arrays of vec3, one per node).

        Launches device work only. With `counts` (an int64 device array of 2), adds the
        iterations and the robots left above the tolerance there and returns None; without,
        synchronises and returns (iterations, robots not converged, the largest relative residual)."""
        m = self.model
        A, N = self.A, m.num_nodes
        wp.launch(self.kernels["cg_reset"], self.num_robots, device=m.device, inputs=[self.S, self.F, self.num_robots])
        self._launch_nodes("cg_init", [A.offsets, A.columns, A.values, b, x, self.PA, self.r, self.y, self.w,
                                       self.node_robot, self.S, self.nodes_per_robot, self.groups, N,
                                       self.inp_flat, self.inp_nodes])
        self._precondition()
        self._matvec()
        wp.capture_while(self.condition, self._iterations, x=x)
        if counts is not None:
            wp.launch(self.kernels["cg_count"], self.num_robots, device=m.device,
                      inputs=[self.F, self.num_robots, counts])
            return None
        F, S = self.F.numpy(), self.S.numpy()
        rel = np.sqrt(S[:, RR_LAST] / np.where(S[:, BB] > 0, S[:, BB], 1.0))
        B = self.num_robots
        return int(F[B + 1]), int(np.count_nonzero(F[:B] == 0)), float(rel.max())
