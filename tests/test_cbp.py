"""Continual backprop: replacement invariants, optimiser-state reset, fresh units' step sizes,
rates, utility, seeding, checkpoints and rollback."""

from __future__ import annotations

import copy
import itertools
import math

import pytest
import torch
from torch import nn

from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.learning.adam import UnitAdam
from mpc_pinn.learning.cbp import CbpSnapshot, ContinualBackprop, dead_unit_fraction


class MLP(nn.Module):
    def __init__(self, sizes: tuple[int, ...] = (5, 16, 16, 3), dtype=torch.float64) -> None:
        super().__init__()
        self.linears = nn.ModuleList(
            nn.Linear(a, b, dtype=dtype) for a, b in itertools.pairwise(sizes)
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        hidden = []
        for lin in self.linears[:-1]:
            x = torch.relu(lin(x))
            hidden.append(x)
        return self.linears[-1](x), hidden


def _target(x: torch.Tensor) -> torch.Tensor:
    return torch.stack([x[:, 0] * x[:, 1], torch.sin(x[:, 2]), x[:, 3] - x[:, 4] ** 2], dim=1)


def _setup(
    seed: int = 0,
    dtype=torch.float64,
    opt_cls=torch.optim.Adam,
    gen_seed: int = 1,
    **cbp_kw,
):
    torch.manual_seed(seed)
    net = MLP(dtype=dtype)
    opt = opt_cls(net.parameters(), lr=1e-2, **cbp_kw.pop("opt_kw", {}))
    gen = torch.Generator().manual_seed(gen_seed)
    kw = {"replacement_rate": 1e-2, "maturity": 10, "decay": 0.99} | cbp_kw
    cbp = ContinualBackprop(list(net.linears), opt, generator=gen, **kw)
    return net, opt, cbp


def _train_step(net, opt, x):
    out, hidden = net(x)
    loss = ((out - _target(x)) ** 2).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()
    return [h.detach() for h in hidden]


def _batch(n: int = 32, dtype=torch.float64, seed: int = 123) -> torch.Tensor:
    return torch.randn(n, 5, dtype=dtype, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------ replacement invariants


def test_replacing_dead_units_leaves_output_exactly_unchanged() -> None:
    net, opt, cbp = _setup(replacement_rate=3 / 16, maturity=0)
    x = _batch()
    with torch.no_grad():
        # Kill units 2, 7, 11 of both hidden layers on this batch: zero utility, lowest û.
        for lin in net.linears[:-1]:
            lin.bias[[2, 7, 11]] = -1e3
    before, hidden = net(x)
    before = before.detach()
    old_w = [lin.weight.detach().clone() for lin in net.linears]
    n = cbp.step([h.detach() for h in hidden])  # optimiser has no state yet
    assert n == 6
    assert len(opt.state) == 0  # no state entries created as a side effect
    after, _ = net(x)
    assert torch.equal(after.detach(), before)
    for li, h in enumerate(hidden):
        replaced = (cbp.age(li) == 0).nonzero().squeeze(1)
        assert replaced.numel() == 3
        assert torch.all(h[:, replaced] == 0)  # only dead units were taken
        # ...and they really were re-drawn.
        assert not torch.equal(net.linears[li].weight[replaced], old_w[li][replaced])


def test_replacement_changes_output_only_by_removed_units() -> None:
    net, opt, cbp = _setup(replacement_rate=0.25, maturity=0)
    x = _batch()
    for _ in range(20):
        hidden = _train_step(net, opt, x)
    # Ablated reference: the same network with the replaced units' outgoing weights zeroed.
    ref = copy.deepcopy(net)
    before, _ = net(x)
    n = cbp.step(hidden)
    assert n == 8  # 0.25 · 16 per layer, the first replacements of this CBP
    with torch.no_grad():
        for li in range(2):
            rows = (cbp.age(li) == 0).nonzero().squeeze(1)
            ref.linears[li + 1].weight[:, rows] = 0.0
        after, _ = net(x)
        expected, _ = ref(x)
    assert torch.equal(after, expected)
    assert not torch.equal(after, before.detach())  # live units were removed


def test_ties_go_to_lowest_index_and_lowest_utility_first() -> None:
    torch.manual_seed(0)
    net = MLP(sizes=(2, 6, 2))
    opt = torch.optim.Adam(net.parameters())
    cbp = ContinualBackprop(list(net.linears), opt, replacement_rate=0.5, maturity=0, decay=0.5)
    with torch.no_grad():
        net.linears[1].weight.fill_(1.0)
    h = torch.tensor([[3.0, 0.0, 2.0, 0.0, 1.0, 5.0]], dtype=torch.float64)
    assert cbp.step([h]) == 3
    # Utilities 3, 0, 2, 0, 1, 5 (×2): the two zeros (1, 3), then the 1 (4).
    assert (cbp.age(0) == 0).nonzero().squeeze(1).tolist() == [1, 3, 4]


@pytest.mark.parametrize(
    ("dtype", "opt_cls", "opt_kw"),
    [
        (torch.float64, torch.optim.Adam, {}),
        (torch.float32, torch.optim.Adam, {}),
        (torch.float32, torch.optim.AdamW, {"amsgrad": True}),
        (torch.float32, UnitAdam, {}),
        (torch.float64, UnitAdam, {}),
    ],
)
def test_replaced_units_state_and_weights_reset(dtype, opt_cls, opt_kw) -> None:
    net, opt, cbp = _setup(
        dtype=dtype, opt_cls=opt_cls, opt_kw=opt_kw, replacement_rate=0.25, maturity=5
    )
    x = _batch(dtype=dtype)
    # The per-element state; UnitAdam's step counts are per element too.
    keys = ["exp_avg", "exp_avg_sq"] + (["max_exp_avg_sq"] if opt_kw.get("amsgrad") else [])
    keys += ["step"] if opt_cls is UnitAdam else []
    for _ in range(5):  # ages 1..5: nothing is mature yet
        assert cbp.step(_train_step(net, opt, x)) == 0
    hidden = _train_step(net, opt, x)
    params = [p for lin in net.linears for p in (lin.weight, lin.bias)]
    old_p = [p.detach().clone() for p in params]
    with torch.no_grad():  # dead units have zero moments: make every entry distinguishable
        for p in params:
            for k in keys:
                opt.state[p][k].uniform_(0.5, 1.0)
    old_s = [{k: opt.state[p][k].clone() for k in [*keys, "step"]} for p in params]

    assert cbp.step(hidden) == 8
    assert cbp.replaced_per_layer == [4, 4] and cbp.replaced_total == 8
    rows = [(cbp.age(li) == 0).nonzero().squeeze(1) for li in range(2)]
    assert [r.numel() for r in rows] == [4, 4]

    # Masks of the entries each replacement touches, per parameter (W0, b0, W1, b1, W2, b2).
    masks = [torch.zeros_like(p, dtype=torch.bool) for p in params]
    for li, r in enumerate(rows):
        masks[2 * li][r, :] = True
        masks[2 * li + 1][r] = True
        masks[2 * li + 2][:, r] = True
    for p, m, op, os in zip(params, masks, old_p, old_s, strict=True):
        state = opt.state[p]
        for k in keys:
            assert torch.all(state[k][m] == 0), k
            assert torch.equal(state[k][~m], os[k][~m]), k
        if "step" not in keys:
            assert torch.equal(state["step"], os["step"])  # torch's per-tensor counter stays
        assert torch.equal(p.detach()[~m], op[~m])  # untouched parameters

    for li, r in enumerate(rows):
        lin, nxt = net.linears[li], net.linears[li + 1]
        fresh = lin.weight.detach()[r]
        assert torch.all(fresh != old_p[2 * li][r])
        assert fresh.abs().max() <= 1.0 / math.sqrt(lin.in_features)
        assert torch.all(lin.bias[r] == 0)
        # Outgoing columns are 0, except entries that are also a fresh input row of a unit
        # replaced in the next hidden layer (those belong to that unit's new input weights).
        keep = torch.ones(nxt.out_features, dtype=torch.bool)
        if li + 1 < len(rows):
            keep[rows[li + 1]] = False
            assert torch.all(nxt.weight[~keep][:, r] != 0)
        assert torch.all(nxt.weight[keep][:, r] == 0)
        assert torch.all(cbp.utility(li)[r] == 0)
        assert cbp.age(li)[r].tolist() == [0] * 4
        others = torch.ones(16, dtype=torch.bool)
        others[r] = False
        assert torch.all(cbp.age(li)[others] == 6)


# ------------------------------------------------------------------ fresh units' step sizes


@pytest.mark.parametrize("opt_cls", [torch.optim.Adam, UnitAdam])
def test_first_update_of_a_replaced_unit(opt_cls) -> None:
    """The outgoing weights of a fresh unit: Adam's first step (≈ lr) only under UnitAdam."""
    lr, steps = 1e-2, 300
    net, opt, cbp = _setup(opt_cls=opt_cls, replacement_rate=0.0, maturity=0)
    x = _batch()
    for _ in range(steps):
        _train_step(net, opt, x)
    cbp = ContinualBackprop(list(net.linears), opt, replacement_rate=0.25, maturity=0, decay=0.9)
    assert cbp.step(_train_step(net, opt, x)) == 8
    rows = (cbp.age(0) == 0).nonzero().squeeze(1)
    w = net.linears[1].weight  # replaced unit i's outgoing weights: column i, zero now
    before = w.detach().clone()
    _train_step(net, opt, x)
    g = w.grad[:, rows].abs()
    assert int((g > 1e-4).sum()) >= 20  # live entries (a dead unit's column gets no gradient)
    step = (w.detach() - before)[:, rows].abs()
    b1, b2, eps = 0.9, 0.999, 1e-8
    if opt_cls is UnitAdam:  # a fresh start: m̂ = g, √v̂ = |g|
        expected = lr * g / (g + eps)
    else:  # fresh moments under the tensor's bias correction (step 302)
        t = steps + 2
        m_hat, v_hat = (1 - b1) * g / (1 - b1**t), (1 - b2) * g**2 / (1 - b2**t)
        expected = lr * m_hat / (v_hat.sqrt() + eps)
        assert float((expected / lr)[g > 1e-4].min()) > 1.5  # vs ≈ 1 under UnitAdam
    torch.testing.assert_close(step, expected, rtol=1e-6, atol=1e-12)


def _fresh_over_old_step_ratio(opt_cls, seed: int = 0) -> float:
    """Mean |Δw|/lr of fresh units' input weights over their first 100 steps, over old units'.

    The audit's measurement: 1000 plain steps (torch Adam's shared bias correction is then
    near 1), then CBP at a high rate with maturity 100, so a fresh unit lives its first 100
    steps; old units are those never replaced, over the same steps.
    """
    lr, width, maturity = 1e-3, 16, 100
    torch.manual_seed(seed)
    net = MLP(sizes=(5, width, width, 3), dtype=torch.float32)
    opt = opt_cls(net.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed + 1)

    def step() -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        x = torch.randn(32, 5, generator=gen)
        before = [lin.weight.detach().clone() for lin in net.linears[:-1]]
        hidden = _train_step(net, opt, x)
        moved = [
            (lin.weight.detach() - b).abs().mean(dim=1) / lr
            for lin, b in zip(net.linears[:-1], before, strict=True)
        ]  # per unit, this optimiser step only (before CBP redraws rows)
        return hidden, moved

    for _ in range(1000):
        step()
    cbp = ContinualBackprop(
        list(net.linears), opt, replacement_rate=3e-3, maturity=maturity, decay=0.99,
        generator=torch.Generator().manual_seed(seed + 2),
    )  # fmt: skip
    fresh = [torch.zeros(width, dtype=torch.bool) for _ in range(2)]
    sums = {"fresh": [0.0, 0], "old": [0.0, 0]}
    for _ in range(700):
        ages = [cbp.age(li) for li in range(2)]  # this step is a fresh unit's (age + 1)-th
        hidden, moved = step()
        for li in range(2):
            for name, mask in (("fresh", fresh[li] & (ages[li] < 100)), ("old", ~fresh[li])):
                sums[name][0] += float(moved[li][mask].sum())
                sums[name][1] += int(mask.sum())
        cbp.step(hidden)
        for li in range(2):
            fresh[li] |= cbp.age(li) == 0
    assert cbp.replaced_total >= 30
    assert sums["fresh"][1] >= 2000 and sums["old"][1] >= 2000  # unit-steps averaged
    return (sums["fresh"][0] / sums["fresh"][1]) / (sums["old"][0] / sums["old"][1])


@pytest.mark.parametrize("opt_cls", [torch.optim.Adam, UnitAdam])
def test_fresh_units_step_size_against_old_units(opt_cls) -> None:
    """Torch Adam gives a fresh unit several times an old unit's steps; UnitAdam about 1x."""
    ratio = _fresh_over_old_step_ratio(opt_cls)
    if opt_cls is UnitAdam:
        assert 0.5 <= ratio <= 2.0, ratio
    else:
        assert ratio >= 3.0, ratio


# ------------------------------------------------------------------ rates and utilities


def test_replacement_count_matches_rate() -> None:
    rho, m = 1e-2, 10
    net, opt, cbp = _setup(replacement_rate=rho, maturity=m)
    gen = torch.Generator().manual_seed(7)
    expected = [0.0, 0.0]
    for _ in range(3000):
        x = torch.randn(16, 5, dtype=torch.float64, generator=gen)
        ages = [cbp.age(li) for li in range(2)]
        for li in range(2):
            expected[li] += rho * int((ages[li] + 1 > m).sum())
        cbp.step(_train_step(net, opt, x))
    for li in range(2):
        assert expected[li] > 400  # many replacements happened, and ages were reset by them
        assert abs(cbp.replaced_per_layer[li] - expected[li]) <= 1.0
    assert cbp.replaced_total == sum(cbp.replaced_per_layer)


def test_utility_matches_hand_computation() -> None:
    eta = 0.9
    torch.manual_seed(0)
    net = MLP(sizes=(2, 3, 2))
    opt = torch.optim.Adam(net.parameters())
    cbp = ContinualBackprop(list(net.linears), opt, replacement_rate=0.0, maturity=0, decay=eta)
    w1 = torch.tensor([[1.0, -2.0, 0.5], [-3.0, 0.0, 0.25]], dtype=torch.float64)
    w2 = torch.tensor([[0.5, 1.0, -1.0], [0.5, -4.0, 0.0]], dtype=torch.float64)
    h1 = torch.tensor([[1.0, 0.0, 2.0], [3.0, 4.0, 0.0]], dtype=torch.float64)
    h2 = torch.tensor([[0.0, 2.0, 6.0]], dtype=torch.float64)
    with torch.no_grad():
        net.linears[1].weight.copy_(w1)
    cbp.step([h1])
    # mean |h| = (2, 2, 1); Σ|w| over outputs = (4, 2, 0.75) -> contribution (8, 4, 0.75).
    u1 = (1 - eta) * torch.tensor([8.0, 4.0, 0.75], dtype=torch.float64)
    torch.testing.assert_close(cbp.utility(0), u1 / (1 - eta), rtol=1e-12, atol=0)
    with torch.no_grad():  # "after the optimiser step": the new weights must be used
        net.linears[1].weight.copy_(w2)
    cbp.step([h2])
    # mean |h| = (0, 2, 6); Σ|w| = (1, 5, 1) -> contribution (0, 10, 6).
    u2 = eta * u1 + (1 - eta) * torch.tensor([0.0, 10.0, 6.0], dtype=torch.float64)
    torch.testing.assert_close(cbp.utility(0), u2 / (1 - eta**2), rtol=1e-12, atol=0)
    assert cbp.age(0).tolist() == [2, 2, 2]


def test_bias_correction_restarts_for_a_replaced_unit() -> None:
    eta = 0.9
    torch.manual_seed(0)
    net = MLP(sizes=(2, 3, 2))
    opt = torch.optim.Adam(net.parameters())
    cbp = ContinualBackprop(list(net.linears), opt, replacement_rate=1 / 3, maturity=1, decay=eta)
    with torch.no_grad():
        net.linears[1].weight.fill_(1.0)
    h = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    assert cbp.step([h]) == 0  # age 1: not mature
    assert cbp.step([h]) == 1  # unit 0 has the smallest utility
    assert cbp.age(0).tolist() == [0, 2, 2]
    with torch.no_grad():
        net.linears[1].weight.fill_(1.0)
    cbp.step([h])  # count 2/3: no replacement
    # Contribution per step is |h|·2 = (2, 4, 6); a constant input gives û = contribution once
    # the correction uses each unit's own age (unit 0 at age 1, the others at age 3).
    torch.testing.assert_close(
        cbp.utility(0), torch.tensor([2.0, 4.0, 6.0], dtype=torch.float64), rtol=1e-12, atol=0
    )


# ------------------------------------------------------------------ seeding and checkpoints


def _run(gen_seed: int, steps: int = 60) -> list[torch.Tensor]:
    net, opt, cbp = _setup(gen_seed=gen_seed, replacement_rate=0.1, maturity=2)
    x = _batch()
    for _ in range(steps):
        cbp.step(_train_step(net, opt, x))
    assert cbp.replaced_total > 50
    return [p.detach().clone() for p in net.parameters()]


def test_seeded_generator_reproduces_weights() -> None:
    a, b, c = _run(1), _run(1), _run(2)
    assert all(torch.equal(p, q) for p, q in zip(a, b, strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(a, c, strict=True))


def test_default_init_bound() -> None:
    torch.manual_seed(0)
    net = MLP(sizes=(400, 50, 2))
    opt = torch.optim.Adam(net.parameters())
    gen = torch.Generator().manual_seed(3)
    cbp = ContinualBackprop(
        list(net.linears), opt, replacement_rate=1.0, maturity=0, decay=0.9, generator=gen
    )
    cbp.step([torch.ones(1, 50, dtype=torch.float64)])
    w = net.linears[0].weight.detach()
    bound = 1.0 / math.sqrt(400)
    assert w.abs().max() <= bound and w.abs().max() > 0.99 * bound
    assert abs(float(w.mean())) < 0.02 * bound


def test_custom_init_is_used() -> None:
    torch.manual_seed(0)
    net = MLP(sizes=(3, 4, 2))
    opt = torch.optim.Adam(net.parameters())

    def init(layer: nn.Linear, rows: torch.Tensor) -> None:
        layer.weight[rows] = 7.0
        layer.bias[rows] = 5.0  # must be overridden: the bias of a new unit is 0

    with torch.no_grad():
        net.linears[1].weight.fill_(1.0)
    cbp = ContinualBackprop(
        list(net.linears), opt, replacement_rate=0.5, maturity=0, decay=0.9, init=init
    )
    cbp.step([torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)])
    rows = (cbp.age(0) == 0).nonzero().squeeze(1)
    assert rows.tolist() == [0, 1]
    assert torch.all(net.linears[0].weight[rows] == 7.0)
    assert torch.all(net.linears[0].bias[rows] == 0.0)


def test_state_dict_round_trip() -> None:
    net, opt, cbp = _setup(replacement_rate=0.05, maturity=3)
    x = _batch()
    for _ in range(30):
        cbp.step(_train_step(net, opt, x))
    state = cbp.state_dict()
    assert 0 < sum(state["count"]) < 2  # a fractional count is carried
    other = ContinualBackprop(list(net.linears), opt, replacement_rate=0.05, maturity=3, decay=0.99)
    other.load_state_dict(state)
    state["age"][0].fill_(-5)  # the loaded state is a copy
    for li in range(2):
        assert torch.equal(other.utility(li), cbp.utility(li))
        assert torch.equal(other.age(li), cbp.age(li))
    assert other.replaced_per_layer == cbp.replaced_per_layer
    assert other.state_dict()["count"] == cbp.state_dict()["count"]
    with pytest.raises(ConfigError, match="age"):
        other.load_state_dict(cbp.state_dict() | {"age": [torch.zeros(3), torch.zeros(16)]})


def test_eligibility_restored_from_a_state_dict_follows_the_ages() -> None:
    rho, m = 0.05, 3
    net, opt, cbp = _setup(replacement_rate=rho, maturity=m)
    x = _batch()
    for _ in range(25):  # replacements leave units of several ages below maturity
        cbp.step(_train_step(net, opt, x))
    assert any(bool(((cbp.age(li) > 0) & (cbp.age(li) <= m)).any()) for li in range(2))
    other = ContinualBackprop(list(net.linears), opt, replacement_rate=rho, maturity=m, decay=0.99)
    other.load_state_dict(cbp.state_dict())
    count = [float(c) for c in cbp.state_dict()["count"]]
    start = other.replaced_per_layer
    for _ in range(40):
        ages = [other.age(li) for li in range(2)]
        before = other.replaced_per_layer
        other.step(_train_step(net, opt, x))
        for li in range(2):
            count[li] += rho * int((ages[li] + 1 > m).sum())  # eligible after this step's aging
            k = int(count[li])
            count[li] -= k
            assert other.replaced_per_layer[li] - before[li] == k
    assert sum(other.replaced_per_layer) > sum(start)


# ------------------------------------------------------------------ rollback


def _observables(cbp: ContinualBackprop) -> tuple:
    return (
        [cbp.utility(li) for li in range(2)],
        [cbp.age(li) for li in range(2)],
        cbp.replaced_per_layer,
        cbp.replaced_total,
        cbp.state_dict()["count"],
    )


def _assert_same(a: tuple, b: tuple) -> None:
    for x, y in zip(a, b, strict=True):
        if isinstance(x, list) and x and isinstance(x[0], torch.Tensor):
            assert all(torch.equal(p, q) for p, q in zip(x, y, strict=True))
        else:
            assert x == y


@pytest.mark.parametrize("opt_cls", [torch.optim.Adam, UnitAdam])
@pytest.mark.parametrize("how", ["state_dict", "snapshot"])
def test_rollback_reproduces_a_cbp_that_never_took_the_steps(opt_cls, how) -> None:
    """Weights, optimiser and CBP rolled back: the next replacements and weights are those of a
    twin that never took the discarded steps (the replacement schedule after
    load_state_dict's rebuilt eligibility included)."""
    rho, m = 0.1, 4
    twins = [_setup(opt_cls=opt_cls, replacement_rate=rho, maturity=m) for _ in range(2)]
    gen = torch.Generator().manual_seed(5)
    xs = [torch.randn(32, 5, dtype=torch.float64, generator=gen) for _ in range(90)]
    for x in xs[:23]:  # both: units of many ages, some not yet mature, a fractional count
        for net, opt, cbp in twins:
            cbp.step(_train_step(net, opt, x))
    (net, opt, cbp), (net_b, opt_b, cbp_b) = twins
    assert any(bool(((cbp.age(li) > 0) & (cbp.age(li) <= m)).any()) for li in range(2))
    before = _observables(cbp)

    weights = copy.deepcopy(net.state_dict())
    cbp_gen = cbp._gen
    if how == "snapshot":
        saved_cbp = cbp.snapshot()
        saved_opt = opt.snapshot() if opt_cls is UnitAdam else copy.deepcopy(opt.state_dict())
    else:
        saved_cbp, gen_state = cbp.state_dict(), cbp_gen.get_state()
        saved_opt = copy.deepcopy(opt.state_dict())  # state_dict() is the live state
    replaced = cbp.replaced_total
    for x in xs[23:40]:  # the discarded steps, on other data
        cbp.step(_train_step(net, opt, x + 1.0))
    assert cbp.replaced_total > replaced + 10

    for attempt in range(2):  # twice from the same saved states: nothing consumed them
        net.load_state_dict(weights)
        if how == "snapshot":
            cbp.restore(saved_cbp)
            if opt_cls is UnitAdam:
                opt.restore(saved_opt)
            else:  # torch's load_state_dict keeps the tensors it is given: give it copies
                opt.load_state_dict(copy.deepcopy(saved_opt))
        else:
            cbp.load_state_dict(saved_cbp)
            cbp_gen.set_state(gen_state)
            opt.load_state_dict(copy.deepcopy(saved_opt))
        _assert_same(_observables(cbp), before)
        if attempt == 0:
            continue
        for x in xs[23:]:
            counts = (cbp.step(_train_step(net, opt, x)), cbp_b.step(_train_step(net_b, opt_b, x)))
            assert counts[0] == counts[1]
            _assert_same(_observables(cbp), _observables(cbp_b))
        assert cbp.replaced_total > replaced + 50
        for p, q in zip(net.parameters(), net_b.parameters(), strict=True):
            assert torch.equal(p, q)


def test_snapshot_is_a_copy_and_checked() -> None:
    net, opt, cbp = _setup(replacement_rate=0.1, maturity=2)
    x = _batch()
    for _ in range(10):
        cbp.step(_train_step(net, opt, x))
    snap = cbp.snapshot()
    assert isinstance(snap, CbpSnapshot)
    ages = cbp.age(0)
    cbp.step(_train_step(net, opt, x))
    assert torch.equal(snap.age[0], ages)  # the snapshot does not follow the CBP
    other = ContinualBackprop(list(net.linears), opt, replacement_rate=0.1, maturity=3, decay=0.9)
    with pytest.raises(ConfigError, match="maturity"):
        other.restore(snap)
    no_gen = ContinualBackprop(list(net.linears), opt, replacement_rate=0.1, maturity=2, decay=0.9)
    with pytest.raises(ConfigError, match="generator"):
        no_gen.restore(snap)
    with pytest.raises(ConfigError, match="CbpSnapshot"):
        cbp.restore(cbp.state_dict())  # type: ignore[arg-type]


# ------------------------------------------------------------------ validation and metric


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"replacement_rate": -0.1}, "replacement_rate"),
        ({"replacement_rate": 1.5}, "replacement_rate"),
        ({"replacement_rate": float("nan")}, "replacement_rate"),
        ({"maturity": -1}, "maturity"),
        ({"maturity": 2.5}, "maturity"),
        ({"decay": 1.0}, "decay"),
        ({"decay": -0.01}, "decay"),
        ({"init": 3}, "init"),
        ({"generator": "seed"}, "generator"),
    ],
)
def test_bad_arguments_raise(kwargs, name) -> None:
    net = MLP()
    opt = torch.optim.Adam(net.parameters())
    kw = {"replacement_rate": 1e-2, "maturity": 10, "decay": 0.99} | kwargs
    with pytest.raises(ConfigError, match=name):
        ContinualBackprop(list(net.linears), opt, **kw)


