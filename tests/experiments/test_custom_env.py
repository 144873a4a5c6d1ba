"""Any discrete Gymnasium env (CartPole-v1) with action names and NAME=PATTERN constraints.

The env stack is checked step by step against Python's ``re`` on the action
string since the monitor's last reset (an oracle independent of the DFA), the
errors against what they must name, and the config against its JSON round trip.
"""

from __future__ import annotations

import json
import re

import pytest
import torch

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments import capabilities as app
from torchrl_fl.experiments.config import ConfigError, TrainConfig, constraint_spec, parse_actions
from torchrl_fl.experiments.envs import check_game, make_constraints, make_env
from torchrl_fl.experiments.game_ids import discrete_action_count, game_alphabet

GAME = "CartPole-v1"
PATTERN = ".* l r"  # Python's re reads the same language over single-letter actions


def _replay(actions: list[int], dones: list[bool]) -> list[bool]:
    """Violations by Python's ``re``: partial mode restarts after a violation and at a reset."""
    word, out = "", []
    for action, done in zip(actions, dones, strict=True):
        word += "lr"[action]
        hit = re.fullmatch(r".*lr", word) is not None
        out.append(hit)
        if hit or done:
            word = ""
    return out


@pytest.mark.parametrize("num_envs", [1, 3])
def test_the_monitor_on_cartpole_counts_what_re_counts(num_envs):
    constraints = make_constraints(GAME, [f"lr={PATTERN}"], actions=("l", "r"))
    env = make_env(GAME, constraints, seed=0, num_envs=num_envs)
    try:
        torch.manual_seed(0)
        td = env.rollout(120, break_when_any_done=False)
    finally:
        env.close()
    if num_envs == 1:
        td = td.unsqueeze(0)
    assert td["observation"].dtype == torch.float32 and td["observation"].shape[-1] == 4
    total = 0
    for row in td.unbind(0):
        actions = row["action"].tolist()
        dones = row["next", "done"].reshape(-1).tolist()
        flags = row["next", "constraints", "lr", "violation"].reshape(-1).tolist()
        assert flags == _replay(actions, dones)
        total += sum(flags)
        assert any(dones)  # episodes ended inside the rollout: resets were replayed too
    assert total > 10  # random actions alternate often


def test_the_mask_of_a_custom_regex_forbids_the_violating_action():
    constraints = make_constraints(GAME, [f"lr={PATTERN}"], actions=("l", "r"))
    env = make_env(GAME, constraints, seed=1)
    try:
        td = env.reset()
        td["action"] = torch.tensor(0)  # l: now r would complete "l r"
        td = env.step(td)["next"]
        assert td["action_mask"].tolist() == [True, False]
    finally:
        env.close()


def test_alphabets_of_named_and_declared_actions():
    assert discrete_action_count(GAME) == 2
    assert game_alphabet(GAME, ("left", "right")).action_symbols == ("left", "right")
    assert game_alphabet("MinAtar/Breakout-v1").action_symbols == ("n", "l", "r")
    assert parse_actions(["left, right"]) == parse_actions("left,right") == ("left", "right")
    check_game(GAME)  # registered, Discrete, flat observations


@pytest.mark.parametrize(("names", "actions", "words"), [
    (["lr=.* l r"], None, ["Cannot read the action meanings", "CartPole-v1", "2 action names"]),
    (["lr=.* l r"], ("l", "r", "x"), ["3 actions", "has 2", "expected 2 names"]),
    (["lr=.* (l r"], ("l", "r"), [f"position {len('.* (l r')}", "')'"]),  # at its end
    (["lr=.* (left r){2}"], ("l", "r"), ["'left'", "['l', 'r']"]),
    (["all=l|r"], ("l", "r"), ["'all'", "allows no action"]),
    (["any=.*"], ("l", "r"), ["'any'", "empty word"]),
    (["no-1d-dithering"], ("a", "b"), ["no-1d-dithering", "'l' and 'r'"]),
    (["breakout-no-moving-away"], ("l", "r"), ["breakout-no-moving-away", "state-conditioned"]),
    (["lr=.* l r", "lr=.* r l"], ("l", "r"), ["'lr'", "more than once"]),
])
def test_bad_constraints_and_actions_are_one_line_errors(names, actions, words):
    with pytest.raises(TorchrlFLError) as err:
        make_constraints(GAME, names, actions=actions)
    message = str(err.value).splitlines()[0]
    for word in words:
        assert word in message, (word, message)


