"""Action alphabets: which symbol each discrete action of an env stands for.

Several actions may share a symbol (in Space Invaders ``LEFTFIRE`` and
``LEFT`` are both ``l``). Symbols are names made of letters, digits, ``_`` and
``-``, not single characters.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np

from .errors import AlphabetError, UnknownSymbolError

__all__ = ["ALE_SYMBOL_MAP", "ActionAlphabet", "check_symbol", "check_symbols"]

_NAME = re.compile(r"[A-Za-z0-9_-]+")

#: The standard map from ALE action meanings to symbols. A meaning ``XFIRE``
#: that is not in the map gets the symbol of ``X`` (fire variants share the
#: move's symbol).
ALE_SYMBOL_MAP: Mapping[str, str] = {
    "NOOP": "n",
    "FIRE": "f",
    "UP": "u",
    "RIGHT": "r",
    "LEFT": "l",
    "DOWN": "d",
    "UPRIGHT": "ur",
    "UPLEFT": "ul",
    "DOWNRIGHT": "dr",
    "DOWNLEFT": "dl",
}


def check_symbol(symbol: object, what: str = "symbol") -> str:
    """Check that ``symbol`` is a non-empty string of name characters.

    Args:
        symbol: The candidate symbol.
        what: How to call it in the error message.

    Returns:
        The symbol, unchanged.

    Raises:
        AlphabetError: If it is not a string of letters, digits, ``_`` or ``-``.

    Example:
        >>> check_symbol("up-left")
        'up-left'
    """
    if not isinstance(symbol, str) or _NAME.fullmatch(symbol) is None:
        raise AlphabetError(
            f"Invalid {what} {symbol!r}: expected a non-empty string of letters, "
            "digits, '_' or '-'."
        )
    return symbol


def check_symbols(
    symbols: Sequence[str] | ActionAlphabet, what: str = "symbols", *, per_action: bool = False
) -> tuple[str, ...]:
    """Check a sequence of symbols: the one check of every alphabet, regex and DFA.

    Args:
        symbols: Symbol names, or an :class:`ActionAlphabet` (its distinct
            symbols; with ``per_action``, the symbol of each action).
        what: How to call the sequence in error messages.
        per_action: The symbol of each action, in action order: several actions
            may share a symbol. Otherwise the symbols must be distinct (the
            symbols of a regex or a DFA).

    Returns:
        The symbols as a tuple.

    Raises:
        AlphabetError: If ``symbols`` is not a sequence (a string is not one),
            is empty, holds a symbol that is not a string of name characters,
            or repeats a symbol that must be distinct.

    Example:
        >>> check_symbols(["n", "f", "r", "l"])
        ('n', 'f', 'r', 'l')
        >>> check_symbols(["l", "r", "l"], per_action=True)
        ('l', 'r', 'l')
        >>> check_symbols(["l", "r", "l"])
        Traceback (most recent call last):
        ...
        torchrl_fl.automata.errors.AlphabetError: Duplicate symbol 'l' at positions 0 and 2 \
