"""One way to fly: a scenario and a controller's name in, a flight's Log out.

Every flight of a registered controller goes through :func:`fly` (the command line, sweep
tasks, the studies, soak, lagcheck, bench, the notebooks; only the data flights of a dithered
PID use the runner directly), so the scenario's ``[controller]`` and
``[controllers.NAME]`` tables, ``[sim] realtime`` and the caller's overrides are honoured in one
place::

    import mpc_pinn as mp

    log = mp.fly("square_real", "pinn-online-dob", seed=3, overrides={"observer.gain": 0.2})
    print(log.summary()["pos_rmse_m"])

``plant=`` flies the same controller, estimator and learner on a simulator or vehicle of the
caller's instead of the scenario's PyBullet plant (:class:`~mpc_pinn.world.bridge.Plant`,
``docs/plants.md``)::

    log = mp.fly("square_calm", "dob", plant=MyPlant())  # reset, step, close
    print(log.provenance["plant"])  # {"type": "__main__.MyPlant", "source": "caller"}

Settings resolve in this order: the controller's defaults, the scenario's tables,
:data:`~mpc_pinn.experiments.registry.REALTIME` where the flight emulates real time, then
``overrides`` (:func:`~mpc_pinn.experiments.registry.resolve_settings`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.defaults import FLY_CONTROLLER

if TYPE_CHECKING:
    from mpc_pinn.control.controller import Controller, Probe
    from mpc_pinn.experiments.log import Log
    from mpc_pinn.experiments.runner import ProgressFn
    from mpc_pinn.vehicle.params import CrazyflieParams
    from mpc_pinn.world.bridge import Plant
    from mpc_pinn.world.scenario import Scenario


def scenario_for(
    scenario: str | Path | Scenario,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    realtime: bool | None = None,
) -> tuple[Scenario, list[str]]:
    """The scenario as flown, with the caller's changes, and notes of what those changed.

    Args:
        scenario: A shipped scenario's name, a TOML file, or a loaded :class:`Scenario`.
        seed: Replaces the scenario's seed (>= 0).
        duration_s: Replaces its duration, s (at least one control step). A duration no
            longer than the scenario's ``metric_start_s`` moves the metric start to 0 (tracking
            is then measured over the whole flight), and a note says so.
        realtime: True: emulate real time whatever the scenario says; False or None: keep
            the scenario's ``[sim] realtime`` (a scenario that asks for it keeps it).

    Raises:
        ConfigError: A bad name, file, seed or duration, naming it.
    """
    from mpc_pinn.world.scenario import MAX_CONTROL_STEPS, Scenario, load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    notes: list[str] = []
    changes: dict[str, Any] = {}
    if duration_s is not None:
        longest = MAX_CONTROL_STEPS * sc.sim.dt
        if not (math.isfinite(duration_s) and sc.sim.dt <= duration_s <= longest):
            raise ConfigError(
                f"duration_s must be from one control step ({sc.sim.dt:.4g} s) to "
                f"{MAX_CONTROL_STEPS:.0e} steps ({longest:.4g} s), got {duration_s!r}"
            )
        changes["duration_s"] = duration_s
        if sc.metric_start_s >= duration_s:
            changes["metric_start_s"] = 0.0
            notes.append(
                f"{sc.name}: a duration of {duration_s:g} s is not longer than the scenario's "
                f"metric start ({sc.metric_start_s:g} s); tracking metrics count from t = 0"
            )
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
            raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
        changes["seed"] = int(seed)  # numpy's integers too, as Python's
    if realtime and not sc.sim.realtime:
        changes["sim"] = dataclasses.replace(sc.sim, realtime=True)
    return (sc.with_overrides(**changes) if changes else sc), notes


def settings_for(
    controller: str,
    scenario: Scenario | None = None,
    overrides: Mapping[str, Any] | None = None,
    source: str = "overrides",
) -> Any:
    """The resolved settings ``controller`` flies ``scenario`` with.

    An override key that the controller does not have is refused (naming the valid keys), as
    is a bad value; ``source`` names where the overrides came from in the message.
    """
    from mpc_pinn.experiments.registry import check_overrides, resolve_settings

    if overrides:
        check_overrides(overrides, [controller], source)
    return resolve_settings(controller, scenario, overrides, source)


def fly(
    scenario: str | Path | Scenario,
    controller: str = FLY_CONTROLLER,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    overrides: Mapping[str, Any] | None = None,
    settings: Any = None,
    realtime: bool | None = None,
    params: CrazyflieParams | None = None,
    progress: ProgressFn | None = None,
    on_build: Callable[[Controller], None] | None = None,
    probes: Sequence[Callable[[Controller], Probe]] = (),
    plant: Plant | None = None,
) -> Log:
    """Fly ``scenario`` with the registered ``controller``; the flight's Log.

    Args:
        scenario: A shipped scenario's name, a TOML file, or a loaded :class:`Scenario`.
        controller: A registry name (``mpc_pinn.controllers()`` lists them).
        seed: Replaces the scenario's seed.
        duration_s: Replaces the scenario's duration, s.
        overrides: Dotted settings keys to values (``{"mpc.horizon": 30}``), applied after
            the scenario's tables; every key must be one of the controller's.
        settings: Resolved settings, flown as they are (the scenario's tables, ``realtime``
            and ``overrides`` are then not applied: :func:`settings_for` on the scenario as
            flown, :func:`scenario_for`, makes them with all three).
        realtime: Emulate real time (a wall-clock QP cap, measured learner latency); False
            or None: as the scenario's ``[sim] realtime`` says (false unless the file says so).
        params: The controllers' vehicle parameters, if not the scenario's ``[model]``.
        progress: Called after every control step with (steps done, steps, sim time s).
        on_build: Called with the controller once it is built (to watch its learner, say).
        probes: Each called with the controller once built, giving a
            :class:`~mpc_pinn.control.controller.Probe` the runner feeds the plant's true
            states after every step (the controller never sees them); what a probe returns is
            logged per step and its summary added to the run's.
        plant: A simulator or vehicle of your own to fly on instead of the scenario's PyBullet
            plant: an object with ``reset(seed, x0) -> x``, ``step(u) -> (x_next, report)``
            (``report.states``: the state after each physics step, shape
            (``sc.sim.substeps``, 13)) and ``close()``
            (:class:`~mpc_pinn.world.bridge.Plant`, ``docs/plants.md``). The scenario still
            gives the trajectory, sensors, estimator, rates, duration, seed and crash limits;
            its wind, drag and other plant tables do not fly. The flight closes the plant.
            The provenance's ``plant`` names its type.

    Returns:
        The Log: true, measured and estimated states, commands, timing, and the controller's
        summary; ``log.summary()`` has the run's metrics, ``log.provenance`` its inputs.

    Raises:
        ConfigError: A bad scenario, controller name, key or value, or a ``plant`` without
            ``reset``, ``step`` and ``close``, naming it.
        InputError: ``plant.reset`` returned no valid 13-state.
        Interrupted: Ctrl-C or SIGTERM; its ``partial`` is the Log of the steps flown.
    """
    from mpc_pinn.experiments.registry import controller_factory
    from mpc_pinn.experiments.runner import run
    from mpc_pinn.world.bridge import check_plant, close_plant

    if plant is not None:  # before anything is built
        check_plant(plant)
    try:  # the plant is the flight's from here: closed however it ends
        sc, _ = scenario_for(scenario, seed=seed, duration_s=duration_s, realtime=realtime)
        if settings is None:
            settings = settings_for(controller, sc, overrides)
        elif overrides:
            raise ConfigError("fly: give settings or overrides, not both")
        factory = controller_factory(controller, settings)
    except BaseException:
        close_plant(plant)
        raise
    if on_build is not None:
        build = factory

        def factory(*args: Any) -> Controller:
            built = build(*args)
            try:
                on_build(built)
            except BaseException:
                built.close()  # no learner worker outlives a failed hook
                raise
            return built

    return run(sc, factory, params=params, progress=progress, probes=probes, plant=plant)


def save_flight(
    log: Log, out: str | Path, plots: bool = True, **provenance_extra: Any
) -> dict[str, Any]:
    """Write a flight's ``log.npz``, figures and ``summary.json`` into ``out``; the summary.

    The summary is :meth:`Log.summary` with the paths of the log and the figures, and the
    log's provenance (``provenance_extra`` added to it, e.g. the caller's overrides).
    """
    from mpc_pinn.experiments.output import write_json
    from mpc_pinn.experiments.plots import save_run_plots

    out = Path(out)
    log_path = log.save(out / "log.npz")
    summary = log.summary()
    summary["log_file"] = str(log_path)
    summary["plots"] = [str(p) for p in save_run_plots(log, out)] if plots else []
    summary["scenario_file"] = log.provenance.get("scenario", {}).get("source", "")
    record = {**log.provenance, **provenance_extra}
    write_json(out / "summary.json", {"provenance": record, **summary})
    return summary
