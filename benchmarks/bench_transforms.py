"""Throughput of the constraint transforms, measured side by side in one process.

Part 1, batch 1 (CartPole-v1 and MinAtar/Breakout-v1): steps/s of a
collector-like loop (``rand_action`` + ``step_and_maybe_reset``) for

- the env alone,
- env + ``StepCounter(max_steps=...)``,
- env + a transform that only writes the monitor's keys (constants; the cost of
  carrying three nested entries through TorchRL, whoever computes them),
- env + one ``ConstraintMonitor`` (default nested keys, no mask),
- env + one monitor with flat keys (``state_key="dfa_state"``, ...),
- env + monitor + ``ActionHistory`` + mask, then also with ``ActionMask()``
  outermost (whose masked ``rand_action`` is TorchRL's cost, not the monitor's),

with the ratio of each to env + StepCounter (target for the monitor: >= 0.95).
Configurations are interleaved and each keeps its best of many short repeats,
timed in CPU time of this (single-threaded) process by default, so that other
jobs on a shared machine disturb the ratios as little as possible
(``--wall`` for wall-clock time).

Part 2: the monitor's ``_step`` alone on batches of 64 and 4096 envs, in ns per
env-step (target for state + violation + mask: < 20 ns at 4096). A monitor
alone writes no tally; the last row shows what writing it costs
(``write_tally=True``, as the first monitor of a ``ConstraintSet``; every
monitor that joins a mask upstream updates it too).

Part 3: a natively batched toy env made of torch ops only (4 actions, 1% of
the envs done per step, reset in place through ``step_and_maybe_reset``'s
partial resets), at B in {1, 64, 256, 1024, 4096}: us per env-step of the same
collector-like loop for the env alone, + ``StepCounter``, + one
``ConstraintMonitor`` (``.*(l r){2}``, penalty, mask on), + three constraints as
a ``ConstraintSet`` and as three monitors stacked by hand (``write_tally=True``
on the first), with the ratio of each to + StepCounter (targets: one monitor
>= 0.9 and three >= 0.8 at B >= 256; batch 1 (part 1) >= 0.78). The last two
rows write zeros at the same entries as one monitor and as the three (no DFA,
no mask computed): what TorchRL's step, ``step_mdp`` and partial-reset
``where`` cost to carry those entries, the floor under the monitors' rows.

Run: ``python benchmarks/bench_transforms.py [--quick] [--part 1 2 3] [--sizes 256 1024]``.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys

import torch
from _timing import clock, clock_name, micro_args
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs import Compose, EnvBase, GymEnv, StepCounter, Transform, TransformedEnv
from torchrl.envs.transforms import ActionMask

from torchrl_fl import ActionHistory, Constraint, ConstraintMonitor
from torchrl_fl.transforms import ConstraintSet


class KeysOnly(Transform):
    """Writes the monitor's default entries as constants: TorchRL's cost of carrying them."""

    def __init__(self, name: str):
        super().__init__()
        self.keys = [("constraints", name, leaf) for leaf in ("state", "violation",
                                                             "episode_violations")]

    def _values(self, batch):
        return (torch.zeros(batch, dtype=torch.int64), torch.zeros(*batch, 1, dtype=torch.bool),
                torch.zeros(*batch, 1, dtype=torch.int64))

    def _reset(self, tensordict, tensordict_reset):
        for key, value in zip(self.keys, self._values(tensordict_reset.batch_size), strict=True):
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        for key, value in zip(self.keys, self._values(next_tensordict.batch_size), strict=True):
            next_tensordict.set(key, value)
        return next_tensordict

    def transform_observation_spec(self, spec):
        spec[self.keys[0]] = Categorical(4, shape=spec.shape, dtype=torch.int64)
        spec[self.keys[1]] = Categorical(2, shape=(*spec.shape, 1), dtype=torch.bool)
        spec[self.keys[2]] = Unbounded(shape=(*spec.shape, 1), dtype=torch.int64)
        return spec

    def transform_input_spec(self, input_spec):
        input_spec["full_state_spec"][self.keys[0]] = Categorical(
            4, shape=input_spec.shape, dtype=torch.int64)
        input_spec["full_state_spec"][self.keys[2]] = Unbounded(
            shape=(*input_spec.shape, 1), dtype=torch.int64)
        return input_spec


def make_base(env_id: str) -> GymEnv:
    if env_id.startswith("MinAtar/"):
        import gymnasium
        import minatar.gym

        if env_id not in gymnasium.registry:
            minatar.gym.register_envs()
    return GymEnv(env_id)


def configs(env_id: str, c: Constraint) -> dict[str, TransformedEnv | GymEnv]:
    flat = {"state_key": "dfa_state", "violation_key": "violation",
            "count_key": "episode_violations"}
    return {
        "env alone": make_base(env_id),
        "env + StepCounter": TransformedEnv(make_base(env_id), StepCounter(max_steps=10**9)),
        "env + keys only": TransformedEnv(make_base(env_id), KeysOnly(c.name)),
        "env + monitor": TransformedEnv(make_base(env_id), ConstraintMonitor(c, mask_key=None)),
        "env + monitor (flat keys)": TransformedEnv(
            make_base(env_id), ConstraintMonitor(c, mask_key=None, **flat)),
        "env + monitor + history + mask": TransformedEnv(make_base(env_id), Compose(
            ConstraintMonitor(c), ActionHistory(10))),
        "  ... + ActionMask() (masked rand)": TransformedEnv(make_base(env_id), Compose(
            ConstraintMonitor(c), ActionHistory(10), ActionMask())),
    }


def loop(env, steps: int) -> None:
    td = env.reset()
    for _ in range(steps):
        env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)


def bench_batch1(env_id: str, c: Constraint, steps: int, repeats: int) -> None:
    envs = configs(env_id, c)
    best = dict.fromkeys(envs, float("inf"))
    for env in envs.values():
        env.set_seed(0)
        loop(env, steps // 4)
    for _ in range(repeats):
        for name, env in envs.items():
            gc.collect()
            start = clock()
            loop(env, steps)
            best[name] = min(best[name], (clock() - start) / steps)
    ref = best["env + StepCounter"]
    kind = clock_name()
    print(f"\n{env_id}, batch 1, {c.name} ({c.num_states} states), best of {repeats} x "
          f"{steps} steps, {kind} time")
    print(f"  {'configuration':34s} {'steps/s':>9s} {'us/step':>8s} {'vs StepCounter':>15s}")
    for name, t in best.items():
        print(f"  {name:34s} {1 / t:9.0f} {t * 1e6:8.1f} {ref / t:15.3f}")


class _BatchEnv(EnvBase):
    """A do-nothing batched env, just so the monitor can read specs."""

    def __init__(self, n: int, num_actions: int, one_hot: bool):
        super().__init__(batch_size=torch.Size([n]))
        cls = OneHot if one_hot else Categorical
        self.action_spec = cls(num_actions, shape=(n, num_actions) if one_hot else (n,))
        self.observation_spec = Composite(obs=Unbounded((n, 1)), shape=(n,))
        self.reward_spec = Unbounded((n, 1))

    def _reset(self, tensordict=None):
        return TensorDict({"obs": torch.zeros(self.batch_size + (1,))}, self.batch_size)

    def _step(self, tensordict):
        raise NotImplementedError

    def _set_seed(self, seed):
        return seed


def bench_step(n: int, c: Constraint, one_hot: bool, iters: int, **kwargs) -> float:
    env = TransformedEnv(_BatchEnv(n, c.num_actions, one_hot), ConstraintMonitor(c, **kwargs))
    monitor = env.transform
    td = env.reset()
    td.set("action", env.full_action_spec["action"].rand())
    base_next = TensorDict({"reward": torch.zeros(n, 1), "done": torch.zeros(n, 1, dtype=bool),
                            "terminated": torch.zeros(n, 1, dtype=bool)}, [n])
    nexts = [base_next.clone(False) for _ in range(iters)]
    for nxt in nexts[:10]:
        monitor._step(td, nxt)
    nexts = [base_next.clone(False) for _ in range(iters)]
    gc.collect()
    start = clock()
    for nxt in nexts:
        monitor._step(td, nxt)
    return (clock() - start) / iters / n * 1e9


class ToyBatchEnv(EnvBase):
    """A natively batched env of torch ops only: 4 actions, each env done with probability 1%.

    The observation is a running sum of the actions; ``_reset`` restarts only
    the rows its ``_reset`` entry names, as a vectorized env with partial
    resets does.
    """

    def __init__(self, n: int, num_actions: int = 4, done_prob: float = 0.01, seed: int = 0):
        super().__init__(batch_size=torch.Size([n]))
        self.done_prob = done_prob
        self.action_spec = Categorical(num_actions, shape=(n,))
        self.observation_spec = Composite(observation=Unbounded((n, 4)), shape=(n,))
        self.reward_spec = Unbounded((n, 1))
        self._generator = torch.Generator().manual_seed(seed)
        self._obs = torch.zeros(n, 4)

    def _reset(self, tensordict=None):
        n = self.batch_size[0]
        reset = None if tensordict is None else tensordict.get("_reset", None)
        obs = torch.zeros(n, 4)
        if reset is not None:
            obs = torch.where(reset.view(n, 1), obs, self._obs)
        self._obs = obs
        done = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict({"observation": obs, "done": done, "terminated": done.clone(),
                           "truncated": done.clone()}, self.batch_size)

    def _step(self, tensordict):
        obs = self._obs + tensordict.get("action").unsqueeze(-1).float()
        self._obs = obs
        done = torch.rand(self.batch_size[0], 1, generator=self._generator) < self.done_prob
        return TensorDict({"observation": obs, "reward": obs[:, :1], "done": done,
                           "terminated": done.clone(), "truncated": torch.zeros_like(done)},
                          self.batch_size)

    def _set_seed(self, seed):
        return seed


class EntriesOnly(Transform):
    """Writes zeros at the entries a monitor stack writes: TorchRL's cost of carrying them.

    The state and count entries are declared in the state spec too, as the
    monitors declare them, so a batched reset carries them the same way.
    """

    def __init__(self, names: list[str], num_actions: int, tally: bool):
        super().__init__()
        self.entries: dict[tuple, tuple] = {}
        for name in names:
            self.entries[("constraints", name, "state")] = ((), torch.int64, True)
            self.entries[("constraints", name, "violation")] = ((1,), torch.bool, False)
            self.entries[("constraints", name, "episode_violations")] = ((1,), torch.int64, True)
        self.entries[("action_mask",)] = ((num_actions,), torch.bool, False)
        self.entries[("constraints", "mask_fallback")] = ((1,), torch.bool, False)
        if tally:
            self.entries[("constraints", "mask_tally")] = ((2, num_actions), torch.float32, False)

    def _write(self, out):
        for key, (shape, dtype, _) in self.entries.items():
            out.set(key, torch.zeros(*out.batch_size, *shape, dtype=dtype))
        return out

    def _reset(self, tensordict, tensordict_reset):
        return self._write(tensordict_reset)

    def _step(self, tensordict, next_tensordict):
        return self._write(next_tensordict)

    def transform_observation_spec(self, spec):
        for key, (shape, dtype, _) in self.entries.items():
            spec[key] = Unbounded(shape=(*spec.shape, *shape), dtype=dtype)
        return spec

    def transform_input_spec(self, input_spec):
        for key, (shape, dtype, carried) in self.entries.items():
            if carried:
                input_spec[("full_state_spec", *key)] = Unbounded(
                    shape=(*input_spec.shape, *shape), dtype=dtype)
        return input_spec


def batched_configs(n: int) -> dict[str, EnvBase]:
    symbols = ["n", "f", "r", "l"]
    dither = Constraint.from_regex("no-dithering", ".* (l r){2}", symbols, penalty=-1.0)
    overact = Constraint.from_regex("no-overactuating", ".* (l{4} | r{4})", symbols,
                                    penalty=-1.0)
    fire = Constraint.from_regex("no-fire-spam", ".* f{3}", symbols, penalty=-1.0,
                                 reset="none")
    three = [dither, overact, fire]
    return {
        "env alone": ToyBatchEnv(n),
        "env + StepCounter": TransformedEnv(ToyBatchEnv(n), StepCounter(max_steps=10**9)),
        "env + monitor": TransformedEnv(ToyBatchEnv(n), ConstraintMonitor(dither)),
        "env + ConstraintSet(3)": TransformedEnv(ToyBatchEnv(n), ConstraintSet(three)),
        "env + 3 monitors by hand": TransformedEnv(ToyBatchEnv(n), Compose(
            ConstraintMonitor(three[0], write_tally=True),
            *(ConstraintMonitor(c) for c in three[1:]))),
        "entries of 1 (zeros)": TransformedEnv(ToyBatchEnv(n), EntriesOnly(
            [dither.name], 4, tally=False)),
        "entries of 3 (zeros)": TransformedEnv(ToyBatchEnv(n), EntriesOnly(
            [c.name for c in three], 4, tally=True)),
    }


def bench_batched(sizes: tuple[int, ...], repeats: int) -> None:
    kind = clock_name()
    print(f"\nTorch-batched toy env (4 actions, 1% done per step, step_and_maybe_reset), "
          f"us per env-step, median of {repeats}, {kind} time; ratio = StepCounter's / this")
    names = list(batched_configs(1))
    print(f"  {'B':>5s} " + " ".join(f"{name[:24]:>24s}" for name in names))
    for n in sizes:
        envs = batched_configs(n)
        steps = max(20, min(400, 100_000 // n))
        times: dict[str, list[float]] = {name: [] for name in envs}
        for env in envs.values():
            loop(env, steps // 4)
        for _ in range(repeats):
            for name, env in envs.items():
                gc.collect()
                start = clock()
                loop(env, steps)
                times[name].append((clock() - start) / steps / n)
        med = {name: statistics.median(t) for name, t in times.items()}
        ref = med["env + StepCounter"]
        print(f"  {n:5d} " + " ".join(f"{med[name] * 1e6:10.3f} ({ref / med[name]:5.2f}x)"
                                      .rjust(24) for name in names))
    print("  targets at B >= 256: env + monitor >= 0.90x, three constraints >= 0.80x "
          "(batch 1, part 1: monitor >= 0.78x)")


def main() -> None:
    chooser = argparse.ArgumentParser(add_help=False)
    chooser.add_argument("--part", type=int, nargs="+", choices=(1, 2, 3), default=[1, 2, 3],
                         help="the parts to run (default: all)")
    chooser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 256, 1024, 4096],
                         help="part 3's batch sizes (default: 1 64 256 1024 4096)")
    chosen, sys.argv[1:] = chooser.parse_known_args()
    args = micro_args(__doc__, "fewer steps and repeats")
    steps, repeats = (200, 5) if args.quick else (300, 25)
    step_repeats = 5 if args.quick else 15
    if 3 in chosen.part:
        bench_batched(tuple(chosen.sizes), 3 if args.quick else 7)
    if 1 in chosen.part:
        bench_part_1(steps, repeats)
    if 2 in chosen.part:
        bench_part_2(step_repeats)


def bench_part_1(steps: int, repeats: int) -> None:
    cartpole = Constraint.from_regex("no-lll", ".* l{3}", ["l", "r"], penalty=-1.0)
    bench_batch1("CartPole-v1", cartpole, steps, repeats)
    minatar = Constraint.from_preset("no-1d-dithering", env="MinAtar/Breakout-v1", penalty=-1.0)
    bench_batch1("MinAtar/Breakout-v1", minatar, steps, repeats)


def bench_part_2(step_repeats: int) -> None:
    minatar = Constraint.from_preset("no-1d-dithering", env="MinAtar/Breakout-v1", penalty=-1.0)
    seaquest = Constraint.from_preset("no-2d-dithering", env="ALE/Seaquest-v5")
    plain = Constraint(minatar.name, minatar.dfa, minatar.alphabet)
    print(f"\nConstraintMonitor._step alone, ns per env-step (best of {step_repeats})")
    print(f"  {'constraint':30s} {'actions':8s} {'entries':26s} {'B=64':>8s} {'B=4096':>8s}")
    cases = [
        (plain, "state+violation+mask", {"count_key": None}),
        (plain, "+ count (default)", {}),
        (minatar, "+ count + penalty + cost", {"cost_key": "cost"}),
        (seaquest, "state+violation+mask", {"count_key": None}),
        (seaquest, "+ count (default)", {}),
        (seaquest, "+ tally (write_tally=True)", {"write_tally": True}),
    ]
    for c, label, kwargs in cases:
        for one_hot in (False, True):
            times = [
                min(bench_step(n, c, one_hot, 400 if n == 64 else 100, **kwargs)
                    for _ in range(step_repeats))
                for n in (64, 4096)
            ]
            name = f"{c.name} (Q={c.num_states}, A={c.num_actions})"
            kind = "one-hot" if one_hot else "index"
            print(f"  {name:30s} {kind:8s} {label:26s} {times[0]:8.1f} {times[1]:8.1f}")


if __name__ == "__main__":
    main()
