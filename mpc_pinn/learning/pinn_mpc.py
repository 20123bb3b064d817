"""Learned-model MPCs: the same QP as the nominal MPC, with a PINN as the prediction model.

* ``pinn-offline`` — the shipped offline checkpoint, frozen;
* ``pinn-online`` — learning online from the closed loop with continual backprop;
* ``pinn-online-adam`` — learning online with plain Adam;
* ``pinn-online-kf`` — two time scales: the features learn slowly by continual backprop, the
  output layer adapts at every step by a Kalman filter (Neural-Fly's composite adaptation);
* ``pinn-online-dob`` — the learning PINN plus the disturbance observer of ``dob``, which then
  estimates only what the PINN still mispredicts;
* ``pinn-offline-dob`` — the frozen PINN plus the same observer.

The learner sees only what a real vehicle would: the measured states and the commands sent
(never the simulator's force). It is any :class:`~mpc_pinn.learning.learner.Learner`
(``learner.mode``): by default it trains between control steps and its results arrive as late
as a learner beside a real-time controller would deliver them (``emulated``); ``process``
trains in parallel in a child process. The model in use changes only at the start of a control
step, to the newest network the learner has handed out.

Motor states (``params.motor_tau_s > 0``): the MPC predicts with the PINN inside a
:class:`~mpc_pinn.control.prediction.MotorStateModel`, so the network is fed the estimated
mean actual thrust of each period instead of the command, and the learner is given that same
effective thrust as the sample's input (it is what acted on the vehicle), never the command.

The MPC sees the learned correction's value at every horizon point, but of its Jacobian only
the velocity columns (``pinn.jacobian``, :class:`~mpc_pinn.learning.config.PINNConfig`).
Learned from closed-loop data, the network's slopes in position, attitude, rates and thrust
are not identifiable: the controller's commands are correlated with the very disturbance they
answer, so a regression on (x, u) credits the commands with part of the wind. Planned against
those slopes the MPC tracks worse (``mpc-pinn ablation``; docs/previous_learner.md has the numbers).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
from typing import Any, ClassVar

import numpy as np
import torch

from mpc_pinn.control.controller import Transition
from mpc_pinn.control.mpc import (
    STATUS_NONFINITE_MODEL,
    STATUS_SINGULAR_MODEL,
    DOBController,
    MPCController,
    nominal_model,
)
from mpc_pinn.control.prediction import MotorEstimate
from mpc_pinn.errors import ConfigError, MpcPinnError
from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
from mpc_pinn.learning.config import (
    PINNOfflineDOBSettings,
    PINNOnlineAdamSettings,
    PINNOnlineDOBSettings,
    PINNOnlineKFSettings,
    PINNOnlineSettings,
    PINNSettings,
)
from mpc_pinn.learning.guard import ModelGuard
from mpc_pinn.learning.head import KalmanHead
from mpc_pinn.learning.learner import Learner, make_learner, sample_refusal, set_torch_threads
from mpc_pinn.learning.network import PINN, RESIDUAL_ROWS, Structure
from mpc_pinn.learning.pinn_model import PINNModel
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX, OMEGA, VEL
from mpc_pinn.world.trajectories import Trajectory

log = logging.getLogger(__name__)

#: Per-step keys of ``record_prediction_error`` (m/s): the network in use and the frozen one,
#: on the estimated states and (diagnostic) on the true ones.
_PREDICTION_ERRORS = (
    "live_vel_err_mps", "frozen_vel_err_mps", "true_live_vel_err_mps", "true_frozen_vel_err_mps",
)  # fmt: skip

#: Structure of the shipped checkpoint the PINN controllers start from. The residual one starts
#: as the nominal model plus a small learned drag correction, so the controller starts as good as
#: the nominal MPC; the full one's Jacobians come from the network alone.
DEFAULT_STRUCTURE = "residual"


class _PINNMixin:
    """Shared by the PINN controllers: the PINN model, and a learner if the controller learns.

    The controller never asks which kind of learner it holds: it pushes every measured step,
    polls for a new network before every control step, and reports the learner's summary with
    ``learner_applied``, the networks it actually flew with.
    """

    learn: ClassVar[bool] = False
    settings: Any
    #: The PINN model (``model`` is this, or it wrapped with motor states).
    pinn: PINNModel
    motor: MotorEstimate | None

    def __init__(
        self, trajectory: Trajectory, params: CrazyflieParams, dt: float, settings: Any = None
    ) -> None:
        settings = self.checked_settings(settings)  # type: ignore[attr-defined]
        model = self._setup_pinn(settings, dt)
        super().__init__(trajectory, params, dt, settings, model)  # type: ignore[call-arg]
        if self.pinn.nu > NU and self.motor is None:
            raise ConfigError(
                f"controller {self.name!r}: a network with motor context (pinn.motor_context, "
                f"or a checkpoint with context inputs) needs a model with motor states, but "
                f"its motor constant is {params.motor_tau_s!r} s (set [model] motor_tau_s)"
            )
        self._frozen_pinn: PINNModel | None = None
        if self.settings.record_prediction_error:
            self._frozen_pinn = PINNModel(
                self.pinn.net, settings.mpc.horizon, settings.mpc.jit, settings.pinn.jacobian,
                self.pinn.nominal, settings.pinn.jacobian_backend,
            )  # fmt: skip
            for key in _PREDICTION_ERRORS:
                self._info[key] = float("nan")  # type: ignore[attr-defined]
        # Sums of squares and counts of the recorded errors over the flight (the summary's RMS).
        self._error_sums = dict.fromkeys(_PREDICTION_ERRORS, 0.0)
        self._error_counts = dict.fromkeys(_PREDICTION_ERRORS, 0)
        guard = self.settings.guard
        self.guard = ModelGuard(guard) if guard.enabled else None
        # (x, the network's and the nominal model's next states) of the step just planned.
        self._predicted: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._info["on_nominal"] = 0.0  # type: ignore[attr-defined]
        # The learner last, so that a settings error above leaves no worker running.
        if self.learn:
            self.learner = make_learner(self.pinn.net, self.settings.learner)

    def _setup_pinn(self, settings: PINNSettings, dt: float) -> PINNModel:
        """The PINN model of ``settings`` (the learner comes once the MPC is built)."""
        mpc = settings.mpc
        set_torch_threads(settings.learner.torch_threads if self.learn else 1)
        path = settings.pinn.checkpoint or shipped_checkpoint(DEFAULT_STRUCTURE)
        net, _ = load_checkpoint(path)
        self.checkpoint = str(path)
        # The network was trained for one step: the plant's substeps at its own period.
        if abs(net.dt - dt) > 1e-12:
            raise ConfigError(
                f"PINN checkpoint {path} predicts over {net.dt:.6g} s, the control period is "
                f"{dt:.6g} s (control_hz {1 / dt:g}); train one for this rate"
            )
        if mpc.integrator != "plant" or mpc.model_substeps != net.substeps:
            raise ConfigError(
                f"controller {self.name!r}: the PINN's nominal part steps like the plant with "
                f"the checkpoint's {net.substeps} substeps; mpc.integrator = "
                f"{mpc.integrator!r} and mpc.model_substeps = {mpc.model_substeps} cannot change "
                "it"
            )
        if settings.pinn.motor_context and not net.context:
            net = net.with_context()
        nominal = nominal_model(net.params, net.dt, "plant", net.substeps, mpc.horizon, mpc.jit)
        self.learner: Learner | None = None
        self.applied_updates = 0
        self.pinn = PINNModel(
            net, mpc.horizon, mpc.jit, settings.pinn.jacobian, nominal,
            settings.pinn.jacobian_backend,
        )  # fmt: skip
        return self.pinn

    # Cooperative overrides: the MRO puts the MPC class (nominal or DOB) after this mixin.
    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        """Swap in the learner's newest network (between steps only), then one MPC step.

        A network the guard stopped trusting is replaced by the nominal model until the
        learner hands over a new one; a linearisation the MPC refused trips the guard too.
        """
        if self.learner is not None:
            net = self.learner.poll()
            if net is not None:
                self._apply_network(net)
                self.applied_updates += 1
                if self.guard is not None and not self.guard.trusted():
                    self.guard.trust_again()
                    self.pinn.nominal_only = False
                    log.info("t = %.3f s: %s flies the learner's new network", t, self.name)  # type: ignore[attr-defined]
        self._info["on_nominal"] = float(self.pinn.nominal_only)  # type: ignore[attr-defined]
        if self.guard is not None and self.pinn.nominal_only:
            self.guard.nominal_steps += 1
        u = super().step(t, x)  # type: ignore[misc]
        failure = self.last_failure  # type: ignore[attr-defined]
        if self.guard is not None and failure in (STATUS_NONFINITE_MODEL, STATUS_SINGULAR_MODEL):
            self._distrust(t, failure)
        return u

    def _distrust(self, t: float, reason: str) -> None:
        """Predict with the nominal model from the next step on; logged the first time."""
        assert self.guard is not None
        if not self.guard.trip(t, reason):
            return
        self.pinn.nominal_only = True
        if sum(self.guard.trips.values()) == 1:
            until = "the learner hands over a new one" if self.learner else "the end"
            log.warning(
                "t = %.3f s: %s stops predicting with its network (%s) and flies the nominal "
                "model until %s (further fallbacks are counted)",
                t, self.name, reason, until,  # type: ignore[attr-defined]
            )  # fmt: skip

    def _guard_check(self, transition: Transition) -> None:
        """Judge the network in use on the step just flown (:class:`ModelGuard`)."""
        assert self.guard is not None
        if not self.guard.trusted():
            return
        predicted, self._predicted = self._predicted, None
        if predicted is not None and predicted[0] is transition.x:
            live, nominal = predicted[1:]  # model_correction's, for the estimator, this step
        else:
            thrust = self.effective_thrust(transition)  # type: ignore[attr-defined]
            live = self.pinn.network_step(transition.x, self._network_input(thrust))
            nominal = self.pinn.nominal.step(transition.x, thrust)
        reason = self.guard.check(live[VEL], nominal[VEL], transition.x_next[VEL])
        if reason:
            self._distrust(transition.t, reason)

    def model_correction(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network's correction to the nominal prediction over the period, plus any d̂.

        From (x, the period's mean thrust): the change the network adds to the nominal next
        state, as acceleration and angular acceleration, for the estimator to predict with
        (none while the guard has the controller on the nominal model).
        """
        thrust = u if self.motor is None else self.motor.mean_last(u)
        inputs = self._network_input(thrust)
        live, nominal = self.pinn.step(x, inputs), self.pinn.nominal.step(x, thrust)
        if not self.pinn.nominal_only:  # the step the guard judges once it is measured
            self._predicted = (x, live, nominal)
        change = live - nominal
        accel, alpha = super().model_correction(x, u)  # type: ignore[misc]
        return accel + change[VEL] / self.dt, alpha + change[OMEGA] / self.dt  # type: ignore[attr-defined]

    def _apply_network(self, net: PINN) -> None:
        """Predict with ``net`` from this step on."""
        self.pinn.set_network(net)

    def observe(self, transition: Transition) -> None:
        """The guard's check, the base class's observation (the observer, if any), learning."""
        if self.guard is not None:
            self._guard_check(transition)
        if self._frozen_pinn is not None:
            self._record_prediction_error(transition)
        if self.learner is None:
            super().observe(transition)  # type: ignore[misc]
            return
        sample = self._learning_sample(transition)  # before the observer moves
        super().observe(transition)  # type: ignore[misc]
        self.learner.push(sample.x, sample.u, sample.x_next)

    def _record_prediction_error(self, transition: Transition) -> None:
        """Velocity errors of the network in use and of the frozen one on the step just flown.

        Logged with the step (``step_info`` is read after ``observe``). The ``true_`` errors
        predict from the plant's true state to its true next state, free of estimation noise:
        a diagnostic for studies, never used by the controller.
        """
        assert self._frozen_pinn is not None
        thrust = self._network_input(self.effective_thrust(transition))  # type: ignore[attr-defined]
        info = self._info  # type: ignore[attr-defined]
        for prefix, x, x_next in (
            ("", transition.x, transition.x_next),
            ("true_", transition.x_true, transition.x_true_next),
        ):
            if x is None or x_next is None:
                continue
            for name, model in (("live", self.pinn), ("frozen", self._frozen_pinn)):
                err = float(np.linalg.norm(model.step(x, thrust)[VEL] - x_next[VEL]))
                key = f"{prefix}{name}_vel_err_mps"
                info[key] = err
                if math.isfinite(err):
                    self._error_sums[key] += err * err
                    self._error_counts[key] += 1

    def _learning_sample(self, transition: Transition) -> Transition:
        """What the learner is given of a step: the measured step with the thrust that acted.

        Without motor states that is the command itself (the transition unchanged); with them,
        the estimated mean actual thrust over the step, the network's input when it predicts.
        """
        if self.motor is None:
            return transition
        thrust = self.effective_thrust(transition)  # type: ignore[attr-defined]
        return dataclasses.replace(transition, u=self._network_input(thrust))

    def _network_input(self, thrust: np.ndarray) -> np.ndarray:
        """The network's ``u`` for the step just flown, from its mean thrust (N).

        The thrust, then, for a network with motor context, the motor estimate at the step's
        start.
        """
        if self.pinn.nu == NU:
            return thrust
        assert self.motor is not None  # __init__ refuses context without motor states
        return np.concatenate((thrust, self.motor.thrust_at_step))

    def summary(self) -> dict[str, Any]:
        """MPC counts plus the learner's updates, acceptances, rejections, update times.

        With ``record_prediction_error``, also the flight's RMS of each recorded velocity
        error (``<key>_rms``, m/s; NaN if none was recorded).
        """
        out = super().summary()  # type: ignore[misc]
        if self.guard is not None:
            out |= self.guard.summary()
        if self._frozen_pinn is not None:
            for key, total in self._error_sums.items():
                n = self._error_counts[key]
                out[f"{key}_rms"] = math.sqrt(total / n) if n else float("nan")
        if self.learner is None:
            return out
        try:
            learner = self.learner.summary()
        except MpcPinnError as err:  # the flight is over; report the learner's failure
            log.error("%s", err)
            learner = {"error": str(err)}
        return (
            out
            | {f"learner_{k}": v for k, v in learner.items()}
            | {"learner_applied": self.applied_updates}
        )

    def close(self) -> None:
        """Stop the learner's worker, if any."""
        if self.learner is not None:
            self.learner.close()


