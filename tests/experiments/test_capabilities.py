"""The recipes' axis of the capability matrix (torchrl_fl.experiments.capabilities).

A grid of training configs (every recipe and method, with and without
``enforce_train``, MinAtar and ALE, each constraint kind, every collector) is
mapped to its cell: a config whose cell is refused is refused by the recipes
before any frame (``open_run``'s checks, the PPO recipe's own), with the
rule's message fragment; the cells *not offered* are the cells no config
lands in; exact cells build their env and collection policy and step them,
every violation equal to a plain-Python replay of the stored steps.
"""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from tests._guarantees import replay_labels
from torchrl_fl import TorchrlFLError
from torchrl_fl import capabilities as library
from torchrl_fl.automata import presets
from torchrl_fl.experiments import capabilities as app
from torchrl_fl.experiments import recipes, training
from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.config import METHODS, ConfigError, TrainConfig
from torchrl_fl.experiments.envs import make_constraints
from torchrl_fl.experiments.ppo import make_ppo_agent

DOCS = Path(__file__).resolve().parents[2] / "docs" / "semantics.rst"
GAMES = {"minatar": "MinAtar/Breakout-v1", "ale-pixels": "ALE/Breakout-v5"}
CONSTRAINTS = {
    "minatar": {"action-only": ("no-1d-dithering",),
                "state-conditioned": ("breakout-no-moving-away",),
                "mixed": ("no-1d-dithering", "breakout-no-moving-away")},
    "ale-pixels": {"action-only": ("no-1d-dithering",),
                   "state-conditioned": ("ale-breakout-no-moving-away",),
                   "mixed": ("no-1d-dithering", "ale-breakout-no-moving-away")},
}
SMALL = dict(total_frames=64, frames_per_batch=16, batch_size=8, buffer_size=64,
             init_random_frames=0, log="none", num_minibatches=2)


def _grid():
    for algo, method, enforce, stack, kind, (workers, collector) in itertools.product(
            ("dqn", "ppo"), METHODS, (False, True), GAMES, ("action-only", "state-conditioned",
                                                            "mixed"),
            ((0, "local"), (2, "local"), (2, "ray"))):
        try:
            yield TrainConfig(algo=algo, method=method, enforce_train=enforce, game=GAMES[stack],
                              constraints=CONSTRAINTS[stack][kind], num_workers=workers,
                              collector=collector, **SMALL)
        except ConfigError:
            continue


#: The MuJoCo games' stacks (Box actions: the continuous recipes) and their constraints.
BOX_GAMES = {"vector": ("HalfCheetah-v5", ("halfcheetah-dithering",)),
             "single": ("Reacher-v5", ("reacher-revisit",))}


def _box_grid():
    for algo, method, enforce, stack, (workers, collector) in itertools.product(
            ("dqn", "ppo", "sac"), METHODS, (False, True), BOX_GAMES,
            ((0, "local"), (2, "local"), (2, "ray"))):
        game, constraints = BOX_GAMES[stack]
        try:
            yield TrainConfig(algo=algo, method=method, enforce_train=enforce, game=game,
                              constraints=constraints, num_workers=workers, collector=collector,
                              num_envs=2 if stack == "vector" else 1, **SMALL)
        except ConfigError:
            continue


GRID = list(_grid())
BOX_GRID = list(_box_grid())


def test_every_config_is_in_a_cell():
    seen = {axis: set() for axis in app.AXES}
    for config in GRID + BOX_GRID:
        cell = app.cell_of(config)
        app.support(**cell)  # a value outside an axis raises
        for axis in app.AXES:
            seen[axis].add(cell[axis])
    assert seen["recipe"] == set(app.RECIPES)
    assert seen["stack"] == set(GAMES) | set(BOX_GAMES)
    assert seen["collector"] == {"collector", "multisync", "ray"}
    assert seen["actor"] == {"enforcer", "masked", "none"}
    assert seen["kind"] == {"action-only", "state-conditioned", "mixed"}


def test_box_configs_train_the_continuous_recipes_with_an_unmasked_actor():
    cells = [app.cell_of(c) for c in BOX_GRID]
    assert {c["recipe"] for c in cells} == {"ppo-continuous", "ppo-continuous-lagrangian",
                                             "sac", "sac-lagrangian"}  # no DQN on Box actions
    assert {c["actor"] for c in cells} == {"none"}  # the projection is in the env stack
    assert all(app.support(**c) == library.Exact() for c in cells)
    with pytest.raises(ConfigError, match="algo='dqn' picks among discrete actions"):
        TrainConfig(game="HalfCheetah-v5", constraints=("halfcheetah-dithering",))
    answer = app.support("action-only", "none", "minatar", "collector", "sac")
    with pytest.raises(ConfigError, match=answer.error):
        TrainConfig(algo="sac", **SMALL)
    answer = app.support("action-only", "none", "parallel", "collector", "ppo-continuous")
    with pytest.raises(ConfigError, match=answer.error):
        TrainConfig(algo="ppo", game="HalfCheetah-v5", constraints=("halfcheetah-dithering",),
                    num_envs=2, parallel_envs=True, **SMALL)
    answer = app.support("action-only", "enforcer", "vector", "collector", "sac")
    with pytest.raises(ConfigError, match=answer.error):
        TrainConfig(algo="sac", game="HalfCheetah-v5", constraints=("halfcheetah-dithering",),
                    enforce_train=True, **SMALL)


def test_no_config_lands_in_a_cell_not_offered():
    open_rules = [r for r in app.RULES[len(library.RULES):] if r.refused.error is None]
    assert open_rules
    for config in GRID + BOX_GRID:
        cell = app.cell_of(config)
        for rule in open_rules:
            assert not rule.covers(cell, cell["reset"], "product"), (config, rule)


