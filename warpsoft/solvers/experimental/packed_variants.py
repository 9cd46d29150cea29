"""Experimental: two variants of the rotated rest inverse's packed product (kernels in
kernels/preconditioner_products.py packed_symmetric_kernel), not yet measured on a GPU.

- `stage_x`: the product also stages its two x segments in shared memory and unrolls its
  loops, so a lane's 2 T products read shared memory only.
- `blocks_per_group`: W stored blocks per thread block (W T threads), for occupancy where one
  warp per block limits it; x is then read from global memory, whatever stage_x.
"""
from __future__ import annotations

from warpsoft.errors import ModelError
from warpsoft.solvers.preconditioners import RotatedRestInverse


class StagedPackedRestInverse(RotatedRestInverse):
    """RotatedRestInverse(product="packed") with the packed kernel's `stage_x` and
    `blocks_per_group` options (see the module docstring; the base class's kernel and launch take
    them from `packed_stage_x` and `packed_group`); the other options as there."""

    def __init__(self, *, stage_x=False, blocks_per_group=1, **options):
        super().__init__(**{"product": "packed", **options})
        if int(blocks_per_group) < 1:
            raise ModelError(f"packed_blocks_per_group must be >= 1; got {blocks_per_group}")
        self.packed_group = int(blocks_per_group)
        self.packed_stage_x = bool(stage_x) and self.packed_group == 1

    def options(self):
        return dict(super().options(), stage_x=self.packed_stage_x, blocks_per_group=self.packed_group)
