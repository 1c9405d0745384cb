"""Model files: the shipped file loads, and each kind of bad file gets one clear line."""

import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from endostate.errors import EndostateInputError
from endostate.params import default_model_path, load_model, uniform_psi

REPO = Path(__file__).resolve().parents[1]


def test_shipped_model_loads_with_design_values(model):
    e = model.endoscope
    assert e.n_links == 10
    assert float(e.link_length_mm) == 8.20 and float(e.ring_radius_mm) == 5.77
    np.testing.assert_allclose(e.stiffness_nmm_per_rad, 600.0)
    assert float(e.force_gain) == 2.788
    np.testing.assert_allclose(model.removal.chatter_lambda, [1.0, 0.9, 20.0])
    assert model.removal.n_harmonics == 3
    assert len(model.fingerprint) == 64


def test_top_level_models_file_is_the_shipped_one():
    assert (REPO / "models" / "pentax_es3801.toml").read_bytes() == default_model_path().read_bytes()


def _variant(tmp_path, old, new):
    text = default_model_path().read_text()
    olds, news = (old, new) if isinstance(old, tuple) else ((old,), (new,))
    for o, n in zip(olds, news):
        assert o in text, o
        text = text.replace(o, n, 1)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


BAD = [
    ("link_length_mm = { value = 8.20", "link_length_mm = { value = -8.20",
     r"bad\.toml: key 'endoscope\.link_length_mm': expected a value in \(0, 100\], got -8\.2"),
    ("n_links = { value = 10", "n_links = { value = 1",
     r"key 'endoscope\.n_links': expected a value in \[2, 50\], got 1"),
    ("force_gain = { value = 2.788", "force_gain = { value = \"big\"",
     r"key 'endoscope\.force_gain': expected a number"),
    ("n_links = { value = 10", "n_links = { value = 10.5",
     r"key 'endoscope\.n_links': expected an integer"),
    ("max_force_n =", "colour = { value = 1, unit = \"1\", source = \"x\" }\nmax_force_n =",
     r"unknown key 'endoscope\.colour'"),
    ("ring_radius_mm = { value = 5.77, unit = \"mm\"", "ring_radius_mm = { value = 5.77, unit = \"m\"",
     r"key 'endoscope\.ring_radius_mm': expected unit \"mm\""),
    ("joint_stiffness_nmm_per_rad = { value = 600.0", "joint_stiffness_nmm_per_rad = { value = [600.0, 600.0]",
     r"expected one number or 10 numbers"),
    ("[removal]", "[removals]", r"unknown section \[removals\]"),
]


def _refused_in_one_line(tmp_path, old, new, message):
    """The model file with ``old`` replaced by ``new`` is refused with one line matching
    ``message``."""
    with pytest.raises(EndostateInputError) as info:
        load_model(_variant(tmp_path, old, new))
    text = str(info.value)
    assert "\n" not in text and re.search(message, text), text


@pytest.mark.parametrize("old,new,message", BAD)
def test_bad_model_file_one_line(tmp_path, old, new, message):
    _refused_in_one_line(tmp_path, old, new, message)


def test_missing_key_named(tmp_path):
    text = "\n".join(line for line in default_model_path().read_text().splitlines()
                     if not line.startswith("force_gain"))
    path = tmp_path / "m.toml"
    path.write_text(text)
    with pytest.raises(EndostateInputError, match=r"m\.toml: missing key 'endoscope\.force_gain'"):
        load_model(path)


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(EndostateInputError, match="model file not found"):
        load_model(tmp_path / "nope.toml")
    bad = tmp_path / "x.toml"
    bad.write_text("[endoscope\n")
    with pytest.raises(EndostateInputError, match="not valid TOML"):
        load_model(bad)


def test_model_loads_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_model().endoscope.n_links == 10
    copy = tmp_path / "copy.toml"
    shutil.copy(default_model_path(), copy)
    assert load_model(copy).fingerprint == load_model().fingerprint


# --- bounds of every parameter (issue 9: values that made every output NaN) ---

