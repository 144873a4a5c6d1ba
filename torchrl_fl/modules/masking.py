"""The constraint mask for any actor: the enforcer's allowed actions, as a TensorDict module.

:class:`ConstraintMask` writes, for the current DFA states (and, for
state-conditioned constraints, the labels of the current observation), the mask the
:class:`~torchrl_fl.ConstraintEnforcer` chooses from: the product-lookahead
allowed actions by default, ANDed with an env's own mask if one is given, and,
where no action is allowed, the no-allowed rule
(:func:`~torchrl_fl.constraint.no_allowed_rule`: the actions that violate the
fewest constraints, then the least severe ones), with a flag. The
mask is never all False, so a masked distribution never has a NaN
log-probability. The tables and the rule are the enforcer's own: the module
holds a :class:`~torchrl_fl.ConstraintEnforcer`, reads the labels with its
:meth:`~torchrl_fl.ConstraintEnforcer.read_minterm` and calls its
:meth:`~torchrl_fl.ConstraintEnforcer.select`.

:func:`masked_actor` puts the mask in front of a ``ProbabilisticActor`` whose
distribution takes a mask (``MaskedCategorical`` or
``MaskedOneHotCategorical``) and reads it from the mask key. A collector stores
the mask in the rollout with the action, so the PPO and A2C losses, which call
the actor's ``get_dist`` on the stored batch, rebuild the distribution under the
mask the action was sampled with: given the masked actor, they recompute it from
the stored DFA states and labels (the same function of the same inputs); given
the inner actor, they read the stored mask.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModuleBase,
)
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.modules.distributions import MaskedCategorical, MaskedOneHotCategorical

from torchrl_fl.automata import ActionPartition
from torchrl_fl.constraint import Constraint, ConstraintError, MissingKeyError
from torchrl_fl.modules.enforcer import ConstraintEnforcer, _as_constraints, refuse_box_actions

__all__ = ["MASK_DISTRIBUTIONS", "ConstraintMask", "masked_actor"]

#: The distribution classes (and their subclasses) :func:`masked_actor` accepts.
MASK_DISTRIBUTIONS: tuple[type, ...] = (MaskedCategorical, MaskedOneHotCategorical)


class _NoValues(TensorDictModuleBase):
    """The enforcer's ``q_actor`` slot, never called: the mask module passes values itself."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [], ["action_value"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # pragma: no cover
        raise ConstraintError("ConstraintMask's enforcer computes masks only.")


