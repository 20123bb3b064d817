"""The parts an MPC is composed of, besides its QP: disturbance handling and a learned model.

One :class:`~mpc_pinn.control.mpc.MPCController` serves every registered MPC; a registry name
is a recipe of parts (:mod:`mpc_pinn.experiments.registry`):

* **Disturbance handling** (:class:`DisturbancePart`): what the MPC assumes of the acceleration
  its model misses, d (m/s², world frame), held over the horizon as ``c_k += E d``:
  :class:`NoDisturbance` (``nominal``), :class:`Observer` (``dob``: a low-pass of the one-step
  velocity residual), :class:`KalmanDisturbance` (``offset-free``: random-walk states in the
  estimator's Kalman filter), :class:`Oracle` (``oracle``: the plant's true states, the one
  part that declares it needs the truth).
* **A learned model** (:class:`LearnedPart`): a network as the prediction model, with its
  learner and its guard (:mod:`mpc_pinn.learning.pinn_mpc` has the one implementation); it is
  told of each step before and after, gives the estimator its correction, and learns from
  what the MPC observed.

Nothing here imports torch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from mpc_pinn.errors import ConfigError, MpcPinnError
from mpc_pinn.tables import Word
from mpc_pinn.vehicle.state import NX, OMEGA, VEL

if TYPE_CHECKING:
    from mpc_pinn.control.controller import Transition
    from mpc_pinn.control.estimator import Estimator, EstimatorConfig
    from mpc_pinn.control.prediction import PredictionModel

#: The model's 13-state prediction of a step's end from its start (no disturbance added).
Predictor = Callable[["Transition"], np.ndarray]


class DisturbanceKind(Word):
    """How an MPC handles the acceleration its model misses (a recipe's ``disturbance``)."""

    NONE = "none"
    """Assume none (the nominal MPC)."""
    OBSERVER = "observer"
    """A disturbance observer on the one-step velocity residual (``dob``)."""
    KALMAN = "kalman"
    """Random-walk disturbance states in the estimator's Kalman filter (``offset-free``)."""
    ORACLE = "oracle"
    """The true unmodelled acceleration of the last step, from the plant's states."""


#: Observer gain L per step of every controller with the disturbance observer (``dob`` and the
#: PINN hybrids alike), for the noise-free scenarios (the realistic ones set 0.1 in their
#: ``[controller]`` table; ``mpc-pinn tune-observers``). Noisy measurements need a smaller
#: gain: L·σ_v/dt of velocity noise σ_v passes into the estimate.
DEFAULT_OBSERVER_GAIN = 0.9

#: Random-walk intensity of the disturbance states, m/s² per √s, for the ideal wind scenarios
#: (``mpc-pinn tune-observers`` on tuning seeds; the realistic scenarios set their own, 2).
DEFAULT_DISTURBANCE_WALK = 8.0


@dataclass(frozen=True)
class ObserverConfig:
    """The disturbance observer of ``dob`` and the PINN hybrids.

    Attributes:
        gain: Observer gain L per step, in (0, 1]: d̂ ← (1 − L) d̂ + L a_resid.
        rate_gain: Gain of the same law on the body rates, in [0, 1]: an angular acceleration
            d̂_α (an unmodelled torque, a motor losing thrust) from the rates' residual;
            0: none estimated.
    """

    gain: float = DEFAULT_OBSERVER_GAIN
    rate_gain: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and 0 < self.gain <= 1):
            raise ConfigError(f"ObserverConfig.gain must be in (0, 1], got {self.gain!r}")
        if not (math.isfinite(self.rate_gain) and 0 <= self.rate_gain <= 1):
            raise ConfigError(f"ObserverConfig.rate_gain must be in [0, 1], got {self.rate_gain!r}")


