"""Constraints over Box actions: the monitor, ConstraintSet and ActionHistory on partitions.

Oracles: each action's cell is read here in plain Python from the boundary rule
(per read dimension, the number of thresholds at or below the value, the cells
row-major over the dimensions in increasing order), with the thresholds and
the cells' symbols the test chose, never through the partition's own reading;
the DFAs are replayed with ``dfa.step``; the masks are checked against the
plain-Python rule of :class:`tests._guarantees.Oracle` (live states from
``dfa.step``, the joint rule where the AND is empty).
"""

from __future__ import annotations

import functools
import math
import random

import pytest
import torch
from torchrl.envs import Compose, GymEnv, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from tests._guarantees import Oracle
from tests.transforms.box_env import BoxEnv, make_box_env
from torchrl_fl import ActionHistory, Constraint, ConstraintError, ConstraintMonitor
from torchrl_fl.automata import ActionPartition, Propositions
from torchrl_fl.transforms import ConstraintSet, Labeler, PotentialShaping
from torchrl_fl.transforms.actions import BoxCellFormat

MODES = ["full", "partial", "none"]
MASK, FLAG = "action_mask", ("constraints", "mask_fallback")
PATTERNS = [".* {x}{{{n}}}", ".* ({x} {y}){{2}}", ".* {x} {y}", "{x} .* {y}",
            ".* {x} ({y} | {z}) {x}", "({x} | {y})* {z} {z}", ".* ({x}{{3}} | {y}{{3}})"]
#: Thresholds to draw from: some are float32 values, some are not (0.7, -0.3, 0.1).
THRESHOLDS = [-0.75, -0.5, -0.3, 0.0, 0.1, 0.25, 0.7]


@pytest.fixture(autouse=True)
def _threads(one_thread):
    yield


# ------------------------------------------------------------------ the oracle
def cell_of(values, thresholds: dict) -> int:
    """The cell of one action (a list of floats), from the boundary rule read plainly."""
    cell = 0
    for d in sorted(thresholds):
        bins = sum(1 for t in thresholds[d] if values[d] >= t)  # equal: the upper bin
        cell = cell * (len(thresholds[d]) + 1) + bins
    return cell


class Replay:
    """Plain-Python monitors of one env: states, violations and per-episode counts."""

    def __init__(self, oracle: Oracle, constraints):
        self.oracle, self.constraints = oracle, constraints
        self.restart()

    def restart(self):
        self.states = tuple(c.dfa.start for c in self.constraints)
        self.counts = [0] * len(self.constraints)

    def step(self, cell: int, labels=()):
        self.states, flags = self.oracle.step(self.states, cell, labels)
        self.counts = [n + f for n, f in zip(self.counts, flags, strict=True)]
        return flags


def random_partition(rng: random.Random, action_dim: int):
    """Random grid thresholds and one symbol per cell (at least three distinct symbols)."""
    while True:
        dims = sorted(rng.sample(range(action_dim), rng.randint(1, min(3, action_dim))))
        thresholds = {d: sorted(rng.sample(THRESHOLDS, rng.randint(1, 2))) for d in dims}
        cells = math.prod(len(t) + 1 for t in thresholds.values())
        if cells >= 3:
            break
    symbols = ["a", "b", "c"] + [rng.choice("abcd") for _ in range(cells - 3)]
    rng.shuffle(symbols)
    return thresholds, symbols


def random_constraints(rng: random.Random, partition, count: int, first_mode: str):
    symbols = list(partition.symbols)
    out = []
    for i in range(count):
        x, y, z = rng.sample(symbols, 3)
        regex = rng.choice(PATTERNS).format(x=x, y=y, z=z, n=rng.randint(2, 3))
        mode = first_mode if i == 0 else rng.choice(MODES)
        out.append(Constraint.from_regex(f"c{i}", regex, partition, reset=mode,
                                         penalty=rng.choice([0.0, -1.0, -2.5])))
    return out


