"""The paper's constraints as presets over any action alphabet.

Movement symbols are ``u d l r`` and the diagonals ``ul ur dl dr`` (single
symbols); ``n`` is NOOP and ``f`` FIRE, and a move with fire shares the move's
symbol. A preset is a pattern built for the symbols at hand (symbols that an
alphabet lacks, such as MinAtar's diagonals, are simply absent) and compiled
with :func:`~torchrl_fl.automata.regex.compile_regex`:

- ``no-1d-dithering``: ``.* (l r){2}``.
- ``no-1d-overactuating``: ``.* (l{4} | r{4})``. The 1D presets read only the
  pure horizontal moves ``l`` and ``r``; every other symbol breaks them.
- ``no-2d-dithering``: the last k actions, for some k in {2, 3, 4}, are all
  movement actions whose displacements (``u`` = (0, 1), ``ur`` = (1, 1), ...)
  sum to zero. Built from this definition: the pattern is ``.*`` followed by
  the union of every zero-sum window of moves (windows with a shorter
  zero-sum suffix are implied by that suffix and left out).
- ``no-2d-overactuating``: ``.* (L{4} | R{4} | U{4} | D{4})`` where a group
  holds every move with that component (L = ``[l ul dl]``); empty groups
  are left out.

The follow-up paper's continuous-control constraints (arXiv 1910.01074) are
presets over a partition of a MuJoCo env's Box actions
(:func:`continuous_names`: ``halfcheetah-dithering``,
``halfcheetah-overactuation``, and ``reacher-revisit``, which is also
state-conditioned); each builds its own
:class:`~torchrl_fl.automata.ActionPartition` (:func:`build_continuous`, from
:mod:`torchrl_fl.games.mujoco`) and applies to its own envs only.

The paper's games live in :mod:`torchrl_fl.games`, which this module does not
import until a game is reached: their env ids and alphabets (:func:`games`,
:func:`alphabet_for`, from :mod:`torchrl_fl.games.envs`) and the
state-conditioned presets with the labelings they read
(:func:`state_conditioned_names`, :data:`LABELINGS`, ..., from
:mod:`torchrl_fl.games.labelings`) are reachable here as before, loaded from
there on first use. A game's emulator
is imported only when its env is made, and a missing one raises an error
naming the extra to install (``pip install torchrl_fl[minatar]`` or
``[atari]``).

Example:
    >>> names()
    ('no-1d-dithering', 'no-1d-overactuating', 'no-2d-dithering', 'no-2d-overactuating')
    >>> dfa = build("no-1d-dithering", ["n", "f", "r", "l"])
    >>> dfa.num_states, dfa.accepts("r r l r l r".split())
    (5, True)
    >>> pattern("no-2d-overactuating", ["n", "l", "u", "r", "d", "f"])
    '.* ([l]{4} | [r]{4} | [u]{4} | [d]{4})'
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from torchrl_fl._lazy import lazy_attributes

from .alphabet import ActionAlphabet, check_symbols
from .dfa import DFA
from .errors import AlphabetError, AutomataError
from .labeled import LabeledDFA
from .partition import ActionPartition
from .regex import compile_regex

_GAME_LABELINGS = "torchrl_fl.games.labelings"
_GAME_ENVS = "torchrl_fl.games.envs"
_GAME_MUJOCO = "torchrl_fl.games.mujoco"
#: The games' names reachable here, loaded from torchrl_fl.games on first use
#: (see the module doc): name -> the module that defines it.
_FROM_GAMES = {
    **dict.fromkeys(("LABELINGS", "MINATAR_PROPOSITIONS", "Labeling", "build_state_conditioned",
                     "labeling_for", "labeling_of", "minatar_propositions", "state_conditioned",
                     "state_conditioned_for", "state_conditioned_names"), _GAME_LABELINGS),
    **dict.fromkeys(("alphabet_for", "games"), _GAME_ENVS),
    **dict.fromkeys(("CONTINUOUS_PRESETS", "ContinuousPreset", "continuous_names",
                     "continuous_preset"), _GAME_MUJOCO),
}

__all__ = [
    "MOVES",
    "applicable",
    "build",
    "build_continuous",
    "check_applies",
    "describe",
    "names",
    "pattern",
    "unknown_preset",
    *_FROM_GAMES,
]

__getattr__, __dir__ = lazy_attributes(globals(), _FROM_GAMES)


def _labelings():
    from torchrl_fl.games import labelings

    return labelings


def _mujoco():
    from torchrl_fl.games import mujoco

    return mujoco


def _is_continuous(name: object) -> bool:
    # the paper's action presets first: they need no game module
    return (isinstance(name, str) and name not in _PRESETS
            and name in _mujoco().CONTINUOUS_PRESETS)


#: Displacement ``(dx, dy)`` of each movement symbol (right and up positive).
MOVES: Mapping[str, tuple[int, int]] = {
    "u": (0, 1),
    "d": (0, -1),
    "l": (-1, 0),
    "r": (1, 0),
    "ul": (-1, 1),
    "ur": (1, 1),
    "dl": (-1, -1),
    "dr": (1, -1),
}

def _cannot_apply(name: str, symbols: tuple[str, ...], needs: str) -> AlphabetError:
    return AlphabetError(
        f"Preset {name!r} cannot apply to the symbols {list(symbols)}: expected {needs}."
    )


def _1d_dithering(symbols: tuple[str, ...]) -> str:
    if "l" not in symbols or "r" not in symbols:
        raise _cannot_apply("no-1d-dithering", symbols, "both 'l' and 'r'")
    return ".* (l r){2}"


def _1d_overactuating(symbols: tuple[str, ...]) -> str:
    runs = [f"{s}{{4}}" for s in ("l", "r") if s in symbols]
    if not runs:
        raise _cannot_apply("no-1d-overactuating", symbols, "'l' or 'r'")
    return f".* ({' | '.join(runs)})"


def _zero_sum(window: Sequence[str]) -> bool:
    return sum(MOVES[s][0] for s in window) == 0 and sum(MOVES[s][1] for s in window) == 0


def _require_vertical(name: str, symbols: tuple[str, ...]) -> None:
    # A 2D preset on a 1D game would silently be its 1D cousin (or something close
    # to it); say so and point to the 1D preset instead.
    if not any(s in MOVES and MOVES[s][1] != 0 for s in symbols):
        raise _cannot_apply(
            name, symbols, f"a vertical move (u, d or a diagonal); use {name.replace('2d', '1d')!r}"
        )


def _2d_dithering(symbols: tuple[str, ...]) -> str:
    _require_vertical("no-2d-dithering", symbols)
    moves = [s for s in symbols if s in MOVES]
    windows = [
        window
        for k in (2, 3, 4)
        for window in itertools.product(moves, repeat=k)
        if _zero_sum(window) and not any(_zero_sum(window[i:]) for i in range(1, k - 1))
    ]
    if not windows:
        raise _cannot_apply("no-2d-dithering", symbols, "two opposite moves (such as 'l' and 'r')")
    return f".* ({' | '.join(' '.join(window) for window in windows)})"


def _2d_overactuating(symbols: tuple[str, ...]) -> str:
    _require_vertical("no-2d-overactuating", symbols)
    groups = []
    for axis, sign in ((0, -1), (0, 1), (1, 1), (1, -1)):  # L, R, U, D
        group = [s for s in symbols if s in MOVES and MOVES[s][axis] == sign]
        if group:
            groups.append(f"[{' '.join(group)}]{{4}}")
    return f".* ({' | '.join(groups)})"


_PRESETS: dict[str, tuple[str, Callable[[tuple[str, ...]], str]]] = {
    "no-1d-dithering": (
        "Never left, right, left, right in a row: '.* (l r){2}'.",
        _1d_dithering,
    ),
    "no-1d-overactuating": (
        "Never the same horizontal move four times in a row: '.* (l{4} | r{4})'.",
        _1d_overactuating,
    ),
    "no-2d-dithering": (
        "Never 2, 3 or 4 moves in a row (any of the game's moves, diagonals included where "
        "it has them; a move with fire counts as the move) that bring the agent back to where "
        "it started; NOOP and FIRE break the window.",
        _2d_dithering,
    ),
    "no-2d-overactuating": (
        "Never four moves in a row that share a component (left, right, up or down; a "
        "diagonal, where the game has them, shares both of its components): "
        "'.* (L{4} | R{4} | U{4} | D{4})'.",
        _2d_overactuating,
    ),
}


def names() -> tuple[str, ...]:
    """The preset names.

    Returns:
        The names, in a fixed order.

    Example:
        >>> "no-2d-dithering" in names()
        True
    """
    return tuple(_PRESETS)


def _preset(name: str) -> tuple[str, Callable[[tuple[str, ...]], str]]:
    try:
        return _PRESETS[name]
    except (KeyError, TypeError):
        labelings = _labelings()
        if isinstance(name, str) and name in labelings.state_conditioned_names():
            raise AutomataError(
                f"Preset {name!r} is state-conditioned (labels of "
                f"{labelings.labeling_text(name)}): it has no action-only pattern; use "
                "build_state_conditioned, or Constraint.from_preset, which builds both kinds."
            ) from None
        if _is_continuous(name):
            envs = " or ".join(_mujoco().continuous_preset(name).envs)
            raise AutomataError(
                f"Preset {name!r} is a continuous-control preset over a partition of the Box "
                f"actions of {envs}: it has no pattern over a discrete alphabet; use "
                f"build_continuous({name!r}, ...), or Constraint.from_preset({name!r}, "
                "env=...), which builds its partition."
            ) from None
        raise unknown_preset(name) from None


def unknown_preset(name: object) -> AutomataError:
    """The error for a name that is no preset: every preset, by kind (and game).

    Example:
        >>> str(unknown_preset("no-jumping")).split(", or ")[0]
        "Unknown preset 'no-jumping': expected an action preset, one of ['no-1d-dithering', \
'no-1d-overactuating', 'no-2d-dithering', 'no-2d-overactuating'] (on any game whose actions fit)"
    """
    every = {n: list(p.envs) for n, p in _mujoco().CONTINUOUS_PRESETS.items()}
    return AutomataError(
        f"Unknown preset {name!r}: expected an action preset, one of {list(names())} (on any "
        "game whose actions fit), or a state-conditioned preset, each on its game only: "
        f"{_labelings().every_state_conditioned()}, or a continuous-control preset, each on "
        f"its MuJoCo envs only: {every}."
    )


def applicable(symbols: Sequence[str] | ActionAlphabet) -> tuple[str, ...]:
    """The presets that apply to an alphabet, in :func:`names` order.

    The 1D presets need horizontal moves, the 2D presets a vertical one.

    Args:
        symbols: an :class:`ActionAlphabet` or its distinct symbols.

    Returns:
        The names of the presets that :func:`build` accepts for ``symbols``.

    Example:
        >>> applicable(["n", "f", "r", "l"])
        ('no-1d-dithering', 'no-1d-overactuating')
    """
    symbols = check_symbols(symbols)
    fits = []
    for name in names():
        try:
            _preset(name)[1](symbols)
        except AlphabetError:
            continue
        fits.append(name)
    return tuple(fits)


def describe(name: str, symbols: Sequence[str] | ActionAlphabet | None = None) -> str:
    """A one-sentence description of a preset (with the moves of one game, if given).

    Args:
        name: One of :func:`names`.
        symbols: The alphabet (or its symbols) of the game the preset is used on:
            the description then names the moves the preset reads there.

    Returns:
        The description; for a continuous-control preset, its line (what it
        forbids and where it comes from; ``symbols``, if given, must be its
        cells' symbols).

    Raises:
        AutomataError: If ``name`` is not a preset (the message lists them), or
            it does not apply to ``symbols``.

    Example:
        >>> describe("no-1d-dithering")
        "Never left, right, left, right in a row: '.* (l r){2}'."
        >>> describe("no-2d-dithering", ["n", "l", "u", "r", "d", "f"]).split(". ")[-1]
        'Here the moves are l u r d (4 directions, no diagonals).'
        >>> describe("halfcheetah-dithering").split(". ")[-1][:43]
        'From the follow-up paper (arXiv 1910.01074)'
    """
    if _is_continuous(name):
        if symbols is not None:
            _mujoco().check_applies(name, None, symbols)
        return _mujoco().describe(name)
    text = _preset(name)[0]
    if symbols is None:
        return text
    symbols = check_symbols(symbols)
    pattern(name, symbols)  # refuses a preset that does not apply
    if name.startswith("no-1d-"):
        return f"{text} Here the moves read are l r; every other action breaks the pattern."
    moves = [s for s in symbols if s in MOVES]
    diagonals = sum(1 for s in moves if 0 not in MOVES[s])
    kind = f"{len(moves)} directions, " + (
        f"{diagonals} of them diagonal" if diagonals else "no diagonals")
    return f"{text} Here the moves are {' '.join(moves)} ({kind})."


def pattern(name: str, symbols: Sequence[str] | ActionAlphabet) -> str:
    """The regex of a preset for the given symbols.

    Args:
        name: One of :func:`names`.
        symbols: The alphabet's symbols (or the alphabet).

    Returns:
        A pattern for :func:`~torchrl_fl.automata.regex.compile_regex`.

    Raises:
        AutomataError: If ``name`` is not a preset, or the preset cannot apply to
            these symbols (e.g. ``no-1d-dithering`` without both ``l`` and ``r``).

    Example:
        >>> pattern("no-1d-overactuating", ["n", "f", "r", "l"])
        '.* (l{4} | r{4})'
    """
    return _preset(name)[1](check_symbols(symbols))


def build(name: str, symbols: Sequence[str] | ActionAlphabet) -> DFA:
    """The minimal DFA of a preset over the given symbols (cached).

    Args:
        name: One of :func:`names`.
        symbols: The alphabet's symbols (or the alphabet); they fix the DFA's
            columns.

    Returns:
        The minimal complete DFA whose accepting states are violations.

    Raises:
        AutomataError: As :func:`pattern`, or if ``symbols`` is not a valid alphabet.

    Example:
        >>> build("no-2d-dithering", ["n", "l", "u", "r", "d", "f"]).accepts("u r d l".split())
        True
    """
    return _build(name, check_symbols(symbols))


@functools.lru_cache(maxsize=64)
def _build(name: str, symbols: tuple[str, ...]) -> DFA:
    return compile_regex(pattern(name, symbols), symbols)


def build_continuous(
    name: str, action_dim: int | None = None, **parameters: Any
) -> tuple[ActionPartition, DFA | LabeledDFA]:
    """A continuous-control preset's partition and automaton (:func:`continuous_names`).

    Args:
        name: One of :func:`continuous_names`.
        action_dim: The size of the env's action, if known: the partition
            declares it, and ``joint`` must be below it.
        **parameters: The preset's parameters (``joint``, ``window``,
            ``threshold``; see :attr:`ContinuousPreset.parameters
            <torchrl_fl.games.mujoco.ContinuousPreset.parameters>`).

    Returns:
        ``(partition, automaton)``: an
        :class:`~torchrl_fl.automata.ActionPartition` and the minimal DFA over
        its symbols (a :class:`~torchrl_fl.automata.LabeledDFA` for
        ``reacher-revisit``).

    Raises:
        AutomataError: If ``name`` is not a continuous-control preset, or a
            parameter is not one of its own or out of range.

    Example:
        >>> partition, dfa = build_continuous("halfcheetah-dithering", 6, joint=1)
        >>> partition.dims, dfa.accepts("p n p n p n".split())
        ((1,), True)
    """
    if not _is_continuous(name):
        if isinstance(name, str) and (name in _PRESETS
                                      or name in _labelings().state_conditioned_names()):
            raise AutomataError(
                f"Preset {name!r} is not a continuous-control preset: expected one of "
                f"{list(_mujoco().continuous_names())} (build or build_state_conditioned "
                "build the others)."
            )
        raise unknown_preset(name)
    return _mujoco().build(name, action_dim, **parameters)


def check_applies(
    name: str,
    env_id: str | None,
    symbols: Sequence[str] | ActionAlphabet | None = None,
    *,
    option: str = "env",
    action_dim: int | None = None,
    **parameters: Any,
) -> None:
    """Refuse a preset that does not apply to a game: the one check every front end calls.

    An action preset applies where its pattern fits the game's symbols; a
    state-conditioned preset applies to the envs of its
    :class:`~torchrl_fl.games.labelings.Labeling` only (the labeler reads
    those envs' observations and no other's), and its actions must fit too
    (:func:`~torchrl_fl.games.labelings.check_state_conditioned_applies`); a
    continuous-control preset applies to its own MuJoCo envs only, with its
    own partition's symbols and parameters in range
    (:func:`~torchrl_fl.games.mujoco.check_applies`).

    Args:
        name: A preset name (action, state-conditioned or continuous-control).
        env_id: The game's env id; ``None`` when only an alphabet is known (a
            state-conditioned or continuous-control preset is then not
            checked against a game).
        symbols: The game's alphabet (or symbols); without it the actions are
            not checked.
        option: How the caller's user names the game, for the message:
            ``"env"`` (``env='X'``), ``"--game"`` (``--game X``) or
            ``"games[]"`` (``games['X']``).
        action_dim: For a continuous-control preset, the size of the env's
            action, if known (``joint`` is checked against it).
        **parameters: A continuous-control preset's parameters (``joint``,
            ...); the other presets take none.

    Raises:
        AutomataError: If ``name`` is no preset (the message lists every
            preset, saying which are state-conditioned and for which game),
            if a state-conditioned or continuous-control preset belongs to
            another game (the message names it and the ``option`` to use), if
            the preset's pattern does not fit ``symbols``, or if a parameter
            is not the preset's or out of range.

    Example:
        >>> check_applies("no-1d-dithering", "CartPole-v1", ["l", "r"])
        >>> check_applies("si-no-blind-fire", "MinAtar/SpaceInvaders-v1")
        >>> check_applies("si-no-blind-fire", "MinAtar/Breakout-v1", option="--game")
        Traceback (most recent call last):
        ...
        torchrl_fl.automata.errors.AutomataError: Preset 'si-no-blind-fire' is state-conditioned \
