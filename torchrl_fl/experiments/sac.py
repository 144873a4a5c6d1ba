"""The SAC learner: a ``TanhNormal`` actor, twin critics, a learned temperature, a replay buffer.

:class:`SACLearner` is what :func:`~torchrl_fl.experiments.training.train`'s loop
drives for ``algo="sac"`` (preset ``"sac-mujoco"``; ``torchrl-fl train --algo
sac``), on Gymnasium MuJoCo games (Box actions) only. Its networks
(:func:`~torchrl_fl.experiments.continuous.make_sac_agent`): a ``TanhNormal``
actor and a critic ``Q(obs, aug, action)``, both ``hidden_size`` x 2 ReLU MLPs
with the method's augmentation at their penultimate layer; TorchRL's ``SACLoss``
(version 2: no state-value network) makes the twin critics and their targets
from it (``num_qvalue_nets=2``, ``delay_qvalue``), learns the temperature
towards the target entropy ``-D``, and a ``SoftUpdate`` moves the targets by
``tau`` after each gradient step. One Adam (learning rate ``lr``) steps the
actor, critic and temperature losses together: ``SACLoss`` keeps their
gradients apart (the actor's loss reads detached critics, the critics' targets
are computed without gradient, the temperature's loss reads detached
log-probabilities), so this is the three optimizers of the reference
implementation with one learning rate.

**Schedule.** Every collected batch goes into the replay buffer (the loss's
keys only, ``buffer_size`` transitions); the first ``init_random_frames``
frames take uniformly random actions from the action box (a flag in the
policy, so worker processes follow it with the weights); once the buffer holds
``max(batch_size, min(init_random_frames, buffer_size))`` transitions, each
``train_every`` frames earn a gradient step on a uniform minibatch of
``batch_size`` (the DQN recipe's schedule and replay settings).

**Methods.** ``baseline``, the shaping methods (``no-augmentation``,
``dfa-onehot``, ``dfa-embedding``: the penalty in the env's reward, the DFA
states as input), the potentials (``potential=...``), ``lagrangian`` (the
sampled rewards priced ``r - lambda . cost`` with the multiplier of the update,
stepped on the violations per episode, as the DQN recipe does) and ``masked``
(the training env projects each action onto the allowed cells; the buffer
stores the policy's own action, the critics learn ``Q`` of the shielded env).
``action-history`` is refused on Box actions.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments import training
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.continuous import fit_observation_stats, make_sac_agent
from torchrl_fl.experiments.flags import setting
from torchrl_fl.experiments.training import EpisodeCostMultiplier, LossWindow

__all__ = ["SACLearner", "UniformStart", "greedy_actor", "learning_starts", "train"]

logger = logging.getLogger(__name__)

#: The losses ``SACLoss`` returns that are summed into one backward pass.
_LOSSES = ("loss_actor", "loss_qvalue", "loss_alpha")


class UniformStart(TensorDictModuleBase):
    """Overwrite ``"action"`` with a uniform sample of the action box while :attr:`active`.

    The collection policy's last module: :meth:`SACLearner.explore` turns it off
    after ``init_random_frames``. The flag is a buffer, so a worker's copy of the
    policy follows it with the weights.

    Args:
        spec: The env's unbatched action spec; ``rand(batch)`` gives one sample per env.
    """

    def __init__(self, spec) -> None:
        super().__init__()
        self.spec = spec
        self.in_keys, self.out_keys = ["action"], ["action"]
        self.register_buffer("active", torch.ones((), dtype=torch.bool))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Replace ``"action"`` by a uniform sample of the box while active; else pass it on."""
        if bool(self.active):
            action = tensordict.get("action")
            tensordict.set("action", self.spec.rand(action.shape[:-1]).to(action))
        return tensordict


def learning_starts(config: TrainConfig) -> int:
    """The buffer size at which learning starts.

    Example:
        >>> learning_starts(TrainConfig.from_preset("sac-mujoco", init_random_frames=500))
        500
    """
    dqn = config.dqn
    return max(dqn.batch_size, min(dqn.init_random_frames, dqn.buffer_size))


