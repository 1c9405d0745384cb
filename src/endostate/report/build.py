"""Build the calibration report of a campaign (``endostate report``).

:func:`build_report` writes ``OUT/report.html`` (one self-contained page,
figures embedded as PNG, opens offline), ``OUT/summary.md`` and
``OUT/predictions.csv`` (the DESIGN 7 prediction table, identical to
``endostate predict`` with the same seed). Its steps: read the posterior, the
run features and the filtered runs (:func:`load_inputs`), draw the predictive
(:func:`endostate.report.predictive.predictive_draws`) and the runs of calibrated
batches again as runs of a new batch (:func:`~endostate.report.predictive.new_batch_draws`),
turn it all into data
(:func:`endostate.report.data.report_data`), the data into sections
(:data:`endostate.report.sections.REPORT_SECTIONS`), the sections into HTML
and Markdown through the templates (:func:`write_report`).

Building a report never calibrates. The posterior: the ``posterior`` argument
if given, else ``CAMPAIGN/posterior.nc`` (what ``endostate calibrate`` writes by
default); if neither exists, one line (:class:`~endostate.errors.EndostateInputError`)
says so and names the command that makes it. The run features come from the
feature cache with the filter method the posterior was made with; the per-run
figures re-filter each log with ``method`` (default: that same method),
smoothed where the method has a smoother.
"""

from __future__ import annotations

import datetime as dt
import time
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import pandas as pd
from tqdm.auto import tqdm

from endostate.calibrate.features import campaign_features
from endostate.calibrate.predict import read_posterior
from endostate.errors import EndostateInputError
from endostate.io import (Campaign, check_output_file, check_output_folder, read_campaign,
                          write_table, write_text)
from endostate.params import load_model
from endostate.report.data import ReportData, plot_method_of, report_data
from endostate.report.page import render_page, write_page
from endostate.report.predictive import new_batch_draws, predictive_draws
from endostate.report.runs import RunView, run_view
from endostate.report.sections import REPORT_SECTIONS, summary_markdown

#: The posterior file ``endostate calibrate`` writes in the campaign folder by default.
DEFAULT_POSTERIOR = "posterior.nc"
#: The files a report folder gets.
REPORT_FILES = ("report.html", "predictions.csv", "summary.md")


def resolve_posterior(camp: Campaign, posterior: str | Path | None) -> Path:
    """The posterior file: ``posterior`` if given, else CAMPAIGN/posterior.nc if it
    exists; else one line saying how to make it (the report never calibrates)."""
    if posterior is not None:
        return Path(posterior)
    default = camp.root / DEFAULT_POSTERIOR
    if not default.is_file():
        raise EndostateInputError(
            default, f"no posterior (the report does not calibrate): run `endostate "
                     f"calibrate {camp.root}` first, or give one with --posterior FILE.nc")
    return default


class ReportInputs(NamedTuple):
    """What a report is made from: the posterior (idata, its attributes, its path),
    the run features and one view per run (runs.csv order), the figures' filter
    method and the notes about it."""

    idata: object
    attrs: dict
    posterior: Path
    features: pd.DataFrame
    views: tuple[RunView, ...]
    plot_method: str
    notes: tuple[str, ...]


def load_inputs(camp: Campaign, model, posterior: str | Path | None = None,
                method: str | None = None, progress: bool = True,
                features: pd.DataFrame | None = None,
                views: Sequence[RunView] | None = None, scheduler: str | None = "synchronous",
                n_workers: int = 2) -> ReportInputs:
    """Read the posterior and compute (or take) the features (the runs not in the
    feature cache on ``scheduler``) and run views."""
    post_path = resolve_posterior(camp, posterior)
    idata, attrs = read_posterior(post_path, model.fingerprint, model.removal.n_harmonics)
    feat_method = str(attrs.get("method", "paper"))
    if features is None:
        features = campaign_features(camp, model, method=feat_method, progress=progress,
                                     scheduler=scheduler, n_workers=n_workers)
    plot_method, notes = plot_method_of(method, feat_method)
    if views is None:
        views = [run_view(camp, i, model, plot_method)
                 for i in tqdm(range(len(camp.runs)), desc="report: filter runs", unit="run",
                               disable=not progress)]
    if [v.run_id for v in views] != list(features["run_id"].astype(str)):
        raise EndostateInputError("build_report", "views and features must list the "
                                                  "campaign's runs in runs.csv order")
    return ReportInputs(idata=idata, attrs=attrs, posterior=post_path, features=features,
                        views=tuple(views), plot_method=plot_method, notes=notes)


