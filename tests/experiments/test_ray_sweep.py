"""The sweep on Ray: the same agents and report as the local backend, killed workers
retried from their checkpoints, two sweeps at once training each run once, and a clear
error without the ``ray`` package.

One local Ray of 2 CPUs serves the whole module (``ray_cluster``); a tiny study of
2 cells x 2 seeds at 640 frames per run keeps it to about a minute.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
import ray  # the [ray] extra: installed by the README's test command and CI
import torch

from torchrl_fl.experiments import cli
from torchrl_fl.experiments.study import Resources, Study, StudyError
from torchrl_fl.experiments.sweep import run_sweep

pytestmark = pytest.mark.usefixtures("restore_cli_state")

#: A run of 20 collector batches of 32 frames, a metrics row and a checkpoint every 5.
TINY = {"total_frames": 640, "init_random_frames": 192, "batch_size": 16, "num_envs": 4,
        "frames_per_batch": 32, "log": "none", "log_every_frames": 160,
        "checkpoint_every_frames": 160, "buffer_size": 2000, "lr": 1e-3, "eps_frames": 640}
LOG_POINTS = list(range(160, 641, 160))


def study_dict(base: Path, **changes) -> dict:
    d = {"name": "tiny", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"]},
         "methods": ["baseline", "dfa-onehot"], "train_seeds": [0, 1], "test_seeds": [0],
         "episodes": 1, "max_steps": 50, "overrides": dict(TINY),
         "runs_dir": str(base / "runs"), "results_dir": str(base / "results"),
         "docs_dir": str(base), "claims": ["enforcer-zero-violations", "shaped-fewer-violations"]}
    d.update(changes)
    return d


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray of 2 CPUs for the module (the sweeps find it initialised and use it)."""
    from torchrl_fl.experiments.ray_sweep import LOCAL_RAY

    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, **LOCAL_RAY)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def _frames_rows(metrics: Path) -> list[str]:
    return metrics.read_text().splitlines()[1:]


def _sittings(run_dir: Path) -> int:
    return json.loads((run_dir / "sweep_timing.json").read_text())["sittings"]


# --------------------------------------------------------------------------- same results


@pytest.fixture(scope="module")
def local_and_ray(tmp_path_factory, ray_cluster):
    """The tiny study swept on the local backend (2 processes) and on Ray (2 CPUs)."""
    out = {}
    for backend in ("local", "ray"):
        base = tmp_path_factory.mktemp(backend)
        study = Study.from_dict(study_dict(base))
        out[backend] = (base, study, run_sweep(study, jobs=2, backend=backend))
    return out


def _report_without_clocks(path: Path) -> list[str]:
    """report.rst less the lines that say when and how fast it ran."""
    return [line for line in path.read_text().splitlines()
            if not line.startswith(("*Generated from", "Time so far"))]


def test_ray_gives_the_local_agents_and_report(local_and_ray):
    (lbase, lstudy, lsum), (rbase, rstudy, rsum) = local_and_ray["local"], local_and_ray["ray"]
    names = [r.name for r in lstudy.runs()]
    assert lsum.failed == rsum.failed == []
    assert sorted(lsum.finished) == sorted(rsum.finished) == sorted(names)
    for run in rstudy.runs():
        local = json.loads(lstudy.agent_path(run).read_text())
        remote = json.loads(rstudy.agent_path(run).read_text())
        # deterministic runs: the same evaluation episodes, step for step
        assert remote["results"]["episodes"] == local["results"]["episodes"], run.name
        assert len(remote["results"]["episodes"]) == 2  # 1 test seed x enforcer off/on
        assert (torch.load(run.run_dir / "final.pt", weights_only=True)["frames"]
                == TINY["total_frames"])
        lrun = lbase / "runs" / run.name
        lmodel = torch.load(lrun / "final.pt", weights_only=True)["model"]
        rmodel = torch.load(run.run_dir / "final.pt", weights_only=True)["model"]
        assert lmodel.keys() == rmodel.keys()
        assert all(torch.equal(lmodel[k], rmodel[k]) for k in lmodel), run.name
    for name in ("results.csv", "cells.csv"):
        assert (rbase / "results" / name).read_text() == (lbase / "results" / name).read_text()
    lclaims = json.loads((lbase / "results" / "claims.json").read_text())["claims"]
    rclaims = json.loads((rbase / "results" / "claims.json").read_text())["claims"]
    assert rclaims == lclaims and len(rclaims) == 2
    assert (_report_without_clocks(rbase / "results" / "report.rst")
            == _report_without_clocks(lbase / "results" / "report.rst"))
    sittings = json.loads((rbase / "results" / "sittings.json").read_text())
    assert [s["backend"] for s in sittings] == ["ray"]
    assert sorted(sittings[0]["finished"]) == sorted(names)


