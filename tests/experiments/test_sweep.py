from __future__ import annotations

import csv
import json
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_fl.experiments import cli, config, dqn, evaluation, sweep
from torchrl_fl.experiments.claims import evaluate_claims
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.methods import PAPER_METHODS
from torchrl_fl.experiments.results import EpisodeRecord, aggregate, read_results
from torchrl_fl.experiments.study import Study, StudyError, load_study
from torchrl_fl.experiments.sweep import run_sweep

ROOT = Path(__file__).resolve().parents[2]
#: The claims of the paper's study, in its order.
PAPER_CLAIMS = list(json.loads((ROOT / "studies" / "minatar.json").read_text())["claims"])
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TINY = {"total_frames": 64, "init_random_frames": 32, "batch_size": 8, "num_envs": 1,
        "frames_per_batch": 8, "log": "none", "log_every_frames": 16,
        "checkpoint_every_frames": 16, "lr": 1e-3}


def tiny_dict(base: Path, **changes) -> dict:
    d = {"name": "tiny", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"]},
         "methods": ["baseline", "dfa-onehot"], "train_seeds": [0, 1], "test_seeds": [0],
         "episodes": 1, "max_steps": 25, "overrides": dict(TINY),
         "runs_dir": str(base / "runs"), "results_dir": str(base / "results"),
         "docs_dir": str(base), "claims": PAPER_CLAIMS}
    d.update(changes)
    return d


