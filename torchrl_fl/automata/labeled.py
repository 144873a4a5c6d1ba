"""DFAs over step symbols: an action symbol together with the labels of a state.

A state-conditioned constraint reads, at each step, the action's symbol and
the *minterm* of the propositions it uses (their truth values in the
observation the action was chosen in). :class:`LabeledDFA` is a plain
:class:`~torchrl_fl.automata.dfa.DFA` over those step symbols, with the
structure of its alphabet: the action symbols, the used propositions and
the possible minterms. Column ``s * M + m`` of the DFA is action symbol
``s`` with minterm ``m`` (``M`` minterms), named ``<symbol>__<bits>``
(``f__10``: ``f`` with the first used proposition true and the second false).

The lookahead mask cannot know the labels of future steps. It solves a
**safety game**: the environment picks the labels, the agent the action; a
state is *winning* if it is not accepting and, for every possible minterm,
some action leads to a winning state. See :meth:`LabeledDFA.winning_states`.

Everything here is numpy; nothing imports torch.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ._graph import _joint_successors
from .alphabet import ActionAlphabet, check_symbols
from .dfa import DFA
from .drawing import dot_source
from .errors import AlphabetError, AutomataError, UnknownSymbolError
from .propositions import PropositionError, Propositions

__all__ = ["LabeledDFA", "product_game", "step_symbol", "winning_mask"]


def step_symbol(symbol: str, minterm: Sequence[bool]) -> str:
    """The name of a step symbol: ``symbol`` alone, or ``symbol__<bits>``.

    Example:
        >>> step_symbol("f", (True, False)), step_symbol("f", ())
        ('f__10', 'f')
    """
    if not minterm:
        return symbol
    return f"{symbol}__{''.join('1' if v else '0' for v in minterm)}"


def winning_mask(table: np.ndarray, losing: np.ndarray) -> np.ndarray:
    """The safety game's winning states, for a table ``[Q, M, A]`` of next states.

    The environment picks the minterm (axis 1), the agent the action (axis 2).
    The winning set is the greatest ``W`` inside ``~losing`` such that from
    every state of ``W``, for every minterm, some action leads into ``W``.

    Args:
        table: int array ``[Q, M, A]``.
        losing: bool array ``[Q]`` (the accepting states).

    Returns:
        bool array ``[Q]``.

    Example:
        >>> # state 1 loses under minterm 1 whatever the action: 0 -a-> 1 loses too.
        >>> t = np.array([[[1, 0], [0, 0]], [[1, 1], [2, 2]], [[2, 2], [2, 2]]])
        >>> winning_mask(t, np.array([False, False, True])).tolist()
        [True, False, False]
    """
    win = ~np.asarray(losing, dtype=bool)
    while True:
        keep = win & win[table].any(axis=2).all(axis=1)
        if np.array_equal(keep, win):
            return keep
        win = keep


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class LabeledDFA:
    """A DFA over step symbols ``(action symbol, minterm)``, with that structure.

    Args:
        dfa: The DFA; its symbols must be the step symbols of ``actions`` and
            ``minterms`` in order (action major, minterm minor), see
            :func:`step_symbol`.
        actions: The action symbols.
        propositions: The declarations the minterms come from.
        used: The propositions the DFA reads, in declaration order.
        minterms: The possible truth assignments to ``used``, in binary order
            (see :meth:`Propositions.minterms`).

    Raises:
        AutomataError: If the DFA's symbols are not the step symbols, or the
            minterms are not those of ``used`` under ``propositions``.

    Example:
        >>> from torchrl_fl.automata import compile_guarded
        >>> props = Propositions(["alien"])
        >>> ldfa = compile_guarded(".* f<!alien>", ["n", "f"], props)
        >>> ldfa.dfa.symbols, ldfa.num_labels
        (('n__0', 'n__1', 'f__0', 'f__1'), 2)
        >>> ldfa.accepts([("n", {"alien"}), ("f", set())])
        True
    """

    dfa: DFA
    actions: tuple[str, ...]
    propositions: Propositions
    used: tuple[str, ...]
    minterms: tuple[tuple[bool, ...], ...]

    def __post_init__(self) -> None:
        if not isinstance(self.dfa, DFA):
            raise AutomataError(f"Invalid dfa {self.dfa!r}: expected a DFA.")
        if not isinstance(self.propositions, Propositions):
            raise AutomataError(
                f"Invalid propositions {self.propositions!r}: expected a Propositions."
            )
        actions = check_symbols(self.actions, "actions")
        used = self.propositions.check_used(self.used)
        if used != tuple(self.used):
            raise AutomataError(
                f"Invalid used propositions {list(self.used)}: expected distinct declared "
                f"names in declaration order, {list(used)}."
            )
        minterms = tuple(tuple(bool(v) for v in m) for m in self.minterms)
        if minterms != self.propositions.minterms(used):
            raise AutomataError(
                f"Invalid minterms {minterms!r}: expected the possible assignments of "
                f"{list(used)}, {self.propositions.minterms(used)!r}."
            )
        expected = tuple(step_symbol(s, m) for s in actions for m in minterms)
        if self.dfa.symbols != expected:
            raise AutomataError(
                f"Invalid DFA symbols {list(self.dfa.symbols)}: expected the step symbols "
                f"{list(expected)}."
            )
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "used", used)
        object.__setattr__(self, "minterms", minterms)

    # ------------------------------------------------------------------ basics
    @property
    def num_states(self) -> int:
        """The number of states ``Q``."""
        return self.dfa.num_states

    @property
    def start(self) -> int:
        """The start state."""
        return self.dfa.start

    @property
    def accepting(self) -> frozenset[int]:
        """The accepting (violation) states."""
        return self.dfa.accepting

    @property
    def num_labels(self) -> int:
        """The number of possible minterms ``M``."""
        return len(self.minterms)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LabeledDFA):
            return NotImplemented
        return (self.dfa, self.actions, self.propositions, self.used) == (
            other.dfa, other.actions, other.propositions, other.used
        )

    def __hash__(self) -> int:
        return hash((self.dfa, self.actions, self.used))

    def __repr__(self) -> str:
        return (
            f"LabeledDFA(num_states={self.num_states}, actions={list(self.actions)}, "
            f"used={list(self.used)}, num_labels={self.num_labels}, "
            f"accepting={sorted(self.accepting)})"
        )

    @cached_property
    def _minterm_index(self) -> dict[tuple[bool, ...], int]:
        return {m: i for i, m in enumerate(self.minterms)}

    def label_index(self, labels: Iterable[str] | Mapping[str, bool]) -> int:
        """The index of the minterm that ``labels`` give the used propositions.

        Args:
            labels: The propositions that hold (an iterable of names), or a
                mapping from name to bool; names the DFA does not use are
                ignored, but they must be declared.

        Returns:
            The minterm's index in :attr:`minterms`.

        Raises:
            UnknownPropositionError: If a name was not declared.
            PropositionError: If the labels break the declarations.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> ldfa = compile_guarded(".* f<a & !b>", ["f"], Propositions(["a", "b", "c"]))
            >>> ldfa.label_index({"a", "c"}), ldfa.label_index({"b": True})
            (2, 1)
        """
        if isinstance(labels, Mapping):
            true = set()
            for name, value in labels.items():
                self.propositions.index(name)
                if bool(value):
                    true.add(name)
        elif isinstance(labels, str):
            raise PropositionError(
                f"Invalid labels {labels!r}: expected a set of proposition names or a "
                "mapping from name to bool."
            )
        else:
            true = set()
            for name in labels:
                self.propositions.index(name)
                true.add(name)
        minterm = tuple(name in true for name in self.used)
        index = self._minterm_index.get(minterm)
        if index is None:
            raise PropositionError(
                f"Labels {sorted(true)} give {dict(zip(self.used, minterm, strict=True))}, "
                f"which the declarations {self.propositions!r} rule out; expected one of "
                f"{list(self.minterms)}."
            )
        return index

    def step_index(self, symbol: str, labels: Iterable[str] | Mapping[str, bool]) -> int:
        """The DFA column of ``symbol`` under ``labels``.

        Raises:
            UnknownSymbolError: If ``symbol`` is not an action symbol.
        """
        try:
            s = self.actions.index(symbol)
        except ValueError:
            raise UnknownSymbolError(symbol, self.actions) from None
        return s * self.num_labels + self.label_index(labels)

    def trace(self, word: Iterable[tuple[str, Iterable[str] | Mapping[str, bool]]],
              state: int | None = None) -> list[int]:
        """The states after each step of ``word``, a sequence of ``(symbol, labels)``.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> ldfa = compile_guarded(".* f<x>", ["n", "f"], Propositions(["x"]))
            >>> ldfa.trace([("f", set()), ("f", {"x"})])
            [0, 1]
        """
        q = self.dfa.start if state is None else state
        rows = self.dfa.transitions
        out = []
        for symbol, labels in word:
            q = int(rows[q, self.step_index(symbol, labels)])
            out.append(q)
        return out

    def accepts(self, word: Iterable[tuple[str, Iterable[str] | Mapping[str, bool]]]) -> bool:
        """Whether the word of ``(symbol, labels)`` steps is in the language."""
        states = self.trace(word)
        return (states[-1] if states else self.dfa.start) in self.dfa.accepting

    # --------------------------------------------------------------- tables
    @cached_property
    def step_table(self) -> np.ndarray:
        """int64 ``[Q, S, M]``: the next state per state, action symbol and minterm."""
        table = self.dfa.transitions.reshape(self.num_states, len(self.actions), self.num_labels)
        table = np.ascontiguousarray(table)
        table.flags.writeable = False
        return table

    def _columns(self, alphabet: ActionAlphabet) -> np.ndarray:
        if not isinstance(alphabet, ActionAlphabet):
            raise AlphabetError(
                f"Expected an ActionAlphabet, got {type(alphabet).__name__}: {alphabet!r}."
            )
        missing = [s for s in alphabet.symbols if s not in self.actions]
        if missing:
            raise AlphabetError(
                f"Alphabet symbol(s) {missing} are not action symbols of the DFA: expected "
                f"each to be one of {list(self.actions)}."
            )
        columns = np.array([self.actions.index(s) for s in alphabet.symbols], dtype=np.int64)
        return columns[alphabet.symbol_ids]

    def action_table(self, alphabet: ActionAlphabet) -> np.ndarray:
        """int64 ``[Q, M, A]``: the next state per state, minterm and action.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> ldfa = compile_guarded(".* f<x>", ["n", "f"], Propositions(["x"]))
            >>> ldfa.action_table(ActionAlphabet(["n", "f"]))[0].tolist()
            [[0, 0], [0, 1]]
        """
        columns = self._columns(alphabet)
        return np.ascontiguousarray(self.step_table[:, columns, :].transpose(0, 2, 1))

    @cached_property
    def _accepting_mask(self) -> np.ndarray:
        mask = np.zeros(self.num_states, dtype=bool)
        mask[list(self.accepting)] = True
        return mask

    def violation_table(self, alphabet: ActionAlphabet) -> np.ndarray:
        """Bool ``[Q, M, A]``: whether the action under the minterm enters an accepting state."""
        return self._accepting_mask[self.action_table(alphabet)]

    def winning_states(self, alphabet: ActionAlphabet | None = None) -> frozenset[int]:
        """The states from which the agent can avoid every violation, whatever the labels.

        The greatest fixed point of "not accepting, and for every possible
        minterm some action (of ``alphabet``; default: every action symbol)
        leads to a winning state".

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> # after an n under x, every step violates
            >>> ldfa = compile_guarded(".* n<x> .", ["n", "f"], Propositions(["x"]))
            >>> sorted(ldfa.winning_states())
            [0]
        """
        if alphabet is None:
            alphabet = ActionAlphabet(list(self.actions))
        mask = winning_mask(self.action_table(alphabet), self._accepting_mask)
        return frozenset(np.flatnonzero(mask).tolist())

    def distance_to_violation(self) -> np.ndarray:
        """Per state, the fewest steps into a violation, the labels the worst allowed (-1: never).

        The length of the shortest non-empty word of step symbols from the
        state into an accepting state: the quickest violation when the actions
        and the labels (any minterm the declarations allow) both lead there.
        For a pattern without guards it is
        :meth:`DFA.distance_to_violation <torchrl_fl.automata.DFA.distance_to_violation>`
        of the action-only DFA.

        Returns:
            int64 array ``[Q]``.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> # f<x> then f violates: 2 steps from the start, 1 after an f under x
            >>> ldfa = compile_guarded(".* f<x> f", ["n", "f"], Propositions(["x"]))
            >>> after = ldfa.trace([("f", {"x"})])[-1]
            >>> ldfa.distance_to_violation()[[ldfa.start, after]].tolist()
            [2, 1]
        """
        return self.dfa.distance_to_violation()

    def allowed_table(self, alphabet: ActionAlphabet, lookahead: bool = True) -> np.ndarray:
        """Bool ``[Q, M, A]``: the actions allowed in each state under each minterm.

        Args:
            alphabet: An alphabet whose symbols are all action symbols.
            lookahead: If True, an action is allowed iff it leads to a winning
                state of the safety game (see :meth:`winning_states`);
                otherwise iff it does not enter an accepting state.

        Returns:
            bool array ``[Q, M, A]``; rows may be all False.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> ldfa = compile_guarded(".* n<x> .", ["n", "f"], Propositions(["x"]))
            >>> alphabet = ActionAlphabet(["n", "f"])
            >>> ldfa.allowed_table(alphabet, lookahead=False)[0].tolist()
            [[True, True], [True, True]]
            >>> ldfa.allowed_table(alphabet)[0].tolist()
            [[True, True], [False, True]]
        """
        actions = self.action_table(alphabet)
        if not lookahead:
            return ~self._accepting_mask[actions]
        return winning_mask(actions, self._accepting_mask)[actions]

    # ---------------------------------------------------------------- export
    def guard_text(self, minterms: Iterable[int]) -> str:
        """A guard that holds exactly under the given minterm indices.

        ``true`` for all of them, a single literal where one suffices, else the
        minterms joined by ``|``.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> ldfa = compile_guarded(".* f<a & !b>", ["f"], Propositions(["a", "b"]))
            >>> ldfa.guard_text([2, 3]), ldfa.guard_text([2]), ldfa.guard_text(range(4))
            ('a', 'a & !b', 'true')
        """
        chosen = sorted(set(minterms))
        if len(chosen) == self.num_labels:
            return "true"
        if not chosen:
            return "false"
        chosen_set = set(chosen)
        for j, name in enumerate(self.used):
            for value in (True, False):
                holds = {i for i, m in enumerate(self.minterms) if m[j] == value}
                if holds == chosen_set:
                    return name if value else f"!{name}"
        parts = [
            " & ".join(n if v else f"!{n}" for n, v in zip(self.used, self.minterms[i],
                                                            strict=True))
            for i in chosen
        ]
        return parts[0] if len(parts) == 1 else " | ".join(f"({p})" for p in parts)

    def edge_labels(self) -> dict[tuple[int, int], str]:
        """Per pair of states joined by some step, a label such as ``f<!alien>, l r``.

        Action symbols taking the edge under the same minterms are grouped;
        the guard is left out where it is ``true``.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> ldfa = compile_guarded(".* f<x>", ["n", "f"], Propositions(["x"]))
            >>> ldfa.edge_labels()[(0, 1)], ldfa.edge_labels()[(0, 0)]
            ('f<x>', 'n, f<!x>')
        """
        table = self.step_table
        edges: dict[tuple[int, int], dict[tuple[int, ...], list[str]]] = {}
        for q in range(self.num_states):
            for s, symbol in enumerate(self.actions):
                by_target: dict[int, list[int]] = {}
                for m in range(self.num_labels):
                    by_target.setdefault(int(table[q, s, m]), []).append(m)
                for t, ms in by_target.items():
                    edges.setdefault((q, t), {}).setdefault(tuple(ms), []).append(symbol)
        out = {}
        for edge, groups in edges.items():
            parts = []
            for ms, symbols in groups.items():
                guard = self.guard_text(ms)
                head = " ".join(symbols) if len(symbols) == 1 or guard == "true" else (
                    "[" + " ".join(symbols) + "]"
                )
                parts.append(head if guard == "true" else f"{head}<{guard}>")
            out[edge] = ", ".join(parts)
        return out

    def to_dot(self) -> str:
        """The DFA in Graphviz DOT, each edge labelled with its actions and guards.

        Example:
            >>> from torchrl_fl.automata import compile_guarded
            >>> ldfa = compile_guarded(".* f<x>", ["n", "f"], Propositions(["x"]))
            >>> print(ldfa.to_dot())
            digraph DFA {
              rankdir=LR;
              node [shape=circle];
              __start [shape=point];
              __start -> 0;
              1 [shape=doublecircle];
              0 -> 0 [label="n, f<!x>"];
              0 -> 1 [label="f<x>"];
              1 -> 0 [label="n, f<!x>"];
              1 -> 1 [label="f<x>"];
            }
        """
        losing = frozenset(range(self.num_states)) - self.winning_states()
        return dot_source(num_states=self.num_states, start=self.start,
                          accepting=self.accepting, dead_ends=losing,
                          edge_labels=self.edge_labels())

    def to_networkx(self):
        """The DFA as a :class:`networkx.DiGraph`, edges labelled as in :meth:`edge_labels`.

        Nodes carry ``start``, ``accepting`` and ``dead_end`` (not winning and
        not accepting); edges carry ``label``.
        """
        import networkx as nx

        graph = nx.DiGraph(symbols=self.dfa.symbols, start=self.start)
        winning = self.winning_states()
        for q in range(self.num_states):
            graph.add_node(q, start=q == self.start, accepting=q in self.accepting,
                           dead_end=q not in winning and q not in self.accepting)
        for (q, t), label in self.edge_labels().items():
            graph.add_edge(q, t, label=label)
        return graph



def product_game(
    dfas: Sequence[DFA | LabeledDFA],
    alphabet: ActionAlphabet,
    *,
    lookahead: bool = True,
    max_rows: int | None = None,
) -> tuple[tuple[str, ...], tuple[tuple[bool, ...], ...], list[np.ndarray], np.ndarray]:
    """The allowed actions of several constraints, some state-conditioned, on their product.

    The labels are the minterms of the union of the propositions the
    state-conditioned DFAs use (they must share one declaration). The joint
    state of ``(q_1, ..., q_n)`` is the row-major index, ``q_1`` most
    significant, as in :func:`~torchrl_fl.automata.dfa.product_allowed_table`.
    With lookahead, the safety game is solved on the whole product: a joint
    state is winning if no constraint is in an accepting state and, for every
    minterm, some action leads to a winning joint state; an action is allowed
    iff it leads to one. The winning set is a greatest fixed point, so every
    row is exact, including the joint states the monitors reach only through
    a violation; with one minterm it is the safe set of
    :func:`~torchrl_fl.automata.dfa.product_allowed_table`. Without
    lookahead, iff no constraint enters an accepting state.

    Args:
        dfas: The constraints' DFAs (:class:`~torchrl_fl.automata.dfa.DFA` or
            :class:`LabeledDFA`), at least one state-conditioned.
        alphabet: The shared action alphabet.
        lookahead: Solve the safety game (else the one-step rule).
        max_rows: The most ``joint states * minterms`` rows to build (default
            :data:`~torchrl_fl.automata.dfa.MAX_PRODUCT_STATES`).

    Returns:
        ``(used, minterms, nexts, allowed)``: the union of the used
        propositions (declaration order), its possible minterms, per DFA its
        next-state table ``[Q_i, M, A]`` under the union's minterms, and the
        allowed table ``[prod Q_i, M, A]`` (rows may be all False).

    Raises:
        AutomataError: If no DFA is state-conditioned, their declarations
            differ, or the product is too large.

    Example:
        >>> from torchrl_fl.automata import compile_guarded, compile_regex
        >>> props = Propositions(["x"])
        >>> a = compile_guarded(".* f<x>", ["n", "f"], props)
        >>> b = compile_regex(".* f f", ["n", "f"])    # never fire twice in a row
        >>> used, minterms, nexts, allowed = product_game([a, b], ActionAlphabet(["n", "f"]))
        >>> allowed.shape, allowed[0].tolist()   # both at their start: f only without x
        ((6, 2, 2), [[True, True], [True, False]])
        >>> allowed[0 * 3 + 1].tolist()          # b after an f: no f, whatever the labels
        [[True, False], [True, False]]
    """
    from .dfa import MAX_PRODUCT_STATES

    labeled = [d for d in dfas if isinstance(d, LabeledDFA)]
    if not labeled:
        raise AutomataError(
            "product_game needs at least one LabeledDFA; use product_allowed_table."
        )
    props = labeled[0].propositions
    for d in labeled[1:]:
        if d.propositions != props:
            raise AutomataError(
                f"State-conditioned constraints must share one declaration of propositions: "
                f"{props!r} and {d.propositions!r}."
            )
    used = props.check_used(name for d in labeled for name in d.used)
    minterms = props.minterms(used)
    num_m = len(minterms)
    nexts, accepting = [], []
    for d in dfas:
        if isinstance(d, LabeledDFA):
            at = d.action_table(alphabet)
            position = [used.index(p) for p in d.used]
            proj = [d._minterm_index[tuple(m[j] for j in position)] for m in minterms]
            nexts.append(np.ascontiguousarray(at[:, proj, :]))
            accepting.append(d._accepting_mask)
        elif isinstance(d, DFA):
            at = d.action_table(alphabet)
            nexts.append(np.ascontiguousarray(np.broadcast_to(
                at[:, None, :], (at.shape[0], num_m, at.shape[1]))))
            accepting.append(d._accepting_mask)
        else:
            raise AutomataError(f"Invalid DFA {d!r}: expected a DFA or LabeledDFA.")
    sizes = [n.shape[0] for n in nexts]
    total = int(np.prod(sizes))
    limit = MAX_PRODUCT_STATES if max_rows is None else max_rows
    if total * num_m > limit:
        raise AutomataError(
            f"The product of DFAs with {sizes} states under {num_m} minterms has "
            f"{total * num_m} rows: expected at most {limit}. Combine fewer constraints."
        )
    joint_next, bad = _joint_successors(nexts, accepting)
    if not lookahead:
        return used, minterms, nexts, ~bad[joint_next]
    return used, minterms, nexts, winning_mask(joint_next, bad)[joint_next]
