"""The whole chain on defaults (``endostate demo``): simulate, filter, calibrate, predict, report.

:func:`run_demo` follows the paper's protocol on a fresh synthetic campaign:

1. simulate a campaign (27 runs in 3 batches of 9, :func:`endostate.sim.world.simulate_campaign`)
   into ``OUT/campaign/`` (every run weighed, truth in ``truth/``), a run a CPU at once;
2. filter every log once (smoothed UKF, :func:`endostate.report.runs.filter_run`), a
   run a CPU at once,
   and keep both what the report's run figures need and the run features
   (:func:`endostate.calibrate.features.run_features`), the features written to the
   campaign's feature cache (``.endostate_cache/``) as ``endostate features`` would;
3. calibrate the removal model on the first batch (the paper's protocol), less
   every third run of that batch in runs.csv order (:func:`held_in_batch`): the
   weighings of those runs and of the other batches are hidden from the fit (the
   campaign's runs.csv is not changed); the posterior goes to ``OUT/posterior.nc``.
   The filter's program and the sampler's (for the fit's number of runs and the
   model switches it most likely gets, :func:`likely_config`) compile while the
   campaign is simulated; the calibration runs are filtered first and the fit
   starts, in a thread of its own, as soon as they are done, while the other runs
   are filtered and the report's run grids drawn (the results are those of one
   step after the other);
4. predict every run and build the report (:func:`endostate.report.build_report`,
   ``OUT/report.html``, ``OUT/summary.md``, ``OUT/predictions.csv``) from the
   filter results of step 2 (no log is filtered twice): the runs of the other
   batches are predicted as runs of batches the calibration never saw;
5. compare the predictions of the held-out runs with their weighings, in two
   splits (:class:`Split`): runs of the calibrated batch (held out of its fit)
   and runs of a new batch; each with the number of runs and of independent
   batches behind it (runs of one batch share its kappa, so a split rests on as
   many independent draws as it has batches), the mean absolute percentage error
   of the median and the runs inside the 50 % and 90 % predictive intervals,
   beside a baseline: the paper's deterministic model (DESIGN 5) refitted by
   least squares on the same calibration runs
   (:func:`endostate.calibrate.pointfit.fit_point_model`). Table 3's printed
   coefficients are not a baseline (their units do not transfer, DESIGN 5).

The world is whatever the seed gives: a calibration batch far from the
population (seed 0's is 3.5 batch sds low) shows as poor new-batch numbers.

``quick=True`` is the reduced mode for CI: 6 short runs (duration scale 0.2) in 2
batches, 2 chains of 150 draws; the numbers it prints mean little.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from endostate.calibrate.features import (FEATURE_VERSION, KEY_COLUMNS, feature_columns,
                                          file_sha256, run_cache_path, run_features,
                                          write_cached_run)
from endostate.calibrate.fit import compile_fit, fit_features, write_posterior
from endostate.calibrate.model import ModelConfig
from endostate.calibrate.pointfit import fit_point_model, predict_point
from endostate.calibrate.predict import compile_predictive, posterior_predictive
from endostate.estimate.run import check_method
from endostate.io import Campaign, check_output_folder, read_campaign, read_log
from endostate.parallel import check_threads, thread_map
from endostate.params import Model, load_model
from endostate.report import build_report, mape
from endostate.report.data import posterior_and_prior
from endostate.report.runs import RunView, compile_filter_run, filter_run, view_of
from endostate.report.sections import draw_ahead
from endostate.sim.world import WorldConfig, batch_names, simulate_campaign

#: Every HOLD_EVERY-th run of the calibration batch (runs.csv order) is held out of its fit.
HOLD_EVERY = 3


class Split(NamedTuple):
    """Held-out runs of one kind against their weighings.

    name: "runs of the calibrated batch" or "runs of a new batch"; runs, batches:
    how many runs and independent batches; mape, mape_baseline: of the median
    prediction and of the refitted paper model (fractions; NaN without runs);
    inside50, inside90: runs inside the 50 % and 90 % predictive intervals.
    """

    name: str
    runs: int
    batches: int
    mape: float
    mape_baseline: float
    inside50: int
    inside90: int

    def format(self) -> str:
        """One line for a person."""
        b = f"{self.batches} batch" + ("" if self.batches == 1 else "es")
        r = f"{self.runs} run" + ("" if self.runs == 1 else "s")
        head = f"demo: held-out {self.name} ({r}, {b}): "
        if not self.runs:
            return head + "none"
        return (head + f"MAPE of the median prediction {100 * self.mape:.1f} % (paper's model "
                f"refitted on the same calibration runs {100 * self.mape_baseline:.1f} %); "
                f"inside the 90 % interval {self.inside90} of {self.runs} "
                f"({100 * self.inside90 / self.runs:.0f} %), inside the 50 % interval "
                f"{self.inside50} of {self.runs} ({100 * self.inside50 / self.runs:.0f} %)")


class DemoSummary(NamedTuple):
    """Where the demo wrote things and how well it predicted the held-out runs.

    seen: the held-out runs of the calibrated batch; new: the runs of the other
    batches (:class:`Split`); calibrated_on: runs in the fit; calibration_batch:
    its name; baseline: the refitted paper model
    (:class:`~endostate.calibrate.pointfit.PointFit`).
    """

    out: str
    report: str
    campaign: str
    posterior: str
    runs: int
    batches: int
    calibration_batch: str
    calibrated_on: int
    seen: Split
    new: Split
    baseline: object
    method: str
    seconds: dict

    @property
    def held_out(self) -> int:
        """Runs not in the fit (both splits)."""
        return self.seen.runs + self.new.runs

    @property
    def text(self) -> str:
        """The summary for a person (what ``endostate demo`` prints)."""
        return self.format()

    def format(self) -> str:
        s = self.seconds
        return "\n".join([
            f"demo: report {self.report}",
            f"demo: campaign {self.campaign} ({self.runs} runs in {self.batches} batches; "
            f"calibrated on {self.calibrated_on} runs of batch {self.calibration_batch}, "
            f"{self.held_out} held out), filter '{self.method}'",
            self.seen.format(),
            self.new.format(),
            "demo: runs of one batch share its kappa: each split stands on as many "
            "independent draws as it has batches, not runs",
            "demo: seconds " + ", ".join(f"{k} {v:.0f}" for k, v in s.items())])


class _Settings(NamedTuple):
    n_runs: int
    n_batches: int
    duration_scale: float
    chains: int
    draws: int
    warmup: int
    detail_runs: int
    fit_ahead: bool  # compile the sampler ahead for likely_config


# QUICK's short runs give band-power errors below BAND_LOG_SD_MIN (its fit's config has
# band_uncertainty false), so a sampler compiled ahead for likely_config would go unused
FULL = _Settings(n_runs=27, n_batches=3, duration_scale=1.0, chains=4, draws=1000, warmup=1000,
                 detail_runs=3, fit_ahead=True)
QUICK = _Settings(n_runs=6, n_batches=2, duration_scale=0.2, chains=2, draws=150, warmup=150,
                  detail_runs=1, fit_ahead=False)


def _fit_settings(cfg: _Settings) -> dict:
    """The sampler settings of the demo's fit (those compile_fit compiles ahead)."""
    return dict(chains=cfg.chains, draws=cfg.draws, warmup=cfg.warmup, progress=False)


