"""TorchRL transforms: the constraint monitor, the action history and the augmentation vector.

Example:
    >>> from torchrl_fl.transforms import ActionHistory, AugmentationTransform, ConstraintMonitor
    >>> ActionHistory(k=4).k
    4
"""

from __future__ import annotations

from .action_mask import PartialResetActionMask
from .encoding import AugmentationTransform
from .history import ActionHistory
from .labels import AtariBreakoutRAMLabels, Labeler, MinAtarLabels, make_labeler
from .monitor import ConstraintMonitor
from .potential import POTENTIALS, PotentialShaping

__all__ = [
    "POTENTIALS",
    "ActionHistory",
    "AtariBreakoutRAMLabels",
    "AugmentationTransform",
    "ConstraintMonitor",
    "Labeler",
    "MinAtarLabels",
    "PartialResetActionMask",
    "PotentialShaping",
    "make_labeler",
]
