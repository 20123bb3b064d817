"""A command delay the controllers are told: the commands in flight and what they act over.

A command sent at t_k reaches the motors D later (``[model] command_delay_s``; the plant's own
delay is ``[sim] command_delay_steps``, which may differ). D is a whole number of physics steps
h, ``D = m·dt + r·h`` with m whole control periods and 0 <= r < n (n physics steps a period).
Before the command u_k is sent, the motors will follow, from t_k on::

    u_{k−m−1} for r steps,  then u_{k−m}, …, u_{k−1} for n steps each      (until t_k + D)

so a controller told D plans from the state at t_k + D, predicted over those commands, and
its u_k acts over the first stage of its plan. Over the period [t_k, t_{k+1}) itself the motors
follow u_{k−m−1} for r steps and u_{k−m} for n − r: what an observer or learner must pair with
the step's outcome, not u_k.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np

from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import NX

#: Slack on D / h being a whole number of physics steps (0.0208 s is 5 steps of 1/240 s).
_STEP_TOL = 0.05

#: One stretch of a period: a command and the physics steps it is in force for.
Segment = tuple[np.ndarray, int]


def delay_steps(delay_s: float, h: float) -> int:
    """The delay ``delay_s`` (s) in physics steps of ``h`` (s), to within 5% of a step."""
    if not (math.isfinite(delay_s) and delay_s >= 0.0):
        raise ConfigError(f"command delay must be finite and >= 0 s, got {delay_s!r}")
    steps = delay_s / h
    k = round(steps)
    if abs(steps - k) > _STEP_TOL:
        raise ConfigError(
            f"command delay {delay_s!r} s is not a whole number of physics steps of "
            f"{h:.6g} s ({steps:.4f} steps); use a multiple of {h:.6g} s, e.g. {k * h:.6g} s"
        )
    return k


class CommandDelay:
    """The commands sent that are still in flight, for a told delay (module docstring).

    Args:
        delay_s: The told delay D, s (a whole number of physics steps).
        dt: Control period, s.
        substeps: Physics steps per control period, n.
        initial: The command the motors follow before the first one arrives, N (4,).
    """

    def __init__(self, delay_s: float, dt: float, substeps: int, initial: np.ndarray) -> None:
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ConfigError(f"CommandDelay.substeps must be an integer >= 1, got {substeps!r}")
        self.substeps = substeps
        self.h = dt / substeps
        #: D in physics steps, and as whole periods m and extra steps r.
        self.steps = delay_steps(delay_s, self.h)
        self.periods, self.extra = divmod(self.steps, substeps)
        #: D, s.
        self.delay_s = self.steps * self.h
        # u_{k-m-2} ... u_{k-1} before a step's command is sent, u_{k-m-1} ... u_k after.
        self._sent: deque[np.ndarray] = deque(maxlen=self.periods + 2)
        self._initial = np.asarray(initial, dtype=float).copy()
        self.reset()

    @property
    def active(self) -> bool:
        """Whether there is a delay at all."""
        return self.steps > 0

    def reset(self, initial: np.ndarray | None = None) -> None:
        """Forget the commands sent: the motors follow ``initial`` (default the constructor's)."""
        if initial is not None:
            self._initial = np.asarray(initial, dtype=float).copy()
        self._sent.clear()
        self._sent.extend(self._initial.copy() for _ in range(self.periods + 2))

    def push(self, u: np.ndarray) -> None:
        """The command ``u`` (N, (4,)) was sent at the start of this period."""
        self._sent.append(np.asarray(u, dtype=float).copy())

    def ahead(self) -> list[Segment]:
        """From now to now + D, before this period's command is sent: (command, steps) in order."""
        sent = list(self._sent)
        m, r, n = self.periods, self.extra, self.substeps
        out: list[Segment] = [(sent[-(m + 1)], r)] if r else []
        out += [(u, n) for u in sent[len(sent) - m :]]
        return out

    def acting(self) -> list[Segment]:
        """Over the period just sent (after :meth:`push`): (command, steps) in order."""
        m, r, n = self.periods, self.extra, self.substeps
        current = self._sent[-(m + 1)]
        return [(self._sent[-(m + 2)], r), (current, n - r)] if r else [(current, n)]

    def effective(self) -> np.ndarray:
        """The mean command over the period just sent (exact for a whole-period delay), N."""
        segments = self.acting()
        if len(segments) == 1:
            return segments[0][0]
        return sum(u * steps for u, steps in segments) / self.substeps


class Stretches:
    """The nominal rigid body (and motors) over a stretch of physics steps under one command.

    What a controller told a delay predicts the commands in flight with, where its own model
    does not (a stretch shorter than its period, or a controller without a model).

    Args:
        params: Nominal vehicle parameters (``motor_tau_s`` > 0 adds the motors).
        dt: Control period, s.
        substeps: Physics steps per control period.
    """

    def __init__(self, params: CrazyflieParams, dt: float, substeps: int) -> None:
        self.h = dt / substeps
        self.tau_s = params.motor_tau_s
        self._rigid = dataclasses.replace(params, motor_tau_s=0.0, command_delay_s=0.0)
        self._models: dict[int, NominalModel] = {}
        self._lags: dict[int, MotorLag] = {}

    def set_motor_tau(self, tau_s: float) -> None:
        """Predict the motors with the time constant ``tau_s`` (s) from now on (identified)."""
        if tau_s != self.tau_s:
            self.tau_s = tau_s
            self._lags.clear()

    def lag(self, steps: int) -> MotorLag:
        """The motor lag over ``steps`` physics steps."""
        if steps not in self._lags:
            self._lags[steps] = MotorLag(self.tau_s, steps * self.h, steps)
        return self._lags[steps]

    def step(
        self,
        z: np.ndarray,
        u: np.ndarray,
        steps: int,
        accel: np.ndarray | None = None,
        alpha: np.ndarray | None = None,
    ) -> np.ndarray:
        """``z`` (13, or 17 with the motor thrusts) after ``steps`` physics steps under ``u``.

        ``accel`` (m/s², world) and ``alpha`` (rad/s², body): accelerations held over them.
        """
        if steps not in self._models:
            self._models[steps] = NominalModel(
                self._rigid, steps * self.h, "plant", steps, horizon=1, jit=False
            )
        model = self._models[steps]
        if z.shape[0] == NX:
            return model.step(z, u, accel, alpha)
        lag, f = self.lag(steps), z[NX:]
        return np.concatenate((model.step(z[:NX], lag.mean(f, u), accel, alpha), lag.end(f, u)))
