"""Errors raised by the automata core.

Every error is a :class:`~torchrl_fl.TorchrlFLError` (so a :class:`ValueError`)
whose message names the bad value and says what was expected.
"""

from __future__ import annotations

from collections.abc import Iterable

from ..errors import TorchrlFLError

__all__ = [
    "AlphabetError",
    "AutomataError",
    "RegexSyntaxError",
    "StateLimitError",
    "UnknownSymbolError",
]


#: Characters of a long pattern shown on each side of an error's position.
_CONTEXT = 60


def _short(text: str) -> str:
    """``repr(text)``, cut to its start for a long text (a message stays readable)."""
    if len(text) <= 2 * _CONTEXT:
        return repr(text)
    return f"{text[:_CONTEXT]!r}... ({len(text)} characters)"


def _caret(pattern: str, position: int) -> str:
    """The pattern (an excerpt around ``position`` if long) and a caret line under it.

    Tabs and newlines show as blanks, so the caret stays under its character.
    """
    lo, hi, before, after = 0, len(pattern), "", ""
    if len(pattern) > 2 * _CONTEXT:
        lo, hi = max(0, position - _CONTEXT), min(len(pattern), position + _CONTEXT)
        before = "..." if lo > 0 else ""
        after = "..." if hi < len(pattern) else ""
    shown = "".join(" " if c.isspace() else c for c in pattern[lo:hi])
    return f"  {before}{shown}{after}\n  {' ' * (len(before) + position - lo)}^"


class AutomataError(TorchrlFLError):
    """Base class of every error raised by :mod:`torchrl_fl.automata`."""


class AlphabetError(AutomataError):
    """A bad alphabet, or two alphabets that do not match.

    Example:
        >>> issubclass(AlphabetError, ValueError)
        True
    """


class RegexSyntaxError(AutomataError):
    """A regular expression that does not parse.

    The message shows the pattern with a caret under the offending position
    and says what was expected there.

    Args:
        pattern: The whole pattern.
        position: 0-based index into ``pattern`` where parsing failed
            (``len(pattern)`` for an unexpected end).
        expected: What the parser expected at ``position``, e.g.
            ``"a symbol, '.', '(' or '['"``.

    Attributes:
        pattern: The whole pattern.
        position: 0-based index of the error.
        expected: What was expected.

    Example:
        >>> err = RegexSyntaxError("(l r", 4, "')'")
        >>> print(err)
        Invalid regex at position 4: expected ')', got end of pattern.
          (l r
              ^
        >>> err.position
        4
    """

    def __init__(self, pattern: str, position: int, expected: str) -> None:
        self.pattern = pattern
        self.position = position
        self.expected = expected
        if 0 <= position < len(pattern):
            got = repr(pattern[position])
        else:
            got = "end of pattern"
        super().__init__(
            f"Invalid regex at position {position}: expected {expected}, got {got}.\n"
            + _caret(pattern, position)
        )

    def __reduce__(self):  # keep picklable despite the custom signature
        return (type(self), (self.pattern, self.position, self.expected))


class UnknownSymbolError(AutomataError):
    """A symbol that is not in the alphabet.

    Args:
        symbol: The unknown symbol (or the name-character run that could not
            be read as symbols).
        alphabet: The known symbols.
        pattern: Optional regex the symbol came from; with ``position`` the
            message shows a caret line.
        position: Optional 0-based position of ``symbol`` in ``pattern``.

    Attributes:
        symbol: The unknown symbol.
        alphabet: The known symbols, as a tuple.
        pattern: The pattern, or None.
        position: The position, or None.

    Example:
        >>> print(UnknownSymbolError("x", ["l", "r"]))
        Unknown symbol 'x': expected one of the alphabet ['l', 'r'].
    """

    def __init__(
        self,
        symbol: str,
        alphabet: Iterable[str],
        pattern: str | None = None,
        position: int | None = None,
    ) -> None:
        self.symbol = symbol
        self.alphabet = tuple(alphabet)
        self.pattern = pattern
        self.position = position
        message = (
            f"Unknown symbol {_short(symbol)}: expected one of the alphabet "
            f"{list(self.alphabet)}."
        )
        if pattern is not None and position is not None:
            message = (
                f"Unknown symbol {_short(symbol)} at position {position}: expected one of "
                f"the alphabet {list(self.alphabet)}.\n" + _caret(pattern, position)
            )
        super().__init__(message)

    def __reduce__(self):  # keep picklable despite the custom signature
        return (type(self), (self.symbol, self.alphabet, self.pattern, self.position))


class StateLimitError(AutomataError):
    """An automaton that would grow past the state limit while being built.

    Raised by :func:`~torchrl_fl.automata.regex.compile_regex` as soon as the
    count passes the limit, so a pattern whose DFA is exponentially large (as
    ``.* l .{20}``: 2**21 states) fails in a moment instead of filling memory.

    Args:
        states: How many states the construction had reached when it stopped.
        limit: The limit: ``max_states`` for DFA states; for NFA states the
            bound that ``max_states`` sets.
        stage: What was being built: ``"DFA"`` (subset construction or a
            product) or ``"NFA"`` (the expansion of counted repetitions).
        pattern: Optional whole pattern.
        part: Optional sub-pattern held responsible (a repetition, an ``&``).
        position: Optional 0-based position of ``part`` in ``pattern``.
        kind: What ``part`` is: ``"repetition"`` or ``"intersection"``.

    Attributes:
        states: The states reached.
        limit: The limit.
        stage: ``"DFA"`` or ``"NFA"``.
        pattern: The pattern, or None.
        part: The sub-pattern, or None.
        position: Its position, or None.

    Example:
        >>> err = StateLimitError(101, 100, pattern=".* l .{20}", part=".{20}", position=5)
        >>> print(err)  # doctest: +NORMALIZE_WHITESPACE
        Pattern '.* l .{20}' needs more than max_states=100 DFA states (stopped at 101):
        the repetition '.{20}' at position 5 multiplies them. Lower its count, or raise
        the limit with compile_regex(..., max_states=N).
          .* l .{20}
               ^
        >>> (err.states, err.limit)
        (101, 100)
    """

    def __init__(
        self,
        states: int,
        limit: int,
        stage: str = "DFA",
        pattern: str | None = None,
        part: str | None = None,
        position: int | None = None,
        kind: str = "repetition",
    ) -> None:
        self.states = states
        self.limit = limit
        self.stage = stage
        self.pattern = pattern
        self.part = part
        self.position = position
        self.kind = kind
        subject = "The automaton" if pattern is None else f"Pattern {_short(pattern)}"
        if stage == "NFA":
            message = (
                f"{subject} expands to about {states} NFA states, more than the {limit} "
                "that max_states allows"
            )
        else:
            message = (
                f"{subject} needs more than max_states={limit} DFA states "
                f"(stopped at {states})"
            )
        if part is None:
            message += ". Shorten the pattern, or raise"
        else:
            where = "" if position is None else f" at position {position}"
            fix = "Lower its count" if kind == "repetition" else "Simplify its operands"
            message += f": the {kind} {_short(part)}{where} multiplies them. {fix}, or raise"
        message += " the limit with compile_regex(..., max_states=N)."
        if pattern is not None and position is not None:
            message += "\n" + _caret(pattern, position)
        super().__init__(message)

    def __reduce__(self):  # keep picklable despite the custom signature
        return (
            type(self),
            (self.states, self.limit, self.stage, self.pattern, self.part, self.position,
             self.kind),
        )
