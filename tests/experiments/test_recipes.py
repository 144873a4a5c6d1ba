"""recipes.train dispatches on config.algo; the one training loop drives any learner."""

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
    with pytest.raises(ConfigError, match=r"algo='td3' is not a training recipe.*'dqn', 'ppo', "
                       r"'sac'"):
        TrainConfig(algo="td3")
    with pytest.raises(TorchrlFLError, match="algo='td3'"):
        recipes.recipe_module("td3")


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
    from torchrl_fl.experiments import training
    from torchrl_fl.experiments.envs import make_constraints, make_env
    from torchrl_fl.transforms import PotentialShaping

    for algo in ("dqn", "ppo"):
        config = TrainConfig(algo=algo, potential="distance", penalty=-4.0, num_envs=2,
                             frames_per_batch=8)
        cs = make_constraints(config)
        for in_training, expected in ((True, 1), (False, 0)):
            env = make_env(config.game, cs, **training.env_kwargs(config, training=in_training))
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
    from torchrl_fl.experiments.training import EpisodeCostMultiplier

    config = TrainConfig(method="lagrangian", constraints=("no-1d-dithering",
                                                           "no-1d-overactuating"))
    penalty = EpisodeCostMultiplier.for_method(config, make_constraints(config))
    penalty.multiplier.value.copy_(torch.tensor([0.5, 2.0]))
    v1, v2 = penalty.cost_keys
    batch = TensorDict({("next", "reward"): torch.tensor([[1.0], [0.0], [3.0]]),
                        v1: torch.tensor([[True], [False], [True]]),
                        v2: torch.tensor([[True], [True], [False]])}, [3])
    assert penalty.price(batch)["next", "reward"].squeeze(-1).tolist() == [-1.5, -2.0, 2.5]
    assert EpisodeCostMultiplier.for_method(config.replace(method="baseline"), []) is None
    # in training, the multiplier rises over a zero budget (the greedy-random agent violates)
    run = recipes.train(TrainConfig(
        method="lagrangian", cost_budget=0.0, lagrange_method="gradient", lagrange_lr=0.5,
        total_frames=512, init_random_frames=64, batch_size=16, num_envs=4,
        frames_per_batch=64, log="none", output_dir=str(tmp_path)))
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["learner"]["multiplier"]["value"].item() > 0.0


class _RandomLearner:
    """The smallest learner: a uniform random policy that counts the frames it is given."""

    def __init__(self, config, env, constraints):
        from torchrl.envs.utils import RandomPolicy

        from torchrl_fl.experiments.agents import make_agent

        self.policy = RandomPolicy(env.full_action_spec)
        self.q_actor = make_agent(config, env, constraints).q_actor
        self.updates, self.seen, self.explored = 0, [], []

    def learn(self, data, frames):
        self.seen.append((tuple(data.shape), frames))
        self.updates += 1
        return {"seen": float(frames)}

    def explore(self, frames):
        self.explored.append(frames)

    def metrics(self):
        return {"loss": 0.5, "epsilon": 1.0}

    def state_dict(self):
        return {"updates": self.updates}

    def load_state_dict(self, state):
        self.updates = state["updates"]


def test_the_loop_drives_any_learner_and_resumes_it(tmp_path):
    import csv

    import torch

    from torchrl_fl.experiments import training

    config = TrainConfig(total_frames=96, num_envs=2, frames_per_batch=32,
                         log_every_frames=32, checkpoint_every_frames=64,
                         output_dir=str(tmp_path))
    learners = []

    def make(*args):
        learners.append(_RandomLearner(*args))
        return learners[-1]

    run = training.train(config, make, callback=lambda row: row["frames"] >= 64)
    first = learners[0]
    assert first.seen == [((2, 16), 32), ((2, 16), 64)] and first.explored == [0, 32, 64]
    saved = torch.load(run / "checkpoint.pt", weights_only=False)
    assert (saved["frames"], saved["updates"], saved["learner"]) == (64, 2, {"updates": 2})
    assert not (run / "final.pt").exists()  # stopped by the callback
    training.train(config, make)
    assert learners[1].seen == [((2, 16), 96)] and learners[1].updates == 3
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["frames"], r["updates"], r["loss"], r["epsilon"]) for r in rows] == [
        ("32", "1", "0.5", "1.0"), ("64", "2", "0.5", "1.0"), ("96", "3", "0.5", "1.0")]
    final = torch.load(run / "final.pt", weights_only=True)
    assert (final["frames"], final["updates"]) == (96, 3)
    logged = (run / "logs" / "scalars" / "train" / "seen.csv").read_text().split()
    assert logged == ["32,32.0", "64,64.0", "96,96.0"]
