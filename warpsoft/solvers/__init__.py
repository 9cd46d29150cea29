"""Time integration and its linear solvers (configuration as objects, Newton style).

    sim = ws.Simulator(robot, dt=0.01, device="cuda:0",
                       linear_solver=FusedCG(preconditioner=RotatedRestInverse(product="packed"),
                                             guess=ProjectionGuess(8), tol=1e-6))

`ImplicitEuler` steps a Model; its linear solver is `LaggedCholesky()` (the CPU default),
`Cholesky()`, `LaggedLU()`, `Direct()`, `ScipyCG()`, `FusedCG()` (the CUDA default) or
`WarpCG()`; the device solvers take a preconditioner (`AutoPreconditioner()`,
`RotatedRestInverse()`, `BlockJacobi()`) and all iterative ones a `guess`. Names ("scipy-direct", "fused-cg", ...) are shortcuts for the default
objects; `make(name, **options)` builds one. Variants not yet measured where they are meant to
run are in `warpsoft.solvers.experimental`. docs/solvers.md lists every option.
"""
from warpsoft.solvers.implicit_euler import ImplicitEuler
from warpsoft.solvers.initial_guess import INITIAL_GUESSES, ProjectionGuess
from warpsoft.solvers.linear_solvers import (LINEAR_SOLVERS, Cholesky, Direct, FusedCG, LaggedCholesky, LaggedLU,
                                             LinearSolver, ScipyCG, WarpCG, make)
from warpsoft.solvers.preconditioners import (AutoPreconditioner, BlockJacobi, Preconditioner, RotatedRestInverse)

__all__ = ["ImplicitEuler", "LinearSolver", "LaggedCholesky", "Cholesky", "LaggedLU", "Direct", "ScipyCG", "WarpCG",
           "FusedCG", "make", "LINEAR_SOLVERS", "Preconditioner", "AutoPreconditioner", "BlockJacobi", "RotatedRestInverse",
           "ProjectionGuess", "INITIAL_GUESSES"]
