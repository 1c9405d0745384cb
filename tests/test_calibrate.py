"""Removal calibration (DESIGN 5, issue 4): features, priors, recovery, coverage, bad input.

Statistical checks use fixed seeds, so they are deterministic; each states the
nominal level and the tolerance it allows. The MCMC runs are small (2 chains)
to keep the file well under two minutes; the full-size criteria (R-hat,
ESS, time) are in benchmarks/eval_removal.py.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings

import jax
import numpy as np
import pandas as pd
import pytest
from scipy import stats

from endostate import io
from endostate.calibrate import features as feat
from endostate.calibrate.fit import calibrate_campaign, compile_fit, fit_features
from endostate.calibrate.model import (ModelConfig, Priors, default_config, draw_from_posterior,
                                       energies, model_data, new_batch_ids, predict_draws,
                                       removal_model)
from endostate.calibrate.predict import (OUTPUT_COLUMNS, posterior_predictive, predict_campaign,
                                         read_posterior)
from endostate.sim.features import draw_removal_truth, simulate_features, truth_draw
from endostate.errors import EndostateInputError
from endostate.params import load_model
from endostate.physics import removal as rm
from endostate.sim.world import WorldConfig, batch_assignment, simulate_campaign

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("calibrate")

FS = 1000.0


# --- features ----------------------------------------------------------------

def _constant_run(theta_deg=120.0, force_n=2.0, sd_f=0.05, sd_th=0.4, amps=(0.4, 0.1, 0.02),
                  rpm_true=5030.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(12000) / FS
    fcell = 1.0 + 0.05 * rng.normal(size=t.size)
    for h, a in enumerate(amps):
        fcell += a * np.sin(2 * np.pi * (h + 1) * rpm_true / 60 * t + h)
    log = io.SensorLog(t_s=t, delta_mm=np.zeros_like(t), fcell_n=fcell,
                       cam_x_mm=np.full_like(t, np.nan), cam_y_mm=np.full_like(t, np.nan),
                       cam_theta_deg=np.full_like(t, np.nan))
    table = pd.DataFrame({"t_s": t, "force_n": force_n, "force_n_sd": sd_f,
                          "tip_theta_deg": theta_deg, "tip_theta_deg_sd": sd_th})
    run = {"grind_start_s": 1.0, "grind_end_s": 11.0, "spindle_rpm": 5000.0,
           "tool_diameter_mm": 3.0}
    return log, table, run


def test_run_features_of_a_constant_run(model):
    log, table, run = _constant_run()
    f = feat.run_features(log, table, run, model)
    rpm = f["spindle_rpm_used"]
    assert abs(rpm - 5030.0) < 3.0  # the spindle speed comes from the spectrum
    v = np.pi * 0.003 * rpm / 60
    gamma = np.deg2rad(30.0)
    mu = 1.2 * np.cos(gamma - 0.815)
    assert f["duration_s"] == pytest.approx(10.0)
    assert f["e_tot_j"] == pytest.approx(mu * 2.0 * v * 10.0, rel=1e-9)
    assert f["e_tot_force_sd_j"] == pytest.approx(mu * v * 0.05 * 10.0, rel=1e-9)
    assert f["e_tot_dtheta_j_per_deg"] == pytest.approx(
        -1.2 * np.sin(gamma - 0.815) * 2.0 * v * 10.0 * np.pi / 180, rel=1e-9)
    assert f["theta_sd_deg"] == pytest.approx(0.4)
    q = [f[c] for c in feat.theta_columns()]
    np.testing.assert_allclose(q, 120.0)
    bands = np.array([f[c] for c in feat.band_columns(3)[0]])
    se = np.array([f[c] for c in feat.band_columns(3)[1]])
    true = 0.5 * np.array([0.4, 0.1, 0.02]) ** 2
    assert np.all(np.abs(bands - true) < 4 * se + 0.01 * true), (bands, se)
    # the paper's Table 3 prediction, recomputed
    e_t = 0.08 * 30.0 * 10.0
    p_cell = float(rm.chatter_fraction(np.array(bands), np.array([1.0, 0.9, 20.0])))
    assert f["paper_mass_mg"] == pytest.approx(1.3e-3 * max(f["e_tot_j"] - e_t, 0) * (1 - p_cell))


def test_time_weighted_theta_quantiles_reproduce_transmission_energy(model):
    """E_t from the K quantiles equals the exact window integral for a ramp of angles."""
    t = np.arange(0, 10.0, 1e-3)
    theta = 90.0 + 4.0 * t  # 90 .. 130 deg
    w = feat.window_weights(t, 1.5, 8.5)
    q = feat.weighted_quantiles(theta, w, feat.N_THETA_POINTS)
    alpha, beta = np.array([0.02, 0.0]), np.array([100.0, 100.0])
    exact = float(rm.transmission_energy_j(t, np.deg2rad(theta), 1.5, 8.5, alpha, beta))
    approx = 7.0 * float(np.mean(rm.transmission_power_w(np.deg2rad(q), alpha, beta)))
    assert approx == pytest.approx(exact, rel=2e-3)


def test_window_outside_log_is_one_clear_error(model):
    log, table, run = _constant_run()
    run = dict(run, grind_end_s=20.0)
    with pytest.raises(EndostateInputError, match="outside the log"):
        feat.run_features(log, table, run, model, where="runs.csv: row 1")


@pytest.fixture(scope="module")
def tiny_campaign(tmp_path_factory):
    """A tiny simulated campaign (6 short runs, 2 batches); r06 left unweighed."""
    root = tmp_path_factory.mktemp("tiny") / "camp"
    simulate_campaign(root, n_runs=6, n_batches=2, seed=11,
                      config=WorldConfig(duration_scale=0.1), progress=False)
    runs = pd.read_csv(root / "runs.csv")
    runs.loc[5, ["mass_before_g", "mass_after_g"]] = np.nan
    runs.to_csv(root / "runs.csv", index=False)
    return root


def _copy(src, tmp_path, name="c"):
    dst = tmp_path / name
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".endostate_cache", "*.nc"))
    return dst


def test_features_at_campaign_stride_match_every_sample(tiny_campaign, model):
    """Run features from the UKF table at CAMPAIGN_STRIDE agree with every-sample ones:
    energies (E_tot, and E_t, which is what the angle quantiles are for) within
    0.5 %, E_tot within 5 % of its own filter sd, and the angle quantiles on
    average within a tenth of the angle sd the features carry (theta_sd_deg:
    the model shifts every quantile by a common offset of that sd; the
    extreme quantiles of a noisy 1 kHz series move more when thinned)."""
    from endostate.estimate.run import CAMPAIGN_STRIDE, filter_log

    camp = io.read_campaign(tiny_campaign)
    row = camp.runs.iloc[0]
    log = io.read_log(tiny_campaign / str(row["log"]))
    full = feat.run_features(log, filter_log(log, model, smooth=True).table, row, model)
    strided = feat.run_features(log, filter_log(log, model, smooth=True,
                                                output_stride=CAMPAIGN_STRIDE).table, row, model)
    assert CAMPAIGN_STRIDE > 1
    for k in ("e_tot_j", "paper_e_t_j"):
        assert abs(strided[k] - full[k]) <= 5e-3 * abs(full[k]), (k, strided[k], full[k])
    assert abs(strided["e_tot_j"] - full["e_tot_j"]) <= 0.05 * full["e_tot_sd_j"]
    diffs = [abs(strided[k] - full[k]) for k in feat.theta_columns(feat.N_THETA_POINTS)]
    assert np.mean(diffs) <= 0.1 * full["theta_sd_deg"], (np.mean(diffs), full["theta_sd_deg"])


def test_features_cache_reuse_and_invalidation(tiny_campaign, tmp_path, model, monkeypatch):
    root = _copy(tiny_campaign, tmp_path)
    camp = io.read_campaign(root)
    calls = []
    real = feat.filter_table

    def counting(log, m, method="ukf"):
        calls.append(method)
        return real(log, m, method)

    monkeypatch.setattr(feat, "filter_table", counting)
    first = feat.campaign_features(camp, model, method="paper")
    assert len(calls) == 6
    assert len(list(feat.cache_folder(root).glob("r0?.paper.*.parquet"))) == 6
    again = feat.campaign_features(camp, model, method="paper")
    assert len(calls) == 6  # all from the cache
    pd.testing.assert_frame_equal(first, again)
    assert again["mass_obs_mg"].isna().sum() == 1
    # a changed log recomputes that run only
    log = io.read_log(root / "logs" / "r02.parquet")
    io.write_log(log._replace(fcell_n=log.fcell_n + 0.01), root / "logs" / "r02.parquet")
    changed = feat.campaign_features(camp, model, method="paper")
    assert len(calls) == 7
    assert changed.loc[1, "log_sha256"] != first.loc[1, "log_sha256"]
    assert len(list(feat.cache_folder(root).glob("r02.*"))) == 1  # the stale file went
    # another model file recomputes everything
    other = tmp_path / "other.toml"
    other.write_text(model.path.read_text() + "\n# another model\n")
    feat.campaign_features(camp, load_model(other), method="paper")
    assert len(calls) == 13


def test_unknown_filter_method_is_refused_before_any_work(tiny_campaign, tmp_path, model):
    camp = io.read_campaign(_copy(tiny_campaign, tmp_path))
    with pytest.raises(EndostateInputError, match="unknown method 'kalman'"):
        feat.campaign_features(camp, model, method="kalman")
    assert not (camp.root / feat.CACHE_DIR).exists()


# --- the model at feature level ----------------------------------------------

def test_features_of_the_generator_reproduce_its_truth(model):
    """With no filter error, the model's energies at the true parameters are the
    simulator's true ones: the simulator draws through the model's own predictive."""
    truth_p = draw_removal_truth(np.random.default_rng(4), 2)
    f, truth = simulate_features(5, truth_p, 20, 2, force_sd_n=0.0, theta_sd_deg=0.0,
                                 band_rel_se=0.0)
    data = model_data(f, ["b1", "b2"], 3, 1e-4)
    e_tot, e_t, p_cell = energies(data, np.asarray(truth_p.chatter_lambda),
                                  np.asarray(truth_p.transmission_alpha_w),
                                  np.asarray(truth_p.transmission_beta_deg))
    np.testing.assert_allclose(np.asarray(e_tot), truth["e_tot_j"], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(e_t), truth["e_t_j"], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(p_cell), truth["p_cell"], rtol=1e-12)
    kappa = np.asarray(truth_p.kappa_batch_mg_per_j)[[int(b[1:]) - 1 for b in f["batch"]]]
    np.testing.assert_allclose(truth["kappa_mg_per_j"], kappa, rtol=1e-12)
    # the weighings read the true mass to the scale's resolution (0.1 mg each)
    assert np.all(np.abs(f["mass_obs_mg"] - truth["mass_true_mg"]) <= 0.2 + 1e-9)


def test_feature_simulator_spreads_runs_as_the_world():
    """One batch-assignment rule: the world's (7 runs in 5 batches: 2, 2, 1, 1, 1)."""
    truth_p = draw_removal_truth(np.random.default_rng(0), 5)
    f, _ = simulate_features(0, truth_p, 7, 5)
    assert list(f["batch"]) == [f"b{b + 1}" for b in batch_assignment(7, 5)]
    assert list(f["batch"]) == ["b1", "b1", "b2", "b2", "b3", "b4", "b5"]


