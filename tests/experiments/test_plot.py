from __future__ import annotations

import os

import pytest
from matplotlib.container import ErrorbarContainer

from torchrl_fl.experiments.plot import (
    ENFORCER_GID,
    METHOD_STYLES,
    make_figure,
    plot_results,
    save_figure,
)
from torchrl_fl.experiments.results import EpisodeRecord, Results, aggregate, write_results

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def records(game, constraints, methods, enforcer_for, seeds=(0, 1, 2)):
    out = []
    for m_i, method in enumerate(methods):
        for enforcer in (False, True) if method in enforcer_for else (False,):
            for s in seeds:
                for e in range(2):
                    out.append(EpisodeRecord(
                        run=f"{method}-{s}", game=game, method=method,
                        constraints=constraints, train_seed=s, enforcer=enforcer, test_seed=0,
                        episode=e, reward=10.0 * m_i + s + e + 5 * enforcer,
                        violations={c: (0 if enforcer else 3 + s + m_i) for c in constraints},
                        interventions=2 * enforcer, steps=50, truncated=False))
    return out


def circles(ax):
    return [line for line in ax.lines if line.get_gid() == ENFORCER_GID]


def test_one_errorbar_per_row_and_one_circle_per_enforcer_row():
    methods = ("baseline", "no-augmentation", "dfa-onehot")
    rows = aggregate(records("G", ("c",), methods, enforcer_for={"baseline", "dfa-onehot"}))
    assert len(rows) == 5
    fig = make_figure(rows)
    (ax,) = fig.axes
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == 5
    assert len(circles(ax)) == sum(r.enforcer for r in rows) == 2
    # both error bars present on every point: (data line, caplines, (x bars, y bars))
    assert all(len(c.lines[2]) == 2 for c in bars)
    # markers and colours follow the method, circles sit on the enforcer points
    markers = {c.lines[0].get_marker() for c in bars}
    assert markers == {METHOD_STYLES[m][0] for m in methods}
    on = [r for r in rows if r.enforcer]
    got = sorted((line.get_xdata()[0], line.get_ydata()[0]) for line in circles(ax))
    assert got == sorted((r.reward.mean, r.violations["c"].mean) for r in on)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == [*methods, "circled: with enforcer"]



def test_a_box_games_circles_are_named_for_the_projection():
    rows = aggregate(records("HalfCheetah-v5", ("c",), ("baseline", "masked"),
                             enforcer_for={"baseline", "masked"}))
    (ax,) = make_figure(rows).axes
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[-1] == "circled: with projection"


def test_one_panel_per_game_and_constraint():
    rows = aggregate(
        records("A", ("c1", "c2"), ("baseline",), enforcer_for={"baseline"})
        + records("B", ("c1",), ("baseline", "dfa-onehot"), enforcer_for=set()))
    fig = make_figure(rows)
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in visible] == ["A: c1", "A: c2", "B: c1"]
    assert [len(ax.containers) for ax in visible] == [2, 2, 2]
    assert [len(circles(ax)) for ax in visible] == [1, 1, 0]
    # y of panel A: c2 is the c2 violation count
    row = rows[0]
    y = visible[1].containers[0].lines[0].get_ydata()[0]
    assert y == pytest.approx(row.violations["c2"].mean)


def test_single_seed_rows_plot_without_error_bars_crashing():
    rows = aggregate(records("G", ("c",), ("baseline",), {"baseline"}, seeds=(0,)))
    ax = make_figure(rows).axes[0]
    assert len(ax.containers) == 2


def test_plot_results_writes_png_from_json(tmp_path):
    res = Results(records("G", ("c",), ("baseline", "dfa-onehot"), {"baseline", "dfa-onehot"}))
    json_path = write_results(res, tmp_path / "results.json")
    out = plot_results(json_path, tmp_path / "plots" / "fig.png")
    data = out.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000
    assert sorted(p.name for p in out.parent.iterdir()) == ["fig.png"]


def test_plot_rejects_empty():
    with pytest.raises(ValueError, match="at least one"):
        make_figure([])


def test_save_figure_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "fig.png"
    path.write_bytes(b"old")
    fig = make_figure(aggregate(records("G", ("c",), ("baseline",), set())))

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(RuntimeError):
        save_figure(fig, path)
    monkeypatch.undo()
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["fig.png"]


def test_make_figure_draws_into_a_given_figure_and_refuses_a_used_one():
    from matplotlib.figure import Figure

    rows = aggregate(records("G", ("c", "d"), ("baseline", "dfa-onehot"), {"baseline"}))
    fig = Figure(figsize=(3, 2))
    assert make_figure(rows, figure=fig) is fig
    assert len([ax for ax in fig.axes if ax.get_visible()]) == 2
    assert tuple(fig.get_size_inches()) == (3, 2)  # the caller's size is kept
    with pytest.raises(ValueError, match="empty figure.*2 axes"):
        make_figure(rows, figure=fig)


def test_violations_axis_stops_just_below_zero():
    # three seeds with 0, 0 and 30 violations: the t-interval reaches far below zero
    recs = [EpisodeRecord(f"b-{s}", "G", "baseline", ("c",), s, False, 0, 0, 1.0,
                          {"c": v}, 0, 50, False) for s, v in enumerate((0, 0, 30))]
    recs += [EpisodeRecord("o-0", "G", "dfa-onehot", ("c",), 0, False, 0, 0, 2.0, {"c": 0}, 0,
                           50, False)]
    rows = aggregate(recs)
    base = next(r for r in rows if r.method == "baseline")
    assert base.violations["c"].low < -10  # the interval itself is not touched
    (ax,) = make_figure(rows).axes
    low, high = ax.get_ylim()
    assert high >= base.violations["c"].high  # the top of the bar is shown
    assert -0.05 * high - 1e-9 <= low < 0  # zero stays visible, just above the bottom



def test_a_ppo_and_a_dqn_baseline_are_two_points_with_their_own_labels():
    from torchrl_fl.experiments.results import EpisodeRecord, aggregate

    rows = aggregate([EpisodeRecord(f"{a}-run", "G", "baseline", ("c",), 0, False, 0, 0, r,
                                    {"c": 1}, 0, 10, False, algo=a)
                      for a, r in (("dqn", 1.0), ("ppo", 3.0))])
    fig = make_figure(rows)
    ax = fig.axes[0]
    assert len(ax.containers) == 2
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["baseline", "ppo baseline"]
    faces = [c.lines[0].get_markerfacecolor() for c in ax.containers]
    assert faces[0] != "none" and faces[1] == "none"  # another recipe's point is hollow
