"""Complete deterministic finite automata over named symbols.

A :class:`DFA` is immutable and validated when built. Its accepting states are
the *violation* states of a constraint: a monitor that steps the DFA with the
symbol of every action reports a violation whenever it enters one.

Everything here is numpy; nothing imports torch.
"""

from __future__ import annotations

import logging
import math
import operator
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ._graph import (
    _components,
    _explore,
    _greatest_safe,
    _joint_successors,
    _minimal_table,
    _predecessors,
    _reachable,
    _reversed_edges,
)
from .alphabet import ActionAlphabet, check_symbols
from .drawing import dot_source
from .errors import AlphabetError, AutomataError, UnknownSymbolError

if TYPE_CHECKING:  # pragma: no cover
    import networkx

__all__ = ["DFA", "MAX_PRODUCT_STATES", "product_allowed_table"]

logger = logging.getLogger(__name__)

#: Largest number of joint states :func:`product_allowed_table` builds.
MAX_PRODUCT_STATES = 10**6


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class DFA:
    """An immutable, complete DFA whose accepting states are violations.

    Args:
        symbols: The distinct symbols; column ``s`` of ``transitions`` is
            ``symbols[s]``.
        transitions: Integer array-like ``[Q, S]``: ``transitions[q][s]`` is the
            state after reading ``symbols[s]`` in state ``q``. Stored as a
            read-only int64 numpy array.
        start: The start state.
        accepting: The accepting (violation) states.

    Raises:
        AlphabetError: If a symbol is not a non-empty string of letters, digits,
            ``_`` or ``-``, or symbols repeat.
        AutomataError: If the table is not an integer ``[Q, len(symbols)]``
            array with ``Q >= 1`` and entries in ``[0, Q)``, or ``start`` or
            an accepting state is not a state.

    Equality and hashing are structural (symbols, table, start, accepting);
    since :meth:`minimize` is canonical, ``a.minimize() == b.minimize()`` iff
    ``a`` and ``b`` have the same language over the same symbol order.

    Example:
        >>> # ".* l l" over {l, r}: state 2 is entered by every second l in a row.
        >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
        ...           start=0, accepting={2})
        >>> dfa.accepts(["r", "l", "l"]), dfa.trace(["l", "l", "r"])
        (True, [1, 2, 0])
    """

    symbols: tuple[str, ...]
    transitions: np.ndarray
    start: int
    accepting: frozenset[int]
    _index: dict[str, int] = field(init=False, repr=False, compare=False)
    _hash: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        symbols = check_symbols(self.symbols)
        index = {symbol: i for i, symbol in enumerate(symbols)}
        table = _as_table(self.transitions, len(symbols))
        num_states = table.shape[0]
        start = _as_state(self.start, num_states, "start state")
        if isinstance(self.accepting, (str, bytes)) or not isinstance(self.accepting, Iterable):
            raise AutomataError(
                f"Invalid accepting {self.accepting!r}: expected an iterable of states."
            )
        accepting = frozenset(
            _as_state(q, num_states, "accepting state") for q in self.accepting
        )
        object.__setattr__(self, "symbols", symbols)
        object.__setattr__(self, "transitions", table)
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "accepting", accepting)
        object.__setattr__(self, "_index", index)
        object.__setattr__(
            self,
            "_hash",
            hash((symbols, table.shape, table.tobytes(), start, tuple(sorted(accepting)))),
        )

    # ------------------------------------------------------------------ basics

    @property
    def num_states(self) -> int:
        """The number of states ``Q``."""
        return self.transitions.shape[0]

    @property
    def num_symbols(self) -> int:
        """The number of symbols ``S``."""
        return len(self.symbols)

    @cached_property
    def _accepting_mask(self) -> np.ndarray:
        mask = np.zeros(self.num_states, dtype=bool)
        mask[list(self.accepting)] = True
        mask.flags.writeable = False
        return mask

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DFA):
            return NotImplemented
        return (
            self._hash == other._hash
            and self.symbols == other.symbols
            and self.start == other.start
            and self.accepting == other.accepting
            and np.array_equal(self.transitions, other.transitions)
        )

    def __hash__(self) -> int:
        return self._hash

    def __repr__(self) -> str:
        return (
            f"DFA(num_states={self.num_states}, symbols={list(self.symbols)}, "
            f"start={self.start}, accepting={sorted(self.accepting)})"
        )

    def __reduce__(self):
        return (_rebuild, (self.symbols, np.array(self.transitions), self.start, self.accepting))

    def symbol_index(self, symbol: str) -> int:
        """The column of ``symbol`` in :attr:`transitions`.

        Args:
            symbol: One of :attr:`symbols`.

        Returns:
            Its index.

        Raises:
            UnknownSymbolError: If ``symbol`` is not one of :attr:`symbols`.

        Example:
            >>> DFA(symbols=["l", "r"], transitions=[[0, 0]], start=0,
            ...     accepting=[]).symbol_index("r")
            1
        """
        try:
            return self._index[symbol]
        except (KeyError, TypeError):
            raise UnknownSymbolError(symbol, self.symbols) from None

    def step(self, state: int, symbol: str) -> int:
        """The state after reading one symbol.

        Args:
            state: The current state.
            symbol: The symbol read.

        Returns:
            The next state.

        Raises:
            AutomataError: If ``state`` is not a state.
            UnknownSymbolError: If ``symbol`` is not one of :attr:`symbols`.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.step(1, "l")
            2
        """
        q = _as_state(state, self.num_states, "state")
        return int(self.transitions[q, self.symbol_index(symbol)])

    def trace(self, word: Sequence[str] | str, state: int | None = None) -> list[int]:
        """The states after each prefix of ``word``.

        Args:
            word: A sequence of symbols. A string is split on whitespace, and a
                token that is not a symbol but spells single-character symbols
                stands for them (``"lrl"`` is ``l r l``).
            state: The state to start from; defaults to :attr:`start`.

        Returns:
            A list with ``len(word)`` states: element ``t`` is the state after
            ``word[: t + 1]``.

        Raises:
            AutomataError: If ``state`` is not a state.
            UnknownSymbolError: If a symbol of ``word`` is unknown.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.trace("l l r l")
            [1, 2, 0, 1]
        """
        q = self.start if state is None else _as_state(state, self.num_states, "state")
        rows = self.transitions.tolist()
        out = []
        for s in self._word_indices(word):
            q = rows[q][s]
            out.append(q)
        return out

    def run(self, word: Sequence[str] | str, state: int | None = None) -> int:
        """The state after reading ``word``.

        Args:
            word: A sequence of symbols (or a string, read as in :meth:`trace`).
            state: The state to start from; defaults to :attr:`start`.

        Returns:
            The final state (``state`` itself for the empty word).

        Raises:
            AutomataError: If ``state`` is not a state.
            UnknownSymbolError: If a symbol of ``word`` is unknown.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.run(["l", "r", "l"])
            1
        """
        q = self.start if state is None else _as_state(state, self.num_states, "state")
        trace = self.trace(word, q)
        return trace[-1] if trace else q

    def accepts(self, word: Sequence[str] | str) -> bool:
        """Whether ``word`` is in the language (a violation, for a constraint).

        Args:
            word: A sequence of symbols (or a string, read as in :meth:`trace`).

        Returns:
            True if the run from :attr:`start` ends in an accepting state.

        Raises:
            UnknownSymbolError: If a symbol of ``word`` is unknown.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.accepts(["l", "l"]), dfa.accepts(["l", "r"])
            (True, False)
        """
        return self.run(word) in self.accepting

    def _word_indices(self, word: Sequence[str] | str) -> list[int]:
        if isinstance(word, str):
            tokens: list[str] = []
            for token in word.split():
                if token not in self._index and all(c in self._index for c in token):
                    tokens.extend(token)
                else:
                    tokens.append(token)
            word = tokens
        return [self.symbol_index(s) for s in word]

    # ------------------------------------------------------------ minimization

    def minimize(self) -> DFA:
        """The minimal complete DFA of the same language, canonically numbered.

        Unreachable states are dropped, equivalent states merged (Moore's
        partition refinement, vectorized), and the states numbered
        breadth-first from the start, visiting successors in :attr:`symbols`
        order. Two DFAs with the same language and symbol order therefore
        minimize to identical tables.

        Returns:
            The minimal DFA (start state 0).

        Example:
            >>> # States 1 and 2 are equivalent; state 3 is unreachable.
            >>> dfa = DFA(symbols=["a"], transitions=[[1], [2], [1], [0]],
            ...           start=0, accepting={1, 2})
            >>> m = dfa.minimize()
            >>> m.num_states, m.transitions.tolist(), sorted(m.accepting)
            (2, [[1], [1]], [1])
        """
        return self._minimized

    @cached_property
    def _minimized(self) -> DFA:
        table, start, accepting = _minimal_table(
            self.transitions, self.start, self._accepting_mask
        )
        result = DFA(symbols=self.symbols, transitions=table, start=start, accepting=accepting)
        return self if result == self else result

    def is_minimal(self) -> bool:
        """Whether no DFA with fewer states has this language.

        The numbering is not checked: a minimal DFA need not be canonical.

        Returns:
            True if every state is reachable and no two states are equivalent.

        Example:
            >>> DFA(symbols=["a"], transitions=[[1], [1]], start=0,
            ...     accepting={1}).is_minimal()
            True
        """
        return self.minimize().num_states == self.num_states

    # --------------------------------------------------------------- algebra

    def complement(self) -> DFA:
        """The DFA of the complement language (also ``~dfa``).

        Returns:
            The minimized complement.

        Example:
            >>> dfa = DFA(symbols=["a"], transitions=[[1], [1]], start=0, accepting={1})
            >>> (~dfa).accepts([]), (~dfa).accepts(["a"])
            (True, False)
        """
        accepting = np.flatnonzero(~self._accepting_mask).tolist()
        return DFA(
            symbols=self.symbols, transitions=self.transitions, start=self.start,
            accepting=accepting,
        ).minimize()

    def __invert__(self) -> DFA:
        return self.complement()

    def intersection(self, other: DFA, *, max_states: int | None = None) -> DFA:
        """The DFA of words in both languages (also ``a & b``).

        Args:
            other: A DFA over the same set of symbols (in any order).
            max_states: If given, the most product states to build before
                giving up (the product of ``Q1`` and ``Q2`` states can have up
                to ``Q1 * Q2``); None builds it whatever its size.

        Returns:
            The minimized product, over ``self.symbols`` in this order.

        Raises:
            AlphabetError: If the symbol sets differ.
            StateLimitError: If the product has more than ``max_states``
                states reachable from the start.

        Example:
            >>> a = DFA(symbols=["x", "y"], transitions=[[1, 0], [1, 0]], start=0,
            ...         accepting={1})  # ends in x
            >>> b = DFA(symbols=["y", "x"], transitions=[[0, 1], [1, 1]], start=0,
            ...         accepting={1})  # contains x
            >>> (a & b).accepts("y x"), (a & b).accepts("x y")
            (True, False)
        """
        return self._product(other, operator.and_, max_states=max_states)

    def __and__(self, other: DFA) -> DFA:
        return self.intersection(other)

    def union(self, other: DFA) -> DFA:
        """The DFA of words in either language (also ``a | b``).

        Args:
            other: A DFA over the same set of symbols (in any order).

        Returns:
            The minimized product, over ``self.symbols`` in this order.

        Raises:
            AlphabetError: If the symbol sets differ.

        Example:
            >>> a = DFA(symbols=["x", "y"], transitions=[[1, 2], [2, 2], [2, 2]],
            ...         start=0, accepting={1})  # exactly "x"
            >>> b = DFA(symbols=["x", "y"], transitions=[[2, 1], [2, 2], [2, 2]],
            ...         start=0, accepting={1})  # exactly "y"
            >>> u = a | b
            >>> u.accepts("x"), u.accepts("y"), u.accepts("x y"), u.num_states
            (True, True, False, 3)
        """
        return self._product(other, operator.or_)

    def __or__(self, other: DFA) -> DFA:
        return self.union(other)

    def is_equivalent(self, other: DFA) -> bool:
        """Whether both DFAs have the same language.

        Args:
            other: A DFA over the same set of symbols (in any order).

        Returns:
            True if no word is accepted by exactly one of them.

        Raises:
            AlphabetError: If the symbol sets differ.

        Example:
            >>> a = DFA(symbols=["a"], transitions=[[1], [0]], start=0, accepting={0})
            >>> b = DFA(symbols=["a"], transitions=[[1], [2], [3], [0]], start=0,
            ...         accepting={0, 2})
            >>> a.is_equivalent(b)
            True
        """
        return self._product(other, operator.xor, minimize=False).is_empty()

    def is_empty(self) -> bool:
        """Whether the language is empty (no word is ever a violation).

        Returns:
            True if no accepting state is reachable from the start.

        Example:
            >>> DFA(symbols=["a"], transitions=[[0], [1]], start=0,
            ...     accepting={1}).is_empty()
            True
        """
        return not bool(self._accepting_mask[_reachable(self.transitions, self.start)].any())

    def _aligned(self, other: DFA) -> np.ndarray:
        """``other.transitions`` with its columns in ``self.symbols`` order."""
        if not isinstance(other, DFA):
            raise AutomataError(f"Expected a DFA, got {type(other).__name__}: {other!r}.")
        if set(self.symbols) != set(other.symbols):
            raise AlphabetError(
                f"Mismatched alphabets: {list(self.symbols)} and {list(other.symbols)}; "
                "expected the same set of symbols (only in "
                f"the first: {sorted(set(self.symbols) - set(other.symbols))}, only in the "
                f"second: {sorted(set(other.symbols) - set(self.symbols))})."
            )
        return other.transitions[:, [other._index[s] for s in self.symbols]]

    def _product(
        self,
        other: DFA,
        op: Callable[[np.ndarray, np.ndarray], np.ndarray],
        minimize: bool = True,
        max_states: int | None = None,
    ) -> DFA:
        tables = [self.transitions, self._aligned(other)]
        states, table, _ = _explore(tables, [self.start, other.start], max_states=max_states)
        first, second = _components(states, [self.num_states, other.num_states])
        accepting = op(self._accepting_mask[first], other._accepting_mask[second])
        result = DFA(
            symbols=self.symbols, transitions=table,
            start=int(np.searchsorted(states, self.start * other.num_states + other.start)),
            accepting=np.flatnonzero(accepting).tolist(),
        )
        return result.minimize() if minimize else result

    # -------------------------------------------------------------- analysis

    @cached_property
    def _safe_mask(self) -> np.ndarray:
        mask = _greatest_safe(self.transitions, ~self._accepting_mask)
        mask.flags.writeable = False
        return mask

    def safe_states(self) -> frozenset[int]:
        """States from which some infinite word never enters an accepting state.

        The greatest fixed point of "non-accepting with a safe successor".

        Returns:
            The safe states.

        Example:
            >>> # ".* l ." over {l, r}: after an l, every symbol is a violation.
            >>> dfa = DFA(symbols=["l", "r"],
            ...           transitions=[[1, 0], [3, 2], [1, 0], [3, 2]],
            ...           start=0, accepting={2, 3})
            >>> sorted(dfa.safe_states()), sorted(dfa.dead_ends())
            ([0], [1])
        """
        return frozenset(np.flatnonzero(self._safe_mask).tolist())

    def dead_ends(self) -> frozenset[int]:
        """Non-accepting states from which every infinite word reaches a violation.

        Returns:
            The non-accepting states that are not :meth:`safe_states`.

        Example:
            >>> dfa = DFA(symbols=["a"], transitions=[[1], [2], [2]], start=0,
            ...           accepting={2})
            >>> sorted(dfa.dead_ends())
            [0, 1]
        """
        return frozenset(np.flatnonzero(~self._safe_mask & ~self._accepting_mask).tolist())

    def shortest_violating_word(self, state: int | None = None) -> tuple[str, ...] | None:
        """The shortest non-empty word that leads from ``state`` into a violation.

        Ties are broken by :attr:`symbols` order (the first such word in
        breadth-first order), so the answer is deterministic.

        Args:
            state: The state to start from; defaults to :attr:`start`.

        Returns:
            The word, or None if no accepting state is reachable.

        Raises:
            AutomataError: If ``state`` is not a state.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.shortest_violating_word(), dfa.shortest_violating_word(2)
            (('l', 'l'), ('l',))
        """
        q0 = self.start if state is None else _as_state(state, self.num_states, "state")
        rows = self.transitions.tolist()
        parent: dict[int, tuple[int, int]] = {}
        queue = [q0]
        head = 0
        while head < len(queue):
            q = queue[head]
            head += 1
            for s, t in enumerate(rows[q]):
                if t in parent:
                    continue
                parent[t] = (q, s)
                if t in self.accepting:
                    # Only the root's expansion records q0 as a parent: when q0 is
                    # found again, all its successors have been seen already.
                    word = []
                    while True:
                        p, sym = parent[t]
                        word.append(self.symbols[sym])
                        if p == q0:
                            return tuple(reversed(word))
                        t = p
                queue.append(t)
        return None

    def distance_to_violation(self) -> np.ndarray:
        """Per state, the length of :meth:`shortest_violating_word` (-1 if none).

        Returns:
            int64 array ``[Q]``.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.distance_to_violation().tolist()
            [2, 1, 1]
        """
        table, accepting = self.transitions, self._accepting_mask
        sources, targets = _reversed_edges(table)
        # reach[q]: length of the shortest word, possibly empty, from q into F.
        reach = np.where(accepting, 0, -1).astype(np.int64)
        frontier, level = np.flatnonzero(accepting), 0
        while frontier.size:
            level += 1
            found = np.unique(_predecessors(sources, targets, frontier))
            frontier = found[reach[found] < 0]
            reach[frontier] = level
        successors = np.where(reach[table] < 0, self.num_states + 1, reach[table])
        distance = 1 + successors.min(axis=1)
        distance[distance > self.num_states] = -1
        return distance.astype(np.int64)

    # ------------------------------------------------------ per-action tables

    def _action_columns(self, alphabet: ActionAlphabet) -> np.ndarray:
        if not isinstance(alphabet, ActionAlphabet):
            raise AlphabetError(
                f"Expected an ActionAlphabet, got {type(alphabet).__name__}: {alphabet!r}."
            )
        missing = [s for s in alphabet.symbols if s not in self._index]
        if missing:
            raise AlphabetError(
                f"Alphabet symbol(s) {missing} are not symbols of the DFA: expected every "
                f"symbol of the alphabet {list(alphabet.symbols)} to be one of the DFA's "
                f"symbols {list(self.symbols)}."
            )
        columns = np.array([self._index[s] for s in alphabet.symbols], dtype=np.int64)
        return columns[alphabet.symbol_ids]

    def action_table(self, alphabet: ActionAlphabet) -> np.ndarray:
        """The next state for every state and action.

        Args:
            alphabet: An alphabet whose symbols are all DFA symbols.

        Returns:
            int64 array ``[Q, A]``.

        Raises:
            AlphabetError: If an alphabet symbol is not a DFA symbol.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.action_table(ActionAlphabet(["r", "l", "l"])).tolist()
            [[0, 1, 1], [0, 2, 2], [0, 2, 2]]
        """
        return np.ascontiguousarray(self.transitions[:, self._action_columns(alphabet)])

    def violation_table(self, alphabet: ActionAlphabet) -> np.ndarray:
        """Whether each action in each state enters an accepting state.

        Args:
            alphabet: An alphabet whose symbols are all DFA symbols.

        Returns:
            bool array ``[Q, A]``.

        Raises:
            AlphabetError: If an alphabet symbol is not a DFA symbol.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> dfa.violation_table(ActionAlphabet(["l", "r"])).tolist()
            [[False, False], [True, False], [True, False]]
        """
        return self._accepting_mask[self.action_table(alphabet)]

    def allowed_table(self, alphabet: ActionAlphabet, lookahead: bool = True) -> np.ndarray:
        """Which actions are allowed in each state.

        Args:
            alphabet: An alphabet whose symbols are all DFA symbols.
            lookahead: If True, an action is allowed iff it leads to a state
                from which some infinite sequence *of the alphabet's actions*
                never enters an accepting state (no violation now, no dead
                end). These are the :meth:`safe_states` when the actions cover
                every DFA symbol; a symbol no action produces cannot keep the
                agent safe. Otherwise iff it does not enter an accepting state.

        Returns:
            bool array ``[Q, A]``. A row may be all False (fallbacks are the
            caller's business).

        Raises:
            AlphabetError: If an alphabet symbol is not a DFA symbol.

        Example:
            >>> dfa = DFA(symbols=["l", "r"],
            ...           transitions=[[1, 0], [3, 2], [1, 0], [3, 2]],
            ...           start=0, accepting={2, 3})  # ".* l ."
            >>> alphabet = ActionAlphabet(["l", "r"])
            >>> dfa.allowed_table(alphabet, lookahead=False)[0].tolist()
            [True, True]
            >>> dfa.allowed_table(alphabet)[0].tolist()
            [False, True]
        """
        actions = self.action_table(alphabet)
        if not lookahead:
            return ~self._accepting_mask[actions]
        # safe states of the DFA restricted to the symbols the actions produce
        return _greatest_safe(actions, ~self._accepting_mask)[actions]

    # ---------------------------------------------------------------- export

    def _edges(self) -> dict[tuple[int, int], tuple[str, ...]]:
        edges: dict[tuple[int, int], list[str]] = {}
        for q, row in enumerate(self.transitions.tolist()):
            for s, t in enumerate(row):
                edges.setdefault((q, t), []).append(self.symbols[s])
        return {edge: tuple(symbols) for edge, symbols in edges.items()}

    def to_networkx(self) -> networkx.DiGraph:
        """The DFA as a :class:`networkx.DiGraph` (networkx is imported lazily).

        Returns:
            A graph with one node per state (attributes ``start``,
            ``accepting``, ``dead_end``, all bool) and one edge per pair of
            states joined by some symbol (attribute ``symbols``: the tuple of
            those symbols in symbol order, and ``label``: them joined by
            ``", "``). Graph attributes: ``symbols`` and ``start``.

        Example:
            >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
            ...           start=0, accepting={2})
            >>> g = dfa.to_networkx()
            >>> g.edges[0, 0]["symbols"], g.nodes[2]["accepting"]
            (('r',), True)
        """
        import networkx as nx

        graph = nx.DiGraph(symbols=self.symbols, start=self.start)
        dead = self.dead_ends()
        for q in range(self.num_states):
            graph.add_node(
                q, start=q == self.start, accepting=q in self.accepting, dead_end=q in dead
            )
        for (q, t), symbols in self._edges().items():
            graph.add_edge(q, t, symbols=symbols, label=", ".join(symbols))
        return graph

    def to_dot(self) -> str:
        """The DFA in Graphviz DOT.

        Accepting states are double circles, dead ends are dashed, an arrow
        from an invisible point marks the start, and each edge is labelled with
        the symbols that take it.

        Returns:
            The DOT source.

        Example:
            >>> dfa = DFA(symbols=["a", "b"], transitions=[[1, 0], [1, 1]], start=0,
            ...           accepting={1})
            >>> print(dfa.to_dot())
            digraph DFA {
              rankdir=LR;
              node [shape=circle];
              __start [shape=point];
              __start -> 0;
              1 [shape=doublecircle];
              0 -> 1 [label="a"];
              0 -> 0 [label="b"];
              1 -> 1 [label="a, b"];
            }
        """
        labels = {edge: ", ".join(symbols) for edge, symbols in self._edges().items()}
        return dot_source(num_states=self.num_states, start=self.start,
                          accepting=self.accepting, dead_ends=self.dead_ends(),
                          edge_labels=labels)