def test_feature_simulator_latent_errors_are_standard_normal():
    """The true energies sit at features + z sd with z ~ N(0, 1), as the model says:
    (E_tot,true - E_tot) / sd over 400 runs (no angle error, so only the force
    term) has mean within 4 standard errors (0.2) of 0 and sd within 0.15 of 1
    (the sd of a sample sd of 400 normals is 0.035)."""
    truth_p = draw_removal_truth(np.random.default_rng(1), 4)
    f, truth = simulate_features(3, truth_p, 400, 4, theta_sd_deg=0.0)
    z = (truth["e_tot_j"] - f["e_tot_j"]) / f["e_tot_force_sd_j"]
    assert abs(z.mean()) < 0.2 and abs(z.std() - 1.0) < 0.15, (z.mean(), z.std())


@pytest.mark.parametrize("centred", [False, True])
def test_batch_offsets_are_the_hierarchy(centred):
    """The batch mean, ZeroSumNormal offsets and kappa_pop given the mean are an exact
    change of coordinates: under the prior, z_b = (log kappa_b - log kappa_pop) / tau
    are independent N(0, 1), centred or not. 20,000 prior draws, 3 batches: each
    z_b's mean within 0.05 of 0, variance within 0.07 of 1 and pairwise
    correlations within 0.05 of 0 (each about 5 standard errors: 0.007, 0.014, 0.007)."""
    from numpyro.infer import Predictive

    truth_p = draw_removal_truth(np.random.default_rng(0), 3)
    f, _ = simulate_features(1, truth_p, 9, 3)
    data = model_data(f, ["b1", "b2", "b3"], 3, 1e-4)
    config = default_config(data, 3, centred_batches=centred)
    assert config.centred_batches == centred
    prior = Predictive(removal_model, num_samples=20000)(
        jax.random.PRNGKey(1), data, config, Priors(), observe=False)
    assert ("batch_offset" if centred else "batch_z") in prior
    z = ((np.asarray(prior["log_kappa_batch"])
          - np.log(np.asarray(prior["kappa_pop_mg_per_j"]))[:, None])
         / np.asarray(prior["batch_sd_log_kappa"])[:, None])
    assert np.all(np.abs(z.mean(0)) < 0.05), z.mean(0)
    assert np.all(np.abs(z.var(0) - 1.0) < 0.07), z.var(0)
    corr = np.corrcoef(z.T)[np.triu_indices(3, 1)]
    assert np.all(np.abs(corr) < 0.05), corr


