"""Which config fields change what an agent learns, and how two configs differ in them.

One declaration serves both the training loop (a run resumes from a checkpoint
only if the config differs in :data:`RESUMABLE_FIELDS` at most) and the sweep
(an agent file recorded with another value of a :data:`NOT_LEARNED` field
still counts).

Example:
    >>> from torchrl_fl.experiments.config import TrainConfig
    >>> saved = TrainConfig(lr=1e-3, log_every_frames=10).to_dict()
    >>> config_differences(saved, TrainConfig(lr=1e-4))
    [('lr', 0.001, 0.0001)]
    >>> config_differences(saved, TrainConfig(lr=1e-3), ignore=frozenset())
    [('log_every_frames', 10, 5000)]
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torchrl_fl.experiments.config import TrainConfig

__all__ = ["NOT_LEARNED", "RESUMABLE_FIELDS", "config_differences"]

#: Config fields that do not change what an agent learns: where its files go,
#: how it is logged and checkpointed, what hardware it ran on.
NOT_LEARNED: frozenset[str] = frozenset({
    "checkpoint_every_frames", "checkpoint_buffer", "log", "log_every_frames", "device",
    "num_workers", "collector", "parallel_envs", "num_threads", "output_dir",
})

#: Config fields that may change when a run is resumed: :data:`NOT_LEARNED` and the
#: budget (``total_frames``: a run may be trained on for longer).
RESUMABLE_FIELDS: frozenset[str] = NOT_LEARNED | {"total_frames"}


def config_differences(saved: Mapping[str, Any], config: TrainConfig, *,
                       ignore: frozenset[str] = NOT_LEARNED) -> list[tuple[str, Any, Any]]:
    """The fields outside ``ignore`` in which a saved config differs from ``config``.

    A field the saved config lacks (added to :class:`TrainConfig` later) counts
    as its default.

    Args:
        saved: A config as :meth:`TrainConfig.to_dict` wrote it (a checkpoint's, an
            agent file's).
        config: The config to compare it with.
        ignore: Fields whose values may differ.

    Returns:
        ``(field, saved value, value in config)`` per differing field, in field order.
    """
    defaults = TrainConfig().to_dict()
    return [(k, saved.get(k, defaults[k]), v) for k, v in config.to_dict().items()
            if k not in ignore and saved.get(k, defaults[k]) != v]
