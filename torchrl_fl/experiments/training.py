"""The training loop of every recipe, the learner protocol it drives, and the parts of a run.

:func:`train` is the one loop: it opens the run folder
(:func:`open_run`: checks, resume, ``config.json``),
seeds torch, Python and numpy with the run seed, builds the training envs
(:class:`EnvFactory`, seeded by :func:`env_seed`) and a
:class:`Learner` on them, restores a checkpoint's learner, RNG states and learned
potential, then collects batch after batch with the learner's policy
(:func:`make_collector`), hands each batch to the
learner, writes the ``metrics.csv`` rows and checkpoints on the
:class:`RunSchedule`, and saves ``final.pt`` at the
end. The DQN learner (:mod:`~torchrl_fl.experiments.dqn`), the PPO learner
(:mod:`~torchrl_fl.experiments.ppo`) and the SAC learner
(:mod:`~torchrl_fl.experiments.sac`, MuJoCo games) are what differs.

**Run folder** (``output_dir/name``): ``config.json``; ``checkpoint.pt``
(atomic, every ``checkpoint_every_frames`` and at the end); ``final.pt``;
``metrics.csv`` (one row per ``log_every_frames``: frames, fps, raw episode
reward, episode length, violations per episode of each constraint, loss,
Q-value, epsilon, and for a run whose env projects Box actions the share of steps
whose action the projection moved); ``logs/`` (the TorchRL logger's files, appended to on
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

**CPU settings.** During :func:`train`, torch uses ``num_threads`` threads, and
flushes denormal floats to zero while the learner learns (Adam on CPU is several
times faster; :func:`denormals_flushed`), not while the envs step: there a
denormal is a value, e.g. the largest float below a cell's upper edge at 0, where
the projection of Box actions puts an action (flushed, it becomes ``-0.0``, which
is in the cell above). Both are restored afterwards. With ``num_workers >= 1``
collectors run in worker processes started with TorchRL's default ``spawn``
method, so scripts that train need the usual ``if __name__ == "__main__":`` guard.

The Lagrangian methods are a learner option: an :class:`EpisodeCostMultiplier`
(one Lagrange multiplier per constraint, stepped on the violations per episode)
that each learner holds for a ``lagrangian`` method and prices in its own way.

**The parts of a run**, after the loop in this module. Every run writes the same
folder: ``config.json``, atomic checkpoints in
:data:`CHECKPOINT_FORMAT`, ``metrics.csv`` (one :class:`Metrics` row per
logging window) and the TorchRL logger's files. Here: checking the config and
opening that folder (:func:`open_run`, refusing to resume a changed config with
:func:`check_resumable`), the training envs (:func:`env_kwargs`, an
:class:`EnvFactory`, :func:`potential_shaping`), the collector
(:func:`make_collector`: in process, in worker processes or on Ray actors), the
process settings (:func:`cpu_settings`), the metrics rows and the logger, the
schedule of rows, checkpoints and stop (:class:`RunSchedule`, its progress bar),
the RNG states a checkpoint holds (:func:`rng_state` / :func:`set_rng_state`),
and what a run's messages say of its frames (:func:`planned_frames`,
:func:`rounding_note`, :func:`train_command`).
"""

from __future__ import annotations

import contextlib
import csv
import functools
import io
import logging
import math
import os
import random
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments.checkpoint import load_checkpoint, verify_checkpoint
from torchrl_fl.experiments.config import (
    RESUMABLE_FIELDS,
    ConfigError,
    TrainConfig,
    check_logger,
    config_differences,
)
from torchrl_fl.experiments.envs import (
    PROJECTED_KEY,
    check_device,
    check_game,
    is_atari,
    make_constraints,
    make_env,
)
from torchrl_fl.experiments.files import atomic_save, atomic_write, atomic_write_json
from torchrl_fl.experiments.flags import as_given, setting
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.experiments.mujoco import is_box_game
from torchrl_fl.experiments.results import package_versions
from torchrl_fl.objectives import LagrangeMultiplier
from torchrl_fl.transforms import PotentialShaping

