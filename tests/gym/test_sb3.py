"""sb3-contrib's MaskablePPO through the wrappers, with zero violations, and ConstraintVecEnv.

The trainings are short (a few thousand steps, tiny networks) but real: the
masks reach the policy through ``env_method("action_masks")``, as
``MaskablePPO`` asks for them, and a callback replays every action taken in
plain Python (``dfa.step`` per env, restarted when SB3 resets the env), so a
violation the wrappers failed to mask or to report would be counted. Without
masks the same training violates, which shows the count can see one.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("sb3_contrib")

from sb3_contrib import MaskablePPO  # noqa: E402
from sb3_contrib.common.maskable.utils import get_action_masks, is_masking_supported  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.vec_env import (  # noqa: E402
    DummyVecEnv,
    SubprocVecEnv,
    VecMonitor,
    VecNormalize,
)

from torchrl_fl import Constraint, TorchrlFLError  # noqa: E402
from torchrl_fl.automata import Propositions  # noqa: E402
from torchrl_fl.gym import ConstraintVecEnv, ConstraintWrapper  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

LR = ["l", "r"]
BREAKOUT = "MinAtar/Breakout-v1"


def dithering():
    return Constraint.from_regex("no-dither", ".* (l r){2}", LR, penalty=-10.0)


class Replay:
    """Every env's constraints stepped with ``dfa.step``; restarted where SB3 resets the env."""

    def __init__(self, constraints, num_envs):
        self.constraints = constraints
        self.states = [[c.dfa.start for c in constraints] for _ in range(num_envs)]
        self.counts = [[0] * len(constraints) for _ in range(num_envs)]
        self.violations = 0

    def step(self, actions, dones):
        flags = []
        for b, action in enumerate(np.asarray(actions).reshape(-1)):
            row = []
            for i, c in enumerate(self.constraints):
                q = c.dfa.step(self.states[b][i], c.alphabet.symbol_of(int(action)))
                violated = q in c.dfa.accepting
                self.counts[b][i] += violated
                if violated and c.reset == "partial":
                    q = c.dfa.start
                self.states[b][i] = q
                row.append(violated)
            self.violations += sum(row)
            flags.append(row)
        reported = [list(s) for s in self.states], [list(n) for n in self.counts]
        for b, done in enumerate(dones):
            if done:
                self.states[b] = [c.dfa.start for c in self.constraints]
                self.counts[b] = [0] * len(self.constraints)
        return flags, reported


class ReplayCallback(BaseCallback):
    """Replays the actions taken and checks the infos the wrappers wrote against the replay."""

    def __init__(self, constraints, num_envs):
        super().__init__()
        self.replay = Replay(constraints, num_envs)
        self.reported = 0
        self.steps = 0

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        flags, (states, counts) = self.replay.step(self.locals["actions"], self.locals["dones"])
        for b, info in enumerate(infos):
            per = info["constraints"]
            names = [c.name for c in self.replay.constraints]
            assert [per[n]["violation"] for n in names] == flags[b]
            assert [per[n]["state"] for n in names] == states[b]
            assert [per[n]["violations"] for n in names] == counts[b]
            self.reported += info["cost"]
        self.steps += len(infos)
        return True


def evaluate(model, venv, constraints, steps):
    """Masked ``predict`` for ``steps`` vector steps; the replay's violations and the cost."""
    replay = Replay(constraints, venv.num_envs)
    observations, cost = venv.reset(), 0.0
    for _ in range(steps):
        actions, _ = model.predict(observations, action_masks=get_action_masks(venv),
                                   deterministic=False)
        observations, _, dones, infos = venv.step(actions)
        replay.step(actions, dones)
        cost += sum(i["cost"] for i in infos)
    return replay.violations, cost


def train(venv, constraints, steps, use_masking=True, seed=0):
    model = MaskablePPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=seed,
                        policy_kwargs={"net_arch": [16]}, device="cpu")
    callback = ReplayCallback(constraints, venv.num_envs)
    model.learn(steps, callback=callback, use_masking=use_masking)
    assert callback.steps >= steps
    return model, callback


