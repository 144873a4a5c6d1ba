"""The ``torchrl-fl`` command line: a thin layer over the library.

Each subcommand is a dataclass of arguments and one call into the library
(:data:`COMMANDS`), so everything the CLI does is also a Python API. The
parser is generated from those dataclasses
(:mod:`torchrl_fl.experiments.options`): each field is one option, with its
flag from the name, its type and default, and the docstring under it as its
help; a new field of ``TrainConfig`` is a ``train`` flag with no other edit.

- ``torchrl-fl train``: train one DQN agent (every
  :class:`~torchrl_fl.experiments.config.TrainConfig` field is a flag; ``--preset``
  picks the base settings). Rerunning it in the same run folder resumes.
- ``torchrl-fl evaluate RUN_DIR ...``: the paper's evaluation protocol
  (:func:`~torchrl_fl.experiments.evaluation.evaluate_runs`), results as JSON and CSV.
- ``torchrl-fl plot RESULTS.json``: violations against reward, like the paper's
  Figures 3-5.
- ``torchrl-fl constraints list`` / ``constraints describe NAME --game ID``: the
  preset constraints, their DFAs (states, dead ends, shortest violating word),
  as DOT or PNG.
- ``torchrl-fl run``: the main job. On its defaults it trains ``baseline`` and
  ``dfa-onehot`` on MinAtar Breakout under no-1D-dithering, evaluates both with
  and without the enforcer, prints the table and writes the plot. Rerun in the
  same ``--output-dir`` it resumes; a job with other seeds, methods, frames or
  evaluation settings is refused there, and the results it would replace are kept.
- ``torchrl-fl sweep STUDY.json``: a whole study (games x constraints x methods
  x seeds, :mod:`torchrl_fl.experiments.sweep`) on several processes, or on a Ray
  cluster with ``--backend ray [--address ...]``; it skips finished runs and
  resumes killed ones, so it runs across several sittings.
- ``torchrl-fl --version``: the installed version of ``torchrl_fl``.

Bad arguments (an unknown game, constraint, method or preset, a constraint
that does not fit the game, a value out of range, a device this machine does
not have, a missing file, an output path that cannot be written) print one
line on stderr and exit with status 2, before anything is trained or written.
Only the CLI configures logging, warnings and progress bars, and prints.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import inspect
import logging
import os
import re
import sys
import threading
import time
import typing
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

from torchrl_fl.automata import presets
from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.config import METHODS, PRESETS, TrainConfig
from torchrl_fl.experiments.methods import BASELINE, DFA_ONEHOT
from torchrl_fl.experiments.options import (
    add_options,
    flag_spelling,
    from_namespace,
    option,
    spelled_as_flags,
)

__all__ = [
    "COMMANDS",
    "Command",
    "ConstraintsDescribeArgs",
    "ConstraintsListArgs",
    "EvaluateArgs",
    "GlobalArgs",
    "PlotArgs",
    "RunArgs",
    "SweepArgs",
    "TrainArgs",
    "UsageError",
    "build_parser",
    "main",
]

logger = logging.getLogger("torchrl_fl.experiments.cli")

PROG = "torchrl-fl"


class UsageError(TorchrlFLError):
    """A bad command-line argument (reported in one line, exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise :class:`UsageError` instead of exiting.

    Negative numbers in any notation (``-1e3``, ``-.5``, ``-inf``) are values,
    not options: ``--penalty -1e3`` works without ``=``.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message: str) -> typing.NoReturn:
        raise UsageError(f"{self.prog}: error: {message}")


_NEGATIVE_NUMBER = re.compile(r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$|^-inf(?:inity)?$",
                              re.IGNORECASE)


# --------------------------------------------------------------------------- arguments
# Each field is one option of its command (torchrl_fl.experiments.options): the flag comes
# from its name, the argparse type from its type, and the help from the docstring under it.


def _preset_configs() -> dict[str, TrainConfig]:
    """Each preset's config, whose values ``train --help`` shows as the defaults."""
    return {name: TrainConfig.from_preset(name) for name in PRESETS}


@dataclass
class GlobalArgs:
    """Options of every command (given before it)."""

    verbose: int = option(0, flags=("-v", "--verbose"), count=True)
    """More log output (-vv for debug)."""
    quiet: bool = option(False, flags=("-q", "--quiet"))
    """Only warnings and errors."""


@dataclass
class ConstraintsListArgs:
    """Arguments of ``constraints list`` (none)."""


@dataclass
class ConstraintsDescribeArgs:
    """Arguments of ``constraints describe``."""

    name: str = option(choices=lambda: presets.names() + presets.state_conditioned_names(),
                       metavar="NAME")
    """Preset constraint name (see ``torchrl-fl constraints list``)."""
    game: str = "MinAtar/Breakout-v1"
    """Env id whose action meanings give the alphabet."""
    dot: str | None = option(None, metavar="FILE")
    """Write the DFA as Graphviz DOT to this file."""
    png: str | None = option(None, metavar="FILE")
    """Draw the DFA (networkx + matplotlib, no graphviz needed) to this PNG file."""


