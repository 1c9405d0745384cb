"""Log and campaign I/O (DESIGN 7): round trips, and one clear line for each bad input."""

import re

import numpy as np
import pandas as pd
import pytest

from endostate import io
from endostate.cli import main
from endostate.errors import EndostateInputError


def good_log_frame(n=50, camera=True):
    t = np.arange(n) * 1e-3
    df = pd.DataFrame({"t_s": t, "delta_mm": 9.0 + 0.01 * np.arange(n),
                       "fcell_n": 3.2 + 0.001 * np.arange(n)})
    if camera:
        cam = np.full(n, np.nan)
        cam[::10] = 50.0
        df["cam_x_mm"], df["cam_y_mm"], df["cam_theta_deg"] = cam, cam, cam
    return df


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_log_round_trip(tmp_path, suffix):
    df = good_log_frame()
    path = io.write_table(df, tmp_path / f"log{suffix}")
    log = io.read_log(path)
    np.testing.assert_array_equal(log.t_s, df["t_s"])
    assert log.has_camera.sum() == 5 and log.camera.shape == (50, 3)
    io.write_log(log, tmp_path / f"again{suffix}")
    np.testing.assert_array_equal(io.read_log(tmp_path / f"again{suffix}").delta_mm, log.delta_mm)


def test_log_without_camera_columns(tmp_path):
    path = io.write_table(good_log_frame(camera=False), tmp_path / "log.csv")
    assert not io.read_log(path).has_camera.any()


def _bad_csv(tmp_path, mutate):
    path = tmp_path / "bad.csv"
    text = good_log_frame().to_csv(index=False)
    path.write_text(mutate(text))
    return path


def _replace_line(text, k, f):
    lines = text.splitlines()
    lines[k] = f(lines[k])
    return "\n".join(lines) + "\n"


BAD_LOGS = {
    "missing column": (lambda s: s.replace("fcell_n", "force"), r"missing column 'fcell_n'"),
    "time backwards": (lambda s: _replace_line(s, 5, lambda l: "0.001" + l[l.index(","):]),
                       r"row 5, column 't_s': time must increase"),
    "text in number": (lambda s: _replace_line(s, 3, lambda l: l.replace(l.split(",")[1], "abc", 1)),
                       r"row 3, column 'delta_mm': expected a number, got 'abc'"),
    "empty file": (lambda s: "", r"empty file"),
    "header only": (lambda s: s.splitlines()[0] + "\n", r"no data rows"),
    "nan in required": (lambda s: _replace_line(s, 7, lambda l: ",".join(
        [p if i != 2 else "" for i, p in enumerate(l.split(","))])),
                        r"row 7, column 'fcell_n': missing value"),
}


