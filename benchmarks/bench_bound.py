"""Each recipe's frames per second as a fraction of this machine's bound on its matrix work.

For the DQN recipe (the ``minatar`` preset) and the PPO recipe (``ppo-minatar``),
both on the preset's game, every setting read from
``TrainConfig.from_preset(...)``:

1. **Work per frame.** The network is the one the recipe builds (the
   ``AugmentedQNetwork`` inside :func:`~torchrl_fl.experiments.agents.make_agent`'s
   Q-value actor for DQN, inside :func:`~torchrl_fl.experiments.ppo.make_ppo_agent`'s
   actor for PPO, on the recipe's own env). Its floating-point work is counted
   from the shapes of its ``Conv2d`` and ``Linear`` layers: multiply-adds per
   sample (a conv: output elements x input channels per group x kernel area; a
   linear: ``in x out``), 2 FLOPs each. A backward pass computes each layer's
   weight gradient (the forward's multiply-adds again) and, where the layer's
   input requires a gradient, its input gradient (again the forward's); the
   first layer reads the observation, so it has no input gradient and the
   backward is a little under 2x the forward. The count is checked against
   ``torch.utils.flop_counter.FlopCounterMode`` on one forward and one backward
   of the network at the update batch (both printed). Per frame:

   - DQN: the collection forward (one observation, run at batch ``num_envs``),
     plus one update per ``train_every`` frames: the online forward, the target
     forward and the online backward on ``batch_size`` transitions
     (``double_dqn`` adds an online forward on the next observations).
   - PPO: the collection forward (batch ``num_envs``; it also writes the values
     GAE reads), the bootstrap values of the batch's last next observations
     (one forward at batch ``num_envs`` per ``frames_per_batch`` frames: the
     fewest GAE needs; the recipe also evaluates the next observation where a
     trajectory ended inside the batch), and ``ppo_epochs`` passes over the
     batch in minibatches of ``frames_per_batch / num_minibatches``, each a
     forward and a backward.

2. **Throughput.** Each of those layers, with the recipe's own weights, is timed
   at the batch the recipe runs it at, forward and backward, as plain torch
   calls in a tight loop on preallocated inputs: ``torch.conv2d`` on an input
   with the layout the network hands the conv (the channels-last observation
   moved to channels-first), ``aten.convolution_backward`` with the gradients
   autograd asks for, ``torch.addmm``/``torch.mm`` with ``out=`` buffers for
   the linears and their two gradients, and the bias gradients (a sum). The
   time per call is the fastest of several repeats, in this process's CPU time
   with one torch thread: the fastest this machine does that work. The peak of
   a 1024x1024 float32 matmul is printed as a reference.

3. **Bound.** Seconds of compute per frame = the sum over the work of calls per
   frame x measured seconds per call (each layer's FLOPs at the FLOP/s it
   reached at that shape); bound fps = 1 / that. Each recipe's steady-state fps
   (:func:`_timing.recipe_fps` on :func:`torchrl_fl.experiments.recipes.train`,
   measured between metrics rows after warm-up: past ``init_random_frames`` for
   DQN, past two batches for PPO) and the pure-PyTorch loops' fps
   (``bench_training.pure_fps`` with ``train()``'s CPU settings,
   ``bench_ppo.pure_fps`` over ``PurePPO``) are printed as fractions of the bound,
   the recipe and its pure loop interleaved (medians of ``--reps`` runs). A
   second table splits each one's CPU microseconds per frame into the matrix
   work (at the measured rates) and the rest (``1 / fps`` minus it).

**Not in the bound:** stepping the env, Python, TorchRL's env, transform,
collector, replay-buffer and loss layers, the constraint monitors, sampling
actions, the elementwise work of the network (the bool-to-float cast, ReLU and
its backward, the bias additions, flattening), the loss, gradient clipping and
Adam, copying the target network. The bound is the matrix work alone: a recipe
at fraction 1.0 would spend all its CPU time in the conv and linear kernels.

All figures are CPU time of this one process; on a shared machine they move
with the load (cache and memory bandwidth), so compare fractions from one run.

Run: ``python benchmarks/bench_bound.py [--frames N] [--reps R] [--quick]``.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import bench_ppo
import bench_training
import torch
from _timing import recipe_fps, side_by_side
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from torchrl_fl.experiments import recipes, training
from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import make_constraints
from torchrl_fl.experiments.ppo import make_ppo_agent
from torchrl_fl.modules import AugmentedQNetwork


@dataclass(frozen=True)
class Layer:
    """One conv or linear layer as the network's forward pass feeds it.

    Attributes:
        name: The layer's name in the network.
        module: The ``nn.Conv2d`` or ``nn.Linear`` (the recipe's weights).
        in_shape: One sample's input shape (``(C, H, W)`` or ``(F,)``).
        channels_last: Whether its input is laid out channels-last (a conv fed a
            ``[B, H, W, C]`` tensor moved to ``[B, C, H, W]``).
        input_grad: Whether its input requires a gradient (a backward pass then
            computes the input gradient too).
    """

    name: str
    module: nn.Conv2d | nn.Linear
    in_shape: tuple[int, ...]
    channels_last: bool
    input_grad: bool

    @property
    def out_shape(self) -> tuple[int, ...]:
        """One sample's output shape, from the layer's settings."""
        m = self.module
        if isinstance(m, nn.Linear):
            return (*self.in_shape[:-1], m.out_features)
        sizes = tuple((n + 2 * p - d * (k - 1) - 1) // s + 1 for n, p, d, k, s in zip(
            self.in_shape[1:], m.padding, m.dilation, m.kernel_size, m.stride, strict=True))
        return (m.out_channels, *sizes)

    @property
    def macs(self) -> int:
        """Multiply-adds of one sample's forward."""
        m = self.module
        if isinstance(m, nn.Linear):
            return math.prod(self.in_shape) * m.out_features
        return (math.prod(self.out_shape) * (m.in_channels // m.groups)
                * math.prod(m.kernel_size))

    def flops(self, kind: str, batch: int) -> int:
        """FLOPs of a ``"forward"`` or ``"backward"`` at ``batch`` samples (2 per multiply-add)."""
        passes = 1 if kind == "forward" else 1 + int(self.input_grad)
        return 2 * self.macs * batch * passes


def layers_of(network: nn.Module, obs: torch.Tensor) -> list[Layer]:
    """The conv and linear layers of ``network`` in call order, seen on one forward of ``obs``.

    Args:
        network: The recipe's network.
        obs: A batch of one observation, as the env gives it.

    Returns:
        One :class:`Layer` per conv or linear layer, with the input it was fed.

    Raises:
        ValueError: If the network holds parameters outside ``Conv2d`` and ``Linear``
            layers (work this count does not cover), a conv has string padding, or a
            layer runs more than once per forward.
    """
    found: list[Layer] = []
    names = {m: n for n, m in network.named_modules()}
    for name, m in network.named_modules():
        own = list(m.parameters(recurse=False))
        if own and not isinstance(m, (nn.Conv2d, nn.Linear)):
            raise ValueError(f"Layer {name!r} ({type(m).__name__}) has parameters; expected "
                             "only Conv2d and Linear layers to hold the network's work.")
        if isinstance(m, nn.Conv2d) and isinstance(m.padding, str):
            raise ValueError(f"Conv {name!r} has padding={m.padding!r}; expected int padding.")

    def hook(module, args):
        x = args[0]
        cl = x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(
            memory_format=torch.channels_last)
        found.append(Layer(names[module], module, tuple(x.shape[1:]), cl, x.requires_grad))

    handles = [m.register_forward_pre_hook(hook) for m in network.modules()
               if isinstance(m, (nn.Conv2d, nn.Linear))]
    try:
        with torch.enable_grad():
            network(obs)
    finally:
        for h in handles:
            h.remove()
    if len({layer.name for layer in found}) != len(found):
        raise ValueError(f"A layer ran more than once per forward: {[x.name for x in found]}; "
                         "expected each conv and linear layer once.")
    return found


def counted_flops(network: nn.Module, obs: torch.Tensor) -> tuple[int, int]:
    """``FlopCounterMode``'s FLOPs for one forward of ``obs`` and one backward of its sum.

    Args:
        network: The network (its gradients are cleared afterwards).
        obs: A batch of observations.

    Returns:
        (forward FLOPs, backward FLOPs).
    """
    with FlopCounterMode(display=False) as forward:
        out = network(obs)
    loss = out.sum()
    with FlopCounterMode(display=False) as backward:
        loss.backward()
    network.zero_grad(set_to_none=True)
    return forward.get_total_flops(), backward.get_total_flops()


def cpu_seconds_per_call(fn: Callable[[], object], min_time: float, repeats: int) -> float:
    """The fastest of ``repeats`` timings of ``fn``, in CPU seconds per call.

    Each timing runs ``fn`` in a loop long enough to take about ``min_time``.
    """
    fn()
    n = 1
    while True:
        start = time.process_time()
        for _ in range(n):
            fn()
        elapsed = time.process_time() - start
        if elapsed >= min_time / 4:
            break
        n *= 2
    n = max(1, round(n * min_time / max(elapsed, 1e-9)))
    best = math.inf
    for _ in range(repeats):
        start = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - start) / n)
    return best


