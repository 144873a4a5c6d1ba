"""Unit tests of the regex compiler: tokens, operators, precedence, errors."""

from __future__ import annotations

import itertools

import pytest

from torchrl_fl.automata import DFA, compile_regex
from torchrl_fl.automata.alphabet import ActionAlphabet
from torchrl_fl.automata.errors import (
    AlphabetError,
    AutomataError,
    RegexSyntaxError,
    UnknownSymbolError,
)

ABC = ("a", "b", "c")
BREAKOUT = ("n", "f", "r", "l")


def language(dfa: DFA, max_len: int = 4) -> set[str]:
    """Every accepted word of length <= max_len, symbols joined by spaces."""
    return {
        " ".join(word)
        for k in range(max_len + 1)
        for word in itertools.product(dfa.symbols, repeat=k)
        if dfa.accepts(list(word))
    }


def words(*texts: str) -> set[str]:
    return set(texts)


# ----------------------------------------------------------------- semantics


@pytest.mark.parametrize(
    ("pattern", "expected"),
    [
        ("a", words("a")),
        ("a b", words("a b")),
        ("ab", words("a b")),
        ("a b*", words("a", "a b", "a b b", "a b b b")),
        ("ab*", words("a", "a b", "a b b", "a b b b")),  # binds to the last symbol
        ("(a b)*", words("", "a b", "a b a b")),
        ("a+", words("a", "a a", "a a a", "a a a a")),
        ("a?", words("", "a")),
        ("a{2}", words("a a")),
        ("a{1,2}", words("a", "a a")),
        ("a{2,}", words("a a", "a a a", "a a a a")),
        ("a{,2}", words("", "a", "a a")),
        ("a{0}", words("")),
        ("(a|b){2}", words("a a", "a b", "b a", "b b")),
        ("[a b]", words("a", "b")),
        ("[ab]", words("a", "b")),
        ("[^a b]", words("c")),
        ("[^a b c]", set()),
        (".", words("a", "b", "c")),
        ("()", words("")),
        ("( ) a", words("a")),
        ("a* & (a a)*", words("", "a a", "a a a a")),
        ("~(.*) ", set()),
        ("~(.+)", words("")),
        ("a b | c", words("a b", "c")),  # concatenation binds tighter than |
        ("a | b & b", words("a", "b")),  # & binds tighter than |
        ("a b & a .", words("a b")),  # concatenation binds tighter than &
        ("~a* & .{,1}", words("b", "c")),  # ~ applies to the repetition: ~(a*)
        ("~a b & . b", words("b b", "c b")),  # ~ binds tighter than concatenation
        ("(~a) b & .{2}", words("b b", "c b")),
        ("~~a", words("a")),
        ("a & ~a", set()),
        ("(a* | b) c{2}", words("c c", "a c c", "a a c c", "b c c")),
    ],
)
def test_operators(pattern: str, expected: set[str]) -> None:
    assert language(compile_regex(pattern, ABC)) == expected


def test_complement_is_relative_to_all_words() -> None:
    dfa = compile_regex("~a", ABC)
    everything = language(compile_regex(".*", ABC), max_len=3)
    assert language(dfa, max_len=3) == everything - {"a"}


def test_multi_character_symbols() -> None:
    symbols = ("up-left", "up", "n")
    dfa = compile_regex("up-left up{2} | n", symbols)
    assert language(dfa) == {"up-left up up", "n"}


def test_a_run_that_is_a_symbol_beats_splitting() -> None:
    assert language(compile_regex("lr", ("l", "r", "lr")), 2) == {"lr"}
    assert language(compile_regex("l r", ("l", "r", "lr")), 2) == {"l r"}


def test_runs_split_into_single_characters_not_longest_match() -> None:
    seaquest = ("n", "f", "u", "r", "l", "d", "ur", "ul", "dr", "dl")
    assert compile_regex("ulr", seaquest) == compile_regex("u l r", seaquest)
    assert compile_regex("ul r", seaquest) != compile_regex("u l r", seaquest)


def test_whitespace_only_separates() -> None:
    tight = compile_regex(".*(lr){2}", BREAKOUT)
    spaced = compile_regex("  . *\t( l\nr ) { 2 }".replace("{ 2 }", "{2}"), BREAKOUT)
    assert tight == spaced


def test_action_alphabet_gives_its_symbols() -> None:
    alphabet = ActionAlphabet(["n", "f", "r", "l", "r", "l"])
    assert compile_regex("l r", alphabet) == compile_regex("l r", ("n", "f", "r", "l"))


