"""The shipped labelers against plain-Python references written from their documented meaning.

Random frames (sparse and dense, empty, several paddles or cannons, balls in
every row), every dtype a labeler accepts, batch shapes ``[]``, ``[N]`` and
``[A, B]``, and inputs that are not contiguous or not word-aligned views: each
label must equal the reference computed frame by frame in plain Python.
"""

from __future__ import annotations

import random

import pytest
import torch

from torchrl_fl.games.labelers import (
    MINATAR_CHANNELS,
    WIDE_BATCH,
    AtariBreakoutRAMLabels,
    MinAtarLabels,
)

GAMES = list(MINATAR_CHANNELS)


def _first(cells: list[bool]) -> int:
    """The index of the first True, -1 if none."""
    return next((i for i, c in enumerate(cells) if c), -1)


def reference(game: str, frame: list) -> list[bool]:
    """The labels of one frame ``[10][10][C]`` (row, column, channel; nested lists of bools)."""
    ch = MINATAR_CHANNELS[game]

    def cell(r, c, name):
        return bool(frame[r][c][ch[name]])

    if game == "breakout":
        paddle = _first([cell(9, c, "paddle") for c in range(10)])
        ball_col = _first([any(cell(r, c, "ball") for r in range(10)) for c in range(10)])
        ball_row = _first([any(cell(r, c, "ball") for c in range(10)) for r in range(10)])
        seen = ball_col >= 0
        return [seen and ball_col < paddle, seen and ball_col > paddle, ball_row >= 6]
    if game == "space_invaders":
        cannon = _first([cell(9, c, "cannon") for c in range(10)])
        alien = cannon >= 0 and any(cell(r, cannon, "alien") for r in range(10))
        # "within one column of the cannon": columns cannon-1 .. cannon+1 that exist; without
        # a cannon (column -1) that is column 0 alone, as the labeler has always read it
        near = any(cell(r, c, "enemy_bullet") for r in (6, 7, 8)
                   for c in range(max(cannon - 1, 0), min(cannon + 2, 10)))
        above = cannon >= 0 and any(cell(r, cannon, "enemy_bullet") for r in (6, 7, 8))
        return [alien, near, above]
    sub_row = _first([any(cell(r, c, "sub_front") for c in range(10)) for r in range(10)])
    divers = sum(cell(9, c, "diver_guage") for c in range(10))
    oxygen = sum(cell(9, c, "oxygen_guage") for c in range(10))
    return [sub_row == 1, divers == 0, divers >= 6, oxygen <= 2]


def random_frames(rng: random.Random, game: str, n: int) -> torch.Tensor:
    """``bool [n, 10, 10, C]``: per frame a random density, some frames empty or full rows."""
    channels = len(MINATAR_CHANNELS[game])
    frames = torch.zeros(n, 10, 10, channels, dtype=torch.bool)
    gen = torch.Generator().manual_seed(rng.randrange(2**31))
    for i in range(n):
        kind = rng.random()
        if kind < 0.1:
            continue  # empty frame
        density = rng.choice([0.01, 0.03, 0.1, 0.3, 0.7])
        frames[i] = torch.rand(10, 10, channels, generator=gen) < density
        if kind < 0.5:  # one object per channel somewhere, as a game would draw it
            frames[i] = False
            for c in range(channels):
                if rng.random() < 0.8:
                    frames[i, rng.randrange(10), rng.randrange(10), c] = True
            if rng.random() < 0.7:
                frames[i, 9, rng.randrange(10), 0] = True  # paddle, cannon or sub on row 9
    return frames


def check(labeler, game, frames: torch.Tensor, expected: torch.Tensor) -> None:
    """The labels of ``frames`` equal ``expected``; MinAtar's by both of its readings."""
    readings = [labeler]
    if isinstance(labeler, MinAtarLabels):
        readings.append(labeler._wide)  # what a batch of WIDE_BATCH frames or more goes through
    for read in readings:
        got = read(frames)
        assert got.dtype == torch.bool and got.shape == expected.shape
        if not torch.equal(got, expected):
            bad = (got != expected).any(-1).nonzero()[0].tolist()
            raise AssertionError(f"{game} {read} {bad}: got {got[tuple(bad)].tolist()}, "
                                 f"expected {expected[tuple(bad)].tolist()}")


@pytest.mark.parametrize("game", GAMES)
def test_minatar_labels_equal_reference(game):
    rng = random.Random(f"labels-{game}")
    labeler = MinAtarLabels(game)
    for i in range(6):
        n = WIDE_BATCH + 3 if i == 0 else rng.choice([1, 7, 64, 300])
        frames = random_frames(rng, game, n)
        expected = torch.tensor([reference(game, f.tolist()) for f in frames])
        check(labeler, game, frames, expected)
        for dtype in (torch.uint8, torch.float32, torch.float64):  # 0/1 casts of the frame
            check(labeler, game, frames.to(dtype), expected)
        check(labeler, game, frames[0], expected[0])  # unbatched
        if n > 1:  # two batch dims
            m = n - n % 2
            check(labeler, game, frames[:m].view(2, m // 2, *frames.shape[1:]),
                  expected[:m].view(2, m // 2, expected.shape[-1]))
        # a view that is not word-aligned (offset by one frame of odd size) and a strided one
        wide = torch.zeros(n, 10, 10, frames.shape[-1] + 1, dtype=torch.bool)
        wide[..., 1:] = frames
        check(labeler, game, wide[..., 1:], expected)
        if n > 1:
            check(labeler, game, frames[1:], expected[1:])
            check(labeler, game, frames[::2], expected[::2])


def ram_reference(ram: list[int]) -> list[bool]:
    """Breakout's labels of one RAM (list of 128 ints), from the documented offsets."""
    paddle_left = ram[72] - 47
    centre = ram[99] - 49 + 1
    top = ram[101] + 9
    return [centre < paddle_left, centre > paddle_left + 16, top >= 150]


@pytest.mark.parametrize("dtype", [torch.uint8, torch.int16, torch.int32, torch.int64])
def test_breakout_ram_labels_equal_reference(dtype):
    gen = torch.Generator().manual_seed(7)
    ram = torch.randint(0, 256, (500, 128), generator=gen, dtype=torch.uint8)
    # the values where the comparisons flip, at the three addresses read
    ram[:100, 72] = torch.arange(100) + 60
    ram[100:200, 99] = torch.arange(100) + 60
    ram[200:300, 101] = torch.arange(100) + 90
    expected = torch.tensor([ram_reference(r) for r in ram.tolist()])
    labeler = AtariBreakoutRAMLabels()
    check(labeler, "ram", ram.to(dtype), expected)
    check(labeler, "ram", ram.to(dtype).view(5, 100, 128), expected.view(5, 100, 3))
    check(labeler, "ram", ram[3].to(dtype), expected[3])
