"""The continuous-control presets' automata against plain-Python readings of their definitions.

Each reference below is written from the preset's definition (the follow-up
paper's constraint as the presets read it), not from the code under test:

- dithering: the last six sign symbols alternate;
- over-actuation: some window of the last 1..window levels sums to the threshold;
  a torque's level counts the edges 0.2, 0.4, 0.6, 0.8 of ``|a|`` it reaches,
  a value on a threshold of ``a`` being in the upper bin;
- revisit: the last three quadrant cells are ``a b a`` with ``b != a``.
"""

from __future__ import annotations

import itertools
import math
import random
import subprocess
import sys

import numpy as np
import pytest

from torchrl_fl.automata import ActionPartition, AutomataError, LabeledDFA, presets
from torchrl_fl.games import mujoco

EDGES = (0.2, 0.4, 0.6, 0.8)


def _dithers(word: list[str]) -> bool:
    last = word[-6:]
    return len(last) == 6 and all(a != b for a, b in zip(last, last[1:], strict=False))


def _overactuates(levels: list[int], window: int, threshold: int) -> bool:
    return any(sum(levels[-k:]) >= threshold for k in range(1, min(window, len(levels)) + 1))


def _revisits(cells: list[int]) -> bool:
    return len(cells) >= 3 and cells[-1] == cells[-3] and cells[-2] != cells[-1]


def _level(a: float) -> int:
    """A torque's level: ``a``'s bin, cut at -0.8 ... 0.8, a threshold value in the upper bin."""
    if a >= 0:
        return sum(1 for e in EDGES if a >= e)
    return sum(1 for e in EDGES if a < -e)


def _cell_labels(cell: int) -> set[str]:
    return {f"j1-q{cell // 4}", f"j2-q{cell % 4}"}


# ------------------------------------------------------------------- dithering

def test_dithering_dfa_is_six_alternating_signs_on_random_words() -> None:
    rng = random.Random(0)
    partition, dfa = presets.build_continuous("halfcheetah-dithering", 6)
    assert set(dfa.symbols) == {"n", "p"} and partition.action_symbols == ("n", "p")
    violations = 0
    for _ in range(300):
        word: list[str] = []
        q = dfa.start
        for _ in range(rng.randint(1, 40)):
            # alternate often, so that six alternations in a row happen
            flip = rng.random() < 0.8
            word.append(("p" if word[-1] == "n" else "n") if word and flip else rng.choice("np"))
            q = dfa.step(q, word[-1])
            assert (q in dfa.accepting) == _dithers(word), word
            violations += _dithers(word)
    assert violations > 100  # the words reached the constraint often


def test_dithering_reads_the_joint_sign_with_zero_positive() -> None:
    for joint in range(6):
        partition, _ = presets.build_continuous("halfcheetah-dithering", 6, joint=joint)
        assert partition.dims == (joint,) and partition.action_dim == 6
        actions = np.zeros((3, 6))
        actions[:, joint] = [-1e-9, 0.0, 0.7]
        actions[:, (joint + 1) % 6] = -1.0  # another joint is not read
        assert [partition.symbol_of(c) for c in partition.cell_of(actions)] == ["n", "p", "p"]


# --------------------------------------------------------------- over-actuation

@pytest.mark.parametrize(("window", "threshold"), [(3, 5), (1, 3), (2, 8), (4, 9), (3, 1)])
def test_overactuation_dfa_is_a_window_sum_on_random_words(window: int, threshold: int) -> None:
    rng = random.Random(window * 100 + threshold)
    _, dfa = presets.build_continuous("halfcheetah-overactuation", 6, window=window,
                                      threshold=threshold)
    seen = {False: 0, True: 0}
    for _ in range(200):
        levels: list[int] = []
        q = dfa.start
        for _ in range(rng.randint(1, 30)):
            levels.append(rng.choice([0, 0, 1, 1, 2, 3, 4]))
            q = dfa.step(q, f"m{levels[-1]}")
            want = _overactuates(levels, window, threshold)
            assert (q in dfa.accepting) == want, (levels, window, threshold)
            seen[want] += 1
    assert min(seen.values()) > 50


