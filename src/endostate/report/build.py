"""Build the calibration report of a campaign (``endostate report``).

:func:`build_report` gathers everything a person needs to judge a calibrated
campaign and writes ``OUT/report.html`` (one self-contained page, figures
embedded as PNG, opens offline), ``OUT/summary.md`` and ``OUT/predictions.csv``
(the DESIGN 7 prediction table, identical to ``endostate predict`` with the
same seed).

The posterior: the ``posterior`` argument if given; else ``CAMPAIGN/posterior.nc``
if it exists (what ``endostate calibrate`` writes by default); else the
campaign is calibrated first with the defaults of
:func:`endostate.calibrate.fit.calibrate_campaign`, which writes
``CAMPAIGN/posterior.nc``. The run features come from the feature cache with
the filter method the posterior was made with; the per-run figures re-filter
each log with ``method`` (default: that same method), smoothed where the method
has a smoother.

Energies and masses are posterior predictive, as ``endostate predict`` makes
them (:func:`endostate.calibrate.model.predict_draws`): per posterior draw,
fresh latent filter and spectrum errors, the run's batch kappa (a fresh batch
offset for a batch the calibration never saw) and a fresh run scatter; the
run's own weighings are not used.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from endostate.errors import EndostateInputError
from endostate.io import (Campaign, check_output_file, check_output_folder, read_campaign,
                          read_log, read_table, write_table, write_text)
from endostate.params import load_model
from endostate.report import figures as fg
from endostate.report import page as pg
from endostate.report.parameters import label, parameter_draws, summary_table
from endostate.report.trust import PIT_TAIL, flags, predictive_pit

#: Columns of the filter table kept for the figures (thinned in time).
PLOT_COLUMNS = ("force_n", "tip_x_mm", "tip_y_mm", "tip_theta_deg", "slack_mm")


class RunView(NamedTuple):
    """What the figures need of one filtered run (thinned), plus its summary."""

    run_id: str
    batch: str
    table: pd.DataFrame            # t_s and PLOT_COLUMNS (+ _sd), thinned
    camera_t_s: np.ndarray         # times of the camera fixes
    camera: np.ndarray             # (K, 3) fixes
    camera_status: np.ndarray | None  # (K,) 1 accepted, -1 rejected (None: not reported)
    window: tuple
    truth: pd.DataFrame | None
    summary: dict


def _coerce(campaign) -> Campaign:
    return campaign if isinstance(campaign, Campaign) else read_campaign(campaign)


def resolve_posterior(camp: Campaign, posterior, model_path, method: str | None,
                      progress: bool) -> tuple[Path, bool]:
    """The posterior file to use (see the module docstring) and whether it was made now."""
    if posterior is not None:
        return Path(posterior), False
    default = camp.root / "posterior.nc"
    if default.is_file():
        return default, False
    from endostate.calibrate.fit import calibrate_campaign

    calibrate_campaign(camp, model_path=model_path, out=default, method=method or "ukf",
                       progress=progress)
    return default, True


def filter_run(log, model, method: str):
    """Filter one log for the report: (FilterResult, camera codes (T,) or None).

    Through :func:`endostate.estimate.run.filter_log`, a row every
    CAMPAIGN_STRIDE-th sample: "ukf" smoothed, with the per-sample camera
    sensor codes of its estimate; other methods without codes.
    """
    from endostate.estimate.run import CAMPAIGN_STRIDE, filter_log

    result = filter_log(log, model, method=method, smooth=method == "ukf",
                        output_stride=CAMPAIGN_STRIDE)
    codes = None if result.estimate is None else np.asarray(result.estimate.camera_status)
    return result, codes


def camera_marks(codes: np.ndarray | None) -> np.ndarray | None:
    """(T,) 1 where the filter used a camera fix, -1 where it refused one (innovation
    gate, or a failed update), 0 elsewhere, from the UKF's sensor codes
    (:data:`endostate.estimate.ukf.SENSOR_USED`, ``SENSOR_GATED``, ``SENSOR_FAILED``)."""
    from endostate.estimate import ukf

    if codes is None:
        return None
    codes = np.asarray(codes)
    refused = (codes == ukf.SENSOR_GATED) | (codes == ukf.SENSOR_FAILED)
    return np.where(codes == ukf.SENSOR_USED, 1, np.where(refused, -1, 0))


def view_of(camp: Campaign, i: int, log, result, method: str,
            camera_codes: np.ndarray | None = None) -> RunView:
    """What the figures need of run i of the campaign, from its log, its filter result
    and (if the method gives them) the per-sample camera codes of :func:`filter_run`."""
    row = camp.runs.iloc[i]
    run_id = str(row["run_id"])
    table = result.table
    keep = ["t_s"] + [c for q in PLOT_COLUMNS for c in (q, f"{q}_sd")]
    idx = fg._thin(len(table))
    has_fix = log.has_camera
    status = camera_marks(camera_codes)
    truth = None
    for suffix in (".parquet", ".csv"):
        path = camp.root / "truth" / f"{run_id}{suffix}"
        # run ids are safe names; a truth file linked out of the campaign is not read
        if path.is_file() and path.resolve().is_relative_to(camp.root.resolve()):
            try:
                rows = np.searchsorted(np.asarray(log.t_s), table["t_s"].to_numpy())
                truth = read_table(path).iloc[rows[idx]].reset_index(drop=True)
            except Exception:  # truth is optional decoration; never fail the report on it
                truth = None
            break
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
                   truth=truth, summary=summary)


def run_view(camp: Campaign, i: int, model, method: str) -> RunView:
    """Filter run i of the campaign (smoothed where the method can) and keep what the
    figures need."""
    log = read_log(camp.log_path(str(camp.runs.iloc[i]["run_id"])))
    result, codes = filter_run(log, model, method)
    return view_of(camp, i, log, result, method, codes)


class Predictive(NamedTuple):
    """Posterior predictive draws (S, R) for every run: masses and energies (J)."""

    mass_mg: np.ndarray
    expected_mass_mg: np.ndarray
    e_tot_j: np.ndarray
    e_t_j: np.ndarray
    p_cell: np.ndarray


def predictive_draws(features: pd.DataFrame, idata, attrs: dict, scale_resolution_g: float,
                     seed: int = 0) -> Predictive:
    """Masses and the energies behind them, from the one predictive
    (:func:`endostate.calibrate.predict.posterior_predictive`, as ``endostate predict``
    draws them with the same seed): every field comes from the same draws."""
    from endostate.calibrate.predict import posterior_predictive

    out = posterior_predictive(features, idata, attrs, scale_resolution_g, seed=seed)
    return Predictive(mass_mg=np.asarray(out.mass_mg),
                      expected_mass_mg=np.asarray(out.expected_mass_mg),
                      e_tot_j=np.asarray(out.e_tot_j), e_t_j=np.asarray(out.e_t_j),
                      p_cell=np.asarray(out.p_cell))


def energy_parts(pred: Predictive) -> dict[str, np.ndarray]:
    """Per draw (S, R): useful E_s, chatter loss, transmission loss; they add to E_tot.

    transmission = min(E_t, E_tot); chatter = (E_tot - E_t)+ P_cell;
    useful = (E_tot - E_t)+ (1 - P_cell) (DESIGN 5).
    """
    e_tot, e_t, p = pred.e_tot_j, pred.e_t_j, pred.p_cell
    rest = np.maximum(e_tot - e_t, 0.0)
    return {"useful E_s": rest * (1 - p), "chatter loss": rest * p,
            "transmission loss E_t": np.minimum(e_t, np.maximum(e_tot, 0.0))}


def _interval(d: np.ndarray, level: float = 0.9) -> np.ndarray:
    return np.quantile(d, [(1 - level) / 2, (1 + level) / 2], axis=0)


def _mape(measured: np.ndarray, predicted: np.ndarray) -> float:
    ok = np.isfinite(measured) & (measured > 0)
    return float(np.mean(np.abs(predicted[ok] - measured[ok]) / measured[ok])) if ok.any() \
        else float("nan")


def _pick_detail(views: list[RunView], runs: pd.DataFrame, n: int) -> list[int]:
    """Runs shown in detail: the worst-fitting weighed run, the one with the most
    rejected camera fixes, the hardest press, then the first runs."""
    order: list[int] = []
    pit = runs["pit"].to_numpy(float)
    if np.isfinite(pit).any():
        order.append(int(np.nanargmax(np.abs(pit - 0.5))))
    rej = np.array([v.summary.get("fixes_rejected", 0) or 0 for v in views], float)
    if rej.max(initial=0) > 0:
        order.append(int(np.argmax(rej)))
    force = np.array([np.nanmax(v.table["force_n"]) for v in views])
    order.append(int(np.nanargmax(force)))
    order += list(range(len(views)))
    return list(dict.fromkeys(order))[:n]


def build_report(campaign, posterior=None, out=None, model_path=None, method: str | None = None,
                 detail_runs: int = 3, seed: int = 0, progress: bool = True,
                 features: pd.DataFrame | None = None,
                 views: list[RunView] | None = None) -> Path:
    """Write the campaign's report; return the path of report.html.

    campaign: folder or :class:`~endostate.io.Campaign`; posterior: NetCDF from
    ``endostate calibrate`` (default: see the module docstring); out: folder
    (default ``reports/<campaign folder name>``); method: filter for the per-run
    figures (default: the one the posterior's features used); detail_runs: how
    many runs get a detailed figure; seed: the predictive draws (the same seed
    gives the same table as ``endostate predict --seed``). features, views: for a
    caller that has already filtered the runs (the demo): the run features (as
    from :func:`endostate.calibrate.features.campaign_features`, with the
    posterior's filter method) and one :class:`RunView` per run, in runs.csv
    order; then no log is filtered here.
    """
    from tqdm.auto import tqdm

    from endostate.calibrate.features import campaign_features
    from endostate.calibrate.fit import diagnostic_warnings, diagnostics_table
    from endostate.io import import_arviz
    from endostate.calibrate.predict import (PREDICTION_COLUMNS, check_finite_predictions,
                                             flag_predictions, read_posterior)
    from endostate.calibrate.model import summarize_draws
    from endostate.estimate.run import METHODS

    t0 = time.perf_counter()
    camp = _coerce(campaign)
    out = Path(out) if out is not None else Path("reports") / camp.root.resolve().name
    check_output_folder(out, "report folder")
    for name in ("report.html", "predictions.csv", "summary.md"):
        check_output_file(out / name, what="report file")
    model = load_model(model_path)
    post_path, calibrated_now = resolve_posterior(camp, posterior, model_path, method, progress)
    idata, attrs = read_posterior(post_path, model.fingerprint, model.removal.n_harmonics)
    feat_method = str(attrs.get("method", "paper"))
    if features is None:
        features = campaign_features(camp, model, method=feat_method, progress=progress)
    notes = []
    plot_method = method or feat_method
    if plot_method not in METHODS:
        notes.append(f"filter method '{plot_method}' is not available here (have "
                     f"{', '.join(METHODS)}): the run figures use 'paper', which states no "
                     "uncertainty (no bands)")
        plot_method = "paper"
    if plot_method == "paper":
        notes.append("the run figures use the paper's estimator, which states no uncertainty: "
                     "they show no 2-sd bands and no camera fusion")

    # --- filtered runs -------------------------------------------------------
    if views is None:
        views = [run_view(camp, i, model, plot_method)
                 for i in tqdm(range(len(camp.runs)), desc="report: filter runs", unit="run",
                               disable=not progress)]
    if [v.run_id for v in views] != list(features["run_id"].astype(str)):
        raise EndostateInputError("build_report", "views and features must list the "
                                                  "campaign's runs in runs.csv order")

    # --- predictions and energies -------------------------------------------
    res_g = float(model.removal.scale_resolution_g)
    pred = predictive_draws(features, idata, attrs, res_g, seed=seed)
    table = {"run_id": features["run_id"].astype(str).to_numpy()}
    table.update(summarize_draws(pred.mass_mg, "mass_"))
    table.update(summarize_draws(pred.expected_mass_mg, "expected_mass_"))
    predictions = pd.DataFrame(table, columns=PREDICTION_COLUMNS)
    check_finite_predictions(predictions, post_path)
    predictions["flag"] = flag_predictions(predictions, camp.runs)
    calibrated_ids = set(str(x) for x in idata.constant_data["run"].values) \
        if "constant_data" in idata.groups() else set()
    measured = features["mass_obs_mg"].to_numpy(float)
    lo99, hi99 = np.quantile(pred.mass_mg, [PIT_TAIL, 1 - PIT_TAIL], axis=0)
    runs = pd.DataFrame({
        "run_id": predictions["run_id"], "batch": features["batch"].astype(str).to_numpy(),
        "in_calibration": [r in calibrated_ids for r in predictions["run_id"]],
        "measured_mg": measured, "mass_q05_mg": predictions["mass_q05_mg"],
        "mass_q50_mg": predictions["mass_q50_mg"], "mass_q95_mg": predictions["mass_q95_mg"],
        "q005_mg": lo99, "q995_mg": hi99,
        "pit": predictive_pit(pred.mass_mg, measured),
        "paper_mass_mg": features["paper_mass_mg"].to_numpy(float)})
    parts = energy_parts(pred)

    # --- posterior, prior, diagnostics --------------------------------------
    batch_names = json.loads(attrs["batch_names"])
    post = parameter_draws(idata.posterior, batch_names)
    prior = {}
    if "prior" in idata.groups():
        try:
            prior = parameter_draws(idata.prior, batch_names)
        except KeyError:
            prior = {}
    az = import_arviz()
    diag = diagnostics_table(idata)
    div = int(np.asarray(idata.sample_stats["diverging"]).sum())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bfmi = np.asarray(az.bfmi(idata))
    n_chains = int(idata.posterior.sizes["chain"])
    n_draws = int(idata.posterior.sizes["draw"])
    sampler_warn = diagnostic_warnings(diag, div, bfmi, n_chains)
    found = flags(post, prior, runs, sampler_warn)

    # --- figures and sections -------------------------------------------------
    sections = []
    weighed = np.isfinite(measured)
    held = weighed & ~runs["in_calibration"].to_numpy()
    inside90 = (measured >= runs["mass_q05_mg"]) & (measured <= runs["mass_q95_mg"])
    stats = {
        "runs": len(runs), "weighed": int(weighed.sum()),
        "calibrated_on": int(runs["in_calibration"].sum()), "held_out_weighed": int(held.sum()),
        "mape_calibrated": _mape(measured[runs["in_calibration"].to_numpy()],
                                 runs["mass_q50_mg"].to_numpy()[runs["in_calibration"].to_numpy()]),
        "mape_held_out": _mape(measured[held], runs["mass_q50_mg"].to_numpy()[held]),
        "cover90_calibrated": float(np.mean(inside90[weighed & ~held])) if (weighed & ~held).any()
        else float("nan"),
        "cover90_held_out": float(np.mean(inside90[held])) if held.any() else float("nan"),
        "mape_paper": _mape(measured[weighed], runs["paper_mass_mg"].to_numpy()[weighed]),
    }
    n_warn = sum(f.warning for f in found)
    intro = [
        pg.paragraph(
            "endostate estimates, from the sensors of an instrumented endoscopic grinding tool "
            "(a displacement sensor and a load cell on the bending cable, and sometimes a camera "
            "fix of the tip), where the tool tip is and how hard it presses, with error bars; "
            "then it learns, from test pieces weighed before and after grinding, how much "
            "material a joule of grinding energy removes, and predicts the removed mass of "
            "new runs with intervals. This page shows, for one campaign of grinding runs, "
            "what the filter saw in each run, where the grinding energy went, how well the "
            "calibrated model predicts the weighed masses, what the data taught the model, "
            "and what not to trust.", cls="intro"),
        pg.bullets([
            f"campaign: {camp.root} ({stats['runs']} runs in "
            f"{runs['batch'].nunique()} batches; {stats['weighed']} weighed)",
            f"posterior: {post_path}{' (calibrated now, with the default settings)' if calibrated_now else ''}"
            f"; {stats['calibrated_on']} runs in the calibration; {n_chains} chains x "
            f"{n_draws} draws; run features from the '{feat_method}' filter",
            f"filter of the run figures: '{plot_method}'" + (", smoothed" if plot_method != "paper" else ""),
            f"what to trust: {n_warn} warning(s), see the last section"] + notes),
        pg.paragraph("Terms: a <b>2-sd band</b> is the estimate plus and minus two standard "
                     "deviations (about 95 % of the truth should fall inside); a <b>90 % "
                     "interval</b> holds the truth 9 times in 10 if the model is right; "
                     "<b>kappa</b> is the removed mass per joule of useful grinding energy; "
                     "a <b>batch</b> is a group of runs sharing a wheel or a day.", raw=True),
    ]
    sections.append(pg.section("intro", "About this report", *intro))

    def traces(col):
        return [fg.RunTrace(v.run_id, v.batch, v.table["t_s"].to_numpy(), v.table[col].to_numpy(),
                            v.table[f"{col}_sd"].to_numpy(), v.window,
                            None if v.truth is None or col not in v.truth else
                            v.truth[col].to_numpy()) for v in views]

    run_rows = []
    for v, rec in zip(views, runs.itertuples(index=False)):
        t = v.table["t_s"].to_numpy()
        w = (t >= v.window[0]) & (t <= v.window[1])
        run_rows.append({"run": v.run_id, "batch": v.batch, "samples": v.summary.get("samples"),
                         "camera fixes": v.summary.get("fixes"),
                         "fixes used": v.summary.get("fixes_used", np.nan),
                         "fixes rejected": v.summary.get("fixes_rejected", np.nan),
                         "mean force in window (N)": float(np.mean(v.table["force_n"][w]))
                         if w.any() else np.nan,
                         "mean force sd (N)": float(np.mean(v.table["force_n_sd"][w]))
                         if w.any() else np.nan,
                         "mean tip angle (deg)": float(np.mean(v.table["tip_theta_deg"][w]))
                         if w.any() else np.nan})
    detail = _pick_detail(views, runs, detail_runs)
    run_blocks = [
        pg.paragraph("Each small panel is one run: the estimated tip force over time (blue line) "
                     "with its 2-sd band (shaded blue), the grinding window in grey and, for a "
                     "synthetic campaign, the true force dashed. The second grid shows the tip "
                     "angle (the bend of the section; 90 deg is straight contact) the same way. "
                     "Then a few runs in detail: tip position x, y, angle, force and the cable "
                     "slack the filter tracks, with the camera fixes it accepted (green dots) "
                     "and rejected as outliers (red crosses)."),
        pg.figure(fg.run_grid_figure(traces("force_n"), "force (N)"), "tip force per run",
                  "Tip force per run, 2-sd band."),
        pg.figure(fg.run_grid_figure(traces("tip_theta_deg"), "angle (deg)"),
                  "tip angle per run", "Tip angle per run, 2-sd band."),
    ]
    for k in detail:
        v = views[k]
        run_blocks.append(pg.figure(
            fg.run_detail_figure(v.run_id, v.table, v.camera_t_s, v.camera, v.camera_status,
                                 v.window, v.truth),
            f"run {v.run_id} in detail",
            f"Run {v.run_id} ({v.batch}) in detail."
            + ("" if v.camera_status is not None or not len(v.camera_t_s) else
               " This filter method does not report which camera fixes it accepted.")))
    run_blocks.append(pg.table(pd.DataFrame(run_rows), caption="Per run"))
    sections.append(pg.section("runs", "Filtered runs: tip pose and force", *run_blocks))

    means = {k: v.mean(0) for k, v in parts.items()}
    e_tot_i = _interval(pred.e_tot_j)
    e_s_i = _interval(parts["useful E_s"])
    energy_tab = pd.DataFrame({"run": runs["run_id"]})
    for k, d in {"E_tot": np.maximum(pred.e_tot_j, 0), **parts}.items():
        q = _interval(d)
        energy_tab[f"{k} mean (J)"] = d.mean(0)
        energy_tab[f"{k} 90 % (J)"] = [f"{a:.3g}-{b:.3g}" for a, b in q.T]
    energy_tab["chatter fraction P_cell"] = pred.p_cell.mean(0)
    sections.append(pg.section(
        "energy", "Where the grinding energy went",
        pg.paragraph("The grinding energy of a run (E_tot: force times surface speed times "
                     "the force ratio, over the grinding window) splits into what is lost in "
                     "the flexible transmission (E_t, growing with the bend), what goes into "
                     "chatter (the share of the load cell's vibration at the spindle's "
                     "higher harmonics) and the useful rest, E_s, which removes material. "
                     "The bars are posterior means; the black error bars are the 90 % "
                     "intervals of E_tot, the green ones those of E_s (the paper's Fig. 15, "
                     "with uncertainty)."),
        pg.figure(fg.energy_figure(list(runs["run_id"]), means, e_tot_i, e_s_i),
                  "energy breakdown per run"),
        pg.table(energy_tab)))

    show = runs[["run_id", "batch", "in_calibration", "measured_mg", "mass_q05_mg",
                 "mass_q50_mg", "mass_q95_mg", "pit", "paper_mass_mg"]]
    sections.append(pg.section(
        "mass", "Predicted against measured removed mass",
        pg.paragraph("Each point is a weighed run: its measured removed mass (across) "
                     "against the model's prediction (up: the median, with the 90 % "
                     "predictive interval, which includes the run-to-run scatter). Filled "
                     "points were used in the calibration, open ones were not (an honest "
                     "test). Points on the grey line are predicted exactly; a calibrated "
                     "model's intervals cross the line 9 times in 10. Grey crosses: the "
                     "paper's deterministic model with its published numbers (the paper's "
                     "Fig. 14). PIT is the predictive probability of a mass below the "
                     "measured one (near 0 or 1: the run surprised the model)."),
        pg.figure(fg.mass_figure(runs), "predicted against measured mass"),
        pg.bullets([
            f"median prediction, mean absolute percentage error: calibration runs "
            f"{100 * stats['mape_calibrated']:.1f} %, held-out runs "
            f"{_pct(stats['mape_held_out'])}; the paper's model {_pct(stats['mape_paper'])}",
            f"measured mass inside the 90 % predictive interval: calibration runs "
            f"{_pct(stats['cover90_calibrated'])}, held-out runs "
            f"{_pct(stats['cover90_held_out'])}"]),
        pg.table(show)))

    par_tab = summary_table(post, prior)
    par_tab.insert(1, "meaning", [label(n) for n in par_tab["parameter"]])
    sections.append(pg.section(
        "posterior", "What the data taught the model: prior against posterior",
        pg.paragraph("For each parameter of the removal model, what was believed before the "
                     "weighings (the prior, grey) and after (the posterior, blue). A posterior "
                     "much narrower than its prior means the data pinned the parameter down; "
                     "one that looks like its prior means the data said little about it. "
                     "sd_ratio is posterior sd over prior sd (log scale for positive "
                     "parameters)."),
        pg.figure(fg.marginals_figure(post, prior), "prior and posterior marginals"),
        pg.table(par_tab)))
    sections.append(pg.section(
        "pairs", "How the parameters depend on each other",
        pg.paragraph("Pairs of posterior draws (below the diagonal) and their correlation "
                     "(above; red when |r| > 0.8). A strong correlation means the data fix a "
                     "combination of two parameters, not each one: for example more "
                     "transmission loss and a higher kappa can explain the same masses."),
        pg.figure(fg.pairs_figure(post), "pair plot of the posterior")))

    bfmi_txt = ", ".join(f"{b:.3f}" for b in bfmi)
    sections.append(pg.section(
        "diagnostics", "Sampler diagnostics",
        pg.paragraph("The posterior is sampled with NUTS (several independent chains). R-hat "
                     "compares the chains (above 1.01: they disagree); the effective sample "
                     "sizes (bulk: the centre, tail: the 5 % and 95 % quantiles) should be "
                     "at least 400; a divergent transition means the sampler met geometry it "
                     "could not follow, and the intervals may be biased."),
        pg.table(diag),
        pg.bullets([f"divergent transitions: {div}", f"E-BFMI per chain: {bfmi_txt}"])))

    items = [f'<span class="{"warn" if f.warning else "ok"}">'
             f'{"warning" if f.warning else "ok"} ({pg.esc(f.kind)}):</span> {pg.esc(f.text)}'
             for f in found]
    sections.append(pg.section(
        "trust", "What to trust",
        pg.paragraph("Automatic checks of this calibration, in plain words: parameters the "
                     f"data cannot separate (|correlation| > 0.8), parameters the data barely "
                     f"inform (posterior sd > 0.9 of the prior's), weighed runs outside their "
                     f"99 % predictive interval, and sampler warnings. A clean list does not "
                     f"prove the model right; a warning says where to look."),
        pg.bullets(items, raw=True, cls="flags")))

    footer = (f"Made by endostate.report.build_report on "
              f"{_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')} in "
              f"{time.perf_counter() - t0:.0f} s.")
    html = pg.render(f"endostate report: {camp.root.resolve().name}",
                     f"{stats['runs']} runs, {stats['weighed']} weighed, "
                     f"{stats['calibrated_on']} in the calibration", sections, footer)
    out.mkdir(parents=True, exist_ok=True)
    page = out / "report.html"
    pg.write_page(html, page)
    write_table(predictions, out / "predictions.csv")
    write_text(_summary_md(camp, post_path, stats, found, predictions, runs, diag, div, page),
               out / "summary.md")
    return page


def _pct(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{100 * x:.1f} %"


def _summary_md(camp, post_path, stats, found, predictions, runs, diag, div, page) -> str:
    esc = pg.md_escape
    lines = [f"# endostate report: {esc(camp.root.resolve().name)}", "",
             f"Full page: {esc(page.name)} (self-contained HTML). Posterior: "
             f"{esc(post_path)}.", "",
             f"- runs: {stats['runs']}, weighed: {stats['weighed']}, in the calibration: "
             f"{stats['calibrated_on']}, weighed but held out: {stats['held_out_weighed']}",
             f"- median prediction MAPE: calibration runs {_pct(stats['mape_calibrated'])}, "
             f"held-out runs {_pct(stats['mape_held_out'])}, paper's model "
             f"{_pct(stats['mape_paper'])}",
             f"- measured inside the 90 % predictive interval: calibration runs "
             f"{_pct(stats['cover90_calibrated'])}, held-out runs "
             f"{_pct(stats['cover90_held_out'])}",
             f"- divergences: {div}; max R-hat {diag['r_hat_max'].max():.4f}; min bulk ESS "
             f"{diag['ess_bulk_min'].min():.0f}; min tail ESS {diag['ess_tail_min'].min():.0f}",
             "", "## What to trust", ""]
    lines += [f"- {'WARNING' if f.warning else 'ok'} ({esc(f.kind)}): {esc(f.text)}"
              for f in found]
    lines += ["", "## Predictions (mg)", "",
              pg.markdown_table(runs[["run_id", "batch", "in_calibration", "measured_mg",
                                      "mass_q05_mg", "mass_q50_mg", "mass_q95_mg", "pit"]]), ""]
    return "\n".join(lines)

