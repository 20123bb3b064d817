"""Every registered controller flies; the learning ones apply what their learner hands out."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_pinn.experiments.metrics import summarize
from mpc_pinn.experiments.registry import CONTROLLERS, controller_factory, resolve_settings
from mpc_pinn.experiments.runner import run
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.world.scenario import load_scenario

LEARNING = [
    n for n, e in CONTROLLERS.items() if "learner" in e.settings_class().__dataclass_fields__
]
#: Position RMSE (m) each controller must hold on 3 s of lemniscate_wind (seed 1): 1.5 times
#: what it flew when set (pid 35.3 mm, nominal 37.4, dob 0.64, oracle 0.61, offset-free 0.80,
#: pinn-offline 33.8, pinn-online and -adam 11.2, pinn-online-kf 4.0, the observer hybrids
#: 0.57; tests/data/reference_controllers.json), so that a controller that loses its edge
#: fails here, not only one that crashes.
RMSE_LIMIT_M = {
    "pid": 0.053, "nominal": 0.056, "dob": 0.00096, "oracle": 0.00092, "offset-free": 0.0012,
    "pinn-offline": 0.051, "pinn-online": 0.017, "pinn-online-adam": 0.017,
    "pinn-online-kf": 0.006, "pinn-online-dob": 0.00086, "pinn-offline-dob": 0.00086,
}  # fmt: skip


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_every_registered_controller_flies(name: str, flown) -> None:
    log = flown("lemniscate_wind", name, 1, 3.0)
    s = log.summary()
    assert log.controller == name and log.n_steps == 144 and not log.crashed
    assert np.all((log.u >= 0) & (log.u <= CRAZYFLIE.max_thrust))
    assert s["pos_rmse_m"] < RMSE_LIMIT_M[name]
    assert log.provenance["controller"] == name and log.provenance["controller_config"]
    if name in LEARNING:
        assert s["learner_updates"] >= 10
        assert s["learner_applied"] <= s["learner_accepted"] + s["learner_fallbacks"]
        assert s["learner_applied"] == s["learner_delivered"]  # each network handed out flew


def test_learning_controllers_are_the_online_ones() -> None:
    assert LEARNING == ["pinn-online", "pinn-online-adam", "pinn-online-kf", "pinn-online-dob"]


@pytest.mark.parametrize("mode", ["process", "emulated"])
def test_pinn_online_applies_the_networks_its_learner_hands_out(mode: str) -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=8.0)
    settings = resolve_settings("pinn-online", sc, {"learner.mode": mode})
    log = run(sc, controller_factory("pinn-online", settings))
    s = summarize(log)
    assert not log.crashed
    assert s["learner_applied"] > 0 and s["learner_applied"] == s["learner_delivered"]
    assert s["learner_delivered"] <= s["learner_accepted"] + s["learner_fallbacks"]
    assert s["learner_accepted"] <= s["learner_proposed"] <= s["learner_updates"]
    assert s["learner_samples"] == log.n_steps  # every step reached the learner
    # Learning removes much of the nominal model's wind offset either way (a parallel learner
    # on a busy machine makes fewer updates, and each candidate waits for its test).
    nominal = summarize(run(sc, controller_factory("nominal")))
    assert s["pos_rmse_m"] < 0.75 * nominal["pos_rmse_m"]
