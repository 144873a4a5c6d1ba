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


def _reachable(table: np.ndarray, start: int) -> np.ndarray:
    """Bool mask of the states reachable from ``start``."""
    seen = np.zeros(table.shape[0], dtype=bool)
    seen[start] = True
    frontier = np.array([start])
    while frontier.size:
        successors = np.unique(table[frontier])
        frontier = successors[~seen[successors]]
        seen[frontier] = True
    return seen


def _refine(table: np.ndarray, accepting: np.ndarray) -> np.ndarray:
    """Moore partition refinement: a class label per state (all states reachable)."""
    _, labels = np.unique(accepting, return_inverse=True)
    labels = labels.reshape(-1).astype(np.int64)
    count = int(labels.max()) + 1
    while True:
        key = labels
        for s in range(table.shape[1]):
            _, key = np.unique(key * count + labels[table[:, s]], return_inverse=True)
            key = key.reshape(-1)
        new_count = int(key.max()) + 1
        if new_count == count:  # the key refines labels, so equal counts mean a fixed point
            return labels
        labels, count = key, new_count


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


def _greatest_safe(table: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Greatest set of candidates each with a successor in the set (-1 = no edge).

    Computed as the complement of the attractor of the non-candidates: a state
    falls once all its successors have fallen, tracked with per-state counters
    over the reversed edges, so the work is linear in the number of edges.
    """
    num_states = table.shape[0]
    table = np.where(table < 0, num_states, table)  # a sink that is never safe
    safe = np.append(candidates, False)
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


def _explore(
    tables: Sequence[np.ndarray],
    starts: Sequence[int],
    stop_masks: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Breadth-first search of the product of tables with the same columns.

    Args:
        tables: Per-component next-state tables ``[Q_i, K]``.
        starts: Per-component start states.
        stop_masks: If given, a move into a joint state with some component in
            its mask is a violation: recorded, not explored.

    Returns:
        ``(states, next, violating)``: the explored row-major joint indices,
        sorted; ``[R, K]`` successor positions in ``states`` (-1 for a
        violating move whose target was not explored); ``[R, K]`` bool flags
        of the violating moves.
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
    states = np.concatenate(found_states)
    order = np.argsort(states)
    states = states[order]
    successors = np.concatenate(found_next)[order]
    violating = np.concatenate(found_violating)[order]
    position = np.searchsorted(states, successors)
    clipped = np.minimum(position, len(states) - 1)
    position[states[clipped] != successors] = -1
    return states, position, violating
