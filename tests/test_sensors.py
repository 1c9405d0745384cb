"""Sensor-gain calibration (DESIGN 9; endostate.estimate.sensors) on simulated sessions.

Statistical checks use fixed seeds and a stated level: the fitted (a1, a0, G)
must lie inside the 99.9 % chi-square ellipsoid (3 dof) of its stated
covariance around the world's true values, so a correct fit fails with
probability 1e-3 per session, had the seeds not been fixed.
"""

import json
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from endostate import cli
from endostate.errors import EndostateInputError
from endostate.estimate import sensors as S
from endostate.estimate.camera_target import fit_camera_target
from endostate.estimate.endoscope import filter_arrays
from endostate.params import SCHEMA, default_model_path, load_model
from endostate.sim.world import (MISMATCHES, REFERENCE_COLUMN, CalibrationSessionConfig,
                                 CameraTargetConfig, WorldConfig, draw_world,
                                 simulate_calibration_session, simulate_calibration_sessions,
                                 simulate_camera_target, simulate_run, with_mismatch)

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("sensors")

LEVEL = 1e-3
SHORT = CalibrationSessionConfig(presses=4)   # 30.8 s
SEED = 1                                       # world: a1 -4.0 %, G -4.7 % off the model
CAMERA_SEED = 102             # camera_calibration: offset (0.60, -0.36) mm, 0.19 deg, +0.2 %
REPLACED = {("endoscope", k) for k, _ in S.PARAMETERS} | {
    ("filter", "intrinsic_slope_rel_sd"), ("filter", "force_gain_rel_sd"),
    ("filter", "loadcell_quadratic_per_n")}

SUPERSEDED = {("filter", "stiffness_common_log_sd"), ("filter", "stiffness_joint_log_sd"),
              ("filter", "pose_discrepancy_sd_mm")}


def true_gains(world):
    e = world.endoscope
    return np.array([float(e.intrinsic_slope_n_per_mm), float(e.intrinsic_offset_n),
                     float(e.force_gain)])


def camera_k(world) -> np.ndarray:
    """The world's true camera calibration k (offset x, y mm, rotation deg, scale error)."""
    mt = world.mismatch
    return np.r_[mt.camera_offset_mm, mt.camera_rotation_deg, mt.camera_scale - 1.0]


def inside_ellipsoid(fit, truth) -> bool:
    d = fit.mean - truth
    return float(d @ np.linalg.solve(fit.cov, d)) < stats.chi2.ppf(1 - LEVEL, 3)


@pytest.fixture(scope="module")
def world(model):
    return draw_world(SEED, model, 1)


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory, model):
    out = tmp_path_factory.mktemp("cal") / "s"
    simulate_calibration_sessions(out, seed=SEED, model_path=model, session=SHORT)
    return out


@pytest.mark.parametrize("spindle", [False, True])
def test_fit_recovers_true_gains_within_stated_uncertainty(model, world, spindle):
    sim = simulate_calibration_session(np.random.default_rng(7), world,
                                       SHORT._replace(spindle_runs=spindle))
    w = S.window_means(sim.log.t_s, sim.log.delta_mm, sim.log.fcell_n, sim.reference_force_n,
                       0.012)
    fit = S.fit_cable_tension([w], 0.012, 0.05)
    truth = true_gains(world)
    assert inside_ellipsoid(fit, truth)
    # and the calibration is informative: G to better than 0.1 %, a1 to 0.2 %
    rel = fit.sd / np.abs(fit.mean)
    assert rel[2] < 1e-3 and rel[0] < 2e-3
    # the residuals are at the noise level of a one-period mean (12 samples)
    assert fit.residual_rms_n[0] < 2 * 0.05 / np.sqrt(12)


def test_session_protocol(world):
    sim = simulate_calibration_session(np.random.default_rng(3), world, SHORT)
    assert sim.log.n_samples == round(SHORT.duration_s * 1000)
    assert SHORT.duration_s < 120 and CalibrationSessionConfig().duration_s <= 120
    f = sim.truth.force_n
    assert f.max() > 0.5 and np.mean(f == 0) > 0.3      # presses and rests
    assert np.ptp(np.rad2deg(sim.truth.theta_rad)) > 20   # several bends
    # spindle off by default: no chatter in the load cell
    assert np.all(sim.truth.chatter_n == 0)
    # bends and forces stratified over their ranges, one press per stratum
    for values, (lo, hi) in ((sim.press_bend_deg, SHORT.bend_deg),
                             (sim.press_force_n, SHORT.force_n)):
        strata = np.floor((values - lo) / (hi - lo) * SHORT.presses)
        assert sorted(strata) == list(range(SHORT.presses))


