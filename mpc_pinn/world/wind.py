"""Wind fields, a rotor-drag law and the paper's random-force disturbance.

Conventions: SI units, world frame with z up, time ``t`` in seconds from the start of an
episode. A wind component is a *velocity field* (m/s, world frame) that is uniform in space and
depends on time only; :class:`LinearDrag` or :class:`RotorDrag` turns the resulting airspeed
into a force on the vehicle. :class:`GaussianForce` is the source paper's disturbance, a random
*force* applied directly, with no wind model behind it.

Randomness: every stochastic component draws only from the ``numpy.random.Generator`` given to
its ``reset(rng)``, so equal seeds give identical sequences. Random draws are consumed in a
fixed order that does not depend on which times are queried, so a sample depends only on the
seed and the time it belongs to, and querying the same time twice returns the same value.
Query times must be non-decreasing between resets (the simulator asks at every 240 Hz physics
substep); a time earlier than the previous one by more than 1e-12 s raises
:class:`~mpc_pinn.errors.InputError` (a ``ValueError``).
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
from mpc_pinn.world.noise import NormalStream

__all__ = [
    "DEFAULT_DRAG_COEFFS",
    "ROTOR_DRAG_COEFFS",
    "WIND_MODELS",
    "CompositeWind",
    "ConstantWind",
    "GaussianForce",
    "Gust",
    "LinearDrag",
    "RotorDrag",
    "ScheduledWind",
    "WindComponent",
    "make_wind_model",
    "register_wind_model",
]

#: Linear rotor-drag coefficients (x, y, z body axes) of the Crazyflie 2.0, N·s/m.
#:
#: gym-pybullet-drones models rotor drag as ``-k_i · Σω · v_body`` with
#: k = (9.1785e-7, 9.1785e-7, 10.311e-7) N·s/m per rad/s of summed rotor speed Σω. At hover
#: (mass 0.027 kg, kf = 3.16e-10 N/rpm²: four rotors at ≈14,468 rpm, Σω ≈ 6,060 rad/s) this gives
#: (5.563e-3, 5.563e-3, 6.249e-3) N·s/m, rounded here to three significant figures. The
#: coefficients are then held constant: the dependence on rotor speed is dropped.
DEFAULT_DRAG_COEFFS: tuple[float, float, float] = (5.56e-3, 5.56e-3, 6.25e-3)

#: gym-pybullet-drones' rotor-drag coefficients (cf2x.urdf ``drag_coeff_xy``, ``drag_coeff_z``):
#: body-frame drag per unit airspeed and per rad/s of summed rotor speed, N·s/m per rad/s.
ROTOR_DRAG_COEFFS: tuple[float, float, float] = (9.1785e-7, 9.1785e-7, 10.311e-7)

# rad/s per rpm.
_RPM = 2.0 * math.pi / 60.0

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
# Direct force disturbance (source paper)


class GaussianForce:
    """The source paper's disturbance: a random force held constant over each control period.

    The force during period k = floor(t/period_s + 1e-9) is drawn from N(mean_n, sigma_n²)
    independently on each world axis; the 1e-9 slack puts every physics substep of one control
    step in the same period despite float rounding. Periods are drawn in order, including
    periods skipped by the queries, so the force of period k depends only on the seed and k.

    Args:
        sigma_n: Standard deviation per axis, N; >= 0.
        period_s: Hold period, s; > 0 (default one 48 Hz control step).
        mean_n: Mean force (x, y, z) in the world frame, N.

    Raises:
        ConfigError: If a parameter is not finite, has the wrong sign, or ``mean_n`` is not
            exactly three values.
    """

    def __init__(
        self,
        sigma_n: float = 0.006,
        period_s: float = 1.0 / 48.0,
        mean_n: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> None:
        owner = "GaussianForce"
        self._sigma = check_scalar(owner, "sigma_n", sigma_n, minimum=0.0, unit=" (N)")
        self._period = check_scalar(
            owner, "period_s", period_s, minimum=0.0, strict=True, unit=" (s)"
        )
        self._mean = check_vector3(owner, "mean_n", mean_n, unit=" (N)")
        self._stream: NormalStream | None = None
        self._k = -1  # period of the current force; -1: none drawn yet
        self._f = np.zeros(3)
        self._clock = QueryClock("GaussianForce.force", from_zero=True, needs_reset=True)

    @property
    def sigma_n(self) -> float:
        """Standard deviation per axis, N."""
        return self._sigma

    @property
    def period_s(self) -> float:
        """Hold period, s."""
        return self._period

    @property
    def mean_n(self) -> np.ndarray:
        """Mean force, world frame, shape (3,), N (read-only)."""
        return self._mean

    def reset(self, rng: np.random.Generator) -> None:
        """Restart at t = 0.

        Args:
            rng: Generator owned by this component from now on.
        """
        self._stream = NormalStream(rng, 3)
        self._k = -1
        self._f = np.zeros(3)
        self._clock.reset()

    def force(self, t: float) -> np.ndarray:
        """Disturbance force at time ``t``.

        Args:
            t: Time since reset, s; >= 0 and non-decreasing across calls.

        Returns:
            Force on the vehicle in the world frame, shape (3,), N.

        Raises:
            InputError: If ``t`` is not finite, negative, or goes backwards.
            MpcPinnError: If called before :meth:`reset`.
        """
        t = self._clock.check(t)
        stream = self._stream
        assert stream is not None  # the clock refuses every query before the first reset
        k = math.floor(t / self._period + 1e-9)
        while k > self._k:
            n = min(k - self._k, 1 << 16)
            z = stream.take(n)[-1]
            self._k += n
            if self._k == k:
                self._f = self._mean + self._sigma * z
        return self._f.copy()


# --------------------------------------------------------------------------------------------
# Drag law


class LinearDrag:
    """Rotor drag: linear in the body frame, plus an optional isotropic quadratic term.

    F = R · diag(coeffs) · Rᵀ · v_rel + quadratic · |v_rel| · v_rel, where v_rel is the airspeed
    (wind velocity − vehicle velocity) in the world frame, so a wind pushes the vehicle along
    the wind.

    Args:
        coeffs: Linear drag coefficients along the body x, y, z axes, N·s/m; >= 0. The default
            is :data:`DEFAULT_DRAG_COEFFS` (Crazyflie 2.0 at hover).
        quadratic: Quadratic drag coefficient, N·s²/m²; >= 0.

    Raises:
        ConfigError: If a coefficient is negative or not finite, or ``coeffs`` is not exactly
            three values.
    """

    def __init__(
        self, coeffs: Sequence[float] = DEFAULT_DRAG_COEFFS, quadratic: float = 0.0
    ) -> None:
        self._coeffs = check_vector3(
            "LinearDrag", "coeffs", coeffs, nonnegative=True, unit=" (N·s/m)"
        )
        self._quadratic = check_scalar(
            "LinearDrag", "quadratic", quadratic, minimum=0.0, unit=" (N·s²/m²)"
        )

    @property
    def coeffs(self) -> np.ndarray:
        """Linear drag coefficients along the body axes, shape (3,), N·s/m (read-only)."""
        return self._coeffs

    @property
    def quadratic(self) -> float:
        """Quadratic drag coefficient, N·s²/m²."""
        return self._quadratic

    def force(
        self,
        rotation: np.ndarray,
        airspeed_world: np.ndarray,
        thrusts: np.ndarray | None = None,
    ) -> np.ndarray:
        """Aerodynamic force on the vehicle.

        Args:
            rotation: Rotation matrix from body to world frame, shape (3, 3). Orthonormality is
                not checked.
            airspeed_world: Wind velocity minus vehicle velocity, world frame, shape (3,), m/s.
            thrusts: The rotors' actual thrusts, N; ignored (the coefficients hold at hover).

        Returns:
            Drag force in the world frame, shape (3,), N.

        Raises:
            InputError: If an argument has the wrong shape or is not finite.
        """
        del thrusts
        R, v = _drag_arguments("LinearDrag.force", rotation, airspeed_world)
        f = R @ (self._coeffs * (R.T @ v))
        if self._quadratic > 0.0:
            f = f + self._quadratic * float(np.linalg.norm(v)) * v
        return f


class RotorDrag:
    """Rotor drag as gym-pybullet-drones' ``DRAG`` mode: proportional to the summed rotor speed.

    Body-frame force −k ⊙ (Σ_i ω_i) · Rᵀ (v − w), with v the vehicle and w the wind velocity
    (so ``airspeed_world`` = w − v enters with a plus sign), ω_i = (2π/60) √(F_i / kf) the rotor
    speed of motor i in rad/s from its actual thrust F_i, and k per body axis. At hover the
    coefficient k Σω equals :data:`DEFAULT_DRAG_COEFFS` (to 0.1 %); it grows as √thrust.

    Args:
        kf: Thrust coefficient of the plant's rotors, N/rpm²; > 0.
        coeffs: k along the body x, y, z axes, N·s/m per rad/s; >= 0. The default is
            :data:`ROTOR_DRAG_COEFFS`.

    Raises:
        ConfigError: If ``kf`` or a coefficient is not finite or has the wrong sign.
    """

    def __init__(self, kf: float, coeffs: Sequence[float] = ROTOR_DRAG_COEFFS) -> None:
        self._kf = check_scalar("RotorDrag", "kf", kf, minimum=0.0, strict=True, unit=" (N/rpm²)")
        self._speed_per_sqrt_n = _RPM / math.sqrt(self._kf)  # ω = this · √F, rad/s per √N
        self._coeffs = check_vector3(
            "RotorDrag", "coeffs", coeffs, nonnegative=True, unit=" (N·s/m per rad/s)"
        )

    @property
    def coeffs(self) -> np.ndarray:
        """Coefficients k along the body axes, shape (3,), N·s/m per rad/s (read-only)."""
        return self._coeffs

    @property
    def kf(self) -> float:
        """Thrust coefficient, N/rpm²."""
        return self._kf

    def rotor_speed_sum(self, thrusts: np.ndarray) -> float:
        """Σ_i ω_i, rad/s, of rotors producing ``thrusts`` (N, shape (4,); negatives as 0)."""
        f = np.maximum(np.asarray(thrusts, dtype=float), 0.0)
        return self._speed_per_sqrt_n * float(np.sqrt(f).sum())

    def force(
        self,
        rotation: np.ndarray,
        airspeed_world: np.ndarray,
        thrusts: np.ndarray | None = None,
    ) -> np.ndarray:
        """Aerodynamic force on the vehicle.

        Args:
            rotation: Rotation matrix from body to world frame, shape (3, 3).
            airspeed_world: Wind velocity minus vehicle velocity, world frame, shape (3,), m/s.
            thrusts: The rotors' actual thrusts, N, shape (4,) (required).

        Returns:
            Drag force in the world frame, shape (3,), N.

        Raises:
            InputError: If an argument has the wrong shape or is not finite, or ``thrusts`` is
                missing.
        """
        R, v = _drag_arguments("RotorDrag.force", rotation, airspeed_world)
        f = None if thrusts is None else np.asarray(thrusts, dtype=float)
        if f is None or f.shape != (4,) or not np.isfinite(f).all():
            raise InputError(
                "RotorDrag.force: thrusts must be the 4 rotors' finite thrusts (N), "
                f"got {thrusts!r}"
            )
        return R @ ((self.rotor_speed_sum(f) * self._coeffs) * (R.T @ v))


def _drag_arguments(
    owner: str, rotation: np.ndarray, airspeed_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and airspeed as float arrays, checked for shape and finiteness."""
    R = np.asarray(rotation, dtype=float)
    v = np.asarray(airspeed_world, dtype=float)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise InputError(f"{owner}: rotation must be a finite (3, 3) matrix, got {rotation!r}")
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(
            f"{owner}: airspeed_world must be 3 finite values (m/s), got {airspeed_world!r}"
        )
    return R, v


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
