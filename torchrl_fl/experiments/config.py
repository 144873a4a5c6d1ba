"""The training configuration: one dataclass, four presets, JSON round trip.

:class:`TrainConfig` holds every setting of a DQN or PPO run (``algo``); each field has a
docstring, which is its ``--help`` in ``torchrl-fl train`` (the CLI is generated
from the fields: :mod:`torchrl_fl.experiments.options`). Presets give the base
values and every field can be overridden:

- ``"paper-atari"``: the paper's section 5.1 settings, exactly: Atari
  Breakout, mean absolute error loss (``"l1"``), Adam with learning rate
  2.5e-4, gamma 0.99, epsilon-greedy from 1 to 0.1 over 10M steps, a replay
  memory of 1M samples, states of 4 frames, minibatches of 32 every 4 steps, a
  target network update every 10K steps, 10M steps, a shaping penalty of -1000.
  What the paper does not state follows Mnih et al. (2015): 50K random
  steps before learning, Atari rewards clipped to their sign (the penalty is
  added after clipping, so it keeps its -1000), no gradient clipping.
- ``"minatar"``: MinAtar Breakout, tuned to learn on a laptop CPU within about
  a million frames, after the MinAtar DQN baseline (Young and Tian, 2019):
  Huber loss, replay 100K, batch 32, epsilon 1 -> 0.1 over 100K frames, 5K
  random frames, a target update every 1000 updates. Unlike that baseline it
  makes one update every 4 frames (the paper's ratio; 4x less compute) with
  Adam at 1e-3 to make up for it, and steps 32 envs together (128 frames per
  collector iteration), which makes collection cheap. It goes from a return of
  about 0.4 (random) to about 5 within 300K frames. The shaping penalty is
  **-10** rather than the paper's -1000: MinAtar rewards are 0 or 1 and are
  not clipped, and with a Huber loss (gradients bounded by 1) a -1000 target
  takes so many updates to fit, and dominates the shared features so much,
  that reward learning stalls within a CPU budget; -10 still makes one
  violation cost ten bricks. Set ``penalty=-1000`` for the paper's value.
- ``"ppo-atari"``: PPO (``algo="ppo"``) with the standard Atari settings of
  Schulman et al. (2017) as CleanRL's ``ppo_atari`` uses them: 8 envs, 128
  steps each per batch, 4 epochs of 4 minibatches, clip 0.1, entropy 0.01,
  value 0.5, Adam 2.5e-4 annealed to 0, gradient norm 0.5, GAE 0.95, 10M
  frames, rewards clipped to their sign, lost lives end episodes for the
  targets; the paper's penalty of -1000.
- ``"ppo-minatar"``: PPO on MinAtar Breakout for a CPU: 16 envs, 64 steps each
  per batch, 4 epochs of 4 minibatches, clip 0.2, Adam 5e-4 annealed, the rest
  as ``"ppo-atari"``, and the MinAtar penalty of -10.

Frames are agent steps of the TorchRL env, summed over parallel envs (for
Atari, each is ``frame_skip`` emulator frames: the paper's "steps").

Example:
    >>> config = TrainConfig.from_preset("minatar", method="dfa-onehot", seed=3)
    >>> config.method, config.seed, config.loss
    ('dfa-onehot', 3, 'smooth_l1')
    >>> TrainConfig.from_dict(config.to_dict()) == config
    True
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.methods import BASELINE, get_method, method_names
from torchrl_fl.experiments.options import option, setting

__all__ = [
    "ALGOS", "COLLECTORS", "LAGRANGE_METHODS", "LOSSES", "LOGGERS", "MAX_SEED", "METHODS",
    "POTENTIAL_CHOICES", "PRESETS", "RESETS", "ConfigError", "TrainConfig",
]

#: The names of the training methods (:mod:`torchrl_fl.experiments.methods`).
METHODS: tuple[str, ...] = method_names()
#: Where the collector workers run: processes of this machine, or Ray actors
#: (:mod:`torchrl_fl.experiments.distributed`).
COLLECTORS: tuple[str, ...] = ("local", "ray")
#: Training recipes (:mod:`torchrl_fl.experiments.recipes`): DQN or PPO.
ALGOS: tuple[str, ...] = ("dqn", "ppo")
#: ``DQNLoss`` distance losses: mean absolute error, Huber, mean squared error.
LOSSES: tuple[str, ...] = ("l1", "smooth_l1", "l2")
#: Loggers: TorchRL's ``CSVLogger``, ``TensorboardLogger`` (needs tensorboard), or none.
LOGGERS: tuple[str, ...] = ("csv", "tensorboard", "none")
#: Monitor reset modes (see the Semantics page of the docs).
RESETS: tuple[str, ...] = ("full", "partial", "none")
#: Potential-based shaping over DFA states (:class:`~torchrl_fl.transforms.PotentialShaping`).
POTENTIAL_CHOICES: tuple[str, ...] = ("none", "distance", "learned")
#: Lagrange multiplier updates (:class:`~torchrl_fl.objectives.LagrangeMultiplier`).
LAGRANGE_METHODS: tuple[str, ...] = ("gradient", "pid")


#: The largest training seed: env ``i`` of worker ``w`` is seeded with ``seed + 1000 * w + i``,
#: which must stay below numpy's bound of 2**32.
MAX_SEED: int = 2**31 - 1

_GAME_ID = re.compile(r"(?:[A-Za-z0-9_.-]+/)?[A-Za-z0-9_.-]+-v\d+")
_DEVICE = re.compile(r"cpu|cuda(?::\d+)?|mps")


def _constraint_names() -> tuple[str, ...]:
    """The preset constraint names (the choices of ``constraints``), state-conditioned ones too."""
    from torchrl_fl.automata import presets

    return tuple(presets.names()) + presets.state_conditioned_names()


class ConfigError(TorchrlFLError):
    """A training setting has a bad value; the message names it and what was expected."""


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of one training run (DQN or PPO: ``algo``).

    Build it with :meth:`from_preset` (a preset plus overrides) or directly.
    Values are checked on construction; lists given for tuple fields are
    turned into tuples.

    Raises:
        ConfigError: If a field has a bad value (the message names the field,
            the value and what was expected).

    Example:
        >>> TrainConfig(total_frames=1000).method
        'baseline'
        >>> TrainConfig(method="dfa-twohot")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: method='dfa-twohot' is not a method; ...
    """

    # ---------------------------------------------------------------- what
    algo: str = option("dqn", choices=ALGOS)
    """Training recipe: dqn (torchrl_fl.experiments.dqn) or ppo (torchrl_fl.experiments.ppo)."""
    game: str = "MinAtar/Breakout-v1"
    """Gymnasium env id with its version: a MinAtar game (``MinAtar/Breakout-v1``) or an Atari game
    (``ALE/Breakout-v5``; Atari ids outside the ALE/ namespace do not fit the MinAtar network)."""
    constraints: tuple[str, ...] = option(("no-1d-dithering",), choices=_constraint_names)
    """Distinct preset constraint names (see ``torchrl-fl constraints list``); monitored in every
    method."""
    method: str = option(BASELINE.name, choices=METHODS)
    """One of METHODS: baseline (no shaping, no augmentation), no-augmentation (shaping only),
    action-history, dfa-onehot, dfa-embedding (all three with shaping)."""
    preset: str = "minatar"
    """The preset the other values came from (recorded for reference)."""
    seed: int = 0
    """Training seed (torch, numpy, random and the envs), in [0, 2**31 - 1]."""
    # ------------------------------------------------------------ how long
    total_frames: int = 1_000_000
    """Agent steps to train for, summed over envs."""
    frames_per_batch: int = 8
    """Agent steps collected per collector iteration, summed over envs (a multiple of num_envs *
    max(num_workers, 1))."""
    num_envs: int = 1
    """Envs stepped together per collector (batched with SerialEnv, or ParallelEnv if
    parallel_envs)."""
    parallel_envs: bool = False
    """Step the num_envs envs in subprocesses (ParallelEnv) instead of in turn (SerialEnv)."""
    num_workers: int = 0
    """Collector processes (DQN and PPO): 0 collects in the training process (Collector); n >= 1
    uses n worker processes (MultiSyncCollector), or n Ray actors with collector='ray'."""
    collector: str = option("local", choices=COLLECTORS)
    """Where the num_workers collector workers run: local (processes of this machine) or ray
    (TorchRL's RayCollector: Ray actors on the cluster at $RAY_ADDRESS, the sweep's cluster, or a
    local Ray started for the run; needs the [ray] extra and num_workers >= 1)."""
    device: str = "cpu"
    """Torch device of the networks, the loss and the replay buffer: cpu, cuda, cuda:N or mps."""
    num_threads: int = 1
    """torch.set_num_threads during training (0 keeps torch's default); 1 is fastest for MinAtar-
    sized networks."""
    # ------------------------------------------------------------- the DQN
    lr: float = 2.5e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    loss: str = option("smooth_l1", choices=LOSSES)
    """DQNLoss distance: l1 (mean absolute error, the paper), smooth_l1 (Huber) or l2."""
    double_dqn: bool = False
    """Double DQN targets (not in the paper)."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this value (None: no clipping)."""
    batch_size: int = 32
    """Minibatch size of each gradient update (at most buffer_size)."""
    buffer_size: int = 100_000
    """Replay memory capacity, in transitions."""
    init_random_frames: int = 5_000
    """Uniformly random agent steps before learning starts (and before epsilon starts to decay)."""
    train_every: int = 4
    """Agent steps per gradient update (the paper: a minibatch every 4 steps)."""
    target_update_frames: int = 4_000
    """Agent steps between hard target network updates (every target_update_frames / train_every
    updates)."""
    eps_start: float = 1.0
    """Initial exploration epsilon."""
    eps_end: float = 0.1
    """Final exploration epsilon."""
    eps_frames: int = 100_000
    """Agent steps over which epsilon decays linearly from eps_start to eps_end."""
    # ------------------------------------------------------------- the PPO
    ppo_epochs: int = 4
    """PPO only: passes over each collected batch."""
    num_minibatches: int = 4
    """PPO only: minibatches per pass (frames_per_batch must be a multiple)."""
    clip_epsilon: float = 0.2
    """PPO only: the clipping range of the probability ratio."""
    gae_lambda: float = 0.95
    """PPO only: the GAE lambda (of the reward and of the cost)."""
    entropy_coef: float = 0.01
    """PPO only: the entropy bonus coefficient."""
    value_coef: float = 0.5
    """PPO only: the critics' loss coefficient."""
    anneal_lr: bool = False
    """PPO only: decay the learning rate linearly to 0 over total_frames."""
    # ------------------------------------------------------- the constraints
    penalty: float = -10.0
    """Shaping reward on each violation, <= 0 (the paper: -1000); the baseline is trained without
    it."""
    reset: str = option("partial", choices=RESETS)
    """Monitor reset mode in training: full (a violation ends the episode), partial (the DFA
    restarts) or none."""
    history_k: int = 10
    """Actions kept by the action-history method (the paper: 10)."""
    embedding_dim: int = 3
    """node2vec embedding size of the dfa-embedding method (the paper: 3)."""
    enforce_train: bool = False
    """Enforce the constraints in training too: masked epsilon-greedy exploration and masked DQN
    targets."""
    lookahead: bool = True
    """Masks in training avoid dead ends (True) or only one-step violations (False, the paper's
    rule)."""
    potential: str = option("none", choices=POTENTIAL_CHOICES)
    """Dense potential-based shaping in training, gamma*Phi(q') - Phi(q) over DFA states: none,
    distance (Phi = penalty * 0.9**distance to violation) or learned (an online estimate)."""
    cost_budget: float = 1.0
    """Lagrangian methods: the violations per episode allowed per constraint, >= 0."""
    lagrange_method: str = option("pid", choices=LAGRANGE_METHODS)
    """Lagrangian methods: multiplier update, gradient (projected ascent) or pid."""
    lagrange_lr: float = 0.05
    """Lagrangian methods: the ascent step (gradient) or the integral gain (pid)."""
    lagrange_kp: float = 0.1
    """Lagrangian methods, pid: the proportional gain."""
    lagrange_kd: float = 0.0
    """Lagrangian methods, pid: the derivative gain."""
    # ---------------------------------------------------------------- Atari
    frame_stack: int = 4
    """Atari only: frames stacked per state (the paper: 4)."""
    frame_skip: int = 4
    """Atari only: emulator frames per agent step (ALE v5 frameskip)."""
    repeat_action_probability: float = 0.25
    """Atari only: sticky-action probability (the ALE v5 default)."""
    noop_max: int = 30
    """Atari only: at most this many random no-op steps after each reset (0 disables)."""
    reward_clip: bool = False
    """Clip the game reward to its sign in training (Mnih et al.; Atari); the shaping penalty is
    added after."""
    # -------------------------------------------------------------- outputs
    output_dir: str = "runs"
    """Folder holding the run folders."""
    run_name: str | None = None
    """Run folder name; default '<game>__<method>__<constraints>__s<seed>' (the method prefixed
    with 'ppo-' for algo=ppo; stable, so a rerun resumes it)."""
    checkpoint_every_frames: int = 50_000
    """Agent steps between checkpoints (and one at the end)."""
    checkpoint_buffer: bool = False
    """Save the replay buffer in each checkpoint, so a resumed run learns on from the same
    transitions instead of refilling an empty buffer (the whole storage: at buffer_size 100K,
    85 MB per checkpoint for MinAtar Breakout and 205 MB for Seaquest; tens of GB for the paper's
    Atari 1M)."""
    log: str = option("csv", choices=LOGGERS)
    """Logger: csv (TorchRL CSVLogger), tensorboard (needs the tensorboard package) or none."""
    log_every_frames: int = 5_000
    """Agent steps between two rows of training metrics."""

    def __post_init__(self) -> None:
        if isinstance(self.constraints, str):
            raise ConfigError(
                f"constraints={self.constraints!r} must be a sequence of preset names, "
                f"e.g. ({self.constraints!r},)."
            )
        object.__setattr__(self, "constraints", tuple(self.constraints))
        repeated = sorted({c for c in self.constraints if self.constraints.count(c) > 1})
        if repeated:
            raise ConfigError(
                f"constraints={self.constraints!r} names {repeated[0]!r} more than once: expected "
                "distinct preset names (a repeated constraint would be penalized twice)."
            )
        if not isinstance(self.game, str) or not _GAME_ID.fullmatch(self.game):
            raise ConfigError(
                f"{setting('game', self.game)} is not a versioned env id: expected NAME-vN or "
                "NAMESPACE/NAME-vN, e.g. 'MinAtar/Breakout-v1' or 'ALE/Breakout-v5'."
            )
        if not isinstance(self.device, str) or not _DEVICE.fullmatch(self.device):
            raise ConfigError(
                f"{setting('device', self.device)} is not a training device: expected 'cpu', "
                "'cuda', 'cuda:N' or 'mps'."
            )
        _check_choice("algo", self.algo, ALGOS)
        _check_choice("collector", self.collector, COLLECTORS)
        _check_choice("method", self.method, METHODS)
        _check_choice("loss", self.loss, LOSSES)
        _check_choice("log", self.log, LOGGERS)
        _check_choice("reset", self.reset, RESETS)
        _check_choice("potential", self.potential, POTENTIAL_CHOICES)
        _check_choice("lagrange_method", self.lagrange_method, LAGRANGE_METHODS)
        if self.algo not in get_method(self.method).algos:
            raise ConfigError(
                f"method={self.method!r} is not trained by algo={self.algo!r}; expected algo in "
                f"{get_method(self.method).algos}."
            )
        for name in ("total_frames", "frames_per_batch", "num_envs", "batch_size", "buffer_size",
                     "train_every", "target_update_frames", "eps_frames", "history_k",
                     "embedding_dim", "frame_stack", "frame_skip", "checkpoint_every_frames",
                     "log_every_frames", "ppo_epochs", "num_minibatches"):
            _check_int(name, getattr(self, name), low=1)
        for name in ("seed", "num_workers", "num_threads", "init_random_frames", "noop_max"):
            _check_int(name, getattr(self, name), low=0)
        if self.seed > MAX_SEED:
            raise ConfigError(f"{setting('seed', self.seed)} must be an int in [0, {MAX_SEED}] "
                              "(the range numpy, torch and the envs can all be seeded with).")
        _check_float("lr", self.lr, low=0.0, low_open=True)
        _check_float("penalty", self.penalty, high=0.0)  # a violation is never rewarded
        for name in ("cost_budget", "clip_epsilon", "entropy_coef", "value_coef", "lagrange_lr",
                     "lagrange_kp", "lagrange_kd"):
            _check_float(name, getattr(self, name), low=0.0)
        for name in ("gamma", "eps_start", "eps_end", "repeat_action_probability", "gae_lambda"):
            _check_float(name, getattr(self, name), low=0.0, high=1.0)
        if self.batch_size > self.buffer_size:
            raise ConfigError(
                f"batch_size={self.batch_size} must be <= buffer_size={self.buffer_size}: a "
                "minibatch is drawn from the replay buffer, which never holds more."
            )
        if self.max_grad_norm is not None:
            _check_float("max_grad_norm", self.max_grad_norm, low=0.0, low_open=True,
                         none=True)
        for name in ("double_dqn", "enforce_train", "lookahead", "reward_clip", "parallel_envs",
                     "anneal_lr"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{setting(name, getattr(self, name))} must be True or "
                                  "False.")
        method = get_method(self.method)
        if not self.constraints and (self.shaping or self.enforce_train or method.mask
                                     or method.lagrangian or self.potential != "none"):
            raise ConfigError(
                f"method={self.method!r} (enforce_train={self.enforce_train}) needs at least one "
                "constraint; got constraints=()."
            )
        if self.algo == "ppo" and self.frames_per_batch % self.num_minibatches:
            raise ConfigError(
                f"frames_per_batch={self.frames_per_batch} must be a multiple of "
                f"num_minibatches={self.num_minibatches} (PPO splits each batch into "
                "num_minibatches equal minibatches)."
            )
        if self.collector == "ray" and self.num_workers < 1:
            raise ConfigError(
                f"collector='ray' needs num_workers >= 1 (the remote collectors), got "
                f"num_workers={self.num_workers}."
            )
        workers = max(self.num_workers, 1)
        if self.frames_per_batch % (self.num_envs * workers):
            raise ConfigError(
                f"frames_per_batch={self.frames_per_batch} must be a multiple of num_envs * "
                f"max(num_workers, 1) = {self.num_envs * workers}."
            )
        if self.run_name is not None and not re.fullmatch(r"[A-Za-z0-9_.=+-]+", self.run_name):
            raise ConfigError(
                f"run_name={self.run_name!r} must be a plain folder name (letters, digits, "
                "'_', '.', '=', '+', '-')."
            )

    # ------------------------------------------------------------ derived
    @property
    def shaping(self) -> bool:
        """Whether the training reward gets the penalty (the method's ``shaping``)."""
        return get_method(self.method).shaping

    @property
    def name(self) -> str:
        """The run folder name: :attr:`run_name`, or game, method, constraints and seed.

        Example:
            >>> TrainConfig(method="dfa-onehot", seed=2).name
            'MinAtar-Breakout-v1__dfa-onehot__no-1d-dithering__s2'
        """
        if self.run_name is not None:
            return self.run_name
        game = re.sub(r"[^A-Za-z0-9_.-]+", "-", self.game)
        constraints = "+".join(self.constraints) or "none"
        method = self.method if self.algo == "dqn" else f"{self.algo}-{self.method}"
        return f"{game}__{method}__{constraints}__s{self.seed}"

    # --------------------------------------------------------- conversion
    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON-safe values (tuples become lists).

        Returns:
            ``{field: value}`` for every field.

        Example:
            >>> TrainConfig().to_dict()["constraints"]
            ['no-1d-dithering']
        """
        out = dataclasses.asdict(self)
        out["constraints"] = list(self.constraints)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Rebuild a config from :meth:`to_dict` output.

        Args:
            data: ``{field: value}``; fields left out take their defaults.

        Returns:
            The config.

        Raises:
            ConfigError: If a key is not a field, or a value is bad.

        Example:
            >>> TrainConfig.from_dict({"method": "dfa-onehot"}).method
            'dfa-onehot'
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(
                f"Unknown TrainConfig field(s) {unknown}; expected some of {sorted(names)}."
            )
        return cls(**dict(data))

    @classmethod
    def from_preset(cls, preset: str, **overrides: Any) -> TrainConfig:
        """A preset's settings with ``overrides`` on top.

        Args:
            preset: A name in :data:`PRESETS` (``"minatar"`` or ``"paper-atari"``).
            **overrides: Field values replacing the preset's.

        Returns:
            The config (its ``preset`` field set to ``preset``).

        Raises:
            ConfigError: If the preset or an override's name is unknown, or a value is bad.

        Example:
            >>> c = TrainConfig.from_preset("paper-atari", total_frames=1000)
            >>> c.loss, c.total_frames, c.penalty
            ('l1', 1000, -1000.0)
        """
        if preset not in PRESETS:
            raise ConfigError(f"Unknown preset {preset!r}; expected one of {tuple(PRESETS)}.")
        return cls.from_dict({**PRESETS[preset], "preset": preset, **overrides})

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with some fields changed (checked like a new config).

        Args:
            **changes: New field values.

        Returns:
            The new config.

        Example:
            >>> TrainConfig().replace(seed=5).seed
            5
        """
        return dataclasses.replace(self, **changes)


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        kind = {"algo": "a training recipe", "collector": "a collector", "method": "a method",
                "loss": "a loss", "log": "a logger", "reset": "a reset mode",
                "potential": "a potential", "lagrange_method": "a multiplier update"}[name]
        raise ConfigError(f"{setting(name, value)} is not {kind}; expected one of {choices}.")


