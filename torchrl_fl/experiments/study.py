"""Study files: the :class:`Study` matrix, its cells and runs, and :func:`load_study`.

It reads and checks a study's settings
(every bad key or value raises :class:`StudyError` naming the file, the key
and what was expected) and expands the matrix into one :class:`Run` per game,
constraint, method and training seed. A game's constraints are presets or
``NAME=PATTERN`` regexes over its action names; a game whose env declares no
action meanings (``CartPole-v1``) names its actions in the study, as
``{"actions": [...], "constraints": [...]}``.

Example:
    >>> from torchrl_fl.experiments.study import Study
    >>> study = Study.from_dict({
    ...     "name": "demo", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"]},
    ...     "methods": ["baseline"], "train_seeds": [0, 1]})
    >>> [run.seed for run in study.runs()]
    [0, 1]
    >>> custom = Study.from_dict({
    ...     "name": "demo", "games": {"CartPole-v1": {
    ...         "actions": ["left", "right"], "constraints": ["no-dither=.* (left right){2}"]}},
    ...     "methods": ["baseline"], "train_seeds": [0]})
    >>> run, = custom.runs()
    >>> run.cell.constraint, run.config.constraints, run.config.actions
    ('no-dither', ('no-dither=.* (left right){2}',), ('left', 'right'))
"""

from __future__ import annotations

import difflib
import math
import os
import re
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_fl.automata import presets
from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.claims import CLAIMS
from torchrl_fl.experiments.config import (
    METHODS,
    PRESETS,
    ConfigError,
    TrainConfig,
    check_allows_actions,
    check_float,
    check_int,
    constraint_spec,
    parse_actions,
)
from torchrl_fl.experiments.files import read_json
from torchrl_fl.experiments.flags import flat_hints
from torchrl_fl.experiments.game_ids import game_alphabet, is_box_game, short_game, slug

__all__ = ["Cell", "Resources", "Run", "Study", "StudyError", "load_study"]

#: TrainConfig fields the sweep sets itself; a study may not override them.
_SET_BY_SWEEP = ("game", "constraints", "actions", "method", "seed", "output_dir", "run_name",
                 "preset")


class StudyError(TorchrlFLError):
    """A bad study file or setting; the message names the key, the value and what was expected."""


# --------------------------------------------------------------------------- the matrix


@dataclass(frozen=True)
class Cell:
    """One cell of the study: a game, one constraint, one method (several agents).

    Attributes:
        game: Env id.
        constraint: Constraint name: a preset's, or the ``NAME`` of a ``NAME=PATTERN`` regex.
        method: Training method.
    """

    game: str
    constraint: str
    method: str

    @property
    def panel(self) -> str:
        """The figure panel the cell belongs to: ``<game>__<constraint>``."""
        return f"{slug(self.game)}__{self.constraint}"

    @property
    def name(self) -> str:
        """``<game>__<constraint>__<method>``, e.g. ``...__no-2d-dithering__baseline``."""
        return f"{self.panel}__{self.method}"


@dataclass(frozen=True)
class Run:
    """One trained agent: a cell and a training seed, with its full training config.

    Attributes:
        cell: The cell.
        seed: Training seed.
        config: The training settings (preset, overrides, cell, seed, run folder).
    """

    cell: Cell
    seed: int
    config: TrainConfig

    @property
    def name(self) -> str:
        """The run folder name (``TrainConfig.name``)."""
        return self.config.name

    @property
    def run_dir(self) -> Path:
        """The run folder."""
        return Path(self.config.output.output_dir) / self.config.name