class SACLearner:
    """The SAC networks, loss, target updates, replay buffer, optimizer and schedule.

    Args:
        config: The run's settings (the common ones, ``config.sac``, and the replay
            settings of ``config.dqn``).
        env: The training env (its specs size the networks; a random rollout of it
            sets the networks' observation statistics).
        constraints: The env's constraints.
    """

    def __init__(self, config: TrainConfig, env: EnvBase,
                 constraints: list[Constraint]) -> None:
        self.config, self.settings, self.replay = config, config.sac, config.dqn
        agent = make_sac_agent(config, env, constraints)
        fit_observation_stats(env, [agent.actor, agent.qvalue])  # before the loss copies them
        self.q_actor = agent.q_actor
        self.start = UniformStart(env.full_action_spec_unbatched["action"].clone())
        self.policy = TensorDictSequential(agent.actor, self.start)
        self.loss = SACLoss(agent.actor, agent.qvalue, num_qvalue_nets=2, loss_function="l2",
                            alpha_init=self.settings.alpha_init,
                            action_spec=env.full_action_spec_unbatched["action"],
                            delay_qvalue=True)
        self.loss.make_value_estimator(gamma=config.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=self.settings.tau)
        #: The Lagrangian method's multiplier (``None`` for the others).
        self.costs = EpisodeCostMultiplier.for_method(config, constraints)
        self.stored = list(self.loss.in_keys)
        if self.costs is not None:
            self.stored += self.costs.cost_keys
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(self.replay.buffer_size,
                                                             device=config.device))
        self.params = list(self.loss.parameters())
        fused = torch.device(config.device).type in ("cpu", "cuda")
        self.optimizer = torch.optim.Adam(self.params, lr=config.lr, fused=fused)
        self.learn_after = learning_starts(config)
        self.updates, self.updates_due, self.learning = 0, 0.0, False
        self.losses = LossWindow()

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """Store the batch, step the multiplier, and run the updates earned so far."""
        data = data.reshape(-1)
        self.buffer.extend(data.select(*self.stored))
        if len(self.buffer) >= self.learn_after:
            new = data.numel() if self.learning else len(self.buffer) - self.learn_after
            self.updates_due += new / self.replay.train_every
            self.learning = True
        scalars = {} if self.costs is None else self.costs.update(data)
        n, size = int(self.updates_due), self.replay.batch_size
        if n:
            batches = self.buffer.sample(n * size)  # n uniform minibatches in one draw
            if self.costs is not None:  # the Lagrangian: r - lambda . cost
                batches = self.costs.price(batches)
            for batch in batches.split(size):
                self.losses.add(self.gradient_step(batch))
                self.target_updater.step()
            self.updates += n
            self.updates_due -= n
        return scalars

    def gradient_step(self, batch: TensorDictBase) -> torch.Tensor:
        """One update of the actor, critics and temperature on a minibatch; the loss, detached."""
        out = self.loss(batch)
        loss = sum(out[k] for k in _LOSSES)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.config.max_grad_norm)
        self.optimizer.step()
        return loss.detach()

    def explore(self, frames: int) -> None:
        """Random actions until ``init_random_frames`` frames are collected, then the actor's."""
        self.start.active.fill_(frames < self.replay.init_random_frames)

    def metrics(self) -> dict[str, float]:
        """The mean loss since the last call (no epsilon: NaN)."""
        return {"loss": self.losses.mean(), "epsilon": float("nan")}

    def state_dict(self) -> dict[str, Any]:
        """Counters, the loss (actor, critics, targets, temperature), optimizer, multiplier.

        The replay buffer too with ``checkpoint_buffer``.
        """
        state = {"updates": self.updates, "credit": self.updates_due,
                 "loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "multiplier": None if self.costs is None else self.costs.state_dict()}
        if self.replay.checkpoint_buffer and len(self.buffer):
            state["buffer"] = self.buffer.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state (without a buffer, learning waits for a refill)."""
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates, self.updates_due = int(state["updates"]), float(state["credit"])
        if self.costs is not None:
            self.costs.load_state_dict(state["multiplier"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])
            self.learning = len(self.buffer) >= self.learn_after


def greedy_actor(config: TrainConfig, env: EnvBase,
                 constraints: list[Constraint]) -> TensorDictModuleBase:
    """The greedy actor of a SAC run: the ``TanhNormal``'s deterministic sample."""
    return make_sac_agent(config, env, constraints).q_actor


def train(config: TrainConfig, **kwargs: Any) -> Path:
    """Train one SAC agent; resume its run folder's checkpoint if there is one.

    Args:
        config: The run's settings (``algo="sac"``, a MuJoCo game).
        **kwargs: ``progress``, ``resume``, ``callback``, as
            :func:`torchrl_fl.experiments.training.train` takes them.

    Returns:
        The run folder (its files: :mod:`~torchrl_fl.experiments.training`).

    Raises:
        ConfigError: If the config is not a SAC config, or as the loop's checks refuse it.
    """
    if config.algo != "sac":
        raise ConfigError(f"sac.train needs algo='sac', got {setting('algo', config.algo)}; "
                          "train through torchrl_fl.experiments.recipes.train to dispatch on it.")
    if config.total_frames <= learning_starts(config):
        logger.warning("%s <= %d (the buffer size at which learning starts): the run makes no "
                       "gradient update.", setting("total_frames", config.total_frames),
                       learning_starts(config))
    return training.train(config, SACLearner, **kwargs)
