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
from torchrl_fl.experiments.config import (
    TrainConfig,
    check_allows_actions,
    check_logger,
    constraint_spec,
    parse_actions,
)
from torchrl_fl.experiments.files import check_writable
from torchrl_fl.experiments.game_ids import game_alphabet, is_box_game

__all__ = [
    "alphabet_of",
    "check_destination",
    "check_distinct",
    "check_game_constraints",
    "check_jobs",
    "config_from",
    "custom_dfa",
    "output_files",
]


def check_game_constraints(game: str, constraints: Sequence[str],
                           actions: Sequence[str] | None = None) -> None:
    """Reject an unknown game or constraint, or a constraint that does not apply to the game.

    A preset goes through :func:`~torchrl_fl.automata.presets.check_applies`, the
    check that ``Constraint.from_preset``, ``make_constraints`` and study files run,
    with ``--game`` in its messages; a ``NAME=PATTERN`` regex is compiled over the
    game's alphabet (:func:`custom_dfa`). The alphabet is the game's action
    meanings, or ``actions`` (:func:`~torchrl_fl.experiments.game_ids.game_alphabet`).
    """
    def check(name: str, alphabet: Any = None) -> None:
        try:
            presets.check_applies(name, game, alphabet, option="--game")
        except ValueError as error:
            raise UsageError(str(error)) from None

    specs = [constraint_spec(entry) for entry in constraints]  # ConfigError: a bad NAME=
    if is_box_game(game):  # a MuJoCo game: presets over a partition of its action box
        from torchrl_fl.experiments.mujoco import make_box_constraints

        if not constraints:
            raise UsageError("Expected at least one constraint, got none.")
        for entry, (_, pattern) in zip(constraints, specs, strict=True):
            if pattern is not None:
                raise UsageError(f"Constraint {entry!r} is a regex over action names, but "
                                 f"{game!r} has Box actions: use its presets (over a partition "
                                 "of the action box).")
        try:
            make_box_constraints(game, constraints, penalty=0.0, reset="partial")
        except ValueError as error:
            raise UsageError(str(error)) from None
        return
    for name, pattern in specs:  # unknown names and other games' presets, before any env is made
        if pattern is None:
            check(name)
    if not constraints:
        raise UsageError("Expected at least one constraint, got none.")
    alphabet = alphabet_of(game, actions)
    for name, pattern in specs:
        if pattern is None:
            check(name, alphabet)
        else:
            custom_dfa(name, pattern, alphabet)


def alphabet_of(game: str | None, actions: Sequence[str] | None) -> Any:
    """The alphabet of ``--game`` (its action meanings, or ``--actions`` checked against it).

    With no game, ``actions`` alone is the alphabet.

    Raises:
        UsageError: If the game is unknown, its actions are not Discrete, ``actions``
            does not name each of them, or neither the env nor ``actions`` names them.
    """
    from torchrl_fl.automata import ActionAlphabet

    try:
        names = None if actions is None else parse_actions(actions)
        if game is None:
            return ActionAlphabet(names)
        return game_alphabet(game, names)  # ValueError naming the game, or the count
    except ValueError as error:
        raise UsageError(str(error)) from None


def custom_dfa(name: str, pattern: str, alphabet: Any) -> Any:
    """The DFA of a ``NAME=PATTERN`` constraint over ``alphabet``, checked as training checks it.

    Raises:
        UsageError: If the regex does not parse (with its position), names an action
            the alphabet lacks (listing the alphabet), or allows no action
            (:func:`~torchrl_fl.experiments.config.check_allows_actions`).
    """
    from torchrl_fl.automata import compile_regex

    try:
        dfa = compile_regex(pattern, alphabet.symbols)
    except ValueError as error:
        raise UsageError(f"Constraint {name!r}: {error}") from None
    try:
        check_allows_actions(name, pattern, dfa)
    except ValueError as error:
        raise UsageError(str(error)) from None
    return dfa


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
    check_game_constraints(config.game, tuple(config.constraints), config.actions)
    check_logger(config.output.log)  # its package, before anything is trained
    return config
