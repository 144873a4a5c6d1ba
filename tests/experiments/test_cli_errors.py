"""The CLI reports our errors in one line (exit 2) and lets any other error show its traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchrl_fl.automata import presets
from torchrl_fl.experiments import cli

pytestmark = pytest.mark.usefixtures("restore_cli_state")

# ``constraints list`` prints presets.describe(name); here it raises an error that is not ours.
BROKEN = """
import sys
from torchrl_fl.automata import presets
from torchrl_fl.experiments.cli import main

def describe(name):
    raise RuntimeError("an unexpected failure inside the command")

presets.describe = describe
sys.exit(main(sys.argv[1:]))
"""


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BROKEN, *argv], capture_output=True, text=True,
                          timeout=300, check=False)


def test_an_unexpected_error_shows_its_traceback_and_exits_1():
    proc = _run("constraints", "list")
    assert proc.returncode == 1, proc.stderr
    assert "Traceback (most recent call last)" in proc.stderr
    assert proc.stderr.rstrip().splitlines()[-1] == (
        "RuntimeError: an unexpected failure inside the command")
    assert "torchrl-fl: error" not in proc.stderr


def test_a_bad_argument_exits_2_with_one_line():
    proc = _run("constraints", "describe", "no-such-constraint")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("torchrl-fl") and "error: " in lines[0]
    assert "no-such-constraint" in lines[0] and "Traceback" not in proc.stderr


def test_our_error_inside_a_command_exits_2_with_one_line(monkeypatch, capsys):
    from torchrl_fl.constraint import ConstraintError

    def describe(name):
        raise ConstraintError(f"Constraint {name!r} cannot be described\nsecond line")

    monkeypatch.setattr(presets, "describe", describe)
    assert cli.main(["constraints", "list"]) == 2
    err = capsys.readouterr().err
    assert err == "torchrl-fl: error: Constraint 'no-1d-dithering' cannot be described\n"


def test_an_argparse_error_exits_2_with_one_line(capsys):
    assert cli.main(["constraints", "list", "--no-such-flag"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--no-such-flag" in lines[0]


def test_in_process_an_unexpected_error_propagates(monkeypatch):
    def describe(name):
        raise RuntimeError("boom")

    monkeypatch.setattr(presets, "describe", describe)
    with pytest.raises(RuntimeError, match="boom"):
        cli.main(["constraints", "list"])


def test_a_plain_value_error_is_not_reported_as_ours(monkeypatch, capsys):
    # Only TorchrlFLError means "bad input"; a ValueError from elsewhere is a bug to show.
    def describe(name):
        raise ValueError("not one of ours")

    monkeypatch.setattr(presets, "describe", describe)
    with pytest.raises(ValueError, match="not one of ours"):
        cli.main(["constraints", "list"])
    assert "torchrl-fl: error" not in capsys.readouterr().err
