"""Exact enforcement on Box actions: the executed action, projected into an allowed cell.

A constraint over an :class:`~torchrl_fl.automata.ActionPartition` is a
constraint over the partition's cells, so its allowed-cell mask for the next
step is the discrete one (the product-lookahead safety game, labels included,
and the no-allowed rule, from :class:`~torchrl_fl.modules.ConstraintMask`).
:class:`ActionProjection` enforces it on continuous actions: placed outermost,
in its inverse (before the base env steps) it replaces the policy's action by
the **nearest point, in Euclidean distance, of the union of the allowed cells
intersected with the action spec's box**. An action already in an allowed cell
(and in the box) passes bit for bit.

**The cells as closed boxes of floats.** A grid cell is a product of bins
``[t_i, t_{i+1})``; a value equal to a threshold belongs to the upper bin. In
the action's dtype the cell holds exactly the floats ``v`` with ``v >= t_i``
and ``v < t_{i+1}`` (the real numbers compared, as
:meth:`ActionPartition.cell_of <torchrl_fl.automata.ActionPartition.cell_of>`
does): its box of floats runs from the smallest float of the dtype not below
``t_i`` up to the largest float below ``t_{i+1}`` (``torch.nextafter`` of the
first float not below it) that is not subnormal. Below a threshold 0 that is
``-finfo.tiny`` (``-1.2e-38`` in float32), not the subnormal ``-1.4e-45``,
which a CPU flushing denormals (``torch.set_flush_denormal(True)``) reads as
``-0.0``, in the upper bin: the projection is exact in both modes.
Intersected with the spec's ``[low, high]`` (unread dimensions: the box's
bounds), each cell is a closed box of floats, :func:`cell_boxes`, and
the nearest point of a box is the action clamped to it: :func:`project_actions`
clamps the action to every allowed box and keeps the nearest (squared
distance in float64; ties go to the lowest cell index).

**A post-posed shield.** The projection is part of the environment: TorchRL's
inverse transforms work on a copy of the root TensorDict, so the rollout (and
the collector) keeps the policy's own action and its log-probability,
while the transforms' ``_step`` (the monitors) see the executed one. The agent
thus solves the shielded MDP over (state, DFA state), and a policy-gradient
loss's ratio is that of the policy's own, pre-projection action, whose
log-probability is what the collector recorded.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_fl.automata import ActionPartition, AlphabetError
from torchrl_fl.constraint import Constraint, ConstraintError, MissingKeyError
from torchrl_fl.modules.masking import ConstraintMask

__all__ = ["ActionProjection", "cell_boxes", "project_actions"]


def _not_below(value: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The smallest float of ``dtype`` not below each float64 ``value`` (``-inf`` stays)."""
    rounded = value.to(dtype)
    below = rounded.to(torch.float64) < value
    up = torch.nextafter(rounded, torch.full_like(rounded, torch.inf))
    return torch.where(below, up, rounded)


