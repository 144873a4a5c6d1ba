"""
Augmentation and the enforcer with DQN
======================================

The paper trains DQN agents with five methods and tests each one with and
without the enforcer. This tutorial runs all five on MinAtar Breakout under
the no-1D-dithering constraint, evaluates them with the paper's protocol and
draws the violations-versus-reward plot of the paper's Figures 3-5.

The methods (the paper's sections 4 and 5.2):

- ``baseline``: plain DQN, no shaping, no augmentation. It never sees the
  constraint in training; it is tested with the constraint monitored.
- ``no-augmentation``: reward shaping only (a penalty on each violation).
- ``action-history``: shaping, plus a one-hot code of the last ``k = 10``
  actions fed to the network.
- ``dfa-onehot``: shaping, plus a one-hot code of the current DFA state.
- ``dfa-embedding``: shaping, plus a node2vec embedding of the DFA state.

The augmentation is concatenated to the input of the network's penultimate
fully connected layer, as in the paper's Figure 2.

.. note::

   **Budgets.** When the docs are built, and in the test suite, every agent
   trains for a few thousand frames: enough to run every code path, far too
   few to learn (the numbers below are those of nearly untrained agents). Set
   ``TORCHRL_FL_TUTORIAL_FRAMES`` to train for real before running this
   script or notebook. The ``minatar`` preset trains for 1M frames per agent;
   the paper trained Atari agents for 10M steps, 10 training seeds per method
   (``torchrl-fl train --preset paper-atari``, on a GPU). Tutorial 4 shows how
   the full study runs.
"""

######################################################################
# The budget
# ----------
#
# ``FRAMES`` is the training budget of each agent. It is read from the
# environment so that CI runs this tutorial in seconds. The default, used when
# you run the notebook yourself, trains each agent for 50,000 frames (about a
# minute per agent on a 2-core CPU): a start, still far below the ``minatar``
# preset's 1M frames per agent.

import logging
import os
import tempfile
import warnings
from pathlib import Path

import torchrl  # noqa: F401  (imported first: it sets its logger's level on import)

# Keep the page readable: TorchRL logs each replay buffer it allocates at INFO
# level, and TorchRL 0.14 warns about a collector default that changes in 0.15.
logging.getLogger("torchrl").setLevel(logging.WARNING)
warnings.filterwarnings("ignore", message="The env passed to Collector is missing transforms")

FRAMES = int(os.environ.get("TORCHRL_FL_TUTORIAL_FRAMES", 50_000))
# The runs go to a temporary folder; set TORCHRL_FL_TUTORIAL_DIR to keep them (a second
# run of the tutorial then resumes them instead of training again).
RUN_DIR = Path(os.environ.get("TORCHRL_FL_TUTORIAL_DIR") or tempfile.mkdtemp()) / "plot_03"
TEST_SEEDS = (0, 1)
EPISODES = 2 if FRAMES < 20_000 else 5
MAX_STEPS = 500 if FRAMES < 20_000 else 2_000
print(f"{FRAMES} frames per agent, runs in {RUN_DIR}")

######################################################################
# One configuration per method
# ----------------------------
#
# :class:`~torchrl_fl.experiments.config.TrainConfig` holds every setting of a
# run. The ``minatar`` preset is DQN sized for MinAtar on a CPU; here we only
# shorten it. The random warm-up and the epsilon schedule scale with the
# budget so that a short run still reaches its greedy phase.

from torchrl_fl.experiments import METHODS, TrainConfig

GAME = "MinAtar/Breakout-v1"
CONSTRAINTS = ("no-1d-dithering",)

