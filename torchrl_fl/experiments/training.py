"""The training loop of every recipe, and the learner protocol it drives.

:func:`train` is the one loop: it opens the run folder
(:func:`~torchrl_fl.experiments.runs.open_run`: checks, resume, ``config.json``),
seeds torch, Python and numpy with the run seed, builds the training envs
(:class:`~torchrl_fl.experiments.runs.EnvFactory`, seeded by :func:`env_seed`) and a
:class:`Learner` on them, restores a checkpoint's learner, RNG states and learned
potential, then collects batch after batch with the learner's policy
(:func:`~torchrl_fl.experiments.runs.make_collector`), hands each batch to the
learner, writes the ``metrics.csv`` rows and checkpoints on the
:class:`~torchrl_fl.experiments.runs.RunSchedule`, and saves ``final.pt`` at the
end. The DQN learner (:mod:`~torchrl_fl.experiments.dqn`) and the PPO learner
(:mod:`~torchrl_fl.experiments.ppo`) are what differs.

**Run folder** (``output_dir/name``): ``config.json``; ``checkpoint.pt``
(atomic, every ``checkpoint_every_frames`` and at the end); ``final.pt``;
``metrics.csv`` (one row per ``log_every_frames``: frames, fps, raw episode
reward, episode length, violations per episode of each constraint, loss,
Q-value, epsilon, ...); ``logs/`` (the TorchRL logger's files, appended to on
resume). A checkpoint (``checkpoint.pt``) holds ``format``, ``config`` (its flat dict),
``frames``, ``updates``, ``model`` (the greedy actor's state dict), ``learner``
(the learner's own state), ``rng`` and ``potential`` (a learned potential's
state, or ``None``); ``final.pt`` holds the first five and the package versions.

**Resuming.** ``train`` on a folder with a checkpoint continues from it: the
learner's state, the frame and update counters, the RNG states and a learned
potential (which trains inside the envs, so it needs ``num_workers=0``);
``metrics.csv`` rows past the checkpoint are dropped, and the envs restart from
new episodes (:func:`env_seed`). Only the fields in
:data:`~torchrl_fl.experiments.config.RESUMABLE_FIELDS` may differ from the
checkpoint's config.

**CPU settings.** During :func:`train`, torch uses ``num_threads`` threads and
flushes denormal floats to zero (Adam on CPU is several times faster); both are
restored afterwards. With ``num_workers >= 1`` collectors run in worker
processes started with TorchRL's default ``spawn`` method, so scripts that
train need the usual ``if __name__ == "__main__":`` guard.

The Lagrangian methods are a learner option: an :class:`EpisodeCostMultiplier`
(one Lagrange multiplier per constraint, stepped on the violations per episode)
that each learner holds for a ``lagrangian`` method and prices in its own way.
"""

from __future__ import annotations

import logging
import math
import random
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments import runs
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints
from torchrl_fl.experiments.files import atomic_save
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.experiments.results import package_versions
from torchrl_fl.objectives import LagrangeMultiplier

__all__ = ["EpisodeCostMultiplier", "Learner", "LossWindow", "train"]


class Learner(Protocol):
    """What :func:`train` drives: one algorithm's networks, loss, optimizer and schedule.

    A learner is built as ``make_learner(config, env, constraints)`` on the run's
    training env (its specs size the networks).

    Attributes:
        policy: What the collector runs (the learner updates it in place).
        q_actor: The greedy actor: ``model`` in the checkpoints, what evaluation loads.
        updates: Gradient updates so far.
    """

    policy: TensorDictModuleBase
    q_actor: TensorDictModuleBase
    updates: int

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """Learn from a collected batch (``[envs, steps]``), ``frames`` collected in all.

        Returns:
            Scalars to log at ``frames`` (as ``train/<name>``), if any.
        """

    def explore(self, frames: int) -> None:
        """Set the exploration of the next batch, ``frames`` collected so far."""

    def metrics(self) -> dict[str, float]:
        """``loss`` (the mean over the updates since the last call) and ``epsilon`` (or NaN)."""

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the learner, to resume with :meth:`load_state_dict`."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state."""


