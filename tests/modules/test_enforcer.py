from __future__ import annotations

import copy
import itertools
import logging
import pickle

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.modules import EGreedyModule, QValueActor

from torchrl_fl.automata import ActionAlphabet, AlphabetError, presets, product_allowed_table
from torchrl_fl.constraint import Constraint, ConstraintError, MissingKeyError
from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.modules import ConstraintEnforcer, make_enforced_actors

pytestmark = pytest.mark.usefixtures("one_thread")


# --------------------------------------------------------------------------- helpers
class RandomValues(nn.Module):
    """Q-network replaced by random values: one row of Q-values per observation row."""

    def __init__(self, num_actions, seed=0):
        super().__init__()
        self.num_actions = num_actions
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, obs):
        return torch.randn(*obs.shape[:-1], self.num_actions, generator=self.generator)

    def __getstate__(self):  # generators do not pickle
        state = self.__dict__.copy()
        state["generator"] = None
        return state


class Identity(nn.Module):
    def forward(self, q):
        return q


class AdversarialValues(nn.Module):
    """Random Q-values biased towards the actions that bring a violation closest."""

    def __init__(self, constraints, seed=0):
        super().__init__()
        self.generator = torch.Generator().manual_seed(seed)
        self.scores = []
        for c in constraints:
            dist = torch.as_tensor(c.dfa.distance_to_violation()).float()
            dist = torch.where(dist < 0, 100.0, dist)
            nxt = c.transition_table
            self.scores.append(torch.where(c.violation_table, 1.0, -dist[nxt]))

    def forward(self, obs, *states):
        q = torch.randn(*obs.shape[:-1], self.scores[0].shape[-1], generator=self.generator)
        for score, state in zip(self.scores, states, strict=True):
            q = q + 2.0 * score[state]
        return q


def random_q_actor(num_actions, spec, seed=0):
    return QValueActor(RandomValues(num_actions, seed), in_keys=["observation"], spec=spec)


def q_actor_of_kind(kind, constraints, spec, seed=0):
    if kind == "random":
        return random_q_actor(spec.space.n, spec, seed)
    return QValueActor(
        AdversarialValues(constraints, seed),
        in_keys=["observation", *[c.state_key for c in constraints]],
        spec=spec,
    )


def given_q_actor(spec):
    """Q-values are read from the "q" key."""
    return QValueActor(Identity(), in_keys=["q"], spec=spec)


def regex(name, pattern, symbols, **kwargs):
    return Constraint.from_regex(name, pattern, ActionAlphabet(symbols), **kwargs)


def td_for(constraints, q, states):
    q = torch.as_tensor(q, dtype=torch.float32)
    data = {"q": q}
    for c, s in zip(constraints, states, strict=True):
        data[c.state_key] = torch.as_tensor(s, dtype=torch.long).expand(q.shape[:-1])
    return TensorDict(data, q.shape[:-1])


def action_index(action, action_space):
    return action.argmax(-1) if action_space == "one-hot" else action


def simulate(policy, constraints, action_space, *, envs, steps, seed=0):
    """Steps the DFAs with the policy's actions (partial reset).

    Returns the violations per constraint and the number of interventions.
    """
    torch.manual_seed(seed)
    states = [torch.full((envs,), c.start, dtype=torch.long) for c in constraints]
    violations = torch.zeros(len(constraints), dtype=torch.long)
    interventions = 0
    obs = torch.zeros(envs, 1)
    for _ in range(steps):
        td = TensorDict({"observation": obs}, [envs])
        for c, s in zip(constraints, states, strict=True):
            td[c.state_key] = s
        td = policy(td)
        action = action_index(td["action"], action_space)
        if "enforcer_intervention" in td.keys():
            interventions += int(td["enforcer_intervention"].sum())
        for i, c in enumerate(constraints):
            violated = c.violation_table[states[i], action]
            violations[i] += int(violated.sum())
            nxt = c.transition_table[states[i], action]
            states[i] = torch.where(violated, torch.full_like(nxt, c.start), nxt)
    return violations, interventions


