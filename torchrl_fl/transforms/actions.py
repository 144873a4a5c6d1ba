"""Reading an env's discrete actions as indices, and refusing the ones that are no action.

:class:`ActionFormat` is built once from the env's action spec by
:func:`read_action_format`; the transforms that read actions
(:class:`~torchrl_fl.ConstraintMonitor`, :class:`~torchrl_fl.ActionHistory`)
decode through it on the hot path.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Binary, Categorical, OneHot
from torchrl.data.tensor_specs import MultiCategorical, MultiOneHot

from torchrl_fl.constraint import ConstraintError

__all__ = ["ActionFormat", "read_action_format"]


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
            decoded = ints @ self.weights  # [*B, 2]: index, count of ones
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


def read_action_format(
    env: Any, action_key: NestedKey, num_actions: int | None, who: str,
    wrap_negative: bool = False,
) -> ActionFormat:
    """Check ``env``'s action spec at ``action_key`` and describe its encoding.

    Args:
        env: The parent env of the transform.
        action_key: Where the action is.
        num_actions: The number of actions the transform expects (``None``:
            accept any).
        who: The transform's description, for error messages.
        wrap_negative: See :class:`ActionFormat` (categorical actions only).

    Returns:
        The :class:`ActionFormat` of the env's actions.

    Raises:
        ConstraintError: If the action key is missing, the action space is not a
            single discrete space, or its size is not ``num_actions``.
    """
    full_action_spec = env.full_action_spec
    keys = list(full_action_spec.keys(True, True))
    if unravel_key(action_key) not in keys:
        raise ConstraintError(
            f"{who}: the action key {action_key!r} is not in the env's action spec; "
            f"expected one of {keys}. Pass action_key=... to the transform."
        )
    spec = full_action_spec[action_key]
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
