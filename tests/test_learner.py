"""The online learners: cadence, refusals, the gate, determinism, one interface for every mode."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest
import torch

from mpc_pinn.control.pid import PIDController
from mpc_pinn.errors import ConfigError, MpcPinnError
from mpc_pinn.experiments.flights import fly
from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.learning.dataset import Dataset
from mpc_pinn.learning.emulated import EmulatedLearner
from mpc_pinn.learning.gate import PairedBlocks, Trial
from mpc_pinn.learning.learner import make_learner
from mpc_pinn.learning.network import PINN
from mpc_pinn.learning.online import OnlineLearner
from mpc_pinn.learning.parallel import ProcessLearner, ThreadLearner
from mpc_pinn.world.scenario import load_scenario

FAST = {"iterations": 20, "batch_samples": 50}


@pytest.fixture(scope="module")
def windy() -> Dataset:
    return fly(load_scenario("square_wind").with_overrides(duration_s=6.0), PIDController)


def stream(learner: OnlineLearner, data: Dataset, n: int | None = None) -> None:
    for i in range(n or len(data)):
        learner.push(data.x[i], data.u[i], data.y[i])


def test_windows_come_from_consecutive_samples_and_are_tested_before_training(
    windy: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    tested = []
    real_add = Trial.add
    monkeypatch.setattr(
        Trial, "add", lambda self, d, f: (tested.append((len(d), f.min())), real_add(self, d, f))
    )
    learner = OnlineLearner(PINN("residual"), LearnerConfig(**FAST, target_window=4))
    stream(learner, windy, 250)
    # 250 samples make 247 windows of 4 (one per sample from the 4th on): 4 updates of 50.
    assert learner.stats["windows"] == 247 and learner.stats["updates"] == 4
    assert len(learner._pending) == 47
    # The first candidate was trained on windows 0-49, i.e. samples 0-52. The next batch's
    # windows start at samples 50-99: it is tested on the 47 that start after sample 52.
    assert tested[0] == (47, 53)
    s = learner.summary()
    assert s["proposed"] >= 1 and s["accepted"] + s["rejected"] + s["expired"] >= 1
    assert s["update_s_p50"] > 0


def test_a_refused_sample_leaves_a_gap_no_block_spans(windy: Dataset) -> None:
    """One-step windows never go missing, so only the stream index marks the gap."""
    learner = OnlineLearner(PINN("residual"), LearnerConfig(**FAST, gate_block=5))
    x = windy.x.copy()
    x[7, 7] = 100.0  # m/s: absurd
    for i in range(12):
        learner.add(x[i], windy.u[i], windy.y[i])
    assert learner.stats["refused"] == 1
    first = np.asarray(learner._pending.first)
    assert 7 not in first and first.max() == 11  # sample 8 keeps its index
    blocks = PairedBlocks(span=5, window=1)
    blocks.add(first.astype(float), first)
    assert np.allclose(blocks.means(), [1.5])  # samples 0-3; the block of 5-8 lacks sample 7


def test_a_window_target_is_the_mean_of_its_steps_and_telescopes(windy: Dataset) -> None:
    learner = OnlineLearner(PINN("residual"), LearnerConfig(**FAST, target_window=5))
    stream(learner, windy, 12)
    w = learner._pending
    assert len(w) == 8
    dt = learner.net.dt
    # Window i holds samples i..i+4; its target is (x_{i+5} − x_i) / (5 T) for this stream.
    for i in (0, 7):
        assert np.allclose(w.x[i], windy.x[i : i + 5]) and np.allclose(w.u[i], windy.u[i : i + 5])
        assert np.allclose(w.target[i], (windy.y[i + 4] - windy.x[i]) / (5 * dt), atol=1e-9)


def test_collocation_points_follow_the_flown_data(windy: Dataset) -> None:
    cfg = LearnerConfig(iterations=1, batch_samples=8, collocation_refresh=10)
    learner = OnlineLearner(PINN("residual"), cfg)
    stream(learner, windy, 8 * 30)
    # Redrawn when the flown data has doubled (8, 16, 32, 64, 128 samples), then every 10.
    assert list(learner.stats["collocation_draws"]) == [1, 2, 4, 8, 16, 26]


def test_absurd_and_nan_samples_are_refused_counted_and_logged_once(
    windy: Dataset, caplog: pytest.LogCaptureFixture
) -> None:
    learner = OnlineLearner(PINN("full"), LearnerConfig(**FAST))
    x, u, y = windy.x[0], windy.u[0], windy.y[0]
    assert learner.push(x, u, y)
    bad_nan = y.copy()
    bad_nan[8] = np.nan
    jump = y.copy()
    jump[0] += 5.0
    fast = y.copy()
    fast[7] = 50.0
    assert not learner.push(x, u, bad_nan)
    assert not learner.push(x, u, jump)
    assert not learner.push(x, u, fast)
    assert not learner.push(x, np.ones(3), y)
    assert learner.stats["refused"] == 4 and learner.stats["samples"] == 1
    refusals = [r for r in caplog.records if "refused" in r.getMessage()]
    assert len(refusals) == 1 and refusals[0].levelname == "WARNING"
    assert learner.summary()["refused"] == 4
    # A refused sample breaks the stream: no window spans it.
    windowed = OnlineLearner(PINN("full"), LearnerConfig(**FAST, target_window=2))
    for i in range(3):
        windowed.push(windy.x[i], windy.u[i], windy.y[i])
    windowed.push(x, u, bad_nan)
    for i in range(3, 5):
        windowed.push(windy.x[i], windy.u[i], windy.y[i])
    assert windowed.stats["windows"] == 2 + 1


@pytest.fixture(scope="module")
def windy_long() -> Dataset:
    return fly(load_scenario("square_wind").with_overrides(duration_s=12.0), PIDController)


def test_learning_removes_the_steady_wind_error(windy_long: Dataset) -> None:
    # 12 s: with 6 s the gate accepted one or two candidates and the error fell by 2-50%
    # depending on the initial weights (seeds 0-3, a stand-in for another machine's rounding);
    # with 12 s it falls by 45-55% on each.
    windy = windy_long
    torch.manual_seed(0)  # the hidden layers' initial weights, whatever ran before
    net = PINN("residual")
    learner = OnlineLearner(net, LearnerConfig(iterations=50, batch_samples=25))
    before = np.abs(learner.predict(windy.x[-1], windy.u[-1]) - windy.y[-1])[7:9].max()
    stream(learner, windy)
    assert learner.stats["accepted"] >= 2
    x, u, y = windy.tensors()
    with torch.no_grad():
        err_live = (learner.net(x[-96:], u[-96:]) - y[-96:])[:, 7:10].numpy()
        err_nominal = (net(x[-96:], u[-96:]) - y[-96:])[:, 7:10].numpy()
    # The residual learned most of the wind's mean effect on the velocity.
    assert np.sqrt((err_live**2).mean()) < 0.7 * np.sqrt((err_nominal**2).mean())
    assert before > 0


def test_the_gate_rejects_worse_weights_keeps_the_live_ones_and_rolls_back(
    windy: Dataset,
) -> None:
    # A learning rate this large wrecks the network: every candidate must be refused.
    cfg = LearnerConfig(iterations=20, batch_samples=25, lr=5.0)
    learner = OnlineLearner(PINN("residual"), cfg)
    live_before = {k: v.clone() for k, v in learner.net.state_dict().items()}
    cbp_before = learner._cbp.state_dict()
    rolled_back = []
    real = learner._restore

    def watch(snap):  # check what a rejection restores: the live weights and CBP state
        real(snap)
        rolled_back.append(learner._cbp.state_dict())
        assert all(torch.equal(learner._train.state_dict()[k], v) for k, v in live_before.items())

    learner._restore = watch
    stream(learner, windy)
    s = learner.summary()
    assert s["rejected"] >= 2 and s["accepted"] == 0 and len(rolled_back) == s["rejected"]
    for k, v in learner.net.state_dict().items():
        assert torch.equal(v, live_before[k])
    for state in rolled_back:  # CBP's utilities and ages came back with the weights
        for key in ("age", "utility"):
            assert all(map(torch.equal, state[key], cbp_before[key]))


def test_a_rejection_after_an_acceptance_rolls_back_to_the_accepted_state(windy: Dataset) -> None:
    """Weights, Adam's counts and moments, CBP's state: all back to the accepted candidate's.

    A sound learning rate until a candidate is accepted, then one that wrecks every update.
    """
    torch.manual_seed(0)
    # No monitor: a fallback would restore the start's snapshot, not the accepted one.
    cfg = LearnerConfig(iterations=40, batch_samples=25, lr=5e-3, monitor=False)
    learner = OnlineLearner(PINN("residual"), cfg)
    i = 0
    while learner.stats["accepted"] == 0 and i < len(windy):
        learner.push(windy.x[i], windy.u[i], windy.y[i])
        i += 1
    assert learner.stats["accepted"] == 1, "no acceptance to roll back to"
    anchor = learner._anchor
    live = {k: v.clone() for k, v in learner.net.state_dict().items()}
    restored = []
    real_restore = learner._restore

    def restore(snap):
        real_restore(snap)
        weights = {k: v.clone() for k, v in learner._train.state_dict().items()}
        restored.append((snap, weights, learner._opt.snapshot(), learner._cbp.snapshot()))

    learner._restore = restore
    for group in learner._opt.param_groups:
        group["lr"] = 5.0
    for j in range(i, len(windy)):
        learner.push(windy.x[j], windy.u[j], windy.y[j])
    s = learner.summary()
    assert s["rejected"] >= 1 and s["accepted"] == 1 and restored
    for snap, weights, opt, cbp in restored:
        assert snap is anchor  # the accepted candidate's snapshot, not the start's
        assert all(torch.equal(weights[k], v) for k, v in snap.weights.items())
        for got, want in zip(opt.buffers, anchor.optimizer.buffers, strict=True):
            assert all(map(torch.equal, got, want))  # step counts and both moments
        assert all(map(torch.equal, cbp.age, anchor.cbp.age)) and cbp.t == anchor.cbp.t
        assert all(map(torch.equal, cbp.utility, anchor.cbp.utility))
    for k, v in learner.net.state_dict().items():  # the accepted network still flies
        assert torch.equal(v, live[k])
    assert any(not torch.equal(live[k], v) for k, v in learner._start.weights.items())


@pytest.mark.parametrize("seed", [3, 4])
def test_the_gate_holds_under_time_correlated_noise(windy: Dataset, seed: int) -> None:
    # Targets from the frozen model itself plus a time-correlated disturbance (AR(1), 10
    # steps) no function of (x, u) can know: whatever a candidate learns is noise. A gate on
    # interleaved samples accepts such fits; one on later data keeps the frozen model, while
    # without a gate the learner makes the model worse on the later half of the flight.
    torch.manual_seed(seed)  # the hidden layers' initial weights, whatever ran before
    frozen = PINN("residual")
    x, u, _ = windy.tensors()
    with torch.no_grad():
        y = frozen(x, u).numpy()
    rng = np.random.default_rng(seed)
    a, d = np.exp(-1 / 10), np.zeros((len(windy), 3))
    for i in range(1, len(windy)):
        d[i] = a * d[i - 1] + np.sqrt(1 - a * a) * rng.normal(0.0, 0.5, 3)  # m/s²
    y[:, 7:10] += d * frozen.dt
    half = len(windy) // 2
    ratio = {}
    for gate in (True, False):
        cfg = LearnerConfig(iterations=40, batch_samples=20, lr=5e-3, monitor=False,
                            target_window=8, gate=gate, gate_min_blocks=2,
                            gate_max_blocks=4)  # fmt: skip
        learner = OnlineLearner(copy.deepcopy(frozen), cfg)
        for i in range(half):
            learner.push(windy.x[i], windy.u[i], y[i])
        with torch.no_grad():
            errors = [((net(x[half:], u[half:]) - torch.as_tensor(y[half:]))[:, 7:10] ** 2).mean()
                      for net in (learner.net, frozen)]  # fmt: skip
        ratio[gate] = float(errors[0] / errors[1])
        if gate:
            s = learner.summary()
            assert s["proposed"] >= 2 and s["accepted"] == 0, s
    assert ratio[True] == 1.0 < 1.01 < ratio[False]


def test_the_monitor_falls_back_to_the_frozen_network_counted_and_logged_once(
    windy: Dataset, caplog: pytest.LogCaptureFixture
) -> None:
    # No gate: every update goes live, and this learning rate makes them bad.
    cfg = LearnerConfig(iterations=20, batch_samples=10, lr=1.0, gate=False, monitor_blocks=4)
    start = PINN("residual")
    learner = OnlineLearner(start, cfg)
    handed_out = []
    for i in range(len(windy)):
        learner.push(windy.x[i], windy.u[i], windy.y[i])
        if (net := learner.poll()) is not None:
            handed_out.append(net)
    s = learner.summary()
    assert s["fallbacks"] >= 1
    assert any(net is start for net in handed_out)  # the frozen network was handed out
    warnings = [r for r in caplog.records if "falling back" in r.getMessage()]
    assert len(warnings) == 1


def test_sync_mode_is_deterministic_under_a_seed(windy: Dataset) -> None:
    def go(seed: int) -> dict[str, torch.Tensor]:
        lrn = OnlineLearner(PINN("full"), LearnerConfig(**FAST, seed=seed, gate=False))
        torch.manual_seed(123)  # the initial weights
        stream(lrn, windy, 130)
        return lrn._train.state_dict()

    torch.manual_seed(0)
    a = go(1)
    torch.manual_seed(0)
    b = go(1)
    torch.manual_seed(0)
    c = go(2)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_sync_poll_hands_out_each_accepted_network_once(windy: Dataset) -> None:
    learner = OnlineLearner(PINN("residual"), LearnerConfig(**FAST, gate=False))
    polled = []
    for i in range(200):
        learner.push(windy.x[i], windy.u[i], windy.y[i])
        net = learner.poll()
        if net is not None:
            polled.append(net)
            assert learner.poll() is None  # once
    s = learner.summary()
    assert s["accepted"] == len(polled) == s["delivered"] >= 2
    assert polled[-1] is learner.net and len({id(n) for n in polled}) == len(polled)


def test_emulated_learner_hands_networks_out_after_the_latency(windy: Dataset) -> None:
    cfg = LearnerConfig(**FAST, gate=False, mode="emulated", latency_steps=7)
    learner = make_learner(PINN("residual"), cfg)
    assert isinstance(learner, EmulatedLearner)
    accepted_at, polled_at = [], []
    for i in range(200):
        before = learner.summary()["accepted"]
        learner.push(windy.x[i], windy.u[i], windy.y[i])
        if learner.summary()["accepted"] > before:
            accepted_at.append(i)
        if learner.poll() is not None:
            polled_at.append(i)
    assert len(accepted_at) >= 2
    # Each network is handed out exactly 7 pushes after the push that produced it.
    assert polled_at == [i + 7 for i in accepted_at if i + 7 < 200]


def test_bad_config_is_refused() -> None:
    with pytest.raises(ConfigError, match="mode"):
        LearnerConfig(mode="async")
    with pytest.raises(ConfigError, match="batch_samples"):
        LearnerConfig(batch_samples=0)
    with pytest.raises(ConfigError, match="latency_steps"):
        LearnerConfig(latency_steps=-1)
    with pytest.raises(ConfigError, match="gate_min_blocks"):
        LearnerConfig(gate_min_blocks=1)
    with pytest.raises(ConfigError, match="gate_confidence"):
        LearnerConfig(gate_confidence=1.0)
    with pytest.raises(ConfigError, match="target_window"):
        LearnerConfig(target_window=0)


@pytest.mark.parametrize("mode", ["sync", "emulated", "thread", "process"])
def test_every_learner_honours_the_interface(mode: str, windy: Dataset) -> None:
    cfg = LearnerConfig(**FAST, gate=False, mode=mode, latency_steps=1)
    start = PINN("residual")
    before = {k: v.clone() for k, v in start.state_dict().items()}
    learner = make_learner(start, cfg)
    kinds = {"sync": OnlineLearner, "emulated": EmulatedLearner, "thread": ThreadLearner,
             "process": ProcessLearner}  # fmt: skip
    assert type(learner) is kinds[mode]
    polled = []
    try:
        for i in range(len(windy)):
            assert learner.push(windy.x[i], windy.u[i], windy.y[i])
            net = learner.poll()
            if net is not None:
                polled.append(net)
        s = learner.summary()  # a parallel learner first finishes what it was sent
        while (net := learner.poll()) is not None:
            polled.append(net)
        s = learner.summary()
        # Parallel learners merge what arrives during an update: at least one update here.
        assert s["samples"] == len(windy) and s["updates"] >= 1 and s["accepted"] >= 1
        assert s["delivered"] == len(polled) >= 1
        assert all(isinstance(n, PINN) for n in polled)
        # The learned weights differ from the start, and the caller's network is untouched.
        assert any(not torch.equal(polled[-1].state_dict()[k], before[k]) for k in before)
        assert all(torch.equal(start.state_dict()[k], before[k]) for k in before)
    finally:
        learner.close()
        learner.close()  # idempotent


@pytest.mark.parametrize("kind", [ThreadLearner, ProcessLearner])
def test_parallel_learners_never_block_push(kind: type, windy: Dataset) -> None:
    cfg = LearnerConfig(iterations=200, batch_samples=50, gate=False)
    learner = kind(PINN("residual"), cfg)
    push_s = []
    try:
        for i in range(len(windy)):
            tic = time.perf_counter()
            learner.push(windy.x[i], windy.u[i], windy.y[i])
            push_s.append(time.perf_counter() - tic)
        s = learner.summary()
        assert s["updates"] >= 1
        # An update of 200 iterations takes far longer than any push: push did not wait for it.
        assert max(push_s) < 0.5 * s["update_s_p50"]
    finally:
        learner.close()
    with pytest.raises(MpcPinnError, match="closed"):
        learner.push(windy.x[0], windy.u[0], windy.y[0])


def test_a_dead_learner_process_is_reported(windy: Dataset) -> None:
    learner = ProcessLearner(PINN("residual"), LearnerConfig(**FAST))
    try:
        learner.push(windy.x[0], windy.u[0], windy.y[0])
        learner._proc.kill()
        learner._proc.join(5)
        with pytest.raises(MpcPinnError, match="died"):
            learner.summary()
    finally:
        learner.close()


@pytest.mark.parametrize("kind", [ThreadLearner, ProcessLearner])
def test_a_hung_learner_is_given_up_on_logged_once_and_not_waited_for(
    kind: type, windy: Dataset, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    import signal
    import threading

    cfg = LearnerConfig(**FAST, worker_hang_s=1.0)
    learner = kind(PINN("residual"), cfg)
    release = threading.Event()
    try:
        for i in range(20):
            assert learner.push(windy.x[i], windy.u[i], windy.y[i])
            learner.poll()
        learner.summary()  # all taken so far
        # The worker stops taking samples, as one stuck in an update would.
        if kind is ProcessLearner:
            os.kill(learner._proc.pid, signal.SIGSTOP)
        else:
            add = OnlineLearner.add
            monkeypatch.setattr(OnlineLearner, "add", lambda *a: release.wait() and add(*a))
        # The flight goes on, a sample every 20 ms, while the worker takes none.
        taken = []
        for i in range(20, len(windy)):
            taken.append(learner.push(windy.x[i], windy.u[i], windy.y[i]))
            if False in taken and len(taken) - taken.index(False) >= 10:
                break
            time.sleep(0.02)
        # Found hung after worker_hang_s of silence; from then on nothing is taken.
        first = taken.index(False)
        assert 1.0 / 0.02 * 0.5 < first and not any(taken[first:])
        tic = time.perf_counter()
        s = learner.summary()
        learner.close()
        assert time.perf_counter() - tic < 5.0  # neither waited for it
        assert s["worker"] == "hung" and s["lost_samples"] >= len(taken) - first
        assert s["samples"] == 20  # the counts it last sent
        hung = [r for r in caplog.records if "has taken no sample" in r.getMessage()]
        assert len(hung) == 1 and hung[0].levelname == "ERROR"
    finally:
        release.set()
        if kind is ProcessLearner and learner._proc.is_alive():
            os.kill(learner._proc.pid, signal.SIGCONT)
        learner.close()


def test_a_learner_process_that_dies_mid_flight_neither_hangs_nor_loses_the_run() -> None:
    # In a subprocess: a parent whose child died must still exit (queued samples must not
    # block the interpreter's exit), and push must say the samples are no longer taken.
    code = """
