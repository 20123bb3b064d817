"""The online learner: the source paper's method, made robust to noisy state estimates.

The stream is cut into windows of consecutive samples whose mean derivative is the target
(estimation noise telescopes away; :mod:`mpc_pinn.learning.windows`), every ``batch_samples``
new windows are first tested and then trained on (``iterations`` Adam steps mixed with replay
from a bounded reservoir and with the physics loss, continual backprop after every step). Two
networks: the *live* one is the last accepted; a *training* copy learns, and is proposed as a
candidate that goes live only when a paired test on later, fresh data finds it better than the
live one by more than the noise explains (:mod:`mpc_pinn.learning.gate`). A monitor falls back
to the frozen starting network when the live one predicts worse than it.

:class:`OnlineLearner` trains inside ``push`` (mode ``sync``); the other kinds of
:class:`~mpc_pinn.learning.learner.Learner` run one of it and deliver its networks later.
"""

from __future__ import annotations

import copy
import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.adam import UnitAdam, UnitAdamSnapshot
from mpc_pinn.learning.cbp import CbpSnapshot, ContinualBackprop, dead_unit_fraction
from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.learning.gate import Monitor, Trial, Verdict
from mpc_pinn.learning.learner import Learner, sample_refusal, set_torch_threads
from mpc_pinn.learning.losses import (
    CollocationPool,
    Envelope,
    WindowedDerivativeLoss,
    physics_targets,
    sample_collocation,
)
from mpc_pinn.learning.network import PINN, Structure
from mpc_pinn.learning.windows import Reservoir, Windows
from mpc_pinn.vehicle.state import NU

log = logging.getLogger(__name__)

#: Entries kept of the per-update records (update times, collocation redraws): the newest, so
#: that a learner flying for hours holds bounded memory (the closed loop updates about 5 times
#: a second; the summary's update-time percentiles are over the newest this-many).
RECORD_KEPT = 10_000


def effective_rank(features: torch.Tensor) -> float:
    """exp(H(p)) with p the singular values of ``features`` (n, width) normalised to sum 1.

    Roy & Vetterli's effective rank: the number of directions the features really span
    (0 for all-zero features).
    """
    sv = torch.linalg.svdvals(features.double())
    total = sv.sum()
    if total <= 0:
        return 0.0
    p = sv / total
    p = p[p > 0]
    return float(torch.exp(-(p * p.log()).sum()))


@dataclass
class _Snapshot:
    """What a rollback restores: the training copy's weights, optimiser state and CBP state."""

    weights: dict[str, torch.Tensor]
    optimizer: UnitAdamSnapshot
    cbp: CbpSnapshot | None


@dataclass
class _Candidate:
    """A network on trial: its copy, the state to resume from if it goes live, its test."""

    net: PINN
    snapshot: _Snapshot
    trained_through: int  # stream index of the last sample it was trained on
    trial: Trial


