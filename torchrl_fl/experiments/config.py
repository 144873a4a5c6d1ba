"""The training configuration: common settings and one section per concern, four presets.

:class:`TrainConfig` holds every setting of a DQN or PPO run (``algo``): the
common ones (what to train, for how long, on what, with which constraints), then
one section per learner and per concern, each a small frozen dataclass checked
on its own: :class:`DQNSettings` (``config.dqn``), :class:`PPOSettings`
(``config.ppo``), :class:`LagrangianSettings` (``config.lagrangian``),
:class:`AtariSettings` (``config.atari``) and :class:`OutputSettings`
(``config.output``). Every setting has one flat name, unique across sections:
it is the keyword of :class:`TrainConfig`, :meth:`~TrainConfig.replace` and
:meth:`~TrainConfig.from_preset`, the key of :meth:`~TrainConfig.to_dict` and of
study files, and the flag of ``torchrl-fl train`` (``batch_size`` ->
``--batch-size``), whose help is the docstring under the field (the CLI is
generated from the fields: :mod:`torchrl_fl.experiments.flags`). Presets give
the base values and every setting can be overridden:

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
- ``"ppo-mujoco"``: PPO with a ``TanhNormal`` actor on HalfCheetah-v5 (any
  Gymnasium MuJoCo id fits) with the standard MuJoCo settings of Schulman et al.
  (2017) as CleanRL's ``ppo_continuous_action`` uses them: 2048 steps per batch,
  10 epochs of minibatches of 64, clip 0.2, no entropy bonus, value 0.5, Adam
  3e-4 annealed to 0, gradient norm 0.5, GAE 0.95, gamma 0.99, separate 64x64
  tanh actor and critic MLPs, 1M frames. They fit 2 CPUs as they are (the update
  of a batch costs about as much as collecting it); the one change is that the
  2048 steps come from 8 envs stepped together (256 steps each, collection twice
  as fast as one env's 2048) instead of one env. Observations are normalized with
  fixed statistics of a random rollout (:mod:`~torchrl_fl.experiments.continuous`),
  the reward is the env's own; constraint ``halfcheetah-dithering`` (joint 0's
  torque sign) with a penalty of -10 per violation.
- ``"sac-mujoco"``: SAC (TorchRL's ``SACLoss``, twin critics, learned
  temperature) on HalfCheetah-v5 with the settings of Haarnoja et al. (2018):
  256x256 ReLU MLPs, Adam 3e-4, batch 256, a replay memory of 1M, one update per
  frame after 10K random frames, soft target updates at 0.005, 1M frames; one env,
  16 frames per collector iteration (then 16 updates). On 2 CPUs its update, not
  the env, sets the pace (``benchmarks/bench_ppo_mujoco.py`` measures both recipes).

Frames are agent steps of the TorchRL env, summed over parallel envs (for
Atari, each is ``frame_skip`` emulator frames: the paper's "steps").

Example:
    >>> config = TrainConfig.from_preset("minatar", method="dfa-onehot", seed=3)
    >>> config.method, config.seed, config.dqn.loss
    ('dfa-onehot', 3, 'smooth_l1')
    >>> config.replace(batch_size=64).dqn.batch_size
    64
    >>> TrainConfig.from_dict(config.to_dict()) == config
    True
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments.flags import option, section, setting
from torchrl_fl.experiments.game_ids import is_box_game, slug
from torchrl_fl.experiments.methods import BASELINE, get_method, method_names
from torchrl_fl.objectives import MULTIPLIER_METHODS

__all__ = [
    "ALGOS", "COLLECTORS", "LOGGERS", "LOSSES", "MAX_SEED", "METHODS", "NOT_LEARNED",
    "POTENTIAL_CHOICES", "PRESETS", "RESETS", "RESUMABLE_FIELDS", "SECTIONS", "AtariSettings",
    "ConfigError", "DQNSettings", "LagrangianSettings", "OutputSettings", "PPOSettings",
    "SACSettings",
    "TrainConfig", "check_bool", "check_choice", "check_float", "check_int", "config_differences",
    "LOGGER_PACKAGES", "check_allows_actions", "check_logger", "constraint_spec", "parse_actions",
]

#: The names of the training methods (:mod:`torchrl_fl.experiments.methods`).
METHODS: tuple[str, ...] = method_names()
#: Where the collector workers run: processes of this machine, or Ray actors
#: (:mod:`torchrl_fl.experiments.ray_collection`).
COLLECTORS: tuple[str, ...] = ("local", "ray")
#: The learners (:mod:`torchrl_fl.experiments.dqn`, :mod:`torchrl_fl.experiments.ppo`,
#: :mod:`torchrl_fl.experiments.sac`; SAC trains MuJoCo games only).
ALGOS: tuple[str, ...] = ("dqn", "ppo", "sac")
#: ``DQNLoss`` distance losses: mean absolute error, Huber, mean squared error.
LOSSES: tuple[str, ...] = ("l1", "smooth_l1", "l2")
#: Loggers: TorchRL's ``CSVLogger``, ``TensorboardLogger`` (needs tensorboard),
#: ``WandbLogger`` (needs wandb), ``MLFlowLogger`` (needs mlflow), or none.
LOGGERS: tuple[str, ...] = ("csv", "tensorboard", "wandb", "mlflow", "none")
#: Monitor reset modes (see the Semantics page of the docs).
RESETS: tuple[str, ...] = ("full", "partial", "none")
#: Potential-based shaping over DFA states (:class:`~torchrl_fl.transforms.PotentialShaping`).
POTENTIAL_CHOICES: tuple[str, ...] = ("none", "distance", "learned")

#: The largest training seed: env ``i`` of worker ``w`` is seeded with ``seed + 1000 * w + i``,
#: which must stay below numpy's bound of 2**32.
MAX_SEED: int = 2**31 - 1

_GAME_ID = re.compile(r"(?:[A-Za-z0-9_.-]+/)?[A-Za-z0-9_.-]+-v\d+")
#: A custom constraint's name and an action's name: letters, digits, ``_`` and ``-``.
_NAME = re.compile(r"[A-Za-z0-9_-]+")
_DEVICE = re.compile(r"cpu|cuda(?::\d+)?|mps")


class ConfigError(TorchrlFLError):
    """A training setting has a bad value; the message names it and what was expected."""


# ------------------------------------------------------------------------ shared checkers

def check_int(name: str, value: Any, *, low: int = 0) -> None:
    """Raise :class:`ConfigError` unless ``value`` is an int (not a bool) >= ``low``.

    Example:
        >>> check_int("num_envs", 0, low=1)
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: num_envs=0 must be an int >= 1.
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{setting(name, value)} must be an int >= {low}.")


