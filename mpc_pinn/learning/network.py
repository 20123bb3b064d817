"""The PINN: 17 inputs (state, thrusts) -> 13 outputs (a state derivative), an MLP.

A PINN may take ``context`` more inputs after the thrusts (:meth:`PINN.with_context`): the
model's motor thrusts at the start of the period, which, with the period's mean thrust, tell
the correction how fast the thrust is moving (so it can represent a motor constant that is off
instead of fitting it into other inputs). The physics uses the four thrusts only.

The hidden activation is ReLU by default (its exact Jacobian is the MPC's fast path,
:mod:`~mpc_pinn.learning.pinn_model`), or SiLU or tanh (:class:`Activation`).

Two structures behind one class:

* ``full`` (the source paper's): the network predicts the state's mean derivative over the
  control period, φ̇(x, u); the next state is x + T φ̇ (quaternion renormalised).
* ``residual``: the nominal model's discrete step F̄(x, u) plus a learned correction on the
  velocity and body-rate rows, read as a constant acceleration a (m/s²) and angular
  acceleration α (rad/s²) over the step: x_next = F̄(x, u) + E a + T e_ω α, with E the nominal
  model's disturbance matrix (so a moves position too, as a force would). The output layer starts
  at zero, so the residual network starts equal to the nominal model.

Both expose :meth:`PINN.derivative` (the mean derivative over the step, what the physics loss
constrains) and :meth:`PINN.forward` (the next state, what the data loss and the MPC use).
Inputs and outputs are normalised with statistics stored as buffers (so in checkpoints); the
layers compute in float32 (or in whatever dtype they are converted to), everything around them
in float64.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Callable

import torch
from torch import nn

from mpc_pinn.errors import ConfigError
from mpc_pinn.tables import Word
from mpc_pinn.vehicle.dynamics_torch import TorchDynamics
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX

#: Rows of the state derivative the residual structure corrects: velocity and body rates.
RESIDUAL_ROWS = tuple(range(7, 13))


class Structure(Word):
    """How the network's output becomes a prediction."""

    FULL = "full"
    """The network predicts the whole state derivative (the paper)."""
    RESIDUAL = "residual"
    """Nominal model plus a learned velocity / body-rate correction, starting at zero."""


class Activation(Word):
    """The hidden layers' activation."""

    RELU = "relu"
    """max(0, z): piecewise linear, so its Jacobian is exact and cheap to write out."""
    SILU = "silu"
    """z σ(z): smooth, ReLU-like for large |z|."""
    TANH = "tanh"
    """tanh(z): smooth and bounded."""


_ACTIVATION_FN: dict[Activation, Callable[[torch.Tensor], torch.Tensor]] = {
    Activation.RELU: torch.relu,
    Activation.SILU: nn.functional.silu,
    Activation.TANH: torch.tanh,
}


def accel_matrix(dt: float, substeps: int) -> torch.Tensor:
    """E (13, 3): the next-state change of a constant acceleration (m/s²) over one step, float64.

    The nominal model's disturbance matrix for the plant integrator with ``substeps``
    semi-implicit Euler substeps over ``dt`` s: Δp = h² n(n+1)/2 a, Δv = T a (h = T / n).
    """
    h = dt / substeps
    e = torch.zeros(NX, 3, dtype=torch.float64)
    e[0:3] = torch.eye(3, dtype=torch.float64) * h * h * substeps * (substeps + 1) / 2
    e[7:10] = torch.eye(3, dtype=torch.float64) * dt
    return e


def output_map(structure: Structure, dt: float, substeps: int) -> torch.Tensor:
    """G (13, 13): the next-state change per unit of a correction's output, float64.

    ``residual``: E a on position and velocity (output rows 7:10, m/s²), T α on the body rates
    (rows 10:13, rad/s²); ``full``: T I (the output is the mean state derivative).
    """
    g = torch.zeros(NX, NX, dtype=torch.float64)
    if structure is Structure.RESIDUAL:
        g[:, 7:10] = accel_matrix(dt, substeps)
        g[10:13, 10:13] = dt * torch.eye(3, dtype=torch.float64)
    else:
        g[:, :] = dt * torch.eye(NX, dtype=torch.float64)
    return g


def output_mask(structure: Structure) -> torch.Tensor:
    """(13,) float64: 1 on the output rows a ``structure`` uses, 0 elsewhere."""
    mask = torch.zeros(NX, dtype=torch.float64)
    if structure is Structure.RESIDUAL:
        mask[list(RESIDUAL_ROWS)] = 1.0
    else:
        mask[:] = 1.0
    return mask


def parse_structure(value: str, owner: str) -> Structure:
    """``value`` as a :class:`Structure`, else a ConfigError naming ``owner`` and the value."""
    try:
        return Structure(value)
    except ValueError:
        raise ConfigError(
            f"{owner} structure must be one of {[s.value for s in Structure]}, got {value!r}"
        ) from None


