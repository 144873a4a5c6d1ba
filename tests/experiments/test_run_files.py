"""What the run folders and the study's records hold is checked before it is trusted.

A truncated or corrupt checkpoint, final model, learning curve, agent file,
timing file or sittings file is reported in one line that names the file and
what to do, never as a traceback, and is never written over. Temporary files
of killed writers are removed, those of live ones are not.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_fl.experiments import cli, dqn, sweep
from torchrl_fl.experiments.checkpoint import CheckpointError, load_checkpoint
from torchrl_fl.experiments.files import atomic_save, atomic_write_bytes, remove_stale_temp_files
from torchrl_fl.experiments.results import EpisodeRecord, aggregate, format_table
from torchrl_fl.experiments.study import Study, StudyError, load_study
from torchrl_fl.experiments.sweep import RunStatus, run_sweep

TINY = {"total_frames": 64, "init_random_frames": 32, "batch_size": 8, "num_envs": 1,
        "frames_per_batch": 8, "log": "none", "log_every_frames": 16,
        "checkpoint_every_frames": 16, "lr": 1e-3}

pytestmark = pytest.mark.usefixtures("restore_cli_state")


def study_dict(base: Path, **changes) -> dict:
    d = {"name": "one", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"]},
         "methods": ["baseline"], "train_seeds": [0], "test_seeds": [0], "episodes": 1,
         "max_steps": 25, "overrides": dict(TINY), "runs_dir": str(base / "runs"),
         "results_dir": str(base / "results"), "docs_dir": str(base)}
    d.update(changes)
    return d


@pytest.fixture(scope="module")
def swept(tmp_path_factory) -> Path:
    """A one-run study, swept once (trained, evaluated, aggregated)."""
    base = tmp_path_factory.mktemp("swept")
    summary = run_sweep(Study.from_dict(study_dict(base)), jobs=1)
    assert summary.failed == [] and len(summary.finished) == 1
    return base


@pytest.fixture
def copy(swept, tmp_path):
    """(study, its one run) in a fresh copy of the swept study."""
    shutil.copytree(swept, tmp_path, dirs_exist_ok=True)
    (tmp_path / "study.json").write_text(json.dumps(study_dict(tmp_path)))
    study = load_study(tmp_path / "study.json")
    return study, study.runs()[0]


def snapshot(*folders: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for f in folders for p in sorted(f.rglob("*")) if p.is_file()}


def one_error_line(capsys, argv, code=2) -> str:
    assert cli.main(argv) == code
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert "Traceback" not in captured.out + captured.err
    assert len(err) == 1, captured.err
    assert err[0].startswith("torchrl-fl: error: ")
    return err[0]


# --------------------------------------------------------------------------- checkpoints


def damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "garbage":
        path.write_bytes(b"\x80\x04not a checkpoint at all" * 10)
    elif how == "no-config":
        state = torch.load(path, weights_only=True)
        del state["config"]
        torch.save(state, path)
    elif how == "folder":
        path.unlink()
        path.mkdir()


@pytest.mark.parametrize("name", ["checkpoint.pt", "final.pt"])
@pytest.mark.parametrize("how", ["truncated", "empty", "garbage", "no-config", "folder"])
def test_damaged_checkpoint_is_a_checkpoint_error(copy, name, how):
    _, run = copy
    path = run.run_dir / name
    damage(path, how)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert repr(str(path)) in message and "delete it" in message
    assert "\n" not in message
    assert isinstance(info.value, ValueError)  # the CLI's one line and exit 2


def train_flags(run) -> list[str]:
    return [f"--{k.replace('_', '-')}={v}" for k, v in run.config.to_dict().items()
            if k in TINY or k in ("output_dir", "game", "method", "seed")]


def test_train_refuses_a_damaged_final_model_then_rebuilds_it_once_deleted(copy, capsys):
    _, run = copy
    final, ckpt = run.run_dir / "final.pt", run.run_dir / "checkpoint.pt"
    damage(final, "truncated")
    before = snapshot(run.run_dir)
    with pytest.raises(CheckpointError, match="final.pt"):
        dqn.train(run.config)  # not "already trained"
    assert snapshot(run.run_dir) == before  # nothing replaced
    line = one_error_line(capsys, ["-q", "train", "--no-progress", *train_flags(run)])
    assert repr(str(final)) in line and "delete it" in line
    line = one_error_line(capsys, ["-q", "evaluate", str(run.run_dir), "--episodes", "1",
                                   "--test-seeds", "0", "-o", str(run.run_dir.parent / "r.json")])
    assert repr(str(final)) in line
    assert snapshot(run.run_dir) == before
    final.unlink()  # what the message says to do
    dqn.train(run.config)
    assert load_checkpoint(final)["frames"] == 64
    assert ckpt.read_bytes() == before[ckpt]  # rebuilt from the checkpoint, not retrained


def test_train_refuses_a_damaged_checkpoint(copy, capsys):
    _, run = copy
    damage(run.run_dir / "checkpoint.pt", "garbage")
    before = snapshot(run.run_dir)
    with pytest.raises(CheckpointError, match="checkpoint.pt.*delete it"):
        dqn.train(run.config)
    line = one_error_line(capsys, ["-q", "train", "--no-progress", *train_flags(run)])
    assert repr(str(run.run_dir / "checkpoint.pt")) in line  # and no torch warning line
    assert snapshot(run.run_dir) == before


# --------------------------------------------------------------------------- temp files


def _write_forever(path: str, ready: str) -> None:
    from torchrl_fl.experiments.files import atomic_write

    def write(f):
        f.write(b"x" * 4096)
        f.flush()
        Path(ready).touch()
        time.sleep(600)

    atomic_write(path, write)


def test_temp_file_of_a_killed_writer_goes_a_live_ones_stays(tmp_path):
    target = tmp_path / "state.pt"
    ctx = multiprocessing.get_context("fork")
    procs = []
    for i in range(2):
        ready = tmp_path / f"ready{i}"
        proc = ctx.Process(target=_write_forever, args=(str(target), str(ready)))
        proc.start()
        procs.append(proc)
        deadline = time.monotonic() + 30
        while not ready.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
    killed, live = procs
    os.kill(killed.pid, signal.SIGKILL)
    killed.join()
    temps = {p.name for p in tmp_path.glob(".state.pt.*.tmp")}
    assert {name.split(".")[3] for name in temps} == {str(killed.pid), str(live.pid)}
    other = tmp_path / ".state.pt.tmp"  # not ours: no pid in its name
    other.write_bytes(b"?")
    try:
        atomic_save({"frames": 1}, target)
        left = {p.name for p in tmp_path.glob(".state.pt.*.tmp")}
        assert [name.split(".")[3] for name in left] == [str(live.pid)]
        assert other.exists() and load_checkpoint(target)["frames"] == 1
    finally:
        live.kill()
        live.join()
    assert [p.name for p in remove_stale_temp_files(tmp_path)] == sorted(left)


def test_temp_file_named_without_a_pid_goes_once_an_hour_old(tmp_path):
    old, fresh = tmp_path / ".checkpoint.pt.k2j4_x9q.tmp", tmp_path / ".final.pt.a1b2c3d4.tmp"
    for path in (old, fresh):
        path.write_bytes(b"\0" * 64)
    hours_ago = time.time() - 7200
    os.utime(old, (hours_ago, hours_ago))
    assert remove_stale_temp_files(tmp_path) == [old]
    assert fresh.exists()


def test_sweep_removes_stale_temp_files_of_its_run_folder(copy):
    study, run = copy
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    stale = run.run_dir / f".checkpoint.pt.{int(dead.stdout)}.abc123.tmp"
    stale.write_bytes(b"\0" * 1024)
    study.agent_path(run).unlink()  # so the run is worked on again (evaluated)
    summary = run_sweep(study, jobs=1)
    assert summary.finished == [run.name] and summary.failed == []
    assert not stale.exists()


def test_atomic_write_creates_nothing_else(tmp_path):
    atomic_write_bytes(tmp_path / "a" / "x.bin", b"abc")
    assert [p.name for p in (tmp_path / "a").iterdir()] == ["x.bin"]


# --------------------------------------------------------------------------- the sweep


def sweep_out(capsys, study_path: Path, *extra: str, code: int) -> str:
    assert cli.main(["-q", "sweep", str(study_path), *extra]) == code
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    return captured.out


@pytest.mark.parametrize("how", ["no-timing", "truncated", "a-list", "bad-episode"])
def test_damaged_agent_file_is_reported_and_kept(copy, capsys, how):
    study, run = copy
    path = study.agent_path(run)
    doc = json.loads(path.read_text())
    if how == "no-timing":
        del doc["timing"]
        path.write_text(json.dumps(doc))
    elif how == "truncated":
        path.write_text(path.read_text()[:200])
    elif how == "a-list":
        path.write_text("[]")
    else:
        del doc["results"]["episodes"][0]["reward"]
        path.write_text(json.dumps(doc))
    before = snapshot(study.agent_path(run).parent, run.run_dir)
    status = sweep.run_status(study, run)
    assert status.state == "damaged" and repr(str(path)) in status.detail
    line = one_error_line(capsys, ["-q", "sweep", str(study.source), "--aggregate-only"])
    assert repr(str(path)) in line and "delete it" in line
    out = sweep_out(capsys, Path(study.source), code=1)
    assert "0 finished now" in out and "1 failed" in out
    failed = [line for line in out.splitlines() if line.startswith("failed: ")]
    assert len(failed) == 1 and repr(str(path)) in failed[0] and "delete it" in failed[0]
    assert snapshot(study.agent_path(run).parent, run.run_dir) == before  # not evaluated over


def test_damaged_final_model_fails_its_run_only(copy, capsys):
    study, run = copy
    study.agent_path(run).unlink()
    damage(run.run_dir / "final.pt", "truncated")
    before = snapshot(run.run_dir)
    status = sweep.run_status(study, run)
    assert status.state == "damaged" and "final.pt" in status.detail
    out = sweep_out(capsys, Path(study.source), code=1)
    assert "0 finished now" in out and "final.pt" in out and "delete it" in out
    assert snapshot(run.run_dir) == before
    assert not study.agent_path(run).exists()


def test_damaged_learning_curve_is_reported_not_copied(copy):
    study, run = copy
    study.agent_path(run).unlink()
    metrics = run.run_dir / "metrics.csv"
    metrics.write_text(metrics.read_text()[:-20])  # cut inside the last row
    curve_before = study.curve_path(run).read_bytes()
    summary = run_sweep(study, jobs=1)
    [(name, message)] = summary.failed
    assert name == run.name and repr(str(metrics)) in message and "line 5" in message
    assert study.curve_path(run).read_bytes() == curve_before
    assert not study.agent_path(run).exists()


def test_damaged_timing_file_is_reported(copy):
    study, run = copy
    study.agent_path(run).unlink()
    damage(run.run_dir / "final.pt", "truncated")
    (run.run_dir / "final.pt").unlink()  # the run must train (resume) again
    timing = run.run_dir / "sweep_timing.json"
    timing.write_text('{"train_wall_s": "soon"}')
    summary = run_sweep(study, jobs=1)
    [(_, message)] = summary.failed
    assert repr(str(timing)) in message and "delete it" in message
    assert timing.read_text() == '{"train_wall_s": "soon"}'


def test_run_finished_by_another_sweep_is_not_counted_as_finished_now(copy, monkeypatch):
    study, run = copy
    real = sweep.run_status
    seen = []

    def stale_first_look(study_, run_):
        if not seen:  # the sweep's first look, before another sweep finished the run
            seen.append(run_.name)
            return RunStatus("pending", 0)
        return real(study_, run_)

    monkeypatch.setattr(sweep, "run_status", stale_first_look)
    summary = run_sweep(study, jobs=1)
    assert summary.finished == [] and summary.skipped == [run.name]
    sittings = json.loads((Path(study.results_dir) / "sittings.json").read_text())
    assert sittings[-1]["finished"] == []


# --------------------------------------------------------------------------- sittings


@pytest.mark.parametrize("content", ['{"started": "2026-01-01T00:00:00+00:00"}', "[{", "[1]",
                                     '[{"started": "yesterday", "updated": "now"}]'])
def test_damaged_sittings_file_is_refused_and_kept(copy, capsys, content):
    study, _ = copy
    path = Path(study.results_dir) / "sittings.json"
    path.write_text(content)
    with pytest.raises(StudyError, match="sittings.json"):
        run_sweep(study, jobs=1)
    line = one_error_line(capsys, ["-q", "sweep", str(study.source)])
    assert repr(str(path)) in line
    line = one_error_line(capsys, ["-q", "sweep", str(study.source), "--aggregate-only"])
    assert repr(str(path)) in line
    assert path.read_text() == content


def test_sittings_started_in_the_same_second_are_both_kept(copy, monkeypatch):
    study, _ = copy
    path = Path(study.results_dir) / "sittings.json"
    before = json.loads(path.read_text())
    monkeypatch.setattr(sweep, "utc_now", lambda: "2026-01-01T00:00:00+00:00")
    run_sweep(study, jobs=1)
    run_sweep(study, jobs=1)
    after = json.loads(path.read_text())
    assert after[: len(before)] == before and len(after) == len(before) + 2
    assert len({s["id"] for s in after[len(before):]}) == 2


def _record_many(study: Study, tag: int) -> None:
    for i in range(5):
        sweep._record_session(study, {"id": f"{tag}-{i}", "started": "2026-01-01T00:00:00",
                                      "updated": "2026-01-01T00:00:01", "jobs": 1,
                                      "finished": [], "failed": []})


def test_concurrent_sittings_lose_no_update(copy):
    study, _ = copy
    path = Path(study.results_dir) / "sittings.json"
    before = len(json.loads(path.read_text()))
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_record_many, args=(study, tag)) for tag in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
        assert p.exitcode == 0
    ids = [s.get("id") for s in json.loads(path.read_text())[before:]]
    assert sorted(ids) == sorted(f"{t}-{i}" for t in range(4) for i in range(5))


# --------------------------------------------------------------------------- study files


@pytest.mark.parametrize("overrides,key", [
    ({"lr": float("inf")}, "overrides.lr"),
    ({"lr": float("nan")}, "overrides.lr"),
    ({"penalty": float("-inf")}, "overrides.penalty"),
    ({"lr": "0.001"}, "overrides.lr"),
    ({"total_frames": 64.0}, "overrides.total_frames"),
    ({"double_dqn": 1}, "overrides.double_dqn"),
    ({"max_grad_norm": float("inf")}, "overrides.max_grad_norm"),
])
def test_study_values_are_checked(tmp_path, capsys, overrides, key):
    path = tmp_path / "study.json"
    path.write_text(json.dumps(study_dict(tmp_path, overrides={**TINY, **overrides})))
    with pytest.raises(StudyError) as info:
        load_study(path)
    assert f"{path}: {key}: " in str(info.value)
    line = one_error_line(capsys, ["-q", "sweep", str(path), "--dry-run"])
    assert key in line and str(path) in line


@pytest.mark.parametrize("change,key", [
    ({"eval_epsilon": float("nan")}, "eval_epsilon"),
    ({"episodes": float("inf")}, "episodes"),
    ({"max_steps": 25.0}, "max_steps"),
    ({"train_seeds": [0, float("nan")]}, "train_seeds"),
    ({"device": 0}, "device"),
])
def test_study_keys_are_checked(tmp_path, change, key):
    path = tmp_path / "study.json"
    path.write_text(json.dumps(study_dict(tmp_path, **change)))
    with pytest.raises(StudyError, match=f"^{path}: {key}: "):
        load_study(path)


def test_study_path_that_is_a_folder(tmp_path, capsys):
    with pytest.raises(StudyError, match="is a folder"):
        load_study(tmp_path)
    line = one_error_line(capsys, ["-q", "sweep", str(tmp_path)])
    assert repr(str(tmp_path)) in line and "folder" in line


# --------------------------------------------------------------------------- one agent


def test_one_agent_shows_n_1_not_nan(swept):
    report = (swept / "results" / "report.rst").read_text()
    assert "(n=1)" in report and "nan" not in report
    recs = [EpisodeRecord("r0", "G", "baseline", ("c",), 0, False, 0, 0, 3.0, {"c": 1}, 0, 10,
                          False)]
    table = format_table(aggregate(recs))
    assert "nan" not in table and table.splitlines()[1].count("3.00 (n=1)") == 1
