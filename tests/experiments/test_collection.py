"""The training loop's collection: the compiled collection policy and the metrics of a batch."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from torchrl_fl.experiments import training
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints


def _learner(algo: str):
    if algo == "dqn":
        from torchrl_fl.experiments.dqn import DQNLearner

        return DQNLearner
    from torchrl_fl.experiments.ppo import PPOLearner

    return PPOLearner


def _collected_actions(config: TrainConfig, batches: int) -> torch.Tensor:
    """The actions ``batches`` batches of the recipe's collector take, from fixed seeds."""
    constraints = make_constraints(config)
    torch.manual_seed(0)  # the same network weights
    factory = training.EnvFactory(config, constraints, config.seed)
    env = factory()
    learner = _learner(config.algo)(config, env, constraints)
    learner.explore(config.total_frames // 2)  # DQN: epsilon between its ends
    torch.manual_seed(1)  # the same exploration draws
    collector = training.make_collector(config, factory, env, learner.policy)
    try:
        batch = iter(collector)
        return torch.stack([next(batch)["action"].clone() for _ in range(batches)])
    finally:
        collector.shutdown()


@pytest.mark.parametrize("preset", ["minatar", "ppo-minatar"])
def test_the_compiled_policy_collects_the_eager_policys_actions(preset):
    # Epsilon-greedy (DQN) and sampling (PPO) draw random numbers inside the compiled graph.
    config = TrainConfig.from_preset(preset, num_envs=3, frames_per_batch=24, total_frames=2000,
                                     init_random_frames=0, constraints=("no-1d-dithering",),
                                     seed=int(torch.randint(0, 2**16, ())))
    eager = _collected_actions(config, batches=3)
    compiled = _collected_actions(config.replace(compile=True), batches=3)
    assert eager.shape == (3, 3, 8)
    assert len(eager.unique()) > 1  # the draws vary, so equal actions mean equal draws
    assert torch.equal(eager, compiled)


def _batch(done: list[list[bool]], reward: list[list[float]], steps: list[list[int]],
           count: list[list[int]], q=None):
    from tensordict import TensorDict

    envs, length = len(done), len(done[0])
    next_td = TensorDict({
        "done": torch.tensor(done).unsqueeze(-1),
        "episode_reward": torch.tensor(reward).unsqueeze(-1),
        "step_count": torch.tensor(steps).unsqueeze(-1),
        "constraints": {"c": {"count": torch.tensor(count).unsqueeze(-1)}},
    }, [envs, length])
    data = TensorDict({"next": next_td}, [envs, length])
    if q is not None:
        data["chosen_action_value"] = torch.tensor(q).unsqueeze(-1)
    return data


def test_metrics_add_batch_reads_the_unflattened_batch(tmp_path):
    # [envs, steps] batches: only the episodes that ended count, whatever the layout.
    gen = torch.Generator().manual_seed(int(torch.randint(0, 2**16, ())))
    envs, steps = 3, 5
    done = torch.rand(envs, steps, generator=gen) < 0.4
    done[0, 0] = True
    reward = torch.randn(envs, steps, generator=gen)
    length = torch.randint(1, 50, (envs, steps), generator=gen)
    count = torch.randint(0, 4, (envs, steps), generator=gen)
    q = torch.randn(envs, steps, generator=gen)
    metrics = training.Metrics(tmp_path / "metrics.csv", ["c"], None, 0)
    metrics.add_batch(_batch(done.tolist(), reward.tolist(), length.tolist(), count.tolist(),
                             q.tolist()), [("constraints", "c", "count")])
    row = metrics.row(envs * steps, 0, math.nan, math.nan)
    ended = [(float(reward[i, t]), int(length[i, t]), int(count[i, t]))
             for i in range(envs) for t in range(steps) if done[i, t]]
    assert row["episodes"] == len(ended)
    assert row["episode_reward"] == pytest.approx(sum(r for r, _, _ in ended) / len(ended))
    assert row["episode_length"] == pytest.approx(sum(n for _, n, _ in ended) / len(ended))
    assert row["violations/c"] == pytest.approx(sum(c for _, _, c in ended) / len(ended))
    assert row["q_value"] == pytest.approx(float(q.mean()), rel=1e-5)
    assert math.isnan(row["projected"])  # no projection in these batches: an empty cell


def test_metrics_projected_is_the_share_of_moved_steps_over_the_window(tmp_path):
    gen = torch.Generator().manual_seed(int(torch.randint(0, 2**16, ())))
    metrics = training.Metrics(tmp_path / "metrics.csv", ["c"], None, 0)
    moved = []
    for _ in range(3):  # three batches in one window
        batch = _batch([[False] * 4] * 2, [[0.0] * 4] * 2, [[1] * 4] * 2, [[0] * 4] * 2)
        flags = torch.rand(2, 4, 1, generator=gen) < 0.3
        batch["next", "constraints", "projected"] = flags
        metrics.add_batch(batch, [("constraints", "c", "count")])
        moved += flags.reshape(-1).tolist()
    row = metrics.row(24, 0, math.nan, math.nan)
    assert row["projected"] == pytest.approx(sum(moved) / len(moved))
    assert math.isnan(metrics.row(24, 0, math.nan, math.nan)["projected"])  # a new window
    with (tmp_path / "metrics.csv").open() as f:
        written = list(csv.DictReader(f))
    assert float(written[0]["projected"]) == pytest.approx(sum(moved) / len(moved))
    assert written[1]["projected"] == ""
