"""The labeling functions of the paper's games: MinAtar's observation channels, ALE Breakout's RAM.

:class:`MinAtarLabels` reads the propositions of a MinAtar game from its
documented observation channels, and :class:`AtariBreakoutRAMLabels` those of
ALE Breakout from its RAM. Each is an ``nn.Module`` for a
:class:`~torchrl_fl.transforms.Labeler`; each checks what it reads (dtype,
shape, channels) when the :class:`~torchrl_fl.transforms.Labeler` meets its
env's observation spec and at every call (shapes only: no host
synchronization), and refuses another game's observation with a
:class:`~torchrl_fl.ConstraintError`. :data:`LABELERS` maps the names a
:class:`~torchrl_fl.games.labelings.Labeling` gives to these classes. Neither
reads an emulator: they work on tensors, so they import none.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from torchrl_fl.automata.propositions import Propositions
from torchrl_fl.constraint import ConstraintError
from torchrl_fl.games.labelings import minatar_propositions
from torchrl_fl.games.mujoco import ReacherQuadrantLabels

__all__ = ["LABELERS", "MINATAR_CHANNELS", "AtariBreakoutRAMLabels", "MinAtarLabels",
           "minatar_game"]

#: MinAtar's observation channels (``bool [10, 10, C]``, row 0 at the top),
#: as the games' ``channels`` dicts name them.
MINATAR_CHANNELS: dict[str, dict[str, int]] = {
    "breakout": {"paddle": 0, "ball": 1, "trail": 2, "brick": 3},
    "space_invaders": {
        "cannon": 0, "alien": 1, "alien_left": 2, "alien_right": 3,
        "friendly_bullet": 4, "enemy_bullet": 5,
    },
    "seaquest": {
        "sub_front": 0, "sub_back": 1, "friendly_bullet": 2, "trail": 3,
        "enemy_bullet": 4, "enemy_fish": 5, "enemy_sub": 6, "oxygen_guage": 7,
        "diver_guage": 8, "diver": 9,
    },
}


#: The dtypes a MinAtar frame may have: MinAtar's own bool, or a cast of it (0/1 values).
_MINATAR_DTYPES = (torch.bool, torch.uint8, torch.float16, torch.bfloat16, torch.float32,
                   torch.float64)
#: The dtypes of an ALE RAM: the ALE's own uint8, or a cast to a wider integer.
_RAM_DTYPES = (torch.uint8, torch.int16, torch.int32, torch.int64)
_MINATAR_TITLES = {"breakout": "Breakout", "space_invaders": "Space Invaders",
                   "seaquest": "Seaquest"}


def _observation_text(shape: Sequence[int], dtype: torch.dtype) -> str:
    text = f"a {str(dtype).removeprefix('torch.')} observation of shape {tuple(shape)}"
    if len(shape) >= 3 and tuple(shape[-3:-1]) == (10, 10) and dtype in _MINATAR_DTYPES:
        games = [g for g, ch in MINATAR_CHANNELS.items() if len(ch) == shape[-1]]
        if games:
            text += f" (a MinAtar {_MINATAR_TITLES[games[0]]} frame)"
    elif len(shape) >= 1 and shape[-1] == 128 and dtype in _RAM_DTYPES:
        text += " (an ALE RAM)"
    return text


def _frame_bytes(obs: torch.Tensor) -> torch.Tensor:
    """The frames ``[*B, 10, 10, C]`` as bytes ``uint8 [N, 100 * C]`` (0/1), word-aligned.

    A bool frame is viewed as it is (copied only when it is not contiguous or not
    8-byte aligned); another dtype is compared with 0 first.
    """
    flags = obs if obs.dtype == torch.bool else obs != 0
    if not flags.is_contiguous() or flags.storage_offset() % 8:
        flags = flags.clone(memory_format=torch.contiguous_format)
    return flags.view(torch.uint8).reshape(-1, flags.shape[-3:].numel())


def _lane_sums(data: torch.Tensor, rows: int, width: int) -> torch.Tensor:
    """Per byte lane, the sum over ``rows`` consecutive rows of ``width`` bytes.

    ``data`` is ``uint8 [N, rows * width]`` of 0/1 bytes (a stride of a
    multiple of 8 bytes between its first dims); the result is ``uint8 [N,
    width]``, byte ``j`` the number of rows whose byte ``j`` is 1. The rows are
    summed as machine words, several bytes at once: every lane's sum is at
    most ``rows`` < 256, so no lane carries into the next.
    """
    n = data.shape[0]
    for pair in (1, 2):  # sum rows two at a time where one row is no whole number of words
        if rows % pair == 0 and (pair * width) % 8 == 0:
            words = _sum_rows(data.view(torch.int64).view(n, rows // pair, pair * width // 8))
            lanes = words.view(torch.uint8).view(n, pair, width)
            return lanes[:, 0] if pair == 1 else lanes[:, 0] + lanes[:, 1]
    for size, dtype in ((4, torch.int32), (2, torch.int16)):
        if width % size == 0:
            return _sum_rows(data.view(dtype).view(n, rows, width // size)).view(torch.uint8)
    return _sum_rows(data.view(n, rows, width))


def _sum_rows(words: torch.Tensor) -> torch.Tensor:
    """``words.sum(1)`` in ``words``' dtype; a few rows by additions, faster than a reduction."""
    if words.shape[1] > 4:
        return words.sum(1, dtype=words.dtype)
    total = words[:, 0].clone()
    for i in range(1, words.shape[1]):
        total += words[:, i]
    return total