@dataclass(frozen=True)
class Resources:
    """What one agent asks of the machine that trains it (the ``"resources"`` study key).

    The Ray backend gives each agent's task these resources (Ray schedules it on a
    node that has them free); the local backend runs ``jobs`` agents at a time and
    reads none of them.

    Attributes:
        cpus: CPU cores per agent (Ray's ``num_cpus``; fractions allowed).
        gpus: GPUs per agent (Ray's ``num_gpus``; fractions share a GPU).
        memory_gb: Memory reserved per agent, in GiB (Ray's ``memory``; 0 reserves none).

    Example:
        >>> Resources(gpus=1).to_dict()
        {'cpus': 1.0, 'gpus': 1.0, 'memory_gb': 0.0}
    """

    cpus: float = 1.0
    gpus: float = 0.0
    memory_gb: float = 0.0

    def to_dict(self) -> dict[str, float]:
        """The study file's ``"resources"`` object."""
        return {"cpus": float(self.cpus), "gpus": float(self.gpus),
                "memory_gb": float(self.memory_gb)}


_RESOURCES = {"cpus": "CPU cores per agent (> 0, default 1)",
              "gpus": "GPUs per agent (>= 0, default 0)",
              "memory_gb": "memory reserved per agent in GiB (>= 0, default 0: none)"}


_KEYS: dict[str, str] = {
    "name": "study name (a plain folder name)",
    "description": "free text",
    "preset": f"training preset, one of {tuple(PRESETS)}",
    "games": "mapping of env id -> list of constraints (preset names or NAME=PATTERN "
             "regexes over the action names), or -> {\"actions\": [names], \"constraints\": "
             "[...]}",
    "methods": f"list of methods, of {METHODS}",
    "train_seeds": "list of distinct training seeds (ints >= 0)",
    "test_seeds": "list of distinct test seeds (ints >= 0)",
    "episodes": "episodes per test seed (int >= 1)",
    "max_steps": "step cap per evaluation episode (int >= 1)",
    "lookahead": "dead-end aware enforcer (true/false)",
    "eval_epsilon": "random-action probability in evaluation (0 = greedy)",
    "overrides": "TrainConfig fields on top of the preset, e.g. {\"total_frames\": 150000}",
    "runs_dir": "folder of the run folders (default runs/<name>)",
    "results_dir": "folder of the results (default results/<name>)",
    "docs_dir": "folder of the docs page that includes report.rst (default docs)",
    "device": "torch device (default cpu)",
    "claims": f"list of claims judged in the report, of {tuple(CLAIMS)} (default: none)",
    "resources": "what each agent asks of the Ray backend: {\"cpus\": 1, \"gpus\": 0, "
                 "\"memory_gb\": 0}",
}
_REQUIRED = ("name", "games", "methods", "train_seeds")


