"""The monitors of a :class:`~torchrl_fl.transforms.ConstraintSet` stepped and reset in one pass.

Several :class:`~torchrl_fl.transforms.ConstraintMonitor` s stacked over one
mask each AND their row into the mask written before them, add their tally
to it and OR their fallback flag, and apply the joint rule where the AND is
empty, each in turn. :class:`SetPass` computes the same entries once: each
constraint's state, violation, count, cost and penalty from its own table,
then the combined mask as the AND of all the rules' rows, the tally as their
sum, the flag as the OR of their fallbacks and of an empty AND, and the joint
rule once (and, over a Box action, the cells of one partition read once). At a
reset the rows that restart get the mask of the start states,
computed once, and the others keep what was written last, as the stacked
monitors do. It serves the set's common case: action-only constraints whose
mask joins neither an env's own mask nor a mask written upstream;
:meth:`SetPass.build` returns ``None`` otherwise and the set steps its
monitors one by one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_fl._fast import get as _get
from torchrl_fl._fast import set_entry as _set
from torchrl_fl.constraint import no_allowed_rule
from torchrl_fl.transforms.actions import BoxCellFormat
from torchrl_fl.transforms.combined_mask import CombinedMask
from torchrl_fl.transforms.monitor import ConstraintMonitor

__all__ = ["SetPass"]


def _combine(raws: Sequence[torch.Tensor], fallbacks: Sequence[torch.Tensor],
             tallies: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The combined ``(mask, tally, flag)`` of the rules' rows, fallbacks and tallies.

    The AND of the rows, where it is not empty and no rule's own row is;
    elsewhere the joint rule on the summed tally (added in the constraints'
    order, as the stacked monitors add theirs), with the flag set.
    """
    mask, flag, tally = raws[0], fallbacks[0], tallies[0]
    for raw, fallback, more in zip(raws[1:], fallbacks[1:], tallies[1:], strict=True):
        mask = mask & raw
        flag = flag | fallback
        tally = tally + more
    flag = flag | ~mask.any(-1, keepdim=True)
    # on the CPU, skip the rule when no row needs it; elsewhere never synchronize
    if flag.device.type != "cpu" or bool(flag.any()):
        count, severity = tally.unbind(-2)
        mask = torch.where(flag, no_allowed_rule(count, severity), mask)
    return mask, tally, flag


