"""The ``mpc-pinn`` command line: argument parsing and printing; the work is in ``experiments``.

Importing this module loads neither torch nor PyBullet (``mpc-pinn --help`` stays fast): each
command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from mpc_pinn.errors import ConfigError, Interrupted, MpcPinnError
from mpc_pinn.experiments.defaults import (
    ALL_CONTROLLERS,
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
    SWEEP_SEEDS,
    TUNING_SCENARIOS,
    TUNING_SEEDS,
)
from mpc_pinn.experiments.registry import CONTROLLERS
from mpc_pinn.world.catalog import shipped_scenarios

# ---------------------------------------------------------------------------------------------
# Shared pieces
# ---------------------------------------------------------------------------------------------


def _say(args: argparse.Namespace) -> Callable[[str], None]:
    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    return say


def _note(msg: str) -> None:
    """What the command line changed in a scenario: said even with ``-q``."""
    print(f"note: {msg}", file=sys.stderr, flush=True)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from mpc_pinn.tables import parse_assignment

    return dict(parse_assignment(text) for text in (getattr(args, "set", None) or []))


def _scenario(
    name: str, duration_s: float | None = None, seed: int | None = None, realtime: bool = False
) -> tuple[Any, list[str]]:
    """The scenario as the command line flies it, its changes' errors naming the options."""
    from mpc_pinn.experiments.fly import scenario_for
    from mpc_pinn.world.scenario import load_scenario

    scenario = load_scenario(name)
    try:
        return scenario_for(scenario, duration_s=duration_s, seed=seed, realtime=realtime or None)
    except ConfigError as err:
        option = "--duration" if "duration" in str(err) else "--seed"
        raise ConfigError(f"{option}: {err}") from None


#: The most seeds ``--seeds`` may name: a range is listed seed by seed, and "0-99999999999" (a
#: typo) would fill the memory before anything could refuse it.
MAX_SEEDS = 10_000


def _seeds(
    text: str | None, default: tuple[int | None, ...], option: str = "--seeds"
) -> tuple[int | None, ...]:
    if text is None:  # not given; an empty text is a mistake, refused below
        return default
    seeds: list[int] = []
    for part in text.split(","):
        first, dash, last = part.partition("-")
        try:
            lo, hi = (int(first), int(last)) if dash else (int(part), int(part))
        except ValueError:
            raise ConfigError(
                f"{option} takes comma-separated integers or ranges (0-9), got {text!r}"
            ) from None
        if lo > hi:
            raise ConfigError(f"{option} range {part!r} runs backwards")
        if len(seeds) + hi - lo + 1 > MAX_SEEDS:
            raise ConfigError(f"{option} names more than {MAX_SEEDS} seeds: {text!r}")
        seeds += range(lo, hi + 1)
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"{option} must name seeds >= 0, got {text!r}")
    if len(set(seeds)) < len(seeds):
        raise ConfigError(f"{option} names a seed twice: {text!r}")
    return tuple(seeds)


def _names(text: str | None, default: Sequence[str] | None, option: str) -> list[str] | None:
    """Comma-separated names (``--controllers``, ``--arms``), or ``default`` when not given.

    An empty text or an empty name (``pid,,dob``) is refused, not read as the default, and so
    is a name given twice (``pid,pid`` would fly every run of it twice).
    """
    if text is None:
        return None if default is None else list(default)
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise ConfigError(f"{option} takes comma-separated names, got {text!r}")
    twice = next((n for n in names if names.count(n) > 1), None)
    if twice is not None:
        raise ConfigError(f"{option} names {twice!r} twice: {text!r}")
    return names


def _seed_text(seeds: tuple[int | None, ...]) -> str:
    return ", ".join(map(str, seeds))


def _progress_bar(total: int, desc: str, quiet: bool, **kwargs: Any) -> Any:
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, dynamic_ncols=True, **kwargs)


# ---------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------


