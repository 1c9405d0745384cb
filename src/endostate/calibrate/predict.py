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
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from endostate.calibrate.features import FEATURE_VERSION, campaign_features
from endostate.calibrate.fit import POSTERIOR_FORMAT
from endostate.calibrate.model import (MassDraws, ModelConfig, draw_from_posterior,
                                       model_data, model_data_shapes, new_batch_ids,
                                       predict_draws, summarize_draws)
from endostate.errors import EndostateInputError, whole_number
from endostate.io import (Campaign, as_campaign, check_name, check_output_file,
                          check_posterior_variables, json_attr, read_inference_data,
                          write_table)
from endostate.params import load_model

PREDICTION_COLUMNS = ["run_id"] + [f"{p}mass_{s}_mg" for p in ("", "expected_")
                                   for s in ("mean", "sd", "q05", "q50", "q95")]
#: The table endostate predict writes: PREDICTION_COLUMNS and ``flag``
#: (:func:`flag_predictions`: empty, or why a run's prediction is implausible).
OUTPUT_COLUMNS = PREDICTION_COLUMNS + ["flag"]


def read_posterior(path: str | Path, model_fingerprint: str | None = None,
                   n_harmonics: int | None = None):
    """Open a posterior NetCDF and validate it: the one place posteriors are checked.

    Checks (one line each, EndostateInputError): the file (missing, over
    :data:`endostate.io.MAX_POSTERIOR_BYTES`, unreadable or with a damaged
    chunk: everything is loaded here), the format and feature version, the
    attributes (``batch_names``: a JSON list of unique safe names; ``config``:
    a JSON object of :class:`ModelConfig`'s fields and types, agreeing with the
    batch names and, if given, ``n_harmonics``; ``method``: a safe name), the
    model fingerprint (if given), the sampled variables with their shapes, and
    that every posterior value is finite (kappa and the spreads positive);
    ``sample_stats`` must hold ``diverging``. Returns (idata, attrs).
    """
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        raise EndostateInputError(path, "posterior file not found (run endostate calibrate)")
    idata = read_inference_data(path)
    if "posterior" not in idata.groups():
        raise EndostateInputError(path, "no posterior group (not a posterior of endostate "
                                        "calibrate)")
    attrs = dict(idata.posterior.attrs)
    fmt = attrs.get("posterior_format")
    if fmt != POSTERIOR_FORMAT:
        raise EndostateInputError(path, f"posterior format {str(fmt)[:60]!r}, expected "
                                        f"'{POSTERIOR_FORMAT}' (recalibrate with this "
                                        "version of endostate)")
    try:
        version = int(attrs.get("feature_version", -1))
    except (TypeError, ValueError, OverflowError):
        version = None
    if version != FEATURE_VERSION:
        raise EndostateInputError(path, f"run-feature version "
                                        f"{str(attrs.get('feature_version'))[:40]}, expected "
                                        f"{FEATURE_VERSION} (recalibrate)")
    if model_fingerprint is not None and attrs.get("model_fingerprint") != model_fingerprint:
        raise EndostateInputError(
            path, f"calibrated with another model file (fingerprint "
                  f"{str(attrs.get('model_fingerprint'))[:12]}..., model "
                  f"'{str(attrs.get('model_name'))[:60]}'), not the one given "
                  f"({model_fingerprint[:12]}...); recalibrate or pass that --model")
    names = json_attr(attrs, "batch_names", path)
    if not (isinstance(names, list) and names and all(isinstance(b, str) for b in names)):
        raise EndostateInputError(path, "attribute 'batch_names': expected a non-empty JSON "
                                        "list of names")
    for b in names:
        check_name(b, path, "attribute 'batch_names':")
    if len(set(names)) != len(names):
        raise EndostateInputError(path, "attribute 'batch_names': names repeat")
    config = json_attr(attrs, "config", path)
    fields = ModelConfig._fields
    if not isinstance(config, dict) or set(config) != set(fields):
        raise EndostateInputError(path, f"attribute 'config': expected a JSON object with "
                                        f"the keys {', '.join(fields)}")
    for k, v in config.items():
        want_int = k in ("n_batches", "n_harmonics")
        ok = (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 1000) if want_int \
            else isinstance(v, bool)
        if not ok:
            expected = "a whole number 1-1000" if want_int else "true or false"
            raise EndostateInputError(path, f"attribute 'config': '{k}' = {str(v)[:40]}, "
                                            f"expected {expected}")
    if config["n_batches"] != len(names):
        raise EndostateInputError(path, f"attribute 'config': n_batches {config['n_batches']} "
                                        f"but {len(names)} batch names")
    if n_harmonics is not None and config["n_harmonics"] != n_harmonics:
        raise EndostateInputError(path, f"attribute 'config': n_harmonics "
                                        f"{config['n_harmonics']}, the model file has "
                                        f"{n_harmonics}")
    if "method" in attrs:
        check_name(str(attrs["method"]), path, "attribute 'method':")
    nb, nh = config["n_batches"], config["n_harmonics"]
    shapes = {"kappa_pop_mg_per_j": (), "batch_sd_log_kappa": (), "log_kappa_batch": (nb,),
              "chatter_lambda": (nh,), "transmission_alpha_w": (2,),
              "transmission_beta_deg": (2,), "sigma_run": ()}
    check_posterior_variables(idata.posterior, path, shapes,
                              positive=("kappa_pop_mg_per_j", "sigma_run"))
    stats = idata.sample_stats if "sample_stats" in idata.groups() else None
    if stats is None or "diverging" not in stats or \
            tuple(stats["diverging"].shape) != tuple(idata.posterior["sigma_run"].shape):
        raise EndostateInputError(path, "sample_stats group lacks 'diverging' of shape "
                                        "(chain, draw)")
    return idata, attrs


