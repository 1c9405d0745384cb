"""The synthetic world (DESIGN 6) and the campaign it writes (DESIGN 7).

Statistical checks use fixed seeds (so they are deterministic) and bounds at a
stated nominal level: a test that failed at random would do so with the
probability given, had the seeds not been fixed. Noise sds are checked with
the two-sided 99.9 % chi-square interval of the sample variance about the
known truth (n degrees of freedom: the residual mean is known to be zero);
rates with the two-sided 99.9 % binomial interval.
"""

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from endostate import io
from endostate.errors import EndostateInputError
from endostate.physics import kinematics as kin
from endostate.physics import removal as rm
from endostate.sim import world as world_module
from endostate.sim.world import (MISMATCHES, RemovalTruth, WorldConfig, batch_assignment,
                             chatter_share, draw_endoscope, draw_removal_truth, draw_world,
                             mismatch_names, simulate_campaign, simulate_run, with_mismatch)

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("world")

LEVEL = 1e-3  # two-sided miss probability of every statistical bound below
FULL = WorldConfig()
SHORT = WorldConfig(duration_scale=0.1)  # 3.5 s logs, 3 s of grinding


def chi2_sd_bounds(n: int, sd: float) -> tuple[float, float]:
    """Two-sided (1 - LEVEL) interval of the root-mean-square of n N(0, sd^2) draws."""
    lo, hi = stats.chi2.ppf([LEVEL / 2, 1 - LEVEL / 2], n)
    return sd * np.sqrt(lo / n), sd * np.sqrt(hi / n)


def binom_bounds(n: int, p: float) -> tuple[int, int]:
    """Two-sided (1 - LEVEL) interval of a Binomial(n, p) count."""
    lo, hi = stats.binom.ppf([LEVEL / 2, 1 - LEVEL / 2], n, p)
    return int(lo), int(hi)


@pytest.fixture(scope="module")
def world(model):
    return draw_world(11, model, 3, FULL)


@pytest.fixture(scope="module")
def long_runs(world):
    """Three full-length (35 s, 1 kHz) runs: 105,000 samples, about 3,150 camera frames."""
    return [simulate_run(np.random.default_rng(100 + i), world, i, FULL) for i in range(3)]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory, model):
    out = tmp_path_factory.mktemp("camp") / "c"
    summary = simulate_campaign(out, n_runs=4, n_batches=2, seed=3, model_path=model,
                                config=SHORT, progress=False)
    return out, summary


# --- determinism ---------------------------------------------------------------

def test_run_is_deterministic_by_seed(world):
    a = simulate_run(7, world, 0, SHORT)
    b = simulate_run(7, world, 0, SHORT)
    c = simulate_run(8, world, 0, SHORT)
    for field in a.log._fields:
        np.testing.assert_array_equal(getattr(a.log, field), getattr(b.log, field))
    np.testing.assert_array_equal(a.truth.q_rad, b.truth.q_rad)
    assert a.mass_true_mg == b.mass_true_mg and a.mass_after_g == b.mass_after_g
    assert not np.allclose(a.log.fcell_n, c.log.fcell_n)
    assert a.protocol.bend_deg != c.protocol.bend_deg


