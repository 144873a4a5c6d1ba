"""The capability matrix (torchrl_fl.capabilities): every refused cell refuses when built.

Each refused region of :data:`~torchrl_fl.capabilities.RULES` is built here,
for every value of the axes it covers, and must raise a one-line
:class:`~torchrl_fl.TorchrlFLError` that contains the rule's error fragment and
says what to do instead, while the stack is built (specs, constructors): before
any step. The exact cells are exercised by the guarantee harness
(tests/test_guarantees.py, one scenario per value of each axis; the benchmark
over the whole matrix). The table on the Semantics page is the data's rendering.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.data import Binary, Bounded, Categorical
from torchrl.envs import Compose, Transform, TransformedEnv
from torchrl.modules import ProbabilisticActor, QValueActor, TanhNormal
from torchrl.modules.distributions import MaskedCategorical

import tests._guarantees as G
from torchrl_fl import (
    ActionProjection,
    Constraint,
    ConstraintEnforcer,
    ConstraintMonitor,
    ConstraintSet,
    TorchrlFLError,
)
from torchrl_fl import capabilities as cap
from torchrl_fl.automata import ActionPartition, Propositions
from torchrl_fl.modules import masked_actor
from torchrl_fl.transforms import Labeler

DOCS = Path(__file__).resolve().parents[1] / "docs" / "semantics.rst"
INSTEAD = ("use ", "expected", "pass ", "build ", "batch ")  # a message says what to do


def _constraint(kind: str, symbols, reset="partial") -> list[Constraint]:
    """Constraints of ``kind`` over ``symbols`` (a list of symbols, or an ActionPartition)."""
    props = Propositions(["x", "y"])
    base = kind.split("+")[0]
    guarded = {"action-only": [False], "state-conditioned": [True], "mixed": [True, False]}
    alphabet = symbols if isinstance(symbols, ActionPartition) else list(symbols)
    symbols = list(alphabet.action_symbols) if isinstance(symbols, ActionPartition) else symbols
    return [Constraint.from_regex(f"c{i}", f".* {symbols[0]}<x> {symbols[-1]}" if g else
                                  f".* {symbols[-1]} {symbols[-1]}", alphabet, reset=reset,
                                  propositions=props if g else None)
            for i, g in enumerate(guarded[base])]


#: Box actions: the sign of a 2-d action's first component.
SIGN = ActionPartition.sign(0)
BOX = Bounded(-1.0, 1.0, shape=(2,))


def _game(stack: str):
    if stack == "minatar":
        return G._minatar(True, 1), G.MINATAR_SYMBOLS
    return G._ale(True, "grayscale" if stack == "ale-pixels" else "ram"), G.ALE_SYMBOLS


def _monitored(base, constraints, labeled: bool, **kw):
    batch = tuple(base.batch_size)
    labeler = [Labeler(["x", "y"], lambda obs: torch.zeros(*batch, 2, dtype=torch.bool))
               ] if labeled else []
    env = TransformedEnv(base, Compose(*labeler, ConstraintSet(constraints, **kw)))
    env.observation_spec  # noqa: B018  (the specs are built: every check before a step runs)
    return env


def _env_mask_on_a_game(cell):
    base, symbols = _game(cell["stack"])
    try:
        _monitored(base, _constraint(cell["kind"], symbols),
                   not cell["kind"].startswith("action-only"), env_mask_key="env_mask")
    finally:
        base.close()


def _full_on_a_vector_env(cell):
    base = G.SyncVecGymEnv("CartPole-v1", num_envs=2, categorical_action_encoding=True)
    kind = cell["kind"]
    try:
        _monitored(base, _constraint(kind, G.CARTPOLE_SYMBOLS, reset="full"),
                   not kind.startswith("action-only"))
    finally:
        base.close()


class _EnvMask(Transform):
    """An env's own mask (all actions allowed) at ``"env_mask"``, as a masked env declares it."""

    def __init__(self, num_actions: int) -> None:
        super().__init__(in_keys=[], out_keys=["env_mask"])
        self.num_actions = num_actions

    def _call(self, next_tensordict):
        shape = (*next_tensordict.batch_size, self.num_actions)
        return next_tensordict.set("env_mask", torch.ones(shape, dtype=torch.bool))

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        shape = (*observation_spec.shape, self.num_actions)
        observation_spec["env_mask"] = Binary(n=self.num_actions, shape=shape, dtype=torch.bool)
        return observation_spec


