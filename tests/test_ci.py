"""``.ci/run`` leaves nothing in temp folders, whether the tests pass or fail."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

CI = Path(__file__).resolve().parents[1] / ".ci" / "run"


def _stub(path: Path, body: str) -> None:
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)


@pytest.mark.parametrize("tests_rc", [0, 1])
def test_ci_removes_its_venv_and_temp_files(tmp_path, tests_rc):
    repo, bin_, temp = tmp_path / "repo", tmp_path / "bin", tmp_path / "tmp"
    for folder in (repo / ".ci", bin_, temp):
        folder.mkdir(parents=True)
    shutil.copy(CI, repo / ".ci" / "run")
    # Stand-ins for the real tools: python3 makes a "venv", pytest writes in its TMPDIR.
    _stub(bin_ / "chromium", "exit 0\n")
    _stub(bin_ / "python3", 'mkdir -p "$3/bin" && head -c 4096 /dev/zero > "$3/bin/big" && '
          f'echo \'PATH="{bin_}:$PATH"\' > "$3/bin/activate"\n')
    _stub(bin_ / "python", "exit 0\n")
    _stub(bin_ / "pip", "exit 0\n")
    _stub(bin_ / "pytest", f'echo "$TMPDIR" > {tmp_path}/seen && '
          f'mkdir "$TMPDIR/pytest-of-ci" && exit {tests_rc}\n')
    env = {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}", "TMPDIR": str(temp)}
    proc = subprocess.run(["bash", str(repo / ".ci" / "run")], env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == tests_rc, proc.stderr
    seen = Path((tmp_path / "seen").read_text().strip())
    assert seen.is_relative_to(temp) and seen != temp  # pytest's temp files went in there...
    assert list(temp.iterdir()) == []  # ...and the venv and all of it are gone
