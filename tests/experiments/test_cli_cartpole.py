"""``torchrl-fl train`` and ``evaluate`` on CartPole-v1 with its action names and a custom regex.

DQN and PPO train 2048 frames through the CLI (an MLP reads CartPole's flat
observations; the monitor itself is checked against Python's ``re`` in
``test_custom_env.py``); the training metrics count violations, and evaluation
from the run folder's ``config.json`` gives no violation with the enforcer and
some without it (random actions at ``eval_epsilon=0.5``).
"""

from __future__ import annotations

import csv
import json

import pytest

from torchrl_fl.experiments.cli import main

REGEX = "lr=.* l r"
COMMON = ("--game", "CartPole-v1", "--actions", "l,r", "--constraints", REGEX,
          "--total-frames", "2048", "--log-every-frames", "1024", "--no-progress")
ALGOS = {
    "dqn": ("--init-random-frames", "256", "--frames-per-batch", "32", "--num-envs", "4"),
    "ppo": ("--preset", "ppo-minatar", "--num-envs", "4", "--frames-per-batch", "256",
            "--num-minibatches", "4"),
}


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_cartpole_trains_and_evaluates_with_a_custom_regex(capsys, tmp_path, algo):
    runs = tmp_path / "runs"
    rc = main(["train", "--algo", algo, *COMMON, *ALGOS[algo], "--method", "baseline",
               "--output-dir", str(runs)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    run_dir = runs / out.strip().rsplit("/", 1)[-1]
    saved = json.loads((run_dir / "config.json").read_text())
    assert (saved["actions"], saved["constraints"]) == (["l", "r"], [REGEX])
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frames"]) for r in rows] == [1024, 2048]
    assert float(rows[0]["violations/lr"]) > 0  # random early actions alternate
    results = tmp_path / "results.json"
    rc = main(["evaluate", str(run_dir), "--test-seeds", "0", "--episodes", "3",
               "--eval-epsilon", "0.5", "-o", str(results), "--no-progress"])
    _, err = capsys.readouterr()
    assert rc == 0, err
    episodes = json.loads(results.read_text())["episodes"]
    on = [e["violations"]["lr"] for e in episodes if e["enforcer"]]
    off = [e["violations"]["lr"] for e in episodes if not e["enforcer"]]
    assert len(on) == len(off) == 3 and sum(on) == 0 and sum(off) > 0