def random_actions(gen: torch.Generator, shape, thresholds: dict, dtype=torch.float32):
    """Actions in [-1, 1] whose read components fall in a uniformly drawn bin (so every
    cell is frequent): uniform inside it, or on its lower threshold (its nearest value
    of ``dtype``), or just below its upper one."""
    action = (torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1).to(dtype)
    for d, ts in thresholds.items():
        k = len(ts)
        edges = torch.tensor([-1.0, *ts, 1.0], dtype=torch.float64)
        cuts = torch.tensor(ts, dtype=dtype)
        j = torch.randint(k + 1, shape[:-1], generator=gen)
        lo, hi = edges[j], edges[j + 1]
        inside = (lo + torch.rand(shape[:-1], generator=gen, dtype=torch.float64) * (hi - lo))
        on = cuts[(j - 1).clamp(min=0)]
        upper = cuts[j.clamp(max=k - 1)]
        below = torch.nextafter(upper, torch.full_like(upper, -torch.inf))
        roll = torch.rand(shape[:-1], generator=gen)
        value = torch.where((roll < 0.2) & (j > 0), on,
                            torch.where((roll < 0.3) & (j < k), below, inside.to(dtype)))
        action[..., d] = value
    return action


def run(env, steps: int, gen: torch.Generator, thresholds: dict, reset_prob: float = 0.08,
        dtype=torch.float32):
    """Step with random actions and random partial resets; record each step."""
    td = env.reset()
    batch = env.batch_size
    dim = env.full_action_spec["action"].shape[-1]
    starts = torch.ones(batch, dtype=torch.bool)
    records = []
    for _ in range(steps):
        action = random_actions(gen, (*batch, dim), thresholds, dtype)
        root = td.clone()
        td = env.step(td.set("action", action))
        records.append({"root": root, "action": action, "starts": starts.clone(),
                        "next": td["next"].clone()})
        td = step_mdp(td)
        reset = td["done"].reshape(batch) | (torch.rand(batch, generator=gen) < reset_prob)
        if reset.any():
            td.set("_reset", reset.unsqueeze(-1))
            td = env.reset(td)
        starts = reset
    return records


def check_mask(oracle: Oracle, states, mask, flag, labels=(), where=""):
    rule = oracle.mask(states, [True] * oracle.num_actions, labels)
    assert any(mask), where
    if rule.safe:
        assert tuple(mask) == rule.lookahead and not flag, where
    else:
        assert all(rule.joint[a] for a in range(len(mask)) if mask[a]), where
        if not rule.one_step_safe:
            assert flag, where


def differential(env, constraints, thresholds, symbols, steps, gen, *, masked=True,
                 cost_keys=None, dtype=torch.float32, labels_of=None, propositions=None,
                 reset_prob=0.08):
    """Step ``env`` with random actions and random partial resets, and check every entry
    against the plain-Python replay, env by env: before each action the DFA states and
    the mask (after a step or a reset), after it the states, violations, counts, costs,
    rewards and the end of full-mode episodes. Returns the violations and the steps
    followed by a partial reset."""
    batch = env.batch_size
    n = batch.numel()
    oracle = Oracle(constraints, symbols, propositions)
    replays = [Replay(oracle, constraints) for _ in range(n)]
    dim = env.full_action_spec["action"].shape[-1]

    def labels(td):
        if labels_of is None:
            return [()] * n
        obs = td["observation"].reshape(n, -1)
        return [labels_of(obs[b]) for b in range(n)]

    td = env.reset()
    starts = [True] * n
    violations = partial = 0
    for t in range(steps):
        now = labels(td)
        states = [td[c.state_key].reshape(n).tolist() for c in constraints]
        masks = td[MASK].reshape(n, -1).tolist() if masked else None
        flags_now = td[FLAG].reshape(n).tolist() if masked else None
        for b in range(n):
            if starts[b]:
                replays[b].restart()
            assert [s[b] for s in states] == list(replays[b].states), f"step {t} env {b}"
            if masked:
                check_mask(oracle, replays[b].states, masks[b], flags_now[b], now[b],
                           f"step {t} env {b}")
        action = random_actions(gen, (*batch, dim), thresholds, dtype)
        td = env.step(td.set("action", action))
        nxt = td["next"]
        rows = action.reshape(n, dim).tolist()
        got = {c.name: (nxt[c.state_key].reshape(n).tolist(),
                        nxt[c.violation_key].reshape(n).tolist(),
                        nxt[c.count_key].reshape(n).tolist()) for c in constraints}
        costs = None if cost_keys is None else [nxt[k].reshape(n).tolist() for k in cost_keys]
        reward = nxt["reward"].reshape(n).tolist()
        done = nxt["done"].reshape(n).tolist()
        terminated = nxt["terminated"].reshape(n).tolist()
        raw = (-action.reshape(n, dim).float().square().sum(-1)).tolist()
        for b in range(n):
            cell = cell_of(rows[b], thresholds)
            flags = replays[b].step(cell, now[b])
            where = f"step {t} env {b} cell {cell} action {rows[b]}"
            penalty = 0.0
            for i, c in enumerate(constraints):
                state, violation, count = (v[b] for v in got[c.name])
                assert (state, violation, count) == (
                    replays[b].states[i], flags[i], replays[b].counts[i]), f"{c.name} {where}"
                if costs is not None:
                    assert costs[i][b] == float(flags[i]), where
                if flags[i]:
                    penalty += c.penalty
                    if c.reset == "full":
                        assert done[b] and terminated[b], where
            assert reward[b] == pytest.approx(raw[b] + penalty, abs=1e-5), where
            violations += sum(flags)
        td = step_mdp(td)
        reset = td["done"].reshape(batch) | (torch.rand(batch, generator=gen) < reset_prob)
        if reset.any():
            partial += not bool(reset.all())
            td.set("_reset", reset.unsqueeze(-1))
            td = env.reset(td)
        starts = reset.reshape(n).tolist()
    return violations, partial


