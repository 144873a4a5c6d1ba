"""The Gymnasium and SB3 wrappers over an env that brings its own action mask (Taxi).

Gymnasium's Taxi gives its legal moves in ``info["action_mask"]``. The wrappers
combine them with the constraints' mask: the actions both allow; where none
is, the joint rule among the env's legal actions only. The oracles are Taxi's
own ``action_mask(state)``, read from the unwrapped env before each step, a
plain-Python replay of the constraints (``tests/gym/_replay.py``) and a brute
force over the joint rule: every action stepped in a copy of the replay, its
count of violations and their severity compared in plain Python.
"""

from __future__ import annotations

import contextlib
import copy
import io
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from tests.gym._replay import Replay
from torchrl_fl import Constraint, TorchrlFLError
from torchrl_fl.gym import ConstraintWrapper, VectorConstraintWrapper

TAXI = "Taxi-v4"  # Taxi-v3 is refused as deprecated by this Gymnasium; v4 has the same mask
MOVES = ["s", "n", "e", "w", "p", "d"]  # south, north, east, west, pickup, dropoff


def dithering():
    """Constraints a random walk over Taxi's legal moves violates often."""
    return [Constraint.from_regex("no-ew", ".* (e w){2}", MOVES, penalty=-1.0),
            Constraint.from_regex("no-ns", ".* (n s){2}", MOVES, penalty=-1.0)]


def after_pickup():
    """After a pickup every move violates one constraint or both: the rule must choose.

    ``s`` violates both (count 2); ``n``, ``e``, ``w`` one of severity 1; ``p``
    and ``d`` one of severity 2; so which are chosen depends on the env's legal moves.
    """
    return [Constraint.from_regex("p-then-move", ".* p (s|n|e|w)", MOVES, penalty=-1.0),
            Constraint.from_regex("p-then-sp", ".* p (p|d|s)", MOVES, penalty=-2.0)]


def legal_now(env):
    """Taxi's own legal moves in its current state, bool ``[6]``."""
    taxi = env.unwrapped
    return np.asarray(taxi.action_mask(taxi.s)) != 0


def brute_force(replay, legal):
    """The combined mask and fallback of a one-step (``lookahead=False``) constraint set.

    Allowed: the legal actions that violate nothing at once; where there is
    none, the legal actions of fewest violations, then least total severity.
    """
    scores = []
    for action in range(len(MOVES)):
        trial = copy.copy(replay)  # the constraints shared, the states and counts copied
        trial.states, trial.counts = list(replay.states), list(replay.counts)
        violations, penalty, _ = trial.step(action)
        scores.append((sum(violations), abs(penalty)))
    allowed = [bool(legal[a]) and scores[a][0] == 0 for a in range(len(MOVES))]
    if any(allowed):
        return allowed, False
    best = min((scores[a] for a in range(len(MOVES)) if legal[a]), default=None)
    return [bool(legal[a]) and scores[a] == best for a in range(len(MOVES))], True


def make_taxi():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(TAXI)


# ------------------------------------------------------------------ one env
def test_masked_sampling_on_taxi_violates_nothing_and_stays_legal():
    """Random actions drawn from info['action_mask']: zero violations, zero illegal moves."""
    constraints = dithering()
    env = ConstraintWrapper(make_taxi(), constraints)
    rng = np.random.default_rng(0)
    replay = Replay(constraints)
    _, info = env.reset(seed=0)
    steps = illegal = violations = episodes = 0
    while steps < 3000:
        legal = legal_now(env)
        assert info["env_action_mask"].tolist() == legal.astype(np.int8).tolist()
        mask = info["action_mask"]
        assert mask.dtype == np.int8 and (mask <= legal).all() and mask.any()
        assert env.action_masks().tolist() == (mask != 0).tolist()
        action = int(rng.choice(np.flatnonzero(mask)))
        illegal += not legal[action]
        flags, penalty, _ = replay.step(action)
        violations += sum(flags)
        _, reward, terminated, truncated, info = env.step(action)
        assert info["cost"] == sum(flags)
        assert [info["constraints"][c.name]["violation"] for c in constraints] == flags
        assert [info["constraints"][c.name]["state"] for c in constraints] == replay.states
        steps += 1
        if terminated or truncated:
            episodes += 1
            replay.reset()
            _, info = env.reset()
    assert episodes >= 10
    assert (violations, illegal) == (0, 0)


def test_sampling_by_the_env_mask_alone_violates():
    """The same walk drawn from the env's own mask violates: the count above can see one."""
    constraints = dithering()
    env = make_taxi()
    rng = np.random.default_rng(0)
    replay = Replay(constraints)
    _, info = env.reset(seed=0)
    violations = 0
    for _ in range(3000):
        action = int(rng.choice(np.flatnonzero(info["action_mask"])))
        violations += sum(replay.step(action)[0])
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            replay.reset()
            _, info = env.reset()
    assert violations > 20


