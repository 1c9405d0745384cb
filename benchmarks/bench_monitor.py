"""Real-time factor of the live monitor (issue 11): seconds of 1 kHz log per second
of wall time, steady state, the process pinned to one core.

A simulated run (DESIGN 6 world, 35 s at 1 kHz, camera fixes) is pushed through
:class:`endostate.monitor.run.Monitor` in chunks of --chunk samples (as an
acquisition would deliver them): once to compile, then --repeats times timed.
Also timed apart (each best of --repeats, in the same process, so their
ratios to the monitor hold on a loaded machine): the streaming preparation
alone, the batch filter's scan over the same log and its output transform at
every 10th sample, the statuses alone (one a report row), and the kernel's
advance alone over the prepared samples in rows of 100 (as the Monitor steps
them at 1 kHz), and, where the tree has it, the advance and the row in one
call (``monitor_step_row``, what the Monitor runs once a row). Each also in
process CPU time (``time.process_time``), less
disturbed than wall time where other jobs share the core. Last, one pass split
into the kernel's calls, the streaming preparation and the Monitor's own Python,
and a kernel call's fixed cost (a chunk of no samples).

    python benchmarks/bench_monitor.py [--duration-scale 1.0] [--chunk 100]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-scale", type=float, default=1.0)
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cores", default="0", help="CPU cores to pin to (comma list)")
    ap.add_argument("--status-draws", type=int, default=None,
                    help="posterior draws a status takes (default the monitor's STATUS_DRAWS)")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(c) for c in args.cores.split(",")})

    import endostate  # noqa: F401  (float64)
    import numpy as np
    from endostate.calibrate.model import ModelConfig
    from endostate.estimate import endoscope as E
    from endostate.monitor import kernel as K
    from endostate.monitor.prep import StreamPrep
    from endostate.monitor.run import Monitor, load_posterior
    from endostate.params import load_model
    from endostate.sim.world import WorldConfig, draw_world, simulate_run
    from trust_support import posterior_dataset, write_posterior

    model = load_model()
    cfg = WorldConfig(duration_scale=args.duration_scale)
    sim = simulate_run(5, draw_world(3, model, 2, cfg), 0, cfg)
    log = sim.log
    n = log.t_s.shape[0]
    span = float(log.t_s[-1] - log.t_s[0])
    # the columns as an acquisition delivers them (SensorLog.camera stacks its three
    # columns at every access: 70 us, once a push, were counted as the monitor's)
    t_s, delta_mm, fcell_n = (np.asarray(a) for a in (log.t_s, log.delta_mm, log.fcell_n))
    camera = np.asarray(log.camera)
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / "bench_monitor_posterior.nc"
    idata = posterior_dataset(chains=4, draws=1000)
    c = ModelConfig(**json.loads(idata.posterior.attrs["config"]))._replace(
        energy_uncertainty=True, band_uncertainty=True)
    idata.posterior.attrs["config"] = json.dumps(c._asdict())
    post = load_posterior(write_posterior(idata, tmp), model)

    n_status = K.STATUS_DRAWS if args.status_draws is None else args.status_draws

    def run_once():
        mon = Monitor(model, post, 5.0, batch="b1", status_draws=n_status)
        rows = 0
        for i in range(0, n, args.chunk):
            j = min(n, i + args.chunk)
            rows += len(mon.push(t_s[i:j], delta_mm[i:j], fcell_n[i:j], camera[i:j]))
        rows += len(mon.finish())
        run_once.mon = mon
        return rows

    t0 = time.perf_counter()
    rows = run_once()
    first = time.perf_counter() - t0
    times, cpus = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        run_once()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    best = min(times)
    # the status alone (what a report row costs beyond the scan), on the last state
    st = run_once.mon.state
    import jax

    jax_block = jax.block_until_ready
    jax_block(K.monitor_status(st))
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(rows):
        jax_block(K.monitor_status(st))
    status_s = time.perf_counter() - t0
    status_cpu = time.process_time() - c0

    params = E.model_params(model)

    def best_of(f):
        """Best of --repeats timings of f() (a shared machine: the least disturbed)."""
        out = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            f()
            out.append(time.perf_counter() - t0)
        return min(out)

    def prep_once():
        sp = StreamPrep(params)
        for i in range(0, n, args.chunk):
            j = min(n, i + args.chunk)
            sp.push(t_s[i:j], delta_mm[i:j], fcell_n[i:j], camera[i:j])
        sp.finish()

    prep_s = best_of(prep_once)

    # the kernel's advance alone: the prepared samples in rows of 100 (sample 0
    # alone first), each a chunk of K.CHUNK_SAMPLES slots, as the Monitor steps them
    from endostate.monitor.prep import concat_samples, slice_samples

    sp = StreamPrep(params)
    samples = concat_samples([sp.push(log.t_s, log.delta_mm, log.fcell_n, log.camera),
                              sp.finish()])
    s0 = run_once.mon.state
    bounds = [(0, 1)] + [(i, min(samples.n, i + 100)) for i in range(1, samples.n, 100)]
    chunks = [K.pad_chunk(slice_samples(samples, a, b), K.CHUNK_SAMPLES, K.block_lead(a))
              for a, b in bounds]
    # as the Monitor calls it (the old state's large arrays donated, where the
    # tree has that option)
    import inspect

    kw = {"donate": True} if "donate" in inspect.signature(K.monitor_advance).parameters else {}

    def advance_once(s):
        for ch in chunks:
            s = K.monitor_advance(s, ch, **kw)
        jax.block_until_ready(s.mean)

    advance_once(K.init_state(s0.config, s0.params))
    adv, adv_cpu = [], []
    for _ in range(args.repeats):
        s = jax.block_until_ready(K.init_state(s0.config, s0.params))
        t0, c0 = time.perf_counter(), time.process_time()
        advance_once(s)
        adv.append(time.perf_counter() - t0)
        adv_cpu.append(time.process_time() - c0)
    advance_s, advance_cpu = min(adv), min(adv_cpu)
    # the Monitor's own call a row where the tree has it: advance and the row in one
    # (monitor_step_row), over the same chunks; its excess over the advance is what
    # the rows cost
    step_row_s = step_row_cpu = None
    if hasattr(K, "monitor_step_row"):
        def step_row_once(s):
            for ch in chunks:
                s, r = K.monitor_step_row(s, ch, donate=True)
            jax.block_until_ready(r)

        step_row_once(K.init_state(s0.config, s0.params))
        sr, sr_cpu = [], []
        for _ in range(args.repeats):
            s = jax.block_until_ready(K.init_state(s0.config, s0.params))
            t0, c0 = time.perf_counter(), time.process_time()
            step_row_once(s)
            sr.append(time.perf_counter() - t0)
            sr_cpu.append(time.process_time() - c0)
        step_row_s, step_row_cpu = min(sr), min(sr_cpu)

    # the batch filter on the same log, same process: scan alone, and with the
    # output transform at every 10th sample (what the monitor computes)
    from endostate.estimate import ukf as U
    from endostate.estimate.run import CAMPAIGN_STRIDE

    prep = E.prepare_inputs(log, params)
    m0, P0 = E.initial_belief(params)
    meas = E.state_space(params).measurements
    scan = lambda: U.ukf_filter(E.PROCESS, meas, m0, P0, prep.inputs, params,  # noqa: E731
                                E.sigma_point_params(params), store_predicted=False)
    out = scan()
    jax.block_until_ready(out.filtered_means)
    scan_s = best_of(lambda: jax.block_until_ready(scan().filtered_means))
    c0 = time.process_time()
    jax.block_until_ready(scan().filtered_means)
    scan_cpu = time.process_time() - c0
    sel = slice(None, None, CAMPAIGN_STRIDE)
    mom = jax.jit(lambda m, P, d: E.moments_over_time(m, P, d, params))
    args3 = (out.filtered_means[sel], out.filtered_covs[sel], prep.inputs.u.delta_mm[sel])
    jax.block_until_ready(mom(*args3).mean)
    mom_s = best_of(lambda: jax.block_until_ready(mom(*args3).mean))

    print(f"log: {n} samples, {span:.1f} s at 1 kHz; chunks of {args.chunk}; posterior "
          f"{post.draw.sigma_run.shape[0]} draws, {min(n_status, post.draw.sigma_run.shape[0])}"
          f" a status; {rows} rows; cores {args.cores}")
    print(f"first pass (compile + run): {first:.1f} s")
    print(f"steady state: {best:.2f} s (best of {args.repeats}: "
          f"{', '.join(f'{t:.2f}' for t in times)}) -> {n / best:,.0f} samples/s, "
          f"real-time factor {span / best:.1f}x")
    print(f"  process CPU time of the passes: {', '.join(f'{t:.2f}' for t in cpus)} s -> "
          f"real-time factor {span / min(cpus):.1f}x by CPU time")
    print(f"  streaming preparation alone: {prep_s:.2f} s ({span / prep_s:.0f}x)")
    print(f"  kernel advance alone (rows of 100 samples): {advance_s:.2f} s, "
          f"{1e6 * advance_s / n:.1f} us a sample (CPU {1e6 * advance_cpu / n:.1f} us)")
    if step_row_s is not None:
        print(f"  kernel advance + row in one call (the Monitor's, rows of 100): {step_row_s:.2f} s"
              f" (CPU {step_row_cpu:.2f} s); the rows' share: {step_row_s - advance_s:.3f} s "
              f"({1e3 * (step_row_s - advance_s) / len(chunks):.2f} ms a row)")
    print(f"  batch filter scan alone: {scan_s:.2f} s ({span / scan_s:.0f}x); output transform "
          f"every {CAMPAIGN_STRIDE}th sample: {mom_s:.2f} s; together {span / (scan_s + mom_s):.1f}x")
    print(f"  full statuses alone (monitor_status, {rows}, one a row): {status_s:.3f} s "
          f"({1e3 * status_s / rows:.2f} ms each; CPU {1e3 * status_cpu / rows:.2f} ms)")
    print(f"  per sample: advance {1e6 * advance_s / n:.1f} us, batch filter scan "
          f"{1e6 * scan_s / n:.1f} us (CPU {1e6 * scan_cpu / n:.1f} us), outputs "
          f"{1e6 * mom_s / n:.1f} us; advance / (scan + outputs) {advance_s / (scan_s + mom_s):.2f}")
    print(f"  monitor / (batch scan + outputs): {best / (scan_s + mom_s):.2f}; monitor / batch "
          f"scan: {best / scan_s:.2f}")
    # interleaved pairs (a monitor pass, then the batch scan + outputs): on a machine whose
    # load changes during the run, the ratio within a pair is the load-robust one
    pairs = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        run_once()
        t_mon = time.perf_counter() - t0
        t0 = time.perf_counter()
        o = scan()
        jax.block_until_ready(o.filtered_means)
        jax.block_until_ready(mom(o.filtered_means[sel], o.filtered_covs[sel],
                                  prep.inputs.u.delta_mm[sel]).mean)
        pairs.append(t_mon / (time.perf_counter() - t0))
    print(f"  interleaved pairs, monitor / (batch scan + outputs): median "
          f"{np.median(pairs):.2f} ({', '.join(f'{x:.2f}' for x in pairs)})")

    # one more pass, split: the kernel's calls (each waited for) and StreamPrep.push, timed
    # from inside the Monitor; the rest is the Monitor's own Python
    from endostate.monitor import prep as MP

    acc = {"kernel": 0.0, "prep": 0.0}
    real_run, real_push = K._run_step, MP.StreamPrep.push

    def run_step(*a):
        t0 = time.perf_counter()
        out = jax.block_until_ready(real_run(*a))
        acc["kernel"] += time.perf_counter() - t0
        return out

    def push(self, *a):
        t0 = time.perf_counter()
        out = real_push(self, *a)
        acc["prep"] += time.perf_counter() - t0
        return out

    K._run_step, MP.StreamPrep.push = run_step, push
    try:
        t0 = time.perf_counter()
        run_once()
        total = time.perf_counter() - t0
    finally:
        K._run_step, MP.StreamPrep.push = real_run, real_push
    print(f"  one pass split: {total:.2f} s = kernel calls {acc['kernel']:.2f} s + streaming "
          f"preparation {acc['prep']:.2f} s + the Monitor's own Python "
          f"{total - acc['kernel'] - acc['prep']:.2f} s")
    # a kernel call's fixed cost: the step over a chunk of no samples, against a jitted
    # identity on the same arguments (dispatch and transfers only)
    empty = K.pad_chunk(slice_samples(samples, 0, 0), K.CHUNK_SAMPLES, 0)
    s = jax.block_until_ready(K.init_state(s0.config, s0.params))
    s = K.monitor_advance(s, empty, **kw)
    jax.block_until_ready(s.floats)
    t0 = time.perf_counter()
    for _ in range(500):
        s = K.monitor_advance(s, empty, **kw)
    jax.block_until_ready(s.floats)
    empty_us = 1e6 * (time.perf_counter() - t0) / 500
    ident = jax.jit(lambda p, f, i, h, d, m: (f + 0.0, i + 0, h, d[0, 0]),
                    donate_argnums=(1, 2, 3))
    meta = np.zeros(3, np.int64)
    f, i, h = (jax.numpy.array(a) for a in (s.floats, s.ints, s.theta_hist))
    f, i, h, _ = jax.block_until_ready(ident(s.params, f, i, h, empty.data, meta))
    t0 = time.perf_counter()
    for _ in range(500):
        f, i, h, _ = ident(s.params, f, i, h, empty.data, meta)
    jax.block_until_ready(f)
    ident_us = 1e6 * (time.perf_counter() - t0) / 500
    print(f"  a kernel call over no samples: {empty_us:.0f} us (a jitted identity on the same "
          f"arguments: {ident_us:.0f} us); one call a row, {rows} rows a pass")
    print(f"load average: {os.getloadavg()}")


if __name__ == "__main__":
    main()
