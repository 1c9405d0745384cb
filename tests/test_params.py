"""Model files: the shipped file loads, and each kind of bad file gets one clear line."""

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from endostate.errors import EndostateInputError
from endostate.params import default_model_path, load_model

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
    assert old in text, old
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    return path


BAD = [
    ("link_length_mm = { value = 8.20", "link_length_mm = { value = -8.20",
     r"bad\.toml: key 'endoscope\.link_length_mm': expected a positive value"),
    ("n_links = { value = 10", "n_links = { value = 1",
     r"key 'endoscope\.n_links': expected at least 2"),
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


@pytest.mark.parametrize("old,new,message", BAD)
def test_bad_model_file_one_line(tmp_path, old, new, message):
    with pytest.raises(EndostateInputError) as info:
        load_model(_variant(tmp_path, old, new))
    text = str(info.value)
    assert "\n" not in text and re.search(message, text), text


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
