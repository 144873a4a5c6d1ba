"""Study results: the paper's :data:`CLAIMS` judged on a study, and its ``report.rst``.

Private module behind :mod:`torchrl_fl.experiments.sweep`, which re-exports its
public names (import them from there). :func:`evaluate_claims` turns the
summary rows of a study into one :class:`ClaimVerdict` per claim; ``_report``
writes the Sphinx fragment that
:func:`~torchrl_fl.experiments.sweep.aggregate_study` saves as
``results_dir/report.rst``.

Example:
    >>> from torchrl_fl.experiments.sweep import CLAIMS, Study, evaluate_claims
    >>> study = Study.from_dict({"name": "x", "games": {"MinAtar/Breakout-v1": [
    ...     "no-1d-dithering"]}, "methods": ["baseline"], "train_seeds": [0]})
    >>> len(evaluate_claims(study, [])) == len(CLAIMS)
    True
"""

from __future__ import annotations

import csv
import math
import operator
import os
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from torchrl_fl.experiments.checkpoint import read_json
from torchrl_fl.experiments.results import MeanCI, SummaryRow, mean_ci
from torchrl_fl.experiments.study import Run, Study, StudyError, _short_game

__all__ = ["CLAIMS", "ClaimVerdict", "evaluate_claims"]


# --------------------------------------------------------------------------- formatting


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _fmt(m: MeanCI | None, digits: int = 2) -> str:
    if m is None or math.isnan(m.mean):
        return "—"
    if math.isnan(m.ci):  # one agent: no interval
        return f"{m.mean:.{digits}f} (n={m.n})"
    return f"{m.mean:.{digits}f} ± {m.ci:.{digits}f}"


# --------------------------------------------------------------------------- files read


def _curve_advice(path: Path) -> str:
    if path.parent.name == "curves":  # results_dir/curves/<run>.csv, a copy of metrics.csv
        agent = path.parent.parent / "agents" / f"{path.stem}.json"
        return f"delete it and {str(agent)!r} to write both again from the run folder"
    return ("delete it to evaluate the run without a learning curve, or delete the run "
            "folder to train it again")


def _read_curve(path: Path, ints: Sequence[str] = ("frames",)) -> list[dict[str, str]]:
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


def _read_sittings(path: Path) -> list[dict[str, Any]]:
    """The sittings recorded in ``sittings.json`` (none when it does not exist), checked.

    Raises:
        StudyError: If the file is not valid JSON or not a list of sittings (the
            message names the file; it is never written over).
    """
    if not path.exists():
        return []
    fix = "fix it or move it away (the sweep never writes over it)"
    sittings = read_json(path, error=StudyError, what="Sittings file", fix=fix)

    def damaged(problem: str) -> StudyError:
        return StudyError(f"Sittings file {str(path)!r} is damaged ({problem}): {fix}.")

    if not isinstance(sittings, list):
        raise damaged(f"expected a JSON list of sittings, got {type(sittings).__name__}")
    for i, s in enumerate(sittings):
        if not isinstance(s, dict):
            raise damaged(f"sitting {i} is {s!r}, not a JSON object")
        for key in ("started", "updated"):
            try:
                datetime.fromisoformat(s[key])
            except (KeyError, TypeError, ValueError):
                raise damaged(f"sitting {i} has {key}={s.get(key)!r}, not an ISO time") from None
    return sittings


def _row_table(rows: Sequence[SummaryRow]) -> dict[tuple[str, str, str, bool], SummaryRow]:
    return {(r.game, r.constraints[0], r.method, r.enforcer): r for r in rows
            if len(r.constraints) == 1}


# --------------------------------------------------------------------------- claims


CLAIMS: tuple[str, ...] = (
    "Every shaped method has fewer violations than baseline without the enforcer.",
    "dfa-onehot is the most effective at reducing violations, then dfa-embedding, then "
    "action-history.",
    "With the enforcer, violations are zero.",
    "In Breakout, baseline plus the enforcer earns the most reward.",
    "In Seaquest, constrained training raises reward over baseline.",
    "In Space Invaders with no-overactuating, the enforcer slightly raises reward.",
)
"""The paper's claims (sections 5.2 and 5.3) that :func:`evaluate_claims` judges."""

_NOT_MEASURED = "not yet measured"
_TIED = "cannot tell (tied)"


