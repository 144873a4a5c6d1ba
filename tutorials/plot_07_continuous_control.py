"""
Constrain a continuous-control agent
====================================

Continuous-control agents act with vectors of torques, not action indices. To
constrain their action *sequences*, cut the action box into cells and name
each cell: the cells are then the alphabet, and everything the discrete
actions have (the DFA, the monitor, shaping, the cost, the lookahead) works on
them unchanged. For exact enforcement,
:class:`~torchrl_fl.ActionProjection` moves each action to the nearest point
of the cells the constraint allows. This tutorial constrains
``HalfCheetah-v5`` in a few lines:

- a sign partition of one joint's torque, and its boundary rule;
- the follow-up paper's dithering constraint over it;
- monitoring a Gaussian policy;
- enforcing the constraint with the projection, and how often it intervened;
- what a learner learns from: the policy's own action and its log-probability.
"""

######################################################################
# Cells from a partition
# ----------------------
#
# The follow-up paper (*Formal Language Constraints for Markov Decision
# Processes*) reads the sign of one joint's torque: the back thigh, joint 0
# of HalfCheetah's six. :meth:`ActionPartition.sign
# <torchrl_fl.automata.ActionPartition.sign>` cuts that dimension at 0 into
# two cells, ``n`` (negative) and ``p`` (the rest); the other five
# dimensions are free. A value on a threshold belongs to the upper cell, so
# zero torque is ``p``:

import numpy as np

from torchrl_fl import ActionPartition

sign = ActionPartition.sign(0, negative="n", positive="p", action_dim=6)
print(sign.action_symbols, sign.action_names)
torques = np.zeros((3, 6))
torques[:, 0] = [-0.3, 0.0, 0.7]  # joint 0's torque; the others 0
print("cells:", sign.cell_of(torques).tolist())

######################################################################
# A constraint over the cells
# ---------------------------
#
# The partition is an :class:`~torchrl_fl.automata.ActionAlphabet` whose
# actions are its cells, so a constraint is written as for discrete actions.
# Dithering: the torque's sign flipped at each of the last six steps. The
# DFA over ``n p`` is minimal and complete, as always:

from torchrl_fl import Constraint

no_dithering = Constraint.from_regex("no-dithering", ".* ((p n){3} | (n p){3})", sign)
print(no_dithering.dfa.num_states, "states")
print(no_dithering.dfa.accepts(list("ppnpnpn")), no_dithering.dfa.accepts(list("pnpnpp")))

######################################################################
# This is the follow-up paper's HalfCheetah constraint (its ``(23){3}|(32){3}``
# over the signs ``2`` and ``3``), which is also a preset, with the joint as
# a parameter. The preset reads the env's action space, and its description
# says where it comes from and what it forbids:

import textwrap

from torchrl_fl.automata import presets

preset = Constraint.from_preset("halfcheetah-dithering", env="HalfCheetah-v5", joint=0)
print("the preset's DFA is ours:", preset.dfa == no_dithering.dfa)
print(textwrap.fill(presets.describe("halfcheetah-dithering"), 76))

######################################################################
# Monitoring a Gaussian policy
# ----------------------------
#
# :class:`~torchrl_fl.ConstraintMonitor` reads the env's ``Bounded`` action
# spec and steps the DFA with the cell of every action. The policy is an
# untrained network with a ``TanhNormal`` head, as PPO and SAC use, started
# at mean 0 (so each torque's sign is a coin flip, as an agent's early
# exploration is). HalfCheetah's observation is float64: ``DoubleToFloat``
# casts it for the network. ``env.rollout`` acts with the distribution's
# mean unless told to sample, as TorchRL's collectors do:

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import Compose, DoubleToFloat, ExplorationType, GymEnv, TransformedEnv
from torchrl.envs.utils import set_exploration_type
from torchrl.modules import NormalParamExtractor, ProbabilisticActor, TanhNormal

from torchrl_fl import ConstraintMonitor

