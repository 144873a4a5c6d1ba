"""State-conditioned constraints on real envs: Labeler, monitor and enforcer.

Oracles: the labels are recomputed from the stored observations in plain
numpy (not through MinAtarLabels), and the DFA is replayed in plain Python
on the LabeledDFA's table, with the labels of the observation in which each
action was chosen.
"""

from __future__ import annotations

import functools
import pickle
import random
import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from tests.transforms._helpers import breakout_screen_labels, make_gym
from torchrl_fl import Constraint, ConstraintEnforcer, ConstraintError, ConstraintMonitor
from torchrl_fl.automata import Propositions, UnknownPropositionError, presets
from torchrl_fl.automata.labeled import product_game
from torchrl_fl.transforms import Labeler, MinAtarLabels

SI = "MinAtar/SpaceInvaders-v1"
MODES = ["full", "partial", "none"]


@pytest.fixture(autouse=True)
def _threads(one_thread):
    yield


def si_labels(obs: np.ndarray) -> dict[str, bool]:
    """Space Invaders' propositions of one observation [10, 10, 6], in plain numpy."""
    cannon = np.flatnonzero(obs[9, :, 0])
    if cannon.size == 0:
        return {"alien-above": False, "bullet-near": False, "bullet-above": False}
    col = int(cannon[0])
    bullets = obs[6:9, :, 5]
    return {
        "alien-above": bool(obs[:, col, 1].any()),
        "bullet-near": bool(bullets[:, max(col - 1, 0) : col + 2].any()),
        "bullet-above": bool(bullets[:, col].any()),
    }


def stacked_monitors(constraints, **monitor_kw):
    """One monitor per constraint, sharing the action mask: all but the last write its tally."""
    last = len(constraints) - 1
    return [ConstraintMonitor(c, write_tally=i < last, **monitor_kw)
            for i, c in enumerate(constraints)]


def make_si_monitored(constraints, **monitor_kw):
    props = MinAtarLabels.propositions("space_invaders")
    monitors = stacked_monitors(constraints, **monitor_kw)
    return TransformedEnv(make_gym(SI, True),
                          Compose(Labeler(props, MinAtarLabels("space_invaders")), *monitors))


def run(env, steps, gen, reset_prob, policy=None):
    """Step with random (or policy) actions and random partial resets; keep what the oracle uses."""
    td = env.reset()
    batch = env.batch_size
    n = env.full_action_spec["action"].space.n
    starts = torch.ones(batch, dtype=torch.bool)
    records = []
    for _ in range(steps):
        if policy is None:
            td.set("action", torch.randint(0, n, batch, generator=gen))
        else:
            td = policy(td)
        obs = td["observation"].clone()
        no_allowed = td.get("enforcer_no_allowed", torch.zeros((*batch, 1), dtype=torch.bool))
        td = env.step(td)
        records.append({"obs": obs, "action": td["action"].clone(), "starts": starts.clone(),
                        "next": td["next"].clone(), "no_allowed": no_allowed.clone()})
        td = step_mdp(td)
        reset = td["done"].reshape(batch) | (torch.rand(batch, generator=gen) < reset_prob)
        if reset.any():
            td.set("_reset", reset.unsqueeze(-1))
            td = env.reset(td)
        starts = reset
    return records


def replay(c: Constraint, records, b: int):
    """Plain-Python replay of env ``b``: states, violations and masks (labels from the obs)."""
    ldfa = c.dfa
    table, accepting = ldfa.dfa.transitions, ldfa.accepting
    alphabet = c.alphabet
    q = ldfa.start
    states, flags, masks = [], [], []
    for r in records:
        if r["starts"][b]:
            q = ldfa.start
        labels = {n for n, v in si_labels(r["obs"][b].numpy()).items() if v}
        q = int(table[q, ldfa.step_index(alphabet.symbol_of(int(r["action"][b])), labels)])
        violated = q in accepting
        if violated and c.reset == "partial":
            q = ldfa.start
        states.append(q)
        flags.append(violated)
        following = {n for n, v in si_labels(r["next"]["observation"][b].numpy()).items() if v}
        masks.append(c.mask_table[q, ldfa.label_index(following)].tolist())
    return states, flags, masks


@pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
@pytest.mark.parametrize("mode", MODES)
def test_monitor_equals_offline_replay_with_random_partial_resets(mode, inside):
    c = Constraint.from_preset("si-no-dithering-unless-dodging", env=SI, reset=mode)
    blind = Constraint.from_preset("si-no-blind-fire", env=SI, reset=mode)
    if inside:  # labeler and monitors inside the workers
        env = SerialEnv(3, functools.partial(make_si_monitored, [c]))
    else:
        props = MinAtarLabels.propositions("space_invaders")
        env = TransformedEnv(
            SerialEnv(3, functools.partial(make_gym, SI, True)),
            Compose(Labeler(props, MinAtarLabels("space_invaders")), ConstraintMonitor(c),
                    ConstraintMonitor(blind, mask_key=None)),
        )
    env.set_seed(1)
    gen = torch.Generator().manual_seed(1)
    records = run(env, 150, gen, reset_prob=0.06)
    assert any(r["starts"].any() and not r["starts"].all() for r in records)
    total = 0
    for b in range(3):
        states, flags, masks = replay(c, records, b)
        assert [int(r["next"][c.state_key][b]) for r in records] == states
        assert [bool(r["next"][c.violation_key][b]) for r in records] == flags
        assert [r["next"]["action_mask"][b].tolist() for r in records] == masks
        total += sum(flags)
        if not inside:
            blind_flags = replay(blind, records, b)[1]
            assert [bool(r["next"][blind.violation_key][b]) for r in records] == blind_flags
            total += sum(blind_flags)
    assert total > 0  # the check saw violations


def test_labels_sit_next_to_the_observation_and_specs_hold():
    c = Constraint.from_preset("si-no-blind-fire", env=SI)
    env = make_si_monitored([c])
    check_env_specs(env, seed=0)
    td = env.rollout(30, break_when_any_done=False)
    for t in range(30):
        want = si_labels(td["observation"][t].numpy())
        got = {k: bool(td["labels", k][t]) for k in want}
        assert got == want
        assert td["labels", "alien-above"][t].shape == (1,)


def test_labeler_pickles_and_runs_in_workers():
    labeler = Labeler(MinAtarLabels.propositions("seaquest"), MinAtarLabels("seaquest"))
    clone = pickle.loads(pickle.dumps(labeler))
    obs = torch.zeros(2, 10, 10, 10, dtype=torch.bool)
    obs[1, 1, 4, 0] = True  # the sub one row below the surface
    obs[1, 9, 3:9, 8] = True  # six divers
    from tensordict import TensorDict

    out = clone(TensorDict({"observation": obs}, [2]))
    assert out["labels", "near-surface"].squeeze(-1).tolist() == [False, True]
    assert out["labels", "six-divers"].squeeze(-1).tolist() == [False, True]
    assert out["labels", "no-divers"].squeeze(-1).tolist() == [True, False]


# ---------------------------------------------------------------- enforcement
def random_q(num_actions, gen):
    return TensorDictModule(
        lambda obs: torch.randn(*obs.shape[:-3], num_actions, generator=gen),
        ["observation"], ["action_value"],
    )


@pytest.mark.parametrize("game", ["breakout", "space_invaders", "seaquest"])
def test_enforcer_never_violates_a_state_conditioned_preset(game):
    env_id = {"breakout": "MinAtar/Breakout-v1", "space_invaders": SI,
              "seaquest": "MinAtar/Seaquest-v1"}[game]
    alphabet = presets.alphabet_for(env_id)
    cs = [Constraint.from_preset(n, alphabet=alphabet, reset="none")
          for n in presets.state_conditioned_names(game)]
    props = MinAtarLabels.propositions(game)
    env = TransformedEnv(SerialEnv(3, functools.partial(make_gym, env_id, True)),
                         Compose(Labeler(props, MinAtarLabels(game)),
                                 *stacked_monitors(cs)))
    env.set_seed(2)
    gen = torch.Generator().manual_seed(2)
    enforcer = ConstraintEnforcer(random_q(alphabet.num_actions, gen), cs,
                                  spec=Categorical(alphabet.num_actions))
    records = run(env, 200, gen, reset_prob=0.05, policy=enforcer)
    for c in cs:
        assert sum(int(r["next"][c.violation_key].sum()) for r in records) == 0, c.name
    assert enforcer.num_no_allowed == 0
    # the same envs violate without the enforcer (the check can fail)
    unenforced = run(env, 200, gen, reset_prob=0.05)
    assert sum(int(r["next"][c.violation_key].sum()) for r in unenforced for c in cs) > 0


