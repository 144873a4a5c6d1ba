"""A batch of MinAtar games as one TorchRL env, stepped without the Gymnasium layers.

:class:`MinAtarEnv` holds ``num_envs`` MinAtar games (``minatar.Environment``,
built with the keyword arguments the Gymnasium id registers) and steps them
itself: one Python call per game, then the batch's observations, rewards and
dones go to torch once per step. Partial resets (TorchRL's ``"_reset"``
entry) reset only the games that ended. It is observably the same env as
TorchRL's ``GymWrapper`` around Gymnasium's ``SyncVectorEnv`` of the same id
with autoreset disabled: the same specs, and for the same seed the same
observations, rewards and ``done``/``terminated``/``truncated`` at every step,
across resets (the tests replay both side by side). It is cheaper because it
skips Gymnasium's vector env, its checkers and TorchRL's Gym output handling.

Seeding follows that stack too: ``set_seed(s)`` seeds game ``i`` with ``s + i``
and resets it (MinAtar draws its sticky actions and its game randomness from
that one generator); without a seed, each game draws its own entropy. A
done returned by a transform (a monitor's ``full`` mode) resets the game
through ``"_reset"`` like any other done.

Example:
    >>> env = MinAtarEnv("MinAtar/Breakout-v1", num_envs=4)
    >>> _ = env.set_seed(0)
    >>> td = env.rollout(3)
    >>> td["next", "observation"].shape, td["next", "reward"].dtype
    (torch.Size([4, 3, 10, 10, 4]), torch.float32)
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_fl.errors import TorchrlFLError
from torchrl_fl.games.envs import register_envs_for

__all__ = ["MinAtarEnv"]

_ENTRY_POINT = "minatar.gym:BaseEnv"


def _spec(game: str):
    """``game``'s Gymnasium registration (``None`` if it is not registered)."""
    import gymnasium

    register_envs_for(game)
    try:
        return gymnasium.spec(game)
    except gymnasium.error.Error:
        return None


def _registered_kwargs(game: str) -> dict:
    """The keyword arguments ``game``'s Gymnasium registration gives MinAtar's ``BaseEnv``."""
    spec = _spec(game)
    if spec is None:
        raise TorchrlFLError(
            f"Unknown MinAtar game {game!r}: expected a registered MinAtar id such as "
            "'MinAtar/Breakout-v1'."
        )
    if spec.entry_point != _ENTRY_POINT:
        raise TorchrlFLError(
            f"{game!r} is registered with the entry point {spec.entry_point!r}: expected a "
            f"MinAtar game ({_ENTRY_POINT!r})."
        )
    return dict(spec.kwargs)


class MinAtarEnv(EnvBase):
    """``num_envs`` MinAtar games of one id, stepped together; batch size ``[num_envs]``.

    Keys, specs and dtypes are those of ``GymWrapper(SyncVectorEnv(...),
    categorical_action_encoding=True)``: ``"observation"`` ``bool [N, 10, 10,
    C]``, ``"action"`` ``int64 [N]`` (an index into the id's action set),
    ``"reward"`` ``float32 [N, 1]``, ``"done"``/``"terminated"``/``"truncated"``
    ``bool [N, 1]`` (MinAtar never truncates).

    Args:
        game: A MinAtar Gymnasium id (``"MinAtar/Breakout-v1"``); ``-v1`` ids
            use the game's minimal action set, ``-v0`` all six actions, as
            registered.
        num_envs: Games in the batch.
        device: Device of the env's tensors.

    Raises:
        TorchrlFLError: If ``game`` is not a registered MinAtar id, or
            ``num_envs`` is not a positive int.
        EmulatorMissingError: If ``minatar`` is not installed.
    """

    def __init__(self, game: str, num_envs: int, *, device: str | torch.device = "cpu") -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise TorchrlFLError(f"num_envs={num_envs!r}: expected a positive int.")
        kwargs = _registered_kwargs(game)
        from minatar import Environment

        minimal = kwargs.pop("use_minimal_action_set", False)
        name = kwargs.pop("game")
        kwargs.pop("render_mode", None)
        kwargs.pop("display_time", None)
        self.game = game
        self._games = [Environment(env_name=name, **kwargs) for _ in range(num_envs)]
        first = self._games[0]
        self._action_set = list(first.minimal_action_set() if minimal
                                else range(first.num_actions()))
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        n, shape = num_envs, tuple(first.state_shape())
        self.observation_spec = Composite(
            observation=Unbounded((n, *shape), dtype=torch.bool, device=self.device), shape=(n,))
        self.action_spec = Categorical(len(self._action_set), shape=(n,), device=self.device)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32, device=self.device)
        done = Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(),
                                   shape=(n,))
        # The batch's last observations, rewards and dones, filled in place by each step.
        self._obs = np.stack([g.state() for g in self._games])
        self._rewards = np.zeros(n, dtype=np.float32)
        self._dones = np.zeros(n, dtype=bool)

    @staticmethod
    def supports(game: str) -> bool:
        """Whether ``game`` is registered as a MinAtar game (this class can step it).

        Example:
            >>> MinAtarEnv.supports("MinAtar/Seaquest-v1"), MinAtarEnv.supports("CartPole-v1")
            (True, False)
        """
        spec = _spec(game)
        return spec is not None and spec.entry_point == _ENTRY_POINT

    @property
    def num_envs(self) -> int:
        """Games in the batch."""
        return len(self._games)

    def _observation(self) -> torch.Tensor:
        """A copy of the batch's observations (the buffer is refilled by the next step)."""
        return torch.from_numpy(self._obs.copy()).to(self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").reshape(-1).tolist()
        num_actions = len(self._action_set)
        if min(actions) < 0 or max(actions) >= num_actions:
            bad = next(a for a in actions if not 0 <= a < num_actions)
            raise TorchrlFLError(f"Action {bad} is outside {self.game!r}'s actions: expected "
                                 f"0 to {num_actions - 1}.")
        obs, rewards, dones, action_set = self._obs, self._rewards, self._dones, self._action_set
        for i, (game, action) in enumerate(zip(self._games, actions, strict=True)):
            rewards[i], dones[i] = game.act(action_set[action])
            obs[i] = game.state()
        done = torch.from_numpy(dones.copy()).to(self.device).unsqueeze(-1)
        return TensorDict({
            "observation": self._observation(),
            "reward": torch.from_numpy(rewards.copy()).to(self.device).unsqueeze(-1),
            "done": done,
            "terminated": done.clone(),
            "truncated": torch.zeros_like(done),
        }, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        which = (range(self.num_envs) if reset is None
                 else reset.reshape(-1).nonzero().squeeze(-1).tolist())
        for i in which:
            self._games[i].reset()
            self._obs[i] = self._games[i].state()
        false = torch.zeros((self.num_envs, 1), dtype=torch.bool, device=self.device)
        return TensorDict({
            "observation": self._observation(),
            "done": false,
            "terminated": false.clone(),
            "truncated": false.clone(),
        }, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        """Seed game ``i`` with ``seed + i`` and reset it (``None``: reset, unseeded)."""
        for i, game in enumerate(self._games):
            if seed is not None:
                game.seed(seed + i)
            game.reset()
            self._obs[i] = game.state()
