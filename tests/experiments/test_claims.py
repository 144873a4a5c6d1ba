"""The claims registry, the study's ``"claims"`` list, and the committed study's report."""

from __future__ import annotations

import ast
import json
import re
import shutil
from pathlib import Path

import pytest

from torchrl_fl.experiments import claims as claims_module
from torchrl_fl.experiments.claims import (
    CLAIMS,
    Claim,
    ClaimContext,
    Outcome,
    evaluate_claims,
    register_claim,
)
from torchrl_fl.experiments.methods import REGISTRY
from torchrl_fl.experiments.report import render_report
from torchrl_fl.experiments.results import EpisodeRecord, aggregate
from torchrl_fl.experiments.study import Study, StudyError, load_study

ROOT = Path(__file__).resolve().parents[2]
STUDY = {"name": "x", "games": {"MinAtar/Breakout-v1": ["no-1d-dithering"],
                                "MinAtar/Seaquest-v1": ["no-2d-dithering"]},
         "methods": ["baseline", "dfa-onehot"], "train_seeds": [0],
         "results_dir": "/nonexistent/results", "runs_dir": "/nonexistent/runs"}


def _rows(rewards: dict[tuple[str, str, str], float]):
    """Summary rows with one agent per (game, constraint, method), enforcer off, no violation."""
    return aggregate([EpisodeRecord(f"{g}__{m}", g, m, (c,), 0, False, 0, 0, r, {c: 0}, 0, 10,
                                    False) for (g, c, m), r in rewards.items()])


def _above(claim: Claim, ctx: ClaimContext, panels: list[tuple[str, str]]) -> Outcome:
    """Holds on a panel where every method's mean reward is above ``params["threshold"]``."""
    results = []
    for game, c in panels:
        got = [ctx.get(game, c, m, False) for m in ctx.study.methods]
        if any(r is None for r in got):
            continue
        results.append(all(r.reward.mean > claim.params["threshold"] for r in got))
    verdict = ("not yet measured" if not results else "holds" if all(results) else
               "does not hold" if not any(results) else "partly holds")
    return Outcome(verdict, tuple(f"{x}" for x in results), len(results), len(panels), 1)


@pytest.fixture
def reward_claim():
    """A claim registered for one test only: every method earns above a threshold."""
    claim = register_claim(Claim(
        name="test-reward-above", statement="Every method earns more than 1.",
        rule="Per Seaquest panel, every method's mean reward against 1.", judge=_above,
        game="Seaquest", params={"threshold": 1.0}))
    yield claim
    del CLAIMS[claim.name]


def test_a_registered_claim_is_judged_where_a_study_names_it(reward_claim):
    study = Study.from_dict({**STUDY, "claims": ["enforcer-zero-violations",
                                                 "test-reward-above"]})
    sq = ("MinAtar/Seaquest-v1", "no-2d-dithering")
    rows = _rows({(*sq, "baseline"): 2.0, (*sq, "dfa-onehot"): 3.0})
    verdicts = evaluate_claims(study, rows)
    assert [(v.number, v.name) for v in verdicts] == [(1, "enforcer-zero-violations"),
                                                      (2, "test-reward-above")]
    assert (verdicts[1].claim, verdicts[1].verdict) == ("Every method earns more than 1.",
                                                        "holds")
    assert (verdicts[1].measured, verdicts[1].expected) == (1, 1)  # only the Seaquest panel
    low = evaluate_claims(study, _rows({(*sq, "baseline"): 0.5, (*sq, "dfa-onehot"): 3.0}))
    assert low[1].verdict == "does not hold"
    text = render_report(study, [], rows, verdicts, {}, {}, {})
    assert "**Claim 2.** Every method earns more than 1." in text
    assert "Verdict: **holds** (measured on 1 of 1 panels)" in text


def test_a_study_without_claims_judges_none():
    study = Study.from_dict(STUDY)
    assert study.claims == () and evaluate_claims(study, []) == []
    assert "**Claim" not in render_report(study, [], [], [], {}, {}, {})


