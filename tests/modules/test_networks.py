from __future__ import annotations

import pickle

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss

from torchrl_fl.modules.networks import (
    AugmentedQNetwork,
    ImageInput,
    make_q_actor,
    minatar_dqn,
    mlp_dqn,
    nature_dqn,
)


def _minatar_obs(*batch, channels=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(*batch, 10, 10, channels, generator=g) > 0.7


class _OneHot(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, s):
        return nn.functional.one_hot(s, self.dim).float()


def _StubAugmentation(dim):
    """Writes a one-hot of a stored int as "augmentation" (stands in for the encoders)."""
    return TensorDictModule(_OneHot(dim), in_keys=["dfa_state"], out_keys=["augmentation"])


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_minatar_output_shape(batch):
    net = minatar_dqn(in_channels=6, num_actions=4, aug_dim=3)
    out = net(_minatar_obs(*batch, channels=6), torch.zeros(*batch, 3))
    assert out.shape == (*batch, 4)
    assert out.dtype == torch.float32


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_nature_output_shape(batch):
    net = nature_dqn(num_actions=18, aug_dim=10)
    frames = torch.randint(0, 256, (*batch, 4, 84, 84), dtype=torch.uint8)
    assert net(frames, torch.zeros(*batch, 10)).shape == (*batch, 18)


def test_nature_layers_match_the_paper():
    net = nature_dqn(num_actions=6, aug_dim=7)
    convs = [m for m in net.trunk.modules() if isinstance(m, nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (32, (8, 8), (4, 4)),
        (64, (4, 4), (2, 2)),
        (64, (3, 3), (1, 1)),
    ]
    linears = [m for m in net.head.modules() if isinstance(m, nn.Linear)]
    # augmentation enters the penultimate (hidden) FC layer, not the output layer
    assert [(lin.in_features, lin.out_features) for lin in linears] == [(3136 + 7, 512), (512, 6)]


def test_minatar_layers():
    net = minatar_dqn(in_channels=10, num_actions=6, aug_dim=2)
    convs = [m for m in net.trunk.modules() if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [(10, 16, (3, 3))]
    linears = [m for m in net.head.modules() if isinstance(m, nn.Linear)]
    assert [(lin.in_features, lin.out_features) for lin in linears] == [(1024 + 2, 128), (128, 6)]


def test_channels_last_permutation_is_inside_the_network():
    obs = _minatar_obs(3, channels=4)
    torch.manual_seed(0)
    net_last = minatar_dqn(4, 3, channels_last=True)
    torch.manual_seed(0)
    net_first = minatar_dqn(4, 3, channels_last=False)
    expected = net_first(obs.permute(0, 3, 1, 2).float())
    torch.testing.assert_close(net_last(obs), expected)
    # and the channel axis really matters: a transposed grid gives other values
    assert not torch.allclose(net_last(obs.transpose(1, 2)), expected)


def test_image_input_scales_integers_only():
    frames = torch.full((1, 4, 2, 2), 255, dtype=torch.uint8)
    assert ImageInput()(frames).max().item() == pytest.approx(1.0)
    assert ImageInput()(torch.ones(1, 4, 2, 2, dtype=torch.bool)).max().item() == 1.0
    assert ImageInput()(torch.full((1, 1, 2, 2), 3.0)).max().item() == 3.0


def test_augmentation_changes_outputs():
    torch.manual_seed(0)
    net = minatar_dqn(4, 3, aug_dim=5)
    obs = _minatar_obs(4)
    a = torch.zeros(4, 5)
    b = torch.zeros(4, 5)
    b[:, 2] = 1.0
    assert not torch.allclose(net(obs, a), net(obs, b))


def test_gradients_flow_into_augmentation_path():
    torch.manual_seed(0)
    net = nature_dqn(num_actions=4, aug_dim=3)
    frames = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    aug = torch.randn(2, 3, requires_grad=True)
    net(frames, aug).sum().backward()
    assert aug.grad is not None and aug.grad.abs().sum() > 0
    first = net.head[0]
    assert first.weight.grad[:, -3:].abs().sum() > 0  # weights reading the augmentation
    assert all(p.grad is not None for p in net.trunk.parameters())


def test_augmentation_argument_checks():
    net = minatar_dqn(4, 3, aug_dim=2)
    obs = _minatar_obs(2)
    with pytest.raises(ValueError, match="augmentation vector of size 2"):
        net(obs)
    with pytest.raises(ValueError, match="last dimension 2"):
        net(obs, torch.zeros(2, 3))
    plain = minatar_dqn(4, 3)
    with pytest.raises(ValueError, match="aug_dim=0"):
        plain(obs, torch.zeros(2, 2))


def test_trunk_features_measured_from_obs_shape():
    trunk = nn.Sequential(nn.Flatten(-2, -1), nn.Linear(6, 7))
    net = AugmentedQNetwork(trunk, 8, 2, 1, obs_shape=(2, 3))
    assert net.trunk_features == 7
    assert net(torch.zeros(5, 2, 3), torch.ones(5, 1)).shape == (5, 2)
    with pytest.raises(ValueError, match="trunk_features"):
        AugmentedQNetwork(trunk, 8, 2, 1)
    with pytest.raises(ValueError, match="hidden must be an int >= 1, got 0"):
        AugmentedQNetwork(trunk, 0, 2, 1, trunk_features=7)


def test_make_q_actor_plain_and_augmented():
    spec = OneHot(3)
    torch.manual_seed(0)
    plain = make_q_actor(minatar_dqn(4, 3), spec)
    assert isinstance(plain, QValueActor)
    td = TensorDict({"observation": _minatar_obs(5)}, [5])
    plain(td)
    assert td["action"].shape == (5, 3)
    assert (td["action"].argmax(-1) == td["action_value"].argmax(-1)).all()

    torch.manual_seed(0)
    actor = make_q_actor(
        minatar_dqn(4, 3, aug_dim=4),
        Categorical(3),
        obs_key="pixels",
        augmentation_module=_StubAugmentation(4),
    )
    assert isinstance(actor, QValueActor)
    assert set(actor.in_keys) == {"pixels", "dfa_state"}
    obs = _minatar_obs(6)
    out0 = actor(TensorDict({"pixels": obs, "dfa_state": torch.zeros(6, dtype=torch.long)}, [6]))
    out1 = actor(TensorDict({"pixels": obs, "dfa_state": torch.ones(6, dtype=torch.long)}, [6]))
    assert out0["action"].shape == (6,)
    assert out0["augmentation"].shape == (6, 4)
    assert not torch.allclose(out0["action_value"], out1["action_value"])


def test_make_q_actor_rejects_module_without_augmentation_key():
    bad = TensorDictModule(lambda s: s.float(), in_keys=["s"], out_keys=["feat"])
    with pytest.raises(ValueError, match="must write 'augmentation'"):
        make_q_actor(minatar_dqn(4, 3, aug_dim=1), OneHot(3), augmentation_module=bad)


def test_q_actor_trains_with_dqn_loss_and_pickles():
    torch.manual_seed(0)
    actor = make_q_actor(
        minatar_dqn(4, 3, aug_dim=4), OneHot(3), augmentation_module=_StubAugmentation(4)
    )
    loss = DQNLoss(actor, delay_value=True)
    n = 8
    batch = TensorDict(
        {
            "observation": _minatar_obs(n),
            "dfa_state": torch.randint(0, 4, (n,)),
            "action": nn.functional.one_hot(torch.randint(0, 3, (n,)), 3),
            "next": {
                "observation": _minatar_obs(n, seed=1),
                "dfa_state": torch.randint(0, 4, (n,)),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )
    loss(batch)["loss"].backward()
    head = actor.module[0].module[1].module.head
    assert head[0].weight.grad[:, -4:].abs().sum() > 0
    clone = pickle.loads(pickle.dumps(actor))
    td = TensorDict(
        {"observation": _minatar_obs(n), "dfa_state": torch.zeros(n, dtype=torch.long)}, [n]
    )
    torch.testing.assert_close(clone(td.clone())["action_value"], actor(td.clone())["action_value"])


def test_mlp_dqn_reads_flat_vectors_of_any_dtype_and_its_augmentation():
    net = mlp_dqn(obs_dim=4, num_actions=2, aug_dim=3)
    obs = torch.randn(5, 4)
    q = net(obs, torch.zeros(5, 3))
    assert q.shape == (5, 2)
    assert not torch.equal(net(obs, torch.ones(5, 3)), q)
    # float64 (Gymnasium's) and integer vectors are cast, not scaled: the same Q-values
    whole = torch.randint(-3, 4, (5, 4))
    torch.testing.assert_close(net(whole, torch.zeros(5, 3)), net(whole.float(), torch.zeros(5, 3)))
    torch.testing.assert_close(net(obs.double(), torch.zeros(5, 3)), q)
    # the layers: FC obs_dim -> hidden, then the augmented head [hidden + aug] -> hidden -> actions
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 64), (67, 64), (64, 2)]


@pytest.mark.parametrize("bad", [0, -1, 2.0, True])
def test_mlp_dqn_refuses_a_bad_size(bad):
    with pytest.raises(ValueError, match="obs_dim must be an int >= 1"):
        mlp_dqn(obs_dim=bad, num_actions=2)
