"""The PINN as the MPC's model: exact Jacobians, nominal equivalence, determinism, learning."""

from __future__ import annotations

from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.func import jacrev, vmap

from mpc_pinn.control.mpc import MPCController, MPCSettings
from mpc_pinn.control.pid import PIDController
from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.control.qp import MPCConfig, OSQPSettings
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.flights import fly
from mpc_pinn.experiments.registry import controller_factory
from mpc_pinn.experiments.runner import run
from mpc_pinn.learning.checkpoint import load_checkpoint, save_checkpoint, shipped_checkpoint
from mpc_pinn.learning.config import (
    LearnerConfig,
    PINNConfig,
    PINNOnlineDOBSettings,
    PINNOnlineSettings,
    PINNSettings,
    loop_learner_config,
)
from mpc_pinn.learning.network import PINN
from mpc_pinn.learning.pinn_model import PINNModel
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.world.scenario import load_scenario, scenario_from_dict


@pytest.fixture(scope="module")
def states() -> tuple[np.ndarray, np.ndarray]:
    d = fly(load_scenario("lemniscate_wind").with_overrides(duration_s=3.0), PIDController)
    idx = np.linspace(0, len(d) - 1, 20).astype(int)
    return d.x[idx], d.u[idx]


@pytest.mark.parametrize("structure", ["full", "residual"])
def test_exact_relu_jacobian_matches_jacrev_and_finite_differences(structure: str, states) -> None:
    net, _ = load_checkpoint(shipped_checkpoint(structure))
    model = PINNModel(net)
    xs, us = states
    out, jac = model.network_jacobian(xs, us)
    x, u = torch.as_tensor(xs), torch.as_tensor(us)
    jx, ju = vmap(jacrev(lambda a, b: net.network(a, b), argnums=(0, 1)))(x, u)
    ref = torch.cat((jx, ju), dim=-1).detach().numpy()
    assert np.abs(ref).max() > 1e-3  # not a dead network
    np.testing.assert_allclose(jac, ref, atol=1e-5 * np.abs(ref).max())
    # The model's float64 numpy copy of the layers predicts what the float32 torch layers do.
    with torch.no_grad():
        out_ref, next_ref = net.network(x, u).numpy(), net(x, u).numpy()
    np.testing.assert_allclose(out, out_ref, rtol=0, atol=1e-4 * np.abs(out_ref).max())
    steps = np.stack([model.step(xi, ui) for xi, ui in zip(xs, us, strict=True)])
    np.testing.assert_allclose(steps, next_ref, rtol=0, atol=1e-4 * np.abs(out_ref).max() * net.dt)
    a, b, c = model.linearize(xs, us)
    affine = np.einsum("nij,nj->ni", a, xs) + np.einsum("nij,nj->ni", b, us) + c
    # Exact at the linearisation points up to float64 rounding (6.0e-15 measured).
    np.testing.assert_allclose(affine, steps, rtol=0, atol=1e-12)

    # Finite differences away from kinks: per input, the largest step (1% down to 0.01% of the
    # input's spread) whose ± points keep the ReLU activation pattern of the point itself.
    def pattern(x: np.ndarray, u: np.ndarray) -> list[torch.Tensor]:
        with torch.no_grad():
            _, hidden = net.network(torch.as_tensor(x), torch.as_tensor(u), return_hidden=True)
        return [h > 0 for h in hidden]

    k = 7
    base, cols, checked = pattern(xs[k], us[k]), [], []
    for j, e in enumerate(np.eye(13)):
        for h in 1e-2 * net.in_std[j].item() * np.array([1.0, 0.1, 0.01]):
            same = all(
                torch.equal(p, q)
                for s in (1, -1)
                for p, q in zip(pattern(xs[k] + s * h * e, us[k]), base, strict=True)
            )
            if same:
                cols.append(
                    (model.step(xs[k] + h * e, us[k]) - model.step(xs[k] - h * e, us[k])) / (2 * h)
                )
                checked.append(j)
                break
    assert len(checked) >= 10
    fd = np.stack(cols, axis=1)
    np.testing.assert_allclose(a[k][:, checked], fd, atol=5e-3)  # second-order terms of n(q)