def test_fallback_chooses_among_the_env_legal_actions_only():
    """Every mask equals the brute force over the joint rule restricted to Taxi's legal moves."""
    constraints = after_pickup()
    env = ConstraintWrapper(make_taxi(), constraints, lookahead=False)
    rng = np.random.default_rng(1)
    replay = Replay(constraints)
    _, info = env.reset(seed=1)
    fallbacks = restricted = 0
    for _ in range(4000):
        legal = legal_now(env)
        expected, fallback = brute_force(replay, legal)
        assert (info["action_mask"] != 0).tolist() == expected
        assert info["action_mask_fallback"] == fallback
        if fallback:
            fallbacks += 1
            unrestricted, _ = brute_force(replay, np.ones(len(MOVES), dtype=bool))
            restricted += expected != unrestricted
        # any action, legal or not, and pickups often, to walk into the rule's states
        action = 4 if rng.random() < 0.3 else int(rng.integers(len(MOVES)))
        replay.step(action)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            replay.reset()
            _, info = env.reset()
    assert fallbacks > 100 and restricted > 50


class _EditMask(gym.Wrapper):
    """Taxi with its info's action_mask replaced by ``edit(mask, step)`` (a faulty env)."""

    def __init__(self, env, edit):
        super().__init__(env)
        self.edit, self.steps = edit, 0

    def reset(self, **kwargs):
        self.steps = 0
        observation, info = self.env.reset(**kwargs)
        return observation, {**info, "action_mask": self.edit(info["action_mask"], 0)}

    def step(self, action):
        self.steps += 1
        observation, reward, terminated, truncated, info = self.env.step(action)
        info = {**info, "action_mask": self.edit(info["action_mask"], self.steps)}
        return observation, reward, terminated, truncated, info


def test_an_all_zero_env_mask_stays_all_zero_with_the_flag():
    """As the TorchRL monitor with env_mask_key: the env's empty mask is not overridden."""
    env = ConstraintWrapper(_EditMask(make_taxi(), lambda m, t: m * 0 if t == 2 else m),
                            dithering())
    _, info = env.reset(seed=0)
    assert not info["action_mask_fallback"]
    for t in (1, 2):
        _, _, _, _, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
        assert info["action_mask_fallback"] == (t == 2)
        assert info["action_mask"].any() == (t != 2)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda m, t: m[:5] if t == 3 else m, r"at step 3 after the reset.*shape \(6,\)"),
    (lambda m, t: m * 2 if t == 0 else m, r"at reset, .*\[2 2 0 0 0 0\].*0/1"),
    (lambda m, t: m.astype(np.float32) if t == 1 else m, r"at step 1 after.*float32"),
    (lambda m, t: m - 1 if t == 2 else m, r"at step 2 after.*-1.*0/1"),
])
def test_a_bad_env_mask_is_refused_naming_the_step(edit, match):
    env = ConstraintWrapper(_EditMask(make_taxi(), edit), dithering())
    with pytest.raises(TorchrlFLError, match=match):
        _, info = env.reset(seed=0)
        for _ in range(3):
            _, _, _, _, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))


# ---------------------------------------------------------------- vector env
@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_vector_taxi_masks_equal_the_brute_force_and_sampling_stays_legal(mode):
    """SyncVectorEnv of Taxis: each row's mask is the brute force's; sampled actions legal."""
    constraints = after_pickup()
    num = 4
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = VectorConstraintWrapper(gym.make_vec(
            TAXI, num_envs=num, vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode[mode.upper()]}),
            constraints, lookahead=False)
    subs = envs.unwrapped.envs
    rng = np.random.default_rng(2)
    replays = [Replay(constraints) for _ in range(num)]
    _, info = envs.reset(seed=2)
    pending = np.zeros(num, dtype=bool)
    fallbacks = illegal = resets = sampled = 0
    for _ in range(600):
        actions = np.zeros(num, dtype=np.int64)
        for i in range(num):
            legal = legal_now(subs[i])
            expected, fallback = brute_force(replays[i], legal)
            assert (info["action_mask"][i] != 0).tolist() == expected
            assert info["action_mask_fallback"][i] == fallback
            assert info["env_action_mask"][i].tolist() == legal.astype(np.int8).tolist()
            fallbacks += fallback
            if rng.random() < 0.3:  # a pickup, legal or not, to walk into the rule's states
                actions[i] = 4
            else:  # a masked draw, which must be legal
                actions[i] = rng.choice(np.flatnonzero(info["action_mask"][i]))
                sampled += 1
                if not pending[i]:
                    illegal += not legal[actions[i]]
        _, _, terminated, truncated, info = envs.step(actions)
        for i in range(num):
            if pending[i]:
                replays[i].reset()
                flags = [False] * len(constraints)
            else:
                flags = replays[i].step(int(actions[i]))[0]
            assert info["cost"][i] == sum(flags)
        done = terminated | truncated
        resets += int(done.sum())
        if mode == "same_step":
            for i in np.flatnonzero(done):
                replays[i].reset()
        else:
            pending = done
    assert resets >= 4 and fallbacks > 100 and sampled > 1000 and illegal == 0
    envs.close()


