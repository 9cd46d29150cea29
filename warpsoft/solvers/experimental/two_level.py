"""Experimental: the rotated two-level preconditioner, for robots above the dense inverse's size.

    z = D^{-1} r + R V Lambda^{-1} V^T R^T r,

block Jacobi plus a coarse correction on the k softest modes of the rest-shape step matrix A_0
(A_0 V = V Lambda), turned by the nodal rotations R like the rotated rest inverse: 4 n k flops per
iteration instead of the dense inverse's 2 n^2, for 2-4 times its iterations, and 3.6-18 times
fewer iterations than block Jacobi on the 20k- and 100k-tet trunks (BENCHMARKS.md,
bench_two_level.py). Not yet measured on a GPU.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla
import warp as wp
import warp.optim.linear as wla

from warpsoft.errors import ModelError
from warpsoft.kernels.conjugate_gradient import LAYOUT_NODES
from warpsoft.kernels.preconditioner_products import row_dot_kernel, tile_gemm_kernel
from warpsoft.solvers.preconditioners import BlockJacobi, NodalRotations, _Options, rest_matrix, same_mesh_blocks


class RotatedTwoLevel(_Options):
    """z = D^{-1} r + R V Lambda^{-1} V^T R^T r (see the module docstring), for a step of h seconds.

    Args:
        coarse_modes: k, the number of softest modes of A_0 in the coarse space (computed once on
            the host by shift-invert Lanczos, scipy eigsh), shared by the robots of a batch.
        tile: (robots, columns, inner) of one thread block's tile in the two products
            [R^T r_1 ... R^T r_B]^T V and its result times Lambda^{-1} V^T (Warp tile gemm).
        gemm_min_robots: below this many robots the restriction V^T R^T r runs as one thread
            block per (mode, robot) reduction (kernels/preconditioner_products.py row_dot) instead of the tile gemm.
        block_dim: threads per block of those kernels.
    """

    name = "rotated-two-level"
    fused_layout = LAYOUT_NODES

    def __init__(self, *, coarse_modes=64, tile=(16, 64, 32), block_dim=128, gemm_min_robots=16):
        self.coarse_modes = int(coarse_modes)
        if self.coarse_modes < 1:
            raise ModelError(f"coarse_modes must be >= 1; got {coarse_modes}")
        self.tile = tuple(int(t) for t in tile)
        self.block_dim, self.gemm_min_robots = int(block_dim), int(gemm_min_robots)

    def options(self):
        return dict(coarse_modes=self.coarse_modes)

    def _setup(self, solver, h, blocks=None):
        m = self.model = solver.model
        self.num_robots, self.robot_nodes = same_mesh_blocks(m, blocks, self.name)
        n = 3 * self.robot_nodes
        k = self.coarse_modes
        if not 1 <= k < n:
            raise ModelError(f"coarse_modes must be between 1 and {n - 1} (the DOFs of a robot, less one); got {k}")
        self.h = float(h)
        A0 = rest_matrix(solver, self.h, self.robot_nodes).tocsc()
        lam, V = spla.eigsh(A0, k=k, sigma=0.0, which="LM")
        if np.any(lam <= 0):
            raise ModelError("the rest-shape step matrix is not positive definite; check the material and the fixed "
                             "nodes")
        self.eigenvalues = lam
        dev, N, B = m.device, m.num_nodes, self.num_robots
        self.jacobi = BlockJacobi().build(solver, h)
        self.rotations = NodalRotations(solver)
        self.R = self.rotations.R
        self.kernels = self.rotations.kernels
        self.V = wp.array(V.astype(m.np_dtype), dtype=m.scalar, device=dev)  # n x k
        self.restrict_by_rows = B < self.gemm_min_robots
        if self.restrict_by_rows:
            self.Vt = wp.array(np.ascontiguousarray(V.T).astype(m.np_dtype), dtype=m.scalar, device=dev)  # k x n
            self.row_dot = row_dot_kernel(m.scalar)
        self.W = wp.array((V / lam).T.astype(m.np_dtype), dtype=m.scalar, device=dev)  # Lambda^{-1} V^T, k x n
        self.gemm_in = wp.zeros(N, dtype=m.vec3, device=dev)  # R^T r, robot b's as row b of a B x n matrix
        self.gemm_rows = self.gemm_in.view(m.scalar).reshape((B, n))
        self.coarse = wp.zeros((B, k), dtype=m.scalar, device=dev)
        self.t2 = wp.zeros(N, dtype=m.vec3, device=dev)  # V Lambda^{-1} V^T R^T r
        self.t2_rows = self.t2.view(m.scalar).reshape((B, n))
        self.gemm = tile_gemm_kernel(m.scalar, *self.tile)
        self.fused_PA, self.fused_Y = self.R, self.t2
        self.fused_PB, self.fused_YB = self.jacobi.inv, None  # D^{-1} times the fused CG's own residual
        self.operator = wla.LinearOperator((3 * N, 3 * N), m.mat33, dev, self._matvec)

    def update(self):
        """Block Jacobi of the new matrix and the nodal rotations of the last assembly."""
        self.jacobi.update()
        self.rotations.update()

    def _coarse(self):
        m, B, n, k = self.model, self.num_robots, 3 * self.robot_nodes, self.coarse_modes
        tm, tn, tk = self.tile
        if self.restrict_by_rows:
            bd = 1 if m.device.is_cpu else self.block_dim
            wp.launch(self.row_dot, (k, B, bd), block_dim=bd, device=m.device,
                      inputs=[self.Vt, self.gemm_rows, self.coarse])
        else:
            wp.launch_tiled(self.gemm, dim=[-(-B // tm), -(-k // tn)], block_dim=self.block_dim, device=m.device,
                            inputs=[self.gemm_rows, self.V, -(-n // tk), self.coarse])
        wp.launch_tiled(self.gemm, dim=[-(-B // tm), -(-n // tn)], block_dim=self.block_dim, device=m.device,
                        inputs=[self.coarse, self.W, -(-k // tk), self.t2_rows])

    def fused_buffers(self):
        """The coarse product's output t2 and input gemm_in (see RotatedRestInverse.fused_buffers)."""
        return dict(y=self.t2, inp_nodes=self.gemm_in, nodes_per_robot=self.robot_nodes, groups=1)

    def fused_product(self, S, F, tol_sq):
        """t2 = V Lambda^{-1} V^T (R^T r) from the input the fused CG wrote (gemm_in); the robot
        step is left to the CG (False)."""
        self._coarse()
        return False

    def _matvec(self, x, y, z, alpha, beta):
        m, kk = self.model, self.kernels
        wp.launch(kk["rotate_transpose_nodes"], m.num_nodes, device=m.device, inputs=[self.R, x, self.gemm_in])
        self._coarse()
        wp.launch(kk["two_level_axpby"], m.num_nodes, device=m.device,
                  inputs=[self.jacobi.inv, x, self.R, self.t2, y, m.scalar(alpha), m.scalar(beta), z])
