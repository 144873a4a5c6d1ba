from __future__ import annotations

import copy
import itertools
import pickle

import networkx as nx
import numpy as np
import pytest

from torchrl_fl.automata.alphabet import ActionAlphabet
from torchrl_fl.automata.dfa import DFA, MAX_PRODUCT_STATES, product_allowed_table
from torchrl_fl.automata.errors import (
    AlphabetError,
    AutomataError,
    StateLimitError,
    UnknownSymbolError,
)


def ends_with_ll() -> DFA:
    """``.* l l`` over (l, r): 0 = start, 1 = one l, 2 = violation."""
    return DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]], start=0, accepting={2})


def dithering_1d() -> DFA:
    """``.* (l r){2}`` over (n, f, l, r), hand-built and minimal (canonical)."""
    # 0: -, 1: l, 2: lr, 3: lrl, 4: lrlr (accept)
    return DFA(
        symbols=["n", "f", "l", "r"],
        transitions=[
            [0, 0, 1, 0],
            [0, 0, 1, 2],
            [0, 0, 3, 0],
            [0, 0, 1, 4],
            [0, 0, 3, 0],
        ],
        start=0,
        accepting={4},
    )


def second_to_last_l() -> DFA:
    """``.* l .``: after an l, every symbol violates (state 1 is a dead end)."""
    return DFA(
        symbols=["l", "r"],
        transitions=[[1, 0], [3, 2], [1, 0], [3, 2]],
        start=0,
        accepting={2, 3},
    )


# ------------------------------------------------------------ construction


def test_fields_and_types():
    dfa = ends_with_ll()
    assert dfa.symbols == ("l", "r")
    assert dfa.transitions.dtype == np.int64
    assert dfa.transitions.tolist() == [[1, 0], [2, 0], [2, 0]]
    assert dfa.start == 0 and isinstance(dfa.start, int)
    assert dfa.accepting == frozenset({2})
    assert dfa.num_states == 3 and dfa.num_symbols == 2


def test_transitions_read_only_and_copied():
    table = np.array([[1, 0], [1, 1]], dtype=np.int32)
    dfa = DFA(symbols=["a", "b"], transitions=table, start=0, accepting={1})
    table[0, 0] = 0
    assert dfa.transitions[0, 0] == 1
    with pytest.raises(ValueError):
        dfa.transitions[0, 0] = 0


def test_frozen_and_keyword_only():
    dfa = ends_with_ll()
    with pytest.raises(AttributeError):
        dfa.start = 1
    with pytest.raises(TypeError):
        DFA(["a"], [[0]], 0, [])  # type: ignore[misc]


