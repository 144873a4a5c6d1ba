"""``torchrl-fl train``, ``evaluate`` and ``plot``: one agent trained, agents evaluated, a plot.

``train`` trains one agent with the recipe ``--algo`` names (every
:class:`~torchrl_fl.experiments.config.TrainConfig` field is a flag);
``evaluate`` runs the paper's protocol on trained run folders and writes the
results as JSON and CSV; ``plot`` draws violations against reward from a results
JSON.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torchrl_fl.experiments.cli.arguments import EvaluateArgs, PlotArgs, TrainArgs, UsageError
from torchrl_fl.experiments.cli.checks import (
    check_destination,
    check_distinct,
    config_from,
    output_files,
)
from torchrl_fl.experiments.cli.progress import quiet_logger
from torchrl_fl.experiments.plot import plot_results
from torchrl_fl.experiments.results import (
    format_table,
    write_episodes_csv,
    write_results,
    write_summary_csv,
)

__all__ = ["ENFORCER_MODES", "cmd_evaluate", "cmd_plot", "cmd_train", "write_outputs"]

#: ``evaluate --enforcer`` -> the enforcer settings each agent is evaluated with.
ENFORCER_MODES = {"both": (False, True), "on": (True,), "off": (False,)}


def cmd_train(args: TrainArgs) -> int:
    """Train one agent with the recipe --algo names (rerun in the same run folder to resume).

    Every TrainConfig field is a flag, with the field's docstring as its help;
    ``--preset`` picks the values of the fields not given.
    """
    config = config_from(args.preset, args.overrides)  # checked before importing torch
    check_destination(config.output.output_dir, "--output-dir", folder=True)
    check_destination(Path(config.output.output_dir) / config.name, "the run folder", folder=True)
    from torchrl_fl.experiments.recipes import train  # lazy: training imports torch

    run_dir = train(config, progress=args.progress, resume=args.resume)
    print(f"run: {run_dir}")
    return 0


def write_outputs(results: Any, json_path: Path, plot_path: Path | None) -> list[Path]:
    """Write the results JSON, its two CSV tables and (with ``plot_path``) the plot."""
    json_file, summary_csv, episodes_csv = output_files(json_path)
    written = [write_results(results, json_file),
               write_summary_csv(results.summary(), summary_csv),
               write_episodes_csv(results.episodes, episodes_csv)]
    if plot_path is not None:
        written.append(plot_results(results, plot_path))
    return written


def _check_evaluate_outputs(args: EvaluateArgs) -> None:
    """Refuse ``-o`` and ``--plot`` paths that cannot be written or that coincide."""
    json_file, summary_csv, episodes_csv = output_files(
        check_destination(args.output, "-o/--output"))
    outputs = [(json_file, "-o/--output"), (summary_csv, "the summary CSV"),
               (episodes_csv, "the episodes CSV")]
    if args.plot is not None:
        outputs.append((check_destination(args.plot, "--plot"), "--plot"))
    for path, what in outputs:
        check_destination(path, what)
    check_distinct(outputs)


def cmd_evaluate(args: EvaluateArgs) -> int:
    """Evaluate trained runs (the paper's protocol); write the results as JSON and CSV."""
    from torchrl_fl.experiments.evaluation import check_protocol, evaluate_runs  # lazy: torch

    for d in args.run_dirs:
        if not (Path(d) / "config.json").is_file():
            raise UsageError(f"Run folder {d!r} has no config.json: expected a folder written "
                             f"by 'torchrl-fl train'.")
    _check_evaluate_outputs(args)
    check_protocol(args.test_seeds, args.episodes, args.max_steps, args.eval_epsilon,
                   args.device)
    with quiet_logger("torchrl_fl.experiments", enabled=args.progress):
        results = evaluate_runs(
            args.run_dirs, test_seeds=args.test_seeds, episodes=args.episodes,
            enforcer=ENFORCER_MODES[args.enforcer], lookahead=args.lookahead,
            max_steps=args.max_steps, eval_epsilon=args.eval_epsilon, device=args.device,
            progress=args.progress)
    print(format_table(results.summary()))
    plot = Path(args.plot) if args.plot else None
    for path in write_outputs(results, Path(args.output), plot):
        print(f"wrote {path}")
    return 0


def cmd_plot(args: PlotArgs) -> int:
    """Plot violations against reward from a results JSON."""
    output = str(Path(args.results).with_suffix(".png")) if args.output is None else args.output
    if not Path(args.results).is_file():
        raise UsageError(f"Results file {args.results!r} does not exist: expected a JSON file "
                         "written by 'torchrl-fl evaluate' or 'run'.")
    check_distinct([(check_destination(output, "-o/--output"), "-o/--output")],
                   [Path(args.results)])
    print(f"wrote {plot_results(args.results, output)}")
    return 0
