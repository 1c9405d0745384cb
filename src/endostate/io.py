"""Logs, campaigns and outputs: read, validate, write atomically (DESIGN 7).

This is the one place where files are read and checked. Every problem with a
file raises :class:`~endostate.errors.EndostateInputError` with one line naming
the file, the row or column, and what was expected. Every file endostate writes
goes through :func:`atomic_path`: it is written beside its destination under a
temporary name and renamed into place only when complete, so an existing file
is never lost or half-overwritten.

The trust boundaries of DESIGN 10 are here too: safe names, campaign log paths
that stay inside the campaign, size caps checked before reading, plausible
runs.csv values, staging folders, stale temporary files, output paths checked
before any work, row digests of caches and the checks behind
:func:`endostate.calibrate.predict.read_posterior`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import shutil
import stat
import struct
import warnings
from pathlib import Path
from typing import Iterator, Mapping, NamedTuple, Sequence

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from endostate.errors import EndostateInputError

LOG_REQUIRED = ("t_s", "delta_mm", "fcell_n")
LOG_CAMERA = ("cam_x_mm", "cam_y_mm", "cam_theta_deg")
#: A camera target log's known target pose (estimate/camera_target.py), beside t_s and LOG_CAMERA.
TARGET_POSE = ("target_x_mm", "target_y_mm", "target_theta_deg")

RUNS_COLUMNS = ("run_id", "batch", "log", "spindle_rpm", "tool_diameter_mm",
                "grind_start_s", "grind_end_s", "mass_before_g", "mass_after_g")
RUNS_NUMERIC = ("spindle_rpm", "tool_diameter_mm", "grind_start_s", "grind_end_s",
                "mass_before_g", "mass_after_g")
RUNS_OPTIONAL = ("mass_before_g", "mass_after_g")  # may be empty: runs still to predict

TABLE_SUFFIXES = (".csv", ".parquet")
#: Most samples (rows) a sensor log may have: about 17 minutes at 1 kHz, 30
#: runs of DESIGN 6's 35 s. Checked before the file is read whole (CSV: at
#: most this many rows plus one are parsed; Parquet: from its metadata).
MAX_LOG_SAMPLES = 1_000_000
#: Integers above this in magnitude do not survive the conversion to float64.
MAX_EXACT_INT = 2 ** 53

# Trust boundaries (DESIGN 10), stated in README.md ("Trust and limits").
#: Run ids and batch names: letters, digits and ``._-``, starting with a letter
#: or digit, at most MAX_NAME_CHARS characters.
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*\Z")
MAX_NAME_CHARS = 64
#: A log reference in runs.csv, and one component of any path read.
MAX_PATH_CHARS = 1024
MAX_FILENAME_BYTES = 255
MIB = 1 << 20
#: Size caps, checked (file size from the file system) before a byte is read.
MAX_LOG_BYTES = 512 * MIB
MAX_RUNS_BYTES = 16 * MIB
MAX_RUNS = 10_000
MAX_CAMPAIGN_BYTES = 64 * 1024 * MIB
MAX_CACHE_BYTES = 256 * MIB
MAX_POSTERIOR_BYTES = 2048 * MIB
#: Rows of a Parquet table (read from its footer before the data).
MAX_TABLE_ROWS = 50_000_000

#: Plausible runs.csv values: (low, high) with low exclusive for masses.
RUNS_RANGES = {"spindle_rpm": (100.0, 100_000.0), "tool_diameter_mm": (0.1, 50.0),
               "mass_before_g": (0.0, 10_000.0), "mass_after_g": (0.0, 10_000.0)}
RUNS_UNITS = {"spindle_rpm": "rpm", "tool_diameter_mm": "mm", "mass_before_g": "g",
              "mass_after_g": "g"}

#: Cells of a CSV text column starting with one of these are read as formulas
#: by spreadsheets; they are written with a leading apostrophe.
FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")

TEMP_MARK = ".~endostate-"
_TEMP_NAME = re.compile(r"\.~endostate-(\d+)-(.*)\.[A-Za-z0-9_]+\.(tmp.*|stage|old)\Z")
_LIVE: set[Path] = set()  # this process's temporary files and staging folders


class SensorLog(NamedTuple):
    """One run's sensor log (DESIGN 7). Arrays of shape (T,); camera NaN where no fix."""

    t_s: np.ndarray
    delta_mm: np.ndarray
    fcell_n: np.ndarray
    cam_x_mm: np.ndarray
    cam_y_mm: np.ndarray
    cam_theta_deg: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def camera(self) -> np.ndarray:
        """(T, 3) camera fixes (x mm, y mm, theta deg), NaN where there is none: a new
        array stacked from the three columns at each access (keep it, in a loop)."""
        return np.stack([self.cam_x_mm, self.cam_y_mm, self.cam_theta_deg], axis=-1)

    @property
    def has_camera(self) -> np.ndarray:
        """(T,) bool: a complete camera fix at this sample."""
        return np.all(np.isfinite(self.camera), axis=-1)


