"""Crazyflie 2.0 ("x" layout) physical parameters and the motor mixing matrix, defined once.

Rotor layout (body frame: x forward, y left, z up), as gym-pybullet-drones' ``cf2x``::

    motor 2 (-x, +y)     motor 3 (+x, +y)
    motor 1 (-x, -y)     motor 0 (+x, -y)

Motor ``i`` sits at ``arm / √2 · ROTOR_SIGNS[i]`` (arms at -45°, -135°, 135°, 45° from body x,
signs used so that hover torques cancel exactly), and produces a reaction yaw torque
``YAW_SIGNS[i] * (km / kf) * F_i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mpc_pinn.errors import ConfigError

#: Yaw reaction torque sign of each motor (same as gym-pybullet-drones' cf2x).
YAW_SIGNS: tuple[float, float, float, float] = (-1.0, 1.0, -1.0, 1.0)
#: Signs of each rotor's body (x, y) position: rotors sit at arm / √2 · (sx, sy, 0).
ROTOR_SIGNS: tuple[tuple[float, float], ...] = ((1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0), (1.0, 1.0))


@dataclass(frozen=True)
class CrazyflieParams:
    """Physical parameters of the Crazyflie 2.0 quadrotor. SI units throughout.

    Attributes:
        mass: Vehicle mass, kg.
        inertia: Principal moments of inertia (Ixx, Iyy, Izz) about the centre of mass, kg·m².
        arm: Distance from the centre of mass to each rotor axis, m.
        kf: Thrust coefficient, N/rpm².
        km: Rotor drag-torque coefficient, N·m/rpm².
        thrust_to_weight: Ratio of the four motors' maximum total thrust to the weight, -.
        gravity: Gravitational acceleration (acting along -z world), m/s².
        collision_radius: Radius of the collision cylinder used by the simulator, m.
        collision_height: Height of the collision cylinder used by the simulator, m.
        motor_tau_s: Time constant of the first-order lag from commanded to actual motor
            thrust, s; 0: the motors respond at once. Controllers whose parameters have a
            non-zero constant predict with motor states (:mod:`mpc_pinn.vehicle.motors`).
        command_delay_s: Time from a controller sending a command to the motors receiving
            it, s (radio link and firmware), a whole number of physics steps; 0: at once.
            Controllers told a delay plan from the state it leads to
            (:mod:`mpc_pinn.control.delay`); the plant's own is ``[sim] command_delay_steps``.

    """

    mass: float = 0.027
    inertia: tuple[float, float, float] = (1.4e-5, 1.4e-5, 2.17e-5)
    arm: float = 0.0397
    kf: float = 3.16e-10
    km: float = 7.94e-12
    thrust_to_weight: float = 2.25
    gravity: float = 9.8
    collision_radius: float = 0.06
    collision_height: float = 0.025
    motor_tau_s: float = 0.0
    command_delay_s: float = 0.0
    _mix: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        positive = {
            "mass": self.mass,
            "arm": self.arm,
            "kf": self.kf,
            "km": self.km,
            "gravity": self.gravity,
            "collision_radius": self.collision_radius,
            "collision_height": self.collision_height,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"CrazyflieParams.{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.motor_tau_s) and self.motor_tau_s >= 0.0):
            raise ConfigError(
                f"CrazyflieParams.motor_tau_s must be finite and >= 0 s, got {self.motor_tau_s!r}"
            )
        if not (math.isfinite(self.command_delay_s) and self.command_delay_s >= 0.0):
            raise ConfigError(
                "CrazyflieParams.command_delay_s must be finite and >= 0 s, got "
                f"{self.command_delay_s!r}"
            )
        if len(self.inertia) != 3 or not all(math.isfinite(i) and i > 0 for i in self.inertia):
            raise ConfigError(
                f"CrazyflieParams.inertia must be three finite values > 0 (kg·m²), "
                f"got {self.inertia!r}"
            )
        if not (math.isfinite(self.thrust_to_weight) and self.thrust_to_weight > 1.0):
            raise ConfigError(
                "CrazyflieParams.thrust_to_weight must be > 1 (the vehicle must be able to "
                f"hover), got {self.thrust_to_weight!r}"
            )
        object.__setattr__(self, "inertia", tuple(float(i) for i in self.inertia))
        object.__setattr__(self, "_mix", _mixing_matrix(self.arm, self.km / self.kf))

    @property
    def weight(self) -> float:
        """Weight m·g, N."""
        return self.mass * self.gravity

    @property
    def hover_thrust(self) -> float:
        """Per-motor thrust that balances gravity, N (about 0.066 N)."""
        return self.weight / 4.0

    @property
    def max_thrust(self) -> float:
        """Per-motor maximum thrust, N (about 0.149 N)."""
        return self.thrust_to_weight * self.weight / 4.0

    @property
    def torque_to_thrust(self) -> float:
        """Yaw reaction torque per newton of thrust, km/kf, m."""
        return self.km / self.kf

    @property
    def inertia_matrix(self) -> np.ndarray:
        """Diagonal inertia matrix J, kg·m², shape (3, 3)."""
        return np.diag(self.inertia)

    @property
    def mixing_matrix(self) -> np.ndarray:
        """Mixing matrix M, ``[T, tau_x, tau_y, tau_z] = M @ F``: thrusts F, T in N, tau in N·m."""
        return self._mix.copy()

    @property
    def rotor_positions(self) -> np.ndarray:
        """Rotor positions in the body frame, m, shape (4, 3)."""
        return _rotor_positions(self.arm)

    def hover_input(self) -> np.ndarray:
        """Thrusts (N) of the hover equilibrium, shape (4,)."""
        return np.full(4, self.hover_thrust)


def _rotor_positions(arm: float) -> np.ndarray:
    signs = np.asarray(ROTOR_SIGNS)
    return np.concatenate([arm / math.sqrt(2.0) * signs, np.zeros((4, 1))], axis=1)


def _mixing_matrix(arm: float, torque_to_thrust: float) -> np.ndarray:
    pos = _rotor_positions(arm)
    x, y = pos[:, 0], pos[:, 1]
    # tau = r x F with F = (0, 0, F_i): tau_x = y_i F_i, tau_y = -x_i F_i.
    mix = np.stack([np.ones(4), y, -x, torque_to_thrust * np.asarray(YAW_SIGNS)])
    mix.setflags(write=False)
    return mix


#: The default vehicle.
CRAZYFLIE = CrazyflieParams()