def test_vector_dithering_walk_violates_nothing():
    constraints = dithering()
    num = 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = VectorConstraintWrapper(
            gym.make_vec(TAXI, num_envs=num, vectorization_mode="sync"), constraints)
    subs = envs.unwrapped.envs
    rng = np.random.default_rng(3)
    replays = [Replay(constraints) for _ in range(num)]
    _, info = envs.reset(seed=3)
    pending = np.zeros(num, dtype=bool)
    violations = illegal = resets = 0
    for _ in range(700):
        legal = np.stack([legal_now(s) for s in subs])
        mask = info["action_mask"] != 0
        assert (mask <= legal).all() and mask.any(1).all()
        actions = np.array([rng.choice(np.flatnonzero(row)) for row in mask])
        illegal += int((~legal[np.arange(num), actions] & ~pending).sum())
        _, _, terminated, truncated, info = envs.step(actions)
        for i in range(num):
            if pending[i]:
                replays[i].reset()
                resets += 1
            else:
                violations += sum(replays[i].step(int(actions[i]))[0])
        pending = terminated | truncated
    assert resets >= 3 and (violations, illegal) == (0, 0)
    envs.close()


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_vector_full_resets_carry_the_new_episodes_env_mask(mode):
    """A 'full' violation resets its sub-env: the env mask read is the new episode's."""
    ends = Constraint.from_regex("no-ee", ".* e e", MOVES, reset="full")
    num = 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = VectorConstraintWrapper(gym.make_vec(
            TAXI, num_envs=num, vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode[mode.upper()]}), ends)
    subs = envs.unwrapped.envs
    rng = np.random.default_rng(5)
    _, info = envs.reset(seed=5)
    forced = 0
    for _ in range(400):
        for i in range(num):
            legal = legal_now(subs[i])
            assert info["env_action_mask"][i].tolist() == legal.astype(np.int8).tolist()
            assert ((info["action_mask"][i] != 0) <= legal).all()
        actions = rng.integers(len(MOVES), size=num)  # unmasked: e e happens
        _, _, terminated, _, info = envs.step(actions)
        forced += int((info["cost"] > 0).sum())
    assert forced >= 5
    envs.close()


def test_sb3_full_resets_carry_the_new_episodes_env_mask():
    from stable_baselines3.common.vec_env import DummyVecEnv

    from torchrl_fl.gym import ConstraintVecEnv

    ends = Constraint.from_regex("no-ee", ".* e e", MOVES, reset="full")
    venv = ConstraintVecEnv(DummyVecEnv([make_taxi] * 3), ends)
    subs = venv.venv.envs
    rng = np.random.default_rng(6)
    venv.reset()
    infos, forced = venv.reset_infos, 0
    for _ in range(400):
        for i in range(3):
            legal = legal_now(subs[i])
            assert infos[i]["env_action_mask"].tolist() == legal.astype(np.int8).tolist()
            assert venv.action_masks()[i].tolist() == (infos[i]["action_mask"] != 0).tolist()
            assert (venv.action_masks()[i] <= legal).all()
        _, _, dones, infos = venv.step(rng.integers(len(MOVES), size=3))
        forced += sum(info["cost"] > 0 for info in infos)
    assert forced >= 5


def test_vector_rows_without_a_mask_allow_every_action():
    """A row whose '_action_mask' flag is False has no env mask: only the constraints mask it."""
    constraints = dithering()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = gym.make_vec(TAXI, num_envs=2, vectorization_mode="sync")
    envs = VectorConstraintWrapper(base, constraints)
    _, info = envs.reset(seed=0)
    info = dict(info)
    info["_action_mask"] = np.array([True, False])
    info["action_mask"] = info["action_mask"].copy()
    info["action_mask"][1] = 0  # what Gymnasium fills a row without the key with
    legal = envs._env_mask(info)
    assert legal[1].all() and legal[0].tolist() == (info["action_mask"][0] != 0).tolist()
    envs.close()


# ----------------------------------------------------------------------- SB3
sb3_contrib = pytest.importorskip("sb3_contrib")


def masked_taxi():
    """Taxi under sb3-contrib's ActionMasker: its mask through an action_masks() method."""
    from sb3_contrib.common.wrappers import ActionMasker

    return ActionMasker(make_taxi(), lambda env: legal_now(env))


