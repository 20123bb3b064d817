"""The defaults of the package's studies, in one place (the command line reads them too).

Light on purpose: the command line imports this module to write its help, so it imports
nothing heavy (no torch, PyBullet, CasADi or matplotlib).
"""

from __future__ import annotations

from mpc_pinn.experiments.registry import CONTROLLERS

#: What ``compare`` and ``sweep`` fly when no scenario is named: the ideal and the realistic
#: world, square and lemniscate.
COMPARE_SCENARIOS = ("square_wind", "lemniscate_wind", "square_real", "lemniscate_real")
#: What the tuning studies (``cadence``, ``ablation``, ``tune-observers``) fly by default.
STUDY_SCENARIOS = ("square_wind", "lemniscate_wind")
#: The controllers ``compare`` and ``sweep`` fly when none are named: every registered one.
ALL_CONTROLLERS = tuple(CONTROLLERS)
#: The controller ``fly`` flies when none is named.
FLY_CONTROLLER = "pid"
#: Seeds the design choices are made on: not the shipped scenarios' seed 0 that ``compare``
#: reports, nor the sweeps' reported seeds, so reported runs are not the ones tuned on.
TUNING_SEEDS = (1, 2, 3)
#: The seeds a sweep flies when none are named.
SWEEP_SEEDS = tuple(range(10))

# The continual-learning study (``continual``; its arms are in experiments/arms.py).
#: The scenario it flies when none is named: regime changes every minute or so.
CONTINUAL_SCENARIO = "endurance"
#: Its reported seeds (tune on others, e.g. :data:`TUNING_SEEDS`).
CONTINUAL_SEEDS = (10, 11, 12)
#: Length of a "minute" of its per-minute tables, s (a test may use shorter ones).
MINUTE_S = 60.0
#: Minutes at the end of a flight or stream that the last-minute comparisons are over.
LAST_MINUTES = 1
#: Length of the stream, in minutes of :data:`MINUTE_S`.
STREAM_MIN = 30.0
#: Stream time between two plasticity probes, s; each probe uses the samples of this last span.
PROBE_EVERY_S = 10.0
#: Non-learning controller that flies the stream's data.
STREAM_CONTROLLER = "dob"
