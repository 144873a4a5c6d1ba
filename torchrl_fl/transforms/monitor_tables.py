"""The constraint monitor's lookup tables, built once from a constraint.

:class:`MonitorTables` holds one packed row per ``(state, letter)`` for a step
and one per state (and labels) for a reset, in the layout of
:class:`~torchrl_fl.transforms._rows.PackedRows`, so that the
:class:`~torchrl_fl.transforms.ConstraintMonitor` fetches everything a step
needs with one gather. Which fields the rows hold depends on what the monitor
writes (see :meth:`MonitorTables.pack`), so that a gather fetches no more bytes
than the step uses.
"""

from __future__ import annotations

from typing import Any

import torch

from torchrl_fl.constraint import Constraint, no_allowed_rule
from torchrl_fl.transforms._rows import PackedRows
from torchrl_fl.transforms.labels import minterm_table

__all__ = ["MonitorTables"]

#: A state-conditioned step row holds the mask of the labels in ``next`` too
#: (one gather a step) while the step table has at most this many rows.
MAX_FOLDED_ROWS = 2**15


class MonitorTables:
    """A constraint's step and reset rows, with the mask fields the monitor reads.

    Step row ``a * Q + q`` (action-major, so that an invalid action falls
    outside the table) holds the state to store after the step (the start
    state after a violation in ``"partial"`` mode), the violation flag, the
    penalty, and, for that stored state, the mask fields: the rule's raw row
    (``"raw"``), whether it is empty (``"fallback"``), the mask of this
    constraint alone (``"mask"``: the no-allowed rule where the raw row is
    empty) and the tally (``"tally"``: per next action, whether it violates and
    its severity). Reset row ``q`` holds the mask fields for state ``q``.

    A state-conditioned constraint indexes its rows by the labels' minterm
    too: folded (``folded``, while small enough), step row
    ``((a * M + m) * M + m') * Q + q`` also holds the mask for the labels
    ``m'`` of ``next``; otherwise step row ``(a * M + m) * Q + q`` and the mask
    is read from reset row ``q * M + m'``.

    Args:
        constraint: The constraint.
        lookahead: Whether the raw row is the lookahead table (else one-step).

    Example:
        >>> from torchrl_fl import Constraint
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> tables = MonitorTables(c, lookahead=True)
        >>> tables.pack(["mask", "fallback"], with_penalty=False, squeeze_penalty=False)
        >>> state, violation, mask, fallback = tables.step_rows.unpack(
        ...     tables.step_rows.gather(torch.tensor([0 * 3 + 1])), tables.step_reader)
        >>> state.tolist(), violation.tolist(), mask.tolist()
        ([0], [[True]], [[True, True]])
    """

    def __init__(self, constraint: Constraint, lookahead: bool) -> None:
        c = constraint
        q, a, m = c.num_states, c.num_actions, c.num_labels
        self.folded = c.is_state_conditioned and a * m * m * q <= MAX_FOLDED_ROWS
        if c.is_state_conditioned:
            nxt = c.transition_table.permute(2, 1, 0)  # [A, M, Q]
            viol = c.violation_table.permute(2, 1, 0)
            if self.folded:
                nxt = nxt.unsqueeze(2).expand(a, m, m, q)
                viol = viol.unsqueeze(2).expand(a, m, m, q)
            nxt, viol = nxt.reshape(-1), viol.reshape(-1)
            raw = c.allowed_table(lookahead, fallback=False).reshape(q * m, a)
            tally = torch.stack([c.violation_table.float(), c.severity_table], 2).reshape(
                q * m, 2, a
            )
        else:
            nxt = c.transition_table.t().reshape(-1)
            viol = c.violation_table.t().reshape(-1)
            raw = c.allowed_table(lookahead, fallback=False)  # [Q, A], rows may be empty
            tally = torch.stack([c.violation_table.float(), c.severity_table], 1)  # [Q, 2, A]
        stored = torch.where(viol, c.start, nxt) if c.reset == "partial" else nxt
        empty = ~raw.any(-1, keepdim=True)  # [Q, 1]: the rule's row is empty
        count, severity = tally.unbind(-2)
        mask = torch.where(empty, no_allowed_rule(count, severity), raw)  # this constraint alone
        penalty = c.penalty_table.index_select(0, nxt).unsqueeze(-1)
        self._step_fields = {"state": stored, "violation": viol.unsqueeze(-1), "penalty": penalty}
        if not c.is_state_conditioned or self.folded:  # the mask fields, in the step row
            rows = stored
            if self.folded:  # mask row stored * M + m' (m' cycles fastest but for q)
                labels_next = torch.arange(m).reshape(1, 1, m, 1).expand(a, m, m, q)
                rows = stored * m + labels_next.reshape(-1)
            self._step_fields.update({
                "mask": mask.index_select(0, rows), "raw": raw.index_select(0, rows),
                "fallback": empty.index_select(0, rows), "tally": tally.index_select(0, rows),
            })
        self._reset_fields = {"mask": mask, "raw": raw, "fallback": empty, "tally": tally}
        self.step_has_mask = not c.is_state_conditioned or self.folded
        self.num_labels, self.num_states, self.num_actions = m, q, a
        k = len(c.used_propositions)
        #: labels code -> minterm index; None where every code is a minterm (the identity)
        self.label_lut = None if len(c.minterms) == 2**k else minterm_table(c.minterms)
        self.start = torch.tensor(c.start, dtype=torch.int64)
        self.has_penalty = bool(penalty.any())
        self.step_rows: PackedRows | None = None
        self.reset_rows: PackedRows | None = None
        self.step_reader: tuple = ()
        self.reset_reader: tuple = ()

    @property
    def device(self) -> torch.device:
        """Where the tables live."""
        return self.start.device

    def pack(self, mask_fields: list[str] | None, *, with_penalty: bool,
             squeeze_penalty: bool) -> None:
        """Pack the rows a step and a reset gather, on the tables' device.

        Args:
            mask_fields: The mask fields to read (``"mask"`` or ``"raw"``,
                ``"fallback"``, optionally ``"tally"``), in that order; ``None``
                for none (no mask is written).
            with_penalty: Whether the step rows hold the penalty.
            squeeze_penalty: Whether the penalty comes back ``[*B]`` (a reward
                without a trailing dim) rather than ``[*B, 1]``.
        """
        fields = ["state", "violation"]
        own = mask_fields or []
        if own and self.step_has_mask:
            fields += own
        if with_penalty:
            fields.append("penalty")
        device = self.device
        self.step_rows = PackedRows(**{f: self._step_fields[f] for f in fields}).to(device)
        self.step_reader = self.step_rows.reader(
            *fields, squeeze=("penalty",) if squeeze_penalty else ())
        self.reset_rows = PackedRows(**{f: self._reset_fields[f] for f in own}) if own else None
        if self.reset_rows is not None:
            self.reset_rows.to(device)
            self.reset_reader = self.reset_rows.reader(*own)

    def rows(self, step_fields: list[str], reset_fields: list[str], *,
             squeeze_penalty: bool) -> tuple[PackedRows, tuple, PackedRows | None, tuple]:
        """Step and reset rows with the given fields, on the tables' device, and their readers.

        As :meth:`pack` builds :attr:`step_rows` and :attr:`reset_rows`, for a
        caller that reads other fields (a :class:`~torchrl_fl.transforms.ConstraintSet`
        reads every constraint's raw row, fallback and tally); the reset rows are
        ``None`` when ``reset_fields`` is empty. Only an action-only constraint's
        step rows hold mask fields (see :attr:`step_has_mask`).
        """
        device = self.device
        step = PackedRows(**{f: self._step_fields[f] for f in step_fields}).to(device)
        step_reader = step.reader(*step_fields,
                                  squeeze=("penalty",) if squeeze_penalty else ())
        if not reset_fields:
            return step, step_reader, None, ()
        reset = PackedRows(**{f: self._reset_fields[f] for f in reset_fields}).to(device)
        return step, step_reader, reset, reset.reader(*reset_fields)

    def to(self, device: Any) -> MonitorTables:
        """Move every table to ``device`` (in place); returns ``self``."""
        self.start = self.start.to(device)
        if self.label_lut is not None:
            self.label_lut = self.label_lut.to(device)
        for rows in (self.step_rows, self.reset_rows):
            if rows is not None:
                rows.to(device)
        return self
