"""Adam with a step count per parameter element, for networks whose units get replaced.

:class:`UnitAdam` is ``torch.optim.Adam`` (L2 ``weight_decay``, no amsgrad) with one change:
its ``step`` state is a tensor of the parameter's shape, so every element has its own Adam
bias correction. Per element, with ``t`` that element's count of updates::

    t ← t + 1
    m ← β1·m + (1 − β1)·g
    v ← β2·v + (1 − β2)·g²
    w ← w − lr · m / (1 − β1^t) / (√v / √(1 − β2^t) + eps)

With every count equal this is torch's Adam (to float rounding). A unit replaced by continual
backprop (:class:`~mpc_pinn.learning.cbp.ContinualBackprop`) has its entries of every
parameter-shaped state tensor zeroed, ``step`` included, so its bias correction restarts
from its own count and its first update is about lr in size, as in Dohare et al.'s
``AdamGnT``. A zeroed element is exactly a fresh one: zero state and no state behave alike.

For speed, each parameter group's state lives in three flat buffers (``step``, ``exp_avg``,
``exp_avg_sq``, each concatenating the group's parameters) and ``self.state[p]`` holds views
of them, so in-place edits of the state (such as CBP's resets) reach the buffers. A step is
a handful of whole-group ops: the per-element factors that carry the bias corrections are
gathered, by count, from a table computed once per (betas, eps, dtype, device) up to the
count where both corrections round to 1 (a few tens of 1/(1 − β) steps, larger β), cheaper than
evaluating powers per element. State that was replaced rather than edited in place
(``state.clear()``, a new tensor assigned, :meth:`UnitAdam.load_state_dict`) is copied into
fresh buffers at the next step. Counts are stored in the parameters' dtype; in float32 they
stop growing at 2^24, after the corrections have become exactly 1 unless a β is within ~1e-6
of 1.

Rollback (undo some steps, e.g. a rejected update): :meth:`UnitAdam.snapshot` copies the
buffers and :meth:`UnitAdam.restore` copies them back. ``state_dict()`` is no snapshot: as
for every torch optimiser, its tensors *are* the live state and change with the next step
(deep-copy it to keep it). Torch's ``load_state_dict`` keeps the given tensors as the state
when dtype and device match, so a torch Adam restored twice from one state dict is stepping
the dict's own tensors after the first restore; :meth:`UnitAdam.load_state_dict` copies.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from mpc_pinn.errors import ConfigError, check_real

__all__ = ["UnitAdam", "UnitAdamSnapshot"]

#: State keys of a parameter, in buffer order.
_KEYS = ("step", "exp_avg", "exp_avg_sq")
#: Longest bias-correction table (counts); betas whose corrections need more use the formula.
_MAX_TABLE = 1 << 21


@dataclass(frozen=True)
class UnitAdamSnapshot:
    """Copies of a :class:`UnitAdam`'s state buffers, from :meth:`UnitAdam.snapshot`.

    Attributes:
        buffers: Per parameter group, flat copies of (step, exp_avg, exp_avg_sq).
    """

    buffers: tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor], ...]


@dataclass
class _Pack:
    """One parameter group's flat state buffers and the ``self.state`` entries viewing them."""

    params: list[torch.Tensor]
    states: list[dict[str, Any]]
    flat: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # step, exp_avg, exp_avg_sq
    views: tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]
    grad: torch.Tensor  # scratch: the gradients, flat
    grad_views: list[torch.Tensor]
    den: torch.Tensor  # scratch: the update's denominator
    den_views: list[torch.Tensor]
    index: torch.Tensor  # scratch: int32 table indices

    def current(self, params: list[torch.Tensor], state: dict[Any, Any]) -> bool:
        """Whether ``params`` and their state are still exactly the ones packed here."""
        if len(params) != len(self.params):
            return False
        steps, avgs, sqs = self.views
        for i, p in enumerate(params):
            s = state.get(p)
            if (
                p is not self.params[i]
                or s is not self.states[i]
                or s.get("step") is not steps[i]
                or s.get("exp_avg") is not avgs[i]
                or s.get("exp_avg_sq") is not sqs[i]
            ):
                return False
        return True


