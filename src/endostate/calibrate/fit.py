"""Calibrate the removal model on a campaign's weighed runs (``endostate calibrate``).

:func:`calibrate_campaign` computes (or reads cached) run features, runs NUTS on
the hierarchical model of :mod:`.model` over the runs with both weighings,
writes an ArviZ InferenceData NetCDF atomically, and returns the diagnostics
(rank-normalised R-hat, bulk and tail ESS, divergences, E-BFMI) with warnings
when R-hat > 1.01, ESS < 400 or any divergence.

The posterior file holds the groups posterior, sample_stats, prior,
prior_predictive, observed_data (mass_obs_mg) and constant_data (the
calibrated runs' features), and in the posterior's attributes what
:mod:`.predict` needs: the posterior format, the model fingerprint and name, the
endostate version, the feature definition (version, angle points, method), the
model switches and the batch names (JSON).
"""

from __future__ import annotations

import json
import time
import warnings
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import numpyro
import pandas as pd
import xarray as xr
from numpyro.infer import MCMC, NUTS, Predictive, init_to_uniform
from tqdm.auto import tqdm

from endostate import __version__
from endostate.calibrate.features import FEATURE_VERSION, N_THETA_POINTS, campaign_features
from endostate.calibrate.model import (ModelConfig, ModelData, Priors, default_config,
                                       model_data, model_data_shapes, removal_model)
from endostate.errors import EndostateInputError, whole_number
from endostate.estimate import run as est
from endostate.io import Campaign, as_campaign, atomic_path, check_output_file, import_arviz
from endostate.params import Model, load_model

#: Version of the posterior file layout; predict refuses any other.
POSTERIOR_FORMAT = "endostate-removal-posterior/1"
RHAT_MAX = 1.01
ESS_MIN = 400.0
BFMI_MIN = 0.3
#: NUTS chains on CPU (:class:`NutsSampler`'s chain_method): "sequential" (a lax.map
#: over the chains) took less CPU time than "vectorized" (every chain waits for the
#: deepest tree) and than afa9c2e's driver, fresh process, 2-core box
#: (BENCHMARKS.md, issue 10, "2026-12-17").
CHAIN_METHOD = "sequential"
#: The chain methods :class:`NutsSampler` runs.
CHAIN_METHODS = ("vectorized", "sequential")
#: NUTS target acceptance (dual averaging of the step size).
TARGET_ACCEPT = 0.95
#: NUTS maximum tree depth.
MAX_TREE_DEPTH = 10
#: The global coordinates that share one dense block of the mass matrix (those
#: in the model; the per-run latents keep a diagonal one).
GLOBAL_SITES = ("log_kappa_mean_z", "log_kappa_pop_z", "batch_sd_log_kappa", "lambda_z",
                "alpha1_z", "beta1_z", "sigma_run_z", "batch_z", "batch_offset",
                "alpha2_z", "beta2_z")
#: The sampler's statistics kept per draw (numpyro's names; ArviZ renames them).
EXTRA_FIELDS = ("diverging", "energy", "num_steps", "accept_prob", "potential_energy",
                "adapt_state.step_size")

DIMS = {"batch_z": ["batch"], "batch_offset": ["batch"],
        "log_kappa_batch": ["batch"], "lambda_z": ["harmonic_above_1"],
        "chatter_lambda": ["harmonic"], "transmission_alpha_w": ["term"],
        "transmission_beta_deg": ["term"], "energy_force_z": ["run"],
        "energy_theta_z": ["run"], "band_z": ["run", "harmonic"], "e_s_j": ["run"],
        "mass_z": ["run"], "mass_obs_mg": ["run"]}