of ['l', 'r', 'l']: expected distinct symbols.
    """
    if isinstance(symbols, ActionAlphabet):
        return symbols.action_symbols if per_action else symbols.symbols
    if isinstance(symbols, str) or not isinstance(symbols, Sequence):
        raise AlphabetError(
            f"Invalid {what} {symbols!r}: expected a sequence of symbol names "
            "(e.g. ['n', 'f', 'r', 'l'])."
        )
    symbols = tuple(symbols)
    if not symbols:
        one = "action" if per_action else "symbol"
        raise AlphabetError(f"Invalid {what} []: expected at least one {one}.")
    first: dict[str, int] = {}
    for i, symbol in enumerate(symbols):
        check_symbol(symbol, f"symbol of action {i}" if per_action else "symbol")
        if not per_action and symbol in first:
            raise AlphabetError(
                f"Duplicate symbol {symbol!r} at positions {first[symbol]} and {i} of "
                f"{list(symbols)}: expected distinct symbols."
            )
        first.setdefault(symbol, i)
    return symbols


def _as_str_sequence(values: object, what: str) -> tuple:
    if isinstance(values, str) or not isinstance(values, Sequence):
        raise AlphabetError(
            f"Invalid {what} {values!r}: expected a sequence of strings, one per action "
            "(e.g. ['n', 'f', 'r', 'l'])."
        )
    return tuple(values)


class ActionAlphabet:
    """Maps each discrete action index to a symbol.

    Args:
        action_symbols: The symbol of each action, indexed by action.
        action_names: Optional human-readable name of each action (e.g. the
            env's action meanings). Defaults to the symbols.

    Raises:
        AlphabetError: If there are no actions, a symbol is not a non-empty
            string of name characters, or the names do not match the actions.

    Example:
        >>> alphabet = ActionAlphabet(["n", "f", "r", "l", "r", "l"])
        >>> alphabet.symbols
        ('n', 'f', 'r', 'l')
        >>> alphabet.actions_of("r")
        (2, 4)
        >>> alphabet.symbol_ids.tolist()
        [0, 1, 2, 3, 2, 3]
    """

    def __init__(
        self, action_symbols: Sequence[str], action_names: Sequence[str] | None = None
    ) -> None:
        symbols = check_symbols(action_symbols, "action_symbols", per_action=True)
        if action_names is None:
            names = symbols
        else:
            names = _as_str_sequence(action_names, "action_names")
            if len(names) != len(symbols):
                raise AlphabetError(
                    f"Got {len(names)} action_names {list(names)} for {len(symbols)} "
                    "actions: expected one name per action."
                )
            for action, name in enumerate(names):
                if not isinstance(name, str) or not name:
                    raise AlphabetError(
                        f"Invalid name {name!r} of action {action}: expected a non-empty string."
                    )
        self._action_symbols: tuple[str, ...] = symbols
        self._action_names: tuple[str, ...] = names
        self._symbols: tuple[str, ...] = tuple(dict.fromkeys(symbols))
        self._index = {s: i for i, s in enumerate(self._symbols)}
        ids = np.array([self._index[s] for s in symbols], dtype=np.int64)
        ids.flags.writeable = False
        self._symbol_ids = ids

    @classmethod
    def from_action_meanings(
        cls, meanings: Sequence[str], symbol_map: Mapping[str, str] | None = None
    ) -> ActionAlphabet:
        """Build an alphabet from an env's action meanings.

        A meaning found in ``symbol_map`` gets its symbol; a meaning ``XFIRE``
        that is not in the map gets the symbol of ``X``.

        Args:
            meanings: The env's action meanings, e.g. ALE's
                ``env.unwrapped.get_action_meanings()``.
            symbol_map: Meaning -> symbol. Defaults to :data:`ALE_SYMBOL_MAP`.

        Returns:
            The alphabet, with the meanings as action names.

        Raises:
            AlphabetError: If a meaning has no symbol.

        Example:
            >>> a = ActionAlphabet.from_action_meanings(
            ...     ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"])
            >>> a.action_symbols
            ('n', 'f', 'r', 'l', 'r', 'l')
        """
        mapping = ALE_SYMBOL_MAP if symbol_map is None else symbol_map
        names = _as_str_sequence(meanings, "meanings")
        symbols = []
        for action, meaning in enumerate(names):
            if meaning in mapping:
                symbols.append(mapping[meaning])
            elif (
                isinstance(meaning, str)
                and meaning.endswith("FIRE")
                and meaning[: -len("FIRE")] in mapping
            ):
                symbols.append(mapping[meaning[: -len("FIRE")]])
            else:
                raise AlphabetError(
                    f"No symbol for action {action} meaning {meaning!r}: expected one of "
                    f"{sorted(mapping)} (or one of them followed by 'FIRE')."
                )
        return cls(symbols, names)

    @property
    def action_symbols(self) -> tuple[str, ...]:
        """The symbol of each action, indexed by action."""
        return self._action_symbols

    @property
    def action_names(self) -> tuple[str, ...]:
        """The name of each action, indexed by action."""
        return self._action_names

    @property
    def symbols(self) -> tuple[str, ...]:
        """The distinct symbols, in first-seen order."""
        return self._symbols

    @property
    def num_actions(self) -> int:
        """The number of actions."""
        return len(self._action_symbols)

    @property
    def num_symbols(self) -> int:
        """The number of distinct symbols."""
        return len(self._symbols)

    @property
    def symbol_ids(self) -> np.ndarray:
        """Read-only int64 array ``[A]``: the index in :attr:`symbols` of each action."""
        return self._symbol_ids

    def __len__(self) -> int:
        return self.num_actions

    def symbol_of(self, action: int) -> str:
        """The symbol of an action.

        Args:
            action: The action index, in ``[0, num_actions)``.

        Returns:
            Its symbol.

        Raises:
            AlphabetError: If ``action`` is not a valid action index.

        Example:
            >>> ActionAlphabet(["n", "f", "r", "l"]).symbol_of(3)
            'l'
        """
        if (
            isinstance(action, bool)
            or not isinstance(action, (int, np.integer))
            or not 0 <= action < self.num_actions
        ):
            raise AlphabetError(
                f"Invalid action {action!r}: expected an int in [0, {self.num_actions})."
            )
        return self._action_symbols[int(action)]

    def index_of(self, symbol: str) -> int:
        """The index of a symbol in :attr:`symbols`.

        Args:
            symbol: A symbol of this alphabet.

        Returns:
            Its index.

        Raises:
            UnknownSymbolError: If the symbol is not in the alphabet.

        Example:
            >>> ActionAlphabet(["n", "f", "r", "l"]).index_of("r")
            2
        """
        try:
            return self._index[symbol]
        except (KeyError, TypeError):
            raise UnknownSymbolError(symbol, self._symbols) from None

    def actions_of(self, symbol: str) -> tuple[int, ...]:
        """The actions whose symbol is ``symbol``.

        Args:
            symbol: A symbol of this alphabet.

        Returns:
            The action indices, ascending.

        Raises:
            UnknownSymbolError: If the symbol is not in the alphabet.

        Example:
            >>> ActionAlphabet(["n", "l", "l"]).actions_of("l")
            (1, 2)
        """
        index = self.index_of(symbol)
        return tuple(int(a) for a in np.flatnonzero(self._symbol_ids == index))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ActionAlphabet):
            return NotImplemented
        return self._action_symbols == other._action_symbols

    def __hash__(self) -> int:
        return hash(("ActionAlphabet", self._action_symbols))

    def __repr__(self) -> str:
        if self._action_names == self._action_symbols:
            return f"ActionAlphabet({list(self._action_symbols)})"
        return (
            f"ActionAlphabet({list(self._action_symbols)}, "
            f"action_names={list(self._action_names)})"
        )

    def __reduce__(self):
        return (type(self), (self._action_symbols, self._action_names))