def test_ray_skips_finished_agents(local_and_ray):
    rbase, rstudy, _ = local_and_ray["ray"]
    stamps = {r.name: rstudy.agent_path(r).stat().st_mtime_ns for r in rstudy.runs()}
    summary = run_sweep(rstudy, jobs=2, backend="ray")
    assert sorted(summary.skipped) == sorted(stamps) and summary.finished == []
    assert {r.name: rstudy.agent_path(r).stat().st_mtime_ns for r in rstudy.runs()} == stamps


# --------------------------------------------------------------------------- a killed worker


def _agent_worker(run_name: str):
    """The Ray worker process running the task of ``run_name`` (its title is ``ray::agent:...``)."""
    for proc in psutil.Process().children(recursive=True):
        try:
            if proc.cmdline()[:1] == [f"ray::agent:{run_name}"]:
                return proc
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return None


def test_killed_worker_is_retried_and_resumes_from_its_checkpoint(tmp_path, ray_cluster):
    seed = random.randrange(1000)
    rng = random.Random(seed)
    kill_after = rng.choice([320, 480, 640])  # a checkpoint of that many frames, then kill
    total, points = 960, list(range(160, 961, 160))
    study = Study.from_dict(study_dict(tmp_path, methods=["dfa-onehot"], train_seeds=[0],
                                       overrides={**TINY, "total_frames": total}))
    (run,) = study.runs()
    ckpt, metrics = run.run_dir / "checkpoint.pt", run.run_dir / "metrics.csv"
    seen: dict = {}

    def killer() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                frames = torch.load(ckpt, weights_only=True)["frames"] if ckpt.exists() else 0
            except Exception:  # noqa: BLE001 - read while being replaced
                frames = 0
            if frames >= kill_after:
                worker = _agent_worker(run.name)
                if worker is not None:
                    worker.send_signal(signal.SIGKILL)
                    worker.wait(10)
                    seen["pid"] = worker.pid
                    seen["frames"] = torch.load(ckpt, weights_only=True)["frames"]
                    seen["rows"] = _frames_rows(metrics)
                    return
            time.sleep(0.02)

    thread = threading.Thread(target=killer)
    thread.start()
    summary = run_sweep(study, jobs=2, backend="ray")
    thread.join()
    assert "pid" in seen, f"the worker was never killed (seed {seed})"
    assert not psutil.pid_exists(seen["pid"]) or psutil.Process(seen["pid"]).status() == "zombie"
    assert summary.failed == [] and summary.finished == [run.name], (seed, summary)
    assert kill_after <= seen["frames"] < total, seed
    assert torch.load(run.run_dir / "final.pt", weights_only=True)["frames"] == total
    rows = _frames_rows(metrics)
    frames = [int(r.split(",")[0]) for r in rows]
    assert frames == points, (seed, frames)  # every log point once: nothing lost or doubled
    kept = [r for r in seen["rows"] if int(r.split(",")[0]) <= seen["frames"]]
    assert kept and rows[:len(kept)] == kept, seed  # rows up to the checkpoint kept: resumed
    assert _sittings(run.run_dir) == 1  # one training sitting completed: the retry's
    doc = json.loads(study.agent_path(run).read_text())
    assert len(doc["results"]["episodes"]) == 2


# --------------------------------------------------------------------------- two sweeps


def test_two_sweeps_at_once_train_each_run_once(tmp_path, ray_cluster):
    data = study_dict(tmp_path, methods=["dfa-onehot"], claims=[])  # 2 runs, 4 tasks, 2 CPUs
    path = tmp_path / "study.json"
    path.write_text(json.dumps(data))
    study = Study.from_dict(data)
    command = [sys.executable, "-m", "torchrl_fl.experiments.cli", "-q", "sweep", str(path),
               "--backend", "ray", "--address", ray_cluster, "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    seed = random.randrange(1000)
    delay = random.Random(seed).uniform(0.0, 2.0)  # the second sweep starts a little later
    procs = []
    for i in range(2):
        time.sleep(delay * i)
        procs.append(subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, env=env))
    outs = [p.communicate(timeout=300) for p in procs]
    for proc, (out, err) in zip(procs, outs, strict=True):
        assert proc.returncode == 0, (seed, err)
        assert "0 failed" in out, (seed, out)
    sittings = json.loads((tmp_path / "results" / "sittings.json").read_text())
    assert len(sittings) == 2 and {s["backend"] for s in sittings} == {"ray"}
    finished = [name for s in sittings for name in s["finished"]]
    names = [r.name for r in study.runs()]
    assert sorted(finished) == sorted(names), seed  # each run finished by exactly one sweep
    for run in study.runs():
        assert _sittings(run.run_dir) == 1, (seed, run.name)  # and trained in one sitting
        rows = _frames_rows(run.run_dir / "metrics.csv")
        assert [int(r.split(",")[0]) for r in rows] == LOG_POINTS, run.name
    merged = json.loads((tmp_path / "results" / "results.json").read_text())
    assert sorted(r["run_dir"].rsplit("/", 1)[-1] for r in merged["runs"]) == sorted(names)


