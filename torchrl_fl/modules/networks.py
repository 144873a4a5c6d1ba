"""Q-networks with the paper's augmentation input, and a builder for Q-value actors.

The paper (section 4, Figure 2 and appendix Figure 6) uses the Nature DQN
network and concatenates the augmentation vector ``f(a_t)`` (action history,
DFA one-hot or DFA embedding) to the input of the penultimate fully connected
layer: ``conv stack -> flatten -> [features, f(a_t)] -> FC(hidden) -> ReLU ->
FC(num_actions)``. :class:`AugmentedQNetwork` is that head on top of any
trunk; :func:`nature_dqn` and :func:`minatar_dqn` build the two convolutional
trunks of the paper's games, :func:`mlp_dqn` a fully connected one for flat
vector observations (``CartPole-v1``'s), from TorchRL's :class:`~torchrl.modules.ConvNet`
and :class:`~torchrl.modules.MLP`.

**Observation layout.** The networks take the environment's raw observation
and convert it themselves (:class:`ImageInput`): MinAtar observations arrive
channels-last as ``bool [*B, 10, 10, C]`` and are cast to float and permuted
to ``[*B, C, 10, 10]`` inside the network; ``uint8`` Atari frames are scaled
by ``1/255``. Keeping the conversion in the model means replay buffers store
the compact ``bool``/``uint8`` observations and no transform has to be added
to the environment.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import MLP, ConvNet, QValueActor

__all__ = [
    "AugmentedQNetwork",
    "ImageInput",
    "make_q_actor",
    "minatar_dqn",
    "mlp_dqn",
    "nature_dqn",
]

logger = logging.getLogger(__name__)


class ImageInput(nn.Module):
    """Turns a raw image observation into a float, channels-first tensor.

    Integer observations (``uint8`` frames) are scaled by ``scale`` (``1/255``
    by default), ``bool`` and float observations are only cast to float.

    Args:
        channels_last: if ``True`` the input is ``[*B, H, W, C]`` and is
            permuted to ``[*B, C, H, W]``.
        scale: factor applied to integer (non-bool) inputs.

    Example:
        >>> obs = torch.zeros(2, 10, 10, 4, dtype=torch.bool)
        >>> ImageInput(channels_last=True)(obs).shape
        torch.Size([2, 4, 10, 10])
    """

    def __init__(self, channels_last: bool = False, scale: float = 1.0 / 255.0) -> None:
        super().__init__()
        self.channels_last = channels_last
        self.scale = scale

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Converts ``obs``.

        Args:
            obs: image tensor with at least 3 dimensions.

        Returns:
            A float tensor ``[*B, C, H, W]``.
        """
        integer = not obs.is_floating_point() and obs.dtype != torch.bool
        out = obs.float()
        if integer:
            out = out * self.scale
        if self.channels_last:
            out = out.movedim(-1, -3)
        return out

    def extra_repr(self) -> str:
        """One line for ``repr``."""
        return f"channels_last={self.channels_last}, scale={self.scale:g}"


