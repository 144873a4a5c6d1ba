"""The Lagrangian methods' multiplier in the recipes: updated from episode costs, priced in.

:class:`LagrangianPenalty` holds a :class:`~torchrl_fl.objectives.LagrangeMultiplier`
per run (one entry per constraint, budget ``cost_budget``) and serves both
recipes: after each collector batch, :meth:`~LagrangianPenalty.update` takes
one multiplier step from the violations per episode of the episodes that ended
in it; the DQN recipe trains on :meth:`~LagrangianPenalty.apply`'s reward
``r - lambda . c`` (the penalty is the multiplier times the cost, with the
multiplier of the update, not of the collection), and the PPO recipe gives the
multiplier to :class:`~torchrl_fl.objectives.PPOLagrangianLoss`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.objectives import LagrangeMultiplier

__all__ = ["LagrangianPenalty"]


class LagrangianPenalty:
    """A run's Lagrange multiplier, its updates and the penalized reward.

    Args:
        config: The run's settings (``cost_budget`` and the ``lagrange_*`` fields).
        constraints: The run's constraints (one multiplier each).
    """

    def __init__(self, config: TrainConfig, constraints: Sequence[Constraint]) -> None:
        self.multiplier = LagrangeMultiplier(
            config.cost_budget, num_constraints=len(constraints), method=config.lagrange_method,
            lr=config.lagrange_lr, ki=config.lagrange_lr, kp=config.lagrange_kp,
            kd=config.lagrange_kd).to(config.device)
        self.names = [c.name for c in constraints]
        self.count_keys = [("next", *c.count_key) for c in constraints]
        #: The per-step costs, in ``next``: what a replay buffer must store for :meth:`apply`.
        self.cost_keys = [("next", *c.violation_key) for c in constraints]

    @classmethod
    def from_config(cls, config: TrainConfig,
                    constraints: Sequence[Constraint]) -> LagrangianPenalty | None:
        """The penalty of a Lagrangian method, ``None`` for the others."""
        return cls(config, constraints) if get_method(config.method).lagrangian else None

    def update(self, data: TensorDictBase) -> torch.Tensor | None:
        """One multiplier step from a collected batch; ``None`` if no episode ended in it."""
        done = data.get(("next", "done")).reshape(-1)
        if not bool(done.any()):
            return None
        cost = torch.stack([data.get(k).reshape(-1)[done].float().mean()
                            for k in self.count_keys])
        return self.multiplier.update(cost)

    def apply(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` with ``("next", "reward")`` minus ``lambda . cost`` (one per constraint)."""
        reward = batch.get(("next", "reward"))
        lam = self.multiplier.value.to(reward.device, reward.dtype)
        cost = torch.cat([batch.get(k).reshape(*reward.shape[:-1], 1).to(reward.dtype)
                          for k in self.cost_keys], -1)
        batch.set(("next", "reward"), reward - (cost * lam).sum(-1, keepdim=True))
        return batch

    def log(self, logger_: Any, frames: int) -> None:
        """Write the multipliers to a TorchRL logger (``train/lagrange/<constraint>``)."""
        if logger_ is not None:
            for name, v in zip(self.names, self.multiplier.value.tolist(), strict=True):
                logger_.log_scalar(f"train/lagrange/{name}", v, step=frames)

    def state_dict(self) -> dict[str, Any]:  # noqa: D102
        return self.multiplier.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:  # noqa: D102
        self.multiplier.load_state_dict(state)
