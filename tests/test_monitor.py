"""The live monitor (DESIGN 9, issue 11): streaming equals batch, chunk
invariance, the contact rule, bad input mid-stream, --follow, the planner."""

import json
import threading
import time

import numpy as np
import pandas as pd
import pytest
from hypothesis import example, given, settings, strategies as st

from endostate.calibrate.features import band_columns, run_features, theta_columns
from endostate.calibrate.model import ModelConfig
from endostate.calibrate.predict import predict_features, read_posterior
from endostate.errors import EndostateInputError
from endostate.estimate import endoscope as E
from endostate.estimate import run as est
from endostate.estimate import ukf as U
from endostate.io import write_log
from endostate.monitor.prep import StreamPrep, concat_samples
from endostate.monitor.run import MONITOR_COLUMNS, Monitor, load_posterior, monitor_log
from endostate.sim.world import WorldConfig, draw_world, simulate_run
from trust_support import posterior_dataset, write_posterior

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("monitor")

WORLD = WorldConfig(duration_scale=0.15)   # 5.25 s logs


@pytest.fixture(scope="module")
def sim(model):
    world = draw_world(3, model, 2, WORLD)
    return simulate_run(5, world, 0, WORLD)


@pytest.fixture(scope="module")
def files(sim, tmp_path_factory):
    top = tmp_path_factory.mktemp("monitor")
    idata = posterior_dataset(chains=2, draws=100)
    cfg = ModelConfig(**json.loads(idata.posterior.attrs["config"]))._replace(
        energy_uncertainty=True, band_uncertainty=True)
    idata.posterior.attrs["config"] = json.dumps(cfg._asdict())
    post = write_posterior(idata, top / "posterior.nc")
    log = write_log(sim.log, top / "log.csv")
    return top, post, log


def _feed(mon, log, sizes):
    rows, i, n = [], 0, log.t_s.shape[0]
    for k in sizes:
        if i >= n:
            break
        j = min(n, i + k)
        rows += mon.push(log.t_s[i:j], log.delta_mm[i:j], log.fcell_n[i:j], log.camera[i:j])
        i = j
    if i < n:
        rows += mon.push(log.t_s[i:], log.delta_mm[i:], log.fcell_n[i:], log.camera[i:])
    return rows + mon.finish()


@pytest.fixture(scope="module")
def whole(model, sim, files):
    """The monitor over the log in one chunk (target 0.3 mg, seen batch b1)."""
    mon = Monitor(model, load_posterior(files[1], model), 0.3, batch="b1")
    rows = _feed(mon, sim.log, [sim.log.t_s.shape[0]])
    return mon, pd.DataFrame(rows)


# --- streaming preparation ---------------------------------------------------------

def _bad_log(log, gap_s: float = 0.0):
    """A NaN burst in the load cell, LVDT samples outside its travel and, if
    gap_s, the samples after row 2500 shifted later by gap_s (a time gap)."""
    fc = np.array(log.fcell_n)
    fc[1000:1030] = np.nan                 # a NaN burst
    d = np.array(log.delta_mm)
    d[1500:1505] = 500.0                   # LVDT outside its travel: bridged
    t = np.array(log.t_s)
    t[2500:] += gap_s
    return log._replace(t_s=t, fcell_n=fc, delta_mm=d)


