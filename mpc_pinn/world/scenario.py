"""Scenario files: TOML -> typed, validated dataclasses -> a simulator and a trajectory.

A scenario names everything a closed-loop run needs except the controller. Unknown keys and bad
values are refused with a :class:`ConfigError` that names the key and the file. Example::

    name = "square_wind"
    duration_s = 20.0
    seed = 0
    [trajectory]
    kind = "square"          # hover | line | circle | square | lemniscate | a registered one
    speed = 0.5              # further keys go to the trajectory's constructor
    [sim]                    # SimConfig fields
    physics_hz = 240.0
    [wind]
    steady = [2.4, 1.8, 0.0] # m/s, world frame
    [wind.dryden]            # either sigma + length_scale, or w20 (+ altitude_m)
    w20 = 3.0
    [[wind.gusts]]
    start_s = 5.0
    duration_s = 1.0
    amplitude = [0.0, 1.0, 0.0]
    [[wind.models]]          # a wind model registered with wind.register_wind_model
    kind = "rotating"        # (a name of yours); further keys go to its factory
    [drag]
    kind = "linear"          # linear (coeffs, quadratic) | rotor (rotor_coeffs)
    coeffs = [5.56e-3, 5.56e-3, 6.25e-3]
    [force]                  # the paper's per-step Gaussian force
    sigma_n = 0.006
    [model]                  # the controllers' nominal CrazyflieParams, changed
    motor_tau_s = 0.045
    command_delay_s = 0.0208 # the command delay they are told (whole physics steps), s
    [plant]                  # the simulated vehicle: nominal parameters times these
    mass_factor = 1.1
    inertia_factor = 1.2     # or [fx, fy, fz]
    motor_gains = [1.0, 0.97, 1.0, 1.0]
    motor_gain_spread = 0.02 # each run: gains × U[1 − s, 1 + s], from the seed
    com_offset_m = [0.002, 0.0, 0.0]
    [ground_effect]
    enabled = true
    [battery]                # thrust gain start + (end − start) · min(t / duration_s, 1)^shape
    gain_end = 0.9
    [[events]]
    at_s = 8.0
    kind = "mass"            # the plant mass becomes mass_factor × its initial mass
    mass_factor = 1.15
    [[events]]
    at_s = 12.0
    kind = "wind"            # the steady wind steps to this velocity, m/s
    steady = [0.0, 2.0, 0.0]
    [[events]]
    at_s = 14.0
    kind = "motor"           # motor 0-3 gives thrust_factor × its thrust from now on
    motor = 2
    thrust_factor = 0.7
    [[events]]
    at_s = 16.0
    kind = "sensor"          # the sensor fails for duration_s: "missing" (nothing delivered)
    duration_s = 0.1         # or "frozen" (the last values repeated as if fresh)
    mode = "frozen"

A file may start from another: ``base = "square_real"`` (a shipped name, or a file beside this
one) takes that scenario's tables and this file's keys change them; a table merges key by key,
any other value (an array of tables such as ``[[events]]`` too) replaces the base's.

The plant's motor lag, thrust-rate limit and command delay are ``[sim]`` keys (``motor_tau_s``,
``thrust_rate_limit``, ``command_delay_steps``); ``[model] motor_tau_s`` and
``command_delay_s`` are only what the controllers are told.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.errors import ConfigError, InputError, check_event
from mpc_pinn.tables import Word, build, check_enums
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.world.catalog import SUITES, all_scenarios, shipped_scenarios, suite_scenarios
from mpc_pinn.world.dryden import DrydenTurbulence
from mpc_pinn.world.forces import (
    DEFAULT_DRAG_COEFFS,
    ROTOR_DRAG_COEFFS,
    GaussianForce,
    LinearDrag,
    RotorDrag,
)
from mpc_pinn.world.plant import (
    BatterySag,
    GroundEffectConfig,
    MassEvent,
    MotorFault,
    PlantConfig,
)
from mpc_pinn.world.plant import plant_params as _plant_params
from mpc_pinn.world.sensors import SensorConfig, SensorFault, sample_interval_steps
from mpc_pinn.world.simulator import QuadSim, SimConfig
from mpc_pinn.world.trajectories import TRAJECTORIES, Trajectory, make_trajectory
from mpc_pinn.world.wind import (
    CompositeWind,
    ConstantWind,
    Gust,
    ScheduledWind,
    make_wind_model,
)

Vec3 = tuple[float, float, float]

#: The most control steps a run may take. The runner keeps every step in memory (the log's
#: states, estimate, measurement, reference and commands: about 0.7 kB a step), so ten million
#: steps (58 h at 48 Hz) are some 7 GB; a longer run is a typo, refused at load rather than
#: by a MemoryError (or an overflow, for a duration near 1e308 s) when the run starts.
MAX_CONTROL_STEPS = 10_000_000


@dataclass(frozen=True)
class DrydenConfig:
    """Dryden turbulence (MIL-F-8785C): give ``w20`` or both ``sigma`` and ``length_scale``.

    Attributes:
        w20: Wind speed at 20 ft for the low-altitude model, m/s.
        altitude_m: Altitude used by the low-altitude model, m.
        sigma: Per-axis turbulence intensity, m/s (instead of ``w20``).
        length_scale: Per-axis scale lengths, m (with ``sigma``).
        airspeed: Speed advecting the frozen turbulence, m/s; default max(|steady wind|, 0.5).
    """

    w20: float | None = None
    altitude_m: float = 1.0
    sigma: Vec3 | None = None
    length_scale: Vec3 | None = None
    airspeed: float | None = None


@dataclass(frozen=True)
class GustConfig:
    """One discrete (1 − cos) gust: start (s), duration (s), peak amplitude (m/s, world)."""

    start_s: float
    duration_s: float
    amplitude: Vec3


@dataclass(frozen=True)
class WindModelConfig:
    """One ``[[wind.models]]`` table: a registered wind model (``register_wind_model``).

    Attributes:
        kind: The model's registered name.
        options: The table's other keys, its factory's keyword arguments (SI units).
    """

    kind: str
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class WindConfig:
    """Wind velocity field: steady part plus optional turbulence, gusts and added models.

    Attributes:
        steady: Steady wind velocity, world frame, m/s.
        dryden: Dryden turbulence on top of the steady wind, or None.
        gusts: Discrete gusts.
        models: Wind models registered with :func:`~mpc_pinn.world.wind.register_wind_model`,
            added to the rest (each its own random stream, after the others'). The Dryden
            turbulence's default ``airspeed`` is the steady wind's alone: give it where a
            model is the main wind.
    """

    steady: Vec3 = (0.0, 0.0, 0.0)
    dryden: DrydenConfig | None = None
    gusts: tuple[GustConfig, ...] = ()
    models: tuple[WindModelConfig, ...] = ()


class DragKind(Word):
    """The drag law (``DragConfig.kind``)."""

    LINEAR = "linear"
    """Fixed body-frame coefficients (:class:`~mpc_pinn.world.forces.LinearDrag`)."""
    ROTOR = "rotor"
    """Proportional to the summed rotor speed (:class:`~mpc_pinn.world.forces.RotorDrag`)."""


@dataclass(frozen=True)
class DragConfig:
    """Drag law turning airspeed into force (:mod:`mpc_pinn.world.forces`).

    Attributes:
        enabled: Apply drag at all (off reproduces a drag-free plant such as the paper's).
        kind: ``"linear"`` (:class:`~mpc_pinn.world.forces.LinearDrag`: fixed coefficients) or
            ``"rotor"`` (:class:`~mpc_pinn.world.forces.RotorDrag`: proportional to the summed
            rotor speed, as gym-pybullet-drones).
        coeffs: Linear body-frame drag coefficients, N·s/m (kind "linear").
        quadratic: Quadratic drag coefficient, N·s²/m² (kind "linear").
        rotor_coeffs: Body-frame coefficients per rad/s of summed rotor speed, N·s/m per rad/s
            (kind "rotor").
    """

    enabled: bool = True
    kind: DragKind = DragKind.LINEAR
    coeffs: Vec3 = DEFAULT_DRAG_COEFFS
    quadratic: float = 0.0
    rotor_coeffs: Vec3 = ROTOR_DRAG_COEFFS

    def __post_init__(self) -> None:
        check_enums(self)
        if self.kind == "rotor" and (
            self.quadratic != 0.0 or tuple(self.coeffs) != DEFAULT_DRAG_COEFFS
        ):
            raise ConfigError(
                "coeffs and quadratic are for kind = 'linear'; kind = 'rotor' takes rotor_coeffs"
            )
        if self.kind == "linear" and tuple(self.rotor_coeffs) != ROTOR_DRAG_COEFFS:
            raise ConfigError("rotor_coeffs is for kind = 'rotor'; kind = 'linear' takes coeffs")


@dataclass(frozen=True)
class WindEvent:
    """At ``at_s`` (s) the steady wind steps to ``steady`` (world frame, m/s); kind "wind"."""

    at_s: float
    steady: Vec3
    kind: str = "wind"

    def __post_init__(self) -> None:
        check_event("WindEvent", self.kind, "wind", self.at_s)


#: ``[[events]]`` kinds and the event each builds.
EVENT_KINDS: dict[str, type] = {
    "mass": MassEvent, "wind": WindEvent, "motor": MotorFault, "sensor": SensorFault,
}  # fmt: skip
Event = MassEvent | WindEvent | MotorFault | SensorFault


@dataclass(frozen=True)
class ForceConfig:
    """The paper's per-step Gaussian force: N(mean, sigma²) per axis, held per control step.

    Attributes:
        sigma_n: Standard deviation per axis, N.
        mean_n: Mean, world frame, N.
    """

    sigma_n: float = 0.006
    mean_n: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TrajectoryConfig:
    """Reference trajectory: ``kind`` and the keyword arguments of its constructor."""

    kind: str = "square"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    """Everything a closed-loop run needs but the controller.

    Attributes:
        name: Scenario name (defaults to the file's stem).
        description: One line on what the scenario is for.
        duration_s: Length of the run, s.
        seed: Seed of all randomness in the run (wind, noise).
        metric_start_s: Tracking metrics ignore the first this-many seconds (take-off transient).
        initial_offset: Position offset of the initial state from the reference at t = 0, m.
        trajectory: The reference trajectory.
        sim: Simulator settings.
        wind: Wind velocity field.
        drag: Drag law.
        force: Direct Gaussian force disturbance, or None.
        model: The controllers' nominal vehicle parameters (``[model]``: changes of
            :data:`~mpc_pinn.vehicle.params.CRAZYFLIE`).
        plant: How the simulated vehicle differs from ``model``.
        ground_effect: Ground effect on the rotors.
        battery: Thrust gain over the run.
        events: Changes at given times (``[[events]]``): the plant's mass, the steady wind,
            a motor's thrust, the sensor's failures.
        sensors: What the vehicle measures of its state, how often, how noisily, how late.
        estimator: The ``[estimator]`` table, turning measurements into the state estimate
            every controller gets (:class:`~mpc_pinn.control.estimator.EstimatorConfig`
            fields; built and checked by the runner, as the estimator is the controller side's).
        controller: Controller settings for every controller flown here, as a nested table
            (``{"mpc": {"horizon": 30}}``); a key a controller does not have is skipped for it.
            Checked against the controllers' settings when they are built
            (:mod:`mpc_pinn.experiments.registry`).
        controllers: Settings of one controller each, by registry name (every key must exist).
        source: File the scenario was read from, if any.
    """

    name: str = "scenario"
    description: str = ""
    duration_s: float = 20.0
    seed: int = 0
    metric_start_s: float = 2.0
    initial_offset: Vec3 = (0.0, 0.0, 0.0)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    drag: DragConfig = field(default_factory=DragConfig)
    force: ForceConfig | None = None
    model: CrazyflieParams = CRAZYFLIE
    plant: PlantConfig = field(default_factory=PlantConfig)
    ground_effect: GroundEffectConfig = field(default_factory=GroundEffectConfig)
    battery: BatterySag = field(default_factory=BatterySag)
    events: tuple[Event, ...] = ()
    sensors: SensorConfig = field(default_factory=SensorConfig)
    estimator: Mapping[str, Any] = field(default_factory=dict)
    controller: Mapping[str, Any] = field(default_factory=dict)
    controllers: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    source: str = ""

    def __post_init__(self) -> None:
        where = f" in {self.source}" if self.source else ""
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"duration_s must be > 0 s{where}, got {self.duration_s!r}")
        if self.duration_s < self.sim.dt:
            raise ConfigError(
                f"duration_s{where} must cover at least one control step "
                f"({self.sim.dt:.4g} s), got {self.duration_s!r}"
            )
        steps = self.duration_s * self.sim.control_hz  # inf for a duration near 1e308 s
        if not steps <= MAX_CONTROL_STEPS:
            raise ConfigError(
                f"duration_s{where} must be at most {MAX_CONTROL_STEPS:.0e} control steps "
                f"({MAX_CONTROL_STEPS / self.sim.control_hz:.4g} s at {self.sim.control_hz:g} Hz), "
                f"got {self.duration_s!r}"
            )
        if self.seed < 0:
            raise ConfigError(f"seed{where} must be >= 0, got {self.seed!r}")
        if not (0 <= self.metric_start_s < self.duration_s):
            raise ConfigError(
                f"metric_start_s must be in [0, duration_s){where}, got {self.metric_start_s!r}"
            )
        if self.trajectory.kind not in TRAJECTORIES:
            raise ConfigError(
                f"trajectory.kind {self.trajectory.kind!r}{where} is not one of "
                f"{sorted(TRAJECTORIES)} (kinds of your own are registered per process, with "
                "register_trajectory)"
            )
        for i, event in enumerate(self.events):
            if not isinstance(event, Event):
                raise ConfigError(
                    f"events[{i}]{where} must be one of "
                    f"{', '.join(k.__name__ for k in EVENT_KINDS.values())}, got {event!r}"
                )
        prefix = f"{self.source}: " if self.source else ""
        try:
            self.plant_params()
        except ConfigError as err:
            raise ConfigError(f"{prefix}[plant] {err}") from err
        try:
            sample_interval_steps(self.sensors, self.sim.physics_hz)
        except ConfigError as err:
            raise ConfigError(f"{prefix}[sensors] {err}") from err

    @property
    def n_steps(self) -> int:
        """Number of control steps in the run."""
        return round(self.duration_s * self.sim.control_hz)

    def with_overrides(self, **changes: Any) -> Scenario:
        """A copy with some top-level fields replaced (e.g. ``duration_s``, ``seed``)."""
        return dataclasses.replace(self, **changes)

    def build_trajectory(self) -> Trajectory:
        """The reference trajectory object."""
        try:
            return make_trajectory(self.trajectory.kind, **self.trajectory.options)
        except ConfigError as err:
            where = f" ({self.source})" if self.source else ""
            raise ConfigError(f"[trajectory]{where}: {err}") from err

    def nominal_params(self) -> CrazyflieParams:
        """The controllers' vehicle parameters: :data:`CRAZYFLIE` with ``[model]``'s changes."""
        return self.model

    def plant_params(self) -> CrazyflieParams:
        """The simulated vehicle's rigid body: the nominal parameters times ``[plant]``'s factors.

        Its motor lag is ``[sim] motor_tau_s``, not this object's ``motor_tau_s``.
        """
        return _plant_params(self.nominal_params(), self.plant)

    def build_disturbances(
        self,
    ) -> tuple[CompositeWind | None, LinearDrag | RotorDrag | None, GaussianForce | None]:
        """Fresh wind field, drag law and direct force of this scenario (None where absent).

        Wind events make the steady part a :class:`~mpc_pinn.world.wind.ScheduledWind`, put
        where the :class:`~mpc_pinn.world.wind.ConstantWind` would be (first; last if the
        initial steady wind is zero), so the turbulence keeps its random stream.

        Raises:
            ConfigError: A value is impossible; the message names the file and the table.
        """
        where = f"{self.source}: " if self.source else ""
        w = self.wind
        wind_parts: list[Any] = []
        steady: Any = None
        wind_events = [e for e in self.events if isinstance(e, WindEvent)]
        with _table(f"{where}[wind] / [[events]]"):
            if wind_events:
                steady = ScheduledWind(w.steady, [(e.at_s, e.steady) for e in wind_events])
            elif any(w.steady):
                steady = ConstantWind(w.steady)
        if steady is not None and any(w.steady):
            wind_parts.append(steady)
        if w.dryden is not None:
            with _table(f"{where}[wind.dryden]"):
                wind_parts.append(self._dryden())
        for i, g in enumerate(w.gusts):
            with _table(f"{where}[[wind.gusts]] #{i + 1}"):
                wind_parts.append(Gust(g.start_s, g.duration_s, g.amplitude))
        if steady is not None and not any(w.steady):
            wind_parts.append(steady)
        for i, m in enumerate(w.models):  # last: the shipped components keep their streams
            with _table(f"{where}[[wind.models]] #{i + 1} ({m.kind!r})"):
                wind_parts.append(make_wind_model(m.kind, **m.options))
        wind = CompositeWind(wind_parts) if wind_parts else None
        drag: LinearDrag | RotorDrag | None = None
        if self.drag.enabled:
            with _table(f"{where}[drag]"):
                if self.drag.kind == "rotor":
                    drag = RotorDrag(self.plant_params().kf, self.drag.rotor_coeffs)
                else:
                    drag = LinearDrag(self.drag.coeffs, self.drag.quadratic)
        force = None
        if self.force is not None:
            with _table(f"{where}[force]"):
                force = GaussianForce(self.force.sigma_n, self.sim.dt, self.force.mean_n)
        return wind, drag, force

    def sensor_faults(self) -> tuple[SensorFault, ...]:
        """The ``[[events]]`` at which the sensor fails."""
        return tuple(e for e in self.events if isinstance(e, SensorFault))

    def _fault_spans(self) -> list[tuple[float, float]]:
        """(start, end) of every fault that starts within the flight, s (a motor's: at once).

        Faults: motor and sensor events, and ``[[wind.gusts]]``.
        """
        spans = [(e.at_s, e.at_s) for e in self.events if isinstance(e, MotorFault)]
        spans += [(e.at_s, e.at_s + e.duration_s) for e in self.sensor_faults()]
        spans += [(g.start_s, g.start_s + g.duration_s) for g in self.wind.gusts]
        return [(start, end) for start, end in spans if start < self.duration_s]

    def faults_start_s(self) -> float | None:
        """When the first fault starts, s, or None if none."""
        return min((start for start, _ in self._fault_spans()), default=None)

    def faults_end_s(self) -> float | None:
        """When the last fault is over, s (a motor's at once: it stays), or None if none."""
        return max((end for _, end in self._fault_spans()), default=None)

    def build_sim(self) -> QuadSim:
        """A fresh simulator of this scenario's plant, wind, drag, force and events.

        The plant is :meth:`plant_params` (the nominal parameters times ``[plant]``'s factors,
        with its per-motor gains and centre-of-mass offset), never the controllers' object.
        """
        wind, drag, force = self.build_disturbances()
        return QuadSim(
            self.sim,
            self.nominal_params(),
            wind=wind,
            drag=drag,
            force_disturbance=force,
            plant=self.plant,
            battery=self.battery,
            ground_effect=self.ground_effect.enabled,
            plant_events=[e for e in self.events if isinstance(e, MassEvent | MotorFault)],
        )

    def _dryden(self) -> DrydenTurbulence:
        d = self.wind.dryden
        assert d is not None
        airspeed = (
            d.airspeed if d.airspeed is not None else max(np.linalg.norm(self.wind.steady), 0.5)
        )
        if d.w20 is not None:
            if d.sigma is not None or d.length_scale is not None:
                raise ConfigError("give either w20 or sigma + length_scale, not both")
            return DrydenTurbulence.mil_f_8785c(d.w20, d.altitude_m, airspeed, self.sim.physics_dt)
        if d.sigma is None or d.length_scale is None:
            raise ConfigError("needs w20, or sigma and length_scale")
        return DrydenTurbulence(d.sigma, d.length_scale, airspeed, self.sim.physics_dt)


@contextmanager
def _table(where: str) -> Iterator[None]:
    """Re-raise a component's ConfigError / InputError prefixed with the file and table."""
    try:
        yield
    except (ConfigError, InputError) as err:
        raise ConfigError(f"{where} {err}") from err


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def resolve_scenario_path(name_or_path: str | Path) -> Path | Traversable:
    """A scenario file from a path, or from a bare name looked up in the shipped scenarios."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = all_scenarios()
    if path.suffix in ("", ".toml") and path.parent == Path(".") and path.stem in shipped:
        return shipped[path.stem]
    suites = {suite: list(suite_scenarios(suite)) for suite in SUITES}
    raise ConfigError(
        f"no scenario file {str(name_or_path)!r}; shipped scenarios: {list(shipped_scenarios())}; "
        f"suites: {suites}"
    )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (a path, or the name of a shipped one)."""
    path = resolve_scenario_path(name_or_path)
    data = _with_base(_read_toml(path), path, ())
    stem = path.name.removesuffix(".toml")
    return scenario_from_dict(data, source=str(path), default_name=stem)


def scenario_base(name_or_path: str | Path) -> str | None:
    """The ``base`` a scenario file names (as written: a name or a file beside it), or None."""
    base = _read_toml(resolve_scenario_path(name_or_path)).get("base")
    return base.removesuffix(".toml") if isinstance(base, str) and base else None


def _read_toml(path: Path | Traversable) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))  # TOML is UTF-8, whatever the locale
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not valid TOML: not UTF-8 text ({err.reason} at byte {err.start})"
        ) from None
    except OSError as err:  # no permission to read it, a file removed since it was found
        raise ConfigError(f"{path}: cannot be read: {err.strerror or err}") from None


def _with_base(
    data: dict[str, Any], path: Path | Traversable, seen: tuple[str, ...]
) -> dict[str, Any]:
    """``data`` over its ``base`` scenario's table, if it names one (module docstring).

    A table merges into the base's key by key; any other value, arrays of tables such as
    ``[[events]]`` included, replaces the base's. The base's own ``base`` is followed too.
    """
    if "base" not in data:
        return data
    data = dict(data)
    base = data.pop("base")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: 'base' must be a scenario name or file, got {base!r}")
    beside = Path(str(path)).parent / base
    base_path = beside if isinstance(path, Path) and beside.is_file() else None
    if base_path is None:
        try:
            base_path = resolve_scenario_path(base)
        except ConfigError as err:
            raise ConfigError(f"{path}: base {base!r}: {err}") from None
    if str(base_path) in seen or str(base_path) == str(path):
        raise ConfigError(f"{path}: base {base!r} leads back to itself")
    parent = _with_base(_read_toml(base_path), base_path, (*seen, str(path)))
    parent.pop("name", None)
    return _merged(parent, data)


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        old = out.get(key)
        both = isinstance(old, dict) and isinstance(value, dict)
        out[key] = _merged(old, value) if both else value
    return out


def scenario_from_dict(
    data: dict[str, Any], source: str = "<dict>", default_name: str = "scenario"
) -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML table, refusing unknown keys and bad types."""
    data = dict(data)
    traj = data.pop("trajectory", {})
    if not isinstance(traj, dict):
        raise ConfigError(f"{source}: 'trajectory' must be a table, got {type(traj).__name__}")
    traj = dict(traj)
    kind = traj.pop("kind", TrajectoryConfig.kind)
    if not isinstance(kind, str):
        raise ConfigError(f"{source}: 'trajectory.kind' must be a string, got {kind!r}")
    data.setdefault("name", default_name)
    controller, controllers = _controller_tables(data, source)
    estimator = data.pop("estimator", {})
    if not isinstance(estimator, dict):
        raise ConfigError(f"{source}: 'estimator' must be a table, got {estimator!r}")
    events = _events(data.pop("events", []), source)
    wind_models: tuple[WindModelConfig, ...] = ()
    if isinstance(data.get("wind"), dict) and "models" in data["wind"]:
        wind = dict(data["wind"])
        wind_models = _wind_models(wind.pop("models"), source)
        data["wind"] = wind
    plant = data.get("plant")
    if isinstance(plant, dict) and _is_number(plant.get("inertia_factor")):
        data["plant"] = {**plant, "inertia_factor": [plant["inertia_factor"]] * 3}
    fields = build(
        Scenario,
        data,
        "",
        source,
        skip=frozenset(
            {"trajectory", "source", "controller", "controllers", "events", "estimator"}
        ),
    )
    if wind_models:
        fields["wind"] = dataclasses.replace(fields["wind"], models=wind_models)
    try:
        scenario = Scenario(
            **fields,
            trajectory=TrajectoryConfig(kind, traj),
            events=events,
            estimator=estimator,
            controller=controller,
            controllers=controllers,
            source=source,
        )
    except ConfigError as err:
        msg = str(err)
        raise ConfigError(msg if source in msg else f"{source}: {msg}") from err
    # Build the parts once so that a bad value is refused at load, naming file and table.
    scenario.build_trajectory()
    scenario.build_disturbances()
    return scenario


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _events(raw: Any, source: str) -> tuple[Event, ...]:
    """The ``[[events]]`` array: each table's ``kind`` picks the event, the rest its fields."""
    if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
        raise ConfigError(
            f"{source}: 'events' must be an array of tables ([[events]]), got {raw!r}"
        )
    out = []
    for i, table in enumerate(raw):
        kind = table.get("kind")
        if not isinstance(kind, str) or kind not in EVENT_KINDS:  # a list or table: unhashable
            raise ConfigError(
                f"{source}: events[{i}].kind must be one of {list(EVENT_KINDS)}, got {kind!r}"
            )
        out.append(build(EVENT_KINDS[kind], table, f"events[{i}].", source))
    return tuple(out)


def _wind_models(raw: Any, source: str) -> tuple[WindModelConfig, ...]:
    """The ``[[wind.models]]`` array: each table's ``kind`` names the model, the rest its options.

    The kinds and options are checked when the wind is built (at load).
    """
    if not isinstance(raw, list) or not all(isinstance(m, dict) for m in raw):
        raise ConfigError(
            f"{source}: 'wind.models' must be an array of tables ([[wind.models]]), got {raw!r}"
        )
    out = []
    for i, table in enumerate(raw):
        options = dict(table)
        kind = options.pop("kind", None)
        if not isinstance(kind, str):
            raise ConfigError(
                f"{source}: [[wind.models]] #{i + 1} needs kind = 'NAME' (a registered wind "
                f"model), got {kind!r}"
            )
        out.append(WindModelConfig(kind, options))
    return tuple(out)


def _controller_tables(
    data: dict[str, Any], source: str
) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Pop the ``[controller]`` and ``[controllers.NAME]`` tables (checked when built)."""
    controller = data.pop("controller", {})
    controllers = data.pop("controllers", {})
    if not isinstance(controller, dict):
        raise ConfigError(f"{source}: 'controller' must be a table, got {controller!r}")
    if not isinstance(controllers, dict) or not all(
        isinstance(v, dict) for v in controllers.values()
    ):
        raise ConfigError(
            f"{source}: 'controllers' must hold one table per controller name "
            f"([controllers.NAME]), got {controllers!r}"
        )
    return controller, controllers