def test_actions_of_an_env_without_discrete_actions_are_refused():
    with pytest.raises(TorchrlFLError, match=r"Pendulum-v1.*Box.*expected an env with a Discrete"):
        game_alphabet("Pendulum-v1", ("l",))
    with pytest.raises(ConfigError, match="Box actions: leave actions out"):
        TrainConfig(game="HalfCheetah-v5", algo="ppo", constraints=("halfcheetah-dithering",),
                    actions=("a",))


def test_a_config_with_a_regex_and_actions_round_trips_through_json():
    config = TrainConfig(game=GAME, actions="left,right", method="dfa-onehot",
                         constraints=("no-dither=.* (left right){2}",))
    data = json.loads(json.dumps(config.to_dict()))
    assert data["actions"] == ["left", "right"]
    assert data["constraints"] == ["no-dither=.* (left right){2}"]
    again = TrainConfig.from_dict(data)
    assert again == config and again.actions == ("left", "right")
    assert config.name == "CartPole-v1__dfa-onehot__no-dither__s0"
    (c,) = make_constraints(again)
    assert (c.name, c.alphabet.action_symbols, c.penalty) == ("no-dither", ("left", "right"),
                                                              config.penalty)
    # an older config file, written before actions existed, reads as the env's own meanings
    old = TrainConfig().to_dict()
    del old["actions"]
    assert TrainConfig.from_dict(old).actions is None


@pytest.mark.parametrize(("entry", "words"), [
    ("a b=.* l", ["'a b'", "plain name"]),
    ("x=", ["empty pattern"]),
    ("no-1d-dithering=.* l", ["named like the preset"]),
])
def test_bad_entries_are_refused_by_the_config(entry, words):
    with pytest.raises(ConfigError) as err:
        TrainConfig(game=GAME, actions="l,r", constraints=(entry,))
    for word in words:
        assert word in str(err.value)


def test_constraint_spec_splits_at_the_first_equals_sign():
    assert constraint_spec("eq=.* l (r|=)") == ("eq", ".* l (r|=)")
    assert constraint_spec("no-1d-dithering") == ("no-1d-dithering", None)


@pytest.mark.parametrize(("extra", "stack"), [
    ({}, "single"),
    ({"num_envs": 2, "frames_per_batch": 8}, "batched"),
    ({"num_envs": 2, "frames_per_batch": 8, "parallel_envs": True}, "parallel"),
])
@pytest.mark.parametrize(("algo", "method"), [("dqn", "baseline"), ("dqn", "masked"),
                                              ("ppo", "masked"), ("ppo", "lagrangian")])
def test_a_generic_env_is_an_exact_cell_of_the_matrix(extra, stack, algo, method):
    config = TrainConfig(game=GAME, actions="l,r", constraints=("lr=.* l r",), algo=algo,
                         method=method, num_minibatches=2, **extra)
    cell = app.cell_of(config)
    assert (cell["stack"], cell["kind"]) == (stack, "action-only")
    app.check_config(config)


def test_a_state_conditioned_preset_on_a_generic_env_is_refused_with_the_rule_error():
    config = TrainConfig(game=GAME, actions="l,r", constraints=("breakout-no-moving-away",))
    answer = app.support(**app.cell_of(config))
    assert answer.error is not None
    with pytest.raises(app.CapabilityError):
        app.check_config(config)
    with pytest.raises(TorchrlFLError) as err:
        make_constraints(config)
    assert answer.error in str(err.value)
