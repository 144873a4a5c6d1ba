"""Training and loading a run, whatever its algorithm: :func:`train` and :func:`load_actor`.

The sweep, the CLI and evaluation go through these two, so a study or a command
line picks the algorithm with the ``algo`` field of
:class:`~torchrl_fl.experiments.config.TrainConfig` (``"dqn"``, the default,
``"ppo"``, or ``"sac"`` for MuJoCo games) and nothing else changes: every recipe
runs the one training loop (:func:`torchrl_fl.experiments.training.train`) with its learner, takes
the same keyword arguments (``progress``, ``resume``, ``callback``) and
returns the run folder, whose files follow the same layout (``config.json``,
``checkpoint.pt``, ``final.pt``, ``metrics.csv``, ``logs/``).
:func:`load_actor` rebuilds any run's greedy actor from its saved model.

Example:
    >>> recipe_module("dqn").__name__
    'torchrl_fl.experiments.dqn'
    >>> recipe_module("td3")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    torchrl_fl.experiments.config.ConfigError: algo='td3' is not a training recipe; ...
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType
from typing import Any

from tensordict.nn import TensorDictModuleBase

from torchrl_fl.experiments import training
from torchrl_fl.experiments.checkpoint import CheckpointError, load_checkpoint
from torchrl_fl.experiments.config import ALGOS, ConfigError, TrainConfig
from torchrl_fl.experiments.envs import check_device, make_constraints, make_env

__all__ = ["load_actor", "recipe_module", "train"]

#: ``algo`` -> the module holding that recipe's learner, ``train`` and ``greedy_actor``: each
#: name in :data:`~torchrl_fl.experiments.config.ALGOS` is its module's name.
RECIPES: dict[str, str] = {algo: f"torchrl_fl.experiments.{algo}" for algo in ALGOS}


def recipe_module(algo: str) -> ModuleType:
    """The module of the recipe called ``algo`` (imported on first use).

    Args:
        algo: One of :data:`~torchrl_fl.experiments.config.ALGOS`.

    Returns:
        The module (it has ``train`` and ``greedy_actor``).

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


def load_actor(
    run_dir: str | Path, *, device: str = "cpu"
) -> tuple[TrainConfig, TensorDictModuleBase]:
    """The config and the trained greedy actor of a run folder, whichever recipe wrote it.

    Reads ``final.pt``, or ``checkpoint.pt`` for a run that has not finished.

    Args:
        run_dir: A run folder written by :func:`train`.
        device: Where the actor is placed.

    Returns:
        ``(config, q_actor)``: ``q_actor`` is the unmasked Q-value actor (for PPO,
        over the policy's logits: the argmax is the policy's mode) for envs from
        :func:`~torchrl_fl.experiments.envs.make_env` with the config's game,
        constraints and method (wrap it in a ``ConstraintEnforcer`` to enforce).

    Raises:
        CheckpointError: If the folder has neither file, or the file is damaged.
        ConfigError: If ``device`` is not available here.

    Example:
        >>> import tempfile
        >>> config = TrainConfig(total_frames=16, init_random_frames=16, num_envs=1,
        ...                      frames_per_batch=8, log="none", output_dir=tempfile.mkdtemp())
        >>> config2, actor = load_actor(train(config))
        >>> config2 == config, type(actor).__name__
        (True, 'QValueActor')
    """
    check_device(device)
    run_dir = Path(run_dir)
    final, ckpt = run_dir / "final.pt", run_dir / "checkpoint.pt"
    if not final.exists() and not ckpt.exists():
        raise CheckpointError(f"{run_dir} has no final.pt or checkpoint.pt: expected a run "
                              f"folder written by {training.train_command()}.")
    saved = load_checkpoint(final if final.exists() else ckpt, device=device)
    config = TrainConfig.from_dict(saved["config"])
    constraints = make_constraints(config)
    env = make_env(config.game, constraints, **{**training.env_kwargs(config, training=False),
                                                "num_envs": 1})
    try:
        actor = recipe_module(config.algo).greedy_actor(
            config.replace(device=device, enforce_train=False), env, constraints)
    finally:
        env.close()
    actor.load_state_dict(saved["model"])
    return config, actor.eval()
