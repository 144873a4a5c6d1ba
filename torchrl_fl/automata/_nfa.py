"""Thompson NFAs over symbol indices and their subset construction.

Private helper of :mod:`torchrl_fl.automata.regex`. An :class:`NFABuilder`
holds one growing automaton; its methods return *fragments* ``(start, end)``
(one entry and one exit state) and combine them the Thompson way. Every state
has at most one labelled transition (a set of symbol indices and one target)
plus any number of epsilon moves, which keeps the subset construction simple:
only labelled states and the final state matter in a DFA state ("kernel"
states), so DFA states are Python ``int`` bitmasks over the kernel.

Bitmasks stay short: the kernel states of the start closure and the final
state get the low bits, and in a large kernel (more than
:data:`COMPACT_ABOVE` labelled states) the other kernel states are stored as
an offset and a mask shifted down to it. A DFA state deep in a long
concatenation is then one or two bits, not a mask as long as the pattern,
which keeps the construction linear in the pattern's length. The other way round, a DFA
state with many bits (``.* l{1000}`` holds up to 1000 NFA states in each)
reads its "step" bits, those whose move is a symbol and then the next kernel
state, with one shift of the whole mask per symbol. The construction stops
as soon as it finds more DFA states than allowed.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from .errors import StateLimitError

__all__ = ["Fragment", "NFABuilder", "determinize"]

#: Kernels with more labelled states than this store DFA states' high bits
#: shifted (see the module docstring); smaller ones keep plain masks, which
#: are faster to combine.
COMPACT_ABOVE = 2048
#: A DFA state with more high bits than this reads its "step" bits (a symbol,
#: then just the next kernel state, as along ``l{1000}``) with shifts of whole
#: masks rather than one by one.
DENSE_BITS = 32

#: ``(start, end)`` states of a sub-automaton inside an :class:`NFABuilder`.
Fragment = tuple[int, int]


class NFABuilder:
    """A growing epsilon-NFA over the symbol indices ``0..num_symbols-1``.

    Args:
        num_symbols: The size of the alphabet.

    Example:
        >>> b = NFABuilder(2)
        >>> frag = b.concat([b.symbol([0]), b.star(b.symbol([1]))])  # "a b*"
        >>> rows, accepting = determinize(b, frag)
        >>> rows
        [[1, 2], [2, 1], [2, 2]]
        >>> accepting
        [1]
    """

    def __init__(self, num_symbols: int) -> None:
        self.num_symbols = num_symbols
        self.labels: list[tuple[int, ...] | None] = []
        self.targets: list[int] = []
        self.eps: list[list[int]] = []

    def new_state(self) -> int:
        """Add a state with no moves and return its id."""
        self.labels.append(None)
        self.targets.append(-1)
        self.eps.append([])
        return len(self.labels) - 1

    @property
    def num_states(self) -> int:
        """The number of states so far."""
        return len(self.labels)

    def symbol(self, symbols: Iterable[int]) -> Fragment:
        """One step reading any of ``symbols`` (none: the empty language)."""
        start, end = self.new_state(), self.new_state()
        label = tuple(sorted(set(symbols)))
        if label:
            self.labels[start] = label
            self.targets[start] = end
        return start, end

    def epsilon(self) -> Fragment:
        """The language holding only the empty word."""
        state = self.new_state()
        return state, state

    def concat(self, fragments: Sequence[Fragment]) -> Fragment:
        """Concatenation of ``fragments`` in order (none: the empty word)."""
        if not fragments:
            return self.epsilon()
        for (_, end), (start, _) in zip(fragments[:-1], fragments[1:], strict=True):
            self.eps[end].append(start)
        return fragments[0][0], fragments[-1][1]

    def union(self, fragments: Sequence[Fragment]) -> Fragment:
        """Union of ``fragments`` (at least one)."""
        if len(fragments) == 1:
            return fragments[0]
        start, end = self.new_state(), self.new_state()
        for s, e in fragments:
            self.eps[start].append(s)
            self.eps[e].append(end)
        return start, end

    def star(self, fragment: Fragment) -> Fragment:
        """Kleene star of ``fragment``."""
        s, e = fragment
        start, end = self.new_state(), self.new_state()
        self.eps[start] += [s, end]
        self.eps[e] += [s, end]
        return start, end

    def upto(self, fragments: Sequence[Fragment]) -> Fragment:
        """Any prefix of ``fragments`` in order: ``x{0,k}`` from ``k`` copies of ``x``.

        Each copy's exit may go on into the next copy or straight to the exit
        of the whole, so no chain of epsilon moves grows with ``k``.
        """
        start, end = self.new_state(), self.new_state()
        at = start
        for s, e in fragments:
            self.eps[at] += [s, end]
            at = e
        self.eps[at].append(end)
        return start, end

    def optional(self, fragment: Fragment) -> Fragment:
        """``fragment`` or the empty word."""
        s, e = fragment
        start, end = self.new_state(), self.new_state()
        self.eps[start] += [s, end]
        self.eps[e].append(end)
        return start, end

    def table(
        self, transitions: Sequence[Sequence[int]], start: int, accepting: Iterable[int]
    ) -> Fragment:
        """Embed a complete DFA table (rows per state, one column per symbol).

        States that cannot reach an accepting state are left out, so a dead
        state costs nothing in later subset constructions.

        Args:
            transitions: ``transitions[q][s]`` is the next state.
            start: The DFA's start state.
            accepting: The DFA's accepting states.

        Returns:
            A fragment with the DFA's language.
        """
        accepting = set(accepting)
        predecessors: list[set[int]] = [set() for _ in transitions]
        for q, row in enumerate(transitions):
            for p in row:
                predecessors[p].add(q)
        live = set(accepting)
        stack = list(accepting)
        while stack:
            for q in predecessors[stack.pop()]:
                if q not in live:
                    live.add(q)
                    stack.append(q)
        end = self.new_state()
        ids = {q: self.new_state() for q in sorted(live)}
        for q, nfa_state in ids.items():
            if q in accepting:
                self.eps[nfa_state].append(end)
            by_target: dict[int, list[int]] = {}
            for s, p in enumerate(transitions[q]):
                if p in live:
                    by_target.setdefault(p, []).append(s)
            for p, symbols in by_target.items():
                step = self.new_state()
                self.labels[step] = tuple(symbols)
                self.targets[step] = ids[p]
                self.eps[nfa_state].append(step)
        start_state = ids[start] if start in ids else self.new_state()
        return start_state, end


def determinize(
    builder: NFABuilder, fragment: Fragment, max_states: int | None = None
) -> tuple[list[list[int]], list[int]]:
    """Subset construction of ``fragment``: a complete DFA table.

    DFA states are numbered in discovery order from the start (state 0); the
    empty set of NFA states is an ordinary (dead) state when reachable.

    Args:
        builder: The NFA holding ``fragment``.
        fragment: ``(start, final)`` of the automaton to determinize.
        max_states: If given, stop once more DFA states than this are found.

    Returns:
        ``(rows, accepting)``: ``rows[q][s]`` is the next DFA state, and the
        accepting DFA states in increasing order.

    Raises:
        StateLimitError: If the DFA has more than ``max_states`` states (the
            error carries only the counts; the caller adds the pattern).
    """
    start, final = fragment
    labels, targets, eps = builder.labels, builder.targets, builder.eps
    num_symbols = builder.num_symbols
    seen = [0] * len(labels)
    stamp = 0

    def closure(state: int) -> list[int]:
        """The kernel states (labelled or final) reachable by epsilon moves."""
        nonlocal stamp
        stamp += 1
        seen[state] = stamp
        stack = [state]
        found = []
        while stack:
            q = stack.pop()
            if labels[q] is not None or q == final:
                found.append(q)
            for p in eps[q]:
                if seen[p] != stamp:
                    seen[p] = stamp
                    stack.append(p)
        return found

    # Kernel bits: the labelled states of the start closure get the low bits
    # (in creation order), the final state the next one; the other labelled
    # states follow, in creation order, and live in the high part, shifted if
    # the kernel is large. Then the closures one symbol after the start are
    # pinned low too: a suffix constraint ".* X" keeps the start of X in play
    # all along, and pinning it keeps the high part of a state deep in a long
    # X short.
    compact = sum(label is not None for label in labels) > COMPACT_ABOVE
    first_states = closure(start)
    pinned_set = {q for q in first_states if q != final}
    for q in list(pinned_set) if compact else ():
        pinned_set.update(p for p in closure(targets[q]) if p != final)
    bit = [-1] * len(labels)
    pinned = sorted(pinned_set)
    for i, q in enumerate(pinned):
        bit[q] = i
    final_bit = len(pinned)
    bit[final] = final_bit
    low_width = final_bit + 1
    high_state: list[int] = []  # high bit - low_width -> NFA state
    for q, label in enumerate(labels):
        if label is not None and bit[q] < 0:
            bit[q] = low_width + len(high_state)
            high_state.append(q)

    # Shifted high parts: offset = the lowest high bit (0 if none). Plain ones:
    # offset = low_width always, so masks combine with a single "|".
    empty_offset = 0 if compact else low_width

    def encode(states: Iterable[int]) -> tuple[int, int, int]:
        """``(low, offset, high)``: the low bits, and the others shifted down by offset."""
        low = 0
        highs = []
        for q in states:
            b = bit[q]
            if b < low_width:
                low |= 1 << b
            else:
                highs.append(b)
        if not highs:
            return low, empty_offset, 0
        offset = min(highs) if compact else low_width
        high = 0
        for b in highs:
            high |= 1 << (b - offset)
        return low, offset, high

    low_state = pinned + [final]  # low bit -> NFA state
    # Per kernel bit, lazily: the symbols it reads and the closure of its target.
    low_moves: list[tuple[tuple[int, ...], int, int, int] | None] = [None] * low_width
    high_moves: list[tuple[tuple[int, ...], int, int, int] | None] = [None] * len(high_state)

    def move(q: int) -> tuple[tuple[int, ...], int, int, int]:
        return (labels[q], *encode(closure(targets[q])))

    def add_plain(moves, lows, offsets, highs) -> None:
        """OR the target of each move into the successors of each symbol it reads."""
        for label, t_low, _, t_high in moves:
            for s in label:
                lows[s] |= t_low
                highs[s] |= t_high

    def add_compact(moves, lows, offsets, highs) -> None:
        """:func:`add_plain` for shifted high parts."""
        for label, t_low, t_offset, t_high in moves:
            for s in label:
                lows[s] |= t_low
                if not t_high:
                    continue
                high = highs[s]
                if not high:
                    offsets[s], highs[s] = t_offset, t_high
                elif t_offset >= offsets[s]:
                    highs[s] = high | (t_high << (t_offset - offsets[s]))
                else:
                    highs[s] = t_high | (high << (offsets[s] - t_offset))
                    offsets[s] = t_offset

    add = add_compact if compact else add_plain
    steps: tuple[list[int], int] | None = None

    def step_masks() -> tuple[list[int], int]:
        """Step bits: per symbol, and for any symbol (built once).

        A step bit's move reads the symbol and goes to the next bit only. The
        masks are built from strings of digits, linear in the kernel's size.
        """
        nonlocal steps
        if steps is None:
            n = len(high_state)
            per_symbol = [bytearray(b"0" * n) for _ in range(num_symbols)]
            any_symbol = bytearray(b"0" * n)
            for i, q in enumerate(high_state):
                m = high_moves[i]
                if m is None:
                    m = high_moves[i] = move(q)
                label, t_low, t_offset, t_high = m
                step = low_width + i + 1 - t_offset  # the next bit, shifted as stored
                if t_low == 0 and step >= 0 and t_high == 1 << step:
                    any_symbol[n - 1 - i] = 49  # "1"; the string is most significant first
                    for symbol in label:
                        per_symbol[symbol][n - 1 - i] = 49
            steps = ([int(b, 2) if n else 0 for b in per_symbol], int(any_symbol, 2) if n else 0)
        return steps

    def add_steps(offset: int, high: int, lows, offsets, highs) -> int:
        """Add the successors of the step bits of ``high``; return the other bits."""
        per_symbol, any_symbol = step_masks()
        base = offset - low_width
        for s, mask in enumerate(per_symbol):
            hits = high & (mask >> base)
            if hits:
                hits <<= 1  # each step bit moves to the next one
                shift = (hits & -hits).bit_length() - 1 if compact else 0
                add((((s,), 0, offset + shift, hits >> shift),), lows, offsets, highs)
        return high & ~(any_symbol >> base)

    def collect(bits: int, base: int, cache, sources, moves, lows, highs) -> None:
        """The moves of each set bit of ``bits`` (NFA state ``base + bit``), cached per state."""
        while bits:
            lowest = bits & -bits
            bits ^= lowest
            b = base + lowest.bit_length() - 1
            m = cache[b]
            if m is None:
                m = cache[b] = move(sources[b])
            if compact:
                moves.append(m)
            else:
                for s in m[0]:
                    lows[s] |= m[1]
                    highs[s] |= m[3]

    def add_successors(low: int, offset: int, high: int, lows, offsets, highs) -> None:
        if high.bit_count() > DENSE_BITS:
            high = add_steps(offset, high, lows, offsets, highs)
        moves = []  # with plain masks, each move is ORed in at once instead
        collect(low & ~(1 << final_bit), 0, low_moves, low_state, moves, lows, highs)
        collect(high, offset - low_width, high_moves, high_state, moves, lows, highs)
        if moves:
            add(moves, lows, offsets, highs)

    first = encode(first_states)
    first_low = first[0] & ~(1 << final_bit)
    # Suffix constraints (".* X") keep the whole start closure, often hundreds
    # of bits, in every DFA state: walk its bits once, not once per state.
    shortcut = first_low.bit_count() > 8
    if shortcut:
        first_successors = ([0] * num_symbols, [empty_offset] * num_symbols, [0] * num_symbols)
        add_successors(first_low, 0, 0, *first_successors)
    index = {first: 0}
    order = [first]
    rows: list[list[int]] = []
    for low, offset, high in order:  # `order` grows while we walk it
        if shortcut and low & first_low == first_low:
            lows, offsets, highs = (list(part) for part in first_successors)
            add_successors(low ^ first_low, offset, high, lows, offsets, highs)
        else:
            lows, offsets = [0] * num_symbols, [empty_offset] * num_symbols
            highs = [0] * num_symbols
            add_successors(low, offset, high, lows, offsets, highs)
        row = []
        for successor in zip(lows, offsets, highs, strict=True):
            q = index.get(successor)
            if q is None:
                q = index[successor] = len(order)
                order.append(successor)
                if max_states is not None and len(order) > max_states:
                    raise StateLimitError(len(order), max_states)
            row.append(q)
        rows.append(row)
    final_mask = 1 << final_bit
    accepting = [q for q, dfa_state in enumerate(order) if dfa_state[0] & final_mask]
    return rows, accepting
