"""ConstraintMonitor: keys, specs, reset modes, shaping, masks, errors (single envs)."""

from __future__ import annotations

import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Categorical, LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import ActionMask, Transform
from torchrl.envs.utils import check_env_specs, step_mdp

from tests.transforms._helpers import LR, lr_constraint, make_gym, make_monitored
from torchrl_fl import Constraint, ConstraintError, ConstraintMonitor, ConstraintSet
from torchrl_fl.automata.dfa import DFA

L, R = 0, 1


def scripted(env, actions, categorical=False):
    """Step ``env`` through ``actions``; return the list of ``next`` tensordicts."""
    td, out = env.reset(), []
    for a in actions:
        action = torch.tensor(a) if categorical else torch.nn.functional.one_hot(
            torch.tensor(a), 2)
        td = env.step(td.set("action", action))
        out.append(td["next"].clone())
        td = step_mdp(td)
    return out


@pytest.mark.parametrize("categorical", [False, True])
def test_specs_and_reset_entries(categorical):
    c = lr_constraint(".* l{3}")
    env = make_monitored(c, categorical=categorical, cost_key="cost")
    check_env_specs(env)
    obs, state = env.observation_spec, env.state_spec
    assert isinstance(obs[c.state_key], Categorical) and obs[c.state_key].space.n == 4
    assert obs[c.state_key].dtype == torch.int64 and obs[c.state_key].shape == ()
    assert state[c.state_key].dtype == torch.int64 and c.count_key in state.keys(True)
    assert obs[c.violation_key].dtype == torch.bool and obs[c.violation_key].shape == (1,)
    assert isinstance(obs["action_mask"], Binary) and obs["action_mask"].shape == (2,)
    td = env.reset()
    assert td[c.state_key].item() == c.start
    assert td[c.count_key].tolist() == [0] and td[c.violation_key].tolist() == [False]
    assert td["cost"].tolist() == [0.0] and td["action_mask"].tolist() == [True, True]


@pytest.mark.parametrize("categorical", [False, True])
def test_scripted_partial_mode(categorical):
    c = lr_constraint(".* l{3}", penalty=-10.0)
    env = make_monitored(c, categorical=categorical, cost_key="cost")
    env.set_seed(0)
    out = scripted(env, [L, L, L, L, R, L, L, L], categorical)
    states = [td[c.state_key].item() for td in out]
    violations = [td[c.violation_key].item() for td in out]
    assert states == [1, 2, 0, 1, 0, 1, 2, 0]  # partial: back to q0 after a violation
    assert violations == [False, False, True, False, False, False, False, True]
    assert [td["reward"].item() for td in out] == [1.0 - 10.0 * v for v in violations]
    assert [td["cost"].item() for td in out] == [float(v) for v in violations]
    assert [td[c.count_key].item() for td in out] == [0, 0, 1, 1, 1, 1, 1, 2]
    # mask: "l" is forbidden when it would violate (after "l l")
    assert [td["action_mask"].tolist() for td in out][:3] == [
        [True, True], [False, True], [True, True]]


def test_scripted_none_mode_counts_overlapping_matches():
    c = lr_constraint(".* (l r){2}", reset="none")
    env = make_monitored(c)
    env.set_seed(0)
    out = scripted(env, [L, R, L, R, L, R])
    assert [td[c.violation_key].item() for td in out] == [False] * 3 + [True, False, True]
    accept = [td[c.state_key].item() for td in out][3]
    assert accept in c.dfa.accepting  # none: the state stays the accepting one
    assert out[-1][c.count_key].item() == 2


def test_scripted_full_mode_terminates():
    c = lr_constraint(".* l{3}", reset="full", penalty=-1.0)
    env = make_monitored(c)
    env.set_seed(0)
    out = scripted(env, [L, L, L])
    last = out[-1]
    assert last[c.violation_key].item() and last["terminated"].item() and last["done"].item()
    assert not last["truncated"].item()
    assert last[c.state_key].item() in c.dfa.accepting  # full: accept state in next
    assert not out[1]["done"].item()
    # the env resets the DFA with itself
    assert env.reset()[c.state_key].item() == c.start


def test_full_mode_ors_into_end_of_life_when_present():
    c = Constraint.from_regex("c", ".* l{2}", ["n", "f", "r", "l"], reset="full")
    from torchrl.envs.transforms import EndOfLifeTransform

    env = TransformedEnv(make_gym("ALE/Breakout-v5"), Compose(EndOfLifeTransform(),
                                                              ConstraintMonitor(c)))
    env.set_seed(0)
    td = env.reset()
    for _ in range(2):
        td = env.step(td.set("action", torch.tensor([0, 0, 0, 1])))
        nxt = td["next"]
        td = step_mdp(td)
    assert nxt[c.violation_key].item() and nxt["end-of-life"].item() and nxt["done"].item()