def test_accepts_numpy_ints():
    dfa = DFA(symbols=("a",), transitions=[[0]], start=np.int64(0), accepting=[np.int32(0)])
    assert dfa.start == 0 and dfa.accepting == frozenset({0})


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"symbols": []}, AlphabetError, r"Invalid symbols \[\]: expected at least one"),
        ({"symbols": "ab"}, AlphabetError, r"Invalid symbols 'ab': expected a sequence"),
        ({"symbols": ["a", "a"]}, AlphabetError, r"Duplicate symbol 'a' at positions 0 and 1"),
        ({"symbols": ["a", ""]}, AlphabetError, r"Invalid symbol ''"),
        ({"symbols": ["a", "b c"]}, AlphabetError, r"Invalid symbol 'b c'"),
        ({"symbols": ["a", 1]}, AlphabetError, r"Invalid symbol 1"),
        ({"transitions": [[0, 0], [0]]}, AutomataError, r"Invalid transitions .*rectangular"),
        ({"transitions": [0, 0]}, AutomataError, r"Invalid transitions shape \(2,\)"),
        ({"transitions": [[0], [0]]}, AutomataError, r"shape \(2, 1\): expected \[num_states, 2\]"),
        ({"transitions": np.zeros((0, 2), int)}, AutomataError, r"shape \(0, 2\)"),
        ({"transitions": [[0.0, 1.0], [1.0, 1.0]]}, AutomataError, r"dtype float64: expected int"),
        ({"transitions": [[True, True], [True, True]]}, AutomataError, r"dtype bool"),
        ({"transitions": [[0, 1], [2, 1]]}, AutomataError, r"transitions\[1\]\[0\] = 2: expec"),
        ({"transitions": [[0, -1], [1, 1]]}, AutomataError, r"transitions\[0\]\[1\] = -1"),
        ({"start": 2}, AutomataError, r"Invalid start state 2: expected an int in \[0, 2\)"),
        ({"start": -1}, AutomataError, r"Invalid start state -1"),
        ({"start": 0.0}, AutomataError, r"Invalid start state 0.0"),
        ({"start": True}, AutomataError, r"Invalid start state True"),
        ({"accepting": [5]}, AutomataError, r"Invalid accepting state 5: expected an int in"),
        ({"accepting": ["1"]}, AutomataError, r"Invalid accepting state '1'"),
        ({"accepting": 1}, AutomataError, r"Invalid accepting 1: expected an iterable"),
        ({"accepting": "1"}, AutomataError, r"Invalid accepting '1': expected an iterable"),
    ],
)
def test_constructor_errors(kwargs, error, match):
    base = {"symbols": ["a", "b"], "transitions": [[0, 1], [1, 1]], "start": 0, "accepting": [1]}
    base.update(kwargs)
    with pytest.raises(error, match=match):
        DFA(**base)


def test_errors_are_value_errors():
    with pytest.raises(ValueError):
        DFA(symbols=["a"], transitions=[[1]], start=0, accepting=[])


# ---------------------------------------------------------------- running


def test_step_run_trace_accepts():
    dfa = ends_with_ll()
    assert dfa.step(0, "l") == 1
    assert dfa.step(1, "r") == 0
    assert dfa.trace(["l", "l", "r", "l"]) == [1, 2, 0, 1]
    assert dfa.trace([]) == []
    assert dfa.run([]) == 0
    assert dfa.run([], state=2) == 2
    assert dfa.run(["l"], state=1) == 2
    assert dfa.trace(["r"], state=1) == [0]
    assert dfa.accepts(["r", "l", "l"])
    assert not dfa.accepts(["l", "r", "l"])


def test_semantics_dithering_violates_at_last_step():
    dfa = dithering_1d()
    word = ["r", "r", "l", "r", "l", "r"]
    assert [q in dfa.accepting for q in dfa.trace(word)] == [False] * 5 + [True]
    assert not dfa.accepts(["l", "r", "n", "l", "r"])


def test_string_words():
    dfa = dithering_1d()
    assert dfa.trace("l r l r") == dfa.trace(["l", "r", "l", "r"]) == [1, 2, 3, 4]
    assert dfa.trace("lrlr") == [1, 2, 3, 4]
    assert dfa.accepts("n lr lr")
    multi = DFA(symbols=["up-left", "u"], transitions=[[1, 0], [1, 0]], start=0, accepting={1})
    assert multi.trace("u up-left") == [0, 1]


def test_unknown_symbols_and_states():
    dfa = ends_with_ll()
    with pytest.raises(UnknownSymbolError, match=r"Unknown symbol 'x'.*\['l', 'r'\]"):
        dfa.symbol_index("x")
    with pytest.raises(UnknownSymbolError, match=r"'x'"):
        dfa.run(["l", "x"])
    with pytest.raises(UnknownSymbolError, match=r"'lx'"):
        dfa.run("lx")
    with pytest.raises(AutomataError, match=r"Invalid state 3: expected an int in \[0, 3\)"):
        dfa.step(3, "l")
    with pytest.raises(AutomataError, match=r"Invalid state -1"):
        dfa.run(["l"], state=-1)


# -------------------------------------------------------- equality & pickle


