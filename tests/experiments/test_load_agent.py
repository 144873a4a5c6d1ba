"""load_agent: a trained run acting on plain Gymnasium observations.

The oracles are independent of the agent's stack: a plain-Python replay of each
constraint's DFA over the actions returned, a brute-force enforcer (the best
Q-value among the actions whose next DFA state is not accepting), the
evaluation env of ``make_env`` driven in lockstep, and ``evaluate_agent``'s
records.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_fl import TorchrlFLError
from torchrl_fl.experiments import TrainConfig, recipes
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.experiments.evaluation import evaluate_agent
from torchrl_fl.experiments.load import AgentError, TrainedAgent, load_agent
from torchrl_fl.modules import ConstraintEnforcer

GAME = "MinAtar/Breakout-v1"
STEPS = 400


@pytest.fixture(scope="module")
def dqn_run(tmp_path_factory):
    config = TrainConfig(method="masked", total_frames=2000, init_random_frames=500,
                         num_envs=1, frames_per_batch=50, log="none", seed=0,
                         output_dir=str(tmp_path_factory.mktemp("runs")))
    return recipes.train(config)


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    config = TrainConfig.from_preset("ppo-minatar", method="masked", total_frames=1024,
                                     num_envs=2, frames_per_batch=256, num_minibatches=2,
                                     log="none", seed=0,
                                     output_dir=str(tmp_path_factory.mktemp("runs")))
    return recipes.train(config)


class Replay:
    """The constraints' DFAs stepped in plain Python over actions (partial reset mode)."""

    def __init__(self, constraints):
        self.constraints = constraints
        self.restart()

    def restart(self):
        self.states = [c.dfa.start for c in self.constraints]

    def next_states(self, action):
        return [c.dfa.step(q, c.alphabet.symbol_of(action))
                for c, q in zip(self.constraints, self.states, strict=True)]

    def violates(self, action) -> bool:
        return any(q in c.dfa.accepting for c, q in zip(
            self.constraints, self.next_states(action), strict=True))

    def step(self, action) -> int:
        """Step with ``action``; the number of constraints it violates."""
        states = self.next_states(action)
        hits = [q in c.dfa.accepting for c, q in zip(self.constraints, states, strict=True)]
        self.states = [c.dfa.start if hit else q
                       for c, q, hit in zip(self.constraints, states, hits, strict=True)]
        return sum(hits)


def play(agent: TrainedAgent, run_dir, *, steps: int = STEPS, seed: int = 0):
    """A plain Gymnasium loop; per step (action, greedy action, violations, replay allowed)."""
    env = agent.make_env()
    replay = Replay(agent.constraints)
    observation, _ = env.reset(seed=seed)
    start, out = True, []
    _, actor = recipes.load_actor(run_dir)
    for _ in range(steps):
        action = agent.act(observation, episode_start=start)
        if start:
            replay.restart()
        start = False
        with torch.no_grad():
            q = actor(TensorDict(observation=torch.as_tensor(observation)))["action_value"]
        allowed = [a for a in range(env.action_space.n) if not replay.violates(a)]
        names = [c.name for c in agent.constraints]
        assert agent.dfa_states == dict(zip(names, replay.states, strict=True))
        out.append((action, int(q.argmax()), q.numpy(), allowed, replay.step(action)))
        observation, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            observation, _ = env.reset()
            start = True
    env.close()
    return out


def test_enforced_dqn_agent_never_violates_and_is_the_masked_argmax(dqn_run):
    agent = load_agent(dqn_run)
    steps = play(agent, dqn_run)
    assert sum(v for *_, v in steps) == 0
    for action, _, q, allowed, _ in steps:
        assert isinstance(action, int)
        assert action == max(allowed, key=lambda a: q[a])  # the brute-force enforcer
    # the mask was exercised: the greedy action would have violated at some steps
    assert sum(greedy != action for action, greedy, *_ in steps) > 0


def test_unenforced_dqn_agent_is_the_greedy_argmax_and_violates(dqn_run):
    steps = play(load_agent(dqn_run, enforce=False), dqn_run)
    assert [a for a, *_ in steps] == [g for _, g, *_ in steps]
    assert sum(v for *_, v in steps) > 0