def test_overactuation_windows_are_every_minimal_window() -> None:
    # brute force: every tuple of levels of length <= window whose sum reaches the threshold
    # and none of whose proper suffixes does
    for window, threshold in [(3, 5), (2, 4), (4, 7)]:
        brute = {
            w for k in range(1, window + 1) for w in itertools.product(range(5), repeat=k)
            if sum(w) >= threshold and all(sum(w[i:]) < threshold for i in range(1, k))
        }
        assert set(mujoco.overactuation_windows(window, threshold)) == brute


def test_overactuation_levels_are_the_papers_truncation_away_from_the_edges() -> None:
    rng = np.random.default_rng(0)
    partition, _ = presets.build_continuous("halfcheetah-overactuation", 6, joint=3)
    values = rng.uniform(-1.0, 1.0, size=2000)
    on_edges = np.array([s * e for e in EDGES for s in (-1.0, 1.0)] + [0.0, -1.0, 1.0])
    values = np.concatenate([values, on_edges])
    actions = rng.uniform(-1.0, 1.0, size=(values.size, 6))
    actions[:, 3] = values
    got = [int(partition.symbol_of(c)[1:]) for c in partition.cell_of(actions)]
    assert got == [_level(float(a)) for a in values]
    # the follow-up paper's |int(5 a)| agrees except on the negative edges and at |a| = 1
    for a, level in zip(values, got, strict=True):
        if not (np.isclose(abs(a) * 5, round(abs(a) * 5)) and (a < 0 or abs(a) == 1.0)):
            assert level == abs(int(5 * a)), a
    # where the two readings differ, as the preset's line says
    assert _level(-0.4) == 1 and abs(int(5 * -0.4)) == 2
    assert _level(1.0) == 4 and abs(int(5 * 1.0)) == 5
    assert "-0.2, -0.4, -0.6, -0.8" in presets.describe("halfcheetah-overactuation")


# ---------------------------------------------------------------------- revisit

def test_revisit_dfa_is_a_b_a_over_quadrant_cells_on_random_words() -> None:
    rng = random.Random(2)
    _, ldfa = presets.build_continuous("reacher-revisit", 2)
    assert isinstance(ldfa, LabeledDFA) and ldfa.num_labels == 16
    seen = {False: 0, True: 0}
    for _ in range(200):
        few = rng.sample(range(16), rng.randint(2, 4))  # few cells: revisits are common
        cells: list[int] = []
        q = ldfa.start
        for _ in range(rng.randint(1, 30)):
            cells.append(rng.choice(few))
            q = ldfa.trace([("any", _cell_labels(cells[-1]))], q)[-1]
            want = _revisits(cells)
            assert (q in ldfa.accepting) == want, cells
            seen[want] += 1
    assert min(seen.values()) > 100


def test_revisit_reads_no_action() -> None:
    partition, ldfa = presets.build_continuous("reacher-revisit", 2)
    assert partition.num_cells == 1 and partition.has_geometry and partition.action_dim == 2
    assert partition.cell_of(np.array([[-1.0, 1.0], [0.3, -0.2]])).tolist() == [0, 0]
    assert ldfa.actions == ("any",)
    assert ldfa.propositions == presets.labeling_of("reacher-revisit").declared
    assert "reacher-revisit" in presets.state_conditioned_names()


# ------------------------------------------------------------- presets listing

def test_each_continuous_preset_has_its_line_and_its_envs() -> None:
    assert presets.continuous_names() == ("halfcheetah-dithering", "halfcheetah-overactuation",
                                          "reacher-revisit")
    for name in presets.continuous_names():
        preset = presets.continuous_preset(name)
        line = presets.describe(name)
        assert line == f"{preset.forbids} {preset.source}"
        assert line.startswith("Never") and "follow-up paper" in line
        assert all(env.split("-")[0] in ("HalfCheetah", "Reacher") for env in preset.envs)
        partition, _ = presets.build_continuous(name)
        assert set(partition.action_symbols) == set(preset.symbols)
    # the paper's action presets are still the paper's
    assert presets.names() == ("no-1d-dithering", "no-1d-overactuating", "no-2d-dithering",
                               "no-2d-overactuating")
    assert not set(presets.continuous_names()) & set(presets.applicable(["n", "p"]))


