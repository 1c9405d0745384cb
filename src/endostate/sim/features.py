"""Feature-level synthetic campaigns: the removal model's own generative process.

Fast stand-in for the full synthetic world (:mod:`endostate.sim.world`) when only
the calibration is under test (parameter recovery, held-out coverage,
simulation-based calibration in the coverage issue): it draws run features
(window, angle history, force, chatter band powers, filter uncertainty) and
removed masses exactly as :mod:`.model` assumes, with the readings rounded to
the scale's resolution. No logs, no filter. The true parameters are the
world's :class:`~endostate.sim.world.RemovalTruth` (drawn by
:func:`~endostate.sim.world.draw_removal_truth` from DESIGN 6's ranges), and the
protocol and chatter follow the world's :class:`~endostate.sim.world.WorldConfig`.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
import pandas as pd

from endostate.calibrate.features import N_THETA_POINTS, band_columns, theta_columns
from endostate.physics import removal as rm
from endostate.sim.world import RemovalTruth, WorldConfig, chatter_share, draw_removal_truth

__all__ = ["RemovalTruth", "draw_removal_truth", "simulate_features", "numpy_rng"]


def numpy_rng(seed: Any) -> np.random.Generator:
    """A numpy Generator from an int, a numpy Generator or a JAX PRNG key."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (int, np.integer)):
        return np.random.default_rng(int(seed))
    key = jax.random.key_data(seed) if jax.dtypes.issubdtype(
        getattr(seed, "dtype", None), jax.dtypes.prng_key) else seed
    return np.random.default_rng(np.asarray(key, dtype=np.uint32).ravel().tolist())