class ConstraintMask(TensorDictModuleBase):
    """Writes the allowed actions for the current DFA states (the enforcer's mask and rule).

    Reads each constraint's ``("constraints", name, "state")`` (written by
    :class:`~torchrl_fl.ConstraintMonitor`), for state-conditioned constraints
    the labels of the current observation at ``(labels_key, name)`` (written
    by a :class:`~torchrl_fl.transforms.Labeler`), and the env's own mask at
    ``action_mask_key`` if given, and writes:

    - ``mask_key``: bool ``[*B, A]``, the allowed actions; where none is
      allowed, the no-allowed rule's candidates, so never all False;
    - ``no_allowed_key``: bool ``[*B, 1]``, where no action was allowed.

    Args:
        constraints: One :class:`~torchrl_fl.constraint.Constraint` or several,
            over one action alphabet.
        lookahead: As for :class:`~torchrl_fl.ConstraintEnforcer`: ``True``
            (dead ends masked, on the whole product: from a joint state where
            some action leads to a safe joint state, the mask holds exactly
            those actions), ``False`` (one step) or ``"per-constraint"``.
        mask_key: Where the mask is written. Its default is not the monitor's
            ``"action_mask"``, so an env's mask is never overwritten.
        no_allowed_key: Where the flag is written (``None`` to skip).
        action_mask_key: An env's own mask to AND with (``None``: none); an
            all-False row of it allows every action, as for the enforcer.
        check_states: Check that every DFA state is in range (one host
            synchronization per call).
        labels_key: As for :class:`~torchrl_fl.ConstraintEnforcer`: the
            prefix of the label entries ``(labels_key, name)`` of the current
            observation, read when some constraint is state-conditioned (the
            mask is then the product safety game's, for those labels).

    Raises:
        ConstraintError: If the constraints or ``lookahead`` are invalid.

    Example:
        >>> from tensordict import TensorDict
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> mask = ConstraintMask(c)
        >>> td = mask(TensorDict({("constraints", "no-ll", "state"): torch.tensor([0, 1])}, [2]))
        >>> td["constraints", "actor_mask"].tolist()
        [[True, True], [False, True]]
    """

    def __init__(
        self,
        constraints: Constraint | Sequence[Constraint],
        *,
        lookahead: bool | str = True,
        mask_key: NestedKey = ("constraints", "actor_mask"),
        no_allowed_key: NestedKey | None = ("constraints", "actor_no_allowed"),
        action_mask_key: NestedKey | None = None,
        check_states: bool = True,
        labels_key: NestedKey = "labels",
    ) -> None:
        constraints = _as_constraints(constraints)
        super().__init__()
        num_actions = constraints[0].alphabet.num_actions
        self.enforcer = ConstraintEnforcer(
            _NoValues(), constraints, lookahead=lookahead, spec=Categorical(num_actions),
            action_mask_key=action_mask_key, check_states=check_states,
            mask_key=None, intervention_key=None, no_allowed_key=None, labels_key=labels_key)
        self.num_actions = num_actions
        self.mask_key, self.no_allowed_key = mask_key, no_allowed_key
        self.action_mask_key = action_mask_key
        self.state_keys = list(self.enforcer.state_keys)
        self.label_keys = self.enforcer.label_keys
        self.in_keys = (self.state_keys + ([] if action_mask_key is None else [action_mask_key])
                        + self.label_keys)
        self.out_keys = [mask_key] + ([] if no_allowed_key is None else [no_allowed_key])

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        """The constraints, in joint-index order."""
        return self.enforcer.constraints

    @property
    def num_no_allowed(self) -> int:
        """Rows processed with no allowed action, over every call (a host read)."""
        return self.enforcer.num_no_allowed

    def masks(
        self,
        states: torch.Tensor,
        action_mask: torch.Tensor | None = None,
        minterm: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The mask and the no-allowed flag on plain tensors.

        Args:
            states: The DFA states ``[N, n]``, one column per constraint.
            action_mask: The env's allowed actions, bool ``[N, A]`` (``None``: all).
            minterm: For state-conditioned constraints, the minterm index ``[N]``
                of the current labels (see
                :meth:`ConstraintEnforcer.read_minterm
                <torchrl_fl.ConstraintEnforcer.read_minterm>`).

        Returns:
            ``(mask [N, A], no_allowed [N])``.
        """
        mask, no_allowed = self.enforcer.allowed(states, action_mask, minterm)
        self.enforcer.count_no_allowed(no_allowed)
        return mask, no_allowed

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the mask (and flag) for the DFA states in ``tensordict``.

        Raises:
            MissingKeyError: If a DFA state or the env's mask is missing.
            ConstraintError: If a DFA state is out of range, the env's mask
                has the wrong shape, or a label is missing, malformed or ruled
                out by the declarations.
        """
        states = []
        for key in self.state_keys:
            state = tensordict.get(key, None)
            if state is None:
                raise MissingKeyError(
                    f"ConstraintMask: DFA state {key!r} not found; wrap the env in a "
                    f"ConstraintMonitor for constraint {key[1]!r}."
                )
            states.append(state)
        batch = states[0].shape
        num = batch.numel()
        stacked = torch.stack([s.reshape(num) for s in states], -1)
        env_mask = None
        if self.action_mask_key is not None:
            env_mask = self.enforcer.read_action_mask(tensordict, num, self.num_actions)
        minterm = None
        if self.label_keys:
            minterm = self.enforcer.read_minterm(tensordict, stacked.shape[:1], stacked.device)
        mask, no_allowed = self.masks(stacked, env_mask, minterm)
        tensordict.set(self.mask_key, mask.reshape(*batch, self.num_actions))
        if self.no_allowed_key is not None:
            tensordict.set(self.no_allowed_key, no_allowed.reshape(*batch, 1))
        return tensordict


def masked_actor(
    actor: ProbabilisticTensorDictSequential,
    constraints: Constraint | Sequence[Constraint],
    **mask_kwargs,
) -> ProbabilisticTensorDictSequential:
    """``actor`` with a :class:`ConstraintMask` in front: it samples only allowed actions.

    ``actor`` must be a ``ProbabilisticActor`` (or another probabilistic
    TensorDict sequence) whose distribution takes a mask (a subclass of one of
    :data:`MASK_DISTRIBUTIONS`) and whose ``mask`` input reads the mask key,
    e.g. ``ProbabilisticActor(logits_module, in_keys={"logits": "logits",
    "mask": ("constraints", "actor_mask")}, distribution_class=MaskedCategorical,
    ...)``.

    Args:
        actor: The probabilistic actor.
        constraints: The constraints whose mask the actor samples under.
        **mask_kwargs: :class:`ConstraintMask` arguments (``mask_key`` must be
            the key ``actor`` reads its mask from).

    Returns:
        ``ProbabilisticTensorDictSequential(mask, *actor's modules)``: its
        ``get_dist`` (what ``ClipPPOLoss`` and ``A2CLoss`` call) and its forward
        both mask. It shares ``actor``'s parameters.

    Raises:
        ConstraintError: If ``actor`` is not probabilistic, its distribution
            cannot take a mask, or it does not read the mask from ``mask_key``.

    Example:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> logits = TensorDictModule(torch.nn.Linear(1, 2), ["obs"], ["logits"])
        >>> actor = ProbabilisticActor(logits, in_keys={"logits": "logits",
        ...     "mask": ("constraints", "actor_mask")}, distribution_class=MaskedCategorical)
        >>> policy = masked_actor(actor, c)
        >>> state = torch.ones(3, dtype=torch.long)  # after an l
        >>> td = TensorDict({"obs": torch.ones(3, 1), c.state_key: state}, [3])
        >>> policy(td)["action"].tolist()  # "l" (0) would be a second l
        [1, 1, 1]
    """
    mask = ConstraintMask(constraints, **mask_kwargs)
    if not isinstance(actor, ProbabilisticTensorDictSequential):
        raise ConstraintError(
            f"masked_actor needs a ProbabilisticActor (a ProbabilisticTensorDictSequential), "
            f"got {type(actor).__name__}."
        )
    head = actor.module[-1]
    if not isinstance(head, ProbabilisticTensorDictModule):  # pragma: no cover - tensordict rule
        raise ConstraintError(f"The actor's last module is {type(head).__name__}, expected a "
                              "ProbabilisticTensorDictModule.")
    dist = head.distribution_class
    alphabet = mask.constraints[0].alphabet
    spec = getattr(actor, "spec", None)
    if isinstance(spec, Composite):
        spec = spec.get(head.out_keys[0], None) if head.out_keys else None
    refuse_box_actions(alphabet, spec, "masked_actor")
    if isinstance(alphabet, ActionPartition) and not (
            isinstance(dist, type) and issubclass(dist, MASK_DISTRIBUTIONS)):
        raise ConstraintError(
            f"masked_actor: the constraints are over an ActionPartition of "
            f"{alphabet.num_cells} cells and the actor samples from "
            f"{getattr(dist, '__name__', dist)!r}, which takes no mask: a mask over cells "
            "cannot choose a continuous action. Expected a masked categorical over the "
            "cells; for Box actions use ActionProjection(constraints) outermost on the env "
            "(exact for any actor)."
        )
    if not (isinstance(dist, type) and issubclass(dist, MASK_DISTRIBUTIONS)):
        raise ConstraintError(
            f"The actor's distribution {getattr(dist, '__name__', dist)!r} cannot take a mask: "
            f"expected a subclass of {[d.__name__ for d in MASK_DISTRIBUTIONS]} (torchrl."
            "modules.distributions), reading the mask through its 'mask' input."
        )
    mask_in = dict(zip(head.dist_keys, head.in_keys, strict=True)).get("mask")
    if mask_in != mask.mask_key and (
            not isinstance(mask_in, tuple) or not isinstance(mask.mask_key, tuple)
            or tuple(mask_in) != tuple(mask.mask_key)):
        raise ConstraintError(
            f"The actor reads its mask from {mask_in!r} (its 'mask' input), but the mask is "
            f"written at {mask.mask_key!r}: give the actor in_keys={{..., 'mask': "
            f"{mask.mask_key!r}}} or ConstraintMask mask_key={mask_in!r}."
        )
    return ProbabilisticTensorDictSequential(mask, *actor.module)