def _check_int(name: str, value: Any, *, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{setting(name, value)} must be an int >= {low}.")


def _check_float(name: str, value: Any, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False, none: bool = False) -> None:
    ok = (not isinstance(value, bool) and isinstance(value, (int, float))
          and math.isfinite(value)
          and (low is None or (value > low if low_open else value >= low))
          and (high is None or value <= high))
    if not ok:
        if low is not None and high is not None:
            expected = f"in [{low:g}, {high:g}]"
        elif low is not None:
            expected = f"{'>' if low_open else '>='} {low:g}"
        else:
            expected = "" if high is None else f"<= {high:g}"
        expected = f"a finite number {expected}".rstrip() + (", or None" if none else "")
        raise ConfigError(f"{setting(name, value)} must be {expected}.")


#: Preset name -> field values (fields left out keep the TrainConfig defaults).
PRESETS: dict[str, dict[str, Any]] = {
    "paper-atari": {
        "game": "ALE/Breakout-v5",
        "total_frames": 10_000_000,
        "loss": "l1",
        "lr": 2.5e-4,
        "gamma": 0.99,
        "eps_start": 1.0,
        "eps_end": 0.1,
        "eps_frames": 10_000_000,
        "buffer_size": 1_000_000,
        "frame_stack": 4,
        "batch_size": 32,
        "train_every": 4,
        "target_update_frames": 10_000,
        "penalty": -1000.0,
        "init_random_frames": 50_000,
        "reward_clip": True,
        "max_grad_norm": None,
        "frames_per_batch": 4,
        "num_envs": 1,
        "checkpoint_every_frames": 250_000,
        "log_every_frames": 50_000,
    },
    "ppo-atari": {
        "algo": "ppo",
        "game": "ALE/Breakout-v5",
        "total_frames": 10_000_000,
        "lr": 2.5e-4,
        "anneal_lr": True,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "num_envs": 8,
        "frames_per_batch": 1024,
        "ppo_epochs": 4,
        "num_minibatches": 4,
        "clip_epsilon": 0.1,
        "entropy_coef": 0.01,
        "value_coef": 0.5,
        "max_grad_norm": 0.5,
        "frame_stack": 4,
        "reward_clip": True,
        "penalty": -1000.0,
        "checkpoint_every_frames": 250_000,
        "log_every_frames": 50_000,
    },
    "ppo-minatar": {
        "algo": "ppo",
        "game": "MinAtar/Breakout-v1",
        "total_frames": 1_000_000,
        "lr": 5e-4,
        "anneal_lr": True,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "num_envs": 16,
        "frames_per_batch": 1024,
        "ppo_epochs": 4,
        "num_minibatches": 4,
        "clip_epsilon": 0.2,
        "entropy_coef": 0.01,
        "value_coef": 0.5,
        "max_grad_norm": 0.5,
        "reward_clip": False,
        "penalty": -10.0,
        "checkpoint_every_frames": 100_000,
        "log_every_frames": 10_240,
    },
    "minatar": {
        "game": "MinAtar/Breakout-v1",
        "total_frames": 1_000_000,
        "loss": "smooth_l1",
        "lr": 1e-3,
        "gamma": 0.99,
        "eps_start": 1.0,
        "eps_end": 0.1,
        "eps_frames": 100_000,
        "buffer_size": 100_000,
        "batch_size": 32,
        "train_every": 4,
        "target_update_frames": 4_000,
        "penalty": -10.0,
        "init_random_frames": 5_000,
        "reward_clip": False,
        "max_grad_norm": None,
        "frames_per_batch": 128,
        "num_envs": 32,
        "checkpoint_every_frames": 50_000,
        "log_every_frames": 5_000,
    },
}