def test_structural_equality_and_hash():
    a, b = ends_with_ll(), ends_with_ll()
    assert a == b and hash(a) == hash(b) and a is not b
    c = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]], start=0, accepting={1})
    d = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 1]], start=0, accepting={2})
    e = DFA(symbols=["r", "l"], transitions=[[1, 0], [2, 0], [2, 0]], start=0, accepting={2})
    assert len({a, b, c, d, e}) == 4
    assert a != "dfa"


def test_repr():
    assert repr(ends_with_ll()) == "DFA(num_states=3, symbols=['l', 'r'], start=0, accepting=[2])"


def test_pickle_and_copy():
    dfa = dithering_1d()
    for clone in (pickle.loads(pickle.dumps(dfa)), copy.deepcopy(dfa)):
        assert clone == dfa
        assert not clone.transitions.flags.writeable
        assert clone.safe_states() == dfa.safe_states()


# ----------------------------------------------------------- minimization


def test_minimize_canonical_dfa_is_unchanged():
    dfa = dithering_1d()
    assert dfa.minimize() == dfa
    assert dfa.is_minimal()


def test_minimize_merges_duplicated_states():
    # ".* l l" with the start and "one l" states duplicated: 5 states -> 3.
    dfa = DFA(
        symbols=["l", "r"],
        transitions=[[1, 3], [2, 3], [2, 0], [4, 0], [2, 3]],
        start=0,
        accepting={2},
    )
    m = dfa.minimize()
    assert not dfa.is_minimal()
    assert m.num_states == 3
    assert m == ends_with_ll()


def test_minimize_drops_unreachable():
    dfa = DFA(symbols=["a"], transitions=[[1], [1], [0], [2]], start=0, accepting={1, 3})
    m = dfa.minimize()
    assert m.transitions.tolist() == [[1], [1]]
    assert m.accepting == frozenset({1})


def test_minimize_counter_modulo():
    # a-count mod 6 with accepting {0, 3} is a-count mod 3 == 0.
    dfa = DFA(
        symbols=["a", "b"],
        transitions=[[(i + 1) % 6, i] for i in range(6)],
        start=0,
        accepting={0, 3},
    )
    m = dfa.minimize()
    assert m.num_states == 3
    assert m.transitions.tolist() == [[1, 0], [2, 1], [0, 2]]
    assert m.accepting == frozenset({0})


@pytest.mark.parametrize("accepting", [set(), {0, 1, 2, 3}])
def test_minimize_trivial_languages(accepting):
    dfa = DFA(symbols=["a", "b"], transitions=[[1, 2], [3, 0], [2, 3], [0, 1]], start=0,
              accepting=accepting)  # fmt: skip
    m = dfa.minimize()
    assert m.transitions.tolist() == [[0, 0]]
    assert m.accepting == (frozenset({0}) if accepting else frozenset())


def test_minimize_renumbers_breadth_first_in_symbol_order():
    # ".* l l" with states shuffled and start at 2.
    dfa = DFA(symbols=["l", "r"], transitions=[[0, 2], [0, 2], [1, 2]], start=2, accepting={0})
    m = dfa.minimize()
    assert m.start == 0
    assert m == ends_with_ll()


def test_minimize_is_fast_on_large_dfas():
    rng = np.random.default_rng(0)
    table = rng.integers(0, 4000, size=(4000, 10))
    dfa = DFA(symbols=[f"s{i}" for i in range(10)], transitions=table, start=0,
              accepting=rng.choice(4000, 50, replace=False).tolist())  # fmt: skip
    m = dfa.minimize()
    assert m.num_states <= 4000 and m.minimize() == m


# ---------------------------------------------------------------- algebra


def test_complement():
    dfa = ends_with_ll()
    c = ~dfa
    assert c == dfa.complement()
    assert c.accepts([]) and c.accepts(["l", "r"]) and not c.accepts(["l", "l"])
    assert ~c == dfa


def _counter(n: int) -> DFA:
    """Words over {a} whose length is a multiple of n."""
    return DFA(symbols=["a"], transitions=[[(q + 1) % n] for q in range(n)], start=0,
               accepting={0})  # fmt: skip