def likely_config(model: Model, method: str) -> ModelConfig:
    """The model switches (:func:`endostate.calibrate.model.default_config`) that the
    demo's fit most likely gets, before its features exist, to compile the sampler
    ahead: one batch; the energy and band-power errors latent, unless the filter
    states no uncertainty ("paper": no energy errors). A fit whose data give other
    switches compiles its own program (the result is the same, later)."""
    return ModelConfig(n_batches=1, n_harmonics=model.removal.n_harmonics,
                       energy_uncertainty=method != "paper", band_uncertainty=True,
                       centred_batches=False)


def _say(progress: bool, text: str) -> None:
    if progress:  # tqdm.write: a line from any thread, above a bar that is running
        tqdm.write(f"demo: {text}", file=sys.stderr)


def held_in_batch(batch, calibration_batch: str, every: int = HOLD_EVERY) -> np.ndarray:
    """(R,) bool: the runs of ``calibration_batch`` held out of its fit: every
    ``every``-th of them in runs.csv order (the 3rd, 6th, 9th, ... by default)."""
    batch = np.asarray(batch).astype(str)
    out = np.zeros(len(batch), bool)
    out[np.flatnonzero(batch == str(calibration_batch))[every - 1::every]] = True
    return out


def fit_runs(batch) -> np.ndarray:
    """(R,) bool: the runs the demo calibrates on: those of the first run's batch less
    the ones :func:`held_in_batch` holds out."""
    batch = np.asarray(batch).astype(str)
    return (batch == batch[0]) & ~held_in_batch(batch, batch[0])


