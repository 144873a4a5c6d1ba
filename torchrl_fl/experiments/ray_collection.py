"""Distributed collection: an agent's env workers as Ray actors, through TorchRL's ``RayCollector``.

With ``collector="ray"`` (a :class:`~torchrl_fl.experiments.config.TrainConfig`
field), the DQN and PPO recipes collect their data with
:class:`torchrl.collectors.distributed.RayCollector` instead of worker
processes of its own: ``num_workers`` remote collectors, each a Ray actor that
builds its envs from the recipe's env factory (the whole stack, constraint
monitors included, so the DFA states, masks and violation flags are computed
next to the env and travel with the data) and steps them with a copy of the
collection policy (DQN's enforcer and epsilon-greedy exploration, or PPO's
masked actor). Collection is
synchronous: each iteration gathers one batch from every actor and stacks them
(``[workers, envs, steps]``); after each iteration the learner sends the
policy's weights (and buffers: epsilon, the enforcer's tables) to every actor
through TorchRL's ``RayWeightSyncScheme``.

The actors run wherever the Ray cluster has a free CPU: on this machine's Ray
(started on demand, :data:`~torchrl_fl.experiments.ray_sweep.LOCAL_RAY`, with
one CPU per worker), on the cluster named by the ``RAY_ADDRESS`` environment
variable, or, inside a sweep on the Ray backend, on the cluster the sweep's task
runs on (the agent's task holds its own CPUs; each collector actor asks for one more).

"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from torchrl_fl.experiments.config import ConfigError
from torchrl_fl.experiments.flags import setting
from torchrl_fl.experiments.ray_sweep import LOCAL_RAY, require_ray, routed_token_notice

__all__ = ["ray_collector", "ray_init_config"]

logger = logging.getLogger(__name__)


def ray_init_config(num_cpus: int) -> dict[str, Any]:
    """How the collector joins or starts Ray when none is initialised in this process.

    Args:
        num_cpus: CPUs of a local Ray started for the collector (one per worker).

    Returns:
        ``ray.init`` keyword arguments: the cluster at ``$RAY_ADDRESS`` when it is
        set, else a small local Ray (:data:`~torchrl_fl.experiments.ray_sweep.LOCAL_RAY`).
    """
    address = os.environ.get("RAY_ADDRESS")
    if address:
        return {"address": address, "logging_level": logging.WARNING}
    # the actors' output (TorchRL prints each remote collector) stays in Ray's log files
    return {"num_cpus": num_cpus, **LOCAL_RAY, "log_to_driver": False}


def ray_collector(
    env_fns: Sequence[Callable[[], Any]],
    policy: Any,
    *,
    frames_per_batch: int,
    total_frames: int,
    collector_kwargs: Mapping[str, Any] | None = None,
    remote_config: Mapping[str, Any] | None = None,
):
    """A synchronous ``RayCollector`` with one remote collector per env factory.

    Args:
        env_fns: One picklable ``() -> env`` per remote collector (each builds its
            whole env stack, monitors included, in its actor).
        policy: The collection policy (an ``nn.Module``: its weights and buffers are
            what :meth:`update_policy_weights_` sends), or ``None`` for random actions.
        frames_per_batch: Frames per iteration, summed over the remote collectors (a
            multiple of ``len(env_fns)``).
        total_frames: Frames after which the collector stops (> 0).
        collector_kwargs: Further arguments of each remote ``Collector`` (devices,
            ``track_traj_ids``, ...).
        remote_config: Ray resources of each actor (default one CPU, no GPU).

    Returns:
        The :class:`~torchrl.collectors.distributed.RayCollector`; each batch has the
        batch dims ``[workers, *env batch, steps]``. Shut it down with ``shutdown()``
        (which also stops a Ray it started).

    Raises:
        StudyError: If ``ray`` is not installed (the message says how to install it).
        ConfigError: If ``frames_per_batch`` does not split evenly over the workers,
            ``total_frames`` is not positive, or the policy has parameters off the CPU (the
            actors ask for no GPU and run their copy of the policy on the CPU; a learner on
            a GPU is not supported yet).
    """
    require_ray("collector")
    # lazy, after require_ray: TorchRL's Ray collector needs the optional ray package
    from torchrl.collectors import Collector
    from torchrl.collectors.distributed import RayCollector

    workers = len(env_fns)
    if workers < 1 or frames_per_batch % workers:
        raise ConfigError(f"frames_per_batch={frames_per_batch} must be a multiple of the "
                          f"number of remote collectors ({workers}), which must be >= 1.")
    if total_frames < 1:
        raise ConfigError(f"{setting('total_frames', total_frames)} must be >= 1 for a "
                          "RayCollector.")
    devices = sorted({str(t.device) for t in getattr(policy, "parameters", list)()
                      if t.device.type != "cpu"})
    if devices:
        raise ConfigError(f"The RayCollector's actors run the policy on the CPU, but its "
                          f"parameters are on {devices}: expected device='cpu' with "
                          "collector='ray' (or collector='local' on a GPU).")
    remote = {"num_cpus": 1, "num_gpus": 0, **(remote_config or {})}
    logger.info("RayCollector: %d remote collectors, %d frames per batch.", workers,
                frames_per_batch)
    with routed_token_notice():  # it starts a local Ray when none is initialised
        collector = RayCollector(
            list(env_fns), policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
            collector_class=Collector, collector_kwargs=dict(collector_kwargs or {}), sync=True,
            remote_configs=remote, ray_init_config=ray_init_config(workers))
    if policy is not None:
        collector.update_policy_weights_(policy)  # the actors start from the learner's weights
    return collector