def test_ppo_agent_is_the_mode_of_its_policy(ppo_run):
    steps = play(load_agent(ppo_run), ppo_run, steps=200)
    assert sum(v for *_, v in steps) == 0
    for action, _, logits, allowed, _ in steps:
        assert action == max(allowed, key=lambda a: logits[a])


@pytest.mark.parametrize("enforce", [True, False])
def test_actions_are_the_evaluation_envs_step_for_step(dqn_run, enforce):
    """In lockstep with the evaluation stack: same observation, same action, every step."""
    config, actor = recipes.load_actor(dqn_run)
    constraints = make_constraints(config.game, config.constraints, penalty=0.0,
                                   reset="partial")
    env = make_env(config.game, constraints, method=config.method, shaping=False, seed=3)
    policy = ConstraintEnforcer(actor, constraints) if enforce else actor
    agent = load_agent(dqn_run, enforce=enforce)
    td, start, episodes = env.reset(), True, 0
    with torch.no_grad():
        for _ in range(STEPS):
            td = policy(td)
            assert agent.act(td["observation"].numpy(), episode_start=start) == int(td["action"])
            td = env.step(td)
            start = bool(td["next", "done"])
            episodes += start
            td = env.reset() if start else td["next"].exclude("reward", "done",
                                                              "terminated", "truncated")
    env.close()
    assert episodes >= 1  # episode starts were crossed


@pytest.mark.parametrize("enforce", [True, False])
def test_a_gymnasium_loop_gives_the_evaluation_records(dqn_run, enforce):
    """evaluate_agent on test seed 5 and the same seed in a plain Gymnasium loop agree."""
    records = evaluate_agent(dqn_run, test_seeds=(5,), episodes=2, enforcer=enforce,
                             max_steps=150)
    agent = load_agent(dqn_run, enforce=enforce)
    env = agent.make_env()
    env.reset(seed=5)  # make_env(seed=5) seeds with a reset; each episode resets again
    replay = Replay(agent.constraints)
    for record in records:
        observation, _ = env.reset()
        replay.restart()
        reward, violations, steps, terminated = 0.0, 0, 0, False
        start = True
        while steps < 150:
            action = agent.act(observation, episode_start=start)
            start = False
            violations += replay.step(action)
            observation, r, terminated, truncated, _ = env.step(action)
            reward += r
            steps += 1
            if terminated or truncated:
                break
        assert (reward, violations, steps) == (record.reward, sum(record.violations.values()),
                                               record.steps)
        assert record.truncated == (not terminated)
    env.close()


def test_episode_start_restarts_the_automaton(dqn_run):
    """After episode_start the DFA is at its start, whatever came before."""
    agent = load_agent(dqn_run, enforce=False)
    c = agent.constraints[0]
    env = agent.make_env()
    observation, _ = env.reset(seed=1)
    assert agent.dfa_states == {}
    agent.act(observation)
    assert agent.dfa_states == {c.name: c.dfa.start}
    for _ in range(200):  # until the automaton is elsewhere
        action = agent.act(observation)
        if agent.dfa_states[c.name] != c.dfa.start:
            break
        observation, *_ = env.step(action)
    assert agent.dfa_states[c.name] != c.dfa.start
    agent.act(observation, episode_start=True)
    assert agent.dfa_states == {c.name: c.dfa.start}
    agent.reset()
    assert agent.dfa_states == {}
    agent.act(observation)
    assert agent.dfa_states == {c.name: c.dfa.start}


def test_agent_knows_its_run(dqn_run):
    agent = load_agent(dqn_run)
    saved = torch.load(dqn_run / "final.pt", weights_only=True)["config"]
    assert agent.config == TrainConfig.from_dict(saved)
    assert agent.config.method == "masked" and agent.config.total_frames == 2000
    assert [c.name for c in agent.constraints] == list(agent.config.constraints)
    assert repr(agent) == ("TrainedAgent(game='MinAtar/Breakout-v1', algo='dqn', "
                           "method='masked', constraints=['no-1d-dithering'], enforce=True)")