def layer_call(layer: Layer, kind: str, batch: int) -> Callable[[], object]:
    """A plain-torch call doing ``layer``'s ``kind`` pass at ``batch``, inputs preallocated.

    Args:
        layer: The layer (its weights are used as they are).
        kind: ``"forward"`` or ``"backward"`` (the gradients autograd computes for it:
            weight, bias and, where ``layer.input_grad``, input).
        batch: Samples per call.

    Returns:
        A function of no argument doing one such pass.
    """
    m = layer.module
    w = m.weight.detach()
    b = None if m.bias is None else m.bias.detach()
    if isinstance(m, nn.Conv2d):
        c, h, wd = layer.in_shape
        x = (torch.rand(batch, h, wd, c).movedim(-1, -3) if layer.channels_last
             else torch.rand(batch, c, h, wd))
        args = (m.stride, m.padding, m.dilation)
        if kind == "forward":
            return lambda: torch.conv2d(x, w, b, *args, m.groups)
        g = torch.rand_like(torch.conv2d(x, w, b, *args, m.groups))
        mask = [layer.input_grad, True, b is not None]
        bias_sizes = None if b is None else [m.out_channels]
        return lambda: torch.ops.aten.convolution_backward(
            g, x, w, bias_sizes, list(m.stride), list(m.padding), list(m.dilation), False,
            [0, 0], m.groups, mask)
    x = torch.rand(batch, *layer.in_shape).reshape(-1, m.in_features)
    rows = x.shape[0]
    if kind == "forward":
        y = torch.empty(rows, m.out_features)
        wt = w.t()
        if b is None:
            return lambda: torch.mm(x, wt, out=y)
        return lambda: torch.addmm(b, x, wt, out=y)
    g = torch.rand(rows, m.out_features)
    gi, gw, gb = torch.empty_like(x), torch.empty_like(w), torch.empty(m.out_features)
    gt = g.t()

    def backward():
        if layer.input_grad:
            torch.mm(g, w, out=gi)
        torch.mm(gt, x, out=gw)
        if b is not None:
            torch.sum(g, 0, out=gb)

    return backward


