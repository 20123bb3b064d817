"""UnitAdam: torch Adam's update with per-element step counts, its state and its rollback."""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
import torch
from torch import nn

from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.adam import UnitAdam, UnitAdamSnapshot


def _mlp(dtype=torch.float32, seed: int = 0, sizes=(5, 16, 16, 3)) -> nn.Sequential:
    torch.manual_seed(seed)
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b, dtype=dtype), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def _loss(net: nn.Module, step: int, dtype) -> torch.Tensor:
    g = torch.Generator().manual_seed(1000 + step)
    x = torch.randn(32, 5, generator=g, dtype=dtype)
    y = torch.stack([x[:, 0] * x[:, 1], torch.sin(x[:, 2]), x[:, 3] - x[:, 4] ** 2], dim=1)
    return ((net(x) - y) ** 2).mean()


def _train(net: nn.Module, opt: torch.optim.Optimizer, steps: int, start: int = 0) -> None:
    dtype = next(net.parameters()).dtype
    for i in range(start, start + steps):
        opt.zero_grad()
        _loss(net, i, dtype).backward()
        opt.step()


def _reference_update(w, g, m, v, t, lr, b1, b2, eps):
    """Adam's per-element update in float64 numpy (after the count and moments advance)."""
    w, g, m, v, t = (np.asarray(a, dtype=np.float64) for a in (w, g, m, v, t))
    t = t + 1
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    return w - lr / (1 - b1**t) * m / (np.sqrt(v) / np.sqrt(1 - b2**t) + eps)


# ------------------------------------------------------------------ the update


@pytest.mark.parametrize(
    ("dtype", "kw", "rtol", "atol"),
    [
        (torch.float32, {}, 1e-5, 1e-6),
        (torch.float64, {}, 1e-12, 1e-14),
        (torch.float32, {"betas": (0.8, 0.99), "weight_decay": 0.1, "eps": 1e-6}, 1e-5, 1e-6),
    ],
)
def test_equal_counts_match_torch_adam(dtype, kw, rtol, atol) -> None:
    """Hundreds of steps of a training run track torch's Adam to float rounding."""
    nets = [_mlp(dtype) for _ in range(3)]
    opts = [
        torch.optim.Adam(nets[0].parameters(), lr=3e-3, foreach=False, **kw),
        torch.optim.Adam(nets[1].parameters(), lr=3e-3, foreach=True, **kw),
        UnitAdam(nets[2].parameters(), lr=3e-3, **kw),
    ]
    for i in range(300):
        for net, opt in zip(nets, opts, strict=True):
            _train(net, opt, 1, start=i)
    start = _mlp(dtype)
    for p_ref, p_foreach, p_unit, p0 in zip(*(n.parameters() for n in (*nets, start)), strict=True):
        assert (p_unit - p0).abs().max() > 0.01  # it trained
        torch.testing.assert_close(p_unit, p_ref, rtol=rtol, atol=atol)
        torch.testing.assert_close(p_foreach, p_ref, rtol=rtol, atol=atol)  # the yardstick
    for p in nets[2].parameters():
        step = opts[2].state[p]["step"]
        assert step.shape == p.shape and step.dtype == p.dtype
        assert torch.all(step == 300)


