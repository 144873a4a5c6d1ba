"""The masking guarantee, on random stacks of real TorchRL envs (see tests/_guarantees.py).

(a) no violation where the policy follows the mask and the fallback flag is
False; (b) every other violation flagged; (c) the combined mask never all
False; (d) DFA states, violations and labels equal an offline plain-Python
replay that labels the observations itself. The scenarios are drawn from the
exact cells of the capability matrix (:mod:`torchrl_fl.capabilities`): at
least one per value of each axis here; the benchmark
``benchmarks/bench_guarantees.py`` runs the same harness over the whole matrix,
longer.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import pytest
import torch
from tensordict.nn import TensorDictModule

import tests._guarantees as G
from tests._guarantees import CATEGORIES, Oracle, Scenario, describe, draw, run
from torchrl_fl import capabilities as cap

SEEDS = range(16)


pytestmark = pytest.mark.usefixtures("one_thread")


def check(s: Scenario) -> None:
    result = run(s)
    report = "\n".join(f"  {k} x{n}: {result.examples[k]}" for k, n in result.misses.items())
    assert not result.misses, f"{describe(s)}\n{report}"
    assert result.steps == s.steps * s.rows  # every step was checked
    if s.labeled:
        assert result.labeled == result.steps  # and its labels


@pytest.mark.parametrize("seed", SEEDS)
def test_random_stack(seed):
    check(draw(seed, steps=50))


# One quick scenario per value of each axis (the other axes drawn, on fast stacks). The
# process-based and emulator values cost seconds each: one short scenario apiece.
SLOW = {"parallel": 20, "multisync": 20, "ray": 20, "minatar": 40, "ale-pixels": 20,
        "ale-ram": 30}
AXIS_VALUES = [(axis, v) for axis, values in cap.AXES.items() for v in values]


def _axis_scenario(axis: str, value: str) -> Scenario:
    force = {"kind": "kinds", "actor": "actors", "stack": "stacks", "collector": "collectors"}
    kw = {force[axis]: (value,)}
    if axis == "collector" and value in ("multisync", "ray"):
        kw["stacks"] = ("batched",)  # a worker process or actor to start: a cheap env inside
    emulated = value in ("minatar", "ale-pixels", "ale-ram")
    return draw(7, steps=SLOW.get(value, 40), max_batch=2 if emulated else 6, workers=1, **kw)


@pytest.mark.parametrize("axis, value", AXIS_VALUES, ids=[f"{a}={v}" for a, v in AXIS_VALUES])
def test_every_value_of_every_axis(axis, value):
    s = _axis_scenario(axis, value)
    assert s.cell[axis] == value
    check(s)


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
# Guards on the toy env's labels: under x, b then a violates; c under y is a dead end.
TOY_GUARDED = [(".* b<x> a", "partial", -1.0), (".* c<y> .", "none", -2.5)]

# The cases main got wrong, and the label timing, named so that a failure says which one.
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
    "labels across partial resets, batched toy env, masked actor": _scenario(
        env="toy", batch=8, patterns=TOY_GUARDED, policy="masked", action_mask=False,
        reset_prob=0.3, steps=80,
    ),
    "labels in the workers, monitors outside, enforced, partial resets": _scenario(
        env="toy-serial", batch=3, inner=2, patterns=TOY_GUARDED, policy="enforced",
        labeler_inside=True, reset_prob=0.3,
    ),
    "mixed set, labels and monitors in the workers, ActionMask outermost": _scenario(
        env="serial-in", patterns=[(".* r<x> r", "partial", -1.0), (".* l l l", "full", -2.0)],
        reset_prob=0.3, exclusive=True,
    ),
    "random actor (init_random_frames) under ActionMask, Ray collector": _scenario(
        env="toy-serial", batch=2, inner=8, workers=2, collector="ray", reset_prob=0.0,
        steps=30, patterns=[(".* a", "full", -1.0), (".* (b|c)", "partial", -2.0)],
    ),
    "mixed set, full-mode guard, Collector": _scenario(
        env="toy", batch=5, patterns=[(".* a<y> a", "full", -1.0), (".* c c", "partial", 0.0)],
        policy="masked", collector="collector", reset_prob=0.0,
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_known_case(name):
    check(CASES[name])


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


def _blind(policy):
    """The masked actor reading labels that never hold, instead of the observation's."""
    mask = policy.module[0]
    names = [key[-1] for key in mask.enforcer._label_keys]

    def false_labels(obs):
        return tuple(torch.zeros(*obs.shape[:-1], 1, dtype=torch.bool) for _ in names)

    fake = TensorDictModule(false_labels, ["observation"], [("blind", n) for n in names])
    mask.enforcer._label_keys = [("blind", n) for n in names]
    return type(policy)(fake, *policy.module)


