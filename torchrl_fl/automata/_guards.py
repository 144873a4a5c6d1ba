"""The guard sub-grammar of patterns: ``<...>`` after a step, over declared propositions.

Inside the brackets, ``!`` (not) binds tightest, then ``&`` (and), then
``|`` (or); parentheses group; ``true`` and ``false`` are constants. A
guard is parsed into nested tuples: ``("var", name)``, ``("const", bool)``,
``("not", e)``, ``("and", e, ...)``, ``("or", e, ...)``, which :func:`holds`
evaluates on the truth values of a minterm. :mod:`torchrl_fl.automata.regex`
calls :class:`GuardParser` when its tokenizer meets ``<``.
"""

from __future__ import annotations

from .errors import RegexSyntaxError
from .propositions import Propositions, UnknownPropositionError

__all__ = ["GuardParser", "holds"]

_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


class GuardParser:
    """Parse a guard ``<...>`` at ``pattern[i] == '<'``: ``!``, ``&``, ``|``, parentheses.

    The expression is nested tuples: ``("var", name)``, ``("const", bool)``,
    ``("not", e)``, ``("and", e, ...)``, ``("or", e, ...)``.
    """

    def __init__(self, pattern: str, i: int, propositions: Propositions, token: type) -> None:
        self.pattern, self.open, self.at = pattern, i, i + 1
        self.token = token
        self.propositions = propositions
        self.names: list[str] = []

    def parse(self):
        """The ``"<"`` token (of the ``token`` class) for the guard, its expression and names."""
        self.skip()
        if self.peek() == ">":
            raise RegexSyntaxError(self.pattern, self.at, "a proposition in the guard (empty '<>')")
        expr = self.disjunction()
        if self.peek() != ">":
            raise RegexSyntaxError(
                self.pattern, self.at,
                f"'&', '|' or '>' to close the guard '<' at position {self.open}",
            )
        self.at += 1
        return self.token("<", self.open, self.pattern[self.open : self.at], guard=expr,
                      names=tuple(self.names))

    def peek(self) -> str:
        return self.pattern[self.at : self.at + 1]

    def skip(self) -> None:
        while self.at < len(self.pattern) and self.pattern[self.at].isspace():
            self.at += 1

    def _binary(self, operator: str, kind: str, operand):
        items = [operand()]
        while self.peek() == operator:
            self.at += 1
            self.skip()
            items.append(operand())
        return items[0] if len(items) == 1 else (kind, *items)

    def disjunction(self):
        return self._binary("|", "or", self.conjunction)

    def conjunction(self):
        return self._binary("&", "and", self.negation)

    def negation(self):
        c = self.peek()
        if c == "!":
            self.at += 1
            self.skip()
            return ("not", self.negation())
        if c == "(":
            opening = self.at
            self.at += 1
            self.skip()
            expr = self.disjunction()
            if self.peek() != ")":
                raise RegexSyntaxError(
                    self.pattern, self.at, f"')' to close the '(' at position {opening}"
                )
            self.at += 1
            self.skip()
            return expr
        if c == "~":
            raise RegexSyntaxError(
                self.pattern, self.at,
                "a proposition, '!' or '(' (a guard negates with '!'; '~' is the complement "
                "of a language)",
            )
        start = self.at
        while self.at < len(self.pattern) and self.pattern[self.at] in _NAME_CHARS:
            self.at += 1
        name = self.pattern[start : self.at]
        if not name:
            expected = "'>' or a proposition" if c == "" else "a proposition, '!' or '('"
            if c == "":
                expected = f"a proposition and '>' to close the guard '<' at position {self.open}"
            raise RegexSyntaxError(self.pattern, start, expected)
        self.skip()
        if name in ("true", "false"):
            return ("const", name == "true")
        if name not in self.propositions:
            raise UnknownPropositionError(name, self.propositions.names, self.pattern, start)
        self.names.append(name)
        return ("var", name)


def holds(expr, values: dict[str, bool]) -> bool:
    kind = expr[0]
    if kind == "var":
        return values[expr[1]]
    if kind == "const":
        return expr[1]
    if kind == "not":
        return not holds(expr[1], values)
    if kind == "and":
        return all(holds(e, values) for e in expr[1:])
    return any(holds(e, values) for e in expr[1:])
