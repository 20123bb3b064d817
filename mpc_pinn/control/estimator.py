"""The state estimate every controller flies on, from the sensors' measurements.

The runner calls, each control step at time t::

    x_hat = estimator.update(t, sensor.read(t))   # measurements in, state estimate out
    u = controller.step(t, x_hat)
    estimator.command(t, u)                       # thrusts held until the next command

Two kinds (:class:`EstimatorConfig` ``kind``):

* ``"perfect"``: the newest measurement is the state (with a ``"perfect"`` sensor, the true
  state exactly). A lost pose keeps the last one received.
* ``"kalman"``: :class:`KalmanEstimator`. Position and velocity by a linear Kalman filter on the
  nominal model at the physics step h, shared by the three axes (same model, noise and
  measurement times, so one covariance serves all three)::

      v' = v + (a + d) h,   p' = p + v h + (a + d) h² / 2 = p + (v + v') h / 2
      a  = R(q̂) (0, 0, ΣF / m) − g e3

  with F the motor thrusts the commands imply through the nominal first-order lag (motors start
  at hover thrust), and the optional disturbance d (world, m/s²) a random walk. This is
  continuous-time motion under accelerations held over each physics step, as the simulator
  applies its forces: the known one, the unmodelled white one and d's random walk, whose step
  increments are held over the step too (the process noise :meth:`KalmanEstimator.__init__`
  builds). Transition and process noise then agree that a step's position change is
  ``(v + v') h / 2`` whatever the acceleration, so that no state is moved to explain how the
  plant integrates within a step. (A semi-implicit Euler transition, ``p' = p + v' h``, with
  noise acting within the step blamed a continuous-time plant's ``(v' − v) h / 2`` per step on
  d: d̂ ≈ −0.6 × the acceleration with near noise-free position and velocity.) On the
  package's own plant, one semi-implicit Euler step per physics step (``[sim]
  integrator_substeps = 1``), positions differ from this model by ``a h² / 2`` per step.
  Measured position (and velocity, if the sensor has it) update the filter. Attitude: a
  Mahony-style complementary filter; between gyro samples the rates are predicted by the
  nominal rotational dynamics with the commanded torques, at a gyro sample they are reset to
  gyro − b̂. With ``rate_disturbance`` the rates are instead a Kalman filter per body axis on
  (ω, d_α), ω' = ω + (τ/J − ω×Jω/J + d_α) h, d_α a random walk (an unmodelled torque, a motor
  losing thrust), updated by gyro − b̂; the offset-free MPC holds d̂_α as its angular
  acceleration disturbance.

A controller with a better model than the nominal one (a learned PINN, an observer) may hand
its correction to the filter (:meth:`Estimator.set_model_correction`): an acceleration and an
angular acceleration added to the prediction over the next command's period, so the filter
predicts with the controller's model and a better model gives a better estimate.

Command delay: with a told delay D (``params.command_delay_s``) a command sent at t moves the
predicted motors from t + D on, as the plant's do; a model correction still covers the period
from t, the one the controller computed it for.

Latency: with ``compensate_latency`` a measurement is applied at its sample time and the
estimate predicted forward to the present with the commands sent since (a short command
history is kept); without it a measurement is applied when it arrives, as if it were current.
A lost pose (dropout) only predicts.
"""

from __future__ import annotations

import bisect
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_pinn.control.delay import delay_steps
from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.tables import Word, check_enums
from mpc_pinn.vehicle.motors import physics_step_gain
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import (
    NX,
    OMEGA,
    POS,
    QUAT,
    VEL,
    check_input,
    check_state,
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
)
from mpc_pinn.world.sensors import Measurement, SensorConfig, sample_interval_steps


class EstimatorKind(Word):
    """The state estimator's kind (``EstimatorConfig.kind``)."""

    PERFECT = "perfect"
    """The newest measurement is the state (a ``perfect`` or ``full`` sensor)."""
    KALMAN = "kalman"
    """A Kalman filter on position and velocity, a complementary filter on the attitude."""


