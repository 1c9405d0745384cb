"""The grinding planner (``endostate plan``, DESIGN 9).

A setting is a bend theta (deg), a contact force F (N) and a spindle speed
(rpm), held while grinding (DESIGN 6 protocol). Ground for T seconds at a
setting, a run's features are those of a constant angle and force: E_tot =
T mu(theta) F v, E_t = T P_t(theta) (the K angle points all theta), the filter's
uncertainty of a typical run (:data:`PLAN_FORCE_SD_N`, :data:`PLAN_THETA_SD_DEG`,
the feature-level simulator's defaults), and the chatter band-power shares
of the calibration run nearest in (bend, force) when the posterior file
carries the calibration's features (``constant_data``), else none (P_cell =
0, said in ``notes``). Every term is proportional to T, so the predictive
removal rate r = M(T) / T (mg/s) does not depend on T; its draws come from the
one predictive (:func:`endostate.monitor.kernel.predict_mass_draws`).

From the rate draws, for a target m:

* time to reach the target: t = m / r, median m / q50(r), 90 % interval
  [m / q95(r), m / q05(r)];
* the monitor's stop (the first time P(M >= m) reaches confidence c, the
  monitor seeing these features): t_stop = m / q_(1-c)(r); the removal at
  that stop is M = r t_stop, so P(overshoot > 20 %) = P(r > 1.2 q_(1-c)(r))
  and the median overshoot q50(r) / q_(1-c)(r) - 1;
* the fixed-time rule of the point model: t_point = m / r_point, r_point
  the paper's deterministic chain with the posterior-median parameters
  (:func:`point_rate`; the model file's Table 3 kappa has unclear units,
  DESIGN 5, so the point model is the calibrated one).

Least risk: over a grid of bends (95-150 deg) and forces (0.5-5 N) the
setting with the smallest P(overshoot > 20 %) at the stop rule (ties: the
shortest stop time).

Value of a test coupon (a new batch): the batch's kappa is unknown, its
spread the population's (tau). Method: the new batch is given one log-kappa
per posterior draw, log kappa_pop + tau z (z standard normal, numpy, seeded),
as an extra "seen" batch, so the predictive gives each draw's coupon mass
and the job's rate with that batch. A coupon is the job itself ground for
its median time and weighed: for each of ``n_coupons`` simulated weighings
(the coupon mass of a random draw, plus the scale's reading error), every
draw is reweighted by the likelihood of that weighing, log-normal
(log(kappa_b E_s), sigma_run) (importance sampling of the posterior
conditioned on the weighing); the time interval, stop time and overshoot are
recomputed with the weights and averaged over the simulated coupons. The
shrink is 1 - (mean width with a coupon) / (width without). The effective
sample size of the weights is reported (mean over coupons).

The realised overshoot of each simulated coupon's world (``sim_overshoot_*``,
(n_coupons,) each): the draw s that made the coupon is that world's truth, so
the job's true rate there is rate[s] (that draw's batch kappa, the job's own
run scatter) and its overshoot at the stop without / with the coupon is
rate[s] t_stop / target - 1. These are what a study that grinds real jobs
measures (benchmarks/eval_monitor.py compares them, same statistic, with the
realised overshoots of simulated campaigns).
"""

from __future__ import annotations

import io
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from endostate.calibrate.features import N_THETA_POINTS
from endostate.calibrate.model import ModelData, reading_sd_mg
from endostate.errors import EndostateInputError
from endostate.io import atomic_path, check_output_file, read_inference_data, write_table
from endostate.monitor.kernel import (Posterior, batch_index, load_posterior, predict_mass,
                                      predict_mass_draws)
from endostate.params import Model, load_model
from endostate.physics import removal as rm