def test_campaign_is_deterministic_by_seed(campaign, tmp_path, model):
    """The same seed gives the same files, byte for byte, whatever the number of
    threads (the fixture: one a CPU, up to the 4 runs; here 1 and 3)."""
    out, _ = campaign
    again = tmp_path / "again"
    simulate_campaign(again, n_runs=4, n_batches=2, seed=3, model_path=model, config=SHORT,
                      progress=False, threads=1)
    three = tmp_path / "three"
    simulate_campaign(three, n_runs=4, n_batches=2, seed=3, model_path=model, config=SHORT,
                      progress=False, threads=3)
    for rel in ("runs.csv", "logs/r02.parquet", "truth/r03.parquet", "truth/runs_truth.csv"):
        assert (out / rel).read_bytes() == (three / rel).read_bytes(), rel
    for rel in ("runs.csv", "logs/r01.parquet", "logs/r04.parquet", "truth/r02.parquet",
                "truth/runs_truth.csv", "truth/removal_params.json"):
        assert (out / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = tmp_path / "other"
    simulate_campaign(other, n_runs=4, n_batches=2, seed=4, model_path=model, config=SHORT,
                      progress=False)
    assert (out / "runs.csv").read_bytes() != (other / "runs.csv").read_bytes()
    assert (out / "logs/r01.parquet").read_bytes() != (other / "logs/r01.parquet").read_bytes()


# --- noise levels and rates measured from the output ------------------------------

def test_lvdt_noise_level(long_runs):
    # delta minus the true R theta + b, theta = sum of the true joints.
    res = np.concatenate([r.log.delta_mm - (5.77 * r.truth.q_rad.sum(axis=1) + r.truth.slack_mm)
                          for r in long_runs])
    lo, hi = chi2_sd_bounds(res.size, FULL.lvdt_sd_mm)
    assert lo < np.sqrt(np.mean(res ** 2)) < hi
    assert abs(res.mean()) < 4 * FULL.lvdt_sd_mm / np.sqrt(res.size)  # 4-sigma: unbiased


def test_loadcell_noise_level(long_runs, world):
    e = world.endoscope
    res = []
    for r in long_runs:
        tr = r.truth
        signal = (float(e.intrinsic_slope_n_per_mm) * tr.delta_mm + float(e.intrinsic_offset_n)
                  + float(e.force_gain) * tr.force_n + tr.chatter_n)
        res.append(r.log.fcell_n - signal)
    res = np.concatenate(res)
    lo, hi = chi2_sd_bounds(res.size, FULL.loadcell_sd_n)
    assert lo < np.sqrt(np.mean(res ** 2)) < hi


def test_camera_rates_and_noise(long_runs):
    frames = present = gross = 0
    inlier_res = []
    for r in long_runs:
        tr = r.truth
        frames += int(tr.camera_frame.sum())
        fix = r.log.has_camera
        assert not np.any(fix & ~tr.camera_frame)  # fixes only on camera frames
        present += int(fix.sum())
        true = np.column_stack([tr.tip[fix, 0], tr.tip[fix, 1], np.rad2deg(tr.tip[fix, 2])])
        err = r.log.camera[fix] - true
        # A gross outlier is 5-20 mm off; an inlier's position error is beyond
        # 4 mm with probability exp(-32) (Rayleigh, sd 0.5 mm): the split is exact.
        far = np.hypot(err[:, 0], err[:, 1]) > 4.0
        np.testing.assert_array_equal(far, tr.camera_outlier[fix])
        assert np.all(np.hypot(err[far, 0], err[far, 1]) > 5.0 - 2.5)
        assert np.all(np.hypot(err[far, 0], err[far, 1]) < 20.0 + 2.5)
        gross += int(far.sum())
        inlier_res.append(err[~far])
    # frames at 30 Hz over 35 s
    assert abs(frames - len(long_runs) * 35.0 * FULL.camera_rate_hz) <= len(long_runs) * 2
    lo, hi = binom_bounds(frames, 1 - FULL.camera_missing_prob)
    assert lo <= present <= hi, (present, frames)
    lo, hi = binom_bounds(present, FULL.camera_outlier_prob)
    assert lo <= gross <= hi, (gross, present)
    inl = np.concatenate(inlier_res)
    for col, sd in ((0, FULL.camera_pos_sd_mm), (1, FULL.camera_pos_sd_mm),
                    (2, FULL.camera_angle_sd_deg)):
        lo, hi = chi2_sd_bounds(inl.shape[0], sd)
        assert lo < np.sqrt(np.mean(inl[:, col] ** 2)) < hi, col


def test_slack_walk_level(long_runs, world):
    # b - b0 - creep * int(tension) is the random walk: increments N(0, walk^2 dt).
    e = world.endoscope
    inc = []
    for r in long_runs:
        tr, p = r.truth, r.protocol
        tension = (float(e.intrinsic_slope_n_per_mm) * tr.delta_mm + float(e.intrinsic_offset_n)
                   + float(e.force_gain) * tr.force_n)
        integral = np.concatenate([[0.0], np.cumsum(0.5 * (tension[1:] + tension[:-1])
                                                    * np.diff(tr.t_s))])
        walk = tr.slack_mm - p.initial_slack_mm - p.creep_mm_per_n_s * integral
        assert walk[0] == 0.0
        inc.append(np.diff(walk))
    inc = np.concatenate(inc)
    lo, hi = chi2_sd_bounds(inc.size, FULL.slack_walk_mm_per_sqrt_s * np.sqrt(1e-3))
    assert lo < np.sqrt(np.mean(inc ** 2)) < hi


def test_force_wander_is_slow_and_a_few_percent(long_runs):
    # Relative wander of the grinding force around its preset: an OU process,
    # sd 3 %, correlation time 2 s. A 30 s window holds only ~8 correlation
    # times, so the sample sd is loose: pooled over 3 runs it lies within a
    # factor 2 of 3 % (the chi-square(~24) 99.9 % interval is about 0.55-1.5).
    rel, lag1s = [], []
    for r in long_runs:
        w = (r.truth.t_s >= r.protocol.grind_start_s) & (r.truth.t_s <= r.protocol.grind_end_s)
        x = r.truth.force_n[w] / r.protocol.force_n - 1.0
        rel.append(x)
        lag1s.append(np.corrcoef(x[:-1000], x[1000:])[0, 1])
    sd = np.sqrt(np.mean(np.concatenate(rel) ** 2))
    assert FULL.force_wander_frac / 2 < sd < FULL.force_wander_frac * 2
    assert np.mean(lag1s) > 0.3  # exp(-1/2) = 0.61 at 1 s: slow, seconds


def test_chatter_band_powers_match_the_spectrum(long_runs):
    # The analytic truth (time-mean of A_h^2/2) against a Welch estimate of
    # the noise-free chatter signal: agree within 2 % (force wander moves the
    # amplitude by a few per cent; the Welch mean uses whole segments only: a
    # noise-free check agrees to about 0.3 %, so 2 % leaves room).
    for r in long_runs:
        tr, p = r.truth, r.protocol
        bands = rm.chatter_band_powers(tr.t_s, tr.chatter_n, p.grind_start_s, p.grind_end_s,
                                       FULL.spindle_rpm, 5.0, 1000, 3)
        np.testing.assert_allclose(np.asarray(bands.band_powers_n2), r.band_power_n2, rtol=0.02)
        assert abs(float(bands.fundamental_hz) - p.spindle_rpm / 60) < 0.05
        assert abs(p.spindle_rpm / FULL.spindle_rpm - 1) <= FULL.spindle_tolerance_frac


def test_chatter_amplitudes_follow_force_and_bend(long_runs):
    for r in long_runs:
        tr, p = r.truth, r.protocol
        w = (tr.t_s >= p.grind_start_s) & (tr.t_s <= p.grind_end_s)
        np.testing.assert_allclose(tr.amplitude_n[w, 0],
                                   p.chatter_fundamental_n_per_n * tr.force_n[w], rtol=1e-12)
        assert np.all(tr.amplitude_n[~w] == 0) and np.all(tr.chatter_n[~w] == 0)
        assert 0.1 <= p.chatter_fundamental_n_per_n <= 0.3
        # higher harmonics up to about the fundamental's size
        assert np.all(tr.amplitude_n[w, 1:] <= tr.amplitude_n[w, :1] * 1.0 + 1e-15)
    th = np.deg2rad(np.array([95.0, 120.0, 150.0]))
    s_bend = chatter_share(1.0, th, 5.0, np.pi / 2, np.deg2rad(150), 0.05)
    s_force = chatter_share(np.array([0.5, 2.0, 5.0]), th[0], 5.0, np.pi / 2, np.deg2rad(150), 0.05)
    assert np.all(np.diff(s_bend) < 0) and np.all(np.diff(s_force) < 0)


# --- the truth is consistent -------------------------------------------------------

def test_truth_is_consistent(long_runs, world):
    r_ring, link = float(world.endoscope.ring_radius_mm), float(world.endoscope.link_length_mm)
    for r in long_runs:
        tr, p = r.truth, r.protocol
        np.testing.assert_allclose(tr.q_rad.sum(axis=1), (tr.delta_mm - tr.slack_mm) / r_ring,
                                   atol=1e-12)
        np.testing.assert_allclose(tr.tip, np.asarray(kin.tip_pose(tr.q_rad, link)), atol=1e-10)
        assert r.max_residual_rad < 1e-10  # self-consistent arms converged
        assert np.all(tr.force_n >= 0) and np.all(tr.force_n <= 5.0)
        assert tr.force_n[0] == 0 and tr.force_n[-1] == 0  # starts and ends free
        assert 0.5 <= p.force_n <= 5.0 and 95 <= p.bend_deg <= 150
        # the commanded bend (knob) stays in 90-150 deg; the true bend sags by
        # the cable's stretch since the start
        cmd_deg = np.rad2deg((tr.delta_mm - p.initial_slack_mm) / r_ring)
        assert cmd_deg.min() >= 90 - 1e-9 and cmd_deg.max() <= p.bend_deg + 1e-9
        sag_deg = np.rad2deg((tr.slack_mm - p.initial_slack_mm) / r_ring)
        np.testing.assert_allclose(np.rad2deg(tr.theta_rad), cmd_deg - sag_deg, atol=1e-9)
        assert np.rad2deg(tr.theta_rad).min() > 85 and np.rad2deg(tr.theta_rad).max() <= 150
        assert tr.theta_rad[0] == pytest.approx(np.pi / 2, abs=1e-12)
        # slack growth over a default run: creep of 2e-4..1e-3 mm/(N s) on
        # ~150-600 N s of tension (DESIGN 6: 0.05-0.4 mm over a run)
        growth = tr.slack_mm[-1] - tr.slack_mm[0]
        assert 0.03 < growth < 0.65
        # protocol: ramp 1-2 s, about 30 s of grinding, log 35 s at 1 kHz
        assert 1.0 - 1e-9 <= p.grind_start_s - p.ramp_start_s <= 2.0 + 1e-9
        assert 29.5 - 1e-9 <= p.grind_end_s - p.grind_start_s <= 30.5 + 1e-9
        assert p.release_end_s < tr.t_s[-1] and tr.t_s.size == 35000
        np.testing.assert_allclose(np.diff(tr.t_s), 1e-3)


def test_removal_truth_is_consistent(long_runs, world):
    rem = world.removal
    for i, r in enumerate(long_runs):
        assert r.kappa_mg_per_j == rem.kappa_batch_mg_per_j[i]
        e_s = max(r.e_tot_j - r.e_t_j, 0.0) * (1 - r.p_cell)
        assert r.e_s_j == pytest.approx(e_s, rel=1e-12)
        assert r.p_cell == pytest.approx(float(rm.chatter_fraction(r.band_power_n2,
                                                                   rem.chatter_lambda)))
        assert r.mass_true_mg == pytest.approx(
            r.kappa_mg_per_j * e_s * np.exp(rem.sigma_run * r.protocol.run_scatter_z), rel=1e-12)
        assert 74 <= r.mass_before_g <= 76
        for m in (r.mass_before_g, r.mass_after_g):  # read to 0.1 mg
            assert abs(m * 1e4 - round(m * 1e4)) < 1e-6
        # two roundings of 0.05 mg at most each
        assert abs((r.mass_before_g - r.mass_after_g) * 1e3 - r.mass_true_mg) <= 0.1 + 1e-9
        assert r.e_tot_j > 0 and 0 <= r.p_cell < 1


def test_removal_truth_draws_lie_in_the_design_ranges():
    for seed in range(200):
        t = draw_removal_truth(np.random.default_rng(seed), 3)
        assert 0.05 <= t.kappa_pop_mg_per_j <= 0.5
        assert 0.02 <= t.log_kappa_batch_sd <= 0.2
        assert t.kappa_batch_mg_per_j.shape == (3,)
        assert t.chatter_lambda[0] == 1.0 and 0.5 <= t.chatter_lambda[1] <= 2
        assert 5 <= t.chatter_lambda[2] <= 30
        assert 0.005 <= t.transmission_alpha_w[0] <= 0.04 and t.transmission_alpha_w[1] == 0
        assert 85 <= t.transmission_beta_deg[0] <= 100
        assert 0.05 <= t.sigma_run <= 0.2


def test_world_endoscope_mismatch_is_within_design_ranges(model):
    nominal = model.endoscope
    k0 = float(nominal.stiffness_nmm_per_rad[0])
    means = []
    for seed in range(100):
        e = draw_endoscope(np.random.default_rng(seed), nominal)
        k = np.asarray(e.stiffness_nmm_per_rad) / k0
        assert np.all((k > 0.85 * 0.9 - 1e-12) & (k < 1.15 * 1.1 + 1e-12))
        means.append(k.mean())
        for name in ("intrinsic_slope_n_per_mm", "intrinsic_offset_n", "force_gain"):
            assert abs(float(getattr(e, name)) / float(getattr(nominal, name)) - 1) <= 0.05
        assert np.ptp(k) > 0  # stiffness varies along the section
    assert max(means) > 1.10 and min(means) < 0.90  # the mean is off by up to 15 %


def test_batch_assignment_is_contiguous_and_even():
    np.testing.assert_array_equal(batch_assignment(7, 3), [0, 0, 0, 1, 1, 2, 2])
    assert np.bincount(batch_assignment(27, 3)).tolist() == [9, 9, 9]


# --- the campaign folder --------------------------------------------------------------

def test_campaign_reads_back(campaign, model):
    out, summary = campaign
    camp = io.read_campaign(out)
    assert tuple(pd.read_csv(out / "runs.csv").columns) == io.RUNS_COLUMNS
    assert list(camp.runs["run_id"]) == ["r01", "r02", "r03", "r04"]
    assert list(camp.runs["batch"]) == ["b1", "b1", "b2", "b2"]
    assert list(camp.runs["log"]) == [f"logs/r0{i}.parquet" for i in range(1, 5)]
    assert (camp.runs["spindle_rpm"] == 5000).all() and (camp.runs["tool_diameter_mm"] == 3).all()
    assert (camp.runs["mass_after_g"] < camp.runs["mass_before_g"]).all()
    assert summary.runs == 4 and summary.batches == 2 and summary.seed == 3
    truth = pd.read_csv(out / "truth" / "runs_truth.csv")
    assert list(truth["run_id"]) == list(camp.runs["run_id"])
    diff_mg = (camp.runs["mass_before_g"] - camp.runs["mass_after_g"]).to_numpy() * 1e3
    np.testing.assert_allclose(diff_mg, truth["mass_true_mg"], atol=0.1 + 1e-9)
    for col in ("e_tot_j", "e_t_j", "e_s_j", "p_cell", "band_power_1_n2"):
        assert col in truth.columns
    params = json.loads((out / "truth" / "removal_params.json").read_text())
    assert set(params["kappa_batch_mg_per_j"]) == {"b1", "b2"}
    assert params["chatter_lambda"][0] == 1.0
    n = model.endoscope.n_links
    expect = (["t_s"] + [f"q{i + 1}_rad" for i in range(n)]
              + ["force_n", "slack_mm", "tip_x_mm", "tip_y_mm", "tip_theta_deg"])
    link = float(model.endoscope.link_length_mm)
    for run_id in camp.runs["run_id"]:
        log = io.read_log(camp.log_path(run_id))
        assert log.n_samples == SHORT.n_samples and log.has_camera.sum() > 0
        tt = pd.read_parquet(out / "truth" / f"{run_id}.parquet")
        assert list(tt.columns) == expect
        np.testing.assert_array_equal(tt["t_s"], log.t_s)
        q = tt[[f"q{i + 1}_rad" for i in range(n)]].to_numpy()
        tip = np.asarray(kin.tip_pose(q, link))
        np.testing.assert_allclose(tt[["tip_x_mm", "tip_y_mm"]].to_numpy(), tip[:, :2], atol=1e-10)
        np.testing.assert_allclose(tt["tip_theta_deg"], np.rad2deg(tip[:, 2]), atol=1e-10)
        # the grinding window lies inside the log
        row = camp.runs.loc[camp.runs["run_id"] == run_id].iloc[0]
        assert 0 < row["grind_start_s"] < row["grind_end_s"] < log.t_s[-1]


def test_no_camera_and_csv_logs(campaign, tmp_path, model):
    out, _ = campaign
    nocam = tmp_path / "nocam"
    simulate_campaign(nocam, n_runs=2, n_batches=1, seed=3, model_path=model, camera=False,
                      config=SHORT, log_format="csv", progress=False)
    camp = io.read_campaign(nocam)
    assert list(camp.runs["log"]) == ["logs/r01.csv", "logs/r02.csv"]
    header = (nocam / "logs" / "r01.csv").read_text().splitlines()[0]
    assert header == "t_s,delta_mm,fcell_n"
    log = io.read_log(nocam / "logs" / "r01.csv")
    assert not log.has_camera.any()
    # the same seed gives the same sensor data with or without the camera
    ref = io.read_log(out / "logs" / "r01.parquet")
    np.testing.assert_allclose(log.delta_mm, ref.delta_mm, atol=1e-9)
    np.testing.assert_allclose(log.fcell_n, ref.fcell_n, atol=1e-9)


def test_outdir_rules_and_bad_arguments(campaign, tmp_path, model):
    out, _ = campaign
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(EndostateInputError, match="not a campaign"):
        simulate_campaign(stranger, n_runs=1, n_batches=1, model_path=model, config=SHORT,
                          progress=False)
    assert [p.name for p in stranger.iterdir()] == ["notes.txt"]
    with pytest.raises(EndostateInputError, match="--batches"):
        simulate_campaign(tmp_path / "x", n_runs=2, n_batches=3, model_path=model, config=SHORT,
                          progress=False)
    with pytest.raises(EndostateInputError, match="--threads"):
        simulate_campaign(tmp_path / "x", n_runs=2, n_batches=1, model_path=model,
                          config=SHORT, threads=0, progress=False)
    with pytest.raises(EndostateInputError, match="--runs"):
        simulate_campaign(tmp_path / "x", n_runs=0, model_path=model, config=SHORT,
                          progress=False)
    fixed = draw_removal_truth(np.random.default_rng(0), 2)
    with pytest.raises(EndostateInputError, match="removal_truth"):
        simulate_campaign(tmp_path / "x", n_runs=3, n_batches=3, removal_truth=fixed,
                          model_path=model, config=SHORT, progress=False)
    with pytest.raises(EndostateInputError, match="does not fit"):
        simulate_campaign(tmp_path / "x", n_runs=1, n_batches=1, model_path=model,
                          config=SHORT._replace(log_duration_s=20.0), progress=False)
    assert not (tmp_path / "x").exists()


def test_overwrites_a_campaign_with_fixed_removal_truth(tmp_path, model):
    out = tmp_path / "c"
    simulate_campaign(out, n_runs=2, n_batches=1, seed=1, model_path=model, config=SHORT,
                      progress=False)
    fixed = RemovalTruth(kappa_pop_mg_per_j=0.1, log_kappa_batch_sd=0.1,
                         kappa_batch_mg_per_j=np.array([0.12]),
                         chatter_lambda=np.array([1.0, 0.9, 20.0]),
                         transmission_alpha_w=np.array([0.01, 0.0]),
                         transmission_beta_deg=np.array([90.0, 90.0]), sigma_run=0.1)
    simulate_campaign(out, n_runs=2, n_batches=1, seed=1, model_path=model, config=SHORT,
                      removal_truth=fixed, progress=False)
    params = json.loads((out / "truth" / "removal_params.json").read_text())
    assert params["kappa_batch_mg_per_j"] == {"b1": 0.12}
    assert params["transmission_alpha_w"] == [0.01, 0.0]


# --- mismatch scenarios (DESIGN 6 last bullet) --------------------------------------

def _mis_run(model, names, seed=21, config=SHORT):
    cfg = with_mismatch(config, names)
    w = draw_world(seed, model, 1, cfg)
    sim = simulate_run(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2, 0))),
                       w, 0, cfg)
    return w, sim, cfg


