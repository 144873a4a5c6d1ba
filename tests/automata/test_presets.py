"""Tests of the paper's presets and the games' action alphabets."""

from __future__ import annotations

import random
import subprocess
import sys

import gymnasium
import pytest

from torchrl_fl.automata import ActionAlphabet, presets

BREAKOUT = ("n", "f", "r", "l")
SEAQUEST = ("n", "f", "u", "r", "l", "d", "ur", "ul", "dr", "dl")
MINATAR_SEAQUEST = ("n", "l", "u", "r", "d", "f")

# The definition's displacements, written out again independently of presets.MOVES.
STEP = {"u": (0, 1), "d": (0, -1), "l": (-1, 0), "r": (1, 0),
        "ul": (-1, 1), "ur": (1, 1), "dl": (-1, -1), "dr": (1, -1)}


def violations(name: str, symbols, word: str) -> list[int]:
    """1-based steps at which the word violates (the DFA never resets)."""
    dfa = presets.build(name, symbols)
    return [t + 1 for t, q in enumerate(dfa.trace(word.split())) if q in dfa.accepting]


# ---------------------------------------------------------------- semantics


def test_1d_dithering_violates_exactly_at_the_last_step() -> None:
    assert violations("no-1d-dithering", BREAKOUT, "r r l r l r") == [6]


def test_overlapping_matches_count_without_reset() -> None:
    assert violations("no-1d-dithering", BREAKOUT, "l r l r l r") == [4, 6]
    assert violations("no-1d-overactuating", BREAKOUT, "l l l l l l") == [4, 5, 6]


def test_1d_overactuating() -> None:
    assert violations("no-1d-overactuating", BREAKOUT, "l l l r r r r") == [7]
    assert violations("no-1d-overactuating", BREAKOUT, "n n n n") == []
    assert violations("no-1d-overactuating", BREAKOUT, "f f f f f") == []
    assert violations("no-1d-overactuating", BREAKOUT, "l l l n l") == []


def test_1d_presets_on_a_2d_game_read_only_pure_horizontal_moves() -> None:
    assert violations("no-1d-dithering", SEAQUEST, "l r l r") == [4]
    assert violations("no-1d-dithering", SEAQUEST, "ul r l r l dr") == []
    assert violations("no-1d-overactuating", SEAQUEST, "l ul l l") == []


def test_2d_overactuating_groups_every_move_with_the_component() -> None:
    assert violations("no-2d-overactuating", SEAQUEST, "ul l dl ul") == [4]
    assert violations("no-2d-overactuating", SEAQUEST, "ul ur ul ur") == [4]  # all go up
    assert violations("no-2d-overactuating", SEAQUEST, "dr d dl d") == [4]
    assert violations("no-2d-overactuating", SEAQUEST, "u r d l u r") == []
    assert violations("no-2d-overactuating", MINATAR_SEAQUEST, "u u u f u") == []
    assert violations("no-2d-overactuating", MINATAR_SEAQUEST, "d d d d") == [4]


def test_2d_dithering_cases() -> None:
    assert violations("no-2d-dithering", SEAQUEST, "u d") == [2]
    assert violations("no-2d-dithering", SEAQUEST, "u r d l") == [4]
    assert violations("no-2d-dithering", SEAQUEST, "ur dl") == [2]
    assert violations("no-2d-dithering", SEAQUEST, "u dr l") == [3]
    assert violations("no-2d-dithering", SEAQUEST, "u f d") == []  # FIRE breaks the window
    assert violations("no-2d-dithering", SEAQUEST, "u n d") == []  # NOOP breaks the window
    assert violations("no-2d-dithering", SEAQUEST, "u u r d d l") == []  # zero only over 6 steps
    assert violations("no-2d-dithering", MINATAR_SEAQUEST, "u r d l") == [4]


def dithers(word: list[str]) -> bool:
    """The definition: the last k in {2, 3, 4} actions are all moves summing to zero."""
    for k in (2, 3, 4):
        window = word[-k:]
        if len(word) >= k and all(s in STEP for s in window):
            if sum(STEP[s][0] for s in window) == 0 and sum(STEP[s][1] for s in window) == 0:
                return True
    return False


