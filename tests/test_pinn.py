"""The PINN: structures, losses, collocation, offline training and checkpoints."""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.flights import offline_flights
from mpc_pinn.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from mpc_pinn.learning.dataset import Dataset
from mpc_pinn.learning.losses import (
    CollocationPool,
    Disturbance,
    Envelope,
    PrecomputedDerivativeLoss,
    derivative_loss,
    per_sample_derivative_loss,
    physics_loss,
    physics_targets,
    sample_collocation,
)
from mpc_pinn.learning.network import PINN
from mpc_pinn.learning.training import TrainConfig, train_offline, velocity_errors
from mpc_pinn.vehicle.state import tilt_angle


@pytest.fixture(scope="module")
def flights() -> Dataset:
    return offline_flights(duration_s=6.0)


def random_inputs(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    return sample_collocation(n, torch.Generator().manual_seed(seed))


def test_network_shape_and_layers() -> None:
    net = PINN("full")
    assert [lin.in_features for lin in net.linears] == [17, 64, 64, 64, 64]
    assert net.linears[-1].out_features == 13
    x, u = random_inputs(7)
    out, hidden = net(x, u, return_hidden=True)
    assert out.shape == (7, 13) and len(hidden) == 4 and hidden[0].shape == (7, 64)
    np.testing.assert_allclose(torch.linalg.vector_norm(out[:, 3:7], dim=1).detach(), 1.0)


def test_residual_network_starts_equal_to_the_nominal_model() -> None:
    net = PINN("residual")
    x, u = random_inputs(50)
    nominal = NominalModel(jit=False)
    with torch.no_grad():
        pred = net(x, u).numpy()
    want = np.stack([nominal.step(xi, ui) for xi, ui in zip(x.numpy(), u.numpy(), strict=True)])
    np.testing.assert_allclose(pred, want, rtol=0, atol=1e-12)
    # Its correction moves velocity by T a and position by the disturbance matrix E a.
    with torch.no_grad():
        net.linears[-1].bias[8] = 1.0  # a_y, in normalised units of out_std (1 here)
        moved = net(x, u).numpy()
    np.testing.assert_allclose(moved[:, 8] - want[:, 8], net.dt, rtol=1e-6)
    e_py = nominal.disturbance_matrix[1, 1]
    np.testing.assert_allclose(moved[:, 1] - want[:, 1], e_py, rtol=1e-6)
    others = [7, 9, 10, 11, 12]
    np.testing.assert_allclose(moved[:, others], want[:, others], atol=1e-12)


def test_collocation_points_cover_the_envelope() -> None:
    env = Envelope(max_tilt_deg=20.0, max_speed=1.0)
    x, u = sample_collocation(4000, torch.Generator().manual_seed(1), env)
    tilt = np.degrees(tilt_angle(x[:, 3:7].numpy()))
    assert tilt.max() <= 20.0 + 1e-9 and tilt.max() > 18.0 and np.median(tilt) > 5.0
    assert x[:, 7:10].abs().max() <= 1.0 and x[:, 7:10].abs().max() > 0.95
    assert torch.all(u >= 0) and u.std() > 0.005
    np.testing.assert_allclose(torch.linalg.vector_norm(x[:, 3:7], dim=1), 1.0, atol=1e-12)


def test_physics_loss_is_zero_exactly_at_the_physics_and_grows_with_disturbance() -> None:
    net = PINN("residual")  # starts equal to the nominal model
    x, u = random_inputs(300)
    pool = CollocationPool(net, x, u)
    gen = torch.Generator().manual_seed(0)
    xs, us, fs = pool.sample(300, gen)
    with torch.no_grad():
        assert float(physics_loss(net, xs, us, fs, Disturbance(sigma_n=0.0), gen)) == 0.0
        noisy = float(physics_loss(net, xs, us, fs, Disturbance(sigma_n=0.006), gen))
    # E[(f̂/m / out_std)²] over 3 of 13 rows, out_std = 1 before normalisation is fitted.
    expected = 3 / 13 * (0.006 / net.params.mass) ** 2
    assert noisy == pytest.approx(expected, rel=0.15)
    target = physics_targets(net, fs, Disturbance(mean_n=(0.0, 0.0, 0.027), sigma_n=0.0), gen)
    np.testing.assert_allclose((target - fs)[:, 9], 1.0)  # 27 mN up on 27 g: 1 m/s²


@pytest.mark.parametrize("structure", ["full", "residual"])
def test_precomputed_loss_equals_the_loss_and_its_gradient(structure: str) -> None:
    from mpc_pinn.learning.checkpoint import shipped_checkpoint

    net, _ = load_checkpoint(shipped_checkpoint(structure))  # fitted normalisation, non-zero
    gen = torch.Generator().manual_seed(4)
    steps = []  # different samples in each of three steps
    for seed in (3, 5, 6):
        x, u = random_inputs(64, seed=seed)
        with torch.no_grad():
            nom = net.nominal_derivative(x, u)
        steps.append((x, u, nom + 0.3 * torch.randn(64, 13, generator=gen), nom))
    stacked = (torch.stack(parts) for parts in zip(*steps, strict=True))
    pre = PrecomputedDerivativeLoss(net, *stacked)

    def grads(loss: torch.Tensor) -> list[torch.Tensor]:
        net.zero_grad()
        loss.backward()
        return [p.grad.clone() for p in net.parameters()]

    for i, (x, u, target, nom) in enumerate(steps):
        want, hidden_want = per_sample_derivative_loss(net, x, u, target, nom)
        got, hidden_got = pre(net, i)
        assert got.shape == want.shape == (64, 1) and got.dtype == torch.float32
        torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-7)
        for h_got, h_want in zip(hidden_got, hidden_want, strict=True):
            torch.testing.assert_close(h_got, h_want)
        g_want, g_got = grads(want.sum()), grads(got.sum())
        for a, b in zip(g_got, g_want, strict=True):
            torch.testing.assert_close(a.double(), b.double(), rtol=1e-3, atol=1e-6)


