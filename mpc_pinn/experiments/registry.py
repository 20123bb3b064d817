"""The controllers by name, imported only when built, and their settings from outside the code.

Each entry names the controller class and its settings dataclass by import path, so listing the
names (``mpc-pinn --help``) imports nothing, checking a ``--set`` key imports only the settings
modules (none imports torch), and flying ``pid`` or ``nominal`` never imports torch.

Settings come, in this order, from the controller's defaults, the scenario's ``[controller]``
table (keys a controller does not have are skipped for it), its ``[controllers.NAME]`` table
(every key must exist), :data:`REALTIME` where the scenario emulates real time
(``[sim] realtime``), and the caller's overrides (``--set KEY=VALUE``; :func:`resolve_settings`).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import partial
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from mpc_pinn.errors import ConfigError
from mpc_pinn.tables import apply_overrides, flatten, has_key, valid_keys

if TYPE_CHECKING:
    from mpc_pinn.control.controller import Controller
    from mpc_pinn.vehicle.params import CrazyflieParams
    from mpc_pinn.world.scenario import Scenario
    from mpc_pinn.world.trajectories import Trajectory


@dataclass(frozen=True)
class Entry:
    """One registered controller.

    Attributes:
        name: Registry name (``--controller NAME``).
        controller: ``module:Class`` of the controller.
        settings: ``module:Class`` of its settings dataclass (a module without torch).
        summary: One line on what it is.
    """

    name: str
    controller: str
    settings: str
    summary: str

    def controller_class(self) -> type[Controller]:
        """The controller class (imports its module)."""
        return _load(self.controller)

    def settings_class(self) -> type:
        """The settings dataclass (imports its module, never torch)."""
        return _load(self.settings)


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


_C, _L = "mpc_pinn.control", "mpc_pinn.learning"
#: Every controller, by registry name.
CONTROLLERS: dict[str, Entry] = {
    e.name: e
    for e in (
        Entry("pid", f"{_C}.pid:PIDController", f"{_C}.pid:PIDSettings",
              "cascaded geometric PID with feed-forward"),
        Entry("nominal", f"{_C}.mpc:MPCController", f"{_C}.mpc:MPCSettings",
              "LTV-MPC with the nominal model"),
        Entry("dob", f"{_C}.mpc:DOBController", f"{_C}.mpc:DOBSettings",
              "the nominal MPC with a disturbance observer"),
        Entry("oracle", f"{_C}.mpc:OracleController", f"{_C}.mpc:MPCSettings",
              "the nominal MPC told the true disturbance (a reference, not flyable)"),
        Entry("offset-free", f"{_C}.offset_free:OffsetFreeController",
              f"{_C}.offset_free:OffsetFreeSettings",
              "the nominal MPC with disturbance states in the Kalman filter"),
        Entry("pinn-offline", f"{_L}.pinn_mpc:PINNController", f"{_L}.config:PINNSettings",
              "MPC with the frozen offline PINN"),
        Entry("pinn-online", f"{_L}.pinn_mpc:PINNOnlineController",
              f"{_L}.config:PINNOnlineSettings", "PINN-MPC learning online with CBP"),
        Entry("pinn-online-adam", f"{_L}.pinn_mpc:PINNOnlineAdamController",
              f"{_L}.config:PINNOnlineAdamSettings", "PINN-MPC learning online with plain Adam"),
        Entry("pinn-online-kf", f"{_L}.pinn_mpc:PINNOnlineKFController",
              f"{_L}.config:PINNOnlineKFSettings",
              "slow CBP features, output layer by a Kalman filter"),
        Entry("pinn-online-dob", f"{_L}.pinn_mpc:PINNOnlineDOBController",
              f"{_L}.config:PINNOnlineDOBSettings", "learning PINN-MPC with the observer"),
        Entry("pinn-offline-dob", f"{_L}.pinn_mpc:PINNOfflineDOBController",
              f"{_L}.config:PINNOfflineDOBSettings", "frozen PINN-MPC with the observer"),
    )
}  # fmt: skip


#: The settings a flight that emulates real time (``[sim] realtime = true``) flies with, where
#: the controller has them: each QP capped at 10 ms of wall time (half the 1/48 s control period,
#: leaving the rest of the step its share), and an emulated learner's networks delivered as many
#: control steps late as their training took wall time. Without it every deadline is simulated
#: (no QP time cap; a learner's network one control step after its update), and a flight gives
#: the same digits under any load.
REALTIME: Mapping[str, Any] = MappingProxyType(
    {"mpc.osqp.time_limit_s": 0.01, "learner.latency_steps": 0}
)


def wall_clock(settings: Any) -> list[str]:
    """The settings of ``settings`` that make a flight read the wall clock (empty: none).

    For the provenance: a flight whose list is empty repeats bit for bit on one machine and
    gives the same digits under any load.
    """
    out = []
    mpc = getattr(settings, "mpc", None)
    if mpc is not None and mpc.osqp.time_limit_s > 0:
        out.append(f"mpc.osqp.time_limit_s={mpc.osqp.time_limit_s:g}")
    learner = getattr(settings, "learner", None)
    if learner is not None:
        mode = str(learner.mode)
        if mode in ("thread", "process"):
            out.append(f"learner.mode={mode}")
        elif mode == "emulated" and learner.latency_steps == 0:
            out.append("learner.latency_steps=0")
    return out


def names() -> list[str]:
    """The registered controllers' names, in registry order."""
    return list(CONTROLLERS)