def cell_boxes(
    partition: ActionPartition,
    low: torch.Tensor,
    high: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each cell of ``partition`` intersected with ``[low, high]``, as closed boxes of floats.

    In the dtype of ``low`` (a float dtype), the cell ``c`` holds exactly the
    floats ``v`` with ``cell_low[c] <= v < cell_high[c]`` on its read
    dimensions (``v <= +inf`` for a last bin); its closed box runs from the
    smallest float not below the lower edge to the largest float below the
    upper edge that is not subnormal (so that flushing denormals cannot carry
    it across the edge), and the unread dimensions are free. Each is then
    intersected with the spec's box.

    Args:
        partition: A partition with geometry (a grid).
        low: The box's lower corner ``[..., D]`` (``-inf`` for an unbounded side).
        high: Its upper corner, same shape, dtype and device.

    Returns:
        ``(lower, upper)``, each ``[..., C, D]`` in ``low``'s dtype and device:
        the inclusive corners of each cell's box. A cell can be empty there
        (``lower > upper`` somewhere) only if a threshold is not strictly inside
        ``(low, high)``, which :meth:`ActionPartition.check_space
        <torchrl_fl.automata.ActionPartition.check_space>` refuses.

    Raises:
        ConstraintError: If ``partition`` has no geometry or reads a dimension
            ``>= D``.

    Example:
        >>> p = ActionPartition.sign(0)
        >>> lower, upper = cell_boxes(p, torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0]))
        >>> lower.tolist(), upper[:, 1].tolist()
        ([[-1.0, -2.0], [0.0, -2.0]], [2.0, 2.0])
        >>> upper[0, 0].item() == -torch.finfo(torch.float32).tiny  # the largest normal < 0
        True
    """
    if not partition.has_geometry:
        raise ConstraintError(
            f"The partition {partition!r} has no geometry (a cell function): expected a grid "
            "partition (ActionPartition.grid, sign, bins or from_boxes) to project onto."
        )
    dtype, device = low.dtype, low.device
    dims = list(partition.dims)
    num_dims = low.shape[-1]
    if dims and dims[-1] >= num_dims:
        raise ConstraintError(
            f"The partition reads dimension {dims[-1]}, but the actions have {num_dims}: "
            f"expected a partition of actions of size {num_dims}."
        )
    edges_low = torch.tensor(partition.cell_low, dtype=torch.float64, device=device)
    edges_high = torch.tensor(partition.cell_high, dtype=torch.float64, device=device)
    first = _not_below(edges_low, dtype)
    after = _not_below(edges_high, dtype)
    below = torch.nextafter(after, torch.full_like(after, -torch.inf))
    # Below 0 the next float is subnormal, which a CPU flushing denormals
    # (torch.set_flush_denormal(True)) reads as -0.0, in the upper bin (and has
    # already made -0.0 here): take the largest float below the edge that is not
    # subnormal.
    tiny = torch.finfo(dtype).tiny
    small = below.abs() < tiny
    normal = torch.where(after > 0, torch.zeros_like(below), torch.full_like(below, -tiny))
    below = torch.where(small, normal, below)
    last = torch.where(torch.isinf(edges_high), after, below)
    num_cells = partition.num_cells
    lower = torch.full((num_cells, num_dims), -torch.inf, dtype=dtype, device=device)
    upper = torch.full((num_cells, num_dims), torch.inf, dtype=dtype, device=device)
    if dims:
        lower[:, dims] = first
        upper[:, dims] = last
    lower = torch.maximum(lower, low.unsqueeze(-2))
    upper = torch.minimum(upper, high.unsqueeze(-2))
    return lower, upper


def project_actions(
    action: torch.Tensor,
    allowed: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest point of the union of the allowed boxes, for each action.

    For each row, every allowed box ``c`` gives its nearest point to the
    action, the action clamped to ``[lower[c], upper[c]]``; the row gets the
    nearest of those (squared Euclidean distance computed in float64; ties go to
    the lowest box index). An action that lies in an allowed box is returned
    unchanged, bit for bit. Vectorized over rows and boxes, on the action's
    device, in its dtype.

    Args:
        action: Float actions ``[N, D]``.
        allowed: Bool ``[N, C]``, the allowed boxes of each row; at least one
            per row (a row with none is returned unchanged and not moved).
        lower: The boxes' inclusive lower corners ``[C, D]`` or ``[N, C, D]``,
            in the action's dtype (see :func:`cell_boxes`).
        upper: Their inclusive upper corners, same shape.

    Returns:
        ``(projected [N, D], moved [N])``: the executed actions and whether
        each differs from the action.

    Example:
        >>> lower = torch.tensor([[-1.0], [0.5]])
        >>> upper = torch.tensor([[-0.5], [1.0]])
        >>> allowed = torch.tensor([[True, True], [False, True], [True, True]])
        >>> out, moved = project_actions(torch.tensor([[0.1], [-0.7], [0.6]]), allowed,
        ...                              lower, upper)
        >>> out.squeeze(-1).tolist(), moved.tolist()
        ([0.5, 0.5, 0.6000000238418579], [True, True, False])
    """
    point = action.unsqueeze(-2)  # [N, 1, D]
    candidates = torch.clamp(point, lower, upper)  # [N, C, D]: the nearest point of each box
    wide = torch.float64 if action.device.type != "mps" else action.dtype
    diff = candidates.to(wide) - point.to(wide)
    inside = (diff == 0).all(-1).logical_and_(allowed).any(-1)  # in an allowed box already
    distance = torch.where(allowed, diff.square().sum(-1), torch.inf)
    best = distance.argmin(-1, keepdim=True)  # the first of the nearest: the lowest index
    nearest = torch.take_along_dim(candidates, best.unsqueeze(-1), dim=-2).squeeze(-2)
    moved = allowed.any(-1).logical_and_(~inside)
    return torch.where(moved.unsqueeze(-1), nearest, action), moved


