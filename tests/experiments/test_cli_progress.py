"""What the commands show while they work: bars over the frames that will run, notes, tables."""

from __future__ import annotations

import json

import pytest

from torchrl_fl.experiments import cli, training
from torchrl_fl.experiments.cli.progress import TrainingProgress
from torchrl_fl.experiments.config import TrainConfig

pytestmark = pytest.mark.usefixtures("restore_cli_state")

TINY = ["--num-envs", "1", "--frames-per-batch", "16", "--init-random-frames", "16",
        "--batch-size", "16", "--log", "none"]


def run_main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_bars_count_the_frames_that_will_run(tmp_path):
    config = TrainConfig(total_frames=1, frames_per_batch=16, num_envs=1,
                         output_dir=str(tmp_path))
    assert training.planned_frames(config) == 16
    bar = training.progress_bar(config, 0)
    try:
        assert bar.total == 16
    finally:
        bar.close()
    progress = TrainingProgress([config, config.replace(seed=1)])
    try:
        assert progress.bar.total == 32 and progress.totals == [16, 16]
    finally:
        progress.bar.close()
    assert training.rounding_note(config.replace(total_frames=32)) is None


def test_train_rounds_up_with_one_note_and_a_bar_to_the_frames_it_trains(capsys, tmp_path):
    rc, out, err = run_main(capsys, "train", "--total-frames", 1, "--output-dir", tmp_path,
                            *TINY)
    assert rc == 0, err
    notes = [line for line in err.splitlines() if "is not a multiple of" in line]
    assert len(notes) == 1, err
    assert notes[0].endswith("--total-frames 1 is not a multiple of --frames-per-batch 16: "
                             "the run trains 16 frames (whole batches).")
    updates = err.replace("\r", "\n").splitlines()
    bars = [u for u in updates if u.startswith("baseline s0:")]
    assert bars and "16/16" in bars[-1] and not [b for b in bars if "/1 " in b], bars
    (run_dir,) = tmp_path.iterdir()
    rows = (run_dir / "metrics.csv").read_text().splitlines()
    assert rows[-1].split(",")[0] == "16"


def test_run_says_the_rounding_once_for_all_its_runs(capsys, tmp_path):
    rc, out, err = run_main(capsys, "run", "--frames", 1, "--seeds", 0, 1, "--methods",
                            "baseline", "--episodes", 1, "--test-seeds", 0, "--max-steps", 5,
                            "--jobs", 1, "--output-dir", tmp_path, "--set", "num_envs=1",
                            "--set", "frames_per_batch=16", "--set", "init_random_frames=16",
                            "--set", "batch_size=16", "--set", "log='none'")
    assert rc == 0, err
    notes = [line for line in err.replace("\r", "\n").splitlines() if "multiple of" in line]
    assert notes == ["torchrl-fl: note: --frames 1 is not a multiple of --set "
                     "frames_per_batch=16: the run trains 16 frames (whole batches)."]
    results = json.loads((tmp_path / "results.json").read_text())
    assert {r["config"]["total_frames"] for r in results["runs"]} == {1}  # as asked, trained 16


def test_evaluate_shows_a_bar_not_log_lines(capsys, tmp_path):
    assert run_main(capsys, "-q", "train", "--total-frames", 16, "--output-dir", tmp_path,
                    *TINY, "--no-progress")[0] == 0
    (run_dir,) = tmp_path.iterdir()
    rc, out, err = run_main(capsys, "evaluate", run_dir, "--test-seeds", 0, 1, "--episodes", 1,
                            "--max-steps", 5, "-o", tmp_path / "res" / "results.json")
    assert rc == 0, err
    updates = err.replace("\r", "\n").splitlines()
    bars = [u for u in updates if u.startswith("evaluating 1 agents:")]
    assert bars and "4/4" in bars[-1]  # 2 enforcer settings x 2 test seeds x 1 episode
    assert not [u for u in updates if " INFO " in u], err
    assert len(json.loads((tmp_path / "res" / "results.json").read_text())["episodes"]) == 4
