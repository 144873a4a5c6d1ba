"""The transform checklist with processes: ParallelEnv inside/outside, collectors (2 workers)."""

from __future__ import annotations

import functools

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, ParallelEnv, TransformedEnv
from torchrl.envs.transforms import ActionMask
from torchrl.envs.utils import check_env_specs

from tests.transforms._helpers import lr_constraint, make_gym, make_monitored, oracle
from torchrl_fl import ActionHistory, Constraint, ConstraintMonitor

TRAJ = ("collector", "traj_ids")


def check_batch(c: Constraint, batch) -> int:
    """Oracle check of a collector batch ``[*B, T]``: episodes split on trajectory ids."""
    batch = batch.reshape(-1, batch.shape[-1])
    total = 0
    for row in batch:
        traj = row[TRAJ].tolist()
        starts = [False] + [a != b for a, b in zip(traj[:-1], traj[1:], strict=True)]
        # the batch may begin mid-episode: replay from the state the monitor carried in
        first_state = row[c.state_key][0].item()
        states, flags = oracle(c, row["action"].argmax(-1).tolist(), starts, first_state)
        assert row["next", c.state_key].tolist() == states
        assert row["next", c.violation_key].squeeze(-1).tolist() == flags
        total += sum(flags)
    return total


def check_rollout(c: Constraint, env) -> None:
    check_env_specs(env)
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(60, break_when_any_done=False)
    for b in range(2):
        done = rollout["next", "done"][b].squeeze(-1).tolist()
        states, flags = oracle(c, rollout["action"][b].tolist(), [True] + done[:-1])
        assert rollout["next", c.state_key][b].tolist() == states
        assert rollout["next", c.violation_key][b].squeeze(-1).tolist() == flags
    assert rollout["next", c.violation_key].any()


def test_parallel_env_inside():
    # spawned workers: the monitor (and its constraint) is pickled into them
    c = lr_constraint("(r* l){3}", "partial")
    env = ParallelEnv(2, functools.partial(make_monitored, c, categorical=True))
    try:
        check_rollout(c, env)
    finally:
        env.close()


def test_parallel_env_outside():
    c = lr_constraint("(r* l){3}", "none")
    env = TransformedEnv(
        ParallelEnv(2, functools.partial(make_gym, "CartPole-v1", True), mp_start_method="fork"),
        Compose(ConstraintMonitor(c), ActionHistory(3)))
    try:
        check_rollout(c, env)
        assert env.rollout(3)["next", "action_history"].shape == (2, 3, 3)
    finally:
        env.close()


def make_masked_env(c: Constraint):
    return TransformedEnv(make_gym(), Compose(ConstraintMonitor(c), ActionMask()))


def always_left():
    return TensorDictModule(
        lambda obs: torch.nn.functional.one_hot(
            torch.zeros(obs.shape[:-1], dtype=torch.int64), 2),
        in_keys=["observation"], out_keys=["action"])


def test_collector_random_frames_respect_the_mask():
    c = lr_constraint(".* l{3}", "partial")
    collector = Collector(functools.partial(make_masked_env, c), always_left(),
                          frames_per_batch=100, total_frames=200, init_random_frames=100,
                          auto_register_policy_transforms=False)
    collector.set_seed(0)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    random_part, policy_part = batches
    assert random_part["action"].argmax(-1).eq(1).any()  # random frames are not all "l"
    assert not random_part["next", c.violation_key].any()
    assert policy_part["next", c.violation_key].sum() >= 10  # every third "l" violates
    assert check_batch(c, policy_part.unsqueeze(0)) == policy_part["next", c.violation_key].sum()


def test_multiprocess_collectors():
    c = lr_constraint(".* (l r){2}", "none")
    make = functools.partial(make_monitored, c)
    multi = MultiSyncCollector([make, make], None, frames_per_batch=80, total_frames=80)
    process = Collector(make, None, backend="process", num_collectors=1, sync=True,
                        frames_per_batch=40, total_frames=40)
    try:
        for collector in (multi, process):
            batch = next(iter(collector))
            assert batch["next", c.state_key].dtype == torch.int64
            assert check_batch(c, batch) == int(batch["next", c.violation_key].sum())
    finally:
        multi.shutdown()
        process.shutdown()