def test_predictive_energies_masses_and_batches():
    """predict_draws: mass = kappa E_s exp(scatter) for every draw and run, E_s from
    its own E_tot, E_t, P_cell; a seen batch's runs get its kappa; unseen runs with
    one new-batch id share a fresh kappa, other ids get another."""
    truth_p = draw_removal_truth(np.random.default_rng(2), 2)
    f, _ = simulate_features(2, truth_p, 8, 2)
    f["batch"] = ["b1", "b1", "b1", "b1", "new_a", "new_a", "new_b", "new_b"]
    data = model_data(f, ["b1"], 3, 1e-4)
    draw = truth_draw(truth_p._replace(kappa_batch_mg_per_j=truth_p.kappa_batch_mg_per_j[:1]))
    draw = jax.tree.map(lambda x: np.repeat(np.asarray(x), 50, axis=0), draw)
    config = ModelConfig(n_batches=1, n_harmonics=3)
    ids = new_batch_ids(f["batch"], ["b1"])
    assert list(ids) == [0, 0, 0, 0, 0, 0, 1, 1]
    out = jax.tree.map(np.asarray, predict_draws(jax.random.PRNGKey(0), draw, data, config,
                                                 new_batch_ids=ids))
    assert out.mass_mg.shape == (50, 8)
    np.testing.assert_allclose(out.mass_mg, out.kappa_mg_per_j * out.e_s_j
                               * np.exp(out.log_run_scatter), rtol=1e-12)
    np.testing.assert_allclose(out.e_s_j, np.maximum(out.e_tot_j - out.e_t_j, 0)
                               * (1 - out.p_cell), rtol=1e-12)
    k = out.kappa_mg_per_j
    np.testing.assert_allclose(k[:, :4], truth_p.kappa_batch_mg_per_j[0], rtol=1e-12)
    assert np.all(k[:, 4] == k[:, 5]) and np.all(k[:, 6] == k[:, 7])
    assert np.all(k[:, 4] != k[:, 6])
    # the filter's uncertainty: fresh energies a draw
    assert np.std(out.e_tot_j[:, 0]) > 0
    # deterministic in the key
    again = predict_draws(jax.random.PRNGKey(0), draw, data, config, new_batch_ids=ids)
    np.testing.assert_array_equal(np.asarray(again.mass_mg), out.mass_mg)


