"""Experimental solver variants: importable and tested, but not a default and not yet measured
on the device they are meant for (BENCHMARKS.md, "Experimental"). Their interfaces may change.

- `RotatedTwoLevel`: block Jacobi plus a rotated coarse correction, for robots above the dense
  inverse's size.
- `HODLRRestInverse`: the rotated rest inverse in hierarchically off-diagonal low-rank form.
- `BlasRestInverse`: the batch's rest-inverse product by a library GEMM (cuBLAS, CuPy, PyTorch).
- `StagedPackedRestInverse`: the packed product with x staged in shared memory or several blocks
  per thread block.
- `FusedCGUpper`: the fused CG reading only the upper blocks of the step matrix.
- `GatherAssembly`: the step matrix summed without atomics.
"""
from warpsoft.solvers.experimental.blas import BlasRestInverse
from warpsoft.solvers.experimental.fused_cg_upper import FusedCGUpper
from warpsoft.solvers.experimental.gather_assembly import GatherAssembly
from warpsoft.solvers.experimental.hodlr import HODLRRestInverse
from warpsoft.solvers.experimental.packed_variants import StagedPackedRestInverse
from warpsoft.solvers.experimental.two_level import RotatedTwoLevel

__all__ = ["RotatedTwoLevel", "HODLRRestInverse", "BlasRestInverse", "StagedPackedRestInverse", "FusedCGUpper",
           "GatherAssembly"]
