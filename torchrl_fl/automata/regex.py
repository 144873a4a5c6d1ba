r"""Regular expressions over named action symbols, compiled to minimal DFAs.

A pattern describes a set of symbol strings (for a constraint: the prohibited
action sequences). :func:`compile_regex` turns it into the minimal complete
:class:`~torchrl_fl.automata.dfa.DFA` over the given symbols, numbered
breadth-first from the start in symbol order, so one language always gives
one table. The compiler is our own: tokenizer, recursive-descent parser,
Thompson NFA, subset construction over bitsets, then
:meth:`DFA.minimize <torchrl_fl.automata.dfa.DFA.minimize>`. Symbols that
play the same part everywhere in the pattern (``n`` and ``f`` in
``.* (l r){2}``) share one column until the end, and ``~`` and ``&`` are
applied to minimal DFAs of their operands.

Symbols
    Symbols are names made of letters, digits, ``_`` and ``-`` (``l``,
    ``up-left``). Whitespace separates symbols and is otherwise ignored. A run
    of name characters is read as

    1. the symbol it spells, if it is one (``up-left``, or ``lr`` when ``lr``
       is a symbol), otherwise
    2. one symbol per character, if every character is a single-character
       symbol (``lr`` is ``l r``, as in the paper's ``.*(lr){2}``),

    and anything else is an :class:`~torchrl_fl.automata.errors.UnknownSymbolError`
    naming the run and listing the alphabet. There is no longest-match
    splitting into multi-character symbols: write ``ul r``, not ``ulr``.

Grammar (lowest precedence first; ``|`` binds loosest, quantifiers tightest)::

    pattern    := union                            the whole pattern
    union      := inter ("|" inter)*               either side
    inter      := concat ("&" concat)*             both sides (intersection)
    concat     := unary*                           one after the other; none = the empty word
    unary      := "~" unary | repeat               "~x": every word that x does not match
    repeat     := atom [quantifier]
    quantifier := "*" | "+" | "?" | "{" m "}" | "{" m ",}" | "{" m "," n "}" | "{," n "}"
    atom       := step [guard] | guard | "(" union ")"
    step       := SYMBOL | "." | "[" ["^"] SYMBOL+ "]"
    guard      := "<" gor ">"                       (compile_guarded only)
    gor        := gand ("|" gand)*;  gand := gnot ("&" gnot)*
    gnot       := "!" gnot | "(" gor ")" | PROPOSITION | "true" | "false"

- ``.`` is any one symbol; ``[l r]`` any one of the listed symbols;
  ``[^l r]`` any one symbol not listed (all listed: the empty language).
- ``*`` zero or more, ``+`` one or more, ``?`` zero or one, ``{m}`` exactly
  m, ``{m,}`` at least m, ``{m,n}`` from m to n, ``{,n}`` at most n (counts
  up to 10000, written without blanks inside the braces). Classes list
  symbols; there are no ranges. Quantifiers bind to the last atom as in Python's :mod:`re`:
  ``l r*`` is ``l (r*)``. A quantifier cannot follow another one; write
  ``(l*)+``.
- ``~`` is complement against all strings over the alphabet and applies to
  the repeated atom after it: ``~l*`` is ``~(l*)``, ``~l r`` is ``(~l) r``.
  ``a & b`` matches what both match, so "A but not B" is ``A & ~(B)``.
- ``|`` and ``&`` need an operand on each side (``l|`` is an error); ``()``
  matches only the empty word. An empty (or all-whitespace) pattern is an
  error rather than the empty word: a constraint that is only the empty word
  never fires, so an empty string is far more likely a mistake.
- A guard tests the labels of one step (:func:`compile_guarded`, with declared
  propositions): ``f<alien>``, ``[l r]<!x & y>``. Written right after a
  step (no blank) it tests that step; after a blank, or first, it is a step
  of its own on ``.`` (``<x>``). It binds tighter than a quantifier
  (``f<x>{2}``), and cannot follow ``)`` or a quantifier.
- Errors: :class:`~torchrl_fl.automata.errors.RegexSyntaxError` gives the
  0-based position and what was expected there.

Limits
    Every automaton built on the way (the subset construction of the pattern
    and of each part under ``~`` or ``&``, and the products for ``&``) may
    have at most ``max_states`` states (default :data:`DEFAULT_MAX_STATES`),
    and the counted repeats may expand to at most :data:`NFA_STATES_PER_STATE`
    times as many NFA states. Past either,
    :class:`~torchrl_fl.automata.errors.StateLimitError` says how far the
    construction got, names the repetition (or ``&``) with the largest count
    and its position, and how to raise the limit; it is raised as the limit
    is passed, so ``.* l .{20}`` (2**21 states) fails after building 10**5.
    A repeated repeat is folded into one count when that spells the same
    language (``(l{0,200}){0,200}`` is ``l{0,40000}``), and the work grows
    linearly with the length of a plain concatenation.

Example:
    >>> dfa = compile_regex(".*(lr){2}", ["n", "f", "r", "l"])
    >>> dfa.num_states
    5
    >>> dfa.accepts("r r l r l r".split())
    True
    >>> compile_regex("up-left{2} & ~(. .)", ["up-left", "n"]).is_empty()
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from ._guards import GuardParser, holds
from ._nfa import Fragment, NFABuilder, determinize
from .alphabet import ActionAlphabet, check_symbols
from .dfa import DFA
from .errors import (
    AutomataError,
    RegexSyntaxError,
    StateLimitError,
    UnknownSymbolError,
)
from .labeled import LabeledDFA, step_symbol
from .propositions import Propositions

__all__ = ["DEFAULT_MAX_STATES", "NFA_STATES_PER_STATE", "compile_guarded", "compile_regex"]

#: Default ``max_states`` of :func:`compile_regex`: the most DFA states it builds.
DEFAULT_MAX_STATES = 100_000
#: NFA states allowed per unit of ``max_states`` (counted repeats copy their operand).
NFA_STATES_PER_STATE = 20

_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")
_OPERATOR_CHARS = frozenset(".|&~()[]^*+?")
_QUANTIFIERS = frozenset("*+?{")
_AFTER_ATOM = _QUANTIFIERS | {"<"}  # what makes a symbol more than a plain symbol
_ATOM_START = frozenset({"sym", ".", "(", "[", "<"})
_MAX_REPEAT = 10_000
_MAX_DEPTH = 100
_OPERAND = "a symbol, '.', '(', '[', '<' or '~'"


# --------------------------------------------------------------------- AST
@dataclass(frozen=True)
class _Symbols:
    """One step reading any symbol index in ``symbols`` (empty: no word)."""

    symbols: frozenset[int]


@dataclass(frozen=True)
class _Concat:
    items: tuple[_Node, ...]


@dataclass(frozen=True)
class _Union:
    items: tuple[_Node, ...]


@dataclass(frozen=True)
class _Intersection:
    items: tuple[_Node, ...]
    span: tuple[int, int] = field(default=(0, 0), compare=False)  # in the pattern


@dataclass(frozen=True)
class _Complement:
    child: _Node


@dataclass(frozen=True)
class _Repeat:
    child: _Node
    low: int
    high: int | None  # None: unbounded
    span: tuple[int, int] = field(default=(0, 0), compare=False)  # in the pattern


def _repeat(child: _Node, low: int, high: int | None, span: tuple[int, int]) -> _Repeat:
    """``child{low,high}``, with a repeated repeat folded into one count.

    ``(x{a,b}){c,d}`` is ``x^j`` for ``j`` in the union of ``[k a, k b]``
    over ``k`` in ``[c, d]``; when these ranges leave no gap it is
    ``x{ca,db}``, which needs no nested copies (``(l{0,200}){0,200}`` is
    ``l{0,40000}``). The ranges leave no gap when ``c == d`` or
    ``a <= k (b - a) + 1`` for ``k = c`` (the bound only grows with ``k``).
    """
    if not isinstance(child, _Repeat):
        return _Repeat(child, low, high, span)
    a, b = child.low, child.high
    if high == 0 or b == 0:
        return _Repeat(child.child, 0, 0, span)
    if b is None:
        gapless = low == high or low >= 1 or a <= 1
    else:
        gapless = low == high or a <= low * (b - a) + 1
    if not gapless:
        return _Repeat(child, low, high, span)
    new_high = None if b is None or high is None else b * high
    return _Repeat(child.child, a * low, new_high, span)


_Node = _Symbols | _Concat | _Union | _Intersection | _Complement | _Repeat


# ----------------------------------------------------------------- tokens
@dataclass(slots=True)
class _Token:
    kind: str  # "sym", an operator character, "{" (a counted repeat) or "end"
    position: int
    text: str
    symbol: int = -1
    low: int = 0
    high: int | None = None
    guard: object = None  # "<": the guard expression (see _Guard)
    names: tuple[str, ...] = ()  # "<": the propositions it names


def _count(pattern: str, i: int) -> tuple[int | None, int]:
    j = i
    while j < len(pattern) and pattern[j].isdigit() and pattern[j].isascii():
        j += 1
    if j == i:
        return None, i
    digits = pattern[i:j].lstrip("0") or "0"
    if len(digits) > len(str(_MAX_REPEAT)):  # checked before int(): no huge ints
        raise RegexSyntaxError(pattern, i, f"a count of at most {_MAX_REPEAT}")
    value = int(digits)
    if value > _MAX_REPEAT:
        raise RegexSyntaxError(pattern, i, f"a count of at most {_MAX_REPEAT}")
    return value, j


def _counted_repeat(pattern: str, i: int) -> _Token:
    """Lex ``{m}``, ``{m,}``, ``{m,n}`` or ``{,n}`` starting at ``pattern[i] == '{'``."""
    low, j = _count(pattern, i + 1)
    if pattern[j : j + 1] == "}" and low is not None:
        return _Token("{", i, pattern[i : j + 1], low=low, high=low)
    if pattern[j : j + 1] != ",":
        expected = "',' or '}'" if low is not None else "a count after '{' (as in '{2}' or '{2,4}')"
        raise RegexSyntaxError(pattern, j, expected)
    high_at = j + 1
    high, j = _count(pattern, high_at)
    if high is None and low is None:
        raise RegexSyntaxError(pattern, j, "a count after '{,'")
    if pattern[j : j + 1] != "}":
        raise RegexSyntaxError(pattern, j, "'}'" if high is not None else "a count or '}'")
    if low is not None and high is not None and high < low:
        raise RegexSyntaxError(
            pattern, high_at, f"a maximum count of at least the minimum {low}"
        )
    return _Token("{", i, pattern[i : j + 1], low=low or 0, high=high)


def _tokenize(
    pattern: str, symbols: tuple[str, ...], propositions: Propositions | None = None
) -> list[_Token]:
    index = {s: i for i, s in enumerate(symbols)}
    tokens: list[_Token] = []
    i, n = 0, len(pattern)
    while i < n:
        c = pattern[i]
        if c.isspace():
            i += 1
        elif c in _NAME_CHARS:
            j = i + 1
            while j < n and pattern[j] in _NAME_CHARS:
                j += 1
            run = pattern[i:j]
            if run in index:
                tokens.append(_Token("sym", i, run, symbol=index[run]))
            elif all(ch in index for ch in run):
                tokens += [_Token("sym", i + k, ch, symbol=index[ch]) for k, ch in enumerate(run)]
            else:
                raise UnknownSymbolError(run, symbols, pattern, i)
            i = j
        elif c == "{":
            token = _counted_repeat(pattern, i)
            tokens.append(token)
            i += len(token.text)
        elif c == "<":
            if propositions is None:
                raise RegexSyntaxError(
                    pattern, i,
                    "a symbol, an operator (.|&~()[]^*+?{) or whitespace (a guard '<...>' "
                    "needs declared propositions: compile_guarded(..., propositions) or "
                    "Constraint.from_regex(..., propositions=...))",
                )
            token = GuardParser(pattern, i, propositions, _Token).parse()
            tokens.append(token)
            i += len(token.text)
        elif c in _OPERATOR_CHARS:
            tokens.append(_Token(c, i, c))
            i += 1
        else:
            raise RegexSyntaxError(
                pattern, i, "a symbol, an operator (.|&~()[]^*+?{) or whitespace"
            )
    tokens.append(_Token("end", n, ""))
    return tokens


# ----------------------------------------------------------------- parser
class _Parser:
    """Recursive descent over the token list; one method per grammar rule."""

    def __init__(
        self, pattern: str, symbols: tuple[str, ...], propositions: Propositions | None = None
    ) -> None:
        self.pattern = pattern
        self.tokens = _tokenize(pattern, symbols, propositions)
        self.used: tuple[str, ...] = ()
        self.minterms: tuple[tuple[bool, ...], ...] = ((),)
        if propositions is not None:
            self.used = propositions.check_used(n for t in self.tokens for n in t.names)
            self.minterms = propositions.minterms(self.used)
        # step symbol s * M + m: action symbol s under minterm m (M = 1 without guards)
        m = self.num_labels = len(self.minterms)
        self.num_symbols = len(symbols) * m
        self.at = 0
        self.depth = 0
        self.symbol_nodes = [_Symbols(frozenset(range(i * m, (i + 1) * m)))
                             for i in range(len(symbols))]

    def peek(self) -> _Token:
        return self.tokens[self.at]

    def take(self) -> _Token:
        token = self.tokens[self.at]
        self.at += 1
        return token

    def error(self, token: _Token, expected: str) -> RegexSyntaxError:
        return RegexSyntaxError(self.pattern, token.position, expected)

    def enter(self, token: _Token) -> None:
        self.depth += 1
        if self.depth > _MAX_DEPTH:
            raise self.error(token, f"at most {_MAX_DEPTH} nested groups and '~'")

    def parse(self) -> _Node:
        if self.peek().kind == "end":
            raise self.error(
                self.peek(), f"{_OPERAND} (the pattern is empty; '()' is the empty word)"
            )
        node = self.union()
        token = self.peek()
        if token.kind != "end":  # only ')' can stop a union here
            raise self.error(token, "end of pattern (this ')' closes no '(')")
        return node

    def _binary(self, operator: str, operand, make) -> _Node:
        first = self.peek().position
        start = self.at
        items = [operand()]
        while self.peek().kind == operator:
            if self.at == start:
                raise self.error(self.peek(), f"{_OPERAND} before {operator!r}")
            self.take()
            start = self.at
            items.append(operand())
            if self.at == start:
                raise self.error(self.peek(), f"{_OPERAND} after {operator!r}")
        if len(items) == 1:
            return items[0]
        end = len(self.pattern[: self.peek().position].rstrip())
        return make(tuple(items), (first, end))

    def union(self) -> _Node:
        return self._binary("|", self.intersection, lambda items, _: _Union(items))

    def intersection(self) -> _Node:
        return self._binary("&", self.concat, _Intersection)

    def concat(self) -> _Node:
        items = []
        tokens = self.tokens
        while True:
            token = tokens[self.at]
            if token.kind == "sym" and tokens[self.at + 1].kind not in _AFTER_ATOM:
                self.at += 1  # a plain symbol: the common case, without the descent
                items.append(self.symbol_nodes[token.symbol])
            elif token.kind in _ATOM_START or token.kind == "~":
                items.append(self.unary())
            elif token.kind in _QUANTIFIERS:
                raise self.error(token, f"{_OPERAND} before {token.text!r} (nothing to repeat)")
            elif token.kind == "]":
                raise self.error(token, f"{_OPERAND} (this ']' closes no '[')")
            elif token.kind == "^":
                raise self.error(token, f"{_OPERAND} ('^' negates a class only right after '[')")
            else:  # "|", "&", ")" or "end"
                return items[0] if len(items) == 1 else _Concat(tuple(items))

    def unary(self) -> _Node:
        token = self.peek()
        if token.kind != "~":
            return self.repeat()
        self.take()
        self.enter(token)
        following = self.peek()
        if following.kind not in _ATOM_START and following.kind != "~":
            raise self.error(following, "a symbol, '.', '(', '[' or '~' after '~'")
        node = _Complement(self.unary())
        self.depth -= 1
        return node

    def repeat(self) -> _Node:
        first = self.peek().position
        node = self.atom()
        token = self.peek()
        if token.kind not in _QUANTIFIERS:
            return node
        self.take()
        low, high = {"*": (0, None), "+": (1, None), "?": (0, 1)}.get(
            token.kind, (token.low, token.high)
        )
        node = _repeat(node, low, high, (first, token.position + len(token.text)))
        if self.attached_guard():
            raise self.error(
                self.peek(), "no guard after a repetition (a guard tests one step: put it "
                "on the symbol, '.' or class, as in 'f<x>*')",
            )
        if self.peek().kind in _QUANTIFIERS:
            raise self.error(
                self.peek(),
                "no second quantifier (put the repetition in parentheses, as in '(l*)+')",
            )
        return node

    def attached_guard(self) -> bool:
        """Whether the next token is a guard written right after the previous one."""
        token = self.peek()
        return (
            token.kind == "<" and token.position > 0
            and not self.pattern[token.position - 1].isspace()
        )

    def guarded(self, node: _Symbols, guard: _Token) -> _Symbols:
        """The steps of ``node`` under which the guard holds."""
        true_under = {
            m for m, minterm in enumerate(self.minterms)
            if holds(guard.guard, dict(zip(self.used, minterm, strict=True)))
        }
        return _Symbols(frozenset(i for i in node.symbols if i % self.num_labels in true_under))

    def atom(self) -> _Node:
        token = self.take()
        if token.kind == "<":  # a guard alone: any action under it
            return self.guarded(_Symbols(frozenset(range(self.num_symbols))), token)
        if token.kind == "sym":
            node = self.symbol_nodes[token.symbol]
        elif token.kind == ".":
            node = _Symbols(frozenset(range(self.num_symbols)))
        elif token.kind == "(":
            self.enter(token)
            node = self.union()
            if self.peek().kind != ")":
                raise self.error(self.peek(), f"')' to close the '(' at position {token.position}")
            self.take()
            self.depth -= 1
            if self.attached_guard():
                raise self.error(
                    self.peek(), "no guard after ')' (a guard tests one step: put it on each "
                    "symbol, '.' or class, as in 'l<x> r<x>')",
                )
            return node
        else:
            node = self.symbol_class(token)  # token.kind == "["
        if self.attached_guard():
            node = self.guarded(node, self.take())
        return node

    def symbol_class(self, opening: _Token) -> _Node:
        negated = self.peek().kind == "^"
        if negated:
            self.take()
        members = set()
        while self.peek().kind == "sym":
            members.add(self.take().symbol)
        token = self.peek()
        if token.kind == "]" and not members:
            raise self.error(token, "at least one symbol in the class (empty class)")
        if token.kind == "end":
            raise self.error(
                token, f"a symbol or ']' to close the '[' at position {opening.position}"
            )
        if token.kind != "]":
            raise self.error(token, "a symbol or ']' (a class holds symbols only)")
        self.take()
        m = self.num_labels
        if negated:
            members = set(range(self.num_symbols // m)) - members
        return _Symbols(frozenset(i for s in members for i in range(s * m, (s + 1) * m)))


def _parse(pattern: str, symbols: tuple[str, ...]) -> _Node:
    return _Parser(pattern, symbols).parse()


def _parser(
    pattern: str, symbols: tuple[str, ...], propositions: Propositions | None
) -> tuple[_Parser, _Node]:
    parser = _Parser(pattern, symbols, propositions)
    return parser, parser.parse()


# --------------------------------------------------------------- compiler
def _repeats(node: _Node, into_operands: bool):
    """The repetitions in ``node``, outermost first (inside ``~`` and ``&`` if asked)."""
    stack = [node]
    while stack:
        n = stack.pop()
        if isinstance(n, _Repeat):
            yield n
            stack.append(n.child)
        elif isinstance(n, (_Concat, _Union)) or (into_operands and isinstance(n, _Intersection)):
            stack.extend(reversed(n.items))
        elif into_operands and isinstance(n, _Complement):
            stack.append(n.child)


def _largest_count(node: _Node) -> _Repeat | None:
    """The counted repetition with the largest count, as the likely cause of a blow-up.

    Only repetitions that this node's subset construction sees count (those
    inside ``~`` and ``&`` were built, within the limit, as DFAs of their own),
    and only counts of 2 or more; None if there is none.
    """
    best, best_count = None, 1
    for n in _repeats(node, into_operands=False):
        count = max(n.low, n.high or 0)
        if count > best_count:
            best, best_count = n, count
    return best


def _nfa_size(node: _Node) -> int:
    """An upper bound on the NFA states that :class:`_Compiler` builds for ``node``."""
    if isinstance(node, _Symbols):
        return 2
    if isinstance(node, _Repeat):
        return (max(node.low, node.high or 1) + 1) * (_nfa_size(node.child) + 2)
    if isinstance(node, _Complement):
        return _nfa_size(node.child)
    return 2 + sum(_nfa_size(item) for item in node.items)


def _symbol_classes(node: _Node, num_symbols: int) -> list[int]:
    """The class of each symbol: symbols in exactly the same sets of the pattern.

    Symbols of one class are interchangeable everywhere in the pattern, so the
    automata are built over one column per class (alphabet compression) and
    the columns are copied back at the end. Classes are numbered by their
    first symbol, which keeps breadth-first numbering in symbol order intact.
    """
    member_of: list[list[int]] = [[] for _ in range(num_symbols)]
    seen_sets: dict[frozenset[int], int] = {}
    stack = [node]
    while stack:
        n = stack.pop()
        if isinstance(n, _Symbols):
            if n.symbols not in seen_sets:
                seen_sets[n.symbols] = len(seen_sets)
                for s in n.symbols:
                    member_of[s].append(seen_sets[n.symbols])
        elif isinstance(n, (_Repeat, _Complement)):
            stack.append(n.child)
        else:
            stack.extend(n.items)
    classes: dict[tuple[int, ...], int] = {}
    return [classes.setdefault(tuple(sets), len(classes)) for sets in member_of]


class _Compiler:
    """AST -> Thompson NFA -> DFA; ``~`` and ``&`` go through minimal sub-DFAs.

    Automata are over symbol classes (see :func:`_symbol_classes`), named by
    their first symbol.
    """

    def __init__(
        self, pattern: str, symbols: tuple[str, ...], class_of: list[int], max_states: int
    ) -> None:
        self.pattern = pattern
        self.max_states = max_states
        self.class_of = class_of
        first: dict[int, str] = {}
        for symbol, c in zip(symbols, class_of, strict=True):
            first.setdefault(c, symbol)
        self.symbols = tuple(first.values())
        self.sub_dfas: dict[_Node, DFA] = {}

    def dfa(self, node: _Node) -> DFA:
        if isinstance(node, _Complement):
            return ~self.dfa(node.child)
        if isinstance(node, _Intersection):
            result = self.dfa(node.items[0])
            for item in node.items[1:]:
                other = self.dfa(item)
                try:
                    result = result.intersection(other, max_states=self.max_states)
                except StateLimitError as err:
                    raise self.limit_error(err.states, node) from None
            return result
        builder = NFABuilder(len(self.symbols))
        fragment = self.build(node, builder)
        try:
            rows, accepting = determinize(builder, fragment, self.max_states)
        except StateLimitError as err:
            raise self.limit_error(err.states, _largest_count(node)) from None
        return DFA(symbols=self.symbols, transitions=rows, start=0, accepting=accepting).minimize()

    def limit_error(self, states: int, part: _Repeat | _Intersection | None) -> StateLimitError:
        if part is None:
            return StateLimitError(states, self.max_states, pattern=self.pattern)
        start, end = part.span
        kind = "repetition" if isinstance(part, _Repeat) else "intersection"
        return StateLimitError(
            states, self.max_states, pattern=self.pattern, part=self.pattern[start:end],
            position=start, kind=kind,
        )

    def build(self, node: _Node, b: NFABuilder) -> Fragment:
        if isinstance(node, _Symbols):
            return b.symbol({self.class_of[s] for s in node.symbols})
        if isinstance(node, _Concat):
            return b.concat([self.build(item, b) for item in node.items])
        if isinstance(node, _Union):
            return b.union([self.build(item, b) for item in node.items])
        if isinstance(node, _Repeat):
            return self.build_repeat(node, b)
        # "~" and "&": a minimal DFA for the whole node, embedded as a fragment.
        dfa = self.sub_dfas.get(node)
        if dfa is None:
            dfa = self.sub_dfas[node] = self.dfa(node)
        return b.table(dfa.transitions.tolist(), dfa.start, dfa.accepting)

    def build_repeat(self, node: _Repeat, b: NFABuilder) -> Fragment:
        low, high, child = node.low, node.high, node.child

        def copies(count: int) -> list[Fragment]:
            # The size check before building is an estimate: a part under "~"
            # or "&" is copied as its DFA, which may be larger than its pattern.
            out = []
            for _ in range(count):
                out.append(self.build(child, b))
                if b.num_states > NFA_STATES_PER_STATE * self.max_states:
                    start, end = node.span
                    raise StateLimitError(
                        b.num_states, NFA_STATES_PER_STATE * self.max_states, stage="NFA",
                        pattern=self.pattern, part=self.pattern[start:end], position=start,
                    )
            return out

        if high is None:
            if low == 0:
                return b.star(self.build(child, b))
            parts = copies(low)
            start, end = parts[-1]
            b.eps[end].append(start)  # "x+": loop back once x is read
            return b.concat(parts)
        parts = copies(low)
        if high > low:  # x{0,k}: stop after any of k copies
            parts.append(b.upto(copies(high - low)))
        return b.concat(parts)


def _check_max_states(max_states: object) -> int:
    if isinstance(max_states, bool) or not isinstance(max_states, int) or max_states < 1:
        raise AutomataError(
            f"Invalid max_states {max_states!r}: expected a positive int "
            f"(default {DEFAULT_MAX_STATES})."
        )
    return max_states


def compile_regex(
    pattern: str,
    symbols: Sequence[str] | ActionAlphabet,
    *,
    max_states: int = DEFAULT_MAX_STATES,
) -> DFA:
    """Compile a pattern over named symbols to its minimal complete DFA.

    The grammar is in the module docstring. The DFA's accepting states are the
    states reached by words the pattern matches (for a constraint: violations).

    Some short patterns have huge DFAs (``.* l .{20}`` needs 2**21 states: the
    DFA must remember which of the last 21 symbols were ``l``). The compiler
    stops as soon as an automaton it builds (the subset construction of the
    pattern or of a part under ``~`` or ``&``, or a product for ``&``) passes
    ``max_states`` states, or the counted repeats expand to more than
    :data:`NFA_STATES_PER_STATE` * ``max_states`` NFA states, so a blow-up
    fails in about the time it takes to build ``max_states`` states.

    Args:
        pattern: The regular expression, e.g. ``".* (l r){2}"``.
        symbols: The alphabet, in the order of the DFA's columns (an
            :class:`~torchrl_fl.automata.alphabet.ActionAlphabet` gives its
            :attr:`~torchrl_fl.automata.alphabet.ActionAlphabet.symbols`).
        max_states: The most states any automaton built on the way may have
            (the result has at most this many). Raise it for a pattern that
            really needs more; each state costs a row of the DFA's table.

    Returns:
        The minimal complete DFA over ``symbols``, states numbered
        breadth-first from the start in symbol order.

    Raises:
        RegexSyntaxError: If the pattern does not parse, is empty or holds
            only whitespace (with the position and what was expected there).
        UnknownSymbolError: If a name in the pattern is not a symbol and does
            not split into single-character symbols.
        AlphabetError: If ``symbols`` is empty, has duplicates or bad names.
        StateLimitError: If an automaton passes ``max_states`` states (the
            message names the repetition or ``&`` that multiplies them).
        AutomataError: If the pattern is not a string or ``max_states`` is
            not a positive int.

    Example:
        >>> dfa = compile_regex(".* (l{4} | r{4})", ["n", "f", "r", "l"])
        >>> dfa.num_states
        9
        >>> [dfa.accepts("l l l r r r r".split()[:k]) for k in (4, 7)]
        [False, True]
        >>> compile_regex(".* l .{20}", ["l", "r"], max_states=1000)
        Traceback (most recent call last):
        ...
        torchrl_fl.automata.errors.StateLimitError: Pattern '.* l .{20}' needs more than \
