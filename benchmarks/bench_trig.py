"""XLA CPU's float64 sine and cosine against endostate.physics.trig.sincos.

    python benchmarks/bench_trig.py [--shape 1024 27 10] [--reps 10]

Times, on one array of the output transform's shape (samples x sigma points x
links, uniform in [-4, 4] rad), best of --reps jitted calls: jnp.cos alone,
jnp.sin and jnp.cos, trig.cos alone, trig.sincos; per element. Prints the
largest differences from numpy too. Pin it (``taskset -c 0``) for one core.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shape", type=int, nargs="+", default=[1024, 27, 10])
    ap.add_argument("--reps", type=int, default=10)
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp

    import endostate  # noqa: F401  (float64)
    from endostate.physics import trig

    x = jnp.asarray(np.random.default_rng(0).uniform(-4.0, 4.0, args.shape))
    n = int(np.prod(args.shape))
    print(f"machine: {platform.machine()}, cpus usable {len(os.sched_getaffinity(0))}, "
          f"jax {jax.__version__}; {n} elements, load {os.getloadavg()[0]:.2f}")
    cases = {"jnp.cos": jnp.cos, "jnp.sin, jnp.cos": lambda x: (jnp.sin(x), jnp.cos(x)),
             "trig.cos": trig.cos, "trig.sincos": trig.sincos}
    for name, fn in cases.items():
        f = jax.jit(fn)
        jax.block_until_ready(f(x))
        best = float("inf")
        for _ in range(args.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(f(x))
            best = min(best, time.perf_counter() - t0)
        print(f"  {name:18s} {best / n * 1e9:7.2f} ns an element")
    s, c = jax.jit(trig.sincos)(x)
    xs = np.asarray(x)
    print(f"max |trig - numpy|: sin {np.max(np.abs(np.asarray(s) - np.sin(xs))):.2e}, "
          f"cos {np.max(np.abs(np.asarray(c) - np.cos(xs))):.2e}")


if __name__ == "__main__":
    main()
