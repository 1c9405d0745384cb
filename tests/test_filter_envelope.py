"""benchmarks/filter_envelope.py at CI size: the cases reach the world, the table is written."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import filter_envelope  # noqa: E402


def test_each_case_moves_only_its_own_levels():
    base = filter_envelope.cases(["none"])[0][1]
    for name, config in filter_envelope.cases(list(filter_envelope.ENVELOPE)):
        fields = filter_envelope.ENVELOPE[name][0]
        changed = {f for f in config._fields if getattr(config, f) != getattr(base, f)}
        assert changed == set(fields), name
        assert all(getattr(config, f) == v for f, v in fields.items())


def test_unknown_case_stops_with_one_line():
    with pytest.raises(SystemExit, match="unknown case 'lvdt'; expected one of none, "):
        filter_envelope.cases(["none", "lvdt"])


def test_small_study_writes_one_row_per_case_and_camera(tmp_path, capsys):
    out = tmp_path / "rows.json"
    assert filter_envelope.main(["--seeds", "3", "--cases", "none", "lvdt_noise",
                                 "--duration-scale", "0.1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [(r["scenario"], r["camera"]) for r in rows] == [
        ("none", True), ("none", False), ("lvdt_noise", True), ("lvdt_noise", False)]
    for r in rows:
        assert all(0.0 <= r[k] <= 1.0 for k in r if k.startswith("cov_"))
        assert r["nees5_lo"] < 1.0 < r["nees5_hi"]
    # a noisier LVDT than the model file states: the same run, a larger angle error
    # (the filter's bend comes from the reading; the camera's fixes are the same draws)
    assert rows[2]["rmse_ang_deg"] > rows[0]["rmse_ang_deg"]
    assert "lvdt_noise: LVDT noise 0.015 mm" in capsys.readouterr().out
