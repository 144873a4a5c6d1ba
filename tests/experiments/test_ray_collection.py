"""Distributed collection through TorchRL's RayCollector: 2 remote workers, each stepping a
batch of MinAtar envs with the constraint monitor inside; what comes back is checked step
by step against an offline DFA replay in plain Python.
"""

from __future__ import annotations

import functools

import pytest
import ray  # the [ray] extra: installed by the README's test command and CI
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.modules import EGreedyModule

from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.experiments.ray_collection import ray_collector

GAME = "MinAtar/Breakout-v1"
WORKERS, ENVS, STEPS = 2, 2, 24
KWARGS = dict(track_traj_ids=False, auto_register_policy_transforms=False, env_device="cpu",
              policy_device="cpu", storing_device="cpu")


@pytest.fixture(scope="module")
def ray_cluster():
    from torchrl_fl.experiments.ray_sweep import LOCAL_RAY

    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, **{**LOCAL_RAY, "log_to_driver": False})
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(1)  # the agent's initial weights, whatever ran before this module
    config = TrainConfig(game=GAME, method="dfa-onehot", enforce_train=True, num_envs=ENVS)
    constraints = make_constraints(config)
    env = make_env(GAME, constraints, method=config.method, num_envs=ENVS)
    agent = make_agent(config, env, constraints)
    env.close()
    fns = [functools.partial(make_env, GAME, constraints, method=config.method, num_envs=ENVS,
                             seed=7 + 1000 * w) for w in range(WORKERS)]
    return constraints[0], agent, fns


def _collector(fns, policy, batches: int):
    return ray_collector(fns, policy, frames_per_batch=WORKERS * ENVS * STEPS,
                         total_frames=batches * WORKERS * ENVS * STEPS, collector_kwargs=KWARGS)


def _safe_states(dfa, symbols) -> set[int]:
    """States with an infinite non-violating future (greatest fixpoint), read off the DFA."""
    safe = set(range(dfa.num_states)) - set(dfa.accepting)
    while True:
        keep = {q for q in safe if any(dfa.step(q, s) in safe for s in symbols)}
        if keep == safe:
            return safe
        safe = keep


def _offline_mask(dfa, alphabet, safe, state) -> list[bool]:
    """The monitor's mask as the Semantics page defines it: lookahead, else one step, else all."""
    nxt = [dfa.step(state, alphabet.symbol_of(a)) for a in range(alphabet.num_actions)]
    for allowed in ([q in safe for q in nxt], [q not in dfa.accepting for q in nxt]):
        if any(allowed):
            return allowed
    return [True] * alphabet.num_actions


def _replay(constraint, batches) -> dict:
    """Check every step of every (worker, env) against a plain-Python DFA replay."""
    dfa, alphabet = constraint.dfa, constraint.alphabet
    safe = _safe_states(dfa, alphabet.symbols)
    data = torch.cat(batches, dim=-1)  # [workers, envs, steps]: the trajectories go on
    assert data.batch_size == (WORKERS, ENVS, STEPS * len(batches))
    state_key, violation_key = constraint.state_key, constraint.violation_key
    counts = {"steps": 0, "violations": 0, "forbidden": 0, "masked": 0, "resets": 0}
    for w in range(WORKERS):
        for e in range(ENVS):
            traj = data[w, e]
            state = dfa.start
            for t in range(traj.shape[0]):
                if t and bool(traj["next", "done"][t - 1]):
                    state = dfa.start
                    counts["resets"] += 1
                assert int(traj[state_key][t]) == state, (w, e, t)
                mask = _offline_mask(dfa, alphabet, safe, state)
                assert traj["action_mask"][t].tolist() == mask, (w, e, t)
                action = int(traj["action"][t])
                symbol = alphabet.symbol_of(action)
                nxt = dfa.step(state, symbol)
                violated = nxt in dfa.accepting
                counts["forbidden"] += violated  # an action the one-step rule forbids
                counts["masked"] += not all(mask)
                if violated and constraint.reset == "partial":
                    nxt = dfa.start
                assert bool(traj[("next", *violation_key)][t]) == violated, (w, e, t)
                assert int(traj[("next", *state_key)][t]) == nxt, (w, e, t)
                counts["violations"] += violated
                counts["steps"] += 1
                state = nxt
    return counts


