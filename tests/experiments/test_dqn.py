from __future__ import annotations

import csv
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.checkpoint import load_checkpoint
from torchrl_fl.experiments.config import METHODS, ConfigError, TrainConfig
from torchrl_fl.experiments.dqn import _loss, epsilon_at, train
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.experiments.files import atomic_save
from torchrl_fl.experiments.recipes import load_actor


def tiny(tmp_path, **changes) -> TrainConfig:
    base = dict(total_frames=384, init_random_frames=64, batch_size=16, buffer_size=1_000,
                num_envs=4, frames_per_batch=32, train_every=2, target_update_frames=64,
                eps_frames=200, log_every_frames=64, checkpoint_every_frames=128,
                output_dir=str(tmp_path))
    return TrainConfig.from_preset("minatar", **{**base, **changes})


def rows(run_dir):
    with (run_dir / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def floats(rows_, column):
    return [float(r[column]) for r in rows_ if r[column] != ""]


@pytest.mark.parametrize("method", METHODS)
def test_train_each_method(tmp_path, method):
    config = tiny(tmp_path, method=method)
    run_dir = train(config)
    assert {"config.json", "checkpoint.pt", "final.pt", "metrics.csv"} <= {
        p.name for p in run_dir.iterdir()}
    assert (run_dir / "logs" / "scalars").is_dir()  # TorchRL's CSVLogger
    table = rows(run_dir)
    assert [int(r["frames"]) for r in table] == list(range(64, 385, 64))
    for column in ("fps", "episode_reward", "episode_length", "loss", "q_value", "epsilon",
                   "violations/no-1d-dithering"):
        values = floats(table, column)
        assert values, column
        assert all(math.isfinite(v) for v in values), (column, values)
    assert int(table[-1]["updates"]) == (384 - 64) // 2
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    assert (ckpt["frames"], ckpt["updates"]) == (384, (384 - 64) // 2)
    assert ckpt["config"] == config.to_dict()

    loaded_config, actor = load_actor(run_dir)
    assert loaded_config == config
    final = torch.load(run_dir / "final.pt", weights_only=True)["model"]
    for k, v in actor.state_dict().items():
        torch.testing.assert_close(v, final[k])
    cs = make_constraints(loaded_config)
    env = make_env(config.game, cs, method=method, shaping=False)
    out = actor(env.reset())
    assert out["action"].shape == () and out["action_value"].shape == (3,)


def test_enforced_training_never_violates(tmp_path):
    config = tiny(tmp_path, method="dfa-onehot", enforce_train=True)
    table = rows(train(config))
    violations = floats(table, "violations/no-1d-dithering")
    assert violations and all(v == 0.0 for v in violations)
    # without enforcement the random policy does violate
    table = rows(train(config.replace(enforce_train=False, run_name="free")))
    assert sum(floats(table, "violations/no-1d-dithering")) > 0


def test_resume_continues_from_the_checkpoint(tmp_path):
    config = tiny(tmp_path, total_frames=512)

    def crash(row):
        if row["frames"] >= 320:  # after the checkpoint at frame 256, before the next one
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config, callback=crash)
    run_dir = tmp_path / config.name
    saved = load_checkpoint(run_dir / "checkpoint.pt")
    assert saved["frames"] == 256 and not (run_dir / "final.pt").exists()
    assert int(rows(run_dir)[-1]["frames"]) == 320

    # resuming with the checkpoint's own frame count restores exactly the saved weights
    train(config.replace(total_frames=256))
    final = torch.load(run_dir / "final.pt", weights_only=True)
    assert final["frames"] == 256
    for k, v in saved["model"].items():
        torch.testing.assert_close(final["model"][k], v)
    fresh = make_agent(config, make_env(config.game, make_constraints(config))).q_actor
    assert any(not torch.equal(v, saved["model"][k]) for k, v in fresh.state_dict().items())

    # then it continues to the end, from frame 256, not from scratch
    seen = []
    train(config, callback=lambda row: seen.append(int(row["frames"])))
    assert seen == [320, 384, 448, 512]
    end = load_checkpoint(run_dir / "checkpoint.pt")
    assert end["frames"] == 512
    # the update counter carried over; the empty buffer refilled 64 frames before learning on
    assert end["updates"] == (256 - 64) // 2 + (512 - 256 - 64) // 2
    steps = {int(s["step"]) for s in end["learner"]["optimizer"]["state"].values()}
    assert steps == {end["updates"]}  # Adam's state too
    assert [int(r["frames"]) for r in rows(run_dir)] == list(range(64, 513, 64))
    # a finished run is not trained again
    assert train(config, callback=lambda row: pytest.fail("retrained")) == run_dir


def test_resume_with_the_saved_replay_buffer_learns_on_at_once(tmp_path):
    config = tiny(tmp_path, total_frames=512, checkpoint_buffer=True)

    def crash(row):
        if row["frames"] >= 320:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config, callback=crash)
    run_dir = tmp_path / config.name
    saved = load_checkpoint(run_dir / "checkpoint.pt")
    buffer = saved["learner"]["buffer"]
    assert saved["frames"] == 256 and buffer["_storage"]["_len"] == 256  # < buffer_size
    train(config)
    end = load_checkpoint(run_dir / "checkpoint.pt")
    # no 64-frame refill after the resume: one update per 2 frames from frame 64 to 512
    assert end["updates"] == (512 - 64) // 2
    assert end["learner"]["buffer"]["_storage"]["_len"] == 512
    stored = end["learner"]["buffer"]["_storage"]["_storage"]
    for key, value in buffer["_storage"]["_storage"].items():  # the first 256 kept their place
        torch.testing.assert_close(stored[key][:256], value[:256])
    # the option may be switched when resuming; the checkpoint then holds no buffer
    off = tiny(tmp_path / "off", total_frames=256)
    train(off)
    assert "buffer" not in load_checkpoint(tmp_path / "off" / off.name / "checkpoint.pt")["learner"]


