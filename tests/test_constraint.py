from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

from torchrl_fl import Constraint, ConstraintError
from torchrl_fl.automata import ActionAlphabet, AlphabetError
from torchrl_fl.automata.dfa import DFA
from torchrl_fl.constraint import no_allowed_rule

# ".* l l" over (l, r): 0 --l--> 1 --l--> 2 (accepting); r goes back to 0.
LL = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]], start=0, accepting=[2])


def test_tables_match_the_dfa():
    c = Constraint("no-ll", LL, ["l", "r"])
    assert c.transition_table.dtype == torch.int64
    assert c.transition_table.tolist() == [[1, 0], [2, 0], [2, 0]]
    assert c.violation_table.tolist() == [[False, False], [True, False], [True, False]]
    assert c.accepting_mask.tolist() == [False, False, True]
    assert c.penalty_table.tolist() == [0.0, 0.0, 0.0]
    assert (c.num_states, c.num_actions, c.start, c.reset) == (3, 2, 0, "partial")
    # one-step and lookahead agree here (no dead ends): "l" is forbidden after an "l"
    assert c.mask_table.tolist() == [[True, True], [False, True], [False, True]]
    assert torch.equal(c.allowed_table(lookahead=False), c.mask_table)


def test_actions_sharing_a_symbol_share_columns():
    alphabet = ActionAlphabet(["n", "l", "r", "l"])  # action 3 is another "l"
    dfa = DFA(symbols=["n", "l", "r"], transitions=[[0, 1, 0], [0, 2, 0], [0, 2, 0]],
              start=0, accepting=[2])
    c = Constraint("no-ll", dfa, alphabet)
    assert c.transition_table[:, 3].tolist() == c.transition_table[:, 1].tolist() == [1, 2, 2]
    assert c.mask_table[1].tolist() == [True, False, True, False]


def test_penalty_float_and_severity_mapping():
    c = Constraint("no-ll", LL, ["l", "r"], penalty=-10)
    assert c.penalty_table.tolist() == [0.0, 0.0, -10.0]
    two = DFA(symbols=["l", "r"], transitions=[[1, 2], [1, 2], [1, 2]], start=0,
              accepting=[1, 2])
    c = Constraint("any", two, ["l", "r"], penalty={2: -5.0})
    assert c.penalty_table.tolist() == [0.0, 0.0, -5.0]
    assert c.penalty == {2: -5.0}


@pytest.mark.parametrize(
    "penalty, match",
    [({0: -1.0}, "not an accepting state"), (float("nan"), "finite"), ("big", "real number"),
     ({2: float("inf")}, "finite")],
)
def test_bad_penalty(penalty, match):
    with pytest.raises(ConstraintError, match=match):
        Constraint("no-ll", LL, ["l", "r"], penalty=penalty)


def test_bad_arguments():
    with pytest.raises(ConstraintError, match="reset must be one of"):
        Constraint("no-ll", LL, ["l", "r"], reset="sometimes")
    with pytest.raises(ConstraintError, match="non-empty string"):
        Constraint("", LL, ["l", "r"])
    with pytest.raises(ConstraintError, match="DFA"):
        Constraint("no-ll", "l l", ["l", "r"])
    with pytest.raises(AlphabetError, match="x"):
        Constraint("no-ll", LL, ["l", "x"])
    assert isinstance(ConstraintError("x"), ValueError)


def test_mask_fallback_one_step_then_all_actions():
    # from 0 every action leads to 1, a dead end (every action from 1 violates)
    dfa = DFA(symbols=["a", "b"], transitions=[[1, 1], [2, 2], [2, 2]], start=0, accepting=[2])
    c = Constraint("doomed", dfa, ["a", "b"])
    assert c.mask_fallback.tolist() == [1, 2, 2]
    assert c.mask_table.tolist() == [[True, True]] * 3
    assert bool(c.mask_table.any(-1).all())


