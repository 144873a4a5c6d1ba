"""Limits of the regex compiler: state limits, blow-ups, long and odd patterns.

Blow-ups are made to fail fast with a small ``max_states``; the assertions are
on the numbers the error reports (how far the construction got and where it
stopped), never on timings.
"""

from __future__ import annotations

import pickle

import pytest

from torchrl_fl.automata import AutomataError, StateLimitError, compile_regex
from torchrl_fl.automata.regex import DEFAULT_MAX_STATES, NFA_STATES_PER_STATE

LR = ("l", "r")
BREAKOUT = ("n", "f", "r", "l")


def _limit_error(pattern: str, symbols=LR, **kwargs) -> StateLimitError:
    with pytest.raises(StateLimitError) as info:
        compile_regex(pattern, symbols, **kwargs)
    return info.value


# ------------------------------------------------------------ the DFA limit


def test_a_blow_up_stops_right_past_the_limit_and_names_the_repetition() -> None:
    # ".* l .{20}" needs 2**21 DFA states: the last 21 symbols matter.
    err = _limit_error(".* l .{20}", max_states=500)
    assert (err.states, err.limit, err.stage) == (501, 500, "DFA")
    assert (err.part, err.position, err.kind) == (".{20}", 5, "repetition")
    message = str(err)
    assert "needs more than max_states=500 DFA states (stopped at 501)" in message
    assert "the repetition '.{20}' at position 5" in message
    assert "compile_regex(..., max_states=N)" in message
    assert message.splitlines()[-2:] == ["  .* l .{20}", "       ^"]


def test_the_default_limit_applies() -> None:
    assert DEFAULT_MAX_STATES == 100_000
    err = _limit_error(".* l .{20}")
    assert (err.states, err.limit) == (DEFAULT_MAX_STATES + 1, DEFAULT_MAX_STATES)


def test_the_limit_is_exact_and_can_be_raised() -> None:
    # ".* l .{9}" has exactly 2**10 states, and the subset construction finds no more.
    with pytest.raises(StateLimitError) as info:
        compile_regex(".* l .{9}", LR, max_states=1023)
    assert info.value.states == 1024
    dfa = compile_regex(".* l .{9}", LR, max_states=1024)
    assert dfa.num_states == 1024
    assert dfa.accepts(["l"] + ["r"] * 9) and not dfa.accepts(["l"] + ["r"] * 10)


def test_the_largest_count_is_blamed() -> None:
    err = _limit_error("r{2} .* l (l|r){3} .{12} r{4}", max_states=300)
    assert (err.part, err.position) == (".{12}", 19)


def test_a_blow_up_inside_a_complement_is_caught_there() -> None:
    err = _limit_error("~(.* l .{12}) r", max_states=2000)
    assert (err.states, err.limit) == (2001, 2000)
    assert (err.part, err.position) == (".{12}", 7)


def test_a_blow_up_without_a_counted_repetition_says_so() -> None:
    err = _limit_error(".* l . . . . . . . . . . . .", max_states=1000)
    assert (err.states, err.part, err.position) == (1001, None, None)
    assert "Shorten the pattern, or raise the limit" in str(err)


def test_a_product_past_the_limit_names_the_intersection() -> None:
    # Words whose length is a multiple of 7 and of 11: each operand is small,
    # their product has 77 states.
    assert compile_regex("(.{7})* & (.{11})*", LR).num_states == 77
    err = _limit_error("l ((.{7})* & (.{11})*)", max_states=50)
    assert err.states > 50 and err.limit == 50
    assert (err.part, err.position, err.kind) == ("(.{7})* & (.{11})*", 3, "intersection")
    assert "the intersection '(.{7})* & (.{11})*' at position 3" in str(err)
    assert "Simplify its operands" in str(err)


@pytest.mark.parametrize("bad", [0, -1, True, 2.5, "100", None])
def test_max_states_must_be_a_positive_int(bad: object) -> None:
    with pytest.raises(AutomataError, match=rf"Invalid max_states {bad!r}: expected a positive"):
        compile_regex("l", LR, max_states=bad)


def test_the_error_is_an_automata_error_and_pickles() -> None:
    err = _limit_error(".* l .{20}", max_states=100)
    assert isinstance(err, AutomataError) and isinstance(err, ValueError)
    copy = pickle.loads(pickle.dumps(err))
    assert str(copy) == str(err)
    assert (copy.states, copy.limit, copy.part, copy.position) == (101, 100, ".{20}", 5)


# -------------------------------------------------- counted repeats and NFAs


def test_nested_counted_repeats_fold_into_one() -> None:
    dfa = compile_regex("(l{0,200}){0,200}", LR)  # l{0,40000}
    assert dfa.num_states == 40_002  # 40001 counts and the dead state
    assert dfa.accepts(["l"] * 40_000) and not dfa.accepts(["l"] * 40_001)
    assert dfa.accepts([]) and not dfa.accepts(["r"])


