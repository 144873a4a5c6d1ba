"""The enforcer's inputs: Q-value dtypes, out-of-range states, dtype casts and an env's mask."""

from __future__ import annotations

import copy
import itertools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.modules import QValueActor

from torchrl_fl.automata import ActionAlphabet, product_allowed_table
from torchrl_fl.constraint import Constraint, ConstraintError, MissingKeyError
from torchrl_fl.modules import ConstraintEnforcer

SYMBOLS = ["a", "b", "c", "d"]


class Identity(nn.Module):
    def forward(self, q):
        return q


def given_q_actor(spec):
    # QValueActor's own argmax rejects integer values; the enforcer does not need it
    if spec is None:
        return TensorDictModule(Identity(), ["q"], ["action_value"])
    return QValueActor(Identity(), in_keys=["q"], spec=spec)


def regex(name, pattern, symbols=SYMBOLS, **kwargs):
    return Constraint.from_regex(name, pattern, ActionAlphabet(symbols), **kwargs)


def td_for(constraints, q, states, mask=None):
    q = torch.as_tensor(q)
    data = {"q": q}
    for c, s in zip(constraints, states, strict=True):
        data[c.state_key] = torch.as_tensor(s, dtype=torch.long).expand(q.shape[:-1])
    if mask is not None:
        data["env_mask"] = mask
    return TensorDict(data, q.shape[:-1])


def first_best(values, candidates):
    """Index of the largest value among candidates, first on ties (plain Python)."""
    best = None
    for a in candidates:
        if best is None or values[a] > values[best]:
            best = a
    return best


# ------------------------------------------------------------------- Q-value dtypes
@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.int8, torch.uint8, torch.bool])
def test_integer_and_bool_values_are_compared_exactly(dtype):
    c = regex("no-aa", ".* a a")
    enforcer = ConstraintEnforcer(given_q_actor(None), c, spec=Categorical(4))
    g = torch.Generator().manual_seed(0)
    if dtype == torch.bool:
        q = torch.rand(200, 4, generator=g) < 0.3
    else:
        info = torch.iinfo(dtype)
        q = torch.randint(max(info.min, -3), min(info.max, 3) + 1, (200, 4), generator=g)
        q = q.to(dtype)
        q[::5] = info.min  # every allowed value at the dtype's minimum
        q[1::5, 0] = info.max
    after_a = c.dfa.run(["a"])
    states = torch.tensor([c.start, after_a]).repeat(100)
    out = enforcer(td_for([c], q, [states]))
    for row, (values, state) in enumerate(zip(q.tolist(), states.tolist(), strict=True)):
        allowed = [a for a in range(4) if not (state == after_a and a == 0)]
        want = first_best(values, allowed)
        assert out["action"][row].item() == want, (row, values, state)
        assert out["chosen_action_value"][row].item() == values[want]
        assert out["enforcer_intervention"][row].item() == (want != first_best(values, range(4)))


def test_int64_values_beyond_float_precision():
    c = regex("no-aa", ".* a a")
    enforcer = ConstraintEnforcer(given_q_actor(None), c, spec=Categorical(4))
    big = 2**60
    q = torch.tensor([[big, big + 1, big, big + 3], [big + 2, big + 1, big, big]])
    out = enforcer(td_for([c], q, [torch.tensor([c.start, c.dfa.run(["a"])])]))
    assert out["action"].tolist() == [3, 1]  # float64 would see four equal values
    assert out["chosen_action_value"].squeeze(-1).tolist() == [big + 3, big + 1]


def test_complex_values_are_refused():
    c = regex("no-aa", ".* a a")
    enforcer = ConstraintEnforcer(given_q_actor(None), c, spec=Categorical(4))
    with pytest.raises(ConstraintError, match="must be real"):
        enforcer(td_for([c], torch.zeros(2, 4, dtype=torch.complex64), [c.start]))


