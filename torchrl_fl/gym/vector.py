"""Constraints on a Gymnasium vector env: one DFA state per sub-env, every autoreset mode.

:class:`VectorConstraintWrapper` wraps a ``gymnasium.vector.VectorEnv`` whose
sub-envs have a ``Discrete`` action space (so the batch's action space is a
``MultiDiscrete``), and reports, batched over the ``B`` sub-envs, what
:class:`~torchrl_fl.gym.ConstraintWrapper` reports for one env:

- ``info["action_mask"]``: int8 ``[B, n]``, the actions allowed next, never a
  row of zeros (unless a sub-env's own mask is, see below);
  ``envs.action_space.sample(mask=tuple(info["action_mask"]))`` samples an
  allowed action per sub-env. :meth:`~VectorConstraintWrapper.action_masks`
  returns it as bool;
- ``info["action_mask_fallback"]``: bool ``[B]``, where no action was allowed
  and the joint rule chose the mask;
- ``info["cost"]``: float64 ``[B]``, the number of constraints violated at
  this step;
- ``info["constraints"][name]``: ``{"violation": bool [B], "violations":
  int64 [B], "state": int64 [B]}``, each constraint's violation at this step,
  its violations in the episode and its DFA state after the step.

Each top-level key has its ``"_key"`` bool array, as Gymnasium's vector infos do.

**Sub-envs with their own mask** (Gymnasium's Taxi gives its legal moves in
``info["action_mask"]``): the env's ``info["action_mask"]`` ``[B, n]`` is read
at every reset and step (a row whose ``"_action_mask"`` flag is False has no
mask: every action is legal there) and combined with the constraints' mask as
:class:`~torchrl_fl.gym.ConstraintWrapper` does for one env: the actions both
allow; where none is, the joint rule among the env's legal actions, with the
row's ``action_mask_fallback``; a row whose env mask is all zero stays all
zero, flagged. The env's own masks move to ``info["env_action_mask"]``. On a
reset step (``NEXT_STEP``) or a ``SAME_STEP`` reset the row's env mask is the
new episode's, as the env's info gives it.
All of it is a few NumPy operations over the batch
(:class:`~torchrl_fl.gym.ConstraintCore`), with no Python loop per sub-env.

**Autoreset modes** (``env.metadata["autoreset_mode"]``; Gymnasium's default
``NEXT_STEP`` when the metadata has none):

- ``NEXT_STEP``: the step after a sub-env's last step is a reset step, whose
  action the env ignores and which returns the first observation of the next
  episode; the sub-env's DFAs do not step on it, they restart, and the mask is
  that of the episode's first action.
- ``SAME_STEP``: a done sub-env's observation is already the next episode's
  first (its last is in ``info["final_obs"]``); the DFAs step with the action,
  then restart, so the mask is the next episode's first. The row's
  ``violations`` and ``state`` in ``info["constraints"]`` are still those of the
  episode that ended.
- ``DISABLED``: the user resets done sub-envs with
  ``reset(options={"reset_mask": done})``, which restarts their DFAs; stepping
  a done sub-env before that is an error.

A ``"full"`` constraint's violation ends its sub-env's episode
(``terminated=True``) although the env itself goes on, so the wrapper resets
that sub-env as the mode says: with ``reset(options={"reset_mask": ...})`` after
the step (``SAME_STEP``, its last observation in ``info["final_obs"]``), or on
its reset step (``NEXT_STEP``: the env steps it once more, unseen, and the
wrapper returns the reset observation, reward 0 and no termination, as the env
does on a reset step). With ``DISABLED`` the user resets it, as any done sub-env.

**The DFA states in the observation** (``augment=``, as for
:class:`~torchrl_fl.gym.ConstraintWrapper`): ``"dict"`` gives
``{"observation": observations, "constraints": states}``, the states int64
``[B, C]``; ``"box"`` concatenates each sub-env's observation, flattened, with
the one-hot of its states, ``[B, D + sum(num_states)]``. Both are declared in
``single_observation_space`` and ``observation_space``. The states are those
the next action is chosen from (a new episode's first after a reset); with
``SAME_STEP`` an ended episode's ``info["final_obs"]`` carries its last states.

State-conditioned constraints take a batched labeling function:
``labeling(observations) -> Mapping[str, numpy.ndarray]``, a bool array
``[B]`` per proposition, of the batch of observations.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space, iterate

from torchrl_fl.constraint import Constraint, ConstraintError
from torchrl_fl.gym._core import ConstraintCore
from torchrl_fl.gym.wrapper import (
    augmented_space,
    discrete_actions,
    env_mask_of,
    one_hot_states,
)

__all__ = ["VectorConstraintWrapper", "autoreset_mode_of"]

_log = logging.getLogger(__name__)


def autoreset_mode_of(env: VectorEnv, mode: AutoresetMode | str | None = None) -> AutoresetMode:
    """The autoreset mode of ``env``: ``mode`` if given, else its metadata's.

    Args:
        env: A Gymnasium vector env.
        mode: An :class:`gymnasium.vector.AutoresetMode` or its value
            (``"NextStep"``, ``"SameStep"``, ``"Disabled"``) that overrides the
            metadata; ``None`` to read ``env.metadata["autoreset_mode"]``.

    Returns:
        The mode; ``NEXT_STEP`` (Gymnasium's default) when neither gives one.

    Raises:
        ConstraintError: If the mode is not one of Gymnasium's three.

    Example:
        >>> import gymnasium as gym
        >>> envs = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync",
        ...                     vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
        >>> autoreset_mode_of(envs)
        <AutoresetMode.SAME_STEP: 'SameStep'>
    """
    if mode is None:
        if "autoreset_mode" not in env.metadata:
            _log.warning("%s has no 'autoreset_mode' in its metadata; assuming Gymnasium's "
                         "default, AutoresetMode.NEXT_STEP.", env)
            return AutoresetMode.NEXT_STEP
        mode = env.metadata["autoreset_mode"]
    if isinstance(mode, AutoresetMode):
        return mode
    known = [m.value for m in AutoresetMode]
    if isinstance(mode, str) and mode in known:
        return AutoresetMode(mode)
    raise ConstraintError(
        f"Unknown autoreset mode {mode!r}; expected a gymnasium.vector.AutoresetMode "
        f"(NEXT_STEP, SAME_STEP, DISABLED) or one of their values {known}."
    )


try:  # the C function itself, without the array-function dispatch of np.count_nonzero
    from numpy._core.multiarray import count_nonzero as _count_nonzero
except ImportError:  # pragma: no cover - NumPy 1
    _count_nonzero = np.count_nonzero


def _any(array: np.ndarray) -> bool:
    """Whether any entry is nonzero (``count_nonzero`` skips ``ndarray.any``'s Python layer)."""
    return _count_nonzero(array) > 0


def _drop_rows(info: Mapping[str, Any], rows: np.ndarray, num_envs: int) -> dict[str, Any]:
    """The vector info ``info`` with its entries marked absent (``"_key"`` False) on ``rows``."""
    out = dict(info)
    for key, value in info.items():
        if key.startswith("_"):
            continue
        if isinstance(value, Mapping):
            out[key] = _drop_rows(value, rows, num_envs)
        out[f"_{key}"] = np.asarray(info.get(f"_{key}", np.ones(num_envs, dtype=bool))) & ~rows
    return out


def _merge_rows(into: dict[str, Any], source: Mapping[str, Any], rows: np.ndarray,
                num_envs: int) -> dict[str, Any]:
    """Copy the ``rows`` of a vector info ``source`` into the vector info ``into``."""
    for key, value in source.items():
        if key.startswith("_"):
            continue
        has = np.asarray(source.get(f"_{key}", np.ones(num_envs, dtype=bool))) & rows
        if isinstance(value, Mapping):
            into[key] = _merge_rows(dict(into.get(key, {})), value, has, num_envs)
        else:
            value = np.asarray(value)
            target = into.get(key)
            if not isinstance(target, np.ndarray) or target.shape[1:] != value.shape[1:]:
                target = np.zeros_like(value) if value.dtype != object \
                    else np.full(value.shape, None, dtype=object)
            else:
                target = target.astype(np.result_type(target, value), copy=True)
            target[has] = value[has]
            into[key] = target
        into[f"_{key}"] = np.asarray(into.get(f"_{key}", np.zeros(num_envs, dtype=bool))) | has
    return into


class VectorConstraintWrapper(VectorWrapper):
    """Monitor, mask and (optionally) shape the actions of every sub-env of a vector env.

    Args:
        env: A ``gymnasium.vector.VectorEnv`` whose ``single_action_space`` is
            ``Discrete`` (``SyncVectorEnv``, ``AsyncVectorEnv`` or a wrapper).
        constraints: A :class:`~torchrl_fl.Constraint` or a sequence of them over
            the sub-envs' actions, action-only or state-conditioned.
        labeling: For state-conditioned constraints, the batched labeling
            function ``labeling(observations) -> Mapping[str, ndarray]`` (a bool
            array ``[B]`` per proposition the constraints read).
        lookahead: Mask the actions into dead ends of the constraints' product
            too (default), not only those that violate at once.
        shaping: Add each violated constraint's penalty to the reward (default).
        autoreset_mode: Override ``env.metadata["autoreset_mode"]`` (an
            :class:`~gymnasium.vector.AutoresetMode` or its value).
        augment: ``None`` (default), ``"dict"`` or ``"box"``: put the DFA
            states in the observations (see the module's docstring and
            :func:`~torchrl_fl.gym.augmented_space`).

    Raises:
        ConstraintError: Before any step: if ``env`` is not a vector env, its
            sub-envs' action space is not ``Discrete``, the autoreset mode is
            unknown, the constraints do not fit the actions, the labeling is
            missing, or ``augment`` is unknown (or ``"box"`` over a non-``Box``
            observation space); at reset or step, if the labeling returns wrong names or
            types, the env's own ``info["action_mask"]`` is not a 0/1 array
            ``[B, n]``, an action is out of range, or (``DISABLED``) a done
            sub-env is stepped before its reset.

    Example:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> from torchrl_fl import Constraint
        >>> c = Constraint.from_regex("no-dither", ".* (l r){2}", ["l", "r"])
        >>> envs = VectorConstraintWrapper(
        ...     gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync"), c)
        >>> _, info = envs.reset(seed=0)
        >>> for action in (0, 1, 0):
        ...     _, _, _, _, info = envs.step(np.array([action, 1]))
        >>> info["action_mask"].tolist()            # row 0 after l r l: r would dither
        [[1, 0], [1, 1]]
        >>> info["constraints"]["no-dither"]["state"].tolist(), info["cost"].tolist()
        ([3, 0], [0.0, 0.0])
        >>> envs.close()
    """

    def __init__(
        self,
        env: VectorEnv,
        constraints: Constraint | Sequence[Constraint],
        *,
        labeling: Callable[[Any], Mapping[str, np.ndarray]] | None = None,
        lookahead: bool = True,
        shaping: bool = True,
        autoreset_mode: AutoresetMode | str | None = None,
        augment: str | None = None,
    ) -> None:
        if not isinstance(env, VectorEnv):
            raise ConstraintError(
                f"{type(self).__name__}: got {type(env).__name__} {env!r}; expected a "
                "gymnasium.vector.VectorEnv (use ConstraintWrapper for a single env)."
            )
        space = discrete_actions(env.single_action_space, type(self).__name__)
        super().__init__(env)
        self.autoreset_mode = autoreset_mode_of(env, autoreset_mode)
        self.core = ConstraintCore(constraints, int(space.n), lookahead=lookahead,
                                   labeling=labeling, batch_size=env.num_envs, batched=True)
        self.shaping = bool(shaping)
        self.augment = augment
        single = augmented_space(env.single_observation_space, self.core.num_states, augment)
        if augment is not None:
            self.single_observation_space = single
            if augment == "dict":
                self.observation_space = spaces.Dict({
                    "observation": env.observation_space,
                    "constraints": batch_space(single["constraints"], env.num_envs)})
            else:
                self.observation_space = batch_space(single, env.num_envs)
        self._first = int(space.start)
        num_envs = env.num_envs
        # NEXT_STEP: rows whose next step is a reset step; DISABLED: rows to reset first.
        self._pending = np.zeros(num_envs, dtype=bool)
        # NEXT_STEP: the pending rows that only a "full" constraint ended (the env goes on).
        self._forced = np.zeros(num_envs, dtype=bool)
        self._mask, self._fallback = self.core.mask()
        self._no_rows = np.zeros(num_envs, dtype=bool)
        self._no_rows.flags.writeable = False
        self._any_full = "full" in self.core.resets
        self._every = np.ones(num_envs, dtype=bool)
        self._every.flags.writeable = False
        self._steps = 0  # steps since the reset, for the messages about the env's mask

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """The constraints, in the order of ``info["constraints"]``."""
        return self.core.constraints

    def action_masks(self) -> np.ndarray:
        """The actions allowed next in each sub-env, bool ``[B, n]``."""
        return self._mask.copy()

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the sub-envs (all, or ``options["reset_mask"]``) and their DFAs."""
        rows = None
        if options is not None and "reset_mask" in options:
            rows = np.asarray(options["reset_mask"])
            if rows.dtype != np.bool_ or rows.shape != (self.num_envs,):
                raise ConstraintError(
                    f"{type(self).__name__}: options['reset_mask'] is {rows!r}; expected a "
                    f"numpy bool array of shape ({self.num_envs},)."
                )
            # the env pops reset_mask: a copy keeps the caller's dict as it was
            options = {**options, "reset_mask": rows.copy()}
        observations, info = self.env.reset(seed=seed, options=options)
        self._steps = 0
        self.core.reset(rows, minterm=self.core.labels_of(observations))
        if rows is None:
            self._pending, self._forced = self._no_rows, self._no_rows
        else:
            self._pending, self._forced = self._pending & ~rows, self._forced & ~rows
        zeros = np.zeros((self.num_envs, len(self.core.names)), dtype=bool)
        info = self._report(dict(info), zeros, np.zeros(self.num_envs))
        return self._observation(observations), info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step the sub-envs and their DFAs; ``info`` reports violations and the next masks."""
        index = self._indices(actions)
        mode = self.autoreset_mode
        if mode is AutoresetMode.DISABLED and _any(self._pending):
            raise ConstraintError(
                f"{type(self).__name__}: sub-envs {np.flatnonzero(self._pending).tolist()} "
                "ended at their last step and the autoreset mode is DISABLED; expected "
                "reset(options={'reset_mask': ...}) of them before the next step."
            )
        observations, rewards, terminations, truncations, info = self.env.step(actions)
        self._steps += 1
        resetting = None
        if mode is AutoresetMode.NEXT_STEP:
            if _any(self._pending):
                resetting = self._pending
                if self._any_full and _any(self._forced):
                    observations, rewards, terminations, truncations, info = \
                        self._reset_forced(observations, rewards, terminations, truncations,
                                           info)
            minterm = self._labels(observations)
            # The reset step's action is ignored: its rows restart and report nothing.
            result = self.core.step(index, next_minterm=minterm, checked=True,
                                    restart=resetting)
        else:
            result = self.core.step(index, checked=True)
        if self.shaping and self.core.penalized and _any(result.penalty):
            rewards = rewards + result.penalty
        done = terminations | truncations
        ended = self._no_rows
        if self._any_full and _any(result.terminate & ~done):
            ended = result.terminate & ~done
            terminations = terminations | ended
            done = done | ended
        if mode is AutoresetMode.NEXT_STEP:
            self._pending, self._forced = done, ended
            return self._observation(observations), rewards, terminations, truncations, \
                self._report(dict(info), result.violation, result.cost)
        if mode is AutoresetMode.DISABLED:
            self._pending = done
            minterm = self._labels(observations)
            if minterm is not None:
                self.core.observe(minterm)
            return self._observation(observations), rewards, terminations, truncations, \
                self._report(dict(info), result.violation, result.cost)
        # SAME_STEP: report the ended episodes' states and counts, mask the new ones.
        if ended is not self._no_rows:
            observations, info = self._reset_now(observations, info, ended)
        minterm = self._labels(observations)
        if minterm is not None:
            self.core.observe(minterm)
        states = counts = None
        if _any(done):
            states, counts = self.core.states, self.core.counts.copy()
            self.core.reset(done, minterm=minterm)
            if self.augment is not None and "final_obs" in info:
                info = self._augment_final(info, done, states)
        return self._observation(observations), rewards, terminations, truncations, \
            self._report(dict(info), result.violation, result.cost, states, counts)

    # ---------------------------------------------------------------- helpers
    def _indices(self, actions: Any) -> np.ndarray:
        """The actions as indices ``[B]`` in ``[0, n)``, checked before the env sees them."""
        array = np.asarray(actions)
        if array.dtype.kind not in "iu" or array.shape != (self.num_envs,):
            raise ConstraintError(
                f"{type(self).__name__}: the actions {actions!r} are not one integer action per "
                f"sub-env; expected an int array of shape ({self.num_envs},) in "
                f"{self.env.action_space!r}."
            )
        return self.core.check_actions(array - self._first if self._first else array)

    def _labels(self, observations: Any) -> np.ndarray | None:
        """The minterms of the observations' labels; ``None`` for action-only constraints."""
        return self.core.labels_of(observations) if self.core.propositions else None

    def _observation(self, observations: Any, states: np.ndarray | None = None) -> Any:
        """``observations`` with the DFA states (default: the current ones) as ``augment`` says."""
        if self.augment is None:
            return observations
        states = self.core.states.copy() if states is None else states
        if self.augment == "dict":
            return {"observation": observations, "constraints": states}
        dtype = self.single_observation_space.dtype
        flat = np.asarray(observations, dtype=dtype).reshape(states.shape[0], -1)
        return np.concatenate([flat, one_hot_states(states, self.core.num_states, dtype)],
                              axis=1)

    def _augment_final(self, info: Mapping[str, Any], done: np.ndarray,
                       states: np.ndarray) -> dict[str, Any]:
        """SAME_STEP: each ended episode's ``final_obs`` with its last DFA states."""
        info = dict(info)
        final = np.array(info["final_obs"], dtype=object, copy=True)
        for i in np.flatnonzero(done & np.asarray(info.get("_final_obs", done))).tolist():
            if self.augment == "dict":
                final[i] = {"observation": final[i], "constraints": states[i].copy()}
            else:
                final[i] = self._observation(np.asarray(final[i])[None], states[i:i + 1])[0]
        info["final_obs"] = final
        return info

    def _env_mask(self, info: Mapping[str, Any]) -> np.ndarray:
        """The sub-envs' own legal actions, bool ``[B, n]``; all legal where a row has none."""
        where = f"step {self._steps} after the reset" if self._steps else "reset"
        legal = env_mask_of(info["action_mask"], (self.num_envs, self.core.num_actions),
                            type(self).__name__, where)
        has = info.get("_action_mask")
        if has is not None:
            has = np.asarray(has)
            if has.dtype != np.bool_ or has.shape != (self.num_envs,):
                raise ConstraintError(
                    f"{type(self).__name__}: at {where}, the env's info['_action_mask'] is "
                    f"{has!r}; expected a bool array of shape ({self.num_envs},), the "
                    "sub-envs whose info holds a mask."
                )
            if not has.all():
                legal = legal | ~has[:, None]
        return legal

    def _reset_forced(self, observations, rewards, terminations, truncations, info):
        """NEXT_STEP: the reset step of sub-envs a ``"full"`` constraint ended."""
        forced = self._forced
        observations, reset_info = self.env.reset(options={"reset_mask": forced.copy()})
        rewards = np.where(forced, 0.0, rewards)
        terminations = terminations & ~forced
        truncations = truncations & ~forced
        return observations, rewards, terminations, truncations, _merge_rows(
            _drop_rows(info, forced, self.num_envs), reset_info, forced, self.num_envs)

    def _reset_now(self, observations, info, ended):
        """SAME_STEP: reset the sub-envs a ``"full"`` constraint ended, as the env would."""
        info = dict(info)
        final = np.asarray(info.get("final_obs", np.full(self.num_envs, None, dtype=object)))
        final = final.copy()
        for i, obs in enumerate(iterate(self.env.observation_space, observations)):
            if ended[i]:
                final[i] = obs if not isinstance(obs, np.ndarray) else obs.copy()
        step_info = {k: v for k, v in info.items()
                     if k not in ("final_obs", "_final_obs", "final_info", "_final_info")}
        info["final_info"] = _merge_rows(dict(info.get("final_info", {})), step_info, ended,
                                         self.num_envs)
        info["_final_info"] = np.asarray(info.get("_final_info", self._no_rows)) | ended
        info["final_obs"] = final
        info["_final_obs"] = np.asarray(info.get("_final_obs", self._no_rows)) | ended
        observations, reset_info = self.env.reset(options={"reset_mask": ended.copy()})
        kept = {k: v for k, v in info.items() if k not in step_info}
        kept.update(_drop_rows(step_info, ended, self.num_envs))
        return observations, _merge_rows(kept, reset_info, ended, self.num_envs)

    def _report(self, info: dict[str, Any], violation: np.ndarray, cost: np.ndarray,
                states: np.ndarray | None = None,
                counts: np.ndarray | None = None) -> dict[str, Any]:
        """Write the wrapper's keys into ``info``; the states and counts default to the DFAs'."""
        every = self._every
        if "action_mask" in info:  # the sub-envs' own legal actions: ANDed in, kept aside
            self._mask, self._fallback = self.core.mask_within(self._env_mask(info))
            info["env_action_mask"] = info["action_mask"]
            info["_env_action_mask"] = info.get("_action_mask", every)
        else:
            self._mask, self._fallback = self.core.mask()
        info["action_mask"] = self._mask.view(np.int8)  # a fresh gather each step
        info["_action_mask"] = every
        info["action_mask_fallback"] = self._fallback
        info["_action_mask_fallback"] = every
        info["cost"] = cost
        info["_cost"] = every
        states = self.core.state_columns() if states is None else states.T.copy()
        counts = (self.core.counts if counts is None else counts).T.copy()
        violation = violation.T
        info["constraints"] = {
            name: {"violation": violation[i], "violations": counts[i], "state": states[i]}
            for i, name in enumerate(self.core.names)
        }
        info["_constraints"] = every
        return info

