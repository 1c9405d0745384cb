"""Tests of the generic UKF core (endostate.estimate.ukf).

Reference implementations: an exact Kalman filter / RTS smoother written here
in numpy (linear-Gaussian model: the UKF must equal it to rounding, 1e-9), and
filterpy 2.0's UnscentedKalmanFilter (nonlinear 12-state model: same sigma
points, same regeneration policy, agreement to 1e-6 relative).
"""

from __future__ import annotations

import numpy as np
import pytest

import endostate  # noqa: F401  (float64 on)
import jax
import jax.numpy as jnp

from endostate.estimate import ukf as U

# ---------------------------------------------------------------------------
# Linear-Gaussian model: 2-D constant velocity, two sensors (position; velocity x)

N_LIN = 4


def lin_F(dt):
    return np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def lin_Q(dt, u):
    q = 0.3 * (1.0 + 0.5 * np.tanh(u))  # input-dependent intensity
    return q * np.array([[dt**3 / 3, 0, dt**2 / 2, 0], [0, dt**3 / 3, 0, dt**2 / 2],
                         [dt**2 / 2, 0, dt, 0], [0, dt**2 / 2, 0, dt]]) + 1e-6 * np.eye(4)


H1 = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
R1 = np.array([[0.04, 0.01], [0.01, 0.09]])
H2 = np.array([[0, 0, 1.0, 0.5]])
R2 = np.array([[0.02]])


def _jf(x, u, dt, p):
    F = jnp.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return F @ x + jnp.array([0.0, 0.0, 0.01 * u, 0.0]) * dt


def _jQ(x, u, dt, p):
    q = 0.3 * (1.0 + 0.5 * jnp.tanh(u))
    return q * jnp.array([[dt**3 / 3, 0, dt**2 / 2, 0], [0, dt**3 / 3, 0, dt**2 / 2],
                          [dt**2 / 2, 0, dt, 0], [0, dt**2 / 2, 0, dt]]) + 1e-6 * jnp.eye(4)


LIN_PROCESS = U.ProcessModel(_jf, _jQ)
LIN_MEAS = (U.MeasurementModel(lambda x, u, p: jnp.asarray(H1) @ x, lambda x, u, p: jnp.asarray(R1)),
            U.MeasurementModel(lambda x, u, p: jnp.asarray(H2) @ x, lambda x, u, p: jnp.asarray(R2)))
LIN_M0 = np.array([0.5, -0.2, 1.0, 0.3])
LIN_P0 = np.diag([1.0, 1.0, 0.5, 0.5])