@dataclass(frozen=True)
class OffsetFreeConfig:
    """The disturbance model of the offset-free MPC's Kalman filter.

    Attributes:
        disturbance_walk: Standard deviation of the disturbance's random walk, m/s² per √s:
            how fast the filter lets the estimated acceleration move.
        rate_walk: The same of an angular-acceleration disturbance d_α on the body rates
            (``EstimatorConfig.rate_disturbance_walk``), rad/s² per √s; 0: no such states.
    """

    disturbance_walk: float = DEFAULT_DISTURBANCE_WALK
    rate_walk: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_walk) and 0 <= self.rate_walk <= 1e100):
            raise ConfigError(
                "OffsetFreeConfig.rate_walk must be finite and >= 0 (rad/s² per √s), got "
                f"{self.rate_walk!r}"
            )
        if not (math.isfinite(self.disturbance_walk) and self.disturbance_walk > 0):
            raise ConfigError(
                "OffsetFreeConfig.disturbance_walk must be finite and > 0 (m/s² per √s), got "
                f"{self.disturbance_walk!r}"
            )


class DisturbancePart:
    """Disturbance handling: an estimate d (m/s², world) the MPC holds over its horizon.

    The base class assumes none. Args of every part: ``e`` is the model's disturbance
    matrix E (nx, 3) and ``dt`` the control period, s (see :meth:`bind`).
    """

    kind: ClassVar[DisturbanceKind] = DisturbanceKind.NONE
    #: The part reads the plant's true states (``Transition.truth``): only the oracle may.
    needs_truth: ClassVar[bool] = False

    def bind(
        self, e: np.ndarray, dt: float, mass: float, owner: str, e_rate: np.ndarray | None = None
    ) -> None:
        """Take the model's E (nx, 3), the control period (s), the mass (kg), the owner's name.

        And its E_α (nx, 3) of an angular acceleration (zeros if not given).
        """
        self.e, self.dt, self.mass, self.owner = np.asarray(e), dt, mass, owner
        self.e_rate = np.zeros_like(self.e) if e_rate is None else np.asarray(e_rate)

    def estimator_config(self, config: EstimatorConfig) -> EstimatorConfig:
        """The estimator the controller flies with, given the scenario's (default: that one)."""
        return config

    def attach(self, estimator: Estimator, estimator_model: bool, learned: bool = False) -> None:
        """Take the estimator the runner built.

        Args:
            estimator: The estimator.
            estimator_model: It predicts with the controller's model (d̂, a network's change).
            learned: The controller has a learned model.
        """

    def reset(self) -> None:
        """Forget the estimate before a run."""

    def estimate(self) -> np.ndarray:
        """d̂, m/s² (3,)."""
        return np.zeros(3)

    def rate_estimate(self) -> np.ndarray:
        """d̂_α, the angular acceleration assumed (body, rad/s², (3,)); default none."""
        return np.zeros(3)

    def estimator_share(self) -> np.ndarray:
        """What of d̂ the estimator is handed to predict with (``estimator_model``), m/s²."""
        return self.estimate()

    def rate_estimator_share(self) -> np.ndarray:
        """What of d̂_α the estimator is handed to predict with, rad/s² (default: all)."""
        return self.rate_estimate()

    def observe(self, transition: Transition, predict: Predictor) -> None:
        """Move d̂ from the step just flown (``predict``: the model's prediction of its end)."""

    def info(self) -> dict[str, float]:
        """Per-step numbers to log (the same keys every step)."""
        return {}


class NoDisturbance(DisturbancePart):
    """No disturbance assumed (``nominal``)."""


class Observer(DisturbancePart):
    """A disturbance observer (``dob``): a first-order low-pass of the residual acceleration.

    After each step it compares the measured velocity with the model's prediction (which
    already includes d̂) and moves d̂ by a fraction ``gain`` of the acceleration implied::

        d̂ ← d̂ + L (v_meas − v_pred) / dt  =  (1 − L) d̂ + L a_resid

    with time constant −dt / ln(1 − L). It reads only the estimated states.
    """

    kind: ClassVar[DisturbanceKind] = DisturbanceKind.OBSERVER

    def __init__(self, config: ObserverConfig) -> None:
        self.gain = config.gain
        self.rate_gain = config.rate_gain
        self._d_hat = np.zeros(3)
        self._alpha_hat = np.zeros(3)

    def reset(self) -> None:
        """Zero d̂ and d̂_α."""
        self._d_hat = np.zeros(3)
        self._alpha_hat = np.zeros(3)

    def estimate(self) -> np.ndarray:
        """d̂, m/s²."""
        return self._d_hat

    def rate_estimate(self) -> np.ndarray:
        """d̂_α, rad/s² (zero with ``rate_gain`` 0)."""
        return self._alpha_hat

    def observe(self, transition: Transition, predict: Predictor) -> None:
        """Update d̂ (and d̂_α) from the measured velocity and rates (the truth is not read)."""
        pred = predict(transition) + self.e[:NX] @ self._d_hat + self.e_rate[:NX] @ self._alpha_hat
        innovation = transition.x_next[VEL] - pred[VEL]
        self._d_hat = self._d_hat + self.gain * innovation / self.dt
        if self.rate_gain:
            rates = transition.x_next[OMEGA] - pred[OMEGA]
            self._alpha_hat = self._alpha_hat + self.rate_gain * rates / self.dt

    def info(self) -> dict[str, float]:
        """d̂ per axis, m/s² (and d̂_α per body axis, rad/s², where it is estimated)."""
        d = self._d_hat
        out = {"d_hat_x": d[0], "d_hat_y": d[1], "d_hat_z": d[2]}
        if self.rate_gain:
            a = self._alpha_hat
            out |= {"alpha_hat_x": a[0], "alpha_hat_y": a[1], "alpha_hat_z": a[2]}
        return out