@pytest.mark.parametrize("gap_s, curve_per_n", [(0.0, 0.0), (3.0, -0.002)])
@settings(max_examples=15)
@given(sizes=st.lists(st.integers(1, 400), min_size=1, max_size=60))
@example(sizes=[100] * 30)        # the gap inside one placement of 100 samples
def test_stream_prep_equals_prepare_inputs(model, sim, gap_s, curve_per_n, sizes):
    """Every sample's filter inputs equal the batch preparation's (1e-12: the
    window sums are added in another order), for any chunking, with a time
    gap of 3 s (250 spindle periods: the window rows then either span it or
    take only the windows touched, by the chunk size: chunks of 100 do
    the latter) in the log too, and there with a curved load cell's model file
    (its readings inverted before the windows)."""
    log = _bad_log(sim.log, gap_s)
    model = model._replace(filter=model.filter._replace(loadcell_quadratic_per_n=curve_per_n))
    params = E.model_params(model)
    batch = E.prepare_inputs(log, params)
    sp = StreamPrep(params)
    parts, i, n = [], 0, log.t_s.shape[0]
    for k in sizes + [n]:
        if i >= n:
            break
        j = min(n, i + k)
        parts.append(sp.push(log.t_s[i:j], log.delta_mm[i:j], log.fcell_n[i:j], log.camera[i:j]))
        i = j
    parts.append(sp.finish())
    out = concat_samples(parts)
    assert out.n == n
    u = batch.inputs.u
    for a, b in [(out.dt_s, batch.inputs.dt), (out.delta_mm, u.delta_mm),
                 (out.knob_step_mm, u.knob_step_mm), (out.win_delta_mm, u.win_delta_mm),
                 (out.win_lag_mm, u.win_lag_mm), (out.win_inv_neff, u.win_inv_neff),
                 (out.win_coverage, u.win_coverage), (out.y_loadcell, batch.inputs.ys[0][:, 0]),
                 (out.smooth_delta_mm, u.smooth_delta_mm), (out.smooth_var_frac, u.smooth_var_frac),
                 (out.knob_step_var_frac, u.knob_step_var_frac), (out.camera, batch.inputs.ys[1])]:
        np.testing.assert_allclose(a, np.asarray(b), rtol=0, atol=1e-12)
    # the knob's rate is its step over dt (1 ms): the step's 1e-12 becomes 1e-9 mm/s
    np.testing.assert_allclose(out.knob_rate_mm_per_s, np.asarray(u.knob_rate_mm_per_s),
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out.flags, batch.flags)
    assert sp.t.shape[0] < 200          # the buffer stays bounded


# --- streaming equals batch --------------------------------------------------------

@pytest.mark.slow
def test_final_state_and_quantities_equal_batch_filter_and_offline_prediction(
        model, sim, files, whole):
    """Final UKF state = the batch filter's last (1e-9); run features over
    [grind start, last stride sample] = run_features on the batch filter's table
    (1e-9 relative: summation order); the K angle quantiles within 0.01 deg (the
    histogram, THETA_BIN_DEG); removed-mass summaries = predict_features with
    the same seed within 1e-4 relative (what the angle quantiles move)."""
    mon, rows = whole
    s, status = mon.state, mon.last_status
    params = E.model_params(model)
    prep = E.prepare_inputs(sim.log, params)
    m0, P0 = E.initial_belief(params)
    out = U.ukf_filter(E.PROCESS, E.state_space(params).measurements, m0, P0, prep.inputs,
                       params, E.sigma_point_params(params), store_predicted=False)
    np.testing.assert_allclose(np.asarray(s.mean), np.asarray(out.filtered_means[-1]),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.cov), np.asarray(out.filtered_covs[-1]),
                               rtol=1e-9, atol=1e-14)
    table = est.filter_log(sim.log, model, method="ukf", smooth=False,
                           output_stride=est.CAMPAIGN_STRIDE).table
    start, end = float(s.grind_start_s), float(status.t_s)
    run = {"grind_start_s": start, "grind_end_s": end,
           "spindle_rpm": float(model.removal.spindle_rpm),
           "tool_diameter_mm": float(model.removal.tool_diameter_mm)}
    f = run_features(sim.log, table, run, model)
    fd = status.features
    for k in ("duration_s", "e_tot_j", "e_tot_force_sd_j", "e_tot_dtheta_j_per_deg",
              "theta_sd_deg"):
        assert float(getattr(fd, k)[0]) == pytest.approx(f[k], rel=1e-9), k
    bands, ses = band_columns(model.removal.n_harmonics)
    np.testing.assert_allclose(np.asarray(fd.band_powers_n2[0]), [f[c] for c in bands], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(fd.band_powers_se_n2[0]), [f[c] for c in ses],
                               rtol=1e-9)
    q = np.array([f[c] for c in theta_columns()])
    assert np.max(np.abs(np.asarray(fd.theta_deg[0]) - q)) < 0.01
    idata, attrs = read_posterior(files[1], model.fingerprint, model.removal.n_harmonics)
    feat = pd.DataFrame([dict(f, run_id="r", batch="b1")])
    tab = predict_features(feat, idata, attrs, float(model.removal.scale_resolution_g), seed=0)
    last = rows.iloc[-1]
    for c in ("mass_mean_mg", "mass_q05_mg", "mass_q50_mg", "mass_q95_mg"):
        assert last[c] == pytest.approx(float(tab[c].iloc[0]), rel=1e-4), c


