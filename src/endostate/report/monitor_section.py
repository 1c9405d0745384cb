"""The report's section for a monitored run (issue 11): removed mass with its
band against time, the target, the stop time and, for a synthetic run, the
truth. :func:`monitor_section_data` returns plain data (the figure as PNG
bytes, :mod:`.figures`); :func:`render_monitor_section` renders it with the
Jinja2 template ``templates/monitor_section.html.j2`` (autoescape on: every
text from a file reaches the page escaped); :func:`write_monitor_page` writes
a standalone page (``endostate monitor ... --report DIR``).
"""

from __future__ import annotations

import base64
import math
from pathlib import Path

import numpy as np
import pandas as pd

from endostate.io import write_text
from endostate.report.figures import plt, png_bytes

#: Rows of the summary table: one a second of log time at most.
TABLE_EVERY_S = 1.0


def monitor_figure(rows: pd.DataFrame, target_mg: float, stop_s: float,
                   truth: pd.DataFrame | None = None) -> bytes:
    """PNG: mass mean and 5-95 % band (mg) against t_s, target, stop, truth."""
    fig, ax = plt.subplots(figsize=(6.0, 3.0))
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


def monitor_section_data(rows: pd.DataFrame, target_mg: float, confidence: float,
                         stop_s: float, grind_start_s: float, batch_kind: str,
                         truth: pd.DataFrame | None = None, run_id: str = "") -> dict:
    """The section's data: texts, a thinned table (a row a second) and the figure.

    rows: the monitor's DESIGN 9 rows; truth: optional (t_s, mass_true_mg) of a
    synthetic run."""
    keep = np.r_[np.flatnonzero(np.diff(np.floor(rows["t_s"].to_numpy() / TABLE_EVERY_S)) > 0),
                 len(rows) - 1] if len(rows) else np.zeros(0, int)
    table = rows.iloc[np.unique(keep)]
    fmt = lambda v: "" if not np.isfinite(v) else f"{v:.4g}"  # noqa: E731
    return {
        "run_id": run_id, "target_mg": float(target_mg), "confidence": float(confidence),
        "batch_kind": batch_kind,
        "grind_start": (f"{grind_start_s:.3f} s" if math.isfinite(grind_start_s)
                        else "? (no contact detected)"),
        "stop_line": (f"stop at {stop_s:.3f} s" if math.isfinite(stop_s)
                      else "no stop (the confidence was not reached)"),
        "has_truth": truth is not None,
        "columns": list(rows.columns),
        "rows": [[fmt(float(v)) for v in r] for r in table.to_numpy(float)],
        "figure_png": monitor_figure(rows, target_mg, stop_s, truth),
    }


def _env():
    # lazy: jinja2 only when a page is rendered
    import jinja2

    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(Path(__file__).parent / "templates")),
        autoescape=True, undefined=jinja2.StrictUndefined)


def render_monitor_section(data: dict) -> str:
    """HTML of the section (Jinja2, autoescaped)."""
    ctx = dict(data)
    ctx["figure_b64"] = base64.b64encode(data["figure_png"]).decode("ascii")
    return _env().get_template("monitor_section.html.j2").render(**ctx)


def write_monitor_page(data: dict, folder: str | Path, title: str = "endostate monitor") -> Path:
    """A standalone page FOLDER/index.html with the section (written atomically)."""
    import markupsafe

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    html = _env().get_template("monitor_page.html.j2").render(
        title=title, section=markupsafe.Markup(render_monitor_section(data)))
    return write_text(html, folder / "index.html")


def monitor_report(log_path, posterior_path, target_mg: float, report_dir, *,
                   truth: pd.DataFrame | None = None, **monitor_kw):
    """``endostate monitor ... --report DIR``: :func:`endostate.monitor.run.monitor_log`,
    then the standalone page of its rows in DIR. Returns the MonitorResult."""
    from endostate.io import check_output_folder, read_table
    from endostate.monitor.run import monitor_log

    check_output_folder(report_dir, "report folder")
    res = monitor_log(log_path, posterior_path, target_mg, **monitor_kw)
    rows = read_table(res.out)
    batch = monitor_kw.get("batch")
    kind = f"batch {batch}" if batch else "new batch"
    data = monitor_section_data(rows, target_mg, monitor_kw.get("confidence", 0.9), res.stop_s,
                                res.grind_start_s, kind, truth=truth,
                                run_id=Path(log_path).stem)
    write_monitor_page(data, report_dir)
    return res
