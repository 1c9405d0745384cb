"""Batch-level simulation-based calibration: intervals for a batch the calibration never saw.

``endostate coverage --batches``. The run-level study (:mod:`.coverage`) holds
out runs of calibrated batches; a user predicts every new wheel or day, a
batch the calibration never saw, and there the predictive leans on the batch
spread tau, which a few batches barely inform. This study holds out whole
batches. Replication i:

1. draw the removal parameters (``truth="prior"``: from the calibration's own
   prior, :func:`endostate.validation.coverage.prior_truth`, so a correct
   calibration must pass; ``truth="world"``: from DESIGN 6's ranges,
   :func:`endostate.sim.world.draw_removal_truth`, a check of the prior
   against the world, not an SBC);
2. simulate one feature-level campaign of ``n_batches`` x ``runs_per_batch``
   weighed runs (:func:`endostate.sim.features.simulate_features`);
3. for each protocol, calibrate (:func:`endostate.calibrate.fit.fit_features`,
   ``chains`` x ``draws`` after ``warmup``, priors ``Priors()`` with
   ``fit_priors`` overrides) and predict the held-out batches as new ones:

   - ``one``: calibrate on b1 only (the paper's protocol), hold out b2..bB;
   - ``all_but_one``: calibrate on b1..b(B-1), hold out bB;

4. for the first held-out batch (the tested one; one per replication and
   protocol, so the tested trials are independent): the rank of its true
   log kappa among ``rank_draws`` thinned draws of a new batch's log kappa
   (log kappa_pop + tau z, z fresh), and of each of its runs' true removed
   mass among the mass predictive of a new batch (one fresh z per draw shared
   by the batch's runs, :func:`endostate.calibrate.model.predict_draws`), and
   whether each truth lies inside the central 50/80/90/95 % intervals.

Tests (:func:`summarize_batches`), each protocol on its own:

- rank uniformity (chi-square on ``bins`` bins, :func:`.coverage.rank_uniformity`)
  of the tested batch's kappa and of its first run's mass (one value per
  replication: independent). Rejected at p < 0.01 / (number of rank tests),
  Bonferroni, so a calibrated model fails one of them with probability < 1 %;
- per-level coverage of the tested batch's kappa (one trial a replication:
  exact binomial) and of its runs' masses: the runs of one batch share the
  batch's kappa, so they are not independent trials; the coverage is the
  fraction of all tested runs inside, and its Clopper-Pearson interval counts
  held-out batches (k = coverage x batches, n = batches: as if the runs of a
  batch were perfectly correlated; conservative). A level fails when its
  nominal value lies outside the interval at confidence 1 - 0.05 / (number
  of tested rows) (Bonferroni, family-wise 5 %); the 95 % interval is shown
  beside it. The other held-out batches of protocol ``one`` (correlated with
  the tested one through the shared calibration batch) are shown, not tested;
- sampler diagnostics per replication and protocol (max rank-normalised split
  R-hat over every sampled variable, min bulk and tail ESS, divergences); the
  bar: max R-hat <= 1.01 in at least 95 % of the fits.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import pandas as pd

from endostate.calibrate.fit import diagnostics_table, fit_features
from endostate.calibrate.model import Priors, draw_from_posterior, model_data, predict_draws
from endostate.errors import EndostateInputError, whole_number
from endostate.io import check_output_folder, write_text
from endostate.parallel import run_tasks
from endostate.params import load_model
from endostate.sim.features import simulate_features
from endostate.sim.world import WorldConfig, draw_removal_truth
from endostate.validation.coverage import (PROCESS_SAMPLERS, central_inside, clopper_pearson,
                                           code_version, prior_truth, rank_uniformity, thinned)
from endostate.validation.levels import LEVELS

#: The two protocols: how many of the B batches the calibration sees.
PROTOCOLS = ("one", "all_but_one")
#: Family-wise level of the rank tests and of the per-level coverage tests.
FAMILY_ALPHA_RANKS = 0.01
FAMILY_ALPHA_LEVELS = 0.05
#: The R-hat bar: max rank-normalised split R-hat <= R_HAT_MAX in >= R_HAT_SHARE of fits.
R_HAT_MAX = 1.01
R_HAT_SHARE = 0.95


class BatchSBCConfig(NamedTuple):
    """Settings of one batch-level replication (JSON-able; stored with each record).

    truth: "prior" or "world" (module docstring); fit_priors: overrides of
    :class:`endostate.calibrate.model.Priors` fields for the calibration only
    (the truth is still drawn from the default prior): a deliberately wrong
    prior, to show the tests can fail.
    """

    n_batches: int = 3
    runs_per_batch: int = 9
    chains: int = 4
    warmup: int = 1000
    draws: int = 1000
    rank_draws: int = 99
    truth: str = "prior"
    fit_priors: dict = {}
    chain_method: str = "sequential"


class BatchCoverageResult(NamedTuple):
    """What :func:`run_batch_coverage` found: tables (see :func:`summarize_batches`),
    the verdicts and where it wrote them."""

    out: Path
    reps_done: int
    reps_failed: int
    levels: pd.DataFrame
    ranks: pd.DataFrame
    diagnostics: pd.DataFrame
    diagnostics_summary: pd.DataFrame
    levels_passed: bool
    ranks_passed: bool
    r_hat_passed: bool
    seconds: float

    @property
    def passed(self) -> bool:
        return self.levels_passed and self.ranks_passed and self.r_hat_passed

    @property
    def text(self) -> str:
        """What ``endostate coverage --batches`` prints."""
        f3 = lambda x: f"{x:.3f}"  # noqa: E731
        with pd.option_context("display.width", 200, "display.max_columns", 30):
            parts = [f"batch coverage: {self.reps_done} replications ({self.reps_failed} "
                     f"failed), {self.seconds:.0f} s; {self.out}"]
            if len(self.levels):
                parts += [self.levels.to_string(index=False, float_format=f3),
                          self.ranks.to_string(index=False, float_format=lambda x: f"{x:.3g}"),
                          self.diagnostics_summary.to_string(index=False, float_format=f3)]
                parts.append("levels: " + ("PASS" if self.levels_passed else "FAIL")
                             + f" (nominal inside the Bonferroni interval, family-wise "
                               f"{FAMILY_ALPHA_LEVELS:g}); ranks: "
                             + ("PASS" if self.ranks_passed else "FAIL")
                             + f" (p >= {FAMILY_ALPHA_RANKS:g} / tests); R-hat: "
                             + ("PASS" if self.r_hat_passed else "FAIL")
                             + f" (max R-hat <= {R_HAT_MAX} in >= {R_HAT_SHARE:.0%} of fits)")
            else:
                parts.append("no replications: nothing tested")
        return "\n".join(parts)


def _key(state: int):
    """A JAX PRNG key from a non-negative int (folded into 31 bits)."""
    return jax.random.PRNGKey(int(state) % (2 ** 31))


def _truth(config: BatchSBCConfig, s_prior: int, shapes: pd.DataFrame, model):
    if config.truth == "prior":
        return prior_truth(_key(s_prior), shapes, model, config.n_batches)
    if config.truth == "world":
        return draw_removal_truth(np.random.default_rng(int(s_prior)), config.n_batches)
    raise EndostateInputError("truth", f"expected 'prior' or 'world', got {config.truth!r}")


def held_out_batches(protocol: str, n_batches: int) -> list[str]:
    """The batches a protocol holds out (module docstring), the tested one first."""
    names = [f"b{b + 1}" for b in range(n_batches)]
    if protocol == "one":
        return names[1:]
    if protocol == "all_but_one":
        return names[-1:]
    raise EndostateInputError("protocol", f"expected one of {PROTOCOLS}, got {protocol!r}")


def batch_sbc_replication(index: int, seed: int, config: BatchSBCConfig = BatchSBCConfig(),
                          model_path: str | None = None) -> dict:
    """One batch-level replication (module docstring, steps 1-4): a JSON-able dict."""
    t0 = time.perf_counter()
    if config.n_batches < 2:
        raise EndostateInputError("n_batches", f"need >= 2 batches, got {config.n_batches}")
    model = load_model(model_path)
    res_g = float(model.removal.scale_resolution_g)
    h = model.removal.n_harmonics
    s_prior, s_feat, s_fit, s_pred, s_z = np.random.SeedSequence(
        int(seed), spawn_key=(2, int(index))).generate_state(5)
    n_total = config.n_batches * config.runs_per_batch
    sim = dict(n_runs=n_total, n_batches=config.n_batches,
               config=WorldConfig(scale_resolution_g=res_g),
               mu_amplitude=float(model.removal.mu_amplitude),
               mu_phase_rad=float(model.removal.mu_phase_rad))
    # a placeholder campaign only gives the prior draw its shapes
    shapes, _ = simulate_features(int(s_feat), draw_removal_truth(
        np.random.default_rng(int(s_prior)), config.n_batches), **sim)
    truth = _truth(config, s_prior, shapes, model)
    feats, sim_truth = simulate_features(int(s_feat), truth, **sim)
    log_kappa_true = dict(zip([f"b{b + 1}" for b in range(config.n_batches)],
                              np.log(np.asarray(truth.kappa_batch_mg_per_j, float))))
    priors = Priors()._replace(**config.fit_priors)
    out = {}
    for protocol in PROTOCOLS:
        t1 = time.perf_counter()
        held = held_out_batches(protocol, config.n_batches)
        is_held = feats["batch"].isin(held).to_numpy()
        fit_feats = feats.copy()
        fit_feats.loc[is_held, "mass_obs_mg"] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            idata, mcfg, batch_names = fit_features(
                fit_feats, model, chains=config.chains, draws=config.draws,
                warmup=config.warmup, seed=int(s_fit % (2 ** 31)), priors=priors,
                chain_method=config.chain_method, samplers=PROCESS_SAMPLERS)
            diag = diagnostics_table(idata)
        draw = draw_from_posterior(idata.posterior)
        # a new batch's log kappa (fresh z per draw), for the kappa ranks
        z = np.random.default_rng(int(s_z)).standard_normal(np.asarray(draw.sigma_run).shape[0])
        log_k_new = (np.asarray(draw.log_kappa_pop)
                     + np.asarray(draw.batch_sd_log_kappa) * z)
        batches = []
        for j, b in enumerate(held):
            rows = feats.loc[feats["batch"] == b].reset_index(drop=True)
            data = model_data(rows, batch_names, h, res_g)
            pred = predict_draws(_key(int(s_pred) + j), draw, data, mcfg,
                                 np.zeros(len(rows), int))
            masses = np.asarray(pred.mass_mg)
            true_m = sim_truth.loc[feats["batch"] == b, "mass_true_mg"].to_numpy(float)
            t = float(log_kappa_true[b])
            batches.append({
                "batch": b, "log_kappa_true": t,
                "kappa_rank": int(np.sum(thinned(log_k_new, config.rank_draws) < t)),
                "kappa_pit": float(np.mean(log_k_new < t)),
                "kappa_inside": central_inside(log_k_new, t),
                "runs": [{"truth_mg": float(m),
                          "rank": int(np.sum(thinned(masses[:, i], config.rank_draws) < m)),
                          "pit": float(np.mean(masses[:, i] < m)),
                          "median_mg": float(np.median(masses[:, i])),
                          "inside": central_inside(masses[:, i], m)}
                         for i, m in enumerate(true_m)]})
        out[protocol] = {
            "calibrated": batch_names, "held_out": batches,
            "diagnostics": {"r_hat_max": float(np.nanmax(diag["r_hat_max"]))
                            if config.chains > 1 else float("nan"),
                            "ess_bulk_min": float(np.nanmin(diag["ess_bulk_min"])),
                            "ess_tail_min": float(np.nanmin(diag["ess_tail_min"])),
                            "divergences": int(np.asarray(
                                idata.sample_stats["diverging"]).sum()),
                            "seconds": time.perf_counter() - t1}}
    return {"index": int(index), "seed": int(seed), "config": config._asdict(),
            "code_version": code_version(), "batch_sd_true": float(truth.log_kappa_batch_sd),
            "sigma_run_true": float(truth.sigma_run), "protocols": out,
            "seconds": time.perf_counter() - t0}


# --- summaries -----------------------------------------------------------------------

def grouped_coverage(inside, groups, confidence: float = 0.95) -> dict:
    """Coverage of intervals whose trials come in correlated groups (the runs of a batch).

    inside: (N,) bools, one a run; groups: (N,) labels (one per batch, e.g.
    "seed/batch"). The coverage is the fraction of runs inside; its
    Clopper-Pearson interval counts groups, not runs (k = coverage x groups,
    n = groups: as if the runs of a group were perfectly correlated, so
    conservative), the effective sample size this module's tests use. For
    other callers (benchmarks/eval_removal.py's unseen batches).
    Returns {"coverage", "runs", "groups", "ci_low", "ci_high"}.
    """
    inside = np.asarray(inside, bool)
    n_groups = int(pd.Series(np.asarray(groups)).nunique())
    if inside.size != len(groups):
        raise EndostateInputError("groups", f"{len(groups)} labels for {inside.size} runs")
    cov = float(inside.mean()) if inside.size else float("nan")
    lo, hi = clopper_pearson(cov * n_groups, n_groups, confidence) if n_groups else (
        float("nan"), float("nan"))
    return {"coverage": cov, "runs": int(inside.size), "groups": n_groups,
            "ci_low": lo, "ci_high": hi}


def _row(protocol: str, quantity: str, level: float, inside: np.ndarray, n_eff: int,
         test: bool, confidence_test: float) -> dict:
    cov = float(np.mean(inside)) if len(inside) else np.nan
    k = cov * n_eff if n_eff else 0.0
    lo, hi = clopper_pearson(k, n_eff) if n_eff else (np.nan, np.nan)
    tlo, thi = clopper_pearson(k, n_eff, confidence_test) if n_eff else (np.nan, np.nan)
    return {"protocol": protocol, "quantity": quantity, "level": level, "n": int(len(inside)),
            "n_eff": int(n_eff), "coverage": cov, "ci_low": lo, "ci_high": hi,
            "test_low": tlo, "test_high": thi,
            "nominal_inside": bool(tlo <= level <= thi) if n_eff else False, "test": test}


def summarize_batches(recs: list[dict], rank_draws: int, bins: int = 10) -> dict:
    """Tables of a batch-level study from its records: levels, ranks, diagnostics
    (one row a fit), diagnostics_summary (one row a protocol); module docstring."""
    r = len(recs)
    n_tests_levels = len(PROTOCOLS) * 2 * len(LEVELS)
    n_tests_ranks = len(PROTOCOLS) * 2
    conf = 1.0 - FAMILY_ALPHA_LEVELS / n_tests_levels
    level_rows, rank_rows, diag_rows = [], [], []
    for p in PROTOCOLS:
        tested = [rec["protocols"][p]["held_out"][0] for rec in recs]
        others = [b for rec in recs for b in rec["protocols"][p]["held_out"][1:]]
        for c in LEVELS:
            key = f"{c:g}"
            k_in = np.array([b["kappa_inside"][key] for b in tested])
            level_rows.append(_row(p, "new-batch kappa", c, k_in, r, True, conf))
            m_in = np.array([m["inside"][key] for b in tested for m in b["runs"]])
            level_rows.append(_row(p, "new-batch run mass (n_eff = batches)", c, m_in, r,
                                   True, conf))
            if others:
                o_in = np.array([m["inside"][key] for b in others for m in b["runs"]])
                level_rows.append(_row(p, "other held-out batches' run mass", c, o_in,
                                       len(others), False, conf))
        for q, ranks in (("new-batch kappa", [b["kappa_rank"] for b in tested]),
                         ("new-batch first run mass", [b["runs"][0]["rank"] for b in tested])):
            stat, pv = rank_uniformity(np.asarray(ranks), rank_draws, bins)
            rank_rows.append({"protocol": p, "quantity": q, "reps": r, "chi2": stat,
                              "dof": bins - 1, "p_value": pv,
                              "rejected": bool(pv < FAMILY_ALPHA_RANKS / n_tests_ranks)})
        for rec in recs:
            d = rec["protocols"][p]["diagnostics"]
            diag_rows.append({"index": rec["index"], "protocol": p, **d})
    levels = pd.DataFrame(level_rows)
    ranks = pd.DataFrame(rank_rows)
    diag = pd.DataFrame(diag_rows)
    summ = []
    if len(diag):
        for p, g in diag.groupby("protocol", sort=False):
            ok = g["r_hat_max"] <= R_HAT_MAX
            summ.append({"protocol": p, "fits": len(g), "share_r_hat_ok": float(ok.mean()),
                         "r_hat_max": float(g["r_hat_max"].max()),
                         "ess_bulk_min": float(g["ess_bulk_min"].min()),
                         "ess_tail_min": float(g["ess_tail_min"].min()),
                         "fits_with_divergences": int((g["divergences"] > 0).sum()),
                         "divergences": int(g["divergences"].sum()),
                         "seconds_mean": float(g["seconds"].mean())})
    return {"levels": levels, "ranks": ranks, "diagnostics": diag,
            "diagnostics_summary": pd.DataFrame(summ)}


def _summary_markdown(tables: dict, config: BatchSBCConfig, seed: int, reps: int) -> str:
    def f(df: pd.DataFrame) -> str:
        if not len(df):
            return "(none)"
        with pd.option_context("display.width", 200, "display.max_columns", 30):
            return "```\n" + df.to_string(index=False, float_format=lambda x: f"{x:.3f}") + "\n```"

    return "\n\n".join([
        f"# Batch-level coverage ({reps} replications, seed {seed})",
        f"Settings: `{json.dumps(config._asdict())}`",
        "## Per-level coverage", f(tables["levels"]),
        "## Rank uniformity", f(tables["ranks"]),
        "## Sampler diagnostics", f(tables["diagnostics_summary"]),
        "## Per fit", f(tables["diagnostics"])]) + "\n"


def _load(folder: Path, config: dict, seed: int) -> dict[int, dict]:
    done = {}
    for path in sorted(folder.glob("rep_*.json")) if folder.is_dir() else []:
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # unreadable: recompute it
        if rec.get("config") != config or rec.get("seed") != seed:
            raise EndostateInputError(path, "batch replication made with other settings "
                                            f"(seed {rec.get('seed')}, {rec.get('config')}); "
                                            "give another --out or remove this folder")
        done[int(rec["index"])] = rec
    return done


def run_batch_coverage(reps: int = 100, out: str | Path = "reports/coverage_batches",
                       scheduler: str | None = None, seed: int = 0, progress: bool = True,
                       n_workers: int = 2, config: BatchSBCConfig = BatchSBCConfig(),
                       model_path: str | Path | None = None, bins: int = 10
                       ) -> BatchCoverageResult:
    """Run (or resume) the batch-level study (``endostate coverage --batches``).

    Replication records go to ``OUT/batches/rep_NNNN.json`` (a rerun computes
    only the missing ones; a folder made with other settings is refused); the
    tables to ``OUT/summary_batches.md``. scheduler, n_workers: as
    :func:`endostate.validation.coverage.run_coverage`.
    """
    t0 = time.perf_counter()
    whole_number(reps, "--reps", 0)
    if config.rank_draws > config.chains * config.draws:
        raise EndostateInputError("coverage", f"rank_draws ({config.rank_draws}) exceeds "
                                              f"chains x draws ({config.chains * config.draws})")
    if config.truth not in ("prior", "world"):
        raise EndostateInputError("truth", f"expected 'prior' or 'world', got {config.truth!r}")
    Priors()._replace(**config.fit_priors)  # unknown fields fail here, before any work
    out = check_output_folder(out, "coverage folder")
    folder = out / "batches"
    cfg = json.loads(json.dumps(config._asdict()))
    done = _load(folder, cfg, seed)
    mp = None if model_path is None else str(model_path)
    tasks = [(f"batch:{i}", batch_sbc_replication, (i, seed, config, mp))
             for i in range(reps) if i not in done]
    failures: list[str] = []

    def on_result(name: str, rec: dict) -> None:
        i = int(name.split(":")[1])
        if "error" in rec:
            failures.append(f"{name}: {rec['error']}")
            print(f"coverage: replication {name} failed: {rec['error']}", file=sys.stderr)
            return
        write_text(json.dumps(rec, indent=1) + "\n", folder / f"rep_{i:04d}.json")
        done[i] = rec

    run_tasks(tasks, on_result, scheduler, n_workers, progress, total=len(tasks),
              desc="batch coverage", unit="rep")
    recs = [done[i] for i in sorted(done) if i < reps]
    tables = summarize_batches(recs, config.rank_draws, bins) if recs else {
        k: pd.DataFrame() for k in ("levels", "ranks", "diagnostics", "diagnostics_summary")}
    write_text(_summary_markdown(tables, config, seed, len(recs)), out / "summary_batches.md")
    lv, rk, ds = tables["levels"], tables["ranks"], tables["diagnostics_summary"]
    levels_ok = bool(len(lv) and lv.loc[lv["test"], "nominal_inside"].all())
    ranks_ok = bool(len(rk) and not rk["rejected"].any())
    rhat_ok = bool(len(ds) and (ds["share_r_hat_ok"] >= R_HAT_SHARE).all())
    return BatchCoverageResult(out=out, reps_done=len(recs), reps_failed=len(failures),
                               levels=lv, ranks=rk, diagnostics=tables["diagnostics"],
                               diagnostics_summary=ds, levels_passed=levels_ok,
                               ranks_passed=ranks_ok, r_hat_passed=rhat_ok,
                               seconds=time.perf_counter() - t0)
