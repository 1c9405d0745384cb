"""Do the stated intervals hold? Simulation-based calibration (``endostate coverage``).

Two studies, each a set of independent replications run in parallel through
Dask, each replication's result written to ``OUT/reps/`` or ``OUT/filter/`` as
one JSON file (atomically, by the client), so an interrupted study resumes
where it stopped: replications already on disk are not recomputed (same seeds,
same settings; a folder made with other settings is refused).

Removal model (simulation-based calibration, Talts et al. 2018), replication i:

1. draw the removal parameters from the calibration's own prior (NumPyro
   ``Predictive`` of :func:`endostate.calibrate.model.removal_model`, so the
   prior is exactly the one calibration uses);
2. simulate a feature-level campaign with those parameters
   (:func:`endostate.sim.features.simulate_features`: the model's own
   generative process; ``runs_per_batch`` weighed runs plus
   ``heldout_per_batch`` held-out runs in each of ``n_batches`` batches);
3. calibrate on the weighed runs with :func:`endostate.calibrate.fit.fit_features`
   (``chains`` x ``draws`` after ``warmup``);
4. for each parameter, the rank of the truth among ``rank_draws`` posterior
   draws thinned evenly from all draws, and whether the truth lies inside the
   central 50/80/90/95 % posterior intervals; for each held-out run, the same
   for its true removed mass against the posterior predictive
   (:func:`endostate.calibrate.model.predict_draws`).

If the calibration is right, each parameter's ranks are uniform on
0..rank_draws and each interval holds its truth at its nominal rate. Uniformity:
chi-square on ``rank_bins`` equal bins (p-value per parameter). Coverage:
the fraction of replications, with its 95 % Clopper-Pearson interval. Per
parameter the replications are independent, so the interval is exact. Pooled
over parameters (one row per level) the parameters of one replication are
correlated; the interval then uses n = replications (as if they were perfectly
correlated), which is conservative (wider). Held-out masses: the first held-out
run of each replication gives independent trials (that row is the test); all
held-out runs pooled are shown beside it (correlated within a replication).

Filter (full simulated logs): ``filter_reps`` short runs of the synthetic world
(:mod:`endostate.sim.world`, ``duration_scale``), alternately with and without
camera fixes, through :func:`endostate.estimate.run.filter_log` with
``method`` (outputs at every ``output_stride``-th sample; the filter uses
every sample). Per quantity (force, tip x, tip y, tip angle, slack): the fraction
of those samples within 2 sd of the truth, with a 95 % Clopper-Pearson interval
that counts runs, not samples (k = fraction x runs, n = runs: as if the
samples of a run were perfectly correlated, which they nearly are without a
camera, so the interval is conservative), and the normalised estimation error
squared (NEES, one quantity at a time: the table has sds, not cross
covariances) at ``nees_per_run`` samples per run, at times drawn uniformly
(a fixed stream per replication), against the chi-square 95 % band of a mean
of that many chi2(1) values. Few samples per run because the errors within a
run are not independent: the scope's mismatch (stiffness, gains, creep) is
constant over a run, so only different runs give independent terms. Why 200
filter replications by default: docs/decisions.md, "How many filter
replications the coverage study needs".

Parallelism (:func:`endostate.parallel.run_tasks`): ``scheduler=None`` starts a
``distributed.LocalCluster`` of ``n_workers`` processes with one thread each (so
JAX in each worker is separate and single-threaded);
``scheduler="tcp://host:port"`` sends the same work to an existing Dask
scheduler (results still come back to this process, which writes them;
workers need endostate installed, not the output folder);
``scheduler="synchronous"`` runs every replication in this process, one after
the other (tests, debugging).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import sys
import time
import warnings
from pathlib import Path
from typing import NamedTuple, Sequence

import jax
import numpy as np
import pandas as pd
from numpyro.infer import Predictive
from scipy.stats import beta, chi2

from endostate.calibrate import features as calibrate_features
from endostate.calibrate import fit as calibrate_fit
from endostate.calibrate import model as calibrate_model
from endostate.calibrate.fit import diagnostics_table, fit_features
from endostate.calibrate.model import (Priors, default_config, draw_from_posterior, model_data,
                                       predict_draws, removal_model)
from endostate.errors import EndostateInputError, whole_number
from endostate.estimate.run import check_method, filter_log
from endostate.io import check_output_folder, write_text
from endostate.parallel import run_tasks
from endostate.params import load_model
from endostate.report.parameters import parameter_draws
from endostate.sim import features as sim_features
from endostate.sim.features import simulate_features
from endostate.sim.world import (RemovalTruth, WorldConfig, draw_removal_truth, draw_world,
                                 simulate_run, truth_frame)
from endostate.validation.bench import calibrated_world_model, has_scope
from endostate.validation.levels import FILTER_2SD_BAND, FILTER_QUANTITIES, LEVELS
from endostate.validation.page import write_coverage_page


#: Compiled samplers of this process (a Dask worker, or this process when synchronous),
#: reused by all its replications: :func:`endostate.calibrate.fit.fit_features`'s
#: ``samplers``, keyed by every static setting; results do not depend on it.
PROCESS_SAMPLERS: dict = {}


class SBCConfig(NamedTuple):
    """Settings of one removal-model replication. ``chain_method`` is NumPyro's
    ("vectorized" or "sequential")."""

    n_batches: int = 3
    runs_per_batch: int = 9
    heldout_per_batch: int = 1
    chains: int = 2
    warmup: int = 500
    draws: int = 500
    rank_draws: int = 99
    chain_method: str = "sequential"


class FilterCheckConfig(NamedTuple):
    """Settings of one filter replication: run length scale of the synthetic
    world, filter method, smoothing (ignored by methods without a smoother),
    NEES samples per run (at uniformly drawn times), camera: "alternate"
    (even replications with fixes, odd without), "on" or "off";
    output_stride: outputs (and the samples the statistics pool) at every
    output_stride-th sample, as in benchmarks/filter_accuracy.py; calibrate:
    filter each run with the model file its world's calibration session gives
    (:func:`endostate.validation.bench.calibrated_world_model`), as a user
    calibrates a scope before its runs."""

    duration_scale: float = 0.3
    method: str = "ukf"
    smooth: bool = True
    nees_per_run: int = 1
    camera: str = "alternate"
    output_stride: int = 10
    calibrate: bool = False


class CoverageResult(NamedTuple):
    """What :func:`run_coverage` found (tables as in the page) and where it wrote it.

    levels: one row per (quantity, level): empirical coverage, its 95 %
    Clopper-Pearson interval and whether the nominal level lies inside;
    parameters: the same per parameter; ranks: chi-square uniformity per
    parameter; filter: 2-sd coverage and thinned NEES per quantity and camera
    setting; passed: every row of ``levels`` marked as a test holds its nominal
    level inside its interval.
    """

    out: Path
    page: Path
    reps_done: int
    reps_failed: int
    filter_done: int
    levels: pd.DataFrame
    parameters: pd.DataFrame
    ranks: pd.DataFrame
    filter: pd.DataFrame
    diagnostics: dict
    passed: bool
    seconds: float

    @property
    def text(self) -> str:
        """What ``endostate coverage`` prints: the tables and the verdict."""
        with pd.option_context("display.width", 200, "display.max_columns", 30):
            parts = [f"coverage: {self.reps_done} removal-model replications "
                     f"({self.reps_failed} failed), {self.filter_done} filter replications, "
                     f"{self.seconds:.0f} s; page {self.page}"]
            if len(self.levels):
                parts.append(self.levels.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
            if len(self.ranks):
                parts.append(self.ranks.to_string(index=False, float_format=lambda x: f"{x:.3g}"))
            if len(self.filter):
                cols = ["camera", "quantity", "runs", "within_2sd", "ci_low_runs",
                        "ci_high_runs", "nees_thinned", "nees_band_low", "nees_band_high",
                        "rmse"]
                parts.append(self.filter[cols].to_string(index=False,
                                                         float_format=lambda x: f"{x:.3f}"))
            if not len(self.levels):
                parts.append("no removal-model replications: no nominal level tested")
            else:
                parts.append("every tested level holds its nominal coverage inside its 95 % "
                             "binomial interval" if self.passed else
                             "NOT every tested level holds its nominal coverage inside its 95 % "
                             "binomial interval")
        return "\n".join(parts)


# --- statistics ------------------------------------------------------------------

def clopper_pearson(k: float, n: float, confidence: float = 0.95) -> tuple[float, float]:
    """Exact binomial interval for k successes in n trials (k may be fractional)."""
    a = 1.0 - confidence
    lo = 0.0 if k <= 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k >= n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def rank_uniformity(ranks: np.ndarray, n_draws: int, bins: int = 10) -> tuple[float, float]:
    """Chi-square test that ranks in 0..n_draws are uniform: (statistic, p-value).

    The n_draws + 1 rank values are split into ``bins`` groups of consecutive
    values; each group's expected count is proportional to how many values it has.
    """
    ranks = np.asarray(ranks, int)
    edges = np.linspace(0, n_draws + 1, bins + 1).round().astype(int)
    counts = np.array([np.sum((ranks >= lo) & (ranks < hi)) for lo, hi in zip(edges[:-1],
                                                                                edges[1:])])
    expected = len(ranks) * np.diff(edges) / (n_draws + 1)
    stat = float(np.sum((counts - expected) ** 2 / expected))
    return stat, float(chi2.sf(stat, bins - 1))


def nees_band(n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Band of the mean of n independent chi2(1) values (chi2(n)/n quantiles)."""
    a = 1.0 - confidence
    return float(chi2.ppf(a / 2, n) / n), float(chi2.ppf(1 - a / 2, n) / n)


