"""The constraint monitor: a TorchRL transform that runs a DFA over the actions taken.

This module holds the transform and its step and reset; the tables it indexes
are built in :mod:`~torchrl_fl.transforms.monitor_tables`, the combined mask in
:mod:`~torchrl_fl.transforms.combined_mask`, the specs in
:mod:`~torchrl_fl.transforms.monitor_specs`.

:class:`ConstraintMonitor` follows TorchRL's ``StepCounter``: the DFA state is
carried in a TensorDict key, declared in both the observation and the state
specs (so batched envs pass it to their workers), reset per env with
``torch.where``, and advanced in ``_step`` by indexing the constraint's tables.

Keys (defaults; ``name`` is the constraint's name; all in the reset output
and in ``next``, where reset writes ``False`` / ``0``):

- ``("constraints", name, "state")``: int64 ``[*B]``, the DFA state
  (observation and state spec);
- ``("constraints", name, "violation")``: bool ``[*B, 1]``, a violation at
  this step;
- ``("constraints", name, "episode_violations")``: int64 ``[*B, 1]``, the
  violations since the env reset (observation and state spec);
- ``"action_mask"`` (``mask_key``): bool ``[*B, A]``, the allowed next
  actions, combined over monitors (and the env's own mask at
  ``env_mask_key``, which is read and never written); never all False unless
  the env's own mask is;
- ``("constraints", "mask_fallback")``: bool ``[*B, 1]``, where the AND of
  the masks was empty and the joint rule chose the mask;
- ``("constraints", "mask_tally")``: float32 ``[*B, 2, A]``, per action the
  number of constraints it would violate at once (``inf`` where the env's
  mask forbids it) and their total severity, summed over monitors; written
  by a monitor declared with ``write_tally=True`` (the first of several
  monitors over one mask; :class:`~torchrl_fl.transforms.ConstraintSet` does
  it) and updated by every monitor that joins its mask;
- ``cost_key`` (off by default): float ``[*B, 1]``, the violation as a cost.

A state-conditioned constraint also reads the labels ``("labels", name)`` of
the propositions it uses (bool ``[*B, 1]``, written by a
:class:`~torchrl_fl.transforms.Labeler` before the monitor): those at the
root with the action for the step, those in ``next`` (or the reset output)
for the mask of the next action.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

from torchrl_fl._fast import get as _get
from torchrl_fl._fast import set_entries as _set_group
from torchrl_fl._fast import set_entry as _set
from torchrl_fl.automata import ActionPartition
from torchrl_fl.constraint import Constraint, ConstraintError
from torchrl_fl.transforms.actions import ActionFormat, BoxCellFormat, read_action_format
from torchrl_fl.transforms.combined_mask import CombinedMask
from torchrl_fl.transforms.labels import label_keys, read_minterm
from torchrl_fl.transforms.monitor_specs import (
    declare_outputs,
    joins_upstream_mask,
    state_specs,
    vectorized_gym,
)
from torchrl_fl.transforms.monitor_tables import MonitorTables

__all__ = ["ConstraintMonitor"]

logger = logging.getLogger(__name__)

#: The buffers holding what the monitor wrote last (see ``ConstraintMonitor._restart``).
_LAST_WRITTEN = ("_last_state", "_last_count", "_last_mask", "_last_tally", "_last_flag")


class ConstraintMonitor(Transform):
    """Track a constraint's DFA state, flag violations, shape rewards, mask actions.

    One monitor per constraint; several monitors compose: each one ANDs its
    mask into the combined mask of the monitors before it (in the same
    ``Compose``, in a nested ``TransformedEnv``, or inside the workers of a
    batched env), and, where that AND is empty, applies the joint rule of the
    Semantics page (fewest violating constraints, then least severe, among the
    actions the env's own mask allows) and sets the ``mask_fallback_key`` flag.
    The joint rule reads the tally of the monitors before it, which the first
    of them writes only when declared with ``write_tally=True``: build several
    monitors with :class:`~torchrl_fl.transforms.ConstraintSet`, which does it,
    or pass ``write_tally=True`` to the first one; a monitor that finds a
    mask upstream without its tally refuses when the specs are built.
    Reset modes follow the Semantics page: ``"full"`` ORs the violation into
    ``terminated`` and ``done`` (and ``end-of-life`` when present),
    ``"partial"`` writes the start state in ``next`` after a violating step,
    ``"none"`` keeps the accepting state. In every mode the DFA restarts when
    the env resets.

    The monitor only indexes tables built once from the constraint (one packed
    int64 row per ``(state, action)``), so a step costs a handful of tensor ops
    whatever the batch size. No table is of a floating dtype, so
    ``monitor.to(torch.float64)`` (or ``.half()``) leaves it intact; the
    penalty is added in the env's reward dtype.

    Placement: put the monitor before reward clipping (``SignTransform``,
    ``RewardClipping``) only if the penalty should be clipped too; the paper's
    -1000 survives only when the monitor comes after them. Put ``ActionMask()``
    last (outermost), so that ``env.rand_action`` (collectors' random frames)
    respects the mask. ``"full"`` mode ends episodes through ``done``, which a
    ``GymEnv(num_envs=...)`` vector env cannot honour (it resets itself): it is
    refused there; batch single envs with ``SerialEnv``/``ParallelEnv``.
    An env that provides its own mask keeps it: pass its key as
    ``env_mask_key`` and give the combined mask another ``mask_key`` (the
    monitor never writes into a key the env reads).

    Args:
        constraint: The constraint to monitor.
        action_key: Where the action is: one-hot or categorical, or, for a
            constraint whose alphabet is an
            :class:`~torchrl_fl.automata.ActionPartition`, a Box action
            ``[*B, D]`` whose letter is its cell (the mask, tally and lookahead
            are then over the cells).
        reward_key: The reward that receives the penalty on a violation.
        mask_key: Where to write the combined mask of allowed next actions;
            ``None`` disables the mask (and the tally and flag). A mask there
            from a monitor upstream is combined with this one; the env itself
            must not declare this key (see ``env_mask_key``).
        env_mask_key: The env's own mask of allowed actions, if any: read, never
            written, and ANDed into the combined mask as a hard constraint.
        mask_fallback_key: The flag bool ``[*B, 1]``: ``True`` where the AND of
            the masks was empty and the joint rule chose the mask.
        tally_key: The per-action tally float32 ``[*B, 2, A]`` carried from
            monitor to monitor: row 0 counts the constraints each action would
            violate at once (``inf`` where the env's mask forbids it), row 1 sums
            their severities. The joint rule reads it. A monitor that joins
            the mask of monitors before it updates it; the first one writes it
            with ``write_tally=True``.
        cost_key: If given, also write each violation there as a float cost
            ``[*B, 1]``.
        count_key: The per-episode violation count: ``True`` for
            ``("constraints", name, "episode_violations")``, a key, or
            ``None``/``False`` to disable it.
        state_key: The DFA state's key; defaults to the constraint's
            ``state_key``, ``("constraints", name, "state")``.
        violation_key: The violation flag's key; defaults to the
            constraint's ``violation_key``.
        lookahead: Mask actions into dead ends too (the constraint's lookahead
            table) rather than only actions that violate at once. The
            combined mask of several monitors ANDs their own tables, which does
            not see the dead ends of their product; the
            :class:`~torchrl_fl.ConstraintEnforcer` and
            :class:`~torchrl_fl.modules.ConstraintMask` solve the product.
        end_of_life_key: In ``"full"`` mode, the end-of-life key to OR the
            violation into when the step carries it.
        wrap_negative_actions: Read a categorical action ``i`` in ``[-A, 0)``
            as ``i + A``, for envs that accept negative actions and wrap them
            that way (MinAtar and ALE index their action sets with it). By
            default any action outside ``[0, A)`` is an error.
        write_tally: Write the tally, so that monitors after this one (in the
            same ``Compose``, around this env, or around a batched env whose
            workers hold this monitor) can join its mask; they refuse a mask
            without its tally, with a message that says so. A monitor that
            joins a mask upstream updates the tally it found in any case.
        labels_key: For a state-conditioned constraint, the prefix of the label
            entries ``(labels_key, name)`` (bool ``[*B, 1]``, written by a
            :class:`~torchrl_fl.transforms.Labeler` before the monitor). The
            step reads the labels at the root (the state the action was chosen
            in); the mask written in ``next`` (and at reset) uses the labels
            found there.

    Raises:
        ConstraintError: If ``constraint`` is not a :class:`Constraint` or two
            keys collide; when the specs are built, if the env's action space
            does not fit it, the env declares ``mask_key`` itself, or a mask
            upstream comes without its tally (and, over a partition, if the
            action spec is not a float Box the partition fits: a threshold not
            strictly inside the bounds, a read dimension beyond ``D``); at a
            step, if an action is not one of the env's actions (a Box action
            with a NaN or infinite value).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_fl import Constraint
        >>> c = Constraint.from_regex("no-lll", ".* l{3}", ["l", "r"], penalty=-1.0)
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), ConstraintMonitor(c))
        >>> td = env.reset()
        >>> td["constraints", "no-lll", "state"], td["action_mask"]
        (tensor(0), tensor([True, True]))
        >>> left = torch.tensor([1, 0])
        >>> for _ in range(3):
        ...     td = env.step(td.set("action", left))
        ...     print(td["next", "constraints", "no-lll", "state"].item(),
        ...           td["next", "constraints", "no-lll", "violation"].item())
        ...     td = env.step_mdp(td)
        1 False
        2 False
        0 True
    """

    invertible = False


    invertible = False

    def __init__(
        self,
        constraint: Constraint,
        *,
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        mask_key: NestedKey | None = "action_mask",
        env_mask_key: NestedKey | None = None,
        mask_fallback_key: NestedKey = ("constraints", "mask_fallback"),
        tally_key: NestedKey = ("constraints", "mask_tally"),
        cost_key: NestedKey | None = None,
        count_key: NestedKey | bool | None = True,
        state_key: NestedKey | None = None,
        violation_key: NestedKey | None = None,
        lookahead: bool = True,
        end_of_life_key: NestedKey = "end-of-life",
        wrap_negative_actions: bool = False,
        write_tally: bool = False,
        labels_key: NestedKey = "labels",
    ) -> None:
        if not isinstance(constraint, Constraint):
            raise ConstraintError(
                f"ConstraintMonitor expects a Constraint, got {type(constraint).__name__}."
            )
        self.constraint = constraint
        written = self._read_keys(
            action_key=action_key, reward_key=reward_key, mask_key=mask_key,
            env_mask_key=env_mask_key, mask_fallback_key=mask_fallback_key, tally_key=tally_key,
            cost_key=cost_key, count_key=count_key, state_key=state_key,
            violation_key=violation_key, end_of_life_key=end_of_life_key)
        self.lookahead = bool(lookahead)
        self.wrap_negative_actions = bool(wrap_negative_actions)
        self.write_tally = bool(write_tally)
        in_keys = [self.action_key] + ([] if self.env_mask_key is None else [self.env_mask_key])
        self._label_keys = label_keys(constraint.used_propositions, labels_key)
        in_keys += self._label_keys
        super().__init__(in_keys=in_keys, out_keys=[
            k for k in written if self.write_tally or k != self.tally_key])
        self._tables = MonitorTables(constraint, self.lookahead)
        self._plan_writes()
        self._mask = None if self.mask_key is None else CombinedMask(
            self.owner, self._mask_t, self._tally_t, self._flag_t, self._env_mask_t)
        if self._mask is not None:
            self._mask.configure(joins_upstream=False, writes_tally=self.write_tally)
        self._format: ActionFormat | BoxCellFormat | None = None
        self._stop_keys: tuple[NestedKey, ...] = ()
        self._reward_has_dim = True
        self._pack_rows()
        for name in _LAST_WRITTEN:  # nothing written yet: empty
            self.register_buffer(name, torch.zeros(0), persistent=False)

    def _read_keys(self, **keys: Any) -> list[tuple]:
        """Check and set the key attributes; returns the keys the monitor writes."""
        name = self.constraint.name
        if keys["count_key"] is True:
            keys["count_key"] = self.constraint.count_key
        elif keys["count_key"] is False:
            keys["count_key"] = None
        for arg in ("state_key", "violation_key"):
            if keys[arg] is None:
                keys[arg] = getattr(self.constraint, arg)
        for arg, key in keys.items():
            if key is not None and not isinstance(key, (str, tuple)):
                raise ConstraintError(f"{arg} must be a nested key or None, got {key!r}.")
            setattr(self, arg, None if key is None else unravel_key(key))
        for arg in ("mask_fallback_key", "tally_key"):
            if getattr(self, arg) is None:
                raise ConstraintError(f"{arg} must be a nested key, got None.")
        if self.env_mask_key is not None and self.env_mask_key == self.mask_key:
            raise ConstraintError(
                f"ConstraintMonitor({name!r}): mask_key and env_mask_key are both "
                f"{self.mask_key!r}; the combined mask needs a key of its own, e.g. "
                f"env_mask_key={self.env_mask_key!r}, mask_key=('constraints', 'action_mask')."
            )
        written = [self.state_key, self.violation_key, self.count_key, self.cost_key]
        if self.mask_key is not None:
            written += [self.mask_key, self.tally_key, self.mask_fallback_key]
        written = [k for k in written if k is not None]
        if len(set(written)) != len(written) or (
            self.env_mask_key is not None and self.env_mask_key in written
        ):
            raise ConstraintError(
                f"ConstraintMonitor({name!r}): the keys it writes must be distinct "
                f"(and differ from env_mask_key={self.env_mask_key!r}); got {written}."
            )
        return written

    @property
    def owner(self) -> str:
        """How messages name this monitor: ``ConstraintMonitor('name')``."""
        return f"ConstraintMonitor({self.constraint.name!r})"

    # --------------------------------------------------------------- tables
    def _pack_rows(self) -> None:
        """Pack the table rows with the fields a step and a reset read.

        No mask: no mask field. Standalone (no monitor upstream, no env mask):
        the monitor's own mask and flag, written as they are, and its tally only
        if it writes it. Otherwise the rule's raw row, to AND with the others,
        the flag and the tally.
        """
        fields = None
        if self._mask is not None:
            fields = ["mask" if self._mask.standalone else "raw", "fallback"]
            if self._mask.reads_tally:
                fields.append("tally")
        tables = self._tables
        tables.pack(fields, with_penalty=tables.has_penalty,
                    squeeze_penalty=not self._reward_has_dim)
        # A standalone mask of an action-only constraint is, where the env resets, the
        # start state's row: kept once, so that a reset gathers nothing.
        self._start_fields = None
        if self._mask is not None and self._mask.standalone and not self._label_keys:
            got = tables.reset_rows.gather(tables.start.view(1))
            self._start_fields = tuple(
                field[0] for field in tables.reset_rows.unpack(got, tables.reset_reader))

    def _apply(self, fn: Any, recurse: bool = True) -> ConstraintMonitor:
        # The tables and the last-written buffers keep their dtypes: a dtype cast
        # (``.to(torch.float64)``, ``.half()``, even ``.type(...)``) must not touch
        # them. Only the device a probe tensor goes to is followed.
        last = {name: self._buffers.pop(name) for name in _LAST_WRITTEN}
        try:
            out = super()._apply(fn, recurse)
        finally:
            self._buffers.update(last)
        device = fn(torch.empty(0, device=self._tables.device)).device
        if device != self._tables.device:
            self._move_to(device)
        self._format = None  # re-read the (possibly moved) parent on next use
        return out

    def _move_to(self, device: torch.device) -> None:
        """Move the tables and the last-written buffers to ``device``."""
        self._tables.to(device)
        self._pack_rows()
        for name in _LAST_WRITTEN:
            value = self._buffers[name]
            if value is not None:
                self._buffers[name] = value.to(device)

    def set_container(self, container: Any) -> None:  # noqa: D102
        super().set_container(container)
        self._format = None  # a new parent: read its specs again

    def _plan_writes(self) -> None:
        """Key tuples, and which entries share the state's parent (written in one go)."""
        self._action_t = _as_tuple(self.action_key)
        self._reward_t = _as_tuple(self.reward_key)
        self._mask_t = None if self.mask_key is None else _as_tuple(self.mask_key)
        self._env_mask_t = None if self.env_mask_key is None else _as_tuple(self.env_mask_key)
        self._tally_t = _as_tuple(self.tally_key)
        self._flag_t = _as_tuple(self.mask_fallback_key)
        self._entry_keys: dict[str, tuple[str, ...]] = {
            slot: _as_tuple(key)
            for slot, key in (
                ("state", self.state_key), ("violation", self.violation_key),
                ("count", self.count_key), ("cost", self.cost_key),
            )
            if key is not None
        }
        self._prefix = self._entry_keys["state"][:-1]
        self._leaves = {
            slot: key[-1] if key[:-1] == self._prefix else None
            for slot, key in self._entry_keys.items()
        }

    def _write_entries(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase,
                       state: torch.Tensor, violation: torch.Tensor) -> dict[str, torch.Tensor]:
        """Write a step's state and violation, and the count and cost where declared.

        Returns:
            The entries written, by name (``"state"``, ``"violation"``, ``"count"``, ``"cost"``).
        """
        values = {"state": state, "violation": violation}
        if "count" in self._entry_keys:
            count = _get(tensordict, self._entry_keys["count"])
            values["count"] = violation.long() if count is None else count + violation
        if "cost" in self._entry_keys:
            values["cost"] = violation.float()
        self._write(next_tensordict, values)
        return values

    def _write(self, td: TensorDictBase, values: dict[str, torch.Tensor]) -> None:
        group = {}
        for slot, value in values.items():
            leaf = self._leaves[slot]
            if leaf is None:
                _set(td, self._entry_keys[slot], value)
            else:
                group[leaf] = value
        if group:
            _set_group(td, self._prefix, group)

    def _remember(self, state: torch.Tensor, count: torch.Tensor | None,
                  combined: tuple | None) -> None:
        """Keep what was written last in the buffers, for the rows a partial reset keeps."""
        buffers = self._buffers
        buffers["_last_state"] = state
        buffers["_last_count"] = count
        if combined is not None:
            buffers["_last_mask"], buffers["_last_tally"], buffers["_last_flag"] = combined

    def _last_written(self, batch: torch.Size) -> tuple | None:
        """``(state, count, combined)`` written last, if for a batch of this shape."""
        buffers = self._buffers
        state = buffers["_last_state"]
        if state is None or state.shape != batch:
            return None
        mask = buffers["_last_mask"]
        combined = None if mask is None or mask.shape[:-1] != batch else (
            mask, buffers["_last_tally"], buffers["_last_flag"])
        return state, buffers["_last_count"], combined

    # ------------------------------------------------------ parent-dependent
    def _configure(self, env: Any) -> None:
        """Read the parent's action and done specs once (never on the hot path)."""
        who = self.owner
        alphabet = self.constraint.alphabet
        self._format = read_action_format(
            env, self.action_key, self.constraint.num_actions, who, self.wrap_negative_actions,
            partition=alphabet if isinstance(alphabet, ActionPartition) else None)
        reward_spec = env.full_reward_spec.get(self.reward_key, None)
        if self._tables.has_penalty and reward_spec is None:
            raise ConstraintError(
                f"{who}: the penalty needs a reward at {self.reward_key!r}, which the env does "
                f"not declare; expected one of {list(env.full_reward_spec.keys(True, True))}."
            )
        self._reward_has_dim = reward_spec is None or len(reward_spec.shape) > len(env.batch_size)
        self._pack_rows()
        if self.constraint.reset == "full" and vectorized_gym(env):
            raise ConstraintError(
                f"{who}: reset='full' cannot end single episodes of a GymEnv(num_envs=...), "
                "whose vector env resets itself; use a SerialEnv/ParallelEnv of single "
                "GymEnvs, or reset='partial'."
            )
        if self.env_mask_key is not None and vectorized_gym(env):
            raise ConstraintError(
                f"{who}: env_mask_key={self.env_mask_key!r} cannot be read for the rows a "
                "GymEnv(num_envs=...) resets itself (its reset observation never reaches the "
                "transforms); use a SerialEnv/ParallelEnv of single GymEnvs."
            )
        if self.constraint.reset == "full":
            self._stop_keys = tuple(k for k in env.done_keys if k in ("done", "terminated"))
        device = env.device
        if device is not None and self._tables.device != torch.device(device):
            self._move_to(torch.device(device))

    def _ensure_configured(self) -> None:
        """Build the env's specs (which configures and validates) if not done yet."""
        if self._format is None:
            container = self.container
            if container is None:
                raise ConstraintError(
                    f"{self.owner} has no parent env; use it inside a TransformedEnv."
                )
            container.output_spec  # noqa: B018  (computing the specs calls _configure)
            if self._format is None:
                self._configure(self.parent)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Declare the state, violation, count, cost, mask, tally and flag entries."""
        self._configure(self.parent)
        missing = [k for k in self._label_keys if observation_spec.get(k, None) is None]
        if missing:
            raise ConstraintError(
                f"{self.owner}: the constraint reads the labels {missing}, which the env does "
                "not declare; expected a Labeler of these propositions before the monitor, e.g. "
                "TransformedEnv(env, Compose(Labeler(propositions, fn), ConstraintMonitor(c)))."
            )
        if self._mask is not None:
            joins = joins_upstream_mask(self, observation_spec)
            # a monitor joining a mask updates the tally it found there
            self._mask.configure(joins_upstream=joins, writes_tally=self.write_tally or joins)
            self._pack_rows()
        declare_outputs(self, observation_spec,
                        writes_tally=self._mask is not None and self._mask.writes_tally)
        batch, device = observation_spec.shape, observation_spec.device
        for key, spec in state_specs(self, batch, device).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Declare the state and the count in the state spec, like ``StepCounter``."""
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        for key, spec in state_specs(self, input_spec.shape, input_spec.device).items():
            input_spec[("full_state_spec", *_as_tuple(key))] = spec
        return input_spec

    # ---------------------------------------------------------------- reset
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._restart(tensordict, tensordict_reset)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._restart(tensordict, tensordict_reset)

    _DTYPES = {"violation": torch.bool, "count": torch.int64, "cost": torch.float32}

    def _restart(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        """Start state where the env resets; elsewhere what was carried on (partial resets).

        The rows that do not reset keep their state, count and combined mask,
        tally and flag. The state and count are read from ``tensordict``, or,
        when TorchRL stripped them from it (``maybe_reset``/``step_and_maybe_reset``
        reset with only the ``_reset`` entries), taken from the buffers holding
        what this monitor wrote last; so are the combined mask, tally and flag
        (never part of the reset input). A batched env's reset output is not read
        for those rows (it may hold what its workers wrote at their last reset).
        So the reset output, and transforms after the monitor such as
        ``ActionMask``, see every row's true state and mask.
        """
        self._ensure_configured()
        batch = tensordict_reset.batch_size
        reset = _get(tensordict, ("_reset",))
        if reset is not None and bool(reset.all()):
            reset = None
        values, reset, last = self._restart_entries(tensordict, tensordict_reset, reset, batch)
        state = values["state"]
        combined = None
        previous = None if reset is None or last is None else last[2]
        if self._start_fields is not None and (previous is not None or reset is None):
            combined = self._mask.write(tensordict_reset,
                                        self._start_mask(batch, reset, previous))
        elif self._mask is not None:
            tables = self._tables
            if self._label_keys:
                own = self._mask_fields(tensordict_reset, state, "reset output")
            else:
                own = tables.reset_rows.unpack(tables.reset_rows.gather(state),
                                               tables.reset_reader)
            combined = self._mask.write(tensordict_reset, own)
            if previous is not None:
                # the input never holds the mask (not a state entry): the last written one
                combined = self._mask.keep_rows(tensordict_reset, reset, combined, previous)
        self._remember(state, values.get("count"), combined)
        return tensordict_reset

    def _restart_entries(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase,
                         reset: torch.Tensor | None, batch: torch.Size) -> tuple:
        """Write the state, violation, count and cost after a reset (``reset``: its rows).

        Returns:
            ``(values, rows, last)``: the entries written, by name; the restarting
            rows in the state's shape (``None`` when every row restarts: no
            ``reset``, or no state to keep); what the monitor wrote last (``None``
            before its first write).
        """
        last = self._last_written(batch)
        old: dict[str, torch.Tensor | None] = {}
        state = None
        if reset is not None:
            state = _get(tensordict, self._entry_keys["state"])
            if state is not None:
                old = {slot: _get(tensordict, self._entry_keys[slot])
                       for slot in self._DTYPES if slot in self._entry_keys}
            elif last is not None:
                state, old["count"] = last[0], last[1]
        rows = None if state is None else reset.reshape(state.shape)
        values = self._restarted_values(state, rows, old, batch)
        self._write(tensordict_reset, values)
        return values, rows, last

    def _start_mask(self, batch: torch.Size, reset: torch.Tensor | None,
                    previous: tuple | None) -> tuple:
        """The standalone ``(mask, fallback, tally)`` after a reset, without a gather.

        The start state's fields where the env resets (every row when ``reset`` is
        None), elsewhere the ``(mask, tally, flag)`` written last (``previous``).
        """
        start = self._start_fields
        if reset is None:
            return tuple(f.expand(*batch, *f.shape).clone() for f in start)
        rows = reset.unsqueeze(-1)
        mask = torch.where(rows, start[0], previous[0])
        flag = torch.where(rows, start[1], previous[2])
        if len(start) == 2:
            return mask, flag
        return mask, flag, torch.where(rows.unsqueeze(-1), start[2], previous[1])

    def _restarted_values(self, state: torch.Tensor | None, reset: torch.Tensor | None,
                          old: dict, batch: torch.Size) -> dict[str, torch.Tensor]:
        """The violation, count, cost and state after a reset (every row when ``state`` is None).

        ``reset`` is shaped like ``state``; ``old`` holds the violation, count
        and cost of the rows that do not reset, where known.
        """
        values: dict[str, torch.Tensor] = {}
        if state is None:
            state = self._tables.start.expand(batch).clone()
            for slot, dtype in self._DTYPES.items():
                if slot in self._entry_keys:
                    values[slot] = torch.zeros((*batch, 1), dtype=dtype, device=state.device)
        else:
            state = torch.where(reset, self._tables.start, state)
            flag = reset.unsqueeze(-1)
            for slot, dtype in self._DTYPES.items():
                if slot in self._entry_keys:
                    prev = old.get(slot)
                    values[slot] = (
                        torch.zeros(flag.shape, dtype=dtype, device=flag.device)
                        if prev is None
                        else prev.masked_fill(flag, 0)
                    )
        values["state"] = state
        return values

    # ----------------------------------------------------------------- step
    def _letter_rows(self, tensordict: TensorDictBase, state: torch.Tensor,
                     next_tensordict: TensorDictBase | None = None) -> torch.Tensor:
        """The step table's rows ``[*B]`` for this step's input letter and ``state``.

        The letter is the action index, or, over an
        :class:`~torchrl_fl.automata.ActionPartition`, the Box action's cell (the
        alphabet is folded into the tables), with the labels' minterm for a
        state-conditioned constraint.
        """
        action = _get(tensordict, self._action_t)
        if action is None:
            raise ConstraintError(
                f"{self.owner}: the action key "
                f"{self.action_key!r} is missing from the step's input tensordict."
            )
        if self._label_keys:
            tables = self._tables
            m, q = tables.num_labels, tables.num_states
            label = self._minterm(tensordict, state, "step's input")
            if tables.folded:
                following = self._minterm(next_tensordict, state, "step's output ('next')")
                label = torch.add(following, label, alpha=m)
                return self._format.rows(action, torch.add(state, label, alpha=q), m * m * q)
            return self._format.rows(action, torch.add(state, label, alpha=q), m * q)
        return self._format.rows(action, state, self._tables.num_states)

    def _minterm(self, tensordict: TensorDictBase, state: torch.Tensor, where: str) -> torch.Tensor:
        """The minterm index ``[*B]`` of the labels in ``tensordict`` (negative if ruled out)."""
        return read_minterm(tensordict, self._label_keys, self._tables.label_lut, state.shape,
                            self.owner, where)

    def _out_of_range(self, tensordict: TensorDictBase, state: torch.Tensor,
                      next_tensordict: TensorDictBase | None = None) -> ConstraintError:
        error = self._format.explain(_get(tensordict, self._action_t))
        if error is not None:
            return error
        if self._label_keys:
            error = self._impossible_labels(tensordict, state, "step's input")
            if error is None and self._tables.folded:
                error = self._impossible_labels(next_tensordict, state, "step's output ('next')")
            if error is not None:
                return error
        num_states = self._tables.num_states
        bad = (state < 0) | (state >= num_states)
        where = tuple(int(i) for i in bad.nonzero()[0]) if bad.dim() and bad.any() else ()
        return ConstraintError(
            f"{self.owner}: invalid DFA state {state[where].item()} in env {where} at "
            f"{self.state_key!r}; expected a state in [0, {num_states})."
        )

    def _impossible_labels(
        self, tensordict: TensorDictBase, state: torch.Tensor, where: str
    ) -> ConstraintError | None:
        minterm = self._minterm(tensordict, state, where)
        bad = minterm < 0
        if not bool(bad.any()):
            return None
        row = tuple(int(i) for i in bad.nonzero()[0]) if bad.dim() else ()
        got = {k[-1]: bool(_get(tensordict, k).reshape(state.shape)[row]) for k in self._label_keys}
        return ConstraintError(
            f"{self.owner}: the labels {got} in env {row} of the {where} are ruled out by the "
            f"declarations {self.constraint.propositions!r}; expected one of the minterms "
            f"{list(self.constraint.minterms)} of {list(self.constraint.used_propositions)}."
        )

    def _mask_fields(self, out: TensorDictBase, state: torch.Tensor, where: str) -> tuple:
        """The mask fields for ``state`` under the labels in ``out`` (state-conditioned)."""
        rows = self._tables.reset_rows
        index = torch.add(self._minterm(out, state, where), state,
                          alpha=self._tables.num_labels)
        try:
            got = rows.gather(index)
        except IndexError:
            raise self._impossible_labels(out, state, where) from None
        return rows.unpack(got, self._tables.reset_reader)

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        if self._format is None:
            self._ensure_configured()
        state = _get(tensordict, self._entry_keys["state"])
        if state is None:
            raise ConstraintError(
                f"{self.owner}: {self.state_key!r} is missing from the step's input; step "
                "from the output of env.reset() (or of step_mdp on the previous step)."
            )
        tables = self._tables
        rows = tables.step_rows
        idx = self._letter_rows(tensordict, state, next_tensordict)
        try:
            got = rows.gather(idx)
        except IndexError:
            raise self._out_of_range(tensordict, state, next_tensordict) from None
        fields = rows.unpack(got, tables.step_reader)
        state, violation = fields[0], fields[1]
        values = self._write_entries(tensordict, next_tensordict, state, violation)
        if tables.has_penalty:
            reward = _get(next_tensordict, self._reward_t)
            penalty = fields[-1]
            if penalty.dtype != reward.dtype:
                penalty = penalty.to(reward.dtype)
            _set(next_tensordict, self._reward_t, reward + penalty)
        if self._stop_keys:
            for key in self._stop_keys:
                next_tensordict.set(key, next_tensordict.get(key) | violation)
            eol = next_tensordict.get(self.end_of_life_key, None)
            if eol is not None:
                next_tensordict.set(self.end_of_life_key, eol | violation)
        combined = None
        if self._mask is not None:
            if tables.step_has_mask:
                own = fields[2:5 if self._mask.reads_tally else 4]
            else:
                own = self._mask_fields(next_tensordict, state, "step's output ('next')")
            combined = self._mask.write(next_tensordict, own)
        self._remember(state, values.get("count"), combined)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Not supported: the monitor is stateful and runs inside an env."""
        raise ConstraintError(
            f"{self.owner} only runs inside an env (its step and reset); it cannot be "
            "applied to stored data."
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(constraint={self.constraint.name!r}, "
            f"reset={self.constraint.reset!r}, mask_key={self.mask_key!r})"
        )


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
