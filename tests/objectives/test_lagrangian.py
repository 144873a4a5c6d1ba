"""LagrangeMultiplier on synthetic cost streams; PPOLagrangianLoss on a hand-built batch."""

from __future__ import annotations

import random

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor

from torchrl_fl import TorchrlFLError
from torchrl_fl.objectives import LagrangeMultiplier, LagrangianError, PPOLagrangianLoss


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny tensors: one torch thread."""


@pytest.mark.parametrize("method", ["gradient", "pid"])
def test_multiplier_rises_above_budget_and_falls_to_zero_below(method):
    m = LagrangeMultiplier(budget=2.0, method=method, lr=0.1, kp=0.05, ki=0.1, kd=0.2)
    values = [m.update(5.0).item() for _ in range(10)]
    assert values[0] > 0 and all(b > a for a, b in zip(values, values[1:], strict=False))
    falling = [m.update(0.5).item() for _ in range(200)]
    assert falling[0] < values[-1]
    assert all(b <= a + 1e-7 for a, b in zip(falling, falling[1:], strict=False))
    assert min(falling) == 0.0 and falling[-1] == 0.0  # reaches zero and stays, never below


def test_gradient_multiplier_follows_the_sign_of_the_excess_on_a_random_stream():
    rng = random.Random(0)
    m = LagrangeMultiplier(budget=[1.0, 0.0], lr=0.3)
    for _ in range(500):
        cost = [rng.choice([0.0, 0.5, 1.0, 3.0]), rng.choice([0.0, 0.0, 1.0])]
        before = m.value.clone()
        after = m.update(cost)
        for i, budget in enumerate((1.0, 0.0)):
            assert after[i] >= 0.0
            expected = max(0.0, before[i].item() + 0.3 * (cost[i] - budget))
            assert after[i].item() == pytest.approx(expected, rel=1e-5, abs=1e-6)


def test_pid_multiplier_never_negative_on_a_random_stream():
    rng = random.Random(1)
    m = LagrangeMultiplier(budget=1.0, method="pid", kp=1.0, ki=0.2, kd=0.5)
    seen = [m.update(rng.uniform(0, 3)).item() for _ in range(300)]
    assert min(seen) >= 0.0 and max(seen) > 0.0


@pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf"), [1.0, -1.0]])
def test_a_budget_below_zero_is_refused(bad):
    with pytest.raises(LagrangianError, match="budget"):
        LagrangeMultiplier(budget=bad)
    assert issubclass(LagrangianError, TorchrlFLError)


def test_bad_method_and_cost_size_are_refused():
    with pytest.raises(LagrangianError, match="method='adam' is not a multiplier update"):
        LagrangeMultiplier(budget=1.0, method="adam")
    with pytest.raises(LagrangianError, match="must be 2 finite number"):
        LagrangeMultiplier(budget=[1.0, 1.0]).update([1.0, 2.0, 3.0])


def _gae(rewards, values, next_values, dones, terminated, gamma, lmbda):
    """Plain-Python GAE over one trajectory (done cuts the recursion)."""
    adv, out = 0.0, [0.0] * len(rewards)
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] * (1 - terminated[t]) - values[t]
        adv = delta + gamma * lmbda * (1 - dones[t]) * adv
        out[t] = adv
    return out


def _constant(value, out_key):
    value = torch.as_tensor(value, dtype=torch.float32)

    class Constant(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.bias = torch.nn.Parameter(value.clone())

        def forward(self, obs):
            return self.bias.expand(*obs.shape[:-1], value.numel()) + 0.0 * obs[..., :1]

    return TensorDictModule(Constant(), ["observation"], [out_key])


def _batch(T=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(1, T, 1, dtype=torch.bool)
    done[0, 4] = done[0, 9] = True
    terminated = done.clone()
    terminated[0, 9] = False  # a truncation: bootstraps from the next value
    return TensorDict({
        "observation": torch.randn(1, T, 3, generator=g),
        "action": torch.randint(0, 2, (1, T), generator=g),
        "action_log_prob": torch.full((1, T), -0.6931),
        "next": {
            "observation": torch.randn(1, T, 3, generator=g),
            "reward": torch.randn(1, T, 1, generator=g),
            "done": done, "terminated": terminated,
            "c1": torch.rand(1, T, 1, generator=g) < 0.3,
            "c2": torch.rand(1, T, 1, generator=g) < 0.5,
        },
    }, [1, T])


def _loss(lam, gamma=0.9, lmbda=0.8):
    net = TensorDictModule(torch.nn.Linear(3, 2), ["observation"], ["logits"])
    actor = ProbabilisticActor(net, in_keys=["logits"], return_log_prob=True,
                               distribution_class=torch.distributions.Categorical)
    m = LagrangeMultiplier(budget=[0.0, 0.0])
    m.value.copy_(torch.tensor(lam))
    return PPOLagrangianLoss(actor, _constant([0.7], "state_value"),
                             _constant([0.2, -0.4], "cost_value"), m,
                             cost_keys=["c1", "c2"], gamma=gamma, lmbda=lmbda)


def test_advantage_is_reward_advantage_minus_lambda_times_cost_advantages():
    td = _batch()
    loss = _loss([0.5, 2.0])
    loss.compute_advantages(td)
    n = td["next"]
    flat = {k: n[k].reshape(-1).float().tolist() for k in ("reward", "done", "terminated",
                                                           "c1", "c2")}
    T = td.shape[-1]
    a_r = _gae(flat["reward"], [0.7] * T, [0.7] * T, flat["done"], flat["terminated"], 0.9, 0.8)
    a_1 = _gae(flat["c1"], [0.2] * T, [0.2] * T, flat["done"], flat["terminated"], 0.9, 0.8)
    a_2 = _gae(flat["c2"], [-0.4] * T, [-0.4] * T, flat["done"], flat["terminated"], 0.9, 0.8)
    expected = [r - 0.5 * c1 - 2.0 * c2 for r, c1, c2 in zip(a_r, a_1, a_2, strict=True)]
    assert td["reward_advantage"].reshape(-1).tolist() == pytest.approx(a_r, abs=1e-5)
    assert td["cost_advantage"][0, :, 0].tolist() == pytest.approx(a_1, abs=1e-5)
    assert td["cost_advantage"][0, :, 1].tolist() == pytest.approx(a_2, abs=1e-5)
    assert td["advantage"].reshape(-1).tolist() == pytest.approx(expected, abs=1e-5)


def test_loss_trains_the_cost_critic_and_reports_the_multiplier():
    loss = _loss([0.5, 2.0])
    out = loss(_batch())
    total = out["loss_objective"] + out["loss_critic"] + out["loss_cost_critic"]
    total.backward()
    assert loss.cost_critic.module.bias.grad.abs().sum() > 0
    assert out["lagrange_multiplier"].tolist() == [0.5, 2.0]
    # with lambda = 0 the policy sees the reward advantage only
    td = _batch()
    _loss([0.0, 0.0]).compute_advantages(td)
    assert torch.equal(td["advantage"], td["reward_advantage"])


def test_missing_cost_key_and_key_count_are_clear_errors():
    td = _batch()
    del td["next", "c2"]
    with pytest.raises(LagrangianError, match=r"The cost \('next', 'c2'\) is missing"):
        _loss([1.0, 1.0]).compute_advantages(td)
    with pytest.raises(LagrangianError, match="1 cost key"):
        PPOLagrangianLoss(_loss([0, 0]).actor_network, _constant([0.0], "state_value"),
                          _constant([0.0, 0.0], "cost_value"), LagrangeMultiplier([0.0, 0.0]),
                          cost_keys=["c1"])
