"""The command line with action names (``--actions``) and ``NAME=PATTERN`` constraints.

``constraints describe`` of a custom regex is checked against a brute force over
words with Python's ``re``; every refusal is one line on stderr, exit status 2,
nothing written; a custom regex trains, resumes and evaluates from its
``config.json`` (a MinAtar run: the masked evaluation has no violation, the
unmasked one has some).
"""

from __future__ import annotations

import itertools
import json
import re

import pytest

from torchrl_fl.experiments.checkpoint import load_checkpoint
from torchrl_fl.experiments.cli import main


def run_main(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _described(out: str) -> dict[str, str]:
    return dict(line.split(": ", 1) for line in out.splitlines() if ": " in line)


def _shortest_match(pattern: str, symbols: str, longest: int = 8) -> str | None:
    """The shortest word (then the first in symbol order) that Python's ``re`` matches."""
    for n in range(longest + 1):
        for word in itertools.product(symbols, repeat=n):
            if re.fullmatch(pattern, "".join(word)):
                return " ".join(word)
    return None


@pytest.mark.parametrize(("argv", "pattern", "symbols"), [
    (["nd=.* (l r){2}", "--actions", "l,r"], r".*(lr){2}", "lr"),
    (["sp=.* l{3}", "--actions", "l", "r", "n"], r".*l{3}", "lrn"),
    (["nd=.* (l r){2}", "--game", "CartPole-v1", "--actions", "l,r"], r".*(lr){2}", "lr"),
    (["nd=.*(lr){2}", "--game", "MinAtar/Breakout-v1"], r".*(lr){2}", "nlr"),
])
def test_describe_a_custom_regex(capsys, argv, pattern, symbols):
    rc, out, err = run_main(capsys, "constraints", "describe", *argv)
    assert rc == 0, err
    info = _described(out)
    assert info["symbols"] == " ".join(symbols)
    assert info["shortest violating word"] == _shortest_match(pattern, symbols)
    assert info["pattern"] == argv[0].split("=", 1)[1]
    assert info["accepting (violation) states"] != "[]" and info["dead-end states"] == "[]"
    # a suffix pattern's minimal DFA: one state per prefix of its shortest word matched
    assert int(info["states"]) == len(info["shortest violating word"].split()) + 1


def test_describe_a_preset_over_named_actions(capsys):
    rc, out, _ = run_main(capsys, "constraints", "describe", "no-1d-dithering",
                          "--actions", "n,l,r")
    assert rc == 0
    info = _described(out)
    assert info["constraint"] == "no-1d-dithering" and info["actions"] == "0:n=n, 1:l=l, 2:r=r"
    assert info["shortest violating word"] == _shortest_match(r"[nlr]*(lr){2}", "nlr")


CARTPOLE = ("--game", "CartPole-v1", "--seeds", "0", "--methods", "baseline")


@pytest.mark.parametrize(("argv", "words"), [
    (["run", *CARTPOLE, "--constraints", "lr=.* l r"],
     ["Cannot read the action meanings of 'CartPole-v1'", "2 action names", "--actions"]),
    (["run", *CARTPOLE, "--actions", "l,r,x", "--constraints", "lr=.* l r"],
     ["--actions l r x names 3 actions", "'CartPole-v1' has 2"]),
    (["run", *CARTPOLE, "--actions", "l,r", "--constraints", "lr=.* (l r"],
     ["Constraint 'lr'", f"position {len('.* (l r')}"]),
    (["run", *CARTPOLE, "--actions", "l,r", "--constraints", "lr=.* (left r){2}"],
     ["Unknown symbol 'left'", "['l', 'r']"]),
    (["run", *CARTPOLE, "--actions", "l,r", "--constraints", "all=l|r"],
     ["Constraint 'all' ('l|r') allows no action"]),
    (["run", *CARTPOLE, "--actions", "l,r", "--constraints", "lr=.* l r", "no-2d-dithering"],
     ["no-2d-dithering"]),
    (["run", *CARTPOLE, "--actions", "l,r", "--constraints", "a b=.* l"], ["'a b'", "plain name"]),
    (["run", *CARTPOLE, "--actions", "l,r", "--log", "wandb"], ["--log wandb needs the wandb"]),
    (["train", "--game", "CartPole-v1", "--actions", "l", "r", "--constraints", "x=.* (l"],
     ["Constraint 'x'", "position"]),
    (["constraints", "describe", "x=.* (l r", "--actions", "l,r"], ["Constraint 'x'", "position"]),
    (["constraints", "describe", "x=.* l", "--game", "CartPole-v1", "--actions", "a,b,c"],
     ["names 3 actions", "has 2"]),
    (["constraints", "describe", "breakout-no-moving-away", "--actions", "l,r"],
     ["state-conditioned", "--game"]),
    (["run", "--game", "HalfCheetah-v5", "--preset", "ppo-mujoco", "--seeds", "0",
      "--methods", "baseline", "--constraints", "lr=.* l r"], ["Box actions"]),
])
def test_bad_arguments_are_one_line_and_write_nothing(capsys, tmp_path, argv, words):
    out_dir = tmp_path / "out"
    extra = ["--output-dir", str(out_dir)] if argv[0] in ("run", "train") else []
    rc, out, err = run_main(capsys, *argv, *extra)
    assert rc == 2 and out == "" and err.count("\n") == 1, err
    for word in words:
        assert word in err, (word, err)
    assert not out_dir.exists()


TRAIN = ("train", "--game", "MinAtar/Breakout-v1", "--constraints", "lr=.* l r",
         "no-1d-dithering", "--init-random-frames", "32", "--frames-per-batch", "32",
         "--num-envs", "4", "--log-every-frames", "64", "--no-progress")


def test_a_custom_regex_trains_resumes_and_evaluates_from_its_config(capsys, tmp_path):
    runs = tmp_path / "runs"
    rc, out, err = run_main(capsys, *TRAIN, "--total-frames", "64", "--output-dir", str(runs))
    assert rc == 0, err
    run_dir = runs / "MinAtar-Breakout-v1__baseline__lr+no-1d-dithering__s0"
    assert out.strip() == f"run: {run_dir}"
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["constraints"] == ["lr=.* l r", "no-1d-dithering"] and saved["actions"] is None
    # the same run trained on for longer resumes from its checkpoint (its regex read back)
    rc, _, err = run_main(capsys, *TRAIN, "--total-frames", "128", "--output-dir", str(runs))
    assert rc == 0, err
    assert load_checkpoint(run_dir / "final.pt")["frames"] == 128
    results = tmp_path / "results.json"
    rc, out, err = run_main(capsys, "evaluate", str(run_dir), "--test-seeds", "0",
                            "--episodes", "3", "--eval-epsilon", "0.5", "-o", str(results),
                            "--no-progress")
    assert rc == 0, err
    episodes = json.loads(results.read_text())["episodes"]
    by_enforcer = {on: [e for e in episodes if e["enforcer"] == on] for on in (False, True)}
    assert all(len(rows) == 3 for rows in by_enforcer.values())
    assert all(e["violations"] == {"lr": 0, "no-1d-dithering": 0} for e in by_enforcer[True])
    assert sum(e["violations"]["lr"] for e in by_enforcer[False]) > 0
