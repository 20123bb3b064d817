"""mpc_pinn: learning-based MPC for a simulated Crazyflie 2.0 quadrotor in wind.

The package flies a PyBullet Crazyflie through square and lemniscate trajectories in wind, with
a cascaded PID, a nominal-model MPC, disturbance-observer and oracle baselines, and MPCs whose
prediction model is a physics-informed neural network adapted online with continual
backpropagation. The public face is this module; its names load their modules when first used,
so ``import mpc_pinn`` loads neither torch nor PyBullet::

    import mpc_pinn as mp

    log = mp.fly("square_real", "pinn-online-dob", seed=3)
    print(log.summary()["pos_rmse_m"], mp.controllers())
    mp.register("pinn-offline-kalman", "pinn-offline", disturbance="kalman")  # a new recipe

The layout (vehicle, world, control, learning, experiments, cli) is mapped in
``docs/ARCHITECTURE.md``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Public name -> "module:attribute", imported on first use.
_LAZY = {
    "fly": "mpc_pinn.experiments.fly:fly",
    "settings_for": "mpc_pinn.experiments.fly:settings_for",
    "scenario_for": "mpc_pinn.experiments.fly:scenario_for",
    "sweep": "mpc_pinn.experiments.sweep:run_sweep",
    "load_scenario": "mpc_pinn.world.scenario:load_scenario",
    "controllers": "mpc_pinn.experiments.registry:names",
    "register": "mpc_pinn.experiments.registry:register",
    "Log": "mpc_pinn.experiments.log:Log",
    "ResultTable": "mpc_pinn.experiments.sweep:ResultTable",
    "ConfigError": "mpc_pinn.errors:ConfigError",
    "Plant": "mpc_pinn.world.bridge:Plant",
    "PlantStep": "mpc_pinn.world.bridge:PlantStep",
}

__all__ = [
    "ConfigError",
    "Log",
    "Plant",
    "PlantStep",
    "ResultTable",
    "__version__",
    "controllers",
    "fly",
    "load_scenario",
    "register",
    "scenario_for",
    "settings_for",
    "sweep",
]

if TYPE_CHECKING:
    from mpc_pinn.errors import ConfigError
    from mpc_pinn.experiments.fly import fly, scenario_for, settings_for
    from mpc_pinn.experiments.log import Log
    from mpc_pinn.experiments.registry import names as controllers
    from mpc_pinn.experiments.registry import register
    from mpc_pinn.experiments.sweep import ResultTable
    from mpc_pinn.experiments.sweep import run_sweep as sweep
    from mpc_pinn.world.bridge import Plant, PlantStep
    from mpc_pinn.world.scenario import load_scenario


def __getattr__(name: str) -> Any:
    try:
        target = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'mpc_pinn' has no attribute {name!r}") from None
    module, _, attr = target.partition(":")
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
