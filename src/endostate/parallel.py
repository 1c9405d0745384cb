"""Independent tasks on a Dask cluster, or in this process (coverage replications, run features).

:func:`run_tasks` sends tasks ``(name, fn, args)`` to workers and hands each
result to a callback in this process as it arrives (the callback writes it:
workers need endostate installed, not the caller's files). Where they run:

- ``scheduler=None`` or ``"local"``: a ``distributed.LocalCluster`` of
  ``n_workers`` processes with one thread each (:data:`WORKER_ENV`: XLA
  single-threaded too, so workers on a machine's cores do not fight over
  threads), started for the call and closed after it; none is started when
  there is nothing to run;
- ``scheduler="tcp://host:port"`` (any address ``distributed.Client`` takes):
  an existing cluster;
- ``scheduler="synchronous"``: one task after the other in this process (no
  Dask, no worker set-up: the caller's JAX configuration is used);
- ``scheduler="threads"``: a pool of ``n_workers`` threads in this process
  (no Dask, no set-up, the caller's JAX configuration; the results equal
  "synchronous" bit for bit). JAX releases the GIL while a compiled program
  runs, and the filter calls no kernel that re-enters XLA's thread pool
  (BENCHMARKS.md, "The XLA CPU stall"), so on one machine this is the fastest
  way (1.7-1.9x "synchronous" on 2 cores, with no cluster to start); JAX
  compiles a program once when threads ask for it together.

On a worker every task first calls :func:`enable_compilation_cache`, so all
workers of a machine share one persistent JAX compilation cache (each program
compiled once per machine, not once per worker process) unless
ENDOSTATE_NO_JAX_CACHE=1 is in the worker's environment. A task that raises
comes back as ``{"error": ...}`` (:func:`safe_call`), so one failure does not
stop the others; Dask itself reruns the tasks of a worker that dies. Tasks are
taken from their iterable as slots free up (at most ``2 x workers`` in flight),
so a caller can read each task's input when it is submitted, not all at once.
"""

from __future__ import annotations

import logging
import os
import traceback
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from typing import Any, Callable, Iterable

import jax
from tqdm.auto import tqdm

from endostate.errors import EndostateInputError, whole_number

#: Environment of LocalCluster workers: one thread for XLA and BLAS each.
WORKER_ENV = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
              "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: Tasks in flight per worker (one running, one queued so a worker never waits).
IN_FLIGHT_PER_WORKER = 2

Task = tuple[str, Callable, tuple]


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache, unless it is set or disabled.

    Compiling the sampler takes most of a first calibration (about 33 s of
    it cold against 15 s warm for 27 runs on 2 cores, a development measurement),
    and compiling the filter most of a worker's first run; the compiled
    programs depend only on the data's shapes and the model's switches, so a
    disk cache makes every later process fast. Uses JAX_COMPILATION_CACHE_DIR
    (jax's own setting) if given, else $XDG_CACHE_HOME/endostate/jax (default
    ~/.cache/endostate/jax); set ENDOSTATE_NO_JAX_CACHE=1 to leave it off.
    Returns the folder used (or None). An unwritable folder only costs the
    speed-up (jax warns and carries on).
    """
    if os.environ.get("ENDOSTATE_NO_JAX_CACHE", "").strip() not in ("", "0"):
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return str(current)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(base, "endostate", "jax")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    # also the many small programs of numpyro's eager set-up (about 30 ms each
    # to compile, some 340 a fit)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def check_threads(threads: int | None, tasks: int) -> int:
    """Threads for ``tasks`` tasks: ``threads`` (a whole number >= 1), or one per
    CPU when None; never more than the tasks (and at least 1)."""
    if threads is None:
        threads = os.cpu_count() or 1
    return max(1, min(whole_number(threads, "--threads"), int(tasks)))


def safe_call(fn: Callable, *args) -> Any:
    """``fn(*args)``; an exception comes back as {"error": "Type: message", "traceback": ...}
    (and, for bad input, "input_error": [where, what] to raise it again in the caller)."""
    try:
        return fn(*args)
    except Exception as exc:  # reported to the caller, which decides
        out = {"error": f"{type(exc).__name__}: {exc}",
               "traceback": traceback.format_exc(limit=5)}
        if isinstance(exc, EndostateInputError):
            out["input_error"] = [exc.where, exc.what]
        return out


def worker_call(fn: Callable, *args) -> Any:
    """What a worker runs for a task: the compilation cache on, then :func:`safe_call`."""
    enable_compilation_cache()
    return safe_call(fn, *args)


def is_failure(result: Any) -> bool:
    """Whether a task's result is :func:`safe_call`'s error record."""
    return isinstance(result, dict) and "error" in result and "traceback" in result


def raise_failure(result: dict) -> None:
    """Raise a failed task's error in the caller: bad input as the same one-line
    EndostateInputError, anything else as RuntimeError with the worker's traceback."""
    if "input_error" in result:
        raise EndostateInputError(*result["input_error"])
    raise RuntimeError(f"{result['error']}\n{result['traceback']}")