class OnlineLearner(Learner):
    """The online learner itself, training synchronously inside :meth:`push` (mode ``sync``).

    The stream of samples is cut into windows of ``target_window`` consecutive samples (every
    sample starts one; a refused sample breaks the stream), and windows into batches of
    ``batch_samples``. Each batch is first *tested* and then *trained on* (prequential):

    1. Test: the live network, the candidate on trial (if any) and the frozen network the
       learner started from predict the batch's windows. A candidate is tested only on windows
       that start after the last sample it was trained on, so its test data is later in time
       than anything it learned from. The paired differences feed the candidate's
       :class:`~mpc_pinn.learning.gate.Trial` and the :class:`~mpc_pinn.learning.gate.Monitor`.
       Accepted: the candidate goes live. Rejected (significantly worse): the training copy
       returns to the live network's weights, optimiser and CBP state. Expired (undecided):
       dropped, training goes on. Monitor tripped (the live network significantly worse than
       the frozen one, or non-finite): the frozen network goes live and training restarts
       from it (``fallbacks``).
    2. Train: ``iterations`` Adam steps on the batch mixed with replay from a bounded
       reservoir of older windows and with the physics loss, continual backprop after every
       step. What does not depend on the weights (nominal predictions, replay draws,
       collocation points and their targets) is computed once per sample, pool or update.
    3. Propose: with no candidate on trial, the training copy becomes the next candidate.

    With ``gate = False`` every update goes live at once.

    Args:
        net: The starting network (e.g. the offline checkpoint); it becomes the live network
            and the monitor's reference.
        config: Settings (its ``mode`` is not read here: see
            :func:`~mpc_pinn.learning.learner.make_learner`).
        replay_seed: Samples (x, u, y) to seed the replay reservoir with (e.g. offline data),
            taken as one contiguous stream.
    """

    def __init__(
        self,
        net: PINN,
        config: LearnerConfig | None = None,
        replay_seed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.config = config or LearnerConfig()
        c = self.config
        set_torch_threads(c.torch_threads)
        self._live = net
        self._frozen = net  # never trained: the monitor's reference
        self._fresh: PINN | None = None  # a new live network, not yet polled
        self._train = copy.deepcopy(net)
        self._gen = torch.Generator().manual_seed(c.seed)
        self._rng = np.random.default_rng(c.seed)
        # Per-weight step counts, so a unit CBP replaces restarts Adam's bias correction (and
        # both arms, with CBP and without, run the same optimiser).
        self._opt = UnitAdam(self._train.parameters(), lr=c.lr)
        self._cbp = (
            ContinualBackprop(
                self._train.hidden_linears, self._opt, c.replacement_rate, c.maturity, c.decay,
                generator=torch.Generator().manual_seed(c.seed + 1),
            )
            if c.cbp
            else None
        )  # fmt: skip
        self._k = c.target_window
        self._nu = net.n_inputs_u  # input columns: thrusts, then context
        self._replay = Reservoir(c.replay_capacity, self._rng, self._k, self._nu)
        if replay_seed is not None:
            self._seed_replay(*(np.asarray(a, dtype=float) for a in replay_seed))
        self._recent: deque[tuple[np.ndarray, ...]] = deque(maxlen=self._k)
        self._pending = Windows()
        self._start = self._anchor = self._snapshot()
        self._candidate: _Candidate | None = None
        self._monitor = Monitor(c.gate_block, self._k, c.monitor_blocks, c.monitor_confidence)
        #: Wall time (s) of the work that made the newest network to hand out: the update's,
        #: or 0 for a reset (:class:`~mpc_pinn.learning.emulated.EmulatedLearner` delays the
        #: network by it).
        self.publish_s = 0.0
        self._count = 0  # samples taken (stream index of the next one)
        self._resets = list(c.reset_at_s)
        self._trained_through = -1  # stream index of the last sample trained on
        self.stats: dict[str, Any] = {
            "samples": 0, "refused": 0, "windows": 0, "updates": 0, "proposed": 0,
            "accepted": 0, "rejected": 0, "expired": 0, "fallbacks": 0, "resets": 0,
            "delivered": 0,
            "update_s": deque(maxlen=RECORD_KEPT), "replaced_units": 0, "last_gate": {},
            "collocation_draws": deque(maxlen=RECORD_KEPT),
        }  # fmt: skip
        self._nominal = NominalModel(net.params, net.dt, "plant", net.substeps, 1, jit=False)
        self._pool: CollocationPool | None = None
        self._pool_age = 0  # updates the current pool has served
        self._pool_flown = 0  # flown windows when it was drawn

    # ------------------------------------------------------------------------------------------
    @property
    def net(self) -> PINN:
        """The live network (the last accepted weights)."""
        return self._live

    @property
    def ready(self) -> bool:
        """Whether enough new windows wait for an update."""
        return len(self._pending) >= self.config.batch_samples

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state of one sample from the live network; x (13,), u (nu,)."""
        net = self._live
        nominal = None
        if net.structure is Structure.RESIDUAL:
            # One sample's nominal step is far cheaper through CasADi than through torch.
            nominal = torch.as_tensor(self._nominal.step(x, u[:NU]))
        x_t = torch.as_tensor(x, dtype=torch.float64)
        u_t = torch.as_tensor(u, dtype=torch.float64)
        with torch.inference_mode():
            out = net(x_t, u_t, nominal_next=nominal)
        return out.numpy()

    def add(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> bool:
        """Take one sample without training; False if it was refused as NaN or absurd.

        Samples are taken as consecutive control steps: each completes the window of the last
        ``target_window`` ones. A refused sample
        (:func:`~mpc_pinn.learning.learner.sample_refusal`) breaks the stream: no window spans
        it, and it takes a stream index, so no block of the gate spans it either.
        The first refusal is logged, later ones only counted (:meth:`summary`).
        """
        x, u, x_next = (np.asarray(a, dtype=float) for a in (x, u, x_next))
        reason = sample_refusal(x, u, x_next, self._nu, self.config)
        if reason:
            self.stats["refused"] += 1
            self._count += 1  # the stream index counts it: no block spans the gap
            self._recent.clear()
            if self.stats["refused"] == 1:
                log.warning(
                    "learner refused sample %d: %s (further refusals are only counted)",
                    self.stats["samples"] + 1,
                    reason,
                )
            return False
        self.stats["samples"] += 1
        dt = self._live.dt
        if self._resets and self._count * dt >= self._resets[0]:
            self._resets.pop(0)
            self._reset()
        nominal = (self._nominal.step(x, u[:NU]) - x) / dt
        self._recent.append((x, u, (x_next - x) / dt, nominal, self._count))
        self._count += 1
        if len(self._recent) == self._k:
            xs, us, targets, nominals, index = zip(*self._recent, strict=True)
            p = self._pending
            p.x.append(np.stack(xs))
            p.u.append(np.stack(us))
            p.target.append(np.mean(targets, axis=0))
            p.nominal.append(np.stack(nominals))
            p.first.append(index[0])
            self.stats["windows"] += 1
        return True

    def update(self) -> bool:
        """Test the live and candidate networks on the pending windows, then train on them.

        Returns True if a new network went live (accepted, or the monitor's fallback): it is
        handed out by the next :meth:`poll`, and :attr:`publish_s` is the wall time this update
        took. An update that fails (an exception in training) is counted as
        ``failed_updates``, logged the first time, and undone like a rejection.
        """
        batch, self._pending = self._pending, Windows()
        fresh = self._fresh
        tic = time.perf_counter()
        try:
            self._update(batch)
        except Exception as err:
            self.stats["failed_updates"] = self.stats.get("failed_updates", 0) + 1
            if self.stats["failed_updates"] == 1:
                log.exception("learner update failed (%s); live weights kept, further "
                              "failures are only counted", type(err).__name__)  # fmt: skip
            self._restore(self._anchor)
            self._candidate = None
        self.publish_s = time.perf_counter() - tic
        return self._fresh is not None and self._fresh is not fresh

    def push(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> bool:
        """Offer one sample; once ``batch_samples`` windows wait, update at once."""
        taken = self.add(x, u, x_next)
        if taken and self.ready:
            self.update()
        return taken

    def poll(self) -> PINN | None:
        """The network that last went live, once."""
        fresh, self._fresh = self._fresh, None
        if fresh is not None:
            self.stats["delivered"] += 1
        return fresh

    def plasticity(self, x: np.ndarray, u: np.ndarray) -> dict[str, float]:
        """Plasticity of the live network on a probe batch x (n, 13), u (n, nu).

        Dead-unit fraction (units zero on every probe sample), the effective rank of the last
        hidden layer's features (Roy & Vetterli: exp of the entropy of the normalised singular
        values; at most its width), mean |weight| and units replaced so far.
        """
        net = self._live
        with torch.no_grad():
            _, hidden = net(
                torch.as_tensor(x, dtype=torch.float64),
                torch.as_tensor(u, dtype=torch.float64),
                return_hidden=True,
            )
            weights = torch.cat([lin.weight.abs().flatten() for lin in net.linears])
        return {
            "dead_unit_fraction": dead_unit_fraction(hidden),
            "effective_rank": effective_rank(hidden[-1]),
            "mean_abs_weight": float(weights.mean()),
            "units_replaced": int(self._cbp.replaced_total) if self._cbp else 0,
        }

    def buffers(self) -> dict[str, int]:
        """Sizes of the replay (and its capacity), windows awaiting a batch, the partial window,
        and the update-time record (at most :data:`RECORD_KEPT`).
        """  # noqa: D205
        return {
            "replay": len(self._replay), "replay_capacity": self._replay.capacity,
            "pending_windows": len(self._pending), "recent": len(self._recent),
            "update_times": len(self.stats["update_s"]),
        }  # fmt: skip

    def summary(self) -> dict[str, Any]:
        """Counts and update-time percentiles (s)."""
        t = np.asarray(self.stats["update_s"])
        lists = ("update_s", "last_gate", "collocation_draws")
        return {k: v for k, v in self.stats.items() if k not in lists} | {
            "update_s_p50": float(np.percentile(t, 50)) if t.size else float("nan"),
            "update_s_p99": float(np.percentile(t, 99)) if t.size else float("nan"),
        }

    # ------------------------------------------------------------------------------------------
    def _update(self, batch: Windows) -> None:
        """Test on the batch (gate and monitor), train on it, propose a candidate."""
        c = self.config
        tic = time.perf_counter()
        windows = batch.tensors()
        fell_back = self._test(windows, np.asarray(batch.first))
        self._train_on(windows)
        self._trained_through = batch.first[-1] + self._k - 1
        if not c.gate and not fell_back:  # a fallback flies for at least one batch
            self._go_live(copy.deepcopy(self._train))
            self._anchor = self._snapshot()
            self.stats["accepted"] += 1
        elif c.gate and self._candidate is None:
            self._candidate = _Candidate(
                copy.deepcopy(self._train), self._snapshot(), self._trained_through,
                Trial(c.gate_block, self._k, c.gate_min_blocks, c.gate_max_blocks,
                      c.gate_confidence),
            )  # fmt: skip
            self.stats["proposed"] += 1
        self.stats["update_s"].append(time.perf_counter() - tic)
        if self._cbp is not None:
            self.stats["replaced_units"] = int(self._cbp.replaced_total)

    def _test(self, windows: tuple[torch.Tensor, ...], first: np.ndarray) -> bool:
        """Score fresh windows: candidate against live, live against frozen; act on verdicts.

        Returns True if the monitor fell back to the frozen network.
        """
        c = self.config
        cand = self._candidate
        if cand is None and not c.monitor:
            return False
        scorer = WindowedDerivativeLoss(self._live, windows)
        with torch.no_grad():
            live = scorer(self._live)[0].squeeze(-1).double().numpy()
            if cand is not None:
                later = first > cand.trained_through
                if later.any():
                    ahead = scorer(cand.net)[0].squeeze(-1).double().numpy()
                    cand.trial.add((ahead - live)[later], first[later])
            if c.monitor and self._live is not self._frozen:
                frozen = scorer(self._frozen)[0].squeeze(-1).double().numpy()
                if self._monitor.add(live - frozen, first):
                    self._fall_back()
                    return True
        if cand is None:
            return False
        verdict = cand.trial.verdict()
        if verdict is None:
            return False
        self.stats["last_gate"] = cand.trial.summary() | {"verdict": str(verdict)}
        self._candidate = None
        if verdict is Verdict.ACCEPT:
            self._go_live(cand.net)
            self._anchor = cand.snapshot
            self.stats["accepted"] += 1
        elif verdict is Verdict.REJECT:
            self._restore(self._anchor)
            self.stats["rejected"] += 1
            log.debug("candidate rejected: %s", self.stats["last_gate"])
        else:
            self.stats["expired"] += 1
        return False

    def _go_live(self, net: PINN) -> None:
        # The monitor keeps its window: it judges whatever flew over its last blocks.
        self._live = self._fresh = net

    def _fall_back(self) -> None:
        """The live network predicts worse than the frozen one: fly and train from the latter."""
        self.stats["fallbacks"] += 1
        if self.stats["fallbacks"] == 1:
            log.warning(
                "learner: the live network predicted worse than the frozen one it started "
                "from; falling back to the frozen one (further fallbacks are only counted)"
            )
        self._restart()

    def _reset(self) -> None:
        """Start again from the frozen network (``reset_at_s``), handed out at once."""
        self.stats["resets"] += 1
        self._restart()
        self.publish_s = 0.0

    def _restart(self) -> None:
        """Fly the frozen network and train from it afresh (the replay buffer stays)."""
        self._candidate = None
        self._restore(self._start)
        self._anchor = self._start
        self._go_live(self._frozen)
        self._monitor.reset()

    def _snapshot(self) -> _Snapshot:
        """The training copy's weights, optimiser and CBP state, copied."""
        return _Snapshot(
            {k: v.detach().clone() for k, v in self._train.state_dict().items()},
            self._opt.snapshot(),
            self._cbp.snapshot() if self._cbp is not None else None,
        )

    def _restore(self, snap: _Snapshot) -> None:
        """Return the training copy to ``snap`` (copied in: ``snap`` stays valid)."""
        self._train.load_state_dict(snap.weights)
        self._opt.restore(snap.optimizer)
        if self._cbp is not None and snap.cbp is not None:
            self._cbp.restore(snap.cbp)

    def _train_on(self, windows: tuple[torch.Tensor, ...]) -> None:
        """``iterations`` steps on [new windows; replay windows; collocation points].

        Everything that does not depend on the weights (the replay indices, the collocation
        points, the f̂ draws, hence the targets) is drawn for all steps at once.
        """
        c = self.config
        net, opt, gen = self._train, self._opt, self._gen
        xb, ub, tgt_b, nom_b = windows
        steps, nb = c.iterations, xb.shape[0]
        nr = min(c.replay_per_iteration, len(self._replay))
        nc = c.collocation_per_iteration if c.physics_weight > 0 else 0
        # Per part, (steps, items, ...); the new batch is in every step.
        xs, us, tg, nm = ([t.expand(steps, *t.shape)] for t in (xb, ub, tgt_b, nom_b))
        if nr:
            idx = torch.randint(0, len(self._replay), (steps, nr), generator=gen)
            xs.append(self._replay.x[idx])
            us.append(self._replay.u[idx])
            tg.append(self._replay.target[idx])
            nm.append(self._replay.nominal[idx])
        windows_all = tuple(torch.cat(v, dim=1) for v in (xs, us, tg, nm))
        points = None
        if nc:
            pool = self._collocation_pool(xb[:, 0], ub[:, 0])
            xc, uc, fc = pool.sample(steps * nc, gen)
            target_c = physics_targets(net, fc, c.disturbance, gen)
            points = tuple(t.view(steps, nc, -1) for t in (xc, uc, target_c, fc))
        weights = torch.cat((
            torch.ones(nb + nr, 1, dtype=torch.float64),
            torch.full((nc, 1), c.physics_weight, dtype=torch.float64),
        ))  # fmt: skip
        weights = (weights / weights.sum()).to(torch.float32)
        batches = WindowedDerivativeLoss(net, windows_all, points)
        for i in range(steps):
            per_item, hidden = batches(net, i)
            loss = (weights * per_item).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if self._cbp is not None:
                self._cbp.step([h.detach() for h in hidden])
        self._replay.extend(xb, ub, tgt_b, nom_b)
        self.stats["updates"] += 1

    def _collocation_pool(self, xb: torch.Tensor, ub: torch.Tensor) -> CollocationPool:
        """The physics loss's points, redrawn every ``collocation_refresh`` updates.

        They are also redrawn whenever the flown data they are anchored on has doubled, so the
        first pools (anchored on the first few samples) do not stay for long. 80% are flown
        states (the batch and the reservoir) perturbed, the rest uniform over the envelope;
        their nominal derivatives are computed once per pool.
        """
        c = self.config
        flown = self._replay.seen + xb.shape[0]
        if (
            self._pool is None
            or self._pool_age >= c.collocation_refresh
            or flown >= 2 * self._pool_flown
        ):
            anchors = (
                torch.cat((xb, self._replay.x[:, 0])),
                torch.cat((ub, self._replay.u[:, 0])),
            )
            n_pool = max(10 * c.collocation_per_iteration, 500)
            points = sample_collocation(
                n_pool, self._gen, Envelope(), self._train.params, anchors, 0.8
            )
            self._pool = CollocationPool(self._train, *points)
            self.stats["collocation_draws"].append(self.stats["updates"] + 1)
            self._pool_age, self._pool_flown = 0, flown
        self._pool_age += 1
        return self._pool

    def _seed_replay(self, x: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
        """Offer a contiguous stream of samples to the reservoir as windows."""
        k, n = self._k, len(x)
        if u.ndim != 2 or u.shape[1] != self._nu:
            raise ConfigError(
                f"replay_seed inputs must be (n, {self._nu}) (thrusts, then the network's "
                f"context), got {u.shape}"
            )
        if n < k:
            return
        xt, ut, yt = (torch.as_tensor(a, dtype=torch.float64) for a in (x, u, y))
        with torch.no_grad():
            nominal = self._train.nominal_derivative(xt, ut)
        target = (yt - xt) / self._train.dt
        starts = torch.arange(n - k + 1)[:, None] + torch.arange(k)
        self._replay.extend(xt[starts], ut[starts], target[starts].mean(dim=1), nominal[starts])