class KalmanDisturbance(DisturbancePart):
    """Disturbance states in the estimator's Kalman filter (``offset-free``).

    The textbook offset-free MPC (Pannocchia & Rawlings 2003; Maeder, Borrelli & Morari 2009):
    the estimator's model is augmented with an acceleration d (world frame, where the
    observer puts its estimate) that follows a random walk, estimated jointly with the state;
    the MPC holds the filter's d̂. Where the scenario's estimator is ``perfect``, a Kalman
    filter on the same measurements is used.
    """

    kind: ClassVar[DisturbanceKind] = DisturbanceKind.KALMAN

    def __init__(self, config: OffsetFreeConfig) -> None:
        self.walk = config.disturbance_walk
        self.rate_walk = config.rate_walk
        self._estimator: Estimator | None = None

    def estimator_config(self, config: EstimatorConfig) -> EstimatorConfig:
        """The scenario's estimator as a Kalman filter with disturbance states.

        With ``rate_walk`` > 0, also with angular-acceleration states on the body rates.
        """
        rates = {}
        if self.rate_walk > 0:
            rates = {"rate_disturbance": True, "rate_disturbance_walk": self.rate_walk}
        return dataclasses.replace(
            config, kind="kalman", disturbance=True, disturbance_walk=self.walk, **rates
        )

    def attach(self, estimator: Estimator, estimator_model: bool, learned: bool = False) -> None:
        """Keep the filter whose d̂ the MPC predicts with.

        ``estimator_model`` hands the filter only a learned model's change (the filter holds
        d̂ itself), so without a learned model it would do nothing: refused.
        """
        if estimator_model and not learned:
            raise ConfigError(
                f"controller {self.owner!r}: estimator_model must be false (its filter holds "
                "the disturbance as a state already)"
            )
        config = getattr(estimator, "config", None)
        if config is None or not config.disturbance:
            raise MpcPinnError(
                f"controller {self.owner!r} needs an estimator with disturbance states, got "
                f"{type(estimator).__name__}"
            )
        self._estimator = estimator

    def estimate(self) -> np.ndarray:
        """The filter's d̂, m/s² (zero before a filter is attached)."""
        if self._estimator is None:
            return np.zeros(3)
        d = self._estimator.disturbance
        return np.zeros(3) if d is None else d

    def rate_estimate(self) -> np.ndarray:
        """The filter's d̂_α, rad/s² (zero without its rate states)."""
        if self._estimator is None:
            return np.zeros(3)
        a = self._estimator.rate_disturbance
        return np.zeros(3) if a is None else a

    def estimator_share(self) -> np.ndarray:
        """None: the filter holds d̂ as a state already (a learned model's change still goes)."""
        return np.zeros(3)

    def rate_estimator_share(self) -> np.ndarray:
        """None: the filter holds d̂_α as a state already."""
        return np.zeros(3)

    def info(self) -> dict[str, float]:
        """d̂_α per body axis, rad/s², where the filter estimates it."""
        if self.rate_walk <= 0:
            return {}
        a = self.rate_estimate()
        return {"alpha_hat_x": a[0], "alpha_hat_y": a[1], "alpha_hat_z": a[2]}


