"""Cost per step of the Gymnasium and SB3 wrappers against bare wrappers that do nothing.

Every row steps CartPole-v1 with the same pre-drawn random actions (so the
constraint side sees violations too, and no side pays for sampling) and
resets on the env's own terms. The constraint is the dithering one of the
tests, ``.* (l r){2}`` over CartPole's two actions; "3 constraints" adds
``.* l{4}`` and ``.* r{4}`` (their product has 25 joint states).

- Vector, B=64: ``gymnasium.vector.SyncVectorEnv`` of 64 CartPoles under a
  bare ``gymnasium.vector.VectorWrapper`` (the reference) and under
  :class:`~torchrl_fl.gym.VectorConstraintWrapper`, in the NEXT_STEP and
  SAME_STEP autoreset modes. Target: the wrapper adds at most 10% to the
  vector step (ratio >= 0.91).
- NumPy-batched vector, B=64: Gymnasium's ``CartPoleVectorEnv``
  (``vectorization_mode="vector_entry_point"``), whose step is a few NumPy
  operations too, so the wrapper's share is large there: its absolute cost
  per vector step is the figure to read.
- Single env: ``gym.make("CartPole-v1")`` under a bare ``gymnasium.Wrapper``
  and under :class:`~torchrl_fl.gym.ConstraintWrapper`.
- SB3, B=64: a ``DummyVecEnv`` of 64 CartPoles under a pass-through
  ``VecEnvWrapper`` and under :class:`~torchrl_fl.gym.ConstraintVecEnv`
  (skipped without the ``sb3`` extra).

The vector rows are also split within each run: a pass-through between the
wrapper and the env adds up the time spent in the env's ``step``, and the row
prints that share of the loop's time (``1 / share - 1`` is what the wrapper
adds), a figure the load of a shared machine moves far less than a ratio of
two separate runs.

Rows are interleaved (A B A B ...), each keeps the median of its repeats,
timed in CPU time of this single-threaded process (``--wall`` for wall-clock
time). Each row prints env-steps per second, microseconds per env-step and the
ratio bare / wrapped (1.0: as cheap as doing nothing).

Run: ``python benchmarks/bench_gym.py [--quick] [--wall]``.

Figures (2-core machine with one core busy, CPU time): SyncVectorEnv B=64,
bare / wrapped 0.889-0.982 as ratios of separate runs (7 runs), which the load
moves by a few percent; split within each run 0.931-0.951, the wrapper adding
5.1-7.4% (NEXT_STEP 0.938-0.944 in the last 2 runs, its reset step restarting
rows inside the core's step). The code before the fused core, same machine:
split 0.900-0.920, adding 8.7-11.2%. NumPy-batched CartPoleVectorEnv B=64:
0.60-0.65, the wrapper adding about 0.75 us per env-step (about 48 us per vector
step, against 78-90 us for the env). Single env 0.45-0.50 (about 11 us added
per step); SB3 DummyVecEnv B=64 0.76-0.81.
"""

from __future__ import annotations

import gc
import statistics
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from _timing import clock, clock_name, micro_args
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorWrapper

from torchrl_fl import Constraint
from torchrl_fl.gym import ConstraintWrapper, VectorConstraintWrapper

LR = ["l", "r"]
#: The target of the issue: the vector wrapper at B=64 adds at most 10%.
TARGET = 1 / 1.10


def constraints(n: int) -> list[Constraint]:
    """The dithering constraint, then (n=3) no four l and no four r in a row."""
    all_three = [Constraint.from_regex("no-dither", ".* (l r){2}", LR),
                 Constraint.from_regex("no-l4", ".* l{4}", LR),
                 Constraint.from_regex("no-r4", ".* r{4}", LR)]
    return all_three[:n]


def cartpoles(num_envs: int, mode: AutoresetMode) -> SyncVectorEnv:
    return SyncVectorEnv([lambda: gym.make("CartPole-v1")] * num_envs, autoreset_mode=mode)