def lin_log(seed, T=300):
    rng = np.random.default_rng(seed)
    dt = rng.uniform(0.005, 0.03, T)
    dt[T // 2] = 0.5  # a gap in time
    u = rng.normal(size=T)
    x = rng.multivariate_normal(LIN_M0, LIN_P0)
    y1, y2 = np.zeros((T, 2)), np.zeros((T, 1))
    for k in range(T):
        x = lin_F(dt[k]) @ x + np.array([0, 0, 0.01 * u[k], 0]) * dt[k]
        x = x + rng.multivariate_normal(np.zeros(4), lin_Q(dt[k], u[k]))
        y1[k] = H1 @ x + rng.multivariate_normal(np.zeros(2), R1)
        y2[k] = H2 @ x + rng.multivariate_normal(np.zeros(1), R2)
    m1 = rng.uniform(size=(T, 2)) > 0.2   # element-wise gaps
    m2 = (np.arange(T) % 5 == 0)[:, None]  # intermittent sensor
    m1[10:13] = False
    m2[10:13] = False                     # three fully masked steps
    return U.UKFInputs(jnp.asarray(dt), jnp.asarray(u), (jnp.asarray(y1), jnp.asarray(y2)),
                       (jnp.asarray(m1), jnp.asarray(m2)))


def numpy_kf(inputs):
    """Exact KF with sequential, element-masked updates, and its RTS smoother."""
    dt, u = np.asarray(inputs.dt), np.asarray(inputs.u)
    ys = [np.asarray(y) for y in inputs.ys]
    masks = [np.asarray(m) for m in inputs.masks]
    Hs, Rs = (H1, H2), (R1, R2)
    m, P = LIN_M0.copy(), LIN_P0.copy()
    T = len(dt)
    fm, fP, pm, pP, ll = np.zeros((T, 4)), np.zeros((T, 4, 4)), np.zeros((T, 4)), np.zeros((T, 4, 4)), np.zeros(T)
    for k in range(T):
        F = lin_F(dt[k])
        m = F @ m + np.array([0, 0, 0.01 * u[k], 0]) * dt[k]
        P = F @ P @ F.T + lin_Q(dt[k], u[k])
        pm[k], pP[k] = m, P
        for H, R, y, mk in zip(Hs, Rs, ys, masks):
            o = mk[k] & np.isfinite(y[k])
            if not o.any():
                continue
            Ho, Ro = H[o], R[np.ix_(o, o)]
            v = y[k][o] - Ho @ m
            S = Ho @ P @ Ho.T + Ro
            K = P @ Ho.T @ np.linalg.inv(S)
            m = m + K @ v
            P = P - K @ S @ K.T
            ll[k] += -0.5 * (v @ np.linalg.solve(S, v) + np.linalg.slogdet(S)[1] + o.sum() * np.log(2 * np.pi))
        fm[k], fP[k] = m, P
    sm, sP = fm.copy(), fP.copy()
    for k in range(T - 2, -1, -1):
        G = fP[k] @ lin_F(dt[k + 1]).T @ np.linalg.inv(pP[k + 1])
        sm[k] = fm[k] + G @ (sm[k + 1] - pm[k + 1])
        sP[k] = fP[k] + G @ (sP[k + 1] - pP[k + 1]) @ G.T
    return fm, fP, pm, pP, ll, sm, sP


def cov_close(a, b, rtol):
    """|a - b| <= rtol * sqrt(b_ii b_jj) element-wise (correlation scale)."""
    d = np.sqrt(np.abs(np.diagonal(b, axis1=-2, axis2=-1)))
    scale = d[..., :, None] * d[..., None, :]
    err = np.max(np.abs(np.asarray(a) - b) / scale)
    assert err <= rtol, f"covariance mismatch {err:.3g} > {rtol}"


def mean_close(a, b, cov, rtol):
    """|a - b| <= rtol * (|b| + sd) element-wise."""
    sd = np.sqrt(np.abs(np.diagonal(cov, axis1=-2, axis2=-1)))
    err = np.max(np.abs(np.asarray(a) - b) / (np.abs(b) + sd))
    assert err <= rtol, f"mean mismatch {err:.3g} > {rtol}"


@pytest.mark.parametrize("sp", [U.SigmaPointParams(), U.SigmaPointParams(0.5, 2.0, 1.0)])
def test_linear_equals_exact_kalman_and_rts(sp):
    inputs = lin_log(0)
    out = U.ukf_filter(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, inputs, sigma_params=sp)
    fm, fP, pm, pP, ll, sm, sP = numpy_kf(inputs)
    mean_close(out.filtered_means, fm, fP, 1e-9)
    cov_close(out.filtered_covs, fP, 1e-9)
    mean_close(out.predicted_means, pm, pP, 1e-9)
    cov_close(out.predicted_covs, pP, 1e-9)
    np.testing.assert_allclose(out.log_likelihoods, ll, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out.log_likelihood, ll.sum(), rtol=1e-9)
    assert np.all(np.asarray(out.health) == 0)
    sm_out = U.ukf_smoother(LIN_PROCESS, out, inputs, sigma_params=sp)
    mean_close(sm_out.means, sm, sP, 1e-9)
    cov_close(sm_out.covs, sP, 1e-9)
    # sensor bookkeeping: intermittent sensor used exactly where present
    status = np.asarray(out.sensor_status)
    m2 = np.asarray(inputs.masks[1])[:, 0]
    assert np.array_equal(status[:, 1] == U.SENSOR_USED, m2)
    assert np.array_equal(np.asarray(out.n_observed[:, 0]), np.asarray(inputs.masks[0]).sum(1))


def _lin_moments(m, P, u, dt, p):
    # the exact moments of the linear process: what ProcessModel.moments gives the predict
    F = jnp.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return _jf(m, u, dt, p), F @ P @ F.T, P @ F.T


LIN_PROCESS_MOMENTS = U.ProcessModel(_jf, _jQ, _lin_moments)


def test_process_moments_filter_and_smoother_equal_exact_kalman_and_rts():
    # with moments the predict takes no square root, and the filter need not keep its
    # predicted moments (the smoother repeats the predict). Tolerance 1e-9 relative, as the
    # UT's linear case above.
    inputs = lin_log(0)
    T = inputs.dt.shape[0]
    out = U.ukf_filter(LIN_PROCESS_MOMENTS, LIN_MEAS, LIN_M0, LIN_P0, inputs,
                       store_predicted=False)
    assert out.predicted_covs is None
    fm, fP, pm, pP, ll, sm, sP = numpy_kf(inputs)
    mean_close(out.filtered_means, fm, fP, 1e-9)
    cov_close(out.filtered_covs, fP, 1e-9)
    np.testing.assert_allclose(out.log_likelihoods, ll, rtol=1e-9, atol=1e-9)
    sm_out = U.ukf_smoother(LIN_PROCESS_MOMENTS, out, inputs)
    assert sm_out.means.shape == (T, 4) and sm_out.health.shape == (T,)
    mean_close(sm_out.means, sm, sP, 1e-9)
    cov_close(sm_out.covs, sP, 1e-9)
    # the same smoother from stored predicted moments (the reuse path) gives the same rows
    kept = U.ukf_filter(LIN_PROCESS_MOMENTS, LIN_MEAS, LIN_M0, LIN_P0, inputs)
    again = U.ukf_smoother(LIN_PROCESS_MOMENTS, kept, inputs)
    np.testing.assert_allclose(np.asarray(again.means), np.asarray(sm_out.means),
                               rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="output_stride"):
        U.ukf_filter_smoother(LIN_PROCESS_MOMENTS, LIN_MEAS, LIN_M0, LIN_P0, inputs,
                              output_stride=0)
    with pytest.raises(ValueError, match="predicted moments"):
        U.ukf_smoother(LIN_PROCESS, out, inputs)


@pytest.mark.parametrize("stride", [1, 7])
def test_filter_smoother_mbf_equals_exact_kalman_and_rts(stride):
    # ukf_filter_smoother (modified Bryson-Frazier, no inverse in the backward pass) gives
    # the exact filter and RTS smoother at the kept rows, 1e-9 relative as above; a step
    # with a non-finite dt (predict failed, the posterior kept: the transition is I there)
    # gives the same rows as ukf_filter + ukf_smoother.
    inputs = lin_log(0)
    T = inputs.dt.shape[0]
    rows = np.arange(0, T, stride)
    f, sm = U.ukf_filter_smoother(LIN_PROCESS_MOMENTS, LIN_MEAS, LIN_M0, LIN_P0, inputs,
                                  output_stride=stride)
    fm, fP, pm, pP, ll, smm, sP = numpy_kf(inputs)
    assert f.filtered_means.shape == (len(rows), 4) and f.health.shape == (T,)
    mean_close(f.filtered_means, fm[rows], fP[rows], 1e-9)
    cov_close(f.filtered_covs, fP[rows], 1e-9)
    np.testing.assert_allclose(f.log_likelihoods, ll, rtol=1e-9, atol=1e-9)
    mean_close(sm.means, smm[rows], sP[rows], 1e-9)
    cov_close(sm.covs, sP[rows], 1e-9)
    bad = inputs._replace(dt=inputs.dt.at[40].set(jnp.nan))
    f2, sm2 = U.ukf_filter_smoother(LIN_PROCESS_MOMENTS, LIN_MEAS, LIN_M0, LIN_P0, bad,
                                    output_stride=stride)
    out = U.ukf_filter(LIN_PROCESS_MOMENTS, LIN_MEAS, LIN_M0, LIN_P0, bad, store_predicted=False)
    ref = U.ukf_smoother(LIN_PROCESS_MOMENTS, out, bad)
    ref_m, ref_c = np.asarray(ref.means)[rows], np.asarray(ref.covs)[rows]
    assert int(out.health[40]) & U.HEALTH_PREDICT_FAILED
    np.testing.assert_array_equal(np.asarray(f2.health), np.asarray(out.health))
    sd = np.sqrt(np.diagonal(ref_c, axis1=1, axis2=2))
    assert np.max(np.abs(np.asarray(sm2.means) - ref_m) / sd) < 1e-9
    assert np.max(np.abs(np.asarray(sm2.covs) - ref_c) / (sd[:, :, None] * sd[:, None, :])) < 1e-9
    with pytest.raises(ValueError, match="moments"):
        U.ukf_filter_smoother(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, inputs)


def test_all_masked_step_is_pure_predict():
    inputs = lin_log(1)
    out = U.ukf_filter(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, inputs)
    predict = jax.jit(U.ukf_predict, static_argnums=(4,))
    for k in (10, 11, 12):  # fully masked in lin_log
        np.testing.assert_array_equal(out.filtered_means[k], out.predicted_means[k])
        np.testing.assert_array_equal(out.filtered_covs[k], out.predicted_covs[k])
        assert out.log_likelihoods[k] == 0.0
        assert np.all(np.asarray(out.sensor_status[k]) == U.SENSOR_MISSING)
        m, P, hflag = predict(out.filtered_means[k - 1], out.filtered_covs[k - 1],
                                    inputs.u[k], inputs.dt[k], LIN_PROCESS)
        np.testing.assert_allclose(m, out.filtered_means[k], rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(P, out.filtered_covs[k], rtol=1e-14, atol=1e-14)
        assert int(hflag) == 0


def test_nan_measurement_is_missing_and_flagged():
    inputs = lin_log(2)
    y1 = np.asarray(inputs.ys[0]).copy()
    m1 = np.asarray(inputs.masks[0]).copy()
    y1[40:60, 0] = np.nan  # marked present but NaN
    m1[40:60, :] = True
    nan_in = inputs._replace(ys=(jnp.asarray(y1), inputs.ys[1]), masks=(jnp.asarray(m1), inputs.masks[1]))
    m1_ref = m1.copy()
    m1_ref[40:60, 0] = False
    ref_in = inputs._replace(ys=(jnp.asarray(np.nan_to_num(y1)), inputs.ys[1]),
                             masks=(jnp.asarray(m1_ref), inputs.masks[1]))
    a = U.ukf_filter(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, nan_in)
    b = U.ukf_filter(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, ref_in)
    np.testing.assert_array_equal(a.filtered_means, b.filtered_means)
    np.testing.assert_array_equal(a.log_likelihoods, b.log_likelihoods)
    h = np.asarray(a.health)
    assert np.all(h[40:60] & U.HEALTH_NAN_MEASUREMENT)
    assert not np.any(np.delete(h, np.arange(40, 60)) & U.HEALTH_NAN_MEASUREMENT)
    assert np.all(np.isfinite(a.filtered_means)) and np.isfinite(a.log_likelihood)


def test_vmap_over_three_logs_equals_separate_runs():
    logs = [lin_log(s) for s in (3, 4, 5)]
    batched = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *logs)
    run = lambda inp: U.ukf_filter(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, inp)  # noqa: E731
    vout = jax.vmap(run)(batched)
    for i, inp in enumerate(logs):
        single = run(inp)
        np.testing.assert_allclose(vout.filtered_means[i], single.filtered_means, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(vout.filtered_covs[i], single.filtered_covs, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(vout.log_likelihood[i], single.log_likelihood, rtol=1e-12)
        np.testing.assert_array_equal(vout.sensor_status[i], single.sensor_status)


# ---------------------------------------------------------------------------
# Gate, fallbacks, guards on a 1-D random walk


def _rw_models(gate_prob):
    proc = U.ProcessModel(lambda x, u, dt, p: x, lambda x, u, dt, p: dt * jnp.eye(1))
    meas = (U.MeasurementModel(lambda x, u, p: x, lambda x, u, p: jnp.eye(1), gate_prob),)
    return proc, meas


def test_gate_rejects_30_sigma_accepts_1_sigma():
    proc, meas = _rw_models(0.999)
    # prior N(0, 1) -> predict with dt = 1 -> N(0, 2); S = 2 + 1 = 3
    sd = np.sqrt(3.0)
    ys = jnp.asarray([[1.0 * sd], [30.0 * sd]])
    for y, expect in ((ys[0], U.SENSOR_USED), (ys[1], U.SENSOR_GATED)):
        inp = U.UKFInputs(jnp.ones(1), None, (y[None, :],))
        out = U.ukf_filter(proc, meas, jnp.zeros(1), jnp.eye(1), inp)
        assert int(out.sensor_status[0, 0]) == expect
        np.testing.assert_allclose(out.nis[0, 0], (y[0] / sd) ** 2, rtol=1e-12)
        if expect == U.SENSOR_GATED:
            assert int(out.health[0]) & U.HEALTH_GATE_REJECTED
            np.testing.assert_array_equal(out.filtered_means[0], out.predicted_means[0])
            assert float(out.log_likelihood) == 0.0
        else:
            assert int(out.health[0]) == 0
            np.testing.assert_allclose(out.filtered_means[0], [2.0 / 3.0 * y[0]], rtol=1e-12)
    # the same outlier without a gate is used
    proc, meas = _rw_models(None)
    out = U.ukf_filter(proc, meas, jnp.zeros(1), jnp.eye(1), U.UKFInputs(jnp.ones(1), None, (ys[1:],)))
    assert int(out.sensor_status[0, 0]) == U.SENSOR_USED


def test_gate_dof_counts_observed_elements():
    # 3-element sensor, NIS 9 per element-squared: gate at p=0.99 (chi2_1: 6.63, chi2_3: 11.34)
    proc = U.ProcessModel(lambda x, u, dt, p: x, lambda x, u, dt, p: jnp.zeros((3, 3)))
    meas = (U.MeasurementModel(lambda x, u, p: x, lambda x, u, p: jnp.eye(3), 0.99),)
    y = jnp.asarray([[3.0, 0.1, 0.1], [3.0, 0.1, 0.1]])
    mask = jnp.asarray([[True, True, True], [True, False, False]])
    out = U.ukf_filter(proc, meas, jnp.zeros(3), 1e-12 * jnp.eye(3),
                       U.UKFInputs(jnp.zeros(2), None, (y,), (mask,)))
    # S = I (prior cov 1e-12): step 0 NIS = 9.02 < 11.34 accepted; step 1 NIS = 9 > 6.63 rejected
    assert list(np.asarray(out.sensor_status[:, 0])) == [U.SENSOR_USED, U.SENSOR_GATED]
    assert list(np.asarray(out.n_observed[:, 0])) == [3, 1]


def test_cholesky_repair_jitter_and_modified_cholesky():
    n = 3
    proc = U.ProcessModel(lambda x, u, dt, p: x, lambda x, u, dt, p: 0.0 * jnp.eye(n))
    meas = (U.MeasurementModel(lambda x, u, p: x[:1], lambda x, u, p: jnp.eye(1)),)
    inp = U.UKFInputs(jnp.zeros(2), None, (jnp.ones((2, 1)),))
    v = np.array([1.0, 2.0, 3.0])
    singular = np.outer(v, v)                     # PSD, rank 1: Cholesky fails, jitter fixes
    indefinite = np.diag([1.0, 2.0, -0.5])        # not PSD: jitter fails, pivots raised
    for P0, flag in ((singular, U.HEALTH_JITTER), (indefinite, U.HEALTH_MODIFIED_CHOLESKY)):
        assert not np.all(np.isfinite(np.asarray(jnp.linalg.cholesky(jnp.asarray(P0)))))
        assert not np.all(np.isfinite(np.asarray(U.cholesky_lower(jnp.asarray(P0)))))
        out = U.ukf_filter(proc, meas, jnp.zeros(n), P0, inp)
        h0 = int(out.health[0])
        assert h0 & flag and not h0 & (U.HEALTH_JITTER | U.HEALTH_MODIFIED_CHOLESKY) & ~flag, \
            U.describe_health(h0)
        assert not h0 & (U.HEALTH_PREDICT_FAILED | U.HEALTH_UPDATE_FAILED)
        for a in (out.filtered_means, out.filtered_covs, out.predicted_covs, out.log_likelihoods):
            assert np.all(np.isfinite(np.asarray(a)))
        ev = np.linalg.eigvalsh(np.asarray(out.predicted_covs[0]))
        assert ev.min() >= -1e-12 * ev.max()
        # the repair adds a non-negative diagonal only: no variance is lost
        root, used, h = U.safe_sqrt(jnp.asarray(P0))
        root, used = np.asarray(root), np.asarray(used)
        assert int(h) == flag
        np.testing.assert_allclose(root @ root.T, used, atol=1e-12)
        added = used - P0
        np.testing.assert_allclose(added, np.diag(np.diag(added)), atol=1e-15)
        assert np.all(np.diag(added) >= 0)
        assert np.linalg.eigvalsh(used).min() > 0
    # jitter: 1e-9 |P_jj| on the diagonal, nothing more
    _, used, _ = U.safe_sqrt(jnp.asarray(singular))
    np.testing.assert_allclose(np.asarray(used), singular + 1e-9 * np.diag(v ** 2), rtol=0, atol=1e-15)
    # GMW on a diagonal: the negative pivot's magnitude, the others untouched (+ jitter)
    _, used, _ = U.safe_sqrt(jnp.asarray(indefinite))
    np.testing.assert_allclose(np.asarray(used), np.diag([1.0, 2.0, 0.5]), rtol=2e-9)


def test_plain_jnp_linear_algebra_matches_lapack():
    rng = np.random.default_rng(3)
    # n around and above CHOLESKY_BLOCK: the blocked factor and solves (and a padded last block)
    for n in (1, 3, 6, 7, 13, 16, 18):
        M = rng.normal(size=(n, n))
        P = M @ M.T / n + 0.05 * np.eye(n)
        L = np.asarray(U.cholesky_lower(jnp.asarray(P)))
        np.testing.assert_allclose(L, np.linalg.cholesky(P), rtol=1e-10, atol=1e-13)
        B = rng.normal(size=(n, 4))
        np.testing.assert_allclose(np.asarray(U.solve_lower(jnp.asarray(L), jnp.asarray(B))),
                                   np.linalg.solve(L, B), rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(np.asarray(U.solve_lower_t(jnp.asarray(L), jnp.asarray(B[:, 0]))),
                                   np.linalg.solve(L.T, B[:, 0]), rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(np.asarray(U.cho_solve_lower(jnp.asarray(L), jnp.asarray(B))),
                                   np.linalg.solve(P, B), rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(np.asarray(U.inv_lower(jnp.asarray(L))), np.linalg.inv(L),
                                   rtol=1e-9, atol=1e-11)
        # a NaN pivot poisons the factor (so safe_sqrt's finiteness test sees it)
        bad = P.copy()
        bad[n // 2, n // 2] = -1.0
        assert not np.all(np.isfinite(np.asarray(U.cholesky_lower(jnp.asarray(bad)))))
    # a well-conditioned indefinite matrix with off-diagonal terms: a finite root of P + E,
    # E a non-negative diagonal, bounded by GMW's rule (no blow-up of the later pivots)
    A = np.array([[1.0, 0.9, 0.0], [0.9, 1.0, 0.9], [0.0, 0.9, 1.0]])   # eigenvalues 1 +- 1.27, 1
    root, used, h = U.safe_sqrt(jnp.asarray(A))
    assert int(h) == U.HEALTH_MODIFIED_CHOLESKY
    added = np.diag(np.asarray(used) - A)
    assert np.all(added >= 0) and added.max() < 5.0
    np.testing.assert_allclose(np.asarray(root) @ np.asarray(root).T, np.asarray(used), atol=1e-12)


def test_linear_algebra_has_no_lapack_call():
    # the filter, smoother and unscented transform lower to no custom call (LAPACK kernels
    # fan out into XLA's intra-op pool under vmap and can hang two threads; ukf.py doc)
    inputs = lin_log(6)
    lowered = jax.jit(jax.vmap(lambda P: U.safe_sqrt(P)[0])).lower(jnp.tile(LIN_P0, (8, 1, 1)))
    assert "custom_call" not in lowered.as_text()
    lowered = U._ukf_filter.lower(LIN_PROCESS, tuple(LIN_MEAS), LIN_M0, LIN_P0,
                                  U.UKFInputs(inputs.dt, inputs.u, inputs.ys, (None,) * len(inputs.ys)),
                                  None, U.SigmaPointParams(), True, 1)
    assert "custom_call" not in lowered.as_text()
    out = U.ukf_filter(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, inputs)
    for cross, health in ((out.predicted_cross_covs, out.predict_root_health), (None, None)):
        lowered = U._ukf_smoother.lower(LIN_PROCESS, out.filtered_means, out.filtered_covs,
                                        out.predicted_means, out.predicted_covs, inputs.dt,
                                        inputs.u, None, U.SigmaPointParams(), 1, cross, health)
        assert "custom_call" not in lowered.as_text()


def test_nonfinite_inputs_keep_estimate_and_flag():
    inputs = lin_log(6)
    dt = np.asarray(inputs.dt).copy()
    u = np.asarray(inputs.u).copy()
    dt[20] = np.nan
    u[30] = np.inf
    bad = inputs._replace(dt=jnp.asarray(dt), u=jnp.asarray(u))
    out = U.ukf_filter(LIN_PROCESS, LIN_MEAS, LIN_M0, LIN_P0, bad)
    for a in out[:6]:
        assert np.all(np.isfinite(np.asarray(a)))
    h = np.asarray(out.health)
    for k in (20, 30):
        assert h[k] & U.HEALTH_BAD_INPUT and h[k] & U.HEALTH_PREDICT_FAILED
        np.testing.assert_array_equal(out.predicted_means[k], out.filtered_means[k - 1])
    # h depends on u only via the sigma points; a NaN-producing h is caught by the update guard
    meas_bad = (U.MeasurementModel(lambda x, u, p: jnp.log(x[:1] - 1e9), lambda x, u, p: jnp.eye(1)),)
    one = inputs._replace(ys=(inputs.ys[0][:, :1],), masks=None)
    out = U.ukf_filter(LIN_PROCESS, meas_bad, LIN_M0, LIN_P0, one)
    assert np.all(np.asarray(out.health) & U.HEALTH_UPDATE_FAILED)
    assert np.all(np.asarray(out.sensor_status) == U.SENSOR_FAILED)
    np.testing.assert_array_equal(out.filtered_means, out.predicted_means)
    assert np.isfinite(out.log_likelihood)
    sm = U.ukf_smoother(LIN_PROCESS, out, one)
    assert np.all(np.isfinite(np.asarray(sm.means)))


def test_unscented_transform_linear_exact_and_quadratic_mean():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(5, 12))
    L = rng.normal(size=(12, 12))
    P = L @ L.T / 12 + 0.1 * np.eye(12)
    m = rng.normal(size=12)
    mu, cov = U.unscented_transform(jnp.asarray(m), jnp.asarray(P), lambda x: jnp.asarray(A) @ x)
    np.testing.assert_allclose(mu, A @ m, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cov, A @ P @ A.T, rtol=1e-11, atol=1e-11)
    B = rng.normal(size=(12, 12))
    mu, _ = U.unscented_transform(jnp.asarray(m), jnp.asarray(P), lambda x: (x @ jnp.asarray(B) @ x)[None],
                                  U.SigmaPointParams(0.5, 2.0, 0.0))
    np.testing.assert_allclose(mu[0], m @ B @ m + np.trace(B @ P), rtol=1e-11)


def test_weights_defaults_are_sane_and_match_filterpy():
    from filterpy.kalman import MerweScaledSigmaPoints

    for sp in (U.SigmaPointParams(), U.SigmaPointParams(1e-3, 2.0, 0.0), U.SigmaPointParams(0.5, 2.0, 1.0)):
        wm, wc, _ = U.merwe_weights(12, sp)
        fp = MerweScaledSigmaPoints(12, *sp)
        np.testing.assert_allclose(wm, fp.Wm, rtol=1e-12)
        np.testing.assert_allclose(wc, fp.Wc, rtol=1e-12)
        np.testing.assert_allclose(np.sum(wm), 1.0, rtol=1e-9)
    wm, wc, _ = U.merwe_weights(12)
    assert np.all(np.asarray(wm) >= 0) and np.all(np.asarray(wc) >= 0)


def test_bad_model_arguments_raise():
    inputs = lin_log(0, T=10)
    with pytest.raises(ValueError, match="measurement models"):
        U.ukf_filter(LIN_PROCESS, LIN_MEAS[:1], LIN_M0, LIN_P0, inputs)
    with pytest.raises(ValueError, match="gate_prob"):
        U.ukf_filter(LIN_PROCESS, (LIN_MEAS[0]._replace(gate_prob=1.5), LIN_MEAS[1]),
                     LIN_M0, LIN_P0, inputs)
    with pytest.raises(ValueError, match="smoother needs"):
        # what ukf_filter(..., store_predicted=False) returns: no predicted moments
        U.ukf_smoother(LIN_PROCESS, U.UKFOutput(*([None] * len(U.UKFOutput._fields))), inputs)


# ---------------------------------------------------------------------------
# Cross-check against filterpy 2.0 on a nonlinear 12-state model


N_J = 6                                   # joints: state (q_1..q_6, w_1..w_6)
LINKS = np.linspace(12.0, 7.0, N_J)       # mm


def chain_f(x, dt, xp):
    q, w = x[:N_J], x[N_J:]
    qp = xp.concatenate([q[1:], q[-1:] * 0.0])
    qm = xp.concatenate([q[:1] * 0.0, q[:-1]])
    acc = -4.0 * xp.sin(q) - 0.8 * w + 2.0 * (qm - 2.0 * q + qp) - 0.3 * w * xp.abs(w)
    return xp.concatenate([q + dt * w + 0.5 * dt**2 * acc, w + dt * acc])


def chain_Q(dt, xp):
    return xp.diag(xp.concatenate([xp.full(N_J, 1e-6 * dt), xp.full(N_J, 0.05 * dt)]))


def tip_h(x, xp):
    phi = xp.cumsum(x[:N_J])
    return xp.stack([xp.sum(LINKS * xp.sin(phi)), xp.sum(LINKS * xp.cos(phi)), phi[-1]])


CAM_IDX = np.array([0, 2, 4])
R_TIP = np.diag([0.05, 0.05, 1e-3])
R_CAM = np.diag([1e-3, 2e-3, 1e-3])

CHAIN_PROCESS = U.ProcessModel(lambda x, u, dt, p: chain_f(x, dt, jnp),
                               lambda x, u, dt, p: chain_Q(dt, jnp))
CHAIN_MEAS = (U.MeasurementModel(lambda x, u, p: tip_h(x, jnp), lambda x, u, p: jnp.asarray(R_TIP)),
              U.MeasurementModel(lambda x, u, p: x[CAM_IDX], lambda x, u, p: jnp.asarray(R_CAM)))


def chain_log(seed, T, camera, dt=None):
    rng = np.random.default_rng(seed)
    if dt is None:
        dt = rng.uniform(0.004, 0.012, T)
        dt[T // 3] = 0.05  # a 50 ms gap
    x = np.concatenate([rng.normal(0.0, 0.3, N_J), rng.normal(0.0, 0.5, N_J)])
    ytip, ycam = np.zeros((T, 3)), np.zeros((T, 3))
    for k in range(T):
        x = chain_f(x, dt[k], np) + rng.multivariate_normal(np.zeros(12), chain_Q(dt[k], np))
        ytip[k] = tip_h(x, np) + rng.multivariate_normal(np.zeros(3), R_TIP)
        ycam[k] = x[CAM_IDX] + rng.multivariate_normal(np.zeros(3), R_CAM)
    mcam = np.zeros((T, 3), bool)
    if camera:
        mcam[::9] = True
        mcam[::9][::4, 1] = False  # some fixes lack an element
    return dt, ytip, ycam, mcam


CHAIN_M0 = np.zeros(12)
CHAIN_P0 = np.diag(np.concatenate([np.full(N_J, 0.1), np.full(N_J, 0.3)]))


def filterpy_run(dt, ytip, ycam, mcam, sp):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    # lower Cholesky, transposed: rows = columns of L, the same points as ours
    points = MerweScaledSigmaPoints(12, sp.alpha, sp.beta, sp.kappa,
                                    sqrt_method=lambda P: np.linalg.cholesky(P).T)
    kf = UnscentedKalmanFilter(12, 3, dt=0.01, hx=lambda x: tip_h(x, np),
                               fx=lambda x, dt: chain_f(x, dt, np), points=points)
    kf.x, kf.P, kf.R = CHAIN_M0.copy(), CHAIN_P0.copy(), R_TIP.copy()
    T = len(dt)
    fm, fP, pm, pP, ll = np.zeros((T, 12)), np.zeros((T, 12, 12)), np.zeros((T, 12)), np.zeros((T, 12, 12)), np.zeros(T)
    for k in range(T):
        kf.Q = chain_Q(dt[k], np)
        kf.predict(dt=dt[k])       # filterpy 2.0: regenerates sigmas_f from the prior
        pm[k], pP[k] = kf.x, kf.P
        kf.update(ytip[k])
        ll[k] += kf.log_likelihood
        o = mcam[k]
        if o.any():
            # second sensor: regenerate sigma points from the first update's posterior
            kf.sigmas_f = points.sigma_points(kf.x, kf.P)
            idx = CAM_IDX[o]
            kf.update(ycam[k][o], R=R_CAM[np.ix_(o, o)], hx=lambda x, idx=idx: x[idx])
            ll[k] += kf.log_likelihood
        fm[k], fP[k] = kf.x, kf.P
    return kf, fm, fP, pm, pP, ll


@pytest.mark.parametrize("camera,sp", [(False, U.SigmaPointParams()),
                                       (True, U.SigmaPointParams()),
                                       (True, U.SigmaPointParams(0.5, 2.0, 0.0))])
def test_cross_check_filterpy_nonlinear_12_states(camera, sp):
    T = 1000
    dt, ytip, ycam, mcam = chain_log(11, T, camera)
    cam_y = np.where(mcam, ycam, np.nan)  # missing given as NaN, plus the mask
    inputs = U.UKFInputs(jnp.asarray(dt), None, (jnp.asarray(ytip), jnp.asarray(cam_y)),
                         (None, jnp.asarray(mcam)))
    out = U.ukf_filter(CHAIN_PROCESS, CHAIN_MEAS, CHAIN_M0, CHAIN_P0, inputs, sigma_params=sp)
    kf, fm, fP, pm, pP, ll = filterpy_run(dt, ytip, ycam, mcam, sp)
    assert np.all(np.asarray(out.health) == 0)
    mean_close(out.filtered_means, fm, fP, 1e-6)
    cov_close(out.filtered_covs, fP, 1e-6)
    mean_close(out.predicted_means, pm, pP, 1e-6)
    cov_close(out.predicted_covs, pP, 1e-6)
    np.testing.assert_allclose(out.log_likelihoods, ll, rtol=1e-6, atol=1e-6)
    assert int(np.sum(np.asarray(out.sensor_status[:, 1]) == U.SENSOR_USED)) == int(mcam.any(1).sum())


def test_smoother_cross_check_filterpy_constant_dt():
    # filterpy's rts_smoother uses self.Q for every step (its Qs argument is unused),
    # so this check runs at constant dt, where Q is constant too.
    T, sp = 1000, U.SigmaPointParams()
    dt = np.full(T, 0.008)
    dt, ytip, ycam, mcam = chain_log(12, T, camera=False, dt=dt)
    inputs = U.UKFInputs(jnp.asarray(dt), None, (jnp.asarray(ytip), jnp.asarray(ycam)),
                         (None, jnp.asarray(mcam)))
    out = U.ukf_filter(CHAIN_PROCESS, CHAIN_MEAS, CHAIN_M0, CHAIN_P0, inputs, sigma_params=sp)
    kf, fm, fP, _, _, _ = filterpy_run(dt, ytip, ycam, mcam, sp)
    kf.Q = chain_Q(dt[0], np)
    xs, Ps, _ = kf.rts_smoother(fm, fP, dts=list(dt))
    sm = U.ukf_smoother(CHAIN_PROCESS, out, inputs, sigma_params=sp)
    assert np.all(np.asarray(sm.health) == 0)
    mean_close(sm.means, xs, Ps, 1e-6)
    cov_close(sm.covs, Ps, 1e-6)
    # smoothing helps: smaller variances than filtering everywhere but the last step
    assert np.all(np.diagonal(np.asarray(sm.covs[:-1]), axis1=1, axis2=2)
                  <= np.diagonal(np.asarray(out.filtered_covs[:-1]), axis1=1, axis2=2) * (1 + 1e-9))


def test_smoother_reusing_the_filters_cross_covariance_equals_recomputing_it():
    # ukf_smoother takes C_k from the filter's predict of step k+1 (the same sigma points of
    # N(m_k, P_k) through the same f): the same numbers as pushing them through f again, up
    # to rounding (the same operations in two programs: 1e-12 relative, i.e. ~1e4 ulp).
    T, sp = 600, U.SigmaPointParams()
    dt, ytip, ycam, mcam = chain_log(5, T, camera=True)
    inputs = U.UKFInputs(jnp.asarray(dt), None, (jnp.asarray(ytip), jnp.asarray(ycam)),
                         (None, jnp.asarray(mcam)))
    out = U.ukf_filter(CHAIN_PROCESS, CHAIN_MEAS, CHAIN_M0, CHAIN_P0, inputs, sigma_params=sp)
    assert out.predicted_cross_covs.shape == out.predicted_covs.shape
    assert out.predict_root_health.shape == (T,)
    reused = U.ukf_smoother(CHAIN_PROCESS, out, inputs, sigma_params=sp)
    again = U.ukf_smoother(CHAIN_PROCESS, out, inputs, sigma_params=sp, reuse_predict=False)
    # a filter output without the cross covariances (e.g. built by hand) takes the same path
    bare = U.ukf_smoother(CHAIN_PROCESS, out._replace(predicted_cross_covs=None), inputs,
                          sigma_params=sp)
    np.testing.assert_array_equal(np.asarray(bare.means), np.asarray(again.means))
    sd = np.sqrt(np.diagonal(np.asarray(again.covs), axis1=1, axis2=2))
    assert np.max(np.abs(np.asarray(reused.means - again.means)) / sd) < 1e-12
    scale = sd[:, :, None] * sd[:, None, :]
    assert np.max(np.abs(np.asarray(reused.covs - again.covs)) / scale) < 1e-12
    np.testing.assert_array_equal(np.asarray(reused.health), np.asarray(again.health))
    # the cross covariance itself: C_k = sum wc (X_i - m_(k-1)) (f(X_i) - m^-_k)'
    k = 17
    pts, wm, wc, _, _ = U.sigma_points(out.filtered_means[k - 1], out.filtered_covs[k - 1], sp)
    fx = jax.vmap(CHAIN_PROCESS.f, in_axes=(0, None, None, None))(pts, None, inputs.dt[k], None)
    C = ((pts - out.filtered_means[k - 1]).T * wc) @ (fx - wm @ fx)
    np.testing.assert_allclose(np.asarray(out.predicted_cross_covs[k]), np.asarray(C),
                               rtol=1e-12, atol=1e-15 * float(np.max(np.abs(C))))


def test_log_likelihood_gradient_wrt_params_matches_finite_difference():
    # params pytree reaches Q and R; the filter is differentiable through its guards
    proc = U.ProcessModel(LIN_PROCESS.f, lambda x, u, dt, p: p["q"] * _jQ(x, u, dt, p))
    meas = (U.MeasurementModel(LIN_MEAS[0].h, lambda x, u, p: p["r"] * jnp.asarray(R1), 0.9999),)
    inputs = lin_log(8, T=40)
    inputs = inputs._replace(ys=inputs.ys[:1], masks=inputs.masks[:1])

    def ll(p):
        return U.ukf_filter(proc, meas, LIN_M0, LIN_P0, inputs, p).log_likelihood

    p = {"q": jnp.asarray(1.3), "r": jnp.asarray(0.8)}
    g = jax.grad(ll)(p)
    for k in p:
        h = 1e-6
        up = dict(p, **{k: p[k] + h})
        dn = dict(p, **{k: p[k] - h})
        fd = (ll(up) - ll(dn)) / (2 * h)
        np.testing.assert_allclose(g[k], fd, rtol=1e-5)
