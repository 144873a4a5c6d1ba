"""A study's ``report.rst``, and the files it is built from (learning curves, sessions).

:func:`render_report` writes the Sphinx fragment that
:func:`~torchrl_fl.experiments.sweep.aggregate_study` saves as
``results_dir/report.rst``: progress, the verdicts of the study's claims
(:mod:`torchrl_fl.experiments.claims`), every cell, the end-of-training table,
figures and learning curves, one function per section. :func:`end_of_training_table`
reads violations and reward over the last part of training from the learning
curves; :func:`read_curve` and :func:`read_sessions` (the sweep's sessions in
``sittings.json``) read and check the files the sweep writes.

Example:
    >>> from torchrl_fl.experiments.claims import evaluate_claims
    >>> from torchrl_fl.experiments.study import Study
    >>> study = Study.from_dict({"name": "x", "games": {"MinAtar/Breakout-v1": [
    ...     "no-1d-dithering"]}, "methods": ["baseline"], "train_seeds": [0],
    ...     "claims": ["enforcer-zero-violations"], "results_dir": "/nonexistent/x"})
    >>> text = render_report(study, [], [], evaluate_claims(study, []), {}, {}, {})
    >>> "Verdict: **not yet measured**" in text
    True
"""

from __future__ import annotations

import csv
import math
import os
import statistics
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

from torchrl_fl.experiments.claims import (
    END_OF_TRAINING_SHARE,
    ClaimVerdict,
    EndOfTrainingTable,
    format_mean,
    row_table,
)
from torchrl_fl.experiments.files import read_json, utc_now
from torchrl_fl.experiments.game_ids import short_game
from torchrl_fl.experiments.results import MeanCI, SummaryRow, mean_ci
from torchrl_fl.experiments.study import Run, Study, StudyError

__all__ = ["end_of_training_table", "projection_table", "read_curve", "read_sessions",
           "render_report"]


# --------------------------------------------------------------------------- files read


def _curve_advice(path: Path) -> str:
    if path.parent.name == "curves":  # results_dir/curves/<run>.csv, a copy of metrics.csv
        agent = path.parent.parent / "agents" / f"{path.stem}.json"
        return f"delete it and {str(agent)!r} to write both again from the run folder"
    return ("delete it to evaluate the run without a learning curve, or delete the run "
            "folder to train it again")


def read_curve(path: Path, ints: Sequence[str] = ("frames",)) -> list[dict[str, str]]:
    """The rows of a learning curve (a run's ``metrics.csv`` or its copy), checked.

    Args:
        path: The CSV file.
        ints: Columns that must be there, holding ints (the others: numbers or empty).

    Raises:
        StudyError: If a row is cut short or has extra cells, a column of ``ints``
            is missing or not an int, or a cell is not a number (the message names
            the file, the line and the fix).
    """

    def damaged(problem: str) -> StudyError:
        return StudyError(f"Learning curve {str(path)!r} is damaged ({problem}): "
                          f"{_curve_advice(path)}.")

    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            header = reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise damaged(str(err)) from None
    for column in ints:
        if column not in header:
            raise damaged(f"no {column!r} column")
    for line, row in enumerate(rows, 2):
        if None in row or None in row.values():
            raise damaged(f"line {line} has {len(header)} cells expected")
        for column in ints:
            if not row[column].isdigit():
                raise damaged(f"line {line}: {column}={row[column]!r} is not an int")
        for column, value in row.items():
            try:
                float(value or 0)
            except ValueError:
                raise damaged(f"line {line}: {column}={value!r} is not a number") from None
    return rows


def read_sessions(path: Path) -> list[dict[str, Any]]:
    """The sweep's sessions recorded in ``sittings.json`` (none when it does not exist), checked.

    Each session is one ``sweep`` command: its ``id``, ``started`` and ``updated``
    times, ``jobs``, ``backend`` and the runs it ``finished`` and ``failed``.

    Raises:
        StudyError: If the file is not valid JSON or not a list of sessions (the
            message names the file; it is never written over).
    """
    if not path.exists():
        return []
    fix = "fix it or move it away (the sweep never writes over it)"
    sessions = read_json(path, error=StudyError, what="Sittings file", fix=fix)

    def damaged(problem: str) -> StudyError:
        return StudyError(f"Sittings file {str(path)!r} is damaged ({problem}): {fix}.")

    if not isinstance(sessions, list):
        raise damaged(f"expected a JSON list of sittings, got {type(sessions).__name__}")
    for i, s in enumerate(sessions):
        if not isinstance(s, dict):
            raise damaged(f"sitting {i} is {s!r}, not a JSON object")
        for key in ("started", "updated"):
            try:
                datetime.fromisoformat(s[key])
            except (KeyError, TypeError, ValueError):
                raise damaged(f"sitting {i} has {key}={s.get(key)!r}, not an ISO time") from None
    return sessions


