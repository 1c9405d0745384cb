"""Fresh-process `endostate calibrate` wall and CPU time of source trees, alternated in one run.

Each tree gets its own copy of the campaign (``--tree NAME TREE CAMPAIGN``:
copies of one simulated campaign, e.g. ``endostate simulate DIR --runs 27 --batches 3
--seed 2013`` for calibration_runs/paper_like), whose run features are computed and
cached first by that tree (untimed), so the timed runs read the features from the
cache and time what `calibrate` does after them: import, compile (no persistent
compilation cache: ENDOSTATE_NO_JAX_CACHE=1), NUTS with the CLI defaults (4 chains x
1000 draws after 1000 warmup, seed 0), the InferenceData, the diagnostics, the file.
Each timed run is

    ENDOSTATE_NO_JAX_CACHE=1 PYTHONPATH=TREE/src PYTHON -m endostate calibrate COPY \\
        --out X.nc --quiet

in a fresh subprocess; each round runs every tree once, the order rotated from round
to round (old-new, new-old, ...) so a drift in the machine's load falls on all trees
alike. Per run: wall time, CPU time (user + system of the child,
resource.getrusage(RUSAGE_CHILDREN) deltas), the 1-minute load average before and
after, and the diagnostics the CLI printed; then each tree's ratios to the first tree
per round, of wall and of CPU time, and of the totals.

    python benchmarks/fit_time.py --tree old ../old-afa9c2e /tmp/c_old \\
        --tree new . /tmp/c_new --rounds 3
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

_CACHE_FEATURES = ("from endostate.calibrate.features import campaign_features; "
                   "from endostate.io import read_campaign; "
                   "from endostate.params import load_model; "
                   "import sys; campaign_features(read_campaign(sys.argv[1]), load_model(), "
                   "method='ukf')")


def _env(tree: Path) -> dict:
    env = dict(os.environ, ENDOSTATE_NO_JAX_CACHE="1", PYTHONPATH=str(tree / "src"),
               PYTHONHASHSEED="0")
    return env


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _diagnostics(stdout: str) -> str:
    """max R-hat, min bulk and tail ESS, divergences from the CLI's table."""
    rhat, bulk, tail = [], [], []
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) == 5 and re.fullmatch(r"\d+", parts[1]):
            rhat.append(float(parts[2]))
            bulk.append(float(parts[3]))
            tail.append(float(parts[4]))
    div = re.search(r"divergences: (\d+)", stdout)
    if not rhat or div is None:
        return "no diagnostics table"
    return (f"R-hat {max(rhat):.4f}, bulk ESS {min(bulk):.0f}, tail ESS {min(tail):.0f}, "
            f"divergences {div.group(1)}")


def timed_calibrate(python: str, tree: Path, campaign: Path, out: Path) -> dict:
    """One fresh-process `endostate calibrate`: wall, CPU, loads, diagnostics."""
    if out.exists():
        out.unlink()
    load0 = os.getloadavg()[0]
    cpu0 = _children_cpu()
    t0 = time.perf_counter()
    proc = subprocess.run([python, "-m", "endostate", "calibrate", str(campaign), "--out",
                           str(out), "--quiet"], env=_env(tree), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - cpu0
    if proc.returncode != 0:
        raise SystemExit(f"calibrate failed in {tree}:\n{proc.stderr[-3000:]}")
    return {"wall": wall, "cpu": cpu, "load0": load0, "load1": os.getloadavg()[0],
            "diag": _diagnostics(proc.stdout)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", nargs=3, action="append", required=True,
                    metavar=("NAME", "TREE", "CAMPAIGN"),
                    help="a source tree and its own campaign copy; the first is the baseline "
                         "of the ratios (give it 2 or more times)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="rounds: each runs every tree once, the order rotated a round")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/fit_time"))
    args = ap.parse_args(argv)
    trees = {name: (Path(tree).resolve(), Path(camp).resolve()) for name, tree, camp in args.tree}
    if len(trees) < 2 or len({c for _, c in trees.values()}) < len(trees):
        raise SystemExit("give 2 or more trees, each with its own copy of the campaign "
                         "(its feature cache)")
    args.workdir.mkdir(parents=True, exist_ok=True)
    names = list(trees)
    base = names[0]
    print(f"python {args.python}; load average at start {os.getloadavg()}")
    for name, (tree, camp) in trees.items():
        rev = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--",
                                "src"], capture_output=True, text=True).stdout.strip()
        print(f"{name}: {tree} at {rev}{' (src modified)' if dirty else ''}, campaign {camp}")
        t = time.perf_counter()
        subprocess.run([args.python, "-c", _CACHE_FEATURES, str(camp)], env=_env(tree),
                       check=True, capture_output=True)
        print(f"  features cached ({time.perf_counter() - t:.1f} s, untimed)", flush=True)
    print(f"{'run':>3} {'tree':>10} {'wall_s':>7} {'cpu_s':>7} {'load_before':>11} "
          f"{'load_after':>10}  diagnostics")
    rounds = []
    k = 0
    for rnd in range(args.rounds):
        order = names[rnd % len(names):] + names[:rnd % len(names)]
        res = {}
        for name in order:
            k += 1
            tree, camp = trees[name]
            r = timed_calibrate(args.python, tree, camp, args.workdir / f"{name}.nc")
            res[name] = r
            print(f"{k:>3} {name:>10} {r['wall']:>7.1f} {r['cpu']:>7.1f} {r['load0']:>11.2f} "
                  f"{r['load1']:>10.2f}  {r['diag']}", flush=True)
        rounds.append(res)
    for name in names[1:]:
        print(f"round  {name}/{base} wall  {name}/{base} cpu  mean load of the round")
        for i, res in enumerate(rounds):
            load = sum(r[x] for r in res.values() for x in ("load0", "load1")) / (2 * len(res))
            print(f"{i + 1:>5} {res[name]['wall'] / res[base]['wall']:>14.3f} "
                  f"{res[name]['cpu'] / res[base]['cpu']:>13.3f} {load:>10.2f}")
    for what in ("wall", "cpu"):
        tot = {n: sum(r[n][what] for r in rounds) for n in names}
        print(f"total {what}: " + ", ".join(f"{n} {tot[n]:.1f} s" for n in names) + "; "
              + ", ".join(f"{n}/{base} {tot[n] / tot[base]:.3f}" for n in names[1:]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
