"""Cost of state-conditioned constraints, measured side by side in one process.

Part 1: ``ConstraintMonitor._step`` alone, in ns per env-step at batch 1, 64
and 4096, for an action-only constraint and a state-conditioned one with the
same number of DFA states over the same actions (Space Invaders' ``n l r f``):

- ``.* (l r){2}`` (5 states),
- ``.* (l r){2} & .* <!bullet-near>{4}`` (5 states, one proposition),

and the ratio of the extra cost of the labels to the action-only step
(target: at most 1.0, i.e. labels add no more than the monitor's own step).
The labeling step is reported separately: ``Labeler`` with a trivial
function (the transform's own cost) and with :class:`MinAtarLabels` on Space
Invaders observations ``bool [B, 10, 10, 6]``.

Then every labeler the package ships on its own input at B = 4096 (MinAtar
Breakout, Space Invaders and Seaquest frames, ALE Breakout's RAM), in ns per
env-step, with its ratio to the action-only monitor's step there (target: at
most 1.0).

Part 2: compile time of each state-conditioned preset (``compile_guarded``)
and of the constraint's tables (``Constraint.from_preset``), best of a few.

Timed in CPU time of this single-threaded process (``--wall`` for wall-clock).
Run: ``python benchmarks/bench_labels.py [--quick]``.
"""

from __future__ import annotations

import gc
import time

import torch
from _timing import clock, micro_args
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv

from torchrl_fl import Constraint, ConstraintMonitor
from torchrl_fl.games import labelings
from torchrl_fl.games.labelers import MINATAR_CHANNELS, AtariBreakoutRAMLabels, MinAtarLabels
from torchrl_fl.transforms import Labeler

ACTIONS = ["n", "l", "r", "f"]
PROPS = MinAtarLabels.propositions("space_invaders")


class _BatchEnv(EnvBase):
    """A do-nothing batched env with MinAtar-shaped observations, so the specs can be read."""

    def __init__(self, n: int):
        super().__init__(batch_size=torch.Size([n]))
        self.action_spec = Categorical(4, shape=(n,))
        self.observation_spec = Composite(
            observation=Unbounded((n, 10, 10, 6), dtype=torch.bool), shape=(n,))
        self.reward_spec = Unbounded((n, 1))

    def _reset(self, tensordict=None):
        obs = torch.rand(*self.batch_size, 10, 10, 6) < 0.1
        return TensorDict({"observation": obs}, self.batch_size)

    def _step(self, tensordict):
        raise NotImplementedError

    def _set_seed(self, seed):
        return seed


def _trivial(obs: torch.Tensor) -> torch.Tensor:
    return obs[..., 0, 0, :3]


def bench_monitor(n: int, c: Constraint, iters: int) -> float:
    """ns per env-step of the monitor's ``_step`` (labels, if any, already in the tds)."""
    transforms = [ConstraintMonitor(c)]
    if c.is_state_conditioned:
        transforms.insert(0, Labeler(PROPS, MinAtarLabels("space_invaders")))
    env = TransformedEnv(_BatchEnv(n), Compose(*transforms))
    monitor = env.transform[-1]
    td = env.reset()
    td.set("action", env.full_action_spec["action"].rand())
    base = TensorDict({"reward": torch.zeros(n, 1), "done": torch.zeros(n, 1, dtype=bool),
                       "terminated": torch.zeros(n, 1, dtype=bool)}, [n])
    if c.is_state_conditioned:
        base.update(td.select("labels"))  # the next labels, as the Labeler would write them
    for nxt in [base.clone(False) for _ in range(10)]:
        monitor._step(td, nxt)
    nexts = [base.clone(False) for _ in range(iters)]
    gc.collect()
    start = clock()
    for nxt in nexts:
        monitor._step(td, nxt)
    return (clock() - start) / iters / n * 1e9


def bench_labeler(n: int, fn, iters: int, props=PROPS, obs: torch.Tensor | None = None) -> float:
    """ns per env-step of ``Labeler._call`` on a batch of observations."""
    labeler = Labeler(props, fn)
    obs = torch.rand(n, 10, 10, 6) < 0.1 if obs is None else obs
    tds = [TensorDict({"observation": obs}, [n]) for _ in range(iters)]
    for td in tds[:10]:
        labeler._call(td.clone(False))
    gc.collect()
    start = clock()
    for td in tds:
        labeler._call(td)
    return (clock() - start) / iters / n * 1e9