class CalibrationResult(NamedTuple):
    """What a calibration made.

    idata: arviz.InferenceData; path: the NetCDF written (or None); diagnostics:
    one row a variable (size, max R-hat, min bulk and tail ESS); divergences:
    total over chains; bfmi: (chains,) E-BFMI; warnings: lines for a person;
    features: the calibrated runs' features; seconds: {"features", "sampling",
    "total"}.
    """

    idata: object
    path: Path | None
    diagnostics: pd.DataFrame
    divergences: int
    bfmi: np.ndarray
    warnings: list
    features: pd.DataFrame
    seconds: dict

    def format(self, with_warnings: bool = True) -> str:
        """The diagnostics table (and the warnings) as text."""
        lines = [self.diagnostics.to_string(index=False, float_format=lambda x: f"{x:.4g}"),
                 f"divergences: {self.divergences}",
                 "E-BFMI per chain: " + ", ".join(f"{b:.3f}" for b in self.bfmi)]
        if with_warnings:
            lines += [f"WARNING: {w}" for w in self.warnings]
        return "\n".join(lines)


def diagnostics_table(idata) -> pd.DataFrame:
    """Per variable: size, max rank-normalised R-hat, min bulk and tail ESS (ArviZ).

    Elements that do not vary (lambda_1 = 1, alpha_2 = 0 when it is off) are
    left out; a variable with none that varies is dropped.
    """
    az = import_arviz()
    post = idata.posterior
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore")
        rhat = az.rhat(idata, method="rank")
        bulk = az.ess(idata, method="bulk")
        tail = az.ess(idata, method="tail")
    rows = []
    for name in post.data_vars:
        values = post[name].values
        varies = np.std(values.reshape(values.shape[0] * values.shape[1], -1), axis=0) > 0
        if not varies.any():
            continue
        pick = lambda ds: np.asarray(ds[name].values).reshape(-1)[varies]  # noqa: E731
        rows.append({"variable": name, "size": int(varies.sum()),
                     "r_hat_max": _nan_extreme(np.nanmax, pick(rhat)),
                     "ess_bulk_min": _nan_extreme(np.nanmin, pick(bulk)),
                     "ess_tail_min": _nan_extreme(np.nanmin, pick(tail))})
    return pd.DataFrame(rows, columns=["variable", "size", "r_hat_max", "ess_bulk_min",
                                       "ess_tail_min"])


def _nan_extreme(fn, values: np.ndarray) -> float:
    """fn (nanmax, nanmin) of the finite values, NaN when there is none (one chain
    gives no R-hat) without numpy's All-NaN warning."""
    values = np.asarray(values, float)
    return float(fn(values)) if np.isfinite(values).any() else float("nan")


def diagnostic_warnings(table: pd.DataFrame, divergences: int, bfmi: np.ndarray,
                        n_chains: int) -> list[str]:
    out = []
    bad = table.loc[table["r_hat_max"] > RHAT_MAX]
    if len(bad):
        out.append(f"R-hat above {RHAT_MAX} for {', '.join(bad['variable'])} (max "
                   f"{bad['r_hat_max'].max():.3f}): chains disagree; run longer "
                   "(--warmup/--draws) or more chains")
    if n_chains < 2:
        out.append("one chain: R-hat cannot check convergence (use --chains 4)")
    low = table.loc[(table["ess_bulk_min"] < ESS_MIN) | (table["ess_tail_min"] < ESS_MIN)]
    if len(low):
        m = min(low["ess_bulk_min"].min(), low["ess_tail_min"].min())
        out.append(f"ESS below {ESS_MIN:.0f} for {', '.join(low['variable'])} (min {m:.0f}): "
                   "too few effective draws for stable intervals; increase --draws")
    if divergences:
        out.append(f"{divergences} divergent transition(s): the posterior may be biased; "
                   "do not trust these intervals")
    if np.any(bfmi < BFMI_MIN):
        out.append(f"E-BFMI below {BFMI_MIN} in chain(s) "
                   f"{', '.join(str(i) for i in np.flatnonzero(bfmi < BFMI_MIN))}")
    return out