def test_intersection_stops_past_max_states():
    seven, eleven = _counter(7), _counter(11)
    assert seven.intersection(eleven, max_states=77).num_states == 77
    with pytest.raises(StateLimitError) as info:
        seven.intersection(eleven, max_states=76)
    assert info.value.limit == 76 and 76 < info.value.states <= 77
    assert (seven & eleven).num_states == 77  # no limit by default


def test_products_with_reordered_symbols():
    ends_l = DFA(symbols=["l", "r"], transitions=[[1, 0], [1, 0]], start=0, accepting={1})
    has_r = DFA(symbols=["r", "l"], transitions=[[1, 0], [1, 1]], start=0, accepting={1})
    both, either = ends_l & has_r, ends_l | has_r
    assert both.symbols == either.symbols == ("l", "r")
    assert both == ends_l.intersection(has_r) and either == ends_l.union(has_r)
    for n in range(5):
        for word in itertools.product("lr", repeat=n):
            assert both.accepts(word) == (ends_l.accepts(word) and has_r.accepts(word))
            assert either.accepts(word) == (ends_l.accepts(word) or has_r.accepts(word))
    assert (has_r & ends_l).symbols == ("r", "l")


def test_mismatched_alphabets():
    a = ends_with_ll()
    b = DFA(symbols=["l", "n"], transitions=[[0, 0]], start=0, accepting=[])
    with pytest.raises(AlphabetError, match=r"only in the first: \['r'\].*second: \['n'\]"):
        a & b
    with pytest.raises(AlphabetError, match="Mismatched alphabets"):
        a.is_equivalent(b)
    with pytest.raises(AutomataError, match="Expected a DFA, got str"):
        a.union("x")  # type: ignore[arg-type]


def test_is_empty_and_equivalent():
    dfa = ends_with_ll()
    assert not dfa.is_empty()
    assert (dfa & ~dfa).is_empty()
    assert DFA(symbols=["a"], transitions=[[0], [1]], start=0, accepting={1}).is_empty()
    shuffled = DFA(symbols=["r", "l"], transitions=[[2, 1], [2, 1], [2, 0]], start=2,
                   accepting={1})  # fmt: skip
    assert dfa.is_equivalent(shuffled)
    assert not dfa.is_equivalent(~dfa)
    ends_lll = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [3, 0], [3, 0]], start=0,
                   accepting={3})  # fmt: skip
    assert not dfa.is_equivalent(ends_lll)


# --------------------------------------------------------------- analysis


def test_safe_states_and_dead_ends():
    dfa = second_to_last_l()
    assert dfa.safe_states() == frozenset({0})
    assert dfa.dead_ends() == frozenset({1})
    # A chain whose only exit is the violation: everything before it is a dead end.
    chain = DFA(symbols=["a", "b"], transitions=[[1, 2], [3, 3], [2, 3], [3, 3]], start=0,
                accepting={3})  # fmt: skip
    assert chain.safe_states() == frozenset({0, 2})
    assert chain.dead_ends() == frozenset({1})


def test_dithering_has_no_dead_ends():
    dfa = dithering_1d()
    assert dfa.safe_states() == frozenset({0, 1, 2, 3})
    assert dfa.dead_ends() == frozenset()


def test_shortest_violating_word():
    dfa = dithering_1d()
    assert dfa.shortest_violating_word() == ("l", "r", "l", "r")
    assert dfa.shortest_violating_word(3) == ("r",)
    assert dfa.shortest_violating_word(4) == ("l", "r")
    assert second_to_last_l().shortest_violating_word(1) == ("l",)
    # Non-empty even from an accepting state: the sink violates again after one step.
    sink = DFA(symbols=["a"], transitions=[[1], [1]], start=0, accepting={1})
    assert sink.shortest_violating_word(1) == ("a",)
    # Only from a self-loop back to the accepting start.
    loop = DFA(symbols=["a", "b"], transitions=[[1, 0], [1, 1]], start=0, accepting={0})
    assert loop.shortest_violating_word() == ("b",)
    never = DFA(symbols=["a"], transitions=[[0], [1]], start=0, accepting={1})
    assert never.shortest_violating_word() is None
    with pytest.raises(AutomataError, match="Invalid state 5"):
        dfa.shortest_violating_word(5)


