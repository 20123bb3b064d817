"""The controller interface every controller satisfies.

A controller is built from the reference trajectory, the vehicle parameters, the control
period and its settings (a frozen dataclass, :attr:`Controller.Settings`); it never builds or
sees the simulator. The runner calls, each control step::

    u = controller.step(t, x_hat)        # state estimate in, motor thrusts (N) out
    controller.observe(transition)       # the step's estimated outcome, for learning / observers

Per-step numbers a controller wants logged come from :meth:`Controller.step_info`, run totals
from :meth:`Controller.summary`. The plant's true states reach only a controller that declares
it needs them (:attr:`Controller.needs_truth`: the oracle), as :attr:`Transition.truth`;
diagnostics that compare a controller's models with the truth are :class:`Probe` objects the
controller offers and the runner feeds.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.world.trajectories import Trajectory, flatness_reference

if TYPE_CHECKING:
    from mpc_pinn.control.estimator import Estimator, EstimatorConfig

#: Reference samples computed at once by :class:`ReferenceWindow` (10 s at 48 Hz).
_CHUNK = 480


@dataclass(frozen=True)
class Truth:
    """What the simulator knows of a step and a real vehicle does not.

    Attributes:
        x: The plant's true state at the step's start (13,).
        x_next: The plant's true state one control period later (13,).
        external_force: The true mean disturbance force over the step, world, N (3,).
    """

    x: np.ndarray
    x_next: np.ndarray
    external_force: np.ndarray


@dataclass(frozen=True)
class Transition:
    """One control step's outcome as the controller sees it.

    Attributes:
        t: Time at the start of the step, s.
        x: Estimated state at ``t`` (the estimator's, as the controller got it).
        u: Thrusts commanded over the step, N.
        x_next: Estimated state one control period later.
        truth: The plant's true states and force, given only to a controller whose
            :attr:`~Controller.needs_truth` is true (None for every other).
    """

    t: float
    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    truth: Truth | None = None


class Probe(Protocol):
    """A diagnostic of a controller's models against the truth, fed by the runner.

    The runner calls :meth:`observe` after each step, before the controller's ``observe``,
    and logs what it returns; the controller itself never sees the truth through it.
    """

    #: The per-step keys :meth:`observe` returns.
    keys: tuple[str, ...]

    def observe(self, transition: Transition, truth: Truth) -> dict[str, float]:
        """Numbers of the step just flown."""
        ...

    def summary(self) -> dict[str, Any]:
        """Totals over the run."""
        ...


class ReferenceWindow:
    """Full-state reference and feed-forward thrusts on the control grid, computed in chunks.

    Evaluating the flatness map has a fixed cost per call that hardly depends on the number of
    samples, so controllers ask for windows of the grid t_k = k·dt and the samples are computed
    ``_CHUNK`` at a time. Times off the grid are evaluated directly.

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters.
        dt: Grid step (control period), s.
    """

    def __init__(self, trajectory: Trajectory, params: CrazyflieParams, dt: float) -> None:
        self.trajectory = trajectory
        self.params = params
        self.dt = dt
        self._start = 0
        self._x = np.empty((0, 13))
        self._u = np.empty((0, 4))

    def window(self, t: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """x_ref (n, 13) and u_ff (n, 4) at t, t + dt, …, t + (n − 1) dt (t in s)."""
        k = round(t / self.dt)
        if abs(k * self.dt - t) > 1e-9 or k < 0:
            times = t + np.arange(n) * self.dt
            return flatness_reference(self.trajectory.flat(times), self.params)
        if k < self._start or k + n > self._start + len(self._x):
            grid = (k + np.arange(max(n, _CHUNK))) * self.dt
            self._x, self._u = flatness_reference(self.trajectory.flat(grid), self.params)
            self._start = k
        i = k - self._start
        return self._x[i : i + n], self._u[i : i + n]


@dataclass(frozen=True)
class NoSettings:
    """A controller without settings."""


class Controller(ABC):
    """Base class of closed-loop controllers.

    Args:
        trajectory: Reference trajectory to track.
        params: Vehicle parameters of the controller's model.
        dt: Control period, s.
        settings: The controller's settings, an instance of :attr:`Settings`; None: defaults.
    """

    #: Registry name, used by the CLI (``--controller NAME``).
    name: ClassVar[str] = "controller"
    #: The settings dataclass (``--set KEY=VALUE`` names its dotted fields).
    Settings: ClassVar[type] = NoSettings
    #: Whether :meth:`observe` is given the plant's true states (``Transition.truth``).
    needs_truth: bool = False

    def __init__(
        self, trajectory: Trajectory, params: CrazyflieParams, dt: float, settings: Any = None
    ) -> None:
        settings = self.checked_settings(settings)
        self.trajectory = trajectory
        self.params = params
        self.dt = dt
        self.settings = settings

    @classmethod
    def checked_settings(cls, settings: Any) -> Any:
        """``settings`` if they are this controller's kind; None: the defaults."""
        if settings is None:
            return cls.Settings()
        if not isinstance(settings, cls.Settings):
            raise ConfigError(
                f"controller {cls.name!r} takes {cls.Settings.__name__} settings, got "
                f"{type(settings).__name__}"
            )
        return settings

    def estimator_config(self, config: EstimatorConfig) -> EstimatorConfig:
        """The estimator this controller flies with, given the scenario's (default: that one).

        A controller whose design includes its estimator (``offset-free``: disturbance states
        in the Kalman filter) returns its own; the runner builds it and hands it over with
        :meth:`attach_estimator`.
        """
        return config

    def attach_estimator(self, estimator: Estimator) -> None:
        """Take the estimator the runner built (default: ignore it; the estimates arrive anyway)."""

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Forget all internal state before a run starting at ``t0`` (s) from ``x0``."""

    @abstractmethod
    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        """Motor thrusts (N, shape (4,), finite, in [0, F_max]) for the estimated state ``x``."""

    def observe(self, transition: Transition) -> None:
        """Take the outcome of the last step (default: ignore it)."""

    def probes(self) -> list[Probe]:
        """Diagnostics against the truth the runner should feed (default: none)."""
        return []

    def provenance(self) -> dict[str, Any]:
        """What the flight's provenance should record of the controller's parts (default: none).

        Called once, when the flight starts (a learned model's checkpoint, for one).
        """
        return {}

    def step_info(self) -> dict[str, float]:
        """Numbers about the last ``step`` to log (same keys every step)."""
        return {}

    def summary(self) -> dict[str, Any]:
        """Totals over the run so far, for the run summary."""
        return {}

    def close(self) -> None:
        """Release what the controller holds (worker processes); called when the run ends."""
