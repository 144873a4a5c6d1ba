"""ActionProjection: the nearest allowed point, bit-for-bit passes, zero violations, refusals.

The arithmetic is checked against a brute force written from the boundary rule
(numpy: the cells' corners in the action's dtype, a fine grid of points in each
allowed cell, and :meth:`ActionPartition.cell_of` for membership). The
transform is checked on the batched toy Box env with random partial resets,
on batched TorchRL envs, with a collector and on ``HalfCheetah-v5``: every step
is replayed in plain Python (the partition's numpy reading and ``dfa.step``),
and wherever an allowed cell exists no step violates.
"""

from __future__ import annotations

import functools
import itertools
import random

import numpy as np
import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Binary, Composite
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import check_env_specs
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss

from tests._guarantees import Oracle
from tests.modules._oracle import BruteForceGame
from tests.transforms.box_env import BoxEnv, make_box_env
from torchrl_fl import (
    ActionProjection,
    Constraint,
    ConstraintError,
    ConstraintMonitor,
    ConstraintSet,
)
from torchrl_fl.automata import ActionPartition, Propositions
from torchrl_fl.transforms import Labeler
from torchrl_fl.transforms.projection import cell_boxes, project_actions

DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


# ---------------------------------------------------------------- the oracle
def _first_at_or_above(t: float, np_dtype) -> float:
    """The smallest float of ``np_dtype`` that is >= ``t`` (the real numbers compared)."""
    value = np_dtype(t)
    if float(value) < t:
        value = np.nextafter(value, np_dtype(np.inf))
    return float(value)


def _last_below(t: float, np_dtype) -> float:
    """The largest float of ``np_dtype`` that is < ``t`` and not subnormal."""
    value = np_dtype(t)
    if float(value) >= t:
        value = np.nextafter(value, np_dtype(-np.inf))
    if abs(float(value)) < np.finfo(np_dtype).tiny:  # subnormal or zero
        value = np_dtype(0.0) if t > 0 else -np.finfo(np_dtype).tiny
    return float(value)


def _oracle_corners(partition, cell, low, high, np_dtype):
    """The cell's box of floats within [low, high], from the boundary rule alone."""
    lo, hi = np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)
    for i, d in enumerate(partition.dims):
        edges = (-np.inf, *partition.thresholds[d], np.inf)
        b = partition.cell_bins[cell, i]
        if edges[b] > -np.inf:
            lo[d] = max(lo[d], _first_at_or_above(edges[b], np_dtype))
        if edges[b + 1] < np.inf:
            hi[d] = min(hi[d], _last_below(edges[b + 1], np_dtype))
    return lo, hi


def _brute_nearest(partition, allowed_row, x, low, high, np_dtype, points=9):
    """The smallest squared distance from ``x`` to candidate points of the allowed cells.

    Candidates: a grid of ``points`` values per dimension between the corners
    (rounded to the dtype and kept inside), the corners included.
    """
    best = np.inf
    for cell in np.flatnonzero(allowed_row):
        lo, hi = _oracle_corners(partition, cell, low, high, np_dtype)
        axes = []
        for d in range(len(x)):
            grid = np.linspace(lo[d], hi[d], points).astype(np_dtype).astype(np.float64)
            axes.append(np.unique(np.clip(np.concatenate([grid, [lo[d], hi[d]]]), lo[d], hi[d])))
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(x))
        best = min(best, float(((grid - x) ** 2).sum(-1).min()))
    return best


def _distance_to_cell(partition, cell, x, low, high, np_dtype):
    lo, hi = _oracle_corners(partition, cell, low, high, np_dtype)
    return float(((np.clip(x, lo, hi) - x) ** 2).sum())


def _random_case(rng, dim, num, dtype):
    """A random grid partition of [low, high]^dim, masks and actions (some on the edges)."""
    low = rng.uniform(-2, -0.5, dim)
    high = rng.uniform(0.5, 2, dim)
    read = [d for d in range(dim) if rng.random() < 0.8] or [int(rng.integers(dim))]
    thresholds = {}
    for d in read:
        k = int(rng.integers(1, 4))
        cuts = np.sort(rng.uniform(low[d] + 0.05, high[d] - 0.05, k))
        if rng.random() < 0.3:
            cuts = np.round(cuts, 1)  # values a float32 holds inexactly, or exactly 0
        cuts = np.unique(cuts)
        cuts = cuts[(cuts > low[d]) & (cuts < high[d])]
        if len(cuts):
            thresholds[d] = [float(c) for c in cuts]
    if not thresholds:
        thresholds = {read[0]: [float((low[read[0]] + high[read[0]]) / 2)]}
    partition = ActionPartition.grid(thresholds, lambda b: "c" + "_".join(map(str, b)))
    np_dtype = DTYPES[dtype]
    low = low.astype(np_dtype).astype(np.float64)
    high = high.astype(np_dtype).astype(np.float64)
    x = rng.uniform(low - 0.5, high + 0.5, (num, dim))
    # some coordinates exactly on a threshold, or one float below it
    for row in range(num):
        if rng.random() < 0.4:
            d = int(rng.choice(list(thresholds)))
            t = float(rng.choice(thresholds[d]))
            x[row, d] = _first_at_or_above(t, np_dtype) if rng.random() < 0.5 else _last_below(
                t, np_dtype)
    x = x.astype(np_dtype)
    allowed = rng.random((num, partition.num_cells)) < 0.35
    empty = ~allowed.any(-1)
    allowed[empty, rng.integers(partition.num_cells, size=int(empty.sum()))] = True
    return partition, low, high, x, allowed


