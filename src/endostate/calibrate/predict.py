"""Predict removed mass for every run of a campaign (``endostate predict``).

:func:`predict_campaign` reads a posterior written by
:func:`.fit.calibrate_campaign`, checks it was made with the same model file
and posterior format, computes (or reads cached) features of every run with the
filter method the calibration used, and writes the DESIGN 7 prediction table:
``run_id``, ``mass_{mean,sd,q05,q50,q95}_mg`` (predictive: run scatter, the
filter's uncertainty and, for a batch the calibration never saw, a fresh batch
offset from the batch spread) and ``expected_mass_*`` (the credible interval of
the mean removal; see :func:`.model.predict_draws`). Weighed runs are predicted
from their features too; their own weighings are not used.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from endostate.calibrate.features import FEATURE_VERSION, campaign_features
from endostate.calibrate.fit import POSTERIOR_FORMAT, _coerce_campaign, _import_arviz
from endostate.calibrate.model import (ModelConfig, draw_from_samples, model_data,
                                       predict_draws, summarize_draws)
from endostate.errors import EndostateInputError
from endostate.io import Campaign, write_table
from endostate.params import load_model

PREDICTION_COLUMNS = ["run_id"] + [f"{p}mass_{s}_mg" for p in ("", "expected_")
                                   for s in ("mean", "sd", "q05", "q50", "q95")]
_SAMPLE_VARS = ("kappa_pop_mg_per_j", "batch_sd_log_kappa", "log_kappa_batch",
                "chatter_lambda", "transmission_alpha_w", "transmission_beta_deg", "sigma_run")


def read_posterior(path: str | Path, model_fingerprint: str | None = None):
    """Open a posterior NetCDF and check its format (and model fingerprint, if given).

    Returns (idata, attrs). Raises EndostateInputError (one line) for a missing or
    unreadable file, another posterior format, or another model.
    """
    az = _import_arviz()
    path = Path(path)
    if not path.is_file():
        raise EndostateInputError(path, "posterior file not found (run endostate calibrate)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            idata = az.from_netcdf(str(path), engine="h5netcdf")
        attrs = dict(idata.posterior.attrs)
    except Exception as exc:  # any unreadable file
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise EndostateInputError(path, f"not a readable posterior NetCDF ({msg})") from None
    fmt = attrs.get("posterior_format")
    if fmt != POSTERIOR_FORMAT:
        raise EndostateInputError(path, f"posterior format {fmt!r}, expected "
                                        f"'{POSTERIOR_FORMAT}' (recalibrate with this "
                                        "version of endostate)")
    if int(attrs.get("feature_version", -1)) != FEATURE_VERSION:
        raise EndostateInputError(path, f"run-feature version {attrs.get('feature_version')}, "
                                        f"expected {FEATURE_VERSION} (recalibrate)")
    missing = [v for v in _SAMPLE_VARS if v not in idata.posterior]
    if missing:
        raise EndostateInputError(path, f"posterior lacks variable(s) {', '.join(missing)}")
    if model_fingerprint is not None and attrs.get("model_fingerprint") != model_fingerprint:
        raise EndostateInputError(
            path, f"calibrated with another model file (fingerprint "
                  f"{str(attrs.get('model_fingerprint'))[:12]}..., model "
                  f"'{attrs.get('model_name')}'), not the one given "
                  f"({model_fingerprint[:12]}...); recalibrate or pass that --model")
    return idata, attrs


def predict_features(features: pd.DataFrame, idata, attrs: dict, scale_resolution_g: float,
                     seed: int = 0) -> pd.DataFrame:
    """Prediction table (DESIGN 7 columns) for a features table and a posterior."""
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
    table = {"run_id": features["run_id"].astype(str).to_numpy()}
    table.update(summarize_draws(np.asarray(out.mass_mg), "mass_"))
    table.update(summarize_draws(np.asarray(out.expected_mass_mg), "expected_mass_"))
    return pd.DataFrame(table, columns=PREDICTION_COLUMNS)


def predict_campaign(campaign: Campaign | str | Path, posterior_path: str | Path,
                     out: str | Path | None = None, model_path: str | Path | None = None,
                     seed: int = 0, progress: bool = False) -> pd.DataFrame:
    """Predict removed mass for every run of a campaign; write the table atomically.

    out: CSV or Parquet (default CAMPAIGN/predictions.csv). model_path must be
    the model file the posterior was calibrated with (default: the shipped one).
    seed fixes the predictive draws (the result is deterministic).
    """
    camp = _coerce_campaign(campaign)
    model = load_model(model_path)
    idata, attrs = read_posterior(posterior_path, model.fingerprint)
    features = campaign_features(camp, model, method=str(attrs.get("method", "paper")),
                                 progress=progress)
    table = predict_features(features, idata, attrs,
                             float(model.removal.scale_resolution_g), seed=seed)
    path = Path(out) if out is not None else camp.root / "predictions.csv"
    write_table(table, path)
    return table
