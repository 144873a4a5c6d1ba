"""Action partitions: symbols for continuous (Box) actions.

An :class:`ActionPartition` is an :class:`~torchrl_fl.automata.ActionAlphabet`
whose "actions" are the *cells* of a partition of a Box action space. Most
partitions are axis-aligned grids: per read dimension ``d``, sorted thresholds
``t_1 < ... < t_k`` cut the real line into the ``k + 1`` bins
``(-inf, t_1), [t_1, t_2), ..., [t_k, +inf)``. **A value equal to a threshold
belongs to the upper bin**, so zero torque is in the positive cell of a sign
partition. The cells are the product of the read dimensions' bins in row-major
order over the dimensions in increasing order (cell index =
``sum(bin_d * stride_d)``, the last read dimension varying fastest); the
dimensions no threshold reads are free. Each cell has a symbol, and several
cells may share one, as several discrete actions may.

So a constraint over a partition is a constraint over its cells: every table
built from an alphabet (transitions, masks over cells, lookahead, the product
game, labels) works unchanged.

Example:
    >>> import numpy as np
    >>> sign = ActionPartition.sign(0, negative="m", positive="p")
    >>> sign.action_symbols
    ('m', 'p')
    >>> sign.cell_of(np.array([[-0.5, 3.0], [0.0, -1.0]])).tolist()
    [0, 1]
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .alphabet import ActionAlphabet, check_symbol, check_symbols
from .errors import AlphabetError

__all__ = ["ActionPartition"]

#: The longest list of values quoted whole in an error message.
_QUOTE = 8


def _quote(values: Sequence[Any]) -> str:
    values = list(values)
    if len(values) <= _QUOTE:
        return repr(values)
    return f"{values[:_QUOTE]!r}... ({len(values)} values)"


def _check_dim(dim: object, what: str) -> int:
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 0:
        raise AlphabetError(
            f"Invalid {what} {dim!r}: expected a non-negative int (an index into the "
            "action's last dimension)."
        )
    return int(dim)


def _check_action_dim(action_dim: object) -> int | None:
    if action_dim is None:
        return None
    if (
        isinstance(action_dim, bool)
        or not isinstance(action_dim, (int, np.integer))
        or action_dim < 1
    ):
        raise AlphabetError(
            f"Invalid action_dim {action_dim!r}: expected a positive int (the size of the "
            "action's last dimension) or None."
        )
    return int(action_dim)


def _check_thresholds(dim: int, values: object) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
        raise AlphabetError(
            f"Invalid thresholds {values!r} of dimension {dim}: expected a sequence of "
            "finite floats in increasing order."
        )
    out: list[float] = []
    for value in values:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise AlphabetError(
                f"Invalid threshold {value!r} of dimension {dim}: expected a finite float."
            )
        value = float(value)
        if not math.isfinite(value):
            raise AlphabetError(
                f"Invalid threshold {value!r} of dimension {dim}: expected a finite float."
            )
        out.append(value)
    if not out:
        raise AlphabetError(
            f"Invalid thresholds [] of dimension {dim}: expected at least one threshold "
            "(leave an unread dimension out of the mapping)."
        )
    for i in range(1, len(out)):
        if out[i] <= out[i - 1]:
            raise AlphabetError(
                f"Invalid thresholds {out} of dimension {dim}: expected strictly increasing "
                f"values, got {out[i - 1]!r} then {out[i]!r} at positions {i - 1} and {i}."
            )
    return tuple(out)


def _check_bounds(values: object, what: str) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise AlphabetError(f"Invalid {what} {values!r}: expected an array of floats.") from None
    if array.ndim == 0 or array.size == 0:
        raise AlphabetError(
            f"Invalid {what} {values!r}: expected an array of floats whose last dimension "
            "is the action's."
        )
    if np.isnan(array).any():
        raise AlphabetError(f"Invalid {what} {array.tolist()!r}: expected no NaN.")
    return array


def _interval(low: float, high: float) -> str:
    if low == -math.inf:
        return f"< {high:g}"
    if high == math.inf:
        return f">= {low:g}"
    return f"in [{low:g}, {high:g})"


def _restore(cls: type, kwargs: dict[str, Any]) -> ActionPartition:
    return cls(**kwargs)


class ActionPartition(ActionAlphabet):
    """A partition of a Box action space into cells, each with a symbol.

    Build one with :meth:`grid`, :meth:`sign`, :meth:`bins`,
    :meth:`from_boxes` or :meth:`from_function`; the constructor takes the
    grid's thresholds (or the function) and one symbol per cell.

    Args:
        action_symbols: The symbol of each cell, indexed by cell.
        action_names: Optional readable name of each cell. Defaults to a
            description of the cell's bins (``"a[0] >= 0"``) for a grid and
            to ``"cell c"`` for a function.
        thresholds: Read dimension -> its strictly increasing finite
            thresholds. The number of cells is the product over the read
            dimensions of ``len(thresholds[d]) + 1``.
        function: Instead of thresholds, ``fn(action)`` mapping a
            ``torch.Tensor [..., D]`` to int64 cell indices ``[...]``: a
            partition no grid fits. It has no geometry.
        action_dim: The size ``D`` of the action's last dimension, if
            declared: :meth:`check_space` and :meth:`cell_of` then require it.

    Raises:
        AlphabetError: If neither or both of ``thresholds`` and ``function``
            are given, a dimension is not a non-negative int (or not below
            ``action_dim``), thresholds are not strictly increasing finite
            floats, the symbols are not one name per cell, or ``function`` is
            not callable.

    Example:
        >>> p = ActionPartition(["lo", "mid", "hi"], thresholds={1: [-0.5, 0.5]})
        >>> p.num_cells, p.dims, p.thresholds
        (3, (1,), {1: (-0.5, 0.5)})
        >>> p.action_names
        ('a[1] < -0.5', 'a[1] in [-0.5, 0.5)', 'a[1] >= 0.5')
    """

    def __init__(
        self,
        action_symbols: Sequence[str],
        action_names: Sequence[str] | None = None,
        *,
        thresholds: Mapping[int, Sequence[float]] | None = None,
        function: Callable[[Any], Any] | None = None,
        action_dim: int | None = None,
    ) -> None:
        action_dim = _check_action_dim(action_dim)
        if (thresholds is None) == (function is None):
            raise AlphabetError(
                "An ActionPartition needs exactly one of thresholds= (a grid) and function= "
                f"(a cell function); got thresholds={thresholds!r}, function={function!r}."
            )
        symbols = check_symbols(action_symbols, "cell symbols", per_action=True)
        if function is not None:
            if not callable(function):
                raise AlphabetError(
                    f"Invalid function {function!r}: expected a callable mapping an action "
                    "tensor [..., D] to int64 cell indices [...]."
                )
            grid: dict[int, tuple[float, ...]] = {}
            if action_names is None:
                action_names = tuple(f"cell {c}" for c in range(len(symbols)))
        else:
            if not isinstance(thresholds, Mapping):
                raise AlphabetError(
                    f"Invalid thresholds {thresholds!r}: expected a mapping from dimension to "
                    "a sequence of thresholds (e.g. {0: [0.0]})."
                )
            grid = {}
            for dim in sorted(thresholds, key=lambda d: _check_dim(d, "dimension")):
                d = _check_dim(dim, "dimension")
                if action_dim is not None and d >= action_dim:
                    raise AlphabetError(
                        f"Invalid dimension {d}: expected a dimension below "
                        f"action_dim={action_dim}."
                    )
                grid[d] = _check_thresholds(d, thresholds[dim])
        self._function = function
        self._action_dim = action_dim
        self._grid = grid
        self._dims = tuple(grid)
        counts = [len(grid[d]) + 1 for d in self._dims]
        strides = [1] * len(counts)
        for i in range(len(counts) - 2, -1, -1):
            strides[i] = strides[i + 1] * counts[i + 1]
        self._bin_counts = tuple(counts)
        self._strides = tuple(strides)
        if function is None:
            num_cells = math.prod(counts)
            if len(symbols) != num_cells:
                per_dim = dict(zip(self._dims, counts, strict=True))
                raise AlphabetError(
                    f"Got {len(symbols)} cell symbols {_quote(symbols)} for a grid of "
                    f"{num_cells} cells (bins per dimension {per_dim}): "
                    "expected one symbol per cell."
                )
            bins = np.array(
                list(itertools.product(*(range(k) for k in counts))), dtype=np.int64
            ).reshape(num_cells, len(counts))
            low = np.empty(bins.shape, dtype=np.float64)
            high = np.empty(bins.shape, dtype=np.float64)
            for i, d in enumerate(self._dims):
                edges = np.array((-math.inf, *grid[d], math.inf))
                low[:, i] = edges[bins[:, i]]
                high[:, i] = edges[bins[:, i] + 1]
            if action_names is None:
                action_names = tuple(
                    " & ".join(
                        f"a[{d}] {_interval(low[c, i], high[c, i])}"
                        for i, d in enumerate(self._dims)
                    )
                    or "any action"
                    for c in range(num_cells)
                )
        else:
            bins = np.zeros((len(symbols), 0), dtype=np.int64)
            low = np.zeros((len(symbols), 0), dtype=np.float64)
            high = np.zeros((len(symbols), 0), dtype=np.float64)
        for array in (bins, low, high):
            array.flags.writeable = False
        self._cell_bins, self._cell_low, self._cell_high = bins, low, high
        super().__init__(symbols, action_names)

    # ----------------------------------------------------------- constructors

    @classmethod
    def grid(
        cls,
        thresholds: Mapping[int, Sequence[float]],
        symbols: Callable[[tuple[int, ...]], str] | Mapping[tuple[int, ...], str] | Sequence[str],
        *,
        names: Sequence[str] | None = None,
        action_dim: int | None = None,
    ) -> ActionPartition:
        """The product of per-dimension bins, with a symbol per cell.

        Args:
            thresholds: Read dimension -> its strictly increasing thresholds.
            symbols: The cells' symbols: a function of the cell's bin-index
                tuple (one index per read dimension, dimensions in increasing
                order), a mapping from those tuples (an int stands for a
                1-tuple), or a sequence of one symbol per cell in cell order.
            names: Optional readable name of each cell.
            action_dim: The action's size ``D``, if declared.

        Returns:
            The partition.

        Raises:
            AlphabetError: On bad thresholds or dimensions (see the class), a
                mapping that misses a cell or names a tuple that is not one,
                or a symbol that is not a string of name characters.

        Example:
            >>> p = ActionPartition.grid({0: [0.0], 2: [0.0]}, lambda b: f"s{b[0]}{b[1]}")
            >>> p.action_symbols
            ('s00', 's01', 's10', 's11')
            >>> p.cell_bins.tolist()
            [[0, 0], [0, 1], [1, 0], [1, 1]]
        """
        if not isinstance(thresholds, Mapping):
            raise AlphabetError(
                f"Invalid thresholds {thresholds!r}: expected a mapping from dimension to a "
                "sequence of thresholds (e.g. {0: [0.0]})."
            )
        counts = []
        for dim in sorted(thresholds, key=lambda d: _check_dim(d, "dimension")):
            counts.append(len(_check_thresholds(int(dim), thresholds[dim])) + 1)
        tuples = list(itertools.product(*(range(k) for k in counts)))
        if isinstance(symbols, Mapping):
            given: dict[tuple[int, ...], str] = {}
            for key, symbol in symbols.items():
                bins = (
                    (int(key),)
                    if isinstance(key, (int, np.integer)) and not isinstance(key, bool)
                    else key
                )
                if not isinstance(bins, tuple) or tuple(bins) not in set(tuples):
                    raise AlphabetError(
                        f"Invalid cell {key!r} in the symbols mapping: expected a tuple of "
                        f"bin indices, one per read dimension, among {_quote(tuples)}."
                    )
                given[bins] = symbol
            missing = [t for t in tuples if t not in given]
            if missing:
                raise AlphabetError(
                    f"No symbol for the cells {_quote(missing)}: expected the symbols "
                    "mapping to name every cell (a tuple of bin indices)."
                )
            cell_symbols = [given[t] for t in tuples]
        elif callable(symbols):
            cell_symbols = [symbols(t) for t in tuples]
            for t, symbol in zip(tuples, cell_symbols, strict=True):
                check_symbol(symbol, f"symbol of cell {t}")
        else:
            cell_symbols = symbols
        return cls(cell_symbols, names, thresholds=thresholds, action_dim=action_dim)

    @classmethod
    def sign(
        cls,
        dim: int,
        *,
        negative: str = "n",
        positive: str = "p",
        action_dim: int | None = None,
    ) -> ActionPartition:
        """The sign of one dimension: ``a[dim] < 0`` or ``a[dim] >= 0`` (zero is positive).

        Args:
            dim: The dimension read.
            negative: The symbol of the negative cell.
            positive: The symbol of the non-negative cell.
            action_dim: The action's size ``D``, if declared.

        Returns:
            A two-cell partition, the negative cell first.

        Raises:
            AlphabetError: On a bad dimension or symbol.

        Example:
            >>> ActionPartition.sign(3, negative="3", positive="2").action_symbols
            ('3', '2')
        """
        return cls.bins(dim, [0.0], [negative, positive], action_dim=action_dim)

    @classmethod
    def bins(
        cls,
        dim: int,
        thresholds: Sequence[float],
        symbols: Sequence[str],
        *,
        action_dim: int | None = None,
    ) -> ActionPartition:
        """Bins of one dimension.

        Args:
            dim: The dimension read.
            thresholds: Its strictly increasing thresholds.
            symbols: One symbol per bin, lowest bin first
                (``len(thresholds) + 1`` of them).
            action_dim: The action's size ``D``, if declared.

        Returns:
            The partition.

        Raises:
            AlphabetError: On a bad dimension, bad thresholds or the wrong
                number of symbols.

        Example:
            >>> p = ActionPartition.bins(0, [-0.2, 0.2], ["l", "z", "r"])
            >>> p.cell_of(np.array([[-0.2], [0.2], [0.1999]])).tolist()
            [1, 2, 1]
        """
        d = _check_dim(dim, "dimension")
        return cls(symbols, thresholds={d: thresholds}, action_dim=action_dim)

    @classmethod
    def from_boxes(
        cls,
        boxes: Mapping[str, tuple[Sequence[float], Sequence[float]]],
        low: Sequence[float],
        high: Sequence[float],
    ) -> ActionPartition:
        """Named boxes that tile the action space ``[low, high]``.

        Each box is ``(box_low, box_high)``; a box holds its lower faces and,
        by the boundary rule, its upper faces only where they lie on
        ``high``. The boxes' inner faces become the grid's thresholds, and
        every cell of that grid gets the name of the box it lies in as its
        symbol (and its name).

        Args:
            boxes: Box name (a symbol) -> its lower and upper corners, each
                ``D`` finite floats with ``box_low < box_high``, inside
                ``[low, high]``.
            low: The action space's lower corner (``D`` finite floats).
            high: The action space's upper corner (``D`` finite floats above
                ``low``).

        Returns:
            The grid partition, with ``action_dim = D``.

        Raises:
            AlphabetError: If a box is malformed or outside ``[low, high]``, a
                point of ``[low, high]`` lies in no box, or two boxes overlap
                (each named with the point).

        Example:
            >>> p = ActionPartition.from_boxes(
            ...     {"back": ([-1, -1], [0, 1]), "fwd": ([0, -1], [1, 1])}, [-1, -1], [1, 1])
            >>> p.thresholds, p.action_symbols
            ({0: (0.0,)}, ('back', 'fwd'))
        """
        lo = _check_bounds(low, "low")
        hi = _check_bounds(high, "high")
        if (
            lo.ndim != 1
            or hi.shape != lo.shape
            or not (np.isfinite(lo).all() and np.isfinite(hi).all())
        ):
            raise AlphabetError(
                f"Invalid action space low={lo.tolist()}, high={hi.tolist()}: expected two "
                "1-d arrays of the same length of finite floats."
            )
        if not (lo < hi).all():
            raise AlphabetError(
                f"Invalid action space low={lo.tolist()}, high={hi.tolist()}: expected "
                "low < high in every dimension."
            )
        if not isinstance(boxes, Mapping) or not boxes:
            raise AlphabetError(
                f"Invalid boxes {boxes!r}: expected a non-empty mapping from a box name to "
                "its (low, high) corners."
            )
        dim = lo.shape[0]
        parsed: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name, corners in boxes.items():
            check_symbol(name, "box name")
            if not isinstance(corners, (tuple, list)) or len(corners) != 2:
                raise AlphabetError(
                    f"Invalid box {name!r}: {corners!r}: expected a pair (low, high) of "
                    f"corners of {dim} floats each."
                )
            b_lo = _check_bounds(corners[0], f"low corner of box {name!r}")
            b_hi = _check_bounds(corners[1], f"high corner of box {name!r}")
            if b_lo.shape != (dim,) or b_hi.shape != (dim,):
                raise AlphabetError(
                    f"Invalid box {name!r}: corners {b_lo.tolist()} and {b_hi.tolist()}: "
                    f"expected {dim} floats each (the action space's dimension)."
                )
            if not (b_lo < b_hi).all():
                raise AlphabetError(
                    f"Invalid box {name!r}: low {b_lo.tolist()}, high {b_hi.tolist()}: "
                    "expected low < high in every dimension."
                )
            if (b_lo < lo).any() or (b_hi > hi).any():
                raise AlphabetError(
                    f"Invalid box {name!r}: low {b_lo.tolist()}, high {b_hi.tolist()}: "
                    f"expected it inside the action space [{lo.tolist()}, {hi.tolist()}]."
                )
            parsed[name] = (b_lo, b_hi)
        thresholds: dict[int, list[float]] = {}
        for d in range(dim):
            inner = sorted(
                {float(v) for b in parsed.values() for v in (b[0][d], b[1][d]) if lo[d] < v < hi[d]}
            )
            if inner:
                thresholds[d] = inner
        dims = sorted(thresholds)
        cuts = [np.array((lo[d], *thresholds[d], hi[d])) for d in dims]
        symbols = []
        for bins in itertools.product(*(range(len(c) - 1) for c in cuts)):
            point = lo + (hi - lo) / 2.0
            for i, d in enumerate(dims):
                point[d] = (cuts[i][bins[i]] + cuts[i][bins[i] + 1]) / 2.0
            inside = [
                n for n, (b_lo, b_hi) in parsed.items() if ((b_lo < point) & (point < b_hi)).all()
            ]
            if not inside:
                raise AlphabetError(
                    f"The point {point.tolist()} of the action space lies in no box of "
                    f"{sorted(parsed)}: expected boxes that cover [{lo.tolist()}, {hi.tolist()}]."
                )
            if len(inside) > 1:
                raise AlphabetError(
                    f"The boxes {inside[0]!r} and {inside[1]!r} overlap at the point "
                    f"{point.tolist()}: expected boxes that do not overlap."
                )
            symbols.append(inside[0])
        return cls(symbols, symbols, thresholds=thresholds, action_dim=dim)

    @classmethod
    def from_function(
        cls,
        fn: Callable[[Any], Any],
        symbols: Sequence[str],
        *,
        names: Sequence[str] | None = None,
        action_dim: int | None = None,
    ) -> ActionPartition:
        """A partition given by a cell function, for cells a grid does not fit.

        Args:
            fn: ``fn(action: torch.Tensor[..., D]) -> int64 tensor [...]``, the
                cell index of each action, in ``[0, len(symbols))``. It should
                be a module-level function (a partition pickles by reference
                to it).
            symbols: One symbol per cell.
            names: Optional readable name of each cell.
            action_dim: The action's size ``D``, if declared.

        Returns:
            The partition; it has no geometry, so it cannot be projected onto.

        Raises:
            AlphabetError: If ``fn`` is not callable or a symbol is bad.

        Example:
            >>> def ring(action):
            ...     return (action.square().sum(-1) >= 1.0).long()
            >>> p = ActionPartition.from_function(ring, ["in", "out"], action_dim=2)
            >>> p.has_geometry, p.num_cells
            (False, 2)
        """
        return cls(symbols, names, function=fn, action_dim=action_dim)

    # ------------------------------------------------------------- attributes

    @property
    def thresholds(self) -> dict[int, tuple[float, ...]]:
        """Read dimension -> its thresholds (a fresh dict; empty without geometry)."""
        return dict(self._grid)

    @property
    def dims(self) -> tuple[int, ...]:
        """The read dimensions, increasing (empty without geometry)."""
        return self._dims

    @property
    def bin_counts(self) -> tuple[int, ...]:
        """The number of bins of each read dimension."""
        return self._bin_counts

    @property
    def strides(self) -> tuple[int, ...]:
        """The cell-index stride of each read dimension (the last one is 1)."""
        return self._strides

    @property
    def action_dim(self) -> int | None:
        """The declared size ``D`` of the action's last dimension, or None."""
        return self._action_dim

    @property
    def function(self) -> Callable[[Any], Any] | None:
        """The cell function of a partition without geometry, else None."""
        return self._function

    @property
    def has_geometry(self) -> bool:
        """True for a grid (its cells are boxes), False for a cell function."""
        return self._function is None

    @property
    def num_cells(self) -> int:
        """The number of cells (:attr:`num_actions`)."""
        return self.num_actions

    @property
    def cell_bins(self) -> np.ndarray:
        """Read-only int64 ``[C, len(dims)]``: each cell's bin index per read dimension."""
        return self._cell_bins

    @property
    def cell_low(self) -> np.ndarray:
        """Read-only float64 ``[C, len(dims)]``: each cell's lower edges (inclusive)."""
        return self._cell_low

    @property
    def cell_high(self) -> np.ndarray:
        """Read-only float64 ``[C, len(dims)]``: each cell's upper edges.

        An upper edge is exclusive unless it is ``+inf``.
        """
        return self._cell_high

    # ---------------------------------------------------------------- queries

    def _check_last_dim(self, size: int, who: str) -> None:
        if self._action_dim is not None and size != self._action_dim:
            raise AlphabetError(
                f"{who}: got actions of size {size} in their last dimension, expected "
                f"action_dim={self._action_dim} (the partition's declared size)."
            )
        if self._dims and size <= self._dims[-1]:
            raise AlphabetError(
                f"{who}: got actions of size {size} in their last dimension, but the "
                f"partition reads dimension {self._dims[-1]}: expected at least "
                f"{self._dims[-1] + 1}."
            )

    def cell_of(self, action: np.ndarray) -> np.ndarray:
        """The cell of each action (the numpy reference of the monitor's reading).

        Args:
            action: Float array ``[..., D]``.

        Returns:
            int64 array ``[...]`` of cell indices.

        Raises:
            AlphabetError: If the action has the wrong last dimension, holds a
                NaN, or (for a cell function) the function returns indices of
                the wrong shape or outside ``[0, num_cells)``.

        Example:
            >>> p = ActionPartition.grid({0: [0.0], 1: [0.0]}, ["a", "b", "c", "d"])
            >>> p.cell_of(np.array([[-1.0, 0.0], [0.0, -1.0]])).tolist()
            [1, 2]
        """
        array = np.asarray(action)
        if array.ndim == 0:
            raise AlphabetError(
                f"Invalid action {array!r}: expected an array [..., D] (the last dimension "
                "indexes the action's components)."
            )
        self._check_last_dim(array.shape[-1], "cell_of")
        array = array.astype(np.float64, copy=False)
        bad = np.isnan(array)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise AlphabetError(
                f"Invalid action value nan at index {where}: expected no NaN in an action."
            )
        if self._function is not None:
            return self._cell_of_function(array)
        cells = np.zeros(array.shape[:-1], dtype=np.int64)
        for d, stride in zip(self._dims, self._strides, strict=True):
            bins = np.searchsorted(np.array(self._grid[d]), array[..., d], side="right")
            cells += bins.astype(np.int64) * stride
        return cells

    def _cell_of_function(self, array: np.ndarray) -> np.ndarray:
        import torch  # a cell function works on tensors; loaded only when one is used

        cells = self._function(torch.as_tensor(array))
        cells = np.asarray(cells.detach().cpu() if isinstance(cells, torch.Tensor) else cells)
        if cells.shape != array.shape[:-1] or not np.issubdtype(cells.dtype, np.integer):
            raise AlphabetError(
                f"The cell function {self._function!r} returned {cells.dtype} of shape "
                f"{tuple(cells.shape)}: expected integer cell indices of shape "
                f"{tuple(array.shape[:-1])}."
            )
        if cells.size and (cells.min() < 0 or cells.max() >= self.num_cells):
            bad = cells[(cells < 0) | (cells >= self.num_cells)].ravel()[0]
            raise AlphabetError(
                f"The cell function {self._function!r} returned cell {int(bad)}: expected "
                f"cell indices in [0, {self.num_cells})."
            )
        return cells.astype(np.int64, copy=False)

    def check_space(self, low: object, high: object, who: str = "the action space") -> None:
        """Check that the partition fits a Box action space.

        Args:
            low: The space's lower bounds, an array ``[..., D]`` (``-inf``
                for an unbounded side).
            high: Its upper bounds, of the same shape.
            who: What the space is, for the error message (e.g. the
                constraint and the env's action key).

        Raises:
            AlphabetError: If ``D`` differs from :attr:`action_dim`, a read
                dimension is ``>= D``, or a threshold is not strictly inside
                ``(low[d], high[d])`` (it would leave an empty cell).

        Example:
            >>> p = ActionPartition.bins(0, [0.5], ["s", "b"])
            >>> p.check_space([-1.0], [1.0])
            >>> p.check_space([-1.0], [0.5], "HalfCheetah's action")
            Traceback (most recent call last):
            ...
            torchrl_fl.automata.errors.AlphabetError: HalfCheetah's action: threshold 0.5 \
of dimension 0 is not strictly inside the bounds (-1, 0.5): expected thresholds strictly \
between low and high, so that no cell is empty.
        """
        lo = _check_bounds(low, f"low bound of {who}")
        hi = _check_bounds(high, f"high bound of {who}")
        if lo.shape != hi.shape:
            raise AlphabetError(
                f"{who}: low of shape {lo.shape} and high of shape {hi.shape}: expected "
                "bounds of the same shape."
            )
        self._check_last_dim(lo.shape[-1], who)
        lo = lo.reshape(-1, lo.shape[-1]).max(axis=0)
        hi = hi.reshape(-1, hi.shape[-1]).min(axis=0)
        for d in self._dims:
            for t in self._grid[d]:
                if not lo[d] < t < hi[d]:
                    raise AlphabetError(
                        f"{who}: threshold {t:g} of dimension {d} is not strictly inside the "
                        f"bounds ({lo[d]:g}, {hi[d]:g}): expected thresholds strictly between "
                        "low and high, so that no cell is empty."
                    )

    # ----------------------------------------------------- equality, pickling

    def _key(self) -> tuple:
        return (
            self.action_symbols,
            tuple(self._grid.items()),
            self._function,
            self._action_dim,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ActionAlphabet):
            return NotImplemented
        if not isinstance(other, ActionPartition):
            return False
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(("ActionPartition", self._key()))

    def __repr__(self) -> str:
        extra = f", action_dim={self._action_dim}" if self._action_dim is not None else ""
        if self._function is not None:
            return (
                f"ActionPartition.from_function({self._function!r}, "
                f"{list(self.action_symbols)}{extra})"
            )
        return f"ActionPartition.grid({self._grid!r}, {_quote(self.action_symbols)}{extra})"

    def __reduce__(self):
        kwargs: dict[str, Any] = {
            "action_symbols": self.action_symbols,
            "action_names": self.action_names,
            "action_dim": self._action_dim,
        }
        if self._function is not None:
            kwargs["function"] = self._function
        else:
            kwargs["thresholds"] = self._grid
        return (_restore, (type(self), kwargs))
