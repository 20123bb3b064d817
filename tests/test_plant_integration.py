"""A plant integrated unlike the controllers' model (``[sim] integrator_substeps``), and the
estimator's discretisation on it.

The nominal model and the package's own plant take one semi-implicit Euler step per physics
step; ``integrator_substeps = k`` has PyBullet integrate each physics step in k steps with the
step's forces held, close to continuous-time motion. The Kalman filter's (p, v, d) model is
continuous motion under accelerations held over the step, so on such a plant it does not blame
the integration on its disturbance states (a semi-implicit filter did: d̂ ≈ −0.5 × the
acceleration on the 8-substep plant).
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from mpc_pinn.control.estimator import EstimatorConfig, make_estimator
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.dynamics_casadi import casadi_function
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.scenario import load_scenario
from mpc_pinn.world.sensors import Sensor, SensorConfig
from mpc_pinn.world.simulator import QuadSim, SimConfig

P = CRAZYFLIE
#: Rocking flight: roll AMP·sin(W1 t), pitch AMP·sin(W2 t) (about 1.8 m/s² rms).
AMP, W1, W2 = 0.3, 2 * math.pi * 0.8, 2 * math.pi * 0.55
PUSH_N = (0.006, -0.004, 0.003)


class ConstantForce:
    """A constant external force, world frame, N."""

    def __init__(self, force: tuple[float, float, float]) -> None:
        self.f = np.asarray(force, dtype=float)

    def reset(self, rng: np.random.Generator) -> None:
        """Nothing random."""

    def force(self, t: float) -> np.ndarray:
        """The force, N."""
        return self.f


def _hover() -> np.ndarray:
    return make_state(pos=np.array([0.0, 0.0, 1.0]))


def _brisk() -> tuple[np.ndarray, np.ndarray]:
    """A tilted state turning at a few rad/s, and thrusts that roll and pitch it harder."""
    half = math.radians(20.0) / 2
    x = make_state(
        pos=np.array([0.0, 0.0, 1.0]),
        quat=np.array([math.cos(half), math.sin(half), 0.0, 0.0]),
        vel=np.array([0.5, -0.3, 0.2]),
        omega=np.array([3.0, -2.0, 1.0]),
    )
    # Roll and pitch torques of 5e-4 and −4e-4 N·m: some 30 rad/s² on top of the gyroscopic.
    return x, np.linalg.solve(P.mixing_matrix, [P.weight * 1.1, 5e-4, -4e-4, 0.0])


def _one_step(k: int, x0: np.ndarray, u: np.ndarray, force=None) -> np.ndarray:
    with QuadSim(SimConfig(integrator_substeps=k), P, force_disturbance=force) as sim:
        sim.reset(0, x0)
        x1, _ = sim.step(u)
    return x1


@cache
def _model():  # the controllers' nominal model over a control period: 5 semi-implicit steps
    cfg = SimConfig()
    return casadi_function(P, "plant", dt=cfg.dt, substeps=cfg.substeps)


def _model_step(x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.asarray(_model()(x0, u)).ravel()


def test_the_finer_plant_agrees_with_the_model_at_hover() -> None:
    x0, u = _hover(), P.hover_input()
    for k in (1, 8):
        np.testing.assert_allclose(_one_step(k, x0, u), x0, atol=1e-12)


def test_the_finer_plant_differs_from_the_model_at_brisk_rates() -> None:
    x0, u = _brisk()
    model = _model_step(x0, u)
    one, eight = _one_step(1, x0, u), _one_step(8, x0, u)
    # One substep is the model's integration to rounding ...
    np.testing.assert_allclose(one, model, atol=1e-12)
    # ... eight are not: over one 1/48 s control step (measured) 1.2e-4 m/s, 1.5e-4 m,
    # 6.9e-4 of the quaternion and 5.8e-4 rad/s, far above rounding.
    gap = np.abs(eight - model)
    assert 5e-5 < gap[7:10].max() < 5e-4, gap
    assert 5e-5 < gap[0:3].max() < 1e-3, gap
    assert 2e-4 < gap[3:7].max() < 3e-3, gap
    assert 1e-4 < gap[10:13].max() < 5e-3, gap
    # Finer still converges: 16 substeps are nearer 8 than 8 are to 1.
    sixteen = _one_step(16, x0, u)
    assert np.abs(sixteen - eight)[7:10].max() < 0.2 * gap[7:10].max()


def test_a_constant_force_acts_in_every_substep() -> None:
    # Hover thrust against gravity plus a push: the velocity change over a step is a·dt for
    # any number of substeps (forces and gravity act in each, cleared only after the step) ...
    x0, u = _hover(), P.hover_input()
    a = np.asarray(PUSH_N) / P.mass
    dt = SimConfig().dt
    for k in (1, 3, 8):
        x1 = _one_step(k, x0, u, ConstantForce(PUSH_N))
        np.testing.assert_allclose(x1[7:10], a * dt, rtol=1e-9, atol=1e-15)
        # ... while positions converge to a·dt²/2 from the semi-implicit (n + 1) / 2n · a·dt².
        n = SimConfig().substeps * k
        np.testing.assert_allclose(x1[0:3] - x0[0:3], a * dt**2 * (n + 1) / (2 * n), rtol=1e-6)


def test_no_substep_is_lost_over_a_long_run() -> None:
    # Bullet counts fixed substeps by accumulating time; a lost one would leave a·h/k behind.
    a = np.asarray(PUSH_N) / P.mass
    cfg = SimConfig(integrator_substeps=3)
    with QuadSim(cfg, P, force_disturbance=ConstantForce(PUSH_N)) as sim:
        sim.reset(0, _hover())
        steps = 480
        for _ in range(steps):
            x, _ = sim.step(P.hover_input())
    lost = np.abs(x[7:10] - a * steps * cfg.dt)
    assert lost.max() < 1e-3 * np.abs(a).max() * cfg.physics_dt / 3, lost


@pytest.mark.parametrize("value", [0, 65, 2.0, True, "8"])
def test_bad_integrator_substeps_are_refused(value: object) -> None:
    with pytest.raises(ConfigError, match=r"SimConfig\.integrator_substeps"):
        SimConfig(integrator_substeps=value)  # type: ignore[arg-type]


def test_a_scenario_sets_the_integrator_substeps(tmp_path) -> None:
    path = tmp_path / "fine.toml"
    path.write_text(
        'duration_s = 3.0\n[trajectory]\nkind = "hover"\n[sim]\nintegrator_substeps = 8\n'
    )
    assert load_scenario(path).sim.integrator_substeps == 8
    assert SimConfig().integrator_substeps == 1


def _rocking(t: float) -> np.ndarray:
    """Open-loop thrusts that rock the vehicle about roll and pitch at about constant height."""
    j = P.inertia
    tx = -j[0] * AMP * W1**2 * math.sin(W1 * t)
    ty = -j[1] * AMP * W2**2 * math.sin(W2 * t)
    tilt = math.cos(AMP * math.sin(W1 * t)) * math.cos(AMP * math.sin(W2 * t))
    return np.linalg.solve(P.mixing_matrix, [P.weight / tilt, tx, ty, 0.0])


def _disturbance_flight(k: int, duration_s: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Fly the rocking commands with a constant push on a plant of ``k`` substeps, sensed
    noise-free; the filter's d̂ minus the true push, and the true mean acceleration, per control
    step (d̂ at a step's end against that step's acceleration) after the first second.
    """
    cfg = SimConfig(integrator_substeps=k)
    g = P.gravity
    # Rates and velocity with which the rocking stays near its start (test_estimator's flight).
    x0 = make_state(
        pos=np.array([0.0, 0.0, 1.0]),
        vel=np.array([-g * AMP / W2, g * AMP / W1, 0.0]),
        omega=np.array([AMP * W1, AMP * W2, 0.0]),
    )
    sensor_cfg = SensorConfig(kind="full")
    est_cfg = EstimatorConfig(kind="kalman", disturbance=True, disturbance_walk=8.0)
    est = make_estimator(est_cfg, sensor_cfg, P, cfg.dt, cfg.physics_hz)
    sensor = Sensor(sensor_cfg, cfg.physics_hz)
    d_hat, xs = [], []
    with QuadSim(cfg, P, force_disturbance=ConstantForce(PUSH_N)) as sim:
        x = sim.reset(0, x0)
        sensor.reset(np.random.default_rng(0), 0.0, x)
        est.reset(0.0, x)
        xs.append(x)
        for i in range(round(duration_s * cfg.control_hz)):
            t = i * cfg.dt
            est.update(t, sensor.read(t))
            d_hat.append(est.disturbance)
            u = _rocking(t)
            est.command(t, u)
            x, info = sim.step(u)
            for j, state in enumerate(info.states):
                sensor.sample(t + (j + 1) * cfg.physics_dt, state)
            xs.append(x)
    v = np.array(xs)[:, 7:10]
    accel = np.diff(v, axis=0) / cfg.dt
    err = np.array(d_hat)[1:] - np.asarray(PUSH_N) / P.mass
    late = slice(round(cfg.control_hz), None)
    return err[late], accel[:-1][late]


@pytest.mark.parametrize("k", [8, 1])
def test_the_filter_finds_the_push_not_the_acceleration(k: int) -> None:
    err, accel = _disturbance_flight(k)
    assert np.sqrt(np.mean(accel**2)) > 1.0  # a flight that accelerates (~1.8 m/s² rms)
    # d̂ − d regressed on the acceleration: the semi-implicit filter of before gave −0.51 on
    # the 8-substep plant (rms error 0.9 m/s² for a 0.22 m/s² push); now 0.003 (k = 8) and
    # −0.011 (k = 1: the package's plant, a h²/2 per step off the filter's positions).
    slope = float(np.sum(err * accel) / np.sum(accel * accel))
    assert abs(slope) < 0.05, slope
    assert float(np.sqrt(np.mean(err**2))) < 0.05, err
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=0.02)
