"""Filter a sensor log: the friendly layer over the estimators (DESIGN 4, 7).

:func:`filter_log` turns a :class:`~endostate.io.SensorLog` into the DESIGN 7
filter-output table; :func:`filter_file` is what ``endostate filter`` calls.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from endostate.errors import EndostateInputError
from endostate.io import SensorLog, read_log, write_table
from endostate.params import Model, load_model

METHODS = ("paper",)  # "ukf" joins when estimate/endoscope.py is finished (issue 3)


class FilterResult(NamedTuple):
    """A filtered log: the DESIGN 7 table and a summary (samples, fixes, log-likelihood, seconds)."""

    table: pd.DataFrame
    summary: dict


def output_columns(n_links: int) -> list[str]:
    """DESIGN 7 filter-output columns, in order: t_s, then each quantity and its _sd."""
    names = ["force_n", "slack_mm", "tip_x_mm", "tip_y_mm", "tip_theta_deg"]
    names += [f"q{i + 1}_rad" for i in range(n_links)]
    cols = ["t_s"]
    for name in names:
        cols += [name, f"{name}_sd"]
    return cols


def estimate_table(t_s: np.ndarray, means: dict[str, np.ndarray],
                   sds: dict[str, np.ndarray], n_links: int) -> pd.DataFrame:
    """Assemble the DESIGN 7 table from per-quantity means and sds (missing sds -> NaN)."""
    data = {"t_s": np.asarray(t_s)}
    for col in output_columns(n_links)[1::2]:
        data[col] = np.asarray(means[col], float)
        data[f"{col}_sd"] = np.asarray(sds.get(col, np.full(len(t_s), np.nan)), float)
    return pd.DataFrame(data, columns=output_columns(n_links))


def _paper_table(log: SensorLog, model: Model) -> pd.DataFrame:
    from endostate.estimate.paper import paper_estimate

    est = paper_estimate(log.delta_mm, log.fcell_n, model.endoscope)
    q = np.asarray(est.q_rad)
    tip = np.asarray(est.tip)
    means = {"force_n": np.asarray(est.force_n), "slack_mm": np.zeros(log.n_samples),
             "tip_x_mm": tip[:, 0], "tip_y_mm": tip[:, 1],
             "tip_theta_deg": np.rad2deg(tip[:, 2])}
    means.update({f"q{i + 1}_rad": q[:, i] for i in range(q.shape[1])})
    return estimate_table(log.t_s, means, {}, q.shape[1])


def _ukf_result(log: SensorLog, model: Model, smooth: bool, spindle_rpm: float | None,
                full_cov: bool):
    from endostate.estimate.endoscope import filter_arrays

    est = filter_arrays(log, model, smooth=smooth, spindle_rpm=spindle_rpm, full_cov=full_cov)
    means, sds = est.columns(smoothed=smooth)
    table = estimate_table(log.t_s, means, sds, est.n_links)
    summary = {"method": "ukf", "smoothed": smooth, "samples": log.n_samples,
               "fixes_used": est.fixes_used, "fixes_rejected": est.fixes_rejected,
               "loglik": float(est.log_likelihood)}
    summary.update({f"flag_{k}": v for k, v in est.health_counts().items()})
    return table, summary, est


def filter_log(log: SensorLog, model: Model, method: str = "ukf",
               smooth: bool = False, spindle_rpm: float | None = None) -> FilterResult:
    """Estimate pose, force and slack for every sample of a log.

    method: "ukf" (the unscented Kalman filter of estimate/endoscope.py, with
    sds; ``smooth=True`` for the unscented RTS smoother) or "paper" (the
    baseline; its _sd columns are NaN). spindle_rpm: for the load cell's
    chatter filter (default: the model's).
    """
    if method not in METHODS:
        raise EndostateInputError("--method", f"unknown method '{method}' "
                                              f"(expected one of {', '.join(METHODS)})")
    start = time.perf_counter()
    if method == "ukf":
        table, summary, _ = _ukf_result(log, model, smooth, spindle_rpm, full_cov=False)
    else:
        if smooth:
            raise EndostateInputError("--smooth", "the paper's method has no smoother "
                                                  "(use --method ukf)")
        table = _paper_table(log, model)
        summary = {"method": method, "samples": log.n_samples,
                   "fixes_used": 0, "fixes_rejected": 0, "loglik": float("nan")}
    summary["seconds"] = time.perf_counter() - start
    return FilterResult(table=table, summary=summary)


def write_covariances(est, path: str | Path, smoothed: bool = False) -> Path:
    """Write the full per-sample state and output covariances as NetCDF, atomically."""
    import xarray as xr

    from endostate.estimate.endoscope import output_names, state_names
    from endostate.io import atomic_path

    m = est.smoothed if smoothed else est.filtered
    outs, states = list(output_names(est.n_links)), list(state_names(est.n_links))
    ds = xr.Dataset(
        {"output_mean": (("t", "output"), np.asarray(m.mean)),
         "output_cov": (("t", "output", "output2"), np.asarray(m.cov)),
         "state_mean": (("t", "state"), np.asarray(m.state_mean)),
         "state_cov": (("t", "state", "state2"), np.asarray(m.state_cov))},
        coords={"t_s": ("t", np.asarray(est.t_s)), "output": outs, "output2": outs,
                "state": states, "state2": states},
        attrs={"smoothed": int(smoothed), "log_likelihood": float(est.log_likelihood)})
    with atomic_path(path) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")
    return Path(path)


def filter_file(log_path: str | Path, model_path: str | Path | None = None,
                out_path: str | Path | None = None, method: str = "ukf",
                smooth: bool = False, netcdf_path: str | Path | None = None,
                spindle_rpm: float | None = None) -> FilterResult:
    """Read a log, filter it, write the table (default: LOG_filtered.csv beside it).

    netcdf_path: also write the full covariances (ukf only).
    """
    start = time.perf_counter()
    log_path = Path(log_path)
    model = load_model(model_path)
    log = read_log(log_path)
    if netcdf_path is not None and method != "ukf":
        raise EndostateInputError("--netcdf", "full covariances need --method ukf")
    if method == "ukf" and netcdf_path is not None:
        table, summary, est = _ukf_result(log, model, smooth, spindle_rpm, full_cov=True)
        result = FilterResult(table=table, summary=summary)
    else:
        result = filter_log(log, model, method=method, smooth=smooth, spindle_rpm=spindle_rpm)
    out = Path(out_path) if out_path is not None else log_path.with_name(
        f"{log_path.stem}_filtered.csv")
    write_table(result.table, out)
    if netcdf_path is not None:
        write_covariances(est, netcdf_path, smoothed=smooth)
        result.summary["netcdf"] = str(netcdf_path)
    result.summary["seconds"] = time.perf_counter() - start
    result.summary["out"] = str(out)
    return result