def product_allowed_table(
    dfas: Sequence[DFA], alphabet: ActionAlphabet, lookahead: bool = True
) -> np.ndarray:
    """The actions allowed in every joint state of several constraints.

    The joint state of ``(q_1, ..., q_n)`` is the row-major index
    ``(...(q_1 * Q_2 + q_2) * Q_3 + ...) + q_n`` (``q_1`` most significant).

    Without lookahead an action is allowed iff no DFA enters an accepting
    state. With lookahead, an action is allowed iff it leads to a *safe* joint
    state: one with no component accepting from which some infinite sequence
    of the alphabet's actions never violates any constraint. The safe set is
    the greatest fixed point of "no component accepting, with a safe
    successor", solved on the whole product ``Q_1 x ... x Q_n``, so every row
    is exact, for the joint states reachable from the joint start and for
    those the monitors reach only through a violation (a ``"none"``-mode DFA
    in its accepting state, a ``"partial"``-mode one back at its start while
    the others are not). This is the safety game of
    :func:`~torchrl_fl.automata.product_game` with one label.

    Args:
        dfas: The constraints' DFAs, at least one.
        alphabet: The action alphabet shared by all constraints; its symbols
            must be symbols of every DFA.
        lookahead: Whether to mask dead ends too.

    Returns:
        bool array ``[prod(Q_i), A]``. Rows may be all False.

    Raises:
        AutomataError: If ``dfas`` is empty or holds a non-DFA, or the product
            has more than :data:`MAX_PRODUCT_STATES` joint states.
        AlphabetError: If an alphabet symbol is not a symbol of some DFA.

    Example:
        >>> alphabet = ActionAlphabet(["l", "r"])
        >>> no_ll = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 0]],
        ...             start=0, accepting={2})
        >>> no_rr = DFA(symbols=["l", "r"], transitions=[[0, 1], [0, 2], [0, 2]],
        ...             start=0, accepting={2})
        >>> table = product_allowed_table([no_ll, no_rr], alphabet)
        >>> table.shape, table[0 * 3 + 0].tolist(), table[1 * 3 + 0].tolist()
        ((9, 2), [True, True], [False, True])
        >>> table[2 * 3 + 0].tolist()   # no_ll in its accepting state: the next step counts
        [False, True]
    """
    if isinstance(dfas, DFA) or not isinstance(dfas, Sequence) or len(dfas) == 0:
        raise AutomataError(f"Invalid dfas {dfas!r}: expected a non-empty sequence of DFA.")
    for i, dfa in enumerate(dfas):
        if not isinstance(dfa, DFA):
            raise AutomataError(
                f"Invalid dfas[{i}] {dfa!r}: expected a DFA, got {type(dfa).__name__}."
            )
    sizes = [dfa.num_states for dfa in dfas]
    total = math.prod(sizes)
    if total > MAX_PRODUCT_STATES:
        raise AutomataError(
            f"The product of {len(dfas)} DFAs with {sizes} states has {total} joint states: "
            f"expected at most {MAX_PRODUCT_STATES}. Minimize the DFAs, or combine fewer "
            "constraints."
        )
    if not lookahead or len(dfas) == 1:  # one-step tables AND exactly; one DFA is its product
        combined = np.ones(sizes + [alphabet.num_actions], dtype=bool)
        for i, dfa in enumerate(dfas):
            shape = [1] * len(dfas) + [alphabet.num_actions]
            shape[i] = sizes[i]
            combined &= dfa.allowed_table(alphabet, lookahead).reshape(shape)
        return combined.reshape(total, alphabet.num_actions)
    # One column per distinct symbol: actions that share a symbol share their successors.
    _, first_action = np.unique(alphabet.symbol_ids, return_index=True)
    tables = [dfa.action_table(alphabet)[:, first_action] for dfa in dfas]
    successors, bad = _joint_successors(tables, [dfa._accepting_mask for dfa in dfas])
    safe = _greatest_safe(successors, ~bad)
    return np.ascontiguousarray(safe[successors][:, alphabet.symbol_ids])


