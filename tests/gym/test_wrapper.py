"""ConstraintWrapper on real Gymnasium envs, step by step against a plain-Python replay."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from tests.gym.test_core import Replay
from torchrl_fl import Constraint, TorchrlFLError
from torchrl_fl.automata import Propositions
from torchrl_fl.gym import ConstraintWrapper

LR = ["l", "r"]  # CartPole: 0 pushes left, 1 pushes right
PROPS = Propositions(["p", "q"])  # p: cart right of centre, q: pole tilted right


def cartpole_constraints(modes):
    patterns = [".* (l r){2}", ".* l l l", ".* r r r r"]
    return [Constraint.from_regex(f"c{i}", p, LR, penalty=-10.0 * (i + 1), reset=m)
            for i, (p, m) in enumerate(zip(patterns, modes, strict=True))]


def right_of_centre(observation):
    return {"p": bool(observation[0] > 0.0), "q": bool(observation[2] > 0.05)}


@pytest.mark.parametrize("modes", [("partial", "none", "full"), ("full", "partial", "none"),
                                   ("none", "none", "partial")])
def test_steps_match_the_replay_and_a_bare_twin(modes):
    constraints = cartpole_constraints(modes)
    env = ConstraintWrapper(gym.make("CartPole-v1"), constraints)
    twin = gym.make("CartPole-v1")  # same seed, same actions: the raw reward and done
    rng = np.random.default_rng(0)
    replay = Replay(constraints)
    _, info = env.reset(seed=3)
    twin.reset(seed=3)
    violations = 0
    for _ in range(600):
        action = int(rng.integers(0, 2))
        _, reward, terminated, truncated, info = env.step(action)
        _, raw, raw_terminated, raw_truncated, _ = twin.step(action)
        flags, penalty, stop = replay.step(action)
        assert reward == pytest.approx(raw + penalty)
        assert terminated == (raw_terminated or stop) and truncated == raw_truncated
        assert info["cost"] == float(sum(flags))
        for i, c in enumerate(constraints):
            assert info["constraints"][c.name] == {
                "violation": flags[i], "violations": replay.counts[i], "state": replay.states[i]}
        violations += sum(flags)
        if terminated or truncated:
            seed = int(rng.integers(1000))
            _, info = env.reset(seed=seed)
            twin.reset(seed=seed)
            replay.reset()
            assert info["cost"] == 0.0
            assert all(v == {"violation": False, "violations": 0, "state": c.start}
                       for v, c in zip(info["constraints"].values(), constraints, strict=True))
    assert violations > 20


def test_mask_in_info_and_action_masks():
    # at the start r r r is one r away at most after two r; .* l forbids l at once
    no_l = Constraint.from_regex("no-l", ".* l", LR)
    env = ConstraintWrapper(gym.make("CartPole-v1"), no_l)
    _, info = env.reset(seed=0)
    assert info["action_mask"].dtype == np.int8 and info["action_mask"].tolist() == [0, 1]
    assert env.action_masks().dtype == np.bool_ and env.action_masks().tolist() == [False, True]
    assert info["action_mask_fallback"] is False
    every = Constraint.from_regex("every", ".+", LR, penalty=-1.0)
    env = ConstraintWrapper(gym.make("CartPole-v1"), every, shaping=False)
    _, info = env.reset(seed=0)
    assert info["action_mask"].tolist() == [1, 1] and info["action_mask_fallback"] is True
    _, reward, *_ = env.step(0)
    assert reward == 1.0  # no shaping


def test_state_conditioned_with_a_labeling_function():
    pushed = Constraint.from_regex("push-out", ".* l<!p> l<!p>", LR, propositions=PROPS,
                                   penalty=-1.0, reset="partial")
    tilted = Constraint.from_regex("tilt", ".* r<q>", LR, propositions=PROPS, reset="none")
    plain = Constraint.from_regex("rrr", ".* r r r", LR, reset="none")
    constraints = [pushed, tilted, plain]
    env = ConstraintWrapper(gym.make("CartPole-v1"), constraints, labeling=right_of_centre)
    replay = Replay(constraints)
    rng = np.random.default_rng(1)
    observation, info = env.reset(seed=1)
    seen = 0
    for _ in range(500):
        labels = right_of_centre(observation)  # the observation the action is chosen in
        action = int(rng.integers(0, 2))
        observation, _, terminated, truncated, info = env.step(action)
        flags, _, _ = replay.step(action, labels)
        assert [info["constraints"][c.name]["state"] for c in constraints] == replay.states
        assert [info["constraints"][c.name]["violation"] for c in constraints] == flags
        seen += sum(flags)
        if terminated or truncated:
            observation, info = env.reset()
            replay.reset()
    assert seen > 10


def test_mask_reads_the_labels_of_the_current_observation():
    # "r<q>" violates at once: r is masked exactly when the observation has q
    tilted = Constraint.from_regex("tilt", ".* r<q>", LR, propositions=PROPS)
    env = ConstraintWrapper(gym.make("CartPole-v1"), tilted, labeling=right_of_centre)
    observation, info = env.reset(seed=4)
    checked = set()
    for _ in range(300):
        q = right_of_centre(observation)["q"]
        assert info["action_mask"].tolist() == ([1, 0] if q else [1, 1])
        checked.add(q)
        observation, _, terminated, truncated, info = env.step(
            env.action_space.sample(mask=info["action_mask"]))
        if terminated or truncated:
            observation, info = env.reset()
    assert checked == {False, True}


@pytest.mark.parametrize("augment", [None, "dict", "box"])
def test_augmented_observation_is_in_the_space_and_checker_passes(augment):
    constraints = cartpole_constraints(("partial", "none", "partial"))
    env = ConstraintWrapper(gym.make("CartPole-v1"), constraints, augment=augment)
    check_env(env, skip_render_check=True)
    observation, info = env.reset(seed=0)
    rng = np.random.default_rng(2)
    for _ in range(200):
        assert env.observation_space.contains(observation)
        states = [info["constraints"][c.name]["state"] for c in constraints]
        if augment == "dict":
            assert observation["constraints"].tolist() == states
        elif augment == "box":
            hot = observation[4:]
            offsets = np.cumsum([0] + [c.num_states for c in constraints])
            assert [int(np.argmax(hot[a:b])) for a, b in zip(offsets[:-1], offsets[1:],
                                                            strict=True)] == states
            assert hot.sum() == len(constraints)
        observation, _, terminated, truncated, info = env.step(int(rng.integers(0, 2)))
        if terminated or truncated:
            observation, info = env.reset()


def test_checker_passes_state_conditioned():
    tilted = Constraint.from_regex("tilt", ".* r<q>", LR, propositions=PROPS)
    check_env(ConstraintWrapper(gym.make("CartPole-v1"), tilted, labeling=right_of_centre,
                                augment="dict"), skip_render_check=True)


def test_bad_input_is_refused_before_any_step():
    c = Constraint.from_regex("c", ".* l l", LR)
    with pytest.raises(TorchrlFLError, match="Box\\(.*expected a gymnasium.spaces.Discrete"):
        ConstraintWrapper(gym.make("Pendulum-v1"), c)
    three = Constraint.from_regex("c3", ".* l l", ["n", "l", "r"])
    with pytest.raises(TorchrlFLError, match="has 3 actions; expected 2"):
        ConstraintWrapper(gym.make("CartPole-v1"), three)
    with pytest.raises(TorchrlFLError, match="augment must be one of"):
        ConstraintWrapper(gym.make("CartPole-v1"), c, augment="onehot")
    with pytest.raises(TorchrlFLError, match="augment='box'.*Box observation space"):
        ConstraintWrapper(gym.make("Taxi-v4"), Constraint.from_regex(
            "c6", ".* a a", ["a", "b", "c", "d", "e", "f"]), augment="box")
    tilted = Constraint.from_regex("tilt", ".* r<q>", LR, propositions=PROPS)
    with pytest.raises(TorchrlFLError, match="expected labeling="):
        ConstraintWrapper(gym.make("CartPole-v1"), tilted)
    wrong_names = ConstraintWrapper(gym.make("CartPole-v1"), tilted,
                                    labeling=lambda obs: {"tilted": True})
    with pytest.raises(TorchrlFLError, match="missing: \\['q'\\]"):
        wrong_names.reset(seed=0)
    wrong_type = ConstraintWrapper(gym.make("CartPole-v1"), tilted,
                                   labeling=lambda obs: {"q": obs[2], "p": False})
    with pytest.raises(TorchrlFLError, match="value for 'q' is float32 .*expected a bool"):
        wrong_type.reset(seed=0)
    env = ConstraintWrapper(gym.make("CartPole-v1"), c)
    env.reset(seed=0)
    for action, match in [(2, "action 2 is out of range"), (0.0, "not an integer action"),
                          (np.array([0, 1]), "not an integer action"), (-1, "out of range")]:
        with pytest.raises(TorchrlFLError, match=match):
            env.step(action)
    assert env.get_wrapper_attr("_elapsed_steps") == 0  # the env never stepped


def test_the_gymnasium_page_runs(tmp_path):
    """The python code blocks of docs/gymnasium.rst run, and the first prints no violation."""
    import subprocess
    import sys
    from pathlib import Path

    page = Path(__file__).resolve().parents[2] / "docs" / "gymnasium.rst"
    lines, blocks, i = page.read_text().splitlines(), [], 0
    while i < len(lines):
        if lines[i].strip() == ".. code-block:: python":
            i, body = i + 1, []
            while i < len(lines) and (not lines[i].strip() or lines[i].startswith("   ")):
                body.append(lines[i][3:])
                i += 1
            blocks.append("\n".join(body))
        else:
            i += 1
    assert len(blocks) == 4
    script = tmp_path / "page.py"
    script.write_text("\n\n".join(blocks))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "0.0 violations in 500 masked steps" in proc.stdout
    assert "(9,)" in proc.stdout and "(9,) (4, 9)" in proc.stdout


class Shifted(gym.Env):
    """Three actions numbered -1, 0, 1 (``Discrete(3, start=-1)``); the observation counts."""

    action_space = gym.spaces.Discrete(3, start=-1)
    observation_space = gym.spaces.Box(0.0, 1000.0, (1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        assert self.action_space.contains(action)
        self.t += 1
        return np.full(1, self.t, dtype=np.float32), 0.0, False, self.t >= 50, {}


def test_a_discrete_space_with_a_start():
    # symbols by index: action -1 is "a", 0 is "b", 1 is "c"; "a a" is prohibited
    c = Constraint.from_regex("no-aa", ".* a a", ["a", "b", "c"])
    env = ConstraintWrapper(Shifted(), c)
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(-1)
    assert info["constraints"]["no-aa"]["state"] == 1
    assert info["action_mask"].tolist() == [0, 1, 1]
    _, _, _, _, info = env.step(-1)
    assert info["cost"] == 1.0
    env.action_space.seed(0)
    for _ in range(40):
        action = env.action_space.sample(mask=info["action_mask"])
        _, _, _, _, info = env.step(action)
        assert info["cost"] == 0.0
    with pytest.raises(TorchrlFLError, match="action 2 is out of range.*\\[-1, 2\\)"):
        env.step(2)


def test_import_loads_neither_sb3_nor_the_vector_module():
    import subprocess
    import sys

    code = ("import sys, torchrl_fl.gym as g; g.ConstraintWrapper; g.ConstraintCore; "
            "print('stable_baselines3' in sys.modules, 'torchrl_fl.gym.sb3' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    assert out == ["False", "False"]
