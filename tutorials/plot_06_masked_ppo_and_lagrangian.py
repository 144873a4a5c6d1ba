"""
Masked PPO and the Lagrangian
=============================

One constraint gives three training signals: a hard **mask**, a sparse
**cost** and a dense **potential**. This tutorial uses the first two with PPO,
in a few lines each, on MinAtar Breakout:

- masked PPO: :func:`~torchrl_fl.modules.masked_actor` puts the constraint
  mask in front of a ``MaskedCategorical`` actor, so sampling never violates
  and ``ClipPPOLoss`` recomputes log-probabilities under the mask stored in the
  rollout;
- PPO-Lagrangian: a :class:`~torchrl_fl.objectives.LagrangeMultiplier` holds
  the violations per episode under a budget, and
  :class:`~torchrl_fl.objectives.PPOLagrangianLoss` trains on
  :math:`A_r - \\lambda A_c` with a separate cost critic;
- the same in one call of the PPO recipe, ``torchrl-fl train --algo ppo``.
"""

######################################################################
# An env with a monitor
# ---------------------
#
# Four MinAtar Breakout envs, batched, each with the ``no-1d-dithering``
# monitor (``l r l r`` is a violation). The monitor writes the DFA state the
# mask reads, and the violation flag the cost reads.

import os
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import MaskedCategorical
from torchrl.objectives import ClipPPOLoss

from torchrl_fl import Constraint, ConstraintMonitor
from torchrl_fl.modules import masked_actor, minatar_dqn
from torchrl_fl.objectives import LagrangeMultiplier, PPOLagrangianLoss

torch.manual_seed(0)
c = Constraint.from_preset("no-1d-dithering", env="MinAtar/Breakout-v1")
env = SerialEnv(4, lambda: TransformedEnv(
    GymEnv("MinAtar/Breakout-v1", categorical_action_encoding=True), ConstraintMonitor(c)))
env.set_seed(0)
channels, actions = env.observation_spec["observation"].shape[-1], c.num_actions

######################################################################
# Masked PPO
# ----------
#
# The actor reads its logits and the mask at ``("constraints", "actor_mask")``;
# :func:`~torchrl_fl.modules.masked_actor` adds the module that writes it.

MASK = ("constraints", "actor_mask")
logits = TensorDictModule(minatar_dqn(channels, actions), ["observation"], ["logits"])
actor = ProbabilisticActor(logits, in_keys={"logits": "logits", "mask": MASK},
                           distribution_class=MaskedCategorical, return_log_prob=True)
policy = masked_actor(actor, c)
critic = TensorDictModule(minatar_dqn(channels, 1), ["observation"], ["state_value"])
loss = ClipPPOLoss(actor, critic)  # the inner actor: it reads the stored mask
loss.make_value_estimator(gamma=0.99, lmbda=0.95)
optim = torch.optim.Adam(loss.parameters(), lr=5e-4)

violations = 0
for data in Collector(env, policy, frames_per_batch=256, total_frames=1024,
                      auto_register_policy_transforms=False):
    violations += int(data["next", "constraints", c.name, "violation"].sum())
    loss.value_estimator(data)
    out = loss(data.reshape(-1))
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    optim.step()
    optim.zero_grad()
print(f"masked PPO, violations in training: {violations}")

######################################################################
# PPO-Lagrangian
# --------------
#
# Now the actor may violate, but each violation is a cost of 1, and the
# multiplier rises while the episodes' mean cost exceeds the budget (here 0:
# no violation at all), which weighs the cost advantage more and more. The
# first collector shut its envs down when it finished, and envs started again
# are new, unseeded games: seed them again, so the numbers below repeat.

actor = ProbabilisticActor(logits, in_keys=["logits"], return_log_prob=True,
                           distribution_class=torch.distributions.Categorical)
cost_critic = TensorDictModule(minatar_dqn(channels, 1), ["observation"], ["cost_value"])
multiplier = LagrangeMultiplier(budget=0.0, method="pid", kp=0.1, ki=0.05)
loss = PPOLagrangianLoss(actor, critic, cost_critic, multiplier,
                         cost_keys=[c.violation_key])
optim = torch.optim.Adam(loss.parameters(), lr=5e-4)

env.set_seed(1)
for data in Collector(env, actor, frames_per_batch=256, total_frames=2048,
                      auto_register_policy_transforms=False):
    loss.compute_advantages(data)  # A_r, A_c and A_r - lambda * A_c, on the whole batch
    out = loss(data.reshape(-1))
    sum(out[k] for k in ("loss_objective", "loss_critic", "loss_entropy",
                         "loss_cost_critic")).backward()
    optim.step()
    optim.zero_grad()
    done = data["next", "done"].squeeze(-1)
    if done.any():  # the mean violations per episode of the episodes that ended
        multiplier.update(data["next", c.count_key][done].float().mean())
print(f"multiplier after training: {multiplier.value.item():.3f} (never below 0)")
assert multiplier.value.item() >= 0.0

######################################################################
# The recipe
# ----------
#
# :mod:`torchrl_fl.experiments.ppo` does all of this, with the method
# registry's ``masked`` and ``lagrangian`` methods (and the paper's methods,
# shaping and augmentations), checkpoints and the evaluation protocol. The
# command line is ``torchrl-fl train --preset ppo-minatar --method lagrangian
# --cost-budget 0.5``; in Python (the run folder goes to a temporary folder,
# not into the current one):

import tempfile  # noqa: E402

from torchrl_fl.experiments import TrainConfig, recipes  # noqa: E402

frames = int(os.environ.get("TORCHRL_FL_TUTORIAL_FRAMES", 20_480))
run_dir = Path(os.environ.get("TORCHRL_FL_TUTORIAL_DIR") or tempfile.mkdtemp()) / "plot_06"
config = TrainConfig.from_preset("ppo-minatar", method="lagrangian", cost_budget=0.5,
                                 total_frames=max(frames, 1024), num_envs=4,
                                 frames_per_batch=256, log="none", output_dir=str(run_dir))
print("run:", recipes.train(config, resume=False).name)
