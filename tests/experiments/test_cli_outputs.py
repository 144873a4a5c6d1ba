"""What the commands write: destinations tried before any work, and the files' modes."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from torchrl_fl.experiments import cli, files
from torchrl_fl.experiments.config import TrainConfig

pytestmark = pytest.mark.usefixtures("restore_cli_state")

# /proc refuses new files and folders even to root, whose permission bits allow anything.
UNWRITABLE = Path("/proc")


def run_main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture
def run_folder(tmp_path):
    """A folder ``evaluate`` accepts as a run folder (its destinations are checked first)."""
    folder = tmp_path / "a-run"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(TrainConfig().to_dict()))
    return folder


def _study(tmp_path, **dirs):
    path = tmp_path / "study.json"
    path.write_text(json.dumps({
        "name": "s", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"]},
        "methods": ["baseline"], "train_seeds": [0], "test_seeds": [0], "episodes": 1,
        "max_steps": 25, "overrides": {"total_frames": 64, "init_random_frames": 32,
                                       "batch_size": 8, "num_envs": 1, "frames_per_batch": 8,
                                       "log": "none"},
        "runs_dir": str(tmp_path / "runs"), "results_dir": str(tmp_path / "results"),
        **dirs}))
    return path


CASES = {
    "train": (["train", "--output-dir", UNWRITABLE / "runs", "--total-frames", "64"],
              "--output-dir", UNWRITABLE / "runs"),
    "run": (["run", "--output-dir", UNWRITABLE / "x", "--frames", "64"],
            "--output-dir", UNWRITABLE / "x"),
    "evaluate -o": (["evaluate", "{run}", "-o", UNWRITABLE / "x" / "results.json"],
                    "-o/--output", UNWRITABLE / "x"),
    "evaluate --plot": (["evaluate", "{run}", "-o", "{tmp}/r.json", "--plot",
                         UNWRITABLE / "x.png"], "--plot", UNWRITABLE),
    "plot -o": (["plot", "{tmp}/results.json", "-o", UNWRITABLE / "x.png"], "-o/--output",
                UNWRITABLE),
    "describe --dot": (["constraints", "describe", "no-1d-dithering", "--dot",
                        UNWRITABLE / "a.dot"], "--dot", UNWRITABLE),
    "sweep results_dir": (["sweep", "{study_results}"], "results_dir",
                          UNWRITABLE / "results"),
    "sweep runs_dir": (["sweep", "{study_runs}"], "runs_dir", UNWRITABLE / "runs"),
    "sweep --aggregate-only": (["sweep", "{study_results}", "--aggregate-only"],
                               "results_dir", UNWRITABLE / "results"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_destination_that_cannot_be_created_is_one_line_before_any_work(capsys, tmp_path,
                                                                          run_folder, case):
    argv, what, where = CASES[case]
    (tmp_path / "results.json").write_text("{}")
    (tmp_path / "other").mkdir()
    fill = {"run": run_folder, "tmp": tmp_path,
            "study_results": _study(tmp_path, results_dir=str(UNWRITABLE / "results")),
            "study_runs": _study(tmp_path / "other", runs_dir=str(UNWRITABLE / "runs"))}
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    rc, out, err = run_main(capsys, *(str(a).format(**fill) for a in argv))
    assert rc == 2 and out == "", err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("torchrl-fl: error: ") and what in lines[0]
    # the folder that could not be made (or written) is named, and why
    assert (f"cannot create the folder {str(where)!r}" in lines[0]
            or f"{str(where)!r} is not writable" in lines[0]), lines[0]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_check_writable_leaves_no_trace(tmp_path):
    dest = tmp_path / "a" / "b" / "results.json"
    assert files.check_writable(dest, "-o") == dest
    assert files.check_writable(tmp_path / "c" / "d", "--output-dir", folder=True) == (
        tmp_path / "c" / "d")
    assert list(tmp_path.iterdir()) == []  # the folders it made to try are gone again


def test_a_read_only_folder_is_refused(capsys, tmp_path, monkeypatch):
    folder = tmp_path / "read-only"
    folder.mkdir()
    (folder / "results.json").write_text("old\n")
    folder.chmod(0o555)
    real = files.tempfile.mkstemp

    def mkstemp(*args, dir=None, **kwargs):  # root writes anywhere: refuse as the kernel would
        if Path(dir) == folder:
            raise PermissionError(13, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(files.tempfile, "mkstemp", mkstemp)
    try:
        rc, out, err = run_main(capsys, "plot", folder / "results.json", "-o",
                                folder / "results.png")
    finally:
        folder.chmod(0o755)
    assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
    assert f"{str(folder)!r} is not writable (Permission denied)" in err
    assert [p.name for p in folder.iterdir()] == ["results.json"]


@pytest.fixture
def umask():
    """Set the process umask for a test (and put it back)."""
    old = os.umask(0o022)

    def set_to(mask):
        os.umask(mask)

    yield set_to
    os.umask(old)


def _mode(path):
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077])
def test_written_files_get_the_umask_mode(tmp_path, umask, mask):
    umask(mask)
    path = files.atomic_write_json(tmp_path / "new" / "results.json", {"a": 1})
    assert _mode(path) == 0o666 & ~mask
    assert _mode(path.parent) == 0o777 & ~mask
    assert _mode(files.atomic_save({"w": 1}, tmp_path / "x.pt")) == 0o666 & ~mask


def test_a_rewritten_file_keeps_its_mode(tmp_path, umask):
    umask(0o022)
    path = tmp_path / "results.json"
    path.write_text("old\n")
    path.chmod(0o640)
    files.atomic_write_text(path, "new\n")
    assert path.read_text() == "new\n" and _mode(path) == 0o640


def test_a_trained_run_has_the_umask_modes(capsys, tmp_path, umask):
    umask(0o027)
    rc, _, err = run_main(capsys, "-q", "train", "--output-dir", tmp_path, "--total-frames",
                          "64", "--num-envs", "1", "--frames-per-batch", "16",
                          "--init-random-frames", "32", "--batch-size", "16", "--log", "none",
                          "--no-progress")
    assert rc == 0, err
    (run_dir,) = tmp_path.iterdir()
    files = {p.name: _mode(p) for p in run_dir.iterdir()}
    assert {"config.json", "final.pt", "checkpoint.pt", "metrics.csv"} <= set(files)
    assert files == dict.fromkeys(files, 0o640)
    assert _mode(run_dir) == 0o750



def _run_argv(out, **changes):
    """``run`` with a tiny budget; ``changes`` replace its options (seeds=["1"], ...)."""
    options = {"frames": ["16"], "methods": ["baseline"], "seeds": ["0"], "episodes": ["1"],
               "test_seeds": ["0"], "max_steps": ["5"], "jobs": ["1"], **changes}
    argv = ["-q", "run", "--no-progress", "--output-dir", out]
    for key, values in options.items():
        argv += [f"--{key.replace('_', '-')}", *values]
    for setting in ("num_envs=1", "frames_per_batch=16", "init_random_frames=16",
                    "batch_size=16", "log='none'"):
        argv += ["--set", setting]
    return argv


def test_run_keeps_another_jobs_results(capsys, tmp_path):
    rc, out, err = run_main(capsys, *_run_argv(tmp_path))
    assert rc == 0, err
    kept = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    assert set(kept) == {"results.json", "results.csv", "results_episodes.csv", "results.png"}
    folders = sorted(p.name for p in tmp_path.iterdir() if p.is_dir())
    for changes, words in (({"seeds": ["1"]}, "runs ['MinAtar-Breakout-v1__baseline__"),
                           ({"episodes": ["2"]}, "episodes 1 vs 2"),
                           ({"frames": ["32"]}, "total_frames 16 vs 32")):
        rc, out, err = run_main(capsys, *_run_argv(tmp_path, **changes))
        assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
        assert f"--output-dir {str(tmp_path)!r} holds the results of another job (" in err
        assert words in err and "they are kept: give another --output-dir" in err
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == kept
        assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == folders
    # the same job again is allowed (it finishes what an interrupted one left)
    rc, out, err = run_main(capsys, *_run_argv(tmp_path))
    assert rc == 0, err