def test_result_is_minimal_complete_and_canonical() -> None:
    dfa = compile_regex(".*(l r){2}", BREAKOUT)
    assert dfa.symbols == BREAKOUT
    assert dfa.num_states == 5 and dfa.is_minimal()
    assert dfa.start == 0
    assert dfa.transitions.tolist() == [[0, 0, 0, 1], [0, 0, 2, 1], [0, 0, 0, 3], [0, 0, 4, 1],
                                        [0, 0, 0, 3]]
    assert dfa.accepting == frozenset({4})


@pytest.mark.parametrize(
    "variants",
    [
        (".*(lr){2}", ".* l r l r", "(.)* (l r l r)", "[n f r l]* l r (l r)", ".*(l r){2} & .*"),
        ("(l|r)*l", "(r* l)+", "[l r]* l", "~(~([lr]* l))"),
        ("[^n f]", "l | r", "[r l]", ". & ~[n f]"),
        ("l+", "l l*", "l* l", "l{1,}", "(l | l l)+"),
        ("()", "(()())*", "l{0}", "~(.+)"),
        ("[^n f r l]", "l & r", "~(.*)"),
    ],
)
def test_same_language_same_table(variants: tuple[str, ...]) -> None:
    dfas = [compile_regex(p, BREAKOUT) for p in variants]
    tables = {(d.transitions.tobytes(), d.start, d.accepting) for d in dfas}
    assert len(tables) == 1, variants
    assert all(d == dfas[0] for d in dfas)


def test_interchangeable_symbols_share_columns_and_numbering_stays_canonical() -> None:
    symbols = ("n", "l", "f", "r", "u")  # n, f and u play the same part in the pattern
    dfa = compile_regex(".* l ~(r .) & .* l [n f u] r", symbols)
    assert dfa == dfa.minimize()
    columns = dfa.transitions.T.tolist()
    assert columns[0] == columns[2] == columns[4] != columns[1]
    assert dfa.accepts("n l f r".split()) and not dfa.accepts("n l r r".split())


def test_symbol_order_fixes_the_columns() -> None:
    a = compile_regex(".* l r", ("l", "r"))
    b = compile_regex(".* l r", ("r", "l"))
    assert a.symbols == ("l", "r") and b.symbols == ("r", "l")
    assert a.transitions.tolist() == [[1, 0], [1, 2], [1, 0]]
    assert b.transitions.tolist() == [[0, 1], [2, 1], [0, 1]]


# -------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("pattern", "position", "expected"),
    [
        ("(l r", 4, "')' to close the '(' at position 0"),
        ("((l) r", 6, "')' to close the '(' at position 0"),
        ("l r)", 3, "end of pattern (this ')' closes no '(')"),
        ("(l))", 3, "closes no '('"),
        ("*l", 0, "before '*' (nothing to repeat)"),
        ("l|+", 2, "before '+' (nothing to repeat)"),
        ("(?)", 1, "before '?' (nothing to repeat)"),
        ("{2}", 0, "before '{2}' (nothing to repeat)"),
        ("l**", 2, "no second quantifier"),
        ("l{2}?", 4, "no second quantifier"),
        ("l{3,2}", 4, "a maximum count of at least the minimum 3"),
        ("l{", 2, "a count after '{'"),
        ("l{x}", 2, "a count after '{'"),
        ("l{2", 3, "',' or '}'"),
        ("l{2,x}", 4, "a count or '}'"),
        ("l{,}", 3, "a count after '{,'"),
        ("l{2,3", 5, "'}'"),
        ("l{10001}", 2, "a count of at most 10000"),
        ("l{" + "9" * 5000 + "}", 2, "a count of at most 10000"),  # no int() of 5000 digits
        ("l{2," + "9" * 5000 + "}", 4, "a count of at most 10000"),
        ("l{" + "0" * 5000 + "123456}", 2, "a count of at most 10000"),
        ("", 0, "(the pattern is empty; '()' is the empty word)"),
        ("  \t\n ", 5, "the pattern is empty"),
        ("[]", 1, "at least one symbol in the class (empty class)"),
        ("[^]", 2, "empty class"),
        ("[l r", 4, "a symbol or ']' to close the '[' at position 0"),
        ("[l|r]", 2, "a class holds symbols only"),
        ("[.]", 1, "a class holds symbols only"),
        ("l]", 1, "this ']' closes no '['"),
        ("l ^r", 2, "'^' negates a class only right after '['"),
        ("l|", 2, "after '|'"),
        ("l r |", 5, "after '|'"),
        ("|l", 0, "before '|'"),
        ("l||r", 2, "after '|'"),
        ("(l|)", 3, "after '|'"),
        ("l&", 2, "after '&'"),
        ("&l", 0, "before '&'"),
        ("~", 1, "after '~'"),
        ("~*", 1, "after '~'"),
        ("l $", 2, "a symbol, an operator"),
        ("l,r", 1, "a symbol, an operator"),
        ("(" * 101 + ")" * 101, 100, "at most 100 nested groups"),
        ("~" * 101 + "l", 100, "at most 100 nested groups"),
    ],
)
def test_syntax_errors(pattern: str, position: int, expected: str) -> None:
    with pytest.raises(RegexSyntaxError) as info:
        compile_regex(pattern, BREAKOUT)
    err = info.value
    assert err.position == position
    assert err.pattern == pattern
    assert expected in err.expected
    message = str(err)
    assert f"position {position}" in message
    text, caret = message.splitlines()[-2:]
    if len(pattern) <= 120:
        shown = "".join(" " if c.isspace() else c for c in pattern)  # tabs, newlines: blanks
        assert (text, caret) == (f"  {shown}", "  " + " " * position + "^")
    else:  # an excerpt of a long pattern, the caret still under the bad character
        column = caret.index("^")
        assert caret == " " * column + "^" and len(text) < 140
        assert text[column:].startswith(pattern[position : position + 20].rstrip())