__all__ = [
    "CHECKPOINT_FORMAT",
    "EnvFactory",
    "EpisodeCostMultiplier",
    "Learner",
    "LossWindow",
    "Metrics",
    "RunSchedule",
    "check_resumable",
    "cpu_settings",
    "denormals_flushed",
    "env_kwargs",
    "make_collector",
    "logged_hparams",
    "make_logger",
    "open_run",
    "planned_frames",
    "potential_shaping",
    "progress_bar",
    "rng_state",
    "rounding_note",
    "set_rng_state",
    "train",
    "train_command",
]

logger = logging.getLogger(__name__)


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
        ConfigError: If :func:`open_run` refuses the
            config (all before any file is written).
    """
    run = open_run(config, resume=resume)  # checks everything before touching a file
    if run.finished:
        return run.path
    with cpu_settings(config.num_threads):
        return _train(config, make_learner, run.path, run.checkpoint, progress=progress,
                      callback=callback)


def _train(config: TrainConfig, make_learner: Callable, run_dir: Path, state: dict | None, *,
           progress: bool, callback: Callable[[dict[str, float]], Any] | None) -> Path:
    frames = 0 if state is None else int(state["frames"])
    torch.manual_seed(config.seed)
    random.seed(config.seed)
    np.random.seed(config.seed)
    constraints = make_constraints(config)
    factory = EnvFactory(config, constraints, env_seed(config, frames))
    env = factory()
    shaping = potential_shaping(env)
    learner = make_learner(config, env, constraints)
    log = logging.getLogger(type(learner).__module__)  # the lines name the recipe
    if state is not None:
        learner.load_state_dict(state["learner"])
        if shaping is not None and state.get("potential") is not None:
            shaping.load_state_dict(state["potential"])
        set_rng_state(state["rng"])
        log.info("Resuming %s from frame %d (%d updates).", run_dir, frames, learner.updates)
    learner.explore(frames)

    def save(path: Path, at: int, **extra: Any) -> None:
        atomic_save({"format": CHECKPOINT_FORMAT, "config": config.to_dict(), "frames": at,
                     "updates": learner.updates, "model": learner.q_actor.state_dict(), **extra},
                    path)

    def save_checkpoint(at: int) -> None:
        save(run_dir / "checkpoint.pt", at, learner=learner.state_dict(), rng=rng_state(),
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


def _collect(config: TrainConfig, learner: Learner, factory: EnvFactory, env: EnvBase,
             constraints: Sequence[Constraint], run_dir: Path, frames: int,
             save_checkpoint: Callable[[int], None], *, progress: bool,
             callback: Callable[[dict[str, float]], Any] | None) -> tuple[int, bool]:
    """Collect and learn to ``total_frames`` (or a stop); the frames reached and whether stopped."""
    metrics = Metrics(run_dir / "metrics.csv", [c.name for c in constraints],
                      make_logger(config, run_dir), frames)
    if frames == 0 and metrics.logger is not None:
        metrics.logger.log_hparams(logged_hparams(config))
    count_keys = [c.count_key for c in constraints]
    collector = make_collector(config, factory, env, learner.policy)
    schedule = RunSchedule(config, metrics, frames, progress=progress, callback=callback)
    try:
        for data in collector:
            frames += data.numel()
            metrics.add_batch(data, count_keys)
            with denormals_flushed():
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


# ---------------------------------------------------------------------- the parts of a run


#: The layout version written into every checkpoint.
CHECKPOINT_FORMAT = 1


def env_kwargs(config: TrainConfig, *, training: bool) -> dict[str, Any]:
    """The keyword arguments of :func:`~torchrl_fl.experiments.envs.make_env` for ``config``.

    Training envs shape, clip rewards, end episodes at a lost life (Atari) and add
    the configured potential; evaluation envs do none of these. On a MuJoCo game
    (Box actions) a ``mask`` method's training env projects each action onto the
    allowed cells (:class:`~torchrl_fl.ActionProjection`).
    """
    atari = config.atari
    project = training and get_method(config.method).mask and is_box_game(config.game)
    return dict(
        method=config.method, num_envs=config.num_envs, parallel=config.parallel_envs,
        shaping=config.shaping if training else False, history_k=config.history_k,
        reward_clip=atari.reward_clip and training, end_of_life=training and is_atari(config.game),
        frame_stack=atari.frame_stack, frame_skip=atari.frame_skip,
        repeat_action_probability=atari.repeat_action_probability, noop_max=atari.noop_max,
        lookahead=config.lookahead, potential=config.potential if training else "none",
        potential_scale=config.penalty or -1.0, gamma=config.gamma, project=project,
    )


def check_potential(config: TrainConfig) -> None:
    """Refuse a learned potential with worker processes.

    A learned :class:`~torchrl_fl.transforms.PotentialShaping` trains inside the
    env it belongs to; in a worker's env it would train there, out of the
    checkpoint's reach.

    Args:
        config: The run's settings (``potential``, ``num_workers``).

    Raises:
        ConfigError: For ``potential="learned"`` with ``num_workers >= 1``.

    Example:
        >>> check_potential(TrainConfig(potential="learned", num_workers=1))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: potential='learned' with num_workers=1: ...
    """
    if config.num_workers and config.potential == "learned":
        raise ConfigError(f"potential='learned' with num_workers={config.num_workers}: the learned "
                          "potential trains inside each worker's env, out of the checkpoint's "
                          "reach; use num_workers=0 or another potential.")


def potential_shaping(env) -> PotentialShaping | None:
    """The env's :class:`~torchrl_fl.transforms.PotentialShaping` transform, if it has one.

    A learned potential is state of the training env: the recipes checkpoint its
    ``state_dict()`` and load it back on resume.

    Args:
        env: An env from :func:`~torchrl_fl.experiments.envs.make_env`.

    Returns:
        The transform, or ``None`` for an env without a potential.

    Example:
        >>> from torchrl_fl.experiments.envs import make_constraints
        >>> cs = make_constraints("MinAtar/Breakout-v1", ["no-1d-dithering"], penalty=-1.0)
        >>> potential_shaping(make_env("MinAtar/Breakout-v1", cs, potential="learned")).learned
        True
        >>> potential_shaping(make_env("MinAtar/Breakout-v1", cs)) is None
        True
    """
    shaping = [t for t in env.transform if isinstance(t, PotentialShaping)]
    return shaping[0] if shaping else None


class EnvFactory:
    """A picklable ``(worker) -> env`` for collectors (worker processes rebuild the env).

    Args:
        config: The run's settings (the game and :func:`env_kwargs` for training).
        constraints: The env's constraints.
        seed: The seed of worker 0's envs; worker ``i`` gets ``seed + 1000 * i``.
    """

    def __init__(self, config: TrainConfig, constraints: list, seed: int) -> None:
        self.config, self.constraints, self.seed = config, constraints, seed

    def __call__(self, worker: int = 0):
        """Worker ``worker``'s envs (a fresh stack, constraint monitors included)."""
        return make_env(self.config.game, self.constraints, seed=self.seed + 1000 * worker,
                        **env_kwargs(self.config, training=True))