@dataclass
class TrainArgs:
    """Arguments of ``train``."""

    preset: str = option("minatar", choices=PRESETS)
    """Base settings (TrainConfig.from_preset)."""
    overrides: dict[str, Any] = option(default_factory=dict, fields_of=TrainConfig,
                                       skip=("preset",), presets=_preset_configs)
    """TrainConfig fields given on the command line (each field is a flag)."""
    resume: bool = True
    """Resume from the run folder's checkpoint when there is one (--no-resume: start over)."""
    progress: bool = True
    """Show a progress bar."""


@dataclass
class EvaluateArgs:
    """Arguments of ``evaluate``."""

    run_dirs: list[str] = option(metavar="RUN_DIR")
    """Trained run folders (each with ``config.json`` and ``final.pt``)."""
    test_seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the evaluation envs."""
    episodes: int = 10
    """Episodes per test seed."""
    enforcer: Literal["both", "on", "off"] = option("both", const="on", negated="off")
    """Evaluate with the enforcer (on; also ``--enforcer`` alone), without it (off), or both."""
    lookahead: bool = True
    """Dead-end aware enforcer (--no-lookahead: the paper's one-step rule)."""
    max_steps: int = 10_000
    """Step cap per episode (the episode is then counted as truncated)."""
    eval_epsilon: float = 0.0
    """Probability of a random action at each step (0: greedy)."""
    output: str = option("results.json", flags=("-o", "--output"))
    """Results JSON; the CSV tables go next to it."""
    plot: str | None = option(None, metavar="PNG")
    """Also write the plot to this PNG."""
    device: str = "cpu"
    """Torch device of the agents."""
    progress: bool = True
    """Show one progress bar over the episodes of all agents, as ``run`` does, instead of a log
    line per agent and test seed."""


@dataclass
class PlotArgs:
    """Arguments of ``plot``."""

    results: str
    """Results JSON written by ``evaluate`` or ``run``."""
    output: str | None = option(None, flags=("-o", "--output"))
    """Destination PNG (default: the JSON's name with .png)."""


@dataclass
class RunArgs:
    """Arguments of ``run`` (the main job)."""

    game: str = "MinAtar/Breakout-v1"
    """Env id."""
    constraints: tuple[str, ...] = option(
        ("no-1d-dithering",), choices=lambda: presets.names() + presets.state_conditioned_names(),
        metavar="NAME")
    """Preset constraint names (state-conditioned ones on their MinAtar game)."""
    methods: tuple[str, ...] = option((BASELINE.name, DFA_ONEHOT.name), choices=METHODS,
                                      metavar="METHOD")
    """Training methods to compare."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds (one agent per method and seed)."""
    frames: int | None = 100_000
    """Training frames per agent (None: the preset's total_frames); the default is sized so that
    the default job takes under 15 minutes on 2 CPU cores."""
    preset: str = option("minatar", choices=PRESETS)
    """Training preset."""
    test_seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the evaluation envs."""
    episodes: int = 10
    """Episodes per test seed."""
    max_steps: int = 5_000
    """Step cap per evaluation episode."""
    lookahead: bool = True
    """Dead-end aware enforcer."""
    output_dir: str = "runs/main"
    """Folder of the runs, results and plot. Rerunning the same job there resumes it; a job with
    other seeds, methods, frames or evaluation settings is refused, keeping the results there."""
    device: str = "cpu"
    """Torch device."""
    overrides: dict[str, Any] = option(default_factory=dict, flags=("--set",))
    """Further TrainConfig fields, e.g. --set lr=1e-4 (repeatable). Fields that have their own
    argument here are set there: on the command line --set game=X sets game (so does --set
    total_frames=N for frames), and giving both --game and --set game=... is an error; method,
    seed, preset and run_name cannot be overridden (every run has its own)."""
    progress: bool = True
    """Show one progress bar over all runs (frames trained by all agents, with a time estimate)
    and then over the evaluation, instead of a log line per metrics row."""
    jobs: int = 2
    """Runs trained at the same time, each in its own process; the default is the number of CPU
    cores the main job is meant for."""


#: TrainConfig fields that ``run`` sets from its own arguments (field -> RunArgs attribute).
_RUN_FIELDS = {"game": "game", "constraints": "constraints", "device": "device",
               "output_dir": "output_dir", "total_frames": "frames"}
#: TrainConfig fields that differ between the runs of ``run`` (field -> where they come from).
_RUN_PER_RUN = {"method": "--methods", "seed": "--seeds", "preset": "--preset",
                "run_name": "the run's own folder name"}


@dataclass
class SweepArgs:
    """Arguments of ``sweep``."""

    study: str = option(metavar="STUDY.json")
    """Study JSON file (e.g. ``studies/minatar.json``)."""
    jobs: int = 2
    """Runs worked on at the same time, one process (and one torch thread) each; the default is
    one per CPU core of the machine a study is meant for. With --backend ray and no --address:
    the size of the local Ray started for the sweep (a cluster's resources decide otherwise)."""
    only_games: tuple[str, ...] | None = option(None, flags=("--only-game",), metavar="GAME")
    """Only these games of the study (env ids or short names, e.g. Breakout)."""
    dry_run: bool = False
    """Print each run's status and the frames left; train nothing."""
    aggregate_only: bool = False
    """Only rebuild the tables (results.json/csv), figures, claims and report from the agent
    files."""
    backend: Literal["local", "ray"] = "local"
    """Where the runs train: local (--jobs worker processes on this machine) or ray (one Ray task
    per run, with the study's resources; needs the [ray] extra)."""
    address: str | None = option(None, metavar="ADDRESS")
    """The Ray cluster to join with --backend ray (auto, HOST:PORT or ray://HOST:PORT); without
    it a local Ray of --jobs CPUs is started for the sweep and stopped after it."""
    progress: bool = True
    """Show one progress bar over the runs to do (frames trained by all agents, read from their
    metrics.csv files, with a time estimate) instead of a log line per metrics row."""


# --------------------------------------------------------------------------- checks


def _check_game_constraints(game: str, constraints: Sequence[str]) -> None:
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

    for name in constraints:  # unknown names and other games' presets, before any env is made
        check(name)
    if not constraints:
        raise UsageError("Expected at least one constraint, got none.")
    alphabet = presets.alphabet_for(game)  # ValueError naming the game and listing games()
    for name in constraints:
        check(name, alphabet)


def _check_destination(path: str | os.PathLike, what: str, *, folder: bool = False) -> Path:
    """Refuse an output path that cannot be created and written, before any work is done.

    Every command's destinations go through this one helper
    (:func:`~torchrl_fl.experiments.io.check_writable`, which tries the path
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
    from torchrl_fl.experiments.io import check_writable

    return check_writable(path, what, folder=folder)


def _output_files(json_path: Path) -> list[Path]:
    """The files :func:`_write_outputs` writes next to the results JSON."""
    return [json_path, json_path.with_suffix(".csv"),
            json_path.with_name(json_path.stem + "_episodes.csv")]


def _check_distinct(outputs: Sequence[tuple[Path, str]], inputs: Sequence[Path] = ()) -> None:
    """Refuse outputs that would overwrite one another or an input of the same command."""
    seen: dict[Path, str] = {p.resolve(): "the input" for p in inputs}
    for path, what in outputs:
        key = path.resolve()
        if key in seen:
            raise UsageError(f"{what} {str(path)!r} is also {seen[key]}: writing it would "
                             "overwrite that; expected distinct paths.")
        seen[key] = what


def _config_from(preset: str, overrides: dict[str, Any]) -> TrainConfig:
    config = TrainConfig.from_preset(preset, **overrides)  # ConfigError names a bad value
    _check_game_constraints(config.game, tuple(config.constraints))
    return config


# --------------------------------------------------------------------------- commands


def cmd_constraints_list(args: ConstraintsListArgs) -> int:
    """List the preset constraints, each with its description."""
    width = max(len(n) for n in presets.names() + presets.state_conditioned_names())
    for name in presets.names():
        print(f"{name:<{width}}  {presets.describe(name)}")
    print("\nState-conditioned (each on its own game only, [--game], labelled by its labeler):")
    for name in presets.state_conditioned_names():
        game, pattern, why = presets.state_conditioned(name)
        print(f"{name:<{width}}  [{presets.labeling_of(name).envs[-1]}] {pattern!r}: {why}")
    return 0


def _describe_state_conditioned(args: ConstraintsDescribeArgs) -> int:
    """``constraints describe`` for a state-conditioned preset: its DFA with guard labels."""
    from torchrl_fl import Constraint

    for path, flag in ((args.dot, "--dot"), (args.png, "--png")):
        if path is not None:
            _check_destination(path, flag)
    game, pattern, why = presets.state_conditioned(args.name)
    _check_game_constraints(args.game, [args.name])  # its game, in --game terms
    try:
        ldfa = Constraint.from_preset(args.name, env=args.game).dfa
    except ValueError as error:
        raise UsageError(f"On {args.game!r} ({args.name!r} is a preset for the labels of "
                         f"{game!r}): {error}") from None
    print(f"constraint: {args.name} on {args.game} (labels: {game})")
    print(f"pattern: {pattern}")
    print(f"why: {why}")
    print(f"propositions used: {' '.join(ldfa.used)} ({ldfa.num_labels} possible labellings)")
    print(f"states: {ldfa.num_states}")
    print(f"start: {ldfa.start}")
    print(f"accepting (violation) states: {sorted(ldfa.accepting)}")
    losing = sorted(set(range(ldfa.num_states)) - ldfa.winning_states() - ldfa.accepting)
    print(f"losing states (some labels force a violation): {losing}")
    for (q, t), label in ldfa.edge_labels().items():
        print(f"  {q} -> {t}: {label}")
    if args.dot:
        from torchrl_fl.experiments.io import atomic_write_text

        print(f"wrote {atomic_write_text(args.dot, ldfa.to_dot() + chr(10))}")
    if args.png:
        from torchrl_fl.automata import draw_dfa
        from torchrl_fl.experiments.plot import save_figure

        fig = draw_dfa(ldfa, title=f"{args.name} on {args.game}: {ldfa.num_states} states")
        print(f"wrote {save_figure(fig, args.png)}")
    return 0


def cmd_constraints_describe(args: ConstraintsDescribeArgs) -> int:
    """Describe the DFA of a preset on a game; optionally write it as DOT or PNG."""
    if args.name in presets.state_conditioned_names():
        return _describe_state_conditioned(args)
    _check_game_constraints(args.game, [args.name])
    for path, flag in ((args.dot, "--dot"), (args.png, "--png")):
        if path is not None:
            _check_destination(path, flag)
    alphabet = presets.alphabet_for(args.game)
    dfa = presets.build(args.name, alphabet)
    word = dfa.shortest_violating_word()
    mapping = ", ".join(f"{i}:{n}={s}" for i, (n, s) in
                        enumerate(zip(alphabet.action_names, alphabet.action_symbols,
                                      strict=True)))
    print(f"constraint: {args.name} on {args.game}")
    print(f"description: {presets.describe(args.name, alphabet)}")  # its own moves
    print(f"actions: {mapping}")
    print(f"symbols: {' '.join(dfa.symbols)}")
    print(f"states: {dfa.num_states}")
    print(f"start: {dfa.start}")
    print(f"accepting (violation) states: {sorted(dfa.accepting)}")
    print(f"dead-end states: {sorted(dfa.dead_ends())}")
    print("shortest violating word: " + ("none" if word is None else " ".join(word)))
    if args.dot:
        from torchrl_fl.experiments.io import atomic_write_text

        print(f"wrote {atomic_write_text(args.dot, dfa.to_dot() + chr(10))}")
    if args.png:
        from torchrl_fl.automata import draw_dfa
        from torchrl_fl.experiments.plot import save_figure

        fig = draw_dfa(dfa, title=f"{args.name} on {args.game}: {dfa.num_states} states")
        print(f"wrote {save_figure(fig, args.png)}")
    return 0


def cmd_train(args: TrainArgs) -> int:
    """Train one agent with the recipe --algo names (rerun in the same run folder to resume).

    Every TrainConfig field is a flag, with the field's docstring as its help;
    ``--preset`` picks the values of the fields not given.
    """
    config = _config_from(args.preset, args.overrides)  # checked before importing torch
    _check_destination(config.output_dir, "--output-dir", folder=True)
    _check_destination(Path(config.output_dir) / config.name, "the run folder", folder=True)
    from torchrl_fl.experiments.recipes import train

    run_dir = train(config, progress=args.progress, resume=args.resume)
    print(f"run: {run_dir}")
    return 0


def _write_outputs(results: Any, json_path: Path, plot_path: Path | None) -> list[Path]:
    from torchrl_fl.experiments.plot import plot_results
    from torchrl_fl.experiments.results import (
        write_episodes_csv,
        write_results,
        write_summary_csv,
    )

    json_file, summary_csv, episodes_csv = _output_files(json_path)
    written = [write_results(results, json_file),
               write_summary_csv(results.summary(), summary_csv),
               write_episodes_csv(results.episodes, episodes_csv)]
    if plot_path is not None:
        written.append(plot_results(results, plot_path))
    return written


_ENFORCER_MODES = {"both": (False, True), "on": (True,), "off": (False,)}


def cmd_evaluate(args: EvaluateArgs) -> int:
    """Evaluate trained runs (the paper's protocol); write the results as JSON and CSV."""
    from torchrl_fl.experiments.evaluation import check_protocol, evaluate_runs
    from torchrl_fl.experiments.results import format_table

    for d in args.run_dirs:
        if not (Path(d) / "config.json").is_file():
            raise UsageError(f"Run folder {d!r} has no config.json: expected a folder written "
                             f"by 'torchrl-fl train'.")
    json_file, summary_csv, episodes_csv = _output_files(
        _check_destination(args.output, "-o/--output"))
    outputs = [(json_file, "-o/--output"), (summary_csv, "the summary CSV"),
               (episodes_csv, "the episodes CSV")]
    if args.plot is not None:
        outputs.append((_check_destination(args.plot, "--plot"), "--plot"))
    for path, what in outputs:
        _check_destination(path, what)
    _check_distinct(outputs)
    check_protocol(args.test_seeds, args.episodes, args.max_steps, args.eval_epsilon,
                   args.device)
    with _quiet_logger("torchrl_fl.experiments", enabled=args.progress):
        results = evaluate_runs(
            args.run_dirs, test_seeds=args.test_seeds, episodes=args.episodes,
            enforcer=_ENFORCER_MODES[args.enforcer], lookahead=args.lookahead,
            max_steps=args.max_steps, eval_epsilon=args.eval_epsilon, device=args.device,
            progress=args.progress)
    print(format_table(results.summary()))
    plot = Path(args.plot) if args.plot else None
    for path in _write_outputs(results, Path(args.output), plot):
        print(f"wrote {path}")
    return 0


def cmd_plot(args: PlotArgs) -> int:
    """Plot violations against reward from a results JSON."""
    from torchrl_fl.experiments.plot import plot_results

    output = str(Path(args.results).with_suffix(".png")) if args.output is None else args.output
    if not Path(args.results).is_file():
        raise UsageError(f"Results file {args.results!r} does not exist: expected a JSON file "
                         "written by 'torchrl-fl evaluate' or 'run'.")
    _check_distinct([(_check_destination(output, "-o/--output"), "-o/--output")],
                    [Path(args.results)])
    print(f"wrote {plot_results(args.results, output)}")
    return 0


def _run_configs(args: RunArgs) -> list[Any]:
    """The configs of ``run``, every argument checked (before anything is trained)."""
    for key in args.overrides:
        if key in _RUN_FIELDS or key in _RUN_PER_RUN:
            where = (f"--{_RUN_FIELDS[key].replace('_', '-')} (RunArgs.{_RUN_FIELDS[key]})"
                     if key in _RUN_FIELDS else _RUN_PER_RUN[key])
            raise UsageError(f"Cannot override {key!r} in run: it comes from {where}.")
    if isinstance(args.jobs, bool) or not isinstance(args.jobs, int) or args.jobs < 1:
        raise UsageError(f"--jobs must be an int >= 1, got {args.jobs!r}.")
    for name, values in (("--methods", args.methods), ("--seeds", args.seeds)):
        repeated = sorted({str(v) for v in values if list(values).count(v) > 1})
        if repeated:
            raise UsageError(f"{name} repeats {repeated[0]}: expected distinct values (each "
                             "method and seed is one run folder).")
    out = _check_destination(args.output_dir, "--output-dir", folder=True)
    for path in (*_output_files(out / "results.json"), out / "results.png"):
        _check_destination(path, "--output-dir")
    common = dict(args.overrides, game=args.game, constraints=tuple(args.constraints),
                  device=args.device, output_dir=str(out))
    if args.frames is not None:
        common["total_frames"] = args.frames
    configs = [_config_from(args.preset, dict(common, method=m, seed=s))
               for m in args.methods for s in args.seeds]
    from torchrl_fl.experiments.envs import check_game
    from torchrl_fl.experiments.evaluation import check_protocol

    check_game(configs[0].game)  # one game for all runs
    check_protocol(args.test_seeds, args.episodes, args.max_steps, 0.0, args.device)
    for c in configs:
        _check_destination(Path(c.output_dir) / c.name, "the run folder", folder=True)
    _check_earlier_results(out, configs, args)
    return configs


def _check_earlier_results(out: Path, configs: Sequence[TrainConfig], args: RunArgs) -> None:
    """Refuse to write over the results of another job in ``--output-dir`` (they are kept).

    The same job run again (the same runs, settings and evaluation) may rewrite its
    results: it finishes what an interrupted one left. Other seeds, methods, frames or
    evaluation settings would replace the earlier tables without a word, so they are
    refused before anything is trained, naming what differs.
    """
    path = out / "results.json"
    if not path.exists():
        return
    from torchrl_fl.experiments.fields import config_differences
    from torchrl_fl.experiments.results import ResultsError, read_results

    keep = (f"they are kept: give another --output-dir, or delete {str(path)!r} (and its "
            "CSV and PNG) to replace them.")
    try:
        earlier = read_results(path)
    except ResultsError as err:
        raise UsageError(f"--output-dir {str(out)!r} holds a results.json that cannot be read "
                         f"({_one_line(err).rstrip('.')}): {keep}") from None
    before = {r.get("run"): r.get("config", {}) for r in earlier.runs}
    differs = []
    if sorted(before) != sorted(c.name for c in configs):
        differs.append(f"runs {sorted(before)} vs {sorted(c.name for c in configs)}")
    else:
        for c in configs:
            differs += [f"{c.name} {key} {old!r} vs {new!r}"
                        for key, old, new in config_differences(before[c.name], c)]
    protocol = {"test_seeds": list(args.test_seeds), "episodes": args.episodes,
                "max_steps": args.max_steps, "lookahead": args.lookahead}
    differs += [f"{key} {earlier.protocol.get(key)!r} vs {value!r}"
                for key, value in protocol.items() if earlier.protocol.get(key) != value]
    if differs:
        raise UsageError(f"--output-dir {str(out)!r} holds the results of another job "
                         f"({'; '.join(differs[:3])}{'; ...' if len(differs) > 3 else ''}): "
                         f"{keep}")


class _TrainingProgress:
    """One tqdm bar over the frames of all runs, read from their ``metrics.csv`` files.

    The runs train in other processes; each appends a row (with its frame count)
    every ``log_every_frames``, which this bar polls from a thread. It shows after
    half a second, so a sweep that stops at once (a damaged file refused before any
    work) prints its one error line and no bar.
    """

    def __init__(self, configs: Sequence[Any], interval: float = 1.0) -> None:
        from tqdm.auto import tqdm

        from torchrl_fl.experiments.runs import planned_frames

        self.paths = [Path(c.output_dir) / c.name / "metrics.csv" for c in configs]
        self.totals = [planned_frames(c) for c in configs]  # whole batches, as the runs train
        self.interval, self.stop = interval, threading.Event()
        self.bar = tqdm(total=sum(self.totals), unit="frame", unit_scale=True,
                        dynamic_ncols=True, smoothing=0.1, delay=0.5,
                        desc=f"training {len(configs)} agents")
        self.thread = threading.Thread(target=self._poll, daemon=True)

    def frames(self) -> int:
        """Frames trained so far, over all runs."""
        return sum(min(_last_frames(p), t) for p, t in zip(self.paths, self.totals, strict=True))

    def _poll(self) -> None:
        while not self.stop.wait(self.interval):
            self.bar.update(self.frames() - self.bar.n)

    def __enter__(self) -> _TrainingProgress:
        self.bar.update(self.frames())
        self.thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.thread.join()
        self.bar.update(self.frames() - self.bar.n)
        self.bar.close()


def _last_frames(metrics_csv: Path) -> int:
    """The frame count of the last complete row of a ``metrics.csv`` (0 if none)."""
    try:
        text = metrics_csv.read_text()
    except OSError:
        return 0
    lines = text.split("\n")[1:-1]  # after the header; the last piece is not a whole row yet
    for line in reversed(lines):
        try:
            return int(float(line.split(",", 1)[0]))
        except ValueError:
            continue
    return 0


def _print_notes(configs: Sequence[Any]) -> None:
    """Say once, before a bar hides the runs' own log lines, what the runs will do unasked.

    Each run logs its note (:func:`~torchrl_fl.experiments.runs.rounding_note`) at INFO,
    which the bar's quiet logger holds back; the same note for many runs is one line here.
    """
    from torchrl_fl.experiments.runs import rounding_note

    notes = dict.fromkeys(note for note in map(rounding_note, configs) if note is not None)
    for note in notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)


@contextlib.contextmanager
def _quiet_logger(name: str, *, enabled: bool = True) -> Iterator[None]:
    """Raise a logger to WARNING for a while (its INFO lines would break a progress bar).

    Worker processes forked meanwhile inherit the level.
    """
    lg = logging.getLogger(name)
    level = lg.level
    if enabled:
        lg.setLevel(max(lg.getEffectiveLevel(), logging.WARNING))
    try:
        yield
    finally:
        lg.setLevel(level)


def cmd_run(args: RunArgs) -> int:
    """The main job: train, evaluate with and without the enforcer, print the table, plot.

    One agent per method and seed; each is evaluated with and without the enforcer.
    """
    configs = _run_configs(args)
    from torchrl_fl.experiments.evaluation import evaluate_runs
    from torchrl_fl.experiments.results import format_table
    from torchrl_fl.experiments.sweep import train_parallel

    out = Path(args.output_dir)
    start = time.perf_counter()
    if args.progress:
        _print_notes(configs)
    with _quiet_logger("torchrl_fl.experiments", enabled=args.progress):
        if args.progress:
            with _TrainingProgress(configs):
                run_dirs = train_parallel(configs, jobs=args.jobs)
        else:
            run_dirs = train_parallel(configs, jobs=args.jobs)
        trained = time.perf_counter()
        results = evaluate_runs(run_dirs, test_seeds=args.test_seeds, episodes=args.episodes,
                                enforcer=(False, True), lookahead=args.lookahead,
                                max_steps=args.max_steps, device=args.device,
                                progress=args.progress)
    done = time.perf_counter()
    print(format_table(results.summary()))
    for path in _write_outputs(results, out / "results.json", out / "results.png"):
        print(f"wrote {path}")
    print(f"time: training {trained - start:.0f} s, evaluation {done - trained:.0f} s")
    return 0


def cmd_sweep(args: SweepArgs) -> int:
    """Run a whole study (resumable, on several processes); exit 1 if a run failed.

    Train every missing run of the study file (resuming killed ones), evaluate each
    agent with and without the enforcer, and aggregate tables, figures and the report.
    Run it again to continue.
    """
    import signal

    from torchrl_fl.experiments.study import load_study
    from torchrl_fl.experiments.sweep import (
        aggregate_study,
        check_study_destinations,
        run_sweep,
    )

    study = load_study(args.study)
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}.")
    if args.only_games:
        study.select_games(args.only_games)  # names a game that is not in the study
    if args.aggregate_only:
        check_study_destinations(study, runs=False)
        for path in aggregate_study(study):
            print(f"wrote {path}")
        _print_results(study)
        _print_verdicts(study)
        return 0

    def stop(signum: int, frame: Any) -> None:  # kill PID: stop the workers too
        raise KeyboardInterrupt

    if args.address is not None and args.backend != "ray":
        raise UsageError(f"--address {args.address} names a Ray cluster: give --backend ray "
                         "with it.")
    kwargs = dict(jobs=args.jobs, games=args.only_games, backend=args.backend,
                  address=args.address)
    if not args.dry_run:
        check_study_destinations(study)  # before the bar and any work
    bar: Any = contextlib.nullcontext()
    if args.progress and not args.dry_run:
        status = run_sweep(study, dry_run=True, **kwargs).status
        todo = [r.config for r in study.runs(games=args.only_games)
                if status[r.name].state in ("pending", "partial")]
        if todo:
            _print_notes(todo)
            bar = _TrainingProgress(todo)
    before = signal.signal(signal.SIGTERM, stop)
    start = time.perf_counter()
    try:
        with _quiet_logger("torchrl_fl.experiments", enabled=args.progress), bar:
            summary = run_sweep(study, dry_run=args.dry_run, **kwargs)
    finally:
        signal.signal(signal.SIGTERM, before)
    if args.dry_run:
        _print_dry_run(study, summary, args.only_games)
        return 0
    _print_sweep(study, summary, time.perf_counter() - start)
    return 1 if summary.failed or summary.conflicts else 0


def _print_dry_run(study: Any, summary: Any, games: Sequence[str] | None) -> None:
    """Each run's status and frames, the counts by status and the frames left to train."""
    width = max(len(name) for name in summary.runs)
    counts: dict[str, int] = {}
    frames_left = 0
    for run in study.runs(games=games):
        status = summary.status[run.name]
        counts[status.state] = counts.get(status.state, 0) + 1
        if status.state in ("pending", "partial"):
            frames_left += run.config.total_frames - status.frames
        print(f"{run.name:<{width}}  {status.state:<8} {status.frames:>9} / "
              f"{run.config.total_frames} frames")
    print(f"{len(summary.runs)} runs: " + ", ".join(
        f"{counts.get(k, 0)} {k}" for k in ("done", "trained", "partial", "pending"))
        + f"; {frames_left} frames left to train")
    for name, detail in summary.conflicts:
        print(f"conflict: {name}: {detail}")


def _print_sweep(study: Any, summary: Any, seconds: float) -> None:
    """What a sitting of ``sweep`` did, its failures and conflicts, and the claims."""
    print(f"{study.name}: {len(summary.runs)} runs, {len(summary.skipped)} already done, "
          f"{len(summary.finished)} finished now, {len(summary.busy)} busy elsewhere, "
          f"{len(summary.failed)} failed, {len(summary.conflicts)} in conflict "
          f"({seconds:.0f} s)")
    for name, error in summary.failed:
        print(f"failed: {name}: {_one_line(ValueError(error))}")
    for name, detail in summary.conflicts:
        print(f"conflict: {name}: {detail}")
    print(f"results: {study.results_dir}")
    _print_results(study)
    _print_verdicts(study)


def _print_results(study: Any) -> None:
    """The study's results table, as ``run`` prints its own (nothing before any agent is done)."""
    path = Path(study.results_dir) / "results.json"
    if not path.exists():
        return
    from torchrl_fl.experiments.results import format_table, read_results

    rows = read_results(path).summary()
    if rows:
        print(format_table(rows))


def _print_verdicts(study: Any) -> None:
    """One line per claim from the study's ``claims.json`` (nothing when there is none)."""
    path = Path(study.results_dir) / "claims.json"
    if not path.exists():
        return
    from torchrl_fl.experiments.io import read_json

    for claim in read_json(path)["claims"]:
        print(f"claim {claim['number']}: {claim['verdict']:<18} {claim['claim']}")


# --------------------------------------------------------------------------- parser


def _run_args(ns: argparse.Namespace) -> RunArgs:
    """``RunArgs`` from the ``run`` namespace: ``--set`` of an option with a flag sets it."""
    args = from_namespace(RunArgs, ns)
    overrides, given = dict(args.overrides), {}
    for key, attr in _RUN_FIELDS.items():
        if key not in overrides:
            continue
        if hasattr(ns, attr):  # given as a flag too
            raise UsageError(f"--{attr.replace('_', '-')} {_shown(getattr(ns, attr))} and --set "
                             f"{key}={overrides[key]!r} both set {key}: give one of them.")
        value = overrides.pop(key)
        if attr == "constraints":
            value = (value,) if isinstance(value, str) else tuple(value)
        given[attr] = value
    return dataclasses.replace(args, overrides=overrides, **given)


def _shown(value: Any) -> str:
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def _version() -> str:
    from torchrl_fl import __version__

    return __version__


class Command(NamedTuple):
    """A subcommand: its argument dataclass and the call that runs it."""

    args: type
    """The argument dataclass; each field is an option."""
    run: Callable[[Any], int]
    """Runs the command; its docstring is the command's help."""
    make: Callable[[argparse.Namespace], Any] | None = None
    """Builds ``args`` from the parsed namespace (default: ``from_namespace``)."""
    spelling: Callable[[], Callable[[str, Any], str | None]] | None = None
    """How the command's messages name a setting (default: the flags of ``args``)."""


def _run_spelling() -> Callable[[str, Any], str | None]:
    """``run``'s flags: its own options, ``--set`` for the other TrainConfig fields."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    per_run = {"seed": "seeds", "method": "methods"}

    def other(name: str, value: Any) -> str | None:
        if name == "resume":  # run always resumes: a fresh start is another folder
            return "another --output-dir"
        return f"--set {name}={_shown(value)}" if name in fields else None

    return flag_spelling(RunArgs, renamed={**_RUN_FIELDS, **per_run}, fallback=other)


#: The subcommands, by their words on the command line.
COMMANDS: dict[tuple[str, ...], Command] = {
    ("constraints", "list"): Command(ConstraintsListArgs, cmd_constraints_list),
    ("constraints", "describe"): Command(ConstraintsDescribeArgs, cmd_constraints_describe),
    ("train",): Command(TrainArgs, cmd_train),
    ("evaluate",): Command(EvaluateArgs, cmd_evaluate),
    ("plot",): Command(PlotArgs, cmd_plot),
    ("run",): Command(RunArgs, cmd_run, _run_args, _run_spelling),
    ("sweep",): Command(SweepArgs, cmd_sweep),
}
#: The help of the words that group subcommands.
_GROUPS = {("constraints",): "List and describe the preset constraints."}


def _subparsers(groups: dict[tuple[str, ...], Any], words: tuple[str, ...]) -> Any:
    """The subparsers that ``words`` (a command's words but the last) lead to, made once."""
    if words not in groups:
        group = _subparsers(groups, words[:-1]).add_parser(words[-1], help=_GROUPS[words])
        groups[words] = group.add_subparsers(dest="action", required=True, metavar="ACTION")
    return groups[words]


def build_parser() -> argparse.ArgumentParser:
    """The ``torchrl-fl`` argument parser, generated from :data:`COMMANDS`.

    Returns:
        The parser; ``parse_args`` sets ``func`` (the command) and ``make``
        (builds the command's argument dataclass from the namespace).

    Example:
        >>> ns = build_parser().parse_args(["constraints", "describe", "no-1d-dithering"])
        >>> ns.make(ns)
        ConstraintsDescribeArgs(name='no-1d-dithering', game='MinAtar/Breakout-v1', dot=None, png=None)
    """  # noqa: E501
    parser = _Parser(prog=PROG, description=__doc__.split("\n\n")[0].replace("``", ""))
    add_options(parser, GlobalArgs)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}",
                        help="Print the version of torchrl_fl and exit.")
    groups = {(): parser.add_subparsers(dest="command", required=True, metavar="COMMAND")}
    for words, command in COMMANDS.items():
        doc = inspect.getdoc(command.run) or ""
        p = _subparsers(groups, words[:-1]).add_parser(
            words[-1], help=doc.split("\n\n")[0].replace("%", "%%"),
            description=doc.replace("``", ""))
        add_options(p, command.args)
        p.set_defaults(func=command.run,
                       make=command.make or functools.partial(from_namespace, command.args),
                       spelling=command.spelling or functools.partial(flag_spelling,
                                                                      command.args))
    return parser


