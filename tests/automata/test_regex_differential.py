"""Differential tests: our compiler against Python ``re``, automata-lib and a
brute-force matcher, on every prefix of many random words.

Generated regexes use single-character symbols so that they mean the same in
every syntax. Regexes with ``&`` or ``~`` (which ``re`` lacks) are checked
against the brute-force matcher and automata-lib's NFA/DFA operations.
"""

from __future__ import annotations

import functools
import itertools
import random
import re

import pytest
from automata.fa.dfa import DFA as LibDFA
from automata.fa.nfa import NFA as LibNFA
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchrl_fl.automata import DFA, StateLimitError, _nfa, compile_regex, presets

SYMBOLS = ("a", "b", "c")

# ------------------------------------------------------------- regex trees
# Nodes are tuples: ("sym", chars) ("class", chars, negated) ("dot",) ("eps",)
# ("cat", items) ("alt", items) ("and", items) ("not", x) ("rep", x, low, high).

leaves = st.one_of(
    st.sampled_from(SYMBOLS).map(lambda s: ("sym", s)),
    st.just(("dot",)),
    st.just(("eps",)),
    st.tuples(
        st.just("class"),
        st.sets(st.sampled_from(SYMBOLS), min_size=1).map(lambda s: "".join(sorted(s))),
        st.booleans(),
    ),
)
counts = st.one_of(
    st.sampled_from([(0, None), (1, None), (0, 1)]),  # * + ?
    st.tuples(st.integers(0, 3), st.integers(0, 2)).map(lambda t: (t[0], t[0] + t[1])),
    st.tuples(st.integers(0, 3), st.none()),
)


def _trees(with_boolean_ops: bool):
    def extend(children):
        items = st.lists(children, min_size=2, max_size=3).map(tuple)
        options = [
            st.tuples(st.just("cat"), items),
            st.tuples(st.just("alt"), items),
            st.tuples(st.just("rep"), children, counts).map(lambda t: ("rep", t[1], *t[2])),
        ]
        if with_boolean_ops:
            options += [
                st.tuples(st.just("and"), items),
                st.tuples(st.just("not"), children),
            ]
        return st.one_of(options)

    return st.recursive(leaves, extend, max_leaves=8)


def _quantifier(low: int, high: int | None) -> str:
    if (low, high) == (0, None):
        return "*"
    if (low, high) == (1, None):
        return "+"
    if (low, high) == (0, 1):
        return "?"
    if high is None:
        return f"{{{low},}}"
    return f"{{{low}}}" if low == high else f"{{{low},{high}}}"


# Precedence: alt 0 < and 1 < cat 2 < not 3 < rep 4 < atom 5.
_PRECEDENCE = {"alt": 0, "and": 1, "cat": 2, "not": 3, "rep": 4}


def render(node, spaced: bool, python: bool = False) -> str:
    """Our syntax (python=False) or Python re syntax, with minimal parentheses."""

    def go(n, need: int) -> str:
        kind = n[0]
        if kind == "sym":
            text, prec = n[1], 5
        elif kind == "dot":
            text, prec = ".", 5
        elif kind == "eps":
            text, prec = ("(?:)" if python else "()"), 5
        elif kind == "class":
            members = " ".join(n[1]) if spaced and not python else n[1]
            text, prec = f"[{'^' if n[2] else ''}{members}]", 5
        elif kind == "rep":
            text, prec = go(n[1], 5) + _quantifier(n[2], n[3]), 4
        elif kind == "not":
            text, prec = "~" + go(n[1], 3), 3
        else:
            prec = _PRECEDENCE[kind]
            sep = {"alt": "|", "and": "&", "cat": ""}[kind]
            if spaced and not python:
                sep = f" {sep} " if sep else " "
            need_items = 3 if kind == "cat" else prec + 1
            text = sep.join(go(item, need_items) for item in n[1])
        if prec < need:
            return ("(?:" if python else "(") + text + ")"
        return text

    return go(node, 0)


def has_boolean_ops(node) -> bool:
    kind = node[0]
    if kind in ("and", "not"):
        return True
    if kind in ("cat", "alt"):
        return any(has_boolean_ops(c) for c in node[1])
    return kind == "rep" and has_boolean_ops(node[1])