def check_float(name: str, value: Any, *, low: float | None = None, high: float | None = None,
                low_open: bool = False, none: bool = False) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a finite number in the range given.

    Args:
        name: The setting, for the message.
        value: Its value (an int or a float, not a bool; ``None`` too if ``none``).
        low: The lowest value allowed (excluded if ``low_open``).
        high: The highest value allowed.
        low_open: ``low`` itself is not allowed.
        none: ``None`` is allowed.
    """
    if none and value is None:
        return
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


def check_bool(name: str, value: Any) -> None:
    """Raise :class:`ConfigError` unless ``value`` is ``True`` or ``False``."""
    if not isinstance(value, bool):
        raise ConfigError(f"{setting(name, value)} must be True or False.")


def check_choice(name: str, value: Any, choices: tuple[str, ...], *, what: str) -> None:
    """Raise :class:`ConfigError` unless ``value`` is one of ``choices``.

    Args:
        name: The setting, for the message.
        value: Its value.
        choices: The allowed values.
        what: What a value is, for the message (``"a loss"``).
    """
    if value not in choices:
        raise ConfigError(f"{setting(name, value)} is not {what}; expected one of {choices}.")


def constraint_spec(entry: str) -> tuple[str, str | None]:
    """A ``constraints`` entry as ``(name, pattern)``: a preset name, or ``NAME=PATTERN``.

    A preset name has no ``=``; ``NAME=PATTERN`` is a custom constraint, the
    prohibited action sequences as a regex over the game's action symbols
    (:mod:`torchrl_fl.automata.regex`), split at the first ``=``.

    Args:
        entry: One entry of :attr:`TrainConfig.constraints`.

    Returns:
        ``(name, None)`` for a preset, ``(name, pattern)`` for a custom constraint.

    Raises:
        ConfigError: If ``entry`` is not a string, or a custom constraint's name is
            not a plain name or its pattern is empty.

    Example:
        >>> constraint_spec("no-1d-dithering")
        ('no-1d-dithering', None)
        >>> constraint_spec("no-dither=.* (left right){2}")
        ('no-dither', '.* (left right){2}')
    """
    if not isinstance(entry, str):
        raise ConfigError(f"Constraint {entry!r} must be a string: a preset name or "
                          "NAME=PATTERN (a regex over the game's action names).")
    if "=" not in entry:
        return entry, None
    name, pattern = (part.strip() for part in entry.split("=", 1))
    if not _NAME.fullmatch(name):
        raise ConfigError(f"Constraint {entry!r}: the name {name!r} before '=' must be a plain "
                          "name (letters, digits, '_', '-'), e.g. 'no-dither=.* (l r){2}'.")
    if not pattern:
        raise ConfigError(f"Constraint {entry!r} has an empty pattern after '=': expected "
                          "NAME=PATTERN, a regex over the game's action names.")
    return name, pattern


def parse_actions(actions: str | Sequence[str]) -> tuple[str, ...]:
    """Action names as a tuple, from ``"left,right"``, ``["left", "right"]`` or ``["left,right"]``.

    Args:
        actions: Names separated by commas, or a sequence of them (each may hold commas).

    Returns:
        The names, in order.

    Raises:
        ConfigError: If a name is empty or not made of letters, digits, ``_`` and ``-``.

    Example:
        >>> parse_actions("noop, left,right")
        ('noop', 'left', 'right')
    """
    given = (actions,) if isinstance(actions, str) else actions
    if not isinstance(given, (list, tuple)) or not all(isinstance(a, str) for a in given):
        raise ConfigError(f"{setting('actions', actions)} must be action names, e.g. "
                          "('left', 'right') or 'left,right'.")
    names = tuple(n.strip() for part in given for n in part.split(","))
    bad = [n for n in names if not _NAME.fullmatch(n)]
    if bad or not names:
        raise ConfigError(f"{setting('actions', actions)} has the action name "
                          f"{bad[0] if bad else ''!r}: expected names of letters, digits, '_' "
                          "and '-', one per action, e.g. 'left,right'.")
    return names


def check_allows_actions(name: str, pattern: str | None, dfa: Any) -> None:
    """Refuse a constraint that no action sequence escapes from its start.

    A pattern that matches the empty word (``.*``) counts every episode as
    violating before it starts, and one whose start state is a dead end
    (``l|r`` over ``l r``) leaves no allowed action: the masks would fall back
    to all actions at every step, so such a constraint is a mistake.

    Args:
        name: The constraint's name, for the message.
        pattern: Its regex, for the message.
        dfa: Its :class:`~torchrl_fl.automata.DFA`.

    Raises:
        ConfigError: If the DFA's start is accepting or a dead end.

    Example:
        >>> from torchrl_fl.automata import compile_regex
        >>> check_allows_actions("all", "l|r", compile_regex("l|r", ["l", "r"]))
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: Constraint 'all' ('l|r') allows no action: \
every action sequence from the start violates it; expected a regex of the sequences to prohibit, \
e.g. '.* (l r){2}'.
    """
    what = f"Constraint {name!r}" + ("" if pattern is None else f" ({pattern!r})")
    if dfa.start in dfa.accepting:
        raise ConfigError(f"{what} matches the empty word: every episode would violate it "
                          "before its first action; expected a regex of the sequences to "
                          "prohibit, e.g. '.* (l r){2}'.")
    if dfa.start in dfa.dead_ends():
        raise ConfigError(f"{what} allows no action: every action sequence from the start "
                          "violates it; expected a regex of the sequences to prohibit, e.g. "
                          "'.* (l r){2}'.")


#: ``log`` -> the package its TorchRL logger imports, and how to install it.
LOGGER_PACKAGES: dict[str, tuple[str, str]] = {
    "tensorboard": ("tensorboard", "pip install 'torchrl_fl[tensorboard]'"),
    "wandb": ("wandb", "pip install wandb"),
    "mlflow": ("mlflow", "pip install mlflow"),
}


def check_logger(log: str) -> None:
    """Refuse a logger whose package is not installed (before a run folder is touched).

    Args:
        log: A value of ``config.output.log`` (:data:`LOGGERS`).

    Raises:
        ConfigError: If the logger's package (:data:`LOGGER_PACKAGES`) cannot be
            imported; the message names it and how to install it.

    Example:
        >>> check_logger("csv")
    """
    if log not in LOGGER_PACKAGES:
        return
    package, install = LOGGER_PACKAGES[log]
    if importlib.util.find_spec(package) is None:
        raise ConfigError(f"{setting('log', log)} needs the {package} package, which is not "
                          f"installed ({install}); use {setting('log', 'csv')} otherwise.")


def _constraint_names() -> tuple[str, ...]:
    """The preset constraint names: the discrete games', state-conditioned and MuJoCo ones."""
    from torchrl_fl.automata import presets

    conditioned = presets.state_conditioned_names()
    continuous = tuple(n for n in presets.continuous_names() if n not in conditioned)
    return tuple(presets.names()) + conditioned + continuous


