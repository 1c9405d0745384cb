"""The live monitor's status and scan pieces (issue 11, real-time factor): the
histogram's quantile search, the predictive's latents drawn once a run, the
forward-only softplus, the cached chatter bands, the donated advance."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endostate.calibrate.model import (HINGE_WIDTH_DEG, ModelConfig, ModelData,
                                       draw_from_posterior, hinge_mean_forward, predict_draws,
                                       predict_given_latents, predict_latents, softplus_forward)
from endostate.monitor import kernel as K
from endostate.monitor.prep import StreamPrep, concat_samples, slice_samples
from endostate.physics import removal as rm
from endostate.sim.world import WorldConfig, draw_world, simulate_run
from trust_support import posterior_dataset, write_posterior

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("monitor_status")

WORLD = WorldConfig(duration_scale=0.15)   # 5.25 s logs


def _reference_quantiles(hist, n_points):
    """The former implementation: a cumulative sum over every bin and searchsorted."""
    c = np.cumsum(hist)
    target = (np.arange(n_points) + 0.5) / n_points * c[-1]
    idx = np.clip(np.searchsorted(c, target, side="left"), 0, hist.shape[0] - 1)
    w = hist[idx]
    frac = np.where(w > 0, (target - (c[idx] - w)) / np.where(w > 0, w, 1.0), 0.5)
    return K.THETA_GRID_DEG[0] + (idx + frac) * K.THETA_BIN_DEG


@pytest.mark.parametrize("n_bins", [70000, 1000, 8])
def test_hist_quantiles_equal_a_cumulative_sum_search(n_bins):
    """Every quantile within 1e-9 deg of the cumulative-sum search (the same bin;
    the fraction within the bin moves by the additions' order only: relative
    1e-15 of the total weight, here 1e-13 deg at most), for histograms with
    runs of empty bins, one full bin, all weight in the first or last bin, none."""
    rng = np.random.default_rng(4)
    size = K.hist_size(n_bins)
    assert size >= n_bins and round(size ** (1 / 3)) ** 3 == size
    f = jax.jit(lambda h: K.hist_quantiles(h, 32))
    cases = []
    for _ in range(20):
        h = np.zeros(n_bins)
        lo = int(rng.integers(0, n_bins))
        w = int(rng.integers(1, n_bins - lo + 1))
        h[lo:lo + w] = rng.exponential(1.0, w) * (rng.random(w) < 0.6)
        cases.append(h)
    for k in (0, n_bins - 1):
        h = np.zeros(n_bins)
        h[k] = 0.01
        cases.append(h)
    cases.append(np.zeros(n_bins))
    for h in cases:
        ref = _reference_quantiles(h, 32)
        padded = np.concatenate([h, np.zeros(size - n_bins)])
        for arr in (h, padded):                  # as given, and as the state holds it
            got = np.asarray(f(arr))
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)


def test_hist_quantiles_from_kept_block_sums_equal_summed_ones():
    """The status reads the middle level from block sums the state adds up as
    the bins are (theta_coarse): the same quantiles within 1e-9 deg as the sums
    taken from the bins (the additions' order only), for weights added in many
    small scatters as the monitor adds them."""
    rng = np.random.default_rng(5)
    n = 70000
    b = round(K.hist_size(n) ** (1 / 3))
    f = jax.jit(lambda h, c: K.hist_quantiles(h, 32, c))
    g = jax.jit(lambda h: K.hist_quantiles(h, 32))
    for _ in range(5):
        h = jnp.zeros(K.hist_size(n))
        c = jnp.zeros(b * b)
        centre = rng.uniform(0, n)
        for _ in range(40):
            bins = np.clip(rng.normal(centre, rng.uniform(10, 5000), 32), 0, n - 1).astype(int)
            w = rng.exponential(1e-3, 32)
            h, c = h.at[bins].add(w), c.at[bins // b].add(w)
        np.testing.assert_allclose(np.asarray(f(h, c)), np.asarray(g(h)), rtol=0, atol=1e-9)


def test_sorted_quantiles_equal_jnp_quantile_bit_for_bit():
    """The status's quantiles of the mass draws (a sort on int64 keys) are
    jnp.quantile's bit for bit: signed zeros, tiny and huge values, ties, n = 1;
    NaN where a draw is NaN."""
    rng = np.random.default_rng(6)
    qs = (0.05, 0.5, 0.95)
    f = jax.jit(lambda x: K.sorted_quantiles(x, qs))
    g = jax.jit(lambda x: jnp.quantile(x, jnp.asarray(qs)))
    for n in (1, 2, 3, 10, 1000):
        for _ in range(20):
            x = rng.normal(0, 3, n) * rng.choice([1e-300, 1.0, 1e300], n)
            x[rng.random(n) < 0.1] = 0.0
            x[rng.random(n) < 0.05] = -0.0
            x[rng.random(n) < 0.1] = 1.5
            assert np.array_equal(np.asarray(f(x)), np.asarray(g(x)))
    x = rng.normal(size=100)
    x[7] = np.nan
    assert np.isnan(np.asarray(f(x))).all()


def test_softplus_forward_is_jax_softplus_bit_for_bit():
    """Element by element equal (NaN, infinities and the underflow ends
    included); fused into the hinge's mean, as the predictive computes it, the
    mean's additions may run in another order: within 1e-14 relative."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 40, 100000), rng.normal(0, 1, 100000),
                        [0.0, -0.0, np.inf, -np.inf, np.nan, 1e-300, -1e-300, 5e-324, 37.0,
                         -37.0, 709.0, -709.0, 746.0, -746.0, 1e308, -1e308]])
    a = np.asarray(jax.jit(jax.nn.softplus)(x))
    b = np.asarray(jax.jit(softplus_forward)(x))
    assert np.array_equal(a, b, equal_nan=True)
    # fused into the hinge's mean as the predictive computes it
    theta = rng.normal(95, 8, (1000, 1, 32))
    beta = rng.normal(92.5, 5, (1000, 1, 1))
    hinge = lambda sp: jax.jit(lambda t, c: jnp.mean(0.5 * sp((t - c) / 0.5), -1))  # noqa: E731
    np.testing.assert_allclose(hinge(softplus_forward)(theta, beta),
                               hinge(jax.nn.softplus)(theta, beta), rtol=1e-14, atol=0)


