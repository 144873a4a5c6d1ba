from __future__ import annotations

import argparse
import dataclasses
from typing import Any, Literal

import pytest

from torchrl_fl.experiments.flags import add_options, field_docs, from_namespace, option


@dataclasses.dataclass
class Inner:
    rate: float = 0.5
    """Step size."""
    tags: tuple[str, ...] = ("a",)
    """Labels."""


@dataclasses.dataclass
class Synthetic:
    target: str
    """Where to go."""
    count: int = 3
    """How many."""
    fast: bool = False
    """Go fast."""
    seeds: tuple[int, ...] = (0, 1)
    """Seeds."""
    mode: Literal["up", "down"] = option("up", const="down", negated="up")
    """Direction."""
    color: str = option("red", choices=lambda: ("red", "blue"))
    """Color from a registry."""
    out: str | None = option(None, flags=("-o", "--out"))
    """Output file."""
    extra: dict[str, Any] = option(default_factory=dict, flags=("--set",))
    """KEY=VALUE pairs."""
    inner: dict[str, Any] = option(default_factory=dict, fields_of=Inner)
    """Fields of Inner."""


def parser_for(cls: type) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(exit_on_error=False)
    add_options(parser, cls)
    return parser


def test_field_docs_are_the_docstrings_under_the_fields():
    assert field_docs(Inner) == {"rate": "Step size.", "tags": "Labels."}


def test_defaults_when_nothing_is_given():
    assert from_namespace(Synthetic, parser_for(Synthetic).parse_args(["there"])) == Synthetic(
        target="there")


def test_each_type_becomes_its_option():
    ns = parser_for(Synthetic).parse_args([
        "there", "--count", "5", "--fast", "--seeds", "4", "5", "--mode", "--color", "blue",
        "-o", "f.txt", "--set", "lr=1e-3", "--set", "name=x", "--rate", "2", "--tags", "b", "c"])
    assert from_namespace(Synthetic, ns) == Synthetic(
        target="there", count=5, fast=True, seeds=(4, 5), mode="down", color="blue",
        out="f.txt", extra={"lr": 1e-3, "name": "x"}, inner={"rate": 2.0, "tags": ("b", "c")})
    ns = parser_for(Synthetic).parse_args(["there", "--no-fast", "--mode", "down", "--no-mode"])
    assert from_namespace(Synthetic, ns) == Synthetic(target="there", mode="up")


@pytest.mark.parametrize("argv", [["x", "--color", "green"], ["x", "--mode", "left"],
                                  ["x", "--count", "many"], ["x", "--set", "lr"]])
def test_bad_values_are_parse_errors(argv):
    with pytest.raises(argparse.ArgumentError):
        parser_for(Synthetic).parse_known_args(argv)


def test_a_field_without_default_is_a_required_positional(capsys):
    with pytest.raises(SystemExit):
        parser_for(Synthetic).parse_args([])
    assert "required: TARGET" in capsys.readouterr().err


def test_help_is_the_field_doc_with_the_default():
    helps = {a.dest: a.help for a in parser_for(Synthetic)._actions}
    assert helps["target"] == "Where to go."
    assert helps["count"] == "How many. (default: 3)"
    assert helps["seeds"] == "Seeds. (default: 0 1)"
    assert helps["out"] == "Output file."  # no default shown for None
    assert helps["inner.rate"] == "Step size. (default: 0.5)"
    assert "--rate RATE" in parser_for(Synthetic).format_usage()
