"""Torch-free automata core: action alphabets, regexes over symbols and DFAs.

Importing this package never imports torch; :func:`node2vec_embedding` (which
trains in torch) is loaded only when first used. Nor does it import the paper's
games (:mod:`torchrl_fl.games`): :mod:`~torchrl_fl.automata.presets` loads
their ids, alphabets and state-conditioned presets when first reached.

Example:
    >>> from torchrl_fl.automata import ActionAlphabet, DFA
    >>> alphabet = ActionAlphabet(["n", "f", "r", "l"])
    >>> alphabet.symbol_of(3)
    'l'
"""

from __future__ import annotations

from typing import Any

from . import presets
from .alphabet import ActionAlphabet, check_symbol, check_symbols
from .dfa import DFA, product_allowed_table
from .drawing import draw_dfa
from .errors import (
    AlphabetError,
    AutomataError,
    RegexSyntaxError,
    StateLimitError,
    UnknownSymbolError,
)
from .labeled import LabeledDFA, product_game, winning_mask
from .partition import ActionPartition
from .propositions import PropositionError, Propositions, UnknownPropositionError
from .regex import compile_guarded, compile_regex

__all__ = [
    "DFA",
    "ActionAlphabet",
    "ActionPartition",
    "AlphabetError",
    "AutomataError",
    "LabeledDFA",
    "PropositionError",
    "Propositions",
    "RegexSyntaxError",
    "StateLimitError",
    "UnknownPropositionError",
    "UnknownSymbolError",
    "check_symbol",
    "check_symbols",
    "compile_guarded",
    "compile_regex",
    "draw_dfa",
    "node2vec_embedding",
    "presets",
    "product_allowed_table",
    "product_game",
    "winning_mask",
]


def __getattr__(name: str) -> Any:
    # Lazy: the embedding module trains in torch, which this package must not import.
    if name == "node2vec_embedding":
        from .embedding import node2vec_embedding

        return node2vec_embedding
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
