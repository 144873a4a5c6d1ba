"""The follow-up paper's continuous-control constraints, on Gymnasium's MuJoCo envs.

The follow-up paper ("Formal Language Constraints for Markov Decision
Processes", arXiv 1910.01074) maps a continuous action, or the state, to a
symbol and constrains the symbol sequence. Its three MuJoCo constraints are
presets here, each over an :class:`~torchrl_fl.automata.ActionPartition` of
the env's Box action space:

- ``halfcheetah-dithering``: the sign of one joint's torque (``n``: ``a <
  0``, ``p``: ``a >= 0``, :meth:`ActionPartition.sign
  <torchrl_fl.automata.ActionPartition.sign>`), prohibited: six alternating
  signs in a row, ``.* ((p n){3} | (n p){3})``.
- ``halfcheetah-overactuation``: the torque magnitude of one joint in five
  levels ``m0`` to ``m4`` (the bins of ``|a|`` with edges 0.2, 0.4, 0.6 and
  0.8), prohibited: a window of up to ``window`` consecutive actions whose
  levels sum to at least ``threshold``. The pattern is built from that
  definition: ``.*`` followed by the union of every such window none of whose
  proper suffixes already reaches the threshold.
- ``reacher-revisit``: state-conditioned; the labels of a Reacher observation
  are the quadrants of its two joint angles (:class:`ReacherQuadrantLabels`),
  16 cells in all, and the prohibited words are cell ``a``, then a cell ``b !=
  a``, then ``a`` again at consecutive steps. The action is not read: its
  partition has one cell, ``any``, so the preset is monitored and shaped
  (penalty, cost) but gives an enforcer nothing to choose: every action is
  the allowed cell.

Each preset applies to its own envs only (:attr:`ContinuousPreset.envs`) and
takes its parameters by keyword (:attr:`ContinuousPreset.parameters`, e.g.
``joint=2``). This module imports neither torch nor MuJoCo; reading an env id's
action space makes the env once (:func:`action_space_of`).

Example:
    >>> continuous_names()
    ('halfcheetah-dithering', 'halfcheetah-overactuation', 'reacher-revisit')
    >>> partition, dfa = build("halfcheetah-dithering", action_dim=6, joint=2)
    >>> partition.dims, partition.action_symbols
    ((2,), ('n', 'p'))
    >>> dfa.accepts("n p n p n p".split()), dfa.accepts("n p n p n n".split())
    (True, False)
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from torchrl_fl.automata.alphabet import ActionAlphabet, check_symbols
from torchrl_fl.automata.dfa import DFA
from torchrl_fl.automata.errors import AlphabetError, AutomataError
from torchrl_fl.automata.labeled import LabeledDFA
from torchrl_fl.automata.partition import ActionPartition
from torchrl_fl.automata.propositions import Propositions

__all__ = [
    "CONTINUOUS_PRESETS",
    "HALFCHEETAH_JOINTS",
    "MAGNITUDE_EDGES",
    "REACHER_PROPOSITIONS",
    "ContinuousPreset",
    "ReacherQuadrantLabels",
    "action_space_of",
    "build",
    "check_applies",
    "check_parameters",
    "continuous_names",
    "continuous_preset",
    "describe",
    "dithering_pattern",
    "magnitude_partition",
    "overactuation_pattern",
    "overactuation_windows",
    "partition",
    "pattern",
    "reacher_propositions",
    "revisit_pattern",
    "sign_partition",
    "whole_partition",
]

#: HalfCheetah's actuators, in the order of its action's components.
HALFCHEETAH_JOINTS: tuple[str, ...] = ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
#: The edges of the torque magnitude levels: level k holds ``|a| >= MAGNITUDE_EDGES[k - 1]``.
MAGNITUDE_EDGES: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
#: The propositions of a Reacher observation: ``j<i>-q<k>``, joint ``i``'s angle in quadrant ``k``.
REACHER_PROPOSITIONS: tuple[str, ...] = tuple(f"j{i}-q{k}" for i in (1, 2) for k in range(4))
#: The symbol of the one cell of an action that is not read.
ANY = "any"


class ContinuousPreset(NamedTuple):
    """A continuous-control preset: where it applies, its parameters, what it forbids.

    Attributes:
        name: The preset's name.
        envs: The Gymnasium env ids it applies to.
        parameters: Its keyword parameters and their defaults (all ints).
        symbols: The symbols of its partition's cells, whatever the parameters.
        forbids: What it forbids, in one sentence.
        source: Where it comes from, and how it reads the source where the two differ.
    """

    name: str
    envs: tuple[str, ...]
    parameters: Mapping[str, int]
    symbols: tuple[str, ...]
    forbids: str
    source: str

    @property
    def line(self) -> str:
        """The preset's one-line description: what it forbids, and where it comes from."""
        return f"{self.forbids} {self.source}"


