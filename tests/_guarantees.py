"""A property harness for the masking guarantee, shared by the tests and the benchmark.

A *scenario* is a random stack: one to three monitors (random regexes over a
small alphabet, jointly contradictory ones included, every reset mode), on a
single env, a ``SerialEnv``/``ParallelEnv`` (monitors outside or inside the
workers), a natively vectorized env (``GymEnv(num_envs=N)`` or a batched toy
env), with or without an env's own mask, with or without ``ActionMask()``
outermost, after random ``.to(dtype)`` calls, driven by ``env.rand_action`` or
by a :class:`~torchrl_fl.ConstraintEnforcer` over random Q-values, or by a
masked policy (:func:`~torchrl_fl.modules.masked_actor`: a ``ProbabilisticActor``
with ``MaskedCategorical``/``MaskedOneHotCategorical`` over random logits, as
masked PPO samples), with random partial resets.

Every step is checked against an offline replay in plain Python
(``dfa.step`` over symbols, and a lookahead computed here from ``dfa.step``,
never from the library's tables):

- ``violation``: a violation although the policy took an action of the
  combined mask and the mask-fallback flag was False (guarantee a);
- ``unflagged``: an enforced or masked policy's violation without its
  no-allowed flag (guarantee b; the violation flags themselves are ``replay``);
- ``empty-mask``: a combined mask with no allowed action (guarantee c);
- ``replay``: a DFA state or violation flag that differs from the replay, or
  a full-mode violation that did not end the episode (guarantee d);
- ``mask``/``flag``: the combined mask or the fallback flag differ from the
  rule (the AND of every monitor's lookahead row and the env's mask; where
  that is empty, among the env's legal actions, fewest violating constraints
  then least severe, and the flag True);
- ``outside-mask``: a policy that should respect the mask (``rand_action``
  under ``ActionMask()``, the enforcer or the masked policy) took an action
  outside it;
- ``env-mask``: the env's own mask entry no longer holds what the env wrote;
- ``error``: the stack raised.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import random
from collections import Counter
from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Binary, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import (
    ActionMask,
    Compose,
    EnvBase,
    GymEnv,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
)
from torchrl.modules import ProbabilisticActor, QValueActor
from torchrl.modules.distributions import MaskedCategorical, MaskedOneHotCategorical

from torchrl_fl import Constraint, ConstraintEnforcer, ConstraintMonitor
from torchrl_fl.modules import masked_actor
from torchrl_fl.transforms import PartialResetActionMask

MASK_KEY = "action_mask"
FLAG_KEY = ("constraints", "mask_fallback")
ENV_MASK_KEY = "env_mask"
ENFORCER_MASK_KEY = ("enforcer", "mask")
ACTOR_MASK_KEY = ("constraints", "actor_mask")
NO_ALLOWED_KEY = "enforcer_no_allowed"
CATEGORIES = (
    "violation",
    "unflagged",
    "empty-mask",
    "replay",
    "mask",
    "flag",
    "outside-mask",
    "env-mask",
    "error",
)


class SyncVecGymEnv(GymEnv):
    """``GymEnv(env_id, num_envs=N)`` over gymnasium's ``SyncVectorEnv``.

    The same TorchRL wrapper (``VecGymEnvTransform``, native auto-reset) as the
    default ``AsyncVectorEnv``, without starting N processes (seconds each on
    a loaded machine); the benchmark can run the async one (``vec-async``).
    """

    def _async_env(self, *args, **kwargs):
        import gymnasium

        return gymnasium.vector.SyncVectorEnv(*args, **kwargs)


CARTPOLE_SYMBOLS = ("l", "r")  # CartPole: 0 pushes left, 1 pushes right
TOY_SYMBOLS = ("a", "b", "c")


# ----------------------------------------------------------------- a masked env
def toy_mask(obs: torch.Tensor) -> torch.Tensor:
    """The toy env's legal actions, a pure function of its observation ``[*B, 2]``.

    Never all False; often a single action, so that it conflicts with the
    constraints.
    """
    key, t = obs[..., 0], obs[..., 1]
    bits = (key * 2654435761 + t * 40503 + (key ^ t) * 97) % 8
    single = torch.remainder(key + t, 3)
    one = torch.nn.functional.one_hot(single, 3).bool()
    out = ((bits.unsqueeze(-1) >> torch.arange(3)) & 1).bool()
    return torch.where(out.any(-1, keepdim=True), out, one)


class MaskedToyEnv(EnvBase):
    """A natively batched env with its own action mask at ``"env_mask"``.

    The observation is ``(episode key, t)`` (int64); the legal actions are
    :func:`toy_mask` of it; an episode ends with probability ``end_prob`` at
    each step. Any action is accepted (the mask is the env's advice).
    """

    def __init__(
        self, batch_size=(), categorical: bool = True, end_prob: float = 0.08, seed: int = 0
    ):
        super().__init__(batch_size=torch.Size(batch_size))
        b = self.batch_size
        self.categorical = categorical
        self.end_prob = end_prob
        self.action_spec = Categorical(3, shape=b) if categorical else OneHot(3, shape=(*b, 3))
        self.observation_spec = Composite(
            observation=Unbounded((*b, 2), dtype=torch.int64),
            env_mask=Binary(3, shape=(*b, 3), dtype=torch.bool),
            shape=b,
        )
        self.reward_spec = Unbounded((*b, 1))
        self._gen = torch.Generator().manual_seed(seed)
        self._obs = torch.zeros((*b, 2), dtype=torch.int64)

    def _set_seed(self, seed):
        self._gen.manual_seed(int(seed) if seed is not None else 0)

    def _out(self, done=None):
        obs = self._obs.clone()
        td = TensorDict({"observation": obs, ENV_MASK_KEY: toy_mask(obs)}, self.batch_size)
        if done is not None:
            td.set("reward", torch.zeros((*self.batch_size, 1)))
            td.set("done", done)
            td.set("terminated", done.clone())
        return td

    def _reset(self, tensordict=None):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        shape = self.batch_size
        keys = torch.randint(0, 1 << 20, shape, generator=self._gen)
        if reset is None:
            self._obs = torch.stack([keys, torch.zeros_like(keys)], -1)
        else:
            r = reset.reshape(shape)
            self._obs = torch.where(
                r.unsqueeze(-1), torch.stack([keys, torch.zeros_like(keys)], -1), self._obs
            )
        return self._out()

    def _step(self, tensordict):
        self._obs = self._obs + torch.tensor([0, 1])
        done = torch.rand((*self.batch_size, 1), generator=self._gen) < self.end_prob
        return self._out(done)


# ------------------------------------------------------------------ scenarios
@dataclasses.dataclass
class Scenario:
    """One random stack. ``seed`` draws it; the rest is what was drawn."""

    seed: int
    # gym | vec | vec-async | serial-out | serial-in | parallel-out | parallel-in | toy | toy-serial
    env: str
    categorical: bool
    patterns: list[tuple[str, str, float]]  # (regex, reset mode, penalty)
    action_mask: bool  # ActionMask() outermost
    policy: str  # rand | enforced | masked
    lookahead: bool | str  # the enforcer's or the masked policy's
    casts: list[str]  # dtypes the transforms are moved to, in order
    batch: int
    steps: int
    reset_prob: float

    @property
    def symbols(self) -> tuple[str, ...]:
        return TOY_SYMBOLS if self.env.startswith("toy") else CARTPOLE_SYMBOLS

    @property
    def env_mask(self) -> bool:
        return self.env.startswith("toy")

    def constraints(self) -> list[Constraint]:
        return [
            Constraint.from_regex(f"c{i}", p, list(self.symbols), reset=mode, penalty=pen)
            for i, (p, mode, pen) in enumerate(self.patterns)
        ]


def _random_pattern(rng: random.Random, symbols) -> str:
    # "." and, over two symbols, "(a|b)" make a suffix constraint unavoidable: kept rare, so
    # that most rows have a safe action and guarantee (a) is tested where it bites
    def atom():
        kind = rng.random()
        if kind < 0.6:
            return rng.choice(symbols)
        if kind < 0.7:
            a, b = rng.sample(symbols, 2)
            return f"({a}|{b})"
        if kind < 0.94:
            return f"{rng.choice(symbols)}{{{rng.randint(2, 3)}}}"
        return "."

    templates = [
        lambda: ".* " + " ".join(atom() for _ in range(rng.randint(1, 3))),
        lambda: ".* " + " ".join(atom() for _ in range(rng.randint(2, 4))),
        lambda: f"({symbols[-1]}* {rng.choice(symbols)}){{{rng.randint(2, 4)}}}",
        lambda: f".* {rng.choice(symbols)} .",  # a dead end
        lambda: ".+",  # every action violates
    ]
    weights = [5, 3, 1, 1, 0.3]
    return rng.choices(templates, weights)[0]()


def draw(
    seed: int, *, steps: int = 60, envs: tuple[str, ...] | None = None, max_batch: int = 4
) -> Scenario:
    """A random scenario; ``envs`` limits the env kinds drawn from.

    ``max_batch`` bounds the batch of the natively batched kinds (``toy``,
    ``vec``); batches of single envs stay at 4 at most.
    """
    rng = random.Random(seed)
    kinds = envs or ("gym", "vec", "serial-out", "serial-in", "toy", "toy-serial")
    env = rng.choice(kinds)
    symbols = TOY_SYMBOLS if env.startswith("toy") else CARTPOLE_SYMBOLS
    n = rng.choice([1, 2, 2, 3])
    vec = env.startswith("vec")  # full mode is refused there, partial resets too
    modes = ["partial", "none"] + ([] if vec else ["full"])
    patterns = [
        (_random_pattern(rng, symbols), rng.choice(modes), rng.choice([0.0, -1.0, -2.5]))
        for _ in range(n)
    ]
    if n >= 2 and rng.random() < 0.3:  # jointly contradictory: every action violates one
        first, rest = symbols[0], "|".join(symbols[1:])
        patterns[:2] = [
            (f".* {first}", rng.choice(modes), -1.0),
            (f".* ({rest})", rng.choice(modes), -2.0),
        ]
    single = env in ("gym",) or (env == "toy" and rng.random() < 0.3)
    return Scenario(
        seed=seed,
        env=env,
        categorical=rng.random() < 0.5,
        patterns=patterns,
        action_mask=rng.random() < 0.6,
        policy=rng.choice(["rand", "enforced", "masked"]),
        lookahead=rng.choice([True, False, "per-constraint"]),
        casts=rng.choice([[], [], ["float64"], ["float16", "float32"], ["float64", "bfloat16"]]),
        # a batch of single envs costs per env: large batches only where the env is native
        batch=1
        if single
        else rng.randint(2, max_batch if env in ("toy", "vec") else min(4, max_batch)),
        steps=steps,
        reset_prob=0.0 if vec else rng.choice([0.0, 0.05, 0.15]),
    )


# ------------------------------------------------------------------- building
def _monitors(constraints, env_mask: bool, casts=()):
    kw = {"env_mask_key": ENV_MASK_KEY} if env_mask else {}
    monitors = [ConstraintMonitor(c, **kw) for c in constraints]
    for m in monitors:
        for dtype in casts:
            m.to(getattr(torch, dtype))
    return monitors


def _gym(categorical: bool):
    return GymEnv("CartPole-v1", categorical_action_encoding=categorical)


def _toy(categorical: bool, seed: int = 0):
    return MaskedToyEnv(categorical=categorical, seed=seed)


def _monitored(make, constraints, env_mask, casts):
    return TransformedEnv(make(), Compose(*_monitors(constraints, env_mask, casts)))


def build(s: Scenario) -> EnvBase:
    """The env stack of a scenario (the caller closes it)."""
    constraints = s.constraints()
    single = functools.partial(_toy if s.env_mask else _gym, s.categorical)
    inside = s.env.endswith("-in")
    if s.env.startswith("vec"):
        make_vec = GymEnv if s.env == "vec-async" else SyncVecGymEnv
        base = make_vec("CartPole-v1", num_envs=s.batch, categorical_action_encoding=s.categorical)
    elif s.env == "toy":
        base = (
            MaskedToyEnv((s.batch,), s.categorical, seed=s.seed)
            if s.batch > 1
            else _toy(s.categorical, s.seed)
        )
    elif s.env == "gym":
        base = single()
    else:
        batched = SerialEnv if s.env.startswith(("serial", "toy-serial")) else ParallelEnv
        make = (
            functools.partial(_monitored, single, constraints, s.env_mask, tuple(s.casts))
            if inside
            else single
        )
        base = batched(s.batch, make)
    transforms = [] if inside else _monitors(constraints, s.env_mask)
    if s.action_mask:
        # TorchRL's ActionMask reads a batched env's stale reset rows when the masks come from
        # inside the workers; PartialResetActionMask is the library's drop-in for that placement.
        mask_transform = PartialResetActionMask if inside else ActionMask
        transforms.append(mask_transform(mask_key=MASK_KEY))
    env = TransformedEnv(base, Compose(*transforms)) if transforms else base
    if not inside and isinstance(env, TransformedEnv):
        for dtype in s.casts:
            env.transform.to(getattr(torch, dtype))
    return env


class _RandomValues(nn.Module):
    def __init__(self, num_actions, seed):
        super().__init__()
        self.num_actions = num_actions
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, obs):
        return torch.randn(*obs.shape[:-1], self.num_actions, generator=self.gen)


def make_policy(s: Scenario, env: EnvBase, constraints):
    """``None`` for ``env.rand_action``, else the enforcer over random Q-values or the masked
    policy over random logits (moved through the scenario's dtypes, as the monitors are)."""
    if s.policy == "rand":
        return None
    n = len(s.symbols)
    spec = Categorical(n) if s.categorical else OneHot(n)
    if s.policy == "masked":
        logits = TensorDictModule(_RandomValues(n, s.seed), ["observation"], ["logits"])
        actor = ProbabilisticActor(
            logits,
            in_keys={"logits": "logits", "mask": ACTOR_MASK_KEY},
            spec=spec,
            distribution_class=MaskedCategorical if s.categorical else MaskedOneHotCategorical,
            return_log_prob=True,
        )
        policy = masked_actor(
            actor,
            constraints,
            lookahead=s.lookahead,
            mask_key=ACTOR_MASK_KEY,
            no_allowed_key=NO_ALLOWED_KEY,
            action_mask_key=MASK_KEY,  # the monitors' combined mask, as the enforcer reads it
        )
        for dtype in s.casts:
            policy.to(getattr(torch, dtype))
        return policy
    q_actor = QValueActor(_RandomValues(n, s.seed), in_keys=["observation"], spec=spec)
    return ConstraintEnforcer(
        q_actor,
        constraints,
        lookahead=s.lookahead,
        action_mask_key=MASK_KEY,
        mask_key=ENFORCER_MASK_KEY,
    )


# ------------------------------------------------------------------ the oracle
class Oracle:
    """Plain-Python semantics of the monitors: dfa.step, live states, the joint rule."""

    def __init__(self, constraints, symbols):
        self.constraints = constraints
        self.symbols = list(symbols)
        self.num_actions = len(self.symbols)
        self.live = [self._live_states(c.dfa) for c in constraints]
        self._cache: dict = {}
        self._steps: dict = {}

    def _live_states(self, dfa) -> set[int]:
        """States from which some infinite run over the alphabet never violates."""
        live = {q for q in range(dfa.num_states) if q not in dfa.accepting}
        changed = True
        while changed:
            changed = False
            for q in list(live):
                if not any(dfa.step(q, sym) in live for sym in self.symbols):
                    live.discard(q)
                    changed = True
        return live

    def step(self, states, action):
        """Next stored states and violation flags, as the monitors' semantics say.

        Memoized per ``(states, action)``: the replay of long runs is then a dict lookup.
        """
        key = (tuple(states), action)
        hit = self._steps.get(key)
        if hit is None:
            hit = self._steps[key] = self._step(states, action)
        return hit

    def _step(self, states, action):
        out, flags = [], []
        sym = self.symbols[action]
        for c, q in zip(self.constraints, states, strict=True):
            nxt = c.dfa.step(q, sym)
            violated = nxt in c.dfa.accepting
            if violated and c.reset == "partial":
                nxt = c.dfa.start
            out.append(nxt)
            flags.append(violated)
        return tuple(out), tuple(flags)

    def mask(self, states, legal) -> MaskRule:
        """What the combined mask and the fallback flag may be, for states and legal actions."""
        key = (tuple(states), tuple(legal))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        lookahead, one_step, cost = [], [], []
        for a, sym in enumerate(self.symbols):
            ok, count, severity = bool(legal[a]), 0, 0.0
            for c, q, live in zip(self.constraints, states, self.live, strict=True):
                nxt = c.dfa.step(q, sym)
                ok = ok and nxt in live
                if nxt in c.dfa.accepting:
                    count += 1
                    severity += abs(c.penalty)
            lookahead.append(ok)
            one_step.append(bool(legal[a]) and count == 0)
            cost.append((count, severity))
        least = min(cost[a] for a in range(self.num_actions) if legal[a])
        joint = tuple(bool(legal[a]) and cost[a] == least for a in range(self.num_actions))
        hit = MaskRule(tuple(lookahead), any(lookahead), any(one_step), joint)
        self._cache[key] = hit
        return hit


@dataclasses.dataclass(frozen=True)
class MaskRule:
    """The rule for one row.

    Where the AND of the lookahead rows and the env's mask (``lookahead``) is
    not empty (``safe``), the mask is exactly that AND and the flag is False.
    Elsewhere the mask is a non-empty subset of the joint rule's candidates
    (``joint``: legal, fewest violating constraints, then least severe); the
    flag must be True where every legal action violates now
    (``not one_step_safe``), and may be either where only a dead end lies ahead.
    """

    lookahead: tuple[bool, ...]
    safe: bool
    one_step_safe: bool
    joint: tuple[bool, ...]


# ------------------------------------------------------------------- the run
@dataclasses.dataclass
class Result:
    """What a scenario covered and what it found."""

    steps: int = 0  # env-steps (rows x steps)
    violations: int = 0  # violations seen (per replay)
    fallbacks: int = 0  # steps with the fallback flag (per oracle)
    misses: Counter = dataclasses.field(default_factory=Counter)
    examples: dict = dataclasses.field(default_factory=dict)

    def miss(self, category: str, text: str) -> None:
        self.misses[category] += 1
        self.examples.setdefault(category, text)

    def merge(self, other: Result) -> None:
        self.steps += other.steps
        self.violations += other.violations
        self.fallbacks += other.fallbacks
        self.misses.update(other.misses)
        for k, v in other.examples.items():
            self.examples.setdefault(k, v)


class Checker:
    """Replays every env of the batch alongside the run, step by step.

    The bookkeeping is vectorized: each step, the rows are grouped by their
    replay key (DFA states, legal actions, action), the :class:`Oracle` answers
    once per distinct key in plain Python, and the answers are compared with
    the tensordict's entries for every row at once. A message quotes the first
    row that fails a check.
    """

    def __init__(self, scenario: Scenario, constraints, batch: int, result: Result):
        self.s = scenario
        self.constraints = constraints
        self.oracle = Oracle(constraints, scenario.symbols)
        self.batch = batch
        self.result = result
        self.num_actions = len(scenario.symbols)
        sizes = [c.num_states for c in constraints]
        self.sizes = sizes
        self._strides = [math.prod(sizes[i + 1 :]) for i in range(len(sizes))]
        self.strides = torch.tensor(self._strides)
        self.start = torch.tensor([c.dfa.start for c in constraints])
        self.states = self.start.expand(batch, -1).clone()  # [B, n], the replay
        self.bits = 1 << torch.arange(self.num_actions)
        self.respects = scenario.policy in ("enforced", "masked") or scenario.action_mask
        self.full = torch.tensor([c.reset == "full" for c in constraints])
        self.flag_missing_reported = False

    # -------------------------------------------------------------- helpers
    def _get(self, td, key, trailing: tuple[int, ...]):
        value = td.get(key, None)
        return None if value is None else value.reshape(self.batch, *trailing)

    def _miss(self, category, bad: torch.Tensor, text) -> None:
        """Count the rows of ``bad`` [B]; ``text(b)`` describes the first one."""
        n = int(bad.sum())
        if n:
            b = int(bad.nonzero()[0, 0])
            self.result.misses[category] += n
            self.result.examples.setdefault(category, text(b))

    def _legal(self, td, which) -> torch.Tensor:
        if not self.s.env_mask:
            return torch.ones(self.batch, self.num_actions, dtype=torch.bool)
        want = toy_mask(td.get("observation").reshape(self.batch, 2))
        legal = self._get(td, ENV_MASK_KEY, (self.num_actions,))
        if legal is None:
            self._miss(
                "env-mask",
                torch.ones(self.batch, dtype=torch.bool),
                lambda b: f"{which}: the env's mask {ENV_MASK_KEY!r} is missing",
            )
            return want
        bad = (legal != want).any(-1)
        self._miss(
            "env-mask",
            bad,
            lambda b: (
                f"{which} env {b}: env mask {legal[b].tolist()} "
                f"but the env wrote {want[b].tolist()}"
            ),
        )
        return want

    def _decode(self, joint: int) -> list[int]:
        return [(joint // s) % n for s, n in zip(self._strides, self.sizes, strict=True)]

    def _rules(self, states: torch.Tensor, legal: torch.Tensor):
        """The oracle's :class:`MaskRule` per row, as tensors."""
        joint = (states * self.strides).sum(-1)
        key = (joint << self.num_actions) | (legal.long() * self.bits).sum(-1)
        keys, inverse = torch.unique(key, return_inverse=True)
        rules = []
        for k in keys.tolist():
            joint, bits = k >> self.num_actions, k & ((1 << self.num_actions) - 1)
            legal_row = [bool(bits >> a & 1) for a in range(self.num_actions)]
            rules.append(self.oracle.mask(self._decode(joint), legal_row))
        lookahead = torch.tensor([r.lookahead for r in rules])[inverse]
        safe = torch.tensor([r.safe for r in rules])[inverse]
        one_step_safe = torch.tensor([r.one_step_safe for r in rules])[inverse]
        joint = torch.tensor([r.joint for r in rules])[inverse]
        return lookahead, safe, one_step_safe, joint

    def _check_mask(self, td, states, which):
        a = self.num_actions
        masks = self._get(td, MASK_KEY, (a,))
        flags = self._get(td, FLAG_KEY, ())
        if flags is None:
            if not self.flag_missing_reported:
                self.result.miss("flag", f"{FLAG_KEY} missing from the {which} tensordict")
                self.flag_missing_reported = True
            flags = torch.zeros(self.batch, dtype=torch.bool)
        legal = self._legal(td, which)
        lookahead, safe, one_step_safe, joint = self._rules(states, legal)
        if which == "root":
            self.result.fallbacks += int((~safe).sum())

        def where(b):
            return f"{which} env {b} at states {states[b].tolist()}, legal {legal[b].tolist()}"

        if masks is None:
            self._miss(
                "empty-mask",
                torch.ones(self.batch, dtype=torch.bool),
                lambda b: f"{where(b)}: no mask at {MASK_KEY!r}",
            )
            return None, flags
        masks = masks.bool()
        empty = ~masks.any(-1)
        self._miss("empty-mask", empty, lambda b: f"{where(b)}: mask {masks[b].tolist()}")
        wrong = ~empty & safe & (masks != lookahead).any(-1)
        self._miss(
            "mask",
            wrong,
            lambda b: f"{where(b)}: mask {masks[b].tolist()}, expected {lookahead[b].tolist()}",
        )
        outside = ~empty & ~safe & (masks & ~joint).any(-1)
        self._miss(
            "mask",
            outside,
            lambda b: (
                f"{where(b)}: fallback mask {masks[b].tolist()} "
                f"is not within the joint rule's candidates "
                f"{joint[b].tolist()}"
            ),
        )
        self._miss(
            "flag", safe & flags, lambda b: f"{where(b)}: fallback flag True, a safe action exists"
        )
        self._miss(
            "flag",
            ~one_step_safe & ~flags,
            lambda b: f"{where(b)}: fallback flag False, every legal action violates now",
        )
        return masks, flags

    def _replay(self, states: torch.Tensor, actions: torch.Tensor):
        """Next replay states [B, n] and violation flags [B, n], from the oracle."""
        key = (states * self.strides).sum(-1) * self.num_actions + actions
        keys, inverse = torch.unique(key, return_inverse=True)
        nxt, flags = [], []
        for k in keys.tolist():
            joint, action = divmod(k, self.num_actions)
            s1, v = self.oracle.step(self._decode(joint), action)
            nxt.append(s1)
            flags.append(v)
        return torch.tensor(nxt)[inverse], torch.tensor(flags)[inverse]

    # ---------------------------------------------------------------- checks
    def root(self, td: TensorDictBase, started):
        """Check the tensordict the policy sees; ``started[b]``: env b was just reset."""
        started = torch.as_tensor(started, dtype=torch.bool).reshape(self.batch)
        self.states = torch.where(started.unsqueeze(-1), self.start, self.states)
        for i, c in enumerate(self.constraints):
            got = self._get(td, c.state_key, ())
            if got is None:
                self._miss(
                    "replay",
                    torch.ones(self.batch, dtype=torch.bool),
                    lambda b, c=c: f"root: no state for {c.name}",
                )
                continue
            bad = got != self.states[:, i]
            self._miss(
                "replay",
                bad,
                lambda b, c=c, got=got, i=i: (
                    f"root env {b}: state of {c.name} {int(got[b])}, replay "
                    f"{int(self.states[b, i])}"
                ),
            )
        return self._check_mask(td, self.states, "root")

    def step(self, root_masks, root_flags, td: TensorDictBase, action, enforcer_out):
        """Check one step: ``td`` holds the action and ``next``."""
        nxt = td.get("next")
        self.result.steps += self.batch
        actions = action.reshape(self.batch, -1)
        actions = actions.long().argmax(-1) if not self.s.categorical else actions[:, 0].long()
        new_states, violations = self._replay(self.states, actions)
        violated = violations.any(-1)
        self.result.violations += int(violations.sum())
        if root_masks is None:
            in_mask = torch.zeros(self.batch, dtype=torch.bool)
        else:
            in_mask = root_masks.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        states = self.states

        if self.respects:
            self._miss(
                "outside-mask",
                ~in_mask,
                lambda b: (
                    f"env {b}: action {int(actions[b])} outside the mask "
                    f"{None if root_masks is None else root_masks[b].tolist()} "
                    f"({self.s.policy})"
                ),
            )
        self._miss(
            "violation",
            violated & in_mask & ~root_flags,
            lambda b: (
                f"env {b}: action {int(actions[b])} of the mask {root_masks[b].tolist()} violates "
                f"{violations[b].tolist()} at states {states[b].tolist()}, no fallback flag"
            ),
        )
        if enforcer_out is not None:
            no_allowed = enforcer_out.reshape(self.batch).bool()
            self._miss(
                "unflagged",
                violated & ~no_allowed,
                lambda b: (
                    f"env {b}: {self.s.policy} action {int(actions[b])} violates "
                    f"{violations[b].tolist()} without the no-allowed flag"
                ),
            )
        for i, c in enumerate(self.constraints):
            got_s = self._get(nxt, c.state_key, ())
            got_v = self._get(nxt, c.violation_key, ())
            if got_s is None or got_v is None:
                self._miss(
                    "replay",
                    torch.ones(self.batch, dtype=torch.bool),
                    lambda b, c=c: f"next: no state or violation for {c.name}",
                )
                continue
            bad = (got_s != new_states[:, i]) | (got_v.bool() != violations[:, i])
            self._miss(
                "replay",
                bad,
                lambda b, c=c, got_s=got_s, got_v=got_v, i=i: (
                    f"next env {b}: {c.name} state/violation {int(got_s[b])}/{bool(got_v[b])}, "
                    f"replay {int(new_states[b, i])}/{bool(violations[b, i])}"
                ),
            )
        done = self._get(nxt, "done", ()).bool()
        unended = (violations & self.full).any(-1) & ~done
        self._miss(
            "replay", unended, lambda b: f"env {b}: a full-mode violation did not end the episode"
        )
        self.states = new_states
        self._check_mask(nxt, self.states, "next")


def _batch_of(env) -> int:
    return max(1, env.batch_size.numel())


def run(s: Scenario, result: Result | None = None, *, stack: Scenario | None = None) -> Result:
    """Run a scenario and check every step; errors are recorded, never raised.

    ``stack``, if given, is the scenario whose env is built and run, while
    ``s`` is the one checked (to show that the checks can fail).
    """
    result = Result() if result is None else result
    env = None
    try:
        torch.manual_seed(s.seed)
        gen = torch.Generator().manual_seed(s.seed)
        constraints = s.constraints()
        env = build(s if stack is None else stack)
        env.set_seed(s.seed)
        policy = make_policy(s, env, constraints)
        batch = _batch_of(env)
        checker = Checker(s, constraints, batch, result)
        td = env.reset()
        started = [True] * batch
        for _ in range(s.steps):
            masks, flags = checker.root(td, started)
            if policy is None:
                td = env.rand_action(td)
                enforcer_out = None
            else:
                td = policy(td)
                enforcer_out = td.get(NO_ALLOWED_KEY)
            action = td.get("action").clone()
            td, root = env.step_and_maybe_reset(td)
            checker.step(masks, flags, td, action, enforcer_out)
            done = td.get(("next", "done")).reshape(batch)
            reset = torch.rand(batch, generator=gen) < s.reset_prob
            if batch == 1 or not env.batch_size:
                if bool(reset.any()) and not bool(done.any()):
                    root = env.reset()
            elif bool((reset & ~done).any()):
                root.set("_reset", (reset & ~done).reshape(*env.batch_size, 1))
                root = env.reset(root)
            started = (done | reset).tolist()
            td = root
    except Exception as err:  # noqa: BLE001  (the harness reports, the test asserts)
        result.miss("error", f"{type(err).__name__}: {err}"[:400])
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass
    return result


def scenarios(seeds, **kw) -> Iterator[Scenario]:
    for seed in seeds:
        yield draw(seed, **kw)


def describe(s: Scenario) -> str:
    return (
        f"seed={s.seed} env={s.env}x{s.batch} "
        f"{'categorical' if s.categorical else 'one-hot'} monitors={s.patterns} "
        f"ActionMask={s.action_mask} policy={s.policy}"
        f"{'(' + str(s.lookahead) + ')' if s.policy == 'enforced' else ''} casts={s.casts} "
        f"reset_prob={s.reset_prob}"
    )