@dataclass(frozen=True)
class ClaimVerdict:
    """The verdict on one of :data:`CLAIMS`, with the numbers behind it.

    Attributes:
        number: 1-based index into :data:`CLAIMS`.
        claim: The claim.
        rule: How the verdict is decided from the table.
        verdict: ``"holds"``, ``"partly holds"``, ``"does not hold"``,
            ``"not yet measured"`` (the cells it needs have no agents yet) or
            ``"cannot tell (tied)"``: on every measured panel the numbers it
            compares are equal by construction (claim 2: the methods it orders
            all have the same mean, typically zero violations; claim 6: the
            enforcer never intervened).
        evidence: One line of numbers per panel (means ± 95% CI half-widths
            over training seeds).
        measured: Panels (or, for claim 3, cells) with the cells the claim needs.
        expected: Panels (or cells) the claim needs in the full study.
        fewest_agents: The fewest training seeds behind a cell the verdict used
            (below the study's seeds, the verdict is provisional).
        tied: Measured panels that decide nothing (see ``verdict``); the
            verdict rests on the others.
    """

    number: int
    claim: str
    rule: str
    verdict: str
    evidence: tuple[str, ...]
    measured: int
    expected: int
    fewest_agents: int = 0
    tied: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict."""
        return {"number": self.number, "claim": self.claim, "rule": self.rule,
                "verdict": self.verdict, "evidence": list(self.evidence),
                "measured": self.measured, "expected": self.expected,
                "fewest_agents": self.fewest_agents, "tied": self.tied}


def _separated(a: MeanCI, b: MeanCI) -> bool:
    """Whether the two 95% intervals do not overlap (False when one is undefined)."""
    if math.isnan(a.ci) or math.isnan(b.ci):
        return False
    return a.high < b.low or b.high < a.low


def _overall(panel_results: Sequence[str]) -> str:
    """The verdict over panels: tied panels decide nothing, the others must all agree.

    ``holds`` if every deciding panel holds, ``does not hold`` if none does, else
    ``partly holds``; every panel tied: ``cannot tell (tied)``.
    """
    if not panel_results:
        return _NOT_MEASURED
    decided = [p for p in panel_results if p != _TIED]
    if not decided:
        return _TIED
    if all(p == "holds" for p in decided):
        return "holds"
    if all(p == "does not hold" for p in decided):
        return "does not hold"
    return "partly holds"


def _ranking(stats: Mapping[str, MeanCI], digits: int = 2) -> str:
    """``method mean ± ci`` for each method, fewest first (ties by name)."""
    return "; ".join(f"{m} {_fmt(stats[m], digits)}"
                     for m in sorted(stats, key=lambda m: (stats[m].mean, m)))


def _order(stats: Mapping[str, MeanCI]) -> tuple[bool, bool, bool]:
    """(dfa-onehot has the fewest, onehot <= embedding <= history, the three tie)."""
    v = {m: x.mean for m, x in stats.items()}
    return (all(v["dfa-onehot"] <= x for x in v.values()),
            v["dfa-onehot"] <= v["dfa-embedding"] <= v["action-history"],
            v["dfa-onehot"] == v["dfa-embedding"] == v["action-history"])


def _against_baseline(base: MeanCI, others: Mapping[str, MeanCI],
                      better: Callable[[float, float], bool],
                      word: str) -> tuple[dict[str, bool], str]:
    """Which methods beat baseline on one statistic, and the evidence for it."""
    wins = {m: better(x.mean, base.mean) for m, x in others.items()}
    return wins, f"baseline {_fmt(base)}; " + "; ".join(
        f"{m} {_fmt(x)} ({word if wins[m] else 'not ' + word}"
        f"{', clear' if _separated(x, base) else ''})" for m, x in others.items())


#: The share of training at the end that :func:`_late_training` averages over.
LATE_FRACTION = 0.2


def _late_training(curve: Path, constraint: str, total_frames: int) -> tuple[float, float]:
    """(violations, reward) per training episode over the last :data:`LATE_FRACTION` of frames.

    These are the epsilon-greedy training episodes (shaped methods with the
    penalty): unlike the greedy test episodes, they show how well an agent
    recovers from the random actions that epsilon forces on it.
    """
    start = total_frames * (1 - LATE_FRACTION)
    rows = [r for r in _read_curve(curve)
            if int(r["frames"]) > start and r.get("episode_reward")
            and r.get(f"violations/{constraint}")]
    if not rows:
        return math.nan, math.nan
    return (math.fsum(float(r[f"violations/{constraint}"]) for r in rows) / len(rows),
            math.fsum(float(r["episode_reward"]) for r in rows) / len(rows))


LateTable = dict[tuple[str, str, str], tuple[MeanCI, MeanCI]]
"""(game, constraint, method) -> (violations, reward) per training episode late in training."""


def late_training_table(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]]) -> LateTable:
    """Per cell, :func:`_late_training` of each agent's curve, as mean and 95% CI over seeds."""
    per_cell: dict[tuple[str, str, str], list[tuple[float, float]]] = {}
    for run, doc in agents:
        curve = Path(study.results_dir) / doc["curve"] if doc.get("curve") else None
        if curve is None or not curve.exists():
            continue
        late = _late_training(curve, run.cell.constraint, run.config.total_frames)
        if not math.isnan(late[0]):
            key = (run.cell.game, run.cell.constraint, run.cell.method)
            per_cell.setdefault(key, []).append(late)
    return {key: (mean_ci(v for v, _ in got), mean_ci(r for _, r in got))
            for key, got in per_cell.items()}


