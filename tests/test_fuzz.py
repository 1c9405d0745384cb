"""Fuzzing the trust boundaries (DESIGN 10): corrupted logs, runs.csv, model files
and posterior files (types, NaN, huge and tiny values, truncation, encodings,
paths). Every reader and command either succeeds with finite results or stops
with one EndostateInputError line (exit 2); never another exception, a
traceback or a half-written file.

Example counts: the "ci" hypothesis profile (tests/conftest.py) runs the number
each test states, in a fixed order (derandomize); ``--hypothesis-profile
fuzz-long`` runs 10 times as many (BENCHMARKS.md).
"""

from __future__ import annotations

import io as pyio
import json
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from endostate import io
from endostate.calibrate.predict import predict_features, read_posterior
from endostate.errors import EndostateInputError
from endostate.params import default_model_path, load_model
from trust_support import (assert_one_line_error, no_temporaries, posterior_dataset,
                           run_cli, write_posterior)

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("fuzz")

#: Scale of the stated example counts: 1 under the "ci" profile (100 examples).
SCALE = settings().max_examples / 100


def examples(n: int) -> settings:
    return settings(max_examples=max(1, int(round(n * SCALE))))


def one_line(exc: EndostateInputError) -> None:
    text = str(exc)
    assert text and "\n" not in text and "\r" not in text, repr(text)
    event("refused with one line")


def accepted() -> None:
    event("accepted, finite")


# --- strategies --------------------------------------------------------------------

NASTY_TEXT = ["", " ", "nan", "NaN", "inf", "-inf", "1e309", "-1e309", "1e-320", "0x10",
              "1,5", "True", "false", " 3 ", "\x00", "\u00e9", "\ufeff1", "$\\x$", "<b>",
              "=1+2", "@x", "-", "+", "..", "../x", "/etc/passwd", "a" * 300, "9" * 400,
              "0\x0c0", "1\u20282", "r\n1", "\x1b[31m"]
CELL = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1e-300, max_value=1e-300),
    st.sampled_from([1e300, -1e300, 1e12, -1.0, 0.0, 5e-324]),
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70),
    st.booleans(),
    st.text(max_size=8),
    st.sampled_from(NASTY_TEXT),
    st.none())


@st.composite
def byte_damage(draw, data: bytes) -> bytes:
    """Truncation, flipped bytes, another encoding or a BOM, or nothing."""
    kind = draw(st.sampled_from(["none", "truncate", "flip", "utf16", "latin1", "bom",
                                 "nul"]))
    if kind == "truncate":
        return data[: draw(st.integers(0, max(0, len(data) - 1)))]
    if kind == "flip":
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            if b:
                i = draw(st.integers(0, len(b) - 1))
                b[i] = draw(st.integers(0, 255))
        return bytes(b)
    if kind == "utf16":
        return data.decode("latin-1").encode("utf-16")
    if kind == "latin1":
        return data.replace(b"t_s", "t_\u00df".encode("latin-1"))
    if kind == "bom":
        return b"\xef\xbb\xbf" + data
    if kind == "nul":
        return data.replace(b",", b"\x00,", 3)
    return data


def _log_frame(n: int = 30) -> pd.DataFrame:
    t = np.arange(n) * 1e-3
    cam = np.full(n, np.nan)
    cam[::7] = 50.0
    return pd.DataFrame({"t_s": t, "delta_mm": 9.0 + 0.01 * np.arange(n),
                         "fcell_n": 3.2 + 0.001 * np.arange(n), "cam_x_mm": cam,
                         "cam_y_mm": cam, "cam_theta_deg": cam})


@st.composite
def corrupted_frame(draw, df: pd.DataFrame, max_cells: int = 4) -> pd.DataFrame:
    df = df.copy()
    for _ in range(draw(st.integers(0, max_cells))):
        col = draw(st.sampled_from(list(df.columns)))
        row = draw(st.integers(0, len(df) - 1))
        df[col] = df[col].astype(object)
        df.loc[row, col] = draw(CELL)
    if draw(st.integers(0, 9)) == 0:
        df = df.drop(columns=draw(st.sampled_from(list(df.columns))))
    if draw(st.integers(0, 9)) == 0:
        df = df.iloc[draw(st.permutations(list(range(len(df)))))]
    return df


