"""The combined action mask that constraint monitors write, and its joint rule.

Each :class:`~torchrl_fl.transforms.ConstraintMonitor` writes the mask of the
actions allowed next. Several monitors over one mask key combine: each ANDs its
own rule's row into the mask found in the tensordict (written by the monitors
before it) and the env's own mask, if any; where that AND is empty, the
no-allowed rule (:func:`~torchrl_fl.constraint.no_allowed_rule`: fewest
violating constraints, then least severe, among the actions the env allows)
chooses from the *tally*, the per-action count and severity summed over the
monitors, and a flag says so. :class:`CombinedMask` is that step, for one
monitor.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from torchrl_fl._fast import get as _get
from torchrl_fl._fast import set_entries as _set_group
from torchrl_fl._fast import set_entry as _set
from torchrl_fl.constraint import ConstraintError, no_allowed_rule

__all__ = ["CombinedMask"]


class CombinedMask:
    """Writes one monitor's share of the combined mask, tally and flag.

    Args:
        owner: How errors name the monitor (``"ConstraintMonitor('c')"``).
        mask_key: The combined mask's key, as a tuple.
        tally_key: The tally's key, as a tuple.
        flag_key: The fallback flag's key, as a tuple.
        env_mask_key: The env's own mask's key, as a tuple, or ``None``.

    The monitor sets, once the specs are read (:meth:`configure`), whether a
    mask from monitors upstream is there to join and whether the tally is
    written.

    Example:
        >>> from tensordict import TensorDict
        >>> combined = CombinedMask("m", ("mask",), ("tally",), ("flag",), None)
        >>> combined.configure(joins_upstream=True, writes_tally=True)
        >>> out = TensorDict({"mask": torch.tensor([[True, False]]),
        ...                   "tally": torch.tensor([[[0.0, 1.0], [0.0, 5.0]]]),
        ...                   "flag": torch.tensor([[False]])}, [1])
        >>> own_raw = torch.tensor([[False, True]])  # this monitor allows the other action
        >>> own_tally = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
        >>> mask, tally, flag = combined.write(out, (own_raw, torch.tensor([[False]]), own_tally))
        >>> mask.tolist(), flag.tolist()  # each action violates one: the least severe
        ([[True, False]], [[True]])
    """

    def __init__(self, owner: str, mask_key: tuple[str, ...], tally_key: tuple[str, ...],
                 flag_key: tuple[str, ...], env_mask_key: tuple[str, ...] | None) -> None:
        self.owner = owner
        self.mask_key, self.tally_key, self.flag_key = mask_key, tally_key, flag_key
        self.env_mask_key = env_mask_key
        self._tally_beside_flag = tally_key[:-1] == flag_key[:-1]
        self.configure(joins_upstream=False, writes_tally=False)

    def configure(self, *, joins_upstream: bool, writes_tally: bool) -> None:
        """Whether a mask upstream is joined, and whether the tally is written.

        Sets :attr:`joins_upstream`, :attr:`writes_tally`, :attr:`standalone`
        (the monitor's own mask is the combined mask: nothing to AND it with)
        and :attr:`reads_tally` (the monitor's rows must hold the tally, to
        write it or for the joint rule).
        """
        self.joins_upstream = joins_upstream
        self.writes_tally = writes_tally
        self.standalone = not joins_upstream and self.env_mask_key is None
        self.reads_tally = writes_tally or not self.standalone

    def write(self, out: TensorDictBase, own: tuple) -> tuple:
        """Write the combined mask, tally and flag into ``out`` (reset output or ``next``).

        Args:
            out: Where the monitors upstream wrote theirs, and the env its mask.
            own: This monitor's ``(mask, fallback, tally)``: when standalone,
                its mask (the rule already applied to its own empty rows),
                otherwise the raw row of its rule; whether that row is empty;
                and its tally (absent when standalone and not written).

        Returns:
            The written ``(mask, tally, flag)`` (``tally`` is ``None`` when not
            written).
        """
        mask, flag = own[0], own[1]
        tally = own[2] if len(own) > 2 else None
        if not self.standalone:
            if self.joins_upstream:
                upstream = _get(out, self.mask_key)
                if upstream is not None:
                    mask = mask & upstream
                    up_tally = _get(out, self.tally_key)
                    if up_tally is not None:
                        tally = tally + up_tally
                    up_flag = _get(out, self.flag_key)
                    if up_flag is not None:
                        flag = flag | up_flag
            if self.env_mask_key is not None:
                mask, tally = self._and_env_mask(out, mask, tally)
            flag = flag | ~mask.any(-1, keepdim=True)
            # on the CPU, skip the rule when no row needs it; elsewhere never synchronize
            if flag.device.type != "cpu" or bool(flag.any()):
                count, severity = tally.unbind(-2)
                mask = torch.where(flag, no_allowed_rule(count, severity), mask)
        return self.write_combined(out, mask, tally, flag)

    def write_combined(self, out: TensorDictBase, mask: torch.Tensor, tally: torch.Tensor | None,
                       flag: torch.Tensor) -> tuple:
        """Write a combined ``mask``, ``tally`` (if written) and ``flag`` into ``out``, as they are.

        Returns:
            The written ``(mask, tally, flag)`` (``tally`` is ``None`` when not
            written).
        """
        _set(out, self.mask_key, mask)
        if not self.writes_tally:
            tally = None
            _set(out, self.flag_key, flag)
        elif self._tally_beside_flag:
            _set_group(out, self.tally_key[:-1], {self.tally_key[-1]: tally,
                                                  self.flag_key[-1]: flag})
        else:
            _set(out, self.tally_key, tally)
            _set(out, self.flag_key, flag)
        return mask, tally, flag

    def _and_env_mask(self, out: TensorDictBase, mask: torch.Tensor,
                      tally: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """AND the env's own mask in; its forbidden actions count ``inf`` in the tally."""
        env_mask = _get(out, self.env_mask_key)
        if env_mask is None:
            raise ConstraintError(
                f"{self.owner}: the env's mask {self.env_mask_key!r} is missing from "
                "its output; expected the key the env declares (env_mask_key)."
            )
        if env_mask.dtype != torch.bool:
            env_mask = env_mask.bool()
        count, severity = tally.unbind(-2)
        tally = torch.stack([count.masked_fill(~env_mask, math.inf), severity], -2)
        return mask & env_mask, tally

    def keep_rows(self, out: TensorDictBase, reset: torch.Tensor, fresh: tuple,
                  previous: tuple) -> tuple:
        """Fresh ``(mask, tally, flag)`` where the env resets, ``previous`` elsewhere; written."""
        mask_reset = reset.unsqueeze(-1)
        mask = torch.where(mask_reset, fresh[0], previous[0])
        tally = fresh[1]
        if tally is not None and previous[1] is not None:
            tally = torch.where(mask_reset.unsqueeze(-1), tally, previous[1])
        flag = torch.where(mask_reset, fresh[2], previous[2])
        _set(out, self.mask_key, mask)
        if tally is not None:
            _set(out, self.tally_key, tally)
        _set(out, self.flag_key, flag)
        return mask, tally, flag
