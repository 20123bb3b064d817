"""The MPC: one controller, composed of a prediction model, disturbance handling and a learner.

Every registered MPC (``nominal``, ``dob``, ``oracle``, ``offset-free``, the ``pinn-*``) is this
class with other parts (:mod:`mpc_pinn.control.parts`): one :class:`~mpc_pinn.control.qp.LTVQP`
code path (same QP, weights, horizon), differing only in the prediction model, the external
acceleration d added to the affine term of every stage (``c_k += E d``, see
:mod:`mpc_pinn.control.prediction`), and what learns from the flight.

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
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np

from mpc_pinn.control.actuator import ActuatorConfig, MotorLagIdentifier
from mpc_pinn.control.controller import Controller, Probe, ReferenceWindow, Transition
from mpc_pinn.control.delay import CommandDelay, Stretches
from mpc_pinn.control.estimator import Estimator, EstimatorConfig
from mpc_pinn.control.parts import (
    DisturbancePart,
    LearnedPart,
    NoDisturbance,
    ObserverConfig,
    OffsetFreeConfig,
)
from mpc_pinn.control.pid import PIDController
from mpc_pinn.control.prediction import (
    MotorEstimate,
    MotorStateModel,
    NominalModel,
    PredictionModel,
    rate_disturbance_matrix,
    with_motor_states,
)
from mpc_pinn.control.qp import LTVQP, MPCConfig, QPSolution
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX, QUAT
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


@dataclass(frozen=True)
class MPCSettings:
    """Settings of ``nominal`` and ``oracle``: the MPC's.

    Attributes:
        mpc: The MPC (QP, weights, horizon, solver, model discretisation).
        estimator_model: The state estimator predicts with the MPC's model: each period the
            model's correction to the nominal one (the observer's d̂, a learned network's
            output) is handed to the filter (:meth:`MPCController.model_correction`); false:
            the filter predicts with the nominal model alone.
        actuator: Identification of the motor time constant in flight (with motor states).
    """

    mpc: MPCConfig = field(default_factory=MPCConfig)
    estimator_model: bool = False
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)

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


@dataclass(frozen=True)
class OffsetFreeSettings(MPCSettings):
    """Settings of ``offset-free``: the MPC's and the disturbance model's.

    Attributes:
        offset_free: The disturbance states of the Kalman filter.
    """

    offset_free: OffsetFreeConfig = field(default_factory=OffsetFreeConfig)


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
    """``params`` without the motor lag and the command delay (what a 13-state model needs)."""
    if not (params.motor_tau_s or params.command_delay_s):
        return params
    return dataclasses.replace(params, motor_tau_s=0.0, command_delay_s=0.0)


def motor_lag(params: CrazyflieParams, dt: float, substeps: int) -> MotorLag | None:
    """The nominal motor lag over a control period ``dt`` (s) of ``substeps`` physics steps.

    None when ``params.motor_tau_s`` is 0: then the controllers have no motor states.
    """
    if not params.motor_tau_s:
        return None
    return MotorLag(params.motor_tau_s, dt, substeps)


class MPCController(Controller):
    """The LTV-MPC, composed of parts (registry name ``nominal`` with the default parts).

    Each step it linearises its prediction model along the last plan shifted by one step,
    adds the disturbance part's d̂ to every stage (``c_k += E d̂``), solves the QP and sends its
    first input (a real-time iteration). After the step the learned part (if any) judges and
    learns, and the disturbance part observes.

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters; ``params.motor_tau_s > 0`` adds motor states.
        dt: Control period, s.
        settings: Settings (:class:`MPCSettings`, or a recipe's subclass); None: the defaults.
        model: Prediction model with 13 states (wrapped with motor states if the parameters
            have a motor lag) or a :class:`MotorStateModel` (used as it is, its lag the
            controller's); default the learned part's model, else the nominal model of
            ``settings.mpc.integrator``.
        disturbance: Disturbance handling (:mod:`mpc_pinn.control.parts`); default none.
        learned: A learned model with its learner and guard (:class:`LearnedPart`), or None.
        name: The controller's name (a registry name; default ``nominal``).
    """

    name: str = "nominal"
    Settings: ClassVar[type] = MPCSettings

    def __init__(
        self,
        trajectory: Trajectory,
        params: CrazyflieParams,
        dt: float,
        settings: MPCSettings | None = None,
        model: PredictionModel | None = None,
        *,
        disturbance: DisturbancePart | None = None,
        learned: LearnedPart | None = None,
        name: str | None = None,
    ) -> None:
        if name is not None:
            self.name = name
        super().__init__(trajectory, params, dt, settings)
        self.config: MPCConfig = self.settings.mpc
        self._model_estimator: Estimator | None = None
        self.learned = learned
        self.disturbance_part = disturbance if disturbance is not None else NoDisturbance()
        self.needs_truth = self.disturbance_part.needs_truth
        c = self.config
        if model is None and learned is not None:
            model = learned.model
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
        #: The motor time constant's identification (None without motor states or if off).
        self.actuator: MotorLagIdentifier | None = None
        if self.motor is not None and self.settings.actuator.identify:
            self.actuator = MotorLagIdentifier(self.settings.actuator, params, dt, c.model_substeps)
        self._estimator: Estimator | None = None
        #: The told command delay's commands in flight (None without one).
        self.delay: CommandDelay | None = None
        self._stretches = Stretches(params, dt, c.model_substeps)
        if params.command_delay_s > 0:
            self.delay = CommandDelay(
                params.command_delay_s, dt, c.model_substeps, params.hover_input()
            )
        self._fallback_pid = PIDController(trajectory, params, dt)
        self._ref = ReferenceWindow(trajectory, params, dt)
        self._e = np.asarray(self.model.disturbance_matrix)
        self._e_rate = rate_disturbance_matrix(self.model)
        self.disturbance_part.bind(self._e, dt, params.mass, self.name, self._e_rate)
        self._info = {
            "lin_ms": 0.0, "qp_ms": 0.0, "qp_iter": 0.0, "qp_ok": 1.0, "fallback": 0.0,
        }  # fmt: skip
        self._info |= self.disturbance_part.info()
        self.reset(0.0, np.zeros(NX))
        if learned is not None:
            learned.bind(self)  # last: a settings error above leaves no learner running

    # -------------------------------------------------------------------------------------------
    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Forget the plan, the warm start, the disturbance estimate and the counters."""
        self._plan_us: np.ndarray | None = None
        self._plan_xs: np.ndarray | None = None
        self._plan_age = 0
        self._u_prev = self.params.hover_input()
        self.qp.forget_warm_start()
        self._fallback_pid.reset(t0, x0)
        if self.motor is not None:
            self.motor.reset()
        if self.delay is not None:
            self.delay.reset()
        if self.actuator is not None:
            self.actuator.reset()
            self._fly_motor_tau(self.params.motor_tau_s)
        self.disturbance_part.reset()
        self._counts = {
            "fallback_shifted": 0, "fallback_pid": 0, "qp_failures": 0, "qp_inaccurate": 0,
        }  # fmt: skip
        self._fail_status: dict[str, int] = {}
        #: Why the last step's solve failed ("" if it did not).
        self.last_failure = ""

    def disturbance(self) -> np.ndarray:
        """External acceleration d (m/s², world) assumed over the horizon: the part's d̂."""
        return self.disturbance_part.estimate()

    def estimator_config(self, config: EstimatorConfig) -> EstimatorConfig:
        """The estimator the disturbance part flies with (the scenario's, or a Kalman filter)."""
        return self.disturbance_part.estimator_config(config)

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
        if self.learned is not None:
            self.learned.before_step(t)
        n = self.config.horizon
        lead = 0.0 if self.delay is None else self.delay.delay_s
        x_ref, u_ff = self._ref.window(t + lead, n + 1)
        tic = time.perf_counter()
        z = self.model_state(x)
        if self.delay is not None:
            z = self.through_delay(z)
        xs_lin, us_lin = self._linearisation_points(z, x_ref, u_ff)
        a, b, c = self.model.linearize(xs_lin, us_lin)
        c = c + self._shift()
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
        if self._info["fallback"] != FALLBACK_PID:  # the PID took its own command
            self._fallback_pid.sent(u)
        acting = u
        if self.delay is not None:
            self.delay.push(u)
            acting = self.delay.effective()
            if self.motor is not None:
                self.motor.advance_segments(
                    [(v, self._stretches.lag(k)) for v, k in self.delay.acting()]
                )
        elif self.motor is not None:
            self.motor.advance(u)
        if self._model_estimator is not None:  # over this period: what acts in it
            self._model_estimator.set_model_correction(*self.model_correction(x, acting))
        if self.learned is not None:
            self.learned.after_step(t, self.last_failure)
        return u

    def through_delay(self, z: np.ndarray) -> np.ndarray:
        """The model state at t + D from ``z`` at t, over the commands in flight.

        Whole periods by the prediction model itself with d̂ (as the QP predicts); a stretch
        of fewer physics steps by the nominal model over those steps with d̂ (the learned
        correction, defined per period, is left out of it).
        """
        assert self.delay is not None
        d, alpha = self.disturbance(), self.disturbance_part.rate_estimate()
        shift = self._shift()
        for u, steps in self.delay.ahead():
            if steps == self.delay.substeps:
                z = self.model.step(z, u) + shift
            else:
                z = self._stretches.step(z, u, steps, d, alpha)
        return z

    def _shift(self) -> np.ndarray:
        """E d̂ + E_α d̂_α: what the assumed disturbance adds to each predicted step (nx,)."""
        return self._e @ self.disturbance() + self._e_rate @ self.disturbance_part.rate_estimate()

    def attach_estimator(self, estimator: Estimator) -> None:
        """Keep the estimator to hand it the model's correction (``estimator_model``).

        And, with the motor lag identified, the motor time constant flown.
        """
        self._estimator = estimator if self.actuator is not None else None
        self._model_estimator = estimator if self.settings.estimator_model else None
        self.disturbance_part.attach(
            estimator, self.settings.estimator_model, learned=self.learned is not None
        )

    def model_correction(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What this controller's model adds to the nominal one over the period just planned.

        Args:
            x: The state estimate the step started from, (13,).
            u: The thrusts commanded for the period, N, (4,).

        Returns:
            Acceleration (world, m/s², (3,)) and angular acceleration (body, rad/s², (3,)): the
            assumed disturbance (where the estimator does not hold it itself), plus the learned
            model's change.
        """
        accel = self.disturbance_part.estimator_share()
        alpha = self.disturbance_part.rate_estimator_share().copy()
        if self.learned is None:
            return accel, alpha
        d_accel, d_alpha = self.learned.correction(x, u)
        return accel + d_accel, alpha + d_alpha

    def observe(self, transition: Transition) -> None:
        """The learned part judges the step, the disturbance part observes it, the learner learns.

        The learner's sample is taken before the disturbance estimate moves (a hybrid learns
        against the d̂ it predicted with).
        """
        if self.delay is not None:  # what acted over the step, not what was sent
            transition = dataclasses.replace(transition, u=self.delay.effective())
        sample = None
        if self.learned is not None:
            self.learned.judge(transition)
            share = None
            if getattr(self.settings, "observer_in_target", False):
                share = self._shift()[:NX]
                share[QUAT] = 0.0  # the target stays a unit quaternion (E_α turns it a little)
            sample = self.learned.sample(transition, share)
        self.disturbance_part.observe(transition, self.predict_transition)
        self._info |= self.disturbance_part.info()
        if self.learned is not None:
            self.learned.learn(sample)
        if self.actuator is not None:  # last: the step above was judged with the old lag
            n = self.config.model_substeps
            acting = self.delay.acting() if self.delay is not None else [(transition.u, n)]
            if self.actuator.observe(transition.x, transition.x_next, acting):
                self._fly_motor_tau(
                    self.actuator.tau_s, self.actuator.thrust[self.actuator.current]
                )

    def _fly_motor_tau(self, tau_s: float, thrust: np.ndarray | None = None) -> None:
        """Predict with the motor time constant ``tau_s`` (s) from now on, motors at ``thrust``.

        The motor states, the motor estimate (and the fallback PID's), the command delay's
        stretches and the estimator's motors all take it.
        """
        assert self.motor is not None and isinstance(self.model, MotorStateModel)
        if tau_s != self.model.lag.tau_s:
            lag = MotorLag(tau_s, self.dt, self.config.model_substeps)
            self.model.set_lag(lag)
            self.motor.lag = lag
            self._fallback_pid.set_motor_tau(tau_s)
            self._stretches.set_motor_tau(tau_s)
            log.info("%s: motor time constant %.1f ms from the body rates", self.name, 1e3 * tau_s)
        if thrust is not None:
            self.motor.set(thrust)
        if self._estimator is not None:
            self._estimator.set_motor_time_constant(tau_s)

    def probes(self) -> list[Probe]:
        """The learned part's diagnostics against the truth, if any."""
        return self.learned.probes() if self.learned is not None else []

    def provenance(self) -> dict[str, Any]:
        """The learned part's record (its checkpoint), if any."""
        return self.learned.provenance() if self.learned is not None else {}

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
        """Linearisation and QP times (ms), iterations, success, fallback kind of the last step.

        Also the disturbance part's and the learned part's numbers.
        """
        info = dict(self._info)
        if self.learned is not None:
            info |= self.learned.step_info()
        return info

    def summary(self) -> dict[str, Any]:
        """Fallback and failure counts over the run, and the learned part's totals."""
        out: dict[str, Any] = dict(self._counts)
        out["fallbacks"] = self._counts["fallback_shifted"] + self._counts["fallback_pid"]
        out["qp_failure_status"] = dict(self._fail_status)
        out["horizon"] = self.config.horizon
        if self.actuator is not None:
            out |= self.actuator.summary()
        if self.learned is not None:
            out |= self.learned.summary()
        return out

    def close(self) -> None:
        """Stop the learner's worker, if any."""
        if self.learned is not None:
            self.learned.close()
