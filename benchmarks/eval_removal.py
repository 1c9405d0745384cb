"""Removal calibration on simulated campaigns: the paper's protocol and leave-one-batch-out.

For each of N simulated campaigns (endostate.sim.world.simulate_campaign, 27 runs in
3 batches by default, seeds SEED0, SEED0 + 1, ...):

1. run features with the chosen filter (``--method paper|ukf``), cached beside
   the campaign (endostate.calibrate.features.campaign_features);
2. **paper protocol**: calibrate on batch b1 only (its weighings), predict the
   runs of b2 and b3 (batches the calibration never saw);
3. **leave-one-batch-out**: for each batch, calibrate on the other two and
   predict it.

For the held-out runs it prints the mean absolute percentage error of the
median prediction against the true removed mass (truth/runs_truth.csv), beside
the paper's 20.6 % (its own point model on its own 27 workpieces), beside a
paper-style point fit (the deterministic DESIGN 5 model fitted by least
squares in log mass to the same calibration runs: what the paper did, with no
intervals), beside the Table 3 numbers as printed, and beside two oracles that
know the true parameters: one applied to the same filter features (the best a
perfect calibration could do with these features) and one to the true
energies (only the run scatter left). It prints the empirical coverage of the
50 % and 90 % predictive intervals (pooled over runs and campaigns), the
sampler diagnostics of every fit, and the time of each fit.

Then, at the batch level (issue 14), for the runs of batches the calibration
never saw: the coverage of the 50, 80, 90 and 95 % predictive intervals, each
with its 95 % Clopper-Pearson interval at n_eff = the number of those batches
(runs of a batch share its kappa, so a batch, not a run, is one independent
observation), and a chi-square test of a flat PIT histogram whose statistic is
divided by the design effect runs / batches (:func:`pit_chi2_batch`).
``--hold-seen K`` also holds the last K runs of each calibration batch out of
the fit and reports them the same way, as runs of calibrated batches, with
their own n_eff (the calibration batches behind them); the default 0 keeps
the protocols above and their lines unchanged.

    python benchmarks/eval_removal.py [--campaigns 10] [--seed0 100] [--method paper]
        [--chains 4 --draws 1000 --warmup 1000] [--workdir DIR] [--no-lobo] [--hold-seen K]
        [--tau-prior MEDIAN LOG_SD]   # a sensitivity study of the batch-spread prior
        [--chain-method sequential|vectorized]
    python benchmarks/eval_removal.py --timing CAMPAIGN   # calibration time, cached features

Simulated campaigns are kept in --workdir (default a temporary folder) and
reused when they exist, so a rerun skips the simulation and the features.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import shlex
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax
import numpy as np
import pandas as pd
from scipy import stats

import endostate  # noqa: F401  (float64)
from endostate.calibrate.features import campaign_features
from endostate.calibrate.fit import calibrate_campaign, diagnostics_table, fit_features
from endostate.calibrate.model import draw_from_posterior, model_data, new_batch_ids, predict_draws
from endostate.calibrate.pointfit import fit_point_model, point_mass_mg, predict_point
from endostate.io import read_campaign, read_table
from endostate.parallel import enable_compilation_cache
from endostate.params import load_model
from endostate.sim.world import simulate_campaign
from endostate.validation.coverage import clopper_pearson, rank_uniformity

PAPER_MAPE = 20.6


def campaign(workdir: Path, seed: int, runs: int, batches: int, model) -> Path:
    root = workdir / f"campaign_{seed}"
    if not (root / "truth" / "runs_truth.csv").is_file():
        simulate_campaign(root, n_runs=runs, n_batches=batches, seed=seed, model_path=model,
                          progress=False)
    return root


def paper_style_fit(cal: pd.DataFrame, held: pd.DataFrame) -> np.ndarray:
    """The paper-style point fit (endostate.calibrate.pointfit.fit_point_model: least
    squares in log mass, one kappa for all batches) on the calibration runs, applied to
    the held-out runs."""
    return predict_point(fit_point_model(cal), held)


def _priors(args):
    """The calibration's default priors, with --tau-prior MEDIAN LOG_SD if given."""
    from endostate.calibrate.model import Priors

    if args.tau_prior is None:
        return Priors()
    med, lsd = args.tau_prior
    return Priors(batch_sd_median=med, batch_sd_log_sd=lsd)