def _project(partition, low, high, x, allowed, dtype):
    lower, upper = cell_boxes(partition, torch.tensor(low, dtype=dtype),
                              torch.tensor(high, dtype=dtype))
    out, moved = project_actions(torch.from_numpy(x), torch.from_numpy(allowed), lower, upper)
    return out, moved


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_projection_is_the_nearest_allowed_point(dim, dtype):
    rng = np.random.default_rng(dim * 10 + (dtype == torch.float64))
    np_dtype = DTYPES[dtype]
    for _ in range(12):
        partition, low, high, x, allowed = _random_case(rng, dim, 24, dtype)
        out, moved = _project(partition, low, high, x, allowed, dtype)
        assert out.dtype == dtype and out.shape == x.shape
        got = out.numpy().astype(np.float64)
        cells = partition.cell_of(got)
        assert allowed[np.arange(len(x)), cells].all()  # in an allowed cell
        assert ((got >= low) & (got <= high)).all()  # in the spec's box
        x64 = x.astype(np.float64)
        for row in range(len(x)):
            mine = float(((got[row] - x64[row]) ** 2).sum())
            brute = _brute_nearest(partition, allowed[row], x64[row], low, high, np_dtype)
            assert mine <= brute * (1 + 1e-12) + 1e-300, (row, got[row], x64[row])
            exact = [_distance_to_cell(partition, c, x64[row], low, high, np_dtype)
                     for c in range(partition.num_cells)]
            best = min(d for c, d in enumerate(exact) if allowed[row, c])
            assert mine == pytest.approx(best, rel=1e-9, abs=1e-300)
            ties = [c for c, d in enumerate(exact) if allowed[row, c] and d == best]
            if len(ties) > 1 and best > 0:  # (a zero distance may be an underflow)
                assert cells[row] == ties[0]  # ties go to the lowest cell index
            inside = (allowed[row, partition.cell_of(x64[row])]
                      and ((x64[row] >= low) & (x64[row] <= high)).all())
            assert bool(moved[row]) == (not inside)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_allowed_actions_pass_bit_for_bit(dtype):
    rng = np.random.default_rng(7)
    int_type = torch.int32 if dtype == torch.float32 else torch.int64
    for _ in range(20):
        partition, low, high, x, allowed = _random_case(rng, 3, 64, dtype)
        x = np.clip(x, low, high).astype(DTYPES[dtype])
        x[::5, partition.dims[0]] = -0.0 if rng.random() < 0.5 else 0.0
        cells = partition.cell_of(x.astype(np.float64))
        allowed[np.arange(len(x))[::2], cells[::2]] = True  # every other row: allowed
        out, moved = _project(partition, low, high, x, allowed, dtype)
        inside = allowed[np.arange(len(x)), cells]
        assert not moved[torch.from_numpy(inside)].any()
        keep = torch.from_numpy(inside)
        assert torch.equal(out[keep].view(int_type), torch.from_numpy(x)[keep].view(int_type))
        assert moved[~keep].all()


def test_ties_go_to_the_lowest_cell():
    quadrants = ActionPartition.grid({0: [0.0], 1: [0.0]}, ["nn", "np", "pn", "pp"])
    lower, upper = cell_boxes(quadrants, torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0]))
    allowed = torch.tensor([[False, True, True, False]] * 2)
    # from (-.25, -.25) both allowed quadrants are .25 away; from (.25, .25) both are .25 + a float
    x = torch.tensor([[-0.25, -0.25], [0.25, 0.25]])
    out, moved = project_actions(x, allowed, lower, upper)
    below_zero = -torch.finfo(torch.float32).tiny  # the largest normal float below 0
    assert out.tolist() == [[-0.25, 0.0], [below_zero, 0.25]]
    assert quadrants.cell_of(out.numpy()).tolist() == [1, 1] and moved.all()


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_other_dtypes_land_in_an_allowed_cell(dtype):
    bins = ActionPartition.bins(0, [-0.3, 0.1, 0.7], ["a", "b", "c", "d"])
    lower, upper = cell_boxes(bins, torch.tensor([-1.0, -1.0], dtype=dtype),
                              torch.tensor([1.0, 1.0], dtype=dtype))
    gen = torch.Generator().manual_seed(0)
    x = (torch.rand(500, 2, generator=gen) * 2.4 - 1.2).to(dtype)
    allowed = torch.rand(500, 4, generator=gen) < 0.4
    allowed[:, 3] |= ~allowed.any(-1)
    out, moved = project_actions(x, allowed, lower, upper)
    assert out.dtype == dtype
    cells = bins.cell_of(out.double().numpy())
    assert allowed[torch.arange(500), torch.from_numpy(cells)].all()
    assert (out.abs() <= 1).all()
    stay = ~moved
    assert torch.equal(out[stay].double(), x[stay].double())


