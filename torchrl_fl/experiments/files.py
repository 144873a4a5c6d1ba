"""The application's files: atomic writes, checked JSON reads, their timestamps.

Every file the application writes goes through :func:`atomic_write`: a
temporary file in the destination folder (named ``.<name>.<pid>.<random>.tmp``
after the writing process), flushed and fsynced, then moved over the
destination with :func:`os.replace`, so a reader (or a resumed run) sees the old
file or the new one, never half of one. A killed run therefore always leaves a
loadable file; the temporary file it was writing is removed by the next write
of the same file (:func:`remove_stale_temp_files`), never while its writer
lives. A written file gets the mode an ordinary write would give it: the
mode of the file it replaces, else ``0o666`` less the umask (not the ``0o600``
of a temporary file). :func:`read_json` turns a missing, unreadable or invalid
file into the caller's error class; :func:`check_writable` tries a destination
before any work, so a path that cannot be created or written is refused in one
line rather than after the work it would have kept. :func:`utc_now` is the
timestamp written into files (sessions, reports).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
import tempfile
import time
from collections.abc import Callable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any

from torchrl_fl.errors import TorchrlFLError

__all__ = [
    "DestinationError",
    "atomic_save",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "check_writable",
    "read_json",
    "remove_stale_temp_files",
    "utc_now",
]

# ``.<name>.<pid>.<random>.tmp``: the pid of the writer, so a stale one can be told apart.
_TEMP_WITH_PID = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[A-Za-z0-9_]+\.tmp$")
# ``.<name>.<random>.tmp``, as written before the pid was in the name: stale once this old.
_TEMP_WITHOUT_PID = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")
_TEMP_WITHOUT_PID_STALE_S = 3600.0


class DestinationError(TorchrlFLError):
    """An output path that cannot be created or written (see :func:`check_writable`)."""


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temp_files(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Remove the temporary files that killed writers left in ``folder``.

    Every atomic write names its temporary file ``.<name>.<pid>.<random>.tmp``
    after the process writing it; one whose process no longer exists can never
    be finished, so it is removed. A file of a live process (this one included)
    is left alone, and so is every other file, except a temporary file named
    the older way (``.<name>.<random>.tmp``, no pid) untouched for an hour:
    no write takes that long.

    Args:
        folder: The folder (a run folder, ``results_dir/agents``, ...).
        name: Only the temporary files of this destination name (e.g. ``"checkpoint.pt"``).

    Returns:
        The files removed.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / ".c.pt.999999999.abc.tmp").write_bytes(b"half")
        >>> [p.name for p in remove_stale_temp_files(d)]
        ['.c.pt.999999999.abc.tmp']
    """
    folder = Path(folder)
    removed = []
    try:
        entries = list(folder.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return removed
    now = time.time()
    for entry in entries:
        match = _TEMP_WITH_PID.match(entry.name)
        if match is not None:
            stale = not _pid_alive(int(match["pid"]))
        else:
            match = _TEMP_WITHOUT_PID.match(entry.name)
            if match is None:
                continue
            try:
                stale = now - entry.stat().st_mtime > _TEMP_WITHOUT_PID_STALE_S
            except FileNotFoundError:
                continue
        if (name is None or match["name"] == name) and stale and entry.is_file():
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
                removed.append(entry)
    return removed


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the platform allows opening a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    """This process's umask (read without changing it where ``/proc`` says it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: read it by setting it, and set it back at once
    os.umask(mask)
    return mask


def _new_file_mode(path: Path) -> int:
    """The mode an ordinary write of ``path`` gives: the old file's, else 0o666 less the umask."""
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except OSError:
        return 0o666 & ~_umask()


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(file)`` on a temporary file next to ``path``, then move it over ``path``.

    The one atomic write of the application: every helper below goes through
    it. The temporary file is fsynced before :func:`os.replace`, removed on any
    error, and named after this process (see :func:`remove_stale_temp_files`,
    which runs first, for the destination's leftovers of killed writers). The
    file gets the mode of the file it replaces, or ``0o666`` less the umask for a
    new one, as an ordinary ``open(path, "w")`` would (the temporary file's own
    mode is ``0o600``); missing folders get ``0o777`` less the umask.

    Args:
        path: Destination; missing parent folders are created.
        write: Writes the content to the binary file it is given.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.bin"
        >>> atomic_write(p, lambda f: f.write(b"ab")).read_bytes()
        b'ab'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                               dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), _new_file_mode(path))
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)
    return path