def test_data_loss_is_zero_on_data_the_model_generated(flights: Dataset) -> None:
    net = PINN("residual")
    x, u, _ = flights.tensors()
    with torch.no_grad():
        y = net(x, u)
    with torch.no_grad():
        nom = net.nominal_derivative(x, u)
        assert float(derivative_loss(net, x, u, (y - x) / net.dt, nom)) < 1e-20
        assert float(derivative_loss(net, x, u, (flights.tensors()[2] - x) / net.dt, nom)) > 0


def test_offline_training_learns_and_is_deterministic(flights: Dataset) -> None:
    cfg = TrainConfig(max_iterations=300, eval_every=100, pool=5000, seed=3)
    net_a, info_a = train_offline(flights, cfg)
    net_b, _ = train_offline(flights, cfg)
    for pa, pb in zip(net_a.parameters(), net_b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    hist = info_a["history"]
    assert hist[-1]["val_data_loss"] < 0.5 * hist[0]["val_data_loss"]
    assert max(info_a["val_errors"]["vel_max_err_mps"]) < 0.05


def test_checkpoint_round_trip_and_clear_errors(tmp_path: Path, flights: Dataset) -> None:
    net = PINN("full")
    with torch.no_grad():
        net.in_std.fill_(2.0)
    path = save_checkpoint(net, tmp_path / "a.pt", {"note": "test"})
    back, info = load_checkpoint(path)
    assert info == {"note": "test"} and back.structure == "full"
    assert velocity_errors(back, flights) == velocity_errors(net, flights)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    blob = torch.load(path, weights_only=True)
    blob["version"] = 99
    torch.save(blob, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(tmp_path / "v99.pt")
    blob["version"] = 1
    blob["hidden"] = 32  # declares another architecture than its tensors have
    torch.save(blob, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match="shape"):
        load_checkpoint(tmp_path / "shape.pt")
    blob["hidden"] = 64
    blob["state_dict"]["linears.0.weight"][0, 0] = math.nan
    torch.save(blob, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="non-finite"):
        load_checkpoint(tmp_path / "nan.pt")


class _Payload:
    """Unpickled, it would create ``marker``: what a hostile checkpoint could do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.makedirs, (str(self.marker),))


def test_a_truncated_or_hostile_checkpoint_is_refused_in_one_line_and_runs_nothing(
    tmp_path: Path,
) -> None:
    good = save_checkpoint(PINN("residual"), tmp_path / "good.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:3000])
    marker = tmp_path / "ran"
    hostile = tmp_path / "hostile.pt"
    torch.save({"format": "x", "payload": _Payload(marker)}, hostile)  # a plain pickle inside
    for path in (truncated, hostile):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # nor a warning from torch on the way
            with pytest.raises(CheckpointError, match="not a readable checkpoint") as err:
                load_checkpoint(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)
    assert not marker.exists()  # weights_only: the payload was refused, never called


@pytest.mark.parametrize("structure", ["full", "residual"])
def test_the_shipped_checkpoints_load_and_predict_well(structure: str, flights: Dataset) -> None:
    from mpc_pinn.learning.checkpoint import shipped_checkpoint

    net, info = load_checkpoint(shipped_checkpoint(structure))
    assert net.structure == structure and info["iterations"] == info["history"][-1]["iteration"]
    assert 0 < info["best_iteration"] <= info["iterations"]
    errs = velocity_errors(net, flights)
    assert max(errs["vel_max_err_mps"]) < 0.015  # the offline target


def test_checkpoints_keep_the_activation_and_old_ones_load_as_relu(tmp_path: Path) -> None:
    net = PINN("residual", hidden=8, layers=3, activation="silu")
    with torch.no_grad():
        net.linears[-1].bias.fill_(0.1)  # so that the activation shows in the output
    back, _ = load_checkpoint(save_checkpoint(net, tmp_path / "silu.pt"))
    assert back.activation == "silu"
    x, u = random_inputs(5)
    with torch.no_grad():
        torch.testing.assert_close(back(x, u), net(x, u), rtol=0, atol=0)
    blob = torch.load(tmp_path / "silu.pt", weights_only=True)
    del blob["activation"]  # as written before networks had a choice
    torch.save(blob, tmp_path / "old.pt")
    assert load_checkpoint(tmp_path / "old.pt")[0].activation == "relu"
    blob["activation"] = "gelu"
    torch.save(blob, tmp_path / "gelu.pt")
    with pytest.raises(CheckpointError, match=r"activation must be one of.*'gelu'"):
        load_checkpoint(tmp_path / "gelu.pt")


def test_offline_training_trains_the_configured_activation(flights: Dataset) -> None:
    cfg = TrainConfig(
        structure="residual", activation="tanh", max_iterations=100, eval_every=50, pool=2000
    )
    net, info = train_offline(flights, cfg)
    assert net.activation == "tanh" and info["config"]["activation"] == "tanh"
    assert net.linears[-1].weight.abs().max() > 0  # trained away from its zero start
    with pytest.raises(ConfigError, match=r"activation must be one of.*'elu'"):
        TrainConfig(activation="elu")
