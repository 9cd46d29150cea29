"""Static equilibrium (paper eq. 2), linearisation there (eq. 7-9) and the `LinearModel`."""
from warpsoft.linear.equilibrium import Equilibrium, solve_equilibrium
from warpsoft.linear.linear_model import LinearModel
from warpsoft.linear.linearize import linearize

__all__ = ["Equilibrium", "solve_equilibrium", "linearize", "LinearModel"]