def env_seed(config: TrainConfig, frames: int) -> int:
    """The seed of the training envs: the run seed, or a new one for a run resumed at ``frames``.

    A resumed run plays new episodes: its seed is drawn from the run seed and
    the frame count.

    Example:
        >>> env_seed(TrainConfig(seed=3), 0), env_seed(TrainConfig(seed=3), 256)
        (3, 24013)
    """
    return config.seed if frames == 0 else (config.seed * 7919 + frames) % 2**31


def train(
    config: TrainConfig,
    make_learner: Callable[[TrainConfig, EnvBase, list[Constraint]], Learner],
    *,
    progress: bool = False,
    resume: bool = True,
    callback: Callable[[dict[str, float]], Any] | None = None,
) -> Path:
    """Train one run with the learner ``make_learner`` builds; resume its checkpoint if any.

    Args:
        config: The run's settings.
        make_learner: Builds the learner from the config, the training env and
            its constraints.
        progress: Show a tqdm progress bar (frames per second, raw episode
            reward, violations per episode).
        resume: Continue from ``checkpoint.pt`` when the run folder has one;
            ``False`` deletes the folder's previous outputs and starts over.
        callback: Called with each ``metrics.csv`` row (a dict); if it returns
            ``True``, training stops after saving a checkpoint (resume later
            with the same config). An exception it raises stops training
            without one, as a crash would.

    Returns:
        The run folder.

    Raises:
        ConfigError: If :func:`~torchrl_fl.experiments.runs.open_run` refuses the
            config (all before any file is written).
    """
    run = runs.open_run(config, resume=resume)  # checks everything before touching a file
    if run.finished:
        return run.path
    with runs.cpu_settings(config.num_threads):
        return _train(config, make_learner, run.path, run.checkpoint, progress=progress,
                      callback=callback)


def _train(config: TrainConfig, make_learner: Callable, run_dir: Path, state: dict | None, *,
           progress: bool, callback: Callable[[dict[str, float]], Any] | None) -> Path:
    frames = 0 if state is None else int(state["frames"])
    torch.manual_seed(config.seed)
    random.seed(config.seed)
    np.random.seed(config.seed)
    constraints = make_constraints(config)
    factory = runs.EnvFactory(config, constraints, env_seed(config, frames))
    env = factory()
    shaping = runs.potential_shaping(env)
    learner = make_learner(config, env, constraints)
    log = logging.getLogger(type(learner).__module__)  # the lines name the recipe
    if state is not None:
        learner.load_state_dict(state["learner"])
        if shaping is not None and state.get("potential") is not None:
            shaping.load_state_dict(state["potential"])
        runs.set_rng_state(state["rng"])
        log.info("Resuming %s from frame %d (%d updates).", run_dir, frames, learner.updates)
    learner.explore(frames)

    def save(path: Path, at: int, **extra: Any) -> None:
        atomic_save({"format": runs.CHECKPOINT_FORMAT, "config": config.to_dict(), "frames": at,
                     "updates": learner.updates, "model": learner.q_actor.state_dict(), **extra},
                    path)

    def save_checkpoint(at: int) -> None:
        save(run_dir / "checkpoint.pt", at, learner=learner.state_dict(), rng=runs.rng_state(),
             potential=None if shaping is None else shaping.state_dict())

    stopped = False
    if frames < config.total_frames:
        frames, stopped = _collect(config, learner, factory, env, constraints, run_dir, frames,
                                   save_checkpoint, progress=progress, callback=callback)
    else:
        env.close()
    if not stopped:
        save(run_dir / "final.pt", frames, versions=package_versions())
        log.info("Trained %s: %d frames, %d updates.", run_dir, frames, learner.updates)
    return run_dir


