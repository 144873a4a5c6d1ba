"""Constraints over state-conditioned DFAs, and action-only tables unchanged by them."""

from __future__ import annotations

import hashlib
import re

import pytest
import torch

from torchrl_fl import Constraint
from torchrl_fl.automata import AutomataError, Propositions, presets

# Hashes of every table of the action-only presets before state-conditioned constraints
# existed (computed with the code of commit bed2fa2, penalty -10).
_TABLE_HASHES = {
    ("breakout", "no-1d-dithering"): "f46385da21bf44ba",
    ("breakout", "no-1d-overactuating"): "432622375b502d93",
    ("minatar", "no-1d-dithering"): "1fda36dbfde235b7",
    ("minatar", "no-1d-overactuating"): "181d7e9772db6c5d",
    ("minatar", "no-2d-dithering"): "9ea616db755e1114",
    ("minatar", "no-2d-overactuating"): "f24b7f0903b118a7",
    ("seaquest", "no-1d-dithering"): "f89c54ce9357e27c",
    ("seaquest", "no-1d-overactuating"): "e5f6bacaa4af82d6",
    ("seaquest", "no-2d-dithering"): "5b0d7feded76a6a3",
    ("seaquest", "no-2d-overactuating"): "2bde2ab631750991",
}
_ALPHABETS = {
    "breakout": ["n", "f", "r", "l"],
    "minatar": ["n", "l", "u", "r", "d", "f"],
    "seaquest": ["n", "f", "u", "r", "l", "d", "ur", "ul", "dr", "dl"],
}
_TABLES = ["transition_table", "violation_table", "accepting_mask", "penalty_table",
           "severity_table", "mask_table", "mask_fallback"]


@pytest.mark.parametrize("game, name", sorted(_TABLE_HASHES))
def test_action_only_tables_are_unchanged(game, name):
    c = Constraint.from_preset(name, alphabet=_ALPHABETS[game], penalty=-10.0)
    h = hashlib.sha256()
    for table in _TABLES:
        t = getattr(c, table)
        h.update(table.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes())
    for lookahead in (True, False):
        for fallback in (True, False):
            h.update(c.allowed_table(lookahead, fallback).numpy().tobytes())
    assert h.hexdigest()[:16] == _TABLE_HASHES[game, name]


def test_state_conditioned_tables_per_state_label_and_action():
    props = Propositions(["x"])
    c = Constraint.from_regex("c", ".* n<x> <x>", ["n", "f"], propositions=props, penalty=-2.0)
    assert c.is_state_conditioned and c.num_labels == 2 and c.used_propositions == ("x",)
    assert c.transition_table.shape == (c.num_states, 2, 2)
    start = c.start
    # one step: nothing violates from the start; lookahead: no NOOP under x
    assert c.allowed_table(lookahead=False)[start].tolist() == [[True, True], [True, True]]
    assert c.allowed_table()[start].tolist() == [[True, True], [False, True]]
    after = int(c.transition_table[start, 1, 0])  # n under x
    assert c.violation_table[after].tolist() == [[False, False], [True, True]]
    assert c.severity_table[after, 1].tolist() == [2.0, 2.0]
    # every action violates under x there: the mask falls back to the one-step row (empty),
    # then to all actions
    assert c.mask_fallback[after].tolist() == [0, 2]


def test_a_pattern_with_no_guard_gives_the_action_only_constraint():
    c = Constraint.from_regex("c", ".* (l r){2}", ["l", "r"], propositions=Propositions(["x"]))
    assert not c.is_state_conditioned and c.transition_table.shape == (5, 2)


def test_state_conditioned_constraint_moves_and_reprs():
    c = Constraint.from_preset("si-no-blind-fire", alphabet=["n", "l", "r", "f"])
    assert "labels=['alien-above']" in repr(c)
    assert c.to("cpu").mask_table.dtype == torch.bool


def test_every_state_conditioned_preset_builds_for_its_game():
    games = {"breakout": "MinAtar/Breakout-v1", "space_invaders": "MinAtar/SpaceInvaders-v1",
             "seaquest": "MinAtar/Seaquest-v1", "ale_breakout": "ALE/Breakout-v5",
             "reacher": "Reacher-v5"}
    for name in presets.state_conditioned_names():
        game, pattern, why = presets.state_conditioned(name)
        c = Constraint.from_preset(name, env=games[game])
        assert c.is_state_conditioned and why and c.dfa.dfa.is_minimal()
        if c.num_actions == 1:
            # reacher-revisit reads no action (one cell): the labels alone decide, and an
            # adversarial label sequence always revisits, so no state is winning
            assert not c.dfa.winning_states()
        else:
            # the start state is winning: the agent can always keep these constraints
            assert c.start in c.dfa.winning_states()


def test_unknown_state_conditioned_preset_lists_them():
    with pytest.raises(AutomataError, match="si-no-blind-fire"):
        presets.state_conditioned("si-no-fire")


def test_many_to_one_action_symbols_share_their_columns():
    # ALE Space Invaders: RIGHTFIRE and LEFTFIRE are the symbols of RIGHT and LEFT
    c = Constraint.from_regex("c", ".* r<x> l", ["n", "f", "r", "l", "r", "l"],
                              propositions=Propositions(["x"]))
    t = c.transition_table
    assert torch.equal(t[..., 2], t[..., 4]) and torch.equal(t[..., 3], t[..., 5])
    after = int(t[c.start, 1, 4])  # RIGHTFIRE under x
    assert c.violation_table[after, :, 5].tolist() == [True, True]  # then LEFTFIRE
    assert not c.violation_table[int(t[c.start, 0, 4]), :, 5].any()  # not after r without x


def _gym(env_id):
    from tests.transforms._helpers import make_gym

    return make_gym(env_id)


@pytest.mark.parametrize(("preset", "env_id", "home"), [
    ("breakout-no-moving-away", "MinAtar/SpaceInvaders-v1", "MinAtar/Breakout-v1"),
    ("si-no-standing-under-fire", "MinAtar/Seaquest-v1", "MinAtar/SpaceInvaders-v1"),
    ("breakout-no-moving-away", "ALE/Breakout-v5", "MinAtar/Breakout-v1"),
])
def test_from_preset_refuses_another_games_state_conditioned_preset(preset, env_id, home):
    # the actions fit: the preset's own pattern compiles over this game's alphabet
    alphabet = presets.alphabet_for(env_id)
    assert presets.build_state_conditioned(preset, alphabet.symbols).num_states > 1
    expected = f"does not apply to {env_id!r}: use env={home!r}"
    torchrl_env = _gym(env_id)
    for env in (env_id, torchrl_env, torchrl_env._env):  # an id, a TorchRL env, a gymnasium env
        with pytest.raises(AutomataError, match=re.escape(expected)):
            Constraint.from_preset(preset, env=env)
    assert Constraint.from_preset(preset, env=home).is_state_conditioned
    # an alphabet alone names no game: the constraint is built (the Labeler checks the frames)
    assert Constraint.from_preset(preset, alphabet=alphabet).is_state_conditioned


def test_from_preset_with_an_unknown_name_lists_every_preset_by_kind_and_game():
    with pytest.raises(AutomataError) as info:
        Constraint.from_preset("no-blind-fire", env="MinAtar/SpaceInvaders-v1")
    message = str(info.value)
    assert message.startswith("Unknown preset 'no-blind-fire'")
    assert f"an action preset, one of {list(presets.names())}" in message
    for name in presets.state_conditioned_names():
        labeling = presets.labeling_of(name)
        assert name in message and " or ".join(labeling.envs) in message
    assert "state-conditioned preset, each on its game only" in message