def test_maskable_ppo_on_cartpole_through_the_single_wrapper():
    c = dithering()
    venv = DummyVecEnv([lambda: ConstraintWrapper(gym.make("CartPole-v1"), c)] * 2)
    assert is_masking_supported(venv)
    model, callback = train(venv, [c], 3000)
    assert callback.replay.violations == 0 and callback.reported == 0
    violations, cost = evaluate(model, venv, [c], 500)
    assert violations == 0 and cost == 0


def test_maskable_ppo_on_cartpole_through_constraint_vec_env():
    constraints = [dithering(), Constraint.from_regex("no-r4", ".* r{4}", LR, reset="full")]
    venv = ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 4), constraints)
    model, callback = train(venv, constraints, 4000)
    assert callback.replay.violations == 0 and callback.reported == 0
    violations, cost = evaluate(model, venv, constraints, 300)
    assert violations == 0 and cost == 0


def test_without_masks_the_same_training_violates():
    c = dithering()
    venv = ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 4), c)
    _, callback = train(venv, [c], 1024, use_masking=False)
    assert callback.replay.violations > 10
    assert callback.reported == callback.replay.violations


def breakout_envs(n):
    import minatar.gym

    minatar.gym.register_envs()
    return DummyVecEnv([lambda: gym.make(BREAKOUT)] * n)


def test_maskable_ppo_on_minatar_breakout_through_constraint_vec_env():
    c = Constraint.from_preset("no-1d-dithering", env=BREAKOUT, penalty=-1000.0)
    venv = ConstraintVecEnv(breakout_envs(4), c)
    model, callback = train(venv, [c], 3000)
    assert callback.replay.violations == 0 and callback.reported == 0
    violations, cost = evaluate(model, venv, [c], 300)
    assert violations == 0 and cost == 0


def test_maskable_ppo_on_minatar_breakout_through_the_single_wrapper():
    import minatar.gym

    minatar.gym.register_envs()
    c = Constraint.from_preset("no-1d-dithering", env=BREAKOUT)
    venv = DummyVecEnv([lambda: ConstraintWrapper(gym.make(BREAKOUT), c)] * 2)
    model, callback = train(venv, [c], 2000)
    assert callback.replay.violations == 0 and callback.reported == 0
    violations, cost = evaluate(model, venv, [c], 200)
    assert violations == 0 and cost == 0


def test_random_rollout_matches_the_replay_across_autoresets_and_full_resets():
    """Uniform actions (no masks): violations, shaping and "full" resets as the replay says."""
    constraints = [Constraint.from_regex("no-dither", ".* (l r){2}", LR, penalty=-10.0),
                   Constraint.from_regex("no-ll", ".* l l", LR, penalty=-1.0, reset="none"),
                   Constraint.from_regex("no-rrr", ".* r r r", LR, penalty=-100.0, reset="full")]
    envs = [lambda: gym.wrappers.TimeAwareObservation(gym.make("CartPole-v1"))] * 4
    venv = ConstraintVecEnv(DummyVecEnv(envs), constraints)
    venv.seed(0)
    replay = Replay(constraints, 4)
    observations = venv.reset()
    assert [i["constraints"]["no-dither"]["state"] for i in venv.reset_infos] == [0] * 4
    rng = np.random.default_rng(0)
    forced = 0
    for _ in range(600):
        actions = rng.integers(0, 2, 4)
        before = observations[:, -1].copy()
        observations, rewards, dones, infos = venv.step(actions)
        flags, (states, counts) = replay.step(actions, dones)
        for b, info in enumerate(infos):
            per = info["constraints"]
            assert [per[c.name]["violation"] for c in constraints] == flags[b]
            assert [per[c.name]["state"] for c in constraints] == states[b]
            assert [per[c.name]["violations"] for c in constraints] == counts[b]
            penalty = sum(c.penalty for c, f in zip(constraints, flags[b], strict=True) if f)
            assert rewards[b] == pytest.approx(1.0 + penalty)
            if flags[b][2]:
                assert dones[b] and not info["TimeLimit.truncated"]
                forced += 1
            if dones[b]:
                assert observations[b, -1] == 0
                assert info["terminal_observation"][-1] == before[b] + 1
            else:
                assert observations[b, -1] == before[b] + 1
            assert info["action_mask"].tolist() == venv.action_masks()[b].astype(int).tolist()
        assert venv.core.states.tolist() == replay.states
    assert forced >= 10 and replay.violations >= 50


