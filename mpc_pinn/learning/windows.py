"""Windows of consecutive samples, the unit the online learner tests and trains on.

A window is k consecutive samples (states (k, 13), inputs (k, nu)) with its target, the mean
derivative (y − x) / T over the window (estimation noise telescopes away), and its samples'
nominal derivatives. :class:`Windows` gathers the windows of the next batch; :class:`Reservoir`
keeps a bounded uniform sample of every window seen, for replay.
"""

from __future__ import annotations

import numpy as np
import torch

from mpc_pinn.vehicle.state import NU


class Windows:
    """Growable lists of data windows: k consecutive samples each, with targets (float64)."""

    def __init__(self) -> None:
        self.x: list[np.ndarray] = []  # (k, 13) states
        self.u: list[np.ndarray] = []  # (k, nu): thrusts, then any context
        self.target: list[np.ndarray] = []  # (13,) mean derivative target (y − x) / T
        self.nominal: list[np.ndarray] = []  # (k, 13) nominal mean derivatives
        self.first: list[int] = []  # stream index of the window's first sample

    def __len__(self) -> int:
        return len(self.x)

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """As float64 tensors: x (W, k, 13), u (W, k, nu), target (W, 13), nominal (W, k, 13)."""
        return tuple(
            torch.as_tensor(np.asarray(a), dtype=torch.float64)
            for a in (self.x, self.u, self.target, self.nominal)
        )


class Reservoir:
    """Bounded uniform sample of every window offered (reservoir sampling), as tensors.

    Each stored window keeps its derivative target and its samples' nominal derivatives,
    computed once when it is offered, so an update does not recompute them for the buffer.

    Args:
        capacity: Windows kept.
        rng: Source of the replacement draws.
        k: Samples per window.
        nu: Input columns per sample (the thrusts, then any context).
    """

    def __init__(self, capacity: int, rng: np.random.Generator, k: int = 1, nu: int = NU) -> None:
        self.capacity = capacity
        self.rng = rng
        self.seen = 0
        f64 = torch.float64
        self.x = torch.empty(0, k, 13, dtype=f64)
        self.u = torch.empty(0, k, nu, dtype=f64)
        self.target = torch.empty(0, 13, dtype=f64)
        self.nominal = torch.empty(0, k, 13, dtype=f64)

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def extend(
        self, x: torch.Tensor, u: torch.Tensor, target: torch.Tensor, nominal: torch.Tensor
    ) -> None:
        """Offer windows; each of the ``seen`` so far stays with probability capacity/seen."""
        fill = min(self.capacity - len(self), x.shape[0])
        if fill > 0:  # while not full, everything is kept: one concatenation
            self.x = torch.cat((self.x, x[:fill]))
            self.u = torch.cat((self.u, u[:fill]))
            self.target = torch.cat((self.target, target[:fill]))
            self.nominal = torch.cat((self.nominal, nominal[:fill]))
            self.seen += fill
        for i in range(max(fill, 0), x.shape[0]):
            self.seen += 1
            j = int(self.rng.integers(self.seen))
            if j < self.capacity:
                self.x[j], self.u[j] = x[i], u[i]
                self.target[j], self.nominal[j] = target[i], nominal[i]
