"""Flown data: (x, u, x_next) samples from closed-loop flights in the simulator."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mpc_pinn.controllers.base import Controller
from mpc_pinn.controllers.pid import PIDController
from mpc_pinn.log import Log
from mpc_pinn.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.runner import run
from mpc_pinn.scenario import Scenario, TrajectoryConfig
from mpc_pinn.trajectories import Trajectory


@dataclass
class Dataset:
    """Transitions x -> y = x_next under thrusts u, with where each came from.

    Attributes:
        x: States, (n, 13).
        u: Thrusts, N, (n, 4).
        y: Next states one control period later, (n, 13).
        t: Time of each sample in its flight, s, (n,).
        force: The simulator's true mean disturbance force over each step, N, (n, 3).
        source: Flight name of each sample, (n,).
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    t: np.ndarray
    force: np.ndarray
    source: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=object))

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @classmethod
    def from_log(cls, log: Log, name: str | None = None) -> Dataset:
        """The transitions of a flight."""
        n = log.n_steps
        return cls(
            x=log.x[:n].copy(),
            u=log.u.copy(),
            y=log.x[1 : n + 1].copy(),
            t=log.t[:n].copy(),
            force=log.external_force.copy(),
            source=np.full(n, name or log.scenario, dtype=object),
        )

    @classmethod
    def concat(cls, parts: Sequence[Dataset]) -> Dataset:
        """All samples of ``parts`` in order."""
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                     ("x", "u", "y", "t", "force", "source")))  # fmt: skip

    def subset(self, mask: np.ndarray) -> Dataset:
        """The samples where ``mask`` (bool or index array) selects."""
        return Dataset(self.x[mask], self.u[mask], self.y[mask], self.t[mask],
                       self.force[mask], self.source[mask])  # fmt: skip

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(x, u, y) as float64 tensors."""
        return tuple(torch.as_tensor(a, dtype=torch.float64) for a in (self.x, self.u, self.y))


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
    params: CrazyflieParams = CRAZYFLIE,
    name: str | None = None,
) -> Dataset:
    """Fly ``scenario`` and return its transitions (raises if the flight crashed)."""
    log = run(scenario, controller, params)
    if log.crashed:
        raise RuntimeError(f"data flight {scenario.name} crashed: {log.crash_reason}")
    return Dataset.from_log(log, name or scenario.name)


def offline_flights(
    duration_s: float = 20.0,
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
            trajectory=TrajectoryConfig(kind),
        )

        def factory(traj: Trajectory, params: CrazyflieParams, dt: float, i: int = i) -> Controller:
            return DitheredPID(traj, params, dt, seed=seed + 100 + i)

        parts.append(fly(sc, factory, name=sc.name))
    return Dataset.concat(parts)