def _table_bytes(df: pd.DataFrame, suffix: str) -> bytes:
    buf = pyio.BytesIO()
    if suffix == ".csv":
        df.to_csv(buf, index=False)
        return buf.getvalue()
    try:
        df.to_parquet(buf, index=False)
    except Exception:  # mixed types pyarrow cannot store: as text
        buf = pyio.BytesIO()
        df.astype(str).to_parquet(buf, index=False)
    return buf.getvalue()


@st.composite
def log_file_bytes(draw) -> tuple[str, bytes]:
    suffix = draw(st.sampled_from([".csv", ".parquet"]))
    df = draw(corrupted_frame(_log_frame()))
    return suffix, draw(byte_damage(_table_bytes(df, suffix)))


def _check_log(log) -> None:
    assert log.n_samples >= 2
    for name in io.LOG_REQUIRED:
        assert np.all(np.isfinite(getattr(log, name))), name
    assert np.all(np.diff(log.t_s) > 0)


# --- logs ----------------------------------------------------------------------------

@examples(80)
@given(log_file_bytes())
def test_fuzz_read_log(case):
    suffix, data = case
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"log{suffix}"
        path.write_bytes(data)
        try:
            log = io.read_log(path)
        except EndostateInputError as exc:
            one_line(exc)
        else:
            _check_log(log)
            accepted()


@examples(15)
@given(log_file_bytes())
def test_fuzz_filter_command(capsys, case):
    suffix, data = case
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"log{suffix}"
        path.write_bytes(data)
        out = Path(d) / "out" / "f.csv"
        rc, _, err = run_cli(["filter", path, "--method", "paper", "--out", out], capsys)
        if rc == 0:
            # the paper's estimator has no state: a sample the plausibility
            # screen refuses (estimate/endoscope.py screen_log) gets a NaN row;
            # every other value is finite and nothing else is NaN
            from endostate.estimate.endoscope import model_params, screen_log

            table = pd.read_csv(out)
            means = [c for c in table.columns if not c.endswith("_sd") and c != "t_s"]
            vals = table[means].to_numpy(float)
            _, fcell, _, _ = screen_log(io.read_log(path), model_params(load_model()))
            refused = ~np.isfinite(fcell)
            assert np.isfinite(table["t_s"].to_numpy(float)).all()
            assert np.isfinite(vals[~refused]).all()
            assert np.isnan(vals[refused]).all()
            if refused.any():
                event("screened samples as NaN rows")
            accepted()
        else:
            assert_one_line_error(rc, err)
            event("refused with one line")
            assert not out.exists()
        no_temporaries(Path(d))


# --- runs.csv --------------------------------------------------------------------------

PATHS = st.sampled_from(["logs/r0.csv", "logs/../logs/r1.csv", "../outside.csv",
                         "/etc/passwd", "logs", "logs/missing.csv", "logs/out_link.csv",
                         "logs/loop.csv", "logs/" + "x" * 300 + ".csv", "./logs/r2.csv",
                         "logs//r0.csv", "logs/r0.csv\x00", " logs/r0.csv "])


def _campaign_dir(d: Path) -> Path:
    root = d / "c"
    (root / "logs").mkdir(parents=True)
    for i in range(3):
        _log_frame().to_csv(root / "logs" / f"r{i}.csv", index=False)
    (d / "outside.csv").write_bytes((root / "logs" / "r0.csv").read_bytes())
    (root / "logs" / "out_link.csv").symlink_to(d / "outside.csv")
    (root / "logs" / "loop.csv").symlink_to(root / "logs" / "loop.csv")
    return root