# ------------------------------------------------------------------------------ sections

@dataclass(frozen=True)
class DQNSettings:
    """The DQN learner's settings (``config.dqn``): loss, replay, exploration, target.

    Its replay settings (``batch_size``, ``buffer_size``, ``init_random_frames``,
    ``train_every``, ``checkpoint_buffer``) are SAC's too: both are off-policy learners
    on a replay buffer.
    """

    loss: str = option("smooth_l1", choices=LOSSES)
    """DQNLoss distance: l1 (mean absolute error, the paper), smooth_l1 (Huber) or l2."""
    double_dqn: bool = False
    """Double DQN targets (not in the paper)."""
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
    checkpoint_buffer: bool = False
    """Save the replay buffer in each checkpoint, so a resumed run learns on from the same
    transitions instead of refilling an empty buffer (the whole storage: at buffer_size 100K,
    85 MB per checkpoint for MinAtar Breakout and 205 MB for Seaquest; tens of GB for the paper's
    Atari 1M)."""

    def __post_init__(self) -> None:
        _check_dqn(self)


@dataclass(frozen=True)
class PPOSettings:
    """The PPO learner's settings (``config.ppo``): epochs, minibatches, the clipped loss."""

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

    def __post_init__(self) -> None:
        _check_ppo(self)