def test_nested_counted_repeats_past_the_nfa_limit_fail_before_building() -> None:
    err = _limit_error("(l{0,200}){0,200}", max_states=1000)
    assert (err.stage, err.limit) == ("NFA", NFA_STATES_PER_STATE * 1000)
    assert err.states > err.limit
    assert (err.part, err.position) == ("(l{0,200}){0,200}", 0)
    assert f"expands to about {err.states} NFA states, more than the 20000" in str(err)


def test_repeats_that_cannot_fold_hit_the_nfa_limit() -> None:
    err = _limit_error("n (l r{1000}){1000}", BREAKOUT)
    assert err.stage == "NFA" and err.limit == NFA_STATES_PER_STATE * DEFAULT_MAX_STATES
    assert (err.part, err.position) == ("(l r{1000}){1000}", 2)
    err = _limit_error("((l{200}){200}){200}")  # folds to l{8000000}: still far too many
    assert err.states > 8_000_000 and err.part == "((l{200}){200}){200}"


def _lengths(dfa, up_to: int) -> set[int]:
    return {n for n in range(up_to + 1) if dfa.accepts(["l"] * n)}


@pytest.mark.parametrize("inner", [(0, 0), (0, 1), (1, 1), (0, 2), (1, 3), (2, 2), (2, 3),
                                   (3, 4), (0, None), (1, None), (2, None), (3, None)])
def test_folding_keeps_the_language(inner: tuple[int, int | None]) -> None:
    """(l{a,b}){c,d} against the definition: l^j for j in the union of [k a, k b]."""
    a, b = inner
    up_to = 30
    outer = [(c, d) for c in range(4) for d in range(c, c + 4)] + [(c, None) for c in range(4)]
    for c, d in outer:
        inner_text = f"l{{{a},}}" if b is None else f"l{{{a},{b}}}"
        outer_text = f"{{{c},}}" if d is None else f"{{{c},{d}}}"
        pattern = f"({inner_text}){outer_text}"
        expected = {
            j
            for k in range(c, (up_to if d is None else d) + 1)
            for j in range(k * a, ((up_to if k else 0) if b is None else k * b) + 1)
            if j <= up_to
        }
        assert _lengths(compile_regex(pattern, LR), up_to) == expected, pattern


# --------------------------------------------------------- long patterns


def test_a_long_concatenation_compiles_to_a_chain() -> None:
    word = ["l", "r", "r"] * 10_000
    dfa = compile_regex(" ".join(word), LR)
    assert dfa.num_states == len(word) + 2
    assert dfa.accepts(word)
    assert not dfa.accepts(word[:-1]) and not dfa.accepts(word + ["l"])
    assert dfa.is_minimal()


def test_a_suffix_pattern_deep_in_a_long_concatenation() -> None:
    tail = ["l", "r"] * 5_000
    dfa = compile_regex(".* r r " + " ".join(tail), LR)
    assert dfa.num_states == len(tail) + 3
    assert dfa.accepts(["l", "r", "r"] + tail)
    assert not dfa.accepts(["r", "r"] + tail[:-1])


def test_a_megabyte_pattern_ends_in_a_limit_error() -> None:
    pattern = "l " * 500_000  # 1 MB
    err = _limit_error(pattern, max_states=1000)
    assert err.stage == "NFA" and err.states > 1_000_000 and err.part is None
    message = str(err)
    assert "(1000000 characters)" in message and len(message) < 600


def test_a_long_pattern_within_the_nfa_limit_stops_at_the_dfa_limit() -> None:
    pattern = "l r " * 25_000  # 100 KB: 100,000 NFA states, a chain of 50,002 DFA states
    err = _limit_error(pattern, max_states=10_000)
    assert (err.stage, err.states, err.limit, err.part) == ("DFA", 10_001, 10_000, None)
    assert "(100000 characters)" in str(err)


def test_copies_of_a_large_complement_count_towards_the_nfa_limit() -> None:
    # The pattern under "~" is short, but its DFA has 2**7 states, copied 400 times.
    assert compile_regex("~(.* l .{6})", LR).num_states == 128
    err = _limit_error("(~(.* l .{6})){400}", max_states=1000)
    assert err.stage == "NFA" and err.limit == 20_000 < err.states
    assert (err.part, err.position) == ("(~(.* l .{6})){400}", 0)


def test_a_suffix_of_ten_thousand_repeats() -> None:
    # Every DFA state holds up to 10,000 NFA states: read by shifts, not one by one.
    dfa = compile_regex(".* l{10000}", LR)
    assert dfa.num_states == 10_001
    assert dfa.accepts(["r", "l"] + ["l"] * 9_999)
    assert not dfa.accepts(["l"] * 9_999 + ["r"])
