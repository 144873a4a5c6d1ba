"""Clocks and side-by-side runs shared by the benchmark scripts.

The scripts run from the repository root (``python benchmarks/bench_x.py``),
which puts this folder on ``sys.path``; they import it as ``_timing``.

Micro-benchmarks time with :func:`clock`: this process's CPU time by default
(other load on a shared machine barely moves it), wall-clock seconds after
``--wall`` (:func:`micro_args`). Training benchmarks measure both clocks
between two metrics rows of a run (:func:`recipe_fps`) and interleave the two
sides of a comparison (:func:`side_by_side`).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from typing import Any

import torch

_clock: Callable[[], float] = time.process_time


def clock() -> float:
    """Seconds on the benchmark's clock (CPU time unless ``--wall`` was given)."""
    return _clock()


def clock_name() -> str:
    """``"wall"`` or ``"CPU"``: what :func:`clock` measures."""
    return "wall" if _clock is time.perf_counter else "CPU"


def micro_args(doc: str, quick_help: str) -> argparse.Namespace:
    """Parse a micro-benchmark's ``--quick`` and ``--wall``; one torch thread from here on."""
    global _clock
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--wall", action="store_true", help="time in wall-clock seconds")
    args = parser.parse_args()
    if args.wall:
        _clock = time.perf_counter
    torch.set_num_threads(1)
    return args


def clocks() -> tuple[float, float]:
    """(CPU time, wall-clock time) now."""
    return time.process_time(), time.perf_counter()


def fps(frames: int, start: tuple[float, float], end: tuple[float, float]) -> tuple[float, float]:
    """(CPU-time, wall-clock) frames per second between two :func:`clocks` readings."""
    return frames / (end[0] - start[0]), frames / (end[1] - start[1])


def recipe_fps(train: Callable[..., Any], config: Any, warmup: int) -> tuple[float, float]:
    """Steady-state (CPU-time, wall-clock) fps of ``train(config)`` after ``warmup`` frames.

    Measured between the first metrics row at or after ``warmup`` frames and the
    last one, so start-up costs are left out; the run writes to a temporary folder.
    """
    marks: list[tuple[int, tuple[float, float]]] = []

    def callback(row):
        marks.append((int(row["frames"]), clocks()))

    with tempfile.TemporaryDirectory() as out:
        train(config.replace(output_dir=out, log="none"), callback=callback)
    marks = [m for m in marks if m[0] >= warmup]
    (f0, c0), (f1, c1) = marks[0], marks[-1]
    return fps(f1 - f0, c0, c1)


def side_by_side(name_a: str, run_a: Callable[[], tuple[float, float]], name_b: str,
                 run_b: Callable[[], tuple[float, float]], reps: int) -> tuple[float, float]:
    """Median CPU-time fps of each side over ``reps`` interleaved runs (A B A B ...)."""
    a, b = [], []
    for r in range(reps):
        a.append(run_a())
        b.append(run_b())
        print(f"  rep {r}: {name_a} {a[-1][0]:6.0f} fps (wall {a[-1][1]:5.0f})   "
              f"{name_b} {b[-1][0]:6.0f} fps (wall {b[-1][1]:5.0f})", flush=True)
    return statistics.median(x[0] for x in a), statistics.median(x[0] for x in b)