def evaluate_claims(study: Study, rows: Sequence[SummaryRow],
                    late: LateTable | None = None) -> list[ClaimVerdict]:
    """Judge each of :data:`CLAIMS` on the summary rows of ``study``.

    A claim is judged on the panels (game, constraint) that have every cell
    it compares; the others count as not measured yet, and a claim with no
    measured panel is ``"not yet measured"``. Means are compared as they are;
    each evidence line says which differences are clear of the 95% intervals
    ("clear") and which are within them.

    Args:
        study: The study (its panels and methods).
        rows: Summary rows (:func:`~torchrl_fl.experiments.results.aggregate`).
        late: Violations and reward late in training, per cell (the sweep
            reads them from the learning curves). Claim 2 falls back on them
            on a panel where the greedy test episodes tie.

    Returns:
        One :class:`ClaimVerdict` per claim, in order.

    Example:
        >>> study = Study.from_dict({"name": "x", "games": {"MinAtar/Breakout-v1": [
        ...     "no-1d-dithering"]}, "methods": ["baseline"], "train_seeds": [0]})
        >>> [c.verdict for c in evaluate_claims(study, [])][:2]
        ['not yet measured', 'not yet measured']
    """
    table = _row_table(rows)
    shaped = [m for m in study.methods if m != "baseline"]

    def get(game: str, constraint: str, method: str, enforcer: bool) -> SummaryRow | None:
        return table.get((game, constraint, method, enforcer))

    def fewest(panels: list[tuple[str, str]]) -> int:
        """The fewest agents behind a cell of the measured panels (0: none measured)."""
        return min((r.n_agents for r in rows if (r.game, r.constraints[0]) in panels),
                   default=0)

    def label(game: str, constraint: str) -> str:
        return f"{_short_game(game)} / {constraint}"

    verdicts = []
    panels = study.panels()

    # 1. fewer violations than baseline (enforcer off)
    results, evidence, used = [], [], []
    for game, c in panels:
        base = get(game, c, "baseline", False)
        others = {m: get(game, c, m, False) for m in shaped}
        if base is None or not shaped or any(r is None for r in others.values()):
            continue
        fewer, line = _against_baseline(
            base.violations_total, {m: r.violations_total for m, r in others.items()},
            operator.lt, "fewer")
        used.append((game, c))
        results.append("holds" if all(fewer.values()) else
                       "does not hold" if not any(fewer.values()) else "partly holds")
        evidence.append(f"{label(game, c)}: {line}")
    verdicts.append(ClaimVerdict(
        1, CLAIMS[0], "Per panel, each shaped method's mean violations per episode (enforcer "
        "off) against baseline's; holds where every shaped method is below baseline.",
        _overall(results), tuple(evidence), len(results), len(panels), fewest(used)))

    # 2. dfa-onehot < dfa-embedding < action-history
    order = [m for m in ("dfa-onehot", "dfa-embedding", "action-history") if m in study.methods]
    results, evidence, used = [], [], []
    for game, c in panels:
        got = {m: get(game, c, m, False) for m in shaped}
        if len(order) < 3 or any(r is None for r in got.values()):
            continue
        stats = {m: r.violations_total for m, r in got.items()}
        lowest, ordered, tie = _order(stats)
        clear = None  # whether the ranking used the training measure, and how clearly
        used.append((game, c))
        line = f"{label(game, c)}, test, fewest first: {_ranking(stats)}"
        trained = {m: (late or {}).get((game, c, m)) for m in shaped}
        if tie and all(t is not None for t in trained.values()):
            # the greedy test episodes cannot rank: rank on the training episodes
            stats = {m: t[0] for m, t in trained.items()}
            lowest, ordered, tie = _order(stats)
            clear = _separated(stats["dfa-onehot"], stats["action-history"])
            line += ("; all tied, so ranked late in training (violations per training "
                     f"episode), fewest first: {_ranking(stats, 3)}")
        results.append(_TIED if tie else "holds" if lowest and ordered else
                       "partly holds" if lowest or ordered else "does not hold")
        found = (f"tied: {', '.join(order)} all at {stats['dfa-onehot'].mean:.2f}, no order "
                 "to test" if tie else f"dfa-onehot lowest: {'yes' if lowest else 'no'}; order "
                 f"onehot <= embedding <= history: {'yes' if ordered else 'no'}")
        if clear is not None and not tie:
            found += ("; onehot and history " + ("clear of each other's 95% intervals" if clear
                                                  else "within each other's 95% intervals"))
        evidence.append(f"{line} ({found})")
    verdicts.append(ClaimVerdict(
        2, CLAIMS[1], "Per panel (enforcer off): holds where dfa-onehot has the fewest "
        "violations of the shaped methods and onehot <= embedding <= history; partly where one "
        "of the two is true; ties count as in order. Where dfa-onehot, dfa-embedding and "
        "action-history all tie in the greedy test episodes (typically at zero), the panel "
        "is ranked on the violations per training episode over the last "
        f"{LATE_FRACTION:.0%} of training (epsilon at its floor) instead; a panel tied on "
        "both decides nothing.",
        _overall(results), tuple(evidence), len(results), len(panels), fewest(used),
        tied=results.count(_TIED)))

    # 3. zero violations with the enforcer
    on_rows = [r for r in rows if r.enforcer and len(r.constraints) == 1]
    evidence = []
    if on_rows:
        worst = max(on_rows, key=lambda r: r.violations_total.mean)
        nonzero = [r for r in on_rows if r.violations_total.mean > 0]
        where = f"{label(worst.game, worst.constraints[0])}, {worst.method}"
        evidence.append(f"{len(on_rows)} cells with the enforcer; largest mean violations "
                        f"{worst.violations_total.mean:g} ({where}); cells above zero: "
                        f"{len(nonzero)}")
        evidence += [f"{label(r.game, r.constraints[0])}, {r.method}: "
                     f"{_fmt(r.violations_total)}" for r in nonzero]
        rates = [r.intervention_rate.mean for r in on_rows]
        evidence.append(f"enforcer interventions per step: {min(rates):.3f} to {max(rates):.3f}")
    verdict = _NOT_MEASURED if not on_rows else (
        "holds" if all(r.violations_total.mean == 0 for r in on_rows) else "does not hold")
    verdicts.append(ClaimVerdict(
        3, CLAIMS[2], "Every cell evaluated with the enforcer has exactly zero violations.",
        verdict, tuple(evidence), len(on_rows), len(study.cells()),
        min((r.n_agents for r in on_rows), default=0)))

    # 4. Breakout: baseline + enforcer has the most reward
    selected = [(g, c) for g, c in panels if _short_game(g) == "Breakout"]
    results, evidence, used = [], [], []
    for game, c in selected:
        base = get(game, c, "baseline", True)
        others = {(m, e): get(game, c, m, e) for m in study.methods for e in (False, True)
                  if (m, e) != ("baseline", True)}
        if base is None or any(r is None for r in others.values()):
            continue
        (bm, be), best = max(others.items(), key=lambda kv: kv[1].reward.mean)
        wins = base.reward.mean > best.reward.mean
        used.append((game, c))
        results.append("holds" if wins else "does not hold")
        rank = 1 + sum(r.reward.mean > base.reward.mean for r in others.values())
        tied = any(r.reward.mean == base.reward.mean for r in others.values())
        evidence.append(
            f"{label(game, c)}: baseline + enforcer {_fmt(base.reward)} (rank {rank} of "
            f"{len(others) + 1}{', tied' if tied else ''}); best other: "
            f"{bm}{' + enforcer' if be else ''} "
            f"{_fmt(best.reward)}{' (clear)' if _separated(base.reward, best.reward) else ''}")
    verdicts.append(ClaimVerdict(
        4, CLAIMS[3], "Per Breakout panel: baseline with the enforcer has a higher mean reward "
        "than every other method, with or without the enforcer.",
        _overall(results), tuple(evidence), len(results), len(selected), fewest(used)))

    # 5. Seaquest: constrained training raises reward over baseline (enforcer off)
    selected = [(g, c) for g, c in panels if _short_game(g) == "Seaquest"]
    results, evidence, used = [], [], []
    for game, c in selected:
        base = get(game, c, "baseline", False)
        others = {m: get(game, c, m, False) for m in shaped}
        if base is None or not shaped or any(r is None for r in others.values()):
            continue
        wins, line = _against_baseline(base.reward, {m: r.reward for m, r in others.items()},
                                       operator.gt, "higher")
        higher = [m for m, won in wins.items() if won]
        used.append((game, c))
        results.append("holds" if wins.get("dfa-onehot") and len(higher) * 2 > len(shaped) else
                       "does not hold" if not higher else "partly holds")
        evidence.append(f"{label(game, c)}: {line}")
    verdicts.append(ClaimVerdict(
        5, CLAIMS[4], "Per Seaquest panel (enforcer off): holds where dfa-onehot and most "
        "shaped methods have a higher mean reward than baseline; partly where some do.",
        _overall(results), tuple(evidence), len(results), len(selected), fewest(used)))

    # 6. Space Invaders, no-overactuating: the enforcer raises reward
    selected = [(g, c) for g, c in panels
                if _short_game(g) == "SpaceInvaders" and "overactuating" in c]
    results, evidence, used = [], [], []
    for game, c in selected:
        pairs = {m: (get(game, c, m, False), get(game, c, m, True)) for m in study.methods}
        if any(a is None or b is None for a, b in pairs.values()):
            continue
        # Where the enforcer never intervened, the greedy agent plays the same episodes
        # with it as without: there is no effect to measure.
        acted = {m: p for m, p in pairs.items() if p[1].intervention_rate.mean > 0}
        raised = [m for m, (off, on) in acted.items() if on.reward.mean > off.reward.mean]
        used.append((game, c))
        results.append(_TIED if not acted else "holds" if len(raised) >= len(acted) - 1 else
                       "does not hold" if not raised else "partly holds")
        evidence.append(f"{label(game, c)}: " + "; ".join(
            f"{m} {_fmt(off.reward)} -> {_fmt(on.reward)} "
            + (f"({on.reward.mean - off.reward.mean:+.2f}, enforcer intervened on "
               f"{on.intervention_rate.mean:.2%} of steps)" if m in acted else
               "(never intervened: unchanged)") for m, (off, on) in pairs.items()))
    verdicts.append(ClaimVerdict(
        6, CLAIMS[5], "Mean reward with the enforcer against without, per method where the "
        "enforcer intervened at all (elsewhere the episodes are the same); holds where it is "
        "higher for all those methods but at most one (the paper: all save dfa-embedding); a "
        "panel where the enforcer never intervened decides nothing.",
        _overall(results), tuple(evidence), len(results), len(selected), fewest(used),
        tied=results.count(_TIED)))
    return verdicts


