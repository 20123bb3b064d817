"""The argument parser of ``mpc-pinn``: its subcommands, their options and defaults."""

from __future__ import annotations

import argparse

from mpc_pinn.cli import commands
from mpc_pinn.experiments.defaults import (
    BENCH_CONTROLLERS,
    BENCH_DURATION_S,
    BENCH_SCENARIO,
    CADENCE_WORKERS,
    COMPARE_SCENARIOS,
    ESTIMATE_ONLINE_S,
    LAGCHECK_DURATION_S,
    LAGCHECK_FACTORS,
    LAGCHECK_PLANT_TAUS_S,
    LAGCHECK_SCENARIOS,
    MODELCHECK_SAMPLES,
    OFFLINE_FLIGHT_S,
    SOAK_CONTROLLER,
    SOAK_MINUTES,
    SOAK_SCENARIO,
    STUDY_SCENARIOS,
    TUNING_SCENARIOS,
    TUNING_SEEDS,
)
from mpc_pinn.experiments.registry import CONTROLLERS
from mpc_pinn.world.catalog import shipped_scenarios

# ---------------------------------------------------------------------------------------------
# Parser
# ---------------------------------------------------------------------------------------------


def _common() -> argparse.ArgumentParser:
    """-v / -q, accepted before or after the subcommand."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                        help="log debug messages")  # fmt: skip
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress output (notes, warnings and results only)")  # fmt: skip
    return common


def _add_set(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set", action="append", metavar="KEY=VALUE",
        help="controller setting, repeatable (e.g. mpc.horizon=30, learner.lr=5e-4, "
        "learner.mode=process, observer.gain=0.5); applied to every controller that has it",
    )  # fmt: skip


def _add_realtime(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--realtime", action="store_true",
        help="emulate a real-time controller: each QP capped at 10 ms of wall time, learner "
        "latency from measured update times (the digits then depend on the machine's load; "
        "default: deadlines in simulated terms, the same digits anywhere)",
    )  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mpc-pinn``."""
    parser = argparse.ArgumentParser(
        prog="mpc-pinn",
        description="Fly a simulated Crazyflie 2.0 through wind with PID, MPC and "
        "learned-model MPC controllers.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress output (notes, warnings and results only)")  # fmt: skip
    # The subcommands take the same flags, their defaults suppressed so that a flag given
    # before the subcommand is not reset by it (their own parser objects: argparse shares
    # action objects between parents and children).
    common = _common()
    sub = parser.add_subparsers(dest="command", required=True)
    names = ", ".join(CONTROLLERS)
    known = ", ".join(shipped_scenarios())
    tuning_seeds = ",".join(map(str, TUNING_SEEDS))

    cmp_ = sub.add_parser("compare", parents=[common],
                          help="every controller on the wind scenarios, ideal and realistic "
                          "(the main job)")  # fmt: skip
    _add_realtime(cmp_)
    cmp_.add_argument("scenarios", nargs="*", help="scenario files or names (default: "
                      f"{', '.join(COMPARE_SCENARIOS)}); shipped: {known}")  # fmt: skip
    cmp_.add_argument("--seeds", help="fly each scenario with these seeds, e.g. 0-9 or 0,3,5, "
                      "and report mean ± sd (default: each scenario's own seed)")  # fmt: skip
    cmp_.add_argument("--controllers", help=f"comma-separated (default: all of {names})")
    cmp_.add_argument("--out", help="output folder (default: a fresh runs/compare-TIMESTAMP)")
    cmp_.add_argument("--duration", type=float, help="override each scenario's duration, s")
    cmp_.add_argument("--workers", type=int, help="worker processes flying the runs in "
                      "parallel (default: one per core; 0: one after another here)")  # fmt: skip
    cmp_.add_argument("--scheduler", help="address of a running Dask scheduler whose "
                      "workers share the output folder's filesystem (they write the logs); "
                      "default: a local cluster")  # fmt: skip
    _add_set(cmp_)
    cmp_.set_defaults(func=commands.compare_command)

    for name, func, text in (
        ("cadence", commands.cadence_command, "pinn-online's learning cadence against the wind"),
        ("ablation", commands.ablation_command, "the PINN-MPCs' and the observer's design choices"),
    ):
        study = sub.add_parser(name, parents=[common], help=f"{text}, over tuning seeds")
        if name != "cadence":  # cadence always emulates real time: latency is what it weighs
            _add_realtime(study)
        study.add_argument("scenarios", nargs="*",
                           help=f"default: {' and '.join(STUDY_SCENARIOS)}")  # fmt: skip
        study.add_argument("--out", help=f"output folder (default: a fresh runs/{name}-TIMESTAMP)")
        study.add_argument("--duration", type=float, help="override each scenario's duration, s")
        study.add_argument("--seeds", help="comma-separated scenario seeds (default: "
                           f"{tuning_seeds})")  # fmt: skip
        study.add_argument(
            "--workers",
            type=int,
            default=CADENCE_WORKERS if name == "cadence" else None,
            help="worker processes flying the runs ("
            + (
                "default: 0, one after another here, as the runs' update times are measured"
                if name == "cadence"
                else "default: one per core; 0: one after another here"
            )
            + ")",
        )
        study.set_defaults(func=func)

    sw = sub.add_parser("sweep", parents=[common],
                        help="scenarios x controllers x seeds x setting values on Dask, with "
                        "confidence intervals and paired differences")  # fmt: skip
    _add_realtime(sw)
    sw.add_argument("scenarios", nargs="*", help="scenario files or names, or a suite (stress: "
                    f"its scenarios; default: {', '.join(COMPARE_SCENARIOS)})")  # fmt: skip
    sw.add_argument("--seeds", help="seeds: a-b, a,b,c or both (default: 0-9)")
    sw.add_argument("--controllers", help=f"comma-separated (default: all of {names})")
    sw.add_argument("--set", action="append", metavar="KEY=V1,V2",
                    help="controller setting, repeatable: one value is fixed, several are "
                    "swept (e.g. observer.gain=0.1,0.5,0.9); applied to every controller "
                    "that has the key")  # fmt: skip
    sw.add_argument("--duration", type=float, help="override each scenario's duration, s")
    sw.add_argument("--out", help="sweep folder (default: a fresh runs/sweep-TIMESTAMP)")
    sw.add_argument("--resume", action="store_true",
                    help="finish the sweep in --out: run only the tasks without a row")  # fmt: skip
    sw.add_argument("--retry-errors", action="store_true",
                    help="with --resume, also rerun the runs that failed")  # fmt: skip
    sw.add_argument("--scheduler", help="address of a running Dask scheduler (default: a "
                    "local cluster, one single-threaded worker per core)")  # fmt: skip
    sw.add_argument("--workers", type=int, help="worker processes of the local cluster "
                    "(default: one per core; 0: run in this process, without Dask)")  # fmt: skip
    sw.add_argument(
        "--save-logs",
        action="store_true",
        help="keep every run's log in "
        "OUT/logs (the workers write them: with --scheduler, on their disk)",
    )
    sw.add_argument("--baseline", default="nominal", help="paired differences against this "
                    "variant: a controller, or with swept keys e.g. 'dob observer.gain=0.5' "
                    "(default: nominal)")  # fmt: skip
    sw.add_argument("--also", help="further baselines, comma-separated (e.g. dob)")
    sw.set_defaults(func=commands.sweep_command)

    rep = sub.add_parser("report", parents=[common],
                         help="the table, report.md and plots of a sweep folder, from its "
                         "results alone")  # fmt: skip
    rep.add_argument("folder", help="a sweep's --out folder")
    rep.add_argument("--baseline", default="nominal", help="paired against (default: nominal)")
    rep.add_argument("--also", help="further baselines, comma-separated (e.g. dob)")
    rep.set_defaults(func=commands.report_command)

    res = sub.add_parser("results", parents=[common],
                         help="results pages: one Markdown page and CSV per sweep, stamped with "
                         "its provenance (remade from the CSV alone)")  # fmt: skip
    res.add_argument("sources", nargs="+", metavar="SOURCE",
                     help="a sweep's --out folder, or a page's NAME.csv")  # fmt: skip
    res.add_argument("--out", required=True, help="folder of the pages (e.g. docs/results)")
    res.add_argument("--baseline", default="nominal", help="paired against (default: nominal)")
    res.add_argument("--also", help="further baselines, comma-separated (e.g. dob)")
    res.add_argument("--name", help="the page's name, with one source (default: the folder's "
                     "name or the CSV's stem)")  # fmt: skip
    res.set_defaults(func=commands.results_command)

    st = sub.add_parser("stress-report", parents=[common],
                        help="where each controller breaks: a stress sweep's cells, learners "
                        "against their frozen counterparts, the best learning controller "
                        "against the best without one, faults, and each scenario against the "
                        "one it was made from")  # fmt: skip
    st.add_argument("folder", help="the stress sweep's --out folder")
    st.add_argument("--reference", help="a sweep of the scenarios the stress ones were made from "
                    "(e.g. the 20-seed realistic sweep)")  # fmt: skip
    st.add_argument("--out", required=True, help="the page, a .md file (e.g. docs/results/"
                    "stress.md)")  # fmt: skip
    st.set_defaults(func=commands.stress_report_command)

    tune = sub.add_parser("tune-observers", parents=[common],
                          help="dob's observer gain and offset-free's disturbance walk, "
                          "over tuning seeds, on the realistic and ideal wind scenarios",
                          )  # fmt: skip
    _add_realtime(tune)
    tune.add_argument("scenarios", nargs="*",
                      help=f"default: {', '.join(TUNING_SCENARIOS)}")  # fmt: skip
    tune.add_argument("--out", help="output folder (default: a fresh runs/tune-observers-…)")
    tune.add_argument("--duration", type=float, help="override each scenario's duration, s")
    tune.add_argument("--seeds", help=f"comma-separated scenario seeds (default: {tuning_seeds})")
    tune.add_argument("--workers", type=int, help="worker processes flying the runs (default: "
                      "one per core; 0: one after another here)")  # fmt: skip
    tune.set_defaults(func=commands.tune_observers_command)

    fly = sub.add_parser("fly", parents=[common], help="fly one scenario with one controller")
    _add_realtime(fly)
    fly.add_argument("scenario", nargs="?", default="square_wind",
                     help=f"scenario TOML file, or a shipped name ({known}); "
                     "default square_wind")  # fmt: skip
    fly.add_argument("--controller", default="pid", choices=list(CONTROLLERS))
    fly.add_argument("--out", help="output folder (default: a fresh runs/SCENARIO_CONTROLLER-"
                     "TIMESTAMP)")  # fmt: skip
    fly.add_argument("--duration", type=float, help="override the scenario's duration, s")
    fly.add_argument("--seed", type=int, help="override the scenario's seed")
    fly.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    _add_set(fly)
    fly.set_defaults(func=commands.fly_command)

    soak = sub.add_parser("soak", parents=[common],
                          help="a long flight with learning on, minute by minute: step and "
                          "update times, memory, buffers")  # fmt: skip
    _add_realtime(soak)
    soak.add_argument("scenario", nargs="?", default=SOAK_SCENARIO,
                      help="scenario file or name (default: %(default)s)")  # fmt: skip
    soak.add_argument("--minutes", type=float, default=SOAK_MINUTES,
                      help="flight length (default: %(default)g)")  # fmt: skip
    soak.add_argument("--controller", default=SOAK_CONTROLLER, help="default: %(default)s")
    soak.add_argument("--seed", type=int, help="the scenario's seed (default: its own)")
    soak.add_argument("--out", help="output folder (default: a fresh runs/soak-TIMESTAMP)")
    _add_set(soak)
    soak.set_defaults(func=commands.soak_command)
    bench = sub.add_parser("bench", parents=[common],
                           help="time the controllers' steps in closed loop, and the QP and "
                           "linearisation back-ends")  # fmt: skip
    _add_realtime(bench)
    bench.add_argument("--out", help="output folder (default: a fresh runs/bench-TIMESTAMP)")
    bench.add_argument("--scenario", default=BENCH_SCENARIO, help="default: %(default)s")
    bench.add_argument("--duration", type=float, default=BENCH_DURATION_S,
                       help="seconds flown per controller (default: %(default)g)")  # fmt: skip
    bench.add_argument("--controllers", default=",".join(BENCH_CONTROLLERS),
                       help="comma-separated (default: %(default)s)")  # fmt: skip
    bench.add_argument("--motor-tau-ms", type=float, metavar="MS",
                       help="also fly every controller with a plant motor lag of MS ms that it "
                       "is told (MPCs with motor states): rows '+motors'")  # fmt: skip
    _add_set(bench)
    bench.set_defaults(func=commands.bench_command)

    lag = sub.add_parser("lagcheck", parents=[common],
                         help="every controller against plant motor lags, told the constant "
                         "right and 30%% off")  # fmt: skip
    lag.add_argument("scenarios", nargs="*",
                     help=f"default: {' and '.join(LAGCHECK_SCENARIOS)}")  # fmt: skip
    lag.add_argument("--controllers", help=f"comma-separated (default: all of {names})")
    taus_ms = ",".join(f"{1e3 * t:g}" for t in LAGCHECK_PLANT_TAUS_S)
    lag.add_argument("--plant-tau-ms", default=taus_ms, metavar="MS,...",
                     help=f"plant motor time constants, ms (default: {taus_ms})")  # fmt: skip
    factors = ",".join(f"{f:g}" for f in LAGCHECK_FACTORS)
    lag.add_argument("--factors", default=factors, metavar="F,...",
                     help="factors on the plant's constant that the controllers are told "
                     f"(default: {factors})")  # fmt: skip
    lag.add_argument("--duration", type=float, default=LAGCHECK_DURATION_S,
                     help="seconds per flight (default: %(default)g)")  # fmt: skip
    lag.add_argument("--out", help="output folder (default: a fresh runs/lagcheck-TIMESTAMP)")
    _add_set(lag)
    lag.set_defaults(func=commands.lagcheck_command)

    train = sub.add_parser("train", parents=[common],
                           help="train the PINN offline from physics and flown data")  # fmt: skip
    train.add_argument("--out", help="output folder (default: a fresh runs/train-TIMESTAMP)")
    train.add_argument("--structure", choices=["full", "residual", "both"], default="both")
    train.add_argument("--max-iterations", type=int, default=100_000)
    train.add_argument("--flight-s", type=float, default=OFFLINE_FLIGHT_S,
                       help="length of each of the four data flights, s (default: "
                       "%(default)g)")  # fmt: skip
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--activation", choices=["relu", "silu", "tanh"], default="relu",
                       help="hidden activation (relu: the MPC's exact-Jacobian fast path; silu, "
                       "tanh: smooth, linearised with torch.func)")  # fmt: skip
    train.set_defaults(func=commands.train_command)

    est = sub.add_parser("estimate", parents=[common],
                         help="the paper's estimation experiments, and more")  # fmt: skip
    est.add_argument("--out", help="output folder (default: a fresh runs/estimate-TIMESTAMP)")
    est.add_argument("--checkpoint-full", help="full-structure checkpoint (default: shipped)")
    est.add_argument("--checkpoint-residual", help="residual checkpoint (default: shipped)")
    est.add_argument("--online-s", type=float, default=ESTIMATE_ONLINE_S,
                     help="online flight length, s (default: %(default)g)")  # fmt: skip
    est.add_argument("--flight-s", type=float, default=OFFLINE_FLIGHT_S,
                     help="length of each still-air flight, s (default: %(default)g)")  # fmt: skip
    est.add_argument("--seed", type=int, default=0)
    est.set_defaults(func=commands.estimate_command)

    check = sub.add_parser("modelcheck", parents=[common],
                           help="one plant step against the model's discrete steps")  # fmt: skip
    check.add_argument("--samples", type=int, default=MODELCHECK_SAMPLES,
                       help="random brisk states (default: %(default)s)")  # fmt: skip
    check.add_argument("--seed", type=int, default=0)
    check.set_defaults(func=commands.modelcheck_command)

    from mpc_pinn.experiments import defaults as cd
    from mpc_pinn.experiments.arms import LOOP_ARMS, STREAM_ARMS

    cont = sub.add_parser("continual", parents=[common],
                          help="continual backprop against Adam, a frozen model and resets: "
                          "closed loop and a long stream, per minute")  # fmt: skip
    cont.add_argument("scenario", nargs="?", default=cd.CONTINUAL_SCENARIO,
                      help="scenario file or name (default: %(default)s)")  # fmt: skip
    cont.add_argument("--seeds", help="closed-loop (and stream) seeds: a-b, a,b,c (default: "
                      f"{commands.seed_text(cd.CONTINUAL_SEEDS)}; tune on others, e.g. "
                      f"{commands.seed_text(cd.TUNING_SEEDS)})")  # fmt: skip
    cont.add_argument("--stream-seeds", help="the stream's seeds, if not --seeds")
    cont.add_argument("--arms", help="closed-loop arms, comma-separated (default: all of "
                      f"{', '.join(LOOP_ARMS)})")  # fmt: skip
    cont.add_argument("--stream-arms", help="stream arms, comma-separated (default: all "
                      f"of {', '.join(STREAM_ARMS)})")  # fmt: skip
    cont.add_argument("--no-loop", action="store_true", help="skip the closed loop")
    cont.add_argument("--no-stream", action="store_true", help="skip the stream")
    cont.add_argument("--duration", type=float, help="flight duration (closed loop, and "
                      "each flight of the stream), s")  # fmt: skip
    cont.add_argument("--stream-min", type=float, default=cd.STREAM_MIN,
                      help="stream length, minutes (default %(default)g)")  # fmt: skip
    cont.add_argument("--minute-s", type=float, default=cd.MINUTE_S,
                      help="length of a minute of the tables, s (default %(default)g)")  # fmt: skip
    cont.add_argument("--last-minutes", type=int, default=cd.LAST_MINUTES,
                      help="minutes at the end the comparisons are over (default "
                      "%(default)s)")  # fmt: skip
    cont.add_argument("--probe-every-s", type=float, default=cd.PROBE_EVERY_S,
                      help="stream time between plasticity probes, s (default %(default)g; 0: "
                      "none)")  # fmt: skip
    cont.add_argument("--stream-controller", default=cd.STREAM_CONTROLLER,
                      help="non-learning controller flying the stream (default: "
                      "%(default)s)")  # fmt: skip
    cont.add_argument("--set", action="append", metavar="KEY=V1,V2",
                      help="setting, repeatable: one value is fixed, several are swept (e.g. "
                      "learner.replacement_rate=1e-5,1e-4,1e-3); applied to every arm that has "
                      "the key (the stream takes learner.* only)")  # fmt: skip
    cont.add_argument("--workers", type=int, help="worker processes of the local Dask "
                      "cluster (default: one per core; 0: one after another here, without "
                      "Dask)")  # fmt: skip
    cont.add_argument("--scheduler", help="address of a running Dask scheduler (default: a "
                      "local cluster); its workers must see --out")  # fmt: skip
    cont.add_argument("--out", help="output folder (default: a fresh runs/continual-TIMESTAMP)")
    cont.add_argument("--resume", action="store_true",
                      help="finish an interrupted study in --out")  # fmt: skip
    cont.set_defaults(func=commands.continual_command)
    return parser
