"""The projected initial guess of the implicit step's iterative solve (`initial_guess="projection"`).

Each step solves A_n dv = b_n, and dv changes smoothly along a trajectory. ImplicitEuler's
polynomial guesses extrapolate the last two or three solutions; this one takes the best
combination of the last k in the current matrix (Fischer 1998, CMAME 163: projection
techniques for successive right-hand sides):

    x_0 = D c,  (D^T A_n D) c = D^T b_n,  D = the backward differences of the last k solutions

(kernels/guess.py). x_0 minimises the A_n-norm error over the span of those solutions, so it is
at least as close as any polynomial extrapolation from them; the iterative solve then goes on
from x_0 to the same tolerance. Cost per step: a matrix product with k vectors and k (k + 3) / 2
sums per robot, a k x k Cholesky per robot, and two per-node passes (four launches, all on the
device and capturable). The robots of a batch project independently.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from kernels.guess import projection_kernels

from .errors import ModelError


class ProjectionGuess:
    """Initial guesses for the step solves of one ImplicitEuler by projection on its history.

    Args:
        solver: the ImplicitEuler (its model's step matrix A, its rhs and its solution dv).
        history: k, the number of earlier solutions kept (as their backward differences).
        drop: a column of D is left out where its Cholesky pivot is below drop times its
            diagonal entry (it lies in the span of the others to that relative accuracy).
        block_dim: threads per block of the per-node kernels on CUDA (the sums are taken per
            block first); the cpu device runs blocks of one thread.
    """

    def __init__(self, solver, history=8, drop=1e-12, block_dim=256):
        m = self.model = solver.model
        self.history = int(history)
        if not 1 <= self.history <= 16:
            raise ModelError(f"guess_history must be between 1 and 16 solutions; got {history}")
        self.drop = float(drop)
        if not 0.0 < self.drop < 1.0:
            raise ModelError(f"projection drop tolerance must be in (0, 1); got {drop}")
        dev, N = m.device, m.num_nodes
        self.step_counter = solver.step_counter
        self.kernels = projection_kernels(m.scalar, self.history)
        node_offsets, robot = m.robot_nodes()
        B = len(node_offsets) - 1
        self.node_robot = wp.array(robot, dtype=wp.int32, device=dev)
        self.robot_start = wp.array(node_offsets[:-1].astype(np.int32), dtype=wp.int32, device=dev)
        self.D = wp.zeros((self.history, N), dtype=m.vec3, device=dev)
        self.sums = wp.zeros((B, self.kernels["num_sums"]), dtype=wp.float64, device=dev)
        self.L = wp.zeros((B, self.history, self.history), dtype=wp.float64, device=dev)
        self.coef = wp.zeros((B, self.history), dtype=wp.float64, device=dev)
        self.num_robots = B
        self.block_dim = 1 if dev.is_cpu else int(block_dim)

    def project(self, A, b, x):
        """x <- the projected guess for A x = b (device arrays: A the model's BSR step matrix)."""
        m, k, dev = self.model, self.kernels, self.model.device
        N = m.num_nodes
        blocks = -(-N // self.block_dim)
        wp.launch(k["projection_gram"], (blocks, self.block_dim), block_dim=self.block_dim, device=dev,
                  inputs=[A.offsets, A.columns, A.values, self.D, b, self.node_robot, self.step_counter, N,
                          self.sums])
        wp.launch(k["projection_solve"], self.num_robots, device=dev,
                  inputs=[self.sums, self.step_counter, self.drop, self.L, self.coef])
        wp.launch(k["projection_combine"], N, device=dev,
                  inputs=[self.D, self.coef, self.node_robot, self.robot_start, self.step_counter, x, self.sums])

    def record(self, x):
        """Take the solution x of this step's first solve into the history."""
        wp.launch(self.kernels["record_solution"], self.model.num_nodes, device=self.model.device,
                  inputs=[x, self.D])
