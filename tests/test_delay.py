"""A command delay the controllers are told: the commands in flight, the MPC, the estimator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.control.delay import CommandDelay, delay_steps
from mpc_pinn.control.estimator import EstimatorConfig, KalmanEstimator
from mpc_pinn.control.mpc import MPCController
from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.scenario import Scenario
from mpc_pinn.world.sensors import SensorConfig
from mpc_pinn.world.trajectories import make_trajectory

DT, N = 1.0 / 48.0, 5
H = DT / N


def _u(i: float) -> np.ndarray:
    return np.full(4, float(i))


def test_delay_in_physics_steps_rounds_a_near_value_and_refuses_a_far_one() -> None:
    assert delay_steps(0.0208, H) == 5  # 4.992 steps
    assert delay_steps(7 * H, H) == 7
    with pytest.raises(ConfigError, match="not a whole number of physics steps"):
        delay_steps(0.0229, H)  # 5.5 steps
    with pytest.raises(ConfigError, match=">= 0"):
        delay_steps(-H, H)


@pytest.mark.parametrize(
    ("steps", "ahead", "acting"),
    [
        (5, [(3, 5)], [(3, 5)]),  # one period: u_{k-1} ahead; u_{k-1} acts over period k
        (10, [(2, 5), (3, 5)], [(2, 5)]),
        (7, [(2, 2), (3, 5)], [(2, 2), (3, 3)]),  # 1 period + 2 steps
        (2, [(3, 2)], [(3, 2), (4, 3)]),  # under a period: u_k acts from step 2 of its period
    ],
)
def test_commands_in_flight_and_acting(
    steps: int, ahead: list[tuple[int, int]], acting: list[tuple[int, int]]
) -> None:
    line = CommandDelay(steps * H, DT, N, _u(0))
    for i in (1, 2, 3):  # commands u_1, u_2, u_3 sent; now at the step of u_4
        line.push(_u(i))
    assert [(float(u[0]), k) for u, k in line.ahead()] == ahead
    line.push(_u(4))
    assert [(float(u[0]), k) for u, k in line.acting()] == acting
    mean = sum(v * k for v, k in acting) / N
    assert line.effective()[0] == pytest.approx(mean)


def _controller(delay_s: float) -> MPCController:
    params = dataclasses.replace(CRAZYFLIE, command_delay_s=delay_s)
    traj = make_trajectory("hover")
    return MPCController(traj, params, DT)


def test_the_mpc_predicts_over_the_commands_in_flight_physics_step_by_step() -> None:
    """D = 1 period + 2 steps: the state at t + D is the nominal plant stepped over what flies."""
    ctrl = _controller(7 * H)
    assert ctrl.delay is not None and (ctrl.delay.periods, ctrl.delay.extra) == (1, 2)
    hover = CRAZYFLIE.hover_input()
    sent = [hover + np.array([0.004, -0.002, 0.003, 0.0]), hover + np.array([0.0, 0.003, 0, 0.002])]
    for u in sent:
        ctrl.delay.push(u)
    x = make_state(vel=np.array([0.3, -0.1, 0.2]), omega=np.array([0.5, -0.4, 0.2]))
    one_step = NominalModel(CRAZYFLIE, H, "plant", 1, horizon=1, jit=False)
    expected = x
    for u, steps in ((sent[0], 2), (sent[1], 5)):
        for _ in range(steps):
            expected = one_step.step(expected, u)
    got = ctrl.through_delay(x)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert np.linalg.norm(got[7:] - x[7:]) > 1e-3  # it did move
    ctrl.close()


def test_without_a_told_delay_the_mpc_has_none() -> None:
    ctrl = _controller(0.0)
    assert ctrl.delay is None
    ctrl.close()


def test_the_kalman_estimator_moves_its_motors_a_told_delay_after_the_command() -> None:
    """Thrust up at t = 0, no measurements: the climb starts D after the command, not at once."""
    sensor = SensorConfig(kind="full")
    estimates = {}
    for steps in (0, 5):
        params = dataclasses.replace(CRAZYFLIE, command_delay_s=steps * H)
        est = KalmanEstimator(EstimatorConfig(kind="kalman"), sensor, params, 240.0)
        est.reset(0.0, make_state(pos=np.array([0.0, 0.0, 1.0])))
        est.command(0.0, CRAZYFLIE.hover_input() * 1.2)
        estimates[steps] = [est.update(k * H, [])[9] for k in (5, 10)]
    assert estimates[0][0] > 1e-3  # climbing after one period
    assert estimates[5][0] == pytest.approx(0.0, abs=1e-12)  # still at hover thrust
    assert estimates[5][1] == pytest.approx(estimates[0][0], rel=1e-9)  # one period later


def _delayed(scenario: str, steps: int, told: bool) -> Scenario:
    sc = mp.load_scenario(scenario)
    sim = dataclasses.replace(sc.sim, command_delay_steps=steps)
    model = dataclasses.replace(sc.model, command_delay_s=steps * H if told else 0.0)
    return dataclasses.replace(sc, sim=sim, model=model)


def test_told_one_period_of_delay_dob_flies_where_untold_it_tips_over() -> None:
    """lemniscate_real with 5 physics steps (one control period) of command delay, seed 1, 6 s.

    Untold, the motor lag identification takes the delay for a slower motor and the flight
    degrades; without it, the vehicle tips over.
    """
    told = mp.fly(_delayed("lemniscate_real", 5, True), "dob", seed=1, duration_s=6.0)
    assert not told.crashed, told.crash_reason
    assert told.summary()["pos_rmse_m"] < 0.04
    untold = mp.fly(_delayed("lemniscate_real", 5, False), "dob", seed=1, duration_s=6.0)
    assert not untold.crashed, untold.crash_reason
    assert untold.controller_summary["motor_tau_id_ms"] > 45.0
    blind = mp.fly(
        _delayed("lemniscate_real", 5, False),
        "dob",
        seed=1,
        duration_s=6.0,
        overrides={"actuator.identify": False},
    )
    assert blind.crashed


def test_told_two_periods_of_delay_the_pid_flies_where_untold_it_tips_over() -> None:
    """lemniscate_real with 10 physics steps of delay, seed 1, 4 s (untold: a crash at 1.8 s)."""
    told = mp.fly(_delayed("lemniscate_real", 10, True), "pid", seed=1, duration_s=4.0)
    assert not told.crashed, told.crash_reason
    assert told.summary()["pos_rmse_m"] < 0.05
    untold = mp.fly(_delayed("lemniscate_real", 10, False), "pid", seed=1, duration_s=4.0)
    assert untold.crashed


def test_the_mpcs_fallback_pid_knows_the_commands_the_mpc_sent() -> None:
    ctrl = _controller(5 * H)
    x = make_state(pos=np.array([0.0, 0.0, 1.0]))
    ctrl.reset(0.0, x)
    sent = [ctrl.step(k * DT, x) for k in range(3)]
    pid_delay = ctrl._fallback_pid.delay
    assert pid_delay is not None
    np.testing.assert_array_equal(pid_delay.ahead()[-1][0], sent[-1])
    ctrl.close()
