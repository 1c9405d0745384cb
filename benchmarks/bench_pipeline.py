"""Speed of what users wait on (issue 12): this tree against an older commit, in one run.

    python benchmarks/bench_pipeline.py [--old-rev afa9c2e] [--reps 3]
                                        [--transform-samples 2048] [--skip-campaign]
                                        [--campaign-runs 27] [--demo]

The older commit is checked out with ``git worktree add --detach`` into a
temporary folder (removed at the end). Each tree runs in its own long-lived
worker process (``PYTHONPATH=<tree>/src``, the persistent JAX compile cache
off); the parent sends both workers the same task in turn, rep after rep, so
the machine's load hits both alike. Every figure is reported as old/new.
Tasks, all on the same inputs (simulated here, with this tree's simulator):

1. transform: the unscented output transform (``moments_over_time``) on
   --transform-samples smoothed states of a simulated 35 s log; cold = first
   call (trace + compile + run), steady = best of --reps later calls; per
   sample. Then full_cov=True likewise.
2. filter: ``estimate.run.filter_file`` of that log written as CSV (outputs at
   every sample, as ``endostate filter`` does): cold and steady, in the worker.
   Also filter_log alone and write_table of its table (steady).
   Also ``python -m endostate filter LOG`` in a fresh process per tree (cold:
   import, compile, run, write), wall.
3. campaign: every run of a --campaign-runs, 3-batch simulated campaign (27
   runs of 35 s: the demo's full settings) read, filtered by
   ``features.filter_table`` (smoothed, outputs at every CAMPAIGN_STRIDE-th
   sample) and reduced by ``features.run_features`` (what campaign_features
   computes per run, without its cache); first pass (cold) and a second
   (steady), each split into filter_table and run_features seconds. Then, in
   the new tree only, ``campaign_features(..., cache=False,
   scheduler="threads", n_workers=--campaign-threads)`` (the path of
   ``endostate calibrate`` and ``report``: hash, read, filter, features on a
   pool of threads), best of --reps, against the old tree's steady pass.
4. --demo: ``python -m endostate demo`` wall in a fresh process per tree
   (simulate, filter+features, NUTS fit, report), with its own step timings.

Peak resident memory of each worker is printed at the end. The last line is
``transform_speedup=X filter_steady_s=Y campaign_steady_s=Z``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WORKER = r"""
import json, resource, sys, time
import numpy as np
import endostate
import jax
from endostate.params import load_model
from endostate.estimate import endoscope as E
from endostate.estimate import run as R
model = load_model()
params = E.model_params(model)
cache = {}

def transform(path, full):
    d = np.load(path)
    M, P, D = (jax.numpy.asarray(d[k]) for k in ("M", "P", "D"))
    f = jax.jit(lambda M, P, D: E.moments_over_time(M, P, D, params, full))
    t0 = time.perf_counter(); out = jax.block_until_ready(f(M, P, D)); cold = time.perf_counter() - t0
    best = min(timed(lambda: jax.block_until_ready(f(M, P, D))) for _ in range(REPS))
    np.savez(path + f".{TAG}.{int(full)}.npz", mean=np.asarray(out.mean), sd=np.asarray(out.sd))
    return {"cold_s": cold, "steady_s": best, "samples": int(M.shape[0])}

def timed(fn):
    t0 = time.perf_counter(); fn(); return time.perf_counter() - t0

def filt(log_path, out_path):
    from endostate.io import read_log
    cold = timed(lambda: R.filter_file(log_path, out_path=out_path))
    best = min(timed(lambda: R.filter_file(log_path, out_path=out_path)) for _ in range(REPS))
    log = read_log(log_path)
    compute = min(timed(lambda: R.filter_log(log, model)) for _ in range(REPS))
    from endostate.io import write_table
    table = R.filter_log(log, model).table
    write = min(timed(lambda: write_table(table, out_path)) for _ in range(REPS))
    return {"cold_s": cold, "steady_s": best, "filter_log_s": compute, "write_table_s": write}