def simulate_features(rng_key: Any, true_params: RemovalTruth, n_runs: int, n_batches: int,
                      *, config: WorldConfig = WorldConfig(), mu_amplitude: float = 1.2,
                      mu_phase_rad: float = 0.815, force_sd_n: float = 0.03,
                      theta_sd_deg: float = 0.5, band_rel_se: float = 0.02,
                      n_points: int = N_THETA_POINTS) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Draw a feature-level campaign: (features, truth), one row a run.

    rng_key: JAX key, int or numpy Generator. Runs are spread over batches in
    contiguous blocks (named "b1".."bB", run ids "run001".."). Per run, as in
    the world: preset bend and force (harder at larger bends), window length,
    spindle rpm within tolerance, chatter fundamental c F and harmonic shares
    falling with force and bend (:func:`~endostate.sim.world.chatter_share`); a
    slow angle drift of up to 0.5 deg over the window. The features are the
    truth seen through the filter's errors (force sd ``force_sd_n`` and angle
    sd ``theta_sd_deg``, each one common shift over the window, as
    :mod:`.features` assumes) and band powers with relative standard error
    ``band_rel_se``. The removed mass is kappa_b E_s exp(sigma_run z) with E_t
    from the exact hinge; both weighings are rounded to the scale's resolution.

    features has the columns :func:`.model.model_data` reads (plus run_id,
    batch, mass_before_g, mass_after_g, mass_obs_mg); truth has mass_true_mg,
    e_s_j, e_tot_j, e_t_j, p_cell, kappa_mg_per_j.
    """
    rng = numpy_rng(rng_key)
    h = int(np.asarray(true_params.chatter_lambda).shape[0])
    batch = np.minimum(np.arange(n_runs) * n_batches // max(n_runs, 1), n_batches - 1)
    u_bend = rng.uniform(size=n_runs)
    c = config.force_bend_coupling
    u_force = c * u_bend + (1 - c) * rng.uniform(size=n_runs)
    bend = config.bend_deg[0] + (config.bend_deg[1] - config.bend_deg[0]) * u_bend
    force = config.force_n[0] + (config.force_n[1] - config.force_n[0]) * u_force
    duration = rng.uniform(*config.grind_duration_s, n_runs) * config.duration_scale
    rpm = config.spindle_rpm * (1 + rng.uniform(-1, 1, n_runs) * config.spindle_tolerance_frac)
    drift = rng.uniform(-0.5, 0.5, n_runs)
    probs = (np.arange(n_points) + 0.5) / n_points
    theta_true = bend[:, None] + drift[:, None] * (probs[None, :] - 0.5)
    dia = config.tool_diameter_mm
    v = np.asarray(rm.surface_speed_m_per_s(rpm, dia))[:, None]

    p = np.asarray(rm.grinding_power_w(np.deg2rad(theta_true), force[:, None], rpm[:, None],
                                       dia, mu_amplitude, mu_phase_rad))
    e_tot_true = duration * p.mean(-1)
    gamma = np.deg2rad(theta_true) - np.pi / 2
    dmu = -mu_amplitude * np.sin(gamma - mu_phase_rad)
    de_dth = duration * (dmu * force[:, None] * v).mean(-1) * np.pi / 180.0
    mu = mu_amplitude * np.cos(gamma - mu_phase_rad)
    e_force_sd = duration * (np.abs(mu) * v).mean(-1) * force_sd_n
    th_sd = np.full(n_runs, theta_sd_deg)
    z_f, z_t = rng.normal(size=n_runs), rng.normal(size=n_runs)
    # the model says truth = features + z sd, so features = truth - z sd
    theta_obs = theta_true - (z_t * th_sd)[:, None]
    e_tot_obs = e_tot_true - z_f * e_force_sd - z_t * th_sd * de_dth

    fund = rng.uniform(*config.chatter_fundamental_n_per_n, n_runs)
    shares = np.stack([rng.uniform(*r, n_runs) for r in config.chatter_harmonic_share][:h - 1],
                      axis=1) if h > 1 else np.zeros((n_runs, 0))
    s = np.asarray(chatter_share(force, np.deg2rad(bend), config.max_force_n,
                                 np.deg2rad(config.free_bend_deg),
                                 np.deg2rad(config.bend_deg[1]), config.chatter_share_floor))
    a1 = fund * force
    amps = np.concatenate([a1[:, None], a1[:, None] * shares * s[:, None]], axis=1)
    bands_true = 0.5 * amps ** 2
    bands_se = band_rel_se * bands_true
    bands_obs = np.maximum(bands_true + bands_se * rng.normal(size=bands_true.shape), 0.0)

    alpha = np.asarray(true_params.transmission_alpha_w, float)
    beta = np.asarray(true_params.transmission_beta_deg, float)
    p_t = np.asarray(rm.transmission_power_w(np.deg2rad(theta_true), alpha, beta))
    e_t = duration * p_t.mean(-1)
    p_cell = np.asarray(rm.chatter_fraction(bands_true, np.asarray(true_params.chatter_lambda)))
    e_s = np.asarray(rm.useful_energy_j(e_tot_true, e_t, p_cell))
    kappa = np.asarray(true_params.kappa_batch_mg_per_j, float)[batch]
    mass = kappa * e_s * np.exp(true_params.sigma_run * rng.normal(size=n_runs))
    res = config.scale_resolution_g
    before_true = rng.uniform(*config.mass_before_g, n_runs)
    before = np.round(before_true / res) * res
    after = np.round((before_true - mass * 1e-3) / res) * res
    mass_obs = np.round((before - after) / res) * res * 1000.0

    names = [f"run{i + 1:03d}" for i in range(n_runs)]
    batches = [f"b{b + 1}" for b in batch]
    feats = {"run_id": names, "batch": batches, "duration_s": duration, "e_tot_j": e_tot_obs,
             "e_tot_force_sd_j": e_force_sd, "e_tot_dtheta_j_per_deg": de_dth,
             "theta_sd_deg": th_sd, "e_tot_sd_j": np.hypot(e_force_sd, th_sd * de_dth),
             "theta_mean_deg": theta_obs.mean(-1), "force_mean_n": force}
    feats.update(dict(zip(theta_columns(n_points), theta_obs.T)))
    bnames, ses = band_columns(h)
    feats.update(dict(zip(bnames, bands_obs.T)))
    feats.update(dict(zip(ses, bands_se.T)))
    feats.update({"spindle_rpm_used": rpm, "tool_diameter_mm": dia,
                  "mass_before_g": before, "mass_after_g": after, "mass_obs_mg": mass_obs})
    truth = pd.DataFrame({"run_id": names, "batch": batches, "mass_true_mg": mass,
                          "e_s_j": e_s, "e_tot_j": e_tot_true, "e_t_j": e_t, "p_cell": p_cell,
                          "kappa_mg_per_j": kappa})
    return pd.DataFrame(feats), truth
