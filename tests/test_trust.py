"""Trust boundaries (DESIGN 10): every hostile or careless input of issue 13 ends
in one line and exit 2, or in a finite (and, where implausible, flagged) result."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from endostate import io
from endostate.calibrate.features import cache_folder
from endostate.calibrate.predict import OUTPUT_COLUMNS, predict_campaign
from endostate.report import figures as fg
from endostate.report import page as pg
from trust_support import (assert_one_line_error, copy_campaign,
                           no_temporaries, posterior_dataset, run_cli, write_posterior)

SRC = str(Path(__file__).resolve().parents[1] / "src")


@pytest.fixture()
def base(trust_base):
    return trust_base


def _edit_runs(root: Path, fn) -> None:
    runs = pd.read_csv(root / "runs.csv", dtype={"run_id": str, "batch": str, "log": str})
    fn(runs)
    runs.to_csv(root / "runs.csv", index=False)


def _set(row, col, value):
    def edit(runs):
        runs[col] = runs[col].astype(object)
        runs.loc[row, col] = value
    return edit


# --- 1. a campaign is a folder --------------------------------------------------

@pytest.mark.parametrize("kind", ["dotdot", "absolute", "symlink"])
def test_log_outside_the_campaign_is_refused(base, tmp_path, capsys, kind):
    root0, post, _ = base
    root = copy_campaign(root0, tmp_path / "a" / "b" / "camp")
    outside = tmp_path / "outside"
    outside.mkdir()
    secret = outside / "secret.parquet"
    secret.write_bytes((root / "logs" / "r01.parquet").read_bytes())
    if kind == "dotdot":
        ref = "../../../outside/secret.parquet"
    elif kind == "absolute":
        ref = str(secret)
    else:
        (root / "logs" / "link.parquet").symlink_to(secret)
        ref = "logs/link.parquet"
    _edit_runs(root, _set(0, "log", ref))
    out = tmp_path / "p.csv"
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", out], capsys)
    assert_one_line_error(rc, err, "runs.csv", "row 1", "outside" if kind != "absolute"
                          else "absolute", "--logs-outside")
    assert not out.exists()
    # the documented option reads it
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", out,
                          "--logs-outside"], capsys)
    assert rc == 0, err
    assert np.isfinite(pd.read_csv(out)["mass_q50_mg"]).all()


def test_unsafe_run_id_or_batch_is_refused(base, tmp_path, capsys):
    root0, post, _ = base
    for i, (col, value) in enumerate([("run_id", "../../../outside/secret"),
                                      ("run_id", r"$\undefinedcmd{x}$"),
                                      ("run_id", "<img src=x onerror=alert(1)>"),
                                      ("run_id", "=HYPERLINK(\"http://x\")"),
                                      ("run_id", "-2+3"), ("run_id", ".hidden"),
                                      ("batch", "b 1"), ("run_id", "r" * 65)]):
        root = copy_campaign(root0, tmp_path / f"c{i}")
        _edit_runs(root, _set(1, col, value))
        out = tmp_path / f"rep{i}"
        rc, _, err = run_cli(["report", root, "--posterior", post, "--out", out, "--quiet"],
                             capsys)
        assert_one_line_error(rc, err, "runs.csv", "row 2", f"column '{col}'", "safe name")
        assert not out.exists()


def test_log_name_too_long_and_log_that_is_a_folder(base, tmp_path, capsys):
    root0, post, _ = base
    root = copy_campaign(root0, tmp_path / "long")
    _edit_runs(root, _set(0, "log", "logs/" + "x" * 300 + ".csv"))
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", tmp_path / "p.csv"],
                         capsys)
    assert_one_line_error(rc, err, "row 1", "304 bytes")
    root = copy_campaign(root0, tmp_path / "dir")
    (root / "logs" / "folder.csv").mkdir()
    _edit_runs(root, _set(2, "log", "logs/folder.csv"))
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", tmp_path / "p.csv"],
                         capsys)
    assert_one_line_error(rc, err, "row 3", "is a folder")
    # the same for a log given to filter
    rc, _, err = run_cli(["filter", "logs/" + "y" * 300 + ".csv", "--method", "paper"], capsys)
    assert_one_line_error(rc, err, "304 bytes")
    rc, _, err = run_cli(["filter", root / "logs" / "folder.csv", "--method", "paper",
                          "--out", tmp_path / "f.csv"], capsys)
    assert_one_line_error(rc, err, "is a folder")


def test_line_breaks_and_escapes_in_a_value_stay_on_one_line(base, tmp_path, capsys):
    root0, post, _ = base
    root = copy_campaign(root0, tmp_path / "camp")
    _edit_runs(root, _set(0, "log", "logs/a\nb\x1b[31m.csv"))
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", tmp_path / "p.csv"],
                         capsys)
    assert_one_line_error(rc, err, "row 1", "logs/a\\nb\\x1b[31m.csv", "not found")
    assert "\x1b" not in err


# --- 2. writes that cannot leave a mixed campaign ---------------------------------

def _tree(root: Path) -> dict:
    """Every file under root by its relative path, as a digest (a failed comparison stays short)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _simulate_process(out: Path, seed: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=SRC, MPLBACKEND="Agg")
    # a test run started in the background by a shell without job control has SIGINT
    # ignored, and an ignored signal stays ignored in the child (Python then keeps it so):
    # a handler here is reset to the default at exec, so the child takes Ctrl-C
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen([sys.executable, "-m", "endostate", "simulate", str(out),
                                 "--runs", "30", "--batches", "1", "--seed", str(seed),
                                 "--quiet"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    finally:
        signal.signal(signal.SIGINT, previous)


def _wait_for_logs(parent: Path, proc: subprocess.Popen, n: int, timeout_s: float = 120.0):
    """Wait until a staging folder beside the campaign holds n logs."""
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        for stage in parent.glob(io.TEMP_MARK + "*.stage"):
            logs = stage / "logs"
            if logs.is_dir() and len([p for p in logs.iterdir()
                                      if not p.name.startswith(io.TEMP_MARK)]) >= n:
                return stage
        if proc.poll() is not None:
            raise AssertionError(f"simulate ended early: {proc.communicate()}")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("no staged logs appeared")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_simulate_killed_over_a_campaign_leaves_the_old_one(base, tmp_path, sig):
    root0, _, _ = base
    camp = copy_campaign(root0, tmp_path / "camp", cache=False)
    (camp / "README.md").write_text("notes")
    before = _tree(camp)
    proc = _simulate_process(camp, seed=99)
    _wait_for_logs(tmp_path, proc, 2)
    # 28 runs still to simulate: the signal lands while the new campaign is staged (with 3
    # runs a quiet machine could finish, and replace the old campaign, before the signal)
    assert proc.poll() is None, "simulate finished before it could be killed"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert _tree(camp) == before  # the old campaign, whole and unmixed
    io.read_campaign(camp)
    if sig != signal.SIGKILL:
        code, word = (143, "terminated") if sig == signal.SIGTERM else (130, "interrupted")
        assert proc.returncode == code, err
        assert err.decode().strip().splitlines() == [f"endostate simulate: {word}"]
        no_temporaries(tmp_path)
    else:
        assert list(tmp_path.glob(io.TEMP_MARK + "*"))  # a stale stage of the killed process
        # the next write sweeps it; the new campaign replaces the old one whole
        from endostate.sim.world import simulate_campaign
        from trust_support import TINY

        simulate_campaign(camp, n_runs=3, n_batches=1, seed=7, config=TINY, progress=False)
        no_temporaries(tmp_path)
        runs = io.read_campaign(camp).runs
        assert list(runs["run_id"]) == ["r01", "r02", "r03"]
        assert sorted(p.name for p in (camp / "logs").iterdir()) == [
            "r01.parquet", "r02.parquet", "r03.parquet"]
        assert (camp / "README.md").read_text() == "notes"  # other entries are kept


def test_stale_temporary_file_of_a_dead_process_is_swept(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"{io.TEMP_MARK}{dead.pid}-t.csv.abcd1234.tmp.csv"
    stale.write_text("half")
    mine = tmp_path / f"{io.TEMP_MARK}{os.getpid()}-t.csv.live0001.tmp.csv"
    mine.write_text("being written")  # e.g. by another thread of this process
    io.write_table(pd.DataFrame({"a": [1.0]}), tmp_path / "t.csv")
    assert not stale.exists() and mine.exists()
    assert (tmp_path / "t.csv").read_text() == "a\n1.0\n"


def test_sigterm_handler_is_installed_by_main_only():
    handler = signal.getsignal(signal.SIGTERM)
    import endostate.cli  # noqa: F401  importing changes nothing
    assert signal.getsignal(signal.SIGTERM) is handler
    with pytest.raises(SystemExit):
        endostate.cli.main(["--help"])
    assert signal.getsignal(signal.SIGTERM) is handler


def test_output_paths_are_checked_before_any_work(base, tmp_path, capsys, monkeypatch):
    root0, post, _ = base
    root = copy_campaign(root0, tmp_path / "camp")
    import endostate.calibrate.fit as fit
    import endostate.calibrate.predict as predict
    import endostate.demo as demo
    import endostate.estimate.run as run
    import endostate.report.build as build
    import endostate.validation.coverage as coverage

    def boom(*a, **k):
        raise AssertionError("computed before checking the output path")
    # the work of each command, patched where the command's module bound the name
    for module, name in [(fit, "campaign_features"), (predict, "campaign_features"),
                         (build, "campaign_features"), (demo, "simulate_campaign"),
                         (run, "read_log"), (coverage, "run_tasks")]:
        monkeypatch.setattr(module, name, boom)
    a_dir = tmp_path / "adir.csv"
    a_dir.mkdir()
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for argv, fragment in [
            (["predict", root, "--posterior", post, "--out", a_dir], "is a folder"),
            (["predict", root, "--posterior", post, "--out", a_file / "p.csv"], "not a folder"),
            (["calibrate", root, "--out", a_dir, "--quiet"], "is a folder"),
            (["report", root, "--posterior", post, "--out", a_file, "--quiet"],
             "not a folder"),
            (["filter", root / "logs" / "r01.parquet", "--out", a_dir, "--method", "paper"],
             "is a folder"),
            (["demo", "--out", a_file, "--quick", "--quiet"], "not a folder"),
            (["coverage", "--out", a_file, "--reps", "1", "--quiet"], "not a folder"),
            (["coverage", "--batches", "--calibrate", "--out", tmp_path / "c", "--quiet"],
             "--calibrate")]:
        rc, _, err = run_cli(argv, capsys)
        assert_one_line_error(rc, err, fragment)
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        rc, _, err = run_cli(["predict", root, "--posterior", post, "--out",
                              locked / "p.csv"], capsys)
        assert_one_line_error(rc, err, "not writable")


# --- 3. nothing read is trusted blindly ---------------------------------------------

@pytest.mark.parametrize("edit", ["x1000", "nan"])
def test_edited_feature_cache_is_recomputed(base, tmp_path, edit):
    root0, post, table0 = base
    root = copy_campaign(root0, tmp_path / "camp")
    [path] = cache_folder(root).glob("r02.*.parquet")
    cache = pd.read_parquet(path)
    cache.loc[0, "e_tot_j"] = cache.loc[0, "e_tot_j"] * 1000 if edit == "x1000" else np.nan
    cache.to_parquet(path, index=False)
    table = predict_campaign(root, post, out=tmp_path / "p.csv")
    pd.testing.assert_frame_equal(table, table0)
    fresh = pd.read_parquet(path)  # the entry was rewritten with the true value
    assert fresh.loc[0, "e_tot_j"] == pytest.approx(
        pd.read_parquet(cache_folder(root0) / path.name).loc[0, "e_tot_j"])


def _posterior_variant(tmp_path, name, fn=None, attrs=None):
    idata = posterior_dataset()
    if fn is not None:
        fn(idata.posterior)
    idata.posterior.attrs.update(attrs or {})
    return write_posterior(idata, tmp_path / f"{name}.nc")


def _nan_offset(post):
    post["log_kappa_batch"][0, 3, 1] = np.nan


POSTERIOR_CASES = {
    "nan batch offset": (dict(fn=_nan_offset), "'log_kappa_batch'", "non-finite"),
    "batch_names not JSON": (dict(attrs={"batch_names": "[b1, b2"}), "'batch_names'",
                             "not valid JSON"),
    "batch_names a number": (dict(attrs={"batch_names": "3"}), "'batch_names'", "list"),
    "batch_names unsafe": (dict(attrs={"batch_names": json.dumps(["b1", "<b>"])}),
                           "'batch_names'", "safe name"),
    "config not JSON": (dict(attrs={"config": "{"}), "'config'", "not valid JSON"),
    "config wrong type": (dict(attrs={"config": json.dumps({
        "n_batches": "2", "n_harmonics": 3, "use_alpha2": False, "energy_uncertainty": False,
        "band_uncertainty": False, "centred_batches": False})}), "'n_batches'", "whole number"),
    "config a list": (dict(attrs={"config": "[1, 2]"}), "'config'", "keys"),
    "config wrong batches": (dict(attrs={"config": json.dumps({
        "n_batches": 3, "n_harmonics": 3, "use_alpha2": False, "energy_uncertainty": False,
        "band_uncertainty": False, "centred_batches": False})}), "n_batches 3", "2 batch"),
    "missing variable": (dict(fn=lambda p: p.__delitem__("sigma_run")), "'sigma_run'",
                         "lacks"),
}


@pytest.mark.parametrize("case", sorted(POSTERIOR_CASES))
def test_bad_posterior_is_one_line(base, tmp_path, capsys, case):
    root, _, _ = base
    kwargs, *fragments = POSTERIOR_CASES[case]
    post = _posterior_variant(tmp_path, "bad", **kwargs)
    out = tmp_path / "p.csv"
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", out], capsys)
    assert_one_line_error(rc, err, str(post), *fragments)
    assert not out.exists()


def test_posterior_with_a_corrupted_chunk_is_one_line(base, tmp_path, capsys):
    import h5py

    root, post, _ = base
    with h5py.File(post, "r") as f:  # where the compressed data of one variable lie
        info = f["posterior/log_kappa_batch"].id.get_chunk_info(0)
    data = bytearray(post.read_bytes())
    data[info.byte_offset:info.byte_offset + info.size] = b"\xff" * info.size
    bad = tmp_path / "corrupt.nc"
    bad.write_bytes(bytes(data))
    import arviz as az
    az.from_netcdf(str(bad), engine="h5netcdf")  # opens: only reading the chunk fails
    rc, _, err = run_cli(["predict", root, "--posterior", bad, "--out", tmp_path / "p.csv"],
                         capsys)
    assert_one_line_error(rc, err, str(bad), "not a readable posterior", "read")
    truncated = tmp_path / "truncated.nc"
    truncated.write_bytes(bytes(data[: len(data) // 3]))
    rc, _, err = run_cli(["predict", root, "--posterior", truncated, "--out",
                          tmp_path / "p.csv"], capsys)
    assert_one_line_error(rc, err, str(truncated), "not a readable posterior")


@pytest.mark.parametrize("col, value, fragment", [
    ("spindle_rpm", 1e12, "'spindle_rpm': 1e+12 rpm is outside the plausible range"),
    ("tool_diameter_mm", 1e12, "'tool_diameter_mm': 1e+12 mm is outside"),
    ("spindle_rpm", -5000, "'spindle_rpm': -5000 rpm is outside"),
    ("mass_before_g", -75.0, "'mass_before_g': -75 g is outside"),
    ("mass_after_g", -1.0, "'mass_after_g': -1 g is outside"),
    ("mass_before_g", 0.0, "'mass_before_g': 0 g is outside"),
])
def test_implausible_runs_values_are_refused(base, tmp_path, capsys, col, value, fragment):
    root0, post, _ = base
    root = copy_campaign(root0, tmp_path / "camp")
    _edit_runs(root, _set(1, col, value))
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", tmp_path / "p.csv"],
                         capsys)
    assert_one_line_error(rc, err, "runs.csv", "row 2", fragment)


def test_prediction_above_the_coupon_mass_is_flagged_and_finite(base, tmp_path, capsys):
    root, _, table0 = base
    # kappa 1e7 mg/J: every weighed run's median is far above its 75 g coupon
    post = write_posterior(posterior_dataset(kappa_mg_per_j=1e7), tmp_path / "huge.nc")
    out = tmp_path / "p.csv"
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", out], capsys)
    assert rc == 0, err
    table = pd.read_csv(out, keep_default_na=False)
    assert list(table.columns) == OUTPUT_COLUMNS
    assert np.isfinite(table.drop(columns=["run_id", "flag"]).to_numpy(float)).all()
    weighed = table["run_id"].isin(["r01", "r02", "r03"])
    assert (table.loc[weighed, "flag"] == "median above the coupon's mass").all()
    assert (table.loc[~weighed, "flag"] == "").all()  # r04: no coupon mass known
    assert [ln for ln in err.splitlines() if ln.startswith("WARNING")] == [
        f"WARNING: run r0{i}: median above the coupon's mass" for i in (1, 2, 3)]
    assert (table0["flag"] == "").all()


# --- 4. text that reaches a viewer ---------------------------------------------------

def test_markdown_and_csv_text_are_neutralised(tmp_path):
    md = pg.md_escape("<script>alert(1)</script> [x](javascript:y) `code` *b* | c")
    assert "<" not in md and ">" not in md and "](" not in md and "`" not in md.replace(
        "\\`", "")
    table = pg.markdown_table(pd.DataFrame({"run": ["a|<b>"], "v": [1.5]}))
    assert table.splitlines()[2] == "| a\\|&lt;b&gt; | 1.5 |"
    path = io.write_table(pd.DataFrame({"run_id": ["=1+2", "+x", "-y", "@z", "ok"],
                                        "v": [-1.0, 1.0, 2.0, 3.0, 4.0]}), tmp_path / "t.csv")
    back = pd.read_csv(path)
    assert list(back["run_id"]) == ["'=1+2", "'+x", "'-y", "'@z", "ok"]
    assert list(back["v"]) == [-1.0, 1.0, 2.0, 3.0, 4.0]  # numbers are left alone


def test_figure_labels_are_not_mathtext():
    t = np.linspace(0, 1, 20)
    tr = fg.RunTrace(r"$\undefinedcmd{x}$", "$b$", t, t, 0.1 + 0 * t, (0.2, 0.8))
    png = fg.run_grid_figure([tr], "force (N)")  # mathtext would raise on the command
    assert png[:4] == b"\x89PNG"
    png = fg.energy_figure([r"$\undefinedcmd{x}$"], {"useful E_s": np.ones(1)},
                           np.ones((2, 1)), np.ones((2, 1)))
    assert png[:4] == b"\x89PNG"
    import matplotlib as mpl
    assert mpl.rcParams["text.usetex"] is False  # global settings untouched


# --- 5. size caps ---------------------------------------------------------------------

def test_huge_sparse_files_are_refused_before_reading(base, tmp_path, capsys):
    root0, post, _ = base
    big = tmp_path / "big.csv"
    with open(big, "wb") as fh:
        fh.write(b"t_s,delta_mm,fcell_n\n")
        fh.truncate(2 << 30)  # 2 GiB, sparse: no disk used
    import resource

    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    rc, _, err = run_cli(["filter", big, "--method", "paper", "--out", tmp_path / "f.csv"],
                         capsys)
    assert_one_line_error(rc, err, "2048 MiB is above the cap of 512 MiB")
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak_kib
    assert grown_kib < 200 * 1024, grown_kib  # the 2 GiB were never read
    root = copy_campaign(root0, tmp_path / "camp")
    os.replace(big, root / "logs" / "big.csv")
    _edit_runs(root, _set(0, "log", "logs/big.csv"))
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", tmp_path / "p.csv"],
                         capsys)
    assert_one_line_error(rc, err, "row 1", "above the cap")
    with open(root / "runs.csv", "r+b") as fh:
        fh.truncate(64 << 20)
    rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", tmp_path / "p.csv"],
                         capsys)
    assert_one_line_error(rc, err, "runs.csv", "above the cap of 16 MiB")
    assert time.perf_counter() - t0 < 60  # refused from the size, not after reading


# --- 6. calibrate with one chain --------------------------------------------------------

def test_one_chain_diagnostics_without_all_nan_warning():
    from endostate.calibrate.fit import diagnostic_warnings, diagnostics_table

    idata = posterior_dataset(chains=1, draws=40)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        table = diagnostics_table(idata)
    assert table["r_hat_max"].isna().all()
    assert np.isfinite(table["ess_bulk_min"]).all()
    notes = diagnostic_warnings(table, 0, np.ones(1), 1)
    assert any("one chain" in n for n in notes)


@pytest.mark.slow
def test_one_chain_calibrate_without_runtime_warning(base, tmp_path, capsys):
    root0, _, _ = base
    root = copy_campaign(root0, tmp_path / "camp")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        rc, out, err = run_cli(["calibrate", root, "--chains", "1", "--draws", "20",
                                "--warmup", "20", "--method", "paper", "--quiet",
                                "--out", tmp_path / "p.nc"], capsys)
    assert rc == 0, err
    assert "RuntimeWarning" not in err and "All-NaN" not in err
    assert "WARNING: one chain: R-hat cannot check convergence" in err
    assert (tmp_path / "p.nc").is_file()


def test_damaged_posterior_header_gives_one_line_in_a_real_process(base, tmp_path):
    """h5netcdf's failed File prints "Exception ignored" when collected; the command
    still shows one line (checked in a separate process: that is where it prints)."""
    root, post, _ = base
    data = bytearray(post.read_bytes())
    data[100:120] = b"\x00" * 20  # the root group's object header
    bad = tmp_path / "bad.nc"
    bad.write_bytes(bytes(data))
    env = dict(os.environ, PYTHONPATH=SRC, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-m", "endostate", "predict", str(root),
                           "--posterior", str(bad), "--out", str(tmp_path / "p.csv")],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "not a readable posterior" in proc.stderr
