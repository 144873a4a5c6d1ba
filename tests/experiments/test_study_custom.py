"""Study files over any discrete Gymnasium env: action names and ``NAME=PATTERN`` regexes.

Every bad entry is a :class:`StudyError` naming the file, the key and what was
expected, raised by :func:`load_study` (and one line from ``torchrl-fl sweep``)
before anything is trained; a good one expands into runs whose configs carry the
actions and the pattern and whose names use the constraint's name. A tiny real
CartPole sweep trains two agents, and its agent files, tables and report name the
custom constraint; each trained agent, loaded and rolled out on a plain
gymnasium CartPole with the enforcer, never completes a prohibited sequence (a
plain-Python ``re`` replay of its actions), while without it the same agent does.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import gymnasium
import pytest

from torchrl_fl.experiments.cli import main
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.load import load_agent
from torchrl_fl.experiments.study import Study, StudyError, load_study
from torchrl_fl.experiments.sweep import run_sweep

pytestmark = pytest.mark.usefixtures("restore_cli_state")

#: Three equal actions in a row are prohibited: a greedy agent that repeats one
#: action violates it at its third step, random actions within a few steps.
SAME = "same=.* (left left left|right right right)"
CARTPOLE = {"actions": ["left", "right"], "constraints": [SAME]}
TINY = {"total_frames": 128, "init_random_frames": 64, "batch_size": 8, "num_envs": 1,
        "frames_per_batch": 16, "log": "none", "log_every_frames": 64,
        "checkpoint_every_frames": 128}


def study_dict(base: Path, **changes) -> dict:
    d = {"name": "custom", "games": {"CartPole-v1": CARTPOLE},
         "methods": ["baseline", "dfa-onehot"], "train_seeds": [0], "test_seeds": [0],
         "episodes": 4, "max_steps": 60, "eval_epsilon": 1.0, "overrides": dict(TINY),
         "runs_dir": str(base / "runs"), "results_dir": str(base / "results"),
         "docs_dir": str(base)}
    d.update(changes)
    return d


def cartpole(**game) -> dict:
    return {"games": {"CartPole-v1": game}}


BAD = [
    ({"games": {"CartPole-v1": ["lr=.* left right"]}},
     ["games['CartPole-v1']", "Cannot read the action meanings", "2 action names",
      '"actions"']),
    (cartpole(actions=["l", "r", "x"], constraints=["lr=.* l r"]),
     ["games['CartPole-v1'].actions", "names 3 actions", "has 2"]),
    (cartpole(actions="l,r", constraints=["lr=.* l r"]),
     ["games['CartPole-v1'].actions", "'l,r'", "list of action names"]),
    (cartpole(actions=["l", "a b"], constraints=["lr=.* l"]),
     ["games['CartPole-v1'].actions", "'a b'"]),
    (cartpole(actions=["l", "r"], constraints=["lr=.* (l r"]),
     ["Constraint 'lr'", f"position {len('.* (l r')}"]),
    (cartpole(actions=["l", "r"], constraints=["lr=.* (left r){2}"]),
     ["Constraint 'lr'", "Unknown symbol 'left'", "['l', 'r']"]),
    (cartpole(actions=["l", "r"], constraints=["lr=.* l r", "lr=.* r l"]),
     ["'lr' more than once", "distinct"]),
    (cartpole(actions=["l", "r"], constraints=["all=l|r"]),
     ["Constraint 'all' ('l|r') allows no action"]),
    (cartpole(actions=["l", "r"], constraints=["e=(l r)*"]), ["matches the empty word"]),
    (cartpole(actions=["l", "r"], constraints=["no-1d-dithering=.* l"]),
     ["named like the preset 'no-1d-dithering'"]),
    (cartpole(actions=["l", "r"], constraints=["a b=.* l"]), ["'a b'", "plain name"]),
    (cartpole(actions=["l", "r"], constraints=["x="]), ["empty pattern"]),
    (cartpole(actions=["l", "r"], constraints=["no-wiggling"]),
     ["unknown name 'no-wiggling'", "NAME=PATTERN"]),
    (cartpole(actions=["l", "r"], constraints=["no-2d-dithering"]), ["no-2d-dithering"]),
    (cartpole(actions=["l", "r"], constraints=["breakout-no-moving-away"]),
     ["state-conditioned", "'CartPole-v1'"]),
    (cartpole(actions=["l", "r"], constraints=[]), ["non-empty list of constraints"]),
    (cartpole(actions=["l", "r"]), ["missing key 'constraints'"]),
    (cartpole(actions=["l", "r"], constraint=["lr=.* l r"]),
     ["games['CartPole-v1'].constraint", "unknown key 'constraint'"]),
    ({"games": {"MinAtar/Breakout-v1": ["lr=.* l q"]}},
     ["games['MinAtar/Breakout-v1']", "Unknown symbol 'q'", "['n', 'l', 'r']"]),
    ({"games": {"Pendulum-v1": ["lr=.* l"]}}, ["'Pendulum-v1' has actions Box", "Discrete"]),
    ({"games": {"NoSuchEnv-v0": ["lr=.* l"]}}, ["'NoSuchEnv-v0'", "registered"]),
    ({"games": {"HalfCheetah-v5": ["lr=.* l"]}}, ["Box actions", "presets"]),
    ({"games": {"HalfCheetah-v5": {"actions": ["a", "b"],
                                   "constraints": ["halfcheetah-dithering"]}}},
     ["games['HalfCheetah-v5'].actions", "Box actions"]),
    ({"overrides": {**TINY, "actions": ["left", "right"]}},
     ["overrides.actions", "set by the sweep"]),
]


@pytest.mark.parametrize(("change", "words"), BAD, ids=[w[0] for _, w in BAD])
def test_a_bad_game_entry_is_a_clear_error_before_any_run(tmp_path, change, words):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(study_dict(tmp_path, **change)))
    with pytest.raises(StudyError) as info:
        load_study(path)
    message = str(info.value)
    assert message.startswith(f"{path}: games[") or message.startswith(f"{path}: overrides.")
    assert "expected" in message or "must" in message or "use" in message, message
    for word in words:
        assert word in message, (word, message)


@pytest.mark.parametrize(("change", "words"), [BAD[1], BAD[5], BAD[6]])
def test_the_sweep_command_refuses_in_one_line_and_writes_nothing(tmp_path, capsys, change,
                                                                  words):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(study_dict(tmp_path, **change)))
    rc = main(["sweep", str(path), "--dry-run"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and err.count("\n") == 1, err
    assert all(word in err for word in words), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


def test_runs_carry_the_actions_and_patterns_and_are_named_by_the_constraints(tmp_path):
    data = study_dict(tmp_path, games={
        "CartPole-v1": {"actions": ["left", "right"], "constraints": [SAME, "lr=.* left right"]},
        "MinAtar/Breakout-v1": ["no-1d-dithering", "nd=.* (l r){2}"],
        "MinAtar/Seaquest-v1": {"constraints": ["no-2d-dithering"]}})
    path = tmp_path / "s.json"
    path.write_text(json.dumps(data))
    study = load_study(path)
    assert study.games == {"CartPole-v1": ("same", "lr"),
                           "MinAtar/Breakout-v1": ("no-1d-dithering", "nd"),
                           "MinAtar/Seaquest-v1": ("no-2d-dithering",)}
    assert study.actions == {"CartPole-v1": ("left", "right")}
    runs = study.runs()
    assert len(runs) == 5 * 2
    for run in runs:
        game, name = run.cell.game, run.cell.constraint
        # the entry as written in the study file: the preset name, or NAME=PATTERN
        entries = data["games"][game]
        entries = entries["constraints"] if isinstance(entries, dict) else entries
        written, = [e for e in entries if e.split("=", 1)[0] == name]
        assert run.config.constraints == (written,)
        assert run.config.actions == (("left", "right") if game == "CartPole-v1" else None)
        assert run.name == f"{game.replace('/', '-')}__{run.cell.method}__{name}__s0"
        assert run.cell.panel == f"{game.replace('/', '-')}__{name}"
        # the run's config, as its config.json stores it, reads back the same
        again = TrainConfig.from_dict(json.loads(json.dumps(run.config.to_dict())))
        assert again == run.config and again.name == run.name
    # the same file read twice gives the same runs (nothing depends on the reading)
    assert [r.config for r in load_study(path).runs()] == [r.config for r in runs]


def test_a_study_of_named_actions_with_a_meanings_env_checks_the_count(tmp_path):
    """A MinAtar game may rename its actions; the regex is then over the new names."""
    study = Study.from_dict(study_dict(tmp_path, games={"MinAtar/Breakout-v1": {
        "actions": ["stay", "west", "east"], "constraints": ["we=.* (west east){2}"]}}))
    run = study.runs()[0]
    assert run.config.actions == ("stay", "west", "east")
    assert run.config.constraints == ("we=.* (west east){2}",)
    with pytest.raises(StudyError, match=r"Unknown symbol 'l'.*'stay', 'west', 'east'"):
        Study.from_dict(study_dict(tmp_path, games={"MinAtar/Breakout-v1": {
            "actions": ["stay", "west", "east"], "constraints": ["lr=.* l r"]}}))


def test_actions_that_share_a_name_are_one_symbol_as_on_the_command_line(tmp_path):
    """Acrobot's torques -1, 0, +1 as push, rest, push: the constraint counts pushes."""
    from torchrl_fl.experiments.envs import make_constraints

    study = Study.from_dict(study_dict(tmp_path, games={"Acrobot-v1": {
        "actions": ["push", "rest", "push"], "constraints": ["p3=.* push push push"]}}))
    run = study.runs()[0]
    assert run.config.actions == ("push", "rest", "push")
    (constraint,) = make_constraints(run.config.game, run.config.constraints, penalty=0.0,
                                     reset="partial", actions=run.config.actions)
    ids = constraint.alphabet.symbol_ids.tolist()
    assert ids[0] == ids[2] != ids[1]
    # each direction of push counts: two pushes of either sign, then a third of either, violates
    dfa, symbol = constraint.dfa, constraint.alphabet.symbol_of
    for actions in ((0, 2, 0), (2, 2, 2), (0, 0, 2)):
        state = dfa.start
        for action in actions[:2]:
            state = dfa.step(state, symbol(action))
            assert state not in dfa.accepting
        assert dfa.step(state, symbol(actions[2])) in dfa.accepting
        assert dfa.step(state, symbol(1)) not in dfa.accepting  # a rest breaks the run