def write_report(data: ReportData, out: Path, t0: float | None = None) -> Path:
    """Render the data's sections and write report.html, predictions.csv and
    summary.md into ``out``; return the page's path. t0: the
    :func:`time.perf_counter` at the start (for the footer's seconds)."""
    sections = [make(data) for make in REPORT_SECTIONS]
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    footer = f"Made by endostate.report.build_report on {stamp}"
    if t0 is not None:
        footer += f" in {time.perf_counter() - t0:.0f} s"
    s = data.stats
    html = render_page(f"endostate report: {data.name}",
                       f"{s.runs} runs, {s.weighed} weighed, {s.calibrated_on} in the calibration",
                       sections, footer + ".")
    out.mkdir(parents=True, exist_ok=True)
    page = out / "report.html"
    write_page(html, page)
    write_table(data.predictions, out / "predictions.csv")
    write_text(summary_markdown(data, page.name), out / "summary.md")
    return page


def build_report(campaign, posterior=None, out=None, model_path=None, method: str | None = None,
                 detail_runs: int = 3, seed: int = 0, progress: bool = True,
                 features: pd.DataFrame | None = None,
                 views: list[RunView] | None = None, scheduler: str | None = "synchronous",
                 n_workers: int = 2, drawn: Mapping[str, bytes] | None = None) -> Path:
    """Write the campaign's report; return the path of report.html.

    campaign: folder or :class:`~endostate.io.Campaign`; posterior: NetCDF from
    ``endostate calibrate`` (default: CAMPAIGN/posterior.nc; none is made here);
    out: folder (default ``reports/<campaign folder name>``); method: filter for
    the per-run figures (default: the one the posterior's features used);
    detail_runs: how many runs get a detailed figure; seed: the predictive
    draws (the same seed gives the same table as ``endostate predict --seed``).
    features, views: for a caller that has already filtered the runs (the
    demo): the run features (as from
    :func:`endostate.calibrate.features.campaign_features`, with the posterior's
    filter method) and one :class:`~endostate.report.runs.RunView` per run, in
    runs.csv order; then no log is filtered here. scheduler, n_workers: where the runs
    not in the feature cache are filtered for their features (this process by
    default; :func:`endostate.calibrate.features.fleet_features`); the run
    figures are filtered here. drawn: figures drawn ahead from the same views
    and posterior (:func:`endostate.report.sections.draw_ahead`; the demo draws
    the run grids while it samples).
    """
    t0 = time.perf_counter()
    camp = campaign if isinstance(campaign, Campaign) else read_campaign(campaign)
    out = Path(out) if out is not None else Path("reports") / camp.root.resolve().name
    check_output_folder(out, "report folder")
    for name in REPORT_FILES:
        check_output_file(out / name, what="report file")
    model = load_model(model_path)
    inp = load_inputs(camp, model, posterior, method, progress, features, views, scheduler,
                      n_workers)
    pred = predictive_draws(inp.features, inp.idata, inp.attrs,
                            float(model.removal.scale_resolution_g), seed=seed)
    cmp = new_batch_draws(inp.features, inp.idata, inp.attrs,
                          float(model.removal.scale_resolution_g), seed=seed)
    data = report_data(camp, inp.idata, inp.attrs, inp.features, inp.views, pred,
                       inp.posterior, inp.plot_method, inp.notes, detail_runs, new_batch=cmp,
                       drawn=drawn)
    return write_report(data, out, t0)
