"""Command-line options generated from dataclasses: one declaration per option.

Each field of an argument dataclass is one option, declared once:

- its name gives the flag (``total_frames`` -> ``--total-frames``); a field
  without a default is a positional argument;
- its type gives the argparse type: ``bool`` -> ``--x/--no-x``, ``int``,
  ``float``, ``str``, ``X | None`` as ``X``, tuples and lists -> one or more
  values, ``Literal[...]`` -> its choices, ``dict`` -> repeated ``KEY=VALUE``;
- its default is the default (the namespace leaves an option out until it is
  given, so a caller can tell a given value from a default one);
- the docstring written under it is its help;
- a field declared with :func:`section` holds a dataclass of further settings,
  whose fields are options of their own at the same level (``config.dqn.loss``
  is ``--loss``), so one flat name per setting serves the flag and the Python
  keyword.

:func:`option` declares what a type cannot say: short flags, choices taken
from a registry, a dict filled with one flag per field of another dataclass.

A message that names a setting spells it with :func:`setting`: ``name=value``
to a Python caller, the flag that sets it (``--no-resume``, ``--frames -5``)
inside :func:`spelled_as_flags`, which the command line wraps around each
command, so one message serves both kinds of user.

Example:
    >>> import argparse
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Args:
    ...     steps: int = 10
    ...     fast: bool = False
    >>> parser = argparse.ArgumentParser()
    >>> add_options(parser, Args)
    >>> from_namespace(Args, parser.parse_args(["--steps", "3", "--fast"]))
    Args(steps=3, fast=True)
    >>> from_namespace(Args, parser.parse_args([]))
    Args(steps=10, fast=False)
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import contextvars
import dataclasses
import inspect
import textwrap
import types
import typing
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "Option",
    "add_options",
    "as_given",
    "field_docs",
    "flat_hints",
    "flag_spelling",
    "from_namespace",
    "option",
    "parse_value",
    "section",
    "setting",
    "spelled_as_flags",
]

_KEY = "torchrl_fl.option"


@dataclass(frozen=True)
class Option:
    """What a field's type and name cannot say about its option.

    Attributes:
        flags: Flags instead of ``--field-name`` (e.g. ``("-o", "--output")``).
        choices: The allowed values, or a function returning them (a registry,
            read when the parser is built).
        metavar: The value's name in the help.
        const: The value of the flag given alone (its value becomes optional).
        negated: The value a ``--no-NAME`` flag gives.
        count: The option counts how many times it is given (``-vv``).
        fields_of: The field is a dict holding one flag per field of this
            dataclass; only the flags given are in it.
        skip: Fields of ``fields_of`` left out.
        presets: A function returning named instances of ``fields_of``,
            whose values the help shows as the defaults.
        section: The field holds a dataclass whose fields are options at the
            same level (:func:`section`).
    """

    flags: tuple[str, ...] = ()
    choices: Collection[Any] | Callable[[], Collection[Any]] | None = None
    metavar: str | None = None
    const: Any = None
    negated: Any = None
    count: bool = False
    fields_of: type | None = None
    skip: tuple[str, ...] = ()
    presets: Callable[[], Mapping[str, Any]] | None = None
    section: bool = False


def option(default: Any = dataclasses.MISSING, *,
           default_factory: Any = dataclasses.MISSING, **cli: Any) -> Any:
    """A dataclass field with :class:`Option` settings (its help stays the docstring under it).

    Args:
        default: The field's default.
        default_factory: Or a function making it.
        **cli: The :class:`Option` attributes.

    Returns:
        The ``dataclasses.field``.
    """
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={_KEY: Option(**cli)})


def section(cls: type) -> Any:
    """A dataclass field holding a section ``cls`` of settings (default: ``cls()``).

    Its fields are options at the level of the field's own class: flags, the
    ``fields_of`` dict and spellings name them without the section.
    """
    return dataclasses.field(default_factory=cls, metadata={_KEY: Option(section=True)})


def _section_type(cls: type, f: dataclasses.Field) -> type:
    return typing.get_type_hints(cls)[f.name]


def flat_hints(cls: type) -> dict[str, Any]:
    """The type of every option of ``cls`` by name, the fields of its sections included."""
    hints: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if _option(f).section:
            hints.update(flat_hints(_section_type(cls, f)))
        else:
            hints[f.name] = typing.get_type_hints(cls)[f.name]
    return hints


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (and its bases), by field name.

    Whitespace runs become one space.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:], strict=False):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def parse_value(text: str) -> Any:
    """A value typed on the command line: a Python literal, ``inf``/``nan``, else the string.

    Example:
        >>> parse_value("1e-4"), parse_value("-inf"), parse_value("(1, 2)"), parse_value("cpu")
        (0.0001, -inf, (1, 2), 'cpu')
    """
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        try:
            return float(text)  # inf, -inf, nan
        except ValueError:
            return text


def _key_value(item: str) -> tuple[str, Any]:
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {item!r}")
    return key.replace("-", "_"), parse_value(value)


def _option(f: dataclasses.Field) -> Option:
    return f.metadata.get(_KEY, Option())


def _plain(tp: Any) -> Any:
    """``X`` for ``X | None``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(tp) if a is not type(None)]
        return rest[0] if len(rest) == 1 else str
    return tp