configs = [
    TrainConfig.from_preset(
        "minatar",
        game=GAME,
        constraints=CONSTRAINTS,
        method=method,
        seed=0,
        total_frames=FRAMES,
        init_random_frames=min(5_000, FRAMES // 4),
        eps_frames=min(100_000, FRAMES // 2),
        checkpoint_every_frames=FRAMES,
        log_every_frames=max(FRAMES // 10, 100),
        output_dir=str(RUN_DIR),
    )
    for method in METHODS
]
for config in configs:
    print(f"{config.method:>16}: shaping={config.shaping}, penalty={config.penalty}")

######################################################################
# What each network sees
# ----------------------
#
# :func:`~torchrl_fl.experiments.envs.make_env` builds the env stack (a
# :class:`~torchrl_fl.ConstraintMonitor` per constraint, an
# :class:`~torchrl_fl.ActionHistory` for ``action-history``) and
# :func:`~torchrl_fl.experiments.agents.make_agent` the Q-value actor of each
# method. Its input keys show the augmentation: the DFA methods read the
# monitor's integer DFA state, ``action-history`` the last actions; the
# features are computed inside the model, so the replay buffer stores ints.

from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.envs import make_constraints, make_env

for config in configs:
    constraints = make_constraints(config)
    env = make_env(config.game, constraints, method=config.method, seed=0)
    agent = make_agent(config, env, constraints)
    print(f"{config.method:>16} reads {agent.q_actor.in_keys}")
    env.close()

######################################################################
# Train
# -----
#
# :func:`~torchrl_fl.experiments.dqn.train` runs TorchRL's collector, replay
# buffer and ``DQNLoss``, and writes the run folder: ``config.json``, a
# resumable ``checkpoint.pt``, the final weights and a CSV learning curve.
# Calling it again on a finished run returns at once, so rerunning this
# tutorial reuses the agents it trained.

import time

from torchrl_fl.experiments.dqn import train

run_dirs = []
for config in configs:
    start = time.perf_counter()
    run_dirs.append(train(config))
    print(f"{config.method:>16}: {time.perf_counter() - start:5.1f} s -> {run_dirs[-1].name}")

######################################################################
# Evaluate with and without the enforcer
# --------------------------------------
#
# :func:`~torchrl_fl.experiments.evaluation.evaluate_runs` follows the paper's
# protocol: greedy agents, the constraint counted in ``partial`` reset mode,
# the raw game reward (no shaping), each agent on several test seeds, once as
# trained and once wrapped in the :class:`~torchrl_fl.ConstraintEnforcer`.

from torchrl_fl.experiments.evaluation import evaluate_runs
from torchrl_fl.experiments.results import format_table

results = evaluate_runs(
    run_dirs,
    test_seeds=TEST_SEEDS,
    episodes=EPISODES,
    enforcer=(False, True),
    max_steps=MAX_STEPS,
)
rows = results.summary()
print(format_table(rows))

######################################################################
# With the enforcer, every method has exactly zero violations: it masks
# violating actions whatever the network learned. The price is in reward: the
# enforcer's choice is the agent's *next* preferred action, which it may never
# have learned to value well.
#
# Barely trained greedy agents often repeat a few actions and may not dither
# at all; then a method's two rows are the same and the enforcer never
# intervenes. The paper's Breakout agents, trained for 10M steps, do dither
# without shaping: dithering increases the paddle's effective size, and ``baseline``
# has far more violations than the shaped methods (its Figure 3).

enforced = [row for row in rows if row.enforcer]
print(f"violations with the enforcer: {max(row.violations_total.mean for row in enforced):g}")
for row in enforced:
    print(f"{row.method:>16}: enforcer intervened on {row.intervention_rate.mean:.1%} of steps")

######################################################################
# The violations-versus-reward plot
# ---------------------------------
#
# :func:`~torchrl_fl.experiments.plot.make_figure` draws the paper's figure:
# mean violations per episode against mean reward, with 95% confidence
# intervals over training seeds (none here: one seed per method), enforcer
# runs circled. The CLI writes the same plot with
# ``torchrl-fl evaluate RUN_DIR ... --plot results.png``.

import matplotlib.pyplot as plt

from torchrl_fl.experiments.plot import make_figure

make_figure(rows, figure=plt.figure(figsize=(5, 5), layout="constrained"))
plt.show()

######################################################################
# Reading the results
# -------------------
#
# At the docs' budget the agents are barely trained, so do not read the
# numbers above as results. At a real budget, the paper reports (Breakout,
# Figure 3) that every shaped method nearly eliminates dithering without the
# enforcer, while ``baseline`` with the enforcer earns the most reward:
# dithering is a useful Breakout tactic, and shaping discourages it in
# training. Tutorial 4 shows how to run the whole study and compare it with
# the paper claim by claim.
#
# Training with the enforcer
# --------------------------
#
# The paper applies the enforcer only at test time and names training with it
# as future work. ``enforce_train=True`` does it here: epsilon-greedy explores
# only allowed actions, and the DQN target maximizes over allowed next
# actions (the enforcer is ``DQNLoss``'s value network).

enforced_config = configs[0].replace(enforce_train=True, run_name="baseline-enforced-train")
agent = make_agent(enforced_config, make_env(GAME, make_constraints(enforced_config)))
print("loss value network:", type(agent.value_network).__name__)
print("collection policy:", [type(m).__name__ for m in agent.policy.module])
