"""Motor states: the augmented model, its QP, the MPCs and the PID flying a lagging plant."""

from __future__ import annotations

import dataclasses
from functools import partial

import casadi as ca
import numpy as np
import pytest

from mpc_pinn.control.controller import Transition
from mpc_pinn.control.mpc import MPCController, MPCSettings, nominal_model
from mpc_pinn.control.pid import PIDController
from mpc_pinn.control.prediction import (
    MotorEstimate,
    MotorStateModel,
    PredictionModel,
    with_motor_states,
)
from mpc_pinn.control.qp import LTVQP, MPCConfig, MPCWeights, OSQPSettings
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.lagcheck import grid, lag_check
from mpc_pinn.experiments.metrics import summarize
from mpc_pinn.experiments.registry import make_controller
from mpc_pinn.experiments.runner import run
from mpc_pinn.vehicle.dynamics_casadi import ca_plant
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.scenario import load_scenario
from mpc_pinn.world.trajectories import Hover

DT = 1.0 / 48.0
N = 20
LAG = MotorLag(0.05, DT, 5)
# 1e-9, not test_mpc.py's 1e-10: at 1e-10 OSQP stalls on the 17-state QP (1e5 iterations,
# "solved inaccurate") while it solves the 13-state one in ~200; at 1e-9 both take ~200.
TIGHT = OSQPSettings(
    eps_abs=1e-9, eps_rel=1e-9, max_iter=100_000, polish=True, time_limit_s=0.0,
    check_termination=1, adaptive_rho=True,
)  # fmt: skip
NO_LIMIT = {"mpc.osqp.time_limit_s": 0.0}


@pytest.fixture(scope="module")
def base():
    return nominal_model(CRAZYFLIE, DT, "plant", 5, N, True)


