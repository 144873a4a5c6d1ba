"""Results of the evaluation protocol: statistics, aggregation and files.

The paper reports, per method, the mean reward and the mean number of
violations per test episode, with 95% confidence intervals over the
*training seeds*. This module does that in two stages:

1. **Per agent** (one trained agent = one training seed): the mean over all
   its test episodes (every test seed times every episode), so each agent
   counts once however many episodes it played.
2. **Across agents**: the mean of the per-agent means, with a confidence
   interval from Student's t-distribution with ``n_agents - 1`` degrees of
   freedom. With a single agent the interval is undefined (``nan`` in
   memory, ``null`` in JSON).

The intervention rate of an agent is its total number of enforcer
interventions divided by its total number of steps.

Files: :func:`write_results` writes the whole document (protocol, full
training configs, package versions, per-episode records and the summary) as
JSON, and :func:`write_summary_csv` / :func:`write_episodes_csv` write flat
CSV tables. Every file is written atomically (a temporary file in the same
folder, fsynced, then :func:`os.replace`:
:func:`~torchrl_fl.experiments.files.atomic_write_text`, as every file of a run folder), so
a crash never leaves a partial file. :class:`ResultsError` (and its
:class:`~torchrl_fl.experiments.checkpoint.CheckpointError`) is what every damaged
file raises. No torch import is needed here.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.checkpoint import ResultsError
from torchrl_fl.experiments.files import atomic_write_text, read_json

__all__ = [
    "SCHEMA",
    "EpisodeRecord",
    "MeanCI",
    "Results",
    "ResultsError",
    "SummaryRow",
    "aggregate",
    "format_table",
    "mean_ci",
    "package_versions",
    "read_results",
    "t_cdf",
    "t_quantile",
    "write_episodes_csv",
    "write_results",
    "write_summary_csv",
]

SCHEMA = "torchrl_fl.results/1"
"""Identifier of the JSON layout written by :func:`write_results`."""

_PACKAGES = ("torchrl_fl", "torch", "torchrl", "tensordict", "numpy", "gymnasium", "ale-py",
             "minatar")


# --------------------------------------------------------------------------- statistics


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        for num in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta function ``I_x(a, b)`` for ``0 <= x <= 1``."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def _check_df(df: float) -> None:
    if not (isinstance(df, int | float) and df > 0 and math.isfinite(df)):
        raise TorchrlFLError(f"Degrees of freedom must be a positive finite number, got {df!r}.")


def t_cdf(t: float, df: float) -> float:
    """Cumulative distribution function of Student's t-distribution.

    Args:
        t: The point at which to evaluate.
        df: Degrees of freedom (positive, not necessarily an integer).

    Returns:
        ``P(T <= t)``.

    Raises:
        TorchrlFLError: If ``df`` is not a positive finite number.

    Example:
        >>> round(t_cdf(2.776445, 4), 4)
        0.975
        >>> t_cdf(0.0, 3)
        0.5
    """
    _check_df(df)
    if t == 0.0:
        return 0.5
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def t_quantile(p: float, df: float) -> float:
    """Quantile (inverse CDF) of Student's t-distribution.

    Computed by bisection on :func:`t_cdf` to about 1e-12, so no SciPy is
    needed.

    Args:
        p: Probability, strictly between 0 and 1.
        df: Degrees of freedom (positive).

    Returns:
        The ``t`` with ``t_cdf(t, df) == p``.

    Raises:
        TorchrlFLError: If ``p`` is not in ``(0, 1)`` or ``df`` is not positive.

    Example:
        >>> round(t_quantile(0.975, 4), 3)
        2.776
        >>> round(t_quantile(0.975, 1), 3)
        12.706
    """
    _check_df(df)
    if not (isinstance(p, int | float) and 0.0 < p < 1.0):
        raise TorchrlFLError(f"Probability must be strictly between 0 and 1, got {p!r}.")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, hi * 2.0
        if hi > 1e300:  # p is 1 to machine precision
            return math.inf
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


class MeanCI(NamedTuple):
    """A sample mean with the half-width of its confidence interval.

    Attributes:
        mean: The sample mean (``nan`` for an empty sample).
        ci: Half-width of the interval: the interval is ``mean +- ci``
            (``nan`` when fewer than two values).
        n: Number of values.
    """

    mean: float
    ci: float
    n: int

    @property
    def low(self) -> float:
        """Lower end of the interval."""
        return self.mean - self.ci

    @property
    def high(self) -> float:
        """Upper end of the interval."""
        return self.mean + self.ci

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict: ``{"mean", "ci95", "n"}`` with ``None`` for ``nan``."""
        return {"mean": _json_float(self.mean), "ci95": _json_float(self.ci), "n": self.n}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MeanCI:
        """Inverse of :meth:`to_dict`."""
        return cls(_from_json_float(d["mean"]), _from_json_float(d["ci95"]), int(d["n"]))