def main() -> None:
    args = micro_args(__doc__, "fewer repeats")
    repeats = 3 if args.quick else 9
    plain = Constraint.from_regex("plain", ".* (l r){2}", ACTIONS)
    labeled = Constraint.from_regex("labeled", ".* (l r){2} & .* <!bullet-near>{4}", ACTIONS,
                                    propositions=PROPS)
    assert plain.num_states == labeled.num_states
    iters = {1: 2000, 64: 400, 4096: 60}
    print(f"ConstraintMonitor._step alone, ns per env-step (best of {repeats}); "
          f"Q={plain.num_states}, A={plain.num_actions}")
    print(f"  {'batch':>6s} {'action-only':>12s} {'with labels':>12s} {'extra/own':>10s} "
          f"{'Labeler(id)':>12s} {'Labeler(MinAtar)':>17s} {'MinAtar/own':>12s}")
    for n in (1, 64, 4096):
        t_plain = min(bench_monitor(n, plain, iters[n]) for _ in range(repeats))
        t_lab = min(bench_monitor(n, labeled, iters[n]) for _ in range(repeats))
        t_id = min(bench_labeler(n, _trivial, iters[n]) for _ in range(repeats))
        t_min = min(bench_labeler(n, MinAtarLabels("space_invaders"), iters[n])
                    for _ in range(repeats))
        print(f"  {n:6d} {t_plain:12.1f} {t_lab:12.1f} {(t_lab - t_plain) / t_plain:10.2f} "
              f"{t_id:12.1f} {t_min:17.1f} {t_min / t_plain:12.2f}")

    n = 4096
    t_plain = min(bench_monitor(n, plain, iters[n]) for _ in range(repeats))
    print(f"\nEvery shipped labeler (Labeler._call) at B={n}, ns per env-step (best of {repeats}); "
          f"the action-only monitor's step: {t_plain:.1f}")
    gen = torch.Generator().manual_seed(0)
    inputs = {f"MinAtarLabels({game!r})": (
        MinAtarLabels(game), MinAtarLabels.propositions(game),
        torch.rand(n, 10, 10, len(channels), generator=gen) < 0.1)
        for game, channels in MINATAR_CHANNELS.items()}
    inputs["AtariBreakoutRAMLabels()"] = (
        AtariBreakoutRAMLabels(), MinAtarLabels.propositions("breakout"),
        torch.randint(0, 256, (n, 128), generator=gen, dtype=torch.uint8))
    print(f"  {'labeler':34s} {'ns/env':>8s} {'/monitor':>9s}")
    for name, (fn, props, obs) in inputs.items():
        t = min(bench_labeler(n, fn, iters[n], props, obs) for _ in range(repeats))
        print(f"  {name:34s} {t:8.1f} {t / t_plain:9.2f}")

    print("\nState-conditioned presets: compile (compile_guarded) and tables "
          f"(Constraint.from_preset), ms, best of {repeats}")
    symbols = {"breakout": ["n", "l", "r"], "space_invaders": ACTIONS,
               "seaquest": ["n", "l", "u", "r", "d", "f"], "ale_breakout": ["n", "f", "r", "l"],
               "reacher": ["any"]}
    for name in labelings.state_conditioned_names():
        game = labelings.state_conditioned(name)[0]
        compile_s, table_s = [], []
        for _ in range(repeats):
            start = time.perf_counter()
            ldfa = labelings.build_state_conditioned(name, symbols[game])
            compile_s.append(time.perf_counter() - start)
            start = time.perf_counter()
            if game == "reacher":  # a continuous preset: its partition comes from the env
                Constraint.from_preset(name, env="Reacher-v5")
            else:
                Constraint.from_preset(name, alphabet=symbols[game])
            table_s.append(time.perf_counter() - start)
        print(f"  {name:38s} Q={ldfa.num_states:<3d} M={ldfa.num_labels:<3d} "
              f"compile {min(compile_s) * 1e3:7.2f}  constraint {min(table_s) * 1e3:7.2f}")


if __name__ == "__main__":
    main()
