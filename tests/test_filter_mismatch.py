"""benchmarks/filter_mismatch.py, small: the calibrated study (--calibrate) filters each
world's runs with the model file calibrate-sensors writes from that world's session
(endostate.validation.bench); so does the coverage study's --calibrate, tested here too,
where the session's pose calibration is already compiled.

The scripts are imported from their paths (they are not part of the package); also
benchmarks/camera_check.py's per-world chi-square.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from scipy.stats import chi2

import endostate.validation.coverage as cov
from endostate.estimate.sensors import CAMERA_CALIBRATION_LEVEL
from endostate.params import load_model
from endostate.sim.world import MISMATCHES, WorldConfig, with_mismatch
from endostate.validation.bench import calibrated_world_model, has_scope


def _script(name: str):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fm = _script("filter_mismatch")
camera_check = _script("camera_check")

SEED = 100
CAMERA_SEED = 102


@pytest.fixture(scope="module")
def model():
    return load_model()


def test_calibrated_model_is_the_worlds_scope(model):
    m, cal = calibrated_world_model(SEED, model, WorldConfig())
    assert has_scope(cal) and m.scope is not None and m.name.endswith("_calibrated")
    # the world's gains, not the model file's (this world's G is 3-5 % off)
    assert abs(float(m.endoscope.force_gain) / float(model.endoscope.force_gain) - 1) > 0.01
    # joint friction: the session's fixes disagree with the chain, no [scope]
    config = WorldConfig()._replace(**MISMATCHES["joint_friction"].fields)
    m, cal = calibrated_world_model(SEED, model, config)
    assert not has_scope(cal) and m.scope is None


def test_calibrated_study_rows(model):
    cases = fm.mismatch_cases(["none"], duration_scale=0.1)
    quiet = dict(log=lambda *a, **k: None)
    plain = fm.study_worlds(cases, [SEED], model, 50, "ukf_filtered", **quiet)
    cal = fm.study_worlds(cases, [SEED], model, 50, "ukf_filtered", calibrate=True, **quiet)
    assert [r["camera"] for r in cal] == [True, False]
    assert all(r["calibrated"] and r["worlds_with_scope"] == 1 for r in cal)
    assert not any(r["calibrated"] for r in plain)
    # the calibrated gains cut this world's force error (G 3-5 % off) several-fold
    for p, c in zip(plain, cal):
        assert c["rmse_force_n"] < 0.5 * p["rmse_force_n"]


def test_calibrated_runs_take_the_bench_cameras_calibration(model):
    # camera_calibration world 102: the camera reads the tip 0.7 mm off (offset (0.60,
    # -0.36) mm, 0.19 deg about the base, +0.2 % scale). The session's pose calibration
    # measures that calibration and the runs carry it (the scope prior 4 longer), so the
    # tip with the camera is well inside the camera's own error and inside 2 of its
    # stated sds (this 3.5 s run, 70 outputs: tip 0.35 mm, x and y 0.97 and 0.99 with
    # the session's camera target log; 0.36 mm, 0.99 and 0.99 without); on the code
    # before the bench camera's calibration (no [scope]: the bench read the camera's
    # error as the mechanics'), tip 0.99 mm, x and y 0.10 and 0.06.
    config = with_mismatch(WorldConfig(duration_scale=0.1), "camera_calibration")
    # the bench wrote the camera's calibration (k: the scope prior's shape, tests/test_sensors.py)
    (seed, stat, written, _), = camera_check.camera_chi2([CAMERA_SEED], config, model)
    assert written and stat > chi2.ppf(CAMERA_CALIBRATION_LEVEL, 4), stat
    rows = fm.study_worlds([("camera_calibration", config)], [CAMERA_SEED], model, 50,
                           "ukf_filtered", calibrate=True, log=lambda *a, **k: None)
    on = rows[0]
    assert on["camera"] and on["rmse_pos_mm"] < 0.45, on
    assert on["cov_tip_x_mm"] >= 0.9 and on["cov_tip_y_mm"] >= 0.9, on


def test_coverage_replication_takes_its_worlds_calibration():
    # endostate coverage --calibrate: the replication's run is filtered with the model
    # file its own world's session gives (the same world: the session's calibrated
    # gains cut this run's force error, the paper estimator's here (no filter to
    # compile): 0.222 -> 0.144 N; its tip angle reads the LVDT alone and does not move)
    config = cov.FilterCheckConfig(duration_scale=0.1, method="paper")
    plain = cov.filter_replication(3, 3, config)
    cal = cov.filter_replication(3, 3, config._replace(calibrate=True))
    assert plain["scope"] is None and plain["model"] == "pentax_es3801"
    assert cal["scope"] is True and cal["model"] == "pentax_es3801_calibrated"
    assert cal["samples"] == plain["samples"] and cal["config"]["calibrate"]
    pq, cq = plain["quantities"], cal["quantities"]
    assert cq["force_n"]["rmse"] < 0.8 * pq["force_n"]["rmse"], (pq, cq)
    assert cq["tip_theta_deg"]["rmse"] == pytest.approx(pq["tip_theta_deg"]["rmse"])
