"""The continuous-control recipes on Gymnasium's MuJoCo games (torchrl_fl.experiments.mujoco,
continuous, sac and the Box-action paths of ppo, envs, training and evaluation).

Each run is tiny (a few thousand frames of HalfCheetah-v5); what is checked is
what the recipes promise: the settings they refuse, the env's exact partial
resets, zero violations when the projection enforces, the PPO loss's
log-probabilities equal to those recorded at collection, checkpoints that round
trip (the networks' observation statistics included), resume, and evaluation
with and without the projection.
"""

from __future__ import annotations

import csv

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_fl.experiments import continuous, recipes, training
from torchrl_fl.experiments.checkpoint import load_checkpoint
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.continuous import MLPNetwork, fit_observation_stats
from torchrl_fl.experiments.envs import check_game, make_constraints, make_env
from torchrl_fl.experiments.evaluation import evaluate_agent
from torchrl_fl.experiments.mujoco import box_space, is_box_game
from torchrl_fl.experiments.ppo import PPOLearner
from torchrl_fl.experiments.sac import SACLearner

GAME = "HalfCheetah-v5"
DITHERING = "halfcheetah-dithering"
VIOLATION = ("next", "constraints", DITHERING, "violation")
#: PPO for a few thousand frames: 2 envs of 1024 steps per batch (two episodes end in each).
PPO_SMALL = dict(total_frames=2048, frames_per_batch=2048, num_envs=2, ppo_epochs=1,
                 num_minibatches=4, log="none", log_every_frames=2048,
                 checkpoint_every_frames=2048)
SAC_SMALL = dict(total_frames=512, frames_per_batch=64, num_envs=1, init_random_frames=128,
                 batch_size=32, buffer_size=4096, train_every=4, hidden_size=32, log="none",
                 log_every_frames=256, checkpoint_every_frames=256)


@pytest.fixture(autouse=True)
def _short_statistics_rollout(monkeypatch):
    """The learners' observation statistics from 512 random frames (4096 outside the tests)."""
    monkeypatch.setattr(continuous, "OBS_STATS_FRAMES", 512)