def _refused(config) -> library.Refused | None:
    answer = app.support(**app.cell_of(config))
    return answer if isinstance(answer, library.Refused) else None


def test_refused_configs_are_refused_before_any_frame(tmp_path):
    refused = [(c, _refused(c)) for c in GRID if _refused(c) is not None]
    assert refused and all(r.error for _, r in refused)
    for config, answer in refused:
        out = tmp_path / "runs"
        config = dataclasses.replace(config, output_dir=str(out))
        with pytest.raises(ConfigError) as err:
            recipes.train(config)
        assert answer.error in str(err.value) and "\n" not in str(err.value)
        assert not out.exists()  # refused before the run folder was touched
        with pytest.raises(app.CapabilityError, match="enforce_train=True"):
            app.check_config(config)


def test_a_game_outside_minatar_and_the_ale_needs_its_action_names_before_any_frame(tmp_path):
    out = tmp_path / "runs"
    config = TrainConfig(game="CartPole-v1", output_dir=str(out), **SMALL)
    assert isinstance(app.support(**app.cell_of(config)), library.Exact)  # a single stack
    with pytest.raises(TorchrlFLError, match="Cannot read the action meanings of 'CartPole-v1'"):
        training.open_run(config, resume=False)  # it declares none: actions= names them
    assert not out.exists()
    training.open_run(config.replace(actions=("l", "r")), resume=False)
    assert (out / config.name / "config.json").exists()
    # a game with action meanings outside the ALE/ namespace: refused for its observations
    out = tmp_path / "other"
    config = TrainConfig(game="Breakout-v4", output_dir=str(out), **SMALL)
    with pytest.raises(ConfigError, match="gets the MinAtar network, which expects"):
        training.open_run(config, resume=False)
    assert not out.exists()


def test_exact_configs_pass_the_check():
    exact = [c for c in GRID if _refused(c) is None]
    assert len(exact) > len(GRID) // 2
    for config in exact:
        app.check_config(config)


# One exact cell per value of each axis, and each recipe with each of its actors.
EXERCISED = [
    ("action-only", "enforcer", "minatar", "dqn"),
    ("state-conditioned", "none", "ale-pixels", "dqn"),
    ("mixed", "enforcer", "ale-pixels", "dqn-lagrangian"),
    ("state-conditioned", "none", "minatar", "dqn-lagrangian"),
    ("mixed", "masked", "minatar", "ppo"),
    ("action-only", "none", "ale-pixels", "ppo"),
    ("state-conditioned", "masked", "ale-pixels", "ppo"),
    ("mixed", "none", "minatar", "ppo-lagrangian"),
]


def _config(kind, actor, stack, recipe) -> TrainConfig:
    algo = recipe.split("-")[0]
    lagrangian = recipe.endswith("lagrangian")
    method = "lagrangian" if lagrangian else "masked" if actor == "masked" else "baseline"
    return TrainConfig(algo=algo, method=method, enforce_train=actor == "enforcer",
                       game=GAMES[stack], constraints=CONSTRAINTS[stack][kind], **SMALL)


def _replay(constraint, data, labels_of) -> None:
    """The stored violation flags equal a replay of the stored actions (and labels)."""
    c = constraint
    dfa = c.dfa.dfa if c.is_state_conditioned else c.dfa
    q = c.start
    symbols = c.alphabet.action_symbols
    for t in range(data.shape[0]):
        if t and bool(data["next", "done"][t - 1]):
            q = c.start
        assert int(data[c.state_key][t]) == q, t
        symbol = symbols[int(data["action"][t])]
        if c.is_state_conditioned:
            bits = "".join("1" if labels_of(t)[p] else "0" for p in c.dfa.used)
            symbol = f"{symbol}__{bits}"
        q = dfa.step(q, symbol)
        violated = q in dfa.accepting
        assert bool(data[("next", *c.violation_key)][t]) == violated, t
        if violated and c.reset == "partial":
            q = c.start


@pytest.mark.parametrize("cell", EXERCISED, ids=["-".join(c) for c in EXERCISED])
def test_exact_cells_build_and_step_as_the_replay_says(cell):
    kind, actor, stack, recipe = cell
    config = _config(*cell)
    assert app.cell_of(config)["actor"] == actor and app.cell_of(config)["recipe"] == recipe
    assert app.support(kind, actor, stack, "collector", recipe) == library.Exact()
    torch.manual_seed(0)
    constraints = make_constraints(config)
    env = training.EnvFactory(config, constraints, seed=3)()
    try:
        if config.algo == "dqn":
            policy = make_agent(config, env, constraints).policy
        else:
            policy = make_ppo_agent(config, env, constraints).collection_policy
        data = env.rollout(40, policy, break_when_any_done=False)
    finally:
        env.close()
    conditioned = set(presets.state_conditioned_names())
    names = sorted({p for c in constraints if c.name in conditioned for p in c.dfa.used})

    def labels_of(t):
        return {p: bool(data["labels", p][t]) for p in names}

    if stack == "minatar" and names:  # the stored labels are the observation's
        props = list(constraints[-1].dfa.propositions.names)
        want = replay_labels("minatar", data["observation"].numpy())
        got = np.stack([data["labels", p].reshape(-1).numpy() for p in props], 1)
        assert (got == want).all()
    for c in constraints:
        _replay(c, data, labels_of)


def test_the_semantics_page_shows_the_data():
    text = DOCS.read_text()
    name = "torchrl_fl.experiments.capabilities.rules_table()"
    start, end = f".. begin generated: {name}\n", f".. end generated: {name}\n"
    block = text.split(start, 1)[1].split(end, 1)[0]
    assert block == app.rules_table()
    assert all(f"``{r}``" in text for r in app.RECIPES)
