"""The state and input layout, written once.

State ``x`` (13): position p (world, m), unit quaternion q = (w, x, y, z) scalar-first mapping
body to world, velocity v (world, m/s), body rates ω (body frame, rad/s).
Input ``u`` (4): motor thrusts F0..F3, N (motor order in :mod:`mpc_pinn.vehicle.params`).

Numpy rotation helpers here use SciPy with ``scalar_first=True``; the CasADi and torch forms
live in :mod:`mpc_pinn.vehicle.dynamics_casadi` and :mod:`mpc_pinn.vehicle.dynamics_torch`; a
test holds all three equal.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from mpc_pinn.errors import InputError

NX = 13
NU = 4
POS = slice(0, 3)
QUAT = slice(3, 7)
VEL = slice(7, 10)
OMEGA = slice(10, 13)
#: Added under the square root of |ω h|² in the quaternion exponential map (CasADi and torch
#: forms alike) so that its derivative stays finite at ω = 0 (changes the value by < 1e-15).
EXP_EPS = 1e-30
STATE_NAMES = (
    "px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz",
)  # fmt: skip


def make_state(
    pos: np.ndarray | None = None,
    quat: np.ndarray | None = None,
    vel: np.ndarray | None = None,
    omega: np.ndarray | None = None,
) -> np.ndarray:
    """Assemble a 13-state; missing parts default to zero (identity attitude).

    Args:
        pos: Position, world frame, m.
        quat: Unit quaternion (w, x, y, z), body -> world.
        vel: Velocity, world frame, m/s.
        omega: Body rates, body frame, rad/s.

    """
    x = np.zeros(NX)
    x[3] = 1.0
    for part, value in ((POS, pos), (QUAT, quat), (VEL, vel), (OMEGA, omega)):
        if value is not None:
            x[part] = value
    return x


def check_state(x: np.ndarray, name: str = "state") -> np.ndarray:
    """Return ``x`` as a float (13,) array, or raise :class:`InputError` naming the problem."""
    arr = np.asarray(x, dtype=float)
    if arr.shape != (NX,):
        raise InputError(f"{name} must have shape ({NX},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = [STATE_NAMES[i] for i in np.flatnonzero(~np.isfinite(arr))]
        raise InputError(f"{name} has non-finite entries: {', '.join(bad)}")
    qn = np.linalg.norm(arr[QUAT])
    if abs(qn - 1.0) > 1e-6:
        raise InputError(f"{name} quaternion must have unit norm, got |q| = {qn:.9g}")
    return arr


def check_input(u: np.ndarray, name: str = "thrust command") -> np.ndarray:
    """Return ``u`` as a float (4,) array, or raise :class:`InputError` naming the problem."""
    arr = np.asarray(u, dtype=float)
    if arr.shape != (NU,):
        raise InputError(
            f"{name} must have shape ({NU},) (one thrust per motor, N), got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} has non-finite entries: {arr.tolist()}")
    return arr


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix(es) body -> world from quaternion(s) (w, x, y, z), shape (..., 3, 3).

    The quaternion is normalised first (as scipy's ``Rotation`` does; a test holds them
    equal). Written out because the simulator calls it twice per physics substep, and for one
    quaternion the written-out form is many times faster than going through ``Rotation``.
    """
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):
        w, x, y, z = q.tolist()
    else:
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / (w * w + x * x + y * y + z * z)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    rows = (
        (1.0 - yy - zz, xy - wz, xz + wy),
        (xy + wz, 1.0 - xx - zz, yz - wx),
        (xz - wy, yz + wx, 1.0 - xx - yy),
    )
    if q.shape == (4,):
        return np.array(rows)
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of two (w, x, y, z) quaternions, shape (4,).

    Written out, like the rest of these one-quaternion helpers: the sensor and the estimator
    call them every physics step, where ``Rotation`` costs some 0.2 ms a call.
    """
    aw, ax, ay, az = a.tolist()
    bw, bx, by, bz = b.tolist()
    return np.array(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        )
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), shape (4,)."""
    return q * np.array((1.0, -1.0, -1.0, -1.0))


def quat_exp(phi: np.ndarray) -> np.ndarray:
    """Unit quaternion of the rotation vector ``phi`` (rad), shape (4,)."""
    x, y, z = phi.tolist()
    theta = math.sqrt(x * x + y * y + z * z)
    # sin(θ/2)/θ by its series near zero, where the quotient loses precision.
    s = 0.5 - theta * theta / 48.0 if theta < 1e-4 else math.sin(theta / 2.0) / theta
    return np.array((math.cos(theta / 2.0), s * x, s * y, s * z))


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of the unit quaternion ``q``, the shorter way round, shape (3,)."""
    w, x, y, z = q.tolist()
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 * math.atan2(n, w) / n if n > 1e-12 else 2.0 / max(w, 1e-12)
    return np.array((scale * x, scale * y, scale * z))


def rotmat_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (w, x, y, z) with w >= 0 from rotation matrix(es), shape (..., 4)."""
    q = Rotation.from_matrix(np.asarray(rot, dtype=float)).as_quat(scalar_first=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def tilt_angle(q: np.ndarray) -> np.ndarray:
    """Angle between body z and world z, rad, from quaternion(s) (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    # R[2, 2] = 1 - 2 (x² + y²) for a unit quaternion.
    r22 = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    return np.arccos(np.clip(r22, -1.0, 1.0))
