"""Settings of the learning code and of the PINN controllers, importable without torch.

The controller registry reads these to check ``--set`` keys and a scenario's controller tables
before anything is built, so this module imports no torch (a test holds it to that).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from mpc_pinn.control.mpc import MPCSettings
from mpc_pinn.control.parts import ObserverConfig
from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.guard import GuardConfig
from mpc_pinn.tables import Word, check_enums

Vec3 = tuple[float, float, float]


class Mode(Word):
    """Where and when an online learner trains (:func:`mpc_pinn.learning.learner.make_learner`)."""

    SYNC = "sync"
    """Inside ``push``; an accepted network is handed out at the next ``poll``. Deterministic."""
    EMULATED = "emulated"
    """Inside ``push``, but a network is handed out ``latency_steps`` pushes (control steps)
    later, or (``latency_steps = 0``) as many as the update took wall time: a learner beside a
    real-time controller, without the simulator's faster-than-real-time clock distorting its
    latency."""
    THREAD = "thread"
    """In a worker thread; ``push`` never waits. Shares the interpreter with the control loop."""
    PROCESS = "process"
    """In a child process; ``push`` never waits. Trains on the other core."""


class Jacobian(Word):
    """How much of the network's Jacobian the MPC's linearisation uses (``residual`` only)."""

    NETWORK = "network"
    """All of it: A = Ā + G ∂out/∂x, B = B̄ + G ∂out/∂u."""
    VELOCITY = "velocity"
    """Its velocity columns only (the learned drag's damping); the rest enters through c."""
    NONE = "none"
    """None: the nominal A, B, and the network's correction at each horizon point in c."""


class JacobianBackend(Word):
    """How :class:`~mpc_pinn.learning.pinn_model.PINNModel` computes the network's Jacobian."""

    AUTO = "auto"
    """``exact_relu`` for a ReLU PINN, ``torch_func`` for any other network."""
    EXACT_RELU = "exact_relu"
    """The ReLU network's Jacobian written out in numpy (a ReLU PINN only)."""
    TORCH_FUNC = "torch_func"
    """``torch.func.vmap(jacrev(...))`` of the network's output (any network)."""


@dataclass(frozen=True)
class Disturbance:
    """The disturbance model f̂ of the physics loss: a force N(mean, sigma²) per axis on the body.

    Attributes:
        mean_n: Mean force, world frame, N.
        sigma_n: Standard deviation per axis, N.
    """

    mean_n: Vec3 = (0.0, 0.0, 0.0)
    sigma_n: float = 0.006

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma_n) and self.sigma_n >= 0):
            raise ConfigError(f"Disturbance.sigma_n must be >= 0 N, got {self.sigma_n!r}")


