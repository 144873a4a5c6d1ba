"""VectorConstraintWrapper on real gymnasium vector envs, against a plain-Python replay per sub-env.

Every autoreset mode is run: masked rollouts (``action_space.sample(mask=...)``)
must never violate and must mask exactly what a brute-force safety game on the
plain DFAs allows; unmasked rollouts must report the violations, costs,
shaped rewards and ``"full"`` terminations the replay finds, and restart each
sub-env's DFAs exactly where Gymnasium restarts the sub-env.
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from tests.gym._replay import Replay
from torchrl_fl import Constraint, TorchrlFLError
from torchrl_fl.automata import Propositions
from torchrl_fl.gym import VectorConstraintWrapper

LR = ["l", "r"]
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]
B = 4


def cartpoles(mode, num_envs=B, vectorization="sync"):
    """CartPoles whose observation ends with the step count (0 on a reset observation)."""
    return gym.make_vec("CartPole-v1", num_envs=num_envs, vectorization_mode=vectorization,
                        vector_kwargs={"autoreset_mode": mode},
                        wrappers=(gym.wrappers.TimeAwareObservation,))


def safe_actions(constraints, states):
    """Brute force: the actions from ``states`` into the product's winning region."""
    symbols = [c.alphabet.symbol_of(a) for a in range(constraints[0].num_actions)
               for c in constraints[:1]]

    def nxt(joint, symbol):
        return tuple(c.dfa.step(q, symbol) for c, q in zip(constraints, joint, strict=True))

    def bad(joint):
        return any(q in c.dfa.accepting for c, q in zip(constraints, joint, strict=True))

    win = {j for j in itertools.product(*(range(c.num_states) for c in constraints))
           if not bad(j)}
    changed = True
    while changed:
        keep = {j for j in win if any(nxt(j, s) in win for s in symbols)}
        changed, win = keep != win, keep
    return [nxt(tuple(states), s) in win for s in symbols]


def state_table(info, constraints):
    return np.stack([info["constraints"][c.name]["state"] for c in constraints], 1)


