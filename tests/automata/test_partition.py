from __future__ import annotations

import pickle
import random

import numpy as np
import pytest

from torchrl_fl.automata import ActionAlphabet, ActionPartition, compile_regex
from torchrl_fl.automata.errors import AlphabetError


def _bin(x: float, thresholds) -> int:
    # The boundary rule read plainly: a value equal to a threshold is in the upper bin.
    index = 0
    for t in thresholds:
        if x >= t:
            index += 1
    return index


def _cell(point, thresholds: dict) -> int:
    # Row-major over the read dimensions in increasing order (Horner's scheme).
    cell = 0
    for d in sorted(thresholds):
        cell = cell * (len(thresholds[d]) + 1) + _bin(point[d], thresholds[d])
    return cell


def _random_grid(rng: random.Random, action_dim: int) -> dict:
    dims = rng.sample(range(action_dim), rng.randint(1, min(3, action_dim)))
    return {
        d: sorted(rng.sample([-0.75, -0.5, -0.25, 0.0, 0.3, 0.6], rng.randint(1, 3))) for d in dims
    }


@pytest.mark.parametrize("seed", range(20))
def test_cell_of_matches_the_boundary_rule_on_random_points(seed):
    rng = random.Random(seed)
    action_dim = rng.randint(1, 5)
    thresholds = _random_grid(rng, action_dim)
    num_cells = int(np.prod([len(t) + 1 for t in thresholds.values()]))
    p = ActionPartition.grid(thresholds, [f"c{i}" for i in range(num_cells)])
    points = []
    for _ in range(300):
        point = [rng.uniform(-1.0, 1.0) for _ in range(action_dim)]
        for d, ts in thresholds.items():  # hit thresholds exactly, and just below them
            roll = rng.random()
            if roll < 0.3:
                point[d] = rng.choice(ts)
            elif roll < 0.4:
                point[d] = float(np.nextafter(rng.choice(ts), -np.inf))
        points.append(point)
    got = p.cell_of(np.array(points))
    assert got.dtype == np.int64
    assert got.tolist() == [_cell(point, thresholds) for point in points]
    # float32 actions are read by their own value
    got32 = p.cell_of(np.array(points, dtype=np.float32))
    want32 = [_cell([float(v) for v in np.float32(point)], thresholds) for point in points]
    assert got32.tolist() == want32


def test_zero_is_in_the_positive_cell_of_the_sign_partition():
    p = ActionPartition.sign(1, negative="m", positive="p")
    assert p.cell_of(np.array([[5.0, 0.0], [5.0, -0.0], [0.0, -1e-300]])).tolist() == [1, 1, 0]
    assert p.action_symbols == ("m", "p")
    assert p.cell_low.tolist() == [[-np.inf], [0.0]]
    assert p.cell_high.tolist() == [[0.0], [np.inf]]


def test_grid_layout_is_row_major_over_increasing_dims():
    p = ActionPartition.grid({3: [0.0, 0.5], 1: [0.0]}, lambda b: f"s{b[0]}{b[1]}")
    assert p.dims == (1, 3)
    assert p.bin_counts == (2, 3)
    assert p.strides == (3, 1)
    assert p.action_symbols == ("s00", "s01", "s02", "s10", "s11", "s12")
    assert p.cell_bins.tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]
    assert p.cell_low[5].tolist() == [0.0, 0.5] and p.cell_high[5].tolist() == [np.inf, np.inf]
    assert p.cell_low[1].tolist() == [-np.inf, 0.0] and p.cell_high[1].tolist() == [0.0, 0.5]
    action = np.zeros((2, 4))
    action[0] = [9.0, -1.0, 9.0, 0.25]  # dim 1 negative, dim 3 in [0, 0.5)
    action[1] = [9.0, 0.0, 9.0, 0.5]
    assert p.cell_of(action).tolist() == [1, 5]
    assert p.num_cells == p.num_actions == 6


def test_symbols_by_mapping_by_sequence_and_shared():
    by_map = ActionPartition.grid({0: [0.0]}, {(0,): "n", (1,): "p"})
    by_int = ActionPartition.grid({0: [0.0]}, {0: "n", 1: "p"})
    by_seq = ActionPartition.grid({0: [0.0]}, ["n", "p"])
    assert by_map == by_int == by_seq
    shared = ActionPartition.bins(0, [-0.5, 0.5], ["big", "small", "big"])
    assert shared.symbols == ("big", "small")
    assert shared.actions_of("big") == (0, 2)
    dfa = compile_regex(".* big big", shared.symbols)
    assert dfa.accepts(
        [shared.symbol_of(int(c)) for c in shared.cell_of(np.array([[-1.0], [2.0]]))]
    )


