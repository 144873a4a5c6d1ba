"""Training objectives on the constraints' cost: the Lagrange multiplier and PPO-Lagrangian.

Example:
    >>> from torchrl_fl.objectives import LagrangeMultiplier
    >>> LagrangeMultiplier(budget=[0.5, 1.0]).num_constraints
    2
"""

from __future__ import annotations

from .lagrangian import MULTIPLIER_METHODS, LagrangeMultiplier, LagrangianError, PPOLagrangianLoss

__all__ = ["MULTIPLIER_METHODS", "LagrangeMultiplier", "LagrangianError", "PPOLagrangianLoss"]