def run_tasks(tasks: Iterable[Task], on_result: Callable[[str, Any], None],
              scheduler: str | None = None, n_workers: int = 2, progress: bool = False,
              total: int | None = None, desc: str = "tasks", unit: str = "task") -> None:
    """Run tasks (name, fn, args) and hand each result to ``on_result(name, result)``
    in this process, in the order they finish (module docstring: where they run).

    A failed task's result is :func:`safe_call`'s error record; an exception in
    ``on_result`` (or in the ``tasks`` iterable) cancels what is still pending
    and propagates. total: the number of tasks, for the progress bar (and 0
    starts no cluster).
    """
    whole_number(n_workers, "--workers")
    if total == 0:
        return
    bar = tqdm(total=total, desc=desc, unit=unit, disable=not progress)
    try:
        if scheduler == "synchronous":
            for name, fn, args in tasks:
                on_result(name, safe_call(fn, *args))
                bar.update()
            return
        if scheduler == "threads":
            _run_threads(iter(tasks), on_result, int(n_workers), bar)
            return
        _run_dask(iter(tasks), on_result, scheduler, int(n_workers), bar)
    finally:
        bar.close()


def thread_map(fn: Callable, items: Iterable, threads: int, *,
               on_each: Callable[[int, Any], None] | None = None, progress: bool = False,
               desc: str = "tasks", unit: str = "task") -> list:
    """``[fn(x) for x in items]`` on ``threads`` threads of this process (run_tasks'
    "threads"), in the items' order. The first task that raises stops the rest and
    its error is raised here (bad input as its one line, :func:`raise_failure`).
    on_each(k, result): called in this thread as each result arrives (k: the
    item's position), in the order they finish."""
    items = list(items)
    done: dict[int, Any] = {}

    def keep(name: str, result) -> None:
        if is_failure(result):
            raise_failure(result)
        k = int(name)
        done[k] = result
        if on_each is not None:
            on_each(k, result)

    run_tasks(((str(k), fn, (x,)) for k, x in enumerate(items)), keep, scheduler="threads",
              n_workers=threads, progress=progress, total=len(items), desc=desc, unit=unit)
    return [done[k] for k in range(len(items))]


def _run_threads(tasks, on_result, n_threads, bar) -> None:
    """run_tasks on a pool of ``n_threads`` threads of this process: at most
    IN_FLIGHT_PER_WORKER x n_threads tasks submitted, each result handed to
    ``on_result`` in this thread as it finishes."""
    names: dict = {}
    pool = ThreadPoolExecutor(n_threads, thread_name_prefix="endostate-task")

    def fill() -> None:
        while len(names) < IN_FLIGHT_PER_WORKER * n_threads:
            task = next(tasks, None)
            if task is None:
                return
            name, fn, args = task
            names[pool.submit(safe_call, fn, *args)] = name

    try:
        fill()
        while names:
            done, _ = wait(list(names), return_when=FIRST_COMPLETED)
            for fut in done:
                on_result(names.pop(fut), fut.result())
                bar.update()
            fill()
    finally:
        # on an exception, drop what has not started; what runs finishes first
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(tasks, on_result, scheduler, n_workers, bar) -> None:
    from distributed import Client, LocalCluster, as_completed  # heavy, optional: lazy

    first = next(tasks, None)
    if first is None:
        return
    cluster = None
    if scheduler in (None, "local"):
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR,
                               env=WORKER_ENV)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, ValueError, TypeError) as exc:
            raise EndostateInputError("--scheduler", f"cannot reach the Dask scheduler at "
                                                     f"'{scheduler}' ({exc})") from None
    names: dict = {}
    pending = as_completed()

    def submit(task) -> None:
        name, fn, args = task
        fut = client.submit(worker_call, fn, *args, pure=False)
        names[fut] = name
        pending.add(fut)

    def fill() -> None:
        workers = max(1, len(client.scheduler_info(n_workers=-1).get("workers", {})))
        while len(names) < IN_FLIGHT_PER_WORKER * workers:
            task = next(tasks, None)
            if task is None:
                return
            submit(task)

    try:
        submit(first)
        fill()
        for fut in pending:
            name = names.pop(fut)
            on_result(name, fut.result())
            bar.update()
            fill()
    except BaseException:
        client.cancel(list(names))
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