#: Filter uncertainty of a typical run assumed by the planner.
PLAN_FORCE_SD_N = 0.03
PLAN_THETA_SD_DEG = 0.5
#: The least-risk grid.
BEND_GRID_DEG = tuple(float(x) for x in np.arange(95.0, 150.1, 5.0))
FORCE_GRID_N = tuple(float(x) for x in np.arange(0.5, 5.01, 0.5))
#: Simulated coupons for the value of a coupon.
N_COUPONS = 200


class Setting(NamedTuple):
    bend_deg: float
    force_n: float
    spindle_rpm: float


def setting_data(model: Model, settings: list[Setting], duration_s: float,
                 batch: int, shares: np.ndarray | None = None,
                 tool_diameter_mm: float | None = None) -> ModelData:
    """ModelData (R = len(settings)) of runs ground duration_s at each setting.

    shares: (R, H) band-power shares P_h / P_1 (None: no chatter)."""
    r = model.removal
    dia = float(r.tool_diameter_mm if tool_diameter_mm is None else tool_diameter_mm)
    th = np.array([s.bend_deg for s in settings], float)
    f = np.array([s.force_n for s in settings], float)
    rpm = np.array([s.spindle_rpm for s in settings], float)
    gamma = np.deg2rad(th) - np.pi / 2
    mu = float(r.mu_amplitude) * np.cos(gamma - float(r.mu_phase_rad))
    dmu = -float(r.mu_amplitude) * np.sin(gamma - float(r.mu_phase_rad))
    v = np.asarray(rm.surface_speed_m_per_s(rpm, dia))
    n = len(settings)
    h = r.n_harmonics
    p1 = 0.5 * (0.2 * f) ** 2
    sh = np.zeros((n, h)) if shares is None else np.asarray(shares, float)
    sh[:, 0] = 1.0
    bands = p1[:, None] * sh
    T = np.full(n, float(duration_s))
    return ModelData(
        batch_index=jnp.full(n, batch, jnp.int64), duration_s=jnp.asarray(T),
        e_tot_j=jnp.asarray(T * mu * f * v),
        e_tot_force_sd_j=jnp.asarray(T * np.abs(mu) * v * PLAN_FORCE_SD_N),
        e_tot_dtheta_j_per_deg=jnp.asarray(T * dmu * f * v * np.pi / 180.0),
        theta_sd_deg=jnp.full(n, PLAN_THETA_SD_DEG),
        theta_deg=jnp.asarray(np.repeat(th[:, None], N_THETA_POINTS, axis=1)),
        band_powers_n2=jnp.asarray(bands), band_powers_se_n2=jnp.zeros((n, h)),
        mass_obs_mg=jnp.full(n, jnp.nan),
        reading_sd_mg=jnp.asarray(reading_sd_mg(float(r.scale_resolution_g))))


def _wq(x: np.ndarray, w: np.ndarray, probs) -> np.ndarray:
    """Weighted quantiles of x (S,) with weights w (S,) (inverse of the weighted CDF)."""
    o = np.argsort(x)
    c = np.cumsum(w[o])
    c = c / c[-1]
    return np.interp(np.asarray(probs), c, x[o])


def rate_summary(rate: np.ndarray, target_mg: float, confidence: float,
                 w: np.ndarray | None = None) -> dict:
    """Time to target, stop time and overshoot from rate draws (mg/s) (module doc)."""
    w = np.ones_like(rate) if w is None else w
    q05, q50, q95, qc = _wq(rate, w, [0.05, 0.5, 0.95, 1.0 - confidence])
    if not qc > 0:   # the transmission loss eats the energy: the target is out of reach
        keys = ("time_q50_s", "time_q05_s", "time_q95_s", "time_width_s", "stop_s",
                "p_overshoot20", "overshoot_median")
        return dict.fromkeys(keys, math.nan)
    over = np.sum(w * (rate > 1.2 * qc)) / np.sum(w)
    return {"time_q50_s": target_mg / q50, "time_q05_s": target_mg / q95,
            "time_q95_s": target_mg / q05, "time_width_s": target_mg / q05 - target_mg / q95,
            "stop_s": target_mg / qc, "p_overshoot20": float(over),
            "overshoot_median": float(q50 / qc - 1.0)}


