"""TorchRL's loggers chosen by ``log``: CSV by default, TensorBoard read back, W&B and MLflow.

Each optional logger is tested for real where its package is installed
(TensorBoard's event files read with its own ``EventAccumulator``, MLflow's
file store with its client, W&B's offline run) and compared with
``metrics.csv``; where it is not, the refusal must name the package before any
run folder is made.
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


def test_hparams_are_scalars_and_strings():
    hparams = training.logged_hparams(TrainConfig(game="CartPole-v1", actions="l,r",
                                                  constraints=("lr=.* l r",)))
    assert hparams["actions"] == "l,r" and hparams["constraints"] == "lr=.* l r"
    assert hparams["run_name"] == "None"
    assert all(isinstance(v, (int, float, str, bool)) for v in hparams.values())


def _tensorboard_holds_the_metrics_rows(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "logs"))
    events.Reload()
    rows = _rows(run_dir)
    assert len(rows) == 2
    for column in ("episode_reward", "violations/lr", "violations/no-1d-dithering", "epsilon"):
        scalars = events.Scalars(f"train/{column}")
        assert [s.step for s in scalars] == [int(r["frames"]) for r in rows]
        assert all(math.isclose(s.value, float(r[column]), rel_tol=1e-6, abs_tol=1e-9)
                   for s, r in zip(scalars, rows, strict=True))


def _mlflow_holds_the_metrics_rows(run_dir):
    import mlflow

    client = mlflow.tracking.MlflowClient((run_dir / "logs" / "mlruns").resolve().as_uri())
    experiment = client.get_experiment_by_name(run_dir.name)
    (run,) = client.search_runs([experiment.experiment_id])
    history = client.get_metric_history(run.info.run_id, "train/episode_reward")
    assert sorted(m.step for m in history) == [int(r["frames"]) for r in _rows(run_dir)]


def _wandb_wrote_its_offline_run(run_dir):
    assert any((run_dir / "logs").rglob("*.wandb")), run_dir


_WRITTEN = {"tensorboard": _tensorboard_holds_the_metrics_rows,
            "mlflow": _mlflow_holds_the_metrics_rows, "wandb": _wandb_wrote_its_offline_run}


@pytest.mark.parametrize("log", sorted(LOGGER_PACKAGES))
def test_each_optional_logger_writes_its_files_or_is_refused_naming_its_package(
        tmp_path, log, capsys, monkeypatch):
    """Installed (tensorboard is, with the [tensorboard] extra): the logger's own files hold the
    metrics rows, read back with its own reader. Not installed: refused before any folder."""
    package = LOGGER_PACKAGES[log][0]
    out = tmp_path / "runs"
    if importlib.util.find_spec(package) is not None:
        monkeypatch.setenv("WANDB_MODE", "offline")
        monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
        check_logger(log)  # no error
        run_dir = train(TrainConfig(output_dir=str(out), log=log, **TINY), progress=False)
        assert json.loads((run_dir / "config.json").read_text())["log"] == log
        _WRITTEN[log](run_dir)
        return
    with pytest.raises(ConfigError) as err:
        check_logger(log)
    assert package in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match=f"needs the {package} package"):
        train(TrainConfig(output_dir=str(out), log=log, **TINY))
    assert not out.exists()  # refused before the run folder was made
    rc = main(["train", "--log", log, "--output-dir", str(out), "--total-frames", "64"])
    err_text = capsys.readouterr().err
    assert rc == 2 and err_text.count("\n") == 1 and f"--log {log} needs the {package}" in err_text
    assert not out.exists()
