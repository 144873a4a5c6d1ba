"""Graph algorithms on DFA transition tables (int64 arrays ``[Q, S]``).

Reachability, Moore partition refinement, the greatest safe set, reverse
edges, and the bounded breadth-first product construction behind
:mod:`torchrl_fl.automata.dfa`. Plain numpy functions with no knowledge of
symbols or validation: :class:`~torchrl_fl.automata.dfa.DFA` validates its
input and calls these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .errors import StateLimitError

#: Vectorized breadth-first levels tried before a plain search finishes the job.
_VECTOR_LEVELS = 64


def _reachable(table: np.ndarray, start: int) -> np.ndarray:
    """Bool mask of the states reachable from ``start``.

    Level by level in numpy while levels are few and wide; a long chain (a
    plain concatenation) would make that one numpy call per state, so after
    :data:`_VECTOR_LEVELS` levels a plain depth-first search finishes.
    """
    seen = np.zeros(table.shape[0], dtype=bool)
    seen[start] = True
    frontier = np.array([start])
    for _ in range(_VECTOR_LEVELS):
        if not frontier.size:
            return seen
        successors = np.unique(table[frontier])
        frontier = successors[~seen[successors]]
        seen[frontier] = True
    rows = table.tolist()
    marked = seen.tolist()
    stack = frontier.tolist()
    while stack:
        for t in rows[stack.pop()]:
            if not marked[t]:
                marked[t] = True
                stack.append(t)
    return np.asarray(marked, dtype=bool)


#: Vectorized Moore rounds tried before switching to Hopcroft's algorithm.
_MOORE_ROUNDS = 16


def _refine(table: np.ndarray, accepting: np.ndarray) -> np.ndarray:
    """Coarsest stable partition: a class label ``0..k-1`` per state (all reachable).

    A few rounds of vectorized Moore refinement settle most DFAs. Moore needs
    one round per symbol of the longest word that tells two states apart,
    though, so a long chain (a plain concatenation of n symbols) would cost
    n rounds of O(n) each; if the rounds do not settle, Hopcroft's algorithm
    (O(S n log n)) finishes from the partition reached so far.
    """
    _, labels = np.unique(accepting, return_inverse=True)
    labels = labels.reshape(-1).astype(np.int64)
    count = int(labels.max()) + 1
    for _ in range(_MOORE_ROUNDS):
        key = labels
        for s in range(table.shape[1]):
            _, key = np.unique(key * count + labels[table[:, s]], return_inverse=True)
            key = key.reshape(-1)
        new_count = int(key.max()) + 1
        if new_count == count:  # the key refines labels, so equal counts mean a fixed point
            return labels
        labels, count = key, new_count
    return _hopcroft(table, labels, count)


def _hopcroft(table: np.ndarray, labels: np.ndarray, count: int) -> np.ndarray:
    """Hopcroft's partition refinement, from a partition coarser than the result.

    Every block starts on the work list (the initial partition is not just
    accepting / rejecting); each split then queues the smaller half.
    """
    num_states = table.shape[0]
    predecessors = []  # per symbol: states sorted by target, and per-target offsets
    for s in range(table.shape[1]):
        column = table[:, s]
        offsets = np.zeros(num_states + 1, dtype=np.int64)
        np.cumsum(np.bincount(column, minlength=num_states), out=offsets[1:])
        predecessors.append((np.argsort(column, kind="stable").tolist(), offsets.tolist()))
    block_of = labels.tolist()
    blocks: list[set[int]] = [set() for _ in range(count)]
    for q, b in enumerate(block_of):
        blocks[b].add(q)
    work = list(range(count))
    while work:
        splitter = list(blocks[work.pop()])
        for sources, offsets in predecessors:
            hit: dict[int, list[int]] = {}
            for t in splitter:
                for i in range(offsets[t], offsets[t + 1]):
                    q = sources[i]
                    hit.setdefault(block_of[q], []).append(q)
            for b, members in hit.items():
                block = blocks[b]
                if len(members) == len(block):
                    continue
                block.difference_update(members)
                new = set(members)
                if len(new) > len(block):  # the new block takes the smaller half
                    blocks[b], new = new, block
                for q in new:
                    block_of[q] = len(blocks)
                work.append(len(blocks))
                blocks.append(new)
    return np.asarray(block_of, dtype=np.int64)


def _minimal_table(
    table: np.ndarray, start: int, accepting: np.ndarray
) -> tuple[np.ndarray, int, list[int]]:
    keep = np.flatnonzero(_reachable(table, start))
    renumber = np.full(table.shape[0], -1, dtype=np.int64)
    renumber[keep] = np.arange(keep.size)
    sub = renumber[table[keep]]
    sub_accepting = accepting[keep]
    labels = _refine(sub, sub_accepting)
    _, representative = np.unique(labels, return_index=True)
    quotient = labels[sub[representative]].tolist()
    # Canonical numbering: breadth-first from the start, successors in symbol order.
    order = [int(labels[renumber[start]])]
    new_id = {order[0]: 0}
    for c in order:
        for t in quotient[c]:
            if t not in new_id:
                new_id[t] = len(order)
                order.append(t)
    relabel = np.empty(len(order), dtype=np.int64)
    relabel[order] = np.arange(len(order))
    result = relabel[np.asarray(quotient, dtype=np.int64)[order]]
    class_accepting = sub_accepting[representative]
    return result, 0, sorted(int(relabel[c]) for c in np.flatnonzero(class_accepting))


#: Vectorized rounds of the safe-set fixed point tried before the linear attractor finishes.
_SAFE_ROUNDS = 8


def _greatest_safe(table: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Greatest set of candidates each with a successor in the set (-1 = no edge).

    A few vectorized rounds of "keep the states with a successor kept" settle
    most tables (one round per step of the longest path into a fallen state).
    If they do not, the complement of the attractor of the states fallen so
    far finishes: a state falls once all its successors have fallen, tracked
    with per-state counters over the reversed edges, so the work is linear in
    the number of edges.
    """
    num_states = table.shape[0]
    table = np.where(table < 0, num_states, table)  # a sink that is never safe
    safe = np.append(candidates, False)
    for _ in range(_SAFE_ROUNDS):
        kept = safe[:-1] & safe[table].any(axis=1)
        if np.array_equal(kept, safe[:-1]):
            return kept
        safe[:-1] = kept
    candidates = safe[:-1].copy()
    remaining = safe[table].sum(axis=1)  # successors not (yet) fallen, with multiplicity
    sources, targets = _reversed_edges(table)
    frontier = np.flatnonzero(candidates & (remaining == 0))
    safe[frontier] = False
    while frontier.size:
        np.subtract.at(remaining, _predecessors(sources, targets, frontier), 1)
        frontier = np.flatnonzero(safe[:-1] & (remaining == 0))
        safe[frontier] = False
    return safe[:-1]