def filter_campaign(camp: Campaign, model: Model, method: str, progress: bool = False,
                    threads: int | None = None, first: np.ndarray | None = None,
                    on_first: Callable[[pd.DataFrame], None] | None = None,
                    ) -> tuple[pd.DataFrame, list[RunView]]:
    """Filter every log of the campaign once: the run features (as
    :func:`endostate.calibrate.features.campaign_features` gives them, written to
    the feature cache) and the report's run views, from the same filter result.

    The report's filter (:func:`endostate.report.runs.filter_run`: smoothed "ukf",
    unsmoothed "paper", a row every CAMPAIGN_STRIDE-th sample) is the features'
    one for every method of :data:`endostate.estimate.run.METHODS`; the tests
    compare the rows with a fresh :func:`~endostate.calibrate.features.compute_run_features`.
    threads: runs filtered at once (:func:`endostate.parallel.run_tasks`'s
    "threads"; default one per CPU; the results do not depend on it). first:
    (R,) bool, runs filtered before the others; ``on_first`` is called (in this
    thread) with their features, in runs.csv order, as soon as they are all done;
    the others are then filtered (what on_first started, the demo's fit, shares
    the CPUs with them). Returns the features and views in runs.csv order.
    """
    used = check_method(method)
    cols = feature_columns(model.removal.n_harmonics)
    n = len(camp.runs)
    first = np.zeros(n, bool) if first is None else np.asarray(first, bool)

    def one(i: int) -> tuple[dict, RunView]:
        run = camp.runs.iloc[i]
        run_id = str(run["run_id"])
        path = camp.log_path(run_id)
        log = read_log(path)
        result, codes = filter_run(log, model, used)
        view = view_of(camp, i, log, result, used, codes)
        spec = {k: float(run[k]) for k in ("grind_start_s", "grind_end_s", "spindle_rpm",
                                           "tool_diameter_mm")}
        rec = dict(zip(KEY_COLUMNS, (run_id, file_sha256(path), model.fingerprint, used,
                                     FEATURE_VERSION, spec["grind_start_s"],
                                     spec["grind_end_s"], spec["spindle_rpm"],
                                     spec["tool_diameter_mm"])))
        rec.update(run_features(log, result.table, spec, model,
                                where=f"{camp.root / 'runs.csv'}: row {i + 1}, run '{run_id}'"))
        rec["batch"] = str(run["batch"])
        write_cached_run(run_cache_path(camp.root, tuple(rec[c] for c in KEY_COLUMNS)), rec,
                         cols)
        return rec, view

    done: dict[int, tuple[dict, RunView]] = {}
    pending_first = set(np.flatnonzero(first).tolist())

    def table(idx) -> pd.DataFrame:
        df = pd.DataFrame([done[i][0] for i in idx], columns=cols)
        runs = camp.runs.iloc[list(idx)]
        df["mass_obs_mg"] = ((runs["mass_before_g"] - runs["mass_after_g"]) * 1000.0).to_numpy()
        return df

    bar = tqdm(total=n, desc="demo: filter runs", unit="run", disable=not progress)

    def keep(part: np.ndarray):
        def on_each(k: int, result) -> None:
            i = int(part[k])
            done[i] = result
            bar.update()
            if i in pending_first:
                pending_first.discard(i)
                if not pending_first and on_first is not None:
                    on_first(table(np.flatnonzero(first)))
        return on_each

    if not pending_first and on_first is not None:
        on_first(table([]))
    n_threads = check_threads(threads, n)
    try:
        for part in (np.flatnonzero(first), np.flatnonzero(~first)):
            thread_map(one, part.tolist(), n_threads, on_each=keep(part))
    finally:
        bar.close()
    return table(range(n)), [done[i][1] for i in range(n)]


