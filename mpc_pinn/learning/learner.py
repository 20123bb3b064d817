"""Online learning from streaming (x, u, x_next) samples, behind one small interface.

Every learner is a :class:`Learner`::

    learner.push(x, u, x_next) -> bool   # offer one measured sample (False: refused)
    learner.poll() -> PINN | None        # a network newly gone live, handed out once
    learner.summary() -> dict            # counts and update times
    learner.close()                      # stop any worker; idempotent

and :func:`make_learner` builds the one a :class:`~mpc_pinn.learning.config.LearnerConfig`
names (:class:`~mpc_pinn.learning.config.Mode`):

* ``sync`` — :class:`~mpc_pinn.learning.online.OnlineLearner` trains inside ``push``;
  deterministic under a seed.
* ``emulated`` — :class:`~mpc_pinn.learning.emulated.EmulatedLearner`: trains inside ``push``
  (between control steps), but hands a network out only as many pushes later as the update took
  wall time, or after a fixed ``latency_steps`` (deterministic).
* ``thread`` — :class:`~mpc_pinn.learning.parallel.ThreadLearner`: the same learner in a worker
  thread.
* ``process`` — :class:`~mpc_pinn.learning.parallel.ProcessLearner`: the same learner in a child
  process.

How the learner learns is :mod:`mpc_pinn.learning.online`'s; this module holds only what every
kind shares: the interface, the factory, the torch thread setting and the sample check.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import torch

from mpc_pinn.learning.config import LearnerConfig, Mode
from mpc_pinn.learning.network import PINN


def set_torch_threads(n: int) -> None:
    """Use ``n`` torch intra-op threads in this process (where learners and PINNs are built).

    A network this small trains fastest on one thread, and on a 2-core machine a second one
    competes with the simulator and the QP; the Python API and notebooks get this too, not only
    the command line.
    """
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def sample_refusal(
    x: np.ndarray, u: np.ndarray, y: np.ndarray, nu: int, config: LearnerConfig
) -> str:
    """Why a sample (x (13,), u (nu,), next state y (13,)) is absurd, or "" if it is not.

    One check for every learner and for ``pinn-online-kf``'s filter, which skips what the
    learner refuses: shapes, finiteness, speed over ``config.max_speed`` (m/s), a position step
    over ``config.max_step_change`` (m), a next quaternion off unit norm.
    """
    if x.shape != (13,) or y.shape != (13,) or u.shape != (nu,):
        return f"bad shapes {x.shape}, {u.shape}, {y.shape}"
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        return "non-finite values"
    if max(np.abs(x[7:10]).max(), np.abs(y[7:10]).max()) > config.max_speed:
        return f"speed over {config.max_speed} m/s"
    if np.abs(y[0:3] - x[0:3]).max() > config.max_step_change:
        return f"position jumped by more than {config.max_step_change} m in one step"
    if abs(np.linalg.norm(y[3:7]) - 1.0) > 1e-3:
        return "next quaternion not of unit norm"
    return ""


class Learner(ABC):
    """What a controller needs of an online learner (see the module docstring)."""

    @abstractmethod
    def push(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> bool:
        """Offer one measured sample: state (13,), thrusts (4,, N), next state (13,)."""

    @abstractmethod
    def poll(self) -> PINN | None:
        """A network that went live since the last poll (the newest, if several), or None.

        Accepted by the gate, or the frozen one after a fallback or a reset.
        """

    @abstractmethod
    def summary(self) -> dict[str, Any]:
        """Counts (samples, refused, updates, accepted, rejected, delivered) and update times."""

    def close(self) -> None:
        """Stop any worker (idempotent)."""

    def buffers(self) -> dict[str, int]:
        """Sizes of what this learner holds in this process, for long-run checks (entries)."""
        return {}

    def __enter__(self) -> Learner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_learner(net: PINN, config: LearnerConfig) -> Learner:
    """The learner ``config.mode`` names, starting from ``net`` (which it never modifies).

    Whichever process trains sets its torch threads (``config.torch_threads``) as it builds
    its :class:`~mpc_pinn.learning.online.OnlineLearner`.
    """
    # Imported here: every kind subclasses Learner, so they import this module.
    from mpc_pinn.learning.emulated import EmulatedLearner
    from mpc_pinn.learning.online import OnlineLearner
    from mpc_pinn.learning.parallel import ProcessLearner, ThreadLearner

    mode = Mode(config.mode)
    if mode is Mode.SYNC:
        return OnlineLearner(net, config)
    if mode is Mode.EMULATED:
        return EmulatedLearner(net, config)
    if mode is Mode.THREAD:
        return ThreadLearner(net, config)
    return ProcessLearner(net, config)