class Campaign(NamedTuple):
    """A campaign folder (DESIGN 7): its root and the validated ``runs.csv`` table."""

    root: Path
    runs: pd.DataFrame
    logs_outside: bool = False

    def log_path(self, run_id: str) -> Path:
        row = self.runs.loc[self.runs["run_id"] == run_id]
        if row.empty:
            raise EndostateInputError(self.root / "runs.csv", f"no run with run_id '{run_id}'")
        return campaign_log_path(self.root, str(row["log"].iloc[0]), self.root / "runs.csv",
                                 self.logs_outside)

    @property
    def weighed(self) -> pd.DataFrame:
        """Runs with both weighings."""
        r = self.runs
        return r.loc[r["mass_before_g"].notna() & r["mass_after_g"].notna()]


# --- writing -----------------------------------------------------------------

def _unique(parent: Path, prefix: str, suffix: str, make) -> Path:
    """Make a new entry ``parent/prefix<random>suffix`` with ``make(path)`` (which must
    fail with FileExistsError if it exists) and return its path.

    The entries are made with the usual modes (0o666 files, 0o777 folders) less the
    process umask, applied by the system: the umask is never read or changed.
    """
    for _ in range(100):
        path = parent / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            make(path)
        except FileExistsError:
            continue
        return path
    raise FileExistsError(f"{parent}: no free temporary name after 100 tries")


def _new_file(path: Path) -> None:
    os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On any exception the temporary file is removed and ``path`` is untouched.
    The suffix is kept so writers that look at it (Parquet, NetCDF) still work.
    The temporary name carries this process's id: temporary files of killed
    processes are swept from the folder first (:func:`sweep_stale`).
    """
    path = check_path_text(path)
    if path.is_dir():
        raise EndostateInputError(path, "is a folder; expected a file path to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale(path.parent)
    tmp_path = _unique(path.parent, _temp_prefix(path.name), f".tmp{path.suffix}", _new_file)
    _LIVE.add(tmp_path)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise
    finally:
        _LIVE.discard(tmp_path)


def write_text(text: str, path: str | Path) -> Path:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_table(df: pd.DataFrame, path: str | Path) -> Path:
    """Write a table atomically as CSV or Parquet (chosen by the suffix).

    In a CSV, text cells that a spreadsheet would run as a formula (starting
    with ``= + - @``) get a leading apostrophe (:func:`csv_safe`). A table of
    numbers only (float64 and integer columns) is written by Arrow's CSV writer
    (an order of magnitude faster than pandas; BENCHMARKS.md), every float64 as
    a decimal that reads back bit for bit (:func:`_numeric_csv_table`).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise EndostateInputError(path, f"unknown table format '{suffix}' "
                                        f"(expected one of {', '.join(TABLE_SUFFIXES)})")
    with atomic_path(path) as tmp:
        if suffix == ".csv":
            fast = _numeric_csv_table(df)
            if fast is not None:
                pacsv.write_csv(fast, tmp, _NUMERIC_CSV_OPTIONS)
            else:
                csv_safe(df).to_csv(tmp, index=False)
        else:
            df.to_parquet(tmp, index=False)
    return path


#: Characters that would need quoting in a CSV header or cell (RFC 4180).
_CSV_STRUCTURAL = re.compile(r'[,"\r\n]')
_NUMERIC_CSV_OPTIONS = pacsv.WriteOptions(quoting_style="none", quoting_header="none")


def _numeric_csv_table(df: pd.DataFrame) -> "pa.Table | None":
    """The table as an Arrow table for the fast CSV writer, or None to use pandas.

    Only tables of float64 and integer columns with plain, unique string names
    take this path (they have no text cells, so nothing to escape); any other
    table is written by pandas as before. Arrow writes each float64 as its
    shortest round-tripping decimal (``0.001``, ``1e-300``, ``inf``) and NaN
    as an empty cell, as pandas does; pandas reads every value back bit for bit
    (tests/test_io.py). Arrow writes an integral float without a fraction
    (``3``), so a float column whose values are all finite integers is
    written with numpy's repr instead (``3.0``): read back, it stays float64.
    """
    names = list(df.columns)
    if not names or len(set(names)) != len(names):
        return None
    arrays = []
    for name in names:
        if not isinstance(name, str) or not name or _CSV_STRUCTURAL.search(name):
            return None
        dtype = df[name].dtype
        if not isinstance(dtype, np.dtype):  # pandas extension types (nullable, categorical)
            return None
        values = df[name].to_numpy()
        if dtype == np.float64:
            if values.size and np.all(np.isfinite(values)) and np.all(values == np.trunc(values)):
                arrays.append(pa.array(values.astype(str)))
            else:
                arrays.append(pa.array(values, from_pandas=True))  # NaN -> empty cell
        elif dtype.kind in "iu":
            arrays.append(pa.array(values))
        else:
            return None
    return pa.Table.from_arrays(arrays, names=names)


