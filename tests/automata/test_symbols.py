"""One check of symbol sequences: every entry point gives the same error for the same input."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_fl.automata import DFA, ActionAlphabet, AlphabetError, compile_regex, presets
from torchrl_fl.automata.alphabet import check_symbols

# Each entry point that takes the distinct symbols of an automaton.
ENTRY_POINTS = {
    "check_symbols": check_symbols,
    "compile_regex": lambda symbols: compile_regex("l", symbols),
    "DFA": lambda symbols: DFA(symbols=symbols, transitions=np.zeros((1, 2), dtype=np.int64),
                               start=0, accepting=[0]),
    "presets.pattern": lambda symbols: presets.pattern("no-1d-dithering", symbols),
    "presets.build": lambda symbols: presets.build("no-1d-dithering", symbols),
}

BAD = [
    ("lr", r"^Invalid symbols 'lr': expected a sequence of symbol names"),
    ({"l", "r"}, r"^Invalid symbols \{.*\}: expected a sequence of symbol names"),
    ([], r"^Invalid symbols \[\]: expected at least one symbol\.$"),
    (["l", "l"], r"^Duplicate symbol 'l' at positions 0 and 1 of \['l', 'l'\]"),
    (["l", "up left"], r"^Invalid symbol 'up left': expected a non-empty string"),
    (["l", 3], r"^Invalid symbol 3: expected a non-empty string"),
]


@pytest.mark.parametrize("entry", sorted(ENTRY_POINTS))
@pytest.mark.parametrize(("symbols", "match"), BAD)
def test_same_error_everywhere(entry, symbols, match):
    with pytest.raises(AlphabetError, match=match):
        ENTRY_POINTS[entry](symbols)


@pytest.mark.parametrize(("symbols", "match"), BAD[:2])
def test_constraint_alphabet_uses_the_same_check(symbols, match):
    from torchrl_fl import Constraint

    dfa = compile_regex(".* l l", ["l", "r"])
    with pytest.raises(AlphabetError, match=match.replace("symbols", "alphabet")):
        Constraint("no-ll", dfa, symbols)


def test_symbols_of_actions_may_repeat():
    assert check_symbols(["l", "r", "l"], per_action=True) == ("l", "r", "l")
    with pytest.raises(AlphabetError, match=r"^Invalid symbol of action 1 ''"):
        check_symbols(["l", ""], per_action=True)
    with pytest.raises(AlphabetError, match=r"expected at least one action\.$"):
        check_symbols([], "action_symbols", per_action=True)


def test_an_alphabet_gives_its_symbols():
    alphabet = ActionAlphabet(["n", "l", "r", "l"])
    assert check_symbols(alphabet) == ("n", "l", "r")
    assert check_symbols(alphabet, per_action=True) == ("n", "l", "r", "l")
    assert compile_regex("l", alphabet).symbols == ("n", "l", "r")