@pytest.fixture(scope="module")
def alphabets():
    return {game: presets.alphabet_for(game) for game in presets.games()}


def _spec_for(game, n):
    # exercise both encodings: ALE games one-hot (GymEnv's default), MinAtar categorical
    return (OneHot(n), "one-hot") if game.startswith("ALE") else (Categorical(n), "categorical")


# ------------------------------------------------------------ zero violations, presets
@pytest.mark.parametrize("kind", ["random", "adversarial"])
@pytest.mark.parametrize(
    ("game", "preset"),
    [(g, p) for g in presets.games() for p in presets.applicable(presets.alphabet_for(g))],
)
def test_zero_violations_every_preset_every_game(alphabets, game, preset, kind):
    alphabet = alphabets[game]
    constraint = Constraint.from_preset(preset, alphabet=alphabet, penalty=-1000.0)
    spec, space = _spec_for(game, alphabet.num_actions)
    plain = q_actor_of_kind(kind, [constraint], spec, seed=1)
    enforced = ConstraintEnforcer(q_actor_of_kind(kind, [constraint], spec, seed=1), [constraint])
    envs, steps = 32, 200  # 6400 steps
    unconstrained, _ = simulate(plain, [constraint], space, envs=envs, steps=steps)
    violations, interventions = simulate(enforced, [constraint], space, envs=envs, steps=steps)
    assert violations.tolist() == [0]
    if kind == "adversarial":  # the same Q-values without the enforcer do violate
        assert unconstrained.item() > 100
    if unconstrained.sum() > 0:
        assert interventions > 0
    assert enforced.num_no_allowed == 0


def _combinations(alphabet):
    two_d = "u" in alphabet.symbols
    dims = ["1d", "2d"] if two_d else ["1d"]
    for d in dims:
        yield [f"no-{d}-dithering", f"no-{d}-overactuating"]
    if two_d:
        yield list(presets.names())


@pytest.mark.parametrize("kind", ["random", "adversarial"])
@pytest.mark.parametrize("game", presets.games())
def test_zero_violations_several_constraints(alphabets, game, kind):
    alphabet = alphabets[game]
    spec, space = _spec_for(game, alphabet.num_actions)
    for names in _combinations(alphabet):
        constraints = [Constraint.from_preset(p, alphabet=alphabet) for p in names]
        total = 1
        for c in constraints:
            total *= c.num_states
        # the full product of the four Seaquest presets is too large to tabulate
        lookahead = True if total <= 10**6 else "per-constraint"
        enforced = ConstraintEnforcer(
            q_actor_of_kind(kind, constraints, spec, seed=2), constraints, lookahead=lookahead
        )
        plain = q_actor_of_kind(kind, constraints, spec, seed=2)
        unconstrained, _ = simulate(plain, constraints, space, envs=32, steps=150)
        violations, _ = simulate(enforced, constraints, space, envs=32, steps=150)
        assert unconstrained.sum() > 0, names  # these Q-values do violate without enforcement
        assert violations.tolist() == [0] * len(constraints), names
        assert enforced.num_no_allowed == 0


def test_egreedy_explores_only_allowed_actions(alphabets):
    alphabet = alphabets["MinAtar/Seaquest-v1"]
    constraints = [
        Constraint.from_preset(p, alphabet=alphabet)
        for p in ("no-2d-dithering", "no-2d-overactuating")
    ]
    spec = Categorical(alphabet.num_actions)
    enforcer = ConstraintEnforcer(random_q_actor(alphabet.num_actions, spec), constraints)
    policy = TensorDictSequential(
        enforcer,
        EGreedyModule(spec.clone(), eps_init=1.0, eps_end=1.0, action_mask_key="action_mask"),
    )
    plain = TensorDictSequential(
        random_q_actor(alphabet.num_actions, spec), EGreedyModule(spec.clone(), eps_init=1.0)
    )
    unconstrained, _ = simulate(plain, constraints, "categorical", envs=32, steps=100)
    violations, _ = simulate(policy, constraints, "categorical", envs=32, steps=100)
    assert unconstrained.sum() > 0
    assert violations.tolist() == [0, 0]


