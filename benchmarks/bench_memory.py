"""Peak memory of one filter call against the log's length (issue 9, item 5).

    python benchmarks/bench_memory.py [--samples 5000 20000] [--smooth] [--stride 10]

Each length runs in a fresh process (a synthetic log from ``endostate.sim.world``,
world and run seed 0, camera on, the log cut to the length), which reports its
peak resident memory (ru_maxrss) after ``filter_arrays`` (output stride
--stride). The
slope between two lengths, bytes per sample, is compared with the estimate
that ``endostate.estimate.endoscope`` refuses logs by: n^2 x 8 bytes x
COV_ARRAYS per sample (n = n_links + 8, the state).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys
import numpy as np
import endostate
from endostate.params import load_model
from endostate.sim.world import WorldConfig, draw_world, simulate_run
from endostate.estimate import endoscope as E
n, smooth, stride = int(sys.argv[1]), sys.argv[2] == "1", int(sys.argv[3])
model = load_model()
cfg = WorldConfig(duration_scale=n / 35000 + 0.01)
sim = simulate_run(0, draw_world(0, model, 1, cfg), 0, cfg)
log = type(sim.log)(*(np.asarray(a)[:n] for a in sim.log))
est = E.filter_arrays(log, model, smooth=smooth, output_stride=stride)
assert np.all(np.isfinite(est.filtered.mean))
print(json.dumps({"samples": n, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, nargs=2, default=[5000, 20000])
    ap.add_argument("--smooth", action="store_true")
    ap.add_argument("--stride", type=int, default=10)
    args = ap.parse_args()
    from endostate.estimate import endoscope as E
    from endostate.params import load_model

    rows = []
    for n in args.samples:
        out = subprocess.run([sys.executable, "-c", CHILD, str(n), "1" if args.smooth else "0",
                              str(args.stride)],
                             check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(f"samples={rows[-1]['samples']} peak_rss_mib={rows[-1]['peak_rss_mib']:.0f}")
    (n0, m0), (n1, m1) = ((r["samples"], r["peak_rss_mib"]) for r in rows)
    slope = (m1 - m0) * 2 ** 20 / (n1 - n0)
    n = load_model().endoscope.n_links + E.N_EXTRA + E.N_POSE
    estimate = n * n * 8 * E.COV_ARRAYS
    print(f"smooth={int(args.smooth)} stride={args.stride} measured_bytes_per_sample={slope:.0f} "
          f"refusal_estimate_bytes_per_sample={estimate} (n={n}, COV_ARRAYS={E.COV_ARRAYS})")


if __name__ == "__main__":
    main()
