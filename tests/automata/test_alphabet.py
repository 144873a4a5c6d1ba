from __future__ import annotations

import pickle

import numpy as np
import pytest

from torchrl_fl.automata.alphabet import ALE_SYMBOL_MAP, ActionAlphabet, check_symbol
from torchrl_fl.automata.errors import AlphabetError, AutomataError, UnknownSymbolError

SEAQUEST = [
    "NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPRIGHT", "UPLEFT", "DOWNRIGHT",
    "DOWNLEFT", "UPFIRE", "RIGHTFIRE", "LEFTFIRE", "DOWNFIRE", "UPRIGHTFIRE", "UPLEFTFIRE",
    "DOWNRIGHTFIRE", "DOWNLEFTFIRE",
]  # fmt: skip


def test_basic_properties():
    a = ActionAlphabet(["n", "f", "r", "l", "r", "l"])
    assert a.action_symbols == ("n", "f", "r", "l", "r", "l")
    assert a.action_names == a.action_symbols
    assert a.symbols == ("n", "f", "r", "l")
    assert a.num_actions == len(a) == 6
    assert a.num_symbols == 4
    assert a.symbol_of(4) == "r"
    assert a.actions_of("l") == (3, 5)
    assert a.actions_of("n") == (0,)
    assert a.index_of("l") == 3
    assert a.symbol_ids.dtype == np.int64
    assert a.symbol_ids.tolist() == [0, 1, 2, 3, 2, 3]


def test_symbols_first_seen_order():
    assert ActionAlphabet(["r", "l", "r", "n"]).symbols == ("r", "l", "n")


def test_multi_character_symbols():
    a = ActionAlphabet(["up-left", "down_right", "X9"])
    assert a.symbols == ("up-left", "down_right", "X9")


def test_symbol_ids_read_only():
    a = ActionAlphabet(["n", "l"])
    with pytest.raises(ValueError):
        a.symbol_ids[0] = 1
    assert a.symbol_ids.tolist() == [0, 1]


def test_action_names():
    a = ActionAlphabet(["n", "l"], ["NOOP", "LEFT"])
    assert a.action_names == ("NOOP", "LEFT")
    assert a.action_symbols == ("n", "l")


def test_from_action_meanings_space_invaders():
    a = ActionAlphabet.from_action_meanings(
        ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
    )
    assert a.action_symbols == ("n", "f", "r", "l", "r", "l")
    assert a.action_names == ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE")
    assert a.actions_of("l") == (3, 5)


def test_from_action_meanings_seaquest():
    a = ActionAlphabet.from_action_meanings(SEAQUEST)
    assert a.action_symbols == (
        "n", "f", "u", "r", "l", "d", "ur", "ul", "dr", "dl",
        "u", "r", "l", "d", "ur", "ul", "dr", "dl",
    )  # fmt: skip
    assert a.symbols == ("n", "f", "u", "r", "l", "d", "ur", "ul", "dr", "dl")
    assert a.actions_of("dl") == (9, 17)


def test_from_action_meanings_custom_map():
    a = ActionAlphabet.from_action_meanings(
        ["NOOP", "LEFT", "LEFTFIRE"], {"NOOP": "idle", "LEFT": "left"}
    )
    assert a.action_symbols == ("idle", "left", "left")


def test_default_map_contents():
    assert ALE_SYMBOL_MAP["UPLEFT"] == "ul"
    assert ALE_SYMBOL_MAP["NOOP"] == "n"
    assert len(ALE_SYMBOL_MAP) == 10


def test_from_action_meanings_unknown_meaning():
    with pytest.raises(AlphabetError, match=r"action 1 meaning 'JUMP'.*'NOOP'"):
        ActionAlphabet.from_action_meanings(["NOOP", "JUMP"])


@pytest.mark.parametrize(
    ("symbols", "match"),
    [
        ([], r"Invalid action_symbols \[\]: expected at least one action"),
        ("nflr", r"Invalid action_symbols 'nflr': expected a sequence of symbol names"),
        (["n", ""], r"Invalid symbol of action 1 '': expected a non-empty string"),
        (["n", "l r"], r"Invalid symbol of action 1 'l r'"),
        (["n", 3], r"Invalid symbol of action 1 3"),
        (["n", None], r"Invalid symbol of action 1 None"),
        (["a.b"], r"Invalid symbol of action 0 'a.b'.*letters, digits, '_' or '-'"),
    ],
)
def test_bad_symbols(symbols, match):
    with pytest.raises(AlphabetError, match=match):
        ActionAlphabet(symbols)


def test_errors_are_value_errors():
    with pytest.raises(ValueError):
        ActionAlphabet([])
    assert issubclass(AlphabetError, AutomataError)


def test_bad_names():
    with pytest.raises(AlphabetError, match=r"Got 1 action_names \['NOOP'\] for 2 actions"):
        ActionAlphabet(["n", "l"], ["NOOP"])
    with pytest.raises(AlphabetError, match=r"Invalid name '' of action 1"):
        ActionAlphabet(["n", "l"], ["NOOP", ""])


def test_unknown_symbol():
    a = ActionAlphabet(["n", "l"])
    with pytest.raises(UnknownSymbolError, match=r"Unknown symbol 'x'.*\['n', 'l'\]") as info:
        a.index_of("x")
    assert info.value.symbol == "x"
    assert info.value.alphabet == ("n", "l")
    with pytest.raises(UnknownSymbolError, match="'r'"):
        a.actions_of("r")


@pytest.mark.parametrize("action", [-1, 2, 1.0, True, "0"])
def test_bad_action(action):
    with pytest.raises(AlphabetError, match=r"Invalid action .*expected an int in \[0, 2\)"):
        ActionAlphabet(["n", "l"]).symbol_of(action)


def test_symbol_of_numpy_int():
    assert ActionAlphabet(["n", "l"]).symbol_of(np.int64(1)) == "l"


def test_equality_and_hash():
    a = ActionAlphabet(["n", "l"], ["NOOP", "LEFT"])
    b = ActionAlphabet(["n", "l"])
    c = ActionAlphabet(["l", "n"])
    assert a == b and hash(a) == hash(b)
    assert a != c
    assert len({a, b, c}) == 2
    assert a != ("n", "l")


def test_repr():
    assert repr(ActionAlphabet(["n", "l"])) == "ActionAlphabet(['n', 'l'])"
    assert repr(ActionAlphabet(["n"], ["NOOP"])) == "ActionAlphabet(['n'], action_names=['NOOP'])"


def test_pickle_roundtrip():
    a = ActionAlphabet(["n", "l", "l"], ["NOOP", "LEFT", "LEFTFIRE"])
    b = pickle.loads(pickle.dumps(a))
    assert b == a
    assert b.action_names == a.action_names
    assert not b.symbol_ids.flags.writeable


def test_check_symbol():
    assert check_symbol("up-left") == "up-left"
    with pytest.raises(AlphabetError, match=r"Invalid thing '-\?'"):
        check_symbol("-?", "thing")