# ------------------------------------------------------------- out-of-range states
@pytest.mark.parametrize("lookahead", [True, False, "per-constraint"])
@pytest.mark.parametrize(("which", "value"), [(0, -1), (0, 3), (1, -2), (1, 2), (1, 10**9)])
def test_out_of_range_state_names_constraint_value_row_and_range(lookahead, which, value):
    # "no-aa" has 3 states, "no-b" 2: state (0, 3) or (1, -1) would give an in-range joint
    # index (0 * 2 + 3, 1 * 2 - 1), and an in-range row of the other constraint's table
    constraints = [regex("no-aa", ".* a a"), regex("no-b", ".* b")]
    assert [c.num_states for c in constraints] == [3, 2]
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(4)), constraints, lookahead=lookahead)
    states = [torch.zeros(2, 3, dtype=torch.long), torch.zeros(2, 3, dtype=torch.long)]
    states[which][1, 2] = value
    td = td_for(constraints, torch.zeros(2, 3, 4), states)
    name = constraints[which].name
    high = constraints[which].num_states - 1
    pattern = rf"state {value} of constraint '{name}'.*batch index \(1, 2\).*expected 0\.\.{high}"
    with pytest.raises(ConstraintError, match=pattern):
        enforcer(td)
    stacked = torch.stack([s.reshape(-1) for s in states], -1)
    with pytest.raises(ConstraintError, match=rf"state {value} of constraint '{name}'"):
        enforcer.select(torch.zeros(6, 4), stacked)
    # the same states, in range, pass
    states[which][1, 2] = 0
    assert enforcer(td_for(constraints, torch.zeros(2, 3, 4), states))["action"].shape == (2, 3)


def test_check_states_can_be_turned_off():
    c = regex("no-aa", ".* a a")
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(4)), c, check_states=False)
    with pytest.raises(IndexError):  # torch's own error, unchecked
        enforcer(td_for([c], torch.zeros(2, 4), [torch.tensor([0, 7])]))


# ----------------------------------------------------------------------- dtype casts
def _severity_constraints():
    # every action violates two constraints; a costs 1 + 1000.25, b, c and d 1 + 1000:
    # in float16 both sums round to 1001 and the rule would fall through to the Q-values
    return [
        regex("any", ".+", penalty=-1.0, reset="none"),
        regex("a", ".* a", penalty=-1000.25),
        regex("bcd", ".* (b|c|d)", penalty=-1000.0),
    ]


@pytest.mark.parametrize("lookahead", [True, False, "per-constraint"])
@pytest.mark.parametrize("cast", ["float64", "float16", "bfloat16", "half()", "double()"])
def test_dtype_casts_never_change_the_tables(lookahead, cast):
    constraints = _severity_constraints()
    enforcer = ConstraintEnforcer(
        given_q_actor(Categorical(4)), constraints, lookahead=lookahead, action_mask_key="env_mask"
    )
    q = torch.tensor([[9.0, 1.0, 2.0, 0.0]] * 2)
    mask = torch.tensor([[True] * 4, [True, False, False, True]])
    td = td_for(constraints, q, [c.start for c in constraints], mask)
    want = enforcer(td.clone())
    assert want["action"].tolist() == [2, 3]
    before = {k: (v.dtype, v.clone()) for k, v in enforcer.state_dict().items()}
    converted = copy.deepcopy(enforcer)
    converted = (
        getattr(converted, cast[:-2])()
        if cast.endswith("()")
        else converted.to(getattr(torch, cast))
    )
    for key, (dtype, value) in before.items():
        assert converted.state_dict()[key].dtype == dtype, key
        assert torch.equal(converted.state_dict()[key], value), key
    for name in ("_mask_table", "_stuck_table", "_allowed_table", "_rank_table", "_sizes"):
        assert getattr(converted, name).dtype == getattr(enforcer, name).dtype, name
    got = converted(td.clone())
    for key in ("action", "action_mask", "enforcer_no_allowed"):
        assert torch.equal(got[key], want[key]), key
    assert converted.to("cpu")(td.clone())["action"].tolist() == [2, 3]


