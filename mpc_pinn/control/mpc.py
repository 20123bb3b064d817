"""MPC controllers: the nominal-model MPC and its disturbance-observer and oracle baselines.

All three share one :class:`~mpc_pinn.control.qp.LTVQP` code path (same QP, weights, horizon); they
differ only in the prediction model and in the external acceleration d added to the affine term
of every stage (``c_k += E d``, see :mod:`mpc_pinn.control.prediction`).

Motor states: when the controller's parameters have a motor time constant
(``params.motor_tau_s > 0``), the prediction model is wrapped in a
:class:`~mpc_pinn.control.prediction.MotorStateModel` (state z = (x, f), f the actual thrusts,
input the commanded thrusts). The controller has no thrust measurement: it keeps an open-loop
estimate f̂ (:class:`~mpc_pinn.control.prediction.MotorEstimate`: the commands it sent run
through its nominal lag, from the nominal hover thrust) and starts every QP
from z_0 = (x_measured, f̂). With τ = 0 nothing of this exists and the controllers compute
exactly what they did without it.

Failure handling, every step: a linearisation with NaN or inf, or with thrusts predicted to do
nothing, is refused (:func:`linearisation_fault`), as are QP numbers OSQP would refuse
(:meth:`~mpc_pinn.control.qp.LTVQP.solve`), and OSQP's status is checked. On a failed solve
(a refused model or QP, any status but "solved", a non-finite solution, or the solve exceeding
its time limit) the controller sends the next input of its last valid plan (shifted by one step
per failure), and once that plan is used up, the feed-forward thrust with a PID correction.
Every fallback is counted; the first of a run is logged, and the runner logs the run's counts
once at its end.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np

from mpc_pinn.control.controller import Controller, ReferenceWindow, Transition
from mpc_pinn.control.estimator import Estimator
from mpc_pinn.control.pid import PIDController
from mpc_pinn.control.prediction import (
    MotorEstimate,
    MotorStateModel,
    NominalModel,
    PredictionModel,
    with_motor_states,
)
from mpc_pinn.control.qp import LTVQP, MPCConfig, QPSolution
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX, VEL
from mpc_pinn.world.trajectories import Trajectory

log = logging.getLogger(__name__)

#: ``step_info()["fallback"]`` values.
FALLBACK_NONE, FALLBACK_SHIFTED, FALLBACK_PID = 0, 1, 2

#: Failure statuses of a step whose linearisation the MPC refused before forming the QP.
STATUS_NONFINITE_MODEL = "non-finite linearisation"
STATUS_SINGULAR_MODEL = "singular model (thrusts without effect)"


def linearisation_fault(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> str | None:
    """Why a model's linearisation must not be planned with, or None if it may.

    Non-finite numbers anywhere, or a first-stage input matrix B_0 of rank below 4 (some
    combination of the four thrusts predicted to do nothing): a QP over such a model is
    solvable, and its plan is the feed-forward thrusts the model cannot correct.

    Args:
        a: A (N, nx, nx).
        b: B (N, nx, 4).
        c: c (N, nx).
    """
    if not (np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(c).all()):
        return STATUS_NONFINITE_MODEL
    sv = np.linalg.svd(b[0], compute_uv=False)
    # The nominal model's smallest singular value (yaw torque) is about 1e-2 of its largest.
    if sv[0] == 0.0 or sv[-1] <= 1e-9 * sv[0]:
        return STATUS_SINGULAR_MODEL
    return None


#: Observer gain L per step of every controller with the disturbance observer (``dob`` and the
#: PINN hybrids alike), chosen by ``mpc-pinn ablation`` on tuning seeds for the noise-free
#: scenarios (docs/previous_learner.md). Noisy measurements need a smaller gain: L·σ_v/dt of
#: velocity noise σ_v passes into the estimate.
DEFAULT_OBSERVER_GAIN = 0.9


@dataclass(frozen=True)
class ObserverConfig:
    """The disturbance observer of ``dob`` and the PINN hybrids.

    Attributes:
        gain: Observer gain L per step, in (0, 1]: d̂ ← (1 − L) d̂ + L a_resid.
    """

    gain: float = DEFAULT_OBSERVER_GAIN

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and 0 < self.gain <= 1):
            raise ConfigError(f"ObserverConfig.gain must be in (0, 1], got {self.gain!r}")


@dataclass(frozen=True)
class MPCSettings:
    """Settings of ``nominal`` and ``oracle``: the MPC's.

    Attributes:
        mpc: The MPC (QP, weights, horizon, solver, model discretisation).
        estimator_model: The state estimator predicts with the MPC's model: each period the
            model's correction to the nominal one (the observer's d̂, a learned network's
            output) is handed to the filter (:meth:`MPCController.model_correction`); false:
            the filter predicts with the nominal model alone.
    """

    mpc: MPCConfig = field(default_factory=MPCConfig)
    estimator_model: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.estimator_model, bool):
            raise ConfigError(
                f"estimator_model must be true or false, got {self.estimator_model!r}"
            )


@dataclass(frozen=True)
class DOBSettings(MPCSettings):
    """Settings of ``dob``: the MPC's and the observer's.

    Attributes:
        observer: The disturbance observer.
    """

    observer: ObserverConfig = field(default_factory=ObserverConfig)


def nominal_model(
    params: CrazyflieParams, dt: float, integrator: str, substeps: int, horizon: int, jit: bool
) -> NominalModel:
    """A shared :class:`NominalModel` (compiling takes a while; runs in one process share it).

    The rigid-body model does not depend on ``params.motor_tau_s`` (the MPC adds motor states
    around it), so parameters differing only in it share one model.
    """
    return _nominal_model(rigid_params(params), dt, integrator, substeps, horizon, jit)


@lru_cache(maxsize=8)
def _nominal_model(
    params: CrazyflieParams, dt: float, integrator: str, substeps: int, horizon: int, jit: bool
) -> NominalModel:
    return NominalModel(params, dt, integrator, substeps, horizon, jit)


def rigid_params(params: CrazyflieParams) -> CrazyflieParams:
    """``params`` without the motor lag (the rigid-body part a 13-state model needs)."""
    return dataclasses.replace(params, motor_tau_s=0.0) if params.motor_tau_s else params


def motor_lag(params: CrazyflieParams, dt: float, substeps: int) -> MotorLag | None:
    """The nominal motor lag over a control period ``dt`` (s) of ``substeps`` physics steps.

    None when ``params.motor_tau_s`` is 0: then the controllers have no motor states.
    """
    if not params.motor_tau_s:
        return None
    return MotorLag(params.motor_tau_s, dt, substeps)


class MPCController(Controller):
    """LTV-MPC with the nominal model (registry name ``nominal``).

    Subclasses change what the MPC assumes by overriding :meth:`disturbance` (an external
    acceleration, m/s², added as ``E d`` to every stage's affine term) and learn from the
    measured outcome in :meth:`observe`; :meth:`predict_transition` is the model's prediction of
    the last step, motor states included, for an observer to compare with the measurement.

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters; ``params.motor_tau_s > 0`` adds motor states.
        dt: Control period, s.
        settings: Settings (:class:`MPCSettings`, or a subclass's); None: the defaults.
        model: Prediction model with 13 states (wrapped with motor states if the parameters
            have a motor lag) or a :class:`MotorStateModel` (used as it is, its lag the
            controller's); default the nominal model of ``settings.mpc.integrator``.
    """

    name: ClassVar[str] = "nominal"
    Settings: ClassVar[type] = MPCSettings

    def __init__(
        self,
        trajectory: Trajectory,
        params: CrazyflieParams,
        dt: float,
        settings: MPCSettings | None = None,
        model: PredictionModel | None = None,
    ) -> None:
        super().__init__(trajectory, params, dt, settings)
        self.config: MPCConfig = self.settings.mpc
        self._model_estimator: Estimator | None = None
        c = self.config
        base = model or nominal_model(params, dt, c.integrator, c.model_substeps, c.horizon, c.jit)
        self.model: PredictionModel = with_motor_states(
            base, motor_lag(params, dt, c.model_substeps)
        )
        if self.model.nx != NX and not isinstance(self.model, MotorStateModel):
            raise ConfigError(
                f"controller {self.name!r}: a prediction model with {self.model.nx} states must "
                f"be a MotorStateModel (13 states, or 13 + {NU} motor thrusts)"
            )
        #: The open-loop motor-thrust estimate (None without motor states).
        self.motor: MotorEstimate | None = None
        pattern = None
        if isinstance(self.model, MotorStateModel):
            self.motor = MotorEstimate(self.model.lag, params)
            pattern = self.model.jacobian_pattern
        self.qp = LTVQP(
            params, c.horizon, c.weights, c.floor_z, c.osqp, nx=self.model.nx, pattern=pattern
        )
        self._fallback_pid = PIDController(trajectory, params, dt)
        self._ref = ReferenceWindow(trajectory, params, dt)
        self._e = np.asarray(self.model.disturbance_matrix)
        self._info = {
            "lin_ms": 0.0, "qp_ms": 0.0, "qp_iter": 0.0, "qp_ok": 1.0, "fallback": 0.0,
        }  # fmt: skip
        self.reset(0.0, np.zeros(NX))

    # -------------------------------------------------------------------------------------------
    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Forget the plan, the warm start and the counters."""
        self._plan_us: np.ndarray | None = None
        self._plan_xs: np.ndarray | None = None
        self._plan_age = 0
        self._u_prev = self.params.hover_input()
        self.qp.forget_warm_start()
        self._fallback_pid.reset(t0, x0)
        if self.motor is not None:
            self.motor.reset()
        self._counts = {
            "fallback_shifted": 0, "fallback_pid": 0, "qp_failures": 0, "qp_inaccurate": 0,
        }  # fmt: skip
        self._fail_status: dict[str, int] = {}
        #: Why the last step's solve failed ("" if it did not).
        self.last_failure = ""

    def disturbance(self) -> np.ndarray:
        """External acceleration d (m/s², world) assumed over the horizon; zero here."""
        return np.zeros(3)

    def model_state(self, x: np.ndarray) -> np.ndarray:
        """The model's state for the state ``x`` (13,) the controller got: x, then f̂ if any."""
        if self.motor is None:
            return x
        return np.concatenate((x, self.motor.thrust))

    def predict_transition(self, transition: Transition) -> np.ndarray:
        """The model's 13-state prediction of ``transition.x_next`` without disturbance.

        From the step's start state, its command and (with motor states) the motor estimate
        at the step's start; the caller adds ``disturbance_matrix[:13] @ d``.
        """
        if self.motor is None:
            return self.model.step(transition.x, transition.u)
        z = np.concatenate((transition.x, self.motor.thrust_at_step))
        return self.model.step(z, transition.u)[:NX]

    def effective_thrust(self, transition: Transition) -> np.ndarray:
        """The thrusts (N) that acted over the step: the command, or the estimated mean thrust.

        With motor states, the mean actual thrust over the step from the motor estimate at its
        start; without, the command itself (the same array).
        """
        if self.motor is None:
            return transition.u
        return self.motor.mean_last(transition.u)

    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        """One real-time iteration: linearise along the shifted plan, solve the QP, act."""
        n = self.config.horizon
        x_ref, u_ff = self._ref.window(t, n + 1)
        tic = time.perf_counter()
        z = self.model_state(x)
        xs_lin, us_lin = self._linearisation_points(z, x_ref, u_ff)
        a, b, c = self.model.linearize(xs_lin, us_lin)
        c = c + self._e @ self.disturbance()
        lin_s = time.perf_counter() - tic
        fault = linearisation_fault(a, b, c)
        if fault is None:
            sol = self.qp.solve(self.qp.parameters(z, a, b, c, x_ref, u_ff[:n], self._u_prev))
        else:
            empty = np.empty((0, self.model.nx)), np.empty((0, NU))
            sol = QPSolution(False, False, fault, -1, 0, 0.0, *empty)
        self._info.update(
            lin_ms=1e3 * lin_s, qp_ms=1e3 * sol.solve_s, qp_iter=sol.iterations, qp_ok=float(sol.ok)
        )
        self.last_failure = "" if sol.ok else sol.status
        if sol.ok:
            self._counts["qp_inaccurate"] += int(sol.inaccurate)
            u = self._accept(sol)
            self._info["fallback"] = FALLBACK_NONE
        else:
            u = self._fallback(t, x, sol)
        self._u_prev = u
        if self.motor is not None:
            self.motor.advance(u)
        if self._model_estimator is not None:
            self._model_estimator.set_model_correction(*self.model_correction(x, u))
        return u

    def attach_estimator(self, estimator: Estimator) -> None:
        """Keep the estimator to hand it the model's correction (``estimator_model``)."""
        self._model_estimator = estimator if self.settings.estimator_model else None

    def model_correction(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What this controller's model adds to the nominal one over the period just planned.

        Args:
            x: The state estimate the step started from, (13,).
            u: The thrusts commanded for the period, N, (4,).

        Returns:
            Acceleration (world, m/s², (3,)) and angular acceleration (body, rad/s², (3,)):
            here the assumed disturbance :meth:`disturbance` and no angular part.
        """
        return self.disturbance(), np.zeros(3)

    def _linearisation_points(
        self, z: np.ndarray, x_ref: np.ndarray, u_ff: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The last plan shifted by one step (z_0 = measured, with f̂); the reference if none.

        Without a plan, the motor states are linearised at the feed-forward thrusts (the
        actual thrusts the reference needs).
        """
        n = self.config.horizon
        if self._plan_xs is None or self._plan_age > 0:
            xs = x_ref[:n].copy()
            us = u_ff[:n].copy()
            if self.motor is not None:
                xs = np.concatenate((xs, us), axis=1)
        else:
            xs = np.empty((n, self.model.nx))
            xs[1:] = self._plan_xs[2:]
            us = np.empty((n, NU))
            us[:-1] = self._plan_us[1:]
            us[-1] = self._plan_us[-1]
        xs[0] = z
        return xs, us

    def _accept(self, sol: QPSolution) -> np.ndarray:
        self._plan_xs, self._plan_us, self._plan_age = sol.xs, sol.us, 0
        # OSQP meets the bounds to its tolerance only; the motors get exactly feasible thrusts.
        return np.clip(sol.us[0], 0.0, self.params.max_thrust)

    def _fallback(self, t: float, x: np.ndarray, sol: QPSolution) -> np.ndarray:
        self._counts["qp_failures"] += 1
        self._fail_status[sol.status] = self._fail_status.get(sol.status, 0) + 1
        self._plan_age += 1
        if self._plan_us is not None and self._plan_age < len(self._plan_us):
            self._counts["fallback_shifted"] += 1
            self._info["fallback"] = FALLBACK_SHIFTED
            self._note(
                f"t = {t:.3f} s: QP {sol.status}; sending step {self._plan_age} of the last plan"
            )
            return np.clip(self._plan_us[self._plan_age], 0.0, self.params.max_thrust)
        self._counts["fallback_pid"] += 1
        self._info["fallback"] = FALLBACK_PID
        self.qp.forget_warm_start()
        self._note(f"t = {t:.3f} s: QP {sol.status} and no valid plan; PID fallback")
        if self.motor is not None and self._fallback_pid.motor is not None:
            self._fallback_pid.motor.set(self.motor.thrust)  # the PID compensates from ours
        return self._fallback_pid.step(t, x)

    def _note(self, message: str) -> None:
        """Log the run's first fallback at INFO (``-v``), later ones at DEBUG.

        The warning a user sees by default is the runner's one line per run with the counts;
        this says when and how the first one happened, for whoever looks closer.
        """
        if self._counts["qp_failures"] == 1:
            log.info("%s (further fallbacks this run are counted, not logged)", message)
        else:
            log.debug("%s", message)

    def step_info(self) -> dict[str, float]:
        """Linearisation and QP times (ms), iterations, success, fallback kind of the last step."""
        return dict(self._info)

    def summary(self) -> dict[str, Any]:
        """Fallback and failure counts over the run."""
        out: dict[str, Any] = dict(self._counts)
        out["fallbacks"] = self._counts["fallback_shifted"] + self._counts["fallback_pid"]
        out["qp_failure_status"] = dict(self._fail_status)
        out["horizon"] = self.config.horizon
        return out


class DOBController(MPCController):
    """The nominal MPC made offset-free by a disturbance observer (registry name ``dob``).

    After each step the observer compares the measured velocity with the model's prediction
    (which already includes the current estimate d̂) and moves d̂ by a fraction ``gain`` of the
    acceleration it implies::

        d̂ ← d̂ + L (v_meas − v_pred) / dt  =  (1 − L) d̂ + L a_resid

    i.e. a first-order low-pass of the residual acceleration a_resid the nominal model failed to
    predict, with time constant −dt / ln(1 − L) (see :data:`DEFAULT_OBSERVER_GAIN`).

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters.
        dt: Control period, s.
        settings: Settings with an ``observer`` (:class:`DOBSettings`); None: the defaults.
        model: Prediction model.
    """

    name: ClassVar[str] = "dob"
    Settings: ClassVar[type] = DOBSettings

    def __init__(
        self,
        trajectory: Trajectory,
        params: CrazyflieParams,
        dt: float,
        settings: DOBSettings | None = None,
        model: PredictionModel | None = None,
    ) -> None:
        self._d_hat = np.zeros(3)
        super().__init__(trajectory, params, dt, settings, model)
        self.gain = self.settings.observer.gain
        self._info["d_hat_x"] = self._info["d_hat_y"] = self._info["d_hat_z"] = 0.0

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Also zero the disturbance estimate."""
        super().reset(t0, x0)
        self._d_hat = np.zeros(3)

    def disturbance(self) -> np.ndarray:
        """The current estimate d̂, m/s²."""
        return self._d_hat

    def observe(self, transition: Transition) -> None:
        """Update d̂ from the measured velocity (the true force is not read)."""
        pred = self.predict_transition(transition) + self._e[:NX] @ self._d_hat
        innovation = transition.x_next[VEL] - pred[VEL]
        self._d_hat = self._d_hat + self.gain * innovation / self.dt
        self._info.update(d_hat_x=self._d_hat[0], d_hat_y=self._d_hat[1], d_hat_z=self._d_hat[2])


class OracleController(MPCController):
    """The nominal MPC told the true disturbance (registry name ``oracle``).

    After each step it reads the plant's true states (only an oracle may) and computes the
    acceleration its own model failed to predict over the step, from the true start state, the
    command and its motor estimate::

        d = (v_true_next − v_model(x_true, u)) / dt

    and holds d over the whole horizon. In the ideal world that is the true external force
    over the mass (drag and any direct force: the model is the plant); where the plant is not
    the model it is everything the model misses (mass and motor errors, ground effect, drag),
    free of sensor noise and lag. In the ideal world that bounds what knowing the disturbance
    is worth to this MPC; where the state is estimated it is no bound: the MPC still flies on
    the estimate, whose filter predicts with the nominal model, and controllers with a better
    estimate (``offset-free``, the hybrids) beat it. Without the true states (a caller other
    than the runner) it falls back to the simulator's true external force over the mass.
    """

    name: ClassVar[str] = "oracle"

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Also forget the last disturbance."""
        super().reset(t0, x0)
        self._accel = np.zeros(3)

    def disturbance(self) -> np.ndarray:
        """The last step's true unmodelled acceleration, m/s²."""
        return self._accel

    def observe(self, transition: Transition) -> None:
        """Read the plant's true states (only an oracle may)."""
        if transition.x_true is None or transition.x_true_next is None:
            self._accel = np.asarray(transition.external_force) / self.params.mass
            return
        truth = dataclasses.replace(transition, x=transition.x_true, x_next=transition.x_true_next)
        missed = transition.x_true_next[VEL] - self.predict_transition(truth)[VEL]
        # E's velocity rows map a held acceleration to the velocity change (dt · I here).
        self._accel = np.linalg.solve(self._e[VEL], missed)
