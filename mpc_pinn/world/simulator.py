"""The simulated plant: a Crazyflie 2.0 in PyBullet with wind. The only module importing pybullet.

Each control step holds the commanded motor thrusts for ``substeps`` physics steps. A command
is clipped to [0, F_max] when sent and reaches the motors ``command_delay_steps`` physics steps
later (until then they follow the previous command). At every physics step the simulator, in
this order of computation:

* applies any plant event due (a mass change, :class:`~mpc_pinn.world.plant.MassEvent`, or a
  motor's loss of thrust, :class:`~mpc_pinn.world.plant.MotorFault`);
* moves each motor's thrust towards its command through the first-order lag
  (:func:`~mpc_pinn.vehicle.motors.physics_step_gain`), then limits the change to
  ``thrust_rate_limit`` · h;
* multiplies it by the motor's gain and the battery gain: the *actual* thrust F_i;
* applies F_i along body z at the rotor position relative to the centre of mass
  (``LINK_FRAME``; PyBullet's base frame is the centre-of-mass frame), times the ground-effect
  ratio of the rotor's height if enabled;
* applies the yaw reaction torque ``(km/kf) · Σ ±F_i`` about body z;
* applies the external disturbance force at the centre of mass (world frame): drag from the
  airspeed (wind velocity minus vehicle velocity) and the actual thrusts, plus any direct force.

PyBullet then integrates the rigid body over the physics step h: one semi-implicit Euler step
(velocities, then positions with the new velocities), as the controllers' nominal model
predicts, or ``SimConfig.integrator_substeps`` steps of h / k with the forces and torques of
the physics step held (fixed in the world frame): a plant integrated unlike the controllers'
model, closer to continuous-time motion.

The plant's parameters (:func:`~mpc_pinn.world.plant.plant_params`) are the nominal ones times
the :class:`~mpc_pinn.world.plant.PlantConfig` factors; the controllers never see them.

PyBullet's default linear and angular damping (0.04 each) is switched off unless
``SimConfig.pybullet_damping`` is set: the paper's platform (gym-pybullet-drones) kept it, so
that setting reproduces it as unmodelled physics.

The state crosses the boundary in one place, :func:`state_from_pybullet` /
:func:`pybullet_from_state`: PyBullet's quaternion is (x, y, z, w) and its angular velocity is in
the world frame; the project's is (w, x, y, z) and body rates.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import sys
import tempfile
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.motors import physics_step_gain
from mpc_pinn.vehicle.params import CRAZYFLIE, YAW_SIGNS, CrazyflieParams
from mpc_pinn.vehicle.state import OMEGA, QUAT, check_input, check_state, quat_to_rotmat, tilt_angle
from mpc_pinn.world.plant import (
    BatterySag,
    MassEvent,
    MotorFault,
    PlantConfig,
    draw_motor_gains,
    ground_effect_ratio,
    plant_params,
    sorted_events,
)

log = logging.getLogger(__name__)

#: The pybullet module, imported when the first simulator is built (:func:`_import_pybullet`).
pb: Any = None

_PYBULLET_DEFAULT_DAMPING = 0.04
_PYBULLET_SPEED_CAP = 99.9
# An event at at_s fires at the first physics step starting at t >= at_s - this: the clock sums
# 1/240 s steps and reaches 1.0 s as 0.99999999999999 s.
_EVENT_SLACK_S = 1e-9
#: Most rigid-body integration steps per physics step (``SimConfig.integrator_substeps``): 64
#: at 240 Hz is a 15 kHz integrator; its gap to the nominal model is within 2% of 32's.
MAX_INTEGRATOR_SUBSTEPS = 64


class WindVelocity(Protocol):
    """A wind field: world wind velocity (m/s) at time t (s); see :mod:`mpc_pinn.world.wind`."""

    def reset(self, rng: np.random.Generator) -> None:
        """Re-seed."""

    def velocity(self, t: float) -> np.ndarray:
        """Wind velocity, world frame, m/s, shape (3,)."""


class DragLaw(Protocol):
    """Turns airspeed into force; see :class:`mpc_pinn.world.forces.LinearDrag`, ``RotorDrag``."""

    def force(
        self, rotation: np.ndarray, airspeed_world: np.ndarray, thrusts: np.ndarray
    ) -> np.ndarray:
        """Drag force, world frame, N, from body->world rotation, airspeed (m/s) and thrusts (N)."""


class ForceDisturbance(Protocol):
    """A direct random force; see :class:`mpc_pinn.world.forces.GaussianForce`."""

    def reset(self, rng: np.random.Generator) -> None:
        """Re-seed."""

    def force(self, t: float) -> np.ndarray:
        """Force, world frame, N, shape (3,)."""


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings.

    Attributes:
        physics_hz: Physics rate, Hz (PyBullet's fixed time step is its inverse).
        control_hz: Control rate, Hz; ``physics_hz / control_hz`` must be an integer.
        motor_tau_s: Time constant of the plant's first-order motor lag, s; 0 disables the
            lag (the controllers are told ``CrazyflieParams.motor_tau_s``, which may differ).
        pybullet_damping: Keep PyBullet's default 0.04 linear and angular damping.
        max_tilt_deg: Tilt of body z from world z beyond which the run counts as crashed, deg.
        floor_z: Height below which the vehicle counts as crashed, m.
        gui: Open PyBullet's GUI instead of the headless DIRECT mode.
        thrust_rate_limit: Largest change of each motor's thrust, N/s (None: no limit).
        command_delay_steps: Physics steps from sending a command to the motors receiving it.
        realtime: Emulate a controller that runs against the wall clock: each QP capped at a
            wall-time limit and a learner's networks delivered as late as their training took
            wall time (:data:`~mpc_pinn.experiments.registry.REALTIME`). Such a flight depends
            on the host's speed and load; false (the default) keeps every deadline in simulated
            terms, so a run gives the same digits on any machine.
        integrator_substeps: Rigid-body integration steps per physics step (PyBullet's
            ``numSubSteps``), in [1, 64]. 1 (the default) is one semi-implicit Euler step per
            physics step, exactly what the controllers' nominal model predicts; k > 1
            integrates the rigid body k times finer, close to continuous-time motion, while
            motor lag, forces, wind and sensing stay on the physics grid (the forces and
            torques, fixed in the world frame when applied, are held over the k integration
            steps). A plant integrated unlike the controllers' model shows estimator and model
            errors that the exactly matching one hides.
    """

    physics_hz: float = 240.0
    control_hz: float = 48.0
    motor_tau_s: float = 0.0
    pybullet_damping: bool = False
    max_tilt_deg: float = 90.0
    floor_z: float = 0.0
    gui: bool = False
    thrust_rate_limit: float | None = None
    command_delay_steps: int = 0
    realtime: bool = False
    integrator_substeps: int = 1
    substeps: int = field(init=False)

    def __post_init__(self) -> None:
        for name in ("physics_hz", "control_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"SimConfig.{name} must be finite and > 0 Hz, got {value!r}")
        ratio = self.physics_hz / self.control_hz
        # 10⁴: a 480 kHz physics at 48 Hz control; at 1e30 Hz a run would never end its first
        # control step, and round(inf) overflows.
        if not math.isfinite(ratio) or ratio > 10_000:
            raise ConfigError(
                f"SimConfig.physics_hz ({self.physics_hz}) must be at most 10000 × control_hz "
                f"({self.control_hz})"
            )
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(
                f"SimConfig.physics_hz ({self.physics_hz}) must be an integer multiple of "
                f"control_hz ({self.control_hz}); the ratio is {ratio:.6g}"
            )
        if not (math.isfinite(self.motor_tau_s) and self.motor_tau_s >= 0):
            raise ConfigError(f"SimConfig.motor_tau_s must be >= 0 s, got {self.motor_tau_s!r}")
        if not 0 < self.max_tilt_deg <= 180:
            raise ConfigError(
                f"SimConfig.max_tilt_deg must be in (0, 180], got {self.max_tilt_deg}"
            )
        rate = self.thrust_rate_limit
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ConfigError(
                f"SimConfig.thrust_rate_limit must be finite and > 0 N/s (or None), got {rate!r}"
            )
        delay = self.command_delay_steps
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ConfigError(
                f"SimConfig.command_delay_steps must be an integer >= 0, got {delay!r}"
            )
        if not isinstance(self.realtime, bool):
            raise ConfigError(f"SimConfig.realtime must be true or false, got {self.realtime!r}")
        k = self.integrator_substeps
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_INTEGRATOR_SUBSTEPS:
            raise ConfigError(
                f"SimConfig.integrator_substeps must be an integer in [1, "
                f"{MAX_INTEGRATOR_SUBSTEPS}], got {k!r}"
            )
        object.__setattr__(self, "substeps", round(ratio))

    @property
    def dt(self) -> float:
        """Control period, s."""
        return 1.0 / self.control_hz

    @property
    def physics_dt(self) -> float:
        """Physics step, s."""
        return 1.0 / self.physics_hz


def _import_pybullet() -> Any:
    """Import pybullet once, without the build banner its C code prints.

    Imported here, when a simulator is built, and nowhere else, so that the rest of the package
    (the command line's ``--help`` among it) never loads PyBullet.
    """
    global pb
    if pb is None:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(1), os.dup(2)]
        try:
            with open(os.devnull, "w") as devnull:
                os.dup2(devnull.fileno(), 1)
                os.dup2(devnull.fileno(), 2)
                import pybullet

                _flush_c_stdio()  # the banner may sit in C's buffers until flushed
        finally:
            for fd, copy in zip((1, 2), saved, strict=True):
                os.dup2(copy, fd)
                os.close(copy)
        pb = pybullet
    return pb


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to ask: the banner may show
        pass


