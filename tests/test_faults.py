"""Sensor faults: the filter runs on, stays finite, flags what it can detect and,
after a stated settling time, is as accurate and as honest as on the clean log.

One synthetic run (``endostate.sim.world``, world seed 3, run seed 5, camera on,
duration_scale 0.25: 8.75 s at 1 kHz, the knob locked from about 2 s to 8 s).
Each fault is injected into a copy of its log while the knob is locked, at
t_f = grind_start + 1 s; every log has the same length, so one compiled filter
serves all. Comparison window: from the fault's end plus SETTLE_S to the end
of the grinding (the release is left out), thinned to every 10th sample.

Tolerances, and why: the faulted and the clean filter see the same truth and
the same noise everywhere but in the fault, so after settling their
estimates can differ only by what the fault changed in the belief (a few
load-cell windows or camera fixes fewer, a grown force variance that the
next windows shrink again). The test asks (per output: force, slack, tip x,
tip y, tip angle) that the mean moves by at most MEAN_TOL_SD of the clean
sd, the sd by at most SD_TOL (relative), the RMS error by at most RMSE_TOL
(relative) and the 2-sd coverage, pooled over the five outputs, by at most
COVERAGE_TOL (absolute, 135 of the about 2,700 thinned output samples). Pooled,
not per output: a fault that costs camera fixes moves the constants' estimate
for good (c and d are not relearned), by up to 0.25 clean sd here, and where an
output's clean error lies near its 2-sd line for most of the window (tip x on
this run: median 1.46 sd, 90 % quantile 2.0) that flips 8 % of that output's
verdicts without any loss of honesty; the mean and sd checks above bound such
moves. These are checks of recovery, not of
calibration: the coverage of the clean filter itself is checked statistically
in tests/test_filter_accuracy.py and tests/test_coverage.py.

Which faults can be detected, and how:

* a single 1e12 sample, a burst of 50 samples at ten times the channel's
  range: outside the plausible range (model file [plausibility]): LVDT
  bridged (``lvdt_bridged``), load cell and camera left out
  (``fcell_refused``, ``camera_refused``);
* the load cell at 0 N: it implies a tip force of about -1.2 N or less (a
  contact cannot pull): refused (``fcell_refused``);
* a camera fix 30 mm off: inside the workspace, refused by the camera's
  innovation gate (SENSOR_GATED);
* a stuck LVDT for 2 s while the knob is locked: NOT detectable. A locked
  knob holds delta constant, so a stuck LVDT reads what it would have read
  (up to its 0.01 mm noise); nothing in the log tells the two apart. The
  test asserts that no flag is raised and that the estimate is unharmed.
"""

from __future__ import annotations

import functools
import shutil

import numpy as np
import pytest

from endostate.errors import EndostateInputError
from endostate.estimate import endoscope as E
from endostate.estimate import ukf as U
from endostate.params import default_model_path, load_model
from endostate.sim.world import WorldConfig, draw_world, simulate_run

# one worker runs this module, so tests that filter logs of one length with the same
# options share the compiled filter (each compile is about 10 s; pyproject: --dist
# loadgroup)
pytestmark = pytest.mark.xdist_group("faults")

SETTLE_S = 1.0       # settling time after a fault ends (s)
MEAN_TOL_SD = 0.5    # |mean_fault - mean_clean| <= 0.5 clean sd after settling
SD_TOL = 0.25        # sd_fault / sd_clean within 1 +- 0.25
RMSE_TOL = 0.25      # RMSE_fault / RMSE_clean within 1 +- 0.25
COVERAGE_TOL = 0.05  # |coverage_fault - coverage_clean| <= 0.05, pooled over the outputs
# The undetectable stuck LVDT holds one noise sample (sd 0.01 mm) for 2 s,
# which the filter takes for 2,000 independent readings; with camera fixes
# the slack absorbs it and relearns it only slowly afterwards (measured on
# this run: 0.51 clean sd, slack RMSE x 1.24 one second after the fault).
# Its looser tolerances say so; its coverage must still match.
STUCK_MEAN_TOL_SD, STUCK_RMSE_TOL = 1.0, 0.5
STRIDE = 10
OUTPUTS = ("force_n", "slack_mm", "tip_x_mm", "tip_y_mm", "tip_theta_deg")


CONFIG = WorldConfig(duration_scale=0.25)


