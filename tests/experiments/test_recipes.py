"""recipes.train dispatches on config.algo with the caller's keyword arguments."""

from __future__ import annotations

import pytest

from torchrl_fl import TorchrlFLError
from torchrl_fl.experiments import recipes
from torchrl_fl.experiments.config import ConfigError, TrainConfig


@pytest.mark.parametrize("algo", ["dqn", "ppo"])
def test_train_dispatches_on_algo(monkeypatch, algo, tmp_path):
    calls = []
    module = recipes.recipe_module(algo)
    monkeypatch.setattr(module, "train",
                        lambda config, **kw: calls.append((algo, config, kw)) or tmp_path)
    config = TrainConfig(algo=algo)
    out = recipes.train(config, progress=False, resume=True, callback=None)
    assert out == tmp_path
    assert calls == [(algo, config, {"progress": False, "resume": True, "callback": None})]


def test_bad_algo_is_a_config_error():
    with pytest.raises(ConfigError, match=r"algo='sac' is not a training recipe.*'dqn', 'ppo'"):
        TrainConfig(algo="sac")
    with pytest.raises(TorchrlFLError, match="algo='sac'"):
        recipes.recipe_module("sac")


def test_run_names_keep_dqn_and_prefix_other_recipes():
    assert TrainConfig(seed=1).name == "MinAtar-Breakout-v1__baseline__no-1d-dithering__s1"
    assert (TrainConfig(algo="ppo", seed=1).name
            == "MinAtar-Breakout-v1__ppo-baseline__no-1d-dithering__s1")
