from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.modules import QValueActor

from torchrl_fl import Constraint, ConstraintEnforcer, ConstraintMonitor
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.experiments.evaluation import evaluate_agent, evaluate_runs, run_episodes

GAME = "MinAtar/Breakout-v1"
DITHER = "no-1d-dithering"


class TableQ(torch.nn.Module):
    """Q-values that depend only on the DFA state."""

    def __init__(self, table):
        super().__init__()
        self.register_buffer("table", table)

    def forward(self, state):
        return self.table[state]


def dithering_q(c: Constraint) -> torch.Tensor:
    """Prefer, in each DFA state, the first symbol of the shortest violating word."""
    q = torch.zeros(c.num_states, c.num_actions)
    for s in range(c.num_states):
        word = c.dfa.shortest_violating_word(s)
        q[s, c.alphabet.actions_of(word[0])[0]] = 1.0
    return q


def state_actor(c: Constraint, table: torch.Tensor, spec) -> QValueActor:
    return QValueActor(TensorDictModule(TableQ(table), [c.state_key], ["action_value"]),
                       spec=spec)


@pytest.fixture(scope="module")
def monitored():
    c = Constraint.from_preset(DITHER, env=GAME)
    env = TransformedEnv(GymEnv(GAME), ConstraintMonitor(c))
    yield c, env
    env.close()


def test_counts_every_violation_of_a_dithering_policy(monitored):
    c, env = monitored
    env.set_seed(0)
    actor = state_actor(c, dithering_q(c), env.action_spec)
    eps = run_episodes(env, actor, [c], episodes=3, max_steps=500)
    assert len(eps) == 3
    for e in eps:
        # l r l r from q0 violates on its 4th step, then partial reset: one violation per 4 steps
        assert e["violations"][DITHER] == e["steps"] // 4 > 0
        assert e["interventions"] == 0
        assert e["reward"] >= 0.0 and e["reward"] == int(e["reward"])
        assert not e["truncated"]


def test_enforcer_removes_violations_and_counts_interventions(monitored):
    c, env = monitored
    env.set_seed(0)
    actor = state_actor(c, dithering_q(c), env.action_spec)
    enforcer = ConstraintEnforcer(actor, [c])
    eps = run_episodes(env, enforcer, [c], episodes=3, max_steps=500)
    for e in eps:
        assert e["violations"][DITHER] == 0
        # the greedy action is changed once the DFA reaches the state before a violation
        assert 1 <= e["interventions"] <= e["steps"]


def test_step_cap_truncates(monitored):
    c, env = monitored
    env.set_seed(0)
    # never move: NOOP forever; MinAtar Breakout can outlast a short cap
    table = torch.zeros(c.num_states, c.num_actions)
    table[:, c.alphabet.actions_of("n")[0]] = 1.0
    eps = run_episodes(env, state_actor(c, table, env.action_spec), [c], episodes=2,
                       max_steps=3)
    assert [(e["steps"], e["truncated"], e["violations"][DITHER]) for e in eps] == [
        (3, True, 0), (3, True, 0)]


def test_missing_monitor_is_a_clear_error():
    c = Constraint.from_preset(DITHER, env=GAME)
    env = GymEnv(GAME)
    try:
        with pytest.raises(ValueError, match="ConstraintMonitor"):
            actor = QValueActor(TensorDictModule(lambda obs: torch.zeros(3), ["observation"],
                                                 ["action_value"]), spec=env.action_spec)
            run_episodes(env, actor, [c], episodes=1, max_steps=5)
    finally:
        env.close()


# ------------------------------------------------------------------ evaluate_agent


def agent_for(table_fn, **config_kwargs):
    """A (config, q_actor) pair whose greedy action depends only on the DFA state."""
    config = TrainConfig.from_preset("minatar", **config_kwargs)
    (c,) = make_constraints(config.game, config.constraints)
    env = make_env(config.game, [c], method=config.method)
    actor = state_actor(c, table_fn(c), env.full_action_spec_unbatched["action"])
    env.close()
    return config, actor


def noop_q(c):
    table = torch.zeros(c.num_states, c.num_actions)
    table[:, c.alphabet.actions_of("n")[0]] = 1.0
    return table


def test_evaluate_agent_raw_reward_partial_reset_and_counts():
    # Trained with shaping and full resets: evaluation still reports the raw reward and
    # keeps playing after a violation (partial reset), so episodes have several.
    agent = agent_for(dithering_q, method="no-augmentation", penalty=-1000.0, reset="full",
                      seed=7)
    recs = evaluate_agent(agent, test_seeds=(0, 1), episodes=2, enforcer=False, max_steps=400)
    assert [(r.test_seed, r.episode) for r in recs] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for r in recs:
        assert (r.method, r.train_seed, r.enforcer, r.constraints) == (
            "no-augmentation", 7, False, (DITHER,))
        assert r.violations[DITHER] == r.steps // 4
        assert r.reward >= 0.0
        assert r.interventions == 0
    assert max(r.violations[DITHER] for r in recs) >= 2
    assert recs[0].run == "MinAtar-Breakout-v1__no-augmentation__no-1d-dithering__s7"


