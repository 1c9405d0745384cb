"""The calibration report's sections: one function each, from :class:`ReportData` to a Section.

Each function returns a :class:`~endostate.report.page.Section` whose data are
numbers, strings, :class:`~endostate.report.page.Table` and
:class:`~endostate.report.page.Figure` values (the figures drawn here); its
template, ``templates/report/<anchor>.html.j2``, holds the prose.
:data:`REPORT_SECTIONS` lists them in page order; :func:`summary_markdown` is
``summary.md`` from ``templates/report/summary.md.j2``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from endostate.report import figures as fg
from endostate.report.data import ReportData, interval
from endostate.report.page import Figure, Section, Table, render_markdown
from endostate.report.parameters import label, summary_table


def intro_section(d: ReportData) -> Section:
    """What the page is, the campaign, the posterior and the filter behind it."""
    s = d.stats
    return Section("intro", "About this report", "report/intro.html.j2", {
        "campaign": d.campaign, "stats": s, "posterior": d.posterior,
        "chains": d.sampler.chains, "draws": d.sampler.draws,
        "feature_method": d.feature_method, "plot_method": d.plot_method,
        "warnings": sum(f.warning for f in d.flags), "notes": list(d.notes)})


def _traces(views, col: str) -> list[fg.RunTrace]:
    return [fg.RunTrace(v.run_id, v.batch, v.table["t_s"].to_numpy(), v.table[col].to_numpy(),
                        v.table[f"{col}_sd"].to_numpy(), v.window,
                        None if v.truth is None or col not in v.truth else
                        v.truth[col].to_numpy()) for v in views]


#: The figures :func:`draw_ahead` can draw before the report's data exist, by name.
AHEAD = ("force_grid", "angle_grid", "marginals", "pairs")


def draw_ahead(views=None, post: dict | None = None, prior: dict | None = None
               ) -> dict[str, bytes]:
    """The report's figures that need only the run views (the runs section's two
    grids: force and tip angle, one panel a run) or only the parameter draws (the
    prior-posterior marginals and the pair plot), drawn ahead of the report's
    data (PNG bytes by name, :data:`AHEAD`): a caller draws them while other work
    runs (the demo draws the grids while it samples, and the posterior's figures
    in the fit's thread while its last runs are filtered) and hands them to
    :func:`~endostate.report.build.build_report` or
    :func:`~endostate.report.data.report_data` as ``drawn``. views: the run
    views (runs.csv order), or None; post, prior: name -> (S,) draws
    (:func:`~endostate.report.data.posterior_and_prior`), or None."""
    out = {}
    if views is not None:
        out["force_grid"] = fg.run_grid_figure(_traces(views, "force_n"), "force (N)")
        out["angle_grid"] = fg.run_grid_figure(_traces(views, "tip_theta_deg"), "angle (deg)")
    if post is not None:
        out["marginals"] = fg.marginals_figure(post, prior or {})
        out["pairs"] = fg.pairs_figure(post)
    return out


def _drawn(d: ReportData, name: str, draw) -> bytes:
    """The figure ``name`` drawn ahead (d.drawn), else ``draw()``."""
    png = d.drawn.get(name)
    return draw() if png is None else png


def run_rows(d: ReportData) -> pd.DataFrame:
    """Per run: samples, camera fixes (used, rejected) and the mean force, its sd and
    the mean tip angle over the grinding window."""
    rows = []
    for v in d.views:
        t = v.table["t_s"].to_numpy()
        w = (t >= v.window[0]) & (t <= v.window[1])

        def mean_in_window(col):
            return float(np.mean(v.table[col][w])) if w.any() else np.nan

        rows.append({"run": v.run_id, "batch": v.batch, "samples": v.summary.get("samples"),
                     "camera fixes": v.summary.get("fixes"),
                     "fixes used": v.summary.get("fixes_used", np.nan),
                     "fixes rejected": v.summary.get("fixes_rejected", np.nan),
                     "mean force in window (N)": mean_in_window("force_n"),
                     "mean force sd (N)": mean_in_window("force_n_sd"),
                     "mean tip angle (deg)": mean_in_window("tip_theta_deg")})
    return pd.DataFrame(rows)


def runs_section(d: ReportData) -> Section:
    """Force and angle of every run (small multiples), a few runs in detail, a table."""
    details = []
    for k in d.detail:
        v = d.views[k]
        caption = f"Run {v.run_id} ({v.batch}) in detail."
        if v.camera_status is None and len(v.camera_t_s):
            caption += " This filter method does not report which camera fixes it accepted."
        details.append(Figure(fg.run_detail_figure(v.run_id, v.table, v.camera_t_s, v.camera,
                                                   v.camera_status, v.window, v.truth),
                              f"run {v.run_id} in detail", caption))
    force = _drawn(d, "force_grid",
                   lambda: fg.run_grid_figure(_traces(d.views, "force_n"), "force (N)"))
    angle = _drawn(d, "angle_grid",
                   lambda: fg.run_grid_figure(_traces(d.views, "tip_theta_deg"), "angle (deg)"))
    return Section("runs", "Filtered runs: tip pose and force", "report/runs.html.j2", {
        "force_grid": Figure(force, "tip force per run", "Tip force per run, 2-sd band."),
        "angle_grid": Figure(angle, "tip angle per run", "Tip angle per run, 2-sd band."),
        "details": details, "table": Table(run_rows(d), caption="Per run")})


def energy_table(d: ReportData) -> pd.DataFrame:
    """Per run: mean and 90 % interval (J) of E_tot and its parts, and mean P_cell."""
    pred = d.predictive
    tab = pd.DataFrame({"run": d.runs["run_id"]})
    for k, draws in {"E_tot": np.maximum(pred.e_tot_j, 0), **d.energy}.items():
        q = interval(draws)
        tab[f"{k} mean (J)"] = draws.mean(0)
        tab[f"{k} 90 % (J)"] = [f"{a:.3g}-{b:.3g}" for a, b in q.T]
    tab["chatter fraction P_cell"] = d.predictive.p_cell.mean(0)
    return tab


def energy_section(d: ReportData) -> Section:
    """Where the grinding energy went: stacked means with 90 % intervals, a table."""
    means = {k: v.mean(0) for k, v in d.energy.items()}
    png = fg.energy_figure(list(d.runs["run_id"]), means, interval(d.predictive.e_tot_j),
                           interval(d.energy["useful E_s"]))
    return Section("energy", "Where the grinding energy went", "report/energy.html.j2", {
        "figure": Figure(png, "energy breakdown per run"), "table": Table(energy_table(d))})


#: Columns of the mass section's table (of ReportData.runs).
MASS_COLUMNS = ["run_id", "batch", "in_calibration", "measured_mg", "mass_q05_mg",
                "mass_q50_mg", "mass_q95_mg", "pit", "paper_mass_mg"]


def mass_section(d: ReportData) -> Section:
    """Predicted against measured mass, the headline MAPE and coverage, a table."""
    return Section("mass", "Predicted against measured removed mass", "report/mass.html.j2", {
        "figure": Figure(fg.mass_figure(d.runs), "predicted against measured mass"),
        "stats": d.stats, "table": Table(d.runs[MASS_COLUMNS])})


def parameter_table(d: ReportData) -> pd.DataFrame:
    """Per parameter: its meaning, posterior summary, prior 90 % and sd ratio."""
    tab = summary_table(d.post, d.prior)
    tab.insert(1, "meaning", [label(n) for n in tab["parameter"]])
    return tab


def posterior_section(d: ReportData) -> Section:
    """Prior against posterior marginal of each parameter, and their summary."""
    return Section("posterior", "What the data taught the model: prior against posterior",
                   "report/posterior.html.j2", {
                       "figure": Figure(_drawn(d, "marginals",
                                               lambda: fg.marginals_figure(d.post, d.prior)),
                                        "prior and posterior marginals"),
                       "table": Table(parameter_table(d))})


def pairs_section(d: ReportData) -> Section:
    """The posterior's pair plot."""
    return Section("pairs", "How the parameters depend on each other", "report/pairs.html.j2", {
        "figure": Figure(_drawn(d, "pairs", lambda: fg.pairs_figure(d.post)),
                         "pair plot of the posterior")})


def diagnostics_section(d: ReportData) -> Section:
    """R-hat and ESS per variable, divergences, E-BFMI per chain."""
    s = d.sampler
    return Section("diagnostics", "Sampler diagnostics", "report/diagnostics.html.j2", {
        "table": Table(s.table), "divergences": s.divergences, "bfmi": [float(b) for b in s.bfmi]})


def trust_section(d: ReportData) -> Section:
    """The findings of :func:`endostate.report.trust.flags`, warnings first."""
    return Section("trust", "What to trust", "report/trust.html.j2", {"flags": list(d.flags)})


#: The report's sections in page order (each: ReportData -> Section).
REPORT_SECTIONS = (intro_section, runs_section, energy_section, mass_section, posterior_section,
                   pairs_section, diagnostics_section, trust_section)

#: Columns of the summary's prediction table (of ReportData.runs).
SUMMARY_COLUMNS = ["run_id", "batch", "in_calibration", "measured_mg", "mass_q05_mg",
                   "mass_q50_mg", "mass_q95_mg", "pit"]


def summary_markdown(d: ReportData, page_name: str) -> str:
    """summary.md: the headline numbers, the findings and the predictions."""
    diag = d.sampler.table
    return render_markdown(
        "report/summary.md.j2", name=d.name, page=page_name, posterior=d.posterior,
        stats=d.stats, divergences=d.sampler.divergences,
        r_hat_max=float(diag["r_hat_max"].max()), ess_bulk_min=float(diag["ess_bulk_min"].min()),
        ess_tail_min=float(diag["ess_tail_min"].min()), flags=list(d.flags),
        predictions=Table(d.runs[SUMMARY_COLUMNS]))