def test_jacobian_options_keep_the_prediction_and_drop_only_the_named_columns(states) -> None:
    net, _ = load_checkpoint(shipped_checkpoint("residual"))
    xs, us = states
    full = PINNModel(net, jit=False)
    a_nom, b_nom, _ = full.nominal.linearize(xs, us)
    a_full, b_full, _ = full.linearize(xs, us)
    steps = np.stack([full.step(xi, ui) for xi, ui in zip(xs, us, strict=True)])
    vel = slice(7, 10)
    assert np.abs(a_full - a_nom)[:, :, vel].max() > 1e-4  # the learned drag's damping
    assert np.abs(b_full - b_nom).max() > 0 and np.abs(a_full - a_nom)[:, :, :7].max() > 0
    for jacobian in ("velocity", "none"):
        a, b, c = PINNModel(net, jit=False, jacobian=jacobian).linearize(xs, us)
        # Exact at the linearisation points whatever is left out.
        affine = np.einsum("nij,nj->ni", a, xs) + np.einsum("nij,nj->ni", b, us) + c
        np.testing.assert_allclose(affine, steps, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b, b_nom)
        other = np.ones(13, dtype=bool)
        if jacobian == "velocity":
            other[vel] = False
            np.testing.assert_allclose(a[:, :, vel], a_full[:, :, vel], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(a[:, :, other], a_nom[:, :, other])
    full_net, _ = load_checkpoint(shipped_checkpoint("full"))
    with pytest.raises(ConfigError, match="residual"):
        PINNModel(full_net, jit=False, jacobian="velocity")
    with pytest.raises(ConfigError, match="jacobian must be one of"):
        PINNModel(net, jit=False, jacobian="partial")
    with pytest.raises(ConfigError, match="nominal model steps with rk4"):
        PINNModel(net, jit=False, nominal=NominalModel(integrator="rk4", jit=False))


@pytest.mark.parametrize("motor_tau_s", [0.0, 0.05])
def test_residual_pinn_with_zero_output_flies_exactly_like_the_nominal_mpc(
    tmp_path: Path, motor_tau_s: float
) -> None:
    """Also with motor states (a 50 ms plant lag, told): the same wrapper around either model."""
    ckpt = save_checkpoint(PINN("residual"), tmp_path / "zero.pt")  # output layer starts at zero
    sc = load_scenario("lemniscate_wind").with_overrides(duration_s=3.0)
    fly_params = {}
    if motor_tau_s:
        sc = replace(sc, sim=replace(sc.sim, motor_tau_s=motor_tau_s))
        fly_params = {"params": CrazyflieParams(motor_tau_s=motor_tau_s)}
    # No solve-time limit: a machine hiccup in one run only would make the runs differ.
    cfg = MPCConfig(osqp=OSQPSettings(time_limit_s=0.0))
    nominal = run(sc, partial(MPCController, settings=MPCSettings(mpc=cfg)), **fly_params)
    pinn_settings = PINNSettings(mpc=cfg, pinn=PINNConfig(checkpoint=str(ckpt)))
    pinn = run(sc, controller_factory("pinn-offline", pinn_settings), **fly_params)
    assert not nominal.crashed and nominal.n_steps == 144
    np.testing.assert_array_equal(pinn.x, nominal.x)
    np.testing.assert_array_equal(pinn.u, nominal.u)


def test_closed_loop_learning_is_deterministic_in_sync_mode() -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=3.0)
    cfg = LearnerConfig(batch_samples=25, iterations=20, mode="emulated", latency_steps=2, seed=4)
    mpc = MPCConfig(osqp=OSQPSettings(time_limit_s=0.0))  # as above: no hiccup-driven fallback
    settings = PINNOnlineSettings(mpc=mpc, learner=cfg)
    make = controller_factory("pinn-online", settings)
    a, b = run(sc, make), run(sc, make)
    assert a.controller_summary["learner_updates"] >= 3
    assert a.controller_summary["learner_applied"] >= 1
    np.testing.assert_array_equal(a.x, b.x)
    other = replace(settings, learner=replace(cfg, seed=5))
    c = run(sc, controller_factory("pinn-online", other))
    assert np.abs(c.x - a.x).max() > 0


