"""Structure-preserving model reduction (paper section III-A): snapshots, the projection and the
reduced model it gives, and the reductors `pod`, `modal` and `sobt`."""
from warpsoft.errors import ReductionError
from warpsoft.reduction.projection import Projection, ReducedModel
from warpsoft.reduction.reductors import modal, pod, sobt
from warpsoft.reduction.snapshots import Excitation, Snapshots, chirp, collect_snapshots, step_release

__all__ = ["Snapshots", "collect_snapshots", "Excitation", "step_release", "chirp", "Projection", "ReducedModel",
           "pod", "modal", "sobt", "ReductionError"]
