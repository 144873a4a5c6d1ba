"""The two layers: the library never imports the application (torchrl_fl.experiments).

The library is every module of torchrl_fl outside ``experiments/``: automata,
constraint, transforms, modules and the top-level modules. Its imports are read
from the source (module level, inside functions, relative ones, the ``_LAZY``
tables of the ``__init__`` files and ``importlib.import_module`` calls), and
the whole public API is also loaded in a fresh interpreter.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import torchrl_fl

PACKAGE = Path(torchrl_fl.__file__).resolve().parent
APPLICATION = "torchrl_fl.experiments"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(name: str, level: int, module: str, is_package: bool) -> str:
    if level == 0:
        return name
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, name] if name else base)


def _statement_imports(node: ast.AST, module: str, is_package: bool) -> set[str]:
    """The modules an ``import`` or ``from ... import`` statement names (none for others).

    ``from a import b`` counts as both ``a`` and ``a.b`` (``b`` may be a module).
    """
    if isinstance(node, ast.Import):
        return {alias.name for alias in node.names}
    if isinstance(node, ast.ImportFrom):
        base = _resolve(node.module or "", node.level, module, is_package)
        return {base} | {f"{base}.{alias.name}" for alias in node.names}
    return set()


def imported_modules(source: str, module: str, *, is_package: bool = False) -> set[str]:
    """Every module ``source`` imports, anywhere in it, as absolute names.

    ``from a import b`` counts as both ``a`` and ``a.b`` (``b`` may be a module).
    """
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found |= _statement_imports(node, module, is_package)
        elif isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "_LAZY" for t in node.targets
        ) and isinstance(node.value, ast.Dict):
            for value in node.value.values:  # name -> module, relative to the package
                if isinstance(value, ast.Constant) and isinstance(value.value, str):
                    target = value.value
                    level = len(target) - len(target.lstrip("."))
                    found.add(_resolve(target.lstrip("."), level, module, is_package))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.add(node.args[0].value)
    return found


def _is_application(name: str) -> bool:
    return name == APPLICATION or name.startswith(APPLICATION + ".")


def library_files() -> list[Path]:
    app = PACKAGE / "experiments"
    return sorted(p for p in PACKAGE.rglob("*.py") if app not in p.parents)


def test_the_library_is_what_the_layout_says():
    names = {_module_name(p) for p in library_files()}
    assert {"torchrl_fl", "torchrl_fl.automata", "torchrl_fl.automata.dfa", "torchrl_fl.constraint",
            "torchrl_fl.errors", "torchrl_fl.transforms", "torchrl_fl.modules"} <= names
    assert not any(_is_application(n) for n in names)
    assert (PACKAGE / "experiments" / "__init__.py").exists()


@pytest.mark.parametrize("path", library_files(), ids=lambda p: _module_name(p))
def test_no_library_module_imports_the_application(path):
    imports = imported_modules(path.read_text(encoding="utf-8"), _module_name(path),
                               is_package=path.name == "__init__.py")
    assert not sorted(filter(_is_application, imports))


PLANTED = '''
from torchrl_fl.automata import DFA
from . import dfa

_LAZY = {"train": "..experiments.dqn", "DFA": ".dfa"}


def draw(x):
    from ..experiments.plot import save_figure
    import torchrl_fl.experiments.sweep
    return importlib.import_module("torchrl_fl.experiments.envs")
'''


def test_a_planted_import_of_the_application_is_caught():
    imports = imported_modules(PLANTED, "torchrl_fl.automata.drawing")
    assert sorted(filter(_is_application, imports)) == [
        "torchrl_fl.experiments.dqn",
        "torchrl_fl.experiments.envs",
        "torchrl_fl.experiments.plot",
        "torchrl_fl.experiments.plot.save_figure",
        "torchrl_fl.experiments.sweep",
    ]
    # The library's own imports resolve too (relative, and the package's _LAZY table).
    assert {"torchrl_fl.automata", "torchrl_fl.automata.dfa"} <= imports
    assert imported_modules('_LAZY = {"X": ".experiments"}', "torchrl_fl",
                            is_package=True) == {"torchrl_fl.experiments"}


LOAD_ALL = """
import importlib, json, sys
names = {}
for module in ("torchrl_fl", "torchrl_fl.automata", "torchrl_fl.automata.presets",
               "torchrl_fl.automata.drawing", "torchrl_fl.constraint", "torchrl_fl.errors",
               "torchrl_fl.transforms", "torchrl_fl.modules"):
    mod = importlib.import_module(module)
    for name in getattr(mod, "__all__", ()):
        getattr(mod, name)  # loads every lazy name
    names[module] = len(getattr(mod, "__all__", ()))
print(json.dumps({"names": names,
                  "loaded": sorted(m for m in sys.modules if m.startswith("torchrl_fl"))}))
"""


def _load_all() -> dict:
    proc = subprocess.run([sys.executable, "-c", LOAD_ALL], capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_loading_the_whole_library_loads_no_application_module():
    report = _load_all()
    assert report["names"]["torchrl_fl"] >= 8 and report["names"]["torchrl_fl.automata"] >= 10
    assert "torchrl_fl.transforms.monitor" in report["loaded"]  # the lazy names did load
    assert "torchrl_fl.modules.enforcer" in report["loaded"]
    assert [m for m in report["loaded"] if _is_application(m)] == []


# ------------------------------------------------------------------ the games part
GAMES = "torchrl_fl.games"


def _is_games(name: str) -> bool:
    return name == GAMES or name.startswith(GAMES + ".")


def module_level_imports(source: str, module: str, *, is_package: bool = False) -> set[str]:
    """The modules ``source`` imports when it is imported: its top-level import statements.

    Imports inside functions (run on first use) and under ``if TYPE_CHECKING:``
    are not made at import time, and names in lazy tables are loaded on use;
    an import in a top-level ``try`` is.
    """
    found: set[str] = set()
    statements = list(ast.parse(source).body)
    while statements:
        node = statements.pop()
        found |= _statement_imports(node, module, is_package)
        if isinstance(node, ast.Try):
            statements += [*node.body, *node.orelse, *node.finalbody,
                           *(s for handler in node.handlers for s in handler.body)]
    return found


def core_files() -> list[Path]:
    """The library without its optional games part (torchrl_fl/games/)."""
    games = PACKAGE / "games"
    return [p for p in library_files() if games not in p.parents]


def test_the_core_imports_no_game_content_when_imported():
    assert (PACKAGE / "games" / "__init__.py").exists()
    assert {"torchrl_fl.automata.presets", "torchrl_fl.transforms.labels"} <= {
        _module_name(p) for p in core_files()}
    offenders = {}
    for path in core_files():
        name = _module_name(path)
        found = module_level_imports(path.read_text(), name,
                                     is_package=path.name == "__init__.py")
        games = sorted(filter(_is_games, found))
        if games:
            offenders[name] = games
    assert offenders == {}


def test_a_planted_module_level_import_of_the_games_is_caught():
    planted = (
        "from __future__ import annotations\n"
        "from typing import TYPE_CHECKING\n"
        "from ..games import labelers\n"
        "try:\n    import torchrl_fl.games.envs\nexcept ImportError:\n    pass\n"
        "if TYPE_CHECKING:\n    from torchrl_fl.games.labelings import Labeling\n"
        "def f():\n    from torchrl_fl.games import labelings\n"
    )
    found = module_level_imports(planted, "torchrl_fl.transforms.labels")
    assert sorted(filter(_is_games, found)) == [
        "torchrl_fl.games", "torchrl_fl.games.envs", "torchrl_fl.games.labelers"]
