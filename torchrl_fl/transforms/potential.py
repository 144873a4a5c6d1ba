"""Potential-based dense shaping over DFA states (Ng, Harada and Russell, 1999).

:class:`PotentialShaping` adds ``F = gamma * Phi(q') - Phi(q)`` to the reward
of every step, where ``q`` and ``q'`` are the DFA states before and after the
step (summed over constraints: ``Phi(q) = sum_i Phi_i(q_i)``). Over an episode
the discounted sum of ``F`` telescopes to ``gamma^T * Phi(q_T) - Phi(q_0)``,
a quantity no action choice after the first can change, so the optimal
policies of the shaped and unshaped problems are the same, while the agent gets
a signal at every step rather than only at a violation.

**Episode ends.** The state after a terminal step is absorbing, with potential
0: on a step with ``terminated=True`` the term is ``F = -Phi(q)`` (Ng et al.'s
condition). A truncated step (``truncated`` without ``terminated``)
bootstraps, so it keeps ``gamma * Phi(q')``. A reset adds nothing. In the
monitor's ``"partial"`` mode the state after a violation is the start state,
and ``Phi(q')`` is its potential.

**Potentials.**

- ``"distance"``: ``Phi(q) = scale * gamma_h ** d(q)``, where ``d(q)`` is the
  length of the shortest word from ``q`` to a violation on the DFA
  (:meth:`~torchrl_fl.automata.DFA.distance_to_violation`; 0 where no
  violation can be reached): the discounted penalty of the quickest way to
  violate. With ``scale < 0`` (a penalty), states close to a violation have
  the lowest potential, so moving toward one is penalized at once. For a
  state-conditioned constraint ``d(q)`` is the same shortest word over step
  symbols (:meth:`~torchrl_fl.automata.LabeledDFA.distance_to_violation`):
  the labels count as the worst the declarations allow, each step's labels
  chosen with its action to reach a violation soonest. It is not the number
  of steps the agent can *guarantee* before a violation (the best actions
  against the worst labels): on action-only constraints that number is
  infinite in every safe state, so it would change their potential to 0 on
  every safe state; the quickest violation is the one distance both kinds
  share.
- ``"learned"``: ``Phi(q) = scale * h(q)`` with ``h(q)`` an online estimate
  of ``E[gamma_h ** (steps to the next violation)]`` from ``q`` under the
  policy that acts (0 if it never violates): the discounted form of the
  expected steps to violation, whose reading in steps is
  ``log h / log gamma_h`` (:attr:`PotentialShaping.expected_steps`). Each step
  moves ``h(q)`` toward its TD target (``gamma_h`` on a violating step, 0 on a
  terminal step without one, else ``gamma_h * h(q')``) with step size ``lr``, averaged
  over the rows of a batch in the same state. ``F`` is computed with the
  table before the step's update; because the table changes, the telescoping
  is exact only for a fixed table (:meth:`freeze` stops the updates). Put the
  transform outside a batched env for one table over every env (inside a
  ``ParallelEnv`` each worker learns its own).
- A table per constraint (a sequence of ``[Q_i]`` values): fixed potentials.

Place it after the constraints' :class:`~torchrl_fl.ConstraintMonitor` (it
reads their states in ``next``) and, like the penalty, after reward clipping
if the shaping should not be clipped.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_fl.constraint import Constraint, ConstraintError

__all__ = ["POTENTIALS", "PotentialShaping"]

#: The named potentials of :class:`PotentialShaping`.
POTENTIALS: tuple[str, ...] = ("distance", "learned")


def _distance_table(c: Constraint, gamma_h: float) -> torch.Tensor:
    """``gamma_h ** d(q)`` per DFA state (0 where no violation can be reached)."""
    d = torch.as_tensor(c.dfa.distance_to_violation(), dtype=torch.float64)
    return torch.where(d < 0, 0.0, gamma_h ** d).to(torch.float32)


class PotentialShaping(Transform):
    """Adds ``gamma * Phi(q') - Phi(q)`` over DFA states to the reward (see the module docstring).

    Args:
        constraints: One constraint or several (their monitors must come first).
        potential: ``"distance"``, ``"learned"``, or one sequence of per-state
            potentials per constraint.
        gamma: The discount of the agent that learns on the shaped reward
            (policy invariance needs the agent's own gamma).
        scale: Multiplies the named potentials (negative: a penalty; ignored
            for tables).
        gamma_h: The discount of the distance and of the learned estimate.
        lr: The learned estimate's step size.
        reward_key: The reward the shaping is added to.
        shaping_key: If given, also write ``F`` there, float ``[*B, 1]`` (0 at
            a reset).
        terminated_key: The terminal flag (``F = -Phi(q)`` where it is set).

    Raises:
        ConstraintError: If the potential is unknown or a table does not fit
            its constraint, or ``gamma``/``gamma_h``/``lr`` is out of range.

    Example:
        >>> from torchrl_fl import Constraint
        >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
        >>> shaping = PotentialShaping(c, "distance", gamma=0.99, scale=-1.0)
        >>> [round(v, 3) for v in shaping.potential_table(0).tolist()]  # start, after l, after ll
        [-0.81, -0.9, -0.9]
    """

    def __init__(
        self,
        constraints: Constraint | Sequence[Constraint],
        potential: str | Sequence[Sequence[float]] = "distance",
        *,
        gamma: float = 0.99,
        scale: float = -1.0,
        gamma_h: float = 0.9,
        lr: float = 0.01,
        reward_key: NestedKey = "reward",
        shaping_key: NestedKey | None = None,
        terminated_key: NestedKey = "terminated",
    ) -> None:
        if isinstance(constraints, Constraint):
            constraints = [constraints]
        constraints = list(constraints)
        if not constraints or not all(isinstance(c, Constraint) for c in constraints):
            raise ConstraintError(f"PotentialShaping needs one or more Constraints, got "
                                  f"{constraints!r}.")
        for name, value, low_open in (("gamma", gamma, False), ("gamma_h", gamma_h, True),
                                      ("lr", lr, True)):
            if not (isinstance(value, (int, float)) and (value > 0 if low_open else value >= 0)
                    and value <= 1):
                raise ConstraintError(f"PotentialShaping: {name}={value!r} must be in "
                                      f"{'(0' if low_open else '[0'}, 1].")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale)):
            raise ConstraintError(f"PotentialShaping: scale={scale!r} must be a finite number.")
        super().__init__(in_keys=[], out_keys=[])
        self.constraints = tuple(constraints)
        self.gamma, self.gamma_h, self.lr, self.scale = (float(gamma), float(gamma_h),
                                                         float(lr), float(scale))
        self.reward_key, self.shaping_key = reward_key, shaping_key
        self.terminated_key = terminated_key
        self.learned = potential == "learned"
        self.frozen = False
        if isinstance(potential, str):
            if potential not in POTENTIALS:
                raise ConstraintError(f"PotentialShaping: potential={potential!r} is not one of "
                                      f"{POTENTIALS} (or a table per constraint).")
            if potential == "distance":
                tables = [_distance_table(c, self.gamma_h) for c in constraints]
            else:
                tables = [torch.zeros(c.num_states) for c in constraints]
            self.potential_name = potential
        else:
            tables = [torch.as_tensor(t, dtype=torch.float32).reshape(-1) for t in potential]
            if len(tables) != len(constraints):
                raise ConstraintError(f"PotentialShaping: {len(tables)} potential table(s) for "
                                      f"{len(constraints)} constraint(s).")
            for c, t in zip(constraints, tables, strict=True):
                if t.numel() != c.num_states or not bool(t.isfinite().all()):
                    raise ConstraintError(
                        f"PotentialShaping: the potential of {c.name!r} has {t.numel()} values; "
                        f"expected {c.num_states} finite numbers (one per DFA state).")
            self.scale = 1.0
            self.potential_name = "table"
        sizes = [c.num_states for c in constraints]
        self.register_buffer("_table", torch.cat(tables))
        self.register_buffer("_offsets", torch.tensor([sum(sizes[:i]) for i in range(len(sizes))],
                                                      dtype=torch.long))
        self.state_keys = [c.state_key for c in constraints]
        self.violation_keys = [c.violation_key for c in constraints]

    # ----------------------------------------------------------------- tables
    def potential_table(self, index: int = 0) -> torch.Tensor:
        """``Phi_i`` per DFA state of constraint ``index`` (a copy)."""
        start = int(self._offsets[index])
        return self.scale * self._table[start:start + self.constraints[index].num_states].clone()

    @property
    def expected_steps(self) -> list[torch.Tensor]:
        """Per constraint, ``log h / log gamma_h`` per state (``inf`` where ``h`` is 0)."""
        out = []
        for i in range(len(self.constraints)):
            h = self.potential_table(i) / self.scale if self.scale else self.potential_table(i)
            out.append(torch.log(h.clamp_min(0)) / math.log(self.gamma_h))
        return out

    def freeze(self) -> PotentialShaping:
        """Stop updating a learned potential (the telescoping is then exact)."""
        self.frozen = True
        return self

    def _states(self, tensordict: TensorDictBase, where: str) -> torch.Tensor:
        rows = []
        for key in self.state_keys:
            state = tensordict.get(key, None)
            if state is None:
                raise ConstraintError(
                    f"PotentialShaping: the DFA state {key!r} is missing from the {where}; put "
                    f"the ConstraintMonitor of {key[1]!r} before PotentialShaping.")
            rows.append(state.reshape(-1).long())
        return torch.stack(rows, -1) + self._offsets  # [N, n] rows of the flat table

    def _phi(self, rows: torch.Tensor) -> torch.Tensor:
        return self.scale * self._table.index_select(0, rows.reshape(-1)).view(rows.shape).sum(-1)

    # ------------------------------------------------------------------ env
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        if self.shaping_key is not None:
            reward = self.parent.full_reward_spec[self.reward_key] if self.parent else None
            dtype = reward.dtype if reward is not None else torch.float32
            tensordict_reset.set(self.shaping_key, torch.zeros(
                (*tensordict_reset.batch_size, 1), dtype=dtype, device=tensordict_reset.device))
        return tensordict_reset

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):  # noqa: D102
        return self._reset(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        before = self._states(tensordict, "step's input")
        after = self._states(next_tensordict, "step's output ('next')")
        reward = next_tensordict.get(self.reward_key)
        terminated = next_tensordict.get(self.terminated_key, None)
        live = (torch.ones(before.shape[0], dtype=torch.bool, device=before.device)
                if terminated is None else ~terminated.reshape(-1))
        phi_after = self._phi(after)
        shaping = torch.where(live, self.gamma * phi_after, 0.0) - self._phi(before)
        shaping = shaping.to(reward.dtype).reshape(reward.shape)
        next_tensordict.set(self.reward_key, reward + shaping)
        if self.shaping_key is not None:
            next_tensordict.set(self.shaping_key, shaping)
        if self.learned and not self.frozen:
            self._learn(before, after, next_tensordict, live)
        return next_tensordict

    @torch.no_grad()
    def _learn(self, before, after, next_tensordict, live) -> None:
        for i, key in enumerate(self.violation_keys):
            violation = next_tensordict.get(key, None)
            if violation is None:
                raise ConstraintError(f"PotentialShaping: the violation flag {key!r} is missing; "
                                      "put its ConstraintMonitor first.")
            violation = violation.reshape(-1)
            target = self.gamma_h * torch.where(violation, 1.0, torch.where(
                live, self._table.index_select(0, after[:, i]), 0.0))
            rows = before[:, i]
            sums = torch.zeros_like(self._table).index_add_(0, rows, target)
            counts = torch.zeros_like(self._table).index_add_(0, rows, torch.ones_like(target))
            seen = counts > 0
            mean = sums / counts.clamp_min(1)
            self._table.add_(torch.where(seen, self.lr * (mean - self._table), 0.0))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Declares ``shaping_key`` when it is written."""
        if self.shaping_key is not None:
            observation_spec[self.shaping_key] = Unbounded(
                shape=(*observation_spec.shape, 1), dtype=torch.float32,
                device=observation_spec.device)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Not supported: the shaping runs inside an env's step."""
        raise ConstraintError("PotentialShaping only runs inside an env (its step); it cannot be "
                              "applied to stored data.")

    def __repr__(self) -> str:
        names = [c.name for c in self.constraints]
        return (f"{type(self).__name__}(constraints={names}, potential={self.potential_name!r}, "
                f"gamma={self.gamma})")
