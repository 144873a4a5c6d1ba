"""The MuJoCo presets on Gymnasium's own HalfCheetah-v5 and Reacher-v5, and Reacher's labels.

The references here read the definitions, not the code: a joint angle's
quadrant from ``atan2`` (or MuJoCo's own joint positions), a torque's sign and
level from its value, and the violations from a plain-Python replay of the
prohibited words with the monitor's partial reset (the history restarts after
a violation and at each episode start).
"""

from __future__ import annotations

import math
import pickle

import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs import Compose, DoubleToFloat, GymEnv, SerialEnv, TransformedEnv

from torchrl_fl import Constraint, ConstraintError, ConstraintMonitor
from torchrl_fl.automata import ActionPartition, presets
from torchrl_fl.games import mujoco
from torchrl_fl.games.mujoco import ReacherQuadrantLabels
from torchrl_fl.transforms import Labeler

EDGES = (0.2, 0.4, 0.6, 0.8)


def _quadrant_of_angle(theta: float) -> int:
    """The quadrant of an angle: ``k`` for ``theta mod 2 pi`` in ``[k pi / 2, (k + 1) pi / 2)``."""
    return int((theta % (2 * math.pi)) // (math.pi / 2)) % 4


def _quadrant_of_signs(cos: float, sin: float) -> int:
    """The quadrant by the signs of cos and sin, zero counting as positive (the stated rule)."""
    right, up = cos >= 0, sin >= 0
    return {(True, True): 0, (False, True): 1, (False, False): 2, (True, False): 3}[(right, up)]


def _labels_of_cells(q1: int, q2: int) -> list[bool]:
    return [k == q1 for k in range(4)] + [k == q2 for k in range(4)]


def _observation(q1: np.ndarray, q2: np.ndarray, rest: np.ndarray) -> np.ndarray:
    return np.concatenate([np.stack([np.cos(q1), np.cos(q2), np.sin(q1), np.sin(q2)], -1), rest],
                          -1)


# ------------------------------------------------------------------ the labels

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reacher_labels_are_the_joint_quadrants_on_random_observations(dtype) -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(-3 * math.pi, 3 * math.pi, size=(3, 500, 2))
    obs = _observation(q[..., 0], q[..., 1], rng.normal(size=(3, 500, 6)))
    labels = ReacherQuadrantLabels()(torch.as_tensor(obs, dtype=dtype))
    assert labels.dtype == torch.bool and labels.shape == (3, 500, 8)
    want = [[_labels_of_cells(_quadrant_of_angle(a), _quadrant_of_angle(b)) for a, b in row]
            for row in q]
    assert labels.tolist() == want
    assert (labels[..., :4].sum(-1) == 1).all() and (labels[..., 4:].sum(-1) == 1).all()


def test_reacher_labels_on_the_axes_count_zero_as_positive() -> None:
    values = [0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300]
    rows, want = [], []
    for c1 in values:
        for s2 in values:
            rows.append([c1, 1.0, -0.5, s2] + [0.0] * 6)  # cos q1, cos q2, sin q1, sin q2
            want.append(_labels_of_cells(_quadrant_of_signs(c1, -0.5), _quadrant_of_signs(1.0, s2)))
    assert ReacherQuadrantLabels()(torch.tensor(rows, dtype=torch.float64)).tolist() == want


def test_reacher_labels_refuse_another_observation() -> None:
    labeler = ReacherQuadrantLabels()
    with pytest.raises(ConstraintError, match=r"Reacher's observation, float \[10\].*got a "
                                              r"torch.float64 observation of shape \(17,\)"):
        labeler(torch.zeros(17, dtype=torch.float64))
    with pytest.raises(ConstraintError, match="torch.int64 observation of shape"):
        labeler(torch.zeros(2, 10, dtype=torch.int64))
    # a Labeler meeting HalfCheetah's observation spec refuses it when the spec is built
    props = presets.labeling_of("reacher-revisit").declared
    env = TransformedEnv(GymEnv("HalfCheetah-v5"), Labeler(props, labeler))
    with pytest.raises(ConstraintError, match="shape \\(17,\\)"):
        env.observation_spec  # noqa: B018
    env.close()
    assert pickle.loads(pickle.dumps(labeler)) == labeler


def test_reacher_labels_follow_mujoco_joint_positions_on_a_rollout() -> None:
    # the physics state's joint angles (qpos), not the observation, are the reference here
    env = gymnasium.make("Reacher-v5")
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=1)
    observations, angles = [], []
    for _ in range(1000):
        observations.append(obs)
        angles.append(np.array(env.unwrapped.data.qpos[:2]))
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, size=2))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    labels = ReacherQuadrantLabels()(torch.as_tensor(np.stack(observations)))
    want = [_labels_of_cells(_quadrant_of_angle(a), _quadrant_of_angle(b)) for a, b in angles]
    assert labels.tolist() == want
    # the rollout went round: both joints visited several quadrants
    cells = {(a, b) for a, b in ((_quadrant_of_angle(a), _quadrant_of_angle(b))
                                 for a, b in angles)}
    assert len({a for a, _ in cells}) >= 3 and len({b for _, b in cells}) >= 2


