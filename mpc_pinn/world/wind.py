"""Wind fields: steady, scheduled and gust winds, their sum, and the registry of wind models.

Conventions: SI units, world frame with z up, time ``t`` in seconds from the start of an
episode. A wind component (:class:`WindComponent`) is a *velocity field* (m/s, world frame)
that is uniform in space and depends on time only; :class:`~mpc_pinn.world.dryden.DrydenTurbulence`
is the random one, and :mod:`mpc_pinn.world.forces` turns the resulting airspeed into a force on
the vehicle.

Randomness: every stochastic component draws only from the ``numpy.random.Generator`` given to
its ``reset(rng)``, so equal seeds give identical sequences; :class:`CompositeWind` gives each
component its own. Query times must be non-decreasing between resets (the simulator asks at
every 240 Hz physics substep); a time earlier than the previous one by more than 1e-12 s raises
:class:`~mpc_pinn.errors.InputError` (a ``ValueError``), checked by each component's
:class:`~mpc_pinn.world.checks.QueryClock`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.tables import call_with_table, claim
from mpc_pinn.world.checks import QueryClock, check_scalar, check_vector3

__all__ = [
    "WIND_MODELS",
    "CompositeWind",
    "ConstantWind",
    "Gust",
    "ScheduledWind",
    "WindComponent",
    "make_wind_model",
    "register_wind_model",
]

# A scheduled change at at_s takes effect from t >= at_s - this: a clock summing 1/240 s steps
# reaches 1.0 s as 0.99999999999999 s.
_EVENT_SLACK_S = 1e-9


@runtime_checkable
class WindComponent(Protocol):
    """A spatially uniform wind velocity field that depends on time only."""

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new episode at t = 0, drawing all randomness from ``rng``.

        Args:
            rng: Generator owned by this component from now on.
        """
        ...

    def velocity(self, t: float) -> np.ndarray:
        """Wind velocity at time ``t``.

        Args:
            t: Time since reset, s; non-decreasing across calls after a reset.

        Returns:
            Wind velocity in the world frame, shape (3,), m/s.
        """
        ...


# --------------------------------------------------------------------------------------------
# Deterministic components