# --------------------------------------------------------------------------- report


def _measured(c: ClaimVerdict, planned: int) -> str:
    if c.expected == 0:
        return "the study has no panel this claim is about"
    what = "cells" if c.number == 3 else "panels"
    so_far = " so far" if c.measured < c.expected else ""
    text = f"measured on {c.measured} of {c.expected} {what}{so_far}"
    if c.tied:
        rest = c.measured - c.tied
        text += (f"; {'all' if not rest else c.tied} of them decide nothing (tied)"
                 + ("" if not rest else f", so the verdict rests on {rest}"))
    if c.measured and c.fewest_agents < planned:
        text += f"; provisional: some cells have {c.fewest_agents} of {planned} agents"
    return text


def _resumes(curve: Path, train_every: int) -> int:
    """How often a run was resumed, read from its learning curve.

    A resumed run starts with an empty replay buffer and does not learn until it
    holds ``init_random_frames`` transitions again: a log interval, after
    learning had started, with under a quarter of the usual updates.
    """
    rows = [(int(r["frames"]), int(r["updates"]))
            for r in _read_curve(curve, ints=("frames", "updates"))]
    return sum(1 for (f0, u0), (f1, u1) in zip(rows, rows[1:], strict=False)
               if u0 > 0 and (u1 - u0) * train_every < 0.25 * (f1 - f0))