def _end_of_training_means(curve: Path, constraint: str,
                           total_frames: int) -> tuple[float, float]:
    """(violations, reward) per training episode over the last 20% of frames.

    The share is :data:`~torchrl_fl.experiments.claims.END_OF_TRAINING_SHARE`.

    These are the epsilon-greedy training episodes (shaped methods with the
    penalty): unlike the greedy test episodes, they show how well an agent
    recovers from the random actions that epsilon forces on it.
    """
    start = total_frames * (1 - END_OF_TRAINING_SHARE)
    rows = [r for r in read_curve(curve)
            if int(r["frames"]) > start and r.get("episode_reward")
            and r.get(f"violations/{constraint}")]
    if not rows:
        return math.nan, math.nan
    return (math.fsum(float(r[f"violations/{constraint}"]) for r in rows) / len(rows),
            math.fsum(float(r["episode_reward"]) for r in rows) / len(rows))


def _per_cell_means(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]],
                    read: Callable[[Path, Run], tuple[float, float] | None],
                    ) -> dict[tuple[str, str, str], tuple[MeanCI, MeanCI]]:
    """Per cell, two means read from each agent's curve, each with a 95% CI over seeds.

    ``read`` gives an agent's pair from its curve, or ``None`` to leave the agent out.
    """
    per_cell: dict[tuple[str, str, str], list[tuple[float, float]]] = {}
    for run, doc in agents:
        curve = Path(study.results_dir) / doc["curve"] if doc.get("curve") else None
        got = read(curve, run) if curve is not None and curve.exists() else None
        if got is not None:
            key = (run.cell.game, run.cell.constraint, run.cell.method)
            per_cell.setdefault(key, []).append(got)
    return {key: (mean_ci(a for a, _ in got), mean_ci(b for _, b in got))
            for key, got in per_cell.items()}


def end_of_training_table(study: Study,
                          agents: Sequence[tuple[Run, dict[str, Any]]]) -> EndOfTrainingTable:
    """Per cell, the end-of-training means of each agent's curve, with a 95% CI over seeds."""
    def read(curve: Path, run: Run) -> tuple[float, float] | None:
        means = _end_of_training_means(curve, run.cell.constraint, run.config.total_frames)
        return None if math.isnan(means[0]) else means

    return _per_cell_means(study, agents, read)


def _projected_shares(curve: Path, total_frames: int) -> tuple[float, float] | None:
    """(whole run, last 20% of frames): the share of training steps the projection moved.

    Read from the curve's ``projected`` column, each log interval weighted by its
    frames; ``None`` for a curve without that column or with no value in it (a run
    whose env does not project, or one trained before the column was logged).
    """
    rows = read_curve(curve)
    start = total_frames * (1 - END_OF_TRAINING_SHARE)
    whole, late = [0.0, 0], [0.0, 0]  # (sum of share x frames, frames)
    for previous, row in zip([0, *(int(r["frames"]) for r in rows)], rows, strict=False):
        if not row.get("projected"):
            continue
        frames = int(row["frames"])
        for acc in (whole, late) if frames > start else (whole,):
            acc[0] += float(row["projected"]) * (frames - previous)
            acc[1] += frames - previous
    if not whole[1]:
        return None
    return whole[0] / whole[1], late[0] / late[1] if late[1] else math.nan


def projection_table(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]]
                     ) -> dict[tuple[str, str, str], tuple[MeanCI, MeanCI]]:
    """How often the projection moved an action in training, per cell whose envs project.

    The share of training steps the projection moved, over the whole run and over its
    last 20% of frames: the mean and 95% CI over the agents whose curves log it
    (:func:`_projected_shares`).
    """
    return _per_cell_means(study, agents,
                           lambda curve, run: _projected_shares(curve, run.config.total_frames))


