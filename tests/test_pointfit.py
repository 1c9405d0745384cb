"""The paper-style point fit (endostate.calibrate.pointfit) on noise-free synthetic features."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from endostate.calibrate.features import theta_columns
from endostate.calibrate.pointfit import fit_point_model, point_mass_mg, predict_point
from endostate.physics import removal as rm

TRUE = {"kappa": 0.23, "lam": np.array([1.0, 1.4, 18.0]), "alpha": 0.021, "beta": 88.0}


def _features(n: int, seed: int) -> pd.DataFrame:
    """Runs with presets spread as the world's (bend 95-150 deg, 1-5 N, harder at larger
    bends as operators press, ~30 s)."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(95.0, 150.0, n)
    q = np.sort(centre[:, None] + rng.normal(0.0, 2.0, (n, len(theta_columns()))), axis=1)
    force = (1.0 + 4.0 * (centre - 95.0) / 55.0) * rng.uniform(0.8, 1.0, n)
    duration = rng.uniform(25.0, 35.0, n)
    # E_tot ~ mu F v T with v = pi 3 mm 5000 rpm / 60 = 0.785 m/s
    e_tot = force * 0.785 * duration * rng.uniform(0.8, 1.1, n)
    p1 = rng.uniform(0.5, 2.0, n)
    df = pd.DataFrame(q, columns=theta_columns())
    df["duration_s"] = duration
    df["e_tot_j"] = e_tot
    df["band_power1_n2"] = p1
    df["band_power2_n2"] = p1 * rng.uniform(0.05, 1.0, n)
    df["band_power3_n2"] = p1 * rng.uniform(0.001, 0.05, n)
    return df


def test_point_mass_is_design5_by_hand():
    f = _features(5, 1)
    th = f[theta_columns()].to_numpy()
    e_t = f["duration_s"].to_numpy() * np.mean(TRUE["alpha"] * np.maximum(th - TRUE["beta"], 0),
                                               axis=1)
    b = f[["band_power1_n2", "band_power2_n2", "band_power3_n2"]].to_numpy()
    p_cell = 1 - b[:, 0] / (b * TRUE["lam"]).sum(1)
    want = TRUE["kappa"] * np.maximum(f["e_tot_j"].to_numpy() - e_t, 0) * (1 - p_cell)
    got = point_mass_mg(f, TRUE["kappa"], TRUE["lam"], TRUE["alpha"], TRUE["beta"])
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # a kappa per run scales each run
    k = np.linspace(0.1, 0.3, 5)
    np.testing.assert_allclose(point_mass_mg(f, k, TRUE["lam"], TRUE["alpha"], TRUE["beta"]),
                               want * k / TRUE["kappa"], rtol=1e-12)
    assert np.allclose(np.asarray(rm.chatter_fraction(b, TRUE["lam"])), p_cell)


def test_fit_recovers_known_parameters_without_noise():
    cal = _features(40, 2)
    cal["mass_obs_mg"] = point_mass_mg(cal, TRUE["kappa"], TRUE["lam"], TRUE["alpha"],
                                       TRUE["beta"])
    assert cal["mass_obs_mg"].min() > 0.5  # every run removes something: no floor in play
    fit = fit_point_model(cal)
    assert fit.success and fit.n_runs == 40
    # noise-free data: the least squares reaches the truth (tolerances: optimiser's
    # termination, far below the 5-20 % run scatter a real fit sees)
    assert fit.rms_log < 1e-6
    assert fit.kappa_mg_per_j == pytest.approx(TRUE["kappa"], rel=1e-3)
    np.testing.assert_allclose(fit.chatter_lambda, TRUE["lam"], rtol=1e-3)
    assert fit.transmission_alpha_w == pytest.approx(TRUE["alpha"], rel=1e-3)
    assert fit.transmission_beta_deg == pytest.approx(TRUE["beta"], abs=0.05)
    new = _features(10, 3)
    np.testing.assert_allclose(predict_point(fit, new),
                               point_mass_mg(new, TRUE["kappa"], TRUE["lam"], TRUE["alpha"],
                                             TRUE["beta"]), rtol=1e-4)


def test_fit_drops_unweighed_runs_and_refuses_none():
    cal = _features(30, 4)
    cal["mass_obs_mg"] = point_mass_mg(cal, TRUE["kappa"], TRUE["lam"], TRUE["alpha"],
                                       TRUE["beta"])
    with_nan = cal.copy()
    with_nan.loc[::3, "mass_obs_mg"] = np.nan
    fit = fit_point_model(with_nan)
    assert fit.n_runs == 20
    assert fit.kappa_mg_per_j == pytest.approx(TRUE["kappa"], rel=1e-3)
    cal["mass_obs_mg"] = np.nan
    with pytest.raises(ValueError, match="no weighed run"):
        fit_point_model(cal)
