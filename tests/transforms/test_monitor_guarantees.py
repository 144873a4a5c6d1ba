"""The monitor's mask guarantees at every TorchRL seam, checked against plain-Python oracles.

- partial resets (``maybe_reset``/``step_and_maybe_reset`` strip the state from the
  reset input): the reset output, and ``ActionMask``'s spec, hold every row's mask;
- the combined mask is never all False: the joint rule (fewest violating
  constraints, then least severe, among the env's allowed actions) and its flag;
- an env's own mask is read, never written;
- dtype casts never corrupt the tables; invalid actions are errors.
"""

from __future__ import annotations

import functools
import re

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, GymEnv, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import ActionMask
from torchrl.envs.utils import check_env_specs, step_mdp

from tests.transforms._helpers import lr_constraint, make_gym, oracle
from torchrl_fl import ActionHistory, Constraint, ConstraintError, ConstraintMonitor, ConstraintSet

FLAG = ("constraints", "mask_fallback")
COMBINED = ("constraints", "action_mask")
L, R = 0, 1


# ----------------------------------------------------------------- oracles
def joint_oracle(constraints, states, env_mask=None):
    """The combined mask and flag of one env, in plain Python, from the DFAs."""
    n = constraints[0].num_actions
    env_mask = [True] * n if env_mask is None else list(env_mask)
    # each constraint's raw lookahead row, from the automaton (empty rows stay empty)
    own = [c.dfa.allowed_table(c.alphabet, lookahead=True)[s]
           for c, s in zip(constraints, states, strict=True)]
    anded = [all(m[a] for m in own) and env_mask[a] for a in range(n)]
    if any(anded):
        return anded, False
    scores = []
    for a in range(n):
        count, severity = 0, 0.0
        for c, s in zip(constraints, states, strict=True):
            nxt = c.dfa.step(s, c.alphabet.symbol_of(a))
            if nxt in c.dfa.accepting:
                count += 1
                pen = c.penalty
                severity += abs(pen.get(nxt, 0.0) if isinstance(pen, dict) else pen)
        scores.append((count, severity))
    allowed = [scores[a] for a in range(n) if env_mask[a]]
    best = min(allowed) if allowed else None
    return [env_mask[a] and scores[a] == best for a in range(n)], True


def check_joint(constraints, td, mask_key="action_mask", env_mask_key=None):
    """Every row of ``td`` (root or ``next``) against :func:`joint_oracle`."""
    states = torch.stack([td[c.state_key].reshape(-1) for c in constraints], -1)
    masks = td[mask_key].reshape(states.shape[0], -1)
    flags = td[FLAG].reshape(-1)
    env_masks = None if env_mask_key is None else td[env_mask_key].reshape(states.shape[0], -1)
    fallbacks = 0
    for i, row in enumerate(states.tolist()):
        want, flag = joint_oracle(constraints, row, None if env_masks is None else env_masks[i])
        assert masks[i].tolist() == want, (i, row)
        assert flags[i].item() == flag, (i, row)
        fallbacks += flag
    return fallbacks


# ------------------------------------------------------------ 1. partial resets
def make_masked(c, batched: str):
    make = functools.partial(make_gym, "CartPole-v1")
    if batched == "serial":
        base = SerialEnv(2, make)
    elif batched == "parallel":
        base = ParallelEnv(2, make, mp_start_method="fork")
    else:
        base = GymEnv("CartPole-v1", num_envs=2)
    return TransformedEnv(base, Compose(ConstraintMonitor(c), ActionMask()))


def test_maybe_reset_keeps_the_mask_of_the_rows_that_do_not_reset():
    c = lr_constraint(".* (l r){2}")
    env = make_masked(c, "serial")
    env.set_seed(0)
    td = env.reset()
    eye = torch.eye(2, dtype=torch.int64)
    for a in (L, R, L):
        td = step_mdp(env.step(td.set("action", eye[[a, a]])))
    td.set("done", torch.tensor([[False], [True]]))
    td = env.maybe_reset(td)
    assert td[c.state_key].tolist() == [c.dfa.run(["l", "r", "l"]), c.start]
    assert td["action_mask"].tolist() == [[True, False], [True, True]]
    assert env.action_spec.mask.tolist() == [[True, False], [True, True]]