class AugmentedQNetwork(nn.Module):
    """A Q-network whose hidden fully connected layer also reads an augmentation vector.

    ``Q(obs, aug) = W2 relu(W1 [trunk(obs), aug] + b1) + b2``: the augmentation
    is concatenated to the trunk's flat features at the input of the
    penultimate fully connected layer, as in the paper's Figure 2. With
    ``aug_dim=0`` it is the plain network and ``augmentation`` must be omitted.

    Args:
        trunk: module mapping observations to flat features ``[*B, F]``.
        hidden: width of the hidden fully connected layer (``512`` in Nature DQN).
        num_actions: number of Q-values produced.
        aug_dim: size of the augmentation vector (``0`` for none).
        trunk_features: ``F``; if ``None`` it is measured by running ``trunk`` on
            zeros of shape ``obs_shape``.
        obs_shape: one observation's shape, used only to measure ``F``.

    Raises:
        ValueError: if a size is not positive, or neither ``trunk_features`` nor
            ``obs_shape`` is given.

    Example:
        >>> net = minatar_dqn(in_channels=4, num_actions=3, aug_dim=5)
        >>> obs = torch.zeros(2, 10, 10, 4, dtype=torch.bool)
        >>> net(obs, torch.zeros(2, 5)).shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        trunk: nn.Module,
        hidden: int,
        num_actions: int,
        aug_dim: int = 0,
        *,
        trunk_features: int | None = None,
        obs_shape: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        for name, value, low in (
            ("hidden", hidden, 1),
            ("num_actions", num_actions, 1),
            ("aug_dim", aug_dim, 0),
        ):
            if not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}.")
        if trunk_features is None:
            if obs_shape is None:
                raise ValueError(
                    "AugmentedQNetwork needs trunk_features (the trunk's output size) or "
                    "obs_shape (to measure it); got neither."
                )
            with torch.no_grad():
                trunk_features = int(trunk(torch.zeros(1, *obs_shape)).shape[-1])
        if not isinstance(trunk_features, int) or trunk_features < 1:
            raise ValueError(f"trunk_features must be an int >= 1, got {trunk_features!r}.")
        self.trunk = trunk
        self.aug_dim = aug_dim
        self.trunk_features = trunk_features
        self.num_actions = num_actions
        self.head = MLP(
            in_features=trunk_features + aug_dim,
            out_features=num_actions,
            num_cells=[hidden],
            activation_class=nn.ReLU,
        )

    def forward(self, obs: torch.Tensor, augmentation: torch.Tensor | None = None) -> torch.Tensor:
        """Computes the Q-values.

        Args:
            obs: observation batch ``[*B, *obs_shape]``.
            augmentation: ``[*B, aug_dim]`` (any dtype, cast to float); required
                exactly when ``aug_dim > 0``.

        Returns:
            Q-values ``[*B, num_actions]``.

        Raises:
            ValueError: if ``augmentation`` is missing, unexpected, or has the
                wrong last dimension.
        """
        features = self.trunk(obs)
        if self.aug_dim == 0:
            if augmentation is not None:
                raise ValueError(
                    "This network was built with aug_dim=0 but got an augmentation of shape "
                    f"{tuple(augmentation.shape)}; build it with aug_dim="
                    f"{augmentation.shape[-1]} to use it."
                )
            return self.head(features)
        if augmentation is None:
            raise ValueError(
                f"This network expects an augmentation vector of size {self.aug_dim}, got None."
            )
        if augmentation.shape[-1] != self.aug_dim:
            raise ValueError(
                f"Expected an augmentation of last dimension {self.aug_dim}, got shape "
                f"{tuple(augmentation.shape)}."
            )
        augmentation = augmentation.to(features.dtype).expand(*features.shape[:-1], -1)
        return self.head(torch.cat([features, augmentation], dim=-1))


def nature_dqn(
    num_actions: int,
    aug_dim: int = 0,
    *,
    in_channels: int = 4,
    channels_last: bool = False,
    hidden: int = 512,
) -> AugmentedQNetwork:
    """The Nature DQN network (Mnih et al., 2015) for stacks of 84x84 frames.

    ``conv 32 8x8/4 -> conv 64 4x4/2 -> conv 64 3x3/1 -> [flat 3136, aug] ->
    FC hidden -> FC num_actions``, ReLU everywhere but the output.

    Args:
        num_actions: number of actions.
        aug_dim: augmentation size concatenated before the hidden FC layer.
        in_channels: stacked frames (``4``).
        channels_last: ``True`` for ``[*B, 84, 84, C]`` observations; the
            default expects ``[*B, C, 84, 84]`` (TorchRL's ``CatFrames`` layout).
        hidden: hidden FC width.

    Returns:
        An :class:`AugmentedQNetwork` taking ``uint8`` or float frames.

    Example:
        >>> net = nature_dqn(num_actions=4, aug_dim=10)
        >>> net(torch.zeros(3, 4, 84, 84, dtype=torch.uint8), torch.zeros(3, 10)).shape
        torch.Size([3, 4])
    """
    trunk = nn.Sequential(
        ImageInput(channels_last=channels_last),
        ConvNet(
            in_features=in_channels,
            num_cells=[32, 64, 64],
            kernel_sizes=[8, 4, 3],
            strides=[4, 2, 1],
            activation_class=nn.ReLU,
        ),
    )
    return AugmentedQNetwork(trunk, hidden, num_actions, aug_dim, trunk_features=64 * 7 * 7)


def minatar_dqn(
    in_channels: int,
    num_actions: int,
    aug_dim: int = 0,
    *,
    channels_last: bool = True,
    hidden: int = 128,
    grid: int = 10,
) -> AugmentedQNetwork:
    """The MinAtar DQN baseline network (Young and Tian, 2019) for 10x10xC grids.

    ``conv 16 3x3/1 -> [flat 16*8*8, aug] -> FC hidden -> FC num_actions``.

    Args:
        in_channels: the game's number of channels (Breakout 4, Space Invaders 6,
            Seaquest 10).
        num_actions: number of actions.
        aug_dim: augmentation size concatenated before the hidden FC layer.
        channels_last: ``True`` (MinAtar's ``bool [*B, 10, 10, C]``); the
            permutation happens inside the network.
        hidden: hidden FC width.
        grid: side of the square grid.

    Returns:
        An :class:`AugmentedQNetwork`.

    Example:
        >>> net = minatar_dqn(in_channels=4, num_actions=3)
        >>> net(torch.zeros(10, 10, 4, dtype=torch.bool)).shape
        torch.Size([3])
    """
    trunk = nn.Sequential(
        ImageInput(channels_last=channels_last),
        ConvNet(
            in_features=in_channels,
            num_cells=[16],
            kernel_sizes=[3],
            strides=[1],
            activation_class=nn.ReLU,
        ),
    )
    return AugmentedQNetwork(
        trunk, hidden, num_actions, aug_dim, trunk_features=16 * (grid - 2) ** 2
    )


def mlp_dqn(
    obs_dim: int,
    num_actions: int,
    aug_dim: int = 0,
    *,
    hidden: int = 64,
) -> AugmentedQNetwork:
    """A Q-network for flat vector observations ``[*B, obs_dim]`` (classic control).

    ``FC hidden -> ReLU -> [hidden, aug] -> FC hidden -> ReLU -> FC num_actions``:
    the augmentation enters at the penultimate layer, as in the image networks.
    Observations of any dtype are cast to float, unscaled.

    Args:
        obs_dim: the observation's size.
        num_actions: number of actions.
        aug_dim: augmentation size concatenated before the hidden FC layer.
        hidden: width of both hidden layers.

    Returns:
        An :class:`AugmentedQNetwork`.

    Raises:
        ValueError: if ``obs_dim`` or ``hidden`` is not a positive int.

    Example:
        >>> net = mlp_dqn(obs_dim=4, num_actions=2, aug_dim=3)
        >>> net(torch.zeros(5, 4), torch.zeros(5, 3)).shape
        torch.Size([5, 2])
    """
    for name, value in (("obs_dim", obs_dim), ("hidden", hidden)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}.")
    trunk = nn.Sequential(ImageInput(scale=1.0), nn.Linear(obs_dim, hidden), nn.ReLU())
    return AugmentedQNetwork(trunk, hidden, num_actions, aug_dim, trunk_features=hidden)


def make_q_actor(
    network: nn.Module,
    action_spec: TensorSpec,
    *,
    obs_key: str | tuple[str, ...] = "observation",
    augmentation_module: TensorDictModuleBase | None = None,
    augmentation_key: str | tuple[str, ...] = "augmentation",
    action_value_key: str | tuple[str, ...] = "action_value",
) -> QValueActor:
    """Wraps a Q-network (and the augmentation module feeding it) in a ``QValueActor``.

    Without ``augmentation_module`` the network reads ``obs_key`` only. With
    it, the actor runs ``augmentation_module`` (which must write
    ``augmentation_key``) and then the network on ``[obs_key,
    augmentation_key]``. Either way the result is a
    :class:`~torchrl.modules.QValueActor`, so ``DQNLoss``,
    ``EGreedyModule`` and :class:`~torchrl_fl.modules.ConstraintEnforcer`
    take it as is.

    Args:
        network: module ``forward(obs)`` or ``forward(obs, augmentation)``
            returning Q-values ``[*B, A]``.
        action_spec: the env's action spec (``OneHot`` or ``Categorical``).
        obs_key: observation key.
        augmentation_module: TensorDict module writing ``augmentation_key``.
        augmentation_key: key of the augmentation vector.
        action_value_key: key the Q-values are written to.

    Returns:
        A ``QValueActor`` writing ``action``, ``action_value`` and
        ``chosen_action_value``.

    Raises:
        ValueError: if ``augmentation_module`` does not write ``augmentation_key``.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> actor = make_q_actor(minatar_dqn(4, 3), OneHot(3))
        >>> obs = torch.zeros(2, 10, 10, 4, dtype=torch.bool)
        >>> td = actor(TensorDict({"observation": obs}, [2]))
        >>> td["action"].shape
        torch.Size([2, 3])
    """
    if augmentation_module is None:
        return QValueActor(
            network, in_keys=[obs_key], spec=action_spec, action_value_key=action_value_key
        )
    if augmentation_key not in augmentation_module.out_keys:
        raise ValueError(
            f"augmentation_module must write {augmentation_key!r}; its out_keys are "
            f"{augmentation_module.out_keys}."
        )
    value_net = TensorDictModule(
        network, in_keys=[obs_key, augmentation_key], out_keys=[action_value_key]
    )
    return QValueActor(
        TensorDictSequential(augmentation_module, value_net),
        spec=action_spec,
        action_value_key=action_value_key,
    )
