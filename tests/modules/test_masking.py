"""ConstraintMask and masked_actor: masked sampling, masked log-probs and entropy, bad input."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Categorical
from torchrl.envs import (
    Compose,
    ExplorationType,
    GymEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import MaskedCategorical, MaskedOneHotCategorical
from torchrl.objectives import A2CLoss, ClipPPOLoss

from tests.modules._oracle import BruteForceGame
from torchrl_fl import (
    Constraint,
    ConstraintEnforcer,
    ConstraintError,
    ConstraintMonitor,
    ConstraintSet,
    MissingKeyError,
)
from torchrl_fl.automata import Propositions
from torchrl_fl.modules import ConstraintMask, masked_actor
from torchrl_fl.transforms import Labeler

MASK = ("constraints", "actor_mask")
FLAG = ("constraints", "actor_no_allowed")


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny tensors: one torch thread."""


def _actor(in_dim: int, num_actions: int, *, one_hot: bool = False, dist=None):
    net = TensorDictModule(torch.nn.Linear(in_dim, num_actions), ["observation"], ["logits"])
    dist = dist or (MaskedOneHotCategorical if one_hot else MaskedCategorical)
    return ProbabilisticActor(net, in_keys={"logits": "logits", "mask": MASK},
                              distribution_class=dist, return_log_prob=True)


def _no_triples():
    return Constraint.from_regex("no-triples", ".* (l l l | r r r)", ["l", "r"], reset="partial")


def test_masked_distribution_matches_hand_computation():
    # Over n l r f: "no-lr" forbids r after l. In state 1 (after l), r is forbidden.
    c = Constraint.from_regex("no-lr", ".* l r", ["n", "l", "r", "f"])
    logits = torch.tensor([[0.5, -1.0, 2.0, 0.25], [0.5, -1.0, 2.0, 0.25]])
    states = torch.tensor([c.dfa.start, c.dfa.run(["l"])])
    td = ConstraintMask(c)(TensorDict({c.state_key: states}, [2]))
    assert td[MASK].tolist() == [[True] * 4, [True, True, False, True]]
    dist = MaskedCategorical(logits=logits, mask=td[MASK])
    for row, allowed in enumerate(td[MASK].tolist()):
        z = sum(math.exp(v) for v, ok in zip(logits[row].tolist(), allowed, strict=True) if ok)
        probs = [math.exp(v) / z if ok else 0.0
                 for v, ok in zip(logits[row].tolist(), allowed, strict=True)]
        entropy = -sum(p * math.log(p) for p in probs if p > 0)
        assert dist.entropy()[row].item() == pytest.approx(entropy, rel=1e-6)
        for a in range(4):
            lp = dist.log_prob(torch.tensor([a, a]))[row].item()
            if allowed[a]:
                assert lp == pytest.approx(math.log(probs[a]), rel=1e-6)
            else:
                assert lp == -math.inf or lp < -1e30
    assert not dist.entropy().isnan().any()


def test_no_allowed_action_falls_back_to_least_severe_and_flags():
    # Every action violates in every state: "l" costs 5, "r" costs 1 -> only "r" is in the mask.
    c1 = Constraint.from_regex("no-l", ".* l", ["l", "r"], penalty=-5.0)
    c2 = Constraint.from_regex("no-r", ".* r", ["l", "r"], penalty=-1.0)
    mask = ConstraintMask([c1, c2])
    td = TensorDict({c1.state_key: torch.zeros(3, dtype=torch.long),
                     c2.state_key: torch.zeros(3, dtype=torch.long)}, [3])
    mask(td)
    assert td[MASK].tolist() == [[False, True]] * 3
    assert td[FLAG].tolist() == [[True]] * 3
    assert mask.num_no_allowed == 3
    dist = MaskedCategorical(logits=torch.zeros(3, 2), mask=td[MASK])
    assert dist.log_prob(torch.ones(3, dtype=torch.long)).tolist() == [0.0] * 3
    assert not dist.entropy().isnan().any()


def test_env_mask_is_anded_and_an_empty_and_uses_the_rule():
    c = Constraint.from_regex("no-ll", ".* l l", ["l", "r", "n"])
    mask = ConstraintMask(c, action_mask_key="action_mask")
    after_l = c.dfa.run(["l"])
    td = TensorDict({c.state_key: torch.tensor([0, after_l, after_l]),
                     "action_mask": torch.tensor([[True, False, True], [True, True, False],
                                                  [True, False, False]])}, [3])
    mask(td)
    # row 2: the env allows only l, which violates: the rule keeps the env's l.
    assert td[MASK].tolist() == [[True, False, True], [False, True, False], [True, False, False]]
    assert td[FLAG].squeeze(-1).tolist() == [False, False, True]


