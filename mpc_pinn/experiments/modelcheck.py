"""How closely the nominal model's discrete steps reproduce one control step of the plant."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.defaults import MODELCHECK_SAMPLES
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
    n: int = MODELCHECK_SAMPLES, seed: int = 0, config: SimConfig | None = None
) -> dict[str, StepGap]:
    """One control step of the PyBullet plant (no damping, drag or wind) against the model.

    Args:
        n: Random brisk states to step from (>= 1).
        seed: Seed of the states (>= 0).
        config: The plant's simulation settings (default: :class:`SimConfig`'s).

    Returns:
        The gaps of the ``plant`` (semi-implicit Euler substeps) and ``rk4`` discrete steps.

    Raises:
        ConfigError: ``n`` or ``seed`` out of range, the message starting with its name.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"n (samples) must be an integer >= 1, got {n!r}")
    if seed < 0:  # numpy's generators take no negative seed
        raise ConfigError(f"seed must be >= 0, got {seed!r}")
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


#: How each discrete step is named in :meth:`ModelCheck.lines`.
_LABELS = {"plant": "plant (5 semi-impl. Euler)", "rk4": "rk4 (one step)"}


@dataclass(frozen=True)
class ModelCheck:
    """The plant-model gaps of :func:`plant_model_gap`, and the samples they are over.

    Attributes:
        samples: Random brisk states stepped from.
        gaps: Per discrete step (``plant``, ``rk4``), the largest gaps.
    """

    samples: int
    gaps: dict[str, StepGap]

    def lines(self) -> list[str]:
        """A table of the largest gaps per discrete step (position m, quaternion, velocity
        m/s, rates rad/s).
        """  # noqa: D205
        header = (("position m", 12), ("quaternion", 12), ("velocity m/s", 14),
                  ("rate rad/s", 12))  # fmt: skip
        lines = [f"max gap over {self.samples} random brisk states, one 1/48 s control step:",
                 f"{'model step':<28}" + "".join(f"{h:>{w}}" for h, w in header)]  # fmt: skip
        for name, g in self.gaps.items():
            lines.append(f"{_LABELS.get(name, name):<28}{g.pos_m:>12.2e}{g.quat:>12.2e}"
                         f"{g.vel_mps:>14.2e}{g.omega_radps:>12.2e}")  # fmt: skip
        return lines


def run_modelcheck(samples: int = MODELCHECK_SAMPLES, seed: int = 0) -> ModelCheck:
    """:func:`plant_model_gap` over ``samples`` states of ``seed``, as a result to show.

    Raises:
        ConfigError: ``samples`` < 1 (the message names ``n``) or ``seed`` < 0.
    """
    return ModelCheck(samples, plant_model_gap(n=samples, seed=seed))