def test_cell_boxes_edges_are_the_boundary_rule():
    # 0.7 is above its nearest float32: the first float32 >= 0.7 is the next one up
    bins = ActionPartition.bins(1, [0.7], ["lo", "hi"])
    lower, upper = cell_boxes(bins, torch.full((3,), -1.0), torch.full((3,), 1.0))
    t = np.float32(0.7)
    first = float(t) if float(t) >= 0.7 else float(np.nextafter(t, np.float32(1)))
    assert lower[1, 1].item() == first and lower[1, 1].item() >= 0.7
    assert upper[0, 1].item() < 0.7
    assert upper[0, 1].item() == float(np.nextafter(np.float32(first), np.float32(-1)))
    assert lower[:, [0, 2]].eq(-1).all() and upper[:, [0, 2]].eq(1).all()  # unread: the box
    assert bins.cell_of(np.array([[0.0, upper[0, 1].item(), 0.0],
                                  [0.0, lower[1, 1].item(), 0.0]])).tolist() == [0, 1]


def test_per_row_bounds():
    sign = ActionPartition.sign(0)
    low = torch.tensor([[-1.0], [-0.5]])
    high = torch.tensor([[1.0], [0.25]])
    lower, upper = cell_boxes(sign, low, high)
    assert lower.shape == (2, 2, 1)
    x = torch.tensor([[-3.0], [3.0]])
    out, moved = project_actions(x, torch.tensor([[True, False], [True, True]]), lower, upper)
    assert out.squeeze(-1).tolist() == [-1.0, 0.25] and moved.all()


def test_every_combination_of_allowed_cells_in_two_dims():
    quadrants = ActionPartition.grid({0: [0.0], 1: [0.5]}, ["a", "b", "c", "d"])
    lower, upper = cell_boxes(quadrants, torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0]))
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(200, 2, generator=gen) * 2.2 - 1.1
    for combo in itertools.product([False, True], repeat=4):
        if not any(combo):
            continue
        allowed = torch.tensor([combo] * 200)
        out, _ = project_actions(x, allowed, lower, upper)
        cells = torch.from_numpy(quadrants.cell_of(out.numpy()))
        assert allowed.gather(1, cells.view(-1, 1)).all(), combo


# ------------------------------------------------------------ the transform
EXECUTED, PROJECTED = ("constraints", "executed_action"), ("constraints", "projected")
NO_ALLOWED = ("constraints", "projection_no_allowed")


def plain_cell(values, thresholds) -> int:
    """The cell of one action from the boundary rule, read plainly (equal: the upper bin)."""
    cell = 0
    for d in sorted(thresholds):
        cell = cell * (len(thresholds[d]) + 1) + sum(1 for t in thresholds[d] if values[d] >= t)
    return cell


def signs(dims, action_dim=None) -> ActionPartition:
    """The sign of each of ``dims``: cell symbols ``s`` + one ``p``/``n`` per dim."""
    return ActionPartition.grid({d: [0.0] for d in dims},
                                lambda b: "s" + "".join("p" if i else "n" for i in b),
                                action_dim=action_dim)


def dithering(partition: ActionPartition, dim: int, times: int = 2, **kw) -> Constraint:
    """The sign of ``dim`` alternating ``times`` times (as the follow-up paper's HalfCheetah)."""
    column = partition.dims.index(dim)
    pos = [s for s, b in zip(partition.action_symbols, partition.cell_bins, strict=True)
           if b[column] == 1]
    neg = [s for s in partition.action_symbols if s not in pos]
    p, n = "(" + " | ".join(pos) + ")", "(" + " | ".join(neg) + ")"
    pattern = f".* (({p} {n}){{{times}}} | ({n} {p}){{{times}}})"
    return Constraint.from_regex(f"dither-{dim}", pattern, partition, **kw)


