"""Frames per second of the PPO training loop, measured side by side.

Two ratios, each from runs interleaved in this one process (A B A B ...,
median per side), on the same settings (the ``ppo-minatar`` preset: 16 envs,
64 steps each per batch, 4 epochs of 4 minibatches):

1. masked / unmasked: masked PPO (the
   :class:`~torchrl_fl.modules.ConstraintMask` before the actor in collection
   and in the loss, ``MaskedCategorical``) against the PPO baseline, both
   through :func:`torchrl_fl.experiments.recipes.train` (the one training loop with the
   PPO learner; target >= 0.95);
2. recipe / pure PyTorch: ``train()`` (baseline) against a minimal PPO
   loop written here: a gymnasium ``SyncVectorEnv`` of the same 16 MinAtar
   envs stepped directly, the same network
   (:func:`torchrl_fl.modules.minatar_dqn` with ``A + 1`` outputs: logits and
   value), GAE, the clipped objective, the same epochs, minibatches, Adam
   (fused, denormals flushed, as ``train()`` sets them) and gradient clipping
   (target >= 0.9). The pure loop does less than the recipe must: no episode
   reward, length or violation counts (the recipe's ``ConstraintMonitor``,
   ``RewardSum`` and ``StepCounter`` and its metrics rows), gymnasium's
   same-step autoreset instead of TorchRL's partial resets, and GAE that
   treats a truncation as a termination (the recipe bootstraps from the final
   observation). The monitor itself is a small part of the recipe's cost
   (about 5% of collection in a profile); TorchRL's env, transform and
   collector layers are most of the rest.

3. collection alone, in CPU milliseconds per batch: the pure loop's, a TorchRL
   ``Collector`` on the bare env (``GymWrapper`` around the same
   ``SyncVectorEnv``, no transform) with the recipe's actor, and the recipe's
   own collector. The first ratio is the ceiling TorchRL's env and collector
   layers put on ratio 2's collection half, whatever torchrl_fl's transforms
   cost; the second is the share those transforms take.

4. learning alone, in CPU milliseconds per batch: the recipe's
   :class:`~torchrl_fl.experiments.ppo.PPOLearner` ``learn`` (GAE, the epochs of
   minibatch updates of TorchRL's ``ClipPPOLoss``) on batches its own collector
   gathered, against the pure loop's ``update`` on a batch of the same size,
   interleaved. With ``--compile``, a learner with ``compile=True`` (its update
   through ``torch.compile``) is a third side; its first batch, which waits for
   the compiler, is reported apart. Parts 3 and 4 together split ratio 2 into its
   collection and learning halves.

Throughput is measured between two metrics rows after a warm-up, so start-up
costs are left out of both sides. It is frames per second of this process's
CPU time (``time.process_time``; both sides run in one process with one torch
thread), which other load on a shared machine barely moves; wall-clock fps are
printed next to it.

Run: ``python benchmarks/bench_ppo.py [--frames N] [--reps R] [--compile]``.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from _timing import clocks, fps, recipe_fps, side_by_side
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper

from torchrl_fl.automata import presets
from torchrl_fl.experiments import training
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints
from torchrl_fl.experiments.ppo import PPOLearner, make_ppo_agent
from torchrl_fl.experiments.recipes import train
from torchrl_fl.modules import minatar_dqn


def pipeline_fps(config: TrainConfig, warmup: int) -> tuple[float, float]:
    """Steady-state (CPU-time, wall-clock) fps of ``train(config)`` after ``warmup`` frames."""
    return recipe_fps(train, config, warmup)


class PurePPO:
    """A minimal pure-PyTorch PPO loop on the settings of a config (no TorchRL)."""

    def __init__(self, config: TrainConfig) -> None:
        torch.manual_seed(config.seed)
        presets.alphabet_for(config.game)  # registers the MinAtar ids
        self.config = config
        self.n, self.steps = config.num_envs, config.frames_per_batch // config.num_envs
        self.envs = gym.vector.SyncVectorEnv(
            [lambda: gym.make(config.game)] * self.n,
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        obs, _ = self.envs.reset(seed=config.seed)
        self.shape = obs.shape[1:]
        self.num_actions = int(self.envs.single_action_space.n)
        self.net = minatar_dqn(obs.shape[-1], self.num_actions + 1)
        self.params = list(self.net.parameters())
        self.opt = torch.optim.Adam(self.params, lr=config.lr, eps=1e-5, fused=True)
        steps, n = self.steps, self.n
        self.b_obs = torch.zeros((steps, n, *self.shape), dtype=torch.bool)
        self.b_act = torch.zeros(steps, n, dtype=torch.long)
        self.b_logp, self.b_val, self.b_rew, self.b_done = (torch.zeros(steps, n) for _ in range(4))
        self.obs = torch.from_numpy(obs)

    @torch.no_grad()
    def collect(self) -> None:
        """``steps`` steps of the ``n`` envs into the batch buffers."""
        a = self.num_actions
        for t in range(self.steps):
            out = self.net(self.obs)
            dist = torch.distributions.Categorical(logits=out[:, :a])
            action = dist.sample()
            self.b_obs[t], self.b_act[t] = self.obs, action
            self.b_logp[t], self.b_val[t] = dist.log_prob(action), out[:, -1]
            nxt, reward, terminated, truncated, _ = self.envs.step(action.numpy())
            self.b_rew[t] = torch.from_numpy(reward.astype(np.float32))
            self.b_done[t] = torch.from_numpy((terminated | truncated).astype(np.float32))
            self.obs = torch.from_numpy(nxt)

    def update(self) -> None:
        """GAE on the batch, then the clipped-PPO epochs over shuffled minibatches."""
        config, ppo = self.config, self.config.ppo
        steps, n, a = self.steps, self.n, self.num_actions
        with torch.no_grad():
            next_value = self.net(self.obs)[:, -1]
            adv = torch.zeros(steps, n)
            last = torch.zeros(n)
            for t in reversed(range(steps)):
                value_next = next_value if t == steps - 1 else self.b_val[t + 1]
                live = 1.0 - self.b_done[t]
                delta = self.b_rew[t] + config.gamma * value_next * live - self.b_val[t]
                last = delta + config.gamma * ppo.gae_lambda * live * last
                adv[t] = last
            ret = adv + self.b_val
        flat = (self.b_obs.reshape(-1, *self.shape), self.b_act.reshape(-1),
                self.b_logp.reshape(-1), adv.reshape(-1), ret.reshape(-1))
        size = steps * n // ppo.num_minibatches
        for _ in range(ppo.ppo_epochs):
            order = torch.randperm(steps * n)
            for i in range(ppo.num_minibatches):
                idx = order[i * size:(i + 1) * size]
                o, act, old, ad, rt = (x[idx] for x in flat)
                out = self.net(o)
                dist = torch.distributions.Categorical(logits=out[:, :a])
                ad = (ad - ad.mean()) / (ad.std() + 1e-8)
                ratio = (dist.log_prob(act) - old).exp()
                clipped = ratio.clamp(1 - ppo.clip_epsilon, 1 + ppo.clip_epsilon)
                pg = -torch.min(ratio * ad, clipped * ad).mean()
                value_loss = (out[:, -1] - rt).pow(2).mean()
                loss = (pg + ppo.value_coef * value_loss
                        - ppo.entropy_coef * dist.entropy().mean())
                self.opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.params, config.max_grad_norm)
                self.opt.step()

    def close(self) -> None:  # noqa: D102
        self.envs.close()


def pure_fps(config: TrainConfig, warmup: int) -> tuple[float, float]:
    """Steady-state frames per second of a minimal pure-PyTorch PPO loop on the same settings."""
    loop = PurePPO(config)
    torch.set_flush_denormal(True)
    frames, t0 = 0, None
    while frames < config.total_frames:
        if frames >= warmup and t0 is None:
            t0 = clocks()
        loop.collect()
        frames += config.frames_per_batch
        loop.update()
    end = clocks()
    torch.set_flush_denormal(False)
    loop.close()
    return fps(frames - warmup, t0, end)


def _ms_per_batch(collect: Callable[[], Any], batches: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        collect()
    start = time.process_time()
    for _ in range(batches):
        collect()
    return (time.process_time() - start) / batches * 1e3


def collection_ms(config: TrainConfig, batches: int) -> dict[str, float]:
    """CPU ms per collected batch: the pure loop, TorchRL's bare collector, the recipe's.

    ``"torchrl"`` is a TorchRL ``Collector`` on the bare env (``GymWrapper`` around
    the same ``SyncVectorEnv``, no transform) with the recipe's actor; ``"recipe"``
    is the recipe's own collector (its env stack and collection policy). Their
    ratio to ``"pure"`` separates what TorchRL's env and collector layers cost from
    what torchrl_fl's transforms add.
    """
    torch.set_flush_denormal(True)
    pure = PurePPO(config)
    constraints = make_constraints(config)
    factory = training.EnvFactory(config, constraints, config.seed)
    env = factory()
    agent = make_ppo_agent(config, env, constraints)
    bare = GymWrapper(gym.vector.SyncVectorEnv(
        [functools.partial(gym.make, config.game)] * config.num_envs,
        autoreset_mode=gym.vector.AutoresetMode.DISABLED), categorical_action_encoding=True)
    bare.set_seed(config.seed)
    collectors = {
        "torchrl": Collector(bare, agent.policy, frames_per_batch=config.frames_per_batch,
                             total_frames=-1, track_traj_ids=False,
                             auto_register_policy_transforms=False),
        "recipe": training.make_collector(config, factory, env, agent.collection_policy),
    }
    out = {"pure": _ms_per_batch(pure.collect, batches)}
    for name, collector in collectors.items():
        batch = iter(collector)
        out[name] = _ms_per_batch(lambda b=batch: next(b), batches)
        collector.shutdown()
    pure.close()
    torch.set_flush_denormal(False)
    return out


def learning_ms(config: TrainConfig, batches: int,
                compiled: bool = False) -> tuple[dict[str, float], dict[str, float]]:
    """CPU ms per batch of the learning half: the recipe's ``learn``, the pure loop's ``update``.

    The recipe's learner (and, with ``compiled``, one with ``compile=True`` from the same
    state) learns from three batches its collector gathered, in turn; the pure loop
    updates on one batch it collected. The sides alternate batch by batch, after one
    warm-up batch each.

    Returns:
        The median CPU ms per batch of each side (``"recipe"``, ``"pure"``, and
        ``"compiled"``), and the CPU ms of each side's warm-up batch (the compiled
        learner's includes compiling its update).
    """
    torch.set_flush_denormal(True)
    constraints = make_constraints(config)
    factory = training.EnvFactory(config, constraints, config.seed)
    env = factory()
    learners = {"recipe": PPOLearner(config, env, constraints)}
    if compiled:
        learners["compiled"] = PPOLearner(config.replace(compile=True), env, constraints)
        learners["compiled"].load_state_dict(learners["recipe"].state_dict())
    collector = training.make_collector(config, factory, env, learners["recipe"].policy)
    batch = iter(collector)
    data = [next(batch).clone() for _ in range(3)]
    collector.shutdown()
    pure = PurePPO(config)
    pure.collect()
    first: dict[str, float] = {}
    times: dict[str, list[float]] = {name: [] for name in [*learners, "pure"]}
    for i in range(batches + 1):
        for name in times:
            copy = data[i % len(data)].clone() if name in learners else None
            start = time.process_time()
            if copy is None:
                pure.update()
            else:
                learners[name].learn(copy, config.frames_per_batch * (i + 1))
            took = (time.process_time() - start) * 1e3
            if i == 0:
                first[name] = took
            else:
                times[name].append(took)
    pure.close()
    torch.set_flush_denormal(False)
    return {name: statistics.median(t) for name, t in times.items()}, first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20_480, help="frames per run")
    parser.add_argument("--reps", type=int, default=3, help="runs per side")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, both sides")
    parser.add_argument("--compile", action="store_true",
                        help="part 4 also times a learner with compile=True")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warmup = 4_096
    base = TrainConfig.from_preset(
        "ppo-minatar", total_frames=args.frames, log_every_frames=2_048,
        checkpoint_every_frames=10**9, num_threads=args.threads,
        constraints=("no-1d-dithering",))
    print(f"settings: {base.game}, {args.frames} frames per run, {base.num_envs} envs x "
          f"{base.frames_per_batch // base.num_envs} steps per batch, {base.ppo.ppo_epochs} "
          f"epochs x {base.ppo.num_minibatches} minibatches, {args.threads} torch thread(s), "
          f"steady state after frame {warmup}")

    print("1) masked PPO vs the PPO baseline (both train())")
    masked = base.replace(method="masked")
    m_fps, u_fps = side_by_side("masked", lambda: pipeline_fps(masked, warmup),
                                "baseline", lambda: pipeline_fps(base, warmup), args.reps)
    print("2) train() (baseline) vs a minimal pure-PyTorch PPO loop")
    p_fps, q_fps = side_by_side("recipe", lambda: pipeline_fps(base, warmup),
                                "pure", lambda: pure_fps(base, warmup), args.reps)
    print("3) collection alone: the pure loop, TorchRL's collector on the bare env, the recipe")
    parts = []
    for r in range(args.reps):
        parts.append(collection_ms(base, batches=8))
        print(f"  rep {r}: " + "   ".join(f"{k} {v:6.1f} ms" for k, v in parts[-1].items()),
              flush=True)
    ms = {k: statistics.median(p[k] for p in parts) for k in parts[0]}
    print("4) learning alone: the recipe's learn, the pure loop's update"
          + (", the compiled learn" if args.compile else ""))
    learning = []
    for r in range(args.reps):
        medians, first = learning_ms(base, batches=8, compiled=args.compile)
        learning.append(medians)
        print(f"  rep {r}: " + "   ".join(f"{k} {v:6.1f} ms" for k, v in medians.items())
              + "   (first batch: " + ", ".join(f"{k} {v:.0f} ms" for k, v in first.items())
              + ")", flush=True)
    learn_ms = {k: statistics.median(p[k] for p in learning) for k in learning[0]}
    print()
    print("CPU-time frames per second, medians:")
    print(f"{'comparison':<44}{'A fps':>9}{'B fps':>9}{'ratio':>8}{'target':>8}")
    print(f"{'masked PPO / PPO baseline':<44}{m_fps:9.0f}{u_fps:9.0f}"
          f"{m_fps / u_fps:8.2f}{'>=0.95':>8}")
    print(f"{'train() / pure PyTorch PPO':<44}{p_fps:9.0f}{q_fps:9.0f}"
          f"{p_fps / q_fps:8.2f}{'>=0.90':>8}")
    print()
    print(f"CPU ms per batch of {base.frames_per_batch} frames, collection alone, medians:")
    print(f"  pure loop {ms['pure']:.1f}, TorchRL collector on the bare env {ms['torchrl']:.1f}, "
          f"recipe {ms['recipe']:.1f}")
    print(f"  pure / TorchRL bare collector: {ms['pure'] / ms['torchrl']:.2f} (the most the "
          "recipe's collection could reach with zero-cost transforms)")
    print(f"  TorchRL bare collector / recipe: {ms['torchrl'] / ms['recipe']:.2f} (what "
          "RewardSum, StepCounter, the monitors and the value-writing policy leave)")
    print()
    print(f"CPU ms per batch of {base.frames_per_batch} frames, learning alone, medians:")
    print(f"  recipe learn {learn_ms['recipe']:.1f}, pure loop update {learn_ms['pure']:.1f}"
          + (f", compiled learn {learn_ms['compiled']:.1f}" if args.compile else ""))
    print(f"  pure update / recipe learn: {learn_ms['pure'] / learn_ms['recipe']:.2f} (the "
          "learning half of ratio 2)")
    if args.compile:
        print(f"  recipe learn / compiled learn: {learn_ms['recipe'] / learn_ms['compiled']:.2f} "
              "(above 1: the compiled update is faster once compiled)")


if __name__ == "__main__":
    main()
