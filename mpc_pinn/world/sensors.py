"""What the vehicle's sensors report: measurements of the true state, not the state itself.

A :class:`Sensor` is told the true state at every physics step (:meth:`Sensor.sample`), decides
whether a sample is due (its rate divides the physics rate), corrupts it as its
:class:`SensorConfig` says and queues it; :meth:`Sensor.read` hands out the samples whose
latency has passed. Three kinds:

* ``"perfect"``: the true state's parts, copied, no noise, no latency (bit for bit what the
  controllers read before sensors existed);
* ``"full"``: noisy position, attitude, velocity and gyro (body rates + bias + noise);
* ``"mocap_imu"``: motion-capture pose (position + attitude) and a gyro; no velocity.

Noise model, per sample (all Gaussian, independent per axis):

* position ``p + n_p``, ``n_p ~ N(0, pos_noise_m²)``;
* attitude ``q ⊗ exp(δ)``, a small body-frame rotation vector ``δ ~ N(0, att_noise²)``;
* velocity ``v + n_v`` (``"full"`` only);
* gyro ``ω + b + n_ω``; the bias ``b`` starts at ``N(0, gyro_bias_rps²)`` per axis and walks
  as a Wiener process, ``Var(b(t) − b(0)) = gyro_bias_walk² · t``;
* with probability ``dropout`` the pose (position, attitude and velocity) of a sample is lost;
  the gyro is always delivered.

Every sample draws the same random numbers whatever is dropped, so that a run's other noise
does not depend on its dropouts.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpc_pinn.errors import ConfigError, InputError, check_event
from mpc_pinn.tables import Word, check_enums
from mpc_pinn.vehicle.state import NX, OMEGA, POS, QUAT, VEL, check_state, quat_exp, quat_mul


class SensorKind(Word):
    """What the vehicle measures (``SensorConfig.kind``)."""

    PERFECT = "perfect"
    """The true state."""
    FULL = "full"
    """Noisy position, attitude, velocity and gyro."""
    MOCAP_IMU = "mocap_imu"
    """Noisy pose from motion capture and a gyro, no velocity."""


#: Fraction of a physics step within which two times count as equal (float time sums drift).
_TIME_TOL = 1e-6


@dataclass(frozen=True)
class SensorConfig:
    """The measurement model (scenario table ``[sensors]``).

    Attributes:
        kind: ``"perfect"`` (the true state), ``"full"`` (noisy position, attitude, velocity,
            gyro) or ``"mocap_imu"`` (noisy pose from motion capture and a gyro, no velocity).
        rate_hz: Sample rate, Hz; None: every physics step. Must divide the physics rate.
        pos_noise_m: Standard deviation of the position noise per axis, m.
        att_noise_deg: Standard deviation per axis of the small random body-frame rotation
            applied to the true attitude, deg.
        vel_noise_mps: Standard deviation of the velocity noise per axis, m/s (``"full"`` only).
        gyro_noise_rps: Standard deviation of the gyro's white noise per axis, rad/s.
        gyro_bias_rps: Standard deviation of each axis's initial gyro bias, rad/s.
        gyro_bias_walk: Intensity of the bias random walk, rad/s/√s: the bias's change over
            t seconds has standard deviation ``gyro_bias_walk · √t``.
        latency_steps: Physics steps between a sample and its availability.
        dropout: Probability that a sample's pose (position, attitude, velocity) is lost, in
            [0, 1); the gyro is always delivered.
    """

    kind: SensorKind = SensorKind.PERFECT
    rate_hz: float | None = None
    pos_noise_m: float = 0.0
    att_noise_deg: float = 0.0
    vel_noise_mps: float = 0.0
    gyro_noise_rps: float = 0.0
    gyro_bias_rps: float = 0.0
    gyro_bias_walk: float = 0.0
    latency_steps: int = 0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        check_enums(self)
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(
                f"SensorConfig.rate_hz must be finite and > 0 Hz (or none), got {self.rate_hz!r}"
            )
        for name in _NOISE_FIELDS:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"SensorConfig.{name} must be finite and >= 0, got {value!r}")
        if not (
            isinstance(self.latency_steps, int)
            and not isinstance(self.latency_steps, bool)
            and self.latency_steps >= 0
        ):
            raise ConfigError(
                f"SensorConfig.latency_steps must be an integer >= 0, got {self.latency_steps!r}"
            )
        if not (math.isfinite(self.dropout) and 0.0 <= self.dropout < 1.0):
            raise ConfigError(f"SensorConfig.dropout must be in [0, 1), got {self.dropout!r}")
        for name in _NOISE_FIELDS:
            value = getattr(self, name)
            if isinstance(value, int | float) and value > 1e100:  # squared by the estimator
                raise ConfigError(f"SensorConfig.{name} must be at most 1e100, got {value!r}")
        if self.kind == "perfect":
            # A perfect sensor with noise is a contradiction; refuse it rather than ignore it.
            for name in (*_NOISE_FIELDS, "latency_steps", "dropout"):
                if getattr(self, name) != 0:
                    raise ConfigError(
                        f"SensorConfig.{name} must be 0 for kind 'perfect' (use kind 'full' or "
                        f"'mocap_imu' for a noisy sensor), got {getattr(self, name)!r}"
                    )
        if self.kind == "mocap_imu" and self.vel_noise_mps != 0:
            raise ConfigError(
                "SensorConfig.vel_noise_mps must be 0 for kind 'mocap_imu' (it measures no "
                f"velocity), got {self.vel_noise_mps!r}"
            )

    @property
    def measures_velocity(self) -> bool:
        """Whether samples carry a velocity."""
        return self.kind != "mocap_imu"


_NOISE_FIELDS = (
    "pos_noise_m",
    "att_noise_deg",
    "vel_noise_mps",
    "gyro_noise_rps",
    "gyro_bias_rps",
    "gyro_bias_walk",
)


def sample_interval_steps(config: SensorConfig, physics_hz: float) -> int:
    """Physics steps between two samples of a sensor with ``config`` at ``physics_hz`` (Hz).

    Raises:
        ConfigError: ``config.rate_hz`` exceeds or does not divide the physics rate.
    """
    if not (math.isfinite(physics_hz) and physics_hz > 0):
        raise ConfigError(f"physics rate must be finite and > 0 Hz, got {physics_hz!r}")
    if config.rate_hz is None:
        return 1
    ratio = physics_hz / config.rate_hz  # inf for a rate below ~1e-308 Hz
    n = round(ratio) if math.isfinite(ratio) else 0
    if n < 1 or abs(ratio - n) > 1e-9 * ratio:
        raise ConfigError(
            f"SensorConfig.rate_hz ({config.rate_hz!r} Hz) must divide the physics rate "
            f"({physics_hz!r} Hz)"
        )
    return n


@dataclass(frozen=True, eq=False)
class Measurement:
    """One sensor sample; a part is None when the sensor does not measure it or lost it.

    Arrays are read-only.

    Attributes:
        t: Sample time (when the state was measured, not when it became available), s.
        pos: Position, world frame, m, (3,).
        quat: Unit quaternion (w, x, y, z), body -> world, (4,).
        vel: Velocity, world frame, m/s, (3,).
        gyro: Body rates as the gyro reads them (rates + bias + noise), rad/s, (3,).
    """

    t: float
    pos: np.ndarray | None
    quat: np.ndarray | None
    vel: np.ndarray | None
    gyro: np.ndarray | None

    def as_vector(self) -> np.ndarray:
        """The sample in the state layout, (13,), NaN where not measured (gyro in the ω slots)."""
        out = np.full(NX, np.nan)
        parts = ((POS, self.pos), (QUAT, self.quat), (VEL, self.vel), (OMEGA, self.gyro))
        for part, value in parts:
            if value is not None:
                out[part] = value
        return out


def _rotate_body(q: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Unit quaternion q ⊗ exp(δ): ``q`` turned by the body-frame rotation vector δ (rad)."""
    out = quat_mul(q, quat_exp(delta))
    return out / math.sqrt(float(out @ out))


