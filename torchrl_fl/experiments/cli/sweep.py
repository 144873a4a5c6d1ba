"""``torchrl-fl sweep STUDY.json``: a whole study, resumable, on processes or on Ray.

:func:`cmd_sweep` checks the study and its destinations, shows one bar over the
runs left to train, calls :func:`~torchrl_fl.experiments.sweep.run_sweep` and
prints what this session of the sweep did, the study's results table and the
claims' verdicts (``--dry-run``: each run's status; ``--aggregate-only``: only
the tables, figures, claims and report rebuilt from the agent files).
"""

from __future__ import annotations

import contextlib
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchrl_fl.experiments.cli.arguments import SweepArgs, UsageError
from torchrl_fl.experiments.cli.checks import check_jobs
from torchrl_fl.experiments.cli.progress import (
    TrainingProgress,
    one_line,
    print_notes,
    quiet_logger,
)
from torchrl_fl.experiments.files import read_json
from torchrl_fl.experiments.results import format_table, read_results
from torchrl_fl.experiments.study import Study, load_study
from torchrl_fl.experiments.sweep import (
    SweepSummary,
    aggregate_study,
    check_study_destinations,
    run_sweep,
)

__all__ = ["cmd_sweep"]


def _aggregate_only(study: Study) -> int:
    check_study_destinations(study, runs=False)
    for path in aggregate_study(study):
        print(f"wrote {path}")
    _print_results(study)
    _print_verdicts(study)
    return 0


def _progress_bar(study: Study, args: SweepArgs, sweep_kwargs: dict[str, Any]) -> Any:
    """One bar over the runs left to train (a null context when there is nothing to show)."""
    if not args.progress or args.dry_run:
        return contextlib.nullcontext()
    status = run_sweep(study, dry_run=True, **sweep_kwargs).status
    todo = [r.config for r in study.runs(games=args.only_games)
            if status[r.name].state in ("pending", "partial")]
    if not todo:
        return contextlib.nullcontext()
    print_notes(todo)
    return TrainingProgress(todo)


def cmd_sweep(args: SweepArgs) -> int:
    """Run a whole study (resumable, on several processes); exit 1 if a run failed.

    Train every missing run of the study file (resuming killed ones), evaluate each
    agent with and without the enforcer, and aggregate tables, figures and the report.
    Run it again to continue.
    """
    study = load_study(args.study)
    check_jobs(args.jobs)
    if args.only_games:
        study.select_games(args.only_games)  # names a game that is not in the study
    if args.aggregate_only:
        return _aggregate_only(study)

    def stop(signum: int, frame: Any) -> None:  # kill PID: stop the workers too
        raise KeyboardInterrupt

    if args.address is not None and args.backend != "ray":
        raise UsageError(f"--address {args.address} names a Ray cluster: give --backend ray "
                         "with it.")
    sweep_kwargs = dict(jobs=args.jobs, games=args.only_games, backend=args.backend,
                        address=args.address)
    if not args.dry_run:
        check_study_destinations(study)  # before the bar and any work
    bar = _progress_bar(study, args, sweep_kwargs)
    before = signal.signal(signal.SIGTERM, stop)
    start = time.perf_counter()
    try:
        with quiet_logger("torchrl_fl.experiments", enabled=args.progress), bar:
            summary = run_sweep(study, dry_run=args.dry_run, **sweep_kwargs)
    finally:
        signal.signal(signal.SIGTERM, before)
    if args.dry_run:
        _print_dry_run(study, summary, args.only_games)
        return 0
    _print_sweep(study, summary, time.perf_counter() - start)
    return 1 if summary.failed or summary.conflicts else 0


def _print_dry_run(study: Study, summary: SweepSummary, games: Sequence[str] | None) -> None:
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


def _print_sweep(study: Study, summary: SweepSummary, seconds: float) -> None:
    """What this session of ``sweep`` did, its failures and conflicts, and the claims."""
    print(f"{study.name}: {len(summary.runs)} runs, {len(summary.skipped)} already done, "
          f"{len(summary.finished)} finished now, {len(summary.busy)} busy elsewhere, "
          f"{len(summary.failed)} failed, {len(summary.conflicts)} in conflict "
          f"({seconds:.0f} s)")
    for name, error in summary.failed:
        print(f"failed: {name}: {one_line(ValueError(error))}")
    for name, detail in summary.conflicts:
        print(f"conflict: {name}: {detail}")
    print(f"results: {study.results_dir}")
    _print_results(study)
    _print_verdicts(study)


def _print_results(study: Study) -> None:
    """The study's results table, as ``run`` prints its own (nothing before any agent is done)."""
    path = Path(study.results_dir) / "results.json"
    if not path.exists():
        return
    rows = read_results(path).summary()
    if rows:
        print(format_table(rows))


def _print_verdicts(study: Study) -> None:
    """One line per claim from the study's ``claims.json`` (nothing when there is none)."""
    path = Path(study.results_dir) / "claims.json"
    if not path.exists():
        return
    for claim in read_json(path)["claims"]:
        print(f"claim {claim['number']}: {claim['verdict']:<18} {claim['claim']}")
