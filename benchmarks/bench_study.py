"""Where the time of one study run goes: env, transforms, policy, replay, loss, optimizer.

Trains one run of the study's settings (``studies/minatar.json``: the
``minatar`` preset and the study's overrides) with :func:`torchrl_fl.experiments.dqn.train`
and profiles it with :mod:`cProfile` in steady state only: profiling starts at
the first metrics row after ``--warmup`` frames (learning has started, start-up
and imports are left out) and stops when training ends. It prints the share of
that time spent in each part of the loop, measured as cumulative time of the
functions that do it:

- collection: the collector's rollout, split into the env step
  (``step_and_maybe_reset``: the MinAtar game through ``GymWrapper``, and the
  TorchRL transforms: monitor, masks, counters) and the policy forward
  (Q-network and epsilon-greedy);
- learning: the replay-buffer sample, the DQN loss forward (online network,
  and the target network's value estimate), ``backward`` and the Adam step;
- the replay-buffer ``extend``.

cProfile slows Python-heavy code more than torch kernels, so the shares are a
guide, not exact; the frames per second with and without the profiler are
printed next to them (wall clock, both in this process, one torch thread).

Run: ``python benchmarks/bench_study.py [--game G] [--method M] [--frames N]``.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time
from pathlib import Path

from torchrl_fl.experiments.dqn import train
from torchrl_fl.experiments.study import load_study

ROOT = Path(__file__).resolve().parents[1]

#: (label, path fragment of the function's file, function name)
PARTS = (
    ("collection (rollout)", "collectors/_single.py", "rollout"),
    ("  env step + transforms", "envs/common.py", "step_and_maybe_reset"),
    ("    MinAtar game (gymnasium)", "minatar/environment.py", "act"),
    ("learning (all updates)", "torchrl_fl/experiments/dqn.py", "_update"),
    ("  replay sample", "replay_buffers/replay_buffers/base.py", "sample"),
    ("  DQN loss forward", "torchrl/objectives/dqn.py", "forward"),
    ("    target value estimate", "objectives/value/advantages.py", "value_estimate"),
    ("  backward", "torch/_tensor.py", "backward"),
    ("  Adam step", "torch/optim/adam.py", "step"),
    ("replay extend", "torchrl_fl/experiments/dqn.py", "_store"),
)


def _cumulative(stats: pstats.Stats, fragment: str, name: str) -> float:
    """Cumulative time of the outermost matching function (nested overrides share a name)."""
    return max((ct for (path, _line, func), (_cc, _nc, _tt, ct, _callers) in stats.stats.items()
                if func == name and fragment in path), default=0.0)


def profile_run(config, warmup: int) -> tuple[pstats.Stats, float, int]:
    """Train ``config``; profile from the first metrics row at or after ``warmup`` frames."""
    prof = cProfile.Profile()
    state = {"on": False, "t0": 0.0, "f0": 0}

    def callback(row):
        if not state["on"] and row["frames"] >= warmup:
            state.update(on=True, t0=time.perf_counter(), f0=int(row["frames"]))
            prof.enable()

    train(config, callback=callback)
    prof.disable()
    elapsed = time.perf_counter() - state["t0"]
    return pstats.Stats(prof), elapsed, config.total_frames - state["f0"]


def plain_fps(config, warmup: int) -> float:
    """Steady-state wall-clock fps of the same run without the profiler."""
    marks = []
    train(config, callback=lambda row: marks.append((row["frames"], time.perf_counter())))
    (f0, t0), (f1, t1) = next(m for m in marks if m[0] >= warmup), marks[-1]
    return (f1 - f0) / (t1 - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", default=str(ROOT / "studies" / "minatar.json"))
    parser.add_argument("--game", default="MinAtar/Breakout-v1")
    parser.add_argument("--constraint", default=None, help="default: the game's first")
    parser.add_argument("--method", default="dfa-onehot")
    parser.add_argument("--frames", type=int, default=30_000)
    parser.add_argument("--warmup", type=int, default=10_000)
    args = parser.parse_args()
    study = load_study(args.study)
    run = next(r for r in study.runs(games=[args.game]) if r.cell.method == args.method
               and (args.constraint is None or r.cell.constraint == args.constraint))
    with tempfile.TemporaryDirectory() as out:
        config = run.config.replace(total_frames=args.frames, output_dir=out, log="none",
                                    log_every_frames=2_000)
        stats, elapsed, frames = profile_run(config, args.warmup)
    with tempfile.TemporaryDirectory() as out:
        fps = plain_fps(config.replace(output_dir=out), args.warmup)
    print(f"{run.cell.name}: {frames} frames profiled in {elapsed:.1f} s "
          f"({frames / elapsed:.0f} fps under the profiler, {fps:.0f} fps without)")
    for label, fragment, name in PARTS:
        seconds = _cumulative(stats, fragment, name)
        print(f"{label:<32} {seconds:7.2f} s  {100 * seconds / elapsed:5.1f}%")


if __name__ == "__main__":
    main()
