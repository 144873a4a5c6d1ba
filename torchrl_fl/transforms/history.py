"""The last k actions as an int observation (the paper's action-history augmentation).

Discrete actions are kept as their indices; Box actions as the cells of an
:class:`~torchrl_fl.automata.ActionPartition`.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from torchrl_fl.automata import ActionPartition
from torchrl_fl.constraint import ConstraintError
from torchrl_fl.transforms.actions import ActionFormat, BoxCellFormat, read_action_format

__all__ = ["ActionHistory"]


class ActionHistory(Transform):
    """Keep the last ``k`` actions of each env, oldest first, ``-1`` before the episode start.

    The history is int64 ``[*B, k]`` (slot ``k - 1`` is the latest action),
    declared in the observation and state specs and reset per env like
    ``StepCounter``. :class:`~torchrl_fl.modules.encoders.ActionHistoryEncoder`
    turns it into the paper's one-hot features. On a Box action space, give
    the ``partition`` whose cells the history keeps (a constraint's alphabet).

    Args:
        k: Number of actions kept (paper: 10).
        num_actions: Number of discrete actions (or of the partition's
            cells); ``None`` reads it from the env's action spec (or the
            partition), otherwise it must match it.
        action_key: Where the action is (one-hot or categorical).
        out_key: Where the history is written.
        wrap_negative_actions: Read a categorical action ``i`` in ``[-A, 0)`` as
            ``i + A`` (as :class:`~torchrl_fl.ConstraintMonitor` does); by
            default an action outside the env's actions is an error.
        partition: For a Box action space, the partition whose cell indices
            the history keeps; ``None`` for a discrete action space.

    Raises:
        ConstraintError: If ``k`` is not a positive int, ``partition`` is not
            an :class:`~torchrl_fl.automata.ActionPartition` or disagrees with
            ``num_actions``; when the specs are built, if the env's action space
            is not discrete (or, with ``partition``, not a Box the partition
            fits) or has another size; at a step, if an action is not one of
            the env's actions (a NaN or infinite Box action).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), ActionHistory(k=3))
        >>> td = env.reset()
        >>> td["action_history"]
        tensor([-1, -1, -1])
        >>> td = env.step_mdp(env.step(td.set("action", torch.tensor([0, 1]))))
        >>> td = env.step_mdp(env.step(td.set("action", torch.tensor([1, 0]))))
        >>> td["action_history"]
        tensor([-1,  1,  0])

        On Box actions, the history keeps the cells of a partition:

        >>> from torchrl_fl.automata import ActionPartition
        >>> sign = ActionPartition.sign(0, negative="m", positive="p")
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ActionHistory(k=2, partition=sign))
        >>> td = env.reset()
        >>> td = env.step_mdp(env.step(td.set("action", torch.tensor([0.0]))))
        >>> td = env.step_mdp(env.step(td.set("action", torch.tensor([-1.5]))))
        >>> td["action_history"]  # zero torque is in the positive cell (1)
        tensor([1, 0])
    """

    invertible = False

    def __init__(
        self,
        k: int = 10,
        num_actions: int | None = None,
        *,
        action_key: NestedKey = "action",
        out_key: NestedKey = "action_history",
        wrap_negative_actions: bool = False,
        partition: ActionPartition | None = None,
    ) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ConstraintError(f"k must be a positive int, got {k!r}.")
        if num_actions is not None and (
            isinstance(num_actions, bool) or not isinstance(num_actions, int) or num_actions < 1
        ):
            raise ConstraintError(
                f"num_actions must be a positive int or None, got {num_actions!r}."
            )
        if partition is not None:
            if not isinstance(partition, ActionPartition):
                raise ConstraintError(
                    f"partition must be an ActionPartition or None, got {partition!r}."
                )
            if num_actions is not None and num_actions != partition.num_cells:
                raise ConstraintError(
                    f"num_actions={num_actions} but the partition has {partition.num_cells} "
                    "cells; expected num_actions=None or the number of cells."
                )
            num_actions = partition.num_cells
        self.partition = partition
        self.k = k
        self.num_actions = num_actions
        self.action_key = unravel_key(action_key)
        self.out_key = unravel_key(out_key)
        self.wrap_negative_actions = bool(wrap_negative_actions)
        super().__init__(in_keys=[self.action_key], out_keys=[self.out_key])
        self._format: ActionFormat | BoxCellFormat | None = None

    def _configure(self, env: Any) -> None:
        self._format = read_action_format(env, self.action_key, self.num_actions, "ActionHistory",
                                          self.wrap_negative_actions, partition=self.partition)
        self.num_actions = self._format.num_actions

    def set_container(self, container: Any) -> None:  # noqa: D102
        super().set_container(container)
        self._format = None  # a new parent: read its specs again

    def _apply(self, fn: Any, recurse: bool = True) -> ActionHistory:
        out = super()._apply(fn, recurse)
        self._format = None
        return out

    def _spec(self, batch: Any, device: Any) -> Bounded:
        return Bounded(
            low=-1, high=self.num_actions - 1, shape=(*batch, self.k), device=device,
            dtype=torch.int64,
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Declare the history as an observation."""
        self._configure(self.parent)
        observation_spec[self.out_key] = self._spec(observation_spec.shape, observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Declare the history in the state spec, so batched envs carry it."""
        if self._format is None:
            self._configure(self.parent)
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        key = (self.out_key,) if isinstance(self.out_key, str) else self.out_key
        input_spec[("full_state_spec", *key)] = self._spec(input_spec.shape, input_spec.device)
        return input_spec

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        history = tensordict.get(self.out_key, None)
        reset = None if history is None else tensordict.get("_reset", None)
        if reset is None:
            history = torch.full(
                (*batch, self.k), -1, dtype=torch.int64, device=tensordict_reset.device
            )
        else:
            history = history.masked_fill(reset.reshape(*history.shape[:-1], 1), -1)
        tensordict_reset.set(self.out_key, history)
        return tensordict_reset

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._reset(tensordict, tensordict_reset)

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        if self._format is None:
            self._configure(self.parent)
        history = tensordict.get(self.out_key, None)
        action = tensordict.get(self.action_key, None)
        if history is None or action is None:
            missing = self.out_key if history is None else self.action_key
            raise ConstraintError(
                f"ActionHistory: {missing!r} is missing from the step's input; step from "
                "the output of env.reset() (or of step_mdp on the previous step)."
            )
        action = self._format.checked(action)
        next_tensordict.set(
            self.out_key, torch.cat([history[..., 1:], action.unsqueeze(-1)], -1)
        )
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Not supported: the history is stateful and runs inside an env."""
        raise ConstraintError(
            "ActionHistory only runs inside an env (its step and reset); it cannot be "
            "applied to stored data."
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(k={self.k}, out_key={self.out_key!r})"
