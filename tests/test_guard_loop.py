"""The learning guard: a growing closed-loop oscillation and the multi-step error, and the fallback
to the frozen starting network (``mpc_pinn.learning.guard``, ``LearnedModel``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.guard import GuardConfig, LearningGuard, LoopWatch

DT = 1 / 48
HOVER = 0.066  # N per motor


def _feed(watch: LoopWatch, u: np.ndarray, omega: np.ndarray) -> list[str]:
    """Push the signals step by step; the reason the watch gives after each step."""
    reasons = []
    for uk, wk in zip(u, omega, strict=True):
        watch.push(uk, wk)
        reasons.append(watch.check())
    return reasons


def _oscillation(amplitude: np.ndarray, hz: float = 6.0) -> np.ndarray:
    """An antisymmetric (roll-like) thrust oscillation about hover, N, (steps, 4)."""
    t = np.arange(len(amplitude)) * DT
    s = amplitude * np.sin(2 * np.pi * hz * t)
    return HOVER + np.stack((s, -s, -s, s), axis=1)


N = 48 * 8  # 8 s of steps
QUIET_RATES = np.zeros((N, 3))


def test_a_growing_thrust_oscillation_trips_the_loop_watch() -> None:
    # Amplitude doubling every second from 1 mN: past the floor within the flight.
    amplitude = 0.001 * 2.0 ** (np.arange(N) * DT)
    reasons = _feed(LoopWatch(GuardConfig(), DT), _oscillation(amplitude), QUIET_RATES)
    tripped = [k for k, r in enumerate(reasons) if r]
    assert tripped and reasons[tripped[0]].startswith("growing thrust oscillation")
    # Not before the recent window's RMS step change has passed the floor.
    du = np.diff(_oscillation(amplitude), axis=0)
    w = round(0.5 / DT)
    k = tripped[0]
    assert np.sqrt(np.mean(du[k - w : k] ** 2)) > GuardConfig().thrust_floor_n * 0.95


def test_a_growing_body_rate_oscillation_trips_the_loop_watch() -> None:
    t = np.arange(N) * DT
    amplitude = 0.05 * 2.0**t  # rad/s
    omega = np.stack((amplitude * np.sin(2 * np.pi * 5 * t), 0 * t, 0 * t), axis=1)
    reasons = _feed(LoopWatch(GuardConfig(), DT), np.full((N, 4), HOVER), omega)
    assert any(r.startswith("growing body-rate oscillation") for r in reasons)


def test_a_steady_oscillation_noise_and_a_constant_offset_do_not_trip() -> None:
    config = GuardConfig()
    rng = np.random.default_rng(0)
    # Steady, and well above the floor: an oscillation that is not growing.
    steady = _oscillation(np.full(N, 0.03))
    assert not any(_feed(LoopWatch(config, DT), steady, QUIET_RATES))
    # Hover noise as the realistic scenarios have it (a few mN, a few tenths of rad/s per step).
    noise_u = HOVER + 0.004 * rng.standard_normal((N, 4))
    noise_w = 0.2 * rng.standard_normal((N, 3))
    assert not any(_feed(LoopWatch(config, DT), noise_u, noise_w))
    # A constant offset (a heavier vehicle, a steady wind) and one step in it.
    offset = np.full((N, 4), HOVER + 0.03)
    offset[N // 2 :] += 0.03
    assert not any(_feed(LoopWatch(config, DT), offset, np.full((N, 3), 0.5)))


def test_the_watch_waits_for_both_windows_and_skips_non_finite_steps() -> None:
    watch = LoopWatch(GuardConfig(loop_window_s=0.25, loop_reference_s=0.5), DT)
    assert (watch.recent, watch.reference) == (12, 24)
    for _ in range(36):  # 35 differences: one short of both windows
        watch.push(np.full(4, HOVER), np.zeros(3))
    assert watch.levels() is None
    watch.push(np.full(4, np.nan), np.zeros(3))
    assert watch.levels() is None
    watch.push(np.full(4, HOVER), np.zeros(3))
    assert watch.levels() == (0.0, 0.0, 0.0, 0.0)


def _growing_guard(frozen_err: float, divergence: float) -> list[str]:
    """A learning guard fed a growing oscillation and these multi-step numbers (m/s)."""
    guard = LearningGuard(GuardConfig(), DT)
    amplitude = 0.001 * 2.0 ** (np.arange(N) * DT)
    reasons = []
    for uk in _oscillation(amplitude):
        guard.loop.push(uk, np.zeros(3))
        guard.push_rollout(frozen_err, frozen_err, divergence)
        reasons.append(guard.check())
    return reasons


def test_the_loop_trips_the_learning_guard_only_once_learning_changed_the_model() -> None:
    c = GuardConfig()
    # The live model still predicts as the frozen one did: the oscillation is not learning's.
    assert not any(_growing_guard(0.05, 0.0))
    assert not any(_growing_guard(0.001, 0.9 * c.changed_mps))
    # Changed by more than the absolute floor and a good part of the frozen network's error.
    reasons = _growing_guard(0.001, 1.1 * c.changed_mps)
    assert any(r.startswith("growing thrust oscillation") for r in reasons)
    assert any(_growing_guard(0.1, 1.1 * c.changed_fraction * 0.1))
    # The starting network itself 1 m/s off the flight, learning moved it by a fifth of that:
    # the oscillation is the starting network's too.
    assert not any(_growing_guard(1.0, 0.9 * c.changed_fraction * 1.0))


def test_a_multi_step_error_above_the_frozen_networks_trips_the_learning_guard() -> None:
    c = GuardConfig()
    guard = LearningGuard(c, DT)
    bad = c.rollout_ratio * 0.02 + c.rollout_floor_mps + 0.01
    for _ in range(c.rollout_window - 1):
        guard.push_rollout(bad, 0.02, 0.1)
        assert guard.check() == ""  # the window is not full yet
    guard.push_rollout(bad, 0.02, 0.1)
    assert guard.check().startswith("multi-step error above the frozen network's")
    # Just under the bound: no trip; non-finite errors are not counted.
    ok = LearningGuard(c, DT)
    for _ in range(c.rollout_window):
        ok.push_rollout(bad - 0.02, 0.02, 0.1)
        ok.push_rollout(float("nan"), 0.02, 0.1)
    assert ok.check() == ""
    assert guard.trip(1.5, guard.check()) and not guard.trip(2.0, "again")
    assert guard.summary() == {
        "model_fallbacks_frozen": 1,
        "model_fallback_frozen_reason": "multi-step error above the frozen network's",
        "model_fallback_frozen_s": 1.5,
    }


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("learning", 1),
        ("loop_window_s", 0.0),
        ("loop_reference_s", -1.0),
        ("loop_growth", 1.0),
        ("loop_growth", float("nan")),
        ("thrust_floor_n", float("inf")),
        ("rate_floor_radps", 0),
        ("changed_mps", -0.01),
        ("changed_fraction", 0.0),
        ("rollout_steps", 0),
        ("rollout_steps", 2.5),
        ("rollout_window", True),
        ("rollout_ratio", 0.5),
        ("rollout_floor_mps", "0.05"),
        ("window", 0),
    ],
)
def test_bad_settings_are_refused_naming_the_field_and_value(field: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=rf"GuardConfig\.{field} .*{value!r}"):
        GuardConfig(**{field: value})


# -- in flight -------------------------------------------------------------------------------
# Learning that hurts: a Kalman head allowed to wander ten thousand times faster than shipped
# chases the noise, and on square_real seed 1 its loop builds a thrust oscillation from about
# 4 s that flips the vehicle at 4.8 s; the frozen network (pinn-offline) flies the scenario.
HURTS = {"head.process_noise": 0.1}


def _fly(overrides: dict[str, Any]) -> tuple[mp.Log, dict[str, Any], Any]:
    built: list[Any] = []
    log = mp.fly(
        "square_real", "pinn-online-kf", seed=1, duration_s=5.5, overrides=overrides,
        on_build=built.append,
    )  # fmt: skip
    return log, log.summary(), built[0].learned


def test_learning_that_hurts_falls_back_to_the_frozen_network_and_flies(caplog) -> None:
    with caplog.at_level("WARNING", logger="mpc_pinn.learning.pinn_mpc"):
        log, s, learned = _fly(HURTS)
    assert not s["crashed"]
    assert s["model_fallbacks_frozen"] == 1
    assert s["model_fallback_frozen_reason"].startswith("growing")
    assert 4.0 < s["model_fallback_frozen_s"] < 4.6
    assert s["model_fallbacks"] == 0  # the nominal-model fallback had no part in it
    warnings = [r for r in caplog.records if "frozen starting network" in r.getMessage()]
    assert len(warnings) == 1
    # From the trip on it flies the starting network (the head's output layer reverted), and
    # the head and the learner stop.
    on = log.info["on_frozen"].astype(bool)
    k = int(np.argmax(on))
    assert on[k:].all() and log.t[k] > s["model_fallback_frozen_s"]
    assert learned.pinn.net is learned._start_net
    assert s["head_updates"] < s["steps"] - 48
    # Without the learning guard the same learning flips the vehicle.
    _, unguarded, _ = _fly({**HURTS, "guard.learning": False})
    assert unguarded["crashed"] and "model_fallbacks_frozen" not in unguarded


def test_a_frozen_controller_has_no_learning_guard() -> None:
    log = mp.fly("square_real", "pinn-offline", seed=1, duration_s=0.5)
    s = log.summary()
    assert "model_fallbacks_frozen" not in s and "on_frozen" not in log.info