@pytest.mark.parametrize("batched", ["serial", "parallel", "gym-vector"])
def test_random_actions_never_violate_across_partial_resets(batched):
    # ".*(l r){2}" can always be avoided, so a masked rand_action never violates
    c = lr_constraint(".* (l r){2}")
    env = make_masked(c, batched)
    try:
        env.set_seed(0)
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(0)
        td = env.reset()
        actions, starts = [[], []], [[True], [True]]
        partial = 0
        for t in range(300):
            assert torch.equal(env.action_spec.mask, td["action_mask"]), t
            env.rand_action(td)
            for b in range(2):
                actions[b].append(td["action"][b].argmax(-1).item())
            out, td = env.step_and_maybe_reset(td)
            done = out["next", "done"].reshape(2)
            if batched != "gym-vector":  # extra random partial resets
                forced = torch.rand(2, generator=gen) < 0.05
                if forced.any() and not forced.all():
                    td.set("done", forced.unsqueeze(-1))
                    td = env.maybe_reset(td)
                    done = done | forced
            partial += int(done.any() and not done.all())
            for b in range(2):
                starts[b].append(bool(done[b]))
        assert partial > 3
        for b in range(2):
            _, flags = oracle(c, actions[b], starts[b][:-1])
            assert sum(flags) == 0, f"env {b}"
    finally:
        env.close()


def make_masked_serial(c):
    return TransformedEnv(SerialEnv(2, make_gym), Compose(ConstraintMonitor(c), ActionMask()))


def test_collector_random_frames_on_a_batched_env_respect_the_mask():
    c = lr_constraint(".* (l r){2}")
    collector = Collector(functools.partial(make_masked_serial, c), None,
                          frames_per_batch=200, total_frames=400, init_random_frames=400)
    collector.set_seed(0)
    try:
        batches = [b.clone() for b in collector]
    finally:
        collector.shutdown()
    for batch in batches:
        for row in batch.reshape(-1, batch.shape[-1]):
            traj = row["collector", "traj_ids"].tolist()
            starts = [False] + [x != y for x, y in zip(traj[:-1], traj[1:], strict=True)]
            states, flags = oracle(c, row["action"].argmax(-1).tolist(), starts,
                                   row[c.state_key][0].item())
            assert row["next", c.state_key].tolist() == states
            assert sum(flags) == 0
        done = batch["next", "done"].squeeze(-1)  # [2 envs, T]
        assert (done.any(0) & ~done.all(0)).any()  # some steps reset one env only


# -------------------------------------------------------------- 2. joint rule
def test_two_conflicting_monitors_never_give_an_all_false_mask():
    a = lr_constraint(".* l", name="a", penalty=-1.0)
    b = lr_constraint(".* r", name="b", penalty=-5.0)
    env = TransformedEnv(make_gym(), Compose(ConstraintSet([a, b]), ActionMask()))
    check_env_specs(env)
    td = env.reset()
    # a forbids l, b forbids r: each violates one constraint, l is the least severe
    assert td["action_mask"].tolist() == [True, False] and td[FLAG].tolist() == [True]
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(50, break_when_any_done=False)  # rand_action: no multinomial error
    assert check_joint([a, b], rollout) == 50
    assert check_joint([a, b], rollout["next"]) == 50
    assert (rollout["action"].argmax(-1) == L).all()


@pytest.mark.parametrize("patterns", [[".+"], [".* r ."], [".* .", ".* r ."],
                                      [".* (l|r) . (l|r)"]])
