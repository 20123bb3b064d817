"""The controllers by name: recipes of parts, imported only when built, and their settings.

Every MPC is one :class:`~mpc_pinn.control.mpc.MPCController` composed of parts (a prediction
model, disturbance handling, a learner); a name is a :class:`Recipe` of them, with a settings
dataclass named by import path, so listing the names (``mpc-pinn --help``) imports nothing heavy,
checking a ``--set`` key imports only the settings modules (none imports torch), and flying
``pid`` or ``nominal`` never imports torch. :func:`register` adds a recipe of one's own.

Settings come, in this order, from the controller's defaults, the scenario's ``[controller]``
table (keys a controller does not have are skipped for it), its ``[controllers.NAME]`` table
(every key must exist), :data:`REALTIME` where the scenario emulates real time
(``[sim] realtime``), and the caller's overrides (``--set KEY=VALUE``; :func:`resolve_settings`).
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from functools import partial
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from mpc_pinn.control.parts import DisturbanceKind
from mpc_pinn.errors import ConfigError
from mpc_pinn.tables import Word, apply_overrides, claim, flatten, has_key, valid_keys

if TYPE_CHECKING:
    from mpc_pinn.control.controller import Controller
    from mpc_pinn.vehicle.params import CrazyflieParams
    from mpc_pinn.world.scenario import Scenario
    from mpc_pinn.world.trajectories import Trajectory


class ModelKind(Word):
    """A recipe's prediction model."""

    NOMINAL = "nominal"
    """The nominal dynamics (CasADi, exact Jacobians)."""
    PINN = "pinn"
    """A physics-informed network from a checkpoint (``pinn.checkpoint``)."""


class LearnerKind(Word):
    """What a recipe's learned model learns with (``learner.cbp`` picks CBP or plain Adam)."""

    NONE = "none"
    """Nothing: the model stays as built."""
    ONLINE = "online"
    """The online learner (``learner.*``): continual backprop, or plain Adam."""
    HEAD = "head"
    """The online learner slowly, and the output layer by a Kalman filter every step."""


#: ``(trajectory, params, dt, settings) -> PredictionModel``: a prediction model of a user's.
ModelFactory = Callable[..., Any]


@dataclass(frozen=True)
class Recipe:
    """One registered controller: its settings and the parts it is composed of.

    Attributes:
        name: Registry name (``--controller NAME``).
        settings: ``module:Class`` of its settings dataclass (a module without torch), or
            the class itself.
        summary: One line on what it is.
        model: The prediction model (:class:`ModelKind`), or a factory of a user's
            ``(trajectory, params, dt, settings) -> PredictionModel``. Ignored by ``pid``.
        disturbance: Disturbance handling (:class:`~mpc_pinn.control.parts.DisturbanceKind`).
        learner: What learns (:class:`LearnerKind`; needs a ``pinn`` model).
        controller: ``module:Class`` of a controller that is not the composed MPC (the PID),
            or "" for the MPC.
    """

    name: str
    settings: str | type
    summary: str = ""
    model: ModelKind | str | ModelFactory = ModelKind.NOMINAL
    disturbance: DisturbanceKind | str = DisturbanceKind.NONE
    learner: LearnerKind | str = LearnerKind.NONE
    controller: str = ""

    def __post_init__(self) -> None:
        if not callable(self.model):
            object.__setattr__(self, "model", _member(ModelKind, self.model, "model", self.name))
        object.__setattr__(
            self,
            "disturbance",
            _member(DisturbanceKind, self.disturbance, "disturbance", self.name),
        )
        object.__setattr__(
            self, "learner", _member(LearnerKind, self.learner, "learner", self.name)
        )
        if self.learner is not LearnerKind.NONE and self.model is not ModelKind.PINN:
            raise ConfigError(
                f"recipe {self.name!r}: learner {self.learner.value!r} needs the 'pinn' model, "
                f"got {self.model!r}"
            )

    def settings_class(self) -> type:
        """The settings dataclass (imports its module, never torch)."""
        return _load(self.settings) if isinstance(self.settings, str) else self.settings

    def build(
        self, trajectory: Trajectory, params: CrazyflieParams, dt: float, settings: Any = None
    ) -> Controller:
        """The controller of this recipe (``settings`` None: the settings class's defaults)."""
        cls = self.settings_class()
        if settings is None:
            settings = cls()
        if not isinstance(settings, cls):
            raise ConfigError(
                f"controller {self.name!r} takes {cls.__name__} settings, got "
                f"{type(settings).__name__}"
            )
        if self.controller:
            return _load(self.controller)(trajectory, params, dt, settings)
        from mpc_pinn.control.mpc import MPCController
        from mpc_pinn.control.parts import disturbance_part

        model, learned = None, None
        if callable(self.model):
            model = self.model(trajectory, params, dt, settings)
            if "torch" in sys.modules:  # a user's torch model: one thread, as the PINN's
                from mpc_pinn.learning.learner import set_torch_threads

                set_torch_threads(1)
        elif self.model is ModelKind.PINN:
            from mpc_pinn.learning.pinn_mpc import LearnedModel

            learns = self.learner is not LearnerKind.NONE
            learned = LearnedModel(
                settings, dt, learner=settings.learner if learns else None,
                head=settings.head if self.learner is LearnerKind.HEAD else None, name=self.name,
                params=params,
            )  # fmt: skip
        disturbance = disturbance_part(self.disturbance, settings)
        try:
            return MPCController(
                trajectory, params, dt, settings, model,
                disturbance=disturbance, learned=learned, name=self.name,
            )  # fmt: skip
        except BaseException:
            if learned is not None:
                learned.close()
            raise