def mean_ci(values: Iterable[float], confidence: float = 0.95) -> MeanCI:
    """Mean and t-distribution confidence interval of a sample.

    The half-width is ``t_{(1+c)/2, n-1} * s / sqrt(n)`` with ``s`` the
    sample standard deviation (``ddof=1``).

    Args:
        values: The sample.
        confidence: Coverage of the interval, in ``(0, 1)``.

    Returns:
        A :class:`MeanCI`; ``ci`` is ``nan`` when there are fewer than two
        values, ``mean`` is ``nan`` for an empty sample.

    Raises:
        TorchrlFLError: If ``confidence`` is not in ``(0, 1)``.

    Example:
        >>> m = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
        >>> m.mean, round(m.ci, 4)
        (3.0, 1.9632)
    """
    if not 0.0 < confidence < 1.0:
        raise TorchrlFLError(f"confidence must be strictly between 0 and 1, got {confidence!r}.")
    xs = [float(v) for v in values]
    n = len(xs)
    if n == 0:
        return MeanCI(math.nan, math.nan, 0)
    mean = math.fsum(xs) / n
    if n < 2:
        return MeanCI(mean, math.nan, n)
    var = math.fsum((x - mean) ** 2 for x in xs) / (n - 1)
    half = t_quantile(0.5 + confidence / 2.0, n - 1) * math.sqrt(var / n)
    return MeanCI(mean, half, n)


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class EpisodeRecord:
    """One evaluation episode of one trained agent.

    Attributes:
        run: Name of the trained agent (its run directory name).
        game: Environment id, e.g. ``"MinAtar/Breakout-v1"``.
        method: Training method (one of ``training.config.METHODS``).
        constraints: Names of the monitored constraints.
        train_seed: Training seed of the agent.
        enforcer: Whether the enforcer was on.
        test_seed: Seed of the evaluation env.
        episode: Index of the episode within its test seed.
        reward: Raw (unshaped) episode return.
        violations: Number of violations per constraint name.
        interventions: Steps at which the enforcer changed the greedy action.
        steps: Episode length in agent steps.
        truncated: Whether the episode was cut by the step cap (or the env's
            own time limit) rather than ending.
        algo: Training recipe of the agent (``"dqn"``, ``"ppo"``); a record written
            before it was recorded reads as ``"dqn"``.
    """

    run: str
    game: str
    method: str
    constraints: tuple[str, ...]
    train_seed: int
    enforcer: bool
    test_seed: int
    episode: int
    reward: float
    violations: Mapping[str, int]
    interventions: int
    steps: int
    truncated: bool
    algo: str = "dqn"

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict of the record."""
        d = asdict(self)
        d["constraints"] = list(self.constraints)
        d["violations"] = {k: int(v) for k, v in self.violations.items()}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeRecord:
        """Inverse of :meth:`to_dict`.

        Raises:
            ResultsError: If a field is missing or has a value of the wrong type.
        """
        if not isinstance(d, Mapping):
            raise ResultsError(f"Episode record must be a JSON object, got {d!r}.")
        try:
            return cls(
                run=str(d["run"]), game=str(d["game"]), method=str(d["method"]),
                constraints=tuple(d["constraints"]), train_seed=int(d["train_seed"]),
                enforcer=bool(d["enforcer"]), test_seed=int(d["test_seed"]),
                episode=int(d["episode"]), reward=float(d["reward"]),
                violations={str(k): int(v) for k, v in d["violations"].items()},
                interventions=int(d["interventions"]), steps=int(d["steps"]),
                truncated=bool(d["truncated"]), algo=str(d.get("algo", "dqn")),
            )
        except KeyError as err:
            raise ResultsError(
                f"Episode record is missing the field {err.args[0]!r}: {d!r}") from None
        except (TypeError, ValueError, AttributeError) as err:
            raise ResultsError(f"Episode record has a bad value ({err}): {d!r}") from None


@dataclass(frozen=True)
class SummaryRow:
    """Aggregate of one (game, constraints, algo, method, enforcer) cell.

    Every statistic is over training seeds (agents) of per-agent means.

    Attributes:
        game: Environment id.
        constraints: Names of the monitored constraints.
        method: Training method.
        enforcer: Whether the enforcer was on.
        n_agents: Number of trained agents (training seeds).
        n_episodes: Total number of episodes.
        reward: Raw episode return.
        violations: Violations per episode, per constraint.
        violations_total: Violations per episode, summed over constraints.
        intervention_rate: Enforcer interventions per step.
        steps: Episode length.
        truncated_fraction: Fraction of episodes cut by the step cap.
        algo: Training recipe of the agents (a PPO and a DQN agent of one method
            are two rows, never one).
    """

    game: str
    constraints: tuple[str, ...]
    method: str
    enforcer: bool
    n_agents: int
    n_episodes: int
    reward: MeanCI
    violations: Mapping[str, MeanCI]
    violations_total: MeanCI
    intervention_rate: MeanCI
    steps: MeanCI
    truncated_fraction: float
    algo: str = "dqn"

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe nested dict."""
        return {
            "game": self.game, "constraints": list(self.constraints), "algo": self.algo,
            "method": self.method, "enforcer": self.enforcer, "n_agents": self.n_agents,
            "n_episodes": self.n_episodes, "reward": self.reward.to_dict(),
            "violations": {k: v.to_dict() for k, v in self.violations.items()},
            "violations_total": self.violations_total.to_dict(),
            "intervention_rate": self.intervention_rate.to_dict(),
            "steps": self.steps.to_dict(),
            "truncated_fraction": _json_float(self.truncated_fraction),
        }

    def to_flat(self) -> dict[str, Any]:
        """One flat CSV row: ``reward_mean``, ``reward_ci95``, ``violations[NAME]_mean``, ..."""
        row: dict[str, Any] = {
            "game": self.game, "constraints": "+".join(self.constraints), "algo": self.algo,
            "method": self.method, "enforcer": self.enforcer, "n_agents": self.n_agents,
            "n_episodes": self.n_episodes,
        }
        stats = {"reward": self.reward, "violations_total": self.violations_total}
        stats.update({f"violations[{k}]": v for k, v in self.violations.items()})
        stats.update({"intervention_rate": self.intervention_rate, "steps": self.steps})
        for name, s in stats.items():
            row[f"{name}_mean"] = s.mean
            row[f"{name}_ci95"] = s.ci
        row["truncated_fraction"] = self.truncated_fraction
        return row


