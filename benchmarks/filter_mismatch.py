"""The endoscope UKF on mismatch worlds (issue 9 "done when", DESIGN 6 last bullet).

For every mismatch scenario of ``endostate.sim.world.MISMATCHES`` alone, for all of
them together ("all") and for none ("none"), the first run of the campaign
``endostate simulate --seed S --mismatch NAME`` would write, for each seed S
(one world each, full length unless --duration-scale says otherwise), filtered
with its camera fixes and with the camera columns blanked. The machinery is
benchmarks/filter_accuracy.py's (its evaluate: RMSE, 2-sd coverage of force,
slack, tip x, tip y, tip angle, NEES of that 5-vector thinned to one sample per
run at a uniformly drawn time, with the chi-square 95 % band for 5 x worlds
dof). Outputs at every --stride-th sample (the filter uses every sample).

--calibrate: each world's scope is calibrated first, as a user would before
its runs: the calibration session ``endostate simulate --calibration-session
--seed S --mismatch NAME`` would write (86 s of presses against a reference,
with the camera) goes through ``endostate calibrate-sensors`` (gains and,
where the camera fixes allow, the pose calibration's [scope]; with the
session's camera target log unless --no-camera-target), and the runs are
filtered with that model file. The worlds and runs are the same.

    python benchmarks/filter_mismatch.py [--seeds 100 ... 109] [--scenarios none all ...]
                                         [--stride 10] [--duration-scale 1.0] [--calibrate]
                                         [--no-camera-target]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import endostate  # noqa: F401,E402  (float64)
from endostate.params import load_model  # noqa: E402
from endostate.sim.world import MISMATCHES, WorldConfig, with_mismatch  # noqa: E402
from endostate.validation.bench import calibrated_world_model, has_scope  # noqa: E402
from filter_accuracy import QUANTITIES, _merge, campaign_runs, evaluate, nees_band  # noqa: E402

TARGET = (0.90, 0.98)


def mismatch_cases(scenarios, duration_scale: float = 1.0) -> list:
    """[(name, WorldConfig)] for MISMATCHES scenarios (and "none", "all")."""
    return [(name, with_mismatch(WorldConfig(duration_scale=duration_scale), name))
            for name in scenarios]


def study_worlds(cases, seeds, model, stride, method, log=print,
                 calibrate: bool = False, camera_target: bool = True) -> list[dict]:
    """Rows (one per case and camera setting) for cases [(name, WorldConfig)]: coverage,
    NEES/5 with its band, RMSE, and whether the row is in target. calibrate: filter
    each world's runs with its calibrated model file
    (:func:`endostate.validation.bench.calibrated_world_model`; camera_target: with the
    session's camera target log)."""
    rows = []
    for name, config in cases:
        merged = {True: None, False: None}
        ts = time.perf_counter()
        scoped = walked = 0
        for seed in seeds:
            sims = campaign_runs(seed, 1, 1, model, config)
            used = model
            if calibrate:
                used, cal = calibrated_world_model(seed, model, config, camera_target)
                scoped += has_scope(cal)
                walked += float(used.filter.force_walk_rel_per_sqrt_s) != float(
                    model.filter.force_walk_rel_per_sqrt_s)
            for camera in (True, False):
                r = evaluate(sims, used, camera, stride, rng_seed=1000 + seed,
                             smooth=method == "ukf_smoothed")
                merged[camera] = r if merged[camera] is None else _merge(merged[camera], r)
        for camera in (True, False):
            tal = merged[camera]["tally"][method]
            nr = np.asarray(tal.nees_run) / 5.0
            lo, hi = nees_band(nr.size)
            cov = tal.coverage()
            e = tal.rmse()
            row = {"scenario": name, "camera": camera, "worlds": len(seeds),
                   **{f"cov_{q}": float(c) for q, c in zip(QUANTITIES, cov)},
                   "nees5": float(nr.mean()), "nees5_lo": lo, "nees5_hi": hi,
                   "rmse_pos_mm": e["pos"], "rmse_ang_deg": e["ang"],
                   "rmse_force_n": e["force"], "rmse_slack_mm": e["slack"],
                   "fixes_rejected": merged[camera]["fixes_rejected"],
                   "calibrated": calibrate, "worlds_with_scope": scoped,
                   "worlds_with_walk": walked,
                   "ok": bool(np.all((cov >= TARGET[0]) & (cov <= TARGET[1]))
                              and lo <= nr.mean() <= hi)}
            rows.append(row)
            log(_fmt(row), flush=True)
        extra = (f"; {scoped} of {len(seeds)} worlds' calibrations with a [scope], {walked} "
                 f"with the bench's force walk") if calibrate else ""
        log(f"  ({name}: {time.perf_counter() - ts:.0f} s{extra})", flush=True)
    return rows


HEADER = ("| scenario | camera | force | slack | tip x | tip y | tip angle | NEES/5 (95 % band) "
          "| tip mm | angle deg | force N | slack mm | in target |")


def _fmt(r: dict) -> str:
    cov = " | ".join(f"{r[f'cov_{q}']:.3f}" for q in QUANTITIES)
    return (f"| {r['scenario']} | {'on' if r['camera'] else 'off'} | {cov} | {r['nees5']:.2f} "
            f"[{r['nees5_lo']:.2f}, {r['nees5_hi']:.2f}] | {r['rmse_pos_mm']:.3f} | "
            f"{r['rmse_ang_deg']:.3f} | {r['rmse_force_n']:.3f} | {r['rmse_slack_mm']:.3f} | "
            f"{'yes' if r['ok'] else 'NO'} |")


def study_parser(description: str) -> argparse.ArgumentParser:
    """A command line with the options :func:`print_study` takes (seeds, stride,
    duration scale, method, model file, JSON output)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(100, 110)))
    p.add_argument("--stride", type=int, default=10)
    p.add_argument("--duration-scale", type=float, default=1.0)
    p.add_argument("--method", choices=("ukf_filtered", "ukf_smoothed"), default="ukf_filtered")
    p.add_argument("--model", default=None)
    p.add_argument("--json", default=None, help="also write the rows to this file")
    p.add_argument("--calibrate", action="store_true",
                   help="calibrate each world's scope from its calibration session first")
    p.add_argument("--no-camera-target", action="store_true",
                   help="--calibrate without the session's camera target log (the bench "
                        "camera from the session's own fixes only)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = study_parser(__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["none", *MISMATCHES, "all"])
    args = p.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]))
    model = load_model(args.model)
    print_study(mismatch_cases(args.scenarios, args.duration_scale), args, model)
    return 0


def print_study(cases, args, model, first_column: str = "scenario") -> list[dict]:
    """Print the table of :func:`study_worlds` for cases [(name, WorldConfig)] with a
    command's options (args.seeds, stride, duration_scale, method, json): what it
    measures, the rows as they come, the total; the rows also to args.json if given."""
    t0 = time.perf_counter()
    print(f"{args.method}: 2-sd coverage (target {TARGET[0]}-{TARGET[1]}), NEES/5 one sample per "
          f"world, RMSE over all output samples; {len(args.seeds)} worlds (seeds "
          f"{args.seeds[0]}..{args.seeds[-1]}), one run each, duration scale "
          f"{args.duration_scale}, outputs every {args.stride} samples"
          + ("; each world's runs filtered with its calibrated model file"
             if args.calibrate else ""))
    print(HEADER.replace("| scenario |", f"| {first_column} |"))
    print("|" + "---|" * (HEADER.count("|") - 1))
    rows = study_worlds(cases, args.seeds, model, args.stride, args.method,
                        calibrate=args.calibrate, camera_target=not args.no_camera_target)
    print(f"{time.perf_counter() - t0:.0f} s in all; {sum(r['ok'] for r in rows)} of "
          f"{len(rows)} cells in target")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    sys.exit(main())