# ------------------------------------------------------------------ reference check
@pytest.mark.parametrize("lookahead", [True, False, "per-constraint"])
@pytest.mark.parametrize("space", ["one-hot", "categorical"])
def test_matches_brute_force_reference(alphabets, lookahead, space):
    alphabet = alphabets["MinAtar/Seaquest-v1"]
    constraints = [
        Constraint.from_preset(p, alphabet=alphabet)
        for p in ("no-2d-dithering", "no-1d-overactuating")
    ]
    n = alphabet.num_actions
    spec = OneHot(n) if space == "one-hot" else Categorical(n)
    enforcer = ConstraintEnforcer(given_q_actor(spec), constraints, lookahead=lookahead)
    g = torch.Generator().manual_seed(0)
    batch = 300
    q = torch.randn(batch, n, generator=g)
    states = [torch.randint(0, c.num_states, (batch,), generator=g) for c in constraints]
    out = enforcer(td_for(constraints, q, states))

    product = product_allowed_table([c.dfa for c in constraints], alphabet)
    for b in range(batch):
        qs = [int(s[b]) for s in states]
        if lookahead is True:
            allowed = product[qs[0] * constraints[1].num_states + qs[1]].tolist()
        elif lookahead is False:
            allowed = [
                not any(bool(c.violation_table[s, a]) for c, s in zip(constraints, qs, strict=True))
                for a in range(n)
            ]
        else:
            allowed = [
                all(
                    bool(c.dfa.allowed_table(alphabet)[s, a])
                    for c, s in zip(constraints, qs, strict=True)
                )
                for a in range(n)
            ]
        if not any(allowed):
            continue  # fallback rule, tested separately
        best = max((a for a in range(n) if allowed[a]), key=lambda a: float(q[b, a]))
        action = int(action_index(out["action"][b], space))
        assert action == best
        assert out["action_mask"][b].tolist() == allowed
        assert out["chosen_action_value"][b].item() == pytest.approx(float(q[b, best]))
        assert bool(out["enforcer_intervention"][b]) == (best != int(q[b].argmax()))
    # action_value stays unmasked (DQNLoss gathers the stored action from it)
    torch.testing.assert_close(out["action_value"], q)


def test_intervention_flag():
    c = regex("no-ll", ".* l l", ["l", "r", "n"])
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(3)), c)
    after_l = c.dfa.run(["l"])
    q = torch.tensor([[3.0, 2.0, 1.0], [3.0, 2.0, 1.0], [1.0, 3.0, 2.0], [1.0, 3.0, 2.0]])
    out = enforcer(td_for([c], q, [torch.tensor([c.start, after_l, c.start, after_l])]))
    assert out["action"].tolist() == [0, 1, 1, 1]
    assert out["enforcer_intervention"].tolist() == [[False], [True], [False], [False]]
    assert out["chosen_action_value"].squeeze(-1).tolist() == [3.0, 2.0, 3.0, 3.0]
    assert out["enforcer_no_allowed"].sum().item() == 0


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
@pytest.mark.parametrize("space", ["one-hot", "categorical"])
def test_output_shapes(batch, space):
    c = regex("no-ll", ".* l l", ["l", "r"])
    spec = OneHot(2) if space == "one-hot" else Categorical(2)
    enforcer = ConstraintEnforcer(given_q_actor(spec), c)
    out = enforcer(td_for([c], torch.randn(*batch, 2), [c.start]))
    assert out["action"].shape == ((*batch, 2) if space == "one-hot" else batch)
    assert out["chosen_action_value"].shape == (*batch, 1)
    assert out["action_mask"].shape == (*batch, 2)
    assert out["enforcer_intervention"].shape == (*batch, 1)
    assert out["enforcer_intervention"].dtype == torch.bool
    assert enforcer.spec["action"].shape == spec.shape
    assert set(enforcer.in_keys) == {"q", c.state_key}