def _rows(run_dir):
    with (run_dir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- games and checks

def test_mujoco_ids_are_box_games_and_others_are_not():
    assert is_box_game("HalfCheetah-v5") and is_box_game("Reacher-v5")
    assert not is_box_game("CartPole-v1") and not is_box_game("MinAtar/Breakout-v1")
    assert not is_box_game("NoSuchGame-v0")
    space = box_space(GAME)
    assert (space.obs_dim, len(space.low)) == (17, 6)
    assert (space.low == -1).all() and (space.high == 1).all()
    check_game(GAME)  # accepted by the loop's checks


@pytest.mark.parametrize(("changes", "message"), [
    (dict(algo="dqn"), "algo='dqn' picks among discrete actions"),
    (dict(enforce_train=True), "use method='masked', which projects"),
    (dict(reward_clip=True), "reward_clip=True clips Atari rewards"),
    (dict(algo="sac", method="action-history"), "is not trained by algo='sac'"),
    (dict(algo="sac", game="MinAtar/Breakout-v1", constraints=("no-1d-dithering",)),
     "algo='sac' trains Gymnasium MuJoCo games"),
])
def test_configs_that_do_not_fit_box_actions_are_refused(changes, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig.from_preset("ppo-mujoco", **changes)


def test_env_settings_that_do_not_fit_box_actions_are_refused():
    cs = make_constraints(GAME, [DITHERING])
    with pytest.raises(ConfigError, match="feeds the last actions to the network"):
        make_env(GAME, cs, method="action-history")
    with pytest.raises(ConfigError, match="needs at least one constraint to project onto"):
        make_env(GAME, [], project=True)
    discrete = make_constraints("MinAtar/Breakout-v1", ["no-1d-dithering"])
    with pytest.raises(ConfigError, match="over the discrete actions"):
        make_env(GAME, discrete)
    with pytest.raises(ConfigError, match="projects Box actions, but 'MinAtar/Breakout-v1'"):
        make_env("MinAtar/Breakout-v1", discrete, project=True)


def test_evaluation_settings_that_do_not_fit_box_actions_are_refused():
    config = TrainConfig.from_preset("ppo-mujoco", **PPO_SMALL)
    env = make_env(GAME, [], seed=0)
    actor = recipes.recipe_module("ppo").greedy_actor(config, env, [])
    with pytest.raises(ConfigError, match="evaluate it greedily"):
        evaluate_agent((config, actor), test_seeds=(0,), episodes=1, enforcer=False,
                       eval_epsilon=0.1, max_steps=5)
    with pytest.raises(ConfigError, match="the discrete enforcer's rule"):
        evaluate_agent((config, actor), test_seeds=(0,), episodes=1, enforcer=True,
                       lookahead="per-constraint", max_steps=5)


# --------------------------------------------------------------------------------------- the env

def test_batched_env_resets_exactly_the_envs_a_full_mode_violation_ends():
    cs = make_constraints(GAME, [DITHERING], reset="full")
    env = make_env(GAME, cs, num_envs=3, seed=4)
    torch.manual_seed(0)
    data = env.rollout(400, break_when_any_done=False)  # random actions violate often
    done = data["next", "done"].squeeze(-1)
    violation = data[VIOLATION].squeeze(-1)
    assert violation.any(dim=1).all()  # every env was ended by a violation at least once
    assert torch.equal(done, violation)  # no time limit within 400 steps: every end is one
    steps = data["step_count"].squeeze(-1)
    for i in range(3):
        for t in range(1, 400):
            want = 0 if done[i, t - 1] else int(steps[i, t - 1]) + 1
            assert int(steps[i, t]) == want, (i, t)
    # the DFA restarts in exactly the envs that ended
    state = data["constraints", DITHERING, "state"]
    start = cs[0].start
    assert (state[:, 1:][done[:, :-1]] == start).all()


# ------------------------------------------------------------------------------------------ PPO

def test_ppo_log_probs_in_the_loss_equal_those_recorded_under_the_projection():
    config = TrainConfig.from_preset("ppo-mujoco", method="masked", **PPO_SMALL)
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, seed=1)()
    torch.manual_seed(1)
    learner = PPOLearner(config, env, cs)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        data = env.rollout(300, learner.policy, break_when_any_done=False)
    executed = data["next", "constraints", "executed_action"]
    projected = data["next", "constraints", "projected"].squeeze(-1)
    assert projected.any()  # the shield moved some actions ...
    assert not torch.equal(executed[projected], data["action"][projected])  # ... away from these
    assert torch.equal(executed[~projected], data["action"][~projected])  # others bit for bit
    assert not data[VIOLATION].any()  # and no executed word violates
    flat = data.reshape(-1)
    log_prob, _, _ = learner.loss._get_cur_log_prob(flat)
    recorded = flat[learner.loss.tensor_keys.sample_log_prob]
    # equal up to float32 rounding (the networks ran on batches of 2 then of 600, so their
    # matrix products round differently; tanh's inverse near the box's faces amplifies it)
    torch.testing.assert_close(log_prob.reshape(recorded.shape), recorded, rtol=1e-5, atol=1e-4)
    # the log-probability of the executed action is another number: the loss reads the policy's
    dist = learner.loss.actor_network.get_dist(flat)
    moved = projected.reshape(-1)
    assert not torch.allclose(dist.log_prob(executed.reshape(-1, 6))[moved],
                              recorded.reshape(-1)[moved])


@pytest.mark.parametrize("method", ["baseline", "no-augmentation", "dfa-onehot", "lagrangian",
                                    "masked"])
def test_ppo_trains_and_evaluates_each_method(tmp_path, method):
    config = TrainConfig.from_preset("ppo-mujoco", method=method, output_dir=str(tmp_path),
                                     **PPO_SMALL)
    run_dir = recipes.train(config)
    (row,) = _rows(run_dir)
    assert int(row["frames"]) == 2048 and int(row["episodes"]) == 2
    assert int(row["updates"]) == 4
    violations = float(row[f"violations/{DITHERING}"])
    if method == "masked":
        assert violations == 0  # the projection enforced every step of training
        assert 0 < float(row["projected"]) < 0.5  # and moved the actions that would dither
    else:
        assert row["projected"] == ""  # no projection in the env
    if method == "baseline":
        assert violations > 0  # the untrained policy dithers; the check above can fail
    for enforcer in (False, True):
        records = evaluate_agent(run_dir, test_seeds=(0,), episodes=1, enforcer=enforcer,
                                 max_steps=50)
        assert len(records) == 1 and records[0].steps == 50 and records[0].algo == "ppo"
        if enforcer:
            assert records[0].violations[DITHERING] == 0


def test_ppo_with_a_distance_potential_trains(tmp_path):
    config = TrainConfig.from_preset("ppo-mujoco", method="no-augmentation",
                                     potential="distance", output_dir=str(tmp_path), **PPO_SMALL)
    env = training.EnvFactory(config, make_constraints(config), seed=0)()
    assert training.potential_shaping(env) is not None
    assert int(_rows(recipes.train(config))[0]["updates"]) == 4


def test_ppo_checkpoints_round_trip_and_resume(tmp_path):
    config = TrainConfig.from_preset("ppo-mujoco", method="dfa-onehot", output_dir=str(tmp_path),
                                     **PPO_SMALL)
    run_dir = recipes.train(config)
    saved = load_checkpoint(run_dir / "checkpoint.pt")
    loc = [v for k, v in saved["model"].items() if k.endswith("obs_loc")]
    scale = [v for k, v in saved["model"].items() if k.endswith("obs_scale")]
    assert loc and not torch.equal(loc[0], torch.zeros_like(loc[0]))  # the fitted statistics
    assert not torch.equal(scale[0], torch.ones_like(scale[0]))
    loaded_config, actor = recipes.load_actor(run_dir)
    assert loaded_config == config
    for key, value in actor.state_dict().items():
        assert torch.equal(value, saved["model"][key]), key
    # resumed to twice the budget: the learner goes on from the checkpoint's state
    longer = config.replace(total_frames=4096)
    recipes.train(longer)
    rows = _rows(run_dir)
    assert [int(r["frames"]) for r in rows] == [2048, 4096]
    assert [int(r["updates"]) for r in rows] == [4, 8]
    resumed = load_checkpoint(run_dir / "checkpoint.pt")
    for key in (k for k in saved["model"] if k.endswith(("obs_loc", "obs_scale"))):
        assert torch.equal(resumed["model"][key], saved["model"][key])  # not refitted
    with pytest.raises(ConfigError, match="Cannot resume"):
        recipes.train(longer.replace(lr=1e-3))


def test_observation_statistics_are_those_of_a_random_rollout():
    env = make_env(GAME, [], num_envs=2, seed=0)
    net = MLPNetwork(17, 3)
    torch.manual_seed(0)
    mean, std = fit_observation_stats(env, [net], frames=512)
    torch.manual_seed(0)
    env2 = make_env(GAME, [], num_envs=2, seed=0)
    obs = env2.rollout(256, break_when_any_done=False)["observation"].reshape(-1, 17).double()
    torch.testing.assert_close(mean, obs.mean(0).float())
    torch.testing.assert_close(net.obs_scale, obs.std(0).clamp_min(1e-2).float())
    x = torch.randn(4, 17)
    torch.testing.assert_close(net(x), net.out(net.activation(net.hidden[1](net.activation(
        net.hidden[0]((x - mean) / net.obs_scale))))))


# ------------------------------------------------------------------------------------------ SAC

@pytest.mark.parametrize("method", ["baseline", "dfa-onehot", "lagrangian", "masked"])
def test_sac_trains_resumes_and_evaluates(tmp_path, method):
    config = TrainConfig.from_preset("sac-mujoco", method=method, output_dir=str(tmp_path),
                                     **SAC_SMALL)
    run_dir = recipes.train(config)
    rows = _rows(run_dir)
    # learning starts at 128 frames, one update per 4 frames after it
    assert [int(r["updates"]) for r in rows] == [32, 96]
    saved = load_checkpoint(run_dir / "checkpoint.pt")
    _, actor = recipes.load_actor(run_dir)
    for key, value in actor.state_dict().items():
        assert torch.equal(value, saved["model"][key]), key
    recipes.train(config.replace(total_frames=768))
    # resumed without the buffer (checkpoint_buffer=False): 128 frames refill it, then 32 updates
    assert int(_rows(run_dir)[-1]["updates"]) == 96 + (768 - 512 - 128) // 4
    records = evaluate_agent(run_dir, test_seeds=(0,), episodes=1, enforcer=True, max_steps=30)
    assert records[0].violations[DITHERING] == 0 and records[0].algo == "sac"


def test_sac_masked_training_executes_no_violation():
    config = TrainConfig.from_preset("sac-mujoco", method="masked", **{**SAC_SMALL, "num_envs": 2})
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, seed=2)()
    learner = SACLearner(config, env, cs)
    learner.explore(0)  # uniform random actions: they dither often
    with torch.no_grad():
        data = env.rollout(200, learner.policy, break_when_any_done=False)
    assert data["action"].shape == (2, 200, 6)
    assert not torch.equal(data["action"][0], data["action"][1])  # one draw per env
    assert data["next", "constraints", "projected"].any() and not data[VIOLATION].any()
    learner.explore(10_000)  # the actor's samples
    assert not bool(learner.start.active)
    with torch.no_grad():
        data = env.rollout(100, learner.policy, break_when_any_done=False)
    assert not data[VIOLATION].any()


