"""Faults tried on purpose: the solver's, the learner's, the plant's and the sensors'.

Each test breaks one part of a real closed loop mid-flight and holds that the run finishes, that
no NaN reaches the motors, and that the summary counts what happened.
"""

from __future__ import annotations

import dataclasses
import re
from functools import partial

import numpy as np
import pytest
import torch

import mpc_pinn as mp
from mpc_pinn.control.mpc import (
    STATUS_NONFINITE_MODEL,
    STATUS_SINGULAR_MODEL,
    MPCController,
    MPCSettings,
)
from mpc_pinn.control.qp import STATUS_BAD_BOUNDS, MPCConfig, OSQPSettings
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.metrics import RECOVERED_M, position_error, summarize
from mpc_pinn.experiments.runner import run
from mpc_pinn.experiments.soak import soak
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.world.plant import MotorFault
from mpc_pinn.world.scenario import GustConfig, load_scenario
from mpc_pinn.world.sensors import SensorFault

#: No wall-time cap on a solve: a machine hiccup must not add a fallback of its own.
NO_LIMIT = MPCSettings(mpc=MPCConfig(osqp=OSQPSettings(time_limit_s=0.0)))


def _calm(duration_s: float = 3.0):
    return load_scenario("lemniscate_calm").with_overrides(duration_s=duration_s)


def _motors_got_only_valid_thrusts(u: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(u)) and np.all(u >= 0) and np.all(u <= CRAZYFLIE.max_thrust))


# ---------------------------------------------------------------------------------------------
# Solver faults
# ---------------------------------------------------------------------------------------------
def _corrupt_linearisation(a, b, c, kind: str):
    a, b, c = a.copy(), b.copy(), c.copy()
    if kind == "nan_a":
        a[:, 7, 7] = np.nan
    elif kind == "inf_c":
        c[:, 9] = np.inf
    elif kind == "singular_b":
        b[:] = 0.0
    return a, b, c


#: Steps of the 150-step flight at which each fault is injected (10 steps each).
WINDOWS = {"nan_a": range(20, 30), "inf_c": range(50, 60), "singular_b": range(80, 90)}
CROSSED_BOUNDS = range(110, 120)