@dataclass(frozen=True)
class Work:
    """One pass of the network a recipe runs: its kind, batch and calls per frame."""

    label: str
    kind: str  # "forward" or "backward"
    batch: int
    per_frame: float


def recipe_work(config: TrainConfig) -> list[Work]:
    """The network passes per frame of ``config``'s recipe (module docstring, point 1).

    Args:
        config: A DQN or PPO config.

    Returns:
        One :class:`Work` per pass: collection, then learning.
    """
    collect = Work("collection forward", "forward", config.num_envs, 1 / config.num_envs)
    if config.algo == "dqn":
        dqn = config.dqn
        per = 1 / dqn.train_every
        work = [collect, Work("online forward", "forward", dqn.batch_size, per),
                Work("target forward", "forward", dqn.batch_size, per)]
        if dqn.double_dqn:
            work.append(Work("online forward (next obs)", "forward", dqn.batch_size, per))
        return work + [Work("online backward", "backward", dqn.batch_size, per)]
    ppo = config.ppo
    minibatch = config.frames_per_batch // ppo.num_minibatches
    per = ppo.ppo_epochs * ppo.num_minibatches / config.frames_per_batch
    return [collect,
            Work("GAE bootstrap values", "forward", config.num_envs, 1 / config.frames_per_batch),
            Work("update forward", "forward", minibatch, per),
            Work("update backward", "backward", minibatch, per)]