def _shares(posterior_path, model: Model, settings: list[Setting]):
    """Band shares of the nearest calibration run, or None (no constant_data)."""
    idata = read_inference_data(posterior_path)
    if "constant_data" not in idata.groups():
        return None
    cd = idata.constant_data
    h = model.removal.n_harmonics
    names = [f"band_power{k + 1}_n2" for k in range(h)]
    if not all(c in cd for c in names + ["theta_mean_deg", "force_mean_n"]):
        return None
    bands = np.stack([np.asarray(cd[c].values, float) for c in names], axis=1)
    th = np.asarray(cd["theta_mean_deg"].values, float)
    f = np.asarray(cd["force_mean_n"].values, float)
    ok = np.isfinite(bands).all(1) & (bands[:, 0] > 0)
    if not ok.any():
        return None
    bands, th, f = bands[ok], th[ok], f[ok]
    out = []
    for s in settings:
        i = int(np.argmin(((th - s.bend_deg) / 55.0) ** 2 + ((f - s.force_n) / 4.5) ** 2))
        out.append(bands[i] / bands[i, 0])
    return np.array(out)


class PlanResult(NamedTuple):
    """What :func:`plan_grind` found (tables as DataFrames, the plot as PNG bytes)."""

    setting: dict
    grid: pd.DataFrame
    best: dict
    coupon: dict | None
    plot_png: bytes
    notes: list

    def format(self) -> str:
        s = self.setting
        lines = [f"target {s['target_mg']:g} mg at bend {s['bend_deg']:g} deg, force "
                 f"{s['force_n']:g} N, {s['spindle_rpm']:g} rpm ({s['batch_kind']}):",
                 f"  grinding time {s['time_q50_s']:.2f} s (90 % interval "
                 f"{s['time_q05_s']:.2f}-{s['time_q95_s']:.2f} s)",
                 f"  monitor stop (confidence {s['confidence']:g}) at {s['stop_s']:.2f} s: "
                 f"P(overshoot > 20 %) {s['p_overshoot20']:.3f}, median overshoot "
                 f"{100 * s['overshoot_median']:.1f} %",
                 f"  fixed-time rule of the point model (posterior medians): "
                 f"{s['point_time_s']:.2f} s",
                 f"least risk: bend {self.best['bend_deg']:g} deg, force "
                 f"{self.best['force_n']:g} N: stop at {self.best['stop_s']:.2f} s, "
                 f"P(overshoot > 20 %) {self.best['p_overshoot20']:.3f}"]
        if self.coupon is not None:
            c = self.coupon
            lines.append(f"test coupon (new batch): time interval {c['width_without_s']:.2f} s "
                         f"-> {c['width_with_s']:.2f} s (shrinks {100 * c['shrink']:.0f} %); "
                         f"median overshoot {100 * c['overshoot_without']:.1f} % -> "
                         f"{100 * c['overshoot_with']:.1f} %; P(overshoot > 20 %) "
                         f"{c['p_over_without']:.3f} -> {c['p_over_with']:.3f} "
                         f"({c['n_coupons']} simulated coupons, weights' ESS "
                         f"{c['ess_mean']:.0f})")
        g = self.grid.dropna(subset=["stop_s"]).sort_values(["p_overshoot20", "stop_s"]).head(5)
        lines.append("lowest-risk settings (bend deg, force N, stop s, P(overshoot > 20 %)):")
        lines += [f"  {r.bend_deg:6.1f} {r.force_n:5.2f} {r.stop_s:8.2f} {r.p_overshoot20:.3f}"
                  for r in g.itertuples()]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def rate_draws(model: Model, posterior: Posterior, settings: list[Setting], batch: int,
               shares=None, seed: int = 0, draw=None) -> np.ndarray:
    """Removal-rate draws (S, R) mg/s at each setting (the one predictive, 1 s runs)."""
    data = setting_data(model, settings, 1.0, batch, shares)
    m = predict_mass_draws(jax.random.PRNGKey(seed), posterior.draw if draw is None else draw,
                           data, posterior.config)
    m = np.asarray(m)
    return m[:, None] if m.ndim == 1 else m