def test_online_pinn_removes_most_of_the_steady_wind_offset() -> None:
    sc = scenario_from_dict(
        {"duration_s": 10.0, "trajectory": {"kind": "hover"}, "wind": {"steady": [3.0, 0.0, 0.0]}},
        default_name="steady_hover",
    )
    nominal = run(sc, MPCController)
    fixed = PINNOnlineSettings(learner=replace(loop_learner_config(), latency_steps=3))
    online = run(sc, controller_factory("pinn-online", fixed))
    late = slice(-96, None)  # the last two seconds
    err = lambda log: np.linalg.norm(log.x[late, 0:3] - log.x_ref[late, 0:3], axis=1).mean()  # noqa: E731
    assert err(nominal) > 0.02  # the steady push: centimetres off
    assert err(online) < 0.35 * err(nominal)
    assert online.controller_summary["learner_accepted"] >= 3  # 4 measured: then none is better


def test_frozen_pinn_with_observer_removes_the_wind_offset_without_learning() -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=5.0)
    nominal = run(sc, MPCController)
    hybrid = run(sc, controller_factory("pinn-offline-dob"))
    assert "learner_updates" not in hybrid.controller_summary
    err = lambda log: np.linalg.norm(log.x[96:, 0:3] - log.x_ref[96:, 0:3], axis=1).mean()  # noqa: E731
    assert err(hybrid) < 0.1 * err(nominal)


@pytest.mark.parametrize("observer_in_target", [True, False])
def test_hybrid_learns_the_step_less_the_observers_share(observer_in_target: bool) -> None:
    from mpc_pinn.control.controller import Transition
    from mpc_pinn.experiments.registry import make_controller
    from mpc_pinn.vehicle.params import CRAZYFLIE
    from mpc_pinn.world.trajectories import Hover

    sync = replace(PINNOnlineDOBSettings().learner, mode="sync")
    settings = PINNOnlineDOBSettings(learner=sync, observer_in_target=observer_in_target)
    ctl = make_controller("pinn-online-dob", Hover(), CRAZYFLIE, 1 / 48, settings)
    x = np.r_[0.0, 0.0, 1.0, 1.0, np.zeros(9)]
    u = np.full(4, CRAZYFLIE.hover_thrust)
    x_next = ctl.model.step(x, u) + np.r_[np.zeros(7), 0.01, 0.0, 0.0, np.zeros(3)]
    ctl.disturbance_part._d_hat = np.array([0.2, 0.0, 0.0])  # what the MPC predicted with
    share = ctl.model.disturbance_matrix @ ctl.disturbance()
    ctl.observe(Transition(0.0, x, u, x_next))
    # The learner keeps the sample until its window is full: its one-step target (y − x) / T.
    (_, _, target, _, _) = ctl.learned.learner._recent[-1]
    want = x_next - share if observer_in_target else x_next
    np.testing.assert_allclose(x + target * ctl.dt, want, rtol=0, atol=1e-15)
    assert np.abs(share).max() > 1e-3 and not np.allclose(ctl.disturbance(), 0.2)  # it moved


def test_the_two_time_scale_controller_adapts_its_output_layer_every_window() -> None:
    from mpc_pinn.experiments.metrics import summarize
    from mpc_pinn.experiments.registry import controller_factory, resolve_settings
    from mpc_pinn.experiments.runner import run
    from mpc_pinn.world.scenario import load_scenario

    sc = load_scenario("square_wind").with_overrides(duration_s=3.0)
    settings = resolve_settings("pinn-online-kf", sc)
    log = run(sc, controller_factory("pinn-online-kf", settings))
    s = summarize(log)
    # One filter step per full window of observed steps (a new network restarts the window).
    assert 0 < s["head_updates"] <= s["learner_samples"] - settings.head.window + 1
    assert s["head_skipped"] == 0 and not log.crashed