def _partition_of(constraints: Sequence[Constraint]) -> ActionPartition:
    """The one partition the constraints are over; refuse anything else."""
    partition = constraints[0].alphabet
    for c in constraints:
        if not isinstance(c.alphabet, ActionPartition):
            raise ConstraintError(
                f"ActionProjection: constraint {c.name!r} is over the discrete alphabet "
                f"{list(c.alphabet.action_symbols)}; expected constraints over an "
                "ActionPartition (cells of a Box action space). For discrete actions use "
                "ConstraintEnforcer, masked_actor or ActionMask()."
            )
        if c.alphabet != partition:
            raise ConstraintError(
                f"ActionProjection: constraints {constraints[0].name!r} and {c.name!r} are "
                f"over different partitions, {partition!r} and {c.alphabet!r}; expected one "
                "partition for all (build every constraint over the same ActionPartition)."
            )
    if not partition.has_geometry:
        raise ConstraintError(
            f"ActionProjection: the partition {partition!r} has no geometry (its cells come "
            "from a function), so there is no nearest allowed point to project onto; expected "
            "a grid partition (ActionPartition.grid, sign, bins or from_boxes)."
        )
    return partition


#: Where the inverse leaves the step's flags for ``_step``, at the root of TorchRL's copy of
#: the input (the rollout's own TensorDict never holds it): bool ``[*B, 2]``, moved and
#: no-allowed.
_PENDING = "_action_projection_flags"


