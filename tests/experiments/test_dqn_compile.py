"""The compiled DQN update (``compile=True``) against the eager one, from the same state."""

from __future__ import annotations

import torch

from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.dqn import DQNLearner
from torchrl_fl.experiments.envs import make_constraints
from torchrl_fl.experiments.training import EnvFactory


def _params(learner: DQNLearner) -> dict[str, torch.Tensor]:
    """Online and target parameters of the learner's loss, by name."""
    return {k: v.detach().clone() for k, v in learner.loss.state_dict().items()}


def test_compiled_updates_match_eager_updates():
    """Same buffer, same draws: the compiled updates give the eager losses and parameters.

    The enforced, double-DQN, gradient-clipped configuration runs every part of the
    update (masked targets through the enforcer, the online argmax, clipping), and a
    target period of 2 updates copies the target network inside the window.
    """
    config = TrainConfig.from_preset(
        "minatar", method="dfa-onehot", enforce_train=True, double_dqn=True,
        max_grad_norm=0.5, batch_size=8, buffer_size=512, num_envs=4, train_every=4,
        target_update_frames=8, lr=1e-2, seed=11)
    constraints = make_constraints(config)
    env = EnvFactory(config, constraints, config.seed)()
    torch.manual_seed(3)
    data = env.rollout(48, break_when_any_done=False).reshape(-1)  # random actions
    learners = []
    for compiled in (False, True):
        torch.manual_seed(0)  # the same initial networks
        learner = DQNLearner(config.replace(compile=compiled), env, constraints)
        learner._store(data)
        learners.append(learner)
    eager, compiled = learners
    assert compiled.loss_of is not compiled._loss_of  # the compiled callable
    start = _params(eager)
    for name, value in _params(compiled).items():
        torch.testing.assert_close(value, start[name], rtol=0, atol=0)

    losses = {}
    for learner in learners:
        torch.manual_seed(5)  # the same minibatches
        learner.updates_due = 6.0
        seen = []
        original = learner.gradient_step

        def record(batch, step=original, seen=seen):
            loss = step(batch)
            seen.append(float(loss))
            return loss

        learner.gradient_step = record
        learner._update()
        losses[learner] = seen
        assert learner.updates == 6

    assert len(losses[eager]) == 6
    torch.testing.assert_close(torch.tensor(losses[compiled]), torch.tensor(losses[eager]),
                               rtol=1e-4, atol=1e-6)
    after_eager, after_compiled = _params(eager), _params(compiled)
    moved = [k for k in after_eager if not torch.equal(after_eager[k], start[k])]
    assert any("target" in k for k in moved) and any("target" not in k for k in moved)
    for name, value in after_compiled.items():
        torch.testing.assert_close(value, after_eager[name], rtol=1e-4, atol=1e-5)
    # the target network is a copy of the online one, taken after the last full period
    assert compiled.target_updater.counter == eager.target_updater.counter