class CartPoleLabels(torch.nn.Module):
    """Two propositions of a CartPole observation: leaning right, moving right."""

    def forward(self, obs):
        return torch.stack([obs[..., 2] > 0, obs[..., 1] > 0], -1)


def _random_guarded(rng):
    step = lambda: rng.choice(["l", "r", "l", "r", "."]) + rng.choice(  # noqa: E731
        ["", "<lean>", "<!lean>", "<move>", "<lean & !move>", "<lean | move>"])
    body = " ".join(step() for _ in range(rng.randint(1, 3)))
    return ".* " + (f"({body}){{2}}" if rng.random() < 0.3 else body)


@pytest.mark.parametrize("seed", range(6))
def test_mask_never_lets_a_violation_through_on_random_guarded_constraints(seed):
    rng = random.Random(seed)
    props = Propositions(["lean", "move"])
    patterns = [_random_guarded(rng) for _ in range(2)]
    patterns[0] += " r<lean>"  # at least one state-conditioned constraint
    cs = [Constraint.from_regex(f"c{i}", p, ["l", "r"], propositions=props,
                                reset=rng.choice(MODES[1:])) for i, p in enumerate(patterns)]
    env = TransformedEnv(SerialEnv(3, functools.partial(make_gym, "CartPole-v1", True)),
                         Compose(Labeler(props, CartPoleLabels()),
                                 *stacked_monitors(cs)))
    env.set_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    enforcer = ConstraintEnforcer(
        TensorDictModule(lambda obs: torch.randn(*obs.shape[:-1], 2, generator=gen),
                         ["observation"], ["action_value"]), cs, spec=Categorical(2))
    records = run(env, 150, gen, reset_prob=0.1, policy=enforcer)
    # a step violates only where the enforcer had no allowed action
    for r in records:
        violated = torch.stack([r["next"][c.violation_key] for c in cs]).any(0)
        assert not (violated & ~r["no_allowed"]).any(), patterns
    # from a winning joint start (the product game), it never runs out of allowed actions
    _, _, _, allowed = product_game([c.dfa for c in cs], cs[0].alphabet)
    start = cs[0].start * cs[1].num_states + cs[1].start
    if allowed[start].any(-1).all():
        assert enforcer.num_no_allowed == 0, patterns
    # random actions do violate these constraints (the check can fail)
    unenforced = run(env, 100, gen, reset_prob=0.1)
    assert sum(int(r["next"][c.violation_key].sum()) for r in unenforced for c in cs) > 0


# ---------------------------------------------------------------- bad input
def test_labeling_function_with_wrong_dtype_or_shape_is_a_clear_error():
    props = Propositions(["lean", "move"])
    for fn, got in [(lambda obs: (obs[..., :2] > 0).float(), "torch.float32"),
                    (lambda obs: obs[..., :1] > 0, r"shape \(1,\)"),
                    (lambda obs: [True, False], "list")]:
        env = TransformedEnv(make_gym(), Labeler(props, fn))
        with pytest.raises(ConstraintError, match=got) as info:
            env.reset()
        assert "expected a torch.bool tensor of shape (2,)" in str(info.value)


def test_labels_the_declarations_rule_out_are_refused():
    props = Propositions(["lean", "move"], exclusive=[["lean", "move"]])
    env = TransformedEnv(make_gym(), Labeler(props, lambda obs: obs[..., :2] == obs[..., :2]))
    with pytest.raises(ConstraintError, match="break the declarations"):
        env.reset()


def test_monitor_without_labels_says_to_add_a_labeler():
    c = Constraint.from_regex("c", ".* l<lean>", ["l", "r"], propositions=Propositions(["lean"]))
    with pytest.raises(ConstraintError, match=r"\('labels', 'lean'\).*Labeler"):
        TransformedEnv(make_gym(), ConstraintMonitor(c)).reset()


def test_labels_missing_at_step_time_are_a_clear_error():
    props = Propositions(["lean"])
    c = Constraint.from_regex("c", ".* l<lean>", ["l", "r"], propositions=props)
    env = TransformedEnv(make_gym(), Compose(Labeler(props, lambda o: o[..., 2:3] > 0),
                                            ConstraintMonitor(c)))
    td = env.reset()
    del td["labels"]
    with pytest.raises(ConstraintError, match=r"label \('labels', 'lean'\) is missing from the "
                                              r"step's input"):
        env.step(td.set("action", torch.tensor([1, 0])))


