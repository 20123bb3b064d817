"""The estimation experiments and the train / estimate commands, on small settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mpc_pinn.cli import main
from mpc_pinn.experiments.estimate import run_estimate
from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
from mpc_pinn.learning.config import LearnerConfig


def test_cli_train_writes_a_loadable_checkpoint(tmp_path: Path) -> None:
    argv = ["train", "--out", str(tmp_path), "--structure", "residual", "--max-iterations", "200"]
    assert main([*argv, "--flight-s", "3", "--quiet"]) == 0
    net, info = load_checkpoint(tmp_path / "pinn_offline_residual.pt")
    assert net.structure == "residual" and info["iterations"] == 200 and info["history"]
    assert info["history"][-1]["iteration"] == 200
    assert (tmp_path / "training.png").stat().st_size > 10_000
    written = json.loads((tmp_path / "train_residual.json").read_text())
    assert written["config"]["seed"] == 0 and written["provenance"]["flight_s"] == 3.0


def test_estimate_reports_every_variant_and_the_noise_floor(tmp_path: Path) -> None:
    ckpts = {s: shipped_checkpoint(s) for s in ("full", "residual")}
    cfg = LearnerConfig(iterations=20, batch_samples=50)
    s = run_estimate(tmp_path, ckpts, online_s=4.0, learner=cfg, flight_s=3.0)
    for variant in ("offline", "online_cbp", "online_adam"):
        assert len(s[variant]["vel_max_err_mps"]) == 3 and len(s[variant]["vel_rmse_mps"]) == 3
        errors = zip(s[variant]["vel_rmse_mps"], s[variant]["vel_max_err_mps"], strict=True)
        assert all(0 < rmse <= worst for rmse, worst in errors)
    assert 0 < s["update_s_p50"] <= s["update_s_p99"]
    assert 0 < s["inference_ms_p50"] <= s["inference_ms_p99"]
    runs = s["runs"]
    assert len(runs) == 2 * 2 * 3  # winds x structures x variants
    gaussian = next(r for r in runs if r["wind"] == "paper_gaussian")
    # The paper's force: sigma 6 mN on 27 g over 1/48 s -> 4.6 mm/s of unpredictable velocity.
    np.testing.assert_allclose(gaussian["noise_floor_vel_rmse_mps"], 0.006 / 0.027 / 48, rtol=0.3)
    windy = [r for r in runs if r["wind"] == "square_wind" and r["variant"] != "offline"]
    assert all("plasticity" in r and "forgetting" in r for r in windy)
    # 192 samples, each tested and then trained on: one update per 50.
    n = round(4.0 * 48)
    assert all(r["refused"] == 0 and r["updates"] == n // 50 == 3 for r in windy)
    assert all(r["accepted"] + r["rejected"] + r["expired"] <= r["proposed"] <= r["updates"]
               for r in windy)  # fmt: skip
    for name in ("velocity_paper_gaussian.png", "errors_square_wind.png", "summary_bars.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    assert s["offline_one_step"]["full"]["all"]["vel_max_err_mps"][0] < 0.015