def test_checkpoint_of_an_unfinished_run_is_read(dqn_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(dqn_run, run)
    (run / "final.pt").unlink()
    observation, _ = load_agent(run).make_env().reset(seed=0)
    assert load_agent(run).act(observation) in range(3)


def test_missing_folder(tmp_path):
    with pytest.raises(TorchrlFLError, match=r"Run folder '.*nowhere' does not exist"):
        load_agent(tmp_path / "nowhere")


def test_folder_without_checkpoint(tmp_path):
    with pytest.raises(TorchrlFLError, match="has no final.pt or checkpoint.pt"):
        load_agent(tmp_path)


def test_corrupt_checkpoint_is_named(dqn_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(dqn_run, run)
    final = run / "final.pt"
    final.write_bytes(final.read_bytes()[:100])
    with pytest.raises(TorchrlFLError, match=r"Checkpoint '.*final\.pt' is unreadable"):
        load_agent(run)


def test_bad_settings(dqn_run):
    with pytest.raises(AgentError, match=r"enforce='yes': expected True or False"):
        load_agent(dqn_run, enforce="yes")
    with pytest.raises(AgentError, match=r"lookahead='deep': expected True, False or"):
        load_agent(dqn_run, lookahead="deep")


def test_observation_of_the_wrong_shape(dqn_run):
    agent = load_agent(dqn_run)
    observation, _ = agent.make_env().reset(seed=0)
    batch = np.stack([observation, observation])
    with pytest.raises(AgentError, match=r"shape \(10, 10, 4\) .* got shape \(2, 10, 10, 4\)"):
        agent.act(batch)
    with pytest.raises(AgentError, match=r"shape \(10, 10, 4\) .* got shape \(84, 84\)"):
        agent.act(np.zeros((84, 84), np.uint8))
    with pytest.raises(AgentError, match="numeric array"):
        agent.act("pixels")
    with pytest.raises(AgentError, match="numeric array"):
        agent.act({"observation": observation})
    assert agent.act(observation) in range(3)  # a refused observation changes nothing


def diverge_where_the_greedy_action_would_violate(run_dir, *, steps: int, symbol_of):
    """Enforced and unenforced agents on the same seed: equal until the greedy one violates.

    Returns the unenforced agent's violations (by a plain-Python replay); asserts that
    the enforced agent has none, that both agree on every step before the first of
    them, and that they differ there.
    """
    played = {}
    for enforce in (False, True):
        agent = load_agent(run_dir, enforce=enforce)
        env = agent.make_env()
        (c,) = agent.constraints
        observation, _ = env.reset(seed=0)
        state, actions, violations = c.dfa.start, [], []
        for _ in range(steps):
            action = agent.act(observation)
            state = c.dfa.step(state, symbol_of(c, action))
            violations.append(state in c.dfa.accepting)
            if violations[-1]:
                state = c.dfa.start
            actions.append(action)
            observation, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break  # the test's budgets end within one episode
        env.close()
        played[enforce] = actions, violations
    (greedy, violated), (enforced, enforced_violated) = played[False], played[True]
    assert not any(enforced_violated)
    assert any(violated), "the greedy agent never violates: the test checks nothing"
    first = violated.index(True)
    for a, b in zip(greedy[:first], enforced[:first], strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(greedy[first], enforced[first])
    return sum(violated)


def test_atari_agent_reads_raw_frames_and_is_enforced(tmp_path):
    config = TrainConfig(game="ALE/Breakout-v5", constraints=("no-1d-overactuating",),
                         method="masked", total_frames=200, init_random_frames=100,
                         batch_size=8, buffer_size=1000, num_envs=1, frames_per_batch=50,
                         log="none", seed=0, output_dir=str(tmp_path))
    run = recipes.train(config)
    observation, _ = load_agent(run).make_env().reset(seed=0)
    assert observation.shape == (210, 160) and observation.dtype == np.uint8
    diverge_where_the_greedy_action_would_violate(
        run, steps=60, symbol_of=lambda c, a: c.alphabet.symbol_of(int(a)))


def test_box_agent_is_projected(tmp_path):
    config = TrainConfig.from_preset("ppo-mujoco", constraints=("halfcheetah-overactuation",),
                                     total_frames=256, num_envs=1, frames_per_batch=256,
                                     num_minibatches=2, ppo_epochs=1, log="none", seed=0,
                                     output_dir=str(tmp_path))
    run = recipes.train(config)
    # Joint 0's torque saturated (its loc's output weights 0, bias 10): the greedy action
    # over-actuates from its second step, so the projection has work to do.
    saved = torch.load(run / "final.pt", weights_only=True)
    out = [k for k in saved["model"] if k.endswith("out.bias")]
    assert len(out) == 1, list(saved["model"])
    saved["model"][out[0]][0] = 10.0
    saved["model"][out[0].replace("bias", "weight")][0] = 0.0
    torch.save(saved, run / "final.pt")
    agent = load_agent(run)
    observation, _ = agent.make_env().reset(seed=0)
    action = agent.act(observation)
    assert isinstance(action, np.ndarray) and action.shape == (6,)
    assert action.dtype == np.float32 and np.all(np.abs(action) <= 1.0)

    def symbol_of(c, a):
        return c.alphabet.action_symbols[int(c.alphabet.cell_of(np.asarray(a)[None])[0])]

    diverge_where_the_greedy_action_would_violate(run, steps=200, symbol_of=symbol_of)
    with pytest.raises(AgentError, match="per-constraint"):
        load_agent(run, lookahead="per-constraint")


def test_state_conditioned_and_several_constraints_follow_the_evaluation_stack(tmp_path):
    """Two constraints, one reading labels of the observation: lockstep with make_env's stack.

    The agent's DFA states equal the evaluation env's before every action, and the enforced
    actions violate neither constraint (as that env counts them).
    """
    names = ("no-1d-dithering", "breakout-no-moving-away")
    config = TrainConfig(constraints=names, method="masked", total_frames=1000,
                         init_random_frames=200, num_envs=1, frames_per_batch=50,
                         log="none", seed=0, output_dir=str(tmp_path))
    run = recipes.train(config)
    _, actor = recipes.load_actor(run)
    constraints = make_constraints(GAME, names, penalty=0.0, reset="partial")
    env = make_env(GAME, constraints, method="masked", shaping=False, seed=4)
    policy = ConstraintEnforcer(actor, constraints)
    agent = load_agent(run)
    assert [c.name for c in agent.constraints] == list(names)
    td, start, violations, states_seen = env.reset(), True, 0, set()
    with torch.no_grad():
        for _ in range(300):
            td = policy(td)
            action = agent.act(td["observation"].numpy(), episode_start=start)
            assert action == int(td["action"])
            states = {c.name: int(td[c.state_key]) for c in constraints}
            assert agent.dfa_states == states
            states_seen.add(tuple(states.values()))
            td = env.step(td)
            violations += sum(int(td["next", c.violation_key]) for c in constraints)
            start = bool(td["next", "done"])
            td = env.reset() if start else td["next"].exclude("reward", "done",
                                                              "terminated", "truncated")
    env.close()
    assert violations == 0
    assert len(states_seen) > 2  # both automata moved


def test_atari_labels_from_the_ram_come_beside_the_frame(tmp_path):
    config = TrainConfig(game="ALE/Breakout-v5", constraints=("ale-breakout-no-moving-away",),
                         method="masked", total_frames=100, init_random_frames=50,
                         batch_size=8, buffer_size=1000, num_envs=1, frames_per_batch=50,
                         log="none", seed=0, output_dir=str(tmp_path))
    agent = load_agent(recipes.train(config))
    env = agent.make_env()
    observation, _ = env.reset(seed=0)
    assert sorted(observation) == ["observation", "ram"]
    np.testing.assert_array_equal(observation["ram"], env.unwrapped.ale.getRAM())
    with pytest.raises(AgentError, match=r"keys \['observation', 'ram'\] .* got ndarray"):
        agent.act(observation["observation"])
    for _ in range(20):
        action = agent.act(observation)
        assert action in range(4)
        observation, *_ = env.step(action)
    assert set(agent.dfa_states) == {"ale-breakout-no-moving-away"}
    env.close()
