"""Run features on Dask (``endostate features``, endostate.parallel.run_tasks).

The cluster tests start a real one: a ``dask scheduler`` and two
``dask worker --nthreads 1 --no-nanny`` processes on localhost (ports chosen by
the OS, found through a scheduler file), stopped at the end of the module.
The campaigns are tiny and use the paper's method (no UKF to compile in
every worker); the UKF's equality with the single-process path is measured by
benchmarks/bench_fleet.py (BENCHMARKS.md: bit for bit with the workers' XLA
threading, 2e-13 at most from XLA's default threads).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest

import endostate.calibrate.features as feat
from endostate import io
from endostate.cli import main
from endostate.errors import EndostateInputError
from endostate.parallel import WORKER_ENV, is_failure, run_tasks
from endostate.sim.world import WorldConfig, simulate_campaign

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("fleet")

SRC = str(Path(__file__).resolve().parents[1] / "src")
TESTS = str(Path(__file__).resolve().parent)
TINY = WorldConfig(duration_scale=0.1)


def _cache(root: Path) -> pd.DataFrame:
    """Every per-run cache file of a campaign, one row each, by file name."""
    files = sorted(feat.cache_folder(root).glob("*.parquet"))
    df = pd.concat([pd.read_parquet(p) for p in files], ignore_index=True)
    df.index = [p.name for p in files]
    return df


def _campaign(root: Path, n_runs: int, seed: int) -> Path:
    simulate_campaign(root, n_runs=n_runs, n_batches=2, seed=seed, config=TINY, progress=False)
    return root


def _reference(root: Path, tmp: Path, model) -> pd.DataFrame:
    """The single-process cache of a copy of the campaign."""
    import shutil

    copy = tmp / f"{root.name}_single"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns(".endostate_cache"))
    feat.campaign_features(io.read_campaign(copy), model, method="paper")
    return _cache(copy)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """(address, {worker name: Popen}) of a scheduler and two single-thread workers."""
    top = tmp_path_factory.mktemp("cluster")
    sfile = top / "scheduler.json"
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + TESTS, **WORKER_ENV)
    common = ["--no-dashboard", "--host", "127.0.0.1"]
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--port", "0",
                               "--scheduler-file", str(sfile), *common], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    workers = {}
    try:
        for name in ("w1", "w2"):
            workers[name] = subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", "--scheduler-file", str(sfile),
                 "--nthreads", "1", "--no-nanny", "--name", name, "--death-timeout", "60",
                 "--local-directory", str(top / name), *common],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs += workers.values()
        from distributed import Client

        deadline = time.monotonic() + 60
        while not sfile.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sfile.read_text())["address"]
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        yield address, workers
    finally:
        # the workers first, then the scheduler; a process still up 5 s after SIGTERM
        # is killed (in the whole suite one outlived a 20 s wait: 21 s of teardown)
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_run_tasks_on_a_local_cluster_and_in_process():
    """Tasks come back by name; a failure comes back as a record, not an exception."""
    tasks = [("a", pow, (2, 5)), ("b", pow, (3, 2)), ("c", pow, ("x", 2))]
    for scheduler in ("synchronous", "threads", None):
        got = {}
        run_tasks(tasks, got.__setitem__, scheduler=scheduler, n_workers=1)
        assert got["a"] == 32 and got["b"] == 9, scheduler
        assert is_failure(got["c"]) and got["c"]["error"].startswith("TypeError"), scheduler


def test_threads_run_tasks_at_once_and_an_on_result_error_stops_the_rest():
    """Two threads: two tasks that wait for each other both finish (they ran at
    once); an exception in on_result propagates and the tasks not yet started
    never run."""
    import threading

    barrier = threading.Barrier(2, timeout=30)
    got = {}
    run_tasks([(n, barrier.wait, ()) for n in "ab"], got.__setitem__, scheduler="threads",
              n_workers=2)
    assert sorted(got) == ["a", "b"] and not any(is_failure(v) for v in got.values())

    started = []

    def task(i):
        started.append(i)
        time.sleep(0.05)
        return i

    def stop(name, result):
        raise KeyError("stop")

    with pytest.raises(KeyError):
        run_tasks(((str(i), task, (i,)) for i in range(50)), stop, scheduler="threads",
                  n_workers=2)
    # at most the first IN_FLIGHT_PER_WORKER x 2 were submitted, no more started later
    assert len(started) <= 4


def test_thread_map_keeps_the_items_order_and_raises_a_tasks_error():
    """Results in the items' order whatever order they finish in; on_each sees every
    one as it arrives; a task's bad-input error comes back as its one line."""
    from endostate.parallel import thread_map

    def slow_first(x):
        time.sleep(0.2 if x == 0 else 0.0)
        return x * x

    seen = []
    assert thread_map(slow_first, [0, 1, 2, 3], 2, on_each=lambda k, r: seen.append(k)) \
        == [0, 1, 4, 9]
    assert sorted(seen) == [0, 1, 2, 3] and seen[0] != 0

    def bad(x):
        raise EndostateInputError("row 3", "expected a number")

    with pytest.raises(EndostateInputError, match="row 3: expected a number"):
        thread_map(bad, [1, 2], 2)


