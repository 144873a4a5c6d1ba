"""
Writing constraints
===================

A constraint is a set of *prohibited* action sequences, written as a regular
expression over the names of the env's actions and compiled to a minimal DFA.
This tutorial covers:

- action alphabets: which symbol each action index stands for;
- the regex grammar over symbols, and the errors it gives;
- reading a DFA, as a table and as a picture;
- the paper's constraints as presets;
- combining constraints with ``|``, ``&`` and ``~``;
- dead ends, lookahead and shortest violating words;
- turning a DFA into a :class:`~torchrl_fl.Constraint` with torch tables.

Everything here except the last section is :mod:`torchrl_fl.automata`, which
is pure Python and NumPy: it never imports torch.
"""

######################################################################
# Action alphabets
# ----------------
#
# An :class:`~torchrl_fl.automata.ActionAlphabet` gives each action index a
# *symbol*. Symbols are names (letters, digits, ``_`` and ``-``), not single
# characters. ALE Breakout's four actions are ``NOOP FIRE RIGHT LEFT``:

from torchrl_fl.automata import ActionAlphabet, compile_regex, presets

breakout = ActionAlphabet(["n", "f", "r", "l"])
print(breakout.symbols, breakout.symbol_of(3), breakout.actions_of("r"))

######################################################################
# Several actions may share a symbol. Space Invaders has ``RIGHTFIRE`` and
# ``LEFTFIRE``; as in the paper, a move with fire is the same symbol as the
# move. :meth:`~torchrl_fl.automata.ActionAlphabet.from_action_meanings` reads
# ALE-style meanings:

space_invaders = ActionAlphabet.from_action_meanings(
    ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
)
print(space_invaders.action_symbols)
print(space_invaders.symbols, space_invaders.actions_of("l"))

######################################################################
# For the paper's games, :func:`~torchrl_fl.automata.presets.alphabet_for`
# reads the env's own action meanings (it registers the ALE and MinAtar ids
# itself). MinAtar Breakout has three actions:

minatar_breakout = presets.alphabet_for("MinAtar/Breakout-v1")
print(minatar_breakout)

######################################################################
# The regex grammar
# -----------------
#
# :func:`~torchrl_fl.automata.compile_regex` compiles a pattern over the given
# symbols to a minimal, complete DFA. Whitespace separates symbols. The
# paper's no-1D-dithering constraint, "never left, right, left, right":

dithering = compile_regex(".* (l r){2}", breakout.symbols)
print(dithering)
print(dithering.accepts("r r l r l r".split()), dithering.accepts("l r n l r".split()))

######################################################################
# The operators are those of Python's :mod:`re` over symbols: ``.`` (any
# symbol), ``|``, ``*``, ``+``, ``?``, ``{m}``, ``{m,n}``, ``{m,}``, ``{,n}``,
# classes ``[l r]`` and ``[^l r]``, plus intersection ``&`` and complement
# ``~``. A run of characters that is not a symbol but spells single-character
# symbols stands for them, so the paper's spelling works too:

print(compile_regex(".*(lr){2}", breakout.symbols) == dithering)

######################################################################
# Canonical numbering makes ``==`` a language comparison: two patterns for the
# same language compile to the *same* table. Multi-character symbols need
# spaces. MinAtar Seaquest has ``u`` and ``d``; the ALE version has diagonals
# ``ul ur dl dr`` as single symbols:

seaquest = presets.alphabet_for("ALE/Seaquest-v5")
print(seaquest.symbols)
print(compile_regex(".* ul dr", seaquest.symbols).accepts(["n", "ul", "dr"]))

######################################################################
# Errors name the bad value and what was expected; syntax errors give the
# position with a caret line:

from torchrl_fl.automata import RegexSyntaxError, UnknownSymbolError

for bad in [".* (l r", ".* (l x){2}", "l**"]:
    try:
        compile_regex(bad, breakout.symbols)
    except (RegexSyntaxError, UnknownSymbolError) as err:
        print(f"{type(err).__name__}: {err}\n")

######################################################################
# Reading a DFA
# -------------
#
# The DFA's states are numbered breadth-first from the start state ``0`` in
# symbol order; its accepting states are the *violations*. Row ``q`` of the
# transition table gives the next state for each symbol:

