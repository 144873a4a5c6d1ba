"""The augmentation vector as an env observation, written by the same encoders as the model's."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_fl.constraint import ConstraintError
from torchrl_fl.modules.encoders import AugmentationModule

__all__ = ["AugmentationTransform"]


class AugmentationTransform(Transform):
    """Write an :class:`~torchrl_fl.modules.encoders.AugmentationModule`'s vector as an observation.

    Place it after the transforms that write its inputs (monitors, action
    history). It also works on stored data (``forward``, e.g. as a replay
    buffer transform), where it encodes the root and, when present, ``"next"``,
    so a buffer can keep ints and hand the network floats.

    Args:
        module: The augmentation module, or the ``{key: encoder}`` mapping to
            build one from.
        out_key: The output key when ``module`` is a mapping.

    Raises:
        ConstraintError: If ``module`` is neither.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv, Compose
        >>> from torchrl_fl import Constraint, ConstraintMonitor
        >>> from torchrl_fl.modules.encoders import OneHotStateEncoder
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), Compose(
        ...     ConstraintMonitor(c),
        ...     AugmentationTransform({c.state_key: OneHotStateEncoder(c.num_states)})))
        >>> env.reset()["augmentation"]
        tensor([1., 0., 0.])
    """

    invertible = False

    def __init__(
        self,
        module: AugmentationModule | Mapping[NestedKey, nn.Module] | Sequence[tuple],
        out_key: NestedKey = "augmentation",
    ) -> None:
        if not isinstance(module, AugmentationModule):
            if not isinstance(module, (Mapping, Sequence)):
                raise ConstraintError(
                    "AugmentationTransform expects an AugmentationModule or a {key: encoder} "
                    f"mapping, got {type(module).__name__}."
                )
            module = AugmentationModule(module, out_key=out_key)
        super().__init__(in_keys=list(module.in_keys), out_keys=list(module.out_keys))
        self.module = module

    @property
    def out_features(self) -> int:
        """Length of the augmentation vector."""
        return self.module.out_features

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.module(next_tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self.module(tensordict_reset)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self.module(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Encode stored data: the root, and ``"next"`` when it holds the inputs."""
        self.module(tensordict)
        next_td = tensordict.get("next", None)
        if isinstance(next_td, TensorDictBase) and all(
            k in next_td.keys(True, True) for k in self.in_keys
        ):
            self.module(next_td)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Declare the float vector ``[*B, out_features]``, in the encoders' float dtype.

        The encoders' tables are float buffers, so ``.to(torch.float64)`` casts them
        (and the vector); the spec follows.
        """
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, self.module.out_features),
            device=observation_spec.device,
            dtype=self._dtype(),
        )
        return observation_spec

    def _dtype(self) -> torch.dtype:
        for tensor in (*self.module.parameters(), *self.module.buffers()):
            if tensor.is_floating_point():
                return tensor.dtype
        return torch.float32

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys})"