# ----------------------------------------------------------------- helpers


def _rebuild(symbols, transitions, start, accepting) -> DFA:
    return DFA(symbols=symbols, transitions=transitions, start=start, accepting=accepting)


def _as_state(value: object, num_states: int, what: str) -> int:
    try:
        if isinstance(value, bool):
            raise TypeError
        q = operator.index(value)
    except TypeError:
        raise AutomataError(
            f"Invalid {what} {value!r}: expected an int in [0, {num_states})."
        ) from None
    if not 0 <= q < num_states:
        raise AutomataError(f"Invalid {what} {q}: expected an int in [0, {num_states}).")
    return q


def _as_table(transitions: object, num_symbols: int) -> np.ndarray:
    try:
        array = np.asarray(transitions)
    except (ValueError, TypeError):
        raise AutomataError(
            f"Invalid transitions {transitions!r}: expected a rectangular integer array "
            f"[num_states, {num_symbols}]."
        ) from None
    if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] != num_symbols:
        raise AutomataError(
            f"Invalid transitions shape {tuple(array.shape)}: expected [num_states, "
            f"{num_symbols}] with num_states >= 1 (one column per symbol)."
        )
    if array.dtype == bool or not np.issubdtype(array.dtype, np.integer):
        raise AutomataError(
            f"Invalid transitions dtype {array.dtype}: expected integer state indices."
        )
    num_states = array.shape[0]
    bad = (array < 0) | (array >= num_states)
    if bad.any():
        q, s = (int(i) for i in np.argwhere(bad)[0])
        raise AutomataError(
            f"Invalid transition transitions[{q}][{s}] = {array[q, s]}: expected a state "
            f"in [0, {num_states})."
        )
    table = np.array(array, dtype=np.int64, copy=True)
    table.flags.writeable = False
    return table