def test_masked_policy_on_remote_workers_matches_the_offline_replay(ray_cluster, setup):
    constraint, agent, fns = setup
    egreedy = agent.policy[-1]
    egreedy.eps.fill_(1.0)  # uniformly random among the allowed actions
    collector = _collector(fns, agent.policy, batches=10)
    try:
        batches = []
        for data in collector:
            batches.append(data)
            if len(batches) == 5:  # about 2% of random steps can dither: some 10 here
                break
        counts = _replay(constraint, batches)
        assert counts["steps"] == 5 * WORKERS * ENVS * STEPS
        assert counts["masked"] > 0  # the enforcer had actions to forbid...
        assert counts["forbidden"] == counts["violations"] == 0  # ...and none was taken

        # The learner's new weights and epsilon reach the workers: greedy actions there are
        # the ones the learner's own enforcer picks on the same inputs.
        enforcer = agent.policy[0]
        before = TensorDict.from_module(enforcer).clone()
        torch.manual_seed(0)
        with torch.no_grad():
            for p in agent.q_actor.parameters():
                p.normal_()
        egreedy.eps.fill_(0.0)
        collector.update_policy_weights_()
        data = next(iter(collector))
        inputs = data.select(*enforcer.in_keys)
        ours = enforcer(inputs.clone())
        assert torch.equal(ours["action"], data["action"])
        # (float sums in another batch shape: equal up to rounding)
        torch.testing.assert_close(ours["action_value"], data["action_value"], rtol=1e-4,
                                   atol=1e-4)
        with before.to_module(enforcer):  # the old weights value these inputs otherwise
            old = enforcer(inputs.clone())["action_value"]
        assert (old - data["action_value"]).abs().max() > 1e-3
    finally:
        collector.shutdown()


def test_unmasked_policy_violates_as_the_offline_replay_says(ray_cluster, setup):
    constraint, agent, fns = setup
    spec = agent.policy[-1].spec
    random_unmasked = TensorDictSequential(agent.q_actor, EGreedyModule(spec.clone(),
                                                                        eps_init=1.0))
    collector = _collector(fns, random_unmasked, batches=6)  # some 12 violations expected
    try:
        batches = [data for data in collector]  # list() would call len(), which RayCollector lacks
    finally:
        collector.shutdown()
    assert len(batches) == 6
    counts = _replay(constraint, batches)
    assert counts["violations"] > 0 and counts["violations"] == counts["forbidden"]


def test_bad_split_or_device_is_a_clear_error(setup):
    _, agent, fns = setup
    with pytest.raises(ConfigError, match="frames_per_batch=7"):
        ray_collector(fns, agent.policy, frames_per_batch=7, total_frames=70)
    off_cpu = torch.nn.Linear(2, 2, device="meta")  # a learner's policy on another device
    with pytest.raises(ConfigError, match=r"\['meta'\]"):
        ray_collector(fns, off_cpu, frames_per_batch=8, total_frames=80)


def test_dqn_recipe_trains_on_remote_collectors(ray_cluster, tmp_path):
    import csv

    from torchrl_fl.experiments import dqn

    config = TrainConfig(game=GAME, method="dfa-onehot", enforce_train=True, collector="ray",
                         num_workers=WORKERS, num_envs=ENVS, frames_per_batch=32,
                         total_frames=384, init_random_frames=128, batch_size=16,
                         buffer_size=1000, log="none", log_every_frames=128,
                         checkpoint_every_frames=256, output_dir=str(tmp_path))
    run_dir = dqn.train(config)
    final = torch.load(run_dir / "final.pt", weights_only=True)
    assert final["frames"] == 384 and final["updates"] > 0
    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frames"]) for r in rows] == [128, 256, 384]
    episodes = sum(int(r["episodes"]) for r in rows)
    assert episodes > 0  # the remote envs' episode ends reached the learner...
    assert all(float(r["violations/no-1d-dithering"] or 0) == 0 for r in rows)  # ...unviolated


def test_ppo_recipe_trains_on_remote_collectors(ray_cluster, tmp_path):
    from torchrl_fl.experiments import ppo

    config = TrainConfig.from_preset(
        "ppo-minatar", method="masked", constraints=("no-1d-dithering",), collector="ray",
        num_workers=WORKERS, num_envs=ENVS, frames_per_batch=128, total_frames=384,
        num_minibatches=2, ppo_epochs=1, log="none", log_every_frames=128,
        output_dir=str(tmp_path))
    run_dir = ppo.train(config)
    final = torch.load(run_dir / "final.pt", weights_only=True)
    assert final["frames"] == 384 and final["updates"] == 6  # 3 batches x 2 minibatches
    import csv

    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert sum(int(r["episodes"] or 0) for r in rows) > 0
    assert all(float(r["violations/no-1d-dithering"] or 0) == 0 for r in rows)
