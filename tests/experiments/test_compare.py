"""compare_studies: one column per study, only the panels every study has, a clear error if none."""

from __future__ import annotations

import pytest

from torchrl_fl.experiments.compare import compare_studies
from torchrl_fl.experiments.results import EpisodeRecord, Results, ResultsError


def _results(game, method, violations):
    return Results([EpisodeRecord(f"{game}-{method}", game, method, ("c",), 0, on, 0, 0, 1.0,
                                  {"c": 0 if on else violations}, 0, 5, False)
                    for on in (False, True)])


def test_only_shared_panels_are_drawn_one_column_per_study():
    a = Results([*_results("G1", "baseline", 3).episodes, *_results("G2", "baseline", 1).episodes])
    b = _results("G1", "masked", 0)
    fig = compare_studies({"A": a, "B": b})
    assert [sub.get_suptitle() for sub in fig.subfigs] == ["A", "B"]
    titles = [[ax.get_title() for ax in sub.axes] for sub in fig.subfigs]
    assert titles == [["G1: c"], ["G1: c"]]  # G2 is in A only


def test_no_shared_panel_is_a_results_error():
    with pytest.raises(ResultsError, match="share no"):
        compare_studies({"A": _results("G1", "baseline", 1), "B": _results("G2", "baseline", 1)})