def test_prior_covers_design_ranges():
    """Prior predictive (20,000 draws): each DESIGN 6 range holds at least half the
    prior mass and each end lies inside the prior (at least 2 % beyond it), and
    the prior predictive mass of a typical run spans the masses those ranges give."""
    from numpyro.infer import Predictive

    truth_p = draw_removal_truth(np.random.default_rng(0), 3)
    f, _ = simulate_features(1, truth_p, 9, 3)
    data = model_data(f, ["b1", "b2", "b3"], 3, 1e-4)
    config = default_config(data, 3)
    prior = Predictive(removal_model, num_samples=20000)(
        jax.random.PRNGKey(0), data, config, Priors(), observe=False)
    kb = np.exp(np.asarray(prior["log_kappa_batch"]))
    ranges = {
        "kappa_pop": (np.asarray(prior["kappa_pop_mg_per_j"]), 0.05, 0.5),
        "kappa_batch": (kb.ravel(), 0.05, 0.5),
        "batch_sd": (np.asarray(prior["batch_sd_log_kappa"]), 0.02, 0.2),
        "lambda_2": (np.asarray(prior["chatter_lambda"])[:, 1], 0.5, 2.0),
        "lambda_3": (np.asarray(prior["chatter_lambda"])[:, 2], 5.0, 30.0),
        "alpha_1": (np.asarray(prior["transmission_alpha_w"])[:, 0], 0.005, 0.04),
        "beta_1": (np.asarray(prior["transmission_beta_deg"])[:, 0], 85.0, 100.0),
        "sigma_run": (np.asarray(prior["sigma_run"]), 0.05, 0.2),
    }
    for name, (x, lo, hi) in ranges.items():
        inside = np.mean((x >= lo) & (x <= hi))
        assert inside >= 0.5, (name, inside)
        assert np.mean(x < lo) >= 0.02 and np.mean(x > hi) >= 0.02, name
    # masses: kappa 0.05..0.5 times the run's true E_s must lie inside the
    # prior predictive's 1..99 % range
    obs = np.asarray(prior["mass_obs_mg"])  # (S, runs)
    q_lo, q_hi = np.quantile(obs, [0.01, 0.99], axis=0)
    med_es = np.median(np.asarray(prior["e_s_j"]), axis=0)
    assert np.all(q_lo < 0.05 * med_es) and np.all(q_hi > 0.5 * med_es)