@dataclass(frozen=True)
class Study:
    """A study: the matrix to run, the evaluation protocol and where the files go.

    Build it with :func:`load_study` or :meth:`from_dict`, which check every
    value; the keys are those of the JSON file.

    Attributes:
        name: Study name (names the default folders).
        games: Env id -> the names of the constraints studied on it (one cell set per
            constraint): preset names, and the ``NAME`` of each ``NAME=PATTERN`` regex.
        methods: Training methods.
        train_seeds: Training seeds (one agent per cell and seed).
        test_seeds: Seeds of the evaluation envs.
        episodes: Episodes per test seed.
        max_steps: Step cap per evaluation episode.
        lookahead: Dead-end aware enforcer (else the paper's one-step rule).
        eval_epsilon: Random-action probability in evaluation (0: greedy, the paper).
        preset: Training preset.
        overrides: TrainConfig fields on top of the preset.
        runs_dir: Folder of the run folders.
        results_dir: Folder of the results.
        docs_dir: Folder of the docs page that includes ``report.rst`` (figure paths
            in the fragment are relative to it).
        device: Torch device.
        claims: Names of the claims (:data:`~torchrl_fl.experiments.claims.CLAIMS`) the
            report judges, in order; a study without a ``"claims"`` key judges none.
        resources: What each agent's task asks of the Ray backend (:class:`Resources`).
        description: Free text.
        source: Where the study was read from (for error messages).
        patterns: Env id -> ``{NAME: PATTERN}`` of its custom regex constraints.
        actions: Env id -> its action names, for the games whose study entry names them
            (the env's own action meanings otherwise).
    """

    name: str
    games: Mapping[str, tuple[str, ...]]
    methods: tuple[str, ...]
    train_seeds: tuple[int, ...]
    test_seeds: tuple[int, ...] = (0, 1, 2)
    episodes: int = 10
    max_steps: int = 10_000
    lookahead: bool = True
    eval_epsilon: float = 0.0
    preset: str = "minatar"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    runs_dir: str = ""
    results_dir: str = ""
    docs_dir: str = "docs"
    device: str = "cpu"
    claims: tuple[str, ...] = ()
    resources: Resources = Resources()
    description: str = ""
    source: str = "<study>"
    patterns: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    actions: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "<study>") -> Study:
        """Check a study's settings and build it.

        Args:
            data: The study's keys (see ``studies/minatar.json``).
            source: Named in error messages (the file it came from).

        Returns:
            The study; ``runs_dir`` and ``results_dir`` default to
            ``runs/<name>`` and ``results/<name>``.

        Raises:
            StudyError: For an unknown or missing key, or a bad value (the
                message names the file, the key and the value, and says what
                was expected).

        Example:
            >>> Study.from_dict({"name": "x", "games": {"MinAtar/Breakout-v1": ["nope"]},
            ...                  "methods": ["baseline"], "train_seeds": [0]})
            ... # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            torchrl_fl.experiments.study.StudyError: <study>: games['MinAtar/Breakout-v1']: ...
        """

        def bad(key: str, message: str) -> StudyError:
            return StudyError(f"{source}: {key}: {message}")

        _check_keys(data, source, bad)
        name = data["name"]
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise bad("name", f"{name!r} must be a plain folder name (letters, digits, "
                              "'_', '.', '-').")
        preset = data.get("preset", "minatar")
        if preset not in PRESETS:
            raise bad("preset", f"unknown preset {preset!r}; expected one of {tuple(PRESETS)}.")
        seeds = {k: _check_seeds(k, data[k], bad) for k in ("train_seeds", "test_seeds")
                 if k in data}
        games, patterns, actions = _check_games(data["games"], bad)
        study = cls(
            name=name, games=games, patterns=patterns, actions=actions,
            methods=_check_names("methods", data["methods"], METHODS, bad),
            train_seeds=seeds["train_seeds"], test_seeds=seeds.get("test_seeds", (0, 1, 2)),
            **_check_protocol(data, bad), preset=preset,
            overrides=_check_overrides(data.get("overrides", {}), preset, bad),
            runs_dir=data.get("runs_dir", f"runs/{name}"),
            results_dir=data.get("results_dir", f"results/{name}"),
            docs_dir=data.get("docs_dir", "docs"), device=data.get("device", "cpu"),
            claims=_check_claims(data.get("claims", []), bad),
            resources=_check_resources(data.get("resources", {}), bad),
            description=data.get("description", ""), source=source)
        if Path(study.results_dir).resolve() == Path(study.runs_dir).resolve():
            raise bad("results_dir", f"{study.results_dir!r} must differ from runs_dir: "
                                     "checkpoints never go with the results.")
        return study

    # ------------------------------------------------------------- expansion
    def cells(self) -> list[Cell]:
        """Every cell, game by game, constraint by constraint, method by method."""
        return [Cell(game, constraint, method) for game, constraints in self.games.items()
                for constraint in constraints for method in self.methods]

    def panels(self) -> list[tuple[str, str]]:
        """Every (game, constraint) pair, in study order."""
        return [(game, c) for game, constraints in self.games.items() for c in constraints]

    def runs(self, *, games: Iterable[str] | None = None) -> list[Run]:
        """Every run, in the order the sweep trains them.

        Panel by panel (game, then constraint), and within a panel seed by seed
        over every method, so the figures fill in one complete panel at a time.

        Args:
            games: Only these games (env ids or short names like ``"Breakout"``).

        Returns:
            The runs.

        Raises:
            StudyError: If a game in ``games`` is not in the study.
        """
        keep = self.select_games(games) if games is not None else list(self.games)
        return [self._run(Cell(game, constraint, method), seed)
                for game, constraint in self.panels() if game in keep
                for seed in self.train_seeds for method in self.methods]

    def select_games(self, games: Iterable[str]) -> list[str]:
        """The study's env ids named by ``games`` (ids, or short names such as ``Breakout``).

        Raises:
            StudyError: If a name matches no game of the study.
        """
        out = []
        for g in games:
            match = [k for k in self.games if g == k or g.lower() == short_game(k).lower()]
            if not match:
                short = [short_game(k) for k in self.games]
                raise StudyError(f"{self.source}: game {g!r} is not in the study; expected one "
                                 f"of {list(self.games)} (or {short}).")
            out += [m for m in match if m not in out]
        return out

    def entry(self, game: str, constraint: str) -> str:
        """The ``constraints`` entry of a cell's runs: the preset name, or ``NAME=PATTERN``.

        Example:
            >>> study = Study.from_dict({"name": "s", "games": {"MinAtar/Breakout-v1": [
            ...     "no-1d-dithering", "lr=.* l r"]}, "methods": ["baseline"], "train_seeds": [0]})
            >>> [study.entry("MinAtar/Breakout-v1", c) for c in study.games["MinAtar/Breakout-v1"]]
            ['no-1d-dithering', 'lr=.* l r']
        """
        pattern = self.patterns.get(game, {}).get(constraint)
        return constraint if pattern is None else f"{constraint}={pattern}"

    def _run(self, cell: Cell, seed: int) -> Run:
        config = TrainConfig.from_preset(
            self.preset, **{**self.overrides, "game": cell.game,
                            "constraints": (self.entry(cell.game, cell.constraint),),
                            "actions": self.actions.get(cell.game), "method": cell.method,
                            "seed": seed, "output_dir": self.runs_dir, "device": self.device})
        return Run(cell, seed, config)

    def protocol(self) -> dict[str, Any]:
        """The evaluation settings an agent file must have been written with."""
        return {"test_seeds": list(self.test_seeds), "episodes": self.episodes,
                "max_steps": self.max_steps, "lookahead": self.lookahead,
                "eval_epsilon": self.eval_epsilon, "enforcer": [False, True]}

    # ----------------------------------------------------------------- paths
    def agent_path(self, run: Run) -> Path:
        """``results_dir/agents/<run>.json``."""
        return Path(self.results_dir) / "agents" / f"{run.name}.json"

    def curve_path(self, run: Run) -> Path:
        """``results_dir/curves/<run>.csv``."""
        return Path(self.results_dir) / "curves" / f"{run.name}.csv"


