"""Tests of the endoscope state-space model (endostate.estimate.endoscope) and of
the "ukf" method of endostate.estimate.run.

Reference for the filter itself: filterpy 2.0's UnscentedKalmanFilter run on
the same model functions (wrapped per sigma point) and the same data, with the
same sigma points and the generic core's conventions (tests/test_ukf.py):
agreement to 1e-6 relative over >= 1,000 steps, with and without camera fixes.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import endostate  # noqa: F401  (float64)
import jax
import jax.numpy as jnp

from endostate.errors import EndostateInputError
from endostate.estimate import endoscope as E
from endostate.estimate import ukf as U
from endostate.io import SensorLog, write_log
from endostate.physics.mechanics import forced_joints
from endostate.physics.kinematics import tip_pose
from endostate.sim.world import WorldConfig, draw_world, simulate_run, with_mismatch

# one worker runs this module, so tests that filter logs of one length with the same
# options share the compiled filter (each compile is about 10 s; pyproject: --dist
# loadgroup)
pytestmark = pytest.mark.xdist_group("endoscope")


@functools.lru_cache(maxsize=None)
def _sim(seed: int, scale: float, world_seed: int = 0):
    from endostate.params import load_model

    model = load_model()
    cfg = WorldConfig(duration_scale=scale)
    world = draw_world(world_seed, model, 1, cfg)
    return world, simulate_run(seed, world, 0, cfg)


def _true_state(world, sim, model, i):
    """The filter's state x at sample i from the world's truth."""
    e = world.endoscope
    k_true = np.asarray(e.stiffness_nmm_per_rad)
    eps_a1 = float(e.intrinsic_slope_n_per_mm) / float(model.endoscope.intrinsic_slope_n_per_mm) - 1
    eps_g = float(e.force_gain) / float(model.endoscope.force_gain) - 1
    c = np.log(np.asarray(model.endoscope.stiffness_nmm_per_rad) / k_true)
    tr = sim.truth
    head = [(1 + eps_g) * tr.force_n[i], tr.slack_mm[i], sim.protocol.creep_mm_per_n_s,
            eps_a1, eps_g, 1.0]
    return jnp.asarray(np.r_[head, c, 0.0, 0.0]), eps_a1


# ---------------------------------------------------------------------------
# The model against the world


def test_camera_and_loadcell_models_match_the_world_at_the_true_state(model):
    world, sim = _sim(3, 0.05)
    p = E.model_params(model)
    tr = sim.truth
    for i in (0, 600, 1200):
        x, _ = _true_state(world, sim, model, i)
        u = E.StepInputs(jnp.asarray(tr.delta_mm[i]), 0.0, jnp.asarray(tr.delta_mm[i]), 0.0,
                         1.0, 1.0, 0.0, jnp.asarray(tr.delta_mm[i]), 1.0, 1.0)
        cam = np.asarray(E.camera_h(x, u, p))
        np.testing.assert_allclose(cam, [tr.tip[i, 0], tr.tip[i, 1], np.rad2deg(tr.tip[i, 2])],
                                   atol=1e-6)
        lc = float(E.loadcell_h(x, u, p)[0])
        # the one mismatch the model leaves out: a0 (5 % of 0.027 N, 4e-4 N of force)
        da0 = float(model.endoscope.intrinsic_offset_n - world.endoscope.intrinsic_offset_n)
        assert abs(lc - (tr.fcell_n[i] - tr.chatter_n[i]) - da0) < 1e-9


def test_pose_discrepancy_adds_to_the_tip_position_under_load_only(model):
    world, sim = _sim(3, 0.05)
    p = E.model_params(model)
    tr = sim.truth
    f0 = float(model.filter.pose_discrepancy_force_n)
    d = np.array([0.7, -0.4])
    for i in (0, 600, 1200):
        x, _ = _true_state(world, sim, model, i)
        u = E.StepInputs(jnp.asarray(tr.delta_mm[i]), 0.0, jnp.asarray(tr.delta_mm[i]), 0.0,
                         1.0, 1.0, 0.0, jnp.asarray(tr.delta_mm[i]), 1.0, 1.0)
        ip = E.N_EXTRA + model.endoscope.n_links
        moved = np.asarray(E.camera_h(x.at[ip:].set(d), u, p)) - np.asarray(E.camera_h(x, u, p))
        w = E.DISCREPANCY_ONSET_FRAC * f0
        fp = w * np.logaddexp(0.0, tr.force_n[i] / w)
        a = fp / (fp + f0)
        np.testing.assert_allclose(moved, [a * d[0], a * d[1], 0.0], atol=1e-12)
    # nearly zero with no force (the onset smoothed over w: ln 2 w / (ln 2 w + F_0)),
    # vanishing below it, half of d at F_0, never a negative weight, and smooth at 0
    share = lambda f: float(E.discrepancy_share(jnp.asarray(f), p))   # noqa: E731
    assert share(0.0) == pytest.approx(np.log(2) * 0.1 / (np.log(2) * 0.1 + 1.0), rel=1e-12)
    assert 0.0 < share(-1.0) < 1e-4 and share(f0) == pytest.approx(0.5, abs=1e-4)
    np.testing.assert_allclose(E.pose_discrepancy(jnp.asarray(f0), jnp.asarray(d), p)[:2], d / 2,
                               atol=1e-4)
    slope = jax.grad(lambda f: E.discrepancy_share(f, p))
    assert float(slope(-1e-9)) == pytest.approx(float(slope(1e-9)), rel=1e-6)
    m0, P0 = E.initial_belief(p)
    sd = float(model.filter.pose_discrepancy_sd_mm)
    np.testing.assert_allclose(np.diag(np.asarray(P0))[-2:], sd ** 2)
    assert E.state_names(model.endoscope.n_links)[-2:] == ("pose_dx_mm", "pose_dy_mm")


def test_camera_latency_adds_noise_along_the_knob_only_while_it_turns(model):
    # camera_R's latency term (s v)^2 J_k J_k': J_k the tip's motion per mm of knob
    # (delta and, through beta, the scaled force), here by central differences
    # (step 1e-5 mm: truncation ~1e-10 of h's curvature, rounding ~1e-11; bound 1e-6
    # relative). With the knob locked (v = 0) R is the camera noise and the LVDT term.
    world, sim = _sim(3, 0.05)
    p = E.model_params(model)
    x, _ = _true_state(world, sim, model, 900)
    x = x.at[E.I_BETA].set(1.7)
    d0 = float(sim.truth.delta_mm[900])
    u = E.StepInputs(*(jnp.asarray(v) for v in (d0, 0.0, d0, 0.0, 1.0, 1.0, 0.0, d0, 1.0, 1.0)))
    f = model.filter
    h = 1e-5

    def along(beta):    # d h / d delta with the scaled force moved by beta per mm
        hp = E.camera_h(x.at[E.I_FORCE].add(beta * h), u._replace(delta_mm=jnp.asarray(d0 + h)), p)
        hm = E.camera_h(x.at[E.I_FORCE].add(-beta * h), u._replace(delta_mm=jnp.asarray(d0 - h)), p)
        return np.asarray(hp - hm) / (2 * h)

    J, J_knob = along(0.0), along(1.7)
    locked = np.diag([float(f.camera_pos_sd_mm) ** 2] * 2 + [float(f.camera_angle_sd_deg) ** 2])
    np.testing.assert_allclose(np.asarray(E.camera_R(x, u, p)),
                               locked + float(f.lvdt_sd_mm) ** 2 * np.outer(J, J),
                               rtol=1e-6, atol=1e-12)
    v = 2.5    # mm/s, a ramp
    added = (np.asarray(E.camera_R(x, u._replace(knob_rate_mm_per_s=jnp.asarray(v)), p))
             - np.asarray(E.camera_R(x, u, p)))
    np.testing.assert_allclose(added, (float(f.camera_latency_sd_s) * v) ** 2
                               * np.outer(J_knob, J_knob), rtol=1e-6, atol=1e-12)
    assert np.abs(J_knob - J).max() > 0.1 * np.abs(J).max()    # the force's part matters
    # the input: the smoothed LVDT's step over dt, 0 at the first sample
    prep = E.prepare_inputs(sim.log, p, "log")
    dt = np.asarray(prep.inputs.dt)
    rate = np.asarray(prep.inputs.u.knob_rate_mm_per_s)
    assert rate[0] == 0.0
    np.testing.assert_allclose(rate[1:], np.asarray(prep.inputs.u.knob_step_mm)[1:] / dt[1:],
                               rtol=1e-15)


@pytest.mark.parametrize("n, m", [(200, 24), (49, 24), (30, 24), (2, 24), (60, 5)])
def test_smoothed_delta_var_frac_is_the_fits_sum_of_squared_weights(n, m):
    # delta~ is linear in the readings: column j of the map is delta~ of a unit reading at
    # j, so with white noise the variance share at k is the row's sum of squares (exact,
    # bound 1e-12 for rounding); the log's ends (edge fits) and a log shorter than the
    # window included, and the open-ended form (the log goes on) for all but the last m.
    M = np.array([E.smoothed_delta_mm(unit, m) for unit in np.eye(n)]).T
    want = np.sum(M ** 2, axis=1)
    np.testing.assert_allclose(E.smoothed_delta_var_frac(np.arange(n), n, m), want,
                               rtol=0, atol=1e-12)
    if n > 2 * m + 1:
        np.testing.assert_allclose(E.smoothed_delta_var_frac(np.arange(n - m), None, m),
                                   want[:n - m], rtol=0, atol=1e-12)
        assert want[n // 2] < 0.5 * want[0] < 0.5       # the interior gains most


def test_outputs_take_the_bend_from_the_smoothed_lvdt(model):
    # the tip angle is linear in z: mean (delta~ - b) / R, variance (var b + lvdt_sd^2
    # frac) / R^2 (deg), to rounding (1e-9 relative). On a world log (3.5 s, camera, the
    # model's LVDT noise) the raw reading's mean squared error exceeds delta~'s by the
    # noise the fit removes, lvdt_sd^2 mean(1 - frac) / R^2: 0.0094 deg^2, measured
    # 0.0094. Bound 15 %: the noise's sample variance over 3,500 readings has a relative
    # sd of 2.4 %, and its cross term with the slack's error is smaller still.
    world, sim = _sim(5, 0.1)
    p = E.model_params(model)
    est = E.filter_arrays(sim.log, model)
    prep = E.prepare_inputs(sim.log, p, "log")
    u = prep.inputs.u
    r = float(model.endoscope.ring_radius_mm)
    b, var_b = est.filtered.mean[:, 1], est.filtered.sd[:, 1] ** 2
    np.testing.assert_allclose(est.filtered.mean[:, 4],
                               np.rad2deg((np.asarray(u.smooth_delta_mm) - b) / r), rtol=1e-9)
    var = np.rad2deg(1.0) ** 2 * (var_b + float(model.filter.lvdt_sd_mm) ** 2
                                  * np.asarray(u.smooth_var_frac)) / r ** 2
    np.testing.assert_allclose(est.filtered.sd[:, 4] ** 2, var, rtol=1e-9)
    true = np.rad2deg(sim.truth.tip[:, 2])
    raw = np.rad2deg((sim.log.delta_mm - b) / r)
    gain = np.mean((raw - true) ** 2) - np.mean((est.filtered.mean[:, 4] - true) ** 2)
    removed = (np.rad2deg(1.0) * float(model.filter.lvdt_sd_mm) / r) ** 2 * np.mean(
        1.0 - np.asarray(u.smooth_var_frac))
    assert abs(gain / removed - 1.0) < 0.15, (gain, removed)


def test_fixed_point_iterations_reach_the_tip_within_1e3_mm(model):
    # the worst sigma points: soft scope (0.7 x, +-15 % alternating), 7 N, 80-160 deg
    e = model.endoscope
    soft = e._replace(stiffness_nmm_per_rad=e.stiffness_nmm_per_rad * 0.7
                      * (1 + 0.15 * jnp.array([1.0, -1.0] * 5)))
    th, f = np.meshgrid(np.deg2rad(np.linspace(80, 160, 9)), np.linspace(0, 7, 8))
    th, f = jnp.asarray(th.ravel()), jnp.asarray(f.ravel())

    def tip(iters):
        q = jax.vmap(lambda a, b: forced_joints(a, b, soft, True, iters))(th, f)
        return np.asarray(tip_pose(q, e.link_length_mm))[:, :2]

    assert np.max(np.abs(tip(E.FIXED_POINT_ITERATIONS) - tip(300))) < 1e-3


def _spd(rng, sd):
    A = rng.normal(size=(sd.size, sd.size))
    corr = 0.5 * np.corrcoef(A @ A.T) + 0.5 * np.eye(sd.size)   # well conditioned
    return corr * np.outer(sd, sd)


def test_process_moments_equal_the_unscented_predict(model):
    # process_moments (the predict's closed form) against the sigma-point predict it
    # replaced, over prior-wide beliefs, 1 kHz steps and a 0.5 s gap: the mean and
    # Cov(x, f(x)) are exact in both (the unscented transform is exact for the mean of a
    # quadratic and for odd moments), so they agree to rounding (bound 1e-10 in sds); the
    # covariance differs only by the variance of the creep products, dt^2 (a1 delta)^2
    # P_cc P_ee and the like, which the sigma points do not see (bound 1e-6 of sd_i sd_j),
    # and by the sigma points' own rounding: they rebuild P through its Cholesky factor,
    # exact to about eps |P| absolute, which is 1e-6 of the creep's variance (sd 2e-5
    # mm/(N s) beside sds of 0.8): bound 1e-13 |P| more.
    p = E.model_params(model)
    m0, P0 = E.initial_belief(p)
    sp = E.sigma_point_params(p)
    ut = U.ProcessModel(E.process_f, E.process_Q)
    rng = np.random.default_rng(3)
    sd0 = np.sqrt(np.diag(np.asarray(P0)))
    for dt in (1e-3, 1e-3, 0.5):
        mean = np.asarray(m0) + rng.normal(size=m0.shape) * sd0
        mean[E.I_FORCE], mean[E.I_CREEP], mean[E.I_BETA] = 3.0, 6e-4, 0.8
        cov = _spd(rng, sd0 * rng.uniform(0.1, 1.0, sd0.size))
        u = E.StepInputs(*[jnp.asarray(v) for v in rng.uniform(0.0, 0.05, len(E.StepInputs._fields))])
        u = u._replace(delta_mm=jnp.asarray(12.0), knob_step_mm=jnp.asarray(0.01))
        a = U._predict(jnp.asarray(mean), jnp.asarray(cov), u, jnp.asarray(dt), ut, p, sp)
        b = U._predict(jnp.asarray(mean), jnp.asarray(cov), u, jnp.asarray(dt), E.PROCESS, p, sp)
        assert int(a[4]) == 0             # the sigma points took P as it is (no repair)
        sd = np.sqrt(np.diag(np.asarray(a[1])))
        assert np.max(np.abs(np.asarray(a[0] - b[0])) / sd) < 1e-10
        bound = 1e-6 * np.outer(sd, sd) + 1e-13 * np.max(np.abs(np.asarray(a[1])))
        assert np.all(np.abs(np.asarray(a[1] - b[1])) < bound)
        bound = (1e-10 * np.outer(np.sqrt(np.diag(cov)), sd)
                 + 1e-13 * np.max(np.abs(np.asarray(a[1]))))
        assert np.all(np.abs(np.asarray(a[3] - b[3])) < bound)
        assert int(b[4]) == 0 and int(b[2]) == 0


def test_process_moments_match_monte_carlo_where_the_products_dominate(model):
    # the closed form's product variance (Isserlis), checked where it is most of the
    # slack's variance: creep, eps_a1 and f uncertain and correlated, centred where the
    # linear part vanishes (c = f = 0, eps_a1 = -1: a test of the formula, not a scope), a
    # 200 s step. 400,000
    # draws: the sample variance's relative sd is about sqrt(2 / 4e5) = 2.2e-3 (more with
    # the kurtosis of the products); bound 2 %, and the mean to 5 Monte-Carlo sds.
    p = E.model_params(model)
    m0, _ = E.initial_belief(p)
    n = m0.shape[0]
    mean = np.asarray(m0).copy()
    mean[E.I_FORCE], mean[E.I_CREEP], mean[E.I_EPS_A1], mean[E.I_BETA] = 0.0, 0.0, -1.0, 0.5
    sd = np.full(n, 1e-3)
    sd[E.I_FORCE], sd[E.I_CREEP], sd[E.I_EPS_A1] = 2.0, 4e-4, 0.2
    cov = _spd(np.random.default_rng(5), sd)
    u = E.StepInputs(*[jnp.asarray(0.0)] * len(E.StepInputs._fields))._replace(
        delta_mm=jnp.asarray(15.0), knob_step_mm=jnp.asarray(0.02))
    dt = 200.0
    m, P, C = E.process_moments(jnp.asarray(mean), jnp.asarray(cov), u, jnp.asarray(dt), p)
    x = np.random.default_rng(6).multivariate_normal(mean, cov, size=400_000)
    fx = np.asarray(jax.vmap(E.process_f, in_axes=(0, None, None, None))(
        jnp.asarray(x), u, jnp.asarray(dt), p))
    i = E.I_SLACK
    quad_share = 1.0 - float((np.asarray(C)[:, i] @ np.linalg.solve(cov, np.asarray(C)[:, i]))
                             / float(P[i, i]))
    assert quad_share > 0.9          # the products are most of the variance here
    assert abs(fx[:, i].mean() - float(m[i])) < 5 * fx[:, i].std() / np.sqrt(len(x))
    assert abs(fx[:, i].var() / float(P[i, i]) - 1.0) < 0.02
    # Cov(x, f(x)_slack), each element to 5 Monte-Carlo sds (sqrt(var x_j var y / N))
    xc, yc = x - x.mean(0), fx[:, i] - fx[:, i].mean()
    se = np.sqrt(x.var(0) * yc.var() / len(x))
    assert np.all(np.abs(xc.T @ yc / len(x) - np.asarray(C)[:, i]) < 5 * se)


def test_process_adjoint_is_the_transition_jacobians_product(model):
    # the smoother's backward step by rank-one corrections equals A' lam, A' Lam A with A
    # from forward-mode differentiation of process_f (rounding: 1e-13 relative)
    p = E.model_params(model)
    rng = np.random.default_rng(4)
    n = E.initial_belief(p)[0].shape[0]
    for _ in range(5):
        x = jnp.asarray(rng.normal(size=n) * 0.3 + 0.5)
        u = E.StepInputs(*(jnp.asarray(rng.normal() * 3.0) for _ in E.StepInputs._fields))
        dt = jnp.asarray(rng.uniform(5e-4, 2e-3))
        lam = jnp.asarray(rng.normal(size=n))
        L = rng.normal(size=(n, n))
        Lam = jnp.asarray(L @ L.T)
        A = jax.jacfwd(E.process_f)(x, u, dt, p)
        got_l, got_L = E.process_adjoint(lam, Lam, x, u, dt, p)
        np.testing.assert_allclose(got_l, A.T @ lam, rtol=1e-13,
                                   atol=1e-13 * float(jnp.max(jnp.abs(lam))))
        np.testing.assert_allclose(got_L, A.T @ Lam @ A, rtol=1e-13,
                                   atol=1e-13 * float(jnp.max(jnp.abs(Lam))))


def test_filter_smoother_equals_filter_then_rts_smoother(model):
    # the campaign path (ukf_filter_smoother: MBF, rows at the stride) against ukf_filter +
    # ukf_smoother on a world log with camera fixes, gates and load-cell windows: the same
    # numbers up to rounding (bound 1e-9 in sds: two orders of summation over 3,500 steps;
    # about 1e-12 measured on a 35 s log), every health and sensor-status flag equal.
    world, sim = _sim(2, 0.1)
    p = E.model_params(model)
    prep = E.prepare_inputs(sim.log, p, "log")
    ss = E.state_space(p)
    for stride in (1, 10):
        f, sm = U.ukf_filter_smoother(ss.process, ss.measurements, ss.init_mean, ss.init_cov,
                                      prep.inputs, p, ss.sigma_params, stride)
        out = U.ukf_filter(ss.process, ss.measurements, ss.init_mean, ss.init_cov, prep.inputs,
                           p, ss.sigma_params, store_predicted=False)
        full = U.ukf_smoother(ss.process, out, prep.inputs, p, ss.sigma_params)
        ref = full._replace(means=full.means[::stride], covs=full.covs[::stride])
        assert int(np.sum(np.asarray(out.sensor_status)[:, 1] == U.SENSOR_USED)) > 10
        np.testing.assert_array_equal(np.asarray(f.health), np.asarray(out.health))
        np.testing.assert_array_equal(np.asarray(f.sensor_status), np.asarray(out.sensor_status))
        # the two programs are compiled apart, so their roundings may differ with the CPU
        # (bit for bit on one machine, 3e-12 relative on another): the same 1e-9 sd bound
        fsd = np.sqrt(np.diagonal(np.asarray(out.filtered_covs[::stride]), axis1=1, axis2=2))
        assert np.max(np.abs(np.asarray(f.filtered_means - out.filtered_means[::stride]))
                      / fsd) < 1e-9
        sd = np.sqrt(np.diagonal(np.asarray(ref.covs), axis1=1, axis2=2))
        assert np.max(np.abs(np.asarray(sm.means - ref.means)) / sd) < 1e-9
        scale = sd[:, :, None] * sd[:, None, :]
        assert np.max(np.abs(np.asarray(sm.covs - ref.covs)) / scale) < 1e-9
        np.testing.assert_array_equal(np.asarray(sm.health), np.asarray(ref.health))


def test_camera_model_equals_forced_joints_15_iterations_to_rounding(model):
    # joints_rad (the camera model) runs forced_joints' 15 relaxed steps in the residual
    # form (mechanics.relaxed_joints): the same iterates, so the same tip up to rounding.
    # Bound 1e-10 rad / mm / deg: rounding of 16 steps of ~10 terms (~1e-13 measured),
    # against tip sds of 0.1 mm and the 15 iterations' own error of up to 3e-4 mm.
    e = model.endoscope
    p = E.model_params(model)
    rng = np.random.default_rng(11)
    th, f, k = np.meshgrid(np.deg2rad(np.linspace(80, 160, 5)), np.linspace(0, 7, 5),
                           [0.7, 1.0, 1.3])
    th, f, k = th.ravel(), f.ravel(), k.ravel()
    c = -np.log(k)[:, None] + rng.normal(0.0, 0.15, (k.size, e.n_links))
    slack = rng.normal(0.0, 0.3, k.size)
    delta = th * float(e.ring_radius_mm) + slack

    def old(force, b, ci, d):
        theta = (d - b) / e.ring_radius_mm
        scope = e._replace(stiffness_nmm_per_rad=e.stiffness_nmm_per_rad * jnp.exp(-ci))
        return forced_joints(theta, force, scope, True, E.FIXED_POINT_ITERATIONS)

    args = tuple(jnp.asarray(a) for a in (f, slack, c, delta))
    q_old = jax.vmap(old)(*args)
    q_new = jax.vmap(lambda a, b, ci, d: E.joints_rad(a, b, ci, d, p))(*args)
    assert np.max(np.abs(np.asarray(q_new - q_old))) < 1e-10
    def pose(q):   # DESIGN 3.1's tip pose, from kinematics (jnp's sin and cos)
        t = tip_pose(q, e.link_length_mm)
        return jnp.stack([t[0], t[1], jnp.rad2deg(t[2])])

    poses_new = jax.vmap(lambda qq: E._poses(qq, p))(q_new)
    assert np.max(np.abs(np.asarray(poses_new - jax.vmap(pose)(q_old)))) < 1e-10
    # and through camera_h at a state (force through eps_g, the discrepancy added)
    n = E.N_EXTRA + e.n_links + E.N_POSE
    x = jnp.zeros(n).at[E.I_FORCE].set(4.0).at[E.I_EPS_G].set(0.03).at[E.I_SLACK].set(0.2)
    x = x.at[E.I_C:E.I_C + e.n_links].set(jnp.asarray(c[7])).at[n - 2:].set(jnp.array([0.3, -0.2]))
    u = E.StepInputs(*(jnp.asarray(v) for v in (float(delta[7]), 0.0, 0.0, 0.0, 1.0, 1.0, 0.0,
                                                 float(delta[7]), 1.0, 1.0)))
    q = old(4.0 / 1.03, 0.2, jnp.asarray(c[7]), jnp.asarray(float(delta[7])))
    want = pose(q) + E.pose_discrepancy(jnp.asarray(4.0 / 1.03), jnp.array([0.3, -0.2]), p)
    np.testing.assert_allclose(np.asarray(E.camera_h(x, u, p)), np.asarray(want), rtol=0, atol=1e-10)


def _reference_moments(mean, cov, delta_mm, params, iterations=300):
    """The output transform's mean and sd, written out directly: the unscented
    transform of z = (f, eps_g, b + e_delta, c, d) with every sigma point's chain
    solved by `iterations` relaxed fixed-point steps (mechanics.forced_joints)."""
    n_links = params.endoscope.stiffness_nmm_per_rad.shape[-1]
    ip = E.N_EXTRA + n_links
    idx = np.r_[E.I_FORCE, E.I_EPS_G, E.I_SLACK, np.arange(E.I_C, ip + E.N_POSE)]
    Pzz = cov[np.ix_(idx, idx)].at[2, 2].add(params.filter.lvdt_sd_mm ** 2)
    pts, wm, wc, _, _ = U.sigma_points(mean[idx], Pzz, E.output_sigma_params(len(idx)))
    e = params.endoscope

    def g(z):
        force = z[0] / (1.0 + z[1])
        scope = e._replace(stiffness_nmm_per_rad=e.stiffness_nmm_per_rad * jnp.exp(-z[3:ip - 3]))
        q = forced_joints((delta_mm - z[2]) / e.ring_radius_mm, force, scope, True, iterations)
        p = tip_pose(q, e.link_length_mm)
        pose = jnp.stack([p[0], p[1], jnp.rad2deg(p[2])])
        pose = pose + E.pose_discrepancy(force, z[ip - 3:], params)
        return jnp.concatenate([force[None], pose, q])

    G = jax.vmap(g)(pts)
    gm = wm @ G
    var = jnp.diag(((G - gm).T * wc) @ (G - gm))
    return (jnp.concatenate([gm[:1], mean[E.I_SLACK][None], gm[1:]]),
            jnp.sqrt(jnp.concatenate([var[:1], cov[E.I_SLACK, E.I_SLACK][None], var[1:]])))


def _operating_range(model, params):
    """(means, covs, delta_mm) over bends 80-160 deg, forces 0-7 N, stiffness 0.7-1.3 of
    the model's (+-15 % alternating per joint on top), each with the prior's spread of
    the constants (no camera: the widest sigma points) and a force sd of 0.3 N."""
    e = model.endoscope
    m0, P0 = E.initial_belief(params)
    P = P0.at[E.I_FORCE, E.I_FORCE].set(0.3 ** 2)
    alt = jnp.log(1 + 0.15 * jnp.array([1.0, -1.0] * 5))
    cases = []
    for bend in (80.0, 120.0, 160.0):
        for force in (0.0, 3.5, 7.0):
            for stiff in (0.7, 1.0, 1.3):
                m = (m0.at[E.I_FORCE].set(force).at[E.I_SLACK].set(0.1)
                     .at[E.I_C:E.I_C + e.n_links].set(-jnp.log(stiff) - alt))
                cases.append((m, float(e.ring_radius_mm) * np.deg2rad(bend) + 0.1))
    return (jnp.stack([c[0] for c in cases]), jnp.broadcast_to(P, (len(cases),) + P.shape),
            jnp.asarray([c[1] for c in cases]))


def test_output_transform_matches_300_iterations_over_the_operating_range(model):
    params = E.model_params(model)
    means, covs, delta = _operating_range(model, params)
    fast = E.moments_over_time(means, covs, delta, params)
    ref_m, ref_sd = jax.jit(jax.vmap(lambda m, P, d: _reference_moments(m, P, d, params)))(
        means, covs, delta)
    ref_m, ref_sd = np.asarray(ref_m), np.asarray(ref_sd)
    # the filter's needs: means within 1e-2 sd and sds within 1 % (a 2-sd
    # interval's coverage then moves by under 1e-3, below any study's Monte-Carlo
    # error); measured 4.7e-3 sd, 7.2e-3 and 3.4e-3 mm (the 15 fixed-point
    # iterations this replaced: 2.6e-2 sd, 3.7e-2 and 5.5e-2 mm on this grid)
    assert np.max(np.abs(np.asarray(fast.mean) - ref_m) / ref_sd) < 1e-2
    assert np.max(np.abs(np.asarray(fast.sd) - ref_sd) / ref_sd) < 1e-2
    assert np.max(np.abs(np.asarray(fast.mean)[:, 2:4] - ref_m[:, 2:4])) < 1e-2   # mm


def test_output_covariance_matches_monte_carlo_along_every_direction(model):
    """The outputs' (force, slack, tip x, y, angle) covariance from output_moments
    against a Monte Carlo propagation of the same state Gaussian (20,000 draws,
    the camera model's chain), along each eigendirection of the Monte Carlo
    covariance, at a loaded state a calibrated scope has without a camera: c and d
    narrow (the pose calibration), the slack at its prior's 0.2 mm. Across the
    slack's motion the tip's spread is mostly curvature, which the filter's Merwe
    constants stated 2.3 times too large on filtered states (1.40 at this one;
    docs/decisions.md, "The output transform's own weights"). Tolerance 10 % on
    each variance: the draws' own error is 1 % (sqrt(2 / 20,000), 3 sds 3 %); the
    rest is what 2 n_z + 1 points cannot hold (cross terms, higher orders;
    measured within 5 % on filtered states)."""
    params = E.model_params(model)
    n_links = model.endoscope.n_links
    m0, P0 = E.initial_belief(params)
    c, ip = slice(E.I_C, E.I_C + n_links), E.I_C + n_links
    m = m0.at[E.I_FORCE].set(3.0).at[E.I_SLACK].set(0.1)
    P = (P0.at[E.I_FORCE, E.I_FORCE].set(0.01 ** 2).at[E.I_EPS_G, E.I_EPS_G].set(0.003 ** 2)
         .at[c, c].multiply(0.05).at[ip:, ip:].set(0.05 ** 2 * jnp.eye(E.N_POSE)))
    delta = float(model.endoscope.ring_radius_mm) * np.deg2rad(120.0) + 0.1
    om, _, oc = jax.jit(lambda m, P, d: E.output_moments(m, P, d, params, full_cov=True))(
        m, P, jnp.asarray(delta))
    C = np.asarray(oc)[:5, :5]
    lvdt = float(params.filter.lvdt_sd_mm)

    def outputs(x, d):
        return jnp.concatenate([E.force_n(x)[None], x[E.I_SLACK][None],
                                E._camera_h_delta(x, d, params)])

    k1, k2 = jax.random.split(jax.random.PRNGKey(7))
    x = jax.random.multivariate_normal(k1, m, P, (20000,), method="eigh")
    d = delta + lvdt * jax.random.normal(k2, (20000,))
    H = np.asarray(jax.jit(jax.vmap(outputs))(x, d))
    w, V = np.linalg.eigh(np.cov(H.T))
    ratio = np.einsum("ij,ik,kj->j", V, C, V) / w
    print("UT / Monte Carlo variance along the eigendirections, thin to wide:", ratio)
    assert np.all(np.abs(ratio - 1.0) < 0.10), ratio
    # the means within 4 of the draws' standard errors
    assert np.all(np.abs(np.asarray(om)[:5] - H.mean(0)) < 4 * H.std(0) / np.sqrt(len(H)))


def test_force_and_angle_moments_equal_the_output_transform(model):
    """force_angle_moments (the monitor's outputs, no chain solve) against
    output_moments over the operating range and along a filtered log: equal to
    rounding (measured 5e-15 relative in the force's variance, 1e-13 deg and 1e-13
    relative in the angle's moments; the bound 1e-10 leaves room for other BLAS)."""
    params = E.model_params(model)
    means, covs, delta = _operating_range(model, params)
    _, sim = _sim(3, 0.1)
    prep = E.prepare_inputs(sim.log, params)
    m0, P0 = E.initial_belief(params)
    out = U.ukf_filter(E.PROCESS, E.state_space(params).measurements, m0, P0, prep.inputs,
                       params, E.sigma_point_params(params), store_predicted=False)
    means = jnp.concatenate([means, out.filtered_means[::5]])
    covs = jnp.concatenate([covs, out.filtered_covs[::5]])
    delta = jnp.concatenate([delta, prep.inputs.u.delta_mm[::5]])
    om, ov, _ = jax.jit(jax.vmap(lambda m, P, d: E.output_moments(m, P, d, params)))(
        means, covs, delta)
    fm, fv, th, thv = jax.jit(jax.vmap(lambda m, P, d: E.force_angle_moments(m, P, d, params)))(
        means, covs, delta)
    om, ov = np.asarray(om), np.asarray(ov)
    assert np.all(np.isfinite(ov[:, [0, 4]]))
    assert np.max(np.abs(np.asarray(fm) - om[:, 0]) / np.sqrt(ov[:, 0])) < 1e-10
    assert np.max(np.abs(np.asarray(fv) / ov[:, 0] - 1.0)) < 1e-10
    assert np.max(np.abs(np.asarray(th) - om[:, 4])) < 1e-10                 # deg
    assert np.max(np.abs(np.asarray(thv) / ov[:, 4] - 1.0)) < 1e-10


def test_chain_solve_reaches_the_equilibrium_at_the_centre(model):
    # one point (the centre alone): fixed-point start, then chord steps: the
    # self-consistency residual of mechanics is at rounding level
    from endostate.physics.mechanics import self_consistency_residual

    params = E.model_params(model)
    e = model.endoscope
    for stiff in (0.7, 1.3):
        for force in (0.5, 7.0):
            soft = e._replace(stiffness_nmm_per_rad=e.stiffness_nmm_per_rad * stiff)
            theta = jnp.deg2rad(jnp.array([160.0]))
            q = E._chain_solve(theta, force / soft.stiffness_nmm_per_rad[None, :], params)[0]
            assert float(self_consistency_residual(q, theta[0], force, soft)) < 1e-9
            assert abs(float(jnp.sum(q) - theta[0])) < 1e-12


def test_boxcar_windows_null_spindle_harmonics_and_cover_time(model):
    # the window mechanics alone: +-3 N of chatter around 2 N would imply a
    # negative tip force, refused as implausible (tests/test_faults.py)
    p = E.model_params(model)._replace(plausibility=None)   # 5000 rpm: 12 ms windows
    t = np.arange(600) / 1000.0
    f_s = 5000 / 60
    chatter = sum(np.sin(2 * np.pi * h * f_s * t + h) for h in (1, 2, 3))
    log = SensorLog(t, np.full(600, 9.0), 2.0 + chatter, *(np.full(600, np.nan),) * 3)
    prep = E.prepare_inputs(log, p)
    y = np.asarray(prep.inputs.ys[0])[:, 0]
    ends = np.flatnonzero(np.isfinite(y))
    assert np.all(np.diff(ends) == 12) and prep.windows == 50
    np.testing.assert_allclose(y[ends], 2.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(prep.inputs.u.win_inv_neff)[ends], 1 / 12)
    # a non-integer period (4,900 rpm: 12.24 samples): edge samples are split, so the
    # leakage (0.4 % of the amplitude) stays below the 1 % the spindle tolerance
    # already puts into R; whole-sample windows of 12 or 13 would leak up to ~8 %
    p2 = E.model_params(model, spindle_rpm=4900.0)._replace(plausibility=None)
    chatter2 = np.sin(2 * np.pi * 4900 / 60 * t)
    prep2 = E.prepare_inputs(log._replace(fcell_n=2.0 + chatter2), p2)
    y2 = np.asarray(prep2.inputs.ys[0])[:, 0]
    assert np.max(np.abs(y2[np.isfinite(y2)][:-1] - 2.0)) < 0.005   # last window is partial


def test_nan_fcell_stretch_and_time_gap_are_left_out_and_flagged(model):
    p = E.model_params(model)
    n = 400
    t = np.arange(n) / 1000.0
    t[200:] += 0.05                                # a 50 ms gap
    fc = np.full(n, 3.0)
    fc[50:80] = np.nan                             # 30 samples: windows 4-6 hit, one empty
    log = SensorLog(t, np.full(n, 9.0), fc, *(np.full(n, np.nan),) * 3)
    prep = E.prepare_inputs(log, p)
    assert prep.flags[200] & E.HEALTH_TIME_GAP and not np.any(prep.flags[1:200] & E.HEALTH_TIME_GAP)
    assert np.all(prep.flags[50:80] & E.HEALTH_FCELL_MISSING)
    assert prep.empty_windows == 1
    assert np.sum((prep.flags & E.HEALTH_EMPTY_WINDOW) != 0) == 1
    assert np.sum((prep.flags & E.HEALTH_PARTIAL_WINDOW) != 0) >= 3   # both NaN edges, gap
    y = np.asarray(prep.inputs.ys[0])[:, 0]
    np.testing.assert_allclose(y[np.isfinite(y)], 3.0)


def test_bad_logs_raise_one_line(model):
    t = np.arange(10) / 1000.0
    good = SensorLog(t, np.full(10, 9.0), np.full(10, 3.0), *(np.full(10, np.nan),) * 3)
    with pytest.raises(EndostateInputError, match="time must increase"):
        E.prepare_inputs(good._replace(t_s=t[::-1].copy()), E.model_params(model))
    bad_d = good.delta_mm.copy()
    bad_d[4] = np.nan
    with pytest.raises(EndostateInputError, match="row 5, column 'delta_mm'"):
        E.prepare_inputs(good._replace(delta_mm=bad_d), E.model_params(model))
    with pytest.raises(EndostateInputError, match="spindle"):
        E.model_params(model, spindle_rpm=-1.0)
    with pytest.raises(EndostateInputError, match="shorter than two samples"):
        E.prepare_inputs(good, E.model_params(model, spindle_rpm=60000.0))


# ---------------------------------------------------------------------------
# Corrupted input: the filter keeps running, flags what it did, stays finite


def test_corrupted_log_keeps_running_flags_and_stays_finite(model):
    world, sim = _sim(4, 0.05)
    log = sim.log
    t = log.t_s.copy()
    t[900:] += 0.05                                   # 50 ms gap in time
    fc = log.fcell_n.copy()
    fc[300:420] = np.nan                              # NaN F_cell stretch (120 ms)
    cam_x = log.cam_x_mm.copy()
    fixes = np.flatnonzero(np.isfinite(cam_x))
    bad = int(fixes[np.searchsorted(fixes, 1200)])
    cam_x[bad] += 30.0                                # a fix 30 mm off
    bad_log = log._replace(t_s=t, fcell_n=fc, cam_x_mm=cam_x)
    # full_cov: the program test_outputs_consistent_and_smoother_tightens runs (a 1,750-sample
    # log, smoothed)
    est = E.filter_arrays(bad_log, model, smooth=True, full_cov=True)
    counts = est.health_counts()
    for name in ("time_gap", "fcell_missing", "empty_window", "gate_rejected"):
        assert counts.get(name, 0) > 0, (name, counts)
    assert est.camera_status[bad] == U.SENSOR_GATED
    assert counts["fcell_missing"] == 120
    assert est.windows_empty >= 8
    for m in (est.filtered, est.smoothed):
        assert np.all(np.isfinite(m.mean)) and np.all(np.isfinite(m.sd)) and np.all(m.sd > 0)
    assert np.isfinite(est.log_likelihood)
    assert not np.any(est.health & (U.HEALTH_PREDICT_FAILED | U.HEALTH_UPDATE_FAILED))
    # the force stays near the truth across the NaN stretch (smoothed, 3 sd)
    err = est.smoothed.mean[:, 0] - sim.truth.force_n
    assert np.all(np.abs(err[300:420]) < 3 * est.smoothed.sd[300:420, 0] + 0.02)


# ---------------------------------------------------------------------------
# Cross-check against filterpy 2.0


def _filterpy_run(prep: E.PreparedLog, params, steps: int):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
    from scipy.stats import chi2

    ss = E.state_space(params)
    n = ss.init_mean.shape[0]
    sp = ss.sigma_params
    points = MerweScaledSigmaPoints(n, float(sp.alpha), float(sp.beta), float(sp.kappa),
                                    sqrt_method=lambda P: np.linalg.cholesky(P).T)
    jf = jax.jit(lambda x, u, dt: E.process_f(x, u, dt, params))
    jQ = jax.jit(lambda x, u, dt: E.process_Q(x, u, dt, params))
    jh = [jax.jit(lambda x, u, m=m: m.h(x, u, params)) for m in ss.measurements]
    jR = [jax.jit(lambda x, u, m=m: m.R(x, u, params)) for m in ss.measurements]
    gate = chi2.ppf(float(params.filter.camera_gate_prob), 3)
    kf = UnscentedKalmanFilter(n, 1, dt=0.001, hx=None, fx=None, points=points)
    kf.x, kf.P = np.asarray(ss.init_mean).copy(), np.asarray(ss.init_cov).copy()
    dt = np.asarray(prep.inputs.dt)
    u_all = jax.tree_util.tree_map(np.asarray, prep.inputs.u)
    ys = [np.asarray(y) for y in prep.inputs.ys]
    masks = [np.asarray(m) for m in prep.inputs.masks]
    fm, fP, ll = np.zeros((steps, n)), np.zeros((steps, n, n)), np.zeros(steps)
    gated = []
    for k in range(steps):
        u = E.StepInputs(*(float(a[k]) for a in u_all))
        kf.Q = np.asarray(jQ(kf.x, u, dt[k]))
        kf.predict(dt=dt[k], fx=lambda x, dt, u=u: np.asarray(jf(x, u, dt)))
        first = True
        for s in range(2):
            obs = masks[s][k] & np.isfinite(ys[s][k])
            if not obs.any():
                continue
            if not first:   # regenerate sigma points from the previous update's posterior
                kf.sigmas_f = points.sigma_points(kf.x, kf.P)
            R = np.asarray(jR[s](kf.x, u))
            x0, P0 = kf.x.copy(), kf.P.copy()
            kf.update(ys[s][k][obs], R=R[np.ix_(obs, obs)],
                      hx=lambda x, s=s, obs=obs, u=u: np.asarray(jh[s](x, u))[obs])
            if s == 1 and kf.y @ kf.SI @ kf.y > gate:        # the camera's innovation gate
                kf.x, kf.P = x0, P0
                gated.append(k)
            else:
                ll[k] += kf.log_likelihood
            first = False
        fm[k], fP[k] = kf.x, kf.P
    return fm, fP, ll, gated


def _rel_close(a, b, P, rtol):
    sd = np.sqrt(np.abs(np.diagonal(P, axis1=-2, axis2=-1)))
    err_m = np.max(np.abs(a[0] - b[0]) / (np.abs(b[0]) + sd))
    scale = sd[..., :, None] * sd[..., None, :]
    err_P = np.max(np.abs(a[1] - b[1]) / scale)
    assert err_m <= rtol and err_P <= rtol, (err_m, err_P)


@pytest.mark.parametrize("camera", [False, True])
def test_cross_check_filterpy_1200_steps(model, camera):
    world, sim = _sim(5, 0.04)
    log = sim.log
    steps = 1200
    if not camera:
        log = log._replace(cam_x_mm=log.cam_x_mm * np.nan, cam_y_mm=log.cam_y_mm * np.nan,
                           cam_theta_deg=log.cam_theta_deg * np.nan)
    else:
        cam_y = log.cam_y_mm.copy()
        fixes = np.flatnonzero(np.isfinite(cam_y))
        cam_y[fixes[20]] += 30.0                                   # one the gate must refuse
        log = log._replace(cam_y_mm=cam_y)
    params = E.model_params(model)
    prep = E.prepare_inputs(log, params)
    ss = E.state_space(params)
    out = U.ukf_filter(ss.process, ss.measurements, ss.init_mean, ss.init_cov, prep.inputs,
                       params, ss.sigma_params)
    fm, fP, ll, gated = _filterpy_run(prep, params, steps)
    ours = (np.asarray(out.filtered_means)[:steps], np.asarray(out.filtered_covs)[:steps])
    _rel_close(ours, (fm, fP), fP, 1e-6)
    np.testing.assert_allclose(np.asarray(out.log_likelihoods)[:steps], ll, rtol=1e-6, atol=1e-6)
    status = np.asarray(out.sensor_status)[:steps]
    assert np.all(np.asarray(out.health)[:steps] & ~U.HEALTH_GATE_REJECTED == 0)
    assert sorted(np.flatnonzero(status[:, 1] == U.SENSOR_GATED).tolist()) == gated
    if camera:
        assert len(gated) >= 1 and int(np.sum(status[:, 1] == U.SENSOR_USED)) >= 25
    assert int(np.sum(status[:, 0] == U.SENSOR_USED)) >= 90      # load-cell windows


# ---------------------------------------------------------------------------
# Batches, smoother, outputs


def test_batchings_equal_single_logs(model):
    sims = [_sim(s, 0.02)[1] for s in (6, 7)]
    logs = [s.log for s in sims]
    # the smoothed outputs alone, with covariances: the singles run the program of
    # test_filter_file_ukf_default_with_netcdf
    opts = dict(smooth=True, full_cov=True, filtered_outputs=False)
    singles = [E.filter_arrays(log, model, **opts) for log in logs]
    for batching in E.BATCHINGS:
        batch = E.filter_batch(logs, model, batching=batching, **opts)
        for a, b in zip(singles, batch):
            assert b.filtered is None
            np.testing.assert_allclose(b.smoothed.mean, a.smoothed.mean, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(b.smoothed.sd, a.smoothed.sd, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(b.smoothed.cov, a.smoothed.cov, rtol=1e-9, atol=1e-12)
            assert b.fixes_used == a.fixes_used and b.log_likelihood == pytest.approx(a.log_likelihood)
    with pytest.raises(EndostateInputError, match="whole number >= 1"):
        E.filter_batch(logs, model, workers=0)
    with pytest.raises(EndostateInputError, match="equal length"):
        E.filter_batch([logs[0], logs[1]._replace(**{k: getattr(logs[1], k)[:-5] for k in
                                                      logs[1]._fields})], model)


def test_outputs_consistent_and_smoother_tightens(model):
    world, sim = _sim(8, 0.05)
    est = E.filter_arrays(sim.log, model, smooth=True, full_cov=True)
    names = E.output_names(model.endoscope.n_links)
    i = names.index("tip_theta_deg")
    for m in (est.filtered, est.smoothed):
        # q sums to the tip angle; sd equals sqrt(diag(cov)); state sd likewise
        np.testing.assert_allclose(np.rad2deg(m.mean[:, 5:].sum(1)), m.mean[:, i], atol=1e-9)
        np.testing.assert_allclose(m.sd, np.sqrt(np.diagonal(m.cov, axis1=1, axis2=2)), rtol=1e-9)
        np.testing.assert_allclose(m.state_sd, np.sqrt(np.diagonal(m.state_cov, axis1=1, axis2=2)))
        assert np.all(np.linalg.eigvalsh(m.cov[::50, :5, :5]) > 0)
    # smoothing does not inflate the state's variances (RTS: P^s <= P^f)
    vf = np.diagonal(est.filtered.state_cov, axis1=1, axis2=2)
    vs = np.diagonal(est.smoothed.state_cov, axis1=1, axis2=2)
    assert np.all(vs <= vf * (1 + 1e-6) + 1e-18)
    # a stride of 7 and only the smoothed outputs asked (one program for both
    # options: each compile is about 10 s): the same smoothed numbers at every 7th
    # sample, no filtered ones (the core's filtered rows at a stride: test_ukf)
    only = E.filter_arrays(sim.log, model, smooth=True, full_cov=True, output_stride=7,
                           filtered_outputs=False)
    assert only.filtered is None
    assert np.array_equal(only.output_index, np.arange(0, sim.log.n_samples, 7))
    for a, b in zip(only.smoothed, est.smoothed):
        np.testing.assert_allclose(a, b[::7], rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------
# run.py: the "ukf" method, tables, NetCDF


def test_filter_file_ukf_default_with_netcdf(model, tmp_path):
    import xarray as xr

    from endostate.estimate.run import METHODS, filter_file, filter_log, output_columns

    assert METHODS[0] == "ukf"
    world, sim = _sim(9, 0.02)
    path = write_log(sim.log, tmp_path / "run.csv")
    nc = tmp_path / "cov.nc"
    res = filter_file(path, smooth=True, netcdf_path=nc, spindle_rpm=5000.0)
    s = res.summary
    for key in ("method", "samples", "fixes_used", "fixes_rejected", "loglik", "seconds", "out",
                "netcdf"):
        assert key in s, key
    assert s["method"] == "ukf" and s["smoothed"] and s["samples"] == sim.log.n_samples
    assert list(res.table.columns) == output_columns(model.endoscope.n_links)
    assert res.table.notna().all().all()
    out = (tmp_path / "run_filtered.csv")
    assert out.is_file()
    ds = xr.open_dataset(nc, engine="h5netcdf")
    n = model.endoscope.n_links
    assert ds["cov"].shape == (sim.log.n_samples, 5 + n, 5 + n)
    assert ds["state_cov"].shape == (sim.log.n_samples, 8 + n, 8 + n)
    np.testing.assert_allclose(np.sqrt(ds["cov"].values[:, 0, 0]), res.table["force_n_sd"], rtol=1e-9)
    assert ds.attrs["smoothed"] == 1
    ds.close()
    # filtered table differs from the smoothed one; the paper's method still works
    filt = filter_log(sim.log, model)
    assert not filt.summary["smoothed"]
    assert not np.allclose(filt.table["force_n"], res.table["force_n"])
    paper = filter_log(sim.log, model, method="paper")
    assert paper.table["force_n_sd"].isna().all()
    with pytest.raises(EndostateInputError, match="no covariances"):
        filter_file(path, method="paper", netcdf_path=tmp_path / "x.nc")
    with pytest.raises(EndostateInputError, match="unknown method"):
        filter_log(sim.log, model, method="kalman")


def test_compile_filter_compiles_what_the_filter_then_runs(model, compile_log):
    """compile_filter (ahead of time, from the length alone) compiles the program a
    later filter_log of that length and those options runs: that call compiles
    nothing. (A length and stride no other test uses, so the first compile is
    this test's: the capture of compile messages is shown to work on it.)"""
    from endostate.estimate.run import compile_filter_log, filter_log

    log = _sim(6, 0.04)[1].log
    log = log._replace(**{k: getattr(log, k)[:701] for k in log._fields})

    assert compile_log(lambda: compile_filter_log(701, model, smooth=True, output_stride=7),
                       "estimate_core")[1]
    result, again = compile_log(lambda: filter_log(log, model, smooth=True, output_stride=7),
                                "estimate_core")
    assert not again
    assert len(result.table) == len(range(0, 701, 7))
    with pytest.raises(EndostateInputError, match="n_samples"):
        E.compile_filter(1, model)


def test_a_camera_noisier_than_its_model_file_is_flagged(model, tmp_path, capsys):
    # the mean camera NIS per element is about 1 when the stated sds hold (0.91-0.96 on
    # full-length world logs); a camera 1.5 times noisier reads about 1.8. On 3.5 s logs
    # (about 80 fixes) the mean of chi-square(3) / 3 scatters by sqrt(2 / 240) = 0.09,
    # so the warning's 1.3 lies about 4 such sds above the first and 5 below the second.
    from endostate.cli import main

    ok = WorldConfig(duration_scale=0.1)
    noisy = ok._replace(camera_pos_sd_mm=0.75, camera_angle_sd_deg=0.75)
    for name, cfg, lo, hi in (("ok", ok, 0.7, 1.2), ("noisy", noisy, 1.5, 2.4)):
        sim = simulate_run(7, draw_world(0, model, 1, cfg), 0, cfg)
        path = tmp_path / f"{name}.csv"
        write_log(sim.log, path)
        assert main(["filter", str(path), "--out", str(tmp_path / f"{name}_out.csv")]) == 0
        out, err = capsys.readouterr()
        nis = float(out.split("camera_nis_per_dof=")[1].split()[0])
        assert lo < nis < hi, (name, nis)
        assert ("WARNING: camera innovations are" in err) == (name == "noisy"), err


@pytest.mark.parametrize("hz", [1000.0 / 3.0, 500.0, 1000.0, 2000.0])
def test_knob_rate_noise_is_the_fits_step_noise(model, hz):
    # delta~'s step delta~_k - delta~_(k-1) is linear in the readings: row k of the map
    # is the difference of two rows of delta~'s own (columns: delta~ of a unit reading),
    # so white LVDT noise gives the rate an sd of lvdt_sd |row| / dt. The closed form
    # against that map at an interior step, to rounding (1e-12 relative).
    p = E.model_params(model)
    dt = 1.0 / hz
    m = E.knob_half_window(float(p.window_s), dt)
    n = 4 * m + 3
    M = np.array([E.smoothed_delta_mm(unit, m) for unit in np.eye(n)]).T
    step = M[2 * m + 1] - M[2 * m]
    np.testing.assert_allclose(E.knob_step_var_frac(m), np.sum(step ** 2), rtol=1e-12)
    exact = float(model.filter.lvdt_sd_mm) * np.linalg.norm(step) / dt
    np.testing.assert_allclose(float(E.knob_rate_noise_mm_per_s(dt, E.knob_step_var_frac(m), p)),
                               exact, rtol=1e-12)


def test_knob_rate_noise_uses_the_logs_fit_window_on_uneven_steps(model):
    # delta~ fits over samples, with m from the log's nominal step, so a step's noise is the
    # same wherever the clock jitters, and only its rate divides by that step's dt. On a
    # 1 kHz log with steps jittered +-20 %, the inputs carry that one variance at every
    # sample, and the rate noise Q uses is lvdt_sd sqrt(v) / dt_k (to rounding), where a
    # window recomputed from dt_k would be off by up to about a third.
    p = E.model_params(model)
    rng = np.random.default_rng(11)
    n = 3000
    t = np.cumsum(np.r_[0.0, 1e-3 * rng.uniform(0.8, 1.2, n - 1)])
    log = SensorLog(t_s=t, delta_mm=np.full(n, 5.0) + rng.normal(0, 0.01, n),
                    fcell_n=np.full(n, 1.0), cam_x_mm=np.full(n, np.nan),
                    cam_y_mm=np.full(n, np.nan), cam_theta_deg=np.full(n, np.nan))
    prep = E.prepare_inputs(log, p, "log")
    m = E.knob_half_window(float(p.window_s), float(np.median(np.diff(t))))
    v = np.asarray(prep.inputs.u.knob_step_var_frac)
    np.testing.assert_array_equal(v, np.full(n, E.knob_step_var_frac(m)))
    dt = np.asarray(prep.inputs.dt)[1:]
    got = np.asarray(E.knob_rate_noise_mm_per_s(jnp.asarray(dt), jnp.asarray(v[1:]), p))
    np.testing.assert_allclose(got, float(model.filter.lvdt_sd_mm) * np.sqrt(v[1:]) / dt,
                               rtol=1e-12)
    m_step = np.maximum(1, np.round(E.KNOB_WINDOW_PERIODS * float(p.window_s) / dt))
    assert np.ptp(m_step) >= 8                # what the per-step window would have used
    # the step's measured noise (the readings are noise about a constant) is the log's v
    step = np.asarray(prep.inputs.u.knob_step_mm)[2 * m + 1:-2 * m - 1]
    assert abs(np.var(step) / (float(model.filter.lvdt_sd_mm) ** 2 * v[0]) - 1.0) < 0.15


def test_knob_force_walks_while_the_knob_turns(model):
    # Q's beta entry is the walk's intensity^2 dt times r^2 / (r^2 + r_h^2): a fifth or
    # less at delta~'s rate noise with the knob locked (E[share] at r ~ N(0, s^2), r_h = 2
    # s, is 0.16), above 0.8 in a ramp of 2 mm/s. The same noise on a world log's
    # lock: its measured rate sd within 10 % of the closed form (3.5 s at 1 kHz: a few
    # thousand steps, correlated over the fit's 49 samples, so a relative sd of a few %).
    p = E.model_params(model)
    x = E.initial_belief(p)[0]
    dt = 1e-3
    q2 = float(model.filter.knob_force_walk_n_per_mm_sqrt_s) ** 2
    v = E.knob_step_var_frac(E.knob_half_window(float(p.window_s), dt))
    noise = float(E.knob_rate_noise_mm_per_s(dt, v, p))
    rates = np.array([0.0, noise, 2.0, 30.0])
    u = E.StepInputs(*(jnp.zeros(()) for _ in E.StepInputs._fields))._replace(
        knob_step_var_frac=jnp.asarray(v))
    got = np.array([float(E.process_Q(x, u._replace(knob_rate_mm_per_s=jnp.asarray(r)),
                                      jnp.asarray(dt), p)[E.I_BETA, E.I_BETA]) for r in rates])
    half = E.KNOB_WALK_HALF_RATE_SDS * noise
    np.testing.assert_allclose(got, q2 * dt * rates ** 2 / (rates ** 2 + half ** 2), rtol=1e-12)
    assert got[0] == 0.0 and got[1] < 0.25 * q2 * dt and got[2] > 0.8 * q2 * dt
    world, sim = _sim(5, 0.1)
    prep = E.prepare_inputs(sim.log, p, "log")
    t = sim.log.t_s
    lock = (t > sim.protocol.grind_start_s + 0.1) & (t < sim.protocol.grind_end_s - 0.1)
    measured = np.std(np.asarray(prep.inputs.u.knob_rate_mm_per_s)[lock])
    assert abs(measured / noise - 1.0) < 0.10, (measured, noise)


def test_release_after_a_lock_is_followed(model):
    # World 1007's short run (the CI accuracy study's run 7): the knob retracts 2.1 mm in
    # 70 ms after a 3 s lock. With beta free to walk through the lock it met the release
    # at 0.07 +- 0.63 N/mm, moved to -0.70 at the first window, the gate refused 8 windows
    # and the force reached 3.8 N against a true 0 (force walk 0.03). With the walk only
    # while the knob turns, beta keeps its ramp value and the release is followed: at
    # either force walk, within 0.15 N of the truth from 30 ms after the force reaches 0
    # to the log's end (the load cell's window sd is about 0.015 N; 0.15 N is ten of them
    # and a twentieth of the error it replaces).
    cfg = WorldConfig(duration_scale=0.1)
    world = draw_world(1007, model, 1, cfg)
    sim = simulate_run(np.random.default_rng(2007), world, 0, cfg)
    t, force = sim.log.t_s, sim.truth.force_n
    zero = np.flatnonzero((t > sim.protocol.grind_end_s) & (force <= 0.0))[0]
    after = t >= t[zero] + 0.03
    for walk in (0.04, 0.03):
        m = model._replace(filter=model.filter._replace(
            force_walk_rel_per_sqrt_s=jnp.asarray(walk)))
        est = E.filter_arrays(sim.log, m)
        err = np.asarray(est.filtered.mean[:, 0]) - force
        assert np.max(np.abs(err[after])) < 0.15, (walk, np.max(np.abs(err[after])))


def test_the_load_cells_curve_is_inverted_before_the_filter(model):
    # linearized_fcell inverts r = T + q T^2 (to rounding), is the identity at q = 0 (the
    # shipped file), and passes NaN through; a model file with q gives the filter the
    # inverted readings' window means (batch and stream alike take them from one function).
    T = np.linspace(-5.0, 40.0, 91)
    for q in (-0.002, 0.001):
        np.testing.assert_allclose(E.linearized_fcell(T + q * T ** 2, q), T, rtol=1e-12,
                                   atol=1e-12)
    r = np.array([1.0, np.nan, 3.0])
    np.testing.assert_array_equal(E.linearized_fcell(r, 0.0), r)
    assert np.isnan(E.linearized_fcell(r, -0.002)[1])
    _, sim = _sim(4, 0.05)
    q = -0.002
    curved = model._replace(filter=model.filter._replace(loadcell_quadratic_per_n=q))
    bent = sim.log._replace(fcell_n=sim.log.fcell_n + q * sim.log.fcell_n ** 2)
    a = E.prepare_inputs(sim.log, E.model_params(model), "log").inputs.ys[0]
    b = E.prepare_inputs(bent, E.model_params(curved), "log").inputs.ys[0]
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-12)
    # a reading beyond the curve's turning point (r > 25 N at q = -0.01) cannot be read:
    # refused, flagged and counted, as any implausible sample
    steep = model._replace(filter=model.filter._replace(loadcell_quadratic_per_n=-0.01))
    rows = [100, 400, 700]
    fc = sim.log.fcell_n.copy()
    fc[rows] = 30.0
    prep = E.prepare_inputs(sim.log._replace(fcell_n=fc), E.model_params(steep), "log")
    assert prep.fcell_refused == 3
    assert np.all(prep.flags[rows] & E.HEALTH_FCELL_REFUSED)
    # too many such readings stop the log with one line that names the turning point
    fc[:] = 30.0
    with pytest.raises(EndostateInputError, match="above the curve's turning point 25 N") as err:
        E.prepare_inputs(sim.log._replace(fcell_n=fc), E.model_params(steep), "log")
    assert "\n" not in str(err.value)


def test_the_load_cells_innovations_see_a_force_that_wanders_beyond_its_walk(model):
    # loadcell_nis, the mean NIS of the applied windows: a contact force that wanders on its
    # own (force_drift: 7.5 % over 8 s on top of the world's 3 % over 2 s) reads about twice
    # the no-mismatch world's (which sits near 0.6: the window noise the filter states is
    # conservative). On 3.5 s logs of five worlds, every drifting log reads above every
    # other (measured 1.13-1.42 against 0.57-0.77).
    def nis(scenario):
        cfg = with_mismatch(WorldConfig(duration_scale=0.1), scenario)
        # every sample's outputs: the program of test_outputs_take_the_bend_from_the_smoothed_lvdt
        return np.array([E.filter_arrays(simulate_run(7 + s, draw_world(s, model, 1, cfg), 0,
                                                      cfg).log, model).loadcell_nis
                         for s in range(5)])

    calm, drifting = nis("none"), nis("force_drift")
    assert np.all(np.isfinite(calm)) and calm.min() > 0.3
    assert drifting.min() > calm.max(), (calm, drifting)
