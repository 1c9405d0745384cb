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

    python benchmarks/eval_removal.py [--campaigns 10] [--seed0 100] [--method paper]
        [--chains 4 --draws 1000 --warmup 1000] [--workdir DIR] [--no-lobo]
        [--tau-prior MEDIAN LOG_SD]   # a sensitivity study of the batch-spread prior
        [--chain-method sequential|vectorized]
    python benchmarks/eval_removal.py --timing CAMPAIGN   # calibration time, cached features

Simulated campaigns are kept in --workdir (default a temporary folder) and
reused when they exist, so a rerun skips the simulation and the features.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax
import numpy as np
import pandas as pd
from scipy import optimize

import endostate  # noqa: F401  (float64)
from endostate.calibrate.features import campaign_features, theta_columns
from endostate.calibrate.fit import calibrate_campaign, diagnostics_table, fit_features
from endostate.calibrate.model import draw_from_posterior, model_data, new_batch_ids, predict_draws
from endostate.io import read_campaign, read_table
from endostate.parallel import enable_compilation_cache
from endostate.params import load_model
from endostate.physics import removal as rm
from endostate.sim.world import simulate_campaign

PAPER_MAPE = 20.6


def campaign(workdir: Path, seed: int, runs: int, batches: int, model) -> Path:
    root = workdir / f"campaign_{seed}"
    if not (root / "truth" / "runs_truth.csv").is_file():
        simulate_campaign(root, n_runs=runs, n_batches=batches, seed=seed, model_path=model,
                          progress=False)
    return root


def point_mass_mg(feats: pd.DataFrame, log_kappa_b: np.ndarray, lam: np.ndarray,
                  alpha1: float, beta1: float) -> np.ndarray:
    """Deterministic DESIGN 5 mass from run features (exact hinge on the angle quantiles)."""
    th = np.deg2rad(feats[theta_columns()].to_numpy(float))
    p_t = np.asarray(rm.transmission_power_w(th, np.array([alpha1, 0.0]),
                                             np.array([beta1, beta1])))
    e_t = feats["duration_s"].to_numpy(float) * p_t.mean(-1)
    bands = feats[[f"band_power{h + 1}_n2" for h in range(len(lam))]].to_numpy(float)
    p_cell = np.asarray(rm.chatter_fraction(bands, lam))
    e_s = np.asarray(rm.useful_energy_j(feats["e_tot_j"].to_numpy(float), e_t, p_cell))
    return np.exp(log_kappa_b) * e_s


def paper_style_fit(cal: pd.DataFrame, held: pd.DataFrame) -> np.ndarray:
    """Least squares in log mass of (kappa, lambda_2, lambda_3, alpha_1, beta_1) on the
    calibration runs (one kappa for all batches), started at the prior medians."""
    y = np.log(np.maximum(cal["mass_obs_mg"].to_numpy(float), 0.05))

    def unpack(x):
        return x[0], np.array([1.0, np.exp(x[1]), np.exp(x[2])]), np.exp(x[3]), x[4]

    def resid(x):
        lk, lam, a1, b1 = unpack(x)
        m = point_mass_mg(cal, np.full(len(cal), lk), lam, a1, b1)
        return np.log(np.maximum(m, 1e-6)) - y

    x0 = np.array([np.log(0.16), 0.0, np.log(12.0), np.log(0.014), 92.5])
    fit = optimize.least_squares(resid, x0, bounds=([-6, -3, 0, -8, 60], [2, 3, 5, -1, 130]))
    lk, lam, a1, b1 = unpack(fit.x)
    return point_mass_mg(held, np.full(len(held), lk), lam, a1, b1)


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