#: How :meth:`Study.from_dict` reports a bad key: ``bad(key, message)``.
_BadKey = Callable[[str, str], StudyError]


def _check_keys(data: Any, source: str, bad: _BadKey) -> None:
    """Refuse data that is not a mapping, an unknown key, a missing one or a non-string text."""
    if not isinstance(data, Mapping):
        raise StudyError(f"{source}: expected a JSON object of study keys, got "
                         f"{type(data).__name__}.")
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise bad(unknown[0], f"unknown study key {unknown[0]!r}; expected some of "
                              f"{sorted(_KEYS)}.")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise bad(missing[0], f"missing study key {missing[0]!r} ({_KEYS[missing[0]]}).")
    for key in ("description", "runs_dir", "results_dir", "docs_dir", "device"):
        if key in data and not isinstance(data[key], str):
            raise bad(key, f"{data[key]!r} must be a string.")


def _check_protocol(data: Mapping[str, Any], bad: _BadKey) -> dict[str, Any]:
    """The evaluation settings given (episodes, max_steps, eval_epsilon, lookahead), checked."""
    protocol: dict[str, Any] = {}
    for key in ("episodes", "max_steps", "eval_epsilon"):
        if key not in data:
            continue
        try:
            if key == "eval_epsilon":
                check_float(key, data[key], low=0.0, high=1.0)
            else:
                check_int(key, data[key], low=1)
        except ConfigError as err:
            raise bad(key, str(err)) from None
        protocol[key] = float(data[key]) if key == "eval_epsilon" else data[key]
    if not isinstance(data.get("lookahead", True), bool):
        raise bad("lookahead", f"{data['lookahead']!r} must be true or false.")
    protocol["lookahead"] = data.get("lookahead", True)
    return protocol