BOUNDS = [
    ("sigma_kappa = { value = 0.0", "sigma_kappa = { value = -1000",
     r"key 'filter\.sigma_kappa': expected a value in \[-50, 50\], got -1000"),
    ("sigma_alpha = { value = 0.55", "sigma_alpha = { value = 1e300",
     r"key 'filter\.sigma_alpha': expected a value in \[0\.1, 3\], got 1e\+300"),
    ("sigma_kappa = { value = 0.0", "sigma_kappa = { value = -18.0",
     r"key 'filter\.sigma_kappa': expected n \+ kappa > 0 for the filter's state size n = 18"),
    (("sigma_alpha = { value = 0.55", "force_gain_rel_sd = { value = 0.0242"),
     ("sigma_alpha = { value = 2.0", "force_gain_rel_sd = { value = 0.15"),
     r"key 'filter\.force_gain_rel_sd': expected below 1 / sqrt\(n \+ lambda\) = 0\.1179"),
    ("n_links = { value = 10", "n_links = { value = 100000",
     r"key 'endoscope\.n_links': expected a value in \[2, 50\], got 100000"),
    ("camera_gate_prob = { value = 0.999", "camera_gate_prob = { value = 1.0",
     r"key 'filter\.camera_gate_prob': expected a value in \[0\.9, 1\)"),
    ("loadcell_gate_reopen_windows = { value = 8", "loadcell_gate_reopen_windows = { value = 0",
     r"key 'filter\.loadcell_gate_reopen_windows': expected a value in \[1, 10000\]"),
    ("lvdt_max_mm = { value = 30.0", "lvdt_max_mm = { value = -40.0",
     r"key 'plausibility\.lvdt_max_mm': expected above plausibility\.lvdt_min_mm"),
    ("lvdt_sd_mm = { value = 0.01", "lvdt_sd_mm = { value = 10.0",
     r"key 'filter\.lvdt_sd_mm': expected a value in \(0, 1\]"),
]


@pytest.mark.parametrize("old,new,message", BOUNDS)
def test_out_of_bounds_parameter_is_one_line_naming_key_and_range(tmp_path, old, new, message):
    _refused_in_one_line(tmp_path, old, new, message)


def test_every_parameter_has_bounds_and_the_shipped_values_lie_inside():
    from endostate.params import SCHEMA, Bounds

    doc = tomllib.loads(default_model_path().read_text())
    for section, spec in SCHEMA.items():
        for key, (_, _, check) in spec.items():
            assert isinstance(check, Bounds), f"{section}.{key} has no range"
            value = doc[section][key]["value"]
            for v in (value if isinstance(value, list) else [value]):
                assert check.holds(float(v)), (section, key, v, check.text())


def test_state_size_constant_matches_the_filter():
    from endostate.estimate.endoscope import N_EXTRA, N_POSE, initial_belief, model_params
    from endostate.params import FILTER_EXTRA_STATES, load_model

    assert N_EXTRA + N_POSE == FILTER_EXTRA_STATES
    model = load_model()
    mean, _ = initial_belief(model_params(model))
    assert mean.shape[0] == model.endoscope.n_links + FILTER_EXTRA_STATES