def test_lookahead_masks_dead_ends():
    # ".* a b" style trap: after "a", "b" violates; "a a" is a dead end here by construction
    dfa = DFA(symbols=["a", "b"], transitions=[[1, 0], [2, 3], [3, 3], [3, 3]], start=0,
              accepting=[3])
    c = Constraint("trap", dfa, ["a", "b"])
    assert c.allowed_table(lookahead=False)[1].tolist() == [True, False]
    assert c.mask_table[0].tolist() == [False, True]  # "a" leads to 1, from which all words die
    assert c.mask_fallback.tolist() == [0, 1, 2, 2]


def test_to_device_returns_a_copy():
    c = Constraint("no-ll", LL, ["l", "r"], penalty=-1.0)
    m = c.to("meta")
    assert m is not c and m.device.type == "meta" and m.transition_table.device.type == "meta"
    assert c.device.type == "cpu"
    assert m.name == c.name and m.dfa is c.dfa


def test_pickle_round_trip():
    c = Constraint("no-ll", LL, ["l", "r"], penalty={2: -3.0}, reset="none")
    d = pickle.loads(pickle.dumps(c))
    for name in ("transition_table", "violation_table", "mask_table", "penalty_table"):
        assert torch.equal(getattr(d, name), getattr(c, name))
    assert (d.name, d.reset, d.penalty, d.dfa) == (c.name, c.reset, c.penalty, c.dfa)


def test_keys():
    c = Constraint("no-ll", LL, ["l", "r"])
    assert c.state_key == ("constraints", "no-ll", "state")
    assert c.violation_key == ("constraints", "no-ll", "violation")
    assert c.count_key == ("constraints", "no-ll", "episode_violations")


def test_from_regex_builds_the_minimal_dfa():
    c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"], penalty=-2.0, reset="full")
    assert c.transition_table.tolist() == LL.transitions.tolist()
    assert (c.reset, c.penalty) == ("full", -2.0)
    assert c.alphabet == ActionAlphabet(["l", "r"])


def test_from_preset_reads_the_env_alphabet():
    c = Constraint.from_preset("no-1d-dithering", env="ALE/Breakout-v5", penalty=-1000)
    assert c.alphabet.action_symbols == ("n", "f", "r", "l")
    assert c.name == "no-1d-dithering"
    word = [3, 2, 3, 2]  # LEFT RIGHT LEFT RIGHT
    state = c.start
    for a in word:
        state = int(c.transition_table[state, a])
    assert bool(c.accepting_mask[state])
    assert c.penalty_table[state].item() == -1000.0
    m = Constraint.from_preset("no-1d-overactuating", env="MinAtar/Breakout-v1", name="over")
    assert m.alphabet.action_symbols == ("n", "l", "r") and m.name == "over"


def test_from_preset_accepts_a_torchrl_env_and_an_alphabet():
    from torchrl.envs import GymEnv

    c = Constraint.from_preset("no-1d-dithering", env=GymEnv("ALE/Breakout-v5", obs_type="ram"))
    assert c.num_actions == 4
    d = Constraint.from_preset("no-1d-dithering", alphabet=["n", "f", "r", "l"])
    assert np.array_equal(c.transition_table.numpy(), d.transition_table.numpy())
    with pytest.raises(ConstraintError, match="env="):
        Constraint.from_preset("no-1d-dithering")
    with pytest.raises(ValueError, match="no-1d-dithering"):
        Constraint.from_preset("no-such-preset", alphabet=["n", "f", "r", "l"])