def flag_predictions(table: pd.DataFrame, features: pd.DataFrame) -> pd.Series:
    """Per run, "" or why the prediction is implausible: a median removed mass above
    the coupon's own mass (mass_before_g, where the run was weighed)."""
    coupon_mg = features["mass_before_g"].to_numpy(float) * 1000.0 \
        if "mass_before_g" in features else np.full(len(table), np.nan)
    above = np.isfinite(coupon_mg) & (table["mass_q50_mg"].to_numpy(float) > coupon_mg)
    return pd.Series(np.where(above, "median above the coupon's mass", ""), index=table.index,
                     dtype=object)


def check_finite_predictions(table: pd.DataFrame, where: str | Path) -> None:
    """Refuse a prediction table with a non-finite number (one line naming the run)."""
    values = table[PREDICTION_COLUMNS[1:]].to_numpy(float)
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise EndostateInputError(where, f"run '{table['run_id'].iloc[i]}': non-finite "
                                         f"{PREDICTION_COLUMNS[1 + j]} (check its features "
                                         "and the posterior)")


def posterior_predictive(features: pd.DataFrame, idata, attrs: dict,
                         scale_resolution_g: float, seed: int = 0) -> MassDraws:
    """The predictive (:func:`.model.predict_draws`) of every run of a features table
    from a posterior (:func:`read_posterior`): masses and the energies behind them,
    (S, R) with S = chains x draws. Runs of a batch the calibration never saw share
    one fresh batch offset per batch name. Deterministic in ``seed``."""
    batch_names = json.loads(attrs["batch_names"])
    config = ModelConfig(**json.loads(attrs["config"]))
    data = model_data(features, batch_names, config.n_harmonics, scale_resolution_g)
    return predict_draws(jax.random.PRNGKey(seed), draw_from_posterior(idata.posterior), data,
                         config, new_batch_ids=new_batch_ids(features["batch"], batch_names))


def compile_predictive(n_runs: int, idata, attrs: dict) -> None:
    """Compile, ahead of the features, the program that :func:`posterior_predictive`
    runs for ``n_runs`` runs with this posterior (its draws' shapes, its model
    switches): a later call of that many runs compiles nothing.

    For work that has the posterior before the features of every run it will
    predict (the demo, while its last runs are filtered)."""
    n = whole_number(n_runs, "n_runs")
    config = ModelConfig(**json.loads(attrs["config"]))
    draw = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                        draw_from_posterior(idata.posterior))
    ids = new_batch_ids([], [])
    # called as posterior_predictive calls it (config positional): jit's cache keys on that
    predict_draws.lower(jax.ShapeDtypeStruct((2,), jax.random.PRNGKey(0).dtype), draw,
                        model_data_shapes(n, config.n_harmonics), config,
                        new_batch_ids=jax.ShapeDtypeStruct((n,), ids.dtype)).compile()


def predict_features(features: pd.DataFrame, idata, attrs: dict, scale_resolution_g: float,
                     seed: int = 0) -> pd.DataFrame:
    """Prediction table (DESIGN 7 columns) for a features table and a posterior."""
    out = posterior_predictive(features, idata, attrs, scale_resolution_g, seed=seed)
    table = {"run_id": features["run_id"].astype(str).to_numpy()}
    table.update(summarize_draws(np.asarray(out.mass_mg), "mass_"))
    table.update(summarize_draws(np.asarray(out.expected_mass_mg), "expected_mass_"))
    return pd.DataFrame(table, columns=PREDICTION_COLUMNS)


def predict_campaign(campaign: Campaign | str | Path, posterior_path: str | Path,
                     out: str | Path | None = None, model_path: str | Path | None = None,
                     seed: int = 0, progress: bool = False) -> pd.DataFrame:
    """Predict removed mass for every run of a campaign; write the table atomically.

    out: CSV or Parquet (default CAMPAIGN/predictions.csv), checked before any
    work. model_path must be the model file the posterior was calibrated with
    (default: the shipped one). seed fixes the predictive draws (the result is
    deterministic). The table has :data:`OUTPUT_COLUMNS`: a ``flag`` names runs
    whose median prediction is above the coupon's mass; a non-finite
    prediction is refused (EndostateInputError).
    """
    camp = as_campaign(campaign)
    path = Path(out) if out is not None else camp.root / "predictions.csv"
    check_output_file(path, (".csv", ".parquet"), "prediction table")
    model = load_model(model_path)
    idata, attrs = read_posterior(posterior_path, model.fingerprint, model.removal.n_harmonics)
    features = campaign_features(camp, model, method=str(attrs.get("method", "paper")),
                                 progress=progress)
    table = predict_features(features, idata, attrs,
                             float(model.removal.scale_resolution_g), seed=seed)
    check_finite_predictions(table, posterior_path)
    table["flag"] = flag_predictions(table, camp.runs)
    write_table(table, path)
    return table