def test_cell_rows_cover_each_point_once():
    # cell_low / cell_high describe exactly the cells cell_of returns.
    rng = np.random.default_rng(0)
    p = ActionPartition.grid({0: [-0.5, 0.0], 2: [0.25]}, [f"c{i}" for i in range(6)])
    points = rng.uniform(-1, 1, size=(500, 3))
    points[:100, 0] = rng.choice([-0.5, 0.0], size=100)
    cells = p.cell_of(points)
    read = points[:, list(p.dims)]
    inside = (p.cell_low[None] <= read[:, None]) & (read[:, None] < p.cell_high[None])
    inside = inside.all(-1)
    assert (inside.sum(-1) == 1).all()
    assert (inside.argmax(-1) == cells).all()


def test_from_boxes_round_trip():
    boxes = {
        "left": ([-1.0, -1.0], [0.0, 1.0]),
        "up": ([0.0, 0.0], [1.0, 1.0]),
        "down": ([0.0, -1.0], [1.0, 0.0]),
    }
    p = ActionPartition.from_boxes(boxes, [-1.0, -1.0], [1.0, 1.0])
    assert p.thresholds == {0: (0.0,), 1: (0.0,)}
    assert p.action_dim == 2
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, size=(400, 2))
    points[:50, 0] = 0.0
    points[50:100, 1] = 0.0
    points[100:110] = [1.0, 1.0]  # the space's upper corner belongs to its box

    def box_of(point):
        for name, (lo, hi) in boxes.items():
            # lower faces closed; upper faces open unless on the space's upper bound
            if all(lo[d] <= point[d] and (point[d] < hi[d] or hi[d] == 1.0) for d in range(2)):
                return name
        raise AssertionError(point)

    got = [p.symbol_of(int(c)) for c in p.cell_of(points)]
    assert got == [box_of(point) for point in points]


def test_from_boxes_drops_dimensions_without_inner_faces():
    p = ActionPartition.from_boxes(
        {"a": ([-1, -2, 0], [0.5, 2, 1]), "b": ([0.5, -2, 0], [1, 2, 1])}, [-1, -2, 0], [1, 2, 1]
    )
    assert p.dims == (0,) and p.thresholds == {0: (0.5,)} and p.action_symbols == ("a", "b")
    whole = ActionPartition.from_boxes({"all": ([-1], [1])}, [-1], [1])
    assert whole.dims == () and whole.num_cells == 1
    assert whole.cell_of(np.array([[0.3], [-1.0]])).tolist() == [0, 0]


def test_from_boxes_gap_and_overlap_are_named_with_a_point():
    with pytest.raises(AlphabetError, match=r"point \[0\.75, 0\.0\].*lies in no box"):
        ActionPartition.from_boxes({"a": ([-1, -1], [0.5, 1])}, [-1, -1], [1, 1])
    with pytest.raises(AlphabetError, match=r"'a' and 'b' overlap at the point \[0\.25"):
        ActionPartition.from_boxes(
            {"a": ([-1, -1], [0.5, 1]), "b": ([0, -1], [1, 1])}, [-1, -1], [1, 1]
        )
    with pytest.raises(AlphabetError, match="inside the action space"):
        ActionPartition.from_boxes({"a": ([-2], [1])}, [-1], [1])
    with pytest.raises(AlphabetError, match="low < high"):
        ActionPartition.from_boxes({"a": ([-1, 0], [1, 0])}, [-1, -1], [1, 1])
    with pytest.raises(AlphabetError, match="expected 2 floats each"):
        ActionPartition.from_boxes({"a": ([-1], [1])}, [-1, -1], [1, 1])
    with pytest.raises(AlphabetError, match="box name"):
        ActionPartition.from_boxes({"a b": ([-1], [1])}, [-1], [1])
    with pytest.raises(AlphabetError, match="finite"):
        ActionPartition.from_boxes({"a": ([-1], [1])}, [-np.inf], [1])


@pytest.mark.parametrize(
    ("thresholds", "match"),
    [
        ({0: [0.5, 0.0]}, r"strictly increasing values, got 0\.5 then 0\.0"),
        ({0: [0.0, 0.0]}, "strictly increasing"),
        ({0: [float("nan")]}, "Invalid threshold nan of dimension 0: expected a finite float"),
        ({0: [float("inf")]}, "Invalid threshold inf"),
        ({0: []}, "expected at least one threshold"),
        ({0: "0"}, "expected a sequence of finite floats"),
        ({0: ["a"]}, "Invalid threshold 'a'"),
        ({-1: [0.0]}, "Invalid dimension -1: expected a non-negative int"),
        ({True: [0.0]}, "Invalid dimension True"),
        ({0.5: [0.0]}, "Invalid dimension 0.5"),
    ],
)
def test_bad_thresholds(thresholds, match):
    with pytest.raises(AlphabetError, match=match):
        ActionPartition.grid(thresholds, ["a", "b", "c"][:2])