print("state ", "  ".join(dithering.symbols))
for q, row in enumerate(dithering.transitions.tolist()):
    tag = "violation" if q in dithering.accepting else ""
    print(f"{q:>5}  ", "  ".join(str(t) for t in row), " ", tag)

######################################################################
# Each state remembers the longest suffix of the actions so far that could
# still grow into ``l r l r``:

for word in ["", "l", "l r", "l r l", "l r l r"]:
    print(f"{word!r:>10} -> state {dithering.run(word.split())}")

######################################################################
# ``n`` and ``f`` send every state back to ``0``: they break the pattern. From
# the violation state, ``l`` leads back to the state of ``l r l``: the last
# three actions are again ``l r l``, so overlapping matches count (how many
# depends on the reset mode, see :doc:`/semantics`).

violation = dithering.run("l r l r".split())
print(dithering.step(violation, "l") == dithering.run("l r l".split()))

######################################################################
#
# :func:`~torchrl_fl.automata.draw_dfa` draws the automaton with
# matplotlib and networkx (no graphviz needed): the start state is green,
# violations red and dead ends grey; self-loops are listed at the bottom. Given
# ``ax=``, it draws on pyplot axes, which the page and the notebook display
# (without it, it returns a new ``Figure`` for
# :func:`~torchrl_fl.experiments.plot.save_figure`).

import matplotlib.pyplot as plt

from torchrl_fl.automata import draw_dfa

_, ax = plt.subplots(figsize=(7, 5), layout="constrained")
draw_dfa(dithering, title="no-1D-dithering over n f r l", ax=ax)
plt.show()

######################################################################
# Presets: the paper's constraints
# --------------------------------
#
# :mod:`~torchrl_fl.automata.presets` holds the paper's four constraints,
# built for whatever symbols a game has:

for name in presets.names():
    print(f"{name}: {presets.describe(name)}")

######################################################################
# :func:`~torchrl_fl.automata.presets.pattern` shows the regex a preset builds
# for an alphabet, and :func:`~torchrl_fl.automata.presets.build` compiles it.
# The paper omits its no-2D-dithering regex as "7320 characters long";
# ``torchrl_fl`` builds it from the definition (2, 3 or 4 moves that sum to no
# displacement) for each game's moves:

for game in ["MinAtar/Seaquest-v1", "ALE/Seaquest-v5"]:
    symbols = presets.alphabet_for(game).symbols
    dfa = presets.build("no-2d-dithering", symbols)
    length = len(presets.pattern("no-2d-dithering", symbols))
    print(f"{game}: {dfa.num_states} states, pattern of {length} characters")

print(presets.pattern("no-2d-overactuating", seaquest.symbols))

######################################################################
# Combining constraints
# ---------------------
#
# DFAs over the same symbols combine with operators; results are minimal.
#
# - ``a | b`` prohibits what either prohibits: obeying both constraints.
# - ``a & b`` prohibits only what both prohibit.
# - ``~a`` prohibits exactly what ``a`` allows.
#
# One DFA for both of the paper's 1D constraints:

overactuating = presets.build("no-1d-overactuating", breakout.symbols)
both = dithering | overactuating
print(both)
print(both.is_equivalent(compile_regex(".* (l r){2} | .* (l{4} | r{4})", breakout.symbols)))

######################################################################
# Inside a pattern, ``&`` and ``~`` carve exceptions: "four lefts in a row,
# unless they come right after a fire":

exception = compile_regex(".* l{4} & ~(.* f l{4})", breakout.symbols)
for word in ["n l l l l", "f l l l l", "f l l l l l"]:
    print(f"{word!r:>14} violates: {exception.accepts(word.split())}")

print((exception & ~overactuating).is_empty())  # every violation of it is an overactuation

######################################################################
# Dead ends and shortest violating words
# --------------------------------------
#
# :meth:`~torchrl_fl.automata.DFA.shortest_violating_word` gives, from a
# state, the shortest non-empty action sequence into a violation, and
# :meth:`~torchrl_fl.automata.DFA.distance_to_violation` its length for every
# state. They tell how close to a violation each DFA state is:

for q in range(dithering.num_states):
    print(q, dithering.shortest_violating_word(q))
print(dithering.distance_to_violation())

######################################################################
# A *dead end* is a state from which **every** continuation eventually
# violates. The paper's constraints have none on the games' alphabets (``n``
# always breaks the pattern), but a constraint on an env without a no-op can.
# CartPole has only ``l`` and ``r``. Prohibit two lefts in a row *and*
# dithering:

