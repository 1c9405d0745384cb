"""The calibration report as data: :func:`report_data`, a pure function of what was computed.

From a campaign, its posterior (an ArviZ InferenceData and its attributes),
the run features, one :class:`~endostate.report.runs.RunView` per run and the
posterior predictive draws (:func:`endostate.report.predictive.predictive_draws`),
:func:`report_data` makes a :class:`ReportData`: numbers, tables (DataFrames)
and the findings of "what to trust". It reads no file, samples nothing and
draws no figure; the sections (:mod:`endostate.report.sections`) turn it into
figures and template data.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import pandas as pd

from endostate.calibrate.fit import diagnostic_warnings, diagnostics_table
from endostate.calibrate.predict import (PREDICTION_COLUMNS, check_finite_predictions,
                                         flag_predictions)
from endostate.calibrate.model import summarize_draws
from endostate.errors import EndostateInputError
from endostate.estimate.run import METHODS
from endostate.io import Campaign, import_arviz
from endostate.report.parameters import parameter_draws
from endostate.report.predictive import BatchComparison, Predictive, energy_parts
from endostate.report.runs import RunView
from endostate.report.trust import (PIT_TAIL, Flag, NewBatchCost, flags, new_batch_cost,
                                    new_batch_flag, predictive_pit)


def mape(measured: np.ndarray, predicted: np.ndarray) -> float:
    """Mean absolute percentage error |predicted - measured| / measured, as a fraction,
    over the runs with a finite, positive measurement (NaN when there is none).

    measured, predicted: (R,) in the same unit.
    """
    measured = np.asarray(measured, float)
    predicted = np.asarray(predicted, float)
    ok = np.isfinite(measured) & (measured > 0)
    return float(np.mean(np.abs(predicted[ok] - measured[ok]) / measured[ok])) if ok.any() \
        else float("nan")


def interval(draws: np.ndarray, level: float = 0.9) -> np.ndarray:
    """Central interval of ``level`` per column: (S, R) -> (2, R) (low, high)."""
    return np.quantile(draws, [(1 - level) / 2, (1 + level) / 2], axis=0)


def _share(inside: np.ndarray, mask: np.ndarray) -> float:
    return float(np.mean(inside[mask])) if mask.any() else float("nan")


class ReportStats(NamedTuple):
    """The headline numbers: counts of runs, median-prediction MAPE (fractions) and
    the share of weighed runs inside their 90 % predictive interval."""

    runs: int
    batches: int
    weighed: int
    calibrated_on: int
    held_out_weighed: int
    mape_calibrated: float
    mape_held_out: float
    cover90_calibrated: float
    cover90_held_out: float
    mape_paper: float


class SamplerReport(NamedTuple):
    """The sampler's diagnostics: per-variable table (max R-hat, min bulk and tail
    ESS), total divergences, (chains,) E-BFMI, chain and draw counts, warnings."""

    table: pd.DataFrame
    divergences: int
    bfmi: np.ndarray
    chains: int
    draws: int
    warnings: tuple[str, ...]


class ReportData(NamedTuple):
    """Everything the report shows, as data.

    runs: one row a run (runs.csv order): run_id, batch, in_calibration,
    measured_mg (NaN: not weighed), mass_q05/q50/q95_mg, q005_mg, q995_mg (the
    99 % interval), pit, paper_mass_mg; predictions: the ``endostate predict``
    table (PREDICTION_COLUMNS and flag); energy: name -> (S, R) J, the parts
    of :func:`~endostate.report.predictive.energy_parts`; post, prior: name ->
    (S,) parameter draws (prior empty when the posterior has none); detail:
    indices of the runs shown in detail; new_batch: what a run of a new batch
    costs in interval width (:class:`~endostate.report.trust.NewBatchCost`; None
    when no comparison was drawn); drawn: figures drawn ahead, by name (PNG
    bytes; :func:`endostate.report.sections.draw_ahead`), used by their
    sections instead of drawing them again.
    """

    name: str
    campaign: str
    posterior: str
    feature_method: str
    plot_method: str
    notes: tuple[str, ...]
    views: tuple[RunView, ...]
    runs: pd.DataFrame
    predictions: pd.DataFrame
    predictive: Predictive
    energy: dict
    post: dict
    prior: dict
    sampler: SamplerReport
    flags: tuple[Flag, ...]
    detail: tuple[int, ...]
    stats: ReportStats
    new_batch: NewBatchCost | None = None
    drawn: Mapping[str, bytes] = MappingProxyType({})


def plot_method_of(method: str | None, feature_method: str) -> tuple[str, tuple[str, ...]]:
    """The filter of the run figures (``method``, default the features' one) and the
    notes the page states about it. A method not in
    :data:`endostate.estimate.run.METHODS` stops with one line
    (:class:`~endostate.errors.EndostateInputError`) naming it and the methods there
    are: the figures never silently show another filter than the one asked for."""
    notes = []
    plot_method = method or feature_method
    if plot_method not in METHODS:
        where = "--method" if method else "posterior attribute 'method'"
        hint = "" if method else " (give the run figures' filter with --method)"
        raise EndostateInputError(where, f"filter method '{plot_method}' is not available "
                                         f"here (have {', '.join(METHODS)}){hint}")
    if plot_method == "paper":
        notes.append("the run figures use the paper's estimator, which states no uncertainty: "
                     "they show no 2-sd bands and no camera fusion")
    return plot_method, tuple(notes)


def pick_detail(views: Sequence[RunView], runs: pd.DataFrame, n: int) -> tuple[int, ...]:
    """Runs shown in detail: the worst-fitting weighed run, the one with the most
    rejected camera fixes, the hardest press, then the first runs (at most n)."""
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
    return tuple(list(dict.fromkeys(order))[:n])


def sampler_report(idata) -> SamplerReport:
    """Diagnostics of the posterior's NUTS run (as ``endostate calibrate`` states them)."""
    table = diagnostics_table(idata)
    div = int(np.asarray(idata.sample_stats["diverging"]).sum())
    with warnings.catch_warnings():  # one chain: arviz warns that E-BFMI needs more
        warnings.simplefilter("ignore")
        bfmi = np.asarray(import_arviz().bfmi(idata))
    chains = int(idata.posterior.sizes["chain"])
    return SamplerReport(table=table, divergences=div, bfmi=bfmi, chains=chains,
                         draws=int(idata.posterior.sizes["draw"]),
                         warnings=tuple(diagnostic_warnings(table, div, bfmi, chains)))


def run_table(features: pd.DataFrame, predictions: pd.DataFrame, pred: Predictive,
              calibrated_ids: set[str]) -> pd.DataFrame:
    """One row a run: measured and predicted mass, 99 % interval, PIT, the paper's model."""
    measured = features["mass_obs_mg"].to_numpy(float)
    lo99, hi99 = np.quantile(pred.mass_mg, [PIT_TAIL, 1 - PIT_TAIL], axis=0)
    return pd.DataFrame({
        "run_id": predictions["run_id"], "batch": features["batch"].astype(str).to_numpy(),
        "in_calibration": [r in calibrated_ids for r in predictions["run_id"]],
        "measured_mg": measured, "mass_q05_mg": predictions["mass_q05_mg"],
        "mass_q50_mg": predictions["mass_q50_mg"], "mass_q95_mg": predictions["mass_q95_mg"],
        "q005_mg": lo99, "q995_mg": hi99,
        "pit": predictive_pit(pred.mass_mg, measured),
        "paper_mass_mg": features["paper_mass_mg"].to_numpy(float)})


def report_stats(runs: pd.DataFrame) -> ReportStats:
    """The headline numbers of a :func:`run_table`."""
    measured = runs["measured_mg"].to_numpy(float)
    q50 = runs["mass_q50_mg"].to_numpy(float)
    cal = runs["in_calibration"].to_numpy(bool)
    weighed = np.isfinite(measured)
    held = weighed & ~cal
    inside90 = ((measured >= runs["mass_q05_mg"].to_numpy(float))
                & (measured <= runs["mass_q95_mg"].to_numpy(float)))
    return ReportStats(
        runs=len(runs), batches=int(runs["batch"].nunique()), weighed=int(weighed.sum()),
        calibrated_on=int(cal.sum()), held_out_weighed=int(held.sum()),
        mape_calibrated=mape(measured[cal], q50[cal]), mape_held_out=mape(measured[held], q50[held]),
        cover90_calibrated=_share(inside90, weighed & ~held),
        cover90_held_out=_share(inside90, held),
        mape_paper=mape(measured[weighed], runs["paper_mass_mg"].to_numpy(float)[weighed]))


def posterior_and_prior(idata, attrs: dict) -> tuple[dict, dict]:
    """The parameter draws the report shows (name -> (S,)): the posterior's and the
    prior's (empty when the file has no prior group, or not every parameter)."""
    batch_names = json.loads(attrs["batch_names"])
    post = parameter_draws(idata.posterior, batch_names)
    prior = {}
    if "prior" in idata.groups():
        try:
            prior = parameter_draws(idata.prior, batch_names)
        except KeyError:
            prior = {}
    return post, prior


def report_data(camp: Campaign, idata, attrs: dict, features: pd.DataFrame,
                views: Sequence[RunView], pred: Predictive, posterior_path: str | Path,
                plot_method: str, notes: Sequence[str] = (), detail_runs: int = 3,
                new_batch: BatchComparison | None = None,
                drawn: Mapping[str, bytes] | None = None) -> ReportData:
    """The report's data from what was computed before (no file read, nothing sampled).

    camp: the campaign (runs.csv for the prediction flags); idata, attrs: the
    posterior and its attributes (:func:`endostate.calibrate.predict.read_posterior`);
    features: the run features (runs.csv order) the posterior's filter method
    gives; views: one per run, same order; pred: the predictive draws of those
    features; plot_method, notes: :func:`plot_method_of`; detail_runs: how many
    runs get a detailed figure; new_batch: the runs of calibrated batches predicted
    in their batch and as runs of a new batch
    (:func:`endostate.report.predictive.new_batch_draws`), for the "what to trust"
    statement of what a new batch costs (none without it); drawn: figures drawn
    ahead from the same views and posterior, by name
    (:func:`endostate.report.sections.draw_ahead`).
    """
    table = {"run_id": features["run_id"].astype(str).to_numpy()}
    table.update(summarize_draws(pred.mass_mg, "mass_"))
    table.update(summarize_draws(pred.expected_mass_mg, "expected_mass_"))
    predictions = pd.DataFrame(table, columns=PREDICTION_COLUMNS)
    check_finite_predictions(predictions, posterior_path)
    predictions["flag"] = flag_predictions(predictions, camp.runs)
    calibrated_ids = set(str(x) for x in idata.constant_data["run"].values) \
        if "constant_data" in idata.groups() else set()
    runs = run_table(features, predictions, pred, calibrated_ids)

    post, prior = posterior_and_prior(idata, attrs)
    sampler = sampler_report(idata)
    cost = None if new_batch is None else new_batch_cost(
        new_batch.seen_mg, new_batch.new_mg, new_batch.batches, new_batch.batch_sd)
    found = flags(post, prior, runs, list(sampler.warnings))
    if cost is not None:
        found = sorted(found + [new_batch_flag(cost)], key=lambda f: not f.warning)
    return ReportData(
        name=camp.root.resolve().name, campaign=str(camp.root), posterior=str(posterior_path),
        feature_method=str(attrs.get("method", "paper")), plot_method=plot_method,
        notes=tuple(notes), views=tuple(views), runs=runs, predictions=predictions,
        predictive=pred, energy=energy_parts(pred), post=post, prior=prior, sampler=sampler,
        flags=tuple(found), detail=pick_detail(views, runs, detail_runs),
        stats=report_stats(runs), new_batch=cost, drawn=MappingProxyType(dict(drawn or {})))
