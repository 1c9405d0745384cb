"""Campaign throughput of ``endostate features`` against the number of workers.

Simulates one campaign of ``--runs`` full-length runs (and a ``--small`` one,
its first runs), then for each configuration (``synchronous``: this process,
one run after the other, with XLA's default threads and with the workers'
single thread; ``local`` with 1 and 2 workers: a LocalCluster of single-thread
processes) runs the command line in a fresh process on a fresh
copy of the campaign (no feature cache), with a JAX compilation cache folder
of its own (new for this study):

1. cold: the full campaign with an empty compilation cache (every process
   compiles the filter);
2. warm: the small and the full campaign again (programs from the cache, as
   every later run on the machine).

From the warm runs, per configuration, the fixed cost (process start, imports,
cluster start, programs from the cache) and the cost per run follow from the
two sizes: wall = fixed + runs x per_run. The caches that the configurations
wrote are compared bit for bit, each pair (every value of every run); the
client's serial cost per run (hash, read, pickle a log; write a cache file)
is measured on its own first. Prints the machine's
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

#: (name, scheduler, workers, environment): "synchronous 1t" is this process with
#: the workers' single-thread XLA (endostate.parallel.WORKER_ENV)
CONFIGS = (("synchronous", "synchronous", 1, {}), ("synchronous 1t", "synchronous", 1, "worker"),
           ("local x1", "local", 1, {}), ("local x2", "local", 2, {}))


def cache_table(root: Path) -> pd.DataFrame:
    from endostate.calibrate.features import cache_folder

    files = sorted(cache_folder(root).glob("*.parquet"))
    df = pd.concat([pd.read_parquet(p) for p in files], ignore_index=True)
    df.index = [p.name for p in files]
    return df


def run_features(campaign: Path, scheduler: str, workers: int, method: str,
                 jax_cache: Path, extra: dict) -> tuple[float, str, tuple]:
    # jax's own settings, read at import by this process and its workers alike
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(jax_cache), ENDOSTATE_NO_JAX_CACHE="0",
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **extra)
    cmd = [sys.executable, "-m", "endostate", "features", str(campaign), "--scheduler",
           scheduler, "--workers", str(workers), "--method", method, "--quiet"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{shlex.join(cmd)} failed:\n{proc.stderr}")
    return wall, proc.stdout.strip().splitlines()[-1], (load0, os.getloadavg()[0])


def client_cost(root: Path, method: str) -> float:
    """Seconds per run that the client spends serially, whatever the number of workers:
    hash and read the log, pickle a task (as Dask sends it), write a cache file."""
    import pickle

    from endostate.calibrate.features import (KEY_COLUMNS, feature_columns, file_sha256,
                                              write_cached_run)
    from endostate.io import read_campaign, read_log
    from endostate.params import load_model

    camp, model = read_campaign(root), load_model()
    cols = feature_columns(model.removal.n_harmonics)
    row = {c: 0.0 for c in cols} | {"run_id": "x", "method": method, "batch": "b1",
                                    "resampled": False, "n_segments": 1}
    t0 = time.perf_counter()
    for run_id in camp.runs["run_id"]:
        path = camp.log_path(run_id)
        sha = file_sha256(path)
        pickle.dumps((read_log(path), model, method), protocol=5)
        rec = dict(row, run_id=run_id, log_sha256=sha)
        write_cached_run(root.parent / "client_cost" / f"{run_id}.parquet", rec, cols)
        assert set(KEY_COLUMNS) <= set(rec)
    return (time.perf_counter() - t0) / len(camp.runs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=12)
    p.add_argument("--small", type=int, default=2)
    p.add_argument("--method", default="ukf")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration-scale", type=float, default=1.0,
                   help="run length scale of the synthetic world (1: 35 s logs)")
    p.add_argument("--client-only", action="store_true",
                   help="measure only the client's serial cost per run")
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
        print(f"client's serial cost per run: {client_cost(full, args.method) * 1e3:.0f} ms")
        if args.client_only:
            return 0
        small = tmp / "small"
        shutil.copytree(full, small)
        runs = pd.read_csv(small / "runs.csv").iloc[:args.small]
        runs.to_csv(small / "runs.csv", index=False)
        rows, tables = [], {}
        from endostate.parallel import WORKER_ENV

        for k, (name, scheduler, workers, extra) in enumerate(CONFIGS):
            extra = WORKER_ENV if extra == "worker" else extra
            jax_cache = tmp / f"jax_{k}"
            walls = {}
            for label, src in (("cold", full), ("warm small", small), ("warm", full)):
                camp = tmp / f"c{k}_{label.replace(' ', '_')}"
                shutil.copytree(src, camp, ignore=shutil.ignore_patterns(".endostate_cache"))
                wall, line, load = run_features(camp, scheduler, workers, args.method, jax_cache,
                                                extra)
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
        for i, first in enumerate(names):
            for other in names[i + 1:]:
                ref, got = tables[first], tables[other]
                same = got.index.equals(ref.index) and got.equals(ref)
                num = ref.select_dtypes("number").columns
                diff = ((got[num] - ref[num]).abs().max().max() if got.index.equals(ref.index)
                        else None)
                print(f"cache of {other} against {first}: "
                      + ("equal bit for bit" if same else
                         f"DIFFERENT (max abs difference {diff:.3g})")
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
