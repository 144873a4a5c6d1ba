"""The arguments of every ``torchrl-fl`` command, one dataclass each, and :class:`UsageError`.

Each field is one option of its command (:mod:`torchrl_fl.experiments.flags`):
the flag comes from its name, the argparse type from its type, and the help from
the docstring under it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.config import LOGGERS, METHODS, PRESETS, TrainConfig
from torchrl_fl.experiments.flags import option
from torchrl_fl.experiments.methods import BASELINE, DFA_ONEHOT

__all__ = [
    "ConstraintsDescribeArgs",
    "ConstraintsListArgs",
    "EvaluateArgs",
    "GlobalArgs",
    "PlotArgs",
    "RunArgs",
    "SweepArgs",
    "TrainArgs",
    "UsageError",
]


class UsageError(TorchrlFLError):
    """A bad command-line argument (reported in one line, exit status 2)."""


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

    name: str = option(metavar="NAME[=PATTERN]")
    """A preset constraint's name (see ``torchrl-fl constraints list``), or NAME=PATTERN: a regex
    over the action names (``'no-dither=.* (l r){2}'``)."""
    game: str | None = None
    """Env id whose action meanings (or --actions) give the alphabet; default MinAtar/Breakout-v1,
    or none when --actions is given alone."""
    actions: tuple[str, ...] | None = option(None, metavar="NAME")
    """The names of the game's actions in order, comma- or space-separated (``l,r``): with
    --game, one per action of its Discrete space; alone, the alphabet itself."""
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
    """Env id: a MinAtar or ALE game, a Gymnasium MuJoCo game (Box actions; --preset ppo-mujoco),
    or any Gymnasium env with Discrete actions and flat observations (CartPole-v1, with
    --actions)."""
    constraints: tuple[str, ...] = option(("no-1d-dithering",), metavar="NAME[=PATTERN]")
    """Preset constraint names (state-conditioned ones on their MinAtar game) or NAME=PATTERN
    regexes over the action names (``'no-dither=.* (left right){2}'``), mixed as needed."""
    actions: tuple[str, ...] | None = option(None, metavar="NAME")
    """The names of the game's actions, one per action of its Discrete space, comma- or
    space-separated (``left,right`` for CartPole-v1); default: the env's own action meanings
    (ALE and MinAtar games)."""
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
    log: str = option("csv", choices=LOGGERS)
    """Logger of each run's training metrics, in its logs/: csv, tensorboard, wandb, mlflow
    (TorchRL's loggers; the last three need their package) or none."""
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
