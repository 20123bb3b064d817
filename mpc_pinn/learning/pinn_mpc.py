"""The learned model an MPC is composed with: a PINN, its learner, its guard, a fast head.

:class:`LearnedModel` is the one :class:`~mpc_pinn.control.parts.LearnedPart`; the registry's
recipes compose it with the MPC (:class:`~mpc_pinn.control.mpc.MPCController`) and a
disturbance part into every learned-model controller:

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

The guards (:mod:`mpc_pinn.learning.guard`): a network broken in flight is replaced by the
nominal model until the learner's next one; a learning controller whose loop oscillates more
and more, or whose multi-step predictions turn worse than its starting network's, flies that
frozen starting network for the rest of the flight.

Motor states (``params.motor_tau_s > 0``): the MPC predicts with the PINN inside a
:class:`~mpc_pinn.control.prediction.MotorStateModel`, so the network is fed the estimated
mean actual thrust of each period instead of the command, and the learner is given that same
effective thrust as the sample's input (it is what acted on the vehicle), never the command.

The vehicle: the network's physics (nominal) part, and so the learner's physics loss and the
guard's and the estimator's nominal model, is the controller's vehicle (``params``, a
scenario's ``[model]``), never the checkpoint's own parameters. A checkpoint trained for other
parameters serves as a correction on top of the configured vehicle where its structure allows
and is refused otherwise (:func:`~mpc_pinn.learning.checkpoint.fit_to_vehicle` has the rule);
the differences are logged once (INFO) and recorded in the flight's provenance
(:meth:`LearnedModel.provenance`).

The MPC sees the learned correction's value at every horizon point, but of its Jacobian only
the velocity columns (``pinn.jacobian``, :class:`~mpc_pinn.learning.config.PINNConfig`).
Learned from closed-loop data, the network's slopes in position, attitude, rates and thrust
are not identifiable: the controller's commands are correlated with the very disturbance they
answer, so a regression on (x, u) credits the commands with part of the wind. Planned against
those slopes the MPC tracks worse (``mpc-pinn ablation`` measures it; the last numbers are
in docs/results/history.md, with the commit they were measured at).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mpc_pinn.control.controller import Transition, Truth
from mpc_pinn.control.mpc import (
    STATUS_NONFINITE_MODEL,
    STATUS_SINGULAR_MODEL,
    nominal_model,
    rigid_params,
)
from mpc_pinn.errors import ConfigError, MpcPinnError
from mpc_pinn.learning.checkpoint import (
    describe_differences,
    fit_to_vehicle,
    load_checkpoint,
    shipped_checkpoint,
    vehicle_differences,
)
from mpc_pinn.learning.config import HeadConfig, LearnerConfig, PINNSettings
from mpc_pinn.learning.guard import LearningGuard, ModelGuard
from mpc_pinn.learning.head import KalmanHead
from mpc_pinn.learning.learner import Learner, make_learner, sample_refusal, set_torch_threads
from mpc_pinn.learning.network import PINN, RESIDUAL_ROWS, Structure
from mpc_pinn.learning.pinn_model import PINNModel
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import NU, OMEGA, VEL

if TYPE_CHECKING:
    from mpc_pinn.control.mpc import MPCController

log = logging.getLogger(__name__)

#: Per-step keys of ``record_prediction_error`` (m/s): the network in use and the frozen one,
#: on the estimated states (the controller's) and on the true ones (a probe of the runner's).
_ESTIMATED_ERRORS = ("live_vel_err_mps", "frozen_vel_err_mps")
_TRUE_ERRORS = ("true_live_vel_err_mps", "true_frozen_vel_err_mps")
#: Per-step keys of the learning guard (:class:`~mpc_pinn.learning.guard.LearningGuard`): the
#: live and frozen multi-step velocity errors (m/s) and the loop's RMS step changes over the
#: recent window (thrust N, body rates rad/s); NaN until known.
_LEARNING_GUARD = (
    "rollout_live_err_mps", "rollout_frozen_err_mps", "loop_thrust_change_n",
    "loop_rate_change_radps",
)  # fmt: skip

#: Structure of the shipped checkpoint the PINN controllers start from. The residual one starts
#: as the nominal model plus a small learned drag correction, so the controller starts as good as
#: the nominal MPC; the full one's Jacobians come from the network alone.
DEFAULT_STRUCTURE = "residual"


class LearnedModel:
    """A PINN as the MPC's prediction model, with its learner, guard and fast head.

    The MPC never asks which kind of learner it holds: each measured step is pushed, the
    learner is polled for a new network before every control step, and the summary reports the
    learner's counts with ``learner_applied``, the networks actually flown with.

    Args:
        settings: The controller's settings (:class:`~mpc_pinn.learning.config.PINNSettings`
            or a subclass): the MPC's, the PINN's, the guard's.
        dt: Control period, s.
        learner: Learn online with these settings (None: the network stays as loaded).
        head: Also adapt the output layer at every step by a Kalman filter with these
            settings (two time scales, as in Neural-Fly; needs ``learner``): needs a
            ``residual`` checkpoint, whose correction is linear in the output layer. A new
            network from the learner restarts the filter from its own output layer.
        name: The controller's name, for messages.
        params: The controller's vehicle (the ``params`` the MPC is built with): the network's
            physics part, the learner's and the guard's nominal model. None: the checkpoint's
            own parameters, and then :meth:`bind` refuses a controller of another vehicle.

    Raises:
        ConfigError: The checkpoint cannot serve this controller: another control period or
            number of substeps, or trained for another vehicle where its structure does not
            allow a correction (:func:`~mpc_pinn.learning.checkpoint.fit_to_vehicle`).
    """

    def __init__(
        self,
        settings: PINNSettings,
        dt: float,
        learner: LearnerConfig | None = None,
        head: HeadConfig | None = None,
        name: str = "",
        params: CrazyflieParams | None = None,
    ) -> None:
        if head is not None and learner is None:
            raise ConfigError(f"controller {name!r}: a Kalman head needs a learner")
        self.settings, self.dt, self.name = settings, dt, name
        self._learner_config, self._head_config = learner, head
        mpc = settings.mpc
        set_torch_threads(learner.torch_threads if learner is not None else 1)
        path = settings.pinn.checkpoint or shipped_checkpoint(DEFAULT_STRUCTURE)
        net, _ = load_checkpoint(path)
        self.checkpoint = str(path)
        # As the provenance names it: the shipped one by its name, not by where it is installed.
        self._checkpoint_name = settings.pinn.checkpoint or f"shipped:{Path(path).name}"
        # The network was trained for one step: the plant's substeps at its own period.
        if abs(net.dt - dt) > 1e-12:
            raise ConfigError(
                f"PINN checkpoint {path} predicts over {net.dt:.6g} s, the control period is "
                f"{dt:.6g} s (control_hz {1 / dt:g}); train one for this rate"
            )
        if mpc.integrator != "plant" or mpc.model_substeps != net.substeps:
            raise ConfigError(
                f"controller {name!r}: the PINN's nominal part steps like the plant with "
                f"the checkpoint's {net.substeps} substeps; mpc.integrator = "
                f"{mpc.integrator!r} and mpc.model_substeps = {mpc.model_substeps} cannot change "
                "it"
            )
        if head is not None and net.structure is not Structure.RESIDUAL:
            raise ConfigError(
                f"controller {name!r} needs a residual PINN checkpoint, got a "
                f"{net.structure.value!r} one ({self.checkpoint})"
            )
        #: The vehicle parameters the checkpoint was trained for (its ``params``).
        self.checkpoint_params = net.params
        #: The vehicle the network's physics part is (the controller's, without the motor lag).
        self.params = rigid_params(params if params is not None else net.params)
        net, differences = fit_to_vehicle(net, self.params, f"PINN checkpoint {path}")
        #: The parameters that differed: name -> (the checkpoint's, the configured value).
        self.vehicle_differences = differences
        if differences:
            log.info(
                "controller %r: PINN checkpoint %s was trained for another vehicle (%s); it "
                "predicts with the configured vehicle's physics plus its learned correction",
                name, path, describe_differences(differences),
            )  # fmt: skip
        if settings.pinn.motor_context and not net.context:
            net = net.with_context()
        nominal = nominal_model(net.params, net.dt, "plant", net.substeps, mpc.horizon, mpc.jit)
        self.learner: Learner | None = None
        self.applied_updates = 0
        #: The PINN model (the MPC's ``model`` is this, or it wrapped with motor states).
        self.pinn = PINNModel(
            net, mpc.horizon, mpc.jit, settings.pinn.jacobian, nominal,
            settings.pinn.jacobian_backend,
        )  # fmt: skip
        self.model = self.pinn
        self._frozen: PINNModel | None = None
        if settings.record_prediction_error:
            self._frozen = PINNModel(
                self.pinn.net, mpc.horizon, mpc.jit, settings.pinn.jacobian, self.pinn.nominal,
                settings.pinn.jacobian_backend,
            )  # fmt: skip
        self._info: dict[str, float] = {"on_nominal": 0.0}
        self._info |= dict.fromkeys(_ESTIMATED_ERRORS if self._frozen else (), math.nan)
        # Sums of squares and counts of the recorded errors over the flight (the summary's RMS).
        self._error_sums = dict.fromkeys(_ESTIMATED_ERRORS, 0.0)
        self._error_counts = dict.fromkeys(_ESTIMATED_ERRORS, 0)
        guard = settings.guard
        self.guard = ModelGuard(guard) if guard.enabled else None
        #: Watches a learning controller for learning that hurts (None: no learner, or off).
        self.learning_guard: LearningGuard | None = None
        #: Flying the frozen starting network for the rest of the flight (the learning guard's
        #: fallback).
        self.on_frozen = False
        self._start_net: Any = None
        self._start: PINNModel | None = None
        # The last steps flown, oldest first: [estimated state, the network's input, the
        # observer's share of the prediction (None if none)], for the multi-step rollouts.
        self._history: deque[list[Any]] = deque(maxlen=guard.rollout_steps)
        if learner is not None and guard.enabled and guard.learning:
            self.learning_guard = LearningGuard(guard, dt)
            # The network flown before any learning (the learner and a head change copies).
            self._start_net = copy.deepcopy(self.pinn.net)
            self._start = self._frozen or PINNModel(
                self._start_net, mpc.horizon, mpc.jit, settings.pinn.jacobian,
                self.pinn.nominal, settings.pinn.jacobian_backend,
            )  # fmt: skip
            self._info |= dict.fromkeys((*_LEARNING_GUARD, "on_frozen"), math.nan)
        # (x, the network's and the nominal model's next states) of the step just planned.
        self._predicted: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.head: KalmanHead | None = None

    def bind(self, owner: MPCController) -> None:
        """Serve ``owner``: its motor estimate feeds the network; then the learner starts.

        Raises:
            ConfigError: ``owner`` flies another vehicle than the network's physics part (a
                model built without the controller's ``params``).
        """
        self.owner = owner
        differs = vehicle_differences(self.params, owner.params)
        if differs:
            named = ", ".join(f"{k} {a!r} vs {b!r}" for k, (a, b) in differs.items())
            raise ConfigError(
                f"controller {self.name!r}: its learned model's physics is another vehicle than "
                f"the controller's ({named}); build the LearnedModel with the controller's params"
            )
        if self.pinn.nu > NU and owner.motor is None:
            raise ConfigError(
                f"controller {self.name!r}: a network with motor context (pinn.motor_context, "
                f"or a checkpoint with context inputs) needs a model with motor states, but "
                f"its motor constant is {owner.params.motor_tau_s!r} s (set [model] motor_tau_s)"
            )
        if self._learner_config is not None:  # last: a settings error above leaves no worker
            self.learner = make_learner(self.pinn.net, self._learner_config)
        if self._head_config is not None:
            self._adopt(self.pinn.net)

    # -------------------------------------------------------------------------------------------
    def before_step(self, t: float) -> None:
        """Swap in the learner's newest network (between steps only).

        A network the guard stopped trusting is replaced by the nominal model until the
        learner hands over a new one; after the learning guard's fallback the learner's
        networks are ignored.
        """
        if self.learner is not None:
            net = self.learner.poll()
            if net is not None and not self.on_frozen:
                self._apply_network(net)
                self.applied_updates += 1
                if self.guard is not None and not self.guard.trusted():
                    self.guard.trust_again()
                    self.pinn.nominal_only = False
                    log.info("t = %.3f s: %s flies the learner's new network", t, self.name)
        self._info["on_nominal"] = float(self.pinn.nominal_only)
        if self.guard is not None and self.pinn.nominal_only:
            self.guard.nominal_steps += 1
        if self.learning_guard is not None:
            self._info["on_frozen"] = float(self.on_frozen)

    def after_step(self, t: float, failure: str) -> None:
        """A linearisation the MPC refused trips the guard."""
        if self.guard is not None and failure in (STATUS_NONFINITE_MODEL, STATUS_SINGULAR_MODEL):
            self._distrust(t, failure)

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
                t, self.name, reason, until,
            )  # fmt: skip

    def correction(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network's change to the nominal prediction over the period just planned.

        From (x, the period's mean thrust): the change the network adds to the nominal next
        state, as acceleration (m/s², world) and angular acceleration (rad/s², body), for the
        estimator to predict with (none while the guard has the controller on the nominal
        model).
        """
        motor = self.owner.motor
        thrust = u if motor is None else motor.mean_last(u)
        inputs = self._network_input(thrust)
        live, nominal = self.pinn.step(x, inputs), self.pinn.nominal.step(x, thrust)
        if not self.pinn.nominal_only:  # the step the guard judges once it is measured
            self._predicted = (x, live, nominal)
        change = live - nominal
        return change[VEL] / self.dt, change[OMEGA] / self.dt

    def judge(self, transition: Transition) -> None:
        """The guards' checks of the model in use, and the recorded prediction errors."""
        if self.guard is not None:
            self._guard_check(transition)
        if self._frozen is not None:
            self._record(transition)
        if self.learning_guard is not None and not self.on_frozen:
            if self.pinn.nominal_only:  # the nominal model flies: no learning to judge
                self._history.clear()
                self.learning_guard.forget_rollouts()
            else:
                self._learning_check(transition)

    def _learning_check(self, transition: Transition) -> None:
        """Learning that hurts (:class:`LearningGuard`): the loop and the multi-step error.

        The rollouts end at this step's start (``transition.x``): the steps before it have
        their observer's share by now (:meth:`sample` adds it after the check).
        """
        lg = self.learning_guard
        assert lg is not None and self._start is not None
        lg.loop.push(transition.u, transition.x_next[OMEGA])
        if len(self._history) == self._history.maxlen:
            errors = self._rollout(transition.x)
            lg.push_rollout(*errors)
            self._info["rollout_live_err_mps"], self._info["rollout_frozen_err_mps"] = errors[:2]
        levels = lg.loop.levels()
        if levels is not None:
            self._info["loop_thrust_change_n"] = levels[0]
            self._info["loop_rate_change_radps"] = levels[2]
        thrust = self.owner.effective_thrust(transition)
        self._history.append([transition.x.copy(), self._network_input(thrust), None])
        reason = lg.check()
        if reason:
            self._fly_frozen(transition.t, reason)

    def _rollout(self, x_now: np.ndarray) -> tuple[float, float, float]:
        """The live and frozen models rolled open loop over the steps in the history.

        Returns their velocity errors against ``x_now`` and the distance between their
        predicted velocities, m/s.
        """
        assert self._start is not None
        live = frozen = self._history[0][0]
        for _, inputs, share in self._history:
            live, frozen = self.pinn.step(live, inputs), self._start.step(frozen, inputs)
            if share is not None:
                live, frozen = live + share, frozen + share
        v = x_now[VEL]
        return (
            float(np.linalg.norm(live[VEL] - v)),
            float(np.linalg.norm(frozen[VEL] - v)),
            float(np.linalg.norm(live[VEL] - frozen[VEL])),
        )

    def _fly_frozen(self, t: float, reason: str) -> None:
        """Fly the frozen starting network for the rest of the flight; logged once.

        A Kalman head's output layer goes back to the starting one and the head stops; the
        learner is given no more samples (nothing it learns would be flown). The one-step
        guard judges the starting network afresh.
        """
        assert self.learning_guard is not None
        if not self.learning_guard.trip(t, reason):
            return
        self.on_frozen = True
        self.pinn.set_network(self._start_net)
        if self.guard is not None and not self.guard.trusted():
            self.guard.trust_again()
            self.pinn.nominal_only = False
        log.warning(
            "t = %.3f s: %s stops flying what it learned (%s) and flies its frozen starting "
            "network for the rest of the flight",
            t, self.name, reason,
        )  # fmt: skip

    def _guard_check(self, transition: Transition) -> None:
        """Judge the network in use on the step just flown (:class:`ModelGuard`)."""
        assert self.guard is not None
        if not self.guard.trusted():
            return
        predicted, self._predicted = self._predicted, None
        if predicted is not None and predicted[0] is transition.x:
            live, nominal = predicted[1:]  # the correction's, for the estimator, this step
        else:
            thrust = self.owner.effective_thrust(transition)
            live = self.pinn.network_step(transition.x, self._network_input(thrust))
            nominal = self.pinn.nominal.step(transition.x, thrust)
        reason = self.guard.check(live[VEL], nominal[VEL], transition.x_next[VEL])
        if reason:
            self._distrust(transition.t, reason)

    def velocity_errors(
        self, x: np.ndarray, x_next: np.ndarray, transition: Transition
    ) -> tuple[float, float]:
        """|v error| (m/s) of the network in use and of the frozen one from ``x`` to ``x_next``.

        With the thrust that acted over ``transition`` (needs ``record_prediction_error``).
        """
        assert self._frozen is not None
        thrust = self._network_input(self.owner.effective_thrust(transition))
        live, frozen = (
            float(np.linalg.norm(model.step(x, thrust)[VEL] - x_next[VEL]))
            for model in (self.pinn, self._frozen)
        )
        return live, frozen

    def _record(self, transition: Transition) -> None:
        """Velocity errors of the live and the frozen network on the estimated step just flown."""
        errors = self.velocity_errors(transition.x, transition.x_next, transition)
        for key, err in zip(_ESTIMATED_ERRORS, errors, strict=True):
            self._info[key] = err
            if math.isfinite(err):
                self._error_sums[key] += err * err
                self._error_counts[key] += 1

    def sample(self, transition: Transition, d_share: np.ndarray | None) -> Transition | None:
        """What the learner is given of a step (None without a learner).

        The measured step with the thrust that acted: without motor states the command itself;
        with them, the estimated mean actual thrust over the step, the network's input when it
        predicts. With ``d_share`` (a hybrid's E d̂, the observer's share of the prediction it
        flew with) the target is the measured next state less it: trained on raw steps, the
        network would learn the steady wind too, which the observer already supplies, and the
        two would trade it back and forth; trained on x_next − E d̂ it minimises the error of
        the prediction actually used, and is left what the observer cannot follow.
        """
        if self.learner is None:
            return None
        if d_share is not None and self._history:  # this step's, appended by judge
            self._history[-1][2] = d_share.copy()  # the learning guard's rollouts add it too
        sample = transition
        if self.owner.motor is not None:
            thrust = self.owner.effective_thrust(transition)
            sample = dataclasses.replace(transition, u=self._network_input(thrust))
        if d_share is not None:
            sample = dataclasses.replace(sample, x_next=sample.x_next - d_share)
        return sample

    def learn(self, sample: Transition | None) -> None:
        """Push ``sample`` to the learner; then one filter step of the head, if any."""
        if sample is None or self.learner is None or self.on_frozen:
            return
        self.learner.push(sample.x, sample.u, sample.x_next)
        if self.head is not None:
            self._head_step(sample)

    # -------------------------------------------------------------------------------------------
    def _apply_network(self, net: PINN) -> None:
        """Predict with ``net`` from this step on (a head restarts its filter on it)."""
        if self.head is not None:
            self._adopt(net)
        else:
            self.pinn.set_network(net)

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
        h = self._head_config
        assert h is not None
        if self.head is None:
            self.head = KalmanHead(
                theta, std, h.process_noise, h.measurement_noise, h.prior_variance, h.window
            )
        else:
            self.head.rebase(theta)
        self.pinn.set_network(self._net)

    def _head_step(self, sample: Transition) -> None:
        """One Kalman-filter step on the output layer from the measured step (fast time scale)."""
        assert self.head is not None
        x = torch.as_tensor(sample.x, dtype=torch.float64)
        u = torch.as_tensor(sample.u, dtype=torch.float64)
        with torch.no_grad():
            _, hidden = self._net.network(x, u, return_hidden=True)
        phi = np.append(hidden[-1].double().numpy(), 1.0)
        change = sample.x_next - self.pinn.nominal.step(sample.x, sample.u[:NU])
        y = np.concatenate((change[VEL], change[OMEGA])) / self.dt
        assert self._learner_config is not None
        absurd = sample_refusal(sample.x, sample.u, sample.x_next, self.pinn.nu,
                                self._learner_config)  # fmt: skip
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

    def _network_input(self, thrust: np.ndarray) -> np.ndarray:
        """The network's ``u`` for the step just flown, from its mean thrust (N).

        The thrust, then, for a network with motor context, the motor estimate at the step's
        start.
        """
        if self.pinn.nu == NU:
            return thrust
        motor = self.owner.motor
        assert motor is not None  # bind refuses context without motor states
        return np.concatenate((thrust, motor.thrust_at_step))

    # -------------------------------------------------------------------------------------------
    def step_info(self) -> dict[str, float]:
        """Whether the step flew on the nominal model; the recorded prediction errors (m/s)."""
        return dict(self._info)

    def summary(self) -> dict[str, Any]:
        """The guard's counts, the recorded errors' RMS, the learner's and the head's counts.

        A learning controller's also say whether learning that hurts sent it back to its
        frozen network (``model_fallbacks_frozen``, 0 or 1), why and when (s). With
        ``record_prediction_error``, the flight's RMS of each recorded velocity error
        on the estimated states (``<key>_rms``, m/s; NaN if none was recorded).
        """
        out: dict[str, Any] = {}
        if self.guard is not None:
            out |= self.guard.summary()
        if self.learning_guard is not None:
            out |= self.learning_guard.summary()
        if self._frozen is not None:
            for key, total in self._error_sums.items():
                n = self._error_counts[key]
                out[f"{key}_rms"] = math.sqrt(total / n) if n else float("nan")
        if self.learner is not None:
            try:
                learner = self.learner.summary()
            except MpcPinnError as err:  # the flight is over; report the learner's failure
                log.error("%s", err)
                learner = {"error": str(err)}
            out |= {f"learner_{k}": v for k, v in learner.items()}
            out["learner_applied"] = self.applied_updates
        if self.head is not None:
            out |= {"head_updates": self.head.updates, "head_skipped": self.head.skipped}
        return out

    def provenance(self) -> dict[str, Any]:
        """What the flight's provenance records of the learned model (the runner adds it).

        ``learned_model``: the checkpoint (its path as the settings give it, or
        ``shipped:<file name>`` for the shipped one), its structure, period and substeps, the
        vehicle parameters it was trained for (``checkpoint_params``), and those that differ
        from the configured vehicle (``differs``: name -> the checkpoint's and the configured
        value; empty when the checkpoint was trained for this vehicle; the motor lag is never
        compared).
        """
        net = self.pinn.net
        fields = dataclasses.fields(self.checkpoint_params)
        return {
            "learned_model": {
                "checkpoint": self._checkpoint_name,
                "structure": str(net.structure),
                "dt": net.dt,
                "substeps": net.substeps,
                "checkpoint_params": {
                    f.name: getattr(self.checkpoint_params, f.name) for f in fields if f.init
                },
                "differs": {
                    k: {"checkpoint": a, "configured": b}
                    for k, (a, b) in self.vehicle_differences.items()
                },
            }
        }

    def probes(self) -> list[TruePredictionErrors]:
        """With ``record_prediction_error``: the live and frozen errors on the true states."""
        return [TruePredictionErrors(self)] if self._frozen is not None else []

    def close(self) -> None:
        """Stop the learner's worker, if any."""
        if self.learner is not None:
            self.learner.close()


class TruePredictionErrors:
    """A probe: the live and frozen networks' velocity errors on the plant's true states.

    Free of estimation noise, a diagnostic for studies that the controller never sees: the
    runner feeds it the truth after each step (m/s per step; the summary's ``_rms`` keys).
    """

    keys = _TRUE_ERRORS

    def __init__(self, learned: LearnedModel) -> None:
        self.learned = learned
        self._sums = dict.fromkeys(_TRUE_ERRORS, 0.0)
        self._counts = dict.fromkeys(_TRUE_ERRORS, 0)

    def observe(self, transition: Transition, truth: Truth) -> dict[str, float]:
        """The two errors from the true start state to the true next state."""
        errors = self.learned.velocity_errors(truth.x, truth.x_next, transition)
        out = dict(zip(_TRUE_ERRORS, errors, strict=True))
        for key, err in out.items():
            if math.isfinite(err):
                self._sums[key] += err * err
                self._counts[key] += 1
        return out

    def summary(self) -> dict[str, Any]:
        """RMS of each error over the run, m/s (NaN if none)."""
        return {
            f"{key}_rms": math.sqrt(total / self._counts[key]) if self._counts[key] else math.nan
            for key, total in self._sums.items()
        }
