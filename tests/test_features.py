"""Run features (DESIGN 5): the window integrals as one compiled program (issue 12).

:func:`endostate.calibrate.features.window_features` replaced an op-by-op
evaluation of the same formulas; these tests hold it to that evaluation and
to compiling once per table length.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from endostate.calibrate import features as feat
from endostate.physics import removal as rm


def _table(n: int, seed: int):
    """A grinding-like filter output at 100 Hz: tip angle 80-160 deg, force 0-7 N."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-2
    theta = 120.0 + 40.0 * np.sin(0.3 * t) + rng.normal(0, 0.5, n)
    force = np.clip(3.5 + 3.5 * np.sin(0.11 * t + 1.0) + rng.normal(0, 0.1, n), 0.0, 7.0)
    return t, theta, force, rng.uniform(0.02, 0.3, n), rng.uniform(0.1, 2.0, n)


def _args(model, t, theta, force, sd_f, sd_th, a, b, rpm, dia):
    p = model.removal
    return (t, theta, force, sd_f, sd_th, a, b, rpm, dia, p.mu_amplitude, p.mu_phase_rad,
            p.transmission_alpha_w, p.transmission_beta_deg,
            np.array([0.02, 0.005, 0.001])[:p.n_harmonics], p.chatter_lambda,
            p.kappa_mg_per_j)


def test_window_features_equal_the_op_by_op_formulas(model):
    """The compiled program against run_features' formulas as they were before
    (op by op on the removal module's functions, copied here from commit
    7273c21): every output within 1e-13 relative. Not bit for bit: XLA fuses
    the elementwise chain into one loop, whose vectorised sin/cos may differ
    from the single-op kernels in the last bit (measured on 27 simulated runs:
    1,369 of 1,431 features bit for bit, the rest within 1.6e-14 relative, the
    most where E_tot - E_t cancels digits); 1e-13 leaves room for that and for
    sums over 3,500 samples, while a changed formula moves an output by far more."""
    p = model.removal
    t, theta, force, sd_f, sd_th = _table(3500, 0)
    a, b, rpm, dia = 1.2345, 31.987, 5030.0, 3.0
    args = _args(model, t, theta, force, sd_f, sd_th, a, b, rpm, dia)
    got = jax.device_get(feat.window_features(*args))
    bands = args[13]
    # before: features.run_features, 7273c21
    th = np.deg2rad(theta)
    v = rm.surface_speed_m_per_s(rpm, dia)
    gamma = rm.grinding_angle_rad(th)
    mu = rm.force_ratio(gamma, p.mu_amplitude, p.mu_phase_rad)
    dmu = -p.mu_amplitude * np.sin(gamma - p.mu_phase_rad)

    def integ(vals):
        return float(rm.window_integral(t, vals, a, b))

    e_tot = integ(mu * force * v)
    e_t = integ(rm.transmission_power_w(th, p.transmission_alpha_w, p.transmission_beta_deg))
    p_cell = float(rm.chatter_fraction(bands, p.chatter_lambda))
    e_s = float(rm.useful_energy_j(e_tot, e_t, p_cell))
    want = {"e_tot_j": e_tot, "e_tot_force_sd_j": integ(np.abs(mu) * v * sd_f),
            "e_tot_dtheta_j_per_rad": integ(dmu * force * v), "theta_sd_int": integ(sd_th),
            "theta_int": integ(theta), "force_int": integ(force), "e_t_j": e_t,
            "weights": feat.window_weights(t, a, b), "p_cell": p_cell,
            "mass_mg": float(rm.removed_mass_mg(p.kappa_mg_per_j, e_s))}
    assert set(want) == set(got._fields)
    for name in got._fields:
        np.testing.assert_allclose(getattr(got, name), want[name], rtol=1e-13, atol=0,
                                   err_msg=name)
    assert 0.0 < e_t and 0.0 < e_s  # the comparison covers the paper's chain, not zeros
    assert float(np.sum(got.weights)) == pytest.approx(b - a, rel=1e-12)


def test_window_features_compile_once_per_length(model):
    """Two runs of equal length with other windows, speeds, diameters and
    model numbers reuse one compiled program; another length compiles one more."""
    feat.window_features.clear_cache()
    t, theta, force, sd_f, sd_th = _table(2000, 1)
    feat.window_features(*_args(model, t, theta, force, sd_f, sd_th, 1.0, 15.0, 5000.0, 3.0))
    assert feat.window_features._cache_size() == 1
    args = list(_args(model, t, theta + 1.0, force, sd_f, sd_th, 2.5, 18.0, 6100.0, 2.5))
    args[9] = 1.1 * args[9]  # another mu amplitude
    feat.window_features(*args)
    assert feat.window_features._cache_size() == 1
    t, theta, force, sd_f, sd_th = _table(2500, 2)
    feat.window_features(*_args(model, t, theta, force, sd_f, sd_th, 1.0, 15.0, 5000.0, 3.0))
    assert feat.window_features._cache_size() == 2
