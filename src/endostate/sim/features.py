"""Feature-level synthetic campaigns: the removal model's own generative process.

Fast stand-in for the full synthetic world (:mod:`endostate.sim.world`) when only
the calibration is under test (parameter recovery, held-out coverage,
simulation-based calibration): it draws run features (window, angle history,
force, chatter band powers, filter uncertainty) as the world's protocol does,
then the true energies and removed masses from them through the model's own
predictive (:func:`endostate.calibrate.model.predict_draws`, one draw at the
true parameters), so the simulator and the calibration share one generative
model; the readings are rounded to the scale's resolution. No logs, no filter.
The true parameters are the world's :class:`~endostate.sim.world.RemovalTruth`
(drawn by :func:`~endostate.sim.world.draw_removal_truth` from DESIGN 6's
ranges, or from the calibration's prior), and the protocol, the chatter and
the batch assignment follow the world (:class:`~endostate.sim.world.WorldConfig`,
:func:`~endostate.sim.world.batch_assignment`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from endostate.calibrate.features import N_THETA_POINTS, band_columns, theta_columns
from endostate.calibrate.model import ModelConfig, RemovalDraw, model_data, predict_draws
from endostate.physics import removal as rm
from endostate.sim.world import (RemovalTruth, WorldConfig, batch_assignment, chatter_share,
                                 draw_removal_truth)

__all__ = ["RemovalTruth", "draw_removal_truth", "simulate_features", "numpy_rng", "truth_draw"]


def numpy_rng(seed: Any) -> np.random.Generator:
    """A numpy Generator from an int, a numpy Generator or a JAX PRNG key."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (int, np.integer)):
        return np.random.default_rng(int(seed))
    key = jax.random.key_data(seed) if jax.dtypes.issubdtype(
        getattr(seed, "dtype", None), jax.dtypes.prng_key) else seed
    return np.random.default_rng(np.asarray(key, dtype=np.uint32).ravel().tolist())


def truth_draw(true_params: RemovalTruth) -> RemovalDraw:
    """The true parameters as one predictive draw (a leading axis of 1)."""
    one = lambda x: jnp.asarray(np.asarray(x, float))[None]  # noqa: E731
    return RemovalDraw(
        log_kappa_pop=one(np.log(true_params.kappa_pop_mg_per_j)),
        batch_sd_log_kappa=one(true_params.log_kappa_batch_sd),
        log_kappa_batch=one(np.log(true_params.kappa_batch_mg_per_j)),
        chatter_lambda=one(true_params.chatter_lambda),
        transmission_alpha_w=one(true_params.transmission_alpha_w),
        transmission_beta_deg=one(true_params.transmission_beta_deg),
        sigma_run=one(true_params.sigma_run))


