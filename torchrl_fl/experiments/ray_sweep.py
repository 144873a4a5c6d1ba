"""The sweep's Ray backend: each agent a Ray task, on a local Ray or an existing cluster.

:func:`~torchrl_fl.experiments.sweep.run_sweep` hands its work here with
``backend="ray"``: :func:`run_on_ray` submits one task per agent, with the
resources the study asks for (:class:`~torchrl_fl.experiments.study.Resources`:
CPUs, GPUs, memory), and calls back in the driver as each one finishes, so the
sweep aggregates and judges the claims after every agent, as the local backend
does. Everything that makes the local backend safe lives in the task itself
(``sweep._train_and_evaluate``) and so holds here too:

- a finished agent is skipped, a part-trained one resumes from its checkpoint;
- a per-run lock file (``runs_dir/.<run>.lock``, ``flock``) keeps two sweeps, or
  a retried task and a straggler, from training one run at the same time; the
  kernel (or the NFSv4/Lustre/CephFS lock manager) frees it when its process dies;
- results and checkpoints are written atomically, into folders every node sees.

A worker process killed mid-run (out of memory, a preempted node, ``kill -9``)
makes Ray retry the task (``max_retries``); the retry takes the lock, finds the
checkpoint and continues from it. An exception raised by the run itself is not
retried: it is reported as the run's failure.

**Where Ray runs.** Without an address, a small local Ray is started for the sweep
(``jobs * resources.cpus`` CPUs, no dashboard, a 100 MB object store) and shut down
after it; with ``address`` (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``) the
sweep joins that cluster and leaves it running. In a process where Ray is already
initialised, that Ray is used as it is.

**Shared files.** Every task runs in the driver's working directory, so the
study's relative folders mean the same on every node: the cluster needs a
filesystem mounted at the same path everywhere (NFS, Lustre, CephFS, EFS), with
``flock`` locks that work across nodes. A node that lacks the folder fails the
task with a message saying so.

The ``ray`` package is optional (``pip install 'torchrl_fl[ray]'``); without it
the local backend works, and asking for this one raises a
:class:`~torchrl_fl.experiments.study.StudyError` that says how to install it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from torchrl_fl.experiments.flags import setting
from torchrl_fl.experiments.study import Resources, StudyError

__all__ = ["BACKENDS", "LOCAL_RAY", "ray_session", "require_ray", "routed_token_notice",
           "run_on_ray"]

logger = logging.getLogger(__name__)

#: The sweep's backends: worker processes on this machine, or Ray tasks.
BACKENDS: tuple[str, ...] = ("local", "ray")

#: How a Ray started on demand is sized (besides its CPUs): small, for a shared machine.
LOCAL_RAY: dict[str, Any] = {"include_dashboard": False, "object_store_memory": 100 * 1024**2,
                             "logging_level": logging.WARNING}


#: Ray's logger that announces token authentication when a local Ray starts.
_AUTH_LOGGER = "ray._private.authentication.authentication_token_setup"
_TOKEN_NOTICE = "Token authentication is enabled for this Ray cluster"


class _TokenNotice(logging.Filter):
    """Routes Ray's "Token authentication is enabled" notice to this module's log, at INFO.

    Ray logs it as a warning whenever it starts a local Ray with token authentication on
    (its default): nothing to act on, and printed in the middle of a progress bar. Every
    other record of that logger (a token that is missing or invalid) passes as Ray wrote it.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR or not record.getMessage().startswith(_TOKEN_NOTICE):
            return True
        logger.info("Ray: %s", record.getMessage())
        return False


@contextlib.contextmanager
def routed_token_notice() -> Iterator[None]:
    """Within the block, Ray's token-authentication notice is an INFO line of ours.

    Wrap what starts a local Ray (``ray.init``, a ``RayCollector``) in it, before a progress
    bar is drawn; Ray's errors and other warnings are left alone.
    """
    auth = logging.getLogger(_AUTH_LOGGER)
    notice = _TokenNotice()
    auth.addFilter(notice)
    try:
        yield
    finally:
        auth.removeFilter(notice)


def require_ray(needed_by: str = "backend") -> Any:
    """The ``ray`` module, or a clear error saying how to install it.

    Args:
        needed_by: The setting whose value ``"ray"`` asks for Ray (``"backend"`` of a
            sweep, ``"collector"`` of a run): the message offers its ``"local"`` value
            instead, spelled as its user gives it
            (:func:`~torchrl_fl.experiments.flags.setting`).

    Returns:
        The imported ``ray`` package.

    Raises:
        StudyError: If ``ray`` cannot be imported (the message gives the install
            command and the local alternative).
    """
    try:
        import ray
    except ImportError as err:
        raise StudyError(
            f"The Ray {needed_by} needs the optional 'ray' package ({type(err).__name__}: "
            f"{err}): pip install 'torchrl_fl[ray]' (in a checkout: pip install -c "
            f"constraints.txt -e '.[ray]'), or use {setting(needed_by, 'local')}.") from None
    return ray


