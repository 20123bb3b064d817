"""How the plant differs from the controllers' nominal model, and physics beyond the rigid body.

The controllers are told the nominal :class:`~mpc_pinn.vehicle.params.CrazyflieParams`; the
simulated vehicle is built from them with the deviations here:

* :class:`PlantConfig`: mass, inertia and arm factors (:func:`plant_params`), per-motor thrust
  gains with a seeded random spread (:func:`draw_motor_gains`) and a centre-of-mass offset;
* :class:`BatterySag`: a thrust gain falling (or rising) over the run;
* :func:`ground_effect_ratio`: the thrust gain of a rotor near the ground (gym-pybullet-drones'
  ``GND_EFFECT`` model);
* :class:`MassEvent`: the mass changing at a given time (a payload picked up or dropped).

Nothing here imports pybullet; :mod:`mpc_pinn.world.simulator` applies it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpc_pinn.errors import ConfigError, check_event
from mpc_pinn.vehicle.params import CrazyflieParams

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]

#: gym-pybullet-drones' ground-effect coefficient of the Crazyflie (cf2x.urdf ``gnd_eff_coeff``).
GROUND_EFFECT_COEFF = 11.36859
#: Propeller radius of the Crazyflie, m (cf2x.urdf ``prop_radius``).
PROP_RADIUS_M = 2.31348e-2
#: Height below which the ground effect stops growing, m (≈ 0.0378 m).
#:
#: gym-pybullet-drones' ``GND_EFF_H_CLIP = 0.25 r sqrt(15 ω_max² kf C / T_max)`` with
#: T_max = 4 kf ω_max², i.e. 0.25 r sqrt(15 C / 4) whatever the motors.
GROUND_EFFECT_H_CLIP_M = 0.25 * PROP_RADIUS_M * math.sqrt(15.0 * GROUND_EFFECT_COEFF / 4.0)


def _positive(owner: str, name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{owner}.{name} must be finite and > 0, got {value!r}")


def _floats(owner: str, name: str, value: object, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        out = ()
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ConfigError(f"{owner}.{name} must be {n} finite numbers, got {value!r}")
    return out


@dataclass(frozen=True)
class PlantConfig:
    """The simulated vehicle's deviations from the nominal parameters (``[plant]``).

    Attributes:
        mass_factor: Plant mass / nominal mass, -.
        inertia_factor: Plant / nominal principal inertia, per axis (a scalar is taken for all
            three), -.
        arm_factor: Plant / nominal arm length, -.
        motor_gains: Per-motor thrust gain: the actual thrust of motor i is gain_i × the thrust
            its motor model produces, -.
        motor_gain_spread: Each run multiplies each motor's gain by a factor drawn uniformly in
            [1 − s, 1 + s] from the run's seed, -; in [0, 1).
        com_offset_m: Centre of mass minus geometric centre (where the rotor positions are
            given), body frame, m.
    """

    mass_factor: float = 1.0
    inertia_factor: Vec3 = (1.0, 1.0, 1.0)
    arm_factor: float = 1.0
    motor_gains: Vec4 = (1.0, 1.0, 1.0, 1.0)
    motor_gain_spread: float = 0.0
    com_offset_m: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        owner = "PlantConfig"
        _positive(owner, "mass_factor", self.mass_factor)
        _positive(owner, "arm_factor", self.arm_factor)
        inertia: object = self.inertia_factor
        if isinstance(inertia, int | float) and not isinstance(inertia, bool):
            inertia = (inertia,) * 3
        inertia = _floats(owner, "inertia_factor", inertia, 3)
        if not all(v > 0 for v in inertia):
            raise ConfigError(f"{owner}.inertia_factor must be > 0, got {self.inertia_factor!r}")
        gains = _floats(owner, "motor_gains", self.motor_gains, 4)
        if not all(g > 0 for g in gains):
            raise ConfigError(f"{owner}.motor_gains must be > 0, got {self.motor_gains!r}")
        s = self.motor_gain_spread
        if not (math.isfinite(s) and 0 <= s < 1):
            raise ConfigError(f"{owner}.motor_gain_spread must be in [0, 1), got {s!r}")
        com = _floats(owner, "com_offset_m", self.com_offset_m, 3)
        object.__setattr__(self, "inertia_factor", inertia)
        object.__setattr__(self, "motor_gains", gains)
        object.__setattr__(self, "com_offset_m", com)

    @property
    def nominal_motors(self) -> bool:
        """Whether every motor has gain 1 with no spread."""
        return self.motor_gain_spread == 0 and all(g == 1 for g in self.motor_gains)


def plant_params(nominal: CrazyflieParams, config: PlantConfig) -> CrazyflieParams:
    """The plant's rigid body: nominal mass, inertia and arm times the config's factors.

    The motors are those of the nominal vehicle, so the per-motor maximum thrust stays
    ``nominal.max_thrust``: the thrust-to-weight ratio is divided by the mass factor (a plant
    too heavy to hover is refused).

    Raises:
        ConfigError: The factors give impossible parameters.
    """
    try:
        return dataclasses.replace(
            nominal,
            mass=nominal.mass * config.mass_factor,
            inertia=tuple(
                i * k for i, k in zip(nominal.inertia, config.inertia_factor, strict=True)
            ),
            arm=nominal.arm * config.arm_factor,
            thrust_to_weight=nominal.thrust_to_weight / config.mass_factor,
        )
    except ConfigError as err:
        raise ConfigError(
            f"the plant (mass × {config.mass_factor}, inertia × {config.inertia_factor}, "
            f"arm × {config.arm_factor}) is impossible: {err}"
        ) from err


def draw_motor_gains(config: PlantConfig, rng: np.random.Generator) -> np.ndarray:
    """This run's per-motor thrust gains: ``motor_gains`` × U[1 − s, 1 + s] each, shape (4,).

    Draws from ``rng`` only when the spread s is non-zero.
    """
    gains = np.asarray(config.motor_gains, dtype=float)
    s = config.motor_gain_spread
    if s > 0:
        gains = gains * rng.uniform(1.0 - s, 1.0 + s, 4)
    return gains


def ground_effect_ratio(height_m: float | np.ndarray) -> np.ndarray:
    """Thrust with ground effect / thrust without, at rotor height(s) above the ground.

    1 + C (r / (4 h))², with h clipped below at :data:`GROUND_EFFECT_H_CLIP_M` (C, r: the
    Crazyflie's :data:`GROUND_EFFECT_COEFF` and :data:`PROP_RADIUS_M`), as gym-pybullet-drones.

    Args:
        height_m: Rotor height(s) above the ground plane z = 0, m.
    """
    h = np.maximum(np.asarray(height_m, dtype=float), GROUND_EFFECT_H_CLIP_M)
    return 1.0 + GROUND_EFFECT_COEFF * (PROP_RADIUS_M / (4.0 * h)) ** 2


@dataclass(frozen=True)
class GroundEffectConfig:
    """``[ground_effect]``: whether rotors near the ground gain thrust.

    See :func:`ground_effect_ratio`.

    Attributes:
        enabled: Apply the ground effect (while the body's roll and pitch are within ±90°).
    """

    enabled: bool = False


@dataclass(frozen=True)
class BatterySag:
    """``[battery]``: a thrust gain over the run, multiplying every motor's actual thrust.

    gain(t) = gain_start + (gain_end − gain_start) · min(t / duration_s, 1)^shape.

    Attributes:
        gain_start: Gain at t = 0, -.
        gain_end: Gain from t = duration_s on, -.
        duration_s: Time to go from start to end, s.
        shape: Exponent p of the progression (1: linear; > 1: slow at first), -.
    """

    gain_start: float = 1.0
    gain_end: float = 1.0
    duration_s: float = 300.0
    shape: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gain_start", "gain_end", "duration_s", "shape"):
            _positive("BatterySag", name, getattr(self, name))

    @property
    def active(self) -> bool:
        """Whether the gain ever differs from 1."""
        return self.gain_start != 1 or self.gain_end != 1

    def gain(self, t: float) -> float:
        """Thrust gain at time ``t`` (s since the start of the run), -."""
        frac = min(max(t, 0.0) / self.duration_s, 1.0)
        return self.gain_start + (self.gain_end - self.gain_start) * frac**self.shape


@dataclass(frozen=True)
class MassEvent:
    """At ``at_s`` (s) the plant mass becomes ``mass_factor`` × its mass at the start of the run.

    The inertia is kept (a compact payload near the centre of mass). ``kind`` is always
    ``"mass"`` (the ``[[events]]`` key, kept so that a recorded scenario says what it was).
    """

    at_s: float
    mass_factor: float
    kind: str = "mass"

    def __post_init__(self) -> None:
        check_event("MassEvent", self.kind, "mass", self.at_s)
        _positive("MassEvent", "mass_factor", self.mass_factor)


@dataclass(frozen=True)
class MotorFault:
    """From ``at_s`` (s) motor ``motor`` (0-3) gives ``thrust_factor`` × the thrust it gave.

    A damaged propeller or a failing motor driver: the controllers are not told. ``kind`` is
    always ``"motor"`` (the ``[[events]]`` key).
    """

    at_s: float
    motor: int
    thrust_factor: float
    kind: str = "motor"

    def __post_init__(self) -> None:
        check_event("MotorFault", self.kind, "motor", self.at_s)
        if isinstance(self.motor, bool) or self.motor not in range(4):
            raise ConfigError(f"MotorFault.motor must be 0, 1, 2 or 3, got {self.motor!r}")
        if not (math.isfinite(self.thrust_factor) and 0 <= self.thrust_factor <= 1):
            raise ConfigError(
                f"MotorFault.thrust_factor must be in [0, 1], got {self.thrust_factor!r}"
            )


PlantEvent = MassEvent | MotorFault


def sorted_events(events: Sequence[PlantEvent]) -> tuple[PlantEvent, ...]:
    """The events in time order (equal times keep their given order)."""
    return tuple(sorted(events, key=lambda e: e.at_s))
