"""Where the implicit step's iterative solve starts: the `guess` of ScipyCG, WarpCG and FusedCG.

Each step solves A_n dv = b_n, and dv changes smoothly along a trajectory. The guesses:
"zero"; "previous" (the last step's solution); "linear" and "quadratic" (the polynomial through
the last two or three steps' solutions, extrapolated one step: kernels/corotated.py
extrapolate_guess); `ProjectionGuess(history=k)` (or "projection", k = 8): the best combination
of the last k solutions in the current matrix (Fischer 1998, CMAME 163: projection
techniques for successive right-hand sides):

    x_0 = D c,  (D^T A_n D) c = D^T b_n,  D = the backward differences of the last k solutions

(kernels/guess_projection.py). x_0 minimises the A_n-norm error over the span of those solutions, so it is
at least as close as any polynomial extrapolation from them; the iterative solve then goes on
from x_0 to the same tolerance. Cost per step: a matrix product with k vectors and k (k + 3) / 2
sums per robot, a k x k Cholesky per robot, and two per-node passes (four launches, all on the
device and capturable). The robots of a batch project independently. "auto" (the default) is
the projection in float64 and the linear extrapolation in float32 (where the projection saved
11-14 % of the iterations under changing pulls but cost 1-4 % more under constant ones:
BENCHMARKS.md). The solution is the same to the solve's tolerance.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from warpsoft.kernels.guess_projection import projection_kernels

from warpsoft.errors import ModelError


#: the polynomial guesses -> the earlier solutions each extrapolates from (0: none, from zero)
INITIAL_GUESSES = {"zero": 0, "previous": 1, "linear": 2, "quadratic": 3}
PROJECTION = "projection"


class ProjectionGuess:
    """The projected guess's options (see the module docstring).

    Args:
        history: k, the number of earlier solutions kept (as their backward differences), 1 to 16.
        drop: a column of D is left out where its Cholesky pivot is below drop times its
            diagonal entry (it lies in the span of the others to that relative accuracy).
    """

    name = PROJECTION

    def __init__(self, history=8, drop=1e-12):
        self.history = int(history)
        if not 1 <= self.history <= 16:
            raise ModelError(f"guess_history must be between 1 and 16 solutions; got {history}")
        self.drop = float(drop)
        if not 0.0 < self.drop < 1.0:
            raise ModelError(f"projection drop tolerance must be in (0, 1); got {drop}")

    def __repr__(self):
        return f"ProjectionGuess(history={self.history})"

    def build(self, solver, block_dim=256):
        """The projector for the step solves of one ImplicitEuler."""
        return GuessProjector(solver, self.history, self.drop, block_dim)


def as_guess(spec):
    """A guess from `spec`: "auto", a name of INITIAL_GUESSES, "projection" or a ProjectionGuess."""
    if isinstance(spec, ProjectionGuess) or spec == "auto" or spec in INITIAL_GUESSES:
        return spec
    if spec == PROJECTION:
        return ProjectionGuess()
    raise ModelError(f"initial_guess must be 'auto', {PROJECTION!r} or one of {tuple(INITIAL_GUESSES)} (or a "
                     f"ProjectionGuess); got {spec!r}")


def resolve_guess(spec, dtype):
    """The guess "auto" stands for in `dtype` ("float64": ProjectionGuess(8), "float32": "linear")."""
    if spec == "auto":
        return ProjectionGuess() if dtype == "float64" else "linear"
    return spec


class GuessProjector:
    """Initial guesses for the step solves of one ImplicitEuler by projection on its history.

    Args:
        solver: the ImplicitEuler (its step matrix A, its rhs and its solution dv).
        history, drop: as ProjectionGuess's.
        block_dim: threads per block of the per-node kernels on CUDA (the sums are taken per
            block first); the cpu device runs blocks of one thread.
    """

    def __init__(self, solver, history=8, drop=1e-12, block_dim=256):
        m = self.model = solver.model
        self.history, self.drop = int(history), float(drop)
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