def make_stack(kind: str, constraints, base):
    if kind == "one":
        return TransformedEnv(base, ConstraintMonitor(constraints[0], cost_key="cost")), ["cost"]
    if kind == "stacked":
        last = len(constraints) - 1
        cost_keys = [("costs", c.name) for c in constraints]
        monitors = [ConstraintMonitor(c, write_tally=i < last, cost_key=k)
                    for i, (c, k) in enumerate(zip(constraints, cost_keys, strict=True))]
        return TransformedEnv(base, Compose(*monitors)), cost_keys
    return TransformedEnv(base, ConstraintSet(constraints)), None


# -------------------------------------------------------------- differential
@pytest.mark.parametrize("kind", ["one", "stacked", "set"])
@pytest.mark.parametrize("seed", range(6))
def test_monitor_equals_replay_on_random_box_actions(kind, seed):
    rng = random.Random(seed)
    action_dim = rng.randint(1, 4)
    thresholds, symbols = random_partition(rng, action_dim)
    partition = ActionPartition.grid(thresholds, symbols)
    constraints = random_constraints(rng, partition, 1 if kind == "one" else rng.randint(2, 3),
                                     MODES[seed % 3])
    n = [1, 5, 12][seed % 3]
    base = BoxEnv(action_dim, batch_size=(n,), done_prob=0.05, seed=seed)
    env, cost_keys = make_stack(kind, constraints, base)
    check_env_specs(env)
    if kind == "set":
        assert env.transform._one_pass() is not None  # the one pass runs
    gen = torch.Generator().manual_seed(seed)
    steps = 400 if n == 1 else 80
    violations, partial = differential(env, constraints, thresholds, symbols, steps, gen,
                                       cost_keys=cost_keys)
    assert violations > 0  # the check can fail: random actions do violate
    if n > 1:
        assert partial > 0  # partial resets happened


@pytest.mark.parametrize("mode", MODES)
def test_sign_partition_zero_is_positive_in_the_monitor(mode):
    # Zero torque is in the positive cell: p p p violates, whatever the sign of zero.
    sign = ActionPartition.sign(1, negative="m", positive="p")
    c = Constraint.from_regex("ppp", ".* p{3}", sign, reset=mode)
    env = TransformedEnv(BoxEnv(2, batch_size=(3,), done_prob=0.0), ConstraintMonitor(c))
    td = env.reset()
    rows = torch.tensor([[0.5, 0.0], [0.5, -0.0], [0.5, -1e-30]])
    for _ in range(3):
        td = env.step(td.set("action", rows.clone()))
        out = td["next"]
        td = step_mdp(td)
    assert out[c.violation_key].reshape(-1).tolist() == [True, True, False]


