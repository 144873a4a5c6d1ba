"""The constraint monitor: a TorchRL transform that runs a DFA over the actions taken.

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
  only where the joint rule of a monitor after this one needs it (every
  monitor after the first, the first when a monitor after it in this process
  asks for it, or with ``write_tally=True``);
- ``cost_key`` (off by default): float ``[*B, 1]``, the violation as a cost.

A state-conditioned constraint also reads the labels ``("labels", name)`` of
the propositions it uses (bool ``[*B, 1]``, written by a
:class:`~torchrl_fl.transforms.Labeler` before the monitor): those at the
root with the action for the step, those in ``next`` (or the reset output)
for the mask of the next action.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Compose, Transform, TransformedEnv, VecGymEnvTransform

from torchrl_fl._fast import get as _get
from torchrl_fl._fast import set_entries as _set_group
from torchrl_fl._fast import set_entry as _set
from torchrl_fl.constraint import Constraint, ConstraintError
from torchrl_fl.transforms._rows import PackedRows
from torchrl_fl.transforms.actions import ActionFormat, read_action_format
from torchrl_fl.transforms.labels import label_keys, minterm_table, read_minterm

#: A state-conditioned step row holds the mask of the labels in ``next`` too
#: (one gather a step) while the step table has at most this many rows.
_MAX_FOLDED_ROWS = 2**15

__all__ = ["ConstraintMonitor"]

logger = logging.getLogger(__name__)


class ConstraintMonitor(Transform):
    """Track a constraint's DFA state, flag violations, shape rewards, mask actions.

    One monitor per constraint; several monitors compose: each one ANDs its
    mask into the combined mask of the monitors before it (in the same
    ``Compose``, in a nested ``TransformedEnv``, or inside the workers of a
    batched env), and, where that AND is empty, applies the joint rule of the
    Semantics page (fewest violating constraints, then least severe, among the
    actions the env's own mask allows) and sets the ``mask_fallback_key`` flag.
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
        action_key: Where the action is (one-hot or categorical).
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
            their severities. The joint rule reads it. A monitor that chains on
            the mask of monitors before it writes it; the first one writes it
            only if a monitor after it in the same process asks for it (which
            happens when the specs are built) or with ``write_tally``.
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
        write_tally: Write the tally even when no monitor in this process
            follows: needed by the one monitor inside a batched env's workers
            when another monitor outside chains on its mask (that one refuses a
            mask without its tally, with a message that says so).
        labels_key: For a state-conditioned constraint, the prefix of the label
            entries ``(labels_key, name)`` (bool ``[*B, 1]``, written by a
            :class:`~torchrl_fl.transforms.Labeler` before the monitor). The
            step reads the labels at the root (the state the action was chosen
            in); the mask written in ``next`` (and at reset) uses the labels
            found there.

    Raises:
        ConstraintError: If ``constraint`` is not a :class:`Constraint` or two
            keys collide; when the specs are built, if the env's action space
            does not fit it, or the env declares ``mask_key`` itself; at a step,
            if an action is not one of the env's actions.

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
        if count_key is True:
            count_key = constraint.count_key
        elif count_key is False:
            count_key = None
        keys = {
            "action_key": action_key, "reward_key": reward_key, "mask_key": mask_key,
            "env_mask_key": env_mask_key, "mask_fallback_key": mask_fallback_key,
            "tally_key": tally_key, "cost_key": cost_key, "count_key": count_key,
            "state_key": constraint.state_key if state_key is None else state_key,
            "violation_key": constraint.violation_key if violation_key is None else violation_key,
            "end_of_life_key": end_of_life_key,
        }
        for arg, key in keys.items():
            if key is not None and not isinstance(key, (str, tuple)):
                raise ConstraintError(f"{arg} must be a nested key or None, got {key!r}.")
            setattr(self, arg, None if key is None else unravel_key(key))
        for arg in ("mask_fallback_key", "tally_key"):
            if getattr(self, arg) is None:
                raise ConstraintError(f"{arg} must be a nested key, got None.")
        if self.env_mask_key is not None and self.env_mask_key == self.mask_key:
            raise ConstraintError(
                f"ConstraintMonitor({constraint.name!r}): mask_key and env_mask_key are both "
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
                f"ConstraintMonitor({constraint.name!r}): the keys it writes must be distinct "
                f"(and differ from env_mask_key={self.env_mask_key!r}); got {written}."
            )
        self.constraint = constraint
        self.lookahead = bool(lookahead)
        self.wrap_negative_actions = bool(wrap_negative_actions)
        in_keys = [self.action_key] + ([] if self.env_mask_key is None else [self.env_mask_key])
        self._label_keys = label_keys(constraint.used_propositions, labels_key)
        in_keys += self._label_keys
        super().__init__(in_keys=in_keys, out_keys=written)
        self._written = written
        self._write_tally = bool(write_tally)
        self._tally_wanted = self._write_tally  # or asked for downstream, or carried on
        self._set_tally_wanted(self._write_tally)
        self._build_tables()
        self._plan_writes()
        self._format: ActionFormat | None = None
        self._stop_keys: tuple[NestedKey, ...] = ()
        self._chained = False
        self._alone = True
        self.__dict__["_kept"] = None

    # --------------------------------------------------------------- tables
    def _build_tables(self) -> None:
        """One packed row per ``(state, action)`` for the step, one per state for resets.

        Step row ``a * Q + q`` (action-major, so that an invalid action falls
        outside the table) holds the state to store after the step (the start
        state after a violation in ``"partial"`` mode), the violation flag, the
        penalty, and, for that stored state, the allowed actions and the tally
        (the number of constraints, here 0 or 1, and the severity each next
        action would violate with): the rule's raw row, whether it is empty, and
        the mask of this constraint alone (the joint rule where the raw row is
        empty). Reset row ``q`` holds the mask fields for state ``q``. See
        :class:`PackedRows`.
        """
        c = self.constraint
        q, a = c.num_states, c.num_actions
        m = c.num_labels
        # folded: step row ((a * M + m) * M + m') * Q + q, with the mask for the labels m'
        # of next; else step row (a * M + m) * Q + q and the mask rows q * M + m' apart
        self._folded = c.is_state_conditioned and a * m * m * q <= _MAX_FOLDED_ROWS
        if c.is_state_conditioned:
            nxt = c.transition_table.permute(2, 1, 0)  # [A, M, Q]
            viol = c.violation_table.permute(2, 1, 0)
            if self._folded:
                nxt = nxt.unsqueeze(2).expand(a, m, m, q)
                viol = viol.unsqueeze(2).expand(a, m, m, q)
            nxt, viol = nxt.reshape(-1), viol.reshape(-1)
            raw = c.allowed_table(self.lookahead, fallback=False).reshape(q * m, a)
            tally = torch.stack([c.violation_table.float(), c.severity_table], 2).reshape(
                q * m, 2, a
            )
        else:
            nxt = c.transition_table.t().reshape(-1)
            viol = c.violation_table.t().reshape(-1)
            raw = c.allowed_table(self.lookahead, fallback=False)  # [Q, A], rows may be empty
            tally = torch.stack([c.violation_table.float(), c.severity_table], 1)  # [Q, 2, A]
        stored = torch.where(viol, c.start, nxt) if c.reset == "partial" else nxt
        empty = ~raw.any(-1, keepdim=True)  # [Q, 1]: the rule's row is empty
        mask = torch.where(empty, _joint_rule(tally), raw)  # this constraint alone
        penalty = c.penalty_table.index_select(0, nxt).unsqueeze(-1)
        # the fields on the CPU; _plan_reads packs the ones a step and a reset read
        self._step_fields = {"state": stored, "violation": viol.unsqueeze(-1), "penalty": penalty}
        if not c.is_state_conditioned or self._folded:  # the mask rows, in the step row
            rows = stored
            if self._folded:  # mask row stored * M + m' (m' cycles fastest but for q)
                labels_next = torch.arange(m).reshape(1, 1, m, 1).expand(a, m, m, q)
                rows = stored * m + labels_next.reshape(-1)
            self._step_fields.update({
                "mask": mask.index_select(0, rows), "raw": raw.index_select(0, rows),
                "fallback": empty.index_select(0, rows), "tally": tally.index_select(0, rows),
            })
        self._num_labels = m
        # labels code -> minterm index; None where every code is a minterm (the identity)
        k = len(c.used_propositions)
        self._label_lut = None if len(c.minterms) == 2**k else minterm_table(c.minterms)
        self._reset_fields = {"mask": mask, "raw": raw, "fallback": empty, "tally": tally}
        self._start = torch.tensor(c.start, dtype=torch.int64)
        self._has_penalty = bool(penalty.any())
        self._num_letters = a
        self._num_states = q
        self._reward_has_dim = True
        self._alone = True
        self._plan_reads()

    @property
    def _needs_tally(self) -> bool:
        """Whether the rows hold the tally (to write it, or for the joint rule over masks)."""
        return self.mask_key is not None and (self._tally_wanted or not self._alone)

    def _plan_reads(self) -> None:
        """Which fields a step and a reset read, packed into the rows they gather.

        No mask: no mask, tally or flag. Alone (no monitor upstream, no env mask):
        the monitor's own mask and flag, written as they are, and its tally only if
        it writes it. Otherwise the rule's raw row, to AND with the others, the
        flag and the tally. The rows hold those fields only, so that a gather
        fetches no more bytes than the step uses.
        """
        fields = ["state", "violation"]
        own = ["mask" if self._alone else "raw", "fallback"]
        if self._needs_tally:
            own.append("tally")
        if self.mask_key is not None and (not self._label_keys or self._folded):
            fields += own
        if self._has_penalty:
            fields.append("penalty")
        squeeze = () if self._reward_has_dim else ("penalty",)
        device = self._start.device
        self._step_rows = PackedRows(**{f: self._step_fields[f] for f in fields}).to(device)
        self._reset_rows = PackedRows(**{f: self._reset_fields[f] for f in own}).to(device)
        self._step_reader = self._step_rows.reader(*fields, squeeze=squeeze)
        self._reset_reader = self._reset_rows.reader(*own)

    def _tables_to(self, device: Any) -> None:
        self._start = self._start.to(device)
        if self._label_lut is not None:
            self._label_lut = self._label_lut.to(device)
        self._plan_reads()
        kept = self.__dict__.get("_kept")
        if kept is not None:
            self.__dict__["_kept"] = _tree_to(kept, device)

    def _apply(self, fn: Any, recurse: bool = True) -> ConstraintMonitor:
        # The tables are plain int64/bool attributes, not buffers: a dtype cast
        # (``.to(torch.float64)``, ``.half()``, even ``.type(...)``) must not touch
        # them. Only the device a probe tensor goes to is followed.
        out = super()._apply(fn, recurse)
        device = fn(torch.empty(0, device=self._start.device)).device
        if device != self._start.device:
            self._tables_to(device)
        self._format = None  # re-read the (possibly moved) parent on next use
        return out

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

    # ------------------------------------------------------ parent-dependent
    @property
    def _who(self) -> str:
        return f"ConstraintMonitor({self.constraint.name!r})"

    def _configure(self, env: Any) -> None:
        """Read the parent's action and done specs once (never on the hot path)."""
        who = self._who
        self._format = read_action_format(env, self.action_key, self.constraint.num_actions, who,
                                          self.wrap_negative_actions)
        reward_spec = env.full_reward_spec.get(self.reward_key, None)
        if self._has_penalty and reward_spec is None:
            raise ConstraintError(
                f"{who}: the penalty needs a reward at {self.reward_key!r}, which the env does "
                f"not declare; expected one of {list(env.full_reward_spec.keys(True, True))}."
            )
        self._reward_has_dim = reward_spec is None or len(reward_spec.shape) > len(env.batch_size)
        self._plan_reads()
        if self.constraint.reset == "full" and _vectorized_gym(env):
            raise ConstraintError(
                f"{who}: reset='full' cannot end single episodes of a GymEnv(num_envs=...), "
                "whose vector env resets itself; use a SerialEnv/ParallelEnv of single "
                "GymEnvs, or reset='partial'."
            )
        if self.env_mask_key is not None and _vectorized_gym(env):
            raise ConstraintError(
                f"{who}: env_mask_key={self.env_mask_key!r} cannot be read for the rows a "
                "GymEnv(num_envs=...) resets itself (its reset observation never reaches the "
                "transforms); use a SerialEnv/ParallelEnv of single GymEnvs."
            )
        if self.constraint.reset == "full":
            self._stop_keys = tuple(k for k in env.done_keys if k in ("done", "terminated"))
        device = env.device
        if device is not None and self._start.device != torch.device(device):
            self._tables_to(device)

    def _ensure_configured(self) -> None:
        """Build the env's specs (which configures and validates) if not done yet."""
        if self._format is None:
            container = self.container
            if container is None:
                raise ConstraintError(
                    f"ConstraintMonitor({self.constraint.name!r}) has no parent env; "
                    "use it inside a TransformedEnv."
                )
            container.output_spec  # noqa: B018  (computing the specs calls _configure)
            if self._format is None:
                self._configure(self.parent)

    def _check_mask_specs(self, observation_spec: Composite) -> None:
        """Chain on a mask declared by monitors upstream; refuse one the env declares."""
        who, n = self._who, self._num_letters
        for key in (self.mask_key, self.env_mask_key):
            spec = None if key is None else observation_spec.get(key, None)
            if spec is not None and spec.shape[-1] != n:
                raise ConstraintError(
                    f"{who}: the env declares {key!r} with shape {tuple(spec.shape)}; expected "
                    f"last dim {n} (the number of actions)."
                )
        if self.env_mask_key is not None and observation_spec.get(self.env_mask_key, None) is None:
            raise ConstraintError(
                f"{who}: env_mask_key={self.env_mask_key!r} is not in the env's observation "
                f"spec; expected one of {list(observation_spec.keys(True, True))}."
            )
        existing = observation_spec.get(self.mask_key, None)
        upstream = existing is not None and (
            observation_spec.get(self.mask_fallback_key, None) is not None
        )
        if existing is not None and not upstream:
            raise ConstraintError(
                f"{who}: the env declares {self.mask_key!r} itself (no ConstraintMonitor "
                "upstream writes it), and a monitor never writes into a key the env reads. "
                f"Keep them apart: ConstraintMonitor(..., env_mask_key={self.mask_key!r}, "
                "mask_key=('constraints', 'action_mask')), and ActionMask(action_key="
                f"{self.action_key!r}, mask_key=('constraints', 'action_mask'))."
            )
        if not upstream and any(
            observation_spec.get(k, None) is not None for k in (self.tally_key,
                                                                self.mask_fallback_key)
        ):
            raise ConstraintError(
                f"{who}: {self.tally_key!r} or {self.mask_fallback_key!r} is already written "
                f"upstream, by a monitor whose mask is not at {self.mask_key!r}; monitors with "
                "separate masks need separate tally_key and mask_fallback_key."
            )
        if upstream and observation_spec.get(self.tally_key, None) is None:
            self._ask_upstream_for_tally()
        self._chained = upstream
        self._alone = not upstream and self.env_mask_key is None
        # a monitor after another carries the tally on (one further on may need it)
        self._set_tally_wanted(self._write_tally or upstream or self.__dict__.get("_asked", False))
        self._plan_reads()

    def _ask_upstream_for_tally(self) -> None:
        """Make the monitors upstream that write this mask write their tally too.

        A monitor alone writes no tally; the first monitor after it asks for it
        here, when it reads the specs. Only monitors in this process can be asked.
        """
        keys = (self.mask_key, self.tally_key, self.mask_fallback_key)
        found = [m for m in _monitors_before(self)
                 if (m.mask_key, m.tally_key, m.mask_fallback_key) == keys]
        if not found:
            raise ConstraintError(
                f"{self._who}: the mask {self.mask_key!r} written upstream comes without its "
                f"tally {self.tally_key!r}, which the joint rule needs, and the monitor that "
                "writes it is out of reach (inside a batched env's workers?). Pass "
                "write_tally=True to that monitor."
            )
        for monitor in found:
            monitor._request_tally()

    def _request_tally(self) -> None:
        self.__dict__["_asked"] = True
        if not self._tally_wanted:
            self._set_tally_wanted(True)
            self._plan_reads()

    def _set_tally_wanted(self, wanted: bool) -> None:
        """Write the tally or not; ``out_keys`` lists it only when written."""
        self._tally_wanted = wanted
        self.out_keys = [k for k in self._written if wanted or k != self.tally_key]

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Declare the state, violation, count, cost, mask, tally and flag entries."""
        self._configure(self.parent)
        missing = [k for k in self._label_keys if observation_spec.get(k, None) is None]
        if missing:
            raise ConstraintError(
                f"{self._who}: the constraint reads the labels {missing}, which the env does not "
                "declare; expected a Labeler of these propositions before the monitor, e.g. "
                "TransformedEnv(env, Compose(Labeler(propositions, fn), ConstraintMonitor(c)))."
            )
        batch = observation_spec.shape
        device = observation_spec.device
        if self.mask_key is not None:
            self._check_mask_specs(observation_spec)
            n = self._num_letters
            observation_spec[self.mask_key] = Binary(
                n=n, shape=(*batch, n), device=device, dtype=torch.bool
            )
            if self._tally_wanted:
                observation_spec[self.tally_key] = Unbounded(
                    shape=(*batch, 2, n), device=device, dtype=torch.float32
                )
            observation_spec[self.mask_fallback_key] = Categorical(
                2, shape=(*batch, 1), device=device, dtype=torch.bool
            )
        observation_spec[self.violation_key] = Categorical(
            2, shape=(*batch, 1), device=device, dtype=torch.bool
        )
        if self.cost_key is not None:
            observation_spec[self.cost_key] = Unbounded(
                shape=(*batch, 1), device=device, dtype=torch.float32
            )
        for key, spec in self._state_specs(batch, device).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Declare the state and the count in the state spec, like ``StepCounter``."""
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        for key, spec in self._state_specs(input_spec.shape, input_spec.device).items():
            input_spec[("full_state_spec", *_as_tuple(key))] = spec
        return input_spec

    def _state_specs(self, batch: Sequence[int], device: Any) -> dict[NestedKey, Any]:
        specs: dict[NestedKey, Any] = {
            self.state_key: Categorical(
                self._num_states, shape=tuple(batch), device=device, dtype=torch.int64
            )
        }
        if self.count_key is not None:
            specs[self.count_key] = Bounded(
                low=0, high=torch.iinfo(torch.int64).max, shape=(*batch, 1),
                device=device, dtype=torch.int64,
            )
        return specs

    # ----------------------------------------------------------------- masks
    def _combine(self, out: TensorDictBase, own: Sequence[torch.Tensor]) -> tuple:
        """Write the combined mask, tally and flag into ``out`` (reset output or ``next``).

        ``own`` is this monitor's ``(mask, fallback, tally)``: alone, its mask
        (the joint rule already applied to its own empty rows), otherwise the
        raw row of its rule; whether that row is empty; and its tally. Monitors
        upstream wrote theirs into ``out`` already; the env's own mask is in
        ``out`` too. Returns the written ``(mask, tally, flag)``.
        """
        mask, flag = own[0], own[1]  # mask: the raw row unless alone
        tally = own[2] if len(own) > 2 else None
        if not self._alone:
            if self._chained:
                upstream = _get(out, self._mask_t)
                if upstream is not None:
                    mask = mask & upstream
                    up_tally = _get(out, self._tally_t)
                    if up_tally is not None:
                        tally = tally + up_tally
                    up_flag = _get(out, self._flag_t)
                    if up_flag is not None:
                        flag = flag | up_flag
            if self._env_mask_t is not None:
                env_mask = _get(out, self._env_mask_t)
                if env_mask is None:
                    raise ConstraintError(
                        f"{self._who}: the env's mask {self.env_mask_key!r} is missing from "
                        "its output; expected the key the env declares (env_mask_key)."
                    )
                if env_mask.dtype != torch.bool:
                    env_mask = env_mask.bool()
                mask = mask & env_mask
                count, severity = tally.unbind(-2)
                tally = torch.stack([count.masked_fill(~env_mask, math.inf), severity], -2)
            flag = flag | ~mask.any(-1, keepdim=True)
            # on the CPU, skip the rule when no row needs it; elsewhere never synchronize
            if flag.device.type != "cpu" or bool(flag.any()):
                mask = torch.where(flag, _joint_rule(tally), mask)
        _set(out, self._mask_t, mask)
        if not self._tally_wanted:
            tally = None
            _set(out, self._flag_t, flag)
        elif self._tally_t[:-1] == self._flag_t[:-1]:
            _set_group(out, self._tally_t[:-1], {self._tally_t[-1]: tally,
                                                 self._flag_t[-1]: flag})
        else:
            _set(out, self._tally_t, tally)
            _set(out, self._flag_t, flag)
        return mask, tally, flag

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
        reset with only the ``_reset`` entries), taken from what this monitor
        wrote last; so are the combined mask, tally and flag (never part of the
        reset input). A batched env's reset output is not read for those rows (it
        may hold what its workers wrote at their last reset). So the reset
        output, and transforms after the monitor such as ``ActionMask``, see
        every row's true state and mask.
        """
        self._ensure_configured()
        batch = tensordict_reset.batch_size
        reset = _get(tensordict, ("_reset",))
        if reset is not None and bool(reset.all()):
            reset = None
        kept = self.__dict__.get("_kept")
        if kept is not None and kept[0].shape != batch:
            kept = None
        old: dict[str, torch.Tensor | None] = {}
        state = None
        if reset is not None:
            state = _get(tensordict, self._entry_keys["state"])
            if state is not None:
                old = {slot: _get(tensordict, self._entry_keys[slot])
                       for slot in self._DTYPES if slot in self._entry_keys}
            elif kept is not None:
                state, old["count"] = kept[0], kept[1]
        values: dict[str, torch.Tensor] = {}
        if state is None:
            reset = None
            state = self._start.expand(batch).clone()
            for slot, dtype in self._DTYPES.items():
                if slot in self._entry_keys:
                    values[slot] = torch.zeros((*batch, 1), dtype=dtype, device=state.device)
        else:
            reset = reset.reshape(state.shape)
            state = torch.where(reset, self._start, state)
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
        self._write(tensordict_reset, values)
        combined = None
        if self._mask_t is not None:
            rows = self._reset_rows
            if self._label_keys:
                own = self._mask_fields(tensordict_reset, state, "reset output")
            else:
                own = rows.unpack(rows.gather(state), self._reset_reader)
            combined = self._combine(tensordict_reset, own)
            if reset is not None and kept is not None and kept[2] is not None:
                # the input never holds the mask (not a state entry): the kept one
                combined = self._keep_rows(tensordict_reset, reset, combined, kept[2])
        self.__dict__["_kept"] = (state, values.get("count"), combined)
        return tensordict_reset

    def _keep_rows(self, out: TensorDictBase, reset: torch.Tensor, fresh: tuple,
                   previous: tuple) -> tuple:
        """Fresh values where the env resets, the previous ones elsewhere; written to ``out``."""
        mask_reset = reset.unsqueeze(-1)
        mask = torch.where(mask_reset, fresh[0], previous[0])
        tally = fresh[1]
        if tally is not None and previous[1] is not None:
            tally = torch.where(mask_reset.unsqueeze(-1), tally, previous[1])
        flag = torch.where(mask_reset, fresh[2], previous[2])
        _set(out, self._mask_t, mask)
        if tally is not None:
            _set(out, self._tally_t, tally)
        _set(out, self._flag_t, flag)
        return mask, tally, flag

    # ----------------------------------------------------------------- step
    def _letter_rows(self, tensordict: TensorDictBase, state: torch.Tensor,
                     next_tensordict: TensorDictBase | None = None) -> torch.Tensor:
        """The step table's rows ``[*B]`` for this step's input letter and ``state``.

        Today the letter is the action index (the alphabet is folded into the
        tables). This is the one place a state-conditioned labeling would join.
        """
        action = _get(tensordict, self._action_t)
        if action is None:
            raise ConstraintError(
                f"ConstraintMonitor({self.constraint.name!r}): the action key "
                f"{self.action_key!r} is missing from the step's input tensordict."
            )
        if self._label_keys:
            m, q = self._num_labels, self._num_states
            label = self._minterm(tensordict, state, "step's input")
            if self._folded:
                following = self._minterm(next_tensordict, state, "step's output ('next')")
                label = torch.add(following, label, alpha=m)
                return self._format.rows(action, torch.add(state, label, alpha=q), m * m * q)
            return self._format.rows(action, torch.add(state, label, alpha=q), m * q)
        return self._format.rows(action, state, self._num_states)

    def _minterm(self, tensordict: TensorDictBase, state: torch.Tensor, where: str) -> torch.Tensor:
        """The minterm index ``[*B]`` of the labels in ``tensordict`` (negative if ruled out)."""
        return read_minterm(tensordict, self._label_keys, self._label_lut, state.shape,
                            self._who, where)

    def _out_of_range(self, tensordict: TensorDictBase, state: torch.Tensor,
                      next_tensordict: TensorDictBase | None = None) -> ConstraintError:
        error = self._format.explain(_get(tensordict, self._action_t))
        if error is not None:
            return error
        if self._label_keys:
            error = self._impossible_labels(tensordict, state, "step's input")
            if error is None and self._folded:
                error = self._impossible_labels(next_tensordict, state, "step's output ('next')")
            if error is not None:
                return error
        bad = (state < 0) | (state >= self._num_states)
        where = tuple(int(i) for i in bad.nonzero()[0]) if bad.dim() and bad.any() else ()
        return ConstraintError(
            f"{self._who}: invalid DFA state {state[where].item()} in env {where} at "
            f"{self.state_key!r}; expected a state in [0, {self._num_states})."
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
            f"{self._who}: the labels {got} in env {row} of the {where} are ruled out by the "
            f"declarations {self.constraint.propositions!r}; expected one of the minterms "
            f"{list(self.constraint.minterms)} of {list(self.constraint.used_propositions)}."
        )

    def _mask_fields(self, out: TensorDictBase, state: torch.Tensor, where: str) -> tuple:
        """The mask fields for ``state`` under the labels in ``out`` (state-conditioned)."""
        rows = self._reset_rows
        index = torch.add(self._minterm(out, state, where), state, alpha=self._num_labels)
        try:
            got = rows.gather(index)
        except IndexError:
            raise self._impossible_labels(out, state, where) from None
        return rows.unpack(got, self._reset_reader)

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        if self._format is None:
            self._ensure_configured()
        state = _get(tensordict, self._entry_keys["state"])
        if state is None:
            raise ConstraintError(
                f"ConstraintMonitor({self.constraint.name!r}): {self.state_key!r} is missing "
                "from the step's input; step from the output of env.reset() (or of "
                "step_mdp on the previous step)."
            )
        rows = self._step_rows
        idx = self._letter_rows(tensordict, state, next_tensordict)
        try:
            got = rows.gather(idx)
        except IndexError:
            raise self._out_of_range(tensordict, state, next_tensordict) from None
        fields = rows.unpack(got, self._step_reader)
        state, violation = fields[0], fields[1]
        values = {"state": state, "violation": violation}
        if "count" in self._entry_keys:
            count = _get(tensordict, self._entry_keys["count"])
            values["count"] = violation.long() if count is None else count + violation
        if "cost" in self._entry_keys:
            values["cost"] = violation.float()
        self._write(next_tensordict, values)
        if self._has_penalty:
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
        if self._mask_t is not None:
            if self._label_keys and not self._folded:
                own = self._mask_fields(next_tensordict, state, "step's output ('next')")
            else:
                own = fields[2:5 if self._needs_tally else 4]
            combined = self._combine(next_tensordict, own)
        self.__dict__["_kept"] = (state, values.get("count"), combined)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Not supported: the monitor is stateful and runs inside an env."""
        raise ConstraintError(
            f"ConstraintMonitor({self.constraint.name!r}) only runs inside an env "
            "(its step and reset); it cannot be applied to stored data."
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(constraint={self.constraint.name!r}, "
            f"reset={self.constraint.reset!r}, mask_key={self.mask_key!r})"
        )


def _tree_to(value: Any, device: Any) -> Any:
    if isinstance(value, tuple):
        return tuple(_tree_to(v, device) for v in value)
    return None if value is None else value.to(device)


def _joint_rule(tally: torch.Tensor) -> torch.Tensor:
    """The actions to allow where no action is allowed: ``[*B, 2, A] -> [*B, A]``.

    Among the actions the env allows (finite count), those violating the fewest
    constraints, then among them the least severe. All False only where the
    env's own mask is.
    """
    count, severity = tally.unbind(-2)
    best = count == count.amin(-1, keepdim=True)
    best = best & (count < math.inf)
    severity = severity.masked_fill(~best, math.inf)
    return best & (severity == severity.amin(-1, keepdim=True))


def _monitors_before(monitor: ConstraintMonitor) -> list[ConstraintMonitor]:
    """The monitors of this process that come before ``monitor`` in its env stack.

    Walks the env that contains it (its ``Compose`` in order, up to it) and then
    the transformed envs it wraps (``parent`` would give clones).
    """

    def flat(transform: Any) -> list[Any]:
        if isinstance(transform, Compose):
            return [leaf for t in transform for leaf in flat(t)]
        return [transform]

    found: list[ConstraintMonitor] = []
    env = monitor.container
    first = True
    while isinstance(env, TransformedEnv):
        for t in flat(env.transform):
            if first and t is monitor:
                break
            if isinstance(t, ConstraintMonitor):
                found.append(t)
        first = False
        env = env.base_env
    return found


def _vectorized_gym(env: Any) -> bool:
    """Whether ``env`` wraps a gymnasium vector env (TorchRL adds a VecGymEnvTransform)."""
    transform = getattr(env, "transform", None)
    if transform is None:
        return False
    transforms = list(transform) if isinstance(transform, Compose) else [transform]
    return any(isinstance(t, VecGymEnvTransform) for t in transforms)


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