def campaign(camp_dir, threads=0):
    # both trees: read each log, features.filter_table, features.run_features
    # (what campaign_features computes per run, without its cache)
    import pandas as pd
    from endostate.calibrate import features as F
    from endostate.io import read_campaign, read_log
    camp = read_campaign(camp_dir)

    def once(split):
        rows = []
        for i in range(len(camp.runs)):
            run = camp.runs.iloc[i]
            log = read_log(camp.log_path(str(run["run_id"])))
            t0 = time.perf_counter()
            table, _ = F.filter_table(log, model, "ukf")
            t1 = time.perf_counter()
            rows.append({"run_id": str(run["run_id"]), **F.run_features(log, table, run, model)})
            split["filter"] += t1 - t0
            split["features"] += time.perf_counter() - t1
        return pd.DataFrame(rows)

    cold_split, steady_split = {"filter": 0.0, "features": 0.0}, {"filter": 0.0, "features": 0.0}
    t0 = time.perf_counter(); feats = once(cold_split); cold = time.perf_counter() - t0
    steady = timed(lambda: once(steady_split))
    feats.to_csv(camp_dir + f"/../features.{TAG}.csv", index=False)
    out = {"cold_s": cold, "steady_s": steady, "runs": int(len(feats)),
           "steady_filter_s": steady_split["filter"], "steady_features_s": steady_split["features"],
           "cold_features_s": cold_split["features"]}
    import inspect
    try:
        from endostate import parallel
        has_threads = '"threads"' in inspect.getsource(parallel.run_tasks)
    except ImportError:  # a tree before endostate.parallel
        has_threads = False
    if threads and has_threads:
        # the product's path: campaign_features (hash, read, filter, features) on a
        # pool of threads, no cache; best of REPS, after the passes above compiled
        def pooled():
            return F.campaign_features(camp, model, "ukf", cache=False, scheduler="threads",
                                       n_workers=threads)
        out["threads"] = threads
        out["threads_steady_s"] = min(timed(pooled) for _ in range(REPS))
        got = pooled()
        key = [c for c in feats.columns if c in got.columns and c != "run_id"
               and np.issubdtype(got[c].dtype, np.number)]
        ref = feats.set_index("run_id")[key].loc[got["run_id"]].to_numpy()
        out["threads_max_abs_diff"] = float(np.nanmax(np.abs(got[key].to_numpy() - ref)))
    return out