@dataclass(frozen=True)
class LearnerConfig:
    """Online learning settings. The defaults are the source paper's cadence.

    Attributes:
        batch_samples: New samples per update (D_on).
        iterations: Adam steps per update.
        lr: Adam learning rate.
        cbp: Use continual backprop (False: plain Adam).
        replacement_rate: CBP replacement rate ρ per eligible unit and step.
        maturity: CBP maturity m, steps.
        decay: CBP utility decay η.
        replay_capacity: Size of the reservoir of older samples.
        replay_per_iteration: Replay samples mixed into each step.
        collocation_per_iteration: Collocation points of the physics loss per step.
        collocation_refresh: Updates between redraws of the pool of collocation points (it is
            also redrawn whenever the flown data it is anchored on has doubled).
        physics_weight: Weight of the physics loss.
        disturbance: Disturbance model f̂ of the physics loss.
        target_window: Consecutive samples per data window: the target is their mean
            derivative, which telescopes to (x_{t+k} − x_t) / (k T) on a contiguous stream, so
            state-estimation noise weighs k times less than in a one-step target (1: one-step).
        gate: Test each candidate on fresh data before it goes live (False: every update goes
            live at once).
        gate_block: Consecutive samples per block of the paired tests (gate and monitor);
            only the windows wholly inside a block are tested, so blocks share no sample
            (> ``target_window``; ``gate_block − target_window`` windows per block).
        gate_min_blocks: Blocks of fresh data before the gate's first look, and between its
            looks (:class:`~mpc_pinn.learning.gate.Trial`).
        gate_max_blocks: Blocks at the gate's last look, after which an undecided candidate
            expires (dropped, without undoing the training).
        gate_confidence: One-sided confidence, over all looks, with which a candidate must be
            better than the live network to go live (worse, to be rejected and its training
            undone).
        monitor: Watch the live network against the frozen one the learner started from, and
            fall back to the frozen one when the live one predicts worse.
        monitor_blocks: Blocks of fresh data per test of the monitor (disjoint groups).
        monitor_confidence: One-sided confidence with which the live network must be worse
            than the frozen one for the monitor to fall back.
        reset_at_s: Times (s, counting one control period per sample offered) at which
            the learner starts again from the frozen network, weights, optimiser and CBP
            state (the continual-learning study's reset arm); empty: never.
        max_speed: Samples with |v| above this (m/s) are refused as absurd.
        max_step_change: Samples whose position changes more than this in one step (m) are
            refused as absurd.
        mode: Where training runs (:class:`Mode`): ``sync``, ``emulated``, ``thread`` or
            ``process``.
        latency_steps: ``emulated`` only: control steps between the push that completes a
            batch and its network being handed out (default 1: deterministic); 0 takes the
            update's measured wall time over the control period (at least one step), which
            depends on the host's load (``[sim] realtime`` sets it).
        torch_threads: Torch intra-op threads of the process that trains (set when the learner
            is built): one is fastest for a network this small and leaves the other core to
            the simulator and the QP.
        worker_hang_s: ``thread`` and ``process`` only: a worker that has taken none of the
            samples sent for this long (s, wall time; an update takes well under one) is
            given up on as hung: learning stops, the controller keeps its network.
        seed: Seed of batch sampling, f̂ draws and CBP re-initialisation.
    """

    batch_samples: int = 100
    iterations: int = 200
    lr: float = 2e-3
    cbp: bool = True
    replacement_rate: float = 1e-4
    maturity: int = 100
    decay: float = 0.99
    replay_capacity: int = 5000
    replay_per_iteration: int = 40
    collocation_per_iteration: int = 40
    collocation_refresh: int = 10
    physics_weight: float = 1.0
    disturbance: Disturbance = field(default_factory=Disturbance)
    target_window: int = 1
    gate: bool = True
    gate_block: int = 16
    gate_min_blocks: int = 4
    gate_max_blocks: int = 12
    gate_confidence: float = 0.9
    monitor: bool = True
    monitor_blocks: int = 8
    monitor_confidence: float = 0.99
    reset_at_s: tuple[float, ...] = ()
    max_speed: float = 20.0
    max_step_change: float = 1.0
    mode: Mode = Mode.SYNC
    latency_steps: int = 1
    torch_threads: int = 1
    worker_hang_s: float = 30.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_enums(self)
        for name in (
            "batch_samples", "iterations", "target_window", "gate_block",
            "collocation_refresh", "torch_threads",
        ):  # fmt: skip
            if getattr(self, name) < 1:
                raise ConfigError(f"LearnerConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "replay_capacity", "replay_per_iteration", "collocation_per_iteration",
            "physics_weight", "replacement_rate", "max_speed", "max_step_change",
        ):  # fmt: skip
            value = getattr(self, name)
            # An int is finite, and math.isfinite would overflow on one beyond a float's range.
            if not (value >= 0 and (isinstance(value, int) or math.isfinite(value))):
                raise ConfigError(f"LearnerConfig.{name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(self.worker_hang_s) and self.worker_hang_s > 0):
            raise ConfigError(
                f"LearnerConfig.worker_hang_s must be finite and > 0, got {self.worker_hang_s!r}"
            )
        if not 0 <= self.decay < 1:
            raise ConfigError(f"LearnerConfig.decay must be in [0, 1), got {self.decay!r}")
        if self.maturity < 1:
            raise ConfigError(f"LearnerConfig.maturity must be >= 1, got {self.maturity}")
        if self.seed < 0:  # numpy's generators take no negative seed
            raise ConfigError(f"LearnerConfig.seed must be >= 0, got {self.seed}")
        if self.latency_steps < 0:
            raise ConfigError(f"LearnerConfig.latency_steps must be >= 0, got {self.latency_steps}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"LearnerConfig.lr must be > 0, got {self.lr!r}")
        if not 2 <= self.gate_min_blocks <= self.gate_max_blocks:
            raise ConfigError(
                "LearnerConfig needs 2 <= gate_min_blocks <= gate_max_blocks, got "
                f"{self.gate_min_blocks}, {self.gate_max_blocks}"
            )
        if self.gate_block <= self.target_window:
            raise ConfigError(
                f"LearnerConfig.gate_block ({self.gate_block} samples) must exceed "
                f"target_window ({self.target_window}): a block holds gate_block − "
                "target_window windows"
            )
        if self.monitor_blocks < 2:
            raise ConfigError(
                f"LearnerConfig.monitor_blocks must be >= 2, got {self.monitor_blocks}"
            )
        for name in ("gate_confidence", "monitor_confidence"):
            value = getattr(self, name)
            if not 0.5 < value < 1.0:
                raise ConfigError(f"LearnerConfig.{name} must be in (0.5, 1), got {value!r}")
        try:
            times = tuple(float(t) for t in self.reset_at_s)
        except (TypeError, ValueError):
            raise ConfigError(
                f"LearnerConfig.reset_at_s must be a list of times in s, got {self.reset_at_s!r}"
            ) from None
        if any(not (math.isfinite(t) and t > 0) for t in times) or list(times) != sorted(times):
            raise ConfigError(
                f"LearnerConfig.reset_at_s must be increasing times > 0 s, got {self.reset_at_s!r}"
            )
        object.__setattr__(self, "reset_at_s", times)
        for name in ("cbp", "gate", "monitor"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(
                    f"LearnerConfig.{name} must be true or false, got {getattr(self, name)!r}"
                )


#: Samples per data window of the closed loop's learning: 8 against 4 on tuning seeds 1-3 of
#: the realistic and wind scenarios (``--set learner.target_window=4,8``), with an earlier gate;
#: not tuned again since.
LOOP_TARGET_WINDOW = 8


#: The closed loop's gate and monitor. The gate's values were chosen on tuning seeds
#: (docs/results/history.md, with its commit). The monitor's were set, not tuned: groups of 24
#: blocks (5 s) at 99.9%, about 12 tests a minute, so a live network as good as the frozen one
#: falls back spuriously about once in 80 minutes.
LOOP_GATE: Mapping[str, int | float] = MappingProxyType({
    "gate_block": 10, "gate_min_blocks": 2, "gate_max_blocks": 6, "gate_confidence": 0.7,
    "monitor_blocks": 24, "monitor_confidence": 0.999,
})  # fmt: skip


#: Adam's learning rate of the closed loop's learning (``pinn-online``, ``pinn-online-adam``),
#: chosen on tuning seeds 1-9 of square_real and lemniscate_real (``mpc-pinn sweep
#: square_real lemniscate_real --seeds 1-9 --controllers pinn-online --set
#: learner.lr=0.0005,0.001,0.002 --set learner.iterations=10,20``; docs/results/history.md): a
#: quarter of the paper's 2e-3; smaller steps track better under sensor noise.
LOOP_LR = 5e-4


def loop_learner_config(cbp: bool = True, lr: float = LOOP_LR) -> LearnerConfig:
    """The closed loop's learning: 10 windows per update, 20 iterations, emulated latency.

    The cadence was chosen by ``mpc-pinn cadence`` on tuning seeds with the previous learner
    (the numbers: docs/previous_learner.md, made with that learner): more frequent,
    smaller updates than the paper's 100 / 200 follow the wind better. Windows of
    :data:`LOOP_TARGET_WINDOW` samples keep the estimator's noise out of the targets. The gate
    and monitor are :data:`LOOP_GATE`. ``lr`` is Adam's learning rate (:data:`LOOP_LR` by
    default).
    """
    return LearnerConfig(
        batch_samples=10, iterations=20, lr=lr, cbp=cbp, mode=Mode.EMULATED,
        target_window=LOOP_TARGET_WINDOW, **LOOP_GATE,
    )  # fmt: skip


@dataclass(frozen=True)
class PINNConfig:
    """The PINN as the MPC's prediction model.

    Attributes:
        checkpoint: PINN checkpoint file; empty: the shipped residual one (the nominal model
            plus a learned drag correction, so the controller starts as good as the nominal MPC).
        jacobian: How much of the network's Jacobian the linearisation uses (:class:`Jacobian`;
            ``velocity`` by default, chosen by ``mpc-pinn ablation``; its last numbers:
            docs/previous_learner.md, with the learner of then).
        jacobian_backend: How the network is linearised: ``auto`` (the exact ReLU Jacobian for
            a ReLU PINN, ``torch.func`` otherwise), ``exact_relu`` or ``torch_func``.
        motor_context: Let the network see the model's motor thrusts at the start of each
            period beside the period's mean thrust (the checkpoint widened with zero weights
            on them, :meth:`~mpc_pinn.learning.network.PINN.with_context`), so that learning
            can represent a motor constant that is off; needs a model with motor states
            (``[model] motor_tau_s`` > 0). With the default ``velocity`` Jacobian the MPC sees
            the context's effect in the affine term only, like the thrusts'.
    """

    checkpoint: str = ""
    jacobian: Jacobian = Jacobian.VELOCITY
    jacobian_backend: JacobianBackend = JacobianBackend.AUTO
    motor_context: bool = False

    def __post_init__(self) -> None:
        check_enums(self)
        if not isinstance(self.motor_context, bool):
            raise ConfigError(
                f"PINNConfig.motor_context must be true or false, got {self.motor_context!r}"
            )


@dataclass(frozen=True)
class PINNSettings(MPCSettings):
    """Settings of ``pinn-offline``: the MPC's (``mpc``) and the PINN's (``pinn``).

    Attributes:
        pinn: The PINN prediction model.
        estimator_model: As the nominal MPC's, true by default: the state estimator predicts
            with the PINN (and any observer's d̂), so a better model gives a better estimate
            (chosen on tuning seeds of the realistic scenarios; docs/results/history.md).
        record_prediction_error: Log, every step, the velocity error of the network in use
            and of the frozen starting network on the step just flown (m/s): against the
            estimated next state, and, as a diagnostic the controller never acts on, on the
            plant's true states where the runner gives them.
        guard: The runtime check of the network in use against the nominal model, which
            falls back to the nominal model (:mod:`mpc_pinn.learning.guard`).
    """

    pinn: PINNConfig = field(default_factory=PINNConfig)
    estimator_model: bool = True
    record_prediction_error: bool = False
    guard: GuardConfig = field(default_factory=GuardConfig)


@dataclass(frozen=True)
class PINNOnlineSettings(PINNSettings):
    """Settings of ``pinn-online``: as ``pinn-offline`` plus the online learner.

    Attributes:
        learner: Online learning (:func:`loop_learner_config` by default).
    """

    learner: LearnerConfig = field(default_factory=loop_learner_config)


@dataclass(frozen=True)
class PINNOnlineAdamSettings(PINNOnlineSettings):
    """Settings of ``pinn-online-adam``: as ``pinn-online``, learning with plain Adam (no CBP).

    Attributes:
        learner: Online learning, ``cbp = false``.
    """

    learner: LearnerConfig = field(default_factory=lambda: loop_learner_config(cbp=False))


@dataclass(frozen=True)
class PINNOfflineDOBSettings(PINNSettings):
    """Settings of ``pinn-offline-dob``: the frozen PINN plus the disturbance observer.

    Attributes:
        observer: The disturbance observer (as ``dob``'s).
    """

    observer: ObserverConfig = field(default_factory=ObserverConfig)


#: The hybrid's learning rate, a tenth of the paper's: the observer follows what changes fast, so
#: the network is left to learn slowly what a function of (x, u) can know (``mpc-pinn ablation``).
HYBRID_LR = 2e-4


@dataclass(frozen=True)
class PINNOnlineDOBSettings(PINNOnlineSettings):
    """Settings of ``pinn-online-dob``: the learning PINN plus the disturbance observer.

    Attributes:
        learner: Online learning at :data:`HYBRID_LR`.
        observer: The disturbance observer (as ``dob``'s).
        observer_in_target: The learner fits the model the MPC predicts with, network plus
            observer: its target is the measured next state less the observer's share E d̂
            of the prediction (true); false: the measured next state, as without observer.
    """

    learner: LearnerConfig = field(default_factory=lambda: loop_learner_config(lr=HYBRID_LR))
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    observer_in_target: bool = True


@dataclass(frozen=True)
class HeadConfig:
    """The Kalman filter on the output layer of ``pinn-online-kf`` (:mod:`mpc_pinn.learning.head`).

    Weights and outputs are scaled by the network's output statistics (velocity rows by
    their sd, in m/s²; body-rate rows in rad/s²). The noises were chosen on tuning seeds of
    ``square_real`` (``mpc-pinn sweep square_real --seeds 1-3 --controllers pinn-online-kf
    --set head.process_noise=1e-5,1e-4,1e-3 --set head.measurement_noise=...``), when each
    step's measurement counted with variance r: the 0.05 chosen then is 0.05 / 8 in the
    present units (one window's variance, counted 8 times), the same filter. Counting each
    window once instead (disjoint windows, an update every 8 steps) tracked worse on those
    seeds (docs/results/history.md).

    Attributes:
        process_noise: Variance added to every scaled weight per control step: how fast Θ
            may wander.
        measurement_noise: Variance of one scaled window measurement (the filter counts each
            step's sliding-window measurement with ``window`` times it).
        prior_variance: Variance of every scaled weight when the filter starts from a network.
        window: Samples per measurement window (their mean targets telescope).
    """

    process_noise: float = 1e-5
    measurement_noise: float = 0.00625
    prior_variance: float = 1e-2
    window: int = 8

    def __post_init__(self) -> None:
        for name in ("process_noise", "measurement_noise", "prior_variance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"HeadConfig.{name} must be finite and > 0, got {value!r}")
        if self.window < 1:
            raise ConfigError(f"HeadConfig.window must be >= 1 sample, got {self.window}")


@dataclass(frozen=True)
class PINNOnlineKFSettings(PINNOnlineSettings):
    """Settings of ``pinn-online-kf``: slow features by CBP, a fast output layer by a Kalman filter.

    Attributes:
        learner: Online learning of the whole network at :data:`HYBRID_LR` (the slow time
            scale: its networks give the features).
        head: The Kalman filter on the output layer (the fast time scale).
    """

    learner: LearnerConfig = field(default_factory=lambda: loop_learner_config(lr=HYBRID_LR))
    head: HeadConfig = field(default_factory=HeadConfig)