# ------------------------------------------------------- brute-force matcher
def brute_force(node, word: str):
    """Whether ``word[i:j]`` is in the language, by the definition of each operator."""

    @functools.cache
    def m(n, i: int, j: int) -> bool:
        kind = n[0]
        if kind == "sym":
            return j == i + 1 and word[i] == n[1]
        if kind == "dot":
            return j == i + 1
        if kind == "eps":
            return i == j
        if kind == "class":
            return j == i + 1 and ((word[i] in n[1]) != n[2])
        if kind == "alt":
            return any(m(c, i, j) for c in n[1])
        if kind == "and":
            return all(m(c, i, j) for c in n[1])
        if kind == "not":
            return not m(n[1], i, j)
        if kind == "cat":
            ends = {i}
            for c in n[1]:
                ends = {k for e in ends for k in range(e, j + 1) if m(c, e, k)}
            return j in ends
        return rep(n[1], n[2], n[3], i, j)

    @functools.cache
    def rep(child, low: int, high: int | None, i: int, j: int) -> bool:
        if high == 0:
            return i == j
        if low == 0 and i == j:
            return True
        if high is None and low == 0:  # star: a non-empty first iteration suffices
            return any(m(child, i, k) and rep(child, 0, None, k, j) for k in range(i + 1, j + 1))
        next_high = None if high is None else high - 1
        return any(
            m(child, i, k) and rep(child, max(low - 1, 0), next_high, k, j)
            for k in range(i, j + 1)
        )

    return m


# ------------------------------------------------------------ automata-lib
def lib_regex(node) -> str:
    """automata-lib regex syntax, fully parenthesized (its & binds looser than |)."""
    kind = node[0]
    if kind == "sym":
        return node[1]
    if kind == "dot":
        return "."
    if kind == "eps":
        return "()"
    if kind == "class":
        return f"[{'^' if node[2] else ''}{node[1]}]"
    if kind == "rep":
        low, high = node[2], node[3]
        if high == 0:  # automata-lib 9.2 reads x{0} as x?
            return "()"
        return f"({lib_regex(node[1])}){_quantifier(low, high)}"
    sep = {"alt": "|", "and": "&", "cat": ""}[kind]
    return sep.join(f"({lib_regex(c)})" for c in node[1])


def lib_nfa(node) -> LibNFA:
    """automata-lib NFA: regexes where it can, its NFA/DFA operations for ``~``."""
    kind = node[0]
    if not has_boolean_ops(node):
        return LibNFA.from_regex(lib_regex(node), input_symbols=set(SYMBOLS))
    if kind == "not":
        inner = LibDFA.from_nfa(lib_nfa(node[1]))
        return LibNFA.from_dfa(inner.complement())
    if kind == "rep":
        child, low, high = node[1], node[2], node[3]
        result = LibNFA.from_regex("()", input_symbols=set(SYMBOLS))
        for _ in range(low):
            result = result.concatenate(lib_nfa(child))
        if high is None:
            return result.concatenate(lib_nfa(child).kleene_star())
        for _ in range(high - low):
            result = result.concatenate(lib_nfa(child).option())
        return result
    parts = [lib_nfa(c) for c in node[1]]
    result = parts[0]
    for part in parts[1:]:
        if kind == "cat":
            result = result.concatenate(part)
        elif kind == "alt":
            result = result.union(part)
        else:
            result = result.intersection(part)
    return result


def lib_dfa_from_regex(pattern: str, symbols) -> LibDFA:
    return LibDFA.from_nfa(LibNFA.from_regex(pattern, input_symbols=set(symbols)), minify=True)


def lib_prefix_acceptance(dfa: LibDFA, word: str) -> list[bool]:
    """automata-lib acceptance of every prefix of ``word``, the empty one first."""
    state = dfa.initial_state
    out = [state in dfa.final_states]
    for ch in word:
        state = None if state is None else dfa.transitions.get(state, {}).get(ch)
        out.append(state is not None and state in dfa.final_states)
    return out


def our_prefix_acceptance(dfa: DFA, word) -> list[bool]:
    return [dfa.start in dfa.accepting] + [q in dfa.accepting for q in dfa.trace(list(word))]


def random_words(rng: random.Random, alphabet, count: int, max_len: int) -> list[str]:
    out = []
    for _ in range(count):
        pool = alphabet if rng.random() < 0.5 else rng.sample(alphabet, min(2, len(alphabet)))
        out.append([rng.choice(pool) for _ in range(rng.randint(0, max_len))])
    return out