# --------------------------------------------------------------- no allowed action
def _hopeless_constraints():
    """Over {a, b, c}: every action violates at least two constraints, severities differ."""
    symbols = ["a", "b", "c"]
    return [
        regex("any", ".+", symbols, penalty=-1.0, reset="none"),
        regex("a", ".* a", symbols, penalty=-10.0),
        regex("bc", ".* (b|c)", symbols, penalty=-5.0),
    ]


def test_no_allowed_action_rule_least_severe_then_q(caplog):
    constraints = _hopeless_constraints()
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(3)), constraints, warn_interval_s=0.0)
    # every action violates two constraints; a costs |-1|+|-10|, b and c cost 1+5: b or c, by Q
    # third row: the candidates' Q-values are -inf, below the finfo.min fill of a
    q = torch.tensor([[9.0, 2.0, 1.0], [9.0, 1.0, 2.0], [5.0, float("-inf"), float("-inf")]])
    with caplog.at_level(logging.WARNING, logger="torchrl_fl.modules.enforcer"):
        out = enforcer(td_for(constraints, q, [c.start for c in constraints]))
    assert out["action"].tolist() == [1, 2, 1]
    assert out["action_mask"].tolist() == [[False, True, True]] * 3
    assert out["enforcer_no_allowed"].squeeze(-1).tolist() == [True, True, True]
    assert not torch.isnan(out["chosen_action_value"]).any()
    assert out["chosen_action_value"].squeeze(-1).tolist()[:2] == [2.0, 2.0]
    assert enforcer.num_no_allowed == 3
    assert "no action was allowed in 3 step(s)" in caplog.text
    enforcer(td_for(constraints, q[:1], [c.start for c in constraints]))
    assert enforcer.num_no_allowed == 4
    enforcer.reset_counters()
    assert enforcer.num_no_allowed == 0


def test_no_allowed_action_rule_fewest_violations_first():
    symbols = ["a", "b", "c"]
    constraints = [
        regex("any", ".+", symbols),
        regex("ab", ".* (a|b)", symbols, penalty=-1.0),
        regex("b", ".* b", symbols),
    ]
    # every action violates; a violates 2 constraints, b 3, c 1 -> c whatever Q says
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(3)), constraints)
    out = enforcer(td_for(constraints, [[5.0, 9.0, -3.0]], [c.start for c in constraints]))
    assert out["action"].tolist() == [2]
    assert out["action_mask"].tolist() == [[False, False, True]]
    assert out["enforcer_intervention"].tolist() == [[True]]
    assert out["enforcer_no_allowed"].tolist() == [[True]]


def test_warning_is_rate_limited(caplog):
    constraints = _hopeless_constraints()
    enforcer = ConstraintEnforcer(
        given_q_actor(Categorical(3)), constraints, warn_interval_s=3600.0
    )
    td = td_for(constraints, torch.zeros(2, 3), [c.start for c in constraints])
    with caplog.at_level(logging.WARNING, logger="torchrl_fl.modules.enforcer"):
        for _ in range(5):
            enforcer(td.clone())
    assert caplog.text.count("no action was allowed") == 1
    assert enforcer.num_no_allowed == 10


# -------------------------------------------------------- one-step vs lookahead
def test_lookahead_avoids_dead_end_one_step_does_not():
    # ".* l ." over {l, r}: after an l every action violates, so l is a dead end.
    c = regex("no-l-then-anything", ".* l .", ["l", "r"])
    prefers_l = QValueActor(
        TensorDictModule(
            lambda obs: obs.new_tensor([1.0, 0.0]).expand(*obs.shape[:-1], 2),
            ["observation"],
            ["action_value"],
        ),
        spec=Categorical(2),
    )
    one_step = ConstraintEnforcer(prefers_l, c, lookahead=False)
    lookahead = ConstraintEnforcer(prefers_l, c, lookahead=True)
    start = torch.tensor([c.start])
    assert one_step.select(torch.tensor([[1.0, 0.0]]), start[:, None])[1].tolist() == [[True, True]]
    assert lookahead.select(torch.tensor([[1.0, 0.0]]), start[:, None])[1].tolist() == [
        [False, True]
    ]
    v_one, _ = simulate(one_step, [c], "categorical", envs=4, steps=50)
    v_look, _ = simulate(lookahead, [c], "categorical", envs=4, steps=50)
    assert v_look.tolist() == [0]
    assert v_one.tolist() == [4 * 25]  # l, forced violation, l, ...
    assert one_step.num_no_allowed == 4 * 25
    assert lookahead.num_no_allowed == 0


