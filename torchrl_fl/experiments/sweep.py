"""Run a whole study (games x constraints x methods x seeds), stopped and resumed at will.

A *study* is a JSON file (``studies/minatar.json`` is the paper's study at
CPU scale): the games, the constraints of each game, the methods, the training
and test seeds, the evaluation protocol, a training preset and overrides.
:func:`~torchrl_fl.experiments.study.load_study` reads and checks it;
:meth:`Study.runs` expands the matrix into one :class:`Run` (one trained agent)
per game, constraint, method and training seed; :func:`run_sweep` does the
work that is missing:

1. **train** each run on one of ``jobs`` worker processes (each with one torch
   thread), or as a Ray task on a local Ray or a cluster (``backend="ray"``,
   :mod:`~torchrl_fl.experiments.ray_sweep`), resuming a killed run from its
   checkpoint (:func:`~torchrl_fl.experiments.recipes.train`);
2. **evaluate** each trained agent with and without the enforcer (the paper's
   protocol, :func:`~torchrl_fl.experiments.evaluation.evaluate_runs`) and write
   its *agent file* at once, atomically;
3. **aggregate** every agent file into the study's tables, figures, claim
   verdicts and report (:func:`aggregate_study`), after each finished run (one
   aggregation at a time under ``runs_dir/.aggregate.lock``, so of two sweeps
   side by side the last to aggregate writes tables with every agent file).

A run whose agent file exists (same config, same protocol) is skipped; a run
whose ``final.pt`` holds the full budget is only evaluated; a run with a
checkpoint resumes from it. So killing a sweep loses at most the frames since
the last checkpoint, and the same command continues it. A lock file per run
keeps two sweeps from training the same agent at the same time; under it, the
temporary files that killed writers left in the run folder are removed.

Nothing is trusted unread: a truncated or corrupt ``checkpoint.pt``,
``final.pt``, ``metrics.csv``, timing or agent file makes its run ``"damaged"``
(:class:`RunStatus`): the sweep reports it as failed, in one line naming the
file and what to do, and never writes over it; the other runs go on. A damaged
``sittings.json`` stops the sweep before any work, for the same reason.

Files (paths relative to the working directory):

- ``runs_dir/<run>/``: the run folders (checkpoints; keep them out of git);
- ``results_dir/agents/<run>.json``: per-agent evaluation (:data:`AGENT_SCHEMA`:
  the :class:`~torchrl_fl.experiments.results.Results` document with the config,
  protocol and versions, plus timings);
- ``results_dir/curves/<run>.csv``: the run's learning curve (``metrics.csv``);
- ``results_dir/results.json``, ``results.csv``: every agent merged and the
  summary over training seeds; ``cells.csv``: one line per cell;
- ``results_dir/figures/<panel>.png``: violations against reward per game and
  constraint (the paper's format); ``figures/curves__<game>.png``: learning curves;
- ``results_dir/claims.json`` and ``report.rst``: the claims the study names judged
  on the results (:func:`~torchrl_fl.experiments.claims.evaluate_claims`), and a
  Sphinx fragment with all of it;
- ``results_dir/sittings.json``: when each session of the sweep (one ``sweep``
  command) ran and what it finished (one entry per session, with a unique ``id``;
  updated under ``runs_dir/.sittings.lock``, so sweeps running side by side lose no
  entry).

Only small text and PNG files go under ``results_dir``, never checkpoints.

Example:
    >>> study = Study.from_dict({
    ...     "name": "demo", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"]},
    ...     "methods": ["baseline", "dfa-onehot"], "train_seeds": [0, 1],
    ...     "overrides": {"total_frames": 1000}})
    >>> len(study.cells()), len(study.runs())
    (2, 4)
    >>> study.runs()[1].name
    'MinAtar-Breakout-v1__dfa-onehot__no-1d-dithering__s0'
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import logging
import math
import multiprocessing
import os
import secrets
import signal
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait as wait_connections
from pathlib import Path
from typing import Any

from torchrl_fl.experiments.checkpoint import CheckpointError, ResultsError, load_checkpoint
from torchrl_fl.experiments.claims import EndOfTrainingTable, evaluate_claims, row_table
from torchrl_fl.experiments.config import (
    RESUMABLE_FIELDS,
    ConfigError,
    TrainConfig,
    check_choice,
    check_int,
    config_differences,
)
from torchrl_fl.experiments.files import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_writable,
    read_json,
    remove_stale_temp_files,
    utc_now,
)
from torchrl_fl.experiments.game_ids import slug
from torchrl_fl.experiments.plot import learning_curves_figure, make_figure, save_figure
from torchrl_fl.experiments.ray_sweep import BACKENDS, require_ray, run_on_ray
from torchrl_fl.experiments.report import (
    end_of_training_table,
    read_curve,
    read_sessions,
    render_report,
)
from torchrl_fl.experiments.results import (
    MeanCI,
    Results,
    SummaryRow,
    write_results,
    write_summary_csv,
)
from torchrl_fl.experiments.study import Run, Study, StudyError

__all__ = [
    "AGENT_SCHEMA",
    "RunStatus",
    "SweepSummary",
    "aggregate_study",
    "check_study_destinations",
    "run_status",
    "run_sweep",
    "train_parallel",
]

logger = logging.getLogger(__name__)

AGENT_SCHEMA = "torchrl_fl.sweep.agent/1"
"""Identifier of the per-agent file layout (``results_dir/agents/<run>.json``)."""



# --------------------------------------------------------------------------- run status


@dataclass(frozen=True)
class RunStatus:
    """Where a run stands.

    Attributes:
        state: ``"done"`` (its agent file is complete), ``"trained"`` (``final.pt``
            holds the full budget; evaluation missing), ``"partial"`` (a
            checkpoint short of the budget), ``"pending"`` (nothing yet),
            ``"conflict"`` (trained with other settings) or ``"damaged"`` (its
            agent file, ``final.pt`` or ``checkpoint.pt`` is truncated or
            corrupt; the sweep leaves it alone).
        frames: Frames trained so far.
        detail: For ``"conflict"`` and ``"damaged"``: the file, what is wrong
            and what to do.
    """

    state: str
    frames: int
    detail: str = ""


def _same_config(saved: Mapping[str, Any], config: TrainConfig) -> bool:
    """Whether an agent file's config learns what ``config`` does (``fields.NOT_LEARNED`` aside)."""
    return not config_differences(saved, config)


