"""Collocation points over the flight envelope, the physics loss and the data loss.

Both losses are measured in the network's normalised derivative units, so they weigh the rows of
the state alike: the physics loss compares the model's mean derivative over the step with the
nominal one plus a disturbance draw f̂; the data loss compares the predicted next state with the
measured one, divided by the step T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mpc_pinn.learning.config import Disturbance
from mpc_pinn.learning.network import PINN, Structure
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import NU

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Envelope:
    """The part of the state and input space the collocation points cover.

    Attributes:
        pos_low: Lower corner of the position box, m.
        pos_high: Upper corner of the position box, m.
        max_tilt_deg: Largest tilt of body z from world z, deg.
        max_yaw_deg: Largest |yaw|, deg.
        max_speed: Bound on each velocity component, m/s.
        max_rate: Bound on each body-rate component, rad/s.
        thrust_dev: Bound on each motor's deviation from the hover thrust, N.
    """

    pos_low: Vec3 = (-1.5, -1.0, 0.5)
    pos_high: Vec3 = (1.5, 1.5, 1.5)
    max_tilt_deg: float = 25.0
    max_yaw_deg: float = 15.0
    max_speed: float = 1.5
    max_rate: float = 4.0
    thrust_dev: float = 0.02


def sample_collocation(
    n: int,
    gen: torch.Generator,
    envelope: Envelope = Envelope(),
    params: CrazyflieParams = CRAZYFLIE,
    anchors: tuple[torch.Tensor, torch.Tensor] | None = None,
    anchor_fraction: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` collocation points (x (n, 13), u (n, w)), float64.

    A fraction ``anchor_fraction`` are flown states and inputs (``anchors``) perturbed by a
    tenth of the envelope; the rest are uniform over the envelope (tilt uniform in angle about a
    random horizontal axis, then a yaw). ``w`` is the anchors' input width (4 without them):
    the thrusts, then any context of a network that takes motor thrusts (its uniform points'
    motors are steady, at their thrust).
    """
    f64 = torch.float64
    n_anchor = 0 if anchors is None else round(n * anchor_fraction)
    m = n - n_anchor
    e = envelope
    lo, hi = torch.tensor(e.pos_low, dtype=f64), torch.tensor(e.pos_high, dtype=f64)
    pos = lo + (hi - lo) * torch.rand(m, 3, generator=gen, dtype=f64)
    tilt = math.radians(e.max_tilt_deg) * torch.rand(m, generator=gen, dtype=f64)
    axis_angle = 2 * math.pi * torch.rand(m, generator=gen, dtype=f64)
    yaw = math.radians(e.max_yaw_deg) * (2 * torch.rand(m, generator=gen, dtype=f64) - 1)
    # q = q_yaw ⊗ q_tilt, with the tilt about the horizontal axis (cos a, sin a, 0).
    ct, st = torch.cos(tilt / 2), torch.sin(tilt / 2)
    cy, sy = torch.cos(yaw / 2), torch.sin(yaw / 2)
    ax, ay = torch.cos(axis_angle), torch.sin(axis_angle)
    qt = torch.stack((ct, st * ax, st * ay, torch.zeros_like(ct)), dim=-1)
    qw, qx, qy, qz = qt.unbind(-1)
    quat = torch.stack(
        (cy * qw - sy * qz, cy * qx - sy * qy, cy * qy + sy * qx, cy * qz + sy * qw), dim=-1
    )
    vel = e.max_speed * (2 * torch.rand(m, 3, generator=gen, dtype=f64) - 1)
    rate = e.max_rate * (2 * torch.rand(m, 3, generator=gen, dtype=f64) - 1)
    x = torch.cat((pos, quat, vel, rate), dim=-1)
    u = params.hover_thrust + e.thrust_dev * (2 * torch.rand(m, NU, generator=gen, dtype=f64) - 1)
    width = NU if anchors is None else anchors[1].shape[-1]
    if width > NU:
        u = torch.cat((u, u[:, : width - NU]), dim=-1)
    if n_anchor:
        assert anchors is not None
        ax_, au_ = anchors
        idx = torch.randint(0, ax_.shape[0], (n_anchor,), generator=gen)
        xa = ax_[idx].clone()
        scale = torch.tensor(
            [0.1] * 3 + [0.03] * 4 + [0.1 * e.max_speed] * 3 + [0.1 * e.max_rate] * 3, dtype=f64
        )
        xa = xa + scale * torch.randn(n_anchor, 13, generator=gen, dtype=f64)
        xa[:, 3:7] = xa[:, 3:7] / torch.linalg.vector_norm(xa[:, 3:7], dim=-1, keepdim=True)
        ua = au_[idx] + 0.1 * e.thrust_dev * torch.randn(n_anchor, width, generator=gen, dtype=f64)
        x, u = torch.cat((x, xa)), torch.cat((u, ua))
    return x, torch.clamp(u, 0.0, params.max_thrust)