def test_distance_to_violation():
    assert dithering_1d().distance_to_violation().tolist() == [4, 3, 2, 1, 2]
    never = DFA(symbols=["a"], transitions=[[0], [1]], start=0, accepting={1})
    distance = never.distance_to_violation()
    assert distance.dtype == np.int64 and distance.tolist() == [-1, 1]


# --------------------------------------------------------- action tables


def test_action_tables_space_invaders():
    alphabet = ActionAlphabet(["n", "f", "r", "l", "r", "l"])
    dfa = dithering_1d()
    actions = dfa.action_table(alphabet)
    assert actions.shape == (5, 6) and actions.dtype == np.int64
    assert actions[1].tolist() == [0, 0, 2, 1, 2, 1]
    violation = dfa.violation_table(alphabet)
    assert violation.dtype == bool
    assert np.argwhere(violation).tolist() == [[3, 2], [3, 4]]
    assert np.array_equal(dfa.allowed_table(alphabet, lookahead=False), ~violation)
    assert np.array_equal(dfa.allowed_table(alphabet), ~violation)  # no dead ends


def test_allowed_table_lookahead_masks_dead_ends():
    dfa = second_to_last_l()
    alphabet = ActionAlphabet(["r", "l"])
    assert dfa.allowed_table(alphabet, lookahead=False).tolist() == [
        [True, True], [False, False], [True, True], [False, False]
    ]  # fmt: skip
    assert dfa.allowed_table(alphabet).tolist() == [
        [True, False], [False, False], [True, False], [False, False]
    ]  # fmt: skip


def test_alphabet_subset_is_fine_but_unknown_symbols_are_not():
    dfa = dithering_1d()
    assert dfa.action_table(ActionAlphabet(["l", "r"])).tolist()[0] == [1, 0]
    with pytest.raises(AlphabetError, match=r"symbol\(s\) \['u', 'd'\].*\['n', 'u', 'd'\]"):
        dfa.violation_table(ActionAlphabet(["n", "u", "d"]))
    with pytest.raises(AlphabetError, match="Expected an ActionAlphabet, got list"):
        dfa.allowed_table(["n"])  # type: ignore[arg-type]


# -------------------------------------------------- product_allowed_table


def _brute_product_allowed(dfas, alphabet, lookahead):
    """Simulate the joint monitor directly (no fixed points), from every joint state."""
    sizes = [d.num_states for d in dfas]
    joint_states = list(itertools.product(*(range(n) for n in sizes)))
    index = {state: i for i, state in enumerate(joint_states)}
    horizon = len(joint_states) + 1

    def step(state, action):
        symbol = alphabet.symbol_of(action)
        nxt = tuple(d.step(q, symbol) for d, q in zip(dfas, state, strict=True))
        return nxt, any(q in d.accepting for d, q in zip(dfas, nxt, strict=True))

    memo: dict = {}

    def survives(state, k):
        """Some k-step continuation violates nothing (k > #states: forever)."""
        if k == 0:
            return True
        if (state, k) not in memo:
            memo[state, k] = any(
                not bad and survives(nxt, k - 1)
                for nxt, bad in (step(state, a) for a in range(alphabet.num_actions))
            )
        return memo[state, k]

    table = np.zeros((len(joint_states), alphabet.num_actions), dtype=bool)
    for state in joint_states:  # every joint state, reachable from the start or not
        for a in range(alphabet.num_actions):
            nxt, bad = step(state, a)
            table[index[state], a] = not bad and (not lookahead or survives(nxt, horizon))
    return table


def no_run(symbol: str, length: int, symbols=("l", "r", "n")) -> DFA:
    """``.* symbol{length}`` over ``symbols``."""
    col = symbols.index(symbol)
    table = [[0] * len(symbols) for _ in range(length + 1)]
    for q in range(length + 1):
        table[q][col] = min(q + 1, length)
    return DFA(symbols=symbols, transitions=table, start=0, accepting={length})