def split_summary(name: str, mask: np.ndarray, draws: np.ndarray, measured: np.ndarray,
                  baseline_mg: np.ndarray, batch: np.ndarray) -> Split:
    """The :class:`Split` of the runs in ``mask`` (weighed ones only): draws (S, R)
    predictive masses, measured (R,) weighings, baseline_mg (R,) the refitted paper
    model, batch (R,) batch names."""
    measured = np.asarray(measured, float)
    mask = np.asarray(mask, bool) & np.isfinite(measured) & (measured > 0)
    d, m = np.asarray(draws)[:, mask], measured[mask]
    return Split(name=name, runs=int(mask.sum()),
                 batches=len(set(np.asarray(batch).astype(str)[mask])),
                 mape=mape(m, np.median(d, axis=0)) if mask.any() else float("nan"),
                 mape_baseline=mape(m, np.asarray(baseline_mg)[mask]) if mask.any()
                 else float("nan"),
                 inside50=_inside(d, m, 0.5), inside90=_inside(d, m, 0.9))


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
    model = load_model(model_path)
    world = WorldConfig(duration_scale=cfg.duration_scale)
    _say(progress, f"[1/4] simulate {cfg.n_runs} runs in {cfg.n_batches} batches -> {camp_dir}"
                   " (the filter" + (" and the sampler" if cfg.fit_ahead else "")
                   + " compile meanwhile)")
    # the logs' length is the world's and the fit's runs follow from the simulator's
    # batches, so the filter's and the sampler's programs compile beside the
    # simulation (XLA compiles without the GIL), not after it
    n_fit = int(fit_runs(batch_names(cfg.n_runs, cfg.n_batches)).sum())
    samplers: dict = {}
    compiler = ThreadPoolExecutor(2, thread_name_prefix="demo-compile")
    try:
        compiled = compiler.submit(compile_filter_run, world.n_samples, model, method)
        fit_compiled = compiler.submit(compile_fit, n_fit, likely_config(model, method),
                                       samplers, **_fit_settings(cfg)) if cfg.fit_ahead else None
        simulate_campaign(camp_dir, n_runs=cfg.n_runs, n_batches=cfg.n_batches, seed=seed,
                          model_path=model, config=world, progress=progress)
        seconds["simulate"] = time.perf_counter() - t
        compiled.result()
        seconds["filter compile, after the simulation"] = time.perf_counter() - t - \
            seconds["simulate"]

        t = time.perf_counter()
        camp = read_campaign(camp_dir)
        batch = camp.runs["batch"].astype(str).to_numpy()
        first = str(batch[0])
        held_seen = held_in_batch(batch, first)
        fit_on = fit_runs(batch)
        _say(progress, f"[2/4] filter every run once ('{method}'): run features and figures; "
                       f"[3/4] calibrate on batch {first} less every {HOLD_EVERY}rd run "
                       f"({int(fit_on.sum())} runs, {cfg.chains} chains x {cfg.draws} draws) "
                       "as soon as those are filtered, beside the other runs' filtering")
        attrs = {"method": method, "campaign": str(camp.root),
                 "calibrated_on": f"batch {first} less every {HOLD_EVERY}rd run"}
        fit_started: list[float] = []

        def calibrate(fit_features_table: pd.DataFrame) -> tuple[Path, object, dict]:
            # the fit's rows alone: fit_features keeps the weighed rows of a table, so
            # the whole table with the other weighings hidden gives the same fit. No
            # progress bar: its host callback at every iteration waits for the GIL,
            # which the filtering and drawing threads hold (the fit took 35 s with it,
            # 28 s without). The sampler is the one compiled ahead if the data give
            # the config it was compiled for
            idata, _, _ = fit_features(fit_features_table, model, seed=seed, attrs=attrs,
                                       samplers=samplers, **_fit_settings(cfg))
            path = write_posterior(idata, out / "posterior.nc")
            seconds["calibrate"] = time.perf_counter() - fit_started[0]
            _say(progress, f"[3/4] calibrated in {seconds['calibrate']:.0f} s -> {path}")
            # what the report needs of the posterior alone, while the last runs are
            # filtered: its figures, and the predictive's programs for every run and
            # for the runs of the calibrated batch (new_batch_draws)
            t1 = time.perf_counter()
            post_attrs = dict(idata.posterior.attrs)
            post, prior = posterior_and_prior(idata, post_attrs)
            drawn = draw_ahead(post=post, prior=prior)
            for n in sorted({len(batch), int(np.sum(batch == first))}):
                compile_predictive(n, idata, post_attrs)
            seconds["posterior figures, predictive compile"] = time.perf_counter() - t1
            return path, idata, drawn

        with ThreadPoolExecutor(1, thread_name_prefix="demo-calibrate") as fitter:
            fit: list = []

            def start_fit(table: pd.DataFrame) -> None:
                fit_started.append(time.perf_counter())
                fit.append(fitter.submit(calibrate, table))

            features, views = filter_campaign(camp, model, method, progress=progress,
                                              first=fit_on, on_first=start_fit)
            seconds["filter+features"] = time.perf_counter() - t
            # the report's run grids need the views alone: drawn while the sampler runs
            t = time.perf_counter()
            grids = draw_ahead(views=views)
            seconds["run grids"] = time.perf_counter() - t
            posterior, idata, drawn = fit[0].result()
            grids.update(drawn)
        seconds["calibration wait"] = time.perf_counter() - t - seconds["run grids"]
        if fit_compiled is not None:
            fit_compiled.result()  # its error, if any (the fit then compiled its own program)
    finally:
        compiler.shutdown(wait=True)

    t = time.perf_counter()
    _say(progress, "[4/4] predict every run and write the report")
    page = build_report(camp, posterior=posterior, out=out, model_path=model_path,
                        method=method, detail_runs=cfg.detail_runs, seed=seed,
                        progress=progress, features=features, views=views, drawn=grids)
    seconds["report"] = time.perf_counter() - t

    # held-out runs against their weighings, from the same predictive draws as the report,
    # beside the paper's model refitted on the same calibration runs
    t = time.perf_counter()
    pred = posterior_predictive(features, idata, dict(idata.posterior.attrs),
                                float(model.removal.scale_resolution_g), seed=seed)
    draws = np.asarray(pred.mass_mg)
    measured = features["mass_obs_mg"].to_numpy(float)
    baseline = fit_point_model(features.loc[fit_on], model.removal.n_harmonics)
    base_mg = predict_point(baseline, features)
    seconds["baseline+summary"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t_all
    return DemoSummary(
        out=str(out), report=str(page), campaign=str(camp_dir), posterior=str(posterior),
        runs=len(features), batches=len(set(batch)), calibration_batch=first,
        calibrated_on=int(fit_on.sum()),
        seen=split_summary("runs of calibrated batches", held_seen, draws, measured, base_mg,
                           batch),
        new=split_summary("runs of a new batch", batch != first, draws, measured, base_mg, batch),
        baseline=baseline, method=method, seconds=seconds)


def _inside(draws: np.ndarray, measured: np.ndarray, level: float) -> int:
    """How many measured masses lie inside their central predictive interval of ``level``."""
    if not len(measured):
        return 0
    # rounded: (1 - 0.9) / 2 is 0.04999999999999999 in floats; the prediction table's q05
    lo, hi = np.quantile(draws, np.round([(1 - level) / 2, (1 + level) / 2], 12), axis=0)
    return int(np.sum((measured >= lo) & (measured <= hi)))