def check_writable(path: str | os.PathLike, what: str = "Output path", *,
                   folder: bool = False) -> Path:
    """Refuse a destination that cannot be created and written, before any work is done.

    The folder that will hold the file (or, with ``folder``, the folder
    itself) is made if missing and a temporary file is written in it, as
    :func:`atomic_write` will; both are removed again, so a destination that
    passes leaves no trace. Trying is the only test that holds everywhere:
    permission bits say nothing to root, and a read-only or virtual file
    system (``/proc``) refuses what they allow.

    Args:
        path: The file (or, with ``folder``, the folder) to be written.
        what: How the user gave it, for the message (``"--output-dir"``,
            ``"results_dir of study.json"``).
        folder: The path is a folder to create or write into, not a file.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DestinationError: If the path is empty, is a folder where a file is
            expected (or the reverse), lies under a file, or a folder of it
            cannot be created or written.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> check_writable(d / "new" / "results.json", "-o").name, list(d.iterdir())
        ('results.json', [])
        >>> check_writable("/proc/runs", "--output-dir", folder=True)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.files.DestinationError: --output-dir '/proc/runs': cannot create ...
    """
    kind = "folder" if folder else "file"
    if not str(path).strip():
        raise DestinationError(f"{what} is empty: expected a {kind} path.")
    target = Path(path)
    shown = repr(str(path))
    if target.exists() and target.is_dir() != folder:
        raise DestinationError(f"{what} {shown} is a {'file' if folder else 'folder'}: "
                               f"expected a {kind} path.")
    home = target if folder else target.parent
    missing = []
    existing = home
    while not existing.exists() and existing != existing.parent:
        missing.append(existing)
        existing = existing.parent
    if not existing.is_dir():
        raise DestinationError(f"{what} {shown} lies under {str(existing)!r}, which is a file: "
                               "expected a path in a folder.")
    created: list[Path] = []
    try:
        for folder_path in reversed(missing):
            try:
                folder_path.mkdir()
            except FileExistsError:  # made meanwhile by another process
                continue
            except OSError as err:
                raise DestinationError(
                    f"{what} {shown}: cannot create the folder {str(folder_path)!r} "
                    f"({err.strerror or err}): expected a path where this process can create "
                    "folders and write files.") from None
            created.append(folder_path)
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name or 'probe'}.{os.getpid()}.",
                                       suffix=".tmp", dir=home)
        except OSError as err:
            raise DestinationError(
                f"{what} {shown}: {str(home)!r} is not writable ({err.strerror or err}): "
                "expected a folder this process can write files in.") from None
        os.close(fd)
        os.unlink(tmp)
    finally:
        for folder_path in reversed(created):
            with contextlib.suppress(OSError):
                folder_path.rmdir()
    return target


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically.

    The bytes go to a temporary file in the same folder, which is fsynced and
    then moved over ``path`` with :func:`os.replace`; on any error the
    temporary file is removed and ``path`` is left as it was.

    Args:
        path: Destination; missing parent folders are created.
        data: The content.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.bin"
        >>> atomic_write_bytes(p, b"abc").read_bytes()
        b'abc'
    """
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically, like :func:`atomic_write_bytes`.

    Args:
        path: Destination.
        text: The content.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.txt"
        >>> atomic_write_text(p, "hi").read_text()
        'hi'
    """
    return atomic_write_bytes(path, text.encode("utf-8"))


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
    import torch  # lazy: the results and the CLI write files through this module without torch

    return atomic_write(path, lambda f: torch.save(obj, f))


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
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, allow_nan=False)
                             + "\n")


def read_json(
    path: str | os.PathLike, *, error: type[Exception] | None = None, what: str = "JSON file",
    fix: str = "",
) -> Any:
    """Read a JSON file written by :func:`atomic_write_json`.

    Args:
        path: The file.
        error: Raise this, with a message that names the file, when the file
            is missing, is a folder, cannot be read or is not valid JSON
            (default: the underlying error).
        what: What the file is, for that message ("Study file", ...).
        fix: What to do about a file that is there but cannot be used, appended to
            that message ("delete it to ...").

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
    then = f": {fix}." if fix else "."
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{what} {str(path)!r} does not exist.") from None
    except IsADirectoryError:
        raise error(f"{what} {str(path)!r} is a folder, not a JSON file{then}") from None
    except OSError as err:
        raise error(f"{what} {str(path)!r} cannot be read ({err.strerror or err}){then}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{what} {str(path)!r} is not valid JSON ({err}){then}") from None


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second (``2026-01-01T00:00:00+00:00``)."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