@pytest.fixture(scope="module")
def clean_short(model):
    return _mis_run(model, "none")


def test_mismatch_is_off_by_default_and_names_are_checked(model):
    assert mismatch_names(FULL) == () and draw_world(11, model, 3, FULL).mismatch is None
    assert with_mismatch(FULL, "none") == FULL and with_mismatch(FULL, []) == FULL
    assert mismatch_names(with_mismatch(FULL, "all")) == tuple(MISMATCHES)
    assert mismatch_names(with_mismatch(FULL, "force_drift, camera_latency")) == (
        "force_drift", "camera_latency")
    with pytest.raises(EndostateInputError, match="unknown scenario 'frict'"):
        with_mismatch(FULL, "frict")


def test_camera_mismatch_shifts_no_other_draw(model, clean_short):
    # camera-only scenarios: the LVDT, the load cell, every truth array and the
    # camera's noise/frames are the same draws as in the clean world
    _, a, _ = clean_short
    _, b, _ = _mis_run(model, "camera_calibration,camera_latency")
    for name in ("t_s", "delta_mm", "fcell_n"):
        np.testing.assert_array_equal(getattr(a.log, name), getattr(b.log, name))
    np.testing.assert_array_equal(a.truth.tip, b.truth.tip)
    np.testing.assert_array_equal(a.truth.camera_frame, b.truth.camera_frame)
    np.testing.assert_array_equal(np.isfinite(a.log.cam_x_mm), np.isfinite(b.log.cam_x_mm))
    assert a.mass_true_mg == b.mass_true_mg
    assert not np.allclose(np.nan_to_num(a.log.cam_x_mm), np.nan_to_num(b.log.cam_x_mm))