def point_rate(posterior: Posterior, data: ModelData) -> np.ndarray:
    """The point model's removal rate (R,) mg per second of ``data``'s durations:
    the paper's deterministic chain (DESIGN 5, exact hinge, no uncertainty)
    with the posterior-median parameters (a seen batch's kappa, else the
    population's): what a fixed-time rule would be calibrated with."""
    d = posterior.draw
    med = lambda a: np.median(np.asarray(a), axis=0)  # noqa: E731
    lam, alpha, beta = (med(d.chatter_lambda), med(d.transmission_alpha_w),
                        med(d.transmission_beta_deg))
    theta = np.asarray(data.theta_deg)
    dur = np.asarray(data.duration_s)
    e_t = dur * np.mean(np.asarray(rm.transmission_power_w(
        np.deg2rad(theta), jnp.asarray(alpha), jnp.asarray(beta))), axis=-1)
    p_cell = np.asarray(rm.chatter_fraction(data.band_powers_n2, jnp.asarray(lam)))
    e_s = np.maximum(np.asarray(data.e_tot_j) - e_t, 0.0) * (1 - p_cell)
    bi = np.asarray(data.batch_index)
    lk = np.where(bi >= 0, med(d.log_kappa_batch)[np.clip(bi, 0, None)], med(d.log_kappa_pop))
    return np.exp(lk) * e_s / dur


def _time(target_mg: float, rate: float) -> float:
    return target_mg / rate if rate > 0 else math.inf


def new_batch_draw(posterior: Posterior, seed: int = 0):
    """The posterior draws with one more batch, log kappa_pop + tau z per draw
    (a new batch made explicit, so a coupon of it can be conditioned on)."""
    d = posterior.draw
    z = np.random.default_rng(seed).standard_normal(d.sigma_run.shape[0])
    extra = d.log_kappa_pop + d.batch_sd_log_kappa * jnp.asarray(z)
    return d._replace(log_kappa_batch=jnp.concatenate([d.log_kappa_batch, extra[:, None]],
                                                      axis=1))


