"""Does the monitor's stop rule hold its confidence? (issue 11, DESIGN 9)

Per simulated campaign (removal truth drawn from DESIGN 6's ranges,
:func:`endostate.sim.world.draw_removal_truth`, with 3 batches for the
calibration and one more batch for every new-batch run):

1. calibrate: NUTS (:func:`endostate.calibrate.fit.fit_features`) on 27
   weighed feature-level runs of one protocol (:func:`endostate.sim.features.simulate_features`);
2. grind new runs of seen batches and of new batches, each with a target
   drawn uniformly in 1-20 mg, stopped by the monitor's rule at confidence
   0.9: stop at the first time P(M >= target) >= 0.9 under the one predictive
   (:func:`endostate.monitor.kernel.predict_mass_draws`) given the run's
   features so far.

Independent new batches (the default, ``--new-batches 0``): every new-batch
run is the only run of its own new batch, a fresh kappa drawn from the
world's batch spread. The issue's binomial interval over stops assumes
independent stops; with several runs of one new batch (the earlier design,
4 new batches a campaign, still available as ``--new-batches 4``) the runs of
a batch share its kappa and so its error against the population's, and the
binomial interval over runs is too narrow (16 batches carried 160 stops).
Each new-batch run is predicted alone (one :func:`predict_mass_draws` call
a run, as the monitor calls it: its unseen batch is a new batch of its own).
Two dependences remain and are counted, not hidden: the runs of a campaign
share its posterior (kappa_pop, tau, sigma_run, ...: its error moves every
stop of the campaign), and the seen-batch runs share their batch's posterior
kappa (3 batches a campaign). So beside the binomial (Clopper-Pearson)
interval the tables give a bootstrap over whole campaigns and the design
effect of the cluster-robust variance (campaign clusters; for seen batches
also batch clusters), with the Clopper-Pearson interval at the effective
number of stops n / design effect.

Feature level (the per-stop cost is one predictive call): a run at a held
setting has features proportional to the time ground (energies, their
filter sds, the window; the angle points and band powers fixed), so every
predictive draw's mass is M(T) = T r, r its rate, and the rule stops at
T_stop = target / q_0.1(r) (exactly where the streaming monitor, whose status
is this predictive on these features, would; tests/test_monitor.py checks the
monitor's features and masses against the offline ones). The true removal at
the stop is r_true T_stop, r_true the simulated run's true rate (its batch
kappa, true energies, run scatter). The full streaming filter is not run
in the main study (its equality with the batch filter and the offline
features is tested; its speed is benchmarks/bench_monitor.py); ``--full-runs
N`` runs it instead on N full world runs of campaign 0 (:func:`full_runs`).

Reported: the share of stops whose true removal reaches the target, for seen
and new batches, with its binomial 95 % interval (Clopper-Pearson) and
whether 0.9 lies in it (the rule says P(reach) >= 0.9 at the stop; with
a continuous predictive the first time it reaches 0.9 it equals 0.9, so the
share should be 0.9); the overshoot M / target - 1 (median, 90th percentile)
against a fixed-time rule from the point model (the paper's deterministic
chain, DESIGN 5, with the posterior-median parameters: stop at target /
r_point); and, for new batches, the overshoot with one coupon of the run's
batch ground and weighed first (the posterior reweighted by that weighing,
:func:`endostate.monitor.plan.coupon_value`'s method) against what
``plan`` predicts for that run's setting (each run's coupon from its own new
batch; the comparison's intervals resample whole campaigns).

    python benchmarks/eval_monitor.py --campaigns 10 --runs 12
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import stats

from endostate.calibrate.fit import fit_features
from endostate.calibrate.model import (Priors, default_config, draw_from_samples, model_data,
                                       removal_model)
from endostate.monitor import plan as P
from endostate.monitor.kernel import Posterior, predict_mass, predict_mass_draws
from endostate.params import load_model
from endostate.sim.features import draw_removal_truth, simulate_features
from endostate.sim.world import WorldConfig
from endostate.validation.coverage import prior_truth

CONF = 0.9
SEEN_BATCHES = 3
NEW_BATCHES = 0      # new batches a campaign; 0: one a new-batch run (independent stops)
N_CAL = 27
VARS = ("kappa_pop_mg_per_j", "batch_sd_log_kappa", "log_kappa_batch", "chatter_lambda",
        "transmission_alpha_w", "transmission_beta_deg", "sigma_run")


def posterior_of(idata, config, batches) -> Posterior:
    post = idata.posterior
    samples = {v: np.asarray(post[v].values).reshape((-1,) + post[v].shape[2:]) for v in VARS}
    return Posterior(draw_from_samples(samples), config, list(batches))


def per_second(f: pd.DataFrame, truth: pd.DataFrame):
    """Features and true mass of 1 s of grinding (every term is proportional to time)."""
    f = f.copy()
    dur = f["duration_s"].to_numpy()
    for c in ("e_tot_j", "e_tot_force_sd_j", "e_tot_dtheta_j_per_deg"):
        f[c] = f[c] / dur
    f["duration_s"] = 1.0
    return f, truth["mass_true_mg"].to_numpy() / dur, truth["e_s_j"].to_numpy() / dur


def wq(x, w, p):
    o = np.argsort(x)
    c = np.cumsum(w[o])
    return np.interp(p, c / c[-1], x[o])


def campaign_truth(seed: int, model, truth_from: str, rng, n_new: int):
    """The campaign's removal truth: DESIGN 6's ranges (``world``,
    :func:`draw_removal_truth`) or one draw of the calibration's own prior
    (``prior``, :func:`endostate.validation.coverage.prior_truth`: the NumPyro
    model's priors as calibrate/model.py defines them, so this follows any
    change there). Batches: SEEN_BATCHES seen, then ``n_new`` new."""
    truth = draw_removal_truth(rng, SEEN_BATCHES + n_new)
    if truth_from == "world":
        return truth
    # the prior needs the features' shapes only (a calibration campaign's)
    shapes, _ = simulate_features(2000 + seed, truth._replace(
        kappa_batch_mg_per_j=np.asarray(truth.kappa_batch_mg_per_j)[:SEEN_BATCHES]), N_CAL,
        SEEN_BATCHES)
    return prior_truth(jax.random.PRNGKey(5000 + seed), shapes, model,
                       SEEN_BATCHES + n_new)


def prior_posterior(model, f_cal: pd.DataFrame, n_draws: int, seed: int) -> Posterior:
    """n_draws of the calibration's prior (calibrate/model.py's removal_model and
    Priors, nothing observed) as a Posterior over the batches b1..b3: the
    posterior of a calibration that saw nothing. With worlds drawn from the same
    prior (``--truth prior``) the predictive is calibrated by construction, so
    any gap between plan's predicted coupon shrink and the measured one is the
    machinery's, not a prior-world mismatch (``--posterior prior``)."""
    from numpyro.infer import Predictive

    names = [f"b{b + 1}" for b in range(SEEN_BATCHES)]
    data = model_data(f_cal, names, model.removal.n_harmonics,
                      float(model.removal.scale_resolution_g))
    config = default_config(data, SEEN_BATCHES)
    smp = Predictive(removal_model, num_samples=n_draws)(jax.random.PRNGKey(7000 + seed), data,
                                                         config, Priors(), observe=False)
    samples = {v: np.asarray(smp[v]) for v in VARS}
    return Posterior(draw_from_samples(samples), config, names)