def recipe_network(config: TrainConfig) -> tuple[nn.Module, torch.Tensor]:
    """The network the recipe builds (on the recipe's env) and one observation for it.

    Args:
        config: A DQN or PPO config.

    Returns:
        (the ``AugmentedQNetwork``, a reset observation of batch 1).

    Raises:
        ValueError: If the agent does not hold exactly one ``AugmentedQNetwork``, or
            the method feeds it an augmentation (only the plain network is counted).
    """
    constraints = make_constraints(config)
    env = training.EnvFactory(config, constraints, config.seed)()
    agent = (make_agent(config, env, constraints) if config.algo == "dqn"
             else make_ppo_agent(config, env, constraints))
    module = agent.q_actor
    nets = [m for m in module.modules() if isinstance(m, AugmentedQNetwork)]
    if len(nets) != 1:
        raise ValueError(f"Expected one AugmentedQNetwork in the {config.algo} agent, "
                         f"found {len(nets)}.")
    obs = env.reset().get("observation")[:1].clone()
    env.close()
    if nets[0].aug_dim:
        raise ValueError(f"method={config.method!r} feeds an augmentation; this benchmark "
                         "counts the plain network (a baseline method).")
    return nets[0], obs


def peak_gflops(n: int, min_time: float, repeats: int) -> float:
    """GFLOP/s of an ``n x n`` float32 matmul (``out=``), the fastest of ``repeats``."""
    a, b, c = torch.rand(n, n), torch.rand(n, n), torch.empty(n, n)
    seconds = cpu_seconds_per_call(lambda: torch.mm(a, b, out=c), min_time, repeats)
    return 2 * n**3 / seconds / 1e9


def bound(name: str, config: TrainConfig, min_time: float,
          repeats: int) -> tuple[float, float]:
    """Print the recipe's work, the FLOP/s its layers reach and its bound.

    Args:
        name: The recipe's label.
        config: Its config.
        min_time: CPU seconds per timing loop.
        repeats: Timing loops per layer pass (the fastest counts).

    Returns:
        (FLOPs per frame, seconds of matrix work per frame at the measured rates).
    """
    network, obs = recipe_network(config)
    layers = layers_of(network, obs)
    work = recipe_work(config)
    print(f"\n{name}: {config.game}, method {config.method}, num_envs {config.num_envs}, "
          f"frames_per_batch {config.frames_per_batch}")
    for layer in layers:
        print(f"  {layer.name:<14}{type(layer.module).__name__:<8} in {layer.in_shape} "
              f"out {layer.out_shape}{' channels-last input' if layer.channels_last else ''}"
              f"{'' if layer.input_grad else ', no input gradient'}: "
              f"{layer.macs:,} multiply-adds per sample")
    check = max(w.batch for w in work)
    fwd_counted, bwd_counted = counted_flops(network, obs.expand(check, *obs.shape[1:]))
    fwd = sum(layer.flops("forward", check) for layer in layers)
    bwd = sum(layer.flops("backward", check) for layer in layers)
    print(f"  FLOPs at batch {check}: forward {fwd:,} counted here, {fwd_counted:,} by "
          f"FlopCounterMode; backward {bwd:,} here, {bwd_counted:,} by FlopCounterMode"
          f"{'' if (fwd, bwd) == (fwd_counted, bwd_counted) else '  <- MISMATCH'}")

    times: dict[tuple[str, str, int], float] = {}
    for w in work:
        for layer in layers:
            key = (layer.name, w.kind, w.batch)
            if key not in times:
                times[key] = cpu_seconds_per_call(layer_call(layer, w.kind, w.batch),
                                                  min_time, repeats)
    print(f"  {'layer pass':<34}{'batch':>6}{'MFLOP':>9}{'us/call':>10}{'GFLOP/s':>9}")
    for (lname, kind, batch), seconds in times.items():
        flops = next(x for x in layers if x.name == lname).flops(kind, batch)
        print(f"  {lname + ' ' + kind:<34}{batch:>6}{flops / 1e6:9.3f}{seconds * 1e6:10.1f}"
              f"{flops / seconds / 1e9:9.2f}")
    print(f"  {'work per frame':<34}{'batch':>6}{'calls/frame':>12}{'MFLOP/frame':>12}"
          f"{'us/frame':>10}{'GFLOP/s':>9}")
    total_flops = total_seconds = 0.0
    for w in work:
        flops = w.per_frame * sum(layer.flops(w.kind, w.batch) for layer in layers)
        seconds = w.per_frame * sum(times[(layer.name, w.kind, w.batch)] for layer in layers)
        total_flops, total_seconds = total_flops + flops, total_seconds + seconds
        print(f"  {w.label:<34}{w.batch:>6}{w.per_frame:12.5f}{flops / 1e6:12.3f}"
              f"{seconds * 1e6:10.2f}{flops / seconds / 1e9:9.2f}")
    print(f"  {'total':<34}{'':>6}{'':>12}{total_flops / 1e6:12.3f}{total_seconds * 1e6:10.2f}"
          f"{total_flops / total_seconds / 1e9:9.2f}   bound {1 / total_seconds:,.0f} fps")
    return total_flops, total_seconds


