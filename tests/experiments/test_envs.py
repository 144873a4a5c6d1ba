from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.config import METHODS, ConfigError, TrainConfig
from torchrl_fl.experiments.envs import (
    check_device,
    check_game,
    make_constraints,
    make_env,
)
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.modules import ConstraintEnforcer

MINATAR = "MinAtar/Breakout-v1"  # actions n l r
ALE = "ALE/Breakout-v5"  # actions NOOP FIRE RIGHT LEFT
DITHER = "no-1d-dithering"


@pytest.mark.parametrize("num_envs", [1, 3])
@pytest.mark.parametrize("method", ["baseline", "action-history"])
def test_minatar_specs(num_envs, method):
    cs = make_constraints(MINATAR, [DITHER, "no-1d-overactuating"], penalty=-10.0)
    env = make_env(MINATAR, cs, method=method, seed=0, num_envs=num_envs)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].dtype == torch.bool
    assert td["observation"].shape[-3:] == (10, 10, 4)
    assert ("action_history" in td.keys()) == (method == "action-history")
    assert tuple(td["action_mask"].shape[-1:]) == (3,)
    env.close()


def test_minatar_parallel_specs():
    cs = make_constraints(MINATAR, [DITHER])
    env = make_env(MINATAR, cs, seed=0, num_envs=2, parallel=True)
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_ale_specs_and_frames():
    cs = make_constraints(ALE, [DITHER], penalty=-1000.0)
    env = make_env(ALE, cs, method="dfa-onehot", seed=0, reward_clip=True, end_of_life=True,
                   noop_max=2)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "observation"].shape == (5, 4, 84, 84)
    assert td["next", "observation"].dtype == torch.uint8
    assert td["next", "end-of-life"].shape == (5, 1)
    env.close()


def _play(env, actions):
    """The ``next`` entries of playing ``actions``, across episodes (auto reset)."""
    td = env.reset()
    out = []
    for a in actions:
        td["action"] = torch.as_tensor(a)
        step, td = env.step_and_maybe_reset(td)
        out.append(step["next"].clone())
    return torch.stack(out)


def _episode_sums(reward, done):
    sums, total = [], 0.0
    for r, d in zip(reward.view(-1).tolist(), done.view(-1).tolist(), strict=True):
        total += r
        sums.append(total)
        total = 0.0 if d else total
    return torch.tensor(sums).view(-1, 1)


def test_shaping_adds_penalty_per_violation():
    penalty = -7.0
    cs = make_constraints(MINATAR, [DITHER, "no-1d-overactuating"], penalty=penalty)
    # n l r l r l r r r r r n ...: dithering violations, then an overactuating one
    actions = [0, 1, 2, 1, 2, 1, 2, 2, 2, 2, 2, 0] * 8
    shaped = _play(make_env(MINATAR, cs, seed=3, shaping=True), actions)
    raw = _play(make_env(MINATAR, cs, seed=3, shaping=False), actions)
    assert shaped.shape == raw.shape
    violations = sum(shaped["constraints", c.name, "violation"].float() for c in cs)
    assert violations.sum() >= 3
    torch.testing.assert_close(shaped["reward"], raw["reward"] + penalty * violations)
    assert bool(raw["done"].any())  # several episodes were played
    # the logged episode reward is the raw one in both
    expected = _episode_sums(raw["reward"], raw["done"])
    torch.testing.assert_close(shaped["episode_reward"], expected)
    torch.testing.assert_close(raw["episode_reward"], expected)


def test_ale_penalty_is_added_after_sign_clipping():
    cs = make_constraints(ALE, [DITHER], penalty=-1000.0)
    kwargs = dict(seed=1, noop_max=0, end_of_life=True)
    # FIRE, then dither (RIGHT=2, LEFT=3) while the ball is in play
    actions = [1] + [3, 2] * 40
    clipped = _play(make_env(ALE, cs, reward_clip=True, **kwargs), actions)
    raw = _play(make_env(ALE, cs, reward_clip=False, shaping=False, **kwargs), actions)
    violation = clipped["constraints", DITHER, "violation"].float()
    assert violation.sum() > 0
    torch.testing.assert_close(clipped["reward"], raw["reward"].sign() - 1000.0 * violation)