def random_points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Brisk augmented states (17) and commands (4): thrusts spread over the motors' range."""
    q = np.concatenate([np.ones((n, 1)), rng.normal(scale=0.2, size=(n, 3))], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x = np.concatenate(
        [rng.normal(size=(n, 3)), q, rng.normal(size=(n, 3)), rng.normal(scale=2, size=(n, 3))],
        axis=1,
    )
    f = rng.uniform(0.02, 0.13, (n, 4))
    return np.concatenate([x, f], axis=1), rng.uniform(0.0, CRAZYFLIE.max_thrust, (n, 4))


def casadi_augmented(lag: MotorLag) -> ca.Function:
    """The augmented step and its Jacobians written directly in CasADi (no chain rule)."""
    z, u = ca.SX.sym("z", 17), ca.SX.sym("u", 4)
    f = z[13:]
    x_next = ca_plant(z[:13], f + lag.beta * (u - f), CRAZYFLIE, DT, 5)
    z_next = ca.vertcat(x_next, f + lag.alpha * (u - f))
    return ca.Function("aug", [z, u], [z_next, ca.jacobian(z_next, z), ca.jacobian(z_next, u)])


def central_differences(
    model: MotorStateModel, z: np.ndarray, u: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of ``model.step`` in the motor states (17, 4) and commands (17, 4)."""
    fd_f = np.stack(
        [(model.step(z + h * e, u) - model.step(z - h * e, u)) / (2 * h)
         for e in np.eye(17)[13:]], axis=1)  # fmt: skip
    fd_u = np.stack(
        [(model.step(z, u + h * e) - model.step(z, u - h * e)) / (2 * h)
         for e in np.eye(4)], axis=1)  # fmt: skip
    return fd_f, fd_u


def test_motor_state_model_linearisation_is_the_exact_jacobian(base) -> None:
    model = MotorStateModel(base, LAG)
    assert isinstance(model, PredictionModel) and model.nx == 17 and base.nx == 13
    zs, us = random_points(np.random.default_rng(1), N)
    a, b, c = model.linearize(zs, us)
    assert a.shape == (N, 17, 17) and b.shape == (N, 17, 4) and c.shape == (N, 17)
    ref = casadi_augmented(LAG)
    for k in range(N):
        z_next, a_ref, b_ref = (np.asarray(v) for v in ref(zs[k], us[k]))
        # Same expressions, another evaluation order: equal to rounding (1.4e-14 measured).
        np.testing.assert_allclose(model.step(zs[k], us[k]), z_next.ravel(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(a[k], a_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(b[k], b_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(
            a[k] @ zs[k] + b[k] @ us[k] + c[k], model.step(zs[k], us[k]), rtol=0, atol=1e-12
        )
    # Central differences of the wrapper's own step in the motor and command directions.
    h, k = 1e-7, 5
    fd_f, fd_u = central_differences(model, zs[k], us[k], h)
    # Rounding eps/h: 2.3e-10 and 5.8e-10 relative measured; 1e-8 leaves some 20 times that.
    np.testing.assert_allclose(a[k][:, 13:], fd_f, rtol=0, atol=1e-8 * np.abs(fd_f).max())
    np.testing.assert_allclose(b[k], fd_u, rtol=0, atol=1e-8 * np.abs(fd_u).max())
    assert np.abs(a[k][:13, 13:]).max() > 1.0  # thrust now moves the body through f
    # E: an acceleration moves the velocity as in the base model, never the motors.
    np.testing.assert_array_equal(model.disturbance_matrix[:13], base.disturbance_matrix)
    np.testing.assert_array_equal(model.disturbance_matrix[13:], 0.0)


def test_without_lag_the_motor_state_model_is_the_base_model(base) -> None:
    zs, us = random_points(np.random.default_rng(2), N)
    a0, b0, c0 = base.linearize(zs[:, :13].copy(), us)
    for tau in (0.0, 1e-6):  # τ = 1e-6 s: exp(−h/τ) underflows to 0, α = β = 1 exactly
        lag = MotorLag(tau, DT, 5)
        assert lag.alpha == 1.0 and lag.beta == 1.0
        model = MotorStateModel(base, lag)
        a, b, c = model.linearize(zs, us)
        # f + 1·(u − f) is u to an ulp: the body sees the command, not the motor state.
        np.testing.assert_allclose(a[:, :13, :13], a0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b[:, :13], b0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c[:, :13], c0, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(a[:, :, 13:], 0.0)
        np.testing.assert_array_equal(b[:, 13:], np.broadcast_to(np.eye(4), (N, 4, 4)))
        step = model.step(zs[0], us[0])
        np.testing.assert_allclose(step[:13], base.step(zs[0, :13], us[0]), rtol=0, atol=1e-15)
    assert with_motor_states(base, MotorLag(0.0, DT, 5)) is base
    assert with_motor_states(base, None) is base
    wrapped = with_motor_states(base, LAG)
    assert isinstance(wrapped, MotorStateModel) and with_motor_states(wrapped, LAG) is wrapped
    with pytest.raises(ConfigError, match="base model with 13 states"):
        MotorStateModel(wrapped, LAG)
    with pytest.raises(ConfigError, match="motor lag is over"):
        MotorStateModel(base, MotorLag(0.05, 1 / 100, 5))


def test_the_pinn_inside_the_motor_state_model_sees_the_mean_thrust() -> None:
    from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
    from mpc_pinn.learning.pinn_model import PINNModel

    net, _ = load_checkpoint(shipped_checkpoint("residual"))
    pinn = PINNModel(net, jit=False)
    model = MotorStateModel(pinn, LAG)
    zs, us = random_points(np.random.default_rng(3), 6)
    zs[:, 13:] = CRAZYFLIE.hover_thrust + np.random.default_rng(4).uniform(-0.01, 0.01, (6, 4))
    a, b, c = model.linearize(zs, us)
    for k in range(6):
        f_mean = LAG.mean(zs[k, 13:], us[k])
        np.testing.assert_array_equal(model.step(zs[k], us[k])[:13], pinn.step(zs[k, :13], f_mean))
        np.testing.assert_allclose(
            a[k] @ zs[k] + b[k] @ us[k] + c[k], model.step(zs[k], us[k]), rtol=0, atol=1e-12
        )
    a_p, b_p, _ = pinn.linearize(zs[:, :13].copy(), LAG.mean(zs[:, 13:], us))
    np.testing.assert_array_equal(a[:, :13, :13], a_p)
    np.testing.assert_allclose(b[:, :13], LAG.beta * b_p, rtol=1e-15, atol=0)
    np.testing.assert_allclose(a[:, :13, 13:], (1 - LAG.beta) * b_p, rtol=1e-15, atol=0)


def lqr_first_input(
    a: np.ndarray, b: np.ndarray, w: MPCWeights, z0: np.ndarray, u_prev: np.ndarray
) -> np.ndarray:
    """Finite-horizon Riccati for the MPC's cost on an nx-state model (cost on the first 13)."""
    nx, n = a.shape[0], N
    z_h = np.r_[make_state(), CRAZYFLIE.hover_input()][:nx]
    u_h = CRAZYFLIE.hover_input()
    q = np.zeros((nx, nx))
    q[:13, :13] = np.diag([*w.pos, 0.0, *w.att, *w.vel, *w.rate])
    r, rd = w.thrust * np.eye(4), w.thrust_rate * np.eye(4)
    ns = nx + 4  # the last command joins the state for the thrust-rate term
    at = np.block([[a, np.zeros((nx, 4))], [np.zeros((4, ns))]])
    bt = np.vstack([b, np.eye(4)])
    p = np.zeros((ns, ns))
    p[:nx, :nx] = w.terminal_scale * q
    s_cross = np.vstack([np.zeros((nx, 4)), -rd])
    gain = np.zeros((4, ns))
    for k in range(n - 1, -1, -1):
        qs = np.zeros((ns, ns))
        qs[:nx, :nx] = q if k >= 1 else 0.0
        qs[nx:, nx:] = rd
        h_uu = r + rd + bt.T @ p @ bt
        h_us = s_cross.T + bt.T @ p @ at
        gain = np.linalg.solve(h_uu, h_us)
        p = qs + at.T @ p @ at - h_us.T @ gain
    return u_h - gain @ np.concatenate([z0 - z_h, u_prev - u_h])


@pytest.mark.parametrize("masked", [False, True])
def test_qp_with_motor_states_equals_riccati_and_keeps_its_dynamics(base, masked: bool) -> None:
    model = MotorStateModel(base, LAG)
    w = MPCWeights()
    pattern = model.jacobian_pattern if masked else None
    qp = LTVQP(CRAZYFLIE, N, w, settings=TIGHT, nx=17, pattern=pattern)
    assert (
        qp.nz == N * 21 + 17
        and qp.n_parameters == 17 + N * (17 * 17 + 17 * 4 + 17) + (N + 1) * 13 + N * 4 + 4
    )
    u_h = CRAZYFLIE.hover_input()
    z_h = np.r_[make_state(), u_h]
    a, b, c = model.linearize(np.tile(z_h, (N, 1)), np.tile(u_h, (N, 1)))
    if masked:
        a_mask, b_mask = model.jacobian_pattern
        assert not np.any(a[:, ~a_mask]) and not np.any(b[:, ~b_mask])  # the model's zeros
        # Numbers outside the pattern are not in the QP: garbage there changes nothing.
        a, b = a + 7.0 * ~a_mask, b + 7.0 * ~b_mask
    rng = np.random.default_rng(5)
    for _ in range(3):
        dz = np.concatenate(
            [rng.normal(scale=0.01, size=3), [0.0], rng.normal(scale=0.01, size=3),
             rng.normal(scale=0.02, size=3), rng.normal(scale=0.05, size=3),
             rng.normal(scale=3e-3, size=4)]
        )  # fmt: skip
        u_prev = u_h + rng.normal(scale=1e-3, size=4)
        x_ref = np.tile(z_h[:13], (N + 1, 1))
        sol = qp.solve(qp.parameters(z_h + dz, a, b, c, x_ref, np.tile(u_h, (N, 1)), u_prev))
        assert sol.ok and sol.xs.shape == (N + 1, 17)
        assert np.all(sol.us > 1e-3) and np.all(sol.us < CRAZYFLIE.max_thrust - 1e-3)
        a0, b0 = (a[0] * a_mask, b[0] * b_mask) if masked else (a[0], b[0])
        u_lqr = lqr_first_input(a0, b0, w, z_h + dz, u_prev)
        # Polished OSQP against Riccati: 1.4e-13 N measured, on inputs moved by 5.7e-3 to 7.1e-3 N.
        np.testing.assert_allclose(sol.us[0], u_lqr, rtol=0, atol=1e-11)
        np.testing.assert_allclose(sol.xs[0], z_h + dz, rtol=0, atol=1e-12)
        nxt = np.einsum("ij,nj->ni", a0, sol.xs[:-1]) + np.einsum("ij,nj->ni", b0, sol.us) + c
        np.testing.assert_allclose(sol.xs[1:], nxt, rtol=0, atol=1e-11)  # 3.5e-13 measured
    # The motor states alone (body at hover) move the first input: the QP plans through them.
    dz = np.r_[np.zeros(13), np.full(4, 5e-3)]
    x_ref = np.tile(z_h[:13], (N + 1, 1))
    p_f = qp.parameters(z_h + dz, a, b, c, x_ref, np.tile(u_h, (N, 1)), u_h)
    assert np.abs(qp.solve(p_f).us[0] - u_h).max() > 1e-4
    with pytest.raises(ConfigError, match=r"LTVQP\.nx"):
        LTVQP(CRAZYFLIE, N, w, nx=12)
    with pytest.raises(ConfigError, match=r"LTVQP\.pattern"):
        LTVQP(CRAZYFLIE, N, w, nx=17, pattern=(np.ones((13, 13)), np.ones((13, 4))))


def test_mpc_keeps_its_motor_estimate_and_the_observer_predicts_with_it() -> None:
    params = CrazyflieParams(motor_tau_s=0.05)
    plain = MPCController(Hover(), CRAZYFLIE, DT)
    assert plain.motor is None and plain.model.nx == 13 and plain.qp.nx == 13
    assert plain.qp.pattern is None
    ctl = make_controller("dob", Hover(), params, DT)
    assert isinstance(ctl.model, MotorStateModel) and ctl.qp.nx == 17
    assert ctl.qp.pattern is not None  # the motor states' known zeros left out of the QP
    assert ctl.model.base is plain.model  # one compiled rigid-body model for every constant
    np.testing.assert_array_equal(ctl.motor.thrust, params.hover_input())
    x = make_state(pos=[0.1, 0.0, 1.0], vel=[0.0, 0.2, 0.0])
    ctl.reset(0.0, x)
    u = ctl.step(0.0, x)
    np.testing.assert_allclose(ctl.motor.thrust, LAG.end(params.hover_input(), u), rtol=1e-15)
    np.testing.assert_array_equal(ctl.motor.thrust_at_step, params.hover_input())
    # A transition exactly as the augmented model predicts it leaves d̂ at zero ...
    z = np.r_[x, params.hover_input()]
    x_next = ctl.model.step(z, u)[:13]
    ctl.observe(Transition(0.0, x, u, x_next))
    np.testing.assert_allclose(ctl.disturbance(), 0.0, rtol=0, atol=1e-12)
    # ... where the command alone (no lag) predicts another velocity: a large spurious d̂.
    no_lag = plain.model.step(x, u)[7:10]
    assert np.abs(no_lag - x_next[7:10]).max() / DT > 1e-2
    np.testing.assert_allclose(
        ctl.effective_thrust(Transition(0.0, x, u, x_next)),
        LAG.mean(params.hover_input(), u),
        rtol=1e-15,
    )
    ctl.motor.set(np.full(4, 0.07))
    np.testing.assert_array_equal(ctl.model_state(x)[13:], 0.07)
    with pytest.raises(ConfigError, match="4 finite values"):
        ctl.motor.set(np.full(3, 0.07))
    ctl.reset(0.0, x)
    np.testing.assert_array_equal(ctl.motor.thrust, params.hover_input())


def test_motor_estimate_runs_the_commands_through_the_nominal_lag() -> None:
    est = MotorEstimate(LAG, CRAZYFLIE)
    u = np.array([0.1, 0.0, 0.149, 0.05])
    est.advance(u)
    want = CRAZYFLIE.hover_input() + LAG.alpha * (u - CRAZYFLIE.hover_input())
    np.testing.assert_allclose(est.thrust, want, rtol=1e-15)
    np.testing.assert_allclose(
        est.mean_last(u), CRAZYFLIE.hover_input() + LAG.beta * (u - CRAZYFLIE.hover_input())
    )


class RecordingLearner:
    """Stands in for a controller's learner: keeps every sample pushed, hands out nothing."""

    def __init__(self) -> None:
        self.samples: list[tuple[np.ndarray, ...]] = []

    def push(self, x, u, x_next) -> bool:
        self.samples.append((x, u, x_next))
        return True

    def poll(self):
        return None

    def summary(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def test_the_learner_gets_the_effective_thrust_with_motor_states() -> None:
    from mpc_pinn.learning.config import PINNOnlineDOBSettings

    params = CrazyflieParams(motor_tau_s=0.05)
    sync = dataclasses.replace(PINNOnlineDOBSettings().learner, mode="sync")
    settings = PINNOnlineDOBSettings(learner=sync)
    ctl = make_controller("pinn-online-dob", Hover(), params, DT, settings)
    ctl.learned.learner.close()
    ctl.learned.learner = RecordingLearner()
    pinn = ctl.learned.pinn
    assert isinstance(ctl.model, MotorStateModel) and ctl.model.base is pinn
    x = make_state(pos=[0.1, 0.0, 1.0], vel=[0.0, 0.2, 0.0])
    ctl.reset(0.0, x)
    f0 = params.hover_input() + np.array([0.01, -0.01, 0.005, 0.0])
    ctl.motor.set(f0)
    u = ctl.step(0.0, x)
    x_next = pinn.step(x, LAG.mean(f0, u)) + np.r_[np.zeros(7), 0.01, 0.0, 0.0, np.zeros(3)]
    ctl.disturbance_part._d_hat = np.array([0.2, 0.0, 0.0])
    share = ctl.model.disturbance_matrix[:13] @ ctl.disturbance()
    ctl.observe(Transition(0.0, x, u, x_next))
    ((_, got_u, got_next),) = ctl.learned.learner.samples
    np.testing.assert_allclose(got_u, LAG.mean(f0, u), rtol=1e-15)
    assert np.abs(got_u - u).max() > 1e-4  # the command itself is not what acted
    np.testing.assert_array_equal(got_next, x_next - share)


def test_nominal_mpc_with_motor_states_tracks_the_square_at_50_ms() -> None:
    sc = load_scenario("square_calm")
    sc = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, motor_tau_s=0.05), duration_s=6.0)
    settings = MPCSettings(mpc=MPCConfig(osqp=OSQPSettings(time_limit_s=0.0)))
    blind = summarize(run(sc, partial(MPCController, settings=settings), params=CRAZYFLIE))
    assert blind["crashed"]  # told no lag, the MPC flips (at 1.15 s when measured)
    told = summarize(
        run(sc, partial(MPCController, settings=settings), params=CrazyflieParams(motor_tau_s=0.05))
    )
    # Measured 5.4 mm (max 7.4 mm) against 4.2 mm (5.4 mm) without any lag; about twice that.
    assert not told["crashed"] and told["fallbacks"] == 0
    assert told["pos_rmse_m"] < 0.01 and told["pos_max_m"] < 0.015


def test_motor_state_model_predicts_the_lagging_plant() -> None:
    """One-step predictions along a flown lagging plant: the 17-state model, then without lag."""
    sc = load_scenario("lemniscate_calm")
    sc = dataclasses.replace(
        sc,
        sim=dataclasses.replace(sc.sim, motor_tau_s=0.05),
        drag=dataclasses.replace(sc.drag, enabled=False),  # the lag alone: no drag to model
        duration_s=3.0,
    )
    params = CrazyflieParams(motor_tau_s=0.05)
    log = run(sc, PIDController, params=params)
    assert not log.crashed
    base = nominal_model(CRAZYFLIE, DT, "plant", 5, N, True)
    model = MotorStateModel(base, LAG)
    f = params.hover_input()
    err_aug, err_cmd = [], []
    for k in range(log.n_steps):
        x, u, x_next = log.x[k], log.u[k], log.x[k + 1]
        err_aug.append(np.abs(model.step(np.r_[x, f], u)[7:13] - x_next[7:13]).max())
        err_cmd.append(np.abs(base.step(x, u)[7:13] - x_next[7:13]).max())
        f = LAG.end(f, u)  # the plant's motors start at hover too: the estimate is exact
    # Only the thrust's shape within a period is left (the mean is exact) and still-air drag.
    assert max(err_aug) < 0.1 * max(err_cmd), (max(err_aug), max(err_cmd))


def test_pid_compensates_the_lag_it_is_told() -> None:
    sc = load_scenario("square_calm")
    sc = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, motor_tau_s=0.08), duration_s=5.0)
    assert PIDController(Hover(), CRAZYFLIE, DT).motor is None  # τ = 0: the plain law
    blind = summarize(run(sc, PIDController, params=CRAZYFLIE))
    assert blind["crashed"] or blind["pos_rmse_m"] > 0.05  # measured: flips at 2.6 s
    told = summarize(run(sc, PIDController, params=CrazyflieParams(motor_tau_s=0.08)))
    # Measured 6.4 mm against 6.3 mm without any lag.
    assert not told["crashed"] and told["pos_rmse_m"] < 0.015