def log_frame(log: SensorLog, camera: bool = True) -> pd.DataFrame:
    """A SensorLog as a DataFrame with the DESIGN 7 columns."""
    cols = {name: getattr(log, name) for name in LOG_REQUIRED}
    if camera:
        cols.update({name: getattr(log, name) for name in LOG_CAMERA})
    return pd.DataFrame(cols)


def write_log(log: SensorLog, path: str | Path, camera: bool = True) -> Path:
    """Write a sensor log atomically (CSV or Parquet by suffix)."""
    return write_table(log_frame(log, camera), path)


# --- reading -----------------------------------------------------------------

def read_table(path: str | Path, max_rows: int | None = None,
               max_bytes: int = MAX_LOG_BYTES) -> pd.DataFrame:
    """Read a CSV or Parquet table; a missing, unreadable, oversized (``max_bytes``,
    checked before reading; Parquet also MAX_TABLE_ROWS) or empty file is one clear error.

    max_rows: refuse a table with more data rows, before reading it whole.
    """
    path = check_path_text(path)
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise EndostateInputError(path, f"unknown table format '{suffix}' "
                                        f"(expected one of {', '.join(TABLE_SUFFIXES)})")
    size = check_input_file(path, max_bytes)
    if size == 0:
        raise EndostateInputError(path, "empty file (expected a header row and data)")
    try:
        if suffix == ".csv":
            df = pd.read_csv(path, skipinitialspace=True,
                             nrows=None if max_rows is None else max_rows + 1)
        else:
            rows = pq.read_metadata(path).num_rows
            if max_rows is not None and rows > max_rows:
                raise _TooLong(rows)
            if rows > MAX_TABLE_ROWS:
                raise EndostateInputError(path, f"{rows} rows, above the cap of "
                                                f"{MAX_TABLE_ROWS}")
            df = pd.read_parquet(path)
    except _TooLong as exc:
        raise EndostateInputError(path, f"{exc.rows} rows, above the limit of {max_rows} "
                                        "(split the log)") from None
    except pd.errors.EmptyDataError:
        raise EndostateInputError(path, "empty file (expected a header row and data)") from None
    except EndostateInputError:
        raise
    except Exception as exc:  # parser errors of either format
        msg = first_line(exc)
        raise EndostateInputError(path, f"cannot parse as {suffix[1:]} ({msg})") from None
    df.columns = [str(c).strip() for c in df.columns]
    if max_rows is not None and len(df) > max_rows:
        raise EndostateInputError(path, f"more than {max_rows} rows, above the limit "
                                        "(split the log)")
    return df


class _TooLong(Exception):
    def __init__(self, rows: int):
        self.rows = rows


def _row_label(df: pd.DataFrame, index: int) -> str:
    # Data rows counted from 1; in a CSV, row k is on line k + 1 (after the header).
    return f"row {index + 1}"


def numeric_column(df: pd.DataFrame, column: str, path: Path | str,
                   allow_nan: bool = True) -> np.ndarray:
    """Column as float64; text in it (or NaN, when not allowed) is an error naming the row."""
    raw = df[column]
    if pd.api.types.is_bool_dtype(raw):
        raise EndostateInputError(path, f"column '{column}': expected numbers, got booleans")
    if pd.api.types.is_integer_dtype(raw):
        ints = raw.to_numpy()
        if np.issubdtype(ints.dtype, np.unsignedinteger):
            over = ints > MAX_EXACT_INT
        elif np.issubdtype(ints.dtype, np.signedinteger):
            over = (ints > MAX_EXACT_INT) | (ints < -MAX_EXACT_INT)
        else:  # nullable integers (pd.NA): compare as floats
            ints = raw.to_numpy(dtype=np.float64, na_value=np.nan)
            over = np.abs(np.nan_to_num(ints)) > MAX_EXACT_INT
        if over.any():
            i = int(np.flatnonzero(over)[0])
            raise EndostateInputError(
                path, f"{_row_label(df, i)}, column '{column}': integer {ints[i]} does not fit "
                      f"a float64 exactly (|v| > 2**53; expected a number in the column's unit)")
    if pd.api.types.is_numeric_dtype(raw):
        values = raw.to_numpy(dtype=float)
    else:
        as_text = raw.astype("string").str.strip()
        coerced = pd.to_numeric(as_text, errors="coerce")
        bad = coerced.isna() & as_text.notna() & (as_text != "") & (as_text.str.lower() != "nan")
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise EndostateInputError(
                path, f"{_row_label(df, i)}, column '{column}': expected a number, "
                      f"got '{as_text.iloc[i]}'")
        values = coerced.to_numpy(dtype=float, na_value=np.nan)
    if np.isinf(values).any():
        i = int(np.flatnonzero(np.isinf(values))[0])
        raise EndostateInputError(path, f"{_row_label(df, i)}, column '{column}': "
                                        "expected a finite number, got infinity")
    if not allow_nan and np.isnan(values).any():
        i = int(np.flatnonzero(np.isnan(values))[0])
        raise EndostateInputError(path, f"{_row_label(df, i)}, column '{column}': "
                                        "missing value (expected a number)")
    return values


