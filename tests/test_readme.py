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


def test_readme_commands_match_ci() -> None:
    text = README.read_text()
    ci = (README.parent / ".ci" / "run").read_text()
    pinned = "pip install -c constraints.txt torch==2.13.0 && pip install -c constraints.txt"
    assert f"{pinned} -e '.[dev,docs,ray]' && pytest" in text
    assert f"{pinned} -e '.[dev,docs,ray]' && pytest" in ci
    assert f"{pinned} -e . && torchrl-fl run" in text