def test_the_reacher_labeling_is_declared_as_its_presets_read_it() -> None:
    labeling = presets.labeling_of("reacher-revisit")
    assert labeling.envs == ("Reacher-v5",) and labeling.reads == "observation"
    assert labeling.labeler == type(ReacherQuadrantLabels()).__name__
    assert labeling.declared == Constraint.from_preset("reacher-revisit",
                                                       env="Reacher-v5").propositions
    assert presets.state_conditioned_for("Reacher-v5") == ("reacher-revisit",)


# ---------------------------------------------------------- from_preset on envs

def test_from_preset_reads_the_action_size_from_every_kind_of_env() -> None:
    gym_env = gymnasium.make("HalfCheetah-v5")
    torchrl_env = GymEnv("HalfCheetah-v5")
    for env in ("HalfCheetah-v5", gym_env, torchrl_env, TransformedEnv(torchrl_env,
                                                                       DoubleToFloat())):
        c = Constraint.from_preset("halfcheetah-dithering", env=env, joint=4, penalty=-1.0)
        assert c.alphabet == ActionPartition.sign(4, negative="n", positive="p", action_dim=6)
        assert (c.name, c.penalty, c.num_actions) == ("halfcheetah-dithering", -1.0, 2)
    gym_env.close()
    c = Constraint.from_preset("halfcheetah-overactuation", env="HalfCheetah-v4", joint=1,
                               window=2, threshold=7, reset="none", name="o")
    assert c.alphabet.dims == (1,) and c.alphabet.num_cells == 9 and c.reset == "none"
    assert c.name == "o" and c.dfa.accepts(["m4", "m3"]) and not c.dfa.accepts(["m4", "m2"])
    r = Constraint.from_preset("reacher-revisit", env="Reacher-v5")
    assert r.is_state_conditioned and r.alphabet.num_cells == 1 and r.alphabet.action_dim == 2
    for constraint in (c, r):  # as a ParallelEnv worker gets it
        copy = pickle.loads(pickle.dumps(constraint))
        assert copy.alphabet == constraint.alphabet and copy.dfa == constraint.dfa
        assert torch.equal(copy.transition_table, constraint.transition_table)
    # without an env: no action size declared (the monitor checks the spec)
    assert Constraint.from_preset("halfcheetah-dithering", joint=9).alphabet.action_dim is None


@pytest.mark.parametrize(("preset", "kwargs", "match"), [
    ("halfcheetah-dithering", {"env": "Hopper-v5"},
     "does not apply to 'Hopper-v5': use env='HalfCheetah-v5'"),
    ("halfcheetah-dithering", {"env": "HalfCheetah-v5", "joint": 6},
     r"invalid joint=6: expected a joint in \[0, 6\)"),
    ("halfcheetah-overactuation", {"env": "HalfCheetah-v5", "threshold": 20},
     "expected a threshold in"),
    ("reacher-revisit", {"env": "HalfCheetah-v5"}, "use env='Reacher-v5'"),
    ("halfcheetah-dithering", {"env": "HalfCheetah-v5", "alphabet": ["n", "p"]},
     "builds its own partition"),
    ("halfcheetah-dithering", {"env": "HalfCheetah-v5", "horizon": 3}, "no parameter 'horizon'"),
    ("no-1d-dithering", {"env": "ALE/Breakout-v5", "joint": 0}, "takes no preset parameters"),
])
def test_from_preset_refuses_what_does_not_apply(preset, kwargs, match) -> None:
    with pytest.raises(ConstraintError, match=match):
        Constraint.from_preset(preset, **kwargs)


def test_from_preset_refuses_an_action_space_the_partition_does_not_fit() -> None:
    # HalfCheetah's actions rescaled to [0, 1]: a sign threshold at 0 would leave a cell empty
    env = gymnasium.wrappers.RescaleAction(gymnasium.make("HalfCheetah-v5"), 0.0, 1.0)
    with pytest.raises(ConstraintError, match="threshold 0 of dimension 0 is not strictly inside "
                                              r"the bounds \(0, 1\)"):
        Constraint.from_preset("halfcheetah-dithering", env=env)
    env.close()


def test_from_preset_on_a_batched_env_asks_for_the_id() -> None:
    env = SerialEnv(2, lambda: GymEnv("HalfCheetah-v5"))
    with pytest.raises(ConstraintError, match="cannot read the env's id.*pass env= as the id"):
        Constraint.from_preset("halfcheetah-dithering", env=env)


def test_alphabet_for_a_box_env_points_to_partitions() -> None:
    with pytest.raises(ValueError, match=r"is a Box \(continuous actions\).*those of "
                                         r"'HalfCheetah-v5': \['halfcheetah-dithering', "
                                         r"'halfcheetah-overactuation'\]"):
        presets.alphabet_for("HalfCheetah-v5")
    low, high = mujoco.action_space_of("Reacher-v5")
    assert low.tolist() == [-1.0, -1.0] and high.tolist() == [1.0, 1.0]


# --------------------------------------------------------- monitors on MuJoCo