def central_inside(draws: np.ndarray, truth: float, levels: Sequence[float] = LEVELS) -> dict:
    """Is ``truth`` inside each central interval of ``draws``? {"0.5": bool, ...}."""
    out = {}
    for c in levels:
        lo, hi = np.quantile(draws, [(1 - c) / 2, (1 + c) / 2])
        out[f"{c:g}"] = bool(lo <= truth <= hi)
    return out


# --- removal-model replication ------------------------------------------------------

def _key(state: int):
    return jax.random.PRNGKey(int(state) % (2 ** 31))


def prior_truth(rng_key, features: pd.DataFrame, model, n_batches: int):
    """One draw of the removal parameters from the calibration's prior, as a
    :class:`endostate.sim.world.RemovalTruth` (batches b1..bB).

    ``features`` only gives the model its shapes (the prior does not depend on
    the data).
    """
    names = [f"b{b + 1}" for b in range(n_batches)]
    data = model_data(features, names, model.removal.n_harmonics,
                      float(model.removal.scale_resolution_g))
    config = default_config(data, n_batches)
    s = Predictive(removal_model, num_samples=1)(rng_key, data, config, Priors(), observe=False)
    one = {k: np.asarray(v)[0] for k, v in s.items()}
    return RemovalTruth(kappa_pop_mg_per_j=float(one["kappa_pop_mg_per_j"]),
                        log_kappa_batch_sd=float(one["batch_sd_log_kappa"]),
                        kappa_batch_mg_per_j=np.exp(np.asarray(one["log_kappa_batch"], float)),
                        chatter_lambda=np.asarray(one["chatter_lambda"], float),
                        transmission_alpha_w=np.asarray(one["transmission_alpha_w"], float),
                        transmission_beta_deg=np.asarray(one["transmission_beta_deg"], float),
                        sigma_run=float(one["sigma_run"]))