def _column(plane: torch.Tensor) -> torch.Tensor:
    """The column ``[*B]`` of the first True cell of a ``[*B, 10, 10]`` plane (-1 if none)."""
    cols = plane.any(-2)  # [*B, 10]
    index = cols.to(torch.uint8).argmax(-1)
    return torch.where(cols.any(-1), index, -1)


def _row(plane: torch.Tensor) -> torch.Tensor:
    """The row ``[*B]`` of the first True cell (-1 if none)."""
    rows = plane.any(-1)
    index = rows.to(torch.uint8).argmax(-1)
    return torch.where(rows.any(-1), index, -1)


#: From this many frames on, :class:`MinAtarLabels` reads a batch by word sums
#: (:func:`_lane_sums`), which touch each byte once; below it, the few direct
#: reductions of each channel cost less than the word sums' extra operations.
WIDE_BATCH = 1024

#: ``10 - j`` for column ``j``: the largest weight among a row's True cells marks the first.
_FIRST_WEIGHTS = torch.arange(10, 0, -1, dtype=torch.uint8)
#: The first column from that largest weight ``w``: ``10 - w``, and -1 for ``w = 0`` (none).
_FIRST_COLUMN = torch.tensor([-1, *range(9, -1, -1)])


def _first(flags: torch.Tensor) -> torch.Tensor:
    """The index ``[N]`` of the first nonzero of ``flags`` (0/1 uint8 ``[N, 10]``), -1 if none.

    From the largest of ``flags * (10 - j)``: one product, one max and one
    lookup, which, unlike ``argmax``, are fast on a strided view (a channel of a
    frame's row).
    """
    device = flags.device
    weights, columns = _FIRST_WEIGHTS, _FIRST_COLUMN
    if device.type != "cpu":
        weights, columns = weights.to(device), columns.to(device)
    top = (flags.view(torch.uint8) * weights).amax(-1)
    return columns.index_select(0, top.view(-1).long()).view(top.shape)


