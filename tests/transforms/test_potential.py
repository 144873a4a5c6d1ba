"""PotentialShaping: telescoping on random trajectories and potentials, episode ends, potentials."""

from __future__ import annotations

import itertools
import random

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, GymEnv, SerialEnv, StepCounter, TransformedEnv

from torchrl_fl import Constraint, ConstraintError, ConstraintMonitor, ConstraintSet
from torchrl_fl.automata import PropositionError, Propositions
from torchrl_fl.transforms import PotentialShaping

REGEXES = [".* l l", ".* (l r){2}", ".* (l l l | r r r)", "(l | r)* l r r"]


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny tensors: one torch thread."""


def _env(constraints, shaping, seed, max_steps):
    def make():
        base = GymEnv("CartPole-v1", categorical_action_encoding=True)
        return TransformedEnv(base, ConstraintSet(constraints))
    env = SerialEnv(3, make)
    transforms = [StepCounter(max_steps=max_steps)]
    if shaping is not None:
        transforms.append(shaping)
    env = TransformedEnv(env, Compose(*transforms))
    env.set_seed(seed)
    return env


def _play(env, actions):
    """Steps env with the given actions [T, 3], resetting finished envs; returns the steps."""
    td = env.reset()
    steps = []
    for a in actions:
        td["action"] = a
        step, td = env.step_and_maybe_reset(td)
        steps.append(step)
    return torch.stack(steps, -1)  # [3, T]


@pytest.mark.parametrize("trial", range(3))
def test_shaped_return_differs_by_the_telescoping_term_only(trial):
    rng = random.Random(trial)
    constraints = [Constraint.from_regex(f"c{i}", rx, ["l", "r"],
                                         reset=rng.choice(["partial", "none", "full"]))
                   for i, rx in enumerate(rng.sample(REGEXES, rng.randint(1, 2)))]
    gamma = rng.uniform(0.5, 1.0)
    tables = [[rng.uniform(-5, 5) for _ in range(c.num_states)] for c in constraints]
    shaping = PotentialShaping(constraints, tables, gamma=gamma)
    max_steps, T = rng.randint(5, 30), 150
    actions = torch.randint(0, 2, (T, 3), generator=torch.Generator().manual_seed(trial))
    plain = _play(_env(constraints, None, trial, max_steps), actions)
    shaped = _play(_env(constraints, shaping, trial, max_steps), actions)

    def phi(states):
        return sum(tables[i][int(s)] for i, s in enumerate(states))

    assert torch.equal(plain["next", "done"], shaped["next", "done"])  # same trajectories
    episodes = terminal = 0
    for env_i in range(3):
        start = 0
        for t in range(T):
            if not bool(shaped["next", "done"][env_i, t]):
                continue
            first = shaped[env_i, start]
            last = shaped[env_i, t]
            diff = sum(gamma ** k * float(shaped["next", "reward"][env_i, start + k]
                                          - plain["next", "reward"][env_i, start + k])
                       for k in range(t - start + 1))
            q0 = [first[c.state_key] for c in constraints]
            qT = [last["next", c.state_key] for c in constraints]
            live = not bool(last["next", "terminated"])
            expected = gamma ** (t - start + 1) * phi(qT) * live - phi(q0)
            assert diff == pytest.approx(expected, abs=1e-3)
            episodes += 1
            terminal += not live
            start = t + 1
    assert episodes >= 6 and terminal >= 1  # truncations and terminations both tested


def test_distance_potential_is_the_discounted_quickest_violation():
    c = Constraint.from_regex("no-lrr", ".* l r r", ["l", "r", "n"])
    shaping = PotentialShaping(c, "distance", scale=-10.0, gamma_h=0.5)
    # by hand: from the start "lrr" (3), after l "rr" (2), after lr "r" (1)
    for word, d in (([], 3), (["l"], 2), (["l", "r"], 1), (["l", "r", "r"], 3)):
        assert shaping.potential_table(0)[c.dfa.run(word)].item() == pytest.approx(-10 * 0.5 ** d)
    never = Constraint.from_regex("never", "l l (r r)", ["l", "r"])  # only at the very start
    table = PotentialShaping(never, "distance").potential_table(0)
    assert (table == 0).sum() >= 1  # states that can never violate have potential 0


def test_learned_potential_estimates_discounted_steps_to_violation():
    # Uniform random l/r under "no-ll" (partial reset, no termination): from the start state,
    # h0 = 0.5 g h1 + 0.5 g h0 and from "after l", h1 = 0.5 g + 0.5 g h0.
    g = 0.8
    c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"], reset="partial")
    shaping = PotentialShaping(c, "learned", scale=1.0, gamma_h=g, lr=0.02)
    table, violation = c.transition_table, c.violation_table
    gen = torch.Generator().manual_seed(0)
    state = torch.zeros(64, dtype=torch.long)
    for _ in range(1500):
        action = torch.randint(0, 2, (64,), generator=gen)
        viol = violation[state, action]
        nxt = torch.where(viol, c.start, table[state, action])
        td = TensorDict({c.state_key: state}, [64])
        next_td = TensorDict({c.state_key: nxt, c.violation_key: viol.unsqueeze(-1),
                              "reward": torch.zeros(64, 1),
                              "terminated": torch.zeros(64, 1, dtype=torch.bool)}, [64])
        shaping._step(td, next_td)
        state = nxt
    h1 = 0.5 * g / (1 - 0.25 * g * g / (1 - 0.5 * g))
    h0 = 0.5 * g * h1 / (1 - 0.5 * g)
    learned = shaping.potential_table(0)
    after_l = c.dfa.run(["l"])
    assert learned[c.start].item() == pytest.approx(h0, abs=0.03)
    assert learned[after_l].item() == pytest.approx(h1, abs=0.03)
    frozen = shaping.freeze().potential_table(0)
    shaping._step(td, next_td)
    assert torch.equal(shaping.potential_table(0), frozen)


def test_bad_input_is_refused():
    c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
    with pytest.raises(ConstraintError, match="potential='far' is not one of"):
        PotentialShaping(c, "far")
    with pytest.raises(ConstraintError, match="has 2 values; expected 3"):
        PotentialShaping(c, [[0.0, 1.0]])
    with pytest.raises(ConstraintError, match="gamma=1.5"):
        PotentialShaping(c, gamma=1.5)
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
                         Compose(PotentialShaping(c), ConstraintMonitor(c)))  # wrong order
    with pytest.raises(ConstraintError, match="put the ConstraintMonitor of 'no-ll' before"):
        env.rollout(2)


def _quickest_violation(c, labelings):
    """Brute force: per state, the fewest (action, labels) steps into a violation (None: never)."""
    ldfa = c.dfa
    out = []
    for q in range(c.num_states):
        frontier, seen, depth, found = {q}, set(), 0, None
        while frontier and found is None:
            depth += 1
            nxt = set()
            for state in frontier:
                for symbol in ldfa.actions:
                    for labels in labelings:
                        try:
                            t = ldfa.trace([(symbol, labels)], state=state)[-1]
                        except PropositionError:  # ruled out by the declarations
                            continue
                        if t in ldfa.accepting:
                            found = depth
                        nxt.add(t)
            seen |= frontier
            frontier = nxt - seen
        out.append(found)
    return out


@pytest.mark.parametrize("pattern, props", [
    (".* f<!alien>", Propositions(["alien"])),
    (".* f<x> f", Propositions(["x"])),
    (".* n<x> n<!x> f", Propositions(["x", "y"])),
    (".* (l r){2} & .* <!y>{4}", Propositions(["x", "y"])),
    (".* l<x & y>", Propositions(["x", "y"], exclusive=[["x", "y"]])),  # x & y never holds
    ("f<x> .{3}", Propositions(["x"])),  # only at the start of the word
])
def test_distance_potential_of_a_state_conditioned_constraint_uses_the_worst_labels(
        pattern, props):
    c = Constraint.from_regex("c", pattern, ["n", "f", "l", "r"], propositions=props)
    assert c.is_state_conditioned
    names = props.names
    labelings = [{n for n, v in zip(names, bits, strict=True) if v}
                 for bits in itertools.product([False, True], repeat=len(names))]
    expected = _quickest_violation(c, labelings)
    table = PotentialShaping(c, "distance", scale=-4.0, gamma_h=0.7).potential_table(0)
    assert table.tolist() == pytest.approx(
        [0.0 if d is None else -4.0 * 0.7 ** d for d in expected])
    if "exclusive" in repr(props):
        assert all(d is None for d in expected)


def test_distance_potential_shapes_a_labelled_rollout_by_its_table():
    # CartPole with x = "leaning right": ".* r<x> r" (push right twice while leaning right).
    # Each step's shaping is gamma * Phi(q') - Phi(q) with the brute-force distance table.
    from torchrl_fl.transforms import Labeler

    props = Propositions(["x"])
    c = Constraint.from_regex("c", ".* r<x> r", ["l", "r"], propositions=props, reset="none")
    expected = [0.0 if d is None else -2.0 * 0.5 ** d
                for d in _quickest_violation(c, [set(), {"x"}])]
    shaping = PotentialShaping(c, "distance", gamma=0.9, scale=-2.0, gamma_h=0.5,
                               shaping_key="shaping")
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
                         Compose(Labeler(props, lambda obs: obs[..., 2:3] > 0),
                                 ConstraintMonitor(c), shaping))
    env.set_seed(0)
    td = env.rollout(40, break_when_any_done=False)
    for t in range(td.shape[0]):
        q, q_next = int(td[t][c.state_key]), int(td[t]["next", c.state_key])
        live = not bool(td[t]["next", "terminated"])
        term = 0.9 * expected[q_next] * live - expected[q]
        assert float(td[t]["next", "shaping"]) == pytest.approx(term, abs=1e-5)
    assert len({int(s) for s in td[c.state_key]}) > 1  # the rollout moved the DFA