def one_run(data, i: int):
    """Run i of ``data`` alone (a ModelData of one run)."""
    r = data.e_tot_j.shape[0]
    return jax.tree_util.tree_map(lambda a: a[i:i + 1] if a.ndim and a.shape[0] == r else a,
                                  data)


def campaign(seed: int, model, n_runs: int, draws: int, n_coupons: int,
             truth_from: str = "world", posterior_from: str = "fit",
             new_batches: int = NEW_BATCHES) -> list[dict]:
    """One campaign's stops (one dict a stop). ``new_batches`` <= 0: every
    new-batch run its own new batch (the default); k > 0: the n_runs new-batch
    runs spread over k new batches (the earlier, clustered design).
    ``n_coupons`` 0 skips the coupon comparison."""
    rng = np.random.default_rng(1000 + seed)
    n_new = n_runs if new_batches <= 0 else int(new_batches)
    truth = campaign_truth(seed, model, truth_from, rng, n_new)
    kappa = np.asarray(truth.kappa_batch_mg_per_j)
    cal_truth = truth._replace(kappa_batch_mg_per_j=kappa[:SEEN_BATCHES])
    f_cal, _ = simulate_features(2000 + seed, cal_truth, N_CAL, SEEN_BATCHES)
    kinds = (("seen", kappa[:SEEN_BATCHES], SEEN_BATCHES),
             ("new", kappa[SEEN_BATCHES:], n_new))
    if posterior_from == "prior":
        post, div, batches = prior_posterior(model, f_cal, 2 * draws, seed), 0, None
        kinds = kinds[1:]     # (a seen batch's kappa is not learnt: new batches only)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            idata, config, batches = fit_features(f_cal, model, chains=2, draws=draws,
                                                  warmup=draws, seed=seed)
        post = posterior_of(idata, config, batches)
        div = int(np.asarray(idata.sample_stats["diverging"]).sum())
    one_s = WorldConfig(duration_scale=1.0 / 30.0)
    rows = []
    for kind, kap, nb in kinds:
        f, tr = simulate_features(3000 + 10 * seed + (kind == "new"),
                                  truth._replace(kappa_batch_mg_per_j=kap), n_runs, nb,
                                  config=one_s)
        f, r_true, e_s_true = per_second(f, tr)
        bidx = np.array([int(b[1:]) - 1 for b in f["batch"]])
        names = batches if kind == "seen" else []
        f["batch"] = [batches[i] if kind == "seen" else f"new{i}" for i in bidx]
        data = model_data(f, names, model.removal.n_harmonics,
                          float(model.removal.scale_resolution_g))
        if kind == "seen":
            rate = np.asarray(predict_mass_draws(jax.random.PRNGKey(seed), post.draw, data,
                                                 post.config))      # (S, R) mg per s
        else:
            # one call a run, as the monitor makes it: the run's unseen batch is a
            # new batch of its own (predict_mass puts a call's unseen runs in one)
            rate = np.stack([np.asarray(predict_mass_draws(
                jax.random.PRNGKey(100_000 + 1000 * seed + i), post.draw, one_run(data, i),
                post.config)) for i in range(n_runs)], axis=1)
        target = rng.uniform(1.0, 20.0, n_runs)
        q10 = np.quantile(rate, 1 - CONF, axis=0)
        t_stop = target / q10
        r_point = P.point_rate(post, data)
        for i in range(n_runs):
            row = {"campaign": seed, "kind": kind, "target_mg": target[i],
                   "tau_true": float(truth.log_kappa_batch_sd),
                   "tau_post_mean": float(np.mean(np.asarray(post.draw.batch_sd_log_kappa))),
                   "stop_s": t_stop[i], "mass_mg": r_true[i] * t_stop[i],
                   "reached": bool(r_true[i] * t_stop[i] >= target[i]),
                   "overshoot": r_true[i] / q10[i] - 1.0,
                   "fixed_overshoot": r_true[i] / r_point[i] - 1.0,
                   "fixed_reached": bool(r_true[i] >= r_point[i]), "divergences": div,
                   "batch": str(f["batch"].iloc[i])}
            rows.append(row)
        if kind == "new" and n_coupons > 0:
            _coupons(rows[-n_runs:], post, model, f, data, r_true, e_s_true, kap[bidx],
                     float(truth.sigma_run), target, rng, seed, n_coupons)
    return rows