def test_worst_case_of_the_grid_briefly() -> None:
    assert grid((0.0, 0.05), (1.0, 0.7)) == [(0.0, 0.0), (0.05, 0.05), (0.05, 0.05 * 0.7)]
    rows = lag_check(["pid", "nominal"], ["square_calm"], (0.08,), (0.7, 1.3), duration_s=5.0,
                     overrides=NO_LIMIT)  # fmt: skip
    assert [(r["controller"], r["nominal_tau_s"]) for r in rows] == [
        ("pid", 0.08 * 0.7), ("pid", 0.08 * 1.3), ("nominal", 0.08 * 0.7), ("nominal", 0.08 * 1.3)
    ]  # fmt: skip
    for r in rows:
        assert not r["crashed"] and r["steps"] == 240 and r["plant_tau_s"] == 0.08, r
        assert r["rmse_cm"] < 2.0, r  # measured 0.6 to 0.8 cm
    with pytest.raises(ConfigError, match="--set"):
        lag_check(["pid"], ["square_calm"], (0.0,), (1.0,), 1.0, overrides={"nope": 1})


def near_hover_points(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Augmented states and commands like the flown ones (the shipped PINN's last hidden layer
    is all off far from them): near (0.2, 0.1, 1) m, slow, thrusts within 0.02 N of hover."""
    rng = np.random.default_rng(seed)
    zs, _ = random_points(rng, n)
    zs[:, 0:3] = [0.2, 0.1, 1.0] + 0.1 * rng.normal(size=(n, 3))
    zs[:, 7:13] *= 0.2
    zs[:, 13:] = CRAZYFLIE.hover_thrust + rng.uniform(-0.02, 0.02, (n, 4))
    return zs, CRAZYFLIE.hover_thrust + rng.uniform(-0.02, 0.02, (n, 4))


def context_pinn(seed: int = 0):
    """A residual PINN with live units (the shipped one's normalisation, random weights, a
    nonzero output layer) and it widened with motor context, its context weights nonzero."""
    import torch

    from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
    from mpc_pinn.learning.network import PINN

    shipped, _ = load_checkpoint(shipped_checkpoint("residual"))
    torch.manual_seed(seed)
    net = PINN("residual")
    net.set_normalization(shipped.in_mean, shipped.in_std, shipped.out_mean, shipped.out_std)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        net.linears[-1].weight.normal_(0.0, 0.3, generator=gen)
        wide = net.with_context()
        w = wide.linears[0].weight
        w[:, 17:] = 0.5 * torch.randn(w.shape[0], 4, generator=gen)
    wide.linears.double()  # float64 layers: central differences without float32 rounding
    return net, wide


def test_a_network_widened_with_motor_context_predicts_as_before_until_it_learns(
    tmp_path,
) -> None:
    import torch

    from mpc_pinn.learning.checkpoint import load_checkpoint, save_checkpoint
    from mpc_pinn.learning.network import PINN

    net, learned = context_pinn()
    wide = net.with_context()
    assert wide.context == 4 and wide.n_inputs_u == 8 and wide.linears[0].in_features == 21
    zs, us = near_hover_points(5, 7)
    x, u = torch.as_tensor(zs[:, :13]), torch.as_tensor(us)
    f = torch.as_tensor(zs[:, 13:])
    with torch.no_grad():
        assert torch.equal(wide(x, torch.cat((u, f), -1)), net(x, u))  # zero context weights
        change = learned.network(x, torch.cat((u, f), -1)) - net.network(x, u)
        assert change.abs().max() > 1e-2  # m/s², rad/s²: context weights move the correction
    save_checkpoint(wide, tmp_path / "ctx.pt")
    back, _ = load_checkpoint(tmp_path / "ctx.pt")
    assert back.context == 4
    with torch.no_grad():
        assert torch.equal(back(x, torch.cat((u, f), -1)), wide(x, torch.cat((u, f), -1)))
    with pytest.raises(ConfigError, match="already has 4 context"):
        wide.with_context()
    with pytest.raises(ConfigError, match="context must be 0 or 4"):
        PINN("residual", context=3)


@pytest.mark.parametrize("backend", ["exact_relu", "torch_func"])
def test_the_motor_context_chains_into_the_motor_state_jacobian(backend: str) -> None:
    from mpc_pinn.learning.pinn_model import PINNModel

    _, wide = context_pinn()
    pinn = PINNModel(wide, jit=False, jacobian="network", jacobian_backend=backend)
    assert pinn.nu == 8
    model = MotorStateModel(pinn, LAG)
    zs, us = near_hover_points(6, 5)
    a, b, c = model.linearize(zs, us)
    assert a.shape == (5, 17, 17) and b.shape == (5, 17, 4)
    h = 1e-8  # N: small enough not to cross a ReLU kink at these points
    for k in range(5):
        f = zs[k, 13:]
        np.testing.assert_array_equal(
            model.step(zs[k], us[k])[:13], pinn.step(zs[k, :13], np.r_[LAG.mean(f, us[k]), f])
        )
        np.testing.assert_allclose(
            a[k] @ zs[k] + b[k] @ us[k] + c[k], model.step(zs[k], us[k]), rtol=0, atol=1e-10
        )
        # The motor columns of A and the command columns of B: central differences of the
        # whole step, so the context's own path (f as an input, not only through f̄) counts.
        fd_f, fd_u = central_differences(model, zs[k], us[k], h)
        np.testing.assert_allclose(a[k][:, 13:], fd_f, rtol=0, atol=1e-6 * np.abs(fd_f).max())
        np.testing.assert_allclose(b[k], fd_u, rtol=0, atol=1e-6 * np.abs(fd_u).max())
    # Without the context's own term the motor columns would be (1 − β) B₁ only: they differ.
    _, b_x, _ = pinn.linearize(zs[:, :13].copy(), model.base_input(zs[:, 13:], us))
    assert np.abs(a[:, :13, 13:] - (1 - LAG.beta) * b_x[:, :, :4]).max() > 1e-3


def test_pinn_online_with_motor_context_learns_from_the_motor_estimate() -> None:
    from mpc_pinn.experiments.registry import controller_factory, resolve_settings

    sc = load_scenario("square_real").with_overrides(duration_s=3.0)
    settings = resolve_settings(
        "pinn-online", sc, {"pinn.motor_context": True, "learner.mode": "sync"}
    )
    log = run(sc, controller_factory("pinn-online", settings))
    s = summarize(log)
    assert not log.crashed and s["learner_samples"] == log.n_steps and s["learner_refused"] == 0
    assert s["learner_updates"] >= 5 and "learner_failed_updates" not in s
    calm = load_scenario("square_calm").with_overrides(duration_s=2.5)
    bad = resolve_settings("pinn-online", calm, {"pinn.motor_context": True})
    with pytest.raises(ConfigError, match=r"motor context .* needs a model with motor states"):
        run(calm, controller_factory("pinn-online", bad))


def test_the_motor_context_is_the_estimate_at_the_start_of_the_step_it_belongs_to() -> None:
    from mpc_pinn.learning.config import PINNOnlineSettings

    params = CrazyflieParams(motor_tau_s=0.05)
    settings = PINNOnlineSettings(
        learner=dataclasses.replace(PINNOnlineSettings().learner, mode="sync"),
        pinn=dataclasses.replace(PINNOnlineSettings().pinn, motor_context=True),
    )
    ctl = make_controller("pinn-online", Hover(), params, DT, settings)
    ctl.learned.learner.close()
    ctl.learned.learner = recorder = RecordingLearner()
    pinn = ctl.learned.pinn
    assert pinn.nu == 8 and ctl.model.base is pinn
    x = make_state(pos=[0.1, 0.0, 1.0], vel=[0.0, 0.2, 0.0])
    ctl.reset(0.0, x)
    ctl.motor.set(params.hover_input() + np.array([0.01, -0.01, 0.005, 0.0]))
    starts = []
    for k in range(3):
        starts.append(ctl.motor.thrust.copy())  # what the MPC's model state holds now
        np.testing.assert_array_equal(ctl.model_state(x)[13:], starts[-1])
        u = ctl.step(k * DT, x)
        x_next = pinn.step(x, np.r_[LAG.mean(starts[-1], u), starts[-1]])
        ctl.observe(Transition(k * DT, x, u, x_next))
        got_u = recorder.samples[-1][1]
        np.testing.assert_array_equal(got_u[4:], starts[-1])  # the context: f at the start
        np.testing.assert_allclose(got_u[:4], LAG.mean(starts[-1], u), rtol=1e-15)
        x = x_next
    assert np.abs(starts[2] - starts[0]).max() > 1e-4  # the motors moved: a real check
