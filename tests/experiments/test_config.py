from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchrl_fl.experiments.config import MAX_SEED, METHODS, PRESETS, ConfigError, TrainConfig
from torchrl_fl.experiments.methods import get_method

# The paper's section 5.1, field by field.
PAPER_5_1 = {
    "game": "ALE/Breakout-v5",
    "loss": "l1",  # mean absolute error
    "lr": 2.5e-4,  # Adam
    "gamma": 0.99,
    "eps_start": 1.0,
    "eps_end": 0.1,
    "eps_frames": 10_000_000,
    "buffer_size": 1_000_000,
    "frame_stack": 4,
    "batch_size": 32,
    "train_every": 4,
    "target_update_frames": 10_000,
    "total_frames": 10_000_000,
    "penalty": -1000.0,
}


def test_paper_atari_is_section_5_1():
    config = TrainConfig.from_preset("paper-atari")
    assert {k: config.value(k) for k in PAPER_5_1} == PAPER_5_1
    assert config.preset == "paper-atari"
    assert config.atari.reward_clip is True  # Mnih et al.; the penalty is added after clipping
    assert config.dqn.double_dqn is False and config.max_grad_norm is None


def test_minatar_preset_values():
    config = TrainConfig.from_preset("minatar")
    assert config.game == "MinAtar/Breakout-v1"
    dqn = config.dqn
    assert (dqn.loss, dqn.batch_size, dqn.buffer_size) == ("smooth_l1", 32, 100_000)
    assert (dqn.eps_start, dqn.eps_end, dqn.eps_frames) == (1.0, 0.1, 100_000)
    assert config.dqn.init_random_frames == 5_000
    # a target update every 1000 gradient updates
    assert config.dqn.target_update_frames / config.dqn.train_every == 1000
    assert config.atari.reward_clip is False
    assert config.penalty < 0


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("method", METHODS)
def test_round_trip_through_json(preset, method):
    if PRESETS[preset].get("algo", "dqn") not in get_method(method).algos:
        with pytest.raises(ConfigError, match=f"method={method!r} is not trained by algo="):
            TrainConfig.from_preset(preset, method=method)
        return
    config = TrainConfig.from_preset(preset, method=method, seed=7, run_name="x")
    data = json.loads(json.dumps(config.to_dict()))
    assert TrainConfig.from_dict(data) == config
    assert data["constraints"] == list(config.constraints)


def test_overrides_and_lists():
    config = TrainConfig.from_preset("paper-atari", lr=1e-4, constraints=["a", "b"])
    assert config.lr == 1e-4 and config.dqn.loss == "l1"
    assert config.constraints == ("a", "b")


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"method": "dfa-twohot"}, ["method", "'dfa-twohot'", "baseline"]),
        ({"loss": "huber"}, ["loss", "'huber'", "smooth_l1"]),
        ({"reset": "soft"}, ["reset", "partial"]),
        ({"log": "comet"}, ["log", "csv", "mlflow"]),
        ({"batch_size": 0}, ["batch_size", ">= 1"]),
        ({"seed": -1}, ["seed"]),
        ({"lr": 0.0}, ["lr"]),
        ({"gamma": 1.5}, ["gamma", "[0, 1]"]),
        ({"enforce_train": "yes"}, ["enforce_train"]),
        ({"constraints": "no-1d-dithering"}, ["constraints", "sequence"]),
        ({"num_envs": 3, "frames_per_batch": 8}, ["frames_per_batch", "multiple"]),
        ({"method": "dfa-onehot", "constraints": ()}, ["constraint"]),
        ({"run_name": "a/b"}, ["run_name"]),
        ({"max_grad_norm": -1.0}, ["max_grad_norm"]),
        ({"max_grad_norm": math.inf}, ["max_grad_norm=inf", "finite", "> 0"]),
        ({"lr": math.inf}, ["lr=inf", "finite", "> 0"]),
        ({"lr": math.nan}, ["lr=nan", "finite"]),
        ({"penalty": math.inf}, ["penalty=inf", "<= 0"]),
        ({"penalty": -math.inf}, ["penalty=-inf", "<= 0"]),
        ({"penalty": 10.0}, ["penalty=10.0", "<= 0"]),
        ({"eps_end": math.nan}, ["eps_end=nan", "[0, 1]"]),
        ({"batch_size": 100_000_000}, ["batch_size=100000000", "buffer_size=100000"]),
        ({"seed": 2**64}, ["seed=18446744073709551616", str(MAX_SEED)]),
        ({"constraints": ("no-1d-dithering", "no-1d-dithering")},
         ["'no-1d-dithering' more than once"]),
        ({"device": "foo"}, ["device='foo'", "'cuda:N'"]),
        ({"device": "meta"}, ["device='meta'", "'cpu'"]),
        ({"game": "Breakout"}, ["game='Breakout'", "NAME-vN", "ALE/Breakout-v5"]),
    ],
)
def test_bad_values_name_the_field(changes, words):
    with pytest.raises(ConfigError) as info:
        TrainConfig(**changes)
    for word in words:
        assert word in str(info.value)
    assert isinstance(info.value, ValueError)


def test_unknown_preset_and_field():
    with pytest.raises(ConfigError, match="minatar"):
        TrainConfig.from_preset("atari-100k")
    with pytest.raises(ConfigError, match="learning_rate"):
        TrainConfig.from_preset("minatar", learning_rate=1.0)