@dataclass(frozen=True)
class SACSettings:
    """The SAC learner's own settings (``config.sac``); its replay settings are ``config.dqn``'s."""

    tau: float = 0.005
    """SAC only: the rate of the target critics' soft (Polyak) update after each gradient step."""
    alpha_init: float = 1.0
    """SAC only: the initial entropy temperature, learned towards the target entropy -D (D the
    action dimensions)."""
    hidden_size: int = 256
    """SAC only: the width of the actor's and critics' two hidden ReLU layers."""

    def __post_init__(self) -> None:
        _check_sac(self)


@dataclass(frozen=True)
class LagrangianSettings:
    """The Lagrange multiplier of the ``lagrangian`` method (``config.lagrangian``)."""

    cost_budget: float = 1.0
    """Lagrangian methods: the violations per episode allowed per constraint, >= 0."""
    lagrange_method: str = option("pid", choices=MULTIPLIER_METHODS)
    """Lagrangian methods: multiplier update, gradient (projected ascent) or pid."""
    lagrange_lr: float = 0.05
    """Lagrangian methods: the ascent step (gradient) or the integral gain (pid)."""
    lagrange_kp: float = 0.1
    """Lagrangian methods, pid: the proportional gain."""
    lagrange_kd: float = 0.0
    """Lagrangian methods, pid: the derivative gain."""

    def __post_init__(self) -> None:
        _check_lagrangian(self)


@dataclass(frozen=True)
class AtariSettings:
    """How an Atari game is played and rewarded (``config.atari``)."""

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

    def __post_init__(self) -> None:
        _check_atari(self)


@dataclass(frozen=True)
class OutputSettings:
    """Where a run's files go and how often they are written (``config.output``)."""

    output_dir: str = "runs"
    """Folder holding the run folders."""
    run_name: str | None = None
    """Run folder name; default '<game>__<method>__<constraints>__s<seed>' (the method prefixed
    with 'ppo-' for algo=ppo; stable, so a rerun resumes it)."""
    checkpoint_every_frames: int = 50_000
    """Agent steps between checkpoints (and one at the end)."""
    log: str = option("csv", choices=LOGGERS)
    """Logger of the training metrics, in the run folder's logs/: csv (TorchRL's CSVLogger),
    tensorboard (TensorboardLogger, the [tensorboard] extra), wandb (WandbLogger, offline, needs
    the wandb package), mlflow (MLFlowLogger, a file store in logs/mlruns, needs the mlflow
    package) or none."""
    log_every_frames: int = 5_000
    """Agent steps between two rows of training metrics."""

    def __post_init__(self) -> None:
        _check_output(self)


def _check_dqn(s: DQNSettings) -> None:
    check_choice("loss", s.loss, LOSSES, what="a loss")
    for name in ("batch_size", "buffer_size", "train_every", "target_update_frames",
                 "eps_frames"):
        check_int(name, getattr(s, name), low=1)
    check_int("init_random_frames", s.init_random_frames, low=0)
    for name in ("eps_start", "eps_end"):
        check_float(name, getattr(s, name), low=0.0, high=1.0)
    for name in ("double_dqn", "checkpoint_buffer"):
        check_bool(name, getattr(s, name))
    if s.batch_size > s.buffer_size:
        raise ConfigError(
            f"batch_size={s.batch_size} must be <= buffer_size={s.buffer_size}: a "
            "minibatch is drawn from the replay buffer, which never holds more."
        )


def _check_ppo(s: PPOSettings) -> None:
    for name in ("ppo_epochs", "num_minibatches"):
        check_int(name, getattr(s, name), low=1)
    for name in ("clip_epsilon", "entropy_coef", "value_coef"):
        check_float(name, getattr(s, name), low=0.0)
    check_float("gae_lambda", s.gae_lambda, low=0.0, high=1.0)
    check_bool("anneal_lr", s.anneal_lr)


def _check_sac(s: SACSettings) -> None:
    check_float("tau", s.tau, low=0.0, high=1.0, low_open=True)
    check_float("alpha_init", s.alpha_init, low=0.0, low_open=True)
    check_int("hidden_size", s.hidden_size, low=1)


def _check_lagrangian(s: LagrangianSettings) -> None:
    check_choice("lagrange_method", s.lagrange_method, MULTIPLIER_METHODS,
                 what="a multiplier update")
    for name in ("cost_budget", "lagrange_lr", "lagrange_kp", "lagrange_kd"):
        check_float(name, getattr(s, name), low=0.0)


def _check_atari(s: AtariSettings) -> None:
    for name in ("frame_stack", "frame_skip"):
        check_int(name, getattr(s, name), low=1)
    check_int("noop_max", s.noop_max, low=0)
    check_float("repeat_action_probability", s.repeat_action_probability, low=0.0, high=1.0)
    check_bool("reward_clip", s.reward_clip)


def _check_output(s: OutputSettings) -> None:
    check_choice("log", s.log, LOGGERS, what="a logger")
    for name in ("checkpoint_every_frames", "log_every_frames"):
        check_int(name, getattr(s, name), low=1)
    if s.run_name is not None and not re.fullmatch(r"[A-Za-z0-9_.=+-]+", s.run_name):
        raise ConfigError(
            f"run_name={s.run_name!r} must be a plain folder name (letters, digits, "
            "'_', '.', '=', '+', '-')."
        )


