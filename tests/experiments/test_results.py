from __future__ import annotations

import csv
import json
import math
import os

import pytest

from torchrl_fl.experiments import results as R
from torchrl_fl.experiments.results import (
    EpisodeRecord,
    Results,
    ResultsError,
    aggregate,
    format_table,
    mean_ci,
    read_results,
    t_cdf,
    t_quantile,
    write_episodes_csv,
    write_results,
    write_summary_csv,
)

# Two-sided 95% critical values of Student's t (standard tables).
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 9: 2.262, 10: 2.228, 29: 2.045,
         100: 1.984}


@pytest.mark.parametrize("df,expected", sorted(T_975.items()))
def test_t_quantile_table(df, expected):
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=5e-4)


def test_t_quantile_other_levels_and_limits():
    assert t_quantile(0.995, 4) == pytest.approx(4.604, abs=5e-4)
    assert t_quantile(0.95, 10) == pytest.approx(1.812, abs=5e-4)
    assert t_quantile(0.975, 10**6) == pytest.approx(1.95996, abs=1e-4)
    assert t_quantile(0.5, 3) == 0.0
    assert t_quantile(0.025, 4) == pytest.approx(-t_quantile(0.975, 4), abs=1e-12)


@pytest.mark.parametrize("t", [-30.0, -2.5, -0.3, 0.0, 0.7, 4.0, 100.0])
def test_t_cdf_closed_forms(t):
    # df=1 is Cauchy, df=2 has a closed form too.
    assert t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-12)
    assert t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(2 + t * t)), abs=1e-12)


@pytest.mark.parametrize("p", [0.6, 0.9, 0.975, 0.999])
@pytest.mark.parametrize("df", [1, 2.5, 7, 50])
def test_t_quantile_inverts_cdf(p, df):
    assert t_cdf(t_quantile(p, df), df) == pytest.approx(p, abs=1e-10)


@pytest.mark.parametrize("p,df", [(0.0, 3), (1.0, 3), (1.5, 3), (0.9, 0), (0.9, -1),
                                  (0.9, math.inf)])
def test_t_quantile_rejects_bad_input(p, df):
    with pytest.raises(ValueError, match="got"):
        t_quantile(p, df)


def test_mean_ci_values():
    m = mean_ci([1, 2, 3, 4, 5])
    assert m.mean == 3.0 and m.n == 5
    # s = sqrt(2.5); half width = t_{.975,4} * s / sqrt(5)
    assert m.ci == pytest.approx(2.776445 * math.sqrt(2.5) / math.sqrt(5), rel=1e-6)
    assert (m.low, m.high) == pytest.approx((3 - m.ci, 3 + m.ci))
    m90 = mean_ci([1, 2, 3, 4, 5], confidence=0.9)
    assert m90.ci == pytest.approx(2.131847 * math.sqrt(0.5), rel=1e-6)
    assert mean_ci([7.0, 7.0, 7.0]).ci == 0.0


def test_mean_ci_small_samples_and_bad_confidence():
    one = mean_ci([4.0])
    assert one.mean == 4.0 and math.isnan(one.ci) and one.n == 1
    empty = mean_ci([])
    assert math.isnan(empty.mean) and empty.n == 0
    with pytest.raises(ValueError, match="confidence"):
        mean_ci([1, 2], confidence=1.0)


def rec(run, seed, reward, violations, *, enforcer=False, method="baseline", steps=10,
        interventions=0, episode=0, test_seed=0, truncated=False, constraints=("a", "b")):
    return EpisodeRecord(run=run, game="G", method=method, constraints=constraints,
                         train_seed=seed, enforcer=enforcer, test_seed=test_seed,
                         episode=episode, reward=reward, violations=violations,
                         interventions=interventions, steps=steps, truncated=truncated)


def test_aggregate_means_per_agent_first():
    # Agent r0 played one episode, r1 three: per-agent means (10 and 0) average to 5,
    # whereas pooling the episodes would give 2.5.
    records = [rec("r0", 0, 10.0, {"a": 4, "b": 0}, steps=20, interventions=0)]
    records += [rec("r1", 1, 0.0, {"a": 0, "b": 3}, steps=10, interventions=0, episode=e)
                for e in range(3)]
    (row,) = aggregate(records)
    assert (row.n_agents, row.n_episodes) == (2, 4)
    assert row.reward.mean == pytest.approx(5.0)
    # two agents -> df = 1: ci = 12.706 * sd / sqrt(2), sd of (10, 0) = sqrt(50)
    assert row.reward.ci == pytest.approx(12.7062 * math.sqrt(50) / math.sqrt(2), rel=1e-4)
    assert row.violations["a"].mean == pytest.approx(2.0)
    assert row.violations["b"].mean == pytest.approx(1.5)
    assert row.violations_total.mean == pytest.approx(3.5)
    assert row.steps.mean == pytest.approx(15.0)


