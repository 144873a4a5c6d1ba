"""MinAtarEnv against TorchRL's GymWrapper around Gymnasium's SyncVectorEnv, step by step."""

from __future__ import annotations

import functools

import gymnasium
import pytest
import torch
from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_fl import TorchrlFLError
from torchrl_fl.games.envs import register_envs_for
from torchrl_fl.games.minatar_env import MinAtarEnv

GAMES = ["MinAtar/Breakout-v1", "MinAtar/SpaceInvaders-v1", "MinAtar/Seaquest-v1",
         "MinAtar/Asterix-v0"]


def gym_vector(game: str, num_envs: int) -> GymWrapper:
    """The stack MinAtarEnv replaces: GymWrapper(SyncVectorEnv) with autoreset disabled."""
    register_envs_for(game)
    vector = gymnasium.vector.SyncVectorEnv(
        [functools.partial(gymnasium.make, game)] * num_envs,
        autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    return GymWrapper(vector, categorical_action_encoding=True, device="cpu")


def replay(ours, theirs, steps: int, seed: int, *, reset_probability: float = 0.0) -> int:
    """Step both envs with the same random actions; assert equal data; return the episodes.

    With ``reset_probability``, random rows are also reset at random steps (a
    done that only a transform could write), through ``"_reset"``.
    """
    gen = torch.Generator().manual_seed(seed)
    td_ours, td_theirs = ours.reset(), theirs.reset()
    assert (td_ours == td_theirs).all()
    episodes = 0
    for _ in range(steps):
        action = torch.randint(0, ours.action_spec.n, ours.batch_size, generator=gen)
        td_ours["action"], td_theirs["action"] = action, action.clone()
        out_ours, td_ours = ours.step_and_maybe_reset(td_ours)
        out_theirs, td_theirs = theirs.step_and_maybe_reset(td_theirs)
        assert (out_ours == out_theirs).all()
        assert (td_ours == td_theirs).all()
        episodes += int(out_ours["next", "done"].sum())
        if reset_probability:
            rows = torch.rand(ours.batch_size, generator=gen) < reset_probability
            if rows.any():
                request = td_ours.empty()
                request["_reset"] = rows.unsqueeze(-1)
                reset_ours, reset_theirs = ours.reset(request.clone()), theirs.reset(request)
                assert (reset_ours == reset_theirs).all()
                td_ours.update(reset_ours)
                td_theirs.update(reset_theirs)
    return episodes


@pytest.mark.parametrize("game", GAMES)
def test_steps_like_the_gymnasium_vector_env(game):
    num_envs, seed = 5, int(torch.randint(0, 2**20, ()))
    ours, theirs = MinAtarEnv(game, num_envs), gym_vector(game, num_envs)
    for name in ("full_observation_spec", "full_action_spec", "full_reward_spec",
                 "full_done_spec", "full_state_spec"):
        assert getattr(ours, name) == getattr(theirs, name), name
    ours.set_seed(seed)
    theirs.set_seed(seed)
    episodes = replay(ours, theirs, 600, seed, reset_probability=0.05)
    assert episodes > 0  # resets on done were compared too


def test_seeding_and_reseeding_reproduce_the_episodes():
    game = "MinAtar/Breakout-v1"
    ours, theirs = MinAtarEnv(game, 3), gym_vector(game, 3)
    for seed in (0, 7):
        ours.set_seed(seed)
        theirs.set_seed(seed)
        replay(ours, theirs, 200, seed)
    a, b = MinAtarEnv(game, 3), MinAtarEnv(game, 3)
    a.set_seed(11)
    b.set_seed(11)
    rollouts = []
    for env in (a, b):
        torch.manual_seed(0)  # the same random actions
        rollouts.append(env.rollout(100, break_when_any_done=False))
    assert (rollouts[0] == rollouts[1]).all()
    assert rollouts[0]["next", "done"].any()


def test_specs_and_transformed_env():
    env = MinAtarEnv("MinAtar/Seaquest-v1", 2)
    check_env_specs(env)
    check_env_specs(TransformedEnv(MinAtarEnv("MinAtar/Breakout-v1", 3)))
    assert env.batch_size == torch.Size([2]) and env.action_spec.n == 6


def test_an_action_outside_the_game_is_an_error():
    env = MinAtarEnv("MinAtar/Breakout-v1", 2)
    td = env.reset()
    for bad in (3, -1):
        td["action"] = torch.tensor([0, bad])
        with pytest.raises(TorchrlFLError, match=f"Action {bad} is outside"):
            env.step(td)


@pytest.mark.parametrize(("game", "num_envs", "match"), [
    ("CartPole-v1", 2, "expected a MinAtar game"),
    ("MinAtar/Nothing-v1", 2, "Unknown MinAtar game"),
    ("MinAtar/Breakout-v1", 0, "expected a positive int"),
])
def test_bad_arguments(game, num_envs, match):
    with pytest.raises(TorchrlFLError, match=match):
        MinAtarEnv(game, num_envs)


def test_supports():
    assert MinAtarEnv.supports("MinAtar/Asterix-v0")
    assert not MinAtarEnv.supports("CartPole-v1")
    assert not MinAtarEnv.supports("MinAtar/Nothing-v1")
