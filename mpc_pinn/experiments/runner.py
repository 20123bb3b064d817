"""The closed loop: a scenario's plant (its simulator or the caller's), a controller, a Log."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpc_pinn.control.controller import Controller, Probe, Transition, Truth
from mpc_pinn.control.estimator import Estimator, EstimatorConfig, make_estimator
from mpc_pinn.errors import ConfigError, InputError, Interrupted
from mpc_pinn.experiments.log import ESTIMATE_KEY, OBSERVE_KEY, Log, LogBuilder
from mpc_pinn.experiments.provenance import provenance
from mpc_pinn.experiments.registry import wall_clock
from mpc_pinn.tables import build
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import check_input, check_state
from mpc_pinn.world.bridge import (
    Plant,
    check_plant,
    close_plant,
    limit_crash,
    plant_name,
    read_step,
)
from mpc_pinn.world.scenario import Scenario
from mpc_pinn.world.sensors import Sensor
from mpc_pinn.world.trajectories import flatness_reference

log = logging.getLogger(__name__)

#: Called after every control step with (steps done, steps in all, sim time s).
ProgressFn = Callable[[int, int, float], None]


def initial_state(scenario: Scenario, params: CrazyflieParams = CRAZYFLIE) -> np.ndarray:
    """The reference's full state at t = 0, shifted by the scenario's initial offset."""
    traj = scenario.build_trajectory()
    x_ref, _ = flatness_reference(traj.flat(0.0), params)
    x0 = x_ref[0].copy()
    x0[0:3] += scenario.initial_offset
    return x0


def run(
    scenario: Scenario,
    controller_factory: Callable[..., Controller],
    params: CrazyflieParams | None = None,
    progress: ProgressFn | None = None,
    probes: Sequence[Callable[[Controller], Probe]] = (),
    plant: Plant | None = None,
) -> Log:
    """Fly ``scenario`` with a controller built by ``controller_factory(traj, params, dt)``.

    The plant is built from the scenario's plant parameters (or is ``plant``), the controller
    from the nominal ones (``params``; default :meth:`Scenario.nominal_params`), here and
    nowhere else. Each control step the sensor's measurements reach the estimator, the
    controller gets the estimate, and its command goes to the plant::

        y = sensor.read(t);  x̂ = estimator.update(t, y);  u = controller.step(t, x̂)
        estimator.command(t, u);  plant.step(u) (the sensor samples every physics step)
        probes.observe(transition, truth);  controller.observe(Transition(t, x̂, u, x̂_next))

    ``plant``: a simulator or vehicle of the caller's (:class:`~mpc_pinn.world.bridge.Plant`:
    ``reset``, ``step``, ``close``; ``docs/plants.md``) flown instead of the scenario's
    PyBullet plant. The scenario still gives the trajectory, sensors, estimator, rates, duration,
    seed and crash limits (``[sim] floor_z``, ``max_tilt_deg``); its wind, drag, ``[plant]``
    deviations, battery, motor lag and plant events are the PyBullet plant's and do not fly.
    The provenance's ``plant`` names the plant's type and whether the scenario built it. Either
    plant is closed when the run ends, however it ends.

    The plant's true states and force reach the controller (``Transition.truth``) only if it
    declares :attr:`~mpc_pinn.control.controller.Controller.needs_truth` (the oracle); the
    controller's probes and those made by ``probes`` (each called with the controller once
    built: diagnostics against the truth) get them from the runner instead.

    The run stops early if the vehicle crashes, the controller returns an invalid command, or
    the plant fails or returns an invalid step (a state of the wrong shape, not finite, or a
    quaternion off unit norm: :func:`~mpc_pinn.world.bridge.read_step`); either way the
    returned Log holds every step flown (true state, measurement, estimate,
    command) and says why it ended. Its ``provenance`` records the resolved scenario and the
    controller's resolved settings.

    Raises:
        ConfigError: ``plant`` lacks ``reset``, ``step`` or ``close``.
        InputError: ``plant.reset`` returned no valid 13-state (nothing was flown).
        Interrupted: Ctrl-C (or SIGTERM, where the application turns it into
            :class:`~mpc_pinn.errors.Interrupted`) during the flight; its ``partial`` is the
            Log of the steps flown, marked ``interrupted``, with the controller's summary.
    """
    if plant is not None:
        check_plant(plant)
    try:  # the caller's plant is the run's from here: closed however the run ends
        params = scenario.nominal_params() if params is None else params
        traj = scenario.build_trajectory()
        n = scenario.n_steps
        dt = scenario.sim.dt
        h = scenario.sim.physics_dt
        t_grid = np.arange(n + 1) * dt
        x_ref_all, u_ff_all = flatness_reference(traj.flat(t_grid), params)
        controller = controller_factory(traj, params, dt)
    except BaseException:
        close_plant(plant)
        raise
    try:  # from here on an error stops the controller's workers before it propagates
        record = provenance(
            scenario=scenario,
            controller=controller.name,
            controller_config=controller.settings,
            wall_clock=wall_clock(controller.settings),
            plant=plant_record(plant),
            **controller.provenance(),
        )
        x0 = initial_state(scenario, params)
        info_keys = tuple(controller.step_info())
        if {ESTIMATE_KEY, OBSERVE_KEY} & set(info_keys):
            raise ValueError(
                f"controller {controller.name!r} reports a step_info key the runner writes: "
                f"{sorted({ESTIMATE_KEY, OBSERVE_KEY} & set(info_keys))}"
            )
        probes = [*controller.probes(), *(make(controller) for make in probes)]
        info_keys = (*info_keys, *(k for p in probes for k in p.keys), ESTIMATE_KEY, OBSERVE_KEY)
        rec = LogBuilder(n, info_keys)
        rec.t[:] = t_grid
        rec.x_ref[:] = x_ref_all
        rec.u_ff[:] = u_ff_all[:n]
    except BaseException:
        close_plant(plant)
        controller.close()
        raise
    crash_reason = ""
    wall = 0.0
    try:
        estimator = make_estimator(
            controller.estimator_config(estimator_config(scenario)),
            scenario.sensors,
            params,
            dt,
            scenario.sim.physics_hz,
        )
        controller.attach_estimator(estimator)
        sensor = Sensor(scenario.sensors, scenario.sim.physics_hz, scenario.sensor_faults())
        sim: Plant = scenario.build_sim() if plant is None else plant
    except BaseException:
        close_plant(plant)
        controller.close()
        raise
    plant_label = plant_name(sim)
    try:
        x = check_state(sim.reset(scenario.seed, x0), f"plant {plant_label}'s reset state")
        sensor.reset(np.random.default_rng(sensor_seed(scenario.seed)), 0.0, x)
        estimator.reset(0.0, x)
        x_hat = _timed_estimate(estimator, sensor, 0.0, rec, 0)
        rec.x[0] = x
        controller.reset(0.0, x_hat)
        wall0 = time.perf_counter()
        interrupted: KeyboardInterrupt | None = None
        try:
            for k in range(n):
                t = k * dt
                tic = time.perf_counter()
                try:
                    u = check_input(controller.step(t, x_hat))
                except InputError as err:
                    crash_reason = f"controller {controller.name!r} sent an invalid command: {err}"
                    log.error("t = %.3f s: %s", t, crash_reason)
                    break
                except Exception as err:  # the run ends, but everything logged so far is kept
                    crash_reason = (
                        f"controller {controller.name!r} failed: {type(err).__name__}: {err}"
                    )
                    log.exception("t = %.3f s: %s", t, crash_reason)
                    break
                rec.step_time_s[k] = time.perf_counter() - tic
                estimator.command(t, u)
                try:
                    raw = sim.step(u)
                except InputError:
                    raise  # a part of the scenario gave bad numbers, named: not a flight's end
                except Exception as err:  # as for the controller: the log so far is kept
                    crash_reason = f"plant {plant_label} failed: {type(err).__name__}: {err}"
                    log.exception("t = %.3f s: %s", t, crash_reason)
                    break
                try:
                    x_next, info = read_step(raw, scenario.sim.substeps)
                except InputError as err:
                    crash_reason = (
                        f"plant {plant_label} returned an invalid step at t = {t:.3f} s: {err}"
                    )
                    log.error("%s", crash_reason)
                    break
                if not info.crashed:  # the scenario's limits, on any plant
                    info.crash_reason = limit_crash(
                        info.states, t, h, scenario.sim.floor_z, scenario.sim.max_tilt_deg
                    )
                    info.crashed = bool(info.crash_reason)
                try:
                    for i, x_sub in enumerate(info.states):
                        sensor.sample(t + (i + 1) * h, x_sub)
                except InputError:
                    if not info.crashed:
                        raise
                    # A crashed plant's last states need not be numbers: measured up to there.
                x_hat_next = _timed_estimate(estimator, sensor, (k + 1) * dt, rec, k + 1)
                truth = Truth(x, x_next, info.external_force)
                transition = Transition(t, x_hat, np.asarray(u, float), x_hat_next,
                                        truth if controller.needs_truth else None)  # fmt: skip
                try:  # before observe: the models as they flew the step
                    for probe in probes:
                        for key, value in probe.observe(transition, truth).items():
                            rec.info[key][k] = value
                except Exception as err:  # a diagnostic failed: the run ends, the log is kept
                    crash_reason = f"a probe failed: {type(err).__name__}: {err}"
                    log.exception("t = %.3f s: %s", t, crash_reason)
                tic = time.perf_counter()
                try:
                    controller.observe(transition)
                except Exception as err:  # as for step: the run ends, the log is kept
                    crash_reason = (
                        f"controller {controller.name!r} failed to observe: "
                        f"{type(err).__name__}: {err}"
                    )
                    log.exception("t = %.3f s: %s", t, crash_reason)
                rec.info[OBSERVE_KEY][k] = 1e3 * (time.perf_counter() - tic)
                rec.u[k] = u
                rec.external_force[k] = info.external_force
                rec.wind_velocity[k] = info.wind_velocity
                rec.applied_thrust[k] = info.applied_thrust
                rec.clipped[k] = info.clipped
                for key, value in controller.step_info().items():
                    rec.info[key][k] = value
                rec.x[k + 1] = x_next
                rec.k = k + 1
                x, x_hat = x_next, x_hat_next
                if progress is not None:
                    progress(k + 1, n, (k + 1) * dt)
                if info.crashed:
                    crash_reason = info.crash_reason
                    break
                if crash_reason:
                    break
        except KeyboardInterrupt as err:  # Ctrl-C or SIGTERM: what was flown is kept
            interrupted = err
            log.warning("t = %.3f s: interrupted; the run ends here", rec.k * dt)
        wall = time.perf_counter() - wall0
        summary = controller.summary() | {
            f"estimator_{key}": value for key, value in estimator.summary().items()
        }
        for probe in probes:
            summary |= probe.summary()
        if sensor.faults:
            summary |= {f"sensor_{key}": n for key, n in sensor.fault_counts.items()}
    finally:
        try:
            close_plant(sim)
        finally:
            controller.close()
    _log_fallbacks(scenario.name, controller.name, summary)
    result = rec.finish(
        scenario=scenario.name,
        controller=controller.name,
        seed=scenario.seed,
        dt=dt,
        metric_start_s=scenario.metric_start_s,
        crashed=bool(crash_reason),
        crash_reason=crash_reason,
        wall_time_s=wall,
        controller_summary=summary,
        provenance=record,
        faults_end_s=scenario.faults_end_s(),
        faults_start_s=scenario.faults_start_s(),
        interrupted=interrupted is not None,
    )
    if interrupted is not None:
        raise Interrupted.carrying(interrupted, result) from interrupted
    return result


def plant_record(plant: Plant | None) -> dict[str, Any]:
    """The provenance's ``plant``: its type and whether the scenario built it (PyBullet).

    ``{"type": "mpc_pinn.world.simulator.QuadSim", "source": "scenario"}`` for the scenario's
    own plant; ``{"type": "module.QualName", "source": "caller"}`` for a plant given to
    :func:`run`, whose flight is then not a flight of the scenario's PyBullet world.
    """
    if plant is None:
        return {"type": "mpc_pinn.world.simulator.QuadSim", "source": "scenario"}
    return {"type": plant_name(plant), "source": "caller"}


def estimator_config(scenario: Scenario) -> EstimatorConfig:
    """The scenario's ``[estimator]`` table as settings, errors naming the file and the key."""
    source = scenario.source or f"scenario {scenario.name!r}"
    return build(EstimatorConfig, dict(scenario.estimator), "estimator.", source)


