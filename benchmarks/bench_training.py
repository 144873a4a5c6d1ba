"""Frames per second of the full DQN training loop, measured side by side.

Ratios, each from runs interleaved in this one process (A B A B ...,
median per side), on the same settings:

1. constrained / unconstrained: ``dfa-onehot`` with the enforcer in training
   (masked exploration, masked targets, shaping, DFA one-hot augmentation)
   against ``baseline``, both through :func:`torchrl_fl.experiments.recipes.train`
   (the one training loop with the DQN learner)
   (target >= 0.95);
2. pipeline / pure PyTorch: ``train()`` on the ``minatar`` preset against a
   minimal DQN loop written here: the gymnasium MinAtar env stepped
   directly, one env, tensors in preallocated arrays, the same network
   (:func:`torchrl_fl.modules.minatar_dqn`), the same batch size, loss,
   optimizer, target period and update ratio (target >= 1.0);
3. the same against the pure loop given ``train()``'s two CPU settings (fused
   Adam, denormals flushed) (target >= 1.0);
4. with ``--compile``: ``train()`` with ``compile=True`` (the DQN update through
   ``torch.compile``) against the tuned pure loop, and against the eager
   ``train()``.

Throughput is measured after ``init_random_frames`` (when learning runs),
between two metrics rows, so start-up costs are left out of both sides. It is
frames per second of this process's CPU time (``time.process_time``; both
sides run in one process with one torch thread), which other load on a shared
machine barely moves; wall-clock fps are printed next to it.

The compiled runs compile at their first update (when learning starts, at
``init_random_frames``), before the measured window, so the compile time is left
out of their fps.

Run: ``python benchmarks/bench_training.py [--frames N] [--reps R] [--compile]``.
"""

from __future__ import annotations

import argparse
import copy

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from _timing import clocks, fps, recipe_fps, side_by_side

from torchrl_fl.automata import presets
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.dqn import epsilon_at
from torchrl_fl.experiments.recipes import train
from torchrl_fl.modules import minatar_dqn


def pipeline_fps(config: TrainConfig, warmup: int) -> tuple[float, float]:
    """Steady-state (CPU-time, wall-clock) fps of ``train(config)`` after ``warmup`` frames."""
    return recipe_fps(train, config, warmup)