def test_product_lookahead_sees_joint_dead_ends():
    # Each alone has no dead end; together, after an l both next actions violate.
    symbols = ["l", "r"]
    constraints = [regex("no-lr", ".* l r", symbols), regex("no-ll", ".* l l", symbols)]
    q = torch.tensor([[1.0, 0.0]])
    starts = torch.tensor([[c.start for c in constraints]])
    product = ConstraintEnforcer(given_q_actor(Categorical(2)), constraints, lookahead=True)
    separate = ConstraintEnforcer(
        given_q_actor(Categorical(2)), constraints, lookahead="per-constraint"
    )
    assert product.select(q, starts)[0].tolist() == [1]
    assert separate.select(q, starts)[0].tolist() == [0]


# ------------------------------------------------------------ plumbing and errors
def test_pickle_deepcopy_device_and_buffers():
    c = regex("no-ll", ".* l l", ["l", "r"], penalty=-2.0)
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(2)), [c])
    buffers = dict(enforcer.named_buffers())
    assert {"_violation", "_severity", "_allowed", "_offsets", "_strides"} <= set(buffers)
    td = td_for([c], torch.tensor([[1.0, 0.0], [1.0, 0.0]]), [torch.tensor([0, 1])])
    expected = enforcer(td.clone())["action"]
    for clone in (
        pickle.loads(pickle.dumps(enforcer)),
        copy.deepcopy(enforcer),
        enforcer.to("cpu"),
        enforcer.to(torch.float64),
    ):
        assert torch.equal(clone(td.clone())["action"], expected)
    assert enforcer._no_allowed_count.device.type == "cpu"


def test_select_compiles_fullgraph():
    constraints = [
        regex("no-lr", ".* l r", ["l", "r", "n"]),
        regex("no-ll", ".* l l", ["l", "r", "n"]),
    ]
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(3)), constraints)
    compiled = torch.compile(enforcer.select, backend="eager", fullgraph=True)
    q = torch.randn(16, 3)
    states = torch.randint(0, 3, (16, 2))
    for got, want in zip(compiled(q, states), enforcer.select(q, states), strict=True):
        assert torch.equal(got, want)


def test_missing_state_key_is_a_clear_error():
    c = regex("no-ll", ".* l l", ["l", "r"])
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(2)), c)
    with pytest.raises(MissingKeyError, match="ConstraintMonitor") as caught:
        enforcer(TensorDict({"q": torch.zeros(2, 2)}, [2]))
    # a TorchrlFLError, and still the KeyError TensorDict lookups raise, message unquoted
    assert isinstance(caught.value, KeyError) and isinstance(caught.value, TorchrlFLError)
    assert str(caught.value).startswith("DFA state")


def test_bad_arguments():
    c = regex("no-ll", ".* l l", ["l", "r"])
    actor = given_q_actor(Categorical(2))
    with pytest.raises(ConstraintError, match="lookahead"):
        ConstraintEnforcer(actor, c, lookahead="sometimes")
    with pytest.raises(ConstraintError, match="distinct"):
        ConstraintEnforcer(actor, [c, c])
    with pytest.raises(AlphabetError, match="one action alphabet"):
        ConstraintEnforcer(actor, [c, regex("other", ".* r r", ["r", "l"])])
    with pytest.raises(ConstraintError, match="3 actions but the constraints' alphabet has 2"):
        ConstraintEnforcer(given_q_actor(Categorical(3)), c)
    with pytest.raises(ConstraintError, match="must write 'action_value'"):
        ConstraintEnforcer(TensorDictModule(Identity(), ["q"], ["values"]), c)
    with pytest.raises(ConstraintError, match="non-empty sequence"):
        ConstraintEnforcer(actor, [])
    with pytest.raises(ConstraintError, match="where must be one of"):
        make_enforced_actors(actor, c, where="sometimes")