def entry(name: str) -> Entry:
    """The registered controller ``name``, or a ConfigError listing the names."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ConfigError(
            f"unknown controller {name!r}; available: {', '.join(CONTROLLERS)}"
        ) from None


def controller_class(name: str) -> type[Controller]:
    """The controller class registered as ``name`` (imports its module)."""
    return entry(name).controller_class()


def check_overrides(overrides: Mapping[str, Any], names: Iterable[str], source: str) -> None:
    """Refuse a key that none of the controllers ``names`` has, listing theirs."""
    classes = {n: entry(n).settings_class() for n in names}
    for key in overrides:
        if not any(has_key(cls, key) for cls in classes.values()):
            keys = sorted({k for cls in classes.values() for k in valid_keys(cls)})
            raise ConfigError(
                f"{source}: no controller here ({', '.join(classes)}) has a setting {key!r}; "
                f"valid keys: {', '.join(keys)}"
            )


def resolve_settings(
    name: str,
    scenario: Scenario | None = None,
    overrides: Mapping[str, Any] | None = None,
    source: str = "--set",
) -> Any:
    """The settings of controller ``name``: defaults, then the scenario's tables, then overrides.

    Args:
        name: Registry name.
        scenario: Its ``controller`` table applies where the controller has the key; its
            ``controllers[name]`` table must name only keys the controller has.
        overrides: Dotted keys (``mpc.horizon``) to values; applied where the controller has
            the key (check them against every flown controller with :func:`check_overrides`).
        source: Where ``overrides`` came from, for messages.

    Raises:
        ConfigError: A key the controller must have is unknown, or a value is bad; the message
            names the key, where it came from and the valid keys.
    """
    cls = entry(name).settings_class()
    settings = cls()
    if scenario is not None:
        where = scenario.source or scenario.name
        common = flatten(scenario.controller)
        check_overrides(common, CONTROLLERS, f"{where} [controller]")
        mine = {k: v for k, v in common.items() if has_key(cls, k)}
        settings = apply_overrides(settings, mine, f"{where} [controller]")
        unknown = sorted(set(scenario.controllers) - set(CONTROLLERS))
        if unknown:
            raise ConfigError(
                f"{where}: [controllers.{unknown[0]}] is not a controller; available: "
                f"{', '.join(CONTROLLERS)}"
            )
        for other, table in scenario.controllers.items():
            table_source = f"{where} [controllers.{other}]"
            if other == name:
                settings = apply_overrides(settings, flatten(table), table_source)
            else:  # checked too, so a bad table is refused whichever controller flies
                apply_overrides(entry(other).settings_class()(), flatten(table), table_source)
        if scenario.sim.realtime:
            mine = {k: v for k, v in REALTIME.items() if has_key(cls, k)}
            settings = apply_overrides(settings, mine, f"{where} [sim] realtime")
    if overrides:
        mine = {k: v for k, v in overrides.items() if has_key(cls, k)}
        settings = apply_overrides(settings, mine, source)
    return settings


def make_controller(
    name: str,
    trajectory: Trajectory,
    params: CrazyflieParams,
    dt: float,
    settings: Any = None,
) -> Controller:
    """Build the registered controller ``name`` (``settings`` None: its defaults)."""
    return controller_class(name)(trajectory, params, dt, settings)


def controller_factory(name: str, settings: Any = None) -> partial[Controller]:
    """``(trajectory, params, dt) -> controller`` for the runner, with these settings."""
    return partial(controller_class(name), settings=settings)
