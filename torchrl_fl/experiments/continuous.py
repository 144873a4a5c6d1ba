"""The networks of the continuous-control recipes: MLPs, ``TanhNormal`` actors, twin critics.

The PPO learner (:mod:`~torchrl_fl.experiments.ppo`) on a MuJoCo game builds
its agent with :func:`make_box_ppo_agent`, the SAC learner
(:mod:`~torchrl_fl.experiments.sac`) with :func:`make_sac_agent`. Both act with
a ``ProbabilisticActor`` over a ``TanhNormal`` distribution bounded by the
action spec's box (``loc`` and ``scale`` from ``NormalParamExtractor``); its
greedy form (:func:`greedy_box_actor`: the distribution's deterministic sample,
``tanh`` of the Normal's mean scaled to the box) is what checkpoints hold as
``model`` and evaluation loads.

**Networks** are :class:`MLPNetwork`: the observation, normalized, through
hidden layers; the method's augmentation (the DFA states one-hot or embedded,
:func:`~torchrl_fl.experiments.agents.make_augmentation`) is concatenated to
the input of the last hidden layer (the penultimate layer, as in the paper's
Figure 2). PPO: separate actor and critic, 64x64 tanh, orthogonal
initialization (gain sqrt(2), 0.01 for the actor's output, 1 for the critic's),
as CleanRL's ``ppo_continuous_action``; the critic also gives one cost value
per constraint for the Lagrangian. SAC: ``config.sac.hidden_size`` x 2 ReLU; each
critic reads the observation and the action.

**Observation normalization.** Each network holds the mean and standard
deviation of the observations as buffers and normalizes its input with them;
:func:`fit_observation_stats` sets them once, before training, from a random
rollout of :data:`OBS_STATS_FRAMES` frames of the training env (the
``ObservationNorm`` recipe of TorchRL's MuJoCo examples, with the statistics
in the networks rather than in the env): they are in every state dict, so
checkpoints keep them, a resumed run restores them, evaluation envs need no
statistics of their own, and SAC's critics, which TorchRL's loss runs as a
vmapped stack, carry them as plain buffers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import torch
from tensordict.nn import (
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.envs import EnvBase, ExplorationType
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments.agents import make_augmentation
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.methods import get_method

__all__ = ["OBS_STATS_FRAMES", "PPO_HIDDEN", "BoxSACAgent", "MLPNetwork",
           "fit_observation_stats", "greedy_box_actor", "is_box_action", "make_box_ppo_agent",
           "make_sac_agent"]

#: Random frames (summed over the envs) whose observations set the networks' statistics.
OBS_STATS_FRAMES: int = 4096
#: The PPO actor's and critic's hidden layers (the standard MuJoCo PPO settings).
PPO_HIDDEN: tuple[int, ...] = (64, 64)


def is_box_action(env: EnvBase) -> bool:
    """Whether the env's ``"action"`` is continuous (a ``Bounded``/``Unbounded`` float spec)."""
    spec = env.full_action_spec_unbatched["action"]
    return spec.domain == "continuous"