def simulate_features(rng_key: Any, true_params: RemovalTruth, n_runs: int, n_batches: int,
                      *, config: WorldConfig = WorldConfig(), mu_amplitude: float = 1.2,
                      mu_phase_rad: float = 0.815, force_sd_n: float = 0.03,
                      theta_sd_deg: float = 0.5, band_rel_se: float = 0.02,
                      n_points: int = N_THETA_POINTS) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Draw a feature-level campaign: (features, truth), one row a run.

    rng_key: JAX key, int or numpy Generator. Runs are spread over batches as
    the world spreads them (:func:`~endostate.sim.world.batch_assignment`:
    contiguous, as even as possible; named "b1".."bB", run ids
    "run001".."). Per run, as in the world: preset bend and force (harder at
    larger bends), window length, spindle rpm within tolerance, chatter
    fundamental c F and harmonic shares falling with force and bend
    (:func:`~endostate.sim.world.chatter_share`); a slow angle drift of up to
    0.5 deg over the window. These are the features the filter reports, with
    force sd ``force_sd_n`` and angle sd ``theta_sd_deg`` (each one common
    shift over the window, as :mod:`endostate.calibrate.features` assumes) and
    band powers with relative standard error ``band_rel_se``. The truth behind
    them is the model's: one draw of :func:`~endostate.calibrate.model.predict_draws`
    at ``true_params`` (true energies = features + latent error x sd, true mass
    kappa_b E_s exp(sigma_run u)); both weighings are rounded to the scale's
    resolution.

    features has the columns :func:`endostate.calibrate.model.model_data` reads
    (plus run_id, batch, mass_before_g, mass_after_g, mass_obs_mg); truth has
    mass_true_mg, e_s_j, e_tot_j, e_t_j, p_cell, kappa_mg_per_j.
    """
    rng = numpy_rng(rng_key)
    h = int(np.asarray(true_params.chatter_lambda).shape[0])
    batch = batch_assignment(n_runs, n_batches)
    u_bend = rng.uniform(size=n_runs)
    c = config.force_bend_coupling
    u_force = c * u_bend + (1 - c) * rng.uniform(size=n_runs)
    bend = config.bend_deg[0] + (config.bend_deg[1] - config.bend_deg[0]) * u_bend
    force = config.force_n[0] + (config.force_n[1] - config.force_n[0]) * u_force
    duration = rng.uniform(*config.grind_duration_s, n_runs) * config.duration_scale
    rpm = config.spindle_rpm * (1 + rng.uniform(-1, 1, n_runs) * config.spindle_tolerance_frac)
    drift = rng.uniform(-0.5, 0.5, n_runs)
    probs = (np.arange(n_points) + 0.5) / n_points
    theta = bend[:, None] + drift[:, None] * (probs[None, :] - 0.5)
    dia = config.tool_diameter_mm
    v = np.asarray(rm.surface_speed_m_per_s(rpm, dia))[:, None]
    p = np.asarray(rm.grinding_power_w(np.deg2rad(theta), force[:, None], rpm[:, None],
                                       dia, mu_amplitude, mu_phase_rad))
    e_tot = duration * p.mean(-1)
    gamma = np.deg2rad(theta) - np.pi / 2
    dmu = -mu_amplitude * np.sin(gamma - mu_phase_rad)
    de_dth = duration * (dmu * force[:, None] * v).mean(-1) * np.pi / 180.0
    mu = mu_amplitude * np.cos(gamma - mu_phase_rad)
    e_force_sd = duration * (np.abs(mu) * v).mean(-1) * force_sd_n
    th_sd = np.full(n_runs, theta_sd_deg)

    fund = rng.uniform(*config.chatter_fundamental_n_per_n, n_runs)
    shares = np.stack([rng.uniform(*r, n_runs) for r in config.chatter_harmonic_share][:h - 1],
                      axis=1) if h > 1 else np.zeros((n_runs, 0))
    s = np.asarray(chatter_share(force, np.deg2rad(bend), config.max_force_n,
                                 np.deg2rad(config.free_bend_deg),
                                 np.deg2rad(config.bend_deg[1]), config.chatter_share_floor))
    a1 = fund * force
    amps = np.concatenate([a1[:, None], a1[:, None] * shares * s[:, None]], axis=1)
    bands = 0.5 * amps ** 2
    bands_se = band_rel_se * bands

    names = [f"run{i + 1:03d}" for i in range(n_runs)]
    batches = [f"b{b + 1}" for b in batch]
    feats = {"run_id": names, "batch": batches, "duration_s": duration, "e_tot_j": e_tot,
             "e_tot_force_sd_j": e_force_sd, "e_tot_dtheta_j_per_deg": de_dth,
             "theta_sd_deg": th_sd, "e_tot_sd_j": np.hypot(e_force_sd, th_sd * de_dth),
             "theta_mean_deg": theta.mean(-1), "force_mean_n": force}
    feats.update(dict(zip(theta_columns(n_points), theta.T)))
    bnames, ses = band_columns(h)
    feats.update(dict(zip(bnames, bands.T)))
    feats.update(dict(zip(ses, bands_se.T)))
    feats = pd.DataFrame(feats)

    # the truth behind the features: one draw of the model's predictive
    res = config.scale_resolution_g
    batch_names = [f"b{b + 1}" for b in range(n_batches)]
    data = model_data(feats, batch_names, h, res, n_points=n_points)
    model_config = ModelConfig(n_batches=n_batches, n_harmonics=h, use_alpha2=True,
                               energy_uncertainty=True, band_uncertainty=True)
    key = jax.random.PRNGKey(int(rng.integers(0, 2 ** 31 - 1)))
    run = jax.tree.map(lambda x: np.asarray(x)[0],
                       predict_draws(key, truth_draw(true_params), data, model_config))
    mass = run.mass_mg
    before_true = rng.uniform(*config.mass_before_g, n_runs)
    before = np.round(before_true / res) * res
    after = np.round((before_true - mass * 1e-3) / res) * res
    feats["spindle_rpm_used"] = rpm
    feats["tool_diameter_mm"] = dia
    feats["mass_before_g"] = before
    feats["mass_after_g"] = after
    feats["mass_obs_mg"] = np.round((before - after) / res) * res * 1000.0
    truth = pd.DataFrame({"run_id": names, "batch": batches, "mass_true_mg": mass,
                          "e_s_j": run.e_s_j, "e_tot_j": run.e_tot_j, "e_t_j": run.e_t_j,
                          "p_cell": run.p_cell, "kappa_mg_per_j": run.kappa_mg_per_j})
    return feats, truth