@pytest.mark.parametrize("case", sorted(BAD_LOGS))
def test_bad_log_one_line_from_library_and_cli(tmp_path, capsys, case):
    mutate, message = BAD_LOGS[case]
    path = _bad_csv(tmp_path, mutate)
    with pytest.raises(EndostateInputError) as info:
        io.read_log(path)
    assert re.search(message, str(info.value)), str(info.value)
    out = tmp_path / "out.csv"
    assert main(["filter", str(path), "--method", "paper", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "bad.csv" in err and re.search(message, err), err
    assert not out.exists() and not list(tmp_path.glob(".out.csv*"))


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    path = tmp_path / "t.csv"
    io.write_table(pd.DataFrame({"a": [1]}), path)
    before = path.read_bytes()

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with io.atomic_path(path) as tmp:
            tmp.write_text("half")
            raise Boom
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]


def make_campaign(root, n=3, overrides=None):
    (root / "logs").mkdir(parents=True)
    rows = []
    for i in range(n):
        io.write_table(good_log_frame(), root / "logs" / f"r{i}.csv")
        rows.append({"run_id": f"r{i}", "batch": "b1", "log": f"logs/r{i}.csv",
                     "spindle_rpm": 5000, "tool_diameter_mm": 3.0, "grind_start_s": 0.01,
                     "grind_end_s": 0.04, "mass_before_g": 75.0, "mass_after_g": 74.999})
    runs = pd.DataFrame(rows).astype(object)
    for (row, col), value in (overrides or {}).items():
        runs.loc[row, col] = value
    runs.to_csv(root / "runs.csv", index=False)
    return root


def test_campaign_reads(tmp_path):
    root = make_campaign(tmp_path / "c")
    c = io.read_campaign(root)
    assert list(c.runs["run_id"]) == ["r0", "r1", "r2"] and len(c.weighed) == 3
    assert c.log_path("r1") == root / "logs" / "r1.csv"


def test_campaign_run_to_predict_has_no_weighings(tmp_path):
    root = make_campaign(tmp_path / "c", overrides={(2, "mass_before_g"): np.nan, (2, "mass_after_g"): np.nan})
    assert len(io.read_campaign(root).weighed) == 2


BAD_CAMPAIGNS = {
    "missing log": ({(1, "log"): "logs/missing.csv"}, r"row 2, run 'r1': log file 'logs/missing.csv' not found"),
    "mass after above before": ({(0, "mass_after_g"): 75.1}, r"row 1, run 'r0': mass_after_g \(75.1\) is above"),
    "one weighing": ({(0, "mass_after_g"): np.nan}, r"row 1: give both mass_before_g and mass_after_g"),
    "text in rpm": ({(2, "spindle_rpm"): "fast"}, r"row 3, column 'spindle_rpm': expected a number"),
    "duplicate id": ({(2, "run_id"): "r0"}, r"row 3, column 'run_id': duplicate run id 'r0'"),
    "window reversed": ({(0, "grind_end_s"): 0.0}, r"row 1: grind_end_s"),
}


@pytest.mark.parametrize("case", sorted(BAD_CAMPAIGNS))
def test_bad_campaign_one_line(tmp_path, case):
    overrides, message = BAD_CAMPAIGNS[case]
    root = make_campaign(tmp_path / "c", overrides=overrides)
    with pytest.raises(EndostateInputError) as info:
        io.read_campaign(root)
    text = str(info.value)
    assert "\n" not in text and "runs.csv" in text and re.search(message, text), text


def test_campaign_missing_column_and_folder(tmp_path):
    root = make_campaign(tmp_path / "c")
    pd.read_csv(root / "runs.csv").drop(columns="batch").to_csv(root / "runs.csv", index=False)
    with pytest.raises(EndostateInputError, match=r"missing column 'batch'"):
        io.read_campaign(root)
    with pytest.raises(EndostateInputError, match="campaign folder not found"):
        io.read_campaign(tmp_path / "nowhere")


# --- spans, sizes and faults of issue 9 ---------------------------------------

def _plausible_log(n=1500):
    """n samples at 1 kHz, the scope free (no tip force) at 100 deg (model values)."""
    t = np.arange(n) * 1e-3
    delta = np.full(n, 5.77 * np.deg2rad(100.0))
    fcell = 0.3531 * delta - 0.02672
    rng = np.random.default_rng(0)
    return pd.DataFrame({"t_s": t, "delta_mm": delta + 0.01 * rng.standard_normal(n),
                         "fcell_n": fcell + 0.05 * rng.standard_normal(n)})


def _cli_one_line(capsys, args, *needles):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert re.search(needle, err), (needle, err)
    return err


@pytest.mark.parametrize("last_t", [1e6, 1e12])
@pytest.mark.parametrize("method", ["ukf", "paper"])
def test_log_spanning_far_in_time_stops_with_one_line(tmp_path, capsys, last_t, method):
    df = _plausible_log()
    df.loc[len(df) - 1, "t_s"] = last_t
    path = io.write_table(df, tmp_path / "span.csv")
    out = tmp_path / "out.csv"
    _cli_one_line(capsys, ["filter", str(path), "--method", method, "--out", str(out)],
                  r"span\.csv", r"row 1500, column 't_s'", r"above max_sample_interval_s 5 s")
    assert not out.exists()


def test_ten_million_row_logs_are_refused_before_reading_them(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = 10_000_000
    csv = tmp_path / "big.csv"
    with open(csv, "wb") as fh:                       # 60 MB of "0,0,0" rows
        fh.write(b"t_s,delta_mm,fcell_n\n")
        fh.write(b"0,0,0\n" * n)
    _cli_one_line(capsys, ["filter", str(csv), "--out", str(tmp_path / "o.csv")],
                  r"big\.csv: more than 1000000 rows")
    parquet = tmp_path / "big.parquet"                # null columns: a tiny file
    pq.write_table(pa.table({c: pa.nulls(n, pa.float64()) for c in io.LOG_REQUIRED}), parquet)
    _cli_one_line(capsys, ["filter", str(parquet), "--out", str(tmp_path / "o.csv")],
                  r"big\.parquet: 10000000 rows, above the limit of 1000000")


def test_log_length_and_covariance_limits_hold_for_arrays_too(model, monkeypatch):
    from endostate.estimate import endoscope as E

    df = _plausible_log(100)
    log = io.SensorLog(*(df[c].to_numpy() for c in io.LOG_REQUIRED),
                       *(np.full(100, np.nan),) * 3)
    monkeypatch.setattr(E, "MAX_LOG_SAMPLES", 99)
    with pytest.raises(EndostateInputError, match=r"100 samples, above the limit of 99"):
        E.prepare_inputs(log, E.model_params(model))
    monkeypatch.setattr(E, "MAX_LOG_SAMPLES", 1000)
    monkeypatch.setattr(E, "MAX_FILTER_BYTES", 100 * 18 * 18 * 8 * E.COV_ARRAYS - 1)
    with pytest.raises(EndostateInputError, match=r"state of 18 \(n_links 10\).*MAX_FILTER_BYTES"):
        E.prepare_inputs(log, E.model_params(model))


def test_window_arrays_grow_with_samples_not_time_span(model):
    """2,000 samples at 1 kHz with 1,000 gaps of 4.9 s (each under
    max_sample_interval_s): the log spans 4,900 s, 408,000 load-cell windows of
    12 ms. Windows were arrays over the span (about 3 MB each, a dozen of
    them); now they are indexed by the samples' windows (at most 2 per sample)."""
    import tracemalloc

    from endostate.estimate import endoscope as E

    n = 2000
    dt = np.full(n - 1, 1e-3)
    dt[1::2] = 4.9
    t = np.r_[0.0, np.cumsum(dt)]
    df = _plausible_log(n)
    log = io.SensorLog(t, df["delta_mm"].to_numpy(), df["fcell_n"].to_numpy(),
                       *(np.full(n, np.nan),) * 3)
    tracemalloc.start()
    prep = E.prepare_inputs(log, E.model_params(model))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert t[-1] > 4800 and prep.windows <= 2 * n
    assert peak < 3e6, peak
    assert np.sum(prep.flags & E.HEALTH_TIME_GAP) > 0


def test_integer_column_beyond_float64_precision_is_refused(tmp_path, capsys):
    df = _plausible_log(100)
    delta = np.full(100, 9, dtype=np.uint64)
    delta[41] = np.uint64(2 ** 63 + 12345)        # a raw counter, not mm
    df["delta_mm"] = delta
    path = io.write_table(df, tmp_path / "ints.parquet")
    with pytest.raises(EndostateInputError, match=r"row 42, column 'delta_mm': integer"):
        io.read_log(path)
    out = tmp_path / "out.csv"
    _cli_one_line(capsys, ["filter", str(path), "--method", "paper", "--out", str(out)],
                  r"ints\.parquet", r"row 42, column 'delta_mm'", r"2\*\*53")
    assert not out.exists()
    df["delta_mm"] = np.full(100, 9, dtype=np.int64)  # exact integers are fine
    io.read_log(io.write_table(df, tmp_path / "ok.parquet"))


@pytest.mark.parametrize("column,counter", [("delta_mm", "lvdt_bridged"),
                                            ("fcell_n", "fcell_refused")])
def test_single_1e12_sample_at_row_701_is_screened_and_the_rest_is_fine(
        tmp_path, capsys, column, counter):
    df = _plausible_log()
    df.loc[700, column] = 1e12
    path = io.write_table(df, tmp_path / "spike.csv")
    for method in ("ukf", "paper"):
        out = tmp_path / f"out_{method}.csv"
        assert main(["filter", str(path), "--method", method, "--out", str(out)]) == 0
        summary = capsys.readouterr().out
        assert f"{counter}=1" in summary, summary
        res = pd.read_csv(out)
        assert len(res) == 1500
        others = res.drop(index=700)
        if method == "paper":      # the paper's method has no sds (NaN columns)
            others = others.loc[:, [c for c in res.columns if not c.endswith("_sd")]]
        assert np.all(np.isfinite(others.to_numpy()))
        assert np.all(np.abs(others["tip_theta_deg"] - 100.0) < 3.0)
        assert np.all(np.abs(others["force_n"]) < 0.3)
        if method == "paper":      # no state to bridge: the screened row is empty
            assert np.isnan(res.loc[700, "force_n"])
        else:
            assert np.all(np.isfinite(res.loc[700].to_numpy()))
            assert np.all(res["force_n_sd"] > 0)


def test_spectrum_resampling_grid_grows_with_samples_not_time_span():
    from endostate.calibrate import features

    t = np.r_[np.arange(1000) * 1e-3, 2.0 + np.arange(1000) * 1e-3]   # one 1 s gap
    x = np.ones_like(t)
    grid, _, resampled = features._uniform(t, x)
    assert resampled and grid.shape[0] <= 2 * t.shape[0]
    t2 = np.r_[t, 100.0 + np.arange(10) * 1e-3]                       # 96 s more
    with pytest.raises(EndostateInputError, match=r"run 3: the log's gaps would need"):
        features._uniform(t2, np.ones_like(t2), where="run 3")


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and bool(np.all((a.view(np.int64) == b.view(np.int64))
                                             | (np.isnan(a) & np.isnan(b))))


def test_numeric_csv_reads_back_bit_for_bit(tmp_path):
    """The fast (Arrow) CSV writer of number-only tables: every float64 (random
    over 600 decades, subnormals, -0.0, +-inf, NaN, integral values) reads back
    through read_table with the same bits, every column keeps its dtype, and
    NaN is an empty cell as pandas writes it."""
    rng = np.random.default_rng(12)
    n = 5000
    wide = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-310, 308, n)
    raw = rng.integers(0, 2 ** 63, n, dtype=np.uint64).view(np.float64)  # any bit pattern
    special = np.resize([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, 2.2250738585072014e-308,
                         1.7976931348623157e308, 0.1, 1e16, 2.0 ** 53 + 2, 123456789012345680.0],
                        n)
    df = pd.DataFrame({"t_s": np.arange(n) * 1e-3, "wide": wide, "raw": raw,
                       "special": special, "integral": np.round(rng.normal(0, 1e3, n)),
                       "zeros": np.zeros(n), "count": rng.integers(-10 ** 12, 10 ** 12, n)})
    assert io._numeric_csv_table(df) is not None  # the fast path is the one under test
    back = io.read_table(io.write_table(df, tmp_path / "t.csv"))
    assert list(back.columns) == list(df.columns)
    assert list(back.dtypes) == list(df.dtypes)
    for c in df.columns:
        if df[c].dtype == np.float64:
            assert _same_bits(back[c], df[c]), c
        else:
            assert np.array_equal(back[c], df[c]), c
    lines = (tmp_path / "t.csv").read_text().splitlines()
    assert lines[0] == ",".join(df.columns)
    assert lines[5].split(",")[3] == ""  # special[4] is NaN: an empty cell
    assert lines[1].split(",")[5] == "0.0"  # an all-integral float column keeps its point


def test_numeric_csv_same_values_as_pandas_writer(tmp_path):
    """A DESIGN-7 filter-output-like table: the fast writer's file parses to the
    same frame as pandas' to_csv of it (bit for bit), with an empty table too."""
    rng = np.random.default_rng(3)
    cols = {"t_s": np.arange(300) * 1e-3}
    for k in range(30):
        cols[f"c{k}_mm"] = rng.normal(0, 10.0 ** rng.integers(-20, 20), 300)
    cols["c3_mm"][::7] = np.nan
    df = pd.DataFrame(cols)
    for frame in (df, df.iloc[:0]):
        frame.to_csv(tmp_path / "pandas.csv", index=False)
        a = pd.read_csv(tmp_path / "pandas.csv")
        b = pd.read_csv(io.write_table(frame, tmp_path / "fast.csv"))
        assert list(a.columns) == list(b.columns) and list(a.dtypes) == list(b.dtypes)
        assert len(b) == len(frame)
        assert all(_same_bits(a[c], b[c]) for c in a.columns)


@pytest.mark.parametrize("frame", [
    pd.DataFrame({"run_id": ["=1+2", "r,2"], "x": [1.5, 2.5]}),  # text: escaped, quoted
    pd.DataFrame({"a,b": [1.5, 2.5]}),  # a header that needs quoting
    pd.DataFrame({"flag": [True, False], "x": [1.5, 2.5]}),  # bool: pandas' True/False
    pd.DataFrame({"x": pd.array([1, None], dtype="Int64")}),  # a nullable extension type
])
def test_tables_other_than_numbers_keep_the_pandas_writer(tmp_path, frame):
    """Tables with text, bool or extension columns, or a header needing quotes, are
    written by pandas as before (DESIGN 10 escaping): the same bytes."""
    assert io._numeric_csv_table(frame) is None
    path = io.write_table(frame, tmp_path / "t.csv")
    assert path.read_text() == io.csv_safe(frame).to_csv(index=False)
    if "run_id" in frame:
        assert "'=1+2" in path.read_text() and '"r,2"' in path.read_text()


@pytest.mark.parametrize("value", [0, -1, 2.5, True, "3", float("nan"), float("inf"), None])
def test_whole_number_refuses_what_is_not_one_in_one_line(value):
    """errors.whole_number, the one check of every count (runs, draws, threads, stride):
    a bool, a string, NaN, an infinity or a fraction is refused with the key, never a
    TypeError or ValueError from int()."""
    from endostate.errors import whole_number

    with pytest.raises(EndostateInputError, match=r"^--runs: expected a whole number >= 1, got"):
        whole_number(value, "--runs")


def test_whole_number_accepts_whole_floats_and_numpy_ints_in_range():
    from endostate.errors import whole_number

    assert whole_number(3.0, "k") == 3 and type(whole_number(np.int64(4), "k")) is int
    assert whole_number(0, "k", 0) == 0
    with pytest.raises(EndostateInputError, match="from 1 to 5, got 6"):
        whole_number(6, "k", 1, 5)
