"""A plant of the user's own: the loop flies any controller on it, and refuses a bad step clearly.

The plant is the example's (``examples/numpy_plant.py``: RK4 on the rigid body in numpy), so
the example is tested too; the faulty plants below wrap it.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.control.pid import PIDController
from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.runner import run
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.world.bridge import Plant, PlantStep, check_plant, read_step

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "numpy_plant.py"


def _load_example() -> Any:
    spec = importlib.util.spec_from_file_location("numpy_plant", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["numpy_plant"] = module
    spec.loader.exec_module(module)
    return module


example = _load_example()
NumpyPlant = example.NumpyPlant
DURATION_S = 3.0
SCENARIO, _ = mp.scenario_for("square_calm", duration_s=DURATION_S)


def plant() -> Any:
    return example.plant_for(SCENARIO)


class Faulty(NumpyPlant):
    """The numpy plant, whose ``at``-th step (from 1) returns ``fault(x_next, report)``."""

    def __init__(self, at: int, fault: Callable[[np.ndarray, PlantStep], Any]) -> None:
        sc = SCENARIO
        super().__init__(sc.sim.physics_dt, sc.sim.substeps, drag=tuple(sc.drag.coeffs))
        self.at, self.fault, self.steps, self.closed = at, fault, 0, 0

    def step(self, u: np.ndarray) -> Any:
        x, report = super().step(u)
        self.steps += 1
        return self.fault(x, report) if self.steps == self.at else (x, report)

    def close(self) -> None:
        self.closed += 1


def test_the_example_plant_is_the_nominal_rigid_body() -> None:
    # Its numpy dynamics are the package's nominal model (without drag), so a flight that
    # differs from PyBullet's differs by the integrator, not by a mistake in the physics.
    from mpc_pinn.vehicle.dynamics_casadi import casadi_function

    f = casadi_function(CRAZYFLIE, "continuous")
    numpy_plant = NumpyPlant(1 / 240, 5)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=13)
        x[3:7] /= np.linalg.norm(x[3:7])
        u = rng.uniform(0.0, CRAZYFLIE.max_thrust, 4)
        expected = np.asarray(f(x, u)).ravel()
        got = numpy_plant.derivative(x, numpy_plant.mix @ u)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_the_pybullet_plant_and_the_example_satisfy_the_protocol() -> None:
    sim = SCENARIO.build_sim()
    try:
        assert isinstance(sim, Plant)
        check_plant(sim)
    finally:
        sim.close()
    assert isinstance(plant(), Plant)


# Position RMSE after the metric start, m, on the numpy plant (square_calm, 3 s, seed 0), as
# measured: pid 5.38e-3, dob 1.05e-3, pinn-offline-dob 4.18e-4 (PyBullet: 5.44e-3, 4.43e-4,
# 2.67e-4). The bounds are 1.5 times these.
@pytest.mark.parametrize(
    ("controller", "rmse_m"), [("pid", 5.38e-3), ("dob", 1.05e-3), ("pinn-offline-dob", 4.18e-4)]
)
def test_a_controller_tracks_on_a_numpy_plant_close_to_pybullet(
    controller: str, rmse_m: float, flown: Callable[..., Log]
) -> None:
    log = mp.fly(SCENARIO, controller, plant=plant())
    assert not log.crashed, log.crash_reason
    assert log.n_steps == SCENARIO.n_steps
    assert log.summary()["pos_rmse_m"] < 1.5 * rmse_m
    assert log.provenance["plant"] == {"type": "numpy_plant.NumpyPlant", "source": "caller"}
    # What the plant reported reached the Log: the drag it computed, still air, its thrusts.
    assert np.all(np.isfinite(log.external_force)) and np.abs(log.external_force).max() > 0
    np.testing.assert_array_equal(log.wind_velocity, 0.0)
    np.testing.assert_array_equal(log.applied_thrust, np.clip(log.u, 0.0, CRAZYFLIE.max_thrust))
    # The same physics integrated differently (RK4 against PyBullet's semi-implicit Euler):
    # close, and not the same flight (0.8-0.9 mm apart at most, measured).
    pybullet = flown("square_calm", controller, 0, DURATION_S)
    assert pybullet.provenance["plant"] == {
        "type": "mpc_pinn.world.simulator.QuadSim",
        "source": "scenario",
    }
    apart = np.abs(log.x[:, 0:3] - pybullet.x[:, 0:3]).max()
    assert 1e-5 < apart < 3e-3


def test_run_takes_a_plant_and_the_provenance_survives_a_save(tmp_path: Path) -> None:
    sc, _ = mp.scenario_for(SCENARIO, duration_s=0.5)
    log = run(sc, PIDController, plant=plant())
    assert not log.crashed and log.n_steps == 24
    back = Log.load(log.save(tmp_path / "log.npz"))
    assert back.provenance["plant"] == {"type": "numpy_plant.NumpyPlant", "source": "caller"}


def _nan(x: np.ndarray, report: PlantStep) -> tuple[np.ndarray, PlantStep]:
    x = x.copy()
    x[7] = np.nan
    return x, dataclasses.replace(report, states=np.vstack([report.states[:-1], x]))


def _rows(n: int) -> Callable[[np.ndarray, PlantStep], tuple[np.ndarray, PlantStep]]:
    return lambda x, report: (x, dataclasses.replace(report, states=report.states[-n:]))


def _shifted(x: np.ndarray, report: PlantStep) -> tuple[np.ndarray, PlantStep]:
    return x, dataclasses.replace(report, states=np.vstack([x, report.states[:-1]]))


def _unnormed(x: np.ndarray, report: PlantStep) -> tuple[np.ndarray, PlantStep]:
    states = report.states.copy()
    states[:, 3:7] *= 1.01
    return states[-1], dataclasses.replace(report, states=states)


def _short_force(x: np.ndarray, report: PlantStep) -> tuple[np.ndarray, PlantStep]:
    return x, dataclasses.replace(report, external_force=np.zeros(2))


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        (_nan, "next state has non-finite entries: vx"),
        (_rows(1), "states must have shape (5, 13): the state after each of the control"),
        (_rows(1), "period's 5 physics steps, got (1, 13)"),
        (lambda x, r: (x[:12], r), "next state must have shape (13,), got (12,)"),
        (lambda x, r: (x, r.states), "report (ndarray) has no `states`"),
        (lambda x, r: x, "step must return (next state, report), got ndarray"),
        (_shifted, "the last row of states must be the next state"),
        (_unnormed, "quaternion must have unit norm, got |q| = 1.01"),
        (_short_force, "the report's external_force must have shape (3,), got (2,)"),
    ],
)
def test_a_bad_step_ends_the_run_naming_the_value_and_keeps_the_log(
    fault: Callable[..., Any], message: str
) -> None:
    bad = Faulty(at=20, fault=fault)
    log = mp.fly(SCENARIO, "pid", plant=bad)
    assert log.crashed and log.n_steps == 19  # the bad step is not logged; those before are
    assert log.crash_reason.startswith(
        "plant test_user_plant.Faulty returned an invalid step at t = 0.396 s: "
    )
    assert message in log.crash_reason
    assert np.all(np.isfinite(log.x)) and log.summary()["outcome"] == "crashed"
    assert bad.closed == 1


def test_a_plant_that_fails_ends_the_run_and_keeps_the_log() -> None:
    def fail(x: np.ndarray, report: PlantStep) -> Any:
        raise RuntimeError("link to the vehicle lost")

    bad = Faulty(at=10, fault=fail)
    log = mp.fly(SCENARIO, "pid", plant=bad)
    assert log.crashed and log.n_steps == 9 and bad.closed == 1
    assert log.crash_reason == (
        "plant test_user_plant.Faulty failed: RuntimeError: link to the vehicle lost"
    )


def test_a_crash_the_plant_reports_ends_the_run_with_its_reason() -> None:
    def crash(x: np.ndarray, report: PlantStep) -> tuple[np.ndarray, PlantStep]:
        x = np.full(13, np.nan)  # a crashed step may be partial and non-finite
        states = np.vstack([report.states[:2], x])
        return x, dataclasses.replace(report, states=states, crashed=True, crash_reason="rotor")

    log = mp.fly(SCENARIO, "pid", plant=Faulty(at=5, fault=crash))
    assert log.crashed and log.crash_reason == "rotor" and log.n_steps == 5


def test_the_scenarios_crash_limits_hold_on_any_plant() -> None:
    class Falling(NumpyPlant):
        def step(self, u: np.ndarray) -> tuple[np.ndarray, PlantStep]:
            return super().step(np.zeros(4))  # motors off: it falls from 1 m

    sc = SCENARIO
    log = mp.fly(sc, "pid", plant=Falling(sc.sim.physics_dt, sc.sim.substeps))
    assert log.crashed and log.crash_reason.startswith("hit the ground (z = -")
    assert 0.4 < log.sim_time_s < 0.5  # √(2 · 1 m / 9.8 m/s²) = 0.45 s


def test_a_bad_reset_state_is_refused_and_the_plant_closed() -> None:
    bad = Faulty(at=1, fault=lambda x, r: (x, r))
    bad.reset = lambda seed, x0: np.zeros(13)  # type: ignore[method-assign]
    with pytest.raises(InputError, match=r"test_user_plant\.Faulty's reset state quaternion"):
        mp.fly(SCENARIO, "pid", plant=bad)
    assert bad.closed == 1


def test_an_object_without_the_methods_is_refused_before_anything_flies(no_flight: None) -> None:
    class NoClose:
        def reset(self, seed: int, x0: np.ndarray) -> np.ndarray:
            return x0

        def step(self, u: np.ndarray) -> Any:
            raise AssertionError("flown")

    with pytest.raises(ConfigError, match=r"NoClose is not a plant: it has no close\(\)"):
        mp.fly(SCENARIO, "pid", plant=NoClose())


def test_a_flight_refused_before_it_starts_still_closes_the_plant() -> None:
    bad = Faulty(at=1, fault=lambda x, r: (x, r))
    with pytest.raises(ConfigError, match="no-such-controller"):
        mp.fly(SCENARIO, "no-such-controller", plant=bad)
    assert bad.closed == 1


def test_read_step_defaults_what_the_plant_does_not_know() -> None:
    x = np.zeros(13)
    x[3] = 1.0
    got_x, got = read_step((x, PlantStep(states=np.tile(x, (5, 1)))), 5)
    np.testing.assert_array_equal(got_x, x)
    assert np.isnan(got.external_force).all() and np.isnan(got.wind_velocity).all()
    assert np.isnan(got.applied_thrust).all() and got.clipped == 0 and not got.crashed


def test_the_example_runs() -> None:
    out = subprocess.run(
        [sys.executable, str(EXAMPLE), "--controllers", "pid", "--duration", "2.5"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "numpy plant" in out.stdout and "\npid " in out.stdout
