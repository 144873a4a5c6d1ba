"""The recipes' axis of the capability matrix (:mod:`torchrl_fl.capabilities`).

The library's matrix has four axes (constraint kind, actor, env stack,
collection); the application adds a fifth, :data:`RECIPES`: the DQN and PPO
recipes on discrete actions (MinAtar, the ALE, or any Gymnasium env with Discrete
actions: a ``single``, ``batched`` or ``parallel`` stack), the continuous-control
recipes on a Gymnasium MuJoCo game's Box actions (PPO with a ``TanhNormal`` actor, SAC), and their
Lagrangian forms (``method="lagrangian"``). A MuJoCo game's stack is ``single``
(one env) or ``vector`` (a ``SyncVectorEnv``); its enforcement
(``method="masked"``) is the projection inside that stack
(:class:`~torchrl_fl.ActionProjection`), so its actor is the unmasked ``none``. :data:`RULES`
holds the library's refused regions followed by the application's own, and
:func:`support` answers for a cell of all five axes. :func:`cell_of` names the
cell a :class:`~torchrl_fl.experiments.config.TrainConfig` trains in and
:func:`check_config` refuses a config whose cell is refused.

Where a setting can ask for a refused cell, the recipes refuse it before any
frame is collected (``open_run`` and the recipes' own checks); the other
refused cells have no setting that asks for them (e.g. the DQN recipes have
no ``ProbabilisticActor`` to mask).

Example:
    >>> support("state-conditioned", "masked", "minatar", "multisync", "ppo")
    Exact()
    >>> cell_of(TrainConfig(algo="ppo", method="masked", num_workers=2))["collector"]
    'multisync'
"""

from __future__ import annotations

from collections.abc import Sequence

from torchrl_fl import capabilities as library
from torchrl_fl.capabilities import Exact, Refused, Rule
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.methods import get_method
from torchrl_fl.experiments.mujoco import is_box_game

__all__ = ["AXES", "RECIPES", "RULES", "CapabilityError", "cell_of", "check_config",
           "rules_table", "support"]

#: The training recipes: DQN and PPO on discrete actions, PPO and SAC on Box actions, and each
#: with the Lagrange multiplier.
RECIPES: tuple[str, ...] = ("dqn", "dqn-lagrangian", "ppo", "ppo-lagrangian", "ppo-continuous",
                            "ppo-continuous-lagrangian", "sac", "sac-lagrangian")
#: The library's axes and the recipe.
AXES: dict[str, tuple[str, ...]] = {**library.AXES, "recipe": RECIPES}

# The actors by name (the library's axis; "masked" is also a method name, which the
# application's generic code never spells: methods.py is where methods are named).
_RANDOM, _ENFORCER, _MASKED, _NO_ACTOR = library.ACTORS
_DQN = ("dqn", "dqn-lagrangian")
_PPO = ("ppo", "ppo-lagrangian")
_DISCRETE = _DQN + _PPO
_CONTINUOUS = ("ppo-continuous", "ppo-continuous-lagrangian", "sac", "sac-lagrangian")
_GENERIC = ("single", "serial", "parallel", "vector", "batched")
_GAME_STACKS = ("minatar", "ale-pixels", "ale-ram")