def test_monitor_on_float64_actions_after_to_float64():
    # Thresholds that are not float32 values (0.7, -0.3) read exactly in both dtypes.
    thresholds = {0: [-0.3, 0.7], 2: [0.1]}
    symbols = ["a", "b", "c", "a", "c", "b"]
    partition = ActionPartition.grid(thresholds, symbols)
    constraints = [Constraint.from_regex("c0", ".* (a b){2}", partition, penalty=-1.0),
                   Constraint.from_regex("c1", ".* c{2}", partition, reset="none")]
    for dtype, after in ((torch.float64, False), (torch.float32, False), (torch.float64, True)):
        base = BoxEnv(3, batch_size=(6,), done_prob=0.05, seed=3, dtype=dtype)
        if after:  # cast once the env is built and has stepped
            env = TransformedEnv(base, ConstraintSet(constraints))
            env.rollout(3, break_when_any_done=False)
            env.transform.to(torch.float64)
        else:
            env = TransformedEnv(base, ConstraintSet(constraints).to(torch.float64))
        gen = torch.Generator().manual_seed(3)
        violations, _ = differential(env, constraints, thresholds, symbols, 50, gen,
                                     dtype=dtype)
        assert violations > 0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_box_format_reads_each_dtype_exactly(dtype):
    thresholds = {0: [-0.3, 0.0, 0.7], 1: [0.1]}
    fmt = BoxCellFormat(ActionPartition.grid(thresholds, [f"c{i}" for i in range(8)]))
    gen = torch.Generator().manual_seed(0)
    action = random_actions(gen, (400, 3), thresholds, dtype)
    want = [cell_of([float(v) for v in row], thresholds) for row in action.tolist()]
    assert fmt.indices(action).tolist() == want
    assert fmt.checked(action).tolist() == want
    offset = torch.randint(0, 5, (400,), generator=gen)
    assert fmt.rows(action, offset, 5).tolist() == [c * 5 + o for c, o in
                                                     zip(want, offset.tolist(), strict=True)]


def test_set_over_two_partitions_of_one_box():
    # Each constraint reads its own partition of the same action (no shared reading).
    first = ActionPartition.sign(0, negative="m", positive="p")
    second = ActionPartition.bins(1, [-0.3, 0.7], ["lo", "mid", "hi"])
    constraints = [Constraint.from_regex("signs", ".* (m p){2}", first, reset="partial"),
                   Constraint.from_regex("bins", ".* hi lo", second, reset="none")]
    env = TransformedEnv(BoxEnv(2, batch_size=(6,), done_prob=0.05, seed=5),
                         ConstraintSet(constraints, mask_key=None))
    assert not env.transform._one_pass().shared_cells
    readings = [({0: [0.0]}, ["m", "p"]), ({1: [-0.3, 0.7]}, ["lo", "mid", "hi"])]
    gen = torch.Generator().manual_seed(5)
    records = run(env, 80, gen, {0: [0.0], 1: [-0.3, 0.7]})
    total = 0
    for c, (thresholds, symbols) in zip(constraints, readings, strict=True):
        state = [c.dfa.start] * 6
        for r in records:
            for b in range(6):
                if r["starts"][b]:
                    state[b] = c.dfa.start
                cell = cell_of(r["action"][b].tolist(), thresholds)
                state[b] = c.dfa.step(state[b], symbols[cell])
                violated = state[b] in c.dfa.accepting
                if violated and c.reset == "partial":
                    state[b] = c.dfa.start
                assert bool(r["next"][c.violation_key][b]) == violated
                assert int(r["next"][c.state_key][b]) == state[b]
                total += violated
    assert total > 0


# -------------------------------------------------------------- batched envs
def _monitored_worker(constraints, seed):
    return TransformedEnv(make_box_env(action_dim=2, done_prob=0.05, seed=seed),
                          ConstraintSet(constraints))


