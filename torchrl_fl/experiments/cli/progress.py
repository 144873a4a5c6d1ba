"""What the commands show besides their results: one bar over many runs, notes, errors.

The runs train in other processes and log at INFO; while a bar is shown, the
application's logger is held at WARNING (:func:`quiet_logger`) and what each run
would have said once is printed before the bar (:func:`print_notes`). An error
is shown as its first line (:func:`one_line`).
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

__all__ = ["PROG", "TrainingProgress", "last_frames", "one_line", "print_notes", "quiet_logger"]

PROG = "torchrl-fl"
"""The command's name, which starts its messages."""


class TrainingProgress:
    """One tqdm bar over the frames of all runs, read from their ``metrics.csv`` files.

    The runs train in other processes; each appends a row (with its frame count)
    every ``log_every_frames``, which this bar polls from a thread. It shows after
    half a second, so a sweep that stops at once (a damaged file refused before any
    work) prints its one error line and no bar.
    """

    def __init__(self, configs: Sequence[Any], interval: float = 1.0) -> None:
        from tqdm.auto import tqdm  # lazy: a tenth of a second, for the commands that train

        from torchrl_fl.experiments.training import planned_frames  # lazy: training imports torch

        self.paths = [Path(c.output.output_dir) / c.name / "metrics.csv" for c in configs]
        self.totals = [planned_frames(c) for c in configs]  # whole batches, as the runs train
        self.interval, self.stop = interval, threading.Event()
        self.bar = tqdm(total=sum(self.totals), unit="frame", unit_scale=True,
                        dynamic_ncols=True, smoothing=0.1, delay=0.5,
                        desc=f"training {len(configs)} agents")
        self.thread = threading.Thread(target=self._poll, daemon=True)

    def frames(self) -> int:
        """Frames trained so far, over all runs."""
        return sum(min(last_frames(p), t) for p, t in zip(self.paths, self.totals, strict=True))

    def _poll(self) -> None:
        while not self.stop.wait(self.interval):
            self.bar.update(self.frames() - self.bar.n)

    def __enter__(self) -> TrainingProgress:
        self.bar.update(self.frames())
        self.thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.thread.join()
        self.bar.update(self.frames() - self.bar.n)
        self.bar.close()


def last_frames(metrics_csv: Path) -> int:
    """The frame count of the last complete row of a ``metrics.csv`` (0 if none)."""
    try:
        text = metrics_csv.read_text()
    except OSError:
        return 0
    lines = text.split("\n")[1:-1]  # after the header; the last piece is not a whole row yet
    for line in reversed(lines):
        try:
            return int(float(line.split(",", 1)[0]))
        except ValueError:
            continue
    return 0


def print_notes(configs: Sequence[Any]) -> None:
    """Say once, before a bar hides the runs' own log lines, what the runs will do unasked.

    Each run logs its note (:func:`~torchrl_fl.experiments.training.rounding_note`) at INFO,
    which the bar's quiet logger holds back; the same note for many runs is one line here.
    """
    from torchrl_fl.experiments.training import rounding_note  # lazy: training imports torch

    notes = dict.fromkeys(note for note in map(rounding_note, configs) if note is not None)
    for note in notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)


@contextlib.contextmanager
def quiet_logger(name: str, *, enabled: bool = True) -> Iterator[None]:
    """Raise a logger to WARNING for a while (its INFO lines would break a progress bar).

    Worker processes forked meanwhile inherit the level.
    """
    lg = logging.getLogger(name)
    level = lg.level
    if enabled:
        lg.setLevel(max(lg.getEffectiveLevel(), logging.WARNING))
    try:
        yield
    finally:
        lg.setLevel(level)


def one_line(err: BaseException) -> str:
    """The first non-empty line of an error's message (its type's name if it has none)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return lines[0] if lines else type(err).__name__
