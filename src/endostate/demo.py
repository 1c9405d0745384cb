"""The whole chain on defaults (``endostate demo``): simulate, filter, calibrate, predict, report.

:func:`run_demo` follows the paper's protocol on a fresh synthetic campaign:

1. simulate a campaign (27 runs in 3 batches of 9, :func:`endostate.sim.world.simulate_campaign`)
   into ``OUT/campaign/`` (every run weighed, truth in ``truth/``);
2. filter every log (smoothed UKF) and reduce it to run features
   (:func:`endostate.calibrate.features.campaign_features`, cached in the
   campaign's ``.endostate_cache/``);
3. calibrate the removal model on the first batch only: the weighings of the
   other batches are hidden from the fit (the campaign's runs.csv is not
   changed) and written to ``OUT/posterior.nc``;
4. predict every run and build the report (:func:`endostate.report.build_report`,
   ``OUT/report.html``, ``OUT/summary.md``, ``OUT/predictions.csv``; it filters
   each log again for the run figures): the runs of the other batches are
   predicted as runs of batches the calibration never saw;
5. compare the predictions of the held-out runs with their weighings: mean
   absolute percentage error of the median and the share inside the 50 % and 90 %
   predictive intervals, beside the paper's deterministic model.

``quick=True`` is the reduced mode for CI: 6 short runs (duration scale 0.2) in 2
batches, 2 chains of 150 draws; the numbers it prints mean little.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from endostate.calibrate.features import campaign_features
from endostate.calibrate.fit import fit_features, write_posterior
from endostate.calibrate.predict import posterior_predictive
from endostate.estimate.run import check_method
from endostate.io import check_output_folder, read_campaign
from endostate.params import load_model
from endostate.report import build_report, mape
from endostate.sim.world import WorldConfig, simulate_campaign


class DemoSummary(NamedTuple):
    """Where the demo wrote things and how well it predicted the held-out runs."""

    out: str
    report: str
    campaign: str
    posterior: str
    runs: int
    calibrated_on: int
    held_out: int
    mape_held_out: float
    coverage50_held_out: float
    coverage90_held_out: float
    mape_paper_held_out: float
    method: str
    seconds: dict

    @property
    def text(self) -> str:
        """The summary for a person (what ``endostate demo`` prints)."""
        return self.format()

    def format(self) -> str:
        s = self.seconds
        return "\n".join([
            f"demo: report {self.report}",
            f"demo: campaign {self.campaign} ({self.runs} runs; calibrated on "
            f"{self.calibrated_on}, {self.held_out} held out), filter '{self.method}'",
            f"demo: held-out runs: MAPE of the median prediction {100 * self.mape_held_out:.1f} % "
            f"(paper's model {100 * self.mape_paper_held_out:.1f} %); inside the 90 % interval "
            f"{100 * self.coverage90_held_out:.0f} %, inside the 50 % interval "
            f"{100 * self.coverage50_held_out:.0f} % (runs of one batch share its kappa: "
            "these are a few batch draws, not independent runs)",
            "demo: seconds " + ", ".join(f"{k} {v:.0f}" for k, v in s.items())])


class _Settings(NamedTuple):
    n_runs: int
    n_batches: int
    duration_scale: float
    chains: int
    draws: int
    warmup: int
    detail_runs: int


FULL = _Settings(n_runs=27, n_batches=3, duration_scale=1.0, chains=4, draws=1000, warmup=1000,
                 detail_runs=3)
QUICK = _Settings(n_runs=6, n_batches=2, duration_scale=0.2, chains=2, draws=150, warmup=150,
                  detail_runs=1)


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"demo: {text}", file=sys.stderr, flush=True)


def run_demo(out: str | Path = "reports/demo", quick: bool = False, seed: int = 0,
             progress: bool = True, method: str = "ukf",
             model_path: str | Path | None = None) -> DemoSummary:
    """Run the demo (module docstring) and return its summary (also printed with progress).

    out: folder for the campaign (``campaign/``), the posterior and the report;
    quick: the reduced CI mode; seed: the campaign's and the sampler's seed;
    method: the filter (one of :data:`endostate.estimate.run.METHODS`; "paper"
    states no uncertainty).
    """
    cfg = QUICK if quick else FULL
    check_method(method)  # before any work
    out = check_output_folder(out, "demo folder")
    camp_dir = out / "campaign"
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()

    t = time.perf_counter()
    _say(progress, f"[1/4] simulate {cfg.n_runs} runs in {cfg.n_batches} batches -> {camp_dir}")
    simulate_campaign(camp_dir, n_runs=cfg.n_runs, n_batches=cfg.n_batches, seed=seed,
                      model_path=model_path, config=WorldConfig(duration_scale=cfg.duration_scale),
                      progress=progress)
    seconds["simulate"] = time.perf_counter() - t

    t = time.perf_counter()
    _say(progress, f"[2/4] filter every run ('{method}') and compute run features")
    camp = read_campaign(camp_dir)
    model = load_model(model_path)
    features = campaign_features(camp, model, method=method, progress=progress)
    seconds["filter+features"] = time.perf_counter() - t

    t = time.perf_counter()
    first = str(camp.runs["batch"].iloc[0])
    fit_on = features["batch"].astype(str).to_numpy() == first
    masked = features.copy()
    masked.loc[~fit_on, "mass_obs_mg"] = np.nan
    _say(progress, f"[3/4] calibrate on batch {first} ({int(fit_on.sum())} runs): "
                   f"{cfg.chains} chains x {cfg.draws} draws")
    idata, _, _ = fit_features(masked, model, chains=cfg.chains, draws=cfg.draws,
                               warmup=cfg.warmup, seed=seed, progress=progress,
                               attrs={"method": method, "campaign": str(camp.root),
                                      "calibrated_on": f"batch {first}"})
    posterior = write_posterior(idata, out / "posterior.nc")
    seconds["calibrate"] = time.perf_counter() - t

    t = time.perf_counter()
    _say(progress, "[4/4] predict every run, filter each run for its figures, write the report")
    page = build_report(camp, posterior=posterior, out=out, model_path=model_path,
                        method=method, detail_runs=cfg.detail_runs, seed=seed,
                        progress=progress, features=features)
    seconds["report"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t_all

    # held-out runs against their weighings, from the same predictive draws as the report
    pred = posterior_predictive(features, idata, dict(idata.posterior.attrs),
                                float(model.removal.scale_resolution_g), seed=seed)
    measured = features["mass_obs_mg"].to_numpy(float)
    held = ~fit_on & np.isfinite(measured) & (measured > 0)
    d, m = np.asarray(pred.mass_mg)[:, held], measured[held]
    paper = features["paper_mass_mg"].to_numpy(float)[held]
    summary = DemoSummary(
        out=str(out), report=str(page), campaign=str(camp_dir), posterior=str(posterior),
        runs=len(features), calibrated_on=int(fit_on.sum()), held_out=int(held.sum()),
        mape_held_out=mape(m, np.median(d, axis=0)), coverage50_held_out=_inside(d, m, 0.5),
        coverage90_held_out=_inside(d, m, 0.9), mape_paper_held_out=mape(m, paper),
        method=method, seconds=seconds)
    return summary


def _inside(draws: np.ndarray, measured: np.ndarray, level: float) -> float:
    """Share of measured masses inside their central predictive interval of ``level``."""
    if not len(measured):
        return float("nan")
    lo, hi = np.quantile(draws, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return float(np.mean((measured >= lo) & (measured <= hi)))
