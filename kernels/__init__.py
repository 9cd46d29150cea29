"""Warp kernels of warpsoft, one factory module per concept (fem, cable, cg, guess, precond,
controller); each factory makes its kernels for a scalar type and shape options.

Every kernel here is declared with `kernel` below: a Warp module of its own, so that a new variant
(scalar type, tile shape, matrix product) compiles alone instead of rehashing the module of its
whole file, and no backward (adjoint) pass, since warpsoft differentiates nothing through Warp. The
adjoint multiplied the compile time: the corotated force kernel (float64) took 54 s to compile for
CUDA sm_90 with it and 10 s without (scripts/precompile_cuda.py's table, 2026-12-17, a 2-core CPU;
BENCHMARKS.md).
"""
import warp as wp


def kernel(**options):
    """`wp.kernel` with module="unique" and enable_backward=False; `options` go to wp.kernel too
    (module_options, say)."""
    return wp.kernel(module="unique", enable_backward=False, **options)