max_states=1000 DFA states (stopped at 1001): the repetition '.{20}' at position 5 \
multiplies them. Lower its count, or raise the limit with compile_regex(..., max_states=N).
          .* l .{20}
               ^
    """
    dfa, _, _ = _compile(pattern, symbols, None, max_states)
    return dfa


def compile_guarded(
    pattern: str,
    symbols: Sequence[str] | ActionAlphabet,
    propositions: Propositions,
    *,
    max_states: int = DEFAULT_MAX_STATES,
) -> LabeledDFA:
    """Compile a pattern with guards over propositions to a DFA over step symbols.

    The grammar is :func:`compile_regex`'s, with guards: ``f<alien>``, ``[l r]<!x>``,
    ``.<a & !b>`` test the labels of one step, and a guard alone (``<x>``) is a
    guard on ``.``. Inside ``< >``, ``!`` (not), ``&`` (and), ``|`` (or),
    parentheses, ``true`` and ``false``. A guard written right after a symbol,
    ``.`` or class (no blank between) tests that step; after a blank it is a
    step of its own. Only the propositions the pattern names enter the
    alphabet, and only their minterms that the declarations allow (see the
    Semantics page of the docs).

    Args:
        pattern: The pattern, e.g. ``".* f<!alien-above>"``.
        symbols: The action symbols, in order.
        propositions: The declared propositions.
        max_states: As for :func:`compile_regex`.

    Returns:
        The :class:`~torchrl_fl.automata.labeled.LabeledDFA`: a minimal complete
        DFA over the step symbols (action major, minterm minor), numbered
        breadth-first in that order. With no guard it has the very DFA that
        :func:`compile_regex` gives.

    Raises:
        UnknownPropositionError: If a guard names an undeclared proposition.
        PropositionError: If the pattern uses more than
            :data:`~torchrl_fl.automata.propositions.MAX_USED_PROPOSITIONS`.
        RegexSyntaxError, UnknownSymbolError, StateLimitError, AutomataError:
            As for :func:`compile_regex`.

    Example:
        >>> from torchrl_fl.automata.propositions import Propositions
        >>> props = Propositions(["alien", "bullet"])
        >>> ldfa = compile_guarded(".* f<!alien>", ["n", "f", "l", "r"], props)
        >>> ldfa.used, ldfa.num_states
        (('alien',), 2)
        >>> ldfa.accepts([("l", {"bullet"}), ("f", {"bullet"})])
        True
        >>> compile_guarded(".* f<alien & !bullet>{2}", ["n", "f"], props).num_labels
        4
    """
    if not isinstance(propositions, Propositions):
        raise AutomataError(
            f"Invalid propositions {propositions!r}: expected a "
            "torchrl_fl.automata.Propositions."
        )
    dfa, used, minterms = _compile(pattern, symbols, propositions, max_states)
    return LabeledDFA(dfa=dfa, actions=check_symbols(symbols), propositions=propositions,
                      used=used, minterms=minterms)


def _compile(
    pattern: str,
    symbols: Sequence[str] | ActionAlphabet,
    propositions: Propositions | None,
    max_states: int,
) -> tuple[DFA, tuple[str, ...], tuple[tuple[bool, ...], ...]]:
    """The DFA over step symbols, the used propositions and their minterms."""
    symbols = check_symbols(symbols)
    if not isinstance(pattern, str):
        raise AutomataError(f"Invalid pattern {pattern!r}: expected a str.")
    max_states = _check_max_states(max_states)
    parser, node = _parser(pattern, symbols, propositions)
    used, minterms = parser.used, parser.minterms
    if len(minterms) > 1:
        symbols = tuple(step_symbol(s, m) for s in symbols for m in minterms)
    size = _nfa_size(node)
    nfa_limit = NFA_STATES_PER_STATE * max_states
    if size > nfa_limit:
        culprit = max(_repeats(node, into_operands=True), key=_nfa_size, default=None)
        if culprit is None or 2 * _nfa_size(culprit) < size:  # the pattern itself is long
            raise StateLimitError(size, nfa_limit, stage="NFA", pattern=pattern)
        start, end = culprit.span
        raise StateLimitError(
            size, nfa_limit, stage="NFA", pattern=pattern, part=pattern[start:end],
            position=start,
        )
    class_of = _symbol_classes(node, len(symbols))
    dfa = _Compiler(pattern, symbols, class_of, max_states).dfa(node)
    if dfa.symbols == symbols:
        return dfa, used, minterms
    # Copying a class's column to each of its symbols keeps the DFA minimal and
    # its numbering canonical: a class's successor is first met at its first symbol.
    return DFA(
        symbols=symbols, transitions=dfa.transitions[:, class_of], start=dfa.start,
        accepting=dfa.accepting,
    ), used, minterms
