"""The DQN target with and without training-time enforcement, checked numerically."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss

from torchrl_fl.automata import ActionAlphabet
from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments.dqn import _ParamsView, _QValueView
from torchrl_fl.modules import ConstraintEnforcer

GAMMA = 0.9
PRED = 100.0  # every current Q-value; above every target, so target = PRED - sqrt(td_error)


def _constraint():
    # over l r n: two l in a row violate; in the state after an l, l is forbidden
    return Constraint.from_regex("no-ll", ".* l l", ActionAlphabet(["l", "r", "n"]))


def _q_actor(spec):
    """Q(s) = s: the observation holds the Q-values (a Linear layer set to the identity)."""
    torch.manual_seed(0)
    net = nn.Linear(3, 3)
    with torch.no_grad():
        net.weight.copy_(torch.eye(3))
        net.bias.zero_()
    return QValueActor(net, in_keys=["observation"], spec=spec)


def _batch(c, space):
    after_l = c.dfa.run(["l"])
    start = c.start
    next_q = torch.tensor(
        [
            [5.0, 1.0, 2.0],  # plain max 5 is l, forbidden after l: masked max 2
            [5.0, 1.0, 2.0],  # from the start state l is allowed: both 5
            [5.0, 1.0, 2.0],  # terminated: no bootstrap
            [-1.0, -3.0, -2.0],  # negative values: masked max -2, plain -1
        ]
    )
    next_state = torch.tensor([after_l, start, after_l, after_l])
    reward = torch.tensor([[1.0], [0.5], [2.0], [0.0]])
    terminated = torch.tensor([[False], [False], [True], [False]])
    # the stored action of sample 0 is l taken after an l (e.g. unmasked exploration):
    # the prediction must still read the raw Q-value, not a masked finfo.min
    actions = torch.tensor([0, 1, 2, 0])
    state = torch.tensor([after_l, start, start, start])
    action = nn.functional.one_hot(actions, 3) if space == "one-hot" else actions
    n = len(actions)
    batch = TensorDict(
        {
            "observation": torch.full((n, 3), PRED),
            c.state_key: state,
            "action": action,
            "next": {
                "observation": next_q,
                c.state_key: next_state,
                "reward": reward,
                "done": terminated.clone(),
                "terminated": terminated,
            },
        },
        [n],
    )
    masked_max = torch.tensor([2.0, 5.0, 2.0, -2.0])
    plain_max = next_q.max(-1).values
    not_done = (~terminated).float().squeeze(-1)
    r = reward.squeeze(-1)
    return batch, r + GAMMA * not_done * masked_max, r + GAMMA * not_done * plain_max


def _loss(value_network, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loss = DQNLoss(value_network, loss_function="l1", delay_value=True, **kwargs)
    loss.make_value_estimator(gamma=GAMMA)
    return loss


def _target_from_loss(loss, batch):
    batch = batch.clone()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = loss(batch)
    assert torch.isfinite(out["loss"])
    return PRED - batch["td_error"].squeeze(-1).sqrt(), out["loss"]


@pytest.mark.parametrize("space", ["one-hot", "categorical"])
@pytest.mark.parametrize("double_dqn", [False, True])
@pytest.mark.parametrize("view", [False, True], ids=["enforcer", "training-view"])
def test_target_uses_masked_max_with_enforcer_and_plain_max_without(space, double_dqn, view):
    c = _constraint()
    spec = OneHot(3) if space == "one-hot" else Categorical(3)
    batch, masked_target, plain_target = _batch(c, space)
    assert not torch.allclose(masked_target, plain_target)  # the batch tells them apart

    enforcer = ConstraintEnforcer(_q_actor(spec), [c])
    # the view train() gives the loss: the Q-actor's parameters, the enforcer's forward
    enforced = (_loss(_ParamsView(enforcer), double_dqn=double_dqn, action_space=spec) if view
                else _loss(enforcer, double_dqn=double_dqn))
    plain = _loss(_q_actor(spec), double_dqn=double_dqn)
    assert enforced.action_space == plain.action_space == space.replace("-", "_")

    for loss, expected in ((enforced, masked_target), (plain, plain_target)):
        target, value = _target_from_loss(loss, batch)
        torch.testing.assert_close(target, expected)
        torch.testing.assert_close(value, (PRED - expected).mean())
        if not double_dqn:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                direct = loss.value_estimator.value_estimate(
                    batch.clone(), target_params=loss.target_value_network_params
                )
            torch.testing.assert_close(direct.squeeze(-1), expected)


def test_enforced_loss_trains_the_shared_network():
    c = _constraint()
    q_actor = _q_actor(Categorical(3))
    enforcer = ConstraintEnforcer(q_actor, [c])
    loss = _loss(enforcer)
    batch, _, _ = _batch(c, "categorical")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loss(batch.clone())["loss"].backward()
    linear = q_actor.module[0].module
    assert linear.weight.grad is not None and linear.weight.grad.abs().sum() > 0
    # the optimizer sees the network's parameters only, no constraint table
    names = {name for name, _ in loss.named_parameters()}
    assert names and not any("_violation" in n or "_allowed" in n for n in names)


@pytest.mark.parametrize("double_dqn", [False, True])
def test_target_of_a_state_conditioned_constraint_reads_the_next_labels(double_dqn):
    # ".* n<x>": n is forbidden exactly where x holds in the next observation.
    from torchrl_fl.automata import Propositions

    c = Constraint.from_regex("no-n-under-x", ".* n<x>", ActionAlphabet(["l", "r", "n"]),
                              propositions=Propositions(["x"]))
    spec = Categorical(3)
    next_q = torch.tensor([[1.0, 2.0, 5.0], [1.0, 2.0, 5.0], [4.0, -1.0, 6.0]])
    x_next = torch.tensor([[True], [False], [True]])
    reward = torch.tensor([[1.0], [0.0], [0.5]])
    not_done = torch.zeros(3, 1, dtype=torch.bool)
    n = 3
    batch = TensorDict({
        "observation": torch.full((n, 3), PRED), c.state_key: torch.zeros(n, dtype=torch.long),
        ("labels", "x"): torch.zeros(n, 1, dtype=torch.bool), "action": torch.tensor([0, 1, 2]),
        "next": {"observation": next_q, c.state_key: torch.zeros(n, dtype=torch.long),
                 ("labels", "x"): x_next, "reward": reward, "done": not_done.clone(),
                 "terminated": not_done.clone()}}, [n])
    # the max over the actions allowed under the next labels, by hand
    allowed_max = torch.tensor([2.0, 5.0, 4.0])
    expected = reward.squeeze(-1) + GAMMA * allowed_max
    loss = _loss(ConstraintEnforcer(_q_actor(spec), [c]), double_dqn=double_dqn)
    target, _ = _target_from_loss(loss, batch)
    torch.testing.assert_close(target, expected)


@pytest.mark.parametrize("space", ["one-hot", "categorical"])
@pytest.mark.parametrize("double_dqn", [False, True])
def test_plain_actor_view_gives_the_actors_loss_gradients_and_names(space, double_dqn):
    """The loss through ``_QValueView`` equals the loss on the ``QValueActor`` itself."""
    spec = OneHot(3) if space == "one-hot" else Categorical(3)
    gen = torch.Generator().manual_seed(7)
    for trial in range(5):  # random transitions and networks
        n = 16
        actions = torch.randint(0, 3, (n,), generator=gen)
        done = torch.rand(n, 1, generator=gen) < 0.3
        batch = TensorDict({
            "observation": torch.randn(n, 3, generator=gen),
            "action": nn.functional.one_hot(actions, 3) if space == "one-hot" else actions,
            "next": {"observation": torch.randn(n, 3, generator=gen),
                     "reward": torch.randn(n, 1, generator=gen), "done": done.clone(),
                     "terminated": done},
        }, [n])
        actor = _q_actor(spec)
        with torch.no_grad():
            for p in actor.parameters():
                p.copy_(torch.randn(p.shape, generator=gen))
        viewed = _loss(_QValueView(actor), double_dqn=double_dqn, action_space=spec)
        plain = _loss(actor, double_dqn=double_dqn)
        assert list(viewed.state_dict()) == list(plain.state_dict())
        with torch.no_grad():  # a target network that differs from the online one
            for p in viewed.target_value_network_params.values(True, True):
                p.add_(1.0)
            for p in plain.target_value_network_params.values(True, True):
                p.add_(1.0)
        grads = []
        for loss in (viewed, plain):
            out = batch.clone()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                value = loss(out)["loss"]
            (grad,) = torch.autograd.grad(value, [loss.value_network_params["module", "0",
                                                                            "module", "weight"]])
            grads.append((value, out["td_error"], grad))
        for a, b in zip(*grads, strict=True):
            torch.testing.assert_close(a, b)
        assert grads[0][2].abs().sum() > 0, trial
