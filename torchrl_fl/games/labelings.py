"""The state-conditioned presets of the paper's games, and the labelings they read.

A state-conditioned preset is a pattern with guards on labels of the
observation (``.* f<!alien-above>``: no shot without an alien above). Its
labels come from one :class:`Labeling`: a labeling function of
:mod:`torchrl_fl.games.labelers` (or, for MuJoCo Reacher's joint-angle
quadrants, :class:`~torchrl_fl.games.mujoco.ReacherQuadrantLabels`) on the
envs whose observations it reads. This module is data and lookups only: it
imports neither torch nor an emulator.

Example:
    >>> state_conditioned("si-no-blind-fire")[1]
    '.* f<!alien-above>'
    >>> labeling_of("si-no-blind-fire").labeler_call
    "MinAtarLabels('space_invaders')"
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

from torchrl_fl.automata import presets
from torchrl_fl.automata.alphabet import ActionAlphabet, check_symbols
from torchrl_fl.automata.errors import AutomataError
from torchrl_fl.automata.propositions import Propositions
from torchrl_fl.games import mujoco
from torchrl_fl.games.mujoco import _use

__all__ = [
    "LABELINGS",
    "MINATAR_PROPOSITIONS",
    "Labeling",
    "build_state_conditioned",
    "check_state_conditioned_applies",
    "every_state_conditioned",
    "labeling_for",
    "labeling_of",
    "labeling_text",
    "minatar_propositions",
    "state_conditioned",
    "state_conditioned_for",
    "state_conditioned_names",
]

#: The propositions of each MinAtar game (read from its observation channels by
#: :class:`torchrl_fl.games.labelers.MinAtarLabels`): names, and exclusive groups.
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
        labeler: The labeling function, a class of :mod:`torchrl_fl.games.labelers`.
        args: Its constructor's arguments.
        reads: The entry of the env's TensorDict the labeler reads, as the
            env stack must provide it: ``"observation"`` (MinAtar's frame) or
            ``"ram"`` (the ALE's RAM, read beside the pixels).
        observation: What that entry holds (dtype and per-env shape), for messages.
        propositions: The proposition names, in the labeler's column order.
        exclusive: Groups of propositions of which at most one holds.
        one_of: Groups of propositions of which exactly one holds.
    """

    name: str
    envs: tuple[str, ...]
    labeler: str
    args: tuple[str, ...]
    reads: str
    observation: str
    propositions: tuple[str, ...]
    exclusive: tuple[tuple[str, ...], ...]
    one_of: tuple[tuple[str, ...], ...] = ()

    @property
    def labeler_call(self) -> str:
        """The labeler as a call, e.g. ``"MinAtarLabels('breakout')"``."""
        return f"{self.labeler}({', '.join(repr(a) for a in self.args)})"

    @property
    def declared(self) -> Propositions:
        """The declared propositions the labeler writes (names and groups).

        Example:
            >>> LABELINGS["reacher"].declared.one_of[0]
            ('j1-q0', 'j1-q1', 'j1-q2', 'j1-q3')
        """
        return Propositions(self.propositions, exclusive=self.exclusive, one_of=self.one_of)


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
    "reacher": Labeling("reacher", ("Reacher-v5",), "ReacherQuadrantLabels", (), "observation",
                        "float64 [10] (MuJoCo Reacher: cos q1, cos q2, sin q1, sin q2, ...)",
                        mujoco.REACHER_PROPOSITIONS, (), mujoco.reacher_propositions().one_of),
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
    "reacher-revisit": ("reacher", mujoco.revisit_pattern(), mujoco.describe("reacher-revisit")),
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


def labeling_text(name: str) -> str:
    """A state-conditioned preset's labeler and envs, for messages.

    Example:
        >>> labeling_text("ale-breakout-no-moving-away")
        'AtariBreakoutRAMLabels() on ALE/Breakout-v5'
    """
    labeling = labeling_of(name)
    return f"{labeling.labeler_call} on {' or '.join(labeling.envs)}"


def every_state_conditioned() -> str:
    """The state-conditioned presets by game, for messages that list every preset.

    Example:
        >>> every_state_conditioned().split("; ")[-2]
        "['ale-breakout-no-moving-away'] on ALE/Breakout-v5"
    """
    return "; ".join(f"{list(state_conditioned_names(g))} on {' or '.join(lab.envs)}"
                     for g, lab in LABELINGS.items())


def check_state_conditioned_applies(
    name: str,
    env_id: str | None,
    symbols: Sequence[str] | ActionAlphabet | None = None,
    *,
    option: str = "env",
) -> None:
    """The state-conditioned half of :func:`~torchrl_fl.automata.presets.check_applies`.

    It applies to the envs of its :class:`Labeling` only (the labeler reads
    those envs' observations and no other's), and its actions must fit too.

    Raises:
        AutomataError: If the preset belongs to another game than ``env_id``
            (the message names it and the ``option`` to use), or its pattern
            does not fit ``symbols``.
    """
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
        from torchrl_fl.automata.regex import compile_guarded

        where = "" if env_id is None else f"On {env_id!r}: "
        try:
            compile_guarded(_STATE_PRESETS[name][1], check_symbols(symbols),
                            minatar_propositions(labeling.name))
        except AutomataError as error:
            raise AutomataError(f"{where}{error}") from None


def minatar_propositions(game: str) -> Propositions:
    """The declared propositions of a labeling (``"breakout"``, ``"space_invaders"``, ...).

    ``"ale_breakout"`` (labels from ALE Breakout's RAM) has Breakout's;
    ``"reacher"`` (MuJoCo Reacher's joint-angle quadrants) is declared too.

    Raises:
        AutomataError: If the game has none.

    Example:
        >>> minatar_propositions("seaquest").names
        ('near-surface', 'no-divers', 'six-divers', 'oxygen-low')
    """
    labeling = LABELINGS.get(game) if isinstance(game, str) else None
    if labeling is None:
        raise AutomataError(
            f"Unknown labeling {game!r}: expected one of {list(LABELINGS)}."
        )
    return labeling.declared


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
        if isinstance(name, str) and name in presets.names():
            raise AutomataError(
                f"Preset {name!r} is an action preset, not a state-conditioned one; "
                f"expected one of {list(_STATE_PRESETS)}."
            ) from None
        raise presets.unknown_preset(name) from None


def build_state_conditioned(name: str, symbols: Sequence[str] | ActionAlphabet):
    """The :class:`~torchrl_fl.automata.LabeledDFA` of a state-conditioned preset.

    Example:
        >>> ldfa = build_state_conditioned("si-no-blind-fire", ["n", "l", "r", "f"])
        >>> ldfa.used, ldfa.num_states
        (('alien-above',), 2)
    """
    from torchrl_fl.automata.regex import compile_guarded

    game, text, _ = state_conditioned(name)
    return compile_guarded(text, check_symbols(symbols), minatar_propositions(game))
