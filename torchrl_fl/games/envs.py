"""The paper's games as Gymnasium envs: their ids, their emulators and their action alphabets.

The ALE games need ``ale-py`` (``pip install torchrl_fl[atari]``) and the
MinAtar games ``minatar`` (``pip install torchrl_fl[minatar]``). Neither is a
dependency of the library: an emulator is imported when an env of its
namespace is first made (:func:`register_envs`), and a missing one raises an
:class:`EmulatorMissingError` that names the package and the extra to install.

A Box (continuous) env has no action meanings: its symbols come from an
:class:`~torchrl_fl.automata.ActionPartition`, and :func:`alphabet_for` says
so, naming the continuous-control presets of its id
(:mod:`torchrl_fl.games.mujoco`).

An alphabet is read from the env's own action meanings (:func:`alphabet_for`):
the ALE's ``get_action_meanings()``, or MinAtar's action map (MinAtar has no
``get_action_meanings()``; its action names ``n l u r d f`` are the symbols).
Those of the paper's six games are kept as data (:data:`ACTION_MEANINGS`,
checked against the envs by the tests), so their constraints are built
without an emulator; only making an env needs one.

Example:
    >>> games()[3]
    'MinAtar/Breakout-v1'
    >>> alphabet_for("MinAtar/Breakout-v1").action_symbols
    ('n', 'l', 'r')
"""

from __future__ import annotations

import functools
import importlib
from types import ModuleType
from typing import NamedTuple

from torchrl_fl.automata.alphabet import ActionAlphabet
from torchrl_fl.automata.errors import AlphabetError, AutomataError
from torchrl_fl.errors import TorchrlFLError

__all__ = ["ACTION_MEANINGS", "EMULATORS", "Emulator", "EmulatorMissingError", "alphabet_for",
           "emulator_for", "games", "register_envs", "register_envs_for", "require_emulator"]

_MOVES_WITH_FIRE = ("UP", "RIGHT", "LEFT", "DOWN", "UPRIGHT", "UPLEFT", "DOWNRIGHT", "DOWNLEFT")
#: The action meanings of the paper's games, as their envs give them: the ALE's
#: ``get_action_meanings()``, MinAtar's action names (its symbols) in action order.
ACTION_MEANINGS: dict[str, tuple[str, ...]] = {
    "ALE/Breakout-v5": ("NOOP", "FIRE", "RIGHT", "LEFT"),
    "ALE/SpaceInvaders-v5": ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"),
    "ALE/Seaquest-v5": ("NOOP", "FIRE", *_MOVES_WITH_FIRE, *(f"{m}FIRE" for m in _MOVES_WITH_FIRE)),
    "MinAtar/Breakout-v1": ("n", "l", "r"),
    "MinAtar/SpaceInvaders-v1": ("n", "l", "r", "f"),
    "MinAtar/Seaquest-v1": ("n", "l", "u", "r", "d", "f"),
}
_GAMES = tuple(ACTION_MEANINGS)
#: MinAtar's action names (its symbols) and the ALE meanings they stand for.
_MINATAR_NAMES = {"n": "NOOP", "l": "LEFT", "u": "UP", "r": "RIGHT", "d": "DOWN", "f": "FIRE"}


class Emulator(NamedTuple):
    """A game emulator: the module to import, the package that installs it, and its extra.

    Attributes:
        module: The Python module (``"ale_py"``).
        package: The package on the registry (``"ale-py"``).
        extra: The extra of torchrl_fl that installs it (``"atari"``).
    """

    module: str
    package: str
    extra: str


#: The emulator of each env-id namespace.
EMULATORS: dict[str, Emulator] = {
    "ALE": Emulator("ale_py", "ale-py", "atari"),
    "MinAtar": Emulator("minatar", "minatar", "minatar"),
}


class EmulatorMissingError(TorchrlFLError):
    """A game's emulator is not installed; the message names the package and the extra."""


