"""A torch-batched toy env with a Box (``Bounded``) action, for the continuous-action tests.

:class:`BoxEnv` steps any batch shape with torch ops only: its observation is the
last action taken (zeros after a reset) and ``"count"`` the steps since the
env's last reset; each env ends (``terminated``) with probability
``done_prob`` per step, drawn from the env's own seeded generator, so a
batched env gets partial resets. The reset only touches the rows named by
``_reset``. Two instances built with the same arguments produce the same
trajectories for the same actions. Module-level factories keep it picklable
for ``SerialEnv``/``ParallelEnv``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["BoxEnv", "make_box_env"]


class BoxEnv(EnvBase):
    """A batched env with a ``Bounded`` action ``[*B, D]`` and random episode ends.

    Args:
        action_dim: ``D``, the action's size.
        low: The action's lower bound (a float or ``D`` floats).
        high: Its upper bound (a float or ``D`` floats).
        batch_size: The env's batch shape (``()`` for one env).
        done_prob: The probability that an env ends at each step.
        seed: Seeds the generator of episode ends and rewards.
        dtype: The action's (and the observation's) float dtype.
        device: Where the env's tensors live.
    """

    def __init__(
        self,
        action_dim: int = 2,
        low: float | Sequence[float] = -1.0,
        high: float | Sequence[float] = 1.0,
        batch_size: Sequence[int] = (),
        done_prob: float = 0.1,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        shape = (*self.batch_size, action_dim)
        low = torch.as_tensor(low, dtype=dtype, device=self.device).expand(shape).clone()
        high = torch.as_tensor(high, dtype=dtype, device=self.device).expand(shape).clone()
        self.action_dim, self.done_prob = action_dim, done_prob
        self.action_spec = Bounded(low, high, shape=shape, dtype=dtype, device=self.device)
        self.observation_spec = Composite(
            observation=Unbounded(shape, dtype=dtype, device=self.device),
            count=Unbounded((*self.batch_size, 1), dtype=torch.int64, device=self.device),
            shape=self.batch_size,
            device=self.device,
        )
        self.reward_spec = Unbounded((*self.batch_size, 1), device=self.device)
        flag = Categorical(2, (*self.batch_size, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            done=flag,
            terminated=flag.clone(),
            truncated=flag.clone(),
            shape=self.batch_size,
            device=self.device,
        )
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.last = torch.zeros(shape, dtype=dtype, device=self.device)
        self.count = torch.zeros((*self.batch_size, 1), dtype=torch.int64, device=self.device)

    def _out(self, done: torch.Tensor | None = None) -> TensorDict:
        if done is None:
            done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": self.last.clone(),
                "count": self.count.clone(),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
            },
            self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.last = torch.zeros_like(self.last)
            self.count = torch.zeros_like(self.count)
        else:
            rows = reset.reshape(*self.batch_size, 1)
            self.last = torch.where(rows, torch.zeros_like(self.last), self.last)
            self.count = torch.where(rows, torch.zeros_like(self.count), self.count)
        return self._out()

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action = tensordict.get("action")
        self.last = action.to(self.last.dtype).clone()
        self.count = self.count + 1
        shape = (*self.batch_size, 1)
        draw = torch.rand(shape, generator=self.generator, device=self.device)
        out = self._out(draw < self.done_prob)
        reward = -action.square().sum(-1, keepdim=True).to(torch.float32)
        out.set("reward", reward)
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.generator.manual_seed(seed)


def make_box_env(**kwargs) -> BoxEnv:
    """A :class:`BoxEnv` (a module-level factory, so batched envs can pickle it)."""
    return BoxEnv(**kwargs)