def count_table(info, constraints):
    return np.stack([info["constraints"][c.name]["violations"] for c in constraints], 1)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_masked_rollout_never_violates_and_matches_the_replay(mode):
    constraints = [Constraint.from_regex("no-dither", ".* (l r){2}", LR),
                   Constraint.from_regex("no-l4", ".* l{4}", LR, reset="none")]
    envs = VectorConstraintWrapper(cartpoles(mode), constraints)
    envs.action_space.seed(1)
    replays = [Replay(constraints) for _ in range(B)]
    _, info = envs.reset(seed=1)
    pending = np.zeros(B, dtype=bool)
    episodes = ignored = 0
    for _ in range(400):
        for b in range(B):
            assert info["action_mask"][b].astype(bool).tolist() == \
                safe_actions(constraints, replays[b].states)
        assert info["action_mask"].dtype == np.int8
        np.testing.assert_array_equal(envs.action_masks(), info["action_mask"].astype(bool))
        actions = envs.action_space.sample(mask=tuple(info["action_mask"]))
        observations, rewards, terminated, truncated, info = envs.step(actions)
        assert info["cost"].tolist() == [0.0] * B
        done = terminated | truncated
        for b in range(B):
            if mode is AutoresetMode.NEXT_STEP and pending[b]:
                replays[b].reset()          # a reset step: the action is ignored
                assert rewards[b] == 0.0 and observations[b, -1] == 0
                ignored += actions[b] == 0  # the DFA would have left its start on an l
            else:
                violations, _, _ = replays[b].step(actions[b])
                assert not any(violations)
        assert state_table(info, constraints).tolist() == [r.states for r in replays]
        assert count_table(info, constraints).tolist() == [r.counts for r in replays]
        if mode is AutoresetMode.SAME_STEP:
            for b in np.flatnonzero(done):
                replays[b].reset()
                assert observations[b, -1] == 0 and info["final_obs"][b][-1] > 0
        elif mode is AutoresetMode.DISABLED and done.any():
            observations, info = envs.reset(options={"reset_mask": done})
            for b in np.flatnonzero(done):
                replays[b].reset()
            assert observations[done, -1].tolist() == [0] * int(done.sum())
        pending = done
        episodes += int(done.sum())
    assert episodes >= 40
    if mode is AutoresetMode.NEXT_STEP:
        assert ignored >= 5


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_unmasked_rollout_reports_what_the_replay_finds(mode):
    constraints = [Constraint.from_regex("no-dither", ".* (l r){2}", LR, penalty=-10.0),
                   Constraint.from_regex("no-ll", ".* l l", LR, penalty=-1.0, reset="none"),
                   Constraint.from_regex("no-rrr", ".* r r r", LR, penalty=-100.0,
                                         reset="full")]
    envs = VectorConstraintWrapper(cartpoles(mode), constraints)
    rng = np.random.default_rng(2)
    replays = [Replay(constraints) for _ in range(B)]
    observations, info = envs.reset(seed=2)
    pending = np.zeros(B, dtype=bool)
    times = observations[:, -1].copy()
    seen, forced = np.zeros(len(constraints), dtype=int), 0
    for _ in range(500):
        actions = rng.integers(0, 2, B)
        observations, rewards, terminated, truncated, info = envs.step(actions)
        for b in range(B):
            if mode is AutoresetMode.NEXT_STEP and pending[b]:
                replays[b].reset()
                assert rewards[b] == 0.0 and not terminated[b] and observations[b, -1] == 0
                assert not info["constraints"]["no-rrr"]["violation"][b]
                times[b] = 0
                continue
            violations, penalty, terminate = replays[b].step(actions[b])
            seen += violations
            assert [info["constraints"][c.name]["violation"][b] for c in constraints] \
                == violations
            assert info["cost"][b] == sum(violations)
            assert rewards[b] == pytest.approx(1.0 + penalty)
            if terminate:
                assert terminated[b]
            last = info["final_obs"][b] if mode is AutoresetMode.SAME_STEP and \
                (terminated[b] or truncated[b]) else observations[b]
            assert last[-1] == times[b] + 1  # the sub-env went on: no reset unseen
            forced += terminate
            times[b] = last[-1]
        assert state_table(info, constraints).tolist() == [r.states for r in replays]
        assert count_table(info, constraints).tolist() == [r.counts for r in replays]
        done = terminated | truncated
        if mode is AutoresetMode.SAME_STEP:
            for b in np.flatnonzero(done):
                replays[b].reset()
                assert observations[b, -1] == 0
                times[b] = 0
            assert envs.core.states[done].tolist() == [[c.dfa.start for c in constraints]] \
                * int(done.sum())
        elif mode is AutoresetMode.DISABLED and done.any():
            observations, info = envs.reset(options={"reset_mask": done})
            assert observations[done, -1].tolist() == [0] * int(done.sum())
            for b in np.flatnonzero(done):
                replays[b].reset()
                times[b] = 0
            assert state_table(info, constraints).tolist() == [r.states for r in replays]
        pending = done
    assert (seen >= 5).all(), seen
    assert forced >= 5


def test_full_violation_restarts_the_sub_env():
    """A "full" violation ends the episode: the next observation is a reset one, in each mode."""
    rrr = Constraint.from_regex("no-rrr", ".* r r r", LR, reset="full")
    for mode in MODES:
        envs = VectorConstraintWrapper(cartpoles(mode, num_envs=2), rrr)
        envs.reset(seed=3)
        for _ in range(2):
            envs.step(np.array([1, 0]))
        observations, rewards, terminated, _, info = envs.step(np.array([1, 0]))
        assert terminated.tolist() == [True, False]
        assert info["cost"].tolist() == [1.0, 0.0]
        if mode is AutoresetMode.SAME_STEP:
            assert observations[:, -1].tolist() == [0, 3]
            assert info["final_obs"][0][-1] == 3 and info["_final_obs"].tolist() == [True, False]
            assert envs.core.states[:, 0].tolist() == [rrr.dfa.start, rrr.dfa.start]
        elif mode is AutoresetMode.NEXT_STEP:
            assert observations[:, -1].tolist() == [3, 3]
            observations, rewards, terminated, _, info = envs.step(np.array([1, 1]))
            assert observations[:, -1].tolist() == [0, 4]
            assert rewards.tolist() == [0.0, 1.0] and terminated.tolist() == [False, False]
            assert info["constraints"]["no-rrr"]["state"].tolist() == [rrr.dfa.start,
                                                                      rrr.dfa.step(0, "r")]
        else:
            with pytest.raises(TorchrlFLError, match=r"sub-envs \[0\] ended"):
                envs.step(np.array([1, 1]))
            observations, _ = envs.reset(options={"reset_mask": np.array([True, False])})
            assert observations[:, -1].tolist() == [0, 3]
            observations, *_ = envs.step(np.array([1, 1]))
            assert observations[:, -1].tolist() == [1, 4]
        envs.close()