# --------------------------------------------------------------------------- resources


def _assigned(_: object) -> dict:
    return ray.get_runtime_context().get_assigned_resources()


def test_tasks_get_the_study_resources(ray_cluster):
    from torchrl_fl.experiments.ray_sweep import run_on_ray

    got = []
    run_on_ray(_assigned, [0, 1], lambda i, ok, value: got.append((i, ok, value)),
               resources=Resources(cpus=0.5, memory_gb=0.25))
    assert sorted(i for i, _, _ in got) == [0, 1]
    for _, ok, value in got:
        assert ok and value == {"CPU": 0.5, "memory": 0.25 * 1024**3}


def _interval(_: object) -> tuple[float, float]:
    start = time.time()
    time.sleep(1.0)
    return start, time.time()


def test_tasks_with_actors_leave_cpus_for_them(ray_cluster):
    """With 1 CPU per task and 1 per task's actors, a 2-CPU Ray runs one task at a time."""
    from torchrl_fl.experiments.ray_sweep import run_on_ray

    spans = {}
    run_on_ray(_interval, [0, 1, 2], lambda i, ok, value: spans.update({i: value}),
               extra_cpus=1.0)
    ordered = sorted(spans.values())
    assert len(ordered) == 3
    assert all(a[1] <= b[0] for a, b in zip(ordered, ordered[1:], strict=False)), ordered
    spans.clear()
    run_on_ray(_interval, [0, 1], lambda i, ok, value: spans.update({i: value}))
    (a, b) = sorted(spans.values())
    assert b[0] < a[1]  # without actors both CPUs run tasks at once


def _fails(item: int) -> int:
    if item == 1:
        raise StudyError(f"item {item} is bad")
    return item * 10


def test_a_failing_task_is_reported_with_its_own_error(ray_cluster):
    from torchrl_fl.experiments.ray_sweep import run_on_ray

    got = {}
    run_on_ray(_fails, [0, 1, 2], lambda i, ok, value: got.update({i: (ok, value)}))
    assert got[0] == (True, 0) and got[2] == (True, 20)
    ok, err = got[1]
    assert not ok and isinstance(err, StudyError) and "item 1 is bad" in str(err)


# --------------------------------------------------------------------------- without ray


