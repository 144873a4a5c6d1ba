"""Gymnasium's MuJoCo games in the application: which ids they are, their envs, their constraints.

A *MuJoCo game* is a Gymnasium id whose entry point lives in
``gymnasium.envs.mujoco`` (``HalfCheetah-v5``, ``Reacher-v5``, ``Hopper-v5``, ...)
and whose action space is a one-dimensional ``Box`` (needs the ``mujoco`` extra:
``pip install torchrl_fl[mujoco]``). Its actions are continuous, so its
constraints are over an :class:`~torchrl_fl.automata.ActionPartition` of the
action box (the symbol of an action is its cell), built from the MuJoCo presets
(:func:`make_box_constraints`); the recipes train it with PPO (a ``TanhNormal``
actor) or SAC (:mod:`torchrl_fl.experiments.continuous`).

**The env** (:func:`box_base_env`): one ``GymEnv`` for ``num_envs=1``; several
are one ``GymWrapper`` around Gymnasium's ``SyncVectorEnv`` with its autoreset
disabled, so TorchRL resets exactly the envs that ended (``"_reset"``), a
monitor's ``full``-mode done included. Measured on HalfCheetah-v5 with 8 envs
(random actions, CPU time of one thread, 2,000 steps): 5,860 steps/s, against
2,430 for a ``SerialEnv`` of 8 ``GymEnv``; ``GymEnv(num_envs=8)`` runs
Gymnasium's asynchronous vector env with its own autoreset, which cannot take a
done that a transform injects (DESIGN.md, section 5), so it is not used.
Observations are cast to ``float32`` (``DoubleToFloat``); the reward is the
env's own; observations are normalized by the networks
(:class:`~torchrl_fl.experiments.continuous.MLPNetwork`), so the env is the same
in training and evaluation.

Example:
    >>> is_box_game("HalfCheetah-v5"), is_box_game("MinAtar/Breakout-v1")
    (True, False)
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import gymnasium
import numpy as np
from torchrl.envs import EnvBase, GymEnv, GymWrapper

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments.config import ConfigError
from torchrl_fl.experiments.flags import setting
from torchrl_fl.experiments.game_ids import is_box_game

__all__ = ["BoxSpace", "box_base_env", "box_space", "check_box_constraints", "check_box_game",
           "is_box_game", "make_box_constraints"]

class BoxSpace(NamedTuple):
    """The spaces of a MuJoCo game.

    Attributes:
        obs_dim: The size of one (flat) observation.
        low: The action box's lower bounds ``[D]`` (float64).
        high: The action box's upper bounds ``[D]`` (float64).
    """

    obs_dim: int
    low: np.ndarray
    high: np.ndarray


@functools.cache
def box_space(game: str) -> BoxSpace:
    """The observation size and action bounds of a MuJoCo game (made once per process).

    Raises:
        ConfigError: If ``game`` is no MuJoCo id, its MuJoCo bindings are missing, or its
            spaces are not a flat ``Box`` observation and a one-dimensional ``Box`` action.
    """
    if not is_box_game(game):
        raise ConfigError(f"{setting('game', game)} is not a Gymnasium MuJoCo id: expected an id "
                          "whose entry point is in gymnasium.envs.mujoco, e.g. 'HalfCheetah-v5'.")
    try:
        env = gymnasium.make(game)
    except (ImportError, gymnasium.error.DependencyNotInstalled) as err:
        raise ConfigError(f"{setting('game', game)} needs the MuJoCo bindings: pip install "
                          f"'torchrl_fl[mujoco]' ({err}).") from None
    try:
        obs, act = env.observation_space, env.action_space
    finally:
        env.close()
    if not isinstance(act, gymnasium.spaces.Box) or len(act.shape) != 1:
        raise ConfigError(f"{setting('game', game)} has the action space {act}: the continuous "
                          "recipes expect a one-dimensional Box.")
    if not isinstance(obs, gymnasium.spaces.Box) or len(obs.shape) != 1:
        raise ConfigError(f"{setting('game', game)} has the observation space {obs}: the "
                          "continuous recipes' MLPs expect a flat Box.")
    return BoxSpace(int(obs.shape[0]), act.low.astype(np.float64), act.high.astype(np.float64))


def check_box_game(game: str) -> None:
    """Check that ``game`` is a MuJoCo game the continuous recipes can train (see :func:`box_space`).

    Example:
        >>> check_box_game("HalfCheetah-v5")
        >>> check_box_game("CartPole-v1")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: game='CartPole-v1' is not a Gymnasium MuJoCo id: ...
    """  # noqa: E501
    box_space(game)


def make_box_constraints(game: str, names: Sequence[str], *, penalty: float,
                         reset: str) -> list[Constraint]:
    """The MuJoCo preset constraints ``names`` of ``game``, over their action partitions.

    Args:
        game: A MuJoCo id.
        names: Preset names (``"halfcheetah-dithering"``, ...).
        penalty: Shaping reward per violation.
        reset: Reset mode.

    Returns:
        One :class:`~torchrl_fl.constraint.Constraint` per name, checked against the
        game's action box (:func:`check_box_constraints`).

    Raises:
        ValueError: If a name is no preset for ``game``, or its partition does not fit the box.
    """
    constraints = [Constraint.from_preset(name, env=game, penalty=penalty, reset=reset)
                   for name in names]
    check_box_constraints(game, constraints)
    return constraints


def check_box_constraints(game: str, constraints: Sequence[Constraint]) -> None:
    """Refuse constraints that are not over a partition of ``game``'s action box.

    Raises:
        ConfigError: If a constraint's alphabet is not an
            :class:`~torchrl_fl.automata.ActionPartition` (a discrete alphabet on Box
            actions).
        AlphabetError: If a partition reads a dimension the box lacks or cuts it
            outside its bounds (:meth:`~torchrl_fl.automata.ActionPartition.check_space`).
    """
    from torchrl_fl.automata import ActionPartition

    space = box_space(game)
    for c in constraints:
        if not isinstance(c.alphabet, ActionPartition):
            raise ConfigError(
                f"Constraint {c.name!r} is over the discrete actions {c.alphabet.action_symbols}, "
                f"but {game!r} has Box actions of {len(space.low)} dimensions: expected a "
                "constraint over an ActionPartition (e.g. ActionPartition.sign(0)).")
        c.alphabet.check_space(space.low, space.high, f"constraint {c.name!r} on {game!r}")


def box_base_env(game: str, *, num_envs: int, device: str) -> EnvBase:
    """The per-game part of a MuJoCo stack: one ``GymEnv``, or a batch with exact partial resets."""
    if num_envs == 1:
        return GymEnv(game, device=device)
    vector = gymnasium.vector.SyncVectorEnv(
        [functools.partial(gymnasium.make, game)] * num_envs,
        autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    return GymWrapper(vector, device=device)
