"""The plant protocol: what the runner needs of a simulator or vehicle to fly a controller on it.

:class:`~mpc_pinn.world.simulator.QuadSim` (PyBullet) satisfies :class:`Plant`; so does any
object with these three methods (``docs/plants.md`` has a worked numpy plant)::

    reset(seed, x0) -> x                 # start at the 13-state x0; the state it starts in
    step(u) -> (x_next, report)          # hold thrusts u (N, (4,)) for one control period
    close() -> None                      # the run is over (called however it ended)

``report`` needs one attribute, ``states``: the 13-state after each physics step of the
period, shape (substeps, 13), its last row ``x_next`` (the sensor samples every physics step).
The rest are optional and read with defaults (:class:`PlantStep` has them all):
``external_force`` and ``wind_velocity`` (world, N and m/s, (3,)) and ``applied_thrust`` (N,
(4,)) default to NaN, meaning "not known", in the Log and in the truth the probes compare
against; ``clipped`` (motors clipped) to 0; ``crashed`` to False and ``crash_reason`` to "".

:func:`read_step` checks each step's result, naming the bad value; :func:`limit_crash`
applies the scenario's crash limits (``[sim] floor_z`` and ``max_tilt_deg``) on any plant.
Nothing here imports pybullet.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.vehicle.state import NX, QUAT, STATE_NAMES, check_state, tilt_angle

log = logging.getLogger(__name__)

#: The methods a plant must have.
PLANT_METHODS = ("reset", "step", "close")
#: How far the last physics-step state may be from the returned next state (any entry).
_LAST_ROW_TOL = 1e-9


def _unknown(n: int) -> np.ndarray:
    return np.full(n, np.nan)


@dataclass
class PlantStep:
    """What one control period of a plant did: the step report :meth:`Plant.step` returns.

    Only ``states`` is required; the rest say what the plant knows beyond its state.

    Attributes:
        states: The 13-state after each physics step of the period, shape (substeps, 13)
            (``Scenario.sim.substeps`` rows; fewer only if it crashed); the last row is the
            returned next state.
        external_force: Mean disturbance force over the period, world, N, (3,); NaN: unknown.
        wind_velocity: Wind velocity at the period's end, world, m/s, (3,); NaN: unknown.
        applied_thrust: Mean thrust each motor produced, N, (4,); NaN: unknown.
        clipped: Motors whose command the plant clipped this period.
        crashed: The vehicle crashed during the period (the run ends after it).
        crash_reason: Why.
    """

    states: np.ndarray
    external_force: np.ndarray = field(default_factory=lambda: _unknown(3))
    wind_velocity: np.ndarray = field(default_factory=lambda: _unknown(3))
    applied_thrust: np.ndarray = field(default_factory=lambda: _unknown(4))
    clipped: int = 0
    crashed: bool = False
    crash_reason: str = ""


class StepReport(Protocol):
    """The second value :meth:`Plant.step` returns: ``states`` at least (:class:`PlantStep`)."""

    states: np.ndarray


@runtime_checkable
class Plant(Protocol):
    """A simulator or vehicle the runner flies a controller on, one control period a step.

    State x (13): position p (world, m), quaternion q = (w, x, y, z) scalar-first (body to
    world), velocity v (world, m/s), body rates ω (body, rad/s). Input u (4): the motor
    thrusts, N (motor order in :mod:`mpc_pinn.vehicle.params`).
    """

    def reset(self, seed: int, x0: np.ndarray) -> np.ndarray:
        """Start a run at t = 0 from the 13-state ``x0`` (randomness from ``seed``, >= 0).

        Returns:
            The state the run starts in (usually ``x0``).
        """
        ...

    def step(self, u: np.ndarray) -> tuple[np.ndarray, StepReport]:
        """Hold motor thrusts ``u`` (N, (4,)) for one control period.

        Returns:
            The 13-state one control period later, and the period's report: its ``states``
            after each physics step, shape (substeps, 13), and optionally the rest of
            :class:`PlantStep`.
        """
        ...

    def close(self) -> None:
        """Release what the plant holds; the runner calls it once, however the run ended."""
        ...


def plant_name(plant: object) -> str:
    """The plant's type as ``module.QualName``, what the provenance records."""
    kind = type(plant)
    return f"{kind.__module__}.{kind.__qualname__}"


def check_plant(plant: object) -> None:
    """Refuse an object that lacks a plant's methods, naming the missing ones.

    Raises:
        ConfigError: ``plant`` has no callable ``reset``, ``step`` or ``close``.
    """
    missing = [m for m in PLANT_METHODS if not callable(getattr(plant, m, None))]
    if missing:
        raise ConfigError(
            f"plant {plant_name(plant)} is not a plant: it has no "
            f"{', '.join(f'{m}()' for m in missing)} (a plant has reset(seed, x0) -> x, "
            "step(u) -> (x_next, report) and close(); see docs/plants.md)"
        )