def dqn_runs(frames: int) -> tuple[TrainConfig, int]:
    """The ``minatar`` config for a short run and its warm-up (frames before timing)."""
    config = TrainConfig.from_preset("minatar", num_threads=1, checkpoint_every_frames=10**9)
    dqn, step = config.dqn, config.frames_per_batch
    learn_after = max(dqn.batch_size, min(dqn.init_random_frames, dqn.buffer_size))
    log = step * max(1, 1024 // step)
    warmup = -(-(learn_after + log) // log) * log
    total = warmup + -(-frames // log) * log
    return config.replace(total_frames=total, log_every_frames=log), warmup


def ppo_runs(frames: int) -> tuple[TrainConfig, int]:
    """The ``ppo-minatar`` config for a short run and its warm-up (two batches)."""
    config = TrainConfig.from_preset("ppo-minatar", num_threads=1, checkpoint_every_frames=10**9)
    step = config.frames_per_batch
    warmup = 2 * step
    total = warmup + -(-frames // step) * step
    return config.replace(total_frames=total, log_every_frames=step), warmup


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4_096,
                        help="frames per run after warm-up (rounded up to whole metrics rows)")
    parser.add_argument("--reps", type=int, default=3, help="interleaved runs per side")
    parser.add_argument("--quick", action="store_true",
                        help="2048 frames, 1 rep, shorter layer timings")
    args = parser.parse_args()
    if args.quick:
        args.frames, args.reps = 2_048, 1
    min_time, repeats = (0.02, 3) if args.quick else (0.1, 5)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    print(f"one torch thread, CPU time; layer timings: fastest of {repeats} loops of "
          f"~{min_time:g} s")
    print(f"reference: 1024x1024 float32 matmul peak "
          f"{peak_gflops(1024, min_time, repeats):.1f} GFLOP/s")

    runs = {"DQN (minatar)": dqn_runs(args.frames), "PPO (ppo-minatar)": ppo_runs(args.frames)}
    pure = {"DQN (minatar)": lambda c, w: bench_training.pure_fps(c, w, tuned=True),
            "PPO (ppo-minatar)": bench_ppo.pure_fps}
    bounds = {name: bound(name, config, min_time, repeats)
              for name, (config, _) in runs.items()}

    measured = {}
    for name, (config, warmup) in runs.items():
        print(f"\n{name}: train() vs the pure-PyTorch loop, {config.total_frames - warmup} "
              f"frames after {warmup} of warm-up, {args.reps} interleaved run(s) each")
        measured[name] = side_by_side(
            "train()", lambda c=config, w=warmup: recipe_fps(recipes.train, c, w),
            "pure", lambda c=config, w=warmup, f=pure[name]: f(c, w), args.reps)

    print("\nBound = matrix work alone (conv + linear layers, forward and backward, at the "
          "recipe's batches); CPU-time fps, medians")
    print(f"{'recipe':<19}{'MFLOP/frame':>12}{'GFLOP/s':>9}{'bound fps':>11}"
          f"{'train() fps':>12}{'fraction':>9}{'pure fps':>10}{'fraction':>9}")
    for name, (flops, seconds) in bounds.items():
        limit = 1 / seconds
        r, p = measured[name]
        print(f"{name:<19}{flops / 1e6:12.3f}{flops / seconds / 1e9:9.2f}{limit:11,.0f}"
              f"{r:12,.0f}{r / limit:9.3f}{p:10,.0f}{p / limit:9.3f}")
    print("CPU us per frame: the matrix work at the measured rates, and the rest (env, Python, "
          "TorchRL, elementwise work, optimizer)")
    print(f"{'recipe':<19}{'matrix':>9}{'train() rest':>14}{'pure rest':>11}")
    for name, (_, seconds) in bounds.items():
        r, p = measured[name]
        print(f"{name:<19}{seconds * 1e6:9.1f}{(1 / r - seconds) * 1e6:14.1f}"
              f"{(1 / p - seconds) * 1e6:11.1f}")


if __name__ == "__main__":
    main()