def test_cli_writes_model_file_that_loads_and_names_its_source(session_dir, world, tmp_path,
                                                               capsys):
    log = session_dir / "logs" / "cal01.parquet"
    out = tmp_path / "scope.toml"
    rc = cli.main(["calibrate-sensors", str(log), "--reference-column", REFERENCE_COLUMN,
                   "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and "force_gain = " in printed and str(out) in printed
    assert f"--model {out}" in printed and "calibrate the campaign with this file" in printed
    m = load_model(out)
    fitted = true_gains(world._replace(endoscope=m.endoscope))
    res = S.calibrate_sensors([log], REFERENCE_COLUMN, out=tmp_path / "again.toml")
    np.testing.assert_allclose(fitted, res.fit.mean, rtol=1e-12)
    assert inside_ellipsoid(res.fit, true_gains(world))
    doc = tomllib.loads(out.read_text())
    base = tomllib.loads(default_model_path().read_text())
    digest = S._sha256(log)
    for section, key in REPLACED:
        entry = doc[section][key]
        assert entry["unit"] == SCHEMA[section][key][1]
        assert digest in entry["source"] and "calibrate-sensors" in entry["source"]
    rel = res.fit.sd / np.abs(res.fit.mean)
    assert float(m.filter.force_gain_rel_sd) == pytest.approx(max(rel[2], S.PRIOR_REL_SD_FLOOR))
    assert float(m.filter.intrinsic_slope_rel_sd) < float(
        load_model().filter.intrinsic_slope_rel_sd) / 10
    # every other key of the base file is carried over unchanged; the priors that
    # [scope] supersedes say so in their source
    assert "scope" in doc and m.scope is not None
    for section, table in base.items():
        for key, entry in table.items():
            if (section, key) in REPLACED or (section, key) == ("meta", "name"):
                continue
            if (section, key) == ("filter", "force_walk_rel_per_sqrt_s"):
                # the bench's walk, written where it exceeds the base file's, noted otherwise
                assert doc[section][key]["value"] >= entry["value"]
                assert "the reference force's walk" in doc[section][key]["source"]
                continue
            if (section, key) in SUPERSEDED:
                assert doc[section][key]["value"] == entry["value"]
                assert doc[section][key]["source"].startswith(entry["source"])
                assert "[scope]" in doc[section][key]["source"]
                continue
            assert doc[section][key] == entry, (section, key)


def bad_log(session_dir, tmp_path, change):
    df = pd.read_parquet(session_dir / "logs" / "cal01.parquet")
    df = change(df)
    path = tmp_path / "bad.csv"
    df.to_csv(path, index=False)
    return path


@pytest.mark.parametrize("change, words", [
    (lambda d: d.drop(columns=[REFERENCE_COLUMN]), "no reference column"),
    (lambda d: d.assign(**{REFERENCE_COLUMN: 0.003 * np.sin(d["t_s"])}), "no presses"),
    (lambda d: d.assign(**{REFERENCE_COLUMN: np.random.default_rng(0).permutation(
        d[REFERENCE_COLUMN].to_numpy())}), "disagrees with the load cell"),
    (lambda d: d.assign(**{REFERENCE_COLUMN: d[REFERENCE_COLUMN] / 9.80665}),
     "disagrees with the load cell"),
    (lambda d: d.assign(**{REFERENCE_COLUMN: np.roll(d[REFERENCE_COLUMN].to_numpy(), 300)}),
     "disagrees with the load cell"),
    (lambda d: d.iloc[:5000], "too short a session"),
    (lambda d: d.assign(delta_mm=d["delta_mm"].iloc[0], fcell_n=d["fcell_n"]
                        - 0.35 * (d["delta_mm"] - d["delta_mm"].iloc[0])), "a single bend"),
], ids=["no-column", "no-presses", "shuffled", "kgf", "lagged", "short", "one-bend"])
def test_bad_calibration_logs_stop_with_one_line(session_dir, tmp_path, capsys, change, words):
    path = bad_log(session_dir, tmp_path, change)
    out = tmp_path / "m.toml"
    rc = cli.main(["calibrate-sensors", str(path), "--reference-column", REFERENCE_COLUMN,
                   "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert len(err.strip().splitlines()) == 1 and words in err


def test_disagreeing_log_among_good_ones_is_named(session_dir, tmp_path):
    good = session_dir / "logs" / "cal01.parquet"
    bad = bad_log(session_dir, tmp_path,
                  lambda d: d.assign(**{REFERENCE_COLUMN: 1.5 * d[REFERENCE_COLUMN]}))
    with pytest.raises(EndostateInputError, match="bad.csv: reference column"):
        S.calibrate_sensors([good, bad], REFERENCE_COLUMN, out=tmp_path / "m.toml")


def test_filter_with_calibrated_model_runs_and_cuts_the_gain_error(session_dir, world,
                                                                   tmp_path, model,
                                                                   compile_log):
    res = S.calibrate_sensors([session_dir / "logs" / "cal01.parquet"], REFERENCE_COLUMN,
                              out=tmp_path / "scope.toml")
    calibrated = load_model(res.out)
    assert calibrated.scope is not None and model.scope is None
    sim = simulate_run(np.random.default_rng(5), world, 0, WorldConfig(duration_scale=0.1))
    nan = np.full(sim.log.n_samples, np.nan)
    log = sim.log._replace(cam_x_mm=nan, cam_y_mm=nan, cam_theta_deg=nan)
    rmse, compiles = {}, {}
    for name, mdl in (("default", model), ("calibrated", calibrated)):
        est, compiles[name] = compile_log(lambda: filter_arrays(log, mdl, output_stride=10),
                                          "estimate_core")
        err = est.filtered.mean[:, 0] - sim.truth.force_n[est.output_index]
        assert np.all(np.isfinite(est.filtered.mean)) and np.all(np.isfinite(est.filtered.sd))
        grind = est.t_s[est.output_index] > sim.protocol.grind_start_s
        rmse[name] = float(np.sqrt(np.mean(err[grind] ** 2)))
    # this world's G is 4.7 % off: the default model's force is off by about that much
    assert rmse["calibrated"] < 0.3 * rmse["default"]
    # the file with a [scope] runs the program the file without one ran just before
    # (the capture of compile messages is shown to work in test_endoscope's
    # test_compile_filter_compiles_what_the_filter_then_runs)
    assert not compiles["calibrated"], compiles["calibrated"]


def test_cli_simulate_calibration_session(tmp_path, capsys):
    out = tmp_path / "sess"
    assert cli.main(["simulate", str(out), "--calibration-session", "--seed", "2"]) == 0
    df = pd.read_parquet(out / "logs" / "cal01.parquet")
    assert REFERENCE_COLUMN in df.columns and {"t_s", "delta_mm", "fcell_n"} <= set(df.columns)
    assert df["t_s"].iloc[-1] <= 120
    truth = pd.read_parquet(out / "truth" / "cal01.parquet")
    assert "force_n" in truth.columns
    err = df[REFERENCE_COLUMN].to_numpy() - truth["force_n"].to_numpy()
    lo, hi = np.sqrt(stats.chi2.ppf([LEVEL / 2, 1 - LEVEL / 2], err.size) / err.size) * 0.005
    assert lo < np.sqrt(np.mean(err ** 2)) < hi
    assert (out / "truth" / "endoscope.json").is_file()
    # a non-empty folder that is not a session is refused
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    capsys.readouterr()
    assert cli.main(["simulate", str(tmp_path / "other"), "--calibration-session"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_uninformative_session_is_refused(session_dir, tmp_path):
    # a load cell 200 times noisier than the shipped one (and a model file that says
    # so, so the residual check passes): G's relative sd is then a few per cent
    text = default_model_path().read_text().replace(
        'loadcell_sd_n = { value = 0.05,', 'loadcell_sd_n = { value = 10.0,')
    noisy = tmp_path / "noisy.toml"
    noisy.write_text(text)
    assert float(load_model(noisy).filter.loadcell_sd_n) == 10.0
    rng = np.random.default_rng(4)
    path = bad_log(session_dir, tmp_path,
                   lambda d: d.assign(fcell_n=d["fcell_n"] + rng.normal(0, 10.0, len(d))))
    with pytest.raises(EndostateInputError, match="do not pin down"):
        S.calibrate_sensors([path], REFERENCE_COLUMN, model_path=noisy, out=tmp_path / "m.toml")


def test_session_carries_the_worlds_mismatch(model, tmp_path):
    # the session's scope is the campaign's: with a force lever and a joint dead band its
    # tip under a press is not the no-mismatch scope's, while its force and bend are
    cfg = WorldConfig()
    config = cfg._replace(**{**MISMATCHES["force_lever"].fields,
                             **MISMATCHES["joint_friction"].fields})
    plain = simulate_calibration_session(np.random.default_rng(3), draw_world(SEED, model, 1, cfg),
                                         SHORT, cfg)
    off = simulate_calibration_session(np.random.default_rng(3),
                                       draw_world(SEED, model, 1, config), SHORT, config)
    np.testing.assert_array_equal(off.truth.force_n, plain.truth.force_n)
    np.testing.assert_array_equal(off.truth.theta_rad, plain.truth.theta_rad)
    pressed = plain.truth.force_n > 1.0
    moved = np.hypot(*(off.truth.tip[pressed, :2] - plain.truth.tip[pressed, :2]).T)
    assert np.median(moved) > 0.3        # mm: a 1-2 mm lever and a 10 N mm dead band
    # the command line names the scenario in the session's truth
    out = tmp_path / "sess"
    assert cli.main(["simulate", str(out), "--calibration-session", "--seed", "2",
                     "--mismatch", "force_lever"]) == 0
    truth = json.loads((out / "truth" / "endoscope.json").read_text())
    assert truth["mismatch"] == ["force_lever"] and truth["mismatch_truth"]["force_lever_mm"] != 0


def test_pose_calibration_covers_the_scopes_true_stiffness(session_dir, world, model, tmp_path):
    # the (c, d) posterior of the session's camera fixes is the written prior, and it holds
    # the world's true log compliances and zero discrepancy inside its 99.9 % ellipsoid
    res = S.calibrate_sensors([session_dir / "logs" / "cal01.parquet"], REFERENCE_COLUMN,
                              out=tmp_path / "scope.toml")
    pose = res.pose
    assert pose.prior is not None and pose.reason == "" and pose.loaded_fixes >= S.MIN_LOADED_FIXES
    assert 0.8 < pose.nis_per_dof[0] < 1.2 and pose.refused_share[0] < 0.05
    # an exact camera: its calibration is not written (chi-square under the quantile)
    assert not pose.camera and pose.camera_chi2 < stats.chi2.ppf(S.CAMERA_CALIBRATION_LEVEL, 4)
    m = load_model(res.out)
    np.testing.assert_allclose(np.asarray(m.scope.mean), pose.prior.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(m.scope.cov), pose.prior.cov, rtol=1e-9, atol=1e-15)
    n = model.endoscope.n_links
    assert _pose_z2(pose, world, model) < stats.chi2.ppf(1 - LEVEL, n + 2)
    # the session pins the mean compliance and the discrepancy far below their priors
    cov = np.asarray(pose.prior.cov)
    assert np.sqrt(cov[:n, :n].mean()) < float(model.filter.stiffness_common_log_sd) / 3
    assert np.all(np.sqrt(np.diag(cov)[n:]) < float(model.filter.pose_discrepancy_sd_mm) / 3)
    assert "pose calibration: " in res.format()


def _pose_z2(pose, world, model) -> float:
    """(c, d) error of the written prior against the world's true log compliances and
    zero discrepancy, in its own metric."""
    c_true = -np.log(np.asarray(world.endoscope.stiffness_nmm_per_rad)
                     / np.asarray(model.endoscope.stiffness_nmm_per_rad))
    err = np.asarray(pose.prior.mean) - np.concatenate([c_true, np.zeros(2)])
    return float(err @ np.linalg.solve(np.asarray(pose.prior.cov), err))


def test_pose_calibration_covers_a_graded_scope(model, tmp_path):
    # A tapered scope (stiffness_profile: base/tip stiffness 1.5-2, the ends 3.5-6 sds of
    # the i.i.d. joint prior out): the written prior holds its true compliances and zero
    # discrepancy inside its 99.9 % ellipsoid (12 dof). Started from the i.i.d. prior
    # alone (the grade's sd 0) the bench's fixes leave the tip joints near the mean and
    # state them sure, and the truth falls far outside (z^2 75 against 32.9 on this
    # world; 35-75 on worlds 100-111, 5-19 with the grade).
    config = with_mismatch(WorldConfig(), "stiffness_profile")
    seed = 111
    world = draw_world(seed, model, 1, config)
    sess = simulate_calibration_sessions(tmp_path / "s", seed=seed, model_path=model,
                                         config=config)
    log = Path(sess.outdir) / sess.logs[0]
    key = "calibration_stiffness_grade_log_sd = { value = "
    text = default_model_path().read_text()
    assert text.count(key + "0.3,") == 1
    iid = tmp_path / "iid.toml"
    iid.write_text(text.replace(key + "0.3,", key + "0.0,"))
    z2 = {}
    for name, path in (("grade", None), ("iid", iid)):
        res = S.calibrate_sensors([log], REFERENCE_COLUMN, model_path=path,
                                  out=tmp_path / f"{name}_out.toml")
        assert res.pose.prior is not None, res.pose.reason
        z2[name] = _pose_z2(res.pose, world, model)
    n = model.endoscope.n_links
    assert z2["grade"] < stats.chi2.ppf(1 - LEVEL, n + 2) < z2["iid"], z2


def test_pose_calibration_is_left_out_where_the_mechanics_fail(model, tmp_path, capsys):
    # joint friction: the camera's fixes disagree with the chain, so the file keeps the
    # base priors and says why; --gains-only and a log without camera write none either
    config = WorldConfig()._replace(**MISMATCHES["joint_friction"].fields)
    out = tmp_path / "fr"
    simulate_calibration_sessions(out, seed=SEED, model_path=model, session=SHORT,
                                  config=config)
    log = out / "logs" / "cal01.parquet"
    assert cli.main(["calibrate-sensors", str(log), "--reference-column", REFERENCE_COLUMN,
                     "--out", str(tmp_path / "fr.toml")]) == 0
    printed = capsys.readouterr().out
    assert "pose calibration not written" in printed and "camera" in printed
    assert load_model(tmp_path / "fr.toml").scope is None
    assert "[scope]" not in (tmp_path / "fr.toml").read_text()
    plain = simulate_calibration_sessions(tmp_path / "plain", seed=SEED, model_path=model,
                                          session=SHORT, camera=False)
    res = S.calibrate_sensors([Path(plain.outdir) / plain.logs[0]], REFERENCE_COLUMN,
                              out=tmp_path / "nocam.toml")
    assert res.pose.prior is None and res.pose.reason == "no camera fixes in the logs"
    assert load_model(res.out).scope is None
    res = S.calibrate_sensors([log], REFERENCE_COLUMN, out=tmp_path / "g.toml", pose=False)
    assert res.pose is None and load_model(res.out).scope is None
    assert "--gains-only" in tomllib.loads(res.text)["endoscope"]["force_gain"]["source"]


def test_a_curved_load_cell_is_fitted_and_its_residual_misfit_widens_the_gain_prior(
        session_dir, model, tmp_path):
    # A parabolic load cell (loadcell_nonlinearity: it reads y + 4 k y (FS - y) / FS of the
    # clean tension y, k the deviation's share of FS, i.e. T + q T^2 with T = (1 + 4 k) y, q =
    # -(4 k / FS) / (1 + 4 k)^2): the fit finds q within 3.29 of its sds (99.9 %), the window
    # residuals come back to the stated noise, and the file carries q. A linear cell's q is
    # not shown (written 0). A curve the parabola cannot take (a ripple added to the readings)
    # leaves residuals beyond the stated noise, and G's prior is widened by that misfit.
    config = WorldConfig()._replace(**MISMATCHES["loadcell_nonlinearity"].fields)
    out = tmp_path / "nl"
    simulate_calibration_sessions(out, seed=SEED, model_path=model, session=SHORT,
                                  config=config)
    bent = out / "logs" / "cal01.parquet"
    k, fs = config.loadcell_nonlinearity_frac, config.loadcell_full_scale_n
    q_true = -(4 * k / fs) / (1 + 4 * k) ** 2
    res = S.calibrate_sensors([bent], REFERENCE_COLUMN, out=tmp_path / "bent.toml", pose=False)
    f = res.fit
    assert abs(f.curve_per_n - q_true) < 3.29 * f.curve_sd_per_n, (f.curve_per_n, q_true)
    assert f.residual_rms_n[0] < 1.2 * f.expected_sd_n[0]
    m = load_model(res.out)
    assert float(m.filter.loadcell_quadratic_per_n) == f.curve_per_n
    plain = S.calibrate_sensors([session_dir / "logs" / "cal01.parquet"], REFERENCE_COLUMN,
                                out=tmp_path / "plain.toml", pose=False)
    assert plain.fit.curve_per_n == 0.0 and plain.fit.curve_sd_per_n == 0.0
    src = tomllib.loads(plain.text)["filter"]["loadcell_quadratic_per_n"]
    assert src["value"] == 0.0 and "no curve" in src["source"]
    rel = plain.fit.sd[2] / abs(plain.fit.mean[2])
    assert float(load_model(plain.out).filter.force_gain_rel_sd) == pytest.approx(
        max(rel, S.PRIOR_REL_SD_FLOOR))
    # a ripple of the linear cell's readings (0.04 N, a period of 1.5 N): no parabola takes
    # it, and the misfit widens G's prior
    df = pd.read_parquet(session_dir / "logs" / "cal01.parquet")
    r = df["fcell_n"].to_numpy()
    df["fcell_n"] = r + 0.04 * np.sin(2 * np.pi * r / 1.5)
    cubic = tmp_path / "ripple.parquet"
    df.to_parquet(cubic)
    res = S.calibrate_sensors([cubic], REFERENCE_COLUMN, out=tmp_path / "ripple.toml", pose=False)
    window_s = 60.0 / float(model.removal.spindle_rpm)
    log, ref = S.read_calibration_log(cubic, REFERENCE_COLUMN)
    wins = [S.window_means(log.t_s, log.delta_mm, log.fcell_n, ref, window_s)]
    misfit, curve = S.misfit_rel_sd(res.fit, wins), S.curve_rel_sd(res.fit, wins)
    rel = res.fit.sd[2] / abs(res.fit.mean[2])
    assert res.fit.residual_rms_n[0] > 1.5 * res.fit.expected_sd_n[0]
    assert misfit > 2 * rel
    assert float(load_model(res.out).filter.force_gain_rel_sd) == pytest.approx(
        np.sqrt(rel ** 2 + misfit ** 2 + curve ** 2))


def _walk_session(rng, rel, abs_n, presses=12, fs=1000.0, ref_sd_n=0.005):
    """Window means of a synthetic bench reference: presses (0.6 s raised-cosine ramps,
    2.5 s holds at 0.5-5 N, 1.2 s rests) with a wander y that walks as the filter's model
    says, dy = (abs_n^2 + rel^2 F^2)^0.5 dB, F the press profile plus y (restarted each
    press), read with white noise ref_sd_n N."""
    dt = 1.0 / fs
    ramp, hold, rest = (np.arange(int(round(x * fs))) * dt for x in (0.6, 2.5, 1.2))
    parts = [np.zeros(rest.size)]
    for p in rng.uniform(0.5, 5.0, presses):
        up = p * 0.5 * (1 - np.cos(np.pi * ramp / 0.6))
        profile = np.concatenate([up, np.full(hold.size, p), up[::-1]])
        xi = rng.standard_normal(profile.size) * np.sqrt(dt)
        y = np.zeros(profile.size)
        for k in range(profile.size - 1):
            y[k + 1] = y[k] + np.sqrt(abs_n ** 2 + (rel * (profile[k] + y[k])) ** 2) * xi[k]
        parts += [profile + y, np.zeros(rest.size)]
    force = np.concatenate(parts)
    t = np.arange(force.size) * dt
    ref = force + rng.normal(0.0, ref_sd_n, force.size)
    zeros = np.zeros(force.size)
    return S.window_means(t, zeros, zeros, ref, 0.012)


def test_force_walk_fit_recovers_a_known_walk_within_its_stated_sd():
    # 40 synthetic sessions whose force walks as the filter's model says (relative 0.045
    # 1/s^0.5, the absolute floor 0.02 N/s^0.5): sum of z^2 of the fitted relative walk
    # within the chi-square(40) 99.9 % two-sided range (a right sd and no bias; the ramps
    # and rests are found and left out), and the fit is informative (sd under 6 %).
    rng = np.random.default_rng(11)
    z2, rel_sd = [], []
    for _ in range(40):
        w = S.fit_force_walk([_walk_session(rng, 0.045, 0.02)], 0.012, 0.02)
        assert w.found and 25.0 < w.hold_s < 30.0        # of 30 s of holds, the margins out
        z2.append(((w.rel_per_sqrt_s - 0.045) / w.sd_per_sqrt_s) ** 2)
        rel_sd.append(w.sd_per_sqrt_s / w.rel_per_sqrt_s)
    lo, hi = stats.chi2.ppf([LEVEL / 2, 1 - LEVEL / 2], 40)
    assert lo < sum(z2) < hi, sum(z2)
    assert max(rel_sd) < 0.06
    # a session with too little hold time fits nothing
    short = S.fit_force_walk([_walk_session(rng, 0.045, 0.02, presses=1)], 0.012, 0.02)
    assert not short.found and short.hold_s < S.MIN_HOLD_S


def test_calibration_takes_the_benchs_walk_where_it_is_larger(session_dir, model, tmp_path):
    # force_drift (a wander of 7.5 %, 8 s on top of the world's 3 %, 2 s: a walk of about
    # 0.047 1/s^0.5 over 0.1 s) is seen on the bench and written; the no-mismatch session's
    # walk (about 0.03 with the floor taken out: 0.027) is below the base file's and kept
    config = WorldConfig()._replace(**MISMATCHES["force_drift"].fields)
    out = tmp_path / "drift"
    simulate_calibration_sessions(out, seed=SEED, model_path=model, session=SHORT,
                                  config=config)
    base = float(model.filter.force_walk_rel_per_sqrt_s)
    res = S.calibrate_sensors([out / "logs" / "cal01.parquet"], REFERENCE_COLUMN,
                              out=tmp_path / "drift.toml", pose=False)
    assert res.walk.found and res.walk.rel_per_sqrt_s > base + 2 * res.walk.sd_per_sqrt_s
    assert float(load_model(res.out).filter.force_walk_rel_per_sqrt_s) == res.walk.rel_per_sqrt_s
    entry = tomllib.loads(res.text)["filter"]["force_walk_rel_per_sqrt_s"]
    assert "above the base file's" in entry["source"] and S._sha256(
        out / "logs" / "cal01.parquet") in entry["source"]
    assert "force walk: " in res.format()
    plain = S.calibrate_sensors([session_dir / "logs" / "cal01.parquet"], REFERENCE_COLUMN,
                                out=tmp_path / "plain.toml", pose=False)
    assert plain.walk.found and plain.walk.rel_per_sqrt_s < base
    assert float(load_model(plain.out).filter.force_walk_rel_per_sqrt_s) == base
    assert "not above it: kept" in tomllib.loads(plain.text)["filter"][
        "force_walk_rel_per_sqrt_s"]["source"]


def test_camera_frame_reads_as_the_worlds_miscalibrated_camera():
    # the filter's camera model and the world's camera agree on what an offset, a
    # rotation about the base and a scale error do to a tip pose (position and angle)
    from endostate.estimate.endoscope import camera_frame
    from endostate.sim.world import MismatchTruth, _seen_by_camera
    rng = np.random.default_rng(0)
    tip = np.column_stack([rng.uniform(-60, 60, 20), rng.uniform(20, 80, 20),
                           rng.uniform(-2, 2, 20)])                  # x mm, y mm, theta rad
    mt = MismatchTruth(names=("camera_calibration",), stiffness_profile=np.ones(10),
                       camera_scale=1.004, camera_rotation_deg=-0.7,
                       camera_offset_mm=np.array([0.3, -0.2]), force_lever_mm=0.0)
    seen = _seen_by_camera(tip, mt)
    k = np.array([0.3, -0.2, -0.7, 0.004])
    pose = np.column_stack([tip[:, :2], np.rad2deg(tip[:, 2])])
    ours = np.stack([np.asarray(camera_frame(p, k)) for p in pose])
    np.testing.assert_allclose(ours, seen, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.stack([np.asarray(camera_frame(p, np.zeros(4)))
                                            for p in pose]), pose)


def test_pose_calibration_measures_the_bench_camera(model, tmp_path):
    # camera_calibration world: the bench camera is off (offset, rotation, scale). The
    # pose calibration carries its calibration k as states: k is written (its chi-square
    # against an exact camera far past the CAMERA_CALIBRATION_LEVEL quantile), the
    # world's true k lies inside
    # k's 99.9 % ellipsoid (4 dof) and the true (c, d = 0) inside theirs (N + 2 dof);
    # the written file reads back as the (c, d, k) prior. The exact camera of the
    # session_dir world is not written (test above: chi-square under the quantile).
    config = with_mismatch(WorldConfig(), "camera_calibration")
    world = draw_world(CAMERA_SEED, model, 1, config)
    k_true = camera_k(world)
    sess = simulate_calibration_sessions(tmp_path / "s", seed=CAMERA_SEED, model_path=model,
                                         session=SHORT, config=config)
    res = S.calibrate_sensors([Path(sess.outdir) / sess.logs[0]], REFERENCE_COLUMN,
                              out=tmp_path / "cam.toml")
    pose = res.pose
    assert pose.prior is not None and pose.camera, pose.format()
    assert pose.camera_chi2 > 3 * stats.chi2.ppf(S.CAMERA_CALIBRATION_LEVEL, 4)
    n = model.endoscope.n_links
    mean, cov = np.asarray(pose.prior.mean), np.asarray(pose.prior.cov)
    assert mean.shape == (n + 6,)
    e = mean[n + 2:] - k_true
    assert e @ np.linalg.solve(cov[n + 2:, n + 2:], e) < stats.chi2.ppf(1 - LEVEL, 4)
    c_true = -np.log(np.asarray(world.endoscope.stiffness_nmm_per_rad)
                     / np.asarray(model.endoscope.stiffness_nmm_per_rad))
    e = mean[:n + 2] - np.r_[c_true, 0.0, 0.0]
    assert e @ np.linalg.solve(cov[:n + 2, :n + 2], e) < stats.chi2.ppf(1 - LEVEL, n + 2)
    m = load_model(res.out)
    np.testing.assert_allclose(np.asarray(m.scope.mean), mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(m.scope.cov), cov, rtol=1e-9, atol=1e-15)
    doc = tomllib.loads(res.out.read_text())["scope"]
    assert doc["camera_rotation_deg"]["unit"] == "deg" and "chi-square" in doc[
        "camera_offset_mm"]["source"]
    assert "camera offset" in pose.format()
    # a run with the file carries k as states (named in the NetCDF)
    from endostate.estimate.run import estimate_dataset
    log, _ = S.read_calibration_log(Path(sess.outdir) / sess.logs[0], REFERENCE_COLUMN)
    est = filter_arrays(log, m, full_cov=True, output_stride=1000)
    ds = estimate_dataset(est, m, smoothed=False)
    assert list(ds["state"].values[-5:]) == ["pose_dy_mm", "camera_offset_x_mm",
                                             "camera_offset_y_mm", "camera_rotation_deg",
                                             "camera_scale_error"]
    # k is constant (no process noise): the log can only narrow it
    sd_k = np.sqrt(np.diagonal(ds["state_cov"].values, axis1=1, axis2=2)[:, -4:])
    assert np.all(sd_k[-1] <= np.sqrt(np.diag(cov[n + 2:, n + 2:])) * (1 + 1e-9))


# --- the bench camera's target (estimate/camera_target.py) ---------------------------

TARGET_WORLD = 107   # camera_calibration: offset (0.115, 0.284) mm, 0.363 deg, -0.4 % scale


def _target_fixes(seed, model, target=None):
    """(fixes, poses, true k) of the camera_calibration world seed's target log."""
    config = with_mismatch(WorldConfig(), "camera_calibration")
    world = draw_world(seed, model, 1, config)
    df = simulate_camera_target(np.random.default_rng(seed), world,
                                CameraTargetConfig() if target is None else target, config)
    cam = df[["cam_x_mm", "cam_y_mm", "cam_theta_deg"]].to_numpy()
    pose = df[["target_x_mm", "target_y_mm", "target_theta_deg"]].to_numpy()
    ok = np.all(np.isfinite(cam), axis=1)
    return cam[ok], pose[ok], camera_k(world)


def test_camera_target_fit_covers_the_worlds_camera(model):
    # 20 miscalibrated cameras, 10 s of the default jig each: the sum of the fits'
    # z^2 against the true k is chi-square with 80 dof if each stated covariance is
    # right; it must lie inside that distribution's central 1 - LEVEL. The gate
    # refuses the gross outliers (DESIGN 6: 2 % of fixes, 5-20 mm off, well past the
    # gate's 2 mm): the refused share lies within 1-3.5 % (2 % +- 3 binomial sds at
    # about 5,000 fixes, plus the gate's 0.1 % of good fixes).
    z2, kept, refused = 0.0, 0, 0
    for seed in range(100, 120):
        cam, pose, k_true = _target_fixes(seed, model)
        fit = fit_camera_target([cam], [pose], model)
        e = fit.mean - k_true
        z2 += float(e @ np.linalg.solve(fit.cov, e))
        kept, refused = kept + fit.kept, refused + fit.refused
    lo, hi = stats.chi2.ppf([LEVEL / 2, 1 - LEVEL / 2], 80)
    assert lo < z2 < hi, z2
    assert 0.01 < refused / (kept + refused) < 0.035, (kept, refused)


def _target_log(tmp_path, cam, pose, name="t.csv"):
    df = pd.DataFrame(np.column_stack([np.arange(cam.shape[0]) / 30.0, cam, pose]),
                      columns=["t_s", "cam_x_mm", "cam_y_mm", "cam_theta_deg", "target_x_mm",
                               "target_y_mm", "target_theta_deg"])
    df.to_csv(tmp_path / name, index=False)
    return tmp_path / name


def test_bad_camera_targets_stop_with_one_line(session_dir, model, tmp_path, capsys):
    cam, pose, _ = _target_fixes(TARGET_WORLD, model)
    # a spike far outside the workspace is left out, as the filter leaves it
    spiked = cam.copy()
    spiked[5] = 1e12
    fit, clean = (fit_camera_target([c], [pose], model) for c in (spiked, cam))
    assert fit.kept + fit.refused == clean.kept + clean.refused - 1
    assert np.all(np.isfinite(fit.mean)) and np.allclose(fit.mean, clean.mean, atol=0.05)
    r = np.hypot(pose[:, 0], pose[:, 1])[:, None]
    distorted = cam.copy()
    distorted[:, :2] += 0.1 * (r - 50.0) ** 2 / r * pose[:, :2] / 50.0   # a radial bow, 1.2 mm
    one_pose = CameraTargetConfig(poses=((60.0, 35.0, 110.0),), hold_s=10.0)
    c1, p1, _ = _target_fixes(TARGET_WORLD, model, one_pose)
    cases = [(_target_log(tmp_path, cam, pose).read_text().replace("target_x_mm", "tx"),
              "no column(s) target_x_mm"),
             (_target_log(tmp_path, cam[:20], pose[:20]).read_text(), "20 target fixes"),
             (_target_log(tmp_path, c1, p1).read_text(), "do not pin the camera down"),
             (_target_log(tmp_path, distorted, pose).read_text(), "disagree with a camera"),
             (_target_log(tmp_path, cam, pose * np.r_[1e3, 1e3, 1]).read_text(),   # in um
              "outside the camera workspace")]
    log = session_dir / "logs" / "cal01.parquet"
    for text, words in cases:
        path = tmp_path / "target.csv"
        path.write_text(text)
        out = tmp_path / "m.toml"
        rc = cli.main(["calibrate-sensors", str(log), "--reference-column", REFERENCE_COLUMN,
                       "--camera-target", str(path), "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and not out.exists(), (words, err)
        assert len(err.strip().splitlines()) == 1 and words in err and str(path) in err, err


def test_camera_target_lets_the_bench_see_a_camera_its_bends_do_not(model, tmp_path):
    # World 107's camera error reads, on the session's free bends, as slack and pose
    # discrepancy: without the target its chi-square stays under the 0.9999 quantile
    # (10.5 on this short session) and the camera is taken as exact. With the session's
    # target log the camera's k is measured apart from the scope's shape: written,
    # the true k inside its 99.9 % ellipsoid, the rotation's sd 0.03 deg (0.21 from
    # the bends alone, docs/decisions.md), and the file's source names the target.
    config = with_mismatch(WorldConfig(), "camera_calibration")
    sess = simulate_calibration_sessions(tmp_path / "s", seed=TARGET_WORLD, model_path=model,
                                         session=SHORT, config=config)
    assert sess.targets == ("targets/cal01.parquet",)
    log = Path(sess.outdir) / sess.logs[0]
    target = Path(sess.outdir) / sess.targets[0]
    k_true = camera_k(draw_world(TARGET_WORLD, model, 1, config))
    level = stats.chi2.ppf(S.CAMERA_CALIBRATION_LEVEL, 4)
    alone = S.calibrate_sensors([log], REFERENCE_COLUMN, out=tmp_path / "a.toml").pose
    assert alone.prior is not None and not alone.camera and alone.camera_chi2 < level
    res = S.calibrate_sensors([log], REFERENCE_COLUMN, out=tmp_path / "t.toml",
                              camera_targets=[target])
    pose, n = res.pose, model.endoscope.n_links
    assert pose.camera and pose.target is not None and pose.camera_chi2 > 3 * level
    mean, cov = np.asarray(pose.prior.mean), np.asarray(pose.prior.cov)
    e = mean[n + 2:] - k_true
    assert e @ np.linalg.solve(cov[n + 2:, n + 2:], e) < stats.chi2.ppf(1 - LEVEL, 4)
    assert np.sqrt(cov[n + 4, n + 4]) < 0.05
    source = tomllib.loads(res.out.read_text())["scope"]["camera_offset_mm"]["source"]
    assert "target of known pose" in source and S._sha256(target) in source
    assert "camera target:" in res.format()