def test_bad_symbols_and_dims():
    with pytest.raises(AlphabetError, match=r"Got 3 cell symbols .* grid of 2 cells"):
        ActionPartition.grid({0: [0.0]}, ["a", "b", "c"])
    with pytest.raises(AlphabetError, match="expected a non-empty string of letters"):
        ActionPartition.grid({0: [0.0]}, ["a", "b c"])
    with pytest.raises(AlphabetError, match=r"symbol of cell \(1,\)"):
        ActionPartition.grid({0: [0.0]}, lambda b: "ok" if b == (0,) else "not ok")
    with pytest.raises(AlphabetError, match=r"No symbol for the cells \[\(1,\)\]"):
        ActionPartition.grid({0: [0.0]}, {(0,): "a"})
    with pytest.raises(AlphabetError, match=r"Invalid cell \(2,\) in the symbols mapping"):
        ActionPartition.grid({0: [0.0]}, {(0,): "a", (1,): "b", (2,): "c"})
    with pytest.raises(AlphabetError, match="expected a dimension below action_dim=2"):
        ActionPartition.sign(2, action_dim=2)
    with pytest.raises(AlphabetError, match="Invalid action_dim 0"):
        ActionPartition.sign(0, action_dim=0)
    with pytest.raises(AlphabetError, match="exactly one of thresholds"):
        ActionPartition(["a"])
    with pytest.raises(AlphabetError, match="Invalid function 3"):
        ActionPartition.from_function(3, ["a"])


def test_cell_of_errors():
    p = ActionPartition.sign(2)
    with pytest.raises(AlphabetError, match=r"Invalid action value nan at index \(1, 2\)"):
        p.cell_of(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.nan]]))
    with pytest.raises(AlphabetError, match="reads dimension 2: expected at least 3"):
        p.cell_of(np.zeros((4, 2)))
    declared = ActionPartition.sign(0, action_dim=6)
    with pytest.raises(AlphabetError, match="expected action_dim=6"):
        declared.cell_of(np.zeros((4, 2)))
    # infinite values are points of the line: they fall in the end bins
    assert p.cell_of(np.array([[0, 0, -np.inf], [0, 0, np.inf]])).tolist() == [0, 1]


def test_check_space():
    p = ActionPartition.bins(1, [-0.5, 0.5], ["a", "b", "c"])
    p.check_space([-1.0, -1.0], [1.0, 1.0])
    p.check_space(np.full((4, 3), -np.inf), np.full((4, 3), np.inf))  # batched, unbounded
    with pytest.raises(
        AlphabetError, match=r"my env: threshold 0\.5 of dimension 1 is not strictly"
    ):
        p.check_space([-1.0, -1.0], [1.0, 0.5], "my env")
    with pytest.raises(AlphabetError, match=r"threshold -0\.5 .*\(-0\.5, 1\)"):
        p.check_space([[-1.0, -1.0], [-1.0, -0.5]], [[1.0, 1.0], [1.0, 1.0]])
    with pytest.raises(AlphabetError, match="reads dimension 1: expected at least 2"):
        p.check_space([-1.0], [1.0])
    with pytest.raises(AlphabetError, match="expected action_dim=3"):
        ActionPartition.sign(0, action_dim=3).check_space([-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(AlphabetError, match="same shape"):
        p.check_space([-1.0, -1.0], [1.0, 1.0, 1.0])


def _ring(action):
    return (action.square().sum(-1) >= 1.0).long()


def _bad_cells(action):
    return action[..., 0].long() + 5


def test_from_function():
    p = ActionPartition.from_function(_ring, ["in", "out"], action_dim=2)
    assert not p.has_geometry and p.dims == () and p.thresholds == {}
    assert p.cell_of(np.array([[0.1, 0.2], [1.0, 0.0], [0.0, -2.0]])).tolist() == [0, 1, 1]
    assert pickle.loads(pickle.dumps(p)) == p
    bad = ActionPartition.from_function(_bad_cells, ["a", "b"])
    with pytest.raises(AlphabetError, match=r"returned cell 5: expected cell indices in \[0, 2\)"):
        bad.cell_of(np.zeros((3, 1)))


def test_equality_hash_pickle():
    a = ActionPartition.grid({0: [0.0], 1: [-0.5, 0.5]}, [f"c{i}" for i in range(6)])
    b = ActionPartition.grid({1: [-0.5, 0.5], 0: [0.0]}, [f"c{i}" for i in range(6)])
    assert a == b and hash(a) == hash(b)
    assert a != ActionPartition.grid({0: [0.0], 1: [-0.5, 0.4]}, [f"c{i}" for i in range(6)])
    assert a != ActionPartition.grid(
        {0: [0.0], 1: [-0.5, 0.5]}, [f"c{i}" for i in range(6)], action_dim=2
    )
    plain = ActionAlphabet([f"c{i}" for i in range(6)])
    assert a != plain and plain != a
    back = pickle.loads(pickle.dumps(a))
    assert back == a and back.action_names == a.action_names
    assert back.cell_low.tolist() == a.cell_low.tolist()
    assert isinstance(a, ActionAlphabet)
    with pytest.raises(ValueError):
        a.cell_low[0, 0] = 1.0
