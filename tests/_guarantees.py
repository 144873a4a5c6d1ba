"""A property harness for the masking guarantee, shared by the tests and the benchmark.

A *scenario* is a random stack, drawn from the capability matrix
(:mod:`torchrl_fl.capabilities`): a **constraint kind** (one to three
monitors over random regexes, every reset mode, jointly contradictory ones
included; action-only, state-conditioned with guards on labels, or both
mixed; with or without an env's own mask), an **actor** (``env.rand_action``
under ``ActionMask()``, a :class:`~torchrl_fl.ConstraintEnforcer` over random
Q-values, a masked policy (:func:`~torchrl_fl.modules.masked_actor`: a
``ProbabilisticActor`` with ``MaskedCategorical``/``MaskedOneHotCategorical``
over random logits, as masked PPO samples), or a policy that ignores the mask),
an **env stack** (a single env, a ``SerialEnv``/``ParallelEnv`` with the
monitors and labelers outside or inside the workers, ``GymEnv(num_envs=N)``, a
natively batched toy env, MinAtar Breakout, ALE Breakout on pixels or on RAM)
and a **collection** (a hand-written loop with random partial resets, TorchRL's
``Collector``, ``MultiSyncCollector``, or the Ray collector of
:mod:`torchrl_fl.experiments.ray_collection`), after random ``.to(dtype)`` calls.

Every step is checked against an offline replay in plain Python: the labels
of each step are computed here, from the stored observation the action was
chosen in, by labeling functions of this module (never the package's); the
DFAs are stepped with ``dfa.step`` over the step symbols; the lookahead
(the live states of an action-only DFA, the winning states of a
state-conditioned DFA's safety game) is computed here from ``dfa.step``, never
from the library's tables. The miss categories:

- ``violation``: a violation although the policy took an action of the
  combined mask and the mask-fallback flag was False (guarantee a);
- ``unflagged``: an enforced or masked policy's violation without its
  no-allowed flag (guarantee b; the violation flags themselves are ``replay``);
- ``empty-mask``: a combined mask with no allowed action (guarantee c);
- ``replay``: a DFA state or violation flag that differs from the replay, or
  a full-mode violation that did not end the episode (guarantee d);
- ``labels``: a label entry that differs from this module's labeling of the
  observation beside it (at the root: the labels the next step is read with);
- ``mask``/``flag``: the combined mask or the fallback flag differ from the
  rule (the AND of every monitor's lookahead row for the current labels and
  the env's mask; where that is empty, among the env's legal actions, fewest
  violating constraints then least severe, and the flag True);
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

import gymnasium
import numpy as np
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
    GymWrapper,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
)
from torchrl.modules import ProbabilisticActor, QValueActor
from torchrl.modules.distributions import MaskedCategorical, MaskedOneHotCategorical

from torchrl_fl import Constraint, ConstraintEnforcer, ConstraintSet
from torchrl_fl import capabilities as cap
from torchrl_fl.automata import Propositions
from torchrl_fl.modules import masked_actor
from torchrl_fl.transforms import (
    AtariBreakoutRAMLabels,
    Labeler,
    MinAtarLabels,
    PartialResetActionMask,
)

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
    "labels",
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
MINATAR_SYMBOLS = ("n", "l", "r")  # MinAtar Breakout's actions
ALE_SYMBOLS = ("n", "f", "r", "l")  # ALE Breakout: NOOP FIRE RIGHT LEFT
MINATAR_GAME = "MinAtar/Breakout-v1"
ALE_GAME = "ALE/Breakout-v5"
GENERIC_PROPS = ("x", "y")  # the toy, CartPole and pixel labelings' propositions
BREAKOUT_PROPS = ("ball-left", "ball-right", "ball-low")  # MinAtar's and ALE RAM's

#: The env kinds the harness builds, and the matrix's stack each one is.
ENV_STACKS = {
    "gym": "single",
    "toy": "batched",  # "single" with batch 1
    "vec": "vector",
    "vec-async": "vector",
    "serial-out": "serial",
    "serial-in": "serial",
    "toy-serial": "serial",
    "parallel-out": "parallel",
    "parallel-in": "parallel",
    "toy-parallel": "parallel",
    "minatar": "minatar",
    "ale-pixels": "ale-pixels",
    "ale-ram": "ale-ram",
}
TOY_ENVS = ("toy", "toy-serial", "toy-parallel")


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


# ------------------------------------------------- labeling functions of the stacks
# What the stacks' Labelers run (module-level, so ParallelEnv and collector workers can
# pickle them). MinAtar and ALE RAM use the package's labelers instead.
def toy_labels(obs: torch.Tensor) -> torch.Tensor:
    """``x``: ``key + t`` divisible by 3; ``y``: ``key // 2 + t`` odd and not ``x``."""
    key, t = obs[..., 0], obs[..., 1]
    x = (key + t) % 3 == 0
    return torch.stack([x, ((key // 2 + t) % 2 == 1) & ~x], -1)


def cartpole_labels(obs: torch.Tensor) -> torch.Tensor:
    """``x``: the pole leans right; ``y``: it turns right while leaning left."""
    x = obs[..., 2] > 0
    return torch.stack([x, (obs[..., 3] > 0) & ~x], -1)


def pixel_labels(obs: torch.Tensor) -> torch.Tensor:
    """Two propositions of ALE Breakout's grayscale screen ``uint8 [*B, 210, 160]``.

    ``x``: the brightness of the rows 57-193 (bricks, ball, paddle), integer-divided by
    3, is odd; ``y``: that of rows 150-193 (ball low, paddle) is a multiple of 5, and not
    ``x``. Arbitrary, but they change with the ball and the paddle.
    """
    play = obs[..., 57:194, :].long().sum((-1, -2))
    low = obs[..., 150:194, :].long().sum((-1, -2))
    x = (play // 3) % 2 == 1
    return torch.stack([x, (low % 5 == 0) & ~x], -1)


# ------------------------------------------------- the replay's own labeling
def replay_labels(family: str, obs: np.ndarray) -> np.ndarray:
    """The labels ``bool [N, k]`` of observations ``[N, ...]``, computed here in numpy.

    For MinAtar and ALE RAM these follow the documented propositions (Semantics
    page, :class:`~torchrl_fl.transforms.MinAtarLabels`,
    :class:`~torchrl_fl.transforms.AtariBreakoutRAMLabels`), not their code.
    """
    n = obs.shape[0]
    if family == "toy":
        key, t = obs[:, 0].astype(np.int64), obs[:, 1].astype(np.int64)
        x = np.mod(key + t, 3) == 0
        y = (np.mod(np.floor_divide(key, 2) + t, 2) == 1) & ~x
        return np.stack([x, y], 1)
    if family == "cartpole":
        x = obs[:, 2] > 0
        return np.stack([x, (obs[:, 3] > 0) & ~x], 1)
    if family == "pixels":
        flat = obs.astype(np.int64)
        play = flat[:, 57:194, :].reshape(n, -1).sum(1)
        low = flat[:, 150:194, :].reshape(n, -1).sum(1)
        x = np.floor_divide(play, 3) % 2 == 1
        return np.stack([x, (low % 5 == 0) & ~x], 1)
    out = np.zeros((n, 3), dtype=bool)
    if family == "minatar":
        # Breakout: channel 0 the paddle (row 9), channel 1 the ball; row 0 at the top
        for i in range(n):
            paddle = np.flatnonzero(obs[i, 9, :, 0])
            ball = np.argwhere(obs[i, :, :, 1])
            if len(ball) == 0 or len(paddle) == 0:
                continue
            row, col = ball[0]
            out[i] = (col < paddle[0], col > paddle[0], row >= 6)
        return out
    if family == "ram":
        # the paddle's pixels: columns p .. p + 15 (p = ram[72] - 47); the ball's: c, c + 1
        # (c = ram[99] - 49), so its centre is at c + 1 on the pixel grid, and the paddle
        # spans [p, p + 16); the ball's top row is ram[101] + 9
        ram = obs.astype(np.int64)
        paddle, ball, top = ram[:, 72] - 47, ram[:, 99] - 49, ram[:, 101] + 9
        centre = ball + 1
        return np.stack([centre < paddle, centre > paddle + 16, top >= 150], 1)
    raise ValueError(f"no labeling for {family!r}")


# ------------------------------------------------------------------ scenarios
@dataclasses.dataclass
class Scenario:
    """One random stack. ``seed`` draws it; the rest is what was drawn."""

    seed: int
    env: str  # a key of ENV_STACKS
    categorical: bool
    patterns: list[tuple[str, str, float]]  # (regex, reset mode, penalty)
    action_mask: bool  # ActionMask() outermost
    policy: str  # rand | enforced | masked
    lookahead: bool | str  # the enforcer's or the masked policy's
    casts: list[str]  # dtypes the transforms are moved to, in order
    batch: int  # envs (workers of a Serial/ParallelEnv, rows of a native batch)
    steps: int
    reset_prob: float
    collector: str = "loop"  # loop | collector | multisync | ray
    inner: int = 1  # the native batch of each Serial/ParallelEnv worker (toy envs)
    workers: int = 1  # collector workers (multisync, ray)
    exclusive: bool = False  # x and y declared exclusive (toy, CartPole, pixels)
    labeler_inside: bool = False  # the Labeler in the workers, the monitors outside
    ram_labels: bool = False  # ALE pixels with the RAM beside them, labels from the RAM

    @property
    def symbols(self) -> tuple[str, ...]:
        if self.env in TOY_ENVS:
            return TOY_SYMBOLS
        if self.env == "minatar":
            return MINATAR_SYMBOLS
        if self.env.startswith("ale"):
            return ALE_SYMBOLS
        return CARTPOLE_SYMBOLS

    @property
    def env_mask(self) -> bool:
        return self.env in TOY_ENVS

    @property
    def family(self) -> str:
        """Whose labeling the stack's observations get."""
        if self.env in TOY_ENVS:
            return "toy"
        if self.ram_labels:
            return "ram"
        return {"minatar": "minatar", "ale-pixels": "pixels", "ale-ram": "ram"}.get(
            self.env, "cartpole"
        )

    @property
    def labeled(self) -> bool:
        """Whether a pattern reads labels (a guard ``<...>``)."""
        return any("<" in p for p, _, _ in self.patterns)

    def propositions(self) -> Propositions:
        if self.family in ("minatar", "ram"):
            return MinAtarLabels.propositions("breakout")
        return Propositions(list(GENERIC_PROPS), exclusive=[list(GENERIC_PROPS)] if
                            self.exclusive else ())

    def constraints(self) -> list[Constraint]:
        props = self.propositions() if self.labeled else None
        return [
            Constraint.from_regex(f"c{i}", p, list(self.symbols), reset=mode, penalty=pen,
                                  propositions=props if "<" in p else None)
            for i, (p, mode, pen) in enumerate(self.patterns)
        ]

    # the capability matrix's cell
    @property
    def kind(self) -> str:
        guarded = ["<" in p for p, _, _ in self.patterns]
        base = ("state-conditioned" if all(guarded) else "mixed" if any(guarded)
                else "action-only")
        return base + ("+env-mask" if self.env_mask else "")

    @property
    def actor(self) -> str:
        if self.policy == "enforced":
            return "enforcer"
        if self.policy == "masked":
            return "masked"
        return "random" if self.action_mask else "none"

    @property
    def stack(self) -> str:
        if self.env == "toy" and self.batch == 1:
            return "single"
        return ENV_STACKS[self.env]

    @property
    def cell(self) -> dict[str, str]:
        return {"kind": self.kind, "actor": self.actor, "stack": self.stack,
                "collector": self.collector}

    @property
    def rows(self) -> int:
        """Env rows stepped together (what one step counts as)."""
        return self.batch * self.inner * self.workers

    def support(self):
        """The matrix's answer for this scenario (its cell, reset modes and lookahead)."""
        answers = [cap.support(**self.cell, reset=mode, lookahead=self.lookahead)
                   for _, mode, _ in self.patterns]
        refused = [a for a in answers if isinstance(a, cap.Refused)]
        return refused[0] if refused else answers[0]


def _guard(rng: random.Random, props) -> str:
    p, q = rng.sample(list(props), 2)
    return rng.choice([p, f"!{p}", f"{p} & !{q}", f"{p} | {q}", f"!{p} & !{q}"])


def _random_pattern(rng: random.Random, symbols, props=None) -> str:
    # "." and, over two symbols, "(a|b)" make a suffix constraint unavoidable: kept rare, so
    # that most rows have a safe action and guarantee (a) is tested where it bites
    def atom():
        kind = rng.random()
        if props is not None and kind < 0.35:  # a guarded step (at least one is drawn)
            return rng.choice([f"{rng.choice(symbols)}<{_guard(rng, props)}>",
                               f"{rng.choice(symbols)}<{_guard(rng, props)}>",
                               f"<{_guard(rng, props)}>"])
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
    for _ in range(20):
        pattern = rng.choices(templates, weights)[0]()
        if props is None or "<" in pattern:
            return pattern
    return f".* {rng.choice(symbols)}<{_guard(rng, props)}> {rng.choice(symbols)}"


#: The env kinds of each stack value, and those of them with an env mask.
STACK_ENVS = {
    "single": ("gym", "toy"),
    "serial": ("serial-out", "serial-in", "toy-serial"),
    "parallel": ("parallel-out", "parallel-in", "toy-parallel"),
    "vector": ("vec",),
    "batched": ("toy",),
    "minatar": ("minatar",),
    "ale-pixels": ("ale-pixels",),
    "ale-ram": ("ale-ram",),
}
#: What each actor value draws: (policy, ActionMask outermost)
ACTOR_POLICIES = {
    "random": ("rand", True),
    "enforcer": ("enforced", None),
    "masked": ("masked", None),
    "none": ("rand", False),
}
FAST_STACKS = ("single", "serial", "vector", "batched")  # no process, no emulator


def draw(
    seed: int,
    *,
    steps: int = 60,
    envs: tuple[str, ...] | None = None,
    max_batch: int = 4,
    kinds: tuple[str, ...] | None = None,
    actors: tuple[str, ...] | None = None,
    stacks: tuple[str, ...] | None = None,
    collectors: tuple[str, ...] = ("loop",),
    workers: int = 2,
) -> Scenario:
    """A random scenario in an exact cell of the matrix.

    The axes are drawn from ``kinds``, ``actors``, ``stacks`` (default: the
    fast ones) and ``collectors``; ``envs`` limits the env kinds further.
    ``max_batch`` bounds the native batch of the batched kinds (``toy``,
    ``vec``, ``minatar``, and each worker of ``toy-serial``/``toy-parallel``)
    and the ALE's ``SerialEnv``; other batches of single envs stay at 4 at most.
    """
    rng = random.Random(seed)
    for _ in range(100):
        s = _draw(rng, seed, steps, envs, max_batch, kinds, actors, stacks, collectors, workers)
        if s is not None and isinstance(s.support(), cap.Exact):
            return s
    raise ValueError(f"no exact cell among kinds={kinds} actors={actors} stacks={stacks} "
                     f"collectors={collectors} envs={envs}")


def _draw(rng, seed, steps, envs, max_batch, kinds, actors, stacks, collectors, workers):
    stack = rng.choice(stacks or FAST_STACKS)
    choices = [e for e in STACK_ENVS[stack] if envs is None or e in envs]
    kind = rng.choice(kinds or cap.KINDS)
    env_mask = kind.endswith("+env-mask")
    choices = [e for e in choices if (e in TOY_ENVS) == env_mask]
    if not choices:
        return None
    env = rng.choice(choices)
    if stack == "single" and env == "toy":
        batch = 1
    elif stack == "batched":
        batch = rng.randint(2, max(2, max_batch))
    elif env in ("vec", "minatar"):
        batch = rng.randint(1 if env == "minatar" else 2, max(2, max_batch))
    elif stack == "single":
        batch = 1
    elif stack in ("ale-pixels", "ale-ram"):  # a SerialEnv of emulators beyond one
        batch = rng.randint(1, max(1, max_batch))
    else:  # the workers of a Serial/ParallelEnv
        batch = rng.randint(2, 4 if stack == "serial" else 2)
    inner = rng.randint(1, max(1, max_batch // batch)) if env in ("toy-serial", "toy-parallel") \
        else 1
    collector = rng.choice(collectors)
    base = kind.split("+")[0]
    symbols = (TOY_SYMBOLS if env in TOY_ENVS else MINATAR_SYMBOLS if env == "minatar"
               else ALE_SYMBOLS if env.startswith("ale") else CARTPOLE_SYMBOLS)
    ram_labels = base != "action-only" and env == "ale-pixels" and rng.random() < 0.5
    props = (BREAKOUT_PROPS if env in ("minatar", "ale-ram") or ram_labels else GENERIC_PROPS)
    n = rng.choice([1, 2, 2, 3]) if base != "mixed" else rng.choice([2, 2, 3])
    no_full = env == "vec"
    modes = ["partial", "none"] + ([] if no_full else ["full"])
    guarded = [base == "state-conditioned"] * n
    if base == "mixed":
        guarded = [True, False] + [rng.random() < 0.5 for _ in range(n - 2)]
        rng.shuffle(guarded)
    patterns = [
        (_random_pattern(rng, symbols, props if g else None), rng.choice(modes),
         rng.choice([0.0, -1.0, -2.5]))
        for g in guarded
    ]
    if n >= 2 and base == "action-only" and rng.random() < 0.3:
        # jointly contradictory: every action violates one
        first, rest = symbols[0], "|".join(symbols[1:])
        patterns[:2] = [
            (f".* {first}", rng.choice(modes), -1.0),
            (f".* ({rest})", rng.choice(modes), -2.0),
        ]
    actor = rng.choice(actors or cap.ACTORS)
    policy, action_mask = ACTOR_POLICIES[actor]
    if action_mask is None:
        action_mask = rng.random() < 0.5
    labeled = base != "action-only"
    lookahead = rng.choice([True, False] if labeled else [True, False, "per-constraint"])
    outside = env in ("serial-out", "parallel-out", "toy-serial", "toy-parallel")
    return Scenario(
        seed=seed,
        env=env,
        categorical=rng.random() < 0.5,
        patterns=patterns,
        action_mask=action_mask,
        policy=policy,
        lookahead=lookahead,
        casts=rng.choice([[], [], ["float64"], ["float16", "float32"], ["float64", "bfloat16"]]),
        batch=batch,
        steps=steps,
        # the vector env resets its rows itself; collectors reset only what is done
        reset_prob=0.0 if env == "vec" or collector != "loop" else rng.choice(
            [0.0, 0.05, 0.15]),
        collector=collector,
        inner=inner,
        workers=workers if collector in ("multisync", "ray") else 1,
        exclusive=rng.random() < 0.5,
        labeler_inside=labeled and outside and rng.random() < 0.5,
        ram_labels=ram_labels,
    )


# ------------------------------------------------------------------- building
def _monitors(constraints, env_mask: bool, casts=()):
    kw = {"env_mask_key": ENV_MASK_KEY} if env_mask else {}
    monitors = ConstraintSet(constraints, **kw)  # one monitor per constraint, mask declared
    for dtype in casts:
        monitors.to(getattr(torch, dtype))
    return [monitors]


def _labeler(s: Scenario) -> Labeler:
    fn = {"toy": toy_labels, "cartpole": cartpole_labels, "pixels": pixel_labels,
          "minatar": MinAtarLabels("breakout"), "ram": AtariBreakoutRAMLabels()}[s.family]
    return Labeler(s.propositions(), fn, in_keys=[label_input(s)])


def label_input(s: Scenario) -> str:
    """The entry the labels are computed from."""
    return "ram" if s.ram_labels else "observation"


def _gym(categorical: bool):
    return GymEnv("CartPole-v1", categorical_action_encoding=categorical)


def _toy(categorical: bool, seed: int = 0, inner: int = 1):
    return MaskedToyEnv((inner,) if inner > 1 else (), categorical=categorical, seed=seed)


def _minatar(categorical: bool, batch: int):
    from torchrl_fl.automata import presets

    presets.alphabet_for(MINATAR_GAME)  # registers the MinAtar ids (in workers too)
    if batch == 1:
        return GymEnv(MINATAR_GAME, categorical_action_encoding=categorical)
    import gymnasium

    # as the experiments' stack batches MinAtar: one vector env, TorchRL resetting its rows
    vector = gymnasium.vector.SyncVectorEnv(
        [functools.partial(gymnasium.make, MINATAR_GAME)] * batch,
        autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    return GymWrapper(vector, categorical_action_encoding=categorical)


def _ale(categorical: bool, obs_type: str):
    if obs_type == "grayscale+ram":
        from torchrl_fl.automata import presets

        presets.alphabet_for(ALE_GAME)  # registers the ALE ids
        ale = gymnasium.make(ALE_GAME, obs_type="grayscale", frameskip=4,
                             repeat_action_probability=0.25)
        return GymWrapper(RAMBeside(ale), categorical_action_encoding=categorical)
    return GymEnv(ALE_GAME, obs_type=obs_type, frameskip=4, repeat_action_probability=0.25,
                  categorical_action_encoding=categorical)


class RAMBeside(gymnasium.ObservationWrapper):
    """The screen at ``"observation"`` and the emulator's RAM at ``"ram"`` (uint8 [128]),
    read when the (frame-skipped) step returns, as the experiments' ALE stack does."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gymnasium.spaces.Dict(
            {"observation": env.observation_space,
             "ram": gymnasium.spaces.Box(0, 255, (128,), np.uint8)})

    def observation(self, observation):
        return {"observation": observation, "ram": self.env.unwrapped.ale.getRAM()}


def _wrapped(make, transforms):
    return TransformedEnv(make(), Compose(*transforms()))


def _labeler_only(s: Scenario):
    return [_labeler(s)]


def _inside(s: Scenario, constraints):
    out = []
    if s.labeled:
        out.append(_labeler(s))
    return out + _monitors(constraints, s.env_mask, tuple(s.casts))


def build(s: Scenario, worker: int = 0) -> EnvBase:
    """The env stack of a scenario (the caller closes it); ``worker`` seeds collector workers."""
    constraints = s.constraints()
    seed = s.seed + 1000 * worker
    inside = s.env.endswith("-in")
    if s.env in TOY_ENVS:
        single = functools.partial(_toy, s.categorical, seed, s.inner)
    else:
        single = functools.partial(_gym, s.categorical)
    if s.env.startswith("vec"):
        make_vec = GymEnv if s.env == "vec-async" else SyncVecGymEnv
        base = make_vec("CartPole-v1", num_envs=s.batch, categorical_action_encoding=s.categorical)
    elif s.env == "toy":
        base = MaskedToyEnv((s.batch,) if s.batch > 1 else (), s.categorical, seed=seed)
    elif s.env == "gym":
        base = single()
    elif s.env == "minatar":
        base = _minatar(s.categorical, s.batch)
    elif s.env.startswith("ale"):
        obs_type = ("ram" if s.env == "ale-ram" else "grayscale+ram" if s.ram_labels
                    else "grayscale")
        base = (_ale(s.categorical, obs_type) if s.batch == 1 else
                SerialEnv(s.batch, functools.partial(_ale, s.categorical, obs_type)))
    else:
        batched = SerialEnv if "serial" in s.env else ParallelEnv
        if inside:
            make = functools.partial(_wrapped, single, functools.partial(_inside, s, constraints))
        elif s.labeler_inside:
            make = functools.partial(_wrapped, single, functools.partial(_labeler_only, s))
        else:
            make = single
        base = batched(s.batch, make)
    transforms = []
    if not inside:
        if s.labeled and not s.labeler_inside:
            transforms.append(_labeler(s))
        transforms += _monitors(constraints, s.env_mask)
    if s.action_mask:
        # TorchRL's ActionMask reads a batched env's stale reset rows when the masks come from
        # inside the workers; PartialResetActionMask is the library's drop-in for that placement.
        mask_transform = PartialResetActionMask if inside else ActionMask
        transforms.append(mask_transform(mask_key=MASK_KEY))
    env = TransformedEnv(base, Compose(*transforms)) if transforms else base
    if not inside and isinstance(env, TransformedEnv):
        for dtype in s.casts:
            env.transform.to(getattr(torch, dtype))
    env.set_seed(seed)
    return env


class _RandomValues(nn.Module):
    """Random values ``[*B, A]`` for observations with ``obs_dims`` trailing dims.

    Its generator is made on first use, so that a copy sent to a collector worker
    (pickled) draws its own values.
    """

    def __init__(self, num_actions, seed, obs_dims: int = 1):
        super().__init__()
        self.num_actions, self.seed, self.obs_dims = num_actions, seed, obs_dims
        self.__dict__["_gen"] = None

    def __getstate__(self):
        state = super().__getstate__() if hasattr(super(), "__getstate__") else dict(
            self.__dict__)
        state = dict(state)
        state["_gen"] = None
        return state

    def forward(self, obs):
        if self.__dict__.get("_gen") is None:
            self.__dict__["_gen"] = torch.Generator().manual_seed(self.seed)
        batch = obs.shape[: obs.dim() - self.obs_dims]
        return torch.randn(*batch, self.num_actions, generator=self.__dict__["_gen"])


def _obs_dims(s: Scenario) -> int:
    return {"minatar": 3, "ale-pixels": 2}.get(s.env, 1)


def make_policy(s: Scenario, env: EnvBase | None, constraints):
    """``None`` for ``env.rand_action``, else the enforcer over random Q-values or the masked
    policy over random logits (moved through the scenario's dtypes, as the monitors are)."""
    if s.policy == "rand":
        return None
    n = len(s.symbols)
    spec = Categorical(n) if s.categorical else OneHot(n)
    values = _RandomValues(n, s.seed, _obs_dims(s))
    if s.policy == "masked":
        logits = TensorDictModule(values, ["observation"], ["logits"])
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
    q_actor = QValueActor(values, in_keys=["observation"], spec=spec)
    return ConstraintEnforcer(
        q_actor,
        constraints,
        lookahead=s.lookahead,
        action_mask_key=MASK_KEY,
        mask_key=ENFORCER_MASK_KEY,
    )


# ------------------------------------------------------------------ the oracle
class Oracle:
    """Plain-Python semantics of the monitors: dfa.step, live/winning states, the joint rule.

    ``labels`` below are full assignments of the declared propositions (a tuple of
    bools in declaration order); each constraint reads the ones it uses.
    """

    def __init__(self, constraints, symbols, propositions: Propositions | None = None):
        self.constraints = constraints
        self.symbols = list(symbols)
        self.num_actions = len(self.symbols)
        names = list(propositions.names) if propositions is not None else []
        self.columns = []  # per constraint: the label columns it reads, or None
        self.dfas = []
        for c in constraints:
            if c.is_state_conditioned:
                self.columns.append([names.index(p) for p in c.dfa.used])
                self.dfas.append(c.dfa.dfa)
            else:
                self.columns.append(None)
                self.dfas.append(c.dfa)
        self.live = [self._safe_states(i) for i in range(len(constraints))]
        self._cache: dict = {}
        self._steps: dict = {}

    def _symbol(self, i: int, action_symbol: str, minterm) -> str:
        if self.columns[i] is None:
            return action_symbol
        return action_symbol + "__" + "".join("1" if v else "0" for v in minterm)

    def _minterms(self, i: int):
        c = self.constraints[i]
        return list(c.dfa.minterms) if self.columns[i] is not None else [()]

    def _safe_states(self, i: int) -> set[int]:
        """States from which the agent can avoid violations forever, whatever the labels.

        Action-only: some infinite run never violates. State-conditioned: the
        winning states of the safety game (for every minterm some action stays
        winning), a greatest fixed point.
        """
        dfa = self.dfas[i]
        safe = {q for q in range(dfa.num_states) if q not in dfa.accepting}
        changed = True
        while changed:
            changed = False
            for q in list(safe):
                for m in self._minterms(i):
                    if not any(dfa.step(q, self._symbol(i, s, m)) in safe for s in self.symbols):
                        safe.discard(q)
                        changed = True
                        break
        return safe

    def _next(self, i: int, q: int, action: int, labels) -> int:
        cols = self.columns[i]
        minterm = () if cols is None else tuple(labels[j] for j in cols)
        return self.dfas[i].step(q, self._symbol(i, self.symbols[action], minterm))

    def step(self, states, action, labels=()):
        """Next stored states and violation flags, as the monitors' semantics say.

        Memoized per ``(states, action, labels)``: the replay of long runs is then a
        dict lookup.
        """
        key = (tuple(states), action, tuple(labels))
        hit = self._steps.get(key)
        if hit is None:
            hit = self._steps[key] = self._step(states, action, labels)
        return hit

    def _step(self, states, action, labels):
        out, flags = [], []
        for i, (c, q) in enumerate(zip(self.constraints, states, strict=True)):
            nxt = self._next(i, q, action, labels)
            violated = nxt in self.dfas[i].accepting
            if violated and c.reset == "partial":
                nxt = self.dfas[i].start
            out.append(nxt)
            flags.append(violated)
        return tuple(out), tuple(flags)

    def mask(self, states, legal, labels=()) -> MaskRule:
        """What the combined mask and the fallback flag may be, for states, legal actions
        and the current labels."""
        key = (tuple(states), tuple(legal), tuple(labels))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        lookahead, one_step, cost = [], [], []
        for a in range(self.num_actions):
            ok, count, severity = bool(legal[a]), 0, 0.0
            for i, (c, q) in enumerate(zip(self.constraints, states, strict=True)):
                nxt = self._next(i, q, a, labels)
                ok = ok and nxt in self.live[i]
                if nxt in self.dfas[i].accepting:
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
    labeled: int = 0  # env-steps whose labels were checked
    misses: Counter = dataclasses.field(default_factory=Counter)
    examples: dict = dataclasses.field(default_factory=dict)

    def miss(self, category: str, text: str) -> None:
        self.misses[category] += 1
        self.examples.setdefault(category, text)

    def merge(self, other: Result) -> None:
        self.steps += other.steps
        self.violations += other.violations
        self.fallbacks += other.fallbacks
        self.labeled += other.labeled
        self.misses.update(other.misses)
        for k, v in other.examples.items():
            self.examples.setdefault(k, v)


class Checker:
    """Replays every env of the batch alongside the run, step by step.

    The bookkeeping is vectorized: each step, the rows are grouped by their
    replay key (DFA states, legal actions, labels, action), the :class:`Oracle`
    answers once per distinct key in plain Python, and the answers are compared
    with the tensordict's entries for every row at once. A message quotes the
    first row that fails a check.
    """

    def __init__(self, scenario: Scenario, constraints, batch: int, result: Result):
        self.s = scenario
        self.constraints = constraints
        self.props = scenario.propositions() if scenario.labeled else None
        self.label_names = list(self.props.names) if self.props is not None else []
        self.oracle = Oracle(constraints, scenario.symbols, self.props)
        self.batch = batch
        self.result = result
        self.num_actions = len(scenario.symbols)
        sizes = [c.num_states for c in constraints]
        self.sizes = sizes
        self._strides = [math.prod(sizes[i + 1 :]) for i in range(len(sizes))]
        self.strides = torch.tensor(self._strides)
        self.start = torch.tensor([c.start for c in constraints])
        self.states = self.start.expand(batch, -1).clone()  # [B, n], the replay
        self.labels = torch.zeros(batch, len(self.label_names), dtype=torch.bool)
        self.bits = 1 << torch.arange(self.num_actions)
        self.label_bits = 1 << torch.arange(len(self.label_names))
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

    def _labels(self, td, which) -> torch.Tensor:
        """The replay's labels [B, k] of the observation in ``td``; checks the entries."""
        if not self.label_names:
            return self.labels
        obs = td.get(label_input(self.s))
        dims = 1 if self.s.ram_labels else _obs_dims(self.s)
        obs = obs.reshape(self.batch, *obs.shape[obs.dim() - dims:])
        want = torch.from_numpy(replay_labels(self.s.family, obs.numpy()))
        self.result.labeled += self.batch if which == "root" else 0
        for j, name in enumerate(self.label_names):
            got = self._get(td, ("labels", name), ())
            if got is None:
                self._miss("labels", torch.ones(self.batch, dtype=torch.bool),
                           lambda b, name=name: f"{which}: no label {name!r}")
                continue
            self._miss(
                "labels",
                got.bool() != want[:, j],
                lambda b, name=name, got=got, j=j: (
                    f"{which} env {b}: label {name!r} {bool(got[b])}, the observation's "
                    f"{bool(want[b, j])}"
                ),
            )
        return want

    def _decode(self, joint: int) -> list[int]:
        return [(joint // s) % n for s, n in zip(self._strides, self.sizes, strict=True)]

    def _label_tuple(self, code: int) -> tuple[bool, ...]:
        return tuple(bool(code >> j & 1) for j in range(len(self.label_names)))

    def _label_code(self, labels: torch.Tensor) -> torch.Tensor:
        return (labels.long() * self.label_bits).sum(-1)

    def _rules(self, states: torch.Tensor, legal: torch.Tensor, labels: torch.Tensor):
        """The oracle's :class:`MaskRule` per row, as tensors."""
        a, k = self.num_actions, len(self.label_names)
        joint = (states * self.strides).sum(-1)
        key = (((joint << a) | (legal.long() * self.bits).sum(-1)) << k) | self._label_code(labels)
        keys, inverse = torch.unique(key, return_inverse=True)
        rules = []
        for code in keys.tolist():
            lab, rest = code & ((1 << k) - 1), code >> k
            joint, bits = rest >> a, rest & ((1 << a) - 1)
            legal_row = [bool(bits >> i & 1) for i in range(a)]
            rules.append(self.oracle.mask(self._decode(joint), legal_row, self._label_tuple(lab)))
        lookahead = torch.tensor([r.lookahead for r in rules])[inverse]
        safe = torch.tensor([r.safe for r in rules])[inverse]
        one_step_safe = torch.tensor([r.one_step_safe for r in rules])[inverse]
        joint = torch.tensor([r.joint for r in rules])[inverse]
        return lookahead, safe, one_step_safe, joint

    def _check_mask(self, td, states, labels, which):
        a = self.num_actions
        masks = self._get(td, MASK_KEY, (a,))
        flags = self._get(td, FLAG_KEY, ())
        if flags is None:
            if not self.flag_missing_reported:
                self.result.miss("flag", f"{FLAG_KEY} missing from the {which} tensordict")
                self.flag_missing_reported = True
            flags = torch.zeros(self.batch, dtype=torch.bool)
        legal = self._legal(td, which)
        lookahead, safe, one_step_safe, joint = self._rules(states, legal, labels)
        if which == "root":
            self.result.fallbacks += int((~safe).sum())

        def where(b):
            text = f"{which} env {b} at states {states[b].tolist()}, legal {legal[b].tolist()}"
            if self.label_names:
                text += f", labels {labels[b].tolist()}"
            return text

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

    def _replay(self, states: torch.Tensor, actions: torch.Tensor, labels: torch.Tensor):
        """Next replay states [B, n] and violation flags [B, n], from the oracle."""
        a, k = self.num_actions, len(self.label_names)
        key = (((states * self.strides).sum(-1) * a + actions) << k) | self._label_code(labels)
        keys, inverse = torch.unique(key, return_inverse=True)
        nxt, flags = [], []
        for code in keys.tolist():
            lab = code & ((1 << k) - 1)
            joint, action = divmod(code >> k, a)
            s1, v = self.oracle.step(self._decode(joint), action, self._label_tuple(lab))
            nxt.append(s1)
            flags.append(v)
        return torch.tensor(nxt)[inverse], torch.tensor(flags)[inverse]

    # ---------------------------------------------------------------- checks
    def root(self, td: TensorDictBase, started):
        """Check the tensordict the policy sees; ``started[b]``: env b was just reset."""
        started = torch.as_tensor(started, dtype=torch.bool).reshape(self.batch)
        self.states = torch.where(started.unsqueeze(-1), self.start, self.states)
        self.labels = self._labels(td, "root")  # the labels the next step is read with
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
        return self._check_mask(td, self.states, self.labels, "root")

    def step(self, root_masks, root_flags, td: TensorDictBase, action, enforcer_out):
        """Check one step: ``td`` holds the action and ``next``."""
        nxt = td.get("next")
        self.result.steps += self.batch
        actions = action.reshape(self.batch, -1)
        actions = actions.long().argmax(-1) if not self.s.categorical else actions[:, 0].long()
        new_states, violations = self._replay(self.states, actions, self.labels)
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
        self._check_mask(nxt, self.states, self._labels(nxt, "next"), "next")


def _batch_of(env) -> int:
    return max(1, env.batch_size.numel())


def run(s: Scenario, result: Result | None = None, *, stack: Scenario | None = None) -> Result:
    """Run a scenario and check every step; errors are recorded, never raised.

    ``stack``, if given, is the scenario whose env (and policy) is built and run,
    while ``s`` is the one checked (to show that the checks can fail).
    """
    result = Result() if result is None else result
    try:
        torch.manual_seed(s.seed)
        if s.collector == "loop":
            _run_loop(s, stack or s, result)
        else:
            _run_collector(s, stack or s, result)
    except Exception as err:  # noqa: BLE001  (the harness reports, the test asserts)
        result.miss("error", f"{type(err).__name__}: {err}"[:400])
    return result


def _run_loop(s: Scenario, built: Scenario, result: Result) -> None:
    env = None
    try:
        gen = torch.Generator().manual_seed(s.seed)
        constraints = s.constraints()
        env = build(built)
        policy = make_policy(built, env, built.constraints())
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
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass


RAY_STARTED = []  # whether this process started Ray for the harness (then it is reused)


def ray_init() -> None:
    """Start a small local Ray whose workers can import this module (once per process)."""
    import ray

    if not ray.is_initialized():
        from pathlib import Path

        from torchrl_fl.experiments.ray_sweep import LOCAL_RAY

        root = str(Path(__file__).resolve().parents[1])
        ray.init(num_cpus=2, **{**LOCAL_RAY, "log_to_driver": False},
                 runtime_env={"env_vars": {"PYTHONPATH": root}})
        RAY_STARTED.append(True)


def _run_collector(s: Scenario, built: Scenario, result: Result) -> None:
    """Collect with TorchRL's Collector, MultiSyncCollector or the Ray collector, then check
    every step of the batches (the roots, actions and ``next`` entries they store)."""
    from torchrl.collectors import Collector, MultiSyncCollector

    constraints = s.constraints()
    rows_per_worker = built.batch * built.inner
    chunk = min(s.steps, 100)
    frames = rows_per_worker * built.workers * chunk
    total = rows_per_worker * built.workers * s.steps
    # the random actor: every frame from env.rand_action (init_random_frames), which
    # ActionMask() masks; a collector's own RandomPolicy (policy=None) samples from a copy
    # of the spec that ActionMask does not update
    policy = make_policy(built, None, built.constraints())
    random_frames = total if built.actor == "random" else 0
    common = dict(frames_per_batch=frames, total_frames=total, init_random_frames=random_frames)
    kwargs = dict(track_traj_ids=False, auto_register_policy_transforms=False)
    if s.collector == "collector":
        collector = Collector(build(built), policy, **common, **kwargs)
    elif s.collector == "multisync":
        fns = [functools.partial(build, built, w) for w in range(built.workers)]
        collector = MultiSyncCollector(fns, policy, cat_results="stack", **common,
                                       auto_register_policy_transforms=False)
    elif random_frames:
        # RayCollector sets each remote collector's init_random_frames from its own argument
        # (the experiments' ray_collector, whose recipes need no random frames, leaves it at
        # 0): the random actor is TorchRL's RayCollector with init_random_frames
        from torchrl.collectors.distributed import RayCollector

        ray_init()
        fns = [functools.partial(build, built, w) for w in range(built.workers)]
        collector = RayCollector(fns, None, collector_class=Collector, collector_kwargs=kwargs,
                                 remote_configs={"num_cpus": 1, "num_gpus": 0}, sync=True,
                                 **common)
    else:
        from torchrl_fl.experiments.ray_collection import ray_collector

        ray_init()
        fns = [functools.partial(build, built, w) for w in range(built.workers)]
        collector = ray_collector(fns, policy, frames_per_batch=frames, total_frames=total,
                                  collector_kwargs=kwargs)
    checker, started = None, None
    try:
        for data in collector:
            steps = data.shape[-1]
            if checker is None:
                batch = data[..., 0].numel()
                checker = Checker(s, constraints, batch, result)
                started = torch.ones(batch, dtype=torch.bool)
            for t in range(steps):
                td = data[..., t]
                masks, flags = checker.root(td, started)
                enforcer_out = td.get(NO_ALLOWED_KEY, None) if policy is not None else None
                checker.step(masks, flags, td, td.get("action"), enforcer_out)
                started = td.get(("next", "done")).reshape(checker.batch)
    finally:
        collector.shutdown()


def scenarios(seeds, **kw) -> Iterator[Scenario]:
    for seed in seeds:
        yield draw(seed, **kw)


def describe(s: Scenario) -> str:
    cell = " ".join(f"{k}={v}" for k, v in s.cell.items())
    return (
        f"seed={s.seed} [{cell}] env={s.env}x{s.batch}"
        f"{'x' + str(s.inner) if s.inner > 1 else ''}"
        f"{' workers=' + str(s.workers) if s.workers > 1 else ''} "
        f"{'categorical' if s.categorical else 'one-hot'} monitors={s.patterns} "
        f"ActionMask={s.action_mask} policy={s.policy}"
        f"{'(' + str(s.lookahead) + ')' if s.policy != 'rand' else ''} casts={s.casts} "
        f"reset_prob={s.reset_prob}"
        f"{' exclusive' if s.labeled and s.exclusive else ''}"
        f"{' labeler-inside' if s.labeler_inside else ''}"
        f"{' ram-labels' if s.ram_labels else ''}"
    )