def _check_overrides(overrides: Any, preset: str, bad: _BadKey) -> dict[str, Any]:
    """Check the TrainConfig overrides: names, the sweep's own fields, types, the whole config."""
    if not isinstance(overrides, Mapping):
        raise bad("overrides", f"{overrides!r} must be a mapping of TrainConfig fields.")
    hints = flat_hints(TrainConfig)
    for key, value in overrides.items():
        if key not in hints:
            close = difflib.get_close_matches(str(key), sorted(hints), n=1)
            raise bad(f"overrides.{key}", f"{key!r} is not a TrainConfig field"
                      + (f" (did you mean {close[0]!r}?)" if close else "")
                      + f"; expected some of {sorted(hints)}.")
        if key in _SET_BY_SWEEP:
            raise bad(f"overrides.{key}", f"{key!r} is set by the sweep for each run; "
                                          "expected it in the study's own keys.")
        _check_override(f"overrides.{key}", value, hints[key], bad)
    try:
        TrainConfig.from_preset(preset, **overrides)
    except ConfigError as err:
        # the override the message starts from (``name=value`` names it), if any
        found = [(m.start(), k) for k in overrides
                 if (m := re.search(rf"(?<![\w.]){re.escape(k)}=", str(err)))]
        key = min(found)[1] if found else ""
        raise bad(f"overrides.{key}" if key else "overrides", str(err)) from None
    return dict(overrides)


_GAME_KEYS = {"constraints": "list of preset names or NAME=PATTERN regexes",
              "actions": "list of action names, one per action of the env's Discrete space"}


def _check_games(games: Any, bad: _BadKey) -> tuple[
        dict[str, tuple[str, ...]], dict[str, dict[str, str]], dict[str, tuple[str, ...]]]:
    """The games' constraint names, their custom regexes and the action names given, checked."""
    if not isinstance(games, Mapping) or not games:
        raise bad("games", f"{games!r} must be a non-empty mapping of env id -> constraints.")
    names, patterns, actions = {}, {}, {}
    for game, value in games.items():
        key = f"games[{game!r}]"
        entries, given = _game_entry(key, value, bad)
        box = is_box_game(game)
        specs = _constraint_specs(key, entries, bad, box=box)
        if box:  # a MuJoCo game: its presets are over action partitions
            names[game] = _check_box_game(key, game, specs, given, bad)
            continue
        alphabet = _game_alphabet(key, game, given, bad)
        custom = {}
        for name, pattern in specs:  # the checks of from_preset, make_constraints and the CLI
            try:
                if pattern is None:
                    presets.check_applies(name, game, alphabet, option="games[]")
                else:
                    _check_regex(name, pattern, alphabet)
                    custom[name] = pattern
            except ValueError as error:
                raise bad(key, str(error)) from None
        names[game] = tuple(name for name, _ in specs)
        if custom:
            patterns[game] = custom
        if given is not None:
            actions[game] = given
    return names, patterns, actions


def _game_entry(key: str, value: Any, bad: _BadKey) -> tuple[Any, tuple[str, ...] | None]:
    """A game's constraint entries and its action names (checked), from a list or an object."""
    if not isinstance(value, Mapping):
        return value, None
    unknown = sorted(set(value) - set(_GAME_KEYS))
    if unknown:
        raise bad(f"{key}.{unknown[0]}", f"unknown key {unknown[0]!r}; expected "
                                         f"{sorted(_GAME_KEYS)} ({_GAME_KEYS}).")
    if "constraints" not in value:
        raise bad(key, f"missing key 'constraints'; expected a {_GAME_KEYS['constraints']}.")
    if "actions" not in value:
        return value["constraints"], None
    given = value["actions"]
    if isinstance(given, str) or not isinstance(given, Sequence) or not given:
        raise bad(f"{key}.actions", f"{given!r} must be a non-empty list of action names, "
                                    "one per action, e.g. [\"left\", \"right\"].")
    try:
        names = parse_actions(list(given))
    except ConfigError as error:
        raise bad(f"{key}.actions", str(error)) from None
    # Actions may share a name, as with --actions: the constraint then reads them as one symbol.
    return value["constraints"], names


