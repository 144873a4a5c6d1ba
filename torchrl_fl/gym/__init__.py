"""Constraints for Gymnasium envs: masks, costs and DFA states outside TorchRL pipelines.

:class:`ConstraintWrapper` wraps a ``gymnasium.Env`` with a Discrete action
space; :class:`VectorConstraintWrapper` wraps a ``gymnasium.vector.VectorEnv``;
:class:`ConstraintVecEnv` wraps a Stable-Baselines3 ``VecEnv`` (it needs the
``sb3`` extra). :class:`ConstraintCore` is their NumPy core. Names are loaded on
first use, so ``import torchrl_fl.gym`` never imports Stable-Baselines3.

Example:
    >>> import gymnasium as gym
    >>> from torchrl_fl import Constraint
    >>> from torchrl_fl.gym import ConstraintWrapper
    >>> c = Constraint.from_regex("no-dither", ".* (l r){2}", ["l", "r"])
    >>> env = ConstraintWrapper(gym.make("CartPole-v1"), c)
    >>> observation, info = env.reset(seed=0)
    >>> info["action_mask"].tolist(), info["cost"]
    ([1, 1], 0.0)
"""

from __future__ import annotations

from torchrl_fl._lazy import lazy_attributes

__all__ = [
    "ConstraintCore",
    "ConstraintVecEnv",
    "ConstraintWrapper",
    "StepResult",
    "VectorConstraintWrapper",
    "augmented_space",
    "autoreset_mode_of",
    "one_hot_states",
]

_LAZY = {
    "ConstraintCore": "._core",
    "ConstraintVecEnv": ".sb3",
    "ConstraintWrapper": ".wrapper",
    "StepResult": "._core",
    "VectorConstraintWrapper": ".vector",
    "augmented_space": ".wrapper",
    "autoreset_mode_of": ".vector",
    "one_hot_states": ".wrapper",
}

__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)