def test_product_lookahead_finds_joint_dead_ends():
    # With only l and r, "no ll" and "no rr" together force alternation, which
    # "no lrl" forbids: every joint state is a dead end, though no single one is.
    alphabet = ActionAlphabet(["l", "r"])
    no_lrl = DFA(symbols=["l", "r"], transitions=[[1, 0], [1, 2], [3, 0], [1, 2]], start=0,
                 accepting={3})  # fmt: skip
    dfas = [no_run("l", 2, ("l", "r")), no_run("r", 2, ("l", "r")), no_lrl]
    table = product_allowed_table(dfas, alphabet)
    assert np.array_equal(table, _brute_product_allowed(dfas, alphabet, True))
    per_constraint = np.logical_and.reduce([d.allowed_table(alphabet)[0] for d in dfas])
    assert per_constraint.tolist() == [True, True]
    assert table[0].tolist() == [False, False]
    # Joint (0, 1, 0) ("r" from the start) is reachable: the product decides it.
    assert table[0 * 12 + 1 * 4 + 0].tolist() == [False, False]
    # Joint (2, 0, 0) is reachable only through a violation ("no ll" in its accepting state,
    # reset="none"): the game on the whole product decides it too. The per-constraint AND
    # would allow r, into the joint dead end (0, 1, 0).
    outside = [d.allowed_table(alphabet)[q] for d, q in zip(dfas, (2, 0, 0), strict=True)]
    assert np.logical_and.reduce(outside).tolist() == [False, True]
    assert table[2 * 12].tolist() == [False, False]


@pytest.mark.parametrize("lookahead", [True, False])
def test_product_allowed_table_matches_brute_force(lookahead):
    alphabet = ActionAlphabet(["n", "l", "r", "l"])
    dfas = [no_run("l", 2), no_run("r", 3), dfa_dither_lr()]
    table = product_allowed_table(dfas, alphabet, lookahead=lookahead)
    assert table.shape == (3 * 4 * 4, 4) and table.dtype == bool
    assert np.array_equal(table, _brute_product_allowed(dfas, alphabet, lookahead))


def dfa_dither_lr() -> DFA:
    """``.* l r l`` over (l, r, n)."""
    return DFA(symbols=["l", "r", "n"], transitions=[[1, 0, 0], [1, 2, 0], [3, 0, 0],
               [1, 2, 0]], start=0, accepting={3})  # fmt: skip


def test_product_allowed_row_major_index():
    alphabet = ActionAlphabet(["l", "r"])
    a, b = no_run("l", 1, ("l", "r")), no_run("r", 2, ("l", "r"))
    table = product_allowed_table([a, b], alphabet, lookahead=False)
    for qa, qb in itertools.product(range(2), range(3)):
        expected = a.allowed_table(alphabet, False)[qa] & b.allowed_table(alphabet, False)[qb]
        assert table[qa * 3 + qb].tolist() == expected.tolist()


def test_product_of_one_dfa_is_its_allowed_table():
    alphabet = ActionAlphabet(["l", "r", "r"])
    dfa = second_to_last_l()
    for lookahead in (True, False):
        expected = dfa.allowed_table(alphabet, lookahead)
        assert np.array_equal(product_allowed_table([dfa], alphabet, lookahead), expected)


def test_product_allowed_table_errors():
    alphabet = ActionAlphabet(["l", "r"])
    with pytest.raises(AutomataError, match=r"Invalid dfas \[\]: expected a non-empty sequence"):
        product_allowed_table([], alphabet)
    with pytest.raises(AutomataError, match=r"Invalid dfas\[1\] 'x': expected a DFA"):
        product_allowed_table([ends_with_ll(), "x"], alphabet)  # type: ignore[list-item]
    with pytest.raises(AutomataError, match="expected a non-empty sequence"):
        product_allowed_table(ends_with_ll(), alphabet)  # type: ignore[arg-type]
    with pytest.raises(AlphabetError, match=r"\['n'\]"):
        product_allowed_table([ends_with_ll()], ActionAlphabet(["l", "n"]))
    big = DFA(symbols=["l", "r"], transitions=np.zeros((1001, 2), int), start=0, accepting=[])
    with pytest.raises(AutomataError, match=r"\[1001, 1001\] states has 1002001 joint states"):
        product_allowed_table([big, big], alphabet)
    assert MAX_PRODUCT_STATES == 10**6