def test_env_mask_is_checked_and_its_no_allowed_rows_are_counted():
    # Over l r n, "no-ll": after an l, only l is forbidden. An env mask that allows only l
    # there leaves no allowed action: the row is flagged and counted, in forward and masks().
    c = Constraint.from_regex("no-ll", ".* l l", ["l", "r", "n"])
    mask = ConstraintMask(c, action_mask_key="action_mask")
    after_l = c.dfa.run(["l"])
    states = {c.state_key: torch.tensor([after_l, after_l, 0])}
    with pytest.raises(MissingKeyError, match="'action_mask' .*action_mask_key.*missing"):
        mask(TensorDict(states, [3]))
    with pytest.raises(ConstraintError, match=r"shape \(3, 2\); expected 3 rows of 3 actions"):
        mask(TensorDict({**states, "action_mask": torch.ones(3, 2, dtype=torch.bool)}, [3]))
    with pytest.raises(ConstraintError, match=r"shape \(2, 3\); expected 3 rows of 3 actions"):
        mask(TensorDict({**states, "action_mask": torch.ones(2, 3, dtype=torch.bool)}, []))
    assert mask.num_no_allowed == 0
    # an integer 0/1 mask is read as bool; an all-zero row allows every action
    env = torch.tensor([[1, 0, 0], [0, 0, 0], [1, 0, 0]])
    td = mask(TensorDict({**states, "action_mask": env}, [3]))
    assert td[MASK].tolist() == [[True, False, False], [False, True, True], [True, False, False]]
    assert td[FLAG].squeeze(-1).tolist() == [True, False, False]
    assert mask.num_no_allowed == 1
    mask(TensorDict({**states, "action_mask": env}, [3]))
    assert mask.num_no_allowed == 2
    _, no_allowed = mask.masks(torch.tensor([[after_l], [after_l], [after_l], [0]]),
                               env[[0, 0, 1, 2]].bool())
    assert no_allowed.tolist() == [True, True, False, False]
    assert mask.num_no_allowed == 4
    mask.enforcer.reset_counters()
    assert mask.num_no_allowed == 0


def test_bad_actors_and_inputs_raise_clear_errors():
    c = _no_triples()
    plain = ProbabilisticActor(
        TensorDictModule(torch.nn.Linear(4, 2), ["observation"], ["logits"]),
        in_keys=["logits"], distribution_class=torch.distributions.Categorical)
    with pytest.raises(ConstraintError, match="'Categorical' cannot take a mask"):
        masked_actor(plain, c)
    with pytest.raises(ConstraintError, match="reads its mask from 'action_mask'"):
        masked_actor(ProbabilisticActor(
            TensorDictModule(torch.nn.Linear(4, 2), ["observation"], ["logits"]),
            in_keys={"logits": "logits", "mask": "action_mask"},
            distribution_class=MaskedCategorical), c)
    with pytest.raises(ConstraintError, match="needs a ProbabilisticActor"):
        masked_actor(TensorDictModule(torch.nn.Linear(4, 2), ["observation"], ["logits"]), c)
    with pytest.raises(MissingKeyError, match="ConstraintMonitor for constraint 'no-triples'"):
        ConstraintMask(c)(TensorDict({}, [2]))
    with pytest.raises(ConstraintError, match="out of range"):
        ConstraintMask(c)(TensorDict({c.state_key: torch.tensor([0, 99])}, [2]))


def _cartpole(c, seed):
    def make():
        return TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
                              ConstraintMonitor(c))
    env = TransformedEnv(SerialEnv(4, make), StepCounter(max_steps=23))
    env.set_seed(seed)
    return env


@pytest.mark.parametrize("masked", [True, False])
def test_random_init_rollout_never_samples_a_forbidden_action(masked):
    # 4 CartPole envs, episodes cut at random lengths and at 23 steps: many partial resets.
    torch.manual_seed(0)
    c = _no_triples()
    env = _cartpole(c, seed=1)
    actor = _actor(4, 2)
    with torch.no_grad():  # a strongly biased random init: unmasked, it repeats actions
        actor.module[0].module.bias.copy_(torch.tensor([3.0, -3.0]))
    policy = masked_actor(actor, c) if masked else TensorDictModule(
        lambda logits: torch.zeros(logits.shape[:-1], dtype=torch.long), ["observation"],
        ["action"])
    collector = Collector(env, policy, frames_per_batch=400, total_frames=1200,
                          auto_register_policy_transforms=False)
    violations = resets = 0
    for data in collector:
        violations += int(data["next", "constraints", "no-triples", "violation"].sum())
        resets += int(data["next", "done"].sum())
        if masked:
            chosen = data[MASK].gather(-1, data["action"].unsqueeze(-1))
            assert chosen.all()
            assert not data[FLAG].any()
            assert data["action_log_prob"].isfinite().all()
    collector.shutdown()
    assert resets > 20
    if masked:
        assert violations == 0
    else:
        assert violations > 100  # the same stream without the mask violates