def test_a_long_pattern_is_cut_in_the_message() -> None:
    pattern = "l " * 50_000 + ")"
    with pytest.raises(RegexSyntaxError) as info:
        compile_regex(pattern, BREAKOUT)
    assert info.value.position == 100_000 and info.value.pattern == pattern
    text, caret = str(info.value).splitlines()[-2:]
    assert text == "  ..." + pattern[-61:] and caret == " " * (len(text) - 1) + "^"
    assert len(str(info.value)) < 400


def test_leading_zeros_do_not_count_towards_the_digit_limit() -> None:
    assert compile_regex("l{" + "0" * 5000 + "2}", BREAKOUT) == compile_regex("l l", BREAKOUT)


def test_deep_but_allowed_nesting_compiles() -> None:
    assert compile_regex("(" * 100 + "l" + ")" * 100, BREAKOUT).accepts(["l"])


@pytest.mark.parametrize(
    ("pattern", "symbol", "position"),
    [("l x r", "x", 2), ("lrx", "lrx", 0), ("n (up-left)*", "up-left", 3), ("[l q]", "q", 3)],
)
def test_unknown_symbol_names_it_and_lists_the_alphabet(
    pattern: str, symbol: str, position: int
) -> None:
    with pytest.raises(UnknownSymbolError) as info:
        compile_regex(pattern, BREAKOUT)
    err = info.value
    assert (err.symbol, err.position, err.alphabet) == (symbol, position, BREAKOUT)
    assert f"Unknown symbol {symbol!r} at position {position}" in str(err)
    assert "['n', 'f', 'r', 'l']" in str(err)
    assert str(err).splitlines()[-1] == "  " + " " * position + "^"


@pytest.mark.parametrize(
    ("symbols", "message"),
    [
        ([], "expected at least one symbol"),
        ("lr", "expected a sequence of symbol names"),
        ({"l", "r"}, "expected a sequence of symbol names"),
        (["l", "r", "l"], "Duplicate symbol 'l'"),
        (["l", "up left"], "'up left'"),
        (["l", ""], "''"),
    ],
)
def test_bad_symbols(symbols: object, message: str) -> None:
    with pytest.raises(AlphabetError, match=message.replace("(", r"\(")):
        compile_regex("l", symbols)


def test_pattern_must_be_a_string() -> None:
    with pytest.raises(AutomataError, match="Invalid pattern None: expected a str"):
        compile_regex(None, BREAKOUT)


def test_explosive_repeats_are_refused() -> None:
    with pytest.raises(AutomataError, match=r"expands to about \d+ NFA states"):
        compile_regex("((l{200}){200}){200}", BREAKOUT)


def test_errors_are_value_errors() -> None:
    for pattern in ("(", "x"):
        with pytest.raises(ValueError):
            compile_regex(pattern, BREAKOUT)
