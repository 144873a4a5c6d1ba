"""The Ray backend against the local one, and distributed collection against local collection.

Two measurements, side by side in one run, on this machine:

1. **Agents per hour** of a tiny study (MinAtar Breakout, 2 cells x 2 seeds,
   ``--frames`` per agent, evaluated on 1 test seed) swept with ``jobs=2``:
   on the local backend (2 worker processes), on the Ray backend with a Ray already
   running (2 CPUs; how a study runs on a cluster), and on the Ray backend starting
   and stopping its own local Ray (what ``--backend ray`` without ``--address``
   costs). Each sweep starts from empty folders; the rounds alternate the three
   (``--rounds``) and the best round of each is kept. Target: Ray / local >= 0.95.
2. **Collection frames per second** with the same number of workers (``--workers``,
   each stepping ``--envs`` MinAtar envs with the constraint monitor, the
   enforcer-masked epsilon-greedy policy, weights sent after every batch as in
   training): TorchRL's ``MultiSyncCollector`` (worker processes) against its
   ``RayCollector`` (Ray actors), and the single-process ``Collector`` for reference.
3. **Training frames per second** of the DQN recipe (``dfa-onehot``, enforced in
   training, ``--train-frames`` frames, measured after learning has started) with
   ``collector="local"`` and ``collector="ray"`` and the same workers.

Run: ``python benchmarks/bench_ray.py [--frames N] [--rounds R] [--workers W]``.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from torchrl_fl.experiments.study import Study  # noqa: E402
from torchrl_fl.experiments.sweep import run_sweep  # noqa: E402

GAME = "MinAtar/Breakout-v1"


def tiny_study(base: Path, frames: int) -> Study:
    """2 cells x 2 seeds of the minatar preset at ``frames`` frames per agent."""
    overrides = {"total_frames": frames, "init_random_frames": min(1000, frames // 4),
                 "eps_frames": frames // 2, "buffer_size": max(frames, 1000), "num_envs": 8,
                 "frames_per_batch": 64, "log": "none", "log_every_frames": frames // 5,
                 "checkpoint_every_frames": frames // 2}
    return Study.from_dict({
        "name": "bench-ray", "games": {GAME: ["no-1d-dithering"]},
        "methods": ["baseline", "dfa-onehot"], "train_seeds": [0, 1], "test_seeds": [0],
        "episodes": 1, "max_steps": 500, "overrides": overrides,
        "runs_dir": str(base / "runs"), "results_dir": str(base / "results"),
        "docs_dir": str(base)})


def sweep_seconds(frames: int, backend: str) -> float:
    """Wall-clock seconds of one sweep of the tiny study from scratch."""
    with tempfile.TemporaryDirectory() as out:
        study = tiny_study(Path(out), frames)
        start = time.perf_counter()
        summary = run_sweep(study, jobs=2, backend=backend)
        seconds = time.perf_counter() - start
    if summary.failed or len(summary.finished) != 4:
        raise SystemExit(f"{backend} sweep failed: {summary.failed}")
    return seconds


def agents_per_hour(frames: int, rounds: int) -> dict[str, float]:
    import ray

    from torchrl_fl.experiments.ray_sweep import LOCAL_RAY

    best = {"local": float("inf"), "ray (running)": float("inf"),
            "ray (started per sweep)": float("inf")}
    for _ in range(rounds):
        best["local"] = min(best["local"], sweep_seconds(frames, "local"))
        ray.init(num_cpus=2, **LOCAL_RAY)
        try:
            best["ray (running)"] = min(best["ray (running)"], sweep_seconds(frames, "ray"))
        finally:
            ray.shutdown()
        best["ray (started per sweep)"] = min(best["ray (started per sweep)"],
                                              sweep_seconds(frames, "ray"))
    return {k: 4 * 3600 / v for k, v in best.items()}


def collection_fps(workers: int, envs: int, steps: int, batches: int) -> dict[str, float]:
    from torchrl.collectors import Collector, MultiSyncCollector

    from torchrl_fl.experiments.agents import make_agent
    from torchrl_fl.experiments.config import TrainConfig
    from torchrl_fl.experiments.envs import make_constraints, make_env
    from torchrl_fl.experiments.ray_collection import ray_collector

    config = TrainConfig(game=GAME, method="dfa-onehot", enforce_train=True, num_envs=envs)
    constraints = make_constraints(config)
    fns = [functools.partial(make_env, GAME, constraints, method=config.method, num_envs=envs,
                             seed=1000 * w) for w in range(workers)]
    env = fns[0]()
    agent = make_agent(config, env, constraints)
    env.close()
    kwargs = dict(env_device="cpu", policy_device="cpu", storing_device="cpu")
    per_batch = workers * envs * steps

    def timed(collector, frames_per_batch: int, update: bool) -> float:
        it = iter(collector)
        for _ in range(2):  # warm-up: workers started, first batches out of the way
            next(it)
        start = time.perf_counter()
        for _ in range(batches):
            next(it)
            if update:
                collector.update_policy_weights_()
        fps = batches * frames_per_batch / (time.perf_counter() - start)
        collector.shutdown()
        return fps

    total = (batches + 3) * per_batch
    out = {}
    out[f"Collector (1 process, {envs} envs)"] = timed(
        Collector(fns[0](), agent.policy, frames_per_batch=envs * steps, total_frames=-1,
                  track_traj_ids=False, auto_register_policy_transforms=False, **kwargs),
        envs * steps, update=False)
    out[f"MultiSyncCollector ({workers} processes)"] = timed(
        MultiSyncCollector(fns, agent.policy, frames_per_batch=per_batch, total_frames=-1,
                           cat_results=0, auto_register_policy_transforms=False, **kwargs),
        per_batch, update=True)
    out[f"RayCollector ({workers} actors)"] = timed(
        ray_collector(fns, agent.policy, frames_per_batch=per_batch, total_frames=total,
                      collector_kwargs=dict(track_traj_ids=False,
                                            auto_register_policy_transforms=False, **kwargs)),
        per_batch, update=True)
    return out


def training_fps(workers: int, envs: int, frames: int) -> dict[str, float]:
    import csv

    from torchrl_fl.experiments import dqn
    from torchrl_fl.experiments.config import TrainConfig

    out = {}
    for collector in ("local", "ray"):
        with tempfile.TemporaryDirectory() as tmp:
            config = TrainConfig.from_preset(
                "minatar", method="dfa-onehot", enforce_train=True, collector=collector,
                num_workers=workers, num_envs=envs, frames_per_batch=workers * envs * 8,
                total_frames=frames, init_random_frames=frames // 4,
                log_every_frames=frames // 8, checkpoint_every_frames=frames, log="none",
                output_dir=tmp)
            with (dqn.train(config) / "metrics.csv").open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["frames"]) > frames // 2]
            seconds = sum(float(r["time_s"]) for r in rows)
            out[f"collector={collector!r} ({workers} workers)"] = (
                (int(rows[-1]["frames"]) - frames // 2) / seconds)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=6_000, help="training frames per agent")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--envs", type=int, default=4, help="envs per collector worker")
    parser.add_argument("--steps", type=int, default=32, help="steps per env per batch")
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--train-frames", type=int, default=4096)
    parser.add_argument("--skip-sweeps", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)
    print(f"machine: {os.cpu_count()} CPUs; torch {torch.__version__}")
    if not args.skip_sweeps:
        rates = agents_per_hour(args.frames, args.rounds)
        print(f"\nTiny study (2 cells x 2 seeds, {args.frames} frames per agent, jobs=2), "
              f"best of {args.rounds} round(s):")
        for name, rate in rates.items():
            print(f"  {name:<26} {rate:7.1f} agents/hour   ratio to local "
                  f"{rate / rates['local']:.3f}")
    fps = collection_fps(args.workers, args.envs, args.steps, args.batches)
    base = fps[f"MultiSyncCollector ({args.workers} processes)"]
    print(f"\nCollection ({args.workers} workers x {args.envs} envs x {args.steps} steps per "
          f"batch, masked policy, weights sent every batch):")
    for name, rate in fps.items():
        print(f"  {name:<36} {rate:8.0f} frames/s   ratio to MultiSync {rate / base:.3f}")
    train = training_fps(args.workers, args.envs, args.train_frames)
    base = train[f"collector='local' ({args.workers} workers)"]
    print(f"\nDQN training ({args.train_frames} frames, the second half timed):")
    for name, rate in train.items():
        print(f"  {name:<36} {rate:8.0f} frames/s   ratio to local {rate / base:.3f}")


if __name__ == "__main__":
    main()
