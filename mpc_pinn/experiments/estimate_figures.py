"""Figures of the estimator experiments (like the source paper's Figs. 6-10)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from mpc_pinn.experiments.plots import save_figure


def plot_training(histories: Mapping[str, Sequence[Mapping[str, float]]], path: str | Path) -> Path:
    """Offline loss curves (physics, data, held-out) and held-out velocity error per structure."""
    fig, (ax, axe) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (name, hist) in enumerate(histories.items()):
        it = [h["iteration"] for h in hist]
        ax.semilogy(it, [h["physics_loss"] for h in hist], f"C{i}-", lw=1, label=f"{name}: physics")
        ax.semilogy(it, [h["data_loss"] for h in hist], f"C{i}--", lw=1, label=f"{name}: data")
        ax.semilogy(
            it, [h["val_data_loss"] for h in hist], f"C{i}:", lw=1.5, label=f"{name}: held-out"
        )
        axe.semilogy(
            it, [1e3 * h["val_vel_max_err_mps"] for h in hist], f"C{i}-", label=f"{name}: max"
        )
        axe.semilogy(
            it, [1e3 * h["val_vel_rmse_mps"] for h in hist], f"C{i}--", label=f"{name}: RMSE"
        )
    ax.set(xlabel="iteration", ylabel="loss (normalised)", title="offline training losses")
    axe.set(xlabel="iteration", ylabel="velocity error [mm/s]", title="held-out one-step error")
    for a in (ax, axe):
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=7)
    return save_figure(fig, path)


def plot_velocity_prediction(
    t: np.ndarray, true: np.ndarray, preds: Mapping[str, np.ndarray], title: str, path: str | Path
) -> Path:
    """Predicted against measured next-step velocity, per axis."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, true[:, i], "k", lw=1.6, label="measured")
        for j, (name, p) in enumerate(preds.items()):
            ax.plot(t, p[:, i], f"C{j}", lw=0.8, label=name)
        ax.set_ylabel(f"v_{'xyz'[i]} [m/s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=4)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_errors(
    t: np.ndarray,
    errors: Mapping[str, np.ndarray],
    floor: np.ndarray,
    title: str,
    path: str | Path,
    window: int = 48,
) -> Path:
    """Per-axis velocity error over time (1 s moving RMS) with the noise floor."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    kernel = np.ones(window) / window
    for i, ax in enumerate(axes):
        for j, (name, e) in enumerate(errors.items()):
            rms = np.sqrt(np.convolve(e[:, i] ** 2, kernel, mode="same"))
            ax.plot(t, 1e3 * rms, f"C{j}", lw=1, label=name)
        ax.axhline(1e3 * floor[i], color="k", ls=":", label="noise floor")
        ax.set_ylabel(f"e_v{'xyz'[i]} RMS [mm/s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=4)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_summary_bars(runs: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """Velocity RMSE per variant, structure and wind, against the noise floor."""
    winds = sorted({r["wind"] for r in runs})
    fig, axes = plt.subplots(1, len(winds), figsize=(5 * len(winds), 4), squeeze=False)
    for ax, wind in zip(axes[0], winds, strict=True):
        rs = [r for r in runs if r["wind"] == wind]
        labels = [f"{r['structure']}\n{r['variant']}" for r in rs]
        vals = [1e3 * float(np.sqrt(np.mean(np.square(r["vel_rmse_mps"])))) for r in rs]
        ax.bar(range(len(rs)), vals, color=[f"C{i % 3}" for i in range(len(rs))])
        floor = 1e3 * float(np.sqrt(np.mean(np.square(rs[0]["noise_floor_vel_rmse_mps"]))))
        ax.axhline(floor, color="k", ls=":", label="noise floor")
        ax.axhline(1.5 * floor, color="k", ls="--", lw=0.8, label="1.5 x floor")
        ax.set_xticks(range(len(rs)), labels, fontsize=7)
        ax.set(ylabel="velocity RMSE [mm/s]", title=wind)
        ax.legend(fontsize=8)
    return save_figure(fig, path)