def test_state_conditioned_constraint_reads_the_labels_of_the_observation_acted_in():
    tilt = Propositions(["tilt"])
    c = Constraint.from_regex("no-l-l-tilted", ".* l<tilt> l<tilt>", LR, propositions=tilt)

    def labeling(observations):
        return {"tilt": observations[:, 2] > 0.0}

    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        envs = VectorConstraintWrapper(cartpoles(mode), c, labeling=labeling)
        rng = np.random.default_rng(4)
        replays = [Replay([c]) for _ in range(B)]
        observations, info = envs.reset(seed=4)
        pending = np.zeros(B, dtype=bool)
        violations = 0
        for _ in range(300):
            actions = rng.integers(0, 2, B)
            labels = [{"tilt": bool(o[2] > 0.0)} for o in observations]
            observations, _, terminated, truncated, info = envs.step(actions)
            for b in range(B):
                if mode is AutoresetMode.NEXT_STEP and pending[b]:
                    replays[b].reset()
                    continue
                (v,), _, _ = replays[b].step(actions[b], labels[b])
                assert info["constraints"][c.name]["violation"][b] == v
                violations += v
            assert info["constraints"][c.name]["state"].tolist() == \
                [r.states[0] for r in replays]
            done = terminated | truncated
            if mode is AutoresetMode.SAME_STEP:
                for b in np.flatnonzero(done):
                    replays[b].reset()
            pending = done
        assert violations >= 5


def test_async_vector_env_gives_what_the_sync_one_gives():
    constraints = [Constraint.from_regex("no-dither", ".* (l r){2}", LR, penalty=-1.0),
                   Constraint.from_regex("no-rrr", ".* r r r", LR, reset="full")]
    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        sync = VectorConstraintWrapper(cartpoles(mode, 2), constraints)
        run = VectorConstraintWrapper(cartpoles(mode, 2, "async"), constraints)
        try:
            a, info_a = sync.reset(seed=5)
            b, info_b = run.reset(seed=5)
            rng = np.random.default_rng(5)
            for _ in range(120):
                actions = rng.integers(0, 2, 2)
                a, ra, ta, _, info_a = sync.step(actions)
                b, rb, tb, _, info_b = run.step(actions)
                np.testing.assert_allclose(a, b)
                assert ra.tolist() == rb.tolist() and ta.tolist() == tb.tolist()
                assert info_a["action_mask"].tolist() == info_b["action_mask"].tolist()
                for c in constraints:
                    for key in ("violation", "violations", "state"):
                        assert info_a["constraints"][c.name][key].tolist() == \
                            info_b["constraints"][c.name][key].tolist()
        finally:
            run.close()
            sync.close()


def test_dict_info_to_list_reads_the_infos():
    c = Constraint.from_regex("no-ll", ".* l l", LR)
    envs = gym.wrappers.vector.DictInfoToList(
        VectorConstraintWrapper(cartpoles(AutoresetMode.NEXT_STEP, 2), c))
    envs.reset(seed=0)
    _, _, _, _, infos = envs.step(np.array([0, 1]))
    assert [i["action_mask"].tolist() for i in infos] == [[0, 1], [1, 1]]
    assert [i["constraints"]["no-ll"]["state"] for i in infos] == [c.dfa.step(0, "l"),
                                                                   c.dfa.step(0, "r")]


