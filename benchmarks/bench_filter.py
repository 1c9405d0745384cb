"""Speed of the endoscope UKF (issue 3): endostate against filterpy and dynamax on
the same model and the same simulated 34 s, 1 kHz log, then a batch of 27 logs.

    python benchmarks/bench_filter.py [--duration-scale 1.0] [--filterpy-steps 1000]
                                      [--batch 27] [--batching threads]
                                      [--compare map loop vmap] [--batches-only]

Measured in one run, steady state after compile (best of --reps calls;
compile = first call minus the best call):

1. endostate's filter on the full model (load-cell windows, camera fixes with
   their gate), the filter's scan alone, then ``filter_arrays`` (scan, the
   unscented output transform at every sample, host copies), then with the
   smoother;
2. filterpy 2.0's UnscentedKalmanFilter on the same model functions (jitted
   per call, per sigma point, as tests/test_endoscope.py's cross-check runs it)
   over the first --filterpy-steps steps;
3. dynamax's UKF, which takes one emission model with no masks and a fixed Q:
   both it and endostate run the same reduced problem (the load cell every
   sample, no camera, Q fixed at the median dt), so the ratio is like for like;
4. --batch logs: the filter's scan over each (every sample's state mean and
   covariance; a log's covariances are dropped once its scan is done), by
   --batching (default "threads": one jitted program on a thread pool, one
   thread per CPU, the fastest on a CPU; --compare adds lax.map, vmap or a
   Python loop); then ``filter_batch`` with the DESIGN 7 outputs at every
   CAMPAIGN_STRIDE-th sample, by the same batchings; peak resident memory of
   the process.

The last line reads ``speedup_vs_filterpy=X batch27_s=Y``: X = endostate's
filter steps/s (item 1, scan) over filterpy's, Y = seconds for the batch with
--batching after compile.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import shlex
import sys
import time
from pathlib import Path

import numpy as np

import endostate  # noqa: F401  (float64)
import jax
import jax.numpy as jnp
from jax import lax

from endostate.estimate import endoscope as E
from endostate.estimate import ukf as U
from endostate.params import load_model
from endostate.sim.world import WorldConfig, draw_world, simulate_run

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def timed(fn, reps: int) -> tuple[float, float]:
    """(compile_s, best_s): first call minus the best of reps later calls."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return max(first - best, 0.0), best


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration-scale", type=float, default=1.0)
    ap.add_argument("--filterpy-steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=27)
    ap.add_argument("--batching", default="threads", choices=("threads", "map", "vmap", "loop"))
    ap.add_argument("--compare", nargs="*", default=[], choices=("threads", "map", "vmap", "loop"),
                    help="also time these batchings of the scan (vmap is slow on a CPU)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batches-only", action="store_true",
                    help="leave out filterpy and dynamax (items 2-3)")
    args = ap.parse_args(argv)
    print("$ python benchmarks/bench_filter.py " + shlex.join(sys.argv[1:] if argv is None else argv))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
          f"jax {jax.__version__} on {jax.devices()[0].platform}")

    model = load_model()
    cfg = WorldConfig(duration_scale=args.duration_scale)
    world = draw_world(args.seed, model, 1, cfg)
    logs = [simulate_run(np.random.default_rng([args.seed, i]), world, 0, cfg).log
            for i in range(args.batch)]
    n = min(lg.n_samples for lg in logs)
    logs = [lg._replace(**{k: getattr(lg, k)[:n] for k in lg._fields}) for lg in logs]
    log = logs[0]
    params = E.model_params(model)
    prep = E.prepare_inputs(log, params)
    ss = E.state_space(params)
    fixes = int(np.isfinite(log.cam_x_mm).sum())
    print(f"log: {n} samples ({n / 1000:.1f} s at 1 kHz), {fixes} camera fixes, "
          f"{prep.windows} load-cell windows, state size {ss.init_mean.shape[0]}")
    rows = []

    def row(name, steps, seconds, compile_s=float("nan")):
        rows.append((name, steps, seconds, compile_s))
        print(f"  {name:58s} {steps / seconds:12,.0f} steps/s  (compile {compile_s:.1f} s)",
              flush=True)

    # 1. endostate, full model
    scan = lambda: U.ukf_filter(ss.process, ss.measurements, ss.init_mean, ss.init_cov,  # noqa: E731
                                prep.inputs, params, ss.sigma_params, store_predicted=False)
    c, t = timed(scan, args.reps)
    row("endostate filter scan (full model)", n, t, c)
    ours_sps = n / t
    c, t = timed(lambda: E.filter_arrays(log, model).filtered.mean, args.reps)
    row("endostate filter_arrays (scan + outputs every sample)", n, t, c)
    c, t = timed(lambda: E.filter_arrays(log, model, smooth=True).smoothed.mean, args.reps)
    row("endostate filter_arrays smooth=True", n, t, c)

    fp_sps = dyn_sps = ours_red_sps = float("nan")
    if not args.batches_only:
        # 2. filterpy, same model and data
        from test_endoscope import _filterpy_run

        steps = min(args.filterpy_steps, n)
        _filterpy_run(prep, params, 5)                       # compile the per-call jits
        t0 = time.perf_counter()
        _filterpy_run(prep, params, steps)
        t = time.perf_counter() - t0
        row(f"filterpy 2.0 UnscentedKalmanFilter (first {steps} steps)", steps, t)
        fp_sps = steps / t

        # 3. dynamax against endostate on the reduced problem
        from dynamax.nonlinear_gaussian_ssm import (ParamsNLGSSM, UKFHyperParams,
                                                    unscented_kalman_filter)

        dt_med = float(np.median(np.diff(log.t_s)))
        u = prep.inputs.u
        uarr = jnp.stack([jnp.asarray(prep.inputs.dt)] + list(u), axis=1)   # (T, 1 + fields)
        nu = len(E.StepInputs._fields)
        unpack = lambda a: (E.StepInputs(*(a[i] for i in range(1, 1 + nu))), a[0])  # noqa: E731
        Q = E.process_Q(ss.init_mean, E.StepInputs(*(x[0] for x in u)), dt_med, params)
        R = E.loadcell_R(ss.init_mean, E.StepInputs(*(x[0] for x in u)), params)
        fcell = jnp.asarray(np.nan_to_num(log.fcell_n))[:, None]
        dparams = ParamsNLGSSM(
            initial_mean=ss.init_mean, initial_covariance=ss.init_cov,
            dynamics_function=lambda x, a: E.process_f(x, *unpack(a), params),
            dynamics_covariance=Q,
            emission_function=lambda x, a: E.loadcell_h(x, unpack(a)[0], params),
            emission_covariance=R)
        sp = ss.sigma_params
        hyper = UKFHyperParams(float(sp.alpha), float(sp.beta), float(sp.kappa))
        dyn = jax.jit(lambda y, a: unscented_kalman_filter(
            dparams, y, hyper, a, output_fields=["filtered_means", "filtered_covariances"]))
        c, t = timed(lambda: dyn(fcell, uarr), args.reps)
        row("dynamax 1.0 UKF (reduced: load cell every sample, fixed Q)", n, t, c)
        dyn_sps = n / t
        reduced = U.MeasurementModel(lambda x, uu, p: E.loadcell_h(x, uu, p),
                                     lambda x, uu, p: R, None)
        red_proc = U.ProcessModel(E.process_f, lambda x, uu, dt, p: Q)
        red_inp = U.UKFInputs(prep.inputs.dt, u, (fcell,), (jnp.ones((n, 1), bool),))
        c, t = timed(lambda: U.ukf_filter(red_proc, (reduced,), ss.init_mean, ss.init_cov, red_inp,
                                          params, sp, store_predicted=False), args.reps)
        row("endostate scan (the same reduced problem)", n, t, c)
        ours_red_sps = n / t

    # 4. batch: the filter's scan over each log (every sample's state mean and
    # covariance), logs side by side; the covariances of a log are dropped once
    # its scan is done (only the means are kept), as a pipeline would reduce them.
    from concurrent.futures import ThreadPoolExecutor

    preps = [E.prepare_inputs(lg, params) for lg in logs]

    def scan_one(p):
        out = U.ukf_filter(ss.process, ss.measurements, ss.init_mean, ss.init_cov, p.inputs,
                           params, ss.sigma_params, store_predicted=False)
        return np.asarray(out.filtered_means)

    def scan_batch(mode, pool):
        if mode == "threads":
            return lambda: list(pool.map(scan_one, preps))
        if mode == "loop":
            return lambda: [scan_one(p) for p in preps]
        stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[p.inputs for p in preps])
        one = lambda inp: U.ukf_filter(ss.process, ss.measurements, ss.init_mean,  # noqa: E731
                                       ss.init_cov, inp, params, ss.sigma_params,
                                       store_predicted=False).filtered_means
        fn = jax.jit(lambda st: jax.vmap(one)(st) if mode == "vmap" else lax.map(one, st))
        return lambda: fn(stacked)

    modes = [args.batching] + [m for m in args.compare if m != args.batching]
    batch_s = {}
    for mode in modes:
        with ThreadPoolExecutor(os.cpu_count()) as pool:
            c, t = timed(scan_batch(mode, pool), 1)
        batch_s[mode] = t
        row(f"endostate filter scan x{args.batch} batching={mode} (total)", args.batch * n, t, c)
        print(f"    peak resident memory so far {peak_rss_gb():.2f} GB", flush=True)
    from endostate.estimate.run import CAMPAIGN_STRIDE

    fb_s = {}
    for mode in modes:
        c, t = timed(lambda: [e.filtered.mean for e in E.filter_batch(
            logs, model, batching=mode, output_stride=CAMPAIGN_STRIDE)], 1)
        fb_s[mode] = t
        row(f"endostate filter_batch x{args.batch} {mode}, outputs every {CAMPAIGN_STRIDE}th sample",
            args.batch * n, t, c)
        print(f"    peak resident memory so far {peak_rss_gb():.2f} GB", flush=True)

    print(f"\nendostate / filterpy (full model scan): {ours_sps / fp_sps:.1f}x; "
          f"endostate / dynamax (reduced problem): {ours_red_sps / dyn_sps:.2f}x")
    print(f"batch of {args.batch} logs, batching={args.batching}: {batch_s[args.batching]:.2f} s "
          f"after compile; peak resident memory {peak_rss_gb():.2f} GB")
    print(f"filter_batch of {args.batch} logs (outputs every {CAMPAIGN_STRIDE}th sample): "
          + ", ".join(f"{m} {fb_s[m]:.2f} s" for m in modes))
    print(f"speedup_vs_filterpy={ours_sps / fp_sps:.1f} batch{args.batch}_s="
          f"{batch_s[args.batching]:.2f}")


if __name__ == "__main__":
    main()
