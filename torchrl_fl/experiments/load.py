"""A trained agent that acts on plain Gymnasium observations: :func:`load_agent`.

Three lines, as Stable-Baselines3's ``load``/``predict``::

    agent = load_agent("runs/MinAtar-Breakout-v1__masked__no-1d-dithering__s0")
    observation, info = agent.make_env().reset(seed=0)
    action = agent.act(observation)

:func:`load_agent` reads a run folder (its ``final.pt``, or the ``checkpoint.pt`` of
a run that has not finished), rebuilds the trained greedy policy and the run's
constraints, and returns a :class:`TrainedAgent`. The agent takes one raw
observation at a time (a NumPy array, as the env of :meth:`TrainedAgent.make_env`
returns it) and gives back one action: an ``int`` for discrete actions, a NumPy
array for Box actions.

**The same stack as evaluation.** Inside, the agent runs the evaluation env of
:mod:`~torchrl_fl.experiments.evaluation` (built by
:func:`~torchrl_fl.experiments.envs.make_env` with ``shaping=False``, every
constraint monitored in ``partial`` reset mode) around an env that is *fed* the
observations given to :meth:`TrainedAgent.act` instead of stepping a game. So the
observation goes through the run's own preprocessing (Atari's 84x84 frames and
their stack, the labeler of a state-conditioned constraint), and the agent's
monitors step their DFAs with the actions it returns, exactly as the evaluation
env's do; the enforcer's mask is always that of the actions taken so far.

**Enforced by default.** With ``enforce=True`` a discrete agent is the
:class:`~torchrl_fl.ConstraintEnforcer` around the greedy actor (the masked argmax:
no action it returns completes a prohibited sequence unless none can be avoided),
and a Box agent's action is projected onto the allowed cells
(:class:`~torchrl_fl.ActionProjection`), as evaluation with the enforcer does;
``enforce=False`` returns the trained greedy action unchanged.

**Episodes.** The first call after :func:`load_agent` or :meth:`TrainedAgent.reset`
starts an episode; pass ``episode_start=True`` with the first observation of every
later episode (the observation ``env.reset()`` returned), or call
:meth:`TrainedAgent.reset` before it. Stateful preprocessing (frame stacks) and
the DFA states restart there. The agent assumes that the action it returned is
the one the env executed.

Only unbatched observations are supported (one env, one observation per call).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import (
    Compose,
    EndOfLifeTransform,
    EnvBase,
    ExplorationType,
    NoopResetEnv,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.envs.utils import step_mdp

from torchrl_fl.constraint import Constraint
from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.experiments import recipes
from torchrl_fl.experiments.checkpoint import CheckpointError
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import check_device, is_atari, make_constraints, make_env
from torchrl_fl.experiments.evaluation import evaluation_env_kwargs
from torchrl_fl.experiments.mujoco import is_box_game
from torchrl_fl.modules import ConstraintEnforcer

__all__ = ["AgentError", "TrainedAgent", "load_agent"]


class AgentError(TorchrlFLError):
    """An observation or a setting a :class:`TrainedAgent` cannot use (the message says why)."""


#: Transforms of the evaluation stack that drive the game itself (they step or read the
#: emulator); the fed env has no game, so the agent's stack leaves them out.
_GAME_DRIVERS = (NoopResetEnv, EndOfLifeTransform)


class _FedEnv(EnvBase):
    """An env with another env's specs whose observations are set from outside.

    ``feed(td)`` sets the observation entries the next ``reset`` or ``step``
    returns; the reward is 0 and no episode ends (the real env, stepped by the
    agent's user, decides that).
    """

    def __init__(self, base: EnvBase) -> None:
        super().__init__(device=base.device, batch_size=base.batch_size)
        self.observation_spec = base.observation_spec.clone()
        self.action_spec = base.full_action_spec.clone()
        self.reward_spec = base.full_reward_spec.clone()
        self.done_spec = base.full_done_spec.clone()
        self._fed: TensorDictBase | None = None

    def feed(self, observation: TensorDictBase) -> None:
        self._fed = observation

    def _output(self) -> TensorDictBase:
        if self._fed is None:  # never: act() feeds before every reset and step
            raise AgentError("The agent's env was stepped before an observation was fed.")
        out = self._fed.clone()
        for key, spec in self.full_done_spec.items(True, True):
            out.set(key, spec.zero())
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        return self._output()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self._output()
        for key, spec in self.full_reward_spec.items(True, True):
            out.set(key, spec.zero())
        return out

    def _set_seed(self, seed: int | None) -> None:
        return None


class TrainedAgent:
    """A trained agent acting on one raw Gymnasium observation at a time.

    Build it with :func:`load_agent`. See the module doc for what it runs inside.

    Attributes:
        config: The run's :class:`~torchrl_fl.experiments.config.TrainConfig`.
        constraints: The run's constraints, monitored in ``partial`` reset mode
            with no penalty (as evaluation monitors them).
        enforce: Whether the actions are enforced (masked or projected).
        lookahead: The enforcer's rule (``True``, ``False`` or ``"per-constraint"``).
    """

    def __init__(self, config: TrainConfig, actor: TensorDictModuleBase,
                 constraints: list[Constraint], *, enforce: bool, lookahead: bool | str,
                 device: str) -> None:
        self.config = config
        self.constraints = constraints
        self.enforce = enforce
        self.lookahead = lookahead
        self._box = is_box_game(config.game)
        # Evaluation's env, but no no-op starts: the user's env starts its own episodes.
        kwargs = evaluation_env_kwargs(config, constraints, enforce=enforce,
                                       lookahead=lookahead, device=device) | {"noop_max": 0}
        game_env = make_env(config.game, constraints, **kwargs)
        try:
            transforms = [t.clone() for t in game_env.transform
                          if not isinstance(t, _GAME_DRIVERS)]
            self._fed = _FedEnv(game_env.base_env)
        finally:
            game_env.close()
        self._env = TransformedEnv(self._fed, Compose(*transforms))
        self._obs_spec = self._fed.observation_spec
        policy = actor
        if enforce and not self._box and constraints:
            policy = ConstraintEnforcer(actor, list(constraints), lookahead=lookahead)
        self._policy = policy
        self._td: TensorDictBase | None = None

    def __repr__(self) -> str:
        names = [c.name for c in self.constraints]
        return (f"TrainedAgent(game={self.config.game!r}, algo={self.config.algo!r}, "
                f"method={self.config.method!r}, constraints={names}, "
                f"enforce={self.enforce})")

    def reset(self) -> None:
        """Forget the episode: the next :meth:`act` starts a new one."""
        self._td = None

    @property
    def dfa_states(self) -> dict[str, int]:
        """Each constraint's DFA state when the last action was chosen (before it was taken).

        The enforcer's mask is that of these states. Empty before the first
        :meth:`act` and after :meth:`reset`.
        """
        if self._td is None:
            return {}
        return {c.name: int(self._td.get(c.state_key)) for c in self.constraints}

    def make_env(self, **kwargs: Any) -> gymnasium.Env:
        """A Gymnasium env of the run's game whose observations :meth:`act` reads.

        ``gymnasium.make(config.game, **kwargs)``; for an ALE game, with the
        grayscale screen and the run's frame skip and sticky actions (the
        observations the run was trained on, before its 84x84 resize and frame
        stack, which the agent applies itself), and, when a constraint's labeler
        reads the ALE's RAM, observations ``{"observation": frame, "ram": uint8
        [128]}``.

        Args:
            **kwargs: More arguments of ``gymnasium.make`` (``render_mode``, ...).

        Returns:
            The env (its ``reset`` gives the first observation to :meth:`act`).
        """
        from torchrl_fl.games.envs import register_envs_for

        register_envs_for(self.config.game)
        if not is_atari(self.config.game):
            return gymnasium.make(self.config.game, **kwargs)
        atari = self.config.atari
        kwargs = {"obs_type": "grayscale", "frameskip": atari.frame_skip,
                  "repeat_action_probability": atari.repeat_action_probability, **kwargs}
        env = gymnasium.make(self.config.game, **kwargs)
        if "ram" not in self._obs_spec.keys():
            return env
        # A labeler reads the ALE's RAM: it goes beside the frame, read after the frame skip.
        space = gymnasium.spaces.Dict({
            "observation": env.observation_space,
            "ram": gymnasium.spaces.Box(0, 255, (128,), np.uint8)})
        return gymnasium.wrappers.TransformObservation(
            env, lambda frame: {"observation": frame, "ram": env.unwrapped.ale.getRAM()},
            space)

    def _observation(self, observation: Any) -> TensorDictBase:
        """The observation as the fed env's entries, checked against its specs."""
        keys = list(self._obs_spec.keys(True, True))
        if len(keys) == 1:
            values = {keys[0]: observation}
        elif isinstance(observation, Mapping) and set(observation) == set(keys):
            values = dict(observation)
        else:
            raise AgentError(f"Expected an observation dict with the keys {sorted(keys)} for "
                             f"{self.config.game!r}, got {type(observation).__name__}"
                             + (f" with keys {sorted(observation)}"
                                if isinstance(observation, Mapping) else "") + ".")
        out = TensorDict({}, batch_size=self._fed.batch_size, device=self._fed.device)
        for key, value in values.items():
            spec = self._obs_spec[key]
            array = np.asarray(value)
            if array.dtype.kind not in "biuf":
                raise AgentError(f"Expected the observation {key!r} of {self.config.game!r} as "
                                 f"a numeric array of shape {tuple(spec.shape)}, got "
                                 f"{type(value).__name__} of dtype {array.dtype}.")
            tensor = torch.as_tensor(array)
            if tuple(tensor.shape) != tuple(spec.shape):
                raise AgentError(
                    f"Expected one observation {key!r} of shape {tuple(spec.shape)} for "
                    f"{self.config.game!r} (as {self._env_call()} returns it), got shape "
                    f"{tuple(tensor.shape)}; the agent takes one observation per call.")
            out.set(key, tensor.to(device=spec.device, dtype=spec.dtype))
        return out

    def _env_call(self) -> str:
        if is_atari(self.config.game):
            return f"agent.make_env() (gymnasium.make({self.config.game!r}, obs_type='grayscale'))"
        return f"gymnasium.make({self.config.game!r})"

    def act(self, observation: Any, episode_start: bool | None = None) -> int | np.ndarray:
        """The agent's action for one observation.

        Args:
            observation: One observation of the run's game, as the env of
                :meth:`make_env` returns it (a NumPy array; a dict for an env with
                dict observations).
            episode_start: Whether ``observation`` starts an episode (the one
                ``env.reset()`` returned). ``None``: only if no episode is under way
                (the first call, or the first after :meth:`reset`).

        Returns:
            The action: an ``int`` for a discrete action space, a NumPy array for Box
            actions.

        Raises:
            AgentError: If the observation does not have the game's shape (a batch
                of observations included) or keys.

        Example:
            >>> import tempfile
            >>> from torchrl_fl.experiments import train
            >>> config = TrainConfig(total_frames=16, init_random_frames=16, num_envs=1,
            ...                      frames_per_batch=8, log="none",
            ...                      output_dir=tempfile.mkdtemp())
            >>> agent = load_agent(train(config))
            >>> env = agent.make_env()
            >>> observation, info = env.reset(seed=0)
            >>> action = agent.act(observation)
            >>> action in range(env.action_space.n)
            True
        """
        fed = self._observation(observation)
        start = self._td is None if episode_start is None else bool(episode_start)
        self._fed.feed(fed)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            if start or self._td is None:
                td = self._env.reset()
            else:
                td = step_mdp(self._env.step(self._td))
            td = self._policy(td)
            # The action the env executes: the policy's, through the stack's inverse
            # transforms (the projection of Box actions; for discrete actions, the same).
            executed = self._env.transform.inv(td.clone()).get("action")
        self._td = td
        if self._box:
            return executed.cpu().numpy().astype(np.float32, copy=False)
        return int(executed)


