"""The ``torchrl-fl`` command line: a thin layer over the library.

Each subcommand is a dataclass of arguments and one call into the library
(:data:`COMMANDS`), so everything the CLI does is also a Python API. The
parser is generated from those dataclasses
(:mod:`torchrl_fl.experiments.flags`): each field is one option, with its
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
  as DOT or PNG; ``describe 'NAME=PATTERN' --actions l,r`` (or ``--game``) does the
  same for a custom regex.
- ``torchrl-fl run``: the main job, on any Gymnasium env with Discrete actions
  (``--game CartPole-v1 --actions left,right``; ALE and MinAtar games name their
  actions themselves), with presets and ``NAME=PATTERN`` regexes as constraints
  and TorchRL's CSV, TensorBoard, W&B or MLflow logger (``--log``). On its
  defaults it trains ``baseline`` and ``dfa-onehot`` on MinAtar Breakout under
  no-1D-dithering, evaluates both with and without the enforcer, prints the
  table and writes the plot. Rerun in the
  same ``--output-dir`` it resumes; a job with other seeds, methods, frames or
  evaluation settings is refused there, and the results it would replace are kept.
- ``torchrl-fl sweep STUDY.json``: a whole study (games x constraints x methods
  x seeds, :mod:`torchrl_fl.experiments.sweep`) on several processes, or on a Ray
  cluster with ``--backend ray [--address ...]``; it skips finished runs and
  resumes killed ones, so a study can be stopped and continued as often as needed.
- ``torchrl-fl --version``: the installed version of ``torchrl_fl``.

Bad arguments (an unknown game, constraint, method or preset, a constraint
that does not fit the game, a value out of range, a device this machine does
not have, a missing file, an output path that cannot be written) print one
line on stderr and exit with status 2, before anything is trained or written.
Only the CLI configures logging, warnings and progress bars, and prints.

This package holds the parser and :func:`main`; the argument dataclasses are in
:mod:`~torchrl_fl.experiments.cli.arguments`, the checks several commands share in
:mod:`~torchrl_fl.experiments.cli.checks`, each command group in a module of its own
(:mod:`~torchrl_fl.experiments.cli.constraints`, :mod:`~torchrl_fl.experiments.cli.train`,
:mod:`~torchrl_fl.experiments.cli.run`, :mod:`~torchrl_fl.experiments.cli.sweep`), and
the progress bar and notes in :mod:`~torchrl_fl.experiments.cli.progress`.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import logging
import os
import re
import sys
import typing
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

from torchrl_fl import __version__
from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.cli.arguments import (
    ConstraintsDescribeArgs,
    ConstraintsListArgs,
    EvaluateArgs,
    GlobalArgs,
    PlotArgs,
    RunArgs,
    SweepArgs,
    TrainArgs,
    UsageError,
)
from torchrl_fl.experiments.cli.constraints import cmd_constraints_describe, cmd_constraints_list
from torchrl_fl.experiments.cli.progress import PROG, one_line
from torchrl_fl.experiments.cli.run import cmd_run, run_args, run_spelling
from torchrl_fl.experiments.cli.sweep import cmd_sweep
from torchrl_fl.experiments.cli.train import cmd_evaluate, cmd_plot, cmd_train
from torchrl_fl.experiments.flags import (
    add_options,
    flag_spelling,
    from_namespace,
    spelled_as_flags,
)

# The argument dataclasses and UsageError are reachable here too (cli.RunArgs), but they
# belong to, and are exported by, torchrl_fl.experiments.cli.arguments.
__all__ = ["COMMANDS", "Command", "build_parser", "main"]

_NEGATIVE_NUMBER = re.compile(r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$|^-inf(?:inity)?$",
                              re.IGNORECASE)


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


#: The subcommands, by their words on the command line.
COMMANDS: dict[tuple[str, ...], Command] = {
    ("constraints", "list"): Command(ConstraintsListArgs, cmd_constraints_list),
    ("constraints", "describe"): Command(ConstraintsDescribeArgs, cmd_constraints_describe),
    ("train",): Command(TrainArgs, cmd_train),
    ("evaluate",): Command(EvaluateArgs, cmd_evaluate),
    ("plot",): Command(PlotArgs, cmd_plot),
    ("run",): Command(RunArgs, cmd_run, run_args, run_spelling),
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
        ConstraintsDescribeArgs(name='no-1d-dithering', game=None, actions=None, dot=None, png=None)
    """  # noqa: E501
    parser = _Parser(prog=PROG, description=__doc__.split("\n\n")[0].replace("``", ""))
    add_options(parser, GlobalArgs)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}",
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
            import ale_py  # lazy: only to quiet it, and the ALE is not needed by every command
        except ImportError:  # the [atari] extra is not installed: no banner to quiet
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
        message = one_line(err)
        if not message.startswith(PROG):
            message = f"{PROG}: error: {message}"
        print(message, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = formatwarning
