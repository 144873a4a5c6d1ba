"""The paper's constraints as presets, and the action alphabets of its games.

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

from .alphabet import ActionAlphabet, check_symbols
from .dfa import DFA
from .errors import AlphabetError, AutomataError
from .regex import compile_regex

__all__ = [
    "MINATAR_PROPOSITIONS",
    "applicable",
    "build_state_conditioned",
    "minatar_propositions",
    "state_conditioned",
    "state_conditioned_for",
    "state_conditioned_names",
    "MOVES",
    "alphabet_for",
    "build",
    "describe",
    "games",
    "names",
    "pattern",
]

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

_GAMES = (
    "ALE/Breakout-v5",
    "ALE/SpaceInvaders-v5",
    "ALE/Seaquest-v5",
    "MinAtar/Breakout-v1",
    "MinAtar/SpaceInvaders-v1",
    "MinAtar/Seaquest-v1",
)
_MINATAR_NAMES = {"n": "NOOP", "l": "LEFT", "u": "UP", "r": "RIGHT", "d": "DOWN", "f": "FIRE"}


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
        "Never 2, 3 or 4 moves in a row (any of the 8 directions, with or without fire) "
        "that bring the agent back to where it started; NOOP and FIRE break the window.",
        _2d_dithering,
    ),
    "no-2d-overactuating": (
        "Never four moves in a row that share a component (left, right, up or down), "
        "diagonals included: '.* (L{4} | R{4} | U{4} | D{4})'.",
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
        raise AutomataError(f"Unknown preset {name!r}: expected one of {list(names())}.") from None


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


def describe(name: str) -> str:
    """A one-sentence description of a preset.

    Args:
        name: One of :func:`names`.

    Returns:
        The description.

    Raises:
        AutomataError: If ``name`` is not a preset (the message lists them).

    Example:
        >>> describe("no-1d-dithering")
        "Never left, right, left, right in a row: '.* (l r){2}'."
    """
    return _preset(name)[0]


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


def games() -> tuple[str, ...]:
    """The env ids of the paper's games, in ALE and MinAtar versions.

    Returns:
        The ids accepted by :func:`alphabet_for`.

    Example:
        >>> games()[0]
        'ALE/Breakout-v5'
    """
    return _GAMES


@functools.cache
def _register_envs() -> None:
    import gymnasium

    try:
        import ale_py
    except ImportError:  # pragma: no cover - ale-py is a dependency
        pass
    else:
        gymnasium.register_envs(ale_py)
    try:
        import minatar.gym
    except ImportError:  # pragma: no cover - minatar is a dependency
        pass
    else:
        minatar.gym.register_envs()


def _alphabet_of_env(env: object) -> ActionAlphabet:
    unwrapped = getattr(env, "unwrapped", env)
    get_action_meanings = getattr(unwrapped, "get_action_meanings", None)
    if callable(get_action_meanings):  # ALE
        return ActionAlphabet.from_action_meanings(list(get_action_meanings()))
    action_map = getattr(getattr(getattr(unwrapped, "game", None), "env", None), "action_map", None)
    action_set = getattr(unwrapped, "action_set", None)
    if action_map is not None and action_set is not None:  # MinAtar
        symbols = [action_map[int(a)] for a in action_set]
        return ActionAlphabet(symbols, [_MINATAR_NAMES.get(s, s) for s in symbols])
    raise AlphabetError(
        f"Cannot read the action meanings of {env!r}: expected an ALE env "
        "(get_action_meanings()) or a MinAtar env (game.env.action_map); for another env, "
        "build an ActionAlphabet from its actions' symbols."
    )


@functools.cache
def _alphabet_of_id(env_id: str) -> ActionAlphabet:
    import gymnasium

    _register_envs()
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
    f``) are its symbols. Env ids register the ALE and MinAtar envs
    themselves, and their alphabets are cached per id.

    Args:
        env: An env id (one of :func:`games`, or another registered ALE or
            MinAtar id) or a gymnasium env.

    Returns:
        The alphabet, with the env's action meanings as action names.

    Raises:
        AutomataError: If the id is unknown (the message lists :func:`games`) or
            the env's action meanings cannot be read.

    Example:
        >>> alphabet_for("MinAtar/Breakout-v1").action_symbols
        ('n', 'l', 'r')
    """
    if isinstance(env, str):
        return _alphabet_of_id(env)
    return _alphabet_of_env(env)


# ------------------------------------------------- state-conditioned presets
#: The propositions of each MinAtar game (read from its observation channels by
#: :class:`torchrl_fl.transforms.MinAtarLabels`): names, and exclusive groups.
MINATAR_PROPOSITIONS: Mapping[str, tuple[tuple[str, ...], tuple[tuple[str, ...], ...]]] = {
    "breakout": (("ball-left", "ball-right", "ball-low"), (("ball-left", "ball-right"),)),
    "space_invaders": (("alien-above", "bullet-near", "bullet-above"), ()),
    "seaquest": (("near-surface", "no-divers", "six-divers", "oxygen-low"),
                 (("no-divers", "six-divers"),)),
}