def _agent_means(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    n = len(records)
    names = records[0].constraints
    out = {
        "reward": math.fsum(r.reward for r in records) / n,
        "violations_total": math.fsum(sum(r.violations.values()) for r in records) / n,
        "steps": math.fsum(r.steps for r in records) / n,
        "truncated": sum(r.truncated for r in records) / n,
    }
    total_steps = sum(r.steps for r in records)
    out["intervention_rate"] = (
        sum(r.interventions for r in records) / total_steps if total_steps else 0.0
    )
    for name in names:
        out[f"v:{name}"] = math.fsum(r.violations.get(name, 0) for r in records) / n
    return out


def aggregate(records: Iterable[EpisodeRecord], confidence: float = 0.95) -> list[SummaryRow]:
    """Aggregate episode records into one row per (game, constraints, algo, method, enforcer).

    Each agent (``run``) is first reduced to its mean over all its episodes;
    the row then holds the mean and confidence interval of those per-agent
    means over agents. Agents of one method trained by different recipes
    (``algo``: a DQN and a PPO baseline) are separate rows. Rows come in the
    order their cell first appears, the run without the enforcer before the
    run with it.

    Args:
        records: Episode records, e.g. from
            :func:`torchrl_fl.experiments.evaluation.evaluate_agent`.
        confidence: Coverage of the intervals.

    Returns:
        The summary rows.

    Raises:
        ResultsError: If one run appears with two different configurations.

    Example:
        >>> recs = [EpisodeRecord(f"r{s}", "G", "baseline", ("c",), s, False, 0, e,
        ...                       float(s + e), {"c": s}, 0, 10, False)
        ...         for s in range(3) for e in range(2)]
        >>> row = aggregate(recs)[0]
        >>> row.n_agents, row.reward.mean, row.violations["c"].mean
        (3, 1.5, 1.0)
    """
    cells: dict[tuple, dict[str, list[EpisodeRecord]]] = {}
    for r in records:
        key = (r.game, tuple(r.constraints), r.algo, r.method, bool(r.enforcer))
        cells.setdefault(key, {}).setdefault(r.run, []).append(r)
    first: dict[tuple, int] = {}
    for key in cells:
        first.setdefault(key[:4], len(first))
    order = sorted(cells, key=lambda k: (first[k[:4]], k[4]))
    rows = []
    for key in order:
        game, names, algo, method, enforcer = key
        agents = cells[key]
        for run, recs in agents.items():
            if len({r.train_seed for r in recs}) != 1:
                raise ResultsError(f"Run {run!r} has records with different training seeds.")
        means = [_agent_means(recs) for recs in agents.values()]

        def stat(k: str, means: list[dict[str, float]] = means) -> MeanCI:
            return mean_ci([m[k] for m in means], confidence)

        rows.append(SummaryRow(
            game=game, constraints=names, method=method, enforcer=enforcer,
            n_agents=len(agents), n_episodes=sum(len(v) for v in agents.values()),
            reward=stat("reward"),
            violations={name: stat(f"v:{name}") for name in names},
            violations_total=stat("violations_total"),
            intervention_rate=stat("intervention_rate"),
            steps=stat("steps"),
            truncated_fraction=math.fsum(m["truncated"] for m in means) / len(means),
            algo=algo,
        ))
    return rows


def format_table(rows: Sequence[SummaryRow]) -> str:
    """Render summary rows as a fixed-width text table (what the CLI prints).

    Args:
        rows: Summary rows from :func:`aggregate`.

    Returns:
        The table, one line per row after a header line. ``violations`` is
        the total over constraints; when some row monitors several
        constraints, one column per constraint follows it. When some row's
        agents were not trained by DQN, an ``algo`` column precedes ``method``. A statistic over
        a single agent has no interval and shows ``(n=1)`` instead.

    Example:
        >>> recs = [EpisodeRecord("r0", "G", "baseline", ("c",), 0, True, 0, 0,
        ...                       3.0, {"c": 0}, 2, 10, False)]
        >>> print(format_table(aggregate(recs)))  # doctest: +NORMALIZE_WHITESPACE
        game method enforcer agents reward violations intervention truncated
        G    baseline on     1      3.00 (n=1) 0.00 (n=1) 20.0% 0%
    """

    def pm(s: MeanCI, fmt: str = ".2f") -> str:
        if math.isnan(s.ci):  # one agent: no interval
            return f"{s.mean:{fmt}} (n={s.n})"
        return f"{s.mean:{fmt}} +- {s.ci:{fmt}}"

    names: list[str] = []
    for r in rows:
        names.extend(n for n in r.constraints if n not in names)
    per = names if any(len(r.constraints) > 1 for r in rows) else []
    algos = ("algo",) if any(r.algo != "dqn" for r in rows) else ()
    header = ("game", *algos, "method", "enforcer", "agents", "reward", "violations", *per,
              "intervention", "truncated")
    lines = [header]
    for r in rows:
        lines.append((r.game, *(r.algo for _ in algos), r.method, "on" if r.enforcer else "off",
                      str(r.n_agents),
                      pm(r.reward), pm(r.violations_total),
                      *(pm(r.violations[n]) if n in r.violations else "-" for n in per),
                      f"{100 * r.intervention_rate.mean:.1f}%",
                      f"{100 * r.truncated_fraction:.0f}%"))
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip()
                     for line in lines)