def fit_and_predict(feats: pd.DataFrame, cal_mask: np.ndarray, model, args, seed: int,
                    samplers: dict):
    fcal = feats.copy()
    fcal.loc[~cal_mask, "mass_obs_mg"] = np.nan
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata, config, batches = fit_features(
            fcal, model, chains=args.chains, draws=args.draws, warmup=args.warmup, seed=seed,
            centred_batches=None if args.batches_param == "default"
            else args.batches_param == "centred", priors=_priors(args),
            chain_method=args.chain_method,
            samplers=samplers if args.chain_method == "sequential" else None)
        diag = diagnostics_table(idata)
    seconds = time.perf_counter() - t
    held = feats.loc[~cal_mask].reset_index(drop=True)
    data = model_data(held, batches, model.removal.n_harmonics,
                      float(model.removal.scale_resolution_g))
    draws = np.asarray(predict_draws(jax.random.PRNGKey(seed), draw_from_posterior(idata.posterior),
                                     data, config,
                                     new_batch_ids=new_batch_ids(held["batch"], batches)).mass_mg)
    info = {"seconds": seconds, "r_hat_max": float(diag["r_hat_max"].max()),
            "ess_bulk_min": float(diag["ess_bulk_min"].min()),
            "ess_tail_min": float(diag["ess_tail_min"].min()),
            "divergences": int(np.asarray(idata.sample_stats["diverging"]).sum()),
            "n_cal": int(cal_mask.sum())}
    return held, draws, info


#: Central predictive intervals whose coverage is tested at the batch level.
LEVELS = (0.5, 0.8, 0.9, 0.95)
#: Bins of the PIT histogram and of its chi-square test.
PIT_BINS = 10


def evaluate(held: pd.DataFrame, draws: np.ndarray, truth: pd.DataFrame, rem: dict,
             cal: pd.DataFrame, protocol: str, seed: int) -> pd.DataFrame:
    """One row a held-out run: truth, median, inside each LEVELS interval, PIT (and its
    rank among the draws), the baselines and oracles, and ``seen`` (its batch is in
    the calibration: a run held out of a calibrated batch, --hold-seen)."""
    tr = truth.set_index("run_id").loc[held["run_id"]]
    m_true = tr["mass_true_mg"].to_numpy(float)
    lam = np.asarray(rem["chatter_lambda"], float)
    kb = np.array([rem["kappa_batch_mg_per_j"][str(b)] for b in held["batch"]])
    oracle_feat = point_mass_mg(held, kb, lam, rem["transmission_alpha_w"][0],
                                rem["transmission_beta_deg"][0])
    oracle_true = tr["kappa_mg_per_j"].to_numpy(float) * tr["e_s_j"].to_numpy(float)
    cal_batches = set(cal["batch"].astype(str))
    out = pd.DataFrame({
        "seed": seed, "protocol": protocol, "run_id": held["run_id"].to_numpy(),
        "batch": held["batch"].to_numpy(),
        "seen": held["batch"].astype(str).isin(cal_batches).to_numpy(),
        "mass_true_mg": m_true, "median_mg": np.median(draws, axis=0)})
    for level in LEVELS:
        # rounded: (1 - 0.9) / 2 is 0.04999999999999999 in floats
        lo, hi = np.quantile(draws, np.round([(1 - level) / 2, (1 + level) / 2], 12), axis=0)
        out[f"in{round(100 * level)}"] = (m_true >= lo) & (m_true <= hi)
    out["rank"] = np.sum(draws < m_true, axis=0)
    out["n_draws"] = draws.shape[0]
    out["pit"] = out["rank"] / draws.shape[0]
    out["paper_fit_mg"] = paper_style_fit(cal, held)
    out["paper_table3_mg"] = held["paper_mass_mg"].to_numpy()
    out["oracle_features_mg"] = oracle_feat
    out["oracle_true_energy_mg"] = oracle_true
    return out