#: State-conditioned presets: name -> (MinAtar game, pattern, why a designer wants it).
_STATE_PRESETS: dict[str, tuple[str, str, str]] = {
    "breakout-no-moving-away": (
        "breakout", ".* (l<ball-right & ball-low> | r<ball-left & ball-low>)",
        "Moving the paddle away from a ball that is about to reach it loses the ball.",
    ),
    "breakout-no-dithering-under-ball": (
        "breakout", ".* (l r){2} & .* <ball-low>{4}",
        "Left-right jitter while the ball comes down wastes the steps that decide the catch.",
    ),
    "si-no-blind-fire": (
        "space_invaders", ".* f<!alien-above>",
        "A shot with no alien in the cannon's column cannot hit, and it starts the reload delay.",
    ),
    "si-no-standing-under-fire": (
        "space_invaders", ".* [n f]<bullet-above>",
        "Staying in the column of an incoming enemy bullet costs the cannon.",
    ),
    "si-no-dithering-unless-dodging": (
        "space_invaders", ".* (l r){2} & .* <!bullet-near>{4}",
        "Dithering is wasted movement, unless it dodges an enemy bullet near the cannon.",
    ),
    "seaquest-no-empty-surfacing": (
        "seaquest", ".* u<near-surface & no-divers>",
        "Surfacing without a rescued diver ends the game in MinAtar Seaquest.",
    ),
    "seaquest-no-diving-low-oxygen": (
        "seaquest", ".* d<oxygen-low>",
        "Diving deeper with little oxygen left risks running out before reaching the surface.",
    ),
    "seaquest-no-lingering-with-six-divers": (
        "seaquest", ".* [n l r d f]<six-divers>{3}",
        "With six divers aboard the sub should head up: three steps that do not lose the bonus.",
    ),
    "ale-breakout-no-moving-away": (
        "ale_breakout", ".* (l<ball-right & ball-low> | r<ball-left & ball-low>)",
        "As breakout-no-moving-away, on ALE Breakout with labels read from the RAM.",
    ),
}


def minatar_propositions(game: str):
    """The declared propositions of a MinAtar game (``"breakout"``, ``"space_invaders"``, ...).

    ``"ale_breakout"`` (labels from ALE Breakout's RAM) has Breakout's.

    Raises:
        AutomataError: If the game has none.

    Example:
        >>> minatar_propositions("seaquest").names
        ('near-surface', 'no-divers', 'six-divers', 'oxygen-low')
    """
    from .propositions import Propositions

    if game == "ale_breakout":  # AtariBreakoutRAMLabels: the same propositions as MinAtar's
        game = "breakout"
    try:
        names_, exclusive = MINATAR_PROPOSITIONS[game]
    except (KeyError, TypeError):
        raise AutomataError(
            f"Unknown MinAtar game {game!r}: expected one of {list(MINATAR_PROPOSITIONS)}."
        ) from None
    return Propositions(names_, exclusive=exclusive)


def state_conditioned_names(game: str | None = None) -> tuple[str, ...]:
    """The state-conditioned presets (of one MinAtar game, or all).

    Example:
        >>> state_conditioned_names("space_invaders")
        ('si-no-blind-fire', 'si-no-standing-under-fire', 'si-no-dithering-unless-dodging')
    """
    return tuple(n for n, (g, _, _) in _STATE_PRESETS.items() if game is None or g == game)


_STATE_GAMES = {"MinAtar/Breakout": "breakout", "MinAtar/SpaceInvaders": "space_invaders",
                "MinAtar/Seaquest": "seaquest", "ALE/Breakout": "ale_breakout"}


def state_conditioned_for(env_id: str) -> tuple[str, ...]:
    """The state-conditioned presets whose labels an env id provides (none if unknown).

    Example:
        >>> state_conditioned_for("MinAtar/Seaquest-v1")[0]
        'seaquest-no-empty-surfacing'
        >>> state_conditioned_for("ALE/Breakout-v5"), state_conditioned_for("CartPole-v1")
        (('ale-breakout-no-moving-away',), ())
    """
    game = _STATE_GAMES.get(env_id.rsplit("-", 1)[0]) if isinstance(env_id, str) else None
    return () if game is None else state_conditioned_names(game)


def state_conditioned(name: str) -> tuple[str, str, str]:
    """``(game, pattern, why)`` of a state-conditioned preset.

    Raises:
        AutomataError: If ``name`` is not one (the message lists them).

    Example:
        >>> state_conditioned("si-no-blind-fire")[1]
        '.* f<!alien-above>'
    """
    try:
        return _STATE_PRESETS[name]
    except (KeyError, TypeError):
        raise AutomataError(
            f"Unknown state-conditioned preset {name!r}: expected one of "
            f"{list(_STATE_PRESETS)}."
        ) from None


def build_state_conditioned(name: str, symbols: Sequence[str] | ActionAlphabet):
    """The :class:`~torchrl_fl.automata.LabeledDFA` of a state-conditioned preset.

    Example:
        >>> ldfa = build_state_conditioned("si-no-blind-fire", ["n", "l", "r", "f"])
        >>> ldfa.used, ldfa.num_states
        (('alien-above',), 2)
    """
    from .regex import compile_guarded

    game, text, _ = state_conditioned(name)
    return compile_guarded(text, check_symbols(symbols), minatar_propositions(game))