def evaluate(held: pd.DataFrame, draws: np.ndarray, truth: pd.DataFrame, rem: dict,
             cal: pd.DataFrame, protocol: str, seed: int) -> pd.DataFrame:
    tr = truth.set_index("run_id").loc[held["run_id"]]
    m_true = tr["mass_true_mg"].to_numpy(float)
    lo50, hi50 = np.quantile(draws, [0.25, 0.75], axis=0)
    lo90, hi90 = np.quantile(draws, [0.05, 0.95], axis=0)
    lam = np.asarray(rem["chatter_lambda"], float)
    kb = np.log(np.array([rem["kappa_batch_mg_per_j"][str(b)] for b in held["batch"]]))
    oracle_feat = point_mass_mg(held, kb, lam, rem["transmission_alpha_w"][0],
                                rem["transmission_beta_deg"][0])
    oracle_true = tr["kappa_mg_per_j"].to_numpy(float) * tr["e_s_j"].to_numpy(float)
    return pd.DataFrame({
        "seed": seed, "protocol": protocol, "run_id": held["run_id"].to_numpy(),
        "batch": held["batch"].to_numpy(), "mass_true_mg": m_true,
        "median_mg": np.median(draws, axis=0),
        "in50": (m_true >= lo50) & (m_true <= hi50), "in90": (m_true >= lo90) & (m_true <= hi90),
        "pit": np.mean(draws < m_true, axis=0),
        "paper_fit_mg": paper_style_fit(cal, held), "paper_table3_mg": held["paper_mass_mg"],
        "oracle_features_mg": oracle_feat, "oracle_true_energy_mg": oracle_true})


def mape(pred: np.ndarray, true: np.ndarray) -> float:
    keep = true > 0
    return float(100 * np.mean(np.abs(pred[keep] - true[keep]) / true[keep]))


def summarise(rows: pd.DataFrame, fits: pd.DataFrame) -> str:
    out = []
    for protocol, r in rows.groupby("protocol", sort=False):
        t = r["mass_true_mg"].to_numpy()
        n = len(r)
        f = fits.loc[fits["protocol"] == protocol]
        ape = 100 * np.abs(r["median_mg"] - t) / t
        out.append(f"\n== {protocol}: {r['seed'].nunique()} campaigns, {n} held-out runs, "
                   f"{len(f)} fits ==")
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
        out.append(f"fits: max R-hat {f['r_hat_max'].max():.4f}, min bulk ESS "
                   f"{f['ess_bulk_min'].min():.0f}, min tail ESS {f['ess_tail_min'].min():.0f}, "
                   f"divergences {int(f['divergences'].sum())} in total "
                   f"({int((f['divergences'] > 0).sum())} fits with any); seconds per fit: "
                   f"median {f['seconds'].median():.1f}, max {f['seconds'].max():.1f}")
    return "\n".join(out)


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


def main(argv=None) -> int:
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
    ap.add_argument("--timing", metavar="CAMPAIGN", default=None)
    ap.add_argument("--timing-reps", type=int, default=2)
    ap.add_argument("--out", default=None, help="CSV of every held-out prediction")
    args = ap.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0]] + (argv or sys.argv[1:])))
    enable_compilation_cache()  # an entry point: as the endostate command does
    if args.timing:
        timing(args.timing, args)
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
        batch = feats["batch"].astype(str).to_numpy()
        names = list(dict.fromkeys(batch))
        plans = [("paper protocol (calibrate b1, predict b2-b3)", batch == names[0])]
        if not args.no_lobo:
            plans += [("leave one batch out", batch != b) for b in names]
        for j, (protocol, cal) in enumerate(plans):
            held, draws, info = fit_and_predict(feats, cal, model, args, seed * 10 + j, samplers)
            rows.append(evaluate(held, draws, truth, rem, feats.loc[cal], protocol, seed))
            fits.append(dict(info, protocol=protocol, seed=seed))
        last = pd.DataFrame(fits[-len(plans):])
        print(f"campaign {seed}: prepared in {t_prep:.0f} s, {len(plans)} fits "
              f"({last['seconds'].sum():.0f} s, divergences {int(last['divergences'].sum())}, "
              f"max R-hat {last['r_hat_max'].max():.3f})", flush=True)
    rows = pd.concat(rows, ignore_index=True)
    fits = pd.DataFrame(fits)
    print(summarise(rows, fits))
    print(f"\nworkdir {workdir}; total {time.perf_counter() - t_all:.0f} s; method {args.method}; "
          f"{args.chains} chains x {args.draws} draws after {args.warmup} warmup")
    if args.out:
        rows.to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