def tanh_actor(obs_dim: int, action_dim: int, spec, seed: int = 0) -> ProbabilisticActor:
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim, 2 * action_dim), NormalParamExtractor())
    module = TensorDictModule(net, ["observation"], ["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], spec=spec,
                              distribution_class=TanhNormal, return_log_prob=True,
                              distribution_kwargs={"low": -1.0, "high": 1.0})


def _policies(env, rng: torch.Generator, actor=None):
    """Random uniform (the spec's), Gaussian (out of the box too) and TanhNormal policies."""
    def uniform(td):
        return env.rand_action(td)

    def gaussian(td):
        shape = env.action_spec.shape
        return td.set("action", torch.randn(shape, generator=rng) * 0.9)

    out = [uniform, gaussian]
    if actor is not None:
        out.append(actor)
    return out


def run_and_replay(env, constraints, policy, steps, *, labels=None, propositions=None):
    """Step ``env`` with ``policy`` and replay every step in plain Python.

    Returns the number of violations and of projected steps; asserts on the way
    that the monitors' states are the replay's, that the executed action is the
    policy's where that one was allowed (bit for bit) and that the flag says when
    it was moved.
    """
    partition = constraints[0].alphabet
    thresholds = partition.thresholds
    oracle = Oracle(constraints, partition.action_symbols, propositions)
    batch = env.batch_size.numel()
    states = [tuple(c.dfa.start for c in constraints)] * batch
    td = env.reset()
    violations = projected = 0
    for _ in range(steps):
        td = policy(td)
        action = td["action"].clone()
        label_rows = None
        if labels is not None:
            label_rows = torch.cat([td["labels", name] for name in labels], -1).reshape(batch, -1)
        td, root = env.step_and_maybe_reset(td)
        nxt = td["next"]
        executed = nxt[EXECUTED].reshape(batch, -1)
        moved = nxt[PROJECTED].reshape(batch)
        policy_action = action.reshape(batch, -1)
        for row in range(batch):
            cell = plain_cell(executed[row].tolist(), thresholds)
            row_labels = () if label_rows is None else tuple(label_rows[row].tolist())
            states[row], flags = oracle.step(states[row], cell, row_labels)
            violations += sum(flags)
            for i, c in enumerate(constraints):
                assert nxt[c.state_key].reshape(batch)[row].item() == states[row][i]
                assert nxt[c.violation_key].reshape(batch)[row].item() == bool(flags[i])
            same = torch.equal(executed[row], policy_action[row])
            assert bool(moved[row]) == (not same)
            projected += int(moved[row])
        done = nxt["done"].reshape(batch)
        for row in range(batch):
            if done[row]:
                states[row] = tuple(c.dfa.start for c in constraints)
        td = root
    return violations, projected


def box_stack(constraints, *, batch=(6,), action_dim=3, labeler=None, as_set=False, seed=0,
              **projection):
    base = BoxEnv(action_dim=action_dim, batch_size=batch, done_prob=0.15, seed=seed)
    # separate monitors write no mask: the projection computes its own
    monitors = ([ConstraintSet(constraints)] if as_set
                else [ConstraintMonitor(c, mask_key=None) for c in constraints])
    transforms = ([labeler] if labeler is not None else []) + monitors
    return TransformedEnv(base, Compose(*transforms, ActionProjection(constraints, **projection)))


@pytest.mark.parametrize("as_set", [False, True])
def test_zero_violations_on_several_joints_at_once(as_set):
    partition = signs([0, 1, 2])
    constraints = [dithering(partition, d, reset=mode)
                   for d, mode in zip([0, 1, 2], ["partial", "none", "full"], strict=True)]
    env = box_stack(constraints, as_set=as_set)
    check_env_specs(env)
    gen = torch.Generator().manual_seed(1)
    actor = tanh_actor(3, 3, env.action_spec)
    total = 0
    for policy in _policies(env, gen, actor):
        violations, projected = run_and_replay(env, constraints, policy, 60)
        assert violations == 0
        total += projected
    assert total > 20  # the policies were corrected, often


def test_the_same_policies_violate_without_the_projection():
    partition = signs([0, 1, 2])
    constraints = [dithering(partition, d) for d in (0, 1, 2)]
    env = TransformedEnv(BoxEnv(action_dim=3, batch_size=(6,), done_prob=0.15),
                         Compose(*[ConstraintMonitor(c, mask_key=None) for c in constraints]))
    td = env.rollout(80, break_when_any_done=False)
    assert sum(int(td["next", c.violation_key].sum()) for c in constraints) > 10


def _disagreeing():
    """Per-constraint lookahead allows ``a``, after which every action violates one of them."""
    bins = ActionPartition.bins(1, [-0.3, 0.3], ["a", "b", "c"])
    return [Constraint.from_regex("no-a-then-ab", ".* a (a | b)", bins),
            Constraint.from_regex("no-a-then-c", ".* a c", bins)]


def test_the_product_game_where_per_constraint_masks_disagree():
    constraints = _disagreeing()
    gen = torch.Generator().manual_seed(2)
    env = box_stack(constraints, action_dim=2)
    for policy in _policies(env, gen):
        violations, _ = run_and_replay(env, constraints, policy, 60)
        assert violations == 0
    # per constraint, "a" looks safe to each and is then a joint dead end
    env = box_stack(constraints, action_dim=2, lookahead="per-constraint")
    violations, _ = run_and_replay(env, constraints, _policies(env, gen)[0], 60)
    assert violations > 0


def test_state_conditioned_constraints_read_the_labels():
    props = Propositions(["x"])
    partition = signs([0, 1])
    guarded = Constraint.from_regex("no-n-on-x", ".* (snn<x> | snp<x>)", partition,
                                    propositions=props)
    constraints = [guarded, dithering(partition, 1)]
    labeler = Labeler(props, lambda obs: obs[..., :1] > 0.2)  # the last action's first value
    env = box_stack(constraints, action_dim=2, labeler=labeler)
    check_env_specs(env)
    gen = torch.Generator().manual_seed(3)
    moved = []
    for policy in _policies(env, gen, tanh_actor(2, 2, env.action_spec)):
        violations, projected = run_and_replay(env, constraints, policy, 60, labels=["x"],
                                               propositions=props)
        assert violations == 0
        moved.append(projected)
    assert moved[0] > 0 and moved[1] > 0  # the random policies were corrected
    # without the labels' mask the guard is violated
    env = TransformedEnv(BoxEnv(action_dim=2, batch_size=(6,)),
                         Compose(Labeler(props, lambda obs: obs[..., :1] > 0.2),
                                 ConstraintMonitor(guarded)))
    assert int(env.rollout(60, break_when_any_done=False)["next", guarded.violation_key].sum()) > 0


def test_the_monitors_mask_at_mask_key():
    partition = signs([0, 1])
    constraints = [dithering(partition, 0), dithering(partition, 1)]
    env = box_stack(constraints, action_dim=2, as_set=True, mask_key="action_mask")
    assert NO_ALLOWED not in env.observation_spec.keys(True, True)
    gen = torch.Generator().manual_seed(4)
    for policy in _policies(env, gen):
        violations, projected = run_and_replay(env, constraints, policy, 50)
        assert violations == 0 and projected > 0


def test_the_rollout_keeps_the_policys_action_and_its_log_prob():
    partition = signs([0, 1, 2])
    constraints = [dithering(partition, 0, times=1)]  # no sign change at all on joint 0
    # in float64, so that TanhNormal's inverse of tanh (the loss's log-prob of a stored
    # sample near +-1) is exact to the tolerance below
    base = BoxEnv(action_dim=3, batch_size=(6,), done_prob=0.15, dtype=torch.float64)
    env = TransformedEnv(base, Compose(ConstraintMonitor(constraints[0]),
                                       ActionProjection(constraints)))
    actor = tanh_actor(3, 3, env.action_spec, seed=5).double()
    collector = Collector(env, actor, frames_per_batch=120, total_frames=240)
    moved = 0
    for batch in collector:
        assert not batch["next", constraints[0].violation_key].any()
        with torch.no_grad():
            dist = actor.get_dist(batch)
            log_prob = dist.log_prob(batch["action"])
        # the loss's log-prob of the stored action is the one recorded at collection
        torch.testing.assert_close(log_prob, batch["action_log_prob"], rtol=1e-9, atol=1e-9)
        executed = batch.get(("next", *EXECUTED))
        flag = batch.get(("next", *PROJECTED)).squeeze(-1)
        assert (batch["action"] != executed).any(-1).eq(flag).all()
        assert torch.equal(batch["action"][~flag], executed[~flag])
        moved += int(flag.sum())
        # the stored action is the policy's sample: it is in the open box (-1, 1) of
        # TanhNormal, not moved onto a cell's face (0.0 or the float just below it)
        assert (batch["action"][flag][:, 0] != executed[flag][:, 0]).all()
        # PPO's clipped objective on the batch: with the collecting parameters every
        # ratio is 1, so the objective is minus the mean advantage...
        value = TensorDictModule(torch.nn.Linear(3, 1).double(), ["observation"],
                                 ["state_value"])
        loss = ClipPPOLoss(actor, value)
        advantage = torch.randn(batch.shape + (1,), generator=torch.Generator().manual_seed(0),
                                dtype=torch.float64)
        batch = batch.clone().set("advantage", advantage).set("value_target", advantage)
        objective = loss(batch)["loss_objective"]
        torch.testing.assert_close(objective, -advantage.mean(), rtol=1e-9, atol=1e-9)
        # ... and not if the executed action were stored in its place
        executed_batch = batch.clone().set("action", executed)
        ratio_off = loss(executed_batch)["loss_objective"]
        assert not torch.allclose(ratio_off, -advantage.mean(), rtol=1e-3, atol=1e-4)
    assert moved > 20
    collector.shutdown()


def test_random_frames_of_a_collector_are_projected():
    partition = signs([0, 1, 2])
    constraints = [dithering(partition, 0, times=1)]
    env = box_stack(constraints)
    actor = tanh_actor(3, 3, env.action_spec, seed=6)
    collector = Collector(env, actor, frames_per_batch=60, total_frames=120,
                                  init_random_frames=120)
    flags = 0
    for batch in collector:
        assert not batch["next", constraints[0].violation_key].any()
        flags += int(batch.get(("next", *PROJECTED)).sum())
    assert flags > 10
    collector.shutdown()


def _monitored_box(constraint, *, shielded=False):
    transforms = [ConstraintMonitor(constraint)]
    if shielded:
        transforms.append(ActionProjection(constraint))
    return TransformedEnv(make_box_env(action_dim=2, done_prob=0.2, seed=11),
                          Compose(*transforms))


@pytest.mark.parametrize("kind", ["serial", "parallel", "serial-inside"])
def test_around_a_batched_env_of_monitored_envs(kind):
    partition = signs([0, 1])
    c = dithering(partition, 1)
    make = functools.partial(_monitored_box, c, shielded=kind.endswith("inside"))
    batched = ParallelEnv(2, make) if kind == "parallel" else SerialEnv(3, make)
    env = batched if kind.endswith("inside") else TransformedEnv(batched, ActionProjection(c))
    try:
        gen = torch.Generator().manual_seed(7)
        steps = 40 if kind != "parallel" else 25
        for policy in _policies(env, gen):
            violations, projected = run_and_replay(env, [c], policy, steps)
            assert violations == 0 and projected > 0
    finally:
        env.close()


def test_refuses_to_run_outside_an_env():
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    c = dithering(signs([0]), 0)
    buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=ActionProjection(c))
    with pytest.raises(ConstraintError, match="has no parent env; use it inside a TransformedEnv"):
        buffer.extend(TensorDict({"action": torch.zeros(4, 2)}, [4]))


