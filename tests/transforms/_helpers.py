"""Env factories (module-level, so batched envs can pickle them) and the offline oracle."""

from __future__ import annotations

import numpy as np
import torch
from torchrl.data import OneHot
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import step_mdp

from torchrl_fl import Constraint, ConstraintMonitor

LR = ["l", "r"]  # CartPole: action 0 pushes left, 1 pushes right


def lr_constraint(pattern: str = ".* (l r){2}", reset: str = "partial", **kw) -> Constraint:
    return Constraint.from_regex(kw.pop("name", "c"), pattern, LR, reset=reset, **kw)


def make_gym(env_id: str = "CartPole-v1", categorical: bool = False) -> GymEnv:
    kwargs = {"obs_type": "ram"} if env_id.startswith("ALE/") else {}
    if env_id.startswith("MinAtar/"):
        import gymnasium
        import minatar.gym

        if env_id not in gymnasium.registry:
            minatar.gym.register_envs()
    return GymEnv(env_id, categorical_action_encoding=categorical, **kwargs)


def make_monitored(constraint: Constraint, env_id: str = "CartPole-v1",
                   categorical: bool = False, **kw) -> TransformedEnv:
    return TransformedEnv(make_gym(env_id, categorical), ConstraintMonitor(constraint, **kw))


def oracle(constraint: Constraint, actions, starts, state: int | None = None):
    """Replay one env's actions with ``dfa.step`` in plain Python.

    ``starts[t]`` says the env was reset right before step ``t``; ``state`` is
    the DFA state before the first step when it is not a start. Returns the
    state written in ``next`` and the violation flag of every step.
    """
    dfa, alphabet, mode = constraint.dfa, constraint.alphabet, constraint.reset
    state = dfa.start if state is None else state
    states, violations = [], []
    for action, start in zip(actions, starts, strict=True):
        if start:
            state = dfa.start
        state = dfa.step(state, alphabet.symbol_of(int(action)))
        violated = state in dfa.accepting
        if violated and mode == "partial":
            state = dfa.start
        states.append(state)
        violations.append(violated)
    return states, violations


def action_indices(action: torch.Tensor, categorical: bool) -> torch.Tensor:
    return action if categorical else action.argmax(-1)


def biased_actions(env, gen: torch.Generator, favoured=(), weight: float = 4.0):
    """Random actions for every env of the batch, ``favoured`` indices more likely."""
    spec = env.full_action_spec["action"]
    n = spec.space.n
    probs = torch.ones(n)
    probs[list(favoured)] = weight
    idx = torch.multinomial(probs, env.batch_size.numel(), replacement=True, generator=gen)
    idx = idx.reshape(env.batch_size)
    if isinstance(spec, OneHot):
        return torch.nn.functional.one_hot(idx, n).to(spec.dtype)
    return idx


def run_with_random_resets(env, steps: int, gen: torch.Generator, reset_prob: float = 0.1,
                           favoured=(), twin=None):
    """Step a batched env, resetting random envs (and done ones) between steps.

    Returns a list of per-step records: actions, starts, the ``next`` tensordict;
    and, when ``twin`` is given, the twin env's ``next`` for the same actions/resets.
    """
    td = env.reset()
    twin_td = twin.reset() if twin is not None else None
    batch = env.batch_size
    starts = torch.ones(batch, dtype=torch.bool)
    records = []
    for _ in range(steps):
        action = biased_actions(env, gen, favoured)
        td = env.step(td.set("action", action))
        rec = {"action": action, "starts": starts.clone(), "next": td["next"].clone()}
        td = step_mdp(td)
        if twin is not None:
            twin_td = twin.step(twin_td.set("action", action))
            rec["twin"] = twin_td["next"].clone()
            twin_td = step_mdp(twin_td)
        records.append(rec)
        done = td["done"].reshape(batch)
        reset = done | (torch.rand(batch, generator=gen) < reset_prob)
        if reset.any():
            td.set("_reset", reset.unsqueeze(-1))
            td = env.reset(td)
            if twin is not None:
                twin_td.set("_reset", reset.unsqueeze(-1))
                twin_td = twin.reset(twin_td)
        starts = reset
    return records


def breakout_screen_labels(screen: np.ndarray) -> dict[str, bool] | None:
    """Breakout's propositions from the rendered frame (paddle and ball are (200, 72, 72))."""
    red = (screen == [200, 72, 72]).all(-1)
    paddle = np.flatnonzero(red[190, 8:152])
    ys, xs = np.nonzero(red[93:188, 8:152])
    if not paddle.size or not xs.size or ys.min() + 93 >= 185:  # none, or touching the paddle
        return None
    # Pixel edges: the paddle spans [left, right), the 2-pixel ball is centred at its left + 1.
    left, right, ball = paddle.min() + 8, paddle.max() + 8 + 1, xs.min() + 8 + 1
    return {"ball-left": bool(ball < left), "ball-right": bool(ball > right),
            "ball-low": bool(ys.min() + 93 >= 150)}