def make_collector(config: TrainConfig, factory: EnvFactory, env, policy):
    """The recipe's TorchRL collector, by ``num_workers`` and ``collector``.

    ``num_workers=0``: a ``Collector`` stepping ``env`` in this process. Otherwise
    ``env`` is closed and ``num_workers`` collectors rebuild it from ``factory``:
    worker processes (``MultiSyncCollector``, batches concatenated along the env
    dim: ``[workers * envs, steps]``) or, with ``collector="ray"``, Ray actors
    (:func:`~torchrl_fl.experiments.ray_collection.ray_collector`:
    ``[workers, envs, steps]``). Either way each iteration is collected after the
    previous one was handed back, so a caller that runs ``update_policy_weights_()``
    before asking for the next batch gets one collected with its latest weights.

    With ``config.compile`` each collector compiles the policy with ``torch.compile``
    (TorchRL's ``compile_policy``), with Inductor's ``fallback_random`` so that its
    random draws (epsilon-greedy, sampling) are eager torch's: from the same state
    and RNG seed it collects the same actions as the eager policy.

    Args:
        config: The run's settings (``frames_per_batch``, ``total_frames``,
            ``num_workers``, ``collector``, ``device``, ``num_threads``).
        factory: Builds each worker's envs.
        env: The env built in this process (``factory()``).
        policy: The collection policy.

    Returns:
        The collector (shut it down with ``shutdown()``).
    """
    common = dict(frames_per_batch=config.frames_per_batch, total_frames=-1,
                  env_device="cpu", policy_device=config.device,
                  storing_device=config.device, auto_register_policy_transforms=False,
                  compile_policy=_compile_options(config))
    if config.num_workers == 0:
        return Collector(env, policy, track_traj_ids=False, **common)
    env.close()
    fns = [functools.partial(factory, i) for i in range(config.num_workers)]
    if config.collector == "ray":  # remote collectors as Ray actors (experiments.ray_collection)
        from torchrl_fl.experiments.ray_collection import ray_collector

        return ray_collector(fns, policy, frames_per_batch=config.frames_per_batch,
                             total_frames=config.total_frames, collector_kwargs=dict(
                                 env_device="cpu", policy_device=config.device,
                                 storing_device=config.device, track_traj_ids=False,
                                 auto_register_policy_transforms=False,
                                 compile_policy=_compile_options(config)))
    return MultiSyncCollector(fns, policy, cat_results=0, num_threads=config.num_threads or None,
                              **common)