_WARNED_MISMATCHES: set[Path] = set()


def _check_agent_file(path: Path, doc: Any) -> None:
    """Raise StudyError (naming ``path`` and the fix) unless ``doc`` has every field read later."""

    def damaged(problem: str) -> StudyError:
        return StudyError(f"Agent file {str(path)!r} is damaged ({problem}): delete it to "
                          "evaluate the run again.")

    if not isinstance(doc, dict):
        raise damaged(f"expected a JSON object, got {type(doc).__name__}")
    for key, kind, word in (("cell", str, "string"), ("timing", dict, "object"),
                            ("results", dict, "object")):
        if not isinstance(doc.get(key), kind):
            raise damaged(f"{key!r} is missing or not a JSON {word}")
    if doc.get("curve") is not None and not isinstance(doc["curve"], str):
        raise damaged(f"'curve' is {doc['curve']!r}, not a path")
    for key, value in doc["timing"].items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise damaged(f"timing {key!r} is {value!r}, not a number")
    runs = doc["results"].get("runs")
    if (not isinstance(runs, list) or not runs or not isinstance(runs[0], dict)
            or not isinstance(runs[0].get("config"), dict)):
        raise damaged("'results.runs' lacks the run's config")
    if not isinstance(doc["results"].get("protocol"), dict):
        raise damaged("'results.protocol' is missing")
    try:
        Results.from_dict(doc["results"])
    except ResultsError as err:
        raise damaged(str(err).rstrip(".")) from None


def _read_agent_file(study: Study, run: Run) -> dict[str, Any] | None:
    """The run's agent file if it is complete and matches the study (else None).

    Raises:
        StudyError: If the file exists but is not valid JSON or lacks a field (it is
            never evaluated over: the message says to delete it).
    """
    path = study.agent_path(run)
    if not path.exists():
        return None
    doc = read_json(path, error=StudyError, what="Agent file",
                    fix="delete it to evaluate the run again")
    if isinstance(doc, dict) and doc.get("schema") == AGENT_SCHEMA:
        _check_agent_file(path, doc)
        ok = (_same_config(doc["results"]["runs"][0]["config"], run.config)
              and all(doc["results"]["protocol"].get(k) == v
                      for k, v in study.protocol().items()))
    elif isinstance(doc, dict) and "schema" in doc:
        ok = False  # another layout: written by another version, redone
    else:
        _check_agent_file(path, doc)  # raises: not an agent file at all
        ok = False
    if not ok:
        if path not in _WARNED_MISMATCHES:
            _WARNED_MISMATCHES.add(path)
            logger.warning("%s does not match the study's config or protocol: it does not "
                           "count, and the sweep redoes it.", path)
        return None
    return doc


def _checkpoint_progress(path: Path) -> tuple[int, dict[str, Any]] | None:
    """(frames, config) of a checkpoint file, or None if there is none.

    Raises:
        CheckpointError: If the file is truncated, corrupt or incomplete.
    """
    if not path.exists():
        return None
    state = load_checkpoint(path)
    return int(state["frames"]), dict(state["config"])


