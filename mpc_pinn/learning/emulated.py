"""Emulated background learning: the online learner in line, its networks handed out late."""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.learning.learner import Learner
from mpc_pinn.learning.network import PINN
from mpc_pinn.learning.online import OnlineLearner


class EmulatedLearner(Learner):
    """Trains inside ``push`` but hands networks out as late as a real-time background learner.

    A network that went live (accepted, a fallback, a reset) is handed out ``latency_steps``
    pushes after the push that made it, or, with ``latency_steps = 0``, ``ceil(its update's
    wall time / dt)`` pushes (at least one): the latency a learner running beside the
    controller in real time would have, without the simulator's faster-than-real-time clock
    inflating it (one push per control step).

    Args:
        net: The starting network.
        config: Settings.
    """

    def __init__(self, net: PINN, config: LearnerConfig) -> None:
        self._core = OnlineLearner(net, config)
        self._dt = net.dt
        self._latency = config.latency_steps
        self._pushes = 0
        self._scheduled: deque[tuple[int, PINN]] = deque()
        self._delivered = 0

    def push(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> bool:
        """Offer a sample (training synchronously when a batch is complete)."""
        self._pushes += 1
        taken = self._core.push(x, u, x_next)
        fresh = self._core.poll()
        if fresh is not None:
            took = self._core.publish_s
            delay = self._latency or max(1, math.ceil(took / self._dt))
            self._scheduled.append((self._pushes + delay, fresh))
        return taken

    def poll(self) -> PINN | None:
        """The newest network whose latency has passed (older ones it supersedes are dropped)."""
        due = None
        while self._scheduled and self._scheduled[0][0] <= self._pushes:
            due = self._scheduled.popleft()[1]
        if due is not None:
            self._delivered += 1
        return due

    @property
    def core(self) -> OnlineLearner:
        """The learner that trains (for studies that probe it between steps)."""
        return self._core

    def buffers(self) -> dict[str, int]:
        """The core's, and the networks waiting out their latency."""
        return self._core.buffers() | {"scheduled": len(self._scheduled)}

    def summary(self) -> dict[str, Any]:
        """The learner's counts; ``delivered`` counts the networks handed out."""
        return self._core.summary() | {"delivered": self._delivered}
