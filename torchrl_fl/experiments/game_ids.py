"""Game ids as file name parts and as short names (in run folders, tables and figures).

Example:
    >>> slug("MinAtar/Breakout-v1"), short_game("MinAtar/Breakout-v1")
    ('MinAtar-Breakout-v1', 'Breakout')
"""

from __future__ import annotations

import re

__all__ = ["is_box_game", "short_game", "slug"]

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
