"""Reference trajectories in closed form, and the full-state reference by differential flatness.

Every trajectory returns its flat output (position and its first four derivatives, yaw and its
first two derivatives) analytically, vectorised over an array of times. From that,
:func:`flatness_reference` builds the full 13-state reference and the feed-forward motor thrusts
of the nominal model (Mellinger & Kumar 2011), also in closed form::

    t = m (a + g e3),  T = |t|,  z_b = t / T,  x_c = (cos ψ, sin ψ, 0)
    y_b = normalize(z_b × x_c),  x_b = y_b × z_b,  R = [x_b y_b z_b]
    ω = vee(Rᵀ Ṙ),  ω̇ = vee(skew(Rᵀ R̈)),  τ = J ω̇ + ω × J ω,  F = M⁻¹ (T, τ)

with Ṙ and R̈ from the chain rule on jerk and snap. All shipped trajectories fly at yaw 0.
"""

from __future__ import annotations

import inspect
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.tables import call_with_table, claim
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import NX, OMEGA, POS, QUAT, VEL, rotmat_to_quat

#: Below this |a + g e3| (m/s²) the thrust direction, hence the attitude, is undefined.
_MIN_SPECIFIC_THRUST = 1e-6
#: Below this |z_b × x_c| (-) the body z axis is parallel to the yaw heading: attitude undefined.
_MIN_HEADING_SIN = 1e-6


# --------------------------------------------------------------------------------------------
# Flat output
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # arrays: element-wise == would make eq/hash ambiguous
class FlatOutput:
    """Flat output of a quadrotor at ``n`` times (world frame).

    Attributes:
        pos: Position, m, shape (n, 3).
        vel: Velocity, m/s, shape (n, 3).
        acc: Acceleration, m/s², shape (n, 3).
        jerk: Jerk, m/s³, shape (n, 3).
        snap: Snap, m/s⁴, shape (n, 3).
        yaw: Yaw angle ψ, rad, shape (n,).
        yaw_rate: ψ̇, rad/s, shape (n,).
        yaw_acc: ψ̈, rad/s², shape (n,).
    """

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray
    yaw_acc: np.ndarray

    def __post_init__(self) -> None:
        n = np.shape(self.pos)[0] if np.ndim(self.pos) == 2 else -1
        for name in ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc"):
            arr = np.asarray(getattr(self, name), dtype=float)
            shape = (n, 3) if name in ("pos", "vel", "acc", "jerk", "snap") else (n,)
            if n < 0 or arr.shape != shape:
                raise InputError(
                    f"FlatOutput.{name} must have shape {shape} (n from pos), got {arr.shape}"
                )
            object.__setattr__(self, name, arr)

    @property
    def n(self) -> int:
        """Number of time samples."""
        return int(self.pos.shape[0])


# --------------------------------------------------------------------------------------------
# Helpers: validation and the rest-to-rest speed profile
# --------------------------------------------------------------------------------------------