@pytest.mark.parametrize(
    ("dtype", "betas"),
    [
        (torch.float32, (0.9, 0.999)),
        (torch.float64, (0.9, 0.999)),
        (torch.float32, (0.0, 0.99)),
        (torch.float32, (0.9, 1 - 1e-6)),  # no table: the formula
    ],
)
def test_each_element_uses_its_own_count(dtype, betas) -> None:
    """Counts from 0 to past the correction tables' end, each element against Adam's formula."""
    rng = np.random.default_rng(0)
    n = 4000
    # Every count up to 300 (β1's table ends near 170), random ones to past β2's table end
    # (near 17 000 in float32, 37 000 in float64), a few far beyond.
    far = [17_000, 17_500, 37_000, 40_000, 500_000, 4_000_000, 15_000_000]
    counts = np.concatenate([np.arange(300), rng.integers(0, 60_000, n - 300 - len(far)), far])
    # Inputs representable in the dtype, so the reference sees what the optimiser sees.
    w0, g, m, v = (
        torch.tensor(a, dtype=dtype).double().numpy()
        for a in (
            rng.normal(size=n),
            rng.normal(size=n) * rng.choice([1e-6, 1e-2, 1.0], size=n),
            rng.normal(size=n) * 0.1,
            rng.uniform(0.0, 1.0, size=n) * rng.choice([1e-6, 1e-2, 1.0], size=n) ** 2,
        )
    )
    w = torch.nn.Parameter(torch.tensor(w0, dtype=dtype))
    opt = UnitAdam([w], lr=1e-2, betas=betas, eps=1e-8)
    w.grad = torch.tensor(g, dtype=dtype)
    opt.step()  # creates the state (and updates w, discarded below)
    with torch.no_grad():
        w.copy_(torch.tensor(w0, dtype=dtype))
        for key, value in (("step", counts), ("exp_avg", m), ("exp_avg_sq", v)):
            opt.state[w][key].copy_(torch.tensor(value, dtype=dtype))  # in place: the views
    opt.step()
    expected = _reference_update(w0, g, m, v, counts, 1e-2, *betas, 1e-8)
    # Rounding: relative to the update's size, plus a few ulps of w.
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    tol = rtol * np.abs(expected - w0) + 4 * torch.finfo(dtype).eps * np.abs(expected)
    err = np.abs(w.detach().double().numpy() - expected)
    assert np.all(err <= tol), (counts[np.argmax(err / tol)], np.max(err / tol))
    assert torch.equal(opt.state[w]["step"], torch.tensor(counts + 1, dtype=dtype))


def test_zeroed_entries_update_as_a_fresh_start() -> None:
    """Zeroing rows of all three state tensors makes those rows' next update Adam's first."""
    net = _mlp()
    opt = UnitAdam(net.parameters(), lr=1e-3)
    _train(net, opt, 50)
    w = net[0].weight
    with torch.no_grad():
        for key in ("step", "exp_avg", "exp_avg_sq"):
            opt.state[w][key][[2, 5]] = 0.0
    before = w.detach().clone()
    opt.zero_grad()
    _loss(net, 50, torch.float32).backward()
    g = w.grad.clone()
    opt.step()
    delta = w.detach() - before
    # Adam's first step: m̂ = g and √v̂ = |g|, so Δw = −lr·g/(|g| + eps).
    torch.testing.assert_close(delta[[2, 5]], -1e-3 * g[[2, 5]] / (g[[2, 5]].abs() + 1e-8))
    assert opt.state[w]["step"][[2, 5]].eq(1).all() and opt.state[w]["step"][0].eq(51).all()


def test_parameters_without_gradient_are_left_alone() -> None:
    nets = [_mlp(), _mlp()]
    opts = [torch.optim.Adam(nets[0].parameters(), foreach=False), UnitAdam(nets[1].parameters())]
    for net, opt in zip(nets, opts, strict=True):
        _train(net, opt, 5)
        opt.zero_grad()
        _loss(net, 5, torch.float32).backward()
        net[2].weight.grad = None  # as a frozen layer
        frozen = net[2].weight.detach().clone()
        opt.step()
        assert torch.equal(net[2].weight.detach(), frozen)
    state = opts[1].state
    assert torch.all(state[nets[1][2].weight]["step"] == 5)
    assert torch.all(state[nets[1][0].weight]["step"] == 6)
    for p, q in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ state and rollback


def test_replaced_state_is_repacked() -> None:
    """state.clear() is a fresh start; a tensor assigned into the state is used, not ignored."""
    nets = [_mlp(), _mlp()]
    opts = [UnitAdam(n.parameters()) for n in nets]
    _train(nets[0], opts[0], 20)
    opts[0].state.clear()
    nets[1].load_state_dict(nets[0].state_dict())
    _train(nets[0], opts[0], 5, start=20)
    _train(nets[1], opts[1], 5, start=20)  # a new optimiser from the same weights
    for p, q in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        assert torch.equal(p, q)
    w = nets[0][0].weight
    opts[0].state[w]["step"] = torch.full_like(w, 1000.0)
    _train(nets[0], opts[0], 1, start=25)
    assert torch.all(opts[0].state[w]["step"] == 1001)


