"""The constraint enforcer: a Q-value actor that never picks a violating action.

The paper's enforcer (section 4) asks the policy for its next most preferred
action until one does not violate. For a Q-value policy that is the argmax of
the Q-values with the violating actions masked out, which is what
:class:`ConstraintEnforcer` computes, in plain tensor code, from tables
precomputed on the constraints' DFAs.

**Allowed actions.** With ``lookahead=True`` (the default) an action is allowed
if, after it, some continuation avoids every violation forever: dead ends are
masked too, exactly, on the product of all constraints (see
:func:`~torchrl_fl.automata.product_allowed_table`). The safe set is solved on
every joint state of the product, not only those reachable from the start, so
from any joint state the monitors can be in (after violations too, in any
reset mode) where some action leads to a safe joint state, the enforcer
allows exactly those actions and never walks into a joint dead end. A product
of more than :data:`~torchrl_fl.automata.dfa.MAX_PRODUCT_STATES` joint states
is refused (:class:`~torchrl_fl.automata.AutomataError`).
``lookahead=False`` is the paper's one-step rule: an action is allowed if it
violates no constraint at this step. ``lookahead="per-constraint"`` ANDs each
constraint's own lookahead table, for products too large to tabulate; it does
not see joint dead ends.

**An env's own mask.** With ``action_mask_key`` the enforcer also reads a
mask from the input tensordict (an env's own legal-action mask, or the
monitors' combined mask) and ANDs it with its own: the allowed actions are
those both allow.

**State-conditioned constraints** (see the Semantics page) are read with the
labels of the current state at ``(labels_key, name)``: the tables are then
per joint state and minterm of the union of the used propositions, and the
lookahead is the safety game on the whole product of all the constraints (the
environment picks the labels), from
:func:`~torchrl_fl.automata.product_game`: the same rule, with the labels.
:meth:`ConstraintEnforcer.read_minterm` reads the labels (so does
:class:`~torchrl_fl.modules.ConstraintMask`).

**When no action is allowed** (only in a joint state from which every action
violates or, with lookahead, leads to a dead end, a state the lookahead never
leads into itself; or where the constraints forbid every action the env's
mask allows) the enforcer takes, among the actions the env's mask allows
(all actions without ``action_mask_key``, or where that mask is all False),
those that violate the fewest constraints at this step, then among them those
of least total severity (the sum of ``|penalty|`` of the states they enter),
and picks the one of highest Q-value. It never returns NaN and never a silent
action 0. Each such step sets the ``no_allowed_key`` flag, adds one to
:attr:`ConstraintEnforcer.num_no_allowed`, and a warning is logged (at most once
per ``warn_interval_s`` seconds).

**Training-time enforcement.** The enforcer writes the mask it chose from under
``mask_key``, so ``EGreedyModule(spec, action_mask_key="action_mask")`` after it
explores only allowed actions, and its ``chosen_action_value`` is the masked max,
so ``DQNLoss(value_network=enforcer)`` bootstraps from the best *allowed* next
action. It leaves ``action_value`` as the network computed it (unlike
``QValueModule(action_mask_key=...)``), so the loss's prediction for a stored
action is never ``finfo.min``. :func:`make_enforced_actors` picks where the
enforcer applies: evaluation only (the paper), training, both or neither.
Give ``EGreedyModule`` a *clone* of the env's action spec: it writes the mask
into the spec it holds.

**Cost.** The fallback candidates depend only on the DFA states, so for the
joint-index modes (``lookahead=True``, and ``lookahead=False`` while the
product has at most :data:`~torchrl_fl.automata.dfa.MAX_PRODUCT_STATES`
joint states) the mask to choose from and the no-allowed flag are tabulated
per joint state when the enforcer is built: a forward is then a joint index,
one row lookup and a masked argmax. With ``action_mask_key`` they also keep,
per joint state, the allowed actions before any fallback and each action's rank
under the no-allowed rule (int16), so that ANDing an env's mask costs two more
row lookups and a masked min. ``"per-constraint"`` (and a one-step product too
large to tabulate) computes them per call. The no-allowed counter
is read on the host at most once per second (or per ``warn_interval_s`` if
shorter), and never when no state lacks an allowed action.

The intervention and no-allowed flags describe the greedy choice; an
exploration module after the enforcer may still replace the action.

**Checks.** Each forward checks that every DFA state is in range with one
reduction over the batch (a host synchronization; pass ``check_states=False``
to skip it once a pipeline is known to be sound): a state outside
``0..num_states-1`` raises a :class:`~torchrl_fl.constraint.ConstraintError`
naming the constraint, the value and the row, where an unchecked gather would
either fail with "index out of range" or read another constraint's row.
Q-values may be floating point, integer or bool; integer and bool values are
compared exactly, never through a float cast.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec, Unbounded

from torchrl_fl import _fast
from torchrl_fl.automata import (
    ActionAlphabet,
    ActionPartition,
    AlphabetError,
    product_allowed_table,
)
from torchrl_fl.automata.dfa import MAX_PRODUCT_STATES
from torchrl_fl.automata.labeled import product_game
from torchrl_fl.constraint import Constraint, ConstraintError, MissingKeyError, no_allowed_rule
from torchrl_fl.transforms.labels import label_keys, minterm_table, read_minterm

__all__ = [
    "ENFORCE_WHERE",
    "LOOKAHEAD_MODES",
    "ConstraintEnforcer",
    "EnforcedActors",
    "make_enforced_actors",
]

logger = logging.getLogger(__name__)

#: Accepted values of ``lookahead`` (``True`` is ``"product"``, ``False`` is ``"one-step"``).
LOOKAHEAD_MODES: tuple[str, ...] = ("product", "per-constraint", "one-step")
#: Where :func:`make_enforced_actors` applies the enforcer.
ENFORCE_WHERE: tuple[str, ...] = ("none", "eval", "train", "both")
# The no-allowed counter is read on the host at most this often (seconds), so a forward
# never waits for the device; warn_interval_s, when shorter, reads it more often.
_CHECK_INTERVAL_S = 1.0
# Joint states tabulated per chunk while building the mask table.
_TABLE_CHUNK = 1 << 15


def _lookahead_mode(lookahead: bool | str) -> str:
    if lookahead is True:
        return "product"
    if lookahead is False:
        return "one-step"
    if lookahead in LOOKAHEAD_MODES:
        return lookahead
    raise ConstraintError(
        f"lookahead must be True, False or one of {LOOKAHEAD_MODES}, got {lookahead!r}."
    )


def _as_constraints(constraints: Constraint | Sequence[Constraint]) -> tuple[Constraint, ...]:
    if isinstance(constraints, Constraint):
        constraints = [constraints]
    if isinstance(constraints, str) or not isinstance(constraints, Sequence) or not constraints:
        raise ConstraintError(
            "constraints must be a Constraint or a non-empty sequence of them, got "
            f"{constraints!r}."
        )
    for i, c in enumerate(constraints):
        if not isinstance(c, Constraint):
            raise ConstraintError(f"constraints[{i}] must be a Constraint, got {type(c).__name__}.")
    names = [c.name for c in constraints]
    if len(set(names)) != len(names):
        raise ConstraintError(f"constraint names must be distinct (they name keys), got {names}.")
    first = constraints[0].alphabet
    for c in constraints[1:]:
        if c.alphabet != first:
            raise AlphabetError(
                f"All constraints must share one action alphabet: {constraints[0].name!r} has "
                f"{first.action_symbols}, {c.name!r} has {c.alphabet.action_symbols}."
            )
    return tuple(constraints)


def refuse_box_actions(alphabet: ActionAlphabet, spec: TensorSpec | None, who: str) -> None:
    """Refuse constraints over an :class:`~torchrl_fl.automata.ActionPartition` on Box actions.

    A mask over a partition's cells cannot choose or restrict a continuous
    action: the Box-action enforcer is the projection.

    Raises:
        ConstraintError: If ``alphabet`` is a partition and ``spec`` is a float
            ``Bounded``/``Unbounded`` spec; the message points to ``ActionProjection``.
    """
    is_box = isinstance(spec, (Bounded, Unbounded)) and spec.dtype.is_floating_point
    if isinstance(alphabet, ActionPartition) and is_box:
        raise ConstraintError(
            f"{who}: the constraints are over an ActionPartition of {alphabet.num_cells} cells "
            f"and the action spec is a continuous {type(spec).__name__} of shape "
            f"{tuple(spec.shape)}; a mask over cells cannot choose a continuous action. "
            "Expected a discrete action spec here; for Box actions use "
            "ActionProjection(constraints) outermost on the env (exact for any actor)."
        )


def _action_spec(q_actor: TensorDictModuleBase, action_key: NestedKey, spec, num_actions: int,
                 alphabet: ActionAlphabet):
    if spec is None:
        actor_spec = getattr(q_actor, "spec", None)
        if isinstance(actor_spec, Composite):
            actor_spec = actor_spec.get(action_key, None)
        spec = actor_spec
    if spec is None:
        spec = OneHot(num_actions)
        logger.debug("ConstraintEnforcer: no action spec given or found; using %s.", spec)
    if isinstance(spec, Composite):
        spec = spec[action_key]
    refuse_box_actions(alphabet, spec, "ConstraintEnforcer")
    if type(spec) is OneHot:
        action_space = "one-hot"
    elif type(spec) is Categorical:
        action_space = "categorical"
    else:
        raise ConstraintError(
            f"The action spec must be OneHot or Categorical, got {type(spec).__name__}."
        )
    if spec.space.n != num_actions:
        raise ConstraintError(
            f"The action spec has {spec.space.n} actions but the constraints' alphabet has "
            f"{num_actions}."
        )
    return spec, action_space


def _writer(tensordict: TensorDictBase, device: torch.device) -> Callable:
    """``tensordict.set``, through the fast path of :mod:`torchrl_fl._fast` where it applies."""
    return _fast.writer(tensordict, device)


# Plain tensor attributes (not buffers) that ``_apply`` moves but never converts.
_PLAIN_TABLES = (
    "_no_allowed_count",
    "_mask_table",
    "_stuck_table",
    "_allowed_table",
    "_rank_table",
    "_sizes",
)


def _exact_values(action_values: torch.Tensor) -> torch.Tensor:
    """Q-values in a dtype whose comparisons are exact and that argmax accepts."""
    if action_values.is_complex():
        raise ConstraintError(
            f"Q-values must be real (floating point, integer or bool), got {action_values.dtype}."
        )
    if action_values.dtype == torch.bool:
        return action_values.to(torch.uint8)
    return action_values


def _choose(
    allowed: torch.Tensor,
    count: torch.Tensor,
    severity: torch.Tensor,
    candidates: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The mask to choose from and the no-allowed flag, from the rule's inputs ``[N, A]``.

    ``allowed & candidates`` where it is not empty; elsewhere
    :func:`~torchrl_fl.constraint.no_allowed_rule` among ``candidates`` (all
    actions if ``None``).
    """
    if candidates is not None:
        allowed = allowed & candidates
    no_allowed = ~allowed.any(-1)
    fallback = no_allowed_rule(count, severity, candidates)
    return torch.where(no_allowed.unsqueeze(-1), fallback, allowed), no_allowed


