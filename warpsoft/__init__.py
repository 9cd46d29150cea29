"""warpsoft: dynamic control of soft robots.

Corotated tetrahedral FEM with cable actuators in Warp kernels (CPU and CUDA),
linearisation around a static equilibrium, structure-preserving model
reduction, and reduced-order LMI state feedback whose stability is proven on
the full-order model (Thieffry, Kruszewski, Guerra, Duriez, ECC 2018).
SI units everywhere: m, kg, s, N, Pa.
"""
import warp as _wp

# Warp's own logging: keep module-load timings and the init banner out of users' output
if hasattr(_wp, "LOG_WARNING"):
    _wp.config.log_level = _wp.LOG_WARNING
else:  # older warp-lang
    _wp.config.quiet = True

from . import batch, meshes, metrics, usd  # noqa: E402
from .cable import Cable  # noqa: E402
from .controller import (Certificate, Controller, choose_eps, design_controller, lqr_gain,  # noqa: E402
                         open_loop_decay)
from .equilibrium import Equilibrium  # noqa: E402
from .errors import (ConvergenceError, LMIInfeasible, MeshError, ModelError, SimulationError,  # noqa: E402
                     WarpsoftError)
from .feedback import StateFeedback  # noqa: E402
from .linear_model import LinearModel  # noqa: E402
from .material import Material  # noqa: E402
from .mesh import TetMesh  # noqa: E402
from .reduction import Projection, ReducedModel, Snapshots, modal, pod, sobt  # noqa: E402
from .robot import SoftRobot  # noqa: E402
from .simulator import Simulator  # noqa: E402
from .snapshots import collect_snapshots  # noqa: E402
from .trajectory import Trajectory  # noqa: E402

__version__ = "0.1.0"
