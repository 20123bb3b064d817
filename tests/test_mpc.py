"""Nominal MPC: model interface, QP = LQR, fixed sparsity, warm start, closed loop, fallbacks."""

from __future__ import annotations

import logging
from dataclasses import replace
from functools import partial

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from mpc_pinn.control.mpc import (
    FALLBACK_PID,
    FALLBACK_SHIFTED,
    MPCController,
    MPCSettings,
    nominal_model,
)
from mpc_pinn.control.prediction import PredictionModel
from mpc_pinn.control.qp import LTVQP, MPCConfig, MPCWeights, OSQPSettings, QPSolution
from mpc_pinn.experiments.metrics import summarize
from mpc_pinn.experiments.registry import controller_factory
from mpc_pinn.experiments.runner import run
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.scenario import Scenario, TrajectoryConfig, load_scenario

DT = 1.0 / 48.0
N = 20
# Polished solutions of the updated and of a freshly set-up OSQP agree to ~1e-16 N (a few ulp of
# 0.07 N); 1e-11 N leaves room for another compiler or KKT ordering, far below a real difference.
UPDATE_ATOL = 1e-11
TIGHT = OSQPSettings(
    eps_abs=1e-10, eps_rel=1e-10, max_iter=100_000, polish=True, time_limit_s=0.0,
    check_termination=1, adaptive_rho=True,
)  # fmt: skip


@pytest.fixture(scope="module")
def model():
    return nominal_model(CRAZYFLIE, DT, "plant", 5, N, True)