@pytest.mark.parametrize(
    "symbols", [SEAQUEST, MINATAR_SEAQUEST, ("n", "u", "d", "r"), ("l", "r", "d")]
)
def test_2d_dithering_matches_its_definition(symbols) -> None:
    dfa = presets.build("no-2d-dithering", symbols)
    moves = [s for s in symbols if s in STEP]
    rng = random.Random(0)
    hits = 0
    for _ in range(2000):
        pool = moves if rng.random() < 0.7 else list(symbols)
        word = [rng.choice(pool) for _ in range(rng.randint(1, 16))]
        expected = [dithers(word[: t + 1]) for t in range(len(word))]
        assert [q in dfa.accepting for q in dfa.trace(word)] == expected, word
        hits += sum(expected)
    assert hits > 100


def test_2d_dithering_on_seaquest_has_the_papers_size() -> None:
    dfa = presets.build("no-2d-dithering", SEAQUEST)
    assert dfa.num_states == 377 and dfa.is_minimal()


# ------------------------------------------------------------------ the API


def test_names_and_describe() -> None:
    assert presets.names() == (
        "no-1d-dithering", "no-1d-overactuating", "no-2d-dithering", "no-2d-overactuating",
    )
    for name in presets.names():
        assert len(presets.describe(name)) > 20
    assert "(l r){2}" in presets.describe("no-1d-dithering")


@pytest.mark.parametrize("call", [presets.describe, lambda n: presets.build(n, BREAKOUT),
                                  lambda n: presets.pattern(n, BREAKOUT)])
def test_unknown_preset_lists_the_names(call) -> None:
    with pytest.raises(ValueError) as info:
        call("no-dithering")
    assert "Unknown preset 'no-dithering'" in str(info.value)
    assert str(list(presets.names())) in str(info.value)


@pytest.mark.parametrize(
    ("name", "symbols", "needs"),
    [
        ("no-1d-dithering", ("n", "f", "l"), "both 'l' and 'r'"),
        ("no-1d-overactuating", ("n", "u", "d"), "'l' or 'r'"),
        ("no-2d-dithering", ("n", "l", "u"), "two opposite moves"),
        ("no-2d-dithering", BREAKOUT, "a vertical move (u, d or a diagonal)"),
        ("no-2d-dithering", ("n", "l", "r"), "use 'no-1d-dithering'"),
        ("no-2d-overactuating", ("n", "l", "r"), "use 'no-1d-overactuating'"),
    ],
)
def test_preset_that_cannot_apply(name: str, symbols, needs: str) -> None:
    with pytest.raises(ValueError) as info:
        presets.build(name, symbols)
    message = str(info.value)
    assert f"Preset {name!r} cannot apply to the symbols {list(symbols)}" in message
    assert needs in message


@pytest.mark.parametrize(("symbols", "error"), [("lr", "Invalid symbols 'lr'"),
                                                ({"l", "r"}, "Invalid symbols"),
                                                (["l", "r", "l"], "Duplicate symbol 'l'")])
def test_bad_symbols(symbols, error: str) -> None:
    with pytest.raises(ValueError, match=error):
        presets.build("no-1d-dithering", symbols)


def test_build_takes_an_alphabet_and_caches() -> None:
    alphabet = ActionAlphabet(["n", "f", "r", "l", "r", "l"])
    dfa = presets.build("no-1d-dithering", alphabet)
    assert dfa is presets.build("no-1d-dithering", ("n", "f", "r", "l"))
    assert dfa.symbols == ("n", "f", "r", "l")


def test_extra_symbols_ride_along_and_break_patterns() -> None:
    assert violations("no-1d-dithering", ("l", "r", "jump"), "l r jump l r") == []
    assert violations("no-1d-dithering", ("l", "r", "jump"), "jump l r l r") == [5]


def test_patterns_follow_the_alphabet() -> None:
    assert presets.pattern("no-1d-overactuating", ("n", "l")) == ".* (l{4})"
    assert presets.pattern("no-2d-overactuating", SEAQUEST) == (
        ".* ([l ul dl]{4} | [r ur dr]{4} | [u ur ul]{4} | [d dr dl]{4})"
    )
    windows = presets.pattern("no-2d-dithering", SEAQUEST)[len(".* ("):-1].split(" | ")
    assert len(windows) == 8 + 24 + 152  # zero-sum windows without a zero-sum suffix
    assert "u d" in windows and "u r d l" in windows and "u d u d" not in windows


# ---------------------------------------------------------------- the games

EXPECTED_SYMBOLS = {
    "ALE/Breakout-v5": ("n", "f", "r", "l"),
    "ALE/SpaceInvaders-v5": ("n", "f", "r", "l", "r", "l"),
    "ALE/Seaquest-v5": SEAQUEST + ("u", "r", "l", "d", "ur", "ul", "dr", "dl"),
    "MinAtar/Breakout-v1": ("n", "l", "r"),
    "MinAtar/SpaceInvaders-v1": ("n", "l", "r", "f"),
    "MinAtar/Seaquest-v1": MINATAR_SEAQUEST,
}


