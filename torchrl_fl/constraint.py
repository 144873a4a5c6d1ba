"""Constraints: a DFA over action symbols, a penalty and a reset mode, as torch tables.

A :class:`Constraint` is the one bridge between :mod:`torchrl_fl.automata`
(pure Python and numpy) and torch. It names a set of *prohibited* action
sequences (a regular language, compiled to a complete minimal DFA), maps the
env's action indices to the DFA's symbols through an
:class:`~torchrl_fl.automata.alphabet.ActionAlphabet`, and turns the two into
tensors indexed by ``(state, action)``: the next state, whether the step
violates, and which actions are allowed next. Transforms and modules only index
these tables, so no Python code runs per environment per step.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from torchrl_fl.automata.alphabet import ActionAlphabet, check_symbols
from torchrl_fl.automata.dfa import DFA
from torchrl_fl.automata.labeled import LabeledDFA
from torchrl_fl.automata.propositions import Propositions
from torchrl_fl.errors import TorchrlFLError

__all__ = ["RESET_MODES", "Constraint", "ConstraintError", "MissingKeyError", "no_allowed_rule"]

logger = logging.getLogger(__name__)

#: The reset modes of a constraint (see the Semantics page of the docs).
RESET_MODES: tuple[str, ...] = ("full", "partial", "none")


class ConstraintError(TorchrlFLError):
    """A constraint, or a transform built on one, got a value it cannot use."""


class MissingKeyError(ConstraintError, KeyError):
    """An entry that a module built on a constraint reads is not in the tensordict.

    Also a :class:`KeyError`, as TensorDict's own lookups raise, so code that
    catches those keeps working. The message names the key and what writes it.
    """

    __str__ = BaseException.__str__  # the message as written (KeyError would quote it)


def no_allowed_rule(
    count: torch.Tensor,
    severity: torch.Tensor | None = None,
    candidates: torch.Tensor | None = None,
) -> torch.Tensor:
    """The actions to allow in a row where no action is allowed (the Semantics page's rule).

    Among the candidate actions, those violating the fewest constraints, then,
    among them, those of least total severity (``|penalty|``). The monitor, the
    enforcer and the masks all call this one function.

    Args:
        count: ``[..., A]``, per action the number of constraints it would
            violate (or any score where lower is better, such as a rank). A
            floating ``inf`` marks an action that is not a candidate.
        severity: ``[..., A]``, the total severity of those violations, the
            tie-break; ``None`` to rank by ``count`` alone.
        candidates: bool ``[..., A]``, the actions that may be chosen (an env's
            own mask); ``None`` for every action with a finite ``count``.

    Returns:
        bool ``[..., A]``: the chosen actions; all False only in a row without
        candidates.

    Example:
        >>> count = torch.tensor([[1, 1, 2], [1, 0, 0]])
        >>> severity = torch.tensor([[5.0, 1.0, 0.5], [0.0, 3.0, 2.0]])
        >>> no_allowed_rule(count, severity).tolist()
        [[False, True, False], [False, False, True]]
        >>> no_allowed_rule(count, severity, torch.tensor([[True, False, True]] * 2)).tolist()
        [[True, False, False], [False, False, True]]
    """
    if candidates is not None:
        highest = math.inf if count.is_floating_point() else torch.iinfo(count.dtype).max
        count = count.masked_fill(~candidates, highest)
    fewest = count == count.amin(-1, keepdim=True)
    if candidates is not None:
        fewest = fewest & candidates
    elif count.is_floating_point():
        fewest = fewest & (count < math.inf)
    if severity is None:
        return fewest
    severity = severity.masked_fill(~fewest, math.inf)
    return fewest & (severity == severity.amin(-1, keepdim=True))


def _as_alphabet(alphabet: ActionAlphabet | Sequence[str]) -> ActionAlphabet:
    if isinstance(alphabet, ActionAlphabet):
        return alphabet
    return ActionAlphabet(check_symbols(alphabet, "alphabet", per_action=True))


def _with_fallback(allowed: np.ndarray, one_step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill empty rows: lookahead -> one-step -> all actions (see the Semantics page of the docs).

    Returns the filled table and the fallback level of each row (0: none,
    1: one-step table, 2: all actions).
    """
    table = np.array(allowed, dtype=bool, copy=True)
    level = np.zeros(table.shape[0], dtype=np.int64)
    empty = ~table.any(axis=1)
    table[empty] = one_step[empty]
    level[empty] = 1
    still_empty = ~table.any(axis=1)
    table[still_empty] = True
    level[still_empty] = 2
    return table, level


class Constraint:
    """A named constraint: prohibited action sequences, penalty and reset mode.

    Args:
        name: The constraint's name; it names its TensorDict keys
            (``("constraints", name, "state")``, ...).
        dfa: A complete DFA whose accepting states are the violations.
        alphabet: The env's actions as symbols of ``dfa`` (an
            :class:`~torchrl_fl.automata.alphabet.ActionAlphabet`, or a sequence
            of one symbol per action index).
        penalty: Reward added on each violation: a float, or a mapping from
            accepting state to float (severity); accepting states missing from
            the mapping get ``0.0``. Defaults to ``0.0`` (monitor only).
        reset: What a violation does: ``"full"`` ends the episode,
            ``"partial"`` sends the DFA back to its start state after the step,
            ``"none"`` keeps running from the accepting state. Defaults to
            ``"partial"``.

    Raises:
        ConstraintError: If the name is empty, the reset mode unknown, or the
            penalty not finite or keyed by non-accepting states.
        AlphabetError: If an alphabet symbol is not a symbol of ``dfa``.

    Example:
        >>> from torchrl_fl.automata.dfa import DFA
        >>> dfa = DFA(symbols=["l", "r"], transitions=[[1, 0], [2, 0], [2, 2]],
        ...           start=0, accepting=[2])           # ".* l l" then stuck
        >>> c = Constraint("no-ll", dfa, ["l", "r"], penalty=-1.0)
        >>> c.transition_table
        tensor([[1, 0],
                [2, 0],
                [2, 2]])
        >>> c.violation_table[1].tolist(), c.penalty_table.tolist()
        ([True, False], [0.0, 0.0, -1.0])
    """

    def __init__(
        self,
        name: str,
        dfa: DFA,
        alphabet: ActionAlphabet | Sequence[str],
        *,
        penalty: float | Mapping[int, float] = 0.0,
        reset: str = "partial",
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ConstraintError(f"name must be a non-empty string, got {name!r}.")
        if not isinstance(dfa, (DFA, LabeledDFA)):
            raise ConstraintError(
                f"dfa must be a torchrl_fl.automata.DFA (or LabeledDFA), got {type(dfa)!r}."
            )
        if reset not in RESET_MODES:
            raise ConstraintError(f"reset must be one of {RESET_MODES}, got {reset!r}.")
        self._name = name
        self._dfa = dfa
        self._alphabet = _as_alphabet(alphabet)
        self._reset = reset
        self._penalty = self._check_penalty(penalty, dfa)

        transitions = np.array(dfa.action_table(self._alphabet), dtype=np.int64)
        violations = np.array(dfa.violation_table(self._alphabet), dtype=bool)
        one_step = np.array(dfa.allowed_table(self._alphabet, lookahead=False), dtype=bool)
        lookahead = np.array(dfa.allowed_table(self._alphabet, lookahead=True), dtype=bool)
        accepting = np.zeros(dfa.num_states, dtype=bool)
        accepting[sorted(dfa.accepting)] = True
        penalties = np.zeros(dfa.num_states, dtype=np.float32)
        if isinstance(self._penalty, Mapping):
            for state, value in self._penalty.items():
                penalties[state] = value
        else:
            penalties[accepting] = self._penalty
        shape = one_step.shape  # [Q, A], or [Q, M, A] for a state-conditioned DFA
        flat_one_step, flat_lookahead = one_step.reshape(-1, shape[-1]), lookahead.reshape(
            -1, shape[-1]
        )
        one_step_filled, one_step_level = _with_fallback(flat_one_step, flat_one_step)
        lookahead_filled, lookahead_level = _with_fallback(flat_lookahead, flat_one_step)
        one_step_filled, lookahead_filled = (
            one_step_filled.reshape(shape), lookahead_filled.reshape(shape)
        )
        one_step_level = one_step_level.reshape(shape[:-1])
        lookahead_level = lookahead_level.reshape(shape[:-1])
        if lookahead_level.any():
            logger.debug(
                "Constraint %r: the lookahead mask falls back in states %s (1: one-step, "
                "2: all actions).",
                name,
                {int(q): int(lv) for q, lv in enumerate(lookahead_level.reshape(-1)) if lv},
            )
        severity = np.where(violations, np.abs(penalties)[transitions], 0.0).astype(np.float32)
        self._tables: dict[str, torch.Tensor] = {
            "transition_table": torch.from_numpy(transitions),
            "violation_table": torch.from_numpy(violations),
            "accepting_mask": torch.from_numpy(accepting),
            "penalty_table": torch.from_numpy(penalties),
            "severity_table": torch.from_numpy(severity),
            "mask_table": torch.from_numpy(lookahead_filled),
            "lookahead_raw": torch.from_numpy(lookahead),
            "one_step_raw": torch.from_numpy(one_step),
            "one_step_table": torch.from_numpy(one_step_filled),
            "mask_fallback": torch.from_numpy(lookahead_level),
            "one_step_fallback": torch.from_numpy(one_step_level),
        }

    @staticmethod
    def _check_penalty(
        penalty: float | Mapping[int, float], dfa: DFA
    ) -> float | dict[int, float]:
        def check_value(value: Any, where: str) -> float:
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                raise ConstraintError(f"penalty{where} must be a real number, got {value!r}.")
            if not math.isfinite(float(value)):
                raise ConstraintError(f"penalty{where} must be finite, got {value!r}.")
            return float(value)

        if isinstance(penalty, Mapping):
            out: dict[int, float] = {}
            for state, value in penalty.items():
                if isinstance(state, bool) or not isinstance(state, (int, np.integer)):
                    raise ConstraintError(
                        f"penalty keys must be accepting states (ints), got {state!r}."
                    )
                if int(state) not in dfa.accepting:
                    raise ConstraintError(
                        f"penalty key {state!r} is not an accepting state; expected one of "
                        f"{sorted(dfa.accepting)}."
                    )
                out[int(state)] = check_value(value, f"[{state!r}]")
            return out
        return check_value(penalty, "")

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_regex(
        cls,
        name: str,
        pattern: str,
        alphabet: ActionAlphabet | Sequence[str],
        *,
        penalty: float | Mapping[int, float] = 0.0,
        reset: str = "partial",
        max_states: int | None = None,
        propositions: Propositions | None = None,
    ) -> Constraint:
        """Build a constraint from a regex over the alphabet's symbols.

        Args:
            name: The constraint's name.
            pattern: The prohibited sequences, in the regex syntax of
                :mod:`torchrl_fl.automata.regex` (e.g. ``".* (l r){2}"``).
            alphabet: The env's actions as symbols.
            penalty: See :class:`Constraint`.
            reset: See :class:`Constraint`.
            max_states: The most DFA states the compilation may build (default
                :data:`torchrl_fl.automata.regex.DEFAULT_MAX_STATES`); passed to
                :func:`~torchrl_fl.automata.regex.compile_regex`.
            propositions: Declared propositions, for a pattern with guards
                (``".* f<!alien>"``; see :func:`~torchrl_fl.automata.compile_guarded`).
                A pattern that uses none of them gives the action-only constraint.

        Returns:
            The constraint, with the minimal DFA of ``pattern`` over the
            alphabet's symbols.

        Raises:
            RegexSyntaxError: If the pattern does not parse.
            StateLimitError: If the DFA would need more than ``max_states`` states.
            ConstraintError: See :class:`Constraint`.

        Example:
            >>> c = Constraint.from_regex("no-lll", ".* l{3}", ["l", "r"], reset="none")
            >>> c.num_states, c.num_actions, c.reset
            (4, 2, 'none')
        """
        from torchrl_fl.automata.regex import DEFAULT_MAX_STATES, compile_regex

        alphabet = _as_alphabet(alphabet)
        limit = DEFAULT_MAX_STATES if max_states is None else max_states
        if propositions is None:
            dfa = compile_regex(pattern, alphabet.symbols, max_states=limit)
        else:
            from torchrl_fl.automata.regex import compile_guarded

            dfa = compile_guarded(pattern, alphabet.symbols, propositions, max_states=limit)
            if not dfa.used:
                dfa = dfa.dfa
        return cls(name, dfa, alphabet, penalty=penalty, reset=reset)

    @classmethod
    def from_preset(
        cls,
        preset: str,
        env: Any = None,
        *,
        alphabet: ActionAlphabet | Sequence[str] | None = None,
        name: str | None = None,
        penalty: float | Mapping[int, float] = 0.0,
        reset: str = "partial",
        **parameters: Any,
    ) -> Constraint:
        """Build one of the paper's constraints (or the follow-up paper's) for an env.

        Args:
            preset: A name from :func:`torchrl_fl.automata.presets.names`
                (e.g. ``"no-1d-dithering"``), a state-conditioned preset from
                :func:`~torchrl_fl.automata.presets.state_conditioned_names`
                (e.g. ``"si-no-blind-fire"``; its labels come from the labeler its
                :func:`~torchrl_fl.automata.presets.labeling_of` names, and it
                applies to that labeling's envs only), or a continuous-control
                preset from :func:`~torchrl_fl.automata.presets.continuous_names`
                (e.g. ``"halfcheetah-dithering"``: its alphabet is the
                :class:`~torchrl_fl.automata.ActionPartition` it builds over the
                env's Box action space, whose size ``env`` gives; it applies to
                its own MuJoCo envs only).
            env: A gymnasium env id (``"ALE/Breakout-v5"``,
                ``"MinAtar/Breakout-v1"``), a gymnasium env, or a TorchRL env
                wrapping one (``GymEnv``, ``GymWrapper``, a ``TransformedEnv`` of
                them); its action meanings give the alphabet. A TorchRL env is read
                through its public attributes: ``unwrapped`` (TorchRL's wrappers
                forward the wrapped env's attributes), else its ``env_name``. Its
                id is checked against a state-conditioned preset's game.
            alphabet: The alphabet to use instead of reading it from ``env``
                (without ``env`` no game is checked: a state-conditioned preset is
                then up to the :class:`~torchrl_fl.transforms.Labeler` the env
                gets, which refuses another game's frames). A continuous-control
                preset builds its own partition and takes none; without ``env``
                its partition declares no action size, and the monitor checks
                it against the env's action spec.
            name: The constraint's name; defaults to ``preset``.
            penalty: See :class:`Constraint`.
            reset: See :class:`Constraint`.
            **parameters: A continuous-control preset's parameters: ``joint``
                (the action component read, default 0) and, for
                ``halfcheetah-overactuation``, ``window`` (3) and ``threshold``
                (5). The other presets take none.

        Returns:
            The constraint.

        Raises:
            ConstraintError: If neither ``env`` nor ``alphabet`` is given, a
                TorchRL env's action meanings cannot be read, or the id of an
                env object given with a state-conditioned preset cannot be read;
                for a continuous-control preset, if an alphabet is given, the
                env is not one of the preset's (or its id cannot be read), its
                action space is not a Box the partition fits, or a parameter is
                not the preset's or out of range (``joint`` at least the
                action's size).
            ValueError: If the preset name is unknown (the message lists every
                preset, saying which are state-conditioned and for which game),
                the env id is, the preset does not fit the actions, or a
                state-conditioned preset belongs to another game than ``env``'s
                (:func:`~torchrl_fl.automata.presets.check_applies`).

        Example:
            >>> c = Constraint.from_preset("no-1d-dithering", alphabet=["n", "f", "r", "l"])
            >>> c.name, c.num_actions
            ('no-1d-dithering', 4)
            >>> Constraint.from_preset("si-no-blind-fire", env="MinAtar/Seaquest-v1")
            Traceback (most recent call last):
            ...
            torchrl_fl.automata.errors.AutomataError: Preset 'si-no-blind-fire' is \
state-conditioned on the labels of MinAtarLabels('space_invaders'), which reads \
MinAtar/SpaceInvaders-v0 or MinAtar/SpaceInvaders-v1 only; it does not apply to \
'MinAtar/Seaquest-v1': use env='MinAtar/SpaceInvaders-v1' (the state-conditioned presets of \
'MinAtar/Seaquest-v1': ['seaquest-no-empty-surfacing', 'seaquest-no-diving-low-oxygen', \
'seaquest-no-lingering-with-six-divers']).
            >>> c = Constraint.from_preset("halfcheetah-dithering", env="HalfCheetah-v5", joint=2)
            >>> c.alphabet.dims, c.alphabet.action_dim, c.num_actions
            ((2,), 6, 2)
        """
        from torchrl_fl.automata import presets

        if preset not in presets.names() and preset in presets.continuous_names():
            if alphabet is not None:
                raise ConstraintError(
                    f"from_preset({preset!r}) builds its own partition of the env's Box actions; "
                    f"got alphabet={alphabet!r}: expected env= (an env id or env) and no "
                    "alphabet."
                )
            dfa, partition = _continuous_preset(preset, env, parameters)
            return cls(preset if name is None else name, dfa, partition, penalty=penalty,
                       reset=reset)
        if parameters:
            raise ConstraintError(
                f"from_preset({preset!r}) takes no preset parameters; got "
                f"{sorted(parameters)}: expected none (only the continuous-control presets "
                f"{list(presets.continuous_names())} take them)."
            )
        env_id = None
        if alphabet is None:
            if env is None:
                raise ConstraintError(
                    f"from_preset({preset!r}) needs env= (an env id or env) or alphabet=."
                )
            presets.check_applies(preset, None)  # an unknown name, before any env is made
            alphabet = _alphabet_of_env(env)
            env_id = _env_id(env)
            if env_id is None and preset in presets.state_conditioned_names():
                raise ConstraintError(
                    f"from_preset({preset!r}, env={env!r}): cannot read the env's id, so "
                    "cannot check that it is the preset's game "
                    f"({' or '.join(presets.labeling_of(preset).envs)}); pass env= as the id."
                )
        alphabet = _as_alphabet(alphabet)
        presets.check_applies(preset, env_id, alphabet, option="env")
        if preset in presets.state_conditioned_names():  # labels from its Labeling's labeler
            dfa = presets.build_state_conditioned(preset, alphabet.symbols)
        else:
            dfa = presets.build(preset, alphabet)
        return cls(preset if name is None else name, dfa, alphabet, penalty=penalty, reset=reset)

    # ---------------------------------------------------------------- attributes
    @property
    def name(self) -> str:
        """The constraint's name."""
        return self._name

    @property
    def dfa(self) -> DFA | LabeledDFA:
        """The complete minimal DFA of the prohibited sequences.

        A :class:`~torchrl_fl.automata.LabeledDFA` for a state-conditioned
        constraint (over step symbols: an action symbol with the labels of the
        state it was chosen in).
        """
        return self._dfa

    @property
    def is_state_conditioned(self) -> bool:
        """Whether the constraint reads labels of the state as well as actions."""
        return isinstance(self._dfa, LabeledDFA)

    @property
    def num_labels(self) -> int:
        """Number of possible minterms ``M`` of the propositions read (1 if none)."""
        return self._dfa.num_labels if isinstance(self._dfa, LabeledDFA) else 1

    @property
    def used_propositions(self) -> tuple[str, ...]:
        """The propositions the constraint reads, in declaration order (empty if none)."""
        return self._dfa.used if isinstance(self._dfa, LabeledDFA) else ()

    @property
    def minterms(self) -> tuple[tuple[bool, ...], ...]:
        """The possible truth assignments of :attr:`used_propositions` (``((),)`` if none)."""
        return self._dfa.minterms if isinstance(self._dfa, LabeledDFA) else ((),)

    @property
    def propositions(self) -> Propositions | None:
        """The declared propositions of a state-conditioned constraint, else None."""
        return self._dfa.propositions if isinstance(self._dfa, LabeledDFA) else None

    @property
    def alphabet(self) -> ActionAlphabet:
        """The env's actions as DFA symbols."""
        return self._alphabet

    @property
    def reset(self) -> str:
        """The reset mode: ``"full"``, ``"partial"`` or ``"none"``."""
        return self._reset

    @property
    def penalty(self) -> float | dict[int, float]:
        """The penalty: a float, or a dict from accepting state to float."""
        return self._penalty

    @property
    def num_states(self) -> int:
        """Number of DFA states ``Q``."""
        return self._dfa.num_states

    @property
    def num_actions(self) -> int:
        """Number of env actions ``A``."""
        return self._alphabet.num_actions

    @property
    def start(self) -> int:
        """The DFA's start state ``q0``."""
        return self._dfa.start

    @property
    def device(self) -> torch.device:
        """The device of the tables."""
        return self._tables["transition_table"].device

    @property
    def transition_table(self) -> torch.Tensor:
        """LongTensor ``[Q, A]``: the next state for each state and action.

        ``[Q, M, A]`` for a state-conditioned constraint: per state, minterm of
        the labels (see :attr:`minterms`) and action; so are the violation,
        severity, mask and allowed tables.
        """
        return self._tables["transition_table"]

    @property
    def violation_table(self) -> torch.Tensor:
        """BoolTensor ``[Q, A]``: whether the step enters an accepting state."""
        return self._tables["violation_table"]

    @property
    def accepting_mask(self) -> torch.Tensor:
        """BoolTensor ``[Q]``: accepting (violation) states."""
        return self._tables["accepting_mask"]

    @property
    def penalty_table(self) -> torch.Tensor:
        """FloatTensor ``[Q]``: the penalty received on entering each state."""
        return self._tables["penalty_table"]

    @property
    def severity_table(self) -> torch.Tensor:
        """FloatTensor ``[Q, A]``: the severity of each step, ``|penalty|`` of the state entered.

        Zero where the step does not violate. With the violation table it ranks
        actions when no action is allowed (fewest violations, then least severe).

        Example:
            >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"], penalty=-5.0)
            >>> c.severity_table[1].tolist()
            [5.0, 0.0]
        """
        return self._tables["severity_table"]

    @property
    def mask_table(self) -> torch.Tensor:
        """BoolTensor ``[Q, A]``: allowed next actions (lookahead), never an all-False row."""
        return self._tables["mask_table"]

    @property
    def mask_fallback(self) -> torch.Tensor:
        """LongTensor ``[Q]``: the mask's fallback level per state.

        0: the lookahead row is used as is; 1: it fell back to the one-step row;
        2: it fell back to all actions.
        """
        return self._tables["mask_fallback"]

    def allowed_table(self, lookahead: bool = True, fallback: bool = True) -> torch.Tensor:
        """Allowed next actions per state, with the fallback rule of the Semantics page.

        Args:
            lookahead: If ``True``, forbid actions into states from which every
                continuation violates; if ``False``, forbid only actions that
                violate at once.
            fallback: If ``True``, fill empty rows (see Returns); if ``False``,
                return the rule's rows as they are, empty ones included (the
                monitor combines those with other masks and applies the joint
                rule itself).

        Returns:
            BoolTensor ``[Q, A]``; with ``fallback``, an empty row falls back to
            the one-step row, and an empty one-step row to all actions.

        Example:
            >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
            >>> c.allowed_table(lookahead=False)[c.start].tolist()
            [True, True]
            >>> every = Constraint.from_regex("any", ".+", ["l", "r"])
            >>> every.allowed_table(fallback=False)[every.start].tolist()
            [False, False]
        """
        if fallback:
            return self._tables["mask_table" if lookahead else "one_step_table"]
        return self._tables["lookahead_raw" if lookahead else "one_step_raw"]

    @property
    def state_key(self) -> tuple[str, str, str]:
        """The TensorDict key of the DFA state: ``("constraints", name, "state")``."""
        return ("constraints", self._name, "state")

    @property
    def violation_key(self) -> tuple[str, str, str]:
        """The key of the violation flag: ``("constraints", name, "violation")``."""
        return ("constraints", self._name, "violation")

    @property
    def count_key(self) -> tuple[str, str, str]:
        """The key of the per-episode count: ``("constraints", name, "episode_violations")``."""
        return ("constraints", self._name, "episode_violations")

    # ------------------------------------------------------------------- methods
    def to(self, device: torch.device | str) -> Constraint:
        """Return a copy whose tables live on ``device``.

        Args:
            device: The target device.

        Returns:
            A new constraint sharing the DFA and alphabet.

        Example:
            >>> c = Constraint.from_regex("no-ll", ".* l l", ["l", "r"])
            >>> c.to("cpu").device
            device(type='cpu')
        """
        out = copy.copy(self)
        out._tables = {k: v.to(device) for k, v in self._tables.items()}
        return out

    def __repr__(self) -> str:
        labels = f", labels={list(self.used_propositions)}" if self.is_state_conditioned else ""
        return (
            f"{type(self).__name__}(name={self._name!r}, states={self.num_states}, "
            f"actions={self.num_actions}{labels}, penalty={self._penalty!r}, "
            f"reset={self._reset!r})"
        )


def _continuous_preset(
    preset: str, env: Any, parameters: Mapping[str, Any]
) -> tuple[DFA | LabeledDFA, ActionAlphabet]:
    """A continuous-control preset's automaton and partition, checked against ``env``'s Box."""
    from torchrl_fl.automata import presets
    from torchrl_fl.automata.errors import AutomataError

    try:
        if env is None:
            partition, dfa = presets.build_continuous(preset, None, **parameters)
            return dfa, partition
        env_id = _env_id(env)
        if env_id is None:
            raise ConstraintError(
                f"from_preset({preset!r}, env={env!r}): cannot read the env's id, so cannot "
                "check that it is one of the preset's envs "
                f"({' or '.join(presets.continuous_preset(preset).envs)}); pass env= as the id."
            )
        presets.check_applies(preset, env_id, **parameters)
        low, high = _box_of_env(env, preset)
        partition, dfa = presets.build_continuous(preset, int(low.shape[-1]), **parameters)
        partition.check_space(low, high, f"The action space of {env_id!r}")
    except ConstraintError:
        raise
    except AutomataError as error:
        raise ConstraintError(str(error)) from error
    return dfa, partition


def _box_of_env(env: Any, preset: str) -> tuple[np.ndarray, np.ndarray]:
    """The bounds ``(low, high)``, float64 ``[D]``, of an env's (or env id's) Box action space."""
    from torchrl_fl.games import mujoco

    if isinstance(env, str) or not _is_torchrl_env(env):
        return mujoco.action_space_of(env)
    spec = env.action_spec
    space = getattr(spec, "space", None)
    if not spec.dtype.is_floating_point or len(spec.shape) == 0:
        raise ConstraintError(
            f"from_preset({preset!r}): the env's action spec is {type(spec).__name__} of "
            f"dtype {spec.dtype} and shape {tuple(spec.shape)}; expected a Box (Bounded or "
            "Unbounded float) action spec."
        )
    size = spec.shape[-1]
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:  # unbounded
        return np.full(size, -np.inf), np.full(size, np.inf)
    low = low.detach().cpu().double().reshape(-1, size).amax(0).numpy()
    high = high.detach().cpu().double().reshape(-1, size).amin(0).numpy()
    return low, high


def _alphabet_of_env(env: Any) -> ActionAlphabet:
    """The alphabet of an env id, a gymnasium env or a TorchRL env, through public attributes."""
    from torchrl_fl.automata import presets

    if isinstance(env, str) or not _is_torchrl_env(env):
        return presets.alphabet_for(env)
    if _is_batched(env):
        raise ConstraintError(
            f"Cannot read the action meanings of the batched env {type(env).__name__}: its "
            "attributes are its workers'; pass env= as the env id, or alphabet=..."
        )
    try:
        # TorchRL's env wrappers forward the attributes of the env they wrap
        return presets.alphabet_for(env.unwrapped)
    except (AttributeError, ValueError) as error:  # e.g. a vector env: read its id instead
        env_name = getattr(env, "env_name", None)
        if not isinstance(env_name, str):
            raise ConstraintError(
                f"Cannot read the action meanings of {env!r} ({error}); pass alphabet=..."
            ) from error
    alphabet = presets.alphabet_for(env_name)
    spec = env.action_spec
    n = getattr(getattr(spec, "space", None), "n", None)
    if n is not None and int(n) != alphabet.num_actions:
        raise ConstraintError(
            f"{env_name!r} has {alphabet.num_actions} actions when made from its id, but this "
            f"env has {int(n)}; pass alphabet=... for an env made with other arguments."
        )
    return alphabet


def _env_id(env: Any) -> str | None:
    """The gymnasium id of an env id, a gymnasium env or a TorchRL env (``None`` if unknown)."""
    if isinstance(env, str):
        return env
    if _is_torchrl_env(env):
        if _is_batched(env):
            return None
        try:  # TorchRL's wrappers forward the wrapped gymnasium env's attributes
            spec = getattr(env.unwrapped, "spec", None)
        except AttributeError:
            spec = None
        if not isinstance(getattr(spec, "id", None), str):
            name = getattr(env, "env_name", None)
            return name if isinstance(name, str) else None
    else:
        spec = getattr(env, "spec", None) or getattr(getattr(env, "unwrapped", None), "spec", None)
    env_id = getattr(spec, "id", None)
    return env_id if isinstance(env_id, str) else None


def _is_batched(env: Any) -> bool:
    """Whether a TorchRL env is (a TransformedEnv of) a ``SerialEnv`` or ``ParallelEnv``.

    Their attribute lookups go to the workers, which they may not have started
    (on torchrl 0.14 such a lookup then recurses without end), so their
    ``unwrapped`` and ``env_name`` are not read.
    """
    from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv

    while isinstance(env, TransformedEnv):
        env = env.base_env
    return isinstance(env, (SerialEnv, ParallelEnv))


def _is_torchrl_env(env: Any) -> bool:
    try:
        from torchrl.envs import EnvBase
    except ImportError:  # pragma: no cover - torchrl is a dependency
        return False
    return isinstance(env, EnvBase)