class UnitAdam(torch.optim.Optimizer):
    """Adam whose step counts, and so bias corrections, are per parameter element.

    Defaults and update are ``torch.optim.Adam``'s (see the module docstring); ``lr`` and
    ``betas`` may be changed in ``param_groups`` between steps.

    Args:
        params: Parameters or parameter groups, as for any torch optimiser. Every parameter
            of a group must be float32 or float64, of one dtype and device.
        lr: Learning rate ≥ 0 (parameter units per step, the size of a saturated update).
        betas: (β1, β2), each in [0, 1): decay rates of the first and second moments.
        eps: ≥ 0, added to the bias-corrected √v (gradient units).
        weight_decay: ≥ 0, L2 penalty coefficient added to the gradient (Adam's, not AdamW's).

    Raises:
        ConfigError: An argument is invalid; the message names it and its value.
    """

    def __init__(
        self,
        params: Iterable[torch.Tensor] | Iterable[dict[str, Any]],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 0.0,
    ) -> None:
        lr = check_real("lr", lr, 0.0, math.inf)
        eps = check_real("eps", eps, 0.0, math.inf)
        weight_decay = check_real("weight_decay", weight_decay, 0.0, math.inf)
        if not isinstance(betas, Sequence) or len(betas) != 2:
            raise ConfigError(f"betas must be a pair (beta1, beta2), got {betas!r}")
        b1 = check_real("betas[0]", betas[0], 0.0, 1.0, upper_open=True)
        b2 = check_real("betas[1]", betas[1], 0.0, 1.0, upper_open=True)
        defaults = {"lr": lr, "betas": (b1, b2), "eps": eps, "weight_decay": weight_decay}
        # Before super().__init__: it calls add_param_group.
        self._packs: list[_Pack | None] = []
        self._tables: dict[
            tuple[float, float, float, torch.dtype, torch.device], torch.Tensor | None
        ] = {}
        super().__init__(params, defaults)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a group (see ``torch.optim.Optimizer``); its parameters must share dtype/device.

        Raises:
            ConfigError: A parameter is not float32/float64, or dtypes or devices differ.
        """
        super().add_param_group(param_group)
        params = self.param_groups[-1]["params"]
        first = params[0]
        for i, p in enumerate(params):
            if p.dtype not in (torch.float32, torch.float64):
                raise ConfigError(
                    f"UnitAdam parameters must be float32 or float64, parameter {i} of group "
                    f"{len(self.param_groups) - 1} is {p.dtype}"
                )
            if p.dtype != first.dtype or p.device != first.device:
                raise ConfigError(
                    f"UnitAdam needs one dtype and device per group, parameter {i} of group "
                    f"{len(self.param_groups) - 1} is {p.dtype} on {p.device}, parameter 0 "
                    f"{first.dtype} on {first.device}"
                )

    # ------------------------------------------------------------------ the update

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """One Adam update of every parameter that has a gradient.

        Args:
            closure: Optional callable that re-evaluates the model and returns the loss.

        Returns:
            The closure's loss, or None.

        Raises:
            RuntimeError: A gradient is sparse.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for gi, group in enumerate(self.param_groups):
            pack = self._pack(gi)
            b1, b2 = group["betas"]
            lr, eps, wd = group["lr"], group["eps"], group["weight_decay"]
            grads = [p.grad for p in pack.params]
            dense = True
            for g in grads:
                if g is None:
                    dense = False
                elif g.is_sparse:
                    raise RuntimeError("UnitAdam does not support sparse gradients")
            step, avg, sq = pack.flat
            if dense:
                # Every parameter has a gradient (the usual case): whole-group ops.
                torch._foreach_copy_(pack.grad_views, grads)
                g = pack.grad
                if wd != 0.0:
                    torch._foreach_add_(pack.grad_views, pack.params, alpha=wd)
                self._denominator(step, avg, sq, g, b1, b2, eps, pack.den, pack.index)
                torch._foreach_addcdiv_(pack.params, pack.views[1], pack.den_views, value=-lr)
                continue
            # Some parameters lack a gradient: as torch's Adam, leave their state alone.
            steps, avgs, sqs = pack.views
            for i, p in enumerate(pack.params):
                g = grads[i]
                if g is None:
                    continue
                g = g.reshape(-1)
                if wd != 0.0:
                    g = g.add(p.reshape(-1), alpha=wd)
                den = torch.empty_like(g)
                index = torch.empty(g.shape, dtype=torch.int32, device=g.device)
                self._denominator(
                    steps[i].view(-1), avgs[i].view(-1), sqs[i].view(-1), g, b1, b2, eps,
                    den, index,
                )  # fmt: skip
                p.addcdiv_(avgs[i], den.view_as(p), value=-lr)
        return loss

    def _denominator(
        self,
        step: torch.Tensor,
        avg: torch.Tensor,
        sq: torch.Tensor,
        grad: torch.Tensor,
        b1: float,
        b2: float,
        eps: float,
        den: torch.Tensor,
        index: torch.Tensor,
    ) -> None:
        """Advance flat (t, m, v) by ``grad``; write (1 − β1^t)·(√v / √(1 − β2^t) + eps) to den.

        ``index`` is int32 scratch of the same length.
        """
        step.add_(1.0)
        avg.lerp_(grad, 1.0 - b1)
        sq.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
        torch.sqrt(sq, out=den)
        table = self._table(b1, b2, eps, den.dtype, den.device)
        if table is None:  # β too close to 1 for a table: the formula (slower)
            den.div_(torch.mul(step, math.log(b2)).expm1_().neg_().sqrt_()).add_(eps)
            if b1 > 0.0:  # β1 = 0: 1 − β1^t = 1
                den.mul_(torch.mul(step, math.log(b1)).expm1_().neg_())
            return
        # Beyond the table's end the corrections are exactly 1, its last column; the copy
        # truncates the (integral) float counts to int32. One gather of both rows is cheaper
        # than two.
        index.copy_(torch.clamp(step, max=table.shape[1] - 1))
        ratio, offset = table.index_select(1, index)
        torch.addcmul(offset, den, ratio, out=den)

    def _table(
        self, b1: float, b2: float, eps: float, dtype: torch.dtype, device: torch.device
    ) -> torch.Tensor | None:
        """Rows (1 − β1^s)/√(1 − β2^s) and eps·(1 − β1^s) for counts s = 0, 1, ….

        The denominator is √v·row0 + row1. The table ends where both corrections round to 1
        in ``dtype``; None if that takes more than ``_MAX_TABLE`` columns (β within ~1e-5 of
        1).
        """
        key = (b1, b2, eps, dtype, device)
        if key not in self._tables:
            # 1 − β^s rounds to 1 once β^s is below a quarter of the dtype's epsilon.
            tiny = torch.finfo(dtype).eps / 4.0
            n = max(
                2 if b == 0.0 else math.ceil(math.log(tiny) / math.log(b)) + 2 for b in (b1, b2)
            )
            if n > _MAX_TABLE:
                self._tables[key] = None
            else:
                # In float64 and then rounded, as torch's Adam computes its scalar corrections.
                s = torch.arange(n, dtype=torch.float64)
                bc1, bc2 = 1.0 - torch.pow(b1, s), 1.0 - torch.pow(b2, s)
                ratio = bc1 / torch.sqrt(bc2)
                ratio[0] = 0.0  # 0/0; a count is >= 1 when it is looked up
                self._tables[key] = torch.stack((ratio, eps * bc1)).to(dtype=dtype, device=device)
        return self._tables[key]

    # ------------------------------------------------------------------ packed state

    def _pack(self, gi: int) -> _Pack:
        """Group ``gi``'s buffers, rebuilt first if its state was replaced since packing."""
        params = self.param_groups[gi]["params"]
        while len(self._packs) <= gi:
            self._packs.append(None)
        pack = self._packs[gi]
        if pack is None or not pack.current(params, self.state):
            pack = self._packs[gi] = self._repack(params)
        return pack

    def _repack(self, params: list[torch.Tensor]) -> _Pack:
        """New flat buffers holding the parameters' current state (zeros where there is none).

        A scalar ``step`` (torch Adam's) is broadcast to every element; keys other than
        ``step``, ``exp_avg`` and ``exp_avg_sq`` are dropped.
        """
        sizes = [p.numel() for p in params]
        n, like = sum(sizes), params[0]
        flat = tuple(torch.zeros(n, dtype=like.dtype, device=like.device) for _ in _KEYS)
        views = tuple(
            [v.view_as(p) for v, p in zip(f.split(sizes), params, strict=True)] for f in flat
        )
        states = []
        for i, p in enumerate(params):
            old = self.state.get(p) or {}
            for key, v in zip(_KEYS, views, strict=True):
                if key in old:
                    v[i].copy_(torch.as_tensor(old[key]).to(dtype=p.dtype, device=p.device))
            state = {key: v[i] for key, v in zip(_KEYS, views, strict=True)}
            self.state[p] = state
            states.append(state)
        grad, den = (torch.empty(n, dtype=like.dtype, device=like.device) for _ in range(2))
        return _Pack(
            params=list(params),
            states=states,
            flat=flat,  # type: ignore[arg-type]
            views=views,  # type: ignore[arg-type]
            grad=grad,
            grad_views=[v.view_as(p) for v, p in zip(grad.split(sizes), params, strict=True)],
            den=den,
            den_views=[v.view_as(p) for v, p in zip(den.split(sizes), params, strict=True)],
            index=torch.empty(n, dtype=torch.int32, device=like.device),
        )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a state dict (see ``torch.optim.Optimizer``), *copying* its tensors.

        Unlike torch's optimisers, the loaded state never aliases ``state_dict``: the same
        dict can be loaded again later and gives the same state.
        """
        super().load_state_dict(state_dict)
        self._packs = [self._repack(g["params"]) for g in self.param_groups]

    # ------------------------------------------------------------------ rollback

    def snapshot(self) -> UnitAdamSnapshot:
        """Copies of the state (every count and moment), for :meth:`restore`.

        A parameter without state gets zero state first, which behaves exactly as none.
        Hyperparameters (``param_groups``) are not included.
        """
        return UnitAdamSnapshot(
            tuple(
                tuple(f.clone() for f in self._pack(gi).flat)  # type: ignore[misc]
                for gi in range(len(self.param_groups))
            )
        )

    def restore(self, snapshot: UnitAdamSnapshot) -> None:
        """Put back the state saved by :meth:`snapshot` (copied: the snapshot stays reusable).

        Args:
            snapshot: From :meth:`snapshot` of this optimiser (or one with groups of the same
                sizes, dtypes and devices).

        Raises:
            ConfigError: The snapshot does not fit the parameter groups.
        """
        if not isinstance(snapshot, UnitAdamSnapshot) or len(snapshot.buffers) != len(
            self.param_groups
        ):
            raise ConfigError(
                f"snapshot must be a UnitAdamSnapshot of {len(self.param_groups)} groups, got "
                f"{snapshot!r:.80}"
            )
        for gi, saved in enumerate(snapshot.buffers):
            pack = self._pack(gi)
            for key, dst, src in zip(_KEYS, pack.flat, saved, strict=True):
                if src.shape != dst.shape or src.dtype != dst.dtype:
                    raise ConfigError(
                        f"snapshot {key} of group {gi} is {src.dtype} {tuple(src.shape)}, the "
                        f"group needs {dst.dtype} {tuple(dst.shape)}"
                    )
            for dst, src in zip(pack.flat, saved, strict=True):
                dst.copy_(src)