#: The flat settings in the order :meth:`TrainConfig.to_dict` writes them (as files always had).
_FILE_ORDER: tuple[str, ...] = (
    "algo", "game", "constraints", "actions", "method", "preset", "seed", "total_frames",
    "frames_per_batch", "num_envs", "parallel_envs", "num_workers", "collector", "device",
    "num_threads", "compile", "lr", "gamma", "loss", "double_dqn", "max_grad_norm", "batch_size",
    "buffer_size", "init_random_frames", "train_every", "target_update_frames", "eps_start",
    "eps_end", "eps_frames", "ppo_epochs", "num_minibatches", "clip_epsilon", "gae_lambda",
    "entropy_coef", "value_coef", "anneal_lr", "tau", "alpha_init", "hidden_size", "penalty",
    "reset", "history_k", "embedding_dim", "enforce_train", "lookahead", "potential", "cost_budget",
    "lagrange_method", "lagrange_lr", "lagrange_kp", "lagrange_kd", "frame_stack",
    "frame_skip", "repeat_action_probability", "noop_max", "reward_clip", "output_dir",
    "run_name", "checkpoint_every_frames", "checkpoint_buffer", "log", "log_every_frames",
)


@dataclass(frozen=True, init=False)
class TrainConfig:
    """Every setting of one training run (DQN or PPO: ``algo``).

    Build it with :meth:`from_preset` (a preset plus overrides) or directly:
    ``TrainConfig(**settings)`` takes every setting by its flat name (``seed=1,
    batch_size=64``; a section's settings go to their section) and whole sections
    (``dqn=DQNSettings(...)``). Values are checked on construction, each section by
    itself, then what spans sections; lists given for tuple fields are turned into
    tuples.

    Raises:
        ConfigError: If a setting is unknown or has a bad value (the message names
            the setting, the value and what was expected).

    Example:
        >>> TrainConfig(total_frames=1000).method
        'baseline'
        >>> TrainConfig(batch_size=64).dqn.batch_size
        64
        >>> TrainConfig(method="dfa-twohot")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: method='dfa-twohot' is not a method; ...
    """

    algo: str = option("dqn", choices=ALGOS)
    """Training recipe: dqn (torchrl_fl.experiments.dqn), ppo (torchrl_fl.experiments.ppo) or sac
    (torchrl_fl.experiments.sac, MuJoCo games only)."""
    game: str = "MinAtar/Breakout-v1"
    """Gymnasium env id with its version: a MinAtar game (``MinAtar/Breakout-v1``), an Atari game
    (``ALE/Breakout-v5``; Atari ids outside the ALE/ namespace do not fit the MinAtar network), a
    Gymnasium MuJoCo game with Box actions (``HalfCheetah-v5``; PPO or SAC), or any Gymnasium env
    with Discrete actions and flat observations (``CartPole-v1``; name its actions in actions)."""
    constraints: tuple[str, ...] = option(("no-1d-dithering",), metavar="NAME[=PATTERN]")
    """Distinct constraints, monitored in every method: preset names (see ``torchrl-fl
    constraints list``) or NAME=PATTERN, a regex over the game's action names (``'no-dither=.*
    (left right){2}'``)."""
    actions: tuple[str, ...] | None = option(None, metavar="NAME")
    """The names (symbols) of the game's actions, one per action of its Discrete space, in order,
    comma- or space-separated (``left,right`` for CartPole-v1); None reads the env's own action
    meanings (ALE and MinAtar games declare them)."""
    method: str = option(BASELINE.name, choices=METHODS)
    """One of METHODS: baseline (no shaping, no augmentation), no-augmentation (shaping only),
    action-history, dfa-onehot, dfa-embedding (all three with shaping)."""
    preset: str = "minatar"
    """The preset the other values came from (recorded for reference)."""
    seed: int = 0
    """Training seed (torch, numpy, random and the envs), in [0, 2**31 - 1]."""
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
    compile: bool = False
    """Compile the collection policy and the learner's update with torch.compile (as TorchRL's
    reference recipes do behind their compile option); the first batches wait for the compiler,
    and the CPU needs a C++ compiler."""
    lr: float = 2.5e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this value (None: no clipping)."""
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
    # ------------------------------------------------------------ sections
    dqn: DQNSettings = section(DQNSettings)
    """The DQN learner's settings."""
    ppo: PPOSettings = section(PPOSettings)
    """The PPO learner's settings."""
    sac: SACSettings = section(SACSettings)
    """The SAC learner's settings."""
    lagrangian: LagrangianSettings = section(LagrangianSettings)
    """The Lagrange multiplier's settings."""
    atari: AtariSettings = section(AtariSettings)
    """How Atari games are played."""
    output: OutputSettings = section(OutputSettings)
    """Where the run's files go."""

    def __init__(self, **settings: Any) -> None:
        common = {f.name: f for f in dataclasses.fields(self) if f.name not in SECTIONS}
        flat: dict[str, dict[str, Any]] = {key: {} for key in SECTIONS}
        for name, value in settings.items():
            if name in common or name in SECTIONS:
                continue
            if name not in _SECTION_OF:
                raise ConfigError(f"Unknown TrainConfig setting {name!r}; expected some of "
                                  f"{sorted(_FILE_ORDER)}.")
            flat[_SECTION_OF[name]][name] = value
        for name, f in common.items():
            value = settings[name] if name in settings else f.default
            object.__setattr__(self, name, value)
        for key, cls in SECTIONS.items():
            given = settings.get(key)
            if given is not None and not isinstance(given, cls):
                raise ConfigError(f"{key}={given!r} must be a {cls.__name__}.")
            part = given if given is not None else cls()
            object.__setattr__(self, key, dataclasses.replace(part, **flat[key])
                               if flat[key] else part)
        self._check()

    def _check(self) -> None:
        """Check the common settings, then what spans sections."""
        _check_constraints(self)
        _check_common(self)
        _check_actions(self)
        _check_across_sections(self)

    # ------------------------------------------------------------ derived
    @property
    def shaping(self) -> bool:
        """Whether the training reward gets the penalty (the method's ``shaping``)."""
        return get_method(self.method).shaping

    @property
    def name(self) -> str:
        """The run folder name: ``output.run_name``, or game, method, constraints and seed.

        Example:
            >>> TrainConfig(method="dfa-onehot", seed=2).name
            'MinAtar-Breakout-v1__dfa-onehot__no-1d-dithering__s2'
        """
        if self.output.run_name is not None:
            return self.output.run_name
        game = slug(self.game)
        constraints = "+".join(constraint_spec(c)[0] for c in self.constraints) or "none"
        method = self.method if self.algo == "dqn" else f"{self.algo}-{self.method}"
        return f"{game}__{method}__{constraints}__s{self.seed}"

    def value(self, name: str) -> Any:
        """A setting by its flat name, wherever it lives.

        Example:
            >>> TrainConfig(batch_size=64).value("batch_size"), TrainConfig().value("seed")
            (64, 0)
        """
        if name in _SECTION_OF:
            return getattr(getattr(self, _SECTION_OF[name]), name)
        if name in SECTIONS or name not in _FILE_ORDER:
            raise ConfigError(f"Unknown TrainConfig setting {name!r}; expected one of "
                              f"{sorted(_FILE_ORDER)}.")
        return getattr(self, name)

    # --------------------------------------------------------- conversion
    @staticmethod
    def setting_names() -> tuple[str, ...]:
        """Every setting's flat name, in the order :meth:`to_dict` writes them."""
        return _FILE_ORDER

    def to_dict(self) -> dict[str, Any]:
        """The settings by flat name, as JSON-safe values (tuples become lists).

        Returns:
            ``{setting: value}`` for every setting, in the order files have them.

        Example:
            >>> TrainConfig().to_dict()["constraints"]
            ['no-1d-dithering']
        """
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for key in SECTIONS:
            section_ = values.pop(key)
            values.update({f.name: getattr(section_, f.name)
                           for f in dataclasses.fields(section_)})
        values["constraints"] = list(self.constraints)
        if self.actions is not None:
            values["actions"] = list(self.actions)
        return {name: values[name] for name in _FILE_ORDER}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Rebuild a config from :meth:`to_dict` output.

        Args:
            data: ``{setting: value}`` by flat name; settings left out take their defaults.

        Returns:
            The config.

        Raises:
            ConfigError: If a key is not a setting, or a value is bad.

        Example:
            >>> TrainConfig.from_dict({"method": "dfa-onehot"}).method
            'dfa-onehot'
        """
        unknown = sorted(set(data) - set(_FILE_ORDER))
        if unknown:
            raise ConfigError(
                f"Unknown TrainConfig field(s) {unknown}; expected some of "
                f"{sorted(_FILE_ORDER)}."
            )
        return cls(**dict(data))

    @classmethod
    def from_preset(cls, preset: str, **overrides: Any) -> TrainConfig:
        """A preset's settings with ``overrides`` on top.

        Args:
            preset: A name in :data:`PRESETS` (``"minatar"`` or ``"paper-atari"``).
            **overrides: Setting values (by flat name) replacing the preset's.

        Returns:
            The config (its ``preset`` field set to ``preset``).

        Raises:
            ConfigError: If the preset or an override's name is unknown, or a value is bad.

        Example:
            >>> c = TrainConfig.from_preset("paper-atari", total_frames=1000)
            >>> c.dqn.loss, c.total_frames, c.penalty
            ('l1', 1000, -1000.0)
        """
        if preset not in PRESETS:
            raise ConfigError(f"Unknown preset {preset!r}; expected one of {tuple(PRESETS)}.")
        return cls.from_dict({**PRESETS[preset], "preset": preset, **overrides})

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with some settings changed (by flat name; checked like a new config).

        Example:
            >>> TrainConfig().replace(seed=5, batch_size=64).dqn.batch_size
            64
        """
        unknown = sorted(set(changes) - set(_FILE_ORDER) - set(SECTIONS))
        if unknown:
            raise ConfigError(f"Unknown TrainConfig field(s) {unknown}; expected some of "
                              f"{sorted(_FILE_ORDER)}.")
        kept = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return type(self)(**{**kept, **changes})


