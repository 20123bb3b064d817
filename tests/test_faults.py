"""Faults tried on purpose: the solver's, the learner's, the plant's and the sensors'.

Each test breaks one part of a real closed loop mid-flight and holds that the run finishes, that
no NaN reaches the motors, and that the summary counts what happened.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from mpc_pinn.control.mpc import (
    STATUS_NONFINITE_MODEL,
    STATUS_SINGULAR_MODEL,
    MPCController,
    MPCSettings,
)
from mpc_pinn.control.qp import STATUS_BAD_BOUNDS, MPCConfig, OSQPSettings
from mpc_pinn.experiments.metrics import summarize
from mpc_pinn.experiments.runner import run
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.world.scenario import load_scenario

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