def close_plant(plant: Plant | None) -> None:
    """Close ``plant`` (None: nothing); an error there is logged, not raised.

    A run's Log (or the error that ended it) is worth more than a plant's failure to close.
    """
    if plant is None:
        return
    try:
        plant.close()
    except Exception:
        log.exception("plant %s failed to close", plant_name(plant))


def read_step(result: Any, substeps: int) -> tuple[np.ndarray, PlantStep]:
    """One :meth:`Plant.step` result checked: (next state, report with every field set).

    A crashed step may have fewer rows (at least one) and non-finite states; a step that did
    not crash must have ``substeps`` rows of finite states with unit quaternions, the last
    equal to the next state.

    Raises:
        InputError: The result is not (state, report), a shape is wrong, a state is not finite
            or its quaternion not of unit norm; the message names the value.
    """
    if not (isinstance(result, tuple) and len(result) == 2):
        raise InputError(
            f"step must return (next state, report), got {type(result).__name__}"
            + (f" of length {len(result)}" if isinstance(result, tuple) else "")
        )
    x_next, report = result
    crashed = bool(getattr(report, "crashed", False))
    reason = str(getattr(report, "crash_reason", "") or "")
    x_next = _floats(x_next, "next state")
    if x_next.shape != (NX,):
        raise InputError(f"next state must have shape ({NX},), got {x_next.shape}")
    if not hasattr(report, "states"):
        raise InputError(
            f"the step's report ({type(report).__name__}) has no `states`: the 13-state after "
            f"each physics step, shape ({substeps}, {NX})"
        )
    states = _floats(report.states, "states")
    rows = states.shape[0] if states.ndim == 2 and states.shape[1] == NX else -1
    if not (1 <= rows <= substeps if crashed else rows == substeps):
        raise InputError(
            f"states must have shape ({substeps}, {NX}): the state after each of the control "
            f"period's {substeps} physics steps, got {states.shape}"
        )
    if not crashed:
        check_state(x_next, "next state")
        _check_rows(states)
        off = float(np.max(np.abs(states[-1] - x_next)))
        if not off <= _LAST_ROW_TOL:
            raise InputError(
                f"the last row of states must be the next state (the state after the period's "
                f"last physics step); they differ by up to {off:.3g}"
            )
    return x_next, PlantStep(
        states=states,
        external_force=_optional(report, "external_force", 3),
        wind_velocity=_optional(report, "wind_velocity", 3),
        applied_thrust=_optional(report, "applied_thrust", 4),
        clipped=_clipped(getattr(report, "clipped", 0)),
        crashed=crashed,
        crash_reason=reason or ("the plant reported a crash" if crashed else ""),
    )


def limit_crash(
    states: np.ndarray, t0: float, physics_dt: float, floor_z: float, max_tilt_deg: float
) -> str:
    """Why the first physics-step state past the crash limits crashed, or "" if none.

    ``states[i]`` is the state at ``t0 + (i + 1) · physics_dt``: below ``floor_z`` (m) or
    tilted past ``max_tilt_deg`` (deg) is a crash, as the PyBullet plant counts it.
    """
    below = states[:, 2] < floor_z
    tilt = np.degrees(tilt_angle(states[:, QUAT]))
    over = tilt > max_tilt_deg
    bad = np.flatnonzero(below | over)
    if not bad.size:
        return ""
    i = int(bad[0])
    at = f"at t = {t0 + (i + 1) * physics_dt:.3f} s"
    if below[i]:
        return f"hit the ground (z = {states[i, 2]:.3f} m below the floor at {floor_z} m) {at}"
    return f"tilt {tilt[i]:.1f} deg over {max_tilt_deg} deg {at}"


def _check_rows(states: np.ndarray) -> None:
    finite = np.isfinite(states)
    if not finite.all():
        row = int(np.flatnonzero(~finite.all(axis=1))[0])
        bad = [STATE_NAMES[j] for j in np.flatnonzero(~finite[row])]
        raise InputError(
            f"states row {row} (physics step {row + 1} of {len(states)}) has non-finite "
            f"entries: {', '.join(bad)}"
        )
    norms = np.linalg.norm(states[:, QUAT], axis=1)
    off = np.abs(norms - 1.0)
    if off.max() > 1e-6:
        row = int(np.argmax(off))
        raise InputError(
            f"states row {row} (physics step {row + 1} of {len(states)}): the quaternion must "
            f"have unit norm, got |q| = {norms[row]:.9g}"
        )


def _floats(value: Any, what: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"{what} must be numbers, got {type(value).__name__}: {err}") from None


def _optional(report: Any, name: str, n: int) -> np.ndarray:
    value = getattr(report, name, None)
    if value is None:
        return _unknown(n)
    arr = _floats(value, f"the report's {name}")
    if arr.shape != (n,):
        raise InputError(f"the report's {name} must have shape ({n},), got {arr.shape}")
    return arr


def _clipped(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise InputError(f"the report's clipped must be an integer >= 0, got {value!r}")
    return int(value)
