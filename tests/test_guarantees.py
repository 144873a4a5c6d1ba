"""The masking guarantee, on random stacks of real TorchRL envs (see tests/_guarantees.py).

(a) no violation where the policy follows the mask and the fallback flag is
False; (b) every other violation flagged; (c) the combined mask never all
False; (d) DFA states and violations equal an offline plain-Python replay.
The benchmark ``benchmarks/bench_guarantees.py`` runs the same harness longer.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import pytest

import tests._guarantees as G
from tests._guarantees import CATEGORIES, Oracle, Scenario, describe, draw, run

FAST_KINDS = ("gym", "vec", "serial-out", "serial-in", "toy", "toy-serial")
SEEDS = range(24)


pytestmark = pytest.mark.usefixtures("one_thread")


def check(s: Scenario) -> None:
    result = run(s)
    report = "\n".join(f"  {k} x{n}: {result.examples[k]}" for k, n in result.misses.items())
    assert not result.misses, f"{describe(s)}\n{report}"
    assert result.steps == s.steps * s.batch  # every step was checked


@pytest.mark.parametrize("seed", SEEDS)
def test_random_stack(seed):
    check(draw(seed, steps=50, envs=FAST_KINDS))


def _scenario(**kw) -> Scenario:
    base = {
        "seed": 0,
        "env": "serial-out",
        "categorical": True,
        "action_mask": True,
        "policy": "rand",
        "lookahead": True,
        "casts": [],
        "batch": 3,
        "steps": 60,
        "reset_prob": 0.15,
    }
    return Scenario(**{**base, **kw})


# Every action from the start leads to a violation on the product of the three (l r, then
# r anything, then l l l), though each alone allows l: the product lookahead and the AND of
# the monitors' rows disagree there.
PRODUCT_DEAD_END = [(".* l r", "partial", -2.5), (".* r (r|l)", "partial", -2.5),
                    (".* l{3}", "none", -2.5)]

# The cases main got wrong, named so that a failure says which one.
CASES = {
    "contradictory monitors, ActionMask outermost": _scenario(
        patterns=[(".* l", "partial", -1.0), (".* r", "none", -2.0)]
    ),
    "contradictory monitors, enforced, one-hot": _scenario(
        patterns=[(".* l", "none", -1.0), (".* r", "partial", -1.0), (".* l l", "full", 0.0)],
        policy="enforced",
        categorical=False,
        action_mask=False,
    ),
    "to(float64) on the monitors": _scenario(
        patterns=[(".* (l r){2}", "partial", -1.0)], casts=["float64"]
    ),
    "to(float16) and back": _scenario(
        env="gym",
        batch=1,
        patterns=[(".* l{3}", "none", -1.0), (".* r r", "full", 0.0)],
        casts=["float16", "float32"],
    ),
    "ActionMask over SerialEnv, partial resets": _scenario(
        patterns=[(".* r r", "partial", 0.0), ("(r* l){3}", "none", -1.0)]
    ),
    "ActionMask over SerialEnv of monitored envs": _scenario(
        env="serial-in", patterns=[(".* r r", "partial", 0.0)]
    ),
    "ActionMask over GymEnv(num_envs)": _scenario(
        env="vec", reset_prob=0.0, patterns=[(".* l l", "partial", 0.0), (".* r r", "none", 0.0)]
    ),
    "env mask, batched toy env, enforced": _scenario(
        env="toy",
        patterns=[(".* c c", "partial", -1.0), (".* a b", "full", -1.0)],
        policy="enforced",
        lookahead="per-constraint",
    ),
    "env mask against contradictory monitors": _scenario(
        env="toy-serial", patterns=[(".* a", "partial", -1.0), (".* (b|c)", "none", -2.0)]
    ),
    "dead end after one symbol": _scenario(
        env="toy", batch=2, patterns=[(".* c .", "partial", -1.0)]
    ),
    "masked actor, product lookahead, SerialEnv, partial resets": _scenario(
        patterns=PRODUCT_DEAD_END, policy="masked", action_mask=False
    ),
    "masked actor, env mask, batched toy env, one-hot, to(float64)": _scenario(
        env="toy",
        batch=6,
        categorical=False,
        patterns=[(".* c c", "partial", -1.0), (".* a b", "full", -1.0)],
        policy="masked",
        lookahead=False,
        casts=["float64"],
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_known_case(name):
    check(CASES[name])


def test_parallel_env():
    # each worker process costs seconds to start: one scenario, two workers, monitors outside
    # (the benchmark also draws ParallelEnv stacks with the monitors inside the workers)
    check(
        _scenario(
            env="parallel-out",
            batch=2,
            steps=40,
            patterns=[(".* r r", "partial", -1.0), (".* l l l", "full", 0.0)],
        )
    )


# ------------------------------------------------------------ the harness itself
def test_checks_can_fail():
    s = _scenario(
        env="gym", batch=1, action_mask=False, reset_prob=0.0, patterns=[(".* l", "partial", 0.0)]
    )
    other = dataclasses.replace(s, patterns=[(".* r r", "partial", 0.0)])
    result = run(s, stack=other)  # replayed against a constraint the env does not monitor
    assert min(result.misses[k] for k in ("replay", "mask", "violation")) > 0
    result = run(dataclasses.replace(s, action_mask=True), stack=s)  # claims ActionMask, has none
    assert result.misses["outside-mask"] > 0
    broken = dataclasses.replace(s, patterns=[("(", "partial", 0.0)])
    assert run(broken).misses["error"] == 1


def test_a_masked_actor_outside_the_monitors_mask_is_caught(monkeypatch):
    # ConstraintMask's product lookahead alone (not ANDed with the monitors' combined mask)
    # finds no jointly safe action at the start and samples among all of them, where the
    # monitors allow only l: the harness reports the actions outside the monitors' mask
    s = _scenario(patterns=PRODUCT_DEAD_END, policy="masked", action_mask=False,
                  reset_prob=0.0, steps=30)
    assert not run(s).misses
    make_policy = G.make_policy

    def product_only(scenario, env, constraints):
        policy = make_policy(scenario, env, constraints)
        policy.module[0].action_mask_key = None
        return policy

    monkeypatch.setattr(G, "make_policy", product_only)
    assert run(s).misses["outside-mask"] > 0


def test_oracle_lookahead_and_joint_rule():
    c = draw(0)  # any scenario: only its constraints' factory is used
    c = dataclasses.replace(
        c, env="gym", patterns=[(".* l .", "partial", -1.0), (".* r", "none", -3.0)]
    )
    oracle = Oracle(c.constraints(), c.symbols)
    start = [k.dfa.start for k in oracle.constraints]
    rule = oracle.mask(start, (True, True))
    # l leads to a dead end of the first constraint, r violates the second: nothing is safe
    assert not rule.safe and rule.lookahead == (False, False)
    # l violates nothing now (count 0), r violates one: the joint rule keeps l
    assert rule.one_step_safe and rule.joint == (True, False)
    after_l = [oracle.constraints[0].dfa.run(["l"]), start[1]]
    rule = oracle.mask(after_l, (True, True))
    # both violate one constraint; severities 1 (l) and 1 + 3 (r)
    assert not rule.one_step_safe and rule.joint == (True, False)
    assert oracle.mask(after_l, (False, True)).joint == (False, True)  # only r is legal


def test_draw_covers_the_stack_space():
    drawn = [draw(seed, envs=FAST_KINDS) for seed in SEEDS]
    seen = Counter()
    for s in drawn:
        seen.update(
            [
                s.env,
                s.policy,
                f"mask={s.action_mask}",
                f"cat={s.categorical}",
                f"n={len(s.patterns)}",
                *(mode for _, mode, _ in s.patterns),
            ]
        )
        seen.update(["cast"] if s.casts else [])
        seen.update(["partial-resets"] if s.reset_prob and s.batch > 1 else [])
        if len(s.patterns) >= 2 and s.patterns[0][0] in (".* l", ".* a"):
            seen.update(["contradictory"])
    for key in (
        *FAST_KINDS,
        "rand",
        "enforced",
        "masked",
        "mask=True",
        "mask=False",
        "cat=True",
        "cat=False",
        "n=1",
        "n=2",
        "n=3",
        "full",
        "partial",
        "none",
        "cast",
        "partial-resets",
        "contradictory",
    ):
        assert seen[key] > 0, key
    assert set(CATEGORIES) >= {"violation", "unflagged", "empty-mask", "replay"}