@settings(max_examples=4)
@given(st.lists(st.integers(1, 900), min_size=1, max_size=30))
def test_results_do_not_depend_on_the_chunking(model, sim, files, whole, sizes):
    mon0, rows0 = whole
    mon = Monitor(model, mon0.posterior, 0.3, batch="b1")
    rows = pd.DataFrame(_feed(mon, sim.log, sizes))
    assert list(rows.columns) == list(MONITOR_COLUMNS)
    np.testing.assert_allclose(rows.to_numpy(float), rows0.to_numpy(float), rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(mon.state.mean), np.asarray(mon0.state.mean),
                               rtol=1e-9, atol=1e-12)
    assert mon.stop_s == mon0.stop_s


def test_rows_grid_stop_rule_and_contact(sim, whole):
    """Rows every 0.1 s; stop is 0 until the first row with p_reach >= 0.9,
    1 from then on; the contact is detected after the force passes 0.3 N and
    within 0.1 s of the end of the knob ramp."""
    mon, rows = whole
    np.testing.assert_allclose(np.diff(rows["t_s"].to_numpy())[:-1], 0.1, atol=1e-9)
    first = int(np.argmax(rows["p_reach"].to_numpy() >= 0.9))
    assert rows["p_reach"].iloc[first] >= 0.9 and rows["stop"].iloc[:first].eq(0).all()
    assert rows["stop"].iloc[first:].eq(1).all()
    assert mon.stop_s == pytest.approx(rows["t_s"].iloc[first])
    start = float(mon.state.grind_start_s)
    t_force = sim.truth.t_s[np.argmax(sim.truth.force_n >= 0.3)]
    assert t_force <= start <= sim.protocol.grind_start_s + 0.1
    # no row reports a mass before the window holds a whole spectrum segment
    assert rows.loc[rows["t_s"] < start + 1.0, "mass_mean_mg"].isna().all()
    assert (rows["mass_q05_mg"].dropna() <= rows["mass_q95_mg"].dropna()).all()


def test_given_grind_start_is_used(model, sim, whole):
    mon0, _ = whole
    mon = Monitor(model, mon0.posterior, 0.3, batch="b1", grind_start_s=1.0)
    rows = pd.DataFrame(_feed(mon, sim.log, [5000]))
    assert float(mon.state.grind_start_s) == 1.0
    assert rows["mass_mean_mg"].iloc[-1] < mon0.last_status.mass_mean_mg


# --- bad input mid-stream ----------------------------------------------------------

def test_nan_burst_is_missing_data_and_keeps_earlier_rows(model, sim, whole):
    mon0, rows0 = whole
    bad = _bad_log(sim.log)
    d = np.array(bad.delta_mm)
    d[2000:2010] = np.nan                  # a NaN burst in the LVDT too: bridged
    bad = bad._replace(delta_mm=d)
    mon = Monitor(model, mon0.posterior, 0.3, batch="b1")
    rows = pd.DataFrame(_feed(mon, bad, [700] * 10))
    assert len(rows) == len(rows0)
    early = rows0["t_s"] < 0.9             # before the first bad sample (t = 1.0 s)
    np.testing.assert_allclose(rows.loc[early].to_numpy(float), rows0.loc[early].to_numpy(float),
                               rtol=1e-12, atol=0)
    assert np.all(np.isfinite(np.asarray(mon.state.mean)))
    assert np.isfinite(rows["mass_mean_mg"].iloc[-1])
    assert int(mon.state.segments_skipped) >= 1      # the burst's spectrum segments


