"""ConstraintSet's one pass against the same monitors stacked by hand, key by key, step by step.

Random constraints (suffix and non-suffix patterns, every reset mode, penalties,
lookahead or not, counts or not, with and without a mask), random actions
(allowed or not), random episode ends in a natively batched env whose partial
resets go through ``step_and_maybe_reset``, with and without an env-provided
mask: every entry of every step's output must be equal in both stacks.
"""

from __future__ import annotations

import random

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv

from torchrl_fl import Constraint, ConstraintMonitor
from torchrl_fl.transforms import ConstraintSet
from torchrl_fl.transforms.set_pass import SetPass

SYMBOLS = ["a", "b", "c", "d"]
PATTERNS = [".* {x}{{{n}}}", ".* ({x} {y}){{2}}", ".* {x} {y}", "{x} .* {y}",
            ".* {x} ({y} | {z}) {x}", "({x} | {y})* {z} {z}", ".* ({x}{{3}} | {y}{{3}})"]


class RandomBatchEnv(EnvBase):
    """A batched env of torch ops: each env ends with probability ``done_prob`` per step.

    Reset only the rows named by ``_reset``. With ``env_mask``, it also writes its
    own random mask of allowed actions (never all False) at ``"env_mask"``. Two
    instances built with the same seed produce the same trajectories.
    """

    def __init__(self, n: int, num_actions: int, done_prob: float, env_mask: bool, seed: int):
        super().__init__(batch_size=torch.Size([n]))
        self.num_actions, self.done_prob, self.env_mask = num_actions, done_prob, env_mask
        self.action_spec = Categorical(num_actions, shape=(n,))
        spec = {"observation": Unbounded((n, 1))}
        if env_mask:
            spec["env_mask"] = Binary(n=num_actions, shape=(n, num_actions), dtype=torch.bool)
        self.observation_spec = Composite(spec, shape=(n,))
        self.reward_spec = Unbounded((n, 1))
        self.generator = torch.Generator().manual_seed(seed)
        self.obs = torch.zeros(n, 1)

    def _mask(self, n: int) -> torch.Tensor:
        mask = torch.rand(n, self.num_actions, generator=self.generator) < 0.6
        first = torch.randint(self.num_actions, (n,), generator=self.generator)
        mask[torch.arange(n), first] = True
        return mask

    def _out(self, obs, done=None):
        n = self.batch_size[0]
        done = torch.zeros(n, 1, dtype=torch.bool) if done is None else done
        out = {"observation": obs, "done": done, "terminated": done.clone(),
               "truncated": torch.zeros_like(done)}
        if self.env_mask:
            out["env_mask"] = self._mask(n)
        return TensorDict(out, self.batch_size)

    def _reset(self, tensordict=None):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        obs = torch.zeros_like(self.obs)
        if reset is not None:
            obs = torch.where(reset.view(-1, 1), obs, self.obs)
        self.obs = obs
        return self._out(obs)

    def _step(self, tensordict):
        self.obs = self.obs + tensordict.get("action").unsqueeze(-1).float()
        done = torch.rand(self.batch_size[0], 1, generator=self.generator) < self.done_prob
        out = self._out(self.obs, done)
        out.set("reward", torch.randn(self.batch_size[0], 1, generator=self.generator))
        return out

    def _set_seed(self, seed):
        return seed


def random_constraints(rng: random.Random, symbols: list[str]) -> list[Constraint]:
    out = []
    for i in range(rng.randint(2, 4)):
        x, y, z = rng.sample(symbols, 3)
        regex = rng.choice(PATTERNS).format(x=x, y=y, z=z, n=rng.randint(2, 4))
        out.append(Constraint.from_regex(
            f"c{i}", regex, symbols, penalty=rng.choice([0.0, -1.0, -2.5, -0.1]),
            reset=rng.choice(["full", "partial", "none"])))
    return out


def assert_same(a: TensorDict, b: TensorDict, where: str) -> None:
    keys_a = set(a.keys(True, True))
    keys_b = set(b.keys(True, True))
    assert keys_a == keys_b, f"{where}: keys differ: {keys_a ^ keys_b}"
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, f"{where} {key}"
        assert torch.equal(x, y), f"{where} {key}: {x.tolist()} != {y.tolist()}"


@pytest.mark.parametrize("seed", range(12))
def test_set_equals_stacked_monitors(seed):
    rng = random.Random(seed)
    symbols = SYMBOLS[: rng.choice([3, 4])]
    constraints = random_constraints(rng, symbols)
    n = rng.choice([1, 5, 16])
    env_mask = seed % 4 == 3
    kwargs = {"lookahead": rng.random() < 0.7, "count_key": rng.random() < 0.7}
    if env_mask:
        kwargs.update(env_mask_key="env_mask", mask_key=("constraints", "action_mask"))
    elif rng.random() < 0.2:
        kwargs["mask_key"] = None
    if len(constraints) == 1 or rng.random() < 0.3:
        kwargs["cost_key"] = None
    done_prob = rng.choice([0.02, 0.1, 0.3])

    def make(transform):
        return TransformedEnv(RandomBatchEnv(n, len(symbols), done_prob, env_mask, seed),
                              transform)

    joint = make(ConstraintSet(constraints, **kwargs))
    stacked = make(Compose(ConstraintMonitor(constraints[0], write_tally=True, **kwargs),
                           *(ConstraintMonitor(c, **kwargs) for c in constraints[1:])))
    td_joint, td_stacked = joint.reset(), stacked.reset()
    one_pass = joint.transform._one_pass()
    assert (one_pass is not None) == (not env_mask), "the pass serves masks of its own only"
    assert_same(td_joint, td_stacked, "reset")
    gen = torch.Generator().manual_seed(seed)
    for t in range(150):
        action = torch.randint(len(symbols), (n,), generator=gen)
        td_joint.set("action", action)
        td_stacked.set("action", action.clone())
        out_joint, td_joint = joint.step_and_maybe_reset(td_joint)
        out_stacked, td_stacked = stacked.step_and_maybe_reset(td_stacked)
        assert_same(out_joint, out_stacked, f"step {t}")
        assert_same(td_joint, td_stacked, f"after step {t}")
        if t % 50 == 49:  # a full reset now and then
            td_joint, td_stacked = joint.reset(), stacked.reset()
            assert_same(td_joint, td_stacked, f"reset at {t}")


def test_pass_built_only_where_it_applies():
    a = Constraint.from_regex("a", ".* l l", ["l", "r"])
    b = Constraint.from_regex("b", ".* r r", ["l", "r"])
    env = TransformedEnv(RandomBatchEnv(3, 2, 0.1, False, 0), ConstraintSet([a, b]))
    env.reset()
    assert isinstance(env.transform._one_pass(), SetPass)
    single = TransformedEnv(RandomBatchEnv(3, 2, 0.1, False, 0), ConstraintSet([a]))
    single.reset()
    assert single.transform._one_pass() is None