# four campaigns of 40 runs in 4 batches of 10: calibrate on the first 9 runs of
# batches 1-3 (27 runs, the paper's campaign size), predict the last run of
# those batches and all of the unseen batch 4 (13 held-out runs a campaign)
N_RUNS, N_BATCHES, N_CAL = 40, 4, 9
# sequential chains: the fits of this module reuse one compiled sampler
CAL_DRAWS = dict(chains=2, draws=500, warmup=500, chain_method="sequential")
#: The reproducibility test's fits: bit-identity needs no long chains.
REPRO_DRAWS = dict(chains=2, draws=100, warmup=100, chain_method="sequential")


def _campaign(seed):
    truth_p = draw_removal_truth(np.random.default_rng(seed), N_BATCHES)
    f, truth = simulate_features(100 + seed, truth_p, N_RUNS, N_BATCHES)
    in_batch = f.groupby("batch").cumcount()
    cal = (f["batch"] != f"b{N_BATCHES}") & (in_batch < N_CAL)
    return truth_p, f, truth, cal.to_numpy()


def _fit(f, model, seed, samplers=None, draws=CAL_DRAWS):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_features(f, model, seed=seed, samplers=samplers, **draws)


@pytest.fixture(scope="module")
def samplers():
    """Compiled samplers shared by this module's fits (as a study would share them)."""
    return {}


def _calibration_runs(seed):
    truth_p, f, truth, cal = _campaign(seed)
    fcal = f.copy()
    fcal.loc[~cal, "mass_obs_mg"] = np.nan
    return fcal


@pytest.fixture(scope="module")
def feature_fits(model, samplers):
    out = []
    for seed in range(4):
        truth_p, f, truth, cal = _campaign(seed)
        idata, config, batches = _fit(_calibration_runs(seed), model, seed, samplers)
        out.append((truth_p, f, truth, cal, idata, config, batches))
    return out


# a fresh process: one fit of _calibration_runs(SEED) (its first N weighed runs of
# each batch), the posterior's sampled values to an npz
_FRESH_FIT = """
import sys, warnings
import numpy as np
sys.path.insert(0, {tests!r})
from test_calibrate import REPRO_DRAWS, _calibration_runs, _first_runs, _fit
from endostate.params import load_model
seed, per_batch, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
idata, _, _ = _fit(_first_runs(_calibration_runs(seed), per_batch), load_model(), seed,
                   draws=REPRO_DRAWS)
np.savez(out, **{{k: v.values for k, v in idata.posterior.data_vars.items()}})
"""


def _first_runs(fcal, per_batch):
    """The first ``per_batch`` weighed runs of each batch (the rest unweighed)."""
    out = fcal.copy()
    weighed = out["mass_obs_mg"].notna()
    rank = weighed.groupby(out["batch"]).cumsum()
    out.loc[weighed & (rank > per_batch), "mass_obs_mg"] = np.nan
    return out