def _coupons(rows, post, model, f, data, r_true, e_s_true, kappa_true, sigma_true, target,
             rng, seed, n_coupons):
    """For each new-batch run: one coupon of its batch ground at its setting for
    the plan's median time and weighed; the stop with the reweighted posterior;
    and plan's prediction of the overshoot with and without a coupon."""
    sigma = np.asarray(post.draw.sigma_run)
    rates, exp_logs = [], []
    for i in range(len(rows)):
        # each run's batch made explicit as its own new batch (its own z per draw)
        draw = P.new_batch_draw(post, 1000 * seed + i)
        b = draw.log_kappa_batch.shape[1] - 1
        d_i = one_run(data, i)
        d_i = d_i._replace(batch_index=jnp.full_like(d_i.batch_index, b))
        out = predict_mass(jax.random.PRNGKey(200_000 + 1000 * seed + i), draw, d_i,
                           post.config)
        rates.append(np.asarray(out.mass_mg)[:, 0])
        exp_logs.append(np.log(np.asarray(out.expected_mass_mg)[:, 0]) - 0.5 * sigma ** 2)
    rate = np.stack(rates, axis=1)                         # (S, R) per s, explicit batch
    exp_log_rate = np.stack(exp_logs, axis=1)
    read = np.sqrt(2) * float(model.removal.scale_resolution_g) * 1000 / np.sqrt(12)
    res = float(model.removal.scale_resolution_g) * 1000
    for i, row in enumerate(rows):
        t_c = target[i] / np.median(rate[:, i])
        true_c = kappa_true[i] * e_s_true[i] * t_c * np.exp(sigma_true * rng.standard_normal())
        obs = max(true_c + read * rng.standard_normal(), res / 2)
        logw = (-0.5 * ((np.log(obs) - (exp_log_rate[:, i] + np.log(t_c))) / sigma) ** 2
                - np.log(sigma))
        w = np.exp(logw - logw.max())
        q10 = wq(rate[:, i], w, 1 - CONF)
        row["coupon_overshoot"] = r_true[i] / q10 - 1.0
        row["coupon_reached"] = bool(r_true[i] >= q10)
        row["coupon_ess"] = float(w.sum() ** 2 / np.sum(w ** 2))
        setting = P.Setting(float(f["theta_mean_deg"].iloc[i]), float(f["force_mean_n"].iloc[i]),
                            float(f["spindle_rpm_used"].iloc[i]))
        bands = np.array([f[f"band_power{h + 1}_n2"].iloc[i]
                          for h in range(model.removal.n_harmonics)])
        cv = P.coupon_value(model, post, setting, float(target[i]), CONF,
                            shares=(bands / bands[0])[None, :] if bands[0] > 0 else None,
                            n_coupons=n_coupons, seed=1000 * seed + i)
        row["plan_overshoot_without"] = cv["overshoot_without"]
        row["plan_overshoot_with"] = cv["overshoot_with"]
        row["plan_shrink"] = cv["shrink"]
        # plan's simulated realised overshoots (its worlds: the posterior predictive)
        row["plan_sim_without"] = cv["sim_overshoot_without"]
        row["plan_sim_with"] = cv["sim_overshoot_with"]