@pytest.mark.parametrize("stack", ["serial-outside", "serial-inside", "parallel-inside"])
def test_batched_envs_of_toy_envs(stack):
    thresholds, symbols = {0: [0.0], 1: [-0.5, 0.5]}, ["a", "b", "c", "c", "b", "a"]
    partition = ActionPartition.grid(thresholds, symbols)
    constraints = [Constraint.from_regex("c0", ".* (a b){2}", partition, reset="partial"),
                   Constraint.from_regex("c1", ".* c{3}", partition, reset="full")]
    factories = [functools.partial(make_box_env, action_dim=2, done_prob=0.05, seed=i)
                 for i in range(3)]
    workers = [functools.partial(_monitored_worker, constraints, i) for i in range(3)]
    if stack == "serial-inside":
        env = SerialEnv(3, workers)
    elif stack == "parallel-inside":
        env = ParallelEnv(2, workers[:2], mp_start_method="fork")
    else:
        env = TransformedEnv(SerialEnv(3, factories), ConstraintSet(constraints))
    try:
        check_env_specs(env)
        gen = torch.Generator().manual_seed(7)
        violations, partial = differential(env, constraints, thresholds, symbols, 100, gen)
    finally:
        env.close()
    assert violations > 0 and partial > 0


# ------------------------------------------------------------------- history
def test_action_history_keeps_the_cells():
    thresholds, symbols = {1: [-0.5, 0.0]}, ["lo", "mid", "hi"]
    partition = ActionPartition.grid(thresholds, symbols)
    env = TransformedEnv(BoxEnv(2, batch_size=(4,), done_prob=0.1, seed=1),
                         ActionHistory(3, partition=partition))
    check_env_specs(env)
    gen = torch.Generator().manual_seed(1)
    records = run(env, 40, gen, thresholds)
    history = [[-1, -1, -1] for _ in range(4)]
    for r in records:
        for b in range(4):
            if r["starts"][b]:
                history[b] = [-1, -1, -1]
            assert r["root"]["action_history"][b].tolist() == history[b]
            cell = cell_of(r["action"][b].tolist(), thresholds)
            history[b] = history[b][1:] + [cell]
            assert r["next"]["action_history"][b].tolist() == history[b]
    spec = env.observation_spec["action_history"]
    assert spec.space.high.max().item() == 2  # the cells, not the action's size


# -------------------------------------------------------------------- labels
class FirstHigh:
    """``high``: the observation's (the last action's) first component is at least 0.5."""

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[..., :1] >= 0.5


def test_state_conditioned_constraint_over_a_partition():
    # The step symbol is the action's cell and the labels of the observation it was
    # chosen in; the one pass does not apply (labels): the set runs its monitors in turn.
    thresholds, symbols = {0: [0.0], 1: [0.0]}, ["a", "b", "c", "d"]
    partition = ActionPartition.grid(thresholds, symbols)
    props = Propositions(["high"])
    constraints = [
        Constraint.from_regex("guarded", ".* a<high> (b | c)", partition, propositions=props,
                              reset="partial", penalty=-1.0),
        Constraint.from_regex("plain", ".* d{2}", partition, reset="none"),
    ]
    env = TransformedEnv(BoxEnv(2, batch_size=(5,), done_prob=0.05, seed=2),
                         Compose(Labeler(props, FirstHigh()), ConstraintSet(constraints)))
    check_env_specs(env)
    assert env.transform[1]._one_pass() is None

    def labels_of(obs):
        return (bool(float(obs[0]) >= 0.5),)

    gen = torch.Generator().manual_seed(2)
    violations, partial = differential(env, constraints, thresholds, symbols, 80, gen,
                                       labels_of=labels_of, propositions=props)
    assert violations > 0 and partial > 0


# ----------------------------------------------------------------- potential
def shortest_to_violation(dfa, symbols) -> dict[int, int]:
    """Breadth-first search from each state to the accepting states over ``dfa.step``."""
    out = {}
    for q in range(dfa.num_states):
        frontier, seen, depth = {q}, {q}, 0
        while frontier and q not in out:
            depth += 1
            frontier = {dfa.step(p, s) for p in frontier for s in symbols} - seen
            seen |= frontier
            if frontier & set(dfa.accepting):
                out[q] = depth
    return out