def test_time_backwards_in_a_chunk_is_refused_with_state_kept(model, sim, whole):
    mon0, rows0 = whole
    log = sim.log
    mon = Monitor(model, mon0.posterior, 0.3, batch="b1")
    rows = mon.push(log.t_s[:2000], log.delta_mm[:2000], log.fcell_n[:2000], log.camera[:2000])
    k = int(mon.state.k)
    t = np.array(log.t_s[2000:2100])
    t[50] = t[10]                          # time goes backwards inside the chunk
    with pytest.raises(EndostateInputError, match="time must increase") as err:
        mon.push(t, log.delta_mm[2000:2100], log.fcell_n[2000:2100], log.camera[2000:2100])
    assert "\n" not in str(err.value)
    assert int(mon.state.k) == k           # nothing of the bad chunk went in
    rows += mon.push(log.t_s[2000:], log.delta_mm[2000:], log.fcell_n[2000:], log.camera[2000:])
    rows += mon.finish()
    np.testing.assert_allclose(pd.DataFrame(rows).to_numpy(float), rows0.to_numpy(float),
                               rtol=1e-9, atol=1e-12)


def _csv_lines(path):
    text = path.read_text()
    return text.splitlines(keepends=True)


def test_cli_replay_skips_text_and_backward_rows_with_one_line_each(files, whole, capsys,
                                                                    tmp_path):
    from endostate.cli import main

    top, post, log = files
    lines = _csv_lines(log)
    bad = lines[:1500] + ["this is, not a, number,,,\n", "garbage\n"] + lines[1500:2500] \
        + [lines[100]] + lines[2500:]
    path = tmp_path / "bad.csv"
    path.write_text("".join(bad))
    out = tmp_path / "rows.csv"
    rc = main(["monitor", str(path), "--posterior", str(post), "--target-mg", "0.3",
               "--batch", "b1", "--out", str(out), "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0
    skipped = [x for x in cap.err.splitlines() if "row skipped" in x]
    assert len(skipped) == 3
    assert any("expected a number" in x for x in skipped)
    assert any("time must increase" in x for x in skipped)
    assert "stop at" in cap.out
    rows = pd.read_csv(out)
    _, rows0 = whole
    assert len(rows) == len(rows0)
    early = rows0["t_s"] < 1.45
    np.testing.assert_allclose(rows.loc[early].to_numpy(float), rows0.loc[early].to_numpy(float),
                               rtol=1e-5, atol=1e-9)  # the CSV keeps 6 digits


def test_cli_bad_posterior_is_one_line(files, capsys, tmp_path):
    from endostate.cli import main

    top, post, log = files
    rc = main(["monitor", str(log), "--posterior", str(tmp_path / "none.nc"),
               "--target-mg", "1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "posterior file not found" in err


def _append_slowly(src_lines, path, pieces, pause_s, tail_without_newline=None):
    with open(path, "w") as fh:
        fh.write(src_lines[0])
        fh.flush()
        body = src_lines[1:]
        step = max(1, len(body) // pieces)
        for i in range(0, len(body), step):
            fh.write("".join(body[i:i + step]))
            fh.flush()
            time.sleep(pause_s)
        if tail_without_newline:
            fh.write(tail_without_newline)
            fh.flush()


def test_follow_a_file_another_thread_appends(files, whole, tmp_path):
    """--follow reads the lines a writer thread appends and stops at the stop
    rule; its rows equal the replay's up to the stop."""
    top, post, log = files
    _, rows0 = whole
    path = tmp_path / "live.csv"
    lines = _csv_lines(log)
    path.write_text(lines[0])
    writer = threading.Thread(target=_append_slowly, args=(lines, path, 20, 0.05))
    writer.start()
    out = tmp_path / "live.monitor.csv"
    try:
        res = monitor_log(path, post, 0.3, batch="b1", follow=True, out=out, idle_timeout_s=5.0)
    finally:
        writer.join()
    assert res.ended == "stop"
    rows = pd.read_csv(out)
    assert rows["stop"].iloc[-1] == 1
    n = len(rows)
    np.testing.assert_allclose(rows.to_numpy(float)[: n - 1], rows0.to_numpy(float)[: n - 1],
                               rtol=1e-5, atol=1e-9)
    assert res.stop_s == pytest.approx(float(rows0.loc[rows0["stop"] == 1, "t_s"].iloc[0]))


def test_follow_truncated_last_line_and_idle_timeout(files, whole, tmp_path, capsys):
    top, post, log = files
    _, rows0 = whole
    lines = _csv_lines(log)[:3001]                   # 3 s of samples, then a cut line
    path = tmp_path / "cut.csv"
    path.write_text(lines[0])
    writer = threading.Thread(target=_append_slowly,
                              args=(lines, path, 5, 0.05, "3.0005,9.1"))
    writer.start()
    out = tmp_path / "cut.monitor.csv"
    try:
        res = monitor_log(path, post, 100.0, batch="b1", follow=True, out=out,
                          idle_timeout_s=1.5)
    finally:
        writer.join()
    err = capsys.readouterr().err
    assert res.ended == "idle timeout"
    assert "incomplete last line" in err and len(err.strip().splitlines()) == 1
    rows = pd.read_csv(out)
    assert list(rows.columns) == list(MONITOR_COLUMNS) and rows.notna()["t_s"].all()
    assert rows["t_s"].iloc[-1] == pytest.approx(3.0, abs=0.011)
    early = rows0["t_s"] < 2.9             # (another target: the masses only)
    mass = list(MONITOR_COLUMNS[:5])
    np.testing.assert_allclose(rows.loc[early, mass].to_numpy(float),
                               rows0.loc[early, mass].to_numpy(float), rtol=1e-5, atol=1e-9)


# --- the report section ------------------------------------------------------------

def test_report_page_of_a_monitored_run(files, whole, sim, capsys, tmp_path):
    from endostate.cli import main
    from endostate.report.monitor_section import monitor_section
    from endostate.report.page import render_section

    top, post, log = files
    rc = main(["monitor", str(log), "--posterior", str(post), "--target-mg", "0.3", "--batch",
               "b1", "--out", str(tmp_path / "rows.csv"), "--report", str(tmp_path / "page"),
               "--quiet"])
    assert rc == 0
    page = (tmp_path / "page" / "index.html").read_text()
    mon, rows = whole
    assert f"stop at {mon.stop_s:.3f} s" in page and "data:image/png;base64," in page
    g0, g1 = sim.protocol.grind_start_s, sim.protocol.grind_end_s
    t = rows["t_s"].to_numpy()
    truth = pd.DataFrame({"t_s": t, "mass_true_mg": sim.mass_true_mg
                          * np.clip((t - g0) / (g1 - g0), 0, 1)})   # (held setting: linear)
    section = monitor_section(rows, 0.3, 0.9, mon.stop_s, float(mon.state.grind_start_s),
                              "batch <b1>", truth=truth, run_id="<script>x</script>")
    html = render_section(section)
    assert "<script>" not in html and "&lt;b1&gt;" in html and "true removal" in html
    assert f"stop at {mon.stop_s:.3f} s" in html
    assert section.data["figure"].png[:8] == b"\x89PNG\r\n\x1a\n"
    assert section.title.endswith("<script>x</script>")   # the title is escaped by the page


# --- the planner -----------------------------------------------------------------------

def test_plan_time_interval_risk_and_coupon(files, capsys, tmp_path):
    from endostate.cli import main
    from endostate.monitor.plan import plan_grind

    top, post, log = files
    res = plan_grind(post, 5.0, bend_deg=120.0, force_n=2.0, n_coupons=50)
    s = res.setting
    assert s["time_q05_s"] < s["time_q50_s"] < s["time_q95_s"]
    assert s["stop_s"] > s["time_q50_s"]          # a 0.9 stop comes after the median time
    assert 0.0 <= s["p_overshoot20"] <= 1.0
    ok = res.grid.dropna(subset=["stop_s"])
    assert res.best["p_overshoot20"] == ok["p_overshoot20"].min()
    c = res.coupon                                 # no --batch: a new batch
    assert c is not None and 0.0 < c["shrink"] < 1.0 and c["width_with_s"] < c["width_without_s"]
    seen = plan_grind(post, 5.0, bend_deg=120.0, force_n=2.0, batch="b1")
    assert seen.coupon is None
    rc = main(["plan", "--posterior", str(post), "--target-mg", "5", "--bend-deg", "120",
               "--force-n", "2", "--plot", str(tmp_path / "p.png"), "--table",
               str(tmp_path / "p.csv")])
    out = capsys.readouterr().out
    assert rc == 0 and "grinding time" in out and "test coupon" in out
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    assert len(pd.read_csv(tmp_path / "p.csv")) == len(res.grid)


# --- the status's draws: thinned, with a stated Monte-Carlo error -----------------------

def test_status_draws_thinned_evenly_with_stated_monte_carlo_error(whole):
    """The status takes STATUS_DRAWS = 1000 posterior draws, evenly spaced
    (index floor(i S / n)). Against all 4,000 draws (the same features, the one
    predictive, fresh latents on each side, so the two estimates are
    independent given the features): P(M >= target) at a target where it is
    about 0.9, and the shares of the thinned draws below the full 5/50/95 %
    quantiles, each within 4 sd of a binomial with n = 1000 and 4000
    (sd sqrt(p (1 - p) (1/1000 + 1/4000)): 0.011 at p = 0.9, 0.016 at 0.5):
    a false failure has probability about 6e-5 per check (normal
    approximation). The draws of posterior_dataset are independent, so the
    binomial is exact for them; MCMC draws, thinned, are nearly so."""
    import jax

    from endostate.monitor import kernel as K

    idata = posterior_dataset(chains=4, draws=1000, seed=3)
    cfg = ModelConfig(**json.loads(idata.posterior.attrs["config"]))._replace(
        energy_uncertainty=True, band_uncertainty=True)
    idata.posterior.attrs["config"] = json.dumps(cfg._asdict())
    from endostate.calibrate.model import draw_from_posterior

    full = draw_from_posterior(idata.posterior)
    thin = K.thin_draws(full, K.STATUS_DRAWS)
    assert thin.sigma_run.shape[0] == K.STATUS_DRAWS == 1000
    idx = np.floor(np.arange(1000) * 4000 / 1000).astype(int)
    np.testing.assert_array_equal(np.asarray(thin.log_kappa_batch),
                                  np.asarray(full.log_kappa_batch)[idx])
    assert K.thin_draws(thin, 4000) is thin           # fewer draws than asked: all of them
    data = whole[0].last_status.features
    m_full = np.asarray(K.predict_mass_draws(jax.random.PRNGKey(11), full, data, cfg))
    m_thin = np.asarray(K.predict_mass_draws(jax.random.PRNGKey(12), thin, data, cfg))
    target = float(np.quantile(m_full, 0.1))
    p_full, p_thin = np.mean(m_full >= target), np.mean(m_thin >= target)

    def bound(p):
        return 4.0 * np.sqrt(p * (1 - p) * (1 / 1000 + 1 / 4000))

    assert abs(p_thin - p_full) <= bound(0.9), (p_thin, p_full)
    for q in (0.05, 0.5, 0.95):
        share = np.mean(m_thin <= np.quantile(m_full, q))
        assert abs(share - q) <= bound(q), (q, share)


def test_coupon_weights_leave_out_draws_that_remove_nothing():
    """A coupon's importance weights: the lognormal likelihood of its mass per draw
    (largest 1); a draw whose expected mass is 0 (the transmission loss eats its
    energy) gets weight 0, not NaN; all zero when no draw removes anything."""
    from endostate.monitor.plan import coupon_weights

    expected = np.array([2.0, 0.0, 4.0, 2.0])
    sigma = np.array([0.2, 0.2, 0.2, 0.4])
    w = coupon_weights(2.0, expected, sigma)
    assert np.all(np.isfinite(w)) and w[1] == 0.0 and w.max() == 1.0
    mu = np.log(expected[[0, 2, 3]]) - 0.5 * sigma[[0, 2, 3]] ** 2
    ref = np.exp(-0.5 * ((np.log(2.0) - mu) / sigma[[0, 2, 3]]) ** 2) / sigma[[0, 2, 3]]
    np.testing.assert_allclose(w[[0, 2, 3]], ref / ref.max(), rtol=1e-12)
    np.testing.assert_array_equal(coupon_weights(2.0, np.zeros(3), np.full(3, 0.2)), 0.0)


@pytest.mark.parametrize("camera", [False, True])
def test_monitor_takes_a_calibrated_scopes_prior(model, sim, files, whole, tmp_path, camera):
    """A model file with a [scope] (a calibrated scope's (c, d) prior; camera: with
    the bench camera's calibration k, the state 4 longer): the monitor's final state
    is the batch filter's with that file (1e-9), not the shipped file's."""
    import tomllib

    from endostate.estimate.sensors import PoseCalibration, scope_model_text
    from endostate.params import (SCOPE_CAMERA_SCHEMA, SCOPE_SCHEMA, ScopePrior,
                                  default_model_path, load_model)
    _, P0 = E.initial_belief(E.model_params(model))
    n = model.endoscope.n_links
    cov = 0.25 * np.asarray(P0)[E.N_EXTRA:, E.N_EXTRA:]
    mean = np.concatenate([np.full(n, 0.05), [0.2, -0.1]])
    if camera:     # offset (0.3, -0.2) mm, 0.2 deg, +0.3 % scale, sds (0.1, 0.1, 0.2, 0.002)
        mean = np.concatenate([mean, [0.3, -0.2, 0.2, 0.003]])
        m = n + E.N_POSE
        cov = np.block([[cov, np.zeros((m, E.N_CAMERA))],
                        [np.zeros((E.N_CAMERA, m)), np.diag([0.1, 0.1, 0.2, 0.002]) ** 2]])
    pose = PoseCalibration(ScopePrior(mean, cov), "", (1.0,), (0.02,), 500,
                           camera_chi2=100.0, camera=camera)
    path = tmp_path / "scoped.toml"
    path.write_text(scope_model_text(default_model_path().read_text(), pose, "test"))
    assert set(tomllib.loads(path.read_text())["scope"]) == set(SCOPE_SCHEMA) | (
        set(SCOPE_CAMERA_SCHEMA) if camera else set())
    scoped = load_model(path)
    idata = posterior_dataset(chains=2, draws=100)
    cfg = ModelConfig(**json.loads(idata.posterior.attrs["config"]))._replace(
        energy_uncertainty=True, band_uncertainty=True)
    idata.posterior.attrs.update(config=json.dumps(cfg._asdict()),
                                 model_fingerprint=scoped.fingerprint)
    post = write_posterior(idata, tmp_path / "posterior.nc")
    mon = Monitor(scoped, load_posterior(post, scoped), 0.3, batch="b1")
    _feed(mon, sim.log, [sim.log.t_s.shape[0]])
    params = E.model_params(scoped)
    m0, P0 = E.initial_belief(params)
    np.testing.assert_allclose(np.asarray(m0[E.N_EXTRA:]), mean, rtol=0, atol=1e-12)
    assert np.asarray(mon.state.mean).shape == (E.N_EXTRA + mean.shape[0],)
    out = U.ukf_filter(E.PROCESS, E.state_space(params).measurements, m0, P0,
                       E.prepare_inputs(sim.log, params).inputs, params,
                       E.sigma_point_params(params), store_predicted=False)
    np.testing.assert_allclose(np.asarray(mon.state.mean), np.asarray(out.filtered_means[-1]),
                               rtol=1e-9, atol=1e-12)
    shipped = np.asarray(whole[0].state.mean)
    assert not np.allclose(np.asarray(mon.state.mean)[:shipped.shape[0]], shipped,
                           rtol=0, atol=1e-6)
