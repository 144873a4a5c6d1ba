"""Training objectives on the constraints' cost: the Lagrange multiplier and PPO-Lagrangian.

Names are loaded on first use: ``MULTIPLIER_METHODS`` (plain Python) without torch.

Example:
    >>> from torchrl_fl.objectives import LagrangeMultiplier
    >>> LagrangeMultiplier(budget=[0.5, 1.0]).num_constraints
    2
"""

from __future__ import annotations

from torchrl_fl._lazy import lazy_attributes

__all__ = ["MULTIPLIER_METHODS", "LagrangeMultiplier", "LagrangianError", "PPOLagrangianLoss"]

_LAZY = {
    "MULTIPLIER_METHODS": ".updates",
    "LagrangeMultiplier": ".lagrangian",
    "LagrangianError": ".lagrangian",
    "PPOLagrangianLoss": ".lagrangian",
}

__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)
