"""Data flights: closed-loop flights in the simulator whose transitions feed the PINN."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mpc_pinn.control.controller import Controller
from mpc_pinn.control.pid import PIDController
from mpc_pinn.experiments.defaults import OFFLINE_FLIGHT_S
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.runner import run
from mpc_pinn.learning.dataset import Dataset
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.world.scenario import Scenario, TrajectoryConfig
from mpc_pinn.world.trajectories import Trajectory


def dataset_from_log(log: Log, name: str | None = None) -> Dataset:
    """The transitions of a flight, as the controller saw them: estimated states, commands.

    A learner is trained on what a real vehicle gives it, the estimates (equal to the true
    states only where the scenario's sensing is perfect); the true force is kept as ``force``
    for evaluation, never for training.
    """
    n = log.n_steps
    return Dataset(
        x=log.x_est[:n].copy(),
        u=log.u.copy(),
        y=log.x_est[1 : n + 1].copy(),
        t=log.t[:n].copy(),
        force=log.external_force.copy(),
        source=np.full(n, name or log.scenario, dtype=object),
    )


class DitheredPID(PIDController):
    """The PID with seeded Gaussian thrust dither, to excite the dynamics for learning.

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters.
        dt: Control period, s.
        dither_n: Standard deviation of the per-motor dither, N.
        seed: Seed of the dither.
    """

    name = "pid-dither"

    def __init__(
        self,
        trajectory: Trajectory,
        params: CrazyflieParams,
        dt: float,
        dither_n: float = 0.003,
        seed: int = 0,
    ) -> None:
        super().__init__(trajectory, params, dt)
        self.dither_n, self.seed = dither_n, seed
        self._rng = np.random.default_rng(seed)

    def reset(self, t0: float, x0: np.ndarray) -> None:
        """Also restart the dither sequence."""
        super().reset(t0, x0)
        self._rng = np.random.default_rng(self.seed)

    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        """PID thrusts plus dither, clipped to [0, F_max]."""
        u = super().step(t, x) + self.dither_n * self._rng.normal(size=4)
        return np.clip(u, 0.0, self.params.max_thrust)


#: Trajectories of the offline flights (the paper's four).
OFFLINE_TRAJECTORIES = ("line", "circle", "square", "lemniscate")


def fly(
    scenario: Scenario,
    controller: type[Controller] | Any = DitheredPID,
    params: CrazyflieParams | None = None,
    name: str | None = None,
) -> Dataset:
    """Fly ``scenario`` and return its transitions (raises if the flight crashed)."""
    log = run(scenario, controller, params)
    if log.crashed:
        raise RuntimeError(f"data flight {scenario.name} crashed: {log.crash_reason}")
    return dataset_from_log(log, name or scenario.name)


def offline_flights(
    duration_s: float = OFFLINE_FLIGHT_S,
    seed: int = 0,
    trajectories: Sequence[str] = OFFLINE_TRAJECTORIES,
) -> Dataset:
    """Flights on the paper's four trajectories in still air (drag from the motion only)."""
    parts = []
    for i, kind in enumerate(trajectories):
        sc = Scenario(
            name=f"{kind}_calm",
            duration_s=duration_s,
            seed=seed + i,
            metric_start_s=0.0,  # every sample is data; tracking metrics are not the point
            trajectory=TrajectoryConfig(kind),
        )

        def factory(traj: Trajectory, params: CrazyflieParams, dt: float, i: int = i) -> Controller:
            return DitheredPID(traj, params, dt, seed=seed + 100 + i)

        parts.append(fly(sc, factory, name=sc.name))
    return Dataset.concat(parts)
