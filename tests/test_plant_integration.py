"""A plant integrated unlike the controllers' model (``[sim] integrator_substeps``), and the
estimator's discretisation on it.

The nominal model and the package's own plant take one semi-implicit Euler step per physics
step; ``integrator_substeps = k`` has PyBullet integrate each physics step in k steps with the
step's forces held, close to continuous-time motion.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.dynamics_casadi import casadi_function
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.scenario import load_scenario
from mpc_pinn.world.simulator import QuadSim, SimConfig

P = CRAZYFLIE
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