def _type_kwargs(tp: Any) -> dict[str, Any]:
    """The argparse keyword arguments for a field type."""
    tp = _plain(tp)
    origin, targs = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is dict or tp is dict:
        return {"action": "append", "type": _key_value, "metavar": "KEY=VALUE"}
    if origin in (tuple, list) and targs:
        return {"nargs": "+", **_type_kwargs(targs[0])}
    if origin is typing.Literal:
        return {"choices": targs, "type": type(targs[0])}
    return {"type": tp if tp in (int, float, str) else str}


def _shown(value: Any) -> str:
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else repr(value)


def _default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def _default_help(f: dataclasses.Field, presets: Mapping[str, Any]) -> str:
    """`` (default: X)``, or one value per preset where they differ; nothing for None."""
    values = {name: getattr(config, f.name) for name, config in presets.items()}
    if len(set(map(repr, values.values()))) > 1:
        return " (default: " + ", ".join(f"{_shown(v)} ({k})" for k, v in values.items()) + ")"
    value = next(iter(values.values())) if values else _default(f)
    return "" if value is None or value == {} else f" (default: {_shown(value)})"


def add_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *,
                prefix: str = "",
                skip: Sequence[str] = (), presets: Mapping[str, Any] | None = None) -> None:
    """Add one option per field of the dataclass ``cls`` to ``parser``.

    Options left out on the command line are left out of the namespace
    (:func:`from_namespace` gives them their dataclass defaults).

    Args:
        parser: The parser (or subparser) to add to.
        cls: The dataclass.
        prefix: Put in front of each destination (for the fields of a nested dataclass).
        skip: Fields to leave out.
        presets: Named instances of ``cls`` whose values the help shows as the defaults.
    """
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    for f in dataclasses.fields(cls):
        opt = _option(f)
        if not f.init or f.name in skip:
            continue
        if opt.section:  # its options, under a heading of their own in the help
            group = parser.add_argument_group(f"{f.name} settings", docs.get(f.name))
            add_options(group, hints[f.name], prefix=prefix, skip=skip,
                        presets={k: getattr(v, f.name) for k, v in (presets or {}).items()})
            continue
        if opt.fields_of is not None:
            add_options(parser, opt.fields_of, prefix=f"{prefix}{f.name}.", skip=opt.skip,
                        presets=opt.presets() if opt.presets else None)
            continue
        kwargs = _argument_kwargs(f.name, hints[f.name], opt)
        help_text = docs.get(f.name, "").replace("``", "").replace("%", "%%")
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kwargs.setdefault("metavar", f.name.upper())
            parser.add_argument(prefix + f.name, help=help_text, **kwargs)  # positional
            continue
        help_text += _default_help(f, presets or {}).replace("%", "%%")
        if prefix and "action" not in kwargs:  # not INNER.NAME
            kwargs.setdefault("metavar", f.name.upper())
        flags = opt.flags or (f"--{f.name.replace('_', '-')}",)
        parser.add_argument(*flags, dest=prefix + f.name, default=argparse.SUPPRESS,
                            help=help_text, **kwargs)
        if opt.negated is not None:
            parser.add_argument(f"--no-{flags[-1].lstrip('-')}", dest=prefix + f.name,
                                action="store_const", const=opt.negated,
                                default=argparse.SUPPRESS,
                                help=f"same as {flags[-1]} {opt.negated}")


def _argument_kwargs(name: str, tp: Any, opt: Option) -> dict[str, Any]:
    """The argparse keyword arguments of a field: from its type, then its :class:`Option`."""
    if opt.count:
        return {"action": "count"}
    kwargs = _type_kwargs(tp)
    if opt.choices is not None:
        choices = opt.choices() if callable(opt.choices) else opt.choices
        kwargs.update(choices=tuple(choices), metavar=name.upper())
    if opt.const is not None:
        kwargs.update(nargs="?", const=opt.const)
    if opt.metavar is not None:
        kwargs["metavar"] = opt.metavar
    return kwargs


def _converted(tp: Any, value: Any) -> Any:
    """A parsed value as the field type holds it (lists as tuples, pairs as a dict)."""
    origin = typing.get_origin(_plain(tp))
    if value is None:
        return None
    if origin is tuple:
        return tuple(value)
    if origin is dict or _plain(tp) is dict:
        return dict(value)
    return value