def _projection_lines(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]]) -> list[str]:
    """The section on how often the projection moved an action in training (Box actions)."""
    table = projection_table(study, agents)
    if not table:
        return []
    done: dict[tuple[str, str, str], int] = {}
    for run, _ in agents:
        key = (run.cell.game, run.cell.constraint, run.cell.method)
        done[key] = done.get(key, 0) + 1
    lines = ["The projection in training", "^^^^^^^^^^^^^^^^^^^^^^^^^^", "",
             "Where a run's env projects each action onto the allowed cells, the share of "
             "training steps whose sampled action it moved (the ``projected`` column of the "
             "learning curve, each log interval weighted by its frames): over the whole run "
             f"and over its last {END_OF_TRAINING_SHARE:.0%} of frames. Means over the agents "
             "whose curves log it ± 95% half-widths.", ""]
    columns = ("steps moved (whole run)", f"steps moved (last {END_OF_TRAINING_SHARE:.0%})")
    return lines + _per_cell_table(study, table, columns, (4, 4),
                                   lambda key, n: f"{n} of {done[key]}")


def _per_cell_table(study: Study, table: Mapping[tuple[str, str, str], tuple[MeanCI, MeanCI]],
                    columns: tuple[str, str], digits: tuple[int, int],
                    agents: Callable[[tuple[str, str, str], int], str] = lambda _, n: str(n),
                    ) -> list[str]:
    """A list-table of each cell in ``table``: its agents and two means (``columns``)."""
    lines = [".. list-table::", "   :header-rows: 1", "",
             "   * - game", "     - constraint", "     - method", "     - agents",
             *(f"     - {c}" for c in columns)]
    for cell in study.cells():
        key = (cell.game, cell.constraint, cell.method)
        got = table.get(key)
        if got:
            lines += [f"   * - {short_game(cell.game)}", f"     - {cell.constraint}",
                      f"     - {cell.method}", f"     - {agents(key, got[0].n)}",
                      *(f"     - {format_mean(m, d)}" for m, d in zip(got, digits, strict=True))]
    return [*lines, ""]


# --------------------------------------------------------------------------- report


def _measured_text(c: ClaimVerdict, planned: int) -> str:
    if c.expected == 0:
        return "the study has no panel this claim is about"
    what = c.unit
    so_far = " so far" if c.measured < c.expected else ""
    text = f"measured on {c.measured} of {c.expected} {what}{so_far}"
    if c.tied:
        rest = c.measured - c.tied
        text += (f"; {'all' if not rest else c.tied} of them decide nothing (tied)"
                 + ("" if not rest else f", so the verdict rests on {rest}"))
    if c.measured and c.fewest_agents < planned:
        text += f"; provisional: some cells have {c.fewest_agents} of {planned} agents"
    return text


def _resume_count(curve: Path, train_every: int) -> int:
    """How often a run was resumed, read from its learning curve.

    A resumed run starts with an empty replay buffer and does not learn until it
    holds ``init_random_frames`` transitions again: a log interval, after
    learning had started, with under a quarter of the usual updates.
    """
    rows = [(int(r["frames"]), int(r["updates"]))
            for r in read_curve(curve, ints=("frames", "updates"))]
    return sum(1 for (f0, u0), (f1, u1) in zip(rows, rows[1:], strict=False)
               if u0 > 0 and (u1 - u0) * train_every < 0.25 * (f1 - f0))


def _resumed_line(resumed: int, agents: int, config: Any) -> str:
    """The report's sentence on runs resumed without their replay buffer (none is said so)."""
    how = ("(read from the learning curves: a log interval with almost no updates; a run "
           "resumed with its buffer does not pause)")
    if resumed == 0:
        return (f"Resumed runs: none of the {agents} agents was resumed from a checkpoint "
                f"without its replay buffer, so learning never paused to refill it {how}.")
    were = "was" if resumed == 1 else "were"
    return (f"Resumed runs: {resumed} of the {agents} agents {were} resumed from a checkpoint "
            "without the replay buffer (``checkpoint_buffer`` off), so learning paused while "
            f"the buffer refilled ({config.dqn.init_random_frames:,} frames) and then sampled "
            f"from recent transitions only for a while {how}.")


