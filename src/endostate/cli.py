"""The ``endostate`` command line: parse, call one documented function, print.

Bad input (EndostateInputError) prints one line to stderr and exits with 2;
no traceback. Every command is also a Python function (named in its help).
SIGTERM (like Ctrl-C) stops a command with its temporary files removed: the
handler is installed by :func:`main` only and restored when it returns.
Process-wide settings are made here and nowhere in the library: the commands
that sample the removal model turn on JAX's persistent compilation cache
(:func:`endostate.parallel.enable_compilation_cache`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

import pandas as pd

from endostate.calibrate.features import fill_feature_caches
from endostate.calibrate.fit import calibrate_campaign
from endostate.calibrate.predict import predict_campaign
from endostate.demo import run_demo
from endostate.errors import EndostateInputError
from endostate.estimate.run import METHODS, consistency_warnings, filter_file
from endostate.estimate.sensors import calibrate_sensors
from endostate.io import cleanup_temporaries, read_campaign
from endostate.parallel import enable_compilation_cache
from endostate.monitor.plan import plan_grind
from endostate.monitor.run import monitor_log
from endostate.report import build_report
from endostate.report.monitor_section import monitor_report
from endostate.sim.world import simulate_calibration_sessions, simulate_campaign
from endostate.validation.batches import BatchSBCConfig, run_batch_coverage
from endostate.validation.coverage import FilterCheckConfig, run_coverage


def _cmd_simulate(args: argparse.Namespace) -> None:
    if args.calibration_session:
        print(_one_line(simulate_calibration_sessions(args.outdir, seed=args.seed,
                                                      model_path=args.model,
                                                      camera=not args.no_camera,
                                                      mismatch=args.mismatch)))
        return
    summary = simulate_campaign(args.outdir, n_runs=args.runs, n_batches=args.batches,
                                seed=args.seed, model_path=args.model,
                                camera=not args.no_camera, progress=not args.quiet,
                                mismatch=args.mismatch, threads=args.threads)
    print(_one_line(summary))


def _cmd_calibrate_sensors(args: argparse.Namespace) -> None:
    extra = {} if args.reference_sd_n is None else {"reference_sd_n": args.reference_sd_n}
    result = calibrate_sensors(args.logs, args.reference_column, model_path=args.model,
                               out=args.out, spindle_rpm=args.spindle_rpm,
                               pose=not args.gains_only, camera_targets=args.camera_target,
                               **extra)
    print(result.format())


def _cmd_filter(args: argparse.Namespace) -> None:
    extra = {}
    if args.netcdf is not None:
        extra["netcdf_path"] = args.netcdf
    if args.spindle_rpm is not None:
        extra["spindle_rpm"] = args.spindle_rpm
    result = filter_file(args.log, model_path=args.model, out_path=args.out,
                         method=args.method, smooth=args.smooth, **extra)
    print(_one_line(result.summary))
    for line in consistency_warnings(result.summary):
        print(f"WARNING: {line}", file=sys.stderr)


def _cmd_calibrate(args: argparse.Namespace) -> None:
    result = calibrate_campaign(_campaign(args), model_path=args.model, out=args.out,
                                chains=args.chains, draws=args.draws, warmup=args.warmup,
                                seed=args.seed, method=args.method, progress=not args.quiet,
                                scheduler=args.scheduler, n_workers=args.workers)
    print(result.format(with_warnings=False))
    for line in result.warnings:
        print(f"WARNING: {line}", file=sys.stderr)
    print(f"posterior: {result.path}")


def _cmd_predict(args: argparse.Namespace) -> None:
    table = predict_campaign(_campaign(args), args.posterior, out=args.out, model_path=args.model,
                             seed=args.seed)
    with pd.option_context("display.width", 200, "display.max_columns", 50):
        print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    for run_id, flag in zip(table["run_id"], table.get("flag", [])):
        if flag:
            print(f"WARNING: run {run_id}: {flag}", file=sys.stderr)


def _cmd_report(args: argparse.Namespace) -> None:
    path = build_report(_campaign(args), posterior=args.posterior, out=args.out,
                        model_path=args.model, method=args.method, progress=not args.quiet,
                        scheduler=args.scheduler, n_workers=args.workers)
    print(f"report: {path}")


def _cmd_features(args: argparse.Namespace) -> None:
    result = fill_feature_caches(args.campaigns, model_path=args.model, method=args.method,
                                 scheduler=args.scheduler, n_workers=args.workers,
                                 progress=not args.quiet, logs_outside=args.logs_outside)
    print(result.format())


def _cmd_coverage(args: argparse.Namespace) -> None:
    if args.batches and args.calibrate:
        raise EndostateInputError("--calibrate", "applies to the filter replications, not to "
                                                 "--batches")
    if args.batches:
        config = BatchSBCConfig(runs_per_batch=args.batch_runs, chains=args.chains,
                                warmup=args.warmup, draws=args.draws, truth=args.truth)
        result = run_batch_coverage(reps=args.reps, out=args.out, scheduler=args.scheduler,
                                    seed=args.seed, progress=not args.quiet,
                                    n_workers=args.workers, config=config)
        print(result.text)
        return
    result = run_coverage(reps=args.reps, filter_reps=args.filter_reps, out=args.out,
                          scheduler=args.scheduler, seed=args.seed, progress=not args.quiet,
                          n_workers=args.workers,
                          filter_config=FilterCheckConfig(calibrate=args.calibrate))
    print(result.text)


def _cmd_demo(args: argparse.Namespace) -> None:
    summary = run_demo(out=args.out, quick=args.quick, seed=args.seed, progress=not args.quiet)
    print(summary.text)


def _cmd_monitor(args: argparse.Namespace) -> None:
    kw = dict(batch=args.batch, confidence=args.confidence, follow=args.follow, out=args.out,
              grind_start_s=args.grind_start, spindle_rpm=args.rpm,
              tool_diameter_mm=args.tool_diameter_mm, model_path=args.model,
              idle_timeout_s=args.idle_timeout, progress=None if args.quiet else sys.stderr)
    if args.report is None:
        res = monitor_log(args.log, args.posterior, args.target_mg, **kw)
    else:
        res = monitor_report(args.log, args.posterior, args.target_mg, args.report, **kw)
    print(res.format())


def _cmd_plan(args: argparse.Namespace) -> None:
    res = plan_grind(args.posterior, args.target_mg, bend_deg=args.bend_deg,
                     force_n=args.force_n, rpm=args.rpm, batch=args.batch,
                     confidence=args.confidence, model_path=args.model, table=args.table,
                     plot=args.plot)
    print(res.format())


def _campaign(args: argparse.Namespace):
    return read_campaign(args.campaign, logs_outside=args.logs_outside)


def _one_line(summary) -> str:
    """A dict or NamedTuple summary as key=value pairs on one line."""
    items = summary.items() if isinstance(summary, dict) else summary._asdict().items()

    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    return " ".join(f"{k}={fmt(v)}" for k, v in items)


MODEL_HELP = "model file (default: the shipped models/pentax_es3801.toml)"
OUTSIDE_HELP = ("read logs that runs.csv names outside the campaign folder (absolute paths, "
                "../, symlinks out); refused by default")


def _command(sub, name: str, func, help: str, *, model: str | None = MODEL_HELP,
             out: tuple | None = None, seed: bool = False, method: str | None = None,
             quiet: bool = False, outside: bool = False) -> argparse.ArgumentParser:
    """A subcommand calling ``func``, with the options the commands share: --model
    (help ``model``), --out (``(default, help)``), --seed, --method (help), --quiet,
    --logs-outside."""
    p = sub.add_parser(name, help=help)
    p.set_defaults(func=func)
    if model is not None:
        p.add_argument("--model", type=Path, default=None, help=model)
    if out is not None:
        p.add_argument("--out", type=Path, default=out[0], help=out[1])
    if seed:
        p.add_argument("--seed", type=int, default=0)
    if method is not None:
        p.add_argument("--method", default=METHODS[0], choices=METHODS, help=method)
    if quiet:
        p.add_argument("--quiet", action="store_true", help="no progress bar")
    if outside:
        p.add_argument("--logs-outside", action="store_true", help=OUTSIDE_HELP)
    return p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="endostate",
        description="State estimation and calibrated removal for endoscopic grinding.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def dask_options(parser: argparse.ArgumentParser, default: str | None, what: str) -> None:
        parser.add_argument("--scheduler", default=default, metavar="ADDRESS",
                            help=f"where to run {what}: a Dask scheduler's address "
                                 "(tcp://HOST:PORT), 'local' (a LocalCluster of --workers "
                                 "single-thread processes), 'threads' (--workers threads of "
                                 "this process) or 'synchronous' (this process, one run after "
                                 "the other); default: "
                                 + ("local" if default is None else default))
        parser.add_argument("--workers", type=int, default=2, metavar="N",
                            help="processes of the local cluster, or threads (default 2)")

    s = _command(sub, "simulate", _cmd_simulate,
                 "write a synthetic campaign (endostate.sim.world.simulate_campaign)",
                 seed=True, quiet=True)
    s.add_argument("outdir", type=Path)
    s.add_argument("--runs", type=int, default=27)
    s.add_argument("--batches", type=int, default=3)
    s.add_argument("--no-camera", action="store_true", help="write no camera fixes")
    s.add_argument("--threads", type=int, default=None, metavar="N",
                   help="runs simulated at once (default one per CPU; the files are the same "
                        "for any number)")
    s.add_argument("--mismatch", default="", metavar="NAME[,NAME]",
                   help="mismatch scenarios to turn on (endostate.sim.world.MISMATCHES): "
                        "stiffness_profile, joint_friction, camera_calibration, "
                        "loadcell_nonlinearity, force_drift, force_lever, camera_latency, "
                        "or all")
    s.add_argument("--calibration-session", action="store_true",
                   help="write a sensor-calibration session of the seed's scope instead of a "
                        "campaign: presses at several bends and forces against a reference "
                        "column ref_force_n, on the scope --mismatch names, and the camera's "
                        "fixes of a target of known pose (targets/); --runs and "
                        "--batches are not used "
                        "(endostate.sim.world.simulate_calibration_sessions)")

    k = _command(sub, "calibrate-sensors", _cmd_calibrate_sensors,
                 "fit the load cell's a1, a0, G against a reference tip force (and, from "
                 "camera fixes, the scope's stiffness and pose discrepancy) and write a "
                 "scope-specific model file (endostate.estimate.sensors.calibrate_sensors)",
                 model="base " + MODEL_HELP,
                 out=(None, "model file to write (default: calibrated_model.toml beside the "
                            "first log)"))
    k.add_argument("logs", type=Path, nargs="+", metavar="LOG")
    k.add_argument("--reference-column", required=True, metavar="COL",
                   help="column of the reference tip force, N")
    k.add_argument("--spindle-rpm", type=float, default=None,
                   help="spindle speed for the one-period windows (default: the model's)")
    k.add_argument("--reference-sd-n", type=float, default=None,
                   help="the reference's noise per sample, N, for the residual check "
                        "(default 0.01)")
    k.add_argument("--gains-only", action="store_true",
                   help="fit a1, a0, G only: no pose calibration ([scope]: the joint "
                        "compliances and pose discrepancy from the logs' camera fixes)")
    k.add_argument("--camera-target", type=Path, nargs="+", default=[], metavar="TARGET",
                   help="logs of the bench camera fixing a target of known pose (columns "
                        "t_s, cam_*, target_x_mm, target_y_mm, target_theta_deg): the "
                        "camera's offset, rotation and scale, fitted first; give it after "
                        "the LOGs (endostate.estimate.camera_target)")

    f = _command(sub, "filter", _cmd_filter,
                 "estimate pose, force and slack over a log (endostate.estimate.run.filter_file)",
                 out=(None, "output table, .csv or .parquet (default: LOG_filtered.csv)"),
                 method=f"estimator (default {METHODS[0]}); paper is the baseline, with no "
                        "uncertainty")
    f.add_argument("log", type=Path)
    f.add_argument("--smooth", action="store_true", help="smoothed estimates (ukf)")
    f.add_argument("--netcdf", type=Path, default=None,
                   help="also write full state covariances to this NetCDF file")
    f.add_argument("--spindle-rpm", type=float, default=None,
                   help="spindle speed for the chatter filter (default: the model's)")

    c = _command(sub, "calibrate", _cmd_calibrate,
                 "calibrate the removal model on weighed runs "
                 "(endostate.calibrate.fit.calibrate_campaign)",
                 out=(None, "posterior NetCDF (default: CAMPAIGN/posterior.nc)"), seed=True,
                 method="estimator behind the run features", quiet=True, outside=True)
    c.add_argument("campaign", type=Path)
    c.add_argument("--chains", type=int, default=4)
    c.add_argument("--draws", type=int, default=1000)
    c.add_argument("--warmup", type=int, default=1000)
    dask_options(c, "threads", "filtering the runs not in the feature cache")

    r = _command(sub, "predict", _cmd_predict,
                 "predict removed mass with intervals "
                 "(endostate.calibrate.predict.predict_campaign)",
                 out=(None, "prediction table (default: CAMPAIGN/predictions.csv)"), seed=True,
                 outside=True)
    r.add_argument("campaign", type=Path)
    r.add_argument("--posterior", type=Path, required=True)

    g = _command(sub, "report", _cmd_report,
                 "HTML report of a campaign (endostate.report.build_report)",
                 out=(None, "report folder (default: reports/NAME)"),
                 method="estimator of the run figures", quiet=True, outside=True)
    g.add_argument("campaign", type=Path)
    g.add_argument("--posterior", type=Path, default=None,
                   help="posterior NetCDF (default: CAMPAIGN/posterior.nc, as `endostate "
                        "calibrate` writes it; the report never calibrates: without a "
                        "posterior it says so and exits 2)")

    dask_options(g, "threads", "filtering the runs not in the feature cache")

    e = _command(sub, "features", _cmd_features,
                 "compute and cache the run features of campaigns, on a Dask cluster "
                 "(endostate.calibrate.features.fill_feature_caches)",
                 method="estimator behind the run features", quiet=True, outside=True)
    e.add_argument("campaigns", type=Path, nargs="+", metavar="CAMPAIGN")
    dask_options(e, None, "filtering the runs not in the feature cache")

    v = _command(sub, "coverage", _cmd_coverage,
                 "simulation-based calibration (endostate.validation.coverage.run_coverage)",
                 model=None, out=(Path("reports/coverage"), None), seed=True, quiet=True)
    v.add_argument("--reps", type=int, default=100)
    v.add_argument("--filter-reps", type=int, default=200,
                   help="filter replications, full simulated logs, half with camera fixes "
                        "(default 200; 0 to skip)")
    v.add_argument("--calibrate", action="store_true",
                   help="filter each filter replication's run with the model file its "
                        "world's calibration session gives (calibrate-sensors), as a user "
                        "calibrates a scope before its runs")
    v.add_argument("--scheduler", default=None,
                   help="address of an existing Dask scheduler (default: a local cluster)")
    v.add_argument("--batches", action="store_true",
                   help="the batch-level study instead: whole batches held out, both "
                        "protocols (endostate.validation.batches.run_batch_coverage); "
                        "exits 1 when a test fails")
    v.add_argument("--truth", default="prior", choices=("prior", "world"),
                   help="--batches: truths from the calibration's prior (an SBC) or from "
                        "DESIGN 6's ranges (default prior)")
    v.add_argument("--batch-runs", type=int, default=9, help="--batches: runs per batch")
    v.add_argument("--chains", type=int, default=4, help="--batches: NUTS chains")
    v.add_argument("--warmup", type=int, default=1000, help="--batches: warmup per chain")
    v.add_argument("--draws", type=int, default=1000, help="--batches: draws per chain")
    v.add_argument("--workers", type=int, default=2, help="local cluster processes")

    d = _command(sub, "demo", _cmd_demo,
                 "the whole chain on a fresh synthetic campaign (endostate.demo.run_demo)",
                 model=None, out=(Path("reports/demo"), None), seed=True, quiet=True)
    d.add_argument("--quick", action="store_true", help="reduced size (CI)")

    m = _command(sub, "monitor", _cmd_monitor,
                 "live removal monitor and stop rule over a log, replayed or followed "
                 "(endostate.monitor.run.monitor_log)",
                 out=(None, "rows CSV (default LOG.monitor.csv)"))
    m.add_argument("log", type=Path)
    m.add_argument("--posterior", type=Path, required=True)
    m.add_argument("--target-mg", type=float, required=True)
    m.add_argument("--batch", default=None, help="the wheel's batch: seen in the calibration "
                                                 "(its kappa) or new (the population's spread)")
    m.add_argument("--confidence", type=float, default=0.9)
    m.add_argument("--follow", action="store_true", help="read a CSV still being appended")
    m.add_argument("--grind-start", type=float, default=None, help="grinding start (s); "
                                                                   "default: detect contact")
    m.add_argument("--rpm", type=float, default=None, help="spindle speed (default the model's)")
    m.add_argument("--tool-diameter-mm", type=float, default=None)
    m.add_argument("--idle-timeout", type=float, default=10.0, help="--follow: s without data")
    m.add_argument("--report", type=Path, default=None, help="also write a page of the run "
                                                              "(DIR/index.html)")
    m.add_argument("--quiet", action="store_true", help="no progress line")

    n = _command(sub, "plan", _cmd_plan,
                 "grinding time, least-risk setting and the value of a test coupon "
                 "(endostate.monitor.plan.plan_grind)")
    n.add_argument("--posterior", type=Path, required=True)
    n.add_argument("--target-mg", type=float, required=True)
    n.add_argument("--bend-deg", type=float, default=None)
    n.add_argument("--force-n", type=float, default=None)
    n.add_argument("--rpm", type=float, default=None)
    n.add_argument("--batch", default=None)
    n.add_argument("--confidence", type=float, default=0.9)
    n.add_argument("--table", type=Path, default=None, help="write the bend/force grid (CSV)")
    n.add_argument("--plot", type=Path, default=None, help="write the grid's plot (PNG)")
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
    if args.command in SAMPLING_COMMANDS:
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