# ----------------------------------------------------------------- export


def test_to_networkx():
    g = second_to_last_l().to_networkx()
    assert isinstance(g, nx.DiGraph)
    assert g.number_of_nodes() == 4
    assert g.nodes[0] == {"start": True, "accepting": False, "dead_end": False}
    assert g.nodes[1]["dead_end"] and not g.nodes[1]["accepting"]
    assert g.nodes[3]["accepting"]
    assert g.edges[1, 3]["symbols"] == ("l",)
    assert g.edges[1, 2]["label"] == "r"
    merged = DFA(symbols=["a", "b"], transitions=[[0, 0]], start=0, accepting=[]).to_networkx()
    assert merged.edges[0, 0]["symbols"] == ("a", "b")
    assert g.graph == {"symbols": ("l", "r"), "start": 0}


def test_to_dot():
    dot = second_to_last_l().to_dot()
    assert dot.startswith("digraph DFA {")
    assert "__start -> 0;" in dot
    assert "  2 [shape=doublecircle];" in dot and "  3 [shape=doublecircle];" in dot
    assert "  1 [style=dashed];" in dot
    assert '  1 -> 3 [label="l"];' in dot
    multi = DFA(symbols=["up-left", "r"], transitions=[[0, 0]], start=0, accepting=[])
    assert '0 -> 0 [label="up-left, r"];' in multi.to_dot()


def test_lookahead_counts_only_the_symbols_actions_produce():
    # over {a, b}: "a" from 0 violates, "b" loops on 0. With only "a" for an action,
    # state 0 is a dead end for the agent although "b" would keep the DFA safe.
    dfa = DFA(symbols=["a", "b"], transitions=[[1, 0], [0, 0]], start=0, accepting={1})
    assert dfa.safe_states() == {0}  # over every DFA symbol
    only_a = ActionAlphabet(["a"])
    assert dfa.allowed_table(only_a).tolist() == [[False], [False]]
    assert dfa.allowed_table(only_a, lookahead=False).tolist() == [[False], [True]]
    assert dfa.allowed_table(ActionAlphabet(["a", "b"])).tolist() == [[False, True],
                                                                       [True, True]]
    never = DFA(symbols=["a", "b"], transitions=[[0, 0]], start=0, accepting=set())
    assert product_allowed_table([never, dfa], only_a).tolist() == [[False], [False]]


@pytest.mark.parametrize("escape", [False, True])
def test_safe_states_of_a_chain_longer_than_the_vectorized_rounds(escape):
    # 0 -> 1 -> ... -> 40 (accepting) on every symbol: each state falls one round after its
    # successor, 40 rounds in all, past the vectorized rounds; the attractor finishes. With
    # an escape (b loops on state 20), the states up to 20 are safe.
    n = 40
    table = [[min(q + 1, n), min(q + 1, n)] for q in range(n + 1)]
    if escape:
        table[20][1] = 20
    dfa = DFA(symbols=["a", "b"], transitions=table, start=0, accepting={n})
    expected = set(range(21)) if escape else set()
    assert dfa.safe_states() == expected
    assert dfa.dead_ends() == set(range(n)) - expected
    product = product_allowed_table([dfa, dfa], ActionAlphabet(["a", "b"]))
    # joint (q, q): safe iff q is, and then only b at 20 keeps it so
    for q in range(n):
        row = product[q * (n + 1) + q].tolist()
        assert row == [escape and q + 1 <= 20 and q != 20, escape and q <= 20]
