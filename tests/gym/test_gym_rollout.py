"""Plain Gymnasium rollouts sampling from info["action_mask"]: zero violations, real envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.gym.test_core import Replay
from torchrl_fl import Constraint
from torchrl_fl.gym import ConstraintWrapper

BREAKOUT = "MinAtar/Breakout-v1"


def make_minatar(env_id: str) -> gym.Env:
    import minatar.gym

    if env_id not in gym.registry:
        minatar.gym.register_envs()
    return gym.make(env_id)


def masked_rollout(env, steps, seed, replay=None, labeling=None, masked=True):
    """Sample every action from the mask (or, not ``masked``, from the whole space).

    Returns (violations, steps per action, episodes).
    """
    env.action_space.seed(seed)
    observation, info = env.reset(seed=seed)
    violations, episodes = 0, 0
    taken = np.zeros(env.action_space.n, dtype=np.int64)
    for _ in range(steps):
        mask = info["action_mask"]
        assert mask.dtype == np.int8 and mask.any() and not info["action_mask_fallback"]
        assert env.observation_space.contains(observation)
        action = env.action_space.sample(mask=mask if masked else None)
        taken[action] += 1
        labels = None if labeling is None else labeling(observation)
        observation, _, terminated, truncated, info = env.step(action)
        violations += info["cost"]
        if replay is not None:  # the wrapper's report is the plain replay's
            flags, _, _ = replay.step(action, labels)
            assert sum(flags) == info["cost"]
            assert [v["state"] for v in info["constraints"].values()] == replay.states
        if terminated or truncated:
            episodes += 1
            observation, info = env.reset()
            if replay is not None:
                replay.reset()
    return violations, taken, episodes


def test_cartpole_no_dithering_zero_violations():
    c = Constraint.from_regex("no-dither", ".* (l r){2}", ["l", "r"], reset="full")
    env = ConstraintWrapper(gym.make("CartPole-v1"), c)
    violations, taken, episodes = masked_rollout(env, 3000, seed=0, replay=Replay([c]))
    assert violations == 0 and episodes > 50
    assert taken.min() > 500  # both actions used: the mask restricts, it does not fix one
    # without the mask the same rollout dithers: the constraint is not vacuous
    hits, _, _ = masked_rollout(env, 3000, seed=0, replay=Replay([c]), masked=False)
    assert hits > 0  # rare unmasked (the ball must be low), but it happens0


@pytest.mark.parametrize("presets", [("no-1d-dithering",), ("no-1d-dithering",
                                                           "no-1d-overactuating")])
def test_minatar_breakout_paper_presets_zero_violations(presets):
    constraints = [Constraint.from_preset(p, env=BREAKOUT, penalty=-1000.0, reset="none")
                   for p in presets]
    env = ConstraintWrapper(make_minatar(BREAKOUT), constraints, augment="box")
    assert env.observation_space.shape == (400 + sum(c.num_states for c in constraints),)
    violations, taken, _ = masked_rollout(env, 1500, seed=1, replay=Replay(constraints))
    assert violations == 0
    assert (taken > 100).all()
    hits, _, _ = masked_rollout(env, 1500, seed=1, replay=Replay(constraints), masked=False)
    assert hits > 0


def test_minatar_breakout_state_conditioned_preset_zero_violations():
    from torchrl_fl.games.labelers import MinAtarLabels

    c = Constraint.from_preset("breakout-no-dithering-under-ball", env=BREAKOUT)
    names = MinAtarLabels.propositions("breakout").names
    labeler = MinAtarLabels("breakout")

    def labeling(observation):
        values = labeler(torch.from_numpy(observation)).tolist()
        return dict(zip(names, values, strict=True))

    env = ConstraintWrapper(make_minatar(BREAKOUT), c, labeling=labeling, augment="dict")
    violations, taken, _ = masked_rollout(env, 1500, seed=2, replay=Replay([c]),
                                          labeling=lambda obs: labeling(obs["observation"]))
    assert violations == 0
    assert (taken > 100).all()
    hits, _, _ = masked_rollout(env, 1500, seed=2, replay=Replay([c]), masked=False,
                                labeling=lambda obs: labeling(obs["observation"]))
    assert hits > 0  # rare unmasked (the ball must be low), but it happens
