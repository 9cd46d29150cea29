"""Warp kernels of warpsoft (installed as `warpsoft.kernels`), one factory module per concept:
corotated elasticity and the step's assembly (`corotated`), cable forces (`cable_forces`), the
fused CG (`conjugate_gradient`), the projected initial guess (`guess_projection`), the
preconditioners' products (`preconditioner_products`), the CPU's block Cholesky factorisation and
its CG (`block_cholesky`) and the feedback law (`feedback_law`). Each factory makes its kernels for
a scalar type and shape options.

Every kernel is declared with `kernel` below: a Warp module of its own, so that a new variant
(scalar type, tile shape, matrix product) compiles alone instead of rehashing the module of its
whole file, and no backward (adjoint) pass, since warpsoft differentiates nothing through Warp
(the adjoint pass multiplied the compile time several times).
"""
import warp as wp


def kernel(**options):
    """`wp.kernel` with module="unique" and enable_backward=False; `options` go to wp.kernel too
    (module_options, say)."""
    return wp.kernel(module="unique", enable_backward=False, **options)
