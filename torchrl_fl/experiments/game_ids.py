"""Game ids as file name parts and as short names (in run folders, tables and figures).

Example:
    >>> slug("MinAtar/Breakout-v1"), short_game("MinAtar/Breakout-v1")
    ('MinAtar-Breakout-v1', 'Breakout')
"""

from __future__ import annotations

import re

__all__ = ["short_game", "slug"]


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

