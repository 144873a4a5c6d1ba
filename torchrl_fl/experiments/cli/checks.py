"""Checks that several ``torchrl-fl`` commands run on their arguments before any work.

Each raises :class:`~torchrl_fl.experiments.cli.arguments.UsageError` (or the
:class:`~torchrl_fl.experiments.files.DestinationError` of an output path) with the
flag in its message, so a bad argument is one line and nothing is trained or written.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchrl_fl.automata import presets
from torchrl_fl.experiments.cli.arguments import UsageError
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.files import check_writable
from torchrl_fl.experiments.game_ids import is_box_game

__all__ = [
    "check_destination",
    "check_distinct",
    "check_game_constraints",
    "check_jobs",
    "config_from",
    "output_files",
]


def check_game_constraints(game: str, constraints: Sequence[str]) -> None:
    """Reject an unknown game or constraint, or a constraint that does not apply to the game.

    The check is :func:`~torchrl_fl.automata.presets.check_applies`, the one that
    ``Constraint.from_preset``, ``make_constraints`` and study files run, with
    ``--game`` in its messages.
    """
    def check(name: str, alphabet: Any = None) -> None:
        try:
            presets.check_applies(name, game, alphabet, option="--game")
        except ValueError as error:
            raise UsageError(str(error)) from None

    if is_box_game(game):  # a MuJoCo game: presets over a partition of its action box
        from torchrl_fl.experiments.mujoco import make_box_constraints

        if not constraints:
            raise UsageError("Expected at least one constraint, got none.")
        try:
            make_box_constraints(game, constraints, penalty=0.0, reset="partial")
        except ValueError as error:
            raise UsageError(str(error)) from None
        return
    for name in constraints:  # unknown names and other games' presets, before any env is made
        check(name)
    if not constraints:
        raise UsageError("Expected at least one constraint, got none.")
    alphabet = presets.alphabet_for(game)  # ValueError naming the game and listing games()
    for name in constraints:
        check(name, alphabet)


def check_destination(path: str | os.PathLike, what: str, *, folder: bool = False) -> Path:
    """Refuse an output path that cannot be created and written, before any work is done.

    Every command's destinations go through this one helper
    (:func:`~torchrl_fl.experiments.files.check_writable`, which tries the path
    and leaves no trace).

    Args:
        path: The file (or, with ``folder``, the folder) to be written.
        what: How the user gave it, for the message (``"-o/--output"``).
        folder: The path is a folder to create or write into, not a file.

    Returns:
        The path.

    Raises:
        DestinationError: If the path is empty, is a folder where a file is
            expected (or the reverse), lies under a file, or cannot be
            created or written.
    """
    return check_writable(path, what, folder=folder)


def output_files(json_path: Path) -> list[Path]:
    """The results JSON and the two CSV tables written next to it."""
    return [json_path, json_path.with_suffix(".csv"),
            json_path.with_name(json_path.stem + "_episodes.csv")]


def check_distinct(outputs: Sequence[tuple[Path, str]], inputs: Sequence[Path] = ()) -> None:
    """Refuse outputs that would overwrite one another or an input of the same command."""
    seen: dict[Path, str] = {p.resolve(): "the input" for p in inputs}
    for path, what in outputs:
        key = path.resolve()
        if key in seen:
            raise UsageError(f"{what} {str(path)!r} is also {seen[key]}: writing it would "
                             "overwrite that; expected distinct paths.")
        seen[key] = what


def check_jobs(jobs: Any) -> None:
    """Refuse a ``--jobs`` that is not an int >= 1."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise UsageError(f"--jobs must be an int >= 1, got {jobs!r}.")


def config_from(preset: str, overrides: dict[str, Any]) -> TrainConfig:
    """The preset's config with ``overrides``, its game and constraints checked."""
    config = TrainConfig.from_preset(preset, **overrides)  # ConfigError names a bad value
    check_game_constraints(config.game, tuple(config.constraints))
    return config