def test_bad_input_is_refused_before_any_step():
    c = Constraint.from_regex("no-ll", ".* l l", LR)
    with pytest.raises(TorchrlFLError, match="expected a gymnasium.vector.VectorEnv"):
        VectorConstraintWrapper(gym.make("CartPole-v1"), c)
    with pytest.raises(TorchrlFLError, match="Box.*expected a gymnasium.spaces.Discrete"):
        VectorConstraintWrapper(gym.make_vec("Pendulum-v1", num_envs=2,
                                             vectorization_mode="sync"), c)
    with pytest.raises(TorchrlFLError, match="'Sometimes'.*expected a gymnasium.vector"):
        VectorConstraintWrapper(cartpoles(AutoresetMode.NEXT_STEP), c, autoreset_mode="Sometimes")
    odd = cartpoles(AutoresetMode.NEXT_STEP)
    odd.metadata = {**odd.metadata, "autoreset_mode": "every-other-step"}
    with pytest.raises(TorchrlFLError, match="'every-other-step'"):
        VectorConstraintWrapper(odd, c)
    three = Constraint.from_regex("no-ll", ".* l l", ["l", "r", "n"])
    with pytest.raises(TorchrlFLError, match="expected 2"):
        VectorConstraintWrapper(cartpoles(AutoresetMode.NEXT_STEP), three)
    envs = VectorConstraintWrapper(cartpoles(AutoresetMode.NEXT_STEP), c)
    envs.reset(seed=0)
    with pytest.raises(TorchrlFLError, match=r"shape \(4,\)"):
        envs.step(np.array([0, 1]))
    with pytest.raises(TorchrlFLError, match="shape"):
        envs.step(np.array([0.0, 1.0, 0.0, 1.0]))
    with pytest.raises(TorchrlFLError, match="action 2 is out of range"):
        envs.step(np.array([0, 1, 2, 0]))
    with pytest.raises(TorchrlFLError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.array([True, False, False])})
    tilt = Constraint.from_regex("t", ".* l<tilt>", LR, propositions=Propositions(["tilt"]))
    envs = VectorConstraintWrapper(cartpoles(AutoresetMode.NEXT_STEP), tilt,
                                   labeling=lambda o: {"tilt": o[:, 2] > 0})
    envs.reset(seed=0)
    bad = VectorConstraintWrapper(cartpoles(AutoresetMode.NEXT_STEP), tilt,
                                  labeling=lambda o: {"tilt": bool(o[0, 2] > 0)})
    with pytest.raises(TorchrlFLError, match="numpy bool array of shape"):
        bad.reset(seed=0)


class Tagged(gym.Wrapper):
    """CartPole whose info says the step count, and ``reset=True`` in reset's info."""

    def reset(self, **kwargs):
        self.t = 0
        observation, info = self.env.reset(**kwargs)
        return observation, {**info, "reset": True}

    def step(self, action):
        self.t += 1
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, "t": self.t}


def test_a_full_reset_gives_the_infos_gymnasium_gives_a_done_sub_env():
    rrr = Constraint.from_regex("no-rrr", ".* r r r", LR, reset="full")

    def tagged(mode):
        return gym.vector.SyncVectorEnv([lambda: Tagged(gym.make("CartPole-v1"))] * 2,
                                        autoreset_mode=mode)

    envs = VectorConstraintWrapper(tagged(AutoresetMode.SAME_STEP), rrr)
    envs.reset(seed=0)
    for _ in range(2):
        envs.step(np.array([1, 0]))
    _, _, terminated, _, info = envs.step(np.array([1, 0]))
    assert terminated.tolist() == [True, False]
    assert info["_final_info"].tolist() == [True, False]
    assert info["final_info"]["t"][0] == 3 and info["final_info"]["_t"].tolist() == [True, False]
    assert info["reset"].tolist()[0] and info["_reset"].tolist() == [True, False]
    assert info["t"].tolist()[1] == 3 and info["_t"].tolist() == [False, True]

    envs = VectorConstraintWrapper(tagged(AutoresetMode.NEXT_STEP), rrr)
    envs.reset(seed=0)
    for _ in range(3):
        _, _, terminated, _, info = envs.step(np.array([1, 0]))
    assert terminated.tolist() == [True, False] and info["t"].tolist() == [3, 3]
    _, rewards, _, _, info = envs.step(np.array([0, 0]))
    assert rewards.tolist() == [0.0, 1.0]
    assert info["_reset"].tolist() == [True, False] and info["t"][1] == 4
    assert info["_t"].tolist() == [False, True]  # the unseen step's info is not reported


