"""Wind: statistics of the random components, shapes, drag law, validation."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.world.dryden import DrydenTurbulence
from mpc_pinn.world.forces import (
    DEFAULT_DRAG_COEFFS,
    ROTOR_DRAG_COEFFS,
    GaussianForce,
    LinearDrag,
    RotorDrag,
)
from mpc_pinn.world.wind import (
    CompositeWind,
    ConstantWind,
    Gust,
    ScheduledWind,
    WindComponent,
)

DT = 1.0 / 240.0


def _autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def _sample(wind: WindComponent, n: int, dt: float = DT) -> np.ndarray:
    return np.array([wind.velocity(k * dt) for k in range(n)])


# ------------------------------------------------------------------------------ Dryden


def test_dryden_long_run_statistics() -> None:
    sigma = np.array([0.5, 0.4, 0.3])
    length = np.array([7.8, 7.8, 3.0])
    airspeed = 10.0  # L/V <= 0.78 s: 833 s of samples hold > 1000 correlation times
    wind = DrydenTurbulence(sigma, length, airspeed, DT)
    wind.reset(np.random.default_rng(2024))
    y = _sample(wind, 200_000)

    np.testing.assert_allclose(y.std(axis=0), sigma, rtol=0.10)
    assert np.all(np.abs(y.mean(axis=0)) < 0.2 * sigma)

    lags = np.rint(length / airspeed / DT).astype(int)
    # u: first-order filter, rho(tau) = exp(-1) at one time constant.
    assert abs(_autocorr(y[:, 0], lags[0]) - math.exp(-1.0)) < 0.1
    # v, w: MIL-F-8785C lateral form, rho(tau) = (1 - 1/2) exp(-1) at lag L/V.
    for axis in (1, 2):
        assert abs(_autocorr(y[:, axis], lags[axis]) - 0.5 * math.exp(-1.0)) < 0.1
    # The channels are independent.
    corr = np.corrcoef(y.T)
    assert np.all(np.abs(corr[np.triu_indices(3, 1)]) < 0.1)


def test_dryden_discretisation_is_exact_at_a_coarse_step() -> None:
    # dt equal to one time constant: Euler would give zero lag-1 correlation and a wrong variance.
    dt = 1.0
    wind = DrydenTurbulence((1.0, 2.0, 0.5), (10.0, 10.0, 10.0), 10.0, dt)
    wind.reset(np.random.default_rng(7))
    y = _sample(wind, 50_000, dt)
    np.testing.assert_allclose(y.std(axis=0), (1.0, 2.0, 0.5), rtol=0.03)
    assert abs(_autocorr(y[:, 0], 1) - math.exp(-1.0)) < 0.02
    assert abs(_autocorr(y[:, 1], 1) - 0.5 * math.exp(-1.0)) < 0.02
    assert abs(_autocorr(y[:, 2], 1) - 0.5 * math.exp(-1.0)) < 0.02


def test_dryden_starts_stationary() -> None:
    # Across many resets, the very first sample already has the stationary spread.
    wind = DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT)
    first = []
    for seed in range(2000):
        wind.reset(np.random.default_rng(seed))
        first.append(wind.velocity(0.0))
    np.testing.assert_allclose(np.std(first, axis=0), (0.5, 0.4, 0.3), rtol=0.1)


def test_dryden_query_pattern_does_not_change_samples() -> None:
    a = DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT)
    b = DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT)
    a.reset(np.random.default_rng(5))
    b.reset(np.random.default_rng(5))
    every_step = _sample(a, 3000)
    # b is asked every 7th step, some times twice, and with float rounding off the grid.
    for k in range(0, 3000, 7):
        t = k * DT * (1.0 + 1e-13)
        first = b.velocity(t)
        np.testing.assert_array_equal(b.velocity(t), first)
        np.testing.assert_array_equal(first, every_step[k])


def test_dryden_zero_sigma_channel_is_silent() -> None:
    wind = DrydenTurbulence((0.0, 0.4, 0.0), (7.8, 7.8, 3.0), 3.0, DT)
    wind.reset(np.random.default_rng(1))
    y = _sample(wind, 500)
    assert np.all(y[:, [0, 2]] == 0.0)
    assert np.std(y[:, 1]) > 0.0


def test_dryden_stiff_filter_is_discretised() -> None:
    # dt is 30,000 time constants: the direct Van Loan exponential would overflow.
    wind = DrydenTurbulence((1.0, 1.0, 1.0), (0.001, 0.001, 0.001), 30.0, 1.0)
    wind.reset(np.random.default_rng(3))
    y = _sample(wind, 4000, 1.0)
    assert np.all(np.isfinite(y))
    np.testing.assert_allclose(y.std(axis=0), 1.0, rtol=0.1)


@pytest.mark.parametrize(
    ("altitude_m", "l_uv", "l_w", "sigma_ratio"),
    [
        # 3 m is 9.84 ft, clamped to 10 ft: denominator 0.177 + 0.00823 = 0.18523,
        # L_u = 10 / 0.18523^1.2 = 75.64 ft = 23.055 m, sigma_u/sigma_w = 0.18523^-0.4 = 1.9630.
        (3.0, 23.0548, 3.048, 1.96298),
        # 30 m is 98.425 ft: denominator 0.258004, L_u = 500.21 ft = 152.465 m, ratio 1.71929.
        (30.0, 152.465, 30.0, 1.71929),
    ],
)
def test_mil_f_8785c_low_altitude_parameters(
    altitude_m: float, l_uv: float, l_w: float, sigma_ratio: float
) -> None:
    wind = DrydenTurbulence.mil_f_8785c(w20=10.0, altitude_m=altitude_m, airspeed=2.0, dt=DT)
    sigma_w = 1.0  # 0.1 * w20
    np.testing.assert_allclose(
        wind.sigma, (sigma_w * sigma_ratio, sigma_w * sigma_ratio, sigma_w), rtol=1e-4
    )
    np.testing.assert_allclose(wind.length_scale, (l_uv, l_uv, l_w), rtol=1e-4)
    assert wind.airspeed == 2.0
    assert wind.dt == DT


def test_mil_f_8785c_rejects_out_of_range_altitude() -> None:
    with pytest.raises(ConfigError, match="altitude_m"):
        DrydenTurbulence.mil_f_8785c(w20=10.0, altitude_m=-1.0, airspeed=2.0, dt=DT)
    with pytest.raises(ConfigError, match="altitude_m"):
        DrydenTurbulence.mil_f_8785c(w20=10.0, altitude_m=400.0, airspeed=2.0, dt=DT)


# ------------------------------------------------------------------------------ Gust, constant


def test_gust_shape() -> None:
    start, duration = 1.0, 2.0
    amp = np.array([3.0, -1.0, 0.5])
    gust = Gust(start, duration, amp)
    times = np.linspace(0.0, 4.0, 4001)  # step 1 ms, includes start, mid-gust and end exactly
    v = np.array([gust.velocity(float(t)) for t in times])

    before = times < start
    after = times > start + duration
    assert np.all(v[before] == 0.0)
    assert np.all(v[after] == 0.0)
    np.testing.assert_allclose(v[times == start], 0.0, atol=1e-15)
    np.testing.assert_allclose(v[np.isclose(times, start + duration)], 0.0, atol=1e-12)

    mid = int(np.argmin(np.abs(times - (start + duration / 2))))
    np.testing.assert_allclose(v[mid], amp, rtol=1e-12)
    assert np.max(np.abs(v)) == pytest.approx(3.0)

    inside = np.flatnonzero(~before & ~after)
    first, last = inside[0], inside[-1]
    # Symmetric about the midpoint.
    for k in range(1, mid - first):
        np.testing.assert_allclose(v[mid - k], v[mid + k], atol=1e-12)
    # Monotone in the first half: |v| grows in the direction of the amplitude.
    x_first_half = v[first : mid + 1, 0]
    assert np.all(np.diff(x_first_half) > 0.0)
    assert last > mid


def test_constant_wind() -> None:
    wind = ConstantWind((1.0, -2.0, 0.25))
    wind.reset(np.random.default_rng(0))
    for t in (0.0, 0.5, 100.0):
        np.testing.assert_array_equal(wind.velocity(t), (1.0, -2.0, 0.25))
    # Callers cannot corrupt the stored wind through the returned array.
    out = wind.velocity(100.0)
    out[:] = 0.0
    np.testing.assert_array_equal(wind.velocity(100.0), (1.0, -2.0, 0.25))


def test_scheduled_wind_steps_at_its_times() -> None:
    # Changes given out of order are taken in time order.
    wind = ScheduledWind((1.0, 0.0, 0.0), [(2.0, (0.0, 0.0, 1.0)), (1.0, (0.0, 3.0, 0.0))])
    wind.reset(np.random.default_rng(0))
    expected = {0.0: (1, 0, 0), 0.999: (1, 0, 0), 1.0: (0, 3, 0), 1.5: (0, 3, 0), 2.5: (0, 0, 1)}
    for t, v in expected.items():
        np.testing.assert_array_equal(wind.velocity(t), v)
    # A clock that sums 1/240 s steps reaches 1.0 s a few ulp short: it still counts.
    wind.reset(np.random.default_rng(0))
    t = sum([DT] * 240)
    assert t < 1.0
    np.testing.assert_array_equal(wind.velocity(t), (0, 3, 0))
    # A reset starts again from the initial wind.
    wind.reset(np.random.default_rng(0))
    np.testing.assert_array_equal(wind.velocity(0.5), (1, 0, 0))
    # A jump over several changes lands on the last one.
    wind.reset(np.random.default_rng(0))
    np.testing.assert_array_equal(wind.velocity(10.0), (0, 0, 1))


# ------------------------------------------------------------------------------ seeding


def _composite() -> CompositeWind:
    return CompositeWind(
        [
            ConstantWind((1.0, 0.0, 0.0)),
            Gust(0.5, 1.0, (0.0, 2.0, 0.0)),
            DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT),
        ]
    )


def test_same_seed_same_wind_and_force() -> None:
    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        wind = _composite()
        force = GaussianForce()
        wind.reset(np.random.default_rng(seed))
        force.reset(np.random.default_rng(seed))
        w = _sample(wind, 600)
        f = np.array([force.force(k * DT) for k in range(600)])
        return w, f

    w1, f1 = run(11)
    w2, f2 = run(11)
    w3, f3 = run(12)
    np.testing.assert_array_equal(w1, w2)
    np.testing.assert_array_equal(f1, f2)
    assert not np.allclose(w1, w3)
    assert not np.allclose(f1, f3)

    # Re-resetting the same object with the same seed reproduces the sequence too.
    wind = _composite()
    wind.reset(np.random.default_rng(11))
    first = _sample(wind, 600)
    wind.reset(np.random.default_rng(11))
    np.testing.assert_array_equal(_sample(wind, 600), first)
    np.testing.assert_array_equal(first, w1)


def test_composite_appending_a_component_keeps_the_others() -> None:
    def dryden() -> DrydenTurbulence:
        return DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT)

    alone = CompositeWind([dryden()])
    extended = CompositeWind([dryden(), ConstantWind((0.0, 0.0, -1.0))])
    alone.reset(np.random.default_rng(3))
    extended.reset(np.random.default_rng(3))
    difference = _sample(extended, 300) - _sample(alone, 300)
    np.testing.assert_allclose(difference, np.broadcast_to([0.0, 0.0, -1.0], (300, 3)))


def test_composite_components_get_independent_streams() -> None:
    a = DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT)
    b = DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT)
    wind = CompositeWind([a, b])
    wind.reset(np.random.default_rng(9))
    total = _sample(wind, 300)
    a.reset(np.random.default_rng(9).spawn(2)[0])
    b.reset(np.random.default_rng(9).spawn(2)[1])
    ya, yb = _sample(a, 300), _sample(b, 300)
    assert not np.allclose(ya, yb)
    np.testing.assert_allclose(total, ya + yb, atol=1e-15)


def test_composite_rejects_non_components() -> None:
    with pytest.raises(ConfigError, match=r"components\[1\]"):
        CompositeWind([ConstantWind((0.0, 0.0, 0.0)), object()])  # type: ignore[list-item]


# ------------------------------------------------------------------------------ GaussianForce


def test_gaussian_force_statistics_and_hold() -> None:
    sigma, mean = 0.006, np.array([0.01, -0.02, 0.0])
    gf = GaussianForce(sigma_n=sigma, period_s=1.0 / 48.0, mean_n=mean)
    gf.reset(np.random.default_rng(42))
    n_periods, substeps = 20_000, 5  # 240 Hz physics, 48 Hz control
    f = np.array([gf.force(k * DT) for k in range(n_periods * substeps)])
    f = f.reshape(n_periods, substeps, 3)

    # Constant within each control period, new value in the next.
    assert np.all(f == f[:, :1, :])
    per_period = f[:, 0, :]
    assert np.all(per_period[1:] != per_period[:-1])

    np.testing.assert_allclose(per_period.std(axis=0), sigma, rtol=0.05)
    np.testing.assert_allclose(per_period.mean(axis=0), mean, atol=5 * sigma / n_periods**0.5)
    assert np.all(np.abs(np.corrcoef(per_period.T)[np.triu_indices(3, 1)]) < 0.05)


def test_gaussian_force_query_pattern_does_not_change_samples() -> None:
    a, b = GaussianForce(), GaussianForce()
    a.reset(np.random.default_rng(8))
    b.reset(np.random.default_rng(8))
    dense = np.array([a.force(k / 48.0) for k in range(1000)])
    for k in range(0, 1000, 13):  # skipped periods are still drawn
        np.testing.assert_array_equal(b.force(k / 48.0), dense[k])


def test_gaussian_force_period_index_tolerates_rounding() -> None:
    # 0.3 / 0.1 evaluates to 2.9999999999999996: t = 0.3 s must still be in period 3.
    gf = GaussianForce(period_s=0.1)
    gf.reset(np.random.default_rng(1))
    in_period_2 = gf.force(0.25)
    start_of_3 = gf.force(0.3)
    assert not np.array_equal(start_of_3, in_period_2)
    np.testing.assert_array_equal(gf.force(0.35), start_of_3)


def test_gaussian_force_zero_sigma_is_the_mean() -> None:
    gf = GaussianForce(sigma_n=0.0, mean_n=(0.0, 0.0, -0.001))
    gf.reset(np.random.default_rng(0))
    np.testing.assert_array_equal(gf.force(0.3), (0.0, 0.0, -0.001))


# ------------------------------------------------------------------------------ drag


def test_default_drag_coeffs_match_hover_rotor_drag() -> None:
    # gym-pybullet-drones: k * sum(omega) with 4 rotors at the hover speed of a 27 g Crazyflie.
    hover_rpm = math.sqrt(CRAZYFLIE.hover_thrust / CRAZYFLIE.kf)
    sum_omega = 4 * hover_rpm * 2 * math.pi / 60
    expected = np.array([9.1785e-7, 9.1785e-7, 10.311e-7]) * sum_omega
    np.testing.assert_allclose(DEFAULT_DRAG_COEFFS, expected, rtol=3e-3)
    np.testing.assert_array_equal(LinearDrag().coeffs, DEFAULT_DRAG_COEFFS)


def test_rotor_drag_at_hover_equals_the_default_linear_drag() -> None:
    rotor = RotorDrag(CRAZYFLIE.kf)
    np.testing.assert_array_equal(rotor.coeffs, (9.1785e-7, 9.1785e-7, 10.311e-7))
    hover = CRAZYFLIE.hover_input()
    # Σω = 4 · 2π/60 · sqrt(F / kf) rad/s.
    expected_sum = 4 * 2 * math.pi / 60 * math.sqrt(CRAZYFLIE.hover_thrust / CRAZYFLIE.kf)
    assert rotor.rotor_speed_sum(hover) == pytest.approx(expected_sum, rel=1e-12)
    q, _ = np.linalg.qr(np.random.default_rng(5).standard_normal((3, 3)))
    for rotation in (np.eye(3), q * np.sign(np.linalg.det(q))):
        v = np.array([1.5, -2.0, 0.7])
        np.testing.assert_allclose(
            rotor.force(rotation, v, hover), LinearDrag().force(rotation, v), rtol=1e-2
        )


def test_rotor_drag_grows_with_rotor_speed_and_acts_along_body_axes() -> None:
    rotor = RotorDrag(CRAZYFLIE.kf, coeffs=(1e-6, 2e-6, 3e-6))
    hover = CRAZYFLIE.hover_input()
    v = np.array([1.0, 1.0, 1.0])
    base = rotor.force(np.eye(3), v, hover)
    sum_omega = rotor.rotor_speed_sum(hover)
    np.testing.assert_allclose(base, np.array([1e-6, 2e-6, 3e-6]) * sum_omega, rtol=1e-12)
    # Four times the thrust: twice the rotor speed, twice the drag.
    np.testing.assert_allclose(rotor.force(np.eye(3), v, 4 * hover), 2 * base, rtol=1e-12)
    # One motor at zero thrust drops its rotor from the sum.
    one_off = np.r_[0.0, hover[1:]]
    np.testing.assert_allclose(rotor.force(np.eye(3), v, one_off), 0.75 * base, rtol=1e-12)
    yaw90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    f = rotor.force(yaw90, np.array([1.0, 0.0, 0.0]), hover)  # world x is body -y
    np.testing.assert_allclose(f, [2e-6 * sum_omega, 0.0, 0.0], atol=1e-18)
    assert ROTOR_DRAG_COEFFS == (9.1785e-7, 9.1785e-7, 10.311e-7)


def test_rotor_drag_needs_the_thrusts() -> None:
    rotor = RotorDrag(CRAZYFLIE.kf)
    with pytest.raises(ValueError, match="thrusts"):
        rotor.force(np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="thrusts"):
        rotor.force(np.eye(3), np.zeros(3), np.array([0.1, 0.1, np.nan, 0.1]))
    # The linear law takes them and ignores them.
    drag = LinearDrag()
    v = np.array([1.0, 0.0, 0.0])
    np.testing.assert_array_equal(drag.force(np.eye(3), v, np.ones(4)), drag.force(np.eye(3), v))


def test_linear_drag_identity_rotation() -> None:
    drag = LinearDrag(coeffs=(1.0, 2.0, 3.0))
    v = np.array([0.5, -1.0, 2.0])
    np.testing.assert_allclose(drag.force(np.eye(3), v), [0.5, -2.0, 6.0])


def test_linear_drag_yaw_90_swaps_x_and_y_coefficients() -> None:
    drag = LinearDrag(coeffs=(1.0, 2.0, 3.0))
    # Yaw +90°: body x points along world y, body y along world -x.
    yaw90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(drag.force(yaw90, np.array([1.0, 0.0, 0.0])), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(drag.force(yaw90, np.array([0.0, 1.0, 0.0])), [0.0, 1.0, 0.0])
    np.testing.assert_allclose(drag.force(yaw90, np.array([1.0, 1.0, 1.0])), [2.0, 1.0, 3.0])


def test_linear_drag_acts_along_body_axes_for_any_rotation() -> None:
    coeffs = np.array([1.0, 2.0, 3.0])
    drag = LinearDrag(coeffs=coeffs)
    q, _ = np.linalg.qr(np.random.default_rng(4).standard_normal((3, 3)))
    rotation = q * np.sign(np.linalg.det(q))  # proper rotation, body -> world
    for i in range(3):
        body_axis_in_world = rotation[:, i]
        np.testing.assert_allclose(
            drag.force(rotation, body_axis_in_world), coeffs[i] * body_axis_in_world, atol=1e-12
        )


def test_drag_pushes_along_the_wind_for_a_vehicle_at_rest() -> None:
    drag = LinearDrag(quadratic=0.01)
    rng = np.random.default_rng(0)
    wind = np.array([3.0, -1.0, 0.5])
    vehicle_velocity = np.zeros(3)
    for _ in range(10):
        q, _ = np.linalg.qr(rng.standard_normal((3, 3)))  # random orthonormal rotation
        f = drag.force(q, wind - vehicle_velocity)
        assert np.dot(f, wind) > 0.0
    # Quadratic term alone (zero linear coefficients): 0.01 * |v| * v.
    quad = LinearDrag(coeffs=(0.0, 0.0, 0.0), quadratic=0.01)
    np.testing.assert_allclose(
        quad.force(np.eye(3), wind), 0.01 * np.linalg.norm(wind) * wind, rtol=1e-12
    )


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda: DrydenTurbulence((-0.1, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT), "sigma"),
        (lambda: DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 0.0, 3.0), 3.0, DT), "length_scale"),
        (lambda: DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 0.0, DT), "airspeed"),
        (lambda: DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), math.nan, DT), "airspeed"),
        (lambda: DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, -DT), "dt"),
        (lambda: DrydenTurbulence((0.5, 0.4), (7.8, 7.8, 3.0), 3.0, DT), "sigma"),
        (lambda: DrydenTurbulence.mil_f_8785c(-1.0, 3.0, 3.0, DT), "w20"),
        (lambda: GaussianForce(sigma_n=-0.006), "sigma_n"),
        (lambda: GaussianForce(period_s=0.0), "period_s"),
        (lambda: GaussianForce(mean_n=(0.0, math.nan, 0.0)), "mean_n"),
        (lambda: Gust(1.0, 0.0, (1.0, 0.0, 0.0)), "duration_s"),
        (lambda: Gust(math.inf, 1.0, (1.0, 0.0, 0.0)), "start_s"),
        (lambda: Gust(1.0, 1.0, (1.0, 0.0)), "amplitude"),
        (lambda: ConstantWind((1.0, 2.0)), "velocity"),
        (lambda: ConstantWind((1.0, math.nan, 0.0)), "velocity"),
        (lambda: ConstantWind("abc"), "velocity"),  # type: ignore[arg-type]
        (lambda: LinearDrag(coeffs=(1.0, -1.0, 1.0)), "coeffs"),
        (lambda: LinearDrag(quadratic=-0.1), "quadratic"),
        (lambda: RotorDrag(0.0), "kf"),
        (lambda: RotorDrag(3e-10, coeffs=(1e-7, -1e-7, 1e-7)), "coeffs"),
        (lambda: ScheduledWind((1.0, 0.0)), "velocity"),
        (lambda: ScheduledWind((1.0, 0.0, 0.0), [(1.0, (1.0, 2.0))]), "velocity"),
        (lambda: ScheduledWind((1.0, 0.0, 0.0), [(math.nan, (1.0, 2.0, 0.0))]), "time"),
    ],
)
def test_bad_parameters_raise_config_error_naming_them(
    make: Callable[[], object], name: str
) -> None:
    with pytest.raises(ConfigError, match=rf"\b{name}\b.*got"):
        make()


def test_config_error_message_shows_the_value() -> None:
    with pytest.raises(ConfigError, match=r"-0\.25"):
        GaussianForce(sigma_n=-0.25)


@pytest.mark.parametrize(
    "make",
    [
        lambda: DrydenTurbulence((0.5, 0.4, 0.3), (7.8, 7.8, 3.0), 3.0, DT),
        lambda: Gust(0.0, 1.0, (1.0, 0.0, 0.0)),
        lambda: ConstantWind((1.0, 0.0, 0.0)),
        lambda: ScheduledWind((1.0, 0.0, 0.0), [(0.7, (0.0, 1.0, 0.0))]),
        _composite,
    ],
)
def test_wind_time_going_backwards_raises(make: Callable[[], WindComponent]) -> None:
    wind = make()
    wind.reset(np.random.default_rng(0))
    wind.velocity(1.0)
    wind.velocity(1.0 - 1e-13)  # float rounding is tolerated
    with pytest.raises(ValueError, match=r"\bt\b.*backwards"):
        wind.velocity(0.5)
    # A reset starts a new episode at t = 0.
    wind.reset(np.random.default_rng(0))
    wind.velocity(0.0)


def test_force_time_going_backwards_and_nan_raise() -> None:
    gf = GaussianForce()
    gf.reset(np.random.default_rng(0))
    gf.force(1.0)
    with pytest.raises(ValueError, match=r"\bt\b.*backwards"):
        gf.force(0.9)
    with pytest.raises(ValueError, match=r"\bt\b"):
        gf.force(math.nan)


def test_drag_rejects_bad_shapes() -> None:
    drag = LinearDrag()
    with pytest.raises(ValueError, match="rotation"):
        drag.force(np.eye(2), np.zeros(3))
    with pytest.raises(ValueError, match="airspeed_world"):
        drag.force(np.eye(3), np.array([1.0, math.nan, 0.0]))