class Timed(VectorWrapper):
    """A pass-through that adds up the time spent in the wrapped vector env's ``step``."""

    def __init__(self, env) -> None:
        super().__init__(env)
        self.seconds = 0.0

    def step(self, actions):
        start = clock()
        out = self.env.step(actions)
        self.seconds += clock() - start
        return out


def vector_loop(envs, actions: np.ndarray) -> Callable[[], None]:
    """Step ``envs`` through ``actions`` ``[steps, B]``, resetting done envs if DISABLED."""
    envs.reset(seed=0)

    def run() -> None:
        for row in actions:
            envs.step(row)

    return run


def single_loop(env: gym.Env, actions: np.ndarray) -> Callable[[], None]:
    env.reset(seed=0)

    def run() -> None:
        for a in actions:
            _, _, terminated, truncated, _ = env.step(int(a))
            if terminated or truncated:
                env.reset()

    return run


def sb3_loop(venv, actions: np.ndarray) -> Callable[[], None]:
    venv.reset()

    def run() -> None:
        for row in actions:
            venv.step(row)

    return run


def compare(title: str, loops: dict[str, Callable[[], None]], env_steps: int,
            repeats: int, reference: str) -> dict[str, float]:
    """Interleave the loops; print env-steps/s, us per env-step and bare / wrapped."""
    for run in loops.values():
        run()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in loops}
    for _ in range(repeats):
        for name, run in loops.items():
            gc.collect()
            start = clock()
            run()
            times[name].append((clock() - start) / env_steps)
    med = {name: statistics.median(t) for name, t in times.items()}
    ref = med[reference]
    print(f"\n{title}: median of {repeats} runs, {clock_name()} time")
    print(f"  {'configuration':42s} {'env-steps/s':>12s} {'us/env-step':>12s} {'bare/this':>10s}")
    for name, t in med.items():
        print(f"  {name:42s} {1 / t:12.0f} {t * 1e6:12.2f} {ref / t:10.3f}", flush=True)
    return {name: ref / t for name, t in med.items()}


def split(num_envs: int, steps: int, repeats: int, count: int,
          mode: AutoresetMode) -> float:
    """Median share of the wrapped loop's time spent inside the vector env (same runs)."""
    actions = np.random.default_rng(0).integers(0, 2, (steps, num_envs))
    timed = Timed(cartpoles(num_envs, mode))
    envs = VectorConstraintWrapper(timed, constraints(count))
    run = vector_loop(envs, actions)
    run()
    shares = []
    for _ in range(repeats):
        gc.collect()
        timed.seconds = 0.0
        start = clock()
        run()
        shares.append(timed.seconds / (clock() - start))
    return statistics.median(shares)


def bench_vector(num_envs: int, steps: int, repeats: int) -> dict[str, float]:
    actions = np.random.default_rng(0).integers(0, 2, (steps, num_envs))
    loops: dict[str, Callable[[], None]] = {}
    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        loops[f"bare VectorWrapper, {mode.name}"] = vector_loop(
            VectorWrapper(cartpoles(num_envs, mode)), actions)
        loops[f"VectorConstraintWrapper(1), {mode.name}"] = vector_loop(
            VectorConstraintWrapper(cartpoles(num_envs, mode), constraints(1)), actions)
        loops[f"VectorConstraintWrapper(3), {mode.name}"] = vector_loop(
            VectorConstraintWrapper(cartpoles(num_envs, mode), constraints(3)), actions)
    ratios = {}
    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        subset = {k: v for k, v in loops.items() if k.endswith(mode.name)}
        ratios.update(compare(f"CartPole-v1, SyncVectorEnv B={num_envs}, {mode.name}", subset,
                              steps * num_envs, repeats, f"bare VectorWrapper, {mode.name}"))
    print("\nThe same, split within each run (robust to load on a shared machine): the share "
          "of the wrapped loop spent inside the vector env's step (1.0: the wrapper is free)")
    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        for count in (1, 3):
            share = split(num_envs, steps, repeats, count, mode)
            name = f"VectorConstraintWrapper({count}), {mode.name}"
            print(f"  {name:42s} {share:10.3f}  (the wrapper adds {1 / share - 1:6.1%})")
            ratios[f"{name}, split"] = share
    return ratios