def _compile_options(config: TrainConfig) -> dict[str, Any] | None:
    """The collectors' ``compile_policy``: ``torch.compile`` options, ``None`` when eager."""
    if not config.compile:
        return None
    # Inductor draws random numbers its own way unless it falls back to torch's.
    return {"options": {"fallback_random": True}}


def rng_state() -> dict[str, Any]:
    """The torch, Python and numpy RNG states, as a checkpoint stores them (tensors and tuples)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached)}


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the RNG states saved by :func:`rng_state` (after ``torch.save``/``torch.load``)."""
    torch.set_rng_state(state["torch"])
    random.setstate(_as_tuples(state["python"]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


def _as_tuples(x: Any) -> Any:
    return tuple(_as_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


@contextlib.contextmanager
def cpu_settings(num_threads: int) -> Iterator[None]:
    """Torch threads for the duration of training (``num_threads``; 0 keeps torch's)."""
    before = torch.get_num_threads()
    if num_threads:
        torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def denormals_flushed() -> Iterator[None]:
    """Denormal floats flushed to zero inside the block (a learner's update).

    Adam's moment estimates of weights that get no gradient decay into denormal
    floats within a few hundred updates, and CPU arithmetic on denormals is
    slow: flushing them makes the optimizer step about 5x faster on MinAtar's
    network (it changes values below 1e-38 only). Collection runs outside it:
    the env's transforms compute with IEEE floats (the projection of Box actions
    relies on the float just below a cell's edge). Afterwards flushing is turned
    off again (torch's default; it has no getter to restore another state).

    Example:
        >>> with denormals_flushed():
        ...     flushed = float(torch.tensor(1e-39) * 1.0)
        >>> flushed, float(torch.tensor(1e-39) * 1.0) > 0
        (0.0, True)
    """
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def logged_hparams(config: TrainConfig) -> dict[str, int | float | str | bool]:
    """The config as every TorchRL logger's ``log_hparams`` takes it: scalars and strings.

    Lists (``constraints``, ``actions``) become comma-separated strings and ``None``
    the string ``"None"`` (TensorBoard's hparams take int, float, str and bool only).

    Example:
        >>> logged_hparams(TrainConfig(constraints=("no-1d-dithering", "lr=.* l r")))["constraints"]
        'no-1d-dithering,lr=.* l r'
    """
    def scalar(value: Any) -> int | float | str | bool:
        if isinstance(value, (list, tuple)):
            return ",".join(map(str, value))
        return str(value) if value is None else value

    return {name: scalar(value) for name, value in config.to_dict().items()}


def make_logger(config: TrainConfig, run_dir: Path):
    """The run's TorchRL logger (``config.output.log``), writing under ``run_dir/logs``.

    ``csv``: TorchRL's ``CSVLogger`` (``logs/scalars/*.csv``); ``tensorboard``:
    ``TensorboardLogger`` (event files in ``logs/``); ``wandb``: ``WandbLogger``
    (files in ``logs/``; project ``$WANDB_PROJECT`` or ``torchrl_fl``, the run
    named after the run folder; ``WANDB_MODE=offline`` keeps it local);
    ``mlflow``: ``MLFlowLogger`` (``$MLFLOW_TRACKING_URI``, or a file store in
    ``logs/mlruns``; the experiment named after the run folder); ``none``: no logger.

    Raises:
        ConfigError: If the logger's package is not installed
            (:func:`~torchrl_fl.experiments.config.check_logger`).
    """
    log = config.output.log
    if log == "none":
        return None
    check_logger(log)
    if log == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name="logs", log_dir=str(run_dir))
    if log == "wandb":
        from torchrl.record.loggers.wandb import WandbLogger

        return WandbLogger(exp_name=config.name, save_dir=str(run_dir / "logs"),
                           project=os.environ.get("WANDB_PROJECT", "torchrl_fl"))
    if log == "mlflow":
        from torchrl.record.loggers.mlflow import MLFlowLogger

        uri = os.environ.get("MLFLOW_TRACKING_URI") or (run_dir / "logs" / "mlruns").resolve(
            ).as_uri()
        return MLFlowLogger(exp_name=config.name, tracking_uri=uri)
    from torchrl.record.loggers.csv import CSVLogger

    return CSVLogger(exp_name="logs", log_dir=str(run_dir))


class Metrics:
    """Sums over one logging window, written as a row of ``metrics.csv`` and to the logger."""

    def __init__(self, path: Path, constraint_names: list[str], logger_, frames: int) -> None:
        self.path, self.logger = path, logger_
        self.names = constraint_names
        self.columns = ["frames", "updates", "time_s", "fps", "episodes", "episode_reward",
                        "episode_length", *[f"violations/{n}" for n in constraint_names],
                        "loss", "q_value", "epsilon", "projected"]
        self._truncate(frames)
        self.last_reward = math.nan
        self.last_violations = math.nan
        self.reset(frames, time.perf_counter())

    def _truncate(self, frames: int) -> None:
        """Keep the header and the rows up to ``frames`` (a resumed run rewrites the rest)."""
        rows = []
        if self.path.exists() and frames > 0:
            with self.path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["frames"]) <= frames]
        text = io.StringIO()
        writer = csv.DictWriter(text, self.columns)
        writer.writeheader()
        writer.writerows({k: r.get(k, "") for k in self.columns} for r in rows)
        atomic_write(self.path, lambda f: f.write(text.getvalue().encode("utf-8")))

    def reset(self, frames: int, now: float) -> None:
        """Start a new window at ``frames`` and time ``now``."""
        self.start_frames, self.start_time = frames, now
        self.episodes, self.reward, self.length = 0, 0.0, 0.0
        self.violations = [0.0] * len(self.names)
        self.q_sum, self.q_count = 0.0, 0
        self.moved, self.steps = 0, 0

    def add_batch(self, data: TensorDictBase, count_keys: list) -> None:
        """Add a collected batch: Q-values, projected steps and ended episodes.

        Q-values if the batch has them, the steps whose action the env's projection
        moved if it projects (:data:`~torchrl_fl.experiments.envs.PROJECTED_KEY`), and
        the episodes that ended in it. ``data`` has any batch shape (``[envs, steps]``
        from the collector): only the entries read are flattened, never the whole batch.
        """
        done = data.get(("next", "done")).reshape(-1)
        q = data.get("chosen_action_value", None)
        if q is not None:
            self.q_sum += float(q.sum())
            self.q_count += q.numel()
        moved = data.get(PROJECTED_KEY, None)
        if moved is not None:
            self.moved += int(moved.sum())
            self.steps += moved.numel()
        if not bool(done.any()):
            return
        nxt = data.get("next")
        self.episodes += int(done.sum())
        self.reward += float(nxt.get("episode_reward").reshape(-1)[done].sum())
        self.length += float(nxt.get("step_count").reshape(-1)[done].sum())
        for i, key in enumerate(count_keys):
            self.violations[i] += float(nxt.get(key).reshape(-1)[done].sum())

    def row(self, frames: int, updates: int, loss: float, eps: float) -> dict[str, float]:
        """Close the window: append its row to ``metrics.csv`` and the logger, and return it."""
        now = time.perf_counter()
        n = self.episodes
        row = {"frames": frames, "updates": updates, "time_s": now - self.start_time,
               "fps": (frames - self.start_frames) / max(now - self.start_time, 1e-9),
               "episodes": n, "episode_reward": self.reward / n if n else math.nan,
               "episode_length": self.length / n if n else math.nan}
        for name, v in zip(self.names, self.violations, strict=True):
            row[f"violations/{name}"] = v / n if n else math.nan
        row["loss"] = loss
        row["q_value"] = self.q_sum / self.q_count if self.q_count else math.nan
        row["epsilon"] = eps
        row["projected"] = self.moved / self.steps if self.steps else math.nan
        if n:
            self.last_reward = row["episode_reward"]
            self.last_violations = sum(self.violations) / n
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.columns).writerow(
                {k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
        if self.logger is not None:
            for k, v in row.items():
                if k != "frames" and not (isinstance(v, float) and math.isnan(v)):
                    self.logger.log_scalar(f"train/{k}", v, step=frames)
        self.reset(frames, now)
        return row


class RunFolder(NamedTuple):
    """A run folder as :func:`open_run` leaves it.

    Attributes:
        path: The folder (``output_dir/name``).
        checkpoint: The checkpoint to resume from, or ``None`` for a fresh start.
        finished: The run is already trained: nothing was written, there is nothing to do.
    """

    path: Path
    checkpoint: dict[str, Any] | None
    finished: bool


def open_run(config: TrainConfig, *, resume: bool) -> RunFolder:
    """Check a run's config, then open its folder to train in (a fresh start or a resume).

    Everything that can be checked is checked before a file is read, written or
    deleted: the device, the game, the constraints, the logger, a learned
    potential's workers. Then, with ``resume`` and a ``checkpoint.pt``, the
    checkpoint is loaded and its config compared with ``config``; a run already
    trained to ``total_frames`` with a sound ``final.pt`` is left as it is.
    Otherwise the folder's previous outputs are deleted (a fresh start). Either
    way ``config.json`` is then written.

    Args:
        config: The run's settings.
        resume: Continue from ``checkpoint.pt`` when the folder has one; ``False``
            starts over.

    Returns:
        The folder, the checkpoint to resume from, and whether the run is finished.

    Raises:
        StudyError: If ``collector="ray"`` and the ``ray`` package is missing.
        ConfigError: If the device, game, constraints or logger do not fit, a
            learned potential has worker processes (:func:`check_potential`), or
            the checkpoint's config differs outside the resumable fields
            (:func:`check_resumable`).
        CheckpointError: If ``checkpoint.pt``, or the ``final.pt`` of a run
            trained to the end, is damaged.

    Example:
        >>> import tempfile
        >>> config = TrainConfig(log="none", output_dir=tempfile.mkdtemp())
        >>> run = open_run(config, resume=True)
        >>> run.checkpoint is None, run.finished, [p.name for p in run.path.iterdir()]
        (True, False, ['config.json'])
    """
    check_potential(config)
    check_device(config.device)
    check_game(config.game)
    make_constraints(config)  # each preset fits the game's actions
    check_logger(config.output.log)
    if config.collector == "ray":
        from torchrl_fl.experiments.ray_sweep import require_ray

        require_ray("collector")  # says how to install it, before a file is written
    note = rounding_note(config)
    if note is not None:
        logger.info(note)
    run_dir = Path(config.output.output_dir) / config.name
    ckpt_path = run_dir / "checkpoint.pt"
    state = None
    if resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, device=config.device)
        check_resumable(state["config"], config)
        # a damaged final.pt is reported (CheckpointError), never taken as "already trained"
        if state["frames"] >= config.total_frames and verify_checkpoint(run_dir / "final.pt"):
            logger.info("%s is already trained (%d frames).", run_dir, state["frames"])
            return RunFolder(run_dir, state, finished=True)
    elif run_dir.exists():
        for name in ("checkpoint.pt", "final.pt", "metrics.csv", "config.json"):
            (run_dir / name).unlink(missing_ok=True)
        shutil.rmtree(run_dir / "logs", ignore_errors=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "config.json", config.to_dict())
    return RunFolder(run_dir, state, finished=False)


class RunSchedule:
    """When a training loop writes a metrics row, saves a checkpoint and stops; its progress bar.

    After each collected batch the loop calls :meth:`advance`, then writes a row
    if :meth:`row_due` and saves a checkpoint if :meth:`checkpoint_due`, and stops
    when :attr:`stopped` or :attr:`done`. A row is due at the first batch that
    reaches the next multiple of ``log_every_frames``, a checkpoint at the next
    multiple of ``checkpoint_every_frames``, and both at the last batch. Each due
    answer moves its schedule to the next multiple past the frames collected (a
    batch longer than a period gives one row, not a backlog). The callback sees
    each row; if it returns ``True`` the run stops, after a checkpoint.

    Args:
        config: The run's settings (``log_every_frames``, ``checkpoint_every_frames``,
            ``total_frames``).
        metrics: The run's :class:`Metrics`, which writes the rows.
        frames: The frames collected before the loop (a resumed run's checkpoint).
        progress: Show a tqdm progress bar (frames per second, raw episode reward,
            violations per episode).
        callback: Called with each row (a dict); ``True`` asks to stop.

    Attributes:
        frames: The frames collected so far.
        stopped: Whether the callback asked to stop.

    Example:
        >>> import tempfile
        >>> config = TrainConfig(total_frames=96, log_every_frames=32,
        ...                      checkpoint_every_frames=64)
        >>> metrics = Metrics(Path(tempfile.mkdtemp()) / "metrics.csv", [], None, 0)
        >>> schedule = RunSchedule(config, metrics, 0, progress=False, callback=None)
        >>> for frames in (16, 32, 48, 64, 80, 96):
        ...     schedule.advance(frames)
        ...     print(frames, schedule.row_due(), schedule.checkpoint_due(), schedule.done)
        16 False False False
        32 True False False
        48 False False False
        64 True True False
        80 False False False
        96 True True True
    """

    def __init__(self, config: TrainConfig, metrics: Metrics, frames: int, *, progress: bool,
                 callback: Callable[[dict[str, float]], Any] | None) -> None:
        self.config, self.metrics, self.callback = config, metrics, callback
        self.frames, self.stopped = frames, False
        self.next_row = _next_multiple(frames, config.output.log_every_frames)
        self.next_checkpoint = _next_multiple(frames, config.output.checkpoint_every_frames)
        self.bar = progress_bar(config, frames) if progress else None

    @property
    def done(self) -> bool:
        """Whether the run has collected its ``total_frames``."""
        return self.frames >= self.config.total_frames

    def advance(self, frames: int) -> None:
        """Move to ``frames`` collected (and the progress bar with it)."""
        if self.bar is not None:
            self.bar.update(frames - self.frames)
        self.frames = frames

    def row_due(self) -> bool:
        """Whether a metrics row is due (write it with :meth:`write_row`).

        A yes moves the row schedule past the frames collected.
        """
        if self.frames >= self.next_row or self.done:
            self.next_row = _next_multiple(self.frames, self.config.output.log_every_frames)
            return True
        return False

    def write_row(self, updates: int, loss: float, epsilon: float) -> dict[str, float]:
        """Close the metrics window as a row, show it on the bar, and ask the callback.

        Args:
            updates: Gradient updates so far.
            loss: The mean loss over the window.
            epsilon: The exploration epsilon (NaN where there is none).

        Returns:
            The row (:meth:`Metrics.row`).
        """
        row = self.metrics.row(self.frames, updates, loss, epsilon)
        if self.bar is not None:
            self.bar.set_postfix(fps=f"{row['fps']:.0f}",
                                 reward=f"{self.metrics.last_reward:.2f}",
                                 violations=f"{self.metrics.last_violations:.2f}",
                                 refresh=False)
        self.stopped = self.callback is not None and self.callback(row) is True
        return row

    def checkpoint_due(self) -> bool:
        """Whether a checkpoint is due: on schedule, at a stop or at the end.

        A yes moves the checkpoint schedule past the frames collected.
        """
        if self.frames >= self.next_checkpoint or self.stopped or self.done:
            self.next_checkpoint = _next_multiple(self.frames,
                                                  self.config.output.checkpoint_every_frames)
            return True
        return False

    def close(self) -> None:
        """Close the progress bar."""
        if self.bar is not None:
            self.bar.close()


def _next_multiple(frames: int, period: int) -> int:
    """The first multiple of ``period`` above ``frames``."""
    return (frames // period + 1) * period


def planned_frames(config: TrainConfig) -> int:
    """The frames a run trains: ``total_frames`` rounded up to whole collector batches.

    Example:
        >>> planned_frames(TrainConfig(total_frames=1, frames_per_batch=1024))
        1024
    """
    batch = config.frames_per_batch
    return -(-config.total_frames // batch) * batch


def rounding_note(config: TrainConfig) -> str | None:
    """Why a run trains more frames than ``total_frames`` asks (None when it does not).

    Example:
        >>> rounding_note(TrainConfig(total_frames=1, frames_per_batch=1024))
        'total_frames=1 is not a multiple of frames_per_batch=1024: the run trains 1024 frames (whole batches).'
    """  # noqa: E501
    planned = planned_frames(config)
    if planned == config.total_frames:
        return None
    return (f"{setting('total_frames', config.total_frames)} is not a multiple of "
            f"{setting('frames_per_batch', config.frames_per_batch)}: the run trains {planned} "
            "frames (whole batches).")


def train_command() -> str:
    """What writes a run folder, as its user knows it (the command, or the Python function)."""
    return as_given("torchrl_fl.experiments.recipes.train", "'torchrl-fl train'")


def check_resumable(saved: dict[str, Any], config: TrainConfig) -> None:
    """Refuse to resume from a config that differs from ``config`` outside the resumable fields.

    Raises:
        ConfigError: Naming each differing field, its checkpoint value and the new one.
    """
    diff = config_differences(saved, config, ignore=RESUMABLE_FIELDS)
    if diff:
        details = ", ".join(f"{k}: checkpoint {old!r} vs {new!r}" for k, old, new in diff)
        raise ConfigError(
            f"Cannot resume the run with a different config ({details}); pass "
            f"{setting('resume', False)} to start over, or change only "
            f"{sorted(RESUMABLE_FIELDS)}."
        )


def progress_bar(config: TrainConfig, frames: int):
    """A tqdm bar over the run's frames, starting at ``frames`` (a resumed run)."""
    from tqdm.auto import tqdm

    return tqdm(total=max(planned_frames(config), frames), initial=frames, unit="frame",
                dynamic_ncols=True, desc=f"{config.method} s{config.seed}")