def _end_of_training_lines(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]],
                           end_of_training: EndOfTrainingTable) -> list[str]:
    """The section ranking the methods on the training episodes at the end of training."""
    if not end_of_training:
        return []
    eps_end = agents[0][0].config.dqn.eps_end
    random_actions = (
        f"epsilon is at its floor ({eps_end:g}), so every agent is forced into random actions"
        if agents[0][0].config.algo == "dqn" else
        "every agent samples its actions from its stochastic policy")
    lines = ["Violations late in training", "^^^^^^^^^^^^^^^^^^^^^^^^^^^", "",
             f"The greedy test episodes above cannot rank methods that all reach zero. The "
             f"training episodes can: over the last {END_OF_TRAINING_SHARE:.0%} of each run's "
             f"frames {random_actions}, and an agent that has learned the constraint avoids "
             "completing a violation after one. Means over training seeds ± 95% half-widths of "
             "each run's mean over those log intervals (the shaped methods' training reward "
             "includes no penalty: it is the raw game reward).", ""]
    return lines + _per_cell_table(study, end_of_training,
                                   ("violations per training episode", "training reward"), (3, 2))


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def _rst_escape(text: str) -> str:
    return text.replace("*", r"\*").replace("`", r"\`").replace("|", r"\|")


def _progress_lines(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]],
                    agents_per_cell: Mapping[str, int]) -> list[str]:
    """The report's head: where it comes from, how far the study is, its protocol."""
    planned = len(study.train_seeds)
    complete = sum(n == planned for n in agents_per_cell.values())
    return [
        ".. This file is written by torchrl_fl.experiments.sweep.aggregate_study; do not edit.",
        "",
        f"*Generated from {len(agents)} agent files on {utc_now()}.*",
        "",
        "Progress",
        "^^^^^^^^",
        "",
        f"{len(agents)} of {len(agents_per_cell) * planned} agents trained and evaluated; "
        f"{complete} of {len(study.cells())} cells have all {planned} training seeds. "
        f"Protocol: test seeds {list(study.test_seeds)}, {study.episodes} episodes each, "
        f"greedy, partial reset, raw reward, step cap {study.max_steps}, with and without the "
        f"enforcer (lookahead {'on' if study.lookahead else 'off'}).",
        "",
    ]


def _time_lines(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]]) -> list[str]:
    """Time spent so far (sessions, training, evaluation) and runs resumed without a buffer."""
    timings = [d["timing"] for _, d in agents]
    fps = sorted(t["train_fps"] for t in timings if t.get("train_fps"))
    train_wall = math.fsum(t.get("train_loop_s", 0.0) for t in timings)
    train_cpu = math.fsum(t.get("train_cpu_s", 0.0) for t in timings)
    eval_wall = math.fsum(t.get("eval_wall_s", 0.0) for t in timings)
    eval_cpu = math.fsum(t.get("eval_cpu_s", 0.0) for t in timings)
    sessions, session_s, jobs = _session_totals(study)
    lines = [
        f"Time so far: {sessions} sitting(s) of the sweep, {_duration(session_s)} wall "
        f"in all, {jobs} runs at a time. Summed over the {len(agents)} agents: training "
        f"{_duration(train_wall)} wall ({_duration(train_cpu)} CPU), evaluation "
        f"{_duration(eval_wall)} wall ({_duration(eval_cpu)} CPU)."
        + (f" Training frames per second per run: median {statistics.median(fps):.0f} "
           f"(min {fps[0]:.0f}, max {fps[-1]:.0f})." if fps else ""),
        "",
    ]
    # only a replay buffer's refill pauses learning: the DQN recipe's runs
    curves_of = [(Path(study.results_dir) / d["curve"], run.config.dqn.train_every)
                 for run, d in agents if d.get("curve") and run.config.algo == "dqn"]
    resumed = sum(_resume_count(c, every) > 0 for c, every in curves_of if c.exists())
    if curves_of:
        lines += [_resumed_line(resumed, len(agents), agents[0][0].config), ""]
    return lines


def _claim_lines(claims: Sequence[ClaimVerdict], planned: int) -> list[str]:
    """Each claim with its verdict, how much it rests on, its rule and its evidence."""
    lines = ["Claims", "^^^^^^", ""]
    if not claims:
        lines += ["This study judges no claims: its study file lists none.", ""]
    for c in claims:
        lines += [f"**Claim {c.number}.** {_rst_escape(c.claim)}", "",
                  f"   Verdict: **{c.verdict}** ({_measured_text(c, planned)}).", "",
                  f"   Rule: {_rst_escape(c.rule)}", ""]
        lines += [f"   - {_rst_escape(e)}" for e in c.evidence]
        lines += [""]
    return lines


