"""The ``endostate`` command line: parse, call one documented function, print.

Bad input (EndostateInputError) prints one line to stderr and exits with 2;
no traceback. Every command is also a Python function (named in its help).
SIGTERM (like Ctrl-C) stops a command with its temporary files removed: the
handler is installed by :func:`main` only and restored when it returns.
Process-wide settings are made here and nowhere in the library: the commands
that sample the removal model turn on JAX's persistent compilation cache
(:func:`endostate.calibrate.fit.enable_compilation_cache`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from endostate.errors import EndostateInputError


def _cmd_simulate(args: argparse.Namespace) -> None:
    from endostate.sim.world import simulate_campaign

    if args.calibration_session:
        from endostate.sim.world import simulate_calibration_sessions

        print(_one_line(simulate_calibration_sessions(args.outdir, seed=args.seed,
                                                      model_path=args.model,
                                                      camera=not args.no_camera)))
        return
    summary = simulate_campaign(args.outdir, n_runs=args.runs, n_batches=args.batches,
                                seed=args.seed, model_path=args.model,
                                camera=not args.no_camera, progress=not args.quiet,
                                mismatch=args.mismatch)
    print(summary if isinstance(summary, str) else _one_line(summary))


def _cmd_calibrate_sensors(args: argparse.Namespace) -> None:
    from endostate.estimate.sensors import calibrate_sensors

    extra = {} if args.reference_sd_n is None else {"reference_sd_n": args.reference_sd_n}
    result = calibrate_sensors(args.logs, args.reference_column, model_path=args.model,
                               out=args.out, spindle_rpm=args.spindle_rpm, **extra)
    print(result.format())


def _cmd_filter(args: argparse.Namespace) -> None:
    from endostate.estimate.run import filter_file

    extra = {}
    if args.netcdf is not None:
        extra["netcdf_path"] = args.netcdf
    if args.spindle_rpm is not None:
        extra["spindle_rpm"] = args.spindle_rpm
    result = filter_file(args.log, model_path=args.model, out_path=args.out,
                         method=args.method, smooth=args.smooth, **extra)
    print(_one_line(result.summary))


def _cmd_calibrate(args: argparse.Namespace) -> None:
    from endostate.calibrate.fit import calibrate_campaign

    result = calibrate_campaign(_campaign(args), model_path=args.model, out=args.out,
                                chains=args.chains, draws=args.draws, warmup=args.warmup,
                                seed=args.seed, method=args.method, progress=not args.quiet)
    print(result.format(with_warnings=False))
    for line in result.warnings:
        print(f"WARNING: {line}", file=sys.stderr)
    print(f"posterior: {result.path}")


def _cmd_predict(args: argparse.Namespace) -> None:
    from endostate.calibrate.predict import predict_campaign

    table = predict_campaign(_campaign(args), args.posterior, out=args.out, model_path=args.model,
                             seed=args.seed)
    import pandas as pd

    with pd.option_context("display.width", 200, "display.max_columns", 50):
        print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    for run_id, flag in zip(table["run_id"], table.get("flag", [])):
        if flag:
            print(f"WARNING: run {run_id}: {flag}", file=sys.stderr)


def _cmd_report(args: argparse.Namespace) -> None:
    from endostate.report import build_report

    path = build_report(_campaign(args), posterior=args.posterior, out=args.out,
                        model_path=args.model, method=args.method, progress=not args.quiet)
    print(f"report: {path}")


def _cmd_coverage(args: argparse.Namespace) -> None:
    from endostate.validation.coverage import run_coverage

    result = run_coverage(reps=args.reps, filter_reps=args.filter_reps, out=args.out,
                          scheduler=args.scheduler, seed=args.seed, progress=not args.quiet)
    print(result if isinstance(result, str) else getattr(result, "text", _one_line(result)))


def _cmd_demo(args: argparse.Namespace) -> None:
    from endostate.demo import run_demo

    summary = run_demo(out=args.out, quick=args.quick, seed=args.seed, progress=not args.quiet)
    print(summary if isinstance(summary, str) else getattr(summary, "text", _one_line(summary)))


def _campaign(args: argparse.Namespace):
    from endostate.io import read_campaign

    return read_campaign(args.campaign, logs_outside=args.logs_outside)


def _one_line(summary) -> str:
    if isinstance(summary, dict):
        items = summary.items()
    elif hasattr(summary, "_asdict"):
        items = summary._asdict().items()
    else:
        return str(summary)

    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    return " ".join(f"{k}={fmt(v)}" for k, v in items)


def build_parser() -> argparse.ArgumentParser:
    from endostate.estimate.run import METHODS

    p = argparse.ArgumentParser(
        prog="endostate",
        description="State estimation and calibrated removal for endoscopic grinding.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    model_help = "model file (default: the shipped models/pentax_es3801.toml)"
    outside_help = ("read logs that runs.csv names outside the campaign folder (absolute "
                    "paths, ../, symlinks out); refused by default")

    s = sub.add_parser("simulate", help="write a synthetic campaign "
                                        "(endostate.sim.world.simulate_campaign)")
    s.add_argument("outdir", type=Path)
    s.add_argument("--runs", type=int, default=27)
    s.add_argument("--batches", type=int, default=3)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--model", type=Path, default=None, help=model_help)
    s.add_argument("--no-camera", action="store_true", help="write no camera fixes")
    s.add_argument("--mismatch", default="", metavar="NAME[,NAME]",
                   help="mismatch scenarios to turn on (endostate.sim.world.MISMATCHES): "
                        "stiffness_profile, joint_friction, camera_calibration, "
                        "loadcell_nonlinearity, force_drift, force_lever, camera_latency, "
                        "or all")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--calibration-session", action="store_true",
                   help="write a sensor-calibration session of the seed's scope instead of a "
                        "campaign: presses at several bends and forces against a reference "
                        "column ref_force_n; --runs and --batches are not used "
                        "(endostate.sim.world.simulate_calibration_sessions)")
    s.set_defaults(func=_cmd_simulate)

    k = sub.add_parser("calibrate-sensors",
                       help="fit the load cell's a1, a0, G against a reference tip force and "
                            "write a scope-specific model file "
                            "(endostate.estimate.sensors.calibrate_sensors)")
    k.add_argument("logs", type=Path, nargs="+", metavar="LOG")
    k.add_argument("--reference-column", required=True, metavar="COL",
                   help="column of the reference tip force, N")
    k.add_argument("--model", type=Path, default=None, help="base " + model_help)
    k.add_argument("--out", type=Path, default=None,
                   help="model file to write (default: calibrated_model.toml beside the first "
                        "log)")
    k.add_argument("--spindle-rpm", type=float, default=None,
                   help="spindle speed for the one-period windows (default: the model's)")
    k.add_argument("--reference-sd-n", type=float, default=None,
                   help="the reference's noise per sample, N, for the residual check "
                        "(default 0.01)")
    k.set_defaults(func=_cmd_calibrate_sensors)

    f = sub.add_parser("filter", help="estimate pose, force and slack over a log "
                                      "(endostate.estimate.run.filter_file)")
    f.add_argument("log", type=Path)
    f.add_argument("--model", type=Path, default=None, help=model_help)
    f.add_argument("--out", type=Path, default=None,
                   help="output table, .csv or .parquet (default: LOG_filtered.csv)")
    f.add_argument("--method", default=METHODS[0], choices=METHODS,
                   help=f"estimator (default {METHODS[0]}); paper is the baseline, "
                        "with no uncertainty")
    f.add_argument("--smooth", action="store_true", help="smoothed estimates (ukf)")
    f.add_argument("--netcdf", type=Path, default=None,
                   help="also write full state covariances to this NetCDF file")
    f.add_argument("--spindle-rpm", type=float, default=None,
                   help="spindle speed for the chatter filter (default: the model's)")
    f.set_defaults(func=_cmd_filter)

    c = sub.add_parser("calibrate", help="calibrate the removal model on weighed runs "
                                         "(endostate.calibrate.fit.calibrate_campaign)")
    c.add_argument("campaign", type=Path)
    c.add_argument("--model", type=Path, default=None, help=model_help)
    c.add_argument("--out", type=Path, default=None,
                   help="posterior NetCDF (default: CAMPAIGN/posterior.nc)")
    c.add_argument("--chains", type=int, default=4)
    c.add_argument("--draws", type=int, default=1000)
    c.add_argument("--warmup", type=int, default=1000)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--method", default=METHODS[0], choices=METHODS,
                   help="estimator behind the run features")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.add_argument("--logs-outside", action="store_true", help=outside_help)
    c.set_defaults(func=_cmd_calibrate)

    r = sub.add_parser("predict", help="predict removed mass with intervals "
                                       "(endostate.calibrate.predict.predict_campaign)")
    r.add_argument("campaign", type=Path)
    r.add_argument("--posterior", type=Path, required=True)
    r.add_argument("--out", type=Path, default=None,
                   help="prediction table (default: CAMPAIGN/predictions.csv)")
    r.add_argument("--model", type=Path, default=None, help=model_help)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--logs-outside", action="store_true", help=outside_help)
    r.set_defaults(func=_cmd_predict)

    g = sub.add_parser("report", help="HTML report of a campaign (endostate.report.build_report)")
    g.add_argument("campaign", type=Path)
    g.add_argument("--posterior", type=Path, default=None)
    g.add_argument("--out", type=Path, default=None, help="report folder (default: reports/NAME)")
    g.add_argument("--model", type=Path, default=None, help=model_help)
    g.add_argument("--method", default=METHODS[0], choices=METHODS)
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.add_argument("--logs-outside", action="store_true", help=outside_help)
    g.set_defaults(func=_cmd_report)

    v = sub.add_parser("coverage", help="simulation-based calibration "
                                        "(endostate.validation.coverage.run_coverage)")
    v.add_argument("--reps", type=int, default=100)
    v.add_argument("--filter-reps", type=int, default=200,
                   help="filter replications, full simulated logs, half with camera fixes "
                        "(default 200; 0 to skip)")
    v.add_argument("--out", type=Path, default=Path("reports/coverage"))
    v.add_argument("--scheduler", default=None,
                   help="address of an existing Dask scheduler (default: a local cluster)")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_coverage)

    d = sub.add_parser("demo", help="the whole chain on a fresh synthetic campaign "
                                    "(endostate.demo.run_demo)")
    d.add_argument("--out", type=Path, default=Path("reports/demo"))
    d.add_argument("--quick", action="store_true", help="reduced size (CI)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=_cmd_demo)
    return p


class _Terminated(BaseException):
    """Raised by main's SIGTERM handler: unwinds like Ctrl-C, cleaning temporaries."""


def _on_sigterm(signum, frame):
    raise _Terminated()


#: Commands that compile the removal model's sampler: they use the disk cache.
SAMPLING_COMMANDS = ("calibrate", "report", "coverage", "demo")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from endostate.io import cleanup_temporaries

    if args.command in SAMPLING_COMMANDS:
        from endostate.calibrate.fit import enable_compilation_cache

        enable_compilation_cache()

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        args.func(args)
    except EndostateInputError as exc:
        print(f"endostate {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        cleanup_temporaries()
        print(f"endostate {args.command}: interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        cleanup_temporaries()
        print(f"endostate {args.command}: terminated", file=sys.stderr)
        return 143
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