on the labels of MinAtarLabels('space_invaders'), which reads MinAtar/SpaceInvaders-v0 or \
MinAtar/SpaceInvaders-v1 only; it does not apply to 'MinAtar/Breakout-v1': use --game \
MinAtar/SpaceInvaders-v1 (the state-conditioned presets of 'MinAtar/Breakout-v1': \
['breakout-no-moving-away', 'breakout-no-dithering-under-ball']).
    """
    if _is_continuous(name):
        _mujoco().check_applies(name, env_id, symbols, action_dim=action_dim, option=option,
                                **parameters)
        return
    if parameters or action_dim is not None:
        given = sorted(parameters) + (["action_dim"] if action_dim is not None else [])
        if isinstance(name, str) and (name in _PRESETS
                                      or name in _labelings().state_conditioned_names()):
            raise AutomataError(
                f"Preset {name!r} takes no parameters; got {given}: expected none (the "
                "continuous-control presets take them)."
            )
    if isinstance(name, str) and name in _PRESETS:
        if symbols is not None:
            try:
                pattern(name, symbols)
            except AlphabetError as error:
                where = "" if env_id is None else f"On {env_id!r}: "
                raise AlphabetError(f"{where}{error}") from None
        return
    labelings = _labelings()
    if not isinstance(name, str) or name not in labelings.state_conditioned_names():
        raise unknown_preset(name)
    labelings.check_state_conditioned_applies(name, env_id, symbols, option=option)