def _constraint_specs(key: str, entries: Any, bad: _BadKey, *,
                      box: bool) -> list[tuple[str, str | None]]:
    """``(name, pattern)`` per entry: known presets and well-formed ``NAME=PATTERN``, distinct.

    A MuJoCo game (``box``) takes its presets only; others take any preset (whether
    it applies to the game is checked later) or a regex.
    """
    every = presets.names() + presets.state_conditioned_names() + presets.continuous_names()
    choices = tuple(dict.fromkeys(presets.continuous_names() if box else every))
    regex = "" if box else " or NAME=PATTERN (a regex over the game's action names)"
    if isinstance(entries, str) or not isinstance(entries, Sequence) or not entries:
        raise bad(key, f"{entries!r} must be a non-empty list of constraints: preset names from "
                       f"{choices}{regex}.")
    specs = []
    for entry in entries:
        try:
            name, pattern = constraint_spec(entry)
        except ConfigError as error:
            raise bad(key, str(error)) from None
        if pattern is None and name not in choices:
            raise bad(key, f"unknown name {name!r}; expected one of {choices}{regex}.")
        if pattern is not None and name in every:
            raise bad(key, f"Constraint {entry!r} is named like the preset {name!r}: expected "
                           "another name for the regex.")
        specs.append((name, pattern))
    given = [name for name, _ in specs]
    repeated = sorted({n for n in given if given.count(n) > 1})
    if repeated:
        raise bad(key, f"{list(entries)!r} names {repeated[0]!r} more than once; expected "
                       "distinct names.")
    return specs


def _check_box_game(key: str, game: str, specs: list[tuple[str, str | None]],
                    given: tuple[str, ...] | None, bad: _BadKey) -> tuple[str, ...]:
    """A MuJoCo game's presets (no regex, no action names: its actions are a box)."""
    from torchrl_fl.experiments.mujoco import make_box_constraints

    if given is not None:
        raise bad(f"{key}.actions", f"{list(given)!r} names discrete actions, but {game!r} has "
                                    "Box actions: expected no actions (its presets partition the "
                                    "action box themselves).")
    for name, pattern in specs:
        if pattern is not None:
            raise bad(key, f"Constraint {f'{name}={pattern}'!r} is a regex over action names, but "
                           f"{game!r} has Box actions: use its presets (over a partition of the "
                           "action box).")
    names = tuple(name for name, _ in specs)
    try:
        make_box_constraints(game, names, penalty=0.0, reset="partial")
    except ValueError as error:
        raise bad(key, str(error)) from None
    return names


def _game_alphabet(key: str, game: str, given: tuple[str, ...] | None, bad: _BadKey) -> Any:
    """The game's action alphabet: its env's action meanings, or the names given, checked."""
    try:
        return game_alphabet(game, given)
    except ValueError as error:
        if given is not None:
            raise bad(f"{key}.actions", str(error)) from None
        hint = ("" if "action meanings" not in str(error) else
                f" In a study file, expected {key} = {{\"actions\": [one name per action], "
                "\"constraints\": [...]}.")
        raise bad(key, f"{error}{hint}") from None


def _check_regex(name: str, pattern: str, alphabet: Any) -> None:
    """Compile a ``NAME=PATTERN`` regex over the alphabet, checked as training checks it."""
    from torchrl_fl.automata import compile_regex

    try:
        dfa = compile_regex(pattern, alphabet.symbols)
    except ValueError as error:
        raise StudyError(f"Constraint {name!r}: {error}") from None
    check_allows_actions(name, pattern, dfa)


def _check_claims(names: Any, bad: Callable[[str, str], StudyError]) -> tuple[str, ...]:
    if isinstance(names, str) or not isinstance(names, Sequence):
        raise bad("claims", f"{names!r} must be a list of claim names from {tuple(CLAIMS)}.")
    for name in names:
        if name not in CLAIMS:
            raise bad("claims", f"unknown claim {name!r}; expected one of {tuple(CLAIMS)}.")
    if len(set(names)) != len(names):
        raise bad("claims", f"{list(names)!r} lists a claim twice; expected distinct names.")
    return tuple(names)


