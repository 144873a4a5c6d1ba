"""Fast TensorDict access for the hot paths, the one place that calls TensorDict's private API.

The public ``get``/``set`` re-validate the key, the value's shape and device
and the tensordict's names on every call, which costs more than a monitor's
tensor ops at small batch sizes. On a plain unlocked :class:`~tensordict.TensorDict`,
and only for the TensorDict versions they were checked on
(:data:`CHECKED_VERSIONS`), the helpers here use its private accessors; they
check what those skip (the batch dims and the device of each value) themselves,
and take the public path for anything else. Every helper has the public-API
path beside its fast path, and setting the environment variable
``TORCHRL_FL_PUBLIC_TENSORDICT=1`` (read at import) or :data:`enabled` to
``False`` makes them all take it.
"""

from __future__ import annotations

import os
from typing import Any

import tensordict
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "CHECKED_VERSIONS", "enabled", "get", "set_entries", "set_entry", "set_str", "writer",
]

#: ``[low, high)`` of the ``tensordict`` versions the private calls were checked on.
CHECKED_VERSIONS = ((0, 14), (0, 15))


def _version(text: str) -> tuple[int, ...]:
    parts = []
    for piece in text.split("+")[0].split(".")[:2]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def _supported(version: str) -> bool:
    low, high = CHECKED_VERSIONS
    return low <= _version(version) < high


#: Whether the fast paths are used (a supported tensordict, and not turned off).
enabled: bool = _supported(tensordict.__version__) and os.environ.get(
    "TORCHRL_FL_PUBLIC_TENSORDICT", ""
) in ("", "0")


def _plain(td: Any) -> bool:
    return enabled and type(td) is TensorDict and not td._is_locked


def _fits(td: TensorDict, value: torch.Tensor) -> bool:
    """What the private setters skip: the batch dims and the device of ``value``."""
    batch = td._batch_size
    if value.shape[: len(batch)] != batch:
        return False
    device = td._device
    return device is None or value.device == device


def get(td: TensorDictBase, key: tuple[str, ...]) -> Any:
    """``td.get(key, None)``."""
    if not (enabled and type(td) is TensorDict):
        return td.get(key, None)
    node: Any = td
    for k in key:
        if type(node) is not TensorDict:
            return node.get(k, None)
        node = node._get_str(k, None)
        if node is None:
            return None
    return node


def set_entry(td: TensorDictBase, key: tuple[str, ...], value: torch.Tensor) -> None:
    """``td.set(key, value)`` (not in place)."""
    if _plain(td) and _fits(td, value):
        td._set_tuple(key, value, inplace=False, validated=True)
    else:
        td.set(key, value)


def set_str(td: TensorDictBase, key: str, value: torch.Tensor) -> None:
    """``td.set(key, value)`` for a string key (not in place)."""
    if _plain(td) and _fits(td, value):
        td._set_str(key, value, inplace=False, validated=True)
    else:
        td.set(key, value)


def writer(td: TensorDictBase, device: Any) -> Any:
    """A ``write(key, value)`` that does ``td.set(key, value)``, for many writes to one ``td``.

    For values that all live on ``device`` (the caller computes them there, e.g.
    from one input of ``td``): the lock and ``td``'s device are checked once
    here; each write with a string key checks the value's batch dims and stores
    it directly.
    """
    if not (enabled and type(td) is TensorDict) or td._is_locked or (
        td._device is not None and td._device != device
    ):
        return td.set
    batch = td._batch_size
    ndim = len(batch)
    store = td._set_str

    def write(key: Any, value: torch.Tensor) -> None:
        if type(key) is str and value.shape[:ndim] == batch:
            store(key, value, inplace=False, validated=True)
        else:
            td.set(key, value)

    return write


def set_entries(td: TensorDictBase, prefix: tuple[str, ...], entries: dict[str, Any]) -> None:
    """``td.set(prefix + (leaf,), value)`` for each entry, building missing sub-tensordicts once."""
    if not (_plain(td) and all(_fits(td, v) for v in entries.values())):
        for leaf, value in entries.items():
            td.set((*prefix, leaf), value)
        return
    node = td
    for depth, k in enumerate(prefix):
        child = node._get_str(k, None)
        if child is None:
            names = td._maybe_names() if td._has_names() else None
            sub = TensorDict._new_unsafe(
                entries, batch_size=td.batch_size, device=td.device, names=names
            )
            for outer in reversed(prefix[depth + 1 :]):
                sub = TensorDict._new_unsafe(
                    {outer: sub}, batch_size=td.batch_size, device=td.device, names=names
                )
            node._set_str(k, sub, inplace=False, validated=True)
            return
        if (
            type(child) is not TensorDict
            or child.is_locked
            or not all(_fits(child, v) for v in entries.values())
        ):
            for leaf, value in entries.items():
                child.set((*prefix[depth + 1 :], leaf), value)
            return
        node = child
    for leaf, value in entries.items():
        node._set_str(leaf, value, inplace=False, validated=True)
