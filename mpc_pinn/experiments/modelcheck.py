"""How closely the nominal model's discrete steps reproduce one control step of the plant."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.dynamics_casadi import casadi_function
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.simulator import QuadSim, SimConfig


@dataclass(frozen=True)
class StepGap:
    """Largest absolute gap between plant and model next states over the samples.

    Attributes:
        pos_m: Position, m.
        quat: Quaternion components, -.
        vel_mps: Velocity, m/s.
        omega_radps: Body rates, rad/s.
    """

    pos_m: float
    quat: float
    vel_mps: float
    omega_radps: float


def random_near_hover(rng: np.random.Generator, params: CrazyflieParams = CRAZYFLIE):
    """A random brisk state (tilt up to ~25°, 1 m/s, 3 rad/s) and thrusts near hover (N)."""
    q = np.concatenate([[1.0], rng.normal(scale=0.2, size=3)])
    q /= np.linalg.norm(q)
    x0 = make_state(
        pos=rng.uniform(-1, 1, 3) + [0, 0, 2],
        quat=q,
        vel=rng.uniform(-1, 1, 3),
        omega=rng.uniform(-3, 3, 3),
    )
    return x0, params.hover_input() + rng.uniform(-0.01, 0.01, 4)


def plant_model_gap(
    n: int = 100, seed: int = 0, config: SimConfig | None = None
) -> dict[str, StepGap]:
    """One control step of the PyBullet plant (no damping, drag or wind) against the model.

    Returns:
        The gaps of the ``plant`` (semi-implicit Euler substeps) and ``rk4`` discrete steps.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"modelcheck needs at least one sample (--samples), got {n!r}")
    if seed < 0:  # numpy's generators take no negative seed
        raise ConfigError(f"modelcheck's --seed must be >= 0, got {seed!r}")
    config = config or SimConfig()
    steps = {
        "plant": casadi_function(CRAZYFLIE, "plant", dt=config.dt, substeps=config.substeps),
        "rk4": casadi_function(CRAZYFLIE, "rk4", dt=config.dt),
    }
    rng = np.random.default_rng(seed)
    gaps = {k: np.zeros(4) for k in steps}
    with QuadSim(config) as sim:
        for _ in range(n):
            x0, u = random_near_hover(rng)
            sim.reset(0, x0)
            x1, _ = sim.step(u)
            for name, f in steps.items():
                d = np.abs(x1 - np.asarray(f(x0, u)).ravel())
                parts = [d[0:3].max(), d[3:7].max(), d[7:10].max(), d[10:13].max()]
                gaps[name] = np.maximum(gaps[name], parts)
    return {k: StepGap(*map(float, v)) for k, v in gaps.items()}