class NutsSampler:
    """NUTS (numpyro's ``MCMC`` and ``NUTS``) for the model with static ``config``,
    as one compiled program per data shape.

    ``sampler(rng_key, data)`` returns ``(posterior, stats, prior)``, numpy
    dicts: posterior the constrained sampled and deterministic sites, (chains,
    draws, ...); stats numpyro's EXTRA_FIELDS, (chains, draws); prior
    ``max(draws, 500)`` draws of :func:`.model.removal_model` with observe=False,
    (draws, ...). The whole fit runs under one ``jax.jit``: numpyro's
    initialisation (init_to_uniform's search for valid parameters, the step-size
    search), warmup, sampling, the constrained values and the prior draws. Called
    eagerly, numpyro's MCMC runs the initialisation outside jit (each of its
    while loops and the ops between them compiled or dispatched apart from the
    sampling loop), seconds a fresh fit (BENCHMARKS.md, issue 10). A fresh
    ``MCMC`` is built inside each trace, so one sampler serves data of every
    shape (jax compiles once per shape) and holds no state between calls but
    its compiled programs.

    NUTS settings: target acceptance TARGET_ACCEPT, maximum tree depth
    MAX_TREE_DEPTH, step size and mass matrix adapted over the warmup
    (numpyro's windowed schedule); with ``dense_globals`` a dense mass matrix
    over the GLOBAL_SITES in the model (kappa, tau, lambda, alpha, beta,
    sigma trade off against each other, e.g. alpha_1 against beta_1 through
    E_t ~ alpha_1 T (theta - beta_1)), diagonal over the per-run latents.
    Each chain starts at uniform(-1, 1) draws of every unconstrained
    coordinate (all sampled sites are O(1) standard normals or a log scale).
    chain_method: "vectorized" (numpyro's: the chains under one vmap) or
    "sequential" (the chains one after another, ``lax.map`` over them inside the
    program). progress: a bar of iterations (a host callback every iteration;
    the numbers do not change).
    """

    def __init__(self, config: ModelConfig, priors: Priors = Priors(), *, chains: int = 4,
                 draws: int = 1000, warmup: int = 1000, chain_method: str = CHAIN_METHOD,
                 dense_globals: bool = True, progress: bool = False):
        if chain_method not in CHAIN_METHODS:
            raise ValueError(f"chain_method: expected one of {CHAIN_METHODS}, "
                             f"got {chain_method!r}")
        self.config, self.priors = config, priors
        self.chains, self.draws, self.warmup = chains, draws, warmup
        self.chain_method, self.progress = chain_method, progress
        dense: list = []
        if dense_globals:
            present = set(GLOBAL_SITES) - {"batch_z", "batch_offset", "alpha2_z", "beta2_z"}
            if config.n_batches > 1:
                present.add("batch_offset" if config.centred_batches else "batch_z")
            if config.use_alpha2:
                present |= {"alpha2_z", "beta2_z"}
            dense = [tuple(n for n in GLOBAL_SITES if n in present)]
        self._dense = dense
        self._bar, self._ticks = None, 0
        self._program = jax.jit(self._fit)

    def _kernel(self):
        kernel_cls = _NUTSProgress if self.progress else NUTS
        kernel = kernel_cls(partial(removal_model, config=self.config, priors=self.priors),
                            target_accept_prob=TARGET_ACCEPT, max_tree_depth=MAX_TREE_DEPTH,
                            dense_mass=self._dense, init_strategy=init_to_uniform(radius=1.0))
        if self.progress:
            kernel.tick = self._tick
        return kernel

    def _fit(self, rng_key, data: ModelData):
        k_mcmc, k_prior = jax.random.split(rng_key)
        method = ("vectorized" if self.chain_method == "vectorized"
                  else lambda f: partial(jax.lax.map, f))
        mcmc = MCMC(self._kernel(), num_warmup=self.warmup, num_samples=self.draws,
                    num_chains=self.chains, chain_method=method, progress_bar=False,
                    jit_model_args=True)
        mcmc.run(k_mcmc, data, extra_fields=EXTRA_FIELDS)
        prior = Predictive(partial(removal_model, config=self.config, priors=self.priors,
                                   observe=False),
                           num_samples=max(self.draws, 500))(k_prior, data)
        return (mcmc.get_samples(group_by_chain=True),
                mcmc.get_extra_fields(group_by_chain=True), prior)

    def _tick(self, i):
        """Chain iterations done (host side of the callback; i: their index, one per chain
        under vmap)."""
        if self._bar is not None:
            self._ticks += np.size(i)  # one iteration of each chain under vmap
            if self._ticks - self._bar.n >= 100 or self._ticks == self._bar.total:
                self._bar.update(self._ticks - self._bar.n)

    def __call__(self, rng_key, data: ModelData) -> tuple[dict, dict, dict]:
        if self.progress:
            self._ticks = 0
            self._bar = tqdm(total=self.chains * (self.warmup + self.draws),
                             unit="it", desc=f"NUTS {self.chains} chain"
                             f"{'s' * (self.chains > 1)} x {self.warmup + self.draws}")
        try:
            out = jax.device_get(self._program(rng_key, data))
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
        return tuple({k: np.asarray(v) for k, v in part.items()} for part in out)


