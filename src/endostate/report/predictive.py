"""Posterior predictive draws of every run of a campaign, masses and the energies behind them.

:func:`predictive_draws` gives, per posterior draw, the removed mass exactly as
:func:`endostate.calibrate.predict.predict_features` draws it (same key, same
batches: a fresh batch offset for a batch the calibration never saw, fresh
latent filter and spectrum errors, a fresh run scatter; the run's own weighings
are not used) and the energies of the same draws; :func:`energy_parts` splits
them into useful, chatter and transmission energy (DESIGN 5).
"""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np
import pandas as pd

_SAMPLE_VARS = ("kappa_pop_mg_per_j", "batch_sd_log_kappa", "log_kappa_batch",
                "chatter_lambda", "transmission_alpha_w", "transmission_beta_deg", "sigma_run")


class Predictive(NamedTuple):
    """Posterior predictive draws (S, R) for every run: masses and energies (J)."""

    mass_mg: np.ndarray
    expected_mass_mg: np.ndarray
    e_tot_j: np.ndarray
    e_t_j: np.ndarray
    p_cell: np.ndarray


def predictive_draws(features: pd.DataFrame, idata, attrs: dict, scale_resolution_g: float,
                     seed: int = 0) -> Predictive:
    """Masses exactly as :func:`endostate.calibrate.predict.predict_features` draws them
    (same key, same batches), and the energies of the same kind of draws."""
    import jax
    import jax.numpy as jnp

    from endostate.calibrate.model import (ModelConfig, draw_from_samples, energies,
                                           model_data, predict_draws)

    batch_names = json.loads(attrs["batch_names"])
    config = ModelConfig(**json.loads(attrs["config"]))
    post = idata.posterior
    samples = {v: np.asarray(post[v].values).reshape((-1,) + post[v].shape[2:])
               for v in _SAMPLE_VARS}
    draw = draw_from_samples(samples)
    data = model_data(features, batch_names, config.n_harmonics, scale_resolution_g)
    unseen = [str(b) for b in features["batch"] if str(b) not in batch_names]
    new_ids = {b: i for i, b in enumerate(dict.fromkeys(unseen))}
    ids = jnp.asarray([new_ids.get(str(b), 0) for b in features["batch"]], int)
    out = predict_draws(jax.random.PRNGKey(seed), draw, data, config, new_batch_ids=ids)
    # energies: fresh latent errors as predict_draws uses (its first three keys)
    s, r, h = draw.sigma_run.shape[0], data.n_runs, config.n_harmonics
    kf, kt, kp, _, _ = jax.random.split(jax.random.PRNGKey(seed), 5)
    zero = jnp.zeros((s, r))
    z_f = jax.random.normal(kf, (s, r)) if config.energy_uncertainty else zero
    z_t = jax.random.normal(kt, (s, r)) if config.energy_uncertainty else zero
    z_p = (jax.random.normal(kp, (s, r, h)) if config.band_uncertainty
           else jnp.zeros((s, r, h)))
    e_tot, e_t, p_cell = jax.vmap(lambda lam, a, b, zf, zt, zp: energies(
        data, lam, a, b, zf, zt, zp, use_alpha2=config.use_alpha2))(
            draw.chatter_lambda, draw.transmission_alpha_w, draw.transmission_beta_deg,
            z_f, z_t, z_p)
    return Predictive(mass_mg=np.asarray(out.mass_mg),
                      expected_mass_mg=np.asarray(out.expected_mass_mg),
                      e_tot_j=np.asarray(e_tot), e_t_j=np.asarray(e_t),
                      p_cell=np.asarray(p_cell))


def energy_parts(pred: Predictive) -> dict[str, np.ndarray]:
    """Per draw (S, R): useful E_s, chatter loss, transmission loss; they add to E_tot.

    transmission = min(E_t, E_tot); chatter = (E_tot - E_t)+ P_cell;
    useful = (E_tot - E_t)+ (1 - P_cell) (DESIGN 5).
    """
    e_tot, e_t, p = pred.e_tot_j, pred.e_t_j, pred.p_cell
    rest = np.maximum(e_tot - e_t, 0.0)
    return {"useful E_s": rest * (1 - p), "chatter loss": rest * p,
            "transmission loss E_t": np.minimum(e_t, np.maximum(e_tot, 0.0))}