def games() -> tuple[str, ...]:
    """The env ids of the paper's games, in ALE and MinAtar versions.

    Returns:
        The ids accepted by :func:`alphabet_for`.

    Example:
        >>> games()[0]
        'ALE/Breakout-v5'
    """
    return _GAMES


def emulator_for(env_id: str) -> Emulator | None:
    """The emulator an env id's namespace needs (``None`` for other ids).

    Example:
        >>> emulator_for("ALE/Seaquest-v5").extra, emulator_for("CartPole-v1")
        ('atari', None)
    """
    namespace, _, _ = env_id.partition("/") if isinstance(env_id, str) else ("", "", "")
    return EMULATORS.get(namespace)


def require_emulator(namespace: str, needed_by: str | None = None) -> ModuleType:
    """Import the emulator of ``namespace`` (``"ALE"`` or ``"MinAtar"``).

    Args:
        namespace: A key of :data:`EMULATORS`.
        needed_by: What needs it (an env id), for the message.

    Returns:
        The emulator's module.

    Raises:
        EmulatorMissingError: If it is not installed (the message names the
            package and the extra that installs it).
        TorchrlFLError: If ``namespace`` is not one of :data:`EMULATORS`.

    Example:
        >>> require_emulator("MinAtar").__name__
        'minatar'
    """
    emulator = EMULATORS.get(namespace)
    if emulator is None:
        raise TorchrlFLError(
            f"Unknown emulator namespace {namespace!r}: expected one of {list(EMULATORS)}."
        )
    try:
        return importlib.import_module(emulator.module)
    except ImportError as error:
        what = f"{needed_by!r}" if needed_by else f"The {namespace} games"
        raise EmulatorMissingError(
            f"{what} needs the {namespace} emulator {emulator.package!r}, which cannot be "
            f"imported ({error}); expected it installed: pip install "
            f"'torchrl_fl[{emulator.extra}]' (or pip install {emulator.package})."
        ) from error


def register_envs_for(env_id: str) -> None:
    """Register what ``env_id`` needs with Gymnasium, before the env is made.

    Args:
        env_id: A gymnasium id. An ``ALE/...`` or ``MinAtar/...`` id needs its
            emulator; for another id, every installed emulator is registered
            (ale-py also registers ids outside its namespace, ``Breakout-v4``).

    Raises:
        EmulatorMissingError: If the id's emulator is not installed (the message
            names the id, the package and the extra).

    Example:
        >>> register_envs_for("MinAtar/Breakout-v1")
        >>> import gymnasium
        >>> "MinAtar/Breakout-v1" in gymnasium.registry
        True
    """
    if emulator_for(env_id) is None:
        register_envs()
        return
    namespace = env_id.partition("/")[0]
    require_emulator(namespace, needed_by=env_id)
    register_envs(namespace)


@functools.cache
def register_envs(namespace: str | None = None) -> None:
    """Register the env ids of an emulator with Gymnasium (once per process).

    Args:
        namespace: ``"ALE"`` or ``"MinAtar"``: that emulator's ids, which must be
            installed; ``None``: the ids of every emulator that is installed.

    Raises:
        EmulatorMissingError: If the emulator ``namespace`` names is not installed.
    """
    if namespace is None:
        for name in EMULATORS:
            try:
                register_envs(name)
            except EmulatorMissingError:
                continue
        return
    import gymnasium

    module = require_emulator(namespace)
    if namespace == "ALE":
        gymnasium.register_envs(module)
    # Registered already (a user's own register_envs()): a second time would make
    # Gymnasium warn "Overriding environment ... already in registry" once per game.
    elif "MinAtar/Breakout-v1" not in gymnasium.registry:
        importlib.import_module("minatar.gym").register_envs()


def _alphabet_of_meanings(namespace: str, meanings: tuple[str, ...]) -> ActionAlphabet:
    if namespace == "ALE":
        return ActionAlphabet.from_action_meanings(list(meanings))
    return ActionAlphabet(list(meanings), [_MINATAR_NAMES.get(s, s) for s in meanings])