# --------------------------------------------------------------------------- files


def _json_float(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def _from_json_float(x: float | None) -> float:
    return math.nan if x is None else float(x)


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages that shape the results.

    Read from installed package metadata, so nothing is imported.

    Returns:
        ``{"python": ..., "torch": ..., "torchrl": ..., ...}``; a package that
        is not installed maps to ``"not installed"``.

    Example:
        >>> sorted(package_versions())[:3]
        ['ale-py', 'gymnasium', 'minatar']
    """
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@dataclass
class Results:
    """A whole evaluation: protocol, trained runs, episodes and versions.

    The summary is always recomputed from the episodes, so the two never
    disagree.

    Attributes:
        episodes: Every episode record.
        runs: One dict per trained agent: ``{"run", "run_dir", "config"}``
            with the full training config (``TrainConfig.to_dict()``).
        protocol: Evaluation settings (test seeds, episodes, step cap, ...).
        versions: Package versions (:func:`package_versions`).
        created: ISO 8601 UTC time stamp.
        confidence: Coverage of the summary's intervals.
    """

    episodes: list[EpisodeRecord]
    runs: list[dict[str, Any]] = field(default_factory=list)
    protocol: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=package_versions)
    created: str = field(
        default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds"))
    confidence: float = 0.95

    def summary(self) -> list[SummaryRow]:
        """Aggregate the episodes (:func:`aggregate`)."""
        return aggregate(self.episodes, self.confidence)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict in the :data:`SCHEMA` layout."""
        return {
            "schema": SCHEMA, "created": self.created, "versions": dict(self.versions),
            "protocol": dict(self.protocol), "confidence": self.confidence,
            "runs": list(self.runs),
            "summary": [row.to_dict() for row in self.summary()],
            "episodes": [r.to_dict() for r in self.episodes],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Results:
        """Inverse of :meth:`to_dict`.

        Raises:
            ResultsError: If the dict is not in the :data:`SCHEMA` layout.
        """
        if not isinstance(d, Mapping) or d.get("schema") != SCHEMA:
            got = d.get("schema") if isinstance(d, Mapping) else type(d).__name__
            raise ResultsError(f"Expected a results document with schema {SCHEMA!r}, got {got!r}.")
        kinds = {"episodes": list, "runs": list, "protocol": Mapping, "versions": Mapping}
        for key, kind in kinds.items():
            if key in d and not isinstance(d[key], kind):
                raise ResultsError(f"Results document: {key!r} must be a JSON "
                                   f"{'list' if kind is list else 'object'}, got "
                                   f"{type(d[key]).__name__}.")
        confidence = d.get("confidence", 0.95)
        if (isinstance(confidence, bool) or not isinstance(confidence, int | float)
                or not 0 < confidence < 1):
            raise ResultsError(f"Results document: confidence {confidence!r} must be a number "
                               "in (0, 1).")
        # Records written before they held the recipe: the run's config says which it was.
        algos = {r.get("run"): r["config"].get("algo", "dqn") for r in d.get("runs", [])
                 if isinstance(r, Mapping) and isinstance(r.get("config"), Mapping)}
        return cls(
            episodes=[EpisodeRecord.from_dict(
                {"algo": algos.get(e.get("run"), "dqn"), **e} if isinstance(e, Mapping) else e)
                for e in d.get("episodes", [])],
            runs=list(d.get("runs", [])), protocol=dict(d.get("protocol", {})),
            versions=dict(d.get("versions", {})), created=str(d.get("created", "")),
            confidence=float(confidence),
        )


def write_results(results: Results, path: str | os.PathLike) -> Path:
    """Write ``results`` as JSON, atomically.

    Args:
        results: The evaluation.
        path: Destination ``.json`` file.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "results.json"
        >>> rec = EpisodeRecord("r0", "G", "baseline", ("c",), 0, False, 0, 0, 1.0, {"c": 2},
        ...                     0, 5, False)
        >>> read_results(write_results(Results([rec]), p)).episodes == [rec]
        True
    """
    text = json.dumps(results.to_dict(), indent=1, allow_nan=False) + "\n"
    return atomic_write_text(path, text)


def read_results(path: str | os.PathLike) -> Results:
    """Read a JSON file written by :func:`write_results`.

    Args:
        path: The ``.json`` file.

    Returns:
        The :class:`Results`.

    Raises:
        ResultsError: If the file is missing, is not JSON, or has another layout.
    """
    try:
        return Results.from_dict(read_json(path, error=ResultsError, what="Results file"))
    except ResultsError as err:
        if str(path) in str(err):
            raise
        raise ResultsError(f"Results file {str(path)!r}: {err}") from None


def _write_csv(path: str | os.PathLike, rows: Sequence[Mapping[str, Any]]) -> Path:
    columns: list[str] = []
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: "" if isinstance(v, float) and math.isnan(v) else v
                      for k, v in row.items()} for row in rows)
    return atomic_write_text(path, buf.getvalue())


def write_summary_csv(rows: Sequence[SummaryRow], path: str | os.PathLike) -> Path:
    """Write summary rows as CSV (one line per row, :meth:`SummaryRow.to_flat`), atomically.

    An undefined value (the interval of a single agent) is an empty cell.

    Args:
        rows: Summary rows.
        path: Destination ``.csv`` file.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    return _write_csv(path, [r.to_flat() for r in rows])


def write_episodes_csv(records: Sequence[EpisodeRecord], path: str | os.PathLike) -> Path:
    """Write episode records as CSV, one ``violations[NAME]`` column per constraint, atomically.

    Args:
        records: Episode records.
        path: Destination ``.csv`` file.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    flat = []
    for r in records:
        d = r.to_dict()
        d["constraints"] = "+".join(r.constraints)
        violations = d.pop("violations")
        d.update({f"violations[{k}]": v for k, v in violations.items()})
        flat.append(d)
    return _write_csv(path, flat)
