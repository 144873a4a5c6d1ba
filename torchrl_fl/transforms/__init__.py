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
from .monitor import ConstraintMonitor

__all__ = [
    "ActionHistory",
    "AugmentationTransform",
    "ConstraintMonitor",
    "PartialResetActionMask",
]
