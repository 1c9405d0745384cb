"""Filter cost of whichever endostate is on PYTHONPATH: the filter's scan and
``filter_arrays`` with outputs every 10th sample, steps/s (best of 3 after the
first call; the first call's time includes compiling). Used to compare the
square-root path before and after the stall fix, alternating the two trees in
one session (BENCHMARKS.md, "The XLA CPU stall")::

    git archive c7e14e9 src | tar -x -C /tmp/stall/old
    for v in old new old new; do
      if [ $v = old ]; then P=/tmp/stall/old/src; else P=$PWD/src; fi
      PYTHONPATH=$P python benchmarks/bench_linalg.py $v 0.05
    done

Arguments: LABEL (printed) and the world's duration scale (0.05: a 1.75 s log).
"""
import sys, time, numpy as np, endostate, jax
from endostate.estimate import endoscope as E, ukf as U
from endostate.params import load_model
from endostate.sim.world import WorldConfig, draw_world, simulate_run
model = load_model(); cfg = WorldConfig(duration_scale=float(sys.argv[2]))
log = simulate_run(0, draw_world(0, model, 1, cfg), 0, cfg).log
params = E.model_params(model); prep = E.prepare_inputs(log, params); ss = E.state_space(params)
f = lambda: U.ukf_filter(ss.process, ss.measurements, ss.init_mean, ss.init_cov, prep.inputs, params, ss.sigma_params, store_predicted=False).filtered_means
g = lambda: E.filter_arrays(log, model, output_stride=10).filtered.mean
for name, fn in (("scan", f), ("filter_arrays stride 10", g)):
    t0 = time.perf_counter(); jax.block_until_ready(fn()); c = time.perf_counter() - t0
    best = min((lambda t0: (jax.block_until_ready(fn()), time.perf_counter() - t0)[1])(time.perf_counter()) for _ in range(3))
    print(f"{sys.argv[1]} {name}: {log.n_samples / best:,.0f} steps/s (first call {c:.1f} s)", flush=True)
