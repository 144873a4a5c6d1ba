"""The base class of every error torchrl_fl raises on purpose.

Catch :class:`TorchrlFLError` to handle a bad value given to any part of the
package (an alphabet, a regex, a constraint, a config, a results file, a study
file, a command-line argument) and let everything else surface with its
traceback. It is a :class:`ValueError`, so code that catches ``ValueError``
keeps working. This module imports nothing, so the torch-free automata core
can use it.

Example:
    >>> from torchrl_fl import TorchrlFLError
    >>> from torchrl_fl.automata import AlphabetError, compile_regex
    >>> issubclass(AlphabetError, TorchrlFLError)
    True
    >>> try:
    ...     compile_regex("l r", ["l", "l"])
    ... except TorchrlFLError as error:
    ...     print(type(error).__name__)
    AlphabetError
"""

from __future__ import annotations

__all__ = ["TorchrlFLError"]


class TorchrlFLError(ValueError):
    """A value torchrl_fl cannot use; the message names it and says what was expected."""