def decode_one_hot(flat, constraints):
    """The states of a ``"box"`` observation's tail, each block checked to be a one-hot."""
    sizes = [c.num_states for c in constraints]
    tail = flat[len(flat) - sum(sizes):]
    states, start = [], 0
    for size in sizes:
        block = tail[start:start + size]
        assert sorted(block.tolist()) == [0.0] * (size - 1) + [1.0]
        states.append(int(np.argmax(block)))
        start += size
    return states


@pytest.mark.parametrize("mode", MODES[:2], ids=lambda m: m.value)
def test_augmented_observations_are_in_the_spaces_and_carry_the_replayed_states(mode):
    # Random unmasked actions: "partial" and "full" violations, forced resets included; a
    # "dict" and a "box" wrapper in lockstep, checked against each other and the replay.
    constraints = [Constraint.from_regex("no-dither", ".* (l r){2}", LR),
                   Constraint.from_regex("no-l4", ".* l{4}", LR, reset="full")]
    dict_envs = VectorConstraintWrapper(cartpoles(mode), constraints, augment="dict")
    box_envs = VectorConstraintWrapper(cartpoles(mode), constraints, augment="box")
    assert box_envs.single_observation_space.shape == (5 + 5 + 5,)
    assert box_envs.observation_space.shape == (B, 15)
    assert dict_envs.observation_space["constraints"].shape == (B, 2)
    replays = [Replay(constraints) for _ in range(B)]
    rng = np.random.default_rng(3)

    def check(obs_dict, obs_box):
        assert dict_envs.observation_space.contains(obs_dict)
        assert box_envs.observation_space.contains(obs_box)
        for b in range(B):
            row = {"observation": obs_dict["observation"][b],
                   "constraints": obs_dict["constraints"][b]}
            assert dict_envs.single_observation_space.contains(row)
            assert box_envs.single_observation_space.contains(obs_box[b])
            assert obs_dict["constraints"][b].tolist() == replays[b].states
            assert decode_one_hot(obs_box[b], constraints) == replays[b].states
        np.testing.assert_array_equal(obs_box[:, :5], obs_dict["observation"])

    obs_dict, _ = dict_envs.reset(seed=2)
    obs_box, _ = box_envs.reset(seed=2)
    check(obs_dict, obs_box)
    pending = np.zeros(B, dtype=bool)
    forced = finals = 0
    for _ in range(300):
        actions = rng.integers(0, 2, B)
        obs_dict, _, term_d, trunc_d, info_d = dict_envs.step(actions)
        obs_box, _, term_b, trunc_b, info_b = box_envs.step(actions)
        assert term_d.tolist() == term_b.tolist() and trunc_d.tolist() == trunc_b.tolist()
        done = term_d | trunc_d
        for b in range(B):
            if mode is AutoresetMode.NEXT_STEP and pending[b]:
                replays[b].reset()
            else:
                _, _, terminate = replays[b].step(actions[b])
                forced += terminate
                if mode is AutoresetMode.SAME_STEP and done[b]:
                    last = replays[b].states
                    assert info_d["final_obs"][b]["constraints"].tolist() == last
                    assert box_envs.single_observation_space.contains(info_b["final_obs"][b])
                    assert decode_one_hot(info_b["final_obs"][b], constraints) == last
                    np.testing.assert_array_equal(info_b["final_obs"][b][:5],
                                                  info_d["final_obs"][b]["observation"])
                    finals += 1
                    replays[b].reset()
        check(obs_dict, obs_box)
        pending = done
    assert forced >= 10
    if mode is AutoresetMode.SAME_STEP:
        assert finals >= 10
    dict_envs.close()
    box_envs.close()


def test_unknown_augment_is_refused_before_any_step():
    c = Constraint.from_regex("no-dither", ".* (l r){2}", LR)
    with pytest.raises(TorchrlFLError, match="augment must be one of"):
        VectorConstraintWrapper(cartpoles(AutoresetMode.NEXT_STEP), c, augment="onehot")