def test_run_name_is_stable_and_derived():
    a = TrainConfig(method="dfa-onehot", seed=3)
    assert a.name == TrainConfig(method="dfa-onehot", seed=3).name
    assert a.name != a.replace(seed=4).name
    assert a.name.endswith("__s3") and "dfa-onehot" in a.name and "/" not in a.name
    assert a.replace(run_name="mine").name == "mine"


def test_shaping_is_off_only_for_the_baseline():
    assert [TrainConfig(method=m, algo=get_method(m).algos[0]).shaping for m in METHODS] == [
        False, True, True, True, True, False, False]


def test_limits_are_accepted():
    # The edges of each range are valid values, and the largest seed seeds what training seeds.
    config = TrainConfig(seed=MAX_SEED, penalty=0.0, batch_size=100_000, buffer_size=100_000,
                         gamma=1.0, max_grad_norm=1e9, device="cuda:1")
    assert (config.seed, config.dqn.batch_size, config.device) == (MAX_SEED, 100_000, "cuda:1")
    np.random.seed(config.seed + 1000 * 8 + 64)  # worker 8, env 64: still below 2**32
    torch.manual_seed(config.seed)


def test_bad_values_are_refused_through_from_preset_too():
    with pytest.raises(ConfigError, match="more than once"):
        TrainConfig.from_preset("minatar", constraints=["no-1d-dithering"] * 2)
    with pytest.raises(ConfigError, match="lr=inf"):
        TrainConfig().replace(lr=math.inf)


# ------------------------------------------------------------------ sections

def _other_value(name, value):
    """A valid value of setting ``name`` other than ``value``."""
    special = {"algo": "ppo", "game": "ALE/Pong-v5", "constraints": ("no-1d-overactuating",),
               "method": "dfa-onehot", "collector": "ray", "device": "cuda:1", "loss": "l2",
               "reset": "none", "potential": "distance", "lagrange_method": "gradient",
               "log": "none", "run_name": "my-run", "max_grad_norm": 3.0, "output_dir": "x",
               "preset": "mine", "num_workers": 2, "eps_end": 0.05, "gamma": 0.5, "gae_lambda": 0.5,
               "repeat_action_probability": 0.5, "penalty": -3.0, "eps_start": 0.5,
               "buffer_size": 200_000, "frames_per_batch": 16, "actions": ("n", "l", "r")}
    if name in special:
        return special[name]
    if isinstance(value, bool):
        return not value
    return value + 1 if isinstance(value, int) else value + 0.125


def test_every_setting_has_one_flat_name_and_one_home():
    from torchrl_fl.experiments.config import SECTIONS
    from torchrl_fl.experiments.flags import flat_hints

    default = TrainConfig(num_workers=1)  # so that collector="ray" is valid too
    names = TrainConfig.setting_names()
    assert len(set(names)) == len(names) == len(flat_hints(TrainConfig))
    assert set(names) == set(flat_hints(TrainConfig)) == set(default.to_dict())
    homes = {}
    for name in names:
        changed = default.replace(**{name: _other_value(name, default.value(name))})
        common = [n for n in names if not any(hasattr(getattr(default, k), n) for k in SECTIONS)]
        moved = [key for key in SECTIONS if getattr(changed, key) != getattr(default, key)]
        moved += ["common"] * any(changed.value(n) != default.value(n) for n in common)
        # the value lands in exactly one section (or in the common part), under its own name
        assert moved in (["common"], [k for k in SECTIONS if hasattr(getattr(changed, k), name)])
        assert changed.value(name) == _other_value(name, default.value(name))
        assert changed.to_dict()[name] == changed.value(name) or name in ("constraints", "actions")
        homes[name] = moved[0]
    assert homes["batch_size"] == "dqn" and homes["ppo_epochs"] == "ppo"
    assert homes["lagrange_kp"] == "lagrangian" and homes["frame_skip"] == "atari"
    assert homes["log_every_frames"] == "output" and homes["seed"] == "common"


def test_sections_are_checked_on_their_own_and_whole():
    from torchrl_fl.experiments.config import DQNSettings, PPOSettings

    with pytest.raises(ConfigError, match="batch_size=0 must be an int >= 1"):
        DQNSettings(batch_size=0)
    with pytest.raises(ConfigError, match="clip_epsilon=-1"):
        PPOSettings(clip_epsilon=-1)
    config = TrainConfig(dqn=DQNSettings(batch_size=64), buffer_size=128, seed=3)
    assert (config.dqn.batch_size, config.dqn.buffer_size, config.seed) == (64, 128, 3)
    assert config.replace(dqn=DQNSettings()).dqn == DQNSettings()
    with pytest.raises(ConfigError, match="dqn=.*DQNSettings"):
        TrainConfig(dqn={"batch_size": 64})
    # a check across sections: PPO's minibatches divide the common batch
    with pytest.raises(ConfigError, match="num_minibatches=3"):
        TrainConfig(algo="ppo", frames_per_batch=8, num_minibatches=3)
    with pytest.raises(ConfigError, match="Unknown TrainConfig setting 'learning_rate'"):
        TrainConfig(learning_rate=1.0)
    with pytest.raises(ConfigError, match="learning_rate"):
        TrainConfig().replace(learning_rate=1.0)
    with pytest.raises(ConfigError, match="Unknown TrainConfig setting 'dqn'"):
        TrainConfig().value("dqn")
