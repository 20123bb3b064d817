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
