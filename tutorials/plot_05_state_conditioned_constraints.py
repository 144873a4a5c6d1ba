"""
State-conditioned constraints
=============================

An action-only constraint says "never move left, right, left, right". A
*state-conditioned* constraint also reads what the agent sees: "never fire
while no alien is above the cannon", "never surface without a diver". The
symbol of step :math:`t` is the action's symbol together with the *labels* of
the observation in which the action was chosen (see the Semantics page).
This tutorial covers:

- declaring propositions, and which of them cannot hold together;
- guards in patterns: ``f<!alien-above>``, ``[l r]<bullet-near>``, ``<x>``;
- reading and drawing the DFA, with guard labels on its edges;
- the one-step mask and the safety-game lookahead;
- labelling a MinAtar env with :class:`~torchrl_fl.transforms.Labeler`,
  monitoring it, and enforcing the constraint.
"""

######################################################################
# Propositions
# ------------
#
# A :class:`~torchrl_fl.automata.Propositions` names the facts a labeling
# function computes from the observation. Groups declared ``exclusive`` hold
# at most one at a time; their impossible combinations never enter an
# alphabet:

from torchrl_fl.automata import Propositions, compile_guarded

props = Propositions(["ball-left", "ball-right", "ball-low"],
                     exclusive=[["ball-left", "ball-right"]])
print(props.minterms(["ball-left", "ball-right"]))

######################################################################
# Guards
# ------
#
# A guard in angle brackets tests the labels of one step. It follows a
# symbol, ``.`` or a class with no blank in between; alone it tests any
# action. Inside, ``!``, ``&``, ``|`` and parentheses combine propositions.
# "Never move away from a low ball", over MinAtar Breakout's ``n l r``:

away = compile_guarded(".* (l<ball-right & ball-low> | r<ball-left & ball-low>)",
                       ["n", "l", "r"], props)
print(away)
print(away.accepts([("n", set()), ("l", {"ball-right", "ball-low"})]))
print(away.accepts([("l", {"ball-right"})]))  # the ball is still high: fine

######################################################################
# Only the propositions a pattern names enter its alphabet: a step symbol is
# an action symbol with a *minterm* (one truth assignment) of those. Here
# three propositions, of which two are exclusive, give 6 minterms, and 3
# actions give 18 step symbols. A pattern without guards gives exactly the
# DFA it gives without propositions.

print(away.used, away.num_labels, len(away.dfa.symbols), away.dfa.symbols[:4])

######################################################################
# A sequence mixed with a state condition: dithering counts only while no
# enemy bullet is near (Space Invaders' ``n l r f``). ``&`` intersects the
# languages: the last four steps are ``l r l r`` *and* were all taken with no
# bullet near.

si = Propositions(["alien-above", "bullet-near"])
dodge = compile_guarded(".* (l r){2} & .* <!bullet-near>{4}", ["n", "l", "r", "f"], si)
word = [("l", set()), ("r", set()), ("l", set()), ("r", set())]
print(dodge.accepts(word), dodge.accepts(word[:3] + [("r", {"bullet-near"})]))

######################################################################
# Reading and drawing the DFA
# ---------------------------
#
# Edges are labelled with the actions that take them and, where it matters,
# the guard under which they do. :func:`~torchrl_fl.automata.draw_dfa`
# draws them (and :meth:`~torchrl_fl.automata.LabeledDFA.to_dot` writes
# Graphviz):

import matplotlib.pyplot as plt

from torchrl_fl.automata import draw_dfa

blind = compile_guarded(".* f<!alien-above>", ["n", "l", "r", "f"], si)
print(blind.edge_labels())
fig, ax = plt.subplots(figsize=(6, 4))
draw_dfa(blind, ax=ax, title="never fire while no alien is above")
plt.show()

######################################################################
# Masks: one step and the safety game
# -----------------------------------
#
# The monitor knows the labels of the observation the next action is chosen
# in, so the one-step mask is exact. Future labels are unknown, so the
# lookahead mask solves a safety game: the environment picks the labels, the
# agent the action, and an action is allowed only if, *whatever the labels
# turn out to be*, the agent can avoid every violation afterwards. "After a
# NOOP under ``x``, no step may be under ``x``" cannot be kept if the env
# keeps ``x`` on, so a NOOP under ``x`` is masked with lookahead only:

from torchrl_fl.automata import ActionAlphabet

trap = compile_guarded(".* n<x> <x>", ["n", "f"], Propositions(["x"]))
alphabet = ActionAlphabet(["n", "f"])
one_step = trap.allowed_table(alphabet, lookahead=False)[trap.start]
lookahead = trap.allowed_table(alphabet, lookahead=True)[trap.start]
print(f"under x, allowed [n, f]: one-step {one_step[1].tolist()} lookahead "
      f"{lookahead[1].tolist()}")

######################################################################
# Labels, monitor and enforcer on MinAtar
# ---------------------------------------
#
# :class:`~torchrl_fl.transforms.MinAtarLabels` reads the propositions of the
# MinAtar games from their observation channels;
# :class:`~torchrl_fl.transforms.Labeler` writes them as bool entries
# ``("labels", name)`` next to the observation. Put it before the monitor.
# The state-conditioned presets (``torchrl-fl constraints list``) come with
# them:

import gymnasium
import minatar.gym
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical
from torchrl.envs import Compose, GymEnv, TransformedEnv

from torchrl_fl import Constraint, ConstraintEnforcer, ConstraintMonitor
from torchrl_fl.transforms import Labeler, MinAtarLabels

if "MinAtar/SpaceInvaders-v1" not in gymnasium.registry:
    minatar.gym.register_envs()
c = Constraint.from_preset("si-no-blind-fire", env="MinAtar/SpaceInvaders-v1")
env = TransformedEnv(
    GymEnv("MinAtar/SpaceInvaders-v1", categorical_action_encoding=True),
    Compose(Labeler(MinAtarLabels.propositions("space_invaders"),
                    MinAtarLabels("space_invaders")),
            ConstraintMonitor(c)),
)
torch.manual_seed(0)
env.set_seed(0)
rollout = env.rollout(200, break_when_any_done=False)
fired = rollout["action"] == 3
blind_shots = fired & ~rollout["labels", "alien-above"].squeeze(-1)
violations = rollout["next", "constraints", "si-no-blind-fire", "violation"].squeeze(-1)
print(f"random play: {int(blind_shots.sum())} blind shots, {int(violations.sum())} violations")

######################################################################
# The violation of step :math:`t` is read from the labels at the root of that
# step (the observation the shot was fired in), so the two counts agree. The
# enforcer reads the same labels and never fires blind:

q_values = TensorDictModule(lambda obs: torch.randn(*obs.shape[:-3], 4), ["observation"],
                            ["action_value"])
enforcer = ConstraintEnforcer(q_values, [c], spec=Categorical(4))
env.set_seed(0)
enforced = env.rollout(200, enforcer, break_when_any_done=False)
count = int(enforced["next", "constraints", "si-no-blind-fire", "violation"].sum())
print(f"violations with the enforcer: {count}")
