"""Tests of the analytic trajectories and the differential-flatness reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.vehicle.dynamics_casadi import casadi_function
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import OMEGA, POS, QUAT, VEL, quat_to_rotmat
from mpc_pinn.world.trajectories import (
    TRAJECTORIES,
    Circle,
    FlatOutput,
    Hover,
    Lemniscate,
    Line,
    Square,
    Trajectory,
    TrajectorySequence,
    flatness_reference,
    make_trajectory,
    reference,
)


class YawedCircle(Circle):
    """Fast circle (≈45° tilt) with an oscillating yaw, to exercise the yaw terms."""

    def _yaw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return 0.5 * np.sin(1.3 * t), 0.65 * np.cos(1.3 * t), -0.845 * np.sin(1.3 * t)


class SpinningHover(Hover):
    """Hover while yawing at a constant 0.3 rad/s."""

    def _yaw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return 0.3 * t, np.full_like(t, 0.3), np.zeros_like(t)


def _cases() -> dict[str, Trajectory]:
    return {
        "square": Square(),
        "lemniscate": Lemniscate(),
        "circle": Circle(),
        "line": Line(),
        "hover": Hover(),
        "triangle": Square(corners=((0, 0), (2, 0), (1, 1.5)), height=0.7, speed=0.8, ramp_s=0.6),
        "line_3d": Line(start=(0.2, -0.1, 0.5), end=(1.2, 1.9, 2.5), speed=1.0, ramp_s=0.5),
        "lemniscate_fast": Lemniscate(
            amplitude=(1.5, -0.8), height=2.0, period_s=4.0, center=(1, 2)
        ),
        "yawed_circle": YawedCircle(center=(0.5, 0.0, 1.5), radius=1.0, period_s=2.0),
        # Segments of 4 + 1 s and 10 + 1 s: the joins at 5, 16, 21 s sit on the grid below.
        "sequence": TrajectorySequence(
            segments=({"kind": "lemniscate", "period_s": 4.0}, {"kind": "square"}), ramp_s=1.0
        ),
    }


CASES = _cases()

# Dense grid plus the points where the square's and line's profile pieces meet (corners at
# multiples of 2.5 s, ramp ends 0.5 s either side of them), so stencils straddle every joint.
_JOINTS = np.concatenate(
    [
        np.arange(2.5, 21.0, 2.5),
        np.arange(0.5, 21.0, 2.5),
        np.arange(2.0, 21, 2.5),
        [1.0, 4.0, 5.0, 6.0, 15.0, 16.0, 20.0],  # the sequence's ramp ends and joins
    ]
)
TIMES = np.unique(np.concatenate([np.linspace(1e-3, 21.0, 2501), _JOINTS]))
DERIVS = ("pos", "vel", "acc", "jerk", "snap")


def _fd(fun, t: np.ndarray, h: float) -> np.ndarray:
    return (fun(t + h) - fun(t - h)) / (2.0 * h)


# --------------------------------------------------------------------------------------------
# Analytic derivatives
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("order", range(4))
def test_derivatives_match_finite_differences(case: str, order: int) -> None:
    traj = CASES[case]
    analytic = getattr(traj.flat(TIMES), DERIVS[order + 1])
    if order < 3:
        # Central difference, smooth third derivative: error ≈ h²/6·|f'''| ≈ 1e-10 relative.
        h, rtol = 1e-5, 1e-6
    else:
        # Crackle (d⁵p/dt⁵) jumps at ramp ends, so a stencil straddling one errs by
        # h/4·|Δcrackle| = h/4·2·840·V/r⁴ ≈ 8e-6 of the peak snap for the default square.
        h, rtol = 1e-6, 3e-5
    fd = _fd(lambda s: getattr(traj.flat(s), DERIVS[order]), TIMES, h)
    tol = rtol * (1.0 + np.abs(analytic).max())
    assert np.abs(fd - analytic).max() < tol


@pytest.mark.parametrize("case", list(CASES))
def test_yaw_derivatives_match_finite_differences(case: str) -> None:
    traj, h = CASES[case], 1e-5
    flat = traj.flat(TIMES)
    np.testing.assert_allclose(_fd(lambda s: traj.flat(s).yaw, TIMES, h), flat.yaw_rate, atol=1e-8)
    np.testing.assert_allclose(
        _fd(lambda s: traj.flat(s).yaw_rate, TIMES, h), flat.yaw_acc, atol=1e-8
    )


def test_shapes_and_scalar_time() -> None:
    flat = Square().flat(1.0)
    assert flat.n == 1 and flat.pos.shape == (1, 3) and flat.yaw.shape == (1,)
    flat = Lemniscate().flat(np.linspace(0, 1, 7))
    assert flat.snap.shape == (7, 3) and flat.yaw_acc.shape == (7,)
    assert np.all(flat.yaw == 0.0)


# --------------------------------------------------------------------------------------------
# Defaults and shapes of the paths
# --------------------------------------------------------------------------------------------


def test_square_defaults_corners_and_speeds() -> None:
    sq = Square()
    assert sq.period_s == pytest.approx(10.0)
    corners = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1], [0, 0, 1]], dtype=float)
    flat = sq.flat(np.array([0.0, 2.5, 5.0, 7.5, 10.0]))
    np.testing.assert_allclose(flat.pos, corners, atol=1e-12)
    np.testing.assert_allclose(flat.vel, 0.0, atol=1e-12)
    np.testing.assert_allclose(flat.acc, 0.0, atol=1e-9)
    mid = sq.flat(np.array([1.25, 3.75, 6.25, 8.75]))
    expected_vel = 0.5 * np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], dtype=float)
    np.testing.assert_allclose(mid.vel, expected_vel, atol=1e-12)
    np.testing.assert_allclose(mid.pos, [[0.5, 0, 1], [1, 0.5, 1], [0.5, 1, 1], [0, 0.5, 1]])


def test_square_profile_ramps_cruise_and_stays_on_the_square() -> None:
    sq = Square()
    t = np.linspace(0.0, 20.0, 4001)
    flat = sq.flat(t)
    speed = np.linalg.norm(flat.vel, axis=1)
    phase = np.mod(t, 2.5)
    cruise = (phase >= 0.5) & (phase <= 2.0)
    np.testing.assert_allclose(speed[cruise], 0.5, rtol=1e-12)
    assert np.all(speed[~cruise] < 0.5)
    # Ramp-up speed is 0.5·S(τ/0.5), which is monotone.
    up = phase < 0.5
    np.testing.assert_allclose(speed[up], 0.5 * _septic(phase[up] / 0.5), atol=1e-12)
    x, y = flat.pos[:, 0], flat.pos[:, 1]
    on_edge = np.minimum.reduce([np.abs(x), np.abs(x - 1), np.abs(y), np.abs(y - 1)])
    assert on_edge.max() < 1e-12
    assert x.min() > -1e-12 and x.max() < 1 + 1e-12 and y.min() > -1e-12 and y.max() < 1 + 1e-12
    np.testing.assert_allclose(flat.pos[:, 2], 1.0)
    # Periodic: one period later everything repeats.
    later = sq.flat(t + 10.0)
    np.testing.assert_allclose(later.pos, flat.pos, atol=1e-12)
    np.testing.assert_allclose(later.snap, flat.snap, atol=1e-8)


def _septic(s: np.ndarray) -> np.ndarray:
    return 35 * s**4 - 84 * s**5 + 70 * s**6 - 20 * s**7


def test_polygon_side_durations() -> None:
    tri = CASES["triangle"]
    lengths = np.array([2.0, math.hypot(1, 1.5), math.hypot(1, 1.5)])
    assert tri.period_s == pytest.approx(np.sum(lengths / 0.8 + 0.6))
    ends = np.cumsum(lengths / 0.8 + 0.6)
    flat = tri.flat(np.concatenate([[0.0], ends]))
    np.testing.assert_allclose(flat.pos, [[0, 0, 0.7], [2, 0, 0.7], [1, 1.5, 0.7], [0, 0, 0.7]])
    np.testing.assert_allclose(flat.vel, 0.0, atol=1e-12)


def test_lemniscate_defaults() -> None:
    t = np.linspace(0.0, 20.0, 401)
    flat = Lemniscate().flat(t)
    np.testing.assert_allclose(flat.pos[:, 0], np.sin(2 * np.pi * t / 10), atol=1e-12)
    np.testing.assert_allclose(flat.pos[:, 1], 0.5 * np.sin(4 * np.pi * t / 10), atol=1e-12)
    np.testing.assert_allclose(flat.pos[:, 2], 1.0)
    assert Lemniscate().period_s == 10.0


def test_circle_defaults() -> None:
    t = np.linspace(0.0, 20.0, 401)
    flat = Circle().flat(t)
    np.testing.assert_allclose(flat.pos[0], [1.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(flat.vel[0], [0.0, 2 * np.pi / 10, 0.0], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(flat.pos[:, :2], axis=1), 1.0)
    np.testing.assert_allclose(flat.pos[:, 2], 1.0)
    np.testing.assert_allclose(flat.pos[:, 0], np.cos(2 * np.pi * t / 10), atol=1e-12)
    assert Circle().period_s == 10.0


def test_line_rest_to_rest_then_hold() -> None:
    line = Line(start=(0, 0, 1), end=(0, 2, 1), speed=0.5, ramp_s=0.5)
    assert line.duration_s == pytest.approx(4.5) and line.period_s is None
    flat = line.flat(np.array([0.0, 2.25, 4.5, 6.0, 100.0]))
    np.testing.assert_allclose(flat.pos, [[0, 0, 1], [0, 1, 1], [0, 2, 1], [0, 2, 1], [0, 2, 1]])
    np.testing.assert_allclose(flat.vel[[0, 2, 3, 4]], 0.0, atol=1e-12)
    np.testing.assert_allclose(flat.vel[1], [0, 0.5, 0])


def test_hover_is_constant() -> None:
    flat = Hover((0.3, -0.2, 1.4)).flat(np.linspace(0, 5, 11))
    np.testing.assert_allclose(flat.pos, np.tile([0.3, -0.2, 1.4], (11, 1)))
    for name in DERIVS[1:]:
        assert np.all(getattr(flat, name) == 0.0)


# --------------------------------------------------------------------------------------------
# Differential flatness
# --------------------------------------------------------------------------------------------

_F = casadi_function(CRAZYFLIE)
FLAT_TIMES = np.unique(np.concatenate([np.linspace(1e-3, 12.0, 601), _JOINTS[_JOINTS < 12]]))


@pytest.mark.parametrize("case", list(CASES))
def test_nominal_dynamics_reproduce_reference_derivative(case: str) -> None:
    traj = CASES[case]
    x_ref, u_ff = reference(traj, FLAT_TIMES)
    xdot = np.asarray(_F.map(FLAT_TIMES.size)(x_ref.T, u_ff.T)).T
    h = 1e-6
    fd = _fd(lambda s: reference(traj, s)[0], FLAT_TIMES, h)
    # p, q, v: smooth third derivatives, error ≈ h²/6·|f'''| plus roundoff ≈ eps/h ≈ 1e-10.
    # ω: crackle jumps at ramp ends, so h/4·|Δω̈| ≈ 1e-5 of the peak ω̇ when a stencil straddles.
    for rows, rtol in ((POS, 1e-6), (QUAT, 1e-6), (VEL, 1e-6), (OMEGA, 2e-5)):
        tol = rtol * (1.0 + np.abs(xdot[:, rows]).max())
        assert np.abs(fd[:, rows] - xdot[:, rows]).max() < tol, rows


@pytest.mark.parametrize("case", list(CASES))
def test_body_rates_match_rotation_finite_differences(case: str) -> None:
    traj, h = CASES[case], 1e-6
    x_ref, _ = reference(traj, FLAT_TIMES)
    rot = quat_to_rotmat(x_ref[:, QUAT])
    rot_dot = _fd(lambda s: quat_to_rotmat(reference(traj, s)[0][:, QUAT]), FLAT_TIMES, h)
    skew = np.transpose(rot, (0, 2, 1)) @ rot_dot
    omega_fd = np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=1)
    tol = 1e-6 * (1.0 + np.abs(x_ref[:, OMEGA]).max())
    assert np.abs(omega_fd - x_ref[:, OMEGA]).max() < tol


def test_hover_reference_is_hover_thrust_and_identity() -> None:
    x_ref, u_ff = reference(Hover((1.0, 2.0, 3.0)), np.linspace(0, 3, 5))
    np.testing.assert_allclose(u_ff, CRAZYFLIE.hover_thrust, rtol=1e-12)
    np.testing.assert_allclose(x_ref[:, QUAT], np.tile([1.0, 0, 0, 0], (5, 1)), atol=1e-15)
    np.testing.assert_allclose(x_ref[:, POS], np.tile([1.0, 2.0, 3.0], (5, 1)))
    np.testing.assert_allclose(x_ref[:, VEL], 0.0)
    np.testing.assert_allclose(x_ref[:, OMEGA], 0.0, atol=1e-15)


def test_spinning_hover_yaw_rate_is_body_z_rate() -> None:
    t = np.linspace(0, 3, 7)
    x_ref, u_ff = reference(SpinningHover(), t)
    np.testing.assert_allclose(x_ref[:, OMEGA], np.tile([0, 0, 0.3], (7, 1)), atol=1e-14)
    quat = np.column_stack([np.cos(0.15 * t), 0 * t, 0 * t, np.sin(0.15 * t)])
    np.testing.assert_allclose(x_ref[:, QUAT], quat, atol=1e-14)
    # ω along a principal axis, constant: no torque, so still the hover thrusts.
    np.testing.assert_allclose(u_ff, CRAZYFLIE.hover_thrust, rtol=1e-10)


def test_tilt_and_thrust_of_the_fast_circle() -> None:
    traj = CASES["yawed_circle"]
    t = np.linspace(0.1, 2.0, 9)
    x_ref, u_ff = reference(traj, t)
    acc = traj.flat(t).acc
    z_b = quat_to_rotmat(x_ref[:, QUAT])[:, :, 2]
    specific = acc + [0, 0, CRAZYFLIE.gravity]
    np.testing.assert_allclose(
        z_b, specific / np.linalg.norm(specific, axis=1, keepdims=True), atol=1e-12
    )
    np.testing.assert_allclose(
        u_ff.sum(axis=1), CRAZYFLIE.mass * np.linalg.norm(specific, axis=1), rtol=1e-12
    )
    # Heading: body y is orthogonal to x_c = (cos ψ, sin ψ, 0), and body x leans towards x_c.
    rot = quat_to_rotmat(x_ref[:, QUAT])
    yaw = traj.flat(t).yaw
    x_c = np.column_stack([np.cos(yaw), np.sin(yaw), 0 * yaw])
    np.testing.assert_allclose(np.einsum("ni,ni->n", rot[:, :, 1], x_c), 0.0, atol=1e-12)
    assert np.all(np.einsum("ni,ni->n", rot[:, :, 0], x_c) > 0.5)


def test_free_fall_flat_output_is_rejected() -> None:
    flat = Hover().flat(np.array([0.0, 1.0]))
    falling = FlatOutput(
        flat.pos, flat.vel, np.tile([0, 0, -CRAZYFLIE.gravity], (2, 1)), flat.jerk, flat.snap,
        flat.yaw, flat.yaw_rate, flat.yaw_acc,
    )  # fmt: skip
    with pytest.raises(InputError, match="zero thrust"):
        flatness_reference(falling)


def test_flat_output_shape_mismatch_is_rejected() -> None:
    flat = Hover().flat(np.array([0.0, 1.0]))
    with pytest.raises(InputError, match=r"FlatOutput\.vel"):
        FlatOutput(
            flat.pos, flat.vel[:1], flat.acc, flat.jerk, flat.snap,
            flat.yaw, flat.yaw_rate, flat.yaw_acc,
        )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Factory and bad inputs
# --------------------------------------------------------------------------------------------


def test_registry_and_factory() -> None:
    assert set(TRAJECTORIES) == {"hover", "line", "circle", "square", "lemniscate", "sequence"}
    for name, cls in TRAJECTORIES.items():
        traj = make_trajectory(name)
        assert type(traj) is cls and traj.name == name
    sq = make_trajectory("square", corners=[[0, 0], [2, 0], [2, 2], [0, 2]], speed=1.0)
    assert sq.period_s == pytest.approx(4 * (2.0 + 0.5))
    assert make_trajectory("line").period_s is None
    assert make_trajectory("circle", period_s=7.0).period_s == 7.0


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: Square(speed=-0.5), "Square.speed"),
        (lambda: Line(speed=-1.0), "Line.speed"),
        (lambda: Square(ramp_s=0.0), "Square.ramp_s"),
        (lambda: Circle(period_s=0.0), "Circle.period_s"),
        (lambda: Lemniscate(period_s=0.0), "Lemniscate.period_s"),
        (lambda: Circle(radius=-1.0), "Circle.radius"),
        (lambda: Square(corners=((0, 0), (1, 0))), "at least 3 corners"),
        (lambda: Square(corners=((0, 0), (1, 0), (1, float("nan")))), r"Square.corners\[2\]"),
        (lambda: Square(corners=((0, 0), (1, 0), (1, 0.1))), "Square side 1 -> 2"),
        (lambda: Line(start=(0, 0, 1), end=(0, 0, 1)), "Line from start to end"),
        (lambda: Hover(position=(0, 1)), "Hover.position"),
        (lambda: make_trajectory("spiral"), "'spiral'.*circle, hover, lemniscate, line, seq"),
        (lambda: TrajectorySequence(segments=()), "non-empty"),
        (lambda: TrajectorySequence(segments=[{"kind": "line"}]), "not periodic"),
        (lambda: TrajectorySequence(segments=[{"kind": "square", "laps": 0.5}]), "laps"),
        (
            lambda: TrajectorySequence(
                segments=[{"kind": "square"}, {"kind": "lemniscate", "center": (1, 0)}]
            ),
            r"segments\[1\] starts at",
        ),
        (lambda: TrajectorySequence(segments=[{"kind": "circle", "radius": -1}]), r"\[0\]"),
        (lambda: make_trajectory("square", sped=0.5), "'sped'"),
        (lambda: make_trajectory("circle", speed=1.0), "'speed'"),
    ],
)
def test_bad_configuration_raises_config_error(build, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build()


@pytest.mark.parametrize("t", [-0.1, float("nan"), np.array([0.0, -1.0])])
def test_bad_times_raise_input_error(t) -> None:
    with pytest.raises(InputError, match="times"):
        Square().flat(t)


def test_sequence_rests_at_every_join_and_flies_each_segment() -> None:
    seq = TrajectorySequence(segments=({"kind": "lemniscate"}, {"kind": "square", "laps": 2}))
    assert seq.period_s == pytest.approx(11.0 + 21.0)
    joins = np.array([0.0, 11.0, 32.0, 43.0])
    flat = seq.flat(joins)
    np.testing.assert_allclose(flat.vel, 0.0, atol=1e-12)
    np.testing.assert_allclose(flat.acc, 0.0, atol=1e-12)
    np.testing.assert_allclose(flat.pos, np.tile([0.0, 0.0, 1.0], (4, 1)), atol=1e-12)
    # Past the ramp the segment runs at its own speed: the square's cruise is 0.5 m/s.
    cruise = seq.flat(np.linspace(12.2, 12.9, 8))
    np.testing.assert_allclose(np.linalg.norm(cruise.vel, axis=1), 0.5, rtol=1e-9)