def pure_fps(config: TrainConfig, warmup: int, tuned: bool = False) -> tuple[float, float]:
    """Steady-state frames per second of a minimal pure-PyTorch DQN loop on the same settings.

    ``tuned=True`` gives it the two CPU settings ``train()`` uses: the fused Adam kernel
    and denormals flushed to zero (``torch.optim.Adam``'s default CPU implementation
    is several times slower on small networks, more so on denormal moments).
    """
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    presets.alphabet_for(config.game)  # registers the MinAtar ids
    env = gym.make(config.game)
    obs, _ = env.reset(seed=config.seed)
    num_actions = int(env.action_space.n)
    q = minatar_dqn(obs.shape[-1], num_actions)
    q_target = copy.deepcopy(q)
    opt = torch.optim.Adam(q.parameters(), lr=config.lr, fused=tuned)
    torch.set_flush_denormal(tuned)
    dqn = config.dqn
    size = dqn.buffer_size
    b_obs = torch.zeros((size, *obs.shape), dtype=torch.bool)
    b_next = torch.zeros_like(b_obs)
    b_act = torch.zeros(size, dtype=torch.long)
    b_rew = torch.zeros(size)
    b_term = torch.zeros(size, dtype=torch.bool)
    loss_fn = {"l1": F.l1_loss, "smooth_l1": F.smooth_l1_loss, "l2": F.mse_loss}[dqn.loss]
    period = max(1, round(dqn.target_update_frames / dqn.train_every))
    learn_after = max(dqn.batch_size, dqn.init_random_frames)
    updates, t0 = 0, None
    obs_t = torch.from_numpy(obs)
    for frame in range(config.total_frames):
        if frame == warmup:
            t0 = clocks()
        if rng.random() < epsilon_at(config, frame):
            action = int(rng.integers(num_actions))
        else:
            with torch.no_grad():
                action = int(q(obs_t.unsqueeze(0)).argmax())
        nxt, reward, terminated, truncated, _ = env.step(action)
        i = frame % size
        nxt_t = torch.from_numpy(nxt)
        b_obs[i], b_next[i], b_act[i] = obs_t, nxt_t, action
        b_rew[i], b_term[i] = reward, terminated
        obs_t = nxt_t
        if terminated or truncated:
            obs_t = torch.from_numpy(env.reset()[0])
        if frame + 1 >= learn_after and (frame + 1) % dqn.train_every == 0:
            idx = torch.randint(0, min(frame + 1, size), (dqn.batch_size,))
            with torch.no_grad():
                best = q_target(b_next[idx]).max(-1).values
                target = b_rew[idx] + config.gamma * (~b_term[idx]) * best
            pred = q(b_obs[idx]).gather(-1, b_act[idx].unsqueeze(-1)).squeeze(-1)
            loss = loss_fn(pred, target)
            opt.zero_grad()
            loss.backward()
            opt.step()
            updates += 1
            if updates % period == 0:
                q_target.load_state_dict(q.state_dict())
    end = clocks()
    torch.set_flush_denormal(False)
    return fps(config.total_frames - warmup, t0, end)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24_000, help="frames per run")
    parser.add_argument("--reps", type=int, default=3, help="runs per side")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, both sides")
    parser.add_argument("--compile", action="store_true",
                        help="also compare train() with compile=True (the compiled DQN update)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warmup = 8_000
    base = TrainConfig.from_preset(
        "minatar", total_frames=args.frames, init_random_frames=4_000,
        log_every_frames=2_000, checkpoint_every_frames=10**9, num_threads=args.threads)
    print(f"settings: {base.game}, {args.frames} frames per run, batch {base.dqn.batch_size}, "
          f"1 update per {base.dqn.train_every} frames, num_envs {base.num_envs}, "
          f"{args.threads} torch thread(s), steady state after frame {warmup}")

    print("1) dfa-onehot with the enforcer in training vs baseline (both train())")
    constrained = base.replace(method="dfa-onehot", enforce_train=True)
    c_fps, u_fps = side_by_side("dfa-onehot+enforce", lambda: pipeline_fps(constrained, warmup),
                                "baseline", lambda: pipeline_fps(base, warmup), args.reps)

    print("2) train() pipeline (baseline) vs a minimal pure-PyTorch DQN loop")
    p_fps, q_fps = side_by_side("pipeline", lambda: pipeline_fps(base, warmup),
                                "pure", lambda: pure_fps(base, warmup), args.reps)
    print("3) train() pipeline vs the pure loop with train()'s CPU settings (fused Adam, "
          "denormals flushed)")
    p2_fps, f_fps = side_by_side("pipeline", lambda: pipeline_fps(base, warmup),
                                 "pure+tuned", lambda: pure_fps(base, warmup, True), args.reps)

    if args.compile:
        print("4) train() with compile=True vs the tuned pure loop, and vs the eager train()")
        compiled = base.replace(compile=True)
        k_fps, f2_fps = side_by_side("compiled", lambda: pipeline_fps(compiled, warmup),
                                     "pure+tuned", lambda: pure_fps(base, warmup, True),
                                     args.reps)
        k2_fps, e_fps = side_by_side("compiled", lambda: pipeline_fps(compiled, warmup),
                                     "eager", lambda: pipeline_fps(base, warmup), args.reps)

    print()
    print("CPU-time frames per second, medians:")
    print(f"{'comparison':<44}{'A fps':>9}{'B fps':>9}{'ratio':>8}{'target':>8}")
    print(f"{'dfa-onehot+enforce / baseline':<44}{c_fps:9.0f}{u_fps:9.0f}"
          f"{c_fps / u_fps:8.2f}{'>=0.95':>8}")
    label = f"pipeline (num_envs={base.num_envs}) / pure PyTorch (1 env)"
    print(f"{label:<44}{p_fps:9.0f}"
          f"{q_fps:9.0f}{p_fps / q_fps:8.2f}{'>=1.00':>8}")
    print(f"{'pipeline / pure PyTorch with the same tuning':<44}{p2_fps:9.0f}{f_fps:9.0f}"
          f"{p2_fps / f_fps:8.2f}{'>=1.00':>8}")
    if args.compile:
        print(f"{'compiled pipeline / pure, same tuning':<44}{k_fps:9.0f}{f2_fps:9.0f}"
              f"{k_fps / f2_fps:8.2f}{'>=1.00':>8}")
        print(f"{'compiled pipeline / eager pipeline':<44}{k2_fps:9.0f}{e_fps:9.0f}"
              f"{k2_fps / e_fps:8.2f}{'':>8}")


if __name__ == "__main__":
    main()
