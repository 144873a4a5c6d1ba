"""A plain-Python replay of one env's constraints, the oracle of the wrappers' tests."""

from __future__ import annotations


class Replay:
    """One env's constraints, stepped symbol by symbol with ``dfa.step`` / ``LabeledDFA.trace``.

    ``step`` returns the violation flags, the summed penalty (a severity dict read at the
    accept state) and whether a ``"full"`` constraint ends the episode.
    """

    def __init__(self, constraints):
        self.constraints = constraints
        self.reset()

    def reset(self):
        self.states = [c.dfa.start for c in self.constraints]
        self.counts = [0] * len(self.constraints)

    def step(self, action, labels=None):
        violations, penalty, terminate = [], 0.0, False
        for i, c in enumerate(self.constraints):
            symbol = c.alphabet.symbol_of(int(action))
            if c.is_state_conditioned:
                q = c.dfa.trace([(symbol, labels)], state=self.states[i])[-1]
            else:
                q = c.dfa.step(self.states[i], symbol)
            violated = q in c.dfa.accepting
            if violated:
                self.counts[i] += 1
                p = c.penalty
                penalty += p.get(q, 0.0) if isinstance(p, dict) else p
                terminate |= c.reset == "full"
                if c.reset == "partial":
                    q = c.dfa.start
            self.states[i] = q
            violations.append(violated)
        return violations, penalty, terminate