def test_hinge_mean_forward_equals_the_direct_mean():
    """hinge_mean_forward (the angles' exponentials once, a product's log) against
    mean_k w softplus((theta_k - offset) / w), over angles that sit together (a
    grind) or span the monitor's whole histogram (60-200 deg) and offsets from
    far below to far above them: within 1e-14 w absolute plus 1e-14 relative
    (the rounding of 32 factors 1 + e_k and of the sums; measured about 1e-15).
    NaN angles give NaN, as the direct form does."""
    rng = np.random.default_rng(3)
    w = HINGE_WIDTH_DEG
    thetas = [rng.normal(105, 0.5, 32), rng.normal(95, 8, 32), rng.uniform(60, 200, 32),
              np.full(32, 120.0)]
    offsets = np.concatenate([rng.uniform(40, 220, 400), [-300.0, 0.0, 60.0, 120.0, 200.0, 500.0]])
    theta = np.stack([np.sort(t) for t in thetas for _ in offsets])
    off = np.tile(offsets, len(thetas))
    fast = np.asarray(jax.jit(hinge_mean_forward)(theta, off))
    direct = np.asarray(jnp.mean(w * jax.nn.softplus((theta - off[:, None]) / w), -1))
    assert np.all(np.abs(fast - direct) <= 1e-14 * w + 1e-14 * np.abs(direct))
    bad = theta[:2].copy()
    bad[0, 5] = np.nan
    out = np.asarray(hinge_mean_forward(bad, off[:2]))
    assert np.isnan(out[0]) and np.isfinite(out[1])


@pytest.fixture(scope="module")
def draw_and_data():
    idata = posterior_dataset(chains=2, draws=300, seed=2)
    cfg = ModelConfig(**json.loads(idata.posterior.attrs["config"]))._replace(
        energy_uncertainty=True, band_uncertainty=True)
    rng = np.random.default_rng(1)
    r = 5
    data = ModelData(
        batch_index=jnp.asarray([0, 1, -1, -1, 0]), duration_s=jnp.asarray(rng.uniform(5, 30, r)),
        e_tot_j=jnp.asarray(rng.uniform(10, 80, r)),
        e_tot_force_sd_j=jnp.asarray(rng.uniform(0.1, 2, r)),
        e_tot_dtheta_j_per_deg=jnp.asarray(rng.uniform(0.1, 1, r)),
        theta_sd_deg=jnp.asarray(rng.uniform(0.1, 1, r)),
        theta_deg=jnp.asarray(rng.normal(92, 3, (r, 32))),
        band_powers_n2=jnp.asarray(rng.uniform(0, 1, (r, cfg.n_harmonics))),
        band_powers_se_n2=jnp.asarray(rng.uniform(0, 0.1, (r, cfg.n_harmonics))),
        mass_obs_mg=jnp.full(r, jnp.nan), reading_sd_mg=jnp.asarray(0.04))
    return draw_from_posterior(idata.posterior), data, cfg


