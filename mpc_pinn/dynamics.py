"""Nominal quadrotor dynamics f̄(x, u), in CasADi and in batched torch, side by side.

Continuous model (state layout in :mod:`mpc_pinn.state`)::

    ṗ = v
    q̇ = ½ q ⊗ (0, ω)
    v̇ = R(q) (0, 0, T) / m − (0, 0, g)
    ω̇ = J⁻¹ (τ − ω × J ω),      (T, τ) = M F   (M: ``CrazyflieParams.mixing_matrix``)

Two discrete steps exist, each in both backends:

* ``rk4``: one classic RK4 step over the control period, quaternion renormalised after the
  step (without renormalisation |q| drifts by ~1e-4 per second at ~8 rad/s).
* ``plant``: what PyBullet does, ``n`` semi-implicit Euler substeps: velocities first from the
  current accelerations, then position from the new velocity and the attitude by the exact
  exponential map of the new body rate, q ← q ⊗ exp(ω h / 2). Five such substeps reproduce a
  PyBullet control step to ~1e-10 m.

Every function of one backend has its twin in the other; ``tests/test_dynamics.py`` holds values
and Jacobians equal. The torch forms broadcast over leading batch dimensions.
"""

from __future__ import annotations

from enum import StrEnum

import casadi as ca
import numpy as np
import torch

from mpc_pinn.errors import ConfigError
from mpc_pinn.params import CrazyflieParams
from mpc_pinn.state import NU, NX

#: Added under the square root of |ω h|² so that the exponential map's derivative stays finite
#: at ω = 0 (changes the value by < 1e-15).
_EXP_EPS = 1e-30


class Integrator(StrEnum):
    """Discretisation of the continuous dynamics over one control period."""

    RK4 = "rk4"
    """One RK4 step over the control period, quaternion renormalised."""
    PLANT = "plant"
    """The plant's own semi-implicit Euler substeps (matches PyBullet)."""


# --------------------------------------------------------------------------------------------
# CasADi form
# --------------------------------------------------------------------------------------------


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
    theta = ca.sqrt(ca.sumsqr(phi) + _EXP_EPS)
    # sin(θ/2)/θ by its Taylor series near zero, where the quotient loses precision.
    half_sinc = ca.if_else(theta < 1e-4, 0.5 - theta**2 / 48.0, ca.sin(theta / 2) / theta)
    return ca.vertcat(ca.cos(theta / 2), half_sinc * phi)


def ca_continuous(x: ca.SX, u: ca.SX, params: CrazyflieParams, accel: ca.SX | None = None) -> ca.SX:
    """Continuous dynamics ẋ = f̄(x, u) (+ external acceleration ``accel`` on v̇, m/s²)."""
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
    return ca.vertcat(v, q_dot, v_dot, w_dot)


def ca_rk4(
    x: ca.SX, u: ca.SX, params: CrazyflieParams, dt: float, accel: ca.SX | None = None
) -> ca.SX:
    """One RK4 step of length ``dt`` (s), quaternion renormalised; ``accel`` held (m/s²)."""
    k1 = ca_continuous(x, u, params, accel)
    k2 = ca_continuous(x + dt / 2 * k1, u, params, accel)
    k3 = ca_continuous(x + dt / 2 * k2, u, params, accel)
    k4 = ca_continuous(x + dt * k3, u, params, accel)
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
) -> ca.SX:
    """``substeps`` semi-implicit Euler steps of ``dt / substeps``, as PyBullet integrates.

    ``accel`` is an external acceleration (m/s², world) held over the step.
    """
    h = dt / substeps
    for _ in range(substeps):
        xd = ca_continuous(x, u, params, accel)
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


# --------------------------------------------------------------------------------------------
# Torch form (batched over leading dimensions)
# --------------------------------------------------------------------------------------------


def th_quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b of (w, x, y, z) quaternions, shape (..., 4)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def th_quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Body -> world rotation matrices of unit quaternions (w, x, y, z), shape (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def th_quat_exp(phi: torch.Tensor) -> torch.Tensor:
    """Unit quaternions of rotation vectors ``phi`` (rad), shape (..., 3) -> (..., 4)."""
    theta = torch.sqrt((phi * phi).sum(-1, keepdim=True) + _EXP_EPS)
    half_sinc = torch.where(theta < 1e-4, 0.5 - theta**2 / 48.0, torch.sin(theta / 2) / theta)
    return torch.cat((torch.cos(theta / 2), half_sinc * phi), dim=-1)


class TorchDynamics:
    """Batched torch twin of the CasADi dynamics for one parameter set.

    Constants are cached per (dtype, device) so a call does no host -> tensor conversion.
    """

    def __init__(self, params: CrazyflieParams) -> None:
        self.params = params
        self._cache: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}

    def _consts(self, ref: torch.Tensor) -> tuple[torch.Tensor, ...]:
        key = (ref.dtype, ref.device)
        if key not in self._cache:
            p = self.params
            mk = {"dtype": ref.dtype, "device": ref.device}
            self._cache[key] = (
                torch.tensor(p.mixing_matrix, **mk),
                torch.tensor(p.inertia, **mk),
                torch.tensor([0.0, 0.0, p.gravity], **mk),
            )
        return self._cache[key]

    def continuous(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """ẋ = f̄(x, u); x (..., 13), u (..., 4)."""
        mix, inertia, grav = self._consts(x)
        q, v, w = x[..., 3:7], x[..., 7:10], x[..., 10:13]
        wrench = u @ mix.T
        thrust, torque = wrench[..., 0:1], wrench[..., 1:4]
        q_dot = 0.5 * th_quat_mul(q, torch.cat((torch.zeros_like(w[..., :1]), w), dim=-1))
        rot_z = th_quat_to_rotmat(q)[..., :, 2]
        v_dot = rot_z * thrust / self.params.mass - grav
        w_dot = (torque - torch.linalg.cross(w, inertia * w)) / inertia
        return torch.cat((v, q_dot, v_dot, w_dot), dim=-1)

    def rk4(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """One RK4 step of length ``dt`` (s), quaternion renormalised."""
        k1 = self.continuous(x, u)
        k2 = self.continuous(x + dt / 2 * k1, u)
        k3 = self.continuous(x + dt / 2 * k2, u)
        k4 = self.continuous(x + dt * k3, u)
        xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q = xn[..., 3:7] / torch.linalg.vector_norm(xn[..., 3:7], dim=-1, keepdim=True)
        return torch.cat((xn[..., 0:3], q, xn[..., 7:13]), dim=-1)

    def plant(self, x: torch.Tensor, u: torch.Tensor, dt: float, substeps: int) -> torch.Tensor:
        """``substeps`` semi-implicit Euler steps, as PyBullet integrates (see module doc)."""
        h = dt / substeps
        for _ in range(substeps):
            xd = self.continuous(x, u)
            v = x[..., 7:10] + h * xd[..., 7:10]
            w = x[..., 10:13] + h * xd[..., 10:13]
            p = x[..., 0:3] + h * v
            q = th_quat_mul(x[..., 3:7], th_quat_exp(h * w))
            q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
            x = torch.cat((p, q, v, w), dim=-1)
        return x