@functools.lru_cache(maxsize=None)
def _world():
    return draw_world(3, load_model(), 1, CONFIG)


@functools.lru_cache(maxsize=None)
def _run():
    return load_model(), simulate_run(5, _world(), 0, CONFIG)


@functools.lru_cache(maxsize=None)
def _clean():
    model, sim = _run()
    return E.filter_arrays(sim.log, model, output_stride=STRIDE)


def _truth(sim, idx):
    tr = sim.truth
    return {"force_n": tr.force_n[idx], "slack_mm": tr.slack_mm[idx],
            "tip_x_mm": tr.tip[idx, 0], "tip_y_mm": tr.tip[idx, 1],
            "tip_theta_deg": np.rad2deg(tr.tip[idx, 2])}


def _inject(name: str):
    """(faulted log, first faulty row, last faulty row + 1)."""
    model, sim = _run()
    log = sim.log
    t = log.t_s
    k = int(np.searchsorted(t, sim.protocol.grind_start_s + 1.0))
    p = model.plausibility
    d, fc = log.delta_mm.copy(), log.fcell_n.copy()
    cx = log.cam_x_mm.copy()
    end = k + 1
    if name == "delta_1e12":
        d[k] = 1e12
    elif name == "fcell_1e12":
        fc[k] = 1e12
    elif name == "camera_1e12":
        k = int(np.flatnonzero(np.isfinite(cx) & (np.arange(t.size) >= k))[0])
        cx[k], end = 1e12, k + 1
    elif name == "delta_burst_10x":
        d[k:k + 50], end = 10 * p.lvdt_max_mm, k + 50
    elif name == "fcell_burst_10x":
        fc[k:k + 50], end = 10 * p.fcell_max_n, k + 50
    elif name == "lvdt_stuck_2s":
        end = int(np.searchsorted(t, t[k] + 2.0))
        d[k:end] = d[k]
    elif name == "fcell_zero_1s":
        end = int(np.searchsorted(t, t[k] + 1.0))
        fc[k:end] = 0.0
    elif name == "camera_30mm":
        k = int(np.flatnonzero(np.isfinite(cx) & (np.arange(t.size) >= k))[0])
        cx[k], end = cx[k] + 30.0, k + 1
    else:  # pragma: no cover
        raise AssertionError(name)
    return log._replace(delta_mm=d, fcell_n=fc, cam_x_mm=cx), k, end


