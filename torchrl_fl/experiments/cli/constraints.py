"""``torchrl-fl constraints list`` and ``constraints describe``: the preset constraints.

``list`` prints every preset with its description; ``describe`` prints one
preset's DFA on a game (states, dead ends, shortest violating word; for a
state-conditioned preset, its guard labels) and can write it as DOT or PNG.
"""

from __future__ import annotations

from typing import Any

from torchrl_fl.automata import draw_dfa, presets
from torchrl_fl.experiments.cli.arguments import (
    ConstraintsDescribeArgs,
    ConstraintsListArgs,
    UsageError,
)
from torchrl_fl.experiments.cli.checks import check_destination, check_game_constraints
from torchrl_fl.experiments.files import atomic_write_text
from torchrl_fl.experiments.plot import save_figure

__all__ = ["cmd_constraints_describe", "cmd_constraints_list"]


def cmd_constraints_list(args: ConstraintsListArgs) -> int:
    """List the preset constraints, each with its description."""
    width = max(len(n) for n in presets.names() + presets.state_conditioned_names())
    for name in presets.names():
        print(f"{name:<{width}}  {presets.describe(name)}")
    print("\nState-conditioned (each on its own game only, [--game], labelled by its labeler):")
    for name in presets.state_conditioned_names():
        game, pattern, why = presets.state_conditioned(name)
        print(f"{name:<{width}}  [{presets.labeling_of(name).envs[-1]}] {pattern!r}: {why}")
    return 0


def _check_drawing_destinations(args: ConstraintsDescribeArgs) -> None:
    for path, flag in ((args.dot, "--dot"), (args.png, "--png")):
        if path is not None:
            check_destination(path, flag)


def _write_drawings(args: ConstraintsDescribeArgs, dfa: Any) -> None:
    """Write the DFA as DOT (``--dot``) and as a PNG drawing (``--png``), if asked."""
    if args.dot:
        print(f"wrote {atomic_write_text(args.dot, dfa.to_dot() + chr(10))}")
    if args.png:
        fig = draw_dfa(dfa, title=f"{args.name} on {args.game}: {dfa.num_states} states")
        print(f"wrote {save_figure(fig, args.png)}")


def _describe_state_conditioned(args: ConstraintsDescribeArgs) -> int:
    """``constraints describe`` for a state-conditioned preset: its DFA with guard labels."""
    from torchrl_fl import Constraint  # lazy: the constraint's tables import torch

    _check_drawing_destinations(args)
    game, pattern, why = presets.state_conditioned(args.name)
    check_game_constraints(args.game, [args.name])  # its game, in --game terms
    try:
        ldfa = Constraint.from_preset(args.name, env=args.game).dfa
    except ValueError as error:
        raise UsageError(f"On {args.game!r} ({args.name!r} is a preset for the labels of "
                         f"{game!r}): {error}") from None
    print(f"constraint: {args.name} on {args.game} (labels: {game})")
    print(f"pattern: {pattern}")
    print(f"why: {why}")
    print(f"propositions used: {' '.join(ldfa.used)} ({ldfa.num_labels} possible labellings)")
    print(f"states: {ldfa.num_states}")
    print(f"start: {ldfa.start}")
    print(f"accepting (violation) states: {sorted(ldfa.accepting)}")
    losing = sorted(set(range(ldfa.num_states)) - ldfa.winning_states() - ldfa.accepting)
    print(f"losing states (some labels force a violation): {losing}")
    for (q, t), label in ldfa.edge_labels().items():
        print(f"  {q} -> {t}: {label}")
    _write_drawings(args, ldfa)
    return 0


def cmd_constraints_describe(args: ConstraintsDescribeArgs) -> int:
    """Describe the DFA of a preset on a game; optionally write it as DOT or PNG."""
    if args.name in presets.state_conditioned_names():
        return _describe_state_conditioned(args)
    check_game_constraints(args.game, [args.name])
    _check_drawing_destinations(args)
    alphabet = presets.alphabet_for(args.game)
    dfa = presets.build(args.name, alphabet)
    word = dfa.shortest_violating_word()
    mapping = ", ".join(f"{i}:{n}={s}" for i, (n, s) in
                        enumerate(zip(alphabet.action_names, alphabet.action_symbols,
                                      strict=True)))
    print(f"constraint: {args.name} on {args.game}")
    print(f"description: {presets.describe(args.name, alphabet)}")  # its own moves
    print(f"actions: {mapping}")
    print(f"symbols: {' '.join(dfa.symbols)}")
    print(f"states: {dfa.num_states}")
    print(f"start: {dfa.start}")
    print(f"accepting (violation) states: {sorted(dfa.accepting)}")
    print(f"dead-end states: {sorted(dfa.dead_ends())}")
    print("shortest violating word: " + ("none" if word is None else " ".join(word)))
    _write_drawings(args, dfa)
    return 0