def from_namespace(cls: type, ns: argparse.Namespace, *, prefix: str = "") -> Any:
    """The dataclass ``cls`` from a namespace parsed with :func:`add_options`.

    Args:
        cls: The dataclass.
        ns: The parsed namespace.
        prefix: As given to :func:`add_options`.

    Returns:
        An instance: the options given, the dataclass defaults for the others.
    """
    hints, values = typing.get_type_hints(cls), {}
    for f in dataclasses.fields(cls):
        opt = _option(f)
        if not f.init:
            continue
        if opt.section:
            values[f.name] = from_namespace(hints[f.name], ns, prefix=prefix)
            continue
        if opt.fields_of is not None:
            inner = f"{prefix}{f.name}."
            nested = flat_hints(opt.fields_of)
            values[f.name] = {key[len(inner):]: _converted(nested[key[len(inner):]], value)
                              for key, value in vars(ns).items() if key.startswith(inner)}
        elif hasattr(ns, prefix + f.name):
            values[f.name] = _converted(hints[f.name], getattr(ns, prefix + f.name))
    return cls(**values)


# --------------------------------------------------------------------------- spelling

#: How the settings named in messages are spelled now: None (Python names), else a function of
#: (name, value) giving the flag, or None for a setting that has none.
_SPELLING: contextvars.ContextVar[Callable[[str, Any], str | None] | None] = (
    contextvars.ContextVar("torchrl_fl.option.spelling", default=None))


def _flag_text(flag: str, value: Any, tp: Any) -> str:
    """``--flag VALUE`` as typed on the command line (``--flag``/``--no-flag`` for a bool)."""
    if _plain(tp) is bool and isinstance(value, bool):
        return flag if value else f"--no-{flag.lstrip('-')}"
    if value is None:
        return flag
    return f"{flag} {_shown(value) if isinstance(value, (list, tuple)) else value}"


def flag_spelling(cls: type, *, renamed: Mapping[str, str] | None = None,
                  fallback: Callable[[str, Any], str | None] | None = None,
                  ) -> Callable[[str, Any], str | None]:
    """The flags of the options :func:`add_options` makes for ``cls``, as a spelling.

    Args:
        cls: The argument dataclass of a command.
        renamed: Setting name -> field of ``cls`` that sets it (``total_frames`` ->
            ``frames``).
        fallback: Spells a setting that no field of ``cls`` has a flag for.

    Returns:
        ``spell(name, value)``: ``"--flag value"``, or the fallback's answer.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Args:
        ...     frames: int = 10
        ...     resume: bool = True
        >>> spell = flag_spelling(Args, renamed={"total_frames": "frames"})
        >>> spell("total_frames", -5), spell("resume", False), spell("lr", 1.0)
        ('--frames -5', '--no-resume', None)
    """
    flags: dict[str, tuple[str, Any]] = {}

    def collect(klass: type, skip: Collection[str] = ()) -> None:
        hints = typing.get_type_hints(klass)
        for f in dataclasses.fields(klass):
            opt = _option(f)
            if not f.init or f.name in skip:
                continue
            if opt.section:
                collect(hints[f.name], skip)
                continue
            if opt.fields_of is not None:
                collect(opt.fields_of, opt.skip)
                continue
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                continue  # a positional argument: no flag to name
            flags.setdefault(f.name, ((opt.flags or (f"--{f.name.replace('_', '-')}",))[-1],
                                      hints[f.name]))

    collect(cls)
    renamed = dict(renamed or {})

    def spell(name: str, value: Any) -> str | None:
        key = renamed.get(name, name)
        if key in flags:
            flag, tp = flags[key]
            return _flag_text(flag, value, tp)
        return fallback(name, value) if fallback is not None else None

    return spell


@contextlib.contextmanager
def spelled_as_flags(spell: Callable[[str, Any], str | None]) -> Iterator[None]:
    """Within the block, :func:`setting` and :func:`as_given` give command-line spellings.

    Processes forked inside the block keep the spelling, so a worker's message names
    the flag too.
    """
    token = _SPELLING.set(spell)
    try:
        yield
    finally:
        _SPELLING.reset(token)


def setting(name: str, value: Any) -> str:
    """A setting as its user gave it: its flag on the command line, ``name=value`` from Python.

    Example:
        >>> setting("total_frames", -5)
        'total_frames=-5'
        >>> with spelled_as_flags(lambda name, value: f"--frames {value}"):
        ...     setting("total_frames", -5)
        '--frames -5'
    """
    spell = _SPELLING.get()
    flag = spell(name, value) if spell is not None else None
    return f"{name}={value!r}" if flag is None else flag


def as_given(python: str, command: str) -> str:
    """``command`` (what a command-line user does) inside :func:`spelled_as_flags`, else ``python``.

    Example:
        >>> as_given("torchrl_fl.experiments.recipes.train", "torchrl-fl train")
        'torchrl_fl.experiments.recipes.train'
    """
    return python if _SPELLING.get() is None else command