def test_the_two_time_scale_controller_needs_a_residual_network(tmp_path) -> None:
    from mpc_pinn.errors import ConfigError
    from mpc_pinn.experiments.registry import make_controller, resolve_settings
    from mpc_pinn.learning.checkpoint import shipped_checkpoint
    from mpc_pinn.vehicle.params import CRAZYFLIE
    from mpc_pinn.world.trajectories import Hover

    full = str(shipped_checkpoint("full"))
    settings = resolve_settings("pinn-online-kf", overrides={"pinn.checkpoint": full})
    with pytest.raises(ConfigError, match="residual"):
        make_controller("pinn-online-kf", Hover(), CRAZYFLIE, 1 / 48, settings)


def test_prediction_errors_are_recorded_for_the_live_and_the_frozen_network() -> None:
    from mpc_pinn.experiments.registry import controller_factory, resolve_settings
    from mpc_pinn.experiments.runner import run
    from mpc_pinn.world.scenario import load_scenario

    sc = load_scenario("square_wind").with_overrides(duration_s=6.0)
    overrides = {"record_prediction_error": True, "learner.latency_steps": 1}
    log = run(sc, controller_factory("pinn-online", resolve_settings("pinn-online", sc, overrides)))
    live, frozen = log.info["live_vel_err_mps"], log.info["frozen_vel_err_mps"]
    assert np.all(np.isfinite(live)) and np.all(np.isfinite(frozen))
    # Perfect sensing: the estimated states are the true ones.
    np.testing.assert_array_equal(live, log.info["true_live_vel_err_mps"])
    # Until the first network goes live the two are one model; then learning pays in wind.
    assert live[0] == frozen[0]
    late = slice(len(live) // 2, None)
    assert np.sqrt(np.mean(live[late] ** 2)) < 0.7 * np.sqrt(np.mean(frozen[late] ** 2))
    s = log.controller_summary
    for key in ("live_vel_err_mps", "frozen_vel_err_mps", "true_live_vel_err_mps"):
        assert s[f"{key}_rms"] == pytest.approx(np.sqrt(np.mean(log.info[key] ** 2)), rel=1e-9)


@pytest.mark.parametrize("name", ["pinn-offline", "pinn-online-dob"])
def test_a_pinn_controller_hands_its_networks_correction_to_the_estimator(name: str) -> None:
    from mpc_pinn.experiments.registry import make_controller
    from mpc_pinn.vehicle.params import CRAZYFLIE
    from mpc_pinn.vehicle.state import VEL, make_state
    from mpc_pinn.world.scenario import load_scenario

    sc = load_scenario("square_wind")
    ctrl = make_controller(name, sc.build_trajectory(), CRAZYFLIE, sc.sim.dt)
    try:
        x = make_state(pos=np.array([0.0, 0.0, 1.0]), vel=np.array([2.0, -1.0, 0.5]))
        u = CRAZYFLIE.hover_input()
        accel, _ = ctrl.model_correction(x, u)
        pinn = ctrl.learned.pinn
        change = (pinn.step(x, u) - pinn.nominal.step(x, u))[VEL] / sc.sim.dt
        # The shipped network's correction at 2.3 m/s: small (m/s²), not zero.
        assert np.abs(change).max() > 1e-4
        np.testing.assert_allclose(accel - ctrl.disturbance(), change, rtol=1e-12, atol=1e-12)
        ctrl.learned.pinn.nominal_only = (
            True  # on the guard's fallback: no correction of the network
        )
        accel, _ = ctrl.model_correction(x, u)
        np.testing.assert_allclose(accel, ctrl.disturbance(), atol=1e-15)
    finally:
        ctrl.close()
