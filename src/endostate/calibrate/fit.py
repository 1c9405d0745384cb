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
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from endostate.calibrate.features import FEATURE_VERSION, N_THETA_POINTS, campaign_features
from endostate.calibrate.model import (ModelConfig, ModelData, Priors, default_config,
                                       model_data, removal_model)
from endostate.errors import EndostateInputError
from endostate.io import Campaign, atomic_path, check_output_file, read_campaign
from endostate.parallel import enable_compilation_cache
from endostate.params import Model, load_model

#: Version of the posterior file layout; predict refuses any other.
POSTERIOR_FORMAT = "endostate-removal-posterior/1"
RHAT_MAX = 1.01
ESS_MIN = 400.0
BFMI_MIN = 0.3
#: NUTS chains on CPU: "sequential" (lax.map over chains) measured faster than
#: "vectorized" (vmap: the chains wait for the deepest tree) for 4 chains on
#: 2 cores, 27 runs: 7.0 s against 9.4 s a fit once compiled (a development
#: measurement; its notes are not in the repository).
CHAIN_METHOD = "sequential"
#: NUTS target acceptance (dual averaging of the step size).
TARGET_ACCEPT = 0.95

DIMS = {"batch_z": ["batch"], "batch_offset_c": ["batch_contrast"],
        "log_kappa_batch": ["batch"], "lambda_z": ["harmonic_above_1"],
        "chatter_lambda": ["harmonic"], "transmission_alpha_w": ["term"],
        "transmission_beta_deg": ["term"], "energy_force_z": ["run"],
        "energy_theta_z": ["run"], "band_z": ["run", "harmonic"], "e_s_j": ["run"],
        "mass_z": ["run"], "mass_obs_mg": ["run"]}


def _import_arviz():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import arviz as az
    return az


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
    az = _import_arviz()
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


def _coerce_campaign(campaign: Campaign | str | Path) -> Campaign:
    return campaign if isinstance(campaign, Campaign) else read_campaign(campaign)


_SAMPLER_CACHE: dict = {}