@pytest.mark.parametrize("loss_cls", [ClipPPOLoss, A2CLoss])
@pytest.mark.parametrize("one_hot", [False, True])
def test_loss_log_probs_equal_collection_time(loss_cls, one_hot):
    torch.manual_seed(1)
    c = _no_triples()

    def make():
        return TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=not one_hot),
                              ConstraintMonitor(c))
    env = SerialEnv(2, make)
    env.set_seed(0)
    actor = _actor(4, 2, one_hot=one_hot)
    with torch.no_grad():
        actor.module[0].module.bias.copy_(torch.tensor([1.5, -1.5]))
    policy = masked_actor(actor, c)
    critic = TensorDictModule(torch.nn.Linear(4, 1), ["observation"], ["state_value"])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # sampled actions
        data = env.rollout(60, policy, break_when_any_done=False)
    stored = data["action_log_prob"].clone()
    assert (data[MASK].sum(-1) == 1).any()  # some steps had one allowed action
    for loss_actor in (policy, actor):  # recomputed mask, or the stored one
        loss = loss_cls(loss_actor, critic)
        dist = loss.actor_network.get_dist(data.clone())
        assert torch.allclose(dist.log_prob(data["action"]), stored, atol=1e-6)
        assert dist.entropy().isfinite().all()
        out = loss(data.clone())  # GAE from the critic, then the loss
        assert out["loss_objective"].isfinite()
        if loss_cls is ClipPPOLoss:
            assert out["kl_approx"].abs().item() < 1e-6
    # without the mask the distribution differs where the mask removed an action
    unmasked = torch.distributions.Categorical(logits=data["logits"])
    action = data["action"].argmax(-1) if one_hot else data["action"]
    assert not torch.allclose(unmasked.log_prob(action), stored, atol=1e-3)


# ------------------------------------------------------------- state-conditioned constraints
def _labelled_set():
    """A wasted shot (f while no x), NOOP twice under y, and an action-only no-ll, over n f l."""
    props = Propositions(["x", "y"])
    return props, [
        Constraint.from_regex("blind-fire", ".* f<!x>", ["n", "f", "l"], propositions=props,
                              penalty=-3.0),
        Constraint.from_regex("idle", ".* n<y> n", ["n", "f", "l"], propositions=props,
                              penalty=-1.0),
        Constraint.from_regex("no-ll", ".* l l", ["n", "f", "l"], penalty=-2.0),
    ]


def _every_row(cs, labelings, env_masks):
    """One row per joint state, labelling and env mask: the TensorDict and the oracle's inputs."""
    rows = [(joint, labels, env) for joint in itertools.product(*[range(c.num_states)
                                                                    for c in cs])
            for labels in labelings for env in env_masks]
    td = TensorDict({c.state_key: torch.tensor([r[0][i] for r in rows])
                     for i, c in enumerate(cs)}, [len(rows)])
    for name in labelings[0]:
        td["labels", name] = torch.tensor([[r[1][name]] for r in rows])
    td["env_mask"] = torch.tensor([r[2] for r in rows])
    return td, rows


@pytest.mark.parametrize("lookahead", [True, False])
@pytest.mark.parametrize("subset", [(0,), (0, 2), (0, 1, 2), (2, 1)])
@pytest.mark.parametrize("with_env_mask", [False, True])
def test_labelled_mask_is_the_product_game_of_the_current_labels(lookahead, subset,
                                                                   with_env_mask):
    # Every joint state x every labelling (x env masks): the mask and flag equal the brute-force
    # game's, and the enforcer's own mask for the same inputs.
    _, all_cs = _labelled_set()
    cs = [all_cs[i] for i in subset]
    labelings = [{"x": x, "y": y} for x in (False, True) for y in (False, True)]
    env_masks = ([[True, True, True], [False, True, True], [True, False, False],
                  [False, False, False]] if with_env_mask else [[True, True, True]])
    td, rows = _every_row(cs, labelings, env_masks)
    kwargs = {"action_mask_key": "env_mask"} if with_env_mask else {}
    mask = ConstraintMask(cs, lookahead=lookahead, **kwargs)
    used = {("labels", p) for c in cs for p in c.used_propositions}
    assert used and used <= set(mask.in_keys)
    out = mask(td.clone())
    oracle = BruteForceGame(cs, labelings)
    expected = [oracle.mask(j, labels, env if with_env_mask else None, lookahead=lookahead)
                for j, labels, env in rows]
    assert out[MASK].tolist() == [m for m, _ in expected]
    assert out[FLAG].squeeze(-1).tolist() == [f for _, f in expected]
    if 0 in subset:  # the current labels matter: f is a wasted shot without x
        stride = len(labelings) * len(env_masks)
        per_labels = {tuple(map(tuple, out[MASK][i * len(env_masks)::stride].tolist()))
                      for i in range(len(labelings))}
        assert len(per_labels) > 1
    enforcer = ConstraintEnforcer(TensorDictModule(lambda o: o, ["q"], ["action_value"]), cs,
                                  lookahead=lookahead, spec=Categorical(3), **kwargs)
    assert enforcer(td.set("q", torch.zeros(len(rows), 3)))["action_mask"].tolist() == \
        out[MASK].tolist()