def test_graceful_stop_and_config_checks(tmp_path):
    config = tiny(tmp_path)
    run_dir = train(config, callback=lambda row: row["frames"] >= 128)
    assert load_checkpoint(run_dir / "checkpoint.pt")["frames"] == 128
    assert not (run_dir / "final.pt").exists()
    with pytest.raises(ConfigError, match="lr"):
        train(config.replace(lr=1e-2))
    # resume=False starts over
    seen = []
    train(config.replace(total_frames=128), resume=False,
          callback=lambda row: seen.append(int(row["frames"])))
    assert seen == [64, 128]


def test_masked_targets_only_when_enforcing():
    """The DQN target maximizes over allowed next actions exactly when enforce_train is on."""
    gamma = 0.5
    for enforce in (False, True):
        config = TrainConfig(method="dfa-onehot", enforce_train=enforce, gamma=gamma,
                             loss="l2")
        cs = make_constraints(config)
        env = make_env(config.game, cs, method=config.method)
        agent = make_agent(config, env, cs)
        head = agent.q_actor.module[0].module[1].module.head  # Q = bias: n 1, l 2, r 10
        with torch.no_grad():
            for p in head.parameters():
                p.zero_()
            head[-1].bias.copy_(torch.tensor([1.0, 2.0, 10.0]))
        loss, _ = _loss(config, agent.value_network, env.full_action_spec_unbatched["action"])
        c = cs[0]
        allowed = c.allowed_table()
        blocked = int(torch.nonzero(~allowed[:, 2])[0])  # a DFA state where r is not allowed
        assert bool(allowed[blocked, 1])
        obs = torch.zeros(2, 10, 10, 4, dtype=torch.bool)
        td = TensorDict({
            "observation": obs, "action": torch.tensor([0, 0]),
            ("constraints", c.name, "state"): torch.tensor([0, 0]),
            "next": {"observation": obs, "reward": torch.zeros(2, 1),
                     "done": torch.zeros(2, 1, dtype=torch.bool),
                     "terminated": torch.zeros(2, 1, dtype=torch.bool),
                     ("constraints", c.name, "state"): torch.tensor([0, blocked])},
        }, [2])
        loss(td)
        best_next = torch.tensor([10.0, 2.0 if enforce else 10.0])
        expected = (1.0 - gamma * best_next) ** 2  # prediction Q(n) = 1
        torch.testing.assert_close(td["td_error"].view(-1), expected)


def test_epsilon_schedule():
    config = TrainConfig(init_random_frames=100, eps_frames=1000, eps_start=1.0, eps_end=0.1)
    assert epsilon_at(config, 0) == epsilon_at(config, 99) == 1.0
    assert epsilon_at(config, 100) == 1.0
    assert epsilon_at(config, 600) == pytest.approx(0.55)
    assert epsilon_at(config, 1100) == epsilon_at(config, 10**7) == pytest.approx(0.1)


def test_atomic_save_keeps_the_old_file_on_error(tmp_path):
    path = tmp_path / "c.pt"
    atomic_save({"frames": 1}, path)

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        atomic_save({"frames": 2, "bad": Unpicklable()}, path)
    assert load_checkpoint(path)["frames"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temporary file left


def test_worker_processes_follow_the_trained_policy(tmp_path):
    """With collector processes, weights *and* epsilon reach the workers."""
    from torchrl_fl.experiments.training import EnvFactory, make_collector

    config = tiny(tmp_path, num_workers=1, frames_per_batch=32)
    cs = make_constraints(config)
    factory = EnvFactory(config, cs, seed=0)
    env = factory()
    agent = make_agent(config, env, cs)
    collector = make_collector(config, factory, env, agent.policy)
    try:
        batches = iter(collector)
        first = next(batches)  # epsilon 1
        assert (first["action"] != first["action_value"].argmax(-1)).any()
        agent.policy[-1].eps.fill_(0.0)
        head = agent.q_actor.module[0].module.head
        with torch.no_grad():
            head[-1].bias.add_(torch.tensor([0.0, 0.0, 100.0]))  # "r" is always best
        collector.update_policy_weights_()
        next(batches)  # one batch may still be in flight
        data = next(batches)
        assert (data["action"] == 2).all()
    finally:
        collector.shutdown()


def test_progress_bar_and_tensorboard(tmp_path, capsys):
    pytest.importorskip("tqdm")
    config = tiny(tmp_path, total_frames=128)
    train(config, progress=True)
    err = capsys.readouterr().err
    assert "128/128" in err and "fps=" in err and "reward=" in err and "violations=" in err
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="tensorboard"):
            train(config.replace(log="tensorboard", run_name="tb"))
    else:
        run_dir = train(config.replace(log="tensorboard", run_name="tb"))
        assert any((run_dir / "logs").rglob("events.out.tfevents*"))


