"""The NumPy core of the Gymnasium wrappers: B rows of DFA states, stepped and masked.

:class:`ConstraintCore` holds, for ``B`` rows (one per env: one for a single
env, one per sub-env of a vector env), the DFA state of every constraint, the
minterm of the labels of the current observation and the violations counted
since each row's reset. Its tables are built once from the constraints (with
:mod:`torchrl_fl.automata` and, for the no-allowed rule,
:func:`~torchrl_fl.constraint.no_allowed_rule`); a step or a mask is then a few
NumPy gathers over all rows at once, with no Python loop per row and no torch.
Inside, a row is one running index, its joint DFA state times the number of
minterms plus its minterm, and a step is one gather per result from tables
fused over the product (the next index, each constraint's violation, the cost,
the penalty, the end of episode), a mask one gather.

**The model** is the one of the Semantics page and of the TorchRL
:class:`~torchrl_fl.ConstraintMonitor`:

- :meth:`ConstraintCore.step` advances every constraint with the action and
  the labels of the observation the action was chosen in (the stored minterm,
  set by :meth:`~ConstraintCore.reset`, :meth:`~ConstraintCore.observe` or the
  previous step's ``next_minterm``). A violation is a step into an accepting
  state. After it a ``"partial"`` constraint goes back to its start state, a
  ``"none"`` one stays in the accepting state, and a ``"full"`` one stays there
  too and asks for the episode to end (``terminate``).
- :meth:`ConstraintCore.mask` is the mask of the next action: the actions
  allowed from the joint state of all constraints under the labels of the
  current observation. With ``lookahead=True`` an action is allowed iff it
  leads to a joint state from which the agent can avoid every violation
  forever, whatever the labels (the safety game on the product,
  :func:`~torchrl_fl.automata.product_allowed_table` and
  :func:`~torchrl_fl.automata.product_game`, as the
  :class:`~torchrl_fl.ConstraintEnforcer` solves it); with ``lookahead=False``
  iff it violates no constraint at this step. Where no action is allowed the
  joint rule applies (fewest violating constraints, then least total severity
  ``|penalty|``) and the row's fallback flag is set: a mask is never all False.

**Labels.** A state-conditioned constraint reads propositions of the
observation. The core takes them as the index of their *minterm* in
:attr:`ConstraintCore.minterms` (the truth values of
:attr:`ConstraintCore.propositions`, the union of the propositions the
constraints use); :meth:`ConstraintCore.labels_of` computes it with the
labeling function:

- single env (``batched=False``): ``labeling(observation) -> Mapping[str, bool]``;
- batched (``batched=True``): ``labeling(observations) -> Mapping[str, ndarray]``
  with a bool array ``[B]`` per proposition.

The mapping must hold every used proposition; other names must be declared
propositions (they are ignored); values must be ``bool`` (or ``numpy.bool_``,
or bool arrays when batched).

**API** (the wrappers of :mod:`torchrl_fl.gym` build on it):

- ``ConstraintCore(constraints, num_actions, *, lookahead=True, labeling=None,
  batch_size=1, batched=None)``;
- attributes ``names``, ``num_actions``, ``num_states`` (per constraint),
  ``propositions``, ``minterms``, ``batch_size``, ``resets`` (per constraint),
  and the per-row arrays ``states`` int64 ``[B, C]`` (read-only; assign a whole
  array to set it), ``minterm`` int64 ``[B]`` (a copy), ``counts`` int64
  ``[B, C]`` (violations since the row's reset); ``state_columns()``, the
  states as ``[C, B]``;
- ``labels_of(observations) -> int64 [B]``;
- ``reset(rows=None, minterm=None)``, ``observe(minterm, rows=None)``;
- ``mask(minterm=None) -> (bool [B, A], bool [B])``, and
  ``mask_within(env_mask, minterm=None)``, the same combined with an env's own
  mask of legal actions (the joint rule among the legal ones where nothing
  legal is allowed);
- ``step(actions, minterm=None, next_minterm=None, rows=None, *, checked=False,
  restart=None) -> StepResult``;
- for one row (``B == 1``), the same in plain Python, without NumPy's per-call
  cost: ``step_one(action, next_minterm=None) -> (violations, cost, penalty,
  terminate)``, ``mask_one() -> (mask row, fallback)`` and
  ``mask_one_within(env_mask row)``.

Example:
    >>> from torchrl_fl import Constraint
    >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"], penalty=-1.0)
    >>> core = ConstraintCore([c], 2, batch_size=2)
    >>> core.reset()
    >>> core.step(np.array([0, 1])).violation.tolist()
    [[False], [False]]
    >>> core.mask()[0].tolist()        # row 0 after an l: only r is allowed
    [[False, True], [True, True]]
    >>> result = core.step(np.array([0, 0]))
    >>> result.violation.tolist(), result.penalty.tolist(), core.states.tolist()
    ([[True], [False]], [-1.0, 0.0], [[0], [1]])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from torchrl_fl.automata import ActionPartition, product_allowed_table
from torchrl_fl.automata.labeled import LabeledDFA, product_game
from torchrl_fl.constraint import Constraint, ConstraintError

__all__ = ["ConstraintCore", "StepResult", "as_constraints"]

try:  # the C function itself, without the array-function dispatch of np.count_nonzero
    from numpy._core.multiarray import count_nonzero as _count_nonzero
except ImportError:  # pragma: no cover - NumPy 1
    _count_nonzero = np.count_nonzero

_UINT64 = np.dtype(np.uint64)


class StepResult(NamedTuple):
    """What one step of :class:`ConstraintCore` gives, per row.

    Attributes:
        violation: bool ``[B, C]``, whether each constraint was violated.
        cost: float64 ``[B]``, the number of violations at this step.
        penalty: float64 ``[B]``, the sum of the violated constraints' penalties.
        terminate: bool ``[B]``, whether a ``"full"``-mode constraint was violated.
    """

    violation: np.ndarray
    cost: np.ndarray
    penalty: np.ndarray
    terminate: np.ndarray


def as_constraints(constraints: Constraint | Sequence[Constraint]) -> tuple[Constraint, ...]:
    """Check a constraint or a sequence of them: distinct names, one discrete alphabet.

    Args:
        constraints: A :class:`~torchrl_fl.Constraint` or a non-empty sequence.

    Returns:
        The constraints as a tuple.

    Raises:
        ConstraintError: If it is empty, holds a non-Constraint, repeats a name,
            mixes alphabets or has a Box partition as its alphabet.
    """
    if isinstance(constraints, Constraint):
        constraints = [constraints]
    if isinstance(constraints, str) or not isinstance(constraints, Sequence) or not constraints:
        raise ConstraintError(
            f"constraints must be a Constraint or a non-empty sequence of them, got "
            f"{constraints!r}."
        )
    for i, c in enumerate(constraints):
        if not isinstance(c, Constraint):
            raise ConstraintError(
                f"constraints[{i}] must be a Constraint, got {type(c).__name__}: {c!r}."
            )
        if isinstance(c.alphabet, ActionPartition):
            raise ConstraintError(
                f"Constraint {c.name!r} is over a partition of Box actions; expected a "
                "constraint over discrete actions (the Gymnasium wrappers mask Discrete spaces)."
            )
    names = [c.name for c in constraints]
    if len(set(names)) != len(names):
        raise ConstraintError(f"constraint names must be distinct, got {names}.")
    first = constraints[0]
    for c in constraints[1:]:
        if c.alphabet != first.alphabet:
            raise ConstraintError(
                f"All constraints must share one action alphabet: {first.name!r} has "
                f"{list(first.alphabet.action_symbols)}, {c.name!r} has "
                f"{list(c.alphabet.action_symbols)}."
            )
    return tuple(constraints)


def _tallies(constraints: Sequence[Constraint], nexts: Sequence[np.ndarray],
             shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per joint state, minterm and action ``[J, M, A]``: the count and severity of violations.

    The number of constraints the action violates at once and their total
    severity ``|penalty|`` (float32, as the TorchRL side sums it).
    """
    components = np.unravel_index(np.arange(shape[0]), [n.shape[0] for n in nexts])
    count = np.zeros(shape, dtype=np.int64)
    severity = np.zeros(shape, dtype=np.float32)
    for c, table, q in zip(constraints, nexts, components, strict=True):
        entered = table[q]
        violating = c.accepting_mask.cpu().numpy()[entered]
        count += violating
        severity += np.where(violating, np.abs(c.penalty_table.cpu().numpy())[entered], 0.0)
    return count, severity


