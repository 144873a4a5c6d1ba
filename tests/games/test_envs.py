"""The games' env ids, emulators and alphabets (torchrl_fl.games.envs)."""

from __future__ import annotations

import gymnasium
import pytest

from torchrl_fl import TorchrlFLError
from torchrl_fl.automata import presets
from torchrl_fl.games import envs


@pytest.mark.parametrize("game", envs.games())
def test_the_kept_action_meanings_are_the_envs_own(game):
    # The alphabets of the paper's games are data; the env, made, must say the same.
    envs.register_envs_for(game)
    env = gymnasium.make(game)
    try:
        assert envs.alphabet_for(env) == envs.alphabet_for(game)
    finally:
        env.close()
    unwrapped = env.unwrapped
    if game.startswith("ALE/"):
        assert tuple(unwrapped.get_action_meanings()) == envs.ACTION_MEANINGS[game]
    else:
        action_map = unwrapped.game.env.action_map
        assert tuple(action_map[int(a)] for a in unwrapped.action_set) == envs.ACTION_MEANINGS[
            game]


def test_another_ale_id_is_read_from_its_env():
    assert envs.alphabet_for("ALE/Pong-v5").action_symbols == ("n", "f", "r", "l", "r", "l")


def test_the_presets_names_are_the_games_own():
    # Reachable as before from automata.presets, loaded from torchrl_fl.games.
    from torchrl_fl.games import labelings

    assert presets.alphabet_for is envs.alphabet_for and presets.games is envs.games
    for name in ("LABELINGS", "Labeling", "labeling_of", "state_conditioned_names",
                 "build_state_conditioned", "MINATAR_PROPOSITIONS"):
        assert getattr(presets, name) is getattr(labelings, name)


def test_emulators_by_namespace():
    assert envs.emulator_for("ALE/Breakout-v5") == envs.Emulator("ale_py", "ale-py", "atari")
    assert envs.emulator_for("MinAtar/Seaquest-v1").extra == "minatar"
    assert envs.emulator_for("CartPole-v1") is None
    with pytest.raises(TorchrlFLError, match=r"Unknown emulator namespace 'Pong': expected one "
                                             r"of \['ALE', 'MinAtar'\]"):
        envs.require_emulator("Pong")
