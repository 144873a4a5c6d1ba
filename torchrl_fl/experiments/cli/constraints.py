"""``torchrl-fl constraints list`` and ``constraints describe``: presets and custom regexes.

``list`` prints every preset with its description; ``describe`` prints the DFA
of one preset or ``NAME=PATTERN`` regex over a game's actions, or over the
action names ``--actions`` gives (states, dead ends, shortest violating word;
for a state-conditioned preset, its guard labels) and can write it as DOT or PNG.
"""

from __future__ import annotations

from typing import Any

from torchrl_fl.automata import draw_dfa, presets
from torchrl_fl.experiments.cli.arguments import (
    ConstraintsDescribeArgs,
    ConstraintsListArgs,
    UsageError,
)
from torchrl_fl.experiments.cli.checks import (
    alphabet_of,
    check_destination,
    check_game_constraints,
    custom_dfa,
)
from torchrl_fl.experiments.config import constraint_spec
from torchrl_fl.experiments.files import atomic_write_text
from torchrl_fl.experiments.plot import save_figure

__all__ = ["DEFAULT_GAME", "cmd_constraints_describe", "cmd_constraints_list"]

#: The game ``describe`` reads when given neither ``--game`` nor ``--actions``.
DEFAULT_GAME = "MinAtar/Breakout-v1"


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


def _write_drawings(args: ConstraintsDescribeArgs, dfa: Any, title: str) -> None:
    """Write the DFA as DOT (``--dot``) and as a PNG drawing (``--png``), if asked."""
    if args.dot:
        print(f"wrote {atomic_write_text(args.dot, dfa.to_dot() + chr(10))}")
    if args.png:
        fig = draw_dfa(dfa, title=f"{title}: {dfa.num_states} states")
        print(f"wrote {save_figure(fig, args.png)}")


def _describe_state_conditioned(args: ConstraintsDescribeArgs) -> int:
    """``constraints describe`` for a state-conditioned preset: its DFA with guard labels."""
    from torchrl_fl import Constraint  # lazy: the constraint's tables import torch

    _check_drawing_destinations(args)
    on = args.game or DEFAULT_GAME
    if args.actions is not None:
        raise UsageError(f"{args.name!r} is a state-conditioned preset, over the actions and "
                         "labels of its own game: give --game, not --actions.")
    game, pattern, why = presets.state_conditioned(args.name)
    check_game_constraints(on, [args.name])  # its game, in --game terms
    try:
        ldfa = Constraint.from_preset(args.name, env=on).dfa
    except ValueError as error:
        raise UsageError(f"On {on!r} ({args.name!r} is a preset for the labels of "
                         f"{game!r}): {error}") from None
    print(f"constraint: {args.name} on {on} (labels: {game})")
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
    _write_drawings(args, ldfa, f"{args.name} on {on}")
    return 0


def cmd_constraints_describe(args: ConstraintsDescribeArgs) -> int:
    """Describe the DFA of a preset or NAME=PATTERN regex on a game; optionally draw it.

    The alphabet is the game's action meanings (--game, default MinAtar/Breakout-v1),
    or the action names --actions gives (with --game, one per action of the env; alone,
    the alphabet itself). Written as DOT or PNG with --dot and --png.
    """
    name, pattern = constraint_spec(args.name)  # ConfigError: a bad NAME=
    if pattern is None and name in presets.state_conditioned_names():
        return _describe_state_conditioned(args)
    game = args.game if args.game is not None or args.actions is not None else DEFAULT_GAME
    if pattern is None:
        if game is not None:
            check_game_constraints(game, [name], args.actions)
        else:  # the preset over the names --actions gives
            try:
                presets.check_applies(name, None, alphabet_of(None, args.actions))
            except ValueError as error:
                raise UsageError(str(error)) from None
    _check_drawing_destinations(args)
    alphabet = alphabet_of(game, args.actions)
    if pattern is None:
        dfa = presets.build(name, alphabet)
        description = presets.describe(name, alphabet)  # its own moves
    else:
        dfa = custom_dfa(name, pattern, alphabet)
        description = (f"A custom constraint: no action sequence matching {pattern!r} (over the "
                       "actions' symbols below).")
    word = dfa.shortest_violating_word()
    mapping = ", ".join(f"{i}:{n}={s}" for i, (n, s) in
                        enumerate(zip(alphabet.action_names, alphabet.action_symbols,
                                      strict=True)))
    on = f"{name} on {game}" if game is not None else name
    print(f"constraint: {on}")
    if pattern is not None:
        print(f"pattern: {pattern}")
    print(f"description: {description}")
    print(f"actions: {mapping}")
    print(f"symbols: {' '.join(dfa.symbols)}")
    print(f"states: {dfa.num_states}")
    print(f"start: {dfa.start}")
    print(f"accepting (violation) states: {sorted(dfa.accepting)}")
    print(f"dead-end states: {sorted(dfa.dead_ends())}")
    print("shortest violating word: " + ("none" if word is None else " ".join(word)))
    _write_drawings(args, dfa, on)
    return 0
