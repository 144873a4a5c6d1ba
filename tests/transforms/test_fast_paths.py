"""The fast TensorDict paths of ``torchrl_fl._fast`` write exactly what the public API writes."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import tensordict
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, SerialEnv, TransformedEnv

from tests._guarantees import ENV_MASK_KEY, MaskedToyEnv
from tests.transforms._helpers import make_gym
from torchrl_fl import ActionHistory, Constraint, ConstraintMonitor, _fast

COMBINED = ("constraints", "action_mask")


def _stack(kind: str):
    symbols = ["l", "r", "n"] if kind == "toy" else ["l", "r"]
    a = Constraint.from_regex("a", ".* l l", symbols, penalty=-2.0)
    b = Constraint.from_regex("b", ".* r r r", symbols, penalty=-1.0, reset="none")
    c = Constraint.from_regex("c", ".* (l r){2}", symbols, penalty=-3.0, reset="full")
    if kind == "toy":  # natively batched, with the env's own mask
        base = MaskedToyEnv((6,), categorical=False, seed=3)
        kw = {"env_mask_key": ENV_MASK_KEY, "mask_key": COMBINED}
    else:  # a batched env of single envs: partial resets through "_reset"
        base = SerialEnv(3, make_gym)
        kw = {}
    return TransformedEnv(base, Compose(
        ConstraintMonitor(a, cost_key=("costs", "a"), write_tally=True, **kw),
        ConstraintMonitor(b, count_key=None, **kw),
        ConstraintMonitor(c, state_key="c_state", violation_key="c_violation", **kw),
        ActionHistory(4),
    ))


def _rollout(kind: str, steps: int, seed: int = 0) -> list[TensorDict]:
    """A random rollout with random partial resets; every step's tensordict, cloned."""
    env = _stack(kind)
    try:
        env.set_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        batch = env.batch_size
        num_actions = env.full_action_spec["action"].space.n
        out = []
        td = env.reset()
        out.append(td.clone())
        for _ in range(steps):
            action = torch.randint(0, num_actions, batch, generator=gen)
            td.set("action", torch.nn.functional.one_hot(action, num_actions))
            td, next_td = env.step_and_maybe_reset(td)
            out.append(td.clone())
            td = next_td
            if torch.rand((), generator=gen) < 0.2:  # a partial reset on top of the done ones
                reset = torch.rand((*batch, 1), generator=gen) < 0.5
                td = env.reset(td.set("_reset", reset))
                out.append(td.clone())
        return out
    finally:
        env.close()


def _assert_same(fast: TensorDict, public: TensorDict, step: int) -> None:
    keys = set(fast.keys(True, True))
    assert keys == set(public.keys(True, True)), (step, keys ^ set(public.keys(True, True)))
    for key in keys:
        x, y = fast[key], public[key]
        assert x.dtype == y.dtype and x.shape == y.shape, (step, key)
        assert torch.equal(x, y), (step, key)


@pytest.mark.parametrize("kind", ["toy", "serial"])
def test_fast_and_public_paths_write_the_same_tensordicts(kind, monkeypatch):
    # on by default exactly on the tensordict versions the fast paths were checked on
    forced = os.environ.get("TORCHRL_FL_PUBLIC_TENSORDICT", "") not in ("", "0")
    assert _fast.enabled == (_fast._supported(tensordict.__version__) and not forced)
    steps = 150 if kind == "toy" else 60
    fast = _rollout(kind, steps)
    monkeypatch.setattr(_fast, "enabled", False)
    public = _rollout(kind, steps)
    assert len(fast) == len(public) > steps
    for step, (x, y) in enumerate(zip(fast, public, strict=True)):
        _assert_same(x, y, step)
    # the rollout went through resets, violations and the joint rule
    nexts = torch.stack([td["next"] for td in fast if "next" in td.keys()])
    assert nexts["done"].any() and nexts["constraints", "a", "violation"].any()
    assert nexts["c_violation"].any()


def test_the_fast_paths_check_what_they_skip():
    td = TensorDict({}, [3])
    with pytest.raises(RuntimeError):  # the public path's error, not a silent store
        _fast.set_entry(td, ("a", "b"), torch.zeros(4))
    with pytest.raises(RuntimeError):
        _fast.set_entries(td, ("a",), {"x": torch.zeros(3), "y": torch.zeros(2)})
    with pytest.raises(RuntimeError):
        _fast.set_str(td, "c", torch.zeros(2, 3))
    stored = set(td.keys(True, True))
    assert ("a", "b") not in stored and ("a", "y") not in stored and "c" not in stored
    locked = TensorDict({"x": torch.zeros(3)}, [3]).lock_()
    with pytest.raises(RuntimeError):
        _fast.set_str(locked, "y", torch.zeros(3))
    _fast.set_entries(td, ("p", "q"), {"x": torch.ones(3), "y": torch.zeros(3, 2)})
    assert td["p", "q", "x"].tolist() == [1.0] * 3 and td["p", "q"].batch_size == (3,)


@pytest.mark.parametrize(
    ("version", "supported"),
    [("0.14.3", True), ("0.14.0", True), ("0.14.4+cu121", True), ("0.13.9", False),
     ("0.15.0", False), ("1.0.0", False)],
)
def test_fast_paths_only_on_the_tensordict_versions_they_were_checked_on(version, supported):
    assert _fast._supported(version) is supported


def test_an_env_variable_forces_the_public_path():
    env = {**os.environ, "TORCHRL_FL_PUBLIC_TENSORDICT": "1"}
    code = "import torchrl_fl._fast as f; print(f.enabled)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