pytestmark = pytest.mark.usefixtures("restore_cli_state")


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A tiny study (4 runs) swept once on 2 worker processes."""
    base = tmp_path_factory.mktemp("finished")
    summary = run_sweep(Study.from_dict(tiny_dict(base)), jobs=2)
    assert summary.failed == [] and len(summary.finished) == 4
    return base


@pytest.fixture
def copy_of(finished, tmp_path) -> Path:
    shutil.copytree(finished, tmp_path, dirs_exist_ok=True)
    return tmp_path


# --------------------------------------------------------------------------- the matrix


def test_the_longer_breakout_cell_differs_from_the_minatar_study_only_in_its_budget():
    long, base = (json.loads((ROOT / "studies" / f"{name}.json").read_text())
                  for name in ("minatar-long", "minatar"))
    study = load_study(ROOT / "studies" / "minatar-long.json")
    assert dict(study.games) == {"MinAtar/Breakout-v1": ("no-1d-overactuating",)}
    assert study.methods == ("dfa-onehot",) and study.train_seeds == (0, 1, 2)
    changed = {k for k in long["overrides"] if long["overrides"][k] != base["overrides"].get(k)}
    assert changed == {"total_frames", "checkpoint_every_frames", "log_every_frames"}
    assert long["overrides"]["total_frames"] == 3 * base["overrides"]["total_frames"]
    assert set(long["overrides"]) == set(base["overrides"])
    for key in ("preset", "test_seeds", "episodes", "max_steps", "lookahead"):
        assert long[key] == base[key], key
    # every run of the study has its committed agent file, trained to the study's budget
    for run in study.runs():
        agent = json.loads((ROOT / study.agent_path(run)).read_text())  # relative to the root
        assert agent["timing"]["train_frames"] == long["overrides"]["total_frames"]


def test_minatar_study_matrix():
    study = load_study(ROOT / "studies" / "minatar.json")
    assert dict(study.games) == {
        "MinAtar/Breakout-v1": ("no-1d-dithering", "no-1d-overactuating"),
        "MinAtar/SpaceInvaders-v1": ("no-1d-dithering", "no-1d-overactuating"),
        "MinAtar/Seaquest-v1": ("no-2d-dithering", "no-2d-overactuating"),
    }
    assert study.methods == PAPER_METHODS
    assert study.train_seeds == (0, 1, 2) and study.test_seeds == (0, 1, 2)
    assert study.episodes == 10
    cells, runs = study.cells(), study.runs()
    assert len(cells) == 30 and len(runs) == 90
    assert len({c.name for c in cells}) == 30 and len({r.name for r in runs}) == 90
    assert cells[0].name == "MinAtar-Breakout-v1__no-1d-dithering__baseline"
    assert cells[-1].name == "MinAtar-Seaquest-v1__no-2d-overactuating__dfa-embedding"
    assert len({c.panel for c in cells}) == 6
    for run in runs:
        assert run.config.constraints == (run.cell.constraint,)
        assert (run.config.game, run.config.method, run.config.seed) == (
            run.cell.game, run.cell.method, run.seed)
        assert run.config.total_frames == study.overrides["total_frames"]
        assert run.config.preset == "minatar"
        assert run.run_dir == Path("runs/minatar") / run.name
    # results go under results/, runs under the git-ignored runs/
    assert study.results_dir == "results/minatar" and study.runs_dir.startswith("runs/")
    assert "runs/" in (ROOT / ".gitignore").read_text().split()


def test_runs_fill_one_panel_at_a_time():
    study = Study.from_dict(tiny_dict(Path("/tmp"), games={
        "MinAtar/Breakout-v1": ["no-1d-dithering", "no-1d-overactuating"]}))
    order = [(r.cell.constraint, r.seed, r.cell.method) for r in study.runs()]
    assert order == [(c, s, m) for c in ("no-1d-dithering", "no-1d-overactuating")
                     for s in (0, 1) for m in ("baseline", "dfa-onehot")]
    assert [r.cell.game for r in study.runs(games=["breakout"])] == ["MinAtar/Breakout-v1"] * 8
    with pytest.raises(StudyError, match="'Pong'"):
        study.runs(games=["Pong"])


def test_not_learned_fields_and_the_resumable_ones():
    assert config.RESUMABLE_FIELDS == config.NOT_LEARNED | {"total_frames"}
    assert "total_frames" not in config.NOT_LEARNED
    assert config.NOT_LEARNED < set(config.TrainConfig.setting_names())


BAD = [
    ({"gmaes": {}}, "gmaes"),
    ({"games": {"MinAtar/Pong-v1": ["no-1d-dithering"]}}, "MinAtar/Pong-v1"),
    ({"games": {"MinAtar/Breakout-v1": ["no-wiggling"]}}, "no-wiggling"),
    ({"games": {"MinAtar/Breakout-v1": ["no-2d-dithering"]}}, "no-2d-dithering"),
    ({"games": {"MinAtar/Breakout-v1": "no-1d-dithering"}}, "games['MinAtar/Breakout-v1']"),
    ({"methods": ["baseline", "dfa-twohot"]}, "dfa-twohot"),
    ({"methods": ["baseline", "baseline"]}, "methods"),
    ({"train_seeds": [0, -1]}, "-1"),
    ({"test_seeds": []}, "test_seeds"),
    ({"episodes": 0}, "episodes"),
    ({"preset": "laptop"}, "laptop"),
    ({"name": "a b"}, "'a b'"),
    ({"overrides": {"total_frame": 10}}, "total_frame"),
    ({"overrides": {"total_frames": 0}}, "overrides.total_frames"),
    ({"overrides": {"method": "baseline"}}, "overrides.method"),
    ({"lookahead": "yes"}, "lookahead"),
]


@pytest.mark.parametrize("change,named", BAD, ids=[n for _, n in BAD])
def test_bad_study_is_a_clear_error(tmp_path, change, named):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(tiny_dict(tmp_path, **change)))
    with pytest.raises(StudyError) as info:
        load_study(path)
    message = str(info.value)
    assert named in message and str(path) in message
    assert "expected" in message or "must" in message


def test_missing_key_and_bad_json(tmp_path):
    d = tiny_dict(tmp_path)
    del d["methods"]
    with pytest.raises(StudyError, match="missing study key 'methods'"):
        Study.from_dict(d)
    path = tmp_path / "s.json"
    path.write_text("{not json")
    with pytest.raises(StudyError, match="not valid JSON"):
        load_study(path)
    with pytest.raises(StudyError, match="does not exist"):
        load_study(tmp_path / "nope.json")


# --------------------------------------------------------------------------- a sweep


def test_aggregation_has_every_cell(finished):
    study = Study.from_dict(tiny_dict(finished))
    out = finished / "results"
    res = read_results(out / "results.json")
    assert sorted(r["run"] for r in res.runs) == sorted(r.name for r in study.runs())
    assert len(res.episodes) == 4 * 2  # 4 agents x (off, on) x 1 test seed x 1 episode
    assert {r["config"]["total_frames"] for r in res.runs} == {64}
    assert res.protocol["test_seeds"] == [0] and res.protocol["max_steps"] == 25
    assert res.versions["torch"] == torch.__version__
    with open(out / "results.csv", newline="") as f:
        summary = list(csv.DictReader(f))
    assert [(r["method"], r["enforcer"], r["n_agents"]) for r in summary] == [
        ("baseline", "False", "2"), ("baseline", "True", "2"),
        ("dfa-onehot", "False", "2"), ("dfa-onehot", "True", "2")]
    with open(out / "cells.csv", newline="") as f:
        cells = list(csv.DictReader(f))
    assert [c["cell"] for c in cells] == [c.name for c in study.cells()]
    assert all(c["agents"] == "2" and c["violations_on"] == "0" for c in cells)
    assert (out / "figures" / "MinAtar-Breakout-v1__no-1d-dithering.png").read_bytes()[:8] == (
        PNG_MAGIC)
    assert (out / "figures" / "curves__MinAtar-Breakout-v1.png").read_bytes()[:8] == PNG_MAGIC
    claims = json.loads((out / "claims.json").read_text())["claims"]
    assert [c["number"] for c in claims] == [1, 2, 3, 4, 5, 6]
    assert claims[2]["verdict"] == "holds"  # enforcer: zero violations
    assert claims[4]["verdict"] == claims[5]["verdict"] == "not yet measured"  # no such game
    report = (out / "report.rst").read_text()
    every_cell = report.split("Every cell\n")[1].split("\n^^^")[0]
    assert "4 of 4 agents" in report and every_cell.count("     - no-1d-dithering") == 2
    if "Violations late in training" in report:  # when the tiny runs finished an episode late
        late = report.split("Violations late in training\n")[1].split("\n^^^")[0]
        assert late.count("     - no-1d-dithering") <= 2
    assert "provisional" not in report  # every cell has both of its 2 seeds
    assert "Resumed runs: none of the 4 agents was resumed" in report
    assert "so learning paused" not in report  # no run was resumed: nothing paused
    assert "figures/MinAtar-Breakout-v1__no-1d-dithering.png" in report
    for run in study.runs():
        doc = json.loads(study.agent_path(run).read_text())
        assert doc["schema"] == sweep.AGENT_SCHEMA and doc["cell"] == run.cell.name
        assert doc["timing"]["train_frames"] == 64 and doc["timing"]["eval_steps"] > 0
        assert study.curve_path(run).read_bytes() == (run.run_dir / "metrics.csv").read_bytes()
    # only small text and PNG files under results/, never checkpoints
    suffixes = {p.suffix for p in out.rglob("*") if p.is_file()}
    assert suffixes <= {".json", ".csv", ".png", ".rst"}
    sittings = json.loads((out / "sittings.json").read_text())
    assert len(sittings) == 1 and len(sittings[0]["finished"]) == 4


def test_resumes_are_read_from_the_pause_in_learning(tmp_path):
    from torchrl_fl.experiments.report import _resume_count

    def curve(updates):
        path = tmp_path / "metrics.csv"
        rows = [f"{5000 * (i + 1)},{u},1.0" for i, u in enumerate(updates)]
        path.write_text("\n".join(["frames,updates,time_s", *rows]) + "\n")
        return path

    # learning starts in the second interval (1250 updates per 5000 frames at train_every 4)
    assert _resume_count(curve([0, 1000, 2250, 3500, 4750]), train_every=4) == 0
    assert _resume_count(curve([0, 1000, 2250, 2250, 3500, 3510, 4760]), train_every=4) == 2
    # the same counts are a steady rate at train_every 16 (312 per interval): no pause
    assert _resume_count(curve([0, 300, 612, 924]), train_every=16) == 0


def test_end_of_training_means_average_the_last_fifth_of_the_curve(tmp_path):
    from torchrl_fl.experiments.report import _end_of_training_means

    path = tmp_path / "metrics.csv"
    # 10 intervals of 10 frames; the last fifth is frames 90 and 100 (frame 80 is not > 80)
    rows = [f"{10 * i},{v},{r}" for i, (v, r) in enumerate(
        [(9, 0)] * 7 + [(5, 1), (2, 3), (4, 5)], start=1)]
    path.write_text("frames,violations/c,episode_reward\n" + "\n".join(rows) + "\n")
    assert _end_of_training_means(path, "c", total_frames=100) == (3.0, 4.0)
    # an interval in which no episode ended has empty cells and is left out
    path.write_text("frames,violations/c,episode_reward\n90,,\n100,1,2\n")
    assert _end_of_training_means(path, "c", total_frames=100) == (1.0, 2.0)
    assert all(math.isnan(x) for x in _end_of_training_means(path, "other", total_frames=100))


def test_projected_shares_weight_each_interval_by_its_frames(tmp_path):
    from torchrl_fl.experiments.report import _projected_shares

    path = tmp_path / "metrics.csv"
    # intervals of 10, 30 and 60 frames (a resumed run logs a short one); the last fifth
    # of 100 frames is the interval that ends at frame 100 (frames > 80)
    path.write_text("frames,projected\n10,0.5\n40,0.1\n100,0.02\n")
    whole, late = _projected_shares(path, total_frames=100)
    assert whole == pytest.approx((0.5 * 10 + 0.1 * 30 + 0.02 * 60) / 100)
    assert late == pytest.approx(0.02)
    # an interval without a value (a run before the column was logged) counts no frames
    path.write_text("frames,projected\n10,\n40,0.1\n100,0.04\n")
    assert _projected_shares(path, total_frames=100)[0] == pytest.approx(
        (0.1 * 30 + 0.04 * 60) / 90)
    # no projection: no share, whether the column is missing or empty
    path.write_text("frames,projected\n10,\n20,\n")
    assert _projected_shares(path, total_frames=20) is None
    path.write_text("frames,episode_reward\n10,1.0\n")
    assert _projected_shares(path, total_frames=10) is None


def _record(monkeypatch):
    calls = {"train": [], "evaluate": []}
    real_train, real_eval = dqn.train, evaluation.evaluate_runs

    def train(config, **kwargs):
        calls["train"].append(config.name)
        return real_train(config, **kwargs)

    def evaluate(run_dirs, **kwargs):
        calls["evaluate"] += [Path(d).name for d in run_dirs]
        return real_eval(run_dirs, **kwargs)

    monkeypatch.setattr(dqn, "train", train)
    monkeypatch.setattr(evaluation, "evaluate_runs", evaluate)
    return calls


def test_finished_runs_are_skipped(copy_of, monkeypatch):
    study = Study.from_dict(tiny_dict(copy_of))
    before = {p: p.stat().st_mtime_ns for p in (copy_of / "results" / "agents").iterdir()}
    calls = _record(monkeypatch)
    summary = run_sweep(study, jobs=1)
    assert calls == {"train": [], "evaluate": []}
    assert sorted(summary.skipped) == sorted(r.name for r in study.runs())
    assert summary.finished == [] and summary.failed == []
    assert {p: p.stat().st_mtime_ns for p in before} == before  # agent files untouched


def test_rerun_does_only_the_missing_work(copy_of, monkeypatch):
    study = Study.from_dict(tiny_dict(copy_of))
    evaluated, killed, *_ = study.runs()
    # one agent lost its evaluation; another was killed after its first checkpoint
    study.agent_path(evaluated).unlink()
    study.agent_path(killed).unlink()
    shutil.rmtree(killed.run_dir)
    dqn.train(killed.config, callback=lambda row: True)  # stops after the first checkpoint
    assert not (killed.run_dir / "final.pt").exists()
    rows_before = (killed.run_dir / "metrics.csv").read_text().splitlines()
    status = {r.name: sweep.run_status(study, r) for r in study.runs()}
    assert status[evaluated.name].state == "trained"
    assert status[killed.name] == sweep.RunStatus("partial", 16)
    calls = _record(monkeypatch)
    summary = run_sweep(study, jobs=1)
    assert calls["train"] == [killed.name]  # only the killed run trains, and it resumes
    assert sorted(calls["evaluate"]) == sorted([evaluated.name, killed.name])
    assert sorted(summary.finished) == sorted([evaluated.name, killed.name])
    final = torch.load(killed.run_dir / "final.pt", weights_only=True)
    assert final["frames"] == 64
    rows_after = (killed.run_dir / "metrics.csv").read_text().splitlines()
    assert rows_after[: len(rows_before)] == rows_before  # resumed, not restarted
    assert [int(r.split(",")[0]) for r in rows_after[1:]] == [16, 32, 48, 64]
    assert all(sweep.run_status(study, r).state == "done" for r in study.runs())
    res = read_results(copy_of / "results" / "results.json")
    assert len(res.runs) == 4


def test_changed_protocol_redoes_the_evaluation(copy_of):
    study = Study.from_dict(tiny_dict(copy_of, episodes=2))
    assert {sweep.run_status(study, r).state for r in study.runs()} == {"trained"}
    longer = Study.from_dict(tiny_dict(copy_of, overrides={**TINY, "total_frames": 96}))
    assert {sweep.run_status(longer, r) for r in longer.runs()} == {
        sweep.RunStatus("partial", 64)}


def test_run_folder_trained_otherwise_is_left_alone(copy_of, monkeypatch, capsys):
    changed = tiny_dict(copy_of, overrides={**TINY, "lr": 0.5})
    study = Study.from_dict(changed)
    status = sweep.run_status(study, study.runs()[0])
    assert status.state == "conflict" and "lr: 0.001 vs 0.5" in status.detail
    assert "delete the run folder" in status.detail
    calls = _record(monkeypatch)
    summary = run_sweep(study, jobs=1)
    assert calls == {"train": [], "evaluate": []}
    assert sorted(n for n, _ in summary.conflicts) == sorted(r.name for r in study.runs())
    assert all((r.run_dir / "final.pt").exists() for r in study.runs())  # nothing deleted
    path = copy_of / "changed.json"
    path.write_text(json.dumps(changed))
    assert cli.main(["-q", "sweep", str(path)]) == 1
    out = capsys.readouterr().out
    assert "4 in conflict" in out and out.count("conflict: ") == 4


def test_one_failing_run_does_not_stop_the_others(tmp_path, monkeypatch):
    study = Study.from_dict(tiny_dict(tmp_path))
    bad = study.runs()[1].name

    def fake(task):
        if task[1].name == bad:
            raise ValueError("boom")
        return {"run": task[1].name, "state": "evaluated"}

    monkeypatch.setattr(sweep, "_train_and_evaluate", fake)  # forked workers see it too
    summary = run_sweep(study, jobs=2)
    assert summary.failed == [(bad, "ValueError: boom")]
    assert sorted(summary.finished) == sorted(r.name for r in study.runs() if r.name != bad)
    assert json.loads((tmp_path / "results" / "sittings.json").read_text())[0]["failed"] == [bad]


def test_train_parallel_returns_in_order_and_raises(tmp_path, monkeypatch):
    configs = [TrainConfig(seed=s, output_dir=str(tmp_path), **TINY) for s in range(3)]

    def fake(config):
        if config.seed == 1:
            raise ValueError(f"seed {config.seed} failed")
        return Path(config.output.output_dir) / config.name

    monkeypatch.setattr(sweep, "_train_task", fake)
    with pytest.raises(ValueError, match="seed 1 failed"):
        sweep.train_parallel(configs, jobs=2)
    configs = [c for c in configs if c.seed != 1]
    assert sweep.train_parallel(configs, jobs=2) == [tmp_path / c.name for c in configs]


def test_sweep_killed_and_resumed_by_the_command(tmp_path):
    """SIGTERM stops the sweep and its workers; the same command then finishes the study."""
    path = tmp_path / "study.json"
    overrides = {**TINY, "total_frames": 1000, "checkpoint_every_frames": 128,
                 "log_every_frames": 128}
    path.write_text(json.dumps(tiny_dict(tmp_path, methods=["dfa-onehot"], train_seeds=[0],
                                         overrides=overrides)))
    command = [sys.executable, "-m", "torchrl_fl.experiments.cli", "-q", "sweep", str(path),
               "--jobs", "2"]
    proc = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    run_dir = tmp_path / "runs" / "MinAtar-Breakout-v1__dfa-onehot__no-1d-dithering__s0"
    deadline = time.monotonic() + 90
    while not (run_dir / "checkpoint.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    stamp = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    time.sleep(1.5)  # a worker left running would write a checkpoint every 128 frames
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns == stamp
    assert not (run_dir / "final.pt").exists()
    frames = torch.load(run_dir / "checkpoint.pt", weights_only=True)["frames"]
    assert 128 <= frames < 1000
    lines = (run_dir / "metrics.csv").read_text().splitlines()
    done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    assert "1 finished now" in done.stdout and "0 failed" in done.stdout
    assert torch.load(run_dir / "final.pt", weights_only=True)["frames"] == 1000
    kept = [r for r in lines[1:] if int(r.split(",")[0]) <= frames]
    after = (run_dir / "metrics.csv").read_text().splitlines()
    assert after[1: 1 + len(kept)] == kept  # rows up to the checkpoint survived: resumed
    assert (tmp_path / "results" / "agents" / f"{run_dir.name}.json").exists()


# --------------------------------------------------------------------------- claims


def _rows(cells, seeds=(0, 1, 2), interventions=1):
    """Summary rows from {(game, constraint, method, enforcer): (reward, violations)}.

    Each enforcer episode has ``interventions`` interventions in its 100 steps.
    """
    records = []
    for (game, constraint, method, enforcer), (reward, violations) in cells.items():
        for s in seeds:
            jitter = 0.1 * (s - 1)
            records.append(EpisodeRecord(
                f"{game}__{constraint}__{method}__s{s}", game, method, (constraint,), s,
                enforcer, 0, 0, reward + jitter, {constraint: max(0, violations + (s - 1))
                                                  if violations else 0},
                interventions if enforcer else 0, 100, False))
    return aggregate(records)


PAPER_LIKE = {
    "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"],
              "MinAtar/SpaceInvaders-v1": ["no-1d-overactuating"],
              "MinAtar/Seaquest-v1": ["no-2d-dithering"]},
    "methods": list(PAPER_METHODS),
}
VIOLATIONS = {"baseline": 10, "no-augmentation": 6, "action-history": 4, "dfa-embedding": 3,
              "dfa-onehot": 2}


def _paper_like_cells(**changes):
    cells = {}
    for game, constraint in (("MinAtar/Breakout-v1", "no-1d-dithering"),
                             ("MinAtar/SpaceInvaders-v1", "no-1d-overactuating"),
                             ("MinAtar/Seaquest-v1", "no-2d-dithering")):
        for method in PAPER_METHODS:
            reward = {"MinAtar/Breakout-v1": 5.0 if method == "baseline" else 3.0,
                      "MinAtar/SpaceInvaders-v1": 10.0,
                      "MinAtar/Seaquest-v1": 1.0 if method == "baseline" else 2.0}[game]
            cells[(game, constraint, method, False)] = (reward, VIOLATIONS[method])
            bonus = 0.5 if game == "MinAtar/SpaceInvaders-v1" else 0.0
            cells[(game, constraint, method, True)] = (reward + bonus + (
                1.0 if (game, method) == ("MinAtar/Breakout-v1", "baseline") else 0.0), 0)
    cells.update(changes)
    return cells


def test_claims_hold_on_paper_like_numbers(tmp_path):
    study = Study.from_dict(tiny_dict(tmp_path, **PAPER_LIKE))
    verdicts = evaluate_claims(study, _rows(_paper_like_cells()))
    assert [v.verdict for v in verdicts] == ["holds"] * 6
    assert [(v.measured, v.expected) for v in verdicts] == [
        (3, 3), (3, 3), (15, 15), (1, 1), (1, 1), (1, 1)]
    assert "baseline 10.00 ± " in verdicts[0].evidence[0]
    assert "(fewer, clear)" in verdicts[0].evidence[0]
    assert {v.fewest_agents for v in verdicts} == {3}
    fewer_seeds = evaluate_claims(study, _rows(_paper_like_cells(), seeds=(0, 1)))
    assert {v.fewest_agents for v in fewer_seeds} == {2}


def test_claims_fail_where_the_numbers_say_so(tmp_path):
    study = Study.from_dict(tiny_dict(tmp_path, **PAPER_LIKE))
    bo, si, sq = ("MinAtar/Breakout-v1", "no-1d-dithering"), (
        "MinAtar/SpaceInvaders-v1", "no-1d-overactuating"), ("MinAtar/Seaquest-v1",
                                                             "no-2d-dithering")
    cells = _paper_like_cells()
    cells[(*bo, "action-history", False)] = (3.0, 12)  # 1: more violations than baseline
    cells[(*si, "dfa-embedding", False)] = (10.0, 5)  # 2: embedding above action-history
    cells[(*sq, "dfa-onehot", True)] = (2.0, 1)  # 3: a violation with the enforcer
    cells[(*bo, "dfa-onehot", False)] = (9.0, 2)  # 4: beats baseline + enforcer
    for m in PAPER_METHODS:
        cells[(*sq, m, False)] = (0.5 if m != "baseline" else 1.0, VIOLATIONS[m])  # 5
        cells[(*si, m, True)] = (9.0, 0)  # 6: the enforcer lowers reward
    verdicts = {v.number: v.verdict for v in evaluate_claims(study, _rows(cells))}
    assert verdicts == {1: "partly holds", 2: "partly holds", 3: "does not hold",
                        4: "does not hold", 5: "does not hold", 6: "does not hold"}


def _augmented_at_zero():
    """Paper-like cells, with no test violation for any of the three augmented methods."""
    cells = _paper_like_cells()
    for (game, constraint, method, enforcer), (reward, _) in list(cells.items()):
        if method in ("dfa-onehot", "dfa-embedding", "action-history") and not enforcer:
            cells[(game, constraint, method, False)] = (reward, 0)
    return cells


def test_claim_2_cannot_be_told_where_the_ordered_methods_tie(tmp_path):
    study = Study.from_dict(tiny_dict(tmp_path, **PAPER_LIKE))
    cells = _augmented_at_zero()
    claim = evaluate_claims(study, _rows(cells))[1]
    assert (claim.verdict, claim.measured, claim.tied) == ("cannot tell (tied)", 3, 3)
    assert all("no order to test" in line for line in claim.evidence)
    # one panel where the order shows and is reversed: the verdict rests on it alone
    si = ("MinAtar/SpaceInvaders-v1", "no-1d-overactuating")
    cells[(*si, "dfa-onehot", False)] = (10.0, 3)
    cells[(*si, "dfa-embedding", False)] = (10.0, 2)
    claim = evaluate_claims(study, _rows(cells))[1]
    assert (claim.verdict, claim.measured, claim.tied) == ("does not hold", 3, 2)
    assert claim.to_dict()["tied"] == 2


def test_claim_2_ranks_on_the_end_of_training_where_the_test_ties(tmp_path):
    from torchrl_fl.experiments.results import mean_ci

    study = Study.from_dict(tiny_dict(tmp_path, **PAPER_LIKE))
    cells = _augmented_at_zero()
    panels = [(g, c) for g, cs in PAPER_LIKE["games"].items() for c in cs]

    def end_of_training(order):
        return {(g, c, m): (mean_ci([rate, rate + 0.01, rate + 0.02]), mean_ci([1.0, 2.0]))
                for g, c in panels for m, rate in order.items()}

    paper = {"no-augmentation": 0.5, "action-history": 0.3, "dfa-embedding": 0.2,
             "dfa-onehot": 0.1}
    claim = evaluate_claims(study, _rows(cells), end_of_training(paper))[1]
    assert (claim.verdict, claim.measured, claim.tied) == ("holds", 3, 0)
    assert all("per training episode), fewest first: dfa-onehot 0.110 ± " in line
               for line in claim.evidence)
    reversed_ = {**paper, "action-history": 0.1, "dfa-onehot": 0.3}
    reversed_claim = evaluate_claims(study, _rows(cells), end_of_training(reversed_))[1]
    assert reversed_claim.verdict == "does not hold"
    # a cell missing from the training table: the panel stays tied on the test
    partial = {k: v for k, v in end_of_training(paper).items() if k[2] != "dfa-embedding"}
    assert evaluate_claims(study, _rows(cells), partial)[1].verdict == "cannot tell (tied)"


def test_claim_6_cannot_be_told_where_the_enforcer_never_intervened(tmp_path):
    study = Study.from_dict(tiny_dict(tmp_path, **PAPER_LIKE))
    cells = _paper_like_cells()
    si = ("MinAtar/SpaceInvaders-v1", "no-1d-overactuating")
    for m in PAPER_METHODS:  # the same episodes with and without the enforcer
        cells[(*si, m, True)] = cells[(*si, m, False)][0], 0
    claim = evaluate_claims(study, _rows(cells, interventions=0))[5]
    assert (claim.verdict, claim.measured, claim.tied) == ("cannot tell (tied)", 1, 1)
    assert claim.evidence[0].count("never intervened: unchanged") == len(PAPER_METHODS)
    # with interventions, the same equal rewards are an effect of zero: not raised
    claim = evaluate_claims(study, _rows(cells, interventions=1))[5]
    assert (claim.verdict, claim.tied) == ("does not hold", 0)


def test_claims_not_yet_measured_without_their_cells(tmp_path):
    study = Study.from_dict(tiny_dict(tmp_path, **PAPER_LIKE))
    cells = {k: v for k, v in _paper_like_cells().items()
             if not (k[0] == "MinAtar/Breakout-v1" and k[2] == "dfa-embedding")
             and k[0] != "MinAtar/Seaquest-v1"}
    verdicts = evaluate_claims(study, _rows(cells))
    assert [v.verdict for v in verdicts][3:5] == ["not yet measured"] * 2
    assert (verdicts[0].measured, verdicts[0].expected) == (1, 3)  # only Space Invaders
    assert verdicts[0].verdict == "holds"


# --------------------------------------------------------------------------- CLI


def test_cli_sweep_dry_run_and_errors(capsys, finished, tmp_path):
    path = tmp_path / "study.json"
    path.write_text(json.dumps(tiny_dict(finished, train_seeds=[0, 1, 2])))
    assert cli.main(["-q", "sweep", str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == ("6 runs: 4 done, 0 trained, 0 partial, 2 pending; 128 frames left "
                       "to train")
    assert out[4].split()[:2] == ["MinAtar-Breakout-v1__baseline__no-1d-dithering__s2",
                                  "pending"]
    assert not (finished / "runs" / "MinAtar-Breakout-v1__baseline__no-1d-dithering__s2").exists()
    assert cli.main(["-q", "sweep", str(path), "--only-game", "Pong", "--dry-run"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "'Pong'" in err[0] and "torchrl-fl: error" in err[0]
    path.write_text(json.dumps(tiny_dict(finished, methods=["dfa-twohot"])))
    assert cli.main(["-q", "sweep", str(path)]) == 2
    assert "dfa-twohot" in capsys.readouterr().err


def test_cli_sweep_prints_the_verdicts(capsys, copy_of):
    path = copy_of / "study.json"
    path.write_text(json.dumps(tiny_dict(copy_of)))
    assert cli.main(["-q", "sweep", str(path)]) == 0  # every run is done: nothing to train
    out = capsys.readouterr().out
    assert "4 already done, 0 finished now" in out
    claims = json.loads((copy_of / "results" / "claims.json").read_text())["claims"]
    lines = [line for line in out.splitlines() if line.startswith("claim ")]
    assert [line.split()[1] for line in lines] == [f"{c['number']}:" for c in claims]
    assert lines[2].startswith("claim 3: holds ") and lines[2].endswith(claims[2]["claim"])
    assert cli.main(["-q", "sweep", str(path), "--aggregate-only"]) == 0
    assert capsys.readouterr().out.count("claim ") == len(claims)


def test_paper_scale_atari_cell_smoke(capsys, tmp_path):
    """The paper-scale command, on a tiny budget: Nature DQN on ALE Breakout, paper settings."""
    rc = cli.main(["-q", "train", "--preset", "paper-atari", "--game", "ALE/Breakout-v5",
                   "--method", "dfa-onehot", "--constraints", "no-1d-dithering",
                   "--total-frames", "600", "--init-random-frames", "300", "--buffer-size",
                   "1000", "--log", "none", "--no-progress", "--output-dir", str(tmp_path)])
    assert rc == 0, capsys.readouterr().err
    run_dir = tmp_path / "ALE-Breakout-v5__dfa-onehot__no-1d-dithering__s0"
    final = torch.load(run_dir / "final.pt", weights_only=True)
    config = final["config"]
    assert final["frames"] == 600 and final["updates"] == 75  # (600 - 300) / 4
    assert (config["loss"], config["penalty"], config["frame_stack"], config["lr"]) == (
        "l1", -1000.0, 4, 2.5e-4)
    assert config["target_update_frames"] == 10_000 and config["preset"] == "paper-atari"
    first = next(k for k in final["model"] if k.endswith("weight"))
    assert final["model"][first].shape[1] == 4  # 4 stacked 84x84 frames into the Nature CNN


@pytest.mark.parametrize("resumed,start", [
    (0, "Resumed runs: none of the 3 agents was resumed from a checkpoint"),
    (1, "Resumed runs: 1 of the 3 agents was resumed"),
    (2, "Resumed runs: 2 of the 3 agents were resumed")])
def test_resumed_runs_sentence(resumed, start):
    from torchrl_fl.experiments.config import TrainConfig
    from torchrl_fl.experiments.report import _resumed_line

    line = _resumed_line(resumed, 3, TrainConfig())
    assert line.startswith(start)
    assert ("so learning paused" in line) == (resumed > 0)


def test_a_typo_in_an_override_is_reported_under_its_own_key():
    data = {"name": "typo", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"]},
            "methods": ["baseline"], "train_seeds": [0],
            "overrides": {"total_frames": 64, "lrr": 1e-3}}
    with pytest.raises(StudyError) as info:
        Study.from_dict(data, source="s.json")
    assert str(info.value).startswith(
        "s.json: overrides.lrr: 'lrr' is not a TrainConfig field (did you mean 'lr'?)")
    # a bad value is named by the override whose value it is, not by one the message lists
    data["overrides"] = {"total_frames": 64, "num_envs": 4, "frames_per_batch": 10}
    with pytest.raises(StudyError, match=r"^s\.json: overrides\.frames_per_batch: "):
        Study.from_dict(data, source="s.json")


def test_cli_sweep_ends_with_the_results_table(capsys, copy_of):
    from torchrl_fl.experiments.results import format_table

    path = copy_of / "study.json"
    path.write_text(json.dumps(tiny_dict(copy_of)))
    table = format_table(read_results(copy_of / "results" / "results.json").summary())
    for extra in ([], ["--aggregate-only"]):
        assert cli.main(["-q", "sweep", str(path), *extra]) == 0
        out = capsys.readouterr().out
        lines = out.splitlines()
        header = lines.index(table.splitlines()[0])
        assert lines[header:header + 5] == table.splitlines()  # header and 4 rows, as run's
        assert [line.split()[1:3] for line in lines[header + 1:header + 5]] == [
            ["baseline", "off"], ["baseline", "on"], ["dfa-onehot", "off"], ["dfa-onehot", "on"]]


@pytest.mark.parametrize("algo,acting", [("dqn", "epsilon-greedy"),
                                         ("ppo", "actions sampled from the policy")])
def test_curves_title_fits_in_the_figure(copy_of, algo, acting):
    dqn = Study.from_dict(tiny_dict(copy_of))
    study = Study.from_dict(tiny_dict(copy_of, overrides={**TINY, "algo": algo}))
    for ours, run in zip(dqn.runs(), study.runs(), strict=True):  # the same curves, renamed
        study.curve_path(run).write_bytes(dqn.curve_path(ours).read_bytes())
    fig = sweep._curves_figure(study, "MinAtar/Breakout-v1")
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    title = fig.get_suptitle()
    box = fig._suptitle.get_window_extent(canvas.get_renderer())
    assert 0 <= box.x0 and box.x1 <= fig.bbox.width, (box, fig.bbox)  # not cut at an edge
    assert acting in " ".join(title.split())
