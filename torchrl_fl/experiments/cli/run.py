"""``torchrl-fl run``, the main job: train, evaluate with and without the enforcer, plot.

One agent per method and seed, trained ``--jobs`` at a time; every argument is
checked before anything is trained (:func:`run_configs`), and a job whose
``--output-dir`` holds the results of another job is refused there, keeping them.
``--set FIELD=VALUE`` sets any other TrainConfig field; a field with a flag of its
own is set by that flag (:func:`run_args`), and messages name ``run``'s flags
(:func:`run_spelling`).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from torchrl_fl.experiments.cli.arguments import RunArgs, UsageError
from torchrl_fl.experiments.cli.checks import (
    check_destination,
    check_jobs,
    config_from,
    output_files,
)
from torchrl_fl.experiments.cli.progress import (
    TrainingProgress,
    one_line,
    print_notes,
    quiet_logger,
)
from torchrl_fl.experiments.cli.train import write_outputs
from torchrl_fl.experiments.config import TrainConfig, config_differences
from torchrl_fl.experiments.flags import flag_spelling, from_namespace
from torchrl_fl.experiments.results import ResultsError, format_table, read_results
from torchrl_fl.experiments.sweep import train_parallel

__all__ = ["cmd_run", "run_args", "run_configs", "run_spelling"]

#: TrainConfig fields that ``run`` sets from its own arguments (field -> RunArgs attribute).
_FIELDS_WITH_FLAGS = {"game": "game", "constraints": "constraints", "actions": "actions",
                      "device": "device", "log": "log", "output_dir": "output_dir",
                      "total_frames": "frames"}
#: TrainConfig fields that differ between the runs of ``run`` (field -> where they come from).
_FIELDS_PER_RUN = {"method": "--methods", "seed": "--seeds", "preset": "--preset",
                   "run_name": "the run's own folder name"}


def _shown(value: Any) -> str:
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def run_args(ns: argparse.Namespace) -> RunArgs:
    """``RunArgs`` from the ``run`` namespace: ``--set`` of an option with a flag sets it."""
    args = from_namespace(RunArgs, ns)
    overrides, given = dict(args.overrides), {}
    for key, attr in _FIELDS_WITH_FLAGS.items():
        if key not in overrides:
            continue
        if hasattr(ns, attr):  # given as a flag too
            raise UsageError(f"--{attr.replace('_', '-')} {_shown(getattr(ns, attr))} and --set "
                             f"{key}={overrides[key]!r} both set {key}: give one of them.")
        value = overrides.pop(key)
        if attr in ("constraints", "actions"):
            value = (value,) if isinstance(value, str) else tuple(value)
        given[attr] = value
    return dataclasses.replace(args, overrides=overrides, **given)


def run_spelling() -> Callable[[str, Any], str | None]:
    """``run``'s flags: its own options, ``--set`` for the other TrainConfig fields."""
    fields = set(TrainConfig().to_dict())
    per_run = {"seed": "seeds", "method": "methods"}

    def other(name: str, value: Any) -> str | None:
        if name == "resume":  # run always resumes: a fresh start is another folder
            return "another --output-dir"
        return f"--set {name}={_shown(value)}" if name in fields else None

    return flag_spelling(RunArgs, renamed={**_FIELDS_WITH_FLAGS, **per_run}, fallback=other)


def _check_run_arguments(args: RunArgs) -> None:
    """Refuse overrides of fields ``run`` sets itself, a bad ``--jobs``, repeated values."""
    for key in args.overrides:
        if key in _FIELDS_WITH_FLAGS or key in _FIELDS_PER_RUN:
            where = (f"--{_FIELDS_WITH_FLAGS[key].replace('_', '-')} "
                     f"(RunArgs.{_FIELDS_WITH_FLAGS[key]})"
                     if key in _FIELDS_WITH_FLAGS else _FIELDS_PER_RUN[key])
            raise UsageError(f"Cannot override {key!r} in run: it comes from {where}.")
    check_jobs(args.jobs)
    for name, values in (("--methods", args.methods), ("--seeds", args.seeds)):
        repeated = sorted({str(v) for v in values if list(values).count(v) > 1})
        if repeated:
            raise UsageError(f"{name} repeats {repeated[0]}: expected distinct values (each "
                             "method and seed is one run folder).")


def run_configs(args: RunArgs) -> list[TrainConfig]:
    """The configs of ``run``, every argument checked (before anything is trained)."""
    _check_run_arguments(args)
    out = check_destination(args.output_dir, "--output-dir", folder=True)
    for path in (*output_files(out / "results.json"), out / "results.png"):
        check_destination(path, "--output-dir")
    common = dict(args.overrides, game=args.game, constraints=tuple(args.constraints),
                  actions=args.actions, device=args.device, log=args.log, output_dir=str(out))
    if args.frames is not None:
        common["total_frames"] = args.frames
    configs = [config_from(args.preset, dict(common, method=m, seed=s))
               for m in args.methods for s in args.seeds]
    # lazy: envs and evaluation import torch
    from torchrl_fl.experiments.envs import check_game
    from torchrl_fl.experiments.evaluation import check_protocol

    check_game(configs[0].game)  # one game for all runs
    check_protocol(args.test_seeds, args.episodes, args.max_steps, 0.0, args.device)
    for c in configs:
        check_destination(Path(c.output.output_dir) / c.name, "the run folder", folder=True)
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
    keep = (f"they are kept: give another --output-dir, or delete {str(path)!r} (and its "
            "CSV and PNG) to replace them.")
    try:
        earlier = read_results(path)
    except ResultsError as err:
        raise UsageError(f"--output-dir {str(out)!r} holds a results.json that cannot be read "
                         f"({one_line(err).rstrip('.')}): {keep}") from None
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


def cmd_run(args: RunArgs) -> int:
    """The main job: train, evaluate with and without the enforcer, print the table, plot.

    One agent per method and seed; each is evaluated with and without the enforcer.
    """
    configs = run_configs(args)
    from torchrl_fl.experiments.evaluation import evaluate_runs  # lazy: evaluation imports torch

    out = Path(args.output_dir)
    start = time.perf_counter()
    if args.progress:
        print_notes(configs)
    with quiet_logger("torchrl_fl.experiments", enabled=args.progress):
        if args.progress:
            with TrainingProgress(configs):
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
    for path in write_outputs(results, out / "results.json", out / "results.png"):
        print(f"wrote {path}")
    print(f"time: training {trained - start:.0f} s, evaluation {done - trained:.0f} s")
    return 0
