"""torchrl_fl: constrain the action sequences of TorchRL agents with formal languages.

Example:
    >>> from torchrl_fl import Constraint
    >>> c = Constraint.from_regex("no-left-spam", ".* l{4}", ["n", "f", "r", "l"], penalty=-10.0)
    >>> c.state_key
    ('constraints', 'no-left-spam', 'state')
"""

from __future__ import annotations

from importlib import metadata as _metadata

from torchrl_fl._lazy import lazy_attributes

try:
    __version__: str = _metadata.version("torchrl_fl")
except _metadata.PackageNotFoundError:  # pragma: no cover - run from a source tree
    __version__ = "0+unknown"

__all__ = [
    "ActionHistory",
    "ActionPartition",
    "ActionProjection",
    "AugmentationTransform",
    "Constraint",
    "ConstraintEnforcer",
    "ConstraintError",
    "ConstraintMask",
    "ConstraintMonitor",
    "ConstraintSet",
    "Labeler",
    "MissingKeyError",
    "PartialResetActionMask",
    "PotentialShaping",
    "TorchrlFLError",
    "__version__",
    "no_allowed_rule",
]


# Public names are loaded on first use, so that ``import torchrl_fl.automata``
# (pure Python + numpy) does not pull in torch through this package.
_LAZY = {
    "ActionHistory": ".transforms",
    "ActionPartition": ".automata",
    "ActionProjection": ".transforms",
    "AugmentationTransform": ".transforms",
    "Constraint": ".constraint",
    "ConstraintEnforcer": ".modules",
    "ConstraintError": ".constraint",
    "ConstraintMask": ".modules",
    "ConstraintMonitor": ".transforms",
    "ConstraintSet": ".transforms",
    "Labeler": ".transforms",
    "MissingKeyError": ".constraint",
    "no_allowed_rule": ".constraint",
    "PartialResetActionMask": ".transforms",
    "PotentialShaping": ".transforms",
    "TorchrlFLError": ".errors",
}


__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)
