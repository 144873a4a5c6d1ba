"""Reading an env's actions as indices, and refusing the ones that are no action.

:class:`ActionFormat` (discrete actions) or :class:`BoxCellFormat` (Box actions
read through an :class:`~torchrl_fl.automata.ActionPartition`) is built once
from the env's action spec by :func:`read_action_format`; the transforms that
read actions (:class:`~torchrl_fl.ConstraintMonitor`,
:class:`~torchrl_fl.ActionHistory`) decode through it on the hot path. Both
have the same methods (``indices``, ``rows``, ``checked``, ``explain``).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Binary, Bounded, Categorical, OneHot, Unbounded
from torchrl.data.tensor_specs import MultiCategorical, MultiOneHot

from torchrl_fl.automata import ActionPartition, AlphabetError
from torchrl_fl.constraint import ConstraintError

__all__ = ["ActionFormat", "BoxCellFormat", "read_action_format"]


class ActionFormat:
    """How to turn an env's action entry into action indices ``[*B]``, refusing invalid ones.

    Built by :func:`read_action_format` from the action spec, once, so that the
    hot path does no spec lookups. One-hot actions are decoded with an integer
    matmul against ``arange(A)``, several times faster than ``argmax`` on small
    last dims. An action that is no action of the spec (a categorical index
    outside ``[0, A)``, a one-hot row that is not exactly one 1 and zeros) raises
    a :class:`~torchrl_fl.constraint.ConstraintError` naming the value, the env
    and the valid range: it is never read as another action. :meth:`indices`
    checks with one reduction over the batch; :meth:`rows` (the monitor's path)
    and :meth:`checked` let a gather check on the CPU. With ``wrap_negative``,
    categorical indices in ``[-A, 0)`` are read as ``index + A``, as envs that
    index a Python list or numpy array with the action do (MinAtar, ALE).

    Args:
        num_actions: Number of discrete actions ``A``.
        one_hot: Whether actions are one-hot ``[*B, A]`` (else indices).
        squeeze: Whether categorical actions carry a trailing dim of 1.
        device: Where the one-hot decoding vector lives.
        who: The transform's description, for error messages.
        wrap_negative: Read a categorical index ``i`` in ``[-A, 0)`` as ``i + A``.

    Example:
        >>> fmt = ActionFormat(3, one_hot=True)
        >>> fmt.indices(torch.tensor([[0, 0, 1], [1, 0, 0]]))
        tensor([2, 0])
        >>> try:
        ...     ActionFormat(3, one_hot=False).indices(torch.tensor([0, -1]))
        ... except ConstraintError as error:
        ...     print(error)
        action: invalid action -1 in env (1,); expected an index in [0, 3).
    """

    def __init__(
        self,
        num_actions: int,
        *,
        one_hot: bool,
        squeeze: bool = False,
        device: Any = None,
        who: str = "action",
        wrap_negative: bool = False,
    ) -> None:
        self.num_actions = int(num_actions)
        self.wrap_negative = bool(wrap_negative)
        self.one_hot = one_hot
        self.squeeze = squeeze
        self.who = who
        # one-hot decoding: [index, number of ones] in one matmul
        self.weights = torch.stack(
            [torch.arange(self.num_actions), torch.ones(self.num_actions, dtype=torch.int64)], -1
        ).to(device)
        self._row_weights: dict[int, torch.Tensor] = {}
        self._arange = torch.arange(self.num_actions, device=device)
        self._zero = torch.zeros((), dtype=torch.int64, device=device)  # see checked()

    def indices(self, action: torch.Tensor) -> torch.Tensor:
        """Return the action indices ``[*B]`` (int64).

        Args:
            action: The action entry, one-hot ``[*B, A]`` or categorical.

        Returns:
            The index of each action.

        Raises:
            ConstraintError: If an action is not one of the spec's actions.
        """
        if self.one_hot:
            ints = action if action.dtype == torch.int64 else action.long()
            if ints.device.type == "cpu":
                decoded = ints @ self.weights  # [*B, 2]: index, count of ones
            else:  # CUDA (and MPS) have no int64 matmul: the same sums, elementwise
                decoded = (ints.unsqueeze(-1) * self.weights).sum(-2)
            index, ones = decoded.unbind(-1)
            bad = ones != 1
            if action.dtype != torch.bool:
                bad = bad | (ints < 0).any(-1)
        else:
            index = action.squeeze(-1) if self.squeeze else action
            if index.dtype != torch.int64:
                index = index.long()
            if self.wrap_negative:
                index = torch.where(index < 0, index + self.num_actions, index)
            bad = (index < 0) | (index >= self.num_actions)
        if bool(bad.any()):
            raise self._invalid(action, bad)
        return index

    def rows(self, action: torch.Tensor, offset: torch.Tensor, stride: int) -> torch.Tensor:
        """``index * stride + offset``, where an invalid action gives a row outside the table.

        For a table of ``num_actions * stride`` rows indexed action-major (and
        ``0 <= offset < stride``), a categorical index outside ``[0, A)``, or a
        one-hot row whose number of ones is not 1, lands outside
        ``[0, num_actions * stride)``, so the gather itself refuses it; on the CPU
        no other check is made (:meth:`explain` names the action once the gather
        failed). On other devices, where an out-of-range gather is a device-side
        assert, the actions are checked first, as by :meth:`indices`.

        Args:
            action: The action entry.
            offset: The offset of each row ``[*B]`` (int64), e.g. the DFA state.
            stride: The rows per action.

        Returns:
            The row indices ``[*B]``.
        """
        if offset.device.type != "cpu" or self.wrap_negative:
            return torch.add(offset, self.indices(action), alpha=stride)
        if not self.one_hot:
            index = action.squeeze(-1) if self.squeeze else action
            return torch.add(offset, index, alpha=stride)
        weights = self._row_weights.get(stride)
        if weights is None:
            weights = self._weights(stride)
            self._row_weights[stride] = weights
        if action.dtype == torch.bool and weights[1] is not None:
            # exact in int32 (0/1 entries, sums below 2**31), and about twice as fast
            return offset.add((action.int() @ weights[1]).sub_(self.num_actions * stride))
        ints = action if action.dtype == torch.int64 else action.long()
        return (ints @ weights[0]).add_(offset).sub_(self.num_actions * stride)

    def _weights(self, stride: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``arange(A) * stride + A * stride`` in int64, and in int32 where bool rows fit it."""
        big = self.num_actions * stride
        weights = torch.arange(self.num_actions, device=self.weights.device) * stride + big
        # a bool row sums at most A weights, each below 2 * A * stride
        fits = 2 * self.num_actions * big < 2**31
        return weights, weights.int() if fits else None

    def checked(self, action: torch.Tensor) -> torch.Tensor:
        """The action indices ``[*B]``, as :meth:`indices`, checked by a gather on the CPU.

        Raises:
            ConstraintError: If an action is not one of the spec's actions.
        """
        if self.weights.device.type != "cpu" or self.wrap_negative:
            return self.indices(action)
        if self.one_hot:  # as rows() with stride 1 and no offset
            index = self.rows(action, self._zero, 1)
        else:
            index = action.squeeze(-1) if self.squeeze else action
        try:
            return self._arange.index_select(0, index.reshape(-1)).view(index.shape)
        except IndexError:
            raise self.explain(action) from None

    def explain(self, action: torch.Tensor) -> ConstraintError | None:
        """The error that names the first invalid action, or ``None`` if all are valid."""
        try:
            self.indices(action)
        except ConstraintError as error:
            return error
        return None

    def _invalid(self, action: torch.Tensor, bad: torch.Tensor) -> ConstraintError:
        where = tuple(int(i) for i in bad.nonzero()[0]) if bad.dim() else ()
        if self.one_hot:
            value = action[where].tolist()
            expected = f"a one-hot vector of {self.num_actions} entries (one 1, zeros elsewhere)"
        else:
            value = action[where].item() if not self.squeeze else action[where].squeeze(-1).item()
            low = -self.num_actions if self.wrap_negative else 0
            expected = f"an index in [{low}, {self.num_actions})"
        return ConstraintError(
            f"{self.who}: invalid action {value!r} in env {where}; expected {expected}."
        )


#: Float dtypes whose actions are compared with thresholds in their own dtype;
#: the others (``float16``, ``bfloat16``) are read in float64, which holds them exactly.
_NATIVE = (torch.float32, torch.float64)


def _round_up(thresholds: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Each float64 threshold as the smallest value of ``dtype`` not below it.

    For an action ``x`` of ``dtype``, ``x >= t`` holds exactly when
    ``x >= _round_up(t)``, so comparing in the action's dtype reads the
    threshold as the exact float64 value it is.
    """
    cast = thresholds.to(dtype)
    below = cast.double() < thresholds
    return torch.where(below, torch.nextafter(cast, torch.full_like(cast, torch.inf)), cast)


class BoxCellFormat:
    """How to turn a Box action ``[*B, D]`` into the cells ``[*B]`` of a partition.

    The counterpart of :class:`ActionFormat` for continuous actions, with the
    same methods. A grid's cell is read per read dimension as the number of its
    thresholds at or below the action's value (``torch.bucketize(...,
    right=True)``: a value equal to a threshold is in the upper bin), combined
    by the partition's strides; the thresholds are compared in the action's
    own dtype, rounded up to it, which reads each as its exact float64 value.
    A partition given by a function calls it. An action holding a NaN or an
    infinite value (or a function's cell outside ``[0, C)``) raises a
    :class:`~torchrl_fl.constraint.ConstraintError` naming the value and the
    env: :meth:`indices` checks with one reduction, :meth:`rows` and
    :meth:`checked` let a gather refuse on the CPU (:meth:`explain` names it).

    Args:
        partition: The partition of the env's action space.
        device: Where the thresholds live (the env's device).
        who: The transform's description, for error messages.

    Example:
        >>> from torchrl_fl.automata import ActionPartition
        >>> fmt = BoxCellFormat(ActionPartition.grid({0: [0.0], 1: [-0.5, 0.5]},
        ...                                          [f"c{i}" for i in range(6)]))
        >>> fmt.indices(torch.tensor([[-1.0, 0.5], [0.0, -0.5], [0.3, 0.0]]))
        tensor([2, 4, 4])
        >>> try:
        ...     fmt.indices(torch.tensor([[0.0, 0.0], [float("nan"), 1.0]]))
        ... except ConstraintError as error:
        ...     print(error)
        action: invalid action [nan, 1.0] in env (1,): value nan at component 0; expected \
finite floats (no NaN or infinite value).
    """

    one_hot = False

    def __init__(self, partition: ActionPartition, *, device: Any = None,
                 who: str = "action") -> None:
        self.partition = partition
        self.num_actions = partition.num_cells
        self.who = who
        self.function = partition.function
        dims = list(partition.dims)
        self._dim = dims[0] if len(dims) == 1 else None
        self._dims = torch.tensor(dims, dtype=torch.int64, device=device)
        width = max(partition.bin_counts, default=1) - 1
        # thresholds [n, width], padded with +inf (never at or below a finite value)
        table = torch.full((len(dims), max(width, 1)), torch.inf, dtype=torch.float64)
        for i, d in enumerate(dims):
            values = partition.thresholds[d]
            table[i, : len(values)] = torch.tensor(values, dtype=torch.float64)
        self._table = table.to(device)
        self._bounds = {dtype: _round_up(self._table, dtype) for dtype in _NATIVE}
        if self._dim is not None:
            count = len(partition.thresholds[self._dim])
            self._bounds = {k: v[0, :count].contiguous() for k, v in self._bounds.items()}
        self._strides = torch.tensor(partition.strides, dtype=torch.int64, device=device)
        self._arange = torch.arange(self.num_actions, device=device)
        self._zero = torch.zeros((), dtype=torch.int64, device=device)

    def _cells(self, action: torch.Tensor) -> torch.Tensor:
        """The cells ``[*B]``, unchecked: a NaN reads as some cell, a function's as it says."""
        if self.function is not None:
            return self._function_cells(action)
        if action.dtype not in _NATIVE:
            action = action.double()
        bounds = self._bounds[action.dtype]
        if self._dim is not None:
            return torch.bucketize(action[..., self._dim].contiguous(), bounds, right=True)
        if not len(self._strides):
            return torch.zeros(action.shape[:-1], dtype=torch.int64, device=action.device)
        bins = (action.index_select(-1, self._dims).unsqueeze(-1) >= bounds).sum(-1)
        if self._strides.device.type == "cpu":
            return bins @ self._strides
        return bins.mul(self._strides).sum(-1)  # no integer matmul on CUDA

    def _function_cells(self, action: torch.Tensor) -> torch.Tensor:
        cells = self.function(action)
        if (
            not isinstance(cells, torch.Tensor)
            or cells.shape != action.shape[:-1]
            or cells.dtype.is_floating_point
            or cells.dtype == torch.bool
        ):
            got = (f"{cells.dtype} of shape {tuple(cells.shape)}"
                   if isinstance(cells, torch.Tensor) else type(cells).__name__)
            raise ConstraintError(
                f"{self.who}: the partition's cell function {self.function!r} returned {got}; "
                f"expected an integer tensor of shape {tuple(action.shape[:-1])}."
            )
        return cells if cells.dtype == torch.int64 else cells.long()

    def _bad(self, action: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Where an action is no action: a NaN or infinite value, or a cell out of range.

        ``x - x`` is exactly 0 for every finite ``x`` and NaN for a NaN or an
        infinity, so the sum over the action is NaN exactly where some value is
        not finite (no overflow can reach it); it is cheaper than
        ``isfinite(action).all(-1)``.
        """
        bad = action.sub(action).sum(-1).isnan()
        if self.function is not None:
            bad = bad | (cells < 0) | (cells >= self.num_actions)
        return bad

    def marked_cells(self, action: torch.Tensor) -> torch.Tensor:
        """The cells ``[*B]``, with ``C`` (no cell) where an action is no action.

        A row ``cell * stride + offset`` (``0 <= offset < stride``) of a table
        of ``C * stride`` rows is then outside it exactly where the action is
        invalid, so the gather refuses it on the CPU; on other devices the
        actions are checked first, as by :meth:`indices`. Several tables read
        with the same partition share one reading.
        """
        if self._arange.device.type != "cpu":
            return self.indices(action)
        cells = self._cells(action)
        return cells.masked_fill(self._bad(action, cells), self.num_actions)

    def indices(self, action: torch.Tensor) -> torch.Tensor:
        """Return the cells ``[*B]`` (int64) of the actions ``[*B, D]``.

        Raises:
            ConstraintError: If an action holds a NaN or infinite value, or a
                cell function returns a cell outside ``[0, C)``.
        """
        cells = self._cells(action)
        bad = self._bad(action, cells)
        if bool(bad.any()):
            raise self._invalid(action, cells, bad)
        return cells

    def rows(self, action: torch.Tensor, offset: torch.Tensor, stride: int) -> torch.Tensor:
        """``cell * stride + offset``, where an invalid action gives a row outside the table.

        For a table of ``C * stride`` rows indexed cell-major (and ``0 <= offset
        < stride``), an action that is no action gets the row ``C * stride``,
        so the gather itself refuses it on the CPU; on other devices the
        actions are checked first, as by :meth:`indices`.

        Args:
            action: The actions ``[*B, D]``.
            offset: The offset of each row ``[*B]`` (int64), e.g. the DFA state.
            stride: The rows per cell.

        Returns:
            The row indices ``[*B]``.
        """
        if offset.device.type != "cpu":
            return torch.add(offset, self.indices(action), alpha=stride)
        return torch.add(offset, self.marked_cells(action), alpha=stride)

    def checked(self, action: torch.Tensor) -> torch.Tensor:
        """The cells ``[*B]``, as :meth:`indices`, checked by a gather on the CPU.

        Raises:
            ConstraintError: If an action is no action (see :meth:`indices`).
        """
        if self._arange.device.type != "cpu":
            return self.indices(action)
        index = self.rows(action, self._zero, 1)
        try:
            return self._arange.index_select(0, index.reshape(-1)).view(index.shape)
        except IndexError:
            raise self.explain(action) from None

    explain = ActionFormat.explain  # the error of indices(), or None: the same rule

    def _invalid(self, action: torch.Tensor, cells: torch.Tensor,
                 bad: torch.Tensor) -> ConstraintError:
        where = tuple(int(i) for i in bad.nonzero()[0]) if bad.dim() else ()
        row = action[where]
        nonfinite = ~torch.isfinite(row)
        if bool(nonfinite.any()):
            component = int(nonfinite.nonzero()[0, 0])
            return ConstraintError(
                f"{self.who}: invalid action {row.tolist()!r} in env {where}: value "
                f"{row[component].item()!r} at component {component}; expected finite floats "
                "(no NaN or infinite value)."
            )
        return ConstraintError(
            f"{self.who}: the partition's cell function {self.function!r} returned cell "
            f"{int(cells[where])} for the action {row.tolist()!r} in env {where}; expected a "
            f"cell in [0, {self.num_actions})."
        )


def read_action_format(
    env: Any, action_key: NestedKey, num_actions: int | None, who: str,
    wrap_negative: bool = False, *, partition: ActionPartition | None = None,
) -> ActionFormat | BoxCellFormat:
    """Check ``env``'s action spec at ``action_key`` and describe its encoding.

    Args:
        env: The parent env of the transform.
        action_key: Where the action is.
        num_actions: The number of actions the transform expects (``None``:
            accept any).
        who: The transform's description, for error messages.
        wrap_negative: See :class:`ActionFormat` (categorical actions only).
        partition: The partition of a Box action space into cells (the
            alphabet of a constraint over continuous actions); ``None`` for a
            discrete action space.

    Returns:
        The :class:`ActionFormat` of the env's discrete actions, or the
        :class:`BoxCellFormat` of its Box actions under ``partition``.

    Raises:
        ConstraintError: If the action key is missing; without ``partition``,
            if the action space is not a single discrete space or its size is
            not ``num_actions``; with it, if the action space is not a float
            Box ``[*B, D]`` (``Bounded`` or ``Unbounded``) or the partition
            does not fit its size and bounds (a threshold outside them, a read
            dimension beyond ``D``).
    """
    full_action_spec = env.full_action_spec
    keys = list(full_action_spec.keys(True, True))
    if unravel_key(action_key) not in keys:
        raise ConstraintError(
            f"{who}: the action key {action_key!r} is not in the env's action spec; "
            f"expected one of {keys}. Pass action_key=... to the transform."
        )
    spec = full_action_spec[action_key]
    box = isinstance(spec, (Bounded, Unbounded)) and spec.dtype.is_floating_point
    if partition is not None:
        if wrap_negative:
            raise ConstraintError(
                f"{who}: wrap_negative_actions applies to categorical actions; the constraint's "
                "alphabet is an ActionPartition of a Box action space. Drop it."
            )
        return _box_format(env, spec, action_key, partition, box, who)
    if box:
        raise ConstraintError(
            f"{who}: the action spec at {action_key!r} must be a single discrete space "
            "(OneHot or Categorical) for a discrete alphabet; got a continuous Box "
            f"({type(spec).__name__} of shape {tuple(spec.shape)}). For Box actions, give "
            "the constraint an ActionPartition of the Box as its alphabet (e.g. "
            "ActionPartition.sign(0)), and ActionHistory(partition=...)."
        )
    if isinstance(spec, (MultiOneHot, MultiCategorical, Binary)) or not isinstance(
        spec, (OneHot, Categorical)
    ):
        raise ConstraintError(
            f"{who}: the action spec at {action_key!r} must be a single discrete space "
            f"(OneHot or Categorical); got {type(spec).__name__}."
        )
    n = int(spec.space.n)
    if num_actions is not None and n != num_actions:
        raise ConstraintError(
            f"{who}: the env has {n} actions at {action_key!r} but the constraint's "
            f"alphabet has {num_actions}; expected an alphabet with one symbol per action."
        )
    batch_ndim = len(env.batch_size)
    if isinstance(spec, OneHot):
        return ActionFormat(n, one_hot=True, device=env.device, who=who)
    squeeze = len(spec.shape) == batch_ndim + 1 and spec.shape[-1] == 1
    return ActionFormat(n, one_hot=False, squeeze=squeeze, device=env.device, who=who,
                        wrap_negative=wrap_negative)


def _box_format(env: Any, spec: Any, action_key: NestedKey, partition: ActionPartition,
                box: bool, who: str) -> BoxCellFormat:
    """The :class:`BoxCellFormat` of a Box spec, once the partition is checked against it."""
    if not box:
        raise ConstraintError(
            f"{who}: the constraint's alphabet is an ActionPartition of a Box action space, "
            f"but the action spec at {action_key!r} is {type(spec).__name__} "
            f"(dtype {spec.dtype}); expected a float Bounded or Unbounded spec of shape "
            "[*B, D]. Give a discrete action space an ActionAlphabet."
        )
    batch_ndim = len(env.batch_size)
    if len(spec.shape) != batch_ndim + 1:
        raise ConstraintError(
            f"{who}: the Box action spec at {action_key!r} has shape {tuple(spec.shape)} for "
            f"the env's batch {tuple(env.batch_size)}; expected [*batch, D], one action "
            "vector per env."
        )
    if partition.has_geometry:
        low, high = spec.space.low, spec.space.high
        where = f"{who}: the action spec at {action_key!r}"
        try:
            partition.check_space(low.detach().cpu().double().numpy(),
                                  high.detach().cpu().double().numpy(), where)
        except AlphabetError as error:
            raise ConstraintError(str(error)) from None
    elif partition.action_dim is not None and spec.shape[-1] != partition.action_dim:
        raise ConstraintError(
            f"{who}: the Box action spec at {action_key!r} has {spec.shape[-1]} components; "
            f"expected action_dim={partition.action_dim}, the partition's declared size."
        )
    return BoxCellFormat(partition, device=env.device, who=who)
