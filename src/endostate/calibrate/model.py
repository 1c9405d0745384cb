"""The hierarchical removal model (DESIGN 5) in NumPyro, and its predictive.

Generative story for run i of batch b (features from :mod:`.features`):

    log kappa_b = log kappa_pop + tau z_b,             z_b ~ N(0, 1)
                  (sampled as the batch mean, the zero-sum offsets
                  (numpyro's ZeroSumNormal) and kappa_pop given the mean: an
                  exact change of coordinates, see removal_model; offsets
                  non-centred, or centred where every batch has >= 3 weighed
                  runs)
    E_tot,i = e_tot_i + zF_i sF_i + zT_i sT_i dE_i                  (filter uncertainty)
    theta_ik = theta_obs_ik + zT_i sT_i,  k < K                     (same angle offset)
    E_t,i = (T_i / K) sum_k sum_j alpha_j ((theta_ik - beta_j)+)^j
    P_ih = max(p_ih + zP_ih se_ih, 0)                               (spectrum uncertainty)
    E_s,i = max(E_tot,i - E_t,i, 0) (1 - P_cell(P_i; lambda))
    log M_i = log(kappa_b E_s,i + m0) + sigma_run u_i,  u_i ~ N(0, 1) (run scatter)
    mass_obs_i ~ N(M_i, s_read),  s_read = sqrt(2) r / sqrt(12)

zF, zT, zP ~ N(0, 1) are the energies' and band powers' latent errors (the
filter's and spectrum's uncertainty, fully correlated within a run's window,
see :mod:`.features`); they are switched off (static flags) when the features
carry no uncertainty (the paper's estimator). m0 = 1e-6 mg keeps the log finite
when E_s = 0 (a run whose transmission loss eats all the energy).

The mass likelihood: each weighing is read to r = 0.1 mg (``scale_resolution_g``)
and the removed mass is the difference of two readings, so the reading error is
the difference of two uniform rounding errors: triangular on (-r, r) with sd
r / sqrt(6) = 0.041 mg. The exact (triangular) likelihood has hard edges (log
density -inf outside |obs - M| < r), which NUTS handles badly; the normal
with the same sd is smooth and, since the run
scatter (5-20 % of masses of milligrams) is 10-100 times wider, the shape of
the reading error does not matter. M_i is integrated out where the weighed
mass is large against the reading (obs >= 5 s_read = 0.2 mg): then
obs ~ LogNormal(log(kappa_b E_s + m0), sqrt(sigma_run^2 + (s_read/obs)^2)),
the delta-method marginal (its neglected terms are of relative order
(s_read/obs)^2: 0.2 % at 1 mg, 4 % at the 0.2 mg threshold); this removes
one stiff latent a run (the weighing pins M_i to a fraction of a per cent,
which made NUTS take small steps and diverge where sigma_run moved): u_i is
then left to its prior. Smaller masses (readings of 0 to 0.2 mg) use u_i
(non-centred: there the weighing informs M_i weakly against the scatter)
with the normal reading likelihood, valid down to zero (the threshold's
choice: docs/decisions.md). Which runs are which is a mask computed from
the data inside the model, so the compiled sampler does not depend on it.

The predictive (:func:`predict_draws`) runs the same story forward through
the same function (:func:`run_removal`): fresh latents zF, zT, zP, u and, for
a batch the calibration never saw, a fresh z_b; the feature-level simulator
(:func:`endostate.sim.features.simulate_features`) draws its masses through it.

Priors (all sampled through standard normals, ``*_z`` sites, so every sampled
coordinate is O(1); physical values are deterministic sites). DESIGN 6's
ranges sit inside about +-1.5 prior sd of each, and tests/test_calibrate.py
checks the prior predictive covers them:

- log kappa_pop ~ N(log 0.16, 1.0): the range 0.05-0.5 mg/J is centre +-1.15 sd;
  wide because the paper's own kappa has unclear units (DESIGN 5).
- tau (batch sd of log kappa) ~ LogNormal(log 0.075, 0.75): P(tau < 0.02) =
  0.04, P(tau > 0.2) = 0.10, mean 0.10; a few batches barely inform tau, so
  its prior is what the predictive interval of an unseen batch carries: it
  must not exclude 0.2. Log-normal rather than half-normal: with batches
  weighed to a few per cent, a prior with mass at tau = 0 opens a funnel
  (offsets z_b = delta_b / tau) where NUTS diverged.
- lambda_2 ~ LogNormal(log 1.1, 0.5): 0.5-2 is -1.6..+1.2 sd (the paper's 0.9 inside).
- lambda_h, h >= 3 ~ LogNormal(log 15, 0.6): 5-30 is -1.8..+1.2 sd (paper 20).
- alpha_1 ~ LogNormal(log 0.018, 0.7) W/deg: 0.005-0.04 is -1.8..+1.1 sd.
- beta_1 ~ N(92.5, 5) deg: 85-100 is +-1.5 sd (the paper's 90 near the centre).
- alpha_2 (optional, off by default) ~ LogNormal(log 2e-4, 1.0) W/deg^2,
  beta_2 ~ N(92.5, 5) deg: a quadratic loss of the order of alpha_1's at 60 deg.
- sigma_run ~ LogNormal(log 0.11, 0.5): 0.05-0.2 is -1.6..+1.2 sd, and it stays
  away from 0, where a centred run latent would make a funnel.

The medians of lambda, alpha_1 and sigma_run sit nearer the middle of their
ranges than the geometric centre: kappa, alpha_1 and lambda_h trade off
(E_s rises as alpha_1 or lambda_h fall), so a prior centred low pulls kappa
low along that ridge for a typical value in the range (docs/decisions.md).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pandas as pd
from jax import Array

from endostate.calibrate.features import N_THETA_POINTS, band_columns, theta_columns
from endostate.physics import removal as rm

#: Width of the smoothed hinge in E_t (deg), see :func:`energies`.
HINGE_WIDTH_DEG = 0.5
#: Batches with at least this many weighed runs each get centred offsets.
CENTRED_MIN_RUNS = 3
#: Band-power errors below this sd of log(1 - P_cell) in every run are left out.
BAND_LOG_SD_MIN = 0.005
#: A weighed mass below this many reading sds (0.2 mg at 0.1 mg readings)
#: gets an explicit latent true mass; above it the true mass is marginalised.
SMALL_MASS_READINGS = 5.0
#: Floor added to the expected mass (mg) so log M stays finite when E_s = 0.
MASS_FLOOR_MG = 1e-6


class Priors(NamedTuple):
    """Prior hyper-parameters (see the module docstring for the reasons)."""

    log_kappa_loc: float = math.log(0.16)
    log_kappa_scale: float = 1.0
    batch_sd_median: float = 0.075
    batch_sd_log_sd: float = 0.75
    lambda2_median: float = 1.1
    lambda2_log_sd: float = 0.5
    lambda_high_median: float = 15.0
    lambda_high_log_sd: float = 0.6
    alpha1_median_w_per_deg: float = 0.018
    alpha1_log_sd: float = 0.7
    beta1_mean_deg: float = 92.5
    beta1_sd_deg: float = 5.0
    alpha2_median_w_per_deg2: float = 2e-4
    alpha2_log_sd: float = 1.0
    beta2_mean_deg: float = 92.5
    beta2_sd_deg: float = 5.0
    sigma_run_median: float = 0.11
    sigma_run_log_sd: float = 0.5


class ModelData(NamedTuple):
    """Run features as arrays (R runs, K angle points, H harmonics).

    batch_index: (R,) int into the calibration's batch list; duration_s (R,);
    e_tot_j, e_tot_force_sd_j, e_tot_dtheta_j_per_deg, theta_sd_deg: (R,);
    theta_deg: (R, K); band_powers_n2, band_powers_se_n2: (R, H);
    mass_obs_mg: (R,) (NaN for runs without weighings); reading_sd_mg: ().
    """

    batch_index: Array
    duration_s: Array
    e_tot_j: Array
    e_tot_force_sd_j: Array
    e_tot_dtheta_j_per_deg: Array
    theta_sd_deg: Array
    theta_deg: Array
    band_powers_n2: Array
    band_powers_se_n2: Array
    mass_obs_mg: Array
    reading_sd_mg: Array

    @property
    def n_runs(self) -> int:
        return int(self.e_tot_j.shape[0])


class ModelConfig(NamedTuple):
    """Static switches of the model (hashable; part of the posterior file)."""

    n_batches: int
    n_harmonics: int = 3
    use_alpha2: bool = False
    energy_uncertainty: bool = True
    band_uncertainty: bool = True
    centred_batches: bool = False


def reading_sd_mg(scale_resolution_g: float) -> float:
    """sd (mg) of a difference of two weighings each rounded to ``scale_resolution_g``."""
    return math.sqrt(2.0) * scale_resolution_g * 1000.0 / math.sqrt(12.0)


def model_data(features: pd.DataFrame, batch_names: list[str], n_harmonics: int,
               scale_resolution_g: float, n_points: int = N_THETA_POINTS) -> ModelData:
    """Arrays for the model from a features table (:func:`.features.campaign_features`).

    Batches not in ``batch_names`` get index -1 (an unseen batch: prediction only).
    """
    lookup = {b: i for i, b in enumerate(batch_names)}
    bands, ses = band_columns(n_harmonics)
    f = lambda c: jnp.asarray(features[c].to_numpy(dtype=float))  # noqa: E731
    mass = (features["mass_obs_mg"].to_numpy(dtype=float) if "mass_obs_mg" in features
            else np.full(len(features), np.nan))
    return ModelData(
        batch_index=jnp.asarray([lookup.get(str(b), -1) for b in features["batch"]], int),
        duration_s=f("duration_s"), e_tot_j=f("e_tot_j"),
        e_tot_force_sd_j=f("e_tot_force_sd_j"),
        e_tot_dtheta_j_per_deg=f("e_tot_dtheta_j_per_deg"), theta_sd_deg=f("theta_sd_deg"),
        theta_deg=jnp.asarray(features[theta_columns(n_points)].to_numpy(dtype=float)),
        band_powers_n2=jnp.asarray(features[bands].to_numpy(dtype=float)),
        band_powers_se_n2=jnp.asarray(features[ses].to_numpy(dtype=float)),
        mass_obs_mg=jnp.asarray(mass), reading_sd_mg=jnp.asarray(reading_sd_mg(scale_resolution_g)),
    )


def model_data_shapes(n_runs: int, n_harmonics: int, n_points: int = N_THETA_POINTS) -> ModelData:
    """The shapes and dtypes :func:`model_data` gives ``n_runs`` runs, as a
    ModelData of ``jax.ShapeDtypeStruct`` (to compile a program ahead of the
    data, :func:`endostate.calibrate.fit.compile_fit`)."""
    def vec(*shape, dtype=jnp.float64):
        return jax.ShapeDtypeStruct((int(n_runs), *shape), dtype)

    return ModelData(
        batch_index=vec(dtype=jnp.asarray([0]).dtype), duration_s=vec(), e_tot_j=vec(),
        e_tot_force_sd_j=vec(), e_tot_dtheta_j_per_deg=vec(), theta_sd_deg=vec(),
        theta_deg=vec(int(n_points)), band_powers_n2=vec(int(n_harmonics)),
        band_powers_se_n2=vec(int(n_harmonics)), mass_obs_mg=vec(),
        # model_data's jnp.asarray of a Python float: a weakly typed scalar
        reading_sd_mg=jax.ShapeDtypeStruct((), jnp.float64, weak_type=True))


def band_log_sd(data: ModelData, priors: Priors = Priors()) -> np.ndarray:
    """(R,) sd of log(1 - P_cell) that the band powers' standard errors cause
    (linearised, at the prior-median lambda)."""
    h = data.band_powers_n2.shape[1]
    lam = jnp.asarray([1.0, priors.lambda2_median] + [priors.lambda_high_median] * (h - 2))
    grad = jax.vmap(jax.grad(lambda b: jnp.log(jnp.maximum(
        1.0 - rm.chatter_fraction(b, lam), 1e-12))))(data.band_powers_n2)
    return np.asarray(jnp.sqrt(jnp.sum((grad * data.band_powers_se_n2) ** 2, axis=-1)))


def default_config(data: ModelData, n_batches: int, use_alpha2: bool = False,
                   priors: Priors = Priors(), centred_batches: bool | None = None) -> ModelConfig:
    """The static switches for a data set.

    The energy errors are latent when the features carry filter uncertainty;
    the band-power errors when they move log(1 - P_cell) by more than
    BAND_LOG_SD_MIN in some run (below that, at sigma_run >= 0.05, they add
    under 1 % to a run's variance). The batch offsets are centred (see
    :func:`removal_model`) when every batch has at least CENTRED_MIN_RUNS
    weighed runs, non-centred otherwise; ``centred_batches`` forces either.
    """
    energy = bool(np.any(np.asarray(data.e_tot_force_sd_j) > 0)
                  or np.any(np.asarray(data.theta_sd_deg) > 0))
    band = bool(np.max(band_log_sd(data, priors), initial=0.0) > BAND_LOG_SD_MIN)
    if centred_batches is None:
        idx = np.asarray(data.batch_index)
        counts = np.bincount(idx[idx >= 0], minlength=n_batches)
        centred_batches = bool(n_batches > 1 and counts.min() >= CENTRED_MIN_RUNS)
    return ModelConfig(n_batches=n_batches, n_harmonics=int(data.band_powers_n2.shape[1]),
                       use_alpha2=use_alpha2, energy_uncertainty=energy, band_uncertainty=band,
                       centred_batches=bool(centred_batches))


# --- physical parameters from the standard-normal coordinates ---------------

class RemovalDraw(NamedTuple):
    """Physical removal parameters (one draw, or a leading sample axis)."""

    log_kappa_pop: Array
    batch_sd_log_kappa: Array
    log_kappa_batch: Array  # (..., B)
    chatter_lambda: Array  # (..., H), lambda_1 = 1
    transmission_alpha_w: Array  # (..., 2)
    transmission_beta_deg: Array  # (..., 2)
    sigma_run: Array


def softplus_forward(x: Array) -> Array:
    """log(1 + e^x) as max(x, 0) + log1p(exp(-|x|)): the values of
    ``jax.nn.softplus`` (the same operations but its NaN select; tested equal,
    bit for bit), without its custom derivative, and twice as fast on CPU. For
    a predictive that is not differentiated (the live monitor's status)."""
    return jnp.maximum(x, 0.0) + jnp.log1p(jnp.exp(-jnp.abs(x)))


#: Exponents of :func:`hinge_mean_forward`'s factors are clipped to +-this (exp(2 x 350)
#: is finite), so no product overflows.
_HINGE_EXPONENT_MAX = 350.0


def hinge_mean_forward(theta_deg: Array, offset_deg: Array) -> Array:
    """mean_k w softplus((theta_k - offset) / w) (R,), w = HINGE_WIDTH_DEG: the
    first hinge term of :func:`energies` for a predictive that is not
    differentiated (the live monitor's status), from theta_deg (R, K) and
    offset_deg (R,) (beta_1 less the draw's angle shift).

    With c the run's mean angle, a_k = (theta_k - c) / w and b = (offset - c) / w,
    exp(-|x_k|) is exp(-a_k) exp(b) or exp(a_k) exp(-b), and sum_k log1p(e_k) is
    log prod_k (1 + e_k): under a vmap over posterior draws (theta the same for
    every draw) the angles' exponentials are computed once, so a draw costs two
    exponentials and one log instead of K of each. The same values as
    ``w softplus`` up to rounding: each factor 1 + e_k rounds (a term under
    1e-16 is lost: at most K x 1.1e-16 w in the sum). The exponents are clipped
    to +-350 so that no product overflows: exact to rounding while the angles
    lie within 175 deg (350 w) of their mean; an offset farther than that moves
    only terms under e^-70 where the angles span at most 140 deg (the monitor's
    histogram range). The product is at most 2^K: K up to 1000 (the features
    take 32 angles). Tested against the direct form.
    """
    w = HINGE_WIDTH_DEG
    lim = _HINGE_EXPONENT_MAX
    c = jnp.mean(theta_deg, axis=-1, keepdims=True)
    a = jnp.clip((theta_deg - c) / w, -lim, lim)                     # (R, K), per run
    b = jnp.clip((offset_deg[:, None] - c) / w, -lim, lim)           # (R, 1), per draw
    x = (theta_deg - offset_deg[:, None]) / w
    e = jnp.where(x > 0, jnp.exp(-a) * jnp.exp(b), jnp.exp(a) * jnp.exp(-b))
    k = theta_deg.shape[-1]
    return w * (jnp.sum(jnp.maximum(x, 0.0), axis=-1) + jnp.log(jnp.prod(1.0 + e, axis=-1))) / k


def energies(data: ModelData, lam: Array, alpha_w: Array, beta_deg: Array,
             z_force: Array | None = None, z_theta: Array | None = None,
             z_band: Array | None = None, use_alpha2: bool = True,
             softplus=jax.nn.softplus, hinge_mean=None) -> tuple[Array, Array, Array]:
    """(E_tot, E_t, P_cell) per run for one parameter draw; z's are the latent errors (R,), (R,H).

    E_t uses the hinge smoothed over HINGE_WIDTH_DEG = 0.5 deg
    (:func:`~endostate.physics.removal.transmission_power_smooth_w`): a run's
    angle is nearly constant over its window, so the exact hinge makes E_t(beta)
    kink at each run's angle, and NUTS diverges there. The smoothing adds at
    most 0.35 deg x alpha_1 (< 0.015 W, under 1 % of the grinding power) and is
    well inside the filter's angle uncertainty. softplus: the hinge's function
    (:func:`softplus_forward` gives the same values where no gradient is taken).
    hinge_mean: None, or :func:`hinge_mean_forward` for the first hinge's mean
    (the same values, cheaper under a vmap over draws; no gradient).
    """
    e_tot = data.e_tot_j
    theta = data.theta_deg
    shift = jnp.zeros_like(e_tot)
    if z_force is not None:
        e_tot = e_tot + z_force * data.e_tot_force_sd_j
    if z_theta is not None:
        shift = z_theta * data.theta_sd_deg
        e_tot = e_tot + shift * data.e_tot_dtheta_j_per_deg
        theta = theta + shift[:, None]
    # sum_i alpha_i mean_k h(theta_k - beta_i)^i, with the softplus hinge h of
    # transmission_power_smooth_w (written out: integer powers, and the i = 2
    # term only where alpha_2 is on, keep the gradient cheap)
    w = HINGE_WIDTH_DEG
    if hinge_mean is None:
        hinge1 = w * softplus((theta - beta_deg[0]) / w)
        e_t = alpha_w[0] * jnp.mean(hinge1, axis=-1)
    else:   # from the unshifted angles: their part is the same for every draw
        e_t = alpha_w[0] * hinge_mean(data.theta_deg, beta_deg[0] - shift)
    if use_alpha2:
        hinge2 = w * softplus((theta - beta_deg[1]) / w)
        e_t = e_t + alpha_w[1] * jnp.mean(hinge2 * hinge2, axis=-1)
    e_t = data.duration_s * e_t
    bands = data.band_powers_n2
    if z_band is not None:
        bands = jnp.maximum(bands + z_band * data.band_powers_se_n2, 0.0)
    return e_tot, e_t, rm.chatter_fraction(bands, lam)


class RunLatents(NamedTuple):
    """Standard-normal latents of R runs (one parameter draw).

    energy_force_z, energy_theta_z: (R,) the energies' filter errors (zF, zT);
    band_z: (R, H) the band powers' errors (zP); mass_z: (R,) the run scatter (u).
    Zeros where the model switches a latent off.
    """

    energy_force_z: Array
    energy_theta_z: Array
    band_z: Array
    mass_z: Array


class RunRemoval(NamedTuple):
    """What one parameter draw says of R runs (each (R,)).

    e_tot_j, e_t_j (J), p_cell: the true energies and chatter fraction behind
    the features; e_s_j = max(E_tot - E_t, 0) (1 - P_cell) (J); kappa_mg_per_j:
    the run's batch kappa; log_run_scatter = sigma_run u; median_mass_mg =
    kappa E_s (the median over run scatter); mass_mg = kappa E_s exp(sigma_run u).
    """

    e_tot_j: Array
    e_t_j: Array
    p_cell: Array
    e_s_j: Array
    kappa_mg_per_j: Array
    log_run_scatter: Array
    median_mass_mg: Array
    mass_mg: Array


def run_removal(data: ModelData, lam: Array, alpha_w: Array, beta_deg: Array,
                log_kappa_run: Array, sigma_run: Array, latents: RunLatents,
                use_alpha2: bool = True, softplus=jax.nn.softplus,
                hinge_mean=None) -> RunRemoval:
    """The generative story of the module docstring for one parameter draw, given its latents.

    lam: (H,); alpha_w, beta_deg: (2,) (W/deg^i, deg); log_kappa_run: (R,) the
    log kappa (mg/J) of each run's batch; sigma_run: (). The model
    (:func:`removal_model`), the predictive (:func:`predict_draws`) and so the
    feature-level simulator all compute runs through this one function.
    softplus, hinge_mean: the hinge's (:func:`energies`).
    """
    e_tot, e_t, p_cell = energies(data, lam, alpha_w, beta_deg, latents.energy_force_z,
                                  latents.energy_theta_z, latents.band_z, use_alpha2=use_alpha2,
                                  softplus=softplus, hinge_mean=hinge_mean)
    e_s = rm.useful_energy_j(e_tot, e_t, p_cell)
    kappa = jnp.exp(log_kappa_run)
    median = rm.removed_mass_mg(kappa, e_s)
    scatter = sigma_run * latents.mass_z
    return RunRemoval(e_tot_j=e_tot, e_t_j=e_t, p_cell=p_cell, e_s_j=e_s, kappa_mg_per_j=kappa,
                      log_run_scatter=scatter, median_mass_mg=median,
                      mass_mg=median * jnp.exp(scatter))


def removal_model(data: ModelData, config: ModelConfig, priors: Priors = Priors(),
                  observe: bool = True) -> None:
    """NumPyro model of the weighed runs in ``data`` (see the module docstring).

    observe=False leaves mass_obs_mg unobserved (prior predictive).
    """
    p = priors
    h = config.n_harmonics
    r = data.n_runs
    # log kappa_pop ~ N(loc, s), log kappa_b = log kappa_pop + tau z_b, z_b ~ N(0, 1),
    # sampled exactly but in coordinates that the data do not bend: the batch
    # mean m = log kappa_pop + tau mean(z) (what the weighings pin down), the
    # zero-sum offsets tau (z_b - mean(z)) ~ ZeroSumNormal(tau) (independent of
    # mean(z)), and log kappa_pop given m. The offsets are non-centred (tau
    # times a ZeroSumNormal(1)) or, when every batch is weighed enough to pin
    # its kappa (config.centred_batches), centred: ZeroSumNormal(tau) itself,
    # whose B - 1 unconstrained coordinates are N(0, tau) in an orthonormal
    # basis of the zero-sum subspace (numpyro's ZeroSumTransform, log-Jacobian
    # 0). Why centred where batches are well weighed: docs/decisions.md.
    b = config.n_batches
    s2 = p.log_kappa_scale ** 2
    tau = numpyro.sample("batch_sd_log_kappa",
                         dist.LogNormal(math.log(p.batch_sd_median), p.batch_sd_log_sd))
    t2 = tau ** 2 / b
    m = p.log_kappa_loc + jnp.sqrt(s2 + t2) * numpyro.sample(
        "log_kappa_mean_z", dist.Normal(0.0, 1.0))
    if b > 1 and config.centred_batches:
        offsets = numpyro.sample("batch_offset", dist.ZeroSumNormal(tau, event_shape=(b,)))
    elif b > 1:
        offsets = tau * numpyro.sample("batch_z", dist.ZeroSumNormal(1.0, event_shape=(b,)))
    else:
        offsets = jnp.zeros(1)
    log_kappa_b = numpyro.deterministic("log_kappa_batch", m + offsets)
    log_kappa_pop = (p.log_kappa_loc + s2 / (s2 + t2) * (m - p.log_kappa_loc)
                     + jnp.sqrt(s2 * t2 / (s2 + t2)) * numpyro.sample(
                         "log_kappa_pop_z", dist.Normal(0.0, 1.0)))
    numpyro.deterministic("kappa_pop_mg_per_j", jnp.exp(log_kappa_pop))
    lam_z = numpyro.sample("lambda_z", dist.Normal(0.0, 1.0).expand([h - 1]).to_event(1))
    med = jnp.asarray([p.lambda2_median] + [p.lambda_high_median] * (h - 2))
    sd = jnp.asarray([p.lambda2_log_sd] + [p.lambda_high_log_sd] * (h - 2))
    lam = numpyro.deterministic("chatter_lambda", jnp.concatenate(
        [jnp.ones(1), jnp.exp(jnp.log(med) + sd * lam_z)]))
    alpha1 = p.alpha1_median_w_per_deg * jnp.exp(
        p.alpha1_log_sd * numpyro.sample("alpha1_z", dist.Normal(0.0, 1.0)))
    beta1 = p.beta1_mean_deg + p.beta1_sd_deg * numpyro.sample("beta1_z", dist.Normal(0.0, 1.0))
    if config.use_alpha2:
        alpha2 = p.alpha2_median_w_per_deg2 * jnp.exp(
            p.alpha2_log_sd * numpyro.sample("alpha2_z", dist.Normal(0.0, 1.0)))
        beta2 = p.beta2_mean_deg + p.beta2_sd_deg * numpyro.sample(
            "beta2_z", dist.Normal(0.0, 1.0))
    else:
        alpha2, beta2 = jnp.zeros(()), beta1
    alpha_w = numpyro.deterministic("transmission_alpha_w", jnp.stack([alpha1, alpha2]))
    beta_deg = numpyro.deterministic("transmission_beta_deg", jnp.stack([beta1, beta2]))
    sigma = numpyro.deterministic("sigma_run", p.sigma_run_median * jnp.exp(
        p.sigma_run_log_sd * numpyro.sample("sigma_run_z", dist.Normal(0.0, 1.0))))

    with numpyro.plate("run", r):
        z_f = z_t = jnp.zeros(r)
        z_p = jnp.zeros((r, h))
        if config.energy_uncertainty:
            z_f = numpyro.sample("energy_force_z", dist.Normal(0.0, 1.0))
            z_t = numpyro.sample("energy_theta_z", dist.Normal(0.0, 1.0))
        if config.band_uncertainty:
            z_p = numpyro.sample("band_z", dist.Normal(0.0, 1.0).expand([r, h]).to_event(1))
    with numpyro.plate("run_mass", r):
        mass_z = numpyro.sample("mass_z", dist.Normal(0.0, 1.0))
    run = run_removal(data, lam, alpha_w, beta_deg, log_kappa_b[data.batch_index], sigma,
                      RunLatents(z_f, z_t, z_p, mass_z), use_alpha2=config.use_alpha2)
    numpyro.deterministic("e_s_j", run.e_s_j)
    log_mean = jnp.log(run.median_mass_mg + MASS_FLOOR_MG)
    log_m = log_mean + run.log_run_scatter
    obs = data.mass_obs_mg
    read = data.reading_sd_mg
    # runs weighed below SMALL_MASS_READINGS reading sds: explicit latent mass;
    # a traced mask (not a static split), so every data set of a shape shares
    # one compiled sampler
    small = obs < SMALL_MASS_READINGS * read
    with numpyro.plate("run_mass", r):
        if not observe:
            numpyro.sample("mass_obs_mg", dist.Normal(jnp.exp(log_m), read))
        else:
            # log M ~ N(log mean, sigma) and obs ~ N(M, read) with read << M: the
            # marginal of obs is log-normal with sd sqrt(sigma^2 + (read / obs)^2)
            safe = jnp.where(small, 1.0, obs)
            scale = jnp.sqrt(sigma ** 2 + (read / safe) ** 2)
            numpyro.sample("mass_obs_mg", dist.LogNormal(log_mean, scale).mask(~small),
                           obs=safe)
            numpyro.sample("mass_obs_small_mg",
                           dist.Normal(jnp.exp(jnp.where(small, log_m, 0.0)), read).mask(small),
                           obs=jnp.where(small, obs, 0.0))


#: The posterior variables a predictive needs (the physical parameters).
PREDICTIVE_VARIABLES = ("kappa_pop_mg_per_j", "batch_sd_log_kappa", "log_kappa_batch",
                        "chatter_lambda", "transmission_alpha_w", "transmission_beta_deg",
                        "sigma_run")


def draw_from_samples(samples: dict) -> RemovalDraw:
    """Physical parameters from a posterior (or prior) sample dict with a leading axis."""
    return RemovalDraw(
        log_kappa_pop=jnp.log(jnp.asarray(samples["kappa_pop_mg_per_j"])),
        batch_sd_log_kappa=jnp.asarray(samples["batch_sd_log_kappa"]),
        log_kappa_batch=jnp.asarray(samples["log_kappa_batch"]),
        chatter_lambda=jnp.asarray(samples["chatter_lambda"]),
        transmission_alpha_w=jnp.asarray(samples["transmission_alpha_w"]),
        transmission_beta_deg=jnp.asarray(samples["transmission_beta_deg"]),
        sigma_run=jnp.asarray(samples["sigma_run"]),
    )


def draw_from_posterior(posterior) -> RemovalDraw:
    """Physical parameters of an InferenceData posterior group (chain, draw, ...), its
    chains and draws flattened into one leading axis S = chains x draws (chain-major)."""
    return draw_from_samples({v: np.asarray(posterior[v].values).reshape(
        (-1,) + tuple(posterior[v].shape[2:])) for v in PREDICTIVE_VARIABLES})


def new_batch_ids(batches, batch_names: list[str]) -> np.ndarray:
    """(R,) int: for each run's batch not in ``batch_names`` (an unseen batch), its
    number among the unseen batches in order of first appearance; 0 for seen ones."""
    batches = [str(b) for b in batches]
    unseen = {b: i for i, b in enumerate(dict.fromkeys(
        b for b in batches if b not in set(batch_names)))}
    return np.asarray([unseen.get(b, 0) for b in batches], dtype=int)


class MassDraws(NamedTuple):
    """Predictive draws (S, R) of each run's removed mass and of the energies behind it.

    mass_mg: predictive removed mass (mg); expected_mass_mg: its mean over run
    scatter (and, for an unseen batch, over the batch spread) given the draw's
    energies. e_tot_j, e_t_j (J), p_cell, e_s_j (J): the energies of the same
    draws; kappa_mg_per_j: the run's batch kappa in that draw (a fresh batch's
    for an unseen one); log_run_scatter: sigma_run u. Invariant:
    mass_mg = kappa_mg_per_j e_s_j exp(log_run_scatter).
    """

    mass_mg: Array
    expected_mass_mg: Array
    e_tot_j: Array
    e_t_j: Array
    p_cell: Array
    e_s_j: Array
    kappa_mg_per_j: Array
    log_run_scatter: Array


class PredictLatents(NamedTuple):
    """The predictive's draws that do not depend on the runs' features (S draws, R runs).

    latents: :class:`RunLatents`, each (S, R) or (S, R, H); log_kappa_run: (S, R)
    the log kappa (mg/J) of each run's batch (a fresh batch's for an unseen one);
    mean_kappa_mg_per_j: (S, R) kappa's mean over the batch spread (the seen
    batch's kappa; exp(log kappa_pop + tau^2 / 2) for an unseen one).
    """

    latents: RunLatents
    log_kappa_run: Array
    mean_kappa_mg_per_j: Array


def predict_latents(rng_key: Array, draw: RemovalDraw, batch_index: Array, config: ModelConfig,
                    new_batch_ids: Array | None = None) -> PredictLatents:
    """The first half of :func:`predict_draws`: its fresh latents and batch kappas
    for R runs of batches ``batch_index`` (R,) (-1: unseen), from ``rng_key``
    (the same draws :func:`predict_draws` takes with that key). Pure, traceable."""
    s = draw.sigma_run.shape[0]
    r = batch_index.shape[0]
    h = config.n_harmonics
    kf, kt, kp, kb, kr = jax.random.split(rng_key, 5)
    zeros = jnp.zeros((s, r))
    latents = RunLatents(
        energy_force_z=jax.random.normal(kf, (s, r)) if config.energy_uncertainty else zeros,
        energy_theta_z=jax.random.normal(kt, (s, r)) if config.energy_uncertainty else zeros,
        band_z=(jax.random.normal(kp, (s, r, h)) if config.band_uncertainty
                else jnp.zeros((s, r, h))),
        mass_z=jax.random.normal(kr, (s, r)))
    seen = batch_index >= 0
    if new_batch_ids is None:
        new_batch_ids = jnp.where(seen, 0, jnp.arange(r))
    z_new = jax.random.normal(kb, (s, r))[:, jnp.clip(jnp.asarray(new_batch_ids), 0, r - 1)]
    tau = draw.batch_sd_log_kappa[:, None]
    log_k_seen = draw.log_kappa_batch[:, jnp.clip(batch_index, 0, None)]
    log_k = jnp.where(seen, log_k_seen, draw.log_kappa_pop[:, None] + tau * z_new)
    mean_kappa = jnp.where(seen, jnp.exp(log_k_seen),
                           jnp.exp(draw.log_kappa_pop[:, None] + 0.5 * tau ** 2))
    return PredictLatents(latents=latents, log_kappa_run=log_k, mean_kappa_mg_per_j=mean_kappa)


def predict_given_latents(draw: RemovalDraw, data: ModelData, config: ModelConfig,
                          latents: PredictLatents, softplus=jax.nn.softplus,
                          hinge_mean=None) -> MassDraws:
    """The second half of :func:`predict_draws`: each draw's runs through
    :func:`run_removal` given :func:`predict_latents`' draws (S, R). Pure,
    traceable. softplus, hinge_mean: the hinge's (:func:`softplus_forward` and
    :func:`hinge_mean_forward`: the same values, for a predictive not differentiated)."""
    run = jax.vmap(lambda lam, a, b, lk, sig, z: run_removal(
        data, lam, a, b, lk, sig, z, use_alpha2=config.use_alpha2, softplus=softplus,
        hinge_mean=hinge_mean))(
            draw.chatter_lambda, draw.transmission_alpha_w, draw.transmission_beta_deg,
            latents.log_kappa_run, draw.sigma_run, latents.latents)
    sigma = draw.sigma_run[:, None]
    return MassDraws(mass_mg=run.mass_mg,
                     expected_mass_mg=(jnp.exp(0.5 * sigma ** 2) * latents.mean_kappa_mg_per_j
                                       * run.e_s_j),
                     e_tot_j=run.e_tot_j, e_t_j=run.e_t_j, p_cell=run.p_cell, e_s_j=run.e_s_j,
                     kappa_mg_per_j=run.kappa_mg_per_j, log_run_scatter=run.log_run_scatter)


@partial(jax.jit, static_argnames=("config",))
def predict_draws(rng_key: Array, draw: RemovalDraw, data: ModelData,
                  config: ModelConfig, new_batch_ids: Array | None = None) -> MassDraws:
    """The removal predictive: for each of S parameter draws, every run of ``data``.

    draw: posterior or prior draws with a leading sample axis S
    (:func:`draw_from_samples`); data: R runs' features (:func:`model_data`;
    its weighings are not used: predict is what the model says before
    weighing). Per draw, through :func:`run_removal`: fresh latent energy and
    band errors (the filter's uncertainty, where ``config`` has them on), the
    run's batch kappa or, for a batch the calibration never saw (batch_index
    -1), a fresh batch offset tau z_b shared by the runs with the same
    ``new_batch_ids`` entry (ints in 0..R-1; default: each unseen run its own
    batch), and a fresh run scatter. Returns :class:`MassDraws`, each (S, R).

    expected_mass_mg = kappa E_s exp(sigma^2/2) for a seen batch and
    kappa_pop E_s exp(sigma^2/2) exp(tau^2/2) for an unseen one.
    Jitted (``config`` static); deterministic in ``rng_key``. It is
    :func:`predict_latents` (what does not depend on the features) then
    :func:`predict_given_latents`, so a caller predicting the same runs again
    and again (the live monitor) draws the latents once.
    """
    return predict_given_latents(draw, data, config, predict_latents(
        rng_key, draw, data.batch_index, config, new_batch_ids))


def summarize_draws(draws: np.ndarray, prefix: str) -> dict[str, np.ndarray]:
    """Mean, sd and 5/50/95 % quantiles over the sample axis 0 of (S, R) draws."""
    d = np.asarray(draws)
    q = np.quantile(d, [0.05, 0.5, 0.95], axis=0)
    return {f"{prefix}mean_mg": d.mean(0), f"{prefix}sd_mg": d.std(0, ddof=1),
            f"{prefix}q05_mg": q[0], f"{prefix}q50_mg": q[1], f"{prefix}q95_mg": q[2]}
