"""Nominal quadrotor dynamics f̄(x, u) in CasADi: the form the MPC linearises and compiles.

Continuous model (state layout in :mod:`mpc_pinn.vehicle.state`)::

    ṗ = v
    q̇ = ½ q ⊗ (0, ω)
    v̇ = R(q) (0, 0, T) / m − (0, 0, g)
    ω̇ = J⁻¹ (τ − ω × J ω),      (T, τ) = M F   (M: ``CrazyflieParams.mixing_matrix``)

Two discrete steps exist:

* ``rk4``: one classic RK4 step over the control period, quaternion renormalised after the
  step (without renormalisation |q| drifts over a long brisk flight).
* ``plant``: what PyBullet does, ``n`` semi-implicit Euler substeps: velocities first from the
  current accelerations, then position from the new velocity and the attitude by the exact
  exponential map of the new body rate, q ← q ⊗ exp(ω h / 2). ``mpc-pinn modelcheck`` prints
  how closely this reproduces a PyBullet control step.

The batched torch twin of every function here is in :mod:`mpc_pinn.vehicle.dynamics_torch`;
``tests/test_dynamics.py`` holds values and Jacobians of the two equal.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from mpc_pinn.errors import ConfigError
from mpc_pinn.tables import Word
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import EXP_EPS, NU, NX


class Integrator(Word):
    """Discretisation of the continuous dynamics over one control period."""

    RK4 = "rk4"
    """One RK4 step over the control period, quaternion renormalised."""
    PLANT = "plant"
    """The plant's own semi-implicit Euler substeps (matches PyBullet)."""


def ca_quat_mul(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product a ⊗ b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return ca.vertcat(
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def ca_quat_to_rotmat(q: ca.SX) -> ca.SX:
    """Body -> world rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def ca_quat_exp(phi: ca.SX) -> ca.SX:
    """Unit quaternion of the rotation vector ``phi`` (rad): (cos(|φ|/2), sin(|φ|/2) φ/|φ|)."""
    theta = ca.sqrt(ca.sumsqr(phi) + EXP_EPS)
    # sin(θ/2)/θ by its Taylor series near zero, where the quotient loses precision.
    half_sinc = ca.if_else(theta < 1e-4, 0.5 - theta**2 / 48.0, ca.sin(theta / 2) / theta)
    return ca.vertcat(ca.cos(theta / 2), half_sinc * phi)


def ca_continuous(
    x: ca.SX,
    u: ca.SX,
    params: CrazyflieParams,
    accel: ca.SX | None = None,
    alpha: ca.SX | None = None,
) -> ca.SX:
    """Continuous dynamics ẋ = f̄(x, u).

    Plus an external acceleration ``accel`` on v̇ (world, m/s²) and an angular one ``alpha`` on
    ω̇ (body, rad/s²: an unmodelled torque over the inertia).
    """
    q, v, w = x[3:7], x[7:10], x[10:13]
    wrench = ca.mtimes(ca.DM(params.mixing_matrix), u)
    thrust, torque = wrench[0], wrench[1:4]
    jm = ca.DM(params.inertia_matrix)
    jinv = ca.DM(np.linalg.inv(params.inertia_matrix))
    q_dot = 0.5 * ca_quat_mul(q, ca.vertcat(0, w))
    v_dot = ca.mtimes(ca_quat_to_rotmat(q), ca.vertcat(0, 0, thrust)) / params.mass - ca.DM(
        [0, 0, params.gravity]
    )
    w_dot = ca.mtimes(jinv, torque - ca.cross(w, ca.mtimes(jm, w)))
    if accel is not None:
        v_dot = v_dot + accel
    if alpha is not None:
        w_dot = w_dot + alpha
    return ca.vertcat(v, q_dot, v_dot, w_dot)


def ca_rk4(
    x: ca.SX,
    u: ca.SX,
    params: CrazyflieParams,
    dt: float,
    accel: ca.SX | None = None,
    alpha: ca.SX | None = None,
) -> ca.SX:
    """One RK4 step of length ``dt`` (s), quaternion renormalised; ``accel``, ``alpha`` held."""
    k1 = ca_continuous(x, u, params, accel, alpha)
    k2 = ca_continuous(x + dt / 2 * k1, u, params, accel, alpha)
    k3 = ca_continuous(x + dt / 2 * k2, u, params, accel, alpha)
    k4 = ca_continuous(x + dt * k3, u, params, accel, alpha)
    xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    q = xn[3:7] / ca.norm_2(xn[3:7])
    return ca.vertcat(xn[0:3], q, xn[7:13])


def ca_plant(
    x: ca.SX,
    u: ca.SX,
    params: CrazyflieParams,
    dt: float,
    substeps: int,
    accel: ca.SX | None = None,
    alpha: ca.SX | None = None,
) -> ca.SX:
    """``substeps`` semi-implicit Euler steps of ``dt / substeps``, as PyBullet integrates.

    ``accel`` (m/s², world) and ``alpha`` (rad/s², body) are external accelerations held
    over the step.
    """
    h = dt / substeps
    for _ in range(substeps):
        xd = ca_continuous(x, u, params, accel, alpha)
        v = x[7:10] + h * xd[7:10]
        w = x[10:13] + h * xd[10:13]
        p = x[0:3] + h * v
        q = ca_quat_mul(x[3:7], ca_quat_exp(h * w))
        q = q / ca.norm_2(q)
        x = ca.vertcat(p, q, v, w)
    return x


def casadi_function(
    params: CrazyflieParams,
    kind: str = "continuous",
    dt: float | None = None,
    substeps: int = 1,
) -> ca.Function:
    """A CasADi ``Function`` ``(x[13], u[4]) -> y[13]`` on SX.

    Args:
        params: Vehicle parameters.
        kind: ``"continuous"`` (y = ẋ), ``"rk4"`` or ``"plant"`` (y = next state).
        dt: Step length for the discrete kinds, s.
        substeps: Number of semi-implicit Euler substeps of the ``"plant"`` kind.

    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    if kind == "continuous":
        y = ca_continuous(x, u, params)
    else:
        if dt is None or not dt > 0:
            raise ConfigError(f"discrete dynamics need a step dt > 0 s, got {dt!r}")
        if kind == Integrator.RK4:
            y = ca_rk4(x, u, params, dt)
        elif kind == Integrator.PLANT:
            if substeps < 1:
                raise ConfigError(f"substeps must be >= 1, got {substeps!r}")
            y = ca_plant(x, u, params, dt, substeps)
        else:
            raise ConfigError(f"unknown dynamics kind {kind!r}; use continuous, rk4 or plant")
    return ca.Function(f"f_{kind}", [x, u], [y], ["x", "u"], ["y"])