def test_a_masked_actor_that_ignores_labels_is_caught(monkeypatch):
    # one state-conditioned constraint, no env mask: the masked actor alone (not ANDed with
    # the monitors' mask) masks exactly as the monitor does; reading labels that never
    # hold, it samples l under x after an r, which the harness, labelling the observations
    # itself, reports
    s = _scenario(env="vec", batch=16, patterns=[(".* r l<x>", "partial", -1.0)],
                  policy="masked", action_mask=False, reset_prob=0.0, steps=40)
    make_policy = G.make_policy

    def alone(scenario, env, constraints):
        policy = make_policy(scenario, env, constraints)
        policy.module[0].action_mask_key = None
        return policy

    monkeypatch.setattr(G, "make_policy", alone)
    assert not run(s).misses
    monkeypatch.setattr(G, "make_policy", lambda *a: _blind(alone(*a)))
    result = run(s)
    assert result.misses["outside-mask"] > 0 and result.misses["unflagged"] > 0


def test_labels_one_step_late_are_caught(monkeypatch):
    # a Labeler fed the previous observation (the step counter minus one) labels each step
    # with the state before it: the labels, and the DFA states they lead to, differ from
    # the replay's
    s = _scenario(env="toy", batch=8, patterns=TOY_GUARDED, reset_prob=0.2, steps=40)
    assert not run(s).misses
    labels = G.toy_labels

    def late(obs):
        return labels(obs - torch.tensor([0, 1]))

    monkeypatch.setattr(G, "toy_labels", late)
    result = run(s)
    assert result.misses["labels"] > 0 and result.misses["replay"] > 0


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


def test_oracle_safety_game_on_labels():
    # ".* b<x> a" over a b c: after b under x, a violates; the environment can always
    # pick x, so b is safe only if some action avoids a afterwards (c or b do): winning
    s = _scenario(env="toy", patterns=[(".* b<x> a", "partial", -1.0), (".* <y> c", "none",
                                                                         -1.0)])
    oracle = Oracle(s.constraints(), s.symbols, s.propositions())
    start = [c.start for c in oracle.constraints]
    legal = (True, True, True)
    x, y, neither = (True, False), (False, True), (False, False)
    # ".* <y> c": any step under y, then c, violates; from the start nothing violates at once
    assert oracle.mask(start, legal, neither).lookahead == (True, True, True)
    after_b_x, flags = oracle.step(start, 1, x)
    assert flags == (False, False)
    rule = oracle.mask(list(after_b_x), legal, neither)
    assert rule.lookahead == (False, True, True) and rule.one_step_safe  # a now violates
    after_y, _ = oracle.step(start, 0, y)
    rule = oracle.mask(list(after_y), legal, neither)
    assert rule.lookahead == (True, True, False)  # c after a step under y violates


def test_draw_covers_the_matrix_and_only_exact_cells():
    seen = Counter()
    for seed in range(300):
        s = draw(seed, stacks=cap.STACKS, collectors=cap.COLLECTORS)
        assert isinstance(s.support(), cap.Exact), describe(s)
        seen.update(f"{axis}={value}" for axis, value in s.cell.items())
        seen.update(mode for _, mode, _ in s.patterns)
        seen.update(["cast"] if s.casts else [])
        seen.update(["partial-resets"] if s.reset_prob and s.rows > 1 else [])
        seen.update(["labeler-inside"] if s.labeler_inside else [])
        seen.update(["exclusive"] if s.exclusive and s.labeled else [])
        seen.update(["ram-labels"] if s.ram_labels else [])
        if len(s.patterns) >= 2 and s.patterns[0][0] in (".* l", ".* a", ".* n"):
            seen.update(["contradictory"])
    expected = [f"{a}={v}" for a, v in AXIS_VALUES] + [
        "full", "partial", "none", "cast", "partial-resets", "labeler-inside", "exclusive",
        "ram-labels", "contradictory"]
    assert [k for k in expected if not seen[k]] == []
    assert set(CATEGORIES) >= {"violation", "unflagged", "empty-mask", "replay", "labels"}
