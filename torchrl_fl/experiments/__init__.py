"""The application that reproduces the paper, built on the library.

Everything that serves the paper's experiments lives here and nowhere else:

- training: the config in sections and its presets (``config``), the training
  methods (``methods``), env stacks (``envs``; Gymnasium MuJoCo games with Box
  actions: ``mujoco``) and networks (``agents``; the continuous recipes':
  ``continuous``), the one training loop and the parts of a run (``training``)
  over its learners (``dqn``, ``ppo``, ``sac``), one entry point (``recipes``, whose ``train``
  this package exports), distributed collection through TorchRL's
  ``RayCollector`` (``ray_collection``), checkpoints (``checkpoint``);
- using a trained agent: ``load_agent`` (``load``, exported here) reads a run folder and
  returns a :class:`~torchrl_fl.experiments.load.TrainedAgent` that acts on plain Gymnasium
  observations, the enforcer on by default (``recipes.load_actor`` gives the TorchRL
  actor itself);
- results: the evaluation protocol (``evaluation``), statistics and results files
  (``results``), plots (``plot``), two studies side by side (``compare``);
- studies: the study file (``study``), the sweep (``sweep``) and its Ray backend
  (``ray_sweep``), the paper's claims (``claims``), the report (``report``);
- shared: atomic file writes (``files``), game ids as names (``game_ids``),
  command-line flags generated from dataclasses (``flags``), the capability
  matrix's recipe axis (``capabilities``), and the ``torchrl-fl`` command
  (``cli``).

The library (:mod:`torchrl_fl.automata`, :mod:`torchrl_fl.constraint`,
:mod:`torchrl_fl.transforms`, :mod:`torchrl_fl.modules`,
:mod:`torchrl_fl.objectives`) never imports it.

The config is imported eagerly (it is plain Python); the training functions are
loaded on first use, so ``import torchrl_fl.experiments.results`` stays light.

Example:
    >>> from torchrl_fl.experiments import METHODS, TrainConfig
    >>> METHODS[0], TrainConfig.from_preset("paper-atari").dqn.loss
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
    "TrainedAgent",
    "load_agent",
    "make_agent",
    "make_constraints",
    "make_env",
    "train",
]

_LAZY = {
    "TrainedAgent": ".load",
    "load_agent": ".load",
    "train": ".recipes",
    "make_agent": ".agents",
    "make_constraints": ".envs",
    "make_env": ".envs",
}


__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)