#: Section attribute of :class:`TrainConfig` -> its dataclass (the fields declared with
#: :func:`~torchrl_fl.experiments.flags.section`).
SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(TrainConfig)
                             if f.default_factory is not dataclasses.MISSING
                             and dataclasses.is_dataclass(f.default_factory)}
#: Flat setting name -> the section holding it.
_SECTION_OF: dict[str, str] = {f.name: key for key, cls in SECTIONS.items()
                               for f in dataclasses.fields(cls)}


# ------------------------------------------------------------------- common checks

def _check_constraints(c: TrainConfig) -> None:
    if isinstance(c.constraints, str):
        raise ConfigError(
            f"constraints={c.constraints!r} must be a sequence of preset names, "
            f"e.g. ({c.constraints!r},)."
        )
    object.__setattr__(c, "constraints", tuple(c.constraints))
    names = [constraint_spec(entry)[0] for entry in c.constraints]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ConfigError(
            f"constraints={c.constraints!r} names {repeated[0]!r} more than once: expected "
            "distinct names (a repeated constraint would be penalized twice)."
        )
    presets = set(_constraint_names())
    for entry in c.constraints:
        name, pattern = constraint_spec(entry)
        if pattern is not None and name in presets:
            raise ConfigError(f"Constraint {entry!r} is named like the preset {name!r}: give "
                              "the regex another name.")