class SensorFaultMode(Word):
    """How a sensor fails (``SensorFault.mode``)."""

    MISSING = "missing"
    """Nothing is delivered, not even the gyro (a dead link)."""
    FROZEN = "frozen"
    """Every sample repeats the last one before the fault (a stuck driver)."""


@dataclass(frozen=True)
class SensorFault:
    """From ``at_s`` for ``duration_s`` (s) the sensor fails (``[[events]]`` kind ``"sensor"``).

    ``mode`` ``"missing"``: nothing is delivered, not even the gyro (a dead link); ``"frozen"``:
    every sample due repeats the values of the last one before the fault, stamped with its own
    time (a stuck driver: nothing tells the estimator the values are stale).
    """

    at_s: float
    duration_s: float
    mode: SensorFaultMode = SensorFaultMode.MISSING
    kind: str = "sensor"

    def __post_init__(self) -> None:
        check_event("SensorFault", self.kind, "sensor", self.at_s)
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(
                f"SensorFault.duration_s must be finite and > 0 s, got {self.duration_s!r}"
            )
        check_enums(self)

    def covers(self, t: float) -> bool:
        """Whether a sample at ``t`` (s) falls in the fault."""
        return self.at_s - _TIME_TOL <= t < self.at_s + self.duration_s - _TIME_TOL


def _frozen(a: np.ndarray | None) -> np.ndarray | None:
    if a is not None:
        a.setflags(write=False)
    return a


