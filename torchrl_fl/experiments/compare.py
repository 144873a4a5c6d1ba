"""Two studies side by side: violations against reward, one column per study, on shared panels.

:func:`compare_studies` draws, for the (game, constraint) panels the studies
have in common, each study's cells with :func:`~torchrl_fl.experiments.plot.make_figure`
in a column of its own (a method keeps its marker and colour in every column),
for instance the DQN study and its PPO extension on the study page.

Example:
    >>> from torchrl_fl.experiments.results import EpisodeRecord, Results
    >>> def results(method):
    ...     return Results([EpisodeRecord("r", "G", method, ("c",), 0, e, 0, 0, 1.0, {"c": 0},
    ...                                   0, 5, False) for e in (False, True)])
    >>> fig = compare_studies({"DQN": results("baseline"), "PPO": results("masked")})
    >>> [sub.get_suptitle() for sub in fig.subfigs]
    ['DQN', 'PPO']
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_fl.experiments.plot import make_figure
from torchrl_fl.experiments.results import Results, ResultsError, aggregate, read_results

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["compare_studies"]


def compare_studies(studies: Mapping[str, Results | str | Path], *,
                    panel_size: float = 4.2) -> Figure:
    """One column per study, on the panels every study has.

    Args:
        studies: Column title -> a study's results (or its ``results.json``).
        panel_size: Width and height of one panel, in inches.

    Returns:
        The figure (a subfigure per study, titled with its key).

    Raises:
        ResultsError: If no (game, constraints) cell is in every study.
    """
    from matplotlib.figure import Figure  # lazy: matplotlib is imported only to draw

    rows = {name: aggregate((r if isinstance(r, Results) else read_results(r)).episodes)
            for name, r in studies.items()}
    panels = set.intersection(*({(row.game, row.constraints) for row in rs}
                                for rs in rows.values()))
    if not panels:
        raise ResultsError(f"The studies {list(studies)} share no (game, constraints) panel: "
                           "expected at least one in every study.")
    width = len(studies) * len(panels) * panel_size
    fig = Figure(figsize=(width, panel_size + 0.9), layout="constrained")
    for sub, (name, rs) in zip(fig.subfigures(1, len(studies)), rows.items(), strict=True):
        make_figure([r for r in rs if (r.game, r.constraints) in panels], figure=sub)
        sub.suptitle(name)
    return fig
