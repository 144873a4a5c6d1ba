"""ConstraintCore against a plain-Python replay of the DFAs and a brute-force lookahead."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from tests.gym._replay import Replay
from torchrl_fl import Constraint, ConstraintEnforcer, TorchrlFLError
from torchrl_fl.automata import Propositions
from torchrl_fl.gym._core import ConstraintCore

LRN = ["l", "r", "n"]
PROPS = Propositions(["p", "q"], exclusive=[("p", "q")])


def lrn_constraints(modes):
    patterns = [".* l l", ".* (l r){2}", ".* n n n"]
    return [Constraint.from_regex(f"c{i}", p, LRN, penalty=-float(i + 1), reset=m)
            for i, (p, m) in enumerate(zip(patterns, modes, strict=False))]


@pytest.mark.parametrize("modes", [("partial", "none", "full"), ("none", "none", "partial"),
                                   ("full", "partial", "none")])
def test_steps_match_the_plain_replay(modes):
    rng = np.random.default_rng(0)
    constraints = lrn_constraints(modes)
    batch = 5
    core = ConstraintCore(constraints, 3, batch_size=batch)
    replays = [Replay(constraints) for _ in range(batch)]
    saw = set()
    for _ in range(400):
        actions = rng.integers(0, 3, batch)
        result = core.step(actions)
        for b, replay in enumerate(replays):
            violations, penalty, terminate = replay.step(actions[b])
            assert result.violation[b].tolist() == violations
            assert result.cost[b] == sum(violations)
            assert result.penalty[b] == pytest.approx(penalty)
            assert bool(result.terminate[b]) == terminate
            assert core.states[b].tolist() == replay.states
            assert core.counts[b].tolist() == replay.counts
            saw.update(i for i, v in enumerate(violations) if v)
        done = result.terminate | (rng.random(batch) < 0.05)
        if done.any():
            core.reset(done)
            for b in np.flatnonzero(done):
                replays[b].reset()
    assert saw == {0, 1, 2}  # every constraint was violated at least once


@pytest.mark.parametrize("modes", [("partial", "none", "full"), ("none", "full", "partial")])
def test_restart_rows_ignore_their_action_and_start_over(modes):
    # step(restart=rows): a vector env's reset step, against the replay reset at once.
    rng = np.random.default_rng(1)
    constraints = lrn_constraints(modes)
    batch = 6
    core = ConstraintCore(constraints, 3, batch_size=batch)
    replays = [Replay(constraints) for _ in range(batch)]
    restarted = 0
    for _ in range(300):
        actions = rng.integers(0, 3, batch)
        restart = rng.random(batch) < 0.2
        result = core.step(actions, restart=restart)
        for b, replay in enumerate(replays):
            if restart[b]:
                replay.reset()
                violations, penalty, terminate = [False] * len(constraints), 0.0, False
                restarted += 1
            else:
                violations, penalty, terminate = replay.step(actions[b])
            assert result.violation[b].tolist() == violations
            assert result.cost[b] == sum(violations)
            assert result.penalty[b] == pytest.approx(penalty)
            assert bool(result.terminate[b]) == terminate
            assert core.states[b].tolist() == replay.states
            assert core.counts[b].tolist() == replay.counts
        mask, _ = core.mask()
        assert mask.shape == (batch, 3)
    assert restarted > 200
    with pytest.raises(TorchrlFLError, match="rows must be a bool array"):
        core.step(np.zeros(batch, dtype=np.int64), restart=np.zeros(batch, dtype=int))


def test_rows_that_do_not_step_keep_their_state():
    constraints = lrn_constraints(("none", "none"))
    core = ConstraintCore(constraints, 3, batch_size=2)
    core.step(np.array([0, 0]))
    result = core.step(np.array([0, 0]), rows=np.array([True, False]))
    assert result.violation.tolist() == [[True, False], [False, False]]
    assert result.cost.tolist() == [1.0, 0.0] and result.penalty.tolist() == [-1.0, 0.0]
    # "l l": c0 in its accepting state 2, c1 after an l (state 1); row 1 saw one l
    assert core.states.tolist() == [[2, 1], [1, 1]]
    assert core.counts.tolist() == [[1, 0], [0, 0]]


def test_states_are_set_whole_and_checked():
    # Each row is one running index: states are read from it, written as a whole array.
    constraints = lrn_constraints(("none", "none"))
    core = ConstraintCore(constraints, 3, batch_size=2)
    core.states = np.array([[2, 1], [1, 0]])
    assert core.states.tolist() == [[2, 1], [1, 0]]
    assert core.state_columns().tolist() == [[2, 1], [1, 0]]
    replay = Replay(constraints)
    replay.states = [1, 0]
    expected = replay.step(2)[0]  # an n from row 1's states
    assert core.step(np.array([2, 2])).violation[1].tolist() == expected
    assert core.states[1].tolist() == replay.states
    with pytest.raises(ValueError):
        core.states[0, 0] = 0  # a read-only array: no silent write to a copy
    with pytest.raises(TorchrlFLError, match=r"states must be an int array of shape \(2, 2\)"):
        core.states = np.array([[0, 0]])
    with pytest.raises(TorchrlFLError, match=r"in \[0, num_states\[c\]\)"):
        core.states = np.array([[0, 0], [0, 99]])


def _dfs_safe(constraints, states, depth):
    """Some continuation of ``depth`` actions avoids every violation (plain recursion)."""
    if depth == 0:
        return True
    for action in range(constraints[0].num_actions):
        nxt = [c.dfa.step(q, c.alphabet.symbol_of(action)) for c, q in zip(constraints, states,
                                                                           strict=True)]
        if any(q in c.dfa.accepting for c, q in zip(constraints, nxt, strict=True)):
            continue
        if _dfs_safe(constraints, nxt, depth - 1):
            return True
    return False


def brute_force_mask(constraints, states, lookahead):
    """Allowed actions: no violation now and (lookahead) a safe continuation of |Q| steps."""
    depth = int(np.prod([c.num_states for c in constraints])) if lookahead else 0
    allowed = []
    for action in range(constraints[0].num_actions):
        nxt = [c.dfa.step(q, c.alphabet.symbol_of(action)) for c, q in zip(constraints, states,
                                                                           strict=True)]
        ok = not any(q in c.dfa.accepting for c, q in zip(constraints, nxt, strict=True))
        allowed.append(ok and _dfs_safe(constraints, nxt, depth))
    return allowed


@pytest.mark.parametrize("lookahead", [True, False])
def test_mask_matches_a_brute_force_on_every_joint_state(lookahead):
    # After an l, ".* l .* r" forbids r forever and ".* l l" forbids the next l: each
    # alone has a way on, together l is a dead end the AND of their tables does not see.
    constraints = [Constraint.from_regex("lr", ".* l .* r", ["l", "r"], reset="none"),
                   Constraint.from_regex("ll", ".* l l", ["l", "r"], reset="none")]
    sizes = [c.num_states for c in constraints]
    joint = list(itertools.product(*[range(q) for q in sizes]))
    core = ConstraintCore(constraints, 2, lookahead=lookahead, batch_size=len(joint))
    core.states = np.array(joint)
    mask, fallback = core.mask()
    differs = 0
    for b, states in enumerate(joint):
        expected = brute_force_mask(constraints, list(states), lookahead)
        if any(expected):
            assert mask[b].tolist() == expected, states
            assert not fallback[b]
        else:
            assert fallback[b]
            assert mask[b].any()
        per_constraint = np.logical_and.reduce(
            [c.allowed_table(lookahead, fallback=False)[q].numpy()
             for c, q in zip(constraints, states, strict=True)])
        differs += per_constraint.tolist() != expected
    if lookahead:
        assert differs > 0  # the product sees dead ends the AND of the tables misses


def test_mask_never_all_false_and_joint_rule():
    # every action violates one of them: l (severity 5) or r and n (severity 1)
    constraints = [Constraint.from_regex("no-l", ".* l", LRN, penalty=-5.0),
                   Constraint.from_regex("no-rn", ".* (r | n)", LRN, penalty=-1.0)]
    core = ConstraintCore(constraints, 3)
    mask, fallback = core.mask()
    assert mask.tolist() == [[False, True, True]] and fallback.tolist() == [True]
    rng = np.random.default_rng(1)
    for modes in itertools.product(("full", "partial", "none"), repeat=3):
        core = ConstraintCore(lrn_constraints(modes), 3, batch_size=8)
        for _ in range(100):
            mask, _ = core.mask()
            assert mask.any(1).all()
            assert mask.dtype == np.bool_
            core.step(rng.integers(0, 3, 8))


def _enforcer(constraints):
    q = TensorDictModule(lambda x: x, ["q"], ["action_value"])
    return ConstraintEnforcer(q, constraints)


def test_state_conditioned_matches_the_replay_and_the_enforcer():
    blind = Constraint.from_regex("blind", ".* f<!p>", ["n", "f", "m"], propositions=PROPS,
                                  penalty=-2.0, reset="partial")
    qq = Constraint.from_regex("qq", ".* m<q> m<q>", ["n", "f", "m"], propositions=PROPS,
                               reset="none")
    plain = Constraint.from_regex("ff", ".* f f", ["n", "f", "m"], reset="none")
    constraints = [blind, qq, plain]
    batch = 6
    draws = [{"p": False, "q": False}, {"p": True, "q": False}, {"p": False, "q": True}]

    def labeling(observations):
        return {"p": observations == 1, "q": observations == 2}

    core = ConstraintCore(constraints, 3, labeling=labeling, batch_size=batch)
    assert core.propositions == ("p", "q")
    enforcer = _enforcer(constraints)
    rng = np.random.default_rng(2)
    observations = rng.integers(0, 3, batch)
    core.reset(minterm=core.labels_of(observations))
    replays = [Replay(constraints) for _ in range(batch)]
    for _ in range(300):
        mask, fallback = core.mask()
        expected, stuck = enforcer.allowed(torch.from_numpy(core.states),
                                           minterm=torch.from_numpy(core.minterm))
        assert mask.tolist() == expected.tolist() and fallback.tolist() == stuck.tolist()
        actions = rng.integers(0, 3, batch)
        following = rng.integers(0, 3, batch)
        result = core.step(actions, next_minterm=core.labels_of(following))
        for b, replay in enumerate(replays):
            violations, penalty, _ = replay.step(actions[b], draws[observations[b]])
            assert result.violation[b].tolist() == violations
            assert result.penalty[b] == pytest.approx(penalty)
            assert core.states[b].tolist() == replay.states
        observations = following


def test_single_env_labeling_and_its_errors():
    c = Constraint.from_regex("blind", ".* f<!p>", ["n", "f"], propositions=PROPS)
    core = ConstraintCore(c, 2, labeling=lambda obs: {"p": bool(obs > 0), "q": False})
    assert core.labels_of(1.0).tolist() == [1]  # minterm (p,) = (True,)
    for labeling, match in [
        (lambda obs: {"q": False}, "missing: \\['p'\\]"),
        (lambda obs: {"p": True, "zz": False}, "unknown: \\['zz'\\]"),
        (lambda obs: {"p": 1}, "expected a bool"),
        (lambda obs: [True], "expected a mapping"),
    ]:
        core = ConstraintCore(c, 2, labeling=labeling)
        with pytest.raises(TorchrlFLError, match=match):
            core.labels_of(0)
    both = Constraint.from_regex("pq", ".* f<p & q>", ["n", "f"], propositions=PROPS)
    core = ConstraintCore(both, 2, labeling=lambda obs: {"p": True, "q": True})
    with pytest.raises(TorchrlFLError, match="rule out"):
        core.labels_of(0)
    batched = ConstraintCore(c, 2, labeling=lambda obs: {"p": obs, "q": obs}, batch_size=2)
    with pytest.raises(TorchrlFLError, match="numpy bool array of shape \\(2,\\)"):
        batched.labels_of(np.array([1, 0]))


def test_bad_input_is_refused_before_any_step():
    c = Constraint.from_regex("c", ".* l l", ["l", "r"])
    with pytest.raises(TorchrlFLError, match="has 2 actions; expected 3"):
        ConstraintCore(c, 3)
    with pytest.raises(TorchrlFLError, match="state-conditioned; expected labeling="):
        ConstraintCore(Constraint.from_regex("b", ".* f<!p>", ["n", "f"], propositions=PROPS), 2)
    with pytest.raises(TorchrlFLError, match="every constraint is action-only"):
        ConstraintCore(c, 2, labeling=lambda obs: {})
    with pytest.raises(TorchrlFLError, match="distinct"):
        ConstraintCore([c, c], 2)
    core = ConstraintCore(c, 2, batch_size=2)
    for actions, match in [(np.array([0, 2]), "action 2 is out of range"),
                           (np.array([0.0, 1.0]), "must be integers"),
                           (np.array([0]), "one per env"),
                           (np.array([-1, 0]), "action -1 is out of range")]:
        with pytest.raises(TorchrlFLError, match=match):
            core.step(actions)
    assert core.states.tolist() == [[0], [0]]


def test_step_one_is_step_for_one_row():
    constraints = [*lrn_constraints(("partial", "none", "full"))[:2],
                   Constraint.from_regex("blind", ".* n<!p>", LRN, propositions=PROPS,
                                         penalty=-3.0, reset="partial")]
    labeling = lambda obs: {"p": bool(obs == 1), "q": bool(obs == 2)}  # noqa: E731
    one = ConstraintCore(constraints, 3, labeling=labeling)
    batched = ConstraintCore(constraints, 3, labeling=labeling)
    rng = np.random.default_rng(3)
    for _ in range(500):
        action, observation = int(rng.integers(0, 3)), int(rng.integers(0, 3))
        minterm = one.labels_of(observation)
        violations, cost, penalty, terminate = one.step_one(action, int(minterm[0]))
        result = batched.step(np.array([action]), next_minterm=minterm)
        assert violations == result.violation[0].tolist()
        assert (cost, penalty, terminate) == (result.cost[0], result.penalty[0],
                                              result.terminate[0])
        assert one.states.tolist() == batched.states.tolist()
        assert one.counts.tolist() == batched.counts.tolist()
        mask, fallback = one.mask_one()
        expected, stuck = batched.mask()
        assert mask.tolist() == expected[0].tolist() and fallback == stuck[0]
    with pytest.raises(TorchrlFLError, match="action 3 is not an action index"):
        one.step_one(3)
    with pytest.raises(TorchrlFLError, match="use step"):
        ConstraintCore(constraints[:2], 3, batch_size=2).step_one(0)
