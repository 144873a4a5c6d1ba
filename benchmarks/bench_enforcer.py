"""Cost of the constraint enforcer per call, measured side by side in one process.

For the ``minatar`` preset's network with ``dfa-onehot`` augmentation
(MinAtar/Breakout-v1, ``no-1d-dithering``), times per forward call, at batch
1 (collection), 32 (the DQN loss's batch) and 4096:

- the Q-value actor alone,
- :class:`~torchrl_fl.ConstraintEnforcer` around that same actor, for
  ``lookahead=True`` (tabulated joint masks), ``lookahead=False`` (tabulated)
  and ``"per-constraint"`` (masks computed per call),

with the enforcer's time above the actor and the ratio actor / enforcer
(1.00 = free). Every configuration is interleaved and keeps its best of
several repeats of CPU time of this single-threaded process, so other jobs on
a shared machine disturb the ratios as little as possible.

Run: ``python benchmarks/bench_enforcer.py [--quick]``.
"""

from __future__ import annotations

import torch
from _timing import clock, micro_args

from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.modules import ConstraintEnforcer


def _batch(reset_td, constraints, size: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    td = reset_td.expand(size).clone()
    for c in constraints:
        td[c.state_key] = torch.randint(0, c.num_states, (size,), generator=g)
    return td


def _per_call_us(module, td, calls: int) -> float:
    start = clock()
    for _ in range(calls):
        module(td)
    return (clock() - start) / calls * 1e6


def main() -> None:
    args = micro_args(__doc__, "fewer repeats")
    torch.set_grad_enabled(False)
    config = TrainConfig.from_preset("minatar", method="dfa-onehot")
    constraints = make_constraints(config)
    env = make_env(config.game, constraints, method=config.method)
    q_actor = make_agent(config, env, constraints).q_actor
    modules = {"Q-actor": q_actor}
    for lookahead in (True, False, "per-constraint"):
        modules[f"enforcer {lookahead!s}"] = ConstraintEnforcer(
            q_actor, constraints, lookahead=lookahead)
    reset_td = env.reset()
    repeats = 3 if args.quick else 7
    print(f"settings: {config.game}, {[c.name for c in constraints]}, dfa-onehot network, "
          f"1 torch thread, best of {repeats} interleaved repeats, CPU time")
    print(f"{'batch':>6} {'module':<26}{'us/call':>10}{'+us':>9}{'ratio':>8}")
    for size in (1, 32, 4096):
        td = _batch(reset_td, constraints, size)
        calls = max(5, min(400, 40_000 // size)) // (2 if args.quick else 1)
        for module in modules.values():
            _per_call_us(module, td.clone(), max(2, calls // 10))  # warm-up
        best = dict.fromkeys(modules, float("inf"))
        for _ in range(repeats):
            for name, module in modules.items():
                best[name] = min(best[name], _per_call_us(module, td, calls))
        plain = best["Q-actor"]
        for name, us in best.items():
            print(f"{size:>6} {name:<26}{us:10.1f}{us - plain:9.1f}{plain / us:8.2f}")


if __name__ == "__main__":
    main()
