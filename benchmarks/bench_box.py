"""Throughput of the constraint transforms on Box (continuous) actions, side by side in one process.

The constraints are the follow-up paper's sign dithering: ``(p n){3} | (n p){3}``
over the sign of a joint's torque, on joint 0 alone (one constraint over
:meth:`ActionPartition.sign(0) <torchrl_fl.automata.ActionPartition.sign>`),
and on joints 0, 1 and 2 (three constraints over one grid of the three signs,
eight cells). Each configuration runs a collector-like loop
(``rand_action`` + ``step_and_maybe_reset``: uniform random torques, which the
projection moves whenever they would dither):

- the env alone,
- env + ``StepCounter(max_steps=...)`` (the reference of every ratio),
- env + one ``ConstraintMonitor`` (state, violation, count, the mask over cells),
- env + a ``ConstraintSet`` of the three constraints,
- env + the monitor + ``ActionProjection`` of its constraint (outermost),
- env + the set + ``ActionProjection`` of the three (their product's lookahead),
- two rows that write zeros at the same entries as the monitor and as the set
  (as ``bench_transforms.EntriesOnly``: no DFA, no cells read): what TorchRL's
  step, ``step_mdp`` and partial-reset ``where`` cost to carry those entries,
  the floor under the monitors' rows.

Part 1: ``GymEnv("HalfCheetah-v5")``, batch 1, and eight HalfCheetahs in one
gymnasium ``SyncVectorEnv`` (one process, so that the CPU time counts the
physics; ``GymEnv(num_envs=8)`` steps them in worker processes).

Part 2: the tests' torch-batched toy Box env (``tests/transforms/box_env.py``:
torch ops only, 6 action dimensions in ``[-1, 1]``, 1% of the envs done per
step, reset in place through ``step_and_maybe_reset``'s partial resets), at B
in {1, 64, 256, 1024, 4096}.

Each row prints the time per env-step and the ratio StepCounter's / this
(1.0: as cheap as ``StepCounter``). Configurations are interleaved (A B C ...
A B C ...) and each keeps the median of its repeats, timed in CPU time of this
single-threaded process (``--wall`` for wall-clock time), so that other jobs on
a shared machine disturb the ratios as little as possible.

Run: ``python benchmarks/bench_box.py [--quick] [--part 1 2] [--sizes 256 4096]``.
"""

from __future__ import annotations

import argparse
import gc
import logging
import statistics
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from _timing import clock, clock_name, micro_args
from bench_transforms import EntriesOnly
from torchrl.envs import Compose, EnvBase, GymEnv, GymWrapper, StepCounter, TransformedEnv

from torchrl_fl import ActionPartition, ActionProjection, Constraint, ConstraintMonitor
from torchrl_fl.transforms import ConstraintSet

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests package
from tests.transforms.box_env import BoxEnv  # noqa: E402

#: Dimensions of the toy env's action (HalfCheetah's).
ACTION_DIM = 6


class Entries(EntriesOnly):
    """``bench_transforms.EntriesOnly`` for any batch shape, an unbatched env's included."""

    def _write(self, out):
        for key, (shape, dtype, _) in self.entries.items():
            out.set(key, torch.zeros((*out.batch_size, *shape), dtype=dtype))
        return out


def dithering(name: str, alphabet: ActionPartition, positive: list[str],
              negative: list[str]) -> Constraint:
    """No sign dithering ``(p n){3} | (n p){3}``, with ``p`` and ``n`` classes of cells."""
    p, n = f"[{' '.join(positive)}]", f"[{' '.join(negative)}]"
    return Constraint.from_regex(name, f".* (({p} {n}){{3}} | ({n} {p}){{3}})", alphabet,
                                 penalty=-1.0)


def constraints() -> tuple[Constraint, list[Constraint]]:
    """Joint 0's dithering alone, and joints 0, 1 and 2's over one grid of their signs."""
    one = dithering("no-dithering-0", ActionPartition.sign(0), ["p"], ["n"])
    grid = ActionPartition.grid({0: [0.0], 1: [0.0], 2: [0.0]},
                                lambda bins: "s" + "".join(map(str, bins)))
    three = []
    for joint in range(3):
        cells = [(symbol, int(symbol[1 + joint])) for symbol in grid.action_symbols]
        three.append(dithering(f"no-dithering-{joint}", grid,
                               [s for s, b in cells if b == 1], [s for s, b in cells if b == 0]))
    return one, three