# ----------------------------------------------------------------------------------- evaluation

class _Alternating(torch.nn.Module):
    """Joint 0's torque +0.5, -0.5, +0.5, ... by the step count: it dithers at every step."""

    def forward(self, step_count: torch.Tensor) -> torch.Tensor:
        sign = 1.0 - 2.0 * (step_count % 2).float()
        return (0.5 * sign).expand(*step_count.shape[:-1], 6).clone()


def test_evaluation_counts_violations_without_and_interventions_with_the_projection():
    config = TrainConfig.from_preset("ppo-mujoco", **PPO_SMALL)
    actor = TensorDictModule(_Alternating(), ["step_count"], ["action"])
    off, on = (evaluate_agent((config, actor), test_seeds=(0,), episodes=1, enforcer=e,
                              max_steps=60)[0] for e in (False, True))
    # (23){3}|(32){3}: six alternating signs violate, and with the partial reset every six after
    assert off.violations[DITHERING] == 10 and off.interventions == 0
    assert on.violations[DITHERING] == 0 and on.interventions > 0
    assert on.reward != off.reward  # the env executed other actions


# ------------------------------------------------------------------------- differential replay

@pytest.mark.parametrize(("algo", "method"), [("ppo", "baseline"), ("ppo", "masked"),
                                              ("sac", "lagrangian"), ("sac", "masked")])