def _check_actions(c: TrainConfig) -> None:
    """Turn ``actions`` into a tuple of names (``"l,r"`` and ``("l", "r")`` alike) and check it."""
    if c.actions is None:
        return
    names = parse_actions(c.actions)
    if is_box_game(c.game):
        raise ConfigError(f"{setting('actions', names)} names discrete actions, but "
                          f"{c.game!r} has Box actions: leave actions out (its presets partition "
                          "the action box themselves).")
    object.__setattr__(c, "actions", names)


def _check_common(c: TrainConfig) -> None:
    if not isinstance(c.game, str) or not _GAME_ID.fullmatch(c.game):
        raise ConfigError(
            f"{setting('game', c.game)} is not a versioned env id: expected NAME-vN or "
            "NAMESPACE/NAME-vN, e.g. 'MinAtar/Breakout-v1' or 'ALE/Breakout-v5'."
        )
    if not isinstance(c.device, str) or not _DEVICE.fullmatch(c.device):
        raise ConfigError(
            f"{setting('device', c.device)} is not a training device: expected 'cpu', "
            "'cuda', 'cuda:N' or 'mps'."
        )
    check_choice("algo", c.algo, ALGOS, what="a training recipe")
    check_choice("collector", c.collector, COLLECTORS, what="a collector")
    check_choice("method", c.method, METHODS, what="a method")
    check_choice("reset", c.reset, RESETS, what="a reset mode")
    check_choice("potential", c.potential, POTENTIAL_CHOICES, what="a potential")
    if c.algo not in get_method(c.method).algos:
        raise ConfigError(
            f"method={c.method!r} is not trained by algo={c.algo!r}; expected algo in "
            f"{get_method(c.method).algos}."
        )
    for name in ("total_frames", "frames_per_batch", "num_envs", "history_k", "embedding_dim"):
        check_int(name, getattr(c, name), low=1)
    for name in ("seed", "num_workers", "num_threads"):
        check_int(name, getattr(c, name), low=0)
    if c.seed > MAX_SEED:
        raise ConfigError(f"{setting('seed', c.seed)} must be an int in [0, {MAX_SEED}] "
                          "(the range numpy, torch and the envs can all be seeded with).")
    check_float("lr", c.lr, low=0.0, low_open=True)
    check_float("penalty", c.penalty, high=0.0)  # a violation is never rewarded
    check_float("gamma", c.gamma, low=0.0, high=1.0)
    check_float("max_grad_norm", c.max_grad_norm, low=0.0, low_open=True, none=True)
    for name in ("enforce_train", "lookahead", "parallel_envs", "compile"):
        check_bool(name, getattr(c, name))


def _check_across_sections(c: TrainConfig) -> None:
    method = get_method(c.method)
    if not c.constraints and (c.shaping or c.enforce_train or method.mask
                              or method.lagrangian or c.potential != "none"):
        raise ConfigError(
            f"method={c.method!r} (enforce_train={c.enforce_train}) needs at least one "
            "constraint; got constraints=()."
        )
    _check_action_space(c)
    if c.algo == "ppo" and c.frames_per_batch % c.ppo.num_minibatches:
        raise ConfigError(
            f"frames_per_batch={c.frames_per_batch} must be a multiple of "
            f"num_minibatches={c.ppo.num_minibatches} (PPO splits each batch into "
            "num_minibatches equal minibatches)."
        )
    if c.collector == "ray" and c.num_workers < 1:
        raise ConfigError(
            f"collector='ray' needs num_workers >= 1 (the remote collectors), got "
            f"num_workers={c.num_workers}."
        )
    workers = max(c.num_workers, 1)
    if c.frames_per_batch % (c.num_envs * workers):
        raise ConfigError(
            f"frames_per_batch={c.frames_per_batch} must be a multiple of num_envs * "
            f"max(num_workers, 1) = {c.num_envs * workers}."
        )