def test_halfcheetah_zero_violations_with_random_actions():
    partition = signs([0], action_dim=6)
    c = dithering(partition, 0, times=3)  # the follow-up paper's (23){3}|(32){3} on joint 0
    monitored = TransformedEnv(GymEnv("HalfCheetah-v5"), ConstraintMonitor(c))
    torch.manual_seed(0)
    unshielded = monitored.rollout(300, break_when_any_done=False)
    assert int(unshielded["next", c.violation_key].sum()) > 0
    monitored.close()
    env = TransformedEnv(GymEnv("HalfCheetah-v5"),
                         Compose(DoubleToFloat(), ConstraintMonitor(c), ActionProjection(c)))
    gen = torch.Generator().manual_seed(8)
    total = 0
    for policy in _policies(env, gen, tanh_actor(17, 6, env.action_spec)):
        violations, projected = run_and_replay(env, [c], policy, 150)
        assert violations == 0
        total += projected
    assert total > 0
    env.close()


def test_reset_writes_zeros_and_keeps_the_rows_that_do_not_reset():
    partition = signs([0])
    c = dithering(partition, 0, times=1)
    env = box_stack([c], batch=(4,), action_dim=2)
    td = env.reset()
    assert td[EXECUTED].eq(0).all() and not td[PROJECTED].any() and not td[NO_ALLOWED].any()
    td = env.step_mdp(env.step(td.set("action", torch.full((4, 2), -0.5))))
    td = env.step_mdp(env.step(td.set("action", torch.full((4, 2), 0.5))))
    assert td[PROJECTED].all() and td[EXECUTED][:, 0].lt(0).all()
    td.set("_reset", torch.tensor([[True], [False], [True], [False]]))
    td = env.reset(td)
    assert td[EXECUTED][[0, 2]].eq(0).all() and not td[PROJECTED][[0, 2]].any()
    assert td[EXECUTED][[1, 3], 0].lt(0).all() and td[PROJECTED][[1, 3]].all()


