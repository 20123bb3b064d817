"""Disturbance forces on the vehicle: drag from the airspeed, and the paper's random force.

Conventions: SI units, world frame with z up. :class:`LinearDrag` and :class:`RotorDrag` turn
the airspeed (wind velocity minus vehicle velocity, m/s) into a drag force, N; the wind comes
from :mod:`mpc_pinn.world.wind`. :class:`GaussianForce` is the source paper's disturbance, a
random force applied directly at time ``t`` (s since reset), with no wind model behind it; its
draws come from a :class:`~mpc_pinn.world.noise.NormalStream`, so equal seeds give identical
forces whatever times are queried.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mpc_pinn.errors import InputError
from mpc_pinn.world.checks import QueryClock, check_scalar, check_vector3
from mpc_pinn.world.noise import NormalStream

__all__ = [
    "DEFAULT_DRAG_COEFFS",
    "ROTOR_DRAG_COEFFS",
    "GaussianForce",
    "LinearDrag",
    "RotorDrag",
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


# --------------------------------------------------------------------------------------------
# Drag from the airspeed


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
