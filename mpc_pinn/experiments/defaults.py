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
#: Scenarios the observers are tuned on (``tune-observers``): the realistic suite, and the
#: ideal one beside it.
TUNING_SCENARIOS = ("square_real", "lemniscate_real", "square_wind", "lemniscate_wind")
#: Worker processes of the cadence study: none, the runs fly one after another in this process
#: (its update times are measured, and a neighbouring run would slow them).
CADENCE_WORKERS = 0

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

# Motor-lag robustness (``lagcheck``, experiments/lagcheck.py).
#: Plant motor time constants of its grid, s (0 and the range of published Crazyflie values).
LAGCHECK_PLANT_TAUS_S: tuple[float, ...] = (0.0, 0.03, 0.05, 0.08)
#: Factors on the plant's constant that the controller is told: right, and 30% off either way.
LAGCHECK_FACTORS: tuple[float, ...] = (1.0, 0.7, 1.3)
#: Its scenarios (still air: the lag alone).
LAGCHECK_SCENARIOS: tuple[str, ...] = ("square_calm", "lemniscate_calm")
#: Flight length of each of its runs, s.
LAGCHECK_DURATION_S = 20.0

# Step-time benchmarks (``bench``, experiments/bench.py).
#: The controllers it times.
BENCH_CONTROLLERS = ("pid", "nominal", "dob", "oracle", "pinn-offline", "pinn-online")
#: The scenario it flies, and for how long, s (576 control steps).
BENCH_SCENARIO = "lemniscate_wind"
BENCH_DURATION_S = 12.0

# The long flight with learning on (``soak``, experiments/soak.py).
#: The scenario it flies (regime changes every minute or so), its controller, and minutes.
SOAK_SCENARIO = "endurance"
SOAK_CONTROLLER = "pinn-online-dob"
SOAK_MINUTES = 10.0

# The offline data, the paper's estimation experiments (``train``, ``estimate``) and the
# plant-model check (``modelcheck``).
#: Length of each still-air flight on the paper's four trajectories, s (the offline training
#: data, and ``estimate``'s test and replay data).
OFFLINE_FLIGHT_S = 20.0
#: Length of each of ``estimate``'s online flights, s.
ESTIMATE_ONLINE_S = 48.0
#: Random brisk states ``modelcheck`` steps the plant and the model from.
MODELCHECK_SAMPLES = 200