class PINNController(_PINNMixin, MPCController):
    """MPC with a PINN prediction model (registry name ``pinn-offline``: frozen).

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters.
        dt: Control period, s.
        settings: The MPC's, the PINN's and (learning controllers) the learner's settings;
            None: the controller's defaults (:attr:`Settings`).
    """

    name: ClassVar[str] = "pinn-offline"
    Settings: ClassVar[type] = PINNSettings


class PINNOnlineController(PINNController):
    """PINN-MPC learning online with continual backprop (``pinn-online``)."""

    name: ClassVar[str] = "pinn-online"
    Settings: ClassVar[type] = PINNOnlineSettings
    learn: ClassVar[bool] = True


class PINNOnlineAdamController(PINNController):
    """PINN-MPC learning online with plain Adam, no CBP (``pinn-online-adam``)."""

    name: ClassVar[str] = "pinn-online-adam"
    Settings: ClassVar[type] = PINNOnlineAdamSettings
    learn: ClassVar[bool] = True


class PINNOnlineKFController(PINNController):
    """Two time scales (``pinn-online-kf``): CBP features, a Kalman-filtered output layer.

    The learner trains the whole network slowly (:data:`~mpc_pinn.learning.config.HYBRID_LR`);
    every network it hands out gives the features φ, and the output layer on them adapts at
    every step by a Kalman filter (:class:`~mpc_pinn.learning.head.KalmanHead`) from the same
    measured steps, as in Neural-Fly. A new network restarts the filter from its own output
    layer. Needs a ``residual`` checkpoint: only its correction is linear in the output layer.
    """

    name: ClassVar[str] = "pinn-online-kf"
    Settings: ClassVar[type] = PINNOnlineKFSettings
    learn: ClassVar[bool] = True

    def __init__(
        self, trajectory: Trajectory, params: CrazyflieParams, dt: float, settings: Any = None
    ) -> None:
        super().__init__(trajectory, params, dt, settings)
        if self.pinn.net.structure is not Structure.RESIDUAL:
            self.close()
            raise ConfigError(
                f"controller {self.name!r} needs a residual PINN checkpoint, got a "
                f"{self.pinn.net.structure.value!r} one ({self.checkpoint})"
            )
        self._adopt(self.pinn.net)

    def _adopt(self, net: PINN) -> None:
        """Fly a copy of ``net`` whose output layer the filter owns; restart the filter."""
        self._net = copy.deepcopy(net)
        last = self._net.linears[-1]
        rows = list(RESIDUAL_ROWS)
        with torch.no_grad():
            std = self._net.out_std[rows].numpy()
            w = last.weight.double().numpy()[rows] * std[:, None]
            b = last.bias.double().numpy()[rows] * std + self._net.out_mean[rows].numpy()
        theta = np.concatenate((w, b[:, None]), axis=1)
        h = self.settings.head
        if getattr(self, "head", None) is None:
            self.head = KalmanHead(
                theta, std, h.process_noise, h.measurement_noise, h.prior_variance, h.window
            )
        else:
            self.head.rebase(theta)
        self.pinn.set_network(self._net)

    def _apply_network(self, net: PINN) -> None:
        """A new network from the learner restarts the filter on its features."""
        self._adopt(net)

    def observe(self, transition: Transition) -> None:
        """Learning (slow), then one filter step on the output layer (fast)."""
        super().observe(transition)
        sample = self._learning_sample(transition)
        x = torch.as_tensor(sample.x, dtype=torch.float64)
        u = torch.as_tensor(sample.u, dtype=torch.float64)
        with torch.no_grad():
            _, hidden = self._net.network(x, u, return_hidden=True)
        phi = np.append(hidden[-1].double().numpy(), 1.0)
        change = sample.x_next - self.pinn.nominal.step(sample.x, sample.u[:NU])
        y = np.concatenate((change[VEL], change[OMEGA])) / self.dt
        absurd = sample_refusal(sample.x, sample.u, sample.x_next, self.pinn.nu,
                                self.settings.learner)  # fmt: skip
        if self.head.update(phi, y, usable=not absurd):
            theta = self.head.theta
            rows = list(RESIDUAL_ROWS)
            last = self._net.linears[-1]
            std = self._net.out_std[rows]
            with torch.no_grad():
                last.weight[rows] = (torch.as_tensor(theta[:, :-1]) / std[:, None]).float()
                last.bias[rows] = (
                    (torch.as_tensor(theta[:, -1]) - self._net.out_mean[rows]) / std
                ).float()
            self.pinn.set_network(self._net)

    def summary(self) -> dict[str, Any]:
        """Also the filter's updates and skipped samples."""
        return super().summary() | {
            "head_updates": self.head.updates, "head_skipped": self.head.skipped,
        }  # fmt: skip