def _check_resources(value: Any, bad: Callable[[str, str], StudyError]) -> Resources:
    if not isinstance(value, Mapping):
        raise bad("resources", f"{value!r} must be a mapping with some of {sorted(_RESOURCES)}.")
    unknown = sorted(set(value) - set(_RESOURCES))
    if unknown:
        raise bad(f"resources.{unknown[0]}", f"unknown resource {unknown[0]!r}; expected some "
                                             f"of {sorted(_RESOURCES)}.")
    out = {}
    for key, what in _RESOURCES.items():
        if key not in value:
            continue
        number = value[key]
        low_open = key == "cpus"
        if (isinstance(number, bool) or not isinstance(number, int | float)
                or not math.isfinite(number) or number < 0 or (low_open and number == 0)):
            raise bad(f"resources.{key}", f"{number!r} must be a number {'>' if low_open else '>='}"
                                          f" 0; expected {what}.")
        out[key] = float(number)
    return Resources(**out)


def _check_override(key: str, value: Any, hint: Any,
                    bad: Callable[[str, str], StudyError]) -> None:
    """Check a TrainConfig override against the field's type; no NaN or infinity passes."""
    args = typing.get_args(hint)
    if type(None) in args:
        if value is None:
            return
        hint = next(a for a in args if a is not type(None))
    if isinstance(value, float) and not math.isfinite(value):
        raise bad(key, f"{value!r} must be a finite number.")
    if hint is bool:
        ok, want = isinstance(value, bool), "true or false"
    elif hint is int:
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an int"
    elif hint is float:
        ok, want = isinstance(value, int | float) and not isinstance(value, bool), "a number"
    elif hint is str:
        ok, want = isinstance(value, str), "a string"
    elif typing.get_origin(hint) is tuple:
        ok = isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)
        want = "a list of strings"
    else:
        return
    if not ok:
        raise bad(key, f"{value!r} must be {want} (got {type(value).__name__}).")


def _check_names(key: str, values: Any, choices: Sequence[str],
                 bad: Callable[[str, str], StudyError]) -> tuple[str, ...]:
    if isinstance(values, str) or not isinstance(values, Sequence) or not values:
        raise bad(key, f"{values!r} must be a non-empty list of names from {tuple(choices)}.")
    for v in values:
        if v not in choices:
            raise bad(key, f"unknown name {v!r}; expected one of {tuple(choices)}.")
    if len(set(values)) != len(values):
        raise bad(key, f"{list(values)!r} lists a name twice; expected distinct names.")
    return tuple(values)


def _check_seeds(key: str, values: Any, bad: Callable[[str, str], StudyError]) -> tuple[int, ...]:
    if isinstance(values, str) or not isinstance(values, Sequence) or not values:
        raise bad(key, f"{values!r} must be a non-empty list of ints >= 0.")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise bad(key, f"seed {v!r} must be an int >= 0.")
    if len(set(values)) != len(values):
        raise bad(key, f"{list(values)!r} lists a seed twice; expected distinct seeds.")
    return tuple(values)


def load_study(path: str | os.PathLike) -> Study:
    """Read and check a study JSON file.

    Args:
        path: The file (see ``studies/minatar.json``).

    Returns:
        The :class:`Study`.

    Raises:
        StudyError: If the file is missing or not JSON, or a key or value is bad.

    Example:
        >>> import json, tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "s.json"
        >>> _ = p.write_text(json.dumps({"name": "s", "games": {"MinAtar/Seaquest-v1": [
        ...     "no-2d-dithering", "no-2d-overactuating"]}, "methods": ["baseline"],
        ...     "train_seeds": [0, 1, 2]}))
        >>> len(load_study(p).runs())
        6
    """
    data = read_json(path, error=StudyError, what="Study file")
    return Study.from_dict(data, source=str(path))