def test_snapshot_restore_is_exact_and_reusable() -> None:
    net = _mlp()
    opt = UnitAdam(net.parameters(), lr=1e-3)
    _train(net, opt, 10)
    weights = copy.deepcopy(net.state_dict())
    snap = opt.snapshot()
    assert isinstance(snap, UnitAdamSnapshot)
    _train(net, opt, 7, start=10)
    reference = [p.detach().clone() for p in net.parameters()]
    ref_state = copy.deepcopy(opt.state_dict())
    for _ in range(2):  # the same snapshot twice: restore copies
        net.load_state_dict(weights)
        opt.state[net[0].weight]["step"].fill_(-3.0)  # in-place damage is undone too
        opt.restore(snap)
        _train(net, opt, 7, start=10)
        for p, q in zip(net.parameters(), reference, strict=True):
            assert torch.equal(p.detach(), q)
        for i, state in opt.state_dict()["state"].items():
            for key, value in state.items():
                assert torch.equal(value, ref_state["state"][i][key]), key
    with pytest.raises(ConfigError, match="snapshot"):
        UnitAdam(_mlp(sizes=(5, 8, 3)).parameters()).restore(snap)


def test_state_dict_aliasing_torch_vs_unit_adam() -> None:
    """What a rollback through state dicts needs: torch's load_state_dict keeps the tensors."""
    for make in (lambda p: torch.optim.Adam(p, fused=True), UnitAdam):
        net = _mlp()
        opt = make(net.parameters())
        _train(net, opt, 3)
        live = opt.state_dict()["state"][0]["exp_avg"]
        assert live is opt.state[net[0].weight]["exp_avg"]  # state_dict() is the live state
        saved = copy.deepcopy(opt.state_dict())
        kept = saved["state"][0]["exp_avg"].clone()
        opt.load_state_dict(saved)
        _train(net, opt, 1, start=3)
        aliased = not torch.equal(saved["state"][0]["exp_avg"], kept)
        # torch Adam steps the loaded dict's own tensors; UnitAdam copied them.
        assert aliased == (not isinstance(opt, UnitAdam))


def test_loads_a_torch_adam_state_dict() -> None:
    """Torch Adam's scalar step is broadcast: training continues as torch Adam's would."""
    nets = [_mlp(), _mlp()]
    opts = [torch.optim.Adam(n.parameters(), lr=3e-3, foreach=False) for n in nets]
    for net, opt in zip(nets, opts, strict=True):
        _train(net, opt, 40)
    unit = UnitAdam(nets[1].parameters(), lr=3e-3)
    unit.load_state_dict(opts[1].state_dict())
    _train(nets[0], opts[0], 40, start=40)
    _train(nets[1], unit, 40, start=40)
    assert torch.all(unit.state[nets[1][0].weight]["step"] == 80)
    for p, q in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"lr": -1e-3}, "lr"),
        ({"lr": float("nan")}, "lr"),
        ({"betas": (1.0, 0.999)}, r"betas\[0\]"),
        ({"betas": (0.9, -0.1)}, r"betas\[1\]"),
        ({"betas": (0.9,)}, "betas"),
        ({"eps": -1e-8}, "eps"),
        ({"weight_decay": -0.1}, "weight_decay"),
    ],
)
def test_bad_arguments_raise(kwargs, name) -> None:
    with pytest.raises(ConfigError, match=name):
        UnitAdam(_mlp().parameters(), **kwargs)


def test_bad_parameters_raise() -> None:
    with pytest.raises(ConfigError, match="float16"):
        UnitAdam([torch.zeros(3, dtype=torch.float16, requires_grad=True)])
    mixed = [torch.zeros(3, requires_grad=True), torch.zeros(2, dtype=torch.float64)]
    with pytest.raises(ConfigError, match="one dtype"):
        UnitAdam(mixed)
    # Different dtypes in different groups are fine.
    UnitAdam([{"params": [mixed[0]]}, {"params": [mixed[1]]}])
