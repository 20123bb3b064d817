"""The state estimators on simulated flights: truth from the nominal plant step, no PyBullet."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpc_pinn.control.estimator import (
    EstimatorConfig,
    KalmanEstimator,
    PerfectEstimator,
    make_estimator,
)
from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.vehicle.dynamics_casadi import casadi_function
from mpc_pinn.vehicle.motors import physics_step_gain
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.sensors import Measurement, Sensor, SensorConfig

PHYSICS_HZ, CONTROL_HZ = 240.0, 48.0
H, SUBSTEPS = 1.0 / PHYSICS_HZ, 5
DT = 1.0 / CONTROL_HZ
#: Rocking flight: roll AMP·sin(W1 t), pitch AMP·sin(W2 t), about 0.6 m/s and 0.6 rad/s peak.
AMP, W1, W2 = 0.2, 2 * math.pi * 0.5, 2 * math.pi * 0.35
PLANT = CrazyflieParams(motor_tau_s=0.03)
MOCAP = SensorConfig(
    kind="mocap_imu", pos_noise_m=0.002, att_noise_deg=1.0, gyro_noise_rps=0.01, gyro_bias_rps=0.05
)


@cache
def _plant_step(params: CrazyflieParams):  # a CasADi Function
    return casadi_function(params, "plant", H, 1)


def _commands(params: CrazyflieParams, t: float) -> np.ndarray:
    """Open-loop thrusts that rock the vehicle about roll and pitch at constant height."""
    j = params.inertia
    tx = -j[0] * AMP * W1**2 * math.sin(W1 * t)
    ty = -j[1] * AMP * W2**2 * math.sin(W2 * t)
    tilt = math.cos(AMP * math.sin(W1 * t)) * math.cos(AMP * math.sin(W2 * t))
    return np.linalg.solve(params.mixing_matrix, [params.weight / tilt, tx, ty, 0.0])


def _x0() -> np.ndarray:
    # Initial rates and velocity with which, without motor lag and to first order in the
    # angles, the angles and the velocity would oscillate about zero (so the flight stays near).
    g = PLANT.gravity
    return make_state(
        pos=np.array([0.0, 0.0, 1.0]),
        vel=np.array([-g * AMP / W2, g * AMP / W1, 0.0]),
        omega=np.array([AMP * W1, AMP * W2, 0.0]),
    )


@dataclass
class Flight:
    """Truth, estimates and what the estimator was given, at the control times."""

    t: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    measurements: list[Measurement]
    estimator: KalmanEstimator | PerfectEstimator
    sensor: Sensor
    disturbance: list[np.ndarray | None] = field(default_factory=list)
    rate_disturbance: list[np.ndarray | None] = field(default_factory=list)


def _fly(
    sensor_cfg: SensorConfig,
    est_cfg: EstimatorConfig,
    duration: float,
    seed: int = 0,
    ext_acc: tuple[float, float, float] = (0.0, 0.0, 0.0),
    est_params: CrazyflieParams = PLANT,
    told_acc: tuple[float, float, float] | None = None,
    ext_alpha: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Flight:
    """Fly the rocking commands on the nominal plant (with PLANT's motor lag) in the loop order
    of the runner: read, update, command, then the physics steps with a sample after each."""
    step = _plant_step(PLANT)
    gain = physics_step_gain(PLANT.motor_tau_s, H)
    a_ext = np.asarray(ext_acc)
    x = _x0()
    sensor = Sensor(sensor_cfg, PHYSICS_HZ)
    est = make_estimator(est_cfg, sensor_cfg, est_params, DT, PHYSICS_HZ)
    sensor.reset(np.random.default_rng(seed), 0.0, x)
    est.reset(0.0, x)
    thrust = PLANT.hover_input()
    n = round(duration * CONTROL_HZ)
    xs, xhs, ms, ds, alphas = [], [], [], [], []
    for k in range(n):
        t = k * DT
        got = sensor.read(t)
        ms += got
        xhs.append(est.update(t, got))
        xs.append(x)
        ds.append(est.disturbance)
        alphas.append(est.rate_disturbance)
        u = _commands(PLANT, t)
        if told_acc is not None:  # a controller's model that knows the push
            est.set_model_correction(np.asarray(told_acc), np.zeros(3))
        est.command(t, u)
        for i in range(SUBSTEPS):
            thrust = thrust + gain * (u - thrust)
            x_next = np.asarray(step(x, thrust)).ravel()
            x_next[7:10] += a_ext * H  # a constant external acceleration
            x_next[10:13] += np.asarray(ext_alpha) * H  # and angular acceleration (body)
            # Positions as continuous motion under the step's held acceleration (the filter's
            # model; the nominal step's semi-implicit Euler moves them by v' h).
            x_next[0:3] = x[0:3] + 0.5 * H * (x[7:10] + x_next[7:10])
            x = x_next
            sensor.sample((k * SUBSTEPS + i + 1) * H, x)
    return Flight(np.arange(n) * DT, np.array(xs), np.array(xhs), ms, est, sensor, ds, alphas)


def _attitude_error(x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
    """Angle between true and estimated attitude, rad."""
    true = Rotation.from_quat(x[:, 3:7], scalar_first=True)
    return (true.inv() * Rotation.from_quat(x_hat[:, 3:7], scalar_first=True)).magnitude()


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


@pytest.fixture(scope="module")
def mocap_flight() -> Flight:
    cfg = replace(MOCAP, dropout=0.1)
    return _fly(cfg, EstimatorConfig(kind="kalman"), duration=8.0, seed=3)


def test_perfect_estimator_on_a_perfect_sensor_is_the_true_state_exactly() -> None:
    flight = _fly(SensorConfig(), EstimatorConfig(), duration=2.0)
    assert isinstance(flight.estimator, PerfectEstimator)
    np.testing.assert_array_equal(flight.x_hat, flight.x)
    assert flight.estimator.disturbance is None
    # Every physics step up to the last update's: 95 control steps of 5, and t = 0.
    assert flight.estimator.summary()["measurements"] == len(flight.measurements) == 95 * 5 + 1


def test_kalman_on_noisy_mocap_beats_finite_differences_and_the_measurement_noise(
    mocap_flight: Flight,
) -> None:
    f = mocap_flight
    after = f.t >= 1.0
    err = (f.x_hat - f.x)[after]
    # The finite difference of the newest measured positions between control times.
    newest = {}
    for m in f.measurements:
        if m.pos is not None:
            newest[round(m.t / H)] = m.pos
    grid = [round(t / H) for t in f.t]
    p_meas = np.array([newest.get(k, np.full(3, np.nan)) for k in grid])
    v_fd = np.diff(p_meas, axis=0) / DT
    fd_err = (v_fd - f.x[1:, 7:10])[after[1:]]
    fd_err = fd_err[np.all(np.isfinite(fd_err), axis=1)]
    fd_sd = float(fd_err.std())
    assert fd_sd > 0.1  # √2 · 2 mm · 48 Hz ≈ 0.136 m/s
    vel_sd = float(err[:, 7:10].std())
    assert vel_sd < 0.3 * fd_sd, (vel_sd, fd_sd)
    assert float(err[:, 0:3].std()) < 0.6 * MOCAP.pos_noise_m
    assert _rms(_attitude_error(f.x, f.x_hat)[after]) < 0.5 * math.radians(MOCAP.att_noise_deg)
    np.testing.assert_allclose(np.linalg.norm(f.x_hat[:, 3:7], axis=1), 1.0, atol=1e-12)
    # The vehicle did move: the test is not one of hovering.
    assert np.ptp(f.x[:, 7]) > 0.8 and np.ptp(f.x[:, 10]) > 0.8


def test_kalman_counts_dropouts_and_only_predicts_through_them(mocap_flight: Flight) -> None:
    summary = mocap_flight.estimator.summary()
    lost = sum(m.pos is None for m in mocap_flight.measurements)
    assert lost > 0.05 * len(mocap_flight.measurements)
    assert summary["pose_dropouts"] == lost
    assert summary["measurements"] == len(mocap_flight.measurements)
    assert 0.0 < summary["max_pos_innovation_m"] < 10 * MOCAP.pos_noise_m


def test_gyro_bias_estimate_converges_to_the_true_bias(mocap_flight: Flight) -> None:
    bias = mocap_flight.sensor.gyro_bias
    b_hat = mocap_flight.estimator.gyro_bias
    assert np.linalg.norm(bias) > 0.05  # the seed gives a bias worth estimating
    assert np.linalg.norm(b_hat - bias) < 0.1 * np.linalg.norm(bias)
    # Rates: gyro − b̂, so their error is about the gyro noise, not the bias.
    after = mocap_flight.t >= 4.0
    rate_err = (mocap_flight.x_hat - mocap_flight.x)[after, 10:13]
    assert _rms(rate_err) < 1.5 * MOCAP.gyro_noise_rps


def test_latency_compensation_beats_applying_delayed_measurements_as_current() -> None:
    cfg = replace(MOCAP, latency_steps=6, gyro_bias_rps=0.0)
    errors = {}
    for compensate in (True, False):
        est_cfg = EstimatorConfig(kind="kalman", compensate_latency=compensate)
        f = _fly(cfg, est_cfg, duration=4.0, seed=4)
        err = (f.x_hat - f.x)[f.t >= 1.0]
        errors[compensate] = (_rms(err[:, 0:3]), _rms(err[:, 7:10]), _rms(err[:, 10:13]))
    (pos_c, vel_c, rate_c), (pos_n, vel_n, rate_n) = errors[True], errors[False]
    assert pos_c < 0.2 * pos_n, errors  # 25 ms at ~0.5 m/s is ~12 mm
    assert vel_c < 0.8 * vel_n, errors
    assert rate_c < 0.6 * rate_n, errors


def test_noise_free_delayed_sparse_measurements_are_predicted_exactly_with_the_motor_lag() -> None:
    # 48 Hz, 4 steps late: between samples and over the latency the filter runs on the model
    # and the commands alone, so with the plant's motor lag it reproduces the truth ...
    cfg = SensorConfig(kind="full", rate_hz=48.0, latency_steps=4)
    f = _fly(cfg, EstimatorConfig(kind="kalman"), duration=2.0)
    np.testing.assert_allclose(f.x_hat, f.x, atol=1e-9)
    # ... and without it (a controller told there is no lag) it does not.
    wrong = _fly(cfg, EstimatorConfig(kind="kalman"), duration=2.0, est_params=CrazyflieParams())
    assert np.abs(wrong.x_hat - wrong.x)[:, 10:13].max() > 1e-3


def test_a_model_correction_the_controller_hands_over_is_predicted_with() -> None:
    # Noise-free, sparse, late: the filter runs on its model. Told the push, it is exact;
    # not told, it is not.
    cfg = SensorConfig(kind="full", rate_hz=48.0, latency_steps=4)
    a_ext = (0.6, -0.3, 0.2)
    told = _fly(cfg, EstimatorConfig(kind="kalman"), 2.0, ext_acc=a_ext, told_acc=a_ext)
    np.testing.assert_allclose(told.x_hat, told.x, atol=1e-9)
    blind = _fly(cfg, EstimatorConfig(kind="kalman"), 2.0, ext_acc=a_ext)
    assert np.abs(blind.x_hat - blind.x)[:, 7:10].max() > 1e-3
    with pytest.raises(InputError, match="3-vectors"):
        told.estimator.set_model_correction(np.zeros(2), np.zeros(3))


def test_disturbance_states_converge_to_a_constant_external_acceleration() -> None:
    a_ext = (0.6, -0.3, 0.2)
    cfg = replace(MOCAP, gyro_bias_rps=0.0)
    f = _fly(cfg, EstimatorConfig(kind="kalman", disturbance=True), 4.0, seed=5, ext_acc=a_ext)
    d_hat = np.array(f.disturbance)
    late = f.t >= 2.0
    np.testing.assert_allclose(d_hat[late].mean(axis=0), a_ext, atol=0.03)
    assert float(np.abs(d_hat[late] - a_ext).max()) < 0.25
    np.testing.assert_array_equal(f.estimator.disturbance, d_hat[-1])
    # Without the disturbance states the velocity estimate lags behind the push.
    plain = _fly(cfg, EstimatorConfig(kind="kalman"), 4.0, seed=5, ext_acc=a_ext)
    assert plain.estimator.disturbance is None
    bias_with = np.abs((f.x_hat - f.x)[late, 7:10].mean(axis=0))
    bias_without = np.abs((plain.x_hat - plain.x)[late, 7:10].mean(axis=0))
    assert bias_without[0] > 3 * bias_with[0], (bias_with, bias_without)


def test_rate_states_converge_to_a_constant_angular_acceleration() -> None:
    """A steady torque (a motor losing thrust) as d̂_α; without one, d̂_α stays near zero."""
    alpha = (4.0, -3.0, 1.5)  # rad/s², body
    cfg = replace(MOCAP, gyro_bias_rps=0.0)
    est_cfg = EstimatorConfig(kind="kalman", rate_disturbance=True)
    f = _fly(cfg, est_cfg, 4.0, seed=5, ext_alpha=alpha)
    a_hat = np.array(f.rate_disturbance)
    late = f.t >= 2.0
    np.testing.assert_allclose(a_hat[late].mean(axis=0), alpha, atol=0.3)
    np.testing.assert_array_equal(f.estimator.rate_disturbance, a_hat[-1])
    calm = _fly(cfg, est_cfg, 4.0, seed=5)
    assert float(np.abs(np.array(calm.rate_disturbance)[late]).mean()) < 0.3
    # The rates filtered are about as good as the gyro's reset to (within 10%, 0.01 rad/s)...
    plain = _fly(cfg, EstimatorConfig(kind="kalman"), 4.0, seed=5)
    rms = [float(np.sqrt(np.mean((g.x_hat - g.x)[late, 10:13] ** 2))) for g in (calm, plain)]
    assert rms[0] < 1.1 * rms[1], rms
    # ...and without the rate states the estimator has no d̂_α.
    assert plain.estimator.rate_disturbance is None


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "ekf"}, "kind"),
        ({"accel_noise": 0.0}, "accel_noise"),
        ({"attitude_gain": -1.0}, "attitude_gain"),
        ({"bias_gain": math.inf}, "bias_gain"),
        ({"disturbance_walk": -0.1}, "disturbance_walk"),
        ({"disturbance_init": math.nan}, "disturbance_init"),
        ({"disturbance": 1}, "disturbance"),
        ({"rate_disturbance": "yes"}, "rate_disturbance"),
        ({"rate_noise": 0.0}, "rate_noise"),
        ({"rate_disturbance_walk": -1.0}, "rate_disturbance_walk"),
    ],
)
def test_bad_settings_raise_config_errors_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"EstimatorConfig\.{field}\b"):
        EstimatorConfig(**kwargs)


def test_settings_that_do_not_fit_the_sensor_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"EstimatorConfig\.kind 'perfect'.*'mocap_imu'"):
        make_estimator(EstimatorConfig(), MOCAP, PLANT, DT, PHYSICS_HZ)
    slow = SensorConfig(kind="mocap_imu", rate_hz=4.0)
    with pytest.raises(ConfigError, match=r"EstimatorConfig\.attitude_gain"):
        make_estimator(EstimatorConfig(kind="kalman"), slow, PLANT, DT, PHYSICS_HZ)
    with pytest.raises(ConfigError, match=r"EstimatorConfig\.bias_gain"):
        make_estimator(EstimatorConfig(kind="kalman", attitude_gain=0.0), MOCAP, PLANT, DT, 240)
    with pytest.raises(ConfigError, match="control period"):
        make_estimator(EstimatorConfig(kind="kalman"), MOCAP, PLANT, 0.01, PHYSICS_HZ)
    with pytest.raises(ConfigError, match=r"SensorConfig\.rate_hz"):
        make_estimator(EstimatorConfig(), SensorConfig(rate_hz=7.0), PLANT, DT, PHYSICS_HZ)


def test_kalman_refuses_times_off_the_grid_and_use_before_reset() -> None:
    est = make_estimator(EstimatorConfig(kind="kalman"), MOCAP, PLANT, DT, PHYSICS_HZ)
    with pytest.raises(InputError, match="before reset"):
        est.update(0.0, [])
    est.reset(0.0, _x0())
    with pytest.raises(InputError, match="physics grid"):
        est.command(0.5 * H, PLANT.hover_input())
    est.command(DT, PLANT.hover_input())
    with pytest.raises(InputError, match="older"):
        est.command(0.0, PLANT.hover_input())


def test_a_repeated_sample_is_refused_as_stale_only_from_a_noisy_sensor() -> None:
    x = make_state(pos=np.array([0.0, 0.0, 1.0]))
    pose = {"pos": x[0:3].copy(), "quat": x[3:7].copy(), "vel": None, "gyro": np.zeros(3)}
    noise_free = SensorConfig(kind="mocap_imu")
    for sensor, stale in ((MOCAP, 9), (noise_free, 0)):
        est = make_estimator(EstimatorConfig(kind="kalman"), sensor, PLANT, DT, PHYSICS_HZ)
        est.reset(0.0, x)
        for k in range(1, 11):  # the same values at ten sample times: stuck, or holding still
            est.update(k * H, [Measurement(t=k * H, **pose)])
        assert est.summary()["stale_measurements"] == stale