def test_aggregate_splits_cells_and_intervention_rate():
    records = [
        rec("r0", 0, 1.0, {"a": 1, "b": 0}, enforcer=False),
        rec("r0", 0, 2.0, {"a": 0, "b": 0}, enforcer=True, steps=10, interventions=1),
        rec("r0", 0, 2.0, {"a": 0, "b": 0}, enforcer=True, steps=30, interventions=3,
            episode=1, truncated=True),
        rec("r1", 1, 4.0, {"a": 0, "b": 0}, enforcer=True, steps=50, interventions=0),
        rec("m0", 0, 9.0, {"a": 0, "b": 0}, method="dfa-onehot", enforcer=True),
    ]
    rows = aggregate(records)
    keys = [(r.method, r.enforcer) for r in rows]
    assert keys == [("baseline", False), ("baseline", True), ("dfa-onehot", True)]
    on = rows[1]
    # r0: 4 interventions / 40 steps = 0.1; r1: 0 -> mean 0.05
    assert on.intervention_rate.mean == pytest.approx(0.05)
    assert on.reward.mean == pytest.approx(3.0)
    assert on.truncated_fraction == pytest.approx(0.25)  # r0 half truncated, r1 none
    assert rows[0].violations["a"].n == 1 and math.isnan(rows[0].violations["a"].ci)


def test_aggregate_rejects_run_with_two_seeds():
    with pytest.raises(ResultsError, match="r0"):
        aggregate([rec("r0", 0, 1.0, {"a": 0, "b": 0}), rec("r0", 1, 1.0, {"a": 0, "b": 0})])


def test_format_table_lists_every_row():
    records = [rec("r0", 0, 1.0, {"a": 1, "b": 0}), rec("r1", 1, 3.0, {"a": 3, "b": 0}),
               rec("r0", 0, 2.0, {"a": 0, "b": 0}, enforcer=True, interventions=5)]
    lines = format_table(aggregate(records)).splitlines()
    assert len(lines) == 3 and lines[0].split()[:3] == ["game", "method", "enforcer"]
    assert "2.00 +- 12.71" in lines[1]  # mean 2, ci = 12.706 * sqrt(2) / sqrt(2)
    assert "50.0%" in lines[2]


def make_results():
    records = [rec("r0", 0, 1.0, {"a": 1, "b": 2}), rec("r1", 1, 3.0, {"a": 3, "b": 0})]
    runs = [{"run": "r0", "run_dir": "/x/r0", "config": {"game": "G", "lr": 1e-3}},
            {"run": "r1", "run_dir": "/x/r1", "config": {"game": "G", "lr": 1e-3}}]
    return Results(records, runs=runs, protocol={"episodes": 1, "test_seeds": [0]})


def test_results_json_round_trip(tmp_path):
    res = make_results()
    path = write_results(res, tmp_path / "sub" / "results.json")
    raw = json.loads(path.read_text())
    assert raw["schema"] == R.SCHEMA
    assert raw["runs"][0]["config"]["lr"] == 1e-3
    for pkg in ("torch", "torchrl", "tensordict", "torchrl_fl", "python"):
        assert pkg in raw["versions"]
    assert raw["summary"][0]["reward"]["mean"] == 2.0
    assert raw["summary"][0]["violations"]["b"]["mean"] == 1.0
    back = read_results(path)
    assert back.episodes == res.episodes
    assert back.runs == res.runs and back.protocol == res.protocol
    assert back.summary() == res.summary()


def test_results_json_single_agent_ci_is_null(tmp_path):
    path = write_results(Results([rec("r0", 0, 1.0, {"a": 0, "b": 0})]), tmp_path / "r.json")
    raw = json.loads(path.read_text())  # strict JSON: no NaN literal
    assert "NaN" not in path.read_text()
    assert raw["summary"][0]["reward"] == {"mean": 1.0, "ci95": None, "n": 1}
    assert math.isnan(read_results(path).summary()[0].reward.ci)


def test_read_results_errors(tmp_path):
    with pytest.raises(ResultsError, match="does not exist"):
        read_results(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ResultsError, match="not valid JSON"):
        read_results(bad)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"schema": "something/else"}))
    with pytest.raises(ResultsError, match="something/else"):
        read_results(other)


@pytest.mark.parametrize("damage", ["missing", "wrong-type", "not-a-list", "folder"])
def test_damaged_results_file_names_the_file(tmp_path, damage):
    path = write_results(make_results(), tmp_path / "results.json")
    doc = json.loads(path.read_text())
    if damage == "missing":
        del doc["episodes"][0]["reward"]
    elif damage == "wrong-type":
        doc["episodes"][0]["violations"] = None
    elif damage == "not-a-list":
        doc["episodes"] = {"0": doc["episodes"][0]}
    if damage == "folder":
        path.unlink()
        path.mkdir()
    else:
        path.write_text(json.dumps(doc))
    with pytest.raises(ResultsError) as info:
        read_results(path)
    assert repr(str(path)) in str(info.value)


