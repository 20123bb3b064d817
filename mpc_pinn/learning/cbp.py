"""Continual backpropagation (Dohare et al., Nature 2024) as an optimiser-side object.

Continual backpropagation (CBP) keeps a network plastic under a never-ending stream of data by
reinitialising, at a small rate, the hidden units that contribute least to its output. It works
alongside an ordinary optimiser: call :meth:`ContinualBackprop.step` right after every
``optimizer.step()`` with the post-activation hidden outputs of that iteration's forward pass.

Per hidden layer and call, every unit ages by one step and its *contribution utility*

    u ← η·u + (1 − η)·mean_batch(|h_i|)·Σ_k |w_ki|

is updated, where ``w_ki`` are the unit's outgoing weights (taken after the optimiser step).
Units older than the maturity threshold ``m`` are eligible; ``ρ · n_eligible`` replacements
accumulate in a fractional counter, and each whole replacement reinitialises the eligible unit
with the smallest bias-corrected utility ``û = u / (1 − η^age)``: fresh input weights, input
bias 0, outgoing weights 0, utility 0, age 0. The zero outgoing weights mean the *new* unit does
not affect the output; the output changes only by the removed unit's contribution, which is
the smallest of the eligible units' (zero for a dead unit). The optimiser's per-element state of
the replaced weights is reset too: with :class:`~mpc_pinn.learning.adam.UnitAdam` that includes
the per-element step counts, so a fresh unit's Adam bias correction starts from its own count.

Rollback (undo some steps, e.g. an update an acceptance gate rejects): :meth:`snapshot` and
:meth:`restore`, alongside the network's weights and the optimiser's state
(:meth:`UnitAdam.snapshot <mpc_pinn.learning.adam.UnitAdam.snapshot>`).

Layout: ``linears[l]`` maps hidden layer ``l − 1`` (the input for ``l = 0``) to hidden layer
``l``, with an activation (ReLU, SiLU, tanh) after every linear but the last (the output
layer). Hidden unit ``i`` of layer ``l`` has input weights ``linears[l].weight[i, :]``, input
bias ``linears[l].bias[i]`` and outgoing weights ``linears[l + 1].weight[:, i]``.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mpc_pinn.errors import ConfigError, InputError, check_real

__all__ = ["CbpSnapshot", "ContinualBackprop", "InitFn", "dead_unit_fraction"]

#: ``init(layer, rows)`` overwrites, in place and under ``torch.no_grad()``, the rows ``rows``
#: (int64 indices) of ``layer.weight`` with fresh input weights. The bias is zeroed afterwards
#: by :class:`ContinualBackprop`, whatever ``init`` does to it.
InitFn = Callable[[nn.Linear, torch.Tensor], None]


@dataclass(frozen=True)
class CbpSnapshot:
    """Everything a :class:`ContinualBackprop` carries from step to step, from its snapshot().

    Attributes:
        widths: Hidden layer widths of the CBP it was taken from.
        maturity: That CBP's maturity m (the eligibility times below depend on it).
        utility: Raw running utilities u per hidden layer (copies).
        age: Unit ages per hidden layer, int64 (copies).
        count: Fractional replacement counters per layer.
        replaced: Units replaced per layer.
        t: Steps taken, the clock of ``maturing``.
        n_eligible: Units older than m per layer.
        maturing: Per layer, (step at which they turn eligible, count) of the younger units.
        generator: The generator's state (a copy), None if the CBP has no generator.
    """

    widths: tuple[int, ...]
    maturity: int
    utility: tuple[torch.Tensor, ...]
    age: tuple[torch.Tensor, ...]
    count: tuple[float, ...]
    replaced: tuple[int, ...]
    t: int
    n_eligible: tuple[int, ...]
    maturing: tuple[tuple[tuple[int, int], ...], ...]
    generator: torch.Tensor | None


class ContinualBackprop:
    """Generate-and-test unit replacement run after each optimiser step.

    Args:
        linears: The network's linear layers in forward order (at least 2); all but the last
            are followed by an activation, whose outputs are the hidden layers.
            ``linears[l + 1]`` must take ``linears[l].out_features`` inputs.
        optimizer: Optimiser owning the weights (and biases) of every layer in ``linears``.
            Every state tensor with the shape of its parameter has the replaced entries zeroed.
            With :class:`~mpc_pinn.learning.adam.UnitAdam` (recommended) those are
            ``exp_avg``, ``exp_avg_sq`` and the per-element ``step``: a fresh unit is a fresh
            Adam start, bias-corrected by its own step count, and its first update is ≈ lr in
            size, as with Dohare et al.'s ``AdamGnT``. ``torch.optim.Adam`` / ``AdamW`` have
            their moments (and amsgrad's ``max_exp_avg_sq``) zeroed, but their ``step`` is
            one scalar per parameter tensor and is left alone: a fresh unit's moments restart
            from 0 under the tensor's (≈1) bias correction, so its first updates are larger
            than lr, ≈ lr·(1 − β1^n)/√(1 − β2^n) at its n-th step for a steady gradient
            (default betas: 3.2 lr at the first, up to 6.5 lr around the tenth).
        replacement_rate: ρ in [0, 1], replacements per eligible unit per step (e.g. 1e-4 for
            online learning, 1e-2 offline).
        maturity: m >= 0, steps a unit must exceed (age > m) before it may be replaced.
        decay: η in [0, 1), decay rate of the running utility per step.
        init: How to draw fresh input weights (see :data:`InitFn`). ``None``: PyTorch's default
            ``nn.Linear`` weight distribution, U(−b, b) with b = 1/√fan_in (what
            ``kaiming_uniform_(a=√5)`` gives), drawn from ``generator``.
        generator: Source of the default ``init``'s draws, on the weights' device; seed it for
            reproducible runs. ``None``: torch's global generator. Not part of
            :meth:`state_dict` (checkpoint it yourself if runs must resume bit-identically);
            :meth:`snapshot` does include it.

    Raises:
        ConfigError: An argument is invalid; the message names it and its value.
    """

    def __init__(
        self,
        linears: Sequence[nn.Linear],
        optimizer: torch.optim.Optimizer,
        replacement_rate: float,
        maturity: int,
        decay: float,
        init: InitFn | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        self._linears = _check_linears(linears)
        self._rho = check_real("replacement_rate", replacement_rate, 0.0, 1.0, upper_open=False)
        self._eta = check_real("decay", decay, 0.0, 1.0, upper_open=True)
        if (
            isinstance(maturity, bool)
            or not isinstance(maturity, numbers.Integral)
            or int(maturity) < 0
        ):
            raise ConfigError(f"maturity must be an integer >= 0 steps, got {maturity!r}")
        self._maturity = int(maturity)
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise ConfigError(f"optimizer must be a torch.optim.Optimizer, got {optimizer!r}")
        owned = {id(p) for group in optimizer.param_groups for p in group["params"]}
        for j, lin in enumerate(self._linears):
            for name, p in (("weight", lin.weight), ("bias", lin.bias)):
                if p is not None and id(p) not in owned:
                    raise ConfigError(f"optimizer does not own linears[{j}].{name}")
        self._opt = optimizer
        if init is not None and not callable(init):
            raise ConfigError(f"init must be callable or None, got {init!r}")
        self._init: InitFn = init if init is not None else self._default_init
        if generator is not None:
            if not isinstance(generator, torch.Generator):
                raise ConfigError(f"generator must be a torch.Generator or None, got {generator!r}")
            for j, lin in enumerate(self._linears[:-1]):
                if lin.weight.device.type != generator.device.type:
                    raise ConfigError(
                        f"generator is on device {generator.device}, linears[{j}].weight on "
                        f"{lin.weight.device}"
                    )
        self._gen = generator

        hidden = self._linears[:-1]
        self._widths = tuple(lin.out_features for lin in hidden)
        # Running (not bias-corrected) utility in the layer's dtype; ages as int64 step counts.
        self._u = [
            torch.zeros(w, dtype=lin.weight.dtype, device=lin.weight.device)
            for w, lin in zip(self._widths, hidden, strict=True)
        ]
        self._age = [
            torch.zeros(w, dtype=torch.int64, device=lin.weight.device)
            for w, lin in zip(self._widths, hidden, strict=True)
        ]
        self._count = [0.0] * len(self._widths)
        self._replaced = [0] * len(self._widths)
        # Eligibility kept as counts so a step needs no tensor reduction: per layer the number
        # of units with age > m, and (step at which they turn eligible, count) for the younger
        # ones, in ascending order; ``_t`` counts steps.
        self._t = 0
        self._n_eligible = [0] * len(self._widths)
        self._maturing: list[deque[tuple[int, int]]] = [
            deque([(self._maturity + 1, w)]) for w in self._widths
        ]

    # ------------------------------------------------------------------ read-only attributes

    @property
    def replacement_rate(self) -> float:
        """ρ, replacements per eligible unit per step."""
        return self._rho

    @property
    def maturity(self) -> int:
        """m, steps a unit must exceed before it is eligible for replacement."""
        return self._maturity

    @property
    def decay(self) -> float:
        """η, per-step decay rate of the running utility."""
        return self._eta

    @property
    def widths(self) -> tuple[int, ...]:
        """Number of units of each hidden layer."""
        return self._widths

    @property
    def replaced_total(self) -> int:
        """Units replaced since construction (or as loaded), all hidden layers."""
        return sum(self._replaced)

    @property
    def replaced_per_layer(self) -> list[int]:
        """Units replaced since construction (or as loaded), per hidden layer (a copy)."""
        return list(self._replaced)

    def utility(self, layer: int) -> torch.Tensor:
        """Bias-corrected utility û = u / (1 − η^age) of hidden layer ``layer``.

        Args:
            layer: Hidden layer index l, 0 .. len(linears) − 2.

        Returns:
            A new tensor of shape (width_l,), in the layer's dtype; 0 for units of age 0.
        """
        self._check_layer(layer)
        return self._corrected(layer)

    def age(self, layer: int) -> torch.Tensor:
        """Age of each unit of hidden layer ``layer``, in CBP steps since it was created.

        Args:
            layer: Hidden layer index l, 0 .. len(linears) − 2.

        Returns:
            A copy, int64, shape (width_l,).
        """
        self._check_layer(layer)
        return self._age[layer].clone()

    # ------------------------------------------------------------------ the update

    def step(self, hidden: Sequence[torch.Tensor]) -> int:
        """Age units, update utilities and replace the least useful mature units.

        Call right after ``optimizer.step()``.

        Args:
            hidden: Post-activation outputs of every hidden layer from this iteration's forward
                pass, ``hidden[l]`` of shape (batch, width_l), len(linears) − 1 tensors.

        Returns:
            Number of units replaced by this call, all layers.

        Raises:
            InputError: ``hidden`` has the wrong number of tensors or a tensor the wrong shape.
        """
        if len(hidden) != len(self._widths):
            raise InputError(
                f"hidden must hold {len(self._widths)} tensors (one per hidden layer), "
                f"got {len(hidden)}"
            )
        for j, (h, w) in enumerate(zip(hidden, self._widths, strict=True)):
            if h.ndim != 2 or h.shape[1] != w or h.shape[0] < 1:
                raise InputError(
                    f"hidden[{j}] must have shape (batch >= 1, {w}), got {tuple(h.shape)}"
                )
        replaced = 0
        self._t += 1
        with torch.no_grad():
            # Ascending order: layer l's utility reads linears[l + 1].weight before layer
            # l + 1's replacements refresh its rows, as if all utilities were computed first.
            for j, h in enumerate(hidden):
                replaced += self._step_layer(j, h)
        return replaced

    def _step_layer(self, j: int, h: torch.Tensor) -> int:
        age, u = self._age[j], self._u[j]
        age.add_(1)
        out_w = self._linears[j + 1].weight
        # u ← η u + (1 − η) mean|h| · Σ|w|, in as few small ops as possible (for tensors this
        # small abs().sum() is faster than vector_norm(ord=1)).
        u.mul_(self._eta).addcmul_(
            h.abs().sum(dim=0).to(u.dtype),
            out_w.abs().sum(dim=0).to(u.dtype),
            value=(1.0 - self._eta) / h.shape[0],
        )

        maturing = self._maturing[j]
        while maturing and maturing[0][0] <= self._t:
            self._n_eligible[j] += maturing.popleft()[1]
        if self._rho == 0.0:
            return 0
        n_eligible = self._n_eligible[j]
        if n_eligible == 0:
            return 0
        self._count[j] += self._rho * n_eligible
        k = min(int(self._count[j]), n_eligible)
        if k == 0:
            return 0
        self._count[j] -= k

        idx = (age > self._maturity).nonzero().squeeze(1)
        # Stable sort over ascending indices: ties go to the lowest index.
        order = torch.sort(self._corrected(j)[idx], stable=True).indices[:k]
        rows = idx[order]
        self._replace(j, rows)
        self._replaced[j] += k
        self._n_eligible[j] -= k
        self._maturing[j].append((self._t + self._maturity + 1, k))
        return k

    def _replace(self, j: int, rows: torch.Tensor) -> None:
        lin, nxt = self._linears[j], self._linears[j + 1]
        self._init(lin, rows)
        if lin.bias is not None:
            lin.bias.index_fill_(0, rows, 0.0)
        # Zero outgoing weights: the new unit leaves the network's output unchanged.
        nxt.weight.index_fill_(1, rows, 0.0)
        self._u[j].index_fill_(0, rows, 0.0)
        self._age[j].index_fill_(0, rows, 0)
        self._reset_state(lin.weight, 0, rows)
        if lin.bias is not None:
            self._reset_state(lin.bias, 0, rows)
        self._reset_state(nxt.weight, 1, rows)

    def _reset_state(self, p: torch.Tensor, dim: int, rows: torch.Tensor) -> None:
        """Zero entries ``rows`` along ``dim`` of every optimiser-state tensor shaped like ``p``.

        That is the per-element state: Adam's moments, and UnitAdam's ``step`` counts, so the
        replaced entries restart their bias correction. A scalar ``step`` (torch Adam's) has
        another shape and is left alone. A parameter without state is skipped (zero state and
        none are alike for UnitAdam; torch Adam creates all of it at the next step).
        """
        # .get: indexing the defaultdict would add an empty entry for a parameter with no state.
        state = self._opt.state.get(p)
        if not state:
            return
        for value in state.values():
            if isinstance(value, torch.Tensor) and value.shape == p.shape:
                value.index_fill_(dim, rows, 0.0)

    def _default_init(self, layer: nn.Linear, rows: torch.Tensor) -> None:
        w = layer.weight
        bound = 1.0 / math.sqrt(layer.in_features)
        fresh = torch.empty((rows.numel(), w.shape[1]), dtype=w.dtype, device=w.device)
        fresh.uniform_(-bound, bound, generator=self._gen)
        w.index_copy_(0, rows, fresh)

    def _corrected(self, j: int) -> torch.Tensor:
        age, u = self._age[j], self._u[j]
        denom = 1.0 - torch.pow(self._eta, age.to(u.dtype))
        # Units of age 0 have u = 0 and denominator 0: report 0 instead of NaN.
        return torch.where(age > 0, u / denom.clamp_min(torch.finfo(u.dtype).tiny), 0.0)

    def _check_layer(self, j: int) -> None:
        if isinstance(j, bool) or not isinstance(j, numbers.Integral):
            raise TypeError(f"hidden layer index must be an int, got {j!r}")
        if not 0 <= j < len(self._widths):
            raise IndexError(f"hidden layer index must be in [0, {len(self._widths)}), got {j}")

    # ------------------------------------------------------------------ rollback

    def snapshot(self) -> CbpSnapshot:
        """A copy of the whole state, for :meth:`restore`: cheap, meant for once per update.

        It holds utilities, ages, replacement counts, fractional counters, eligibility and the
        generator's state (if a generator was given; the global one is never touched).
        """
        return CbpSnapshot(
            widths=self._widths,
            maturity=self._maturity,
            utility=tuple(u.clone() for u in self._u),
            age=tuple(a.clone() for a in self._age),
            count=tuple(self._count),
            replaced=tuple(self._replaced),
            t=self._t,
            n_eligible=tuple(self._n_eligible),
            maturing=tuple(tuple(q) for q in self._maturing),
            generator=None if self._gen is None else self._gen.get_state(),
        )

    def restore(self, snapshot: CbpSnapshot) -> None:
        """Return to the state of :meth:`snapshot` exactly (copied: the snapshot stays reusable).

        With the weights and the optimiser's state restored too, the following steps are those
        of a CBP that never took the steps since the snapshot, replacements and draws included.

        Args:
            snapshot: From :meth:`snapshot` of this CBP (or one of the same widths and maturity).

        Raises:
            ConfigError: ``snapshot`` is not a CbpSnapshot of these widths and maturity, or has
                a generator state while this CBP has no generator.
        """
        if (
            not isinstance(snapshot, CbpSnapshot)
            or snapshot.widths != self._widths
            or snapshot.maturity != self._maturity
        ):
            raise ConfigError(
                f"snapshot must be a CbpSnapshot of widths {self._widths} and maturity "
                f"{self._maturity}, got {snapshot!r:.120}"
            )
        if snapshot.generator is not None and self._gen is None:
            raise ConfigError("snapshot holds a generator state but this CBP has no generator")
        for j in range(len(self._widths)):
            self._u[j].copy_(snapshot.utility[j])
            self._age[j].copy_(snapshot.age[j])
            self._maturing[j] = deque(snapshot.maturing[j])
        self._count = list(snapshot.count)
        self._replaced = list(snapshot.replaced)
        self._n_eligible = list(snapshot.n_eligible)
        self._t = snapshot.t
        if snapshot.generator is not None:
            self._gen.set_state(snapshot.generator)  # type: ignore[union-attr]

    # ------------------------------------------------------------------ checkpointing

    def state_dict(self) -> dict[str, Any]:
        """CBP's own state, for checkpointing alongside the network and the optimiser.

        A round trip through :meth:`load_state_dict` is exact (eligibility is rebuilt from the
        ages), so it also serves for rollback; :meth:`snapshot` is the cheaper way and
        includes the generator.

        Returns:
            ``utility`` (raw running utilities u, not bias-corrected) and ``age``: lists of
            tensor copies per hidden layer; ``count``: accumulated fractional replacement
            counts per layer (floats); ``replaced_per_layer``: list of ints.
        """
        return {
            "utility": [u.clone() for u in self._u],
            "age": [a.clone() for a in self._age],
            "count": list(self._count),
            "replaced_per_layer": list(self._replaced),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the state saved by :meth:`state_dict` (values are copied).

        The step clock restarts at 0 and the eligibility queue is rebuilt from the ages (a unit
        of age a ≤ m turns eligible m + 1 − a steps later), which is the schedule the saved CBP
        would have followed.

        Args:
            state: As returned by :meth:`state_dict` of a CBP over layers of the same widths.

        Raises:
            ConfigError: A key is missing or a value has the wrong length or shape.
        """
        n = len(self._widths)
        for key in ("utility", "age", "count", "replaced_per_layer"):
            if key not in state:
                raise ConfigError(f"CBP state lacks key {key!r}")
            if len(state[key]) != n:
                raise ConfigError(f"CBP state {key!r} must have {n} entries, got {len(state[key])}")
        for j, w in enumerate(self._widths):
            for key in ("utility", "age"):
                shape = tuple(torch.as_tensor(state[key][j]).shape)
                if shape != (w,):
                    raise ConfigError(f"CBP state {key}[{j}] must have shape ({w},), got {shape}")
            if float(state["count"][j]) < 0.0 or int(state["replaced_per_layer"][j]) < 0:
                raise ConfigError(f"CBP state count / replaced_per_layer[{j}] must be >= 0")
        self._t = 0
        for j in range(n):
            self._u[j].copy_(torch.as_tensor(state["utility"][j]))
            self._age[j].copy_(torch.as_tensor(state["age"][j]))
            self._count[j] = float(state["count"][j])
            self._replaced[j] = int(state["replaced_per_layer"][j])
            age = self._age[j]
            self._n_eligible[j] = int((age > self._maturity).sum())
            young, counts = torch.unique(age[age <= self._maturity], return_counts=True)
            # A unit of age a turns eligible m + 1 − a steps from now: oldest first.
            self._maturing[j] = deque(
                (self._maturity + 1 - int(a), int(c))
                for a, c in zip(young.flip(0), counts.flip(0), strict=True)
            )


def dead_unit_fraction(hidden: Sequence[torch.Tensor]) -> float:
    """Fraction of hidden units that output zero for every sample of a batch.

    A plasticity metric: dead ReLU units get no gradient and no longer learn.

    Args:
        hidden: Post-activation outputs, one tensor of shape (batch >= 1, width_l) per layer.

    Returns:
        Dead units over all units of all layers, in [0, 1].

    Raises:
        InputError: ``hidden`` is empty or a tensor is not (batch >= 1, width >= 1).
    """
    if len(hidden) == 0:
        raise InputError("dead_unit_fraction needs at least one hidden layer")
    dead = 0
    total = 0
    for j, h in enumerate(hidden):
        if h.ndim != 2 or h.shape[0] < 1 or h.shape[1] < 1:
            raise InputError(
                f"hidden[{j}] must have shape (batch >= 1, width >= 1), got {tuple(h.shape)}"
            )
        dead += int((h == 0).all(dim=0).sum())
        total += h.shape[1]
    return dead / total


def _check_linears(linears: Sequence[nn.Linear]) -> list[nn.Linear]:
    layers = list(linears)
    if len(layers) < 2:
        raise ConfigError(f"linears must hold at least 2 nn.Linear layers, got {len(layers)}")
    for j, lin in enumerate(layers):
        if not isinstance(lin, nn.Linear):
            raise ConfigError(f"linears[{j}] must be an nn.Linear, got {type(lin).__name__}")
    for j in range(len(layers) - 1):
        if layers[j + 1].in_features != layers[j].out_features:
            raise ConfigError(
                f"linears[{j + 1}].in_features = {layers[j + 1].in_features} must equal "
                f"linears[{j}].out_features = {layers[j].out_features}"
            )
    return layers
