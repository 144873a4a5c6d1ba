"""Game ids: as file name parts and short names, their kind of actions, their action alphabet.

:func:`slug` and :func:`short_game` name games in run folders, tables and
figures; :func:`is_box_game` tells the MuJoCo games (Box actions) apart;
:func:`game_alphabet` gives any discrete Gymnasium env's action alphabet, from the
env's own action meanings (ALE, MinAtar) or from action names the user gives
(``actions=("left", "right")`` for ``CartPole-v1``), checked against the env's
``Discrete`` space. None of them imports torch.

Example:
    >>> slug("MinAtar/Breakout-v1"), short_game("MinAtar/Breakout-v1")
    ('MinAtar-Breakout-v1', 'Breakout')
    >>> game_alphabet("CartPole-v1", ("left", "right")).action_symbols
    ('left', 'right')
"""

from __future__ import annotations

import functools
import re
from collections.abc import Sequence
from typing import Any

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.flags import setting

__all__ = ["GameError", "discrete_action_count", "game_alphabet", "is_box_game", "short_game",
           "slug"]


class GameError(TorchrlFLError):
    """An env id that is not registered, or whose actions do not fit what was asked of them."""

_MUJOCO_ENTRY = "gymnasium.envs.mujoco"


def slug(game: str) -> str:
    """An env id as a file name part: every run of other characters becomes ``-``.

    Example:
        >>> slug("ALE/Breakout-v5")
        'ALE-Breakout-v5'
    """
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", game)


def short_game(game: str) -> str:
    """The game's name without namespace and version.

    Example:
        >>> short_game("MinAtar/SpaceInvaders-v1")
        'SpaceInvaders'
    """
    return re.sub(r"-v\d+$", "", game.rsplit("/", 1)[-1])



def is_box_game(game: str) -> bool:
    """Whether ``game`` is a registered Gymnasium MuJoCo id (the continuous-control games).

    ``ALE/`` and ``MinAtar/`` ids answer without importing gymnasium; any other id
    is looked up in gymnasium's registry (no env is made).

    Args:
        game: A gymnasium env id.

    Returns:
        ``True`` when Gymnasium registers ``game`` with an entry point in
        ``gymnasium.envs.mujoco``; ``False`` for any other id, registered or not.

    Example:
        >>> is_box_game("HalfCheetah-v5"), is_box_game("MinAtar/Breakout-v1")
        (True, False)
    """
    if not isinstance(game, str) or game.startswith(("ALE/", "MinAtar/")):
        return False
    import gymnasium

    try:
        spec = gymnasium.spec(game)
    except gymnasium.error.Error:
        return False
    entry = spec.entry_point if isinstance(spec.entry_point, str) else ""
    return entry.startswith(_MUJOCO_ENTRY)


@functools.cache
def _action_space(game: str) -> Any:
    """The action space of a registered Gymnasium id (the env is made once and closed)."""
    import gymnasium

    from torchrl_fl.games.envs import register_envs_for

    register_envs_for(game)  # an ALE or MinAtar id: its emulator, or an error naming the extra
    try:
        env = gymnasium.make(game)
    except gymnasium.error.Error as err:
        raise GameError(f"Unknown env id {game!r} ({err}): expected an id registered with "
                        "Gymnasium (gymnasium.pprint_registry() lists them).") from None
    try:
        return env.action_space
    finally:
        env.close()


def discrete_action_count(game: str) -> int | None:
    """The number of actions of a registered env with a ``Discrete`` action space.

    Args:
        game: A Gymnasium env id.

    Returns:
        ``n`` of its ``Discrete(n)`` action space, or ``None`` for any other space.

    Raises:
        GameError: If the id is not registered, or its space starts at an index other than 0.

    Example:
        >>> discrete_action_count("CartPole-v1"), discrete_action_count("Pendulum-v1")
        (2, None)
    """
    import gymnasium

    space = _action_space(game)
    if not isinstance(space, gymnasium.spaces.Discrete):
        return None
    if int(space.start) != 0:
        raise GameError(f"{game!r} has actions {space} starting at {int(space.start)}: "
                        "expected a Discrete space whose actions are numbered from 0.")
    return int(space.n)


def game_alphabet(game: str, actions: Sequence[str] | None = None) -> Any:
    """The action alphabet of a discrete game: its own action meanings, or the names given.

    Args:
        game: A Gymnasium env id with a ``Discrete`` action space.
        actions: One name (symbol) per action, in action order; ``None`` reads the
            env's own action meanings (ALE and MinAtar envs declare them).

    Returns:
        The :class:`~torchrl_fl.automata.ActionAlphabet`.

    Raises:
        GameError: If the id is not registered, its actions are not ``Discrete``,
            ``actions`` does not name exactly its ``n`` actions, or ``actions`` is
            ``None`` and the env declares no action meanings (the message says how
            many names to give).

    Example:
        >>> game_alphabet("CartPole-v1", ["l", "r", "x"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.game_ids.GameError: actions=('l', 'r', 'x') names 3 actions, ...
    """
    from torchrl_fl.automata import ActionAlphabet
    from torchrl_fl.automata.errors import AutomataError
    from torchrl_fl.games.envs import alphabet_for

    if actions is None and game.startswith(("ALE/", "MinAtar/")):
        return alphabet_for(game)  # the paper's games without an emulator; errors name the game
    count = discrete_action_count(game)
    if count is None:
        given = "" if actions is None else f"{setting('actions', tuple(actions))}: "
        raise GameError(f"{given}{game!r} has actions {_action_space(game)}: expected an env "
                        "with a Discrete action space (a MuJoCo game's Box actions take its "
                        "own presets, without action names).")
    if actions is None:
        try:
            return alphabet_for(game)
        except AutomataError:
            example = ",".join(f"a{i}" for i in range(count))
            raise GameError(f"Cannot read the action meanings of {game!r} (it declares none): "
                            f"give its {count} action names, e.g. {setting('actions', example)}."
                            ) from None
    actions = tuple(actions)
    if len(actions) != count:
        raise GameError(f"{setting('actions', actions)} names {len(actions)} actions, but "
                        f"{game!r} has {count} (Discrete({count})): expected {count} names.")
    return ActionAlphabet(actions)