TAG, REPS = sys.argv[1], int(sys.argv[2])
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    task = json.loads(line)
    kind = task.pop("task")
    if kind == "quit":
        break
    res = {"transform": transform, "filter": filt, "campaign": campaign}[kind](**task)
    res["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(res), flush=True)
"""


def worker_env(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), ENDOSTATE_NO_JAX_CACHE="1")
    return env


class Worker:
    def __init__(self, tag: str, tree: Path, reps: int):
        self.tag = tag
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, tag, str(reps)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=worker_env(tree), cwd=str(tree))
        json.loads(self.proc.stdout.readline())

    def do(self, **task) -> dict:
        self.proc.stdin.write(json.dumps(task) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.tag} died on {task}")
        return json.loads(line)

    def close(self) -> None:
        self.proc.stdin.write(json.dumps({"task": "quit"}) + "\n")
        self.proc.stdin.flush()
        self.proc.wait(60)


def fresh_wall(tree: Path, args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "endostate", *args], check=True, env=worker_env(tree),
                   cwd=str(tree), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def inputs(work: Path, n_transform: int, campaign: bool, n_runs: int = 27) -> tuple[Path, Path, Path]:
    """A simulated 35 s log (CSV), smoothed states for the transform, a 27-run campaign."""
    import numpy as np

    import endostate  # noqa: F401  (float64)
    import jax.numpy as jnp

    from endostate.estimate import endoscope as E
    from endostate.estimate import ukf as U
    from endostate.io import write_log
    from endostate.params import load_model
    from endostate.sim.world import WorldConfig, draw_world, simulate_campaign, simulate_run

    model = load_model()
    params = E.model_params(model)
    cfg = WorldConfig()
    sim = simulate_run(0, draw_world(0, model, 1, cfg), 0, cfg)
    log_path = work / "log35.csv"
    write_log(sim.log, log_path)
    prep = E.prepare_inputs(sim.log, params)
    m0, P0 = E.initial_belief(params)
    sp = E.sigma_point_params(params)
    out = U.ukf_filter(E.PROCESS, E._measurements(E._gate(params), E._loadcell_gate(params)),
                       m0, P0, prep.inputs, params, sp, store_predicted=True)
    sm = U.ukf_smoother(E.PROCESS, out, prep.inputs, params, sp)
    T = sim.log.t_s.shape[0]
    sel = np.linspace(0, T - 1, n_transform).round().astype(int)
    states = work / "states.npz"
    np.savez(states, M=np.asarray(sm.means)[sel], P=np.asarray(sm.covs)[sel],
             D=np.asarray(prep.inputs.u.delta_mm)[sel])
    camp = work / "campaign"
    if campaign:
        simulate_campaign(camp, n_runs=n_runs, n_batches=3, seed=0, config=cfg, progress=False)
    return log_path, states, camp


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-rev", default="afa9c2e")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--transform-samples", type=int, default=2048)
    ap.add_argument("--skip-campaign", action="store_true")
    ap.add_argument("--campaign-runs", type=int, default=27)
    ap.add_argument("--campaign-threads", type=int, default=2,
                    help="also the new tree's campaign_features on this many threads (0: not)")
    ap.add_argument("--demo", action="store_true")
    ap.add_argument("--campaign-only", action="store_true",
                    help="only the campaign (and --demo): no transform, no filter_file")
    args = ap.parse_args(argv)
    print(f"machine: {platform.machine()} {os.cpu_count()} CPUs, python {platform.python_version()}; "
          f"command: {' '.join([Path(sys.argv[0]).name] + (argv or sys.argv[1:]))}")
    new_rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                             capture_output=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "src"], cwd=ROOT, text=True,
                           capture_output=True).stdout.strip()
    print(f"old = {args.old_rev}, new = this tree ({new_rev}{' + uncommitted src' if dirty else ''})")
    work = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    old_tree = work / "old"
    subprocess.run(["git", "worktree", "add", "--detach", str(old_tree), args.old_rev], cwd=ROOT,
                   check=True, capture_output=True)
    try:
        log_path, states, camp = inputs(work, args.transform_samples, not args.skip_campaign, args.campaign_runs)
        trees = {"old": old_tree, "new": ROOT}
        workers = {tag: Worker(tag, tree, args.reps) for tag, tree in trees.items()}
        res: dict = {}

        def both(name, **task):
            res[name] = {tag: w.do(**task) for tag, w in workers.items()}

        if not args.campaign_only:
            both("transform", task="transform", path=str(states), full=False)
            both("transform_full", task="transform", path=str(states), full=True)
            both("filter", task="filter", log_path=str(log_path), out_path=str(work / "f.csv"))
        if not args.skip_campaign:
            both("campaign", task="campaign", camp_dir=str(camp), threads=args.campaign_threads)
        peak = {tag: w.do(task="transform", path=str(states), full=False)["peak_rss_mib"]
                for tag, w in workers.items()}
        for w in workers.values():
            w.close()
        if not args.campaign_only:
            res["cli_filter"] = {tag: {"cold_s": fresh_wall(tree, ["filter", str(log_path),
                                                                   "--out",
                                                                   str(work / f"cli_{tag}.csv")])}
                                 for tag, tree in trees.items()}
        if args.demo:
            res["demo"] = {tag: {"cold_s": fresh_wall(tree, ["demo", "--out",
                                                             str(work / f"demo_{tag}")])}
                           for tag, tree in trees.items()}
        report(res, states, work, args, peak)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(old_tree)], cwd=ROOT,
                       capture_output=True)
        shutil.rmtree(work, ignore_errors=True)


def _filter_rows(row, f, cli) -> None:
    row("filter_file 35 s log, every sample, steady", f["old"]["steady_s"], f["new"]["steady_s"])
    row("filter_file 35 s log, every sample, cold", f["old"]["cold_s"], f["new"]["cold_s"])
    row("  of it filter_log (no file reading/writing)", f["old"]["filter_log_s"],
        f["new"]["filter_log_s"])
    row("  of it write_table of the 31-column CSV", f["old"]["write_table_s"],
        f["new"]["write_table_s"])
    row("endostate filter 35 s log, fresh process", cli["old"]["cold_s"], cli["new"]["cold_s"])


def report(res: dict, states: Path, work: Path, args, peak: dict) -> None:
    import numpy as np

    print(f"\n{'figure':44s} {'old':>10s} {'new':>10s} {'old/new':>8s}")

    def row(name, old, new, unit="s"):
        print(f"{name:44s} {old:10.4g} {new:10.4g} {old / new:8.1f}   ({unit})")

    for key in ("transform", "transform_full"):
        if key not in res:
            continue
        o, n = res[key]["old"], res[key]["new"]
        T = o["samples"]
        label = "output transform" + (" full_cov" if key.endswith("full") else "")
        row(f"{label}, steady, per sample", o["steady_s"] / T * 1e6, n["steady_s"] / T * 1e6, "us")
        row(f"{label}, cold (compile + {T} samples)", o["cold_s"], n["cold_s"])
        a = {tag: np.load(f"{states}.{tag}.{int(key.endswith('full'))}.npz") for tag in ("old", "new")}
        rel = np.max(np.abs(a["new"]["mean"] - a["old"]["mean"]) / a["old"]["sd"])
        rsd = np.max(np.abs(a["new"]["sd"] - a["old"]["sd"]) / a["old"]["sd"])
        print(f"{'':44s} new - old: max |mean| {rel:.1e} sd, max |sd| {rsd:.1e} sd")
    f = res.get("filter")
    if f is not None:
        _filter_rows(row, f, res["cli_filter"])
    if "campaign" in res:
        c = res["campaign"]
        row(f"{c['new']['runs']}-run campaign filter+features, steady", c["old"]["steady_s"], c["new"]["steady_s"])
        row(f"{c['new']['runs']}-run campaign filter+features, cold", c["old"]["cold_s"], c["new"]["cold_s"])
        row("  of steady: filter_table (filter, smoother, outputs)", c["old"]["steady_filter_s"],
            c["new"]["steady_filter_s"])
        row("  of steady: run_features", c["old"]["steady_features_s"],
            c["new"]["steady_features_s"])
        row("  of cold: run_features (with its compiles)", c["old"]["cold_features_s"],
            c["new"]["cold_features_s"])
        if "threads_steady_s" in c["new"]:
            row(f"{c['new']['runs']}-run campaign, new in {c['new']['threads']} threads, steady",
                c["old"]["steady_s"], c["new"]["threads_steady_s"])
            print(f"{'':44s} threads - one after the other: max |diff| "
                  f"{c['new']['threads_max_abs_diff']:.1e}")
        import pandas as pd
        fo, fn = (pd.read_csv(work / f"features.{t}.csv") for t in ("old", "new"))
        num = fo.select_dtypes("number").columns
        d = np.nanmax(np.abs(fn[num].to_numpy() - fo[num].to_numpy())
                      / np.maximum(np.abs(fo[num].to_numpy()), 1e-12))
        print(f"{'':44s} features new - old: max relative {d:.1e}")
    if "demo" in res:
        d = res["demo"]
        row("endostate demo, fresh process", d["old"]["cold_s"], d["new"]["cold_s"])
    row("worker peak RSS", peak["old"], peak["new"], "MiB")
    speed = (res["transform"]["old"]["steady_s"] / res["transform"]["new"]["steady_s"]
             if "transform" in res else float("nan"))
    cn = res.get("campaign", {}).get("new", {})
    camp = cn.get("threads_steady_s", cn.get("steady_s", float("nan")))
    filt = res["filter"]["new"]["steady_s"] if "filter" in res else float("nan")
    print(f"transform_speedup={speed:.1f} filter_steady_s={filt:.2f} "
          f"campaign_steady_s={camp:.2f}")


if __name__ == "__main__":
    main()