class PINNOnlineDOBController(_PINNMixin, DOBController):
    """The learning PINN plus the disturbance observer on its mispredictions (``pinn-online-dob``).

    Args:
        trajectory: Reference trajectory.
        params: Vehicle parameters.
        dt: Control period, s.
        settings: As :class:`PINNController`'s, plus the observer's; None: the defaults.
    """

    name: ClassVar[str] = "pinn-online-dob"
    Settings: ClassVar[type] = PINNOnlineDOBSettings
    learn: ClassVar[bool] = True

    def _learning_sample(self, transition: Transition) -> Transition:
        """The measured step less the observer's share of the prediction (if so configured).

        Trained on raw steps, the network would learn the steady wind too, which the observer
        already supplies, and the two would trade it back and forth at every update. Trained on
        x_next − E d̂ with the d̂ the MPC predicted with, it minimises the error of the
        prediction actually used, F(x, u) + E d̂, and is left what the observer cannot follow
        (``mpc-pinn ablation``).
        """
        sample = super()._learning_sample(transition)
        if not self.settings.observer_in_target:
            return sample
        return dataclasses.replace(sample, x_next=sample.x_next - self._e[:NX] @ self._d_hat)


class PINNOfflineDOBController(PINNOnlineDOBController):
    """The frozen offline PINN plus the disturbance observer (``pinn-offline-dob``).

    The PINN carries what a function of (x, u) can know (here the drag law it learned
    offline); the observer tracks the rest, turbulence included, against the PINN's prediction.
    """

    name: ClassVar[str] = "pinn-offline-dob"
    Settings: ClassVar[type] = PINNOfflineDOBSettings
    learn: ClassVar[bool] = False