def run_status(study: Study, run: Run) -> RunStatus:
    """Where ``run`` stands: evaluated, trained, part-trained or not started.

    Args:
        study: The study.
        run: One of ``study.runs()``.

    Returns:
        The :class:`RunStatus`; ``"conflict"`` (with the differing fields in
        ``detail``) when the run folder was trained with other settings than
        the study's (the sweep leaves it alone: delete it to retrain);
        ``"damaged"`` (with the file and the fix in ``detail``) when its agent
        file, ``final.pt`` or ``checkpoint.pt`` cannot be trusted.
    """
    try:
        doc = _read_agent_file(study, run)
    except StudyError as err:
        return RunStatus("damaged", 0, str(err).rstrip("."))
    if doc is not None:
        frames = doc["results"]["runs"][0]["config"].get("total_frames", 0)
        return RunStatus("done", int(frames) if isinstance(frames, int) else 0)
    for name in ("final.pt", "checkpoint.pt"):
        try:
            saved = _checkpoint_progress(run.run_dir / name)
        except CheckpointError as err:
            return RunStatus("damaged", 0, str(err).rstrip("."))
        if saved is None:
            continue
        frames, config = saved
        diff = config_differences(config, run.config, ignore=RESUMABLE_FIELDS)
        if diff:
            listed = "; ".join(f"{k}: {old!r} vs {new!r}" for k, old, new in diff)
            return RunStatus("conflict", frames, f"{run.run_dir / name} was trained with "
                             f"other settings ({listed}): delete the run folder to "
                             "retrain it with the study's")
        if name == "final.pt" and frames >= run.config.total_frames:
            return RunStatus("trained", frames)
        if name == "checkpoint.pt":
            return RunStatus("partial", frames)
    return RunStatus("pending", 0)


# --------------------------------------------------------------------------- processes

#: Errors whose message says all there is (the file, what is wrong, what to do): logged
#: in one line, without a traceback.
_SELF_EXPLAINING_ERRORS = (StudyError, ResultsError, ConfigError)


def _item_name(item: Any) -> str:
    run = item[-1] if isinstance(item, tuple) and item else item
    return str(getattr(run, "name", item))


def _worker_main(fn: Callable[[Any], Any], item: Any, conn: Any) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        value = fn(item)
    except BaseException as err:  # noqa: BLE001 - reported to the parent
        logger.error("%s failed: %s: %s", _item_name(item), type(err).__name__, err,
                     exc_info=not isinstance(err, (KeyboardInterrupt, *_SELF_EXPLAINING_ERRORS)))
        try:
            conn.send((False, err))
        except Exception:  # noqa: BLE001 - an exception that does not pickle
            conn.send((False, RuntimeError(f"{type(err).__name__}: {err}")))
    else:
        conn.send((True, value))
    finally:
        conn.close()


def _in_processes(fn: Callable[[Any], Any], items: Sequence[Any], jobs: int,
                  on_result: Callable[[int, bool, Any], None]) -> None:
    """Call ``fn(item)`` for every item, each in a fresh process, ``jobs`` at a time.

    A fresh process per item frees its memory (replay buffers) and keeps a
    crash to that item. ``on_result(index, ok, value_or_exception)`` runs in
    this process as each item finishes. On an exception here (Ctrl-C,
    SIGTERM) the running children are terminated; their checkpoints are
    atomic, so they resume later.
    """
    methods = multiprocessing.get_all_start_methods()
    # fork (where there is one) starts a child without importing torch again.
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    queue = list(enumerate(items))
    running: dict[Any, tuple[int, Any]] = {}
    try:
        while queue or running:
            while queue and len(running) < jobs:
                i, item = queue.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_worker_main, args=(fn, item, send),
                                   name=f"sweep-{getattr(item, 'name', i)}")
                proc.start()
                send.close()
                running[recv] = (i, proc)
            for conn in wait_connections(list(running)):
                i, proc = running.pop(conn)
                try:
                    ok, value = conn.recv()
                except EOFError:
                    proc.join()
                    ok, value = False, RuntimeError(
                        f"worker process for item {i} died (exit code {proc.exitcode}).")
                conn.close()
                proc.join()
                on_result(i, ok, value)
    finally:
        for _, proc in running.values():
            proc.terminate()
        for _, proc in running.values():
            proc.join()


