"""Labels of the state: a TorchRL transform that writes propositions next to the observation.

A state-conditioned constraint reads, at each step, the labels of the
observation the action was chosen in (see the Semantics page of the docs).
:class:`Labeler` computes them with a labeling function, batched, and writes
each proposition as a bool entry ``(labels_key, name)`` of shape ``[*B, 1]``
in the reset output and in ``next``, declared in the observation spec and in
the state spec (so that a batched env hands the labels of the current
observation to its workers, where a monitor reads them with the action).

:class:`MinAtarLabels` is a labeling function for the MinAtar games, read
from their documented observation channels, and :class:`AtariBreakoutRAMLabels`
one for ALE Breakout, read from its RAM. Each checks what it reads (dtype,
shape, channels) when the :class:`Labeler` meets its env's observation spec
and at every call (shapes only: no host synchronization), and refuses
another game's observation with a :class:`~torchrl_fl.ConstraintError`.
:func:`make_labeler` builds the labeler a state-conditioned preset names (its
:class:`~torchrl_fl.automata.presets.Labeling`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from torchrl_fl.automata import presets
from torchrl_fl.automata.presets import minatar_propositions
from torchrl_fl.automata.propositions import Propositions
from torchrl_fl.constraint import ConstraintError

__all__ = [
    "AtariBreakoutRAMLabels",
    "IMPOSSIBLE_LABELS",
    "MINATAR_CHANNELS",
    "Labeler",
    "MinAtarLabels",
    "label_keys",
    "make_labeler",
    "minterm_table",
    "read_minterm",
]

#: The minterm index :func:`minterm_table` gives labels that the declarations
#: rule out: any table row computed from it is negative, so a gather refuses it.
IMPOSSIBLE_LABELS = -(2**40)


def label_keys(names: Sequence[str], labels_key: NestedKey = "labels") -> list[tuple[str, ...]]:
    """The TensorDict keys of the labels ``names``: ``(labels_key, name)``.

    Example:
        >>> label_keys(["alien-above"])
        [('labels', 'alien-above')]
    """
    prefix = (labels_key,) if isinstance(labels_key, str) else tuple(labels_key)
    return [(*prefix, name) for name in names]


def minterm_table(minterms: Sequence[Sequence[bool]]) -> torch.Tensor:
    """int64 ``[2**k]``: the index in ``minterms`` of each code of ``k`` labels.

    The code of labels ``(b_1, ..., b_k)`` is ``b_1 * 2**(k-1) + ... + b_k``;
    codes of no minterm map to :data:`IMPOSSIBLE_LABELS`.

    Example:
        >>> minterm_table([(False, True), (True, False)]).tolist()[1:3]
        [0, 1]
    """
    k = len(minterms[0]) if minterms else 0
    table = torch.full((2**k,), IMPOSSIBLE_LABELS, dtype=torch.int64)
    for i, minterm in enumerate(minterms):
        table[sum(int(v) << (k - 1 - j) for j, v in enumerate(minterm))] = i
    return table


def read_minterm(
    tensordict: TensorDictBase,
    keys: Sequence[tuple[str, ...]],
    table: torch.Tensor | None,
    shape: torch.Size,
    who: str,
    where: str,
) -> torch.Tensor:
    """The minterm index ``shape`` of the labels at ``keys`` (see :func:`minterm_table`).

    With ``table=None`` the code itself is returned: the index when every
    assignment is a minterm (no declarations rule one out).

    Raises:
        ConstraintError: If a label is missing, or is not a bool tensor with
            one value per row of ``shape`` (the message names the key, what was
            got and what was expected).
    """
    code = None
    for key in keys:
        value = tensordict.get(key, None)
        if value is None:
            raise ConstraintError(
                f"{who}: the label {key!r} is missing from the {where}; expected the labels "
                f"{list(keys)} of the state (bool [*B, 1]), written by a Labeler placed "
                "before the monitor (and carried to the root by step_mdp)."
            )
        if value.dtype != torch.bool or value.numel() != math.prod(shape):
            raise ConstraintError(
                f"{who}: the label {key!r} in the {where} is a {value.dtype} tensor of shape "
                f"{tuple(value.shape)}; expected torch.bool [*B, 1] with batch {tuple(shape)}."
            )
        bit = value.reshape(shape).long()
        code = bit if code is None else code * 2 + bit
    if table is None:
        return code
    return table.index_select(0, code.reshape(-1)).view(shape)


class Labeler(Transform):
    """Write the truth value of each proposition, computed from the observation.

    Args:
        propositions: The declared propositions (a
            :class:`~torchrl_fl.automata.Propositions`, or a sequence of names).
        fn: The labeling function: called with the entries at ``in_keys``
            (batched, ``[*B, ...]``), it returns a bool tensor ``[*B, k]``, one
            column per proposition in declaration order. An ``nn.Module`` is
            registered as a submodule, so it moves with the transform; use a
            module or a module-level function for envs that pickle transforms
            (``ParallelEnv``). If it has a ``check_input(*inputs)`` method, that is
            called with a ``(shape, dtype)`` pair per input (the shape without the
            env's batch dims) when the observation spec is built, so that a
            labeler meeting another game's observations fails there.
        in_keys: The entries ``fn`` reads; defaults to ``["observation"]``.
        labels_key: The prefix of the label entries.
        check: Check that each labelling is possible under the declarations
            (one reduction per call; a host synchronization on accelerators).

    Raises:
        ConstraintError: If ``fn`` is not callable; when the observation spec
            is built, if ``fn.check_input`` refuses the inputs' specs; at a reset
            or step, if an input is missing, ``fn`` returns something other than a bool
            tensor ``[*B, k]``, or (with ``check``) labels that the
            declarations rule out.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> props = Propositions(["leaning-right"])
        >>> env = TransformedEnv(GymEnv("CartPole-v1"),
        ...                      Labeler(props, lambda obs: obs[..., 2:3] > 0))
        >>> td = env.reset(seed=0)
        >>> td["labels", "leaning-right"].dtype, td["labels", "leaning-right"].shape
        (torch.bool, torch.Size([1]))
    """

    invertible = False

    def __init__(
        self,
        propositions: Propositions | Sequence[str],
        fn: Callable[..., torch.Tensor],
        *,
        in_keys: Sequence[NestedKey] | None = None,
        labels_key: NestedKey = "labels",
        check: bool = True,
    ) -> None:
        if not isinstance(propositions, Propositions):
            propositions = Propositions(propositions)
        if not callable(fn):
            raise ConstraintError(f"Labeler: fn must be callable, got {type(fn).__name__}.")
        in_keys = ["observation"] if in_keys is None else [unravel_key(k) for k in in_keys]
        out_keys = label_keys(propositions.names, labels_key)
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.propositions = propositions
        self.labels_key = labels_key
        self.check = bool(check)
        if isinstance(fn, torch.nn.Module):
            self.fn = fn
        else:
            self.__dict__["_fn"] = fn
        # the possible full assignments, as codes (first proposition most significant)
        k = len(propositions)
        declared = bool(propositions.exclusive or propositions.one_of)
        possible = torch.zeros(2**k if declared and k <= 16 else 0, dtype=torch.bool)
        for code in range(possible.numel()):
            possible[code] = propositions.holds([bool(code >> (k - 1 - j) & 1) for j in range(k)])
        # nothing to check when every assignment is possible (no declarations)
        self._check_declarations = self.check and bool(possible.numel())
        self.register_buffer("_possible", possible, persistent=False)
        self.register_buffer("_weights", 2 ** torch.arange(k - 1, -1, -1), persistent=False)

    @property
    def _labeling(self) -> Callable[..., torch.Tensor]:
        return self.fn if "fn" in self._modules else self.__dict__["_fn"]

    def labels(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The labels ``[*B, k]`` (bool) of the entries in ``tensordict``.

        Raises:
            ConstraintError: If an input is missing or the output is malformed.
        """
        inputs = []
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise ConstraintError(
                    f"Labeler{list(self.propositions.names)}: the input {key!r} is missing; "
                    f"expected one of {list(tensordict.keys(True, True))}."
                )
            inputs.append(value)
        out = self._labeling(*inputs)
        k = len(self.propositions)
        batch = tuple(tensordict.batch_size)
        if not isinstance(out, torch.Tensor) or out.dtype != torch.bool or tuple(
            out.shape
        ) != (*batch, k):
            got = (
                f"{type(out).__name__}" if not isinstance(out, torch.Tensor)
                else f"a {out.dtype} tensor of shape {tuple(out.shape)}"
            )
            raise ConstraintError(
                f"Labeler{list(self.propositions.names)}: the labeling function returned {got}; "
                f"expected a torch.bool tensor of shape {(*batch, k)} (batch {batch}, one "
                "column per proposition in declaration order)."
            )
        if self._check_declarations:
            codes = (out.long() * self._weights).sum(-1)
            bad = ~self._possible[codes]
            if bool(bad.any()):
                row = dict(zip(self.propositions.names, out[bad][0].tolist(), strict=True))
                raise ConstraintError(
                    f"Labeler: labels {row} break "
                    f"the declarations {self.propositions!r}; expected labels the declarations "
                    "allow (fix the labeling function or the declarations)."
                )
        return out

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        out = self.labels(next_tensordict)
        for key, column in zip(self.out_keys, out.split(1, dim=-1), strict=True):
            next_tensordict.set(key, column)
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Label stored data (a replay buffer's observations) in place."""
        return self._call(tensordict)

    def _specs(self, batch: Sequence[int], device: Any) -> dict:
        return {
            key: Categorical(2, shape=(*batch, 1), device=device, dtype=torch.bool)
            for key in self.out_keys
        }

    def check_inputs(self, spec: Composite) -> None:
        """Let the labeling function check the specs of its inputs (see ``fn``).

        Inputs that ``spec`` lacks (entries of the state spec, say) are checked
        at the first call instead.

        Raises:
            ConstraintError: As the labeling function's ``check_input``.
        """
        check = getattr(self._labeling, "check_input", None)
        if check is None:
            return
        batch = len(spec.shape)
        inputs = []
        for key in self.in_keys:
            entry = spec.get(key, None)
            if entry is None:
                return
            inputs.append((tuple(entry.shape[batch:]), entry.dtype))
        check(*inputs)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Check the inputs' specs (see ``fn``); declare a bool ``[*B, 1]`` entry per label."""
        self.check_inputs(observation_spec)
        for key, spec in self._specs(observation_spec.shape, observation_spec.device).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Declare the labels in the state spec too, so batched envs pass them on."""
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        for key, spec in self._specs(input_spec.shape, input_spec.device).items():
            input_spec[("full_state_spec", *key)] = spec
        return input_spec

    def __repr__(self) -> str:
        keys = "" if self.in_keys == ["observation"] else f", in_keys={self.in_keys}"
        return f"{type(self).__name__}(propositions={list(self.propositions.names)}{keys})"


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

    def forward(self, ram: torch.Tensor) -> torch.Tensor:  # noqa: D102
        self.check_input((ram.shape, ram.dtype))
        ram = ram.long()
        paddle = ram[..., self.PADDLE_X] - 47
        # In pixel edges: the paddle spans [paddle, paddle + 16), the ball [x, x + 2), centre x + 1.
        centre = ram[..., self.BALL_X] - 49 + 1
        top = ram[..., self.BALL_Y] + 9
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


_LABELERS: dict[str, type[torch.nn.Module]] = {
    "MinAtarLabels": MinAtarLabels,
    "AtariBreakoutRAMLabels": AtariBreakoutRAMLabels,
}


def make_labeler(labeling: presets.Labeling | str, *, labels_key: NestedKey = "labels",
                 check: bool = True) -> Labeler:
    """The :class:`Labeler` a state-conditioned preset names, reading the entry it names.

    Args:
        labeling: A :class:`~torchrl_fl.automata.presets.Labeling`, its name
            (``"space_invaders"``, ``"ale_breakout"``) or a state-conditioned
            preset's name (``"si-no-blind-fire"``).
        labels_key: See :class:`Labeler`.
        check: See :class:`Labeler`.

    Returns:
        ``Labeler(propositions, labeler(*args), in_keys=[labeling.reads])``.

    Raises:
        AutomataError: If ``labeling`` names neither a labeling nor a
            state-conditioned preset (the message lists them).

    Example:
        >>> make_labeler("ale-breakout-no-moving-away")
        Labeler(propositions=['ball-left', 'ball-right', 'ball-low'], in_keys=['ram'])
        >>> make_labeler("space_invaders").in_keys
        ['observation']
    """
    if isinstance(labeling, str):
        labeling = (presets.LABELINGS[labeling] if labeling in presets.LABELINGS
                    else presets.labeling_of(labeling))
    fn = _LABELERS[labeling.labeler](*labeling.args)
    return Labeler(minatar_propositions(labeling.name), fn, in_keys=[labeling.reads],
                   labels_key=labels_key, check=check)