class Sampler:
    """NUTS (numpyro's kernel) for the model with static ``config``, compiled once.

    numpyro's ``MCMC`` retraces its loop on every run (seconds of Python work
    a fit); here the data are traced arguments of jitted functions that are
    built once per (config, priors, chains, draws, warmup, chain method, mass
    matrix) and reused for every data set of the same shapes, so benchmarks,
    tests and coverage runs that fit many campaigns pay the tracing once.
    NUTS settings: target acceptance 0.95 (0.9 left about one divergence per
    4000 draws at small sigma_run), maximum tree depth 10, step size and
    mass matrix adapted over the warmup (numpyro's windowed schedule); a dense
    mass matrix over the global coordinates (kappa, tau, lambda, alpha, beta,
    sigma trade off against each other, e.g. alpha_1 against beta_1 through
    E_t ~ alpha_1 T (theta - beta_1)), diagonal over the per-run latents. Each
    chain starts at uniform(-1, 1) draws of every unconstrained coordinate (all
    sampled sites are O(1) standard normals or a log scale).
    """

    def __init__(self, data: ModelData, config: ModelConfig, priors: Priors, chains: int,
                 draws: int, warmup: int, chain_method: str, dense_globals: bool):
        from functools import partial

        from numpyro.infer import Predictive
        from numpyro.infer.hmc import hmc
        from numpyro.infer.util import initialize_model

        self.chains, self.draws, self.warmup = chains, draws, warmup
        self.vectorized = chain_method == "vectorized" and chains > 1
        model = partial(removal_model, config=config, priors=priors)
        info, pe_gen, self._post_gen, _ = initialize_model(
            jax.random.PRNGKey(0), model, dynamic_args=True, model_args=(data,))
        self._proto = info.z
        init_fn, sample_fn = hmc(potential_fn_gen=pe_gen, algo="NUTS")
        dense = []
        if dense_globals:
            names = ("log_kappa_mean_z", "log_kappa_pop_z", "batch_sd_log_kappa", "lambda_z",
                     "alpha1_z", "beta1_z", "sigma_run_z", "batch_z", "batch_offset_c",
                     "alpha2_z", "beta2_z")
            dense = [tuple(n for n in names if n in info.z)]

        def init_one(key, z, data):
            return init_fn(z, num_warmup=warmup, dense_mass=dense,
                           target_accept_prob=TARGET_ACCEPT,
                           max_tree_depth=10, model_args=(data,), rng_key=key)

        def advance(state, data, n, collect):
            def step(st, _):
                st = sample_fn(st, model_args=(data,))
                if not collect:
                    return st, None
                return st, (st.z, st.diverging, st.energy, st.num_steps, st.accept_prob,
                            st.potential_energy, st.adapt_state.step_size)
            return jax.lax.scan(step, state, None, length=n)

        def over_chains(fn):
            if self.vectorized:
                return jax.vmap(fn, in_axes=(0, None))
            return lambda states, data: jax.lax.map(lambda st: fn(st, data), states)

        self._init = jax.jit(jax.vmap(init_one, in_axes=(0, 0, None)))
        self._advance = {}
        self._over_chains = over_chains
        self._advance_fn = advance
        self._constrain = jax.jit(lambda z, data: jax.vmap(jax.vmap(
            self._post_gen(data)))(z))
        n_prior = max(draws, 500)
        self._prior = jax.jit(lambda key, data: Predictive(
            partial(removal_model, config=config, priors=priors, observe=False),
            num_samples=n_prior)(key, data))

    def _chunk(self, n: int, collect: bool):
        key = (n, collect)
        if key not in self._advance:
            fn = self._over_chains(lambda st, data: self._advance_fn(st, data, n, collect))
            self._advance[key] = jax.jit(fn)
        return self._advance[key]

    @staticmethod
    def _chunk_length(warmup: int, draws: int, parts: int) -> int:
        """The largest divisor of gcd(warmup, draws) at most (warmup + draws) / parts."""
        import math

        g = math.gcd(warmup, draws)
        cap = max(1, (warmup + draws) // parts)
        return max(d for d in range(1, min(g, cap) + 1) if g % d == 0)

    def run(self, rng_key, data: ModelData, progress: bool = False) -> tuple[dict, dict, dict]:
        """(constrained samples, sample stats, prior draws); samples (chains, draws, ...)."""
        k_init, k_z, k_prior = jax.random.split(rng_key, 3)
        leaves, tree = jax.tree.flatten(self._proto)
        zkeys = jax.random.split(k_z, len(leaves))
        z0 = jax.tree.unflatten(tree, [jax.random.uniform(k, (self.chains,) + jnp.shape(x),
                                                          minval=-1.0, maxval=1.0)
                                       for k, x in zip(zkeys, leaves)])
        states = self._init(jax.random.split(k_init, self.chains), z0, data)
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=self.warmup + self.draws, unit="it",
                       desc=f"NUTS {self.chains} chain{'s' * (self.chains > 1)}")
        # one compiled chunk (collecting) serves warmup and sampling alike: the
        # chunk length divides both (about 20 chunks with progress, else as few
        # as possible), so NUTS is traced once
        n = self._chunk_length(self.warmup, self.draws, 20 if progress else 1)
        step = self._chunk(n, True)
        collected = []
        for i in range((self.warmup + self.draws) // n):
            states, out = step(states, data)
            if i * n >= self.warmup:
                collected.append(out)
            if bar is not None:
                jax.block_until_ready(out)
                bar.update(n)
                if collected:
                    bar.set_postfix(divergences=int(sum(np.sum(c[1]) for c in collected)))
        if bar is not None:
            bar.close()
        # each chunk's outputs are (chains, n, ...) vectorised or (chains, n, ...) mapped
        out = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=1), *collected)
        z, diverging, energy, num_steps, accept, potential, step_size = out
        samples = {k: np.asarray(v) for k, v in self._constrain(z, data).items()}
        num_steps = np.asarray(num_steps)
        stats = {"diverging": np.asarray(diverging), "energy": np.asarray(energy),
                 "n_steps": num_steps, "tree_depth": np.log2(np.maximum(num_steps, 1)).astype(
                     int) + 1, "acceptance_rate": np.asarray(accept),
                 "lp": -np.asarray(potential), "step_size": np.asarray(step_size)}
        prior = {k: np.asarray(v) for k, v in self._prior(k_prior, data).items()}
        return samples, stats, prior


def _sampler(data: ModelData, config: ModelConfig, priors: Priors, chains: int, draws: int,
             warmup: int, chain_method: str, dense_globals: bool) -> Sampler:
    key = (config, priors, chains, draws, warmup, chain_method, dense_globals)
    sampler = _SAMPLER_CACHE.get(key)
    if sampler is None:
        sampler = Sampler(data, config, priors, chains, draws, warmup, chain_method,
                          dense_globals)
        if len(_SAMPLER_CACHE) >= 8:
            _SAMPLER_CACHE.pop(next(iter(_SAMPLER_CACHE)))
        _SAMPLER_CACHE[key] = sampler
    return sampler