def test_stiffness_profile_is_graded_base_to_tip(model):
    clean = draw_world(5, model, 1, FULL).endoscope.stiffness_nmm_per_rad
    w = draw_world(5, model, 1, with_mismatch(FULL, "stiffness_profile"))
    prof = np.asarray(w.endoscope.stiffness_nmm_per_rad) / np.asarray(clean)
    np.testing.assert_allclose(prof, w.mismatch.stiffness_profile, rtol=1e-12)
    np.testing.assert_allclose(np.diff(prof), np.diff(prof)[0], rtol=1e-9)   # linear
    assert np.all(np.diff(prof) < 0) and prof.mean() == pytest.approx(1.0)  # stiff base
    ratio = (prof[0] + 0.5 * (prof[0] - prof[1])) / (prof[-1] - 0.5 * (prof[0] - prof[1]))
    assert 1.5 <= ratio <= 2.0


def test_joint_friction_is_a_dead_band_with_memory(model, clean_short):
    w, sim, cfg = _mis_run(model, "joint_friction")
    _, clean, _ = clean_short
    tr, r_ring = sim.truth, float(w.endoscope.ring_radius_mm)
    # the locked cable still fixes the total bend; the tip is the chain's
    np.testing.assert_allclose(tr.q_rad.sum(axis=1), (tr.delta_mm - tr.slack_mm) / r_ring,
                               atol=1e-12)
    np.testing.assert_allclose(tr.tip, np.asarray(kin.tip_pose(tr.q_rad, 8.2)), atol=1e-10)
    # each joint within the dead band (plus the equal shift that restores the sum)
    # of the frictionless equilibrium, and visibly off it
    width = cfg.joint_deadband_nmm / np.asarray(w.endoscope.stiffness_nmm_per_rad)
    dev = np.abs(tr.q_rad - clean.truth.q_rad)
    assert np.all(dev <= 2 * width + 1e-12) and dev.max() > 0.5 * width.min()
    # hysteresis: back at the free bend with no force, the frictionless joints
    # are all theta/N again; with friction the shape keeps its path's memory
    assert np.ptp(clean.truth.q_rad[-1]) < 1e-12 and np.ptp(tr.q_rad[-1]) > 0.5 * width.min()