def bench_numpy_vector(num_envs: int, steps: int, repeats: int) -> None:
    """Gymnasium's NumPy-batched CartPoleVectorEnv: the wrapper's cost next to a cheap step."""
    def make():
        return gym.make_vec("CartPole-v1", num_envs=num_envs,
                            vectorization_mode="vector_entry_point")

    actions = np.random.default_rng(0).integers(0, 2, (steps, num_envs))
    loops = {
        "bare VectorWrapper": vector_loop(VectorWrapper(make()), actions),
        "VectorConstraintWrapper(1)": vector_loop(
            VectorConstraintWrapper(make(), constraints(1)), actions),
        "VectorConstraintWrapper(3)": vector_loop(
            VectorConstraintWrapper(make(), constraints(3)), actions),
    }
    compare(f"CartPole-v1, NumPy-batched CartPoleVectorEnv B={num_envs}, NEXT_STEP", loops,
            steps * num_envs, repeats, "bare VectorWrapper")


def bench_single(steps: int, repeats: int) -> None:
    actions = np.random.default_rng(0).integers(0, 2, steps)
    loops = {
        "bare gymnasium.Wrapper": single_loop(gym.Wrapper(gym.make("CartPole-v1")), actions),
        "ConstraintWrapper(1)": single_loop(
            ConstraintWrapper(gym.make("CartPole-v1"), constraints(1)), actions),
        "ConstraintWrapper(3)": single_loop(
            ConstraintWrapper(gym.make("CartPole-v1"), constraints(3)), actions),
    }
    compare("CartPole-v1, single env", loops, steps, repeats, "bare gymnasium.Wrapper")


def bench_sb3(num_envs: int, steps: int, repeats: int) -> None:
    try:
        from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper
    except ImportError:
        print("\nSB3 rows skipped: stable-baselines3 is not installed (the sb3 extra)")
        return
    from torchrl_fl.gym import ConstraintVecEnv

    class PassThrough(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            return self.venv.step_wait()

    def make():
        return DummyVecEnv([lambda: gym.make("CartPole-v1")] * num_envs)

    actions = np.random.default_rng(0).integers(0, 2, (steps, num_envs))
    loops = {
        "bare VecEnvWrapper": sb3_loop(PassThrough(make()), actions),
        "ConstraintVecEnv(1)": sb3_loop(ConstraintVecEnv(make(), constraints(1)), actions),
        "ConstraintVecEnv(3)": sb3_loop(ConstraintVecEnv(make(), constraints(3)), actions),
    }
    compare(f"CartPole-v1, SB3 DummyVecEnv B={num_envs}", loops, steps * num_envs, repeats,
            "bare VecEnvWrapper")


def main() -> None:
    args = micro_args(__doc__, "fewer steps and repeats")
    repeats = 3 if args.quick else 9
    ratios = bench_vector(64, 50 if args.quick else 200, repeats)
    bench_numpy_vector(64, 200 if args.quick else 1000, repeats)
    bench_single(2000 if args.quick else 10000, repeats)
    bench_sb3(64, 50 if args.quick else 200, repeats)
    print(f"\nTarget: the vector wrapper at B=64 adds at most 10% to CartPole's vector step "
          f"(bare/this >= {TARGET:.3f})")
    for name, ratio in ratios.items():
        if name.startswith("VectorConstraintWrapper"):
            print(f"  {name:42s} {ratio:.3f} {'met' if ratio >= TARGET else 'NOT met'}")


if __name__ == "__main__":
    main()