def require_columns(df: pd.DataFrame, columns: Sequence[str], path: Path | str) -> None:
    """Raise naming the first missing column."""
    for col in columns:
        if col not in df.columns:
            raise EndostateInputError(path, f"missing column '{col}' "
                                            f"(expected columns {', '.join(columns)})")


def read_log(path: str | Path) -> SensorLog:
    """Read and validate a sensor log (DESIGN 7).

    Required columns t_s (strictly increasing), delta_mm, fcell_n, no NaN;
    optional camera columns (NaN or empty where there is no fix). At most
    MAX_LOG_SAMPLES rows; integer columns must fit a float64 exactly.
    """
    path = Path(path)
    df = read_table(path, max_rows=MAX_LOG_SAMPLES)
    if len(df) == 0:
        raise EndostateInputError(path, "no data rows (expected at least 2 samples)")
    require_columns(df, LOG_REQUIRED, path)
    cols = {c: numeric_column(df, c, path, allow_nan=False) for c in LOG_REQUIRED}
    if len(df) < 2:
        raise EndostateInputError(path, "only one sample (expected at least 2)")
    dt = np.diff(cols["t_s"])
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise EndostateInputError(
            path, f"{_row_label(df, i)}, column 't_s': time must increase, got "
                  f"{cols['t_s'][i]:.6g} s after {cols['t_s'][i - 1]:.6g} s")
    n = len(df)
    for c in LOG_CAMERA:
        cols[c] = numeric_column(df, c, path) if c in df.columns else np.full(n, np.nan)
    return SensorLog(**cols)


