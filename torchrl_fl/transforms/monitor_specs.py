"""The specs a constraint monitor declares, and the checks it makes on the env's specs.

The :class:`~torchrl_fl.transforms.ConstraintMonitor` declares its DFA state
and violation count in the observation **and** the state spec (as
``StepCounter`` does, so that batched envs pass them to their workers), and its
violation flag, cost, combined mask, tally and fallback flag in the observation
spec. Before it declares them, it reads what the env (and the transforms before
it) declare: a mask there written by monitors upstream is joined, and must come
with its tally; a mask the env writes itself is never overwritten.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from tensordict.utils import NestedKey
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Compose, VecGymEnvTransform

from torchrl_fl.constraint import ConstraintError

if TYPE_CHECKING:
    from torchrl_fl.transforms.monitor import ConstraintMonitor

__all__ = ["declare_outputs", "joins_upstream_mask", "state_specs", "vectorized_gym"]


def joins_upstream_mask(monitor: ConstraintMonitor, observation_spec: Composite) -> bool:
    """Whether monitors upstream write ``monitor.mask_key``; refuse what cannot be combined.

    Raises:
        ConstraintError: If a mask has the wrong number of actions, the env's
            mask is not declared, the env declares ``mask_key`` itself, another
            monitor's tally or flag is at these keys for another mask, or the
            mask upstream comes without the tally the joint rule needs.
    """
    who, n = monitor.owner, monitor.constraint.num_actions
    for key in (monitor.mask_key, monitor.env_mask_key):
        spec = None if key is None else observation_spec.get(key, None)
        if spec is not None and spec.shape[-1] != n:
            raise ConstraintError(
                f"{who}: the env declares {key!r} with shape {tuple(spec.shape)}; expected "
                f"last dim {n} (the number of actions)."
            )
    if monitor.env_mask_key is not None and (
        observation_spec.get(monitor.env_mask_key, None) is None
    ):
        raise ConstraintError(
            f"{who}: env_mask_key={monitor.env_mask_key!r} is not in the env's observation "
            f"spec; expected one of {list(observation_spec.keys(True, True))}."
        )
    existing = observation_spec.get(monitor.mask_key, None)
    upstream = existing is not None and (
        observation_spec.get(monitor.mask_fallback_key, None) is not None
    )
    if existing is not None and not upstream:
        raise ConstraintError(
            f"{who}: the env declares {monitor.mask_key!r} itself (no ConstraintMonitor "
            "upstream writes it), and a monitor never writes into a key the env reads. "
            f"Keep them apart: ConstraintMonitor(..., env_mask_key={monitor.mask_key!r}, "
            "mask_key=('constraints', 'action_mask')), and ActionMask(action_key="
            f"{monitor.action_key!r}, mask_key=('constraints', 'action_mask'))."
        )
    tally = observation_spec.get(monitor.tally_key, None)
    if not upstream and (tally is not None or observation_spec.get(
            monitor.mask_fallback_key, None) is not None):
        raise ConstraintError(
            f"{who}: {monitor.tally_key!r} or {monitor.mask_fallback_key!r} is already "
            f"written upstream, by a monitor whose mask is not at {monitor.mask_key!r}; "
            "monitors with separate masks need separate tally_key and mask_fallback_key."
        )
    if upstream and tally is None:
        raise ConstraintError(
            f"{who}: the mask {monitor.mask_key!r} written upstream comes without its "
            f"tally {monitor.tally_key!r}, which the joint rule needs to combine the masks. "
            "Declare it: pass write_tally=True to the monitor upstream that writes "
            f"{monitor.mask_key!r} (inside a batched env's workers too), or monitor the "
            "constraints together with ConstraintSet([...])."
        )
    return upstream


def declare_outputs(monitor: ConstraintMonitor, observation_spec: Composite,
                    writes_tally: bool) -> None:
    """Declare the mask, tally, flag, violation and cost entries in ``observation_spec``."""
    batch = observation_spec.shape
    device = observation_spec.device
    n = monitor.constraint.num_actions
    if monitor.mask_key is not None:
        observation_spec[monitor.mask_key] = Binary(
            n=n, shape=(*batch, n), device=device, dtype=torch.bool
        )
        if writes_tally:
            observation_spec[monitor.tally_key] = Unbounded(
                shape=(*batch, 2, n), device=device, dtype=torch.float32
            )
        observation_spec[monitor.mask_fallback_key] = Categorical(
            2, shape=(*batch, 1), device=device, dtype=torch.bool
        )
    observation_spec[monitor.violation_key] = Categorical(
        2, shape=(*batch, 1), device=device, dtype=torch.bool
    )
    if monitor.cost_key is not None:
        observation_spec[monitor.cost_key] = Unbounded(
            shape=(*batch, 1), device=device, dtype=torch.float32
        )


def state_specs(monitor: ConstraintMonitor, batch: Sequence[int],
                device: Any) -> dict[NestedKey, Any]:
    """The specs of the entries carried from step to step: the DFA state and the count."""
    specs: dict[NestedKey, Any] = {
        monitor.state_key: Categorical(
            monitor.constraint.num_states, shape=tuple(batch), device=device, dtype=torch.int64
        )
    }
    if monitor.count_key is not None:
        specs[monitor.count_key] = Bounded(
            low=0, high=torch.iinfo(torch.int64).max, shape=(*batch, 1),
            device=device, dtype=torch.int64,
        )
    return specs


def vectorized_gym(env: Any) -> bool:
    """Whether ``env`` wraps a gymnasium vector env (TorchRL adds a VecGymEnvTransform)."""
    transform = getattr(env, "transform", None)
    if transform is None:
        return False
    transforms = list(transform) if isinstance(transform, Compose) else [transform]
    return any(isinstance(t, VecGymEnvTransform) for t in transforms)