def _check_action_space(c: TrainConfig) -> None:
    """Refuse a recipe that does not act in the game's action space (DQN on Box actions, ...)."""
    box = is_box_game(c.game)
    if box and c.algo == "dqn":
        raise ConfigError(
            f"algo='dqn' picks among discrete actions, but {setting('game', c.game)} has Box "
            "(continuous) actions: use algo='ppo' (a TanhNormal actor) or algo='sac', e.g. "
            "the presets 'ppo-mujoco' or 'sac-mujoco'.")
    if not box and c.algo == "sac":
        raise ConfigError(
            f"algo='sac' trains Gymnasium MuJoCo games (Box actions), but "
            f"{setting('game', c.game)} is not one: use algo='dqn' or 'ppo' for a discrete game.")
    if box and c.enforce_train:
        raise ConfigError(
            f"enforce_train=True is the DQN recipes' masked training; on {c.game!r} (Box "
            "actions) use method='masked', which projects each action onto the allowed cells.")
    if box and c.parallel_envs:
        raise ConfigError(f"parallel_envs=True: the envs of {c.game!r} step together in one "
                          "SyncVectorEnv (exact partial resets, faster than subprocesses on its "
                          "cheap steps); set parallel_envs=False.")
    if box and c.atari.reward_clip:
        raise ConfigError(f"{setting('reward_clip', True)} clips Atari rewards; {c.game!r} "
                          "trains on its own reward: set reward_clip=False.")


# ------------------------------------------------- what changes what is learned

#: Config fields that do not change what an agent learns: where its files go,
#: how it is logged and checkpointed, what hardware it ran on.
NOT_LEARNED: frozenset[str] = frozenset({
    "checkpoint_every_frames", "checkpoint_buffer", "log", "log_every_frames", "device",
    "num_workers", "collector", "parallel_envs", "num_threads", "compile", "output_dir",
})

#: Config fields that may change when a run is resumed: :data:`NOT_LEARNED` and the
#: budget (``total_frames``: a run may be trained on for longer).
RESUMABLE_FIELDS: frozenset[str] = NOT_LEARNED | {"total_frames"}


def config_differences(saved: Mapping[str, Any], config: TrainConfig, *,
                       ignore: frozenset[str] = NOT_LEARNED) -> list[tuple[str, Any, Any]]:
    """The fields outside ``ignore`` in which a saved config differs from ``config``.

    A field the saved config lacks (added to :class:`TrainConfig` later) counts
    as its default.

    Args:
        saved: A config as :meth:`TrainConfig.to_dict` wrote it (a checkpoint's, an
            agent file's).
        config: The config to compare it with.
        ignore: Fields whose values may differ.

    Returns:
        ``(field, saved value, value in config)`` per differing field, in field order.

    Example:
        >>> saved = TrainConfig(lr=1e-3, log_every_frames=10).to_dict()
        >>> config_differences(saved, TrainConfig(lr=1e-4))
        [('lr', 0.001, 0.0001)]
        >>> config_differences(saved, TrainConfig(lr=1e-3), ignore=frozenset())
        [('log_every_frames', 10, 5000)]
    """
    defaults = TrainConfig().to_dict()
    return [(k, saved.get(k, defaults[k]), v) for k, v in config.to_dict().items()
            if k not in ignore and saved.get(k, defaults[k]) != v]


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
    "ppo-mujoco": {
        "algo": "ppo",
        "game": "HalfCheetah-v5",
        "constraints": ("halfcheetah-dithering",),
        "total_frames": 1_000_000,
        "lr": 3e-4,
        "anneal_lr": True,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "num_envs": 8,
        "frames_per_batch": 2048,
        "ppo_epochs": 10,
        "num_minibatches": 32,
        "clip_epsilon": 0.2,
        "entropy_coef": 0.0,
        "value_coef": 0.5,
        "max_grad_norm": 0.5,
        "reward_clip": False,
        "penalty": -10.0,
        "checkpoint_every_frames": 102_400,
        "log_every_frames": 20_480,
    },
    "sac-mujoco": {
        "algo": "sac",
        "game": "HalfCheetah-v5",
        "constraints": ("halfcheetah-dithering",),
        "total_frames": 1_000_000,
        "lr": 3e-4,
        "gamma": 0.99,
        "batch_size": 256,
        "buffer_size": 1_000_000,
        "init_random_frames": 10_000,
        "train_every": 1,
        "num_envs": 1,
        "frames_per_batch": 16,
        "tau": 0.005,
        "alpha_init": 1.0,
        "hidden_size": 256,
        "max_grad_norm": None,
        "reward_clip": False,
        "penalty": -10.0,
        "checkpoint_every_frames": 100_000,
        "log_every_frames": 10_000,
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