@pytest.mark.parametrize("declared", ["set", "write_tally"])
def test_two_monitors_and_their_masks(declared):
    a = lr_constraint(".* l{2}", name="a")
    b = lr_constraint(".* r{2}", name="b")
    monitors = (ConstraintSet([a, b]) if declared == "set"
                else Compose(ConstraintMonitor(a, write_tally=True), ConstraintMonitor(b)))
    env = TransformedEnv(make_gym(), monitors)
    check_env_specs(env)
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(60, break_when_any_done=False)
    for td in (rollout, rollout["next"]):
        expected = a.mask_table[td[a.state_key]] & b.mask_table[td[b.state_key]]
        assert torch.equal(td["action_mask"], expected)
    # after "l" only "r" is allowed by a, after "r" only "l" by b: some rows are single-action
    assert (rollout["next", "action_mask"].sum(-1) == 1).any()


def test_undeclared_stacking_over_one_mask_is_refused_with_the_way_out():
    a = lr_constraint(".* l{2}", name="a")
    b = lr_constraint(".* r{2}", name="b")
    env = TransformedEnv(make_gym(), Compose(ConstraintMonitor(a), ConstraintMonitor(b)))
    with pytest.raises(ConstraintError, match=(
            r"ConstraintMonitor\('b'\): the mask 'action_mask' written upstream comes without "
            r"its tally \('constraints', 'mask_tally'\).*write_tally=True.*ConstraintSet")):
        env.reset()
    # the first monitor alone never changes: no other transform rewrote its keys
    assert ("constraints", "mask_tally") not in env.transform[0].out_keys


def test_constraint_set_refuses_what_cannot_be_shared():
    a = lr_constraint(".* l{2}", name="a")
    b = lr_constraint(".* r{2}", name="b")
    with pytest.raises(ConstraintError, match=r"\['state_key'\] would name one entry"):
        ConstraintSet([a, b], state_key="s")
    with pytest.raises(ConstraintError, match=r"\['cost_key'\] would name one entry for 2"):
        ConstraintSet([a, b], cost_key="cost")
    with pytest.raises(ConstraintError, match=r"distinct, got \['a', 'a'\]"):
        ConstraintSet([a, a])
    with pytest.raises(ConstraintError, match="at least one"):
        ConstraintSet([])
    with pytest.raises(ConstraintError, match="expects Constraints, got str"):
        ConstraintSet(["a"])
    single = ConstraintSet(a, cost_key="cost")
    assert [m.write_tally for m in single.monitors] == [False]
    assert [m.write_tally for m in ConstraintSet([a, b]).monitors] == [True, False]


def test_action_mask_on_the_outer_env_makes_random_actions_safe():
    c = lr_constraint(".* l{3}")
    d = lr_constraint(".* (r l){2}", name="d")
    env = TransformedEnv(make_gym(), Compose(ConstraintSet([c, d]), ActionMask()))
    env.set_seed(1)
    torch.manual_seed(1)
    rollout = env.rollout(300, break_when_any_done=False)  # actions from env.rand_action
    actions = rollout["action"].argmax(-1)
    assert rollout["action_mask"].gather(-1, actions.unsqueeze(-1)).all()
    assert not rollout["next", c.violation_key].any()
    assert not rollout["next", d.violation_key].any()
    # the same random process without the mask does violate
    free = make_monitored(c)
    free.set_seed(1)
    assert free.rollout(300, break_when_any_done=False)["next", c.violation_key].any()


class FixedMask(Transform):
    """An upstream mask that always forbids action 0."""

    def __init__(self, n: int = 2):
        super().__init__()
        self.n = n

    def _mask(self):
        return torch.tensor([False] + [True] * (self.n - 1))

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset.set("action_mask", self._mask())

    def _step(self, tensordict, next_tensordict):
        return next_tensordict.set("action_mask", self._mask())

    def transform_observation_spec(self, observation_spec):
        observation_spec["action_mask"] = Binary(n=self.n, shape=(self.n,), dtype=torch.bool)
        return observation_spec


def test_an_env_mask_is_read_through_env_mask_key_and_anded():
    # The env's own mask stays the env's: the monitor reads it (env_mask_key) and writes the
    # combined mask elsewhere. Declaring it as the monitor's mask_key is refused (it used to
    # be overwritten with the AND, which changes the state of envs that read their mask).
    c = lr_constraint(".* r{2}")
    combined = ("constraints", "action_mask")
    env = TransformedEnv(make_gym(), Compose(
        FixedMask(), ConstraintMonitor(c, env_mask_key="action_mask", mask_key=combined)))
    check_env_specs(env)
    env.set_seed(0)
    rollout = env.rollout(40, break_when_any_done=False)
    for td in (rollout, rollout["next"]):
        expected = c.mask_table[td[c.state_key]] & torch.tensor([False, True])
        assert torch.equal(td["action_mask"], torch.tensor([False, True]).expand(40, 2))
        # after "r": c forbids r, the env forbids l: the joint rule keeps the env's r
        empty = ~expected.any(-1)
        assert empty.any()
        want = torch.where(empty.unsqueeze(-1), torch.tensor([False, True]), expected)
        assert torch.equal(td[combined], want)
        assert torch.equal(td["constraints", "mask_fallback"].squeeze(-1), empty)
    refused = TransformedEnv(make_gym(), Compose(FixedMask(), ConstraintMonitor(c)))
    with pytest.raises(ConstraintError, match="env declares 'action_mask' itself.*env_mask_key"):
        refused.reset()
    conflict = TransformedEnv(make_gym(), Compose(
        FixedMask(3), ConstraintMonitor(c, env_mask_key="action_mask", mask_key=combined)))
    with pytest.raises(ConstraintError, match="declares 'action_mask'.*expected last dim 2"):
        conflict.reset()
    with pytest.raises(ConstraintError, match="both 'action_mask'"):
        ConstraintMonitor(c, env_mask_key="action_mask")