def _member(enum: type[StrEnum], value: Any, what: str, name: str) -> Any:
    try:
        return enum(value)
    except ValueError:
        raise ConfigError(
            f"recipe {name!r}: {what} must be one of {[m.value for m in enum]}, got {value!r}"
        ) from None


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


_C, _L = "mpc_pinn.control", "mpc_pinn.learning"
_OBS, _KF, _ORACLE = DisturbanceKind.OBSERVER, DisturbanceKind.KALMAN, DisturbanceKind.ORACLE
_PINN, _ONLINE, _HEAD = ModelKind.PINN, LearnerKind.ONLINE, LearnerKind.HEAD
#: Every controller, by registry name: a recipe of parts each.
CONTROLLERS: dict[str, Recipe] = {
    r.name: r
    for r in (
        Recipe("pid", f"{_C}.pid:PIDSettings", "cascaded geometric PID with feed-forward",
               controller=f"{_C}.pid:PIDController"),
        Recipe("nominal", f"{_C}.mpc:MPCSettings", "LTV-MPC with the nominal model"),
        Recipe("dob", f"{_C}.mpc:DOBSettings", "the nominal MPC with a disturbance observer",
               disturbance=_OBS),
        Recipe("oracle", f"{_C}.mpc:MPCSettings",
               "the nominal MPC told the true disturbance (a reference, not flyable)",
               disturbance=_ORACLE),
        Recipe("offset-free", f"{_C}.mpc:OffsetFreeSettings",
               "the nominal MPC with disturbance states in the Kalman filter", disturbance=_KF),
        Recipe("pinn-offline", f"{_L}.config:PINNSettings", "MPC with the frozen offline PINN",
               model=_PINN),
        Recipe("pinn-online", f"{_L}.config:PINNOnlineSettings",
               "PINN-MPC learning online with CBP", model=_PINN, learner=_ONLINE),
        Recipe("pinn-online-adam", f"{_L}.config:PINNOnlineAdamSettings",
               "PINN-MPC learning online with plain Adam", model=_PINN, learner=_ONLINE),
        Recipe("pinn-online-kf", f"{_L}.config:PINNOnlineKFSettings",
               "slow CBP features, output layer by a Kalman filter", model=_PINN, learner=_HEAD),
        Recipe("pinn-online-dob", f"{_L}.config:PINNOnlineDOBSettings",
               "learning PINN-MPC with the observer", model=_PINN, disturbance=_OBS,
               learner=_ONLINE),
        Recipe("pinn-offline-dob", f"{_L}.config:PINNOfflineDOBSettings",
               "frozen PINN-MPC with the observer", model=_PINN, disturbance=_OBS),
    )
}  # fmt: skip
#: The shipped recipes' names (the ones a user registers come after them).
SHIPPED = tuple(CONTROLLERS)


