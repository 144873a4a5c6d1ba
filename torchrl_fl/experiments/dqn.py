"""DQN training with TorchRL parts, under action-sequence constraints.

:func:`train` reads top to bottom: envs from :func:`~torchrl_fl.experiments.envs.make_env`,
networks from :func:`~torchrl_fl.experiments.agents.make_agent`, a TorchRL
``Collector`` (``MultiSyncCollector`` with worker processes, or ``RayCollector``
with Ray actors for ``collector="ray"``: :mod:`~torchrl_fl.experiments.distributed`),
a replay buffer on ``LazyTensorStorage``, ``DQNLoss`` with ``HardUpdate`` target updates, Adam,
epsilon-greedy exploration, TorchRL loggers, checkpoints.

**Schedule.** The first ``init_random_frames`` steps act uniformly at random
(among allowed actions when enforcing in training), then epsilon decays
linearly from ``eps_start`` to ``eps_end`` over ``eps_frames`` steps. Each
collector iteration yields ``frames_per_batch`` steps; learning earns one
gradient update per ``train_every`` steps collected once the buffer holds
``max(batch_size, init_random_frames)`` transitions (fractions carry over),
and an iteration's updates draw their minibatches in one uniform sample (the
same distribution as separate draws, for less overhead). The target network
is copied every ``target_update_frames / train_every`` updates.

**CPU settings.** During :func:`train`, torch uses ``num_threads`` threads and
flushes denormal floats to zero (Adam on CPU is several times faster); both are restored
afterwards. With ``num_workers >= 1`` collectors run in worker processes
started with TorchRL's default ``spawn`` method, so scripts calling
:func:`train` need the usual ``if __name__ == "__main__":`` guard.

**Run folder** (``output_dir/name``): ``config.json``; ``checkpoint.pt``
(atomic; networks, target network, optimizer, counters, RNG states, the learned
potential of ``potential="learned"``);
``final.pt`` (the Q-network's state dict, the config and package versions);
``metrics.csv`` (one row per ``log_every_frames``: frames, fps, raw episode
reward, episode length, violations per episode of each constraint, loss,
epsilon, ...); ``logs/`` (the TorchRL logger's files, appended to on resume).

**Resuming.** ``train(config)`` on a folder with a checkpoint continues from
it: same weights, optimizer state, target network, frame and update counters,
RNG states and learned potential (a learned potential trains inside the envs, so
it needs ``num_workers=0``); ``metrics.csv`` rows past the checkpoint are dropped. The
replay buffer is saved only with ``checkpoint_buffer=True`` (it can be hundreds
of MB); otherwise, after resuming, learning waits until the buffer holds
``init_random_frames`` transitions again, collected with the restored epsilon.
The envs restart from new episodes (a seed derived from the run seed and the
frame count). Only the fields in
:data:`RESUMABLE_FIELDS` may differ from the checkpoint's config.
"""

from __future__ import annotations

import logging
import math
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import DQNLoss, HardUpdate

from torchrl_fl.experiments import runs
from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.checkpoint import CheckpointError, load_checkpoint
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import (
    check_device,
    is_atari,
    make_constraints,
    make_env,
)
from torchrl_fl.experiments.fields import RESUMABLE_FIELDS
from torchrl_fl.experiments.io import atomic_save
from torchrl_fl.experiments.lagrange import LagrangianPenalty
from torchrl_fl.experiments.options import setting

__all__ = ["RESUMABLE_FIELDS", "epsilon_at", "load_agent", "train"]

logger = logging.getLogger(__name__)

def epsilon_at(config: TrainConfig, frames: int) -> float:
    """Exploration epsilon after ``frames`` agent steps.

    1 during the ``init_random_frames`` random steps, then linear from
    ``eps_start`` to ``eps_end`` over ``eps_frames`` steps.

    Args:
        config: The run's settings.
        frames: Agent steps collected so far.

    Returns:
        The epsilon.

    Example:
        >>> c = TrainConfig(init_random_frames=10, eps_frames=100, eps_start=1.0, eps_end=0.1)
        >>> epsilon_at(c, 5), epsilon_at(c, 60), epsilon_at(c, 1000)
        (1.0, 0.55, 0.1)
    """
    if frames < config.init_random_frames:
        return 1.0
    progress = min(1.0, (frames - config.init_random_frames) / config.eps_frames)
    return (1.0 - progress) * config.eps_start + progress * config.eps_end