class Oracle(DisturbancePart):
    """The true unmodelled acceleration of the last step (``oracle``): a reference, not flyable.

    After each step it reads the plant's true states (it declares :attr:`needs_truth`, so the
    runner hands them over) and computes the acceleration the model failed to predict::

        d = (v_true_next − v_model(x_true, u)) / dt

    and holds d over the whole horizon. In the ideal world that is the true external force
    over the mass and bounds what knowing the disturbance is worth to this MPC; where the state
    is estimated it is no bound: the MPC still flies on the estimate, and controllers with a
    better estimate beat it.
    """

    kind: ClassVar[DisturbanceKind] = DisturbanceKind.ORACLE
    needs_truth: ClassVar[bool] = True

    def __init__(self) -> None:
        self._accel = np.zeros(3)

    def reset(self) -> None:
        """Forget the last disturbance."""
        self._accel = np.zeros(3)

    def estimate(self) -> np.ndarray:
        """The last step's true unmodelled acceleration, m/s²."""
        return self._accel

    def observe(self, transition: Transition, predict: Predictor) -> None:
        """Read the plant's true states (only an oracle may)."""
        truth = transition.truth
        if truth is None:
            raise MpcPinnError(
                f"controller {self.owner!r} needs the plant's true states in every Transition "
                "(the runner gives them to a controller whose needs_truth is true)"
            )
        flown = dataclasses.replace(transition, x=truth.x, x_next=truth.x_next)
        missed = truth.x_next[VEL] - predict(flown)[VEL]
        # E's velocity rows map a held acceleration to the velocity change (dt · I here).
        self._accel = np.linalg.solve(self.e[VEL], missed)


def disturbance_part(kind: DisturbanceKind | str, settings: Any) -> DisturbancePart:
    """The part of ``kind``, configured from ``settings`` (its ``observer`` or ``offset_free``).

    A settings object without the part's table gives the part its defaults.
    """
    kind = DisturbanceKind(kind)
    if kind is DisturbanceKind.OBSERVER:
        return Observer(getattr(settings, "observer", None) or ObserverConfig())
    if kind is DisturbanceKind.KALMAN:
        return KalmanDisturbance(getattr(settings, "offset_free", None) or OffsetFreeConfig())
    if kind is DisturbanceKind.ORACLE:
        return Oracle()
    return NoDisturbance()


class LearnedPart(Protocol):
    """A learned prediction model with what keeps it learning and safe.

    The MPC calls, each control step::

        learned.before_step(t)                 # a new network from the learner, the guard
        ... linearise model, solve, act ...
        learned.correction(x, u)               # for the estimator: the network's change
        learned.after_step(t, failure)         # a refused linearisation trips the guard
        learned.judge(transition)              # after the step: the guard's check
        sample = learned.sample(transition, d_share)   # what the learner is given
        ... the disturbance part observes ...
        learned.learn(sample)                  # push to the learner, any fast head
    """

    #: The 13-state prediction model (the MPC adds motor states around it).
    model: PredictionModel

    def bind(self, owner: Any) -> None:
        """Take the MPC it serves (its motor estimate, control period, step info)."""
        ...

    def before_step(self, t: float) -> None:
        """Between steps: swap in the learner's newest network, if any."""
        ...

    def after_step(self, t: float, failure: str) -> None:
        """After a step: ``failure`` is the MPC's failed-solve status ("" if it solved)."""
        ...

    def correction(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's change to the nominal step over the period: (m/s² world, rad/s² body)."""
        ...

    def judge(self, transition: Transition) -> None:
        """Check the network in use on the step just flown."""
        ...

    def sample(self, transition: Transition, d_share: np.ndarray | None) -> Transition | None:
        """What the learner is given of the step (None if nothing learns)."""
        ...

    def learn(self, sample: Transition | None) -> None:
        """Learn from ``sample``."""
        ...

    def step_info(self) -> dict[str, float]:
        """Per-step numbers to log."""
        ...

    def summary(self) -> dict[str, Any]:
        """Run totals."""
        ...

    def probes(self) -> list[Any]:
        """Diagnostics the runner feeds with the truth (never the controller)."""
        ...

    def provenance(self) -> dict[str, Any]:
        """What the flight's provenance records of the learned model (its checkpoint)."""
        ...

    def close(self) -> None:
        """Stop any worker."""
        ...
