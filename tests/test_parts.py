"""Controllers composed from parts: the truth reaches only the oracle; recipes of one's own fly."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.control.controller import Truth
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments import runner as runner_module
from mpc_pinn.experiments.registry import CONTROLLERS

SCENARIO, SEED, DURATION_S = "square_real", 1, 3.0  # the stored references' flight


def _comparable(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary less what times the run on the wall clock."""
    timed = ("_ms_", "ms_p", "wall", "realtime_factor", "deadline", "update_s", "_s_p")
    out = {}
    for key, value in summary.items():
        if any(t in key for t in timed):
            continue
        out[key] = None if isinstance(value, float) and math.isnan(value) else value
    return out


def _nan_truth(x: np.ndarray, x_next: np.ndarray, force: np.ndarray) -> Truth:
    return Truth(np.full_like(x, np.nan), np.full_like(x_next, np.nan), np.full(3, np.nan))


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_only_a_controller_that_declares_it_reads_the_truth(
    name: str, monkeypatch: pytest.MonkeyPatch, flown: Any
) -> None:
    honest = flown(SCENARIO, name, SEED, DURATION_S).summary()
    monkeypatch.setattr(runner_module, "Truth", _nan_truth)
    blinded = mp.fly(SCENARIO, name, seed=SEED, duration_s=DURATION_S).summary()
    if name == "oracle":  # the one that reads it: NaN truth leaves it nothing to fly on
        assert blinded != honest
    else:
        assert _comparable(blinded) == _comparable(honest)


def test_a_registered_recipe_is_a_new_combination_of_parts(tmp_path) -> None:
    recipe = mp.register("test-pinn-offline-kalman", "pinn-offline", disturbance="kalman",
                         replace=True)  # fmt: skip
    try:
        assert recipe.model == "pinn" and recipe.disturbance == "kalman"
        assert "test-pinn-offline-kalman" in mp.controllers()
        frozen = mp.fly("square_wind", "pinn-offline", duration_s=2.0).summary()
        mixed = mp.fly("square_wind", "test-pinn-offline-kalman", duration_s=2.0).summary()
        # The Kalman filter's disturbance states remove the wind offset the frozen PINN keeps.
        assert mixed["pos_rmse_m"] < 0.5 * frozen["pos_rmse_m"]
        # Its settings are the base's: the base's keys reach it, others are refused.
        mp.fly("square_wind", "test-pinn-offline-kalman", duration_s=0.2,
               overrides={"pinn.jacobian": "none"})  # fmt: skip
        with pytest.raises(ConfigError, match=r"observer\.gain"):
            mp.fly("square_wind", "test-pinn-offline-kalman", overrides={"observer.gain": 0.5})
        # Dask workers are other processes: they do not know the recipe, so it is refused.
        with pytest.raises(ConfigError, match="registered in this process only"):
            mp.sweep(["square_wind"], ["test-pinn-offline-kalman"], [0], tmp_path / "s")
    finally:
        CONTROLLERS.pop("test-pinn-offline-kalman")


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"name": "dob"}, "'dob' is a shipped controller"),
        ({"name": "my mpc"}, "a controller name is ASCII letters"),
        ({"name": "ctrl²"}, "a controller name is ASCII letters"),
        ({"name": "-x"}, "starting with a letter or digit"),
        ({"name": "x", "base": "pid"}, "'pid' is not an MPC recipe"),
        ({"name": "x", "base": "nowhere"}, "unknown controller 'nowhere'"),
        ({"name": "x", "disturbance": "magic"}, "disturbance must be one of"),
        ({"name": "x", "learner": "online"}, "learner 'online' needs the 'pinn' model"),
        (
            {"name": "x", "base": "pinn-offline", "learner": "online"},
            "needs settings with learner; PINNSettings has none",
        ),
    ],
)
def test_a_bad_recipe_is_refused_naming_what_is_wrong(kwargs: dict, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        mp.register(**kwargs)
    assert "x" not in CONTROLLERS


def test_offset_free_refuses_an_estimator_model_it_could_not_use() -> None:
    # Its filter holds d̂ as a state: handing it d̂ again would count it twice.
    with pytest.raises(ConfigError, match="estimator_model must be false"):
        mp.fly("square_calm", "offset-free", duration_s=0.2, overrides={"estimator_model": True})
