"""Offline training: physics loss at collocation points plus data loss on flown transitions.

The source paper's setup: Adam at lr 1e-3, P_off = 500 collocation points, up to 100,000
iterations with early stopping. Here the 500 collocation points are drawn afresh every
iteration (half uniform over the flight envelope, half around flown states), the data batch is
500 flown transitions, and two additions make the long run converge: the learning rate halves
when the validation error stops improving, and training stops when it has not improved for
``patience`` evaluations or the rate falls below ``min_lr``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mpc_pinn.errors import ConfigError, Interrupted
from mpc_pinn.learning.dataset import Dataset
from mpc_pinn.learning.losses import (
    CollocationPool,
    Disturbance,
    Envelope,
    data_loss,
    per_sample_derivative_loss,
    physics_targets,
    sample_collocation,
)
from mpc_pinn.learning.network import PINN, Activation, Structure
from mpc_pinn.tables import check_enums
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams

#: Called every evaluation with (iteration, max iterations, record of that evaluation).
ProgressFn = Callable[[int, int, dict[str, float]], None]


@dataclass(frozen=True)
class TrainConfig:
    """Offline training settings.

    Attributes:
        structure: Network structure, ``"full"`` or ``"residual"``.
        max_iterations: Iteration cap.
        lr: Initial Adam learning rate.
        min_lr: Stop once the learning rate falls below this.
        collocation: Collocation points per iteration (P_off).
        pool: Collocation points drawn (and their nominal targets computed) once, from which
            each iteration samples ``collocation``.
        batch: Flown transitions per iteration.
        physics_weight: Weight of the physics loss.
        data_weight: Weight of the data loss.
        disturbance: Disturbance model f̂ of the physics loss.
        envelope: Region the uniform collocation points cover.
        eval_every: Iterations between validation evaluations.
        patience: Evaluations without improvement before the rate halves; twice that stops.
        val_fraction: Fraction of flown data held out (in blocks of one second).
        seed: Seed of initialisation and sampling.
        hidden: Units per hidden layer.
        layers: Linear layers.
        activation: Hidden activation, ``"relu"``, ``"silu"`` or ``"tanh"``
            (:class:`~mpc_pinn.learning.network.Activation`).
    """

    structure: Structure = Structure.FULL
    max_iterations: int = 100_000
    lr: float = 1e-3
    min_lr: float = 2e-5
    collocation: int = 500
    pool: int = 200_000
    batch: int = 500
    physics_weight: float = 1.0
    data_weight: float = 1.0
    disturbance: Disturbance = field(default_factory=Disturbance)
    envelope: Envelope = field(default_factory=Envelope)
    eval_every: int = 250
    patience: int = 8
    val_fraction: float = 0.2
    seed: int = 0
    hidden: int = 64
    layers: int = 5
    activation: Activation = Activation.RELU

    def __post_init__(self) -> None:
        check_enums(self)
        for name in ("max_iterations", "eval_every", "patience"):
            if getattr(self, name) < 1:  # the value named, as every other message does
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.seed < 0:  # numpy's generators take no negative seed
            raise ConfigError(f"TrainConfig.seed must be >= 0, got {self.seed!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"TrainConfig.lr must be > 0, got {self.lr!r}")
        if not 0 < self.val_fraction < 1:
            raise ConfigError(
                f"TrainConfig.val_fraction must be in (0, 1), got {self.val_fraction}"
            )


def split_blocks(n: int, fraction: float, block: int = 48, seed: int = 0) -> np.ndarray:
    """Boolean validation mask over ``n`` samples, holding out whole blocks of samples."""
    n_blocks = math.ceil(n / block)
    rng = np.random.default_rng(seed)
    held = rng.random(n_blocks) < fraction
    held[rng.integers(n_blocks)] = True  # never empty
    return np.repeat(held, block)[:n]


def velocity_errors(net: PINN, data: Dataset) -> dict[str, Any]:
    """One-step velocity prediction errors per axis: max |e| and RMSE, m/s."""
    x, u, y = data.tensors()
    with torch.no_grad():
        err = (net(x, u)[:, 7:10] - y[:, 7:10]).numpy()
    return {
        "vel_max_err_mps": np.abs(err).max(axis=0).tolist(),
        "vel_rmse_mps": np.sqrt((err**2).mean(axis=0)).tolist(),
    }


def fit_normalization(
    net: PINN,
    data: Dataset,
    config: TrainConfig,
    gen: torch.Generator,
) -> None:
    """Input statistics from collocation points and flown states; output from physics targets."""
    x, u, _ = data.tensors()
    xc, uc = sample_collocation(20_000, gen, config.envelope, net.params, anchors=(x, u))
    inputs = torch.cat((torch.cat((xc, uc), 1), torch.cat((x, u), 1)))
    target = net.nominal_derivative(xc, uc).detach()
    if net.structure is Structure.FULL:
        out_mean, out_std = target.mean(0), target.std(0)
    else:
        # The correction is a small acceleration: scale it by the disturbance, not by f̄.
        acc = max(config.disturbance.sigma_n / net.params.mass, 0.05)
        out_mean = torch.zeros(13, dtype=torch.float64)
        out_std = torch.tensor([1.0] * 7 + [acc] * 3 + [1.0] * 3, dtype=torch.float64)
    net.set_normalization(inputs.mean(0), inputs.std(0), out_mean, out_std)


def train_offline(
    data: Dataset,
    config: TrainConfig | None = None,
    params: CrazyflieParams = CRAZYFLIE,
    dt: float = 1.0 / 48.0,
    substeps: int = 5,
    progress: ProgressFn | None = None,
) -> tuple[PINN, dict[str, Any]]:
    """Train a PINN from physics plus flown ``data``; returns the best network and a history.

    The history holds, per evaluation, the iteration, losses, learning rate and the held-out
    velocity errors, plus the wall time and why training stopped.

    Raises:
        Interrupted: Ctrl-C (or SIGTERM, as the application turns it into one) while
            training; its ``partial`` is the (best network so far, info) pair, stopped
            ``"interrupted"``.
    """
    config = config or TrainConfig()
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    net = PINN(
        config.structure, config.hidden, config.layers, dt, substeps, params, config.activation
    )
    val_mask = split_blocks(len(data), config.val_fraction, seed=config.seed)
    train_set, val_set = data.subset(~val_mask), data.subset(val_mask)
    fit_normalization(net, train_set, config, gen)
    x, u, y = train_set.tensors()
    xv, uv, yv = val_set.tensors()
    pool = CollocationPool(
        net, *sample_collocation(config.pool, gen, config.envelope, params, anchors=(x, u))
    )
    with torch.no_grad():
        nom_data = net.nominal_derivative(x, u)
    tgt_data = (y - x) / net.dt
    n_c, n_d = config.collocation, config.batch
    weights = torch.cat((
        torch.full((n_d, 1), config.data_weight / n_d, dtype=torch.float64),
        torch.full((n_c, 1), config.physics_weight / n_c, dtype=torch.float64),
    ))  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, fused=True)
    best = (math.inf, copy.deepcopy(net.state_dict()), 0)
    history: list[dict[str, float]] = []
    since_best, lr = 0, config.lr
    stop = "max_iterations"
    tic = time.perf_counter()
    interrupted: KeyboardInterrupt | None = None
    try:
        for it in range(1, config.max_iterations + 1):
            # One forward pass over [data batch; collocation points] against derivative targets.
            xc, uc, fc = pool.sample(n_c, gen)
            idx = torch.randint(0, x.shape[0], (n_d,), generator=gen)
            target = torch.cat((tgt_data[idx], physics_targets(net, fc, config.disturbance, gen)))
            per_sample, _ = per_sample_derivative_loss(
                net, torch.cat((x[idx], xc)), torch.cat((u[idx], uc)), target,
                torch.cat((nom_data[idx], fc)),
            )  # fmt: skip
            loss = (weights * per_sample).sum()
            ld = per_sample[:n_d].mean()
            lp = per_sample[n_d:].mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if it % config.eval_every == 0 or it == config.max_iterations:
                with torch.no_grad():
                    val = float(data_loss(net, xv, uv, yv))
                errs = velocity_errors(net, val_set)
                rec = {
                    "iteration": it,
                    "physics_loss": lp.item(),
                    "data_loss": ld.item(),
                    "loss": loss.item(),
                    "val_data_loss": val,
                    "lr": lr,
                    "val_vel_max_err_mps": max(errs["vel_max_err_mps"]),
                    "val_vel_rmse_mps": float(np.sqrt(np.mean(np.square(errs["vel_rmse_mps"])))),
                }
                history.append(rec)
                if progress is not None:
                    progress(it, config.max_iterations, rec)
                if val < best[0] * (1 - 1e-3):
                    best, since_best = (val, copy.deepcopy(net.state_dict()), it), 0
                else:
                    since_best += 1
                    if since_best % config.patience == 0:
                        lr *= 0.5
                        for group in opt.param_groups:
                            group["lr"] = lr
                    if since_best >= 2 * config.patience * 3 or lr < config.min_lr:
                        stop = "early stopping"
                        break
    except KeyboardInterrupt as err:  # Ctrl-C or SIGTERM: the best network so far is kept
        interrupted, stop = err, "interrupted"
    net.load_state_dict(best[1])
    info = {
        "config": _jsonable(config),
        "stopped": stop,
        "iterations": history[-1]["iteration"] if history else 0,
        "best_iteration": best[2],
        "wall_time_s": time.perf_counter() - tic,
        "train_samples": len(train_set),
        "val_samples": len(val_set),
        "val_errors": velocity_errors(net, val_set),
        "history": history,
        "interrupted": interrupted is not None,
    }
    if interrupted is not None:
        raise Interrupted.carrying(interrupted, (net, info)) from interrupted
    return net, info


def _jsonable(config: TrainConfig) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(config)
