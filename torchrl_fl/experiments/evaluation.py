"""The paper's evaluation protocol (section 5.1).

Each trained agent plays ``episodes`` episodes on each of several test seeds,
once as trained and once with the :class:`~torchrl_fl.ConstraintEnforcer`
wrapped around its greedy Q-value actor. The evaluation env is built with
:func:`~torchrl_fl.experiments.envs.make_env` with ``shaping=False``, so the
recorded reward is the raw game reward; every constraint is monitored in
``partial`` reset mode (a violation is counted and the DFA restarts, the
episode goes on), whatever the agent was trained with. Per episode we record
the raw return, the number of violations of each constraint, the number of
steps at which the enforcer changed the greedy action, the length, and whether
the episode was cut by the step cap.

**Continuous actions** (a MuJoCo game, PPO or SAC): the greedy policy is the
``TanhNormal`` actor's deterministic sample (``tanh`` of the Normal's mean,
scaled to the action box), and "with the enforcer" means the evaluation env
projects each action onto the nearest allowed one
(:class:`~torchrl_fl.ActionProjection` outermost); the interventions counted
are the steps at which the projection moved the action
(``("constraints", "projected")``). ``eval_epsilon`` is a discrete-action
setting and is refused there.

**Policy.** Greedy on the trained Q-values by default. ``eval_epsilon > 0``
takes a uniformly random action with that probability at each step (among the
allowed actions when the enforcer is on), as some DQN evaluations do; the
paper's agents are tested greedily, so the default is 0.

**Step cap.** A greedy agent can loop forever without losing (in Breakout,
never firing; in MinAtar, playing perfectly), so each episode stops after
``max_steps`` agent steps and is recorded as truncated. Truncated episodes
still count in the means; the summary reports how many there were.

**Seeding.** Test seed ``s`` seeds the env (``env.set_seed(s)``) and the torch
generator used by ``eval_epsilon`` (in a forked RNG state, so the caller's is
untouched); episodes of one test seed follow one another in the same env, so
results are reproducible for a given list of seeds and number of episodes.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp
from torchrl.modules import EGreedyModule
from tqdm.auto import tqdm

from torchrl_fl.experiments.config import MAX_SEED, ConfigError, TrainConfig
from torchrl_fl.experiments.envs import PROJECTED_KEY, check_device, make_constraints, make_env
from torchrl_fl.experiments.flags import setting
from torchrl_fl.experiments.mujoco import is_box_game
from torchrl_fl.experiments.recipes import load_actor
from torchrl_fl.experiments.results import EpisodeRecord, Results
from torchrl_fl.modules import ConstraintEnforcer

__all__ = ["check_protocol", "evaluate_agent", "evaluate_runs", "evaluation_env_kwargs",
           "run_episodes"]

logger = logging.getLogger(__name__)

_INTERVENTION_KEY = "enforcer_intervention"


def _load(agent: Any, device: str) -> tuple[Any, TensorDictModuleBase, str]:
    """(config, q_actor, run name) from a run folder or a ``(config, q_actor)`` pair."""
    if isinstance(agent, str | os.PathLike):
        config, q_actor = load_actor(agent, device=device)
        return config, q_actor, Path(agent).name
    if isinstance(agent, tuple) and len(agent) == 2:
        config, q_actor = agent
        name = getattr(config, "name", None) or f"{config.method}-seed{config.seed}"
        return config, q_actor, str(name)
    raise TypeError(
        f"agent must be a run folder or a (config, q_actor) pair, got {type(agent).__name__}."
    )


def check_protocol(test_seeds: Sequence[int], episodes: int, max_steps: int,
                   eval_epsilon: float = 0.0, device: str = "cpu") -> None:
    """Check the evaluation settings (callers that train first check them before training).

    Args:
        test_seeds: Seeds of the evaluation envs (distinct ints in ``[0, MAX_SEED]``).
        episodes: Episodes per test seed (>= 1).
        max_steps: Step cap per episode (>= 1).
        eval_epsilon: Probability of a random action (in ``[0, 1]``).
        device: Torch device (present on this machine).

    Raises:
        ConfigError: If a setting is out of range; the message names it.

    Example:
        >>> check_protocol([0, 1], episodes=0, max_steps=100)
        Traceback (most recent call last):
        ...
        torchrl_fl.experiments.config.ConfigError: episodes=0 must be a positive int.
    """
    if not test_seeds:
        raise ConfigError("Expected at least one test seed, got none.")
    for seed in test_seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            raise ConfigError(f"{setting('test_seeds', seed)}: a test seed must be an int in "
                              f"[0, {MAX_SEED}].")
    if len(set(test_seeds)) != len(test_seeds):
        raise ConfigError(f"{setting('test_seeds', list(test_seeds))} repeats a seed: expected "
                          "distinct seeds (a repeated one replays the same episodes).")
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ConfigError(f"{setting('episodes', episodes)} must be a positive int.")
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ConfigError(f"{setting('max_steps', max_steps)} must be a positive int.")
    if isinstance(eval_epsilon, bool) or not 0.0 <= eval_epsilon <= 1.0:
        raise ConfigError(f"{setting('eval_epsilon', eval_epsilon)} must be in [0, 1].")
    check_device(device)


def run_episodes(
    env: Any,
    policy: TensorDictModuleBase,
    constraints: Sequence[Any],
    *,
    episodes: int,
    max_steps: int,
) -> list[dict[str, Any]]:
    """Play ``episodes`` episodes of a single (unbatched) env and count per episode.

    Args:
        env: A TorchRL env with a :class:`~torchrl_fl.ConstraintMonitor` per
            constraint (batch size ``[]``).
        policy: Writes ``"action"`` (and ``"enforcer_intervention"`` if it is
            an enforcer; an env projecting Box actions writes
            ``("constraints", "projected")`` instead, counted the same way).
        constraints: The monitored constraints (for their violation keys).
        episodes: Number of episodes.
        max_steps: Step cap per episode.

    Returns:
        One dict per episode: ``reward``, ``violations`` (name -> int),
        ``interventions``, ``steps``, ``truncated``.

    Raises:
        ConfigError: If the env does not write a constraint's violation flag.
    """
    out = []
    for _ in range(episodes):
        td = env.reset()
        reward = torch.zeros((), dtype=torch.float64)
        violations = {c.name: 0 for c in constraints}
        interventions = steps = 0
        terminated = False
        while steps < max_steps:
            td = env.step(policy(td))
            nxt = td.get("next")
            steps += 1
            reward += nxt.get("reward").sum().double()
            for c in constraints:
                flag = nxt.get(c.violation_key, None)
                if flag is None:
                    raise ConfigError(
                        f"The evaluation env wrote no {c.violation_key!r}: expected a "
                        f"ConstraintMonitor for constraint {c.name!r}.")
                violations[c.name] += int(flag.any())
            flag = td.get(_INTERVENTION_KEY, None)
            if flag is None:
                flag = td.get(PROJECTED_KEY, None)
            if flag is not None:
                interventions += int(flag.any())
            if bool(nxt.get("done").any()):
                terminated = bool(nxt.get("terminated", nxt.get("done")).any())
                break
            td = step_mdp(td)
        out.append({"reward": float(reward), "violations": violations,
                    "interventions": interventions, "steps": steps, "truncated": not terminated})
    return out


def _policy(q_actor: TensorDictModuleBase, constraints: Sequence[Any], env: Any, *,
            enforcer: bool, lookahead: bool | str, eval_epsilon: float,
            box: bool = False) -> TensorDictModuleBase:
    if box:  # the env projects (make_env(project=True)); the actor is the greedy TanhNormal
        return q_actor
    policy = q_actor
    if enforcer:
        policy = ConstraintEnforcer(q_actor, list(constraints), lookahead=lookahead)
    if eval_epsilon > 0:
        mask_key = "action_mask" if enforcer else None
        policy = TensorDictSequential(policy, EGreedyModule(
            env.action_spec, eps_init=eval_epsilon, eps_end=eval_epsilon,
            action_mask_key=mask_key))
    return policy


def evaluation_env_kwargs(config: TrainConfig, constraints: Sequence[Any], *, enforce: bool,
                          lookahead: bool | str, device: str) -> dict[str, Any]:
    """The keyword arguments of ``make_env`` that evaluate a run of ``config``.

    All of :func:`~torchrl_fl.experiments.envs.make_env`'s but the game, constraints and
    seed: one env, the run's method, history and Atari settings, no shaping, raw reward,
    no end-of-life episodes, and on Box actions the projection when ``enforce`` and there
    are constraints. :func:`evaluate_agent` and
    :func:`~torchrl_fl.experiments.load.load_agent` build their envs with it.

    Example:
        >>> kwargs = evaluation_env_kwargs(TrainConfig(), [], enforce=True, lookahead=True,
        ...                                device="cpu")
        >>> kwargs["num_envs"], kwargs["shaping"], kwargs["reward_clip"]
        (1, False, False)
    """
    atari = config.atari
    kwargs: dict[str, Any] = dict(
        method=config.method, num_envs=1, shaping=False, history_k=config.history_k,
        reward_clip=False, end_of_life=False, frame_stack=atari.frame_stack,
        frame_skip=atari.frame_skip, repeat_action_probability=atari.repeat_action_probability,
        noop_max=atari.noop_max, lookahead=lookahead is not False, device=device)
    if is_box_game(config.game):
        kwargs["project"] = bool(enforce) and bool(constraints)
    return kwargs


def evaluate_agent(
    agent: str | os.PathLike | tuple[Any, TensorDictModuleBase],
    *,
    test_seeds: Sequence[int] = (0, 1, 2),
    episodes: int = 10,
    enforcer: bool,
    lookahead: bool | str = True,
    max_steps: int = 10_000,
    eval_epsilon: float = 0.0,
    device: str = "cpu",
) -> list[EpisodeRecord]:
    """Evaluate one trained agent with the paper's protocol.

    Args:
        agent: A run folder written by :func:`~torchrl_fl.experiments.recipes.train`,
            or a ``(config, q_actor)`` pair (``q_actor`` the greedy Q-value
            actor, as :func:`~torchrl_fl.experiments.recipes.load_actor` returns).
        test_seeds: Seeds of the evaluation env.
        episodes: Episodes per test seed.
        enforcer: Wrap the greedy actor in a
            :class:`~torchrl_fl.ConstraintEnforcer` (on Box actions: the env projects
            each action onto the allowed cells, :class:`~torchrl_fl.ActionProjection`).
        lookahead: The enforcer's rule: ``True`` (dead-end aware), ``False``
            (the paper's one-step rule) or ``"per-constraint"``.
        max_steps: Step cap per episode; a capped episode is recorded as
            truncated.
        eval_epsilon: Probability of a random action per step (0: greedy).
        device: Torch device of the agent and env.

    Returns:
        ``len(test_seeds) * episodes`` records, test seed by test seed.

    Raises:
        ConfigError: If a protocol setting is out of range, or does not apply to Box
            actions (``eval_epsilon > 0``, ``lookahead="per-constraint"``).
        TypeError: If ``agent`` is neither a folder nor a pair.
    """
    check_protocol(test_seeds, episodes, max_steps, eval_epsilon, device)
    config, q_actor, run = _load(agent, device)
    box = is_box_game(config.game)
    if box and eval_epsilon > 0:
        raise ConfigError(f"{setting('eval_epsilon', eval_epsilon)} takes random discrete "
                          f"actions, but {config.game!r} has Box actions: evaluate it greedily "
                          "(eval_epsilon=0).")
    if box and lookahead == "per-constraint":
        raise ConfigError(f"{setting('lookahead', lookahead)} is the discrete enforcer's rule; "
                          f"the projection of {config.game!r}'s Box actions takes True or False.")
    # The paper's protocol: raw reward, every constraint counted in partial reset mode.
    constraints = make_constraints(config.game, config.constraints, penalty=0.0, reset="partial",
                                   actions=config.actions)
    env_kwargs = evaluation_env_kwargs(config, constraints, enforce=enforcer,
                                       lookahead=lookahead, device=device)
    records = []
    for test_seed in test_seeds:
        env = make_env(config.game, constraints, seed=int(test_seed), **env_kwargs)
        try:
            policy = _policy(q_actor, constraints, env, enforcer=enforcer,
                             lookahead=lookahead, eval_epsilon=eval_epsilon, box=box)
            mode = ExplorationType.RANDOM if eval_epsilon > 0 else ExplorationType.DETERMINISTIC
            with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(mode):
                torch.manual_seed(int(test_seed))
                eps = run_episodes(env, policy, constraints, episodes=episodes,
                                   max_steps=max_steps)
        finally:
            env.close()
        for i, e in enumerate(eps):
            records.append(EpisodeRecord(
                run=run, game=config.game, method=config.method, algo=config.algo,
                constraints=tuple(c.name for c in constraints), train_seed=int(config.seed),
                enforcer=bool(enforcer), test_seed=int(test_seed), episode=i, **e))
        logger.info("%s enforcer=%s test seed %d: mean reward %.2f, violations %.2f", run,
                    enforcer, test_seed, sum(e["reward"] for e in eps) / len(eps),
                    sum(sum(e["violations"].values()) for e in eps) / len(eps))
    return records


def evaluate_runs(
    run_dirs: Iterable[str | os.PathLike],
    *,
    test_seeds: Sequence[int] = (0, 1, 2),
    episodes: int = 10,
    enforcer: Sequence[bool] = (False, True),
    lookahead: bool | str = True,
    max_steps: int = 10_000,
    eval_epsilon: float = 0.0,
    device: str = "cpu",
    progress: bool = False,
) -> Results:
    """Evaluate several trained runs, with and/or without the enforcer.

    Args:
        run_dirs: Run folders (one per trained agent, i.e. per training seed).
        test_seeds: Seeds of the evaluation env.
        episodes: Episodes per test seed.
        enforcer: The enforcer settings to evaluate, e.g. ``(False, True)``.
        lookahead: The enforcer's rule (see :func:`evaluate_agent`).
        max_steps: Step cap per episode.
        eval_epsilon: Probability of a random action per step.
        device: Torch device.
        progress: Show a tqdm progress bar over the episodes of all runs.

    Returns:
        The :class:`~torchrl_fl.experiments.results.Results`, with every run's
        full config and the protocol settings.

    Raises:
        ConfigError: If there are no runs or no enforcer settings, or two runs
            share a folder name.
    """
    run_dirs = [Path(d) for d in run_dirs]
    if not run_dirs:
        raise ConfigError("Expected at least one run folder, got none.")
    if not enforcer:
        raise ConfigError("Expected at least one enforcer setting (False and/or True), got none.")
    names = [d.name for d in run_dirs]
    if len(set(names)) != len(names):
        raise ConfigError(f"Run folders must have distinct names, got {names}.")
    check_protocol(test_seeds, episodes, max_steps, eval_epsilon, device)
    episodes_out: list[EpisodeRecord] = []
    runs = []
    # every agent loaded before the bar is drawn: a folder without a model is one error line
    agents = [(d, *load_actor(d, device=device)) for d in run_dirs]
    bar = None
    if progress:
        bar = tqdm(total=len(run_dirs) * len(enforcer) * len(test_seeds) * episodes,
                   unit="episode", dynamic_ncols=True,
                   desc=f"evaluating {len(run_dirs)} agents")
    try:
        for d, config, q_actor in agents:
            runs.append({"run": d.name, "run_dir": str(d), "config": config.to_dict()})
            for on in enforcer:
                for seed in test_seeds:
                    recs = evaluate_agent(
                        (config, q_actor), test_seeds=(seed,), episodes=episodes,
                        enforcer=bool(on), lookahead=lookahead, max_steps=max_steps,
                        eval_epsilon=eval_epsilon, device=device)
                    episodes_out += [dataclasses.replace(r, run=d.name) for r in recs]
                    if bar is not None:
                        bar.update(len(recs))
    finally:
        if bar is not None:
            bar.close()
    protocol = {"test_seeds": [int(s) for s in test_seeds], "episodes": episodes,
                "enforcer": [bool(e) for e in enforcer], "lookahead": lookahead,
                "max_steps": max_steps, "eval_epsilon": eval_epsilon, "reset": "partial",
                "shaping": False, "policy": "greedy" if eval_epsilon == 0 else "epsilon-greedy"}
    return Results(episodes_out, runs=runs, protocol=protocol)
