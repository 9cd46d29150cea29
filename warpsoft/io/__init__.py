"""Output: USD export of trajectories (`usd`), run metrics (`metrics`) and figures (`plots`)."""
from warpsoft.io import metrics, plots, usd

__all__ = ["usd", "metrics", "plots"]