#: The application's refused regions, after the library's (:data:`torchrl_fl.capabilities.RULES`).
RULES: tuple[Rule, ...] = library.RULES + (
    Rule(Refused("A Gymnasium env outside MinAtar and the ALE is trained as one env "
                 "(single), as num_envs envs in gymnasium's SyncVectorEnv with autoreset "
                 "disabled, reset row by row through _reset (batched), or in subprocesses with "
                 "parallel_envs=True (parallel): a recipe batches its envs itself."),
         axes={"stack": ("serial", "vector"), "recipe": _DISCRETE}),
    Rule(Refused("The labelers read MinAtar, ALE and MuJoCo states only: on another Gymnasium "
                 "env the constraints are action-only, presets over its action names "
                 "(actions=...) or NAME=PATTERN regexes.",
                 error="is state-conditioned on the labels of"),
         axes={"kind": ("state-conditioned", "mixed"), "stack": ("single", "batched", "parallel"),
               "recipe": _DISCRETE}),
    Rule(Refused("The recipes observe ALE games on the screen (84x84 frames for the Nature "
                 "DQN network) and have no setting for RAM observations; a state-conditioned "
                 "ALE preset reads its labels from the RAM beside the frames."),
         axes={"stack": ("ale-ram",)}),
    Rule(Refused("The recipes collect with TorchRL collectors: num_workers=0 a Collector, "
                 "num_workers >= 1 a MultiSyncCollector, or with collector='ray' the Ray "
                 "collector."),
         axes={"collector": ("loop",)}),
    Rule(Refused("The DQN recipes act with a Q-value actor, which masks through the enforcer: "
                 "use enforce_train=True or method='masked' (the enforcer cell), or "
                 "algo='ppo' with method='masked' for a masked ProbabilisticActor."),
         axes={"actor": (_MASKED,), "recipe": _DQN}),
    Rule(Refused("The DQN recipes' random steps (init_random_frames) are their epsilon-greedy "
                 "policy at epsilon 1, masked by the enforcer with enforce_train=True or "
                 "method='masked' (the enforcer cell) and unmasked otherwise (the none cell)."),
         axes={"actor": (_RANDOM,), "recipe": _DQN}),
    Rule(Refused("The PPO recipes sample from their actor from the first frame (no random "
                 "steps): use method='masked' for masked sampling."),
         axes={"actor": (_RANDOM,), "recipe": _PPO}),
    Rule(Refused("enforce_train=True is the DQN recipes' masked training; for PPO use "
                 "method='masked' (a masked ProbabilisticActor).",
                 error="enforce_train=True is the DQN recipe's masked training"),
         axes={"actor": (_ENFORCER,), "recipe": _PPO}),
    Rule(Refused("method='lagrangian' samples from the unmasked actor and prices violations "
                 "with the multiplier; masked PPO is method='masked'."),
         axes={"actor": (_MASKED,), "recipe": ("ppo-lagrangian",)}),
    Rule(Refused("SAC acts on Box actions: algo='sac' trains Gymnasium MuJoCo games "
                 "(game='HalfCheetah-v5', ...); a MinAtar or ALE game is trained by DQN or PPO.",
                 error="algo='sac' trains Gymnasium MuJoCo games"),
         axes={"stack": _GAME_STACKS, "recipe": ("sac", "sac-lagrangian")}),
    Rule(Refused("The continuous PPO recipe is what algo='ppo' trains on a Gymnasium MuJoCo "
                 "game; a MinAtar or ALE game gets the discrete PPO recipe."),
         axes={"stack": _GAME_STACKS, "recipe": ("ppo-continuous", "ppo-continuous-lagrangian")}),
    Rule(Refused("A MuJoCo game's envs step together in one SyncVectorEnv (exact partial "
                 "resets, faster than subprocesses on its cheap steps): leave "
                 "parallel_envs=False.", error="parallel_envs=True"),
         axes={"stack": ("serial", "parallel", "batched"), "recipe": _CONTINUOUS}),
    Rule(Refused("On Box actions enforcement is the env's projection onto the allowed cells "
                 "(method='masked'); the continuous recipes' actors are not masked and take no "
                 "random steps from the enforcer: use method='masked'.",
                 error="use method='masked', which projects"),
         axes={"actor": (_RANDOM, _ENFORCER, _MASKED), "recipe": _CONTINUOUS}),
)


class CapabilityError(ConfigError):
    """A config asks for a refused cell of the capability matrix; the message says what to do."""