def configs(make: Callable[[], EnvBase]) -> dict[str, EnvBase]:
    """The configurations compared, each on a fresh base env from ``make``."""
    one, three = constraints()
    return {
        "env alone": make(),
        "env + StepCounter": TransformedEnv(make(), StepCounter(max_steps=10**9)),
        "env + monitor": TransformedEnv(make(), ConstraintMonitor(one)),
        "env + ConstraintSet(3)": TransformedEnv(make(), ConstraintSet(three)),
        "env + monitor + projection": TransformedEnv(make(), Compose(
            ConstraintMonitor(one), ActionProjection([one]))),
        "env + set(3) + projection": TransformedEnv(make(), Compose(
            ConstraintSet(three), ActionProjection(three))),
        "entries of the monitor (zeros)": TransformedEnv(make(), Entries(
            [one.name], one.num_actions, tally=False)),
        "entries of the set (zeros)": TransformedEnv(make(), Entries(
            [c.name for c in three], three[0].num_actions, tally=True)),
    }


def loop(env: EnvBase, steps: int) -> None:
    td = env.reset()
    for _ in range(steps):
        env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)


def compare(title: str, envs: dict[str, EnvBase], batch: int, steps: int, repeats: int) -> None:
    """Interleave the configurations, print us per env-step and the ratio to StepCounter."""
    for env in envs.values():
        env.set_seed(0)
        loop(env, max(steps // 4, 2))
    times: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(repeats):
        for name, env in envs.items():
            gc.collect()
            start = clock()
            loop(env, steps)
            times[name].append((clock() - start) / steps / batch)
    med = {name: statistics.median(t) for name, t in times.items()}
    ref = med["env + StepCounter"]
    print(f"\n{title}: median of {repeats} x {steps} steps, {clock_name()} time")
    print(f"  {'configuration':30s} {'env-steps/s':>12s} {'us/env-step':>12s} "
          f"{'vs StepCounter':>15s}")
    for name, t in med.items():
        print(f"  {name:30s} {1 / t:12.0f} {t * 1e6:12.2f} {ref / t:15.3f}", flush=True)


def halfcheetah_vector(n: int) -> GymWrapper:
    """``n`` HalfCheetah-v5 envs stepped in this process (resetting in the same step)."""
    import gymnasium

    vector = gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make("HalfCheetah-v5") for _ in range(n)],
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP)
    return GymWrapper(vector)


def bench_halfcheetah(steps: int, repeats: int, vector: int) -> None:
    compare("HalfCheetah-v5, batch 1 (GymEnv)", configs(lambda: GymEnv("HalfCheetah-v5")),
            1, steps, repeats)
    compare(f"HalfCheetah-v5, batch {vector} (one SyncVectorEnv)",
            configs(lambda: halfcheetah_vector(vector)), vector, max(steps // 4, 20), repeats)


def bench_toy(sizes: tuple[int, ...], repeats: int) -> None:
    for n in sizes:
        steps = max(20, min(400, 100_000 // n))
        envs = configs(lambda n=n: BoxEnv(ACTION_DIM, batch_size=(n,), done_prob=0.01))
        compare(f"Torch-batched toy Box env (6 dims, 1% done per step), B={n}", envs, n, steps,
                repeats)
    print("\nFor reference, bench_transforms' targets on discrete actions (no Box targets are "
          "set): one monitor >= 0.90x and three constraints >= 0.80x at B >= 256, one monitor "
          ">= 0.78x at batch 1")


def main() -> None:
    chooser = argparse.ArgumentParser(add_help=False)
    chooser.add_argument("--part", type=int, nargs="+", choices=(1, 2), default=[1, 2],
                         help="the parts to run (default: both)")
    chooser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 256, 1024, 4096],
                         help="part 2's batch sizes (default: 1 64 256 1024 4096)")
    chosen, sys.argv[1:] = chooser.parse_known_args()
    args = micro_args(__doc__, "fewer steps and repeats")
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # GymWrapper's spec notice
    # a vector env's GymWrapper is a TransformedEnv: the transforms join its Compose
    warnings.filterwarnings("ignore", message="Nested TransformedEnvs")
    if 1 in chosen.part:
        bench_halfcheetah(100 if args.quick else 300, 3 if args.quick else 7, vector=8)
    if 2 in chosen.part:
        bench_toy(tuple(chosen.sizes), 3 if args.quick else 7)


if __name__ == "__main__":
    main()