def mape(pred: np.ndarray, true: np.ndarray) -> float:
    keep = true > 0
    return float(100 * np.mean(np.abs(pred[keep] - true[keep]) / true[keep]))


# --- batch-level statistics (issue 14) ------------------------------------------------
#
# The runs of one batch share its kappa: for a batch the calibration never saw, one
# draw of the batch offset moves all its runs together, so their "inside the interval"
# indicators and PITs are strongly correlated. The statistics below count a batch,
# not a run, as an independent observation: n_eff = the number of distinct (campaign,
# batch) pairs behind the rows. That is the design effect of fully correlated clusters
# (intra-batch correlation 1, deff = mean runs per batch): the bound that cannot
# overstate the evidence, at the price of power where the correlation is lower
# (runs of seen batches, whose kappa the calibration pinned down).

def batch_count(rows: pd.DataFrame) -> int:
    """Independent batches behind ``rows``: distinct (seed, batch) pairs."""
    return int(rows[["seed", "batch"]].astype(str).drop_duplicates().shape[0])


def level_coverage(inside: np.ndarray, n_eff: int, level: float,
                   confidence: float = 0.95) -> dict:
    """Coverage of one interval level with its ``confidence`` Clopper-Pearson interval
    at n_eff trials: k = coverage x n_eff successes (fractional;
    endostate.validation.coverage.clopper_pearson). ``nominal_inside``: the level
    lies in that interval (coverage consistent with nominal at n_eff)."""
    inside = np.asarray(inside, bool)
    cov = float(inside.mean()) if len(inside) else float("nan")
    lo, hi = clopper_pearson(cov * n_eff, n_eff, confidence) if n_eff and len(inside) \
        else (float("nan"), float("nan"))
    return {"level": level, "n": int(len(inside)), "n_eff": int(n_eff), "coverage": cov,
            "ci_low": lo, "ci_high": hi, "nominal_inside": bool(lo <= level <= hi)}


def pit_chi2_batch(ranks: np.ndarray, n_draws: int, n_eff: int, bins: int = PIT_BINS) -> dict:
    """Chi-square test of a flat PIT at the batch level.

    The Pearson statistic of the run-level PIT histogram
    (endostate.validation.coverage.rank_uniformity, ranks 0..n_draws in ``bins``
    groups) divided by the design effect n / n_eff (Rao-Scott first-order
    correction with deff = runs per batch): the statistic of a histogram whose
    counts were scaled to n_eff observations; chi2 with bins - 1 degrees of freedom.
    ``expected_per_bin`` = n_eff / bins: below 5 the chi-square approximation is poor.
    """
    ranks = np.asarray(ranks, int)
    n = len(ranks)
    if n == 0 or n_eff == 0:
        return {"n": n, "n_eff": n_eff, "stat_run": float("nan"), "stat": float("nan"),
                "df": bins - 1, "p": float("nan"), "expected_per_bin": 0.0}
    stat_run, _ = rank_uniformity(ranks, n_draws, bins)
    stat = stat_run * n_eff / n
    return {"n": n, "n_eff": int(n_eff), "stat_run": stat_run, "stat": stat, "df": bins - 1,
            "p": float(stats.chi2.sf(stat, bins - 1)), "expected_per_bin": n_eff / bins}