def state_from_pybullet(
    pos: tuple[float, ...],
    quat_xyzw: tuple[float, ...],
    vel_world: tuple[float, ...],
    omega_world: tuple[float, ...],
) -> np.ndarray:
    """Project 13-state from PyBullet's base pose and velocity (quaternion xyzw, world rates)."""
    x = np.empty(13)
    x[0:3] = pos
    qx, qy, qz, qw = quat_xyzw
    x[QUAT] = (qw, qx, qy, qz)
    x[7:10] = vel_world
    x[OMEGA] = quat_to_rotmat(x[QUAT]).T @ np.asarray(omega_world)
    return x


def pybullet_from_state(x: np.ndarray) -> tuple[list[float], list[float], list[float], list[float]]:
    """Inverse of :func:`state_from_pybullet`: (pos, quat xyzw, world velocity, world rates)."""
    w, qx, qy, qz = x[QUAT]
    omega_world = quat_to_rotmat(x[QUAT]) @ x[OMEGA]
    return list(x[0:3]), [qx, qy, qz, w], list(x[7:10]), list(omega_world)


@dataclass
class StepInfo:
    """What one control step of the plant did, beyond the state.

    Attributes:
        external_force: Mean over the step of every force outside the rigid-body model but
            parameter errors: drag + direct force + the ground effect's thrust excess, world, N.
        wind_velocity: Wind velocity at the last physics step, world, m/s.
        applied_thrust: Mean actual thrust of each motor over the step (after clip, delay, lag,
            rate limit, motor gain and battery; before ground effect), N.
        clipped: Number of motors whose command was clipped to [0, F_max] this step.
        crashed: Whether the vehicle crashed during the step.
        crash_reason: Why, if it crashed.
        states: The 13-state after each physics step done, shape (steps done, 13); the last row
            is the returned state.

    """

    external_force: np.ndarray
    wind_velocity: np.ndarray
    applied_thrust: np.ndarray
    clipped: int
    crashed: bool
    crash_reason: str = ""
    states: np.ndarray = field(default_factory=lambda: np.zeros((0, 13)))