@pytest.mark.parametrize("fail_at", ["fsync", "replace", "write"])
def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch, fail_at):
    path = tmp_path / "results.json"
    write_results(make_results(), path)
    before = path.read_bytes()

    class Boom(Exception):
        pass

    def boom(*args, **kwargs):
        raise Boom

    if fail_at == "write":
        # Fail half-way through writing the bytes to the temporary file.
        real_fdopen = os.fdopen

        def fdopen(fd, mode):
            f = real_fdopen(fd, mode)
            real_write = f.write

            class Half:
                def __getattr__(self, name):
                    return getattr(f, name)

                def __enter__(self):
                    return self

                def __exit__(self, *exc):
                    f.close()

                def write(self, data):
                    real_write(data[: len(data) // 2])
                    f.flush()
                    raise Boom

            return Half()

        monkeypatch.setattr(os, "fdopen", fdopen)
    else:
        monkeypatch.setattr(os, fail_at, boom)
    bigger = make_results()
    bigger.episodes = bigger.episodes * 50
    with pytest.raises(Boom):
        write_results(bigger, path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    with pytest.raises(Boom):
        monkeypatch.setattr(os, "replace", boom)
        write_results(bigger, tmp_path / "new.json")
    assert not (tmp_path / "new.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_csv_files(tmp_path):
    res = make_results()
    rows = res.summary()
    with open(write_summary_csv(rows, tmp_path / "summary.csv"), newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 1
    assert float(table[0]["reward_mean"]) == 2.0
    assert float(table[0]["violations[a]_mean"]) == 2.0
    assert float(table[0]["violations[b]_mean"]) == 1.0
    assert table[0]["constraints"] == "a+b" and table[0]["enforcer"] == "False"
    with open(write_episodes_csv(res.episodes, tmp_path / "episodes.csv"), newline="") as f:
        eps = list(csv.DictReader(f))
    assert [e["violations[b]"] for e in eps] == ["2", "0"]
    assert [e["run"] for e in eps] == ["r0", "r1"]


def test_single_agent_has_no_interval_in_the_tables(tmp_path):
    rows = aggregate([rec("r0", 0, 3.0, {"a": 1}, constraints=("a",))])
    line = format_table(rows).splitlines()[1]
    assert "nan" not in line and line.count("(n=1)") == 2  # reward and violations
    with open(write_summary_csv(rows, tmp_path / "summary.csv"), newline="") as f:
        [row] = list(csv.DictReader(f))
    assert row["n_agents"] == "1" and row["reward_ci95"] == "" and row["reward_mean"] == "3.0"


def test_format_table_has_a_column_per_constraint_when_several():
    records = [rec("r0", 0, 1.0, {"a": 1, "b": 2}), rec("r1", 1, 1.0, {"a": 3, "b": 4})]
    header, row = format_table(aggregate(records)).splitlines()
    assert header.split() == ["game", "method", "enforcer", "agents", "reward", "violations",
                              "a", "b", "intervention", "truncated"]
    assert "5.00 +-" in row and "2.00 +-" in row and "3.00 +-" in row


def _agent(run, algo, seed, reward, enforcer=False):
    return EpisodeRecord(run, "G", "baseline", ("c",), seed, enforcer, 0, 0, reward, {"c": 1},
                         0, 10, False, algo=algo)


def test_a_ppo_and_a_dqn_baseline_are_two_rows():
    recs = [_agent("dqn-run", "dqn", 0, 1.0), _agent("ppo-run", "ppo", 0, 3.0)]
    rows = aggregate(recs)
    assert [(r.algo, r.method, r.n_agents, r.reward.mean) for r in rows] == [
        ("dqn", "baseline", 1, 1.0), ("ppo", "baseline", 1, 3.0)]
    lines = format_table(rows).splitlines()
    assert lines[0].split()[:4] == ["game", "algo", "method", "enforcer"]
    assert [line.split()[:5] for line in lines[1:]] == [
        ["G", "dqn", "baseline", "off", "1"], ["G", "ppo", "baseline", "off", "1"]]
    assert [r.to_flat()["algo"] for r in rows] == ["dqn", "ppo"]
    # DQN alone: the table the paper's study has always printed, without the column
    assert "algo" not in format_table(aggregate(recs[:1])).splitlines()[0]


def test_records_without_algo_take_their_runs_recipe():
    recs = [_agent("dqn-run", "dqn", 0, 1.0), _agent("ppo-run", "ppo", 0, 3.0)]
    doc = Results(recs, runs=[{"run": "dqn-run", "config": {}},
                              {"run": "ppo-run", "config": {"algo": "ppo"}}]).to_dict()
    for e in doc["episodes"]:
        del e["algo"]  # as written before records held the recipe
    assert [e.algo for e in Results.from_dict(doc).episodes] == ["dqn", "ppo"]


def test_claims_refuse_two_recipes_in_one_cell():
    from torchrl_fl.experiments.claims import row_table

    rows = aggregate([_agent("dqn-run", "dqn", 0, 1.0), _agent("ppo-run", "ppo", 0, 3.0)])
    with pytest.raises(R.TorchrlFLError, match=r"G, c, baseline \(algo 'dqn' and 'ppo'\)"):
        row_table(rows)
    assert list(row_table(rows[:1])) == [("G", "c", "baseline", False)]