def test_a_second_fit_of_another_run_count_matches_a_fresh_process(
        feature_fits, samplers, model, tmp_path, compile_log):
    """After the first fit of this module (27 weighed runs), in the same process
    and sharing its samplers, a fit of 18 runs (6 a batch: the same model
    switches, other shapes, shorter chains) against a fresh process that fits the 18 runs alone
    with the same seed. Same seed, same programs: the posteriors are bit-identical
    (so the tolerance is 0: any difference, such as inits shaped by the earlier
    fit, fails). Only the second fit is checked against a fresh process: it is
    the one an earlier fit could shape (the first fit follows only other tests'
    work, which the second follows too). The 18-run program is compiled ahead by
    compile_fit, from the run count and the config alone: the fit then compiles
    nothing."""
    seed = 0
    config27 = feature_fits[seed][5]
    assert compile_log(lambda: compile_fit(18, config27, samplers, **REPRO_DRAWS),
                       "jit(_fit)")[1]
    (idata18, config18, _), again = compile_log(
        lambda: _fit(_first_runs(_calibration_runs(seed), 6), model, seed, samplers,
                     draws=REPRO_DRAWS), "jit(_fit)")
    assert config18 == config27 and not again  # the sampler compiled ahead served it
    with pytest.raises(EndostateInputError, match="n_runs"):
        compile_fit(0, config27, samplers)
    assert idata18.posterior.sizes["run"] == 18
    script = tmp_path / "fresh_fit.py"
    script.write_text(_FRESH_FIT.format(tests=os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.run([sys.executable, str(script), str(seed), "6",
                           str(tmp_path / "fresh18.npz")],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:]
    fresh = np.load(tmp_path / "fresh18.npz")
    post = idata18.posterior
    assert set(fresh.files) == set(post.data_vars)
    for k in fresh.files:
        np.testing.assert_array_equal(post[k].values, fresh[k], err_msg=f"18 runs: {k}")


def _interval(x, level):
    return np.quantile(x, [(1 - level) / 2, (1 + level) / 2], axis=0)


def test_parameter_recovery(feature_fits):
    """True batch kappas, lambda_3 and alpha_1 against their 90 % posterior intervals,
    4 campaigns of 27 weighed runs in 3 batches, truths drawn from DESIGN 6's ranges.

    A calibrated posterior misses each 90 % interval 10 % of the time, so fixed
    seeds alone would only pick which misses happen. The check: at most 5 of
    the 20 (campaign, quantity) pairs miss (2 expected; for independent checks
    P(6 or more) = 0.011, and the three batch kappas of a campaign miss
    together, which widens that), and the truths' mean posterior rank lies in
    [0.3, 0.7] (0.5 expected, sd 0.065 for independent checks), so a bias in
    kappa or along the kappa-alpha-lambda ridge fails it.
    """
    ranks = []
    for truth_p, f, truth, cal, idata, config, batches in feature_fits:
        post = idata.posterior
        kb = np.exp(post["log_kappa_batch"].values.reshape(-1, len(batches)))
        for j, b in enumerate(batches):
            ranks.append(np.mean(kb[:, j] < truth_p.kappa_batch_mg_per_j[int(b[1:]) - 1]))
        ranks.append(np.mean(post["chatter_lambda"].values[..., 2] < truth_p.chatter_lambda[2]))
        ranks.append(np.mean(post["transmission_alpha_w"].values[..., 0]
                             < truth_p.transmission_alpha_w[0]))
    ranks = np.array(ranks)
    misses = int(np.sum((ranks < 0.05) | (ranks > 0.95)))
    assert len(ranks) == 20
    assert misses <= 5, ranks.round(3)
    assert 0.3 <= ranks.mean() <= 0.7, ranks.round(3)


def test_heldout_predictive_coverage(feature_fits, model):
    """Held-out runs (seen and unseen batches) inside the 50 % and 90 % predictive
    intervals: 4 campaigns x 13 runs = 52. Tolerance: the two-sided 99.9 %
    binomial interval for 56 independent runs (the runs of one campaign share
    its posterior, which widens the real spread, so this is a loose check of
    gross miscalibration, not a precise one)."""
    hits50 = hits90 = n = 0
    for truth_p, f, truth, cal, idata, config, batches in feature_fits:
        held = f.loc[~cal].reset_index(drop=True)
        data = model_data(held, batches, 3, 1e-4)
        draws = predict_draws(jax.random.PRNGKey(7), draw_from_posterior(idata.posterior), data,
                              config, new_batch_ids=new_batch_ids(held["batch"], batches))
        m = np.asarray(draws.mass_mg)
        true = truth.loc[~cal, "mass_true_mg"].to_numpy()
        lo50, hi50 = _interval(m, 0.5)
        lo90, hi90 = _interval(m, 0.9)
        hits50 += int(np.sum((true >= lo50) & (true <= hi50)))
        hits90 += int(np.sum((true >= lo90) & (true <= hi90)))
        n += len(true)
    assert n == 52
    for hits, p in ((hits50, 0.5), (hits90, 0.9)):
        lo, hi = stats.binom.ppf([0.0005, 0.9995], n, p)
        assert lo <= hits <= hi, (p, hits, n, lo, hi)


# --- the commands end to end on a tiny simulated campaign --------------------

@pytest.fixture(scope="module")
def calibrated(tiny_campaign, tmp_path_factory):
    out = tmp_path_factory.mktemp("post") / "posterior.nc"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = calibrate_campaign(tiny_campaign, out=out, chains=2, draws=200, warmup=200,
                                    method="paper", progress=False)
    return result, out


def test_calibrate_writes_posterior_and_diagnostics(calibrated):
    result, out = calibrated
    assert out.is_file() and result.path == out
    idata, attrs = read_posterior(out, load_model().fingerprint)
    for group in ("posterior", "sample_stats", "prior", "observed_data", "constant_data"):
        assert group in idata.groups(), group
    assert json.loads(attrs["batch_names"]) == ["b1", "b2"]
    assert attrs["method"] == "paper"
    assert list(result.diagnostics.columns) == ["variable", "size", "r_hat_max",
                                                "ess_bulk_min", "ess_tail_min"]
    assert "kappa_pop_mg_per_j" in set(result.diagnostics["variable"])
    assert len(result.features) == 5 and result.bfmi.shape == (2,)
    # 2 chains of 200 draws cannot reach ESS 400: the warning must say so
    assert any("ESS below 400" in w for w in result.warnings)
    assert "divergences:" in result.format()


def test_predict_every_run(calibrated, tiny_campaign, tmp_path):
    _, post = calibrated
    out = tmp_path / "pred.csv"
    table = predict_campaign(tiny_campaign, post, out=out)
    assert list(table.columns) == OUTPUT_COLUMNS
    assert (table["flag"] == "").all()
    assert list(table["run_id"]) == [f"r0{i}" for i in range(1, 7)]
    back = pd.read_csv(out)
    assert list(back.columns) == OUTPUT_COLUMNS and len(back) == 6
    for p in ("mass_", "expected_mass_"):
        assert np.all(table[f"{p}q05_mg"] <= table[f"{p}q50_mg"])
        assert np.all(table[f"{p}q50_mg"] <= table[f"{p}q95_mg"])
        assert np.all(table[f"{p}sd_mg"] > 0)
    # the predictive interval carries the run scatter: wider than the mean's
    assert np.all(table["mass_sd_mg"] > table["expected_mass_sd_mg"])
    # deterministic for the same posterior and seed
    pd.testing.assert_frame_equal(table, predict_campaign(tiny_campaign, post,
                                                          out=tmp_path / "again.csv"))


def test_report_energies_and_masses_come_from_the_same_draws(calibrated, tiny_campaign, model):
    """The report's energies are those behind its masses, draw by draw: with E_s from
    the report's E_tot, E_t and P_cell, expected mass / E_s is the draw's own
    kappa_b exp(sigma^2 / 2) (posterior draws in chain-major order), and the
    predictive's mass is kappa E_s exp(scatter) exactly; the masses are those of
    endostate predict's table (same seed). A reordered key split fails this."""
    from endostate.report.build import predictive_draws

    _, post = calibrated
    idata, attrs = read_posterior(post, model.fingerprint)
    features = feat.campaign_features(io.read_campaign(tiny_campaign), model, method="paper")
    pred = predictive_draws(features, idata, attrs, 1e-4, seed=3)
    e_s = np.maximum(pred.e_tot_j - pred.e_t_j, 0.0) * (1.0 - pred.p_cell)
    draw = draw_from_posterior(idata.posterior)
    batch = [json.loads(attrs["batch_names"]).index(str(b)) for b in features["batch"]]
    factor = np.exp(np.asarray(draw.log_kappa_batch)[:, batch]
                    + 0.5 * np.asarray(draw.sigma_run)[:, None] ** 2)
    ok = e_s > 0
    assert ok.mean() > 0.9
    np.testing.assert_allclose(pred.expected_mass_mg[ok] / e_s[ok], factor[ok], rtol=1e-10)
    full = jax.tree.map(np.asarray, posterior_predictive(features, idata, attrs, 1e-4, seed=3))
    np.testing.assert_array_equal(full.mass_mg, pred.mass_mg)
    np.testing.assert_allclose(pred.mass_mg, full.kappa_mg_per_j * e_s
                               * np.exp(full.log_run_scatter), rtol=1e-10)
    from endostate.calibrate.predict import predict_features

    table = predict_features(features, idata, attrs, 1e-4, seed=3)
    np.testing.assert_allclose(table["mass_q50_mg"], np.quantile(pred.mass_mg, 0.5, axis=0))


def test_compile_predictive_compiles_what_the_predictive_then_runs(calibrated, tiny_campaign,
                                                                   model, compile_log):
    """compile_predictive (from the run count and the posterior alone) compiles the
    program posterior_predictive then runs for that many runs: the call compiles
    nothing. (Three runs: a count no other test predicts, so the first compile is
    this test's.)"""
    from endostate.calibrate.predict import compile_predictive

    _, post = calibrated
    idata, attrs = read_posterior(post, model.fingerprint)
    features = feat.campaign_features(io.read_campaign(tiny_campaign), model,
                                      method="paper").iloc[:3]
    assert compile_log(lambda: compile_predictive(3, idata, attrs), "predict_draws")[1]
    assert not compile_log(lambda: posterior_predictive(features, idata, attrs, 1e-4, seed=3),
                           "predict_draws")[1]
    with pytest.raises(EndostateInputError, match="n_runs"):
        compile_predictive(0, idata, attrs)


def test_posterior_from_another_model_or_format(calibrated, tiny_campaign, tmp_path):
    _, post = calibrated
    other = tmp_path / "other.toml"
    other.write_text(load_model().path.read_text().replace(
        'mu_amplitude = { value = 1.2,', 'mu_amplitude = { value = 1.3,'))
    with pytest.raises(EndostateInputError, match="another model file") as err:
        predict_campaign(tiny_campaign, post, out=tmp_path / "p.csv", model_path=other)
    assert "\n" not in str(err.value)
    import arviz as az

    idata = az.from_netcdf(str(post))
    idata.posterior.attrs["posterior_format"] = "endostate-removal-posterior/0"
    old = tmp_path / "old.nc"
    idata.to_netcdf(str(old), engine="h5netcdf")
    with pytest.raises(EndostateInputError, match="posterior format"):
        predict_campaign(tiny_campaign, old, out=tmp_path / "p.csv")
    with pytest.raises(EndostateInputError, match="not found"):
        predict_campaign(tiny_campaign, tmp_path / "none.nc", out=tmp_path / "p.csv")
    assert not (tmp_path / "p.csv").exists()


def _edit_runs(root, fn):
    runs = pd.read_csv(root / "runs.csv")
    fn(runs)
    runs.to_csv(root / "runs.csv", index=False)


def test_bad_inputs_are_one_clear_line(tiny_campaign, tmp_path):
    # no weighed run
    root = _copy(tiny_campaign, tmp_path, "none")
    _edit_runs(root, lambda r: r.__setitem__("mass_before_g", np.nan) or
               r.__setitem__("mass_after_g", np.nan))
    with pytest.raises(EndostateInputError, match="no weighed run") as err:
        calibrate_campaign(root, progress=False, method="paper")
    assert "\n" not in str(err.value)
    # a missing log
    root = _copy(tiny_campaign, tmp_path, "missing")
    (root / "logs" / "r03.parquet").unlink()
    with pytest.raises(EndostateInputError, match="r03.*not found"):
        calibrate_campaign(root, progress=False, method="paper")
    # mass_after above mass_before
    root = _copy(tiny_campaign, tmp_path, "heavier")

    def heavier(r):
        r.loc[1, "mass_after_g"] = r.loc[1, "mass_before_g"] + 0.001
    _edit_runs(root, heavier)
    with pytest.raises(EndostateInputError, match="mass_after_g .* above"):
        calibrate_campaign(root, progress=False, method="paper")
    assert not (root / "posterior.nc").exists()
