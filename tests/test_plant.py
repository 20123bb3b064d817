"""The plant differs from the nominal model: factors, motor gains, COM offset, battery, events."""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb
import pytest

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.forces import GaussianForce
from mpc_pinn.world.plant import (
    GROUND_EFFECT_COEFF,
    GROUND_EFFECT_H_CLIP_M,
    PROP_RADIUS_M,
    BatterySag,
    MassEvent,
    PlantConfig,
    draw_motor_gains,
    ground_effect_ratio,
    plant_params,
)
from mpc_pinn.world.simulator import QuadSim, SimConfig

DT = 1.0 / 48.0
H = 1.0 / 240.0
G = CRAZYFLIE.gravity
HOVER = CRAZYFLIE.hover_input()


def fly(sim: QuadSim, u: np.ndarray, steps: int, seed: int = 0, z: float = 1.0) -> list:
    sim.reset(seed, make_state(pos=[0, 0, z]))
    return [sim.step(u) for _ in range(steps)]


# ------------------------------------------------------------------------------ config


def test_default_plant_is_the_nominal_vehicle() -> None:
    plant = plant_params(CRAZYFLIE, PlantConfig())
    assert plant == CRAZYFLIE and PlantConfig().nominal_motors


def test_plant_params_scale_mass_inertia_and_arm_but_not_the_motors() -> None:
    config = PlantConfig(mass_factor=1.2, inertia_factor=(1.1, 1.2, 1.3), arm_factor=0.9)
    plant = plant_params(CRAZYFLIE, config)
    assert plant.mass == pytest.approx(1.2 * CRAZYFLIE.mass, rel=1e-15)
    np.testing.assert_allclose(plant.inertia, np.array(CRAZYFLIE.inertia) * [1.1, 1.2, 1.3])
    assert plant.arm == pytest.approx(0.9 * CRAZYFLIE.arm, rel=1e-15)
    # Same motors: a heavier plant has the same maximum thrust, so a lower thrust-to-weight.
    assert plant.max_thrust == pytest.approx(CRAZYFLIE.max_thrust, rel=1e-14)
    assert plant.thrust_to_weight == pytest.approx(CRAZYFLIE.thrust_to_weight / 1.2)
    assert plant.kf == CRAZYFLIE.kf and plant.km == CRAZYFLIE.km
    assert CRAZYFLIE.mass == 0.027  # the nominal object is untouched


def test_scalar_inertia_factor_applies_to_all_axes() -> None:
    assert PlantConfig(inertia_factor=1.5).inertia_factor == (1.5, 1.5, 1.5)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"mass_factor": 0.0}, "mass_factor"),
        ({"mass_factor": math.nan}, "mass_factor"),
        ({"arm_factor": -1.0}, "arm_factor"),
        ({"inertia_factor": (1.0, 0.0, 1.0)}, "inertia_factor"),
        ({"inertia_factor": (1.0, 1.0)}, "inertia_factor"),
        ({"motor_gains": (1.0, 1.0, 1.0)}, "motor_gains"),
        ({"motor_gains": (1.0, 1.0, -0.1, 1.0)}, "motor_gains"),
        ({"motor_gain_spread": 1.0}, "motor_gain_spread"),
        ({"motor_gain_spread": -0.1}, "motor_gain_spread"),
        ({"com_offset_m": (0.0, math.inf, 0.0)}, "com_offset_m"),
    ],
)
def test_bad_plant_config_is_refused_naming_the_field(kwargs: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=rf"PlantConfig\.{name}.*got"):
        PlantConfig(**kwargs)


def test_a_plant_too_heavy_to_hover_is_refused() -> None:
    with pytest.raises(ConfigError, match="thrust_to_weight"):
        plant_params(CRAZYFLIE, PlantConfig(mass_factor=2.5))


