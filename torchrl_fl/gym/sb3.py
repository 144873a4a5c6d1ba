"""Constraints on a Stable-Baselines3 ``VecEnv``: batched masks that ``MaskablePPO`` reads.

:class:`ConstraintVecEnv` wraps an SB3 ``VecEnv`` (``DummyVecEnv``,
``SubprocVecEnv``, or a ``VecEnvWrapper`` over one) of envs with a ``Discrete``
action space. It keeps one DFA state per env in one
:class:`~torchrl_fl.gym.ConstraintCore` and computes the masks of all envs at
once, so sb3-contrib's ``MaskablePPO`` trains with masks on vectorized envs
without a mask function in each env: ``has_attr("action_masks")`` is True and
``env_method("action_masks")`` is answered by the wrapper itself, one bool row
``[n]`` per env (what ``sb3_contrib.common.maskable.utils.get_action_masks``
stacks).

Each env's ``info`` (SB3's list of dicts) gets, as from
:class:`~torchrl_fl.gym.ConstraintWrapper`: ``"action_mask"`` (int8 ``[n]``,
the mask of the env's next action), ``"action_mask_fallback"``, ``"cost"``
(float, the constraints violated at this step) and ``"constraints"``
(``{name: {"violation", "violations", "state"}}``). The wrapper's
``reset_infos`` hold the same keys after :meth:`ConstraintVecEnv.reset`.

**Autoreset.** An SB3 ``VecEnv`` resets a done env within the step: the
observation is the next episode's first, the last is in
``info["terminal_observation"]``. The env's DFAs step with the action, then
restart, so the mask is that of the next episode's first action; the row's
``violations`` and ``state`` in ``info["constraints"]`` are still those of the
episode that ended. A ``"full"`` constraint's violation ends the episode although
the env goes on: the wrapper marks it done, puts its observation in
``info["terminal_observation"]`` and resets that env (``env_method("reset")``),
as SB3 resets a done env.

**Envs with their own mask.** Where the envs bring their legal actions, the
wrapper combines them with the constraints' mask as
:class:`~torchrl_fl.gym.ConstraintWrapper` does for one env (the actions both
allow; where none is, the joint rule among the env's legal actions, flagged in
``"action_mask_fallback"``; an all-zero env mask stays all zero, flagged),
and puts each env's own mask in its info's ``"env_action_mask"``. The masks
are read from each env's ``action_masks()`` method when the wrapped ``VecEnv``
has it (``has_attr("action_masks")``: sb3-contrib's ``ActionMasker``, a
:class:`~torchrl_fl.gym.ConstraintWrapper`), otherwise from the infos'
``"action_mask"`` (Gymnasium's Taxi), a done env's from its reset info (SB3
keeps it in ``reset_infos``), since its next action is the new episode's first.

State-conditioned constraints take a batched labeling function,
``labeling(observations) -> Mapping[str, numpy.ndarray]`` (a bool array ``[B]``
per proposition) of the batch of observations the ``VecEnv`` returns.

This module imports Stable-Baselines3; install the ``sb3`` extra
(``pip install torchrl_fl[sb3]``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from torchrl_fl.constraint import Constraint, ConstraintError
from torchrl_fl.gym._core import ConstraintCore
from torchrl_fl.gym.wrapper import discrete_actions, env_mask_of

__all__ = ["MASK_METHOD", "ConstraintVecEnv"]

#: The method sb3-contrib's ``MaskablePPO`` calls for the masks.
MASK_METHOD = "action_masks"


class ConstraintVecEnv(VecEnvWrapper):
    """Monitor, mask and (optionally) shape the actions of every env of an SB3 ``VecEnv``.

    Args:
        venv: A Stable-Baselines3 ``VecEnv`` whose action space is ``Discrete``.
        constraints: A :class:`~torchrl_fl.Constraint` or a sequence of them over
            the envs' actions, action-only or state-conditioned.
        labeling: For state-conditioned constraints, the batched labeling
            function ``labeling(observations) -> Mapping[str, ndarray]``.
        lookahead: Mask the actions into dead ends of the constraints' product
            too (default), not only those that violate at once.
        shaping: Add each violated constraint's penalty to the reward (default).

    Raises:
        ConstraintError: Before any step: if ``venv`` is not an SB3 ``VecEnv``,
            its action space is not ``Discrete``, the constraints do not fit the
            actions, or the labeling is missing; at reset or step, if the
            labeling returns wrong names or types, an env's own mask is not a
            0/1 array ``[n]`` (or some envs give one in their infos and others
            not), or an action is not an action index.

    Example:
        >>> import gymnasium as gym
        >>> from stable_baselines3.common.vec_env import DummyVecEnv
        >>> from torchrl_fl import Constraint
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"], penalty=-1.0)
        >>> venv = ConstraintVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 2), c)
        >>> _ = venv.reset()
        >>> _, rewards, _, infos = venv.step(np.array([0, 1]))
        >>> venv.has_attr("action_masks"), venv.env_method("action_masks")[0].tolist()
        (True, [False, True])
        >>> _, rewards, _, infos = venv.step(np.array([0, 1]))   # l l despite the mask
        >>> rewards.tolist(), infos[0]["cost"], infos[0]["constraints"]["no-ll"]["violations"]
        ([0.0, 1.0], 1.0, 1)
    """

    def __init__(
        self,
        venv: VecEnv,
        constraints: Constraint | Sequence[Constraint],
        *,
        labeling: Callable[[Any], Mapping[str, np.ndarray]] | None = None,
        lookahead: bool = True,
        shaping: bool = True,
    ) -> None:
        if not isinstance(venv, VecEnv):
            raise ConstraintError(
                f"{type(self).__name__}: got {type(venv).__name__} {venv!r}; expected a "
                "Stable-Baselines3 VecEnv (DummyVecEnv, SubprocVecEnv; for a single "
                "gymnasium env use ConstraintWrapper)."
            )
        space = discrete_actions(venv.action_space, type(self).__name__)
        super().__init__(venv)
        self.core = ConstraintCore(constraints, int(space.n), lookahead=lookahead,
                                   labeling=labeling, batch_size=venv.num_envs, batched=True)
        self.shaping = bool(shaping)
        self._first = int(space.start)
        self._actions = np.zeros(venv.num_envs, dtype=np.int64)
        self._mask, self._fallback = self.core.mask()
        self._steps = 0  # steps since the reset, for the messages about the envs' masks
        self._from_method = False  # the envs' own masks: from their action_masks() ...
        self._from_infos = False  # ... or from their infos' "action_mask"

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """The constraints, in the order of ``info["constraints"]``."""
        return self.core.constraints

    def action_masks(self) -> np.ndarray:
        """The actions allowed next in each env, bool ``[B, n]``."""
        return self._mask.copy()

    def has_attr(self, attr_name: str) -> bool:
        """True for ``"action_masks"`` (the wrapper answers it), else the wrapped env's answer."""
        return attr_name == MASK_METHOD or self.venv.has_attr(attr_name)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """``"action_masks"``: each env's bool mask ``[n]``; any other method: the wrapped env's."""
        if method_name == MASK_METHOD:
            return [self._mask[i].copy() for i in self._get_indices(indices)]
        return self.venv.env_method(method_name, *method_args, indices=indices, **method_kwargs)

    def reset(self) -> Any:
        """Reset every env and its DFAs; ``reset_infos`` hold the first masks."""
        observations = self.venv.reset()
        self.core.reset(minterm=self.core.labels_of(observations))
        self.reset_infos = [dict(i) for i in _reset_infos(self.venv)]
        self._steps = 0
        self._from_method = self.venv.has_attr(MASK_METHOD)
        self._from_infos = not self._from_method \
            and any("action_mask" in info for info in self.reset_infos)
        zeros = np.zeros((self.num_envs, len(self.core.names)), dtype=bool)
        self._report(self.reset_infos, zeros, np.zeros(self.num_envs), sources=self.reset_infos)
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        """Check the actions (one action index per env) and send them to the envs."""
        array = np.asarray(actions)
        if array.dtype.kind not in "iu" or array.size != self.num_envs:
            raise ConstraintError(
                f"{type(self).__name__}: the actions {actions!r} are not one integer action "
                f"per env; expected {self.num_envs} action indices of {self.action_space!r}."
            )
        array = array.reshape(self.num_envs)
        self._actions = self.core.check_actions(array - self._first if self._first else array)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step the DFAs with the actions; ``infos`` report violations and the next masks."""
        observations, rewards, dones, infos = self.venv.step_wait()
        self._steps += 1
        if not (self._from_method or self._from_infos) and "action_mask" in infos[0]:
            self._from_infos = True
        own_dones = dones
        result = self.core.step(self._actions, checked=True)
        if self.shaping and result.penalty.any():
            rewards = rewards + result.penalty.astype(rewards.dtype)
        ended = result.terminate & ~dones
        if ended.any():
            observations = self._reset_ended(observations, infos, ended)
            dones = dones | ended
        minterm = self.core.labels_of(observations)
        self.core.observe(minterm)
        states, counts = self.core.states, self.core.counts.copy()
        if dones.any():
            self.core.reset(dones, minterm=minterm)
        sources = None
        if self._from_infos:  # a done env's next mask is in its reset info
            sources = infos
            if dones.any():
                base = _reset_infos(self.venv)
                sources = [self.reset_infos[i] if ended[i] else base[i] if own_dones[i]
                           else infos[i] for i in range(self.num_envs)]
        self._report(infos, result.violation, result.cost, states, counts, sources)
        return observations, rewards, dones, infos

    # ---------------------------------------------------------------- helpers
    def _reset_ended(self, observations: Any, infos: list[dict[str, Any]],
                     ended: np.ndarray) -> Any:
        """Reset the envs a ``"full"`` constraint ended, as SB3 resets a done env."""
        indices = np.flatnonzero(ended).tolist()
        restarted = self.venv.env_method("reset", indices=indices)
        dict_obs = isinstance(observations, dict)
        observations = {k: v.copy() for k, v in observations.items()} if dict_obs \
            else observations.copy()
        for i, (first, reset_info) in zip(indices, restarted, strict=True):
            if dict_obs:
                infos[i]["terminal_observation"] = {k: v[i].copy()
                                                    for k, v in observations.items()}
                for k, v in observations.items():
                    v[i] = first[k]
            else:
                infos[i]["terminal_observation"] = observations[i].copy()
                observations[i] = first
            infos[i]["TimeLimit.truncated"] = False
            self.reset_infos[i] = dict(reset_info)
        return observations

    def _env_masks(self, sources: Sequence[Mapping[str, Any]] | None) -> np.ndarray | None:
        """The envs' own legal actions, bool ``[B, n]``, or ``None`` when they give none."""
        where = f"step {self._steps} after the reset" if self._steps else "reset"
        who = type(self).__name__
        shape = (self.core.num_actions,)
        if self._from_method:  # rows from the envs themselves, after any autoreset
            rows = self.venv.env_method(MASK_METHOD)
        elif self._from_infos and sources is not None:
            missing = [i for i, info in enumerate(sources) if "action_mask" not in info]
            if missing:
                raise ConstraintError(
                    f"{who}: at {where}, the infos of envs {missing} hold no 'action_mask' "
                    "while the others' do; expected every env to give its own mask."
                )
            rows = [info["action_mask"] for info in sources]
        else:
            return None
        try:
            stacked = np.stack(rows)
        except ValueError:
            raise ConstraintError(
                f"{who}: at {where}, the envs' own masks have the shapes "
                f"{[np.shape(row) for row in rows]}; expected {shape} each, the env's legal "
                "actions."
            ) from None
        return env_mask_of(stacked, (self.num_envs, *shape), who, where)

    def _report(self, infos: list[dict[str, Any]], violation: np.ndarray, cost: np.ndarray,
                states: np.ndarray | None = None, counts: np.ndarray | None = None,
                sources: Sequence[Mapping[str, Any]] | None = None) -> None:
        legal = self._env_masks(sources) if self._from_method or self._from_infos else None
        if legal is None:
            self._mask, self._fallback = self.core.mask()
        else:
            self._mask, self._fallback = self.core.mask_within(legal)
            for info, row in zip(infos, legal.view(np.int8), strict=True):
                info["env_action_mask"] = row
        states = (self.core.states if states is None else states).tolist()
        counts = (self.core.counts if counts is None else counts).tolist()
        names = self.core.names
        rows = zip(infos, self._mask.view(np.int8), self._fallback.tolist(), cost.tolist(),
                   violation.tolist(), counts, states, strict=True)
        for info, mask, fallback, step_cost, flags, row_counts, row_states in rows:
            info["action_mask"] = mask
            info["action_mask_fallback"] = fallback
            info["cost"] = step_cost
            info["constraints"] = {
                name: {"violation": v, "violations": n, "state": q}
                for name, v, n, q in zip(names, flags, row_counts, row_states, strict=True)
            }


def _reset_infos(venv: VecEnv) -> list[dict[str, Any]]:
    """The reset infos of the innermost ``VecEnv`` (wrappers keep lists of their own)."""
    while isinstance(venv, VecEnvWrapper) and not venv.reset_infos[0] \
            and isinstance(getattr(venv, "venv", None), VecEnv):
        venv = venv.venv
    return venv.reset_infos
