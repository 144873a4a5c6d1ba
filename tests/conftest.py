"""Shared pytest configuration, and the marking of the tests that need a game emulator.

A test needs an emulator (``ale-py`` or ``minatar``, the extras ``[atari]``
and ``[minatar]``) when it makes one of the paper's games. The collection hook
marks those ``emulator`` (so CI's library job, installed without the game
extras, runs ``-m "not emulator"``), read from what the test names: its
parameters (ids and values), and the code of the test function, of its
fixtures and of the helpers of its own module that it calls, with the
module-level constants they read. A game is named by its env id (``ALE/...``,
``MinAtar/...``) in a string, by an import of the emulator's module, or by
the capability axis value of a game stack (``minatar``, ``ale-pixels``,
``ale-ram``) as a parameter or a whole string. Helpers imported
from other modules are not read: they take the game as an argument, which the
test names. :data:`NEEDS_NO_EMULATOR` lists the tests that name the emulators
to block them, and run without them.
"""

from __future__ import annotations

import logging
import os
import re
import types

import pytest

#: A string that names a game: an env id of the ALE or MinAtar namespace in it...
GAME_ID = re.compile(r"MinAtar/|ALE/")
#: ...or one of the capability matrix's game stacks, as the whole string.
GAME_STACKS = frozenset({"minatar", "ale-pixels", "ale-ram"})
#: A game stack quoted in the repr of a parameter (a scenario's ``env='minatar'``).
QUOTED_STACK = re.compile(r"'(minatar|ale-pixels|ale-ram)'")

#: The emulators' modules: a test that imports one (or reads an attribute so named) needs it.
EMULATOR_MODULES = frozenset({"ale_py", "minatar"})

#: Tests (node-id prefixes) that name an emulator only to block it.
NEEDS_NO_EMULATOR = ("tests/games/test_optional.py::",)


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "docs: slow documentation tests (tutorials as scripts and notebooks, the Sphinx "
        "build and the headless-browser check); deselect with -m 'not docs'",
    )


def _names_a_game(value, module: str, seen: set[int]) -> bool:
    """Whether ``value`` (a constant, or a function or class of ``module``) names a game."""
    if id(value) in seen:
        return False
    seen.add(id(value))
    if isinstance(value, str):
        return bool(GAME_ID.search(value)) or value in GAME_STACKS
    if isinstance(value, (tuple, list, set, frozenset)):
        return any(_names_a_game(v, module, seen) for v in value)
    if isinstance(value, dict):
        return any(_names_a_game(v, module, seen) for item in value.items() for v in item)
    if isinstance(value, types.FunctionType) and value.__module__ == module:
        return _code_names_a_game(value.__code__, value.__globals__, module, seen)
    if isinstance(value, type) and value.__module__ == module:
        return any(_names_a_game(v, module, seen) for v in vars(value).values())
    return False


def _code_names_a_game(code: types.CodeType, namespace: dict, module: str, seen: set[int]) -> bool:
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            if _code_names_a_game(const, namespace, module, seen):
                return True
        elif _names_a_game(const, module, seen):
            return True
    return any(name in EMULATOR_MODULES or _names_a_game(namespace.get(name), module, seen)
               for name in code.co_names)


def needs_emulator(item: pytest.Item) -> bool:
    """Whether a collected test makes one of the paper's games (see the module doc)."""
    if item.nodeid.startswith(NEEDS_NO_EMULATOR):
        return False
    callspec = getattr(item, "callspec", None)
    if callspec is not None and (GAME_ID.search(callspec.id) or any(
            _names_a_game(v, "", set()) or QUOTED_STACK.search(repr(v))
            for v in callspec.params.values())):
        return True
    function = getattr(item, "function", None)
    if function is not None and _names_a_game(function, function.__module__, set()):
        return True
    definitions = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    return any(_names_a_game(d.func, d.func.__module__, set())
               for defs in definitions.values() for d in defs
               if d.func.__module__.startswith("tests"))


def pytest_collection_modifyitems(config, items):
    for item in items:
        if needs_emulator(item):
            item.add_marker(pytest.mark.emulator)


@pytest.fixture
def restore_cli_state():
    """Undo what the CLI's ``main`` configures: logging and TorchRL's env variables."""
    root = logging.getLogger()
    handlers, level, env = root.handlers[:], root.level, dict(os.environ)
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
    os.environ.clear()
    os.environ.update(env)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module of tiny-tensor tests (intra-op threads only add contention)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session", autouse=True)
def sb3_logs_in_pytest_temp(tmp_path_factory):
    """Stable-Baselines3's ``learn`` makes a log folder ``$TMPDIR/SB3-<time>`` on every call
    unless ``SB3_LOGDIR`` names one: point it into pytest's own temp folder."""
    previous = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3-logs"))
    yield
    if previous is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = previous