def test_camera_calibration_error_maps_the_fixes(model):
    w, sim, _ = _mis_run(model, "camera_calibration")
    m = w.mismatch
    assert m.camera_scale != 1 and m.camera_rotation_deg != 0 and np.all(m.camera_offset_mm != 0)
    ok = np.isfinite(sim.log.cam_x_mm) & ~sim.truth.camera_outlier
    seen = world_module._seen_by_camera(sim.truth.tip[ok], m)
    cam = np.column_stack([sim.log.cam_x_mm, sim.log.cam_y_mm, sim.log.cam_theta_deg])[ok]
    res, n = cam - seen, int(ok.sum())
    # the residual is the camera's own noise (0.5 mm, 0.5 deg): its mean is zero
    # within 3.3 standard errors (two-sided 99.9 %), the mapped error is not
    se = 0.5 / np.sqrt(n)
    assert np.all(np.abs(res.mean(axis=0)) < 3.3 * se)
    true = np.column_stack([sim.truth.tip[ok, :2], np.rad2deg(sim.truth.tip[ok, 2])])
    assert np.max(np.abs((cam - true).mean(axis=0))) > 5 * se


def test_loadcell_nonlinearity_is_the_stated_parabola(model, clean_short):
    _, sim, cfg = _mis_run(model, "loadcell_nonlinearity")
    _, clean, _ = clean_short
    y, fs = clean.truth.fcell_n, cfg.loadcell_full_scale_n
    np.testing.assert_allclose(sim.truth.fcell_n - y, 4 * 0.01 * y * (fs - y) / fs, atol=1e-12)
    np.testing.assert_allclose(sim.log.fcell_n - sim.truth.fcell_n,
                               clean.log.fcell_n - clean.truth.fcell_n, atol=1e-12)  # same noise