def _env_mask_on_a_vector_env(cell):
    base = G.SyncVecGymEnv("CartPole-v1", num_envs=2, categorical_action_encoding=True)
    kind = cell["kind"]
    try:
        env = TransformedEnv(base, _EnvMask(2))
        _monitored(env, _constraint(kind, G.CARTPOLE_SYMBOLS),
                   not kind.startswith("action-only"), env_mask_key="env_mask")
    finally:
        base.close()


def _per_constraint_lookahead(cell):
    constraints = _constraint(cell["kind"], G.CARTPOLE_SYMBOLS)
    values = TensorDictModule(torch.nn.Linear(4, 2), ["observation"], ["logits"])
    if cell["actor"] == "enforcer":
        q_actor = QValueActor(torch.nn.Linear(4, 2), in_keys=["observation"], spec=Categorical(2))
        ConstraintEnforcer(q_actor, constraints, lookahead="per-constraint")
    else:
        actor = ProbabilisticActor(values, in_keys={"logits": "logits",
                                                    "mask": ("constraints", "actor_mask")},
                                   distribution_class=MaskedCategorical, spec=Categorical(2))
        masked_actor(actor, constraints, lookahead="per-constraint")


def _discrete_chooser_on_box_actions(cell):
    constraints = _constraint(cell["kind"], SIGN)
    if cell["actor"] == "enforcer":
        q_actor = QValueActor(torch.nn.Linear(2, 2), in_keys=["observation"],
                              action_space="categorical")
        ConstraintEnforcer(q_actor, constraints, spec=BOX)
    else:
        net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(2, 4), NormalParamExtractor()),
                               ["observation"], ["loc", "scale"])
        actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                                   spec=BOX if cell["kind"].startswith("action") else None)
        masked_actor(actor, constraints)


def _partition_on_a_game(cell):
    base, _ = _game(cell["stack"])
    try:
        constraints = _constraint(cell["kind"], SIGN)
        labeled = not cell["kind"].startswith("action-only")
        batch = tuple(base.batch_size)
        labeler = [Labeler(["x", "y"], lambda obs: torch.zeros(*batch, 2, dtype=torch.bool))
                   ] if labeled else []
        env = TransformedEnv(base, Compose(*labeler, *[ConstraintMonitor(c) for c in constraints]))
        env.observation_spec  # noqa: B018
    finally:
        base.close()


def _per_constraint_projection(cell):
    ActionProjection(_constraint(cell["kind"], SIGN), lookahead="per-constraint")


#: How to build each enforced rule's cells (keyed by the rule's error fragment), and the
#: axes the build reads (one build per distinct value of those, over the rule's region).
BUILDERS = {
    "is not in the env's observation spec": (_env_mask_on_a_game, ("kind", "stack")),
    "reset='full' cannot end single episodes": (_full_on_a_vector_env, ("kind", "stack")),
    "lookahead='per-constraint' is not available": (_per_constraint_lookahead,
                                                    ("kind", "actor")),
    "cannot be read for the rows a GymEnv(num_envs=...) resets itself": (
        _env_mask_on_a_vector_env, ("kind",)),
    "a mask over cells cannot choose a continuous action": (
        _discrete_chooser_on_box_actions, ("kind", "actor")),
    "is an ActionPartition of a Box action space": (_partition_on_a_game, ("stack",)),
    "ActionProjection: lookahead='per-constraint' has no safety game": (
        _per_constraint_projection, ("kind", "actor")),
}


def _cells(rule: cap.Rule):
    """One cell of the rule's region per distinct value of the axes its builder reads."""
    reads = BUILDERS[rule.refused.error][1]
    axes = [rule.axes.get(axis) or cap.AXES[axis] for axis in reads]
    for values in itertools.product(*axes):
        cell = {axis: cap.AXES[axis][0] for axis in cap.AXES}  # the rest: a value covered
        for axis in cap.AXES:
            if rule.axes.get(axis):
                cell[axis] = rule.axes[axis][0]
        cell.update(zip(reads, values, strict=True))
        yield cell


ENFORCED = [r for r in cap.RULES if r.refused.enforced]
CASES = [(r, cell) for r in ENFORCED for cell in _cells(r)]


