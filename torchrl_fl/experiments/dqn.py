"""The DQN learner: replay buffer, DQN loss, target updates, epsilon-greedy exploration.

:class:`DQNLearner` is what :func:`~torchrl_fl.experiments.training.train`'s loop
drives for ``algo="dqn"``; :func:`train` runs that loop with it. The networks come
from :func:`~torchrl_fl.experiments.agents.make_agent` (the Q-value actor, the
method's augmentation, the enforced training actor); the learner adds a replay
buffer on ``LazyTensorStorage``, ``DQNLoss`` with ``HardUpdate`` target updates,
Adam and the epsilon schedule.

**Schedule.** The first ``init_random_frames`` steps act uniformly at random
(among allowed actions when enforcing in training), then epsilon decays
linearly from ``eps_start`` to ``eps_end`` over ``eps_frames`` steps. Each
collector iteration yields ``frames_per_batch`` steps; learning earns one
gradient update per ``train_every`` steps collected once the buffer holds
``max(batch_size, init_random_frames)`` transitions (fractions carry over),
and an iteration's updates draw their minibatches in one uniform sample (the
same distribution as separate draws, for less overhead). The target network
is copied every ``target_update_frames / train_every`` updates. A Lagrangian
method trains on ``r - lambda . cost``, the multiplier stepped after each batch
(:class:`~torchrl_fl.experiments.training.EpisodeCostMultiplier`).

**Compiling.** With ``compile=True`` the ``DQNLoss`` forward of each minibatch, and with
it its backward, runs through ``torch.compile`` (:meth:`DQNLearner.gradient_step`); the
optimizer step and the target schedule stay eager (the schedule's counter would
otherwise be compiled into the graph, recompiled at every value). The first update waits for
the compiler (tens of seconds on a CPU, which needs a C++ compiler); from the same
state the compiled and eager steps give the same losses and parameters within float
rounding (``tests/experiments/test_dqn_compile.py``).

**Checkpoints** hold, as the learner's state, the loss (online and target
networks), the optimizer, the target schedule, the update counters and the
multiplier. The replay buffer is saved only with ``checkpoint_buffer=True`` (it
can be hundreds of MB); otherwise, after resuming, learning waits until the
buffer holds ``init_random_frames`` transitions again, collected with the
restored epsilon. The run folder, the CPU settings and the rest of resuming are
the loop's (:mod:`~torchrl_fl.experiments.training`); only the fields in
:data:`~torchrl_fl.experiments.config.RESUMABLE_FIELDS` may differ from the checkpoint's config.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate

from torchrl_fl.constraint import Constraint
from torchrl_fl.experiments import training
from torchrl_fl.experiments.agents import make_agent
from torchrl_fl.experiments.config import TrainConfig
from torchrl_fl.experiments.envs import is_atari
from torchrl_fl.experiments.flags import setting
from torchrl_fl.experiments.training import EpisodeCostMultiplier, LossWindow

__all__ = ["DQNLearner", "epsilon_at", "greedy_actor", "train"]

logger = logging.getLogger(__name__)


def epsilon_at(config: TrainConfig, frames: int) -> float:
    """Exploration epsilon after ``frames`` agent steps.

    1 during the ``init_random_frames`` random steps, then linear from
    ``eps_start`` to ``eps_end`` over ``eps_frames`` steps.

    Args:
        config: The run's settings (``config.dqn``).
        frames: Agent steps collected so far.

    Returns:
        The epsilon.

    Example:
        >>> c = TrainConfig(init_random_frames=10, eps_frames=100, eps_start=1.0, eps_end=0.1)
        >>> epsilon_at(c, 5), epsilon_at(c, 60), epsilon_at(c, 1000)
        (1.0, 0.55, 0.1)
    """
    dqn = config.dqn
    if frames < dqn.init_random_frames:
        return 1.0
    progress = min(1.0, (frames - dqn.init_random_frames) / dqn.eps_frames)
    return (1.0 - progress) * dqn.eps_start + progress * dqn.eps_end


class _ParamsView(TensorDictModuleBase):
    """``value_network`` as the loss sees it: the Q-actor's parameters, not the enforcer's tables.

    ``DQNLoss`` swaps every parameter and buffer of its value network in and out
    twice per update (online and target values). A
    :class:`~torchrl_fl.ConstraintEnforcer`'s constraint tables are constants,
    the same in both copies, so only its ``q_actor`` is registered here; the
    forward pass is the enforcer's own (same masked targets, checked through this
    view in ``tests/modules/test_dqn_target.py``). The tables stay out of the loss's
    state dict and device moves (the enforcer is moved with the policy).

    The loss's online pass, on the sampled transitions (a tensordict with a
    ``"next"`` entry), reads only the Q-values and gathers them at the stored
    action, so it runs only what writes the Q-values: the masked argmax would be
    computed and thrown away, and so would a ``QValueActor``'s own argmax (its
    ``QValueModule``), skipped when the Q-actor is one. Every pass on next states
    (``step_mdp``'s output, no ``"next"``: the target, and double DQN's online
    argmax) runs the enforcer.
    """

    def __init__(self, enforcer: TensorDictModuleBase) -> None:
        super().__init__()
        self.q_actor = enforcer.q_actor
        self.in_keys, self.out_keys = list(enforcer.in_keys), list(enforcer.out_keys)
        object.__setattr__(self, "_enforcer", enforcer)  # not a submodule
        values = self.q_actor  # what writes the Q-values: a QValueActor's first module
        if isinstance(values, QValueActor) and enforcer.action_value_key in values[0].out_keys:
            values = values[0]
        object.__setattr__(self, "_values", values)  # a part of q_actor, not a submodule

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "next" in tensordict.keys():  # the online pass on transitions: Q-values only
            return self._values(tensordict)
        return self._enforcer(tensordict)


class _QValueView(TensorDictModuleBase):
    """A plain ``QValueActor`` as the loss sees it: its parameters, under their own names.

    The loss's online pass on transitions (a tensordict with a ``"next"`` entry)
    reads only the Q-values, so it runs only the actor's first module (what writes
    them), not the argmax of its ``QValueModule``; every pass on next states (the
    target, and double DQN's online argmax) runs the whole actor. The actor's module
    list is registered as ``module``, as the actor registers it, so the parameters
    keep their names in the loss's state dict (checkpoints are the same as with the
    actor itself).
    """

    def __init__(self, actor: QValueActor) -> None:
        super().__init__()
        self.module = actor.module
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)
        object.__setattr__(self, "_actor", actor)  # not a submodule: its modules are

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "next" in tensordict.keys():  # the online pass on transitions: Q-values only
            return self.module[0](tensordict)
        return self._actor(tensordict)


def _loss(config: TrainConfig, value_network: TensorDictModuleBase, action_spec):
    if isinstance(getattr(value_network, "q_actor", None), TensorDictModuleBase):
        value_network = _ParamsView(value_network)
    elif type(value_network) is QValueActor:
        value_network = _QValueView(value_network)
    loss = DQNLoss(value_network, loss_function=config.dqn.loss, delay_value=True,
                   double_dqn=config.dqn.double_dqn, action_space=action_spec)
    if is_atari(config.game):
        loss.set_keys(done="end-of-life", terminated="end-of-life")
    loss.make_value_estimator(gamma=config.gamma)
    # HardUpdate copies on the call after `interval` counted ones: interval n - 1 gives period n.
    period = max(1, round(config.dqn.target_update_frames / config.dqn.train_every))
    return loss, HardUpdate(loss, value_network_update_interval=period - 1)


def _learning_starts(config: TrainConfig) -> int:
    """The buffer size at which learning starts."""
    dqn = config.dqn
    return max(dqn.batch_size, min(dqn.init_random_frames, dqn.buffer_size))


class DQNLearner:
    """The networks, replay buffer, DQN loss, optimizer, target updates and update schedule.

    Args:
        config: The run's settings (the common ones and ``config.dqn``).
        env: The training env (its specs size the networks).
        constraints: The env's constraints.
    """

    def __init__(self, config: TrainConfig, env: EnvBase,
                 constraints: list[Constraint]) -> None:
        self.config, self.settings = config, config.dqn
        agent = make_agent(config, env, constraints)
        self.q_actor, self.policy = agent.q_actor, agent.policy
        self.egreedy = agent.policy[-1]
        #: The Lagrangian methods' multiplier (``None`` for the others).
        self.costs = EpisodeCostMultiplier.for_method(config, constraints)
        self.loss, self.target_updater = _loss(config, agent.value_network,
                                               env.full_action_spec_unbatched["action"])
        self.params = list(self.loss.parameters())
        fused = torch.device(config.device).type in ("cpu", "cuda")
        self.optimizer = torch.optim.Adam(self.params, lr=config.lr, fused=fused)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(self.settings.buffer_size, device=config.device))
        self.stored = self.loss.in_keys  # what the loss reads, at the root and in "next"
        if self.costs is not None:  # and the costs, priced by the multiplier when sampled
            self.stored = [*self.stored, *self.costs.cost_keys]
        self.learn_after = _learning_starts(config)
        # Updates earned by the transitions stored (one per train_every), not yet run.
        self.updates, self.updates_due, self.learning = 0, 0.0, False
        self.losses = LossWindow()
        #: The loss of a minibatch: its forward, and so its backward, compiled with
        #: ``config.compile`` (:meth:`gradient_step`).
        self.loss_of = torch.compile(self._loss_of) if config.compile else self._loss_of

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """Store the batch, step the multiplier, and run the updates earned so far."""
        data = data.reshape(-1)
        self._store(data)
        scalars = {} if self.costs is None else self.costs.update(data)
        self._update()
        return scalars

    def _store(self, data: TensorDictBase) -> None:
        """Store a flat batch of transitions and earn one update per ``train_every`` of them."""
        self.buffer.extend(data.select(*self.stored))
        if len(self.buffer) >= self.learn_after:
            new = data.numel() if self.learning else len(self.buffer) - self.learn_after
            self.updates_due += new / self.settings.train_every
            self.learning = True

    def _update(self) -> None:
        n, size = int(self.updates_due), self.settings.batch_size
        if n == 0:
            return
        # One draw for all n minibatches: the same distribution as n draws (uniform, with
        # replacement, from the same buffer), for a fraction of the cost.
        batches = self.buffer.sample(n * size)
        if self.costs is not None:  # a Lagrangian method: r - lambda . cost
            batches = self.costs.price(batches)
        for batch in batches.split(size):
            self.losses.add(self.gradient_step(batch))
            # The target schedule counts in Python, outside the compiled loss: compiled, its
            # counter would be a constant of the graph, recompiled at every value.
            self.target_updater.step()
        self.updates += n
        self.updates_due -= n

    def _loss_of(self, batch: TensorDictBase) -> torch.Tensor:
        return self.loss(batch)["loss"]

    def gradient_step(self, batch: TensorDictBase) -> torch.Tensor:
        """One update of the online network on a minibatch: loss, gradients, optimizer step.

        The gradient norm is clipped to ``max_grad_norm`` when it is set. The target
        network is not touched (the caller steps :attr:`target_updater`). With
        ``config.compile`` the loss comes from :attr:`loss_of`, the ``DQNLoss`` forward
        through ``torch.compile``: its backward is compiled with it, while zeroing the
        gradients, clipping them and the (fused) optimizer step run eagerly, which was
        faster on a CPU than compiling them too (each is a graph break).

        Args:
            batch: ``batch_size`` transitions with the loss's keys (:attr:`stored`).

        Returns:
            The loss, detached.
        """
        loss = self.loss_of(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.config.max_grad_norm)
        self.optimizer.step()
        return loss.detach()

    def explore(self, frames: int) -> None:
        """Set epsilon for the next batch (:func:`epsilon_at`)."""
        self.egreedy.eps.fill_(epsilon_at(self.config, frames))

    def metrics(self) -> dict[str, float]:
        """The mean loss since the last call and the current epsilon."""
        return {"loss": self.losses.mean(), "epsilon": float(self.egreedy.eps)}

    def state_dict(self) -> dict[str, Any]:
        """Counters, loss (online and target networks), optimizer, target schedule, multiplier.

        The replay buffer too with ``checkpoint_buffer``.
        """
        # "credit" is the key checkpoints keep updates_due under
        state = {"updates": self.updates, "credit": self.updates_due,
                 "loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "target_updater": self.target_updater.state_dict()}
        if self.settings.checkpoint_buffer and len(self.buffer):
            state["buffer"] = self.buffer.state_dict()  # storage, write cursor, sampler
        if self.costs is not None:
            state["multiplier"] = self.costs.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state (without a buffer, learning waits for a refill)."""
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.target_updater.load_state_dict(state["target_updater"])
        self.updates, self.updates_due = int(state["updates"]), float(state["credit"])
        if self.costs is not None:
            self.costs.load_state_dict(state["multiplier"])
        if "buffer" in state:  # saved with checkpoint_buffer: learn on without refilling
            self.buffer.load_state_dict(state["buffer"])
            self.learning = len(self.buffer) >= self.learn_after