def random_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    q = np.concatenate([np.ones((n, 1)), rng.normal(scale=0.2, size=(n, 3))], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    xs = np.concatenate(
        [rng.normal(size=(n, 3)), q, rng.normal(size=(n, 3)), rng.normal(scale=2, size=(n, 3))],
        axis=1,
    )
    return xs, CRAZYFLIE.hover_input() + rng.uniform(-0.02, 0.02, (n, 4))


def test_nominal_model_satisfies_protocol_and_linearize_matches_finite_differences(model) -> None:
    assert isinstance(model, PredictionModel)
    rng = np.random.default_rng(0)
    xs, us = random_states(rng, N)
    a, b, c = model.linearize(xs, us)
    assert a.shape == (N, 13, 13) and b.shape == (N, 13, 4) and c.shape == (N, 13)
    h = 1e-6
    for k in (0, 7, 19):
        fd_a = np.stack(
            [(model.step(xs[k] + h * e, us[k]) - model.step(xs[k] - h * e, us[k])) / (2 * h)
             for e in np.eye(13)], axis=1)  # fmt: skip
        fd_b = np.stack(
            [(model.step(xs[k], us[k] + h * e) - model.step(xs[k], us[k] - h * e)) / (2 * h)
             for e in np.eye(4)], axis=1)  # fmt: skip
        # Central differences with h = 1e-6: rounding eps/h dominates. Measured at most 8.2e-10
        # (A) and 2.5e-11 relative (B); the tolerances leave about 10 and 40 times that.
        np.testing.assert_allclose(a[k], fd_a, rtol=0, atol=1e-8)
        np.testing.assert_allclose(b[k], fd_b, rtol=0, atol=1e-9 * np.abs(fd_b).max())
        # Exact at the linearisation point up to rounding (8.9e-16 measured).
        np.testing.assert_allclose(
            a[k] @ xs[k] + b[k] @ us[k] + c[k], model.step(xs[k], us[k]), rtol=0, atol=1e-12
        )
    # E: a constant acceleration of 1 m/s² changes the velocity by dt.
    e = model.disturbance_matrix
    np.testing.assert_allclose(e[7:10], DT * np.eye(3), rtol=1e-12)
    d = np.array([0.3, -0.2, 0.1])
    with_d = model.step(xs[0], us[0], d)
    np.testing.assert_allclose(with_d, model.step(xs[0], us[0]) + e @ d, rtol=0, atol=1e-12)


def lqr_first_input(
    a: np.ndarray, b: np.ndarray, w: MPCWeights, x0: np.ndarray, u_prev: np.ndarray
) -> np.ndarray:
    """Finite-horizon LQR (Riccati) with the MPC's cost, thrust-rate term by state augmentation."""
    x_h, u_h = make_state(), CRAZYFLIE.hover_input()
    q = np.diag([*w.pos, 0.0, *w.att, *w.vel, *w.rate])
    r, rd = w.thrust * np.eye(4), w.thrust_rate * np.eye(4)
    at = np.block([[a, np.zeros((13, 4))], [np.zeros((4, 17))]])
    bt = np.vstack([b, np.eye(4)])
    p = np.zeros((17, 17))
    p[:13, :13] = w.terminal_scale * q
    s_cross = np.vstack([np.zeros((13, 4)), -rd])
    gain = np.zeros((4, 17))
    for k in range(N - 1, -1, -1):
        qs = np.zeros((17, 17))
        qs[:13, :13] = q if k >= 1 else 0.0
        qs[13:, 13:] = rd
        h_uu = r + rd + bt.T @ p @ bt
        h_us = s_cross.T + bt.T @ p @ at
        gain = np.linalg.solve(h_uu, h_us)
        p = qs + at.T @ p @ at - h_us.T @ gain
    s0 = np.concatenate([x0 - x_h, u_prev - u_h])
    return u_h - gain @ s0


def test_first_input_equals_finite_horizon_lqr_at_hover(model) -> None:
    w = MPCWeights()
    qp = LTVQP(CRAZYFLIE, N, w, settings=TIGHT)
    x_h, u_h = make_state(), CRAZYFLIE.hover_input()
    a, b, c = model.linearize(np.tile(x_h, (N, 1)), np.tile(u_h, (N, 1)))
    rng = np.random.default_rng(4)
    for _ in range(3):
        dx = np.concatenate(
            [rng.normal(scale=0.01, size=3), [0.0], rng.normal(scale=0.01, size=3)]
            + [rng.normal(scale=0.02, size=3), rng.normal(scale=0.05, size=3)]
        )
        u_prev = u_h + rng.normal(scale=1e-3, size=4)
        p = qp.parameters(x_h + dx, a, b, c, np.tile(x_h, (N + 1, 1)), np.tile(u_h, (N, 1)), u_prev)
        sol = qp.solve(p)
        assert sol.ok
        assert np.all(sol.us > 1e-3) and np.all(sol.us < CRAZYFLIE.max_thrust - 1e-3)  # inactive
        u_lqr = lqr_first_input(a[0], b[0], w, x_h + dx, u_prev)
        # Polished OSQP against Riccati: 6.5e-14 N measured, on inputs moved by 2.5e-3 to 5.8e-3 N.
        np.testing.assert_allclose(sol.us[0], u_lqr, rtol=0, atol=1e-11)
        assert np.max(np.abs(u_lqr - u_h)) > 1e-4  # the perturbation did move the input


def recorded_parameters(seconds: float = 1.5) -> list[np.ndarray]:
    """QP parameter vectors of consecutive steps of a short closed-loop lemniscate flight."""
    store: list[np.ndarray] = []

    class Recorder(MPCController):
        def __init__(self, *args, **kw) -> None:
            super().__init__(*args, **kw)
            solve = self.qp.solve
            self.qp.solve = lambda p: (store.append(p.copy()), solve(p))[1]

    run(load_scenario("lemniscate_wind").with_overrides(duration_s=seconds + 2.0), Recorder)
    return store[-round(seconds * 48) :]


@pytest.fixture(scope="module")
def params_sequence() -> list[np.ndarray]:
    return recorded_parameters()


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def independent_qp(qp: LTVQP, p: np.ndarray) -> tuple[np.ndarray, ...]:
    """Dense P, q, A, l, u of the QP written out from the cost and constraints in the docstring.

    Independent of CasADi: any entry CasADi's fixed pattern missed, or numbers laid out in
    another order than the pattern, make these differ from what the QP hands OSQP.
    """
    n, w, nx, nu = qp.n, qp.weights, 13, 4
    sizes = [nx, n * nx * nx, n * nx * nu, n * nx, (n + 1) * nx, n * nu, nu]
    x_init, a, b, c, x_ref, u_ff, u_prev = np.split(p, np.cumsum(sizes)[:-1])
    a, b = a.reshape(n, nx, nx), b.reshape(n, nx, nu)
    c, x_ref, u_ff = c.reshape(n, nx), x_ref.reshape(n + 1, nx), u_ff.reshape(n, nu)
    hess, grad = np.zeros((qp.nz, qp.nz)), np.zeros(qp.nz)
    diag = np.r_[w.pos, 0.0, 0.0, 0.0, 0.0, w.vel, w.rate]
    for k in range(1, n + 1):
        s, xi, r = (w.terminal_scale if k == n else 1.0), qp.x_index(k), x_ref[k]
        # vec(conj(r) ⊗ q) = M q with M = [-r_v | r_w I - [r_v]×]: linear, no constant term.
        m = np.hstack([-r[4:7, None], r[3] * np.eye(3) - _skew(r[4:7])])
        block = 2 * s * np.diag(diag)
        block[3:7, 3:7] += 2 * s * m.T @ np.diag(w.att) @ m
        hess[xi, xi] += block
        grad[xi] += -2 * s * diag * r
    for k in range(n):
        ui = qp.u_index(k)
        hess[ui, ui] += 2 * (w.thrust + w.thrust_rate) * np.eye(nu)
        grad[ui] += -2 * w.thrust * u_ff[k]
        if k == 0:
            grad[ui] += -2 * w.thrust_rate * u_prev
        else:
            prev = qp.u_index(k - 1)
            hess[prev, prev] += 2 * w.thrust_rate * np.eye(nu)
            hess[ui, prev] -= 2 * w.thrust_rate * np.eye(nu)
            hess[prev, ui] -= 2 * w.thrust_rate * np.eye(nu)
    rows, lower, upper = [], [], []
    first = np.zeros((nx, qp.nz))
    first[:, qp.x_index(0)] = np.eye(nx)
    rows.append(first), lower.append(x_init), upper.append(x_init)
    for k in range(n):
        dyn = np.zeros((nx, qp.nz))
        dyn[:, qp.x_index(k + 1)] = np.eye(nx)
        dyn[:, qp.x_index(k)] = -a[k]
        dyn[:, qp.u_index(k)] = -b[k]
        box = np.zeros((nu, qp.nz))
        box[:, qp.u_index(k)] = np.eye(nu)
        rows += [dyn, box]
        lower += [c[k], np.zeros(nu)]
        upper += [c[k], np.full(nu, qp.params.max_thrust)]
    return hess, grad, np.vstack(rows), np.concatenate(lower), np.concatenate(upper)


def test_fixed_pattern_carries_every_step_and_updates_equal_fresh_setups(params_sequence) -> None:
    """The pattern fixed at setup holds each step's numbers; updating it equals a fresh setup.

    Each step's numbers, placed on the stored pattern, equal the QP written out independently in
    numpy (so nothing falls outside the pattern and nothing is out of order); and the solution
    after a chain of ``update`` calls equals that of an OSQP set up afresh on the independent
    matrices, whose own sparsity is the numeric one, not CasADi's.
    """
    settings = replace(TIGHT, warm_start=False)
    qp = LTVQP(CRAZYFLIE, N, MPCWeights(), settings=settings)
    (p_row, p_col), (a_row, a_col) = qp.p_pattern, qp.a_pattern
    for p in params_sequence[:6]:
        px, q, ax, lo, up = (np.asarray(v).ravel() for v in qp._data(p))
        assert len(px) == p_col[-1] and len(ax) == a_col[-1]
        p_mat = sp.csc_matrix((px, p_row, p_col), shape=(qp.nz, qp.nz)).toarray()
        a_mat = sp.csc_matrix((ax, a_row, a_col), shape=(qp.n_rows, qp.nz)).toarray()
        hess, grad, a_ind, lo_ind, up_ind = independent_qp(qp, p)
        # Sums of a few products of the same numbers in another order: equal to rounding.
        np.testing.assert_allclose(p_mat, np.triu(hess), rtol=0, atol=1e-12 * np.abs(hess).max())
        np.testing.assert_allclose(q, grad, rtol=0, atol=1e-12 * np.abs(grad).max())
        np.testing.assert_array_equal(a_mat, a_ind)  # copies of the parameters: exact
        np.testing.assert_array_equal(lo, lo_ind)
        np.testing.assert_array_equal(up, up_ind)
        updated = qp.solve(p)
        fresh = osqp.OSQP()
        fresh.setup(
            sp.csc_matrix(np.triu(hess)), grad, sp.csc_matrix(a_ind), lo_ind, up_ind,
            eps_abs=settings.eps_abs, eps_rel=settings.eps_rel, max_iter=settings.max_iter,
            polishing=True, adaptive_rho=True, warm_starting=False, check_termination=1,
            verbose=False,
        )  # fmt: skip
        res = fresh.solve(raise_error=False)
        assert updated.ok and res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        fresh_us = np.stack([res.x[qp.u_index(k)] for k in range(N)])
        np.testing.assert_allclose(updated.us, fresh_us, rtol=0, atol=UPDATE_ATOL)


def test_warm_start_cuts_the_iteration_count(params_sequence) -> None:
    settings = OSQPSettings(eps_abs=1e-6, eps_rel=1e-6, check_termination=1, time_limit_s=0.0)
    iters = {}
    for warm in (True, False):
        qp = LTVQP(CRAZYFLIE, N, MPCWeights(), settings=replace(settings, warm_start=warm))
        sols = [qp.solve(p) for p in params_sequence]
        assert all(s.ok for s in sols)
        iters[warm] = sum(s.iterations for s in sols)
    assert iters[True] < 0.8 * iters[False], iters


def test_closed_loop_hover_holds_within_a_micrometre() -> None:
    sc = Scenario(name="hover", duration_s=4.0, trajectory=TrajectoryConfig("hover"))
    log = run(sc, MPCController)
    err = np.linalg.norm(log.x[:, 0:3] - log.x_ref[:, 0:3], axis=1)
    # 6.0e-8 m measured: what OSQP's 1e-4 tolerances leave of the thrusts, nothing else.
    assert not log.crashed and err.max() < 1e-6


# Measured RMSE (max): lemniscate 6.4 mm (9.2 mm), square 4.3 mm (5.4 mm); limits about twice.
@pytest.mark.parametrize(("name", "limit_m"), [("lemniscate_calm", 0.015), ("square_calm", 0.01)])
def test_nominal_mpc_tracks_the_default_paths(name: str, limit_m: float) -> None:
    s = summarize(run(load_scenario(name).with_overrides(duration_s=8.0), MPCController))
    assert not s["crashed"] and s["pos_rmse_m"] < limit_m and s["pos_max_m"] < 2 * limit_m
    assert s["steps"] == 384
    assert 0 < s["qp_iter_p50"] <= s["qp_iter_max"] <= MPCConfig().osqp.max_iter


def test_observer_and_oracle_remove_the_steady_wind_offset() -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=6.0)
    rmse = {
        name: summarize(run(sc, controller_factory(name)))["pos_rmse_m"]
        for name in ("nominal", "dob", "oracle")
    }
    assert rmse["nominal"] > 0.02  # the wind pushes the nominal MPC off by centimetres
    # Measured: nominal 32.6 mm, dob 0.64 mm, oracle 0.62 mm; a twentieth leaves 2.5 times that.
    assert rmse["dob"] < rmse["nominal"] / 20 and rmse["oracle"] < rmse["nominal"] / 20


