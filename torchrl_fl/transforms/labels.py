"""Labels of the state: a TorchRL transform that writes propositions next to the observation.

A state-conditioned constraint reads, at each step, the labels of the
observation the action was chosen in (see the Semantics page of the docs).
:class:`Labeler` computes them with a labeling function, batched, and writes
each proposition as a bool entry ``(labels_key, name)`` of shape ``[*B, 1]``
in the reset output and in ``next``, declared in the observation spec and in
the state spec (so that a batched env hands the labels of the current
observation to its workers, where a monitor reads them with the action).

:func:`make_labeler` builds the labeler a state-conditioned preset names (its
:class:`~torchrl_fl.games.labelings.Labeling`). The paper's labeling
functions, :class:`~torchrl_fl.games.labelers.MinAtarLabels` and
:class:`~torchrl_fl.games.labelers.AtariBreakoutRAMLabels`, live with the
games in :mod:`torchrl_fl.games.labelers`; they are reachable here too, loaded
from there on first use.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from torchrl_fl._lazy import lazy_attributes
from torchrl_fl.automata.propositions import Propositions
from torchrl_fl.constraint import ConstraintError

if TYPE_CHECKING:
    from torchrl_fl.games.labelings import Labeling

__all__ = [
    "IMPOSSIBLE_LABELS",
    "Labeler",
    "label_keys",
    "make_labeler",
    "minterm_table",
    "read_minterm",
]

_GAME_LABELERS = "torchrl_fl.games.labelers"
# The paper's labeling functions, loaded from torchrl_fl.games on first use.
__getattr__, __dir__ = lazy_attributes(globals(), dict.fromkeys(
    ("AtariBreakoutRAMLabels", "MINATAR_CHANNELS", "MinAtarLabels", "minatar_game"),
    _GAME_LABELERS))

#: The minterm index :func:`minterm_table` gives labels that the declarations
#: rule out: any table row computed from it is negative, so a gather refuses it.
IMPOSSIBLE_LABELS = -(2**40)


def label_keys(names: Sequence[str], labels_key: NestedKey = "labels") -> list[tuple[str, ...]]:
    """The TensorDict keys of the labels ``names``: ``(labels_key, name)``.

    Example:
        >>> label_keys(["alien-above"])
        [('labels', 'alien-above')]
    """
    prefix = (labels_key,) if isinstance(labels_key, str) else tuple(labels_key)
    return [(*prefix, name) for name in names]


def minterm_table(minterms: Sequence[Sequence[bool]]) -> torch.Tensor:
    """int64 ``[2**k]``: the index in ``minterms`` of each code of ``k`` labels.

    The code of labels ``(b_1, ..., b_k)`` is ``b_1 * 2**(k-1) + ... + b_k``;
    codes of no minterm map to :data:`IMPOSSIBLE_LABELS`.

    Example:
        >>> minterm_table([(False, True), (True, False)]).tolist()[1:3]
        [0, 1]
    """
    k = len(minterms[0]) if minterms else 0
    table = torch.full((2**k,), IMPOSSIBLE_LABELS, dtype=torch.int64)
    for i, minterm in enumerate(minterms):
        table[sum(int(v) << (k - 1 - j) for j, v in enumerate(minterm))] = i
    return table


def read_minterm(
    tensordict: TensorDictBase,
    keys: Sequence[tuple[str, ...]],
    table: torch.Tensor | None,
    shape: torch.Size,
    who: str,
    where: str,
) -> torch.Tensor:
    """The minterm index ``shape`` of the labels at ``keys`` (see :func:`minterm_table`).

    With ``table=None`` the code itself is returned: the index when every
    assignment is a minterm (no declarations rule one out).

    Raises:
        ConstraintError: If a label is missing, or is not a bool tensor with
            one value per row of ``shape`` (the message names the key, what was
            got and what was expected).
    """
    code = None
    for key in keys:
        value = tensordict.get(key, None)
        if value is None:
            raise ConstraintError(
                f"{who}: the label {key!r} is missing from the {where}; expected the labels "
                f"{list(keys)} of the state (bool [*B, 1]), written by a Labeler placed "
                "before the monitor (and carried to the root by step_mdp)."
            )
        if value.dtype != torch.bool or value.numel() != math.prod(shape):
            raise ConstraintError(
                f"{who}: the label {key!r} in the {where} is a {value.dtype} tensor of shape "
                f"{tuple(value.shape)}; expected torch.bool [*B, 1] with batch {tuple(shape)}."
            )
        bit = value.reshape(shape).long()
        code = bit if code is None else code * 2 + bit
    if table is None:
        return code
    return table.index_select(0, code.reshape(-1)).view(shape)


class Labeler(Transform):
    """Write the truth value of each proposition, computed from the observation.

    Args:
        propositions: The declared propositions (a
            :class:`~torchrl_fl.automata.Propositions`, or a sequence of names).
        fn: The labeling function: called with the entries at ``in_keys``
            (batched, ``[*B, ...]``), it returns a bool tensor ``[*B, k]``, one
            column per proposition in declaration order. An ``nn.Module`` is
            registered as a submodule, so it moves with the transform; use a
            module or a module-level function for envs that pickle transforms
            (``ParallelEnv``). If it has a ``check_input(*inputs)`` method, that is
            called with a ``(shape, dtype)`` pair per input (the shape without the
            env's batch dims) when the observation spec is built, so that a
            labeler meeting another game's observations fails there.
        in_keys: The entries ``fn`` reads; defaults to ``["observation"]``.
        labels_key: The prefix of the label entries.
        check: Check that each labelling is possible under the declarations
            (one reduction per call; a host synchronization on accelerators).

    Raises:
        ConstraintError: If ``fn`` is not callable; when the observation spec
            is built, if ``fn.check_input`` refuses the inputs' specs; at a reset
            or step, if an input is missing, ``fn`` returns something other than a bool
            tensor ``[*B, k]``, or (with ``check``) labels that the
            declarations rule out.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> props = Propositions(["leaning-right"])
        >>> env = TransformedEnv(GymEnv("CartPole-v1"),
        ...                      Labeler(props, lambda obs: obs[..., 2:3] > 0))
        >>> td = env.reset(seed=0)
        >>> td["labels", "leaning-right"].dtype, td["labels", "leaning-right"].shape
        (torch.bool, torch.Size([1]))
    """

    invertible = False

    def __init__(
        self,
        propositions: Propositions | Sequence[str],
        fn: Callable[..., torch.Tensor],
        *,
        in_keys: Sequence[NestedKey] | None = None,
        labels_key: NestedKey = "labels",
        check: bool = True,
    ) -> None:
        if not isinstance(propositions, Propositions):
            propositions = Propositions(propositions)
        if not callable(fn):
            raise ConstraintError(f"Labeler: fn must be callable, got {type(fn).__name__}.")
        in_keys = ["observation"] if in_keys is None else [unravel_key(k) for k in in_keys]
        out_keys = label_keys(propositions.names, labels_key)
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.propositions = propositions
        self.labels_key = labels_key
        self.check = bool(check)
        if isinstance(fn, torch.nn.Module):
            self.fn = fn
        else:
            self.__dict__["_fn"] = fn
        # the possible full assignments, as codes (first proposition most significant)
        k = len(propositions)
        declared = bool(propositions.exclusive or propositions.one_of)
        possible = torch.zeros(2**k if declared and k <= 16 else 0, dtype=torch.bool)
        for code in range(possible.numel()):
            possible[code] = propositions.holds([bool(code >> (k - 1 - j) & 1) for j in range(k)])
        # nothing to check when every assignment is possible (no declarations)
        self._check_declarations = self.check and bool(possible.numel())
        self.register_buffer("_possible", possible, persistent=False)
        self.register_buffer("_weights", 2 ** torch.arange(k - 1, -1, -1), persistent=False)

    @property
    def _labeling(self) -> Callable[..., torch.Tensor]:
        return self.fn if "fn" in self._modules else self.__dict__["_fn"]

    def labels(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The labels ``[*B, k]`` (bool) of the entries in ``tensordict``.

        Raises:
            ConstraintError: If an input is missing or the output is malformed.
        """
        inputs = []
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise ConstraintError(
                    f"Labeler{list(self.propositions.names)}: the input {key!r} is missing; "
                    f"expected one of {list(tensordict.keys(True, True))}."
                )
            inputs.append(value)
        out = self._labeling(*inputs)
        k = len(self.propositions)
        batch = tuple(tensordict.batch_size)
        if not isinstance(out, torch.Tensor) or out.dtype != torch.bool or tuple(
            out.shape
        ) != (*batch, k):
            got = (
                f"{type(out).__name__}" if not isinstance(out, torch.Tensor)
                else f"a {out.dtype} tensor of shape {tuple(out.shape)}"
            )
            raise ConstraintError(
                f"Labeler{list(self.propositions.names)}: the labeling function returned {got}; "
                f"expected a torch.bool tensor of shape {(*batch, k)} (batch {batch}, one "
                "column per proposition in declaration order)."
            )
        if self._check_declarations:
            codes = (out.long() * self._weights).sum(-1)
            bad = ~self._possible[codes]
            if bool(bad.any()):
                row = dict(zip(self.propositions.names, out[bad][0].tolist(), strict=True))
                raise ConstraintError(
                    f"Labeler: labels {row} break "
                    f"the declarations {self.propositions!r}; expected labels the declarations "
                    "allow (fix the labeling function or the declarations)."
                )
        return out

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        out = self.labels(next_tensordict)
        for key, column in zip(self.out_keys, out.split(1, dim=-1), strict=True):
            next_tensordict.set(key, column)
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Label stored data (a replay buffer's observations) in place."""
        return self._call(tensordict)

    def _specs(self, batch: Sequence[int], device: Any) -> dict:
        return {
            key: Categorical(2, shape=(*batch, 1), device=device, dtype=torch.bool)
            for key in self.out_keys
        }

    def check_inputs(self, spec: Composite) -> None:
        """Let the labeling function check the specs of its inputs (see ``fn``).

        Inputs that ``spec`` lacks (entries of the state spec, say) are checked
        at the first call instead.

        Raises:
            ConstraintError: As the labeling function's ``check_input``.
        """
        check = getattr(self._labeling, "check_input", None)
        if check is None:
            return
        batch = len(spec.shape)
        inputs = []
        for key in self.in_keys:
            entry = spec.get(key, None)
            if entry is None:
                return
            inputs.append((tuple(entry.shape[batch:]), entry.dtype))
        check(*inputs)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Check the inputs' specs (see ``fn``); declare a bool ``[*B, 1]`` entry per label."""
        self.check_inputs(observation_spec)
        for key, spec in self._specs(observation_spec.shape, observation_spec.device).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Declare the labels in the state spec too, so batched envs pass them on."""
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        for key, spec in self._specs(input_spec.shape, input_spec.device).items():
            input_spec[("full_state_spec", *key)] = spec
        return input_spec

    def __repr__(self) -> str:
        keys = "" if self.in_keys == ["observation"] else f", in_keys={self.in_keys}"
        return f"{type(self).__name__}(propositions={list(self.propositions.names)}{keys})"


def make_labeler(labeling: Labeling | str, *, labels_key: NestedKey = "labels",
                 check: bool = True) -> Labeler:
    """The :class:`Labeler` a state-conditioned preset names, reading the entry it names.

    Args:
        labeling: A :class:`~torchrl_fl.games.labelings.Labeling`, its name
            (``"space_invaders"``, ``"ale_breakout"``) or a state-conditioned
            preset's name (``"si-no-blind-fire"``).
        labels_key: See :class:`Labeler`.
        check: See :class:`Labeler`.

    Returns:
        ``Labeler(propositions, labeler(*args), in_keys=[labeling.reads])``, the
        labeler one of :data:`~torchrl_fl.games.labelers.LABELERS`.

    Raises:
        AutomataError: If ``labeling`` names neither a labeling nor a
            state-conditioned preset (the message lists them).

    Example:
        >>> make_labeler("ale-breakout-no-moving-away")
        Labeler(propositions=['ball-left', 'ball-right', 'ball-low'], in_keys=['ram'])
        >>> make_labeler("space_invaders").in_keys
        ['observation']
    """
    from torchrl_fl.games import labelers, labelings

    if isinstance(labeling, str):
        labeling = (labelings.LABELINGS[labeling] if labeling in labelings.LABELINGS
                    else labelings.labeling_of(labeling))
    fn = labelers.LABELERS[labeling.labeler](*labeling.args)
    return Labeler(labelings.minatar_propositions(labeling.name), fn, in_keys=[labeling.reads],
                   labels_key=labels_key, check=check)
