"""The runner in the hard world: plant and controller parameters apart, the controller sees
estimates only, the log keeps truth, measurement and estimate, and every shipped scenario flies.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, ClassVar

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.control.controller import Transition
from mpc_pinn.control.pid import PIDController
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments import runner as runner_module
from mpc_pinn.experiments.log import ESTIMATE_KEY, OBSERVE_KEY
from mpc_pinn.experiments.metrics import control_period_ms, summarize
from mpc_pinn.experiments.registry import CONTROLLERS, controller_factory, resolve_settings
from mpc_pinn.experiments.runner import check_scenario, estimator_config, run
from mpc_pinn.world.catalog import shipped_scenarios
from mpc_pinn.world.scenario import load_scenario, scenario_from_dict

NOISY = {
    "duration_s": 3.0,
    "trajectory": {"kind": "square"},
    "plant": {"mass_factor": 1.2},
    "sensors": {"kind": "mocap_imu", "pos_noise_m": 0.002, "att_noise_deg": 0.5,
                "gyro_noise_rps": 0.02, "latency_steps": 2},
    "estimator": {"kind": "kalman"},
}  # fmt: skip


class Recorder(PIDController):
    """The PID, keeping what it was built with and every state and transition it was given."""

    built: ClassVar[list[PIDController]] = []

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        Recorder.built.append(self)
        self.states: list[np.ndarray] = []
        self.transitions: list[Transition] = []

    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        self.states.append(x.copy())
        return super().step(t, x)

    def observe(self, transition: Transition) -> None:
        self.transitions.append(transition)


def test_plant_and_controller_parameters_are_separate_objects() -> None:
    sc = scenario_from_dict(NOISY | {"model": {"motor_tau_s": 0.02}})
    Recorder.built.clear()
    log = run(sc, Recorder)
    (ctrl,) = Recorder.built
    assert ctrl.params == sc.nominal_params() and ctrl.params.motor_tau_s == 0.02
    assert ctrl.params.mass == pytest.approx(0.027)
    assert sc.plant_params().mass == pytest.approx(1.2 * 0.027)
    assert sc.plant_params() is not ctrl.params
    # The heavier plant needs more thrust than the controller's feed-forward: it shows in u.
    assert log.u[-48:].sum(axis=1).mean() > 1.1 * log.u_ff[-48:].sum(axis=1).mean()


def test_the_controller_sees_estimates_and_the_log_keeps_truth_measurement_estimate() -> None:
    sc = scenario_from_dict(NOISY)
    Recorder.built.clear()
    log = run(sc, Recorder)
    (ctrl,) = Recorder.built
    n = log.n_steps
    seen = np.stack(ctrl.states)
    np.testing.assert_array_equal(seen, log.x_est[:n])
    # Learners get the same estimates in their transitions (x and x_next), never the truth.
    np.testing.assert_array_equal(np.stack([tr.x for tr in ctrl.transitions]), log.x_est[:n])
    np.testing.assert_array_equal(
        np.stack([tr.x_next for tr in ctrl.transitions]), log.x_est[1 : n + 1]
    )
    assert np.abs(log.x_est - log.x).max() > 1e-4  # the estimate is not the truth
    # The newest measurement: noisy pose, gyro in the rate slots, no velocity for mocap_imu.
    y = log.y[1:]
    assert np.all(np.isnan(y[:, 7:10])) and np.all(np.isfinite(y[:, 0:7]))
    pos_noise = y[:, 0:3] - log.x[1:, 0:3]
    # Two physics steps (8.3 ms) old and noisy: off by the noise plus the motion since.
    assert 1e-3 < np.sqrt(np.mean(pos_noise**2)) < 1e-2
    # Tracking metrics are on the true position.
    s = summarize(log)
    err = np.linalg.norm(log.x[:, 0:3] - log.x_ref[:, 0:3], axis=1)[log.t >= 2.0 - 1e-9]
    assert s["pos_rmse_m"] == pytest.approx(np.sqrt(np.mean(err**2)))
    assert 0 < s["est_pos_rmse_m"] < 3e-3
    # The estimate each step flew on is timed (its filing: the fake-clock test below).
    est = log.info[ESTIMATE_KEY]
    assert est.shape == (n,) and np.all(est > 0)
    assert s["control_ms_p50"] > s["step_ms_p50"] and s["estimate_ms_p50"] > 0


def test_each_step_is_filed_with_the_estimate_it_flew_on_and_its_own_observe(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A fake clock that only the estimator and observe move: the estimate at t = k dt takes
    # k + 1 ms, the observe after step k 100 + k ms, so a value filed one index off shows.
    clock = [0.0]
    monkeypatch.setattr(runner_module, "time", SimpleNamespace(perf_counter=lambda: clock[0]))
    sc = scenario_from_dict(NOISY | {"duration_s": 0.5, "metric_start_s": 0.0})
    dt = sc.sim.dt

    class SlowEstimator:
        def __init__(self, inner: Any) -> None:
            self.inner = inner

        def __getattr__(self, name: str) -> Any:
            return getattr(self.inner, name)

        def update(self, t: float, measurements: Any) -> np.ndarray:
            clock[0] += 1e-3 * (round(t / dt) + 1)
            return self.inner.update(t, measurements)

    class SlowObserver(PIDController):
        def observe(self, transition: Transition) -> None:
            clock[0] += 1e-3 * (100 + round(transition.t / dt))

    make = runner_module.make_estimator
    monkeypatch.setattr(
        runner_module, "make_estimator", lambda *a, **kw: SlowEstimator(make(*a, **kw))
    )
    log = run(sc, SlowObserver)
    k = np.arange(log.n_steps)
    np.testing.assert_allclose(log.info[ESTIMATE_KEY], k + 1.0)
    np.testing.assert_allclose(log.info[OBSERVE_KEY], 100.0 + k)
    np.testing.assert_allclose(control_period_ms(log), k + 1.0)  # the steps take no time here


def test_a_controller_may_not_report_the_runners_own_info_keys() -> None:
    class Clash(PIDController):
        def step_info(self) -> dict[str, float]:
            return {OBSERVE_KEY: 0.0}

    with pytest.raises(ValueError, match="observe_ms"):
        run(load_scenario("square_wind").with_overrides(duration_s=0.2, metric_start_s=0.0), Clash)


def test_ideal_scenarios_keep_perfect_sensing() -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=1.0, metric_start_s=0.0)
    log = run(sc, PIDController)
    np.testing.assert_array_equal(log.x_est, log.x)
    np.testing.assert_array_equal(log.y[:, 0:7], log.x[:, 0:7])


def test_bad_estimator_table_names_the_key() -> None:
    sc = scenario_from_dict(NOISY | {"estimator": {"kind": "kalman", "gain": 1.0}})
    with pytest.raises(ConfigError, match=r"estimator\.gain"):
        estimator_config(sc)
    perfect = scenario_from_dict(NOISY | {"estimator": {}})
    with pytest.raises(ConfigError, match="perfect"):
        check_scenario(perfect)
    with pytest.raises(ConfigError, match="perfect"):
        run(perfect, PIDController)


def test_offset_free_estimates_a_constant_force_and_removes_the_offset() -> None:
    force = [0.006, -0.004, 0.0]  # N, held: 0.22 / -0.15 m/s² on the 27 g vehicle
    sc = scenario_from_dict(
        {"duration_s": 8.0, "trajectory": {"kind": "hover"}, "drag": {"enabled": False},
         "force": {"sigma_n": 0.0, "mean_n": force}}
    )  # fmt: skip
    built: list[Any] = []
    log = mp.fly(sc, "offset-free", on_build=built.append)
    d_hat = built[0].disturbance()
    np.testing.assert_allclose(d_hat, np.asarray(force) / 0.027, atol=0.01)
    nominal = summarize(run(sc, controller_factory("nominal")))
    offset_free = summarize(log)
    assert offset_free["pos_rmse_m"] < 0.1 * nominal["pos_rmse_m"]


def test_shipped_scenarios_include_the_hard_world() -> None:
    names = set(shipped_scenarios())
    assert {"square_real", "lemniscate_real", "endurance", "ground_skim"} <= names
    real = load_scenario("lemniscate_real")
    assert real.plant.mass_factor == pytest.approx(1.10)
    assert real.sim.motor_tau_s == pytest.approx(0.060)
    assert real.nominal_params().motor_tau_s == pytest.approx(0.045)
    assert real.sensors.kind == "mocap_imu" and real.sim.command_delay_steps == 1
    endurance = load_scenario("endurance")
    assert endurance.duration_s == 300.0 and endurance.battery.gain_end == pytest.approx(0.9)


@pytest.mark.parametrize("name", sorted(shipped_scenarios()))
def test_every_shipped_scenario_flies_briefly(name: str) -> None:
    sc = load_scenario(name).with_overrides(duration_s=2.5, metric_start_s=0.5)
    for controller in ("pid", "nominal"):
        log = run(sc, controller_factory(controller, resolve_settings(controller, sc)))
        assert not log.crashed, (name, controller, log.crash_reason)


#: Position RMSE (m) each controller must hold on 3 s of square_real (seed 1): 1.5 times what
#: it flew when set (pid 38.7 mm, nominal 67.2, dob 18.6, oracle 20.6, offset-free 23.0,
#: pinn-offline 67.1, pinn-online and -adam 35.1, pinn-online-kf 8.4, pinn-online-dob 19.0,
#: pinn-offline-dob 21.6; tests/data/reference_controllers.json).
REAL_RMSE_LIMIT_M = {
    "pid": 0.058, "nominal": 0.101, "dob": 0.028, "oracle": 0.031, "offset-free": 0.035,
    "pinn-offline": 0.101, "pinn-online": 0.053, "pinn-online-adam": 0.053,
    "pinn-online-kf": 0.013, "pinn-online-dob": 0.029, "pinn-offline-dob": 0.032,
}  # fmt: skip


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_every_controller_flies_the_realistic_square(name: str, flown) -> None:
    s = flown("square_real", name, 1, 3.0).summary()
    assert not s["crashed"], s["crash_reason"]
    assert s["pos_rmse_m"] < REAL_RMSE_LIMIT_M[name]


def test_seed_ranges_are_parsed_and_bad_ones_refused() -> None:
    from mpc_pinn.cli.commands import _seeds

    assert _seeds("0-3,7", ()) == (0, 1, 2, 3, 7)
    assert _seeds(None, (1, 2)) == (1, 2)
    for bad, match in (("3-1", "backwards"), ("0-3,2", "twice"), ("1,x", "integers"),
                       ("-1", "integers")):  # fmt: skip
        with pytest.raises(ConfigError, match=match):
            _seeds(bad, ())


def test_seed_table_gives_mean_sd_and_never_averages_a_crash_away() -> None:
    from mpc_pinn.experiments.compare import seed_table

    rows = [
        {"scenario": "a", "controller": "pid", "seed": 0, "pos_rmse_m": 0.01, "crashed": False},
        {"scenario": "a", "controller": "pid", "seed": 1, "pos_rmse_m": 0.03, "crashed": False},
        {"scenario": "a", "controller": "dob", "seed": 0, "pos_rmse_m": 0.02, "crashed": True},
        {"scenario": "a", "controller": "dob", "seed": 1, "pos_rmse_m": float("nan"),
         "crashed": True},
    ]  # fmt: skip
    lines = seed_table(rows)
    assert lines[2] == f"| pid | 2.00 ± {100 * np.std([0.01, 0.03], ddof=1):.2f} |"
    assert lines[3] == "| dob | 2.00 (2 of 2 crashed) |"


def test_best_variant_is_the_lowest_mean_and_a_crash_disqualifies() -> None:
    from mpc_pinn.experiments.studies import best_variants

    def row(variant: str, rmse: float, crashed: bool = False, scenario: str = "r") -> dict:
        return {"controller": "dob", "variant": variant, "scenario": scenario,
                "pos_rmse_m": rmse, "crashed": crashed}  # fmt: skip

    rows = [
        row("g1", 0.01),
        row("g1", 0.05),
        row("g2", 0.02),
        row("g2", 0.03),
        row("g3", 0.001, crashed=True),
        row("g3", 0.001),
        row("g1", 0.5, scenario="i"),
    ]
    best = best_variants(rows, {"real": ["r"], "ideal": ["i"]})  # fmt: skip
    assert best["dob"]["real"] == ("g2", pytest.approx(0.025))
    assert best["dob"]["ideal"] == ("g1", pytest.approx(0.5))


def test_oracle_is_told_everything_its_model_misses_from_the_true_states() -> None:
    # A plant 20% heavier hovering in still air: the model over-predicts the climb of the
    # thrust that holds the plant by 0.2 g, which the oracle reads from the true states.
    sc = scenario_from_dict(
        {"duration_s": 3.0, "metric_start_s": 1.0, "trajectory": {"kind": "hover"},
         "plant": {"mass_factor": 1.2}}
    )  # fmt: skip
    built: list[Any] = []

    def factory(*args: Any) -> Any:
        built.append(controller_factory("oracle", resolve_settings("oracle", sc))(*args))
        return built[-1]

    oracle = summarize(run(sc, factory))
    np.testing.assert_allclose(built[0].disturbance(), [0.0, 0.0, -0.2 * 9.8], atol=0.05)
    nominal = summarize(run(sc, controller_factory("nominal")))
    assert oracle["pos_rmse_m"] < 0.1 * nominal["pos_rmse_m"]