def test_no_allowed_cell_uses_the_joint_rule_and_says_so():
    bins = ActionPartition.bins(0, [0.0], ["n", "p"])
    # from the start every action violates: the rule's candidates (here all) are the mask
    doomed = Constraint.from_regex("doomed", "(n | p) .*", bins)
    env = box_stack([doomed], batch=(3,), action_dim=1)
    td = env.step(env.reset().set("action", torch.tensor([[-0.5], [0.5], [0.0]])))
    assert td.get(("next", *NO_ALLOWED)).all()
    assert torch.equal(td.get(("next", *EXECUTED)), td["action"])  # every cell is a candidate
    assert not td.get(("next", *PROJECTED)).any()


# ---------------------------------------------------------------- refusals
def test_refuses_a_discrete_action_spec():
    partition = signs([0])
    c = dithering(partition, 0)
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
                         ActionProjection(c))
    with pytest.raises(ConstraintError, match=r"Categorical.*expected a float Box"):
        env.observation_spec  # noqa: B018


def test_refuses_a_partition_without_geometry_and_discrete_alphabets():
    def ring(action):
        return (action.square().sum(-1) >= 1.0).long()

    fn = ActionPartition.from_function(ring, ["in", "out"])
    with pytest.raises(ConstraintError, match="no geometry"):
        ActionProjection(Constraint.from_regex("ring", ".* out out", fn))
    with pytest.raises(ConstraintError, match="discrete alphabet.*expected constraints over an"):
        ActionProjection(Constraint.from_regex("ll", ".* l l", ["l", "r"]))
    with pytest.raises(ConstraintError, match="non-empty sequence"):
        ActionProjection([])


def test_refuses_constraints_over_different_partitions():
    a = dithering(signs([0]), 0)
    b = Constraint.from_regex("other", ".* lo lo", ActionPartition.bins(0, [0.5], ["lo", "hi"]))
    with pytest.raises(ConstraintError, match="different partitions"):
        ActionProjection([a, b])


def test_refuses_thresholds_outside_the_bounds():
    c = Constraint.from_regex("hi", ".* hi hi", ActionPartition.bins(0, [1.5], ["lo", "hi"]))
    env = TransformedEnv(BoxEnv(action_dim=2), ActionProjection(c))
    with pytest.raises(ConstraintError, match=r"threshold 1.5 of dimension 0 is not strictly"):
        env.observation_spec  # noqa: B018


def test_refuses_a_missing_monitor_or_mask():
    c = dithering(signs([0]), 0)
    env = TransformedEnv(BoxEnv(action_dim=2), ActionProjection(c))
    with pytest.raises(ConstraintError, match="expected a ConstraintMonitor"):
        env.observation_spec  # noqa: B018
    env = TransformedEnv(BoxEnv(action_dim=2),
                         Compose(ConstraintMonitor(c, mask_key=None),
                                 ActionProjection(c, mask_key="action_mask")))
    with pytest.raises(ConstraintError, match="mask_key='action_mask' holds nothing"):
        env.observation_spec  # noqa: B018


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_refuses_non_finite_actions(bad):
    c = dithering(signs([0]), 0)
    env = box_stack([c], batch=(3,), action_dim=2)
    action = torch.zeros(3, 2)
    action[2, 1] = bad
    message = rf"action \[0.0, {bad}\] in env \(2,\) is not finite"
    with pytest.raises(ConstraintError, match=message):
        env.step(env.reset().set("action", action))