def read_campaign(folder: str | Path, logs_outside: bool = False) -> Campaign:
    """Read and validate a campaign folder's ``runs.csv`` (DESIGN 7, 10).

    Checks columns, numbers, unique run ids, safe run ids and batch names
    (:func:`check_name`), plausible rpm, tool diameter and masses
    (:data:`RUNS_RANGES`), that every log lies inside the folder (symlinks
    resolved; ``logs_outside`` allows others, :func:`campaign_log_path`) and is
    a file under the size cap, that both weighings are given or neither, that
    mass_after_g <= mass_before_g, and that the grinding window is ordered.
    """
    root = check_path_text(folder)
    if not root.is_dir():
        raise EndostateInputError(root, "campaign folder not found")
    path = root / "runs.csv"
    df = read_table(path, max_bytes=MAX_RUNS_BYTES)
    if len(df) == 0:
        raise EndostateInputError(path, "no runs (expected at least one data row)")
    if len(df) > MAX_RUNS:
        raise EndostateInputError(path, f"{len(df)} runs, above the cap of {MAX_RUNS}")
    require_columns(df, RUNS_COLUMNS, path)
    out = pd.DataFrame({
        "run_id": df["run_id"].astype("string").str.strip(),
        "batch": df["batch"].astype("string").str.strip(),
        "log": df["log"].astype("string").str.strip(),
    })
    for c in ("run_id", "batch", "log"):
        missing = out[c].isna() | (out[c] == "")
        if missing.any():
            i = int(np.flatnonzero(missing.to_numpy())[0])
            raise EndostateInputError(path, f"{_row_label(df, i)}, column '{c}': missing value")
    for c in ("run_id", "batch"):
        for i, value in enumerate(out[c]):
            check_name(value, path, f"{_row_label(df, i)}, column '{c}':")
    dup = out["run_id"].duplicated()
    if dup.any():
        i = int(np.flatnonzero(dup.to_numpy())[0])
        raise EndostateInputError(path, f"{_row_label(df, i)}, column 'run_id': "
                                        f"duplicate run id '{out['run_id'].iloc[i]}'")
    for c in RUNS_NUMERIC:
        out[c] = numeric_column(df, c, path, allow_nan=c in RUNS_OPTIONAL)
        if c in RUNS_RANGES:
            check_plausible(out[c].to_numpy(float), c, path, df)
    total = 0
    for i in range(len(out)):
        row = out.iloc[i]
        where = _row_label(df, i)
        if not row["grind_end_s"] > row["grind_start_s"]:
            raise EndostateInputError(path, f"{where}: grind_end_s ({row['grind_end_s']}) "
                                            f"must be after grind_start_s ({row['grind_start_s']})")
        before, after = row["mass_before_g"], row["mass_after_g"]
        if np.isnan(before) != np.isnan(after):
            raise EndostateInputError(path, f"{where}: give both mass_before_g and "
                                            "mass_after_g, or neither (run to predict)")
        if not np.isnan(before) and after > before:
            raise EndostateInputError(
                path, f"{where}, run '{row['run_id']}': mass_after_g ({after}) is above "
                      f"mass_before_g ({before}); grinding only removes material")
        run = f"{path}: {where}, run '{row['run_id']}'"
        log = campaign_log_path(root, str(row["log"]), run, logs_outside)
        try:
            is_dir, is_file = log.is_dir(), log.is_file()
        except OSError as exc:
            raise EndostateInputError(run, f"log file '{row['log']}': {exc.strerror}") from None
        if is_dir:
            raise EndostateInputError(run, f"log '{row['log']}' is a folder, expected a file")
        if not is_file:
            raise EndostateInputError(path, f"{where}, run '{row['run_id']}': log file "
                                            f"'{row['log']}' not found")
        size = log.stat().st_size
        if size > MAX_LOG_BYTES:
            raise EndostateInputError(run, f"log '{row['log']}' of {_mib(size)} is above the "
                                           f"cap of {_mib(MAX_LOG_BYTES)}")
        total += size
    if total > MAX_CAMPAIGN_BYTES:
        raise EndostateInputError(path, f"logs of {_mib(total)} in all, above the campaign cap "
                                        f"of {_mib(MAX_CAMPAIGN_BYTES)}")
    return Campaign(root=root, runs=out, logs_outside=bool(logs_outside))


def as_campaign(campaign: "Campaign | str | Path", logs_outside: bool = False) -> Campaign:
    """A :class:`Campaign` as given, or read from its folder (:func:`read_campaign`)."""
    return campaign if isinstance(campaign, Campaign) else read_campaign(
        campaign, logs_outside=logs_outside)


def write_campaign_runs(runs: pd.DataFrame, folder: str | Path) -> Path:
    """Write a campaign's ``runs.csv`` (columns in DESIGN 7 order) atomically."""
    return write_table(runs.loc[:, list(RUNS_COLUMNS)], Path(folder) / "runs.csv")


# --- trust boundaries (DESIGN 10) ---------------------------------------------
#
# What a campaign may reference, the size caps and what is validated are
# stated in README.md ("Trust and limits"); the numbers are these constants.

def _mib(n: float) -> str:
    return f"{n / MIB:.4g} MiB"


def check_name(value: str, where: str | Path, what: str) -> str:
    """``value`` if it is a safe name (SAFE_NAME, at most MAX_NAME_CHARS), else one line."""
    text = str(value)
    if len(text) > MAX_NAME_CHARS or not SAFE_NAME.match(text):
        shown = text if len(text) <= 40 else text[:40] + "..."
        raise EndostateInputError(where, f"{what} {shown!r} is not a safe name (letters, "
                                         f"digits and . _ - only, starting with a letter or "
                                         f"digit, at most {MAX_NAME_CHARS} characters)")
    return text


def check_path_text(path: str | Path, where: str | Path | None = None) -> Path:
    """Refuse a path too long for the file system (or holding NUL) with one line."""
    text = str(path)
    where = path if where is None else where
    if "\x00" in text:
        raise EndostateInputError(where, "path holds a NUL character")
    if len(text) > MAX_PATH_CHARS:
        raise EndostateInputError(where, f"path of {len(text)} characters (at most "
                                         f"{MAX_PATH_CHARS})")
    for part in Path(text).parts:
        if len(os.fsencode(part)) > MAX_FILENAME_BYTES:
            raise EndostateInputError(where, f"a file name of {len(os.fsencode(part))} bytes "
                                             f"(at most {MAX_FILENAME_BYTES})")
    return Path(text)