class _NUTSProgress(NUTS):
    """NUTS that calls ``self.tick(i)`` on the host after every iteration."""

    tick = None

    def sample(self, state, model_args, model_kwargs):
        state = super().sample(state, model_args, model_kwargs)
        jax.debug.callback(self.tick, state.i)
        return state


def nuts_sampler(config: ModelConfig, priors: Priors = Priors(), **settings) -> NutsSampler:
    """A :class:`NutsSampler` (settings: chains, draws, warmup, chain_method,
    dense_globals, progress); reusable for any data of the model's ``config``."""
    return NutsSampler(config, priors, **settings)


def _sampler_of(samplers: dict | None, config: ModelConfig, priors: Priors,
                settings: dict) -> NutsSampler | None:
    """The sampler of ``samplers`` for these static settings, made and kept there if
    new; None without a dict."""
    if samplers is None:
        return None
    key = (config, priors, tuple(sorted(settings.items())))
    if key not in samplers:
        samplers[key] = nuts_sampler(config, priors, **settings)
    return samplers[key]


def compile_fit(n_runs: int, config: ModelConfig, samplers: dict, priors: Priors = Priors(), *,
                chains: int = 4, draws: int = 1000, warmup: int = 1000,
                chain_method: str = CHAIN_METHOD, dense_globals: bool = True,
                progress: bool = False) -> NutsSampler:
    """Compile, ahead of the data, the fit that :func:`fit_features` (with the same
    ``samplers`` dict and settings) runs on ``n_runs`` weighed runs whose data give
    ``config`` (:func:`.model.default_config`): that fit then compiles nothing. A
    fit whose data give another config compiles its own program, as without this.

    For work that knows the shape of its fit before it has the features (the demo
    compiles while it simulates, in another thread: XLA compiles without the GIL).
    Returns the sampler (also in ``samplers``).
    """
    whole_number(n_runs, "n_runs")
    settings = dict(chains=chains, draws=draws, warmup=warmup, chain_method=chain_method,
                    dense_globals=dense_globals, progress=progress)
    sampler = _sampler_of(samplers, config, priors, settings)
    sampler._program.lower(jax.ShapeDtypeStruct((2,), jax.random.PRNGKey(0).dtype),
                           model_data_shapes(int(n_runs), config.n_harmonics)).compile()
    return sampler


def sample_posterior(rng_key, data: ModelData, config: ModelConfig, priors: Priors = Priors(),
                     *, chains: int = 4, draws: int = 1000, warmup: int = 1000,
                     chain_method: str = CHAIN_METHOD, dense_globals: bool = True,
                     progress: bool = False, sampler: NutsSampler | None = None):
    """Run NUTS on ``data``; returns (posterior, stats, prior) as :class:`NutsSampler`.

    The MCMC and the prior draws have keys split from ``rng_key``. sampler: a
    :func:`nuts_sampler` of the same settings to reuse (its compiled programs),
    or None for a new one.
    """
    if sampler is None:
        sampler = nuts_sampler(config, priors, chains=chains, draws=draws, warmup=warmup,
                               chain_method=chain_method, dense_globals=dense_globals,
                               progress=progress)
    return sampler(rng_key, data)