_CHEETAH = ("HalfCheetah-v4", "HalfCheetah-v5")
_REACHER = ("Reacher-v5",)

#: The continuous-control presets, by name.
CONTINUOUS_PRESETS: Mapping[str, ContinuousPreset] = {
    "halfcheetah-dithering": ContinuousPreset(
        "halfcheetah-dithering", _CHEETAH, {"joint": 0}, ("n", "p"),
        "Never six alternating torque signs in a row on one HalfCheetah joint (joint=0..5, "
        "default 0: bthigh): '.* ((p n){3} | (n p){3})', p: a[joint] >= 0, n: a[joint] < 0.",
        "From the follow-up paper (arXiv 1910.01074), its HalfCheetah dithering constraint "
        "'(23){3}|(32){3}' over 2 (positive torque) and 3 (otherwise); zero torque is p here "
        "(a value on a threshold belongs to the upper cell), 3 there.",
    ),
    "halfcheetah-overactuation": ContinuousPreset(
        "halfcheetah-overactuation", _CHEETAH, {"joint": 0, "window": 3, "threshold": 5},
        ("m4", "m3", "m2", "m1", "m0"),
        "Never a window of up to `window` (default 3) consecutive actions on one HalfCheetah "
        "joint (joint=0..5, default 0) whose torque levels sum to `threshold` (default 5) or "
        "more, the level of a torque a being the bin of |a| with edges 0.2, 0.4, 0.6, 0.8 "
        "(m0 to m4).",
        "From the follow-up paper's over-actuation constraint (arXiv 1910.01074), |int(5 a)| "
        "summed over the window; the levels differ only at a = -0.2, -0.4, -0.6, -0.8 "
        "exactly (one level lower here: a value on a threshold belongs to the upper bin, "
        "where truncation rounds toward zero) and at |a| = 1 (4 here, 5 there).",
    ),
    "reacher-revisit": ContinuousPreset(
        "reacher-revisit", _REACHER, {}, (ANY,),
        "Never a joint-angle cell a, then another cell b, then a again at consecutive steps "
        "(16 cells: the quadrants of Reacher's two joint angles, from their cos and sin in "
        "the observation, zero counting as positive); the action is not read.",
        "From the follow-up paper's Reacher revisit constraint (arXiv 1910.01074): "
        "prohibited words a b a over the quadrant cells (q1 * 4 + q2), a != b.",
    ),
}


def continuous_names() -> tuple[str, ...]:
    """The continuous-control presets' names, in a fixed order.

    Example:
        >>> continuous_names()[0]
        'halfcheetah-dithering'
    """
    return tuple(CONTINUOUS_PRESETS)