def _vector(value: Any, size: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be {size} numbers (m), got {value!r}") from None
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be {size} finite numbers (m), got {value!r}")
    arr.setflags(write=False)
    return arr


def _positive(value: Any, name: str, unit: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a finite number > 0 {unit}, got {value!r}") from None
    if not (math.isfinite(out) and out > 0.0):
        raise ConfigError(f"{name} must be finite and > 0 {unit}, got {value!r}")
    return out


def _finite(value: Any, name: str, unit: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a finite number {unit}, got {value!r}") from None
    if not math.isfinite(out):
        raise ConfigError(f"{name} must be finite {unit}, got {value!r}")
    return out


def _times(t: float | np.ndarray) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(t, dtype=float))
    if arr.ndim != 1:
        raise InputError(f"times must be a scalar or a 1-D array (s), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        bad = arr[~(np.isfinite(arr) & (arr >= 0.0))]
        raise InputError(f"times must be finite and >= 0 s, got {bad[:5].tolist()}")
    return arr


def _smoothstep_integral(s: np.ndarray) -> tuple[np.ndarray, ...]:
    """∫S and S, S', S'', S''' of the septic smoothstep S = 35s⁴ − 84s⁵ + 70s⁶ − 20s⁷."""
    s2 = s * s
    s3 = s2 * s
    s4 = s3 * s
    return (
        s4 * s * (7.0 + s * (-14.0 + s * (10.0 - 2.5 * s))),
        s4 * (35.0 + s * (-84.0 + s * (70.0 - 20.0 * s))),
        s3 * (140.0 + s * (-420.0 + s * (420.0 - 140.0 * s))),
        s2 * (420.0 + s * (-1680.0 + s * (2100.0 - 840.0 * s))),
        s * (840.0 + s * (-5040.0 + s * (8400.0 - 4200.0 * s))),
    )


def _profile_duration(length: float | np.ndarray, speed: float, ramp_s: float) -> Any:
    """Time (s) to fly ``length`` (m) rest to rest: the two ramps together cost one ``ramp_s``."""
    return length / speed + ramp_s


#: Largest snap (m/s⁴) a trajectory may ask for: far below the largest float, so that the
#: flatness reference's products of derivatives (thrust, body rates, torques) stay finite.
_MAX_SNAP = 1e100


def _check_snap(what: str, log10_snap: float, given: str) -> None:
    """Refuse a trajectory whose snap (m/s⁴) is absurd.

    Args:
        what: The trajectory, for the message.
        log10_snap: log10 of the snap's scale (e.g. radius · ω⁴), summed from the logarithms
            of its factors: the product itself may underflow or overflow (a ramp of 1e-300 s).
        given: The arguments that set it, for the message (e.g. ``"period_s = 1e-30 s"``).
    """
    if log10_snap > math.log10(_MAX_SNAP):
        raise ConfigError(
            f"{what}: {given} asks for a snap of about 1e{log10_snap:.0f} m/s⁴, more than "
            f"{_MAX_SNAP:.0e}: a longer period or ramp is needed"
        )


def _check_profile(length: float, speed: float, ramp_s: float, what: str) -> None:
    if not math.isfinite(length):  # corners or ends near ±1e308: their distance overflows
        raise ConfigError(f"{what} is too long to compute ({length} m)")
    given = f"speed = {speed!r} m/s, ramp_s = {ramp_s!r} s"
    _check_snap(what, math.log10(speed) - 3 * math.log10(ramp_s), given)  # v / r³
    # Each ramp covers speed·ramp_s/2, so the cruise phase needs length >= speed·ramp_s.
    if length < speed * ramp_s:
        raise ConfigError(
            f"{what} is {length:.6g} m long, shorter than speed·ramp_s = {speed * ramp_s:.6g} m "
            "needed for the two speed ramps; lower speed or ramp_s"
        )


def _rest_to_rest(
    tau: np.ndarray, length: np.ndarray, speed: float, ramp_s: float
) -> tuple[np.ndarray, ...]:
    """Arc length (m) and its derivatives 1..4 along a rest-to-rest segment.

    Speed ramps 0 -> ``speed`` over ``ramp_s`` by the septic smoothstep, cruises, and ramps down
    symmetrically; before 0 the arc length is 0 and after the end it holds at ``length``.

    Args:
        tau: Time since the start of the segment, s, shape (n,).
        length: Segment length per sample, m, shape (n,) (needs ``length >= speed * ramp_s``).
        speed: Cruise speed, m/s.
        ramp_s: Duration of each speed ramp, s.

    Returns:
        Arc length (m), speed (m/s), and the 2nd, 3rd, 4th derivatives (m/s², m/s³, m/s⁴).
    """
    dur = _profile_duration(length, speed, ramp_s)
    tau = np.clip(tau, 0.0, dur)
    v, r = speed, ramp_s
    up = _smoothstep_integral(np.clip(tau / r, 0.0, 1.0))
    down = _smoothstep_integral(np.clip((dur - tau) / r, 0.0, 1.0))
    # With a zero-length cruise (length == speed·ramp_s) both ramps meet at tau == r, where the
    # cruise branch still gives the right values.
    in_up = tau < r
    in_down = tau > dur - r
    # Ramp-down mirrors the ramp-up in time, so odd derivatives of arc length flip sign.
    scale = (v * r, v, v / r, v / r**2, v / r**3)
    sign_down = (-1.0, 1.0, -1.0, 1.0, -1.0)
    cruise = (v * r / 2.0 + v * (tau - r), np.full_like(tau, v), *(np.zeros_like(tau),) * 3)
    out = []
    for k in range(5):
        val_up = scale[k] * up[k]
        val_down = sign_down[k] * scale[k] * down[k] + (length if k == 0 else 0.0)
        out.append(np.where(in_up, val_up, np.where(in_down, val_down, cruise[k])))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------


class Trajectory(ABC):
    """A reference trajectory, analytic in time.

    Subclasses implement :meth:`_translation` (position and its first four derivatives) and may
    override :meth:`_yaw` (constant 0 by default) to schedule the heading.

    Attributes:
        name: Registry name of the trajectory kind.
        period_s: Period, s, or None if the trajectory is not periodic.
    """

    name: ClassVar[str] = "trajectory"
    period_s: float | None = None

    def flat(self, t: float | np.ndarray) -> FlatOutput:
        """Flat output at time(s) ``t`` (s, >= 0; scalar or 1-D array), in closed form."""
        times = _times(t)
        pos, vel, acc, jerk, snap = self._translation(times)
        yaw, yaw_rate, yaw_acc = self._yaw(times)
        return FlatOutput(pos, vel, acc, jerk, snap, yaw, yaw_rate, yaw_acc)

    @abstractmethod
    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """Position (m) and its derivatives 1..4 (m/s .. m/s⁴), each (n, 3), at times ``t`` (s)."""

    def _yaw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Yaw (rad), yaw rate (rad/s) and yaw acceleration (rad/s²), each (n,); here all 0."""
        zero = np.zeros_like(t)
        return zero, zero.copy(), zero.copy()


def _constant(pos: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
    return (np.tile(pos, (n, 1)), *(np.zeros((n, 3)) for _ in range(4)))


class Hover(Trajectory):
    """Hold a fixed position.

    Args:
        position: Hover position, world frame, m.
    """

    name: ClassVar[str] = "hover"

    def __init__(self, position: Sequence[float] = (0.0, 0.0, 1.0)) -> None:
        self.position = _vector(position, 3, "Hover.position")
        self.period_s = None

    def __repr__(self) -> str:
        return f"Hover(position={self.position.tolist()})"

    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        return _constant(self.position, t.size)


class Line(Trajectory):
    """Fly rest to rest along a straight line from ``start`` to ``end``, then hold at ``end``.

    The speed profile is the one of :class:`Square`'s sides: a septic-smoothstep ramp from 0 to
    ``speed`` over ``ramp_s``, a cruise at ``speed`` and a symmetric ramp down; the flight takes
    ``|end − start| / speed + ramp_s`` seconds.

    Args:
        start: Start position, world frame, m.
        end: End position, world frame, m.
        speed: Cruise speed, m/s.
        ramp_s: Duration of each speed ramp, s.

    Raises:
        ConfigError: If the line is shorter than ``speed * ramp_s`` (no room for both ramps).
    """

    name: ClassVar[str] = "line"

    def __init__(
        self,
        start: Sequence[float] = (0.0, 0.0, 1.0),
        end: Sequence[float] = (1.0, 0.0, 1.0),
        speed: float = 0.5,
        ramp_s: float = 0.5,
    ) -> None:
        self.start = _vector(start, 3, "Line.start")
        self.end = _vector(end, 3, "Line.end")
        self.speed = _positive(speed, "Line.speed", "m/s")
        self.ramp_s = _positive(ramp_s, "Line.ramp_s", "s")
        self.length = float(np.linalg.norm(self.end - self.start))
        _check_profile(self.length, self.speed, self.ramp_s, "Line from start to end")
        self.direction = (self.end - self.start) / self.length
        self.duration_s = float(_profile_duration(self.length, self.speed, self.ramp_s))
        self.period_s = None

    def __repr__(self) -> str:
        return (
            f"Line(start={self.start.tolist()}, end={self.end.tolist()}, speed={self.speed}, "
            f"ramp_s={self.ramp_s})"
        )

    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        arc = _rest_to_rest(t, np.full_like(t, self.length), self.speed, self.ramp_s)
        pos = self.start + arc[0][:, None] * self.direction
        return (pos, *(d[:, None] * self.direction for d in arc[1:]))


class Circle(Trajectory):
    """Horizontal circle at constant angular speed, counter-clockwise seen from above.

    Starts at ``center + (radius, 0, 0)`` already moving at ``radius · 2π / period_s`` along +y
    (the start is not at rest).

    Args:
        center: Circle centre, world frame, m (the flight height is its z).
        radius: Radius, m.
        period_s: Time per lap, s.
    """

    name: ClassVar[str] = "circle"

    def __init__(
        self,
        center: Sequence[float] = (0.0, 0.0, 1.0),
        radius: float = 1.0,
        period_s: float = 10.0,
    ) -> None:
        self.center = _vector(center, 3, "Circle.center")
        self.radius = _positive(radius, "Circle.radius", "m")
        self.period_s = _positive(period_s, "Circle.period_s", "s")
        self.omega = 2.0 * math.pi / self.period_s
        snap = math.log10(self.radius) + 4 * math.log10(self.omega)  # r ω⁴
        _check_snap("Circle", snap, f"radius = {radius!r} m, period_s = {period_s!r} s")

    def __repr__(self) -> str:
        return (
            f"Circle(center={self.center.tolist()}, radius={self.radius}, period_s={self.period_s})"
        )

    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        w, r = self.omega, self.radius
        c, s, z = np.cos(w * t), np.sin(w * t), np.zeros_like(t)
        # d/dt (cos, sin) = ω (−sin, cos): each derivative is a quarter turn times ω.
        unit = (
            np.stack([c, s, z], axis=1),
            np.stack([-s, c, z], axis=1),
            np.stack([-c, -s, z], axis=1),
            np.stack([s, -c, z], axis=1),
            np.stack([c, s, z], axis=1),
        )
        pos = self.center + r * unit[0]
        return (pos, *(r * w**k * unit[k] for k in range(1, 5)))


class Square(Trajectory):
    """Closed polygon (by default the unit square) at constant height, flown repeatedly.

    Corner handling: the vehicle comes to rest at every corner, so the flown path is exactly
    the polygon. Along each side the speed ramps from 0 to ``speed`` over ``ramp_s`` with the
    septic smoothstep S(s) = 35s⁴ − 84s⁵ + 70s⁶ − 20s⁷ (s = τ / ``ramp_s``; S', S'', S''' vanish
    at both ends, so acceleration, jerk and snap are continuous, also across corners where the
    direction changes), cruises at ``speed`` and ramps down symmetrically. Arc length is the
    closed-form integral ``speed · ramp_s · (7s⁵ − 14s⁶ + 10s⁷ − 2.5s⁸)`` during a ramp. A side of
    length L takes ``L / speed + ramp_s`` seconds: 2.5 s per side and a 10 s period for the
    defaults, cruising at exactly 0.5 m/s. A side shorter than ``speed · ramp_s`` leaves no room
    for both ramps and raises :class:`ConfigError` (ramps are never shortened silently).

    Args:
        corners: Corner (x, y) positions in flight order, m; at least 3. The path closes from
            the last corner back to the first, where it starts at t = 0.
        height: Flight height z, m.
        speed: Cruise speed along each side, m/s.
        ramp_s: Duration of each speed ramp, s.
    """

    name: ClassVar[str] = "square"

    def __init__(
        self,
        corners: Sequence[Sequence[float]] = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)),
        height: float = 1.0,
        speed: float = 0.5,
        ramp_s: float = 0.5,
    ) -> None:
        try:
            n_corners = len(corners)
        except TypeError:
            raise ConfigError(f"Square.corners must be a list of (x, y), got {corners!r}") from None
        if n_corners < 3:
            raise ConfigError(f"Square.corners needs at least 3 corners, got {corners!r}")
        xy = np.stack([_vector(c, 2, f"Square.corners[{i}]") for i, c in enumerate(corners)])
        self.height = _finite(height, "Square.height", "m")
        self.speed = _positive(speed, "Square.speed", "m/s")
        self.ramp_s = _positive(ramp_s, "Square.ramp_s", "s")
        self.corners = np.column_stack([xy, np.full(n_corners, self.height)])
        self.corners.setflags(write=False)
        edges = np.roll(self.corners, -1, axis=0) - self.corners
        self.lengths = np.linalg.norm(edges, axis=1)
        for i, length in enumerate(self.lengths):
            j = (i + 1) % n_corners
            _check_profile(float(length), self.speed, self.ramp_s, f"Square side {i} -> {j}")
        self.directions = edges / self.lengths[:, None]
        self.side_durations = _profile_duration(self.lengths, self.speed, self.ramp_s)
        self.side_starts = np.concatenate([[0.0], np.cumsum(self.side_durations)[:-1]])
        self.period_s = float(np.sum(self.side_durations))

    def __repr__(self) -> str:
        return (
            f"Square(corners={self.corners[:, :2].tolist()}, height={self.height}, "
            f"speed={self.speed}, ramp_s={self.ramp_s})"
        )

    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        phase = np.mod(t, self.period_s)
        side = np.clip(
            np.searchsorted(self.side_starts, phase, side="right") - 1, 0, len(self.lengths) - 1
        )
        arc = _rest_to_rest(
            phase - self.side_starts[side], self.lengths[side], self.speed, self.ramp_s
        )
        direction = self.directions[side]
        pos = self.corners[side] + arc[0][:, None] * direction
        return (pos, *(d[:, None] * direction for d in arc[1:]))


class Lemniscate(Trajectory):
    """Figure-eight (lemniscate of Gerono) at constant height.

    ``x = cx + A_x sin(ωt)``, ``y = cy + A_y sin(2ωt)``, ``z = height``, ω = 2π / ``period_s``;
    it starts at the centre (moving), and crosses it again at half period.

    Args:
        amplitude: (A_x, A_y), m.
        height: Flight height z, m.
        period_s: Time per figure eight, s.
        center: Centre (cx, cy), m.
    """

    name: ClassVar[str] = "lemniscate"

    def __init__(
        self,
        amplitude: Sequence[float] = (1.0, 0.5),
        height: float = 1.0,
        period_s: float = 10.0,
        center: Sequence[float] = (0.0, 0.0),
    ) -> None:
        self.amplitude = _vector(amplitude, 2, "Lemniscate.amplitude")
        self.height = _finite(height, "Lemniscate.height", "m")
        self.period_s = _positive(period_s, "Lemniscate.period_s", "s")
        self.center = _vector(center, 2, "Lemniscate.center")
        self.omega = 2.0 * math.pi / self.period_s
        size = float(np.max(np.abs(self.amplitude)))
        if size > 0:  # A (2ω)⁴ of the faster axis
            given = f"amplitude = {self.amplitude.tolist()} m, period_s = {period_s!r} s"
            _check_snap("Lemniscate", math.log10(size) + 4 * math.log10(2 * self.omega), given)

    def __repr__(self) -> str:
        return (
            f"Lemniscate(amplitude={self.amplitude.tolist()}, height={self.height}, "
            f"period_s={self.period_s}, center={self.center.tolist()})"
        )

    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        out = []
        for k in range(5):
            # k-th derivative of sin(w t) is w^k sin(w t + k π/2).
            comps = [
                self.amplitude[0] * self.omega**k * np.sin(self.omega * t + k * math.pi / 2),
                self.amplitude[1]
                * (2 * self.omega) ** k
                * np.sin(2 * self.omega * t + k * math.pi / 2),
                np.zeros_like(t),
            ]
            out.append(np.stack(comps, axis=1))
        out[0] = out[0] + np.array([self.center[0], self.center[1], self.height])
        return tuple(out)


class TrajectorySequence(Trajectory):
    """Periodic trajectories flown one after the other, each from rest to rest, cycled.

    Segment i flies its trajectory for ``laps`` of its period along a time warp τ(t): the
    rest-to-rest profile of :class:`Square`'s sides at unit speed, so τ̇ ramps 0 -> 1 over
    ``ramp_s`` by the septic smoothstep, holds 1, and ramps back to 0. The vehicle starts and
    ends each segment at rest, and position and its first four derivatives stay continuous
    across the joins (chain rule up to the snap, with p⁽ᵏ⁾ the segment's own derivatives)::

        v = p⁽¹⁾ τ̇,  a = p⁽²⁾ τ̇² + p⁽¹⁾ τ̈,  j = p⁽³⁾ τ̇³ + 3 p⁽²⁾ τ̇ τ̈ + p⁽¹⁾ τ⁽³⁾,
        s = p⁽⁴⁾ τ̇⁴ + 6 p⁽³⁾ τ̇² τ̈ + p⁽²⁾ (3 τ̈² + 4 τ̇ τ⁽³⁾) + p⁽¹⁾ τ⁽⁴⁾

    A segment takes ``laps · period_s + ramp_s`` seconds. Whole laps end where they start, so
    every segment must start at the same point (checked).

    Args:
        segments: One table per segment: ``kind`` (a periodic trajectory), optional ``laps``
            (a whole number >= 1, default 1), and that trajectory's own arguments. Default:
            one default lemniscate, then one default square (22 s in all).
        ramp_s: Duration of each ramp of the time warp, s (at most one segment's span).
    """

    name: ClassVar[str] = "sequence"

    def __init__(
        self,
        segments: Sequence[Mapping[str, Any]] = ({"kind": "lemniscate"}, {"kind": "square"}),
        ramp_s: float = 1.0,
    ) -> None:
        if isinstance(segments, Mapping) or not segments:
            raise ConfigError(
                f"TrajectorySequence.segments must be a non-empty list of tables, got {segments!r}"
            )
        self.ramp_s = _positive(ramp_s, "TrajectorySequence.ramp_s", "s")
        # The time warp's own snap at unit speed; the segments' motion multiplies it.
        _check_snap("TrajectorySequence", -3 * math.log10(self.ramp_s), f"ramp_s = {ramp_s!r} s")
        self.segments: list[Trajectory] = []
        spans = []
        for i, seg in enumerate(segments):
            where = f"TrajectorySequence.segments[{i}]"
            if not isinstance(seg, Mapping) or "kind" not in seg:
                raise ConfigError(f"{where} must be a table with a 'kind', got {seg!r}")
            opts = dict(seg)
            kind, laps = opts.pop("kind"), opts.pop("laps", 1)
            if kind == self.name:
                raise ConfigError(f"{where}: a sequence cannot contain a sequence")
            if not (isinstance(laps, int) and not isinstance(laps, bool) and laps >= 1):
                raise ConfigError(f"{where}.laps must be a whole number >= 1, got {laps!r}")
            try:
                traj = make_trajectory(kind, **opts)
            except ConfigError as err:
                raise ConfigError(f"{where}: {err}") from err
            if traj.period_s is None:
                raise ConfigError(f"{where}: {kind!r} is not periodic; a sequence needs laps")
            span = laps * traj.period_s
            if span < self.ramp_s:
                raise ConfigError(f"{where} lasts {span} s, shorter than ramp_s = {self.ramp_s} s")
            self.segments.append(traj)
            spans.append(span)
        self.spans = np.asarray(spans, dtype=float)
        self.durations = self.spans + self.ramp_s
        self.starts = np.concatenate([[0.0], np.cumsum(self.durations)[:-1]])
        self.period_s = float(np.sum(self.durations))
        first = self.segments[0].flat(0.0).pos[0]
        for i, traj in enumerate(self.segments):
            for which, t in (("starts", 0.0), ("ends", float(self.spans[i]))):
                p = traj.flat(t).pos[0]
                if np.linalg.norm(p - first) > 1e-6:
                    raise ConfigError(
                        f"TrajectorySequence.segments[{i}] {which} at {p.round(6).tolist()} m, "
                        f"not at the first segment's start {first.round(6).tolist()} m: the "
                        "joins would jump"
                    )

    def __repr__(self) -> str:
        return f"TrajectorySequence(segments={self.segments!r}, spans={self.spans.tolist()})"

    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        phase = np.mod(t, self.period_s)
        index = np.clip(
            np.searchsorted(self.starts, phase, side="right") - 1, 0, len(self.segments) - 1
        )
        out = [np.zeros((t.size, 3)) for _ in range(5)]
        for i, traj in enumerate(self.segments):
            sel = np.flatnonzero(index == i)
            if sel.size == 0:
                continue
            tau = _rest_to_rest(
                phase[sel] - self.starts[i], np.full(sel.size, self.spans[i]), 1.0, self.ramp_s
            )
            w1, w2, w3, w4 = (c[:, None] for c in tau[1:])
            p = traj._translation(tau[0])
            out[0][sel] = p[0]
            out[1][sel] = p[1] * w1
            out[2][sel] = p[2] * w1**2 + p[1] * w2
            out[3][sel] = p[3] * w1**3 + 3 * p[2] * w1 * w2 + p[1] * w3
            out[4][sel] = (
                p[4] * w1**4 + 6 * p[3] * w1**2 * w2 + p[2] * (3 * w2**2 + 4 * w1 * w3) + p[1] * w4
            )
        return tuple(out)


_BUILT_IN: dict[str, type[Trajectory]] = {
    cls.name: cls for cls in (Hover, Line, Circle, Square, Lemniscate, TrajectorySequence)
}
_KINDS: dict[str, type[Trajectory]] = dict(_BUILT_IN)
#: Registry of the trajectory kinds by name (read-only; add one with :func:`register_trajectory`).
TRAJECTORIES: Mapping[str, type[Trajectory]] = MappingProxyType(_KINDS)


def register_trajectory(cls: type[Trajectory], replace: bool = False) -> type[Trajectory]:
    """Make ``cls`` a trajectory kind: ``[trajectory] kind = cls.name`` in a scenario file.

    Usable as a class decorator. The registry is this process's: :func:`run` and
    ``sweep(..., workers=0)`` see it, Dask workers and the command line (other processes)
    do not. The same definition registered again (a notebook cell run twice) replaces the
    earlier one; another class under a taken name needs ``replace``.

    Args:
        cls: A concrete :class:`Trajectory` subclass with its own ``name`` (a Python
            identifier); its constructor's keyword arguments are the ``[trajectory]`` table's
            other keys.
        replace: Take the name from another registered (not built-in) class.

    Raises:
        ConfigError: ``cls`` is not a concrete Trajectory subclass, has no name of its own,
            takes a built-in kind's name, or another class's without ``replace``.
    """
    if not (isinstance(cls, type) and issubclass(cls, Trajectory)) or inspect.isabstract(cls):
        raise ConfigError(
            f"register_trajectory needs a concrete subclass of Trajectory (implementing "
            f"_translation), got {cls!r}"
        )
    name = cls.__dict__.get("name")
    if not (isinstance(name, str) and name.isidentifier()):
        raise ConfigError(
            f"register_trajectory: {cls.__qualname__} needs its own class attribute "
            f"name = '...' (a Python identifier), got {name!r}"
        )
    if name in _BUILT_IN and _BUILT_IN[name] is not cls:
        raise ConfigError(
            f"register_trajectory: {name!r} is a built-in trajectory kind "
            f"({_BUILT_IN[name].__qualname__}); choose another name"
        )
    claim(_KINDS, name, cls, replace, "register_trajectory")
    return cls


def make_trajectory(name: str, **kwargs: Any) -> Trajectory:
    """Build a registered trajectory by name.

    Args:
        name: One of :data:`TRAJECTORIES` ("hover", "line", "circle", "square", "lemniscate",
            "sequence", and any added by :func:`register_trajectory`).
        **kwargs: Constructor arguments of that trajectory (SI units, see each class).

    Raises:
        ConfigError: For an unknown name or keyword argument, or an invalid value.
    """
    if not isinstance(name, str) or name not in TRAJECTORIES:  # a list or table: unhashable
        raise ConfigError(
            f"unknown trajectory {name!r}; valid names: {', '.join(sorted(TRAJECTORIES))} "
            "(and kinds registered in this process with register_trajectory)"
        )
    cls = TRAJECTORIES[name]
    traj = call_with_table(cls, kwargs, f"trajectory {name!r}")
    if cls is not _BUILT_IN.get(name):  # a user's class: evaluated once here, not mid-flight
        try:
            traj.flat(np.zeros(1))
        except Exception as err:
            raise ConfigError(
                f"trajectory {name!r}: flat(t = [0.0]) failed: {type(err).__name__}: {err}"
            ) from err
    return traj


# --------------------------------------------------------------------------------------------
# Differential flatness
# --------------------------------------------------------------------------------------------


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ni,ni->n", a, b)[:, None]


def _normalize_d2(
    w: np.ndarray, w1: np.ndarray, w2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """|w|, and w/|w| with its first two time derivatives, given w, ẇ, ẅ (each (n, 3))."""
    nrm = np.linalg.norm(w, axis=1, keepdims=True)
    u = w / nrm
    nrm1 = _dot(u, w1)
    u1 = (w1 - nrm1 * u) / nrm
    nrm2 = _dot(u1, w1) + _dot(u, w2)
    # From w = |w| u differentiated twice.
    u2 = (w2 - nrm2 * u - 2.0 * nrm1 * u1) / nrm
    return nrm, u, u1, u2


def _vee_skew(a: np.ndarray) -> np.ndarray:
    """Vee of the skew-symmetric part of each (3, 3) matrix, shape (n, 3)."""
    return 0.5 * np.stack(
        [a[:, 2, 1] - a[:, 1, 2], a[:, 0, 2] - a[:, 2, 0], a[:, 1, 0] - a[:, 0, 1]], axis=1
    )


def flatness_reference(
    flat: FlatOutput, params: CrazyflieParams = CRAZYFLIE
) -> tuple[np.ndarray, np.ndarray]:
    """Full-state reference and feed-forward motor thrusts of a flat output (closed form).

    Args:
        flat: Flat output at ``n`` times.
        params: Vehicle parameters (mass, inertia, gravity, mixing matrix).

    Returns:
        ``x_ref`` (n, 13) in the layout of :mod:`mpc_pinn.vehicle.state` (quaternion with
        w >= 0, body rates in the body frame, rad/s) and ``u_ff`` (n, 4), motor thrusts, N, such
        that the nominal dynamics at (x_ref, u_ff) reproduce the time derivative of x_ref.

    Raises:
        InputError: Where the attitude is undefined: zero commanded thrust (acceleration equal
            to −g e3) or the body z axis parallel to the yaw heading (x_c).
    """
    m, g = params.mass, params.gravity
    e3 = np.array([0.0, 0.0, 1.0])
    thrust_vec = m * (flat.acc + g * e3)
    thrust_vec1 = m * flat.jerk
    thrust_vec2 = m * flat.snap
    bad = np.linalg.norm(flat.acc + g * e3, axis=1) < _MIN_SPECIFIC_THRUST
    if np.any(bad):
        raise InputError(
            f"flat output needs zero thrust (acc = -g e3) at samples {np.flatnonzero(bad)[:5]}"
            "; attitude undefined"
        )
    thrust, zb, zb1, zb2 = _normalize_d2(thrust_vec, thrust_vec1, thrust_vec2)

    psi, psi1, psi2 = flat.yaw, flat.yaw_rate, flat.yaw_acc
    cos, sin, zero = np.cos(psi), np.sin(psi), np.zeros_like(psi)
    xc = np.stack([cos, sin, zero], axis=1)
    xc_perp = np.stack([-sin, cos, zero], axis=1)
    xc1 = psi1[:, None] * xc_perp
    xc2 = psi2[:, None] * xc_perp - (psi1**2)[:, None] * xc

    yw = np.cross(zb, xc)
    yw1 = np.cross(zb1, xc) + np.cross(zb, xc1)
    yw2 = np.cross(zb2, xc) + 2.0 * np.cross(zb1, xc1) + np.cross(zb, xc2)
    bad = np.linalg.norm(yw, axis=1) < _MIN_HEADING_SIN
    if np.any(bad):
        raise InputError(
            f"body z axis parallel to the yaw heading at samples {np.flatnonzero(bad)[:5]}; "
            "attitude undefined"
        )
    _, yb, yb1, yb2 = _normalize_d2(yw, yw1, yw2)

    xb = np.cross(yb, zb)
    xb1 = np.cross(yb1, zb) + np.cross(yb, zb1)
    xb2 = np.cross(yb2, zb) + 2.0 * np.cross(yb1, zb1) + np.cross(yb, zb2)

    rot = np.stack([xb, yb, zb], axis=2)
    rot1 = np.stack([xb1, yb1, zb1], axis=2)
    rot2 = np.stack([xb2, yb2, zb2], axis=2)
    rot_t = np.transpose(rot, (0, 2, 1))
    # Ṙ = R [ω]×; and d/dt(RᵀṘ) = ṘᵀṘ + RᵀR̈ with ṘᵀṘ symmetric, so [ω̇]× = skew(RᵀR̈).
    omega = _vee_skew(rot_t @ rot1)
    omega_dot = _vee_skew(rot_t @ rot2)

    inertia = np.asarray(params.inertia)
    torque = inertia * omega_dot + np.cross(omega, inertia * omega)
    wrench = np.column_stack([thrust[:, 0], torque])
    u_ff = np.linalg.solve(params.mixing_matrix, wrench.T).T

    x_ref = np.empty((flat.n, NX))
    x_ref[:, POS] = flat.pos
    x_ref[:, QUAT] = rotmat_to_quat(rot)
    x_ref[:, VEL] = flat.vel
    x_ref[:, OMEGA] = omega
    return x_ref, u_ff


def reference(
    traj: Trajectory, t: float | np.ndarray, params: CrazyflieParams = CRAZYFLIE
) -> tuple[np.ndarray, np.ndarray]:
    """``flatness_reference(traj.flat(t), params)``: x_ref (n, 13) and u_ff (n, 4, N) at t (s)."""
    return flatness_reference(traj.flat(t), params)
