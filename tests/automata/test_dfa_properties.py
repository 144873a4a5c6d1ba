"""Hypothesis property tests of DFA on random tables, against naive references."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from automata.fa.dfa import DFA as LibDFA
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_fl.automata import _graph
from torchrl_fl.automata.alphabet import ActionAlphabet
from torchrl_fl.automata.dfa import DFA, product_allowed_table

from .test_dfa import _brute_product_allowed

SYMBOLS = ("a", "b", "c")
SETTINGS = settings(max_examples=100, deadline=None)


@st.composite
def dfas(draw, symbols=None, max_states=6):
    if symbols is None:
        symbols = SYMBOLS[: draw(st.integers(1, len(SYMBOLS)))]
    n = draw(st.integers(1, max_states))
    row = st.lists(st.integers(0, n - 1), min_size=len(symbols), max_size=len(symbols))
    table = draw(st.lists(row, min_size=n, max_size=n))
    start = draw(st.integers(0, n - 1))
    accepting = draw(st.sets(st.integers(0, n - 1)))
    return DFA(symbols=symbols, transitions=table, start=start, accepting=accepting)


@st.composite
def dfa_pairs(draw, max_states=5):
    """Two DFAs over the same symbols; the second may list them in another order."""
    first = draw(dfas(max_states=max_states))
    symbols = tuple(draw(st.permutations(first.symbols)))
    return first, draw(dfas(symbols=symbols, max_states=max_states))


def words(symbols, max_length):
    for n in range(max_length + 1):
        yield from itertools.product(symbols, repeat=n)


def naive_accepts(dfa: DFA, word) -> bool:
    q = dfa.start
    for symbol in word:
        q = int(dfa.transitions[q, dfa.symbols.index(symbol)])
    return q in dfa.accepting


def permuted(dfa: DFA, perm) -> DFA:
    """The same DFA with state q renamed perm[q]."""
    perm = np.asarray(perm)
    table = np.empty_like(dfa.transitions)
    table[perm] = perm[dfa.transitions]
    return DFA(symbols=dfa.symbols, transitions=table, start=int(perm[dfa.start]),
               accepting={int(perm[q]) for q in dfa.accepting})  # fmt: skip


def avoids(dfa: DFA, q: int, length: int) -> bool:
    """Some word of ``length`` symbols from q never enters an accepting state."""
    if length == 0:
        return True
    return any(
        t not in dfa.accepting and avoids(dfa, t, length - 1)
        for t in dfa.transitions[q].tolist()
    )


# ----------------------------------------------------------- minimization


@SETTINGS
@given(dfas(), st.data())
def test_minimize_preserves_language(dfa, data):
    m = dfa.minimize()
    for word in words(dfa.symbols, 5):
        assert m.accepts(word) == naive_accepts(dfa, word)
    long_word = data.draw(st.lists(st.sampled_from(dfa.symbols), min_size=10, max_size=60))
    assert m.accepts(long_word) == naive_accepts(dfa, long_word)


@SETTINGS
@given(dfas())
def test_minimize_size_matches_automata_lib(dfa):
    lib = LibDFA(
        states=set(range(dfa.num_states)),
        input_symbols=set(dfa.symbols),
        transitions={
            q: dict(zip(dfa.symbols, row, strict=True))
            for q, row in enumerate(dfa.transitions.tolist())
        },
        initial_state=dfa.start,
        final_states=set(dfa.accepting),
    )
    assert dfa.minimize().num_states == len(lib.minify().states)


@SETTINGS
@given(dfas())
def test_minimize_is_canonical_fixed_point(dfa):
    m = dfa.minimize()
    assert m.minimize() == m and m.is_minimal() and m.start == 0
    assert dfa.is_minimal() == (m.num_states == dfa.num_states)
    # States are numbered in order of discovery, breadth-first in symbol order.
    order, queue = [0], [0]
    for q in queue:
        for t in m.transitions[q].tolist():
            if t not in order:
                order.append(t)
                queue.append(t)
    assert order == list(range(m.num_states))


@SETTINGS
@given(dfas(), st.data())
def test_state_permutation_minimizes_to_identical_table(dfa, data):
    perm = data.draw(st.permutations(range(dfa.num_states)))
    other = permuted(dfa, perm)
    assert np.array_equal(other.minimize().transitions, dfa.minimize().transitions)
    assert other.minimize() == dfa.minimize()
    assert hash(other.minimize()) == hash(dfa.minimize())
    assert other.is_equivalent(dfa)


# ---------------------------------------------------------------- algebra


@SETTINGS
@given(dfa_pairs())
def test_products_accept_iff_both_or_either(pair):
    a, b = pair
    both, either = a & b, a | b
    assert both.symbols == either.symbols == a.symbols
    for word in words(a.symbols, 5):
        in_a, in_b = naive_accepts(a, word), naive_accepts(b, word)
        assert both.accepts(word) == (in_a and in_b)
        assert either.accepts(word) == (in_a or in_b)
    assert both.is_minimal() and either.is_minimal()


@SETTINGS
@given(dfas())
def test_complement_flips(dfa):
    c = ~dfa
    for word in words(dfa.symbols, 5):
        assert c.accepts(word) != naive_accepts(dfa, word)
    assert ~c == dfa.minimize()


@SETTINGS
@given(dfa_pairs(max_states=4))
def test_is_equivalent(pair):
    a, b = pair
    aligned = DFA(symbols=a.symbols, transitions=b.transitions[:, [b.symbols.index(s) for s in
                  a.symbols]], start=b.start, accepting=b.accepting)  # fmt: skip
    equivalent = a.is_equivalent(b)
    assert equivalent == b.is_equivalent(a) == (a.minimize() == aligned.minimize())
    difference = (a & ~b) | (~a & b)
    assert equivalent == difference.is_empty()
    if not equivalent:
        witness = () if difference.start in difference.accepting else None
        witness = witness if witness is not None else difference.shortest_violating_word()
        assert naive_accepts(a, witness) != naive_accepts(b, witness)
    else:
        for word in words(a.symbols, 5):
            assert naive_accepts(a, word) == naive_accepts(b, word)


@SETTINGS
@given(dfas(max_states=5))
def test_is_empty(dfa):
    # A shortest accepted word, if any, is shorter than the number of states.
    some_word = any(naive_accepts(dfa, w) for w in words(dfa.symbols, dfa.num_states - 1))
    assert dfa.is_empty() == (not some_word)


# --------------------------------------------------------------- analysis


@SETTINGS
@given(dfas())
def test_safe_states_and_dead_ends(dfa):
    safe, dead = dfa.safe_states(), dfa.dead_ends()
    for q in range(dfa.num_states):
        # Pigeonhole: surviving num_states steps means surviving forever.
        expected = q not in dfa.accepting and avoids(dfa, q, dfa.num_states)
        assert (q in safe) == expected
        assert (q in dead) == (q not in dfa.accepting and not expected)


@SETTINGS
@given(dfas(max_states=5))
def test_shortest_violating_word_and_distance(dfa):
    distance = dfa.distance_to_violation()
    assert distance.shape == (dfa.num_states,)
    for q in range(dfa.num_states):
        word = dfa.shortest_violating_word(q)
        # The first violating word in breadth-first, symbol-ordered enumeration.
        expected = next(
            (w for w in words(dfa.symbols, dfa.num_states) if w and dfa.run(w, q) in dfa.accepting),
            None,
        )
        assert word == expected
        assert distance[q] == (-1 if word is None else len(word))


@SETTINGS
@given(dfas(), st.data())
def test_action_tables(dfa, data):
    action_symbols = data.draw(st.lists(st.sampled_from(dfa.symbols), min_size=1, max_size=6))
    alphabet = ActionAlphabet(action_symbols)
    actions = dfa.action_table(alphabet)
    violation = dfa.violation_table(alphabet)
    one_step = dfa.allowed_table(alphabet, lookahead=False)
    lookahead = dfa.allowed_table(alphabet)
    survives = _survivors(dfa, sorted(set(action_symbols)))
    for q in range(dfa.num_states):
        for a, symbol in enumerate(action_symbols):
            nxt = dfa.step(q, symbol)
            assert actions[q, a] == nxt
            assert violation[q, a] == (nxt in dfa.accepting)
            assert one_step[q, a] == (nxt not in dfa.accepting)
            # safe with the actions there are: symbols no action produces do not count
            assert lookahead[q, a] == (nxt in survives)
    if set(action_symbols) == set(dfa.symbols):
        assert survives == dfa.safe_states()


def _survivors(dfa, symbols):
    """States with a violation-free continuation over ``symbols`` of every length up to Q + 1.

    Bounded simulation, no fixed point: past Q steps some state repeats, so such a
    continuation extends forever.
    """
    alive = {q for q in range(dfa.num_states) if q not in dfa.accepting}  # length 0
    for _ in range(dfa.num_states + 1):
        alive = {q for q in alive if any(dfa.step(q, s) in alive for s in symbols)}
    return alive


@settings(max_examples=40, deadline=None)
@given(st.lists(dfas(symbols=("a", "b"), max_states=3), min_size=2, max_size=3), st.data())
def test_product_allowed_table_matches_brute_force(constraints, data):
    action_symbols = data.draw(st.lists(st.sampled_from(("a", "b")), min_size=1, max_size=3))
    alphabet = ActionAlphabet(action_symbols)
    for lookahead in (True, False):
        table = product_allowed_table(constraints, alphabet, lookahead)
        assert table.shape == (int(np.prod([d.num_states for d in constraints])), len(alphabet))
        assert np.array_equal(table, _brute_product_allowed(constraints, alphabet, lookahead))


# ----------------------------------------- minimization: Moore and Hopcroft


@st.composite
def chain_dfas(draw, max_states=30):
    """Random DFAs, often with long chains (words that tell states apart are long)."""
    symbols = SYMBOLS[: draw(st.integers(1, len(SYMBOLS)))]
    n = draw(st.integers(1, max_states))
    table = [[min(q + 1, n - 1) if draw(st.integers(0, 3)) else draw(st.integers(0, n - 1))
              for _ in symbols] for q in range(n)]  # fmt: skip
    accepting = draw(st.sets(st.integers(0, n - 1), max_size=3))
    return DFA(symbols=symbols, transitions=table, start=0, accepting=accepting)


def _minimal_with(dfa: DFA, **settings) -> tuple:
    with pytest.MonkeyPatch.context() as patch:
        for name, value in settings.items():
            patch.setattr(_graph, name, value)
        fresh = DFA(symbols=dfa.symbols, transitions=dfa.transitions, start=dfa.start,
                    accepting=dfa.accepting)  # fmt: skip
        m = fresh.minimize()
    return m.transitions.tolist(), m.start, sorted(m.accepting)


@SETTINGS
@given(dfa=chain_dfas())
def test_hopcroft_and_moore_give_the_same_minimal_dfa(dfa) -> None:
    moore = _minimal_with(dfa, _MOORE_ROUNDS=10**9)
    hopcroft = _minimal_with(dfa, _MOORE_ROUNDS=0)
    switched = _minimal_with(dfa, _MOORE_ROUNDS=2, _VECTOR_LEVELS=1)
    assert moore == hopcroft == switched
    assert len(moore[0]) == naive_class_count(dfa)


def naive_class_count(dfa: DFA) -> int:
    """Classes of reachable states by table filling (pairs told apart by some word)."""
    seen, stack = {dfa.start}, [dfa.start]
    rows = dfa.transitions.tolist()
    while stack:
        for t in rows[stack.pop()]:
            if t not in seen:
                seen.add(t)
                stack.append(t)
    states = sorted(seen)
    apart = {(p, q) for p in states for q in states if (p in dfa.accepting) != (q in dfa.accepting)}
    changed = True
    while changed:
        changed = False
        for p in states:
            for q in states:
                if (p, q) not in apart and any(
                    (a, b) in apart for a, b in zip(rows[p], rows[q], strict=True)
                ):
                    apart |= {(p, q), (q, p)}
                    changed = True
    classes, assigned = 0, set()
    for p in states:
        if p not in assigned:
            classes += 1
            assigned |= {q for q in states if (p, q) not in apart}
    return classes


def test_a_long_chain_minimizes_past_the_moore_rounds() -> None:
    n = 500  # a chain needs n rounds of Moore refinement
    table = [[q + 1, n] for q in range(n)] + [[n, n]]
    dfa = DFA(symbols=["a", "b"], transitions=table, start=0, accepting={n - 1})
    assert dfa.minimize().num_states == n + 1
    merged = DFA(symbols=["a", "b"], transitions=table + [[n, n]], start=0, accepting={n - 1})
    assert merged.minimize() == dfa.minimize()
