"""Drawings of DFAs: with networkx and matplotlib (no graphviz needed), or in DOT.

:func:`draw_dfa` builds a :class:`matplotlib.figure.Figure` directly (no
``pyplot``, so no global state and no GUI backend), or draws on the caller's
axes (``draw_dfa(dfa, ax=ax)``), which is how a notebook or a sphinx-gallery
script shows it through ``pyplot``. matplotlib and networkx are imported when
it is called, so this package stays light. For graphviz, write
:meth:`DFA.to_dot() <torchrl_fl.automata.DFA.to_dot>` to a file and render it
with ``dot``; both ``to_dot`` methods (of a DFA and of a
:class:`~torchrl_fl.automata.LabeledDFA`) write their source with
:func:`dot_source`, each passing its own edge labels and dead ends.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure, SubFigure

    from .dfa import DFA
    from .labeled import LabeledDFA

__all__ = ["dot_source", "draw_dfa"]


def draw_dfa(
    dfa: DFA | LabeledDFA, *, title: str | None = None, seed: int = 0, ax: Axes | None = None
) -> Figure | SubFigure:
    """Draw a DFA: start state green, accepting (violation) states red, dead ends grey.

    A state-conditioned :class:`~torchrl_fl.automata.LabeledDFA` is drawn with
    guard labels on its edges (``f<!alien-above>``, ``n l r``: see
    :meth:`~torchrl_fl.automata.LabeledDFA.edge_labels`); its grey states are
    those the safety game loses (not accepting, but some labels force a
    violation whatever the agent does).

    Args:
        dfa: The automaton (a DFA over action symbols, or a LabeledDFA).
        title: Axes title.
        seed: Seed of the spring layout, so drawings are reproducible.
        ax: Draw on these axes (for instance ``pyplot.subplots()[1]``) instead
            of on a new figure sized to the automaton.

    Returns:
        The figure drawn on (save it with ``fig.savefig(path)``).

    Example:
        >>> from torchrl_fl.automata import DFA
        >>> dfa = DFA(symbols=["a", "b"], transitions=[[1, 0], [1, 1]], start=0, accepting={1})
        >>> len(draw_dfa(dfa).axes)
        1
        >>> from torchrl_fl.automata import Propositions, compile_guarded
        >>> ldfa = compile_guarded(".* f<!x>", ["n", "f"], Propositions(["x"]))
        >>> fig = draw_dfa(ldfa)
        >>> sorted(t.get_text() for t in fig.axes[0].texts if "<" in t.get_text())[0]
        'f<!x>'
    """
    import networkx as nx
    from matplotlib.figure import Figure

    graph = dfa.to_networkx()
    n = graph.number_of_nodes()
    if ax is None:
        size = min(4.0 + 0.6 * n, 16.0)
        ax = Figure(figsize=(size, size * 0.75), layout="constrained").add_subplot()
    pos = nx.spring_layout(graph, seed=seed, k=2.0 / math.sqrt(max(n, 1)))
    colours = []
    for q in graph.nodes:
        attrs = graph.nodes[q]
        colours.append("#f4a6a6" if attrs["accepting"] else "#c7c7c7" if attrs["dead_end"]
                       else "#a6e3a1" if attrs["start"] else "#dbe9f6")
    nx.draw_networkx_nodes(graph, pos, ax=ax, node_color=colours, edgecolors="black",
                           node_size=700)
    nx.draw_networkx_labels(graph, pos, ax=ax, font_size=10)
    style = "arc3,rad=0.15"
    nx.draw_networkx_edges(graph, pos, ax=ax, arrows=True, arrowsize=14, node_size=700,
                           connectionstyle=style)
    labels = {edge: graph.edges[edge]["label"] for edge in graph.edges if edge[0] != edge[1]}
    nx.draw_networkx_edge_labels(graph, pos, edge_labels=labels, ax=ax, font_size=8,
                                 connectionstyle=style)
    loops = [f"{q}: {graph.edges[q, q]['label']}" for q in graph.nodes if graph.has_edge(q, q)]
    if loops:
        ax.text(0.01, 0.01, "self-loops  " + ";  ".join(loops), transform=ax.transAxes,
                fontsize=8, va="bottom", wrap=True)
    ax.set_title(title or f"DFA: {n} states, accepting (red) = violation, grey = dead end")
    ax.set_axis_off()
    return ax.figure


def dot_source(
    *,
    num_states: int,
    start: int,
    accepting: Collection[int],
    dead_ends: Collection[int],
    edge_labels: Mapping[tuple[int, int], str],
) -> str:
    """An automaton in Graphviz DOT, from its states and its labelled edges.

    Accepting states are double circles, dead ends that are not accepting
    are dashed, an arrow from an invisible point marks the start, and each
    edge ``(q, t)`` is written once, in the order of ``edge_labels``, with
    its label.

    Args:
        num_states: The states are ``0..num_states-1``.
        start: The start state.
        accepting: The accepting (violation) states.
        dead_ends: The states drawn dashed (an accepting one is drawn as accepting).
        edge_labels: Per pair of states joined by some step, the label of the edge.

    Returns:
        The DOT source.

    Example:
        >>> dot = dot_source(num_states=3, start=0, accepting={1, 2}, dead_ends={0, 2},
        ...                  edge_labels={(0, 2): "a", (2, 1): "a, b"})
        >>> for line in dot.splitlines()[4:]:  # after the header of DFA.to_dot's example
        ...     print(line)
          __start -> 0;
          0 [style=dashed];
          1 [shape=doublecircle];
          2 [shape=doublecircle];
          0 -> 2 [label="a"];
          2 -> 1 [label="a, b"];
        }
    """
    lines = ["digraph DFA {", "  rankdir=LR;", "  node [shape=circle];"]
    lines += ["  __start [shape=point];", f"  __start -> {start};"]
    for q in range(num_states):
        if q in accepting:
            lines.append(f"  {q} [shape=doublecircle];")
        elif q in dead_ends:
            lines.append(f"  {q} [style=dashed];")
    for (q, t), label in edge_labels.items():
        lines.append(f'  {q} -> {t} [label="{label}"];')
    lines.append("}")
    return "\n".join(lines)

