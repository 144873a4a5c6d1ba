"""draw_dfa: the drawing of a DFA, next to the DFA (matplotlib and networkx loaded on call)."""

from __future__ import annotations

import subprocess
import sys

from torchrl_fl.automata import DFA, draw_dfa

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_draw_dfa_colours_states(tmp_path):
    # 0 -b-> 0 is safe; 0 -a-> 2, a dead end: every symbol from 2 reaches 1 (accepting).
    dfa = DFA(symbols=["a", "b"], transitions=[[2, 0], [1, 1], [1, 1]], start=0,
              accepting={1})
    assert dfa.dead_ends() == {2}
    fig = draw_dfa(dfa)
    (ax,) = fig.axes
    nodes = [c for c in ax.collections if c.get_offsets().shape[0] == 3]
    assert len(nodes) == 1
    colours = [tuple(round(x, 3) for x in c) for c in nodes[0].get_facecolors()]
    assert len(set(colours)) == 3  # start, accepting and dead end differ
    texts = {t.get_text() for t in ax.texts}
    assert {"0", "1", "2", "a", "a, b", "self-loops  0: b;  1: a, b"} <= texts
    fig.savefig(tmp_path / "dfa.png")
    assert (tmp_path / "dfa.png").read_bytes().startswith(PNG_MAGIC)


def test_draw_dfa_on_given_axes_leaves_the_rest_of_the_figure_alone():
    from matplotlib.figure import Figure

    dfa = DFA(symbols=["a", "b"], transitions=[[1, 0], [1, 1]], start=0, accepting={1})
    fig = Figure()
    left, right = fig.subplots(1, 2)
    right.plot([0, 1], [0, 1])
    assert draw_dfa(dfa, ax=left, title="mine") is fig
    assert left.get_title() == "mine" and not left.axison
    assert len(right.lines) == 1 and right.get_title() == "" and right.axison
    assert {"0", "1"} <= {t.get_text() for t in left.texts}


def test_importing_the_drawing_loads_no_plotting_library():
    code = ("import sys; import torchrl_fl.automata.drawing; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'matplotlib', 'networkx'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    assert out.strip() == "[]"


def test_the_application_plot_module_uses_the_same_function():
    from torchrl_fl.experiments import plot

    assert plot.draw_dfa is draw_dfa