def test_train_paper_atari_tiny(tmp_path):
    config = TrainConfig.from_preset(
        "paper-atari", method="dfa-onehot", total_frames=96, init_random_frames=32,
        batch_size=8, buffer_size=200, frames_per_batch=16, log_every_frames=32,
        checkpoint_every_frames=64, noop_max=2, output_dir=str(tmp_path), log="none")
    run_dir = train(config)
    table = rows(run_dir)
    assert [int(r["frames"]) for r in table] == [32, 64, 96]
    assert all(math.isfinite(v) for v in floats(table, "loss"))
    assert int(table[-1]["updates"]) == (96 - 32) // 4
    _, actor = load_actor(run_dir)
    env = make_env(config.game, make_constraints(config), method=config.method, noop_max=0)
    assert actor(env.reset())["action_value"].shape == (4,)


@pytest.mark.parametrize("changes,match", [
    ({"device": "cuda:99"}, "device='cuda:99' is not available"),
    ({"game": "Breakout-v4"}, "'Breakout-v4' has observations of shape"),
])
def test_train_refuses_before_writing_anything(tmp_path, changes, match):
    config = tiny(tmp_path / "runs", **changes)
    with pytest.raises(ConfigError, match=match):
        train(config)
    assert not (tmp_path / "runs").exists()


def test_a_run_too_short_to_learn_says_so(tmp_path, caplog):
    config = tiny(tmp_path, total_frames=64, log="none")  # learning starts at 64 transitions
    with caplog.at_level("WARNING", logger="torchrl_fl.experiments.dqn"):
        run_dir = train(config)
    assert torch.load(run_dir / "final.pt", weights_only=True)["updates"] == 0
    assert any("total_frames=64 <= 64" in r.getMessage() and "no gradient update" in
               r.getMessage() for r in caplog.records)


def test_load_actor_refuses_a_device_that_is_not_here(tmp_path):
    with pytest.raises(ConfigError, match="device='meta' cannot run agents"):
        load_actor(tmp_path, device="meta")


def _recorded_potentials(monkeypatch) -> list:
    """The PotentialShaping transform of each training env the recipe builds, in order."""
    from torchrl_fl.experiments import training
    from torchrl_fl.transforms import PotentialShaping

    built, make = [], training.EnvFactory.__call__

    def recording(self, worker=0):
        env = make(self, worker)
        built.extend(t for t in env.transform if isinstance(t, PotentialShaping))
        return env

    monkeypatch.setattr(training.EnvFactory, "__call__", recording)
    return built


def test_a_learned_potential_is_checkpointed_and_resumed(tmp_path, monkeypatch):
    potentials = _recorded_potentials(monkeypatch)
    config = tiny(tmp_path, potential="learned", log="none")
    run_dir = train(config, callback=lambda row: row["frames"] >= 128)
    saved = load_checkpoint(run_dir / "checkpoint.pt")
    assert saved["frames"] == 128 and not (run_dir / "final.pt").exists()
    trained = potentials[0]._table.clone()
    assert (trained > 0).any()  # it learned: h(q) > 0 where a violation was seen
    torch.testing.assert_close(saved["potential"]["_table"], trained)

    # resuming at the checkpoint's own frame count: the env's potential is the saved one
    train(config.replace(total_frames=128))
    assert len(potentials) == 2
    torch.testing.assert_close(potentials[1]._table, trained)

    # an older checkpoint, written before potentials were saved, still resumes (from zeros)
    del saved["potential"]
    atomic_save(saved, run_dir / "checkpoint.pt")
    (run_dir / "final.pt").unlink()
    train(config.replace(total_frames=128))
    assert not potentials[2]._table.any()

    # a run without a potential stores None
    plain = tiny(tmp_path / "plain", total_frames=64, log="none")
    assert load_checkpoint(train(plain) / "checkpoint.pt")["potential"] is None


def test_a_learned_potential_refuses_worker_processes(tmp_path):
    config = tiny(tmp_path / "runs", potential="learned", num_workers=2, num_envs=2)
    with pytest.raises(ConfigError, match="potential='learned' with num_workers=2"):
        train(config)
    assert not (tmp_path / "runs").exists()
