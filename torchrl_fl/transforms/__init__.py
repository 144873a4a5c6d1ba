"""TorchRL transforms: constraint monitors (one, or a ConstraintSet), history, encoders, projection.

Example:
    >>> from torchrl_fl.transforms import ActionHistory, AugmentationTransform, ConstraintMonitor
    >>> ActionHistory(k=4).k
    4
"""

from __future__ import annotations

from torchrl_fl._lazy import lazy_attributes

from .action_mask import PartialResetActionMask
from .constraint_set import ConstraintSet
from .encoding import AugmentationTransform
from .history import ActionHistory
from .labels import Labeler, make_labeler
from .monitor import ConstraintMonitor
from .potential import POTENTIALS, PotentialShaping

__all__ = [
    "POTENTIALS",
    "ActionHistory",
    "ActionProjection",
    "AtariBreakoutRAMLabels",
    "AugmentationTransform",
    "ConstraintMonitor",
    "ConstraintSet",
    "Labeler",
    "MinAtarLabels",
    "PartialResetActionMask",
    "PotentialShaping",
    "make_labeler",
]

# The paper's labeling functions live with the games (torchrl_fl.games.labelers), which
# importing this package does not import: they are loaded on first use. So is the
# projection, which builds on torchrl_fl.modules (whose enforcer imports this package).
__getattr__, __dir__ = lazy_attributes(globals(), {
    **dict.fromkeys(("AtariBreakoutRAMLabels", "MinAtarLabels"), "torchrl_fl.games.labelers"),
    "ActionProjection": "torchrl_fl.transforms.projection",
})