STEPS = 1000  # one HalfCheetah episode
torch.manual_seed(0)
monitored = TransformedEnv(GymEnv("HalfCheetah-v5"),
                           Compose(DoubleToFloat(), ConstraintMonitor(no_dithering)))
layer = nn.Linear(17, 12)
nn.init.zeros_(layer.weight)
nn.init.zeros_(layer.bias)  # mean 0; scale 1 (NormalParamExtractor's biased softplus)
network = TensorDictModule(nn.Sequential(layer, NormalParamExtractor()),
                           ["observation"], ["loc", "scale"])
policy = ProbabilisticActor(network, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                            distribution_kwargs={"low": -1.0, "high": 1.0},
                            return_log_prob=True, spec=monitored.action_spec)

monitored.set_seed(0)
with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # sample
    free = monitored.rollout(STEPS, policy, break_when_any_done=False)
violations = int(free["next", "constraints", "no-dithering", "violation"].sum())
print(f"violations without the projection: {violations} in {STEPS} steps")

######################################################################
# Enforcing it: the projection
# ----------------------------
#
# :class:`~torchrl_fl.ActionProjection`, placed outermost (after the
# monitor), reads the policy's action before the env steps, computes the
# cells its constraints allow next (the same lookahead as the discrete
# enforcer's), and passes down the nearest point of those cells: here, a
# torque on the other side of 0 is clamped to the boundary (0.0 for ``p``,
# ``-finfo.tiny``, the largest normal float below 0, for ``n``). An allowed
# action passes unchanged.

from torchrl_fl import ActionProjection

shielded = TransformedEnv(GymEnv("HalfCheetah-v5"), Compose(
    DoubleToFloat(), ConstraintMonitor(no_dithering), ActionProjection([no_dithering])))
shielded.set_seed(0)
torch.manual_seed(0)
with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
    run = shielded.rollout(STEPS, policy, break_when_any_done=False)
count = int(run["next", "constraints", "no-dithering", "violation"].sum())
moved = run["next", "constraints", "projected"].squeeze(-1)
executed = run["next", "constraints", "executed_action"]
print(f"violations with the projection: {count}")
print(f"projected: {int(moved.sum())} of {STEPS} steps ({moved.float().mean():.1%})")
shift = (executed - run["action"])[moved]
print(f"moved joints: {sorted(set(shift.nonzero()[:, 1].tolist()))}, mean |shift| "
      f"{shift[:, 0].abs().mean():.3f}")

######################################################################
# The monitor stepped on the executed action, so its count is the env's; the
# rollout's ``"action"`` is still the policy's. The plot shows joint 0's
# torque as the policy chose it and as the env executed it, over the 60
# steps with the most projections:

import matplotlib.pyplot as plt

window = 60
busiest = int(moved.float().unfold(0, window, 1).sum(-1).argmax())
steps = torch.arange(busiest, busiest + window)
fig, ax = plt.subplots(figsize=(7, 3.2))
ax.axhline(0.0, color="0.7", lw=0.8)
ax.plot(steps, run["action"][steps, 0], ".-", color="0.6", label="policy's action")
ax.plot(steps, executed[steps, 0], ".-", color="C0", label="executed")
hits = steps[moved[steps]]
ax.plot(hits, executed[hits, 0], "o", ms=9, mfc="none", color="C3", label="projected")
ax.set_xlabel("step")
ax.set_ylabel("joint 0 torque")
ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=3, fontsize=8, frameon=False)
fig.tight_layout()
plt.show()

######################################################################
# What a learner learns from
# --------------------------
#
# The projection is part of the environment (a post-posed shield): the
# rollout stores the policy's own action with the log-probability it was
# sampled with, and a loss recomputes that log-probability from the stored
# action, so PPO's ratio and SAC's targets are exact for the shielded MDP.
# The executed action has no density (the projection puts mass on the cells'
# faces), which is why the learner does not use it (see the Semantics
# page):

with torch.no_grad():
    log_prob = policy.get_dist(run).log_prob(run["action"])
match = torch.allclose(log_prob, run["action_log_prob"], atol=1e-5)
print("log-probabilities recomputed from the stored actions match the recorded ones:",
      match)
