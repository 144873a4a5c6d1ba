"""The application that reproduces the paper, built on the library.

Everything that serves the paper's experiments lives here and nowhere else:
training configs and presets (``config``), env stacks (``envs``), the DQN
and PPO recipes (``dqn``, ``ppo``) and their one entry point (``recipes``,
whose ``train`` and ``load_agent`` this package exports), the evaluation
protocol (``evaluation``), statistics and results files (``results``), file
I/O (``io``, ``checkpoint``), plots (``plot``), the study file (``study``),
the sweep (``sweep``) and its Ray backend (``ray_backend``), distributed
collection through TorchRL's ``RayCollector`` (``distributed``), the paper's
claims (``claims``), the report
(``report``) and the ``torchrl-fl`` command (``cli``). The library
(:mod:`torchrl_fl.automata`, :mod:`torchrl_fl.constraint`,
:mod:`torchrl_fl.transforms`, :mod:`torchrl_fl.modules`,
:mod:`torchrl_fl.objectives`) never imports it.

The config is imported eagerly (it is plain Python); the training functions are
loaded on first use, so ``import torchrl_fl.experiments.results`` stays light.

Example:
    >>> from torchrl_fl.experiments import METHODS, TrainConfig
    >>> METHODS[0], TrainConfig.from_preset("paper-atari").loss
    ('baseline', 'l1')
"""

from __future__ import annotations

from torchrl_fl._lazy import lazy_attributes
from torchrl_fl.experiments.config import METHODS, PRESETS, ConfigError, TrainConfig

__all__ = [
    "METHODS",
    "PRESETS",
    "ConfigError",
    "TrainConfig",
    "load_agent",
    "make_agent",
    "make_constraints",
    "make_env",
    "train",
]

_LAZY = {
    "load_agent": ".recipes",
    "train": ".recipes",
    "make_agent": ".agents",
    "make_constraints": ".envs",
    "make_env": ".envs",
}


__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)
