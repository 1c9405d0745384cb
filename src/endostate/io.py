"""Logs, campaigns and outputs: read, validate, write atomically (DESIGN 7).

This is the one place where files are read and checked. Every problem with a
file raises :class:`~endostate.errors.EndostateInputError` with one line naming
the file, the row or column, and what was expected. Every file endostate writes
goes through :func:`atomic_path`: it is written beside its destination under a
temporary name and renamed into place only when complete, so an existing file
is never lost or half-overwritten.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import numpy as np
import pandas as pd

from endostate.errors import EndostateInputError

LOG_REQUIRED = ("t_s", "delta_mm", "fcell_n")
LOG_CAMERA = ("cam_x_mm", "cam_y_mm", "cam_theta_deg")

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
        """(T, 3) camera fixes (x mm, y mm, theta deg), NaN where there is none."""
        return np.stack([self.cam_x_mm, self.cam_y_mm, self.cam_theta_deg], axis=-1)

    @property
    def has_camera(self) -> np.ndarray:
        """(T,) bool: a complete camera fix at this sample."""
        return np.all(np.isfinite(self.camera), axis=-1)


class Campaign(NamedTuple):
    """A campaign folder (DESIGN 7): its root and the validated ``runs.csv`` table."""

    root: Path
    runs: pd.DataFrame

    def log_path(self, run_id: str) -> Path:
        row = self.runs.loc[self.runs["run_id"] == run_id]
        if row.empty:
            raise EndostateInputError(self.root / "runs.csv", f"no run with run_id '{run_id}'")
        return self.root / str(row["log"].iloc[0])

    @property
    def weighed(self) -> pd.DataFrame:
        """Runs with both weighings."""
        r = self.runs
        return r.loc[r["mass_before_g"].notna() & r["mass_after_g"].notna()]


# --- writing -----------------------------------------------------------------

def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On any exception the temporary file is removed and ``path`` is untouched.
    The suffix is kept so writers that look at it (Parquet, NetCDF) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}",
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; use the usual mode
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_text(text: str, path: str | Path) -> Path:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_table(df: pd.DataFrame, path: str | Path) -> Path:
    """Write a table atomically as CSV or Parquet (chosen by the suffix)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise EndostateInputError(path, f"unknown table format '{suffix}' "
                                        f"(expected one of {', '.join(TABLE_SUFFIXES)})")
    with atomic_path(path) as tmp:
        if suffix == ".csv":
            df.to_csv(tmp, index=False)
        else:
            df.to_parquet(tmp, index=False)
    return path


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

def read_table(path: str | Path, max_rows: int | None = None) -> pd.DataFrame:
    """Read a CSV or Parquet table; a missing, unreadable or empty file is one clear error.

    max_rows: refuse a table with more data rows, before reading it whole.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise EndostateInputError(path, f"unknown table format '{suffix}' "
                                        f"(expected one of {', '.join(TABLE_SUFFIXES)})")
    if not path.is_file():
        raise EndostateInputError(path, "file not found")
    if path.stat().st_size == 0:
        raise EndostateInputError(path, "empty file (expected a header row and data)")
    try:
        if suffix == ".csv":
            df = pd.read_csv(path, skipinitialspace=True,
                             nrows=None if max_rows is None else max_rows + 1)
        else:
            if max_rows is not None:
                import pyarrow.parquet as pq

                rows = pq.ParquetFile(path).metadata.num_rows
                if rows > max_rows:
                    raise _TooLong(rows)
            df = pd.read_parquet(path)
    except _TooLong as exc:
        raise EndostateInputError(path, f"{exc.rows} rows, above the limit of {max_rows} "
                                        "(split the log)") from None
    except pd.errors.EmptyDataError:
        raise EndostateInputError(path, "empty file (expected a header row and data)") from None
    except Exception as exc:  # parser errors of either format
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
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


def read_campaign(folder: str | Path) -> Campaign:
    """Read and validate a campaign folder's ``runs.csv`` (DESIGN 7).

    Checks columns, numbers, unique run ids, that every log exists, that both
    weighings are given or neither, that mass_after_g <= mass_before_g, and
    that the grinding window is ordered.
    """
    root = Path(folder)
    if not root.is_dir():
        raise EndostateInputError(root, "campaign folder not found")
    path = root / "runs.csv"
    df = read_table(path)
    if len(df) == 0:
        raise EndostateInputError(path, "no runs (expected at least one data row)")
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
    dup = out["run_id"].duplicated()
    if dup.any():
        i = int(np.flatnonzero(dup.to_numpy())[0])
        raise EndostateInputError(path, f"{_row_label(df, i)}, column 'run_id': "
                                        f"duplicate run id '{out['run_id'].iloc[i]}'")
    for c in RUNS_NUMERIC:
        out[c] = numeric_column(df, c, path, allow_nan=c in RUNS_OPTIONAL)
    for i in range(len(out)):
        row = out.iloc[i]
        where = _row_label(df, i)
        if not (row["spindle_rpm"] > 0 and row["tool_diameter_mm"] > 0):
            raise EndostateInputError(path, f"{where}: spindle_rpm and tool_diameter_mm "
                                            "must be positive")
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
        log = root / str(row["log"])
        if not log.is_file():
            raise EndostateInputError(path, f"{where}, run '{row['run_id']}': log file "
                                            f"'{row['log']}' not found")
    return Campaign(root=root, runs=out)


def write_campaign_runs(runs: pd.DataFrame, folder: str | Path) -> Path:
    """Write a campaign's ``runs.csv`` (columns in DESIGN 7 order) atomically."""
    return write_table(runs.loc[:, list(RUNS_COLUMNS)], Path(folder) / "runs.csv")
