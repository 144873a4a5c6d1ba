"""The Lagrange multiplier's update rules, by name (plain Python, no torch).

:class:`~torchrl_fl.objectives.LagrangeMultiplier` takes one of these as its
``method``; configs check a name against this tuple without importing torch.

Example:
    >>> MULTIPLIER_METHODS
    ('gradient', 'pid')
"""

from __future__ import annotations

__all__ = ["MULTIPLIER_METHODS"]

#: Multiplier updates: projected gradient ascent, or a PID controller on the cost.
MULTIPLIER_METHODS: tuple[str, ...] = ("gradient", "pid")