def test_labelled_mask_reads_the_labels_of_every_batch_shape_and_checks_them():
    props, cs = _labelled_set()
    mask = ConstraintMask(cs[0])
    td = TensorDict({cs[0].state_key: torch.zeros(2, 3, dtype=torch.long),
                     ("labels", "x"): torch.tensor([[True, False, True]] * 2).unsqueeze(-1)},
                    [2, 3])
    out = mask(td)
    assert out[MASK].shape == (2, 3, 3)
    # f (1) is a wasted shot exactly where x is False
    assert out[MASK][..., 1].tolist() == [[True, False, True]] * 2
    with pytest.raises(ConstraintError, match=r"label \('labels', 'x'\) is missing"):
        mask(TensorDict({cs[0].state_key: torch.zeros(2, dtype=torch.long)}, [2]))
    with pytest.raises(ConstraintError, match="expected torch.bool"):
        mask(TensorDict({cs[0].state_key: torch.zeros(2, dtype=torch.long),
                         ("labels", "x"): torch.ones(2, 1)}, [2]))
    other = ConstraintMask(cs[0], labels_key="props")
    assert other.in_keys == [cs[0].state_key, ("props", "x")]
    td = TensorDict({cs[0].state_key: torch.zeros(1, dtype=torch.long),
                     ("props", "x"): torch.tensor([[False]])}, [1])
    assert other(td)[MASK].tolist() == [[True, False, True]]


class _CartPoleLabels(torch.nn.Module):
    """x: the pole leans right; y: the cart moves right."""

    def forward(self, obs):
        return torch.stack([obs[..., 2] > 0, obs[..., 1] > 0], -1)


@pytest.mark.parametrize("loss_cls", [ClipPPOLoss, A2CLoss])
def test_loss_log_probs_equal_collection_time_under_the_labelled_mask(loss_cls):
    # CartPole's actions 0, 1 read as l, r; "no push left while leaning left" (labels) and
    # "no three l in a row" (action only). The rollout's masks depend on the labels; the
    # loss rebuilds each action's distribution under the same mask, recomputed or stored.
    torch.manual_seed(3)
    props = Propositions(["x", "y"])
    cs = [Constraint.from_regex("no-l-lean-left", ".* l<!x>", ["l", "r"], propositions=props),
          Constraint.from_regex("no-lll", ".* l l l", ["l", "r"])]

    def make():
        return TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
                              Compose(Labeler(props, _CartPoleLabels()), ConstraintSet(cs)))
    env = SerialEnv(2, make)
    env.set_seed(0)
    actor = _actor(4, 2)
    with torch.no_grad():
        actor.module[0].module.bias.copy_(torch.tensor([1.5, -1.5]))  # prefers l
    policy = masked_actor(actor, cs)
    critic = TensorDictModule(torch.nn.Linear(4, 1), ["observation"], ["state_value"])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(60, policy, break_when_any_done=False)
    stored = data["action_log_prob"].clone()
    # the stored mask is the brute-force game's for the stored states and labels
    oracle = BruteForceGame(cs, [{"x": x, "y": y} for x in (False, True) for y in (False, True)])
    flat, label_dependent = data.reshape(-1), 0
    for i in range(flat.shape[0]):
        joint = tuple(int(flat[c.state_key][i]) for c in cs)
        labels = {p: bool(flat["labels", p][i]) for p in ("x", "y")}
        assert flat[MASK][i].tolist() == oracle.mask(joint, labels)[0]
        label_dependent += oracle.mask(joint, {**labels, "x": not labels["x"]}) != \
            oracle.mask(joint, labels)
    assert label_dependent > 5  # rows whose mask the labels decided
    assert not any(data["next"][c.violation_key].any() for c in cs)
    for loss_actor in (policy, actor):  # recomputed mask (states and labels), or the stored one
        loss = loss_cls(loss_actor, critic)
        dist = loss.actor_network.get_dist(data.clone())
        assert torch.allclose(dist.log_prob(data["action"]), stored, atol=1e-6)
        out = loss(data.clone())
        assert out["loss_objective"].isfinite()
        if loss_cls is ClipPPOLoss:
            assert out["kl_approx"].abs().item() < 1e-6