# --------------------------------------------------------------- properties
RANDOMS = st.randoms(use_true_random=False)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=_trees(with_boolean_ops=False), spaced=st.booleans(), rng=RANDOMS)
def test_generated_regexes_match_python_re_and_automata_lib(tree, spaced, rng) -> None:
    ours = compile_regex(render(tree, spaced), SYMBOLS)
    python = re.compile(render(tree, spaced=False, python=True))
    lib = lib_dfa_from_regex(lib_regex(tree), SYMBOLS)
    for word in random_words(rng, list(SYMBOLS), 25, 10):
        text = "".join(word)
        expected = [python.fullmatch(text[:k]) is not None for k in range(len(text) + 1)]
        assert our_prefix_acceptance(ours, word) == expected, (render(tree, spaced), text)
        assert lib_prefix_acceptance(lib, text) == expected, (lib_regex(tree), text)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=_trees(with_boolean_ops=True), spaced=st.booleans(), rng=RANDOMS)
def test_intersection_and_complement_match_brute_force_and_automata_lib(tree, spaced, rng) -> None:
    pattern = render(tree, spaced)
    ours = compile_regex(pattern, SYMBOLS)
    lib = LibDFA.from_nfa(lib_nfa(tree), minify=True)
    for word in random_words(rng, list(SYMBOLS), 12, 7):
        text = "".join(word)
        m = brute_force(tree, text)
        expected = [m(tree, 0, k) for k in range(len(text) + 1)]
        assert our_prefix_acceptance(ours, word) == expected, (pattern, text)
        assert lib_prefix_acceptance(lib, text) == expected, (pattern, text)


@settings(max_examples=100, deadline=None)
@given(tree=_trees(with_boolean_ops=True))
def test_surface_syntax_does_not_change_the_table(tree) -> None:
    tight = compile_regex(render(tree, spaced=False), SYMBOLS)
    spaced = compile_regex(render(tree, spaced=True), SYMBOLS)
    wrapped = compile_regex(f"(({render(tree, spaced=True)}){{1}}) | [^a b c]", SYMBOLS)
    assert tight == spaced == wrapped
    assert tight == tight.minimize()  # already minimal and canonically numbered


def _compiled_or_stopped(pattern: str):
    try:
        return compile_regex(pattern, SYMBOLS, max_states=2000)
    except StateLimitError as err:
        return err.states, err.part


@settings(max_examples=150, deadline=None)
@given(tree=_trees(with_boolean_ops=True), repeat=st.integers(1, 12))
def test_every_way_of_storing_dfa_states_gives_the_same_dfa(tree, repeat) -> None:
    # High bits shifted (COMPACT_ABOVE = 0) or plain, and read by shifts
    # whenever there are any (DENSE_BITS = 0) or one by one.
    pattern = f".* ({render(tree, spaced=True)}){{{repeat}}} a"
    results = []
    for compact_above, dense_bits in itertools.product((0, 10**9), (0, 10**9)):
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(_nfa, "COMPACT_ABOVE", compact_above)
            patch.setattr(_nfa, "DENSE_BITS", dense_bits)
            results.append(_compiled_or_stopped(pattern))
    assert all(r == results[0] for r in results), pattern


# ------------------------------------------------------------------ presets
GAMES = presets.games()


@functools.cache
def _alphabet(game: str):
    return presets.alphabet_for(game)


def single_chars(pattern: str, chars: dict[str, str]) -> str:
    """Preset pattern -> single-character pattern (names -> chars, blanks dropped)."""

    def replace(match: re.Match) -> str:
        text = match.group()
        return text if text.startswith("{") else chars[text]

    return re.sub(r"\{[^}]*\}|[A-Za-z0-9_-]+", replace, pattern).replace(" ", "")


@pytest.mark.parametrize(
    ("game", "name"),
    [(game, name) for game in GAMES for name in presets.applicable(_alphabet(game))],
)
def test_presets_match_python_re_and_automata_lib(game: str, name: str) -> None:
    symbols = _alphabet(game).symbols
    pattern = presets.pattern(name, symbols)
    chars = {s: chr(ord("A") + i) for i, s in enumerate(symbols)}
    text_pattern = single_chars(pattern, chars)
    ours = presets.build(name, symbols)
    assert ours == ours.minimize()
    python = re.compile(text_pattern)
    lib = lib_dfa_from_regex(text_pattern, chars.values())
    rng = random.Random(f"{game}/{name}")
    violations = 0
    for word in random_words(rng, list(symbols), 300, 24):
        text = "".join(chars[s] for s in word)
        expected = [python.fullmatch(text[:k]) is not None for k in range(len(text) + 1)]
        assert our_prefix_acceptance(ours, word) == expected, word
        assert lib_prefix_acceptance(lib, text) == expected, word
        violations += sum(expected)
    assert violations > 0  # the random words do exercise the constraint
