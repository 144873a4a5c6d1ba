"""node2vec embeddings of DFA states (Grover and Leskovec, 2016), seeded and deterministic.

The paper's "DFA State Embedding" augmentation feeds the agent a learned vector for the
current DFA state. This module computes those vectors in two stages:

1. **Walks (numpy).** The graph is the DFA's *directed multigraph*: one node per state and,
   for every pair ``(u, v)``, an edge of weight "number of symbols ``a`` with
   ``delta(u, a) == v``" (self-loops included). A first-order walk on it is the DFA driven by
   uniformly random symbols. A complete DFA gives every state an out-edge, so walks never get
   stuck. The walks are node2vec's second-order walks: having come from ``t`` to ``v``, the
   walk moves to ``x`` with weight ``w(v, x) / p`` if ``x == t``, ``w(v, x)`` if ``t -> x`` is
   an edge, and ``w(v, x) / q`` otherwise. All walkers step together, each step one vectorized
   draw from per-(previous, current) cumulative tables.
2. **Skip-gram with negative sampling (torch, imported lazily).** Every pair of nodes at most
   ``window`` apart in a walk is a (center, context) pair. The corpus is aggregated into a
   co-occurrence count matrix ``C`` and the SGNS loss is minimized on it with full-batch
   Adam::

       L = -(1/N) * sum_ij [ C_ij log s(u_i . v_j) + k n_i P_j log s(-u_i . v_j) ]

   where ``n_i = sum_j C_ij``, ``N = sum_ij C_ij``, ``k = negative`` and ``P`` is word2vec's
   noise distribution (node frequency to the power 0.75). This is the word2vec objective with
   the ``k`` negative draws per pair taken in expectation instead of sampled, so one epoch
   (a pass over all pairs) is one full-batch step. It is exact, noise-free and fast: the
   cost per step is ``O(|Q|^2 dim)`` however long the walks are, while sampling the 60 M
   pairs of a 400-state DFA under the paper's parameters takes about a minute on two cores.

Results are bitwise reproducible for a given seed, across runs and across torch thread
counts: the walks use a ``numpy.random.Generator``, the initial vectors come from it too, and
training runs with torch's intra-op thread count set to 1 (restored afterwards; the setting is
process-wide, so torch work in other Python threads runs single-threaded meanwhile). Results are
cached by ``(dfa, parameters)`` in a small LRU cache, so a constraint is embedded once per
process; :func:`clear_cache` empties it.
"""

from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from numbers import Integral, Real
from typing import TYPE_CHECKING, Any

import numpy as np

from .dfa import DFA

if TYPE_CHECKING:  # pragma: no cover
    from .labeled import LabeledDFA
from .errors import AutomataError

__all__ = ["MAX_STATES", "clear_cache", "node2vec_embedding"]

logger = logging.getLogger(__name__)

#: Largest DFA :func:`node2vec_embedding` takes: training holds a few [Q, Q] float64 arrays.
MAX_STATES = 2048

_CACHE_SIZE = 64
_cache: OrderedDict[tuple[Any, ...], np.ndarray] = OrderedDict()

#: word2vec's exponent for the noise (negative-sampling) distribution.
_NOISE_POWER = 0.75


def clear_cache() -> None:
    """Empty the embedding cache of :func:`node2vec_embedding`.

    Example:
        >>> clear_cache()
    """
    _cache.clear()


