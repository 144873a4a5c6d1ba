"""The masking guarantee on many random stacks: the harness of tests/test_guarantees.py, longer.

Draws scenarios (random monitors, reset modes, env kinds and batch sizes,
ActionMask or not, rand_action, the enforcer or a masked actor, dtype casts,
partial resets; see ``tests/_guarantees.py``) one seed after the other until ``--steps``
env-steps are covered or ``--time-limit`` seconds have passed, checks every
step against the offline replay, and prints the env-steps covered, the misses
per category (a miss is a step that breaks a guarantee), the failing seeds
with one example each, and the env-steps per second (harness included).

Run: ``python benchmarks/bench_guarantees.py --steps 1000000``; replay one
seed with ``--seed N --steps 0``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests package

import torch  # noqa: E402

from tests._guarantees import CATEGORIES, Result, describe, draw, run  # noqa: E402

KINDS = ("gym", "vec", "serial-out", "serial-in", "toy", "toy-serial")
NATIVE_KINDS = ("toy", "vec")
SLOW_KINDS = ("parallel-out", "parallel-in", "vec-async")  # a process per worker


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000, help="env-steps to cover")
    parser.add_argument("--time-limit", type=float, default=300.0, help="seconds at most")
    parser.add_argument("--first-seed", type=int, default=1000, help="first scenario seed")
    parser.add_argument("--seed", type=int, default=None, help="run this one seed, verbose")
    parser.add_argument("--scenario-steps", type=int, default=300, help="steps per scenario")
    parser.add_argument("--max-batch", type=int, default=1024, help="largest batch drawn")
    parser.add_argument(
        "--slow-every",
        type=int,
        default=60,
        help="every N-th scenario uses a process-based env (0: never)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.seed is not None:
        s = draw(args.seed, steps=args.scenario_steps, max_batch=args.max_batch)
        r = run(s)
        print(describe(s))
        print(f"env-steps {r.steps}, violations {r.violations}, fallback rows {r.fallbacks}")
        for k, n in r.misses.items():
            print(f"  {k} x{n}: {r.examples[k]}")
        return
    total, failing, kinds = Result(), [], Counter()
    start = last = time.monotonic()
    seed = args.first_seed
    scenarios = 0
    while total.steps < args.steps and time.monotonic() - start < args.time_limit:
        slow = args.slow_every and scenarios % args.slow_every == args.slow_every - 1
        if slow:  # process start dominates: few, short
            s = draw(seed, steps=60, envs=SLOW_KINDS, max_batch=4)
        elif scenarios % 3:  # natively batched envs, where large batches are cheap
            s = draw(seed, steps=args.scenario_steps, envs=NATIVE_KINDS, max_batch=args.max_batch)
        else:
            s = draw(seed, steps=args.scenario_steps, envs=KINDS, max_batch=4)
        r = run(s)
        total.merge(r)
        kinds[s.env] += r.steps
        if r.misses:
            failing.append((s, r))
        seed += 1
        scenarios += 1
        now = time.monotonic()
        if now - last > 15:
            last = now
            print(
                f"  {total.steps:>10} env-steps, {scenarios} scenarios, "
                f"{len(failing)} failing, {total.steps / (now - start):,.0f} env-steps/s",
                flush=True,
            )
    elapsed = time.monotonic() - start
    print(
        f"env-steps covered: {total.steps} in {scenarios} scenarios (seeds "
        f"{args.first_seed}..{seed - 1}), {elapsed:.0f} s, {total.steps / elapsed:,.0f} "
        "env-steps/s"
    )
    print("env-steps per kind: " + ", ".join(f"{k} {n}" for k, n in kinds.most_common()))
    print(f"violations seen: {total.violations}; rows with no safe action: {total.fallbacks}")
    print(f"misses: {sum(total.misses.values())} in {len(failing)} failing scenarios")
    for k in CATEGORIES:
        if total.misses[k]:
            print(f"  {k:>13}: {total.misses[k]:>8}  e.g. {total.examples[k][:200]}")
    for s, r in failing[:8]:
        print(f"  failing {describe(s)}\n    {dict(r.misses)}")


if __name__ == "__main__":
    main()