def test_potential_shaping_on_box_actions():
    partition = ActionPartition.bins(0, [-0.25, 0.25], ["l", "z", "r"])
    c = Constraint.from_regex("lzr", ".* l z r", partition, reset="partial")
    gamma, gamma_h, scale = 0.95, 0.8, -2.0
    env = TransformedEnv(BoxEnv(1, batch_size=(4,), done_prob=0.1, seed=4),
                         Compose(ConstraintMonitor(c),
                                 PotentialShaping(c, "distance", gamma=gamma, gamma_h=gamma_h,
                                                  scale=scale, shaping_key="shaping")))
    distance = shortest_to_violation(c.dfa, partition.symbols)

    def phi(q):
        return scale * gamma_h ** distance[q] if q in distance else 0.0

    gen = torch.Generator().manual_seed(4)
    records = run(env, 60, gen, partition.thresholds)
    state = [c.dfa.start] * 4
    for r in records:
        for b in range(4):
            if r["starts"][b]:
                state[b] = c.dfa.start
            before = state[b]
            value = float(r["action"][b, 0])
            symbol = "l" if value < -0.25 else ("z" if value < 0.25 else "r")
            state[b] = c.dfa.step(before, symbol)
            if state[b] in c.dfa.accepting:
                state[b] = c.dfa.start
            live = not bool(r["next"]["terminated"][b])
            want = (gamma * phi(state[b]) if live else 0.0) - phi(before)
            assert float(r["next"]["shaping"][b]) == pytest.approx(want, abs=1e-5)


# ---------------------------------------------------------------- a function
def ring(action: torch.Tensor) -> torch.Tensor:
    return (action.square().sum(-1) >= 0.25).long()


def test_function_partition_in_the_monitor():
    partition = ActionPartition.from_function(ring, ["in", "out"], action_dim=2)
    c = Constraint.from_regex("out3", ".* out{3}", partition, reset="partial")
    env = TransformedEnv(BoxEnv(2, batch_size=(4,), done_prob=0.05), ConstraintMonitor(c))
    gen = torch.Generator().manual_seed(0)
    records = run(env, 40, gen, {})
    state = [c.dfa.start] * 4
    for r in records:
        for b in range(4):
            if r["starts"][b]:
                state[b] = c.dfa.start
            x, y = r["action"][b].tolist()
            state[b] = c.dfa.step(state[b], "out" if x * x + y * y >= 0.25 else "in")
            violated = state[b] in c.dfa.accepting
            if violated:
                state[b] = c.dfa.start
            assert bool(r["next"][c.violation_key][b]) == violated
            assert int(r["next"][c.state_key][b]) == state[b]


# ---------------------------------------------------------------- HalfCheetah
def test_halfcheetah_sign_dithering():
    sign = ActionPartition.sign(0, negative="3", positive="2", action_dim=6)
    c = Constraint.from_regex("dither", ".* ((2 3){3} | (3 2){3})", sign, reset="partial",
                              penalty=-1.0)
    env = TransformedEnv(GymEnv("HalfCheetah-v5"),
                         Compose(ConstraintMonitor(c, cost_key="cost"),
                                 ActionHistory(4, partition=sign)))
    check_env_specs(env)
    env.set_seed(0)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    state, history, violations = c.dfa.start, [-1] * 4, 0
    for t in range(300):
        action = torch.rand(6, generator=gen) * 2 - 1
        if t % 7 == 0:
            action[0] = 0.0  # zero torque: the positive symbol
        td = env.step(td.set("action", action))
        symbol = "2" if float(action[0]) >= 0 else "3"
        state = c.dfa.step(state, symbol)
        violated = state in c.dfa.accepting
        if violated:
            state = c.dfa.start
        nxt = td["next"]
        assert int(nxt[c.state_key]) == state and bool(nxt[c.violation_key]) == violated
        assert float(nxt["cost"]) == float(violated)
        history = history[1:] + [0 if symbol == "3" else 1]
        assert nxt["action_history"].tolist() == history
        violations += violated
        td = step_mdp(td)
    assert violations > 0


# -------------------------------------------------------------------- errors
def bad_cells(action: torch.Tensor) -> torch.Tensor:
    return torch.full(action.shape[:-1], 7, dtype=torch.int64)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("kind", ["one", "set", "history"])
