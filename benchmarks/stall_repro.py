"""Reproduce (or rule out) the XLA CPU stall: several Python threads each call
``endostate.estimate.run.filter_file`` on a full-length log at once.

    endostate simulate /tmp/stall/sim --runs 2 --batches 1 --seed 0 --quiet
    python benchmarks/stall_repro.py /tmp/stall/sim/logs/r01.parquet \
        /tmp/stall/sim/logs/r02.parquet [--threads 2] [--rounds 3] [--timeout 180]
        [--stacks FILE] [--sample-stacks K --sample-every S]

Each thread filters its own log (thread i takes log i mod len(logs)) ``--rounds``
times; every round is timed. If a round is not done within ``--timeout``
seconds after its start, the native stacks of every thread of this process
are written to ``--stacks`` (gdb ``thread apply all bt``; py-spy ``dump
--native`` if gdb is missing), "HANG" is printed and the process exits with
status 3 (a real deadlock never returns, so the process kills itself).
Otherwise it prints "OK" and exits 0. Output tables go to a temporary folder.

``--sample-stacks K``: while the rounds run, take K native-stack samples of
this process, one every ``--sample-every`` seconds (FILE.sampleI, FILE from
``--stacks``), and print for each how many threads were inside jaxlib's LAPACK
kernels (``_lapack.so``) and inside ``jax::ParallelBatchMap``, the pool
re-entry that hung.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def native_stacks(pid: int, path: Path) -> None:
    """Write all threads' native stacks of process pid to path (gdb, else py-spy).

    The tool writes straight into the file: while gdb holds this process
    stopped, nothing here could drain a pipe (a full pipe would stall gdb).
    """
    if shutil.which("gdb"):
        cmd = ["gdb", "-p", str(pid), "-batch", "-iex", "set debuginfod enabled off",
               "-ex", "thread apply all bt"]
    else:
        spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
        cmd = [spy, "dump", "--native", "--pid", str(pid)]
    with open(path, "w") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        try:
            subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        except OSError as e:
            fh.write(f"failed: {e}\n")


def summarise_stacks(path: Path) -> str:
    """One line: threads in the dump, in jaxlib LAPACK kernels, in ParallelBatchMap."""
    threads, cur = [], None
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("Thread "):
            cur = [line]
            threads.append(cur)
        elif cur is not None:
            cur.append(line)
    lapack = sum(any("_lapack.so" in ln for ln in t) for t in threads)
    pbm = sum(any("ParallelBatchMap" in ln for ln in t) for t in threads)
    pool = sum('"tf_XLAEigen"' in t[0] for t in threads)
    return (f"{len(threads)} threads ({pool} tf_XLAEigen pool threads); in jaxlib LAPACK "
            f"kernels: {lapack}; in ParallelBatchMap: {pbm}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=180.0,
                    help="seconds a round may take before it counts as a hang")
    ap.add_argument("--stacks", default=None, help="write native stacks here on a hang")
    ap.add_argument("--sample-stacks", type=int, default=0,
                    help="native-stack samples to take while running (needs --stacks)")
    ap.add_argument("--sample-every", type=float, default=20.0)
    args = ap.parse_args(argv)
    if args.sample_stacks and not args.stacks:
        ap.error("--sample-stacks needs --stacks")

    import jax

    from endostate.estimate.run import filter_file

    print(f"jax {jax.__version__}, {os.cpu_count()} cpus, XLA_FLAGS="
          f"{os.environ.get('XLA_FLAGS', '')!r}, {args.threads} threads x {args.rounds} rounds",
          flush=True)
    out_dir = Path(tempfile.mkdtemp(prefix="stall_repro_"))

    def sampler():
        for k in range(args.sample_stacks):
            time.sleep(args.sample_every)
            path = Path(f"{args.stacks}.sample{k}")
            native_stacks(os.getpid(), path)
            print(f"stack sample {k}: {summarise_stacks(path)}", flush=True)

    if args.sample_stacks:
        threading.Thread(target=sampler, daemon=True).start()
    try:
        for r in range(args.rounds):
            done = [None] * args.threads
            errors = []

            def work(i, r=r, done=done, errors=errors):
                log = args.logs[i % len(args.logs)]
                t0 = time.perf_counter()
                try:
                    res = filter_file(log, out_path=out_dir / f"t{i}_r{r}.csv")
                    done[i] = (time.perf_counter() - t0, res.summary["samples"])
                except BaseException as e:  # reported below
                    errors.append(f"thread {i}: {type(e).__name__}: {e}")
                    done[i] = (time.perf_counter() - t0, 0)

            threads = [threading.Thread(target=work, args=(i,), daemon=True)
                       for i in range(args.threads)]
            t0 = time.perf_counter()
            for th in threads:
                th.start()
            for th in threads:
                th.join(max(args.timeout - (time.perf_counter() - t0), 0.0))
            if any(th.is_alive() for th in threads):
                print(f"round {r}: HANG: {sum(th.is_alive() for th in threads)} of "
                      f"{args.threads} threads not done after {args.timeout:.0f} s", flush=True)
                if args.stacks:
                    native_stacks(os.getpid(), Path(args.stacks))
                    print(f"native stacks written to {args.stacks}: "
                          f"{summarise_stacks(Path(args.stacks))}", flush=True)
                print("HANG", flush=True)
                os._exit(3)
            if errors:
                print("\n".join(errors), flush=True)
                return 1
            wall = time.perf_counter() - t0
            per = ", ".join(f"{s:.1f} s ({n} samples)" for s, n in done)
            print(f"round {r}: {wall:.1f} s wall; per thread: {per}", flush=True)
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)
    print("OK", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