class QuadSim:
    """PyBullet Crazyflie plant with wind. ``reset`` then ``step`` once per control period.

    Args:
        config: Simulator settings.
        params: The vehicle's parameters before the plant's deviations; the plant's rigid body
            (also written into the URDF it loads) is ``plant_params(params, plant)``.
        wind: Wind velocity field, or None for still air.
        drag: Drag law turning airspeed and rotor thrusts into force, or None for no drag.
        force_disturbance: Direct random force (the paper's wind), or None.
        plant: Deviations of the plant from ``params`` (None: none).
        battery: Thrust gain over the run (None: none).
        ground_effect: Multiply each rotor's thrust by its ground-effect ratio
            (:func:`~mpc_pinn.world.plant.ground_effect_ratio`) while roll and pitch are
            within ±90°.
        plant_events: Changes of the plant during the run: its mass, a motor's thrust.

    Attributes:
        params: The plant's parameters (mass, inertia and arm at the start of a run).

    """

    def __init__(
        self,
        config: SimConfig | None = None,
        params: CrazyflieParams = CRAZYFLIE,
        wind: WindVelocity | None = None,
        drag: DragLaw | None = None,
        force_disturbance: ForceDisturbance | None = None,
        *,
        plant: PlantConfig | None = None,
        battery: BatterySag | None = None,
        ground_effect: bool = False,
        plant_events: Sequence[MassEvent | MotorFault] = (),
    ) -> None:
        self.config = config or SimConfig()
        self.plant = plant or PlantConfig()
        self.params = plant_params(params, self.plant)
        self.wind = wind
        self.drag = drag
        self.force_disturbance = force_disturbance
        self.battery = battery if battery is not None and battery.active else None
        self.ground_effect = bool(ground_effect)
        self.plant_events = sorted_events(plant_events)
        cfg = self.config
        self._lag_gain = physics_step_gain(cfg.motor_tau_s, cfg.physics_dt)
        rate = cfg.thrust_rate_limit
        self._rate_step = None if rate is None else rate * cfg.physics_dt  # N per physics step
        _import_pybullet()
        self._gui = cfg.gui
        self._client = _connect(cfg.gui)
        self._tmpdir = tempfile.TemporaryDirectory(prefix="mpc_pinn_urdf_")
        self._urdf = _write_urdf(self.params, Path(self._tmpdir.name))
        self._body = -1
        self._plane = -1
        # Rotor positions relative to the centre of mass, body frame, m.
        self._rotor_arm = self.params.rotor_positions - np.asarray(self.plant.com_offset_m)
        self._rotor_pos = [list(r) for r in self._rotor_arm]
        self._yaw_coef = self.params.torque_to_thrust * np.asarray(YAW_SIGNS)
        self._gains = np.ones(4)
        self._unit_gains = True
        self._thrust = np.zeros(4)  # motor thrusts before gains and battery, N
        self._target = np.zeros(4)  # the command the motors follow now, N
        self._queue: deque[tuple[int, np.ndarray]] = deque()  # (arrival step, command)
        self._k_phys = 0  # physics steps since reset
        self._event = 0  # next plant event
        self._next_event_t = math.inf
        self.mass = self.params.mass
        self.t = 0.0
        self.crashed = False
        self.crash_reason = ""
        self.clip_count = 0
        self._x = np.zeros(13)
        self._x[3] = 1.0

    # ---------------------------------------------------------------------------------------
    def reset(self, seed: int, x0: np.ndarray) -> np.ndarray:
        """Start a run from state ``x0`` at t = 0 with all randomness seeded by ``seed``.

        The motors start at the plant's hover thrust (so a motor lag has no transient), and
        until the first command reaches them they hold it. ``SeedSequence(seed)``'s children 0,
        1 and 2 seed the wind, the direct force and the motor-gain draw.
        """
        x0 = check_state(x0, "initial state x0")
        if not (isinstance(seed, int | np.integer) and seed >= 0):
            raise ConfigError(f"QuadSim.reset seed must be an integer >= 0, got {seed!r}")
        c = self._client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -self.params.gravity, physicsClientId=c)
        pb.setTimeStep(self.config.physics_dt, physicsClientId=c)
        # numSubSteps 0: one step of h per stepSimulation; k: k steps of h / k, in each of
        # which the forces applied before stepSimulation act (Bullet clears them after the
        # k, and adds gravity once for all k; tests/test_plant_integration.py checks both).
        k = self.config.integrator_substeps
        pb.setPhysicsEngineParameter(numSubSteps=0 if k == 1 else k, physicsClientId=c)
        self._plane = _plane_collision(c)
        pos, quat, vel, omega = pybullet_from_state(x0)
        self._body = pb.loadURDF(
            str(self._urdf), pos, quat, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c
        )
        damping = _PYBULLET_DEFAULT_DAMPING if self.config.pybullet_damping else 0.0
        pb.changeDynamics(
            self._body, -1, linearDamping=damping, angularDamping=damping, physicsClientId=c
        )
        pb.resetBaseVelocity(self._body, vel, omega, physicsClientId=c)
        root = np.random.SeedSequence(seed)
        wind_seq, force_seq, gains_seq = root.spawn(3)  # the first two as spawn(2) gives
        if self.wind is not None:
            self.wind.reset(np.random.default_rng(wind_seq))
        if self.force_disturbance is not None:
            self.force_disturbance.reset(np.random.default_rng(force_seq))
        self._gains = draw_motor_gains(self.plant, np.random.default_rng(gains_seq))
        self._unit_gains = bool(np.all(self._gains == 1.0))
        self._thrust = self.params.hover_input()
        self._target = self._thrust.copy()
        self._queue.clear()
        self._k_phys = 0
        self._event = 0
        self._next_event_t = self._event_time(0)
        self.mass = self.params.mass
        self.t = 0.0
        self.crashed = False
        self.crash_reason = ""
        self.clip_count = 0
        self._x = self._read_state()
        return self._x.copy()

    @property
    def state(self) -> np.ndarray:
        """Current 13-state (a copy)."""
        return self._x.copy()

    @property
    def motor_gains(self) -> np.ndarray:
        """This run's per-motor thrust gains (drawn at reset), shape (4,) (a copy)."""
        return self._gains.copy()

    def step(self, u: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        """Send motor thrusts ``u`` (N, shape (4,)) and run one control period.

        Returns:
            The next 13-state and a :class:`StepInfo`.

        Raises:
            InputError: ``u`` is not four finite numbers.
            RuntimeError: Stepping after a crash, or before ``reset``.

        """
        u = check_input(u)
        if self._body < 0:
            raise RuntimeError("QuadSim.step called before reset")
        if self.crashed:
            raise RuntimeError(f"QuadSim.step called after a crash ({self.crash_reason})")
        f_max = self.params.max_thrust
        u_cmd = np.clip(u, 0.0, f_max)
        clipped = int(np.count_nonzero(u_cmd != u))
        self.clip_count += clipped
        cfg, c, body = self.config, self._client, self._body
        h = cfg.physics_dt
        a = self._lag_gain
        rate_step = self._rate_step
        queue = self._queue
        queue.append((self._k_phys + cfg.command_delay_steps, u_cmd))
        f_ext_sum = np.zeros(3)
        thrust_sum = np.zeros(4)
        states = np.empty((cfg.substeps, 13))
        wind_v = np.zeros(3)
        x = self._x
        done = 0
        for _ in range(cfg.substeps):
            while queue and queue[0][0] <= self._k_phys:
                self._target = queue.popleft()[1]
            if self.t >= self._next_event_t:
                self._apply_events()
            thrust = self._thrust + a * (self._target - self._thrust)
            if rate_step is not None:  # minimum/maximum: np.clip's wrapper costs more here
                change = np.minimum(np.maximum(thrust - self._thrust, -rate_step), rate_step)
                thrust = self._thrust + change
            self._thrust = thrust
            actual = thrust if self._unit_gains else thrust * self._gains
            if self.battery is not None:
                actual = actual * self.battery.gain(self.t)
            rot = quat_to_rotmat(x[QUAT]) if self.drag is not None or self.ground_effect else None
            f_ext, wind_v = self._disturbance(x, rot, actual)
            rotor = actual
            if self.ground_effect:
                rotor, excess = self._ground_effect(x, rot, actual)
                f_ext_sum += excess
            for i in range(4):
                pb.applyExternalForce(
                    body, -1, [0.0, 0.0, rotor[i]], self._rotor_pos[i], pb.LINK_FRAME,
                    physicsClientId=c,
                )  # fmt: skip
            yaw = float(self._yaw_coef @ actual)
            pb.applyExternalTorque(body, -1, [0.0, 0.0, yaw], pb.LINK_FRAME, physicsClientId=c)
            if f_ext.any():
                pb.applyExternalForce(
                    body, -1, f_ext.tolist(), x[0:3].tolist(), pb.WORLD_FRAME, physicsClientId=c
                )
            pb.stepSimulation(physicsClientId=c)
            self.t += h
            self._k_phys += 1
            f_ext_sum += f_ext
            thrust_sum += actual
            x = self._read_state()
            states[done] = x
            done += 1
            reason = self._crash_check(x)
            if reason:
                self.crashed, self.crash_reason = True, reason
                log.warning("crash at t = %.3f s: %s", self.t, reason)
                break
        self._x = x
        n = done  # fewer than substeps if it crashed mid-step
        info = StepInfo(
            external_force=f_ext_sum / n,
            wind_velocity=np.asarray(wind_v, dtype=float),
            applied_thrust=thrust_sum / n,
            clipped=clipped,
            crashed=self.crashed,
            crash_reason=self.crash_reason,
            states=states[:n],
        )
        return x.copy(), info

    def close(self) -> None:
        """Hand the PyBullet client back (or disconnect a GUI) and delete the generated URDF."""
        if self._client >= 0:
            _release(self._client, self._gui)
            self._client = -1
        self._tmpdir.cleanup()

    def __enter__(self) -> QuadSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------
    def _read_state(self) -> np.ndarray:
        c = self._client
        pos, quat = pb.getBasePositionAndOrientation(self._body, physicsClientId=c)
        vel, omega = pb.getBaseVelocity(self._body, physicsClientId=c)
        return state_from_pybullet(pos, quat, vel, omega)

    def _disturbance(
        self, x: np.ndarray, rot: np.ndarray | None, thrusts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """External force (world, N) and wind velocity (world, m/s) at the current substep.

        ``rot`` is the body->world rotation of ``x`` (None without drag); ``thrusts`` the
        actual rotor thrusts, N.
        """
        force = np.zeros(3)
        wind_v = self.wind.velocity(self.t) if self.wind is not None else np.zeros(3)
        if self.drag is not None:
            force += self.drag.force(rot, wind_v - x[7:10], thrusts)
        if self.force_disturbance is not None:
            force += self.force_disturbance.force(self.t)
        return force, wind_v

    def _ground_effect(
        self, x: np.ndarray, rot: np.ndarray, thrusts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rotor thrusts with ground effect (N) and their excess over ``thrusts`` (world, N).

        gym-pybullet-drones applies it while |roll| and |pitch| < 90°; with roll and pitch in
        ZYX Euler angles (pitch within ±90°), R_zz = cos(roll) cos(pitch) > 0 says the same.
        """
        if rot[2, 2] <= 0.0:
            return thrusts, np.zeros(3)
        heights = x[2] + self._rotor_arm @ rot[2]  # world z of each rotor, m
        boosted = thrusts * ground_effect_ratio(heights)
        return boosted, rot[:, 2] * float((boosted - thrusts).sum())

    def _event_time(self, index: int) -> float:
        """Time from which plant event ``index`` is due, s (inf: none left)."""
        if index >= len(self.plant_events):
            return math.inf
        return self.plant_events[index].at_s - _EVENT_SLACK_S

    def _apply_events(self) -> None:
        """Apply every event due at the current time: a mass change (the inertia is kept), a
        motor fault (that motor's gain scaled).
        """  # noqa: D205
        while self.t >= self._next_event_t:
            event = self.plant_events[self._event]
            if isinstance(event, MotorFault):
                self._gains = self._gains.copy()
                self._gains[event.motor] *= event.thrust_factor
                self._unit_gains = False
                log.info("t = %.3f s: %s", self.t, event)
            else:
                self.mass = self.params.mass * event.mass_factor
                # Given the mass alone, PyBullet recomputes the inertia from the collision shape.
                pb.changeDynamics(
                    self._body, -1, mass=self.mass, localInertiaDiagonal=list(self.params.inertia),
                    physicsClientId=self._client,
                )  # fmt: skip
            self._event += 1
            self._next_event_t = self._event_time(self._event)

    def _crash_check(self, x: np.ndarray) -> str:
        if not np.all(np.isfinite(x)):
            return "non-finite state"
        if x[2] < self.config.floor_z:
            return f"hit the ground (z = {x[2]:.3f} m below the floor at {self.config.floor_z} m)"
        if pb.getContactPoints(self._body, self._plane, physicsClientId=self._client):
            return f"hit the ground (contact at z = {x[2]:.3f} m)"
        tilt = math.degrees(float(tilt_angle(x[QUAT])))
        if tilt > self.config.max_tilt_deg:
            return f"tilt {tilt:.1f} deg over {self.config.max_tilt_deg} deg"
        # PyBullet silently caps base speeds at 100 m/s and 100 rad/s: past that it is not
        # physics any more.
        if (
            np.abs(x[7:10]).max() >= _PYBULLET_SPEED_CAP
            or np.abs(x[OMEGA]).max() >= _PYBULLET_SPEED_CAP
        ):
            return "speed at PyBullet's 100 m/s / 100 rad/s cap"
        return ""


#: Headless PyBullet clients of closed simulators, for the next simulator of this process to
#: reuse: a sweep worker flies many runs, and each would otherwise connect afresh.
_free_clients: list[int] = []


def _connect(gui: bool) -> int:
    """A PyBullet client: a free headless one of this process if any, else a new connection."""
    if not gui:
        while _free_clients:
            client = _free_clients.pop()
            if pb.isConnected(physicsClientId=client):
                return client
    client = pb.connect(pb.GUI if gui else pb.DIRECT)
    if client < 0:
        raise RuntimeError("could not connect to PyBullet")
    return client


def _release(client: int, gui: bool) -> None:
    """Empty a client's world and keep it for reuse (headless), or disconnect (GUI)."""
    if gui:
        pb.disconnect(physicsClientId=client)
        return
    pb.resetSimulation(physicsClientId=client)
    _free_clients.append(client)


def _write_urdf(params: CrazyflieParams, folder: Path) -> Path:
    template = resources.files("mpc_pinn").joinpath("assets/cf2x.urdf.in").read_text()
    text = template.format(
        mass=repr(params.mass),
        ixx=repr(params.inertia[0]),
        iyy=repr(params.inertia[1]),
        izz=repr(params.inertia[2]),
        arm2=repr(2 * params.arm),
        radius=repr(params.collision_radius),
        height=repr(params.collision_height),
    )
    path = folder / "cf2x.urdf"
    path.write_text(text)
    return path


def _plane_collision(client: int) -> int:
    """A static ground plane at z = 0 (no pybullet_data needed)."""
    shape = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=client)
    return pb.createMultiBody(0, shape, physicsClientId=client)
