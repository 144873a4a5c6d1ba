"""Plots in the paper's format.

:func:`make_figure` draws the paper's Figures 3-5: one panel per (game,
constraint), the mean number of violations per episode (y) against the mean
raw reward per episode (x) for every method, with 95% confidence intervals
over training seeds as horizontal and vertical error bars. Each method has its
own marker and colour; a run with the enforcer is the same marker with a
large circle around it. :func:`learning_curves_figure` draws a study's learning
curves (training reward and violations against frames) for one game.

It builds a :class:`matplotlib.figure.Figure` directly (no ``pyplot``, so no
global state and no GUI backend) and saves PNGs atomically; it also draws into
a figure of the caller's (``make_figure(rows, figure=plt.figure())``), which is
how a notebook or a sphinx-gallery script shows it through ``pyplot``. Drawings
of DFAs live next to the DFA (:func:`torchrl_fl.automata.draw_dfa`, re-exported
here).
"""

from __future__ import annotations

import io
import math
import os
import statistics
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from torchrl_fl.automata.drawing import draw_dfa
from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.files import atomic_write_bytes
from torchrl_fl.experiments.game_ids import is_box_game
from torchrl_fl.experiments.methods import REGISTRY
from torchrl_fl.experiments.results import Results, ResultsError, SummaryRow, read_results

if TYPE_CHECKING:
    from matplotlib.figure import Figure, SubFigure

__all__ = ["ENFORCER_GID", "METHOD_STYLES", "draw_dfa", "figure_size", "learning_curves_figure",
           "make_figure", "plot_results", "save_figure"]

METHOD_STYLES: dict[str, tuple[str, str]] = {
    m.name: (m.marker, m.colour) for m in REGISTRY.values()}
"""Marker and colour of each training method; other methods cycle through spares."""

_SPARE_STYLES = (("P", "#9467bd"), ("*", "#8c564b"), ("h", "#e377c2"), ("<", "#17becf"))

ENFORCER_GID = "enforcer-circle"
"""``gid`` of the circle drawn around every enforcer run (lets tests find them)."""


def _style(method: str, spare: dict[str, tuple[str, str]]) -> tuple[str, str]:
    if method in METHOD_STYLES:
        return METHOD_STYLES[method]
    if method not in spare:
        spare[method] = _SPARE_STYLES[len(spare) % len(_SPARE_STYLES)]
    return spare[method]


def _err(x: float) -> float:
    return 0.0 if math.isnan(x) else x


def _panels(rows: Sequence[SummaryRow]) -> list[tuple[str, str]]:
    panels: list[tuple[str, str]] = []
    for row in rows:
        for name in row.constraints:
            if (row.game, name) not in panels:
                panels.append((row.game, name))
    return panels


def figure_size(rows: Sequence[SummaryRow], panel_size: float = 4.5) -> tuple[float, float]:
    """The (width, height) in inches of :func:`make_figure`'s figure for ``rows``.

    Up to three panels per line, ``panel_size`` inches each, plus the title. Use
    it to size a figure of your own for ``make_figure(rows, figure=...)``.

    Example:
        >>> from torchrl_fl.experiments.results import EpisodeRecord, aggregate
        >>> rows = aggregate([EpisodeRecord("r", "G", "baseline", ("a", "b"), 0, False, 0, 0,
        ...                                 1.0, {"a": 0, "b": 0}, 0, 5, False)])
        >>> figure_size(rows)  # two panels on one line
        (9.0, 5.1)
    """
    ncols, nrows = _grid(len(_panels(rows)))
    return panel_size * ncols, panel_size * nrows + 0.6


def _grid(panels: int) -> tuple[int, int]:
    ncols = min(panels, 3)
    return ncols, math.ceil(panels / ncols)


def _draw_panel(ax: Any, game: str, name: str, rows: Sequence[SummaryRow],
                spare: dict[str, tuple[str, str]]) -> None:
    """One panel: every row of ``game`` monitoring constraint ``name``, with its legend."""
    from matplotlib.lines import Line2D  # lazy: matplotlib is imported only to draw

    handles: dict[str, Line2D] = {}
    for row in rows:
        if row.game != game or name not in row.constraints:
            continue
        marker, colour = _style(row.method, spare)
        # DQN agents are the paper's (filled markers); another recipe's are hollow and named
        method = row.method if row.algo == "dqn" else f"{row.algo} {row.method}"
        face = colour if row.algo == "dqn" else "none"
        label = method if len(row.constraints) == 1 else (
            f"{method} ({'+'.join(row.constraints)})")
        x, y = row.reward.mean, row.violations[name].mean
        ax.errorbar(x, y, xerr=_err(row.reward.ci), yerr=_err(row.violations[name].ci),
                    fmt=marker, color=colour, markerfacecolor=face, markersize=7,
                    capsize=3, linewidth=1)
        if row.enforcer:
            ax.plot([x], [y], marker="o", markersize=18, markerfacecolor="none",
                    markeredgecolor=colour, markeredgewidth=1.5, linestyle="none",
                    gid=ENFORCER_GID)
        handles.setdefault(label, Line2D([], [], marker=marker, color=colour,
                                         markerfacecolor=face, linestyle="none",
                                         label=label))
    if any(row.enforcer for row in rows if row.game == game and name in row.constraints):
        # a Box game's enforcement is the projection (ActionProjection), not the enforcer
        label = f"circled: with {'projection' if is_box_game(game) else 'enforcer'}"
        handles[label] = Line2D([], [], marker="o", markersize=12, markerfacecolor="none",
                                markeredgecolor="black", linestyle="none", label=label)
    ax.legend(handles=list(handles.values()), fontsize="small")
    ax.set_title(f"{game}: {name}")
    ax.set_xlabel("reward per episode (raw)")
    ax.set_ylabel(f"{name} violations per episode")
    ax.margins(0.15)
    ax.autoscale_view()
    low, high = ax.get_ylim()
    if low < 0 < high:  # violations are counts: show a bar's lower half no further down
        ax.set_ylim(-0.05 * high, high)
    ax.grid(True, alpha=0.3)