# --------------------------------------------------------------------------- pieces


class _ParamsView(TensorDictModuleBase):
    """``value_network`` as the loss sees it: the Q-actor's parameters, not the enforcer's tables.

    ``DQNLoss`` swaps every parameter and buffer of its value network in and out
    twice per update (online and target values). A
    :class:`~torchrl_fl.ConstraintEnforcer`'s constraint tables are constants,
    the same in both copies, so only its ``q_actor`` is registered here; the
    forward pass is the enforcer's own (same masked targets, checked through this
    view in ``tests/modules/test_dqn_target.py``). The tables stay out of the loss's
    state dict and device moves (the enforcer is moved with the policy).

    The loss's online pass, on the sampled transitions (a tensordict with a
    ``"next"`` entry), reads only the Q-values and gathers them at the stored
    action, so it runs the Q-actor alone: the masked argmax would be computed and
    thrown away. Every pass on next states (``step_mdp``'s output, no ``"next"``:
    the target, and double DQN's online argmax) runs the enforcer.
    """

    def __init__(self, enforcer: TensorDictModuleBase) -> None:
        super().__init__()
        self.q_actor = enforcer.q_actor
        self.in_keys, self.out_keys = list(enforcer.in_keys), list(enforcer.out_keys)
        object.__setattr__(self, "_enforcer", enforcer)  # not a submodule

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "next" in tensordict.keys():  # the online pass on transitions: Q-values only
            return self.q_actor(tensordict)
        return self._enforcer(tensordict)


def _loss(config: TrainConfig, value_network: TensorDictModuleBase, action_spec):
    if isinstance(getattr(value_network, "q_actor", None), TensorDictModuleBase):
        value_network = _ParamsView(value_network)
    loss = DQNLoss(value_network, loss_function=config.loss, delay_value=True,
                   double_dqn=config.double_dqn, action_space=action_spec)
    if is_atari(config.game):
        loss.set_keys(done="end-of-life", terminated="end-of-life")
    loss.make_value_estimator(gamma=config.gamma)
    # HardUpdate copies on the call after `interval` counted ones: interval n - 1 gives period n.
    period = max(1, round(config.target_update_frames / config.train_every))
    return loss, HardUpdate(loss, value_network_update_interval=period - 1)


# --------------------------------------------------------------------------- train


def train(
    config: TrainConfig,
    *,
    progress: bool = False,
    resume: bool = True,
    callback: Callable[[dict[str, float]], Any] | None = None,
) -> Path:
    """Train one DQN agent; resume its run folder's checkpoint if there is one.

    Args:
        config: The run's settings.
        progress: Show a tqdm progress bar (frames per second, raw episode
            reward, violations per episode).
        resume: Continue from ``checkpoint.pt`` when the run folder has one;
            ``False`` deletes the folder's previous outputs and starts over.
        callback: Called with each ``metrics.csv`` row (a dict); if it returns
            ``True``, training stops after saving a checkpoint (resume later
            with the same config). An exception it raises stops training
            without one, as a crash would.

    Returns:
        The run folder (see the module docstring for its files).

    Raises:
        ConfigError: If the config has a learned potential with worker processes,
            the checkpoint's config differs in a field outside
            :data:`RESUMABLE_FIELDS`, the device is not available, the game's
            observations do not fit its network, or the logger is unavailable
            (all before any file is written).
        ValueError: If the game or a constraint is unknown or does not fit.

    Example:
        >>> import tempfile
        >>> config = TrainConfig.from_preset(
        ...     "minatar", total_frames=64, init_random_frames=32, batch_size=8,
        ...     num_envs=1, frames_per_batch=8, log="none", output_dir=tempfile.mkdtemp())
        >>> run_dir = train(config)
        >>> sorted(p.name for p in run_dir.iterdir())
        ['checkpoint.pt', 'config.json', 'final.pt', 'metrics.csv']
    """
    learn_after = max(config.batch_size, min(config.init_random_frames, config.buffer_size))
    if config.total_frames <= learn_after:
        logger.warning("%s <= %d (the buffer size at which learning starts: "
                       "max(batch_size, min(init_random_frames, buffer_size))): the run makes "
                       "no gradient update.", setting("total_frames", config.total_frames),
                       learn_after)
    run = runs.open_run(config, resume=resume)  # checks everything before touching a file
    if run.finished:
        return run.path
    with runs.cpu_settings(config.num_threads):
        return _train(config, run.path, run.checkpoint, progress=progress, callback=callback)


