"""The removal model's scalar parameters, by name, from posterior or prior draws.

:func:`parameter_draws` turns an ArviZ group (``idata.posterior`` or
``idata.prior``, dims (chain, draw, ...)) into a dict name -> (S,) draws of the
physical parameters a person reads (DESIGN 5 names and units): the population
kappa, the batch spread of log kappa, each batch's kappa, lambda_2..H, alpha_1,
beta_1 (alpha_2, beta_2 when the model has them) and sigma_run. Elements that
never vary (lambda_1 = 1, alpha_2 = 0 when it is off) are left out. Positive
parameters are looked at on a log scale (:func:`analysis_scale`) when
correlations and pair plots are made.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import pandas as pd

#: Parameters that are positive by construction (shown and correlated in log).
POSITIVE_PREFIXES = ("kappa", "batch_sd", "lambda", "alpha", "sigma")

LABELS = {
    "kappa_pop_mg_per_j": "population kappa (mg/J)",
    "batch_sd_log_kappa": "batch spread of log kappa",
    "sigma_run": "run scatter sigma_run",
    "alpha_1_w_per_deg": "alpha_1 (W/deg)",
    "beta_1_deg": "beta_1 (deg)",
    "alpha_2_w_per_deg2": "alpha_2 (W/deg^2)",
    "beta_2_deg": "beta_2 (deg)",
}


def label(name: str) -> str:
    if name in LABELS:
        return LABELS[name]
    if name.startswith("kappa_") and name.endswith("_mg_per_j"):
        return f"kappa of batch {name[len('kappa_'):-len('_mg_per_j')]} (mg/J)"
    if name.startswith("lambda_"):
        return f"chatter weight {name}"
    return name


def is_positive(name: str) -> bool:
    return name.startswith(POSITIVE_PREFIXES)


def analysis_scale(name: str, draws: np.ndarray) -> np.ndarray:
    """log of positive parameters (floored at 1e-300), the draws themselves otherwise."""
    d = np.asarray(draws, float)
    return np.log(np.maximum(d, 1e-300)) if is_positive(name) else d


def _flat(group, var: str) -> np.ndarray:
    values = np.asarray(group[var].values, float)
    return values.reshape((values.shape[0] * values.shape[1],) + values.shape[2:])


def parameter_draws(group, batch_names: list[str] | None = None) -> dict[str, np.ndarray]:
    """Named (S,) draws of the physical removal parameters from an ArviZ group.

    batch_names: the calibration's batches (default: the group's ``batch``
    coordinate, else b1, b2, ...).
    """
    out: dict[str, np.ndarray] = {"kappa_pop_mg_per_j": _flat(group, "kappa_pop_mg_per_j"),
                                  "batch_sd_log_kappa": _flat(group, "batch_sd_log_kappa")}
    log_kb = _flat(group, "log_kappa_batch")
    if batch_names is None:
        if "batch" in getattr(group, "coords", {}):
            batch_names = [str(b) for b in group["batch"].values]
        else:
            batch_names = [f"b{i + 1}" for i in range(log_kb.shape[1])]
    for i, b in enumerate(batch_names):
        out[f"kappa_{b}_mg_per_j"] = np.exp(log_kb[:, i])
    lam = _flat(group, "chatter_lambda")
    for h in range(1, lam.shape[1]):
        out[f"lambda_{h + 1}"] = lam[:, h]
    alpha = _flat(group, "transmission_alpha_w")
    beta = _flat(group, "transmission_beta_deg")
    out["alpha_1_w_per_deg"] = alpha[:, 0]
    out["beta_1_deg"] = beta[:, 0]
    if alpha.shape[1] > 1 and np.std(alpha[:, 1]) > 0:
        out["alpha_2_w_per_deg2"] = alpha[:, 1]
        out["beta_2_deg"] = beta[:, 1]
    out["sigma_run"] = _flat(group, "sigma_run")
    return out


def summary_table(post: Mapping[str, np.ndarray],
                  prior: Mapping[str, np.ndarray] | None = None) -> pd.DataFrame:
    """Per parameter: posterior mean, sd, 5/50/95 % quantiles (and prior 5/95 %, sd ratio)."""
    rows = []
    for name, d in post.items():
        q = np.quantile(d, [0.05, 0.5, 0.95])
        row = {"parameter": name, "mean": float(np.mean(d)), "sd": float(np.std(d, ddof=1)),
               "q05": q[0], "q50": q[1], "q95": q[2]}
        if prior is not None and name in prior:
            sd_post = float(np.std(analysis_scale(name, d), ddof=1))
            sd_prior = float(np.std(analysis_scale(name, prior[name]), ddof=1))
            row["prior_q05"], row["prior_q95"] = np.quantile(prior[name], [0.05, 0.95])
            row["sd_ratio"] = sd_post / sd_prior if sd_prior > 0 else np.nan
        rows.append(row)
    return pd.DataFrame(rows)
