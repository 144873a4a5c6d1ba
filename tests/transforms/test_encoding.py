"""Encoders (modules) and the AugmentationTransform built on the same modules."""

from __future__ import annotations

import functools
import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from tests.transforms._helpers import lr_constraint, make_gym
from torchrl_fl import ActionHistory, ConstraintError, ConstraintMonitor
from torchrl_fl.modules.encoders import (
    ActionHistoryEncoder,
    AugmentationModule,
    EmbeddingStateEncoder,
    OneHotStateEncoder,
)
from torchrl_fl.transforms import AugmentationTransform

N2V = {"walk_length": 10, "walks_per_node": 5, "epochs": 20}


def test_one_hot_state_encoder_any_batch_shape():
    enc = OneHotStateEncoder(4)
    states = torch.tensor([[0, 3], [2, 1], [3, 3]])
    out = enc(states)
    assert out.shape == (3, 2, 4) and out.dtype == torch.float32
    assert torch.equal(out.argmax(-1), states) and torch.equal(out.sum(-1), torch.ones(3, 2))
    with pytest.raises(ConstraintError, match="num_states"):
        OneHotStateEncoder(0)


def test_embedding_encoder_from_a_table_and_from_node2vec():
    table = torch.arange(6.0).reshape(3, 2)
    enc = EmbeddingStateEncoder(table)
    assert enc(torch.tensor([2, 0])).tolist() == [[4.0, 5.0], [0.0, 1.0]]
    assert "table" in enc.state_dict() and not list(enc.parameters())
    trainable = EmbeddingStateEncoder(table, trainable=True)
    trainable(torch.tensor([1])).sum().backward()
    assert trainable.table.grad[1].tolist() == [1.0, 1.0] and trainable.table.grad[0].sum() == 0
    c = lr_constraint(".* l{3}")
    n2v = EmbeddingStateEncoder.from_constraint(c, dim=3, **N2V)
    assert n2v.table.shape == (c.num_states, 3) and n2v.out_features == 3
    from torchrl_fl.automata.embedding import node2vec_embedding

    assert torch.allclose(n2v.table, torch.tensor(node2vec_embedding(c.dfa, dim=3, **N2V)))
    with pytest.raises(ConstraintError, match="2-D"):
        EmbeddingStateEncoder(torch.zeros(3))


def test_action_history_encoder():
    enc = ActionHistoryEncoder(num_actions=3, k=2)
    out = enc(torch.tensor([[-1, 2], [0, 1]]))
    assert out.tolist() == [[0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 1, 0]]
    assert enc.out_features == 6
    with pytest.raises(ConstraintError, match=r"expected \[..., 2\]"):
        enc(torch.tensor([1, 2, 0]))
    with pytest.raises(ConstraintError, match="k must be"):
        ActionHistoryEncoder(3, 0)


def test_augmentation_module_concatenates_in_order():
    module = AugmentationModule([
        ("h", ActionHistoryEncoder(2, 2)),
        (("constraints", "c", "state"), OneHotStateEncoder(3)),
    ])
    td = TensorDict({"h": torch.tensor([[0, -1]]),
                     ("constraints", "c", "state"): torch.tensor([2])}, [1])
    assert module(td)["augmentation"].tolist() == [[1, 0, 0, 0, 0, 0, 1]]
    assert module.out_features == 7 and module.in_keys[1] == ("constraints", "c", "state")
    with pytest.raises(ConstraintError, match="missing"):
        module(TensorDict({"h": torch.tensor([[0, 1]])}, [1]))
    with pytest.raises(ConstraintError, match="at least one"):
        AugmentationModule({})
    with pytest.raises(ConstraintError, match="out_features"):
        AugmentationModule({"h": torch.nn.Identity()})
    a, b = lr_constraint(".* l{3}", name="a"), lr_constraint(".* r{2}", name="b")
    both = AugmentationModule.for_constraints([a, b], history=ActionHistoryEncoder(2, 4))
    assert both.out_features == a.num_states + b.num_states + 8
    assert both.in_keys == [a.state_key, b.state_key, "action_history"]
    emb = AugmentationModule.for_constraints([a], encoding="embedding", dim=2, **N2V)
    assert emb.out_features == 2
    with pytest.raises(ConstraintError, match="encoding"):
        AugmentationModule.for_constraints([a], encoding="two-hot")


