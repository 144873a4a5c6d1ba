"""State-conditioned presets in the application: study files, configs and env stacks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from tests.transforms._helpers import breakout_screen_labels
from torchrl_fl import Constraint
from torchrl_fl.automata import presets
from torchrl_fl.experiments.cli.checks import check_game_constraints
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.experiments.study import Study, StudyError
from torchrl_fl.transforms import AtariBreakoutRAMLabels, ConstraintMonitor, Labeler, MinAtarLabels

SI = "MinAtar/SpaceInvaders-v1"
ALE = "ALE/Breakout-v5"


def _study(games):
    return Study.from_dict({"name": "x", "games": games, "methods": ["baseline"],
                            "train_seeds": [0]})


def test_a_study_takes_a_state_conditioned_preset_of_its_game_only():
    assert _study({SI: ["si-no-blind-fire"]}).games == {SI: ("si-no-blind-fire",)}
    with pytest.raises(StudyError, match="'breakout-no-moving-away' is state-conditioned .* "
                                         "does not apply to 'MinAtar/SpaceInvaders-v1': use "
                                         r"games\['MinAtar/Breakout-v1'\]"):
        _study({SI: ["breakout-no-moving-away"]})
    with pytest.raises(StudyError, match="does not apply to 'ALE/Breakout-v5'"):
        _study({"ALE/Breakout-v5": ["breakout-no-moving-away"]})
    # the ALE stack labels Breakout from its RAM: its preset is studied like the others
    assert _study({ALE: ["ale-breakout-no-moving-away"]}).games == {
        ALE: ("ale-breakout-no-moving-away",)}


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
    err = capsys.readouterr().err
    assert "does not apply to 'MinAtar/Breakout-v1': use --game MinAtar/SpaceInvaders-v1" in err


def test_cli_run_checks_state_conditioned_presets_against_the_game():
    from torchrl_fl.experiments import cli

    check_game_constraints(SI, ["si-no-blind-fire", "no-1d-dithering"])
    with pytest.raises(cli.UsageError, match="Preset 'si-no-blind-fire' is state-conditioned .*"
                                             "does not apply to 'MinAtar/Breakout-v1': use "
                                             "--game MinAtar/SpaceInvaders-v1 "):
        check_game_constraints("MinAtar/Breakout-v1", ["si-no-blind-fire"])


def test_cli_train_with_another_games_preset_names_its_game_and_the_flag(capsys,
                                                                         restore_cli_state):
    from torchrl_fl.experiments import cli
    from torchrl_fl.experiments.config import TrainConfig

    default = TrainConfig().game
    assert "si-no-blind-fire" not in presets.state_conditioned_for(default)
    assert cli.main(["train", "--constraints", "si-no-blind-fire"]) == 2
    err = capsys.readouterr().err
    assert "Unknown constraint" not in err and "env=" not in err
    assert (f"does not apply to {default!r}: use --game "
            f"{presets.labeling_of('si-no-blind-fire').envs[-1]}") in err
    # and `constraints list` shows the --game of every state-conditioned preset
    assert cli.main(["constraints", "list"]) == 0
    out = capsys.readouterr().out
    for name in presets.state_conditioned_names():
        line = next(ln for ln in out.splitlines() if ln.startswith(name + " "))
        assert f"[{presets.labeling_of(name).envs[-1]}]" in line
    # an unknown name: the parser's choices list every preset
    assert cli.main(["train", "--constraints", "si-no-fire"]) == 2
    err = capsys.readouterr().err
    assert all(n in err for n in presets.names() + presets.state_conditioned_names())


def _ram_labels(ram: np.ndarray) -> dict[str, bool]:
    """Breakout's labels from the RAM, as the AtariARI addresses and the screen offsets give them.

    Paddle's left pixel column ``ram[72] - 47`` (16 wide: pixel edges ``p`` to ``p + 16``),
    the ball's centre ``ram[99] - 48`` (the edge between its 2 pixels), the ball's top row
    ``ram[101] + 9``; low from row 150 on. A centre on a paddle edge is on neither side.
    """
    paddle, ball, top = int(ram[72]) - 47, int(ram[99]) - 48, int(ram[101]) + 9
    return {"ball-left": ball < paddle, "ball-right": ball > paddle + 16, "ball-low": top >= 150}


def test_ale_breakout_stack_labels_the_ram_of_the_state_its_frames_show():
    """Issue 19: on the ALE stack the RAM labeler is built, and the preset fires.

    Oracles: the RAM read from the ALE interface after each step, labelled in
    plain Python; the rendered screen at that step (where the ball and paddle
    can be read off it), labelled from its pixels; and the one-step pattern
    '.* (l<ball-right & ball-low> | r<ball-left & ball-low>)' replayed on the
    labels the action was chosen in.
    """
    name = "ale-breakout-no-moving-away"
    env = make_env(ALE, make_constraints(ALE, [name]), seed=0)
    ale = env.base_env._env.unwrapped.ale
    symbols = presets.alphabet_for(ALE)
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)  # the random no-op starts
    td = env.reset()
    labels = _ram_labels(ale.getRAM())
    low, violations, expected, on_screen = 0, 0, 0, 0
    for _ in range(400):
        assert {k: bool(td["labels", k]) for k in labels} == labels
        action = int(torch.randint(0, 4, (), generator=gen))
        td = env.step(td.set("action", torch.tensor(action)))
        symbol = symbols.symbol_of(action)
        expected_violation = labels["ball-low"] and (
            (symbol == "l" and labels["ball-right"]) or (symbol == "r" and labels["ball-left"]))
        got = bool(td["next", "constraints", name, "violation"])
        assert got == expected_violation
        assert torch.equal(td["next", "ram"], torch.from_numpy(ale.getRAM()))
        screen = breakout_screen_labels(ale.getScreenRGB())  # the frame the step ends on
        if screen is not None:
            assert {k: bool(td["next", "labels", k]) for k in screen} == screen
            on_screen += 1
        low += labels["ball-low"]
        violations += got
        expected += expected_violation
        td = step_mdp(td)
        labels = _ram_labels(ale.getRAM())
        if td["done"]:
            td = env.reset()
            labels = _ram_labels(ale.getRAM())
    assert low > 20 and violations == expected > 5 and on_screen > 100


def test_the_ram_beside_the_frames_leaves_the_frames_as_they_were():
    """Same seed, same actions: the labelled stack shows the frames of the plain stack."""
    frames = []
    for names in (["ale-breakout-no-moving-away"], ["no-1d-dithering"]):
        env = make_env(ALE, make_constraints(ALE, names), seed=3)
        torch.manual_seed(3)
        td = env.reset()
        gen = torch.Generator().manual_seed(3)
        seen = [td["observation"]]
        for _ in range(60):
            td = env.step(td.set("action", torch.randint(0, 4, (), generator=gen)))
            seen.append(td["next", "observation"])
            td = step_mdp(td)
        frames.append(torch.stack(seen))
        assert ("ram" in td.keys()) == (names[0] != "no-1d-dithering")
    assert frames[0].float().std() > 0 and torch.equal(frames[0], frames[1])


def test_ale_ram_labels_in_batched_stacks_match_each_envs_ram():
    env = make_env(ALE, make_constraints(ALE, ["ale-breakout-no-moving-away"]), seed=0,
                   num_envs=2)
    td = env.rollout(40, break_when_any_done=False)
    fn = AtariBreakoutRAMLabels()
    assert torch.equal(torch.cat([td["labels", k] for k in ("ball-left", "ball-right",
                                                              "ball-low")], -1),
                       fn(td["ram"]))
    assert not torch.equal(td["ram"][:, 0], td["ram"][:, 1])


def test_make_constraints_refuses_another_games_state_conditioned_preset():
    with pytest.raises(ValueError, match="'breakout-no-moving-away' is state-conditioned .*does "
                                         "not apply to 'MinAtar/SpaceInvaders-v1': use "
                                         "game='MinAtar/Breakout-v1'"):
        make_constraints(SI, ["breakout-no-moving-away"])
    with pytest.raises(ValueError, match="use game='ALE/Breakout-v5'"):
        make_constraints("MinAtar/Breakout-v1", ["ale-breakout-no-moving-away"])
    with pytest.raises(ValueError, match="Unknown preset 'no-blind-fire'.*si-no-blind-fire"):
        make_constraints(SI, ["no-blind-fire"])


def test_make_env_refuses_labels_its_game_does_not_write():
    seaquest = "MinAtar/Seaquest-v1"
    c = Constraint.from_preset("si-no-blind-fire", alphabet=presets.alphabet_for(seaquest))
    with pytest.raises(ConfigError, match="'si-no-blind-fire' reads labels declared as "
                                          r"Propositions\(\['alien-above'.*MinAtarLabels\("
                                          "'seaquest'\\)"):
        make_env(seaquest, [c])
    asterix = "MinAtar/Asterix-v1"  # a MinAtar game without a labeler
    c = Constraint.from_regex("c", ".* l<alien-above>", presets.alphabet_for(asterix),
                              propositions=MinAtarLabels.propositions("space_invaders"))
    with pytest.raises(ConfigError, match="'MinAtar/Asterix-v1' has no labeler"):
        make_env(asterix, [c])


def test_constraints_describe_names_the_moves_of_the_game(capsys, restore_cli_state):
    from torchrl_fl.experiments import cli

    for game, moves in (("MinAtar/Seaquest-v1", "l u r d (4 directions, no diagonals)"),
                        ("ALE/Seaquest-v5", "(8 directions, 4 of them diagonal)")):
        assert cli.main(["constraints", "describe", "no-2d-dithering", "--game", game]) == 0
        line = next(ln for ln in capsys.readouterr().out.splitlines()
                    if ln.startswith("description: "))
        assert moves in line, line
        # the oracle: the game's own action meanings, read by gymnasium
        alphabet = presets.alphabet_for(game)
        assert len({s for s in alphabet.symbols if s not in ("n", "f")}) == int(
            moves.split("(")[1].split()[0])