class _LogMetricsRows:
    """Training callback (picklable) that logs each metrics row of a run."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, row: dict[str, float]) -> None:
        logger.info("%s: %d frames, %.0f fps, episode reward %.2f, violations %s", self.name,
                    row["frames"], row["fps"], row["episode_reward"],
                    {k.split("/", 1)[1]: round(v, 2) for k, v in row.items()
                     if k.startswith("violations/")})


def _train_task(config: TrainConfig) -> Path:
    from torchrl_fl.experiments import recipes  # lazy: training imports torch

    return recipes.train(config, progress=False, resume=True,
                         callback=_LogMetricsRows(f"{config.method} s{config.seed}"))


def train_parallel(configs: Sequence[TrainConfig], *, jobs: int = 2,
                   progress: bool = False) -> list[Path]:
    """Train (or resume) every config, ``jobs`` at a time, each in its own process.

    Each process trains with ``config.num_threads`` torch threads (1 by
    default), so ``jobs`` should be the number of cores. With ``jobs=1`` the
    runs train one after the other in this process.

    Args:
        configs: The runs' settings.
        jobs: Runs trained at the same time.
        progress: Show a progress bar (only with ``jobs=1``; else each run logs
            its metrics rows).

    Returns:
        The run folders, in the order of ``configs``.

    Raises:
        Exception: The first failure of a run (after the other runs finished).
    """
    from torchrl_fl.experiments import recipes  # lazy: training imports torch

    jobs = max(1, min(jobs, len(configs)))
    for i, c in enumerate(configs, 1):
        logger.info("run %d/%d: %s seed %d, %d frames -> %s", i, len(configs), c.method, c.seed,
                    c.total_frames, Path(c.output.output_dir) / c.name)
    if jobs == 1:
        return [recipes.train(c, progress=progress, resume=True,
                              callback=None if progress else _LogMetricsRows(
                                  f"{c.method} s{c.seed}"))
                for c in configs]
    out: list[Any] = [None] * len(configs)
    errors: list[BaseException] = []

    def done(i: int, ok: bool, value: Any) -> None:
        out[i] = value
        if not ok:
            errors.append(value)

    _in_processes(_train_task, list(configs), jobs, done)
    if errors:
        raise errors[0]
    return out


# --------------------------------------------------------------------------- one run


@contextlib.contextmanager
def _run_lock(run: Run) -> Iterator[bool]:
    """Hold ``runs_dir/.<run>.lock`` (True), or yield False if another process holds it."""
    path = Path(run.config.output.output_dir) / f".{run.name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _clocks() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _curve_seconds(path: Path) -> float:
    return math.fsum(float(r["time_s"]) for r in read_curve(path) if r.get("time_s"))


_TIMING = ("train_wall_s", "train_cpu_s", "sittings")
_TIMING_FIX = "delete it (the run's training time then counts from this sitting on)"


def _read_timing(path: Path) -> dict[str, float]:
    """The run's training time over the sessions so far (``sweep_timing.json``), checked.

    Its ``"sittings"`` key counts the sessions that trained the run.
    """
    if not path.exists():
        return {"train_wall_s": 0.0, "train_cpu_s": 0.0, "sittings": 0}
    timing = read_json(path, error=StudyError, what="Timing file", fix=_TIMING_FIX)
    if not isinstance(timing, dict) or any(
            isinstance(timing.get(k), bool) or not isinstance(timing.get(k), int | float)
            or not math.isfinite(timing[k]) for k in _TIMING):
        raise StudyError(f"Timing file {str(path)!r} is damaged (expected numbers "
                         f"{list(_TIMING)}): {_TIMING_FIX}.")
    return timing


def _train(run: Run, timing: dict[str, float], timing_path: Path) -> dict[str, float]:
    """Train (or resume) ``run`` and add this session's training time to its timing file."""
    from torchrl_fl.experiments import recipes  # lazy: training imports torch

    logger.info("Training %s (%d frames).", run.name, run.config.total_frames)
    wall, cpu = _clocks()
    recipes.train(run.config, progress=False, resume=True, callback=_LogMetricsRows(run.name))
    now_wall, now_cpu = _clocks()
    timing = {"train_wall_s": timing["train_wall_s"] + now_wall - wall,
              "train_cpu_s": timing["train_cpu_s"] + now_cpu - cpu,
              "sittings": timing["sittings"] + 1}
    atomic_write_json(timing_path, timing)
    return timing


def _evaluate(study: Study, run: Run) -> tuple[Results, float, float]:
    """The study's protocol on the trained ``run``, with its wall and CPU seconds."""
    import torch  # lazy: the sweep's driver reads and aggregates files without torch

    from torchrl_fl.experiments import evaluation  # lazy: evaluation imports torch

    logger.info("Evaluating %s.", run.name)
    wall, cpu = _clocks()
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, run.config.num_threads))
    try:
        results = evaluation.evaluate_runs(
            [run.run_dir], test_seeds=study.test_seeds, episodes=study.episodes,
            enforcer=(False, True), lookahead=study.lookahead, max_steps=study.max_steps,
            eval_epsilon=study.eval_epsilon, device=study.device)
    finally:
        torch.set_num_threads(threads)
    now_wall, now_cpu = _clocks()
    return results, now_wall - wall, now_cpu - cpu