def _truth_parameters(truth, batch_names: list[str]) -> dict[str, float]:
    """The named parameters of :func:`endostate.report.parameters.parameter_draws` of a
    RemovalTruth whose batches are b1..bB."""
    out = {"kappa_pop_mg_per_j": truth.kappa_pop_mg_per_j,
           "batch_sd_log_kappa": truth.log_kappa_batch_sd}
    for b in batch_names:
        out[f"kappa_{b}_mg_per_j"] = float(truth.kappa_batch_mg_per_j[int(b[1:]) - 1])
    for h in range(1, len(truth.chatter_lambda)):
        out[f"lambda_{h + 1}"] = float(truth.chatter_lambda[h])
    out["alpha_1_w_per_deg"] = float(truth.transmission_alpha_w[0])
    out["beta_1_deg"] = float(truth.transmission_beta_deg[0])
    out["sigma_run"] = truth.sigma_run
    return {k: float(v) for k, v in out.items()}


def thinned(draws: np.ndarray, n: int) -> np.ndarray:
    """n draws evenly spaced through (S,) draws (S >= n)."""
    s = draws.shape[0]
    if s < n:
        raise EndostateInputError("coverage", f"{s} posterior draws, fewer than the "
                                              f"{n} rank draws (raise chains x draws)")
    return draws[np.floor(np.arange(n) * s / n).astype(int)]


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Fingerprint (12 hex) of the calibration's code (calibrate.model, calibrate.fit,
    sim.features, calibrate.features), stored with every replication so a study
    spanning code changes shows it.

    The sha256 of each module's syntax tree with docstrings left out (so edits of
    comments and docstrings do not count), computed once per process, of the
    modules this process imported (the code it runs).
    """
    h = hashlib.sha256()
    for module in (calibrate_model, calibrate_fit, sim_features, calibrate_features):
        tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef,
                                  ast.AsyncFunctionDef)) and body
                    and isinstance(body[0], ast.Expr)
                    and isinstance(getattr(body[0], "value", None), ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
        h.update(ast.dump(tree).encode())
    return h.hexdigest()[:12]


def sbc_replication(index: int, seed: int, config: SBCConfig = SBCConfig(),
                    model_path: str | None = None) -> dict:
    """One removal-model replication (module docstring, steps 1-4): a JSON-able dict."""
    t0 = time.perf_counter()
    model = load_model(model_path)
    res_g = float(model.removal.scale_resolution_g)
    h = model.removal.n_harmonics
    s_prior, s_feat, s_fit, s_pred = np.random.SeedSequence(
        int(seed), spawn_key=(0, int(index))).generate_state(4)
    per = config.runs_per_batch + config.heldout_per_batch
    n_total = config.n_batches * per
    sim = dict(n_runs=n_total, n_batches=config.n_batches,
               config=WorldConfig(scale_resolution_g=res_g),
               mu_amplitude=float(model.removal.mu_amplitude),
               mu_phase_rad=float(model.removal.mu_phase_rad))
    # a placeholder campaign only gives the prior draw its shapes
    placeholder = draw_removal_truth(np.random.default_rng(int(s_prior)), config.n_batches)
    shapes, _ = simulate_features(int(s_feat), placeholder, **sim)
    truth = prior_truth(_key(s_prior), shapes, model, config.n_batches)
    feats, sim_truth = simulate_features(int(s_feat), truth, **sim)
    heldout = np.zeros(n_total, bool)
    for b in range(config.n_batches):
        heldout[(b + 1) * per - config.heldout_per_batch:(b + 1) * per] = True
    fit_feats = feats.copy()
    fit_feats.loc[heldout, "mass_obs_mg"] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata, mcfg, batch_names = fit_features(
            fit_feats, model, chains=config.chains, draws=config.draws, warmup=config.warmup,
            seed=int(s_fit % (2 ** 31)), chain_method=config.chain_method,
            samplers=PROCESS_SAMPLERS)
        diag = diagnostics_table(idata)
    t_fit = time.perf_counter() - t0
    post = parameter_draws(idata.posterior, batch_names)
    true_p = _truth_parameters(truth, batch_names)
    params = {}
    for name, t in true_p.items():
        d = post[name]
        params[name] = {"truth": t, "rank": int(np.sum(thinned(d, config.rank_draws) < t)),
                        "pit": float(np.mean(d < t)), "inside": central_inside(d, t)}
    # held-out runs: posterior predictive of the true removed mass
    data = model_data(feats.loc[heldout].reset_index(drop=True), batch_names, h, res_g)
    pred = np.asarray(predict_draws(_key(s_pred), draw_from_posterior(idata.posterior), data,
                                    mcfg).mass_mg)
    masses = []
    for j, m_true in enumerate(sim_truth.loc[heldout, "mass_true_mg"].to_numpy()):
        d = pred[:, j]
        masses.append({"run_id": str(feats.loc[heldout, "run_id"].iloc[j]),
                       "truth_mg": float(m_true), "pit": float(np.mean(d < m_true)),
                       "median_mg": float(np.median(d)), "inside": central_inside(d, m_true)})
    div = int(np.asarray(idata.sample_stats["diverging"]).sum())
    return {"index": int(index), "seed": int(seed), "config": config._asdict(),
            "code_version": code_version(), "parameters": params, "heldout": masses,
            "diagnostics": {"r_hat_max": float(np.nanmax(diag["r_hat_max"]))
                            if config.chains > 1 else float("nan"),
                            "ess_bulk_min": float(np.nanmin(diag["ess_bulk_min"])),
                            "ess_tail_min": float(np.nanmin(diag["ess_tail_min"])),
                            "divergences": div},
            "seconds": {"fit": t_fit, "total": time.perf_counter() - t0}}


# --- filter replication -------------------------------------------------------------

def _camera_for(index: int, mode: str) -> bool:
    if mode == "alternate":
        return index % 2 == 0
    if mode in ("on", "off"):
        return mode == "on"
    raise EndostateInputError("camera", f"expected 'alternate', 'on' or 'off', got '{mode}'")


def filter_replication(index: int, seed: int, config: FilterCheckConfig = FilterCheckConfig(),
                       model_path: str | None = None) -> dict:
    """One filter replication: a short synthetic run, filtered, against its truth."""
    t0 = time.perf_counter()
    model = load_model(model_path)
    camera = _camera_for(index, config.camera)
    s_world, s_run = np.random.SeedSequence(int(seed), spawn_key=(1, int(index))).generate_state(2)
    wc = WorldConfig(duration_scale=config.duration_scale)
    world = draw_world(int(s_world), model, 1, wc)
    sim = simulate_run(np.random.default_rng(int(s_run)), world, 0, wc)
    scope = None
    if config.calibrate:  # the same world: draw_world(s_world, model, 1, wc)
        model, cal = calibrated_world_model(int(s_world), model, wc)
        scope = has_scope(cal)
    log = sim.log
    if not camera:
        nan = np.full(log.n_samples, np.nan)
        log = log._replace(cam_x_mm=nan, cam_y_mm=nan, cam_theta_deg=nan)
    smooth = config.smooth and config.method != "paper"
    stride = int(config.output_stride)
    result = filter_log(log, model, method=config.method, smooth=smooth, output_stride=stride)
    est, truth = result.table, truth_frame(sim).iloc[::stride].reset_index(drop=True)
    t = truth["t_s"].to_numpy()
    pick_rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(3, int(index))))
    pick = pick_rng.choice(np.flatnonzero(t >= t[0] + 0.2), size=int(config.nees_per_run),
                           replace=False)
    quantities = {}
    for q in FILTER_QUANTITIES:
        err = est[q].to_numpy(float) - truth[q].to_numpy(float)
        sd = est[f"{q}_sd"].to_numpy(float)
        ok = np.isfinite(err) & np.isfinite(sd) & (sd > 0)
        z = np.where(ok, err / np.where(ok, sd, 1.0), np.nan)
        zt = z[pick]
        zt = zt[np.isfinite(zt)]
        quantities[q] = {"n": int(ok.sum()), "inside_2sd": int(np.sum(np.abs(z[ok]) <= 2.0)),
                         "rmse": float(np.sqrt(np.mean(err ** 2))),
                         "nees_n": int(zt.size), "nees_sum": float(np.sum(zt ** 2))}
    summary = {k: (v if isinstance(v, (int, float, str, bool)) else str(v))
               for k, v in result.summary.items()}
    return {"index": int(index), "seed": int(seed), "config": config._asdict(),
            "camera": camera, "model": model.name, "scope": scope, "samples": int(log.n_samples),
            "quantities": quantities,
            "filter_summary": summary, "seconds": time.perf_counter() - t0}


# --- running -------------------------------------------------------------------------

def _rep_path(folder: Path, index: int) -> Path:
    return folder / f"rep_{index:04d}.json"


def _load_done(folder: Path, config: dict, seed: int, what: str) -> dict[int, dict]:
    done = {}
    if not folder.is_dir():
        return done
    for path in sorted(folder.glob("rep_*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # unreadable: recompute it
        if rec.get("config") != config or rec.get("seed") != seed:
            raise EndostateInputError(path, f"{what} replication made with other settings "
                                            f"(seed {rec.get('seed')}, {rec.get('config')}); "
                                            "give another --out or remove this folder")
        done[int(rec["index"])] = rec
    return done


def run_coverage(reps: int = 100, out: str | Path = "reports/coverage",
                 scheduler: str | None = None, seed: int = 0, filter_reps: int = 200,
                 progress: bool = True, n_workers: int = 2, sbc: SBCConfig = SBCConfig(),
                 filter_config: FilterCheckConfig = FilterCheckConfig(),
                 method: str | None = None, model_path: str | Path | None = None
                 ) -> CoverageResult:
    """Run (or resume) the coverage study and write its page (``endostate coverage``).

    reps: removal-model replications; filter_reps: filter replications (0 to
    skip); out: folder for ``reps/``, ``filter/``, ``coverage.html``,
    ``summary.md``, ``figures/``; scheduler: None (a LocalCluster of
    ``n_workers`` single-thread processes), a Dask scheduler address, or
    "synchronous" (in this process); seed: the study's seed (replication i
    always gets the same streams); method: the filter method of the filter part
    (default ``filter_config.method``, "ukf"; one of
    :data:`endostate.estimate.run.METHODS`, else EndostateInputError).
    """
    t0 = time.perf_counter()
    for name, value in (("--reps", reps), ("--filter-reps", filter_reps)):
        whole_number(value, name, 0)
    if sbc.rank_draws > sbc.chains * sbc.draws:
        raise EndostateInputError("coverage", f"rank_draws ({sbc.rank_draws}) exceeds chains x "
                                              f"draws ({sbc.chains * sbc.draws})")
    out = check_output_folder(out, "coverage folder")  # before any work
    if method is not None:
        filter_config = filter_config._replace(method=method)
    check_method(filter_config.method)
    mp = None if model_path is None else str(model_path)
    sbc_cfg = json.loads(json.dumps(sbc._asdict()))
    flt_cfg = json.loads(json.dumps(filter_config._asdict()))
    done_sbc = _load_done(out / "reps", sbc_cfg, seed, "removal")
    done_flt = _load_done(out / "filter", flt_cfg, seed, "filter")
    tasks = [(f"filter:{i}", filter_replication, (i, seed, filter_config, mp))
             for i in range(filter_reps) if i not in done_flt]
    tasks += [(f"sbc:{i}", sbc_replication, (i, seed, sbc, mp))
              for i in range(reps) if i not in done_sbc]
    failures: list[str] = []

    def on_result(name: str, rec: dict) -> None:
        kind, i = name.split(":")
        if "error" in rec:
            failures.append(f"{name}: {rec['error']}")
            print(f"coverage: replication {name} failed: {rec['error']}", file=sys.stderr)
            return
        folder, store = (out / "reps", done_sbc) if kind == "sbc" else (out / "filter", done_flt)
        write_text(json.dumps(rec, indent=1) + "\n", _rep_path(folder, int(i)))
        store[int(i)] = rec

    if progress and tasks:
        print(f"coverage: {len(tasks)} replication(s) to run, "
              f"{len(done_sbc) + len(done_flt)} already in {out}", file=sys.stderr)
    run_tasks(tasks, on_result, scheduler, n_workers, progress, total=len(tasks),
              desc="coverage", unit="rep")

    sbc_recs = [done_sbc[i] for i in sorted(done_sbc) if i < reps]
    flt_recs = [done_flt[i] for i in sorted(done_flt) if i < filter_reps]
    tables = summarize(sbc_recs, flt_recs, sbc)
    seconds = time.perf_counter() - t0
    page = write_coverage_page(out, tables, sbc_recs, flt_recs, sbc, filter_config,
                               failures=failures, seed=seed, seconds=seconds, levels=LEVELS,
                               filter_band=FILTER_2SD_BAND)
    levels = tables["levels"]
    tested = levels.loc[levels["test"]]
    passed = bool(len(tested) and tested["nominal_inside"].all())
    return CoverageResult(out=out, page=page, reps_done=len(sbc_recs),
                          reps_failed=sum(f.startswith("sbc") for f in failures),
                          filter_done=len(flt_recs), levels=levels,
                          parameters=tables["parameters"], ranks=tables["ranks"],
                          filter=tables["filter"], diagnostics=tables["diagnostics"],
                          passed=passed, seconds=seconds)


# --- summaries -----------------------------------------------------------------------

def _level_row(quantity: str, level: float, inside: np.ndarray, n_eff: int, test: bool) -> dict:
    k = float(np.sum(inside)) * n_eff / max(len(inside), 1)
    lo, hi = clopper_pearson(k, n_eff) if n_eff else (np.nan, np.nan)
    cov = float(np.mean(inside)) if len(inside) else np.nan
    return {"quantity": quantity, "level": level, "n": int(len(inside)), "n_eff": int(n_eff),
            "coverage": cov, "ci_low": lo, "ci_high": hi,
            "nominal_inside": bool(lo <= level <= hi) if n_eff else False, "test": test}


def summarize(sbc_recs: list[dict], flt_recs: list[dict], sbc: SBCConfig = SBCConfig(),
              bins: int = 10) -> dict:
    """Tables of the study from replication records (see :class:`CoverageResult`)."""
    r = len(sbc_recs)
    names = list(sbc_recs[0]["parameters"]) if r else []
    par_rows, rank_rows, level_rows = [], [], []
    for name in names:
        ranks = np.array([rec["parameters"][name]["rank"] for rec in sbc_recs])
        stat, p = rank_uniformity(ranks, sbc.rank_draws, bins)
        rank_rows.append({"parameter": name, "reps": r, "chi2": stat, "dof": bins - 1,
                          "p_value": p})
        for c in LEVELS:
            inside = np.array([rec["parameters"][name]["inside"][f"{c:g}"] for rec in sbc_recs])
            par_rows.append(_level_row(name, c, inside, len(inside), False))
    for c in LEVELS:
        if names:
            per_rep = np.array([np.mean([rec["parameters"][n]["inside"][f"{c:g}"]
                                         for n in names]) for rec in sbc_recs])
            level_rows.append(_level_row("parameters (pooled, conservative n)", c, per_rep, r,
                                         True))
        first = np.array([rec["heldout"][0]["inside"][f"{c:g}"] for rec in sbc_recs
                          if rec["heldout"]])
        if first.size:
            level_rows.append(_level_row("held-out mass (first per rep)", c, first, first.size,
                                         True))
        pooled = np.array([m["inside"][f"{c:g}"] for rec in sbc_recs for m in rec["heldout"]])
        if pooled.size > first.size:
            level_rows.append(_level_row("held-out mass (all, pooled)", c, pooled, pooled.size,
                                         False))
    cols = ["quantity", "level", "n", "n_eff", "coverage", "ci_low", "ci_high",
            "nominal_inside", "test"]
    levels = pd.DataFrame(level_rows, columns=cols).sort_values(
        ["quantity", "level"], kind="stable").reset_index(drop=True)
    parameters = pd.DataFrame(par_rows, columns=cols)
    ranks = pd.DataFrame(rank_rows, columns=["parameter", "reps", "chi2", "dof", "p_value"])
    if len(ranks):
        ranks["p_bonferroni"] = np.minimum(ranks["p_value"] * len(ranks), 1.0)

    frows = []
    for cam in (True, False):
        recs = [x for x in flt_recs if x["camera"] == cam]
        if not recs:
            continue
        for q in FILTER_QUANTITIES:
            n = sum(x["quantities"][q]["n"] for x in recs)
            inside = sum(x["quantities"][q]["inside_2sd"] for x in recs)
            nn = sum(x["quantities"][q]["nees_n"] for x in recs)
            ns = sum(x["quantities"][q]["nees_sum"] for x in recs)
            rmse = float(np.sqrt(np.mean([x["quantities"][q]["rmse"] ** 2 for x in recs])))
            band = nees_band(nn) if nn else (np.nan, np.nan)
            cov = inside / n if n else np.nan
            lo, hi = clopper_pearson(cov * len(recs), len(recs)) if n else (np.nan, np.nan)
            frows.append({"camera": "with" if cam else "without", "quantity": q,
                          "runs": len(recs), "samples": n, "within_2sd": cov,
                          "ci_low_runs": lo, "ci_high_runs": hi,
                          "in_0.90_0.98": bool(FILTER_2SD_BAND[0] <= cov <= FILTER_2SD_BAND[1])
                          if n else False, "nees_thinned": ns / nn if nn else np.nan,
                          "nees_n": nn, "nees_band_low": band[0], "nees_band_high": band[1],
                          "nees_in_band": bool(band[0] <= ns / nn <= band[1]) if nn else False,
                          "rmse": rmse})
    filt = pd.DataFrame(frows)
    diag = {}
    if r:
        d = pd.DataFrame([rec["diagnostics"] for rec in sbc_recs])
        secs = np.array([rec["seconds"]["total"] for rec in sbc_recs])
        diag = {"reps": r, "code_versions": ", ".join(sorted({str(rec.get("code_version"))
                                                               for rec in sbc_recs})),
                "r_hat_max": float(d["r_hat_max"].max()),
                "reps_r_hat_above_1.01": int((d["r_hat_max"] > 1.01).sum()),
                "ess_bulk_min": float(d["ess_bulk_min"].min()),
                "reps_with_divergences": int((d["divergences"] > 0).sum()),
                "divergences_total": int(d["divergences"].sum()),
                "seconds_per_rep_mean": float(secs.mean()),
                "seconds_per_rep_max": float(secs.max())}
    return {"levels": levels, "parameters": parameters, "ranks": ranks, "filter": filt,
            "diagnostics": diag}

