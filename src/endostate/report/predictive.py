"""Posterior predictive draws of every run of a campaign, masses and the energies behind them.

:func:`predictive_draws` gives, per posterior draw, the removed mass exactly as
:func:`endostate.calibrate.predict.predict_features` draws it (same key, same
batches: a fresh batch offset for a batch the calibration never saw, fresh
latent filter and spectrum errors, a fresh run scatter; the run's own weighings
are not used) and the energies of the same draws; :func:`energy_parts` splits
them into useful, chatter and transmission energy (DESIGN 5);
:func:`new_batch_draws` predicts the runs of calibrated batches twice, in their
own batch and as runs of a batch the calibration never saw (what "what to
trust" says a new batch costs).
"""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np
import pandas as pd

from endostate.calibrate.model import draw_from_posterior
from endostate.calibrate.predict import posterior_predictive


class Predictive(NamedTuple):
    """Posterior predictive draws (S, R) for every run: masses and energies (J)."""

    mass_mg: np.ndarray
    expected_mass_mg: np.ndarray
    e_tot_j: np.ndarray
    e_t_j: np.ndarray
    p_cell: np.ndarray


def predictive_draws(features: pd.DataFrame, idata, attrs: dict, scale_resolution_g: float,
                     seed: int = 0) -> Predictive:
    """Masses and the energies behind them, from the one predictive
    (:func:`endostate.calibrate.predict.posterior_predictive`, as ``endostate predict``
    draws them with the same seed): every field comes from the same draws."""
    out = posterior_predictive(features, idata, attrs, scale_resolution_g, seed=seed)
    return Predictive(mass_mg=np.asarray(out.mass_mg),
                      expected_mass_mg=np.asarray(out.expected_mass_mg),
                      e_tot_j=np.asarray(out.e_tot_j), e_t_j=np.asarray(out.e_t_j),
                      p_cell=np.asarray(out.p_cell))


def energy_parts(pred: Predictive) -> dict[str, np.ndarray]:
    """Per draw (S, R): useful E_s, chatter loss, transmission loss; they add to E_tot.

    transmission = min(E_t, E_tot); chatter = (E_tot - E_t)+ P_cell;
    useful = (E_tot - E_t)+ (1 - P_cell) (DESIGN 5).
    """
    e_tot, e_t, p = pred.e_tot_j, pred.e_t_j, pred.p_cell
    rest = np.maximum(e_tot - e_t, 0.0)
    return {"useful E_s": rest * (1 - p), "chatter loss": rest * p,
            "transmission loss E_t": np.minimum(e_t, np.maximum(e_tot, 0.0))}


class BatchComparison(NamedTuple):
    """The runs of calibrated batches, predicted twice from the same posterior draws.

    run_id: (R',); seen_mg: (S, R') predictive mass in the run's own (calibrated)
    batch; new_mg: (S, R') the same run as a run of a batch the calibration never
    saw (a fresh batch offset from the batch spread); batches: how many batches
    the calibration had (they informed the batch spread); batch_sd: (S,) posterior
    draws of the batch sd of log kappa.
    """

    run_id: np.ndarray
    seen_mg: np.ndarray
    new_mg: np.ndarray
    batches: int
    batch_sd: np.ndarray


def new_batch_draws(features: pd.DataFrame, idata, attrs: dict, scale_resolution_g: float,
                    seed: int = 0) -> BatchComparison | None:
    """Each run of a calibrated batch through the one predictive
    (:func:`endostate.calibrate.predict.posterior_predictive`) twice: as it is, and
    with its batch renamed to one the calibration never saw (each run its own new
    batch). None when no run belongs to a calibrated batch."""
    names = [str(b) for b in json.loads(attrs["batch_names"])]
    seen = features["batch"].astype(str).isin(names).to_numpy()
    if not seen.any():
        return None
    f = features.loc[seen].reset_index(drop=True)
    as_new = f.copy()
    fresh = [f"new batch {i}" for i in range(len(f))]
    while set(fresh) & set(names):  # a campaign whose batches are called that
        fresh = ["_" + b for b in fresh]
    as_new["batch"] = fresh
    a = posterior_predictive(f, idata, attrs, scale_resolution_g, seed=seed)
    b = posterior_predictive(as_new, idata, attrs, scale_resolution_g, seed=seed)
    return BatchComparison(run_id=f["run_id"].astype(str).to_numpy(),
                           seen_mg=np.asarray(a.mass_mg), new_mg=np.asarray(b.mass_mg),
                           batches=len(names),
                           batch_sd=np.asarray(draw_from_posterior(
                               idata.posterior).batch_sd_log_kappa))