def continuous_preset(name: str) -> ContinuousPreset:
    """The :class:`ContinuousPreset` of a name.

    Raises:
        AutomataError: If ``name`` is not one (the message lists them).

    Example:
        >>> continuous_preset("reacher-revisit").envs
        ('Reacher-v5',)
    """
    preset = CONTINUOUS_PRESETS.get(name) if isinstance(name, str) else None
    if preset is None:
        raise AutomataError(
            f"Unknown continuous-control preset {name!r}: expected one of "
            f"{list(CONTINUOUS_PRESETS)}."
        )
    return preset


def describe(name: str) -> str:
    """The preset's line: what it forbids and where it comes from.

    Example:
        >>> describe("halfcheetah-dithering").split(":")[0]
        'Never six alternating torque signs in a row on one HalfCheetah joint (joint=0..5, \
default 0'
    """
    return continuous_preset(name).line


def _check_int(name: str, key: str, value: object, least: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise AutomataError(
            f"Preset {name!r}: invalid {key}={value!r}: expected an int >= {least}."
        )
    return int(value)


def check_parameters(name: str, action_dim: int | None = None, **parameters: Any) -> dict[str, int]:
    """A preset's parameters, defaults filled in, checked (against ``action_dim`` if known).

    Args:
        name: A continuous-control preset.
        action_dim: The size of the env's action, if known: ``joint`` must be below it.
        **parameters: The parameters given.

    Returns:
        Every parameter of the preset, by name.

    Raises:
        AutomataError: If a parameter is not the preset's, or not an int in range
            (``joint`` in ``[0, action_dim)``, ``window >= 1``, ``1 <= threshold <=
            4 * window``: a higher threshold could never be reached).

    Example:
        >>> check_parameters("halfcheetah-overactuation", 6, joint=3)
        {'joint': 3, 'window': 3, 'threshold': 5}
        >>> check_parameters("halfcheetah-dithering", 6, joint=6)
        Traceback (most recent call last):
        ...
        torchrl_fl.automata.errors.AutomataError: Preset 'halfcheetah-dithering': invalid \
joint=6: expected a joint in [0, 6) (the env's action has 6 components: bthigh, bshin, bfoot, \
fthigh, fshin, ffoot on HalfCheetah).
    """
    preset = continuous_preset(name)
    unknown = sorted(set(parameters) - set(preset.parameters))
    if unknown:
        takes = (f"its parameters {list(preset.parameters)}" if preset.parameters
                 else "no parameters")
        raise AutomataError(
            f"Preset {name!r} has no parameter {unknown[0]!r}: expected {takes}."
        )
    values = {**preset.parameters, **parameters}
    if "joint" in values:
        joint = _check_int(name, "joint", values["joint"], 0)
        if action_dim is not None and joint >= action_dim:
            joints = ", ".join(HALFCHEETAH_JOINTS)
            raise AutomataError(
                f"Preset {name!r}: invalid joint={joint}: expected a joint in [0, {action_dim}) "
                f"(the env's action has {action_dim} components: {joints} on HalfCheetah)."
            )
        values["joint"] = joint
    if "window" in values:
        window = _check_int(name, "window", values["window"], 1)
        threshold = _check_int(name, "threshold", values["threshold"], 1)
        top = (len(MAGNITUDE_EDGES)) * window
        if threshold > top:
            raise AutomataError(
                f"Preset {name!r}: invalid threshold={threshold}: a window of {window} "
                f"actions sums to at most {top} (level {len(MAGNITUDE_EDGES)} per action); "
                f"expected a threshold in [1, {top}]."
            )
        values["window"], values["threshold"] = window, threshold
    return values


# ------------------------------------------------------------------ partitions

def sign_partition(joint: int, action_dim: int | None = None) -> ActionPartition:
    """The sign of one joint's torque: ``n`` (``a[joint] < 0``) or ``p`` (``a[joint] >= 0``).

    Example:
        >>> sign_partition(1, 6).action_symbols, sign_partition(1, 6).action_dim
        (('n', 'p'), 6)
    """
    return ActionPartition.sign(joint, negative="n", positive="p", action_dim=action_dim)


def magnitude_partition(joint: int, action_dim: int | None = None) -> ActionPartition:
    """The torque level of one joint: the bin of ``|a[joint]|`` with edges :data:`MAGNITUDE_EDGES`.

    The grid reads ``a[joint]`` with the thresholds ``-0.8, -0.6, -0.4, -0.2,
    0.2, 0.4, 0.6, 0.8``; its nine bins have the levels ``m4 m3 m2 m1 m0 m1 m2
    m3 m4``. A value on a threshold belongs to the upper bin, so ``a = 0.2``
    is ``m1`` and ``a = -0.2`` is ``m0``.

    Example:
        >>> import numpy as np
        >>> p = magnitude_partition(0, 6)
        >>> [p.symbol_of(c) for c in p.cell_of(np.array([[0.2] + [0] * 5, [-0.2] + [0] * 5]))]
        ['m1', 'm0']
    """
    edges = (*(-e for e in reversed(MAGNITUDE_EDGES)), *MAGNITUDE_EDGES)
    levels = (*range(len(MAGNITUDE_EDGES), 0, -1), *range(len(MAGNITUDE_EDGES) + 1))
    names = [f"|a[{joint}]| level {k}" for k in levels]
    return ActionPartition.grid({joint: edges}, [f"m{k}" for k in levels], names=names,
                                action_dim=action_dim)


def whole_partition(action_dim: int | None = None) -> ActionPartition:
    """One cell, ``any``: a partition that does not read the action.

    Example:
        >>> whole_partition(2).num_cells, whole_partition(2).action_names
        (1, ('any action',))
    """
    return ActionPartition([ANY], thresholds={}, action_dim=action_dim)


def partition(name: str, action_dim: int | None = None, **parameters: Any) -> ActionPartition:
    """The partition of the Box action space a preset reads.

    Args:
        name: A continuous-control preset.
        action_dim: The size of the env's action, if known (declared on the partition).
        **parameters: The preset's parameters (see :func:`check_parameters`).

    Raises:
        AutomataError: As :func:`check_parameters`.

    Example:
        >>> partition("halfcheetah-overactuation", 6, joint=4).dims
        (4,)
    """
    values = check_parameters(name, action_dim, **parameters)
    if name == "halfcheetah-dithering":
        return sign_partition(values["joint"], action_dim)
    if name == "halfcheetah-overactuation":
        return magnitude_partition(values["joint"], action_dim)
    return whole_partition(action_dim)


# -------------------------------------------------------------------- patterns

def dithering_pattern() -> str:
    """The dithering pattern over the sign symbols ``n p``.

    Example:
        >>> dithering_pattern()
        '.* ((p n){3} | (n p){3})'
    """
    return ".* ((p n){3} | (n p){3})"


def overactuation_windows(window: int, threshold: int) -> tuple[tuple[int, ...], ...]:
    """The minimal windows of torque levels that violate: sum >= threshold, no shorter suffix does.

    A window of up to ``window`` levels (each 0 to 4) reaching ``threshold``
    violates; one whose proper suffix already reaches it is implied by that
    suffix (the pattern starts with ``.*``) and left out. The windows are built
    from the last level backwards, so only suffixes below the threshold are
    extended.

    Args:
        window: The longest window.
        threshold: The sum that violates.

    Returns:
        The windows, each a tuple of levels (oldest first), in a fixed order.

    Example:
        >>> overactuation_windows(2, 7)
        ((4, 3), (3, 4), (4, 4))
    """
    top = len(MAGNITUDE_EDGES)
    found: list[tuple[int, ...]] = []

    def extend(suffix: tuple[int, ...], total: int) -> None:
        if len(suffix) == window:
            return
        for level in range(top + 1):
            longer = (level, *suffix)
            if total + level >= threshold:
                found.append(longer)
            else:
                extend(longer, total + level)

    extend((), 0)
    return tuple(sorted(found, key=lambda w: (len(w), w[::-1])))


def overactuation_pattern(window: int = 3, threshold: int = 5) -> str:
    """The over-actuation pattern over the levels ``m0`` to ``m4``, from its definition.

    Example:
        >>> overactuation_pattern(1, 4)
        '.* (m4)'
        >>> overactuation_pattern(2, 8)
        '.* (m4 m4)'
    """
    windows = overactuation_windows(window, threshold)
    return f".* ({' | '.join(' '.join(f'm{k}' for k in w) for w in windows)})"


def _cell_guard(cell: int) -> str:
    return f"j1-q{cell // 4} & j2-q{cell % 4}"


def revisit_pattern() -> str:
    """The revisit pattern: a quadrant cell, another, then the first again (bare guards).

    Cell ``c = 4 * q1 + q2`` is the guard ``j1-q<q1> & j2-q<q2>``; the pattern is
    ``.*`` followed by the union over the 16 cells of ``<c> <!(c)> <c>``.

    Example:
        >>> revisit_pattern().split(" | ")[1]
        '<j1-q0 & j2-q1> <!(j1-q0 & j2-q1)> <j1-q0 & j2-q1>'
    """
    words = [f"<{_cell_guard(c)}> <!({_cell_guard(c)})> <{_cell_guard(c)}>" for c in range(16)]
    return f".* ({' | '.join(words)})"


def reacher_propositions() -> Propositions:
    """The declared propositions of a Reacher observation: one quadrant per joint, exactly.

    Example:
        >>> props = reacher_propositions()
        >>> props.names[:4], len(props.minterms(props.names))
        (('j1-q0', 'j1-q1', 'j1-q2', 'j1-q3'), 16)
    """
    return Propositions(REACHER_PROPOSITIONS,
                        one_of=[REACHER_PROPOSITIONS[:4], REACHER_PROPOSITIONS[4:]])


def pattern(name: str, **parameters: Any) -> str:
    """The pattern of a preset (its parameters filled in; ``joint`` does not change it).

    Raises:
        AutomataError: As :func:`check_parameters`.

    Example:
        >>> pattern("halfcheetah-dithering", joint=3)
        '.* ((p n){3} | (n p){3})'
    """
    values = check_parameters(name, None, **parameters)
    if name == "halfcheetah-dithering":
        return dithering_pattern()
    if name == "halfcheetah-overactuation":
        return overactuation_pattern(values["window"], values["threshold"])
    return revisit_pattern()


@functools.lru_cache(maxsize=32)
def _automaton(name: str, window: int, threshold: int) -> DFA | LabeledDFA:
    from torchrl_fl.automata.regex import compile_guarded, compile_regex

    preset = continuous_preset(name)
    if name == "reacher-revisit":
        return compile_guarded(revisit_pattern(), preset.symbols, reacher_propositions())
    text = (dithering_pattern() if name == "halfcheetah-dithering"
            else overactuation_pattern(window, threshold))
    return compile_regex(text, preset.symbols)


def build(
    name: str, action_dim: int | None = None, **parameters: Any
) -> tuple[ActionPartition, DFA | LabeledDFA]:
    """A preset's partition and automaton (a :class:`~torchrl_fl.automata.LabeledDFA` if labeled).

    The automaton's columns are the partition's symbols in first-seen order;
    it is cached per pattern.

    Args:
        name: A continuous-control preset.
        action_dim: The size of the env's action, if known.
        **parameters: The preset's parameters (see :func:`check_parameters`).

    Returns:
        ``(partition, automaton)``.

    Raises:
        AutomataError: As :func:`check_parameters`.

    Example:
        >>> p, dfa = build("halfcheetah-overactuation", 6, window=2, threshold=8)
        >>> dfa.accepts(["m4", "m4"]), dfa.accepts(["m4", "m3", "m4"])
        (True, False)
    """
    values = check_parameters(name, action_dim, **parameters)
    cells = partition(name, action_dim, **values)
    return cells, _automaton(name, values.get("window", 0), values.get("threshold", 0))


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
    action_dim: int | None = None,
    option: str = "env",
    **parameters: Any,
) -> None:
    """Refuse a continuous-control preset on an env it does not apply to.

    Args:
        name: A continuous-control preset.
        env_id: The env's id (``None``: not checked).
        symbols: The alphabet the caller means to use, if any: it must have the
            preset's cell symbols (:attr:`ContinuousPreset.symbols`).
        action_dim: The size of the env's action, if known (``joint`` is checked
            against it).
        option: How the caller's user names the env, for the message (``"env"``,
            ``"--game"``, ``"games[]"``).
        **parameters: The preset's parameters.

    Raises:
        AutomataError: If the env is not one of the preset's (the message names
            them and the option to use), the symbols differ, or a parameter is
            bad (:func:`check_parameters`).

    Example:
        >>> check_applies("halfcheetah-dithering", "HalfCheetah-v5", action_dim=6, joint=5)
        >>> check_applies("halfcheetah-dithering", "Hopper-v5")
        Traceback (most recent call last):
        ...
        torchrl_fl.automata.errors.AutomataError: Preset 'halfcheetah-dithering' reads the \
joints of HalfCheetah-v4 or HalfCheetah-v5 only; it does not apply to 'Hopper-v5': use \
env='HalfCheetah-v5' (the continuous-control presets and their envs: \
{'halfcheetah-dithering': 'HalfCheetah-v5', 'halfcheetah-overactuation': 'HalfCheetah-v5', \
'reacher-revisit': 'Reacher-v5'}).
    """
    preset = continuous_preset(name)
    if env_id is not None and env_id not in preset.envs:
        reads = "the joints of" if preset.symbols != (ANY,) else "the observation of"
        every = {n: p.envs[-1] for n, p in CONTINUOUS_PRESETS.items()}
        raise AutomataError(
            f"Preset {name!r} reads {reads} {' or '.join(preset.envs)} only; it does not apply "
            f"to {env_id!r}: use {_use(option, preset.envs[-1])} (the continuous-control "
            f"presets and their envs: {every})."
        )
    if symbols is not None:
        given = check_symbols(symbols)
        if set(given) != set(preset.symbols):
            raise AlphabetError(
                f"Preset {name!r} reads the cell symbols {list(preset.symbols)} of its own "
                f"partition; got the symbols {list(given)}: expected its partition "
                f"(mujoco.partition({name!r}, ...)), or no alphabet."
            )
    check_parameters(name, action_dim, **parameters)