def batch_level_lines(r: pd.DataFrame, what: str) -> list[str]:
    """The coverage of each LEVELS interval with its 95 % interval at n_eff = batches,
    and the batch-level PIT chi-square, for the rows ``r`` (one protocol, one kind)."""
    n_eff = batch_count(r)
    out = [f"  batch level, {what}: {len(r)} runs in {n_eff} batch{'' if n_eff == 1 else 'es'} "
           f"(n_eff = {n_eff}: runs "
           "of a batch share its kappa; Clopper-Pearson 95 % at n_eff)"]
    for level in LEVELS:
        c = level_coverage(r[f"in{round(100 * level)}"].to_numpy(), n_eff, level)
        out.append(f"    {round(100 * level)} % interval: coverage {c['coverage']:.3f} "
                   f"({int(r[f'in{round(100 * level)}'].sum())}/{c['n']}), 95 % interval at "
                   f"n_eff {n_eff}: [{c['ci_low']:.3f}, {c['ci_high']:.3f}]  "
                   f"[nominal {level:.2f} inside: {'PASS' if c['nominal_inside'] else 'FAIL'}]")
    ranks = r["rank"].to_numpy()
    n_draws = int(r["n_draws"].iloc[0]) if len(r) else 0
    if len(r) and r["n_draws"].nunique() > 1:
        raise ValueError("rows with different numbers of draws: PIT ranks not comparable")
    t = pit_chi2_batch(ranks, n_draws, n_eff)
    hist = np.histogram(r["pit"], bins=PIT_BINS, range=(0, 1))[0]
    note = "" if t["expected_per_bin"] >= 5 else \
        f" (expected {t['expected_per_bin']:.1f} batches a bin < 5: the test means little)"
    out.append(f"    PIT, {PIT_BINS} bins: {' '.join(map(str, hist))}; chi-square at the batch "
               f"level {t['stat']:.2f} on {t['df']} df (run level {t['stat_run']:.2f} / design "
               f"effect {t['n'] / max(t['n_eff'], 1):.1f}), p = {t['p']:.3f}  "
               f"[flat at 5 %: {'PASS' if t['p'] >= 0.05 else 'FAIL'}]{note}")
    f = first_run_pit_test(r)
    out.append(f"    PIT of each batch's first run (independent across batches), {f['bins']} bins: "
               f"{' '.join(map(str, f['counts']))}; chi-square {f['stat']:.2f} on {f['bins'] - 1} "
               f"df, p = {f['p']:.3f}  [flat at 5 %: {'PASS' if f['p'] >= 0.05 else 'FAIL'}]")
    return out