@pytest.mark.parametrize("new_ids", [None, [0, 0, 0, 0, 0], [0, 0, 1, 2, 0]])
def test_predict_draws_is_its_latents_then_the_runs(draw_and_data, new_ids):
    """predict_draws = predict_latents then predict_given_latents, seen and
    unseen batches (shared or not), either softplus, with or without the first
    hinge by hinge_mean_forward: the masses, energies and
    run scatters within 1e-12 relative (the same key splits, but two
    programs instead of one: XLA fuses, and so rounds, a few operations
    differently, 1e-16 relative, which E_s = E_tot - E_t amplifies by E_tot / E_s)."""
    draw, data, cfg = draw_and_data
    key = jax.random.PRNGKey(7)
    ids = None if new_ids is None else jnp.asarray(new_ids)
    full = predict_draws(key, draw, data, cfg, new_batch_ids=ids)
    lat = jax.jit(predict_latents, static_argnums=3)(key, draw, data.batch_index, cfg, ids)
    for sp, hm in ((jax.nn.softplus, None), (softplus_forward, None),
                   (softplus_forward, hinge_mean_forward)):
        two = jax.jit(lambda d, x, la: predict_given_latents(d, x, cfg, la, softplus=sp,
                                                             hinge_mean=hm))(draw, data, lat)
        for a, b in zip(full, two):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=0)


@pytest.fixture(scope="module")
def stepped(model, tmp_path_factory):
    """A monitor state after a simulated log, stepped in rows of 100 samples."""
    world = draw_world(3, model, 2, WORLD)
    log = simulate_run(5, world, 0, WORLD).log
    idata = posterior_dataset(chains=2, draws=100)
    cfg = ModelConfig(**json.loads(idata.posterior.attrs["config"]))._replace(
        energy_uncertainty=True, band_uncertainty=True)
    idata.posterior.attrs["config"] = json.dumps(cfg._asdict())
    post = K.load_posterior(write_posterior(idata, tmp_path_factory.mktemp("ms") / "p.nc"),
                            model)
    from endostate.estimate import endoscope as E

    sp = StreamPrep(E.model_params(model))
    samples = concat_samples([sp.push(log.t_s, log.delta_mm, log.fcell_n, log.camera),
                              sp.finish()])
    s0 = K.monitor_init(model, post, 0.3, dt_s=sp.d, batch=None)
    return post, samples, s0


def _run(s, samples, donate, rows=100):
    s = K.monitor_advance(s, K.pad_chunk(slice_samples(samples, 0, 1), K.CHUNK_SAMPLES,
                                         K.block_lead(0)), donate=donate)
    lo = 1
    while lo < samples.n:
        hi = min(samples.n, lo + rows)
        s = K.monitor_advance(s, K.pad_chunk(slice_samples(samples, lo, hi), K.CHUNK_SAMPLES,
                                             K.block_lead(lo)), donate=donate)
        lo = hi
    return s


