"""Hang watchdog: repeated filter calls at once, in threads and in processes, each
run in a child process that is watched, so a deadlock fails the test (the child
is killed) instead of hanging CI: a child idle (no CPU) for IDLE_S seconds is
deadlocked; LIMIT_S bounds the wall time.

The path that hung (BENCHMARKS.md, "The XLA CPU stall"): the output transform
(a vmap over OUTPUT_CHUNK samples) of two ``filter_arrays`` calls running at
once in two Python threads. With jaxlib's batched LAPACK eigh on that path
(the square root's old eigenvalue fallback, evaluated at every sample under
vmap), both intra-op pool threads blocked on sub-tasks queued behind them.
Checked against that code (commit c7e14e9): the threaded test fails there (its
child deadlocks in ParallelBatchMap under syevd; docs/decisions.md). The
child pins itself to two CPUs, so XLA's pool has two threads (as on a 2-core CI
machine) on any host.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

SRC = str(Path(__file__).resolve().parents[1] / "src")
#: A child that uses less than IDLE_CPU_S of CPU in IDLE_S seconds is deadlocked
#: (every thread waiting); it is killed and the test fails. A slow (busy) machine
#: does not trip this.
IDLE_S, IDLE_CPU_S = 30.0, 0.05
#: Hard wall-clock limit per test (a deadlock is caught by IDLE_S long before).
LIMIT_S = 600.0

CHILD = textwrap.dedent("""
    import os, sys, threading, time
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(cpus[:2]))     # XLA's intra-op pool: 2 threads
    import endostate, numpy as np
    from endostate.estimate import endoscope as E
    from endostate.params import load_model
    from endostate.sim.world import WorldConfig, draw_world, simulate_run

    n_threads, calls, smooth, full_cov, seed = (int(a) for a in sys.argv[1:6])
    model = load_model()
    cfg = WorldConfig(duration_scale=0.05)
    world = draw_world(0, model, 1, cfg)
    logs = [simulate_run(seed + i, world, 0, cfg).log for i in range(n_threads)]
    done, errors = [0] * n_threads, []

    def work(i):
        try:
            for _ in range(calls):
                est = E.filter_arrays(logs[i], model, smooth=bool(smooth), full_cov=bool(full_cov))
                m = est.smoothed if smooth else est.filtered
                assert np.all(np.isfinite(m.mean)) and np.all(np.isfinite(m.sd))
                done[i] += 1
        except BaseException as e:
            errors.append(repr(e))

    t0 = time.perf_counter()
    threads = [threading.Thread(target=work, args=(i,)) for i in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print("samples", logs[0].n_samples, "calls", sum(done), "errors", errors,
          "seconds", round(time.perf_counter() - t0, 1), flush=True)
    sys.exit(1 if errors else 0)
""")


def _start(n_threads: int, calls: int, smooth: bool, full_cov: bool, seed: int,
           out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with open(out, "w") as fh:      # a file, not a pipe: nothing to drain while waiting
        return subprocess.Popen([sys.executable, "-c", CHILD, str(n_threads), str(calls),
                                 str(int(smooth)), str(int(full_cov)), str(seed)], env=env,
                                stdout=fh,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far; NaN where unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def _wait(procs: list[subprocess.Popen], outs: list[Path], what: str) -> list[str]:
    """Wait for the children; kill them all and fail on a deadlock (a child idle for
    IDLE_S) or at LIMIT_S. Returns their outputs."""
    t0 = time.monotonic()
    last = {p.pid: (_cpu_s(p.pid), t0) for p in procs}
    try:
        while any(p.poll() is None for p in procs):
            now = time.monotonic()
            for p in procs:
                if p.poll() is not None:
                    continue
                c = _cpu_s(p.pid)
                c0, since = last[p.pid]
                if not c - c0 < IDLE_CPU_S:           # progress (or unknown: NaN)
                    last[p.pid] = (c, now)
                elif now - since > IDLE_S:
                    pytest.fail(f"{what}: a child used {c - c0:.2f} CPU s in the last "
                                f"{now - since:.0f} s while not done: deadlocked (killed)")
            if now - t0 > LIMIT_S:
                pytest.fail(f"{what}: not done after {LIMIT_S:.0f} s (killed)")
            time.sleep(1.0)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    texts = [o.read_text() for o in outs]
    for p, text in zip(procs, texts):
        assert p.returncode == 0, f"{what}: child failed:\n{text[-3000:]}"
    return texts


def test_two_threads_filter_concurrently_without_hang(tmp_path):
    # 2 threads x 3 calls of the filtered output transform (1,750 samples: 28 vmapped
    # chunks a call, each run while the other thread's chunks run)
    outs = [tmp_path / "threads.txt"]
    (out,) = _wait([_start(2, 3, False, False, 11, outs[0])], outs,
                   "2 threads x 3 filter_arrays")
    assert "calls 6 errors []" in out, out


def test_processes_with_threads_filter_concurrently_without_hang(tmp_path):
    # 2 processes at once, each 2 threads x 2 calls with full covariances (the
    # output transform's regression solve too); the smoother's program is checked
    # statically below (compiling it in each child would double this test's time)
    outs = [tmp_path / f"proc{s}.txt" for s in (21, 31)]
    texts = _wait([_start(2, 2, False, True, s, o) for s, o in zip((21, 31), outs)], outs,
                  "2 processes x 2 threads x 2 filter_arrays(full_cov=True)")
    for out in texts:
        assert "calls 4 errors []" in out, out


def test_filter_program_calls_no_lapack_kernel(model):
    # the whole single-log program (filter, smoother, output transform with full
    # covariances) lowers to no custom call, so nothing in it can fan out into
    # XLA's intra-op pool and wait there (endostate.estimate.ukf, "Linear algebra")
    from endostate.estimate import endoscope as E
    from endostate.sim.world import WorldConfig, draw_world, simulate_run

    cfg = WorldConfig(duration_scale=0.01)
    log = simulate_run(5, draw_world(0, model, 1, cfg), 0, cfg).log
    params = E.model_params(model)
    prep = E.prepare_inputs(log, params)
    text = E._estimate_jit.lower(prep.inputs, params, smooth=True, full_cov=True,
                                 gate_prob=E._gate(params), output_stride=1).as_text()
    assert "custom_call" not in text, [ln for ln in text.splitlines() if "custom_call" in ln][:3]
