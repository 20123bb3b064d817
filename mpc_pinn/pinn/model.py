"""The PINN behind the MPC's prediction-model protocol (:class:`~mpc_pinn.models.PredictionModel`).

``linearize`` uses the exact Jacobian of the ReLU network, written out: with the activation
pattern D_l = diag(1[z_l > 0]) of each hidden layer fixed, the network is linear, so

    ∂out/∂(x, u) = diag(out_std) W_L D_{L−1} W_{L−1} ⋯ D_1 W_1 diag(1 / in_std)

evaluated for the whole horizon as one batch of small matrix products (a test holds it equal to
``torch.func.jacrev``). A ReLU network's Jacobian is piecewise constant: fine for an LTV-MPC.

* ``full``: x⁺ = n(x + T φ̇(x, u)), n renormalising the quaternion, so
  A = N (I + T ∂φ̇/∂x), B = N T ∂φ̇/∂u with N the Jacobian of n.
* ``residual``: x⁺ = F̄(x, u) + G out(x, u) with G mapping the corrected rows (velocity and
  body rates, read as accelerations) to the next state; the nominal part F̄ and its Jacobians
  come from the CasADi nominal model (:class:`~mpc_pinn.models.NominalModel`), so a residual
  PINN whose output layer is zero *is* the nominal model, bit for bit.

The network in use is replaced only between control steps, by :meth:`PINNModel.set_network`.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

from mpc_pinn.models import NominalModel
from mpc_pinn.pinn.network import PINN, Structure
from mpc_pinn.state import NX


class PINNModel:
    """A PINN as the MPC's prediction model.

    Args:
        net: The network (the learner swaps in new ones with :meth:`set_network`).
        horizon: Horizon length the nominal linearisation is compiled for.
        jit: Compile the nominal linearisation (``residual``).
    """

    def __init__(self, net: PINN, horizon: int = 20, jit: bool = True) -> None:
        self.dt = net.dt
        self.nominal = NominalModel(net.params, net.dt, "plant", net.substeps, horizon, jit)
        self._net = net
        self._g = self._output_map(net)

    @property
    def net(self) -> PINN:
        """The network in use."""
        return self._net

    def set_network(self, net: PINN) -> None:
        """Use ``net`` from the next call on (call between control steps only)."""
        self._net = net

    @property
    def disturbance_matrix(self) -> np.ndarray:
        """E (13, 3) of the nominal model: a constant acceleration's effect on the next state."""
        return self.nominal.disturbance_matrix

    @staticmethod
    def _output_map(net: PINN) -> np.ndarray:
        """G (13, 13): next-state change per unit of the network's (masked) output."""
        g = np.zeros((NX, NX))
        if net.structure is Structure.RESIDUAL:
            g[:, 7:10] = net.accel_matrix.numpy()
            g[10:13, 10:13] = net.dt * np.eye(3)
        else:
            g[:, :] = net.dt * np.eye(NX)
        return g

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state (13,) from ``x`` (13,) and thrusts ``u`` (4,, N)."""
        net = self._net
        nominal = None
        if net.structure is Structure.RESIDUAL:
            nominal = torch.as_tensor(self.nominal.step(x, u))
        with torch.inference_mode():
            out = net(
                torch.as_tensor(x), torch.as_tensor(u, dtype=torch.float64), nominal_next=nominal
            )
        return out.numpy()

    def network_jacobian(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network output (N, 13) and its exact Jacobian w.r.t. (x, u), (N, 13, 17)."""
        net = self._net
        with torch.inference_mode():
            x = torch.as_tensor(xs, dtype=torch.float64)
            u = torch.as_tensor(us, dtype=torch.float64)
            h = ((torch.cat((x, u), dim=-1) - net.in_mean) / net.in_std).to(torch.float32)
            lins = list(net.linears)
            jac = lins[0].weight.expand(h.shape[0], -1, -1)
            for lin_in, lin_next in itertools.pairwise(lins):
                z = lin_in(h)
                h = torch.relu(z)
                # Chain through D_l then the next layer: W_{l+1} D_l J.
                jac = torch.bmm(
                    lin_next.weight.expand(h.shape[0], -1, -1), (z > 0).unsqueeze(-1) * jac
                )
            raw = lins[-1](h).to(torch.float64)
            scale_out = (net.out_std * net.out_mask).unsqueeze(-1)
            jac = scale_out * jac.to(torch.float64) / net.in_std
            out = (raw * net.out_std + net.out_mean) * net.out_mask
        return out.numpy(), jac.numpy()

    def linearize(
        self, xs: np.ndarray, us: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Affine models along the horizon (see :class:`~mpc_pinn.models.PredictionModel`)."""
        net = self._net
        out, jac = self.network_jacobian(xs, us)
        g = self._g
        gj = np.einsum("ij,njk->nik", g, jac)
        if net.structure is Structure.RESIDUAL:
            a_nom, b_nom, c_nom = self.nominal.linearize(xs, us)
            gx, gu = gj[:, :, :NX], gj[:, :, NX:]
            # Written so that a zero network leaves (A, B, c) bit-identical to the nominal ones.
            c = c_nom + (
                out @ g.T - np.einsum("nij,nj->ni", gx, xs) - np.einsum("nij,nj->ni", gu, us)
            )
            return a_nom + gx, b_nom + gu, c
        y_raw = xs + out @ g.T
        a_raw = np.eye(NX) + gj[:, :, :NX]
        b_raw = gj[:, :, NX:]
        q = y_raw[:, 3:7]
        nq = np.linalg.norm(q, axis=1, keepdims=True)
        qn = q / nq
        # d(q/|q|)/dq = (I − q̂ q̂ᵀ) / |q|.
        nmat = np.tile(np.eye(NX), (len(xs), 1, 1))
        nmat[:, 3:7, 3:7] = (np.eye(4) - qn[:, :, None] * qn[:, None, :]) / nq[:, :, None]
        a = nmat @ a_raw
        b = nmat @ b_raw
        y = y_raw.copy()
        y[:, 3:7] = qn
        c = y - np.einsum("nij,nj->ni", a, xs) - np.einsum("nij,nj->ni", b, us)
        return a, b, c
