"""Material removal (DESIGN 5; paper section 2.3-2.4, Eq. 10-13, Table 3). Pure JAX.

Units: rad (deg only where a name says so), N, W, J, mg, s, Hz; tool diameter in
mm at the interface, converted to m inside :func:`surface_speed_m_per_s`.
Everything here is jit/vmap/grad friendly: array shapes never depend on data
(windows are masks and clipped intervals, not slices).

Chain for one run with grinding window W = [start_s, end_s]:

    gamma = theta - pi/2                                   grinding_angle_rad
    mu    = c_mu cos(gamma - gamma_mu)                     force_ratio
    v     = pi D f_s                                       surface_speed_m_per_s
    E_tot = int_W mu F v dt                                grinding_power_w + window_integral
    E_t   = int_W sum_i alpha_i ((theta_deg - beta_i)+)^i  transmission_power_w + window_integral
    P_h   = band power of F_cell at h f_s                  chatter_band_powers
    P_cell = 1 - lambda_1 P_1 / sum_h lambda_h P_h          chatter_fraction
    E_s   = max(E_tot - E_t, 0) (1 - P_cell)               useful_energy_j
    M     = kappa E_s                                      removed_mass_mg

The chatter spectrum is a Welch estimate written in JAX (framing + Hann window
+ rfft), so that it jits, vmaps over runs and needs no host round trip; scipy's
``welch`` gives the same numbers for the same settings (tests/test_removal.py
checks it) but cannot mask frames to a data-dependent window under ``jit``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from endostate.params import RemovalParams

#: Default relative search range for the fundamental around the nominal
#: spindle frequency (DESIGN 6: the spindle runs within 1 % of nominal).
FUNDAMENTAL_SEARCH_FRACTION = 0.02
#: Default Welch segment length in seconds (1 Hz resolution: the +-5 Hz bands
#: hold 11 bins; a 30 s window gives about 59 half-overlapping segments).
WELCH_SEGMENT_S = 1.0
#: The noise floor of band h is the median PSD at halfwidth < |f - h f_1| <=
#: FLOOR_OUTER_HZ (flanking bands on both sides).
FLOOR_OUTER_HZ = 15.0


# --- the energy chain --------------------------------------------------------

def grinding_angle_rad(theta_rad: Array) -> Array:
    """Grinding angle gamma = theta - pi/2 (rad): zero at the 90 deg contact bend."""
    return theta_rad - 0.5 * jnp.pi


def force_ratio(gamma_rad: Array, mu_amplitude: Array, mu_phase_rad: Array) -> Array:
    """Tangential/normal force ratio mu(gamma) = c_mu cos(gamma - gamma_mu) (1)."""
    return mu_amplitude * jnp.cos(gamma_rad - mu_phase_rad)


def surface_speed_m_per_s(spindle_rpm: Array, tool_diameter_mm: Array) -> Array:
    """Tool surface speed v = pi D f_s (m/s), D in m, f_s = rpm / 60 in Hz."""
    return jnp.pi * (tool_diameter_mm * 1e-3) * (spindle_rpm / 60.0)


def grinding_power_w(theta_rad: Array, force_n: Array, spindle_rpm: Array,
                     tool_diameter_mm: Array, mu_amplitude: Array,
                     mu_phase_rad: Array) -> Array:
    """Grinding power mu(gamma) F v (W) per sample (Eq. 10 integrand). Broadcasts."""
    mu = force_ratio(grinding_angle_rad(theta_rad), mu_amplitude, mu_phase_rad)
    return mu * force_n * surface_speed_m_per_s(spindle_rpm, tool_diameter_mm)


def transmission_power_w(theta_rad: Array, alpha_w: Array, beta_deg: Array) -> Array:
    """Transmission loss P_t = sum_i alpha_i ((theta_deg - beta_i)+)^i (W) (Eq. 12 as a power).

    theta_rad: (...); alpha_w: (I,) in W/deg^i; beta_deg: (I,) -> (...) W.
    """
    theta_deg = jnp.rad2deg(jnp.asarray(theta_rad))[..., None]
    powers = jnp.arange(1, alpha_w.shape[-1] + 1, dtype=theta_deg.dtype)
    excess = jnp.maximum(theta_deg - beta_deg, 0.0)
    return jnp.sum(alpha_w * excess ** powers, axis=-1)


def transmission_power_smooth_w(theta_rad: Array, alpha_w: Array, beta_deg: Array,
                                width_deg: Array) -> Array:
    """:func:`transmission_power_w` with the hinge (x)+ replaced by w softplus(x / w) (W).

    Smooth in beta and theta, for gradient-based samplers; it exceeds the
    exact hinge by at most w ln 2 deg (at x = 0) and by less than w e^(-|x|/w)
    elsewhere. width_deg: () w > 0.
    """
    theta_deg = jnp.rad2deg(jnp.asarray(theta_rad))[..., None]
    powers = jnp.arange(1, alpha_w.shape[-1] + 1, dtype=theta_deg.dtype)
    excess = width_deg * jax.nn.softplus((theta_deg - beta_deg) / width_deg)
    return jnp.sum(alpha_w * excess ** powers, axis=-1)


def window_integral(t_s: Array, values: Array, start_s: Array, end_s: Array) -> Array:
    """Trapezoid integral of ``values`` over [start_s, end_s] (J when values are W).

    t_s: (T,) increasing; values: (T,) or (..., T) on the same grid. The signal is
    read as piecewise linear between samples; each interval is clipped to the
    window, so a window edge between samples is handled exactly and shapes never
    depend on the data. Outside [t_0, t_(T-1)] the integrand is taken as zero.
    """
    lo, hi, v_lo, v_hi = clipped_segment(t_s[:-1], t_s[1:], values[..., :-1], values[..., 1:],
                                         start_s, end_s)
    return jnp.sum(0.5 * (hi - lo) * (v_lo + v_hi), axis=-1)


def clipped_segment(t0_s: Array, t1_s: Array, v0: Array, v1: Array, start_s: Array,
                    end_s: Array) -> tuple[Array, Array, Array, Array]:
    """A linear segment from (t0_s, v0) to (t1_s, v1) clipped to [start_s, end_s]:
    (lo_s, hi_s, v_lo, v_hi), the clipped ends and the interpolant's values there
    (a segment of zero length keeps v0). Its trapezoid is 0.5 (hi - lo)(v_lo + v_hi)."""
    lo = jnp.clip(t0_s, start_s, end_s)
    hi = jnp.clip(t1_s, start_s, end_s)
    dt = t1_s - t0_s
    safe_dt = jnp.where(dt > 0, dt, 1.0)
    v_lo = v0 + (v1 - v0) * (lo - t0_s) / safe_dt
    v_hi = v0 + (v1 - v0) * (hi - t0_s) / safe_dt
    return lo, hi, v_lo, v_hi


def total_energy_j(t_s: Array, theta_rad: Array, force_n: Array, start_s: Array,
                   end_s: Array, spindle_rpm: Array, tool_diameter_mm: Array,
                   mu_amplitude: Array, mu_phase_rad: Array) -> Array:
    """E_tot = int_W mu(gamma) F v dt (J) (Eq. 10). theta_rad, force_n: (T,)."""
    power = grinding_power_w(theta_rad, force_n, spindle_rpm, tool_diameter_mm,
                             mu_amplitude, mu_phase_rad)
    return window_integral(t_s, power, start_s, end_s)


def transmission_energy_j(t_s: Array, theta_rad: Array, start_s: Array, end_s: Array,
                          alpha_w: Array, beta_deg: Array) -> Array:
    """E_t = int_W P_t(theta) dt (J). theta_rad: (T,)."""
    return window_integral(t_s, transmission_power_w(theta_rad, alpha_w, beta_deg),
                           start_s, end_s)


def chatter_fraction(band_powers: Array, chatter_lambda: Array) -> Array:
    """P_cell = 1 - lambda_1 P_1 / sum_h lambda_h P_h (Eq. 13), in [0, 1] for P_h >= 0.

    band_powers: (..., H) in N^2; chatter_lambda: (H,). With no power in any
    band (a silent load cell) there is no chatter: P_cell = 0. Gradient-safe.
    """
    weighted = band_powers * chatter_lambda
    total = jnp.sum(weighted, axis=-1)
    ok = total > 0
    ratio = jnp.where(ok, weighted[..., 0] / jnp.where(ok, total, 1.0), 1.0)
    return 1.0 - ratio


def useful_energy_j(e_tot_j: Array, e_t_j: Array, p_cell: Array) -> Array:
    """E_s = max(E_tot - E_t, 0) (1 - P_cell) (J)."""
    return jnp.maximum(e_tot_j - e_t_j, 0.0) * (1.0 - p_cell)


def removed_mass_mg(kappa_mg_per_j: Array, e_s_j: Array) -> Array:
    """M = kappa E_s (mg) (Eq. 11)."""
    return kappa_mg_per_j * e_s_j


# --- the chatter spectrum ----------------------------------------------------

class WelchPSD(NamedTuple):
    """A masked Welch estimate.

    freq_hz: (K,); psd: (K,) one-sided PSD in N^2/Hz (mean over used segments);
    segment_psd: (S, K) every segment's periodogram; used: (S,) bool, segments
    lying wholly in the window; n_used: () number of them.
    """

    freq_hz: Array
    psd: Array
    segment_psd: Array
    used: Array
    n_used: Array


def sample_rate_hz(t_s: Array) -> Array:
    """Sampling rate 1 / median(dt) (Hz). The spectrum assumes (near) uniform sampling."""
    return 1.0 / jnp.median(jnp.diff(t_s))


def _linear_detrend(frames: Array) -> Array:
    """Remove each row's least-squares line. frames: (S, L)."""
    n = frames.shape[-1]
    x = jnp.arange(n, dtype=frames.dtype) - 0.5 * (n - 1)
    mean = jnp.mean(frames, axis=-1, keepdims=True)
    slope = jnp.sum(frames * x, axis=-1, keepdims=True) / jnp.sum(x * x)
    return frames - mean - slope * x