class Sensor:
    """A sensor sampling the true state on the physics grid (see the module docstring).

    Args:
        config: The measurement model.
        physics_hz: Physics rate, Hz; samples fall on its grid t0 + k / physics_hz.
        faults: Times at which it fails (:class:`SensorFault`).

    Raises:
        ConfigError: ``config.rate_hz`` does not divide ``physics_hz``.
    """

    def __init__(
        self, config: SensorConfig, physics_hz: float, faults: Sequence[SensorFault] = ()
    ) -> None:
        self.config = config
        self.faults = tuple(faults)
        self._last: Measurement | None = None  # the last sample delivered before a fault
        #: Samples lost to faults (missing) and repeated (frozen) this run.
        self.fault_counts = {"missing": 0, "frozen": 0}
        self.physics_hz = float(physics_hz)
        self.interval_steps = sample_interval_steps(config, physics_hz)
        self._rng: np.random.Generator | None = None
        self._t0 = 0.0
        self._last_k = -1
        self._bias = np.zeros(3)
        self._bias_k = 0
        self._queue: deque[tuple[int, Measurement]] = deque()

    @property
    def latency_s(self) -> float:
        """Time between a sample and its availability, s."""
        return self.config.latency_steps / self.physics_hz

    @property
    def gyro_bias(self) -> np.ndarray:
        """The gyro's true bias at the last sample, rad/s, (3,) (for logs and tests only)."""
        return self._bias.copy()

    def reset(self, rng: np.random.Generator, t0: float, x0: np.ndarray) -> None:
        """Start a run at ``t0`` (s) from true state ``x0``: draw the bias, sample ``x0`` at t0.

        Args:
            rng: The generator of all the sensor's noise (kept and drawn from in order).
            t0: Start time, s; the sample grid is t0 + k / physics_hz.
            x0: True state at ``t0``.
        """
        self._rng = rng
        self._t0 = float(t0)
        self._last_k = -1
        self._last = None
        self.fault_counts = {"missing": 0, "frozen": 0}
        self._queue.clear()
        self._bias_k = 0
        if self.config.kind == "perfect":
            self._bias = np.zeros(3)
        else:
            self._bias = self.config.gyro_bias_rps * rng.standard_normal(3)
        self.sample(t0, x0)

    def sample(self, t: float, x_true: np.ndarray) -> None:
        """Take the true state ``x_true`` at physics-step time ``t`` (s); queue a sample if due.

        A time already sampled (the same step twice) is ignored.

        Raises:
            InputError: Before ``reset``, ``t`` is off the physics grid, or ``x_true`` is not a
                valid state.
        """
        k = self._step(t)
        if k <= self._last_k:
            return
        self._last_k = k
        if k % self.interval_steps:
            return
        x = check_state(x_true, "true state")
        m = self._measure(t, k, x)  # drawn whatever a fault does: the noise keeps its stream
        fault = next((f for f in self.faults if f.covers(t)), None)
        if fault is None:
            self._last = m
        elif fault.mode == "missing" or self._last is None:
            self.fault_counts["missing"] += 1
            return
        else:
            self.fault_counts["frozen"] += 1
            m = dataclasses.replace(self._last, t=float(t))
        self._queue.append((k + self.config.latency_steps, m))

    def read(self, t: float) -> list[Measurement]:
        """The samples available at ``t`` (s): sample time + latency <= t; oldest first, once."""
        k = self._step(t, grid=False)
        out = []
        while self._queue and self._queue[0][0] <= k:
            out.append(self._queue.popleft()[1])
        return out

    def _step(self, t: float, grid: bool = True) -> int:
        """Index of physics step ``t``; ``grid``: refuse times off the grid, else round down."""
        if self._rng is None:
            raise InputError("Sensor used before reset")
        steps = (float(t) - self._t0) * self.physics_hz
        k = round(steps)
        if abs(steps - k) <= _TIME_TOL:
            return k
        if grid:
            raise InputError(
                f"sensor sample time {t!r} s is not on the physics grid t0 + k / "
                f"{self.physics_hz:g} Hz (t0 = {self._t0!r} s)"
            )
        return math.floor(steps)

    def _measure(self, t: float, k: int, x: np.ndarray) -> Measurement:
        cfg = self.config
        if cfg.kind == "perfect":
            return Measurement(
                t=float(t),
                pos=_frozen(x[POS].copy()),
                quat=_frozen(x[QUAT].copy()),
                vel=_frozen(x[VEL].copy()),
                gyro=_frozen(x[OMEGA].copy()),
            )
        rng = self._rng
        assert rng is not None  # _step checked
        # A fixed number of draws per sample (15 normals, 1 uniform), whatever is kept.
        z = rng.standard_normal(15)
        lost = rng.random() < cfg.dropout
        elapsed = (k - self._bias_k) / self.physics_hz
        self._bias = self._bias + cfg.gyro_bias_walk * math.sqrt(elapsed) * z[9:12]
        self._bias_k = k
        gyro = x[OMEGA] + self._bias + cfg.gyro_noise_rps * z[6:9]
        if lost:
            return Measurement(t=float(t), pos=None, quat=None, vel=None, gyro=_frozen(gyro))
        pos = x[POS] + cfg.pos_noise_m * z[0:3]
        quat = _rotate_body(x[QUAT], math.radians(cfg.att_noise_deg) * z[3:6])
        vel = x[VEL] + cfg.vel_noise_mps * z[12:15] if cfg.measures_velocity else None
        return Measurement(
            t=float(t), pos=_frozen(pos), quat=_frozen(quat), vel=_frozen(vel), gyro=_frozen(gyro)
        )