class _Learner:
    """Replay buffer, DQN loss, optimizer, target updates and the update schedule."""

    def __init__(self, config: TrainConfig, value_network: TensorDictModuleBase, action_spec,
                 penalty: LagrangianPenalty | None = None):
        self.config, self.penalty = config, penalty
        self.loss, self.target_updater = _loss(config, value_network, action_spec)
        self.params = list(self.loss.parameters())
        fused = torch.device(config.device).type in ("cpu", "cuda")
        self.optimizer = torch.optim.Adam(self.params, lr=config.lr, fused=fused)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(config.buffer_size, device=config.device))
        self.stored = self.loss.in_keys  # what the loss reads, at the root and in "next"
        if penalty is not None:  # and the costs, priced by the multiplier when sampled
            self.stored = [*self.stored, *penalty.cost_keys]
        self.learn_after = max(config.batch_size,
                               min(config.init_random_frames, config.buffer_size))
        self.updates, self.credit, self.learning = 0, 0.0, False
        self.loss_sum, self.window_updates = torch.zeros(()), 0

    def add(self, data: TensorDictBase) -> None:
        """Store a flat batch of transitions and earn one update per ``train_every`` of them."""
        self.buffer.extend(data.select(*self.stored))
        if len(self.buffer) >= self.learn_after:
            new = data.numel() if self.learning else len(self.buffer) - self.learn_after
            self.credit += new / self.config.train_every
            self.learning = True

    def learn(self) -> None:
        """Run the updates earned so far."""
        n, size = int(self.credit), self.config.batch_size
        if n == 0:
            return
        # One draw for all n minibatches: the same distribution as n draws (uniform, with
        # replacement, from the same buffer), for a fraction of the cost.
        batches = self.buffer.sample(n * size)
        if self.penalty is not None:  # a Lagrangian method: r - lambda . cost
            batches = self.penalty.apply(batches)
        for i in range(n):
            loss = self.loss(batches[i * size:(i + 1) * size])["loss"]
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.config.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(self.params, self.config.max_grad_norm)
            self.optimizer.step()
            self.target_updater.step()
            self.loss_sum += loss.detach()
        self.updates += n
        self.window_updates += n
        self.credit -= n

    def mean_loss(self) -> float:
        """Mean loss since the last call (NaN without updates)."""
        out = float(self.loss_sum) / self.window_updates if self.window_updates else math.nan
        self.loss_sum.zero_()
        self.window_updates = 0
        return out

    def state_dict(self) -> dict[str, Any]:
        state = {"updates": self.updates, "credit": self.credit, "loss": self.loss.state_dict(),
                 "optimizer": self.optimizer.state_dict(),
                 "target_updater": self.target_updater.state_dict()}
        if self.config.checkpoint_buffer and len(self.buffer):
            state["buffer"] = self.buffer.state_dict()  # storage, write cursor, sampler
        if self.penalty is not None:
            state["multiplier"] = self.penalty.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.target_updater.load_state_dict(state["target_updater"])
        self.updates, self.credit = int(state["updates"]), float(state["credit"])
        if self.penalty is not None:
            self.penalty.load_state_dict(state["multiplier"])
        if "buffer" in state:  # saved with checkpoint_buffer: learn on without refilling
            self.buffer.load_state_dict(state["buffer"])
            self.learning = len(self.buffer) >= self.learn_after


