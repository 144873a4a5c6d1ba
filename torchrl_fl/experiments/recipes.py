"""One entry point for every training recipe: :func:`train` dispatches on ``config.algo``.

The sweep and the CLI train through :func:`train`, so a study or a command
line picks the algorithm with the ``algo`` field of
:class:`~torchrl_fl.experiments.config.TrainConfig` (``"dqn"``, the default,
or ``"ppo"``) and nothing else changes: every recipe takes the same keyword
arguments (``progress``, ``resume``, ``callback``) and returns the run
folder, whose files follow the same layout (``config.json``,
``checkpoint.pt``, ``final.pt``, ``metrics.csv``, ``logs/``).

Example:
    >>> recipe_module("dqn").__name__
    'torchrl_fl.experiments.dqn'
    >>> recipe_module("sac")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    torchrl_fl.experiments.config.ConfigError: algo='sac' is not a training recipe; ...
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType
from typing import Any

from torchrl_fl.experiments.config import ALGOS, ConfigError, TrainConfig

__all__ = ["RECIPES", "load_agent", "recipe_module", "train"]

#: ``algo`` -> the module holding that recipe's ``train`` and ``load_agent``.
RECIPES: dict[str, str] = {"dqn": "torchrl_fl.experiments.dqn", "ppo": "torchrl_fl.experiments.ppo"}


def recipe_module(algo: str) -> ModuleType:
    """The module of the recipe called ``algo`` (imported on first use).

    Args:
        algo: One of :data:`~torchrl_fl.experiments.config.ALGOS`.

    Returns:
        The module (it has ``train`` and ``load_agent``).

    Raises:
        ConfigError: If ``algo`` is not a recipe.
    """
    if algo not in RECIPES:
        raise ConfigError(f"algo={algo!r} is not a training recipe; expected one of {ALGOS}.")
    return importlib.import_module(RECIPES[algo])


def train(config: TrainConfig, **kwargs: Any) -> Path:
    """Train (or resume) one run with the recipe ``config.algo`` names.

    Args:
        config: The run's settings.
        **kwargs: The recipe's keyword arguments (``progress``, ``resume``,
            ``callback``; see :func:`torchrl_fl.experiments.dqn.train`).

    Returns:
        The run folder.
    """
    return recipe_module(config.algo).train(config, **kwargs)


def load_agent(run_dir: str | Path, *, device: str = "cpu") -> tuple[TrainConfig, Any]:
    """The config and trained actor of a run folder, whichever recipe wrote it.

    Args:
        run_dir: A run folder written by :func:`train`.
        device: Where the actor is placed.

    Returns:
        ``(config, actor)`` as the recipe's ``load_agent`` returns them.
    """
    from torchrl_fl.experiments.io import read_json

    path = Path(run_dir) / "config.json"
    # a folder without config.json gets the DQN recipe's error about what is missing
    algo = read_json(path).get("algo", "dqn") if path.is_file() else "dqn"
    return recipe_module(algo).load_agent(run_dir, device=device)