import numpy as np
from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.learning.parallel import ProcessLearner
from mpc_pinn.learning.network import PINN
if __name__ == "__main__":
    learner = ProcessLearner(PINN("residual"), LearnerConfig(batch_samples=10, iterations=2))
    learner._proc.kill()
    learner._proc.join(5)
    x = np.r_[0.0, 0.0, 1.0, 1.0, np.zeros(9)]
    taken = [learner.push(x, np.full(4, 0.066), x) for _ in range(3000)]
    learner.close()
    print(sum(taken), learner.summary()["lost_samples"])
"""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    taken, lost = map(int, out.stdout.split())
    # The first full chunk found the child dead: its 5 samples (4 already taken) and every one
    # after are lost, and push says so from then on.
    assert taken == 4 and lost == 3000
    assert out.stderr.count("learner process died") == 1  # logged once


def test_a_failing_update_is_counted_undone_and_learning_goes_on(
    windy: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    learner = OnlineLearner(PINN("residual"), LearnerConfig(**FAST, gate=False))
    live = {k: v.clone() for k, v in learner.net.state_dict().items()}
    real = learner._update
    calls = {"n": 0}

    def flaky(batch):  # the first update fails half-way through training
        calls["n"] += 1
        if calls["n"] == 1:
            for p in learner._train.parameters():
                p.data.add_(1.0)
            raise RuntimeError("boom")
        return real(batch)

    monkeypatch.setattr(learner, "_update", flaky)
    stream(learner, windy, 200)
    s = learner.summary()
    assert s["failed_updates"] == 1 and s["updates"] == calls["n"] - 1 >= 2
    assert s["accepted"] >= 1
    # The failed steps were undone: the first accepted network did not start from them.
    assert max((learner.net.state_dict()[k] - live[k]).abs().max() for k in live) < 1.0


def test_the_reset_arm_starts_again_from_the_frozen_network(windy: Dataset) -> None:
    start = PINN("residual")
    cfg = LearnerConfig(**FAST, gate=False, reset_at_s=(3.0,))
    learner = OnlineLearner(start, cfg)
    handed = []
    for i in range(len(windy)):
        learner.push(windy.x[i], windy.u[i], windy.y[i])
        if (net := learner.poll()) is not None:
            handed.append((i, net))
    s = learner.summary()
    assert s["resets"] == 1
    # At 3 s (sample 144) the frozen network went live again.
    assert [i for i, net in handed if net is start] == [144]
    probe = learner.plasticity(windy.x[:64], windy.u[:64])
    assert 1.0 <= probe["effective_rank"] <= 64 and 0.0 <= probe["dead_unit_fraction"] <= 1.0


@pytest.mark.parametrize("mode", ["emulated", "process"])
def test_a_reset_reaches_the_controller_in_every_mode(windy: Dataset, mode: str) -> None:
    # A reset before any update (0.5 s) and one later (3 s): the emulated learner hands the
    # frozen network out each time; a process learner that falls behind (here it is sent the
    # whole flight at once) merges what arrived and sends only the newest live network.
    cfg = LearnerConfig(**FAST, mode=mode, latency_steps=1, reset_at_s=(0.5, 3.0))
    start = PINN("residual")
    learner = make_learner(start, cfg)
    try:
        handed = []
        for i in range(len(windy)):
            learner.push(windy.x[i], windy.u[i], windy.y[i])
            if (net := learner.poll()) is not None:
                handed.append(net)
        learner.summary()  # waits until the worker has seen every sample
        while (net := learner.poll()) is not None:
            handed.append(net)
        s = learner.summary()
    finally:
        learner.close()
    assert s["resets"] == 2 and s["delivered"] == len(handed)
    frozen = [n for n in handed if all(torch.equal(a, b) for a, b in
              zip(n.state_dict().values(), start.state_dict().values(), strict=True))]  # fmt: skip
    assert len(frozen) == 2 if mode == "emulated" else len(handed) >= 1


def test_a_learner_that_hangs_after_its_last_samples_is_given_up_on_at_the_summary(
    windy: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading

    learner = ThreadLearner(PINN("residual"), LearnerConfig(**FAST, worker_hang_s=1.0))
    release = threading.Event()
    try:
        for i in range(20):
            learner.push(windy.x[i], windy.u[i], windy.y[i])
        learner.summary()
        add = OnlineLearner.add
        monkeypatch.setattr(OnlineLearner, "add", lambda *a: release.wait() and add(*a))
        for i in range(20, 25):  # the last chunk of the flight, which it never takes
            assert learner.push(windy.x[i], windy.u[i], windy.y[i])
        tic = time.perf_counter()
        s = learner.summary()  # waits worker_hang_s, not WORKER_TIMEOUT_S
        assert s["worker"] == "hung" and time.perf_counter() - tic < 10.0
        assert learner.poll() is None  # nothing it sends now is flown
    finally:
        release.set()
        learner.close()