def full_runs(model, n_runs: int, draws: int, seed: int = 0) -> pd.DataFrame:
    """The streaming monitor itself (filter, features, predictive) on n_runs
    full synthetic-world runs (DESIGN 6, 35 s at 1 kHz) of one campaign's world,
    calibrated at feature level as above; half of seen batches, half each of
    a new batch of its own. Targets: a uniform 30-80 % of the run's true total removal (a 30 s
    run removes 0.3-15 mg, so a 1-20 mg target would often be out of reach).
    Grinding start from the contact rule. The true removal at the stop is the
    world's (DESIGN 5 over [grind start, stop] from the true angle, force and
    chatter amplitudes, the batch kappa and the run's scatter)."""
    from endostate.monitor.run import Monitor
    from endostate.sim.world import draw_world, simulate_run, true_energies

    rng = np.random.default_rng(1000 + seed)
    n_new = max(n_runs // 2, 1)   # every new-batch run (the odd ones) its own batch
    truth = draw_removal_truth(rng, SEEN_BATCHES + n_new)
    kappa = np.asarray(truth.kappa_batch_mg_per_j)
    f_cal, _ = simulate_features(2000 + seed, truth._replace(
        kappa_batch_mg_per_j=kappa[:SEEN_BATCHES]), N_CAL, SEEN_BATCHES)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata, config, batches = fit_features(f_cal, model, chains=2, draws=draws, warmup=draws,
                                              seed=seed)
    post = posterior_of(idata, config, batches)
    cfg = WorldConfig()
    world = draw_world(seed, model, SEEN_BATCHES + n_new, cfg)._replace(removal=truth)
    out = []
    for i in range(n_runs):
        b = i % SEEN_BATCHES if i % 2 == 0 else SEEN_BATCHES + i // 2
        sim = simulate_run(5000 + 100 * seed + i, world, b, cfg)
        target = float(rng.uniform(0.3, 0.8) * sim.mass_true_mg)
        mon = Monitor(model, post, target, batch=batches[b] if b < SEEN_BATCHES else None)
        log, n = sim.log, sim.log.t_s.shape[0]
        camera = log.camera  # (T, 3), stacked from the columns at each access: once here
        for lo in range(0, n, 1000):
            mon.push(log.t_s[lo:lo + 1000], log.delta_mm[lo:lo + 1000],
                     log.fcell_n[lo:lo + 1000], camera[lo:lo + 1000])
            if np.isfinite(mon.stop_s):
                break
        stop = mon.stop_s
        pr = sim.protocol
        if np.isfinite(stop) and stop <= pr.grind_end_s:
            tr = sim.truth
            e_s = true_energies(tr.t_s, tr.theta_rad, tr.force_n, tr.amplitude_n,
                                pr.grind_start_s, stop, pr.spindle_rpm, cfg.tool_diameter_mm,
                                world)[-1]
            mass = kappa[b] * e_s * float(np.exp(truth.sigma_run * pr.run_scatter_z))
        else:
            # no stop before the grinding ended: the run removed its whole mass
            mass = sim.mass_true_mg
        out.append({"run": i, "kind": "seen" if b < SEEN_BATCHES else "new",
                    "target_mg": target, "grind_start_s": pr.grind_start_s,
                    "detected_start_s": float(mon.state.grind_start_s), "stop_s": stop,
                    "grind_end_s": pr.grind_end_s,
                    "stopped_in_time": bool(np.isfinite(stop) and stop <= pr.grind_end_s),
                    "true_mass_at_stop_mg": mass, "reached": bool(mass >= target),
                    "overshoot": mass / target - 1.0})
        print(f"full run {i}: {out[-1]}", flush=True)
    return pd.DataFrame(out)


def clopper(k, n, level=0.95):
    a = (1 - level) / 2
    lo = stats.beta.ppf(a, k, n - k + 1) if k > 0 else 0.0
    hi = stats.beta.ppf(1 - a, k + 1, n - k) if k < n else 1.0
    return lo, hi


def cluster_design_effect(hit: np.ndarray, cluster: np.ndarray) -> float:
    """The design effect of a share over clustered trials: its cluster-robust
    (sandwich) variance, C / (C - 1) sum_c (k_c - p n_c)^2 / n^2 over the C
    clusters, divided by the binomial p (1 - p) / n. 1 for independent
    trials (in expectation), up to the cluster size when a cluster's trials
    all agree; NaN where p is 0 or 1 or there is one cluster."""
    hit = np.asarray(hit, float)
    n = hit.size
    p = hit.mean() if n else np.nan
    codes = pd.factorize(pd.Series(list(map(str, cluster))))[0]
    c = codes.max() + 1 if n else 0
    if c < 2 or not 0 < p < 1:
        return float("nan")
    k_c = np.bincount(codes, weights=hit)
    n_c = np.bincount(codes)
    var = c / (c - 1) * np.sum((k_c - p * n_c) ** 2) / n ** 2
    return float(var / (p * (1 - p) / n))


def cluster_bootstrap_share(hit: np.ndarray, cluster: np.ndarray, n_boot: int = 4000,
                            seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the share resampling whole clusters with
    replacement (``n_boot`` times, fixed seed: deterministic)."""
    hit = np.asarray(hit, float)
    codes = pd.factorize(pd.Series(list(map(str, cluster))))[0]
    k_c = np.bincount(codes, weights=hit)
    n_c = np.bincount(codes).astype(float)
    rng = np.random.default_rng(seed)
    pick = rng.integers(len(n_c), size=(n_boot, len(n_c)))
    share = k_c[pick].sum(1) / n_c[pick].sum(1)
    a = (1 - level) / 2
    return float(np.quantile(share, a)), float(np.quantile(share, 1 - a))


def reach_summary(d: pd.DataFrame, col: str = "reached", n_boot: int = 4000,
                  seed: int = 0) -> dict:
    """The share of ``d``'s stops with ``col`` true against CONF, counted
    four ways: binomial over stops (Clopper-Pearson, valid for independent
    stops), bootstrap over whole campaigns, and Clopper-Pearson at the
    effective number of stops n / design effect for campaign clusters and for
    batch clusters (campaign, batch). ``inside_*``: CONF in that interval."""
    hit = d[col].to_numpy(bool)
    k, n = int(hit.sum()), len(hit)
    camp = d["campaign"].to_numpy()
    batch = (d["campaign"].astype(str) + "/" + d["batch"].astype(str)).to_numpy()
    out = {"n": n, "k": k, "share": k / n if n else float("nan"),
           "campaigns": int(pd.Series(camp).nunique()), "batches": int(pd.Series(batch).nunique())}
    out["binom_lo"], out["binom_hi"] = clopper(k, n)
    out["boot_lo"], out["boot_hi"] = cluster_bootstrap_share(hit, camp, n_boot, seed)
    for name, cl in (("campaign", camp), ("batch", batch)):
        deff = cluster_design_effect(hit, cl)
        out[f"deff_{name}"] = deff
        n_eff = n / max(deff, 1.0) if np.isfinite(deff) else float(n)
        out[f"n_eff_{name}"] = n_eff
        lo, hi = clopper(out["share"] * n_eff, n_eff)
        out[f"{name}_lo"], out[f"{name}_hi"] = lo, hi
    for w in ("binom", "boot", "campaign", "batch"):
        out[f"inside_{w}"] = bool(out[f"{w}_lo"] <= CONF <= out[f"{w}_hi"])
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--campaigns", type=int, default=10)
    ap.add_argument("--runs", type=int, default=12, help="new runs per kind per campaign")
    ap.add_argument("--draws", type=int, default=500)
    ap.add_argument("--coupons", type=int, default=100,
                    help="plan's simulated coupons a run (0: no coupon comparison)")
    ap.add_argument("--new-batches", type=int, default=NEW_BATCHES,
                    help="new batches a campaign; 0 (default): one a new-batch run, so the "
                         "new-batch stops are independent given the campaign; k > 0: the "
                         "earlier design, the runs spread over k batches (clustered)")
    ap.add_argument("--out", default=None, help="CSV of every stop")
    ap.add_argument("--truth", choices=("world", "prior"), default="world",
                    help="removal truth: DESIGN 6's ranges (world) or the calibration's prior")
    ap.add_argument("--seed0", type=int, default=0, help="first campaign's seed")
    ap.add_argument("--posterior", choices=("fit", "prior"), default="fit",
                    help="NUTS on the campaign's weighed runs (fit), or the prior's draws "
                         "(no calibration: with --truth prior, a check of the machinery)")
    ap.add_argument("--full-runs", type=int, default=0,
                    help="only: the streaming monitor on this many full world runs")
    ap.add_argument("--tables", default=None, nargs="+",
                    help="only: print the tables of finished or partial studies (their --out "
                         ".pkl files, pooled: e.g. two --seed0 ranges)")
    args = ap.parse_args()
    if args.tables:
        return tables(pd.concat([pd.read_pickle(f) for f in args.tables], ignore_index=True),
                      args)
    model = load_model()
    if args.full_runs:
        d = full_runs(model, args.full_runs, args.draws)
        print(d.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
        print(f"reached {d['reached'].mean():.3f} of {len(d)} runs; stopped before the "
              f"grinding ended {d['stopped_in_time'].mean():.3f}; median overshoot "
              f"{100 * d['overshoot'].median():.1f} %")
        return
    t0 = time.perf_counter()
    rows = []
    for c in range(args.seed0, args.seed0 + args.campaigns):
        rows += campaign(c, model, args.runs, args.draws, args.coupons, args.truth,
                         args.posterior, args.new_batches)
        print(f"campaign {c}: {time.perf_counter() - t0:.0f} s", flush=True)
        if args.out:      # every campaign so far (plan's simulated worlds too): --tables
            pd.to_pickle(pd.DataFrame(rows), str(args.out) + ".pkl")
    df = pd.DataFrame(rows)
    if args.out:
        df.drop(columns=["plan_sim_without", "plan_sim_with"], errors="ignore").to_csv(
            args.out, index=False)
    tables(df, args)


def tables(df: pd.DataFrame, args) -> None:
    """The study's tables from its stops (one row a stop)."""
    nb = getattr(args, "new_batches", NEW_BATCHES)
    design = ("each new-batch run its own new batch" if nb <= 0
              else f"{nb} new batches a campaign")
    print(f"\n{df['campaign'].nunique()} campaigns ({args.truth} truth), {args.runs} runs per "
          f"kind each ({design}), posterior 2 x {args.draws} draws; divergences per fit: "
          f"{sorted(df.groupby('campaign')['divergences'].first().tolist())}\n")
    yn = lambda b: "yes" if b else "NO"  # noqa: E731
    print("| batch | stops (batches, campaigns) | reached (monitor, 0.9) | binomial 95 % | 0.9 "
          "inside | bootstrap over campaigns 95 % | inside | design effect campaign / batch | "
          "CP at n_eff (campaign) | inside |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind in ("seen", "new"):
        d = df[df["kind"] == kind]
        if d.empty:
            continue
        r = reach_summary(d)
        print(f"| {kind} | {r['n']} ({r['batches']}, {r['campaigns']}) | {r['share']:.3f} | "
              f"[{r['binom_lo']:.3f}, {r['binom_hi']:.3f}] | {yn(r['inside_binom'])} | "
              f"[{r['boot_lo']:.3f}, {r['boot_hi']:.3f}] | {yn(r['inside_boot'])} | "
              f"{r['deff_campaign']:.2f} / {r['deff_batch']:.2f} | "
              f"[{r['campaign_lo']:.3f}, {r['campaign_hi']:.3f}] (n_eff "
              f"{r['n_eff_campaign']:.0f}) | {yn(r['inside_campaign'])} |")
    print("\n| batch | median overshoot | 90th pct | fixed-time rule reached | its median "
          "overshoot | its 90th pct |")
    print("|---|---|---|---|---|---|")
    for kind in ("seen", "new"):
        d = df[df["kind"] == kind]
        if d.empty:
            continue
        print(f"| {kind} | {100 * d['overshoot'].median():.1f} % | "
              f"{100 * d['overshoot'].quantile(0.9):.1f} % | {d['fixed_reached'].mean():.3f} | "
              f"{100 * d['fixed_overshoot'].median():.1f} % | "
              f"{100 * d['fixed_overshoot'].quantile(0.9):.1f} % |")
    d = df[df["kind"] == "new"]
    if d.empty or "coupon_reached" not in d:
        return
    r = reach_summary(d, "coupon_reached")
    print(f"\nnew batches with one coupon weighed first: reached {r['share']:.3f} "
          f"[{r['binom_lo']:.3f}, {r['binom_hi']:.3f}] (bootstrap over campaigns "
          f"[{r['boot_lo']:.3f}, {r['boot_hi']:.3f}]), median overshoot "
          f"{100 * d['coupon_overshoot'].median():.1f} % (without "
          f"{100 * d['overshoot'].median():.1f} %), 90th pct "
          f"{100 * d['coupon_overshoot'].quantile(0.9):.1f} %; mean weights' ESS "
          f"{d['coupon_ess'].mean():.0f}; plan's stop-time interval shrink "
          f"{100 * d['plan_shrink'][np.isfinite(d['plan_shrink'])].mean():.0f} % (mean over "
          f"the {int(np.isfinite(d['plan_shrink']).sum())} runs where it is finite)")
    fin = (np.isfinite(d["overshoot"]) & np.isfinite(d["coupon_overshoot"])
           & np.isfinite(d["plan_overshoot_without"]) & np.isfinite(d["plan_overshoot_with"]))
    if not fin.all():
        print(f"({int((~fin).sum())} new-batch runs left out of the comparison: no finite stop "
              "or no finite plan overshoot there (a share of the draws' rate is 0, so some "
              "simulated stops are infinite))")
    print_coupon_comparison(d[fin])


def coupon_comparison(d: pd.DataFrame, n_boot: int = 2000, seed: int = 0,
                      cluster: tuple[str, ...] = ("campaign",)) -> pd.DataFrame:
    """The coupon's shrink of the overshoot (points), measured on the campaigns'
    new-batch runs against plan's prediction for the same runs and targets,
    for three statistics (rows):

    * ``diff of medians``: median over runs of the realised overshoot without
      minus with; plan: the same over its simulated worlds (every run's
      ``n_coupons`` simulated coupons pooled, :func:`endostate.monitor.plan.coupon_value`'s
      ``sim_overshoot_*``);
    * ``mean of differences``: mean over runs of (without - with), realised; plan:
      mean over the same runs of its simulated mean difference;
    * ``plan as reported``: the realised diff of medians against the mean over runs of
      plan's predictive median overshoot without - with (what BENCHMARKS first compared).

    The measured 95 % interval resamples whole clusters ``n_boot`` times:
    by default campaigns (every new-batch run of a campaign shares its
    posterior, and the realised shrink follows the campaign's true tau);
    ``("campaign", "batch")`` resamples new batches (the runs of one batch share
    its kappa; in the default one-run-a-batch design that is every run
    alone). Plan's side is resampled with the same clusters (its Monte-Carlo
    error over the simulated coupons is far smaller). ``paired`` is measured - predicted with its
    interval: 0 inside it means the prediction holds within Monte-Carlo error.
    """
    real_wo, real_w = d["overshoot"].to_numpy(float), d["coupon_overshoot"].to_numpy(float)
    sim_wo, sim_w = list(d["plan_sim_without"]), list(d["plan_sim_with"])
    plan_med = d["plan_overshoot_without"].to_numpy(float) - d["plan_overshoot_with"].to_numpy(
        float)

    def stats_of(idx):
        swo = np.concatenate([sim_wo[i] for i in idx])
        sw = np.concatenate([sim_w[i] for i in idx])
        ok = np.isfinite(swo) & np.isfinite(sw)
        return np.array([
            np.median(real_wo[idx]) - np.median(real_w[idx]),
            np.median(swo[ok]) - np.median(sw[ok]),
            np.mean(real_wo[idx] - real_w[idx]),
            np.mean([np.nanmean(sim_wo[i] - sim_w[i]) for i in idx]),
            np.median(real_wo[idx]) - np.median(real_w[idx]),
            np.mean(plan_med[idx])])

    clusters = d.groupby(list(cluster)).indices
    groups = [np.asarray(v) for v in clusters.values()]
    est = stats_of(np.arange(len(d)))
    rng = np.random.default_rng(seed)
    boot = np.array([stats_of(np.concatenate([groups[j] for j in rng.integers(
        len(groups), size=len(groups))])) for _ in range(n_boot)])
    rows = []
    for j, name in enumerate(("diff of medians", "mean of differences", "plan as reported")):
        m, p = est[2 * j], est[2 * j + 1]
        bm, bp = boot[:, 2 * j], boot[:, 2 * j + 1]
        rows.append({"statistic": name, "measured": 100 * m,
                     "measured_lo": 100 * np.quantile(bm, 0.025),
                     "measured_hi": 100 * np.quantile(bm, 0.975), "plan": 100 * p,
                     "paired": 100 * (m - p), "paired_lo": 100 * np.quantile(bm - bp, 0.025),
                     "paired_hi": 100 * np.quantile(bm - bp, 0.975)})
    return pd.DataFrame(rows)


def print_coupon_comparison(d: pd.DataFrame) -> None:
    n_cl = d.groupby(["campaign", "batch"]).ngroups
    for cluster, what in ((("campaign",), f"{d['campaign'].nunique()} campaigns"),
                          (("campaign", "batch"), f"{n_cl} new batches")):
        c = coupon_comparison(d, cluster=cluster)
        print(f"\novershoot shrink from one coupon (points), {len(d)} new-batch runs in {n_cl} "
              f"new batches; 95 % intervals resample whole {what}")
        print("| statistic | measured | its 95 % interval | plan predicted | measured - "
              "predicted | its 95 % interval | 0 inside |")
        print("|---|---|---|---|---|---|---|")
        for r in c.itertuples():
            print(f"| {r.statistic} | {r.measured:.1f} | [{r.measured_lo:.1f}, "
                  f"{r.measured_hi:.1f}] | {r.plan:.1f} | {r.paired:.1f} | [{r.paired_lo:.1f}, "
                  f"{r.paired_hi:.1f}] | {'yes' if r.paired_lo <= 0 <= r.paired_hi else 'NO'} |")
    print("\nper campaign: batch sd tau true / posterior mean; new-batch runs reaching the "
          "target without / with the coupon; shrink (diff of medians, points) measured / "
          "plan's simulated worlds")
    print("| campaign | tau true / posterior | reached without / with | shrink measured | "
          "plan |")
    print("|---|---|---|---|---|")
    for c, g in d.groupby("campaign"):
        swo = np.concatenate(list(g["plan_sim_without"]))
        sw = np.concatenate(list(g["plan_sim_with"]))
        ok = np.isfinite(swo) & np.isfinite(sw)
        print(f"| {c} | {g['tau_true'].iloc[0]:.3f} / {g['tau_post_mean'].iloc[0]:.3f} | "
              f"{g['reached'].mean():.2f} / {g['coupon_reached'].mean():.2f} | "
              f"{100 * (g['overshoot'].median() - g['coupon_overshoot'].median()):.1f} | "
              f"{100 * (np.median(swo[ok]) - np.median(sw[ok])):.1f} |")

if __name__ == "__main__":
    main()