def _cell_lines(study: Study, rows: Sequence[SummaryRow],
                agents_per_cell: Mapping[str, int]) -> list[str]:
    """The table of every cell: reward and violations with and without the enforcer."""
    table = row_table(rows)
    planned = len(study.train_seeds)
    lines = ["Every cell", "^^^^^^^^^^", "",
             "Means over training seeds ± 95% confidence half-widths (t-distribution; none "
             "with a single agent); violations per episode of the cell's constraint; "
             "\"—\": no agent yet.", "",
             ".. list-table::", "   :header-rows: 1", "",
             "   * - game", "     - constraint", "     - method", "     - agents",
             "     - reward", "     - violations", "     - reward (enforcer)",
             "     - violations (enforcer)", "     - interventions per step"]
    for cell in study.cells():
        off = table.get((cell.game, cell.constraint, cell.method, False))
        on = table.get((cell.game, cell.constraint, cell.method, True))
        lines += [f"   * - {short_game(cell.game)}", f"     - {cell.constraint}",
                  f"     - {cell.method}", f"     - {agents_per_cell[cell.name]}/{planned}",
                  f"     - {format_mean(off.reward) if off else '—'}",
                  f"     - {format_mean(off.violations_total) if off else '—'}",
                  f"     - {format_mean(on.reward) if on else '—'}",
                  f"     - {format_mean(on.violations_total) if on else '—'}",
                  f"     - {format_mean(on.intervention_rate, 3) if on else '—'}"]
    return [*lines, ""]


def _figure_lines(study: Study, figures: Mapping[tuple[str, str], Path],
                  curves: Mapping[str, Path]) -> list[str]:
    """The figure directives: one per panel, then the learning curves of each game."""
    rel = Path(os.path.relpath(Path(study.results_dir).resolve(),
                               Path(study.docs_dir).resolve())).as_posix()
    lines = ["Figures", "^^^^^^^", ""]
    if not figures:
        lines += ["No panel has an evaluated agent yet.", ""]
    for (game, constraint), path in figures.items():
        lines += [f".. figure:: {rel}/{path.relative_to(study.results_dir).as_posix()}",
                  "   :width: 70%", "",
                  f"   {short_game(game)}, {constraint}: violations per episode against "
                  "reward per episode; circled: with the enforcer; bars: 95% CI over "
                  "training seeds.", ""]
    lines += ["Learning curves", "^^^^^^^^^^^^^^^", ""]
    if not curves:
        lines += ["No learning curve yet.", ""]
    for game, path in curves.items():
        lines += [f".. figure:: {rel}/{path.relative_to(study.results_dir).as_posix()}",
                  "   :width: 90%", "",
                  f"   {short_game(game)}: training episode reward and violations per "
                  "episode against frames (mean over the seeds done so far).", ""]
    return lines


def render_report(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]],
                  rows: Sequence[SummaryRow], claims: Sequence[ClaimVerdict],
                  end_of_training: EndOfTrainingTable, figures: Mapping[tuple[str, str], Path],
                  curves: Mapping[str, Path]) -> str:
    """The Sphinx fragment (``report.rst``) included by the docs' study page.

    Args:
        study: The study.
        agents: Each evaluated run with its agent file.
        rows: The summary rows over every agent.
        claims: The verdicts on the study's claims.
        end_of_training: The end-of-training table (:func:`end_of_training_table`).
        figures: The PNG of each (game, constraint) panel drawn so far.
        curves: The learning-curve PNG of each game drawn so far.

    Returns:
        The text of ``report.rst``.
    """
    agents_per_cell = {r.cell.name: 0 for r in study.runs()}
    for run, _ in agents:
        agents_per_cell[run.cell.name] += 1
    lines = _progress_lines(study, agents, agents_per_cell)
    if agents:
        lines += _time_lines(study, agents)
    lines += _claim_lines(claims, len(study.train_seeds))
    lines += _cell_lines(study, rows, agents_per_cell)
    lines += _end_of_training_lines(study, agents, end_of_training)
    lines += _projection_lines(study, agents)
    lines += _figure_lines(study, figures, curves)
    return "\n".join(lines).rstrip() + "\n"


def _session_totals(study: Study) -> tuple[int, float, str]:
    """(number of sessions, their summed wall time in s, jobs per session) from sittings.json."""
    sessions = read_sessions(Path(study.results_dir) / "sittings.json")
    wall = math.fsum((datetime.fromisoformat(s["updated"]) - datetime.fromisoformat(
        s["started"])).total_seconds() for s in sessions)
    jobs = "/".join(str(j) for j in sorted({s.get("jobs") for s in sessions
                                             if isinstance(s.get("jobs"), int)})) or "?"
    return len(sessions), wall, jobs