def node2vec_embedding(
    dfa: DFA | LabeledDFA,
    *,
    dim: int = 3,
    walk_length: int = 80,
    walks_per_node: int = 200,
    window: int = 5,
    p: float = 1.0,
    q: float = 1.0,
    negative: int = 5,
    epochs: int = 500,
    lr: float = 0.2,
    seed: int = 0,
) -> np.ndarray:
    """Embed the states of a DFA with node2vec.

    Defaults are the paper's (``dim=3``, walks of length 80, 200 per node, window 5,
    ``p = q = 1``). See the module docstring for the graph, the walks and the training.

    Args:
        dfa: The automaton; its transition table defines the graph. For a
            :class:`~torchrl_fl.automata.LabeledDFA` the walks follow its step
            symbols (each action under each minterm of its labels).
        dim: Embedding dimension, at least 1.
        walk_length: Nodes per walk, start included; at least 2.
        walks_per_node: Walks started at every state; at least 1.
        window: Context window: nodes at most this many steps apart form a pair; at least 1.
        p: Return parameter, > 0: small ``p`` makes walks step back to the previous node.
        q: In-out parameter, > 0: small ``q`` pushes walks outward (DFS-like), large ``q``
            keeps them near the previous node (BFS-like).
        negative: Negative samples per (center, context) pair, at least 1 (taken in
            expectation).
        epochs: Full passes over the pairs; each is one full-batch Adam step. At least 1.
        lr: Initial Adam learning rate, > 0; it decays linearly to 0 over the epochs.
        seed: Seed of the walks and the initial vectors, a non-negative int.

    Returns:
        A read-only float32 array ``[dfa.num_states, dim]``; row ``i`` embeds state ``i``.
        Each call returns a fresh copy.

    Raises:
        AutomataError: If a parameter is out of range (the message names it and its value),
            ``dfa`` is not a :class:`DFA`, or it has more than :data:`MAX_STATES` states.

    Example:
        >>> from torchrl_fl.automata.dfa import DFA
        >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [1, 2], [2, 2]],
        ...           start=0, accepting=[2])
        >>> emb = node2vec_embedding(dfa, walk_length=10, walks_per_node=20)
        >>> emb.shape, emb.dtype
        ((3, 3), dtype('float32'))
    """
    params = _validate(
        dim=dim, walk_length=walk_length, walks_per_node=walks_per_node, window=window,
        p=p, q=q, negative=negative, epochs=epochs, lr=lr, seed=seed,
    )
    from .labeled import LabeledDFA

    if isinstance(dfa, LabeledDFA):  # walks over the step symbols (action x minterm)
        dfa = dfa.dfa
    if not isinstance(dfa, DFA):
        raise AutomataError(
            f"Expected a DFA, got {type(dfa).__name__} (a LabeledDFA is embedded through its DFA)."
        )
    if dfa.num_states > MAX_STATES:
        raise AutomataError(
            f"The DFA has {dfa.num_states} states: expected at most {MAX_STATES} "
            "(training is dense in states x states)."
        )
    key = (dfa, *sorted(params.items()))
    cached = _cache.get(key)
    if cached is None:
        started = time.perf_counter()
        cached = _embed(dfa.transitions, **params)
        cached.setflags(write=False)
        _cache[key] = cached
        if len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
        logger.debug(
            "node2vec: %d states embedded in %.2f s", dfa.num_states,
            time.perf_counter() - started,
        )
    else:
        _cache.move_to_end(key)
    out = cached.copy()
    out.setflags(write=False)
    return out


def _embed(
    transitions: np.ndarray, *, dim: int, walk_length: int, walks_per_node: int, window: int,
    p: float, q: float, negative: int, epochs: int, lr: float, seed: int,
) -> np.ndarray:
    """Walks, co-occurrence counts and SGNS training: the uncached computation."""
    rng = np.random.default_rng(seed)
    walks = _random_walks(
        transitions, walk_length=walk_length, walks_per_node=walks_per_node, p=p, q=q, rng=rng
    )
    num_nodes = transitions.shape[0]
    return _train_sgns(
        _cooccurrence(walks, num_nodes, window),
        np.bincount(walks.ravel(), minlength=num_nodes),
        dim=dim, negative=negative, epochs=epochs, lr=lr, rng=rng,
    )


def _validate(**params: Any) -> dict[str, Any]:
    """Check the parameters of :func:`node2vec_embedding`; return them normalized."""
    minimum = {"dim": 1, "walk_length": 2, "walks_per_node": 1, "window": 1, "negative": 1,
               "epochs": 1, "seed": 0}
    out: dict[str, Any] = {}
    for name, low in minimum.items():
        value = params[name]
        if isinstance(value, bool) or not isinstance(value, Integral) or value < low:
            raise AutomataError(f"{name} must be an int >= {low}, got {value!r}.")
        out[name] = int(value)
    for name in ("p", "q", "lr"):
        value = params[name]
        if (isinstance(value, bool) or not isinstance(value, Real)
                or not math.isfinite(value) or value <= 0):
            raise AutomataError(f"{name} must be a finite number > 0, got {value!r}.")
        out[name] = float(value)
    return out