def test_bad_layers_and_optimizer_raise() -> None:
    net = MLP()
    opt = torch.optim.Adam(net.parameters())
    kw = {"replacement_rate": 1e-2, "maturity": 10, "decay": 0.99}
    with pytest.raises(ConfigError, match="linears"):
        ContinualBackprop([net.linears[0]], opt, **kw)
    with pytest.raises(ConfigError, match=r"linears\[1\].in_features"):
        ContinualBackprop([net.linears[0], net.linears[0]], opt, **kw)
    with pytest.raises(ConfigError, match="optimizer"):
        ContinualBackprop(list(net.linears), torch.optim.Adam(MLP().parameters()), **kw)


def test_step_rejects_bad_hidden() -> None:
    _, _, cbp = _setup()
    with pytest.raises(InputError, match="2 tensors"):
        cbp.step([torch.zeros(4, 16)])
    with pytest.raises(InputError, match=r"hidden\[1\]"):
        cbp.step([torch.zeros(4, 16), torch.zeros(4, 15)])


def test_dead_unit_fraction() -> None:
    h0 = torch.tensor([[0.0, 1.0, 0.0], [0.0, 2.0, 0.0]])
    h1 = torch.tensor([[0.0, 0.0], [3.0, 0.0]])
    assert dead_unit_fraction([h0, h1]) == pytest.approx(3 / 5)
    assert dead_unit_fraction([torch.ones(2, 4)]) == 0.0
    with pytest.raises(InputError):
        dead_unit_fraction([])
