"""Linearising learned models: the exact ReLU path, the torch.func path, and user modules."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import torch
from torch import nn
from torch.func import jacrev, vmap

from mpc_pinn.control.mpc import MPCController, MPCSettings
from mpc_pinn.control.pid import PIDController
from mpc_pinn.control.qp import MPCConfig, OSQPSettings
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.flights import fly
from mpc_pinn.experiments.runner import run
from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
from mpc_pinn.learning.network import PINN
from mpc_pinn.learning.pinn_model import Correction, PINNModel
from mpc_pinn.world.scenario import load_scenario


@pytest.fixture(scope="module")
def states() -> tuple[np.ndarray, np.ndarray]:
    d = fly(load_scenario("lemniscate_wind").with_overrides(duration_s=3.0), PIDController)
    idx = np.linspace(0, len(d) - 1, 20).astype(int)
    return d.x[idx], d.u[idx]


def affine(abc: tuple[np.ndarray, np.ndarray, np.ndarray], xs, us) -> np.ndarray:
    a, b, c = abc
    return np.einsum("nij,nj->ni", a, xs) + np.einsum("nij,nj->ni", b, us) + c


def central_differences(model: PINNModel, x: np.ndarray, u: np.ndarray, h: np.ndarray):
    """(∂step/∂x (13, 13), ∂step/∂u (13, 4)) by central differences with steps ``h`` (17,)."""
    cols = []
    for j in range(17):
        e = np.zeros(17)
        e[j] = h[j]
        plus = model.step(x + e[:13], u + e[13:])
        minus = model.step(x - e[:13], u - e[13:])
        cols.append((plus - minus) / (2 * h[j]))
    fd = np.stack(cols, axis=1)
    return fd[:, :13], fd[:, 13:]


@pytest.mark.parametrize("structure", ["full", "residual"])
def test_exact_relu_and_torch_func_paths_agree_on_a_relu_pinn(structure: str, states) -> None:
    net, _ = load_checkpoint(shipped_checkpoint(structure))
    xs, us = states
    exact = PINNModel(net, jit=False)
    general = PINNModel(net, jit=False, jacobian_backend="torch_func")
    assert (exact.jacobian_backend, general.jacobian_backend) == ("exact_relu", "torch_func")
    # Float32 layers (as trained): the torch path runs them in float32, the exact path in
    # float64 with the same (float32-valued) weights, so the two differ by float32 rounding of
    # the activations (1e-7 relative each, summed over 64 units and five layers); the same
    # tolerances as the exact path against jacrev in test_pinn_mpc.
    (out_e, jac_e), (out_g, jac_g) = (
        exact.network_jacobian(xs, us),
        general.network_jacobian(xs, us),
    )
    assert np.abs(jac_e).max() > 1e-3  # not a dead network
    np.testing.assert_allclose(out_g, out_e, rtol=0, atol=1e-4 * np.abs(out_e).max())
    np.testing.assert_allclose(jac_g, jac_e, rtol=0, atol=1e-5 * np.abs(jac_e).max())

    # Float64 layers: equal to float64 rounding (5e-15 relative measured), in (out, Jacobian)
    # and in the (A, B, c) the MPC gets.
    net.linears.double()
    exact, general = (
        PINNModel(net, jit=False),
        PINNModel(net, jit=False, jacobian_backend="torch_func"),
    )
    (out_e, jac_e), (out_g, jac_g) = (
        exact.network_jacobian(xs, us),
        general.network_jacobian(xs, us),
    )
    np.testing.assert_allclose(out_g, out_e, rtol=0, atol=1e-9 * np.abs(out_e).max())
    np.testing.assert_allclose(jac_g, jac_e, rtol=0, atol=1e-9 * np.abs(jac_e).max())
    for m_e, m_g in zip(exact.linearize(xs, us), general.linearize(xs, us), strict=True):
        np.testing.assert_allclose(m_g, m_e, rtol=0, atol=1e-9 * np.abs(m_e).max())
    steps = np.stack([general.step(x, u) for x, u in zip(xs, us, strict=True)])
    np.testing.assert_allclose(affine(general.linearize(xs, us), xs, us), steps, rtol=0, atol=1e-12)


def test_a_zero_residual_network_is_the_nominal_model_on_both_paths(states) -> None:
    xs, us = states
    for backend in ("exact_relu", "torch_func"):
        model = PINNModel(PINN("residual"), jit=False, jacobian_backend=backend)
        for got, want in zip(model.linearize(xs, us), model.nominal.linearize(xs, us), strict=True):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("activation", ["silu", "tanh"])
@pytest.mark.parametrize("structure", ["full", "residual"])
def test_a_smooth_pinn_linearizes_to_match_finite_differences(
    activation: str, structure: str, states
) -> None:
    shipped, _ = load_checkpoint(shipped_checkpoint(structure))
    net = PINN(structure, activation=activation)
    net.load_state_dict(shipped.state_dict())  # its scales, other activations
    # Float64 layers, so that differences of float32 outputs do not drown the slopes.
    net.linears.double()
    model = PINNModel(net, jit=False)
    assert model.jacobian_backend == "torch_func"
    xs, us = states
    a, b, c = model.linearize(xs, us)
    steps = np.stack([model.step(x, u) for x, u in zip(xs, us, strict=True)])
    np.testing.assert_allclose(affine((a, b, c), xs, us), steps, rtol=0, atol=1e-12)
    with torch.no_grad():  # step is the network's own prediction
        want = net(torch.as_tensor(xs), torch.as_tensor(us)).numpy()
    np.testing.assert_allclose(steps, want, rtol=0, atol=1e-12)
    h = 1e-5 * net.in_std.numpy()
    for k in (3, 11, 17):
        fd_a, fd_b = central_differences(model, xs[k], us[k], h)
        np.testing.assert_allclose(a[k], fd_a, rtol=0, atol=1e-6 * np.abs(a[k]).max())
        np.testing.assert_allclose(b[k], fd_b, rtol=0, atol=1e-6 * np.abs(b[k]).max())
    # The network's part of A and B is well above the tolerance (so the check above saw it).
    a_nom, b_nom, _ = model.nominal.linearize(xs, us)
    if structure == "full":
        a_nom, b_nom = np.eye(13), 0.0
    assert np.abs(a - a_nom).max() > 1e-4 * np.abs(a).max()
    assert np.abs(b - b_nom).max() > 1e-4 * np.abs(b).max()


class TanhMLP(nn.Module):
    """A user's own network: two tanh layers from (x, u) to (a, α), nothing of the PINN's."""

    def __init__(self, outputs: int = 6, scale: float = 0.3) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.hidden = nn.Linear(17, 16, dtype=torch.float64)
        self.out = nn.Linear(16, outputs, dtype=torch.float64)
        self.scale = scale

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        z = torch.cat((x[..., 7:13], x[..., 0:7] - 0.5, 20.0 * (u - 0.066)), dim=-1)
        return self.scale * self.out(torch.tanh(self.hidden(z)))


@pytest.mark.parametrize("structure", ["residual", "full"])
def test_a_plain_user_module_linearizes_correctly(structure: str, states) -> None:
    user = TanhMLP(6 if structure == "residual" else 13)
    learned = Correction(user, structure)
    model = PINNModel(learned, jit=False)
    assert model.jacobian_backend == "torch_func"
    xs, us = states
    a, b, c = model.linearize(xs, us)
    steps = np.stack([model.step(x, u) for x, u in zip(xs, us, strict=True)])
    with torch.no_grad():
        want = learned(torch.as_tensor(xs), torch.as_tensor(us)).numpy()
    np.testing.assert_allclose(steps, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(affine((a, b, c), xs, us), steps, rtol=0, atol=1e-12)
    # A, B against jacrev of the module's whole next-state prediction (nominal part included).
    jx, ju = vmap(jacrev(learned, argnums=(0, 1)))(torch.as_tensor(xs), torch.as_tensor(us))
    np.testing.assert_allclose(a, jx.detach().numpy(), rtol=0, atol=1e-9 * np.abs(a).max())
    np.testing.assert_allclose(b, ju.detach().numpy(), rtol=0, atol=1e-9 * np.abs(b).max())
    fd_a, fd_b = central_differences(model, xs[7], us[7], np.full(17, 1e-6))
    np.testing.assert_allclose(a[7], fd_a, rtol=0, atol=1e-6 * np.abs(a[7]).max())
    np.testing.assert_allclose(b[7], fd_b, rtol=0, atol=1e-6 * np.abs(b[7]).max())
    # The module's slopes reach A and B (residual: beyond the nominal model's).
    base = model.nominal.linearize(xs, us)[:2] if structure == "residual" else (np.eye(13), 0.0)
    assert np.abs(a - base[0]).max() > 1e-3 and np.abs(b - base[1]).max() > 1e-3


def test_a_user_module_flies_as_the_residual_correction_of_the_mpc() -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=3.0)
    cfg = MPCSettings(mpc=MPCConfig(osqp=OSQPSettings(time_limit_s=0.0)))
    nominal = run(sc, partial(MPCController, settings=cfg))
    zero = TanhMLP()
    with torch.no_grad():
        zero.out.weight.zero_()
        zero.out.bias.zero_()
    model = PINNModel(Correction(zero), cfg.mpc.horizon, jit=False)
    flown = run(sc, partial(MPCController, settings=cfg, model=model))
    # A zero correction is the nominal model: the same flight, bit for bit.
    assert not flown.crashed and flown.n_steps == nominal.n_steps == 144
    np.testing.assert_array_equal(flown.u, nominal.u)
    # A non-zero one flies (and differs).
    model = PINNModel(Correction(TanhMLP(scale=0.2)), cfg.mpc.horizon, jit=False)
    moved = run(sc, partial(MPCController, settings=cfg, model=model))
    assert not moved.crashed and np.abs(moved.u - nominal.u).max() > 1e-4


def test_backend_and_network_errors_name_the_bad_value() -> None:
    silu = PINN("residual", activation="silu")
    with pytest.raises(ConfigError, match=r"exact_relu.*activation 'silu'"):
        PINNModel(silu, jit=False, jacobian_backend="exact_relu")
    with pytest.raises(ConfigError, match=r"exact_relu.*a Correction"):
        PINNModel(Correction(TanhMLP()), jit=False, jacobian_backend="exact_relu")
    with pytest.raises(ConfigError, match=r"jacobian_backend must be one of.*'jvp'"):
        PINNModel(silu, jit=False, jacobian_backend="jvp")
    with pytest.raises(ConfigError, match=r"TanhMLP lacks structure.*Correction"):
        PINNModel(TanhMLP(), jit=False)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"shape \(1, 13\) or \(1, 6\), got \(1, 5\)"):
        Correction(TanhMLP(5))
    with pytest.raises(ConfigError, match=r"full.*shape \(1, 13\), got \(1, 6\)"):
        Correction(TanhMLP(6), "full")
    with pytest.raises(ConfigError, match=r"structure must be one of.*'partial'"):
        Correction(TanhMLP(), "partial")
    with pytest.raises(ConfigError, match="failed on float64 inputs"):
        Correction(nn.Linear(17, 6))  # forward takes one argument
    with pytest.raises(ConfigError, match=r"activation must be one of.*'gelu'"):
        PINN(activation="gelu")
    # Swapping networks: a ReLU PINN on auto goes back to the exact path, explicit stays.
    model = PINNModel(silu, jit=False)
    assert model.jacobian_backend == "torch_func"
    model.set_network(PINN("residual"))
    assert model.jacobian_backend == "exact_relu"
    forced = PINNModel(PINN("residual"), jit=False, jacobian_backend="exact_relu")
    with pytest.raises(ConfigError, match="exact_relu"):
        forced.set_network(replace_activation(PINN("residual"), "tanh"))


def replace_activation(net: PINN, activation: str) -> PINN:
    other = PINN(net.structure, net.hidden, net.n_layers, net.dt, net.substeps, net.params,
                 activation)  # fmt: skip
    other.load_state_dict(net.state_dict())
    return other


def test_torch_func_path_snapshots_the_weights_at_the_swap(states) -> None:
    net, _ = load_checkpoint(shipped_checkpoint("residual"))
    xs, us = states
    for backend in ("exact_relu", "torch_func"):
        model = PINNModel(net, jit=False, jacobian_backend=backend)
        before = model.linearize(xs, us)
        with torch.no_grad():
            net.linears[-1].bias.add_(1.0)
        for got, want in zip(model.linearize(xs, us), before, strict=True):
            np.testing.assert_array_equal(got, want)
        with torch.no_grad():
            net.linears[-1].bias.sub_(1.0)


def test_silu_pinn_hidden_activations_are_post_activation() -> None:
    net = PINN("full", activation="silu")
    x = torch.zeros(3, 13, dtype=torch.float64)
    x[:, 3] = 1.0
    u = torch.full((3, 4), 0.066, dtype=torch.float64)
    _, hidden = net.network(x, u, return_hidden=True)
    first = nn.functional.silu(net.linears[0](net.normalized_input(x, u)))
    torch.testing.assert_close(hidden[0], first)
    assert (hidden[0] < 0).any()  # SiLU, not ReLU


def test_bench_times_both_backends_on_the_same_horizons(tmp_path) -> None:
    from mpc_pinn.experiments.bench import bench_linearization
    from mpc_pinn.learning.checkpoint import save_checkpoint

    sc = load_scenario("lemniscate_wind").with_overrides(duration_s=3.0)
    b = bench_linearization(sc, repeats=1)
    assert b["horizons"] == 144 and b["horizon"] == 20 and b["controller_backend"] == "exact_relu"
    assert len({b["exact_relu_ms"]["p50"], b["torch_func_ms"]["p50"]}) == 2
    assert b["ratio_p50"] == b["torch_func_ms"]["p50"] / b["exact_relu_ms"]["p50"]
    assert b["max_relative_difference"] < 1e-6  # float32 layers on the torch path
    ckpt = save_checkpoint(PINN("residual", activation="silu"), tmp_path / "silu.pt")
    silu = bench_linearization(sc, repeats=1, overrides={"pinn.checkpoint": str(ckpt)})
    assert silu["activation"] == "silu" and silu["controller_backend"] == "torch_func"
    assert "exact_relu_ms" not in silu and "ratio_p50" not in silu
    assert silu["torch_func_ms"]["p50"] > 0