def test_without_ray_the_local_backend_works_and_ray_says_how_to_install(
        tmp_path, monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "ray" or m.startswith("ray.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    tiny = {**TINY, "total_frames": 64, "init_random_frames": 32, "num_envs": 1,
            "frames_per_batch": 8, "log_every_frames": 32, "checkpoint_every_frames": 32}
    data = study_dict(tmp_path, methods=["baseline"], train_seeds=[0], overrides=tiny)
    study = Study.from_dict(data)
    with pytest.raises(StudyError, match=r"pip install 'torchrl_fl\[ray\]'"):
        run_sweep(study, backend="ray")
    assert not (tmp_path / "runs").exists()  # refused before any work
    path = tmp_path / "study.json"
    path.write_text(json.dumps(data))
    assert cli.main(["-q", "sweep", str(path), "--backend", "ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "torchrl_fl[ray]" in err[0] and "--backend local" in err[0]
    summary = run_sweep(study, jobs=1)
    assert summary.finished == [study.runs()[0].name] and summary.failed == []
    assert "ray" not in {m.split(".")[0] for m in sys.modules if sys.modules[m] is not None}


@pytest.mark.parametrize(("kwargs", "named"), [
    ({"backend": "dask"}, "'dask'"),
    ({"backend": "local", "address": "auto"}, "'auto'"),
])
def test_bad_backend_arguments_are_clear_errors(tmp_path, kwargs, named):
    study = Study.from_dict(study_dict(tmp_path))
    with pytest.raises(StudyError, match=named):
        run_sweep(study, **kwargs)


@pytest.mark.parametrize(("resources", "named"), [
    ({"cpus": 0}, "resources.cpus"),
    ({"gpus": -1}, "resources.gpus"),
    ({"memory_gb": "4G"}, "resources.memory_gb"),
    ({"gpu": 1}, "resources.gpu"),
    ([1, 0], "resources"),
])
def test_bad_resources_are_clear_errors(tmp_path, resources, named):
    with pytest.raises(StudyError, match=named):
        Study.from_dict(study_dict(tmp_path, resources=resources))


def test_resources_default_and_round_trip(tmp_path):
    assert Study.from_dict(study_dict(tmp_path)).resources == Resources(1.0, 0.0, 0.0)
    study = Study.from_dict(study_dict(tmp_path, resources={"gpus": 0.5, "memory_gb": 8}))
    assert study.resources.to_dict() == {"cpus": 1.0, "gpus": 0.5, "memory_gb": 8.0}


def test_cuda_study_without_gpus_is_refused_on_ray(tmp_path):
    study = Study.from_dict(study_dict(tmp_path, device="cuda"))
    with pytest.raises(StudyError, match=r"resources.gpus > 0"):
        run_sweep(study, backend="ray")
    assert not (tmp_path / "runs").exists()


def test_paper_atari_study_is_the_papers_matrix():
    from torchrl_fl.experiments.study import load_study

    study = load_study(Path(__file__).resolve().parents[2] / "studies" / "paper-atari.json")
    assert study.preset == "paper-atari" and study.device == "cuda"
    assert dict(study.games) == {
        "ALE/Breakout-v5": ("no-1d-dithering", "no-1d-overactuating"),
        "ALE/SpaceInvaders-v5": ("no-1d-dithering", "no-1d-overactuating"),
        "ALE/Seaquest-v5": ("no-2d-dithering", "no-2d-overactuating")}
    assert study.methods == ("baseline", "no-augmentation", "action-history", "dfa-onehot",
                             "dfa-embedding")
    assert study.train_seeds == tuple(range(10))
    assert len(study.cells()) == 30 and len(study.runs()) == 300
    assert study.resources == Resources(cpus=2, gpus=1, memory_gb=64)
    config = study.runs()[0].config
    # section 5.1 of the paper
    assert (config.total_frames, config.dqn.buffer_size, config.dqn.loss, config.lr,
            config.penalty, config.dqn.batch_size, config.dqn.train_every,
            config.dqn.target_update_frames, config.dqn.eps_frames,
            config.atari.frame_stack) == (
        10_000_000, 1_000_000, "l1", 2.5e-4, -1000.0, 32, 4, 10_000, 10_000_000, 4)


def test_cli_address_needs_the_ray_backend(tmp_path, capsys):
    path = tmp_path / "study.json"
    path.write_text(json.dumps(study_dict(tmp_path)))
    assert cli.main(["-q", "sweep", str(path), "--address", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--address auto" in err[0] and "--backend ray" in err[0]
    assert cli.main(["-q", "sweep", str(path), "--backend", "dask"]) == 2
    assert "dask" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_ray_token_notice_is_routed_and_other_records_pass():
    import logging

    from torchrl_fl.experiments import ray_sweep

    auth = logging.getLogger(ray_sweep._AUTH_LOGGER)
    seen: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            seen.append(f"{record.name} {record.levelname} {record.getMessage()}")

    keep = Keep()
    ours = logging.getLogger("torchrl_fl.experiments.ray_sweep")
    auth.addHandler(keep)
    ours.addHandler(keep)
    level = ours.level
    ours.setLevel(logging.INFO)
    notice = ("Token authentication is enabled for this Ray cluster. Set RAY_AUTH_MODE=disabled "
              "to opt out.")
    problem = "Token authentication is enabled but no token was found."
    try:
        with ray_sweep.routed_token_notice():
            auth.warning(notice)
            auth.warning(problem)
            auth.error(notice)
        auth.warning(notice)  # outside the block, Ray's own warning again
    finally:
        auth.removeHandler(keep)
        ours.removeHandler(keep)
        ours.setLevel(level)
    assert seen == [f"torchrl_fl.experiments.ray_sweep INFO Ray: {notice}",
                    f"{ray_sweep._AUTH_LOGGER} WARNING {problem}",
                    f"{ray_sweep._AUTH_LOGGER} ERROR {notice}",
                    f"{ray_sweep._AUTH_LOGGER} WARNING {notice}"]


def test_a_local_ray_starts_without_the_token_notice():
    program = ("from torchrl_fl.experiments.ray_sweep import ray_session\n"
               "with ray_session(num_cpus=1) as ray:\n"
               "    print(ray.is_initialized())\n")
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_MODE")}
    proc = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True,
                          timeout=300, check=False, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "True\n"
    assert "Token authentication is enabled" not in proc.stderr, proc.stderr