def _write_agent_file(study: Study, run: Run, timing: dict[str, float]) -> None:
    """Copy the run's learning curve, evaluate it and write its agent file (atomically)."""
    metrics = run.run_dir / "metrics.csv"
    if metrics.exists():
        data = metrics.read_bytes()
        read_curve(metrics)  # a damaged curve is reported, never copied
        atomic_write_bytes(study.curve_path(run), data)
    results, eval_wall, eval_cpu = _evaluate(study, run)
    train_s = _curve_seconds(metrics) if metrics.exists() else 0.0
    doc = {
        "schema": AGENT_SCHEMA, "study": study.name, "cell": run.cell.name,
        "panel": run.cell.panel, "run": run.name, "seed": run.seed,
        "curve": str(study.curve_path(run).relative_to(study.results_dir))
        if metrics.exists() else None,
        "timing": {**timing, "train_frames": run.config.total_frames,
                   "train_loop_s": train_s,
                   "train_fps": run.config.total_frames / train_s if train_s else None,
                   "eval_wall_s": eval_wall, "eval_cpu_s": eval_cpu,
                   "eval_steps": sum(e.steps for e in results.episodes)},
        "results": results.to_dict(),
    }
    # one line of JSON: the agent files are for machines (and about 10 KB each)
    atomic_write_text(study.agent_path(run),
                      json.dumps(doc, sort_keys=True, allow_nan=False) + "\n")
    logger.info("Wrote %s.", study.agent_path(run))


def _train_and_evaluate(task: tuple[Study, Run]) -> dict[str, Any]:
    """Train (or resume) one run if needed, evaluate it, write its curve and agent file.

    Runs in a worker process (or a Ray task) under the run's lock; returns the
    run's ``state``: ``"busy"`` (another process holds the lock), ``"done"``
    (another sweep finished it meanwhile) or ``"evaluated"``.
    """
    study, run = task
    with _run_lock(run) as locked:
        if not locked:
            logger.warning("%s is being worked on by another process: skipped.", run.name)
            return {"run": run.name, "state": "busy"}
        for stale in remove_stale_temp_files(run.run_dir):
            logger.info("Removed %s, left by a killed writer.", stale)
        status = run_status(study, run)
        if status.state == "done":  # finished by another sweep since this one looked
            return {"run": run.name, "state": "done"}
        if status.state in ("conflict", "damaged"):
            raise StudyError(f"{run.name}: {status.detail}.")
        timing_path = run.run_dir / "sweep_timing.json"
        timing = _read_timing(timing_path)
        if status.state != "trained":
            timing = _train(run, timing, timing_path)
        _write_agent_file(study, run, timing)
        return {"run": run.name, "state": "evaluated"}


# --------------------------------------------------------------------------- the sweep


def check_study_destinations(study: Study, *, runs: bool = True) -> None:
    """Refuse a study whose ``results_dir`` (or, with ``runs``, ``runs_dir``) cannot be written.

    Called before any work, so a folder that cannot be created is one line, not a
    traceback after the first run trained.

    Raises:
        DestinationError: Naming the study key, the folder and why.
    """
    keys = ("results_dir", "runs_dir") if runs else ("results_dir",)
    for key in keys:
        check_writable(getattr(study, key), f"{study.source}: {key}", folder=True)


@dataclass
class SweepSummary:
    """What a sweep did.

    Attributes:
        runs: Names of the runs in scope.
        skipped: Runs that were already done.
        finished: Runs trained and/or evaluated by this sweep (a run another sweep
            finished meanwhile counts as skipped).
        busy: Runs another process was working on.
        failed: ``(run, error message)`` of each run that failed, damaged runs included
            (the message names the damaged file and what to do).
        conflicts: ``(run, detail)`` of each run folder trained with other settings
            than the study's (left alone).
        status: Each run's :class:`RunStatus` before the sweep.
        written: Files written by the last aggregation.
    """

    runs: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    finished: list[str] = field(default_factory=list)
    busy: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    conflicts: list[tuple[str, str]] = field(default_factory=list)
    status: dict[str, RunStatus] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)



