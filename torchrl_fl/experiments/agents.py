"""The networks of a run: the Q-value actor, its exploration policy, the augmentation.

:func:`make_agent` builds what a method calls for on an env from
:func:`~torchrl_fl.experiments.envs.make_env`: the network (sized by the env's
specs: MinAtar's or the Nature DQN for Atari frames), the augmentation module
that feeds the automaton state or the action history to it, the Q-value actor,
and, when the method or ``enforce_train`` masks, the enforced training actor.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.modules import EGreedyModule

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import check_observation, is_atari, make_constraints
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.modules import (
    make_enforced_actors,
    make_q_actor,
    minatar_dqn,
    mlp_dqn,
    nature_dqn,
)
from torchrl_fl.modules.encoders import ActionHistoryEncoder, AugmentationModule

__all__ = ["Agent", "make_agent", "make_augmentation", "network_for"]


class Agent(NamedTuple):
    """What :func:`make_agent` builds.

    Attributes:
        q_actor: The greedy, unmasked Q-value actor (what evaluation loads).
        policy: The collection policy: the training actor followed by
            ``EGreedyModule`` (masked when enforcing in training).
        value_network: ``DQNLoss``'s value network: ``q_actor``, or the
            :class:`~torchrl_fl.ConstraintEnforcer` around it when enforcing
            in training (masked targets).
    """

    q_actor: TensorDictModuleBase
    policy: TensorDictSequential
    value_network: TensorDictModuleBase


def network_for(config: TrainConfig, env: EnvBase, num_outputs: int, aug_dim: int):
    """The network for the env's observations.

    The Nature DQN for Atari frames, MinAtar's for its grids, an MLP
    (:func:`~torchrl_fl.modules.mlp_dqn`) for flat vectors: any other discrete
    Gymnasium env, e.g. ``CartPole-v1``.
    """
    obs_shape = env.observation_spec["observation"].shape[len(env.batch_size):]
    check_observation(config.game, obs_shape)
    if is_atari(config.game):
        return nature_dqn(num_outputs, aug_dim, in_channels=int(obs_shape[-3]))
    if len(obs_shape) == 1 and not config.game.startswith("MinAtar/"):
        return mlp_dqn(int(obs_shape[0]), num_outputs, aug_dim)
    return minatar_dqn(int(obs_shape[-1]), num_outputs, aug_dim)


def make_augmentation(config: TrainConfig, constraints: Sequence[Constraint],
                      num_actions: int) -> AugmentationModule | None:
    """The module writing the method's ``"augmentation"`` vector, or ``None`` if it has none.

    Args:
        config: The run's settings (``method``, ``history_k``, ``embedding_dim``, ``seed``).
        constraints: The env's constraints.
        num_actions: The env's number of actions.

    Returns:
        An :class:`~torchrl_fl.modules.AugmentationModule`, or ``None``.
    """
    kind = get_method(config.method).augmentation
    if kind is None:
        return None
    if kind == "history":
        return AugmentationModule({"action_history": ActionHistoryEncoder(num_actions,
                                                                          config.history_k)})
    kwargs = {"dim": config.embedding_dim, "seed": config.seed} if kind == "embedding" else {}
    return AugmentationModule.for_constraints(list(constraints), encoding=kind, **kwargs)


def make_agent(
    config: TrainConfig, env: EnvBase, constraints: Sequence[Constraint] | None = None
) -> Agent:
    """The networks of a run: Q-value actor, exploration policy, loss value network.

    ``baseline`` and ``no-augmentation`` use the plain network; ``action-history``
    feeds the one-hot of the last ``history_k`` actions, ``dfa-onehot`` the
    one-hot of each DFA state and ``dfa-embedding`` its node2vec embedding
    (``embedding_dim``, seeded with ``config.seed``) to the penultimate layer.
    With ``enforce_train`` the policy and the value network are the
    :class:`~torchrl_fl.ConstraintEnforcer` around the Q-value actor:
    epsilon-greedy explores only allowed actions and DQN targets maximize over
    allowed next actions.

    Args:
        config: The run's settings.
        env: An env from :func:`~torchrl_fl.experiments.envs.make_env` (its specs size the
            network).
        constraints: The env's constraints; defaults to ``make_constraints(config)``.

    Returns:
        An :class:`Agent` ``(q_actor, policy, value_network)``; all three share
        the Q-network's parameters.

    Example:
        >>> from torchrl_fl.experiments.envs import make_env
        >>> config = TrainConfig(method="dfa-onehot", enforce_train=True)
        >>> cs = make_constraints(config)
        >>> agent = make_agent(config, make_env(config.game, cs, method=config.method), cs)
        >>> type(agent.value_network).__name__
        'ConstraintEnforcer'
    """
    if constraints is None:
        constraints = make_constraints(config)
    action_spec = env.full_action_spec_unbatched["action"]
    num_actions = int(action_spec.space.n)
    augmentation = make_augmentation(config, constraints, num_actions)
    aug_dim = 0 if augmentation is None else augmentation.out_features
    network = network_for(config, env, num_actions, aug_dim).to(config.device)
    q_actor = make_q_actor(network, action_spec, augmentation_module=augmentation).to(
        config.device)
    train_actor, mask_key = q_actor, None
    if config.enforce_train or get_method(config.method).mask:
        actors = make_enforced_actors(q_actor, list(constraints), where="train",
                                      lookahead=config.lookahead)
        train_actor = actors.train_actor.to(config.device)  # its tables are built on the CPU
        mask_key = actors.exploration_mask_key
    # The env's batched spec: EGreedyModule then samples without expanding a spec per call.
    dqn = config.dqn
    egreedy = EGreedyModule(env.full_action_spec["action"].clone(),
                            eps_init=float(dqn.eps_start), eps_end=float(dqn.eps_end),
                            annealing_num_steps=dqn.eps_frames, action_mask_key=mask_key,
                            device=config.device)
    return Agent(q_actor, TensorDictSequential(train_actor, egreedy), train_actor)