def test_a_dtype_cast_stack():
    partition = signs([0, 1])
    c = dithering(partition, 0)
    base = BoxEnv(action_dim=2, batch_size=(4,), dtype=torch.float64)
    env = TransformedEnv(base, Compose(ConstraintMonitor(c), ActionProjection(c)))
    gen = torch.Generator().manual_seed(9)
    violations, projected = run_and_replay(env, [c], _policies(env, gen)[1], 40)
    assert violations == 0 and projected > 0
    assert env.reset()[EXECUTED].dtype == torch.float64


def test_the_executed_action_is_declared_and_check_env_specs_passes():
    c = dithering(signs([0, 2]), 2)
    env = box_stack([c])
    spec = env.observation_spec
    assert spec[EXECUTED].shape == (6, 3) and spec[PROJECTED].dtype == torch.bool
    check_env_specs(env)


PATTERNS = [".* {x}{{{n}}}", ".* ({x} {y}){{2}}", ".* {x} {y}", ".* {x} ({y} | {z}) {x}",
            "({x} | {y})* {z} {z}", ".* ({x}{{3}} | {y}{{3}})", ".* {x} .{{{n}}} {y}"]


def _random_constraints(rng, partition, count):
    symbols = list(partition.symbols)
    out = []
    for i in range(count):
        x, y, z = (rng.choice(symbols) for _ in range(3))
        pattern = rng.choice(PATTERNS).format(x=x, y=y, z=z, n=rng.randint(1, 3))
        out.append(Constraint.from_regex(f"c{i}", pattern, partition,
                                         reset=rng.choice(["full", "partial", "none"])))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_randomized_zero_violations_whenever_a_cell_is_allowed(seed):
    rng = random.Random(seed)
    action_dim = rng.randint(1, 3)
    dims = sorted(rng.sample(range(action_dim), rng.randint(1, action_dim)))
    thresholds = {d: sorted(rng.sample([-0.7, -0.3, 0.0, 0.1, 0.45], rng.randint(1, 2)))
                  for d in dims}
    cells = int(np.prod([len(t) + 1 for t in thresholds.values()]))
    names = ["a", "b", "c"] + [rng.choice("abcd") for _ in range(max(0, cells - 3))]
    rng.shuffle(names)
    partition = ActionPartition.grid(thresholds, names[:cells])
    constraints = _random_constraints(rng, partition, rng.randint(1, 3))
    game = BruteForceGame(constraints)
    oracle = Oracle(constraints, partition.action_symbols)
    env = box_stack(constraints, batch=(4,), action_dim=action_dim, seed=seed,
                    as_set=rng.random() < 0.5)
    gen = torch.Generator().manual_seed(seed)
    guarded = 0
    for policy in _policies(env, gen, tanh_actor(action_dim, action_dim, env.action_spec)):
        states = [tuple(c.dfa.start for c in constraints)] * 4
        td = env.reset()
        for _ in range(40):
            td, root = env.step_and_maybe_reset(policy(td))
            nxt = td["next"]
            for row in range(4):
                allowed = game.allowed(states[row], {})
                cell = plain_cell(nxt[EXECUTED][row].tolist(), thresholds)
                assert bool(nxt[NO_ALLOWED][row]) == (not any(allowed))
                states[row], flags = oracle.step(states[row], cell, ())
                if any(allowed):
                    guarded += 1
                    assert allowed[cell] and not any(flags), (seed, row, cell, allowed)
                if nxt["done"][row]:
                    states[row] = tuple(c.dfa.start for c in constraints)
            td = root
    assert guarded > 0


class _EnvCellMask(Transform):
    """An env's own mask over the cells at ``"env_mask"``: random, seeded, a row never empty."""

    def __init__(self, num_cells: int, seed: int = 0) -> None:
        super().__init__(in_keys=[], out_keys=["env_mask"])
        self.num_cells = num_cells
        self.generator = torch.Generator().manual_seed(seed)

    def _call(self, next_tensordict):
        shape = (*next_tensordict.batch_size, self.num_cells)
        mask = torch.rand(shape, generator=self.generator) < 0.6
        mask[..., 0] |= ~mask.any(-1)
        return next_tensordict.set("env_mask", mask)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        shape = (*observation_spec.shape, self.num_cells)
        observation_spec["env_mask"] = Binary(n=self.num_cells, shape=shape, dtype=torch.bool)
        return observation_spec