@pytest.mark.parametrize("old,new,key", [
    ("sigma_kappa = { value = 0.0", "sigma_kappa = { value = -1000", "filter.sigma_kappa"),
    ("sigma_alpha = { value = 0.55", "sigma_alpha = { value = 1e300", "filter.sigma_alpha"),
    ("n_links = { value = 10", "n_links = { value = 100000", "endoscope.n_links"),
])
def test_bad_model_file_cli_exit_2_one_line(tmp_path, capsys, old, new, key):
    from endostate.cli import main
    from endostate.io import SensorLog, write_log

    n = 100
    t = np.arange(n) / 1000.0
    log = tmp_path / "log.csv"
    write_log(SensorLog(t, np.full(n, 9.0), np.full(n, 3.2), *(np.full(n, np.nan),) * 3), log)
    out = tmp_path / "out.csv"
    assert main(["filter", str(log), "--model", str(_variant(tmp_path, old, new)),
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "bad.toml" in err and f"key '{key}'" in err, err
    assert not out.exists()


def test_uniform_psi_columns_sum_to_one():
    psi = np.asarray(uniform_psi(10))
    np.testing.assert_allclose(np.diag(psi), 0.0)
    np.testing.assert_allclose(psi.sum(axis=0), 1.0)
    with pytest.raises(ValueError):
        uniform_psi(1)


def _scope_text(n: int, corr=None, camera: bool = False, **change) -> str:
    """A [scope] section for n links (a valid one unless changed); camera: with the
    bench camera's calibration keys (and the (n + 6)^2 correlation)."""
    m = n + 2 + (4 if camera else 0)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(m, m))
    cov = a @ a.T + m * np.eye(m)
    sd = np.sqrt(np.diag(cov))
    r = cov / np.outer(sd, sd)
    np.fill_diagonal(r, 1.0)
    values = {"stiffness_log_mean": list(rng.normal(0, 0.05, n)),
              "stiffness_log_sd": list(0.01 * sd[:n]), "pose_discrepancy_mean_mm": [0.1, -0.05],
              "pose_discrepancy_sds_mm": list(0.02 * sd[n:n + 2]),
              "correlation": list(r.ravel()) if corr is None else corr}
    units = {"pose_discrepancy_mean_mm": "mm", "pose_discrepancy_sds_mm": "mm"}
    if camera:
        values.update(camera_offset_mm=[0.3, -0.2], camera_rotation_deg=0.2,
                      camera_scale_error=0.004, camera_offset_sds_mm=[0.08, 0.1],
                      camera_rotation_sd_deg=0.2, camera_scale_error_sd=0.0015)
        units.update(camera_offset_mm="mm", camera_offset_sds_mm="mm",
                     camera_rotation_deg="deg", camera_rotation_sd_deg="deg")
    values.update(change)

    def text(v):
        return [float(x) for x in v] if isinstance(v, list) else float(v)

    lines = ["", "[scope]"] + [f'{k} = {{ value = {text(v)}, unit = '
                               f'"{units.get(k, "1")}", source = "test" }}'
                               for k, v in values.items() if v is not None]
    return "\n".join(lines) + "\n"


def test_scope_section_sets_the_filters_compliance_and_discrepancy_prior(tmp_path):
    from endostate.estimate.endoscope import N_EXTRA, initial_belief, model_params
    base = load_model()
    n = base.endoscope.n_links
    path = tmp_path / "scoped.toml"
    path.write_text(default_model_path().read_text() + _scope_text(n))
    m = load_model(path)
    sd = np.sqrt(np.diag(np.asarray(m.scope.cov)))
    assert m.scope.mean.shape == (n + 2,) and np.allclose(np.asarray(m.scope.mean[n:]),
                                                          [0.1, -0.05])
    assert np.all(np.linalg.eigvalsh(np.asarray(m.scope.cov)) > 0) and sd.shape == (n + 2,)
    m0, P0 = (np.asarray(a) for a in initial_belief(model_params(m)))
    b0, B0 = (np.asarray(a) for a in initial_belief(model_params(base)))
    np.testing.assert_allclose(m0[N_EXTRA:], np.asarray(m.scope.mean))
    np.testing.assert_allclose(P0[N_EXTRA:, N_EXTRA:], np.asarray(m.scope.cov))
    # the other states keep the [filter] priors, uncorrelated with (c, d)
    np.testing.assert_array_equal(m0[:N_EXTRA], b0[:N_EXTRA])
    np.testing.assert_array_equal(P0[:N_EXTRA], np.hstack([B0[:N_EXTRA, :N_EXTRA],
                                                           np.zeros((N_EXTRA, n + 2))]))
    assert base.scope is None
    # with the bench camera's calibration: (c, d, k), k after d, the state 4 longer
    path.write_text(default_model_path().read_text() + _scope_text(n, camera=True))
    m = load_model(path)
    assert m.scope.mean.shape == (n + 6,)
    np.testing.assert_allclose(np.asarray(m.scope.mean[n + 2:]), [0.3, -0.2, 0.2, 0.004])
    np.testing.assert_allclose(np.sqrt(np.diag(np.asarray(m.scope.cov)))[n + 2:],
                               [0.08, 0.1, 0.2, 0.0015])
    m0, P0 = (np.asarray(a) for a in initial_belief(model_params(m)))
    assert m0.shape == (N_EXTRA + n + 6,)
    np.testing.assert_allclose(P0[N_EXTRA:, N_EXTRA:], np.asarray(m.scope.cov))


@pytest.mark.parametrize("change, message", [
    ({"stiffness_log_mean": [0.0] * 3}, "scope.stiffness_log_mean': expected 10 numbers"),
    ({"pose_discrepancy_sds_mm": [0.1]}, "scope.pose_discrepancy_sds_mm': expected 2 numbers"),
    ({"correlation": [1.0] * 5}, "scope.correlation': expected 144 numbers"),
    ({"correlation": list(np.eye(12).ravel() + np.eye(12, k=1).ravel() * 0.5)},
     "expected a symmetric matrix"),
    ({"correlation": list(np.ones(144))}, "expected a positive definite matrix"),
    ({"stiffness_log_sd": [0.0] * 10}, "expected a value in (0, 1]"),
    ({"pose_discrepancy_mean_mm": None}, "missing key 'scope.pose_discrepancy_mean_mm'"),
    ({"camera": True, "camera_scale_error": None}, "missing key 'scope.camera_scale_error'"),
    ({"camera": True, "correlation": list(np.eye(12).ravel())},
     "scope.correlation': expected 256 numbers ((n_links + 6)^2: with the camera keys)"),
    ({"camera": True, "camera_offset_mm": [0.1]}, "scope.camera_offset_mm': expected 2 numbers"),
    ({"camera": True, "camera_rotation_deg": 45.0}, "scope.camera_rotation_deg"),
], ids=["mean-length", "sd-length", "corr-length", "asymmetric", "singular", "zero-sd",
        "missing", "camera-partial", "camera-corr", "camera-offset", "camera-rotation"])
def test_bad_scope_section_is_one_line(tmp_path, capsys, change, message):
    from endostate import cli
    path = tmp_path / "bad.toml"
    path.write_text(default_model_path().read_text() + _scope_text(10, **change))
    with pytest.raises(EndostateInputError, match=re.escape(message)):
        load_model(path)
    log = tmp_path / "log.csv"
    log.write_text("t_s,delta_mm,fcell_n\n0,0,3\n0.001,0,3\n")
    assert cli.main(["filter", str(log), "--model", str(path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err
