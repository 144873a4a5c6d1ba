"""The training checkpoint format, and the errors of files that cannot be used.

Checkpoints are written atomically (:func:`torchrl_fl.experiments.files.atomic_save`),
so a killed run always leaves a loadable ``checkpoint.pt``. Reading is checked:
:func:`load_checkpoint` refuses a missing, truncated or corrupt checkpoint, or
one that lacks a field, with a :class:`CheckpointError` that names the file and
what to do.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

from torchrl_fl.errors import TorchrlFLError

__all__ = [
    "CheckpointError",
    "ResultsError",
    "load_checkpoint",
    "verify_checkpoint",
]


class ResultsError(TorchrlFLError):
    """A results, run or study-record file that is missing, unreadable or has another layout.

    Defined here, beside the checkpoint reader that raises its subclass, and
    re-exported by :mod:`torchrl_fl.experiments.results`, which raises it too.
    """


class CheckpointError(ResultsError):
    """A ``checkpoint.pt`` or ``final.pt`` that is truncated, corrupt or lacks a field.

    The message names the file and says what to do about it.
    """


#: What each file of a run folder must hold, and what to do when it is damaged.
_CHECKPOINT_FIELDS: dict[str, tuple[tuple[str, ...], str]] = {
    "checkpoint.pt": (("config", "frames", "model", "learner", "rng"),
                      "delete it to train the run again from frame 0 (final.pt, if sound, "
                      "still evaluates)"),
    "final.pt": (("config", "frames", "model"),
                 "delete it and train again: the run resumes from checkpoint.pt and writes "
                 "final.pt anew"),
}


def _damaged(path: Path, problem: str) -> CheckpointError:
    advice = _CHECKPOINT_FIELDS.get(path.name, ((), "delete it or restore it from a copy"))[1]
    return CheckpointError(f"Checkpoint {str(path)!r} {problem}: {advice}.")


def load_checkpoint(path: str | os.PathLike, *, device: str = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`~torchrl_fl.experiments.files.atomic_save`.

    Tensors are mapped to ``device``.

    Checkpoints hold only tensors and plain Python data, so they load with
    ``weights_only=True``. The file is checked before it is trusted: it must
    load, be a dict and, for a run folder's ``checkpoint.pt`` and ``final.pt``,
    hold the fields training and evaluation read (``config`` as a dict,
    ``frames`` as an int, the model, ...).

    Args:
        path: The checkpoint file.
        device: Where tensors are mapped.

    Returns:
        The saved dictionary.

    Raises:
        CheckpointError: If the file does not exist, is truncated, corrupt, a folder, or lacks a
            field (the message names the file and what to do about it).

    Example:
        >>> import tempfile, pathlib, torch
        >>> from torchrl_fl.experiments.files import atomic_save
        >>> p = atomic_save({"frames": 3}, pathlib.Path(tempfile.mkdtemp()) / "c.pt")
        >>> load_checkpoint(p)["frames"]
        3
        >>> _ = p.write_bytes(p.read_bytes()[:40])
        >>> load_checkpoint(p)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.checkpoint.CheckpointError: Checkpoint '...c.pt' is unreadable ...
    """
    import pickle

    import torch

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"Checkpoint {str(path)!r} does not exist.")
    if path.is_dir():
        raise _damaged(path, "is a folder, not a checkpoint file")
    try:
        # torch warns about what it reads in a damaged file too: those warnings are kept
        # back, and shown only if the file loads.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            state = torch.load(path, map_location=device, weights_only=True)
    except (EOFError, pickle.UnpicklingError, RuntimeError, ValueError, KeyError, IndexError,
            TypeError, AttributeError, OSError) as err:
        detail = " ".join(str(err).split()).split(". ")[0][:160].rstrip(".") or "no detail"
        raise _damaged(path, f"is unreadable (truncated or corrupt: {type(err).__name__}: "
                             f"{detail})") from None
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not isinstance(state, dict):
        raise _damaged(path, f"holds a {type(state).__name__}, not a checkpoint dict")
    required = _CHECKPOINT_FIELDS.get(path.name, ((), ""))[0]
    missing = [k for k in required if k not in state]
    if missing:
        raise _damaged(path, f"lacks the field(s) {missing}")
    if "config" in required and not isinstance(state["config"], dict):
        raise _damaged(path, f"holds a config of type {type(state['config']).__name__}, "
                             "not a dict")
    if "frames" in required and (isinstance(state["frames"], bool)
                                 or not isinstance(state["frames"], int)):
        raise _damaged(path, f"holds frames={state['frames']!r}, not an int")
    return state


def verify_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` exists, checked by :func:`load_checkpoint` when it does.

    Args:
        path: A checkpoint file (``final.pt``, ``checkpoint.pt``).

    Returns:
        ``False`` if there is no such file, ``True`` if it is a sound checkpoint.

    Raises:
        CheckpointError: If the file exists but is damaged (the message says what to do).

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> verify_checkpoint(d / "final.pt")
        False
    """
    path = Path(path)
    if not path.exists():
        return False
    load_checkpoint(path)
    return True
