"""State-conditioned presets in the application: study files, configs and env stacks."""

from __future__ import annotations

import pytest
import torch

from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.experiments.study import Study, StudyError
from torchrl_fl.transforms import ConstraintMonitor, Labeler

SI = "MinAtar/SpaceInvaders-v1"


def _study(games):
    return Study.from_dict({"name": "x", "games": games, "methods": ["baseline"],
                            "train_seeds": [0]})


def test_a_study_takes_a_state_conditioned_preset_of_its_game_only():
    assert _study({SI: ["si-no-blind-fire"]}).games == {SI: ("si-no-blind-fire",)}
    with pytest.raises(StudyError, match="'breakout-no-moving-away' does not apply to "
                                         "'MinAtar/SpaceInvaders-v1'"):
        _study({SI: ["breakout-no-moving-away"]})
    with pytest.raises(StudyError, match="does not apply"):
        _study({"ALE/Breakout-v5": ["breakout-no-moving-away"]})


def test_make_env_labels_before_the_monitors_and_counts_blind_shots():
    config = TrainConfig.from_preset("minatar", game=SI, constraints=("si-no-blind-fire",),
                                     num_envs=2)
    constraints = make_constraints(config)
    env = make_env(SI, constraints, num_envs=2, seed=0)
    kinds = [type(t) for t in env.transform]
    assert kinds.index(Labeler) < kinds.index(ConstraintMonitor)
    torch.manual_seed(0)  # rand_action's actions
    td = env.rollout(150, break_when_any_done=False)
    fired_blind = (td["action"] == 3) & ~td["labels", "alien-above"].squeeze(-1)
    violations = td["next", "constraints", "si-no-blind-fire", "violation"].squeeze(-1)
    assert fired_blind.any() and torch.equal(fired_blind, violations)


def test_action_only_env_stack_has_no_labeler():
    constraints = make_constraints(SI, ["no-1d-dithering"])
    env = make_env(SI, constraints, num_envs=2, seed=0)
    assert not any(isinstance(t, Labeler) for t in env.transform)


def test_the_state_conditioned_study_file_matches_the_minatar_budget():
    import json
    from pathlib import Path

    from torchrl_fl.experiments.study import load_study

    root = Path(__file__).resolve().parents[2]
    study = load_study(root / "studies" / "minatar-state.json")
    assert dict(study.games) == {SI: ("si-no-blind-fire",)}
    assert len(study.runs()) == 9 and study.train_seeds == (0, 1, 2)
    data = json.loads((root / "studies" / "minatar-state.json").read_text())
    base = json.loads((root / "studies" / "minatar.json").read_text())
    assert data["overrides"] == base["overrides"]
    assert (data["test_seeds"], data["episodes"], data["max_steps"]) == (
        base["test_seeds"], base["episodes"], base["max_steps"])


def test_constraints_describe_draws_a_state_conditioned_preset(capsys, tmp_path,
                                                              restore_cli_state):
    from torchrl_fl.experiments import cli

    dot = tmp_path / "dfa.dot"
    assert cli.main(["constraints", "describe", "si-no-blind-fire", "--game", SI,
                     "--dot", str(dot)]) == 0
    out = capsys.readouterr().out
    assert "pattern: .* f<!alien-above>" in out and "0 -> 1: f<!alien-above>" in out
    assert 'label="f<!alien-above>"' in dot.read_text()
    assert cli.main(["constraints", "describe", "si-no-blind-fire", "--game",
                     "MinAtar/Breakout-v1"]) == 2
    assert "a preset for the labels of 'space_invaders'" in capsys.readouterr().err


def test_cli_run_checks_state_conditioned_presets_against_the_game():
    from torchrl_fl.experiments import cli

    cli._check_game_constraints(SI, ["si-no-blind-fire", "no-1d-dithering"])
    with pytest.raises(cli.UsageError, match="Unknown constraint 'si-no-blind-fire'.*"
                                             "breakout-no-moving-away"):
        cli._check_game_constraints("MinAtar/Breakout-v1", ["si-no-blind-fire"])
