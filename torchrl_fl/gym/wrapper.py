"""A Gymnasium wrapper that monitors, masks and shapes a Discrete env's action sequences.

:class:`ConstraintWrapper` runs :class:`~torchrl_fl.Constraint` DFAs over the
actions an agent takes in a ``gymnasium.Env`` with a ``Discrete`` action space,
as the TorchRL :class:`~torchrl_fl.ConstraintMonitor` does in a TorchRL
pipeline, and reports through Gymnasium's own channels:

- ``info["action_mask"]``: int8 ``[n]``, the actions allowed next (the
  lookahead mask of all constraints together, see
  :class:`~torchrl_fl.gym.ConstraintCore`), never all zero, ready for
  ``env.action_space.sample(mask=info["action_mask"])``;
  :meth:`ConstraintWrapper.action_masks` returns it as bool, as sb3-contrib's
  ``MaskablePPO`` reads it;
- ``info["action_mask_fallback"]``: True where no action was allowed and the
  joint rule (fewest violating constraints, then least severe) chose the mask;
- ``info["cost"]``: float, the number of constraints violated at this step
  (the safe-RL cost signal of Safety-Gymnasium and OmniSafe);
- ``info["constraints"][name]``: ``{"violation": bool, "violations": int,
  "state": int}``, the violation at this step, the violations since the
  reset and the DFA state after the step.

The DFA state and labels follow Gymnasium's reset and step contract:
``reset()`` restarts every DFA and reads the labels of the first observation,
so the mask in its ``info`` is the mask of the first action; ``step(a)``
advances each DFA with ``a`` and the labels of the observation ``a`` was chosen
in, then reads the labels of the observation it returns for the next mask.
Reset modes are the constraints' own: a ``"full"`` constraint's violation ends
the episode (``terminated=True``), a ``"partial"`` one's DFA restarts after the
step, a ``"none"`` one keeps its accepting state.

**An env with its own mask.** Where the env's ``info`` already holds
``"action_mask"`` (Gymnasium's Taxi does: its legal moves), the wrapper reads
it at the reset and at every step (0/1 or bool ``[n]``, checked) and combines
it with the constraints' mask, as the TorchRL
:class:`~torchrl_fl.ConstraintMonitor` does with ``env_mask_key``:
``info["action_mask"]`` holds the actions both allow; where none is, the
joint rule chooses among the env's legal actions only (fewest violating
constraints, then least severe) and ``info["action_mask_fallback"]`` is True;
where the env's own mask is all zero, the combined one is all zero too, with
the flag set. The env's own mask moves to ``info["env_action_mask"]``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from torchrl_fl.constraint import Constraint, ConstraintError
from torchrl_fl.gym._core import ConstraintCore, _count_nonzero

__all__ = ["AUGMENT_MODES", "ConstraintWrapper", "augmented_space", "one_hot_states"]

#: Accepted values of ``augment``: the DFA states in the observation, or not.
AUGMENT_MODES: tuple[str | None, ...] = (None, "dict", "box")


def discrete_actions(space: Any, who: str) -> spaces.Discrete:
    """``space`` if it is a ``gymnasium.spaces.Discrete``, else a :class:`ConstraintError`."""
    if not isinstance(space, spaces.Discrete):
        raise ConstraintError(
            f"{who}: the env's action space is {space!r}; expected a gymnasium.spaces.Discrete "
            "space (constraints mask discrete actions)."
        )
    return space


def augmented_space(observation_space: spaces.Space, num_states: Sequence[int],
                    augment: str | None) -> spaces.Space:
    """The observation space with the DFA states added as ``augment`` says.

    Args:
        observation_space: The env's observation space.
        num_states: Each constraint's number of DFA states.
        augment: ``None`` (the space itself), ``"dict"`` (a ``Dict`` of the
            ``"observation"`` and the ``"constraints"`` states as a
            ``MultiDiscrete``) or ``"box"`` (a flat ``Box``: the observation,
            flattened, then the one-hot of each constraint's state).

    Returns:
        The space the wrapper's observations are in.

    Raises:
        ConstraintError: If ``augment`` is unknown, or ``"box"`` is asked of a
            non-``Box`` observation space.

    Example:
        >>> augmented_space(spaces.Box(-1.0, 1.0, (2,)), [3, 2], "box")
        Box(..., (7,), float32)
    """
    if augment not in AUGMENT_MODES:
        raise ConstraintError(f"augment must be one of {AUGMENT_MODES}, got {augment!r}.")
    if augment is None:
        return observation_space
    if augment == "dict":
        return spaces.Dict({"observation": observation_space,
                            "constraints": spaces.MultiDiscrete(list(num_states))})
    if not isinstance(observation_space, spaces.Box):
        raise ConstraintError(
            f"augment='box' concatenates the observation with the DFA states' one-hot, so it "
            f"needs a Box observation space; got {observation_space!r}. Use augment='dict'."
        )
    dtype = np.float64 if observation_space.dtype == np.float64 else np.float32
    total = int(sum(num_states))
    low = np.concatenate([observation_space.low.reshape(-1).astype(dtype),
                          np.zeros(total, dtype=dtype)])
    high = np.concatenate([observation_space.high.reshape(-1).astype(dtype),
                           np.ones(total, dtype=dtype)])
    return spaces.Box(low, high, dtype=dtype)


def one_hot_states(states: np.ndarray, num_states: Sequence[int], dtype: Any) -> np.ndarray:
    """The one-hot of each constraint's state, concatenated: ``[..., sum(num_states)]``.

    Example:
        >>> one_hot_states(np.array([2, 0]), [3, 2], np.float32).tolist()
        [0.0, 0.0, 1.0, 1.0, 0.0]
    """
    offsets = np.concatenate([[0], np.cumsum(num_states)[:-1]]).astype(np.int64)
    out = np.zeros((*states.shape[:-1], int(sum(num_states))), dtype=dtype)
    np.put_along_axis(out, states + offsets, 1, axis=-1)
    return out


_MASK_DTYPES = (np.dtype(np.int8), np.dtype(np.uint8), np.dtype(np.bool_))
_ZERO_ONE = frozenset((0, 1))  # True and False hash as 1 and 0


def env_mask_of(value: Any, shape: tuple[int, ...], who: str, where: str) -> np.ndarray:
    """An env's own ``action_mask`` as bool of ``shape``, checked: 0/1 (or bool) entries.

    Args:
        value: What the env gave (Gymnasium's ``info["action_mask"]`` is int8).
        shape: ``(n,)`` for one env, ``(B, n)`` for a batch.
        who: The wrapper, for the error message.
        where: Where the mask was read (``"reset"``, ``"step 12"``), for the message.

    Raises:
        ConstraintError: If the mask has another shape, or entries other than 0
            and 1 (or bool).

    Example:
        >>> env_mask_of(np.array([1, 0, 1], dtype=np.int8), (3,), "w", "reset").tolist()
        [True, False, True]
    """
    array = np.asarray(value)
    if array.dtype == np.bool_ and array.shape == shape:
        return array
    if array.dtype.itemsize == 1 and array.dtype.kind in "iu" and array.shape == shape \
            and not _count_nonzero(array.view(np.uint8) > 1):  # Gymnasium's int8 masks
        return array.view(np.bool_)  # 0/1 bytes are False/True
    if array.shape != shape or array.dtype.kind not in "iu" \
            or _count_nonzero((array != 0) & (array != 1)):
        raise ConstraintError(
            f"{who}: at {where}, the env's own info['action_mask'] is {_shown(array)}; "
            f"expected a 0/1 (or bool) array of shape {shape}, the env's legal actions."
        )
    return array != 0


def _shown(array: np.ndarray) -> str:
    text = np.array2string(array, threshold=20)
    return f"{text} ({array.dtype}, shape {array.shape})"


class ConstraintWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Monitor, mask and (optionally) shape a Discrete env's actions with constraints.

    Args:
        env: A ``gymnasium.Env`` with a ``Discrete`` action space.
        constraints: A :class:`~torchrl_fl.Constraint` or a sequence of them,
            over ``env``'s actions (one symbol per action index), action-only
            or state-conditioned.
        labeling: For state-conditioned constraints, the labeling function
            ``labeling(observation) -> Mapping[str, bool]`` of the env's
            observation (the propositions the constraints read, each a bool).
        lookahead: Mask the actions into dead ends of the constraints' product
            too (default), not only those that violate at once.
        shaping: Add each violated constraint's penalty to the reward (default;
            constraints have ``penalty=0.0`` unless given one, which changes
            nothing). ``False`` leaves the env's reward as it is.
        augment: ``None``, ``"dict"`` or ``"box"``: put the DFA states in the
            observation (see :func:`augmented_space`), declared in
            ``observation_space``.

    Raises:
        ConstraintError: Before any step: if the action space is not
            ``Discrete``, the constraints' alphabet has another number of
            actions, ``augment`` is unknown (or ``"box"`` over a non-``Box``
            space), the labeling is missing or returns wrong names or types; at
            reset or a step, if the env's own ``info["action_mask"]`` is not a
            0/1 array ``[n]``; at a step, if the action is not an integer
            action of the space.

    Example:
        >>> import gymnasium as gym
        >>> from torchrl_fl import Constraint
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"], penalty=-1.0)
        >>> env = ConstraintWrapper(gym.make("CartPole-v1"), c)
        >>> _, info = env.reset(seed=0)
        >>> _, reward, _, _, info = env.step(0)
        >>> info["action_mask"].tolist(), env.action_masks().tolist()
        ([0, 1], [False, True])
        >>> _, reward, _, _, info = env.step(0)      # l l despite the mask: a violation
        >>> reward, info["cost"], info["constraints"]["no-ll"]
        (0.0, 1.0, {'violation': True, 'violations': 1, 'state': 0})
    """

    def __init__(
        self,
        env: gym.Env,
        constraints: Constraint | Sequence[Constraint],
        *,
        labeling: Callable[[Any], Mapping[str, bool]] | None = None,
        lookahead: bool = True,
        shaping: bool = True,
        augment: str | None = None,
    ) -> None:
        space = discrete_actions(env.action_space, type(self).__name__)
        gym.utils.RecordConstructorArgs.__init__(
            self, constraints=constraints, labeling=labeling, lookahead=lookahead,
            shaping=shaping, augment=augment)
        gym.Wrapper.__init__(self, env)
        self.core = ConstraintCore(constraints, int(space.n), lookahead=lookahead,
                                   labeling=labeling, batch_size=1, batched=False)
        self.shaping = bool(shaping)
        self.augment = augment
        self.observation_space = augmented_space(env.observation_space, self.core.num_states,
                                                 augment)
        self._first = int(space.start)
        self._mask = np.ones(int(space.n), dtype=bool)
        self._fallback = False
        self._steps = 0  # steps since the reset, for the messages about the env's mask

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """The constraints, in the order of ``info["constraints"]``."""
        return self.core.constraints

    def action_masks(self) -> np.ndarray:
        """The actions allowed next, bool ``[n]`` (what sb3-contrib's ``MaskablePPO`` reads)."""
        return self._mask.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env and every DFA; the ``info`` holds the mask of the first action."""
        observation, info = self.env.reset(seed=seed, options=options)
        self.core.reset(minterm=self._labels(observation))
        self._steps = 0
        info = dict(info)
        self._report(info, [False] * len(self.core.names), 0.0)
        return self._observation(observation), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env and the DFAs; ``info`` reports the violations and the next mask."""
        index = self._index(action)
        observation, reward, terminated, truncated, info = self.env.step(action)
        labels = self._labels(observation)
        violations, cost, penalty, terminate = self.core.step_one(
            index, None if labels is None else int(labels[0]))
        if self.shaping and penalty:
            reward = reward + penalty
        if terminate:
            terminated = True
        self._steps += 1
        info = dict(info)
        self._report(info, violations, cost)
        return self._observation(observation), reward, terminated, truncated, info

    def _labels(self, observation: Any) -> np.ndarray | None:
        """The minterm of the observation's labels (``None`` for action-only constraints)."""
        return self.core.labels_of(observation) if self.core.propositions else None

    def _index(self, action: Any) -> int:
        """The action's index in ``[0, n)``, checked before the env sees it."""
        if type(action) is int or isinstance(action, np.integer):
            value = int(action)
        else:
            array = np.asarray(action)
            if array.shape != () or array.dtype.kind not in "iu":
                raise ConstraintError(
                    f"{type(self).__name__}: the action {action!r} is not an integer action of "
                    f"{self.env.action_space!r}; expected one int in "
                    f"[{self._first}, {self._first + self.core.num_actions})."
                )
            value = int(array)
        index = value - self._first
        if not 0 <= index < self.core.num_actions:
            raise ConstraintError(
                f"{type(self).__name__}: the action {value} is out of range; expected an "
                f"action of {self.env.action_space!r}, in "
                f"[{self._first}, {self._first + self.core.num_actions})."
            )
        return index

    def _report(self, info: dict[str, Any], violations: list[bool], cost: float) -> None:
        if "action_mask" in info:  # the env's own legal actions: ANDed in, kept aside
            value = info["action_mask"]
            legal = value.tolist() if type(value) is np.ndarray \
                and value.shape == self._mask.shape and value.dtype in _MASK_DTYPES else None
            if legal is None or not _ZERO_ONE.issuperset(legal):
                where = f"step {self._steps} after the reset" if self._steps else "reset"
                legal = env_mask_of(value, self._mask.shape, type(self).__name__,
                                    where).tolist()
            info["env_action_mask"] = value
            mask, self._fallback = self.core.mask_one_within(legal)
            self._mask = np.array(mask)
        else:
            self._mask, self._fallback = self.core.mask_one()
        info["action_mask"] = self._mask.astype(np.int8)
        info["action_mask_fallback"] = self._fallback
        info["cost"] = cost
        states, counts = self.core.states[0].tolist(), self.core.counts[0].tolist()
        info["constraints"] = {
            name: {"violation": violation, "violations": count, "state": state}
            for name, violation, count, state in zip(self.core.names, violations, counts, states,
                                                      strict=True)
        }

    def _observation(self, observation: Any) -> Any:
        if self.augment is None:
            return observation
        states = self.core.states[0].copy()
        if self.augment == "dict":
            return {"observation": observation, "constraints": states}
        dtype = self.observation_space.dtype
        flat = np.asarray(observation, dtype=dtype).reshape(-1)
        return np.concatenate([flat, one_hot_states(states, self.core.num_states, dtype)])
