"""The README's usage example runs and says what it claims."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_usage_runs_and_the_enforcer_removes_violations(tmp_path) -> None:
    (block,) = _python_blocks()
    script = tmp_path / "usage.py"
    script.write_text(block)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    random_line = re.search(r"random policy: (\d+) violations", proc.stdout)
    enforced_line = re.search(r"enforced Q-actor: (\d+) violations", proc.stdout)
    assert random_line and enforced_line, proc.stdout
    # 200 uniformly random pushes dither many times; the enforcer never lets it happen.
    assert int(random_line.group(1)) > 0
    assert int(enforced_line.group(1)) == 0
    # The Gymnasium wrapper's mask, sampled from, never lets CartPole dither either.
    masked_line = re.search(r"masked Gymnasium sampling: (\d+) violations", proc.stdout)
    assert masked_line, proc.stdout
    assert int(masked_line.group(1)) == 0


def _setup_commands() -> list[str]:
    """The README's set-up commands: its bash blocks that install the project."""
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)
    return [b.strip() for b in blocks if "pip install" in b]


def test_readme_commands_match_ci() -> None:
    ci = (README.parent / ".ci" / "run").read_text()
    pinned = "pip install -c constraints.txt torch==2.13.0 && pip install -c constraints.txt"
    run, tests = _setup_commands()  # exactly two: the main job, and the tests
    # The main job (MinAtar Breakout) needs the minatar extra; the tests, as CI's full job,
    # every extra, both game emulators included.
    assert run.endswith(f"{pinned} -e '.[minatar]' && torchrl-fl run")
    extras = "dev,docs,ray,minatar,atari,mujoco,sb3,tensorboard"
    assert tests.endswith(f"{pinned} -e '.[{extras}]' && pytest")
    assert f"{pinned} -e '.[{extras}]' && pytest" in ci


def test_readme_extras_are_the_projects() -> None:
    import tomllib

    extras = tomllib.loads((README.parent / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    for command in _setup_commands():
        named = re.search(r"-e '\.\[([a-z0-9,]+)\]'", command).group(1).split(",")
        assert set(named) <= set(extras), (named, sorted(extras))
    assert [d.split(">")[0] for d in extras["minatar"]] == ["minatar"]
    assert [d.split(">")[0] for d in extras["atari"]] == ["ale-py"]
