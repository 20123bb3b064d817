"""A learned network behind the MPC's prediction-model protocol (``control.prediction``).

The learned model is a nominal part plus a network's output ``out(x, u)`` (13 rows, physical
units) mapped to the next state by G (:meth:`~mpc_pinn.learning.network.PINN.output_map`):

* ``full``: x⁺ = n(x + T out), ``out`` the mean state derivative over the step and n
  renormalising the quaternion, so A = N (I + T ∂out/∂x), B = N T ∂out/∂u with N the Jacobian
  of n.
* ``residual``: x⁺ = F̄(x, u) + G out(x, u), ``out`` an acceleration a (rows 7:10, m/s²) and
  an angular acceleration α (rows 10:13, rad/s²) held over the step; G moves position and
  velocity by E a (E the nominal model's disturbance matrix) and the body rates by T α. The
  nominal part F̄ and its Jacobians come from the CasADi nominal model
  (:class:`~mpc_pinn.control.prediction.NominalModel`), so a residual network whose output is
  zero *is* the nominal model, bit for bit.

The network's Jacobian ∂out/∂(x, u) comes from one of two back-ends (``jacobian_backend``):

* ``exact_relu`` (the fast path; a :class:`~mpc_pinn.learning.network.PINN` with ReLU): with
  the activation pattern D_l = diag(1[z_l > 0]) of each hidden layer fixed, the network is
  linear, so ∂out/∂(x, u) = diag(out_std) W_L D_{L−1} W_{L−1} ⋯ D_1 W_1 diag(1 / in_std),
  written out in float64 numpy for the whole horizon at once (the weights are copied out once
  per network swap; faster than the same chain in small torch ops). A ReLU network's Jacobian
  is piecewise constant: fine for an LTV-MPC.
* ``torch_func`` (any network, smooth activations included):
  ``torch.func.vmap(torch.func.jacrev(...))`` over the horizon, on a snapshot of the weights
  taken at the swap (``torch.func.functional_call``), in the dtype the network's layers use.
  Reverse mode, over the rows the output mask keeps: fewer passes than forward mode's 17.

``auto`` (the default) takes ``exact_relu`` for a ReLU PINN and ``torch_func`` otherwise
(``mpc-pinn bench`` times both on the same horizons).

Any network with this interface can be the learned model (:class:`LearnedNetwork`): an
``nn.Module`` with ``structure``, ``dt`` (s), ``substeps``, ``params`` (the nominal part's
vehicle), ``out_mask`` (13,), ``output_map()`` (G, 13 × 13) and ``network(x, u)``. A plain
``nn.Module`` gets them from :class:`Correction`: its ``forward(x, u)`` maps float64 states
(..., 13) and thrusts (..., 4, N) to the correction (..., 13) in the units above (or (..., 6),
(a, α), for ``residual``), for any leading shape including none (the Jacobian is taken per
sample under ``vmap``: torch ops only, no in-place updates of its inputs, no ``.item()`` or
branching on values). Learning online (continual backprop) needs a PINN; flying a fixed
network needs only this.

For ``residual`` the MPC may see only part of the network's Jacobian (:class:`Jacobian`): the
columns left out move into c, so the affine model stays exact at the linearisation points and
the correction's value along the horizon is kept; only its slopes in those inputs are dropped.
The network in use is replaced only between control steps, by :meth:`PINNModel.set_network`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, jacrev, vmap

from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.config import Jacobian, JacobianBackend
from mpc_pinn.learning.network import (
    PINN,
    Activation,
    Structure,
    output_map,
    output_mask,
    parse_structure,
)
from mpc_pinn.vehicle.dynamics_torch import TorchDynamics
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX, VEL

#: Whether this process has made its first (slow) torch.func call.
_torch_func_ready = False


@runtime_checkable
class LearnedNetwork(Protocol):
    """What :class:`PINNModel` needs of a network (a :class:`PINN` or a :class:`Correction`).

    It must also be an ``nn.Module`` (its weights are snapshotted with ``state_dict`` names).
    """

    #: ``"residual"`` (nominal step plus the correction) or ``"full"`` (the whole derivative).
    structure: str
    #: Control period the prediction spans, s.
    dt: float
    #: Semi-implicit Euler substeps of the nominal step (the plant's integrator).
    substeps: int
    #: Vehicle parameters of the nominal part.
    params: CrazyflieParams
    #: (13,) float64: 1 on the output rows used, 0 on those :meth:`network` returns as zero.
    out_mask: torch.Tensor

    def output_map(self) -> torch.Tensor:
        """G (13, 13), float64: the next-state change per unit of :meth:`network`'s output."""
        ...

    def network(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The correction (..., 13), float64, physical units, from x (..., 13), u (..., 4, N)."""
        ...


class Correction(nn.Module):
    """A plain ``nn.Module`` as the learned model: gives it what :class:`PINNModel` needs.

    Args:
        module: ``forward(x, u)``: float64 states (..., 13) and thrusts (..., 4, N) to the
            correction (..., 13): for ``residual`` an acceleration (rows 7:10, m/s²) and angular
            acceleration (rows 10:13, rad/s²) held over the step, other rows ignored, or just
            those six, (..., 6); for ``full`` the mean state derivative over the step (units of
            ẋ). Any leading shape, including none (see the module docstring).
        structure: ``"residual"`` or ``"full"``.
        dt: Control period the prediction spans, s.
        substeps: Semi-implicit Euler substeps of the nominal step.
        params: Vehicle parameters of the nominal part.

    Raises:
        ConfigError: A bad structure, dt or substeps, or ``module`` does not map one hover
            state and thrust to a finite correction of a shape above.
    """

    def __init__(
        self,
        module: nn.Module,
        structure: str = Structure.RESIDUAL,
        dt: float = 1.0 / 48.0,
        substeps: int = 5,
        params: CrazyflieParams = CRAZYFLIE,
    ) -> None:
        super().__init__()
        self.structure = parse_structure(structure, "Correction")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError(f"Correction dt must be > 0 s, got {dt!r}")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ConfigError(f"Correction substeps must be an int >= 1, got {substeps!r}")
        self.module, self.dt, self.substeps, self.params = module, dt, substeps, params
        self.register_buffer("out_mask", output_mask(self.structure))
        self.nominal = TorchDynamics(params)
        # Check the signature once here, not at the first control step.
        x = torch.zeros(1, NX, dtype=torch.float64)
        x[0, 3] = 1.0
        u = torch.full((1, NU), params.hover_thrust, dtype=torch.float64)
        with torch.no_grad():
            try:
                out = module(x, u)
            except Exception as err:
                raise ConfigError(
                    f"Correction: {type(module).__name__}.forward(x (1, 13), u (1, 4)) failed on "
                    f"float64 inputs ({type(err).__name__}: {err})"
                ) from err
        widths = (NX, 6) if self.structure is Structure.RESIDUAL else (NX,)
        if not isinstance(out, torch.Tensor) or tuple(out.shape) not in {(1, w) for w in widths}:
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ConfigError(
                f"Correction ({self.structure.value}): {type(module).__name__}.forward(x (1, 13), "
                f"u (1, 4)) must return a tensor of shape "
                f"{' or '.join(f'(1, {w})' for w in widths)}, got {shape}"
            )
        if not torch.all(torch.isfinite(out)):
            raise ConfigError(f"Correction: {type(module).__name__} returned non-finite values")

    def output_map(self) -> torch.Tensor:
        """G (13, 13), float64 (as :meth:`PINN.output_map`)."""
        return output_map(self.structure, self.dt, self.substeps)

    def network(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The correction (..., 13), float64, unused rows zero."""
        out = self.module(x, u).to(torch.float64)
        if out.shape[-1] == 6:  # (a, α) of a residual correction
            out = nn.functional.pad(out, (7, 0))
        return out * self.out_mask

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Predicted next state (..., 13), quaternion renormalised (as :meth:`PINN.forward`)."""
        g_out = self.network(x, u) @ self.output_map().T
        if self.structure is Structure.RESIDUAL:
            nxt = self.nominal.plant(x, u, self.dt, self.substeps) + g_out
        else:
            nxt = x + g_out
        q = nxt[..., 3:7] / torch.linalg.vector_norm(nxt[..., 3:7], dim=-1, keepdim=True)
        return torch.cat((nxt[..., 0:3], q, nxt[..., 7:13]), dim=-1)


class _NetworkOutput(nn.Module):
    """``forward(z)`` = ``net.network(x, u)`` with z = (x, u) (17,): what ``jacrev`` sees."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net.network(z[..., :NX], z[..., NX:])


class PINNModel:
    """A learned network as the MPC's prediction model.

    The network is a :class:`PINN` (any activation) or any ``nn.Module`` with the
    :class:`LearnedNetwork` interface. A plain module whose ``forward(x, u)`` maps float64
    states (..., 13) and thrusts (..., 4, N) to a correction in the units of
    :meth:`PINN.network` gets that interface from :class:`Correction`:
    ``PINNModel(Correction(my_tanh_mlp))`` flies it as the residual correction of the nominal
    model (``MPCController(..., model=...)``). ReLU PINNs are linearised by the exact
    ``exact_relu`` path, any other network by ``torch_func`` (:attr:`jacobian_backend`).

    Args:
        net: The network (the learner swaps in new ones with :meth:`set_network`).
        horizon: Horizon length the nominal linearisation is compiled for.
        jit: Compile the nominal linearisation (``residual``).
        jacobian: How much of the network's Jacobian :meth:`linearize` uses
            (:class:`Jacobian`; only ``network`` for a ``full`` network).
        nominal: A nominal model to share (compiling one takes a while); it must step like the
            network's: the plant integrator with the network's parameters, dt and substeps.
        jacobian_backend: How the network's Jacobian is computed (:class:`JacobianBackend`):
            ``auto``, ``exact_relu`` (a ReLU PINN only) or ``torch_func``.
    """

    #: 13 states: the rigid body (``control.prediction.MotorStateModel`` adds motor states).
    nx: int = NX

    def __init__(
        self,
        net: LearnedNetwork,
        horizon: int = 20,
        jit: bool = True,
        jacobian: str = "network",
        nominal: NominalModel | None = None,
        jacobian_backend: str = JacobianBackend.AUTO,
    ) -> None:
        try:
            self.jacobian = Jacobian(jacobian)
        except ValueError:
            raise ConfigError(
                f"PINNModel jacobian must be one of {[j.value for j in Jacobian]}, got {jacobian!r}"
            ) from None
        try:
            self._requested = JacobianBackend(jacobian_backend)
        except ValueError:
            raise ConfigError(
                f"PINNModel jacobian_backend must be one of {[b.value for b in JacobianBackend]}, "
                f"got {jacobian_backend!r}"
            ) from None
        structure = _structure(net)
        if self.jacobian is not Jacobian.NETWORK and structure is not Structure.RESIDUAL:
            raise ConfigError(
                f"PINNModel jacobian={jacobian!r} needs a residual network (a full one is the "
                "whole model: its Jacobian cannot be left out)"
            )
        self.dt = net.dt
        if nominal is not None and (
            nominal.integrator != "plant"
            or (nominal.params, nominal.dt, nominal.substeps) != (net.params, net.dt, net.substeps)
        ):
            raise ConfigError(
                f"PINNModel nominal model steps with {nominal.integrator} at dt {nominal.dt} s, "
                f"{nominal.substeps} substeps; the network with plant at dt {net.dt} s, "
                f"{net.substeps} substeps (and its own parameters)"
            )
        self.nominal = nominal or NominalModel(
            net.params, net.dt, "plant", net.substeps, horizon, jit
        )
        self._g = net.output_map().numpy()
        #: Columns of ``u`` the model takes: the 4 thrusts, then the network's context.
        self.nu = _input_width(net)
        # Which of the inputs' (x, u) columns of the network's Jacobian the MPC sees.
        #: Predict with the nominal model alone (the controller's fallback, set by its
        #: :class:`~mpc_pinn.learning.guard.ModelGuard`); the network stays loaded.
        self.nominal_only = False
        self._columns = np.zeros(NX + self.nu, dtype=bool)
        if self.jacobian is Jacobian.NETWORK:
            self._columns[:] = True
        elif self.jacobian is Jacobian.VELOCITY:
            self._columns[VEL] = True
        self.set_network(net)

    @property
    def net(self) -> LearnedNetwork:
        """The network in use."""
        return self._net

    @property
    def jacobian_backend(self) -> JacobianBackend:
        """The back-end in use for the current network: ``exact_relu`` or ``torch_func``."""
        return self._backend

    def set_network(self, net: LearnedNetwork) -> None:
        """Use ``net`` from the next call on (call between control steps only).

        The weights are copied here, once per swap (to numpy for ``exact_relu``, to a detached
        snapshot for ``torch_func``), so later changes to ``net`` do not reach the model.

        Raises:
            ConfigError: ``net`` lacks the :class:`LearnedNetwork` interface, or
                ``exact_relu`` was asked for and ``net`` is not a ReLU :class:`PINN`.
        """
        self._structure = _structure(net)
        if _input_width(net) != self.nu:
            raise ConfigError(
                f"PINNModel takes {self.nu} input columns (thrusts and context); the new "
                f"network takes {_input_width(net)}"
            )
        relu_pinn = isinstance(net, PINN) and net.activation is Activation.RELU
        if self._requested is JacobianBackend.EXACT_RELU and not relu_pinn:
            what = (
                f"a PINN with activation {str(net.activation)!r}"
                if isinstance(net, PINN)
                else f"a {type(net).__name__}"
            )
            raise ConfigError(
                f"PINNModel jacobian_backend='exact_relu' needs a PINN with ReLU activations, got "
                f"{what}; use 'torch_func' or 'auto'"
            )
        self._net = net
        self._rows = np.flatnonzero(net.out_mask.numpy())
        if self._requested is JacobianBackend.TORCH_FUNC or not relu_pinn:
            self._backend = JacobianBackend.TORCH_FUNC
            self._set_torch_func(net)
        else:
            self._backend = JacobianBackend.EXACT_RELU
            self._set_exact_relu(net)

    def _set_exact_relu(self, net: PINN) -> None:
        """Copy the weights out to numpy, normalisation folded in."""
        with torch.no_grad():
            lins = [(lin.weight.double().numpy(), lin.bias.double().numpy()) for lin in net.linears]
            in_std = net.in_std.numpy()
            # Fold the input normalisation into the first layer, the output scaling (and G,
            # for the next state) into the last one: physical units in, out.
            w0, b0 = lins[0]
            lins[0] = (w0 / in_std, b0 - w0 @ (net.in_mean.numpy() / in_std))
            scale = (net.out_std * net.out_mask).numpy()
            w_out, b_out = lins[-1]
            w_out, b_out = (
                scale[:, None] * w_out,
                scale * b_out + (net.out_mean * net.out_mask).numpy(),
            )
        self._hidden = lins[:-1]
        self._last = (w_out, b_out)  # network output (derivative units)

    def _set_torch_func(self, net: LearnedNetwork) -> None:
        """The output and its per-sample Jacobian as torch.func functions of z = (x, u)."""
        if not isinstance(net, nn.Module):
            raise ConfigError(
                f"PINNModel needs an nn.Module for jacobian_backend='torch_func', got a "
                f"{type(net).__name__}"
            )
        caller = _NetworkOutput(net)
        # A detached copy: no autograd graph outside the transforms, and the weights fixed at
        # the swap as on the exact path.
        state = {k: v.detach().clone() for k, v in caller.state_dict(keep_vars=True).items()}
        rows = torch.as_tensor(self._rows)

        def output(z: torch.Tensor) -> torch.Tensor:
            return functional_call(caller, state, (z,))

        def rows_and_output(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            out = output(z)
            return out.index_select(-1, rows), out

        self._output: Callable[[torch.Tensor], torch.Tensor] = output
        self._jac_fn = vmap(jacrev(rows_and_output, has_aux=True))
        global _torch_func_ready
        if not _torch_func_ready:
            # The first torch.func call in a process sets torch.func up (seconds): pay it at
            # the swap, not in a control step.
            z = torch.zeros(1, NX + self.nu, dtype=torch.float64)
            z[0, 3], z[0, NX:] = 1.0, net.params.hover_thrust
            self._jac_fn(z)
            _torch_func_ready = True

    @property
    def disturbance_matrix(self) -> np.ndarray:
        """E (13, 3) of the nominal model: a constant acceleration's effect on the next state."""
        return self.nominal.disturbance_matrix

    @property
    def rate_disturbance_matrix(self) -> np.ndarray:
        """E_α (13, 3) of the nominal model: an angular acceleration's effect on the next state."""
        return self.nominal.rate_disturbance_matrix

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state (13,) from ``x`` (13,) and ``u`` (:attr:`nu`,); as :meth:`PINN.forward`.

        ``u`` is the thrusts (N), then the network's context, if any.
        """
        u = np.asarray(u, dtype=float)
        if self.nominal_only:
            return self.nominal.step(x, u[:NU])
        return self.network_step(x, u)

    def network_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`step` by the network, also while :attr:`nominal_only` is set."""
        u = np.asarray(u, dtype=float)
        out = self._output_of(x[None], u[None])
        base = self.nominal.step(x, u[:NU]) if self._structure is Structure.RESIDUAL else x
        nxt = base + self._g @ out[0]
        nxt[3:7] /= np.linalg.norm(nxt[3:7])
        return nxt

    def _output_of(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """Network output (N, 13), physical units, float64, by the back-end in use."""
        if self._backend is JacobianBackend.EXACT_RELU:
            return self._forward(xs, us)[0]
        with torch.no_grad():
            return self._output(_inputs(xs, us)).to(torch.float64).numpy()

    def _forward(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """``exact_relu``: network output (N, 13) and each hidden layer's activation pattern."""
        h = np.concatenate((xs, us), axis=-1)
        active = []
        for w, b in self._hidden:
            z = h @ w.T + b
            active.append(z > 0)
            h = np.where(active[-1], z, 0.0)
        w_last, b_last = self._last
        return h @ w_last.T + b_last, active

    def _chain(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network output (N, 13) and the Jacobian of its unmasked rows, (N, rows, 17).

        ``torch_func``: ``vmap(jacrev)`` of the network. ``exact_relu``: reverse mode, over
        the rows the output mask keeps only (6 of 13 for ``residual``):
        J = W_L D_{L−1} W_{L−1} ⋯ D_1 W_1, each step one (N·rows × 64) @ (64 × 64) product.
        """
        if self._backend is JacobianBackend.TORCH_FUNC:
            jac, out = self._jac_fn(_inputs(xs, us))
            return out.to(torch.float64).numpy(), jac.to(torch.float64).numpy()
        out, active = self._forward(xs, us)
        w_rows = self._last[0][self._rows]
        n = xs.shape[0]
        jac = np.broadcast_to(w_rows, (n, *w_rows.shape))
        for (w, _), act in zip(self._hidden[::-1], active[::-1], strict=True):
            jac = ((act[:, None, :] * jac).reshape(-1, w.shape[0]) @ w).reshape(n, len(w_rows), -1)
        return out, jac

    def network_jacobian(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network output (N, 13) and its Jacobian w.r.t. (x, u), (N, 13, 13 + nu)."""
        out, jac_rows = self._chain(xs, us)
        jac = np.zeros((len(xs), NX, jac_rows.shape[-1]))
        jac[:, self._rows] = jac_rows
        return out, jac

    def linearize(
        self, xs: np.ndarray, us: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Affine models along the horizon (see ``PredictionModel.linearize``).

        ``us`` (N, :attr:`nu`) and B (N, 13, :attr:`nu`): the thrusts' columns, then the
        context's (a motor-state model chains them into its own, ``MotorStateModel``).
        """
        if self.nominal_only:
            a, b, c = self.nominal.linearize(xs, np.ascontiguousarray(us[:, :NU]))
            if self.nu > NU:  # the context has no effect
                b = np.concatenate((b, np.zeros((len(xs), NX, self.nu - NU))), axis=2)
            return a, b, c
        # The network's effect on the next state, G out (N, 13), and its Jacobian (N, 13, 17).
        out, jac_rows = self._chain(xs, us)
        g_out, gj = out @ self._g.T, self._g[:, self._rows] @ jac_rows
        gj = gj * self._columns  # the columns left out: the correction enters as c only
        gx, gu = gj[:, :, :NX], gj[:, :, NX:]
        if self._structure is Structure.RESIDUAL:
            a_nom, b_nom, c_nom = self.nominal.linearize(xs, np.ascontiguousarray(us[:, :NU]))
            if self.nu > NU:
                b_nom = np.concatenate((b_nom, np.zeros((len(xs), NX, self.nu - NU))), axis=2)
            # Written so that a zero network leaves (A, B, c) bit-identical to the nominal ones.
            c = c_nom + (g_out - np.einsum("nik,nk->ni", gj, np.concatenate((xs, us), 1)))
            return a_nom + gx, b_nom + gu, c
        y_raw = xs + g_out
        a_raw = np.eye(NX) + gx
        q = y_raw[:, 3:7]
        nq = np.linalg.norm(q, axis=1, keepdims=True)
        qn = q / nq
        # d(q/|q|)/dq = (I − q̂ q̂ᵀ) / |q|.
        nmat = np.tile(np.eye(NX), (len(xs), 1, 1))
        nmat[:, 3:7, 3:7] = (np.eye(4) - qn[:, :, None] * qn[:, None, :]) / nq[:, :, None]
        a = nmat @ a_raw
        b = nmat @ gu
        y = y_raw.copy()
        y[:, 3:7] = qn
        c = y - np.einsum("nij,nj->ni", a, xs) - np.einsum("nij,nj->ni", b, us)
        return a, b, c


def _structure(net: object) -> Structure:
    """``net``'s structure, checking that it has the :class:`LearnedNetwork` interface."""
    if not isinstance(net, LearnedNetwork):
        names = ("structure", "dt", "substeps", "params", "out_mask", "output_map", "network")
        missing = [name for name in names if not hasattr(net, name)]
        raise ConfigError(
            f"PINNModel needs a PINN or a network with the LearnedNetwork interface; "
            f"{type(net).__name__} lacks {', '.join(missing)} (wrap a plain nn.Module whose "
            "forward(x, u) returns the correction in Correction(module))"
        )
    try:
        return Structure(net.structure)
    except ValueError:
        raise ConfigError(
            f"PINNModel network structure must be one of {[s.value for s in Structure]}, got "
            f"{net.structure!r}"
        ) from None


def _input_width(net: object) -> int:
    """Columns of ``u`` a network takes: the 4 thrusts, then a PINN's context (none for others)."""
    return net.n_inputs_u if isinstance(net, PINN) else NU


def _inputs(xs: np.ndarray, us: np.ndarray) -> torch.Tensor:
    """The stacked inputs z = (x, u), (N, 17) float64, for the ``torch_func`` back-end."""
    return torch.from_numpy(np.concatenate((xs, us), axis=1, dtype=np.float64))
