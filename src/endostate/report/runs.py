"""The filtered runs as the report shows them: one :class:`RunView` a run.

:func:`filter_run` filters one log the way campaign work does (a row every
:data:`endostate.estimate.run.CAMPAIGN_STRIDE`-th sample, smoothed where the
method has a smoother); :func:`view_of` keeps what the figures need of it
(thinned to at most :data:`endostate.report.figures.MAX_POINTS` rows), with the
camera fixes marked used or refused; :func:`run_view` does both for run i of a
campaign. A caller that has filtered the runs already (the demo) hands the
views to :func:`endostate.report.build_report` and no log is filtered twice.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from endostate.estimate import ukf
from endostate.estimate.run import CAMPAIGN_STRIDE, compile_filter_log, filter_log
from endostate.io import Campaign, read_log, read_table
from endostate.report.figures import thin_index

#: Columns of the filter table kept for the figures (each with its ``_sd``).
PLOT_COLUMNS = ("force_n", "tip_x_mm", "tip_y_mm", "tip_theta_deg", "slack_mm")


class RunView(NamedTuple):
    """What the figures need of one filtered run (thinned), plus its summary."""

    run_id: str
    batch: str
    table: pd.DataFrame            # t_s and PLOT_COLUMNS (+ _sd), thinned to (T',)
    camera_t_s: np.ndarray         # (K,) times of the camera fixes, s
    camera: np.ndarray             # (K, 3) fixes: x mm, y mm, theta deg
    camera_status: np.ndarray | None  # (K,) 1 used, -1 refused (None: not reported)
    window: tuple                  # grinding window (start s, end s)
    truth: pd.DataFrame | None     # synthetic truth at the table's rows, or None
    summary: dict                  # the filter's summary numbers and the fix counts


def filter_run(log, model, method: str):
    """Filter one log for the report: (FilterResult, camera codes (T,) or None).

    Through :func:`endostate.estimate.run.filter_log`, a row every
    CAMPAIGN_STRIDE-th sample: "ukf" smoothed, with the per-sample camera
    sensor codes of its estimate; other methods without codes.
    """
    result = filter_log(log, model, method=method, smooth=method == "ukf",
                        output_stride=CAMPAIGN_STRIDE)
    codes = None if result.estimate is None else np.asarray(result.estimate.camera_status)
    return result, codes


def compile_filter_run(n_samples: int, model, method: str) -> None:
    """Compile ahead of time what :func:`filter_run` runs for logs of ``n_samples``
    samples (:func:`endostate.estimate.run.compile_filter_log`, the same options)."""
    compile_filter_log(n_samples, model, method=method, smooth=method == "ukf",
                       output_stride=CAMPAIGN_STRIDE)


def camera_marks(codes: np.ndarray | None) -> np.ndarray | None:
    """(T,) 1 where the filter used a camera fix, -1 where it refused one (innovation
    gate, or a failed update), 0 elsewhere, from the UKF's sensor codes
    (:data:`endostate.estimate.ukf.SENSOR_USED`, ``SENSOR_GATED``, ``SENSOR_FAILED``)."""
    if codes is None:
        return None
    codes = np.asarray(codes)
    refused = (codes == ukf.SENSOR_GATED) | (codes == ukf.SENSOR_FAILED)
    return np.where(codes == ukf.SENSOR_USED, 1, np.where(refused, -1, 0))


def _truth(camp: Campaign, run_id: str, log, table: pd.DataFrame, idx: np.ndarray):
    """The synthetic truth at the thinned rows, or None (optional decoration: a
    missing or unreadable truth file never fails the report)."""
    for suffix in (".parquet", ".csv"):
        path = camp.root / "truth" / f"{run_id}{suffix}"
        # run ids are safe names; a truth file linked out of the campaign is not read
        if path.is_file() and path.resolve().is_relative_to(camp.root.resolve()):
            try:
                rows = np.searchsorted(np.asarray(log.t_s), table["t_s"].to_numpy())
                return read_table(path).iloc[rows[idx]].reset_index(drop=True)
            except Exception:  # truth is optional decoration; never fail the report on it
                return None
    return None


def view_of(camp: Campaign, i: int, log, result, method: str,
            camera_codes: np.ndarray | None = None) -> RunView:
    """What the figures need of run i of the campaign, from its log, its filter result
    and (if the method gives them) the per-sample camera codes of :func:`filter_run`."""
    row = camp.runs.iloc[i]
    run_id = str(row["run_id"])
    table = result.table
    keep = ["t_s"] + [c for q in PLOT_COLUMNS for c in (q, f"{q}_sd")]
    idx = thin_index(len(table))
    has_fix = log.has_camera
    status = camera_marks(camera_codes)
    summary = {k: v for k, v in result.summary.items() if isinstance(v, (int, float, str))}
    summary["fixes"] = int(has_fix.sum())
    if method == "paper":  # the paper's estimator does not use the camera at all
        summary["fixes_used"] = summary["fixes_rejected"] = float("nan")
    if status is not None:
        summary.setdefault("fixes_used", int(np.sum(has_fix & (status > 0))))
        summary.setdefault("fixes_rejected", int(np.sum(has_fix & (status < 0))))
    return RunView(run_id=run_id, batch=str(row["batch"]),
                   table=table[keep].iloc[idx].reset_index(drop=True),
                   camera_t_s=np.asarray(log.t_s)[has_fix], camera=log.camera[has_fix],
                   camera_status=None if status is None else status[has_fix],
                   window=(float(row["grind_start_s"]), float(row["grind_end_s"])),
                   truth=_truth(camp, run_id, log, table, idx), summary=summary)


def run_view(camp: Campaign, i: int, model, method: str) -> RunView:
    """Filter run i of the campaign (smoothed where the method can) and keep what the
    figures need."""
    log = read_log(camp.log_path(str(camp.runs.iloc[i]["run_id"])))
    result, codes = filter_run(log, model, method)
    return view_of(camp, i, log, result, method, codes)