def test_ukf_features_in_threads_equal_one_after_the_other(tmp_path, model):
    """The UKF's run features from two threads of this process equal the
    one-after-the-other path bit for bit (the same programs on the same inputs)."""
    import shutil

    root = _campaign(tmp_path / "camp", 3, seed=23)
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    one = feat.campaign_features(io.read_campaign(root), model, method="ukf",
                                 scheduler="synchronous")
    two = feat.campaign_features(io.read_campaign(copy), model, method="ukf",
                                 scheduler="threads", n_workers=2)
    pd.testing.assert_frame_equal(one, two, check_exact=True)
    assert sorted(p.name for p in feat.cache_folder(copy).glob("*.parquet")) == \
        sorted(p.name for p in feat.cache_folder(root).glob("*.parquet"))


def test_features_through_a_real_cluster_equal_the_single_process(cluster, tmp_path, capsys,
                                                                  model):
    from concurrent.futures import ThreadPoolExecutor

    address, _ = cluster
    root = _campaign(tmp_path / "camp", 4, seed=21)
    with ThreadPoolExecutor(1) as pool:  # the reference compiles while the workers do
        reference = pool.submit(_reference, root, tmp_path, model)
        rc = main(["features", str(root), "--scheduler", address, "--method", "paper",
                   "--quiet"])
        ref = reference.result()
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "runs=4 computed=4 cached=0 method=paper" in out
    got = _cache(root)
    # the same files (the same keys) and the same values, bit for bit
    pd.testing.assert_frame_equal(got, ref, check_exact=True)
    assert main(["features", str(root), "--scheduler", address, "--method", "paper",
                 "--quiet"]) == 0
    assert "computed=0 cached=4" in capsys.readouterr().out


def test_a_worker_killed_mid_campaign_leaves_every_run_done_once(cluster, tmp_path, model,
                                                                 monkeypatch):
    """The first result kills the worker that has the most tasks in hand (SIGKILL, no
    nanny to restart it); Dask reruns its tasks on the other worker. Each task waits
    fleet_support.TASK_DELAY_S first, so the workers still hold tasks at the first result
    (the paper's method on a tiny log takes milliseconds: all four tasks in flight could
    end before the scheduler is asked)."""
    from distributed import Client

    from fleet_support import slow_run_features

    address, workers = cluster
    root = _campaign(tmp_path / "camp", 8, seed=22)
    writes = Counter()
    killed = []
    real = feat.write_cached_run
    client = Client(address, timeout=30)  # connected before the first result

    def counting(path, rec, cols):
        writes[rec["run_id"]] += 1
        if not killed:
            busy = {info["name"]: len(client.processing().get(addr, ()))
                    for addr, info in client.scheduler_info(n_workers=-1)["workers"].items()}
            name = max(sorted(busy), key=busy.get)
            workers[name].kill()
            workers[name].wait(timeout=30)
            killed.append((name, busy))
        return real(path, rec, cols)

    monkeypatch.setattr(feat, "compute_run_features", slow_run_features)
    monkeypatch.setattr(feat, "write_cached_run", counting)
    try:
        result = feat.fill_feature_caches([root], method="paper", scheduler=address,
                                          progress=False)
    finally:
        client.close()
    assert killed and killed[0][1][killed[0][0]] >= 1, killed  # it had work when it died
    assert result.computed == 8 and result.reused == 0
    assert dict(writes) == {f"r{i:02d}": 1 for i in range(1, 9)}
    pd.testing.assert_frame_equal(_cache(root), _reference(root, tmp_path, model),
                                  check_exact=True)


def test_an_interrupted_job_resumes_with_the_runs_not_written(tmp_path, model, monkeypatch):
    """In this process: two runs written, then an interrupt; the next job (this campaign
    and another, one pool of tasks) computes only what is missing."""
    root = _campaign(tmp_path / "camp", 4, seed=23)
    other = _campaign(tmp_path / "other", 2, seed=24)
    camp = io.read_campaign(root)
    real = feat.write_cached_run
    done = []

    def interrupt_after_two(path, rec, cols):
        if len(done) == 2:
            raise KeyboardInterrupt
        done.append(rec["run_id"])
        return real(path, rec, cols)

    monkeypatch.setattr(feat, "write_cached_run", interrupt_after_two)
    with pytest.raises(KeyboardInterrupt):
        feat.campaign_features(camp, model, method="paper")
    assert sorted(p.name.split(".")[0] for p in feat.cache_folder(root).glob("*")) == done
    monkeypatch.setattr(feat, "write_cached_run", real)
    result = feat.fleet_features([camp, io.read_campaign(other)], model, method="paper")
    assert result.computed == 2 + 2 and result.reused == 2
    assert [len(t) for t in result.tables] == [4, 2]
    assert list(result.tables[1]["run_id"]) == ["r01", "r02"]
    with pytest.raises(EndostateInputError, match="campaign given twice"):
        feat.fill_feature_caches([root, root / "." / ".." / "camp"], method="paper")
    assert not any(p.name.startswith(io.TEMP_MARK) for p in feat.cache_folder(root).iterdir())