class MLPNetwork(nn.Module):
    """An MLP on normalized observations, its augmentation at the penultimate layer.

    ``out = W_L act(... act(W_2 [act(W_1 [norm(obs), action]), aug]))``: the
    observation is normalized as ``(obs - loc) / scale`` with the buffers
    ``obs_loc`` and ``obs_scale`` (0 and 1 until :func:`fit_observation_stats`), an
    action (for critics, ``action_dim > 0``) is concatenated to it at the input,
    and the augmentation (``aug_dim > 0``) to the input of the last hidden layer.

    Args:
        obs_dim: Observation size.
        out_features: Output size.
        hidden: Hidden layer widths (at least one).
        activation: Activation after each hidden layer.
        aug_dim: Augmentation size (0: none).
        action_dim: Action size read at the input (0: none).
        output_gain: Orthogonal gain of the last layer (``None``: PyTorch's default
            initialization for every layer).

    Raises:
        ConfigError: If a size is not a positive int (``aug_dim`` and
            ``action_dim`` may be 0).

    Example:
        >>> net = MLPNetwork(3, 2, aug_dim=4)
        >>> net(torch.zeros(5, 3), torch.ones(5, 4)).shape
        torch.Size([5, 2])
    """

    def __init__(self, obs_dim: int, out_features: int, *, hidden: Sequence[int] = PPO_HIDDEN,
                 activation: type[nn.Module] = nn.Tanh, aug_dim: int = 0, action_dim: int = 0,
                 output_gain: float | None = 1.0) -> None:
        super().__init__()
        hidden = tuple(hidden)
        for name, value, low in (("obs_dim", obs_dim, 1), ("out_features", out_features, 1),
                                 ("aug_dim", aug_dim, 0), ("action_dim", action_dim, 0),
                                 *((f"hidden[{i}]", h, 1) for i, h in enumerate(hidden))):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"MLPNetwork {name}={value!r} must be an int >= {low}.")
        if not hidden:
            raise ConfigError("MLPNetwork needs at least one hidden layer; got hidden=().")
        self.obs_dim, self.aug_dim, self.action_dim = obs_dim, aug_dim, action_dim
        self.register_buffer("obs_loc", torch.zeros(obs_dim))
        self.register_buffer("obs_scale", torch.ones(obs_dim))
        widths = [obs_dim + action_dim, *hidden]
        layers = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            extra = aug_dim if i == len(hidden) - 1 else 0  # the last hidden layer's input
            layers.append(nn.Linear(a + extra, b))
        self.hidden = nn.ModuleList(layers)
        self.activation = activation()
        self.out = nn.Linear(hidden[-1], out_features)
        if output_gain is not None:
            for layer in self.hidden:
                nn.init.orthogonal_(layer.weight, math.sqrt(2.0))
                nn.init.zeros_(layer.bias)
            nn.init.orthogonal_(self.out.weight, output_gain)
            nn.init.zeros_(self.out.bias)

    def forward(self, obs: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        """The output for ``obs``, then the augmentation (if ``aug_dim``), then the action.

        Raises:
            ConfigError: If the number of inputs does not match ``aug_dim``/``action_dim``.
        """
        expected = int(self.aug_dim > 0) + int(self.action_dim > 0)
        if len(inputs) != expected:
            raise ConfigError(
                f"MLPNetwork(aug_dim={self.aug_dim}, action_dim={self.action_dim}) takes the "
                f"observation and {expected} more input(s), got {len(inputs)}.")
        aug = inputs[0] if self.aug_dim else None
        x = (obs - self.obs_loc) / self.obs_scale
        if self.action_dim:
            x = torch.cat([x, inputs[-1].to(x.dtype)], -1)
        last = len(self.hidden) - 1
        for i, layer in enumerate(self.hidden):
            if i == last and aug is not None:
                x = torch.cat([x, aug.to(x.dtype).expand(*x.shape[:-1], -1)], -1)
            x = self.activation(layer(x))
        return self.out(x)


class _Split(nn.Module):
    """A critic's output as the state value ``[*B, 1]`` and the cost values ``[*B, n]``."""

    def forward(self, out: torch.Tensor):
        return out[..., :1], out[..., 1:]


def _spec_box(env: EnvBase):
    spec = env.full_action_spec_unbatched["action"]
    if spec.domain != "continuous" or len(spec.shape) != 1:
        raise ConfigError(f"The continuous recipes act on a flat Box action, got the spec "
                          f"{type(spec).__name__} of shape {tuple(spec.shape)}.")
    space = getattr(spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ConfigError("The continuous recipes' TanhNormal actor needs a bounded action spec "
                          f"(Bounded), got {type(spec).__name__}.")
    return spec, low, high


def _obs_dim(env: EnvBase) -> int:
    shape = env.observation_spec["observation"].shape[len(env.batch_size):]
    if len(shape) != 1:
        raise ConfigError(f"The continuous recipes' MLPs read flat observations, got shape "
                          f"{tuple(shape)}.")
    return int(shape[0])


def _actor(modules: list, spec, low, high, *, return_log_prob: bool,
           deterministic: bool = False) -> ProbabilisticActor:
    kwargs = {"default_interaction_type": ExplorationType.DETERMINISTIC} if deterministic else {}
    return ProbabilisticActor(
        TensorDictSequential(*modules, selected_out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high}, return_log_prob=return_log_prob,
        **kwargs)


def _policy_modules(config: TrainConfig, env: EnvBase, constraints: Sequence[Constraint],
                    hidden: Sequence[int], activation: type[nn.Module],
                    output_gain: float | None):
    """The augmentation module (or ``None``), the actor's modules, their in-keys, sizes."""
    spec, low, high = _spec_box(env)
    obs_dim, action_dim = _obs_dim(env), int(spec.shape[-1])
    augmentation = make_augmentation(config, constraints, 0)
    aug_dim = 0 if augmentation is None else augmentation.out_features
    in_keys = ["observation"] + ([] if augmentation is None else ["augmentation"])
    net = MLPNetwork(obs_dim, 2 * action_dim, hidden=hidden, activation=activation,
                     aug_dim=aug_dim, output_gain=output_gain)
    modules = ([] if augmentation is None else [augmentation]) + [
        TensorDictModule(net, in_keys, ["actor_out"]),
        TensorDictModule(NormalParamExtractor(), ["actor_out"], ["loc", "scale"])]
    return augmentation, modules, in_keys, (spec, low, high), (obs_dim, action_dim, aug_dim)


def greedy_box_actor(config: TrainConfig, env: EnvBase,
                     constraints: Sequence[Constraint]) -> ProbabilisticActor:
    """The greedy actor of a continuous run: the ``TanhNormal``'s deterministic sample.

    Its parameters are named as in the actor the run trained (``PPO``'s or ``SAC``'s),
    so a checkpoint's ``model`` loads into it.
    """
    if config.algo == "sac":
        return make_sac_agent(config, env, constraints).q_actor
    return make_box_ppo_agent(config, env, constraints).q_actor


def make_box_ppo_agent(config: TrainConfig, env: EnvBase, constraints: Sequence[Constraint]):
    """The PPO agent of a MuJoCo game (a :class:`~torchrl_fl.experiments.ppo.PPOAgent`).

    The actor (64x64 tanh, ``TanhNormal``) and the critic (64x64 tanh: the state
    value and, for the Lagrangian, one cost value per constraint) are separate
    networks on the same augmentation; the loss's actor runs both, so the loss's
    critics read the values of its pass, as for the discrete recipes.

    Args:
        config: The run's settings (``method`` and the augmentation's settings).
        env: A MuJoCo env from :func:`~torchrl_fl.experiments.envs.make_env`.
        constraints: The env's constraints.
    """
    from torchrl_fl.experiments.ppo import PPOAgent

    method = get_method(config.method)
    augmentation, actor_modules, in_keys, (spec, low, high), (obs_dim, _, aug_dim) = \
        _policy_modules(config, env, constraints, PPO_HIDDEN, nn.Tanh, 0.01)
    num_costs = len(constraints) if method.lagrangian else 0
    critic_net = MLPNetwork(obs_dim, 1 + num_costs, hidden=PPO_HIDDEN, aug_dim=aug_dim,
                            output_gain=1.0)
    critic_modules = [TensorDictModule(critic_net, in_keys, ["critic_out"]),
                      TensorDictModule(_Split(), ["critic_out"], ["state_value", "cost_value"])]
    aug = [] if augmentation is None else [augmentation]
    both = TensorDictSequential(*actor_modules, *critic_modules).to(config.device)
    actor_only = actor_modules
    policy = _actor(actor_only, spec, low, high, return_log_prob=True)
    loss_actor = ProbabilisticActor(both, in_keys=["loc", "scale"], spec=spec,
                                    distribution_class=TanhNormal,
                                    distribution_kwargs={"low": low, "high": high},
                                    return_log_prob=True)
    critic = TensorDictSequential(*aug, *critic_modules, selected_out_keys=["state_value"])
    cost_critic = (TensorDictSequential(*aug, *critic_modules, selected_out_keys=["cost_value"])
                   if method.lagrangian else None)
    q_actor = _actor(actor_only, spec, low, high, return_log_prob=False, deterministic=True)
    return PPOAgent(q_actor.to(config.device), policy.to(config.device), loss_actor, critic,
                    cost_critic, loss_actor)


class BoxSACAgent(NamedTuple):
    """The modules of a SAC run.

    Attributes:
        actor: The ``TanhNormal`` actor the loss trains (it samples in collection).
        qvalue: One critic, ``Q(obs, aug, action)`` into ``"state_action_value"``
            (``SACLoss`` makes the twin and the targets from it).
        q_actor: The greedy actor (shares ``actor``'s parameters; checkpoints' ``model``).
    """

    actor: ProbabilisticActor
    qvalue: TensorDictModuleBase
    q_actor: ProbabilisticActor


def make_sac_agent(config: TrainConfig, env: EnvBase,
                   constraints: Sequence[Constraint]) -> BoxSACAgent:
    """The SAC actor and critic of a MuJoCo game (``config.sac.hidden_size`` x 2, ReLU).

    Args:
        config: The run's settings.
        env: A MuJoCo env from :func:`~torchrl_fl.experiments.envs.make_env`.
        constraints: The env's constraints.
    """
    width = config.sac.hidden_size
    augmentation, actor_modules, in_keys, (spec, low, high), (obs_dim, action_dim, aug_dim) = \
        _policy_modules(config, env, constraints, (width, width), nn.ReLU, None)
    q_net = MLPNetwork(obs_dim, 1, hidden=(width, width), activation=nn.ReLU, aug_dim=aug_dim,
                       action_dim=action_dim, output_gain=None)
    aug = [] if augmentation is None else [augmentation]
    qvalue = TensorDictSequential(
        *aug, TensorDictModule(q_net, [*in_keys, "action"], ["state_action_value"]),
        selected_out_keys=["state_action_value"]).to(config.device)
    actor = _actor(actor_modules, spec, low, high, return_log_prob=False).to(config.device)
    q_actor = _actor(actor_modules, spec, low, high, return_log_prob=False, deterministic=True)
    return BoxSACAgent(actor, qvalue, q_actor.to(config.device))


@torch.no_grad()
def fit_observation_stats(env: EnvBase, modules: Iterable[nn.Module], *,
                          frames: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Set every :class:`MLPNetwork`'s observation statistics from a random rollout of ``env``.

    The env plays ``frames`` random actions (its action spec's uniform samples,
    summed over its batch; partial resets as episodes end); each dimension's
    mean and standard deviation (at least ``1e-2``, so constant dimensions stay
    finite) become ``obs_loc`` and ``obs_scale`` of every network found in
    ``modules``.

    Args:
        env: The training env.
        modules: Modules holding the networks (searched with ``modules()``).
        frames: Random frames to draw (``None``: :data:`OBS_STATS_FRAMES`).

    Returns:
        ``(mean, std)``.

    Raises:
        ConfigError: If no :class:`MLPNetwork` is found.
    """
    networks = [m for module in modules for m in module.modules() if isinstance(m, MLPNetwork)]
    if not networks:
        raise ConfigError("fit_observation_stats found no MLPNetwork to set.")
    frames = OBS_STATS_FRAMES if frames is None else frames
    steps = max(1, -(-frames // max(1, env.batch_size.numel())))
    data = env.rollout(steps, break_when_any_done=False)
    obs = data.get("observation").reshape(-1, networks[0].obs_dim).double()
    mean, std = obs.mean(0), obs.std(0).clamp_min(1e-2)
    for net in networks:
        net.obs_loc.copy_(mean.to(net.obs_loc))
        net.obs_scale.copy_(std.to(net.obs_scale))
    return mean.float(), std.float()