# ---------------------------------------------------------------- action spaces

@functools.lru_cache(maxsize=64)
def _space_of_id(env_id: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    import gymnasium

    try:
        env = gymnasium.make(env_id)
    except gymnasium.error.Error as error:
        raise AutomataError(
            f"Unknown env {env_id!r}: expected a registered Gymnasium id such as "
            f"'HalfCheetah-v5' ({error})."
        ) from None
    try:
        return _box_bounds(env.action_space, repr(env_id))
    finally:
        env.close()


def _box_bounds(space: Any, who: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or np.ndim(low) != 1:
        raise AutomataError(
            f"{who} has the action space {space!r}: expected a 1-d Box (continuous actions); "
            "a discrete env's presets are presets.names()."
        )
    return (tuple(float(v) for v in np.asarray(low, dtype=np.float64)),
            tuple(float(v) for v in np.asarray(high, dtype=np.float64)))


def action_space_of(env: str | Any) -> tuple[np.ndarray, np.ndarray]:
    """The bounds ``(low, high)`` of a Gymnasium env's Box action space (float64 ``[D]``).

    Args:
        env: A Gymnasium env id (the env is made once per id, then cached) or a
            Gymnasium env.

    Raises:
        AutomataError: If the id is unknown or the action space is not a 1-d Box.

    Example:
        >>> low, high = action_space_of("HalfCheetah-v5")
        >>> low.tolist(), high.shape
        ([-1.0, -1.0, -1.0, -1.0, -1.0, -1.0], (6,))
    """
    if isinstance(env, str):
        low, high = _space_of_id(env)
    else:
        low, high = _box_bounds(getattr(env, "action_space", None), repr(env))
    return np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)


# -------------------------------------------------------------------- labeling

class ReacherQuadrantLabels:
    """The quadrant of each Reacher joint angle, from the cos and sin in the observation.

    Reacher's observation (``Reacher-v5``: 10 values) starts with ``cos q1,
    cos q2, sin q1, sin q2``. The quadrant of an angle
    is read from the signs of its cosine and sine, zero counting as positive
    (the partitions' boundary rule): 0 for ``cos >= 0, sin >= 0``, 1 for ``cos
    < 0, sin >= 0``, 2 for ``cos < 0, sin < 0``, 3 for ``cos >= 0, sin < 0``.
    The labels are :data:`REACHER_PROPOSITIONS` in order: ``j1-q0`` to
    ``j1-q3``, then ``j2-q0`` to ``j2-q3``; exactly one per joint holds. Give it
    the env's raw observation (before any normalization, which would move the
    signs). It works on tensors of any float dtype and device; this module
    imports torch only when the labels are computed.

    Raises:
        ConstraintError: When called (or checked by a
            :class:`~torchrl_fl.transforms.Labeler` against its env's spec), if
            the observation is not a float tensor whose last dimension is 10.

    Example:
        >>> import math, torch
        >>> q1, q2 = 2.0, -0.5                       # quadrants 1 and 3
        >>> obs = torch.tensor([[math.cos(q1), math.cos(q2), math.sin(q1), math.sin(q2)]
        ...                     + [0.0] * 6])
        >>> ReacherQuadrantLabels()(obs).int().tolist()
        [[0, 1, 0, 0, 0, 0, 0, 1]]
    """

    #: The observation's size.
    SIZE = 10

    def check_input(self, observation: tuple[Sequence[int], Any]) -> None:
        """Refuse an observation ``(shape, dtype)`` that is not Reacher's.

        Raises:
            ConstraintError: Naming the observation expected and the one found.

        Example:
            >>> import torch
            >>> ReacherQuadrantLabels().check_input(((17,), torch.float64))
            Traceback (most recent call last):
            ...
            torchrl_fl.constraint.ConstraintError: ReacherQuadrantLabels reads Reacher's \
observation, float [10] (Reacher-v5), starting with cos q1, cos q2, sin q1, sin q2; got a \
torch.float64 observation of shape (17,).
        """
        shape, dtype = observation
        if len(shape) < 1 or shape[-1] != self.SIZE or not getattr(
            dtype, "is_floating_point", False
        ):
            from torchrl_fl.constraint import ConstraintError

            raise ConstraintError(
                f"ReacherQuadrantLabels reads Reacher's observation, float [{self.SIZE}] "
                "(Reacher-v5), starting with cos q1, cos q2, sin q1, sin q2; got a "
                f"{dtype} observation of shape {tuple(shape)}."
            )

    def __call__(self, observation: Any) -> Any:
        """The labels, bool ``[*B, 8]``, of observations ``[*B, 10]``."""
        import torch  # the observation is a tensor: torch is loaded already

        self.check_input((observation.shape, observation.dtype))
        cos = observation[..., 0:2] >= 0  # [*B, 2]: joint 1, joint 2
        sin = observation[..., 2:4] >= 0
        # [*B, 2, 4] (joint, quadrant), flattened joint-major; on bools, a > b is a & ~b
        return torch.stack([cos & sin, sin > cos, ~(cos | sin), cos > sin], -1).flatten(-2)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self)

    def __hash__(self) -> int:
        return hash(type(self))
