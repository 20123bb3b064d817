"""Cascaded PID: position -> thrust vector and attitude -> body torques -> motor mixer.

In the spirit of gym-pybullet-drones' ``DSLPIDControl`` (position PID to a desired thrust
vector, desired attitude from its direction, attitude PD on the rotation-matrix error), written
in SI units with gains given as accelerations so they do not depend on mass or inertia, and with
the reference's acceleration and body rates fed forward. The attitude law is the geometric one
of Lee, Leok & McClamroch (2010)::

    a_cmd = a_ref + Kp e_p + Kd e_v + Ki ∫e_p,     f = m (a_cmd + g e3)
    R_d from f/|f| and the reference yaw,          T = f · R e3
    e_R = ½ vee(R_dᵀ R − Rᵀ R_d),   e_ω = ω − Rᵀ R_d ω_d
    τ = J (−K_R e_R − K_ω e_ω) + ω × J ω,         F = clip(M⁻¹ (T, τ), 0, F_max)

Motor lag: with a nominal motor time constant (``params.motor_tau_s > 0``), F = M⁻¹ (T, τ) is
the thrust the motors should *reach*, and the command inverts the nominal first-order lag over
one control period (:class:`~mpc_pinn.vehicle.motors.MotorLag`) from the estimated actual
thrust f̂ (the commands sent run through the same lag,
:class:`~mpc_pinn.control.prediction.MotorEstimate`)::

    u = clip(f̂ + (F − f̂) / α, 0, F_max),          f̂ ← f̂ + α (u − f̂)

so that, were the constant right, the motors would be at F at the end of the period (the
period's mean thrust gets β/α of the step). Inverting for the end rather than the mean leaves
f̂ without overshoot: for the mean, f̂ would ring by 1 − α/β per period (−0.58 at 50 ms).
With τ = 0 the law is the plain one above, unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mpc_pinn.control.controller import Controller, ReferenceWindow
from mpc_pinn.control.delay import CommandDelay, Stretches
from mpc_pinn.control.prediction import MotorEstimate
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import OMEGA, POS, QUAT, VEL, quat_to_rotmat
from mpc_pinn.world.trajectories import Trajectory

Vec3 = tuple[float, float, float]
#: Physics step the motor lag is composed of, s (the plant's 240 Hz; the controller is not told
#: the simulator's rate, and the DESIGN fixes it).
_PHYSICS_DT = 1.0 / 240.0


@dataclass(frozen=True)
class PIDGains:
    """Gains of the cascaded PID, as accelerations (so independent of mass and inertia).

    Attributes:
        kp_pos: Position gain per axis, 1/s² (m/s² per m).
        kd_pos: Velocity gain per axis, 1/s.
        ki_pos: Integral gain per axis, 1/s³.
        integral_limit: Bound on each axis of the position-error integral, m·s.
        kp_att: Attitude gain per body axis, 1/s² (rad/s² per rad).
        kd_att: Body-rate gain per body axis, 1/s.
        max_tilt_deg: Largest tilt of the commanded thrust vector, deg.
        feedforward: Feed the reference's acceleration and body rates forward; without it the
            law is a pure feedback PID like ``DSLPIDControl``.
    """

    kp_pos: Vec3 = (14.0, 14.0, 30.0)
    kd_pos: Vec3 = (6.0, 6.0, 12.0)
    ki_pos: Vec3 = (4.0, 4.0, 8.0)
    integral_limit: Vec3 = (0.5, 0.5, 0.3)
    kp_att: Vec3 = (250.0, 250.0, 100.0)
    kd_att: Vec3 = (25.0, 25.0, 16.0)
    max_tilt_deg: float = 40.0
    feedforward: bool = True

    def __post_init__(self) -> None:
        for name in ("kp_pos", "kd_pos", "ki_pos", "integral_limit", "kp_att", "kd_att"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) and v >= 0 for v in value):
                raise ConfigError(f"PIDGains.{name} must be three finite values >= 0, got {value}")
        if not 0 < self.max_tilt_deg < 90:
            raise ConfigError(f"PIDGains.max_tilt_deg must be in (0, 90), got {self.max_tilt_deg}")


@dataclass(frozen=True)
class PIDSettings:
    """Settings of ``pid``.

    Attributes:
        pid: The gains.
    """

    pid: PIDGains = field(default_factory=PIDGains)


class PIDController(Controller):
    """Cascaded geometric PID (see the module docstring).

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters.
        dt: Control period, s.
        settings: The gains (:class:`PIDSettings`); None: the defaults.
    """

    name: ClassVar[str] = "pid"
    Settings: ClassVar[type] = PIDSettings

    def __init__(
        self,
        trajectory: Trajectory,
        params: CrazyflieParams,
        dt: float,
        settings: PIDSettings | None = None,
    ) -> None:
        super().__init__(trajectory, params, dt, settings)
        self.gains = self.settings.pid
        g = self.gains
        self._kp, self._kd, self._ki = (np.asarray(v) for v in (g.kp_pos, g.kd_pos, g.ki_pos))
        self._ilim = np.asarray(g.integral_limit)
        self._kr, self._kw = np.asarray(g.kp_att), np.asarray(g.kd_att)
        self._inertia = np.asarray(params.inertia)
        self._mix_inv = np.linalg.inv(params.mixing_matrix)
        self._tan_tilt = math.tan(math.radians(g.max_tilt_deg))
        self._integral = np.zeros(3)
        self._saturated = 0
        self._ref = ReferenceWindow(trajectory, params, dt)
        #: The open-loop motor-thrust estimate (None without a nominal motor lag).
        self.motor: MotorEstimate | None = None
        substeps = max(1, round(dt / _PHYSICS_DT))
        if params.motor_tau_s > 0:
            self.motor = MotorEstimate(MotorLag(params.motor_tau_s, dt, substeps), params)
        #: The told command delay's commands in flight (None without one).
        self.delay: CommandDelay | None = None
        self._stretches = Stretches(params, dt, substeps)
        if params.command_delay_s > 0:
            self.delay = CommandDelay(params.command_delay_s, dt, substeps, params.hover_input())

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Zero the integrator (and the motor estimate: hover thrust)."""
        self._integral = np.zeros(3)
        self._saturated = 0
        if self.motor is not None:
            self.motor.reset()
        if self.delay is not None:
            self.delay.reset()

    def set_motor_tau(self, tau_s: float) -> None:
        """Invert (and predict) the motor lag of the time constant ``tau_s`` (s) from now on."""
        if self.motor is not None:
            self.motor.lag = MotorLag(tau_s, self.dt, self.motor.lag.substeps)
            self._stretches.set_motor_tau(tau_s)

    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        """Motor thrusts (N) for state ``x`` at time ``t`` (s).

        Told a command delay D, the law acts on the state at t + D predicted over the commands
        in flight (the nominal model), against the reference then, and inverts the motor lag
        from the motor thrusts predicted for then.
        """
        p = self.params
        f_hat = None if self.motor is None else self.motor.thrust
        if self.delay is not None:
            z = x if f_hat is None else np.concatenate((x, f_hat))
            for u_sent, steps in self.delay.ahead():
                z = self._stretches.step(z, u_sent, steps)
            x, t = z[:13], t + self.delay.delay_s
            f_hat = None if f_hat is None else z[13:]
        flat = self.trajectory.flat(t)
        x_ref = self._ref.window(t, 1)[0][0]
        e_p = x_ref[POS] - x[POS]
        e_v = x_ref[VEL] - x[VEL]
        self._integral = np.clip(self._integral + e_p * self.dt, -self._ilim, self._ilim)
        a_ff = flat.acc[0] if self.gains.feedforward else np.zeros(3)
        a_cmd = a_ff + self._kp * e_p + self._kd * e_v + self._ki * self._integral
        f = p.mass * (a_cmd + np.array([0.0, 0.0, p.gravity]))
        f[2] = max(f[2], 0.1 * p.weight)
        horiz = math.hypot(f[0], f[1])
        if horiz > self._tan_tilt * f[2]:  # keep the commanded tilt below max_tilt_deg
            f[:2] *= self._tan_tilt * f[2] / horiz
        rot = quat_to_rotmat(x[QUAT])
        rot_d = _attitude_from_thrust(f, float(flat.yaw[0]))
        thrust = float(f @ rot[:, 2])
        e_rm = rot_d.T @ rot - rot.T @ rot_d
        e_r = 0.5 * np.array([e_rm[2, 1], e_rm[0, 2], e_rm[1, 0]])
        w = x[OMEGA]
        w_d = x_ref[OMEGA] if self.gains.feedforward else np.zeros(3)
        e_w = w - rot.T @ rot_d @ w_d
        torque = self._inertia * (-self._kr * e_r - self._kw * e_w) + np.cross(w, self._inertia * w)
        u = self._mix_inv @ np.concatenate([[thrust], torque])
        if self.motor is not None and f_hat is not None:
            u = f_hat + (u - f_hat) / self.motor.lag.alpha
        u_clip = np.clip(u, 0.0, p.max_thrust)
        self._saturated += int(np.any(u_clip != u))
        self.sent(u_clip)
        return u_clip

    def sent(self, u: np.ndarray) -> None:
        """The command ``u`` (N) went to the motors this period: the estimates take it.

        Sent by this law, or by the MPC whose fallback it is.
        """
        if self.delay is not None:
            self.delay.push(u)
            if self.motor is not None:
                self.motor.advance_segments(
                    [(v, self._stretches.lag(k)) for v, k in self.delay.acting()]
                )
        elif self.motor is not None:
            self.motor.advance(u)

    def summary(self) -> dict[str, Any]:
        """Steps whose mixer output had to be clipped to [0, F_max]."""
        return {"pid_saturated_steps": self._saturated}


def _attitude_from_thrust(f: np.ndarray, yaw: float) -> np.ndarray:
    """Rotation whose z axis is along ``f`` and whose heading is ``yaw`` (rad)."""
    z_b = f / np.linalg.norm(f)
    y_b = np.cross(z_b, [math.cos(yaw), math.sin(yaw), 0.0])
    y_b /= np.linalg.norm(y_b)
    return np.stack([np.cross(y_b, z_b), y_b, z_b], axis=1)