def test_monitored_states_and_violations_equal_a_replay_of_the_executed_actions(algo, method):
    small = PPO_SMALL if algo == "ppo" else SAC_SMALL
    config = TrainConfig.from_preset(f"{algo}-mujoco", method=method, **small)
    cs = make_constraints(config)
    (c,) = cs
    env = training.EnvFactory(config, cs, seed=5)()
    torch.manual_seed(5)
    learner = (PPOLearner if algo == "ppo" else SACLearner)(config, env, cs)
    # sampled actions, as a collector takes them (SAC's first frames: uniform random ones)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(300, learner.policy, break_when_any_done=False)
    data = data.reshape(-1, 300) if data.ndim == 2 else data.reshape(1, 300)
    key = ("next", "constraints", "executed_action") if method == "masked" else "action"
    executed = data[key].double().numpy()
    violations = 0
    for i in range(data.shape[0]):
        q = c.start
        for t in range(300):
            if t and bool(data["next", "done"][i, t - 1]):
                q = c.start
            assert int(data["constraints", DITHERING, "state"][i, t]) == q, (i, t)
            cell = int(c.alphabet.cell_of(executed[i, t]))  # the partition's numpy reading
            q = c.dfa.step(q, c.alphabet.action_symbols[cell])
            violated = q in c.dfa.accepting
            assert bool(data[VIOLATION][i, t]) == violated, (i, t)
            violations += violated
            if violated:
                q = c.start  # partial reset mode
    assert (violations == 0) if method == "masked" else (violations > 0)


# ------------------------------------------------------------------------------- command line