def test_an_empty_row_of_one_constraint_is_the_joint_rule_too(patterns):
    # a single constraint's empty lookahead row (every action violates, or leads to a dead
    # end) is where the AND is empty: the joint rule chooses, and the flag says so
    cs = [lr_constraint(p, name=f"c{i}", reset="none", penalty=-1.0 - i)
          for i, p in enumerate(patterns)]
    env = TransformedEnv(make_gym(), ConstraintSet(cs))
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(40, break_when_any_done=False)
    assert check_joint(cs, rollout) + check_joint(cs, rollout["next"]) > 0
    # while every action taken is in the mask, a violation only comes with the flag
    taken = rollout["action"].argmax(-1, keepdim=True)
    inside = rollout["action_mask"].gather(-1, taken).squeeze(-1)
    violated = torch.stack([rollout["next", c.violation_key] for c in cs]).any(0).squeeze(-1)
    assert not (inside & violated & ~rollout[FLAG].squeeze(-1)).any()


def test_the_flag_is_false_and_the_mask_the_and_when_some_action_is_allowed():
    a = lr_constraint(".* l{2}", name="a")
    b = lr_constraint(".* (r l){2}", name="b")
    env = TransformedEnv(make_gym(), ConstraintSet([a, b]))
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(200, break_when_any_done=False)
    assert check_joint([a, b], rollout["next"]) == 0
    assert not rollout["next", FLAG].any()


@pytest.mark.parametrize("nesting", ["compose", "nested", "parallel-inside"])
def test_the_joint_rule_holds_across_seams(nesting):
    a = lr_constraint(".* l l", name="a", penalty=-2.0, reset="none")
    b = lr_constraint(".* r", name="b", penalty=-1.0, reset="none")
    c = lr_constraint(".* r l", name="c", penalty=-3.0, reset="none")
    inner = functools.partial(monitored_by, [a, b], write_tally=True)
    if nesting == "compose":
        env = TransformedEnv(make_gym(), ConstraintSet([a, b, c]))
    elif nesting == "nested":
        env = TransformedEnv(inner(), ConstraintMonitor(c), auto_unwrap=False)
    else:
        env = TransformedEnv(ParallelEnv(2, inner, mp_start_method="fork"),
                             ConstraintMonitor(c))
    try:
        check_env_specs(env)
        env.set_seed(0)
        torch.manual_seed(0)
        rollout = env.rollout(80, break_when_any_done=False)
        assert check_joint([a, b, c], rollout) + check_joint([a, b, c], rollout["next"]) > 0
        assert rollout["next", "action_mask"].any(-1).all()
    finally:
        env.close()



TALLY = ("constraints", "mask_tally")


def test_a_monitor_alone_writes_no_tally_unless_asked():
    a = lr_constraint(".* l l", name="a", penalty=-2.0)
    alone = TransformedEnv(make_gym(), ConstraintMonitor(a))
    rollout = alone.rollout(20, break_when_any_done=False)
    assert TALLY not in rollout.keys(True) and ("next", *TALLY) not in rollout.keys(True)
    assert TALLY not in alone.observation_spec.keys(True)
    assert check_joint([a], rollout["next"]) == 0  # mask and flag are still written
    asked = TransformedEnv(make_gym(), ConstraintMonitor(a, write_tally=True))
    check_env_specs(asked)
    rollout = asked.rollout(20, break_when_any_done=False)["next"]
    # row 0: whether each next action violates, row 1: its severity (|penalty|), per state
    states = rollout[a.state_key]
    want = torch.stack([a.violation_table[states].float(), a.severity_table[states]], -2)
    assert torch.equal(rollout[TALLY], want)