def fit_features(features: pd.DataFrame, model: Model, *, chains: int = 4, draws: int = 1000,
                 warmup: int = 1000, seed: int = 0, priors: Priors = Priors(),
                 use_alpha2: bool = False, progress: bool = False,
                 attrs: dict | None = None, chain_method: str = CHAIN_METHOD,
                 dense_globals: bool = True, centred_batches: bool | None = None):
    """NUTS on a features table's weighed rows; returns (InferenceData, config, batch names).

    features: rows with mass_obs_mg (NaN rows are ignored), as from
    :func:`.features.campaign_features` or :func:`endostate.sim.features.simulate_features`.
    """
    enable_compilation_cache()
    az = _import_arviz()
    feats = features.loc[features["mass_obs_mg"].notna()].reset_index(drop=True)
    batch_names = list(dict.fromkeys(str(b) for b in feats["batch"]))
    h = model.removal.n_harmonics
    data = model_data(feats, batch_names, h, float(model.removal.scale_resolution_g))
    config = default_config(data, len(batch_names), use_alpha2=use_alpha2,
                            centred_batches=centred_batches)
    sampler = _sampler(data, config, priors, chains, draws, warmup, chain_method, dense_globals)
    samples, stats, prior = sampler.run(jax.random.PRNGKey(seed), data, progress=progress)
    run_ids = list(feats["run_id"].astype(str))
    coords = {"run": run_ids, "batch": batch_names,
              "batch_contrast": list(range(1, len(batch_names))),
              "harmonic": list(range(1, h + 1)), "harmonic_above_1": list(range(2, h + 1)),
              "term": [1, 2]}
    observed = ["mass_obs_mg"]
    observed_data = {"mass_obs_mg": np.asarray(data.mass_obs_mg)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata = az.from_dict(
            posterior=samples, sample_stats=stats,
            prior={k: v[None] for k, v in prior.items() if k not in observed},
            prior_predictive={k: prior[k][None] for k in observed},
            observed_data=observed_data, coords=coords, dims=DIMS)
    const = {c: ("run", feats[c].to_numpy()) for c in feats.columns
             if c not in ("run_id",) and feats[c].dtype != object
             and pd.api.types.is_numeric_dtype(feats[c])}
    const["batch_name"] = ("run", feats["batch"].astype(str).to_numpy())
    import xarray as xr
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata.add_groups(constant_data=xr.Dataset(const, coords={"run": coords["run"]}))
    meta = {"posterior_format": POSTERIOR_FORMAT, "model_fingerprint": model.fingerprint,
            "model_name": model.name, "feature_version": FEATURE_VERSION,
            "n_theta_points": N_THETA_POINTS, "batch_names": json.dumps(batch_names),
            "config": json.dumps(config._asdict()), "priors": json.dumps(priors._asdict()),
            "chains": chains, "draws": draws, "warmup": warmup, "seed": seed}
    from endostate import __version__
    meta["endostate_version"] = __version__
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
    (default CAMPAIGN/posterior.nc); method: filter for the run features ("ukf",
    smoothed; falls back to "paper" with a warning if unavailable). progress:
    progress bars for the features and the sampler. scheduler, n_workers: where
    the runs not in the feature cache are filtered (this process by default;
    :func:`.features.fleet_features`). Prints nothing else: the
    diagnostics table is ``result.format()`` (``endostate calibrate`` prints it)
    and ``result.warnings`` holds a line for each of R-hat > 1.01, ESS < 400,
    divergences, low E-BFMI and a missing filter method.
    Raises EndostateInputError for a campaign without weighed runs (and for
    every bad input :func:`~endostate.io.read_campaign` finds).
    """
    t0 = time.perf_counter()
    for name, value, low in (("--chains", chains, 1), ("--draws", draws, 1),
                             ("--warmup", warmup, 0)):
        if isinstance(value, bool) or int(value) != value or value < low:
            raise EndostateInputError(name, f"expected a whole number >= {low}, got {value!r}")
    camp = _coerce_campaign(campaign)
    path = Path(out) if out is not None else camp.root / "posterior.nc"
    check_output_file(path, what="posterior file")
    if camp.weighed.empty:
        raise EndostateInputError(camp.root / "runs.csv",
                                  "no weighed run (calibration needs at least one run with "
                                  "both mass_before_g and mass_after_g)")
    model = load_model(model_path)
    features = campaign_features(camp, model, method=method, progress=progress,
                                 scheduler=scheduler, n_workers=n_workers)
    from endostate.estimate import run as est
    method_used = method if method in est.METHODS else "paper"
    t1 = time.perf_counter()
    idata, config, _ = fit_features(features, model, chains=chains, draws=draws,
                                    warmup=warmup, seed=seed, progress=progress,
                                    attrs={"method": method_used,
                                           "campaign": str(camp.root)})
    t2 = time.perf_counter()
    table = diagnostics_table(idata)
    div = int(np.asarray(idata.sample_stats["diverging"]).sum())
    az = _import_arviz()
    bfmi = np.asarray(az.bfmi(idata))
    notes = diagnostic_warnings(table, div, bfmi, chains)
    if method_used != method:
        notes.insert(0, f"filter method '{method}' unavailable: features from the paper's "
                        "estimator, energies without filter uncertainty")
    write_posterior(idata, path)
    result = CalibrationResult(
        idata=idata, path=path, diagnostics=table, divergences=div, bfmi=bfmi,
        warnings=notes, features=features.loc[features["mass_obs_mg"].notna()],
        seconds={"features": t1 - t0, "sampling": t2 - t1,
                 "total": time.perf_counter() - t0})
    return result