def load_agent(
    path: str | os.PathLike,
    *,
    enforce: bool = True,
    lookahead: bool | str = True,
    device: str = "cpu",
) -> TrainedAgent:
    """The trained agent of a run folder, ready to act on Gymnasium observations.

    Args:
        path: A run folder written by :func:`~torchrl_fl.experiments.recipes.train`
            (or ``torchrl-fl run``).
        enforce: Mask the greedy action with the
            :class:`~torchrl_fl.ConstraintEnforcer` (Box actions: project it onto the
            allowed cells), as evaluation with the enforcer does. ``False``: the
            trained greedy action as it is.
        lookahead: The enforcer's rule: ``True`` (dead-end aware), ``False`` (the
            paper's one-step rule) or ``"per-constraint"`` (discrete actions only).
        device: Where the network runs.

    Returns:
        A :class:`TrainedAgent`.

    Raises:
        CheckpointError: If the folder does not exist, has neither ``final.pt`` nor
            ``checkpoint.pt``, or the file is damaged (the message names it).
        AgentError: If ``enforce`` or ``lookahead`` is not one of the values above.
        ConfigError: If ``device`` is not available here.

    Example:
        >>> import tempfile
        >>> from torchrl_fl.experiments import train
        >>> config = TrainConfig(total_frames=16, init_random_frames=16, num_envs=1,
        ...                      frames_per_batch=8, log="none", output_dir=tempfile.mkdtemp())
        >>> load_agent(train(config))
        TrainedAgent(game='MinAtar/Breakout-v1', algo='dqn', method='baseline', \
constraints=['no-1d-dithering'], enforce=True)
    """
    if not isinstance(enforce, bool):
        raise AgentError(f"enforce={enforce!r}: expected True or False.")
    if not (isinstance(lookahead, bool) or lookahead == "per-constraint"):
        raise AgentError(f"lookahead={lookahead!r}: expected True, False or 'per-constraint'.")
    check_device(device)
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"Run folder {str(path)!r} "
                              + ("is a file" if path.exists() else "does not exist")
                              + ": expected a folder written by torchrl-fl run (or "
                                "torchrl_fl.experiments.train).")
    config, actor = recipes.load_actor(path, device=device)
    if is_box_game(config.game) and lookahead == "per-constraint":
        raise AgentError(f"lookahead='per-constraint' is the discrete enforcer's rule; the "
                         f"projection of {config.game!r}'s Box actions takes True or False.")
    constraints = make_constraints(config.game, config.constraints, penalty=0.0,
                                   reset="partial", actions=config.actions)
    return TrainedAgent(config, actor, constraints, enforce=enforce, lookahead=lookahead,
                        device=device)