def _late_training_lines(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]],
                         late: LateTable) -> list[str]:
    if not late:
        return []
    eps_end = agents[0][0].config.eps_end
    lines = ["Violations late in training", "^^^^^^^^^^^^^^^^^^^^^^^^^^^", "",
             f"The greedy test episodes above cannot rank methods that all reach zero. The "
             f"training episodes can: over the last {LATE_FRACTION:.0%} of each run's frames "
             f"epsilon is at its floor ({eps_end:g}), so every agent is forced into random "
             "actions, and an agent that has learned the constraint avoids completing a "
             "violation after one. Means over training seeds ± 95% half-widths of each run's "
             "mean over those log intervals (the shaped methods' training reward includes no "
             "penalty: it is the raw game reward).", "",
             ".. list-table::", "   :header-rows: 1", "",
             "   * - game", "     - constraint", "     - method", "     - agents",
             "     - violations per training episode", "     - training reward"]
    for cell in study.cells():
        got = late.get((cell.game, cell.constraint, cell.method))
        if not got:
            continue
        lines += [f"   * - {_short_game(cell.game)}", f"     - {cell.constraint}",
                  f"     - {cell.method}", f"     - {got[0].n}",
                  f"     - {_fmt(got[0], 3)}", f"     - {_fmt(got[1])}"]
    return [*lines, ""]


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def _rst_escape(text: str) -> str:
    return text.replace("*", r"\*").replace("`", r"\`").replace("|", r"\|")