# ------------------------------------------------------------------- an env's mask
def _oracle_row(constraints, mode, product, states, values, env_mask):
    """The enforcer's choice from first principles: dfa.step, plain Python."""
    n = len(values)
    symbols = [constraints[0].alphabet.symbol_of(a) for a in range(n)]
    pairs = list(zip(constraints, states, strict=True))
    nxt = [[c.dfa.step(s, symbols[a]) for a in range(n)] for c, s in pairs]
    violates = [[q in c.dfa.accepting for q in row] for (c, _), row in zip(pairs, nxt, strict=True)]
    if mode == "product":
        joint = 0
        for c, s in zip(constraints, states, strict=True):
            joint = joint * c.num_states + s
        allowed = [bool(x) for x in product[joint]]
    elif mode == "one-step":
        allowed = [not any(v[a] for v in violates) for a in range(n)]
    else:
        allowed = [
            all(
                bool(c.dfa.allowed_table(c.alphabet)[s, a])
                for c, s in zip(constraints, states, strict=True)
            )
            for a in range(n)
        ]
    env = list(env_mask) if any(env_mask) else [True] * n
    candidates = [a for a in range(n) if allowed[a] and env[a]]
    stuck = not candidates
    if stuck:

        def cost(a):
            count = sum(v[a] for v in violates)
            severity = 0.0
            for c, v, row in zip(constraints, violates, nxt, strict=True):
                if v[a]:
                    p = c.penalty
                    severity += abs(p.get(row[a], 0.0) if isinstance(p, dict) else p)
            return count, severity

        legal = [a for a in range(n) if env[a]]
        least = min(cost(a) for a in legal)
        candidates = [a for a in legal if cost(a) == least]
    action = first_best(values, candidates)
    return action, [a in candidates for a in range(n)], stuck


def _mask_constraint_sets():
    yield (
        "mixed",
        [
            regex("aa", ".* a a", penalty=-3.0),
            regex("b", ".* b", penalty=-1.0),
            regex("cc", ".* c c", penalty={2: -2.0}, reset="none"),
        ],
    )
    yield (
        "contradictory",
        [
            regex("ends-a", ".* a", penalty=-2.0),
            regex("ends-bc", ".* (b|c)", penalty=-2.0),
            regex("dd", ".* d d", penalty=-1.0),
        ],
    )
    yield "single", [regex("no-a-then-any", ".* a .", penalty=-5.0)]


@pytest.mark.parametrize("lookahead", [True, False, "per-constraint"])
@pytest.mark.parametrize("space", ["one-hot", "categorical"])
def test_env_mask_matches_brute_force_oracle(lookahead, space):
    spec = OneHot(4) if space == "one-hot" else Categorical(4)
    checked_stuck = checked_free = 0
    for name, constraints in _mask_constraint_sets():
        enforcer = ConstraintEnforcer(
            given_q_actor(spec), constraints, lookahead=lookahead, action_mask_key="env_mask"
        )
        mode = enforcer.lookahead
        product = product_allowed_table([c.dfa for c in constraints], constraints[0].alphabet)
        g = torch.Generator().manual_seed(len(name))
        batch = 400
        q = torch.randint(-2, 3, (batch, 4), generator=g).float()  # many ties
        q[::9] = float("-inf")
        mask = torch.rand(batch, 4, generator=g) < 0.5
        mask[::13] = False  # an empty env mask allows every action
        states = [torch.randint(0, c.num_states, (batch,), generator=g) for c in constraints]
        out = enforcer(td_for(constraints, q, states, mask))
        for b in range(batch):
            row_states = [int(s[b]) for s in states]
            want, candidates, stuck = _oracle_row(
                constraints, mode, product, row_states, q[b].tolist(), mask[b].tolist()
            )
            action = out["action"][b]
            action = int(action.argmax() if space == "one-hot" else action)
            assert action == want, (name, b)
            assert out["action_mask"][b].tolist() == candidates, (name, b)
            assert out["enforcer_no_allowed"][b].item() == stuck, (name, b)
            checked_stuck += stuck
            checked_free += not stuck
        # without the env's mask the enforcer's choice is the oracle's with every action legal
        plain = ConstraintEnforcer(given_q_actor(spec), constraints, lookahead=lookahead)
        out = plain(td_for(constraints, q, states))
        for b in range(0, batch, 7):
            want, _, stuck = _oracle_row(
                constraints, mode, product, [int(s[b]) for s in states], q[b].tolist(), [True] * 4
            )
            action = out["action"][b]
            assert int(action.argmax() if space == "one-hot" else action) == want
    assert checked_stuck > 100 and checked_free > 100  # both branches were exercised


