"""Messages name a setting as its user gave it: the flag from the CLI, the argument from Python."""

from __future__ import annotations

import json
import sys

import pytest

from torchrl_fl.experiments import cli, training
from torchrl_fl.experiments.cli.run import run_spelling
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.evaluation import evaluate_runs
from torchrl_fl.experiments.flags import flag_spelling, setting, spelled_as_flags
from torchrl_fl.experiments.study import StudyError

pytestmark = pytest.mark.usefixtures("restore_cli_state")

TINY = ["--num-envs", "1", "--frames-per-batch", "16", "--init-random-frames", "16",
        "--batch-size", "16", "--log", "none", "--no-progress"]


def run_main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_run_frames_is_named_by_its_flag(capsys, tmp_path):
    rc, out, err = run_main(capsys, "run", "--frames", "-5", "--output-dir", tmp_path)
    assert rc == 2 and out == ""
    assert err == "torchrl-fl: error: --frames -5 must be an int >= 1.\n"
    with pytest.raises(ConfigError, match=r"^total_frames=-5 must be an int >= 1\.$"):
        TrainConfig(total_frames=-5)


def test_a_resume_conflict_names_no_resume(capsys, tmp_path):
    argv = ["-q", "train", "--total-frames", "32", "--output-dir", tmp_path, *TINY]
    assert run_main(capsys, *argv, "--checkpoint-every-frames", "16")[0] == 0
    rc, out, err = run_main(capsys, *argv, "--lr", "0.01")
    assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
    assert "(lr: checkpoint 0.001 vs 0.01); pass --no-resume to start over" in err
    assert "resume=False" not in err
    (run_dir,) = tmp_path.iterdir()
    saved = json.loads((run_dir / "config.json").read_text())
    with pytest.raises(ConfigError, match="pass resume=False to start over"):
        training.check_resumable(saved, TrainConfig.from_dict({**saved, "lr": 0.01}))


def test_run_names_resume_as_another_output_dir():
    with spelled_as_flags(run_spelling()):
        assert setting("resume", False) == "another --output-dir"
        assert setting("total_frames", 7) == "--frames 7"
        assert setting("seed", 3) == "--seeds 3"
        assert setting("lr", 0.5) == "--set lr=0.5"
        assert setting("jobs", 0) == "--jobs 0"
        assert setting("not_a_setting", 1) == "not_a_setting=1"


def test_ray_collector_without_ray_names_collector_not_backend(capsys, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails, as where it is missing
    rc, out, err = run_main(capsys, "-q", "train", "--collector", "ray", "--num-workers", "1",
                            "--total-frames", "32", "--output-dir", tmp_path, *TINY)
    assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
    assert err.startswith("torchrl-fl: error: The Ray collector needs the optional 'ray' package")
    assert err.rstrip().endswith("or use --collector local.") and "backend" not in err
    assert list(tmp_path.iterdir()) == []  # refused before the run folder is written
    from torchrl_fl.experiments.ray_sweep import require_ray

    with pytest.raises(StudyError, match=r"or use collector='local'\.$"):
        require_ray("collector")
    with pytest.raises(StudyError, match=r"or use backend='local'\.$"):
        require_ray()


def test_a_folder_without_a_model_names_the_command(capsys, tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(TrainConfig().to_dict()))
    rc, out, err = run_main(capsys, "evaluate", folder, "-o", tmp_path / "r.json")
    assert rc == 2 and out == ""
    assert err == (f"torchrl-fl: error: {folder} has no final.pt or checkpoint.pt: expected a "
                   "run folder written by 'torchrl-fl train'.\n")
    with pytest.raises(ValueError, match=r"written by torchrl_fl\.experiments\.recipes\.train\.$"):
        evaluate_runs([folder])


def test_flag_spelling_follows_the_options():
    spell = flag_spelling(cli.TrainArgs)
    assert spell("resume", False) == "--no-resume" and spell("resume", True) == "--resume"
    assert spell("total_frames", 1) == "--total-frames 1"
    assert spell("constraints", ("a", "b")) == "--constraints a b"
    assert spell("double_dqn", False) == "--no-double-dqn"
    assert spell("nothing", 1) is None
    assert flag_spelling(cli.EvaluateArgs)("output", "x.json") == "--output x.json"
    assert setting("resume", False) == "resume=False"  # outside the CLI: Python's names


def test_the_no_update_warning_names_the_flag(capsys, tmp_path):
    rc, out, err = run_main(capsys, "train", "--total-frames", "16", "--output-dir", tmp_path,
                            *TINY)
    assert rc == 0, err
    warned = [line for line in err.splitlines() if "no gradient update" in line]
    assert len(warned) == 1 and "WARNING" in warned[0], err
    assert " --total-frames 16 <= 16 (the buffer size" in warned[0]
