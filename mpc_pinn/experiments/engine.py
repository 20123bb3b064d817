"""The job engine: one picklable function over many items, here or on Dask distributed.

The sweeps (:mod:`~mpc_pinn.experiments.sweep`) and the continual-learning study's stream
(:mod:`~mpc_pinn.experiments.stream_study`) run their jobs through :func:`run_all`::

    run_all(run_task, tasks, done, workers=2)  # done(task, outcome) as each task finishes

``workers=0`` runs the items one after another in this process, without Dask (tests,
debugging). Otherwise they run on a ``LocalCluster`` of single-threaded worker processes
(``workers`` of them, default one per core), or on the cluster at ``scheduler``. At most
:data:`IN_FLIGHT_PER_WORKER` items per worker thread are submitted at once, so the scheduler
holds a short queue however many items there are. A worker process keeps what it builds
(the compiled CasADi models are cached per process) for every item it runs.

Ctrl-C or SIGTERM (a ``KeyboardInterrupt``) stops the work: the local cluster is closed (a
remote one's queued items are released) and the interruption goes on to the caller, which
keeps what ``done`` was given.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from mpc_pinn.experiments import ONE_THREAD_ENV

log = logging.getLogger(__name__)

#: Environment of each worker process: one thread for the BLAS libraries, so that one worker
#: per core does not oversubscribe the machine.
WORKER_ENV = ONE_THREAD_ENV
#: Items in flight per worker thread: enough to keep each busy, few enough for a short queue.
IN_FLIGHT_PER_WORKER = 2

T = TypeVar("T")


@dataclass(frozen=True)
class Outcome(Generic[T]):
    """What became of one item.

    Attributes:
        item: The item the function was called with.
        value: What the function returned (None if it raised).
        error: What it raised, or what the cluster failed it with (a lost worker,
            ``KilledWorker``, a cancelled future); None if it returned.
        wall_s: Wall time of the call where it ran, s (NaN if it raised on a worker).
    """

    item: T
    value: Any = None
    error: Exception | None = None
    wall_s: float = float("nan")


#: Called as each item finishes, in the order they finish.
Done = Callable[[Outcome[T]], None]


def run_all(
    fn: Callable[[T], Any],
    items: Iterable[T],
    done: Done[T],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
) -> None:
    """Call ``fn(item)`` for every item; ``done(outcome)`` as each finishes.

    An item that raises an ``Exception`` is an outcome with its ``error``; it never stops the
    others (``done`` may raise to stop them). Nothing starts when there are no items.

    Args:
        fn: A module-level function (it is pickled by reference to the workers).
        items: Picklable arguments of ``fn``.
        done: Gets each item's :class:`Outcome`.
        workers: Worker processes of the local cluster (None: one per core); 0 runs the items
            here, one after another, without Dask.
        scheduler: Address of a running Dask scheduler instead of a local cluster.

    Raises:
        ConfigError: ``workers`` < 0, or ``workers`` given with ``scheduler``.
        KeyboardInterrupt: Ctrl-C or SIGTERM; the cluster is closed first.
    """
    check_cluster(workers, scheduler)
    pending = iter(items)
    first = list(itertools.islice(pending, 1))
    if not first:
        return
    todo = itertools.chain(first, pending)
    if workers == 0:
        for item in todo:
            done(_here(fn, item))
    else:
        _on_dask(fn, todo, done, workers, scheduler)


def check_cluster(workers: int | None, scheduler: str | None) -> None:
    """Refuse a negative ``workers``, or ``workers`` with a ``scheduler`` address.

    Raises:
        ConfigError: Naming the parameter.
    """
    from mpc_pinn.errors import ConfigError

    if workers is not None and workers < 0:
        raise ConfigError(f"workers must be >= 0, got {workers}")
    if workers is not None and scheduler is not None:
        raise ConfigError("workers sizes a local cluster: it cannot go with a scheduler address")


def _here(fn: Callable[[T], Any], item: T) -> Outcome[T]:
    tic = time.perf_counter()
    try:
        value = fn(item)
    except Exception as err:  # the caller decides: a failed row, or stop
        return Outcome(item, error=err, wall_s=time.perf_counter() - tic)
    return Outcome(item, value, wall_s=time.perf_counter() - tic)


def _timed(fn: Callable[[T], Any], item: T) -> tuple[Any, float]:
    """``fn(item)`` and its wall time (s), measured on the worker."""
    tic = time.perf_counter()
    return fn(item), time.perf_counter() - tic


def _on_dask(
    fn: Callable[[T], Any],
    items: Iterator[T],
    done: Done[T],
    workers: int | None,
    scheduler: str | None,
) -> None:
    """:func:`run_all` on a local cluster (``scheduler`` None) or the scheduler's."""
    import asyncio

    import dask
    from dask.system import CPU_COUNT  # the cores this process may use (affinity, cgroups)
    from distributed import Client, LocalCluster, as_completed

    # Dask's own INFO lines (connections, worker starts) are not the work's progress.
    dask_log = logging.getLogger("distributed")
    level = dask_log.level
    if dask_log.getEffectiveLevel() < logging.WARNING and not log.isEnabledFor(logging.DEBUG):
        dask_log.setLevel(logging.WARNING)
    # For the cluster's whole life, as a nanny reads them each time it (re)starts a worker:
    # non-daemonic workers (a run with learner.mode = "process" starts a child process), and
    # one thread each for the BLAS libraries before they load.
    config = {
        "distributed.worker.daemon": False,
        "distributed.nanny.pre-spawn-environ": {
            **dask.config.get("distributed.nanny.pre-spawn-environ", {}), **WORKER_ENV
        },
    }  # fmt: skip
    # A worker that has loaded torch takes seconds to exit (more on a busy host), beyond the
    # 4 s a nanny waits by default before it kills the worker and warns; once every item is
    # done the workers get this long. An interrupted run keeps the quick default.
    exit_grace_s = 20.0
    package_log = logging.getLogger("mpc_pinn")
    cluster = None
    finished = False
    try:
        with dask.config.set(config):
            if scheduler is None:
                cluster = LocalCluster(
                    n_workers=workers or CPU_COUNT or 1, threads_per_worker=1, processes=True,
                    dashboard_address=None,
                    # No dashboard, and its HTTP routes on a free port: two clusters at once
                    # would otherwise both ask for 8787, and the second warn.
                    scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"},
                )  # fmt: skip
            with Client(cluster if cluster is not None else scheduler) as client:
                # The workers' log records (a run's fallbacks, a learner's refusals) are
                # handled here, by this process's handlers: printed above the progress bar,
                # not written to the terminal by another process across it. Our own workers
                # log at our level (-v reaches them); a shared cluster's keep theirs.
                client.forward_logging(package_log.name)
                if cluster is not None:
                    client.run(package_log.setLevel, package_log.getEffectiveLevel())
                info = client.scheduler_info().get("workers", {})
                slots = max(sum(int(w.get("nthreads", 1)) for w in info.values()), 1)
                owner: dict[Any, T] = {}

                def submit(item: T) -> Any:
                    future = client.submit(_timed, fn, item, pure=False)
                    owner[future.key] = item
                    return future

                window = IN_FLIGHT_PER_WORKER * slots
                futures = as_completed([submit(i) for i in itertools.islice(items, window)])
                for future in futures:
                    done(_outcome(future, owner.pop(future.key)))
                    for nxt in itertools.islice(items, 1):  # the next item, if any is left
                        futures.add(submit(nxt))
                if cluster is None:  # a shared cluster outlives this run: leave it as it was
                    client.unforward_logging(package_log.name)
            finished = True
    finally:
        if cluster is not None:
            if finished:  # the client first, then the workers (given time), then the scheduler
                nannies = list(cluster.workers.values())

                async def close_workers() -> None:
                    await asyncio.gather(*(n.close(timeout=exit_grace_s) for n in nannies))

                cluster.sync(close_workers)
            cluster.close()
        dask_log.setLevel(level)


def _outcome(future: Any, item: T) -> Outcome[T]:
    """A finished future's outcome; an item lost with its worker (or cancelled) is an error."""
    try:
        value, wall = future.result()
    except Exception as err:  # the item raised, or the cluster failed it (a lost worker,
        # KilledWorker, or FutureCancelledError, which is an Exception too)
        return Outcome(item, error=err)
    return Outcome(item, value, wall_s=wall)