def test_from_preset_reads_a_torchrl_env_through_its_public_attributes():
    import gymnasium
    import minatar.gym
    from torchrl.envs import GymEnv, GymWrapper, StepCounter, TransformedEnv

    if "MinAtar/Breakout-v1" not in gymnasium.registry:
        minatar.gym.register_envs()
    envs = {
        "GymEnv": GymEnv("MinAtar/Breakout-v1"),
        "TransformedEnv": TransformedEnv(GymEnv("MinAtar/Breakout-v1"), StepCounter()),
        "GymWrapper": GymWrapper(gymnasium.make("MinAtar/Breakout-v1")),
    }
    for kind, env in envs.items():
        c = Constraint.from_preset("no-1d-dithering", env=env)
        assert c.alphabet.action_symbols == ("n", "l", "r"), kind
    # the env's own action set, not the one its id makes by default
    full = GymEnv("ALE/Breakout-v5", obs_type="ram", full_action_space=True)
    c = Constraint.from_preset("no-1d-dithering", env=full)
    assert c.num_actions == 18 == full.action_spec.space.n
    assert c.alphabet.action_symbols[:5] == ("n", "f", "u", "r", "l")
    with pytest.raises(ValueError, match="action meanings"):  # CartPole has none to read
        Constraint.from_preset("no-1d-dithering", env=GymEnv("CartPole-v1"))

def test_severity_table_is_the_abs_penalty_of_the_state_entered_where_the_step_violates():
    dfa = DFA(symbols=["a", "b"], transitions=[[1, 2], [1, 2], [1, 2]], start=0,
              accepting=[1, 2])  # every step violates: a enters 1, b enters 2
    c = Constraint("sev", dfa, ["a", "b", "b"], penalty={1: -2.0, 2: 7.5})
    for q in range(3):
        for action in range(3):
            nxt = dfa.step(q, c.alphabet.symbol_of(action))
            want = abs(c.penalty.get(nxt, 0.0)) if nxt in dfa.accepting else 0.0
            assert c.severity_table[q, action].item() == want
    quiet = Constraint.from_regex("ll", ".* l l", ["l", "r"], penalty=-3.0)
    assert quiet.severity_table.tolist() == [[0.0, 0.0], [3.0, 0.0], [3.0, 0.0]]  # ll, then l


def test_from_regex_passes_its_state_limit_to_the_compiler():
    from torchrl_fl.automata import StateLimitError

    with pytest.raises(StateLimitError) as info:
        Constraint.from_regex("late-l", ".* l . . . . . .", ["l", "r"], max_states=50)
    assert (info.value.limit, info.value.states) == (50, 51)
    c = Constraint.from_regex("late-l", ".* l . . . . . .", ["l", "r"], max_states=200)
    assert c.num_states == 2**7  # the last seven actions: an independent count


def _rule_by_hand(count, severity, candidates):
    """The no-allowed rule in plain Python, for one row."""
    pool = [a for a in range(len(count)) if candidates[a] and count[a] != math.inf]
    if not pool:
        return [False] * len(count)
    best = min((count[a], severity[a]) for a in pool)
    return [a in pool and (count[a], severity[a]) == best for a in range(len(count))]


@pytest.mark.parametrize("seed", range(5))
def test_no_allowed_rule_against_plain_python(seed):
    gen = torch.Generator().manual_seed(seed)
    rows, actions = 64, 5
    count = torch.randint(0, 3, (rows, actions), generator=gen)
    severity = torch.randint(0, 3, (rows, actions), generator=gen).float() * 2.5
    candidates = torch.rand(rows, actions, generator=gen) < 0.7
    got = no_allowed_rule(count, severity, candidates)
    as_inf = no_allowed_rule(count.float().masked_fill(~candidates, math.inf), severity)
    everyone = no_allowed_rule(count, severity)
    for i in range(rows):
        c, s, m = count[i].tolist(), severity[i].tolist(), candidates[i].tolist()
        assert got[i].tolist() == _rule_by_hand(c, s, m)
        assert as_inf[i].tolist() == _rule_by_hand(c, s, m)  # inf marks a non-candidate
        assert everyone[i].tolist() == _rule_by_hand(c, s, [True] * actions)
    # ranking by count alone (the enforcer's tabulated ranks)
    alone = no_allowed_rule(count, None, candidates)
    for i in range(rows):
        c, m = count[i].tolist(), candidates[i].tolist()
        assert alone[i].tolist() == _rule_by_hand(c, [0.0] * actions, m)