class ActionProjection(Transform):
    """Projects the policy's Box action onto the allowed cells before the env steps.

    Place it outermost, after the monitors (as TorchRL's ``ActionMask``). In
    its inverse, for each env it reads the policy's action at ``action_key``,
    the allowed cells for the current DFA states, and passes down the nearest
    point of the union of the allowed cells intersected with the action spec's
    box (see the module docstring); an action in an allowed cell (and in the
    box) passes bit for bit. The allowed cells are, by default, those of a
    :class:`~torchrl_fl.modules.ConstraintMask` over ``constraints``: the same
    product-lookahead safety game, labels and no-allowed rule as the discrete
    enforcer, read from the DFA states ``("constraints", name, "state")`` (and
    the labels) at the root, ANDed with an env's own mask over the cells at
    ``action_mask_key`` if given; with ``mask_key``, the mask the monitors wrote
    there (e.g. a :class:`~torchrl_fl.ConstraintSet`'s combined mask over cells).
    Where no cell is allowed, the no-allowed rule's cells are the mask (never
    empty), and the flag at ``no_allowed_key`` says so.

    The rollout keeps the policy's action at ``action_key`` (and its
    log-probability); the transforms' ``_step``, the monitors included, see the
    executed one. In ``next`` (and at reset, zeros and ``False``) it writes:

    - ``executed_key``: the action the env executed, the action's dtype and shape;
    - ``projected_key``: bool ``[*B, 1]``, where the projection moved the action;
    - ``no_allowed_key`` (not with ``mask_key``, where the monitors' own flag
      says it): bool ``[*B, 1]``, where no cell was allowed.

    Random actions (``env.rand_action()``, the collectors' ``init_random_frames``)
    go through the inverse too, so they are projected.

    Args:
        constraints: One :class:`~torchrl_fl.Constraint` or several, all over one
            :class:`~torchrl_fl.automata.ActionPartition` with geometry.
        action_key: The action's key (a ``Bounded`` or ``Unbounded`` float spec
            ``[*B, D]``).
        mask_key: Read the allowed cells (bool ``[*B, C]``) at this key instead
            of computing them (``None``: compute them with a ``ConstraintMask``).
        lookahead: The ``ConstraintMask``'s lookahead (``True``: the safety game on
            the product; ``False``: one step; ``"per-constraint"``).
        executed_key: Where the executed action is written.
        projected_key: Where the moved flag is written.
        labels_key: The prefix of the label entries of state-conditioned
            constraints (as for :class:`~torchrl_fl.modules.ConstraintMask`).
        no_allowed_key: Where the no-allowed flag is written (``None``: not
            written; ignored with ``mask_key``).
        action_mask_key: An env's own mask over the cells (bool ``[*B, C]``) to
            AND with, as for ``ConstraintMask`` (``None``: none; ignored with
            ``mask_key``, where the monitors' mask already holds it).
        check_states: Check that the DFA states are in range with a clear error
            (one reduction and host read per step, as ``ConstraintMask`` does).
            Off by default: the states are the env's own monitors', and an
            out-of-range one still fails the table lookup (an ``IndexError`` on
            the CPU).

    Raises:
        ConstraintError: If a constraint is not over an ActionPartition, the
            constraints are over different partitions, or the partition has no
            geometry; when the specs are built, if the action spec is not a float
            Box ``[*B, D]``, the partition does not fit its bounds, or a DFA state,
            label or mask the projection reads is not declared; at a step, if an
            action is NaN or infinite.

    Example:
        >>> from torchrl.envs import Compose, GymEnv, TransformedEnv
        >>> from torchrl_fl import ActionPartition, Constraint, ConstraintMonitor
        >>> sign = ActionPartition.sign(0, negative="b", positive="f")
        >>> c = Constraint.from_regex("no-bb", ".* b b", sign)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"),
        ...                      Compose(ConstraintMonitor(c), ActionProjection(c)))
        >>> td = env.reset()
        >>> for _ in range(2):
        ...     td = env.step_mdp(env.step(td.set("action", torch.tensor([-0.5]))))
        >>> td["constraints", "executed_action"].tolist(), td["constraints", "projected"].item()
        ([0.0], True)
        >>> td["action"].tolist()  # the policy's own action stays in the rollout
        [-0.5]
    """

    def __init__(
        self,
        constraints: Constraint | Sequence[Constraint],
        *,
        action_key: NestedKey = "action",
        mask_key: NestedKey | None = None,
        lookahead: bool | str = True,
        executed_key: NestedKey = ("constraints", "executed_action"),
        projected_key: NestedKey = ("constraints", "projected"),
        labels_key: NestedKey = "labels",
        no_allowed_key: NestedKey | None = ("constraints", "projection_no_allowed"),
        action_mask_key: NestedKey | None = None,
        check_states: bool = False,
    ) -> None:
        if isinstance(constraints, Constraint):
            constraints = [constraints]
        if (isinstance(constraints, str) or not isinstance(constraints, Sequence)
                or not constraints or not all(isinstance(c, Constraint) for c in constraints)):
            raise ConstraintError(
                "ActionProjection: constraints must be a Constraint or a non-empty sequence of "
                f"them, got {constraints!r}."
            )
        partition = _partition_of(constraints)
        conditioned = [c.name for c in constraints if c.is_state_conditioned]
        if conditioned and lookahead == "per-constraint":
            raise ConstraintError(
                "ActionProjection: lookahead='per-constraint' has no safety game for the "
                f"state-conditioned constraints {conditioned}; expected lookahead=True (the "
                "game on the product) or False (one step)."
            )
        mask = None
        if mask_key is None:
            mask = ConstraintMask(constraints, lookahead=lookahead, labels_key=labels_key,
                                  check_states=check_states, no_allowed_key=None,
                                  action_mask_key=action_mask_key)
        super().__init__(in_keys=[], out_keys=[])
        self.constraints = tuple(constraints)
        self.partition = partition
        self.action_key = unravel_key(action_key)
        self.mask_key = None if mask_key is None else unravel_key(mask_key)
        self.executed_key = unravel_key(executed_key)
        self.projected_key = unravel_key(projected_key)
        self.no_allowed_key = (None if no_allowed_key is None or mask_key is not None
                               else unravel_key(no_allowed_key))
        self.lookahead = lookahead
        self.mask = mask
        self.action_mask_key = (None if action_mask_key is None or mask_key is not None
                                else unravel_key(action_mask_key))
        self.state_keys = [] if mask is None else list(mask.state_keys)
        self.label_keys = [] if mask is None else list(mask.label_keys)
        self._spec: Bounded | Unbounded | None = None
        self._low: torch.Tensor | None = None
        self._high: torch.Tensor | None = None
        self._boxes: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}

    # ------------------------------------------------------------------ specs
    @property
    def who(self) -> str:
        """The transform and its constraints, for error messages."""
        return f"ActionProjection({[c.name for c in self.constraints]})"

    def _configure(self, env: Any) -> None:
        """Read and check the parent's action spec (never on the hot path)."""
        specs = env.full_action_spec
        spec = specs.get(self.action_key, None)
        if spec is None:
            raise ConstraintError(
                f"{self.who}: the action key {self.action_key!r} is not in the env's action "
                f"spec; expected one of {list(specs.keys(True, True))}. Pass action_key=..."
            )
        batch = tuple(env.batch_size)
        if (not isinstance(spec, (Bounded, Unbounded)) or not spec.dtype.is_floating_point
                or len(spec.shape) != len(batch) + 1):
            raise ConstraintError(
                f"{self.who}: the action spec at {self.action_key!r} is {type(spec).__name__} "
                f"of dtype {spec.dtype} and shape {tuple(spec.shape)}; expected a float Box "
                f"(Bounded or Unbounded) of shape [*batch, D] with batch {batch}. For discrete "
                "actions use ConstraintEnforcer, masked_actor or ActionMask()."
            )
        num_dims = spec.shape[-1]
        if isinstance(spec, Bounded):
            low, high = spec.space.low.expand(spec.shape), spec.space.high.expand(spec.shape)
        else:
            low = torch.full(spec.shape, -torch.inf, dtype=spec.dtype, device=spec.device)
            high = torch.full(spec.shape, torch.inf, dtype=spec.dtype, device=spec.device)
        low, high = low.reshape(-1, num_dims), high.reshape(-1, num_dims)
        try:
            self.partition.check_space(low.cpu().double().numpy(), high.cpu().double().numpy(),
                                       f"{self.who}, action spec at {self.action_key!r}")
        except AlphabetError as error:
            raise ConstraintError(str(error)) from error
        if bool((low == low[:1]).all()) and bool((high == high[:1]).all()):
            low, high = low[0], high[0]  # one box for every env
        self._spec, self._low, self._high = spec, low, high
        self._boxes = {}
        device = env.device
        if self.mask is not None and device is not None:
            self.mask.to(device)

    def _check_inputs(self, observation_spec: Composite) -> None:
        declared = list(observation_spec.keys(True, True))
        missing = [k for k in self.state_keys if observation_spec.get(k, None) is None]
        if missing:
            raise ConstraintError(
                f"{self.who}: the DFA states {missing} are not declared by the env; expected "
                "a ConstraintMonitor (or a ConstraintSet) of each constraint inside the "
                "ActionProjection, e.g. TransformedEnv(env, Compose(ConstraintMonitor(c), "
                "ActionProjection(c)))."
            )
        missing = [k for k in self.label_keys if observation_spec.get(k, None) is None]
        if missing:
            raise ConstraintError(
                f"{self.who}: the state-conditioned constraints read the labels {missing}, "
                "which the env does not declare; expected a Labeler of these propositions "
                "before the monitors."
            )
        for name, key in (("mask_key", self.mask_key), ("action_mask_key", self.action_mask_key)):
            if key is None:
                continue
            spec = observation_spec.get(key, None)
            cells = self.partition.num_cells
            if spec is None or spec.shape[-1] != cells or spec.dtype != torch.bool:
                got = "nothing" if spec is None else f"{spec.dtype} {tuple(spec.shape)}"
                raise ConstraintError(
                    f"{self.who}: {name}={key!r} holds {got}; expected a bool mask over the "
                    f"partition's {cells} cells (declared: {declared})."
                )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Check what the projection reads; declare the executed action and the flags."""
        self._configure(self.parent)
        self._check_inputs(observation_spec)
        batch, device = observation_spec.shape, observation_spec.device
        spec = self._spec.clone()
        if device is not None:
            spec = spec.to(device)
        observation_spec[self.executed_key] = spec
        for key in (self.projected_key, self.no_allowed_key):
            if key is not None:
                observation_spec[key] = Categorical(2, shape=(*batch, 1), device=device,
                                                    dtype=torch.bool)
        return observation_spec

    def _ensure_configured(self) -> None:
        if self._spec is None:
            try:
                container = self.container
            except ValueError:  # in a replay buffer, say: TorchRL finds no env there
                container = None
            if not isinstance(container, EnvBase):
                raise ConstraintError(
                    f"{self.who} has no parent env; use it inside a TransformedEnv (it "
                    "projects the actions an env executes, not stored data)."
                )
            container.output_spec  # noqa: B018  (building the specs configures)
            if self._spec is None:
                self._configure(self.parent)

    def set_container(self, container: Any) -> None:  # noqa: D102
        super().set_container(container)
        self._spec = None  # a new parent: read its specs again

    def _apply(self, fn: Any, recurse: bool = True) -> ActionProjection:
        out = super()._apply(fn, recurse)
        self._spec = None  # re-read the (possibly moved or cast) parent on next use
        return out

    # ------------------------------------------------------------------ steps
    def _bounds(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
        """The allowed boxes' corners for actions of this dtype and device (cached)."""
        boxes = self._boxes.get((dtype, device))
        if boxes is None:
            low, high = self._low.to(device, dtype), self._high.to(device, dtype)
            boxes = cell_boxes(self.partition, low, high)
            self._boxes[(dtype, device)] = boxes
        return boxes

    def _allowed(self, tensordict: TensorDictBase, num: int) -> tuple[torch.Tensor, Any]:
        """The allowed cells ``[N, C]`` and the no-allowed flag ``[N]`` (or ``None``)."""
        if self.mask_key is not None:
            allowed = tensordict.get(self.mask_key, None)
            if allowed is None:
                raise MissingKeyError(
                    f"{self.who}: the mask {self.mask_key!r} is not in the tensordict; expected "
                    "the monitors' mask there (written at reset and at every step)."
                )
            return allowed.reshape(num, -1), None
        states = []
        for key in self.state_keys:
            state = tensordict.get(key, None)
            if state is None:
                raise MissingKeyError(
                    f"{self.who}: DFA state {key!r} not found; expected a ConstraintMonitor "
                    f"of constraint {key[1]!r} inside the ActionProjection."
                )
            states.append(state.reshape(num, 1))
        stacked = states[0] if len(states) == 1 else torch.cat(states, -1)
        env_mask = None
        if self.action_mask_key is not None:
            env_mask = self.mask.enforcer.read_action_mask(tensordict, num,
                                                           self.partition.num_cells)
        minterm = None
        if self.label_keys:
            minterm = self.mask.enforcer.read_minterm(tensordict, stacked.shape[:1],
                                                      stacked.device)
        return self.mask.masks(stacked, env_mask, minterm)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._ensure_configured()
        action = tensordict.get(self.action_key, None)
        if action is None:
            raise MissingKeyError(
                f"{self.who}: no action at {self.action_key!r} in the tensordict; expected "
                "the policy's action there."
            )
        shape = action.shape
        flat = action.reshape(-1, shape[-1])
        num = flat.shape[0]
        if not bool(torch.isfinite(flat).all()):
            row = int((~torch.isfinite(flat).all(-1)).nonzero()[0])
            where = tuple(int(i) for i in torch.unravel_index(torch.tensor(row), shape[:-1]))
            raise ConstraintError(
                f"{self.who}: action {flat[row].tolist()} in env {where} is not finite; "
                "expected finite actions (a NaN or an infinite value has no nearest allowed "
                "point). Check the policy's output."
            )
        allowed, no_allowed = self._allowed(tensordict, num)
        lower, upper = self._bounds(flat.dtype, flat.device)
        projected, moved = project_actions(flat, allowed, lower, upper)
        # TorchRL's copy of the input (its nested TensorDicts too): the rollout keeps its own
        tensordict.set(self.action_key, projected.view(shape))
        flags = moved if no_allowed is None else torch.stack((moved, no_allowed), -1)
        tensordict.set(_PENDING, flags.view(*shape[:-1], -1))
        return tensordict

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        next_tensordict.set(self.executed_key, tensordict.get(self.action_key))
        flags = tensordict.get(_PENDING)
        next_tensordict.set(self.projected_key, flags[..., :1])
        if self.no_allowed_key is not None:
            next_tensordict.set(self.no_allowed_key, flags[..., 1:])
        return next_tensordict

    def _zeros(self, tensordict: TensorDictBase | None,
               tensordict_reset: TensorDictBase) -> TensorDictBase:
        """Zeros and ``False`` in the rows that reset; the others keep what they hold."""
        self._ensure_configured()
        batch = tensordict_reset.batch_size
        spec = self._spec
        device = tensordict_reset.device or spec.device
        entries = {self.executed_key: torch.zeros((*batch, spec.shape[-1]), dtype=spec.dtype,
                                                  device=device)}
        for key in (self.projected_key, self.no_allowed_key):
            if key is not None:
                entries[key] = torch.zeros((*batch, 1), dtype=torch.bool, device=device)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        for key, zeros in entries.items():
            old = None if reset is None else tensordict.get(key, None)
            if old is not None and old.shape == zeros.shape:
                keep = ~reset.reshape(*batch, 1).to(device)
                zeros = torch.where(keep, old.to(device), zeros)
            tensordict_reset.set(key, zeros)
        return tensordict_reset

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._zeros(tensordict, tensordict_reset)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._zeros(tensordict, tensordict_reset)

    def extra_repr(self) -> str:  # noqa: D102
        return (f"constraints={[c.name for c in self.constraints]}, "
                f"cells={self.partition.num_cells}, mask_key={self.mask_key}")
