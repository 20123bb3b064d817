"""A plant of your own: the Crazyflie's rigid body in plain numpy, flown by the package's MPCs.

``NumpyPlant`` is what a user writes to fly the package's controllers on a simulator (or a
vehicle bridge) of their own: ``reset``, ``step`` and ``close`` (``docs/plants.md``). It
integrates the rigid-body dynamics with RK4 at the scenario's physics rate, with the nominal
Crazyflie parameters and a linear body-frame drag, in numpy only (none of the package's CasADi
or torch dynamics). PyBullet integrates the same physics differently (semi-implicit Euler, its
own constraint solver), so the two flights are close, not equal.

Run it from the repository's top folder::

    python examples/numpy_plant.py                 # dob and pinn-online-dob, 6 s, square_calm
    python examples/numpy_plant.py --duration 20 --controllers pid,dob

It prints each controller's position RMSE on this plant next to the PyBullet flight's.
"""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING

import numpy as np

import mpc_pinn as mp
from mpc_pinn.vehicle.params import CRAZYFLIE, YAW_SIGNS, CrazyflieParams

if TYPE_CHECKING:
    from mpc_pinn.world.scenario import Scenario


def rotation(q: np.ndarray) -> np.ndarray:
    """Body-to-world rotation matrix of the unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


class NumpyPlant:
    """The Crazyflie as a rigid body: RK4 at the physics rate, thrust held over a control period.

    State x (13): position p (world, m), quaternion q (w, x, y, z), velocity v (world, m/s),
    body rates ω (rad/s); input u (4): motor thrusts, N, clipped to [0, max thrust].

    Args:
        physics_dt: Physics step, s (the scenario's ``sim.physics_dt``).
        substeps: Physics steps per control period (the scenario's ``sim.substeps``).
        params: The vehicle's parameters (mass, inertia, rotor positions, yaw torque).
        drag: Linear drag coefficients along the body axes, N·s/m (zeros: no drag).
    """

    def __init__(
        self,
        physics_dt: float,
        substeps: int,
        params: CrazyflieParams = CRAZYFLIE,
        drag: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.h = physics_dt
        self.substeps = substeps
        self.mass = params.mass
        self.g = params.gravity
        self.inertia = np.asarray(params.inertia)
        self.f_max = params.max_thrust
        rotors = params.rotor_positions
        # [T, τx, τy, τz] = mix @ F: τ = r × (0, 0, F) at each rotor, yaw from the rotors' drag.
        self.mix = np.stack(
            [np.ones(4), rotors[:, 1], -rotors[:, 0], params.torque_to_thrust * np.array(YAW_SIGNS)]
        )
        self.drag = np.asarray(drag, dtype=float)
        self.x = np.zeros(13)

    def reset(self, seed: int, x0: np.ndarray) -> np.ndarray:
        """Start from ``x0`` (this plant has no randomness: ``seed`` is not used)."""
        self.x = np.array(x0, dtype=float)
        return self.x.copy()

    def drag_force(self, x: np.ndarray) -> np.ndarray:
        """Drag in still air, world frame, N: R · diag(drag) · Rᵀ · (−v)."""
        rot = rotation(x[3:7])
        return rot @ (self.drag * (rot.T @ -x[7:10]))

    def derivative(self, x: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """dx/dt of the rigid body under collective thrust and body torques ``wrench``."""
        q, v, w = x[3:7], x[7:10], x[10:13]
        rot = rotation(q / np.linalg.norm(q))
        qw, qx, qy, qz = q
        wx, wy, wz = w
        q_dot = 0.5 * np.array(
            [
                -qx * wx - qy * wy - qz * wz,
                qw * wx + qy * wz - qz * wy,
                qw * wy - qx * wz + qz * wx,
                qw * wz + qx * wy - qy * wx,
            ]
        )
        v_dot = (rot[:, 2] * wrench[0] + self.drag_force(x)) / self.mass
        v_dot[2] -= self.g
        w_dot = (wrench[1:] - np.cross(w, self.inertia * w)) / self.inertia
        return np.concatenate([v, q_dot, v_dot, w_dot])

    def step(self, u: np.ndarray) -> tuple[np.ndarray, mp.PlantStep]:
        """Hold thrusts ``u`` for one control period: the next state and the period's report."""
        thrust = np.clip(np.asarray(u, dtype=float), 0.0, self.f_max)
        wrench = self.mix @ thrust
        states = np.empty((self.substeps, 13))
        force = np.zeros(3)
        x, h = self.x, self.h
        for i in range(self.substeps):
            force += self.drag_force(x) / self.substeps
            k1 = self.derivative(x, wrench)
            k2 = self.derivative(x + 0.5 * h * k1, wrench)
            k3 = self.derivative(x + 0.5 * h * k2, wrench)
            k4 = self.derivative(x + h * k3, wrench)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            x[3:7] /= np.linalg.norm(x[3:7])  # the runner checks |q| = 1 to 1e-6
            states[i] = x
        self.x = x
        report = mp.PlantStep(
            states=states,  # required: the sensor samples every physics step
            external_force=force,  # optional (NaN if not given): the drag, mean over the period
            wind_velocity=np.zeros(3),  # still air
            applied_thrust=thrust,
            clipped=int(np.count_nonzero(thrust != u)),
        )
        return x.copy(), report

    def close(self) -> None:
        """Nothing to release."""


def plant_for(scenario: Scenario) -> NumpyPlant:
    """A numpy plant at the scenario's physics rate, with its linear drag (if any)."""
    drag = scenario.drag
    coeffs = tuple(drag.coeffs) if drag.enabled and drag.kind == "linear" else (0.0, 0.0, 0.0)
    return NumpyPlant(scenario.sim.physics_dt, scenario.sim.substeps, drag=coeffs)


def main() -> None:
    """Fly each controller on the numpy plant and on PyBullet; print both RMSEs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="square_calm")
    parser.add_argument("--controllers", default="dob,pinn-online-dob")
    parser.add_argument("--duration", type=float, default=6.0, help="s")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sc, _ = mp.scenario_for(args.scenario, seed=args.seed, duration_s=args.duration)
    print(f"{sc.name}, {args.duration:g} s, seed {args.seed}: position RMSE after "
          f"{sc.metric_start_s:g} s, cm")  # fmt: skip
    print(f"{'controller':<18} {'numpy plant':>12} {'PyBullet':>10} {'wall s':>8}")
    for name in args.controllers.split(","):
        tic = time.perf_counter()
        mine = mp.fly(sc, name, plant=plant_for(sc))
        wall = time.perf_counter() - tic
        ref = mp.fly(sc, name)
        assert mine.provenance["plant"]["source"] == "caller"
        rmse = [100 * log.summary()["pos_rmse_m"] for log in (mine, ref)]
        crashed = " (crashed: " + mine.crash_reason + ")" if mine.crashed else ""
        print(f"{name:<18} {rmse[0]:>12.3f} {rmse[1]:>10.3f} {wall:>8.1f}{crashed}")


if __name__ == "__main__":
    main()