def _runs_frame() -> pd.DataFrame:
    return pd.DataFrame({
        "run_id": ["r0", "r1", "r2"], "batch": ["b1", "b1", "b2"],
        "log": ["logs/r0.csv", "logs/r1.csv", "logs/r2.csv"], "spindle_rpm": [5000.0] * 3,
        "tool_diameter_mm": [3.0] * 3, "grind_start_s": [0.005] * 3,
        "grind_end_s": [0.02] * 3, "mass_before_g": [75.0, 75.0, np.nan],
        "mass_after_g": [74.998, 74.999, np.nan]})


@st.composite
def runs_csv_bytes(draw) -> bytes:
    df = _runs_frame().astype(object)
    for _ in range(draw(st.integers(1, 4))):
        col = draw(st.sampled_from(list(df.columns)))
        row = draw(st.integers(0, 2))
        value = draw(PATHS) if col == "log" and draw(st.booleans()) else draw(CELL)
        df.loc[row, col] = value
    return draw(byte_damage(_table_bytes(df, ".csv")))


@examples(80)
@given(runs_csv_bytes())
def test_fuzz_read_campaign(data):
    with tempfile.TemporaryDirectory() as d:
        root = _campaign_dir(Path(d))
        (root / "runs.csv").write_bytes(data)
        try:
            camp = io.read_campaign(root)
        except EndostateInputError as exc:
            one_line(exc)
            return
        runs = camp.runs
        assert all(io.SAFE_NAME.match(x) for x in runs["run_id"])
        assert all(io.SAFE_NAME.match(x) for x in runs["batch"])
        real = root.resolve()
        for rid in runs["run_id"]:
            p = camp.log_path(rid)
            assert p.is_file() and p.resolve().is_relative_to(real)
        for c, (lo, hi) in io.RUNS_RANGES.items():
            v = runs[c].to_numpy(float)
            v = v[np.isfinite(v)]
            assert np.all((v > lo) if c.startswith("mass") else (v >= lo)) and np.all(v <= hi)
        w = camp.weighed
        assert np.all(w["mass_after_g"] <= w["mass_before_g"])
        accepted()


# --- model files ------------------------------------------------------------------------

MODEL_TEXT = default_model_path().read_text(encoding="utf-8")
VALUE_SPOTS = [i for i in range(len(MODEL_TEXT)) if MODEL_TEXT.startswith("value = ", i)]
TOML_VALUES = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e308", "1e-308", "1e400", '"3"', "[]",
                     "[1, 2]", "true", "{}", "1_000", "0x10", "", "\"\\u0000\""]),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70).map(str))


@st.composite
def model_bytes(draw) -> bytes:
    text = MODEL_TEXT
    for _ in range(draw(st.integers(0, 3))):
        i = draw(st.sampled_from(VALUE_SPOTS)) + len("value = ")
        j = i
        while j < len(text) and text[j] not in ",}\n":
            j += 1
        text = text[:i] + draw(TOML_VALUES) + text[j:]
    if draw(st.integers(0, 4)) == 0:
        lines = text.splitlines(keepends=True)
        del lines[draw(st.integers(0, len(lines) - 1))]
        text = "".join(lines)
    return draw(byte_damage(text.encode("utf-8")))