def test_force_drift_is_slow_and_not_with_the_knob(model, clean_short):
    _, sim, _ = _mis_run(model, "force_drift")
    _, clean, _ = clean_short
    np.testing.assert_array_equal(sim.truth.delta_mm, clean.truth.delta_mm)  # same knob
    g = (clean.truth.force_n > 0.1) & (sim.truth.force_n > 0.1) & (sim.truth.force_n < 5.0)
    extra = sim.truth.force_n[g] / clean.truth.force_n[g]
    assert np.ptp(extra) > 1e-3                        # the force moves on its own
    assert np.max(np.abs(np.diff(extra))) < 5e-3       # slowly (8 s time constant)


def test_force_lever_moves_the_arms(model, clean_short):
    w, sim, _ = _mis_run(model, "force_lever")
    _, clean, _ = clean_short
    lever = w.mismatch.force_lever_mm
    assert 1.0 <= abs(lever) <= 2.0 and sim.max_residual_rad < 1e-10
    # the joints solve DESIGN 3.4 with every arm shortened by the lever
    k = int(np.argmax(sim.truth.force_n))
    q, th, f = sim.truth.q_rad[k], sim.truth.theta_rad[k], sim.truth.force_n[k]
    arms = np.asarray(world_module.moment_arms_mm(q, w.endoscope.link_length_mm)) - lever
    dth = f * arms / np.asarray(w.endoscope.stiffness_nmm_per_rad)
    target = th / q.size - np.asarray(world_module.redistribute(dth, w.endoscope.psi))
    np.testing.assert_allclose(q, target, atol=1e-10)
    assert np.max(np.abs(sim.truth.q_rad - clean.truth.q_rad)) > 1e-6