class ConstantWind:
    """Steady, uniform wind.

    Args:
        velocity: Wind velocity (x, y, z) in the world frame, m/s.

    Raises:
        ConfigError: If ``velocity`` is not exactly three finite values.
    """

    def __init__(self, velocity: Sequence[float]) -> None:
        self._v = check_vector3("ConstantWind", "velocity", velocity, unit=" (m/s)")
        self._clock = QueryClock("ConstantWind.velocity")

    @property
    def wind_velocity(self) -> np.ndarray:
        """The steady wind velocity, world frame, shape (3,), m/s (read-only)."""
        return self._v

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new episode; the wind is deterministic so ``rng`` is not used.

        Args:
            rng: Unused; accepted to satisfy :class:`WindComponent`.
        """
        del rng
        self._clock.reset()

    def velocity(self, t: float) -> np.ndarray:
        """Wind velocity at time ``t``.

        Args:
            t: Time, s; non-decreasing across calls after a reset.

        Returns:
            The steady wind velocity, world frame, shape (3,), m/s.

        Raises:
            InputError: If ``t`` is not finite or goes backwards.
        """
        self._clock.check(t)
        return self._v.copy()


class ScheduledWind:
    """Steady, uniform wind that steps to new values at given times.

    The velocity at t is that of the last change with ``at_s <= t`` (with 1e-9 s of slack for
    float rounding in the caller's clock), or ``velocity`` before the first change.

    Args:
        velocity: Wind velocity (x, y, z) from t = 0, world frame, m/s.
        changes: (at_s, velocity) pairs: from ``at_s`` (s) on, the wind is ``velocity`` (m/s);
            taken in time order (equal times: the later one given wins).

    Raises:
        ConfigError: If a velocity is not exactly three finite values or a time is not finite.
    """

    def __init__(
        self,
        velocity: Sequence[float],
        changes: Sequence[tuple[float, Sequence[float]]] = (),
    ) -> None:
        owner = "ScheduledWind"
        self._v0 = check_vector3(owner, "velocity", velocity, unit=" (m/s)")
        steps = [
            (
                check_scalar(owner, f"changes[{i}] time", at_s, unit=" (s)"),
                check_vector3(owner, f"changes[{i}] velocity", v, unit=" (m/s)"),
            )
            for i, (at_s, v) in enumerate(changes)
        ]
        steps.sort(key=lambda c: c[0])
        self._times = [t - _EVENT_SLACK_S for t, _ in steps]
        self._values = [v for _, v in steps]
        self._next = 0
        self._v = self._v0
        self._clock = QueryClock("ScheduledWind.velocity")

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new episode at the initial velocity; ``rng`` is not used.

        Args:
            rng: Unused; accepted to satisfy :class:`WindComponent`.
        """
        del rng
        self._next = 0
        self._v = self._v0
        self._clock.reset()

    def velocity(self, t: float) -> np.ndarray:
        """Wind velocity at time ``t``.

        Args:
            t: Time, s; non-decreasing across calls after a reset.

        Returns:
            The steady wind velocity in force at ``t``, world frame, shape (3,), m/s.

        Raises:
            InputError: If ``t`` is not finite or goes backwards.
        """
        t = self._clock.check(t)
        while self._next < len(self._times) and t >= self._times[self._next]:
            self._v = self._values[self._next]
            self._next += 1
        return self._v.copy()


class Gust:
    """Discrete "1 − cos" gust.

    v(t) = amplitude/2 · (1 − cos(2π (t − start_s)/duration_s)) for
    start_s <= t <= start_s + duration_s, and zero elsewhere; the peak, ``amplitude``, is reached
    at mid-gust.

    Args:
        start_s: Time the gust begins, s.
        duration_s: Length of the gust, s; > 0.
        amplitude: Peak wind velocity (x, y, z) in the world frame, m/s.

    Raises:
        ConfigError: If a parameter is not finite, ``duration_s <= 0``, or ``amplitude`` is not
            exactly three values.
    """

    def __init__(self, start_s: float, duration_s: float, amplitude: Sequence[float]) -> None:
        self._start = check_scalar("Gust", "start_s", start_s, unit=" (s)")
        self._duration = check_scalar(
            "Gust", "duration_s", duration_s, minimum=0.0, strict=True, unit=" (s)"
        )
        self._amp = check_vector3("Gust", "amplitude", amplitude, unit=" (m/s)")
        self._clock = QueryClock("Gust.velocity")

    @property
    def start_s(self) -> float:
        """Time the gust begins, s."""
        return self._start

    @property
    def duration_s(self) -> float:
        """Length of the gust, s."""
        return self._duration

    @property
    def amplitude(self) -> np.ndarray:
        """Peak wind velocity, world frame, shape (3,), m/s (read-only)."""
        return self._amp

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new episode; the gust is deterministic so ``rng`` is not used.

        Args:
            rng: Unused; accepted to satisfy :class:`WindComponent`.
        """
        del rng
        self._clock.reset()

    def velocity(self, t: float) -> np.ndarray:
        """Gust wind velocity at time ``t``.

        Args:
            t: Time, s; non-decreasing across calls after a reset.

        Returns:
            Wind velocity, world frame, shape (3,), m/s.

        Raises:
            InputError: If ``t`` is not finite or goes backwards.
        """
        t = self._clock.check(t)
        phase = (t - self._start) / self._duration
        if not 0.0 <= phase <= 1.0:
            return np.zeros(3)
        return 0.5 * (1.0 - math.cos(2.0 * math.pi * phase)) * self._amp


# --------------------------------------------------------------------------------------------
# Composition


class CompositeWind:
    """Sum of wind components.

    On reset each component receives its own child generator, spawned from ``rng`` in component
    order, so appending a component does not change the samples of the ones before it.

    Args:
        components: The wind components to add up (may be empty: no wind).

    Raises:
        ConfigError: If an element does not implement :class:`WindComponent`.
    """

    def __init__(self, components: Sequence[WindComponent]) -> None:
        comps = tuple(components)
        for i, c in enumerate(comps):
            if not isinstance(c, WindComponent):
                raise ConfigError(
                    f"CompositeWind: components[{i}] must have reset(rng) and velocity(t), "
                    f"got {c!r}"
                )
        self._components = comps

    @property
    def components(self) -> tuple[WindComponent, ...]:
        """The summed components, in order."""
        return self._components

    def reset(self, rng: np.random.Generator) -> None:
        """Reset every component with an independent child generator of ``rng``.

        Args:
            rng: Parent generator; children are spawned from it in component order.
        """
        for component, child in zip(
            self._components, rng.spawn(len(self._components)), strict=True
        ):
            component.reset(child)

    def velocity(self, t: float) -> np.ndarray:
        """Sum of the components' wind velocities at time ``t``.

        Args:
            t: Time since reset, s; non-decreasing across calls.

        Returns:
            Wind velocity in the world frame, shape (3,), m/s.

        Raises:
            InputError: If ``t`` is not finite or goes backwards (raised by a component).
        """
        total = np.zeros(3)
        for component in self._components:
            total += component.velocity(t)
        return total


# --------------------------------------------------------------------------------------------
# Wind models added by the user: ``[[wind.models]]`` tables of a scenario file

#: Builds a wind component from a ``[[wind.models]]`` table's keys (SI units).
WindFactory = Callable[..., WindComponent]
_MODELS: dict[str, WindFactory] = {}
#: The wind models a scenario's ``[[wind.models]]`` may name, by kind (read-only; add one with
#: :func:`register_wind_model`).
WIND_MODELS: Mapping[str, WindFactory] = MappingProxyType(_MODELS)


def register_wind_model(name: str, factory: WindFactory, replace: bool = False) -> WindFactory:
    """Make ``factory`` a wind model: ``[[wind.models]] kind = name`` in a scenario file.

    The model is added to the scenario's other wind components (steady, Dryden, gusts) and gets
    its own generator at every reset, spawned after theirs. The registry is this process's (as
    :func:`~mpc_pinn.world.trajectories.register_trajectory`'s): :func:`run` and
    ``sweep(..., workers=0)`` see it, Dask workers and the command line do not. The same
    definition registered again (a notebook cell run twice) replaces the earlier one; another
    factory under a taken name needs ``replace``.

    Args:
        name: The kind, a Python identifier.
        factory: A class or function whose keyword arguments are the table's other keys; it
            returns a :class:`WindComponent` (``reset(rng)``, ``velocity(t)`` in m/s, world
            frame, shape (3,)).
        replace: Take the name from another registered factory.

    Returns:
        ``factory``, unchanged.

    Raises:
        ConfigError: A bad name, ``factory`` is not callable, or the name is another
            factory's and ``replace`` is off.
    """
    if not (isinstance(name, str) and name.isidentifier()):
        raise ConfigError(f"register_wind_model: name must be a Python identifier, got {name!r}")
    if not callable(factory):
        raise ConfigError(
            f"register_wind_model({name!r}): factory must be callable, got {factory!r}"
        )
    claim(_MODELS, name, factory, replace, "register_wind_model")
    return factory


def make_wind_model(name: str, **options: Any) -> WindComponent:
    """Build the registered wind model ``name`` from its options, checked.

    The component returned checks each velocity it gives (shape (3,), finite), so that a
    model's bug stops the run with the model's name instead of reaching the plant as NaN.

    Raises:
        ConfigError: An unknown kind or option, or the factory fails or returns something that
            is not a :class:`WindComponent`.
    """
    if name not in _MODELS:
        known = ", ".join(sorted(_MODELS)) or "none"
        raise ConfigError(
            f"unknown wind model {name!r}; valid kinds: {known} (wind models are registered "
            "in this process with register_wind_model)"
        )
    component = call_with_table(_MODELS[name], options, f"wind model {name!r}")
    if not isinstance(component, WindComponent):
        raise ConfigError(
            f"wind model {name!r} must give an object with reset(rng) and velocity(t), "
            f"got {component!r}"
        )
    return _CheckedWind(name, component)


class _CheckedWind:
    """A user's wind component whose every velocity is checked (shape (3,), finite)."""

    def __init__(self, name: str, component: WindComponent) -> None:
        self.name, self.component = name, component

    def __repr__(self) -> str:
        return f"{self.component!r}"

    def reset(self, rng: np.random.Generator) -> None:
        self.component.reset(rng)

    def velocity(self, t: float) -> np.ndarray:
        v = np.asarray(self.component.velocity(t), dtype=float)
        if v.shape != (3,) or not np.isfinite(v).all():
            raise InputError(
                f"wind model {self.name!r} gave velocity {v!r} at t = {t} s: expected 3 finite "
                "values (m/s)"
            )
        return v
