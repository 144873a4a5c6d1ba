"""The PPO learner: one shared network, GAE, the clipped PPO loss (or PPO-Lagrangian).

:class:`PPOLearner` is what :func:`~torchrl_fl.experiments.training.train`'s loop
drives for ``algo="ppo"`` (presets ``"ppo-minatar"`` and ``"ppo-atari"``;
``torchrl-fl train --algo ppo``); :func:`train` runs that loop with it. Its
networks (:func:`make_ppo_agent`): one shared network with the method's
augmentation at the penultimate layer
(:func:`~torchrl_fl.experiments.agents.network_for`, whose last layer gives the
logits, the state value and, for the Lagrangian, one cost value per constraint)
and a ``ProbabilisticActor``; the learner adds GAE, ``ClipPPOLoss`` (or
:class:`~torchrl_fl.objectives.PPOLagrangianLoss`) and Adam. Envs, collectors,
metrics, checkpoints, resuming and the run folder are the loop's, as for DQN.

**Methods.** The method's ``shaping`` adds the penalty to the reward, its
``augmentation`` feeds the network, its ``mask`` puts a
:class:`~torchrl_fl.modules.ConstraintMask` before the actor (masked PPO:
``MaskedCategorical``, the mask stored in the rollout so the loss recomputes the
log-probabilities under it), and its ``lagrangian`` trains with a learned
multiplier per constraint on the violations per episode, held to
``cost_budget`` (the multiplier is updated after each batch's updates from the
episodes that ended in it; logged as ``train/lagrange/<constraint>``).

**Schedule.** Each collector iteration yields ``frames_per_batch`` steps
(``num_envs`` envs per worker, ``frames_per_batch / (num_envs * max(num_workers, 1))``
steps each); with workers, the learner's weights (and the mask's tables) are sent to
them after each batch's updates and before the next batch is collected, so every
batch is on-policy: its stored log-probabilities and values are those of the
learner's current weights (a learned potential trains inside the envs, so it needs
``num_workers=0``). GAE is
computed on the whole batch (TorchRL's vectorized GAE), then ``ppo_epochs`` passes
over it in ``num_minibatches`` shuffled minibatches, each a gradient step (advantages
normalized per minibatch, gradient norm clipped to ``max_grad_norm``); with
``anneal_lr`` the learning rate decays linearly to 0 over ``total_frames``. Each
epoch gathers the batch once in a fresh random order and its minibatches are
consecutive slices of it (views, not copies): the same rows as indexing the batch
with each slice of the permutation.

**Compiling.** With ``config.compile`` the update's loss, its backward pass and the
gradient clipping run through ``torch.compile`` (compiled on the first minibatch;
the optimizer's fused Adam step stays eager: it is one kernel already, and a
compiled step would recompile for every annealed learning rate). The compiled
update computes the same values as the eager one within float tolerance; TorchRL's
loss, when compiled, also draws a sample for its entropy fallback, so the random
stream (and the minibatch order of later epochs) differs from an eager run's. On a
CPU the update's time is its convolution and matrix products, which compiling does
not speed up: ``benchmarks/bench_ppo.py --compile`` measures it.

**The loss** is TorchRL's ``ClipPPOLoss`` (or PPO-Lagrangian) on the modules
themselves (``functional=False``: no parameter swap per minibatch; and no explained
variance, which the recipe does not log); checkpoints keep
the functional loss's keys (``actor_network_params.*``), so checkpoints of either
kind load.

**Evaluation** loads the greedy actor (the argmax of the logits, the mode of
the policy) as a Q-value actor over the logits, so the evaluation protocol and
the enforcer apply to PPO agents unchanged.

**Box actions** (a Gymnasium MuJoCo game, preset ``"ppo-mujoco"``): the agent is
:func:`~torchrl_fl.experiments.continuous.make_box_ppo_agent`'s (a ``TanhNormal``
actor and a separate critic, 64x64 tanh MLPs whose observation statistics are set
from a random rollout when the learner is built); the loss, GAE, schedule and
checkpoints are the same. The ``masked`` method's env projects each action onto
the allowed cells (:class:`~torchrl_fl.ActionProjection`, a shield in the env):
the rollout keeps the policy's own action and the log-probability recorded when
it was sampled, which is what the loss recomputes (the ratio is that of the
shielded MDP; ``tests/experiments/test_mujoco.py`` checks the identity). With no
entropy bonus (``entropy_coef=0``, the MuJoCo setting) the loss does not estimate
the ``TanhNormal``'s entropy (it has no closed form: a sampled pass). The greedy
actor is the ``TanhNormal``'s deterministic sample.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import MaskedCategorical
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments import training
from torchrl_fl.experiments.agents import make_augmentation, network_for
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.continuous import (
    fit_observation_stats,
    is_box_action,
    make_box_ppo_agent,
)
from torchrl_fl.experiments.envs import is_atari
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.experiments.training import EpisodeCostMultiplier, LossWindow
from torchrl_fl.modules import make_q_actor, masked_actor
from torchrl_fl.objectives import PPOLagrangianLoss

__all__ = ["MASK_KEY", "PPOAgent", "PPOLearner", "greedy_actor", "make_ppo_agent", "train"]

#: Where the constraint mask is written for the actor (and stored in the rollout).
MASK_KEY = ("constraints", "actor_mask")


class _Split(nn.Module):
    """The shared network's last layer as logits ``[A]``, state value ``[1]``, cost values."""

    def __init__(self, num_actions: int) -> None:
        super().__init__()
        self.num_actions = num_actions

    def forward(self, out: torch.Tensor):
        a = self.num_actions
        return out[..., :a], out[..., a:a + 1], out[..., a + 1:]


