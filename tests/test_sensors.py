"""The measurement model: what each sensor kind reports, its noise, rate, latency and dropouts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.sensors import Measurement, Sensor, SensorConfig

PHYSICS_HZ = 240.0
H = 1.0 / PHYSICS_HZ


def _state(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    return make_state(
        rng.normal(size=3), q / np.linalg.norm(q), rng.normal(size=3), rng.normal(size=3)
    )


def _collect(sensor: Sensor, x: np.ndarray, n_steps: int, t0: float = 0.0) -> list[Measurement]:
    """Sample the fixed state ``x`` for ``n_steps`` physics steps after reset, read as we go."""
    out = sensor.read(t0)
    for k in range(1, n_steps + 1):
        t = t0 + k * H
        sensor.sample(t, x)
        out += sensor.read(t)
    return out


def test_perfect_sensor_reports_the_true_state_exactly() -> None:
    rng = np.random.default_rng(1)
    sensor = Sensor(SensorConfig(), PHYSICS_HZ)
    x0 = _state(rng)
    sensor.reset(np.random.default_rng(0), 0.5, x0)
    assert sensor.latency_s == 0.0
    (m0,) = sensor.read(0.5)
    assert m0.t == 0.5 and np.array_equal(m0.as_vector(), x0)
    for k in range(1, 20):
        x = _state(rng)
        t = 0.5 + k * H
        sensor.sample(t, x)
        (m,) = sensor.read(t)
        assert m.t == t
        assert np.array_equal(m.pos, x[0:3]) and np.array_equal(m.quat, x[3:7])
        assert np.array_equal(m.vel, x[7:10]) and np.array_equal(m.gyro, x[10:13])
        assert np.array_equal(m.as_vector(), x)
        assert sensor.read(t) == []  # each measurement once
    x[0] = 99.0  # the measurement holds copies, not views, and is read-only
    assert m.pos[0] != 99.0
    with pytest.raises(ValueError):
        m.pos[0] = 1.0


def test_full_sensor_noise_has_the_configured_sd_and_zero_mean() -> None:
    cfg = SensorConfig(kind="full", pos_noise_m=0.01, vel_noise_mps=0.02, gyro_noise_rps=0.03)
    sensor = Sensor(cfg, PHYSICS_HZ)
    x = _state(np.random.default_rng(2))
    sensor.reset(np.random.default_rng(3), 0.0, x)
    ms = _collect(sensor, x, 4000)
    assert len(ms) == 4001
    for name, part, sd in (("pos", slice(0, 3), 0.01), ("vel", slice(7, 10), 0.02),
                           ("gyro", slice(10, 13), 0.03)):  # fmt: skip
        err = np.array([getattr(m, name) for m in ms]) - x[part]
        n = err.size
        assert abs(err.std() / sd - 1.0) < 0.03, name  # sd's relative sampling error ~0.6%
        assert np.all(np.abs(err.mean(axis=0)) < 4 * sd / math.sqrt(n / 3)), name
    # Without any attitude noise the quaternion is the true one (up to normalisation).
    np.testing.assert_allclose(ms[-1].quat, x[3:7], atol=1e-15)


def test_attitude_noise_is_a_small_body_rotation_with_the_configured_angle_sd() -> None:
    cfg = SensorConfig(kind="mocap_imu", att_noise_deg=2.0)
    sensor = Sensor(cfg, PHYSICS_HZ)
    x = _state(np.random.default_rng(4))
    sensor.reset(np.random.default_rng(5), 0.0, x)
    ms = _collect(sensor, x, 4000)
    quats = np.array([m.quat for m in ms])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-12)
    true = Rotation.from_quat(x[3:7], scalar_first=True)
    err = (true.inv() * Rotation.from_quat(quats, scalar_first=True)).as_rotvec()
    sd = math.radians(2.0)
    np.testing.assert_allclose(err.std(axis=0) / sd, 1.0, atol=0.05)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sd / math.sqrt(len(ms)))
    # Body-frame (right) perturbation: the world-frame error q_meas q⁻¹ is the same rotation
    # turned by R(q), so it is not the body-frame vector unless R(q) is the identity.
    world = (Rotation.from_quat(quats, scalar_first=True) * true.inv()).as_rotvec()
    np.testing.assert_allclose(world, true.apply(err), atol=1e-9)
    assert np.all(np.isnan(ms[0].as_vector()[7:10]))  # mocap_imu: no velocity
    assert ms[0].vel is None and ms[0].pos is not None


def test_initial_gyro_bias_has_the_configured_sd() -> None:
    cfg = SensorConfig(kind="mocap_imu", gyro_bias_rps=0.05)
    sensor = Sensor(cfg, PHYSICS_HZ)
    x = make_state()
    biases = []
    for seed in range(400):
        sensor.reset(np.random.default_rng(seed), 0.0, x)
        (m,) = sensor.read(0.0)
        np.testing.assert_array_equal(m.gyro, sensor.gyro_bias)  # no noise: gyro = 0 + bias
        biases.append(m.gyro)
    biases = np.array(biases)
    assert abs(biases.std() / 0.05 - 1.0) < 0.08  # 1200 draws: sampling error ~2%


def test_gyro_bias_random_walk_variance_grows_linearly_with_time() -> None:
    walk = 0.02
    cfg = SensorConfig(kind="mocap_imu", rate_hz=10.0, gyro_bias_walk=walk)
    sensor = Sensor(cfg, PHYSICS_HZ)
    x = make_state(omega=np.array([0.3, -0.2, 0.1]))
    sensor.reset(np.random.default_rng(6), 0.0, x)
    ms = _collect(sensor, x, round(400 * PHYSICS_HZ))  # 400 s at 10 Hz
    bias = np.array([m.gyro for m in ms]) - x[10:13]
    for lag_samples in (1, 10):
        lag_s = lag_samples / 10.0
        inc = bias[lag_samples::lag_samples] - bias[:-lag_samples:lag_samples]
        ratio = inc.var() / (walk**2 * lag_s)
        assert abs(ratio - 1.0) < 0.15, (lag_s, ratio)  # ≥ 1200 increments: ~4% error


def test_latency_delays_every_measurement_by_exactly_its_steps() -> None:
    cfg = SensorConfig(kind="full", latency_steps=3)
    sensor = Sensor(cfg, PHYSICS_HZ)
    assert sensor.latency_s == pytest.approx(3 * H)
    x = make_state()
    sensor.reset(np.random.default_rng(0), 0.0, x)
    t, arrivals = 0.0, []
    assert sensor.read(0.0) == []
    for k in range(1, 50):
        t += H  # accumulated float time, as a simulator keeps it
        sensor.sample(t, x)
        for m in sensor.read(t):
            arrivals.append((k, round(m.t / H)))
    assert [k - j for k, j in arrivals] == [3] * len(arrivals)
    assert [j for _, j in arrivals] == list(range(0, 47))


def test_rate_sets_the_number_of_measurements_per_second() -> None:
    sensor = Sensor(SensorConfig(kind="mocap_imu", rate_hz=60.0), PHYSICS_HZ)
    x = make_state()
    sensor.reset(np.random.default_rng(0), 0.0, x)
    ms = _collect(sensor, x, 2 * round(PHYSICS_HZ))  # 2 s
    assert len(ms) == 2 * 60 + 1  # t = 0 and both end points included
    np.testing.assert_allclose(np.diff([m.t for m in ms]), 1 / 60.0, atol=1e-12)


def test_dropout_loses_the_pose_of_the_configured_fraction_but_keeps_the_gyro() -> None:
    cfg = SensorConfig(kind="full", dropout=0.2, pos_noise_m=0.001)
    sensor = Sensor(cfg, PHYSICS_HZ)
    x = make_state()
    sensor.reset(np.random.default_rng(7), 0.0, x)
    ms = _collect(sensor, x, 5000)
    lost = np.array([m.pos is None for m in ms])
    assert all((m.quat is None and m.vel is None) == (m.pos is None) for m in ms)
    assert all(m.gyro is not None for m in ms)
    assert abs(lost.mean() - 0.2) < 0.02  # sd of the fraction ~0.006
    assert np.all(np.isnan(ms[int(np.flatnonzero(lost)[0])].as_vector()[0:10]))


def test_noise_streams_do_not_depend_on_dropouts() -> None:
    x = make_state()
    gyros = []
    for dropout in (0.0, 0.5):
        cfg = SensorConfig(kind="mocap_imu", gyro_noise_rps=0.01, dropout=dropout)
        sensor = Sensor(cfg, PHYSICS_HZ)
        sensor.reset(np.random.default_rng(8), 0.0, x)
        gyros.append([m.gyro for m in _collect(sensor, x, 50)])
    np.testing.assert_array_equal(gyros[0], gyros[1])


def test_times_off_the_grid_are_refused_and_a_repeated_step_is_ignored() -> None:
    sensor = Sensor(SensorConfig(kind="full", pos_noise_m=0.01), PHYSICS_HZ)
    with pytest.raises(InputError, match="before reset"):
        sensor.sample(0.0, make_state())
    sensor.reset(np.random.default_rng(0), 0.0, make_state())
    with pytest.raises(InputError, match="physics grid"):
        sensor.sample(0.3 * H, make_state())
    sensor.sample(0.0, make_state())  # t0 again: already sampled by reset
    assert len(sensor.read(0.0)) == 1


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "lidar"}, "kind"),
        ({"kind": "full", "rate_hz": 0.0}, "rate_hz"),
        ({"kind": "full", "pos_noise_m": -0.1}, "pos_noise_m"),
        ({"kind": "full", "att_noise_deg": math.nan}, "att_noise_deg"),
        ({"kind": "full", "gyro_bias_walk": -1.0}, "gyro_bias_walk"),
        ({"kind": "full", "latency_steps": -1}, "latency_steps"),
        ({"kind": "full", "latency_steps": 1.5}, "latency_steps"),
        ({"kind": "full", "dropout": 1.0}, "dropout"),
        ({"kind": "perfect", "pos_noise_m": 0.01}, "pos_noise_m"),
        ({"kind": "perfect", "latency_steps": 2}, "latency_steps"),
        ({"kind": "mocap_imu", "vel_noise_mps": 0.01}, "vel_noise_mps"),
    ],
)
def test_bad_settings_raise_config_errors_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"SensorConfig\.{field}\b"):
        SensorConfig(**kwargs)


def test_a_rate_that_does_not_divide_the_physics_rate_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"SensorConfig.rate_hz \(100.0 Hz\)"):
        Sensor(SensorConfig(kind="full", rate_hz=100.0), PHYSICS_HZ)
    with pytest.raises(ConfigError, match="rate_hz"):
        Sensor(SensorConfig(kind="full", rate_hz=480.0), PHYSICS_HZ)
    assert Sensor(SensorConfig(kind="full", rate_hz=80.0), PHYSICS_HZ).interval_steps == 3
