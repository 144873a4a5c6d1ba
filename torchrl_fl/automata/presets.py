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
from typing import NamedTuple

from .alphabet import ActionAlphabet, check_symbols
from .dfa import DFA
from .errors import AlphabetError, AutomataError
from .regex import compile_regex

__all__ = [
    "LABELINGS",
    "MINATAR_PROPOSITIONS",
    "Labeling",
    "applicable",
    "check_applies",
    "labeling_for",
    "labeling_of",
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
        if isinstance(name, str) and name in _STATE_PRESETS:
            raise AutomataError(
                f"Preset {name!r} is state-conditioned (labels of {_labeling_text(name)}): "
                "it has no action-only pattern; use build_state_conditioned, or "
                "Constraint.from_preset, which builds both kinds."
            ) from None
        raise _unknown(name) from None


def _unknown(name: object) -> AutomataError:
    """The error for a name that is no preset: every preset, by kind (and game)."""
    return AutomataError(f"Unknown preset {name!r}: expected {_every_preset()}.")


def _every_preset() -> str:
    state = "; ".join(f"{list(state_conditioned_names(g))} on {' or '.join(lab.envs)}"
                      for g, lab in LABELINGS.items())
    return (f"an action preset, one of {list(names())} (on any game whose actions fit), or a "
            f"state-conditioned preset, each on its game only: {state}")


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
        The description.

    Raises:
        AutomataError: If ``name`` is not a preset (the message lists them), or
            it does not apply to ``symbols``.

    Example:
        >>> describe("no-1d-dithering")
        "Never left, right, left, right in a row: '.* (l r){2}'."
        >>> describe("no-2d-dithering", ["n", "l", "u", "r", "d", "f"]).split(". ")[-1]
        'Here the moves are l u r d (4 directions, no diagonals).'
    """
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
        # Registered already (a user's own register_envs()): a second time would make
        # Gymnasium warn "Overriding environment ... already in registry" once per game.
        if "MinAtar/Breakout-v1" not in gymnasium.registry:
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


class Labeling(NamedTuple):
    """Where the labels of a state-conditioned preset come from: one labeler on its envs.

    Attributes:
        name: The labeling's name (the ``game`` of :func:`state_conditioned`).
        envs: The env ids whose observations the labeler reads; a preset of this
            labeling applies to these ids and no other.
        labeler: The labeling function, a class of :mod:`torchrl_fl.transforms.labels`.
        args: Its constructor's arguments.
        reads: The entry of the env's TensorDict the labeler reads, as the
            env stack must provide it: ``"observation"`` (MinAtar's frame) or
            ``"ram"`` (the ALE's RAM, read beside the pixels).
        observation: What that entry holds (dtype and per-env shape), for messages.
        propositions: The proposition names, in the labeler's column order.
        exclusive: Groups of propositions of which at most one holds.
    """

    name: str
    envs: tuple[str, ...]
    labeler: str
    args: tuple[str, ...]
    reads: str
    observation: str
    propositions: tuple[str, ...]
    exclusive: tuple[tuple[str, ...], ...]

    @property
    def labeler_call(self) -> str:
        """The labeler as a call, e.g. ``"MinAtarLabels('breakout')"``."""
        return f"{self.labeler}({', '.join(repr(a) for a in self.args)})"


def _minatar(game: str, env: str, channels: int) -> Labeling:
    return Labeling(game, (f"MinAtar/{env}-v0", f"MinAtar/{env}-v1"), "MinAtarLabels", (game,),
                    "observation", f"bool [10, 10, {channels}] (MinAtar {env})",
                    *MINATAR_PROPOSITIONS[game])


#: Every labeling a state-conditioned preset reads, by name: the data that pairs
#: a preset with its labeler and its envs (see :class:`Labeling`).
LABELINGS: Mapping[str, Labeling] = {
    "breakout": _minatar("breakout", "Breakout", 4),
    "space_invaders": _minatar("space_invaders", "SpaceInvaders", 6),
    "seaquest": _minatar("seaquest", "Seaquest", 10),
    "ale_breakout": Labeling("ale_breakout", ("ALE/Breakout-v5",), "AtariBreakoutRAMLabels", (),
                             "ram", "uint8 [128] (the RAM of ALE Breakout)",
                             *MINATAR_PROPOSITIONS["breakout"]),
}

#: State-conditioned presets: name -> (labeling, pattern, why a designer wants it).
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


def labeling_of(name: str) -> Labeling:
    """The :class:`Labeling` a state-conditioned preset reads: its labeler and its envs.

    Raises:
        AutomataError: If ``name`` is not a state-conditioned preset.

    Example:
        >>> labeling_of("ale-breakout-no-moving-away").labeler_call
        'AtariBreakoutRAMLabels()'
        >>> labeling_of("si-no-blind-fire").envs
        ('MinAtar/SpaceInvaders-v0', 'MinAtar/SpaceInvaders-v1')
    """
    return LABELINGS[state_conditioned(name)[0]]


def labeling_for(env_id: str) -> Labeling | None:
    """The :class:`Labeling` whose labeler reads ``env_id`` (``None`` if there is none).

    Example:
        >>> labeling_for("ALE/Breakout-v5").reads, labeling_for("CartPole-v1")
        ('ram', None)
    """
    for labeling in LABELINGS.values():
        if env_id in labeling.envs:
            return labeling
    return None


def _labeling_text(name: str) -> str:
    labeling = labeling_of(name)
    return f"{labeling.labeler_call} on {' or '.join(labeling.envs)}"


def _use(option: str, value: str) -> str:
    """How a message spells setting the game: ``--game X``, ``games['X']`` or ``env='X'``."""
    if option.startswith("-"):
        return f"{option} {value}"
    if option.endswith("[]"):
        return f"{option[:-2]}[{value!r}]"
    return f"{option}={value!r}"


def check_applies(
    name: str,
    env_id: str | None,
    symbols: Sequence[str] | ActionAlphabet | None = None,
    *,
    option: str = "env",
) -> None:
    """Refuse a preset that does not apply to a game: the one check every front end calls.

    An action preset applies where its pattern fits the game's symbols; a
    state-conditioned preset applies to the envs of its :class:`Labeling`
    only (the labeler reads those envs' observations and no other's), and
    its actions must fit too.

    Args:
        name: A preset name (action or state-conditioned).
        env_id: The game's env id; ``None`` when only an alphabet is known (a
            state-conditioned preset is then not checked against a game).
        symbols: The game's alphabet (or symbols); without it the actions are
            not checked.
        option: How the caller's user names the game, for the message:
            ``"env"`` (``env='X'``), ``"--game"`` (``--game X``) or
            ``"games[]"`` (``games['X']``).

    Raises:
        AutomataError: If ``name`` is no preset (the message lists every
            preset, saying which are state-conditioned and for which game),
            if a state-conditioned preset belongs to another game (the
            message names it and the ``option`` to use), or if the preset's
            pattern does not fit ``symbols``.

    Example:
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
    if not isinstance(name, str) or (name not in _PRESETS and name not in _STATE_PRESETS):
        raise _unknown(name)
    where = "" if env_id is None else f"On {env_id!r}: "
    if name in _STATE_PRESETS:
        labeling = labeling_of(name)
        if env_id is not None and env_id not in labeling.envs:
            own = labeling_for(env_id)
            others = (f" (the state-conditioned presets of {env_id!r}: "
                      f"{list(state_conditioned_names(own.name))})" if own else
                      f" ({env_id!r} has no state-conditioned presets)")
            raise AutomataError(
                f"Preset {name!r} is state-conditioned on the labels of "
                f"{labeling.labeler_call}, which reads {' or '.join(labeling.envs)} only; it "
                f"does not apply to {env_id!r}: use {_use(option, labeling.envs[-1])}{others}."
            )
        if symbols is not None:
            from .regex import compile_guarded

            try:
                compile_guarded(_STATE_PRESETS[name][1], check_symbols(symbols),
                                minatar_propositions(labeling.name))
            except AutomataError as error:
                raise AutomataError(f"{where}{error}") from None
        return
    if symbols is not None:
        try:
            pattern(name, symbols)
        except AlphabetError as error:
            raise AlphabetError(f"{where}{error}") from None


def minatar_propositions(game: str):
    """The declared propositions of a labeling (``"breakout"``, ``"space_invaders"``, ...).

    ``"ale_breakout"`` (labels from ALE Breakout's RAM) has Breakout's.

    Raises:
        AutomataError: If the game has none.

    Example:
        >>> minatar_propositions("seaquest").names
        ('near-surface', 'no-divers', 'six-divers', 'oxygen-low')
    """
    from .propositions import Propositions

    labeling = LABELINGS.get(game) if isinstance(game, str) else None
    if labeling is None:
        raise AutomataError(
            f"Unknown labeling {game!r}: expected one of {list(LABELINGS)}."
        )
    return Propositions(labeling.propositions, exclusive=labeling.exclusive)


def state_conditioned_names(game: str | None = None) -> tuple[str, ...]:
    """The state-conditioned presets (of one labeling, such as ``"space_invaders"``, or all).

    Example:
        >>> state_conditioned_names("space_invaders")
        ('si-no-blind-fire', 'si-no-standing-under-fire', 'si-no-dithering-unless-dodging')
    """
    return tuple(n for n, (g, _, _) in _STATE_PRESETS.items() if game is None or g == game)


def state_conditioned_for(env_id: str) -> tuple[str, ...]:
    """The state-conditioned presets whose labeler reads ``env_id`` (none if unknown).

    Exact: an id is matched against each :class:`Labeling`'s ``envs``.

    Example:
        >>> state_conditioned_for("MinAtar/Seaquest-v1")[0]
        'seaquest-no-empty-surfacing'
        >>> state_conditioned_for("ALE/Breakout-v5"), state_conditioned_for("Breakout-v4")
        (('ale-breakout-no-moving-away',), ())
    """
    labeling = labeling_for(env_id) if isinstance(env_id, str) else None
    return () if labeling is None else state_conditioned_names(labeling.name)


def state_conditioned(name: str) -> tuple[str, str, str]:
    """``(labeling, pattern, why)`` of a state-conditioned preset.

    ``labeling`` names its :class:`Labeling` in :data:`LABELINGS` (see
    :func:`labeling_of`).

    Raises:
        AutomataError: If ``name`` is not one (the message lists every preset).

    Example:
        >>> state_conditioned("si-no-blind-fire")[1]
        '.* f<!alien-above>'
    """
    try:
        return _STATE_PRESETS[name]
    except (KeyError, TypeError):
        if isinstance(name, str) and name in _PRESETS:
            raise AutomataError(
                f"Preset {name!r} is an action preset, not a state-conditioned one; "
                f"expected one of {list(_STATE_PRESETS)}."
            ) from None
        raise _unknown(name) from None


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
