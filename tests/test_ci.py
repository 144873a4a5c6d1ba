"""``.ci/run`` runs both jobs and leaves nothing in temp folders, whether the tests pass or fail.

The library's job installs no game emulator and checks it with the snippet
``.ci/run`` keeps in ``NO_EMULATOR``, which is also run here.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CI = ROOT / ".ci" / "run"


def _stub(path: Path, body: str) -> None:
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)


@pytest.mark.parametrize(("main_rc", "ends_rc"), [(0, 0), (1, 0), (0, 1), (1, 1)])
def test_ci_runs_both_jobs_and_removes_its_venvs_and_temp_files(tmp_path, main_rc, ends_rc):
    repo, bin_, temp = tmp_path / "repo", tmp_path / "bin", tmp_path / "tmp"
    for folder in (repo / ".ci", bin_, temp):
        folder.mkdir(parents=True)
    shutil.copy(CI, repo / ".ci" / "run")
    shutil.copy(ROOT / "constraints.txt", repo / "constraints.txt")
    log = tmp_path / "log"
    # Stand-ins for the real tools: python3 makes a "venv", pip logs its constraints, pytest
    # writes in its TMPDIR and fails as the job under test says (the library's tests: the
    # job on the ends of the ranges; the whole suite: the main job).
    _stub(bin_ / "chromium", "exit 0\n")
    _stub(bin_ / "python3", f'echo "venv $3" >> {log} && mkdir -p "$3/bin" && '
          f'head -c 4096 /dev/zero > "$3/bin/big" && '
          f'echo \'PATH="{bin_}:$PATH"\' > "$3/bin/activate"\n')
    _stub(bin_ / "python", "exit 0\n")
    _stub(bin_ / "pip", f'printf "pip %s | " "$*" >> {log}\n'
          'while [ $# -gt 0 ]; do [ "$1" = -c ] && '
          f'grep -E "^(torch|torchrl|tensordict)==" "$2" | tr "\\n" " " >> {log}; shift; done\n'
          f'echo >> {log}\n')
    _stub(bin_ / "pytest", f'echo "pytest $* in $TMPDIR" >> {log} && '
          'mkdir -p "$TMPDIR/pytest-of-ci" && '
          f'case "$*" in *tests/automata*) exit {ends_rc};; *) exit {main_rc};; esac\n')
    env = {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}", "TMPDIR": str(temp)}
    proc = subprocess.run(["bash", str(repo / ".ci" / "run")], env=env, capture_output=True,
                          text=True, timeout=60)
    assert (proc.returncode == 0) == (main_rc == ends_rc == 0), proc.stderr
    lines = log.read_text().splitlines()
    venvs = [Path(line.split(" ", 1)[1]) for line in lines if line.startswith("venv ")]
    runs = [line for line in lines if line.startswith("pytest ")]
    assert len(venvs) == 3 and len(set(venvs)) == 3, lines  # each run in a venv of its own
    assert len(runs) == 3, lines  # both jobs ran, the second once per end
    assert all(v.is_relative_to(temp) for v in venvs)
    main, *ends = runs
    assert main.split(" in ")[0].split() == ["pytest"]
    for end in ends:
        assert "tests/automata" in end and "tests/test_guarantees.py" in end
        assert "tests/games" in end
        assert "tests/test_docs.py" not in end and "tests/experiments" not in end
        # installed without the game extras: the tests that make a game are deselected
        assert "-m not emulator " in end
    for run in runs:  # pytest's temp files went in there...
        seen = Path(run.rsplit(" in ", 1)[1])
        assert seen.is_relative_to(temp) and seen != temp
    # Each job installs torch first, then the project, both with its constraints: the pinned
    # stack (constraints.txt) for the main job, with the game extras, each end of the
    # torchrl/tensordict ranges for the other, without them.
    installs = [line.split(" | ") for line in lines if " -c " in line]
    assert [args.split()[-1] for args, _ in installs] == [
        "torch==2.13.0", ".[dev,docs,ray,minatar,atari,mujoco,sb3,tensorboard]",
        "torch==2.13.0", ".[dev,ray,mujoco,sb3]",
        "torch==2.13.0", ".[dev,ray,mujoco,sb3]"]
    pins = [set(constraints.split()) for _, constraints in installs]
    pinned = {line.strip() for line in (ROOT / "constraints.txt").read_text().splitlines()
              if re.match(r"(torch|torchrl|tensordict)==", line)}
    assert pins[0] == pins[1] == pinned
    assert pins[2] == pins[3] == {"torch==2.13.0", "torchrl==0.14.0", "tensordict==0.14.2"}
    assert pins[4] == pins[5] == {"torch==2.13.0", "torchrl==0.15.0", "tensordict==0.15.7"}
    assert list(temp.iterdir()) == []  # ...and the venvs and all of it are gone


def _no_emulator_snippet() -> str:
    match = re.search(r"^NO_EMULATOR='(.*?)'$", CI.read_text(), flags=re.S | re.M)
    assert match, "NO_EMULATOR is not in .ci/run"
    return match.group(1)


@pytest.mark.parametrize("blocked", [True, False])
def test_the_library_job_refuses_an_install_with_an_emulator(blocked):
    # With the emulators unimportable (an install without the game extras) the check passes;
    # with them (this venv has both) it fails and names them.
    block = 'import sys; sys.modules["ale_py"] = sys.modules["minatar"] = None\n' if blocked else ""
    proc = subprocess.run([sys.executable, "-c", block + _no_emulator_snippet()],
                          capture_output=True, text=True, timeout=60)
    if blocked:
        assert proc.returncode == 0, proc.stderr
    else:
        assert proc.returncode == 1 and "ale_py" in proc.stderr and "minatar" in proc.stderr