def test_subproc_vec_env_gives_what_the_dummy_one_gives():
    constraints = [dithering(), Constraint.from_regex("no-rrr", ".* r r r", LR, reset="full")]
    make = [lambda: gym.make("CartPole-v1")] * 2
    dummy = ConstraintVecEnv(DummyVecEnv(make), constraints)
    subproc = ConstraintVecEnv(SubprocVecEnv(make, start_method="fork"), constraints)
    try:
        dummy.seed(1)
        subproc.seed(1)
        np.testing.assert_allclose(dummy.reset(), subproc.reset())
        rng = np.random.default_rng(1)
        for _ in range(150):
            actions = rng.integers(0, 2, 2)
            a, ra, da, ia = dummy.step(actions)
            b, rb, db, ib = subproc.step(actions)
            np.testing.assert_allclose(a, b)
            assert ra.tolist() == rb.tolist() and da.tolist() == db.tolist()
            assert [i["constraints"] for i in ia] == [i["constraints"] for i in ib]
            assert np.array_equal(dummy.action_masks(), subproc.action_masks())
    finally:
        subproc.close()


def test_masks_reach_maskable_ppo_through_outer_wrappers():
    c = dithering()
    venv = ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 3), c)
    outer = VecNormalize(VecMonitor(venv), norm_reward=False)
    outer.reset()
    outer.step(np.array([0, 1, 0]))
    outer.step(np.array([1, 1, 1]))
    outer.step(np.array([0, 0, 1]))  # l r l, r r l, l r r: only env 0 may not go r
    assert is_masking_supported(outer)
    masks = get_action_masks(outer)
    assert masks.dtype == np.bool_ and masks.tolist() == [[True, False], [True, True],
                                                          [True, True]]
    assert [m.tolist() for m in venv.env_method("action_masks", indices=[2, 0])] == \
        [[True, True], [True, False]]
    assert venv.env_method("get_wrapper_attr", "spec")[0].id == "CartPole-v1"


def test_state_conditioned_constraint_reads_the_batched_labels():
    tilt = Propositions(["tilt"])
    c = Constraint.from_regex("no-l-tilted", ".* l<tilt>", LR, propositions=tilt)
    venv = ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 3), c,
                            labeling=lambda o: {"tilt": o[:, 2] > 0.0})
    venv.seed(2)
    observations = venv.reset()
    rng = np.random.default_rng(2)
    seen = 0
    for _ in range(200):
        tilted = observations[:, 2] > 0.0
        assert venv.action_masks()[:, 0].tolist() == (~tilted).tolist()
        actions = rng.integers(0, 2, 3)
        observations, _, _, infos = venv.step(actions)
        expected = (tilted & (actions == 0)).tolist()
        assert [i["constraints"][c.name]["violation"] for i in infos] == expected
        seen += sum(expected)
    assert seen >= 10


def test_bad_input_is_refused_before_any_step():
    c = dithering()
    with pytest.raises(TorchrlFLError, match="expected a Stable-Baselines3 VecEnv"):
        ConstraintVecEnv(gym.make("CartPole-v1"), c)
    with pytest.raises(TorchrlFLError, match="Box.*expected a gymnasium.spaces.Discrete"):
        ConstraintVecEnv(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), c)
    three = Constraint.from_regex("no-ll", ".* l l", ["l", "r", "n"])
    with pytest.raises(TorchrlFLError, match="expected 2"):
        ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")]), three)
    venv = ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 2), c)
    venv.reset()
    with pytest.raises(TorchrlFLError, match="expected 2 action indices"):
        venv.step(np.array([0, 1, 1]))
    with pytest.raises(TorchrlFLError, match="action 2 is out of range"):
        venv.step(np.array([0, 2]))
    tilt = Constraint.from_regex("t", ".* l<tilt>", LR, propositions=Propositions(["tilt"]))
    with pytest.raises(TorchrlFLError, match="state-conditioned"):
        ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")]), tilt)
    wrong = ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")]), tilt,
                             labeling=lambda o: {"tlt": o[:, 2] > 0})
    with pytest.raises(TorchrlFLError, match="missing: \\['tilt'\\]"):
        wrong.reset()