def _random_walks(
    transitions: np.ndarray,
    *,
    walk_length: int,
    walks_per_node: int,
    p: float,
    q: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Second-order node2vec walks on the multigraph of a transition table.

    Args:
        transitions: Int table ``[Q, S]``; entry ``(u, a)`` is the node reached from ``u`` by
            symbol ``a``. Parallel edges add up to the edge's weight.
        walk_length: Nodes per walk, start included (>= 2).
        walks_per_node: Walks started at every node.
        p: Return parameter (> 0).
        q: In-out parameter (> 0).
        rng: Source of randomness.

    Returns:
        Int64 array ``[Q * walks_per_node, walk_length]``: walk ``k`` starts at node
        ``k // walks_per_node``.
    """
    num_nodes = transitions.shape[0]
    weights = np.zeros((num_nodes, num_nodes), dtype=np.float64)
    np.add.at(weights, (np.repeat(np.arange(num_nodes), transitions.shape[1]),
                        transitions.ravel()), 1.0)
    # Distinct out-neighbours of each node, ascending, padded at the end (weight 0).
    degree = (weights > 0).sum(axis=1)
    width = int(degree.max())
    neighbors = np.argsort(weights <= 0, axis=1, kind="stable")[:, :width]  # [Q, D]
    nbr_weights = np.take_along_axis(weights, neighbors, axis=1)  # [Q, D], 0 on padding

    first = _cumulative(nbr_weights, degree)                # [Q, D]
    # Second order: state (t, j) means "came from t to v = neighbors[t, j]".
    prev = np.repeat(np.arange(num_nodes), width)           # t per state, [Q * D]
    cur = neighbors.ravel()                                 # v per state
    cand = neighbors[cur]                                   # x candidates, [Q * D, D]
    bias = np.where(cand == prev[:, None], 1.0 / p,
                    np.where(weights[prev[:, None], cand] > 0, 1.0, 1.0 / q))
    second = _cumulative(nbr_weights[cur] * bias, degree[cur])  # [Q * D, D]

    num_walks = num_nodes * walks_per_node
    walks = np.empty((num_walks, walk_length), dtype=np.int64)
    walks[:, 0] = np.repeat(np.arange(num_nodes), walks_per_node)
    slot = _draw(first[walks[:, 0]], rng)
    state = walks[:, 0] * width + slot
    walks[:, 1] = neighbors[walks[:, 0], slot]
    for step in range(2, walk_length):
        slot = _draw(second[state], rng)
        walks[:, step] = neighbors[walks[:, step - 1], slot]
        state = walks[:, step - 1] * width + slot
    return walks


def _cumulative(weights: np.ndarray, degree: np.ndarray) -> np.ndarray:
    """Row-wise cumulative distribution; exactly 1.0 from each row's last real slot on."""
    cum = np.cumsum(weights, axis=1) / weights.sum(axis=1, keepdims=True)
    cum[np.arange(weights.shape[1]) >= degree[:, None] - 1] = 1.0
    return cum


def _draw(cum: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One slot per row of a cumulative table ``[N, D]``."""
    return (cum < rng.random(cum.shape[0])[:, None]).sum(axis=1)


def _cooccurrence(walks: np.ndarray, num_nodes: int, window: int) -> np.ndarray:
    """Counts ``[Q, Q]`` of (center, context) pairs at most ``window`` apart, both directions."""
    counts = np.zeros(num_nodes * num_nodes, dtype=np.float64)
    for offset in range(1, min(window, walks.shape[1] - 1) + 1):
        pairs = walks[:, :-offset] * num_nodes + walks[:, offset:]
        counts += np.bincount(pairs.ravel(), minlength=num_nodes * num_nodes)
    counts = counts.reshape(num_nodes, num_nodes)
    return counts + counts.T


def _train_sgns(
    counts: np.ndarray,
    frequency: np.ndarray,
    *,
    dim: int,
    negative: int,
    epochs: int,
    lr: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Minimize the expected SGNS loss on a co-occurrence matrix; return the input vectors."""
    import torch

    noise = frequency.astype(np.float64) ** _NOISE_POWER
    noise /= noise.sum()
    total = counts.sum()
    positive = torch.from_numpy(counts / total)
    negative_weight = torch.from_numpy(negative * np.outer(counts.sum(axis=1), noise) / total)
    both = positive + negative_weight
    num_nodes = counts.shape[0]
    # word2vec's initialization: small uniform input vectors, zero output vectors.
    center = torch.from_numpy(rng.uniform(-0.5 / dim, 0.5 / dim, size=(num_nodes, dim)))
    context = torch.zeros(num_nodes, dim, dtype=torch.float64)
    center.requires_grad_(True)
    context.requires_grad_(True)
    optimizer = torch.optim.Adam([center, context], lr=lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda t: 1.0 - t / epochs)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            for _ in range(epochs):
                # dL/dS for the score matrix S = U V^T, written out: s(S)(C + W) - C.
                grad_scores = torch.sigmoid(center @ context.T) * both - positive
                center.grad = grad_scores @ context
                context.grad = grad_scores.T @ center
                optimizer.step()
                schedule.step()
            scores = center @ context.T
            loss = -(positive * torch.nn.functional.logsigmoid(scores)
                     + negative_weight * torch.nn.functional.logsigmoid(-scores)).sum()
    finally:
        torch.set_num_threads(threads)
    logger.debug("node2vec: SGNS loss %.6f after %d epochs", float(loss), epochs)
    return center.detach().numpy().astype(np.float32)