def segment_periodograms(frames: Array, fs_hz: Array) -> Array:
    """Welch's per-segment periodograms: each row linearly detrended, Hann
    window (periodic), one-sided density (N^2/Hz). frames: (..., L) -> (..., L // 2 + 1)."""
    nperseg = frames.shape[-1]
    frames = _linear_detrend(frames)
    window = 0.5 - 0.5 * jnp.cos(2.0 * jnp.pi * jnp.arange(nperseg) / nperseg)
    spec = jnp.abs(jnp.fft.rfft(frames * window, axis=-1)) ** 2 / (fs_hz * jnp.sum(window ** 2))
    # one-sided: double all bins but DC (and Nyquist for even nperseg)
    k = spec.shape[-1]
    double = jnp.ones(k).at[1:].set(2.0)
    if nperseg % 2 == 0:
        double = double.at[-1].set(1.0)
    return spec * double


@partial(jax.jit, static_argnames=("nperseg",))
def welch_psd(t_s: Array, x: Array, start_s: Array, end_s: Array, nperseg: int) -> WelchPSD:
    """Welch PSD of ``x`` over the window [start_s, end_s].

    Segments of ``nperseg`` samples, hop nperseg // 2 (50 % overlap), Hann
    window (periodic, as scipy's default), each segment linearly detrended,
    one-sided density scaling (scipy ``scaling='density'``). Only segments
    wholly inside the window are averaged (a mask: shapes are static). The
    sampling rate is 1 / median(dt). t_s, x: (T,) with T >= nperseg.
    If no segment fits, psd is NaN (callers check ``n_used``).
    """
    n = x.shape[-1]
    if n < nperseg:
        raise ValueError(f"welch_psd needs at least nperseg={nperseg} samples, got {n}")
    hop = max(nperseg // 2, 1)
    n_seg = (n - nperseg) // hop + 1
    starts = jnp.arange(n_seg) * hop
    idx = starts[:, None] + jnp.arange(nperseg)[None, :]
    fs = sample_rate_hz(t_s)
    spec = segment_periodograms(x[idx], fs)
    k = spec.shape[-1]
    used = (t_s[starts] >= start_s) & (t_s[starts + nperseg - 1] <= end_s)
    n_used = jnp.sum(used)
    psd = jnp.sum(jnp.where(used[:, None], spec, 0.0), axis=0) / jnp.where(
        n_used > 0, n_used, jnp.nan)
    freq = jnp.arange(k) * fs / nperseg
    return WelchPSD(freq_hz=freq, psd=psd, segment_psd=spec, used=used, n_used=n_used)


def locate_fundamental_hz(freq_hz: Array, psd: Array, nominal_hz: Array,
                          search_fraction: float = FUNDAMENTAL_SEARCH_FRACTION) -> Array:
    """Spindle fundamental (Hz): the PSD peak within +-search_fraction of nominal.

    Refined by a parabola through the log-PSD at the peak bin and its two
    neighbours (sub-bin accuracy); falls back to nominal when the band is empty.
    """
    in_band = jnp.abs(freq_hz - nominal_hz) <= search_fraction * nominal_hz
    masked = jnp.where(in_band, psd, -jnp.inf)
    i = jnp.argmax(masked)
    df = freq_hz[1] - freq_hz[0]
    k = freq_hz.shape[0]
    lp = jnp.log(jnp.maximum(psd, 1e-300))
    a, b, c = lp[jnp.clip(i - 1, 0, k - 1)], lp[i], lp[jnp.clip(i + 1, 0, k - 1)]
    denom = a - 2.0 * b + c
    shift = jnp.where(denom < 0, 0.5 * (a - c) / jnp.where(denom < 0, denom, -1.0), 0.0)
    shift = jnp.clip(shift, -0.5, 0.5)
    found = freq_hz[i] + shift * df
    return jnp.where(jnp.any(in_band), found, nominal_hz)


def _bands_and_floor(freq_hz: Array, psd: Array, fundamental_hz: Array, n_harmonics: int,
                     halfwidth_hz: Array, floor_outer_hz: float):
    """Band powers P_h (N^2), h = 1..H, above the local noise floor, clipped at 0.

    P_h = sum over bins with |f - h f_1| <= halfwidth of (PSD - floor_h) df, where
    floor_h is the median PSD over halfwidth < |f - h f_1| <= floor_outer_hz.
    psd: (..., K). Returns (P (..., H), floor (..., H) N^2/Hz, bins in each band (H,),
    bins in each flank (H,), df Hz).
    """
    df = freq_hz[1] - freq_hz[0]
    centres = fundamental_hz * jnp.arange(1, n_harmonics + 1)
    dist = jnp.abs(freq_hz[None, :] - centres[:, None])  # (H, K)
    band = dist <= halfwidth_hz
    flank = (dist > halfwidth_hz) & (dist <= floor_outer_hz)
    p = psd[..., None, :]  # (..., 1, K)
    floor = jnp.nanmedian(jnp.where(flank, p, jnp.nan), axis=-1)  # (..., H) N^2/Hz
    raw = jnp.sum(jnp.where(band, p, 0.0), axis=-1) * df
    n_band = jnp.sum(band, axis=-1)
    n_flank = jnp.sum(flank, axis=-1)
    return jnp.maximum(raw - floor * n_band * df, 0.0), floor, n_band, n_flank, df


class ChatterBands(NamedTuple):
    """Chatter spectrum summary of one run.

    band_powers_n2: (H,) P_h from the mean spectrum (N^2);
    band_powers_se_n2: (H,) standard error of P_h from the measurement noise
    (see :func:`chatter_band_powers`); noise_floor_n2_per_hz: (H,) the floors;
    fundamental_hz: () located spindle frequency; n_segments: () segments used.
    """

    band_powers_n2: Array
    band_powers_se_n2: Array
    noise_floor_n2_per_hz: Array
    fundamental_hz: Array
    n_segments: Array


#: Variance inflation of a mean over 50 %-overlapping Hann segments relative to
#: independent ones, 1 + 2 c with c = 0.167 the correlation of neighbouring
#: Hann periodograms at 50 % overlap (Welch 1967).
_OVERLAP_VARIANCE_FACTOR = 1.0 + 2.0 * 0.167
#: Equivalent noise bandwidth of the Hann window, in bins.
_HANN_ENBW_BINS = 1.5


@partial(jax.jit, static_argnames=("nperseg", "n_harmonics"))
def chatter_band_powers(t_s: Array, fcell_n: Array, start_s: Array, end_s: Array,
                        spindle_rpm: Array, halfwidth_hz: Array, nperseg: int,
                        n_harmonics: int) -> ChatterBands:
    """Band powers of F_cell at the spindle harmonics over the grinding window.

    t_s, fcell_n: (T,); the fundamental is located within 2 % of rpm / 60.

    Standard error: what the window-mean band power is estimated to, given the
    broadband noise under it (the chatter itself varies over the window, but
    its window mean is what E_s needs, so that variation is not an error).
    Per segment, a band holding power P over a floor N (N^2/Hz) has variance
    (2 P N df + n_band (N df)^2) ENBW (signal x noise, noise x noise; the Hann
    window's ENBW of 1.5 bins accounts for its correlated neighbours); the mean
    over n segments divides by n (times the 50 %-overlap factor); the floor,
    a median of n_flank averaged bins, adds (pi/2) N^2 / (n n_flank) (n_band df)^2.
    """
    w = welch_psd(t_s, fcell_n, start_s, end_s, nperseg)
    return bands_from_psd(w.freq_hz, w.psd, w.n_used, spindle_rpm, halfwidth_hz, n_harmonics)


def bands_from_psd(freq_hz: Array, psd: Array, n_used: Array, spindle_rpm: Array,
                   halfwidth_hz: Array, n_harmonics: int) -> ChatterBands:
    """:func:`chatter_band_powers` from a Welch PSD (K,) that is the mean of
    ``n_used`` segments (the fundamental, the bands, their floors and
    standard errors; see there)."""
    f1 = locate_fundamental_hz(freq_hz, psd, spindle_rpm / 60.0)
    bands, floor, n_band, n_flank, df = _bands_and_floor(
        freq_hz, psd, f1, n_harmonics, halfwidth_hz, FLOOR_OUTER_HZ)
    n = jnp.maximum(n_used, 1)
    var_seg = (2.0 * bands * floor * df + n_band * (floor * df) ** 2) * _HANN_ENBW_BINS
    var_floor = 0.5 * jnp.pi * floor ** 2 / (n * jnp.maximum(n_flank, 1)) * (n_band * df) ** 2
    se = jnp.sqrt(var_seg * _OVERLAP_VARIANCE_FACTOR / n + var_floor * _OVERLAP_VARIANCE_FACTOR)
    return ChatterBands(band_powers_n2=bands, band_powers_se_n2=se, noise_floor_n2_per_hz=floor,
                        fundamental_hz=f1, n_segments=n_used)


def welch_nperseg(fs_hz: float, segment_s: float = WELCH_SEGMENT_S) -> int:
    """Welch segment length in samples for a sampling rate (a static int for :func:`welch_psd`)."""
    return max(int(round(fs_hz * segment_s)), 8)


# --- the paper's deterministic predictor ------------------------------------

class RemovalPrediction(NamedTuple):
    """Per-run outputs of the deterministic model (DESIGN 5). Energies J, mass mg."""

    e_tot_j: Array
    e_t_j: Array
    p_cell: Array
    e_s_j: Array
    mass_mg: Array


def predict_removal(t_s: Array, theta_rad: Array, force_n: Array, band_powers_n2: Array,
                    start_s: Array, end_s: Array, spindle_rpm: Array,
                    tool_diameter_mm: Array, params: RemovalParams) -> RemovalPrediction:
    """Deterministic removal for one run from its angle and force histories and band powers.

    With ``params = load_model().removal`` this is the paper's predictor with the
    Table 3 numbers (the baseline). theta_rad, force_n: (T,); band_powers_n2: (H,).
    The run's own spindle_rpm and tool_diameter_mm are used (params holds the
    nominal values; the removal constants are c_mu, gamma_mu, lambda, alpha, beta,
    kappa).
    """
    e_tot = total_energy_j(t_s, theta_rad, force_n, start_s, end_s, spindle_rpm,
                           tool_diameter_mm, params.mu_amplitude, params.mu_phase_rad)
    e_t = transmission_energy_j(t_s, theta_rad, start_s, end_s, params.transmission_alpha_w,
                                params.transmission_beta_deg)
    p_cell = chatter_fraction(band_powers_n2, params.chatter_lambda)
    e_s = useful_energy_j(e_tot, e_t, p_cell)
    return RemovalPrediction(e_tot_j=e_tot, e_t_j=e_t, p_cell=p_cell, e_s_j=e_s,
                             mass_mg=removed_mass_mg(params.kappa_mg_per_j, e_s))


def paper_removed_mass_mg(t_s: Array, theta_rad: Array, force_n: Array, fcell_n: Array,
                          start_s: Array, end_s: Array, spindle_rpm: Array,
                          tool_diameter_mm: Array, params: RemovalParams,
                          nperseg: int) -> RemovalPrediction:
    """The whole deterministic chain from histories and the raw load cell (band powers included)."""
    bands = chatter_band_powers(t_s, fcell_n, start_s, end_s, spindle_rpm,
                                params.band_halfwidth_hz, nperseg, params.n_harmonics)
    return predict_removal(t_s, theta_rad, force_n, bands.band_powers_n2, start_s, end_s,
                           spindle_rpm, tool_diameter_mm, params)
