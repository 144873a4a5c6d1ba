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


def test_masked_dqn_is_the_enforcer_in_training():
    from torchrl_fl import ConstraintEnforcer
    from torchrl_fl.experiments.agents import make_agent
    from torchrl_fl.experiments.envs import make_constraints, make_env

    config = TrainConfig(method="masked")
    cs = make_constraints(config)
    env = make_env(config.game, cs, method=config.method)
    agent = make_agent(config, env, cs)
    assert isinstance(agent.value_network, ConstraintEnforcer)
    assert agent.policy[-1].action_mask_key == agent.value_network.mask_key
    assert config.shaping is False


def test_both_recipes_add_the_potential_in_training_only():
    from torchrl_fl.experiments import runs
    from torchrl_fl.experiments.envs import make_constraints, make_env
    from torchrl_fl.transforms import PotentialShaping

    for algo in ("dqn", "ppo"):
        config = TrainConfig(algo=algo, potential="distance", penalty=-4.0, num_envs=2,
                             frames_per_batch=8)
        cs = make_constraints(config)
        for training, expected in ((True, 1), (False, 0)):
            env = make_env(config.game, cs, **runs.env_kwargs(config, training=training))
            found = [t for t in env.transform if isinstance(t, PotentialShaping)]
            assert len(found) == expected
            if found:
                d = cs[0].dfa.distance_to_violation()
                assert found[0].potential_table(0).tolist() == pytest.approx(
                    [-4.0 * 0.9 ** int(x) for x in d])
                assert found[0].gamma == config.gamma
            env.close()


def test_dqn_lagrangian_prices_the_cost_with_the_multiplier(tmp_path):
    import torch
    from tensordict import TensorDict

    from torchrl_fl.experiments.envs import make_constraints
    from torchrl_fl.experiments.lagrange import LagrangianPenalty

    config = TrainConfig(method="lagrangian", constraints=("no-1d-dithering",
                                                           "no-1d-overactuating"))
    penalty = LagrangianPenalty.from_config(config, make_constraints(config))
    penalty.multiplier.value.copy_(torch.tensor([0.5, 2.0]))
    v1, v2 = penalty.cost_keys
    batch = TensorDict({("next", "reward"): torch.tensor([[1.0], [0.0], [3.0]]),
                        v1: torch.tensor([[True], [False], [True]]),
                        v2: torch.tensor([[True], [True], [False]])}, [3])
    assert penalty.apply(batch)["next", "reward"].squeeze(-1).tolist() == [-1.5, -2.0, 2.5]
    assert LagrangianPenalty.from_config(config.replace(method="baseline"), []) is None
    # in training, the multiplier rises over a zero budget (the greedy-random agent violates)
    run = recipes.train(TrainConfig(
        method="lagrangian", cost_budget=0.0, lagrange_method="gradient", lagrange_lr=0.5,
        total_frames=512, init_random_frames=64, batch_size=16, num_envs=4,
        frames_per_batch=64, log="none", output_dir=str(tmp_path)))
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["learner"]["multiplier"]["value"].item() > 0.0
