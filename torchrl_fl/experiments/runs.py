"""What the training recipes share: envs and collectors, process settings, metrics, resume checks.

The DQN recipe (:mod:`~torchrl_fl.experiments.dqn`) and the PPO recipe
(:mod:`~torchrl_fl.experiments.ppo`) write the same run folder: ``config.json``,
atomic checkpoints in :data:`CHECKPOINT_FORMAT`, ``metrics.csv`` (one
:class:`Metrics` row per logging window) and the TorchRL logger's files. Both
collect through :func:`make_collector` (in process, in worker processes or on Ray
actors, the envs built by an :class:`EnvFactory`), run under :func:`cpu_settings`,
save and restore RNG states with :func:`rng_state` / :func:`set_rng_state` and a
learned potential with :func:`potential_shaping`'s state dict, and refuse to
resume a changed config with :func:`check_resumable`.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import io
import math
import random
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector

from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.envs import is_atari, make_env
from torchrl_fl.experiments.fields import RESUMABLE_FIELDS, config_differences
from torchrl_fl.experiments.io import atomic_write
from torchrl_fl.experiments.results import package_versions
from torchrl_fl.transforms import PotentialShaping

__all__ = [
    "CHECKPOINT_FORMAT", "EnvFactory", "Metrics", "check_potential", "check_resumable",
    "cpu_settings", "env_kwargs", "make_collector", "make_logger", "package_versions",
    "potential_shaping", "progress_bar", "rng_state", "set_rng_state",
]

#: The layout version written into every checkpoint.
CHECKPOINT_FORMAT = 1


def env_kwargs(config: TrainConfig, *, training: bool) -> dict[str, Any]:
    """The keyword arguments of :func:`~torchrl_fl.experiments.envs.make_env` for ``config``.

    Training envs shape, clip rewards, end episodes at a lost life (Atari) and add
    the configured potential; evaluation envs do none of these.
    """
    return dict(
        method=config.method, num_envs=config.num_envs, parallel=config.parallel_envs,
        shaping=config.shaping if training else False, history_k=config.history_k,
        reward_clip=config.reward_clip and training, end_of_life=training and is_atari(config.game),
        frame_stack=config.frame_stack, frame_skip=config.frame_skip,
        repeat_action_probability=config.repeat_action_probability, noop_max=config.noop_max,
        lookahead=config.lookahead, potential=config.potential if training else "none",
        potential_scale=config.penalty or -1.0, gamma=config.gamma,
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
    (:func:`~torchrl_fl.experiments.distributed.ray_collector`:
    ``[workers, envs, steps]``). Either way each iteration is collected after the
    previous one was handed back, so a caller that runs ``update_policy_weights_()``
    before asking for the next batch gets one collected with its latest weights.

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
                  storing_device=config.device, auto_register_policy_transforms=False)
    if config.num_workers == 0:
        return Collector(env, policy, track_traj_ids=False, **common)
    env.close()
    fns = [functools.partial(factory, i) for i in range(config.num_workers)]
    if config.collector == "ray":  # remote collectors as Ray actors (experiments.distributed)
        from torchrl_fl.experiments.distributed import ray_collector

        return ray_collector(fns, policy, frames_per_batch=config.frames_per_batch,
                             total_frames=config.total_frames, collector_kwargs=dict(
                                 env_device="cpu", policy_device=config.device,
                                 storing_device=config.device, track_traj_ids=False,
                                 auto_register_policy_transforms=False))
    return MultiSyncCollector(fns, policy, cat_results=0, num_threads=config.num_threads or None,
                              **common)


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
    """Torch threads, and denormal floats flushed to zero, for the duration of training.

    Adam's moment estimates of weights that get no gradient decay into denormal
    floats within a few hundred updates, and CPU arithmetic on denormals is
    slow: flushing them makes the optimizer step about 5x faster on MinAtar's
    network (it changes values below 1e-38 only). Afterwards flushing is turned
    off again (torch's default; it has no getter to restore another state).
    """
    before = torch.get_num_threads()
    if num_threads:
        torch.set_num_threads(num_threads)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(before)


def make_logger(config: TrainConfig, run_dir: Path):
    """The run's TorchRL logger (``config.log``: csv, tensorboard or none) in ``run_dir/logs``.

    Raises:
        ConfigError: For ``log="tensorboard"`` without the tensorboard package.
    """
    if config.log == "none":
        return None
    if config.log == "tensorboard":
        try:
            from torchrl.record.loggers.tensorboard import TensorboardLogger

            return TensorboardLogger(exp_name="logs", log_dir=str(run_dir))
        except ImportError as err:
            raise ConfigError(
                "log='tensorboard' needs the tensorboard package (pip install tensorboard); "
                "use log='csv' otherwise."
            ) from err
    from torchrl.record.loggers.csv import CSVLogger

    return CSVLogger(exp_name="logs", log_dir=str(run_dir))


class Metrics:
    """Sums over one logging window, written as a row of ``metrics.csv`` and to the logger."""

    def __init__(self, path: Path, constraint_names: list[str], logger_, frames: int) -> None:
        self.path, self.logger = path, logger_
        self.names = constraint_names
        self.columns = ["frames", "updates", "time_s", "fps", "episodes", "episode_reward",
                        "episode_length", *[f"violations/{n}" for n in constraint_names],
                        "loss", "q_value", "epsilon"]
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

    def add_batch(self, data: TensorDictBase, count_keys: list) -> None:
        """Add a collected batch: Q-values if any, and the episodes that ended in it."""
        done = data.get(("next", "done")).reshape(-1)
        q = data.get("chosen_action_value", None)
        if q is not None:
            self.q_sum += float(q.sum())
            self.q_count += q.numel()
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


def check_resumable(saved: dict[str, Any], config: TrainConfig) -> None:
    """Refuse to resume from a config that differs from ``config`` outside the resumable fields.

    Raises:
        ConfigError: Naming each differing field, its checkpoint value and the new one.
    """
    diff = config_differences(saved, config, ignore=RESUMABLE_FIELDS)
    if diff:
        details = ", ".join(f"{k}: checkpoint {old!r} vs {new!r}" for k, old, new in diff)
        raise ConfigError(
            f"Cannot resume the run with a different config ({details}); pass resume=False to "
            f"start over, or change only {sorted(RESUMABLE_FIELDS)}."
        )


def progress_bar(config: TrainConfig, frames: int):
    """A tqdm bar over the run's frames, starting at ``frames`` (a resumed run)."""
    from tqdm.auto import tqdm

    return tqdm(total=config.total_frames, initial=frames, unit="frame", dynamic_ncols=True,
                desc=f"{config.method} s{config.seed}")
