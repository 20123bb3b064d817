"""The PyBullet plant is the nominal physics; conversions, clipping, crashes, bad input; delay,
rate limit, ground effect, the substep states and what the plant reports."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest

from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.experiments.modelcheck import plant_model_gap
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state, quat_to_rotmat
from mpc_pinn.world.forces import LinearDrag, RotorDrag
from mpc_pinn.world.plant import PlantConfig, ground_effect_ratio
from mpc_pinn.world.simulator import QuadSim, SimConfig, pybullet_from_state, state_from_pybullet
from mpc_pinn.world.wind import ConstantWind

DT = 1.0 / 48.0
H = 1.0 / 240.0
HOVER = CRAZYFLIE.hover_input()


@pytest.fixture(scope="module")
def sim() -> QuadSim:
    s = QuadSim()
    yield s
    s.close()


def test_one_control_step_equals_nominal_semi_implicit_euler() -> None:
    """Same physics: a gap here would mean a frame, sign or order bug."""
    gaps = plant_model_gap(n=30, seed=7)
    plant, rk4 = gaps["plant"], gaps["rk4"]
    # Measured here (and by `mpc-pinn modelcheck --samples 200`): position 0 to 1.1e-16 m,
    # quaternion 2.2e-16, velocity 1.1e-16 to 2.2e-16 m/s, rates 1.3e-15 to 1.9e-15 rad/s: a few
    # ulp, the same arithmetic in another order. 1e-12 leaves some 500 times that for another
    # compiler or libm, and is still far below any modelling difference (RK4 below: 1e-3).
    assert max(plant.pos_m, plant.quat, plant.vel_mps, plant.omega_radps) <= 1e-12
    # RK4 at the control period is a different discretisation: visibly off (1.5e-3 m/s here).
    assert 1e-4 < rk4.vel_mps < 1e-2


def test_state_conversion_round_trip_and_frames() -> None:
    rng = np.random.default_rng(2)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x = make_state(pos=[1, 2, 3], quat=q, vel=[0.1, 0.2, 0.3], omega=[1.0, -2.0, 0.5])
    pos, quat_xyzw, vel, omega_w = pybullet_from_state(x)
    assert quat_xyzw[3] == pytest.approx(q[0])  # PyBullet puts the scalar last
    np.testing.assert_allclose(omega_w, quat_to_rotmat(q) @ x[10:13])
    np.testing.assert_allclose(state_from_pybullet(pos, quat_xyzw, vel, omega_w), x, atol=1e-14)
    # And PyBullet's own matrix of that quaternion is ours.
    r_pb = np.asarray(pb.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3)
    np.testing.assert_allclose(r_pb, quat_to_rotmat(q), atol=1e-12)


def test_inertia_and_damping_reach_pybullet(sim: QuadSim) -> None:
    sim.reset(0, make_state(pos=[0, 0, 1]))
    info = pb.getDynamicsInfo(sim._body, -1, physicsClientId=sim._client)
    assert info[0] == pytest.approx(CRAZYFLIE.mass)
    np.testing.assert_allclose(info[2], CRAZYFLIE.inertia)
    # Without damping a coasting vehicle keeps its velocity (no thrust, no gravity effect in x).
    x0 = make_state(pos=[0, 0, 5], vel=[1.0, 0, 0])
    sim.reset(0, x0)
    x1, _ = sim.step(CRAZYFLIE.hover_input())
    assert x1[7] == pytest.approx(1.0, abs=1e-12)
    damped = QuadSim(SimConfig(pybullet_damping=True))
    try:
        damped.reset(0, x0)
        x1d, _ = damped.step(CRAZYFLIE.hover_input())
        assert x1d[7] < 1.0 - 1e-4
    finally:
        damped.close()


def test_thrust_is_clipped_and_counted(sim: QuadSim) -> None:
    sim.reset(0, make_state(pos=[0, 0, 1]))
    _, info = sim.step(np.array([-0.1, 0.05, 10.0, 0.05]))
    assert info.clipped == 2 and sim.clip_count == 2
    np.testing.assert_allclose(info.applied_thrust, [0.0, 0.05, CRAZYFLIE.max_thrust, 0.05])


def test_motor_lag_slows_thrust_response() -> None:
    lagged = QuadSim(SimConfig(motor_tau_s=0.05))
    try:
        lagged.reset(0, make_state(pos=[0, 0, 1]))
        _, info = lagged.step(np.full(4, 0.1))
        applied = info.applied_thrust[0]
        assert CRAZYFLIE.hover_thrust < applied < 0.1
    finally:
        lagged.close()


def test_crash_detection_keeps_state_and_stops(sim: QuadSim) -> None:
    sim.reset(0, make_state(pos=[0, 0, 0.05]))
    for _ in range(30):
        x, info = sim.step(np.zeros(4))
        if info.crashed:
            break
    assert info.crashed and "ground" in info.crash_reason
    assert np.all(np.isfinite(x))
    assert 1 <= len(info.states) <= 5  # the physics steps done before the crash
    np.testing.assert_array_equal(info.states[-1], x)
    with pytest.raises(RuntimeError, match="after a crash"):
        sim.step(np.zeros(4))
    # Tilt: a strong roll torque flips it.
    sim.reset(0, make_state(pos=[0, 0, 3]))
    for _ in range(48):
        _, info = sim.step(np.array([0.0, 0.0, 0.14, 0.14]))
        if info.crashed:
            break
    assert info.crashed and "tilt" in info.crash_reason


class _ConstForce:
    def __init__(self, f: np.ndarray) -> None:
        self.f = f

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def force(self, t: float) -> np.ndarray:
        return self.f


def test_external_force_is_applied_and_reported() -> None:
    f = np.array([0.01, -0.005, 0.0])
    s = QuadSim(force_disturbance=_ConstForce(f))
    try:
        s.reset(0, make_state(pos=[0, 0, 1]))
        x1, info = s.step(CRAZYFLIE.hover_input())
        np.testing.assert_allclose(info.external_force, f)
        # Semi-implicit Euler: v = 5 h a after five substeps.
        # Equal to the last bit here; 1e-12 allows another order of the five additions.
        np.testing.assert_allclose(x1[7:10], f / CRAZYFLIE.mass * DT, rtol=1e-12, atol=1e-15)
    finally:
        s.close()


@pytest.mark.parametrize(
    "bad",
    [np.array([0.1, 0.1, 0.1]), np.array([0.1, np.nan, 0.1, 0.1]), np.ones((2, 4))],
)
def test_bad_thrust_command_is_refused(sim: QuadSim, bad: np.ndarray) -> None:
    sim.reset(0, make_state(pos=[0, 0, 1]))
    with pytest.raises(InputError, match="thrust command"):
        sim.step(bad)


def test_bad_config_is_refused(sim: QuadSim) -> None:
    with pytest.raises(ConfigError, match="integer multiple"):
        SimConfig(physics_hz=240.0, control_hz=50.0)
    with pytest.raises(ConfigError, match="motor_tau_s"):
        SimConfig(motor_tau_s=-1.0)
    with pytest.raises(ConfigError, match="thrust_rate_limit"):
        SimConfig(thrust_rate_limit=0.0)
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="command_delay_steps"):
            SimConfig(command_delay_steps=bad)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="unit norm"):
        sim.reset(0, np.r_[np.zeros(3), 2.0, np.zeros(9)])


def test_states_of_every_physics_step(sim: QuadSim) -> None:
    sim.reset(0, make_state(pos=[0, 0, 1]))
    x1, info = sim.step(1.5 * HOVER)
    assert info.states.shape == (5, 13)
    np.testing.assert_array_equal(info.states[-1], x1)
    # Constant thrust, semi-implicit Euler: vz grows by the same amount each physics step.
    a = 4 * 1.5 * CRAZYFLIE.hover_thrust / CRAZYFLIE.mass - CRAZYFLIE.gravity
    np.testing.assert_allclose(info.states[:, 9], a * H * np.arange(1, 6), rtol=1e-9)
    np.testing.assert_allclose(np.diff(info.states[:, 2]), a * H * H * np.arange(2, 6), rtol=1e-9)


@pytest.mark.parametrize("delay", [0, 2, 7])
def test_command_reaches_the_motors_delay_steps_later(delay: int) -> None:
    with QuadSim(SimConfig(command_delay_steps=delay)) as s:
        s.reset(0, make_state(pos=[0, 0, 1]))
        _, first = s.step(1.5 * HOVER)
        _, second = s.step(1.5 * HOVER)
    vz = np.concatenate([first.states[:, 9], second.states[:, 9]])
    # Until the command arrives the motors hold the hover thrust: vz stays 0 to rounding.
    assert np.all(np.abs(vz[:delay]) < 1e-12)
    assert np.all(vz[delay:] > 1e-3)
    # The mean applied thrust counts the physics steps after the arrival.
    arrived = min(max(5 - delay, 0), 5) / 5
    np.testing.assert_allclose(first.applied_thrust, HOVER * (1 + 0.5 * arrived), rtol=1e-12)


def test_delayed_commands_arrive_in_order() -> None:
    with QuadSim(SimConfig(command_delay_steps=3)) as s:
        s.reset(0, make_state(pos=[0, 0, 1]))
        s.step(np.full(4, 0.05))
        _, info = s.step(np.full(4, 0.08))
    # The second command (sent at physics step 5) acts from step 8: steps 5-7 still hold 0.05.
    np.testing.assert_allclose(info.applied_thrust, np.full(4, (3 * 0.05 + 2 * 0.08) / 5))


def test_thrust_rate_limit_caps_each_physics_step() -> None:
    rate = 1.0  # N/s: 4.2 mN per physics step
    with QuadSim(SimConfig(thrust_rate_limit=rate)) as s:
        s.reset(0, make_state(pos=[0, 0, 1]))
        _, info = s.step(np.full(4, CRAZYFLIE.max_thrust))
        _, down = s.step(np.zeros(4))
    # Mean of hover + k r h, k = 1..5.
    np.testing.assert_allclose(info.applied_thrust, HOVER + 3 * rate * H, rtol=1e-12)
    np.testing.assert_allclose(down.applied_thrust, HOVER + 5 * rate * H - 3 * rate * H)
    # After a lag the limit still binds on the change: lagged steps are smaller, not larger.
    with QuadSim(SimConfig(thrust_rate_limit=rate, motor_tau_s=0.05)) as s:
        s.reset(0, make_state(pos=[0, 0, 1]))
        _, lagged = s.step(np.full(4, CRAZYFLIE.max_thrust))
    np.testing.assert_allclose(lagged.applied_thrust, HOVER + 3 * rate * H, rtol=1e-12)


def test_ground_effect_lifts_near_the_ground_and_is_reported() -> None:
    z0 = 0.06
    with QuadSim(ground_effect=True) as s:
        x0 = s.reset(0, make_state(pos=[0, 0, z0]))
        x1, info = s.step(HOVER)
    heights = np.r_[x0[2], info.states[:-1, 2]]  # level: the rotors are at the COM's height
    excess = 4 * CRAZYFLIE.hover_thrust * (ground_effect_ratio(heights) - 1).mean()
    assert excess / (4 * CRAZYFLIE.hover_thrust) == pytest.approx(0.1056, abs=2e-3)
    np.testing.assert_allclose(info.external_force, [0, 0, excess], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(info.applied_thrust, HOVER)  # before the ground effect
    assert x1[9] == pytest.approx(excess / CRAZYFLIE.mass * DT, rel=2e-3)
    with QuadSim() as off:
        off.reset(0, make_state(pos=[0, 0, z0]))
        x_off, info_off = off.step(HOVER)
    assert not info_off.external_force.any() and abs(x_off[9]) < 1e-12


def test_ground_effect_uses_each_rotor_height_and_stops_upside_down() -> None:
    def roll(deg: float) -> np.ndarray:
        half = np.radians(deg) / 2
        return np.array([np.cos(half), np.sin(half), 0.0, 0.0])

    config = SimConfig(max_tilt_deg=180.0)
    with QuadSim(config, ground_effect=True) as s, QuadSim(config) as plain:
        x0 = s.reset(0, make_state(pos=[0, 0, 0.1], quat=roll(30.0)))
        x1, tilted = s.step(HOVER)
        plain.reset(0, x0)
        x1_plain, _ = plain.step(HOVER)
        # First physics step: rotor heights z + (R r_i)_z from the initial attitude.
        rot = quat_to_rotmat(x0[3:7])
        heights = x0[2] + CRAZYFLIE.rotor_positions @ rot[2]
        assert np.ptp(heights) > 0.02
        first = CRAZYFLIE.hover_thrust * (ground_effect_ratio(heights) - 1).sum() * rot[:, 2]
        np.testing.assert_allclose(tilted.external_force, first, rtol=0.05, atol=1e-12)
        # Rolled +30°, the rotors at -y are lower and push harder: a torque back towards level.
        assert x1[10] < x1_plain[10] - 1e-3
        s.reset(0, make_state(pos=[0, 0, 0.3], quat=roll(120.0)))
        _, inverted = s.step(HOVER)
    assert not inverted.external_force.any()


class _RecordingDrag:
    def __init__(self) -> None:
        self.thrusts: list[np.ndarray] = []

    def force(self, rotation: np.ndarray, airspeed: np.ndarray, thrusts: np.ndarray) -> np.ndarray:
        self.thrusts.append(np.array(thrusts))
        return np.zeros(3)


def test_drag_gets_the_actual_thrusts() -> None:
    drag = _RecordingDrag()
    gains = (1.1, 1.0, 0.9, 1.0)
    with QuadSim(SimConfig(motor_tau_s=0.05), drag=drag, plant=PlantConfig(motor_gains=gains)) as s:
        s.reset(0, make_state(pos=[0, 0, 1]))
        _, info = s.step(np.full(4, 0.1))
    assert len(drag.thrusts) == 5
    np.testing.assert_allclose(np.mean(drag.thrusts, axis=0), info.applied_thrust, rtol=1e-14)
    assert drag.thrusts[0][0] > drag.thrusts[0][2]  # the gains are in


def test_rotor_drag_in_the_plant_matches_linear_drag_at_hover() -> None:
    wind = (2.0, -1.0, 0.0)
    forces = {}
    for name, drag in (("linear", LinearDrag()), ("rotor", RotorDrag(CRAZYFLIE.kf))):
        with QuadSim(wind=ConstantWind(wind), drag=drag) as s:
            s.reset(0, make_state(pos=[0, 0, 1]))
            _, info = s.step(HOVER)
            forces[name] = info.external_force
    np.testing.assert_allclose(forces["rotor"], forces["linear"], rtol=1e-2)
    assert forces["rotor"][0] > 0.01  # along the wind


def test_a_closed_simulators_client_is_reused_and_flies_the_same() -> None:
    from mpc_pinn.world import simulator

    def fly(sim: QuadSim) -> np.ndarray:
        sim.reset(3, make_state(pos=[0, 0, 1], vel=[0.2, 0.0, 0.0]))
        u = CRAZYFLIE.hover_input() * np.array([1.02, 0.99, 1.0, 0.98])
        return np.stack([sim.step(u)[0] for _ in range(20)])

    simulator._free_clients.clear()  # the next simulator connects afresh
    new = QuadSim()
    client = new._client
    xs = fly(new)
    new.close()
    # Reused by a simulator at another physics rate, whose setup must not leak into the next.
    other = QuadSim(SimConfig(physics_hz=480.0))
    assert other._client == client  # no new connection
    fly(other)
    other.close()
    again = QuadSim()
    try:
        assert again._client == client
        np.testing.assert_array_equal(fly(again), xs)
    finally:
        again.close()
