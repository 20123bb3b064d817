"""The PINN behind the MPC's prediction-model protocol (``control.prediction.PredictionModel``).

``linearize`` uses the exact Jacobian of the ReLU network, written out: with the activation
pattern D_l = diag(1[z_l > 0]) of each hidden layer fixed, the network is linear, so

    ∂out/∂(x, u) = diag(out_std) W_L D_{L−1} W_{L−1} ⋯ D_1 W_1 diag(1 / in_std)

evaluated for the whole horizon at once (a test holds it equal to ``torch.func.jacrev``). A ReLU
network's Jacobian is piecewise constant: fine for an LTV-MPC.

* ``full``: x⁺ = n(x + T φ̇(x, u)), n renormalising the quaternion, so
  A = N (I + T ∂φ̇/∂x), B = N T ∂φ̇/∂u with N the Jacobian of n.
* ``residual``: x⁺ = F̄(x, u) + G out(x, u) with G mapping the corrected rows (velocity and
  body rates, read as accelerations) to the next state; the nominal part F̄ and its Jacobians
  come from the CasADi nominal model (:class:`~mpc_pinn.control.prediction.NominalModel`), so
  a residual PINN whose output layer is zero *is* the nominal model, bit for bit.

For ``residual`` the MPC may see only part of the network's Jacobian (:class:`Jacobian`): the
columns left out move into c, so the affine model stays exact at the linearisation points and
the correction's value along the horizon is kept; only its slopes in those inputs are dropped.

The weights are copied to numpy once per network swap and the Jacobian is accumulated in
reverse mode over the rows the output mask keeps: faster than the same chain in small torch
ops (``mpc-pinn bench`` prints the linearisation time). The network in use is replaced only
between control steps, by :meth:`PINNModel.set_network`.
"""

from __future__ import annotations

import numpy as np
import torch

from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.config import Jacobian
from mpc_pinn.learning.network import PINN, Structure
from mpc_pinn.vehicle.state import NU, NX, VEL


class PINNModel:
    """A PINN as the MPC's prediction model.

    Args:
        net: The network (the learner swaps in new ones with :meth:`set_network`).
        horizon: Horizon length the nominal linearisation is compiled for.
        jit: Compile the nominal linearisation (``residual``).
        jacobian: How much of the network's Jacobian :meth:`linearize` uses
            (:class:`Jacobian`; only ``network`` for a ``full`` network).
        nominal: A nominal model to share (compiling one takes a while); it must step like the
            network's: the plant integrator with the network's parameters, dt and substeps.
    """

    #: 13 states: the rigid body (``control.prediction.MotorStateModel`` adds motor states).
    nx: int = NX

    def __init__(
        self,
        net: PINN,
        horizon: int = 20,
        jit: bool = True,
        jacobian: str = "network",
        nominal: NominalModel | None = None,
    ) -> None:
        try:
            self.jacobian = Jacobian(jacobian)
        except ValueError:
            raise ConfigError(
                f"PINNModel jacobian must be one of {[j.value for j in Jacobian]}, got {jacobian!r}"
            ) from None
        if self.jacobian is not Jacobian.NETWORK and net.structure is not Structure.RESIDUAL:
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
        # Which of the 17 inputs' (x, u) columns of the network's Jacobian the MPC sees.
        self._columns = np.zeros(NX + NU, dtype=bool)
        if self.jacobian is Jacobian.NETWORK:
            self._columns[:] = True
        elif self.jacobian is Jacobian.VELOCITY:
            self._columns[VEL] = True
        self.set_network(net)

    @property
    def net(self) -> PINN:
        """The network in use."""
        return self._net

    def set_network(self, net: PINN) -> None:
        """Use ``net`` from the next call on (call between control steps only).

        The weights are copied out to numpy here, once per swap: a horizon's Jacobian in numpy
        is faster than the same chain of small torch ops.
        """
        self._net = net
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
        self._rows = np.flatnonzero(net.out_mask.numpy())

    @property
    def disturbance_matrix(self) -> np.ndarray:
        """E (13, 3) of the nominal model: a constant acceleration's effect on the next state."""
        return self.nominal.disturbance_matrix

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state (13,) from ``x`` (13,) and thrusts ``u`` (4,, N); as :meth:`PINN.forward`."""
        out, _ = self._forward(x[None], np.asarray(u, dtype=float)[None])
        base = self.nominal.step(x, u) if self._net.structure is Structure.RESIDUAL else x
        nxt = base + self._g @ out[0]
        nxt[3:7] /= np.linalg.norm(nxt[3:7])
        return nxt

    def _forward(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Network output (N, 13), physical units, and each hidden layer's activation pattern."""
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

        Reverse mode, over the rows the output mask keeps only (6 of 13 for ``residual``):
        J = W_L D_{L−1} W_{L−1} ⋯ D_1 W_1, each step one (N·rows × 64) @ (64 × 64) product.
        """
        out, active = self._forward(xs, us)
        w_rows = self._last[0][self._rows]
        n = xs.shape[0]
        jac = np.broadcast_to(w_rows, (n, *w_rows.shape))
        for (w, _), act in zip(self._hidden[::-1], active[::-1], strict=True):
            jac = ((act[:, None, :] * jac).reshape(-1, w.shape[0]) @ w).reshape(n, len(w_rows), -1)
        return out, jac

    def network_jacobian(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network output (N, 13) and its exact Jacobian w.r.t. (x, u), (N, 13, 17)."""
        out, jac_rows = self._chain(xs, us)
        jac = np.zeros((len(xs), NX, jac_rows.shape[-1]))
        jac[:, self._rows] = jac_rows
        return out, jac

    def linearize(
        self, xs: np.ndarray, us: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Affine models along the horizon (see ``PredictionModel.linearize``)."""
        # The network's effect on the next state, G out (N, 13), and its Jacobian (N, 13, 17).
        out, jac_rows = self._chain(xs, us)
        g_out, gj = out @ self._g.T, self._g[:, self._rows] @ jac_rows
        gj = gj * self._columns  # the columns left out: the correction enters as c only
        gx, gu = gj[:, :, :NX], gj[:, :, NX:]
        if self._net.structure is Structure.RESIDUAL:
            a_nom, b_nom, c_nom = self.nominal.linearize(xs, us)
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
