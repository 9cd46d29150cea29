"""Experimental: two variants of the rotated rest inverse's packed product (kernels in
kernels/preconditioner_products.py packed_symmetric_kernel), not yet measured on a GPU.

- `stage_x`: the product also stages its two x segments in shared memory and unrolls its
  loops, so a lane's 2 T products read shared memory only.
- `blocks_per_group`: W stored blocks per thread block (W T threads), for occupancy where one
  warp per block limits it; x is then read from global memory, whatever stage_x.
"""
from __future__ import annotations

import warp as wp

from warpsoft.errors import ModelError
from warpsoft.kernels.preconditioner_products import packed_symmetric_kernel
from warpsoft.solvers.preconditioners import RotatedRestInverse


class StagedPackedRestInverse(RotatedRestInverse):
    """RotatedRestInverse(product="packed") with the packed kernel's `stage_x` and
    `blocks_per_group` options (see the module docstring); the other options as there."""

    def __init__(self, *, stage_x=False, blocks_per_group=1, **options):
        super().__init__(**{"product": "packed", **options})
        if int(blocks_per_group) < 1:
            raise ModelError(f"packed_blocks_per_group must be >= 1; got {blocks_per_group}")
        self.packed_group = int(blocks_per_group)
        self.packed_stage_x = bool(stage_x) and self.packed_group == 1

    def options(self):
        return dict(super().options(), stage_x=self.packed_stage_x, blocks_per_group=self.packed_group)

    def _packed_kernel(self, scalar, pscalar, RB, T):
        return packed_symmetric_kernel(scalar, pscalar, RB, T, self.packed_stage_x, self.packed_group)

    def _packed_launch(self, n, S, F, tol_sq, cg_step):
        m, T, W = self.model, self.packed_block, self.packed_group
        wp.launch(self.packed, (-(-self.block_row.shape[0] // W), self.groups, W * T), block_dim=W * T,
                  device=m.device,
                  inputs=[self.P, self.block_row, self.block_col, self.t1_2d if self.packed_stage_x else self.t1,
                          n, self.groups, self.num_robots, self.t2_flat, S, F, m.scalar(tol_sq), cg_step])
