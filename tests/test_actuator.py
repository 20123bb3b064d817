"""Identifying the motor time constant in flight from the body rates (control/actuator.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.control.actuator import ActuatorConfig, MotorLagIdentifier
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state

DT, N = 1.0 / 48.0, 5
TOLD = dataclasses.replace(CRAZYFLIE, motor_tau_s=0.045)


def _identified(true_tau: float, inertia_factor: float, offset_torque: np.ndarray) -> float:
    """The constant the identifier flies after 8 s of random differential-thrust commands.

    The "plant" here: motors with ``true_tau``, inertia ``inertia_factor`` × nominal, a steady
    torque ``offset_torque`` (N·m) and gyro-like noise on the rates (0.02 rad/s).
    """
    ident = MotorLagIdentifier(ActuatorConfig(), TOLD, DT, N)
    rng = np.random.default_rng(3)
    lag = MotorLag(true_tau, DT, N)
    inertia = inertia_factor * np.asarray(CRAZYFLIE.inertia)
    mix = CRAZYFLIE.mixing_matrix[1:]
    f = CRAZYFLIE.hover_input()
    w = np.zeros(3)
    noise = 0.02
    u = CRAZYFLIE.hover_input()
    for k in range(int(8.0 / DT)):
        if k % 6 == 0:  # a new differential thrust every 6 periods
            u = CRAZYFLIE.hover_input() + rng.normal(0.0, 0.01, 4)
        torque = mix @ lag.mean(f, u) + offset_torque
        f = lag.end(f, u)
        w_next = w + DT * torque / inertia
        x = make_state(omega=w + rng.normal(0.0, noise, 3))
        x_next = make_state(omega=w_next + rng.normal(0.0, noise, 3))
        ident.observe(x, x_next, [(u, N)])
        w = 0.9 * w_next  # a rate loop holding the vehicle near level
    return ident.tau_s


@pytest.mark.parametrize("true_tau", [0.0225, 0.045, 0.090])
def test_it_finds_the_motors_time_constant_blind_to_inertia_and_a_steady_torque(
    true_tau: float,
) -> None:
    got = _identified(true_tau, 1.15, np.array([2e-5, -1e-5, 0.0]))
    assert abs(np.log(got / true_tau)) < np.log(1.2), f"{1e3 * got:.1f} ms for {1e3 * true_tau} ms"


def test_bad_settings_are_refused_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"ActuatorConfig\.low"):
        ActuatorConfig(low=1.5)
    with pytest.raises(ConfigError, match=r"ActuatorConfig\.candidates"):
        ActuatorConfig(candidates=1)
    with pytest.raises(ConfigError, match="needs a nominal motor_tau_s"):
        MotorLagIdentifier(ActuatorConfig(), CRAZYFLIE, DT, N)


def test_told_half_the_motor_lag_dob_identifies_it_and_flies() -> None:
    """square_tau_double (the plant's motors 90 ms, told 45), seed 1, 8 s.

    Measured: identifying, 2.5 cm and 71-97 ms identified; flying the told 45 ms, 40 cm.
    """
    on = mp.fly("square_tau_double", "dob", seed=1, duration_s=8.0)
    off = mp.fly(
        "square_tau_double", "dob", seed=1, duration_s=8.0, overrides={"actuator.identify": False}
    )
    assert not on.crashed
    assert on.controller_summary["motor_tau_id_ms"] > 60.0
    assert on.summary()["pos_rmse_m"] < 0.045
    assert off.crashed or off.summary()["pos_rmse_m"] > 3 * on.summary()["pos_rmse_m"]