def _id(case):
    rule, cell = case
    return f"{rule.refused.error[:20]}-{cell['kind']}-{cell['actor']}-{cell['stack']}"


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_every_refused_cell_refuses_when_built(case):
    rule, cell = case
    answer = cap.support(**cell, reset=rule.resets[0] if rule.resets else "partial",
                         lookahead=rule.lookaheads[0] if rule.lookaheads else True,
                         action=rule.actions[0] if rule.actions else "discrete")
    assert answer == rule.refused
    with pytest.raises(TorchrlFLError) as err:
        BUILDERS[rule.refused.error][0](cell)
    message = str(err.value)
    assert rule.refused.error in message and "\n" not in message
    assert any(w in message for w in INSTEAD), message
    assert any(w in rule.refused.message for w in INSTEAD)


def test_every_enforced_rule_has_a_builder():
    assert {r.refused.error for r in ENFORCED} == set(BUILDERS)


def test_every_cell_that_is_not_exact_is_refused():
    # a rule the library does not refuse yet would be listed as "not exact, not refused yet"
    assert [r for r in cap.RULES if not r.refused.enforced] == []
    assert "not refused yet" not in cap.rules_table()


def test_support_answers_every_cell():
    counts = {(a, k): 0 for a in cap.ACTION_SPACES for k in ("exact", "refused")}
    for kind, actor, stack, collector, reset, look, action in itertools.product(
            *cap.AXES.values(), cap.RESETS, (True, False, "per-constraint"), cap.ACTION_SPACES):
        answer = cap.support(kind, actor, stack, collector, reset=reset, lookahead=look,
                             action=action)
        cell = {"kind": kind, "actor": actor, "stack": stack, "collector": collector}
        covering = [r for r in cap.RULES
                    if r.covers(cell, reset, cap._lookahead_name(look), action)]
        assert answer == (covering[0].refused if covering else cap.Exact())
        counts[action, "exact" if covering == [] else "refused"] += 1
    assert counts["discrete", "exact"] > counts["discrete", "refused"] > 0
    # on Box actions half the actors (the enforcer, masked_actor) and the games are refused
    assert counts["box", "exact"] > 0 and counts["box", "refused"] > counts["discrete", "refused"]


def test_box_actions_refuse_the_discrete_choosers_and_take_any_actor_under_the_projection():
    for actor in ("enforcer", "masked"):
        answer = cap.support("action-only", actor, "single", "loop", action="box")
        assert isinstance(answer, cap.Refused) and "ActionProjection" in answer.message
        assert cap.support("action-only", actor, "single", "loop") == cap.Exact()
    for kind, actor, stack in itertools.product(cap.KINDS, ("random", "none"),
                                                ("single", "serial", "parallel", "batched")):
        assert cap.support(kind, actor, stack, "collector", action="box") == cap.Exact()
    assert isinstance(cap.support("action-only", "none", "minatar", "loop", action="box"),
                      cap.Refused)
    with pytest.raises(TorchrlFLError, match=r"Invalid action 'continuous'.*'box'"):
        cap.support("action-only", "none", "single", "loop", action="continuous")


def test_invalid_values_are_errors_that_list_the_axis():
    with pytest.raises(TorchrlFLError, match=r"Invalid stack 'atari'.*'ale-pixels'"):
        cap.support("action-only", "none", "atari", "loop")
    with pytest.raises(TorchrlFLError, match=r"Invalid reset 'soft'"):
        cap.support("action-only", "none", "single", "loop", reset="soft")
    with pytest.raises(TorchrlFLError, match="reset='full' cannot end one episode"):
        cap.check_cell("mixed", "none", "vector", "ray", reset="full")


def test_every_value_is_described():
    for axis, values in cap.AXES.items():
        for v in values:
            assert all(part in cap.VALUES for part in re.split(r"(?=\+)", v)), (axis, v)


def _block(text: str, name: str) -> str:
    start, end = f".. begin generated: {name}\n", f".. end generated: {name}\n"
    assert start in text and end in text, f"{DOCS} has no {name} block"
    return text.split(start, 1)[1].split(end, 1)[0].strip("\n") + "\n"


def test_the_semantics_page_shows_the_data():
    text = DOCS.read_text()
    assert _block(text, "torchrl_fl.capabilities.rules_table()") == cap.rules_table()
    for values in cap.AXES.values():
        for v in values:
            assert f"``{v}``" in text, v