@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (blocking; created if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@contextlib.contextmanager
def _sessions_lock(study: Study) -> Iterator[Path]:
    """Hold ``runs_dir/.sittings.lock`` (blocking) and yield ``results_dir/sittings.json``.

    ``sittings.json`` records the sweep's sessions (one per ``sweep`` command); the
    lock file goes with the run locks, out of the results (which are committed).
    """
    lock = Path(study.runs_dir) / ".sittings.lock"
    Path(study.results_dir).mkdir(parents=True, exist_ok=True)
    with _file_lock(lock):
        yield Path(study.results_dir) / "sittings.json"


def _record_session(study: Study, session: dict[str, Any]) -> None:
    """Add or update this session in ``sittings.json`` (read, changed and written under a lock).

    Raises:
        StudyError: If ``sittings.json`` is not a valid list of sessions (it is left as it is).
    """
    with _sessions_lock(study) as path:
        sessions = read_sessions(path)
        sessions = [s for s in sessions if s.get("id") != session["id"]] + [dict(session)]
        atomic_write_json(path, sessions)


def _check_sweep_arguments(study: Study, jobs: Any, backend: str, address: str | None) -> None:
    """Refuse a bad ``jobs``, backend or address before any work (and say how to get Ray)."""
    try:
        check_int("jobs", jobs, low=1)
        check_choice("backend", backend, BACKENDS, what="a sweep backend")
    except ConfigError as err:  # a bad argument of the sweep, as the study's own errors
        raise StudyError(str(err)) from None
    if address is not None and backend != "ray":
        raise StudyError(f"address={address!r} names a Ray cluster; expected backend='ray' "
                         f"with it, got backend={backend!r}.")
    if backend == "ray":
        require_ray()  # before any work: say how to install it
        if study.device.startswith("cuda") and study.resources.gpus == 0:
            raise StudyError(f"{study.source}: device={study.device!r} on the Ray backend needs "
                             "a GPU per agent: expected resources.gpus > 0 (Ray hides the GPUs "
                             "from tasks that ask for none).")


def _survey(study: Study, runs: Sequence[Run]) -> tuple[SweepSummary, list[Run]]:
    """Each run's status before the sweep, and the runs it has to work on."""
    summary = SweepSummary(runs=[r.name for r in runs])
    summary.status = {r.name: run_status(study, r) for r in runs}
    summary.skipped = [r.name for r in runs if summary.status[r.name].state == "done"]
    summary.conflicts = [(r.name, summary.status[r.name].detail) for r in runs
                         if summary.status[r.name].state == "conflict"]
    todo = [r for r in runs
            if summary.status[r.name].state not in ("done", "conflict", "damaged")]
    return summary, todo


class _Session:
    """One ``sweep`` command at work: its record in ``sittings.json`` and its summary.

    After each finished run (:meth:`on_result`) the record is updated and the whole
    study aggregated again, so the tables, figures and report are never more than
    one run behind.
    """

    def __init__(self, study: Study, summary: SweepSummary, todo: Sequence[Run], *,
                 jobs: int, backend: str) -> None:
        self.study, self.summary, self.todo = study, summary, list(todo)
        damaged = [(r, summary.status[r].detail) for r in summary.runs
                   if summary.status[r].state == "damaged"]
        for name, detail in summary.conflicts:
            logger.error("%s: %s.", name, detail)
        for name, detail in damaged:
            logger.error("%s: %s.", name, detail)
            summary.failed.append((name, detail))
        started = utc_now()
        self.record = {"id": f"{started}/{os.getpid()}/{secrets.token_hex(4)}",
                       "started": started, "updated": started, "jobs": jobs,
                       "backend": backend, "finished": [],
                       "failed": [name for name, _ in damaged]}

    def record_and_aggregate(self) -> None:
        """Write this session's record, then aggregate the study (a failure is logged)."""
        study = self.study
        try:
            _record_session(study, self.record)
            # One aggregation at a time over all sweeps of the study: the last one to run
            # then sees every agent file written before it, and no older table overwrites it.
            with _file_lock(Path(study.runs_dir) / ".aggregate.lock"):
                self.summary.written = aggregate_study(study)
        except (StudyError, ResultsError) as err:  # a damaged file: said in one line
            logger.error("Aggregating %s failed; the runs go on (rerun with --aggregate-only "
                         "once it is fixed): %s", study.name, err)
        except Exception:  # noqa: BLE001 - the agent file is written; keep training
            logger.exception("Aggregating %s failed; the runs go on (rerun with "
                             "--aggregate-only once it is fixed).", study.name)

    def on_result(self, i: int, ok: bool, value: Any) -> None:
        """Count what became of ``todo[i]``, record it and aggregate."""
        run, summary = self.todo[i], self.summary
        if not ok:
            summary.failed.append((run.name, f"{type(value).__name__}: {value}"))
            self.record["failed"].append(run.name)
        elif value["state"] == "busy":
            summary.busy.append(run.name)
        elif value["state"] == "done":  # another sweep finished it first: not this session's
            summary.skipped.append(run.name)
        else:
            summary.finished.append(run.name)
            self.record["finished"].append(run.name)
        self.record["updated"] = utc_now()
        self.record_and_aggregate()
        logger.info("%s: %d/%d runs done (%d failed).", self.study.name,
                    len(summary.skipped) + len(summary.finished), len(summary.runs),
                    len(summary.failed))


def _one_after_another(tasks: Sequence[tuple[Study, Run]],
                       on_result: Callable[[int, bool, Any], None]) -> None:
    """:func:`_train_and_evaluate` each task in this process; a failure does not stop the rest."""
    for i, task in enumerate(tasks):
        try:
            value, ok = _train_and_evaluate(task), True
        except Exception as err:  # noqa: BLE001 - one failed run does not stop the study
            logger.error("%s failed: %s", task[1].name, err,
                         exc_info=not isinstance(err, _SELF_EXPLAINING_ERRORS))
            value, ok = err, False
        on_result(i, ok, value)


def run_sweep(
    study: Study,
    *,
    jobs: int = 2,
    games: Iterable[str] | None = None,
    dry_run: bool = False,
    backend: str = "local",
    address: str | None = None,
) -> SweepSummary:
    """Do every run of ``study`` that is not done yet, then aggregate.

    Args:
        study: The study.
        jobs: Runs worked on at the same time, each in its own process (one
            torch thread each, so the number of cores). ``1`` works in this process.
            On the Ray backend: the size of a local Ray started for the sweep
            (``jobs * study.resources.cpus`` CPUs); a cluster's resources decide there.
        games: Only these games (env ids or short names); the aggregation still
            covers every agent file of the study.
        dry_run: Only report each run's status (nothing is trained or written).
        backend: ``"local"`` (worker processes on this machine) or ``"ray"`` (one Ray
            task per run, with ``study.resources``; :mod:`~torchrl_fl.experiments.ray_sweep`).
            Both give the same guarantees: finished runs skipped, partial ones resumed,
            a run never trained twice at once, aggregation after each finished run.
        address: The Ray cluster to join (``"auto"``, ``"HOST:PORT"``); ``None`` starts a
            local Ray for the sweep. Only with ``backend="ray"``.

    Returns:
        The :class:`SweepSummary`.

    Raises:
        StudyError: If a game in ``games`` is not in the study, ``jobs`` is not an int
            >= 1, the backend is unknown, ``backend="ray"`` without the ``ray`` package
            (the message says how to install it), an address without the Ray backend, or
            ``results_dir/sittings.json`` is damaged (nothing is trained then, and the
            file is left as it is).
    """
    _check_sweep_arguments(study, jobs, backend, address)
    runs = study.runs(games=games)
    summary, todo = _survey(study, runs)
    if dry_run:
        return summary
    check_study_destinations(study)
    with _sessions_lock(study) as path:
        read_sessions(path)  # refuse now, before any work, rather than lose the record
    session = _Session(study, summary, todo, jobs=jobs, backend=backend)
    logger.info("%s: %d runs, %d done, %d to do, %d at a time.", study.name, len(runs),
                len(summary.skipped), len(todo), jobs)
    session.record_and_aggregate()
    tasks = [(study, r) for r in todo]
    if tasks:
        # Import the training code once, here: every forked worker of this session then runs
        # the same code, even if the files change on disk while the study runs.
        from torchrl_fl.experiments import dqn, evaluation, ppo, recipes  # noqa: F401
    if backend == "ray":
        # an agent collecting through a RayCollector starts num_workers actors of one CPU
        extra = max((r.config.num_workers for r in todo if r.config.collector == "ray"),
                    default=0)
        run_on_ray(_train_and_evaluate, tasks, session.on_result, resources=study.resources,
                   address=address, jobs=jobs, extra_cpus=extra,
                   names=[f"agent:{r.name}" for r in todo])
    elif jobs == 1:
        _one_after_another(tasks, session.on_result)
    elif tasks:
        _in_processes(_train_and_evaluate, tasks, jobs, session.on_result)
    return summary


# --------------------------------------------------------------------------- aggregation


def _load_agents(study: Study) -> list[tuple[Run, dict[str, Any]]]:
    out = []
    for run in study.runs():
        doc = _read_agent_file(study, run)
        if doc is not None:
            out.append((run, doc))
    return out


def aggregate_study(study: Study) -> list[Path]:
    """Merge the study's agent files into its tables, figures, claims and report.

    Every file is written atomically, so a reader never sees half of one;
    with no agent file yet, the tables are empty and the report says so.

    Args:
        study: The study.

    Returns:
        The files written (under ``study.results_dir``).
    """
    out = Path(study.results_dir)
    agents = _load_agents(study)
    episodes = [e for _, d in agents for e in Results.from_dict(d["results"]).episodes]
    runs = [{**d["results"]["runs"][0], "cell": d["cell"], "timing": d["timing"]}
            for _, d in agents]
    protocol = dict(agents[0][1]["results"]["protocol"]) if agents else dict(study.protocol())
    results = Results(episodes, runs=runs, protocol={**protocol, "study": study.name})
    rows = results.summary()
    end_of_training = end_of_training_table(study, agents)
    written = [write_results(results, out / "results.json"),
               write_summary_csv(rows, out / "results.csv"),
               _write_cells_csv(study, rows, end_of_training, out / "cells.csv")]
    figures = {}
    for game, constraint in study.panels():
        panel_rows = [r for r in rows if r.game == game and r.constraints == (constraint,)]
        if panel_rows:
            path = out / "figures" / f"{slug(game)}__{constraint}.png"
            figures[(game, constraint)] = save_figure(make_figure(panel_rows), path)
    curves = {}
    for game in study.games:
        fig = _curves_figure(study, game)
        if fig is not None:
            curves[game] = save_figure(fig, out / "figures" / f"curves__{slug(game)}.png")
    claims = evaluate_claims(study, rows, end_of_training)
    written.append(atomic_write_json(out / "claims.json", {
        "study": study.name, "updated": utc_now(),
        "claims": [c.to_dict() for c in claims]}))
    written += [*figures.values(), *curves.values()]
    report = render_report(study, agents, rows, claims, end_of_training, figures, curves)
    written.append(atomic_write_text(out / "report.rst", report))
    return written


def _write_cells_csv(study: Study, rows: Sequence[SummaryRow],
                     end_of_training: EndOfTrainingTable, path: Path) -> Path:
    """``cells.csv``: one line per cell, with and without the enforcer, and at training's end."""
    table = row_table(rows)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["cell", "game", "constraint", "method", "agents", "agents_planned",
                     "reward_off", "reward_off_ci95", "violations_off", "violations_off_ci95",
                     "reward_on", "reward_on_ci95", "violations_on", "violations_on_ci95",
                     "intervention_rate_on", "violations_late_training",
                     "violations_late_training_ci95", "reward_late_training",
                     "reward_late_training_ci95"])

    def num(x: float) -> str:
        return "" if math.isnan(x) else f"{x:.6g}"

    for cell in study.cells():
        off = table.get((cell.game, cell.constraint, cell.method, False))
        on = table.get((cell.game, cell.constraint, cell.method, True))
        values = []
        for row in (off, on):
            for stat in ("reward", "violations_total"):
                m = getattr(row, stat) if row is not None else MeanCI(math.nan, math.nan, 0)
                values += [num(m.mean), num(m.ci)]
        trained = end_of_training.get((cell.game, cell.constraint, cell.method))
        end_values = [num(x) for m in trained for x in (m.mean, m.ci)] if trained else [""] * 4
        writer.writerow([cell.name, cell.game, cell.constraint, cell.method,
                         off.n_agents if off else 0, len(study.train_seeds), *values,
                         num(on.intervention_rate.mean) if on else "", *end_values])
    return atomic_write_text(path, buf.getvalue())


def _curves_figure(study: Study, game: str) -> Any:
    """Learning curves of one game (reward and violations against frames, mean over seeds).

    Returns:
        The figure (:func:`~torchrl_fl.experiments.plot.learning_curves_figure`), or
        None when no run of the game has a learning curve yet.
    """
    data: dict[tuple[str, str], dict[int, list[tuple[float, float]]]] = {}
    for run in study.runs(games=[game]):
        path = study.curve_path(run)
        if not path.exists():
            continue
        step = run.config.output.log_every_frames
        series = data.setdefault((run.cell.constraint, run.cell.method), {})
        for r in read_curve(path):
            reward = r.get("episode_reward") or ""
            viol = r.get(f"violations/{run.cell.constraint}") or ""
            if reward and viol:
                key = round(int(r["frames"]) / step) * step
                series.setdefault(key, []).append((float(reward), float(viol)))
    if not data:
        return None
    acting = ("epsilon-greedy" if study.runs(games=[game])[0].config.algo == "dqn"
              else "actions sampled from the policy")
    title = (f"Learning curves (mean over training seeds; {acting}, shaped methods trained "
             "with the penalty)")
    return learning_curves_figure(data, game, study.games[game], study.methods, title)