def _replay(violates, symbols, starts) -> list[bool]:
    """Violations of a word with partial resets: the history restarts after each and at starts."""
    history, out = [], []
    for symbol, start in zip(symbols, starts, strict=True):
        if start:
            history = []
        history.append(symbol)
        hit = violates(history)
        out.append(hit)
        if hit:
            history = []
    return out


def _level(a: float) -> int:
    return sum(1 for e in EDGES if a >= e) if a >= 0 else sum(1 for e in EDGES if a < -e)


def _window_sum(levels, window=3, threshold=5) -> bool:
    return any(sum(levels[-k:]) >= threshold for k in range(1, min(window, len(levels)) + 1))


def _alternates(signs) -> bool:
    last = signs[-6:]
    return len(last) == 6 and all(a != b for a, b in zip(last, last[1:], strict=False))


def test_halfcheetah_presets_monitored_on_the_real_env() -> None:
    joint = 2
    dither = Constraint.from_preset("halfcheetah-dithering", env="HalfCheetah-v5", joint=joint)
    over = Constraint.from_preset("halfcheetah-overactuation", env="HalfCheetah-v5", joint=joint)
    # masks over two different partitions' cells cannot be ANDed: each its own keys
    monitors = [ConstraintMonitor(c, mask_key=("constraints", c.name, "mask"),
                                  tally_key=("constraints", c.name, "tally"),
                                  mask_fallback_key=("constraints", c.name, "fallback"))
                for c in (dither, over)]
    env = TransformedEnv(GymEnv("HalfCheetah-v5"), Compose(DoubleToFloat(), *monitors))
    env.set_seed(0)
    torch.manual_seed(0)
    td = env.rollout(600, break_when_any_done=False)
    env.close()
    torque = td["action"][:, joint].tolist()
    starts = [True] + [False] * (len(torque) - 1)  # HalfCheetah runs 1000 steps: no episode end
    signs = ["p" if a >= 0 else "n" for a in torque]
    want_dither = _replay(_alternates, signs, starts)
    want_over = _replay(_window_sum, [_level(a) for a in torque], starts)
    got_dither = td[("next", *dither.violation_key)].reshape(-1).tolist()
    got_over = td[("next", *over.violation_key)].reshape(-1).tolist()
    assert got_dither == want_dither and got_over == want_over
    assert sum(want_dither) >= 5 and sum(want_over) >= 50  # both constraints were met


def test_reacher_revisit_monitored_on_the_real_env() -> None:
    revisit = Constraint.from_preset("reacher-revisit", env="Reacher-v5")
    labeler = Labeler(presets.labeling_of("reacher-revisit").declared, ReacherQuadrantLabels())
    env = TransformedEnv(GymEnv("Reacher-v5"), Compose(labeler, ConstraintMonitor(revisit)))
    env.set_seed(2)
    torch.manual_seed(2)
    td = env.rollout(1000, break_when_any_done=False)
    env.close()
    obs = td["observation"].numpy()  # the state each action was chosen in
    cells = [4 * _quadrant_of_angle(math.atan2(o[2], o[0]))
             + _quadrant_of_angle(math.atan2(o[3], o[1])) for o in obs]
    done = td["next", "done"].reshape(-1).tolist()
    starts = [True] + done[:-1]  # Reacher's episodes are 50 steps long

    def revisits(history):
        return len(history) >= 3 and history[-1] == history[-3] != history[-2]

    want = _replay(revisits, cells, starts)
    assert td[("next", *revisit.violation_key)].reshape(-1).tolist() == want
    assert sum(want) >= 2  # a revisit happened


@pytest.mark.parametrize(("preset", "reads"), [("halfcheetah-dithering", _alternates),
                                               ("halfcheetah-overactuation", _window_sum)])
def test_halfcheetah_presets_enforced_by_the_projection(preset, reads) -> None:
    from torchrl_fl.transforms import ActionProjection

    joint = 1
    c = Constraint.from_preset(preset, env="HalfCheetah-v5", joint=joint)
    env = TransformedEnv(GymEnv("HalfCheetah-v5"),
                         Compose(DoubleToFloat(), ConstraintMonitor(c), ActionProjection(c)))
    env.set_seed(1)
    torch.manual_seed(1)
    td = env.rollout(400, break_when_any_done=False)
    env.close()
    executed = td["next", "constraints", "executed_action"]
    assert td[("next", *c.violation_key)].sum() == 0
    # the executed torques, replayed, never violate; the policy's own would have
    level_or_sign = ((lambda a: "p" if a >= 0 else "n") if reads is _alternates else _level)
    starts = [True] + [False] * (executed.shape[0] - 1)
    assert not any(_replay(reads, [level_or_sign(a) for a in executed[:, joint].tolist()],
                           starts))
    assert any(_replay(reads, [level_or_sign(a) for a in td["action"][:, joint].tolist()],
                       starts))
    # only the read joint moves, and only where the projection says it did
    moved = td["next", "constraints", "projected"].reshape(-1)
    others = [d for d in range(6) if d != joint]
    assert torch.equal(executed[:, others], td["action"][:, others])
    assert torch.equal(executed[:, joint] != td["action"][:, joint], moved) and moved.any()