def test_motor_gain_draw_is_seeded_and_in_range() -> None:
    config = PlantConfig(motor_gains=(1.0, 0.9, 1.1, 1.0), motor_gain_spread=0.05)
    a = draw_motor_gains(config, np.random.default_rng(1))
    b = draw_motor_gains(config, np.random.default_rng(1))
    c = draw_motor_gains(config, np.random.default_rng(2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    extra = a / np.array(config.motor_gains)
    assert np.all((extra >= 0.95) & (extra <= 1.05)) and np.ptp(extra) > 0
    # Without a spread the gains are the given ones and nothing is drawn.
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(
        draw_motor_gains(PlantConfig(motor_gains=(1, 2, 3, 4)), rng), [1, 2, 3, 4]
    )
    assert rng.random() == np.random.default_rng(3).random()


def test_ground_effect_ratio_follows_the_formula_and_clips() -> None:
    # gym-pybullet-drones: 1 + C (r / 4h)^2, C = 11.36859, r = 2.31348e-2 m.
    assert ground_effect_ratio(0.06) == pytest.approx(1 + 11.36859 * (2.31348e-2 / 0.24) ** 2)
    assert float(ground_effect_ratio(0.06)) == pytest.approx(1.1056, abs=1e-4)
    assert GROUND_EFFECT_H_CLIP_M == pytest.approx(0.0378, abs=1e-4)
    top = 1 + GROUND_EFFECT_COEFF * (PROP_RADIUS_M / (4 * GROUND_EFFECT_H_CLIP_M)) ** 2
    np.testing.assert_allclose(ground_effect_ratio([0.01, -0.2, GROUND_EFFECT_H_CLIP_M]), top)
    heights = np.array([0.05, 0.1, 0.3, 1.0])
    ratios = ground_effect_ratio(heights)
    assert np.all(np.diff(ratios) < 0) and ratios[-1] - 1 < 1e-3


def test_battery_gain_over_time() -> None:
    linear = BatterySag(gain_start=1.0, gain_end=0.8, duration_s=100.0)
    assert [linear.gain(t) for t in (0.0, 50.0, 100.0, 500.0)] == pytest.approx([1, 0.9, 0.8, 0.8])
    late = BatterySag(gain_start=1.0, gain_end=0.8, duration_s=100.0, shape=2.0)
    assert late.gain(50.0) == pytest.approx(1.0 - 0.2 * 0.25)
    assert not BatterySag().active and linear.active
    with pytest.raises(ConfigError, match="duration_s"):
        BatterySag(duration_s=0.0)
    with pytest.raises(ConfigError, match="gain_end"):
        BatterySag(gain_end=-0.5)


def test_mass_event_is_checked() -> None:
    with pytest.raises(ConfigError, match="at_s"):
        MassEvent(at_s=-1.0, mass_factor=1.1)
    with pytest.raises(ConfigError, match="mass_factor"):
        MassEvent(at_s=1.0, mass_factor=0.0)


# ------------------------------------------------------------------------------ in the plant


def test_plant_factors_reach_pybullet_and_the_physics() -> None:
    config = PlantConfig(mass_factor=1.1, inertia_factor=(1.2, 1.3, 1.4), arm_factor=1.05)
    with QuadSim(plant=config) as sim:
        ((x1, _),) = fly(sim, HOVER, 1)
        info = pb.getDynamicsInfo(sim._body, -1, physicsClientId=sim._client)
        assert info[0] == pytest.approx(1.1 * CRAZYFLIE.mass)
        np.testing.assert_allclose(info[2], np.array(CRAZYFLIE.inertia) * [1.2, 1.3, 1.4])
        # Nominal hover thrust on a 10% heavier vehicle: a = 4 F / m - g.
        a = 4 * CRAZYFLIE.hover_thrust / (1.1 * CRAZYFLIE.mass) - G
        assert x1[9] == pytest.approx(a * DT, rel=1e-9)
        np.testing.assert_allclose(sim._rotor_arm, 1.05 * CRAZYFLIE.rotor_positions, rtol=1e-15)


def test_motor_gains_multiply_the_actual_thrust() -> None:
    gains = (1.1, 1.0, 0.9, 1.0)
    with QuadSim(plant=PlantConfig(motor_gains=gains)) as sim:
        ((_, info),) = fly(sim, np.full(4, 0.07), 1)
    np.testing.assert_allclose(info.applied_thrust, 0.07 * np.array(gains), rtol=1e-14)


def test_motor_gain_spread_is_drawn_from_the_third_seed_child_only() -> None:
    config = PlantConfig(motor_gains=(1.0, 0.95, 1.0, 1.05), motor_gain_spread=0.1)
    force = GaussianForce(sigma_n=0.004)
    with (
        QuadSim(plant=config, force_disturbance=force) as spread,
        QuadSim(force_disturbance=GaussianForce(sigma_n=0.004)) as plain,
    ):
        steps = fly(spread, HOVER, 3, seed=11)
        expected = np.array(config.motor_gains) * np.random.default_rng(
            np.random.SeedSequence(11).spawn(3)[2]
        ).uniform(0.9, 1.1, 4)
        np.testing.assert_array_equal(spread.motor_gains, expected)
        np.testing.assert_allclose(steps[0][1].applied_thrust, HOVER * expected, rtol=1e-14)
        # The force stream (child 1) is the one a plant without the spread sees.
        for (_, a), (_, b) in zip(steps, fly(plain, HOVER, 3, seed=11), strict=True):
            np.testing.assert_array_equal(a.external_force, b.external_force)
        fly(spread, HOVER, 1, seed=12)
        assert not np.array_equal(spread.motor_gains, expected)


def test_centre_of_mass_offset_turns_thrust_into_a_torque() -> None:
    cx = 0.002  # COM 2 mm ahead of the rotors' centre
    with QuadSim(plant=PlantConfig(com_offset_m=(cx, 0.0, 0.0))) as sim:
        x0 = sim.reset(0, make_state(pos=[0, 0, 1]))
        np.testing.assert_array_equal(x0[0:3], [0, 0, 1])  # the state is the COM's
        x1, _ = sim.step(HOVER)
    # Rotors at r - c: torque (-c) x (0, 0, T) = (0, c_x T, 0): pitch rate grows as c_x T / Iyy.
    rate = cx * CRAZYFLIE.weight / CRAZYFLIE.inertia[1] * DT
    assert x1[11] == pytest.approx(rate, rel=1e-6)
    assert abs(x1[10]) < 1e-12 and abs(x1[12]) < 1e-12


def test_battery_sag_scales_every_motor_over_time() -> None:
    battery = BatterySag(gain_start=1.0, gain_end=0.5, duration_s=1.0)
    with QuadSim(battery=battery) as sim:
        steps = fly(sim, HOVER, 60, z=10.0)
    for k in (0, 24, 47, 59):
        gain = np.mean([battery.gain(k * DT + j * H) for j in range(5)])
        np.testing.assert_allclose(steps[k][1].applied_thrust, HOVER * gain, rtol=1e-9)
    np.testing.assert_allclose(steps[59][1].applied_thrust, 0.5 * HOVER, rtol=1e-12)


def test_mass_event_changes_the_mass_at_its_time() -> None:
    u = 1.2 * HOVER
    at = 0.51  # inside control step 24 (0.5 .. 0.5208 s), before its 4th physics step
    with QuadSim(plant_events=[MassEvent(at_s=at, mass_factor=1.15)]) as sim:
        steps = fly(sim, u, 26)
        vz = np.concatenate([[0.0]] + [info.states[:, 9] for _, info in steps])
        a = np.diff(vz) / H  # acceleration of each physics step
        first_new = math.ceil(at / H - 1e-9)  # the first physics step starting at t >= at_s
        assert first_new == 123
        before, after = a[first_new - 3 : first_new], a[first_new : first_new + 3]
        # Same thrust, 15% more mass: the thrust's acceleration a + g falls by 1.15.
        np.testing.assert_allclose(before + G, 4 * u[0] / CRAZYFLIE.mass, rtol=1e-9)
        np.testing.assert_allclose(after + G, 4 * u[0] / (1.15 * CRAZYFLIE.mass), rtol=1e-9)
        info = pb.getDynamicsInfo(sim._body, -1, physicsClientId=sim._client)
        assert info[0] == pytest.approx(1.15 * CRAZYFLIE.mass) == sim.mass
        np.testing.assert_allclose(info[2], CRAZYFLIE.inertia)  # inertia kept
        fly(sim, u, 1)  # a new run starts with the initial mass
        assert pb.getDynamicsInfo(sim._body, -1, physicsClientId=sim._client)[0] == pytest.approx(
            CRAZYFLIE.mass
        )


def test_mass_event_is_relative_to_the_plant_mass_and_events_apply_in_time_order() -> None:
    events = [MassEvent(at_s=0.2, mass_factor=0.9), MassEvent(at_s=0.1, mass_factor=1.2)]
    with QuadSim(SimConfig(), plant=PlantConfig(mass_factor=1.1), plant_events=events) as sim:
        fly(sim, HOVER, 6)  # to 0.125 s
        assert sim.mass == pytest.approx(1.2 * 1.1 * CRAZYFLIE.mass)
        for _ in range(5):  # to 0.229 s
            sim.step(HOVER)
        assert sim.mass == pytest.approx(0.9 * 1.1 * CRAZYFLIE.mass)