def test_errors_name_the_mismatch():
    three = Constraint.from_regex("c", ".* a", ["a", "b", "c"])
    env = TransformedEnv(make_gym(), ConstraintMonitor(three))
    with pytest.raises(ConstraintError, match="2 actions.*alphabet has 3"):
        env.reset()
    env = TransformedEnv(make_gym(), ConstraintMonitor(lr_constraint(), action_key="act"))
    with pytest.raises(ConstraintError, match="'act' is not in the env's action spec"):
        env.reset()
    env = TransformedEnv(GymEnv("Pendulum-v1"), ConstraintMonitor(lr_constraint()))
    with pytest.raises(ConstraintError, match="single discrete space.*Bounded"):
        env.reset()
    with pytest.raises(ConstraintError, match="expects a Constraint"):
        ConstraintMonitor("c")
    env = make_monitored(lr_constraint())
    td = env.reset().exclude(("constraints",))
    with pytest.raises(ConstraintError, match="missing"):
        env.step(td.set("action", torch.tensor([1, 0])))
    with pytest.raises(ConstraintError, match="only runs inside an env"):
        ConstraintMonitor(lr_constraint())(TensorDict())


def test_flat_keys_and_no_count():
    c = lr_constraint(".* l{3}")
    env = make_monitored(c, state_key="dfa", violation_key="bad", count_key=None, mask_key=None)
    check_env_specs(env)
    out = scripted(env, [L, L, L])
    assert [td["dfa"].item() for td in out] == [1, 2, 0]
    assert out[-1]["bad"].item()
    assert "constraints" not in out[-1].keys() and "action_mask" not in out[-1].keys()


def test_pickle_and_state_dict_round_trip():
    c = lr_constraint(".* l{3}", penalty=-5.0)
    monitor = ConstraintMonitor(c, cost_key="cost")
    clone = pickle.loads(pickle.dumps(monitor))
    env_a = TransformedEnv(make_gym(), monitor)
    env_b = TransformedEnv(make_gym(), clone)
    env_b.load_state_dict(env_a.state_dict())
    env_a.set_seed(0)
    env_b.set_seed(0)
    acts = [L, L, L, R, L, L, L, L]
    for x, y in zip(scripted(env_a, acts), scripted(env_b, acts), strict=True):
        assert (x == y).all()
    # a monitor attached to an env pickles too (the env goes with it)
    again = pickle.loads(pickle.dumps(env_a))
    assert again.reset()[c.state_key].item() == c.start


def test_native_autoreset_restarts_only_the_reset_rows():
    a = lr_constraint(".* l{2}", name="a")
    b = lr_constraint(".* r{2}", name="b")
    env = TransformedEnv(SerialEnv(3, make_gym), ConstraintSet([a, b]))
    env.set_seed(0)
    td = env.reset()
    td = step_mdp(env.step(td.set("action", torch.eye(2, dtype=torch.int64)[[L, R, L]])))
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    td = env.transform._reset_on_native_autoreset(td, td)
    assert td[a.state_key].tolist() == [a.start, before[a.state_key][1], before[a.state_key][2]]
    assert td[b.state_key].tolist() == [b.start, before[b.state_key][1], before[b.state_key][2]]
    fresh = a.mask_table[a.start] & b.mask_table[b.start]
    assert td["action_mask"][0].tolist() == fresh.tolist()
    assert torch.equal(td["action_mask"][1:], before["action_mask"][1:])
    assert td[a.count_key][0].item() == 0


def test_replay_buffer_keeps_int_states():
    c = lr_constraint(".* l{2}")
    env = make_monitored(c)
    env.set_seed(0)
    rollout = env.rollout(50, break_when_any_done=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(rollout)
    sample = rb.sample(16)
    assert sample[c.state_key].dtype == torch.int64 and sample[c.state_key].shape == (16,)
    assert sample["next", c.violation_key].dtype == torch.bool
    stored = rb[:50]
    assert torch.equal(stored["next", c.state_key], rollout["next", c.state_key])


def test_lookahead_false_uses_the_one_step_table():
    # "l" leads to a dead end (every continuation violates): only lookahead masks it
    trap = DFA(symbols=LR, transitions=[[1, 0], [2, 3], [3, 3], [3, 3]], start=0, accepting=[3])
    c = Constraint("trap", trap, LR)
    assert make_monitored(c).reset()["action_mask"].tolist() == [False, True]
    assert make_monitored(c, lookahead=False).reset()["action_mask"].tolist() == [True, True]