def _collect(config: TrainConfig, learner: Learner, factory: runs.EnvFactory, env: EnvBase,
             constraints: Sequence[Constraint], run_dir: Path, frames: int,
             save_checkpoint: Callable[[int], None], *, progress: bool,
             callback: Callable[[dict[str, float]], Any] | None) -> tuple[int, bool]:
    """Collect and learn to ``total_frames`` (or a stop); the frames reached and whether stopped."""
    metrics = runs.Metrics(run_dir / "metrics.csv", [c.name for c in constraints],
                           runs.make_logger(config, run_dir), frames)
    if frames == 0 and metrics.logger is not None:
        metrics.logger.log_hparams(config.to_dict())
    count_keys = [c.count_key for c in constraints]
    collector = runs.make_collector(config, factory, env, learner.policy)
    schedule = runs.RunSchedule(config, metrics, frames, progress=progress, callback=callback)
    try:
        for data in collector:
            frames += data.numel()
            metrics.add_batch(data.reshape(-1), count_keys)
            scalars = learner.learn(data, frames)
            if metrics.logger is not None:
                for name, value in scalars.items():
                    metrics.logger.log_scalar(f"train/{name}", value, step=frames)
            learner.explore(frames)
            if config.num_workers:  # the next batch is collected with the learner's weights
                collector.update_policy_weights_()
            schedule.advance(frames)
            if schedule.row_due():
                schedule.write_row(learner.updates, **learner.metrics())
            if schedule.checkpoint_due():
                save_checkpoint(frames)
            if schedule.stopped or schedule.done:
                break
    finally:
        collector.shutdown()
        schedule.close()
    return frames, schedule.stopped


class LossWindow:
    """The losses of the updates since the last :meth:`mean`, summed on the loss's device."""

    def __init__(self) -> None:
        self.total, self.count = torch.zeros(()), 0

    def add(self, loss: torch.Tensor) -> None:
        """Count one update's loss."""
        self.total += loss.detach()
        self.count += 1

    def mean(self) -> float:
        """The mean loss since the last call (NaN without updates); starts a new window."""
        out = float(self.total) / self.count if self.count else math.nan
        self.total.zero_()
        self.count = 0
        return out


class EpisodeCostMultiplier:
    """A run's Lagrange multiplier (one per constraint), stepped on the episodes' costs.

    After each collected batch, :meth:`update` takes one
    :class:`~torchrl_fl.objectives.LagrangeMultiplier` step from the violations
    per episode of the episodes that ended in it, held to ``cost_budget``. The
    DQN learner trains on :meth:`price`'s reward ``r - lambda . c`` (with the
    multiplier of the update, not of the collection); the PPO learner gives
    :attr:`multiplier` to :class:`~torchrl_fl.objectives.PPOLagrangianLoss`.

    Args:
        config: The run's settings (``config.lagrangian``, ``device``).
        constraints: The run's constraints (one multiplier each).
    """

    def __init__(self, config: TrainConfig, constraints: Sequence[Constraint]) -> None:
        section = config.lagrangian
        self.multiplier = LagrangeMultiplier(
            section.cost_budget, num_constraints=len(constraints),
            method=section.lagrange_method, lr=section.lagrange_lr, ki=section.lagrange_lr,
            kp=section.lagrange_kp, kd=section.lagrange_kd).to(config.device)
        self.names = [c.name for c in constraints]
        self.count_keys = [("next", *c.count_key) for c in constraints]
        #: The per-step costs, in ``next``: what a replay buffer must store for :meth:`price`.
        self.cost_keys = [("next", *c.violation_key) for c in constraints]

    @classmethod
    def for_method(cls, config: TrainConfig,
                   constraints: Sequence[Constraint]) -> EpisodeCostMultiplier | None:
        """The multiplier of a Lagrangian method, ``None`` for the others."""
        return cls(config, constraints) if get_method(config.method).lagrangian else None

    def update(self, data: TensorDictBase) -> dict[str, float]:
        """One step from a collected batch: the new values (``lagrange/<constraint>``), if any.

        Returns:
            An empty dict if no episode ended in the batch (no step is taken).
        """
        done = data.get(("next", "done")).reshape(-1)
        if not bool(done.any()):
            return {}
        cost = torch.stack([data.get(k).reshape(-1)[done].float().mean()
                            for k in self.count_keys])
        self.multiplier.update(cost)
        return {f"lagrange/{name}": v
                for name, v in zip(self.names, self.multiplier.value.tolist(), strict=True)}

    def price(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` with ``("next", "reward")`` minus ``lambda . cost`` (one per constraint)."""
        reward = batch.get(("next", "reward"))
        lam = self.multiplier.value.to(reward.device, reward.dtype)
        cost = torch.cat([batch.get(k).reshape(*reward.shape[:-1], 1).to(reward.dtype)
                          for k in self.cost_keys], -1)
        batch.set(("next", "reward"), reward - (cost * lam).sum(-1, keepdim=True))
        return batch

    def state_dict(self) -> dict[str, Any]:
        """The multiplier's state."""
        return self.multiplier.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state."""
        self.multiplier.load_state_dict(state)
