"""Dryden turbulence: a random wind whose spectrum is MIL-F-8785C's, sampled exactly.

:class:`DrydenTurbulence` is a :class:`~mpc_pinn.world.wind.WindComponent`: a spatially uniform
wind velocity (m/s, world frame) at time ``t`` (s since reset). Each channel is white noise
through a shaping filter, discretised exactly at the filter step, so its statistics do not
depend on the step; its random draws come from a
:class:`~mpc_pinn.world.noise.NormalStream`, so equal seeds give identical turbulence whatever
times are queried.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg

from mpc_pinn.errors import ConfigError
from mpc_pinn.world.checks import QueryClock, check_scalar, check_vector3
from mpc_pinn.world.noise import NormalStream

__all__ = ["DrydenTurbulence"]

# Metres per foot: MIL-F-8785C gives heights and scale lengths in feet.
_FT = 0.3048


def _psd_factor(cov: np.ndarray) -> np.ndarray:
    """Return F with F Fᵀ = cov for a symmetric positive semi-definite ``cov``.

    An eigen-decomposition is used instead of Cholesky because the one-step process-noise
    covariance of a slow filter is nearly singular (its entries scale as dt, dt², dt³).
    """
    sym = 0.5 * (cov + cov.T)
    eigval, eigvec = np.linalg.eigh(sym)
    return eigvec * np.sqrt(np.clip(eigval, 0.0, None))


def _dryden_channel(order: int, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous state-space (A, B, C) of one Dryden shaping filter, up to a gain.

    Args:
        order: 1 for the longitudinal filter 1/(1 + τs); 2 for the lateral/vertical filter
            (1 + √3 τs)/(1 + τs)².
        tau: Time constant L/V, s.
    """
    if order == 1:
        return np.array([[-1.0 / tau]]), np.array([[1.0]]), np.array([[1.0]])
    # (1 + √3 τs)/(1 + τs)² ∝ (s + b)/(s + a)² with a = 1/τ, b = 1/(√3 τ); controllable
    # canonical form of the proper rational function.
    a = 1.0 / tau
    b = 1.0 / (math.sqrt(3.0) * tau)
    A = np.array([[0.0, 1.0], [-a * a, -2.0 * a]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[b, 1.0]])
    return A, B, C


