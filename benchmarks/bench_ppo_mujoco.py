"""Frames per second of the continuous-control recipes on HalfCheetah-v5, measured side by side.

1. PPO, enforced / unenforced: the ``ppo-mujoco`` preset (8 envs, 2048 frames per
   batch, 10 epochs of 32 minibatches, the ``halfcheetah-dithering`` monitor)
   with ``method="masked"`` (the training env projects every action onto the
   allowed cells: :class:`~torchrl_fl.ActionProjection` outermost) against
   ``method="baseline"``, both through
   :func:`torchrl_fl.experiments.recipes.train` (target >= 0.95).
2. With ``--sac``: the ``sac-mujoco`` preset's fps (one update per frame), baseline and
   masked, for the budget of a study cell.

Throughput is measured between two metrics rows after a warm-up batch, so
start-up costs (the networks, the observation statistics' random rollout) are
left out. It is frames per second of this process's CPU time with one torch
thread (both sides run in one process, interleaved A B A B ..., median per
side), which other load on a shared machine barely moves; wall-clock fps are
printed next to it. The ratio is the figure to read: absolute fps depend on
the machine.

Run: ``python benchmarks/bench_ppo_mujoco.py [--batches N] [--reps R] [--sac]``.
"""

from __future__ import annotations

import argparse
import functools

import torch
from _timing import recipe_fps, side_by_side

from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.recipes import train


def _ppo(method: str, batches: int) -> TrainConfig:
    return TrainConfig.from_preset("ppo-mujoco", method=method,
                                   total_frames=2048 * (batches + 1), log_every_frames=2048,
                                   checkpoint_every_frames=10**9, num_threads=1)


def _sac(method: str, frames: int) -> TrainConfig:
    return TrainConfig.from_preset("sac-mujoco", method=method, total_frames=2 * frames,
                                   init_random_frames=256, batch_size=256,
                                   log_every_frames=frames // 4, checkpoint_every_frames=10**9,
                                   num_threads=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=4,
                        help="PPO batches of 2048 frames timed per run (after one warm-up)")
    parser.add_argument("--reps", type=int, default=3, help="interleaved runs per side")
    parser.add_argument("--sac", action="store_true", help="also time the SAC recipe")
    parser.add_argument("--sac-frames", type=int, default=1024,
                        help="SAC frames timed per run (after as many of warm-up)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("1. PPO ppo-mujoco on HalfCheetah-v5: masked (projection) vs baseline, CPU-time fps")
    base, masked = side_by_side(
        "baseline", functools.partial(recipe_fps, train, _ppo("baseline", args.batches), 2048),
        "masked", functools.partial(recipe_fps, train, _ppo("masked", args.batches), 2048),
        args.reps)
    print(f"   baseline {base:.0f} fps, masked {masked:.0f} fps: ratio masked / baseline "
          f"{masked / base:.3f} (target >= 0.95)")
    print(f"   a 1M-frame PPO agent: {1e6 / base / 3600:.2f} h (baseline), "
          f"{1e6 / masked / 3600:.2f} h (masked) of one CPU core")
    if args.sac:
        n = args.sac_frames
        print("2. SAC sac-mujoco on HalfCheetah-v5 (one update per frame), CPU-time fps")
        base, masked = side_by_side(
            "baseline", functools.partial(recipe_fps, train, _sac("baseline", n), n),
            "masked", functools.partial(recipe_fps, train, _sac("masked", n), n), args.reps)
        print(f"   baseline {base:.0f} fps, masked {masked:.0f} fps: ratio {masked / base:.3f}; "
              f"a 1M-frame SAC agent: {1e6 / base / 3600:.1f} h of one CPU core")


if __name__ == "__main__":
    main()