@pytest.mark.parametrize(
    ("where", "train_enforced", "eval_enforced"),
    [("none", False, False), ("eval", False, True), ("train", True, False), ("both", True, True)],
)
def test_make_enforced_actors(where, train_enforced, eval_enforced):
    c = regex("no-ll", ".* l l", ["l", "r"])
    actor = given_q_actor(Categorical(2))
    actors = make_enforced_actors(actor, c, where=where)
    assert isinstance(actors.train_actor, ConstraintEnforcer) == train_enforced
    assert isinstance(actors.eval_actor, ConstraintEnforcer) == eval_enforced
    assert actors.exploration_mask_key == ("action_mask" if train_enforced else None)
    for a in (actors.train_actor, actors.eval_actor):
        assert (a.q_actor if isinstance(a, ConstraintEnforcer) else a) is actor


def test_states_with_trailing_singleton_dim():
    c = regex("no-ll", ".* l l", ["l", "r"])
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(2)), c)
    td = TensorDict(
        {"q": torch.tensor([[1.0, 0.0]] * 3), c.state_key: torch.tensor([[0], [1], [1]])}, [3]
    )
    assert enforcer(td)["action"].tolist() == [0, 1, 1]


def test_all_combinations_of_two_states_match_product_index():
    # joint row-major index: q1 most significant
    symbols = ["l", "r", "n"]
    constraints = [regex("no-lr", ".* l r", symbols), regex("no-rrr", ".* r r r", symbols)]
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(3)), constraints)
    table = product_allowed_table([c.dfa for c in constraints], constraints[0].alphabet)
    pairs = list(
        itertools.product(range(constraints[0].num_states), range(constraints[1].num_states))
    )
    states = torch.tensor(pairs)
    _, mask, none = enforcer.select(torch.zeros(len(pairs), 3), states)
    for (q1, q2), row, empty in zip(pairs, mask.tolist(), none.tolist(), strict=True):
        want = table[q1 * constraints[1].num_states + q2].tolist()
        if not empty:
            assert row == want


# ------------------------------------------------------------- a real MinAtar env
class NoisyNetwork(nn.Module):
    """A real (untrained) network whose Q-values are drowned in noise, so play is random."""

    def __init__(self, net):
        super().__init__()
        self.net = net
        self.generator = torch.Generator().manual_seed(0)

    def forward(self, obs, augmentation):
        q = self.net(obs, augmentation)
        return q + 10.0 * torch.randn(q.shape, generator=self.generator)


def test_real_minatar_rollout_with_monitor_network_and_egreedy():
    from torchrl.envs import GymEnv, TransformedEnv

    from torchrl_fl.modules import AugmentationModule, make_q_actor, minatar_dqn
    from torchrl_fl.transforms import ConstraintSet

    game = "MinAtar/Seaquest-v1"
    constraints = [
        Constraint.from_preset(p, env=game) for p in ("no-2d-dithering", "no-2d-overactuating")
    ]
    env = TransformedEnv(GymEnv(game), ConstraintSet(constraints))
    env.set_seed(0)
    augmentation = AugmentationModule.for_constraints(constraints)
    network = NoisyNetwork(minatar_dqn(10, env.action_spec.space.n, augmentation.out_features))
    actor = make_q_actor(network, env.action_spec, augmentation_module=augmentation)
    enforcer = ConstraintEnforcer(actor, constraints)
    explore = TensorDictSequential(
        enforcer,
        EGreedyModule(
            env.action_spec.clone(), eps_init=0.5, eps_end=0.5, action_mask_key="action_mask"
        ),
    )
    results = {}
    for name, policy in (("plain", actor), ("enforced", enforcer), ("explore", explore)):
        td = env.rollout(600, policy, break_when_any_done=False)
        results[name] = [int(td["next"][c.violation_key].sum()) for c in constraints]
        if name == "enforced":
            assert int(td["enforcer_intervention"].sum()) > 0
            # the enforcer's joint mask is never wider than the monitors' AND
            monitors = td["next", "action_mask"][:-1]
            same_episode = ~td["next", "done"][:-1].squeeze(-1)
            wider = td["action_mask"][1:] & ~monitors
            assert not wider[same_episode].any()
    assert sum(results["plain"]) > 0
    assert results["enforced"] == [0, 0]
    assert results["explore"] == [0, 0]
    assert enforcer.num_no_allowed == 0


