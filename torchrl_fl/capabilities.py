"""The capability matrix: which combinations of the library's parts are exact, which refused.

A combination is a cell of four axes, for discrete actions or for Box actions
(:data:`ACTION_SPACES`, the ``action`` argument of :func:`support`):

- :data:`KINDS`, the constraint kind: action-only, state-conditioned (guards
  on labels, read by a :class:`~torchrl_fl.transforms.Labeler`), or both mixed
  in one set; each with or without an env's own action mask
  (``env_mask_key``);
- :data:`ACTORS`, what chooses the actions: ``env.rand_action`` under
  ``ActionMask()`` (``random``), the :class:`~torchrl_fl.ConstraintEnforcer`
  over a Q-value actor, :func:`~torchrl_fl.modules.masked_actor` over a
  ``ProbabilisticActor`` (``masked``), or any policy that ignores the masks
  (``none``: the monitors alone);
- :data:`STACKS`, the env stack: a single env, a ``SerialEnv`` or
  ``ParallelEnv`` (monitors and labelers outside or inside the workers),
  ``GymEnv(num_envs=N)`` (a gymnasium vector env, which resets its rows
  itself), a natively batched TorchRL env, MinAtar, ALE on pixels, ALE on RAM;
- :data:`COLLECTORS`, how the steps are collected: a loop of
  ``step_and_maybe_reset`` (``env.rollout`` and hand-written loops, partial
  resets included), TorchRL's ``Collector``, its ``MultiSyncCollector``, or
  its ``RayCollector``.

On Box actions the constraints are over an
:class:`~torchrl_fl.automata.ActionPartition` (their "actions" are its cells):
the monitors, ``ConstraintSet`` and labels work as on discrete actions, and
:class:`~torchrl_fl.transforms.ActionProjection` outermost enforces exactly
whatever chooses the actions (``random``: ``env.rand_action``; ``none``: any
policy, deterministic or stochastic); the enforcer and ``masked_actor``, which
choose among discrete actions, are refused there.

A cell is :class:`Exact` (every step obeys the Semantics page, which the
property harness of the tests checks against a plain-Python replay; on Box
actions, tests/transforms/test_projection.py and test_box_monitor.py replay
the partition and the DFAs in plain Python) or
:class:`Refused` (the library raises a :class:`~torchrl_fl.TorchrlFLError`
when the stack is built, before any step, with a message that says what to do
instead). The matrix is data: the axes and :data:`RULES`, the refused regions;
every cell no rule covers is exact. :func:`support` answers for one cell,
:func:`rules_table` renders the rules for the docs. Applications extend it
with axes of their own (the experiments' recipes:
:mod:`torchrl_fl.experiments.capabilities`).

Example:
    >>> support("state-conditioned", "masked", "parallel", "multisync")
    Exact()
    >>> support("action-only", "random", "vector", "loop", reset="full").error
    "reset='full' cannot end single episodes"
    >>> support("mixed", "none", "parallel", "multisync", action="box")
    Exact()
    >>> support("action-only", "enforcer", "single", "loop", action="box").error
    'a mask over cells cannot choose a continuous action'
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

__all__ = [
    "ACTION_SPACES",
    "ACTORS",
    "AXES",
    "COLLECTORS",
    "KINDS",
    "LOOKAHEADS",
    "RESETS",
    "RULES",
    "STACKS",
    "VALUES",
    "Exact",
    "Refused",
    "Rule",
    "check_cell",
    "rules_table",
    "support",
]

#: Constraint kinds: what the constraints read, and whether the env has a mask of its own.
KINDS: tuple[str, ...] = (
    "action-only",
    "state-conditioned",
    "mixed",
    "action-only+env-mask",
    "state-conditioned+env-mask",
    "mixed+env-mask",
)
#: What chooses the actions.
ACTORS: tuple[str, ...] = ("random", "enforcer", "masked", "none")
#: Env stacks.
STACKS: tuple[str, ...] = (
    "single", "serial", "parallel", "vector", "batched", "minatar", "ale-pixels", "ale-ram",
)
#: How the steps are collected.
COLLECTORS: tuple[str, ...] = ("loop", "collector", "multisync", "ray")
#: The library's axes, in the order :func:`support` takes them.
AXES: dict[str, tuple[str, ...]] = {
    "kind": KINDS, "actor": ACTORS, "stack": STACKS, "collector": COLLECTORS,
}
#: Reset modes and lookahead settings, which some rules also depend on.
RESETS: tuple[str, ...] = ("full", "partial", "none")
#: The action spaces, which some rules also depend on: discrete (``OneHot``/``Categorical``
#: actions, an ``ActionAlphabet``) or Box (``Bounded``/``Unbounded`` float actions read
#: through an ``ActionPartition``).
ACTION_SPACES: tuple[str, ...] = ("discrete", "box")
LOOKAHEADS: tuple[str, ...] = ("product", "per-constraint", "one-step")

#: What each value of each axis means (the docs' legend).
VALUES: dict[str, str] = {
    "action-only": "constraints over action symbols only",
    "state-conditioned": "every constraint has guards on labels (a Labeler before the "
                         "monitors)",
    "mixed": "action-only and state-conditioned constraints in one set",
    "+env-mask": "the env writes its own action mask (ConstraintMonitor(env_mask_key=...)); "
                 "on Box actions a mask over the partition's cells, which ActionProjection "
                 "reads at action_mask_key=... (or in the monitors' mask at mask_key=...)",
    "random": "env.rand_action under ActionMask() outermost (PartialResetActionMask where "
              "the masks come from inside a batched env's workers); in a collector, its "
              "init_random_frames (RayCollector's own argument, which it hands its remote "
              "collectors); a collector's policy=None samples from a copy of the spec that "
              "ActionMask does not update, and is the none actor",
    "enforcer": "ConstraintEnforcer over a Q-value actor",
    "masked": "masked_actor over a ProbabilisticActor (MaskedCategorical, "
              "MaskedOneHotCategorical)",
    "none": "a policy that ignores the masks: the monitors count and flag; on Box actions "
            "any policy (deterministic, Gaussian, TanhNormal), exact under ActionProjection "
            "outermost",
    "discrete": "discrete actions (OneHot or Categorical), constraints over an ActionAlphabet",
    "box": "Box actions (Bounded or Unbounded floats), constraints over an ActionPartition; "
           "the random actor is env.rand_action under ActionProjection outermost (which "
           "projects every action the env receives)",
    "single": "one env",
    "serial": "SerialEnv, monitors and labelers outside or inside the workers",
    "parallel": "ParallelEnv, monitors and labelers outside or inside the workers",
    "vector": "GymEnv(num_envs=N): a gymnasium vector env that resets its rows itself",
    "batched": "a natively batched TorchRL env (partial resets through _reset)",
    "minatar": "MinAtar games, labels from MinAtarLabels",
    "ale-pixels": "ALE games observed on the screen",
    "ale-ram": "ALE games observed on the RAM, labels from AtariBreakoutRAMLabels",
    "loop": "env.rollout or a loop of step_and_maybe_reset, partial resets included",
    "collector": "torchrl.collectors.Collector (SyncDataCollector)",
    "multisync": "torchrl.collectors.MultiSyncCollector (worker processes)",
    "ray": "torchrl.collectors.distributed.RayCollector (Ray actors)",
}


@dataclasses.dataclass(frozen=True)
class Exact:
    """Every step of the cell obeys the Semantics page."""


@dataclasses.dataclass(frozen=True)
class Refused:
    """The cell is refused.

    Attributes:
        message: Why, and what to do instead.
        error: A fragment of the :class:`~torchrl_fl.TorchrlFLError` raised when
            the cell is built; ``None`` where nothing can ask for the cell (an
            application's axis with no setting for it) or where the library does
            not refuse it yet (see :attr:`enforced`).
        enforced: ``False`` for a cell that is not exact but is not refused by
            the code yet: do not use it.
    """

    message: str
    error: str | None = None
    enforced: bool = True


@dataclasses.dataclass(frozen=True)
class Rule:
    """A refused region: the cells whose values are all in the rule's sets.

    An empty set stands for every value of its axis. ``axes`` maps an axis name
    to the values the rule covers; ``resets``, ``lookaheads`` and ``actions``
    restrict it to constraints with one of those reset modes, to that
    lookahead, or to those action spaces (:data:`ACTION_SPACES`).
    """

    refused: Refused
    axes: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
    resets: tuple[str, ...] = ()
    lookaheads: tuple[str, ...] = ()
    actions: tuple[str, ...] = ()

    def covers(self, cell: Mapping[str, str], reset: str, lookahead: str,
               action: str = "discrete") -> bool:
        """Whether the rule refuses ``cell`` (a value per axis) with these qualifiers."""
        return (all(cell[axis] in values for axis, values in self.axes.items() if values)
                and (not self.resets or reset in self.resets)
                and (not self.lookaheads or lookahead in self.lookaheads)
                and (not self.actions or action in self.actions))


_ENV_MASK = tuple(k for k in KINDS if k.endswith("+env-mask"))
_LABELED = tuple(k for k in KINDS if not k.startswith("action-only"))
_GAMES = ("minatar", "ale-pixels", "ale-ram")

#: The refused regions of the library's matrix (every other cell is exact).
RULES: tuple[Rule, ...] = (
    Rule(Refused("MinAtar and ALE envs write no action mask of their own: build the monitors "
                 "without env_mask_key.", error="is not in the env's observation spec"),
         axes={"kind": _ENV_MASK, "stack": _GAMES}),
    Rule(Refused("reset='full' cannot end one episode of a GymEnv(num_envs=N), whose vector "
                 "env resets itself: batch single envs with SerialEnv/ParallelEnv, or use "
                 "reset='partial'.", error="reset='full' cannot end single episodes"),
         axes={"stack": ("vector",)}, resets=("full",)),
    Rule(Refused("lookahead='per-constraint' has no safety game for state-conditioned "
                 "constraints: use lookahead=True (the game on the product) or False (one "
                 "step).", error="lookahead='per-constraint' is not available"),
         axes={"kind": _LABELED, "actor": ("enforcer", "masked")},
         lookaheads=("per-constraint",)),
    Rule(Refused("An env's own mask in a GymEnv(num_envs=N) is not re-read for the rows the "
                 "vector env resets (TorchRL does not show transforms the reset observation): "
                 "batch the env with SerialEnv/ParallelEnv instead.",
                 error="cannot be read for the rows a GymEnv(num_envs=...) resets itself"),
         axes={"kind": _ENV_MASK, "stack": ("vector",)}),
    Rule(Refused("The ConstraintEnforcer and masked_actor choose among discrete actions, and a "
                 "mask over a partition's cells cannot choose or restrict a continuous "
                 "action: on Box actions use ActionProjection(constraints) outermost on the "
                 "env, which projects the action of any actor (the random and none cells).",
                 error="a mask over cells cannot choose a continuous action"),
         axes={"actor": ("enforcer", "masked")}, actions=("box",)),
    Rule(Refused("MinAtar and ALE games have discrete actions: build their constraints over an "
                 "ActionAlphabet (their presets do); an ActionPartition is for Box actions.",
                 error="is an ActionPartition of a Box action space"),
         axes={"stack": _GAMES}, actions=("box",)),
    Rule(Refused("ActionProjection's lookahead='per-constraint' has no safety game for "
                 "state-conditioned constraints: use lookahead=True (the game on the product) "
                 "or False (one step).",
                 error="ActionProjection: lookahead='per-constraint' has no safety game"),
         axes={"kind": _LABELED, "actor": ("random", "none")},
         lookaheads=("per-constraint",), actions=("box",)),
)


def _lookahead_name(lookahead: bool | str) -> str:
    if lookahead is True:
        return "product"
    if lookahead is False:
        return "one-step"
    return str(lookahead)


def _check(name: str, value: str, values: Sequence[str]) -> None:
    from torchrl_fl.errors import TorchrlFLError

    if value not in values:
        raise TorchrlFLError(f"Invalid {name} {value!r}: expected one of {list(values)}.")


def support(
    kind: str,
    actor: str,
    stack: str,
    collector: str,
    *,
    reset: str = "partial",
    lookahead: bool | str = True,
    rules: Sequence[Rule] = RULES,
    action: str = "discrete",
) -> Exact | Refused:
    """The matrix's answer for one cell.

    Args:
        kind: One of :data:`KINDS`.
        actor: One of :data:`ACTORS`.
        stack: One of :data:`STACKS`.
        collector: One of :data:`COLLECTORS`.
        reset: The constraints' reset mode (one of :data:`RESETS`).
        lookahead: The enforcer's or mask's ``lookahead`` (``True``, ``False``,
            ``"per-constraint"``).
        rules: The refused regions (an application passes its own, extended).
        action: The action space, one of :data:`ACTION_SPACES`: ``"discrete"``
            or ``"box"`` (the constraints over an ActionPartition).

    Returns:
        :class:`Refused` of the first rule that covers the cell, else :class:`Exact`.

    Raises:
        TorchrlFLError: If a value is none of its axis's.

    Example:
        >>> support("mixed", "enforcer", "serial", "collector")
        Exact()
        >>> support("state-conditioned", "enforcer", "single", "loop",
        ...         lookahead="per-constraint").error
        "lookahead='per-constraint' is not available"
    """
    cell = {"kind": kind, "actor": actor, "stack": stack, "collector": collector}
    for name, value in cell.items():
        _check(name, value, AXES[name])
    _check("reset", reset, RESETS)
    look = _lookahead_name(lookahead)
    _check("lookahead", look, LOOKAHEADS)
    _check("action", action, ACTION_SPACES)
    for rule in rules:
        if rule.covers(cell, reset, look, action):
            return rule.refused
    return Exact()


def check_cell(*args, **kwargs) -> None:
    """Raise where :func:`support` refuses the cell (same arguments).

    Raises:
        TorchrlFLError: With the refusal's message.

    Example:
        >>> check_cell("action-only", "enforcer", "minatar", "ray")
    """
    answer = support(*args, **kwargs)
    if isinstance(answer, Refused):
        from torchrl_fl.errors import TorchrlFLError

        raise TorchrlFLError(answer.message)


def _values(values: tuple[str, ...], every: tuple[str, ...]) -> str:
    if not values or set(values) == set(every):
        return "any"
    return ", ".join(f"``{v}``" for v in values)


def rules_table(rules: Sequence[Rule] = RULES,
                axes: Mapping[str, tuple[str, ...]] = AXES) -> str:
    """The refused regions as a reStructuredText list-table (the Semantics page's).

    One row per rule: the values of each axis it covers (``any`` for all), the
    reset modes, lookaheads and action spaces it is limited to, and its answer: *refused*
    (the code raises), *not offered* (no setting of an application asks for
    it) or *not exact, not refused yet*. Every cell no row covers is exact.

    Example:
        >>> print(rules_table().splitlines()[0])
        .. list-table::
    """
    head = [*axes, "also", "answer"]
    lines = [".. list-table::", "   :header-rows: 1", "", "   * - " + head[0]]
    lines += [f"     - {h}" for h in head[1:]]
    for rule in rules:
        also = []
        if rule.resets:
            also.append("reset " + ", ".join(f"``{r}``" for r in rule.resets))
        if rule.lookaheads:
            also.append("lookahead " + ", ".join(f"``{v}``" for v in rule.lookaheads))
        if rule.actions:
            also.append("action space " + ", ".join(f"``{v}``" for v in rule.actions))
        answer = ("not exact, not refused yet: " if not rule.refused.enforced else
                  "not offered (no setting asks for it): " if rule.refused.error is None
                  else "refused: ")
        cells = [_values(tuple(rule.axes.get(a, ())), every) for a, every in axes.items()]
        cells += ["; ".join(also) or "", answer + rule.refused.message]
        lines.append("   * - " + cells[0])
        lines += [f"     - {c}" if c else "     -" for c in cells[1:]]
    return "\n".join(lines) + "\n"