def _rank(count: torch.Tensor, severity: torch.Tensor) -> torch.Tensor:
    """Per row, how many actions come strictly before each under the no-allowed rule.

    Equal ``(count, severity)`` pairs get equal ranks, so the minimum rank over
    any set of actions picks exactly the rule's candidates in that set.
    """
    c_a, c_b = count.unsqueeze(-1), count.unsqueeze(-2)
    s_a, s_b = severity.unsqueeze(-1), severity.unsqueeze(-2)
    before = (c_b < c_a) | ((c_b == c_a) & (s_b < s_a))
    return before.sum(-1).to(torch.int16)


def _choose_ranked(
    allowed: torch.Tensor, rank: torch.Tensor, candidates: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_choose` restricted to ``candidates``, from tabulated ranks (see :func:`_rank`)."""
    allowed = allowed & candidates
    no_allowed = ~allowed.any(-1)
    fallback = no_allowed_rule(rank, None, candidates)
    return torch.where(no_allowed.unsqueeze(-1), fallback, allowed), no_allowed


class ConstraintEnforcer(TensorDictModuleBase):
    """Masked argmax over Q-values: the best action that violates no constraint.

    Runs ``q_actor``, reads each constraint's DFA state from
    ``("constraints", name, "state")`` (written by
    :class:`~torchrl_fl.transforms.ConstraintMonitor`), and writes:

    - ``action_key``: the best allowed action, encoded as the action spec says
      (one-hot or categorical);
    - ``chosen_action_value_key``: its Q-value (the masked max), ``[*B, 1]``;
    - ``mask_key``: the actions it chose from, bool ``[*B, A]``, never all False;
    - ``intervention_key``: bool ``[*B, 1]``, whether the action differs from the
      unconstrained argmax;
    - ``no_allowed_key``: bool ``[*B, 1]``, whether no action was allowed (see
      the module docstring for the rule used then).

    With ``action_mask_key``, the mask found there (bool ``[*B, A]``: an env's
    own mask, or the monitors' combined mask) is ANDed with the enforcer's;
    where the AND is empty, the no-allowed rule chooses among the actions that
    mask allows, and ``no_allowed_key`` is True.

    ``action_value_key`` is left as ``q_actor`` wrote it. All tables are buffers,
    so the module is picklable, moves with ``.to(device)``, and its forward is
    branch-free tensor code.

    Args:
        q_actor: a TensorDict module writing ``action_value_key`` (a
            ``QValueActor``, or any module producing Q-values ``[*B, A]``).
        constraints: one :class:`~torchrl_fl.constraint.Constraint` or several,
            over the same action alphabet.
        lookahead: ``True`` (dead-end aware, on the whole product of all
            constraints), ``False`` (the paper's one-step rule) or
            ``"per-constraint"`` (each constraint's own lookahead, ANDed: blind
            to joint dead ends, for products too large to tabulate).
        action_key: where the action is written.
        action_value_key: where ``q_actor`` writes the Q-values.
        chosen_action_value_key: where the masked max is written.
        mask_key: where the allowed mask is written (``None`` to skip).
        intervention_key: where the intervention flag is written (``None`` to skip).
        no_allowed_key: where the no-allowed-action flag is written (``None`` to skip).
        action_mask_key: where to read a mask of the actions the env allows, ANDed
            with the enforcer's own (``None``: the enforcer's mask alone). It may
            equal ``mask_key``: the mask is read before it is overwritten.
        spec: the action spec; defaults to ``q_actor.spec``, else ``OneHot(A)``.
        warn_interval_s: least number of seconds between two warnings about
            steps with no allowed action.
        check_states: check on every forward that the DFA states are in range
            (one reduction over the batch, which synchronizes with the device).
        labels_key: for state-conditioned constraints, the prefix of the label
            entries ``(labels_key, name)`` of the current state (written by a
            :class:`~torchrl_fl.transforms.Labeler`). The tables are then per
            joint state and minterm of the union of the used propositions, and
            the lookahead is the safety game on the whole product of all
            constraints (:func:`~torchrl_fl.automata.product_game`);
            ``"per-constraint"`` is refused.

    Raises:
        ConstraintError: if the constraints, ``lookahead``, ``q_actor`` or the
            spec do not fit.
        AlphabetError: if the constraints do not share one alphabet.
        AutomataError: if the product of the DFAs is too large to tabulate (use
            ``lookahead="per-constraint"``).

    Example:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import QValueActor
        >>> from torchrl_fl.constraint import Constraint
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> q_actor = QValueActor(TensorDictModule(lambda x: x, ["q"], ["action_value"]),
        ...                       spec=Categorical(2))
        >>> enforcer = ConstraintEnforcer(q_actor, [c])
        >>> td = TensorDict({"q": torch.tensor([[1.0, 0.0], [1.0, 0.0]]),
        ...                  ("constraints", "no-ll", "state"): torch.tensor([0, 1])}, [2])
        >>> out = enforcer(td)
        >>> out["action"].tolist(), out["enforcer_intervention"].squeeze(-1).tolist()
        ([0, 1], [False, True])
    """

    def __init__(
        self,
        q_actor: TensorDictModuleBase,
        constraints: Constraint | Sequence[Constraint],
        *,
        lookahead: bool | str = True,
        action_key: NestedKey = "action",
        action_value_key: NestedKey = "action_value",
        chosen_action_value_key: NestedKey = "chosen_action_value",
        mask_key: NestedKey | None = "action_mask",
        intervention_key: NestedKey | None = "enforcer_intervention",
        no_allowed_key: NestedKey | None = "enforcer_no_allowed",
        action_mask_key: NestedKey | None = None,
        spec: TensorSpec | None = None,
        warn_interval_s: float = 60.0,
        check_states: bool = True,
        labels_key: NestedKey = "labels",
    ) -> None:
        constraints = _as_constraints(constraints)
        mode = _lookahead_mode(lookahead)
        conditioned = [c.name for c in constraints if c.is_state_conditioned]
        if conditioned and mode == "per-constraint":
            raise ConstraintError(
                f"lookahead='per-constraint' is not available for the state-conditioned "
                f"constraints {conditioned}; expected lookahead=True (the safety game on the "
                "product) or False (one step)."
            )
        if not isinstance(q_actor, TensorDictModuleBase):
            raise ConstraintError(
                f"q_actor must be a TensorDict module (e.g. a QValueActor), got "
                f"{type(q_actor).__name__}."
            )
        if action_value_key not in q_actor.out_keys:
            raise ConstraintError(
                f"q_actor must write {action_value_key!r}; its out_keys are {q_actor.out_keys}."
            )
        alphabet = constraints[0].alphabet
        num_actions = alphabet.num_actions
        action_spec, action_space = _action_spec(q_actor, action_key, spec, num_actions,
                                                 alphabet)
        super().__init__()
        self.q_actor = q_actor
        self._constraints = constraints
        self.lookahead = mode
        self.action_space = action_space
        self._spec = Composite({action_key: action_spec.clone()}, shape=())
        self.action_key = action_key
        self.action_value_key = action_value_key
        self.chosen_action_value_key = chosen_action_value_key
        self.mask_key = mask_key
        self.intervention_key = intervention_key
        self.no_allowed_key = no_allowed_key
        self.action_mask_key = action_mask_key
        self.warn_interval_s = float(warn_interval_s)
        self.check_states = bool(check_states)
        self.state_keys = [c.state_key for c in constraints]
        extra = [] if action_mask_key is None else [action_mask_key]
        self._label_keys: list[tuple[str, ...]] = []
        self._num_labels = 1
        if conditioned:
            used, minterms, _, _ = product_game([c.dfa for c in constraints], alphabet,
                                                lookahead=False)
            self._label_keys = label_keys(used, labels_key)
            self._num_labels = len(minterms)
            self._label_lut = minterm_table(minterms)
            extra += self._label_keys
        self.in_keys = list(dict.fromkeys([*q_actor.in_keys, *self.state_keys, *extra]))
        optional = [mask_key, intervention_key, no_allowed_key]
        self.out_keys = list(
            dict.fromkeys(
                [*q_actor.out_keys, action_key, action_value_key, chosen_action_value_key]
                + [k for k in optional if k is not None]
            )
        )
        self._register_tables(constraints, mode, alphabet)
        # An event counter, not model state: a plain tensor attribute (moved in _apply), so
        # functional calls (DQNLoss, target params) never swap it out.
        self._no_allowed_count = torch.zeros((), dtype=torch.long)
        self._warned_count = 0
        self._last_warning = -math.inf
        self._next_check = -math.inf

    # ----------------------------------------------------------------- tables
    def _register_tables(self, constraints, mode: str, alphabet) -> None:
        n, q_max, num_actions = (
            len(constraints),
            max(c.num_states for c in constraints),
            len(alphabet),
        )
        violation = torch.zeros(n, q_max, num_actions, dtype=torch.bool)
        severity = torch.zeros(n, q_max, num_actions, dtype=torch.float32)
        per_constraint = torch.ones(n, q_max, num_actions, dtype=torch.bool)
        for i, c in enumerate(constraints):
            q = c.num_states
            if self._label_keys:  # the labeled tables replace these (_register_labeled_tables)
                continue
            violation[i, :q] = c.violation_table.cpu()
            penalty = c.penalty_table.cpu().abs()
            severity[i, :q] = torch.where(
                c.violation_table.cpu(), penalty[c.transition_table.cpu()], 0.0
            )
            if mode == "per-constraint":
                lookahead = c.dfa.allowed_table(alphabet, lookahead=True)
                per_constraint[i, :q] = torch.from_numpy(np.asarray(lookahead, dtype=bool))
        self.register_buffer("_violation", violation.reshape(n * q_max, num_actions))
        self.register_buffer("_severity", severity.reshape(n * q_max, num_actions))
        self.register_buffer("_offsets", torch.arange(n, dtype=torch.long) * q_max)
        sizes = [c.num_states for c in constraints]
        strides = [math.prod(sizes[i + 1 :]) for i in range(n)]
        self.register_buffer("_strides", torch.tensor(strides, dtype=torch.long))
        if mode == "product" and not self._label_keys:
            table = product_allowed_table([c.dfa for c in constraints], alphabet, lookahead=True)
            allowed = torch.from_numpy(np.array(table, dtype=bool))
        elif mode == "per-constraint":
            allowed = per_constraint.reshape(n * q_max, num_actions)
        else:
            allowed = torch.zeros(0, num_actions, dtype=torch.bool)  # derived from _violation
        self.register_buffer("_allowed", allowed)
        if self._label_keys:
            self._register_labeled_tables(constraints, mode, alphabet, sizes, strides)
            return
        # Derived lookup tables, plain attributes (moved in _apply) so that state_dict and the
        # loss's functional parameters stay as they were: the mask to choose from [J, A] and
        # the no-allowed flag [J] per joint state, when the joint index is used and fits.
        # With an env's mask (action_mask_key), the tabulated modes also keep, per joint state,
        # the allowed actions before any fallback [J, A] and the rank of each action under the
        # no-allowed rule [J, A] (0: fewest violations then least severe; equal pairs, equal
        # ranks), so that the rule restricted to the env's mask is a masked min of the ranks.
        total = math.prod(sizes)
        self._sizes = torch.tensor(sizes, dtype=torch.long)
        self._joint_strides = tuple(strides)
        self._tabulated = mode == "product" or (mode == "one-step" and total <= MAX_PRODUCT_STATES)
        self._mask_table = torch.zeros(0, num_actions, dtype=torch.bool)
        self._stuck_table = torch.zeros(0, dtype=torch.bool)
        self._allowed_table = torch.zeros(0, num_actions, dtype=torch.bool)
        self._rank_table = torch.zeros(0, num_actions, dtype=torch.int16)
        self._never_stuck = False
        if self._tabulated:
            masks, stuck, allowed_rows, ranks = [], [], [], []
            for start in range(0, total, _TABLE_CHUNK):
                joint = torch.arange(start, min(start + _TABLE_CHUNK, total), dtype=torch.long)
                states = joint.unsqueeze(-1).div(self._strides, rounding_mode="floor") % self._sizes
                allowed_raw, count, severity = self._rule_inputs(states)
                mask, no_allowed = _choose(allowed_raw, count, severity, None)
                masks.append(mask)
                stuck.append(no_allowed)
                if self.action_mask_key is not None:
                    allowed_rows.append(allowed_raw)
                    ranks.append(_rank(count, severity))
            self._mask_table = torch.cat(masks)
            self._stuck_table = torch.cat(stuck)
            self._never_stuck = not bool(self._stuck_table.any())
            if self.action_mask_key is not None:
                self._allowed_table = torch.cat(allowed_rows)
                self._rank_table = torch.cat(ranks)

    def _register_labeled_tables(self, constraints, mode, alphabet, sizes, strides) -> None:
        """Per joint state and minterm (row ``joint * M + m``): the mask, flag, allowed, rank."""
        dfas = [c.dfa for c in constraints]
        _, _, nexts, allowed = product_game(dfas, alphabet, lookahead=mode == "product")
        total, num_m, num_actions = allowed.shape
        components = np.unravel_index(np.arange(total), sizes)
        count = np.zeros(allowed.shape, dtype=np.int64)
        severity = np.zeros(allowed.shape, dtype=np.float32)
        for c, table, q in zip(constraints, nexts, components, strict=True):
            entered = table[q]
            violating = c.accepting_mask.cpu().numpy()[entered]
            count += violating
            severity += np.where(violating, np.abs(c.penalty_table.cpu().numpy())[entered], 0.0)
        allowed_raw = torch.from_numpy(np.ascontiguousarray(allowed)).reshape(-1, num_actions)
        count_t = torch.from_numpy(count).reshape(-1, num_actions)
        severity_t = torch.from_numpy(severity).reshape(-1, num_actions)
        mask, no_allowed = _choose(allowed_raw, count_t, severity_t, None)
        self._sizes = torch.tensor(sizes, dtype=torch.long)
        self._joint_strides = tuple(strides)
        self._tabulated = True
        self._mask_table = mask
        self._stuck_table = no_allowed
        self._never_stuck = not bool(no_allowed.any())
        self._allowed_table = allowed_raw
        self._rank_table = _rank(count_t, severity_t)

    def _labeled_rows(self, tensordict: TensorDictBase, joint: torch.Tensor) -> torch.Tensor:
        """``joint * M + m``, with ``m`` the minterm of the labels in ``tensordict``."""
        minterm = self.read_minterm(tensordict, joint.shape, joint.device)
        return torch.add(minterm, joint, alpha=self._num_labels)

    @property
    def label_keys(self) -> list[tuple[str, ...]]:
        """The label entries the enforcer reads (empty for action-only constraints)."""
        return list(self._label_keys)

    def read_minterm(
        self, tensordict: TensorDictBase, shape: torch.Size, device: torch.device | None = None
    ) -> torch.Tensor:
        """The minterm index of the current labels, as :meth:`select` takes it.

        Reads the labels at :attr:`label_keys` (the labels of the state the
        action is chosen in, written by a
        :class:`~torchrl_fl.transforms.Labeler`) and returns, per row, the
        index of their minterm in the union of the constraints' used
        propositions. A forward reads them with this method; so does
        :class:`~torchrl_fl.modules.ConstraintMask`.

        Args:
            tensordict: Holds the labels, bool ``[*B, 1]`` each.
            shape: The shape of the result (``[N]`` with ``N = B.numel()``, or ``B``).
            device: Where the result is needed (default: the labels' device).

        Returns:
            int64 ``shape``.

        Raises:
            ConstraintError: If the constraints are action-only, a label is
                missing or malformed, or (with ``check_states``) the labels are
                ones the declarations rule out.

        Example:
            >>> from tensordict import TensorDict
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl_fl.automata import Propositions
            >>> from torchrl_fl.constraint import Constraint
            >>> c = Constraint.from_regex("no-blind-fire", ".* f<!alien>", ["n", "f"],
            ...                           propositions=Propositions(["alien"]))
            >>> enforcer = ConstraintEnforcer(
            ...     TensorDictModule(lambda x: x, ["q"], ["action_value"]), c)
            >>> td = TensorDict({("labels", "alien"): torch.tensor([[False], [True]])}, [2])
            >>> enforcer.read_minterm(td, torch.Size([2])).tolist()
            [0, 1]
        """
        if not self._label_keys:
            raise ConstraintError(
                "ConstraintEnforcer.read_minterm: the constraints "
                f"{[c.name for c in self._constraints]} read no labels (action-only); expected "
                "at least one state-conditioned constraint."
            )
        lut = self._label_lut
        if device is not None and lut.device != torch.device(device):
            self._label_lut = lut = lut.to(device)
        minterm = read_minterm(tensordict, self._label_keys, lut, shape,
                               "ConstraintEnforcer", "input")
        if self.check_states and not torch.compiler.is_compiling() and bool((minterm < 0).any()):
            raise ConstraintError(
                f"ConstraintEnforcer: labels at {self._label_keys} that the declarations rule "
                f"out; expected one of the minterms of the constraints' propositions."
            )
        return minterm

    def _apply(self, fn: Callable, recurse: bool = True):
        # Tables are never converted by ``.to(dtype)``/``.half()``: only moved. The severities
        # are the one floating-point table; a cast (and back) would round them and could
        # reorder the no-allowed rule, so the original tensor is moved instead.
        severity = self._severity
        out = super()._apply(fn, recurse)
        self._buffers["_severity"] = severity.to(self._buffers["_severity"].device)
        for name in _PLAIN_TABLES:
            tensor = getattr(self, name)
            setattr(self, name, fn(tensor).to(tensor.dtype))  # device moves only
        return out

    # ------------------------------------------------------------- attributes
    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """The enforced constraints, in joint-index order."""
        return self._constraints

    @property
    def spec(self) -> Composite:
        """``Composite({action_key: action_spec})``; ``DQNLoss`` reads the action space here."""
        return self._spec

    @property
    def num_no_allowed(self) -> int:
        """Number of rows (env steps, or loss samples) processed with no allowed action.

        Counts every forward call, including those made by a loss module on
        replay data; reading it synchronizes with the device.
        """
        return int(self._no_allowed_count)

    def count_no_allowed(self, no_allowed: torch.Tensor) -> None:
        """Adds the rows flagged in ``no_allowed`` to :attr:`num_no_allowed`.

        For callers of :meth:`select` that want its no-allowed rows counted as
        a forward counts them. It never reads the counter (no host
        synchronization) and logs nothing.

        Args:
            no_allowed: bool, one flag per row (the last output of :meth:`select`).

        Example:
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl_fl.constraint import Constraint
            >>> c = Constraint.from_regex("no-l", ".* l", ["l"])  # every step violates
            >>> enforcer = ConstraintEnforcer(
            ...     TensorDictModule(lambda x: x, ["q"], ["action_value"]), c)
            >>> _, _, none = enforcer.select(torch.zeros(3, 1), torch.zeros(3, 1))
            >>> enforcer.count_no_allowed(none)
            >>> enforcer.num_no_allowed
            3
        """
        self._no_allowed_count.add_(no_allowed.sum())

    def reset_counters(self) -> None:
        """Sets :attr:`num_no_allowed` back to zero."""
        self._no_allowed_count.zero_()
        self._warned_count = 0
        self._next_check = -math.inf

    # ---------------------------------------------------------------- compute
    def _rule_inputs(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the allowed set and the no-allowed rule need, for states ``[N, n]``.

        Returns the allowed actions before any fallback ``[N, A]``, the number of
        constraints each action violates at this step ``[N, A]`` and the total
        severity of those violations ``[N, A]``.
        """
        num = states.shape[0]
        num_actions = self._violation.shape[-1]
        rows = (states + self._offsets).reshape(-1)
        violation = self._violation.index_select(0, rows).view(num, -1, num_actions)
        if self.lookahead == "product":
            joint = (states * self._strides).sum(-1)
            allowed = self._allowed.index_select(0, joint)
        elif self.lookahead == "per-constraint":
            allowed = self._allowed.index_select(0, rows).view(num, -1, num_actions).all(1)
        else:
            allowed = ~violation.any(1)
        severity = self._severity.index_select(0, rows).view(num, -1, num_actions).sum(1)
        return allowed, violation.sum(1), severity

    def _dynamic_mask(
        self, states: torch.Tensor, env_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The mask to choose from ``[N, A]`` and the no-allowed flag ``[N]``, from the tables.

        Used per call for ``"per-constraint"`` (and a one-step product too large
        to tabulate), and once over every joint state to build the lookup tables
        of the joint-index modes.
        """
        return _choose(*self._rule_inputs(states), env_mask)

    def _check_states(self, states: Sequence[torch.Tensor], batch: torch.Size) -> None:
        """Raise a ConstraintError if a DFA state is outside ``0..num_states-1``.

        One reduction over the batch; the message is built only on failure.
        """
        if len(states) == 1:
            bad = (states[0] < 0) | (states[0] >= self._sizes[0])
        else:
            stacked = torch.stack(list(states), -1)
            bad = ((stacked < 0) | (stacked >= self._sizes)).any(-1)
        if not bool(bad.any()):
            return
        for c, key, state in zip(self._constraints, self.state_keys, states, strict=True):
            wrong = ((state < 0) | (state >= c.num_states)).nonzero()
            if wrong.numel():
                row = int(wrong[0, 0])
                where = tuple(int(i) for i in np.unravel_index(row, tuple(batch))) if batch else ()
                raise ConstraintError(
                    f"ConstraintEnforcer: DFA state {int(state[row])} of constraint {c.name!r} "
                    f"(key {key!r}) at batch index {where} is out of range; expected "
                    f"0..{c.num_states - 1}. The states must come from the ConstraintMonitor of "
                    f"this constraint ({int(wrong.shape[0])} bad row(s))."
                )

    def read_action_mask(
        self, tensordict: TensorDictBase, num_rows: int, num_actions: int | None = None
    ) -> torch.Tensor:
        """The env's mask at ``action_mask_key``, checked, as :meth:`select` takes it.

        The mask is reshaped to ``[N, A]``; a non-bool mask is read as
        ``!= 0``, and an all-False row allows every action (as in a forward).

        Args:
            tensordict: Holds the mask, bool (or 0/1) ``[*B, A]``.
            num_rows: ``N``, the number of rows the mask must hold (``B.numel()``).
            num_actions: ``A`` (``None``: the constraints' number of actions).

        Returns:
            bool ``[N, A]``, never all False in a row.

        Raises:
            MissingKeyError: If the mask is missing from ``tensordict``.
            ConstraintError: If it does not hold ``num_rows`` rows of
                ``num_actions`` actions, or the enforcer has no ``action_mask_key``.

        Example:
            >>> from tensordict import TensorDict
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl_fl.constraint import Constraint
            >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
            >>> enforcer = ConstraintEnforcer(TensorDictModule(lambda x: x, ["q"],
            ...     ["action_value"]), c, action_mask_key="env_mask")
            >>> td = TensorDict({"env_mask": torch.tensor([[1, 0], [0, 0]])}, [2])
            >>> enforcer.read_action_mask(td, 2).tolist()
            [[True, False], [True, True]]
        """
        if self.action_mask_key is None:
            raise ConstraintError(
                "ConstraintEnforcer.read_action_mask: the enforcer reads no env mask "
                "(action_mask_key=None); expected an enforcer built with action_mask_key."
            )
        if num_actions is None:
            num_actions = self._violation.shape[-1]
        env_mask = tensordict.get(self.action_mask_key, None)
        if env_mask is None:
            raise MissingKeyError(
                f"ConstraintEnforcer: the action mask {self.action_mask_key!r} (action_mask_key) "
                f"is missing from the input; expected a bool mask [*B, {num_actions}] written by "
                "the env or a ConstraintMonitor, or pass action_mask_key=None."
            )
        if env_mask.shape[-1] != num_actions or env_mask.numel() != num_rows * num_actions:
            raise ConstraintError(
                f"ConstraintEnforcer: the action mask at {self.action_mask_key!r} has shape "
                f"{tuple(env_mask.shape)}; expected {num_rows} rows of {num_actions} actions."
            )
        env_mask = env_mask.reshape(num_rows, num_actions)
        if env_mask.dtype != torch.bool:
            env_mask = env_mask != 0
        return env_mask | ~env_mask.any(-1, keepdim=True)

    @staticmethod
    def _masked_argmax(action_values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if action_values.is_floating_point():
            # Masked actions get -inf and allowed ones at least finfo.min, so the argmax is
            # always an allowed action, the first allowed one if every allowed Q-value is -inf.
            lowest = torch.finfo(action_values.dtype).min
            return torch.where(mask, action_values.clamp_min(lowest), -math.inf).argmax(-1)
        values = _exact_values(action_values)
        # Integers, compared exactly: the first allowed action of the largest allowed value.
        best = torch.where(mask, values, torch.iinfo(values.dtype).min).amax(-1, keepdim=True)
        return (mask & (values == best)).to(torch.uint8).argmax(-1)

    def select(
        self,
        action_values: torch.Tensor,
        states: torch.Tensor,
        action_mask: torch.Tensor | None = None,
        minterm: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The constrained argmax, on plain tensors.

        Args:
            action_values: Q-values ``[N, A]`` (floating point, integer or bool).
            states: the DFA states ``[N, n]``, one column per constraint.
            action_mask: the actions the env allows, bool ``[N, A]``, ANDed with the
                enforcer's mask (``None``: all); an all-False row allows all.
            minterm: for state-conditioned constraints, the index ``[N]`` of the
                labels' minterm (of the union of the used propositions).

        Returns:
            ``(action, mask, no_allowed)``: the chosen action indices ``[N]``
            (int64), the mask chosen from ``[N, A]`` (the allowed actions, or the
            fallback candidates where none is allowed) and whether none was
            allowed ``[N]``.

        Raises:
            ConstraintError: if a state is out of range (with ``check_states``).

        Example:
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl_fl.constraint import Constraint
            >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
            >>> enforcer = ConstraintEnforcer(
            ...     TensorDictModule(lambda x: x, ["q"], ["action_value"]), c)
            >>> action, mask, none = enforcer.select(torch.tensor([[2.0, 1.0]]),
            ...                                      torch.tensor([[1]]))
            >>> action.tolist(), mask.tolist(), none.tolist()
            ([1], [[False, True]], [False])
        """
        mask, no_allowed = self.allowed(states, action_mask, minterm)
        return self._masked_argmax(action_values, mask), mask, no_allowed

    def allowed(
        self,
        states: torch.Tensor,
        action_mask: torch.Tensor | None = None,
        minterm: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The mask :meth:`select` chooses from, without choosing: on plain tensors.

        Args:
            states: As for :meth:`select`.
            action_mask: As for :meth:`select`.
            minterm: As for :meth:`select`.

        Returns:
            ``(mask, no_allowed)``: the allowed actions ``[N, A]`` (the fallback
            candidates where none is allowed, so never an all-False row) and
            whether none was allowed ``[N]``.

        Raises:
            ConstraintError: if a state is out of range (with ``check_states``).
        """
        states = states.long()
        if self.check_states and not torch.compiler.is_compiling():
            self._check_states(states.unbind(-1), states.shape[:1])
        if action_mask is not None:
            action_mask = action_mask.bool()
            action_mask = action_mask | ~action_mask.any(-1, keepdim=True)
        if self._label_keys and minterm is None:
            raise ConstraintError(
                "ConstraintEnforcer.select: the constraints are state-conditioned; expected "
                "minterm= (the index [N] of the labels' minterm)."
            )
        if self._tabulated and action_mask is None:
            joint = (states * self._strides).sum(-1)
            if self._label_keys:
                joint = torch.add(minterm.long(), joint, alpha=self._num_labels)
            mask = self._mask_table.index_select(0, joint)
            no_allowed = self._stuck_table.index_select(0, joint)
        elif self._tabulated and self._rank_table.numel():
            joint = (states * self._strides).sum(-1)
            if self._label_keys:
                joint = torch.add(minterm.long(), joint, alpha=self._num_labels)
            mask, no_allowed = _choose_ranked(
                self._allowed_table.index_select(0, joint),
                self._rank_table.index_select(0, joint),
                action_mask,
            )
        else:
            mask, no_allowed = self._dynamic_mask(states, action_mask)
        return mask, no_allowed

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Runs ``q_actor`` and replaces its action with the best allowed one.

        Args:
            tensordict: holds ``q_actor``'s inputs and every constraint's state
                (and the mask at ``action_mask_key`` when given).

        Returns:
            ``tensordict``, updated with the keys listed in the class docstring.

        Raises:
            MissingKeyError: if a constraint state, the action values or the action mask
                are missing.
            ConstraintError: if a DFA state is out of range (with ``check_states``),
                the action mask has the wrong shape, or the Q-values are complex.
        """
        tensordict = self.q_actor(tensordict)
        action_values = tensordict.get(self.action_value_key, None)
        if action_values is None:
            raise MissingKeyError(f"q_actor did not write {self.action_value_key!r}.")
        batch = action_values.shape[:-1]
        num_actions = action_values.shape[-1]
        flat = len(batch) == 1  # then no reshape is needed, in or out
        flat_values = action_values if flat else action_values.reshape(-1, num_actions)
        num = flat_values.shape[0]
        states = []
        for key in self.state_keys:
            state = tensordict.get(key, None)
            if state is None:
                raise MissingKeyError(
                    f"DFA state {key!r} not found; wrap the env in a ConstraintMonitor for "
                    f"constraint {key[1]!r}."
                )
            if state.dim() != 1:
                state = state.reshape(num)
            states.append(state if state.dtype == torch.long else state.long())
        if self.check_states and not torch.compiler.is_compiling():
            self._check_states(states, batch)
        env_mask = None
        if self.action_mask_key is not None:
            env_mask = self.read_action_mask(tensordict, num, num_actions)
        stuck = not self._never_stuck or env_mask is not None
        if self._tabulated and (env_mask is None or self._rank_table.numel()):  # one row lookup
            joint = states[-1]
            for state, stride in zip(states[-2::-1], self._joint_strides[-2::-1], strict=True):
                joint = torch.add(joint, state, alpha=stride)
            if self._label_keys:
                joint = self._labeled_rows(tensordict, joint)
            if env_mask is None:
                mask = self._mask_table.index_select(0, joint)
                no_allowed = self._stuck_table.index_select(0, joint) if stuck else None
            else:
                mask, no_allowed = _choose_ranked(
                    self._allowed_table.index_select(0, joint),
                    self._rank_table.index_select(0, joint),
                    env_mask,
                )
        else:
            mask, no_allowed = self._dynamic_mask(torch.stack(states, -1), env_mask)
        action = self._masked_argmax(flat_values, mask)
        chosen = flat_values.gather(-1, action.unsqueeze(-1))

        write = _writer(tensordict, action_values.device)
        if self.action_space == "one-hot":
            encoded = torch.nn.functional.one_hot(action, num_actions)
            if not flat:
                encoded = encoded.reshape(*batch, num_actions)
        else:
            encoded = action if flat else action.reshape(batch)
            previous = tensordict.get(self.action_key, None)
            if previous is not None and previous.shape != encoded.shape:
                encoded = encoded.reshape(previous.shape)  # e.g. a trailing singleton dim
        write(self.action_key, encoded)
        write(self.chosen_action_value_key, chosen if flat else chosen.reshape(*batch, 1))
        if self.mask_key is not None:
            write(self.mask_key, mask if flat else mask.reshape(*batch, num_actions))
        if self.intervention_key is not None:
            greedy = _exact_values(flat_values).argmax(-1)
            intervention = (action != greedy).unsqueeze(-1)
            write(self.intervention_key, intervention if flat else intervention.reshape(*batch, 1))
        if self.no_allowed_key is not None:
            if stuck:
                flag = no_allowed.unsqueeze(-1) if flat else no_allowed.reshape(*batch, 1)
            else:
                flag = torch.zeros((*batch, 1), dtype=torch.bool, device=action.device)
            write(self.no_allowed_key, flag)
        if stuck:
            self.count_no_allowed(no_allowed)
            if not torch.compiler.is_compiling():
                self._maybe_warn()
        return tensordict

    def _maybe_warn(self) -> None:
        now = time.monotonic()
        if now < self._next_check:  # reading the counter would wait for the device
            return
        self._next_check = now + min(_CHECK_INTERVAL_S, self.warn_interval_s)
        count = int(self._no_allowed_count)
        if count > self._warned_count and now - self._last_warning >= self.warn_interval_s:
            logger.warning(
                "ConstraintEnforcer: no action was allowed in %d step(s) (%d new); took the "
                "action with the fewest violations, then least severe, then highest Q. "
                "Constraints: %s.",
                count,
                count - self._warned_count,
                [c.name for c in self._constraints],
            )
            self._warned_count = count
            self._last_warning = now

    def extra_repr(self) -> str:
        """One line for ``repr``: constraint names, lookahead mode and action space."""
        names = [c.name for c in self._constraints]
        return (
            f"constraints={names}, lookahead={self.lookahead!r}, action_space={self.action_space!r}"
        )


class EnforcedActors(NamedTuple):
    """The actors :func:`make_enforced_actors` hands to the training loop.

    Attributes:
        train_actor: greedy actor for collection (wrap it in ``EGreedyModule``)
            and value network for ``DQNLoss``.
        eval_actor: greedy actor for evaluation.
        exploration_mask_key: ``action_mask_key`` for ``EGreedyModule``
            (``None`` when training is unconstrained).
        enforcer: the :class:`ConstraintEnforcer`, or ``None`` for ``where="none"``.
    """

    train_actor: TensorDictModuleBase
    eval_actor: TensorDictModuleBase
    exploration_mask_key: NestedKey | None
    enforcer: ConstraintEnforcer | None


def make_enforced_actors(
    q_actor: TensorDictModuleBase,
    constraints: Constraint | Sequence[Constraint],
    *,
    where: str = "eval",
    **enforcer_kwargs,
) -> EnforcedActors:
    """Chooses where the enforcer applies: evaluation, training, both or neither.

    ``"eval"`` is the paper's protocol: train the plain actor, enforce at test
    time. ``"train"`` enforces during training only: masked exploration (pass
    ``exploration_mask_key`` to ``EGreedyModule``) and masked DQN targets (use
    ``train_actor`` as ``DQNLoss``'s value network). ``"both"`` does both. The
    enforcer wraps ``q_actor`` itself, so all actors share its parameters.

    Args:
        q_actor: the Q-value actor.
        constraints: the constraints to enforce.
        where: one of :data:`ENFORCE_WHERE`.
        **enforcer_kwargs: passed to :class:`ConstraintEnforcer`.

    Returns:
        An :class:`EnforcedActors`.

    Raises:
        ConstraintError: if ``where`` is unknown (or the enforcer cannot be built).

    Example:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_fl.constraint import Constraint
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> q = TensorDictModule(lambda x: x, ["q"], ["action_value"])
        >>> actors = make_enforced_actors(q, [c], where="train")
        >>> actors.train_actor is actors.enforcer, actors.eval_actor is q
        (True, True)
    """
    if where not in ENFORCE_WHERE:
        raise ConstraintError(f"where must be one of {ENFORCE_WHERE}, got {where!r}.")
    if where == "none":
        return EnforcedActors(q_actor, q_actor, None, None)
    enforcer = ConstraintEnforcer(q_actor, constraints, **enforcer_kwargs)
    train = enforcer if where in ("train", "both") else q_actor
    evaluation = enforcer if where in ("eval", "both") else q_actor
    return EnforcedActors(
        train, evaluation, enforcer.mask_key if train is enforcer else None, enforcer
    )
