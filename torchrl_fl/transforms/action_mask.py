"""TorchRL's ``ActionMask``, made right across the partial resets of batched envs.

TorchRL's ``maybe_reset`` and ``step_and_maybe_reset`` reset a batched env
with only the ``_reset`` entries, and merge the rows that do not reset back
into the result after the transforms ran. ``ActionMask`` masks its action spec
in ``_reset`` from the unmerged result, whose rows that did not reset may hold
stale masks (a ``SerialEnv``/``ParallelEnv`` returns, for a worker that did not
reset, what it wrote at its last reset), so ``env.rand_action`` (collectors'
``init_random_frames``) may then draw a forbidden action for those envs.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import ActionMask

__all__ = ["PartialResetActionMask"]


class PartialResetActionMask(ActionMask):
    """``ActionMask`` whose spec keeps, at a partial reset, the masks of the rows that do not reset.

    A drop-in replacement for TorchRL's ``ActionMask`` (same arguments), to put
    outermost. It remembers the last mask it applied; at a reset with a
    partial ``_reset``, the spec gets the reset output's mask for the rows that
    reset and the remembered one elsewhere, which is what TorchRL merges into
    the reset's result. It changes no data, only the action spec. Needed when
    the mask comes from inside a batched env (monitors in the workers, or an
    env's own mask); a :class:`~torchrl_fl.ConstraintMonitor` outside the batched
    env already writes every row's mask at a reset.

    Args:
        action_key: The action's key.
        mask_key: The mask's key.

    Example:
        >>> from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
        >>> from torchrl_fl import Constraint, ConstraintMonitor
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> make = lambda: TransformedEnv(GymEnv("CartPole-v1"), ConstraintMonitor(c))
        >>> env = TransformedEnv(SerialEnv(2, make), PartialResetActionMask())
        >>> td = env.step_mdp(env.step(env.reset().set("action", torch.tensor([[1, 0]] * 2))))
        >>> td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
        >>> env.action_spec.mask
        tensor([[ True,  True],
                [False,  True]])
    """

    def __init__(self, action_key="action", mask_key="action_mask") -> None:
        super().__init__(action_key=action_key, mask_key=mask_key)
        self._last: torch.Tensor | None = None

    def _update(self, mask: torch.Tensor) -> None:
        self._last = mask
        spec = self.action_spec
        spec.update_mask(mask.to(spec.device))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is None:
            raise RuntimeError(
                f"{type(self).__name__}.parent cannot be None: use it inside an environment."
            )
        self._update(next_tensordict.get(self.in_keys[1]))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = tensordict_reset.get(self.in_keys[1])
        reset = None if tensordict is None else tensordict.get("_reset", None)
        last = self._last
        if (
            reset is not None
            and last is not None
            and last.shape == mask.shape
            and not bool(reset.all())
        ):
            mask = torch.where(reset.reshape(*mask.shape[:-1], 1), mask, last)
        self._update(mask)
        return tensordict_reset

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # the auto-reset output holds every row (the reset ones and the others)
        self._update(tensordict_reset.get(self.in_keys[1]))
        return tensordict_reset