def register(
    name: str,
    base: str | None = None,
    *,
    settings: str | type | None = None,
    model: ModelKind | str | ModelFactory | None = None,
    disturbance: DisturbanceKind | str | None = None,
    learner: LearnerKind | str | None = None,
    summary: str = "",
    replace: bool = False,
) -> Recipe:
    """Register a controller of your own: a recipe of parts, flown by name like any other.

    Start from the recipe ``base`` and change some of its parts, e.g. the frozen PINN with
    the Kalman disturbance states, or the observer MPC with a network of your own::

        mp.register("pinn-offline-kalman", "pinn-offline", disturbance="kalman")
        mp.register("dob-greybox", "dob", model=lambda traj, params, dt, s: my_model(dt))

    A part's settings come from the recipe's settings class where it has them (``observer``,
    ``offset_free``), else from the part's defaults; ``--set`` and scenario tables reach the
    keys the settings class has. The recipe is registered in this process: a sweep's Dask
    workers are other processes and do not know it (sweep it with ``workers=0``).

    Args:
        name: The new name (letters, digits, ``-``, ``_``, ``.``, ``+``).
        base: A registered recipe to start from (default: ``nominal``'s parts).
        settings: The settings class (default: the base's).
        model: The prediction model replacing the base's (:class:`ModelKind`, or a factory).
        disturbance: Disturbance handling replacing the base's.
        learner: What learns, replacing the base's (:class:`LearnerKind`).
        summary: One line on what it is.
        replace: Allow replacing another definition under ``name``.

    Returns:
        The registered recipe.

    Raises:
        ConfigError: A bad name or part, an unknown base, or ``name`` taken (without
            ``replace``); a shipped name can never be replaced.
    """
    if not (
        name.isascii() and name[:1].isalnum() and all(ch.isalnum() or ch in "-_.+" for ch in name)
    ):
        raise ConfigError(
            f"register: a controller name is ASCII letters, digits, -, _, . or + (starting "
            f"with a letter or digit), got {name!r}"
        )
    if name in SHIPPED:
        raise ConfigError(f"register: {name!r} is a shipped controller; choose another name")
    start = entry(base) if base is not None else CONTROLLERS["nominal"]
    if start.controller:
        raise ConfigError(f"register: {base!r} is not an MPC recipe; its parts cannot change")
    recipe = Recipe(
        name,
        settings if settings is not None else start.settings,
        summary or f"{start.name} with other parts",
        model if model is not None else start.model,
        disturbance if disturbance is not None else start.disturbance,
        learner if learner is not None else start.learner,
    )
    fields = {f.name for f in dataclasses.fields(recipe.settings_class())}
    needs = {
        "pinn": recipe.model is ModelKind.PINN,
        "learner": recipe.learner is not LearnerKind.NONE,
        "head": recipe.learner is LearnerKind.HEAD,
    }
    missing = [f for f, needed in needs.items() if needed and f not in fields]
    if missing:
        raise ConfigError(
            f"register: {name!r} needs settings with {', '.join(missing)}; "
            f"{recipe.settings_class().__name__} has none (pass settings=, e.g. the settings "
            "of a shipped recipe with these parts)"
        )
    claim(CONTROLLERS, name, recipe, replace, "register")
    return recipe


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


def frozen_counterpart(name: str) -> str | None:
    """The shipped controller a learning one is without its learning, or None if not learning.

    The recipe of the same model and disturbance handling with no learner (``pinn-online-dob``:
    ``pinn-offline-dob``; ``pinn-online``, ``pinn-online-adam``, ``pinn-online-kf``:
    ``pinn-offline``).
    """
    recipe = entry(name)
    if recipe.learner is LearnerKind.NONE:
        return None
    for other in CONTROLLERS.values():
        if (
            other.learner is LearnerKind.NONE
            and other.model == recipe.model
            and other.disturbance == recipe.disturbance
            and not other.controller
        ):
            return other.name
    return None


def names() -> list[str]:
    """The registered controllers' names, in registry order."""
    return list(CONTROLLERS)


def entry(name: str) -> Recipe:
    """The registered controller ``name``, or a ConfigError listing the names."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ConfigError(
            f"unknown controller {name!r}; available: {', '.join(CONTROLLERS)}"
        ) from None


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
    return entry(name).build(trajectory, params, dt, settings)


def controller_factory(name: str, settings: Any = None) -> partial[Controller]:
    """``(trajectory, params, dt) -> controller`` for the runner, with these settings."""
    return partial(entry(name).build, settings=settings)
