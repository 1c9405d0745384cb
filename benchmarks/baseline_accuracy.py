"""Accuracy of the paper's estimator (the baseline) over a simulated campaign.

Simulates a campaign (default 27 runs, 3 batches, seed 0) with
endostate.sim.world.simulate_campaign, reads every log back from disk, runs the
paper's estimator on it (endostate.estimate.run.filter_log, method "paper")
and prints the RMSE against the world's truth of the tip position (Euclidean,
mm), the tip angle (deg) and the tip force (N), pooled over all samples of all
runs and over the grinding windows only. These are the figures the filter has
to beat.

    python benchmarks/baseline_accuracy.py [--seed 0] [--runs 27] [--batches 3]
                                           [--out DIR] [--no-camera]
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

import endostate  # noqa: F401  (float64)
from endostate.estimate.run import filter_log
from endostate.io import read_campaign, read_log, read_table
from endostate.params import load_model
from endostate.sim.world import simulate_campaign


def rmse_table(campaign_dir: Path, model) -> pd.DataFrame:
    camp = read_campaign(campaign_dir)
    sq = {"all": {"pos": [], "ang": [], "force": [], "n": 0},
          "grinding": {"pos": [], "ang": [], "force": [], "n": 0}}
    for _, row in camp.runs.iterrows():
        log = read_log(camp.root / row["log"])
        est = filter_log(log, model, method="paper").table
        truth = read_table(camp.root / "truth" / f"{row['run_id']}{Path(row['log']).suffix}")
        pos = ((est["tip_x_mm"] - truth["tip_x_mm"]) ** 2
               + (est["tip_y_mm"] - truth["tip_y_mm"]) ** 2).to_numpy()
        ang = ((est["tip_theta_deg"] - truth["tip_theta_deg"]) ** 2).to_numpy()
        force = ((est["force_n"] - truth["force_n"]) ** 2).to_numpy()
        window = ((log.t_s >= row["grind_start_s"]) & (log.t_s <= row["grind_end_s"]))
        for key, mask in (("all", np.ones_like(window)), ("grinding", window)):
            sq[key]["pos"].append(pos[mask])
            sq[key]["ang"].append(ang[mask])
            sq[key]["force"].append(force[mask])
            sq[key]["n"] += int(mask.sum())
    rows = []
    for key, d in sq.items():
        rows.append({"samples": key, "n": d["n"],
                     "tip_position_rmse_mm": np.sqrt(np.mean(np.concatenate(d["pos"]))),
                     "tip_angle_rmse_deg": np.sqrt(np.mean(np.concatenate(d["ang"]))),
                     "force_rmse_n": np.sqrt(np.mean(np.concatenate(d["force"])))})
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--runs", type=int, default=27)
    p.add_argument("--batches", type=int, default=3)
    p.add_argument("--model", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None,
                   help="campaign folder to write (default: a temporary folder)")
    p.add_argument("--no-camera", action="store_true",
                   help="simulate without camera fixes (the paper's estimator ignores them)")
    args = p.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]))
    model = load_model(args.model)
    with tempfile.TemporaryDirectory(prefix="endostate_baseline_") as tmp:
        out = args.out if args.out is not None else Path(tmp) / "campaign"
        t0 = time.perf_counter()
        simulate_campaign(out, n_runs=args.runs, n_batches=args.batches, seed=args.seed,
                          model_path=model, camera=not args.no_camera, progress=False)
        t1 = time.perf_counter()
        table = rmse_table(out, model)
        t2 = time.perf_counter()
    print(f"campaign: {args.runs} runs, {args.batches} batches, seed {args.seed}, "
          f"model {model.name}; simulate {t1 - t0:.1f} s, estimate {t2 - t1:.1f} s")
    print("paper's estimator (b = 0, Psi = 1/(N-1), free-shape arms, nominal model) vs truth:")
    with pd.option_context("display.float_format", "{:.4f}".format, "display.width", 120):
        print(table.to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