def _failing(solve, fail_steps: set[int]):
    count = {"k": -1}

    def wrapped(p: np.ndarray) -> QPSolution:
        count["k"] += 1
        sol = solve(p)
        if count["k"] in fail_steps:
            empty = np.empty((0, 13)), np.empty((0, 4))
            return QPSolution(False, False, "forced failure", -99, 0, 0.0, *empty)
        return sol

    return wrapped


def test_a_forced_solver_failure_takes_the_fallback_path(caplog: pytest.LogCaptureFixture) -> None:
    fail_steps = {0, 1, 40, 41, 42}
    no_limit = MPCSettings(mpc=MPCConfig(osqp=OSQPSettings(time_limit_s=0.0)))

    class Flaky(MPCController):
        def __init__(self, *args, **kw) -> None:
            # No time limit: a machine hiccup must not add a fallback of its own here.
            super().__init__(*args, settings=no_limit, **kw)
            self.qp.solve = _failing(self.qp.solve, fail_steps)

    caplog.set_level(logging.DEBUG, logger="mpc_pinn")
    log = run(load_scenario("lemniscate_calm").with_overrides(duration_s=3.0), Flaky)
    s = summarize(log)
    fb = log.info["fallback"]
    # No plan yet at steps 0 and 1: PID; a valid plan before 40: its shifted inputs.
    assert fb[0] == FALLBACK_PID and fb[1] == FALLBACK_PID
    assert list(fb[40:43]) == [FALLBACK_SHIFTED] * 3 and fb[43] == 0
    assert s["fallbacks"] == 5 and s["qp_failure_status"] == {"forced failure": 5}
    assert not s["crashed"] and np.all(np.isfinite(log.u))
    assert np.all(log.u >= 0) and np.all(log.u <= CRAZYFLIE.max_thrust)
    assert s["pos_rmse_m"] < 0.02
    # Said once by default, the run's count; the first fallback at INFO (-v), when it happened;
    # the others at DEBUG: never a warning per step.
    lines = [(r.levelno, r.getMessage()) for r in caplog.records if "fallback" in r.getMessage()]
    levels = [level for level, _ in lines]
    assert levels[0] == logging.INFO and levels[-1] == logging.WARNING
    assert set(levels[1:-1]) == {logging.DEBUG}
    assert lines[0][1].startswith("t = 0.000 s") and "5 fallback step(s)" in lines[-1][1]


def test_an_iteration_cap_is_a_counted_failure_not_a_crash() -> None:
    cfg = MPCConfig(osqp=OSQPSettings(max_iter=1, check_termination=1))
    hover = Scenario(name="hover", duration_s=3.0, trajectory=TrajectoryConfig("hover"))
    log = run(hover, partial(MPCController, settings=MPCSettings(mpc=cfg)))
    s = summarize(log)
    # Each capped solve is either refused (a counted fallback) or accepted as "solved inaccurate".
    assert s["fallbacks"] + s["qp_inaccurate"] == log.n_steps and s["fallbacks"] > log.n_steps / 2
    assert "maximum iterations reached" in s["qp_failure_status"] and not log.crashed
