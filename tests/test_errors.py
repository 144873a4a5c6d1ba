"""Every error class of the package derives from one base, TorchrlFLError (a ValueError)."""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

import torchrl_fl
from torchrl_fl import TorchrlFLError


def _error_classes() -> dict[str, type]:
    found = {}
    for info in pkgutil.walk_packages(torchrl_fl.__path__, "torchrl_fl."):
        module = importlib.import_module(info.name)
        for value in vars(module).values():
            if (inspect.isclass(value) and issubclass(value, BaseException)
                    and value.__module__.startswith("torchrl_fl")):
                found[f"{value.__module__}.{value.__qualname__}"] = value
    return found


def test_the_package_defines_the_known_errors():
    names = {cls.__name__ for cls in _error_classes().values()}
    assert {"TorchrlFLError", "AutomataError", "AlphabetError", "RegexSyntaxError",
            "UnknownSymbolError", "StateLimitError", "ConstraintError", "ConfigError",
            "ResultsError", "CheckpointError", "StudyError", "UsageError"} <= names


@pytest.mark.parametrize("name", sorted(_error_classes()))
def test_every_error_class_derives_from_the_base(name):
    cls = _error_classes()[name]
    assert issubclass(cls, TorchrlFLError), f"{name} bases: {cls.__mro__[1:]}"
    assert issubclass(cls, ValueError)


def test_the_base_is_exported_and_torch_free():
    from torchrl_fl import errors

    assert torchrl_fl.TorchrlFLError is errors.TorchrlFLError
    assert "TorchrlFLError" in torchrl_fl.__all__
    # It imports nothing (so the torch-free automata core can derive from it).
    tree = ast.parse(inspect.getsource(errors))
    imports = [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert [ast.unparse(n) for n in imports] == ["from __future__ import annotations"]


#: Modules that still raise a bare ValueError (to be moved onto a TorchrlFLError subclass).
BARE_VALUE_ERRORS = {"torchrl_fl/modules/networks.py", "torchrl_fl/transforms/_rows.py"}


def _bare_value_errors(source: str) -> list[int]:
    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Raise) and node.exc is not None:
            exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if isinstance(exc, ast.Name) and exc.id == "ValueError":
                lines.append(node.lineno)
    return lines


def test_no_module_raises_a_bare_value_error():
    root = Path(torchrl_fl.__file__).resolve().parent
    found = {}
    for path in sorted(root.rglob("*.py")):
        name = path.relative_to(root.parent).as_posix()
        lines = _bare_value_errors(path.read_text(encoding="utf-8"))
        if lines and name not in BARE_VALUE_ERRORS:
            found[name] = lines
    assert found == {}
    assert _bare_value_errors("def f():\n    raise ValueError('x')\n") == [2]
    assert _bare_value_errors("raise AlphabetError('x')\n") == []
