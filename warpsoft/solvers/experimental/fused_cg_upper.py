"""Experimental: the fused CG whose matrix product reads only the blocks on or above the
diagonal (kernels/conjugate_gradient.py cg_matvec_blocks, "upper" form), one thread per such
block adding itself and its transpose: half the step matrix's bytes read per iteration, twice
the atomics per block (the step matrix of ImplicitEuler is symmetric). Not yet measured on a GPU.
"""
from __future__ import annotations

from warpsoft.solvers.linear_solvers import FusedCG


class FusedCGUpper(FusedCG):
    """FusedCG with matvec="upper" (see the module docstring); the other options as FusedCG's."""

    matvecs = ("rows", "blocks", "upper")

    def __init__(self, **options):
        super().__init__(**{"matvec": "upper", **options})