class PINN(nn.Module):
    """Physics-informed next-state predictor.

    Args:
        structure: ``"full"`` or ``"residual"``.
        hidden: Units per hidden layer.
        layers: Number of linear layers (hidden layers + 1).
        dt: Control period T the prediction spans, s.
        substeps: Semi-implicit Euler substeps of the nominal step (``residual``; and the
            nominal mean derivative used as the physics target).
        params: Vehicle parameters of the nominal model.
        activation: The hidden layers' activation, ``"relu"``, ``"silu"`` or ``"tanh"``.
        context: Context inputs after the four thrusts (0, or 4: the motor thrusts at the
            period's start, N); the nominal model ignores them.
    """

    def __init__(
        self,
        structure: str = Structure.FULL,
        hidden: int = 64,
        layers: int = 5,
        dt: float = 1.0 / 48.0,
        substeps: int = 5,
        params: CrazyflieParams = CRAZYFLIE,
        activation: str = Activation.RELU,
        context: int = 0,
    ) -> None:
        super().__init__()
        if context not in (0, NU):
            raise ConfigError(f"PINN context must be 0 or {NU} inputs, got {context!r}")
        self.context = context
        self.structure = parse_structure(structure, "PINN")
        try:
            self.activation = Activation(activation)
        except ValueError:
            raise ConfigError(
                f"PINN activation must be one of {[a.value for a in Activation]}, "
                f"got {activation!r}"
            ) from None
        if layers < 2 or hidden < 1:
            raise ConfigError(f"PINN needs layers >= 2 and hidden >= 1, got {layers}, {hidden}")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError(f"PINN dt must be > 0 s, got {dt!r}")
        self.hidden, self.n_layers, self.dt, self.substeps = hidden, layers, dt, substeps
        self.params = params
        n_in = NX + NU + context
        widths = [n_in] + [hidden] * (layers - 1) + [NX]
        self.linears = nn.ModuleList(
            nn.Linear(a, b, dtype=torch.float32) for a, b in itertools.pairwise(widths)
        )
        self.register_buffer("in_mean", torch.zeros(n_in, dtype=torch.float64))
        self.register_buffer("in_std", torch.ones(n_in, dtype=torch.float64))
        self.register_buffer("out_mean", torch.zeros(NX, dtype=torch.float64))
        self.register_buffer("out_std", torch.ones(NX, dtype=torch.float64))
        if self.structure is Structure.RESIDUAL:
            with torch.no_grad():
                self.linears[-1].weight.zero_()
                self.linears[-1].bias.zero_()
        self.register_buffer("out_mask", output_mask(self.structure))
        self.nominal = TorchDynamics(params)
        self.register_buffer("accel_matrix", accel_matrix(dt, substeps))

    @property
    def n_inputs_u(self) -> int:
        """Columns of the ``u`` this network takes: the 4 thrusts, then its context."""
        return NU + self.context

    def with_context(self, context: int = NU) -> PINN:
        """A copy taking ``context`` more inputs, with zero weights on them: it predicts the same.

        The context's normalisation is the thrusts' (it holds thrusts too), so once learning
        gives its weights a value they act on a scale like the thrusts'.
        """
        if self.context:
            raise ConfigError(f"this PINN already has {self.context} context inputs")
        wide = PINN(self.structure, self.hidden, self.n_layers, self.dt, self.substeps,
                    self.params, self.activation, context)  # fmt: skip
        state = self.state_dict()
        n = NX + NU
        with torch.no_grad():
            w0 = torch.zeros(self.hidden, n + context, dtype=state["linears.0.weight"].dtype)
            w0[:, :n] = state["linears.0.weight"]
            state["linears.0.weight"] = w0
            for key in ("in_mean", "in_std"):
                state[key] = torch.cat((state[key], state[key][NX:n][:context]))
        wide.load_state_dict(state)
        return wide

    def for_vehicle(self, params: CrazyflieParams) -> PINN:
        """A copy whose nominal part is the vehicle ``params``; weights and normalisation kept.

        The copy computes the same network output :meth:`network` (a function of the physical
        state and thrusts, N: the input normalisation is part of that function, stored with the
        weights, not derived from the parameters) and the physics uses ``params``: the
        ``residual`` structure's prediction is then ``params``' nominal step plus the same
        learned correction; a ``full`` network's prediction does not change (its parameters
        serve only the physics loss). Whether a checkpoint trained for other parameters may be
        flown so is :func:`~mpc_pinn.learning.checkpoint.fit_to_vehicle`'s decision.
        """
        net = copy.deepcopy(self)
        net.params = params
        net.nominal = TorchDynamics(params)
        return net

    # ------------------------------------------------------------------------------------------
    @property
    def hidden_linears(self) -> list[nn.Linear]:
        """The linear layers in order (for continual backprop)."""
        return list(self.linears)

    def set_normalization(
        self,
        in_mean: torch.Tensor,
        in_std: torch.Tensor,
        out_mean: torch.Tensor,
        out_std: torch.Tensor,
    ) -> None:
        """Set input (17 + context) and output (13) statistics; std entries floored at 1e-6."""
        with torch.no_grad():
            self.in_mean.copy_(in_mean)
            self.in_std.copy_(torch.clamp(in_std, min=1e-6))
            self.out_mean.copy_(out_mean * self.out_mask)
            self.out_std.copy_(torch.clamp(out_std, min=1e-6))

    def normalized_input(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The layers' input: (x, u) normalised, in the layers' dtype (float32), (..., 17)."""
        # Normalise in float64, run the layers in float32 (faster than float64 for layers this
        # small; the outputs need nothing like float32's 1e-7 relative precision), scale back
        # in float64. Layers converted to float64 (``net.linears.double()``) run in float64.
        z = (torch.cat((x, u), dim=-1) - self.in_mean) / self.in_std
        return z.to(self.linears[0].weight.dtype)

    def layers_forward(self, h: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The raw (normalised) output of the layers, and each hidden layer's activation.

        The hidden tensors are post-activation (what continual backprop measures).
        """
        act = _ACTIVATION_FN[self.activation]
        hidden: list[torch.Tensor] = []
        for lin in self.linears[:-1]:
            h = act(lin(h))
            hidden.append(h)
        return self.linears[-1](h), hidden

    def network(
        self, x: torch.Tensor, u: torch.Tensor, return_hidden: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
        """The raw network output in physical derivative units (masked rows zero).

        Args:
            x: States, (..., 13).
            u: Thrusts, N, (..., 4).
            return_hidden: Also return the post-activation outputs of each hidden layer.
        """
        raw, hidden = self.layers_forward(self.normalized_input(x, u))
        out = (raw.to(torch.float64) * self.out_std + self.out_mean) * self.out_mask
        return (out, hidden) if return_hidden else out

    def output_map(self) -> torch.Tensor:
        """G (13, 13): the next-state change per unit of :meth:`network`'s output, float64.

        ``residual``: E a on position and velocity, T α on the body rates; ``full``: T I.
        """
        return output_map(self.structure, self.dt, self.substeps)

    def derivative_map(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(M (13, 13), m0 (13,)) with φ̇ = base + raw M + m0, raw from :meth:`layers_forward`.

        ``base`` is the nominal derivative for ``residual`` and 0 for ``full``. The derivative is
        affine in the raw output, so training can fold everything after the layers into M.
        """
        g_t = self.output_map().T / self.dt
        return (self.out_std * self.out_mask)[:, None] * g_t, (self.out_mean * self.out_mask) @ g_t

    def nominal_step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The nominal model's next state F̄(x, u) (plant substeps; the thrusts, no context)."""
        return self.nominal.plant(x, u[..., :NU], self.dt, self.substeps)

    def nominal_derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The nominal model's mean derivative over the step, (F̄(x, u) − x) / T."""
        return (self.nominal_step(x, u) - x) / self.dt

    def derivative(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        return_hidden: bool = False,
        nominal_derivative: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
        """The model's mean state derivative over the step, φ̇(x, u), (..., 13).

        ``nominal_derivative`` may pass a precomputed :meth:`nominal_derivative` (it does not
        depend on the weights; training reuses it).
        """
        out, hidden = self.network(x, u, return_hidden=True)
        if self.structure is Structure.RESIDUAL:
            nom = (
                self.nominal_derivative(x, u) if nominal_derivative is None else nominal_derivative
            )
            out = nom + self._residual_effect(out) / self.dt
        return (out, hidden) if return_hidden else out

    def _residual_effect(self, out: torch.Tensor) -> torch.Tensor:
        """Next-state change of the correction: E a on p, v; T α on ω."""
        effect = out[..., 7:10] @ self.accel_matrix.T
        return effect + torch.nn.functional.pad(out[..., 10:13] * self.dt, (10, 0))

    def forward(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        return_hidden: bool = False,
        nominal_next: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
        """Predicted next state (..., 13), quaternion renormalised.

        ``nominal_next`` may pass a precomputed :meth:`nominal_step` (``residual`` only).
        """
        out, hidden = self.network(x, u, return_hidden=True)
        if self.structure is Structure.RESIDUAL:
            nom = self.nominal_step(x, u) if nominal_next is None else nominal_next
            nxt = nom + self._residual_effect(out)
        else:
            nxt = x + self.dt * out
        q = nxt[..., 3:7] / torch.linalg.vector_norm(nxt[..., 3:7], dim=-1, keepdim=True)
        nxt = torch.cat((nxt[..., 0:3], q, nxt[..., 7:13]), dim=-1)
        return (nxt, hidden) if return_hidden else nxt