def _configure_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else logging.DEBUG if verbose > 1 else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr, force=True)
    # TorchRL sets up its own logger, writing INFO to stdout, when it is first imported
    # (here or in worker processes): send it to stderr and keep it quiet below -vv.
    third_party = logging.getLevelName(level if verbose > 1 else max(level, logging.WARNING))
    os.environ.setdefault("RL_LOGGING_LEVEL", third_party)
    os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
    for name in ("torchrl", "matplotlib", "PIL"):
        logging.getLogger(name).setLevel(third_party)
    if verbose < 2:  # the ALE prints a banner on stderr when it first loads
        try:
            import ale_py
        except ImportError:  # pragma: no cover - ale-py is a dependency
            pass
        else:
            ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Warning)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _format_warning(message: Warning | str, category: type[Warning], filename: str,
                    lineno: int, line: str | None = None) -> str:
    """``warnings.formatwarning`` for the CLI: one line, without terminal color codes.

    Gymnasium colors its warnings with ANSI codes, which a log file (or a
    terminal that is not one) shows as raw ``^[[33m``; the source line
    Python adds is of no use to a user of the command.
    """
    text = " ".join(_ANSI.sub("", str(message)).split())
    return f"{PROG}: warning: {category.__name__}: {text}\n"


def _one_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return lines[0] if lines else type(err).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``torchrl-fl``.

    Args:
        argv: Arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        The exit status: 0 on success, 2 for a bad argument or value (a
        :class:`~torchrl_fl.TorchrlFLError`, one line on stderr), 130 when
        interrupted. Any other exception propagates with its traceback (the
        ``torchrl-fl`` command then exits with status 1).

    Example:
        >>> main(["constraints", "describe", "no-such-constraint"])
        2
    """
    formatwarning = warnings.formatwarning
    warnings.formatwarning = _format_warning
    try:
        try:
            parser = build_parser()
            ns = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
            with spelled_as_flags(ns.spelling()):  # messages name the flags, not Python
                args = ns.make(ns)
        except SystemExit as exit_:  # --help / --version
            return int(exit_.code or 0)
        options = from_namespace(GlobalArgs, ns)
        _configure_logging(options.verbose, options.quiet)
        func: Callable[[Any], int] = ns.func
        with spelled_as_flags(ns.spelling()):
            return func(args)
    except TorchrlFLError as err:  # ours: one line; anything else keeps its traceback
        message = _one_line(err)
        if not message.startswith(PROG):
            message = f"{PROG}: error: {message}"
        print(message, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = formatwarning


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
