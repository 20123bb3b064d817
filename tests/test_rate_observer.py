"""The angular-acceleration disturbance: the model's E_α, dob's rate observer, a motor loss."""

from __future__ import annotations

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.control.controller import Transition
from mpc_pinn.control.parts import Observer, ObserverConfig
from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import OMEGA, make_state

DT = 1.0 / 48.0


def test_an_angular_acceleration_moves_the_rates_by_dt_per_rad_s2() -> None:
    model = NominalModel(CRAZYFLIE, DT, "plant", 5, horizon=2, jit=False)
    x, u = make_state(pos=np.array([0.0, 0.0, 1.0])), CRAZYFLIE.hover_input()
    alpha = np.array([3.0, -2.0, 1.0])
    moved = model.step(x, u, alpha=alpha) - model.step(x, u)
    np.testing.assert_allclose(moved[OMEGA], DT * alpha, rtol=1e-3)  # and ω × Jω
    np.testing.assert_allclose(model.rate_disturbance_matrix[OMEGA], DT * np.eye(3), rtol=1e-9)
    np.testing.assert_allclose(model.rate_disturbance_matrix @ alpha, moved, atol=1e-5)


def test_the_rate_observer_finds_a_steady_angular_acceleration() -> None:
    model = NominalModel(CRAZYFLIE, DT, "plant", 5, horizon=2, jit=False)
    obs = Observer(ObserverConfig(gain=0.2, rate_gain=0.2))
    obs.bind(model.disturbance_matrix, DT, CRAZYFLIE.mass, "test", model.rate_disturbance_matrix)
    true_alpha = np.array([40.0, -25.0, 10.0])  # a motor's lost torque over the inertia
    x, u = make_state(pos=np.array([0.0, 0.0, 1.0])), CRAZYFLIE.hover_input()
    x_next = model.step(x, u, alpha=true_alpha)
    for k in range(60):
        obs.observe(Transition(k * DT, x, u, x_next), lambda tr: model.step(tr.x, tr.u))
    np.testing.assert_allclose(obs.rate_estimate(), true_alpha, rtol=1e-3)
    off = Observer(ObserverConfig(gain=0.2))  # rate_gain 0: none estimated
    off.bind(model.disturbance_matrix, DT, CRAZYFLIE.mass, "test", model.rate_disturbance_matrix)
    off.observe(Transition(0.0, x, u, x_next), lambda tr: model.step(tr.x, tr.u))
    np.testing.assert_array_equal(off.rate_estimate(), 0.0)


@pytest.mark.parametrize(
    ("controller", "key", "value"),
    [("dob", "observer.rate_gain", 0.2), ("offset-free", "offset_free.rate_walk", 20.0)],
)
def test_after_a_motor_loses_30_percent_an_angular_acceleration_estimate_brings_it_back(
    controller: str, key: str, value: float
) -> None:
    """square_motor_loss (motor 0 at 70% from 4 s), seed 1, 8 s: the error after the loss.

    Without an angular-acceleration estimate (dob's rate observer, offset-free's rate states in
    its Kalman filter) the controller is left some 25 cm off the track; with it, back within cm,
    and the estimate logged per step is the torque's.
    """
    errors = {}
    for setting in (0.0, value):
        log = mp.fly(
            "square_motor_loss", controller, seed=1, duration_s=8.0, overrides={key: setting}
        )
        err = np.linalg.norm(log.x[:, :3] - log.x_ref[:, :3], axis=1)
        errors[setting] = float(np.sqrt(np.mean(err[6 * 48 :] ** 2)))  # from 6 s on
        if setting:
            assert np.abs(log.info["alpha_hat_x"][6 * 48 :]).mean() > 1.0
    assert errors[0.0] > 0.15
    assert errors[value] < 0.05, errors
