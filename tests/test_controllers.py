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


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_every_registered_controller_flies(name: str) -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=3.0)
    log = run(sc, controller_factory(name, resolve_settings(name, sc)))
    s = summarize(log)
    assert log.controller == name and log.n_steps == 144 and not log.crashed
    assert np.all((log.u >= 0) & (log.u <= CRAZYFLIE.max_thrust))
    assert s["pos_rmse_m"] < 0.06  # the PID, the worst here, tracks to a few cm
    assert log.provenance["controller"] == name and log.provenance["controller_config"]
    if name in LEARNING:
        assert s["learner_updates"] >= 5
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