@pytest.mark.parametrize("placement", ["compose", "nested", "serial-inside"])
def test_a_monitor_upstream_gives_its_tally_to_the_one_after_it_when_declared(placement):
    a = lr_constraint(".* l l", name="a", penalty=-2.0, reset="none")
    b = lr_constraint(".* r", name="b", penalty=-1.0, reset="none")
    undeclared = functools.partial(monitored_by, [a])
    inner = functools.partial(monitored_by, [a], write_tally=True)
    if placement == "compose":
        build = lambda first: TransformedEnv(  # noqa: E731
            make_gym(), Compose(first, ConstraintMonitor(b)))
        refused, env = build(ConstraintMonitor(a)), build(ConstraintMonitor(a, write_tally=True))
    elif placement == "nested":
        refused = TransformedEnv(undeclared(), ConstraintMonitor(b), auto_unwrap=False)
        env = TransformedEnv(inner(), ConstraintMonitor(b), auto_unwrap=False)
    else:
        refused = TransformedEnv(SerialEnv(2, undeclared), ConstraintMonitor(b))
        env = TransformedEnv(SerialEnv(2, inner), ConstraintMonitor(b))
    # undeclared: refused when the specs are built, naming the key and both ways out
    with pytest.raises(ConstraintError, match=(
            r"ConstraintMonitor\('b'\): the mask 'action_mask' written upstream comes without "
            r"its tally .*write_tally=True.*ConstraintSet")):
        refused.reset()
    check_env_specs(env)
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(60, break_when_any_done=False)
    assert check_joint([a, b], rollout) + check_joint([a, b], rollout["next"]) > 0

def monitored_by(constraints, write_tally=False):
    """A CartPole monitored by ``constraints`` (their tally written with ``write_tally``)."""
    return TransformedEnv(make_gym(), ConstraintSet(constraints, write_tally=write_tally))


# ------------------------------------------------------------- 3. env's mask
class MaskedCountingEnv(EnvBase):
    """Counts steps; its mask is part of its state: each action taken is masked off.

    Done when no action is left (so the episode lasts ``n`` steps whatever the order),
    like the masked counting env of TorchRL's tests.
    """

    def __init__(self, n: int = 4):
        super().__init__(batch_size=torch.Size([]))
        self.n = n
        self.action_spec = Categorical(n)
        self.full_observation_spec = Composite(
            count=Unbounded((1,), dtype=torch.int64),
            action_mask=Binary(n, shape=(n,), dtype=torch.bool))
        self.full_state_spec = Composite(action_mask=Binary(n, shape=(n,), dtype=torch.bool))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict=None):
        return Composite(count=self.full_observation_spec["count"]).zero().update(
            {"action_mask": torch.ones(self.n, dtype=torch.bool)})

    def _step(self, tensordict):
        mask = tensordict["action_mask"].clone()
        mask[tensordict["action"]] = False
        out = tensordict.empty()
        out.set("count", tensordict["count"] + 1)
        out.set("action_mask", mask)
        out.set("reward", torch.zeros(1))
        out.set("done", (~mask.any()).reshape(1))
        out.set("terminated", (~mask.any()).reshape(1))
        return out

    def _set_seed(self, seed):
        return seed


def test_an_env_that_reads_its_own_mask_keeps_it():
    c = Constraint.from_regex("no-a0-then-a1", ".* x y", ["x", "y", "z", "z"])
    env = TransformedEnv(MaskedCountingEnv(), Compose(
        ConstraintMonitor(c, env_mask_key="action_mask", mask_key=COMBINED),
        ActionMask(mask_key=COMBINED)))
    check_env_specs(env)
    torch.manual_seed(0)
    for _ in range(5):
        rollout = env.rollout(10)
        assert rollout.shape == (4,)  # every action once, as without the monitor
        assert rollout["next", "count"][-1].item() == 4
        # the env's mask is the env's: each taken action masked off, nothing else
        mask = torch.ones(4, dtype=torch.bool)
        for t in range(4):
            assert torch.equal(rollout["action_mask"][t], mask)
            mask = mask.clone()
            mask[rollout["action"][t]] = False
        check_joint([c], rollout, COMBINED, "action_mask")
        assert not rollout["next", c.violation_key].any()  # rand within the combined mask
    # the last step leaves only the env's all-False mask: passed through, flagged
    last = rollout["next"][-1]
    assert not last[COMBINED].any() and last[FLAG].item()
    refused = TransformedEnv(MaskedCountingEnv(), ConstraintMonitor(c))
    with pytest.raises(ConstraintError, match="declares 'action_mask' itself"):
        refused.reset()