def support(kind: str, actor: str, stack: str, collector: str, recipe: str, *,
            reset: str = "partial", lookahead: bool | str = True,
            rules: Sequence[Rule] = RULES) -> Exact | Refused:
    """The matrix's answer for one cell of the five axes.

    Args:
        kind: One of :data:`torchrl_fl.capabilities.KINDS`.
        actor: One of :data:`torchrl_fl.capabilities.ACTORS`.
        stack: One of :data:`torchrl_fl.capabilities.STACKS`.
        collector: One of :data:`torchrl_fl.capabilities.COLLECTORS`.
        recipe: One of :data:`RECIPES`.
        reset: The constraints' reset mode.
        lookahead: The masks' lookahead.
        rules: The refused regions.

    Returns:
        :class:`~torchrl_fl.capabilities.Refused` of the first rule covering the
        cell, else :class:`~torchrl_fl.capabilities.Exact`.

    Raises:
        TorchrlFLError: If a value is none of its axis's.

    Example:
        >>> support("action-only", "enforcer", "ale-pixels", "ray", "ppo").error
        "enforce_train=True is the DQN recipe's masked training"
    """
    library._check("recipe", recipe, RECIPES)
    lib = {"kind": kind, "actor": actor, "stack": stack, "collector": collector}
    answer = library.support(**lib, reset=reset, lookahead=lookahead, rules=())
    look = library._lookahead_name(lookahead)
    cell = {**lib, "recipe": recipe}
    for rule in rules:
        if rule.covers(cell, reset, look):
            return rule.refused
    return answer


def cell_of(config: TrainConfig) -> dict[str, str]:
    """The cell a config trains in: its kind, actor, stack, collector and recipe.

    Args:
        config: The run's settings.

    Returns:
        ``{"kind", "actor", "stack", "collector", "recipe", "reset"}`` (the reset
        mode is not an axis; :func:`support` takes it too), plus ``"lookahead"``.

    Example:
        >>> cell_of(TrainConfig(game="ALE/Breakout-v5", enforce_train=True))["actor"]
        'enforcer'
    """
    from torchrl_fl.automata import presets

    method = get_method(config.method)
    conditioned = set(presets.state_conditioned_names())
    labeled = [name in conditioned for name in config.constraints]
    kind = ("mixed" if any(labeled) and not all(labeled) else
            "state-conditioned" if labeled and all(labeled) else "action-only")
    box = is_box_game(config.game)
    if config.enforce_train:
        actor = _ENFORCER
    elif method.mask and not box:  # on Box actions the env projects: the actor is unmasked
        actor = _ENFORCER if config.algo == "dqn" else _MASKED
    else:
        actor = _NO_ACTOR
    if config.game.startswith("ALE/"):
        stack = "ale-pixels"
    elif config.game.startswith("MinAtar/"):
        stack = "minatar"
    elif box:
        stack = ("single" if config.num_envs == 1 else "parallel" if config.parallel_envs
                 else "vector")
    else:
        stack = ("single" if config.num_envs == 1 else "parallel" if config.parallel_envs
                 else "batched")
    collector = ("collector" if config.num_workers == 0 else
                 "ray" if config.collector == "ray" else "multisync")
    algo = "ppo-continuous" if box and config.algo == "ppo" else config.algo
    recipe = algo + ("-lagrangian" if method.lagrangian else "")
    return {"kind": kind, "actor": actor, "stack": stack, "collector": collector,
            "recipe": recipe, "reset": config.reset, "lookahead": config.lookahead}


def check_config(config: TrainConfig) -> None:
    """Refuse a config whose cell (:func:`cell_of`) the matrix refuses.

    Args:
        config: The run's settings.

    Raises:
        CapabilityError: With the refusal's message.

    Example:
        >>> check_config(TrainConfig(game="MinAtar/Seaquest-v1", num_workers=2))
        >>> check_config(TrainConfig(algo="ppo", method="masked", enforce_train=True))
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.capabilities.CapabilityError: enforce_train=True is the DQN \
recipes' masked training; for PPO use method='masked' (a masked ProbabilisticActor).
    """
    answer = support(**cell_of(config))
    if isinstance(answer, Refused):
        raise CapabilityError(answer.message)


def rules_table() -> str:
    """The application's own refused regions as a reStructuredText table.

    The library's (:func:`torchrl_fl.capabilities.rules_table`) apply too.

    Example:
        >>> "``ale-ram``" in rules_table()
        True
    """
    return library.rules_table(RULES[len(library.RULES):], AXES)
