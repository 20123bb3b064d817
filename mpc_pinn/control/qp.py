"""Linear time-varying MPC: a QP built once by CasADi, solved by OSQP with warm start.

Each control step the prediction model is linearised along the previous plan shifted by one
step (real-time iteration: one QP per step), and only the QP's numbers change; its sparsity
pattern is fixed when it is built.

Decision variables, stage-interleaved: z = (x_0, u_0, x_1, u_1, …, x_{N−1}, u_{N−1}, x_N).
Cost (states k = 1..N, the last scaled by ``terminal_scale``; inputs k = 0..N−1)::

    Σ ‖p_k − p_ref‖²_Qp + ‖v_k − v_ref‖²_Qv + ‖vec(q_ref* ⊗ q_k)‖²_Qq + ‖ω_k − ω_ref‖²_Qω
      + ‖u_k − u_ff,k‖²_R + ‖u_k − u_{k−1}‖²_Rd          (u_{−1}: the last command sent)

vec(q_ref* ⊗ q) is the vector part of the attitude error quaternion (sin(θ/2) times the axis): it
is linear in q, so the attitude cost is exactly quadratic, whichever sign q has.
Constraints: x_0 = measured state, x_{k+1} = A_k x_k + B_k u_k + c_k, 0 <= u_k <= F_max, and
optionally p_z >= floor on x_1..x_N.

The state has the prediction model's ``nx`` entries: 13, or 17 with motor states (the actual
thrusts after the 13, x_0 then holds the controller's estimate of them). The cost is on the
first 13 only, against a 13-state reference; u_k are the commanded thrusts either way.

Solver choice: OSQP called directly, with ``update`` of the numbers and a warm start, against
CasADi's ``conic("osqp")`` interface, which sets the solver up again at every call. Both take
the numbers from the same CasADi function and reach the same first inputs to within the solver
tolerances. Direct OSQP is used: it does not set the solver up at every step, so it is faster,
and its warm start survives between steps. ``mpc-pinn bench`` measures both on closed-loop QPs
(solve-time percentiles and the largest difference of the first inputs).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from mpc_pinn.control.jit import FastFunction
from mpc_pinn.errors import ConfigError
from mpc_pinn.tables import check_enums
from mpc_pinn.vehicle.dynamics_casadi import Integrator, ca_quat_mul
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
_INF = 1e20
#: Largest cost weight taken: beyond it the QP's Hessian overflows OSQP's setup.
MAX_WEIGHT = 1e12
#: Most model substeps per control step taken (the plant takes 5).
MAX_MODEL_SUBSTEPS = 50


@dataclass(frozen=True)
class MPCWeights:
    """Cost weights of the MPC (diagonal).

    Attributes:
        pos: Position error, per axis, 1/m².
        vel: Velocity error, per axis, 1/(m/s)².
        att: Vector part of the attitude error quaternion (≈ half the angle), per body axis, -.
        rate: Body-rate error, per axis, 1/(rad/s)².
        thrust: Deviation of each motor's thrust from the feed-forward thrust, 1/N².
        thrust_rate: Change of each motor's thrust between consecutive steps, 1/N².
        terminal_scale: Factor on the state weights at the last stage, -.
    """

    pos: Vec3 = (400.0, 400.0, 600.0)
    vel: Vec3 = (20.0, 20.0, 30.0)
    att: Vec3 = (20.0, 20.0, 10.0)
    rate: Vec3 = (0.05, 0.05, 0.05)
    thrust: float = 2.0e3
    thrust_rate: float = 1.0e3
    terminal_scale: float = 5.0

    def __post_init__(self) -> None:
        for name in ("pos", "vel", "att", "rate"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) and v >= 0 for v in value):
                raise ConfigError(
                    f"MPCWeights.{name} must be three finite values >= 0, got {value}"
                )
        for name in ("pos", "vel", "att", "rate", "thrust", "thrust_rate", "terminal_scale"):
            value = getattr(self, name)
            if (max(value) if isinstance(value, tuple) else value) > MAX_WEIGHT:
                raise ConfigError(
                    f"MPCWeights.{name} must be at most {MAX_WEIGHT:g}, got {value} (a weight "
                    "that large overflows the QP's numbers)"
                )
        if not (math.isfinite(self.thrust) and self.thrust > 0):
            raise ConfigError(
                f"MPCWeights.thrust must be > 0 (keeps the QP strictly convex), got {self.thrust}"
            )
        for name in ("thrust_rate", "terminal_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"MPCWeights.{name} must be finite and >= 0, got {value}")


@dataclass(frozen=True)
class OSQPSettings:
    """OSQP settings used by the MPC (see OSQP's documentation for each).

    Attributes:
        eps_abs: Absolute tolerance.
        eps_rel: Relative tolerance.
        max_iter: Iteration cap per solve.
        time_limit_s: Wall-time cap per solve, s (0 = none, the default); hitting it is a
            failed solve. A wall-clock cap makes the flight depend on the host's load, so it is
            set only where a run emulates real time (``[sim] realtime``, ``--realtime``:
            :data:`~mpc_pinn.experiments.registry.REALTIME`).
        polish: Polish the solution (an extra factorisation; off for speed).
        adaptive_rho: Let OSQP adapt its step size (may refactorise).
        warm_start: Start each solve from the previous solution.
        check_termination: Check the stopping criteria every this many iterations.
    """

    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    max_iter: int = 400
    time_limit_s: float = 0.0
    polish: bool = False
    adaptive_rho: bool = False
    warm_start: bool = True
    check_termination: int = 5

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel", "time_limit_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"OSQPSettings.{name} must be finite and >= 0, got {value!r}")
        if self.eps_abs == 0 and self.eps_rel == 0:
            raise ConfigError("OSQPSettings.eps_abs and eps_rel cannot both be 0")
        for name in ("max_iter", "check_termination"):
            if getattr(self, name) < 1:
                raise ConfigError(f"OSQPSettings.{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the MPC.

    Attributes:
        horizon: Number of prediction steps N.
        weights: Cost weights.
        floor_z: Lower bound on the predicted height, m; None for no state bound.
        integrator: Discretisation of the nominal model: ``"plant"`` or ``"rk4"``.
        model_substeps: Semi-implicit Euler substeps per control step of the ``"plant"``
            integrator; 5 matches the simulator's 240 Hz physics at 48 Hz control.
        jit: Compile the model linearisation to machine code (:mod:`mpc_pinn.control.jit`).
        osqp: Solver settings.
    """

    horizon: int = 20
    weights: MPCWeights = field(default_factory=MPCWeights)
    floor_z: float | None = None
    integrator: Integrator = Integrator.PLANT
    model_substeps: int = 5
    jit: bool = True
    osqp: OSQPSettings = field(default_factory=OSQPSettings)

    def __post_init__(self) -> None:
        check_enums(self)
        if not (isinstance(self.horizon, int) and 1 <= self.horizon <= 200):
            raise ConfigError(
                f"MPCConfig.horizon must be an integer in [1, 200], got {self.horizon!r}"
            )
        if not 1 <= self.model_substeps <= MAX_MODEL_SUBSTEPS:
            raise ConfigError(
                f"MPCConfig.model_substeps must be in [1, {MAX_MODEL_SUBSTEPS}], got "
                f"{self.model_substeps} (the model's CasADi graph grows with them: 50 took 43 s "
                "to build)"
            )
        if self.floor_z is not None and not (
            math.isfinite(self.floor_z) and abs(self.floor_z) <= 1e6
        ):  # near 1e308 OSQP's setup overflows
            raise ConfigError(
                f"MPCConfig.floor_z must be within ±1e6 m, or None, got {self.floor_z!r}"
            )


#: :attr:`QPSolution.status` of a QP refused before OSQP saw it: non-finite numbers.
STATUS_BAD_DATA = "non-finite QP data"
#: :attr:`QPSolution.status` of a QP refused before OSQP saw it: a lower bound above its upper.
STATUS_BAD_BOUNDS = "infeasible bounds (lower > upper)"


def _refusal(
    px: np.ndarray, q: np.ndarray, ax: np.ndarray, lo: np.ndarray, up: np.ndarray
) -> str | None:
    """Why OSQP must not be given these numbers, or None: NaN/inf data, or crossed bounds.

    A lower bound may be -inf and an upper +inf (OSQP clips them to its infinity); no NaN, and
    no +inf lower or -inf upper bound (an inf in the model's affine term c lands there).
    """
    if not (np.isfinite(px).all() and np.isfinite(q).all() and np.isfinite(ax).all()):
        return STATUS_BAD_DATA
    if not ((lo < np.inf).all() and (up > -np.inf).all()):  # also False for NaN
        return STATUS_BAD_DATA
    if (lo > up).any():
        return STATUS_BAD_BOUNDS
    return None


@dataclass
class QPSolution:
    """Result of one QP solve.

    Attributes:
        ok: OSQP reported "solved" or "solved inaccurate" (its relaxed tolerances met at the
            iteration or time cap) and the solution is finite.
        inaccurate: OSQP reported "solved inaccurate".
        status: OSQP's status string, or :data:`STATUS_BAD_DATA` / :data:`STATUS_BAD_BOUNDS`.
        status_val: OSQP's status code (-1 for a QP refused before OSQP).
        iterations: ADMM iterations.
        solve_s: Wall time of the QP work: forming its numbers, OSQP's update (which
            refactorises) and solve, s.
        xs: Planned states (N + 1, nx).
        us: Planned thrusts (N, 4), N.
    """

    ok: bool
    inaccurate: bool
    status: str
    status_val: int
    iterations: int
    solve_s: float
    xs: np.ndarray
    us: np.ndarray


class LTVQP:
    """The MPC's QP for horizon N: structure built once by CasADi, numbers updated per step.

    Args:
        params: Vehicle parameters (thrust bound).
        horizon: N.
        weights: Cost weights.
        floor_z: Optional lower bound on predicted height, m.
        settings: OSQP settings.
        nx: State dimension of the prediction model (13, or 17 with motor states).
        pattern: Structural nonzeros of every A_k (nx, nx) and B_k (nx, 4), as boolean masks;
            entries outside them are left out of the QP (their numbers in :meth:`parameters`
            are ignored), so the model must guarantee they are zero. None: dense blocks.
    """

    def __init__(
        self,
        params: CrazyflieParams,
        horizon: int,
        weights: MPCWeights,
        floor_z: float | None = None,
        settings: OSQPSettings | None = None,
        nx: int = NX,
        pattern: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        if not (isinstance(nx, int) and nx >= NX):
            raise ConfigError(f"LTVQP.nx must be an integer >= {NX}, got {nx!r}")
        if pattern is not None:
            a_mask, b_mask = (np.asarray(m, dtype=bool) for m in pattern)
            if a_mask.shape != (nx, nx) or b_mask.shape != (nx, NU):
                raise ConfigError(
                    f"LTVQP.pattern must be masks of shapes ({nx}, {nx}) and ({nx}, {NU}), got "
                    f"{a_mask.shape} and {b_mask.shape}"
                )
            pattern = (a_mask, b_mask)
        self.pattern = pattern
        self.params = params
        self.n = horizon
        self.nx = nx
        self.weights = weights
        self.floor_z = floor_z
        self.settings = settings or OSQPSettings()
        n = horizon
        self.stage = nx + NU
        self.nz = n * self.stage + nx
        self.n_rows_stage = nx + NU + (1 if floor_z is not None else 0)
        self.n_rows = nx + n * self.n_rows_stage
        self._build_structure()
        self._solver = osqp.OSQP()
        p0 = self._default_parameters()
        px, q, ax, lo, up = self._data(p0)
        self._p_mat = sp.csc_matrix((px, self._p_row, self._p_colind), shape=(self.nz, self.nz))
        self._a_mat = sp.csc_matrix((ax, self._a_row, self._a_colind), shape=(self.n_rows, self.nz))
        s = self.settings
        self._solver.setup(
            self._p_mat,
            q,
            self._a_mat,
            lo,
            up,
            eps_abs=s.eps_abs,
            eps_rel=s.eps_rel,
            max_iter=s.max_iter,
            time_limit=s.time_limit_s if s.time_limit_s > 0 else 1e10,
            polishing=s.polish,
            adaptive_rho=s.adaptive_rho,
            warm_starting=s.warm_start,
            check_termination=s.check_termination,
            verbose=False,
        )
        self._z = np.zeros(self.nz)
        self._y = np.zeros(self.n_rows)
        self._have_warm = False

    # -----------------------------------------------------------------------------------------
    @property
    def n_parameters(self) -> int:
        """Length of the parameter vector of :meth:`update`."""
        n, nx = self.n, self.nx
        return nx + n * (nx * nx + nx * NU + nx) + (n + 1) * NX + n * NU + NU

    @property
    def p_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """CSC pattern (row indices, column pointers) of the upper triangle of P (fixed)."""
        return self._p_row.copy(), self._p_colind.copy()

    @property
    def a_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """CSC pattern (row indices, column pointers) of the constraint matrix (fixed)."""
        return self._a_row.copy(), self._a_colind.copy()

    def x_index(self, k: int) -> slice:
        """Slice of state x_k in z."""
        return slice(k * self.stage, k * self.stage + self.nx)

    def u_index(self, k: int) -> slice:
        """Slice of input u_k in z."""
        return slice(k * self.stage + self.nx, (k + 1) * self.stage)

    def _build_structure(self) -> None:
        n, w, nx = self.n, self.weights, self.nx
        z = ca.SX.sym("z", self.nz)
        p = ca.SX.sym("p", self.n_parameters)
        off = 0

        def take(size: int) -> ca.SX:
            nonlocal off
            out = p[off : off + size]
            off += size
            return out

        x_init = take(nx)
        a_k = [ca.reshape(take(nx * nx), nx, nx).T for _ in range(n)]  # row-major blocks
        b_k = [ca.reshape(take(nx * NU), NU, nx).T for _ in range(n)]
        if self.pattern is not None:
            # Known zeros (a motor state's lower-left block) become structural zeros: fewer
            # nonzeros in OSQP's KKT matrix and its factorisation.
            a_mask, b_mask = (ca.DM(m.astype(float)) for m in self.pattern)
            a_k = [ca.sparsify(ca.times(a, a_mask)) for a in a_k]
            b_k = [ca.sparsify(ca.times(b, b_mask)) for b in b_k]
        c_k = [take(nx) for _ in range(n)]
        x_ref = [take(NX) for _ in range(n + 1)]  # the rigid body's 13 only: the cost's
        u_ff = [take(NU) for _ in range(n)]
        u_prev = take(NU)
        assert off == self.n_parameters
        xs = [z[self.x_index(k)] for k in range(n + 1)]
        us = [z[self.u_index(k)] for k in range(n)]

        qp, qv, qq, qw = (ca.DM(v) for v in (w.pos, w.vel, w.att, w.rate))
        cost = 0
        for k in range(1, n + 1):
            s = w.terminal_scale if k == n else 1.0
            x, r = xs[k], x_ref[k]
            q_err = ca_quat_mul(ca.vertcat(r[3], -r[4:7]), x[3:7])[1:4]
            cost += s * (
                ca.dot(qp, (x[0:3] - r[0:3]) ** 2)
                + ca.dot(qq, q_err**2)
                + ca.dot(qv, (x[7:10] - r[7:10]) ** 2)
                + ca.dot(qw, (x[10:13] - r[10:13]) ** 2)
            )
        for k in range(n):
            prev = u_prev if k == 0 else us[k - 1]
            cost += w.thrust * ca.sumsqr(us[k] - u_ff[k]) + w.thrust_rate * ca.sumsqr(us[k] - prev)
        hess, grad = ca.hessian(cost, z)
        q_lin = ca.substitute(grad, z, ca.DM.zeros(self.nz))
        p_triu = ca.triu(hess)

        rows = [xs[0] - x_init]
        lower = [ca.DM.zeros(nx)]
        upper = [ca.DM.zeros(nx)]
        f_max = self.params.max_thrust
        for k in range(n):
            rows.append(xs[k + 1] - (ca.mtimes(a_k[k], xs[k]) + ca.mtimes(b_k[k], us[k]) + c_k[k]))
            lower.append(ca.DM.zeros(nx))
            upper.append(ca.DM.zeros(nx))
            rows.append(us[k])
            lower.append(ca.DM.zeros(NU))
            upper.append(ca.DM.ones(NU) * f_max)
            if self.floor_z is not None:
                rows.append(xs[k + 1][2])
                lower.append(ca.DM([self.floor_z]))
                upper.append(ca.DM([_INF]))
        g = ca.vertcat(*rows)
        a_con = ca.jacobian(g, z)
        g0 = ca.substitute(g, z, ca.DM.zeros(self.nz))
        lo = ca.vertcat(*lower) - g0
        up = ca.vertcat(*upper) - g0
        p_sp, a_sp = p_triu.sparsity(), a_con.sparsity()
        self._p_colind, self._p_row = (np.asarray(v, dtype=np.int64) for v in p_sp.get_ccs())
        self._a_colind, self._a_row = (np.asarray(v, dtype=np.int64) for v in a_sp.get_ccs())
        fn = ca.Function(
            "qp_data",
            [p],
            [ca.vertcat(*p_triu.nonzeros()), ca.densify(q_lin), ca.vertcat(*a_con.nonzeros()),
             ca.densify(lo), ca.densify(up)],
            ["p"],
            ["Px", "q", "Ax", "l", "u"],
        )  # fmt: skip
        # Interpreted, not compiled: evaluating it is a small part of the QP time that
        # ``mpc-pinn bench`` reports, while compiling a function this large takes longer than
        # a short flight.
        self._data_fn = FastFunction(fn)

    def _data(self, p: np.ndarray) -> list[np.ndarray]:
        return self._data_fn(p)

    def _default_parameters(self) -> np.ndarray:
        """Hover everywhere: a valid problem to set the solver up with."""
        nx = self.nx
        u_h = self.params.hover_input()
        x_h = np.zeros(nx)
        x_h[3] = 1.0
        x_h[NX:] = np.resize(u_h, nx - NX)  # motor states (if any) at hover thrust
        a = np.tile(np.eye(nx), (self.n, 1, 1))
        b = np.full((self.n, nx, NU), 1e-3)
        c = np.zeros((self.n, nx))
        x_ref = np.tile(x_h[:NX], (self.n + 1, 1))
        return self.parameters(x_h, a, b, c, x_ref, np.tile(u_h, (self.n, 1)), u_h)

    def parameters(
        self,
        x0: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        c: np.ndarray,
        x_ref: np.ndarray,
        u_ff: np.ndarray,
        u_prev: np.ndarray,
    ) -> np.ndarray:
        """Pack the numbers of one QP: x0 (nx,), A (N,nx,nx), B (N,nx,4), c (N,nx),
        x_ref (N+1, 13), u_ff (N, 4), u_prev (4,).
        """  # noqa: D205
        return np.concatenate(
            [x0, a.ravel(), b.ravel(), c.ravel(), x_ref.ravel(), u_ff.ravel(), u_prev]
        )

    def solve(self, params: np.ndarray) -> QPSolution:
        """Update the QP's numbers, warm start from the last solution, and solve.

        Numbers OSQP would refuse never reach it: a non-finite cost or constraint matrix or
        vector (a NaN in the model's linearisation, say) or a lower bound above its upper bound
        is a failed solve with status :data:`STATUS_BAD_DATA` or :data:`STATUS_BAD_BOUNDS`.
        OSQP's own check of an update prints to stderr, keeps the previous numbers and solves
        them as if they were this step's, and a NaN matrix leaves its factorisation broken for
        the steps after.
        """
        tic = time.perf_counter()
        px, q, ax, lo, up = self._data(params)
        refused = _refusal(px, q, ax, lo, up)
        if refused is not None:
            empty = np.empty((0, self.nx)), np.empty((0, NU))
            return QPSolution(False, False, refused, -1, 0, time.perf_counter() - tic, *empty)
        self._solver.update(q=q, l=lo, u=up, Px=px, Ax=ax)
        if self.settings.warm_start and self._have_warm:
            # The previous solution as it is, not shifted by a stage: over consecutive
            # closed-loop QPs it needed fewer iterations than the shifted solution, and both
            # far fewer than cold starts (tests/test_mpc.py holds warm below cold). The input
            # plan is re-anchored at the last command each step (thrust-rate cost), so its
            # shape, not its timing, carries over.
            self._solver.warm_start(x=self._z, y=self._y)
        res = self._solver.solve(raise_error=False)
        solve_s = time.perf_counter() - tic
        info = res.info
        z = res.x
        inaccurate = info.status_val == osqp.SolverStatus.OSQP_SOLVED_INACCURATE
        solved = info.status_val == osqp.SolverStatus.OSQP_SOLVED or inaccurate
        ok = solved and bool(np.all(np.isfinite(z)))
        if ok:
            self._z, self._y = z.copy(), res.y.copy()
            self._have_warm = True
        xs = (
            np.stack([z[self.x_index(k)] for k in range(self.n + 1)])
            if ok
            else np.empty((0, self.nx))
        )
        us = np.stack([z[self.u_index(k)] for k in range(self.n)]) if ok else np.empty((0, NU))
        return QPSolution(
            ok, inaccurate, str(info.status), int(info.status_val), int(info.iter), solve_s, xs, us
        )

    def forget_warm_start(self) -> None:
        """Solve the next QP cold."""
        self._have_warm = False
