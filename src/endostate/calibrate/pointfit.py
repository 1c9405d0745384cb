"""The paper's deterministic removal model (DESIGN 5) fitted by least squares: a baseline.

The paper calibrated a point model: one kappa, the chatter weights and the
transmission loss fitted to the weighed workpieces, no batches, no
intervals. :func:`fit_point_model` does that on run features
(:func:`endostate.calibrate.features.campaign_features`): least squares in
log mass of

    log M_i = log(kappa E_s,i(lambda, alpha_1, beta_1)),

over (log kappa, log lambda_2..H, log alpha_1, beta_1), lambda_1 = 1 and
alpha_2 = 0 (the model's default), with E_s,i from the run's energy
features and the exact hinge of the transmission loss on the run's angle
quantiles (:func:`point_mass_mg`). It is the baseline that means something
on any world: the paper's model with its parameters refitted to the same
calibration runs the hierarchical model sees, not Table 3's printed numbers
(whose units do not transfer, DESIGN 5). :func:`predict_point` applies a fit
to other runs.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import optimize

from endostate.calibrate.features import theta_columns
from endostate.physics import removal as rm

#: Where the least squares starts: (kappa mg/J, lambda_2, lambda_3, ..., alpha_1 W/deg,
#: beta_1 deg); lambda_h for h > 3 starts at lambda_3's value.
START = (0.16, 1.0, 12.0, 0.014, 92.5)
#: Box of the search, on the fitted scale: log kappa, log lambda_2, log lambda_h (h >= 3),
#: log alpha_1, beta_1 (deg).
BOUNDS = {"log_kappa": (-6.0, 2.0), "log_lambda2": (-3.0, 3.0), "log_lambda_high": (0.0, 5.0),
          "log_alpha1": (-8.0, -1.0), "beta1_deg": (60.0, 130.0)}
#: Weighed masses below this (mg) are taken as this in the log (a weighing of ~0).
MASS_FLOOR_MG = 0.05


class PointFit(NamedTuple):
    """A least-squares fit of the deterministic model: its parameters and how it went.

    chatter_lambda: (H,) with lambda_1 = 1; rms_log: root mean square residual in
    log mass on the calibration runs; n_runs: how many runs it was fitted to.
    """

    kappa_mg_per_j: float
    chatter_lambda: np.ndarray
    transmission_alpha_w: float
    transmission_beta_deg: float
    rms_log: float
    n_runs: int
    success: bool


@jax.jit
def _mass_mg(theta_rad, duration_s, bands_n2, e_tot_j, kappa_mg_per_j, chatter_lambda,
             alpha_w, beta_deg):
    p_t = rm.transmission_power_w(theta_rad, jnp.stack([alpha_w, 0.0 * alpha_w]),
                                  jnp.stack([beta_deg, beta_deg]))
    e_t = duration_s * p_t.mean(-1)
    p_cell = rm.chatter_fraction(bands_n2, chatter_lambda)
    return kappa_mg_per_j * rm.useful_energy_j(e_tot_j, e_t, p_cell)


def point_mass_mg(features: pd.DataFrame, kappa_mg_per_j, chatter_lambda,
                  transmission_alpha_w: float, transmission_beta_deg: float) -> np.ndarray:
    """Deterministic DESIGN 5 mass (mg) of each run from its features: (R,).

    kappa_mg_per_j: scalar or (R,) (a batch kappa per run); chatter_lambda: (H,)
    weights of the band powers ``band_power1_n2..H``; the transmission loss
    alpha_1 (theta - beta_1)+ (W) averaged over the run's angle quantiles
    times its grinding time (alpha_2 = 0); E_s = max(E_tot - E_t, 0) (1 - P_cell).
    Jitted (one compile per number of runs and harmonics: the least squares
    evaluates it hundreds of times).
    """
    lam = np.asarray(chatter_lambda, float)
    k = np.broadcast_to(np.asarray(kappa_mg_per_j, float), (len(features),))
    return np.asarray(_mass_mg(*_arrays(features, len(lam)), k, lam, float(transmission_alpha_w),
                               float(transmission_beta_deg)))


def _arrays(features: pd.DataFrame, n_harmonics: int) -> tuple:
    """theta (R, K) rad, duration (R,) s, band powers (R, H) N^2, E_tot (R,) J."""
    return (np.deg2rad(features[theta_columns()].to_numpy(float)),
            features["duration_s"].to_numpy(float),
            features[[f"band_power{h + 1}_n2" for h in range(n_harmonics)]].to_numpy(float),
            features["e_tot_j"].to_numpy(float))


def _unpack(x: np.ndarray, n_harmonics: int):
    lam = np.concatenate([[1.0], np.exp(x[1:n_harmonics])])
    return float(np.exp(x[0])), lam, float(np.exp(x[n_harmonics])), float(x[n_harmonics + 1])


def fit_point_model(calibration: pd.DataFrame, n_harmonics: int = 3) -> PointFit:
    """Least squares in log mass of the deterministic model on the weighed runs.

    calibration: run features with ``mass_obs_mg`` (runs without a finite
    weighing are dropped); one kappa for every run (the paper's model has no
    batches). Starts at :data:`START` inside :data:`BOUNDS` (scipy's
    ``least_squares``, trust-region reflective). Predicted masses are floored at
    1e-6 mg in the log so that a run with no useful energy stays finite.
    """
    cal = calibration.loc[np.isfinite(calibration["mass_obs_mg"].to_numpy(float))]
    if len(cal) == 0:
        raise ValueError("fit_point_model: no weighed run to fit")
    y = np.log(np.maximum(cal["mass_obs_mg"].to_numpy(float), MASS_FLOOR_MG))
    h = int(n_harmonics)

    arrays = _arrays(cal, h)  # once: the residual runs hundreds of times

    def resid(x):
        k, lam, a1, b1 = _unpack(x, h)
        m = np.asarray(_mass_mg(*arrays, np.full(len(y), k), lam, a1, b1))
        return np.log(np.maximum(m, 1e-6)) - y

    lam0 = [START[1]] + [START[2]] * (h - 2)
    x0 = np.log([START[0]] + lam0 + [START[3]]).tolist() + [START[4]]
    b = BOUNDS
    lo = [b["log_kappa"][0], b["log_lambda2"][0]] + [b["log_lambda_high"][0]] * (h - 2) \
        + [b["log_alpha1"][0], b["beta1_deg"][0]]
    hi = [b["log_kappa"][1], b["log_lambda2"][1]] + [b["log_lambda_high"][1]] * (h - 2) \
        + [b["log_alpha1"][1], b["beta1_deg"][1]]
    fit = optimize.least_squares(resid, np.asarray(x0, float), bounds=(lo, hi))
    k, lam, a1, b1 = _unpack(fit.x, h)
    return PointFit(kappa_mg_per_j=k, chatter_lambda=lam, transmission_alpha_w=a1,
                    transmission_beta_deg=b1, rms_log=float(np.sqrt(np.mean(fit.fun ** 2))),
                    n_runs=len(cal), success=bool(fit.success))


def predict_point(fit: PointFit, features: pd.DataFrame) -> np.ndarray:
    """The fitted deterministic model's mass (mg) of each run of ``features``: (R,)."""
    return point_mass_mg(features, fit.kappa_mg_per_j, fit.chatter_lambda,
                         fit.transmission_alpha_w, fit.transmission_beta_deg)
