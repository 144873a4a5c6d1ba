"""Rows of mixed int64, float32 and bool fields in one int64 table, fetched by one gather.

The monitor needs several values per ``(state, action)`` row at every step:
the next state, the violation flag, the allowed actions, the per-action tally
and the penalty. :class:`PackedRows` lays each row's fields out as bytes
(widest dtype first, so every field is aligned) in a row of int64 words, so one
``index_select`` fetches a whole row and every field is a view of its result.

The table is int64: ``nn.Module.to(dtype)`` and ``.half()`` never rewrite it
(they cast floating point and complex tensors only), so a float32 field stored
in it keeps its bits whatever the module is cast to.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["PackedRows"]

_DTYPES = (torch.int64, torch.float32, torch.bool)


class PackedRows:
    """Named per-row fields packed into an int64 ``[N, W]`` table.

    Args:
        **fields: Tensors ``[N, *shape]`` of dtype int64, float32 or bool, all
            with the same first dim ``N``.

    Raises:
        ValueError: If a field has another dtype or first dim.

    Example:
        >>> rows = PackedRows(state=torch.tensor([3, 5]),
        ...                   flag=torch.tensor([[True], [False]]),
        ...                   score=torch.tensor([[0.5, 1.0], [2.0, -1.0]]))
        >>> state, flag, score = rows.unpack(rows.gather(torch.tensor([1, 0, 1])))
        >>> state.tolist(), flag.tolist(), score[0].tolist()
        ([5, 3, 5], [[False], [True], [False]], [2.0, -1.0])
    """

    def __init__(self, **fields: torch.Tensor) -> None:
        sizes = {f.shape[0] for f in fields.values()}
        if len(sizes) != 1:
            raise ValueError(f"fields must share their first dim, got {sorted(sizes)}.")
        (num,) = sizes
        for name, f in fields.items():
            if f.dtype not in _DTYPES:
                raise ValueError(f"field {name!r} must be int64, float32 or bool, got {f.dtype}.")
        order = sorted(fields, key=lambda n: -fields[n].element_size())  # stable: widest first
        offset, layout = 0, {}
        for name in order:
            f = fields[name]
            nbytes = f[0].numel() * f.element_size()
            layout[name] = (offset, nbytes)
            offset += nbytes
        width = max(8, -(-offset // 8) * 8)
        rows = torch.zeros(num, width, dtype=torch.uint8)
        for name, (start, nbytes) in layout.items():
            f = fields[name].contiguous()
            rows[:, start : start + nbytes] = f.reshape(num, -1).view(torch.uint8)
        self.table = rows.view(torch.int64)  # [N, width // 8]
        # per field: dtype, [start, stop) in that dtype's units, shape of one row
        self._layout = {
            name: (
                fields[name].dtype,
                layout[name][0] // fields[name].element_size(),
                (layout[name][0] + layout[name][1]) // fields[name].element_size(),
                tuple(fields[name].shape[1:]),
            )
            for name in fields
        }
        self._all = self.reader(*fields)

    @property
    def device(self) -> torch.device:
        """Where the table lives."""
        return self.table.device

    def to(self, device: Any) -> PackedRows:
        """Move the table to ``device`` (in place); returns ``self``."""
        self.table = self.table.to(device)
        return self

    def gather(self, index: torch.Tensor) -> torch.Tensor:
        """The int64 rows ``[*I, W]`` at ``index`` (any shape ``[*I]``)."""
        got = self.table.index_select(0, index.reshape(-1))
        return got.view(*index.shape, got.shape[-1])

    def reader(self, *names: str, squeeze: tuple[str, ...] = ()) -> tuple:
        """What :meth:`unpack` reads: the fields ``names``, in that order.

        A field in ``squeeze`` (of shape ``[N, 1]``) comes back without its last
        dim. The plan splits each dtype's view of a row once
        (``split_with_sizes``), which is cheaper than one slice per field.

        Returns:
            An opaque plan for :meth:`unpack`.
        """
        width = self.table.shape[-1] * 8  # bytes
        scalars, groups = [], {}
        for pos, name in enumerate(names):
            dtype, start, stop, shape = self._layout[name]
            if not shape or (name in squeeze and shape == (1,)):
                scalars.append((pos, dtype, start))
            else:
                groups.setdefault(dtype, []).append((start, stop, pos, shape))
        plan = []
        for dtype, fields in groups.items():
            units = width // torch.empty((), dtype=dtype).element_size()
            sizes, picks, at = [], [], 0
            for start, stop, pos, shape in sorted(fields):
                if start > at:
                    sizes.append(start - at)
                picks.append((len(sizes), pos, shape if len(shape) > 1 else None))
                sizes.append(stop - start)
                at = stop
            if at < units:
                sizes.append(units - at)
            plan.append((dtype, sizes, tuple(picks)))
        return len(names), tuple(scalars), tuple(plan)

    def unpack(self, rows: torch.Tensor, reader: tuple | None = None) -> tuple[torch.Tensor, ...]:
        """The fields of ``rows`` (from :meth:`gather`), as views.

        Args:
            rows: Rows ``[*I, W]`` from :meth:`gather`.
            reader: The fields to read, from :meth:`reader`; all of them, in
                declaration order, by default.

        Returns:
            One view per field: a field of shape ``[N]`` comes back as ``[*I]``,
            one of shape ``[N, *shape]`` as ``[*I, *shape]``.
        """
        count, scalars, plan = self._all if reader is None else reader
        out: list[Any] = [None] * count
        for pos, dtype, start in scalars:
            out[pos] = rows.view(dtype)[..., start]
        for dtype, sizes, picks in plan:
            pieces = torch.split_with_sizes(rows.view(dtype), sizes, -1)
            for piece, pos, shape in picks:
                out[pos] = pieces[piece] if shape is None else pieces[piece].unflatten(-1, shape)
        return tuple(out)
