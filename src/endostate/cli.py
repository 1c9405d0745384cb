"""The ``endostate`` command line: parse, call one documented function, print.

Bad input (EndostateInputError) prints one line to stderr and exits with 2;
no traceback. Every command is also a Python function (named in its help).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from endostate.errors import EndostateInputError


def _cmd_simulate(args: argparse.Namespace) -> None:
    from endostate.world import simulate_campaign

    summary = simulate_campaign(args.outdir, n_runs=args.runs, n_batches=args.batches,
                                seed=args.seed, model_path=args.model,
                                camera=not args.no_camera, progress=not args.quiet)
    print(summary if isinstance(summary, str) else _one_line(summary))


def _cmd_filter(args: argparse.Namespace) -> None:
    from endostate.estimate.run import filter_file

    result = filter_file(args.log, model_path=args.model, out_path=args.out,
                         method=args.method, smooth=args.smooth,
                         **({"netcdf_path": args.netcdf} if args.netcdf else {}))
    print(_one_line(result.summary))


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
    p = argparse.ArgumentParser(
        prog="endostate",
        description="State estimation and calibrated removal for endoscopic grinding.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    model_help = "model file (default: the shipped models/pentax_es3801.toml)"

    s = sub.add_parser("simulate", help="write a synthetic campaign "
                                        "(endostate.world.simulate_campaign)")
    s.add_argument("outdir", type=Path)
    s.add_argument("--runs", type=int, default=27)
    s.add_argument("--batches", type=int, default=3)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--model", type=Path, default=None, help=model_help)
    s.add_argument("--no-camera", action="store_true", help="write no camera fixes")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_simulate)

    f = sub.add_parser("filter", help="estimate pose, force and slack over a log "
                                      "(endostate.estimate.run.filter_file)")
    f.add_argument("log", type=Path)
    f.add_argument("--model", type=Path, default=None, help=model_help)
    f.add_argument("--out", type=Path, default=None,
                   help="output table, .csv or .parquet (default: LOG_filtered.csv)")
    f.add_argument("--method", default="paper", help="estimator: paper")
    f.add_argument("--smooth", action="store_true", help="smoothed estimates")
    f.add_argument("--netcdf", type=Path, default=None, help="also write full covariances")
    f.set_defaults(func=_cmd_filter)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except EndostateInputError as exc:
        print(f"endostate {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"endostate {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