def _discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of dx = A x dt + B dW (unit-intensity white noise) at step dt.

    Van Loan's method: expm([[-A, BBᵀ], [0, Aᵀ]] h) = [[·, F12], [0, F22]] gives the transition
    Ad = F22ᵀ and the one-step process-noise covariance Qd = Ad F12 over a step h. The
    exp(-A h) block overflows when h is many time constants long, so h = dt/2^m is chosen with
    ‖A‖h <= 1 and the step is then doubled exactly: Ad ← Ad², Qd ← Ad Qd Adᵀ + Qd.

    Returns:
        (Ad, Qd), each (n, n); NaN where ‖A‖·dt overflows (the caller refuses it).
    """
    n = A.shape[0]
    scale = float(np.linalg.norm(A, 1)) * dt
    if not math.isfinite(scale):  # τ so short that 1/τ² overflows: no step to take
        return np.full((n, n), math.nan), np.full((n, n), math.nan)
    doublings = max(0, math.ceil(math.log2(scale))) if scale > 1.0 else 0
    h = dt / 2.0**doublings
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    F = scipy.linalg.expm(M * h)
    Ad = F[n:, n:].T
    Qd = Ad @ F[:n, n:]
    for _ in range(doublings):
        Qd = Ad @ Qd @ Ad.T + Qd
        Ad = Ad @ Ad
    return Ad, 0.5 * (Qd + Qd.T)


class DrydenTurbulence:
    """Dryden turbulence (MIL-F-8785C form) as three independent wind-velocity channels.

    The channels u, v, w are the world x, y, z wind components. With τ = L/V, where V is the
    speed advecting the frozen turbulence field past the vehicle (Taylor's hypothesis), the
    shaping filters driven by white noise are::

        H_u(s) ∝ 1 / (1 + τ_u s)
        H_v(s) ∝ (1 + √3 τ_v s) / (1 + τ_v s)²      (H_w: same form with τ_w)

    These are MIL-F-8785C's filters for its scale lengths (low altitude: L_u = L_v, L_w = h).
    MIL-HDBK-1797 writes the same spectra as (1 + 2√3 (L/V) s)/(1 + 2 (L/V) s)² with lengths
    half as long; ``length_scale`` here always uses the MIL-F-8785C convention. The u channel's
    autocorrelation is exp(−|Δt|/τ_u); the v and w channels' is (1 − |Δt|/(2τ)) exp(−|Δt|/τ).

    Each filter is a continuous state-space model discretised exactly at step ``dt`` (matrix
    exponential; process-noise covariance by Van Loan's method). Its output is scaled so that
    the standard deviation of the sampled process is exactly ``sigma``, using the stationary
    covariance from the discrete Lyapunov equation, and the state starts from that stationary
    distribution on reset, so there is no start-up transient. The state advances in whole steps
    of ``dt``; :meth:`velocity` snaps ``t`` to the nearest point of the grid k·dt.

    Args:
        sigma: Turbulence intensities (σ_u, σ_v, σ_w), m/s; >= 0 (0 switches a channel off).
        length_scale: Scale lengths (L_u, L_v, L_w), MIL-F-8785C convention, m; > 0.
        airspeed: Speed V advecting the turbulence, m/s; > 0. For a hovering quadrotor use the
            mean wind speed, with a floor (e.g. 0.5 m/s) chosen by the caller: τ = L/V grows
            without bound as V -> 0.
        dt: Filter step, s; > 0 (normally the physics step, 1/240 s).

    Raises:
        ConfigError: If a parameter is not finite, has the wrong sign, or a vector is not exactly
            three values, or the filter cannot be discretised at ``dt``.
    """

    def __init__(
        self, sigma: Sequence[float], length_scale: Sequence[float], airspeed: float, dt: float
    ) -> None:
        owner = "DrydenTurbulence"
        self._sigma = check_vector3(owner, "sigma", sigma, nonnegative=True, unit=" (m/s)")
        self._length = check_vector3(
            owner, "length_scale", length_scale, positive=True, unit=" (m)"
        )
        self._airspeed = check_scalar(
            owner, "airspeed", airspeed, minimum=0.0, strict=True, unit=" (m/s)"
        )
        self._dt = check_scalar(owner, "dt", dt, minimum=0.0, strict=True, unit=" (s)")

        # Stack the three channels (1 + 2 + 2 states) into one block-diagonal system so that a
        # step is a single small matrix product.
        ads: list[np.ndarray] = []
        noise_factors: list[np.ndarray] = []
        stationary_factors: list[np.ndarray] = []
        outputs: list[np.ndarray] = []
        for axis, order in enumerate((1, 2, 2)):
            tau = float(self._length[axis]) / self._airspeed
            A, B, C = _dryden_channel(order, tau)
            Ad, Qd = _discretise(A, B, self._dt)
            var = math.nan
            if np.all(np.isfinite(Ad)) and np.all(np.isfinite(Qd)):
                try:
                    P = scipy.linalg.solve_discrete_lyapunov(Ad, Qd)
                    var = float((C @ P @ C.T)[0, 0])
                except np.linalg.LinAlgError:  # Ad = I to machine precision: dt ≪ τ
                    pass
            if not (math.isfinite(var) and var > 0.0):
                raise ConfigError(
                    f"{owner}: cannot discretise channel {'uvw'[axis]} with "
                    f"L/V = {tau!r} s at dt = {self._dt!r} s (dt·V/L too large or too small)"
                )
            ads.append(Ad)
            noise_factors.append(_psd_factor(Qd))
            stationary_factors.append(_psd_factor(P))
            outputs.append(C * (float(self._sigma[axis]) / math.sqrt(var)))
        self._ad = scipy.linalg.block_diag(*ads)
        self._noise_factor = scipy.linalg.block_diag(*noise_factors)
        self._stationary_factor = scipy.linalg.block_diag(*stationary_factors)
        self._c = scipy.linalg.block_diag(*outputs)  # (3, 5): state -> wind velocity, m/s
        self._nx = self._ad.shape[0]

        self._stream: NormalStream | None = None
        self._x = np.zeros(self._nx)
        self._k = 0  # grid index of the current state (time k·dt)
        self._y = np.zeros(3)
        self._clock = QueryClock("DrydenTurbulence.velocity", from_zero=True, needs_reset=True)

    @classmethod
    def mil_f_8785c(
        cls, w20: float, altitude_m: float, airspeed: float, dt: float
    ) -> DrydenTurbulence:
        """Dryden turbulence with MIL-F-8785C low-altitude intensities and scale lengths.

        With h the altitude in feet (clamped to >= 10 ft, where the model's formulas are still
        defined; the specification covers h <= 1000 ft)::

            L_u = L_v = h / (0.177 + 0.000823 h)^1.2 ft,   L_w = h ft,
            σ_w = 0.1 · w20,   σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4.

        Args:
            w20: Mean wind speed 20 ft (6.1 m) above ground, m/s; >= 0. 15 knots (7.7 m/s) is
                light, 30 knots moderate and 45 knots severe turbulence in the specification.
            altitude_m: Height above ground, m; 0 <= altitude_m <= 304.8 (1000 ft). Heights below
                10 ft (3.048 m) are evaluated at 10 ft.
            airspeed: Speed V advecting the turbulence, m/s; > 0 (for a hovering vehicle, the
                mean wind speed with a caller-chosen floor such as 0.5 m/s).
            dt: Filter step, s; > 0.

        Returns:
            The turbulence model; scale lengths are converted to metres.

        Raises:
            ConfigError: If a parameter is not finite or out of range.
        """
        owner = "DrydenTurbulence.mil_f_8785c"
        w20 = check_scalar(owner, "w20", w20, minimum=0.0, unit=" (m/s)")
        alt = check_scalar(owner, "altitude_m", altitude_m, minimum=0.0, unit=" (m)")
        if alt > 1000.0 * _FT:
            raise ConfigError(
                f"{owner}: altitude_m must be <= 304.8 m (the low-altitude model covers "
                f"h <= 1000 ft), got {altitude_m!r}"
            )
        h_ft = max(alt / _FT, 10.0)
        denom = 0.177 + 0.000823 * h_ft
        l_uv = h_ft / denom**1.2 * _FT
        l_w = h_ft * _FT
        sigma_w = 0.1 * w20
        sigma_uv = sigma_w / denom**0.4
        return cls((sigma_uv, sigma_uv, sigma_w), (l_uv, l_uv, l_w), airspeed, dt)

    @property
    def sigma(self) -> tuple[float, float, float]:
        """Turbulence intensities (σ_u, σ_v, σ_w), m/s."""
        return (float(self._sigma[0]), float(self._sigma[1]), float(self._sigma[2]))

    @property
    def length_scale(self) -> tuple[float, float, float]:
        """Scale lengths (L_u, L_v, L_w), MIL-F-8785C convention, m."""
        return (float(self._length[0]), float(self._length[1]), float(self._length[2]))

    @property
    def airspeed(self) -> float:
        """Speed advecting the turbulence, m/s."""
        return self._airspeed

    @property
    def dt(self) -> float:
        """Filter step, s."""
        return self._dt

    def reset(self, rng: np.random.Generator) -> None:
        """Restart at t = 0 with the filter state drawn from its stationary distribution.

        Args:
            rng: Generator owned by this component from now on.
        """
        self._x = self._stationary_factor @ rng.standard_normal(self._nx)
        self._stream = NormalStream(rng, self._nx, self._noise_factor)
        self._k = 0
        self._y = self._c @ self._x
        self._clock.reset()

    def velocity(self, t: float) -> np.ndarray:
        """Turbulent wind velocity at the grid point nearest ``t``.

        Args:
            t: Time since reset, s; >= 0 and non-decreasing across calls.

        Returns:
            Wind velocity (u, v, w) in the world frame, shape (3,), m/s.

        Raises:
            InputError: If ``t`` is not finite, negative, or goes backwards.
            MpcPinnError: If called before :meth:`reset`.
        """
        t = self._clock.check(t)
        stream = self._stream
        assert stream is not None  # the clock refuses every query before the first reset
        target = math.floor(t / self._dt + 0.5)
        steps = target - self._k
        if steps > 0:
            x = self._x
            ad = self._ad
            # Chunked so a long jump does not allocate all its noise at once.
            while steps > 0:
                n = min(steps, 1 << 16)
                for row in stream.take(n):
                    x = ad @ x + row
                steps -= n
            self._x = x
            self._k = target
            self._y = self._c @ x
        return self._y.copy()
