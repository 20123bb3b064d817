"""The commands of ``mpc-pinn``: each parses its options into a library call and prints.

Each command imports what it needs when it runs, so that ``mpc-pinn --help`` loads neither
torch nor PyBullet; the work is in ``mpc_pinn.experiments``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mpc_pinn.errors import ConfigError, Interrupted
from mpc_pinn.experiments.defaults import (
    ALL_CONTROLLERS,
    COMPARE_SCENARIOS,
    LAGCHECK_SCENARIOS,
    STUDY_SCENARIOS,
    SWEEP_SEEDS,
    TUNING_SCENARIOS,
    TUNING_SEEDS,
)
from mpc_pinn.world.catalog import expand_suites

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


def seed_text(seeds: tuple[int | None, ...]) -> str:
    """Seeds for a message: ``1, 2, 3``."""
    return ", ".join(map(str, seeds))


def _progress_bar(total: int, desc: str, quiet: bool, **kwargs: Any) -> Any:
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, dynamic_ncols=True, **kwargs)


# ---------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------


def fly_command(args: argparse.Namespace) -> int:
    """``mpc-pinn fly``: its exit status."""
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


def compare_command(args: argparse.Namespace) -> int:
    """``mpc-pinn compare``: its exit status."""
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


def cadence_command(args: argparse.Namespace) -> int:
    """``mpc-pinn cadence``: its exit status."""
    from mpc_pinn.experiments import studies
    from mpc_pinn.experiments.output import check_output_dir

    check_output_dir(args.out)  # the folder is made after the flights: a bad one is refused now
    seeds = _seeds(args.seeds, TUNING_SEEDS)
    result = studies.run_cadence(args.scenarios or STUDY_SCENARIOS, seeds, args.duration,
                                 _say(args), _note, args.workers)  # fmt: skip
    print("\n".join(result.table()))
    print(f"wrote {result.write(args.out)}")
    return 0


def ablation_command(args: argparse.Namespace) -> int:
    """``mpc-pinn ablation``: its exit status."""
    from mpc_pinn.experiments import studies
    from mpc_pinn.experiments.output import check_output_dir

    check_output_dir(args.out)  # the folder is made after the flights: a bad one is refused now
    result = studies.run_ablation(args.scenarios or STUDY_SCENARIOS,
                                  _seeds(args.seeds, TUNING_SEEDS), args.duration, _say(args),
                                  args.realtime, _note, args.workers)  # fmt: skip
    print("\n".join(result.table()))
    print(f"wrote {result.write(args.out)}")
    return 0


def tune_observers_command(args: argparse.Namespace) -> int:
    """``mpc-pinn tune-observers``: its exit status."""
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


def sweep_command(args: argparse.Namespace) -> int:
    """``mpc-pinn sweep``: its exit status."""
    from mpc_pinn.experiments.sweep import parse_sweep_sets, run_sweep

    if args.resume and not args.out:
        raise ConfigError("--resume needs the --out folder of the sweep to finish")
    if args.retry_errors and not args.resume:
        raise ConfigError("--retry-errors reruns the failed runs of a sweep: it needs --resume")
    fixed, swept = parse_sweep_sets(args.set or [])
    scenarios = expand_suites(args.scenarios or COMPARE_SCENARIOS)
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


def report_command(args: argparse.Namespace) -> int:
    """``mpc-pinn report``: its exit status."""
    from mpc_pinn.experiments.sweep_report import report

    lines, path = report(args.folder, args.baseline, tuple(_names(args.also, (), "--also") or ()))
    print("\n".join(lines))
    print(f"wrote {path}")
    return 0


def results_command(args: argparse.Namespace) -> int:
    """``mpc-pinn results``: its exit status."""
    from mpc_pinn.experiments.results_pages import write_pages

    also = tuple(_names(args.also, (), "--also") or ())
    for page in write_pages(args.sources, args.out, args.baseline, also, args.name):
        print(f"wrote {page.markdown} and {page.table.name} ({page.runs} of {page.planned} runs)")
    return 0


def stress_report_command(args: argparse.Namespace) -> int:
    """``mpc-pinn stress-report``: its exit status."""
    from mpc_pinn.experiments.stress_report import write_stress_report

    if not str(args.out).endswith(".md"):
        raise ConfigError(f"--out must name a .md file, got {args.out!r}")
    path, _ = write_stress_report(args.folder, args.out, args.reference)
    print(f"wrote {path}")
    return 0


def bench_command(args: argparse.Namespace) -> int:
    """``mpc-pinn bench``: its exit status."""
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


def soak_command(args: argparse.Namespace) -> int:
    """``mpc-pinn soak``: its exit status."""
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


def lagcheck_command(args: argparse.Namespace) -> int:
    """``mpc-pinn lagcheck``: its exit status."""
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


def train_command(args: argparse.Namespace) -> int:
    """``mpc-pinn train``: its exit status."""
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


def estimate_command(args: argparse.Namespace) -> int:
    """``mpc-pinn estimate``: its exit status."""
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


def modelcheck_command(args: argparse.Namespace) -> int:
    """``mpc-pinn modelcheck``: its exit status."""
    from mpc_pinn.experiments.modelcheck import run_modelcheck

    try:
        result = run_modelcheck(args.samples, args.seed)
    except ConfigError as err:  # its message starts with the parameter's name
        option = "--seed" if str(err).startswith("seed") else "--samples"
        raise ConfigError(f"{option}: {err}") from None
    print("\n".join(result.lines()))
    return 0


def continual_command(args: argparse.Namespace) -> int:
    """``mpc-pinn continual``: its exit status."""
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