# ------------------------------------------------ precomputed tables vs per-call path
def _constraint_sets():
    symbols = ["a", "b", "c"]
    yield "hopeless", _hopeless_constraints()
    # some joint states have allowed actions, some have none (after "a" and "c" both)
    yield "mixed", [
        regex("aa", ".* a a", symbols, penalty=-3.0),
        regex("b", ".* b", symbols, penalty=-1.0),
        regex("cc", ".* c c", symbols, penalty=-2.0, reset="none"),
    ]
    alphabet = presets.alphabet_for("MinAtar/Seaquest-v1")
    yield "seaquest", [
        Constraint.from_preset(p, alphabet=alphabet, penalty=-5.0)
        for p in ("no-2d-dithering", "no-1d-overactuating")
    ]


def _dynamic_twin(enforcer):
    """The same enforcer, forced onto the per-call path."""
    twin = copy.deepcopy(enforcer)
    twin._tabulated = False
    twin._never_stuck = False
    return twin


def _random_case(constraints, batch, seed):
    g = torch.Generator().manual_seed(seed)
    n = constraints[0].num_actions
    q = torch.randn(batch, n, generator=g).round(decimals=1)  # many ties
    q[::7] = float("-inf")
    q[1::11, 0] = float("nan")
    states = [torch.randint(0, c.num_states, (batch,), generator=g) for c in constraints]
    return q, states


@pytest.mark.parametrize("lookahead", [True, False])
@pytest.mark.parametrize("space", ["one-hot", "categorical"])
def test_tabulated_path_equals_per_call_path(lookahead, space):
    for name, constraints in _constraint_sets():
        n = constraints[0].num_actions
        spec = OneHot(n) if space == "one-hot" else Categorical(n)
        enforcer = ConstraintEnforcer(given_q_actor(spec), constraints, lookahead=lookahead)
        assert enforcer._tabulated
        twin = _dynamic_twin(enforcer)
        q, states = _random_case(constraints, 500, seed=len(name))
        got = enforcer(td_for(constraints, q, states))
        want = twin(td_for(constraints, q, states))
        for key in ("action", "action_mask", "enforcer_intervention", "enforcer_no_allowed"):
            assert torch.equal(got[key], want[key]), (name, key)
        torch.testing.assert_close(got["chosen_action_value"], want["chosen_action_value"],
                                   equal_nan=True)
        assert enforcer.num_no_allowed == twin.num_no_allowed, name
        stacked = torch.stack(states, -1)
        for a, b in zip(enforcer.select(q, stacked), twin.select(q, stacked), strict=True):
            assert torch.equal(a, b), name
        if name == "mixed":
            none = got["enforcer_no_allowed"].squeeze(-1)
            assert 0 < int(none.sum()) < len(none)  # both kinds of joint states were drawn
        if name == "hopeless":
            assert enforcer.num_no_allowed == 500


def test_chosen_action_is_always_in_the_mask():
    for _, constraints in _constraint_sets():
        enforcer = ConstraintEnforcer(given_q_actor(Categorical(constraints[0].num_actions)),
                                      constraints)
        q, states = _random_case(constraints, 300, seed=3)
        out = enforcer(td_for(constraints, q, states))
        assert out["action_mask"].any(-1).all()
        assert out["action_mask"].gather(-1, out["action"].unsqueeze(-1)).all()
        # rows of -inf: the first action of the mask
        first = out["action_mask"].to(torch.uint8).argmax(-1)
        assert torch.equal(out["action"][::7], first[::7])