def test_status_equals_the_one_predictive_and_the_bands_their_spectrum(stepped):
    """At the end of a run (an unseen batch): the status's masses are those of
    predict_mass with the status key on the status's own features (the latents
    drawn once at init are the same draws) within 1e-13 relative (the forward
    softplus: its hinge mean summed in another order); the bands kept in the
    state are bands_from_psd of the spectrum sum then (1e-12)."""
    post, samples, s0 = stepped
    s = _run(s0, samples, donate=False)
    assert int(s.n_segments) >= 1
    s, st = K.monitor_status(s)
    assert bool(st.started)
    par = s.params
    mass = np.asarray(K.predict_mass_draws(par.rng_key, par.draw, st.features,
                                           s.config.model_config))
    q = np.quantile(mass, [0.05, 0.5, 0.95])
    assert float(st.mass_mean_mg) == pytest.approx(float(np.mean(mass)), rel=1e-13)
    np.testing.assert_allclose([float(st.mass_q05_mg), float(st.mass_q50_mg),
                                float(st.mass_q95_mg)], q, rtol=1e-13)
    assert float(st.p_reach) == float(np.mean(mass >= 0.3))
    fields = [st.t_s, st.mass_mean_mg, st.mass_q05_mg, st.mass_q50_mg, st.mass_q95_mg,
              st.p_reach, st.p_overshoot20, st.stop]
    assert np.array_equal(np.asarray(st.row), np.array([float(x) for x in fields]))
    L = s.config.nperseg
    freq = jnp.arange(L // 2 + 1) / float(par.dt_s) / L
    b = rm.bands_from_psd(freq, s.psd_sum / s.n_segments, s.n_segments, par.spindle_rpm,
                          par.band_halfwidth_hz, s.config.model_config.n_harmonics)
    for x, y in zip(b, s.bands):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=0)


def test_donated_advance_gives_the_same_state(stepped):
    """monitor_advance(donate=True) (the live Monitor's) = donate=False, every
    array of the state equal; the donated state's histogram is gone."""
    post, samples, s0 = stepped
    a = _run(s0, samples, donate=False)
    fresh = K.init_state(s0.config, s0.params)
    b = _run(fresh, samples, donate=True)
    for x, y in zip(jax.tree_util.tree_leaves(a._replace(params=None)),
                    jax.tree_util.tree_leaves(b._replace(params=None))):
        assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
    with pytest.raises(RuntimeError):
        np.asarray(fresh.theta_hist)
    # an empty chunk (all slots padded) changes nothing
    c = K.monitor_advance(a, K.pad_chunk(slice_samples(samples, 0, 0), K.CHUNK_SAMPLES))
    for x, y in zip(jax.tree_util.tree_leaves(a._replace(params=None)),
                    jax.tree_util.tree_leaves(c._replace(params=None))):
        assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


def test_packed_state_round_trip_and_fields(stepped):
    """The state's three arrays hold the carry exactly (pack then unpack: every
    leaf equal, dtypes kept), the carry's shapes are carry_spec's, and the
    fields read through the state are the carry's."""
    post, samples, s0 = stepped
    s = _run(s0, samples, donate=False)
    c = s.carry
    spec = K.carry_spec(s.config)
    for a, sp in zip(jax.tree_util.tree_leaves(c._replace(theta_hist=None)),
                     jax.tree_util.tree_leaves(spec)):
        assert a.shape == sp.shape and a.dtype == sp.dtype
    f, i, h = jax.jit(K.pack_carry, static_argnums=0)(s.config, c)
    assert np.array_equal(np.asarray(f), np.asarray(s.floats), equal_nan=True)
    assert np.array_equal(np.asarray(i), np.asarray(s.ints))
    assert int(s.k) == samples.n and s.mean.shape == (s.config.n_state,)
    assert np.array_equal(np.asarray(s.cov), np.asarray(c.cov))


def test_step_row_is_advance_then_status(stepped):
    """monitor_step_row (one compiled call, the live Monitor's) = monitor_advance
    then monitor_status: the same row and the same state, the stop rule's latch
    included, bit for bit, donated or not; every row of a run, the stop firing."""
    post, samples, s0 = stepped
    a = K.init_state(s0.config, s0.params._replace(target_mg=jnp.asarray(0.05)))
    b = K.init_state(a.config, a.params)
    lo, fired = 0, False
    while lo < samples.n:
        hi = min(samples.n, lo + (1 if lo == 0 else 100))
        ch = K.pad_chunk(slice_samples(samples, lo, hi), K.CHUNK_SAMPLES, K.block_lead(lo))
        a, st = K.monitor_status(K.monitor_advance(a, ch))
        b, row = K.monitor_step_row(b, ch, donate=lo % 200 == 1)
        assert np.array_equal(np.asarray(st.row), np.asarray(row), equal_nan=True)
        for x, y in zip(jax.tree_util.tree_leaves(a._replace(params=None)),
                        jax.tree_util.tree_leaves(b._replace(params=None))):
            assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        fired = fired or bool(st.stop)
        lo = hi
    assert fired and np.isfinite(float(b.stop_s))
