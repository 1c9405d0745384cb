"""numpyro MCMC chain_method, sequential against vectorized, on one campaign's features.

Per method, alternately: a first fit (compile included, no persistent cache when
ENDOSTATE_NO_JAX_CACHE=1) and later fits on the reused sampler (sampling only),
4 chains x 1000 draws after 1000 warmup (fit_features' defaults). Fresh-process
timings of the whole `endostate calibrate`: benchmarks/fit_time.py.

    ENDOSTATE_NO_JAX_CACHE=1 python benchmarks/chain_method.py CAMPAIGN [--method ukf]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

from endostate.calibrate.features import campaign_features
from endostate.calibrate.fit import diagnostics_table, fit_features
from endostate.io import read_campaign
from endostate.params import load_model


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign")
    ap.add_argument("--method", default="ukf")
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args(argv)
    model = load_model()
    feats = campaign_features(read_campaign(args.campaign), model, method=args.method,
                              progress=False)
    samplers = {m: {} for m in ("sequential", "vectorized")}
    for rep in range(args.reps):
        for m in samplers:
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                idata, _, _ = fit_features(
                    feats, model, seed=rep, chain_method=m, samplers=samplers[m])
            wall = time.perf_counter() - t
            d = diagnostics_table(idata)
            print(f"{m} fit {rep + 1}: {wall:.1f} s, max R-hat {d.r_hat_max.max():.4f}, "
                  f"min bulk ESS {d.ess_bulk_min.min():.0f}, divergences "
                  f"{int(idata.sample_stats.diverging.sum())}, load {os.getloadavg()[0]:.1f}",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
