"""Every exception warpsoft raises, in one place.

Every error says what was wrong, where (which tetrahedron, node, cable point or
step) and what to do about it.
"""


class WarpsoftError(Exception):
    """Base class of all warpsoft errors."""


class MeshError(WarpsoftError, ValueError):
    """A tetrahedral mesh is invalid (bad coordinates, degenerate or badly indexed elements)."""


class ModelError(WarpsoftError, ValueError):
    """A robot, material, cable or simulator parameter is invalid."""


class SimulationError(WarpsoftError, RuntimeError):
    """A time step produced NaN or ran away."""


class InvertedElementsError(SimulationError):
    """A time step turned tetrahedra inside out (det F <= 0): the state is no longer a body.

    Attributes ``step`` (the step that ended with inverted elements), ``count`` (how many)
    and ``worst`` (the element of smallest det F) say where.
    """

    def __init__(self, message, step=None, count=None, worst=None):
        super().__init__(message)
        self.step = step
        self.count = count
        self.worst = worst


class ConvergenceError(WarpsoftError, RuntimeError):
    """An iterative solve (static equilibrium, Newton step) did not converge.

    Attributes ``iterations`` and ``residual`` say how far it got.
    """

    def __init__(self, message, iterations=None, residual=None):
        super().__init__(message)
        self.iterations = iterations
        self.residual = residual


class LMIInfeasible(WarpsoftError, RuntimeError):
    """A controller design request cannot be met; the message says what is achievable."""


class InvalidEps(LMIInfeasible, ValueError):
    """eps <= 0, or P_eps of eq. (37) is not positive definite (V is not a Lyapunov function)."""


class Undecided(WarpsoftError, RuntimeError):
    """A factorisation could not decide an inertia (breakdown or too large a backward error)."""


class Unobservable(LMIInfeasible, ValueError):
    """The sensors do not see some modes of the reduced model, so no observer can estimate them.

    Attribute ``modes``: one dict per unobservable mode (its eigenvalue, the reduced coordinates
    it lives on).
    """

    def __init__(self, message, modes=None):
        super().__init__(message)
        self.modes = modes or []


class CertificateFailed(WarpsoftError, RuntimeError):
    """A designed gain failed its own independent full-order check (a numerical failure)."""


class ReductionError(WarpsoftError, ValueError):
    """Invalid input to a reductor (bad ranks, sizes, empty or rank-deficient data)."""


class USDExportError(WarpsoftError, ValueError):
    """The trajectory or the export request cannot be written as USD."""


class FileFormatError(WarpsoftError, ValueError):
    """A file is empty, truncated, corrupt or of another kind than the one asked for."""


class MissingFolderError(WarpsoftError, FileNotFoundError):
    """The folder of the output path does not exist."""