def _alphabet_of_env(env: object) -> ActionAlphabet:
    unwrapped = getattr(env, "unwrapped", env)
    get_action_meanings = getattr(unwrapped, "get_action_meanings", None)
    if callable(get_action_meanings):  # ALE
        return _alphabet_of_meanings("ALE", tuple(get_action_meanings()))
    action_map = getattr(getattr(getattr(unwrapped, "game", None), "env", None), "action_map", None)
    action_set = getattr(unwrapped, "action_set", None)
    if action_map is not None and action_set is not None:  # MinAtar
        return _alphabet_of_meanings("MinAtar", tuple(action_map[int(a)] for a in action_set))
    space = getattr(env, "action_space", None)
    if getattr(space, "low", None) is not None and getattr(space, "high", None) is not None:
        from torchrl_fl.games import mujoco

        spec = getattr(unwrapped, "spec", None)
        env_id = getattr(spec, "id", None)
        offered = [n for n, p in mujoco.CONTINUOUS_PRESETS.items() if env_id in p.envs]
        raise AlphabetError(
            f"Cannot read the action meanings of {env!r}: its action space {space} is a Box "
            "(continuous actions), whose symbols come from a partition of the actions: "
            "expected an ActionPartition (ActionPartition.sign, .bins, .grid, ...), or a "
            "continuous-control preset through Constraint.from_preset(name, env=...)"
            + (f" (those of {env_id!r}: {offered})." if offered else
               " (the continuous-control presets and their envs: "
               f"{ {n: p.envs[-1] for n, p in mujoco.CONTINUOUS_PRESETS.items()} }).")
        )
    raise AlphabetError(
        f"Cannot read the action meanings of {env!r}: expected an ALE env "
        "(get_action_meanings()) or a MinAtar env (game.env.action_map); for another env, "
        "build an ActionAlphabet from its actions' symbols."
    )


@functools.cache
def _alphabet_of_id(env_id: str) -> ActionAlphabet:
    import gymnasium

    register_envs()  # the installed emulators' ids, for the env the caller makes next
    if env_id in ACTION_MEANINGS:
        return _alphabet_of_meanings(env_id.partition("/")[0], ACTION_MEANINGS[env_id])
    register_envs_for(env_id)
    try:
        env = gymnasium.make(env_id)
    except gymnasium.error.Error as err:
        raise AutomataError(
            f"Unknown game {env_id!r}: expected one of {list(games())} "
            "(or another registered ALE or MinAtar env id)."
        ) from err
    try:
        return _alphabet_of_env(env)
    finally:
        env.close()


def alphabet_for(env: str | object) -> ActionAlphabet:
    """The action alphabet of a game, from the env's own action meanings.

    ALE meanings go through
    :meth:`ActionAlphabet.from_action_meanings
    <torchrl_fl.automata.alphabet.ActionAlphabet.from_action_meanings>` (fire
    variants share the move's symbol); MinAtar's action names (``n l u r d
    f``) are its symbols. The paper's games are read from
    :data:`ACTION_MEANINGS`, without an emulator; another id is made (its
    emulator registered, :func:`register_envs_for`) and read. Every installed
    emulator's ids are registered, and alphabets are cached per id.

    Args:
        env: An env id (one of :func:`games`, or another registered ALE or
            MinAtar id) or a gymnasium env.

    Returns:
        The alphabet, with the env's action meanings as action names.

    Raises:
        AutomataError: If the id is unknown (the message lists :func:`games`) or
            the env's action meanings cannot be read.
        EmulatorMissingError: If the id is not one of the paper's games and its
            emulator (``ALE/...``: ale-py, ``MinAtar/...``: minatar) is not installed.

    Example:
        >>> alphabet_for("ALE/Breakout-v5").action_symbols
        ('n', 'f', 'r', 'l')
    """
    if isinstance(env, str):
        return _alphabet_of_id(env)
    return _alphabet_of_env(env)