def _fly(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.fly import fly, save_flight, settings_for
    from mpc_pinn.experiments.output import output_dir

    scenario, notes = _scenario(args.scenario, args.duration, args.seed, args.realtime)
    for note in notes:
        _note(note)
    overrides = _overrides(args)
    settings = settings_for(args.controller, scenario, overrides, "--set")
    out = output_dir(args.out, f"{scenario.name}_{args.controller}")
    bar = _progress_bar(
        scenario.n_steps, f"{scenario.name}/{args.controller}", args.quiet, unit="step"
    )
    progress = None if bar is None else (lambda k, n, t: bar.update(k - bar.n))
    interrupted: Interrupted | None = None
    try:
        log = fly(scenario, args.controller, settings=settings, progress=progress)
    except Interrupted as err:  # the steps flown are saved as a run would be
        interrupted, log = err, err.partial
    finally:
        if bar is not None:
            bar.close()
    summary = save_flight(log, out, plots=not args.no_plots, overrides=overrides)
    log_path = Path(summary["log_file"])
    status = f"CRASHED ({log.crash_reason})" if log.crashed else "ok"
    if interrupted is not None:
        status = f"INTERRUPTED ({interrupted.signal_name}) at t = {log.sim_time_s:.2f} s"
    print(
        f"{scenario.name} / {args.controller}: {status}; "
        f"position RMSE {100 * summary['pos_rmse_m']:.2f} cm, "
        f"max {100 * summary['pos_max_m']:.2f} cm "
        f"(t >= {scenario.metric_start_s:g} s); {summary['sim_time_s']:.1f} s flown in "
        f"{summary['wall_time_s']:.1f} s (x{summary['realtime_factor']:.1f} real time)"
        + _learner_line(summary)
        + f"\nwrote {out / 'summary.json'}, {log_path.name}"
        + "".join(f", {Path(p).name}" for p in summary["plots"])
    )
    if interrupted is not None:
        return interrupted.exit_status
    return 1 if log.crashed else 0


def _learner_line(summary: dict[str, Any]) -> str:
    if "learner_updates" not in summary:
        return ""
    return (
        f"; learner: {summary['learner_updates']} updates, "
        f"{summary.get('learner_accepted', 0)} accepted, {summary['learner_applied']} applied"
    )


def _compare(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.compare import compare

    scenarios = args.scenarios or list(COMPARE_SCENARIOS)
    seeds = _seeds(args.seeds, ()) or None
    controllers = _names(args.controllers, ALL_CONTROLLERS, "--controllers")
    n_runs = len(scenarios) * len(controllers) * (len(seeds) if seeds else 1)
    bar = _progress_bar(n_runs, "compare", args.quiet, unit="run")

    def progress(done: int, total: int, row: dict[str, Any]) -> None:
        if bar is not None:
            bar.update(done - bar.n)
            bar.set_postfix_str(f"{row['scenario']} / {row['variant']}")

    try:
        result = compare(
            scenarios, controllers, args.out, args.duration, progress, _overrides(args), _note,
            seeds, args.workers, args.scheduler, args.realtime,
        )  # fmt: skip
    except Interrupted as err:
        done, out = err.partial
        print(f"compare: interrupted ({err.signal_name}) after {len(done)} of {n_runs} runs; "
              f"wrote {out / 'summary.json'} (\"interrupted\": true)")  # fmt: skip
        return err.exit_status
    finally:
        if bar is not None:
            bar.close()
    out = result.folder
    print("\n".join(result.table()))
    print(f"wrote {out / 'summary.json'}, {out / 'report.md'} and plots in {out}")
    return 1 if result.crashed else 0


def _cadence(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments import studies
    from mpc_pinn.experiments.output import check_output_dir

    check_output_dir(args.out)  # the folder is made after the flights: a bad one is refused now
    seeds = _seeds(args.seeds, TUNING_SEEDS)
    result = studies.run_cadence(args.scenarios or STUDY_SCENARIOS, seeds, args.duration,
                                 _say(args), _note, args.workers)  # fmt: skip
    print("\n".join(result.table()))
    print(f"wrote {result.write(args.out)}")
    return 0


def _ablation(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments import studies
    from mpc_pinn.experiments.output import check_output_dir

    check_output_dir(args.out)  # the folder is made after the flights: a bad one is refused now
    result = studies.run_ablation(args.scenarios or STUDY_SCENARIOS,
                                  _seeds(args.seeds, TUNING_SEEDS), args.duration, _say(args),
                                  args.realtime, _note, args.workers)  # fmt: skip
    print("\n".join(result.table()))
    print(f"wrote {result.write(args.out)}")
    return 0


def _tune_observers(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments import studies
    from mpc_pinn.experiments.output import check_output_dir

    check_output_dir(args.out)  # the folder is made after the flights: a bad one is refused now
    result = studies.run_tune_observers(args.scenarios or TUNING_SCENARIOS,
                                        _seeds(args.seeds, TUNING_SEEDS), args.duration,
                                        _say(args), args.realtime, _note, args.workers)  # fmt: skip
    print("\n".join(result.table()))
    print(f"wrote {result.write(args.out)}")
    for line in result.verdicts():
        print(line)
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.sweep import parse_sweep_sets, run_sweep

    if args.resume and not args.out:
        raise ConfigError("--resume needs the --out folder of the sweep to finish")
    if args.retry_errors and not args.resume:
        raise ConfigError("--retry-errors reruns the failed runs of a sweep: it needs --resume")
    fixed, swept = parse_sweep_sets(args.set or [])
    scenarios = args.scenarios or COMPARE_SCENARIOS
    for name in scenarios:  # a bad --duration is refused naming the option
        _scenario(name, args.duration)
    also = tuple(_names(args.also, (), "--also") or ())
    bar = _progress_bar(0, "sweep", args.quiet, unit="run")

    def progress(done: int, total: int, row: dict[str, Any]) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)
            bar.set_postfix_str(f"{row['scenario']} / {row['variant']} seed {row['seed']}")

    try:
        result = _flagged(run_sweep, _SWEEP_OPTIONS)(
            scenarios,
            _names(args.controllers, ALL_CONTROLLERS, "--controllers"),
            _seeds(args.seeds, SWEEP_SEEDS),
            args.out,
            fixed=fixed, swept=swept, duration_s=args.duration, realtime=args.realtime,
            save_logs=args.save_logs, workers=args.workers, scheduler=args.scheduler,
            resume=args.resume, retry_errors=args.retry_errors, progress=progress,
            baselines=(args.baseline, *also),
        )  # fmt: skip
    except Interrupted as err:
        import shlex

        from mpc_pinn.experiments.output import write_json

        out, frame = err.partial.folder, err.partial.frame
        finished = 0 if frame is None else len(frame)
        resume = list(args.command)
        resume += [] if args.out else ["--out", str(out)]
        resume += [] if "--resume" in resume else ["--resume"]
        planned = err.partial.planned
        write_json(out / "summary.json", {"interrupted": True, "signal": err.signal_name,
                                          "finished": finished, "planned": planned,
                                          "resume": shlex.join(resume)})  # fmt: skip
        print(
            f"sweep: interrupted ({err.signal_name}) after {finished} of {planned} runs; the "
            "finished "
            f"ones are in {out / 'results'}; to finish: {shlex.join(resume)}"
        )
        return err.exit_status
    finally:
        if bar is not None:
            bar.close()
    out = result.folder
    (out / "summary.json").unlink(missing_ok=True)  # an interrupted start's, now finished
    print("\n".join(result.report(args.baseline, also)))
    print(
        f"wrote {out / 'results'}, {out / 'report.md'} and plots in {out}"
        + (f"; {result.errors} run(s) failed (their errors are in the table)" if result.errors
           else "")
    )  # fmt: skip
    return 1 if result.errors else 0


#: The option that sets each of :func:`~mpc_pinn.experiments.sweep.run_sweep`'s parameters
#: its messages start with.
_SWEEP_OPTIONS = {"workers": "--workers", "resume": "--resume", "out_dir": "--out",
                  "retry_errors": "--retry-errors", "swept": "--set"}  # fmt: skip


def _flagged(func: Callable[..., Any], options: dict[str, str]) -> Callable[..., Any]:
    """``func``, its ConfigErrors that start with a parameter's name prefixed with its option."""

    def call(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except ConfigError as err:
            option = options.get(str(err).split(" ", 1)[0].rstrip(":"))
            if option is None:
                raise
            raise ConfigError(f"{option}: {err}") from None

    return call


def _report(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.sweep_report import report

    lines, path = report(args.folder, args.baseline, tuple(_names(args.also, (), "--also") or ()))
    print("\n".join(lines))
    print(f"wrote {path}")
    return 0


def _results(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.results_pages import write_pages

    also = tuple(_names(args.also, (), "--also") or ())
    for page in write_pages(args.sources, args.out, args.baseline, also, args.name):
        print(f"wrote {page.markdown} and {page.table.name} ({page.runs} of {page.planned} runs)")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.bench import run_bench
    from mpc_pinn.experiments.output import check_output_dir

    _, notes = _scenario(args.scenario, args.duration, realtime=args.realtime)
    for note in notes:
        _note(note)
    controllers = _names(args.controllers, (), "--controllers") or []
    tau_s = None if args.motor_tau_ms is None else 1e-3 * args.motor_tau_ms
    if tau_s is not None and not (math.isfinite(tau_s) and tau_s > 0):  # before any flight
        raise ConfigError(f"--motor-tau-ms must be a finite number > 0, got {args.motor_tau_ms!r}")
    check_output_dir(args.out)  # the folder is made after the flights: a bad one is refused now
    result = run_bench(controllers, args.scenario, args.duration, _overrides(args), tau_s,
                       args.realtime or None, _say(args))  # fmt: skip
    path = result.write(args.out)
    print("\n".join(result.lines()))
    print(f"wrote {path}")
    return 0


def _soak(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.output import check_output_dir
    from mpc_pinn.experiments.soak import run_soak

    if not (args.minutes > 0):
        raise ConfigError(f"--minutes must be > 0, got {args.minutes!r}")
    sc, notes = _scenario(args.scenario, 60.0 * args.minutes, args.seed, args.realtime)
    for note in notes:
        _note(note)
    check_output_dir(args.out)  # the folder is made after the flight: a bad one is refused now
    interrupted: Interrupted | None = None
    try:
        result = run_soak(sc, args.controller, _overrides(args), _say(args))
    except Interrupted as err:  # the minutes flown are written and shown
        interrupted, result = err, err.partial
    path = result.write(args.out)
    print("\n".join(result.lines()))
    print(f"wrote {path}")
    return 0 if interrupted is None else interrupted.exit_status


def _floats(text: str, option: str) -> list[float]:
    """Comma-separated finite numbers >= 0 (``--plant-tau-ms``, ``--factors``)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not values or not all(math.isfinite(v) and v >= 0 for v in values):
        raise ConfigError(f"{option} takes comma-separated finite numbers >= 0, got {text!r}")
    return values


def _lagcheck(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.lagcheck import run_lagcheck
    from mpc_pinn.experiments.output import check_output_dir

    controllers = _names(args.controllers, ALL_CONTROLLERS, "--controllers")
    scenarios = args.scenarios or list(LAGCHECK_SCENARIOS)
    for name in scenarios:  # a bad --duration is refused naming the option
        _scenario(name, args.duration)
    taus_s = [1e-3 * v for v in _floats(args.plant_tau_ms, "--plant-tau-ms")]
    factors = _floats(args.factors, "--factors")
    overrides = _overrides(args)
    check_output_dir(args.out)  # the folder is made after the flights: a bad one is refused now
    result = run_lagcheck(controllers, scenarios, taus_s, factors, args.duration, overrides,
                          _say(args))  # fmt: skip
    print("\n".join(result.lines()))
    print(f"wrote {result.write(args.out)}")
    return 1 if result.crashed else 0


def _train(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.estimate_figures import plot_training
    from mpc_pinn.experiments.flights import offline_flights
    from mpc_pinn.experiments.output import output_dir, write_json
    from mpc_pinn.experiments.provenance import provenance
    from mpc_pinn.learning.checkpoint import save_checkpoint
    from mpc_pinn.learning.learner import set_torch_threads
    from mpc_pinn.learning.training import TrainConfig, train_offline

    set_torch_threads(1)
    structures = ["full", "residual"] if args.structure == "both" else [args.structure]
    configs = {  # built before the folder and the data flights: a bad value is refused first
        structure: TrainConfig(
            structure=structure,
            max_iterations=args.max_iterations,
            seed=args.seed,
            activation=args.activation,
        )
        for structure in structures
    }
    out = output_dir(args.out, "train")
    _say(args)(
        f"flying the offline data: line, circle, square, lemniscate ({args.flight_s:g} s each)"
    )
    data = offline_flights(args.flight_s, args.seed)
    histories = {}
    for structure, config in configs.items():
        bar = _progress_bar(config.max_iterations, f"train {structure}", args.quiet)

        def progress(it: int, n: int, rec: dict[str, float], bar: Any = bar) -> None:
            if bar is not None:
                bar.update(it - bar.n)
                bar.set_postfix(
                    held_out_vmax=f"{1e3 * rec['val_vel_max_err_mps']:.2f} mm/s",
                    lr=f"{rec['lr']:.0e}",
                )

        try:
            net, info = train_offline(data, config, progress=progress)
        except Interrupted as err:  # keep the best network so far, under a name that says so
            net, info = err.partial
            if not info["history"]:
                print(f"{structure}: interrupted ({err.signal_name}) before the first "
                      "evaluation; nothing to keep")  # fmt: skip
                return err.exit_status
            info["provenance"] = provenance(flight_s=args.flight_s)
            ckpt = save_checkpoint(net, out / f"pinn_offline_{structure}_interrupted.pt", info)
            write_json(out / f"train_{structure}.json", info)
            print(f"{structure}: interrupted ({err.signal_name}) at iteration "
                  f"{info['iterations']}; the best network so far (iteration "
                  f"{info['best_iteration']}) -> {ckpt}")  # fmt: skip
            return err.exit_status
        finally:
            if bar is not None:
                bar.close()
        histories[structure] = info["history"]
        info["provenance"] = provenance(flight_s=args.flight_s)
        # The loss history (a few kB) goes into the checkpoint, for the figures of `estimate`.
        ckpt = save_checkpoint(net, out / f"pinn_offline_{structure}.pt", info)
        write_json(out / f"train_{structure}.json", info)
        e = info["val_errors"]
        print(
            f"{structure}: {info['iterations']} iterations ({info['stopped']}, best at "
            f"{info['best_iteration']}) in {info['wall_time_s']:.0f} s; held-out one-step velocity "
            f"error max {1e3 * max(e['vel_max_err_mps']):.2f} mm/s, RMSE per axis "
            + ", ".join(f"{1e3 * v:.2f}" for v in e["vel_rmse_mps"])
            + f" mm/s -> {ckpt}"
        )
    plot_training(histories, out / "training.png")
    return 0


def _estimate(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.estimate import run_estimation

    try:
        result = run_estimation(args.out, args.checkpoint_full, args.checkpoint_residual,
                                args.online_s, args.flight_s, args.seed, _say(args))  # fmt: skip
    except ConfigError as err:  # its message starts with the parameter's name
        option = {"online_s": "--online-s", "flight_s": "--flight-s"}.get(str(err).split()[0])
        if option is None:
            raise
        raise ConfigError(f"{option}: {err}") from None
    path = result.write()
    print("\n".join(result.lines()))
    print(f"wrote {path} and figures")
    return 0


def _modelcheck(args: argparse.Namespace) -> int:
    from mpc_pinn.experiments.modelcheck import run_modelcheck

    try:
        result = run_modelcheck(args.samples, args.seed)
    except ConfigError as err:  # its message starts with the parameter's name
        option = "--seed" if str(err).startswith("seed") else "--samples"
        raise ConfigError(f"{option}: {err}") from None
    print("\n".join(result.lines()))
    return 0


def _continual(args: argparse.Namespace) -> int:
    import re

    from mpc_pinn.experiments import continual as study
    from mpc_pinn.experiments.arms import LOOP_ARMS, STREAM_ARMS
    from mpc_pinn.experiments.defaults import CONTINUAL_SEEDS
    from mpc_pinn.experiments.sweep import parse_sweep_sets

    # The option that sets each of the study's parameters: its messages start with the
    # parameter's name, and the command line says which option that was.
    options = {
        "loop_arms": "--arms", "stream_arms": "--stream-arms", "seeds": "--seeds",
        "stream_seeds": "--stream-seeds", "duration_s": "--duration",
        "stream_min": "--stream-min", "minute_s": "--minute-s", "last_minutes": "--last-minutes",
        "workers": "--workers", "probe_every_s": "--probe-every-s",
        "stream_controller": "--stream-controller", "fixed": "--set", "swept": "--set",
    }  # fmt: skip

    seeds = _seeds(args.seeds, CONTINUAL_SEEDS)
    stream_seeds = _seeds(args.stream_seeds, (), "--stream-seeds") or None
    fixed, swept = parse_sweep_sets(args.set or [])
    loop_arms = [] if args.no_loop else _names(args.arms, tuple(LOOP_ARMS), "--arms")
    stream_arms = [] if args.no_stream else _names(args.stream_arms, tuple(STREAM_ARMS),
                                                   "--stream-arms")  # fmt: skip
    try:
        result, out = study.continual(
            args.scenario, seeds, args.out, loop_arms, stream_arms, duration_s=args.duration,
            stream_min=args.stream_min, minute_s=args.minute_s, last_minutes=args.last_minutes,
            workers=args.workers, fixed=fixed, swept=swept, stream_seeds=stream_seeds,
            probe_every_s=args.probe_every_s, stream_controller=args.stream_controller,
            progress=_say(args), note=_note, resume=args.resume, scheduler=args.scheduler,
        )  # fmt: skip
    except ConfigError as err:
        first = re.match(r"\w+", str(err))
        option = options.get(first[0] if first else "")
        if option is None:
            raise
        raise ConfigError(f"{option}: {err}") from None
    print("\n".join(study.tables(result)))
    loop = result.get("loop", {})
    bad = len(loop.get("failed", [])) + sum(bool(r["crashed"]) for r in loop.get("runs", []))
    print(f"wrote {out / 'continual.json'}, CSV tables and figures in {out}"
          + (f"; {bad} closed-loop run(s) failed or crashed" if bad else ""))  # fmt: skip
    return 1 if bad else 0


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
    cmp_.set_defaults(func=_compare)

    for name, func, text in (
        ("cadence", _cadence, "pinn-online's learning cadence against the wind"),
        ("ablation", _ablation, "the PINN-MPCs' and the observer's design choices"),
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
    sw.add_argument("scenarios", nargs="*", help="scenario files or names (default: "
                    f"{', '.join(COMPARE_SCENARIOS)})")  # fmt: skip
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
    sw.set_defaults(func=_sweep)

    rep = sub.add_parser("report", parents=[common],
                         help="the table, report.md and plots of a sweep folder, from its "
                         "results alone")  # fmt: skip
    rep.add_argument("folder", help="a sweep's --out folder")
    rep.add_argument("--baseline", default="nominal", help="paired against (default: nominal)")
    rep.add_argument("--also", help="further baselines, comma-separated (e.g. dob)")
    rep.set_defaults(func=_report)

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
    res.set_defaults(func=_results)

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
    tune.set_defaults(func=_tune_observers)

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
    fly.set_defaults(func=_fly)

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
    soak.set_defaults(func=_soak)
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
    bench.set_defaults(func=_bench)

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
    lag.set_defaults(func=_lagcheck)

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
    train.set_defaults(func=_train)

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
    est.set_defaults(func=_estimate)

    check = sub.add_parser("modelcheck", parents=[common],
                           help="one plant step against the model's discrete steps")  # fmt: skip
    check.add_argument("--samples", type=int, default=MODELCHECK_SAMPLES,
                       help="random brisk states (default: %(default)s)")  # fmt: skip
    check.add_argument("--seed", type=int, default=0)
    check.set_defaults(func=_modelcheck)

    from mpc_pinn.experiments import defaults as cd
    from mpc_pinn.experiments.arms import LOOP_ARMS, STREAM_ARMS

    cont = sub.add_parser("continual", parents=[common],
                          help="continual backprop against Adam, a frozen model and resets: "
                          "closed loop and a long stream, per minute")  # fmt: skip
    cont.add_argument("scenario", nargs="?", default=cd.CONTINUAL_SCENARIO,
                      help="scenario file or name (default: %(default)s)")  # fmt: skip
    cont.add_argument("--seeds", help="closed-loop (and stream) seeds: a-b, a,b,c (default: "
                      f"{_seed_text(cd.CONTINUAL_SEEDS)}; tune on others, e.g. "
                      f"{_seed_text(cd.TUNING_SEEDS)})")  # fmt: skip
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
    cont.set_defaults(func=_continual)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpc-pinn`` console script."""
    import os

    from mpc_pinn.experiments import ONE_THREAD_ENV

    for key, value in ONE_THREAD_ENV.items():  # before any command imports numpy
        os.environ.setdefault(key, value)
    if "MPLBACKEND" not in os.environ:  # the commands write figures to files, never to a window
        import matplotlib

        matplotlib.use("Agg")
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from tqdm.contrib.logging import logging_redirect_tqdm

    from mpc_pinn.experiments.provenance import recording_command

    command = ["mpc-pinn", *(sys.argv[1:] if argv is None else argv)]
    try:
        # Log lines above the progress bars, not inside them.
        args.command = command
        with logging_redirect_tqdm(), recording_command(command), _interruptible():
            return args.func(args)
    except MpcPinnError as err:
        print(f"mpc-pinn: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # before or after the work that saves partial results
        sig = getattr(err, "signal_name", "SIGINT")
        print(f"mpc-pinn: interrupted ({sig})", file=sys.stderr)
        return Interrupted(sig).exit_status


@contextlib.contextmanager
def _interruptible() -> Iterator[None]:
    """Ctrl-C and SIGTERM raise :class:`~mpc_pinn.errors.Interrupted` (naming the signal), so
    that the long commands save what they finished; the handlers are restored after.
    """  # noqa: D205
    if threading.current_thread() is not threading.main_thread():  # signals need the main one
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        # While the partial results are saved: more SIGTERMs are ignored, a second Ctrl-C
        # aborts the save (the user insists).
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        raise Interrupted(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
