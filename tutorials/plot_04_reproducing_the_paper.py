"""
Reproducing the paper
=====================

The paper's study crosses three games, two constraints per game and five
methods, trains several agents per cell and tests each one with and without
the enforcer. This tutorial shows how that study runs with ``torchrl_fl``:

- at CPU scale on MinAtar, one ``torchrl-fl`` command per step of a cell;
- at the paper's scale on Atari, with the ``paper-atari`` preset on a GPU;
- and, when the study's results are committed under ``results/``, how to load
  them and draw the paper's figures from them.

Nothing here trains an agent: the docs build only reads results that were
produced by the study, it never recomputes or invents them.
"""

######################################################################
# The matrix
# ----------
#
# The paper pairs each game with a dithering and an overactuating
# constraint: the 1D versions for Breakout and Space Invaders, the 2D
# versions for Seaquest (section 5.1). MinAtar has the same three games at
# 10x10, small enough for a CPU.

from torchrl_fl.experiments import METHODS

CELLS = {
    "MinAtar/Breakout-v1": ("no-1d-dithering", "no-1d-overactuating"),
    "MinAtar/SpaceInvaders-v1": ("no-1d-dithering", "no-1d-overactuating"),
    "MinAtar/Seaquest-v1": ("no-2d-dithering", "no-2d-overactuating"),
}
SEEDS = (0, 1, 2)
n_runs = sum(len(c) for c in CELLS.values()) * len(METHODS) * len(SEEDS)
print(f"{len(CELLS)} games x 2 constraints x {len(METHODS)} methods x {len(SEEDS)} seeds "
      f"= {n_runs} training runs")

######################################################################
# One cell, step by step
# ----------------------
#
# Each step is one command; each command is a thin layer over a library call
# (:func:`~torchrl_fl.experiments.dqn.train`,
# :func:`~torchrl_fl.experiments.evaluation.evaluate_runs`,
# :func:`~torchrl_fl.experiments.plot.plot_results`).
#
# 1. ``torchrl-fl train`` trains one agent per method and seed. Every
#    :class:`~torchrl_fl.experiments.config.TrainConfig` field is a flag. A run
#    folder is named after its game, method, constraints and seed, so running
#    the same command again resumes a killed run from its last checkpoint.
# 2. ``torchrl-fl evaluate`` tests every agent of the cell with the paper's
#    protocol (greedy, partial reset mode, raw reward; with and without the
#    enforcer) and writes the results as JSON and CSV, with every run's config
#    and the package versions.
# 3. ``torchrl-fl plot`` draws violations against reward, enforcer runs
#    circled, as the paper's Figures 3-5.
#
# The commands for the first cell (the training command once per method and
# seed; seed 0 shown):

game, constraint = "MinAtar/Breakout-v1", "no-1d-dithering"
cell = f"runs/study/{game.split('/')[1]}__{constraint}"
for method in METHODS:
    print(f"torchrl-fl train --preset minatar --game {game} --constraints {constraint} "
          f"--method {method} --seed 0 --output-dir {cell}")
print(f"torchrl-fl evaluate {cell}/*/ --test-seeds 0 1 2 --episodes 10 "
      f"--output {cell}/results.json --plot {cell}/results.png")
print(f"torchrl-fl plot {cell}/results.json")

######################################################################
# ``torchrl-fl run`` does the three steps for one game in a single command,
# for the methods and seeds you pass it. The study itself is the same steps
# over every cell, and one command runs all of it from a study file:
#
# .. code-block:: bash
#
#    torchrl-fl sweep studies/minatar.json --jobs 2
#
# It trains the missing runs two at a time, evaluates each agent as it
# finishes, skips what is done and resumes killed runs, so it can be stopped
# and started again across several sittings (:doc:`/study` has the details
# and the results; ``--dry-run`` lists what is left). The study file
# expands to the paper's matrix:

from torchrl_fl.experiments.study import Study

study = Study.from_dict({"name": "minatar", "games": CELLS, "methods": list(METHODS),
                         "train_seeds": list(SEEDS), "overrides": {"total_frames": 150_000}})
print(f"{len(study.cells())} cells, {len(study.runs())} runs; the first: {study.runs()[0].name}")

######################################################################
# The command line itself is documented on the :doc:`/api/cli` page; its
# ``constraints`` command describes the DFA of a cell's constraint:

from torchrl_fl.experiments.cli import main

main(["constraints", "describe", "no-2d-overactuating", "--game", "MinAtar/Seaquest-v1"])

######################################################################
# The paper's scale
# -----------------
#
# The ``paper-atari`` preset has the settings of the paper's section 5.1 (and
# Mnih et al. 2015 where the paper is silent): Nature DQN on 4 stacked 84x84
# frames, mean absolute error loss, Adam at 2.5e-4, a 1M replay memory,
# epsilon from 1 to 0.1 over 10M steps, a minibatch every 4 steps, the target
# network updated every 10K steps, a penalty of -1000, 10M steps per agent:

from torchrl_fl.experiments import PRESETS, TrainConfig

paper = TrainConfig.from_preset("paper-atari")
for name in ("game", "loss", "lr", "gamma", "buffer_size", "batch_size", "train_every",
             "target_update_frames", "eps_start", "eps_end", "eps_frames", "frame_stack",
             "penalty", "total_frames"):
    print(f"{name:>22} = {paper.value(name)!r}")  # a setting by its flat name

######################################################################
# Ten million Atari steps per agent is a GPU job. One cell of the original
# study, one agent, on a CUDA machine:
#
# .. code-block:: bash
#
#    torchrl-fl train --preset paper-atari --game ALE/Breakout-v5 \
#        --constraints no-1d-dithering --method dfa-onehot --seed 0 --device cuda
#
# The paper trained 10 agents per method and tested each on 10 test seeds of
# 100 episodes; ``torchrl-fl evaluate --test-seeds 0 1 2 3 4 5 6 7 8 9
# --episodes 100`` is that protocol. Before spending GPU hours, a short run
# of the same preset on a CPU (for example ``--total-frames 2000
# --init-random-frames 500 --buffer-size 10000 --device cpu``) goes through the
# same Atari pipeline.
#
# Every setting is recorded: each run folder has its full ``config.json``, and
# each results file holds the config of every agent. How the two presets
# differ where it matters:

for key in ("game", "loss", "total_frames", "eps_frames", "buffer_size", "penalty"):
    print(f"{key:>14}: minatar {PRESETS['minatar'][key]!r:>22}   "
          f"paper-atari {PRESETS['paper-atari'][key]!r}")

######################################################################
# The committed results
# ---------------------
#
# The study writes its results under ``results/`` at the repository root.
# The code below loads every results file it finds there; when there are
# none (the study has not been committed yet, or you run this notebook
# outside a checkout) it says so and stops, rather than showing numbers that
# were not measured. Point ``TORCHRL_FL_RESULTS_DIR`` at another folder to
# load results from there.

import os
from pathlib import Path

from torchrl_fl.experiments.results import ResultsError, format_table, read_results

candidates = [Path(os.environ["TORCHRL_FL_RESULTS_DIR"])] if "TORCHRL_FL_RESULTS_DIR" in (
    os.environ) else [Path("../results"), Path("results")]
results_dir = next((p for p in candidates if p.is_dir()), None)

loaded = {}
if results_dir is not None:
    for path in sorted(results_dir.rglob("results.json")):
        try:
            loaded[path] = read_results(path)
        except ResultsError:
            continue  # another kind of JSON file (a config, a manifest, ...)

if not loaded:
    where = ", ".join(str(p) for p in candidates)
    print(f"No committed results found (looked in: {where}).")
    print("Produce them with `torchrl-fl sweep studies/minatar.json`, or cell by cell "
          "with the commands above.")
else:
    print(f"{len(loaded)} results files in {results_dir}")

######################################################################
# For each results file: the table of every cell (means and 95% confidence
# intervals over training seeds) and the paper-style figure.

import matplotlib.pyplot as plt

from torchrl_fl.experiments.plot import figure_size, make_figure

for path, results in loaded.items():
    rows = results.summary()
    if not rows:  # a study that has not finished an agent yet
        print(f"\n{path.relative_to(results_dir)}: no evaluated agent yet")
        continue
    frames = sorted({run["config"].get("total_frames") for run in results.runs})
    print(f"\n{path.relative_to(results_dir)}: {len(results.runs)} agents, "
          f"training frames {frames}, protocol {results.protocol}")
    print(format_table(rows))
    make_figure(rows, figure=plt.figure(figsize=figure_size(rows), layout="constrained"))
    plt.show()

######################################################################
# Reading them against the paper
# ------------------------------
#
# The paper's section 5.2 makes claims these tables can check: every shaped
# method has fewer violations than ``baseline`` without the enforcer;
# ``dfa-onehot`` reduces violations the most, then ``dfa-embedding``, then
# ``action-history``; the enforcer brings violations to zero; in Breakout,
# ``baseline`` with the enforcer earns the most reward; in Seaquest, some
# constrained methods (``dfa-onehot`` in particular) earn more reward than
# ``baseline``. MinAtar is a much
# smaller problem than Atari and the CPU budgets are far below 10M steps, so
# a claim that does not hold here is a statement about this scale, not a
# refutation of the paper. The sweep judges each claim from the results it
# has (``results/minatar/claims.json``, with the numbers behind every
# verdict); :doc:`/study` shows them with a reading of each.
#
# The verdicts, as the sweep wrote them:

import json

for path in sorted(results_dir.rglob("claims.json")) if results_dir is not None else []:
    verdicts = json.loads(path.read_text())["claims"]
    print(f"{path.relative_to(results_dir)}:")
    for claim in verdicts:
        print(f"  {claim['number']}. {claim['verdict']:<20} {claim['claim']}")