@examples(60)
@given(model_bytes())
def test_fuzz_model_file(data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "model.toml"
        path.write_bytes(data)
        try:
            model = load_model(path)
        except EndostateInputError as exc:
            one_line(exc)
        else:
            assert isinstance(model.fingerprint, str) and model.fingerprint
            accepted()


# --- posterior files ----------------------------------------------------------------------

_VARS = ["kappa_pop_mg_per_j", "batch_sd_log_kappa", "log_kappa_batch", "chatter_lambda",
         "transmission_alpha_w", "transmission_beta_deg", "sigma_run"]
ATTR_VALUES = st.one_of(st.text(max_size=20), st.sampled_from([
    "[]", "[\"b1\"]", "[\"b1\", \"b1\"]", "{}", "null", "[1, 2]", "{\"n_batches\": 2}",
    "[" * 5000, "\"\\ud800\""]), st.integers(-5, 5))


@st.composite
def posterior_bytes(draw) -> bytes:
    idata = posterior_dataset(draws=20)
    post = idata.posterior
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["value", "drop", "attr", "slice"]))
        name = draw(st.sampled_from(_VARS))
        if kind == "value" and name in post:
            arr = post[name].values
            flat = arr.reshape(-1)
            flat[draw(st.integers(0, flat.size - 1))] = draw(st.sampled_from(
                [np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, -1.0, 5e-324, 1e30]))
            post[name].values[...] = arr
        elif kind == "drop" and name in post:
            del post[name]
        elif kind == "attr":
            key = draw(st.sampled_from(["batch_names", "config", "method", "feature_version",
                                        "posterior_format", "model_fingerprint"]))
            post.attrs[key] = draw(ATTR_VALUES)
        elif kind == "slice" and name in post and post[name].ndim == 3:
            post[name] = post[name].isel({post[name].dims[2]: slice(0, 1)})
    with tempfile.TemporaryDirectory() as d:
        try:
            data = write_posterior(idata, Path(d) / "p.nc").read_bytes()
        except Exception:  # a mutation xarray cannot write: the unmutated file
            data = write_posterior(posterior_dataset(draws=20), Path(d) / "p.nc").read_bytes()
    return draw(byte_damage(data))


@pytest.fixture(scope="module")
def tiny_features(trust_base):
    from endostate.calibrate.features import campaign_features

    root, _, _ = trust_base
    return campaign_features(io.read_campaign(root), load_model(), method="paper")


@examples(25)
@given(posterior_bytes())
def test_fuzz_posterior_file(tiny_features, data):
    model = load_model()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "p.nc"
        path.write_bytes(data)
        try:
            idata, attrs = read_posterior(path, model.fingerprint, model.removal.n_harmonics)
        except EndostateInputError as exc:
            one_line(exc)
            return
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            table = predict_features(tiny_features, idata, attrs,
                                     float(model.removal.scale_resolution_g))
        from endostate.calibrate.predict import check_finite_predictions
        try:
            check_finite_predictions(table, path)
        except EndostateInputError as exc:
            one_line(exc)
        else:
            accepted()


# --- the predict command on a cached campaign -------------------------------------------------

@st.composite
def predict_case(draw):
    cells = []
    for _ in range(draw(st.integers(0, 2))):
        col = draw(st.sampled_from(["mass_before_g", "mass_after_g", "batch", "run_id",
                                    "log", "spindle_rpm"]))
        value = draw(PATHS) if col == "log" else draw(CELL)
        cells.append((draw(st.integers(0, 3)), col, value))
    attrs = {}
    if draw(st.booleans()):
        attrs[draw(st.sampled_from(["batch_names", "config", "method"]))] = draw(ATTR_VALUES)
    return cells, attrs


@examples(12)
@given(predict_case())
def test_fuzz_predict_command(trust_base, capsys, case):
    base_root, _, _ = trust_base
    cells, attrs = case
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        root = d / "camp"
        shutil.copytree(base_root, root)
        runs = pd.read_csv(root / "runs.csv", dtype=str)
        for row, col, value in cells:
            runs[col] = runs[col].astype(object)
            runs.loc[row, col] = value
        runs.to_csv(root / "runs.csv", index=False)
        idata = posterior_dataset()
        for k, v in attrs.items():
            idata.posterior.attrs[k] = v if not isinstance(v, int) else json.dumps(v)
        post = write_posterior(idata, d / "p.nc")
        out = d / "out" / "pred.csv"
        rc, _, err = run_cli(["predict", root, "--posterior", post, "--out", out], capsys)
        if rc == 0:
            table = pd.read_csv(out, keep_default_na=False)
            assert np.isfinite(table.drop(columns=["run_id", "flag"]).to_numpy(float)).all()
            accepted()
        else:
            assert_one_line_error(rc, err)
            event("refused with one line")
            assert not out.exists()
        no_temporaries(d)