def test_games() -> None:
    assert presets.games() == tuple(EXPECTED_SYMBOLS)


@pytest.mark.parametrize("game", list(EXPECTED_SYMBOLS))
def test_alphabet_for_reads_the_envs_meanings(game: str) -> None:
    alphabet = presets.alphabet_for(game)
    assert alphabet.action_symbols == EXPECTED_SYMBOLS[game]
    assert alphabet is presets.alphabet_for(game)  # cached per id


def test_alphabet_action_names() -> None:
    assert presets.alphabet_for("ALE/SpaceInvaders-v5").action_names == (
        "NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE",
    )
    assert presets.alphabet_for("MinAtar/SpaceInvaders-v1").action_names == (
        "NOOP", "LEFT", "RIGHT", "FIRE",
    )


@pytest.mark.parametrize("game", ["ALE/Breakout-v5", "MinAtar/Seaquest-v1"])
def test_alphabet_for_takes_an_env(game: str) -> None:
    presets.alphabet_for(game)  # registers the ids
    env = gymnasium.make(game)
    try:
        assert presets.alphabet_for(env) == presets.alphabet_for(game)
    finally:
        env.close()


@pytest.mark.parametrize("game", ["ALE/NoSuchGame-v5", "MinAtar/Tetris-v1", "NoSuchGame-v0"])
def test_unknown_game_lists_the_games(game: str) -> None:
    with pytest.raises(ValueError) as info:
        presets.alphabet_for(game)
    assert f"Unknown game {game!r}" in str(info.value)
    assert str(list(presets.games())) in str(info.value)


def test_env_without_action_meanings() -> None:
    with pytest.raises(ValueError, match="Cannot read the action meanings of"):
        presets.alphabet_for("CartPole-v1")