def test_make_constraints_from_config_and_errors():
    config = TrainConfig(constraints=(DITHER,), penalty=-3.0, reset="full")
    (c,) = make_constraints(config)
    assert (c.name, c.penalty, c.reset) == (DITHER, -3.0, "full")
    assert c.alphabet.action_symbols == ("n", "l", "r")
    with pytest.raises(ValueError, match="no-such-preset"):
        make_constraints(MINATAR, ["no-such-preset"])
    with pytest.raises(ValueError, match="MinAtar/Nope-v1"):
        make_constraints("MinAtar/Nope-v1", [DITHER])
    ale_constraint = make_constraints(ALE, [DITHER])
    with pytest.raises(ConfigError, match="make_constraints"):
        make_env(MINATAR, ale_constraint)
    with pytest.raises(ConfigError, match="method"):
        make_env(MINATAR, [], method="dfa-twohot")
    with pytest.raises(ConfigError, match=f"{DITHER!r} is named more than once"):
        make_constraints(MINATAR, [DITHER, DITHER])


def test_check_game_refuses_an_atari_id_under_the_minatar_network():
    check_game(MINATAR)
    check_game(ALE)
    with pytest.raises(ConfigError, match=r"'Breakout-v4' has observations of shape "
                                          r"\(210, 160, 3\).*\[10, 10, C\].*'ALE/Breakout-v5'"):
        check_game("Breakout-v4")
    with pytest.raises(ValueError, match="MinAtar/Nope-v1"):
        check_game("MinAtar/Nope-v1")
    # make_agent checks the env it is given, for callers that build their own
    env = make_env(ALE, [])
    with pytest.raises(ConfigError, match=r"'MinAtar/Breakout-v1' has observations of shape "
                                          r"\(4, 84, 84\)"):
        make_agent(TrainConfig(game=MINATAR), env, [])
    env.close()


@pytest.mark.parametrize("device,match", [
    ("foo", "is not a torch device"), ("meta", "cannot run agents"),
    ("cuda", "is not available"), ("cuda:99", "is not available")])
def test_check_device(device, match):
    if device.startswith("cuda") and torch.cuda.device_count() > 99:
        pytest.skip("a machine with 100 GPUs")
    if device == "cuda" and torch.cuda.is_available():
        assert check_device(device).type == "cuda"
        return
    with pytest.raises(ConfigError, match=f"device={device!r} {match}"):
        check_device(device)
    assert check_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("method", METHODS)
def test_make_agent_per_method(method):
    config = TrainConfig(method=method, constraints=(DITHER, "no-1d-overactuating"),
                         history_k=4, embedding_dim=3)
    cs = make_constraints(config)
    env = make_env(config.game, cs, method=method, num_envs=2, history_k=4)
    agent = make_agent(config, env, cs)
    expected_aug = {"baseline": 0, "no-augmentation": 0, "action-history": 4 * 3,
                    "dfa-onehot": sum(c.num_states for c in cs), "dfa-embedding": 2 * 3,
                    "masked": 0, "lagrangian": 0}[method]
    network = next(m for m in agent.q_actor.modules() if hasattr(m, "aug_dim"))
    assert network.aug_dim == expected_aug
    td = agent.policy(env.reset())
    assert td["action_value"].shape == (2, 3)
    assert td["action"].shape == (2,)
    if get_method(method).mask:  # masked DQN: the enforcer in training, on the same Q-actor
        assert isinstance(agent.value_network, ConstraintEnforcer)
        assert agent.value_network.q_actor is agent.q_actor
    else:
        assert agent.value_network is agent.q_actor
    env.close()


def test_make_agent_enforced_training():
    config = TrainConfig(method="dfa-onehot", enforce_train=True)
    cs = make_constraints(config)
    env = make_env(config.game, cs, method=config.method)
    agent = make_agent(config, env, cs)
    assert isinstance(agent.value_network, ConstraintEnforcer)
    assert agent.policy[0] is agent.value_network
    assert agent.policy[-1].action_mask_key == "action_mask"
    # the enforcer wraps the very same Q-actor (shared parameters)
    assert agent.value_network.q_actor is agent.q_actor


@pytest.mark.parametrize("names", [["no-1d-dithering"], ["ale-breakout-no-moving-away"]],
                         ids=["pixels", "pixels+ram"])
