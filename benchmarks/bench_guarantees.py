"""The masking guarantee over the whole capability matrix: tests/test_guarantees.py, longer.

Draws scenarios (see ``tests/_guarantees.py``) from the exact cells of the
capability matrix (:mod:`torchrl_fl.capabilities`: constraint kind, actor,
env stack, collection), one seed after the other, checks every step against
the offline replay (which labels the observations itself), and appends one
JSON line per scenario to ``--results`` (its cell, env-steps, violations,
misses per category and an example of each), so a run interrupted at any
point resumes where it stopped: the next run reads the file, counts what it
holds and goes on from the next seed.

While some value of some axis has fewer than ``--min-per-value`` env-steps,
the next scenario is drawn with that value (the one with the fewest steps);
after that, cheap scenarios (natively batched envs, large batches) until
``--steps`` env-steps are covered. It stops when both are reached or after
``--time-limit`` seconds, and prints the env-steps per value of each axis,
the misses per category (a miss is a step that breaks a guarantee) and the
failing seeds with one example each. ``--report`` prints that summary from
the results file alone.

Run: ``python benchmarks/bench_guarantees.py --steps 1000000 --min-per-value 20000``;
run one seed with ``--seed N`` (and the axis values given with ``--stack`` etc.), or
rerun a recorded scenario with ``--rerun N --results FILE``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests package

import torch  # noqa: E402

import tests._guarantees as G  # noqa: E402
from torchrl_fl import capabilities as cap  # noqa: E402

#: The stacks drawn under a forced value of another axis (no process, no emulator) and,
#: once every value has its steps, the cheap bulk.
CHEAP_STACKS = ("batched", "vector", "serial")
BULK_STACKS = ("batched", "vector")
PROCESS_COLLECTORS = ("multisync", "ray")
STUCK_AFTER = 3


def sizes(stack: str, collector: str, max_batch: int, scenario_steps: int) -> dict:
    """Batch and steps of a scenario by its stack and collection: large where steps are cheap."""
    if collector in PROCESS_COLLECTORS:  # a process start per worker: few, large scenarios
        return {"max_batch": max(4, max_batch // 2), "steps": 200}
    if stack in ("batched", "vector", "serial"):
        return {"max_batch": max_batch, "steps": scenario_steps}
    if stack == "parallel":
        return {"max_batch": max(4, max_batch // 2), "steps": 200}
    if stack == "minatar":
        return {"max_batch": 32, "steps": 1000}
    if stack in ("ale-pixels", "ale-ram"):  # a SerialEnv of up to 8 emulators
        return {"max_batch": 8, "steps": 500}
    return {"max_batch": 1, "steps": 1000}  # single


def next_scenario(seed: int, counts: dict[str, Counter], stuck: Counter,
                  args) -> tuple[G.Scenario, str | None]:
    """The scenario of ``seed`` and the value it was forced to (``"axis=value"``).

    The least-covered axis value below the minimum is forced, else bulk. A value whose
    scenarios raised ``STUCK_AFTER`` times without a step is no longer forced (the
    summary names it), so one broken cell cannot hold the run.
    """
    low = [(counts[axis][v], i, axis, v) for i, (axis, values) in enumerate(cap.AXES.items())
           for v in values if counts[axis][v] < args.min_per_value
           and stuck[f"{axis}={v}"] < STUCK_AFTER]
    force: dict[str, tuple[str, ...]] = {}
    forced = None
    if low:
        _, _, axis, value = min(low)
        force[axis] = (value,)
        forced = f"{axis}={value}"
    stacks = force.get("stack") or (CHEAP_STACKS if low else BULK_STACKS)
    collectors = force.get("collector") or (("loop", "collector") if low or seed % 5 else
                                            ("collector",))
    if force.get("collector", ("",))[0] in PROCESS_COLLECTORS:
        stacks = ("batched", "vector")  # a process per worker: large native batches in it
    pairs = [(st, co) for st in stacks for co in collectors]
    k = seed % len(pairs)
    for stack, collector in pairs[k:] + pairs[:k]:  # the first pair with an exact cell
        size = sizes(stack, collector, args.max_batch, args.scenario_steps)
        try:
            return G.draw(seed, kinds=force.get("kind"), actors=force.get("actor"),
                          stacks=(stack,), collectors=(collector,), **size), forced
        except ValueError:
            continue
    raise ValueError(f"no exact cell with {force}")


# ------------------------------------------------------------------ the results file
def read_results(path: Path) -> list[dict]:
    """The scenarios recorded in ``path`` (a line cut short by an interruption is skipped)."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def append_result(path: Path, row: dict) -> None:
    """Append one JSON line with a single ``write`` on an ``O_APPEND`` file, then fsync."""
    data = (json.dumps(row, sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        size = os.fstat(fd).st_size
        if size:  # after an interrupted write, start on a line of its own
            with open(path, "rb") as f:
                f.seek(size - 1)
                if f.read(1) != b"\n":
                    data = b"\n" + data
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def row_of(s: G.Scenario, r: G.Result, seconds: float) -> dict:
    return {"seed": s.seed, **s.cell, "env": s.env, "rows": s.rows, "scenario_steps": s.steps,
            "steps": r.steps, "violations": r.violations, "fallbacks": r.fallbacks,
            "labeled": r.labeled, "misses": dict(r.misses),
            "examples": {k: v[:300] for k, v in r.examples.items()},
            "seconds": round(seconds, 2), "describe": G.describe(s)[:600]}


def stuck_values(rows: list[dict]) -> Counter:
    """Per forced ``"axis=value"``: its scenarios that raised before their first step."""
    return Counter(row["forced"] for row in rows
                   if row.get("forced") and row["misses"].get("error") and not row["steps"])


def tally(rows: list[dict]) -> tuple[dict[str, Counter], Counter, int, list[dict]]:
    counts = {axis: Counter() for axis in cap.AXES}
    misses, total, failing = Counter(), 0, []
    for row in rows:
        for axis in cap.AXES:
            counts[axis][row[axis]] += row["steps"]
        total += row["steps"]
        misses.update(row["misses"])
        if row["misses"]:
            failing.append(row)
    return counts, misses, total, failing


def summary(rows: list[dict], elapsed: float | None = None) -> str:
    counts, misses, total, failing = tally(rows)
    seconds = sum(r["seconds"] for r in rows)
    lines = [f"env-steps covered: {total:,} in {len(rows)} scenarios, "
             f"{seconds:,.0f} s of scenarios ({total / max(seconds, 1e-9):,.0f} env-steps/s)"
             + (f", {elapsed:,.0f} s this run" if elapsed is not None else "")]
    for axis, values in cap.AXES.items():
        lines.append(f"  {axis:>9}: " + ", ".join(f"{v} {counts[axis][v]:,}" for v in values))
    least = min((counts[a][v], f"{a}={v}") for a, vs in cap.AXES.items() for v in vs)
    lines.append(f"  fewest: {least[1]} with {least[0]:,} env-steps")
    lines.append(f"violations seen: {sum(r['violations'] for r in rows):,}; rows with no safe "
                 f"action: {sum(r['fallbacks'] for r in rows):,}; labelled env-steps: "
                 f"{sum(r['labeled'] for r in rows):,}")
    lines.append(f"misses: {sum(misses.values())} in {len(failing)} failing scenarios")
    stuck = [v for v, n in stuck_values(rows).items() if n >= STUCK_AFTER]
    if stuck:
        lines.append(f"  values whose scenarios kept raising before a step: {stuck}")
    for k in G.CATEGORIES:
        if misses[k]:
            example = next(r["examples"][k] for r in failing if k in r["examples"])
            lines.append(f"  {k:>13}: {misses[k]:>8}  e.g. {example[:200]}")
    for r in failing[:10]:
        lines.append(f"  failing {r['describe'][:300]}\n    {r['misses']}")
    return "\n".join(lines)


def recorded(row: dict, args) -> G.Scenario:
    """The scenario a results row describes, drawn again from its seed and forced cell."""
    force = dict([row["forced"].split("=")]) if row.get("forced") else {}
    size = sizes(row["stack"], row["collector"], args.max_batch, args.scenario_steps)
    s = G.draw(row["seed"], kinds=(force["kind"],) if "kind" in force else None,
               actors=(force["actor"],) if "actor" in force else None,
               stacks=(row["stack"],), collectors=(row["collector"],), **size)
    if G.describe(s)[:600] != row["describe"]:
        raise SystemExit(f"seed {row['seed']} draws {G.describe(s)[:300]}, but the results "
                         f"file has {row['describe'][:300]}: run with the same --max-batch "
                         "and --scenario-steps as the run that wrote it")
    return s


def rerun(args) -> None:
    """Run the recorded scenario of ``--rerun SEED`` again, verbose."""
    rows = [r for r in read_results(args.results) if r["seed"] == args.rerun]
    if not rows:
        raise SystemExit(f"seed {args.rerun} is not in {args.results}")
    s = recorded(rows[-1], args)
    r = G.run(s)
    print(G.describe(s))
    print(f"env-steps {r.steps}, violations {r.violations}, fallback rows {r.fallbacks}; "
          f"recorded misses {rows[-1]['misses']}")
    for k, n in r.misses.items():
        print(f"  {k} x{n}: {r.examples[k]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000, help="env-steps to cover")
    parser.add_argument("--min-per-value", type=int, default=100_000,
                        help="env-steps each value of each axis gets first")
    parser.add_argument("--time-limit", type=float, default=600.0, help="seconds at most")
    parser.add_argument("--results", type=Path, default=Path("runs/guarantees.jsonl"),
                        help="the JSON lines file the scenarios are appended to (resumed)")
    parser.add_argument("--fresh", action="store_true", help="start a new results file")
    parser.add_argument("--report", action="store_true", help="print the file's summary only")
    parser.add_argument("--first-seed", type=int, default=1000, help="first scenario seed")
    parser.add_argument("--seed", type=int, default=None, help="run this one seed, verbose")
    parser.add_argument("--rerun", type=int, default=None,
                        help="rerun the scenario of this seed as --results recorded it")
    parser.add_argument("--kind", default=None, help="with --seed: the forced kind")
    parser.add_argument("--actor", default=None, help="with --seed: the forced actor")
    parser.add_argument("--stack", default=None, help="with --seed: the forced stack")
    parser.add_argument("--collector", default=None, help="with --seed: the forced collector")
    parser.add_argument("--scenario-steps", type=int, default=300,
                        help="steps per scenario on the cheap stacks")
    parser.add_argument("--max-batch", type=int, default=1024, help="largest native batch")
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # the envs' spec-check chatter
    warnings.simplefilter("ignore", (UserWarning, DeprecationWarning, FutureWarning))
    if args.report:
        print(summary(read_results(args.results)))
        return
    if args.rerun is not None:
        rerun(args)
        return
    if args.seed is not None:
        stack = args.stack or "batched"
        collector = args.collector or "loop"
        size = sizes(stack, collector, args.max_batch, args.scenario_steps)
        s = G.draw(args.seed, kinds=args.kind and (args.kind,), actors=args.actor and
                   (args.actor,), stacks=(stack,), collectors=(collector,), **size)
        r = G.run(s)
        print(G.describe(s))
        print(f"env-steps {r.steps}, violations {r.violations}, fallback rows {r.fallbacks}")
        for k, n in r.misses.items():
            print(f"  {k} x{n}: {r.examples[k]}")
        return
    args.results.parent.mkdir(parents=True, exist_ok=True)
    if args.fresh and args.results.exists():
        args.results.unlink()
    rows = read_results(args.results)
    seed = max([r["seed"] for r in rows], default=args.first_seed - 1) + 1
    if rows:
        print(f"resuming {args.results}: {len(rows)} scenarios, next seed {seed}", flush=True)
    start = last = time.monotonic()
    try:
        while time.monotonic() - start < args.time_limit:
            counts, _, total, _ = tally(rows)
            stuck = stuck_values(rows)
            lowest = min([counts[a][v] for a, vs in cap.AXES.items() for v in vs
                          if stuck[f"{a}={v}"] < STUCK_AFTER] or [args.min_per_value])
            if total >= args.steps and lowest >= args.min_per_value:
                break
            s, forced = next_scenario(seed, counts, stuck, args)
            t0 = time.monotonic()
            r = G.run(s)
            row = {**row_of(s, r, time.monotonic() - t0), "forced": forced}
            append_result(args.results, row)
            rows.append(row)
            if r.misses:
                print(f"  MISS seed {seed}: {dict(r.misses)} {G.describe(s)[:200]}", flush=True)
            seed += 1
            now = time.monotonic()
            if now - last > 60:
                last = now
                print(f"[{now - start:,.0f} s] " + summary(rows).splitlines()[0], flush=True)
    finally:
        if G.RAY_STARTED:
            import ray

            ray.shutdown()
    print(summary(rows, time.monotonic() - start))


if __name__ == "__main__":
    main()