@pytest.mark.parametrize("source", ["infos", "method"])
def test_sb3_dummy_vec_env_masks_equal_the_brute_force(source):
    """ConstraintVecEnv over a DummyVecEnv of Taxis: each env's mask from its infos or method."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from torchrl_fl.gym import ConstraintVecEnv

    constraints = after_pickup()
    num = 3
    make = make_taxi if source == "infos" else masked_taxi
    venv = ConstraintVecEnv(DummyVecEnv([make] * num), constraints, lookahead=False)
    assert venv.venv.has_attr("action_masks") == (source == "method")
    subs = venv.venv.envs
    rng = np.random.default_rng(4)
    replays = [Replay(constraints) for _ in range(num)]
    venv.seed(4)
    venv.reset()
    infos = venv.reset_infos
    fallbacks = dones_seen = 0
    for _ in range(700):
        masks = np.stack(venv.env_method("action_masks"))
        actions = np.zeros(num, dtype=np.int64)
        for i in range(num):
            legal = legal_now(subs[i])
            expected, fallback = brute_force(replays[i], legal)
            assert masks[i].tolist() == expected
            assert (infos[i]["action_mask"] != 0).tolist() == expected
            assert infos[i]["action_mask_fallback"] == fallback
            assert infos[i]["env_action_mask"].tolist() == legal.astype(np.int8).tolist()
            fallbacks += fallback
            actions[i] = rng.choice(np.flatnonzero(masks[i])) if rng.random() < 0.5 \
                else 4
        _, _, dones, infos = venv.step(actions)
        for i in range(num):
            flags = replays[i].step(int(actions[i]))[0]
            assert infos[i]["cost"] == sum(flags)
            if dones[i]:
                dones_seen += 1
                replays[i].reset()
    assert fallbacks > 50 and dones_seen >= 3


def test_sb3_a_bad_env_mask_is_refused_naming_the_step():
    from stable_baselines3.common.vec_env import DummyVecEnv

    from torchrl_fl.gym import ConstraintVecEnv

    venv = ConstraintVecEnv(DummyVecEnv(
        [make_taxi, lambda: _EditMask(make_taxi(), lambda m, t: m[:4] if t == 2 else m)]),
        dithering())
    venv.reset()
    venv.step(np.array([0, 0]))
    with pytest.raises(TorchrlFLError, match=r"at step 2 after the reset.*\[\(6,\), \(4,\)\]"):
        venv.step(np.array([0, 0]))


class _Record(gym.Wrapper):
    """Taxi recording, before each step, whether the action is legal, and each action."""

    def __init__(self, env, log):
        super().__init__(env)
        self.log = log

    def reset(self, **kwargs):
        self.log.append([])
        return self.env.reset(**kwargs)

    def step(self, action):
        self.log[-1].append((int(action), bool(legal_now(self.env)[int(action)])))
        return self.env.step(action)


@pytest.mark.usefixtures("one_thread")
def test_maskable_ppo_on_taxi_violates_nothing_and_stays_legal():
    """MaskablePPO a few thousand steps on ConstraintVecEnv of Taxis: zero violations, illegal."""
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from torchrl_fl.gym import ConstraintVecEnv

    constraints = dithering()
    logs = [[] for _ in range(4)]
    venv = ConstraintVecEnv(DummyVecEnv(
        [lambda log=log: _Record(make_taxi(), log) for log in logs]), constraints)
    model = MaskablePPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=2, seed=0,
                        policy_kwargs={"net_arch": [32]}, device="cpu")
    model.learn(3072)
    steps = violations = illegal = 0
    for log in logs:
        for episode in log:
            replay = Replay(constraints)
            for action, legal in episode:
                steps += 1
                illegal += not legal
                violations += sum(replay.step(action)[0])
    assert steps >= 3072
    assert (violations, illegal) == (0, 0)


# ---------------------------------------------------------------------- docs
def test_the_docs_env_mask_example_runs():
    """The literal block of docs/gymnasium.rst's section on an env's own mask runs."""
    page = Path(__file__).resolve().parents[2] / "docs" / "gymnasium.rst"
    lines = page.read_text().splitlines()
    start = lines.index("An env with its own mask")
    i = next(j for j in range(start, len(lines)) if lines[j].rstrip().endswith("::")) + 1
    body = []
    while i < len(lines) and (not lines[i].strip() or lines[i].startswith("   ")):
        body.append(lines[i][3:])
        i += 1
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()) as out:
        warnings.simplefilter("ignore")
        exec(compile("\n".join(body), str(page), "exec"), {})
    assert out.getvalue().split() == ["0", "0"]  # what the page says it prints
