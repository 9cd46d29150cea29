"""warpsoft: dynamic control of soft robots.

Corotated tetrahedral FEM with cable actuators in Warp kernels (CPU and CUDA),
linearisation around a static equilibrium, structure-preserving model
reduction, and reduced-order LMI state feedback whose stability is proven on
the full-order model (Thieffry, Kruszewski, Guerra, Duriez, ECC 2018).
SI units everywhere: m, kg, s, N, Pa.

Layers, each importing only the ones above it in this list: `kernels` (Warp kernels),
`errors`, `mesh`, `solvers`, `sim`, `linear`, `reduction`, `control`, `io`; `robots` (ready-made
robots) and `cli` sit on top.
"""
from warpsoft import io, mesh, solvers
from warpsoft.control.design import Certificate, Controller, choose_eps, design_controller, lqr_gain, open_loop_decay
from warpsoft.control.feedback import StateFeedback
from warpsoft.control.inverse_statics import InverseStaticsResult, inverse_statics
from warpsoft.control.region import Region, certified_region
from warpsoft.control.observer import OutputFeedback, certify_output_feedback, design_observer, kalman_observer
from warpsoft.control.output_feedback import ObserverFeedback
from warpsoft.control.robust import ParameterBox, certify_robust, robust_design
from warpsoft.errors import (CertificateFailed, ConvergenceError, FileFormatError, InvalidEps,
                             InvertedElementsError, LMIInfeasible, MeshError, MissingFolderError, ModelError,
                             ReductionError, SimulationError, Undecided, Unobservable, USDExportError,
                             WarpsoftError)
from warpsoft.io import metrics, plots, usd
from warpsoft.linear.equilibrium import Equilibrium
from warpsoft.linear.linear_model import LinearModel
from warpsoft.mesh.tetmesh import TetMesh
from warpsoft.reduction.projection import Projection, ReducedModel
from warpsoft.reduction.reductors import modal, pod, sobt
from warpsoft.reduction.snapshots import Snapshots, collect_snapshots
from warpsoft.robots import softrobots_trunk, trunk_robot
from warpsoft.sim.batch import batch
from warpsoft.sim.cable import Cable
from warpsoft.sim.material import Material
from warpsoft.sim.points import EmbeddedPoints, embed_points
from warpsoft.sim.robot import SoftRobot
from warpsoft.sim.sensors import CableLength, Marker
from warpsoft.sim.simulator import Simulator
from warpsoft.sim.trajectory import Trajectory
from warpsoft.sweep import sweep

__version__ = "0.1.0"

__all__ = [
    # the robot and its simulation
    "TetMesh", "Material", "Cable", "SoftRobot", "Simulator", "Trajectory", "batch", "trunk_robot",
    "softrobots_trunk", "sweep",
    # sensors (markers, cable encoders)
    "Marker", "CableLength",
    # linearisation, reduction, control
    "Equilibrium", "LinearModel", "Snapshots", "collect_snapshots", "Projection", "ReducedModel", "pod", "modal",
    "sobt", "design_controller", "Controller", "Certificate", "StateFeedback", "choose_eps", "lqr_gain",
    "open_loop_decay", "ParameterBox", "robust_design", "certify_robust", "design_observer", "certify_output_feedback",
    "kalman_observer", "OutputFeedback", "ObserverFeedback",
    "Region", "certified_region",
    # inverse statics, points of the body (effectors, markers)
    "inverse_statics", "InverseStaticsResult", "EmbeddedPoints", "embed_points",
    # subpackages and output modules
    "mesh", "solvers", "io", "usd", "metrics", "plots",
    # errors
    "WarpsoftError", "MeshError", "ModelError", "SimulationError", "ConvergenceError", "LMIInfeasible",
    "InvalidEps", "Undecided", "CertificateFailed", "ReductionError", "USDExportError", "MissingFolderError",
    "InvertedElementsError", "FileFormatError", "Unobservable",
    "__version__",
]
