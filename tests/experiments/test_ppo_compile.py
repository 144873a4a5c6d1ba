"""The PPO learner's compiled update (``config.compile``) on the CPU: the eager update's values."""

from __future__ import annotations

import pytest
import torch
from torch._dynamo.utils import counters
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_fl.experiments import ppo, training
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny networks: one torch thread."""


@pytest.mark.parametrize("method", ["masked", "lagrangian"])
def test_compiled_update_equals_the_eager_update_from_the_same_state(tmp_path, method):
    """Masked (MaskedCategorical in the loss) and Lagrangian (the cost critic's loss) updates."""
    config = TrainConfig.from_preset(
        "ppo-minatar", method=method, total_frames=512, num_envs=4, frames_per_batch=128,
        num_minibatches=2, ppo_epochs=1, log="none", output_dir=str(tmp_path),
        constraints=("no-1d-dithering",))
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, 0)()
    eager = ppo.PPOLearner(config, env, cs)
    compiled = ppo.PPOLearner(config.replace(compile=True), env, cs)
    compiled.load_state_dict(eager.state_dict())
    start = [p.detach().clone() for p in eager.params]
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(32, eager.policy, break_when_any_done=False)
    batch = data.clone()
    eager.advantages(batch)
    flat = batch.reshape(-1).select(*eager.minibatch_keys, strict=False)
    graphs = counters["stats"]["unique_graphs"]
    for _ in range(3):
        minibatch = flat[torch.randperm(flat.numel())[:flat.numel() // 2]]
        got, expected = compiled.step(minibatch.clone()), eager.step(minibatch.clone())
        assert torch.allclose(got, expected, rtol=1e-5, atol=1e-6)
        for p, q in zip(compiled.params, eager.params, strict=True):
            assert torch.allclose(p, q, atol=1e-6)
    assert counters["stats"]["unique_graphs"] > graphs  # the update was compiled
    # a whole batch (one epoch: its permutation is drawn before any compiled call)
    torch.manual_seed(3)
    compiled.learn(data.clone(), 128)
    torch.manual_seed(3)
    eager.learn(data.clone(), 128)
    assert compiled.updates == eager.updates == 5
    for p, q in zip(compiled.params, eager.params, strict=True):
        assert torch.allclose(p, q, atol=1e-5)
    assert any((q - s).abs().max() > 1e-4 for q, s in zip(eager.params, start, strict=True))
