"""Removal physics (DESIGN 5): energies, chatter spectrum, mass, the paper's predictor."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import welch

import endostate  # noqa: F401  (float64)
from endostate.params import load_model
from endostate.physics import removal as rm

FS = 1000.0


def test_angle_ratio_speed_power():
    assert float(rm.grinding_angle_rad(jnp.pi / 2)) == 0.0
    assert np.isclose(float(rm.grinding_angle_rad(np.deg2rad(120.0))), np.deg2rad(30.0))
    # mu = c cos(gamma - gamma_mu): maximal c at gamma = gamma_mu
    assert np.isclose(float(rm.force_ratio(0.815, 1.2, 0.815)), 1.2)
    assert np.isclose(float(rm.force_ratio(0.0, 1.2, 0.815)), 1.2 * np.cos(0.815))
    # v = pi D f_s: 5000 rpm, 3 mm -> 0.7854 m/s
    assert np.isclose(float(rm.surface_speed_m_per_s(5000.0, 3.0)), np.pi * 0.003 * 5000 / 60)
    theta = np.deg2rad(np.array([90.0, 120.0, 150.0]))
    p = rm.grinding_power_w(theta, 2.0, 5000.0, 3.0, 1.2, 0.815)
    expect = 1.2 * np.cos(theta - np.pi / 2 - 0.815) * 2.0 * np.pi * 0.003 * 5000 / 60
    np.testing.assert_allclose(np.asarray(p), expect, rtol=1e-12)


def test_transmission_power_hinge_and_quadratic():
    theta = np.deg2rad(np.array([80.0, 90.0, 100.0, 130.0]))
    p1 = rm.transmission_power_w(theta, jnp.array([0.02, 0.0]), jnp.array([90.0, 90.0]))
    np.testing.assert_allclose(np.asarray(p1), [0.0, 0.0, 0.2, 0.8], atol=1e-12)
    p2 = rm.transmission_power_w(theta, jnp.array([0.0, 1e-3]), jnp.array([0.0, 95.0]))
    np.testing.assert_allclose(np.asarray(p2), [0.0, 0.0, 25e-3, 35.0 ** 2 * 1e-3], atol=1e-12)
    # the smoothed hinge is above the exact one by at most w ln 2 and converges to it
    th = np.deg2rad(np.linspace(80, 110, 301))
    a, b = jnp.array([0.02, 0.0]), jnp.array([92.0, 92.0])
    exact = np.asarray(rm.transmission_power_w(th, a, b))
    for w in (1.0, 0.5, 0.05):
        smooth = np.asarray(rm.transmission_power_smooth_w(th, a, b, w))
        assert np.all(smooth >= exact - 1e-15)
        assert np.max(smooth - exact) <= 0.02 * w * np.log(2) + 1e-12
    # smooth in beta: a finite gradient where the exact hinge kinks
    g = jax.grad(lambda bb: rm.transmission_power_smooth_w(np.deg2rad(92.0), a,
                                                            jnp.array([bb, 92.0]), 0.5))(92.0)
    assert np.isclose(float(g), -0.01)


def test_window_integral_exact_for_piecewise_linear():
    t = np.linspace(0.0, 10.0, 101)
    # constant: the window's length, edges between samples handled exactly
    assert np.isclose(float(rm.window_integral(t, np.ones_like(t), 2.05, 7.333)), 5.283)
    # linear: exact for any window
    v = 3.0 * t + 1.0
    a, b = 1.234, 8.765
    exact = 1.5 * (b ** 2 - a ** 2) + (b - a)
    assert np.isclose(float(rm.window_integral(t, v, a, b)), exact, rtol=1e-12)
    # a window on the sample grid is the trapezoid rule
    y = np.sin(t)
    assert np.isclose(float(rm.window_integral(t, y, 2.0, 6.0)),
                      np.trapezoid(y[20:61], t[20:61]), rtol=1e-12)
    # outside the log: nothing; jit, vmap over runs and grad work
    assert float(rm.window_integral(t, y, 11.0, 12.0)) == 0.0
    f = jax.jit(jax.vmap(rm.window_integral, in_axes=(None, 0, 0, 0)))
    out = f(jnp.asarray(t), jnp.stack([v, v]), jnp.array([a, 0.0]), jnp.array([b, 10.0]))
    np.testing.assert_allclose(np.asarray(out), [exact, 160.0], rtol=1e-12)
    g = jax.grad(lambda e: rm.window_integral(jnp.asarray(t), jnp.asarray(v), a, e))(b)
    assert np.isclose(float(g), 3.0 * b + 1.0)


def test_chatter_fraction_useful_energy_mass():
    lam = jnp.array([1.0, 0.9, 20.0])
    p = jnp.array([1.0, 0.1, 0.01])
    assert np.isclose(float(rm.chatter_fraction(p, lam)), 1 - 1 / (1 + 0.09 + 0.2))
    assert float(rm.chatter_fraction(jnp.array([1.0, 0.0, 0.0]), lam)) == 0.0
    # a silent load cell: no chatter, and a finite gradient
    assert float(rm.chatter_fraction(jnp.zeros(3), lam)) == 0.0
    g = jax.grad(lambda q: rm.chatter_fraction(q, lam))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(rm.useful_energy_j(50.0, 10.0, 0.25)) == 30.0
    assert float(rm.useful_energy_j(5.0, 10.0, 0.25)) == 0.0
    assert float(rm.removed_mass_mg(0.2, 30.0)) == pytest.approx(6.0)


def _signal(rng, t, f1_hz, amps, noise_sd=0.05, wander=0.0):
    x = 2.0 + 0.02 * t + noise_sd * rng.normal(size=t.size)
    env = 1.0 + wander * np.sin(2 * np.pi * 0.2 * t)
    for h, a in enumerate(amps):
        x = x + a * env * np.sin(2 * np.pi * (h + 1) * f1_hz * t + rng.uniform(0, 2 * np.pi))
    return x


def test_welch_matches_scipy():
    rng = np.random.default_rng(1)
    t = np.arange(20000) / FS
    x = _signal(rng, t, 83.0, [0.3, 0.1, 0.05])
    w = rm.welch_psd(jnp.asarray(t), jnp.asarray(x), 2.0, 18.0, 1000)
    f, p = welch(x[2000:18001], fs=FS, nperseg=1000, detrend="linear")
    assert int(w.n_used) == 31
    np.testing.assert_allclose(np.asarray(w.freq_hz), f)
    np.testing.assert_allclose(np.asarray(w.psd), p, rtol=1e-9, atol=1e-15)


def test_band_powers_fundamental_and_standard_error():
    """Sinusoids at h f_s, f_s 0.8 % off nominal: P_h = A_h^2/2 to a few se, f_1
    to 0.05 Hz; the stated standard error matches the spread over 40 noise draws
    (ratio in [0.7, 1.4]: the sd of 40 draws is itself uncertain by 1/sqrt(78) =
    11 %, so that is about 3 sigma)."""
    rng = np.random.default_rng(2)
    t = np.arange(22000) / FS
    f1 = 5000.0 / 60.0 * 1.008
    amps = [0.2, 0.05, 0.01]
    est, se = [], []
    for _ in range(40):
        x = _signal(rng, t, f1, amps, wander=0.03)
        b = rm.chatter_band_powers(jnp.asarray(t), jnp.asarray(x), 1.0, 21.0, 5000.0, 5.0,
                                   1000, 3)
        assert abs(float(b.fundamental_hz) - f1) < 0.05
        est.append(np.asarray(b.band_powers_n2))
        se.append(np.asarray(b.band_powers_se_n2))
    est, se = np.array(est), np.array(se)
    true = 0.5 * np.array(amps) ** 2 * (1 + 0.03 ** 2 / 2)
    assert np.all(np.abs(est.mean(0) - true) < 4 * se.mean(0) / np.sqrt(40) + 0.01 * true)
    ratio = est.std(0, ddof=1) / se.mean(0)
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio
    # no chatter at all: band powers near zero (only noise above its floor)
    x = 2.0 + 0.05 * rng.normal(size=t.size)
    b = rm.chatter_band_powers(jnp.asarray(t), jnp.asarray(x), 1.0, 21.0, 5000.0, 5.0, 1000, 3)
    assert np.all(np.asarray(b.band_powers_n2) < 5 * np.asarray(b.band_powers_se_n2) + 1e-12)


def test_paper_predictor_with_table3_numbers():
    model = load_model()
    p = model.removal
    t = np.arange(35000) / FS
    theta = np.full_like(t, np.deg2rad(120.0))
    force = np.full_like(t, 5.0)
    rng = np.random.default_rng(3)
    fcell = _signal(rng, t, 5000 / 60, [0.4, 0.1, 0.02])
    out = rm.paper_removed_mass_mg(jnp.asarray(t), jnp.asarray(theta), jnp.asarray(force),
                                   jnp.asarray(fcell), 2.0, 32.0, 5000.0, 3.0, p, 1000)
    v = np.pi * 0.003 * 5000 / 60
    e_tot = 1.2 * np.cos(np.deg2rad(30.0) - 0.815) * 5.0 * v * 30.0
    e_t = 0.08 * 30.0 * 30.0
    bands = 0.5 * np.array([0.4, 0.1, 0.02]) ** 2
    p_cell = 1 - bands[0] / np.sum(np.array([1.0, 0.9, 20.0]) * bands)
    assert float(out.e_tot_j) == pytest.approx(e_tot, rel=1e-9)
    assert float(out.e_t_j) == pytest.approx(e_t, rel=1e-9)
    assert float(out.p_cell) == pytest.approx(p_cell, abs=0.01)
    assert e_tot > e_t and float(out.mass_mg) > 0
    assert float(out.mass_mg) == pytest.approx(
        1.3e-3 * max(e_tot - e_t, 0) * (1 - float(out.p_cell)), rel=1e-9)