def _train(config: TrainConfig, run_dir: Path, state: dict | None, *, progress: bool,
           callback: Callable[[dict[str, float]], Any] | None) -> Path:
    frames = 0 if state is None else int(state["frames"])
    torch.manual_seed(config.seed)
    random.seed(config.seed)
    np.random.seed(config.seed)
    constraints = make_constraints(config)
    # a resumed run plays new episodes: its envs get a seed derived from the frame count
    factory = runs.EnvFactory(
        config, constraints, config.seed if frames == 0 else (config.seed * 7919 + frames) % 2**31)
    env = factory()
    shaping = runs.potential_shaping(env)
    agent = make_agent(config, env, constraints)
    learner = _Learner(config, agent.value_network, env.full_action_spec_unbatched["action"],
                       LagrangianPenalty.from_config(config, constraints))
    if state is not None:
        learner.load_state_dict(state["learner"])
        if shaping is not None and state.get("potential") is not None:
            shaping.load_state_dict(state["potential"])
        runs.set_rng_state(state["rng"])
        logger.info("Resuming %s from frame %d (%d updates).", run_dir, frames, learner.updates)
    egreedy = agent.policy[-1]
    egreedy.eps.fill_(epsilon_at(config, frames))

    def save(path: Path, **extra: Any) -> None:
        atomic_save({"format": runs.CHECKPOINT_FORMAT, "config": config.to_dict(), "frames": frames,
                     "updates": learner.updates, "model": agent.q_actor.state_dict(), **extra},
                    path)

    stopped = False
    if frames < config.total_frames:
        metrics = runs.Metrics(run_dir / "metrics.csv", [c.name for c in constraints],
                               runs.make_logger(config, run_dir), frames)
        if frames == 0 and metrics.logger is not None:
            metrics.logger.log_hparams(config.to_dict())
        count_keys = [c.count_key for c in constraints]
        collector = runs.make_collector(config, factory, env, agent.policy)
        schedule = runs.RunSchedule(config, metrics, frames, progress=progress, callback=callback)
        try:
            for data in collector:
                data = data.reshape(-1)
                frames += data.numel()
                metrics.add_batch(data, count_keys)
                learner.add(data)
                if learner.penalty is not None and learner.penalty.update(data) is not None:
                    learner.penalty.log(metrics.logger, frames)
                learner.learn()
                egreedy.eps.fill_(epsilon_at(config, frames))
                if config.num_workers:
                    collector.update_policy_weights_()
                schedule.advance(frames)
                if schedule.row_due():
                    schedule.write_row(learner.updates, learner.mean_loss(), float(egreedy.eps))
                if schedule.checkpoint_due():
                    save(run_dir / "checkpoint.pt", learner=learner.state_dict(),
                         rng=runs.rng_state(),
                         potential=None if shaping is None else shaping.state_dict())
                if schedule.stopped or schedule.done:
                    break
        finally:
            collector.shutdown()
            schedule.close()
        stopped = schedule.stopped
    else:
        env.close()
    if not stopped:
        save(run_dir / "final.pt", versions=runs.package_versions())
        logger.info("Trained %s: %d frames, %d updates.", run_dir, frames, learner.updates)
    return run_dir


# --------------------------------------------------------------------------- load


def load_agent(
    run_dir: str | Path, *, device: str = "cpu"
) -> tuple[TrainConfig, TensorDictModuleBase]:
    """The config and the trained greedy Q-value actor of a run.

    Reads ``final.pt``, or ``checkpoint.pt`` for a run that has not finished.

    Args:
        run_dir: A run folder written by :func:`train`.
        device: Where the actor is placed.

    Returns:
        ``(config, q_actor)``: ``q_actor`` is the unmasked Q-value actor for envs
        from :func:`~torchrl_fl.experiments.envs.make_env` with the config's game,
        constraints and method (wrap it in a ``ConstraintEnforcer`` to enforce).

    Raises:
        CheckpointError: If the folder has neither file, or the file is damaged.
        ConfigError: If ``device`` is not available here.

    Example:
        >>> import tempfile
        >>> config = TrainConfig(total_frames=16, init_random_frames=16, num_envs=1,
        ...                      frames_per_batch=8, log="none", output_dir=tempfile.mkdtemp())
        >>> config2, actor = load_agent(train(config))
        >>> config2 == config, type(actor).__name__
        (True, 'QValueActor')
    """
    check_device(device)
    run_dir = Path(run_dir)
    final, ckpt = run_dir / "final.pt", run_dir / "checkpoint.pt"
    if not final.exists() and not ckpt.exists():
        raise CheckpointError(f"{run_dir} has no final.pt or checkpoint.pt: expected a run "
                              f"folder written by {runs.train_command()}.")
    saved = load_checkpoint(final if final.exists() else ckpt, device=device)
    config = TrainConfig.from_dict(saved["config"])
    constraints = make_constraints(config)
    env = make_env(config.game, constraints, **{**runs.env_kwargs(config, training=False),
                                                "num_envs": 1})
    try:
        agent = make_agent(config.replace(device=device, enforce_train=False), env, constraints)
    finally:
        env.close()
    agent.q_actor.load_state_dict(saved["model"])
    return config, agent.q_actor.eval()

