"""Offset-free MPC: the nominal MPC with the disturbance as augmented Kalman-filter states.

The textbook answer (Pannocchia & Rawlings 2003; Maeder, Borrelli & Morari 2009) to model error
and unmeasured disturbances: augment the estimator's model with a disturbance d that follows a
random walk, estimate it jointly with the state from the measurements, and let the MPC predict
with the estimated d held over the horizon. Here d is an acceleration (m/s², world frame)
added to the velocity dynamics, exactly where ``dob``'s observer puts its estimate, so the two
differ only in how d is estimated: ``dob`` low-passes one-step velocity residuals with a fixed
gain; this controller's Kalman filter weighs them by the sensor noise and the random walk's
variance (:attr:`OffsetFreeConfig.disturbance_walk`, tuned on tuning seeds), and needs no
velocity measurement.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from mpc_pinn.control.estimator import Estimator, EstimatorConfig
from mpc_pinn.control.mpc import MPCController, MPCSettings
from mpc_pinn.errors import ConfigError, MpcPinnError

#: Random-walk intensity of the disturbance states, m/s² per √s, for the ideal wind scenarios
#: (``mpc-pinn tune-observers`` on tuning seeds: within 0.01 cm of the best, 16, at the top of
#: its grid; the realistic scenarios set their own, 2; README).
DEFAULT_DISTURBANCE_WALK = 8.0


@dataclass(frozen=True)
class OffsetFreeConfig:
    """The disturbance model of the offset-free MPC's Kalman filter.

    Attributes:
        disturbance_walk: Standard deviation of the disturbance's random walk, m/s² per √s:
            how fast the filter lets the estimated acceleration move.
    """

    disturbance_walk: float = DEFAULT_DISTURBANCE_WALK

    def __post_init__(self) -> None:
        if not (math.isfinite(self.disturbance_walk) and self.disturbance_walk > 0):
            raise ConfigError(
                "OffsetFreeConfig.disturbance_walk must be finite and > 0 (m/s² per √s), got "
                f"{self.disturbance_walk!r}"
            )


@dataclass(frozen=True)
class OffsetFreeSettings(MPCSettings):
    """Settings of ``offset-free``: the MPC's and the disturbance model's.

    Attributes:
        offset_free: The disturbance states of the Kalman filter.
    """

    offset_free: OffsetFreeConfig = field(default_factory=OffsetFreeConfig)


class OffsetFreeController(MPCController):
    """The nominal MPC with Kalman-filter disturbance states (registry name ``offset-free``).

    It flies with its own estimator: the scenario's Kalman filter (a Kalman filter on the same
    measurements where the scenario's estimator is ``perfect``), augmented with the disturbance
    states. The MPC holds the filter's d̂ over the horizon.
    """

    name: ClassVar[str] = "offset-free"
    Settings: ClassVar[type] = OffsetFreeSettings

    def estimator_config(self, config: EstimatorConfig) -> EstimatorConfig:
        """The scenario's estimator as a Kalman filter with disturbance states."""
        return dataclasses.replace(
            config,
            kind="kalman",
            disturbance=True,
            disturbance_walk=self.settings.offset_free.disturbance_walk,
        )

    def attach_estimator(self, estimator: Estimator) -> None:
        """Keep the filter whose d̂ the MPC predicts with."""
        if self.settings.estimator_model:
            raise ConfigError(
                f"controller {self.name!r}: estimator_model must be false (its filter holds the "
                "disturbance as a state already)"
            )
        if not getattr(estimator, "config", None) or not estimator.config.disturbance:
            raise MpcPinnError(
                f"controller {self.name!r} needs an estimator with disturbance states, got "
                f"{type(estimator).__name__}"
            )
        self._estimator = estimator

    def disturbance(self) -> np.ndarray:
        """The filter's disturbance estimate d̂, m/s² (zero before a filter is attached)."""
        estimator = getattr(self, "_estimator", None)
        if estimator is None:
            return np.zeros(3)
        d = estimator.disturbance
        return np.zeros(3) if d is None else d
