"""The method registry and the modules that read it."""

from __future__ import annotations

import pytest

from torchrl_fl.experiments import config, plot
from torchrl_fl.experiments.methods import (
    AUGMENTATIONS,
    BASELINE,
    REGISTRY,
    Method,
    UnknownMethodError,
    get_method,
    method_names,
)


def test_the_paper_methods_in_order():
    assert method_names() == ("baseline", "no-augmentation", "action-history", "dfa-onehot",
                              "dfa-embedding", "masked", "lagrangian")
    paper = [m for m in REGISTRY.values() if not (m.mask or m.lagrangian)]
    assert [m.name for m in paper if not m.shaping] == [BASELINE.name]
    assert [m.augmentation for m in paper] == [None, None, *AUGMENTATIONS]
    # SAC (Box actions only) trains every method but the action history
    assert {m.name: set(m.algos) for m in paper} == {
        m.name: {"dqn", "ppo"} | ({"sac"} if m.augmentation != "history" else set())
        for m in paper}
    assert [(m.name, m.shaping, m.algos) for m in REGISTRY.values() if m.mask or m.lagrangian] == [
        ("masked", False, ("dqn", "ppo", "sac")), ("lagrangian", False, ("dqn", "ppo", "sac"))]


def test_config_reads_the_registry():
    assert config.METHODS == method_names()
    for m in REGISTRY.values():
        assert config.TrainConfig(method=m.name, algo=m.algos[0]).shaping is m.shaping
    with pytest.raises(config.ConfigError, match="needs at least one constraint"):
        config.TrainConfig(method="no-augmentation", constraints=())
    assert config.TrainConfig(method=BASELINE.name, constraints=()).shaping is False


def test_plots_draw_each_method_as_declared():
    assert plot.METHOD_STYLES == {m.name: (m.marker, m.colour) for m in REGISTRY.values()}
    assert len({m.marker for m in REGISTRY.values()}) == len(REGISTRY)
    assert len({m.colour for m in REGISTRY.values()}) == len(REGISTRY)


def test_a_method_is_checked_and_looked_up():
    with pytest.raises(ValueError, match="Invalid augmentation 'two-hot'"):
        Method(name="x", summary="", shaping=True, augmentation="two-hot", marker="o",
               colour="k")
    with pytest.raises(UnknownMethodError, match="'dfa-twohot'.*'baseline'"):
        get_method("dfa-twohot")
    assert get_method("action-history").augmentation == "history"