def test_an_unknown_preset_names_the_continuous_presets_too() -> None:
    with pytest.raises(AutomataError) as info:
        presets.check_applies("halfcheetah-jitter", "HalfCheetah-v5")
    message = str(info.value)
    assert "Unknown preset 'halfcheetah-jitter'" in message
    for name in presets.continuous_names():
        assert name in message


def test_a_continuous_preset_has_no_discrete_pattern() -> None:
    with pytest.raises(AutomataError, match="continuous-control preset over a partition"):
        presets.build("halfcheetah-dithering", ["n", "p"])
    with pytest.raises(AutomataError, match="is not a continuous-control preset"):
        presets.build_continuous("no-1d-dithering")


# ----------------------------------------------------------------------- errors

@pytest.mark.parametrize(("name", "kwargs", "match"), [
    ("halfcheetah-dithering", {"joint": 6}, r"invalid joint=6: expected a joint in \[0, 6\)"),
    ("halfcheetah-dithering", {"joint": -1}, r"invalid joint=-1: expected an int >= 0"),
    ("halfcheetah-dithering", {"joint": 1.0}, r"invalid joint=1.0: expected an int"),
    ("halfcheetah-dithering", {"window": 3}, r"no parameter 'window': expected its parameters "
                                             r"\['joint'\]"),
    ("halfcheetah-overactuation", {"threshold": 13}, r"at most 12 .* expected a threshold in "
                                                     r"\[1, 12\]"),
    ("halfcheetah-overactuation", {"window": 0}, r"invalid window=0: expected an int >= 1"),
    ("halfcheetah-overactuation", {"threshold": 0}, r"invalid threshold=0"),
    ("reacher-revisit", {"joint": 0}, r"no parameter 'joint': expected no parameters"),
])
def test_bad_parameters_are_refused(name, kwargs, match) -> None:
    with pytest.raises(AutomataError, match=match):
        presets.build_continuous(name, 6, **kwargs)


@pytest.mark.parametrize(("name", "env_id", "home"), [
    ("halfcheetah-dithering", "Hopper-v5", "HalfCheetah-v5"),
    ("halfcheetah-overactuation", "Reacher-v5", "HalfCheetah-v5"),
    ("reacher-revisit", "HalfCheetah-v5", "Reacher-v5"),
])
def test_a_continuous_preset_applies_to_its_own_envs_only(name, env_id, home) -> None:
    presets.check_applies(name, home)
    with pytest.raises(AutomataError, match=f"does not apply to {env_id!r}: use env={home!r}"):
        presets.check_applies(name, env_id)
    with pytest.raises(AutomataError, match=f"use --game {home} "):
        presets.check_applies(name, env_id, option="--game")
    with pytest.raises(AutomataError, match="reads the cell symbols"):
        presets.check_applies(name, home, ["l", "r"])
    with pytest.raises(AutomataError, match="takes no parameters"):
        presets.check_applies("no-1d-dithering", "ALE/Breakout-v5", joint=1)


def test_the_automata_core_loads_the_mujoco_presets_without_torch() -> None:
    code = (
        "import sys\n"
        "from torchrl_fl.automata import presets\n"
        "presets.build_continuous('halfcheetah-overactuation', 6, joint=1)\n"
        "presets.build_continuous('reacher-revisit', 2)\n"
        "print(sorted(m for m in ('torch', 'gymnasium', 'mujoco') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_partitions_pickle_and_compare() -> None:
    import pickle

    a, _ = presets.build_continuous("halfcheetah-overactuation", 6, joint=2)
    assert pickle.loads(pickle.dumps(a)) == a
    assert a != presets.build_continuous("halfcheetah-overactuation", 6, joint=3)[0]
    assert isinstance(a, ActionPartition) and a.num_cells == 9
    assert math.isinf(a.cell_low[0, 0]) and a.cell_high[-1, 0] == math.inf