def test_unknown_proposition_in_a_constraint_pattern():
    with pytest.raises(UnknownPropositionError, match="'alien'.*\\['lean'\\]"):
        Constraint.from_regex("c", ".* l<alien>", ["l", "r"], propositions=Propositions(["lean"]))


def test_ale_breakout_ram_labels_agree_with_the_screen():
    from torchrl_fl.transforms.labels import AtariBreakoutRAMLabels

    c = Constraint.from_preset("ale-breakout-no-moving-away", env="ALE/Breakout-v5")
    props = presets.minatar_propositions("ale_breakout")
    env = TransformedEnv(make_gym("ALE/Breakout-v5", True),
                         Compose(Labeler(props, AtariBreakoutRAMLabels()), ConstraintMonitor(c)))
    env.set_seed(0)
    ale = env.base_env._env.unwrapped.ale
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    seen, compared = {k: set() for k in props.names}, 0
    for t in range(300):
        action = 1 if t % 40 == 0 else int(torch.randint(0, 4, (), generator=gen))
        td = env.step(td.set("action", torch.tensor(action)))
        want = breakout_screen_labels(ale.getScreenRGB())
        if want is not None:
            got = {k: bool(td["next", "labels", k]) for k in props.names}
            assert got == want, t
            compared += 1
            for k, v in got.items():
                seen[k].add(v)
        td = step_mdp(td)
        if td["done"].any():
            td = env.reset()
    assert compared > 80 and all(v == {True, False} for v in seen.values())
    # the enforcer keeps it at zero violations on the same env
    q_values = TensorDictModule(lambda obs: torch.randn(*obs.shape[:-1], 4, generator=gen),
                                ["observation"], ["action_value"])
    enforcer = ConstraintEnforcer(q_values, [c], spec=Categorical(4))
    enforced = env.rollout(200, enforcer, break_when_any_done=False)
    assert int(enforced["next", c.violation_key].sum()) == 0


def test_labels_and_monitor_inside_parallel_workers_match_the_replay():
    from torchrl.envs import ParallelEnv

    c = Constraint.from_preset("si-no-blind-fire", env=SI, reset="partial")
    env = ParallelEnv(2, functools.partial(make_si_monitored, [c]), mp_start_method="fork")
    try:
        check_env_specs(env, seed=3)
        gen = torch.Generator().manual_seed(3)
        records = run(env, 60, gen, reset_prob=0.1)
        for b in range(2):
            states, flags, masks = replay(c, records, b)
            assert [bool(r["next"][c.violation_key][b]) for r in records] == flags
            assert [r["next"]["action_mask"][b].tolist() for r in records] == masks
        assert sum(sum(replay(c, records, b)[1]) for b in range(2)) > 0
    finally:
        env.close()


def test_two_state_conditioned_monitors_combine_their_masks():
    cs = [Constraint.from_preset(n, env=SI, reset="partial")
          for n in ("si-no-blind-fire", "si-no-standing-under-fire")]
    env = TransformedEnv(SerialEnv(2, functools.partial(make_gym, SI, True)),
                         Compose(Labeler(MinAtarLabels.propositions("space_invaders"),
                                         MinAtarLabels("space_invaders")),
                                 *stacked_monitors(cs)))
    env.set_seed(4)
    records = run(env, 120, torch.Generator().manual_seed(4), reset_prob=0.05)
    checked = 0
    for b in range(2):
        per = [replay(c, records, b)[2] for c in cs]  # each constraint's own mask
        for t, r in enumerate(records):
            want = [x and y for x, y in zip(per[0][t], per[1][t], strict=True)]
            if any(want):  # the AND is not empty: it is the mask (else the joint rule)
                assert r["next"]["action_mask"][b].tolist() == want
                checked += 1
    assert checked > 100


def test_enforcer_reads_the_labels_and_refuses_bad_ones():
    from tensordict import TensorDict

    props = Propositions(["a", "b"], exclusive=[["a", "b"]])
    c = Constraint.from_regex("c", ".* f<a | b>", ["n", "f"], propositions=props)
    q = TensorDictModule(lambda x: x, ["q"], ["action_value"])
    enforcer = ConstraintEnforcer(q, [c], spec=Categorical(2))
    td = TensorDict({"q": torch.tensor([[0.0, 1.0]] * 3),
                     ("constraints", "c", "state"): torch.zeros(3, dtype=torch.long),
                     ("labels", "a"): torch.tensor([[False], [True], [False]]),
                     ("labels", "b"): torch.tensor([[False], [False], [True]])}, [3])
    assert enforcer(td.clone())["action"].tolist() == [1, 0, 0]  # f only with neither
    bad = td.clone()
    bad["labels", "b"] = torch.tensor([[False], [True], [True]])  # a and b in row 1
    with pytest.raises(ConstraintError, match="rule out"):
        enforcer(bad)
    missing = td.clone()
    del missing["labels", "b"]
    with pytest.raises(ConstraintError, match=r"label \('labels', 'b'\) is missing"):
        enforcer(missing)


