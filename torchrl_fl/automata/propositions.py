"""Propositions: named boolean facts about a state, and which of them can hold together.

A state-conditioned constraint reads, at each step, the action taken and the
*labels* of the observation it was chosen in: the truth values of a few
named propositions (``alien-above``, ``bullet-near``). :class:`Propositions`
declares those names and, optionally, groups of them that cannot hold
together, so that impossible combinations never enter a DFA's alphabet.

A *minterm* over some propositions is one truth assignment to them, a tuple
of bools in the order the propositions are given. :meth:`Propositions.minterms`
lists the minterms over the propositions a pattern uses that some assignment
of all declared propositions, satisfying every declaration, extends.

Everything here is plain Python; nothing imports torch or numpy.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence

from .alphabet import check_symbol
from .errors import AutomataError, _caret, _short

__all__ = [
    "MAX_USED_PROPOSITIONS",
    "PropositionError",
    "Propositions",
    "UnknownPropositionError",
]

#: The most propositions one pattern may use (its alphabet holds up to 2**8
#: minterms per action symbol).
MAX_USED_PROPOSITIONS = 8


class PropositionError(AutomataError):
    """Propositions declared in a way that cannot be used (duplicates, contradictions)."""


class UnknownPropositionError(PropositionError):
    """A proposition named in a pattern (or a label) that was never declared.

    Args:
        name: The unknown name.
        declared: The declared proposition names.
        pattern: Optional pattern the name came from; with ``position`` the
            message shows a caret line.
        position: Optional 0-based position of ``name`` in ``pattern``.

    Example:
        >>> print(UnknownPropositionError("alien", ["bullet"]))
        Unknown proposition 'alien': expected one of the declared propositions ['bullet'].
    """

    def __init__(
        self,
        name: str,
        declared: Iterable[str],
        pattern: str | None = None,
        position: int | None = None,
    ) -> None:
        self.name = name
        self.declared = tuple(declared)
        self.pattern = pattern
        self.position = position
        where = "" if position is None else f" at position {position}"
        message = (
            f"Unknown proposition {_short(name)}{where}: expected one of the declared "
            f"propositions {list(self.declared)}."
        )
        if pattern is not None and position is not None:
            message += "\n" + _caret(pattern, position)
        super().__init__(message)

    def __reduce__(self):  # keep picklable despite the custom signature
        return (type(self), (self.name, self.declared, self.pattern, self.position))


def _as_names(values: object, what: str) -> tuple[str, ...]:
    if isinstance(values, str) or not isinstance(values, Sequence):
        raise PropositionError(
            f"Invalid {what} {values!r}: expected a sequence of proposition names "
            "(e.g. ['alien-above', 'bullet-near'])."
        )
    return tuple(values)


class Propositions:
    """Named propositions, and the groups of them that cannot hold together.

    Args:
        names: The proposition names, in order (letters, digits, ``_`` and
            ``-``, like symbols). ``true`` and ``false`` are reserved (they are
            the constant guards).
        exclusive: Groups of names of which at most one holds at a time (the
            cannon is in the left, middle or right third, or nowhere).
        one_of: Groups of names of which exactly one holds at a time.

    Raises:
        PropositionError: If a name is invalid, reserved or repeated, a group
            names an undeclared proposition, repeats one or has fewer than two
            members (``one_of`` may have one), or the declarations are
            contradictory: no assignment satisfies them all, or one leaves a
            proposition that can never be true.

    Example:
        >>> props = Propositions(["left", "right", "bullet"], exclusive=[["left", "right"]])
        >>> props.minterms(["left", "right"])
        ((False, False), (False, True), (True, False))
        >>> props.minterms(["bullet"])
        ((False,), (True,))
    """

    def __init__(
        self,
        names: Sequence[str],
        *,
        exclusive: Sequence[Sequence[str]] = (),
        one_of: Sequence[Sequence[str]] = (),
    ) -> None:
        names = _as_names(names, "propositions")
        if not names:
            raise PropositionError("Invalid propositions []: expected at least one name.")
        index: dict[str, int] = {}
        for i, name in enumerate(names):
            check_symbol(name, "proposition")
            if name in ("true", "false"):
                raise PropositionError(
                    f"Invalid proposition {name!r}: 'true' and 'false' are the constant "
                    "guards; expected another name."
                )
            if name in index:
                raise PropositionError(
                    f"Duplicate proposition {name!r} at positions {index[name]} and {i} of "
                    f"{list(names)}: expected distinct names."
                )
            index[name] = i
        self._names = names
        self._index = index
        groups: list[tuple[str, tuple[int, ...]]] = []
        for kind, declared, least in (("exclusive", exclusive, 2), ("one_of", one_of, 1)):
            if isinstance(declared, str) or not isinstance(declared, Sequence):
                raise PropositionError(
                    f"Invalid {kind} {declared!r}: expected a sequence of groups of names."
                )
            for group in declared:
                members = _as_names(group, f"{kind} group")
                for name in members:
                    if name not in index:
                        raise UnknownPropositionError(name, names)
                if len(set(members)) != len(members):
                    raise PropositionError(
                        f"Invalid {kind} group {list(members)}: expected distinct names."
                    )
                if len(members) < least:
                    raise PropositionError(
                        f"Invalid {kind} group {list(members)}: expected at least {least} names."
                    )
                groups.append((kind, tuple(index[n] for n in members)))
        self._groups = tuple(groups)
        self._exclusive = tuple(tuple(g) for g in exclusive)
        self._one_of = tuple(tuple(g) for g in one_of)
        if not self._satisfiable({}):
            raise PropositionError(
                f"Contradictory declarations exclusive={[list(g) for g in self._exclusive]}, "
                f"one_of={[list(g) for g in self._one_of]}: no assignment of {list(names)} "
                "satisfies them all; expected declarations some state can meet."
            )
        for name in names:
            if not self._satisfiable({index[name]: True}):
                raise PropositionError(
                    f"Contradictory declarations: proposition {name!r} can never be true under "
                    f"exclusive={[list(g) for g in self._exclusive]}, "
                    f"one_of={[list(g) for g in self._one_of]}; expected every declared "
                    "proposition to hold in some state."
                )

    # ------------------------------------------------------------- attributes
    @property
    def names(self) -> tuple[str, ...]:
        """The declared names, in order."""
        return self._names

    @property
    def exclusive(self) -> tuple[tuple[str, ...], ...]:
        """The groups of which at most one holds."""
        return self._exclusive

    @property
    def one_of(self) -> tuple[tuple[str, ...], ...]:
        """The groups of which exactly one holds."""
        return self._one_of

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def index(self, name: str) -> int:
        """The position of ``name`` in :attr:`names`.

        Raises:
            UnknownPropositionError: If ``name`` was not declared.

        Example:
            >>> Propositions(["a", "b"]).index("b")
            1
        """
        try:
            return self._index[name]
        except (KeyError, TypeError):
            raise UnknownPropositionError(name, self._names) from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Propositions):
            return NotImplemented
        return (self._names, self._groups) == (other._names, other._groups)

    def __hash__(self) -> int:
        return hash((self._names, self._groups))

    def __repr__(self) -> str:
        extra = ""
        if self._exclusive:
            extra += f", exclusive={[list(g) for g in self._exclusive]}"
        if self._one_of:
            extra += f", one_of={[list(g) for g in self._one_of]}"
        return f"Propositions({list(self._names)}{extra})"

    def __reduce__(self):
        return (_rebuild, (self._names, self._exclusive, self._one_of))

    # --------------------------------------------------------------- minterms
    def _satisfiable(self, fixed: Mapping[int, bool]) -> bool:
        """Whether some assignment extending ``fixed`` meets every group (a small search)."""
        values = dict(fixed)
        groups = self._groups
        free = sorted({p for _, members in groups for p in members} - set(values))

        def consistent() -> bool:
            for kind, members in groups:
                true = sum(1 for p in members if values.get(p) is True)
                if true > 1:
                    return False
                if kind == "one_of" and true == 0 and all(p in values for p in members):
                    return False
            return True

        def search(i: int) -> bool:
            if not consistent():
                return False
            if i == len(free):
                return True
            for value in (False, True):
                values[free[i]] = value
                if search(i + 1):
                    return True
            del values[free[i]]
            return False

        return search(0)

    def holds(self, values: Sequence[bool]) -> bool:
        """Whether a full assignment (one bool per name, in order) meets the declarations.

        Example:
            >>> props = Propositions(["a", "b"], exclusive=[["a", "b"]])
            >>> props.holds([True, False]), props.holds([True, True])
            (True, False)
        """
        if len(values) != len(self._names):
            raise PropositionError(
                f"Invalid assignment {list(values)!r}: expected {len(self._names)} bools, one "
                f"per proposition {list(self._names)}."
            )
        for kind, members in self._groups:
            true = sum(1 for p in members if values[p])
            if true > 1 or (kind == "one_of" and true == 0):
                return False
        return True

    def check_used(self, used: Iterable[str]) -> tuple[str, ...]:
        """The names in ``used``, deduplicated, in declaration order.

        Raises:
            UnknownPropositionError: If one was not declared.
            PropositionError: If there are more than :data:`MAX_USED_PROPOSITIONS`.

        Example:
            >>> Propositions(["a", "b", "c"]).check_used(["c", "a", "c"])
            ('a', 'c')
        """
        positions = {self.index(name) for name in used}
        if len(positions) > MAX_USED_PROPOSITIONS:
            raise PropositionError(
                f"A pattern uses {len(positions)} propositions "
                f"{[self._names[i] for i in sorted(positions)]}: expected at most "
                f"{MAX_USED_PROPOSITIONS} (each doubles the alphabet)."
            )
        return tuple(self._names[i] for i in sorted(positions))

    def minterms(self, used: Iterable[str]) -> tuple[tuple[bool, ...], ...]:
        """The possible truth assignments to ``used``, in binary order.

        An assignment is possible if some assignment of every declared
        proposition extends it and meets the declarations. The first used
        proposition is the most significant bit: ``(False, False)``,
        ``(False, True)``, ``(True, False)``, ``(True, True)``.

        Args:
            used: Declared names; taken deduplicated, in declaration order (see
                :meth:`check_used`).

        Returns:
            The minterms, one tuple of bools per possible assignment; ``((),)``
            when ``used`` is empty.

        Raises:
            UnknownPropositionError: If a name was not declared.
            PropositionError: If more than :data:`MAX_USED_PROPOSITIONS` are used.

        Example:
            >>> Propositions(["a", "b"], one_of=[["a", "b"]]).minterms(["a", "b"])
            ((False, True), (True, False))
        """
        names = self.check_used(used)
        positions = [self._index[n] for n in names]
        out = []
        for values in itertools.product((False, True), repeat=len(names)):
            if self._satisfiable(dict(zip(positions, values, strict=True))):
                out.append(values)
        return tuple(out)


def _rebuild(names, exclusive, one_of) -> Propositions:
    return Propositions(names, exclusive=exclusive, one_of=one_of)
