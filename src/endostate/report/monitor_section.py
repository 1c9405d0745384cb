"""The report's section for a monitored run: removed mass with its band against
time, the target, the stop time and, for a synthetic run, the truth.

:func:`monitor_section` turns the monitor's rows (DESIGN 9) into a
:class:`~endostate.report.page.Section` (template ``report/monitor.html.j2``,
HTML autoescaped); :func:`monitor_report` runs the monitor and writes a
standalone page (``endostate monitor ... --report DIR``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from endostate.io import check_output_folder, read_table
from endostate.monitor.run import MonitorResult, monitor_log
from endostate.report.figures import new_figure, png_bytes
from endostate.report.page import Figure, Section, Table, render_page, write_page

#: Rows of the section's table: one a second of log time at most.
TABLE_EVERY_S = 1.0


def monitor_figure(rows: pd.DataFrame, target_mg: float, stop_s: float,
                   truth: pd.DataFrame | None = None) -> bytes:
    """PNG: mass mean and 5-95 % band (mg) against t_s, the target, the stop, the truth."""
    fig, ax = new_figure(figsize=(6.0, 3.0))
    t = rows["t_s"].to_numpy(float)
    ax.fill_between(t, rows["mass_q05_mg"], rows["mass_q95_mg"], color="C0", alpha=0.3, lw=0,
                    label="5-95 %")
    ax.plot(t, rows["mass_mean_mg"], color="C0", lw=1.0, label="mean")
    ax.axhline(target_mg, color="C3", ls="--", lw=0.9, label="target")
    if math.isfinite(stop_s):
        ax.axvline(stop_s, color="C2", ls=":", lw=1.2, label="stop")
    if truth is not None:
        ax.plot(truth["t_s"], truth["mass_true_mg"], color="k", lw=0.9, label="truth")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("removed mass (mg)")
    ax.legend(loc="upper left")
    return png_bytes(fig)


def monitor_section(rows: pd.DataFrame, target_mg: float, confidence: float, stop_s: float,
                    grind_start_s: float, batch_kind: str,
                    truth: pd.DataFrame | None = None, run_id: str = "") -> Section:
    """The section: texts, a thinned table (a row a second) and the figure.

    rows: the monitor's DESIGN 9 rows; truth: optional (t_s, mass_true_mg) of a
    synthetic run."""
    t = rows["t_s"].to_numpy(float)
    keep = (np.r_[np.flatnonzero(np.diff(np.floor(t / TABLE_EVERY_S)) > 0), len(rows) - 1]
            if len(rows) else np.zeros(0, int))
    caption = ("Removed mass so far (mean, 5-95 % predictive band) against time; dashed: "
               "target; dotted: stop time" + ("; black: the synthetic run's true removal"
                                              if truth is not None else "") + ".")
    return Section("monitor", "Monitored run" + (f": {run_id}" if run_id else ""),
                   "report/monitor.html.j2", {
        "target_mg": float(target_mg), "confidence": float(confidence),
        "batch_kind": batch_kind,
        "grind_start": (f"{grind_start_s:.3f} s" if math.isfinite(grind_start_s)
                        else "? (no contact detected)"),
        "stop_line": (f"stop at {stop_s:.3f} s" if math.isfinite(stop_s)
                      else "no stop (the confidence was not reached)"),
        "figure": Figure(monitor_figure(rows, target_mg, stop_s, truth),
                         "removed mass against time with its 5-95 % band, the target and "
                         "the stop time", caption),
        "table": Table(rows.iloc[np.unique(keep)].reset_index(drop=True)),
    })


def monitor_report(log_path, posterior_path, target_mg: float, report_dir, *,
                   truth: pd.DataFrame | None = None, **monitor_kw) -> MonitorResult:
    """``endostate monitor ... --report DIR``: :func:`endostate.monitor.run.monitor_log`,
    then a standalone page of its rows, DIR/index.html. Returns the MonitorResult."""
    report_dir = check_output_folder(report_dir, "report folder")
    report_dir.mkdir(parents=True, exist_ok=True)
    res = monitor_log(log_path, posterior_path, target_mg, **monitor_kw)
    rows = read_table(res.out)
    batch = monitor_kw.get("batch")
    section = monitor_section(rows, target_mg, monitor_kw.get("confidence", 0.9), res.stop_s,
                              res.grind_start_s, f"batch {batch}" if batch else "new batch",
                              truth=truth, run_id=Path(log_path).stem)
    html = render_page("endostate monitor", f"log {Path(log_path).name}", [section],
                       footer="Made by endostate.report.monitor_section.monitor_report.")
    write_page(html, Path(report_dir) / "index.html")
    return res