# ------------------------------------------------ a labeler meets another game's observations


def _minatar_space(env_id: str):
    import gymnasium

    make_gym(env_id)  # registers the MinAtar ids
    env = gymnasium.make(env_id)
    try:
        return env.observation_space
    finally:
        env.close()


@pytest.mark.parametrize(("labeling", "env_id", "expected"), [
    ("seaquest", "MinAtar/Breakout-v1", "MinAtarLabels('seaquest') reads MinAtar Seaquest"),
    ("ale_breakout", "MinAtar/Breakout-v1", "AtariBreakoutRAMLabels reads the RAM of ALE Breakout"),
    ("breakout", "MinAtar/SpaceInvaders-v1", "MinAtarLabels('breakout') reads MinAtar Breakout"),
    ("space_invaders", "MinAtar/Seaquest-v1",
     "MinAtarLabels('space_invaders') reads MinAtar Space Invaders"),
])
def test_a_labeler_refuses_another_games_frame_at_the_spec_and_at_the_call(labeling, env_id,
                                                                            expected):
    from torchrl_fl.transforms import AtariBreakoutRAMLabels

    space = _minatar_space(env_id)  # gymnasium's own space: the shape the message must name
    found = f"got a bool observation of shape {tuple(space.shape)}"
    fn = AtariBreakoutRAMLabels() if labeling == "ale_breakout" else MinAtarLabels(labeling)
    labeler = Labeler(presets.minatar_propositions(labeling), fn)  # reads "observation"
    env = TransformedEnv(make_gym(env_id, True), labeler)
    with pytest.raises(ConstraintError, match=f"{re.escape(expected)}.*{re.escape(found)}"):
        _ = env.observation_spec  # the labeler meets its env's spec
    with pytest.raises(ConstraintError, match=re.escape(found)):
        env.reset()
    frame = torch.as_tensor(space.sample()).unsqueeze(0)  # a direct call, batch [1]
    with pytest.raises(ConstraintError, match=re.escape(f"shape {(1, *space.shape)}")):
        labeler.labels(TensorDict({"observation": frame}, [1]))


def test_minatar_labels_refuse_ale_ids_and_ale_pixels():
    with pytest.raises(ConstraintError, match="Invalid MinAtar game 'ALE/Breakout-v5'.*"
                                              "AtariBreakoutRAMLabels"):
        MinAtarLabels("ALE/Breakout-v5")
    from torchrl.envs import GymEnv

    pixels = GymEnv("ALE/Breakout-v5", obs_type="grayscale")
    env = TransformedEnv(pixels, Labeler(MinAtarLabels.propositions("breakout"),
                                         MinAtarLabels("breakout")))
    with pytest.raises(ConstraintError, match=re.escape("got a uint8 observation of shape "
                                                        "(210, 160)")):
        _ = env.observation_spec


@pytest.mark.parametrize("ball_left_pixel", range(95, 122))
def test_ram_labels_side_is_symmetric_about_the_paddle(ball_left_pixel):
    """The ball is left / right when its centre is past the paddle's left / right pixel edge.

    The paddle spans the pixel columns ``p .. p + 15`` (edges ``p`` and ``p + 16``), the 2-pixel
    ball ``x, x + 1`` (centre at edge ``x + 1``); a centre on an edge is neither side.
    """
    from torchrl_fl.transforms import AtariBreakoutRAMLabels

    paddle = 100
    ram = torch.zeros(128, dtype=torch.uint8)
    ram[72], ram[99], ram[101] = paddle + 47, ball_left_pixel + 49, 100
    left, right, _ = AtariBreakoutRAMLabels()(ram).tolist()
    centre = ball_left_pixel + 1
    assert (left, right) == (centre < paddle, centre > paddle + 16)
    # mirrored about the paddle's centre (p + 8), the ball is on the other side
    mirrored = 2 * (paddle + 8) - centre - 1
    ram[99] = mirrored + 49
    assert AtariBreakoutRAMLabels()(ram).tolist()[:2] == [right, left]