def check_scenario(scenario: Scenario) -> None:
    """Refuse, before any flight, a scenario whose estimator cannot be built for its sensors.

    The ``[estimator]`` table is the controller side's, so loading the scenario (in the world
    layer) cannot build it; sweeps call this first so that a typo fails once, not every run.
    """
    source = scenario.source or f"scenario {scenario.name!r}"
    try:
        make_estimator(
            estimator_config(scenario),
            scenario.sensors,
            scenario.nominal_params(),
            scenario.sim.dt,
            scenario.sim.physics_hz,
        )
    except ConfigError as err:
        msg = str(err)
        raise ConfigError(msg if source in msg else f"{source}: [estimator] {msg}") from err


def sensor_seed(seed: int) -> np.random.SeedSequence:
    """The sensor's noise stream of run ``seed``: a child the simulator's streams never use."""
    return np.random.SeedSequence(seed).spawn(4)[3]


def _timed_estimate(
    estimator: Estimator, sensor: Sensor, t: float, rec: LogBuilder, k: int
) -> np.ndarray:
    """The estimate at ``t`` from the measurements available then; logs both at index ``k``.

    The estimator's wall time (ms) goes to ``info[ESTIMATE_KEY][k]``: the controller side's
    cost of a control period is that of its estimate plus its step.
    """
    tic = time.perf_counter()
    measurements = sensor.read(t)
    if measurements:
        rec.y[k] = measurements[-1].as_vector()
    x_hat = check_state(estimator.update(t, measurements), "state estimate")
    if k < rec.step_time_s.size:  # the estimate after the last step flies no step
        rec.info[ESTIMATE_KEY][k] = 1e3 * (time.perf_counter() - tic)
    rec.x_est[k] = x_hat
    return x_hat


def _log_fallbacks(scenario: str, controller: str, summary: dict[str, Any]) -> None:
    """One line per run for the fallbacks and QP failures the controller counted."""
    n = summary.get("fallbacks", 0)
    if n:
        log.warning(
            "%s / %s: %d fallback step(s) (%d on the shifted plan, %d on the PID); QP "
            "failures by status: %s",
            scenario,
            controller,
            n,
            summary.get("fallback_shifted", 0),
            summary.get("fallback_pid", 0),
            summary.get("qp_failure_status", {}),
        )
