"""Frames per second of the PPO training loop, measured side by side.

Two ratios, each from runs interleaved in this one process (A B A B ...,
median per side), on the same settings (the ``ppo-minatar`` preset: 16 envs,
64 steps each per batch, 4 epochs of 4 minibatches):

1. masked / unmasked: masked PPO (the
   :class:`~torchrl_fl.modules.ConstraintMask` before the actor in collection
   and in the loss, ``MaskedCategorical``) against the PPO baseline, both
   through :func:`torchrl_fl.experiments.ppo.train` (target >= 0.95);
2. recipe / pure PyTorch: ``ppo.train()`` (baseline) against a minimal PPO
   loop written here: a gymnasium ``SyncVectorEnv`` of the same 16 MinAtar
   envs stepped directly, the same network
   (:func:`torchrl_fl.modules.minatar_dqn` with ``A + 1`` outputs: logits and
   value), GAE, the clipped objective, the same epochs, minibatches, Adam
   (fused, denormals flushed, as ``train()`` sets them) and gradient clipping
   (target >= 1.0). The pure loop does less than the recipe must: no episode
   reward, length or violation counts (the recipe's ``ConstraintMonitor``,
   ``RewardSum`` and ``StepCounter`` and its metrics rows), gymnasium's
   same-step autoreset instead of TorchRL's partial resets, and GAE that
   treats a truncation as a termination (the recipe bootstraps from the final
   observation). The monitor itself is a small part of the recipe's cost
   (about 5% of collection in a profile); TorchRL's env, transform and
   collector layers are most of the rest.

Throughput is measured between two metrics rows after a warm-up, so start-up
costs are left out of both sides. It is frames per second of this process's
CPU time (``time.process_time``; both sides run in one process with one torch
thread), which other load on a shared machine barely moves; wall-clock fps are
printed next to it.

Run: ``python benchmarks/bench_ppo.py [--frames N] [--reps R]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

from torchrl_fl.automata import presets
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.ppo import train
from torchrl_fl.modules import minatar_dqn


def _clocks() -> tuple[float, float]:
    return time.process_time(), time.perf_counter()


def _fps(frames: int, start: tuple[float, float], end: tuple[float, float]) -> tuple[float, float]:
    return frames / (end[0] - start[0]), frames / (end[1] - start[1])


def pipeline_fps(config: TrainConfig, warmup: int) -> tuple[float, float]:
    """Steady-state (CPU-time, wall-clock) fps of ``train(config)`` after ``warmup`` frames."""
    marks: list[tuple[int, tuple[float, float]]] = []

    def callback(row):
        marks.append((int(row["frames"]), _clocks()))

    with tempfile.TemporaryDirectory() as out:
        train(config.replace(output_dir=out, log="none"), callback=callback)
    marks = [m for m in marks if m[0] >= warmup]
    (f0, c0), (f1, c1) = marks[0], marks[-1]
    return _fps(f1 - f0, c0, c1)


def pure_fps(config: TrainConfig, warmup: int) -> tuple[float, float]:
    """Steady-state frames per second of a minimal pure-PyTorch PPO loop on the same settings."""
    torch.manual_seed(config.seed)
    presets.alphabet_for(config.game)  # registers the MinAtar ids
    n, steps = config.num_envs, config.frames_per_batch // config.num_envs
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(config.game)] * n,
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = envs.reset(seed=config.seed)
    num_actions = int(envs.single_action_space.n)
    net = minatar_dqn(obs.shape[-1], num_actions + 1)
    params = list(net.parameters())
    opt = torch.optim.Adam(params, lr=config.lr, eps=1e-5, fused=True)
    torch.set_flush_denormal(True)
    b_obs = torch.zeros((steps, n, *obs.shape[1:]), dtype=torch.bool)
    b_act = torch.zeros(steps, n, dtype=torch.long)
    b_logp, b_val, b_rew, b_done = (torch.zeros(steps, n) for _ in range(4))
    obs_t = torch.from_numpy(obs)
    frames, t0 = 0, None
    while frames < config.total_frames:
        if frames >= warmup and t0 is None:
            t0 = _clocks()
        for t in range(steps):  # collect
            with torch.no_grad():
                out = net(obs_t)
                dist = torch.distributions.Categorical(logits=out[:, :num_actions])
                action = dist.sample()
            b_obs[t], b_act[t] = obs_t, action
            b_logp[t], b_val[t] = dist.log_prob(action), out[:, -1]
            nxt, reward, terminated, truncated, _ = envs.step(action.numpy())
            b_rew[t] = torch.from_numpy(reward.astype(np.float32))
            b_done[t] = torch.from_numpy((terminated | truncated).astype(np.float32))
            obs_t = torch.from_numpy(nxt)
        frames += steps * n
        with torch.no_grad():  # GAE
            next_value = net(obs_t)[:, -1]
            adv = torch.zeros(steps, n)
            last = torch.zeros(n)
            for t in reversed(range(steps)):
                value_next = next_value if t == steps - 1 else b_val[t + 1]
                live = 1.0 - b_done[t]
                delta = b_rew[t] + config.gamma * value_next * live - b_val[t]
                last = delta + config.gamma * config.gae_lambda * live * last
                adv[t] = last
            ret = adv + b_val
        flat = (b_obs.reshape(-1, *obs.shape[1:]), b_act.reshape(-1), b_logp.reshape(-1),
                adv.reshape(-1), ret.reshape(-1))
        size = steps * n // config.num_minibatches
        for _ in range(config.ppo_epochs):  # clipped PPO
            order = torch.randperm(steps * n)
            for i in range(config.num_minibatches):
                idx = order[i * size:(i + 1) * size]
                o, a, old, ad, rt = (x[idx] for x in flat)
                out = net(o)
                dist = torch.distributions.Categorical(logits=out[:, :num_actions])
                ad = (ad - ad.mean()) / (ad.std() + 1e-8)
                ratio = (dist.log_prob(a) - old).exp()
                clipped = ratio.clamp(1 - config.clip_epsilon, 1 + config.clip_epsilon)
                pg = -torch.min(ratio * ad, clipped * ad).mean()
                value_loss = (out[:, -1] - rt).pow(2).mean()
                loss = (pg + config.value_coef * value_loss
                        - config.entropy_coef * dist.entropy().mean())
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
                opt.step()
    end = _clocks()
    torch.set_flush_denormal(False)
    envs.close()
    return _fps(frames - warmup, t0, end)


def side_by_side(name_a, run_a, name_b, run_b, reps: int) -> tuple[float, float]:
    """Median CPU-time fps of each side over ``reps`` interleaved runs."""
    a, b = [], []
    for r in range(reps):
        a.append(run_a())
        b.append(run_b())
        print(f"  rep {r}: {name_a} {a[-1][0]:6.0f} fps (wall {a[-1][1]:5.0f})   "
              f"{name_b} {b[-1][0]:6.0f} fps (wall {b[-1][1]:5.0f})", flush=True)
    return statistics.median(x[0] for x in a), statistics.median(x[0] for x in b)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20_480, help="frames per run")
    parser.add_argument("--reps", type=int, default=3, help="runs per side")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, both sides")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warmup = 4_096
    base = TrainConfig.from_preset(
        "ppo-minatar", total_frames=args.frames, log_every_frames=2_048,
        checkpoint_every_frames=10**9, num_threads=args.threads,
        constraints=("no-1d-dithering",))
    print(f"settings: {base.game}, {args.frames} frames per run, {base.num_envs} envs x "
          f"{base.frames_per_batch // base.num_envs} steps per batch, {base.ppo_epochs} epochs "
          f"x {base.num_minibatches} minibatches, {args.threads} torch thread(s), steady state "
          f"after frame {warmup}")

    print("1) masked PPO vs the PPO baseline (both ppo.train())")
    masked = base.replace(method="masked")
    m_fps, u_fps = side_by_side("masked", lambda: pipeline_fps(masked, warmup),
                                "baseline", lambda: pipeline_fps(base, warmup), args.reps)
    print("2) ppo.train() (baseline) vs a minimal pure-PyTorch PPO loop")
    p_fps, q_fps = side_by_side("recipe", lambda: pipeline_fps(base, warmup),
                                "pure", lambda: pure_fps(base, warmup), args.reps)
    print()
    print("CPU-time frames per second, medians:")
    print(f"{'comparison':<44}{'A fps':>9}{'B fps':>9}{'ratio':>8}{'target':>8}")
    print(f"{'masked PPO / PPO baseline':<44}{m_fps:9.0f}{u_fps:9.0f}"
          f"{m_fps / u_fps:8.2f}{'>=0.95':>8}")
    print(f"{'ppo.train() / pure PyTorch PPO':<44}{p_fps:9.0f}{q_fps:9.0f}"
          f"{p_fps / q_fps:8.2f}{'>=1.00':>8}")


if __name__ == "__main__":
    main()