def make_augmented(c, k=3):
    module = AugmentationModule.for_constraints([c], history=ActionHistoryEncoder(2, k))
    return TransformedEnv(make_gym(), Compose(ConstraintMonitor(c), ActionHistory(k),
                                             AugmentationTransform(module)))


def test_transform_in_env_matches_the_module():
    c = lr_constraint(".* (l r){2}")
    env = make_augmented(c)
    check_env_specs(env)
    spec = env.observation_spec["augmentation"]
    assert isinstance(spec, Unbounded) and spec.shape == (c.num_states + 6,)
    env.set_seed(0)
    rollout = env.rollout(40, break_when_any_done=False)
    module = env.transform[-1].module
    for td in (rollout, rollout["next"]):
        recomputed = module(td.select(*module.in_keys).clone())["augmentation"]
        assert torch.equal(td["augmentation"], recomputed)
        # the state's one-hot is the first block
        assert torch.equal(td["augmentation"][:, : c.num_states].argmax(-1), td[c.state_key])


def test_transform_in_a_batched_env_and_pickled():
    c = lr_constraint(".* l{2}")
    env = SerialEnv(2, functools.partial(make_augmented, c))
    check_env_specs(env)
    assert env.rollout(5)["next", "augmentation"].shape == (2, 5, c.num_states + 6)
    again = pickle.loads(pickle.dumps(make_augmented(c)))
    assert again.reset()["augmentation"][: c.num_states].tolist() == [1.0] + [0.0] * (
        c.num_states - 1)


def test_replay_buffer_transform_encodes_stored_ints():
    c = lr_constraint(".* l{2}")
    env = TransformedEnv(make_gym(), Compose(ConstraintMonitor(c), ActionHistory(3)))
    env.set_seed(0)
    rollout = env.rollout(30, break_when_any_done=False)
    module = AugmentationModule.for_constraints([c], history=ActionHistoryEncoder(2, 3))
    rb = ReplayBuffer(storage=LazyTensorStorage(50), transform=AugmentationTransform(module))
    rb.extend(rollout)
    assert "augmentation" not in rb.storage[:].keys()  # the storage keeps the ints
    sample = rb.sample(10)
    for td in (sample, sample["next"]):
        assert td["augmentation"].shape == (10, module.out_features)
        assert torch.equal(td["augmentation"][:, : c.num_states].argmax(-1), td[c.state_key])


def test_state_dict_round_trip_of_embedding_transform():
    c = lr_constraint(".* l{3}")
    enc = EmbeddingStateEncoder(torch.randn(c.num_states, 3))
    t = AugmentationTransform({c.state_key: enc})
    zeros = EmbeddingStateEncoder(torch.zeros(c.num_states, 3))
    other = AugmentationTransform({c.state_key: zeros})
    other.load_state_dict(t.state_dict())
    td = TensorDict({c.state_key: torch.arange(c.num_states)}, [c.num_states])
    assert torch.equal(other(td.clone())["augmentation"], enc.table)
    with pytest.raises(ConstraintError, match="AugmentationModule"):
        AugmentationTransform(3)


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_a_cast_transform_declares_the_dtype_it_writes(dtype):
    c = lr_constraint(".* (l r){2}")
    env = make_augmented(c)
    env.transform[-1].to(dtype)
    check_env_specs(env)  # the spec's dtype is the vector's
    td = env.reset()
    assert td["augmentation"].dtype == dtype == env.observation_spec["augmentation"].dtype
    assert td["augmentation"][: c.num_states].tolist() == [1.0] + [0.0] * (c.num_states - 1)
