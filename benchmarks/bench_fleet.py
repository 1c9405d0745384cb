"""Campaign throughput of ``endostate features`` against the number of workers.

Simulates one campaign of ``--runs`` full-length runs (and a ``--small`` one,
its first runs), then for each configuration (``synchronous``: this process,
one run after the other; ``local`` with 1 and 2 workers: a LocalCluster of
single-thread processes) runs the command line in a fresh process on a fresh
copy of the campaign (no feature cache), with a JAX compilation cache folder
of its own (new for this study):

1. cold: the full campaign with an empty compilation cache (every process
   compiles the filter);
2. warm: the small and the full campaign again (programs from the cache, as
   every later run on the machine).

From the warm runs, per configuration, the fixed cost (process start, imports,
cluster start, programs from the cache) and the cost per run follow from the
two sizes: wall = fixed + runs x per_run. The caches that the configurations
wrote are compared bit for bit (every value of every run). Prints the machine's
load before and after each run.

    python benchmarks/bench_fleet.py [--runs 12] [--small 2] [--method ukf] [--duration-scale 1]
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

CONFIGS = (("synchronous", 1), ("local", 1), ("local", 2))


def cache_table(root: Path) -> pd.DataFrame:
    from endostate.calibrate.features import cache_folder

    files = sorted(cache_folder(root).glob("*.parquet"))
    df = pd.concat([pd.read_parquet(p) for p in files], ignore_index=True)
    df.index = [p.name for p in files]
    return df


def run_features(campaign: Path, scheduler: str, workers: int, method: str,
                 jax_cache: Path) -> tuple[float, str, tuple]:
    # jax's own settings, read at import by this process and its workers alike
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(jax_cache), ENDOSTATE_NO_JAX_CACHE="0",
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    cmd = [sys.executable, "-m", "endostate", "features", str(campaign), "--scheduler",
           scheduler, "--workers", str(workers), "--method", method, "--quiet"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{shlex.join(cmd)} failed:\n{proc.stderr}")
    return wall, proc.stdout.strip().splitlines()[-1], (load0, os.getloadavg()[0])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=12)
    p.add_argument("--small", type=int, default=2)
    p.add_argument("--method", default="ukf")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration-scale", type=float, default=1.0,
                   help="run length scale of the synthetic world (1: 35 s logs)")
    args = p.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]))
    print(f"cores: {os.cpu_count()}, load average at start: "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    from endostate.sim.world import WorldConfig, simulate_campaign

    with tempfile.TemporaryDirectory(prefix="endostate_fleet_") as tmp:
        tmp = Path(tmp)
        full = tmp / "full"
        simulate_campaign(full, n_runs=args.runs, n_batches=3, seed=args.seed, progress=False,
                          config=WorldConfig(duration_scale=args.duration_scale))
        small = tmp / "small"
        shutil.copytree(full, small)
        runs = pd.read_csv(small / "runs.csv").iloc[:args.small]
        runs.to_csv(small / "runs.csv", index=False)
        rows, tables = [], {}
        for scheduler, workers in CONFIGS:
            name = scheduler if scheduler == "synchronous" else f"{scheduler} x{workers}"
            jax_cache = tmp / f"jax_{scheduler}_{workers}"
            walls = {}
            for label, src in (("cold", full), ("warm small", small), ("warm", full)):
                camp = tmp / f"{scheduler}{workers}_{label.replace(' ', '_')}"
                shutil.copytree(src, camp, ignore=shutil.ignore_patterns(".endostate_cache"))
                wall, line, load = run_features(camp, scheduler, workers, args.method, jax_cache)
                walls[label] = wall
                print(f"{name:12s} {label:10s} {wall:7.1f} s  load {load[0]:.1f}->{load[1]:.1f}"
                      f"  | {line}", flush=True)
                if label == "warm":
                    tables[name] = cache_table(camp)
            per_run = (walls["warm"] - walls["warm small"]) / (args.runs - args.small)
            rows.append({"configuration": name, "cold_s": walls["cold"],
                         "warm_s": walls["warm"], "fixed_s": walls["warm"] - args.runs * per_run,
                         "per_run_s": per_run, "runs_per_min": 60.0 / per_run})
        names = list(tables)
        ref = tables[names[0]]
        for other in names[1:]:
            got = tables[other]
            same = got.index.equals(ref.index) and got.equals(ref)
            num = ref.select_dtypes("number").columns
            diff = (got[num] - ref[num]).abs().max().max() if got.index.equals(ref.index) else None
            print(f"cache of {other} against {names[0]}: "
                  + ("equal bit for bit" if same else f"DIFFERENT (max abs difference {diff})")
                  + f" ({len(ref)} runs x {ref.shape[1]} columns)")
    df = pd.DataFrame(rows)
    base = df.loc[df["configuration"] == "local x1", "per_run_s"].iloc[0]
    df["speed_vs_x1"] = base / df["per_run_s"]
    with pd.option_context("display.width", 200):
        print(df.to_string(index=False, float_format=lambda x: f"{x:.2f}"))
    print(f"load average at end: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