@pytest.mark.parametrize("where", ["projection", "monitors"])
def test_an_envs_own_mask_over_the_cells(where):
    partition = signs([0, 1])
    c = dithering(partition, 0)
    game = BruteForceGame([c])
    if where == "projection":
        transforms = [ConstraintMonitor(c, mask_key=None),
                      ActionProjection(c, action_mask_key="env_mask")]
    else:
        mask_key = ("constraints", "action_mask")
        transforms = [ConstraintSet([c], env_mask_key="env_mask", mask_key=mask_key),
                      ActionProjection(c, mask_key=mask_key)]
    env = TransformedEnv(BoxEnv(action_dim=2, batch_size=(5,), done_prob=0.1),
                         Compose(_EnvCellMask(partition.num_cells), *transforms))
    gen = torch.Generator().manual_seed(12)
    oracle = Oracle([c], partition.action_symbols)
    checked = 0
    for policy in _policies(env, gen):
        states = [(c.dfa.start,)] * 5
        td = env.reset()
        for _ in range(40):
            env_mask = td["env_mask"].clone()
            td, root = env.step_and_maybe_reset(policy(td))
            nxt = td["next"]
            for row in range(5):
                both = [a and e for a, e in zip(game.allowed(states[row], {}),
                                                env_mask[row].tolist(), strict=True)]
                cell = plain_cell(nxt[EXECUTED][row].tolist(), partition.thresholds)
                states[row], flags = oracle.step(states[row], cell, ())
                if any(both):
                    checked += 1
                    assert both[cell] and not any(flags)
                if nxt["done"][row]:
                    states[row] = (c.dfa.start,)
            td = root
    assert checked > 100


def _shielded_box_env(seed: int):
    partition = signs([0, 1])
    return box_stack([dithering(partition, 0)], batch=(3,), action_dim=2, seed=seed)


def test_in_the_workers_of_a_multisync_collector():
    from torchrl.collectors import MultiSyncCollector

    c = dithering(signs([0, 1]), 0)
    makers = [functools.partial(_shielded_box_env, seed) for seed in (0, 1)]
    actor = tanh_actor(2, 2, _shielded_box_env(0).action_spec, seed=13)
    collector = MultiSyncCollector(makers, actor, frames_per_batch=60, total_frames=180)
    moved = 0
    try:
        for batch in collector:
            assert not batch.get(("next", *c.violation_key)).any()
            moved += int(batch.get(("next", *PROJECTED)).sum())
            flag = batch.get(("next", *PROJECTED)).squeeze(-1)
            assert torch.equal(batch["action"][~flag], batch.get(("next", *EXECUTED))[~flag])
    finally:
        collector.shutdown()
    assert moved > 0


def test_around_a_gymnasium_vector_env():
    partition = signs([0], action_dim=1)
    c = dithering(partition, 0, times=1)
    base = GymEnv("Pendulum-v1", num_envs=3)  # truncates at 200 steps: the rows auto-reset
    env = TransformedEnv(base, Compose(DoubleToFloat(), ConstraintMonitor(c),
                                       ActionProjection(c)))
    try:
        gen = torch.Generator().manual_seed(14)
        violations, projected = run_and_replay(env, [c], _policies(env, gen)[0], 205)
        assert violations == 0 and projected > 0
    finally:
        env.close()


class _NestedActionEnv(BoxEnv):
    """BoxEnv whose action is at ``("agent", "action")``."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        spec = self.action_spec
        self.full_action_spec = Composite(
            agent=Composite(action=spec, shape=self.batch_size), shape=self.batch_size)

    def _step(self, tensordict):
        return super()._step(tensordict.set("action", tensordict.get(("agent", "action"))))


def test_a_nested_action_key_keeps_the_rollouts_own_action():
    c = dithering(signs([0]), 0, times=1)
    key = ("agent", "action")
    env = TransformedEnv(_NestedActionEnv(action_dim=2, batch_size=(3,)),
                         Compose(ConstraintMonitor(c, action_key=key),
                                 ActionProjection(c, action_key=key)))
    td = env.reset()
    td = env.step_mdp(env.step(td.set(key, torch.full((3, 2), -0.5))))
    td = env.step(td.set(key, torch.full((3, 2), 0.5)))
    assert td[key].eq(0.5).all()  # the rollout keeps the policy's action
    assert td["next", "observation"][:, 0].lt(0).all()  # the env executed the projected one
    assert td["next", "constraints", "projected"].all()
    assert not td["next", c.violation_key].any()


@pytest.mark.parametrize("flush", [False, True])
def test_exact_whether_the_cpu_flushes_denormals_or_not(flush):
    # the largest float below 0 is subnormal: flushed, it would read as -0.0, in the upper cell
    c = Constraint.from_regex("no-pp", ".* p p", ActionPartition.sign(0))
    env = box_stack([c], batch=(4,), action_dim=2)
    gen = torch.Generator().manual_seed(15)
    previous = torch.set_flush_denormal(flush)
    try:
        for policy in _policies(env, gen):
            violations, projected = run_and_replay(env, [c], policy, 40)
            assert violations == 0 and projected > 0
    finally:
        torch.set_flush_denormal(False)
    del previous


def test_a_row_with_no_allowed_box_is_left_as_it_is():
    sign = ActionPartition.sign(0)
    lower, upper = cell_boxes(sign, torch.tensor([-1.0]), torch.tensor([1.0]))
    x = torch.tensor([[0.5], [3.0]])
    out, moved = project_actions(x, torch.zeros(2, 2, dtype=torch.bool), lower, upper)
    assert torch.equal(out, x) and not moved.any()