class FaultyMPC(MPCController):
    """The nominal MPC with its linearisation or its QP numbers broken at chosen steps."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, settings=NO_LIMIT, **kw)
        self.k = -1
        linearize, data = self.model.linearize, self.qp._data

        def bad_linearize(xs, us):
            self.k += 1
            a, b, c = linearize(xs, us)
            for kind, steps in WINDOWS.items():
                if self.k in steps:
                    return _corrupt_linearisation(a, b, c, kind)
            return a, b, c

        def bad_data(p):
            px, q, ax, lo, up = data(p)
            if self.k in CROSSED_BOUNDS:
                lo = lo.copy()
                lo[-1] = up[-1] + 1.0
            return [px, q, ax, lo, up]

        self.model.linearize = bad_linearize
        self.qp._data = bad_data


def test_a_broken_linearisation_or_qp_is_refused_counted_and_flown_through() -> None:
    log = run(_calm(), FaultyMPC)
    s = summarize(log)
    assert s["qp_failure_status"] == {
        STATUS_NONFINITE_MODEL: 20,  # NaN in A, inf in c
        STATUS_SINGULAR_MODEL: 10,
        STATUS_BAD_BOUNDS: 10,
    }
    assert s["fallbacks"] == 40 and s["fallback_shifted"] == 40  # a valid plan before each
    assert not s["crashed"] and _motors_got_only_valid_thrusts(log.u)
    # Each fault window ends where the flight resumes on fresh solves.
    fb = log.info["fallback"]
    for steps in (*WINDOWS.values(), CROSSED_BOUNDS):
        assert np.all(fb[list(steps)] > 0) and fb[steps[-1] + 1] == 0
    assert s["pos_rmse_m"] < 0.02


def test_infeasible_constraints_fly_on_the_pid_fallback() -> None:
    # A floor 20 cm above the flight: every QP is primal infeasible (OSQP's own detection).
    floor = MPCSettings(mpc=MPCConfig(floor_z=1.2, osqp=OSQPSettings(time_limit_s=0.0)))
    log = run(_calm(), partial(MPCController, settings=floor))
    s = summarize(log)
    assert s["fallbacks"] == s["fallback_pid"] == log.n_steps
    assert any("infeasible" in status for status in s["qp_failure_status"])
    assert not s["crashed"] and _motors_got_only_valid_thrusts(log.u)
    assert s["pos_rmse_m"] < 0.03


# ---------------------------------------------------------------------------------------------
# Learner faults
# ---------------------------------------------------------------------------------------------
#: Deterministic learning: a fixed latency, no wall-time cap on a solve.


def _fly(name: str, scenario: str, duration_s: float, overrides=None, wrap=None):
    """Fly controller ``name`` (``wrap``: called with it once built); its log and summary."""
    log = mp.fly(scenario, name, duration_s=duration_s, overrides=overrides, on_build=wrap)
    return log, log.summary()


def _corrupting(how: str, at_s: float):
    """A hook that breaks the weights the controller flies with at ``at_s`` (s)."""

    def wrap(ctl) -> None:
        step, pinn = ctl.step, ctl.learned.pinn

        def corrupted(t: float, x: np.ndarray) -> np.ndarray:
            if abs(t - at_s) < 1e-9:
                net = pinn.net
                gen = torch.Generator().manual_seed(1)
                with torch.no_grad():
                    for p in net.parameters():
                        if how == "nan":
                            p.fill_(float("nan"))
                        else:  # noise: still finite, confidently wrong
                            p.add_(0.3 * torch.randn(p.shape, generator=gen))
                pinn.set_network(net)
            return step(t, x)

        ctl.step = corrupted

    return wrap


def test_nan_weights_mid_flight_fall_back_to_the_nominal_model_until_a_new_network() -> None:
    log, s = _fly("pinn-online", "lemniscate_wind", 5.0, wrap=_corrupting("nan", 2.5))
    assert not s["crashed"] and _motors_got_only_valid_thrusts(log.u)
    # The MPC refused the one NaN linearisation (a shifted-plan step); the guard took the
    # network out from the next step until the learner's next accepted network arrived.
    assert s["qp_failure_status"] == {STATUS_NONFINITE_MODEL: 1} and s["fallback_pid"] == 0
    assert s["model_fallbacks"] == 1 and s["model_fallback_first_s"] == pytest.approx(2.5)
    on = log.info["on_nominal"].astype(bool)
    k = int(np.argmax(on))
    assert log.t[k] > 2.5 and on[k:].sum() == s["model_fallback_steps"] > 0 and not on[-1]
    assert s["pos_rmse_m"] < 0.02


def test_confidently_wrong_weights_are_caught_by_their_predictions_not_the_crash() -> None:
    # Frozen: nothing hands a new network over, so the nominal model flies to the end.
    log, s = _fly("pinn-offline", "lemniscate_wind", 5.0, wrap=_corrupting("noise", 2.5))
    _, nominal = _fly("nominal", "lemniscate_wind", 5.0)
    assert not s["crashed"] and _motors_got_only_valid_thrusts(log.u)
    assert s["model_fallback_reasons"] == {"predicts worse than the nominal model": 1}
    assert 2.5 < s["model_fallback_first_s"] < 2.7  # within a tenth of a second or so
    assert log.info["on_nominal"][-1] == 1.0
    assert s["pos_rmse_m"] < 1.3 * nominal["pos_rmse_m"]
    # Without the guard the same weights fly on, and track far worse.
    _, unguarded = _fly(
        "pinn-offline", "lemniscate_wind", 5.0, {"guard.enabled": False}, _corrupting("noise", 2.5)
    )
    assert unguarded["pos_rmse_m"] > 3 * s["pos_rmse_m"]


def _garbage_burst(first: int, last: int):
    """A hook feeding the learner garbage from sample ``first`` to ``last``: NaN, inf,
    absurd speeds (each a tenth), and plausible-looking outliers (the rest)."""

    def wrap(ctl) -> None:
        sample_of, count, rng = ctl.learned.sample, [-1], np.random.default_rng(0)

        def fed(transition, d_share):
            sample = sample_of(transition, d_share)
            count[0] += 1
            k = count[0]
            if not first <= k < last:
                return sample
            y = sample.x_next.copy()
            kind = k % 10
            if kind == 0:
                y[7] = np.nan
            elif kind == 1:
                y[8] = np.inf
            elif kind == 2:
                y[9] = 50.0  # m/s
            else:
                y[7:10] += rng.normal(0.0, 2.0, 3)
            return dataclasses.replace(sample, x_next=y)

        ctl.learned.sample = fed

    return wrap


def test_a_burst_of_garbage_data_is_refused_or_outvoted_and_the_flight_goes_on() -> None:
    log, s = _fly("pinn-online", "lemniscate_wind", 6.0, wrap=_garbage_burst(100, 200))
    assert not s["crashed"] and _motors_got_only_valid_thrusts(log.u)
    assert s["learner_refused"] == 30  # the NaN, inf and absurd ones; the outliers pass...
    assert s["learner_rejected"] >= 1 and s["learner_accepted"] >= 1  # ...and are outvoted
    assert s["model_fallbacks"] == 0
    assert s["pos_rmse_m"] < 0.02  # about 1 cm clean, 3.6 cm frozen


def test_a_diverging_learning_rate_never_goes_live() -> None:
    log, s = _fly("pinn-online", "lemniscate_wind", 5.0, {"learner.lr": 100.0})
    frozen_log, _ = _fly("pinn-offline", "lemniscate_wind", 5.0)
    assert not s["crashed"] and _motors_got_only_valid_thrusts(log.u)
    assert s["learner_accepted"] == 0 and s["learner_rejected"] >= 5 and s["learner_applied"] == 0
    # It flew its starting network throughout: exactly the frozen controller's flight.
    np.testing.assert_allclose(log.x, frozen_log.x, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Plant and sensor faults
# ---------------------------------------------------------------------------------------------
def _with(scenario: str, duration_s: float, **changes):
    return load_scenario(scenario).with_overrides(duration_s=duration_s, **changes)


def _fly_scenario(name: str, sc):
    log = mp.fly(sc, name)
    return log, log.summary()


def test_fault_events_are_read_from_a_scenario_file_and_bad_ones_refused(tmp_path) -> None:
    path = tmp_path / "faulty.toml"
    path.write_text(
        "[[events]]\nat_s = 3.0\nkind = 'motor'\nmotor = 2\nthrust_factor = 0.7\n"
        "[[events]]\nat_s = 4.0\nkind = 'sensor'\nduration_s = 0.2\nmode = 'frozen'\n"
    )
    sc = load_scenario(path)
    assert sc.events == (MotorFault(3.0, 2, 0.7), SensorFault(4.0, 0.2, "frozen"))
    assert sc.faults_end_s() == pytest.approx(4.2) and sc.faults_start_s() == pytest.approx(3.0)
    for bad, key in (
        ("motor = 4\nthrust_factor = 0.7\nkind = 'motor'", "motor must be 0, 1, 2 or 3"),
        ("motor = 1\nthrust_factor = 1.5\nkind = 'motor'", "thrust_factor must be in [0, 1]"),
        (
            "duration_s = 0.2\nmode = 'stuck'\nkind = 'sensor'",
            "mode' must be one of ['missing', 'frozen']",
        ),
        ("duration_s = -1.0\nkind = 'sensor'", "duration_s must be finite and > 0"),
    ):
        path.write_text(f"[[events]]\nat_s = 3.0\n{bad}\n")
        with pytest.raises(ConfigError, match=re.escape(key)) as err:
            load_scenario(path)
        assert str(path) in str(err.value) and "events[0]" in str(err.value)


def test_a_motor_losing_30_percent_of_its_thrust_is_flown_through_and_reported() -> None:
    sc = _with("square_real", 6.0, events=(MotorFault(3.0, 2, 0.7),))
    for rate_gain, outcome in ((0.0, "lost track"), (None, "recovered")):
        overrides = None if rate_gain is None else {"observer.rate_gain": rate_gain}
        log = mp.fly(sc, "dob", overrides=overrides)
        s = log.summary()
        assert not s["crashed"] and _motors_got_only_valid_thrusts(log.u)
        err = position_error(log)
        before, after = err[(log.t > 2.0) & (log.t < 3.0)], err[log.t > 5.0]
        assert before.max() < 0.05
        # The summary's tracking from the fault on (it starts at 3 s).
        since = log.t >= 3.0
        assert s["fault_rmse_m"] == pytest.approx(float(np.sqrt(np.mean(err[since] ** 2))))
        if rate_gain == 0.0:
            # Without an angular-acceleration estimate the torque the lost thrust leaves is
            # unmodelled: a steady offset of some 25 cm remains, and the summary says so.
            assert after.min() > RECOVERED_M
            assert np.isnan(s["fault_settle_s"])  # never back under 5 cm
        else:  # the scenario's rate observer estimates it, and dob comes back to the track
            assert after.max() < RECOVERED_M
            settle = s["fault_settle_s"]
            assert 0 < settle < 3.0
            late = log.t >= 3.0 + settle - 1e-9
            assert err[late].max() <= 0.05 < err[since & ~late].max()
        assert s["outcome"] == outcome


def test_a_gust_beyond_the_thrust_margin_saturates_recovers_or_crashes_with_its_log() -> None:
    base = load_scenario("square_real")
    for amplitude, expected in ((60.0, "recovered"), (120.0, "crashed")):
        wind = dataclasses.replace(base.wind, gusts=(GustConfig(3.0, 1.0, (amplitude, 0, 0)),))
        log, s = _fly_scenario("dob", _with("square_real", 6.0, wind=wind))
        peak = np.linalg.norm(log.external_force, axis=1).max()
        p = base.plant_params()
        assert peak > 4 * p.max_thrust - p.mass * 9.81  # more than the thrust can answer
        assert s["outcome"] == expected and _motors_got_only_valid_thrusts(log.u)
        if expected == "crashed":
            assert "ground" in s["crash_reason"] and 3.0 < log.t[-1] < 6.0
            assert log.n_steps == len(log.t) - 1  # every step flown up to the crash is kept


@pytest.mark.parametrize("mode", ["missing", "frozen"])
def test_a_sensor_dropout_is_flown_through_on_the_estimators_prediction(mode: str) -> None:
    sc = _with("square_real", 6.0, events=(SensorFault(3.0, 0.2, mode),))
    log, s = _fly_scenario("dob", sc)
    n = round(0.2 * sc.sensors.rate_hz) if sc.sensors.rate_hz else round(0.2 * sc.sim.physics_hz)
    assert s[f"sensor_{mode}"] == n
    # A frozen sensor's repeats are refused as stale; before, the observer took the frozen
    # pose for a stop, saw a large force and flipped the vehicle.
    assert s["estimator_stale_measurements"] == (n if mode == "frozen" else 0)
    assert s["outcome"] == "recovered" and position_error(log).max() < 0.1


# ---------------------------------------------------------------------------------------------
# Long runs (the 10-minute figures: `mpc-pinn soak`, docs/results/history.md)
# ---------------------------------------------------------------------------------------------
def test_the_soak_reads_each_period_and_the_learners_buffers_stay_within_capacity() -> None:
    sc = load_scenario("endurance").with_overrides(duration_s=7.0)
    rows, summary = soak(sc, "pinn-online-dob", period_s=2.0)
    assert [r["minute"] for r in rows] == [1, 2, 3, 4]  # 2, 4, 6 and the last 1 s
    assert all(0 < r["replay"] <= r["replay_capacity"] for r in rows)
    assert all(r["pending_windows"] < 10 and r["recent"] <= 8 for r in rows)
    assert sum(r["updates"] for r in rows) == summary["learner_updates"] > 0
    for r in rows:
        assert 0 < r["step_ms_p50"] <= r["step_ms_p99"] <= r["step_ms_max"]
        assert r["rss_mb"] > 50 and np.isfinite(r["pos_rmse_m"])
    assert np.isfinite(rows[0]["update_ms_p50"]) and "_update_s" not in rows[0]
    assert summary["log_bytes_per_step"] > 13 * 8 * 5  # five state arrays at least