@pytest.mark.parametrize("frame_skip", [1, 4])
def test_atari_stack_steps_frame_skip_emulator_frames(frame_skip, names):
    """The ALE's own frame counter is the oracle: ``frame_skip`` frames per agent step."""
    env = make_env(ALE, make_constraints(ALE, names), frame_skip=frame_skip, noop_max=0,
                   seed=0)
    ale = env.base_env._env.unwrapped.ale
    env.rollout(10, break_when_any_done=False)
    assert ale.getEpisodeFrameNumber() == 10 * frame_skip


def test_several_constraints_are_monitored_by_one_constraint_set():
    # Three constraints share "action_mask": one ConstraintSet monitors them (its first
    # monitor writes the tally the others' joint rule reads); one constraint, one monitor.
    from torchrl_fl.transforms import ConstraintMonitor, ConstraintSet

    names = ["no-1d-dithering", "no-1d-overactuating", "breakout-no-moving-away"]
    env = make_env(MINATAR, make_constraints(MINATAR, names), seed=0, num_envs=2)
    sets = [t for t in env.transform if isinstance(t, ConstraintSet)]
    assert len(sets) == 1
    assert not any(isinstance(t, ConstraintMonitor) for t in env.transform)
    assert [m.constraint.name for m in sets[0].monitors] == names
    assert [m.write_tally for m in sets[0].monitors] == [True, False, False]
    td = env.rollout(5)
    assert td["next", "action_mask"].any(-1).all()  # the joint rule: never all False
    for name in names:
        assert td["next", "constraints", name, "violation"].shape == (2, 5, 1)
    one = make_env(MINATAR, make_constraints(MINATAR, names[:1]))
    assert [t.write_tally for t in one.transform if isinstance(t, ConstraintMonitor)] == [False]
    assert not any(isinstance(t, ConstraintSet) for t in one.transform)


def test_make_env_is_under_100_lines():
    import inspect

    from torchrl_fl.experiments import envs

    lengths = {name: len(inspect.getsource(f).splitlines())
               for name, f in inspect.getmembers(envs, inspect.isfunction)
               if f.__module__ == envs.__name__}
    assert lengths["make_env"] < 100 and max(lengths.values()) < 100, lengths


@pytest.mark.parametrize("reset", ["full", "partial", "none"])
@pytest.mark.parametrize("method", ["baseline", "action-history"])
def test_batched_minatar_stack_steps_like_the_gymnasium_vector_stack(reset, method):
    # make_env batches MinAtar envs with MinAtarEnv; the same transforms over TorchRL's
    # GymWrapper around gymnasium's SyncVectorEnv (autoreset disabled) must give the same
    # data at every step, across resets (full mode: the monitor's done resets the game).
    import functools

    import gymnasium
    from torchrl.envs import GymWrapper, TransformedEnv

    from torchrl_fl.games.minatar_env import MinAtarEnv

    seed, num_envs = int(torch.randint(0, 2**20, ())), 4
    cs = make_constraints(MINATAR, [DITHER, "no-1d-overactuating"], penalty=-10.0, reset=reset)
    ours = make_env(MINATAR, cs, method=method, seed=seed, num_envs=num_envs, history_k=3)
    assert isinstance(ours.base_env, MinAtarEnv)
    vector = gymnasium.vector.SyncVectorEnv(
        [functools.partial(gymnasium.make, MINATAR)] * num_envs,
        autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    theirs = TransformedEnv(GymWrapper(vector, categorical_action_encoding=True, device="cpu"),
                            ours.transform.clone())
    theirs.set_seed(seed)
    assert ours.full_observation_spec == theirs.full_observation_spec
    gen = torch.Generator().manual_seed(seed)
    td_ours, td_theirs = ours.reset(), theirs.reset()
    violations = 0
    for _ in range(300):
        action = torch.randint(0, 3, (num_envs,), generator=gen)
        td_ours["action"], td_theirs["action"] = action, action.clone()
        out_ours, td_ours = ours.step_and_maybe_reset(td_ours)
        out_theirs, td_theirs = theirs.step_and_maybe_reset(td_theirs)
        assert (out_ours == out_theirs).all()
        assert (td_ours == td_theirs).all()
        violations += int(out_ours["next", "constraints", DITHER, "violation"].sum())
    assert violations > 0