@contextlib.contextmanager
def ray_session(address: str | None = None, *, num_cpus: int = 2) -> Iterator[Any]:
    """Ray, initialised for the duration of the block.

    Args:
        address: A cluster to join (``"auto"``, ``"HOST:PORT"``, ``"ray://HOST:PORT"``);
            ``None`` starts a local Ray of ``num_cpus`` CPUs (:data:`LOCAL_RAY`).
        num_cpus: CPUs of a local Ray started here.

    Yields:
        The ``ray`` module. A Ray this block started is shut down at its end; one
        that was already initialised in this process, or a cluster joined by
        address, keeps running.

    Raises:
        StudyError: If ``ray`` is not installed, or the cluster at ``address``
            cannot be reached (the message names the address).
    """
    ray = require_ray()
    started = False
    if not ray.is_initialized():
        try:
            with routed_token_notice():
                if address is None:
                    ray.init(num_cpus=num_cpus, **LOCAL_RAY)
                else:
                    ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, RuntimeError, ValueError) as err:
            where = f"the Ray cluster at {address!r}" if address else "a local Ray"
            raise StudyError(f"Could not start or join {where}: {type(err).__name__}: "
                             f"{err}; expected a running cluster (ray start --head) and its "
                             "address, or no address for a local Ray.") from None
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _run_in_driver_dir(cwd: str, level: int, fn: Callable[[Any], Any], item: Any) -> Any:
    """Run ``fn(item)`` in ``cwd`` (the driver's), logging at ``level``: the body of a task."""
    if not os.path.isdir(cwd):
        raise StudyError(f"The sweep's working directory {cwd!r} does not exist on node "
                         f"{socket.gethostname()!r}: expected a filesystem shared by every node "
                         "at the same path.")
    os.chdir(cwd)
    package = logging.getLogger("torchrl_fl")
    if not package.handlers:  # a fresh worker: its log lines go to Ray's worker log
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        package.addHandler(handler)
    package.setLevel(level)
    return fn(item)


def _original_error(err: BaseException) -> BaseException:
    """The exception a task raised, out of Ray's wrapper (Ray's own error if there is none)."""
    cause = getattr(err, "cause", None)
    return cause if isinstance(cause, BaseException) else err


def run_on_ray(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    on_result: Callable[[int, bool, Any], None],
    *,
    resources: Resources | None = None,
    address: str | None = None,
    jobs: int = 2,
    extra_cpus: float = 0.0,
    names: Sequence[str] | None = None,
    max_retries: int = 3,
) -> None:
    """Call ``fn(item)`` for every item, each as a Ray task, and report each as it ends.

    Every task is submitted at once, and Ray runs as many as the cluster has
    ``resources`` for; with ``extra_cpus``, only as many as the cluster's CPUs can
    run together with their actors are in flight at a time.
    ``on_result(index, ok, value_or_exception)`` runs in this process as each task
    finishes, in the order they finish. On an exception
    here (Ctrl-C) the tasks still running are cancelled (their workers are
    killed; checkpoints are atomic, so the runs resume later).

    Args:
        fn: A module-level function (Ray pickles it by reference).
        items: Its arguments.
        on_result: Called with ``(index, True, value)`` or ``(index, False, error)``.
        resources: What each task asks for (CPUs, GPUs, memory; default one CPU).
        address: A cluster to join; ``None`` starts a local Ray for ``jobs`` tasks at a time.
        jobs: Tasks at the same time on a local Ray started here (its CPUs are
            ``jobs * resources.cpus``); a cluster's own resources decide otherwise.
        extra_cpus: CPUs each task's own actors take besides its own (remote collectors):
            a local Ray started here gets ``jobs * (resources.cpus + extra_cpus)`` CPUs.
        names: A name per task (Ray's task name and process title ``ray::<name>``).
        max_retries: Times Ray retries a task whose worker process died.

    Raises:
        StudyError: If ``ray`` is not installed or the cluster cannot be reached.
    """
    if not items:
        return
    resources = Resources() if resources is None else resources
    num_cpus = max(1, math.ceil(jobs * (resources.cpus + extra_cpus)))
    level = logging.getLogger("torchrl_fl.experiments").getEffectiveLevel()
    cwd = os.getcwd()
    with ray_session(address, num_cpus=num_cpus) as ray:
        task = ray.remote(_run_in_driver_dir)
        options = dict(num_cpus=resources.cpus, num_gpus=resources.gpus,
                       memory=int(resources.memory_gb * 1024**3) or None,
                       max_retries=max_retries, retry_exceptions=False)
        # Tasks whose actors need CPUs of their own go in a window: were every CPU taken by
        # a task, no task could start its actors (a deadlock).
        limit = len(items)
        if extra_cpus:
            total = float(ray.cluster_resources().get("CPU", 1.0))
            limit = max(1, int(total // (resources.cpus + extra_cpus)))
        queue, pending = list(enumerate(items)), {}

        def submit() -> None:
            while queue and len(pending) < limit:
                i, item = queue.pop(0)
                name = names[i] if names is not None else f"torchrl-fl-{i}"
                pending[task.options(name=name, **options).remote(cwd, level, fn, item)] = i

        submit()
        logger.info("Submitted %d tasks to Ray (%s; %d at a time at most): %s CPUs (+%s for "
                    "their actors), %s GPUs, %s GiB each.", len(items), address or "local",
                    limit, resources.cpus, extra_cpus, resources.gpus, resources.memory_gb)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    i = pending.pop(ref)
                    try:
                        value, ok = ray.get(ref), True
                    except ray.exceptions.RayError as err:
                        value, ok = _original_error(err), False
                        logger.error("%s failed: %s: %s", names[i] if names else i,
                                     type(value).__name__, value)
                    on_result(i, ok, value)
                submit()
        finally:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