def first_run_pit_test(r: pd.DataFrame) -> dict:
    """Chi-square test of flatness on the PIT of each batch's first run (rows in
    ``r``'s order; a batch is a (seed, batch) pair). One value a batch, so the values
    are independent and the chi-square needs no design effect (unlike
    :func:`pit_chi2_batch`, which divides by the largest one and so is conservative),
    at the price of using 1 run in m. Bins: one per 5 batches, 2 to 10, so that
    each expects at least 5."""
    first = r.groupby(["seed", "batch"], sort=False)["pit"].first().to_numpy()
    bins = int(min(10, max(2, len(first) // 5)))
    counts = np.histogram(first, bins=bins, range=(0, 1))[0]
    stat, p = stats.chisquare(counts) if len(first) else (float("nan"), float("nan"))
    return {"bins": bins, "counts": counts, "stat": float(stat), "p": float(p),
            "batches": len(first)}


def _accuracy_lines(r: pd.DataFrame, f: pd.DataFrame) -> list[str]:
    """Today's summary lines (MAPE against the baselines, 50/90 % coverage, PIT, fits)."""
    out = []
    t = r["mass_true_mg"].to_numpy()
    n = len(r)
    ape = 100 * np.abs(r["median_mg"] - t) / t
    out.append(f"MAPE of the median prediction: {mape(r['median_mg'].to_numpy(), t):.1f} % "
               f"(sd {ape.std(ddof=1):.1f} %; paper's published point model: "
               f"{PAPER_MAPE} %, sd 10.3 %, on its own 27 workpieces)")
    out.append(f"  paper-style point fit on the same runs: "
               f"{mape(r['paper_fit_mg'].to_numpy(), t):.1f} %")
    out.append(f"  Table 3 numbers as printed:             "
               f"{mape(r['paper_table3_mg'].to_numpy(), t):.1f} %")
    out.append(f"  oracle, true parameters, same features: "
               f"{mape(r['oracle_features_mg'].to_numpy(), t):.1f} %")
    out.append(f"  oracle, true parameters, true energies: "
               f"{mape(r['oracle_true_energy_mg'].to_numpy(), t):.1f} %")
    c50, c90 = r["in50"].mean(), r["in90"].mean()
    out.append(f"coverage of the 50 % predictive interval: {c50:.3f} ({int(r['in50'].sum())}/{n})")
    out.append(f"coverage of the 90 % predictive interval: {c90:.3f} ({int(r['in90'].sum())}/{n})"
               f"  [required 0.80-0.97: {'PASS' if 0.80 <= c90 <= 0.97 else 'FAIL'}]")
    hist = np.histogram(r["pit"], bins=10, range=(0, 1))[0]
    out.append(f"  PIT of the true mass in the predictive, 10 bins: {' '.join(map(str, hist))}")
    per = r.groupby("seed")["in90"].mean()
    out.append(f"  90 % coverage per campaign: min {per.min():.2f}, max {per.max():.2f}")
    if f is not None:
        out.append(f"fits: max R-hat {f['r_hat_max'].max():.4f}, min bulk ESS "
                   f"{f['ess_bulk_min'].min():.0f}, min tail ESS {f['ess_tail_min'].min():.0f}, "
                   f"divergences {int(f['divergences'].sum())} in total "
                   f"({int((f['divergences'] > 0).sum())} fits with any); seconds per fit: "
                   f"median {f['seconds'].median():.1f}, max {f['seconds'].max():.1f}")
    return out


def summarise(rows: pd.DataFrame, fits: pd.DataFrame) -> str:
    """Per protocol: the runs of unseen batches (today's lines, then the batch-level
    block), then, where --hold-seen held some out, the runs of calibrated batches."""
    out = []
    for protocol, r_all in rows.groupby("protocol", sort=False):
        f = fits.loc[fits["protocol"] == protocol]
        seen = r_all["seen"].to_numpy(bool)
        r = r_all.loc[~seen]
        what = "held-out runs" if not seen.any() else "held-out runs of unseen batches"
        out.append(f"\n== {protocol}: {r['seed'].nunique()} campaigns, {len(r)} {what}, "
                   f"{len(f)} fits ==")
        if len(r):
            out += _accuracy_lines(r, f)
            out += batch_level_lines(r, "runs of batches the calibration never saw")
        if seen.any():
            rs = r_all.loc[seen]
            out.append(f"-- {protocol}, runs of calibrated batches held out of the fit "
                       f"(--hold-seen): {rs['seed'].nunique()} campaigns, {len(rs)} runs --")
            out += _accuracy_lines(rs, None)
            out += batch_level_lines(rs, "runs of calibrated batches")
    return "\n".join(out)


def held_seen(batch: np.ndarray, cal: np.ndarray, k: int) -> np.ndarray:
    """(R,) bool: the runs of each calibration batch (``cal``) held out of the fit with
    --hold-seen k: the last k runs of the batch in runs.csv order (none for k = 0).
    A batch keeps at least one run in the calibration."""
    batch = np.asarray(batch).astype(str)
    cal = np.asarray(cal, bool)
    out = np.zeros(len(batch), bool)
    if k <= 0:
        return out
    for b in dict.fromkeys(batch[cal]):
        idx = np.flatnonzero(cal & (batch == b))
        if k >= len(idx):
            raise ValueError(f"--hold-seen {k}: batch {b} has only {len(idx)} calibration runs")
        out[idx[-k:]] = True
    return out


def plans(batch: np.ndarray, lobo: bool, hold_seen: int) -> list[tuple[str, np.ndarray]]:
    """(protocol, calibration mask) of each fit of a campaign: the paper protocol
    (batch b1), then, with lobo, each batch left out; minus --hold-seen runs."""
    batch = np.asarray(batch).astype(str)
    names = list(dict.fromkeys(batch))
    out = [("paper protocol (calibrate b1, predict b2-b3)", batch == names[0])]
    if lobo:
        out += [("leave one batch out", batch != b) for b in names]
    return [(p, cal & ~held_seen(batch, cal, hold_seen)) for p, cal in out]


#: Options a child of --isolate does not get from its parent: it runs one campaign
#: (--campaigns, --seed0 are set per child), in-process, and writes its part only.
NOT_FORWARDED = ("help", "campaigns", "seed0", "isolate", "part_out", "timing", "timing_reps", "out")


def child_argv(args, seed: int) -> list[str]:
    """The options of one campaign's process under --isolate: every option of
    :func:`parser` but :data:`NOT_FORWARDED`, in the parser's order, so an option
    added to the parser reaches the children without a second list to keep."""
    out = ["--campaigns", "1", "--seed0", str(seed)]
    for action in parser()._actions:  # argparse has no public list of its actions
        if action.dest in NOT_FORWARDED:
            continue
        value, flag = getattr(args, action.dest), action.option_strings[-1]
        if action.nargs == 0:  # a flag (store_true)
            out += [flag] if value else []
        elif value is None:
            continue
        elif action.nargs is not None:
            out += [flag, *map(str, value)]
        else:
            out += [flag, str(value)]
    return out


def run_isolated(args) -> tuple[pd.DataFrame, pd.DataFrame]:
    """--isolate: one fresh process a campaign; parts named by seed and every other setting."""
    parts = Path(args.workdir) / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    rows, fits = [], []
    for k in range(args.campaigns):
        seed = args.seed0 + k
        argv = child_argv(args, seed)
        key = hashlib.sha256(" ".join(argv[4:]).encode()).hexdigest()[:12]
        part = parts / f"{seed}.{key}.pkl"
        if not part.exists():
            subprocess.run([sys.executable, __file__, *argv, "--part-out", str(part)], check=True)
        with open(part, "rb") as f:
            r, ft = pickle.load(f)
        rows.append(r)
        fits.append(ft)
    return pd.concat(rows, ignore_index=True), pd.concat(fits, ignore_index=True)


def timing(campaign_dir: str, args) -> None:
    camp = read_campaign(campaign_dir)
    model = load_model(args.model)
    t = time.perf_counter()
    campaign_features(camp, model, method=args.method)
    print(f"features (cached after the first call): {time.perf_counter() - t:.1f} s")
    for rep in range(args.timing_reps):
        t = time.perf_counter()
        res = calibrate_campaign(camp, model_path=args.model,
                                 out=Path(tempfile.mkdtemp()) / "posterior.nc",
                                 chains=args.chains, draws=args.draws, warmup=args.warmup,
                                 seed=args.seed0 + rep, method=args.method, progress=False)
        wall = time.perf_counter() - t
        d = res.diagnostics
        print(f"calibrate_campaign run {rep + 1}: {wall:.1f} s wall ({res.seconds['sampling']:.1f} s "
              f"sampling and writing); max R-hat {d['r_hat_max'].max():.4f}, min bulk ESS "
              f"{d['ess_bulk_min'].min():.0f}, min tail ESS {d['ess_tail_min'].min():.0f}, "
              f"divergences {res.divergences}, warnings: {len(res.warnings)}")
        for w in res.warnings:
            print(f"  WARNING: {w}")


def parser() -> argparse.ArgumentParser:
    """The script's options (also what :func:`child_argv` forwards)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaigns", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=100)
    ap.add_argument("--runs", type=int, default=27)
    ap.add_argument("--batches", type=int, default=3)
    ap.add_argument("--method", default="paper", choices=("paper", "ukf"))
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--model", default=None, help="model file (default: the shipped one)")
    ap.add_argument("--no-lobo", action="store_true")
    ap.add_argument("--hold-seen", type=int, default=0, metavar="K",
                    help="also hold out the last K runs of each calibration batch and report "
                         "them as runs of calibrated batches (default 0: today's protocols)")
    ap.add_argument("--tau-prior", type=float, nargs=2, default=None, metavar=("MEDIAN", "LOG_SD"),
                    help="LogNormal prior of the batch sd of log kappa, instead of the default "
                         "(a sensitivity study)")
    ap.add_argument("--batches-param", default="default",
                    choices=("default", "centred", "noncentred"),
                    help="batch offsets' parameterisation (default: the model's)")
    ap.add_argument("--chain-method", default="sequential",
                    choices=("sequential", "vectorized"),
                    help="numpyro's MCMC chain_method (sequential: the fits share compiled "
                         "samplers; vectorized: each fit compiles its own)")
    ap.add_argument("--isolate", action="store_true",
                    help="each campaign in a fresh process (a long study's one process grew to "
                         "5.5 GB on the 2-core box and was OOM-killed), its rows and fits kept in "
                         "WORKDIR/parts/ so a rerun resumes; needs --workdir")
    ap.add_argument("--part-out", default=None, help=argparse.SUPPRESS)  # --isolate's children
    ap.add_argument("--timing", metavar="CAMPAIGN", default=None)
    ap.add_argument("--timing-reps", type=int, default=2)
    ap.add_argument("--out", default=None, help="CSV of every held-out prediction")
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0]] + (argv or sys.argv[1:])))
    enable_compilation_cache()  # an entry point: as the endostate command does
    if args.timing:
        timing(args.timing, args)
        return 0
    if args.isolate:
        if not args.workdir:
            ap.error("--isolate needs --workdir (where the campaigns and their parts are kept)")
        t_all = time.perf_counter()
        rows, fits = run_isolated(args)
        print(summarise(rows, fits))
        print(f"\nworkdir {args.workdir}; total {time.perf_counter() - t_all:.0f} s (one process "
              f"a campaign); method {args.method}; {args.chains} chains x {args.draws} draws after "
              f"{args.warmup} warmup")
        if args.out:
            rows.to_csv(args.out, index=False)
        return 0
    model = load_model(args.model)
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="eval_removal_"))
    workdir.mkdir(parents=True, exist_ok=True)
    rows, fits = [], []
    samplers: dict = {}  # compiled samplers, reused by every fit of this study
    t_all = time.perf_counter()
    for k in range(args.campaigns):
        seed = args.seed0 + k
        t = time.perf_counter()
        root = campaign(workdir, seed, args.runs, args.batches, model)
        feats = campaign_features(read_campaign(root), model, method=args.method)
        truth = read_table(root / "truth" / "runs_truth.csv")
        rem = json.loads((root / "truth" / "removal_params.json").read_text())
        t_prep = time.perf_counter() - t
        fits_of = plans(feats["batch"].astype(str).to_numpy(), not args.no_lobo, args.hold_seen)
        for j, (protocol, cal) in enumerate(fits_of):
            held, draws, info = fit_and_predict(feats, cal, model, args, seed * 10 + j, samplers)
            rows.append(evaluate(held, draws, truth, rem, feats.loc[cal], protocol, seed))
            fits.append(dict(info, protocol=protocol, seed=seed))
        last = pd.DataFrame(fits[-len(fits_of):])
        print(f"campaign {seed}: prepared in {t_prep:.0f} s, {len(fits_of)} fits "
              f"({last['seconds'].sum():.0f} s, divergences {int(last['divergences'].sum())}, "
              f"max R-hat {last['r_hat_max'].max():.3f})", flush=True)
    rows = pd.concat(rows, ignore_index=True)
    fits = pd.DataFrame(fits)
    if args.part_out:  # a child of --isolate: its campaign's rows and fits, written atomically
        tmp = Path(args.part_out + ".tmp")
        with open(tmp, "wb") as f:
            pickle.dump((rows, fits), f)
        os.replace(tmp, args.part_out)
        return 0
    print(summarise(rows, fits))
    print(f"\nworkdir {workdir}; total {time.perf_counter() - t_all:.0f} s; method {args.method}; "
          f"{args.chains} chains x {args.draws} draws after {args.warmup} warmup")
    if args.out:
        rows.to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