class MinAtarLabels(torch.nn.Module):
    """Propositions of a MinAtar game, read from its observation channels.

    Observations are ``bool [*B, 10, 10, C]`` (row, column, channel; row 0 at
    the top, the player's row 9 at the bottom). The propositions, per game:

    - Breakout: ``ball-left`` / ``ball-right`` (the ball's column is left /
      right of the paddle's), ``ball-low`` (the ball is in rows 6-9, close to
      the paddle).
    - Space Invaders: ``alien-above`` (an alien in the cannon's column),
      ``bullet-near`` (an enemy bullet within one column of the cannon in
      rows 6-8), ``bullet-above`` (an enemy bullet in the cannon's column in
      rows 6-8).
    - Seaquest: ``near-surface`` (the sub in row 1, one move below the
      surface), ``no-divers`` (the diver gauge is empty), ``six-divers`` (it
      is full), ``oxygen-low`` (at most 2 of the 10 cells of the oxygen gauge).

    Args:
        game: ``"breakout"``, ``"space_invaders"`` or ``"seaquest"`` (or a
            MinAtar env id such as ``"MinAtar/Breakout-v1"``).

    Raises:
        ConstraintError: If ``game`` is not one of the three (an ALE id such as
            ``"ALE/Breakout-v5"`` included: its frames are pixels, see
            :class:`AtariBreakoutRAMLabels`); when called (or checked by a
            :class:`Labeler` against its env's spec), if the observation is not
            this game's frame ``[*B, 10, 10, C]`` (the message names the game and
            the shape found).

    Example:
        >>> obs = torch.zeros(1, 10, 10, 6, dtype=torch.bool)
        >>> obs[0, 9, 4, 0] = obs[0, 2, 4, 1] = True      # cannon at 4, alien above
        >>> MinAtarLabels("space_invaders")(obs).tolist()
        [[True, False, False]]
    """

    def __init__(self, game: str) -> None:
        super().__init__()
        self.game = minatar_game(game)

    @classmethod
    def propositions(cls, game: str) -> Propositions:
        """The game's declared propositions.

        Example:
            >>> MinAtarLabels.propositions("breakout")
            Propositions(['ball-left', 'ball-right', 'ball-low'], exclusive=[['ball-left', \
'ball-right']])
        """
        return minatar_propositions(minatar_game(game))

    def check_input(self, observation: tuple[Sequence[int], torch.dtype]) -> None:
        """Refuse an observation ``(shape, dtype)`` that is not this game's MinAtar frame.

        Raises:
            ConstraintError: Naming the game, the frame expected and the observation found.

        Example:
            >>> MinAtarLabels("seaquest").check_input(((10, 10, 4), torch.bool))
            Traceback (most recent call last):
            ...
            torchrl_fl.constraint.ConstraintError: MinAtarLabels('seaquest') reads MinAtar \
Seaquest frames, bool [*B, 10, 10, 10]; got a bool observation of shape (10, 10, 4) (a MinAtar \
Breakout frame). Label an env with the labeler of its own game (presets.LABELINGS pairs each \
state-conditioned preset with its labeler and envs).
        """
        shape, dtype = observation
        channels = len(MINATAR_CHANNELS[self.game])
        if len(shape) < 3 or tuple(shape[-3:]) != (10, 10, channels) or dtype not in (
                _MINATAR_DTYPES):
            raise ConstraintError(
                f"MinAtarLabels({self.game!r}) reads MinAtar {_MINATAR_TITLES[self.game]} "
                f"frames, bool [*B, 10, 10, {channels}]; got {_observation_text(shape, dtype)}. "
                "Label an env with the labeler of its own game (presets.LABELINGS pairs each "
                "state-conditioned preset with its labeler and envs)."
            )

    def forward(self, observation: torch.Tensor) -> torch.Tensor:  # noqa: D102
        self.check_input((observation.shape, observation.dtype))
        if observation.shape[:-3].numel() >= WIDE_BATCH:
            return self._wide(observation)
        obs = observation if observation.dtype == torch.bool else observation != 0
        ch = MINATAR_CHANNELS[self.game]
        if self.game == "breakout":
            paddle = _column(obs[..., 9:10, :, ch["paddle"]])
            ball = obs[..., ch["ball"]]
            ball_col, ball_row = _column(ball), _row(ball)
            seen = ball_col >= 0
            out = [seen & (ball_col < paddle), seen & (ball_col > paddle), ball_row >= 6]
        elif self.game == "space_invaders":
            cannon = _column(obs[..., 9:10, :, ch["cannon"]])  # [*B]
            cols = torch.arange(10, device=obs.device)
            here = cols == cannon.unsqueeze(-1)  # [*B, 10]
            near = (cols - cannon.unsqueeze(-1)).abs() <= 1
            aliens = obs[..., ch["alien"]].any(-2)  # [*B, 10] columns with an alien
            bullets = obs[..., 6:9, :, ch["enemy_bullet"]].any(-2)
            out = [(aliens & here).any(-1), (bullets & near).any(-1), (bullets & here).any(-1)]
        else:
            sub_row = _row(obs[..., ch["sub_front"]])
            divers = obs[..., 9, :, ch["diver_guage"]].sum(-1)
            oxygen = obs[..., 9, :, ch["oxygen_guage"]].sum(-1)
            out = [sub_row == 1, divers == 0, divers >= 6, oxygen <= 2]
        return torch.stack(out, -1)

    def _wide(self, observation: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` for a wide batch: the frames read by word sums, the same labels."""
        batch = observation.shape[:-3]
        frames = _frame_bytes(observation)  # [N, 100 * C]: row, column, channel
        n, channels = frames.shape[0], observation.shape[-1]
        row = 10 * channels  # bytes per row
        ch = MINATAR_CHANNELS[self.game]
        if self.game == "breakout":
            paddle = _first(frames[:, 9 * row :].view(n, 10, channels)[..., ch["paddle"]])
            high = _lane_sums(frames[:, : 6 * row], 6, row).view(n, 10, channels)
            low = _lane_sums(frames[:, 6 * row :], 4, row).view(n, 10, channels)
            ball_high, ball_low = high[..., ch["ball"]] != 0, low[..., ch["ball"]] != 0
            ball_col = _first(ball_high | ball_low)  # the first column holding the ball
            seen = ball_col >= 0
            # the ball's first row is in rows 6-9: none in rows 0-5, one in rows 6-9
            low_row = ball_low.any(-1) & ~ball_high.any(-1)
            out = [seen & (ball_col < paddle), seen & (ball_col > paddle), low_row]
        elif self.game == "space_invaders":
            cannon = _first(frames[:, 9 * row :].view(n, 10, channels)[..., ch["cannon"]])
            aliens = _lane_sums(frames, 10, row).view(n, 10, channels)[..., ch["alien"]] != 0
            bullets = _lane_sums(frames[:, 6 * row : 9 * row], 3, row).view(
                -1, 10, channels)[..., ch["enemy_bullet"]] != 0
            # per column -1..9 (-1: no cannon; no column there, its right neighbour is 0)
            padded = torch.nn.functional.pad(bullets, (2, 1))  # columns -2..10
            near = padded[:, :-2] | padded[:, 1:-1] | padded[:, 2:]  # within one column of -1..9
            table = torch.stack([torch.nn.functional.pad(aliens, (1, 0)), near,
                                 padded[:, 1:-1]], 1)  # [N, 3, 11]: columns -1..9
            index = (cannon + 1).view(n, 1, 1).expand(n, 3, 1)
            return table.gather(-1, index).view(*batch, 3)
        else:
            sub = frames[:, : 2 * row].view(n, 2, 10, channels)[..., ch["sub_front"]].any(
                -1).view(torch.bool)
            gauges = frames[:, 9 * row :].view(n, 10, channels)
            divers = gauges[..., ch["diver_guage"]].sum(-1, dtype=torch.int32)
            oxygen = gauges[..., ch["oxygen_guage"]].sum(-1, dtype=torch.int32)
            # the sub's first row is row 1: none in row 0, one in row 1
            out = [sub[:, 1] & ~sub[:, 0], divers == 0, divers >= 6, oxygen <= 2]
        return torch.stack(out, -1).view(*batch, len(out))

    def extra_repr(self) -> str:  # noqa: D102
        return f"game={self.game!r}"


class AtariBreakoutRAMLabels(torch.nn.Module):
    """Breakout's propositions (``ball-left``, ``ball-right``, ``ball-low``) from ALE's RAM.

    Reads ``uint8 [*B, 128]`` RAM observations (``GymEnv("ALE/Breakout-v5",
    obs_type="ram")``) at the addresses of the AtariARI annotations (paddle x
    at 72, ball x at 99, ball y at 101). The screen offsets were measured
    against rendered frames: the paddle's left pixel column is ``ram[72] - 47``
    (16 pixels wide), the ball's is ``ram[99] - 49`` (2 wide) and its top row
    ``ram[101] + 9``; the paddle's top row is 189. ``ball-left``: the ball's
    centre is left of the paddle; ``ball-right``: right of it; ``ball-low``:
    the ball's top is at row 150 or below (within about 40 pixels of the
    paddle). Beside pixel observations, give it the RAM read after each
    (frame-skipped) step, as a ``"ram"`` entry, so the labels are those of the
    state the frame shows (the paper application's ALE stack does).

    Raises:
        ConstraintError: When called (or checked by a :class:`Labeler` against
            its env's spec), if the input is not an integer ``[*B, 128]`` RAM.
            Another ALE game's RAM has the same shape and cannot be told apart:
            pair the labeler with ALE Breakout (``presets.LABELINGS``).

    Example:
        >>> ram = torch.zeros(1, 128, dtype=torch.uint8)
        >>> ram[0, 72], ram[0, 99], ram[0, 101] = 120, 90, 160
        >>> AtariBreakoutRAMLabels()(ram).tolist()
        [[True, False, True]]
    """

    PADDLE_X, BALL_X, BALL_Y = 72, 99, 101

    def check_input(self, ram: tuple[Sequence[int], torch.dtype]) -> None:
        """Refuse an input ``(shape, dtype)`` that is not an ALE RAM ``uint8 [*B, 128]``.

        Raises:
            ConstraintError: Naming the RAM expected and the observation found.

        Example:
            >>> AtariBreakoutRAMLabels().check_input(((10, 10, 4), torch.bool))
            Traceback (most recent call last):
            ...
            torchrl_fl.constraint.ConstraintError: AtariBreakoutRAMLabels reads the RAM of ALE \
Breakout, uint8 [*B, 128]; got a bool observation of shape (10, 10, 4) (a MinAtar Breakout \
frame). Give it the RAM (make_env's 'ram' entry on 'ALE/Breakout-v5', or GymEnv(..., \
obs_type='ram')).
        """
        shape, dtype = ram
        if len(shape) < 1 or shape[-1] != 128 or dtype not in _RAM_DTYPES:
            raise ConstraintError(
                f"AtariBreakoutRAMLabels reads the RAM of ALE Breakout, uint8 [*B, 128]; got "
                f"{_observation_text(shape, dtype)}. Give it the RAM (make_env's 'ram' entry on "
                "'ALE/Breakout-v5', or GymEnv(..., obs_type='ram'))."
            )

    def __init__(self) -> None:
        super().__init__()
        self._addresses = torch.tensor([self.PADDLE_X, self.BALL_X, self.BALL_Y])

    def forward(self, ram: torch.Tensor) -> torch.Tensor:  # noqa: D102
        self.check_input((ram.shape, ram.dtype))
        addresses = self._addresses
        if addresses.device != ram.device:
            addresses = self._addresses = addresses.to(ram.device)
        # only the three bytes read, widened: [*B, 3] (paddle x, ball x, ball y)
        read = ram.index_select(-1, addresses).long()
        paddle, ball_x, ball_y = read.unbind(-1)
        paddle = paddle - 47
        # In pixel edges: the paddle spans [paddle, paddle + 16), the ball [x, x + 2), centre x + 1.
        centre = ball_x - 49 + 1
        top = ball_y + 9
        return torch.stack([centre < paddle, centre > paddle + 16, top >= 150], -1)


_MINATAR_IDS = {"breakout": "breakout", "spaceinvaders": "space_invaders",
                "space_invaders": "space_invaders", "seaquest": "seaquest"}


def minatar_game(game: str) -> str:
    """The MinAtar game of a name or env id (``"MinAtar/Breakout-v1"`` -> ``"breakout"``).

    Raises:
        ConstraintError: If it is not Breakout, Space Invaders or Seaquest.

    Example:
        >>> minatar_game("MinAtar/SpaceInvaders-v1")
        'space_invaders'
    """
    if isinstance(game, str):
        namespace, _, name = game.rpartition("/")
        key = name.split("-")[0].lower()
        if key in _MINATAR_IDS and namespace in ("", "MinAtar"):
            return _MINATAR_IDS[key]
    hint = (" An ALE game's frames are pixels: label ALE Breakout with "
            "AtariBreakoutRAMLabels() on its RAM." if isinstance(game, str)
            and "/" in game and not game.startswith("MinAtar/") else "")
    raise ConstraintError(
        f"Invalid MinAtar game {game!r}: expected one of 'breakout', 'space_invaders', "
        f"'seaquest' or their ids ('MinAtar/Breakout-v1', ...).{hint}"
    )


#: The labeling functions by the name a :class:`~torchrl_fl.games.labelings.Labeling` gives.
LABELERS: dict[str, type] = {
    "MinAtarLabels": MinAtarLabels,
    "AtariBreakoutRAMLabels": AtariBreakoutRAMLabels,
    "ReacherQuadrantLabels": ReacherQuadrantLabels,
}
