"""Parallel learners: the online learner in a worker thread or a child process.

One loop (:func:`_serve`) runs the :class:`~mpc_pinn.learning.online.OnlineLearner` in the
worker; :class:`_ParallelLearner` is the controller's side of the messages, over two queues
that :class:`ThreadLearner` and :class:`ProcessLearner` supply.
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from abc import abstractmethod
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from mpc_pinn.errors import MpcPinnError
from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.learning.learner import Learner
from mpc_pinn.learning.network import PINN
from mpc_pinn.learning.online import OnlineLearner

log = logging.getLogger(__name__)

#: Seconds a parallel learner may take to start, or to answer a summary request.
WORKER_TIMEOUT_S = 120.0


def _serve(
    core: OnlineLearner,
    get: Callable[[], tuple[Any, ...]],
    drain: Callable[[], list[tuple[Any, ...]]],
    put: Callable[[tuple[Any, ...]], None],
    pack: Callable[[PINN], Any],
) -> None:
    """The worker's loop: take samples, train, send each network that went live back.

    Messages in: ``("samples", [(x, u, y), ...])``, ``("flush",)``, ``("stop",)``; out:
    ``("network", pack(net), summary)``, ``("took", n_samples, None)`` after each round,
    ``("flushed", None, summary)``, ``("stopped", None, summary)``. Everything that arrived
    while an update ran is taken before the next one, which then trains on all of it (one
    merged update), so a worker that falls behind catches up instead of queueing stale batches.
    """
    while True:
        msgs = [get(), *drain()]
        flush = stop = False
        for msg in msgs:
            if msg[0] == "samples":
                for x, u, y in msg[1]:
                    core.add(x, u, y)
            elif msg[0] == "flush":
                flush = True
            elif msg[0] == "stop":
                stop = True
        if core.ready:
            core.update()  # a failed update is counted and undone in update()
        # Whatever went live since the last message: an accepted network, a fallback, a reset.
        if (net := core.poll()) is not None:
            put(("network", pack(net), core.summary()))
        # A sign of life: the samples are taken (the parent tells a hung worker by its silence).
        put(("took", sum(len(m[1]) for m in msgs if m[0] == "samples"), None))
        if flush or stop:
            put(("stopped" if stop else "flushed", None, core.summary()))
        if stop:
            return


class _ParallelLearner(Learner):
    """A learner whose :func:`_serve` loop runs in a worker; ``push`` never waits for training.

    Samples are sent in chunks of ``chunk``; :meth:`poll` takes whatever the worker sent back
    without blocking. :meth:`summary` waits (up to :data:`WORKER_TIMEOUT_S`) until the worker
    has processed every sample sent so far. A worker that has died, or has taken none of the
    samples sent for ``hang_s`` seconds of wall time, is given up on (logged once): learning
    stops, push returns False, and the controller flies on with the last network it applied.
    """

    def __init__(self, net: PINN, chunk: int, hang_s: float) -> None:
        self._template = net
        self._chunk = chunk
        self._hang_s = hang_s
        self._outstanding = 0  # samples sent, not yet reported taken
        self._waiting_since: float | None = None  # when the worker last made progress
        self._hung = False
        self._last_push = time.monotonic()
        self._buffer: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._stats: dict[str, Any] = {}
        self._delivered = 0
        self._closed = False
        self._dead = False  # the worker died: nothing more is sent
        self._lost = 0  # samples not sent because it had
        self._backlog: deque[tuple[Any, ...]] = deque()  # read while waiting, not yet polled

    # Transport: subclasses set ``_inbox`` (to the worker) and ``_outbox`` (back), two queues
    # with ``put``, ``get(timeout=)`` and ``get_nowait``.
    _inbox: Any
    _outbox: Any

    def _send(self, msg: tuple[Any, ...]) -> None:
        self._inbox.put(msg)

    def _get(self, timeout: float | None) -> tuple[Any, ...] | None:
        """The next message back, or None if none came within ``timeout`` (None: don't wait)."""
        try:
            return self._outbox.get(timeout=timeout) if timeout else self._outbox.get_nowait()
        except queue.Empty:
            return None

    @abstractmethod
    def _alive(self) -> bool: ...

    @abstractmethod
    def _unpack(self, payload: Any) -> PINN: ...

    @abstractmethod
    def _stop(self) -> None: ...

    # ------------------------------------------------------------------------------------------
    def push(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> bool:
        """Queue a sample for the worker (checked there); never blocks on training.

        Returns False, without queueing, once the worker has died (logged once; counted as
        ``lost_samples``): the controller flies on with the last network it applied.
        """
        if self._closed:
            raise MpcPinnError("push on a closed learner")
        if self._dead:
            self._lost += 1
            return False
        now = time.monotonic()
        if now - self._last_push > self._hang_s and self._waiting_since is not None:
            self._waiting_since = now  # this process was away (paused, stopped): not the worker
        self._last_push = now
        self._buffer.append((np.asarray(x, float), np.asarray(u, float), np.asarray(x_next, float)))
        if len(self._buffer) >= self._chunk:
            self._read_pending()  # a sign of life may be waiting to be read
            if not self._alive():
                self._give_up(self._death_message())
                return False
            silent = 0.0 if self._waiting_since is None else now - self._waiting_since
            if silent > self._hang_s:
                self._give_up(f"the learner's worker has taken no sample in {silent:.1f} s", True)
                return False
            self._flush_buffer()
        return True

    def _read_pending(self) -> None:
        """Book the messages that have arrived (networks wait for :meth:`poll`)."""
        while (msg := self._get(None)) is not None:
            if msg[0] == "took":
                self._take(msg)
            else:
                self._backlog.append(msg)

    def _give_up(self, why: str, hung: bool = False) -> None:
        """Stop using the worker (logged once): what it holds and what comes is lost."""
        self._dead, self._hung = True, hung
        self._lost += len(self._buffer)
        self._buffer = []
        log.error("%s; learning stops, the controller keeps its network", why)

    def poll(self) -> PINN | None:
        """The newest network the worker has sent since the last poll, without waiting."""
        if self._hung:  # given up on: nothing it sends is flown
            return None
        latest = None
        while self._backlog or (msg := self._get(None)) is not None:
            if self._backlog:
                msg = self._backlog.popleft()
            latest = self._take(msg) or latest
        if latest is None:
            return None
        self._delivered += 1
        return self._unpack(latest)

    def buffers(self) -> dict[str, int]:
        """Samples not yet sent, messages read but not yet polled, samples the worker owes."""
        return {
            "unsent": len(self._buffer), "backlog": len(self._backlog),
            "outstanding": self._outstanding,
        }  # fmt: skip

    def summary(self) -> dict[str, Any]:
        """The worker's counts once it has processed every sample sent (``delivered`` here)."""
        if not self._closed and not self._dead:
            self._flush_buffer()
            self._send(("flush",))
            self._wait_for("flushed")
        extra = {"lost_samples": self._lost} if self._lost else {}
        if self._dead:
            extra["worker"] = "hung" if self._hung else "died"
        return dict(self._stats) | {"delivered": self._delivered} | extra

    def close(self) -> None:
        """Stop the worker after its current update; the last counts stay readable."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._alive() and not self._dead:  # a hung worker is not waited for
                self._send(("stop",))
                self._wait_for("stopped")
        except MpcPinnError as err:
            log.error("%s", err)
        finally:
            self._stop()

    # ------------------------------------------------------------------------------------------
    def _flush_buffer(self) -> None:
        if self._buffer:
            if self._outstanding == 0:
                self._waiting_since = time.monotonic()
            self._outstanding += len(self._buffer)
            self._send(("samples", self._buffer))
            self._buffer = []

    def _take(self, msg: tuple[Any, ...]) -> Any:
        """Book a message from the worker; its network payload, if it carries one."""
        kind, payload, stats = msg
        if kind == "took":
            self._outstanding -= payload
            self._waiting_since = time.monotonic() if self._outstanding > 0 else None
            return None
        self._stats = stats
        return payload if kind == "network" else None

    def _wait_for(self, kind: str, hang: bool = True) -> None:
        """Read messages (keeping networks for :meth:`poll`) until one of ``kind`` arrives.

        With ``hang``, a worker silent for ``hang_s`` is given up on as hung (and this
        returns); else, or in any case after :data:`WORKER_TIMEOUT_S`, an error is raised.
        """
        start = heard = time.monotonic()
        while True:
            msg = self._get(0.2)
            now = time.monotonic()
            if msg is None:
                if not self._alive():
                    raise MpcPinnError(self._death_message())
                if hang and now - heard > self._hang_s:
                    self._give_up(
                        f"the learner's worker has not answered in {now - heard:.1f} s", hung=True
                    )
                    return
                if now - start > WORKER_TIMEOUT_S:
                    raise MpcPinnError(f"the learner did not answer in {WORKER_TIMEOUT_S:g} s")
                continue
            heard = now
            if msg[0] == kind:
                self._stats = msg[2]
                return
            if msg[0] == "took":
                self._take(msg)
            else:
                self._backlog.append(msg)  # a network not yet polled stays for poll

    def _death_message(self) -> str:
        return "the learner's worker died"


class ThreadLearner(_ParallelLearner):
    """The learner in a worker thread of this process (mode ``thread``).

    Torch releases the interpreter lock inside its kernels, but for a network this small most
    of an update is Python and dispatch overhead, so the worker competes with the control loop
    for the lock: prefer :class:`ProcessLearner` on a machine with a core to spare.

    Args:
        net: The starting network (copied: the caller's is never touched).
        config: Settings.
        chunk: Samples per message to the worker.
    """

    def __init__(self, net: PINN, config: LearnerConfig, chunk: int = 5) -> None:
        super().__init__(net, chunk, config.worker_hang_s)
        self._inbox: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._outbox: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        core = OnlineLearner(copy.deepcopy(net), config)
        self._thread = threading.Thread(
            target=_serve,
            args=(core, self._inbox.get, lambda: _drain(self._inbox), self._outbox.put,
                  lambda n: n),
            name="mpc-pinn-learner",
            daemon=True,
        )  # fmt: skip
        self._thread.start()

    def _alive(self) -> bool:
        return self._thread.is_alive()

    def _unpack(self, payload: Any) -> PINN:
        return payload  # a network the worker never touches again

    def _stop(self) -> None:
        # A hung thread cannot be stopped: it is a daemon, left to the interpreter's exit.
        self._thread.join(timeout=0 if self._hung else 10)


def _drain(q: Any) -> list[tuple[Any, ...]]:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def _state_arrays(net: PINN) -> dict[str, np.ndarray]:
    """A network's weights as numpy arrays (pickled by value between processes)."""
    return {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}


def _learner_process(net: PINN, config: LearnerConfig, inbox: Any, outbox: Any) -> None:
    """Child process: announce readiness, then serve (:func:`_serve`).

    Ctrl-C goes to the parent, which stops the child; a child whose parent has gone (killed
    without a chance to stop it) stops by itself.
    """
    import multiprocessing as mp
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = mp.parent_process()

    def get() -> tuple[Any, ...]:
        while True:
            try:
                return inbox.get(timeout=1.0)
            except queue.Empty:
                if parent is not None and not parent.is_alive():
                    return ("stop",)

    core = OnlineLearner(net, config)
    outbox.put(("ready", None, core.summary()))
    _serve(core, get, lambda: _drain(inbox), outbox.put, _state_arrays)


class ProcessLearner(_ParallelLearner):
    """The learner in a child process (mode ``process``): training runs on another core.

    The child is started with ``spawn`` (forking a process that holds PyBullet and torch
    threads is unsafe) and the constructor waits until it has imported torch and built its
    learner, so the flight starts with the learner ready. As with any ``multiprocessing`` use,
    a script that builds one must keep its top-level code under ``if __name__ == "__main__":``.

    Args:
        net: The starting network (copied to the child).
        config: Settings.
        chunk: Samples per message to the child.
    """

    def __init__(self, net: PINN, config: LearnerConfig, chunk: int = 5) -> None:
        import multiprocessing as mp

        super().__init__(net, chunk, config.worker_hang_s)
        ctx = mp.get_context("spawn")
        self._inbox, self._outbox = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(
            target=_learner_process,
            args=(copy.deepcopy(net), config, self._inbox, self._outbox),
            daemon=True,
            name="mpc-pinn-learner",
        )
        self._proc.start()
        try:
            self._wait_for("ready", hang=False)  # imports take their time
        except MpcPinnError:
            self._closed = True
            self._stop()
            raise

    def _alive(self) -> bool:
        return self._proc.is_alive()

    def _unpack(self, payload: Any) -> PINN:
        fresh = copy.deepcopy(self._template)
        fresh.load_state_dict({k: torch.from_numpy(v) for k, v in payload.items()})
        return fresh

    def _stop(self) -> None:
        self._proc.join(timeout=0 if self._hung else 10)
        if self._proc.is_alive():
            # A hung child may not be running at all (stopped): only SIGKILL ends that at once.
            self._proc.kill() if self._hung else self._proc.terminate()
            self._proc.join(timeout=5)
        # Samples a dead child never read must not keep this process from exiting.
        for q in (self._inbox, self._outbox):
            q.cancel_join_thread()
            q.close()

    def _death_message(self) -> str:
        return (
            f"the learner process died (exit code {self._proc.exitcode}); a script that starts "
            "one needs an `if __name__ == '__main__':` guard"
        )
