"""The paper's games: MinAtar and Atari content, an optional part of torchrl_fl.

What only a user of the paper's games needs lives here, so that the library's
core (:mod:`torchrl_fl.automata`, :mod:`torchrl_fl.constraint`, the
transforms, modules and objectives) imports none of it, and installs no
emulator:

- :mod:`~torchrl_fl.games.envs`: the games' env ids, the Gymnasium
  registration of the ALE and MinAtar envs (each emulator imported when first
  needed: ``pip install torchrl_fl[atari]`` for ``ale-py``,
  ``torchrl_fl[minatar]`` for ``minatar``) and their action alphabets;
- :mod:`~torchrl_fl.games.minatar_env`: :class:`~torchrl_fl.games.minatar_env.MinAtarEnv`,
  a batch of MinAtar games as one TorchRL env (imports torch and TorchRL);
- :mod:`~torchrl_fl.games.labelings`: the state-conditioned presets and the
  :class:`~torchrl_fl.games.labelings.Labeling` each reads;
- :mod:`~torchrl_fl.games.labelers`: the labeling functions of those
  labelings, read from MinAtar's observation channels and ALE Breakout's RAM
  (these import torch);
- :mod:`~torchrl_fl.games.mujoco`: the follow-up paper's continuous-control
  presets on Gymnasium's MuJoCo envs (HalfCheetah joint-sign dithering and
  over-actuation, Reacher revisit), their action partitions and Reacher's
  joint-angle labeling (``pip install torchrl_fl[mujoco]`` for the envs).

The same names stay reachable where they were: ``torchrl_fl.automata.presets``
(``alphabet_for``, ``state_conditioned_names``, ``LABELINGS``, ...) and
``torchrl_fl.transforms`` (``MinAtarLabels``, ``AtariBreakoutRAMLabels``)
load them from here on first use. Importing this package imports neither
torch nor an emulator.

Example:
    >>> from torchrl_fl import games
    >>> games.emulator_for("MinAtar/Breakout-v1").extra
    'minatar'
"""

from __future__ import annotations

from torchrl_fl._lazy import lazy_attributes

__all__ = [
    "ACTION_MEANINGS",
    "CONTINUOUS_PRESETS",
    "EMULATORS",
    "LABELINGS",
    "MINATAR_CHANNELS",
    "AtariBreakoutRAMLabels",
    "ContinuousPreset",
    "Emulator",
    "EmulatorMissingError",
    "Labeling",
    "MinAtarEnv",
    "MinAtarLabels",
    "ReacherQuadrantLabels",
    "alphabet_for",
    "continuous_names",
    "emulator_for",
    "games",
    "minatar_game",
    "register_envs",
    "register_envs_for",
    "require_emulator",
    "state_conditioned_names",
]

_LAZY = {
    **dict.fromkeys(("ACTION_MEANINGS", "EMULATORS", "Emulator", "EmulatorMissingError",
                     "alphabet_for", "emulator_for", "games", "register_envs",
                     "register_envs_for", "require_emulator"), ".envs"),
    "MinAtarEnv": ".minatar_env",
    **dict.fromkeys(("CONTINUOUS_PRESETS", "ContinuousPreset", "ReacherQuadrantLabels",
                     "continuous_names"), ".mujoco"),
    **dict.fromkeys(("LABELINGS", "Labeling", "state_conditioned_names"), ".labelings"),
    **dict.fromkeys(("MINATAR_CHANNELS", "AtariBreakoutRAMLabels", "MinAtarLabels",
                     "minatar_game"), ".labelers"),
}

__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)