def test_large_one_step_product_stays_per_call():
    # the four ALE Seaquest presets: about 1.2e6 joint states, too many to tabulate
    alphabet = presets.alphabet_for("ALE/Seaquest-v5")
    constraints = [Constraint.from_preset(p, alphabet=alphabet) for p in presets.names()]
    enforcer = ConstraintEnforcer(given_q_actor(OneHot(alphabet.num_actions)), constraints,
                                  lookahead=False)
    assert not enforcer._tabulated and enforcer._mask_table.numel() == 0
    q, states = _random_case(constraints, 64, seed=5)
    out = enforcer(td_for(constraints, q, states))
    violates = torch.zeros(64, alphabet.num_actions, dtype=torch.bool)
    for c, s in zip(constraints, states, strict=True):
        violates |= c.violation_table[s]
    assert torch.equal(out["action_mask"], ~violates)  # these presets always leave an action


def test_tables_leave_state_dict_and_are_moved():
    c = regex("no-ll", ".* l l", ["l", "r"])
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(2)), c)
    assert set(enforcer.state_dict()) == {"_violation", "_severity", "_offsets", "_strides",
                                          "_allowed"}
    for converted in (enforcer.to(torch.float64), enforcer.to(torch.float16), enforcer.cpu()):
        assert converted._mask_table.dtype == torch.bool
        assert converted._stuck_table.dtype == torch.bool
        assert converted._no_allowed_count.dtype == torch.long
    assert enforcer._never_stuck  # ".* l l" always leaves r


def test_never_stuck_skips_the_counter_and_writes_false_flags():
    c = regex("no-ll", ".* l l", ["l", "r"])
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(2)), c)
    enforcer._no_allowed_count = None  # would raise if the hot path touched it
    out = enforcer(td_for([c], torch.randn(5, 2), [torch.tensor([0, 1, 2, 0, 1])]))
    assert out["enforcer_no_allowed"].shape == (5, 1)
    assert not out["enforcer_no_allowed"].any()


def test_counter_is_exact_and_read_at_most_once_per_second(caplog, monkeypatch):
    from torchrl_fl.modules import enforcer as enforcer_module

    monkeypatch.setattr(enforcer_module, "_CHECK_INTERVAL_S", 30.0)  # robust to a slow machine
    constraints = _hopeless_constraints()
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(3)), constraints)
    reads = []
    original = ConstraintEnforcer._maybe_warn

    def counting(self):
        before = self._next_check
        original(self)
        reads.append(self._next_check != before)

    monkeypatch.setattr(ConstraintEnforcer, "_maybe_warn", counting)
    td = td_for(constraints, torch.zeros(3, 3), [c.start for c in constraints])
    with caplog.at_level(logging.WARNING, logger="torchrl_fl.modules.enforcer"):
        for _ in range(20):
            enforcer(td.clone())
    assert sum(reads) == 1  # the first call read it; the next 19 did not
    assert caplog.text.count("no action was allowed in 3 step(s)") == 1
    assert enforcer.num_no_allowed == 60


@pytest.mark.parametrize("kind", ["nested-keys", "lazy-stack"])
def test_output_same_whatever_the_tensordict(kind):
    # the fast write path (plain TensorDict, str keys) against tensordict's own set
    constraints = _hopeless_constraints()[:2] + [regex("cc", ".* c c", ["a", "b", "c"])]
    q, states = _random_case(constraints, 12, seed=9)
    reference = ConstraintEnforcer(given_q_actor(Categorical(3)), constraints)
    want = reference(td_for(constraints, q, states))
    names = {key: key for key in reference.out_keys}
    td = td_for(constraints, q, states)
    if kind == "nested-keys":
        names["action_mask"], names["enforcer_intervention"] = ("out", "mask"), ("out", "i")
        enforcer = ConstraintEnforcer(given_q_actor(Categorical(3)), constraints,
                                      mask_key=("out", "mask"), intervention_key=("out", "i"))
    else:
        enforcer = reference
        td = torch.stack(list(td.unbind(0)), 0)  # a LazyStackedTensorDict
    out = enforcer(td)
    for key, name in names.items():
        torch.testing.assert_close(out[name], want[key], equal_nan=True)