def make_counting():
    return MaskedCountingEnv()


def test_an_env_mask_across_partial_resets_of_a_batched_env():
    # the batched env's reset output holds stale masks for the envs that do not reset:
    # the monitor keeps what it wrote last for those rows
    c = Constraint.from_regex("no-xx", ".* x x", ["x", "y", "z", "z"])
    env = TransformedEnv(SerialEnv(2, make_counting), Compose(
        ConstraintMonitor(c, env_mask_key="action_mask", mask_key=COMBINED),
        ActionMask(mask_key=COMBINED)))
    torch.manual_seed(0)
    td = env.reset()
    partial = 0
    for t in range(120):
        assert torch.equal(env.action_spec.mask, td[COMBINED]), t
        assert check_joint([c], td, COMBINED, "action_mask") == 0
        td = env.rand_action(td)
        out, td = env.step_and_maybe_reset(td)
        if t % 3 == 1:
            td.set("done", torch.tensor([[True], [False]]))
            td = env.maybe_reset(td)
            partial += 1
    assert partial > 10


def test_a_missing_env_mask_key_is_an_error():
    env = TransformedEnv(make_gym(), ConstraintMonitor(lr_constraint(), env_mask_key="legal"))
    with pytest.raises(ConstraintError, match="env_mask_key='legal' is not in"):
        env.reset()


# ----------------------------------------------------------------- 4. dtypes
SEAQUEST_NOOP = 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16, torch.half])
def test_dtype_casts_leave_the_monitor_intact(dtype):
    c = lr_constraint(".* (l r){2}", penalty=-10.0)
    monitor = ConstraintMonitor(c).to(dtype)
    env = TransformedEnv(make_gym(), Compose(monitor, ActionHistory(3).to(dtype)))
    env.set_seed(0)
    td = env.reset()
    acts = [L, R, L, R, R, L, R, L, R]
    eye = torch.eye(2, dtype=torch.int64)
    want_states, want_flags = oracle(c, acts, [True] + [False] * (len(acts) - 1))
    for t, a in enumerate(acts):
        td = env.step(td.set("action", eye[a]))
        nxt = td["next"]
        assert nxt[c.state_key].item() == want_states[t]
        assert nxt[c.violation_key].item() == want_flags[t]
        assert nxt["reward"].dtype == torch.float32
        assert nxt["reward"].item() == 1.0 - 10.0 * want_flags[t]
        assert nxt["action_history"].tolist()[-1] == a
        assert nxt["action_mask"].tolist() == c.mask_table[want_states[t]].tolist()
        td = step_mdp(td)


def test_a_cast_monitor_on_minatar_seaquest_reads_noop_as_noop():
    c = Constraint.from_preset("no-2d-dithering", env="MinAtar/Seaquest-v1")
    env = TransformedEnv(make_gym("MinAtar/Seaquest-v1", categorical=True),
                         ConstraintMonitor(c).to(torch.float64))
    env.set_seed(0)
    td = env.step(env.reset().set("action", torch.tensor(SEAQUEST_NOOP)))
    noop = c.alphabet.symbol_of(SEAQUEST_NOOP)
    assert td["next", c.state_key].item() == c.dfa.step(c.start, noop)
    assert not td["next", c.violation_key].item()


def test_device_moves_follow_the_module():
    monitor = ConstraintMonitor(lr_constraint())
    monitor.to("meta")
    tables = monitor._tables
    assert tables.step_rows.device.type == "meta"
    assert tables.reset_rows.device.type == "meta" and tables.start.device.type == "meta"


