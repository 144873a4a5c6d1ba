"""Environment stacks for training and evaluation, and the constraints of a run.

:func:`make_env` builds one TorchRL env for a game, with a
:class:`~torchrl_fl.transforms.ConstraintMonitor` per constraint;
:func:`make_constraints` builds a run's constraints from its preset names and
``NAME=PATTERN`` regexes. (The networks are built by :mod:`torchrl_fl.experiments.agents`.)

**Any discrete Gymnasium env.** Besides MinAtar and ALE games, any registered
env with a ``Discrete`` action space and flat vector observations
(``CartPole-v1``, ``Acrobot-v1``, ``LunarLander-v3``) gets the same stack: a
``GymEnv`` (one env), TorchRL's ``GymWrapper`` around gymnasium's
``SyncVectorEnv`` with autoreset disabled (several), or ``ParallelEnv``;
float64 observations become float32 (``DoubleToFloat``). Its alphabet comes
from the action names of the run (``actions``) when the env declares no
meanings (:func:`~torchrl_fl.experiments.game_ids.game_alphabet`).

**The stack.** Per env sits only what must see the gymnasium env: the
``GymEnv`` (categorical actions, so replay buffers store action indices) and,
for Atari, random no-op starts and ``EndOfLifeTransform``. Several envs
(``num_envs > 1``) are batched by ``ParallelEnv`` (``parallel=True``), else by
``SerialEnv`` for Atari and, for MinAtar, by one
:class:`~torchrl_fl.games.minatar_env.MinAtarEnv`, which steps the MinAtar
games itself and converts the batch to torch once per step (TorchRL resets
each game that ended through ``"_reset"``, so a monitor's ``full``-mode done
works). It gives the same data as TorchRL's ``GymWrapper`` around gymnasium's
``SyncVectorEnv`` with autoreset disabled (the stack used for another id with
MinAtar-shaped observations), without the gymnasium and wrapper layers.
Everything else is applied once to the
whole batch, which keeps the per-step cost of the transforms independent of
the number of envs:

1. Atari frames: the ALE's grayscale screen, resized to 84x84 by bilinear
   interpolation (no torchvision), kept ``uint8``, 4 frames stacked with
   ``CatFrames``. MinAtar observations stay ``bool [10, 10, C]``; the
   networks convert both themselves (:mod:`torchrl_fl.modules.networks`).
   When a state-conditioned constraint's labeler reads the RAM (ALE
   Breakout's), the per-env gymnasium env also returns the ALE's RAM as
   ``"ram"`` (``uint8 [128]``), read after each frame-skipped step, so the
   labels are those of the state the last stacked frame shows.
2. ``RewardSum`` into ``"episode_reward"``: the **raw** game reward, before
   clipping and shaping, so logs report the game score.
3. ``SignTransform`` on the reward when ``reward_clip`` (Atari training).
4. The ``Labeler`` that the constraints' state-conditioned presets name
   (:func:`torchrl_fl.games.labelings.labeling_for` the game: exactly one
   labeler per game, reading the entry it names), if any constraint reads labels.
5. A ``ConstraintMonitor`` for one constraint, a ``ConstraintSet`` (one pass
   over all of them) for several: DFA states, violations, the per-episode
   violation count, the ``"action_mask"`` (ANDed over the constraints, with
   the joint rule where the AND is empty); the penalty is added to the (clipped) reward
   only when ``shaping=True``, so a violation costs the full penalty, as in
   the paper.
6. ``ActionHistory(k)`` for the ``action-history`` method.
7. ``StepCounter`` (episode lengths).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence

import gymnasium
import numpy as np
import torch
import torch.nn.functional as F
from torchrl.data import Bounded, Composite
from torchrl.envs import (
    CatFrames,
    Compose,
    DoubleToFloat,
    EndOfLifeTransform,
    EnvBase,
    EnvCreator,
    GymEnv,
    GymWrapper,
    NoopResetEnv,
    ObservationTransform,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    SignTransform,
    StepCounter,
    Transform,
    TransformedEnv,
)

from torchrl_fl.automata import ActionAlphabet, Propositions, presets
from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments.config import (
    METHODS,
    ConfigError,
    TrainConfig,
    check_allows_actions,
    check_choice,
    check_int,
    constraint_spec,
)
from torchrl_fl.experiments.flags import setting
from torchrl_fl.experiments.game_ids import discrete_action_count, game_alphabet
from torchrl_fl.experiments.methods import BASELINE, get_method
from torchrl_fl.experiments.mujoco import (
    box_base_env,
    check_box_constraints,
    check_box_game,
    is_box_game,
    make_box_constraints,
)
from torchrl_fl.games import labelings
from torchrl_fl.games.envs import alphabet_for, register_envs_for
from torchrl_fl.games.minatar_env import MinAtarEnv
from torchrl_fl.transforms import (
    ActionHistory,
    ConstraintMonitor,
    ConstraintSet,
    PotentialShaping,
    make_labeler,
)

__all__ = ["PROJECTED_KEY", "check_device", "check_game", "check_observation",
           "is_atari", "is_game", "make_constraints", "make_env"]

#: Where the env of ``make_env(project=True)`` (its :class:`~torchrl_fl.ActionProjection`,
#: default keys) flags, in ``next``, the steps whose Box action it moved.
PROJECTED_KEY = ("next", "constraints", "projected")

logger = logging.getLogger(__name__)

def is_game(game: str) -> bool:
    """Whether ``game`` is a MinAtar or ALE id (a game whose env declares its action meanings).

    Example:
        >>> is_game("MinAtar/Breakout-v1"), is_game("CartPole-v1")
        (True, False)
    """
    return game.startswith(("ALE/", "MinAtar/"))


def is_atari(game: str) -> bool:
    """Whether ``game`` is an ALE id (``ALE/...``) rather than a MinAtar one.

    Args:
        game: A gymnasium env id.

    Returns:
        ``True`` for ``ALE/...`` ids.

    Example:
        >>> is_atari("ALE/Breakout-v5"), is_atari("MinAtar/Breakout-v1")
        (True, False)
    """
    return game.startswith("ALE/")


def check_device(device: str) -> torch.device:
    """The torch device ``device`` names, if agents can be trained or evaluated on it here.

    Args:
        device: A device string (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``).

    Returns:
        The device.

    Raises:
        ConfigError: If the string is not a device, names a kind agents do not run on
            (``"meta"``), or the device is not present on this machine.

    Example:
        >>> check_device("cpu")
        device(type='cpu')
        >>> check_device("meta")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: device='meta' cannot run agents: expected ...
    """
    expected = "expected 'cpu', 'cuda', 'cuda:N' or 'mps'"
    given, cpu = setting("device", device), setting("device", "cpu")
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"{given} is not a torch device: {expected}.") from None
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(f"{given} is not available: this machine's torch "
                              f"{torch.__version__} sees no CUDA GPU; use {cpu}.")
        if parsed.index is not None and parsed.index >= count:
            raise ConfigError(f"{given} is not available: expected cuda:0 to "
                              f"cuda:{count - 1} ({count} GPU(s) here).")
    elif parsed.type == "mps":
        if not torch.backends.mps.is_available():
            raise ConfigError(f"{given} is not available on this machine; use {cpu}.")
    elif parsed.type != "cpu":
        raise ConfigError(f"{given} cannot run agents: {expected}.")
    return parsed


@functools.cache
def _observation_shape(game: str) -> tuple[int, ...]:
    env = gymnasium.make(game)
    try:
        return tuple(env.observation_space.shape or ())
    finally:
        env.close()


def check_observation(game: str, shape: Sequence[int]) -> None:
    """Refuse a non-ALE game whose observations neither the MinAtar network nor an MLP reads.

    A flat vector ``[D]`` (``CartPole-v1``'s) gets an MLP; any other shape outside
    the ``ALE/`` namespace gets the MinAtar network, which expects ``[10, 10, C]``.
    """
    shape = tuple(int(n) for n in shape)
    if is_atari(game) or len(shape) == 1 and not game.startswith("MinAtar/"):
        return
    if len(shape) != 3 or shape[:2] != (10, 10):
        raise ConfigError(
            f"{setting('game', game)} has observations of shape {shape}, but a game outside "
            "the ALE/ namespace gets the MinAtar network, which expects [10, 10, C] (or an "
            "MLP, which expects a flat vector [D]); for an Atari game use its ALE/ id (e.g. "
            "'ALE/Breakout-v5')."
        )


def check_game(game: str) -> None:
    """Check that ``game`` is known and that the network for it can read its observations.

    ``ALE/...`` ids get the Nature DQN network on 84x84 frames; Gymnasium MuJoCo ids
    (Box actions, :mod:`~torchrl_fl.experiments.mujoco`) get MLPs; every other id
    gets the MinAtar network, which needs ``[10, 10, C]`` observations (an
    Atari id outside the ``ALE/`` namespace, such as ``Breakout-v4``, does not fit).

    Args:
        game: A gymnasium env id.

    Raises:
        ConfigError: If the observations do not fit the network.
        ValueError: If the game is unknown, or its emulator is not installed
            (:class:`~torchrl_fl.games.envs.EmulatorMissingError`, naming the extra).

    Example:
        >>> check_game("MinAtar/Breakout-v1")
        >>> check_game("Breakout-v4")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: game='Breakout-v4' has observations of shape (210, 160, 3), ...
    """  # noqa: E501
    if is_box_game(game):  # a Gymnasium MuJoCo id: the continuous recipes' MLPs read it
        check_box_game(game)
        return
    if not is_game(game):  # any other Gymnasium id: Discrete actions (the alphabet: actions=)
        if discrete_action_count(game) is None:
            game_alphabet(game)  # a GameError naming its action space
        check_observation(game, _observation_shape(game))
        return
    _alphabet(game)  # a ValueError naming an unknown game
    register_envs_for(game)  # its emulator, or an error naming the extra to install
    if not is_atari(game):
        check_observation(game, _observation_shape(game))


def _alphabet(game: str) -> ActionAlphabet:
    return alphabet_for(game)  # cached per id


def make_constraints(
    config: TrainConfig | str,
    names: Sequence[str] | None = None,
    *,
    penalty: float = 0.0,
    reset: str = "partial",
    actions: Sequence[str] | None = None,
) -> list[Constraint]:
    """The constraints of a run (presets and ``NAME=PATTERN`` regexes) over the game's alphabet.

    Args:
        config: A :class:`~torchrl_fl.experiments.config.TrainConfig` (its
            ``game``, ``constraints``, ``actions``, ``penalty`` and ``reset`` are
            used; the other arguments must be left out), or a game id.
        names: Preset names or ``NAME=PATTERN`` entries, when ``config`` is a game id.
        penalty: Shaping reward per violation, when ``config`` is a game id.
        reset: Reset mode, when ``config`` is a game id.
        actions: The game's action names, when ``config`` is a game id whose env
            declares no action meanings (``("left", "right")`` for ``CartPole-v1``).

    Returns:
        One :class:`~torchrl_fl.constraint.Constraint` per entry, in order.

    Raises:
        ValueError: If the game or a preset name is unknown, a name is given
            twice, a preset does not apply to the game (its actions do not
            fit, or a state-conditioned preset reads another game's labels:
            :func:`torchrl_fl.automata.presets.check_applies`), a regex does
            not parse (the message gives the position) or names an action the
            alphabet lacks (the message lists the alphabet), a regex allows no
            action (:func:`~torchrl_fl.experiments.config.check_allows_actions`), or
            ``actions`` does not fit the env
            (:func:`~torchrl_fl.experiments.game_ids.game_alphabet`).

    Example:
        >>> [c.name for c in make_constraints("MinAtar/Breakout-v1", ["no-1d-dithering"])]
        ['no-1d-dithering']
        >>> make_constraints(TrainConfig(penalty=-5.0))[0].penalty
        -5.0
        >>> c, = make_constraints("CartPole-v1", ["no-dither=.* (left right){2}"],
        ...                       actions=("left", "right"))
        >>> c.name, c.num_states
        ('no-dither', 5)
    """
    if isinstance(config, TrainConfig):
        if names is not None or actions is not None:
            raise ConfigError("make_constraints(config) takes no names or actions; they come "
                              "from config.")
        game, names, penalty, reset = config.game, config.constraints, config.penalty, config.reset
        actions = config.actions
    else:
        game = config
        if names is None:
            raise ConfigError(f"make_constraints({game!r}) needs the preset names.")
    names = tuple(names)
    specs = [constraint_spec(entry) for entry in names]
    given = [name for name, _ in specs]
    repeated = sorted({n for n in given if given.count(n) > 1})
    if repeated:
        raise ConfigError(f"Constraint {repeated[0]!r} is named more than once in {list(names)}: "
                          "expected distinct names.")
    if is_box_game(game):  # presets over a partition of the action box
        custom = [entry for entry, (_, pattern) in zip(names, specs, strict=True) if pattern]
        if custom:
            raise ConfigError(f"Constraint {custom[0]!r} is a regex over action names, but "
                              f"{game!r} has Box actions: use its presets (over a partition of "
                              "the action box).")
        return make_box_constraints(game, names, penalty=penalty, reset=reset)
    for name, pattern in specs:  # unknown presets before any env is made
        if pattern is None:
            presets.check_applies(name, None)
    alphabet = _alphabet(game) if actions is None and is_game(game) else game_alphabet(
        game, actions)
    return [_constraint(game, name, pattern, alphabet, penalty, reset) for name, pattern in specs]


def _constraint(game: str, name: str, pattern: str | None, alphabet: ActionAlphabet,
                penalty: float, reset: str) -> Constraint:
    """A preset (``pattern=None``), checked to apply to the game, or a custom regex, checked."""
    if pattern is None:
        presets.check_applies(name, game, alphabet, option="game")
        return Constraint.from_preset(name, alphabet=alphabet, penalty=penalty, reset=reset)
    c = Constraint.from_regex(name, pattern, alphabet, penalty=penalty, reset=reset)
    check_allows_actions(name, pattern, c.dfa)
    return c


def _labeling(game: str, constraints: Sequence[Constraint]):
    """The labeling of ``game`` if the constraints read labels; refuse labels it does not write."""
    labeled = [c for c in constraints if c.is_state_conditioned]
    if not labeled:
        return None
    labeling = labelings.labeling_for(game)
    if labeling is None:
        games = {n: labelings.labeling_of(n).envs[-1]
                 for n in labelings.state_conditioned_names()}
        raise ConfigError(
            f"Constraint {labeled[0].name!r} reads the labels {list(labeled[0].used_propositions)}"
            f", but {game!r} has no labeler; the state-conditioned presets and their games: "
            f"{games}."
        )
    written = Propositions(labeling.propositions, exclusive=labeling.exclusive,
                           one_of=getattr(labeling, "one_of", ()))
    for c in labeled:
        if c.propositions != written:
            raise ConfigError(
                f"Constraint {c.name!r} reads labels declared as {c.propositions!r}, but the "
                f"labeler of {game!r} ({labeling.labeler_call}) writes {written!r}; expected a "
                f"constraint over them, e.g. make_constraints({game!r}, "
                f"{list(labelings.state_conditioned_for(game))})."
            )
    return labeling


class _WithRAM(gymnasium.ObservationWrapper):
    """Observations ``{"observation": frame, "ram": uint8 [128]}``: the ALE's RAM beside the frame.

    The RAM is read from the ALE interface when the frame is returned (after
    the frame skip), so both describe the same emulator state.
    """

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.observation_space = gymnasium.spaces.Dict({
            "observation": env.observation_space,
            "ram": gymnasium.spaces.Box(0, 255, (128,), np.uint8),
        })

    def observation(self, observation: np.ndarray) -> dict[str, np.ndarray]:  # noqa: D102
        return {"observation": observation, "ram": self.env.unwrapped.ale.getRAM()}


def _without_penalty(c: Constraint) -> Constraint:
    return Constraint(c.name, c.dfa, c.alphabet, penalty=0.0, reset=c.reset)


class _Downsample(ObservationTransform):
    """Resize ``uint8`` grayscale frames ``[*B, H, W]`` to ``uint8 [*B, 1, size, size]``.

    Bilinear interpolation with antialiasing (as ``cv2.INTER_AREA`` does for
    the usual Atari pipelines), without torchvision.
    """

    def __init__(self, size: int = 84, in_keys: Sequence[str] = ("observation",)) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.size = size

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[:-2]
        flat = obs.reshape(-1, 1, *obs.shape[-2:]).float()
        out = F.interpolate(flat, size=(self.size, self.size), mode="bilinear",
                            antialias=True, align_corners=False)
        return out.round_().clamp_(0, 255).to(torch.uint8).reshape(*batch, 1, self.size, self.size)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            spec = observation_spec[key]
            shape = (*spec.shape[:-2], 1, self.size, self.size)
            observation_spec[key] = Bounded(0, 255, shape=shape, dtype=torch.uint8,
                                            device=spec.device)
        return observation_spec


def _base_env(
    game: str,
    *,
    num_envs: int = 1,
    frame_skip: int,
    repeat_action_probability: float,
    noop_max: int,
    end_of_life: bool,
    device: str,
    ram: bool = False,
) -> EnvBase:
    """The per-env part of the stack (what must see the gymnasium env itself)."""
    register_envs_for(game)  # also in ParallelEnv workers; an error names a missing emulator
    if not is_atari(game):
        if num_envs == 1:
            return GymEnv(game, categorical_action_encoding=True, device=device)
        if MinAtarEnv.supports(game):
            return MinAtarEnv(game, num_envs, device=device)
        vector = gymnasium.vector.SyncVectorEnv(
            [functools.partial(gymnasium.make, game)] * num_envs,
            autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
        return GymWrapper(vector, categorical_action_encoding=True, device=device)
    # The ALE skips the frames itself (GymEnv would overwrite frameskip= with its own
    # frame_skip); the RAM, when the labeler reads it, is that of the state the frame shows.
    ale = gymnasium.make(game, obs_type="grayscale", frameskip=frame_skip,
                         repeat_action_probability=repeat_action_probability)
    env = GymWrapper(_WithRAM(ale) if ram else ale, categorical_action_encoding=True,
                     device=device)
    transforms = []
    if noop_max > 0:
        transforms.append(NoopResetEnv(noops=noop_max, random=True))
    if end_of_life:
        transforms.append(EndOfLifeTransform())
    return TransformedEnv(env, Compose(*transforms)) if transforms else env


def make_env(
    game: str,
    constraints: Sequence[Constraint],
    *,
    method: str = BASELINE.name,
    seed: int | None = None,
    num_envs: int = 1,
    parallel: bool = False,
    shaping: bool = True,
    history_k: int = 10,
    reward_clip: bool = False,
    end_of_life: bool = False,
    frame_stack: int = 4,
    frame_skip: int = 4,
    repeat_action_probability: float = 0.25,
    noop_max: int = 30,
    lookahead: bool = True,
    potential: str = "none",
    potential_scale: float = -1.0,
    gamma: float = 0.99,
    project: bool = False,
    device: str = "cpu",
) -> TransformedEnv:
    """The training or evaluation env of a game, constraints monitored (see the module doc).

    Args:
        game: A MinAtar, ALE, MuJoCo (Box actions) or other Gymnasium id (see the module doc).
        constraints: The constraints to monitor (any penalty they carry is
            applied only with ``shaping=True``).
        method: One of :data:`~torchrl_fl.experiments.config.METHODS`; only
            ``"action-history"`` changes the env (it adds ``ActionHistory``).
        seed: Seed of the env(s) (env ``i`` of a batch gets ``seed + i``); ``None``
            leaves them unseeded.
        num_envs: Envs stepped together; ``> 1`` batches them.
        parallel: Batch with ``ParallelEnv`` (subprocesses) rather than ``SerialEnv``.
        shaping: Add each constraint's penalty to the reward (evaluation: ``False``, raw).
        history_k: Length of the action history (``"action-history"`` only).
        reward_clip: Clip the game reward to its sign before the penalty is added.
        end_of_life: Atari only: write ``"end-of-life"`` (a lost life), for
            DQN targets.
        frame_stack: Atari only: frames per observation.
        frame_skip: Atari only: emulator frames per step.
        repeat_action_probability: Atari only: sticky actions.
        noop_max: Atari only: random no-op steps after reset (0 disables).
        lookahead: The monitors' ``"action_mask"`` avoids dead ends too.
        potential: ``"distance"`` or ``"learned"`` adds
            :class:`~torchrl_fl.transforms.PotentialShaping` after the monitors
            (``"none"``: no dense shaping).
        potential_scale: The potential's scale (negative; the recipes pass the penalty).
        gamma: The learner's discount, for the potential's ``gamma * Phi(q')``.
        project: MuJoCo games only: an :class:`~torchrl_fl.ActionProjection` outermost
            executes the nearest allowed action (the root keeps the policy's own).
        device: Device of the env's tensors.

    Returns:
        The env; its batch size is ``[num_envs]`` when ``num_envs > 1``, else ``[]``.

    Raises:
        ValueError: If the game, method or a size is unknown or bad, a
            constraint does not fit the game's actions, or a state-conditioned
            constraint reads labels the game's labeler does not write.

    Example:
        >>> cs = make_constraints("MinAtar/Breakout-v1", ["no-1d-dithering"], penalty=-10.0)
        >>> env = make_env("MinAtar/Breakout-v1", cs, seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "constraints", "no-1d-dithering", "violation"].shape
        torch.Size([3, 1])
    """
    if is_box_game(game):
        return _box_env(game, constraints, method=method, seed=seed, num_envs=num_envs,
                        shaping=shaping, lookahead=lookahead, potential=potential, gamma=gamma,
                        potential_scale=potential_scale, project=project, device=device)
    alphabet = _check_stack(game, constraints, method, project, num_envs=num_envs,
                            history_k=history_k,
                            frame_stack=frame_stack, frame_skip=frame_skip)
    labeling = _labeling(game, constraints)
    create = functools.partial(
        _base_env, game, frame_skip=frame_skip,
        repeat_action_probability=repeat_action_probability, noop_max=noop_max,
        end_of_life=end_of_life and is_atari(game), device=device,
        ram=labeling is not None and labeling.reads == "ram")
    transforms = [*_observation_transforms(game, frame_stack),
                  RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if reward_clip:
        transforms.append(SignTransform(in_keys=["reward"]))
    if labeling is not None:  # labels before the monitors
        transforms.append(make_labeler(labeling))
    transforms += _monitors(constraints, shaping=shaping, lookahead=lookahead)
    if get_method(method).augmentation == "history":
        transforms.append(ActionHistory(history_k, alphabet.num_actions))
    if potential != "none":
        transforms.append(PotentialShaping(constraints, potential, gamma=gamma,
                                           scale=potential_scale))
    transforms.append(StepCounter())
    env = _stacked(_batched(create, game, num_envs, parallel), transforms)
    if seed is not None:
        env.set_seed(seed)
    return env


def _box_env(game: str, constraints: Sequence[Constraint], *, method: str, seed: int | None,
             num_envs: int, shaping: bool, lookahead: bool, potential: str,
             potential_scale: float, gamma: float, project: bool,
             device: str) -> TransformedEnv:
    """A MuJoCo game's stack (:mod:`~torchrl_fl.experiments.mujoco`).

    Float observations, the raw reward summed, the labeler and the monitors, the
    potential, ``StepCounter``, and the projection outermost.
    """
    check_choice("method", method, METHODS, what="a method")
    check_int("num_envs", num_envs, low=1)
    check_box_constraints(game, constraints)
    if get_method(method).augmentation == "history":
        raise ConfigError(f"{setting('method', method)} feeds the last actions to the network, "
                          f"but {game!r} has Box actions: use 'dfa-onehot' or 'dfa-embedding' "
                          "(the DFA states) on a MuJoCo game.")
    if project and not constraints:
        raise ConfigError(f"{setting('project', True)} needs at least one constraint to "
                          "project onto; got none.")
    labeling = _labeling(game, constraints)
    transforms: list[Transform] = [DoubleToFloat(),
                                   RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if labeling is not None:
        transforms.append(make_labeler(labeling))
    transforms += _monitors(constraints, shaping=shaping, lookahead=lookahead)
    if potential != "none":
        transforms.append(PotentialShaping(constraints, potential, gamma=gamma,
                                           scale=potential_scale))
    transforms.append(StepCounter())
    if project:
        from torchrl_fl.transforms import ActionProjection

        transforms.append(ActionProjection(list(constraints), mask_key="action_mask"))
    env = TransformedEnv(box_base_env(game, num_envs=num_envs, device=device),
                         Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def _check_stack(game: str, constraints: Sequence[Constraint], method: str, project: bool,
                 **sizes: int) -> ActionAlphabet:
    """The game's alphabet, once the method, the sizes and the constraints' actions are checked."""
    check_choice("method", method, METHODS, what="a method")
    if project:
        raise ConfigError(f"{setting('project', True)} projects Box actions, but {game!r} has "
                          "discrete actions: enforce them with the ConstraintEnforcer.")
    for name, value in sizes.items():
        check_int(name, value, low=1)
    if is_game(game):
        alphabet = _alphabet(game)
    else:  # any other discrete env: the run's action names, which its constraints carry
        count = discrete_action_count(game)
        if count is None:
            game_alphabet(game)  # a GameError naming its action space
        alphabet = (constraints[0].alphabet if constraints
                    else ActionAlphabet([f"a{i}" for i in range(count)]))
        if alphabet.num_actions != count:
            raise ConfigError(f"Constraint {constraints[0].name!r} is over "
                              f"{alphabet.num_actions} actions {alphabet.action_symbols}, but "
                              f"{game!r} has {count}; build it with make_constraints.")
    for c in constraints:
        if c.alphabet != alphabet:
            raise ConfigError(
                f"Constraint {c.name!r} is over the actions {c.alphabet.action_symbols} but "
                f"{game!r} has {alphabet.action_symbols}; build it with make_constraints."
            )
    return alphabet


def _batched(create: Callable[..., EnvBase], game: str, num_envs: int,
             parallel: bool) -> EnvBase:
    """``num_envs`` per-env stacks, batched as the module doc says (one env: unbatched)."""
    if num_envs == 1:
        return create()
    if parallel:
        return ParallelEnv(num_envs, EnvCreator(create), mp_start_method="fork")
    if is_atari(game):
        return SerialEnv(num_envs, create)
    return create(num_envs=num_envs)


def _observation_transforms(game: str, frame_stack: int) -> list[Transform]:
    """Atari: 84x84 frames (``frame_stack`` of them); other envs: float64 becomes float32.

    MinAtar observations stay as they are.
    """
    if not is_game(game):
        return [DoubleToFloat()]
    if not is_atari(game):
        return []
    return [_Downsample(84), CatFrames(N=frame_stack, dim=-3, in_keys=["observation"])]


def _monitors(constraints: Sequence[Constraint], *, shaping: bool,
              lookahead: bool) -> list[Transform]:
    """The monitors of the constraints, sharing ``"action_mask"``.

    One constraint gets one :class:`~torchrl_fl.transforms.ConstraintMonitor`;
    several get one :class:`~torchrl_fl.transforms.ConstraintSet`, which steps
    them in one pass and combines their masks by the joint rule.
    """
    constraints = [c if shaping else _without_penalty(c) for c in constraints]
    if not constraints:
        return []
    if len(constraints) == 1:
        return [ConstraintMonitor(constraints[0], lookahead=lookahead)]
    return [ConstraintSet(constraints, lookahead=lookahead)]


def _stacked(base: EnvBase, transforms: Sequence[Transform]) -> TransformedEnv:
    """``base`` with ``transforms`` after its own (Atari's per-env stack is extended)."""
    if not isinstance(base, TransformedEnv):
        return TransformedEnv(base, Compose(*transforms))
    for t in transforms:
        base.append_transform(t)
    return base