def check_input_file(path: str | Path, max_bytes: int, what: str = "file") -> int:
    """Check that ``path`` is a readable regular file of at most ``max_bytes``; its size."""
    path = check_path_text(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise EndostateInputError(path, f"{what} not found") from None
    except OSError as exc:
        raise EndostateInputError(path, f"cannot read {what} ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise EndostateInputError(path, f"is a folder, expected a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise EndostateInputError(path, f"is not a regular file, expected a {what}")
    if st.st_size > max_bytes:
        raise EndostateInputError(path, f"{what} of {_mib(st.st_size)} is above the cap of "
                                        f"{_mib(max_bytes)}")
    return int(st.st_size)


def campaign_log_path(root: Path, log: str, where: str | Path,
                      logs_outside: bool = False) -> Path:
    """The file a runs.csv ``log`` entry names, checked to lie inside the campaign.

    The path is relative to the campaign folder; symlinks are resolved before
    the check, so a link out of the folder is refused like ``../``. With
    ``logs_outside`` (``--logs-outside``) absolute paths and paths out of the
    folder are accepted. Returns ``root / log``.
    """
    rel = check_path_text(log, where)
    full = root / rel
    if not logs_outside:
        if rel.is_absolute():
            raise EndostateInputError(where, f"log '{log}' is an absolute path; a campaign's "
                                             "logs lie inside its folder (--logs-outside "
                                             "allows others)")
        try:
            inside = full.resolve().is_relative_to(root.resolve())
        except (OSError, RuntimeError) as exc:  # a symlink loop
            why = getattr(exc, "strerror", None) or exc
            raise EndostateInputError(where, f"log '{log}' cannot be resolved ({why})") from None
        if not inside:
            raise EndostateInputError(where, f"log '{log}' leads outside the campaign folder "
                                             "(symlinks resolved); --logs-outside allows it")
    return full


def check_plausible(values: np.ndarray, column: str, path: Path | str, df: pd.DataFrame) -> None:
    """Refuse runs.csv values outside :data:`RUNS_RANGES` (NaN passes), naming the row."""
    lo, hi = RUNS_RANGES[column]
    unit = RUNS_UNITS[column]
    low_ok = values > lo if column.startswith("mass") else values >= lo
    bad = ~np.isnan(values) & ~(low_ok & (values <= hi))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        rng = f"({lo:g}, {hi:g}]" if column.startswith("mass") else f"[{lo:g}, {hi:g}]"
        raise EndostateInputError(path, f"{_row_label(df, i)}, column '{column}': "
                                        f"{values[i]:.6g} {unit} is outside the plausible "
                                        f"range {rng} {unit}")


def csv_safe(df: pd.DataFrame) -> pd.DataFrame:
    """A copy with text cells starting with ``= + - @`` (tab, CR) prefixed by ``'``."""
    out = df
    for c in df.columns:
        col = df[c]
        if col.dtype != object and not pd.api.types.is_string_dtype(col):
            continue
        mask = col.map(lambda v: isinstance(v, str) and v.startswith(FORMULA_PREFIXES))
        mask = mask.fillna(False).astype(bool).to_numpy()
        if mask.any():
            if out is df:
                out = df.copy()
            out[c] = out[c].astype(object)
            out.loc[mask, c] = "'" + col[mask].astype(str)
    return out


# --- temporary files, staging folders, stale ones ------------------------------

def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):  # another user's, or no pid
        return True
    return True


def _temp_prefix(name: str) -> str:
    return f"{TEMP_MARK}{os.getpid()}-{name[:100]}."


def sweep_stale(folder: str | Path) -> list[Path]:
    """Remove temporary files and staging folders that a killed endostate left in ``folder``.

    An entry is stale when the process named in it is gone. A staging "old"
    folder whose campaign folder is missing (killed between the two renames of
    a swap) is renamed back and a warning says so. Returns the entries removed
    or restored.
    """
    folder = Path(folder)
    done = []
    try:
        entries = [e for e in os.scandir(folder) if e.name.startswith(TEMP_MARK)]
    except OSError:
        return done
    me = os.getpid()
    for e in entries:
        m = _TEMP_NAME.match(e.name)
        if m is None:
            continue
        pid, target, kind = int(m.group(1)), m.group(2), m.group(3)
        path = folder / e.name
        if pid == me or _pid_alive(pid):  # this process's own are never swept (threads)
            continue
        with contextlib.suppress(OSError):
            if kind == "old" and not (folder / target).exists():
                os.rename(path, folder / target)
                warnings.warn(f"{folder / target}: restored from an interrupted "
                              "replacement", stacklevel=2)
            elif e.is_dir(follow_symlinks=False):
                shutil.rmtree(path)
            else:
                path.unlink()
            done.append(path)
    return done


def cleanup_temporaries() -> None:
    """Remove every temporary file and staging folder this process has open.

    For a signal handler of the command line (SIGTERM); library code cleans
    its own on every exception.
    """
    for path in list(_LIVE):
        with contextlib.suppress(OSError):
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
        _LIVE.discard(path)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


@contextlib.contextmanager
def staged_folder(folder: str | Path) -> Iterator[Path]:
    """Yield an empty staging folder beside ``folder``; on success it becomes ``folder``.

    Whatever the caller writes goes into the stage. On success the top-level
    entries of an existing ``folder`` that the stage does not hold are carried
    over (hard links where possible), then the old folder is renamed aside,
    the stage renamed into place and the old one removed: ``folder`` is always
    either all old or all new. On any exception the stage is removed and
    ``folder`` is untouched. Stale stages of killed processes are swept first.
    """
    folder = Path(folder)
    parent = folder.parent if str(folder.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    sweep_stale(parent)
    stage = _unique(parent, _temp_prefix(folder.name), ".stage", os.mkdir)
    _LIVE.add(stage)
    old = None
    try:
        yield stage
        if folder.is_dir():
            for e in os.scandir(folder):
                dst = stage / e.name
                if dst.exists() or dst.is_symlink():
                    continue
                if e.is_dir(follow_symlinks=False):
                    shutil.copytree(e.path, dst, symlinks=True, copy_function=_link_or_copy)
                elif e.is_symlink():
                    os.symlink(os.readlink(e.path), dst)
                else:
                    _link_or_copy(e.path, str(dst))
            old = stage.with_suffix(".old")
            _LIVE.add(old)
            os.rename(folder, old)
            os.rename(stage, folder)
            _LIVE.discard(stage)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(stage, folder)
            _LIVE.discard(stage)
    except BaseException:
        if old is not None and old.is_dir() and not folder.exists():
            os.rename(old, folder)
        shutil.rmtree(stage, ignore_errors=True)
        raise
    finally:
        _LIVE.discard(stage)
        if old is not None:
            _LIVE.discard(old)


# --- output paths, checked before any computation --------------------------------

def check_output_file(path: str | Path, suffixes: Sequence[str] | None = None,
                      what: str = "output file") -> Path:
    """Refuse an output path that cannot be written (one line), before any work.

    A folder at ``path``, a parent that is a file, an unwritable folder or a
    suffix not in ``suffixes`` are errors; missing parents are fine (made later).
    """
    path = check_path_text(path)
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise EndostateInputError(path, f"unknown {what} format '{path.suffix}' (expected "
                                        f"one of {', '.join(suffixes)})")
    if path.is_dir():
        raise EndostateInputError(path, f"is a folder; the {what} must be a file path")
    _check_writable_folder(path.parent if str(path.parent) else Path("."), path, what)
    return path


def check_output_folder(path: str | Path, what: str = "output folder") -> Path:
    """Refuse an output folder that is a file or cannot be made or written (one line)."""
    path = check_path_text(path)
    if path.exists() and not path.is_dir():
        raise EndostateInputError(path, f"exists and is not a folder (the {what})")
    _check_writable_folder(path, path, what)
    return path


def _check_writable_folder(folder: Path, where: Path, what: str) -> None:
    probe = folder
    while not probe.exists():
        if probe.is_symlink():  # a dangling link
            raise EndostateInputError(where, f"cannot write the {what}: '{probe}' is a "
                                             "broken link")
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise EndostateInputError(where, f"cannot write the {what}: '{probe}' is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise EndostateInputError(where, f"cannot write the {what}: folder '{probe}' is not "
                                         "writable")


# --- content hashes (feature cache) ------------------------------------------------

def row_digest(values: Sequence) -> str:
    """sha256 of a row's values (numbers as float64, booleans, text), in order."""
    h = hashlib.sha256()
    for v in values:
        if isinstance(v, (bool, np.bool_)):
            h.update(b"b1" if v else b"b0")
        elif isinstance(v, (int, float, np.integer, np.floating)):
            h.update(b"f" + struct.pack("<d", float(v)))
        else:
            b = str(v).encode("utf-8", "surrogatepass")
            h.update(b"s" + struct.pack("<q", len(b)) + b)
    return h.hexdigest()


def read_digested_rows(path: str | Path, columns: Sequence[str], digest_column: str,
                       digested: Sequence[str], max_bytes: int = MAX_CACHE_BYTES
                       ) -> tuple[list[dict], int]:
    """Rows of a cache table whose ``digest_column`` matches :func:`row_digest` of their
    ``digested`` values, as dicts of ``columns``; and how many rows were refused.

    A missing file gives no rows; an unreadable, oversized or foreign one gives
    no rows and refuses nothing (a broken cache is rebuilt, never trusted).
    """
    path = Path(path)
    if not path.is_file():
        return [], 0
    try:
        df = read_table(path, max_bytes=max_bytes)
    except EndostateInputError:
        return [], 0
    need = list(dict.fromkeys(list(columns) + list(digested) + [digest_column]))
    if not set(need) <= set(df.columns):
        return [], 0
    good, bad = [], 0
    for rec in df[need].to_dict("records"):
        if rec[digest_column] == row_digest([rec[c] for c in digested]):
            good.append({c: rec[c] for c in columns})
        else:
            bad += 1
    return good, bad


# --- posterior files ------------------------------------------------------------------

def import_arviz():
    """The arviz module, imported on first use (heavy: about a second, and only the
    calibration and its pages need it), without its import-time FutureWarnings."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import arviz  # lazy: heavy, only the calibration and its pages need it
    return arviz


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type's name when it has none."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def hdf5_structure_failure(path: Path) -> str | None:
    """None if every group and dataset header of the HDF5 file at ``path`` reads, else why not.

    Checked with h5py before h5netcdf opens the file: a File of h5netcdf whose
    opening fails prints "Exception ignored in File.close" when it is collected,
    while h5py's context manager closes cleanly (data chunks are read later, by
    the caller).
    """
    try:
        with h5py.File(path, "r") as f:
            f.visititems(lambda name, obj: None)
    except Exception as exc:  # not HDF5, a damaged superblock or object header
        return first_line(exc)
    return None


def read_inference_data(path: str | Path, max_bytes: int = MAX_POSTERIOR_BYTES):
    """An ArviZ InferenceData NetCDF, loaded into memory (a corrupted chunk is found here).

    One line for a missing, oversized or unreadable file.
    """
    path = Path(path)
    check_input_file(path, max_bytes, "posterior file")
    failure = hdf5_structure_failure(path)
    if failure is None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            az = import_arviz()
            try:
                idata = az.from_netcdf(str(path), engine="h5netcdf")
                for group in idata.groups():
                    idata[group].load()
            except Exception as exc:  # any unreadable file or chunk
                failure = first_line(exc)
    if failure is not None:
        raise EndostateInputError(path, f"not a readable posterior NetCDF ({failure[:200]})")
    return idata


def json_attr(attrs: Mapping, key: str, path: str | Path):
    """A JSON-valued attribute, decoded; one line if it is missing or not JSON."""
    if key not in attrs:
        raise EndostateInputError(path, f"attribute '{key}' missing")
    raw = attrs[key]
    if not isinstance(raw, str):
        raise EndostateInputError(path, f"attribute '{key}': expected JSON text, got "
                                        f"{type(raw).__name__}")
    try:
        return json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise EndostateInputError(path, f"attribute '{key}': not valid JSON "
                                        f"({str(exc).splitlines()[0][:120]})") from None


def check_posterior_variables(post, path: str | Path, shapes: Mapping[str, tuple],
                              positive: Sequence[str] = ()) -> None:
    """Check posterior variables: present, dims (chain, draw, ...) of the given
    trailing ``shapes``, numeric and finite (every data variable), and > 0 where
    named in ``positive``. One line naming the first problem."""
    for name, shape in shapes.items():
        if name not in post:
            raise EndostateInputError(path, f"posterior lacks variable '{name}'")
        var = post[name]
        dims = tuple(var.dims)
        if dims[:2] != ("chain", "draw") or tuple(var.shape[2:]) != tuple(shape):
            raise EndostateInputError(path, f"posterior variable '{name}': dims {dims} shape "
                                            f"{tuple(var.shape)}, expected (chain, draw) "
                                            f"then {tuple(shape)}")
    if post.sizes.get("chain", 0) < 1 or post.sizes.get("draw", 0) < 1:
        raise EndostateInputError(path, "posterior holds no draws")
    for name in post.data_vars:
        values = np.asarray(post[name].values)
        if not (np.issubdtype(values.dtype, np.number) or values.dtype == bool):
            raise EndostateInputError(path, f"posterior variable '{name}': expected numbers, "
                                            f"got {values.dtype}")
        if np.issubdtype(values.dtype, np.number) and not np.all(np.isfinite(values)):
            n = int(np.sum(~np.isfinite(values)))
            raise EndostateInputError(path, f"posterior variable '{name}': {n} non-finite "
                                            "value(s) (NaN or infinity)")
    for name in positive:
        if name in post and not np.all(np.asarray(post[name].values) > 0):
            raise EndostateInputError(path, f"posterior variable '{name}': expected positive "
                                            "values")