#: numpyro's extra fields -> ArviZ's sample_stats names (as az.from_numpyro).
_STAT_NAMES = {"potential_energy": "lp", "adapt_state.step_size": "step_size",
               "num_steps": "n_steps", "accept_prob": "acceptance_rate"}


def _sample_stats(stats: dict) -> dict:
    """numpyro's extra fields as ArviZ's sample_stats (az.from_numpyro's renaming:
    lp = -potential energy, tree_depth = log2(n_steps) + 1)."""
    out = {}
    for k, v in stats.items():
        out[_STAT_NAMES.get(k, k)] = -v if k == "potential_energy" else v
        if k == "num_steps":
            out["tree_depth"] = np.log2(v).astype(int) + 1
    return out


def fit_features(features: pd.DataFrame, model: Model, *, chains: int = 4, draws: int = 1000,
                 warmup: int = 1000, seed: int = 0, priors: Priors = Priors(),
                 use_alpha2: bool = False, progress: bool = False,
                 attrs: dict | None = None, chain_method: str = CHAIN_METHOD,
                 dense_globals: bool = True, centred_batches: bool | None = None,
                 samplers: dict | None = None):
    """NUTS on a features table's weighed rows; returns (InferenceData, config, batch names).

    features: rows with mass_obs_mg (NaN rows are ignored), as from
    :func:`.features.campaign_features` or :func:`endostate.sim.features.simulate_features`.
    samplers: a dict the caller keeps between fits to reuse compiled samplers
    (:func:`nuts_sampler`, keyed by every static setting; the data's shapes
    need no key: a sampler compiles once per shape and initialises every
    chain from the data it is given); None builds one for this fit. The result
    does not depend on it.
    """
    az = import_arviz()
    feats = features.loc[features["mass_obs_mg"].notna()].reset_index(drop=True)
    batch_names = list(dict.fromkeys(str(b) for b in feats["batch"]))
    h = model.removal.n_harmonics
    data = model_data(feats, batch_names, h, float(model.removal.scale_resolution_g))
    config = default_config(data, len(batch_names), use_alpha2=use_alpha2,
                            centred_batches=centred_batches)
    settings = dict(chains=chains, draws=draws, warmup=warmup, chain_method=chain_method,
                    dense_globals=dense_globals, progress=progress)
    sampler = _sampler_of(samplers, config, priors, settings)
    posterior, stats, prior = sample_posterior(jax.random.PRNGKey(seed), data, config, priors,
                                               sampler=sampler, **settings)
    coords = {"run": list(feats["run_id"].astype(str)), "batch": batch_names,
              "harmonic": list(range(1, h + 1)), "harmonic_above_1": list(range(2, h + 1)),
              "term": [1, 2]}
    const = {c: ("run", feats[c].to_numpy()) for c in feats.columns
             if c not in ("run_id",) and feats[c].dtype != object
             and pd.api.types.is_numeric_dtype(feats[c])}
    const["batch_name"] = ("run", feats["batch"].astype(str).to_numpy())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # az.from_numpyro's groups, without its second trace of the model: the
        # prior draws of sampled sites are the prior, the rest (mass_obs_mg,
        # unobserved there) the prior predictive; observed_data keeps the
        # weighed masses themselves (the model observes a masked copy)
        idata = az.from_dict(
            posterior=posterior, sample_stats=_sample_stats(stats),
            prior={k: v[None] for k, v in prior.items() if k in posterior},
            prior_predictive={k: v[None] for k, v in prior.items() if k not in posterior},
            coords=coords, dims=DIMS)
        for group in ("posterior", "sample_stats", "prior", "prior_predictive"):
            idata[group].attrs.update(inference_library="numpyro",
                                      inference_library_version=numpyro.__version__)
        idata.add_groups(
            observed_data=xr.Dataset({"mass_obs_mg": ("run", np.asarray(data.mass_obs_mg))},
                                     coords={"run": coords["run"]}),
            constant_data=xr.Dataset(const, coords={"run": coords["run"]}))
    meta = {"posterior_format": POSTERIOR_FORMAT, "model_fingerprint": model.fingerprint,
            "model_name": model.name, "feature_version": FEATURE_VERSION,
            "n_theta_points": N_THETA_POINTS, "batch_names": json.dumps(batch_names),
            "config": json.dumps(config._asdict()), "priors": json.dumps(priors._asdict()),
            "chains": chains, "draws": draws, "warmup": warmup, "seed": seed,
            "endostate_version": __version__}
    meta.update(attrs or {})
    idata.posterior.attrs.update(meta)
    return idata, config, batch_names


