"""benchmarks/eval_monitor.py's study design and its counts (issue 11), small.

The script is imported from its path (it is not part of the package). Every
statistical check uses a fixed seed (deterministic) and states its nominal
level and the tolerance with its reason.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from endostate.calibrate.model import model_data
from endostate.sim.features import draw_removal_truth, simulate_features

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "eval_monitor.py"
_spec = importlib.util.spec_from_file_location("eval_monitor", _PATH)
ev = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ev)


def _stops(hit: np.ndarray) -> pd.DataFrame:
    """(C, m) hits as stops: campaign c, batch j (each stop its own batch)."""
    c, m = hit.shape
    return pd.DataFrame({"campaign": np.repeat(np.arange(c), m), "batch": np.tile(np.arange(m), c),
                         "reached": hit.ravel()})


def test_design_effect_is_exact_for_whole_clusters_and_one_for_single_trials():
    # every cluster all hit or all missed: the sandwich variance is p(1-p)/(C-1),
    # so the design effect is m C / (C - 1) exactly
    x = np.array([1, 1, 0, 1, 1, 1, 0, 1, 1, 1], bool)
    hit = np.repeat(x[:, None], 12, axis=1)
    assert ev.cluster_design_effect(hit.ravel(), np.repeat(np.arange(10), 12)) == \
        pytest.approx(12 * 10 / 9, rel=1e-12)
    # one trial a cluster: k_c - p n_c = x_c - p, so C/(C-1) sum (x - p)^2 / C^2 /
    # (p(1-p)/C) = C/(C-1) exactly
    assert ev.cluster_design_effect(x, np.arange(10)) == pytest.approx(10 / 9, rel=1e-12)
    assert np.isnan(ev.cluster_design_effect(np.ones(5, bool), np.arange(5)))


def test_reach_summary_binomial_is_clopper_pearson_and_n_eff_shrinks_with_clustering():
    hit = np.ones((10, 12), bool)
    hit[np.arange(10), np.arange(10)] = False     # 10 misses, one in each of 10 campaigns
    r = ev.reach_summary(_stops(hit), n_boot=200)
    ref = stats.binomtest(110, 120).proportion_ci(0.95, method="exact")
    assert (r["n"], r["k"], r["campaigns"], r["batches"]) == (120, 110, 10, 120)
    assert r["binom_lo"] == pytest.approx(ref.low, abs=1e-12)
    assert r["binom_hi"] == pytest.approx(ref.high, abs=1e-12)
    # every campaign has the same share: no between-campaign variance, deff 0 -> n_eff = n
    assert r["deff_campaign"] == pytest.approx(0.0, abs=1e-12)
    assert r["n_eff_campaign"] == 120
    assert (r["boot_lo"], r["boot_hi"]) == pytest.approx((110 / 120, 110 / 120))
    # all 10 misses in one campaign: a design effect well above 1, a wider interval
    hit2 = np.ones((10, 12), bool)
    hit2[0, :10] = False
    r2 = ev.reach_summary(_stops(hit2), n_boot=200)
    assert r2["deff_campaign"] > 5 and r2["n_eff_campaign"] < 24
    assert r2["campaign_hi"] - r2["campaign_lo"] > 2 * (r2["binom_hi"] - r2["binom_lo"])


def test_n_eff_interval_holds_its_level_where_the_binomial_one_does_not():
    """Level under clustering: 300 replications of 10 campaigns x 12 stops,
    each campaign's reach probability a beta draw of mean 0.9 and intra-class
    correlation 0.15 (design effect 1 + 11 x 0.15 = 2.65). Nominal 95 %. The
    binomial interval over stops then covers 0.9 in 0.82 of this seed's
    replications: the bound < 0.90 is 6 binomial sd (0.013 at 0.95 over 300)
    below nominal. The Clopper-Pearson interval at the campaign design
    effect's n_eff covers in 0.917: bound >= 0.88 (the effect is estimated from
    10 clusters, so somewhat under nominal; 0.88 is 5 sd below 0.95). Without
    clustering (intra-class 0) both cover in 0.977 / 0.980 (Clopper-Pearson is
    conservative at n = 120): bound [0.91, 0.99], 3 sd below 0.95 and the
    most a conservative interval can plausibly reach at this seed's count."""
    rng = np.random.default_rng(11)
    for icc, check in ((0.15, "clustered"), (0.0, "independent")):
        binom = n_eff = 0
        for _ in range(300):
            if icc > 0:
                a = 0.9 * (1 - icc) / icc
                p_c = rng.beta(a, a / 9, 10)
            else:
                p_c = np.full(10, 0.9)
            r = ev.reach_summary(_stops(rng.random((10, 12)) < p_c[:, None]), n_boot=50)
            binom += r["inside_binom"]
            n_eff += r["inside_campaign"]
        binom, n_eff = binom / 300, n_eff / 300
        if check == "clustered":
            assert binom < 0.90, binom
            assert n_eff >= 0.88, n_eff
        else:
            assert 0.91 <= binom <= 0.99, binom
            assert 0.91 <= n_eff <= 0.99, n_eff


def test_one_run_takes_one_run_and_keeps_the_scalar(model):
    truth = draw_removal_truth(np.random.default_rng(0), 3)
    f, _ = simulate_features(0, truth, 3, 3)
    data = model_data(f, ["b1", "b2", "b3"], model.removal.n_harmonics,
                      float(model.removal.scale_resolution_g))
    one = ev.one_run(data, 2)
    assert one.e_tot_j.shape == (1,) and one.theta_deg.shape == (1, data.theta_deg.shape[1])
    assert one.band_powers_n2.shape == (1, data.band_powers_n2.shape[1])
    assert float(one.e_tot_j[0]) == float(data.e_tot_j[2])
    assert int(one.batch_index[0]) == 2
    assert one.reading_sd_mg.shape == () and float(one.reading_sd_mg) == float(data.reading_sd_mg)


@pytest.mark.slow
def test_campaign_gives_every_new_run_its_own_batch_and_consistent_stops(model):
    """One tiny campaign without a fit (the prior's draws as the posterior, new
    batches only): the default design puts each new-batch run in its own batch,
    ``new_batches=2`` the earlier clustered one; each stop's numbers agree
    (true mass / target = 1 + overshoot, reached = mass >= target)."""
    rows = pd.DataFrame(ev.campaign(0, model, 3, 20, 2, "world", "prior"))
    assert (rows["kind"] == "new").all() and len(rows) == 3
    assert rows["batch"].tolist() == ["new0", "new1", "new2"]
    np.testing.assert_allclose(rows["mass_mg"] / rows["target_mg"], 1 + rows["overshoot"],
                               rtol=1e-12)
    assert (rows["reached"] == (rows["mass_mg"] >= rows["target_mg"])).all()
    assert np.isfinite(rows[["coupon_overshoot", "plan_shrink", "coupon_ess"]].to_numpy()).all()
    assert all(len(s) == 2 for s in rows["plan_sim_with"])
    old = pd.DataFrame(ev.campaign(0, model, 4, 20, 0, "world", "prior", new_batches=2))
    assert old["batch"].tolist() == ["new0", "new0", "new1", "new1"]
    assert "coupon_overshoot" not in old