def test_the_last_written_state_is_in_declared_buffers_that_move_and_keep_their_dtypes():
    c = lr_constraint(".* l l", penalty=-2.0)
    env = TransformedEnv(make_gym(), ConstraintMonitor(c, write_tally=True))
    td = env.step(env.reset().set("action", torch.tensor([1, 0])))
    monitor = env.transform
    buffers = dict(monitor.named_buffers())
    assert torch.equal(buffers["_last_state"], td["next", c.state_key])
    assert torch.equal(buffers["_last_mask"], td["next", "action_mask"])
    assert torch.equal(buffers["_last_tally"], td["next", "constraints", "mask_tally"])
    assert not any(k.startswith("_last") for k in monitor.state_dict())  # not persistent
    monitor.to(torch.float64)
    dtypes = {k: v.dtype for k, v in monitor.named_buffers()}
    assert dtypes["_last_tally"] == torch.float32 and dtypes["_last_state"] == torch.int64
    monitor.to("meta")
    assert {v.device.type for _, v in monitor.named_buffers()} == {"meta"}


# ---------------------------------------------------------- 5. invalid actions
@pytest.mark.parametrize("action, shown", [
    (torch.tensor(-1), "-1"), (torch.tensor(2), "2"), (torch.tensor(10**6), "1000000")])
def test_an_invalid_index_is_an_error_not_another_action(action, shown):
    c = lr_constraint()
    for transform in (ConstraintMonitor(c), ActionHistory(3)):
        env = TransformedEnv(make_gym(categorical=True), transform)
        td = env.reset().set("action", action)
        with pytest.raises(ConstraintError, match=rf"invalid action {shown} in env \(\).*\[0, 2\)"):
            transform._step(td, td.empty())


@pytest.mark.parametrize("row", [[1, 1], [0, 0], [2, -1], [-1, 1]])
def test_an_invalid_one_hot_is_an_error(row):
    env = TransformedEnv(SerialEnv(2, make_gym), ConstraintMonitor(lr_constraint()))
    td = env.reset()
    action = torch.tensor([[1, 0], row])
    with pytest.raises(ConstraintError, match=re.escape(f"invalid action {row} in env (1,)")):
        env.transform._step(td.set("action", action), td.empty())


def test_minatar_breakout_minus_one_is_refused():
    c = Constraint.from_preset("no-1d-dithering", env="MinAtar/Breakout-v1")
    env = TransformedEnv(make_gym("MinAtar/Breakout-v1", categorical=True),
                         ConstraintMonitor(c))
    env.set_seed(0)
    td = env.reset()
    for a in (1, 2, 1):
        td = step_mdp(env.step(td.set("action", torch.tensor(a))))
    with pytest.raises(ConstraintError, match=r"invalid action -1 in env \(\); expected an "
                                              r"index in \[0, 3\)"):
        env.step(td.set("action", torch.tensor(-1)))


def test_batched_invalid_index_names_the_env():
    env = TransformedEnv(SerialEnv(3, functools.partial(make_gym, "CartPole-v1", True)),
                         ConstraintMonitor(lr_constraint()))
    td = env.reset().set("action", torch.tensor([0, 1, 5]))
    with pytest.raises(ConstraintError, match=r"invalid action 5 in env \(2,\)"):
        env.transform._step(td, td.empty())  # CartPole itself would refuse 5 first



def test_minatar_breakout_minus_one_is_the_last_action_when_asked_to_wrap():
    # MinAtar indexes its action set with the action: -1 is the last action, "r" on Breakout
    c = Constraint.from_preset("no-1d-dithering", env="MinAtar/Breakout-v1", reset="none")
    out = {}
    for last in (-1, 2):
        env = TransformedEnv(make_gym("MinAtar/Breakout-v1", categorical=True), Compose(
            ConstraintMonitor(c, wrap_negative_actions=True),
            ActionHistory(4, wrap_negative_actions=True)))
        env.set_seed(0)
        td = env.reset()
        for a in (1, 2, 1, last):
            td = env.step(td.set("action", torch.tensor(a)))
            nxt = td["next"]
            td = step_mdp(td)
        out[last] = nxt
    assert [c.alphabet.symbol_of(a) for a in (1, 2, 1, 2)] == ["l", "r", "l", "r"]
    assert out[-1][c.violation_key].item() and out[2][c.violation_key].item()
    assert out[-1][c.state_key].item() == out[2][c.state_key].item()
    assert out[-1]["action_history"].tolist() == [1, 2, 1, 2]
    with pytest.raises(ConstraintError, match=r"invalid action -4 in env \(\).*\[-3, 3\)"):
        env.transform[0]._step(td.set("action", torch.tensor(-4)), td.empty())  # MinAtar too


