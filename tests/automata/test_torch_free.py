from __future__ import annotations

import json
import subprocess
import sys

import pytest

ISOLATE = """
import importlib.util, pathlib, sys, types
spec = importlib.util.find_spec("torchrl_fl")
parent = types.ModuleType("torchrl_fl")  # skip torchrl_fl/__init__.py
parent.__path__ = list(spec.submodule_search_locations)
sys.modules["torchrl_fl"] = parent
"""

CHECK = """
import json, sys
import torchrl_fl.automata as automata
from torchrl_fl.automata import DFA, ActionAlphabet, product_allowed_table
dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]], start=0, accepting={2})
alphabet = ActionAlphabet(["n", "l", "r"][1:])
dfa.minimize(); (dfa & ~dfa).is_empty(); dfa.safe_states(); dfa.to_dot()
product_allowed_table([dfa, dfa], alphabet)
print(json.dumps({
    "torch": sorted(m for m in sys.modules if m == "torch" or m.startswith("torch.")),
    "games": sorted(m for m in sys.modules if m.split(".")[0] in ("ale_py", "minatar")
                    or m.startswith("torchrl_fl.games")),
    "exports": sorted(automata.__all__),
}))
"""


def _run(code: str) -> dict:
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def report() -> dict:
    return _run(CHECK)


def test_import_does_not_import_torch(report):
    # `import torchrl_fl.automata` runs torchrl_fl/__init__.py first: it must stay lazy too.
    assert report["torch"] == []


def test_import_does_not_import_the_games(report):
    # The games part (and its emulators) is optional: the automata core never needs it.
    assert report["games"] == []


def test_automata_code_does_not_import_torch():
    # The automata modules alone, whatever the top-level package imports.
    assert _run(ISOLATE + CHECK)["torch"] == []


def test_public_names(report):
    for name in (
        "ActionAlphabet", "DFA", "compile_regex", "presets", "product_allowed_table",
        "AutomataError", "AlphabetError", "RegexSyntaxError", "UnknownSymbolError",
    ):  # fmt: skip
        assert name in report["exports"]


def test_exports_resolve():
    import torchrl_fl.automata as automata

    for name in automata.__all__:
        assert getattr(automata, name) is not None
    assert issubclass(automata.UnknownSymbolError, ValueError)