def write_posterior(idata, path: str | Path) -> Path:
    """Write an InferenceData NetCDF atomically (h5netcdf)."""
    path = Path(path)
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata.to_netcdf(str(tmp), engine="h5netcdf")
    return path


def calibrate_campaign(campaign: Campaign | str | Path, model_path: str | Path | None = None,
                       out: str | Path | None = None, chains: int = 4, draws: int = 1000,
                       warmup: int = 1000, seed: int = 0, method: str = "ukf",
                       progress: bool = True, scheduler: str | None = "synchronous",
                       n_workers: int = 2) -> CalibrationResult:
    """Calibrate the removal model on the runs with both weighings; write the posterior.

    campaign: a folder or :class:`~endostate.io.Campaign`; out: the NetCDF
    (default CAMPAIGN/posterior.nc); method: filter for the run features (one of
    :data:`endostate.estimate.run.METHODS`; "ukf" smoothed). progress:
    progress bars for the features and the sampler. scheduler, n_workers: where
    the runs not in the feature cache are filtered (this process by default;
    :func:`.features.fleet_features`). Prints nothing else: the
    diagnostics table is ``result.format()`` (``endostate calibrate`` prints it)
    and ``result.warnings`` holds a line for each of R-hat > 1.01, ESS < 400,
    divergences and low E-BFMI.
    Raises EndostateInputError for a campaign without weighed runs (and for
    every bad input :func:`~endostate.io.read_campaign` finds).
    """
    t0 = time.perf_counter()
    for name, value, low in (("--chains", chains, 1), ("--draws", draws, 1),
                             ("--warmup", warmup, 0)):
        whole_number(value, name, low)
    camp = as_campaign(campaign)
    path = Path(out) if out is not None else camp.root / "posterior.nc"
    check_output_file(path, what="posterior file")
    if camp.weighed.empty:
        raise EndostateInputError(camp.root / "runs.csv",
                                  "no weighed run (calibration needs at least one run with "
                                  "both mass_before_g and mass_after_g)")
    method = est.check_method(method)
    model = load_model(model_path)
    features = campaign_features(camp, model, method=method, progress=progress,
                                 scheduler=scheduler, n_workers=n_workers)
    t1 = time.perf_counter()
    idata, config, _ = fit_features(features, model, chains=chains, draws=draws,
                                    warmup=warmup, seed=seed, progress=progress,
                                    attrs={"method": method,
                                           "campaign": str(camp.root)})
    t2 = time.perf_counter()
    table = diagnostics_table(idata)
    div = int(np.asarray(idata.sample_stats["diverging"]).sum())
    az = import_arviz()
    bfmi = np.asarray(az.bfmi(idata))
    notes = diagnostic_warnings(table, div, bfmi, chains)
    write_posterior(idata, path)
    result = CalibrationResult(
        idata=idata, path=path, diagnostics=table, divergences=div, bfmi=bfmi,
        warnings=notes, features=features.loc[features["mass_obs_mg"].notna()],
        seconds={"features": t1 - t0, "sampling": t2 - t1,
                 "total": time.perf_counter() - t0})
    return result