def greedy_actor(config: TrainConfig, env: EnvBase,
                 constraints: list[Constraint]) -> TensorDictModuleBase:
    """The unmasked Q-value actor of a DQN run's networks (what ``final.pt`` holds)."""
    return make_agent(config.replace(enforce_train=False), env, constraints).q_actor


def train(config: TrainConfig, **kwargs: Any) -> Path:
    """Train one DQN agent; resume its run folder's checkpoint if there is one.

    Args:
        config: The run's settings.
        **kwargs: ``progress``, ``resume``, ``callback``, as
            :func:`torchrl_fl.experiments.training.train` takes them.

    Returns:
        The run folder (its files: :mod:`~torchrl_fl.experiments.training`).

    Raises:
        ConfigError: If the config has a learned potential with worker processes,
            the checkpoint's config differs in a field outside
            :data:`~torchrl_fl.experiments.config.RESUMABLE_FIELDS`, the device is not
            available, the game's observations do not fit its network, or the logger is
            unavailable
            (all before any file is written).
        ValueError: If the game or a constraint is unknown or does not fit.

    Example:
        >>> import tempfile
        >>> config = TrainConfig.from_preset(
        ...     "minatar", total_frames=64, init_random_frames=32, batch_size=8,
        ...     num_envs=1, frames_per_batch=8, log="none", output_dir=tempfile.mkdtemp())
        >>> run_dir = train(config)
        >>> sorted(p.name for p in run_dir.iterdir())
        ['checkpoint.pt', 'config.json', 'final.pt', 'metrics.csv']
    """
    learn_after = _learning_starts(config)
    if config.total_frames <= learn_after:
        logger.warning("%s <= %d (the buffer size at which learning starts: "
                       "max(batch_size, min(init_random_frames, buffer_size))): the run makes "
                       "no gradient update.", setting("total_frames", config.total_frames),
                       learn_after)
    return training.train(config, DQNLearner, **kwargs)