#: Floors of the measurement noise sds the filter assumes, m and m/s: a noise-free sensor
#: still gives a well-posed filter (finite gains, invertible innovation covariance).
POS_NOISE_FLOOR_M = 1e-4
VEL_NOISE_FLOOR_MPS = 1e-3
#: Floor of the gyro noise sd the rate filter assumes, rad/s (``rate_disturbance``).
GYRO_NOISE_FLOOR_RPS = 1e-3
#: Fraction of a physics step within which two times count as equal (float time sums drift).
_TIME_TOL = 1e-6


@dataclass(frozen=True)
class EstimatorConfig:
    """The state estimator (scenario table ``[estimator]``).

    Attributes:
        kind: ``"perfect"`` (the newest measurement is the state; needs a sensor of kind
            ``"perfect"`` or ``"full"``) or ``"kalman"``.
        accel_noise: Process noise of the position/velocity filter: the square root of the
            power spectral density of the unmodelled acceleration, taken as white, m/s²/√Hz
            (= m·s^-1.5): alone, it makes the velocity drift by ``accel_noise · √t`` m/s.
        attitude_gain: Complementary-filter gain pulling the attitude towards the measured
            one, 1/s (0: gyro integration only). Times the sample interval it must be <= 1.
        bias_gain: Gyro-bias integral gain, 1/s² (0: no bias estimation). With
            ``attitude_gain`` k_p the attitude error obeys s² + k_p s + bias_gain.
        compensate_latency: Apply each measurement at its sample time and predict forward to
            the present with the commands sent since (else: apply it on arrival).
        disturbance: Augment the position/velocity filter with a disturbance acceleration d
            (world, m/s²) modelled as a random walk.
        disturbance_walk: Intensity of d's random walk, m/s² per √s: d's change over t
            seconds has standard deviation ``disturbance_walk · √t``.
        disturbance_init: Standard deviation of d at the start of the run, m/s².
        rate_disturbance: Filter the body rates with a Kalman filter augmented with an angular
            acceleration d_α (body, rad/s²) modelled as a random walk (an unmodelled torque, a
            motor losing thrust), instead of resetting them to the gyro's.
        rate_noise: Process noise of the rate filter: the square root of the power spectral
            density of the unmodelled angular acceleration, taken as white, rad/s²/√Hz.
        rate_disturbance_walk: Intensity of d_α's random walk, rad/s² per √s (its sd at the
            start of the run is the walk over one second).
    """

    kind: EstimatorKind = EstimatorKind.PERFECT
    accel_noise: float = 0.3
    attitude_gain: float = 5.0
    bias_gain: float = 6.25
    compensate_latency: bool = True
    disturbance: bool = False
    disturbance_walk: float = 0.5
    disturbance_init: float = 1.0
    rate_disturbance: bool = False
    rate_noise: float = 5.0
    rate_disturbance_walk: float = 20.0

    def __post_init__(self) -> None:
        check_enums(self)
        if not (math.isfinite(self.accel_noise) and self.accel_noise > 0):
            raise ConfigError(
                f"EstimatorConfig.accel_noise must be finite and > 0 m/s²/√Hz, "
                f"got {self.accel_noise!r}"
            )
        if not (math.isfinite(self.rate_noise) and 0 < self.rate_noise <= 1e100):
            raise ConfigError(
                f"EstimatorConfig.rate_noise must be finite, > 0 and at most 1e100 rad/s²/√Hz, "
                f"got {self.rate_noise!r}"
            )
        for name in (
            "attitude_gain", "bias_gain", "disturbance_walk", "disturbance_init",
            "rate_disturbance_walk",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"EstimatorConfig.{name} must be finite and >= 0, got {value!r}")
        big = ("accel_noise", "disturbance_walk", "disturbance_init", "rate_disturbance_walk")
        for name in big:
            value = getattr(self, name)
            if value > 1e100:  # squared in the filter's covariances
                raise ConfigError(f"EstimatorConfig.{name} must be at most 1e100, got {value!r}")
        for name in ("compensate_latency", "disturbance", "rate_disturbance"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(
                    f"EstimatorConfig.{name} must be true or false, got {getattr(self, name)!r}"
                )


class Estimator(ABC):
    """Base class of state estimators: measurements and commands in, a state estimate out."""

    @abstractmethod
    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Forget everything before a run that starts at ``t0`` (s) from the known state ``x0``."""

    def command(self, t: float, u: np.ndarray) -> None:
        """Motor thrusts ``u`` (N, (4,)) sent at ``t`` (s), held until the next command."""

    def set_motor_time_constant(self, tau_s: float) -> None:
        """Predict the motors with the time constant ``tau_s`` (s) from now on (identified)."""

    def set_model_correction(self, accel: np.ndarray, alpha: np.ndarray) -> None:
        """What the controller's model adds to the nominal one over the next command's period.

        A learned model (or an observer) knows accelerations the nominal model misses; an
        estimator that predicts may add them to its prediction. Call before :meth:`command`;
        the correction goes with that command (default: ignore it).

        Args:
            accel: Acceleration, world frame, m/s², (3,).
            alpha: Angular acceleration, body frame, rad/s², (3,).
        """

    @abstractmethod
    def update(self, t: float, measurements: list[Measurement]) -> np.ndarray:
        """The state estimate at ``t`` (s), (13,) with a unit quaternion, after ``measurements``.

        Args:
            t: The present, s (a physics-step time, not before the last update).
            measurements: The samples that became available since the last update, oldest
                first (:meth:`mpc_pinn.world.sensors.Sensor.read`).
        """

    @property
    def disturbance(self) -> np.ndarray | None:
        """Estimated disturbance acceleration d̂ (world, m/s², (3,)); None without such states."""
        return None

    @property
    def rate_disturbance(self) -> np.ndarray | None:
        """Estimated angular acceleration d̂_α (body, rad/s², (3,)); None without such states."""
        return None

    @property
    def gyro_bias(self) -> np.ndarray | None:
        """Estimated gyro bias b̂ (rad/s, (3,)); None if the estimator has none."""
        return None

    def summary(self) -> dict[str, float]:
        """Totals over the run so far, for the run summary."""
        return {}


def make_estimator(
    config: EstimatorConfig,
    sensor: SensorConfig,
    params: CrazyflieParams,
    dt: float,
    physics_hz: float,
) -> Estimator:
    """The estimator ``config`` asks for, designed for the sensor ``sensor`` describes.

    Args:
        config: Estimator settings.
        sensor: The sensor's nominal model (kind, rate, noise sds, latency): design knowledge.
        params: Nominal vehicle parameters (mass, inertia, mixer, motor lag ``motor_tau_s``).
        dt: Control period, s; a whole number of physics steps.
        physics_hz: Physics rate, Hz; the filter predicts at its step.

    Raises:
        ConfigError: The settings do not fit together (named field and value).
    """
    interval = sample_interval_steps(sensor, physics_hz)
    ratio = dt * physics_hz
    if not (
        math.isfinite(dt) and dt > 0 and abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1
    ):
        raise ConfigError(
            f"control period dt must be a whole number of physics steps (1 / {physics_hz!r} "
            f"s), got {dt!r}"
        )
    if config.kind == "perfect":
        if not sensor.measures_velocity:
            raise ConfigError(
                f"EstimatorConfig.kind 'perfect' needs a sensor that measures the whole state "
                f"(SensorConfig.kind 'perfect' or 'full'), got SensorConfig.kind {sensor.kind!r}"
            )
        return PerfectEstimator()
    sample_s = interval / physics_hz
    a = config.attitude_gain * sample_s
    if a > 1.0:
        raise ConfigError(
            f"EstimatorConfig.attitude_gain ({config.attitude_gain!r} 1/s) times the sensor's "
            f"sample interval ({sample_s:g} s) must be <= 1"
        )
    # The sampled attitude/bias loop has poles z² − (2 − a − c) z + (1 − a), a = k_p Δt,
    # c = k_i Δt²: stable for 0 < a < 2 and 0 < c < 4 − 2a (Jury); k_i = 0 switches bias off.
    c = config.bias_gain * sample_s**2
    if config.bias_gain > 0 and not (a > 0 and c < 4.0 - 2.0 * a):
        raise ConfigError(
            f"EstimatorConfig.bias_gain ({config.bias_gain!r} 1/s²) needs attitude_gain > 0 and "
            f"bias_gain·Δt² < 4 − 2·attitude_gain·Δt at the sensor's sample interval "
            f"Δt = {sample_s:g} s"
        )
    return KalmanEstimator(config, sensor, params, physics_hz)


class PerfectEstimator(Estimator):
    """The newest measurement is the state; a lost pose keeps the last one received."""

    def __init__(self) -> None:
        self._x = np.zeros(NX)
        self._count = 0
        self._dropouts = 0

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Start from the known state ``x0`` at ``t0`` (s)."""
        self._x = check_state(x0, "initial state").copy()
        self._count = 0
        self._dropouts = 0

    def update(self, t: float, measurements: list[Measurement]) -> np.ndarray:
        """The newest measured parts as the state (13,)."""
        for m in measurements:
            self._count += 1
            if m.pos is None:
                self._dropouts += 1
            parts = ((POS, m.pos), (QUAT, m.quat), (VEL, m.vel), (OMEGA, m.gyro))
            for part, value in parts:
                if value is not None:
                    self._x[part] = value
        return self._x.copy()

    def summary(self) -> dict[str, float]:
        """Measurements used and pose dropouts seen."""
        return {"measurements": float(self._count), "pose_dropouts": float(self._dropouts)}


# ---------------------------------------------------------------------------------------------
# Quaternion helpers on (w, x, y, z) tuples of floats: called every physics step, where numpy's
# per-call overhead on 4-vectors would dominate.
# ---------------------------------------------------------------------------------------------


def _rotmat_col_z(q: np.ndarray) -> np.ndarray:
    """Third column of R(q): the body z axis in the world frame."""
    w, x, y, z = q.tolist()
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return np.array((s * (x * z + w * y), s * (y * z - w * x), 1.0 - s * (x * x + y * y)))


@dataclass
class _Filter:
    """Everything the Kalman estimator carries from one physics step to the next."""

    k: int  # physics step index since reset
    x: np.ndarray  # (n, 3): rows p, v (, d), one column per world axis
    cov: np.ndarray  # (n, n), shared by the three axes
    q: np.ndarray  # (4,) attitude estimate
    w: np.ndarray  # (3,) body-rate estimate, rad/s
    bias: np.ndarray  # (3,) gyro-bias estimate, rad/s
    thrust: np.ndarray  # (4,) motor thrusts, N
    alpha: np.ndarray  # (3,) angular-acceleration disturbance d̂_α, rad/s² (zero without)
    wcov: np.ndarray  # (2, 2) covariance of (ω, d_α), shared by the three body axes

    def copy(self) -> _Filter:
        return _Filter(
            self.k,
            self.x.copy(),
            self.cov.copy(),
            self.q.copy(),
            self.w.copy(),
            self.bias.copy(),
            self.thrust.copy(),
            self.alpha.copy(),
            self.wcov.copy(),
        )


class KalmanEstimator(Estimator):
    """Kalman filter for position/velocity, complementary filter for attitude (module doc).

    Args:
        config: Estimator settings (``kind`` ``"kalman"``).
        sensor: The sensor's nominal model.
        params: Nominal vehicle parameters.
        physics_hz: Physics rate, Hz: the prediction step h = 1 / physics_hz.
    """

    def __init__(
        self,
        config: EstimatorConfig,
        sensor: SensorConfig,
        params: CrazyflieParams,
        physics_hz: float,
    ) -> None:
        self.config = config
        self.sensor = sensor
        self.params = params
        self.physics_hz = float(physics_hz)
        self.h = h = 1.0 / self.physics_hz
        self._sample_s = sample_interval_steps(sensor, physics_hz) * h
        self._latency_steps = sensor.latency_steps
        # A command sent at step k reaches the motors at k + this (the told delay).
        self._delay_steps = delay_steps(params.command_delay_s, h)
        self._motor_gain = physics_step_gain(params.motor_tau_s, h)
        self._mix = params.mixing_matrix
        self._inertia = np.asarray(params.inertia)
        self._f_max = params.max_thrust
        n = 3 if config.disturbance else 2
        # Transition of (p, v, d) per axis and the acceleration input: exact for continuous
        # motion under an acceleration held over the step (zero-order hold).
        self._F = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])[:n, :n]
        self._G = np.array([h * h / 2, h, 0.0])[:n]
        # Process noise per step, held over the step as the known acceleration is: white
        # acceleration of psd σa² (variance σa² / h per step) and d's random-walk increment
        # (variance σd² h), both entering as G does. So the noise, like F and G, keeps
        # p' − p = (v + v') h / 2; noise acting within the step (∫ Φ(s) Qc Φ(s)ᵀ ds) does not,
        # and the filter then blames a plant's other integration on d (module docstring).
        qa = config.accel_noise**2
        qd = config.disturbance_walk**2 if config.disturbance else 0.0  # none without d
        g_acc = np.array([h * h / 2, h, 0.0])
        g_dist = np.array([h * h / 2, h, 1.0])
        self._Q = (qa / h * np.outer(g_acc, g_acc) + qd * h * np.outer(g_dist, g_dist))[:n, :n]
        self._r_pos = max(sensor.pos_noise_m, POS_NOISE_FLOOR_M) ** 2
        self._r_vel = max(sensor.vel_noise_mps, VEL_NOISE_FLOOR_MPS) ** 2
        # The rate filter on (ω, d_α) per body axis, held over the step as above.
        self._rate_states = config.rate_disturbance
        self._Fw = np.array([[1.0, h], [0.0, 1.0]])
        g_w, g_a = np.array([h, 0.0]), np.array([h, 1.0])
        walk = config.rate_disturbance_walk
        self._Qw = config.rate_noise**2 / h * np.outer(g_w, g_w) + walk**2 * h * np.outer(g_a, g_a)
        self._r_gyro = max(sensor.gyro_noise_rps, GYRO_NOISE_FLOOR_RPS) ** 2
        self._wcov0 = np.diag((GYRO_NOISE_FLOOR_RPS**2, walk**2))
        init = [POS_NOISE_FLOOR_M**2, VEL_NOISE_FLOOR_MPS**2, config.disturbance_init**2]
        self._cov0 = np.diag(init[:n])
        self._n = n
        self._t0 = 0.0
        self._filter: _Filter | None = None
        self._present: _Filter | None = None
        self._cmd_k: list[int] = []
        self._cmd_u: list[np.ndarray] = []
        # The controller's model corrections (accel, alpha), each from the step of the command
        # it came with to the next one: the period it was computed for (not delayed).
        self._corr_k: list[int] = []
        self._corr_c: list[tuple[np.ndarray, np.ndarray]] = []
        self._no_correction = (np.zeros(3), np.zeros(3))
        self._next_c = self._no_correction
        self._stats = {
            "measurements": 0.0,
            "pose_dropouts": 0.0,
            "max_pos_innovation_m": 0.0,
            "max_att_innovation_rad": 0.0,
            "stale_measurements": 0.0,
        }
        self._last_values: tuple[Any, ...] = ()
        # A repeat is a stuck sensor only where noise makes repeats impossible; a noise-free
        # sensor repeats itself whenever the vehicle holds still.
        self._check_stale = (
            sensor.kind != "perfect"
            and min(sensor.pos_noise_m, sensor.att_noise_deg, sensor.gyro_noise_rps) > 0
        )

    # -- the interface --------------------------------------------------------------------------

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Start from the known state ``x0`` at ``t0`` (s), motors at hover thrust, no bias."""
        x0 = check_state(x0, "initial state")
        self._t0 = float(t0)
        x = np.zeros((self._n, 3))
        x[0], x[1] = x0[POS], x0[VEL]
        self._filter = _Filter(
            k=0,
            x=x,
            cov=self._cov0.copy(),
            q=x0[QUAT] / np.linalg.norm(x0[QUAT]),
            w=x0[OMEGA].copy(),
            bias=np.zeros(3),
            thrust=self.params.hover_input(),
            alpha=np.zeros(3),
            wcov=self._wcov0.copy(),
        )
        self._present = self._filter.copy()
        # Until the first command (and its delay) the motors are held at hover.
        self._cmd_k = [0]
        self._cmd_u = [self.params.hover_input()]
        self._corr_k = [0]
        self._corr_c = [self._no_correction]
        self._next_c = self._no_correction
        for key in self._stats:
            self._stats[key] = 0.0
        self._last_values = ()

    def command(self, t: float, u: np.ndarray) -> None:
        """Thrusts ``u`` (N) sent at ``t`` (s); clipped to [0, F_max] as the motors do."""
        k_sent = self._step(t)
        k = k_sent + self._delay_steps
        u = np.clip(check_input(u), 0.0, self._f_max)
        if k < self._cmd_k[-1]:
            raise InputError(f"command at t = {t!r} s is older than the previous command")
        correction, self._next_c = self._next_c, self._no_correction
        for ks, vs, k_new, v in ((self._cmd_k, self._cmd_u, k, u),
                                 (self._corr_k, self._corr_c, k_sent, correction)):  # fmt: skip
            if k_new == ks[-1]:
                vs[-1] = v
            else:
                ks.append(k_new)
                vs.append(v)

    def set_motor_time_constant(self, tau_s: float) -> None:
        """Predict the motors with the time constant ``tau_s`` (s) from now on (identified)."""
        self._motor_gain = physics_step_gain(tau_s, self.h)

    def set_model_correction(self, accel: np.ndarray, alpha: np.ndarray) -> None:
        """Add ``accel`` (world, m/s²) and ``alpha`` (body, rad/s²) over the next period.

        The period from the next command's sending to the one after (delay or not).
        """
        accel, alpha = (np.asarray(a, dtype=float) for a in (accel, alpha))
        if accel.shape != (3,) or alpha.shape != (3,):
            raise InputError(
                f"model correction must be two 3-vectors, got shapes {accel.shape}, {alpha.shape}"
            )
        if not (np.all(np.isfinite(accel)) and np.all(np.isfinite(alpha))):
            return  # a model that predicts NaN corrects nothing
        self._next_c = (accel.copy(), alpha.copy())  # kept for re-propagation: not the caller's

    def update(self, t: float, measurements: list[Measurement]) -> np.ndarray:
        """The estimate at ``t`` (s) after applying ``measurements`` (module docstring)."""
        k_now = self._step(t)
        filt, present = self._filter, self._present
        assert filt is not None and present is not None  # _step checked reset
        if k_now < present.k:
            raise InputError(f"estimator update at t = {t!r} s is older than the previous one")
        for m in measurements:
            if self._stale(m):
                continue
            k_m = self._step(m.t)
            if not self.config.compensate_latency:
                k_m += self._latency_steps  # applied on arrival, as if current
            # Never before the filter's step nor after the present (not from a sane sensor).
            self._propagate(filt, min(max(k_m, filt.k), k_now), with_cov=True)
            self._correct(filt, m)
        self._prune_commands(filt.k)
        present = filt.copy()
        self._propagate(present, k_now, with_cov=False)
        self._present = present
        return self._state(present)

    @property
    def disturbance(self) -> np.ndarray | None:
        """d̂ (world, m/s², (3,)) with ``disturbance`` on, else None."""
        if not self.config.disturbance or self._present is None:
            return None
        return self._present.x[2].copy()

    @property
    def rate_disturbance(self) -> np.ndarray | None:
        """d̂_α (body, rad/s², (3,)) with ``rate_disturbance`` on, else None."""
        if not self._rate_states or self._present is None:
            return None
        return self._present.alpha.copy()

    @property
    def gyro_bias(self) -> np.ndarray | None:
        """b̂ (rad/s, (3,))."""
        return None if self._present is None else self._present.bias.copy()

    def summary(self) -> dict[str, float]:
        """Measurements used, pose dropouts seen, largest position and attitude innovations,
        stale measurements refused.
        """  # noqa: D205
        return dict(self._stats)

    def _stale(self, m: Measurement) -> bool:
        """Whether ``m`` repeats the previous measurement value for value (counted if so).

        With noise on the position, attitude and gyro no two real samples are equal: a repeat
        is a stuck sensor, whose values would tell the filter the vehicle stopped where it was
        (the disturbance observer then sees a large force, and flipped a test flight). A stale
        sample is not used: the filter predicts through it as through a lost one. Without such
        noise (a ``perfect`` sensor, a zero noise setting) nothing is refused.
        """
        if not self._check_stale:
            return False
        values = tuple(v for v in (m.pos, m.quat, m.vel, m.gyro) if v is not None)
        same = len(values) == len(self._last_values) and all(
            np.array_equal(a, b) for a, b in zip(values, self._last_values, strict=True)
        )
        self._last_values = values
        if same and values:
            self._stats["stale_measurements"] += 1
        return same and bool(values)

    # -- the filter -----------------------------------------------------------------------------

    def _step(self, t: float) -> int:
        if self._filter is None:
            raise InputError("estimator used before reset")
        steps = (float(t) - self._t0) * self.physics_hz
        k = round(steps)
        if abs(steps - k) > _TIME_TOL:
            raise InputError(
                f"estimator time {t!r} s is not on the physics grid t0 + k / "
                f"{self.physics_hz:g} Hz (t0 = {self._t0!r} s)"
            )
        return k

    def _prune_commands(self, k: int) -> None:
        """Drop the commands that no step from ``k`` on needs (keep the one in force at k)."""
        for ks, vs in ((self._cmd_k, self._cmd_u), (self._corr_k, self._corr_c)):
            i = bisect.bisect_right(ks, k) - 1
            if i > 0:
                del ks[:i]
                del vs[:i]

    def _propagate(self, f: _Filter, k_to: int, with_cov: bool) -> None:
        """Predict ``f`` forward to physics step ``k_to`` with the commands in force."""
        if k_to <= f.k:
            return
        h, gain, p = self.h, self._motor_gain, self.params
        jx, jy, jz = self._inertia.tolist()
        i = bisect.bisect_right(self._cmd_k, f.k) - 1
        j = bisect.bisect_right(self._corr_k, f.k) - 1
        while f.k < k_to:
            while i + 1 < len(self._cmd_k) and self._cmd_k[i + 1] <= f.k:
                i += 1
            while j + 1 < len(self._corr_k) and self._corr_k[j + 1] <= f.k:
                j += 1
            # The plant moves the thrusts towards the command before applying them.
            f.thrust = f.thrust + gain * (self._cmd_u[i] - f.thrust)
            wrench = self._mix @ f.thrust
            accel, alpha = self._corr_c[j]
            acc = _rotmat_col_z(f.q) * (wrench[0] / p.mass) + accel
            acc[2] -= p.gravity
            f.x = self._F @ f.x + np.outer(self._G, acc)
            if with_cov:
                f.cov = self._F @ f.cov @ self._F.T + self._Q
            # Rates by the nominal rotational dynamics, then attitude by the new rates.
            wx, wy, wz = f.w.tolist()
            tx, ty, tz = wrench[1:].tolist()
            ax, ay, az = (alpha + f.alpha).tolist() if self._rate_states else alpha.tolist()
            if with_cov and self._rate_states:
                f.wcov = self._Fw @ f.wcov @ self._Fw.T + self._Qw
            f.w = np.array(
                (
                    wx + h * (tx - (jz - jy) * wy * wz) / jx + h * ax,
                    wy + h * (ty - (jx - jz) * wz * wx) / jy + h * ay,
                    wz + h * (tz - (jy - jx) * wx * wy) / jz + h * az,
                )
            )
            q = quat_mul(f.q, quat_exp(h * f.w))
            f.q = q / math.sqrt(float(q @ q))
            f.k += 1

    def _correct(self, f: _Filter, m: Measurement) -> None:
        """Apply one measurement to ``f`` at its step."""
        cfg, stats = self.config, self._stats
        stats["measurements"] += 1
        if m.pos is None:
            stats["pose_dropouts"] += 1
        else:
            if m.vel is not None:
                z = np.stack((m.pos, m.vel))
                r = np.diag((self._r_pos, self._r_vel))
                rows = 2
            else:
                z = m.pos[None, :]
                r = np.array([[self._r_pos]])
                rows = 1
            hx = f.x[:rows]  # H selects the leading rows (p, then v)
            innovation = z - hx
            dx, dy, dz = innovation[0].tolist()
            stats["max_pos_innovation_m"] = max(
                stats["max_pos_innovation_m"], math.sqrt(dx * dx + dy * dy + dz * dz)
            )
            ph = f.cov[:, :rows]
            s = f.cov[:rows, :rows] + r
            # K = P Hᵀ S⁻¹; S is 1×1 or 2×2
            gain = ph / s[0, 0] if rows == 1 else ph @ np.linalg.inv(s)
            f.x = f.x + gain @ innovation
            # Joseph form keeps the covariance symmetric and positive.
            ikh = np.eye(self._n)
            ikh[:, :rows] -= gain
            f.cov = ikh @ f.cov @ ikh.T + gain @ r @ gain.T
        if m.quat is not None:
            # Body-frame rotation from the estimate to the measurement (Mahony's error).
            e = quat_log(quat_mul(quat_conj(f.q), np.asarray(m.quat, dtype=float)))
            stats["max_att_innovation_rad"] = max(
                stats["max_att_innovation_rad"], float(np.linalg.norm(e))
            )
            q = quat_mul(f.q, quat_exp(cfg.attitude_gain * self._sample_s * e))
            f.q = q / math.sqrt(float(q @ q))
            # A bias b > b̂ makes the estimate run ahead of the truth, e opposes it.
            f.bias = f.bias - cfg.bias_gain * self._sample_s * e
        if m.gyro is None:
            return
        measured = np.asarray(m.gyro, dtype=float) - f.bias
        if not self._rate_states:
            f.w = measured
            return
        # Kalman update of (ω, d_α) per body axis, H = (1, 0); Joseph form as above.
        s = f.wcov[0, 0] + self._r_gyro
        gain = f.wcov[:, 0] / s
        innovation = measured - f.w
        f.w = f.w + gain[0] * innovation
        f.alpha = f.alpha + gain[1] * innovation
        ikh = np.eye(2)
        ikh[:, 0] -= gain
        f.wcov = ikh @ f.wcov @ ikh.T + self._r_gyro * np.outer(gain, gain)

    def _state(self, f: _Filter) -> np.ndarray:
        x = np.empty(NX)
        x[POS], x[VEL] = f.x[0], f.x[1]
        x[QUAT] = f.q
        x[OMEGA] = f.w
        return x
