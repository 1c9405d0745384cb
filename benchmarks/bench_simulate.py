"""Wall time of ``endostate simulate OUTDIR --runs 27 --batches 3 --seed 0``.

Runs the command line in a fresh process (so JAX start-up and compilation are
counted, as a user sees them) into a new temporary folder, ``--repeat`` times,
and prints each wall time and the machine's core count. Target (issue 2):
under 60 s on the project's 2-core machine.

    python benchmarks/bench_simulate.py [--runs 27] [--batches 3] [--seed 0] [--repeat 1]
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=27)
    p.add_argument("--batches", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeat", type=int, default=1)
    args = p.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]))
    exe = shutil.which("endostate")
    base = [exe] if exe else [sys.executable, "-m", "endostate"]
    times = []
    load_before = os.getloadavg()[0]
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory(prefix="endostate_bench_") as tmp:
            out = Path(tmp) / "c"
            cmd = base + ["simulate", str(out), "--runs", str(args.runs), "--batches",
                          str(args.batches), "--seed", str(args.seed), "--quiet"]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            times.append(time.perf_counter() - t0)
            size_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
        print(f"endostate simulate <tmp> --runs {args.runs} --batches {args.batches} "
              f"--seed {args.seed}: {times[-1]:.1f} s wall, {size_mb:.0f} MB written")
    print(f"cores: {os.cpu_count()}; 1-min load average before {load_before:.2f}, after "
          f"{os.getloadavg()[0]:.2f} (other work on the machine slows it); "
          f"best {min(times):.1f} s of {len(times)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
