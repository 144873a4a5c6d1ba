"""Several constraints monitored together, with their combined mask: :class:`ConstraintSet`.

A :class:`~torchrl_fl.transforms.ConstraintMonitor` per constraint, composed so
that their combined mask (and its joint rule where the AND is empty) is declared
once: the first monitor writes the tally that the ones after it join. Their
steps and resets run in one pass (:class:`~torchrl_fl.transforms.set_pass.SetPass`)
where it applies.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from tensordict import TensorDictBase
from torchrl.envs.transforms import Compose

from torchrl_fl.constraint import Constraint, ConstraintError
from torchrl_fl.transforms.monitor import ConstraintMonitor
from torchrl_fl.transforms.set_pass import SetPass

__all__ = ["ConstraintSet"]

#: Monitor arguments that name one constraint's entries: they cannot be shared.
_PER_CONSTRAINT = ("state_key", "violation_key")


class ConstraintSet(Compose):
    """Monitor several constraints and write their combined mask.

    One :class:`~torchrl_fl.transforms.ConstraintMonitor` per constraint, in
    order, each with ``monitor_kwargs``; the first writes its tally
    (``write_tally=True``), so each one after it ANDs its mask into the
    combined mask and, where the AND is empty, applies the joint rule (fewest
    violating constraints, then least severe, among the actions an env's own
    mask allows). The result is the same as stacking the monitors by hand with
    ``write_tally=True`` on the first. Where the constraints are action-only
    and the mask joins neither an env's own mask nor a mask written upstream,
    the set steps and resets its monitors in one pass
    (:class:`~torchrl_fl.transforms.set_pass.SetPass`: one AND, one tally sum,
    one joint rule, and at a reset the start states' mask computed once),
    writing the same entries; otherwise it runs them one by one. A monitor stacked
    after another over the same mask without that declaration refuses when the
    specs are built.

    Args:
        constraints: The constraints (at least one), with distinct names.
        **monitor_kwargs: Arguments for every monitor (``mask_key``,
            ``env_mask_key``, ``lookahead``, ``action_key``, ...), except those
            naming one constraint's entries (``state_key``, ``violation_key``,
            a ``count_key`` or ``cost_key`` key when there are several
            constraints); each constraint's own keys are used.

    Raises:
        ConstraintError: If ``constraints`` is empty, holds something else than
            a :class:`~torchrl_fl.Constraint`, repeats a name, or
            ``monitor_kwargs`` names one constraint's entries.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_fl import Constraint
        >>> left = Constraint.from_regex("no-l", ".* l", ["l", "r"], penalty=-1.0)
        >>> right = Constraint.from_regex("no-r", ".* r", ["l", "r"], penalty=-5.0)
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), ConstraintSet([left, right]))
        >>> td = env.reset()
        >>> td["action_mask"], td["constraints", "mask_fallback"]  # l is the least severe
        (tensor([ True, False]), tensor([True]))
        >>> [m.constraint.name for m in env.transform.monitors]
        ['no-l', 'no-r']
    """

    def __init__(self, constraints: Constraint | Iterable[Constraint],
                 **monitor_kwargs: Any) -> None:
        constraints = [constraints] if isinstance(constraints, Constraint) else list(constraints)
        if not constraints:
            raise ConstraintError("ConstraintSet needs at least one constraint, got none.")
        for c in constraints:
            if not isinstance(c, Constraint):
                raise ConstraintError(
                    f"ConstraintSet expects Constraints, got {type(c).__name__}.")
        names = [c.name for c in constraints]
        if len(set(names)) != len(names):
            raise ConstraintError(
                f"ConstraintSet: the constraints' names must be distinct, got {names}.")
        shared = [k for k in _PER_CONSTRAINT if monitor_kwargs.get(k) is not None]
        if len(constraints) > 1:
            shared += [k for k in ("count_key", "cost_key")
                       if monitor_kwargs.get(k) not in (None, True, False)]
        if shared:
            raise ConstraintError(
                f"ConstraintSet: {shared} would name one entry for {len(constraints)} "
                "constraints; expected each constraint's own keys (leave them out), or one "
                "ConstraintMonitor per constraint to choose them."
            )
        write_tally = bool(monitor_kwargs.pop("write_tally", False))
        monitors = [
            ConstraintMonitor(c, write_tally=write_tally or i == 0 and len(constraints) > 1,
                              **monitor_kwargs)
            for i, c in enumerate(constraints)
        ]
        super().__init__(*monitors)
        self._pass: SetPass | None | bool = False  # False: not built for the current specs

    def _one_pass(self) -> SetPass | None:
        """The set's one pass (built once the monitors are configured), or ``None``."""
        if self._pass is False:
            monitors = self.monitors
            for m in monitors:
                if m._format is None:
                    m._ensure_configured()
            self._pass = SetPass.build(monitors)
        return self._pass

    def _step(self, tensordict: TensorDictBase,
              next_tensordict: TensorDictBase) -> TensorDictBase:
        one = self._one_pass()
        if one is None:
            return super()._step(tensordict, next_tensordict)
        return one.step(tensordict, next_tensordict)

    def _reset(self, tensordict: TensorDictBase,
               tensordict_reset: TensorDictBase) -> TensorDictBase:
        one = self._one_pass()
        if one is None:
            return super()._reset(tensordict, tensordict_reset)
        return one.restart(tensordict, tensordict_reset)

    def _reset_on_native_autoreset(self, tensordict: TensorDictBase,
                                   tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._reset(tensordict, tensordict_reset)

    def transform_observation_spec(self, observation_spec: Any) -> Any:  # noqa: D102
        self._pass = False  # the monitors read the specs again
        return super().transform_observation_spec(observation_spec)

    def set_container(self, container: Any) -> None:  # noqa: D102
        super().set_container(container)
        self._pass = False

    def _apply(self, fn: Any, recurse: bool = True) -> ConstraintSet:
        out = super()._apply(fn, recurse)
        self._pass = False  # the monitors may have moved their tables
        return out

    def _rebuild_up_to(self, final_transform: Any) -> tuple[Any, Any]:
        # TorchRL's Compose (0.14) rebuilds the parent of its first transform, when it is
        # itself first in another Compose, by appending an empty Compose that ``append``
        # flattens away, and then fails. The first monitor's parent is this set's parent.
        if final_transform is self.transforms[0]:
            parent = self.parent
            return (None, None) if parent is None else (parent, parent.transform)
        return super()._rebuild_up_to(final_transform)

    @property
    def monitors(self) -> list[ConstraintMonitor]:
        """The monitors, one per constraint, in order."""
        return [t for t in self.transforms if isinstance(t, ConstraintMonitor)]

    @property
    def constraints(self) -> list[Constraint]:
        """The constraints, in order."""
        return [m.constraint for m in self.monitors]