def test_nan_and_infinite_actions_are_refused(value, kind):
    sign = ActionPartition.sign(0, negative="m", positive="p")
    cs = [Constraint.from_regex("c0", ".* p{2}", sign), Constraint.from_regex("c1", ".* m", sign)]
    transform = {"one": lambda: ConstraintMonitor(cs[0]), "set": lambda: ConstraintSet(cs),
                 "history": lambda: ActionHistory(2, partition=sign)}[kind]()
    env = TransformedEnv(BoxEnv(3, batch_size=(4,)), transform)
    td = env.reset()
    action = torch.zeros(4, 3)
    action[2, 1] = value  # an unread component counts too: the env would get it
    shown = "nan" if math.isnan(value) else repr(value)
    with pytest.raises(ConstraintError, match=rf"invalid action \[0\.0, {shown}, 0\.0\] in env "
                                              rf"\(2,\): value {shown} at component 1"):
        env.step(td.set("action", action))


def test_function_partition_out_of_range_is_refused():
    partition = ActionPartition.from_function(bad_cells, ["x", "y"])
    c = Constraint.from_regex("c", ".* y", partition)
    env = TransformedEnv(BoxEnv(2, batch_size=(3,)), ConstraintMonitor(c))
    td = env.reset()
    with pytest.raises(ConstraintError, match=r"returned cell 7 .* in env \(0,\); expected a "
                                              r"cell in \[0, 2\)"):
        env.step(td.set("action", torch.zeros(3, 2)))


def test_spec_errors():
    sign = ActionPartition.sign(0)
    discrete = Constraint.from_regex("d", ".* l", ["l", "r"])
    with pytest.raises(ConstraintError, match="single discrete space.*got a continuous Box"):
        TransformedEnv(BoxEnv(2, batch_size=(2,)), ConstraintMonitor(discrete)).reset()
    over_sign = Constraint.from_regex("s", ".* p", sign)
    with pytest.raises(ConstraintError, match="ActionPartition of a Box.*Categorical"):
        TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
                       ConstraintMonitor(over_sign)).reset()
    with pytest.raises(ConstraintError, match="ActionPartition of a Box.*OneHot"):
        TransformedEnv(GymEnv("CartPole-v1"), ActionHistory(2, partition=sign)).reset()
    edge = Constraint.from_regex("e", ".* b", ActionPartition.bins(0, [1.0], ["a", "b"]))
    with pytest.raises(ConstraintError, match=r"threshold 1 of dimension 0 is not strictly "
                                              r"inside the bounds \(-1, 1\)"):
        TransformedEnv(BoxEnv(2, batch_size=(2,)), ConstraintMonitor(edge)).reset()
    far = Constraint.from_regex("f", ".* p", ActionPartition.sign(3))
    with pytest.raises(ConstraintError, match="reads dimension 3: expected at least 4"):
        TransformedEnv(BoxEnv(2), ConstraintMonitor(far)).reset()
    sized = Constraint.from_regex("z", ".* p", ActionPartition.sign(0, action_dim=6))
    with pytest.raises(ConstraintError, match="expected action_dim=6"):
        TransformedEnv(BoxEnv(2), ConstraintMonitor(sized)).reset()
    with pytest.raises(ConstraintError, match="wrap_negative_actions applies to categorical"):
        TransformedEnv(BoxEnv(2), ConstraintMonitor(over_sign, wrap_negative_actions=True)).reset()
    with pytest.raises(ConstraintError, match="num_actions=3 but the partition has 2 cells"):
        ActionHistory(2, num_actions=3, partition=sign)
    # bounds narrower in one env of a batched spec: the threshold must fit every env
    env = BoxEnv(1, low=[[-1.0], [0.0]], batch_size=(2,))
    with pytest.raises(ConstraintError, match=r"threshold 0 of dimension 0 .*\(0, 1\)"):
        TransformedEnv(env, ConstraintMonitor(over_sign)).reset()


def test_unbounded_box_spec():
    from torchrl.data import Unbounded

    class Free(BoxEnv):
        def __init__(self):
            super().__init__(2, batch_size=(3,), done_prob=0.0)
            self.action_spec = Unbounded((3, 2))

    c = Constraint.from_regex("big", ".* hi", ActionPartition.bins(1, [5.0], ["lo", "hi"]))
    env = TransformedEnv(Free(), ConstraintMonitor(c))
    td = env.reset()
    td = env.step(td.set("action", torch.tensor([[0.0, 5.0], [0.0, 4.99], [0.0, 1e9]])))
    assert td["next", c.violation_key].reshape(-1).tolist() == [True, False, True]