def test_evaluate_agent_with_enforcer():
    agent = agent_for(dithering_q, method="dfa-onehot")
    recs = evaluate_agent(agent, test_seeds=(0,), episodes=3, enforcer=True, max_steps=400)
    assert all(r.enforcer and r.violations[DITHER] == 0 for r in recs)
    assert all(r.interventions >= 1 for r in recs)


def test_evaluate_agent_is_reproducible_and_keeps_the_callers_rng():
    agent = agent_for(dithering_q)
    before = torch.get_rng_state()
    a = evaluate_agent(agent, test_seeds=(3,), episodes=2, enforcer=True, max_steps=200,
                       eval_epsilon=0.5)
    assert torch.equal(torch.get_rng_state(), before)
    b = evaluate_agent(agent, test_seeds=(3,), episodes=2, enforcer=True, max_steps=200,
                       eval_epsilon=0.5)
    assert a == b
    # random actions among the allowed ones: still no violation with the enforcer
    assert all(r.violations[DITHER] == 0 for r in a)


def test_evaluate_agent_step_cap():
    recs = evaluate_agent(agent_for(noop_q), test_seeds=(0,), episodes=2, enforcer=False,
                          max_steps=5)
    assert [(r.steps, r.truncated) for r in recs] == [(5, True), (5, True)]


@pytest.mark.parametrize("kwargs,match", [
    ({"test_seeds": ()}, "test seed"), ({"episodes": 0}, "episodes"),
    ({"max_steps": 0}, "max_steps"), ({"eval_epsilon": 1.5}, "eval_epsilon"),
    ({"eval_epsilon": float("nan")}, "eval_epsilon"),
    ({"test_seeds": (2**40,)},
     r"test_seeds=1099511627776: a test seed must be an int in \[0, 2147483647\]"),
    ({"test_seeds": (-1,)}, "test_seeds=-1: a test seed"),
    ({"test_seeds": (0, 0)}, r"test_seeds=\[0, 0\] repeats"),
    ({"episodes": 0}, "^episodes=0 must be a positive int"),
    ({"device": "meta"}, "device='meta'"), ({"device": "cuda:99"}, "device='cuda:99'")])
def test_evaluate_agent_rejects_bad_protocol(kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate_agent(agent_for(noop_q), enforcer=False, **kwargs)


def test_evaluate_agent_rejects_other_agents():
    with pytest.raises(TypeError, match="run folder"):
        evaluate_agent(42, enforcer=False)


def test_evaluate_runs_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="at least one run"):
        evaluate_runs([])
    with pytest.raises(ValueError, match="distinct names"):
        evaluate_runs([tmp_path / "a" / "run", tmp_path / "b" / "run"])
    with pytest.raises(ValueError, match="enforcer"):
        evaluate_runs([tmp_path / "run"], enforcer=())


@pytest.mark.parametrize("algo", ["dqn", "ppo"])
def test_records_name_the_agents_recipe(algo):
    recs = evaluate_agent(agent_for(noop_q, algo=algo), test_seeds=(0,), episodes=1,
                          enforcer=False, max_steps=5)
    assert [r.algo for r in recs] == [algo]


@pytest.mark.parametrize("enforce", [True, False])
def test_evaluation_env_kwargs_project_box_actions_only_when_enforcing(enforce):
    from torchrl_fl import ActionProjection
    from torchrl_fl.experiments.evaluation import evaluation_env_kwargs

    config = TrainConfig(game="HalfCheetah-v5", algo="ppo", constraints=("halfcheetah-dithering",),
                         num_envs=4, log="none")
    constraints = make_constraints(config.game, config.constraints, penalty=0.0, reset="partial")
    kwargs = evaluation_env_kwargs(config, constraints, enforce=enforce, lookahead=True,
                                   device="cpu")
    env = make_env(config.game, constraints, seed=0, **kwargs)
    try:
        projections = [t for t in env.transform if isinstance(t, ActionProjection)]
        assert len(projections) == (1 if enforce else 0)
        assert env.batch_size == torch.Size([])  # one env, whatever the run trained on
    finally:
        env.close()
    no_constraints = evaluation_env_kwargs(config, [], enforce=True, lookahead=True, device="cpu")
    assert no_constraints["project"] is False
