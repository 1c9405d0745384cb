"""Per-sample cost of the endoscope UKF's filter step and RTS smoother, old tree
against new, in alternating fresh processes (issue 11/12).

    python benchmarks/bench_step.py LOG --old-src DIR [--reps 5] [--rounds 2]

LOG: a sensor log (``endostate simulate OUT --runs 1`` writes OUT/logs/r01.parquet).
--old-src: the ``src`` folder of the tree to compare against (e.g. ``git archive
main src | tar -x -C /tmp/old``); the new tree is this file's ``../src``. Each
round runs one worker process per tree (old first, then new), each timing the
pieces below after compile (best of --reps), and saves the filtered and
smoothed moments; the driver prints per-sample times, old/new ratios (median
over rounds) and the largest differences of the results.

Pieces (one log, ``lax.scan`` over all T samples, steady state):
  filter        ukf_filter, store_predicted=False (the monitor's and a plain
                ``endostate filter``'s scan)
  filter_pred   ukf_filter, store_predicted=True (what the smoother needs)
  smoother      ukf_smoother on that output
  both          filter_pred + smoother (a campaign run's scans before
                ``ukf_filter_smoother``)
  campaign      a campaign run's scans as the tree does them: ``ukf_filter_smoother``
                with rows every CAMPAIGN_STRIDE-th sample where the tree has it,
                else filter_pred + smoother
  camera_upd    one camera update per camera fix (a scan over the fixes only),
                reported per fix
  cholesky      cholesky_lower of every filtered covariance (n x n)
  filter_file   ``estimate.run.filter_file`` of LOG, every sample, CSV written
                (what ``endostate filter LOG`` does after its compiles), seconds
  filter_table  ``calibrate.features.filter_table`` (filter + smoother + outputs
                at every CAMPAIGN_STRIDE-th sample: a campaign run's filtering),
                seconds
  cli_filter    ``python -m endostate filter LOG --out ...`` in a fresh process
                (import, compile, run, write; ENDOSTATE_NO_JAX_CACHE=1), seconds
Run it with ``taskset -c 0`` for one core.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def best(fn, reps: int) -> float:
    """Best of ``reps`` timed calls of ``fn`` (seconds), after one untimed call that
    compiles; every call waits for its result (jax.block_until_ready)."""
    import jax

    jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return min(ts)


def worker(log_path: str, reps: int, out_npz: str) -> dict:
    import numpy as np
    import endostate  # noqa: F401  (float64 on)
    import jax
    from jax import lax
    from endostate.estimate import endoscope as E
    from endostate.estimate import ukf as U
    from endostate.io import read_log
    from endostate.params import load_model

    params = E.model_params(load_model(None))
    inp = E.prepare_inputs(read_log(log_path), params).inputs
    ss = E.state_space(params)
    T = int(inp.dt.shape[0])

    def filt(store):
        return U.ukf_filter(ss.process, ss.measurements, ss.init_mean, ss.init_cov, inp,
                            params, ss.sigma_params, store_predicted=store)

    res = {"T": T, "n": int(ss.init_mean.shape[0])}
    res["filter"] = best(lambda: filt(False), reps) / T
    res["filter_pred"] = best(lambda: filt(True), reps) / T
    out = filt(True)
    smooth = lambda: U.ukf_smoother(ss.process, out, inp, params, ss.sigma_params)  # noqa: E731
    res["smoother"] = best(smooth, reps) / T
    res["both"] = best(lambda: U.ukf_smoother(ss.process, filt(True), inp, params,
                                              ss.sigma_params), reps) / T
    sm = smooth()
    if hasattr(U, "ukf_filter_smoother"):
        from endostate.estimate.run import CAMPAIGN_STRIDE
        res["campaign"] = best(lambda: U.ukf_filter_smoother(
            ss.process, ss.measurements, ss.init_mean, ss.init_cov, inp, params,
            ss.sigma_params, CAMPAIGN_STRIDE), reps) / T
    else:
        res["campaign"] = res["both"]

    cam = np.flatnonzero(np.isfinite(np.asarray(inp.ys[1])).any(axis=1))
    fm, fc = out.filtered_means[cam - 1], out.filtered_covs[cam - 1]
    uc = jax.tree_util.tree_map(lambda a: a[cam], inp.u)
    yc = inp.ys[1][cam]
    meas = ss.measurements[1]

    @jax.jit
    def cam_scan(fm, fc, uc, yc):
        def step(c, xs):
            m, P, u, y = xs
            r = U.ukf_update(m, P, y, None, u, meas, params, ss.sigma_params)
            return c, (r.mean, r.cov)
        return lax.scan(step, 0.0, (fm, fc, uc, yc))[1]
    res["camera_upd"] = best(lambda: cam_scan(fm, fc, uc, yc), reps) / len(cam)
    res["camera_fixes"] = int(len(cam))

    @jax.jit
    def chol_scan(P):
        return lax.scan(lambda c, p: (c, U.cholesky_lower(p)), 0.0, P)[1]
    res["cholesky"] = best(lambda: chol_scan(out.filtered_covs), reps) / T
    from endostate.calibrate import features as F
    from endostate.estimate import run as R
    model = load_model(None)
    log = read_log(log_path)
    csv = out_npz + ".csv"
    res["filter_file"] = best(lambda: R.filter_file(log_path, out_path=csv), reps)
    res["filter_table"] = best(lambda: F.filter_table(log, model, "ukf"), reps)
    cu = cam_scan(fm, fc, uc, yc)
    np.savez(out_npz, fm=np.asarray(out.filtered_means), fc=np.asarray(out.filtered_covs),
             pm=np.asarray(out.predicted_means), pc=np.asarray(out.predicted_covs),
             sm=np.asarray(sm.means), sc=np.asarray(sm.covs), ll=np.asarray(out.log_likelihood),
             health=np.asarray(out.health), shealth=np.asarray(sm.health),
             cm=np.asarray(cu[0]), cc=np.asarray(cu[1]))
    return res


PIECES = ("filter", "filter_pred", "smoother", "both", "campaign", "camera_upd", "cholesky")
SECONDS = ("filter_file", "filter_table", "cli_filter")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--old-src", required=True)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cli-rounds", type=int, default=1,
                    help="rounds (the first ones) that also time the fresh-process CLI")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--npz", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.log, a.reps, a.npz)))
        return
    import numpy as np
    srcs = {"old": str(Path(a.old_src).resolve()), "new": str(HERE.parent / "src")}
    runs = {"old": [], "new": []}
    tmp = tempfile.mkdtemp(prefix="bench_step_")
    load0 = os.getloadavg()
    for r in range(a.rounds):
        for tree in ("old", "new"):
            npz = os.path.join(tmp, f"{tree}.npz")
            env = dict(os.environ, PYTHONPATH=srcs[tree])
            p = subprocess.run([sys.executable, __file__, a.log, "--old-src", a.old_src,
                                "--reps", str(a.reps), "--worker", "--npz", npz],
                               env=env, capture_output=True, text=True, check=True)
            runs[tree].append(json.loads(p.stdout.strip().splitlines()[-1]))
            runs[tree][-1]["cli_filter"] = np.nan
            if r < a.cli_rounds:
                env["ENDOSTATE_NO_JAX_CACHE"] = "1"
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "endostate", "filter", a.log, "--out",
                                os.path.join(tmp, f"{tree}_cli.csv")], env=env, check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                runs[tree][-1]["cli_filter"] = time.perf_counter() - t0
            print(f"round {r} {tree}: " + " ".join(f"{k}={runs[tree][-1][k] * 1e6:.2f}us"
                                                   for k in PIECES)
                  + " " + " ".join(f"{k}={runs[tree][-1][k]:.3f}s" for k in SECONDS), flush=True)
    load1 = os.getloadavg()
    T, n = runs["new"][0]["T"], runs["new"][0]["n"]
    print(f"log {a.log}: T={T} samples, n={n} states, "
          f"{runs['new'][0]['camera_fixes']} camera fixes; load average "
          f"{load0[0]:.2f} at start, {load1[0]:.2f} at end")
    # best over rounds too: on a shared machine other jobs only ever add time
    print(f"{'piece':14s} {'old us':>10s} {'new us':>10s} {'old/new':>8s}   (best of {a.reps} "
          f"calls x {a.rounds} rounds; per sample, camera_upd per fix)")
    for k in PIECES:
        o = float(np.min([x[k] for x in runs["old"]])) * 1e6
        w = float(np.min([x[k] for x in runs["new"]])) * 1e6
        print(f"{k:14s} {o:10.2f} {w:10.2f} {o / w:8.2f}")
    for k in SECONDS:
        o = float(np.nanmin([x[k] for x in runs["old"]]))
        w = float(np.nanmin([x[k] for x in runs["new"]]))
        print(f"{k:14s} {o:9.3f}s {w:9.3f}s {o / w:8.2f}")
    old, new = np.load(os.path.join(tmp, "old.npz")), np.load(os.path.join(tmp, "new.npz"))
    for k in ("fm", "fc", "pm", "pc", "sm", "sc", "cm", "cc"):
        d = np.abs(new[k] - old[k])
        scale = np.maximum(np.abs(old[k]), 1e-300)
        sd = None
        if k in ("fm", "pm", "sm", "cm"):
            cov = old[{"fm": "fc", "pm": "pc", "sm": "sc", "cm": "cc"}[k]]
            sd = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
        msg = f"{k}: max |new - old| {np.max(d):.2e}"
        if sd is not None:
            msg += f", in sd {np.max(d / sd):.2e}"
        else:
            s2 = np.sqrt(np.diagonal(old[k], axis1=-2, axis2=-1))
            msg += f", in sd_i sd_j {np.max(d / (s2[..., :, None] * s2[..., None, :])):.2e}"
        print(msg)
        del scale
    print(f"log_likelihood: old {float(old['ll']):.10f} new {float(new['ll']):.10f}")
    print(f"health equal: {bool(np.array_equal(old['health'], new['health']))}, "
          f"smoother health equal: {bool(np.array_equal(old['shealth'], new['shealth']))}")


if __name__ == "__main__":
    main()
