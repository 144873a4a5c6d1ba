"""The enforcer's promise, from every joint state the monitors can be in.

With ``lookahead=True`` the enforcer (and :class:`ConstraintMask`) allows
exactly the actions into the winning set of the product safety game, solved
on the whole product ``Q_1 x ... x Q_n``: so from a winning joint state it
never walks into a joint state from which every continuation violates, and
it runs out of allowed actions only in a losing one. Checked against the
brute-force game of :mod:`tests.modules._oracle`, on every joint state and
along walks whose monitors follow the reset modes (violations forced in
between, so that ``"none"``-mode DFAs sit in accepting states and
``"partial"``-mode ones restart while the others do not).
"""

from __future__ import annotations

import random

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical

from tests.modules._oracle import BruteForceGame
from torchrl_fl import Constraint, ConstraintEnforcer
from torchrl_fl.automata import Propositions, product_allowed_table
from torchrl_fl.modules import ConstraintMask

MASK = ("constraints", "actor_mask")
FLAG = ("constraints", "actor_no_allowed")
SYMBOLS = ["n", "f", "up"]
PROPS = Propositions(["p", "q"])
LABELINGS = [{"p": p, "q": q} for p in (False, True) for q in (False, True)]


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny tensors: one torch thread."""


def _counterexample():
    # Found by a randomized check: at (0, 0, 4), c2 in its accepting state (none mode), the
    # per-constraint AND allowed n, into (0, 1, 1): there up violates c0, n violates c1, and
    # f leads c2 to "n f", after which every action violates.
    return [Constraint.from_regex("c0", ".* up", SYMBOLS, reset="partial"),
            Constraint.from_regex("c1", ".* n{2,}", SYMBOLS, reset="partial"),
            Constraint.from_regex("c2", ".* n f .", SYMBOLS, reset="none")]


def _q(num_actions, gen=None):
    return TensorDictModule(
        lambda obs: torch.randn(obs.shape[0], num_actions, generator=gen), ["obs"],
        ["action_value"])


def test_counterexample_no_joint_dead_end_after_a_none_mode_violation():
    cs = _counterexample()
    joint = (0, 0, 4)
    assert 4 in cs[2].dfa.accepting and cs[2].dfa.step(4, "n") == 1
    oracle = BruteForceGame(cs)
    assert oracle.step(joint, 0, {}) == (0, 1, 1) and (0, 1, 1) not in oracle.winning
    expected = oracle.mask(joint)[0]
    assert expected == [False, True, False]  # only f: f f f ... never violates
    row = joint[0] * 15 + joint[1] * 5 + joint[2]
    assert product_allowed_table([c.dfa for c in cs], cs[0].alphabet)[row].tolist() == expected
    td = TensorDict({c.state_key: torch.tensor([q]) for c, q in zip(cs, joint, strict=True)},
                    [1])
    assert ConstraintMask(cs)(td.clone())[MASK].tolist() == [expected]
    enforcer = ConstraintEnforcer(_q(3), cs, spec=Categorical(3))
    for q_values in ([5.0, 0.0, 0.0], [0.0, -1.0, 0.0]):  # n preferred, or f least preferred
        out = enforcer(td.clone().set("obs", torch.tensor([q_values])))
        assert out["action"].tolist() == [1] and not out["enforcer_no_allowed"].any()


def _random_pattern(rng: random.Random, labelled: bool) -> str:
    x, y = rng.choice(SYMBOLS), rng.choice(SYMBOLS)
    guard = rng.choice(["<p>", "<!p>", "<q>", "<p & !q>"]) if labelled else ""
    return rng.choice([
        f".* {x}{guard}", f".* {x}{guard}{{2,}}", f".* {x}{guard} {y} .",
        f".* {x} {y}{guard}", f".* ({x} {y}){{2}}", f".* {x}{{3}}", f".* {x}{guard} . {y}",
        f".* [{x} {y}]{{2}}",
    ])


def _random_set(seed: int) -> list[Constraint]:
    rng = random.Random(seed)
    labelled = seed % 3 == 2  # a third of the sets mix in state-conditioned constraints
    cs = []
    for i in range(rng.choice([2, 3])):
        pattern = _random_pattern(rng, labelled and (i == 0 or rng.random() < 0.4))
        cs.append(Constraint.from_regex(
            f"c{i}", pattern, SYMBOLS, propositions=PROPS if labelled else None,
            reset=rng.choice(["none", "partial", "full"]), penalty=-rng.choice([1.0, 2.0, 5.0])))
    return cs


def _label_td(td, labels_per_row, names):
    for name in names:
        td["labels", name] = torch.tensor([[labels[name]] for labels in labels_per_row])
    return td


@pytest.mark.parametrize("seed", range(30))
def test_mask_is_the_whole_product_game_at_every_joint_state(seed):
    cs = _random_set(seed)
    labelled = any(c.is_state_conditioned for c in cs)
    labelings = LABELINGS if labelled else [{}]
    oracle = BruteForceGame(cs, labelings)
    rows = [(joint, labels) for joint in oracle.states for labels in labelings]
    td = TensorDict({c.state_key: torch.tensor([r[0][i] for r in rows])
                     for i, c in enumerate(cs)}, [len(rows)])
    _label_td(td, [r[1] for r in rows], ["p", "q"] if labelled else [])
    out = ConstraintMask(cs)(td.clone())
    expected = [oracle.mask(joint, labels) for joint, labels in rows]
    patterns = [c.dfa for c in cs]
    assert out[MASK].tolist() == [m for m, _ in expected], patterns
    assert out[FLAG].squeeze(-1).tolist() == [f for _, f in expected], patterns
    # no allowed action only where the joint state is losing under these labels
    for (joint, _), (_, stuck) in zip(rows, expected, strict=True):
        assert not stuck or joint not in oracle.winning
    enforcer = ConstraintEnforcer(_q(3, torch.Generator().manual_seed(seed)), cs,
                                  spec=Categorical(3))
    chosen = enforcer(td.clone().set("obs", torch.zeros(len(rows), 1)))
    assert chosen["action_mask"].tolist() == out[MASK].tolist()
    for (joint, labels), action, (_, stuck) in zip(rows, chosen["action"].tolist(), expected,
                                                   strict=True):
        if not stuck:  # the promise: never into a state from which every continuation violates
            assert oracle.step(joint, action, labels) in oracle.winning


def _monitor_step(cs, joint, nxt):
    """The joint state the monitors store after a step, and whether it violated (and ended)."""
    hits = [q in c.dfa.accepting for c, q in zip(cs, nxt, strict=True)]
    if any(h and c.reset == "full" for c, h in zip(cs, hits, strict=True)):
        return tuple(c.start for c in cs), any(hits)  # the episode ends; the env resets
    stored = tuple(c.start if h and c.reset == "partial" else q
                   for c, h, q in zip(cs, hits, nxt, strict=True))
    return stored, any(hits)


@pytest.mark.parametrize("seed", range(30))
def test_walks_with_forced_violations_never_enter_a_joint_dead_end(seed):
    # 16 monitors in plain Python; each step, with probability 0.3 a random action is forced
    # (exploration, another policy), otherwise the enforcer's. From every joint state the
    # monitors reach, the enforcer's action keeps the product in the winning set unless none
    # was allowed, which happens only in losing joint states.
    cs = _random_set(seed)
    labelled = any(c.is_state_conditioned for c in cs)
    labelings = LABELINGS if labelled else [{}]
    oracle = BruteForceGame(cs, labelings)
    rng = random.Random(seed)
    gen = torch.Generator().manual_seed(seed)
    enforcer = ConstraintEnforcer(_q(3, gen), cs, spec=Categorical(3))
    mask = ConstraintMask(cs)
    batch = 16
    joints = [tuple(c.start for c in cs)] * batch
    visited, violations, enforced = set(), 0, 0
    for _ in range(40):
        labels = [rng.choice(labelings) for _ in range(batch)]
        td = TensorDict({c.state_key: torch.tensor([j[i] for j in joints])
                         for i, c in enumerate(cs)}, [batch])
        _label_td(td, labels, ["p", "q"] if labelled else [])
        out = enforcer(td.clone().set("obs", torch.zeros(batch, 1)))
        masked = mask(td.clone())
        assert masked[MASK].tolist() == out["action_mask"].tolist()
        new = []
        for b in range(batch):
            joint, stuck = joints[b], bool(out["enforcer_no_allowed"][b])
            visited.add(joint)
            assert stuck == (not any(oracle.allowed(joint, labels[b]))), (joint, labels[b])
            if joint in oracle.winning:
                assert not stuck
            if rng.random() < 0.3:
                action = rng.randrange(3)
            else:
                action = int(out["action"][b])
                enforced += 1
                nxt = oracle.step(joint, action, labels[b])
                if not stuck:
                    assert nxt in oracle.winning, (joint, action, labels[b])
            stored, violated = _monitor_step(cs, joint, oracle.step(joint, action, labels[b]))
            violations += violated
            new.append(stored)
        joints = new
    assert enforced > 300 and violations > 0  # forced actions did violate


def _monitor_reachable(cs, oracle):
    """Every joint state the monitors can store, under any actions (violations included)."""
    start = tuple(c.start for c in cs)
    seen, stack = {start}, [start]
    while stack:
        joint = stack.pop()
        for labels in oracle.labelings:
            for a in range(oracle.num_actions):
                stored, _ = _monitor_step(cs, joint, oracle.step(joint, a, labels))
                if stored not in seen:
                    seen.add(stored)
                    stack.append(stored)
    return seen


def _clean_reachable(cs, oracle):
    """The joint states reachable from the start without a violation."""
    start = tuple(c.start for c in cs)
    seen, stack = {start}, [start]
    while stack:
        joint = stack.pop()
        for a in range(oracle.num_actions):
            nxt = oracle.step(joint, a, {})
            if not any(oracle.violating(nxt)) and nxt not in seen:
                seen.add(nxt)
                stack.append(nxt)
    return seen


def test_random_sets_hold_monitor_states_the_old_carve_out_got_wrong():
    # The old rule: the product game on the joint states reachable without a violation, the
    # AND of the per-constraint lookahead rows elsewhere. The random action-only sets above
    # have joint states the monitors do reach (through violations, in their reset modes) where
    # that rule differs from the game: the checks above can fail.
    differ = 0
    for seed in range(30):
        cs = _random_set(seed)
        if any(c.is_state_conditioned for c in cs):
            continue
        oracle = BruteForceGame(cs)
        clean = _clean_reachable(cs, oracle)
        for joint in _monitor_reachable(cs, oracle) - clean:
            per_constraint = [all(col) for col in zip(*[
                c.allowed_table(lookahead=True, fallback=False)[q].tolist()
                for c, q in zip(cs, joint, strict=True)], strict=True)]
            differ += per_constraint != oracle.allowed(joint, {})
    assert differ > 0


def test_the_state_limit_is_stated_and_per_constraint_remains():
    # 8 DFAs of 6 states: 6**8 > MAX_PRODUCT_STATES joint states; refused with the fix named.
    from torchrl_fl.automata import AutomataError

    cs = [Constraint.from_regex(f"c{i}", ".* n{5}", SYMBOLS) for i in range(8)]
    with pytest.raises(AutomataError, match="joint states: expected at most"):
        ConstraintEnforcer(_q(3), cs, spec=Categorical(3))
    enforcer = ConstraintEnforcer(_q(3), cs, spec=Categorical(3), lookahead="per-constraint")
    td = TensorDict({c.state_key: torch.tensor([4]) for c in cs}, [1])
    assert enforcer(td.set("obs", torch.zeros(1, 1)))["action_mask"].tolist() == [
        [False, True, True]]