class CollocationPool:
    """Collocation points with their nominal derivatives computed once.

    The nominal model does not depend on the weights, so the physics target of a point is
    computed once and only the disturbance draw f̂ is new at every use.

    Args:
        net: Network whose nominal model gives the targets.
        x: States, (n, 13).
        u: Inputs, (n, nu): thrusts (N), then any context.
    """

    def __init__(self, net: PINN, x: torch.Tensor, u: torch.Tensor) -> None:
        self.x, self.u = x, u
        with torch.no_grad():
            self.nominal_derivative = net.nominal_derivative(x, u)

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def sample(
        self, n: int, gen: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``n`` random points: (x, u, nominal derivative)."""
        idx = torch.randint(0, len(self), (n,), generator=gen)
        return self.x[idx], self.u[idx], self.nominal_derivative[idx]


def physics_loss(
    net: PINN,
    x: torch.Tensor,
    u: torch.Tensor,
    nominal_derivative: torch.Tensor,
    disturbance: Disturbance,
    gen: torch.Generator,
    return_hidden: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
    """Mean squared normalised gap between φ̇(x, u) and f̄ + f̂, with a fresh draw of f̂."""
    target = physics_targets(net, nominal_derivative, disturbance, gen)
    return derivative_loss(net, x, u, target, nominal_derivative, return_hidden)


def per_sample_derivative_loss(
    net: PINN,
    x: torch.Tensor,
    u: torch.Tensor,
    target: torch.Tensor,
    nominal_derivative: torch.Tensor | None = None,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Per-sample mean squared normalised derivative gap (n, 1), and the hidden activations."""
    pred, hidden = net.derivative(x, u, return_hidden=True, nominal_derivative=nominal_derivative)
    return (((pred - target) / net.out_std) ** 2).mean(dim=1, keepdim=True), hidden


class PrecomputedDerivativeLoss:
    """:func:`per_sample_derivative_loss` with all that does not depend on the weights done once.

    The mean derivative is affine in the layers' raw output (:meth:`PINN.derivative_map`), so
    the normalised gap is ``raw Mₛ − r`` with Mₛ = M / out_std and
    r = (target − base − m0) / out_std computed here for every sample, and the inputs are
    normalised here too. A training step then runs only the layers and a (13 × 13) product,
    all in float32 (a test holds it equal to :func:`per_sample_derivative_loss`).

    Args:
        net: The network (its normalisation buffers and structure; not its weights).
        x: States, (..., n, 13).
        u: Inputs, (..., n, nu): thrusts (N), then any context.
        target: Derivative targets, (..., n, 13).
        nominal_derivative: The nominal derivatives (``residual``), (..., n, 13).
    """

    def __init__(
        self,
        net: PINN,
        x: torch.Tensor,
        u: torch.Tensor,
        target: torch.Tensor,
        nominal_derivative: torch.Tensor | None = None,
    ) -> None:
        with torch.no_grad():
            self.inputs = net.normalized_input(x, u)
            m, m0 = net.derivative_map()
            base = 0.0
            if net.structure is Structure.RESIDUAL:
                base = (
                    net.nominal_derivative(x, u)
                    if nominal_derivative is None
                    else nominal_derivative
                )
            self.gap = ((target - base - m0) / net.out_std).to(torch.float32)
            self.m_scaled = (m / net.out_std).to(torch.float32)

    def __call__(
        self, net: PINN, index: int | slice | tuple = ()
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Per-sample loss (n, 1) of the samples ``[index]``, and the hidden activations."""
        raw, hidden = net.layers_forward(self.inputs[index])
        per_sample = ((raw @ self.m_scaled - self.gap[index]) ** 2).mean(dim=-1, keepdim=True)
        return per_sample, hidden


class WindowedDerivativeLoss:
    """Per-item derivative loss over windows of consecutive samples and single points, precomputed.

    A *window* is k consecutive samples of one flight; its target is the mean of their
    derivative targets (y − x) / T, and the model's prediction the mean of its derivatives at
    the k samples (each evaluated at its measured state, not rolled out). For a contiguous
    stream (each y is the next x) the target telescopes to (x_{t+k} − x_t) / (k T): the
    estimation noise of the states enters at the two ends only, k times smaller than in a
    one-step target, while the model is still fitted at every sample. Points (the physics
    loss's collocation points) are windows of one. As in :class:`PrecomputedDerivativeLoss`, the
    derivative is affine in the layers' raw output, so the mean over a window is taken on the raw
    output and everything that does not depend on the weights is done here.

    Args:
        net: The network (its normalisation buffers and structure; not its weights).
        windows: (x (..., W, k, 13), u (..., W, k, nu), target (..., W, 13), nominal
            derivatives (..., W, k, 13)), or None.
        points: (x (..., P, 13), u (..., P, nu), target (..., P, 13), nominal derivatives
            (..., P, 13)), or None.
    """

    def __init__(
        self,
        net: PINN,
        windows: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None,
        points: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        residual = net.structure is Structure.RESIDUAL
        inputs, gaps = [], []
        self.n_windows, self.k = 0, 1
        with torch.no_grad():
            m, m0 = net.derivative_map()
            if windows is not None:
                xw, uw, tw, nw = windows
                self.n_windows, self.k = xw.shape[-3], xw.shape[-2]
                inputs.append(net.normalized_input(xw, uw).flatten(-3, -2))
                base = nw.mean(dim=-2) if residual else 0.0
                gaps.append((tw - base - m0) / net.out_std)
            if points is not None:
                xp, up, tp, np_ = points
                inputs.append(net.normalized_input(xp, up))
                gaps.append((tp - (np_ if residual else 0.0) - m0) / net.out_std)
            self.inputs = torch.cat(inputs, dim=-2)
            self.gap = torch.cat(gaps, dim=-2).to(torch.float32)
            self.m_scaled = (m / net.out_std).to(torch.float32)

    def __call__(
        self, net: PINN, index: int | slice | tuple = ()
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Per-item loss (..., W + P, 1) of ``[index]`` (leading dims), and hidden activations.

        The hidden activations are per sample: (..., W k + P, width) per hidden layer.
        """
        raw, hidden = net.layers_forward(self.inputs[index])
        rows = self.n_windows * self.k
        if self.n_windows and self.k > 1:
            mean = raw[..., :rows, :].unflatten(-2, (self.n_windows, self.k)).mean(dim=-2)
            raw = torch.cat((mean, raw[..., rows:, :]), dim=-2)
        per_item = ((raw @ self.m_scaled - self.gap[index]) ** 2).mean(dim=-1, keepdim=True)
        return per_item, hidden


def derivative_loss(
    net: PINN,
    x: torch.Tensor,
    u: torch.Tensor,
    target: torch.Tensor,
    nominal_derivative: torch.Tensor | None = None,
    return_hidden: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
    """Mean squared normalised gap between φ̇(x, u) and ``target`` (one forward pass).

    Both losses are of this form: the physics target is f̄ + f̂, the data target the measured
    mean derivative (y − x) / T (the data loss before the quaternion is renormalised). Training
    concatenates both batches and calls this once.
    """
    per_sample, hidden = per_sample_derivative_loss(net, x, u, target, nominal_derivative)
    loss = per_sample.mean()
    return (loss, hidden) if return_hidden else loss


def physics_targets(
    net: PINN, nominal_derivative: torch.Tensor, disturbance: Disturbance, gen: torch.Generator
) -> torch.Tensor:
    """f̄ + f̂ for precomputed nominal derivatives, with a fresh draw of f̂ (force / mass)."""
    target = nominal_derivative.clone()
    n, dtype = nominal_derivative.shape[0], nominal_derivative.dtype
    mean = torch.tensor(disturbance.mean_n, dtype=dtype)
    noise = torch.randn(n, 3, generator=gen, dtype=dtype)
    target[:, 7:10] += (mean + disturbance.sigma_n * noise) / net.params.mass
    return target


def data_loss(
    net: PINN,
    x: torch.Tensor,
    u: torch.Tensor,
    y: torch.Tensor,
    return_hidden: bool = False,
    nominal_next: torch.Tensor | None = None,
) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
    """Mean squared normalised next-state error, (pred − y) / T in derivative units."""
    pred, hidden = net(x, u, return_hidden=True, nominal_next=nominal_next)
    loss = ((((pred - y) / net.dt) / net.out_std) ** 2).mean()
    return (loss, hidden) if return_hidden else loss
