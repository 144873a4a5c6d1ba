"""TorchRL's loggers chosen by ``log``: CSV by default, TensorBoard read back, W&B and MLflow.

TensorBoard's event files are read with TensorBoard's own ``EventAccumulator``
and compared with ``metrics.csv``. W&B and MLflow are tested for real where their
package is installed; where it is not, the refusal must name the package before
any run folder is made.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math

import pytest

from torchrl_fl.experiments import training
from torchrl_fl.experiments.cli import main
from torchrl_fl.experiments.config import LOGGER_PACKAGES, ConfigError, TrainConfig, check_logger
from torchrl_fl.experiments.recipes import train

TINY = dict(total_frames=128, init_random_frames=32, num_envs=4, frames_per_batch=32,
            log_every_frames=64, constraints=("no-1d-dithering", "lr=.* l r"))


def _rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_csv_is_the_default_logger(tmp_path):
    assert TrainConfig().output.log == "csv"
    run_dir = train(TrainConfig(output_dir=str(tmp_path), **TINY), progress=False)
    scalars = run_dir / "logs" / "scalars" / "train"
    rows = _rows(run_dir)
    for column in ("episode_reward", "violations/lr"):
        with open(scalars / f"{column}.csv", newline="") as f:
            logged = [(int(step), float(value)) for step, value in csv.reader(f)]
        assert logged == [(int(r["frames"]), float(r[column])) for r in rows]


def test_tensorboard_writes_the_metrics_rows_as_event_files(tmp_path):
    pytest.importorskip("tensorboard")  # the [tensorboard] extra
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = train(TrainConfig(output_dir=str(tmp_path), log="tensorboard", **TINY),
                    progress=False)
    events = EventAccumulator(str(run_dir / "logs"))
    events.Reload()
    rows = _rows(run_dir)
    assert len(rows) == 2
    for column in ("episode_reward", "violations/lr", "violations/no-1d-dithering", "epsilon"):
        scalars = events.Scalars(f"train/{column}")
        assert [s.step for s in scalars] == [int(r["frames"]) for r in rows]
        assert all(math.isclose(s.value, float(r[column]), rel_tol=1e-6, abs_tol=1e-9)
                   for s, r in zip(scalars, rows, strict=True))


def test_hparams_are_scalars_and_strings():
    hparams = training.logged_hparams(TrainConfig(game="CartPole-v1", actions="l,r",
                                                  constraints=("lr=.* l r",)))
    assert hparams["actions"] == "l,r" and hparams["constraints"] == "lr=.* l r"
    assert hparams["run_name"] == "None"
    assert all(isinstance(v, (int, float, str, bool)) for v in hparams.values())


@pytest.mark.parametrize("log", sorted(LOGGER_PACKAGES))
def test_a_logger_whose_package_is_missing_is_refused_naming_it(tmp_path, log, capsys):
    package = LOGGER_PACKAGES[log][0]
    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed: test_installed_loggers_write_their_files tests it")
    with pytest.raises(ConfigError) as err:
        check_logger(log)
    assert package in str(err.value) and "\n" not in str(err.value)
    out = tmp_path / "runs"
    with pytest.raises(ConfigError, match=f"needs the {package} package"):
        train(TrainConfig(output_dir=str(out), log=log, **TINY))
    assert not out.exists()  # refused before the run folder was made
    rc = main(["train", "--log", log, "--output-dir", str(out), "--total-frames", "64"])
    err_text = capsys.readouterr().err
    assert rc == 2 and err_text.count("\n") == 1 and f"--log {log} needs the {package}" in err_text
    assert not out.exists()


def test_installed_loggers_write_their_files(tmp_path, monkeypatch):
    installed = [log for log in ("mlflow", "wandb")
                 if importlib.util.find_spec(LOGGER_PACKAGES[log][0]) is not None]
    if not installed:
        pytest.skip("neither mlflow nor wandb is installed: the refusals are tested instead")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    for log in installed:
        run_dir = train(TrainConfig(output_dir=str(tmp_path / log), log=log, **TINY),
                        progress=False)
        assert json.loads((run_dir / "config.json").read_text())["log"] == log
        steps = [int(r["frames"]) for r in _rows(run_dir)]
        if log == "mlflow":  # read back through mlflow's own client from the file store
            import mlflow

            client = mlflow.tracking.MlflowClient((run_dir / "logs" / "mlruns").resolve().as_uri())
            experiment = client.get_experiment_by_name(run_dir.name)
            (run,) = client.search_runs([experiment.experiment_id])
            history = client.get_metric_history(run.info.run_id, "train/episode_reward")
            assert sorted(m.step for m in history) == steps
        else:  # offline: the run's files under logs/wandb
            assert any((run_dir / "logs").rglob("*.wandb")), log