cartpole = ActionAlphabet(["l", "r"], action_names=["push left", "push right"])
strict = compile_regex(".* l l | .* (l r){2}", cartpole.symbols)
print(strict, "dead ends:", sorted(strict.dead_ends()))
stuck = strict.run("l r l".split())
print("state after 'l r l':", stuck, "is a dead end:", stuck in strict.dead_ends())

######################################################################
# After ``l r l`` the agent is stuck: ``l`` makes ``l l`` and ``r`` makes
# ``l r l r``. The paper's one-step enforcer only checks the next action, so
# after ``l r`` it happily plays ``l`` and must violate one step later. The
# *lookahead* rule allows only actions into safe states:

after_lr = strict.run("l r".split())
one_step_rows = strict.allowed_table(cartpole, lookahead=False)
lookahead_rows = strict.allowed_table(cartpole, lookahead=True)
print("after 'l r', allowed [l, r]: one-step", one_step_rows[after_lr].tolist(),
      "lookahead", lookahead_rows[after_lr].tolist())
_, ax = plt.subplots(figsize=(7, 5), layout="constrained")
draw_dfa(strict, title="never l l, never l r l r (CartPole: no no-op)", ax=ax)
plt.show()

######################################################################
# The same dead end appears when the two rules are *separate* constraints,
# although each one alone has none: it lives in their product.
# :func:`~torchrl_fl.automata.product_allowed_table` computes the lookahead
# exactly on the product; the joint state index is row-major over the
# constraints' states:

import numpy as np

from torchrl_fl.automata import product_allowed_table

no_ll = compile_regex(".* l l", cartpole.symbols)
no_dither = compile_regex(".* (l r){2}", cartpole.symbols)
print("dead ends alone:", sorted(no_ll.dead_ends()), sorted(no_dither.dead_ends()))
joint = product_allowed_table([no_ll, no_dither], cartpole)
one_step = product_allowed_table([no_ll, no_dither], cartpole, lookahead=False)
for index in np.flatnonzero((joint != one_step).any(axis=1)):
    states = np.unravel_index(index, (no_ll.num_states, no_dither.num_states))
    print(f"joint state {index} = {tuple(int(s) for s in states)}: "
          f"one-step {one_step[index].tolist()}, lookahead {joint[index].tolist()}")

print("joint state after 'l r':", (no_ll.run("l r".split()), no_dither.run("l r".split())))

######################################################################
# The rules differ in two joint states. ``(0, 2)`` is the one reached by
# ``l r``: the lookahead forbids ``l`` there. ``(0, 4)`` has the dithering
# DFA in its accepting state, where a ``reset="none"`` monitor stays after a
# violation; ``l`` from there leads to the same joint dead end. The table is
# the product safety game solved on every joint state, so it is exact there
# too. The :class:`~torchrl_fl.ConstraintEnforcer` uses this product table by
# default (``lookahead=True``).
#
# From DFAs to constraints
# ------------------------
#
# A :class:`~torchrl_fl.Constraint` adds a name, an alphabet, a penalty and a
# reset mode, and turns the DFA into torch tables indexed by ``(state,
# action)``: next state, violation, and the actions allowed next.

from torchrl_fl import Constraint

c = Constraint.from_regex("strict", ".* l l | .* (l r){2}", cartpole, penalty=-10.0)
print(c)
print(c.transition_table)
print(c.mask_table)

######################################################################
# The mask is never all False. When no action leads to a safe state, the row
# falls back to the one-step rule, and if that is empty too, to all actions
# (see :doc:`/semantics`). :attr:`~torchrl_fl.Constraint.mask_fallback` says
# which rows fell back (``1``: one-step, ``2``: all actions). Prohibiting
# ``r r`` as well leaves no safe state at all:

stricter = Constraint.from_regex("stricter", ".* l l | .* r r | .* (l r){2}", cartpole)
print("fallback level per state:", stricter.mask_fallback.tolist())
print(stricter.mask_table)

######################################################################
# Presets become constraints for an env in one call, with the paper's penalty
# for training:

c = Constraint.from_preset("no-1d-dithering", env="MinAtar/Breakout-v1", penalty=-1000.0)
print(c.name, c.alphabet.action_names, c.state_key)
