"""Tutorials 05 and 06 as a new user runs them: quiet, reproducible, nothing left in the cwd."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "tutorials"


def _run(name: str, tmp_path: Path, tag: str) -> subprocess.CompletedProcess:
    """Run a tutorial as a user would: from an empty folder, without the docs' settings."""
    cwd, tmp = tmp_path / f"cwd-{tag}", tmp_path / f"tmp-{tag}"
    cwd.mkdir()
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("TORCHRL_FL_TUTORIAL")}
    env.update(TMPDIR=str(tmp), MPLBACKEND="Agg", TORCHRL_FL_TUTORIAL_FRAMES="1024")
    proc = subprocess.run([sys.executable, str(TUTORIALS / name)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    assert list(cwd.iterdir()) == []  # nothing written into the current folder
    return proc


def test_registering_minatar_twice_is_quiet():
    import gymnasium
    import minatar.gym

    from torchrl_fl.games import envs

    if "MinAtar/Breakout-v1" not in gymnasium.registry:
        minatar.gym.register_envs()  # as a user (or tutorial 05) does first
    envs.register_envs.cache_clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        envs.register_envs()
    assert not [w for w in caught if "already in registry" in str(w.message)]


@pytest.mark.docs
def test_tutorial_05_prints_no_registry_warnings(tmp_path):
    proc = _run("plot_05_state_conditioned_constraints.py", tmp_path, "a")
    assert "already in registry" not in proc.stderr


@pytest.mark.docs
def test_tutorial_06_prints_the_same_numbers_each_time(tmp_path):
    first = _run("plot_06_masked_ppo_and_lagrangian.py", tmp_path, "a")
    second = _run("plot_06_masked_ppo_and_lagrangian.py", tmp_path, "b")
    lines = first.stdout.splitlines()
    assert [line.split(":")[0] for line in lines] == [
        "masked PPO, violations in training", "multiplier after training", "run"]
    assert second.stdout == first.stdout