@pytest.mark.parametrize("reward_dtype", [torch.float64, torch.bfloat16])
def test_the_penalty_is_added_in_the_env_reward_dtype(reward_dtype):
    from torchrl.envs.transforms import DTypeCastTransform

    c = lr_constraint(".* l l", penalty=-10.0)
    env = TransformedEnv(make_gym(), Compose(
        DTypeCastTransform(torch.float32, reward_dtype, in_keys=["reward"]),
        ConstraintMonitor(c).to(torch.float64)))
    check_env_specs(env)
    td = env.reset()
    eye = torch.eye(2, dtype=torch.int64)
    rewards = []
    for _ in range(2):
        td = env.step(td.set("action", eye[L]))
        assert td["next", "reward"].dtype == reward_dtype
        rewards.append(td["next", "reward"].item())
        td = step_mdp(td)
    assert rewards == [1.0, -9.0]


def test_monitors_with_separate_masks_need_separate_tally_and_flag_keys():
    a, b = lr_constraint(".* l l", name="a"), lr_constraint(".* r r", name="b")
    clash = TransformedEnv(make_gym(), Compose(
        ConstraintMonitor(a), ConstraintMonitor(b, mask_key="other_mask")))
    with pytest.raises(ConstraintError, match="already written upstream.*separate tally_key"):
        clash.reset()
    apart = TransformedEnv(make_gym(), Compose(
        ConstraintMonitor(a), ConstraintMonitor(b, mask_key="other_mask",
                                                tally_key="other_tally",
                                                mask_fallback_key="other_flag")))
    td = apart.reset()
    assert td["action_mask"].tolist() == a.mask_table[a.start].tolist()
    assert td["other_mask"].tolist() == b.mask_table[b.start].tolist()


def make_monitored_categorical(c):
    return TransformedEnv(make_gym(categorical=True), ConstraintMonitor(c))


@pytest.mark.parametrize("where", ["monitors-inside", "env-mask-inside"])
def test_partial_reset_action_mask_for_masks_from_inside_a_batched_env(where):
    from torchrl_fl.transforms.action_mask import PartialResetActionMask

    c = lr_constraint(".* r r")
    if where == "monitors-inside":
        make, key = functools.partial(make_monitored_categorical, c), "action_mask"
    else:  # no monitor at all: TorchRL's own masked env in a SerialEnv
        make, key = make_counting, "action_mask"
    outside = {}
    for cls in (ActionMask, PartialResetActionMask):
        env = TransformedEnv(SerialEnv(3, make), cls(mask_key=key))
        env.set_seed(0)
        torch.manual_seed(0)
        td, bad = env.reset(), 0
        for t in range(150):
            assert cls is ActionMask or torch.equal(env.action_spec.mask, td[key]), t
            mask = td[key].clone()
            td = env.rand_action(td)
            bad += int((~mask.gather(-1, td["action"].reshape(3, 1))).sum())
            _, td = env.step_and_maybe_reset(td)
            if t % 7 == 3:
                td.set("_reset", torch.tensor([[True], [False], [False]]))
                td = env.reset(td)
        outside[cls.__name__] = bad
    assert outside["ActionMask"] > 0  # TorchRL's ActionMask reads the stale rows
    assert outside["PartialResetActionMask"] == 0