def coupon_weights(obs_mg: float, expected_mg: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Importance weights (S,) of the draws given a coupon weighed at ``obs_mg`` > 0:
    the lognormal likelihood of the run scatter, log M ~ N(log E[M] - sigma^2 / 2,
    sigma) per draw (expected_mg (S,) its expected mass, sigma (S,) its sigma_run),
    scaled to a largest weight of 1. A draw that removes nothing (expected 0: the
    transmission loss eats its energy) cannot give a positive mass: weight 0. All
    zero when no draw can."""
    expected_mg, sigma = np.asarray(expected_mg, float), np.asarray(sigma, float)
    ok = expected_mg > 0
    if not ok.any():
        return np.zeros_like(expected_mg)
    logw = np.full(expected_mg.shape, -np.inf)
    mu = np.log(expected_mg[ok]) - 0.5 * sigma[ok] ** 2
    logw[ok] = -0.5 * ((np.log(obs_mg) - mu) / sigma[ok]) ** 2 - np.log(sigma[ok])
    return np.exp(logw - logw[ok].max())


def coupon_value(model: Model, posterior: Posterior, setting: Setting, target_mg: float,
                 confidence: float, shares=None, n_coupons: int = N_COUPONS,
                 seed: int = 0) -> dict:
    """The value of weighing one coupon of a new batch first (module doc); None when the
    target is out of reach at this setting (no coupon time)."""
    draw = new_batch_draw(posterior, seed)
    b = draw.log_kappa_batch.shape[1] - 1
    rate = rate_draws(model, posterior, [setting], b, shares, seed, draw=draw)[:, 0]
    base = rate_summary(rate, target_mg, confidence)
    t_c = base["time_q50_s"]
    if not np.isfinite(t_c):   # the target is out of reach here: no coupon time to state
        return None
    # the coupon: the same setting ground t_c seconds. Per draw, the predictive
    # gives its weighed mass (run scatter included) and its expected mass over
    # the scatter, kappa_b E_s exp(sigma^2 / 2) (the batch made explicit: seen)
    out = predict_mass(jax.random.PRNGKey(seed + 1), draw,
                       setting_data(model, [setting], t_c, b, shares), posterior.config)
    sigma = np.asarray(draw.sigma_run)
    coupon_mass = np.asarray(out.mass_mg)[:, 0]
    expected = np.asarray(out.expected_mass_mg)[:, 0]
    rng = np.random.default_rng(seed + 2)
    read = reading_sd_mg(float(model.removal.scale_resolution_g))
    widths, overs, pover, stops, ess, real_with = [], [], [], [], [], []
    truths = []
    for c in range(n_coupons):
        s_true = int(rng.integers(coupon_mass.shape[0]))
        obs = max(coupon_mass[s_true] + read * rng.standard_normal(), 1e-6)
        w = coupon_weights(obs, expected, sigma)
        w[s_true] = 0.0           # the coupon's own draw is the truth, not evidence
        if not w.sum() > 0:       # no other draw explains the coupon: it tells nothing
            w = np.ones_like(w)
        ess.append(w.sum() ** 2 / np.sum(w ** 2))
        r = rate_summary(rate, target_mg, confidence, w)
        widths.append(r["time_width_s"])
        overs.append(r["overshoot_median"])
        pover.append(r["p_overshoot20"])
        stops.append(r["stop_s"])
        truths.append(s_true)
        # the job's realised overshoot in the simulated world of draw s_true
        # (its rate there: that draw's batch kappa, its own run scatter)
        real_with.append(rate[s_true] * r["stop_s"] / target_mg - 1.0)
    truths = np.asarray(truths)
    real_without = rate[truths] * base["stop_s"] / target_mg - 1.0
    return {"coupon_time_s": t_c, "n_coupons": n_coupons,
            "width_without_s": base["time_width_s"], "width_with_s": float(np.mean(widths)),
            "shrink": 1.0 - float(np.mean(widths)) / base["time_width_s"],
            "overshoot_without": base["overshoot_median"],
            "overshoot_with": float(np.mean(overs)),
            "p_over_without": base["p_overshoot20"], "p_over_with": float(np.mean(pover)),
            "stop_without_s": base["stop_s"], "stop_with_s": float(np.mean(stops)),
            "ess_mean": float(np.mean(ess)),
            "sim_overshoot_without": real_without, "sim_overshoot_with": np.asarray(real_with)}


def plan_grind(posterior_path, target_mg: float, *, bend_deg: float | None = None,
               force_n: float | None = None, rpm: float | None = None,
               batch: str | None = None, confidence: float = 0.9,
               model_path=None, n_coupons: int = N_COUPONS, seed: int = 0,
               table=None, plot=None) -> PlanResult:
    """``endostate plan``: time for the target at a setting with its interval and
    overshoot risk, the least-risk setting over the bend/force grid, and (new
    batch) the value of one test coupon (module doc). bend/force default to
    the grid's least-risk setting; rpm to the model's. table (CSV) and plot
    (PNG): where to write the grid and its plot (checked before any work)."""
    for path, suf, what in ((table, (".csv",), "plan table"), (plot, (".png",), "plan plot")):
        if path is not None:
            check_output_file(path, suf, what)
    if not (isinstance(target_mg, (int, float)) and math.isfinite(target_mg) and target_mg > 0):
        raise EndostateInputError("--target-mg", f"expected a mass > 0 mg, got {target_mg!r}")
    model = load_model(model_path)
    post = load_posterior(posterior_path, model)
    rpm = float(model.removal.spindle_rpm if rpm is None else rpm)
    bi = batch_index(post, batch)
    notes = []
    grid_settings = [Setting(b, f, rpm) for b in BEND_GRID_DEG for f in FORCE_GRID_N]
    shares_grid = _shares(posterior_path, model, grid_settings)
    if shares_grid is None:
        notes.append("the posterior carries no calibration features: chatter assumed absent "
                     "(P_cell = 0)")
    rates = rate_draws(model, post, grid_settings, bi, shares_grid, seed)
    point = point_rate(post, setting_data(model, grid_settings, 1.0, bi, shares_grid))
    rows = []
    for j, s in enumerate(grid_settings):
        r = rate_summary(rates[:, j], target_mg, confidence)
        rows.append({"bend_deg": s.bend_deg, "force_n": s.force_n, **r,
                     "point_time_s": _time(target_mg, point[j])})
    grid = pd.DataFrame(rows)
    feasible = grid.dropna(subset=["stop_s"])
    if feasible.empty:
        raise EndostateInputError("--target-mg", "no setting of the grid reaches the target "
                                                 "(the transmission loss eats the energy)")
    best = feasible.sort_values(["p_overshoot20", "stop_s"]).iloc[0].to_dict()
    if bend_deg is None or force_n is None:
        bend_deg = float(best["bend_deg"]) if bend_deg is None else bend_deg
        force_n = float(best["force_n"]) if force_n is None else force_n
    setting = Setting(float(bend_deg), float(force_n), rpm)
    sh = _shares(posterior_path, model, [setting])
    r = rate_summary(rate_draws(model, post, [setting], bi, sh, seed)[:, 0], target_mg,
                     confidence)
    kind = f"seen batch {batch}" if bi >= 0 else "new batch"
    out = {"target_mg": target_mg, "bend_deg": setting.bend_deg, "force_n": setting.force_n,
           "spindle_rpm": rpm, "confidence": confidence, "batch_kind": kind, **r,
           "point_time_s": _time(target_mg, float(point_rate(
               post, setting_data(model, [setting], 1.0, bi, sh))[0]))}
    coupon = None
    if bi < 0:
        coupon = coupon_value(model, post, setting, target_mg, confidence, sh, n_coupons, seed)
        if coupon is None:
            notes.append("no test coupon: the target is out of reach at this setting")
    res = PlanResult(setting=out, grid=grid, best=best, coupon=coupon,
                     plot_png=_plot(grid, setting), notes=notes)
    if table is not None:
        write_table(grid, table)
    if plot is not None:
        with atomic_path(plot) as tmp:
            tmp.write_bytes(res.plot_png)
    return res


def _plot(grid: pd.DataFrame, setting: Setting) -> bytes:
    """PNG of P(overshoot > 20 %) over the bend/force grid, the setting starred."""
    # a Figure without pyplot changes no global state (no backend switch)
    from matplotlib.figure import Figure  # lazy: matplotlib only when a plan is drawn

    piv = grid.pivot(index="force_n", columns="bend_deg", values="p_overshoot20")
    fig = Figure(figsize=(5.0, 3.2))
    ax = fig.add_subplot()
    im = ax.pcolormesh(piv.columns, piv.index, piv.to_numpy(), shading="nearest", cmap="viridis")
    fig.colorbar(im, ax=ax, label="P(overshoot > 20 %) at the stop rule")
    ax.plot([setting.bend_deg], [setting.force_n], "r*", ms=10, label="setting")
    ax.set_xlabel("bend (deg)")
    ax.set_ylabel("force (N)")
    ax.legend(loc="upper left", fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=85, bbox_inches="tight")
    return buf.getvalue()
