"""The controller interface every controller (PID now, the MPCs later) satisfies.

A controller is built from the reference trajectory, the vehicle parameters and the control
period; it never builds or sees the simulator. The runner calls, each control step::

    u = controller.step(t, x)            # measured state in, motor thrusts (N) out
    controller.observe(transition)       # the step's measured outcome, for learning / observers

Per-step numbers a controller wants logged come from :meth:`Controller.step_info`, run totals
from :meth:`Controller.summary`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mpc_pinn.params import CrazyflieParams
from mpc_pinn.trajectories import Trajectory


@dataclass(frozen=True)
class Transition:
    """One control step's outcome as the runner saw it.

    Attributes:
        t: Time at the start of the step, s.
        x: Measured state at ``t``.
        u: Thrusts commanded over the step, N.
        x_next: Measured state one control period later.
        external_force: The simulator's true mean disturbance force over the step, world, N.
            Only oracle baselines may read it: a real vehicle has no such measurement.
    """

    t: float
    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    external_force: np.ndarray


class Controller(ABC):
    """Base class of closed-loop controllers.

    Args:
        trajectory: Reference trajectory to track.
        params: Vehicle parameters of the controller's model.
        dt: Control period, s.
    """

    #: Registry name, used by the CLI (``--controller NAME``).
    name: ClassVar[str] = "controller"

    def __init__(self, trajectory: Trajectory, params: CrazyflieParams, dt: float) -> None:
        self.trajectory = trajectory
        self.params = params
        self.dt = dt

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Forget all internal state before a run starting at ``t0`` (s) from ``x0``."""

    @abstractmethod
    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        """Motor thrusts (N, shape (4,), finite, within [0, F_max]) for measured state ``x``."""

    def observe(self, transition: Transition) -> None:
        """Take the outcome of the last step (default: ignore it)."""

    def step_info(self) -> dict[str, float]:
        """Numbers about the last ``step`` to log (same keys every step)."""
        return {}

    def summary(self) -> dict[str, Any]:
        """Totals over the run so far, for the run summary."""
        return {}
