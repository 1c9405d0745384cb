"""Filter a sensor log: the friendly layer over the estimators (DESIGN 4, 7).

:func:`filter_log` turns a :class:`~endostate.io.SensorLog` into the DESIGN 7
filter-output table; :func:`filter_file` is what ``endostate filter`` calls.
Methods: "ukf" (the default: the endoscope UKF of
:mod:`endostate.estimate.endoscope`, filtered or, with smooth=True, smoothed)
and "paper" (the baseline, no uncertainty). :func:`write_netcdf` writes the
full covariances of a UKF estimate.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import xarray as xr

from endostate.errors import EndostateInputError
from endostate.estimate.endoscope import (check_stride, compile_filter, filter_arrays,
                                          model_params, output_names, screen_log,
                                          state_names)
from endostate.estimate.paper import paper_estimate
from endostate.io import (TABLE_SUFFIXES, SensorLog, atomic_path, check_output_file,
                          check_path_text, read_log, write_table)
from endostate.params import Model, load_model

METHODS = ("ukf", "paper")  #: the first is the default
#: Output stride of campaign-level work (run features, reports, the demo): a
#: row every 10th sample, 100 Hz for 1 kHz logs. The filter still uses every
#: sample; the unscented output transform, most of the UKF's cost, runs at the
#: kept samples only. Force and tip angle change on the scale of seconds while
#: grinding, so the energy integrals and angle quantiles of the run features
#: do not need 1 kHz (a test compares stride 1 and 10).
CAMPAIGN_STRIDE = 10
#: Mean camera NIS per observed element (``camera_nis_per_dof`` of a summary) above
#: which :func:`consistency_warnings` warns. It is about 1 when the camera's stated
#: sds and the model hold: 0.91-0.96 on endostate.sim.world's logs (the gate cuts
#: the tail), the mean over N fixes of 3 elements scattering by sqrt(2 / 3N), 0.02
#: for a full-length log. A camera 1.5 times noisier than its model file reads about
#: 1.8 (docs/decisions.md, "The camera's innovations as a check of its noise").
CAMERA_NIS_WARN = 1.3


def check_method(method: str) -> str:
    """``method`` if it is one of :data:`METHODS`, else EndostateInputError (one line)."""
    if method not in METHODS:
        raise EndostateInputError("--method", f"unknown method '{method}' "
                                              f"(expected one of {', '.join(METHODS)})")
    return method


class FilterResult(NamedTuple):
    """A filtered log: the DESIGN 7 table and a summary (samples, fixes, log-likelihood, seconds)."""

    table: pd.DataFrame
    summary: dict
    estimate: Any = None  #: the EndoscopeEstimate (method "ukf"), else None


def consistency_warnings(summary: dict) -> list[str]:
    """Lines, one per sign in a filter summary that the model file's sensor noise does
    not fit this log: the camera's mean NIS per element above CAMERA_NIS_WARN (its
    fixes scatter more than camera_pos_sd_mm and camera_angle_sd_deg say, or the
    camera or the model is off). Empty when nothing is amiss or no fix was used."""
    nis = summary.get("camera_nis_per_dof", float("nan"))
    if not np.isfinite(nis) or nis <= CAMERA_NIS_WARN:
        return []
    return [f"camera innovations are {nis:.2f} times their stated variance (mean NIS per "
            f"element over {summary.get('fixes_used', 0)} fixes; about 1 if the camera's sds "
            f"and the model hold): the stated sds of slack, tip and force may be too small; "
            f"check camera_pos_sd_mm and camera_angle_sd_deg in the model file, or the "
            f"camera's calibration"]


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


def _paper_table(log: SensorLog, model: Model, where: str = "log") -> tuple[pd.DataFrame, dict]:
    """The paper's estimate as a DESIGN 7 table, and the screened-sample counts.

    Implausible samples are screened as for the UKF (estimate/endoscope.py):
    their rows are NaN (the paper's estimator has no state to bridge them).
    """
    delta, fcell, _, counts = screen_log(log, model_params(model), where)
    est = paper_estimate(delta, fcell, model.endoscope)
    q = np.asarray(est.q_rad)
    tip = np.asarray(est.tip)
    means = {"force_n": np.asarray(est.force_n), "slack_mm": np.zeros(log.n_samples),
             "tip_x_mm": tip[:, 0], "tip_y_mm": tip[:, 1],
             "tip_theta_deg": np.rad2deg(tip[:, 2])}
    means.update({f"q{i + 1}_rad": q[:, i] for i in range(q.shape[1])})
    means["slack_mm"] = np.where(np.isfinite(means["force_n"]), 0.0, np.nan)
    return estimate_table(log.t_s, means, {}, q.shape[1]), counts


def _ukf(log: SensorLog, model: Model, smooth: bool, spindle_rpm: float | None,
         full_cov: bool, output_stride: int = 1, where: str = "log"):
    # the table holds one of the two estimates: derive only its outputs
    est = filter_arrays(log, model, smooth=smooth, spindle_rpm=spindle_rpm, full_cov=full_cov,
                        output_stride=output_stride, where=where, filtered_outputs=not smooth)
    means, sds = est.columns(smoothed=smooth)
    table = estimate_table(log.t_s[est.output_index], means, sds, est.n_links)
    summary = {"method": "ukf", "smoothed": bool(smooth), "samples": log.n_samples,
               "fixes_used": est.fixes_used, "fixes_rejected": est.fixes_rejected,
               "lvdt_bridged": est.lvdt_bridged, "fcell_refused": est.fcell_refused,
               "camera_refused": est.camera_refused, "windows_gated": est.windows_gated,
               "windows_reopened": est.windows_reopened,
               "camera_nis_per_dof": est.camera_nis_per_dof,
               "loadcell_nis": est.loadcell_nis,
               "loglik": float(est.log_likelihood)}
    summary.update({f"health_{k}": v for k, v in est.health_counts().items()})
    return table, summary, est


def filter_log(log: SensorLog, model: Model, method: str = "ukf", smooth: bool = False,
               spindle_rpm: float | None = None, full_cov: bool = False,
               output_stride: int = 1, where: str = "log") -> FilterResult:
    """Estimate pose, force and slack for every sample of a log.

    method: "ukf" (default) or "paper" (the baseline; its _sd columns are NaN,
    it has no smoother; its rows are NaN at implausible samples). smooth: the
    unscented RTS smoother's estimates instead
    of the filtered ones. spindle_rpm: spindle speed for the load-cell boxcar
    (default: the model's). full_cov: keep the full covariances in
    ``result.estimate`` (for :func:`write_netcdf`). output_stride: a row at
    every output_stride-th sample only (the filter still uses every sample;
    the UKF's output transform is most of its cost, so campaign-level work
    such as run features uses a stride). where: the log's name in error
    messages.
    """
    check_method(method)
    start = time.perf_counter()
    estimate = None
    if method == "paper":
        if smooth:
            raise EndostateInputError("--smooth", "the paper's method has no smoother "
                                                  "(use --method ukf)")
        table, counts = _paper_table(log, model, where)
        table = table.iloc[::check_stride(output_stride)].reset_index(drop=True)
        summary = {"method": method, "smoothed": False, "samples": log.n_samples,
                   "fixes_used": 0, "fixes_rejected": 0, **counts, "loglik": float("nan")}
    else:
        table, summary, estimate = _ukf(log, model, smooth, spindle_rpm, full_cov,
                                        check_stride(output_stride), where)
    summary["seconds"] = time.perf_counter() - start
    return FilterResult(table=table, summary=summary, estimate=estimate)


def compile_filter_log(n_samples: int, model: Model, method: str = "ukf", smooth: bool = False,
                       spindle_rpm: float | None = None, full_cov: bool = False,
                       output_stride: int = 1) -> None:
    """Compile ahead of time what :func:`filter_log` runs for a log of ``n_samples``
    samples with these options (:func:`endostate.estimate.endoscope.compile_filter`;
    "paper" has nothing to compile). A later filter_log call with that length and
    those options does not compile."""
    check_method(method)
    if method == "ukf":
        compile_filter(n_samples, model, smooth=smooth, spindle_rpm=spindle_rpm,
                       full_cov=full_cov, output_stride=check_stride(output_stride),
                       filtered_outputs=not smooth)


def estimate_dataset(estimate, model: Model, smoothed: bool):
    """An xarray Dataset of a UKF estimate with its full covariances.

    Variables: mean (time, quantity), cov (time, quantity, quantity_b) of the
    DESIGN 7 quantities; state_mean (time, state), state_cov (time, state,
    state_b); health, loadcell_status, camera_status (time). Attributes: model,
    model_fingerprint, smoothed, log_likelihood, fixes_used, fixes_rejected,
    window_s.
    """
    m = estimate.smoothed if smoothed else estimate.filtered
    if m is None or m.cov is None or m.state_cov is None:
        raise ValueError("the estimate has no full covariances: filter with full_cov=True")
    q = list(output_names(estimate.n_links))
    st = list(state_names(estimate.n_links))
    if m.state_mean.shape[-1] > len(st):         # a [scope] with the camera's calibration
        st = list(state_names(estimate.n_links, camera=True))
    idx = estimate.output_index
    t = estimate.t_s[idx]
    ds = xr.Dataset(
        {"mean": (("time", "quantity"), m.mean), "cov": (("time", "quantity", "quantity_b"), m.cov),
         "state_mean": (("time", "state"), m.state_mean),
         "state_cov": (("time", "state", "state_b"), m.state_cov),
         "health": ("time", estimate.health[idx].astype(np.int32)),
         "loadcell_status": ("time", estimate.loadcell_status[idx].astype(np.int8)),
         "camera_status": ("time", estimate.camera_status[idx].astype(np.int8))},
        coords={"time": ("time", t, {"units": "s", "long_name": "t_s"}),
                "quantity": q, "quantity_b": q, "state": st, "state_b": st},
        attrs={"model": model.name, "model_fingerprint": model.fingerprint,
               "smoothed": int(bool(smoothed)), "log_likelihood": float(estimate.log_likelihood),
               "fixes_used": int(estimate.fixes_used),
               "fixes_rejected": int(estimate.fixes_rejected),
               "window_s": float(estimate.window_s),
               "health_bits": "ukf core 1..128 (endostate.estimate.ukf.HEALTH_*), "
                              "256 time_gap, 512 fcell_missing, 1024 empty_window, "
                              "2048 partial_window, 4096 lvdt_bridged, 8192 fcell_refused, "
                              "16384 camera_refused"})
    return ds


def write_netcdf(estimate, model: Model, path: str | Path, smoothed: bool) -> Path:
    """Write :func:`estimate_dataset` to a NetCDF file (h5netcdf), atomically."""
    path = Path(path)
    ds = estimate_dataset(estimate, model, smoothed)
    with atomic_path(path) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")
    return path


def filter_file(log_path: str | Path, model_path: str | Path | None = None,
                out_path: str | Path | None = None, method: str = "ukf",
                smooth: bool = False, netcdf_path: str | Path | None = None,
                spindle_rpm: float | None = None) -> FilterResult:
    """Read a log, filter it, write the table (default: LOG_filtered.csv beside it).

    netcdf_path: also write the full covariances there (method "ukf" only).
    spindle_rpm: spindle speed for the load-cell boxcar (default: the model's).
    The summary gains "out" (and "netcdf").
    """
    log_path = Path(log_path)
    if netcdf_path is not None and method != "ukf":
        raise EndostateInputError("--netcdf", f"method '{method}' has no covariances "
                                              "(use --method ukf)")
    check_path_text(log_path)
    out = Path(out_path) if out_path is not None else log_path.with_name(
        f"{log_path.stem}_filtered.csv")
    check_output_file(out, TABLE_SUFFIXES, "filter output")  # before any work
    if netcdf_path is not None:
        check_output_file(netcdf_path, what="NetCDF output")
    model = load_model(model_path)
    log = read_log(log_path)
    result = filter_log(log, model, method=method, smooth=smooth, spindle_rpm=spindle_rpm,
                        full_cov=netcdf_path is not None, where=str(log_path))
    write_table(result.table, out)
    result.summary["out"] = str(out)
    if netcdf_path is not None:
        write_netcdf(result.estimate, model, netcdf_path, smoothed=smooth)
        result.summary["netcdf"] = str(netcdf_path)
    return result