class _Logits(nn.Module):
    """The shared network, logits only (the greedy actor evaluation loads)."""

    def __init__(self, network: nn.Module, num_actions: int) -> None:
        super().__init__()
        self.network, self.num_actions = network, num_actions

    def forward(self, obs: torch.Tensor, augmentation: torch.Tensor | None = None):
        out = self.network(obs) if augmentation is None else self.network(obs, augmentation)
        return out[..., :self.num_actions]


class _StoredValue(TensorDictModuleBase):
    """A critic that reads the values the actor's shared network wrote in the same pass.

    In the loss, the actor runs the whole shared network (logits, state value,
    cost values) on the minibatch; the critics read what it wrote, so one
    forward and one backward pass serve the policy, value and cost losses.
    """

    def __init__(self, key: str) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [key], [key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.get(self.in_keys[0], None) is None:
            raise ConfigError(f"{self.in_keys[0]!r} is missing: the PPO loss's critics read the "
                              "values the actor's network wrote; run the actor first.")
        return tensordict


class PPOAgent(NamedTuple):
    """The modules of a PPO run (all share one network).

    Attributes:
        q_actor: The greedy actor over the logits (a ``QValueActor``; what
            ``final.pt`` holds and evaluation loads).
        policy: The collection policy (masked for a ``mask`` method).
        loss_actor: The actor the loss rebuilds the distribution with: ``policy``'s
            ``ProbabilisticActor`` without the mask module, reading the mask stored in
            the rollout (the one each action was sampled under); it also writes the
            state value and cost values of the same pass, which the loss's critics read.
        critic: Writes ``"state_value"`` (what GAE reads).
        cost_critic: Writes ``"cost_value"`` ``[*B, n]`` (Lagrangian methods), else ``None``.
        collection_policy: What the training loop's collector runs: ``policy`` that
            also writes the state value (and cost values) of its pass, so GAE reads the
            rollout's values instead of running the network on the batch again.
            ``policy`` itself writes no value: TorchRL's GAE with a value network
            cannot take a rollout with values at the root only.
    """

    q_actor: TensorDictModuleBase
    policy: TensorDictModuleBase
    loss_actor: ProbabilisticActor
    critic: TensorDictModuleBase
    cost_critic: TensorDictModuleBase | None
    collection_policy: TensorDictModuleBase


def make_ppo_agent(config: TrainConfig, env, constraints) -> PPOAgent:
    """The actor, critics and greedy actor of a PPO run.

    Args:
        config: The run's settings (``method``, ``lookahead``, ``device``, ``compile`` and the
            augmentation's settings are read).
        env: An env from :func:`~torchrl_fl.experiments.envs.make_env` (its specs
            size the network).
        constraints: The env's constraints.

    Returns:
        A :class:`PPOAgent` (on Box actions, a MuJoCo game, the ``TanhNormal`` agent of
        :func:`~torchrl_fl.experiments.continuous.make_box_ppo_agent`).
    """
    if is_box_action(env):
        return make_box_ppo_agent(config, env, constraints)
    method = get_method(config.method)
    spec = env.full_action_spec_unbatched["action"]
    num_actions = int(spec.space.n)
    num_costs = len(constraints) if method.lagrangian else 0
    augmentation = make_augmentation(config, constraints, num_actions)
    aug_dim = 0 if augmentation is None else augmentation.out_features
    network = network_for(config, env, num_actions + 1 + num_costs, aug_dim)
    in_keys = ["observation"] + ([] if augmentation is None else ["augmentation"])
    modules = [] if augmentation is None else [augmentation]
    modules += [TensorDictModule(network, in_keys, ["ppo_out"]),
                TensorDictModule(_Split(num_actions), ["ppo_out"],
                                 ["logits", "state_value", "cost_value"])]
    common = TensorDictSequential(*modules).to(config.device)
    dist_in = {"logits": "logits", **({"mask": MASK_KEY} if method.mask else {})}
    dist = MaskedCategorical if method.mask else torch.distributions.Categorical
    # Compiled, TorchRL's loss also evaluates its sampled-entropy fallback, whose extra sample
    # dimension MaskedCategorical's cross-entropy log-probability cannot take (its
    # Categorical log-probability can; the two agree within float rounding).
    dist_kwargs = {"use_cross_entropy": False} if method.mask and config.compile else {}
    actor = ProbabilisticActor(
        TensorDictSequential(common, selected_out_keys=["logits"]), in_keys=dist_in, spec=spec,
        return_log_prob=True, distribution_class=dist, distribution_kwargs=dist_kwargs)
    loss_actor = ProbabilisticActor(common, in_keys=dist_in, spec=spec, return_log_prob=True,
                                    distribution_class=dist, distribution_kwargs=dist_kwargs)

    def masked(a):
        return masked_actor(a, list(constraints), lookahead=config.lookahead,
                            mask_key=MASK_KEY).to(config.device) if method.mask else a

    policy, collection_policy = masked(actor), masked(loss_actor)
    critic = TensorDictSequential(common, selected_out_keys=["state_value"])
    cost_critic = (TensorDictSequential(common, selected_out_keys=["cost_value"])
                   if method.lagrangian else None)
    q_actor = make_q_actor(_Logits(network, num_actions), spec, augmentation_module=augmentation)
    return PPOAgent(q_actor.to(config.device), policy, loss_actor, critic, cost_critic,
                    collection_policy)


class PPOLearner:
    """The PPO (or PPO-Lagrangian) loss, GAE, the optimizer and the multiplier.

    Args:
        config: The run's settings (the common ones, ``config.ppo``, ``config.lagrangian``).
        env: The training env (its specs size the network).
        constraints: The env's constraints.
    """

    def __init__(self, config: TrainConfig, env: EnvBase,
                 constraints: list[Constraint]) -> None:
        self.config, self.settings = config, config.ppo
        self.agent = make_ppo_agent(config, env, constraints)
        self.q_actor, self.policy = self.agent.q_actor, self.agent.collection_policy
        ppo = self.settings
        #: Box actions (a MuJoCo game): the TanhNormal agent, observation statistics set.
        self.box = is_box_action(env)
        if self.box:  # the networks' observation statistics, from a random rollout
            fit_observation_stats(env, [self.agent.loss_actor])
        common = dict(clip_epsilon=ppo.clip_epsilon, entropy_coeff=ppo.entropy_coef,
                      critic_coeff=ppo.value_coef, loss_critic_type="l2",
                      normalize_advantage=True, functional=False,
                      log_explained_variance=False)
        # A TanhNormal has no closed-form entropy: TorchRL's loss estimates it from a sample,
        # which costs a pass; with no bonus asked for, it is not computed.
        entropy = not (self.box and ppo.entropy_coef == 0)
        common["entropy_bonus"] = entropy
        #: The Lagrangian methods' multiplier (``None`` for the others).
        self.costs = EpisodeCostMultiplier.for_method(config, constraints)
        self.multiplier = None if self.costs is None else self.costs.multiplier
        # One pass of the shared network per minibatch: the loss's critics read the values
        # the actor wrote; GAE reads the real critics (checked in tests/experiments/test_ppo.py).
        if self.multiplier is not None:
            self.loss = PPOLagrangianLoss(
                self.agent.loss_actor, _StoredValue("state_value"), _StoredValue("cost_value"),
                self.multiplier, cost_keys=[c.violation_key for c in constraints],
                gamma=config.gamma, lmbda=ppo.gae_lambda, value_network=self.agent.critic,
                cost_value_network=self.agent.cost_critic, **common)
        else:
            self.loss = ClipPPOLoss(self.agent.loss_actor, _StoredValue("state_value"), **common)
        # GAE on the values stored in the rollout (the collection actor's pass, the same weights:
        # no update runs between collection and GAE) and the next observations' values.
        self.critic = self.agent.critic
        self.gae = GAE(gamma=config.gamma, lmbda=ppo.gae_lambda, value_network=None,
                       vectorized=True)
        if is_atari(config.game):
            self.loss.set_keys(done="end-of-life", terminated="end-of-life")
            self.gae.set_keys(done="end-of-life", terminated="end-of-life")
        # What a minibatch carries into the loss: its inputs, less the next step's (GAE has
        # used them), plus the advantage and the value target; indexing the whole rollout
        # (constraint states, counters, masks, next step) per minibatch costs more than the loss.
        keys = self.loss.tensor_keys
        self.minibatch_keys = [k for k in self.loss.in_keys if not _is_next(k)] + [
            keys.advantage, keys.value_target]
        if self.multiplier is not None:
            self.minibatch_keys += ["reward_advantage", "cost_advantage", "cost_value_target"]
        self.params = list(dict.fromkeys(self.loss.parameters()))
        fused = torch.device(config.device).type in ("cpu", "cuda")
        self.optimizer = torch.optim.Adam(self.params, lr=config.lr, eps=1e-5, fused=fused)
        self.updates, self.losses = 0, LossWindow()
        self.keys = ["loss_objective", "loss_critic"] + (["loss_entropy"] if entropy else []) + (
            ["loss_cost_critic"] if self.multiplier is not None else [])
        #: The loss, its gradient and the clipping of one minibatch (compiled with ``compile``).
        self.backward = torch.compile(self._backward) if config.compile else self._backward

    @torch.no_grad()
    def advantages(self, data: TensorDictBase) -> None:
        """Write the advantages and value targets of a rollout (the values stored or computed)."""
        value_key = self.gae.tensor_keys.value
        if self.multiplier is not None:  # its GAE runs the critics on both steps itself
            self.loss.compute_advantages(
                data.exclude(value_key, ("next", value_key), inplace=True))
            return
        if data.get(value_key, None) is None:  # a rollout of a policy that writes no value
            self._value(data)
        self._next_value(data)
        self.gae(data)

    def _value(self, td: TensorDictBase) -> None:
        key = self.gae.tensor_keys.value
        td.set(key, self.critic(td.select(*self.critic.in_keys)).get(key))

    def _next_value(self, data: TensorDictBase) -> None:
        """The next step's values: the following step's stored ones, where it is the same input.

        Within a trajectory the next observation is the following step's (the critic's
        inputs are compared, so this is exact); the critic runs only where a trajectory
        ends or the batch does.
        """
        key, nxt, in_keys = self.gae.tensor_keys.value, data.get("next"), self.critic.in_keys
        t, steps = data.ndim - 1, data.shape[-1]
        fresh = nxt.get(self.gae.tensor_keys.done).reshape(data.shape).clone()
        fresh[..., -1] = True
        carried = ~fresh[..., :-1]
        if not all((nxt.get(k).narrow(t, 0, steps - 1) == data.get(k).narrow(t, 1, steps - 1))
                   [carried].all() for k in in_keys):
            self._value(nxt)
            return
        value = data.get(key)
        next_value = torch.empty_like(value)
        next_value.narrow(t, 0, steps - 1).copy_(value.narrow(t, 1, steps - 1))
        next_value[fresh] = self.critic(nxt.select(*in_keys)[fresh]).get(key)
        nxt.set(key, next_value)

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """GAE on the batch, ``ppo_epochs`` passes of minibatch updates, then a multiplier step."""
        config, ppo = self.config, self.settings
        if ppo.anneal_lr:
            lr = config.lr * max(0.0, 1.0 - frames / config.total_frames)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        self.advantages(data)
        flat = data.reshape(-1).select(*self.minibatch_keys, strict=False)
        size = flat.numel() // ppo.num_minibatches
        for _ in range(ppo.ppo_epochs):
            shuffled = flat[torch.randperm(flat.numel(), device=flat.device)]
            for i in range(ppo.num_minibatches):
                self.step(shuffled[i * size:(i + 1) * size])
        return {} if self.costs is None else self.costs.update(data)

    def step(self, batch: TensorDictBase) -> torch.Tensor:
        """One gradient step on a minibatch; returns its (detached) total loss."""
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.backward(batch)
        self.optimizer.step()
        self.losses.add(loss)
        self.updates += 1
        return loss

    def _backward(self, batch: TensorDictBase) -> torch.Tensor:
        """The minibatch's total loss (detached), its gradients written and norm-clipped."""
        out = self.loss(batch)
        loss = sum(out[k] for k in self.keys)
        loss.backward()
        if self.config.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.config.max_grad_norm)
        return loss.detach()

    def explore(self, frames: int) -> None:
        """Nothing: the policy explores by sampling."""

    def metrics(self) -> dict[str, float]:
        """The mean loss since the last call (no epsilon: NaN)."""
        return {"loss": self.losses.mean(), "epsilon": math.nan}

    def state_dict(self) -> dict[str, Any]:
        """The counter, the loss's and optimizer's states and the multiplier's (or ``None``).

        The loss's entries are named as a functional TorchRL loss names them
        (``actor_network_params.*``), the names checkpoints have always had.
        """
        loss = {_renamed(k, _MODULE, _PARAMS): v for k, v in self.loss.state_dict().items()}
        return {"updates": self.updates, "loss": loss,
                "optimizer": self.optimizer.state_dict(),
                "multiplier": None if self.costs is None else self.costs.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state."""
        self.loss.load_state_dict(
            {_renamed(k, _PARAMS, _MODULE): v for k, v in state["loss"].items()})
        self.optimizer.load_state_dict(state["optimizer"])
        if self.costs is not None:
            self.costs.load_state_dict(state["multiplier"])
        self.updates = int(state["updates"])


def _is_next(key) -> bool:
    return isinstance(key, tuple) and key[0] == "next"


#: The actor's entries in the loss's state: a functional loss's names, the module's names.
_PARAMS, _MODULE = "actor_network_params.", "actor_network."


def _renamed(key: str, old: str, new: str) -> str:
    return new + key[len(old):] if key.startswith(old) else key


def greedy_actor(config: TrainConfig, env: EnvBase,
                 constraints: list[Constraint]) -> TensorDictModuleBase:
    """The greedy actor of a PPO run's network: a Q-value actor over the logits.

    On Box actions (a MuJoCo game), the ``TanhNormal`` actor's deterministic sample.
    """
    return make_ppo_agent(config, env, constraints).q_actor


def train(config: TrainConfig, **kwargs: Any) -> Path:
    """Train one PPO agent; resume its run folder's checkpoint if there is one.

    Args:
        config: The run's settings (``algo="ppo"``).
        **kwargs: ``progress``, ``resume``, ``callback``, as
            :func:`torchrl_fl.experiments.training.train` takes them.

    Returns:
        The run folder (its files: :mod:`~torchrl_fl.experiments.training`).

    Raises:
        ConfigError: If the config is not a PPO config, uses ``enforce_train`` or a
            learned potential with worker processes, the checkpoint's config differs outside
            :data:`~torchrl_fl.experiments.config.RESUMABLE_FIELDS`, or the device
            or logger is not available (all before any file is written).

    Example:
        >>> import tempfile
        >>> config = TrainConfig.from_preset(
        ...     "ppo-minatar", total_frames=64, num_envs=2, frames_per_batch=32,
        ...     num_minibatches=2, log="none", output_dir=tempfile.mkdtemp())
        >>> run_dir = train(config)
        >>> sorted(p.name for p in run_dir.iterdir())
        ['checkpoint.pt', 'config.json', 'final.pt', 'metrics.csv']
    """
    if config.algo != "ppo":
        raise ConfigError(f"ppo.train needs algo='ppo', got algo={config.algo!r}; train through "
                          "torchrl_fl.experiments.recipes.train to dispatch on it.")
    if config.enforce_train:
        raise ConfigError("enforce_train=True is the DQN recipe's masked training; for PPO "
                          "use a method with the constraint mask.")
    return training.train(config, PPOLearner, **kwargs)