def test_camera_latency_shows_the_past_tip(model):
    _, sim, cfg = _mis_run(model, "camera_latency")
    lag = int(round(cfg.camera_latency_s * cfg.sample_rate_hz))
    ok = np.flatnonzero(np.isfinite(sim.log.cam_x_mm) & ~sim.truth.camera_outlier)
    ok = ok[ok >= lag]
    past = np.column_stack([sim.truth.tip[ok - lag, :2], np.rad2deg(sim.truth.tip[ok - lag, 2])])
    cam = np.column_stack([sim.log.cam_x_mm, sim.log.cam_y_mm, sim.log.cam_theta_deg])[ok]
    assert np.all(np.abs((cam - past).mean(axis=0)) < 3.3 * 0.5 / np.sqrt(ok.size))


def test_campaign_records_its_mismatch(tmp_path, model):
    out = tmp_path / "m"
    simulate_campaign(out, n_runs=1, n_batches=1, seed=2, model_path=model, config=SHORT,
                      progress=False, mismatch="camera_calibration,force_lever")
    endo = json.loads((out / "truth" / "endoscope.json").read_text())
    assert endo["mismatch"] == ["camera_calibration", "force_lever"]
    assert endo["mismatch_truth"]["camera_scale"] != 1.0
    assert 1.0 <= abs(endo["mismatch_truth"]["force_lever_mm"]) <= 2.0
    assert endo["config"]["camera_rotation_sd_deg"] == 0.3