def test_the_command_line_trains_and_evaluates_a_mujoco_preset(tmp_path, capsys):
    from torchrl_fl.experiments import cli

    out = tmp_path / "runs"
    assert cli.main(["-q", "train", "--preset", "ppo-mujoco", "--method", "masked",
                     "--total-frames", "2048", "--num-envs", "2", "--ppo-epochs", "1",
                     "--num-minibatches", "4", "--log", "none", "--output-dir", str(out)]) == 0
    (run_dir,) = out.iterdir()
    assert run_dir.name == f"{GAME}__ppo-masked__{DITHERING}__s0"
    assert float(_rows(run_dir)[0][f"violations/{DITHERING}"]) == 0
    results = tmp_path / "results.json"
    assert cli.main(["-q", "evaluate", str(run_dir), "--episodes", "1", "--test-seeds", "0",
                     "--max-steps", "20", "-o", str(results)]) == 0
    assert results.exists()
    assert cli.main(["-q", "train", "--preset", "ppo-mujoco", "--constraints", "no-1d-dithering",
                     "--output-dir", str(out)]) != 0  # a discrete preset on Box actions
    assert "halfcheetah-dithering" in capsys.readouterr().err


def test_a_state_conditioned_preset_trains_and_its_projection_never_moves_an_action(tmp_path):
    # Reacher revisit reads the joint angles' quadrants from the observation (a labeler) over
    # one action cell: no action avoids a revisit, so the projection has nothing to choose
    config = TrainConfig.from_preset("ppo-mujoco", game="Reacher-v5", method="masked",
                                     constraints=("reacher-revisit",), output_dir=str(tmp_path),
                                     **{**PPO_SMALL, "total_frames": 1024,
                                        "frames_per_batch": 1024, "log_every_frames": 1024})
    cs = make_constraints(config)
    assert cs[0].is_state_conditioned and cs[0].alphabet.num_actions == 1
    env = training.EnvFactory(config, cs, seed=3)()
    learner = PPOLearner(config, env, cs)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(300, learner.policy, break_when_any_done=False)
    assert not data["next", "constraints", "projected"].any()
    assert torch.equal(data["next", "constraints", "executed_action"], data["action"])
    (row,) = _rows(recipes.train(config.replace(method="dfa-onehot")))
    assert int(row["episodes"]) == 20  # 50-step episodes of 2 envs, reset exactly


def test_the_mujoco_study_is_the_ppo_mujoco_preset_at_1m_frames():
    from pathlib import Path

    from torchrl_fl.experiments.config import PRESETS
    from torchrl_fl.experiments.study import load_study

    study = load_study(Path(__file__).resolve().parents[2] / "studies" / "mujoco.json")
    assert study.games == {GAME: (DITHERING,)} and len(study.train_seeds) == 3
    assert study.methods == ("baseline", "no-augmentation", "lagrangian", "masked")
    preset = TrainConfig.from_preset("ppo-mujoco")
    for name, value in study.overrides.items():  # every setting as the preset has it ...
        expected = PRESETS["ppo-mujoco"].get(name, preset.value(name))
        assert value == expected, name
    assert preset.total_frames == study.overrides["total_frames"] == 1_000_000  # ... at 1M frames


def test_a_tiny_mujoco_sweep_reports_how_often_the_projection_moved_actions(tmp_path):
    from torchrl_fl.experiments.study import Study
    from torchrl_fl.experiments.sweep import run_sweep

    study = Study.from_dict({
        "name": "tiny-mujoco", "preset": "ppo-mujoco", "games": {GAME: [DITHERING]},
        "methods": ["baseline", "masked"], "train_seeds": [0], "test_seeds": [0],
        "episodes": 1, "max_steps": 50, "claims": [], "overrides": dict(PPO_SMALL),
        "runs_dir": str(tmp_path / "runs"), "results_dir": str(tmp_path / "results"),
        "docs_dir": str(tmp_path)})
    summary = run_sweep(study, jobs=1)
    assert summary.failed == [] and len(summary.finished) == 2
    masked = next(r for r in study.runs() if r.cell.method == "masked")
    (row,) = _rows(masked.run_dir)
    moved = float(row["projected"])
    assert 0 < moved < 0.5  # the untrained policy's dithering actions were moved
    report = (tmp_path / "results" / "report.rst").read_text()
    section = report[report.index("The projection in training"):]
    # the masked cell's row (one agent of one: its only interval is the whole run and its end)
    # and no row for the baseline, whose env does not project
    assert f"     - masked\n     - 1 of 1\n     - {moved:.4f} (n=1)\n     - {moved:.4f} (n=1)" \
        in section
    assert "- baseline" not in section.split(".. figure::")[0]
