"""Atomic file writes and the training checkpoint format.

Every file a run writes goes to a temporary file in the destination folder, is
flushed and fsynced, and is then moved over the destination with
:func:`os.replace`, so a reader (or a resumed run) sees the old file or the new
one, never half of one. A killed run therefore always leaves a loadable
``checkpoint.pt``.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_save", "atomic_write_json", "load_checkpoint", "read_json"]


def _atomic_replace(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(file)`` on a temporary file next to ``path``, then move it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)``, atomically.

    Args:
        obj: Anything :func:`torch.save` accepts (state dicts, tensors, plain data).
        path: Destination; missing parent folders are created.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Example:
        >>> import tempfile, pathlib, torch
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.pt"
        >>> _ = atomic_save({"w": torch.ones(2)}, p)
        >>> torch.load(p)["w"]
        tensor([1., 1.])
    """
    import torch

    return _atomic_replace(path, lambda f: torch.save(obj, f))


def atomic_write_json(path: str | os.PathLike, obj: Mapping[str, Any] | list) -> Path:
    """Write ``obj`` as indented, key-sorted JSON (plus a newline), atomically.

    Args:
        path: Destination; missing parent folders are created.
        obj: JSON-serializable data.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        TypeError: If ``obj`` is not JSON-serializable (``path`` is left as it was).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.json"
        >>> read_json(atomic_write_json(p, {"b": 1, "a": [1, 2]}))
        {'a': [1, 2], 'b': 1}
    """
    data = (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode("utf-8")
    return _atomic_replace(path, lambda f: f.write(data))


def read_json(
    path: str | os.PathLike, *, error: type[Exception] | None = None, what: str = "JSON file"
) -> Any:
    """Read a JSON file written by :func:`atomic_write_json`.

    Args:
        path: The file.
        error: Raise this, with a message that names the file, when the file
            is missing or is not valid JSON (default: the underlying error).
        what: What the file is, for that message ("Study file", ...).

    Returns:
        The decoded data.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.json"
        >>> read_json(atomic_write_json(p, [1]))
        [1]
        >>> read_json(p.with_name("y.json"), error=ValueError)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: JSON file '.../y.json' does not exist.
    """
    path = Path(path)
    if error is None:
        return json.loads(path.read_text(encoding="utf-8"))
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{what} {str(path)!r} does not exist.") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{what} {str(path)!r} is not valid JSON: {err}.") from None


def load_checkpoint(path: str | os.PathLike, *, device: str = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`atomic_save` (tensors mapped to ``device``).

    Checkpoints hold only tensors and plain Python data, so they load with
    ``weights_only=True``.

    Args:
        path: The checkpoint file.
        device: Where tensors are mapped.

    Returns:
        The saved dictionary.

    Raises:
        FileNotFoundError: If ``path`` does not exist.

    Example:
        >>> import tempfile, pathlib, torch
        >>> p = atomic_save({"frames": 3}, pathlib.Path(tempfile.mkdtemp()) / "c.pt")
        >>> load_checkpoint(p)["frames"]
        3
    """
    import torch

    return torch.load(Path(path), map_location=device, weights_only=True)