# fault -> (health bit expected on the faulty rows or None, counter, its value)
FAULTS = {
    "delta_1e12": (E.HEALTH_LVDT_BRIDGED, "lvdt_bridged", 1),
    "fcell_1e12": (E.HEALTH_FCELL_REFUSED, "fcell_refused", 1),
    "camera_1e12": (E.HEALTH_CAMERA_REFUSED, "camera_refused", 1),
    "delta_burst_10x": (E.HEALTH_LVDT_BRIDGED, "lvdt_bridged", 50),
    "fcell_burst_10x": (E.HEALTH_FCELL_REFUSED, "fcell_refused", 50),
    "fcell_zero_1s": (E.HEALTH_FCELL_REFUSED, "fcell_refused", 1000),
    "camera_30mm": (U.HEALTH_GATE_REJECTED, "fixes_rejected", None),
    "lvdt_stuck_2s": (None, None, None),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_fault_is_flagged_and_the_filter_recovers(name):
    model, sim = _run()
    clean = _clean()
    log, k, end = _inject(name)
    est = E.filter_arrays(log, model, output_stride=STRIDE)
    m, s = est.filtered.mean, est.filtered.sd
    assert np.all(np.isfinite(m)) and np.all(np.isfinite(s)) and np.all(s > 0)
    assert np.isfinite(est.log_likelihood)
    assert not np.any(est.health & (U.HEALTH_PREDICT_FAILED | U.HEALTH_UPDATE_FAILED))

    bit, counter, value = FAULTS[name]
    if bit is None:
        # undetectable (module doc): a stuck LVDT while the knob is locked reads
        # what the locked knob would; nothing is flagged
        assert not np.any(est.health[k:end] & ~clean.health[k:end])
        assert (est.lvdt_bridged, est.fcell_refused, est.camera_refused) == (0, 0, 0)
    else:
        assert np.all(est.health[k:end] & bit), name
        if value is None:
            assert getattr(est, counter) == getattr(clean, counter) + 1
            assert est.camera_status[k] == U.SENSOR_GATED
        else:
            assert getattr(est, counter) == value
    # outside the fault nothing new is flagged as implausible
    screened = E.HEALTH_LVDT_BRIDGED | E.HEALTH_FCELL_REFUSED | E.HEALTH_CAMERA_REFUSED
    outside = np.ones(est.health.size, bool)
    outside[k:end] = False
    assert not np.any(est.health[outside] & screened)

    # after settling: the estimate matches the clean log's
    t = est.t_s[est.output_index]
    keep = (t >= log.t_s[end - 1] + SETTLE_S) & (t <= sim.protocol.grind_end_s)
    assert keep.sum() >= 300
    truth = _truth(sim, est.output_index[keep])
    names = E.output_names(est.n_links)
    mc, sc = clean.filtered.mean[keep], clean.filtered.sd[keep]
    mf, sf = m[keep], s[keep]
    mean_tol, rmse_tol = ((STUCK_MEAN_TOL_SD, STUCK_RMSE_TOL) if bit is None
                          else (MEAN_TOL_SD, RMSE_TOL))
    covered_c = covered_f = 0
    for j, q in enumerate(OUTPUTS):
        assert names[j] == q
        shift = np.max(np.abs(mf[:, j] - mc[:, j]) / sc[:, j])
        assert shift <= mean_tol, (name, q, shift)
        ratio = sf[:, j] / sc[:, j]
        assert np.all(np.abs(ratio - 1) <= SD_TOL), (name, q, ratio.min(), ratio.max())
        ec, ef = mc[:, j] - truth[q], mf[:, j] - truth[q]
        rmse_c, rmse_f = np.sqrt(np.mean(ec ** 2)), np.sqrt(np.mean(ef ** 2))
        assert abs(rmse_f / rmse_c - 1) <= rmse_tol, (name, q, rmse_f, rmse_c)
        covered_c += np.sum(np.abs(ec) <= 2 * sc[:, j])
        covered_f += np.sum(np.abs(ef) <= 2 * sf[:, j])
    # coverage pooled over the five outputs (module doc)
    samples = len(OUTPUTS) * keep.sum()
    cov_c, cov_f = covered_c / samples, covered_f / samples
    assert abs(cov_f - cov_c) <= COVERAGE_TOL, (name, cov_f, cov_c)


def test_loadcell_spike_inside_the_range_is_gated():
    """A spike of +5 N for one spindle period (inside the load-cell range, a
    plausible tip force) is refused by the load cell's gate: the force moves by
    less than its stated sd."""
    model, sim = _run()
    clean = _clean()
    t = sim.log.t_s
    k = int(np.searchsorted(t, sim.protocol.grind_start_s + 1.0))
    fc = sim.log.fcell_n.copy()
    fc[k:k + 12] += 5.0
    est = E.filter_arrays(sim.log._replace(fcell_n=fc), model, output_stride=STRIDE)
    assert clean.windows_gated == 0           # the clean log: no false refusal
    assert est.windows_gated >= 1 and est.windows_reopened == 0
    assert np.any(est.loadcell_status[k:k + 30] == U.SENSOR_GATED)
    i = est.output_index
    near = (i >= k) & (i < k + 200)
    move = np.abs(est.filtered.mean[near, 0] - clean.filtered.mean[near, 0])
    assert np.all(move <= clean.filtered.sd[near, 0]), move.max()


def _force_step(model):
    """A real tip-force step of +1 N with the knob locked: the load cell rises
    by the world's gain G, the truth by 1 N. Returns (estimate, true force, k)."""
    _, sim = _run()
    t = sim.log.t_s
    k = int(np.searchsorted(t, sim.protocol.grind_start_s + 1.0))
    step = np.where(np.arange(t.size) >= k, 1.0, 0.0)
    gain = float(_world().endoscope.force_gain)
    est = E.filter_arrays(sim.log._replace(fcell_n=sim.log.fcell_n + gain * step), model,
                          output_stride=STRIDE)
    return est, sim.truth.force_n + step, k


@functools.lru_cache(maxsize=None)
def _model_with(replacement: str):
    import tempfile
    from pathlib import Path

    text = default_model_path().read_text()
    old = "loadcell_gate_reopen_windows = { value = 8"
    assert old in text
    folder = Path(tempfile.mkdtemp(prefix="endostate-faults-"))
    path = folder / "model.toml"
    path.write_text(text.replace(old, replacement, 1))
    try:
        return load_model(path)
    finally:
        shutil.rmtree(folder)


def test_real_force_step_is_followed_after_the_gate_reopens():
    """Recovery rule: a lasting step is refused for loadcell_gate_reopen_windows
    windows (8, 96 ms), then followed; 0.3 s after the step the force is
    within 3 stated sds of the truth. With a gate that practically never
    reopens (10,000 windows) the same step is refused for the rest of the log."""
    model, sim = _run()
    est, truth, k = _force_step(model)
    assert est.windows_reopened >= 1
    i = est.output_index
    after = (est.t_s[i] >= est.t_s[k] + 0.3) & (est.t_s[i] <= sim.protocol.grind_end_s)
    err = est.filtered.mean[after, 0] - truth[i[after]]
    assert np.all(np.abs(err) <= 3 * est.filtered.sd[after, 0]), np.abs(err).max()
    never = _model_with("loadcell_gate_reopen_windows = { value = 10000")
    stuck, truth2, _ = _force_step(never)
    assert stuck.windows_reopened == 0 and stuck.windows_gated > 100
    err2 = stuck.filtered.mean[after, 0] - truth2[i[after]]
    assert np.median(np.abs(err2)) > 0.8    # the 1 N step never enters


def test_log_with_too_many_refused_samples_stops_with_one_line():
    model, sim = _run()
    fc = sim.log.fcell_n * 1000.0              # a load cell logged in mN
    with pytest.raises(EndostateInputError) as info:
        E.filter_arrays(sim.log._replace(fcell_n=fc), model)
    text = str(info.value)
    assert "\n" not in text and "column 'fcell_n'" in text and "max_refused_share" in text


def _locked_log(n=240):
    from endostate.io import SensorLog

    t = np.arange(n) / 1000.0
    delta = np.full(n, 5.77 * np.deg2rad(100.0)) + 1e-3 * np.arange(n)   # a slow ramp
    fcell = 0.3531 * delta - 0.02672 + 2.788 * 1.0                       # 1 N of tip force
    cam = np.full((n, 3), np.nan)
    cam[[30, 90, 150]] = [40.0, 60.0, 100.0]
    return SensorLog(t, delta, fcell, cam[:, 0], cam[:, 1], cam[:, 2])


def test_bridged_lvdt_is_interpolated_and_takes_its_samples_measurements_out():
    model, _ = _run()
    log = _locked_log()
    d = log.delta_mm.copy()
    d[100:103] = 1e12
    d[90] = -1e12                                  # under a camera fix
    prep = E.prepare_inputs(log._replace(delta_mm=d), E.model_params(model))
    u = prep.inputs.u
    np.testing.assert_allclose(np.asarray(u.delta_mm), log.delta_mm, atol=1e-12)  # linear: exact
    assert prep.lvdt_bridged == 4
    assert np.all(prep.flags[[90, 100, 101, 102]] & E.HEALTH_LVDT_BRIDGED)
    assert not np.isfinite(np.asarray(prep.inputs.ys[1])[90]).any()          # fix dropped
    assert np.all(np.abs(np.asarray(u.knob_step_mm)[1:] - 1e-3) < 1e-9)    # smoothing unharmed
    ends = np.flatnonzero(np.isfinite(np.asarray(prep.inputs.ys[0])[:, 0]))
    hit = ends[(ends >= 100)][0]                   # the window holding 100..102 is partial
    assert prep.flags[hit] & E.HEALTH_PARTIAL_WINDOW
    assert np.asarray(u.win_coverage)[hit] < 1.0


def test_one_bad_fix_of_three_is_refused_not_the_log():
    model, _ = _run()
    log = _locked_log()
    cx = log.cam_x_mm.copy()
    cx[150] = 1e12
    prep = E.prepare_inputs(log._replace(cam_x_mm=cx), E.model_params(model))
    assert prep.camera_refused == 1 and prep.flags[150] & E.HEALTH_CAMERA_REFUSED
    assert np.isfinite(np.asarray(prep.inputs.ys[1])[[30, 90]]).all()
    zero = log._replace(fcell_n=np.zeros(240))     # the load cell at 0 N throughout
    with pytest.raises(EndostateInputError, match=r"240 of 240 samples .* tip force below -0\.5"):
        E.prepare_inputs(zero, E.model_params(model))