def _rule_tables(
    constraints: Sequence[Constraint], nexts: Sequence[np.ndarray], allowed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The mask ``[J * M, A]`` and no-allowed flag ``[J * M]`` per joint state and minterm.

    ``allowed`` ``[J, M, A]`` before any fallback; where a row is empty, the
    joint rule (:func:`~torchrl_fl.constraint.no_allowed_rule`) over the count
    and severity of the violations each action makes at once.
    """
    import torch

    from torchrl_fl.constraint import no_allowed_rule

    num_actions = allowed.shape[-1]
    count, severity = _tallies(constraints, nexts, allowed.shape)
    allowed = allowed.reshape(-1, num_actions)
    stuck = ~allowed.any(-1)
    chosen = no_allowed_rule(torch.from_numpy(count.reshape(-1, num_actions)),
                             torch.from_numpy(severity.reshape(-1, num_actions))).numpy()
    mask = np.where(stuck[:, None], chosen, allowed)
    return np.ascontiguousarray(mask), stuck


class ConstraintCore:
    """DFA states, masks, violations and counts of ``B`` rows, in NumPy.

    Args:
        constraints: A :class:`~torchrl_fl.Constraint` or a sequence of them,
            over one alphabet of ``num_actions`` discrete actions.
        num_actions: The env's number of actions ``A`` (its ``Discrete.n``).
        lookahead: Mask dead ends of the product too (default), or only the
            actions that violate at once.
        labeling: For state-conditioned constraints, the labeling function of
            the observation (see the module's docstring); required then, and
            refused for action-only constraints.
        batch_size: The number of rows ``B``.
        batched: Whether ``labeling`` takes a batch of ``B`` observations and
            returns bool arrays ``[B]``; default ``batch_size > 1``.

    Raises:
        ConstraintError: If the constraints do not fit (see
            :func:`as_constraints`), their alphabet has another number of actions
            than ``num_actions``, ``labeling`` is missing, not callable or given
            for action-only constraints, or ``batch_size`` is not a positive int.
        AutomataError: If the product of the constraints is too large.
    """

    def __init__(
        self,
        constraints: Constraint | Sequence[Constraint],
        num_actions: int,
        *,
        lookahead: bool = True,
        labeling: Callable[[Any], Mapping[str, Any]] | None = None,
        batch_size: int = 1,
        batched: bool | None = None,
    ) -> None:
        constraints = as_constraints(constraints)
        if isinstance(num_actions, bool) or not isinstance(num_actions, (int, np.integer)) \
                or num_actions < 1:
            raise ConstraintError(f"num_actions must be a positive int, got {num_actions!r}.")
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) \
                or batch_size < 1:
            raise ConstraintError(f"batch_size must be a positive int, got {batch_size!r}.")
        if not isinstance(lookahead, bool):
            raise ConstraintError(f"lookahead must be True or False, got {lookahead!r}.")
        num_actions, batch_size = int(num_actions), int(batch_size)
        alphabet = constraints[0].alphabet
        if alphabet.num_actions != num_actions:
            raise ConstraintError(
                f"The constraints' alphabet {list(alphabet.action_symbols)} has "
                f"{alphabet.num_actions} actions; expected {num_actions}, the env's number of "
                "actions (one symbol per action index)."
            )
        conditioned = [c.name for c in constraints if c.is_state_conditioned]
        if conditioned and labeling is None:
            raise ConstraintError(
                f"The constraints {conditioned} are state-conditioned; expected labeling=, a "
                "function of the observation returning a mapping from proposition to bool."
            )
        if not conditioned and labeling is not None:
            raise ConstraintError(
                "labeling= was given but every constraint is action-only; expected "
                "labeling=None (or a state-conditioned constraint that reads labels)."
            )
        if labeling is not None and not callable(labeling):
            raise ConstraintError(f"labeling must be callable, got {labeling!r}.")
        self._constraints = constraints
        self._labeling = labeling
        self._batched = batch_size > 1 if batched is None else bool(batched)
        self.names: tuple[str, ...] = tuple(c.name for c in constraints)
        self.num_actions = num_actions
        self.batch_size = batch_size
        self.lookahead = lookahead
        self.num_states: tuple[int, ...] = tuple(c.num_states for c in constraints)
        self.resets: tuple[str, ...] = tuple(c.reset for c in constraints)
        self._build_tables(constraints, alphabet, lookahead)
        self._jm = np.zeros(batch_size, dtype=np.int64)  # joint * M + minterm per row
        self._counts_t = np.zeros((len(constraints), batch_size), dtype=np.int64)
        #: int64 ``[B, C]``: each row's violations per constraint since its reset (a view).
        self.counts = self._counts_t.T
        self._zeros = np.zeros(batch_size)
        self._zeros.flags.writeable = False
        self._falses = np.zeros(batch_size, dtype=bool)
        self._falses.flags.writeable = False
        self._labels_checked = False
        self.reset()

    # ------------------------------------------------------------------ tables
    def _build_tables(self, constraints, alphabet, lookahead: bool) -> None:
        dfas = [c.dfa for c in constraints]
        if any(isinstance(d, LabeledDFA) for d in dfas):
            used, minterms, nexts, allowed = product_game(dfas, alphabet, lookahead=lookahead)
            self.propositions: tuple[str, ...] = tuple(used)
            self.minterms: tuple[tuple[bool, ...], ...] = tuple(minterms)
            self._declared = next(d.propositions for d in dfas if isinstance(d, LabeledDFA))
        else:
            allowed = product_allowed_table(dfas, alphabet, lookahead=lookahead)[:, None, :]
            nexts = [d.action_table(alphabet)[:, None, :] for d in dfas]
            self.propositions, self.minterms, self._declared = (), ((),), None
        num_m, num_c = len(self.minterms), len(constraints)
        mask, stuck = _rule_tables(constraints, nexts, np.asarray(allowed, dtype=bool))
        self._mask_table, self._stuck_table = mask, stuck
        self._nexts = nexts  # for the env-mask tables, built on first use (_env_tables)
        self._env_rule: tuple[np.ndarray, np.ndarray] | None = None
        self._env_lists: tuple[list, list] | None = None  # the same as lists, for one row
        # The rows' truth is one running index per row, jm = joint * M + minterm (joint:
        # the row-major index of the DFA states). The fused step tables are indexed by
        # jm * A + a: the joint state after the step (a "partial" constraint back at its
        # start after a violation) times M, each constraint's violation, their number, the
        # sum of their penalties and whether one ends the episode ("full").
        sizes = self.num_states
        total = math.prod(sizes)
        components = np.unravel_index(np.arange(total), sizes)  # C arrays [J]
        shape = (total, num_m, self.num_actions)
        after_joint = np.zeros(shape, dtype=np.int64)
        violation = np.zeros(shape + (num_c,), dtype=bool)
        penalty = np.zeros(shape, dtype=np.float64)
        terminate = np.zeros(shape, dtype=bool)
        strides = [math.prod(sizes[i + 1:]) for i in range(num_c)]
        for i, (c, n, q) in enumerate(zip(constraints, nexts, components, strict=True)):
            entered = n[q]  # [J, M, A]
            violated = c.accepting_mask.cpu().numpy()[entered]
            after = np.where(violated & (c.reset == "partial"), c.start, entered)
            after_joint += after * strides[i]
            violation[..., i] = violated
            penalty += np.where(violated, c.penalty_table.cpu().numpy()[entered], 0.0)
            if c.reset == "full":
                terminate |= violated
        # One more row of A entries, jm = J * M, for the rows that restart at a step
        # (step(restart=...)): the start state whatever the action, no violation.
        starts = np.array([c.start for c in constraints], dtype=np.int64)
        start_j = int(starts @ np.array(strides, dtype=np.int64)) * num_m
        pad = self.num_actions
        self._restart_jm = total * num_m
        self._next_j = np.concatenate([(after_joint * num_m).reshape(-1),
                                       np.full(pad, start_j, dtype=np.int64)])
        self._violation_rows = np.concatenate([violation.reshape(-1, num_c),
                                               np.zeros((pad, num_c), dtype=bool)])
        self._violation_t = np.ascontiguousarray(self._violation_rows.T)
        self._cost = self._violation_rows.sum(1).astype(np.float64)
        self._step_penalty = np.concatenate([penalty.reshape(-1), np.zeros(pad)])
        terminate = np.concatenate([terminate.reshape(-1), np.zeros(pad, dtype=bool)])
        self._any_penalty = bool(self._step_penalty.any())
        #: Whether some violation has a nonzero penalty (else a step's penalty is all 0).
        self.penalized = self._any_penalty
        self._terminates = terminate
        self._any_full = "full" in self.resets
        # the DFA states of each jm, [J * M, C] and [C, J * M]
        self._states_of = np.repeat(np.stack(components, 1).astype(np.int64), num_m, axis=0)
        self._states_t = np.ascontiguousarray(self._states_of.T)
        self._strides = np.array(strides, dtype=np.int64)
        self._starts = starts
        self._start_jm = start_j
        self._num_m = num_m
        self._limit = np.array(self.num_actions, dtype=np.uint64)  # 0-d: a cheaper compare
        self._scalar: tuple | None = None  # the tables as lists, for step_one (built on use)
        k = len(self.propositions)
        lut = np.full(2**k, -1, dtype=np.int64)
        for i, m in enumerate(self.minterms):
            lut[sum(int(v) << (k - 1 - j) for j, v in enumerate(m))] = i
        self._minterm_lut = lut
        self._weights = (1 << np.arange(k - 1, -1, -1)).astype(np.int64)

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """The constraints, in order (column ``c`` of :attr:`states` is ``constraints[c]``)."""
        return self._constraints

    @property
    def starts(self) -> np.ndarray:
        """int64 ``[C]``: each constraint's start state."""
        return self._starts.copy()

    # ------------------------------------------------------------------ labels
    def labels_of(self, observations: Any) -> np.ndarray:
        """The minterm index ``[B]`` of the labels of ``observations``.

        Args:
            observations: One observation (``batched=False``) or a batch of ``B``
                (``batched=True``), as the labeling function takes it.

        Returns:
            int64 ``[B]``; zeros when the constraints read no labels.

        Raises:
            ConstraintError: If the labeling returns something other than a
                mapping, misses a used proposition, names an undeclared one, gives
                a value that is not bool (a bool array ``[B]`` when batched), or
                labels that the declarations rule out.
        """
        if self._labeling is None:
            return np.zeros(self.batch_size, dtype=np.int64)
        labels = self._labeling(observations)
        if not isinstance(labels, Mapping):
            raise ConstraintError(
                f"The labeling returned {type(labels).__name__} {labels!r}; expected a mapping "
                f"from proposition name to bool, with keys {list(self.propositions)}."
            )
        if not self._labels_checked:
            self._check_names(labels)
        code = np.zeros(self.batch_size, dtype=np.int64)
        for name, weight in zip(self.propositions, self._weights, strict=True):
            value = labels[name]
            if self._batched:
                if not isinstance(value, np.ndarray) or value.dtype != np.bool_ \
                        or value.shape != (self.batch_size,):
                    raise ConstraintError(
                        f"The labeling's value for {name!r} is {_describe(value)}; expected a "
                        f"numpy bool array of shape ({self.batch_size},), one label per env."
                    )
                code += value * weight
            else:
                if not isinstance(value, (bool, np.bool_)):
                    raise ConstraintError(
                        f"The labeling's value for {name!r} is {_describe(value)}; expected a "
                        "bool (True or False)."
                    )
                if value:
                    code += weight
        minterm = self._minterm_lut[code]
        if (minterm < 0).any():
            row = int(np.flatnonzero(minterm < 0)[0])
            got = {p: bool((code[row] >> (len(self.propositions) - 1 - j)) & 1)
                   for j, p in enumerate(self.propositions)}
            raise ConstraintError(
                f"The labeling gave {got} (row {row}), which the declarations "
                f"{self._declared!r} rule out; expected one of the minterms "
                f"{list(self.minterms)} of {list(self.propositions)}."
            )
        return minterm

    def _check_names(self, labels: Mapping[str, Any]) -> None:
        missing = [p for p in self.propositions if p not in labels]
        unknown = [k for k in labels if not isinstance(k, str) or k not in self._declared]
        if missing or unknown:
            raise ConstraintError(
                f"The labeling returned the names {list(labels)}; expected every proposition "
                f"the constraints read, {list(self.propositions)} (missing: {missing}), and "
                f"only declared names {list(self._declared.names)} (unknown: {unknown})."
            )
        self._labels_checked = True

    def _check_minterm(self, minterm: Any) -> np.ndarray:
        minterm = np.asarray(minterm)
        if minterm.shape != (self.batch_size,) or minterm.dtype.kind not in "iu":
            raise ConstraintError(
                f"minterm must be an int array of shape ({self.batch_size},), got "
                f"{_describe(minterm)}."
            )
        if minterm.size and (minterm.min() < 0 or minterm.max() >= len(self.minterms)):
            raise ConstraintError(
                f"minterm values must be in [0, {len(self.minterms)}), got {minterm.tolist()}."
            )
        return minterm.astype(np.int64, copy=False)

    def _check_rows(self, rows: Any) -> np.ndarray | None:
        if rows is None:
            return None
        rows = np.asarray(rows)
        if rows.dtype != np.bool_ or rows.shape != (self.batch_size,):
            raise ConstraintError(
                f"rows must be a bool array of shape ({self.batch_size},), got "
                f"{_describe(rows)}."
            )
        return rows

    # ------------------------------------------------------------------- state
    @property
    def states(self) -> np.ndarray:
        """int64 ``[B, C]``: each row's DFA state per constraint (read-only; assign to set).

        Assigning an int array ``[B, C]`` of states (each in
        ``[0, num_states[c])``) sets every row's DFA states, keeping minterms and
        counts.
        """
        states = self._states_of.take(self._jm, axis=0)
        states.flags.writeable = False  # a write to this copy would be lost
        return states

    @states.setter
    def states(self, value: Any) -> None:
        value = np.asarray(value)
        if value.shape != (self.batch_size, len(self.names)) or value.dtype.kind not in "iu" \
                or (value < 0).any() or (value >= np.array(self.num_states)).any():
            raise ConstraintError(
                f"states must be an int array of shape ({self.batch_size}, {len(self.names)}) "
                f"with column c in [0, num_states[c]) {list(self.num_states)}, got "
                f"{_describe(value)}."
            )
        self._jm[:] = (value.astype(np.int64) @ self._strides) * self._num_m + self.minterm

    def state_columns(self) -> np.ndarray:
        """int64 ``[C, B]``, a fresh array: :attr:`states` transposed, row ``c`` per constraint."""
        return self._states_t.take(self._jm, axis=1)

    @property
    def minterm(self) -> np.ndarray:
        """int64 ``[B]``: the stored labels' minterm of each row (a copy)."""
        if self._num_m == 1:
            return np.zeros(self.batch_size, dtype=np.int64)
        return self._jm % self._num_m

    def reset(self, rows: np.ndarray | None = None, minterm: np.ndarray | None = None) -> None:
        """Restart the DFAs and counts of ``rows`` (all rows if ``None``).

        Args:
            rows: bool ``[B]``, the rows whose env reset.
            minterm: int ``[B]``, the labels' minterm of the reset observations
                (read on ``rows`` only); ``None`` for minterm 0 (no labels).
        """
        rows = self._check_rows(rows)
        fresh = self._start_jm if minterm is None \
            else self._check_minterm(minterm) + self._start_jm
        if rows is None:
            self._jm[:] = fresh
            self._counts_t.fill(0)
        else:
            np.copyto(self._jm, fresh, where=rows)
            np.copyto(self._counts_t, 0, where=rows)

    def observe(self, minterm: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Store the labels' minterm of the current observations (of ``rows``, or all).

        Args:
            minterm: int ``[B]``.
            rows: bool ``[B]``, the rows to store it for (``None``: all).
        """
        minterm = self._check_minterm(minterm)
        rows = self._check_rows(rows)
        if self._num_m == 1:
            return  # the only minterm, 0, is already stored
        jm = self._jm - self._jm % self._num_m + minterm
        np.copyto(self._jm, jm, where=True if rows is None else rows)

    def joint(self) -> np.ndarray:
        """int64 ``[B]``: the row-major index of each row's joint DFA state."""
        return self._jm // self._num_m if self._num_m > 1 else self._jm.copy()

    def mask(self, minterm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The allowed next actions of every row, never all False.

        Args:
            minterm: int ``[B]``, the labels' minterm of the current
                observations; ``None`` for the stored one.

        Returns:
            ``(mask, fallback)``: bool ``[B, A]``, a copy, and bool ``[B]``, True
            where no action was allowed and the joint rule chose the mask.
        """
        index = self._jm
        if minterm is not None:
            index = index - index % self._num_m + self._check_minterm(minterm)
        return self._mask_table.take(index, axis=0), self._stuck_table.take(index)

    def _env_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """The rule's inputs for an env's own mask, per running index ``[J * M, A]``.

        The allowed actions before any fallback (bool), and each action's rank
        under the joint rule (int64: how many actions violate fewer
        constraints, or as many with less total severity), so that among any
        set of candidates the minimum rank picks exactly the rule's choice.
        Built on first use: an env without its own mask never pays for them.
        """
        if self._env_rule is None:
            num_a = self.num_actions
            count, severity = _tallies(self._constraints, self._nexts,
                                       (math.prod(self.num_states), self._num_m, num_a))
            count, severity = count.reshape(-1, num_a), severity.reshape(-1, num_a)
            rank = np.empty(count.shape, dtype=np.int64)
            for start in range(0, count.shape[0], 4096):  # [rows, A, A] a chunk at a time
                c, v = count[start:start + 4096], severity[start:start + 4096]
                before = (c[:, None, :] < c[:, :, None]) \
                    | ((c[:, None, :] == c[:, :, None]) & (v[:, None, :] < v[:, :, None]))
                rank[start:start + 4096] = before.sum(-1)
            raw = self._mask_table & ~self._stuck_table[:, None]
            self._env_rule = (raw, rank)
        return self._env_rule

    def mask_within(self, env_mask: np.ndarray, minterm: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`mask` combined with an env's own mask of legal actions.

        The actions both allow; in a row where none is, the joint rule among
        the env's legal actions (fewest violating constraints, then least
        total severity) and the row's fallback flag. A row whose env mask is
        all False stays all False, with the flag set (as the TorchRL
        :class:`~torchrl_fl.ConstraintMonitor` does with ``env_mask_key``).

        Args:
            env_mask: bool ``[B, A]``, the env's legal actions (not checked:
                the wrappers check what the env gives).
            minterm: int ``[B]``, the labels' minterm of the current
                observations; ``None`` for the stored one.

        Returns:
            ``(mask, fallback)``: bool ``[B, A]``, fresh, and bool ``[B]``.

        Example:
            >>> from torchrl_fl import Constraint
            >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r", "s"])
            >>> core = ConstraintCore([c], 3, batch_size=2)
            >>> _ = core.step(np.array([0, 1]))             # row 0 after l: l would violate
            >>> mask, fallback = core.mask_within(np.array([[True, True, False],
            ...                                             [True, False, False]]))
            >>> mask.tolist(), fallback.tolist()
            ([[False, True, False], [True, False, False]], [False, False])
            >>> core.mask_within(np.array([[True, False, False]] * 2))[1].tolist()
            [True, False]
        """
        index = self._jm
        if minterm is not None:
            index = index - index % self._num_m + self._check_minterm(minterm)
        raw, rank = self._env_tables()
        mask = raw.take(index, axis=0)
        mask &= env_mask
        empty = ~mask.any(1)
        if _count_nonzero(empty):
            rows = np.flatnonzero(empty)
            legal = env_mask[rows]
            ranks = np.where(legal, rank.take(index[rows], axis=0), self.num_actions)
            mask[rows] = legal & (ranks == ranks.min(1, keepdims=True))
        return mask, empty

    def mask_one_within(self, env_mask: Sequence[bool]) -> tuple[list[bool], bool]:
        """:meth:`mask_within` of a single row (``B == 1``), in plain Python.

        Args:
            env_mask: The env's legal actions, ``A`` truth values (a list of
                bools or 0/1 ints; not checked).

        Returns:
            ``(mask, fallback)``: a fresh list of ``A`` bools and the flag.
        """
        if self._env_lists is None:
            raw, rank = self._env_tables()
            self._env_lists = (raw.tolist(), rank.tolist())
        index = int(self._jm[0])
        mask = [bool(r and e) for r, e in zip(self._env_lists[0][index], env_mask, strict=True)]
        if True in mask:
            return mask, False
        ranks = self._env_lists[1][index]
        best = min((k for k, e in zip(ranks, env_mask, strict=True) if e), default=None)
        return [bool(e) and k == best for k, e in zip(ranks, env_mask, strict=True)], True

    def check_actions(self, actions: Any) -> np.ndarray:
        """The actions as int64 ``[B]``, checked: integers in ``[0, A)``.

        Raises:
            ConstraintError: If an action is not an integer, is out of range, or
                there is not one action per row.
        """
        array = actions
        if type(array) is not np.ndarray or array.dtype != np.int64 \
                or array.shape != (self.batch_size,):
            array = np.asarray(actions)
            if array.dtype.kind not in "iu" or array.shape not in ((self.batch_size,), ()) \
                    or (array.shape == () and self.batch_size != 1):
                raise ConstraintError(
                    f"actions must be integers, one per env ({self.batch_size}), got "
                    f"{_describe(actions)}; expected action indices in [0, {self.num_actions})."
                )
            if array.dtype.kind == "u" and array.max() >= self.num_actions:  # before a cast
                raise ConstraintError(
                    f"action {int(array.max())} is out of range; expected an action index in "
                    f"[0, {self.num_actions})."
                )
            array = array.reshape(self.batch_size).astype(np.int64, copy=False)
        if _count_nonzero(array.view(_UINT64) >= self._limit):  # negatives wrap to huge
            bad = array[(array < 0) | (array >= self.num_actions)]
            raise ConstraintError(
                f"action {int(bad[0])} is out of range; expected an action index in "
                f"[0, {self.num_actions})."
            )
        return array

    def step_one(self, action: int, next_minterm: int | None = None
                 ) -> tuple[list[bool], float, float, bool]:
        """:meth:`step` for a single row (``B == 1``), in plain Python.

        The same tables and the same result as :meth:`step`, for a single env,
        where NumPy's cost per call would dominate a step.

        Args:
            action: The action index, an int in ``[0, A)`` (checked).
            next_minterm: The minterm of the observation the env returned (stored
                for the next mask and step); ``None`` to keep the stored one.

        Returns:
            ``(violations, cost, penalty, terminate)``: per constraint whether it
            was violated, their number, the sum of their penalties, and whether a
            ``"full"`` constraint was violated.

        Raises:
            ConstraintError: If the core has more than one row, or the action is
                not an int in ``[0, A)``.
        """
        if self.batch_size != 1:
            raise ConstraintError(
                f"step_one steps a single row; this core has {self.batch_size}: use step()."
            )
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) \
                or not 0 <= action < self.num_actions:
            raise ConstraintError(
                f"action {action!r} is not an action index; expected an int in "
                f"[0, {self.num_actions})."
            )
        if self._scalar is None:
            self._scalar = (self._next_j.tolist(), self._violation_rows.tolist(),
                            self._cost.tolist(), self._step_penalty.tolist(),
                            self._terminates.tolist())
        after, violates, costs, penalties, ends = self._scalar
        jm = int(self._jm[0])
        index = jm * self.num_actions + int(action)
        violations, cost = violates[index], costs[index]
        if cost:
            self._counts_t[:, 0] += violations
        if next_minterm is not None:
            if isinstance(next_minterm, bool) or not isinstance(next_minterm, (int, np.integer)) \
                    or not 0 <= next_minterm < self._num_m:
                raise ConstraintError(
                    f"next_minterm must be an int in [0, {self._num_m}), got {next_minterm!r}."
                )
            self._jm[0] = after[index] + int(next_minterm)
        else:
            self._jm[0] = after[index] + jm % self._num_m
        return list(violations), cost, penalties[index], ends[index]

    def mask_one(self) -> tuple[np.ndarray, bool]:
        """:meth:`mask` of a single row (``B == 1``): bool ``[A]`` (a copy) and the fallback."""
        index = int(self._jm[0])
        return self._mask_table[index].copy(), bool(self._stuck_table[index])

    def step(
        self,
        actions: Any,
        minterm: np.ndarray | None = None,
        next_minterm: np.ndarray | None = None,
        rows: np.ndarray | None = None,
        *,
        checked: bool = False,
        restart: np.ndarray | None = None,
    ) -> StepResult:
        """Advance every constraint of every row (or of ``rows``) by one action.

        Args:
            actions: int ``[B]`` (or a scalar when ``B == 1``), checked.
            minterm: int ``[B]``, the labels' minterm of the observations the
                actions were chosen in; ``None`` for the stored one.
            next_minterm: int ``[B]``, the minterm of the observations the env
                returned, stored for the next mask and step (``None``: keep).
            rows: bool ``[B]``, the rows that step (``None``: all); the others
                keep their state, minterm and count and report no violation.
            checked: Whether ``actions`` is already what :meth:`check_actions`
                returned for them (an int64 array ``[B]`` in ``[0, A)``), so that
                the check is not made twice.
            restart: bool ``[B]``, rows whose env reset at this step instead of
                stepping (a vector env's reset step): their action is ignored,
                their DFAs and counts restart (minterm ``next_minterm``, or the
                stored one) and they report nothing, as :meth:`reset` of them after the step
                would leave them.

        Returns:
            The :class:`StepResult` per row: ``violation`` and ``cost`` fresh
            arrays; ``penalty`` and ``terminate`` fresh too, or shared read-only
            zeros when no constraint has a penalty or a ``"full"`` reset.

        Raises:
            ConstraintError: If an action is not an integer in ``[0, A)``.
        """
        if not checked:
            actions = self.check_actions(actions)
        if rows is not None:
            rows = self._check_rows(rows)
        num_m = self._num_m
        jm = self._jm
        if minterm is not None:
            jm = jm - jm % num_m + self._check_minterm(minterm)
        if restart is not None:
            restart = self._check_rows(restart)
            jm = np.where(restart, self._restart_jm, jm)
            np.copyto(self._counts_t, 0, where=restart)
        index = jm * self.num_actions
        index += actions
        # take() rather than [index]: the same gather, without fancy indexing's cost per call
        cost = self._cost.take(index)
        violation = self._violation_rows.take(index, axis=0)
        penalty = self._step_penalty.take(index) if self._any_penalty else self._zeros
        terminate = self._terminates.take(index) if self._any_full else self._falses
        after = self._next_j.take(index)
        if next_minterm is not None:
            after += self._check_minterm(next_minterm)
        elif num_m > 1:
            after += self._jm % num_m
        if rows is None:
            self._jm = after  # a fresh gather, owned from here on
            if _count_nonzero(cost):
                self._counts_t += self._violation_t.take(index, axis=1)
        else:
            np.copyto(self._jm, after, where=rows)
            violation &= rows[:, None]
            cost *= rows
            if self._any_penalty:
                penalty *= rows
            if self._any_full:
                terminate &= rows
            if _count_nonzero(cost):
                self._counts_t += self._violation_t.take(index, axis=1) * rows
        return StepResult(violation, cost, penalty, terminate)


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {value.shape}"
    return f"{type(value).__name__} {value!r}"
