"""Prediction models behind one small protocol, so one MPC code path serves every comparison.

A model predicts the next state over one control period and linearises that prediction along a
horizon: ``x_{k+1} ≈ A_k x_k + B_k u_k + c_k``. External accelerations (a disturbance estimate,
or the oracle's true unmodelled acceleration) enter affinely through :attr:`disturbance_matrix`
``E`` (nx × 3): ``x_{k+1} += E d``; the MPC adds it to ``c_k``. An angular acceleration (an
unmodelled torque: a motor losing thrust) enters the same way through a model's
``rate_disturbance_matrix`` (nx × 3, body rad/s²), where it has one (a model without it is
told none).

A model's state has ``nx`` entries: the 13 of the rigid body, or 17 for a model with motor
states (:class:`MotorStateModel`: the actual thrusts after the 13). Its input is always the
four commanded thrusts.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from mpc_pinn.control.jit import FastFunction, compile_function
from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.dynamics_casadi import Integrator, ca_plant, ca_rk4
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX

#: State dimension of a model with motor states: the 13 rigid-body states, then 4 thrusts.
NX_MOTOR = NX + NU


@runtime_checkable
class PredictionModel(Protocol):
    """What the MPC needs of a model of the vehicle."""

    #: Control period the model predicts over, s.
    dt: float
    #: State dimension: 13 (rigid body) or 17 (rigid body, then the four actual thrusts, N).
    nx: int

    @property
    def disturbance_matrix(self) -> np.ndarray:
        """E (nx, 3): effect on the next state of a constant external acceleration (m/s²)."""
        ...

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state (nx,) from state ``x`` (nx,) and commanded thrusts ``u`` (4,, N)."""
        ...

    def linearize(
        self, xs: np.ndarray, us: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Affine models along a horizon: xs (N,nx), us (N,4) -> A (N,nx,nx), B (N,nx,4), c (N,nx).

        ``c_k = step(x_k, u_k) − A_k x_k − B_k u_k``, so the affine model is exact at the
        linearisation points.
        """
        ...


class NominalModel:
    """The nominal dynamics f̄ discretised by ``integrator``, with exact CasADi Jacobians.

    Args:
        params: Vehicle parameters.
        dt: Control period, s.
        integrator: ``"plant"`` (the simulator's own semi-implicit Euler substeps: no
            discretisation gap to PyBullet, so drag and wind are the only model error) or
            ``"rk4"`` (one RK4 step: a visible gap to the plant per step on brisk states;
            ``mpc-pinn modelcheck`` measures both).
        substeps: Substeps of the ``"plant"`` integrator (physics rate / control rate).
        horizon: Length N the linearisation is compiled for (``Function.map``); other lengths
            are compiled on first use.
        jit: Compile the linearisation to machine code (see :mod:`mpc_pinn.control.jit`).
    """

    nx: int = NX

    def __init__(
        self,
        params: CrazyflieParams = CRAZYFLIE,
        dt: float = 1.0 / 48.0,
        integrator: str = Integrator.PLANT,
        substeps: int = 5,
        horizon: int = 20,
        jit: bool = True,
    ) -> None:
        if not dt > 0:
            raise ConfigError(f"NominalModel.dt must be > 0 s, got {dt!r}")
        try:
            self.integrator = Integrator(integrator)
        except ValueError:
            raise ConfigError(
                f"NominalModel.integrator must be one of {[i.value for i in Integrator]}, "
                f"got {integrator!r}"
            ) from None
        if self.integrator is Integrator.PLANT and substeps < 1:
            raise ConfigError(f"NominalModel.substeps must be >= 1, got {substeps!r}")
        self.params = params
        self.dt = dt
        self.substeps = substeps
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        d = ca.SX.sym("d", 3)
        r = ca.SX.sym("r", 3)
        xd = self._discrete(x, u, d, r)
        self._step = FastFunction(ca.Function("step", [x, u, d, r], [xd]))
        a_mat, b_mat = ca.jacobian(xd, x), ca.jacobian(xd, u)
        c_vec = xd - ca.mtimes(a_mat, x) - ca.mtimes(b_mat, u)
        zero = ca.DM.zeros(3)
        lin_out = ca.substitute([a_mat, b_mat, c_vec], [d, r], [zero, zero])
        lin = ca.Function("lin", [x, u], [ca.densify(e) for e in lin_out])
        self._lin1 = compile_function(lin, jit)
        self._lin_maps: dict[int, FastFunction] = {}
        self._zero3 = np.zeros(3)
        self._linearize_fn(horizon)
        # E is exactly constant: d enters the velocity update linearly and nothing else.
        e_fn = ca.Function("E", [x, u, d, r], [ca.jacobian(xd, d), ca.jacobian(xd, r)])
        at = (np.r_[0, 0, 1, 1, np.zeros(9)], params.hover_input(), zero, zero)
        self._dist, self._rate_dist = (np.asarray(e) for e in e_fn(*at))
        self._dist.setflags(write=False)
        # Not exactly constant (an angular acceleration turns the attitude, which the thrust
        # follows), so the MPC's stages take it at hover: the part that moves the rates.
        self._rate_dist.setflags(write=False)

    def _discrete(self, x: ca.SX, u: ca.SX, d: ca.SX, r: ca.SX) -> ca.SX:
        if self.integrator is Integrator.PLANT:
            return ca_plant(x, u, self.params, self.dt, self.substeps, accel=d, alpha=r)
        return ca_rk4(x, u, self.params, self.dt, accel=d, alpha=r)

    def _linearize_fn(self, n: int) -> FastFunction:
        if n not in self._lin_maps:
            self._lin_maps[n] = FastFunction(self._lin1.map(n))
        return self._lin_maps[n]

    @property
    def disturbance_matrix(self) -> np.ndarray:
        """E (13, 3): next-state change per m/s² of constant external acceleration."""
        return self._dist

    @property
    def rate_disturbance_matrix(self) -> np.ndarray:
        """E_α (13, 3): next-state change per rad/s² of angular acceleration (body), at hover."""
        return self._rate_dist

    def step(
        self,
        x: np.ndarray,
        u: np.ndarray,
        accel: np.ndarray | None = None,
        alpha: np.ndarray | None = None,
    ) -> np.ndarray:
        """Next state from ``x`` (13,), thrusts ``u`` (4,, N) and external accelerations.

        ``accel`` (world, m/s²) and ``alpha`` (body, rad/s²) held over the period.
        """
        d = self._zero3 if accel is None else accel
        r = self._zero3 if alpha is None else alpha
        return self._step(x, u, d, r)[0]

    def linearize(
        self, xs: np.ndarray, us: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact Jacobians of the discrete step at N points (see :class:`PredictionModel`)."""
        n = xs.shape[0]
        # (N, 13) in C order is CasADi's column-major (13, N); results come back column-major:
        # A as (13, 13 N) -> A[k] = block k transposed.
        a_flat, b_flat, c_flat = self._linearize_fn(n)(xs, us)
        a_np = a_flat.reshape(n, NX, NX).transpose(0, 2, 1)
        b_np = b_flat.reshape(n, NU, NX).transpose(0, 2, 1)
        return a_np, b_np, c_flat.reshape(n, NX)


class MotorStateModel:
    """A 13-state model with first-order motor lag: state z = (x, f), input the commanded thrusts.

    Over one control period with command u held (:class:`~mpc_pinn.vehicle.motors.MotorLag`)::

        x⁺ = base.step(x, f + β (u − f)),      f⁺ = f + α (u − f)

    so the rigid body feels the period's mean thrust, and the motors carry their end thrust to
    the next period. Linearised exactly by the chain rule from the base's (A, B, c) at the mean
    thrust f̄ = f + β (u − f)::

        A_z = [[A, (1 − β) B], [0, (1 − α) I]],   B_z = [[β B], [α I]],   c_z = (c, 0)

    With τ = 0 (α = β = 1) it predicts the base model's x⁺ from the command alone.

    A base model that takes context (``nu`` 8: a PINN with motor context) is given
    (f̄, f), the mean thrust and the motor thrusts at the period's start, and its B = [B₁ B₂]
    is chained the same way: A_z's thrust block (1 − β) B₁ + B₂, B_z = β B₁.

    Args:
        base: A 13-state model (``nx`` 13): :class:`NominalModel`, a PINN model, ...
        lag: The motor lag over one control period of the base model's ``dt``.
    """

    nx: int = NX_MOTOR

    def __init__(self, base: PredictionModel, lag: MotorLag) -> None:
        if getattr(base, "nx", None) != NX:
            raise ConfigError(
                f"MotorStateModel needs a base model with {NX} states, got nx = "
                f"{getattr(base, 'nx', None)!r} ({type(base).__name__})"
            )
        if abs(lag.dt - base.dt) > 1e-12:
            raise ConfigError(
                f"MotorStateModel: the motor lag is over {lag.dt!r} s, the base model predicts "
                f"over {base.dt!r} s"
            )
        self.base = base
        self.lag = lag
        self.dt = base.dt
        base_nu = getattr(base, "nu", NU)
        if base_nu not in (NU, 2 * NU):
            raise ConfigError(
                f"MotorStateModel: a base model takes the {NU} thrusts, or them and the {NU} "
                f"motor thrusts at the period's start; {type(base).__name__} takes {base_nu}"
            )
        self._context = base_nu == 2 * NU
        self._dist, self._rate_dist = np.zeros((NX_MOTOR, 3)), np.zeros((NX_MOTOR, 3))
        self._dist[:NX] = base.disturbance_matrix
        self._rate_dist[:NX] = rate_disturbance_matrix(base)
        self._dist.setflags(write=False)
        self._rate_dist.setflags(write=False)
        self._keep_end = (1.0 - lag.alpha) * np.eye(NU)  # ∂f⁺/∂f
        self._gain_end = lag.alpha * np.eye(NU)  # ∂f⁺/∂u

    def set_lag(self, lag: MotorLag) -> None:
        """Predict with the motor lag ``lag`` from now on (an identified constant)."""
        if abs(lag.dt - self.dt) > 1e-12:
            raise ConfigError(f"motor lag over {lag.dt!r} s for a model over {self.dt!r} s")
        self.lag = lag
        self._keep_end = (1.0 - lag.alpha) * np.eye(NU)
        self._gain_end = lag.alpha * np.eye(NU)

    @property
    def disturbance_matrix(self) -> np.ndarray:
        """E (17, 3): the base model's E; an acceleration does not move the motors."""
        return self._dist

    @property
    def rate_disturbance_matrix(self) -> np.ndarray:
        """E_α (17, 3): the base model's; an angular acceleration does not move the motors."""
        return self._rate_dist

    @property
    def jacobian_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """Where A (17, 17) and B (17, 4) can be nonzero: a thrust moves only its own motor."""
        a_mask = np.zeros((NX_MOTOR, NX_MOTOR), dtype=bool)
        a_mask[:NX] = True
        a_mask[NX:, NX:] = np.eye(NU, dtype=bool)
        b_mask = np.ones((NX_MOTOR, NU), dtype=bool)
        b_mask[NX:] = np.eye(NU, dtype=bool)
        return a_mask, b_mask

    def step(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next augmented state (17,) from z (17,) and commanded thrusts ``u`` (4,, N)."""
        z = np.asarray(z, dtype=float)
        u = np.asarray(u, dtype=float)
        f = z[NX:]
        out = np.empty(NX_MOTOR)
        out[:NX] = self.base.step(z[:NX], self.base_input(f, u))
        out[NX:] = self.lag.end(f, u)
        return out

    def linearize(
        self, zs: np.ndarray, us: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A (N,17,17), B (N,17,4), c (N,17) at zs (N,17), us (N,4); see the class docstring."""
        n = zs.shape[0]
        beta = self.lag.beta
        inputs = self.base_input(zs[:, NX:], us)
        a_x, b_x, c_x = self.base.linearize(np.ascontiguousarray(zs[:, :NX]), inputs)
        b_mean = b_x[:, :, :NU]
        a = np.zeros((n, NX_MOTOR, NX_MOTOR))
        a[:, :NX, :NX] = a_x
        a[:, :NX, NX:] = (1.0 - beta) * b_mean
        if self._context:
            a[:, :NX, NX:] += b_x[:, :, NU:]
        a[:, NX:, NX:] = self._keep_end
        b = np.empty((n, NX_MOTOR, NU))
        b[:, :NX] = beta * b_mean
        b[:, NX:] = self._gain_end
        c = np.zeros((n, NX_MOTOR))
        # The base's c_x = x⁺ − A x − B (its input) at the points; f⁺ is linear in (f, u): no
        # constant.
        c[:, :NX] = c_x
        return a, b, c

    def base_input(self, f: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The base model's input for motor thrusts ``f`` and commands ``u`` (..., 4), N.

        The period's mean thrust, then (a base with motor context) ``f`` itself.
        """
        mean = self.lag.mean(f, u)
        return np.concatenate((mean, f), axis=-1) if self._context else mean


def rate_disturbance_matrix(model: PredictionModel) -> np.ndarray:
    """``model``'s E_α (nx, 3), or zeros for a model that has none (told no torque)."""
    e = getattr(model, "rate_disturbance_matrix", None)
    return np.zeros((model.nx, 3)) if e is None else np.asarray(e)


def with_motor_states(model: PredictionModel, lag: MotorLag | None) -> PredictionModel:
    """``model`` with motor states if ``lag`` is active (τ > 0) and it has none yet."""
    if lag is None or not lag.active or model.nx != NX:
        return model
    return MotorStateModel(model, lag)


class MotorEstimate:
    """Open-loop estimate of the actual motor thrusts from the commands sent.

    The controller has no thrust measurement, so it runs the commands it sent through its own
    nominal lag: f̂ ← f̂ + α (u − f̂) per control period. It starts at the nominal hover thrust
    (the plant's motors start at the plant's own, which differs when the plant is heavier; the
    difference decays with the lag). An estimator with better knowledge may overwrite it
    (:meth:`set`).

    Args:
        lag: The controller's nominal motor lag over one control period.
        params: Vehicle parameters (the hover thrust the motors start at).
    """

    def __init__(self, lag: MotorLag, params: CrazyflieParams) -> None:
        self.lag = lag
        self._hover = params.hover_input()
        self.reset()

    def reset(self) -> None:
        """Back to the hover thrust on every motor."""
        self.thrust = self._hover.copy()
        self.thrust_at_step = self._hover.copy()

    def set(self, thrust: np.ndarray) -> None:
        """Overwrite the current estimate (N, (4,)), e.g. from an estimator."""
        thrust = np.asarray(thrust, dtype=float)
        if thrust.shape != (NU,) or not np.all(np.isfinite(thrust)):
            raise ConfigError(f"motor thrust estimate must be 4 finite values (N), got {thrust!r}")
        self.thrust = thrust.copy()

    def advance(self, u: np.ndarray) -> None:
        """The command ``u`` (N, (4,)) was sent for one period: remember the thrust at its start."""
        self.thrust_at_step = self.thrust
        self.thrust = self.lag.end(self.thrust, np.asarray(u, dtype=float))

    def advance_segments(self, segments: list[tuple[np.ndarray, MotorLag]]) -> None:
        """A period of several commands in turn (a told command delay), each over its lag."""
        self.thrust_at_step = f = self.thrust
        for u, lag in segments:
            f = lag.end(f, np.asarray(u, dtype=float))
        self.thrust = f

    def mean_last(self, u: np.ndarray) -> np.ndarray:
        """Mean thrust (N) over the last period under command ``u``, from its start thrust."""
        return self.lag.mean(self.thrust_at_step, np.asarray(u, dtype=float))
