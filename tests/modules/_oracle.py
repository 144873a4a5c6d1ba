"""A brute-force oracle for masks over several constraints, written in plain Python.

It reads each constraint's DFA one step at a time through the automata's
public ``step``/``trace`` (no table, no product code of the library), solves
the product safety game by iterating its definition over the whole product,
and applies the no-allowed rule (fewest violating constraints, then least
total ``|penalty|``, among the actions the env's mask allows) as the
Semantics page states it.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

from torchrl_fl import Constraint

__all__ = ["BruteForceGame"]


class BruteForceGame:
    """The product safety game of ``constraints``, the environment picking the labels.

    Args:
        constraints: The constraints, in joint order (first most significant).
        labelings: Every labelling the environment may produce, as dicts from
            proposition name to bool (``[{}]``, the default, for action-only sets).
    """

    def __init__(self, constraints: Sequence[Constraint],
                 labelings: Sequence[Mapping[str, bool]] = ({},)) -> None:
        self.constraints = list(constraints)
        self.labelings = [dict(labels) for labels in labelings]
        self.num_actions = self.constraints[0].alphabet.num_actions
        self.states = list(itertools.product(*[range(c.num_states) for c in self.constraints]))
        self._next: dict = {}
        self.winning = self._solve()

    def step_one(self, c: Constraint, q: int, action: int, labels: Mapping[str, bool]) -> int:
        """The state of ``c`` after ``action`` under ``labels``, from ``q``."""
        symbol = c.alphabet.symbol_of(action)
        if c.is_state_conditioned:
            true = {name for name, value in labels.items() if value}
            return c.dfa.trace([(symbol, true)], state=q)[-1]
        return c.dfa.step(q, symbol)

    def step(self, joint: tuple[int, ...], action: int, labels: Mapping[str, bool]) -> tuple:
        """The joint state after ``action`` (before any reset)."""
        key = (joint, action, tuple(sorted(labels.items())))
        if key not in self._next:
            self._next[key] = tuple(self.step_one(c, q, action, labels)
                                    for c, q in zip(self.constraints, joint, strict=True))
        return self._next[key]

    def violating(self, joint: tuple[int, ...]) -> list[bool]:
        """Per constraint, whether its component of ``joint`` is accepting."""
        return [q in c.dfa.accepting for c, q in zip(self.constraints, joint, strict=True)]

    def _solve(self) -> set[tuple[int, ...]]:
        """Greatest fixed point: no component accepting, and for every labelling some action
        leads back into the set."""
        winning = {s for s in self.states if not any(self.violating(s))}
        changed = True
        while changed:
            changed = False
            for s in list(winning):
                for labels in self.labelings:
                    if not any(self.step(s, a, labels) in winning
                               for a in range(self.num_actions)):
                        winning.discard(s)
                        changed = True
                        break
        return winning

    def allowed(self, joint, labels, *, lookahead: bool = True) -> list[bool]:
        """The actions allowed before any fallback: into the winning set (or no violation)."""
        out = []
        for a in range(self.num_actions):
            nxt = self.step(joint, a, labels)
            out.append(nxt in self.winning if lookahead else not any(self.violating(nxt)))
        return out

    def mask(self, joint, labels=None, env_mask=None, *, lookahead: bool = True):
        """``(mask, no_allowed)``: the allowed actions the env allows, else the rule's."""
        labels = {} if labels is None else labels
        env = [True] * self.num_actions if env_mask is None or not any(env_mask) else list(env_mask)
        allowed = [ok and e for ok, e in zip(self.allowed(joint, labels, lookahead=lookahead),
                                             env, strict=True)]
        if any(allowed):
            return allowed, False
        cost = []
        for a in range(self.num_actions):
            nxt = self.step(joint, a, labels)
            hits = self.violating(nxt)
            severity = sum(abs(c.penalty) for c, hit in zip(self.constraints, hits, strict=True)
                           if hit)
            cost.append((sum(hits), severity))
        best = min(cost[a] for a in range(self.num_actions) if env[a])
        return [env[a] and cost[a] == best for a in range(self.num_actions)], True
