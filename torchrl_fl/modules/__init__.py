"""TorchRL modules: the constraint enforcer, Q-networks and DFA-state encoders.

Example:
    >>> from torchrl_fl.modules import ConstraintEnforcer, minatar_dqn
    >>> minatar_dqn(in_channels=4, num_actions=3).num_actions
    3
"""

from __future__ import annotations

from .encoders import (
    ActionHistoryEncoder,
    AugmentationModule,
    EmbeddingStateEncoder,
    OneHotStateEncoder,
)
from .enforcer import (
    ENFORCE_WHERE,
    LOOKAHEAD_MODES,
    ConstraintEnforcer,
    EnforcedActors,
    make_enforced_actors,
)
from .masking import MASK_DISTRIBUTIONS, ConstraintMask, masked_actor
from .networks import (
    AugmentedQNetwork,
    ImageInput,
    make_q_actor,
    minatar_dqn,
    mlp_dqn,
    nature_dqn,
)

__all__ = [
    "ENFORCE_WHERE",
    "LOOKAHEAD_MODES",
    "MASK_DISTRIBUTIONS",
    "ActionHistoryEncoder",
    "AugmentationModule",
    "AugmentedQNetwork",
    "ConstraintEnforcer",
    "ConstraintMask",
    "EmbeddingStateEncoder",
    "EnforcedActors",
    "ImageInput",
    "OneHotStateEncoder",
    "make_enforced_actors",
    "make_q_actor",
    "masked_actor",
    "minatar_dqn",
    "mlp_dqn",
    "nature_dqn",
]