def make_figure(
    rows: Sequence[SummaryRow],
    *,
    panel_size: float = 4.5,
    figure: Figure | SubFigure | None = None,
) -> Figure | SubFigure:
    """Draw violations against reward, one panel per (game, constraint).

    Args:
        rows: Summary rows (:func:`torchrl_fl.experiments.results.aggregate`). A
            row monitoring several constraints appears in the panel of each,
            labelled with its constraint set.
        panel_size: Width and height of one panel, in inches (of a new figure;
            ignored with ``figure``).
        figure: Draw into this (empty) figure or subfigure, for instance one
            from ``pyplot.figure(layout="constrained")``, instead of a new
            :class:`~matplotlib.figure.Figure`.

    Returns:
        The figure drawn into. Each row is one ``errorbar`` container on its panel; each
        enforcer row also has one circle line whose ``gid`` is
        :data:`ENFORCER_GID`. The violations axis stops just below zero: a
        confidence interval that reaches below zero (a count) is cut there.

    Raises:
        ResultsError: If ``rows`` is empty.
        TorchrlFLError: If ``figure`` already has axes.

    Example:
        >>> from torchrl_fl.experiments.results import EpisodeRecord, aggregate
        >>> rows = aggregate([EpisodeRecord("r", "G", "baseline", ("c",), 0, e, 0, 0, 1.0,
        ...                                 {"c": 0}, 0, 5, False) for e in (False, True)])
        >>> fig = make_figure(rows)
        >>> len(fig.axes[0].containers)
        2
    """
    from matplotlib.figure import Figure  # lazy: matplotlib is imported only to draw

    if not rows:
        raise ResultsError("Expected at least one summary row to plot, got none.")
    panels = _panels(rows)
    ncols, nrows = _grid(len(panels))
    fig = figure if figure is not None else Figure(
        figsize=figure_size(rows, panel_size), layout="constrained")
    if fig.axes:
        raise TorchrlFLError(f"Expected an empty figure to draw into, got one with "
                         f"{len(fig.axes)} axes.")
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    spare: dict[str, tuple[str, str]] = {}
    for ax, (game, name) in zip(axes, panels, strict=False):
        _draw_panel(ax, game, name, rows, spare)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    fig.suptitle("Violations vs reward (95% CI over training seeds)", fontsize="medium")
    return fig


def learning_curves_figure(
    curves: Mapping[tuple[str, str], Mapping[int, Sequence[tuple[float, float]]]],
    game: str,
    constraints: Sequence[str],
    methods: Sequence[str],
    title: str,
) -> Figure:
    """Training reward and violations against frames, one column per constraint of a game.

    Args:
        curves: ``(constraint, method) -> {frames: [(reward, violations), ...]}``, one
            pair per agent at that frame count (their mean is drawn).
        game: The game (in the panel titles).
        constraints: The game's constraints, one column each.
        methods: The methods, in the order they are drawn (each in its colour).
        title: The figure's title, wrapped to its width.

    Returns:
        The figure: reward on the top row, violations per episode below.
    """
    # lazy: matplotlib is imported only to draw
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    fig = Figure(figsize=(5.0 * len(constraints), 7.0), layout="constrained")
    axes = fig.subplots(2, len(constraints), squeeze=False)
    thousands = FuncFormatter(lambda x, _: f"{x / 1000:.0f}K")
    for col, constraint in enumerate(constraints):
        if not any(c == constraint for c, _ in curves):
            axes[0][col].text(0.5, 0.5, "no learning curve yet", ha="center",
                              transform=axes[0][col].transAxes)
        for method in methods:
            series = curves.get((constraint, method))
            if not series:
                continue
            frames = sorted(series)
            colour = METHOD_STYLES.get(method, ("o", None))[1]
            for row, index in ((0, 0), (1, 1)):
                ys = [statistics.fmean(v[index] for v in series[f]) for f in frames]
                axes[row][col].plot(frames, ys, color=colour, label=method, linewidth=1.2)
        axes[0][col].set_title(f"{game}: {constraint}")
        axes[0][col].set_ylabel("training episode reward (raw)")
        axes[1][col].set_ylabel(f"{constraint} violations per episode")
        for row in (0, 1):
            axes[row][col].set_xlabel("frames")
            axes[row][col].xaxis.set_major_formatter(thousands)
            axes[row][col].grid(True, alpha=0.3)
        if axes[0][col].lines:
            axes[0][col].legend(fontsize="small")
    # wrapped to the figure's width (about 13 characters per inch at this size), so a
    # one-panel figure does not cut it at both edges
    fig.suptitle(textwrap.fill(title, width=int(13 * fig.get_figwidth()), break_on_hyphens=False),
                 fontsize="medium")
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Save ``fig`` as PNG, atomically.

    Args:
        fig: The figure.
        path: Destination ``.png`` file.
        dpi: Resolution.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def plot_results(
    results: Results | Sequence[SummaryRow] | str | os.PathLike, path: str | os.PathLike
) -> Path:
    """Plot results (rows, a :class:`Results`, or a results JSON file) to a PNG.

    Args:
        results: What to plot.
        path: Destination ``.png`` file.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        ResultsError: If there is nothing to plot or the file is not a results file.
    """
    if isinstance(results, str | os.PathLike):
        results = read_results(results)
    rows = results.summary() if isinstance(results, Results) else list(results)
    return save_figure(make_figure(rows), path)
