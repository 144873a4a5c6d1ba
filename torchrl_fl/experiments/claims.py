"""Claims as data: each claim a :class:`Claim` in the :data:`CLAIMS` registry.

A claim has a name (what a study's ``"claims"`` list names it by), its
statement, the rule that decides it, the panels it is about and a *judge*: a
function from the study's summary rows to an :class:`Outcome` (verdict,
evidence, how much was measured). The paper's six claims (sections 5.2 and
5.3) are registered here; each takes what it compares (which game, which
methods) from its own ``params``, so the judges hold no game or method name.
:func:`evaluate_claims` judges the claims a study names, in its order.

To add a claim, register it once with :func:`register_claim`, and name it in
the study file.

Example:
    >>> from torchrl_fl.experiments.study import Study
    >>> study = Study.from_dict({"name": "x", "games": {"MinAtar/Breakout-v1": [
    ...     "no-1d-dithering"]}, "methods": ["baseline"], "train_seeds": [0],
    ...     "claims": ["enforcer-zero-violations"]})
    >>> [(v.number, v.verdict) for v in evaluate_claims(study, [])]
    [(1, 'not yet measured')]
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.game_ids import short_game
from torchrl_fl.experiments.methods import (
    ACTION_HISTORY,
    BASELINE,
    DFA_EMBEDDING,
    DFA_ONEHOT,
    get_method,
)
from torchrl_fl.experiments.results import MeanCI, SummaryRow

if TYPE_CHECKING:
    from torchrl_fl.experiments.study import Study

__all__ = [
    "CLAIMS", "END_OF_TRAINING_SHARE", "Claim", "ClaimContext", "ClaimVerdict",
    "EndOfTrainingTable", "Outcome", "evaluate_claims", "format_mean", "register_claim",
    "row_table",
]

#: The share of training, at its end, over which the end-of-training table averages.
END_OF_TRAINING_SHARE = 0.2

EndOfTrainingTable = dict[tuple[str, str, str], tuple[MeanCI, MeanCI]]
"""(game, constraint, method) -> (violations, reward) per training episode at the end."""

NOT_MEASURED = "not yet measured"
TIED = "cannot tell (tied)"


def format_mean(m: MeanCI | None, digits: int = 2) -> str:
    """``mean ± ci``; ``mean (n=1)`` without an interval; ``—`` for nothing.

    Example:
        >>> format_mean(MeanCI(1.5, 0.25, 3)), format_mean(MeanCI(2.0, math.nan, 1))
        ('1.50 ± 0.25', '2.00 (n=1)')
    """
    if m is None or math.isnan(m.mean):
        return "—"
    if math.isnan(m.ci):  # one agent: no interval
        return f"{m.mean:.{digits}f} (n={m.n})"
    return f"{m.mean:.{digits}f} ± {m.ci:.{digits}f}"


def row_table(rows: Sequence[SummaryRow]) -> dict[tuple[str, str, str, bool], SummaryRow]:
    """Single-constraint summary rows by (game, constraint, method, enforcer).

    A study trains every agent with one recipe, so the key leaves ``algo`` out.

    Raises:
        TorchrlFLError: If two rows share a key (agents of one method trained by two
            recipes), rather than keep one of them silently.
    """
    table: dict[tuple[str, str, str, bool], SummaryRow] = {}
    for r in rows:
        if len(r.constraints) != 1:
            continue
        key = (r.game, r.constraints[0], r.method, r.enforcer)
        if key in table:
            raise TorchrlFLError(
                f"Two result rows for {r.game}, {r.constraints[0]}, {r.method} (algo "
                f"{table[key].algo!r} and {r.algo!r}): expected the agents of one recipe; "
                "judge each recipe's agents apart.")
        table[key] = r
    return table


# --------------------------------------------------------------------------- the types


@dataclass(frozen=True)
class ClaimVerdict:
    """The verdict on one claim of a study, with the numbers behind it.

    Attributes:
        number: 1-based position of the claim in the study's ``"claims"`` list.
        claim: The claim's statement.
        rule: How the verdict is decided from the table.
        verdict: ``"holds"``, ``"partly holds"``, ``"does not hold"``,
            ``"not yet measured"`` (the cells it needs have no agents yet) or
            ``"cannot tell (tied)"``: on every measured panel the numbers it
            compares are equal by construction (the methods it orders all have
            the same mean, or the enforcer never intervened).
        evidence: One line of numbers per panel (means ± 95% CI half-widths
            over training seeds).
        measured: Panels (or cells, see ``unit``) with the cells the claim needs.
        expected: Panels (or cells) the claim needs in the full study.
        fewest_agents: The fewest training seeds behind a cell the verdict used
            (below the study's seeds, the verdict is provisional).
        tied: Measured panels that decide nothing (see ``verdict``); the
            verdict rests on the others.
        name: The claim's name in :data:`CLAIMS`.
        unit: What ``measured`` and ``expected`` count: ``"panels"`` or ``"cells"``.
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
    name: str = ""
    unit: str = "panels"

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (the layout of ``claims.json``; the name is the study's to give)."""
        return {"number": self.number, "claim": self.claim, "rule": self.rule,
                "verdict": self.verdict, "evidence": list(self.evidence),
                "measured": self.measured, "expected": self.expected,
                "fewest_agents": self.fewest_agents, "tied": self.tied}


@dataclass(frozen=True)
class Outcome:
    """What a judge finds (see :class:`ClaimVerdict` for each field)."""

    verdict: str
    evidence: tuple[str, ...]
    measured: int
    expected: int
    fewest_agents: int
    tied: int = 0


@dataclass(frozen=True)
class ClaimContext:
    """What a judge reads: the study, its summary rows and the end-of-training table.

    Attributes:
        study: The study (its panels and methods).
        rows: Summary rows (:func:`~torchrl_fl.experiments.results.aggregate`).
        end_of_training: Violations and reward per training episode over the last
            :data:`END_OF_TRAINING_SHARE` of training, per cell.
        table: ``rows`` by (game, constraint, method, enforcer) (:func:`row_table`).
    """

    study: Study
    rows: Sequence[SummaryRow]
    end_of_training: EndOfTrainingTable = field(default_factory=dict)
    table: dict[tuple[str, str, str, bool], SummaryRow] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "table", row_table(self.rows))

    def get(self, game: str, constraint: str, method: str, enforcer: bool) -> SummaryRow | None:
        """The summary row of one cell, with or without the enforcer (None: no agent yet)."""
        return self.table.get((game, constraint, method, enforcer))

    def shaped(self) -> list[str]:
        """The study's methods trained with the penalty, in study order."""
        return [m for m in self.study.methods if get_method(m).shaping]

    def fewest(self, panels: Sequence[tuple[str, str]]) -> int:
        """The fewest agents behind a cell of ``panels`` (0: none measured)."""
        return min((r.n_agents for r in self.rows if (r.game, r.constraints[0]) in panels),
                   default=0)


def panel_label(game: str, constraint: str) -> str:
    """``Breakout / no-1d-dithering``: how evidence lines name a panel."""
    return f"{short_game(game)} / {constraint}"


@dataclass(frozen=True, kw_only=True)
class Claim:
    """One claim: what it says, how it is decided, what it needs.

    Attributes:
        name: The name a study's ``"claims"`` list uses.
        statement: The claim, as the paper makes it.
        rule: How the verdict is decided from the table (shown in the report).
        judge: ``judge(claim, context, panels) -> Outcome``.
        game: Only panels of this game (short name, e.g. ``"Breakout"``); ``None``: all.
        constraint_contains: Only panels whose constraint name contains this text.
        unit: What ``measured`` counts: ``"panels"``, or ``"cells"`` for a claim
            judged cell by cell.
        params: What the judge compares (methods, ...), read by the judge.
    """

    name: str
    statement: str
    rule: str
    judge: Callable[[Claim, ClaimContext, list[tuple[str, str]]], Outcome]
    game: str | None = None
    constraint_contains: str | None = None
    unit: str = "panels"
    params: Mapping[str, Any] = field(default_factory=dict)

    def panels(self, study: Study) -> list[tuple[str, str]]:
        """The study's (game, constraint) panels this claim is about."""
        return [(g, c) for g, c in study.panels()
                if (self.game is None or short_game(g) == self.game)
                and (self.constraint_contains is None or self.constraint_contains in c)]


#: Every known claim by name; :func:`register_claim` adds one.
CLAIMS: dict[str, Claim] = {}


def register_claim(claim: Claim) -> Claim:
    """Add ``claim`` to :data:`CLAIMS` and return it.

    Raises:
        TorchrlFLError: If a claim of that name is registered already.
    """
    if claim.name in CLAIMS:
        raise TorchrlFLError(f"Invalid claim name {claim.name!r}: a claim of that name is "
                         "registered already.")
    CLAIMS[claim.name] = claim
    return claim


def evaluate_claims(study: Study, rows: Sequence[SummaryRow],
                    end_of_training: EndOfTrainingTable | None = None) -> list[ClaimVerdict]:
    """Judge each claim ``study`` names on its summary rows, in the study's order.

    A claim is judged on the panels (game, constraint) that have every cell
    it compares; the others count as not measured yet, and a claim with no
    measured panel is ``"not yet measured"``. Means are compared as they are;
    each evidence line says which differences are clear of the 95% intervals
    ("clear") and which are within them.

    Args:
        study: The study (its claims, panels and methods).
        rows: Summary rows (:func:`~torchrl_fl.experiments.results.aggregate`).
        end_of_training: Violations and reward at the end of training, per cell (the sweep
            reads them from the learning curves).

    Returns:
        One :class:`ClaimVerdict` per claim of ``study.claims``.
    """
    context = ClaimContext(study, rows, end_of_training or {})
    verdicts = []
    for number, name in enumerate(study.claims, 1):
        claim = CLAIMS[name]
        got = claim.judge(claim, context, claim.panels(study))
        verdicts.append(ClaimVerdict(
            number, claim.statement, claim.rule, got.verdict, tuple(got.evidence),
            got.measured, got.expected, got.fewest_agents, got.tied, name=name,
            unit=claim.unit))
    return verdicts


# --------------------------------------------------------------------------- helpers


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
        return NOT_MEASURED
    decided = [p for p in panel_results if p != TIED]
    if not decided:
        return TIED
    if all(p == "holds" for p in decided):
        return "holds"
    if all(p == "does not hold" for p in decided):
        return "does not hold"
    return "partly holds"


def _ranking(stats: Mapping[str, MeanCI], digits: int = 2) -> str:
    """``method mean ± ci`` for each method, fewest first (ties by name)."""
    return "; ".join(f"{m} {format_mean(stats[m], digits)}"
                     for m in sorted(stats, key=lambda m: (stats[m].mean, m)))


def _order_checks(stats: Mapping[str, MeanCI], order: Sequence[str]) -> tuple[bool, bool, bool]:
    """(``order[0]`` has the fewest, the means follow ``order``, the methods of ``order`` tie)."""
    v = {m: x.mean for m, x in stats.items()}
    ordered = [v[m] for m in order]
    return (all(ordered[0] <= x for x in v.values()),
            all(a <= b for a, b in zip(ordered, ordered[1:], strict=False)),
            all(a == ordered[0] for a in ordered))


def _against_reference(base_name: str, base: MeanCI, others: Mapping[str, MeanCI],
             better: Callable[[float, float], bool], word: str) -> tuple[dict[str, bool], str]:
    """Which methods beat the reference method on one statistic, and the evidence for it."""
    wins = {m: better(x.mean, base.mean) for m, x in others.items()}
    return wins, f"{base_name} {format_mean(base)}; " + "; ".join(
        f"{m} {format_mean(x)} ({word if wins[m] else 'not ' + word}"
        f"{', clear' if _separated(x, base) else ''})" for m, x in others.items())


def _short_method(method: str) -> str:
    """``dfa-onehot`` -> ``onehot``, ``action-history`` -> ``history``: for compact lines."""
    return method.rsplit("-", 1)[-1]


# --------------------------------------------------------------------------- judges


def shaped_beat_reference(claim: Claim, ctx: ClaimContext,
                          panels: list[tuple[str, str]]) -> Outcome:
    """Per panel (enforcer off): each shaped method against ``params["reference"]``.

    ``params["statistic"]`` (a :class:`SummaryRow` field), ``params["better"]``
    (``"lower"`` or ``"higher"``), ``params["word"]`` (the evidence's word for a
    win). With ``params["lead"]``, a panel holds where that method and most
    shaped methods win; else where every shaped method wins.
    """
    p = claim.params
    ref, stat, lead = p["reference"], p["statistic"], p.get("lead")
    better = operator.lt if p["better"] == "lower" else operator.gt
    shaped = ctx.shaped()
    results, evidence, used = [], [], []
    for game, c in panels:
        base = ctx.get(game, c, ref, False)
        others = {m: ctx.get(game, c, m, False) for m in shaped}
        if base is None or not shaped or any(r is None for r in others.values()):
            continue
        wins, line = _against_reference(ref, getattr(base, stat),
                              {m: getattr(r, stat) for m, r in others.items()}, better, p["word"])
        won = [m for m, w in wins.items() if w]
        used.append((game, c))
        if lead is not None:
            results.append("holds" if wins.get(lead) and len(won) * 2 > len(shaped) else
                           "does not hold" if not won else "partly holds")
        else:
            results.append("holds" if len(won) == len(wins) else
                           "does not hold" if not won else "partly holds")
        evidence.append(f"{panel_label(game, c)}: {line}")
    return Outcome(_overall(results), tuple(evidence), len(results), len(panels),
                   ctx.fewest(used))


def violations_in_order(claim: Claim, ctx: ClaimContext,
                        panels: list[tuple[str, str]]) -> Outcome:
    """Per panel (enforcer off): the violations of ``params["order"]`` follow that order.

    Where the greedy test episodes tie, the panel is ranked on the end-of-training table.
    """
    order = [m for m in claim.params["order"] if m in ctx.study.methods]
    first, last = claim.params["order"][0], claim.params["order"][-1]
    shaped = ctx.shaped()
    results, evidence, used = [], [], []
    for game, c in panels:
        got = {m: ctx.get(game, c, m, False) for m in shaped}
        if len(order) < len(claim.params["order"]) or any(r is None for r in got.values()):
            continue
        stats = {m: r.violations_total for m, r in got.items()}
        lowest, ordered, tie = _order_checks(stats, order)
        clear = None  # whether the ranking used the training measure, and how clearly
        used.append((game, c))
        line = f"{panel_label(game, c)}, test, fewest first: {_ranking(stats)}"
        trained = {m: ctx.end_of_training.get((game, c, m)) for m in shaped}
        if tie and all(t is not None for t in trained.values()):
            # the greedy test episodes cannot rank: rank on the training episodes
            stats = {m: t[0] for m, t in trained.items()}
            lowest, ordered, tie = _order_checks(stats, order)
            clear = _separated(stats[first], stats[last])
            line += ("; all tied, so ranked late in training (violations per training "
                     f"episode), fewest first: {_ranking(stats, 3)}")
        results.append(TIED if tie else "holds" if lowest and ordered else
                       "partly holds" if lowest or ordered else "does not hold")
        chain = " <= ".join(_short_method(m) for m in order)
        found = (f"tied: {', '.join(order)} all at {stats[first].mean:.2f}, no order "
                 "to test" if tie else f"{first} lowest: {'yes' if lowest else 'no'}; order "
                 f"{chain}: {'yes' if ordered else 'no'}")
        if clear is not None and not tie:
            found += (f"; {_short_method(first)} and {_short_method(last)} "
                      + ("clear of each other's 95% intervals" if clear
                         else "within each other's 95% intervals"))
        evidence.append(f"{line} ({found})")
    return Outcome(_overall(results), tuple(evidence), len(results), len(panels),
                   ctx.fewest(used), tied=results.count(TIED))


def zero_with_enforcer(claim: Claim, ctx: ClaimContext,
                       panels: list[tuple[str, str]]) -> Outcome:
    """Every cell of ``panels`` evaluated with the enforcer has exactly zero violations."""
    on_rows = [r for r in ctx.rows if r.enforcer and len(r.constraints) == 1
               and (r.game, r.constraints[0]) in panels]
    evidence = []
    if on_rows:
        worst = max(on_rows, key=lambda r: r.violations_total.mean)
        nonzero = [r for r in on_rows if r.violations_total.mean > 0]
        where = f"{panel_label(worst.game, worst.constraints[0])}, {worst.method}"
        evidence.append(f"{len(on_rows)} cells with the enforcer; largest mean violations "
                        f"{worst.violations_total.mean:g} ({where}); cells above zero: "
                        f"{len(nonzero)}")
        evidence += [f"{panel_label(r.game, r.constraints[0])}, {r.method}: "
                     f"{format_mean(r.violations_total)}" for r in nonzero]
        rates = [r.intervention_rate.mean for r in on_rows]
        evidence.append(f"enforcer interventions per step: {min(rates):.3f} to {max(rates):.3f}")
    verdict = NOT_MEASURED if not on_rows else (
        "holds" if all(r.violations_total.mean == 0 for r in on_rows) else "does not hold")
    return Outcome(verdict, tuple(evidence), len(on_rows), len(panels) * len(ctx.study.methods),
                   min((r.n_agents for r in on_rows), default=0))


def enforced_reference_best(claim: Claim, ctx: ClaimContext,
                            panels: list[tuple[str, str]]) -> Outcome:
    """Per panel: ``params["reference"]`` with the enforcer earns more than every other cell."""
    ref = claim.params["reference"]
    results, evidence, used = [], [], []
    for game, c in panels:
        base = ctx.get(game, c, ref, True)
        others = {(m, e): ctx.get(game, c, m, e) for m in ctx.study.methods
                  for e in (False, True) if (m, e) != (ref, True)}
        if base is None or any(r is None for r in others.values()):
            continue
        (bm, be), best = max(others.items(), key=lambda kv: kv[1].reward.mean)
        used.append((game, c))
        results.append("holds" if base.reward.mean > best.reward.mean else "does not hold")
        rank = 1 + sum(r.reward.mean > base.reward.mean for r in others.values())
        tied = any(r.reward.mean == base.reward.mean for r in others.values())
        evidence.append(
            f"{panel_label(game, c)}: {ref} + enforcer {format_mean(base.reward)} (rank {rank} "
            f"of {len(others) + 1}{', tied' if tied else ''}); best other: "
            f"{bm}{' + enforcer' if be else ''} {format_mean(best.reward)}"
            f"{' (clear)' if _separated(base.reward, best.reward) else ''}")
    return Outcome(_overall(results), tuple(evidence), len(results), len(panels),
                   ctx.fewest(used))


def enforcer_raises_reward(claim: Claim, ctx: ClaimContext,
                           panels: list[tuple[str, str]]) -> Outcome:
    """Per panel: reward with the enforcer against without, per method where it intervened.

    Holds where it is higher for all those methods but at most ``params["exceptions"]``.
    """
    exceptions = claim.params["exceptions"]
    results, evidence, used = [], [], []
    for game, c in panels:
        pairs = {m: (ctx.get(game, c, m, False), ctx.get(game, c, m, True))
                 for m in ctx.study.methods}
        if any(a is None or b is None for a, b in pairs.values()):
            continue
        # Where the enforcer never intervened, the greedy agent plays the same episodes
        # with it as without: there is no effect to measure.
        acted = {m: p for m, p in pairs.items() if p[1].intervention_rate.mean > 0}
        raised = [m for m, (off, on) in acted.items() if on.reward.mean > off.reward.mean]
        used.append((game, c))
        results.append(TIED if not acted else
                       "holds" if len(raised) >= len(acted) - exceptions else
                       "does not hold" if not raised else "partly holds")
        evidence.append(f"{panel_label(game, c)}: " + "; ".join(
            f"{m} {format_mean(off.reward)} -> {format_mean(on.reward)} "
            + (f"({on.reward.mean - off.reward.mean:+.2f}, enforcer intervened on "
               f"{on.intervention_rate.mean:.2%} of steps)" if m in acted else
               "(never intervened: unchanged)") for m, (off, on) in pairs.items()))
    return Outcome(_overall(results), tuple(evidence), len(results), len(panels),
                   ctx.fewest(used), tied=results.count(TIED))


# --------------------------------------------------------------------------- the paper's


#: The reference method and the shaped methods in the order the paper ranks them.
_BASELINE = BASELINE.name
_ORDER = (DFA_ONEHOT.name, DFA_EMBEDDING.name, ACTION_HISTORY.name)

register_claim(Claim(
    name="shaped-fewer-violations",
    statement=f"Every shaped method has fewer violations than {_BASELINE} without the enforcer.",
    rule="Per panel, each shaped method's mean violations per episode (enforcer off) against "
         f"{_BASELINE}'s; holds where every shaped method is below {_BASELINE}.",
    judge=shaped_beat_reference,
    params={"reference": _BASELINE, "statistic": "violations_total", "better": "lower",
            "word": "fewer"}))

register_claim(Claim(
    name="dfa-onehot-most-effective",
    statement=f"{_ORDER[0]} is the most effective at reducing violations, then {_ORDER[1]}, "
              f"then {_ORDER[2]}.",
    rule=f"Per panel (enforcer off): holds where {_ORDER[0]} has the fewest violations of the "
         f"shaped methods and {' <= '.join(map(_short_method, _ORDER))}; partly where one of "
         f"the two is true; ties count as in order. Where {_ORDER[0]}, {_ORDER[1]} and {_ORDER[2]} "
         "all tie in the greedy test episodes (typically at zero), the panel is ranked on the "
         f"violations per training episode over the last {END_OF_TRAINING_SHARE:.0%} of training "
         "(epsilon at its floor) instead; a panel tied on both decides nothing.",
    judge=violations_in_order, params={"order": _ORDER}))

register_claim(Claim(
    name="enforcer-zero-violations",
    statement="With the enforcer, violations are zero.",
    rule="Every cell evaluated with the enforcer has exactly zero violations.",
    judge=zero_with_enforcer, unit="cells"))

register_claim(Claim(
    name="breakout-enforced-baseline-best",
    statement=f"In Breakout, {_BASELINE} plus the enforcer earns the most reward.",
    rule=f"Per Breakout panel: {_BASELINE} with the enforcer has a higher mean reward than every "
         "other method, with or without the enforcer.",
    judge=enforced_reference_best, game="Breakout", params={"reference": _BASELINE}))

register_claim(Claim(
    name="seaquest-constrained-raises-reward",
    statement=f"In Seaquest, constrained training raises reward over {_BASELINE}.",
    rule=f"Per Seaquest panel (enforcer off): holds where {_ORDER[0]} and most shaped methods "
         f"have a higher mean reward than {_BASELINE}; partly where some do.",
    judge=shaped_beat_reference, game="Seaquest",
    params={"reference": _BASELINE, "statistic": "reward", "better": "higher", "word": "higher",
            "lead": _ORDER[0]}))

register_claim(Claim(
    name="spaceinvaders-overactuating-enforcer-raises-reward",
    statement="In Space Invaders with no-overactuating, the enforcer slightly raises reward.",
    rule="Mean reward with the enforcer against without, per method where the enforcer "
         "intervened at all (elsewhere the episodes are the same); holds where it is higher "
         f"for all those methods but at most one (the paper: all save {_ORDER[1]}); a panel "
         "where the enforcer never intervened decides nothing.",
    judge=enforcer_raises_reward, game="SpaceInvaders", constraint_contains="overactuating",
    params={"exceptions": 1}))
