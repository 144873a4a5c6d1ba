"""ConstraintSet: its combined mask equals the stacked monitors' and the brute-force oracle's.

Random constraints over CartPole's ``l r``, random walks on a batched env with
random partial resets (through ``env.reset`` with ``_reset``, and through
``step_and_maybe_reset``, which strips the state from the reset input).
"""

from __future__ import annotations

import functools
import random

import pytest
import torch
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from tests.modules._oracle import BruteForceGame
from tests.transforms._helpers import lr_constraint, make_gym, run_with_random_resets
from tests.transforms.test_monitor_guarantees import joint_oracle
from torchrl_fl import ConstraintMonitor, ConstraintSet

FLAG = ("constraints", "mask_fallback")
TALLY = ("constraints", "mask_tally")
PIECES = ["l", "r", ".", "(l|r)", "l l", "r r", "l r", "r l"]


def random_constraints(rng: random.Random, reset: str):
    """Two to three constraints with distinct names, patterns and penalties."""
    n = rng.choice([2, 3])
    patterns = set()
    while len(patterns) < n:
        patterns.add(".* " + " ".join(rng.choice(PIECES) for _ in range(rng.randint(1, 3))))
    return [lr_constraint(p, name=f"c{i}", reset=reset, penalty=-float(rng.randint(1, 9)))
            for i, p in enumerate(sorted(patterns))]


def stacked(constraints, **kw):
    """The monitors stacked by hand, the tally declared on all but the last."""
    last = len(constraints) - 1
    return Compose(*(ConstraintMonitor(c, write_tally=i < last, **kw)
                     for i, c in enumerate(constraints)))


def make_batched(transform_factory):
    return TransformedEnv(SerialEnv(3, make_gym), transform_factory())


def check_rows(constraints, td, lookahead: bool):
    """Every row's combined mask and flag against the oracles."""
    states = torch.stack([td[c.state_key].reshape(-1) for c in constraints], -1)
    masks = td["action_mask"].reshape(states.shape[0], -1)
    flags = td[FLAG].reshape(-1)
    game = BruteForceGame(constraints) if not lookahead else None
    for i, row in enumerate(states.tolist()):
        if lookahead:  # the AND of each constraint's lookahead row, then the joint rule
            want, flag = joint_oracle(constraints, row)
        else:  # one step: the product's one-step mask is the AND of the constraints'
            want, flag = game.mask(tuple(row), lookahead=False)
        assert masks[i].tolist() == want, (i, row)
        assert flags[i].item() == flag, (i, row)


@pytest.mark.parametrize("seed", range(6))
def test_constraint_set_equals_stacked_monitors_and_the_oracle(seed):
    rng = random.Random(seed)
    reset = rng.choice(["partial", "none"])
    lookahead = rng.random() < 0.5
    constraints = random_constraints(rng, reset)
    env = make_batched(functools.partial(ConstraintSet, constraints, lookahead=lookahead))
    twin = make_batched(functools.partial(stacked, constraints, lookahead=lookahead))
    check_env_specs(env)
    env.set_seed(seed)
    twin.set_seed(seed)
    records = run_with_random_resets(env, 80, torch.Generator().manual_seed(seed),
                                     reset_prob=0.15, twin=twin)
    for rec in records:
        nxt, other = rec["next"], rec["twin"]
        for key in ("action_mask", FLAG, TALLY, *(c.state_key for c in constraints),
                    *(c.violation_key for c in constraints)):
            assert torch.equal(nxt[key], other[key]), key
        check_rows(constraints, nxt, lookahead)
    assert len(records) == 80


@pytest.mark.parametrize("seed", range(3))
def test_constraint_set_mask_across_step_and_maybe_reset(seed):
    # the reset input holds only "_reset": the rows that go on keep their masks
    rng = random.Random(100 + seed)
    constraints = random_constraints(rng, "full")
    env = make_batched(functools.partial(ConstraintSet, constraints))
    twin = make_batched(functools.partial(stacked, constraints))
    env.set_seed(seed)
    twin.set_seed(seed)
    torch.manual_seed(seed)
    td, twin_td = env.reset(), twin.reset()
    for _ in range(60):
        action = env.full_action_spec["action"].rand()
        out, td = env.step_and_maybe_reset(td.set("action", action))
        twin_out, twin_td = twin.step_and_maybe_reset(twin_td.set("action", action))
        assert torch.equal(out["next", "action_mask"], twin_out["next", "action_mask"])
        assert torch.equal(td["action_mask"], twin_td["action_mask"])
        check_rows(constraints, td, lookahead=True)
        check_rows(constraints, out["next"], lookahead=True)


def test_constraint_set_nested_first_in_a_compose_finds_its_parent():
    a, b = lr_constraint(".* l l", name="a"), lr_constraint(".* r r", name="b")
    env = TransformedEnv(make_gym(), Compose(ConstraintSet([a, b]), ConstraintMonitor(
        lr_constraint(".* l r l", name="c"))))
    check_env_specs(env)
    assert env.reset()["action_mask"].tolist() == [True, True]