def test_a_study_naming_an_unknown_claim_is_refused_with_the_known_ones():
    with pytest.raises(StudyError, match="unknown claim 'sky-is-green'") as err:
        Study.from_dict({**STUDY, "claims": ["enforcer-zero-violations", "sky-is-green"]})
    assert all(repr(name) in str(err.value) for name in CLAIMS)
    with pytest.raises(StudyError, match="twice"):
        Study.from_dict({**STUDY, "claims": ["enforcer-zero-violations"] * 2})
    with pytest.raises(StudyError, match="list of claim names"):
        Study.from_dict({**STUDY, "claims": "enforcer-zero-violations"})


def test_a_claim_name_is_registered_once(reward_claim):
    with pytest.raises(ValueError, match="test-reward-above"):
        register_claim(reward_claim)


def test_the_paper_study_names_the_six_claims_in_the_paper_order():
    study = load_study(ROOT / "studies" / "minatar.json")
    assert len(study.claims) == 6 and set(study.claims) <= set(CLAIMS)
    statements = [CLAIMS[n].statement for n in study.claims]
    assert statements[2] == "With the enforcer, violations are zero."
    assert statements[3].startswith("In Breakout,")


def _literals(path: Path) -> set[str]:
    return {n.value for n in ast.walk(ast.parse(path.read_text()))
            if isinstance(n, ast.Constant) and isinstance(n.value, str)}


def test_generic_code_names_no_method_and_no_game():
    """Method names come from experiments/methods.py; games from the study or a claim."""
    package = ROOT / "torchrl_fl" / "experiments"
    for path in sorted(package.rglob("*.py")):
        if path.name != "methods.py":
            assert not _literals(path) & set(REGISTRY), path.name
    games = re.compile(r"Breakout|Seaquest|SpaceInvaders|Space Invaders")
    for name in ("report.py", "sweep.py", "study.py"):
        assert not [s for s in _literals(package / name) if games.search(s)
                    and "\n" not in s], name  # one-line strings: docstrings show examples
    # the judges read every game and method from their claim's declaration
    for judge in {c.judge for c in CLAIMS.values()}:
        source = ast.get_source_segment(Path(claims_module.__file__).read_text(),
                                        _function_node(judge.__name__))
        assert not games.search(source) and not any(f'"{m}"' in source for m in REGISTRY)


def _function_node(name: str) -> ast.FunctionDef:
    tree = ast.parse(Path(claims_module.__file__).read_text())
    return next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == name)


# --------------------------------------------------------------------------- byte for byte

_STAMPED = {  # file -> the line holding the time it was written (the only line that differs)
    "claims.json": re.compile(r'^  "updated": "[^"]+"$', re.M),
    "report.rst": re.compile(r"^\*Generated from (\d+) agent files on [^*]+\.\*$", re.M),
    "results.json": re.compile(r'^ "created": "[^"]+",$', re.M),
}


def _unstamped(name: str, data: bytes) -> bytes:
    pattern = _STAMPED.get(name)
    if pattern is None:
        return data
    text, n = pattern.subn("<time>", data.decode("utf-8"))
    assert n == 1, f"{name}: expected one time stamp, found {n}"
    return text.encode("utf-8")


def test_the_committed_study_is_regenerated_byte_for_byte(tmp_path):
    """Aggregating the committed agent files again writes the committed files (times aside)."""
    from torchrl_fl.experiments.sweep import aggregate_study

    committed = ROOT / "results" / "minatar"
    results = tmp_path / "results" / "minatar"
    shutil.copytree(committed, results)
    data = json.loads((ROOT / "studies" / "minatar.json").read_text())
    (tmp_path / "docs").mkdir()  # figure paths in the report are relative to the docs folder
    study = Study.from_dict({**data, "results_dir": str(results),
                             "docs_dir": str(tmp_path / "docs"),
                             "runs_dir": str(tmp_path / "runs")})
    for path in results.rglob("*"):
        if path.is_file() and path.parent.name not in ("agents", "curves") \
                and path.name != "sittings.json":
            path.unlink()  # everything the aggregation writes from them is written again
    aggregate_study(study)
    want = sorted(p.relative_to(committed) for p in committed.rglob("*") if p.is_file())
    got = sorted(p.relative_to(results) for p in results.rglob("*") if p.is_file())
    assert got == want
    for rel in want:
        a, b = (committed / rel).read_bytes(), (results / rel).read_bytes()
        assert _unstamped(rel.name, a) == _unstamped(rel.name, b), str(rel)