def test_dry_run_lists_the_runs_by_constraint_name(tmp_path, capsys):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(study_dict(tmp_path)))
    rc = main(["sweep", str(path), "--dry-run"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    names = [line.split()[0] for line in out.splitlines()[:2]]
    assert names == ["CartPole-v1__baseline__same__s0", "CartPole-v1__dfa-onehot__same__s0"]
    assert "2 pending" in out and not (tmp_path / "runs").exists()


def _violations(actions: list[int], pattern: str) -> int:
    """Steps at which the actions so far fullmatch ``pattern`` (Python ``re``, symbols L/R)."""
    word = "".join("LR"[a] for a in actions)
    return sum(re.fullmatch(pattern, word[:t]) is not None for t in range(1, len(word) + 1))


def _rollout(agent, episodes: int, steps: int) -> list[list[int]]:
    env = gymnasium.make("CartPole-v1")
    out = []
    for seed in range(episodes):
        observation, _ = env.reset(seed=seed)
        taken = []
        for t in range(steps):
            action = agent.act(observation, episode_start=t == 0)
            taken.append(action)
            observation, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        out.append(taken)
    env.close()
    return out


def test_a_tiny_cartpole_sweep_names_the_custom_constraint_and_enforces_it(tmp_path):
    study = Study.from_dict(study_dict(tmp_path))
    summary = run_sweep(study, jobs=1)
    assert summary.failed == [] and len(summary.finished) == 2
    results = tmp_path / "results"
    files = sorted((results / "agents").glob("*.json"))
    assert [f.name for f in files] == ["CartPole-v1__baseline__same__s0.json",
                                       "CartPole-v1__dfa-onehot__same__s0.json"]
    for f in files:
        doc = json.loads(f.read_text())
        saved = doc["results"]["runs"][0]["config"]
        assert saved["constraints"] == [SAME] and saved["actions"] == ["left", "right"]
        episodes = doc["results"]["episodes"]
        on = [e["violations"] for e in episodes if e["enforcer"]]
        off = [e["violations"] for e in episodes if not e["enforcer"]]
        assert len(on) == len(off) == 4
        assert on == [{"same": 0}] * 4
        assert sum(v["same"] for v in off) > 0  # random actions violate it without the enforcer
    with open(results / "cells.csv", newline="") as fh:
        cells = list(csv.DictReader(fh))
    assert [(c["cell"], c["constraint"]) for c in cells] == [
        ("CartPole-v1__same__baseline", "same"), ("CartPole-v1__same__dfa-onehot", "same")]
    assert all(float(c["violations_on"]) == 0 and float(c["violations_off"]) > 0 for c in cells)
    report = (results / "report.rst").read_text()
    assert "     - same" in report and "CartPole-v1__same.png" in report
    assert (results / "figures" / "CartPole-v1__same.png").is_file()
    # each trained agent, loaded from its run folder, acts on a plain gymnasium CartPole:
    # a Python replay of its actions finds no violation with the enforcer, and some
    # without it (the tiny baseline agent repeats one action; dfa-onehot sees its DFA state)
    pattern = "[LR]*(LLL|RRR)"
    unenforced = 0
    for run in study.runs():
        enforced = _rollout(load_agent(run.run_dir), episodes=3, steps=60)
        assert sum(len(e) for e in enforced) > 3 * 3
        assert [_violations(e, pattern) for e in enforced] == [0, 0, 0]
        free = _rollout(load_agent(run.run_dir, enforce=False), episodes=3, steps=60)
        unenforced += sum(_violations(e, pattern) for e in free)
    assert unenforced > 0