@pytest.mark.parametrize("lookahead", [True, False])
def test_env_mask_tabulated_path_equals_per_call_path(lookahead):
    for _, constraints in _mask_constraint_sets():
        enforcer = ConstraintEnforcer(
            given_q_actor(Categorical(4)),
            constraints,
            lookahead=lookahead,
            action_mask_key="action_mask",
        )
        assert enforcer._tabulated and enforcer._rank_table.shape == enforcer._mask_table.shape
        twin = copy.deepcopy(enforcer)
        twin._tabulated = False
        g = torch.Generator().manual_seed(4)
        q = torch.randn(300, 4, generator=g).round()
        mask = torch.rand(300, 4, generator=g) < 0.4
        states = [torch.randint(0, c.num_states, (300,), generator=g) for c in constraints]
        # action_mask_key == mask_key: read first, then overwritten with the chosen mask
        got = enforcer(td_for(constraints, q, states).set("action_mask", mask.clone()))
        want = twin(td_for(constraints, q, states).set("action_mask", mask.clone()))
        for key in ("action", "action_mask", "enforcer_no_allowed"):
            assert torch.equal(got[key], want[key]), key
        stacked = torch.stack(states, -1)
        for a, b in zip(
            enforcer.select(q, stacked, mask), twin.select(q, stacked, mask), strict=True
        ):
            assert torch.equal(a, b)
        legal = mask | ~mask.any(-1, keepdim=True)
        assert (got["action_mask"] & ~legal).sum() == 0  # never outside the env's mask


def test_env_mask_every_joint_state_every_mask():
    # exhaustive over one small product: all joint states x all 15 non-empty masks
    constraints = list(_mask_constraint_sets())[1][1]
    enforcer = ConstraintEnforcer(
        given_q_actor(Categorical(4)), constraints, action_mask_key="env_mask"
    )
    product = product_allowed_table([c.dfa for c in constraints], constraints[0].alphabet)
    joint = list(itertools.product(*[range(c.num_states) for c in constraints]))
    masks = [m for m in itertools.product([False, True], repeat=4) if any(m)]
    rows = [(s, m) for s in joint for m in masks]
    states = torch.tensor([s for s, _ in rows])
    mask = torch.tensor([m for _, m in rows])
    q = torch.arange(4.0).flip(0).expand(len(rows), 4)  # prefers a, then b, ...
    action, chosen_from, stuck = enforcer.select(q, states, mask)
    for i, (s, m) in enumerate(rows):
        want, candidates, want_stuck = _oracle_row(
            constraints, "product", product, list(s), q[i].tolist(), m
        )
        assert (action[i].item(), chosen_from[i].tolist(), stuck[i].item()) == (
            want,
            candidates,
            want_stuck,
        ), (s, m)


def test_env_mask_errors():
    c = regex("no-aa", ".* a a")
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(4)), c, action_mask_key="env_mask")
    assert "env_mask" in enforcer.in_keys
    with pytest.raises(MissingKeyError, match="'env_mask' .*action_mask_key.*missing"):
        enforcer(td_for([c], torch.zeros(2, 4), [c.start]))
    with pytest.raises(ConstraintError, match=r"shape \(2, 3\); expected 2 rows of 4"):
        enforcer(td_for([c], torch.zeros(2, 4), [c.start], torch.ones(2, 3, dtype=torch.bool)))
    # an integer 0/1 mask is read as bool
    out = enforcer(
        td_for([c], torch.tensor([[1.0, 2.0, 3.0, 4.0]]), [c.start], torch.tensor([[1, 1, 0, 0]]))
    )
    assert out["action"].tolist() == [1]


def test_read_action_mask_and_count_no_allowed_for_callers_of_select():
    c = regex("no-a", ".* a")  # "a" always violates
    enforcer = ConstraintEnforcer(given_q_actor(Categorical(4)), c, action_mask_key="env_mask")
    td = td_for([c], torch.zeros(2, 2, 4), [c.start],
                torch.tensor([[[1, 0, 0, 0], [0, 0, 0, 0]], [[0, 1, 1, 0], [1, 0, 0, 1]]]))
    env_mask = enforcer.read_action_mask(td, 4)  # [2, 2, A] read as [4, A], all-False allows all
    assert env_mask.dtype == torch.bool
    assert env_mask.tolist() == [[True, False, False, False], [True] * 4,
                                 [False, True, True, False], [True, False, False, True]]
    with pytest.raises(ConstraintError, match="expected 3 rows of 4 actions"):
        enforcer.read_action_mask(td, 3)
    _, _, no_allowed = enforcer.select(torch.zeros(4, 4), torch.zeros(4, 1), env_mask)
    assert no_allowed.tolist() == [True, False, False, False]
    enforcer.count_no_allowed(no_allowed)
    enforcer.count_no_allowed(no_allowed)
    assert enforcer.num_no_allowed == 2
    without = ConstraintEnforcer(given_q_actor(Categorical(4)), c)
    with pytest.raises(ConstraintError, match="reads no env mask"):
        without.read_action_mask(td, 4)