def _reversed_edges(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge sources sorted by target, and the sorted targets."""
    flat = table.ravel()
    order = np.argsort(flat, kind="stable")
    return order // table.shape[1], flat[order]


def _predecessors(sources: np.ndarray, targets: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Sources of all edges into ``states`` (distinct, sorted), with multiplicity."""
    lo = np.searchsorted(targets, states, side="left")
    hi = np.searchsorted(targets, states, side="right")
    lengths = hi - lo
    offsets = np.repeat(lo - (np.cumsum(lengths) - lengths), lengths)
    return sources[np.arange(int(lengths.sum())) + offsets]


def _components(states: np.ndarray, sizes: Sequence[int]) -> list[np.ndarray]:
    """Row-major digits of joint state indices."""
    out = []
    for size in reversed(sizes):
        out.append(states % size)
        states = states // size
    return out[::-1]


def _joint_successors(
    tables: Sequence[np.ndarray], accepting: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """The whole product of next-state tables with the same trailing axes.

    Args:
        tables: Per component, int ``[Q_i, *K]`` (the same ``K`` for all).
        accepting: Per component, bool ``[Q_i]``.

    Returns:
        ``(successors, bad)``: int64 ``[prod Q_i, *K]``, the row-major joint
        successor of every joint state (``q_1`` most significant), and bool
        ``[prod Q_i]``, whether some component of the joint state is accepting.
    """
    successors = np.asarray(tables[0], dtype=np.int64)
    bad = np.asarray(accepting[0], dtype=bool)
    for table, mask in zip(tables[1:], accepting[1:], strict=True):
        size = table.shape[0]  # joint (j, q) -> j * size + q, broadcast over both
        successors = (successors[:, None] * size + table[None]).reshape(-1, *table.shape[1:])
        bad = (bad[:, None] | mask[None]).reshape(-1)
    return successors, bad


def _explore(
    tables: Sequence[np.ndarray],
    starts: Sequence[int],
    stop_masks: Sequence[np.ndarray] | None = None,
    max_states: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Breadth-first search of the product of tables with the same columns.

    Args:
        tables: Per-component next-state tables ``[Q_i, K]``.
        starts: Per-component start states.
        stop_masks: If given, a move into a joint state with some component in
            its mask is a violation: recorded, not explored.
        max_states: If given, stop once more joint states than this are found.

    Returns:
        ``(states, next, violating)``: the explored row-major joint indices,
        sorted; ``[R, K]`` successor positions in ``states`` (-1 for a
        violating move whose target was not explored); ``[R, K]`` bool flags
        of the violating moves.

    Raises:
        StateLimitError: If more than ``max_states`` joint states are found.
    """
    sizes = [t.shape[0] for t in tables]
    strides = np.array([math.prod(sizes[i + 1 :]) for i in range(len(sizes))], dtype=np.int64)
    start = np.array([int(np.dot(starts, strides))], dtype=np.int64)
    seen, frontier = start, start
    found_states, found_next, found_violating = [], [], []
    while frontier.size:
        components = _components(frontier, sizes)
        successors = sum(
            t[c] * stride for t, c, stride in zip(tables, components, strides, strict=True)
        )
        violating = np.zeros(successors.shape, dtype=bool)
        if stop_masks is not None:
            for t, c, mask in zip(tables, components, stop_masks, strict=True):
                violating |= mask[t[c]]
        found_states.append(frontier)
        found_next.append(successors)
        found_violating.append(violating)
        candidates = np.unique(successors[~violating])
        frontier = np.setdiff1d(candidates, seen, assume_unique=True)
        seen = np.union1d(seen, frontier)
        if max_states is not None and seen.size > max_states:
            raise StateLimitError(int(seen.size), max_states)
    states = np.concatenate(found_states)
    order = np.argsort(states)
    states = states[order]
    successors = np.concatenate(found_next)[order]
    violating = np.concatenate(found_violating)[order]
    position = np.searchsorted(states, successors)
    clipped = np.minimum(position, len(states) - 1)
    position[states[clipped] != successors] = -1
    return states, position, violating