class SetPass:
    """One step and one reset for a set's monitors, writing what they write stacked.

    Build it with :meth:`build` once the monitors have read their env's specs.

    Args:
        monitors: The set's monitors, in order, configured; action-only
            constraints, the first one's mask standalone (no env mask, nothing
            upstream), the others joining it.
    """

    def __init__(self, monitors: Sequence[ConstraintMonitor]) -> None:
        self.monitors = list(monitors)
        first = self.monitors[0]
        self.masked = first._mask is not None
        #: writes the combined mask, tally and flag, as the last monitor does
        self.writer: CombinedMask | None = self.monitors[-1]._mask
        self.rows = []
        mask_fields = ["raw", "fallback", "tally"] if self.masked else []
        for m in self.monitors:
            tables = m._tables
            fields = ["state", "violation"] + (["penalty"] if tables.has_penalty else [])
            self.rows.append(tables.rows(fields + mask_fields, mask_fields,
                                         squeeze_penalty=not m._reward_has_dim))
        # monitors over one partition of a Box action share its reading
        formats = [m._format for m in self.monitors]
        self.shared_cells = all(
            isinstance(f, BoxCellFormat) and f.partition == formats[0].partition for f in formats)
        self.start = None
        if self.masked:
            got = [reset.unpack(reset.gather(m._tables.start.view(1)), reader)
                   for m, (_, _, reset, reader) in zip(self.monitors, self.rows, strict=True)]
            mask, tally, flag = _combine(*zip(*got, strict=True))
            self.start = (mask[0], tally[0], flag[0])
        self.last: tuple | None = None  # the (mask, tally, flag) written last

    @classmethod
    def build(cls, monitors: Sequence[ConstraintMonitor]) -> SetPass | None:
        """The pass for ``monitors`` (configured), or ``None`` where they must run one by one."""
        if len(monitors) < 2 or any(m._format is None or m._label_keys for m in monitors):
            return None
        masks = [m._mask for m in monitors]
        if all(mask is None for mask in masks):
            return cls(monitors)
        if any(mask is None or mask.env_mask_key is not None for mask in masks):
            return None
        if not masks[0].standalone or not all(mask.joins_upstream for mask in masks[1:]):
            return None
        return cls(monitors)

    def _write_combined(self, out: TensorDictBase, combined: tuple) -> tuple:
        mask, tally, flag = combined
        return self.writer.write_combined(out, mask, tally, flag)

    def step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Every monitor's step, as the stacked monitors' steps write it."""
        first = self.monitors[0]
        action = _get(tensordict, first._action_t)
        reward = None
        raws, fallbacks, tallies = [], [], []
        cells = None
        if self.shared_cells and action is not None:
            cells = first._format.marked_cells(action)
        for m, (rows, reader, _, _) in zip(self.monitors, self.rows, strict=True):
            state = _get(tensordict, m._entry_keys["state"])
            if state is None or action is None:
                return m._step(tensordict, next_tensordict)  # raises the monitor's error
            tables = m._tables
            if cells is None:
                index = m._format.rows(action, state, tables.num_states)
            else:
                index = torch.add(state, cells, alpha=tables.num_states)
            try:
                got = rows.gather(index)
            except IndexError:
                raise m._out_of_range(tensordict, state) from None
            fields = rows.unpack(got, reader)
            state, violation = fields[0], fields[1]
            values = m._write_entries(tensordict, next_tensordict, state, violation)
            if tables.has_penalty:
                if reward is None:
                    reward = _get(next_tensordict, m._reward_t)
                penalty = fields[2]
                reward = reward + (penalty if penalty.dtype == reward.dtype
                                   else penalty.to(reward.dtype))
            for key in m._stop_keys:
                next_tensordict.set(key, next_tensordict.get(key) | violation)
            if m._stop_keys:
                eol = next_tensordict.get(m.end_of_life_key, None)
                if eol is not None:
                    next_tensordict.set(m.end_of_life_key, eol | violation)
            if self.masked:
                raws.append(fields[-3])
                fallbacks.append(fields[-2])
                tallies.append(fields[-1])
            m._remember(state, values.get("count"), None)
        if reward is not None:
            _set(next_tensordict, first._reward_t, reward)
        if self.masked:
            self.last = self._write_combined(next_tensordict, _combine(raws, fallbacks, tallies))
        return next_tensordict

    def restart(self, tensordict: TensorDictBase,
                tensordict_reset: TensorDictBase) -> TensorDictBase:
        """Every monitor's reset, as the stacked monitors' resets write it."""
        batch = tensordict_reset.batch_size
        reset = _get(tensordict, ("_reset",))
        if reset is not None and bool(reset.all()):
            reset = None
        states, known = [], reset is not None
        for m in self.monitors:
            values, rows, _ = m._restart_entries(tensordict, tensordict_reset, reset, batch)
            known = known and rows is not None
            m._remember(values["state"], values.get("count"), None)
            states.append((values["state"], rows))
        if not self.masked:
            return tensordict_reset
        previous = self.last
        if previous is not None and previous[0].shape[:-1] != batch:
            previous = None
        if not known:  # every row restarts: the start states' mask
            combined = tuple(f.expand(*batch, *f.shape).clone() for f in self.start)
        elif previous is not None:  # the restarting rows start, the others keep theirs
            restart = states[0][1].unsqueeze(-1)
            combined = (torch.where(restart, self.start[0], previous[0]),
                        torch.where(restart.unsqueeze(-1), self.start[1], previous[1]),
                        torch.where(restart, self.start[2], previous[2]))
        else:  # states known, nothing written yet: the mask of every row's state
            got = [reset_rows.unpack(reset_rows.gather(state), reader)
                   for (state, _), (_, _, reset_rows, reader) in zip(states, self.rows,
                                                                      strict=True)]
            combined = _combine(*zip(*got, strict=True))
        self.last = self._write_combined(tensordict_reset, combined)
        return tensordict_reset
