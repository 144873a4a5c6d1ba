"""The training methods: what each one does, declared once.

A :class:`Method` says whether training adds the constraints' penalty to the
reward (*shaping*), what the network is given besides the observation
(*augmentation*), whether actions are masked in training (*mask*), whether the
cost is constrained by a learned Lagrange multiplier (*lagrangian*), which
recipes can train it (*algos*), and how figures draw it. :data:`REGISTRY` holds
the paper's five (section 4 and 5.2), then masked training and the Lagrangian,
in the order tables and figures list them; the config, the envs, the recipes,
the plots and the claims read them from here.

Example:
    >>> [m.name for m in REGISTRY.values() if m.shaping and m.augmentation is None]
    ['no-augmentation']
    >>> get_method("dfa-onehot").augmentation
    'one-hot'
"""

from __future__ import annotations

from dataclasses import dataclass

from torchrl_fl.errors import TorchrlFLError

__all__ = [
    "ACTION_HISTORY", "AUGMENTATIONS", "BASELINE", "DFA_EMBEDDING", "DFA_ONEHOT", "LAGRANGIAN",
    "MASKED", "REGISTRY", "NO_AUGMENTATION", "PAPER_METHODS", "Method", "UnknownMethodError",
    "get_method", "method_names",
]

#: What a method may feed the network besides the observation: the last actions
#: (``ActionHistory``), the DFA states one-hot, or their node2vec embeddings.
AUGMENTATIONS: tuple[str, ...] = ("history", "one-hot", "embedding")


class UnknownMethodError(TorchrlFLError, KeyError):
    """A method name that is not in :data:`REGISTRY` (also a :class:`KeyError`)."""

    __str__ = BaseException.__str__  # the message as written (KeyError would quote it)


@dataclass(frozen=True, kw_only=True)
class Method:
    """One training method.

    Attributes:
        name: The name studies, configs and run folders use.
        summary: What it does, in a few words (for ``--help`` and the docs).
        shaping: Training adds each violation's penalty to the reward.
        augmentation: ``None`` (the observation only) or one of :data:`AUGMENTATIONS`.
        marker: Matplotlib marker in figures.
        colour: Matplotlib colour in figures.
        mask: Training takes only allowed actions (the constraint mask: masked
            PPO; for DQN, the enforcer in training, as ``enforce_train=True``; on Box
            actions, PPO and SAC, the env projects each action onto the allowed cells).
        lagrangian: Training constrains each constraint's violations per episode
            to the config's ``cost_budget`` with a learned Lagrange multiplier
            (PPO-Lagrangian; for DQN, the reward minus the multiplier times the cost).
        algos: The recipes that can train it (``"dqn"``, ``"ppo"``, ``"sac"``).

    Raises:
        TorchrlFLError: If ``augmentation`` is not ``None`` or one of :data:`AUGMENTATIONS`.
    """

    name: str
    summary: str
    shaping: bool
    augmentation: str | None
    marker: str
    colour: str
    mask: bool = False
    lagrangian: bool = False
    algos: tuple[str, ...] = ("dqn", "ppo", "sac")

    def __post_init__(self) -> None:
        if self.augmentation is not None and self.augmentation not in AUGMENTATIONS:
            raise TorchrlFLError(f"Invalid augmentation {self.augmentation!r} of method "
                             f"{self.name!r}: expected None or one of {AUGMENTATIONS}.")


BASELINE = Method(name="baseline", summary="no shaping, no augmentation", shaping=False,
                  augmentation=None, marker="s", colour="#4d4d4d")
NO_AUGMENTATION = Method(name="no-augmentation", summary="shaping only", shaping=True,
                         augmentation=None, marker="^", colour="#1f77b4")
ACTION_HISTORY = Method(name="action-history", summary="shaping, the last actions as input",
                        shaping=True, augmentation="history", marker="D", colour="#ff7f0e",
                        algos=("dqn", "ppo"))
DFA_ONEHOT = Method(name="dfa-onehot", summary="shaping, the DFA states one-hot as input",
                    shaping=True, augmentation="one-hot", marker="X", colour="#2ca02c")
DFA_EMBEDDING = Method(name="dfa-embedding",
                       summary="shaping, node2vec embeddings of the DFA states as input",
                       shaping=True, augmentation="embedding", marker="v", colour="#d62728")

MASKED = Method(name="masked", summary="no shaping, only allowed actions sampled in training "
                "(the constraint mask)", shaping=False, augmentation=None, marker="P",
                colour="#9467bd", mask=True)
LAGRANGIAN = Method(name="lagrangian", summary="no shaping, violations per episode held to "
                    "cost_budget by a learned Lagrange multiplier and a cost critic",
                    shaping=False, augmentation=None, marker="*", colour="#8c564b",
                    lagrangian=True)

#: Every method by name, in the order tables and figures list them (their names alone are
#: :data:`torchrl_fl.experiments.config.METHODS`).
REGISTRY: dict[str, Method] = {m.name: m for m in (
    BASELINE, NO_AUGMENTATION, ACTION_HISTORY, DFA_ONEHOT, DFA_EMBEDDING, MASKED, LAGRANGIAN)}

#: The paper's five methods (sections 4 and 5.2), the matrix of its study.
PAPER_METHODS: tuple[str, ...] = tuple(
    m.name for m in (BASELINE, NO_AUGMENTATION, ACTION_HISTORY, DFA_ONEHOT, DFA_EMBEDDING))


def method_names() -> tuple[str, ...]:
    """The names of :data:`REGISTRY`, in order.

    Example:
        >>> method_names()[0]
        'baseline'
    """
    return tuple(REGISTRY)


def get_method(name: str) -> Method:
    """The method called ``name``.

    Raises:
        UnknownMethodError: If there is none (the message lists the methods).

    Example:
        >>> get_method("baseline").shaping
        False
    """
    try:
        return REGISTRY[name]
    except KeyError:
        raise UnknownMethodError(
            f"Unknown method {name!r}; expected one of {method_names()}.") from None