def _report(study: Study, agents: Sequence[tuple[Run, dict[str, Any]]],
            rows: Sequence[SummaryRow], claims: Sequence[ClaimVerdict], late: LateTable,
            figures: Mapping[tuple[str, str], Path], curves: Mapping[str, Path]) -> str:
    """The Sphinx fragment (``report.rst``) included by the docs' study page."""
    rel = Path(os.path.relpath(Path(study.results_dir).resolve(),
                               Path(study.docs_dir).resolve())).as_posix()
    table = _row_table(rows)
    cells = study.cells()
    done = {r.cell.name: 0 for r in study.runs()}
    for run, _ in agents:
        done[run.cell.name] += 1
    planned = len(study.train_seeds)
    complete = sum(n == planned for n in done.values())
    lines = [
        ".. This file is written by torchrl_fl.experiments.sweep.aggregate_study; do not edit.",
        "",
        f"*Generated from {len(agents)} agent files on {_now()}.*",
        "",
        "Progress",
        "^^^^^^^^",
        "",
        f"{len(agents)} of {len(done) * planned} agents trained and evaluated; "
        f"{complete} of {len(cells)} cells have all {planned} training seeds. "
        f"Protocol: test seeds {list(study.test_seeds)}, {study.episodes} episodes each, "
        f"greedy, partial reset, raw reward, step cap {study.max_steps}, with and without the "
        f"enforcer (lookahead {'on' if study.lookahead else 'off'}).",
        "",
    ]
    if agents:
        timings = [d["timing"] for _, d in agents]
        fps = sorted(t["train_fps"] for t in timings if t.get("train_fps"))
        train_wall = math.fsum(t.get("train_loop_s", 0.0) for t in timings)
        train_cpu = math.fsum(t.get("train_cpu_s", 0.0) for t in timings)
        eval_wall = math.fsum(t.get("eval_wall_s", 0.0) for t in timings)
        eval_cpu = math.fsum(t.get("eval_cpu_s", 0.0) for t in timings)
        n_sittings, sitting_s, jobs = _sittings(study)
        lines += [
            f"Time so far: {n_sittings} sitting(s) of the sweep, {_duration(sitting_s)} wall "
            f"in all, {jobs} runs at a time. Summed over the {len(agents)} agents: training "
            f"{_duration(train_wall)} wall ({_duration(train_cpu)} CPU), evaluation "
            f"{_duration(eval_wall)} wall ({_duration(eval_cpu)} CPU)."
            + (f" Training frames per second per run: median {statistics.median(fps):.0f} "
               f"(min {fps[0]:.0f}, max {fps[-1]:.0f})." if fps else ""),
            "",
        ]
        curves_of = [(Path(study.results_dir) / d["curve"], run.config.train_every)
                     for run, d in agents if d.get("curve")]
        resumed = sum(_resumes(c, every) > 0 for c, every in curves_of if c.exists())
        lines += [
            f"Resumed runs: {resumed} of the {len(agents)} agents were resumed from a "
            "checkpoint without their replay buffer (``checkpoint_buffer`` off), so learning "
            "paused while the buffer refilled "
            f"({agents[0][0].config.init_random_frames:,} frames) and then sampled from recent "
            "transitions only for a while (read from the learning curves: a log interval "
            "with almost no updates; a run resumed with its buffer does not pause).",
            "",
        ]
    lines += ["Claims", "^^^^^^", ""]
    for c in claims:
        lines += [f"**Claim {c.number}.** {_rst_escape(c.claim)}", "",
                  f"   Verdict: **{c.verdict}** ({_measured(c, planned)}).", "",
                  f"   Rule: {_rst_escape(c.rule)}", ""]
        lines += [f"   - {_rst_escape(e)}" for e in c.evidence]
        lines += [""]
    lines += ["Every cell", "^^^^^^^^^^", "",
              "Means over training seeds ± 95% confidence half-widths (t-distribution; none "
              "with a single agent); violations per episode of the cell's constraint; "
              "\"—\": no agent yet.", "",
              ".. list-table::", "   :header-rows: 1", "",
              "   * - game", "     - constraint", "     - method", "     - agents",
              "     - reward", "     - violations", "     - reward (enforcer)",
              "     - violations (enforcer)", "     - interventions per step"]
    for cell in cells:
        off = table.get((cell.game, cell.constraint, cell.method, False))
        on = table.get((cell.game, cell.constraint, cell.method, True))
        lines += [f"   * - {_short_game(cell.game)}", f"     - {cell.constraint}",
                  f"     - {cell.method}", f"     - {done[cell.name]}/{planned}",
                  f"     - {_fmt(off.reward) if off else '—'}",
                  f"     - {_fmt(off.violations_total) if off else '—'}",
                  f"     - {_fmt(on.reward) if on else '—'}",
                  f"     - {_fmt(on.violations_total) if on else '—'}",
                  f"     - {_fmt(on.intervention_rate, 3) if on else '—'}"]
    lines += [""]
    lines += _late_training_lines(study, agents, late)
    lines += ["Figures", "^^^^^^^", ""]
    if not figures:
        lines += ["No panel has an evaluated agent yet.", ""]
    for (game, constraint), path in figures.items():
        lines += [f".. figure:: {rel}/{path.relative_to(study.results_dir).as_posix()}",
                  "   :width: 70%", "",
                  f"   {_short_game(game)}, {constraint}: violations per episode against "
                  "reward per episode; circled: with the enforcer; bars: 95% CI over "
                  "training seeds.", ""]
    lines += ["Learning curves", "^^^^^^^^^^^^^^^", ""]
    if not curves:
        lines += ["No learning curve yet.", ""]
    for game, path in curves.items():
        lines += [f".. figure:: {rel}/{path.relative_to(study.results_dir).as_posix()}",
                  "   :width: 90%", "",
                  f"   {_short_game(game)}: training episode reward and violations per "
                  "episode against frames (mean over the seeds done so far).", ""]
    return "\n".join(lines).rstrip() + "\n"


def _sittings(study: Study) -> tuple[int, float, str]:
    """(number of sittings, their summed wall time in s, jobs per sitting) from sittings.json."""
    sittings = _read_sittings(Path(study.results_dir) / "sittings.json")
    wall = math.fsum((datetime.fromisoformat(s["updated"]) - datetime.fromisoformat(
        s["started"])).total_seconds() for s in sittings)
    jobs = "/".join(str(j) for j in sorted({s.get("jobs") for s in sittings
                                             if isinstance(s.get("jobs"), int)})) or "?"
    return len(sittings), wall, jobs