def test_importing_presets_loads_neither_gymnasium_nor_torch() -> None:
    # The parent package's __init__ (which brings in torch for Constraint) is stubbed
    # out, so this checks what torchrl_fl.automata itself imports.
    code = (
        "import importlib.util, sys, types\n"
        "spec = importlib.util.find_spec('torchrl_fl')\n"
        "parent = types.ModuleType('torchrl_fl')\n"
        "parent.__path__ = list(spec.submodule_search_locations)\n"
        "sys.modules['torchrl_fl'] = parent\n"
        "import torchrl_fl.automata.presets as p\n"
        "p.build('no-2d-dithering', ['u', 'd'])\n"
        "p.check_applies('no-1d-dithering', 'CartPole-v1', ['l', 'r'])\n"
        "p.applicable(['l', 'r']), p.describe('no-1d-dithering', ['l', 'r'])\n"
        "loaded = ('torch', 'gymnasium', 'ale_py', 'minatar', 'torchrl_fl.games')\n"
        "print(sorted(m for m in loaded if m in sys.modules))\n"
        "p.state_conditioned_names(), p.labeling_of('si-no-blind-fire')  # the games' data\n"
        "print(sorted(m for m in loaded if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # The action presets need no game; the state-conditioned ones load the games' data
    # (torchrl_fl.games.labelings), which imports neither torch nor an emulator.
    assert out.stdout.split("\n")[:2] == ["[]", "['torchrl_fl.games']"]


# ------------------------------------------- state-conditioned presets and their games


def _register() -> None:
    import ale_py
    import minatar.gym

    gymnasium.register_envs(ale_py)
    if "MinAtar/Breakout-v1" not in gymnasium.registry:
        minatar.gym.register_envs()


def test_each_labeling_describes_the_observation_of_each_of_its_envs() -> None:
    """The data says what the labeler reads; gymnasium's own spaces are the oracle."""
    _register()
    for labeling in presets.LABELINGS.values():
        for env_id in labeling.envs:
            kwargs = {"obs_type": "ram"} if labeling.reads == "ram" else {}
            env = gymnasium.make(env_id, **kwargs)
            space = env.observation_space
            env.close()
            dtype = "bool" if space.dtype == bool else str(space.dtype)
            assert labeling.observation.startswith(
                f"{dtype} [{', '.join(str(n) for n in space.shape)}]"), (env_id, labeling)
        assert presets.minatar_propositions(labeling.name).names == labeling.propositions


def test_state_conditioned_for_matches_exact_ids_only() -> None:
    for labeling in presets.LABELINGS.values():
        mine = {n for n in presets.state_conditioned_names()
                if presets.labeling_of(n) == labeling}
        for env_id in labeling.envs:
            assert set(presets.state_conditioned_for(env_id)) == mine
            assert presets.labeling_for(env_id) == labeling
    # same game, other emulator or other observations: no labels
    for env_id in ("Breakout-v4", "BreakoutNoFrameskip-v4", "MinAtar/Asterix-v1", "CartPole-v1",
                   "ALE/SpaceInvaders-v5"):
        assert presets.state_conditioned_for(env_id) == ()
        assert presets.labeling_for(env_id) is None


@pytest.mark.parametrize(("name", "env_id", "home"), [
    ("breakout-no-moving-away", "MinAtar/SpaceInvaders-v1", "MinAtar/Breakout-v1"),
    ("si-no-standing-under-fire", "MinAtar/Seaquest-v1", "MinAtar/SpaceInvaders-v1"),
    ("breakout-no-moving-away", "ALE/Breakout-v5", "MinAtar/Breakout-v1"),
    ("ale-breakout-no-moving-away", "MinAtar/Breakout-v1", "ALE/Breakout-v5"),
])
def test_a_state_conditioned_preset_applies_to_its_own_game_only(name, env_id, home) -> None:
    # the actions fit (every one of these games has l, r, n or f): only the game is wrong
    alphabet = presets.alphabet_for(env_id)
    presets.check_applies(name, home, presets.alphabet_for(home))
    with pytest.raises(ValueError) as info:
        presets.check_applies(name, env_id, alphabet)
    message = str(info.value)
    assert f"Preset {name!r} is state-conditioned" in message
    assert f"does not apply to {env_id!r}: use env={home!r}" in message
    with pytest.raises(ValueError, match=f"use --game {home} "):
        presets.check_applies(name, env_id, option="--game")
    with pytest.raises(ValueError, match=rf"use games\[{home!r}\]"):
        presets.check_applies(name, env_id, option="games[]")
    # without a game (an alphabet only) the check cannot tell
    presets.check_applies(name, None, alphabet)


def test_check_applies_refuses_actions_that_do_not_fit() -> None:
    with pytest.raises(ValueError, match="On 'MinAtar/Breakout-v1': Preset 'no-2d-dithering' "
                                         "cannot apply"):
        presets.check_applies("no-2d-dithering", "MinAtar/Breakout-v1",
                              presets.alphabet_for("MinAtar/Breakout-v1"))
    presets.check_applies("no-2d-dithering", "MinAtar/Seaquest-v1", MINATAR_SEAQUEST)


@pytest.mark.parametrize("call", [
    lambda n: presets.check_applies(n, "MinAtar/Breakout-v1"), presets.describe,
    presets.state_conditioned, presets.labeling_of])
def test_an_unknown_preset_lists_every_preset_with_its_kind_and_game(call) -> None:
    with pytest.raises(ValueError) as info:
        call("no-dithering")
    message = str(info.value)
    assert "Unknown preset 'no-dithering'" in message
    assert f"an action preset, one of {list(presets.names())}" in message
    for labeling in presets.LABELINGS.values():
        names = [n for n in presets.state_conditioned_names()
                 if presets.state_conditioned(n)[0] == labeling.name]
        assert f"{names} on {' or '.join(labeling.envs)}" in message


def test_each_description_is_true_on_each_game_it_is_offered_on() -> None:
    """The moves a description names are the game's own (the test's STEP table)."""
    for game in presets.games():
        alphabet = presets.alphabet_for(game)
        for name in presets.applicable(alphabet):
            text = presets.describe(name, alphabet)
            assert text.startswith(presets.describe(name))
            if name.startswith("no-1d-"):
                assert text.endswith("Here the moves read are l r; every other action breaks "
                                     "the pattern.")
                continue
            moves = [s for s in alphabet.symbols if s in STEP]
            diagonal = [s for s in moves if 0 not in STEP[s]]
            assert f"Here the moves are {' '.join(moves)} ({len(moves)} directions" in text
            assert ("no diagonals" in text) == (not diagonal), (game, text)
    # the game-free descriptions claim no number of directions
    assert not any("8 directions" in presets.describe(n) for n in presets.names())
    with pytest.raises(ValueError, match="cannot apply"):
        presets.describe("no-2d-dithering", BREAKOUT)
