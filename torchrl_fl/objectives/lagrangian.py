"""Lagrangian training on the constraints' cost: a learned multiplier and PPO-Lagrangian.

A constrained MDP asks for the best return subject to ``J_c <= d``, where
``J_c`` is the expected cost per episode (here: violations per episode, one
entry per constraint) and ``d`` is the budget. Lagrangian methods maximize
``J_r - lambda * (J_c - d)`` over the policy and minimize it over
``lambda >= 0``:

- :class:`LagrangeMultiplier` holds ``lambda`` (one per constraint) and
  updates it from the episode costs it is given, by projected gradient ascent
  (``lambda <- max(0, lambda + lr * (J_c - d))``) or with the PID rule of
  Stooke, Achiam and Abbeel (2020), which damps the oscillations of plain
  ascent: ``lambda = max(0, kp * e + I + kd * max(0, J_c - J_c_prev))`` with
  ``e = J_c - d`` and ``I <- max(0, I + ki * e)``.
- :class:`PPOLagrangianLoss` is TorchRL's ``ClipPPOLoss`` with a separate cost
  critic: GAE on the cost gives ``A_c`` (per constraint), GAE on the reward
  ``A_r``, and the policy is trained on ``A_r - sum_i lambda_i * A_c,i``; the
  cost critic is fit to the cost value targets.

For a value-based agent the same multiplier gives the penalty: train on
``r - lambda . c``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.objectives.updates import MULTIPLIER_METHODS

__all__ = ["MULTIPLIER_METHODS", "LagrangeMultiplier", "LagrangianError", "PPOLagrangianLoss"]

class LagrangianError(TorchrlFLError):
    """A Lagrangian setting or input is bad; the message names it and what was expected."""


def _nonnegative(name: str, value: float) -> float:
    value = float(value)
    if not value >= 0.0 or value == float("inf"):
        raise LagrangianError(f"{name}={value!r} must be a finite number >= 0.")
    return value


class LagrangeMultiplier(nn.Module):
    """A learned Lagrange multiplier per constraint, never below zero.

    Args:
        budget: The cost budget per episode ``d`` (violations per episode): one
            number for every constraint, or one per constraint; each ``>= 0``.
        num_constraints: How many constraints (taken from ``budget`` when it is
            a sequence).
        method: ``"gradient"`` (projected gradient ascent) or ``"pid"``.
        lr: The ascent step of ``"gradient"``.
        kp: The PID proportional gain.
        ki: The PID integral gain.
        kd: The PID derivative gain (on increases of the cost only).
        init: The initial multiplier (``>= 0``).

    Raises:
        LagrangianError: If a budget is below zero, a gain negative, or the
            method unknown.

    Example:
        >>> m = LagrangeMultiplier(budget=1.0, lr=0.5)
        >>> m.update(3.0).tolist(), m.update(0.0).tolist(), m.update(0.0).tolist()
        ([1.0], [0.5], [0.0])
    """

    def __init__(
        self,
        budget: float | Sequence[float],
        *,
        num_constraints: int | None = None,
        method: str = "gradient",
        lr: float = 0.05,
        kp: float = 0.1,
        ki: float = 0.01,
        kd: float = 0.0,
        init: float = 0.0,
    ) -> None:
        super().__init__()
        budgets = [budget] if isinstance(budget, (int, float)) else list(budget)
        if not budgets:
            raise LagrangianError("budget must be a number or a non-empty sequence of them.")
        for i, b in enumerate(budgets):
            if isinstance(b, bool) or not isinstance(b, (int, float)):
                raise LagrangianError(f"budget[{i}]={b!r} must be a number >= 0.")
            if not b >= 0 or b == float("inf"):
                raise LagrangianError(
                    f"budget={b!r} is below zero (or not finite): expected a cost budget >= 0 "
                    "per episode (0 asks for no violation at all)."
                )
        if num_constraints is not None:
            if len(budgets) == 1:
                budgets = budgets * num_constraints
            elif len(budgets) != num_constraints:
                raise LagrangianError(f"{len(budgets)} budgets for num_constraints="
                                      f"{num_constraints}: expected one, or one per constraint.")
        if method not in MULTIPLIER_METHODS:
            raise LagrangianError(f"method={method!r} is not a multiplier update; expected one "
                                  f"of {MULTIPLIER_METHODS}.")
        self.method = method
        self.lr, self.kp = _nonnegative("lr", lr), _nonnegative("kp", kp)
        self.ki, self.kd = _nonnegative("ki", ki), _nonnegative("kd", kd)
        n = len(budgets)
        self.register_buffer("budget", torch.tensor(budgets, dtype=torch.float32))
        self.register_buffer("value", torch.full((n,), _nonnegative("init", init)))
        self.register_buffer("integral", torch.full((n,), float(init)))
        self.register_buffer("previous_cost", torch.full((n,), float("nan")))

    @property
    def num_constraints(self) -> int:
        """The number of multipliers."""
        return self.value.numel()

    def update(self, episode_cost: float | Sequence[float] | torch.Tensor) -> torch.Tensor:
        """One multiplier step from the mean cost per episode ``J_c``.

        Args:
            episode_cost: The mean cost per episode of the episodes that ended
                since the last update, one number per constraint (or one for
                all). Call only when some episode ended.

        Returns:
            The new multiplier ``[n]`` (a copy).

        Raises:
            LagrangianError: If the cost has the wrong size or is not finite.
        """
        cost = torch.as_tensor(episode_cost, dtype=torch.float32, device=self.value.device)
        cost = cost.reshape(-1)
        if cost.numel() == 1:
            cost = cost.expand(self.num_constraints)
        if cost.numel() != self.num_constraints or not bool(cost.isfinite().all()):
            raise LagrangianError(
                f"episode_cost={cost.tolist()} must be {self.num_constraints} finite number(s), "
                "one per constraint."
            )
        error = cost - self.budget
        if self.method == "gradient":
            self.value.copy_((self.value + self.lr * error).clamp_min(0.0))
        else:
            self.integral.copy_((self.integral + self.ki * error).clamp_min(0.0))
            rise = torch.nan_to_num(cost - self.previous_cost, nan=0.0).clamp_min(0.0)
            self.value.copy_((self.kp * error + self.integral + self.kd * rise).clamp_min(0.0))
        self.previous_cost.copy_(cost)
        return self.value.clone()

    def extra_repr(self) -> str:  # noqa: D102
        return f"method={self.method!r}, budget={self.budget.tolist()}"


class PPOLagrangianLoss(ClipPPOLoss):
    """Clipped PPO on the advantage ``A_r - lambda * A_c``, with a separate cost critic.

    :meth:`compute_advantages` (called by :meth:`forward` when the batch has
    no ``"cost_advantage"``; call it once on the whole rollout, ``[*B, T]``,
    before splitting it into minibatches) writes

    - ``"reward_advantage"``, ``"value_target"``: GAE on the reward with the
      reward critic (the loss's own value estimator);
    - ``"cost_advantage"``, ``"cost_value_target"``: ``[*B, T, n]``, GAE on the
      costs with the cost critic, per constraint;
    - ``"advantage"``: ``A_r - sum_i lambda_i * A_c,i``, with ``lambda`` read
      from ``multiplier`` (no gradient).

    Both GAEs are TorchRL's vectorized ones (one pass over the rollout, no loop
    over time).

    The output adds ``"loss_cost_critic"`` (the cost critic's squared error,
    times ``critic_coeff``, 1 if None) and ``"lagrange_multiplier"``. The cost
    critic runs on the tensordict the reward critic runs on, after the actor,
    so critics that only read values the actor's shared network wrote (one
    forward pass for the three heads) work; the advantages are then estimated
    with ``value_network`` and ``cost_value_network``, which compute them.

    Args:
        actor_network: The (masked or not) probabilistic actor.
        critic_network: The reward critic, writing ``"state_value"``.
        cost_critic: The cost critic, writing ``cost_value_key`` ``[*B, n]``.
        multiplier: The :class:`LagrangeMultiplier` (``n`` constraints).
        cost_keys: The per-step cost of each constraint, in ``next`` (e.g.
            ``("constraints", name, "violation")``, read as float), in the
            multiplier's order.
        cost_value_key: Where ``cost_critic`` writes its values.
        gamma: Discount of both GAEs.
        lmbda: GAE lambda of both.
        value_network: The network the reward GAE reads (default: ``critic_network``).
        cost_value_network: The network the cost GAE reads (default: ``cost_critic``).
        **kwargs: ``ClipPPOLoss`` arguments.

    Raises:
        LagrangianError: If the number of cost keys is not the multiplier's.
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        critic_network: TensorDictModuleBase,
        cost_critic: TensorDictModuleBase,
        multiplier: LagrangeMultiplier,
        *,
        cost_keys: Sequence[NestedKey],
        cost_value_key: NestedKey = "cost_value",
        gamma: float = 0.99,
        lmbda: float = 0.95,
        value_network: TensorDictModuleBase | None = None,
        cost_value_network: TensorDictModuleBase | None = None,
        **kwargs,
    ) -> None:
        cost_keys = list(cost_keys)
        if len(cost_keys) != multiplier.num_constraints:
            raise LagrangianError(
                f"{len(cost_keys)} cost key(s) {cost_keys} for a multiplier of "
                f"{multiplier.num_constraints} constraint(s): expected one key per constraint."
            )
        super().__init__(actor_network, critic_network, **kwargs)
        self.make_value_estimator(gamma=gamma, lmbda=lmbda, vectorized=True)
        self.cost_critic = cost_critic
        self.multiplier = multiplier
        self.cost_keys = cost_keys
        self.cost_value_key = cost_value_key
        self.cost_gamma, self.cost_lmbda = float(gamma), float(lmbda)
        self._cost_coeff = 1.0 if kwargs.get("critic_coeff") is None else kwargs["critic_coeff"]
        self.reward_gae = (None if value_network is None
                           else GAE(gamma=gamma, lmbda=lmbda, value_network=value_network,
                                    vectorized=True))
        self.cost_value_network = cost_critic if cost_value_network is None else cost_value_network
        self._cost_loss: torch.Tensor | None = None

    def _costs(self, tensordict: TensorDictBase) -> torch.Tensor:
        columns = []
        for key in self.cost_keys:
            cost = tensordict.get(("next", *((key,) if isinstance(key, str) else key)), None)
            if cost is None:
                raise LagrangianError(
                    f"The cost {('next', key)!r} is missing from the batch: expected the "
                    "per-step cost of each constraint (a ConstraintMonitor writes "
                    "('constraints', name, 'violation'), or its cost_key)."
                )
            columns.append(cost.reshape(*tensordict.shape, 1).to(torch.float32))
        return torch.cat(columns, -1)

    @torch.no_grad()
    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the reward, cost and combined advantages (see the class docstring).

        Args:
            tensordict: A rollout ``[*B, T]`` (time last) with ``next``.

        Returns:
            ``tensordict``, updated.

        Raises:
            LagrangianError: If a cost key is missing.
        """
        costs = self._costs(tensordict)
        keys = self.tensor_keys  # done and terminated as set_keys chose (e.g. end-of-life)
        if self.reward_gae is None:
            self.value_estimator(tensordict, params=self._cached_critic_network_params_detached,
                                 target_params=self.target_critic_network_params)
        else:
            self.reward_gae.set_keys(done=keys.done, terminated=keys.terminated,
                                     advantage=keys.advantage, value_target=keys.value_target,
                                     value=keys.value, reward=keys.reward)
            self.reward_gae(tensordict)
        reward_adv = tensordict.get(self.tensor_keys.advantage)
        critic = self.cost_value_network
        value = critic(tensordict.select(*critic.in_keys).clone()).get(self.cost_value_key)
        next_value = critic(
            tensordict.get("next").select(*critic.in_keys).clone()).get(self.cost_value_key)
        n = costs.shape[-1]
        done = tensordict.get(("next", keys.done)).reshape(*tensordict.shape, 1).expand_as(costs)
        terminated = tensordict.get(("next", keys.terminated)).reshape(*tensordict.shape, 1)
        cost_adv, cost_target = vec_generalized_advantage_estimate(
            self.cost_gamma, self.cost_lmbda, value.reshape(costs.shape),
            next_value.reshape(costs.shape), costs, done=done,
            terminated=terminated.expand_as(costs))
        lam = self.multiplier.value.to(cost_adv.device)
        tensordict.set("reward_advantage", reward_adv)
        tensordict.set("cost_advantage", cost_adv)
        tensordict.set("cost_value_target", cost_target)
        tensordict.set(self.tensor_keys.advantage,
                       reward_adv - (cost_adv * lam.expand(n)).sum(-1, keepdim=True))
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The clipped PPO losses on the combined advantage, plus the cost critic's loss."""
        if tensordict.get("cost_advantage", None) is None:
            tensordict = self.compute_advantages(tensordict.clone(False))
        self._cost_loss = None
        out = super().forward(tensordict)  # its loss_critic also computes the cost critic's
        out.set("loss_cost_critic", self._cost_loss)
        out.set("lagrange_multiplier", self.multiplier.value.detach().clone())
        return out

    def loss_critic(self, tensordict: TensorDictBase):
        """The reward critic's loss (``ClipPPOLoss``'s), and the cost critic's beside it."""
        out = super().loss_critic(tensordict)
        pred = self.cost_critic(tensordict).get(self.cost_value_key, None)
        if pred is None:
            raise LagrangianError(f"The cost critic wrote no {self.cost_value_key!r} "
                                  "(cost_value_key).")
        target = tensordict.get("cost_value_target")
        self._cost_loss = self._cost_coeff * (pred.reshape(target.shape) - target).pow(2).mean()
        return out
