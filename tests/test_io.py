"""Log and campaign I/O (DESIGN 7): round trips, and one clear line for each bad input."""

import re

import numpy as np
import pandas as pd
import pytest

from endostate import io
from endostate.cli import main
from endostate.errors import EndostateInputError


def good_log_frame(n=50, camera=True):
    t = np.arange(n) * 1e-3
    df = pd.DataFrame({"t_s": t, "delta_mm": 9.0 + 0.01 * np.arange(n),
                       "fcell_n": 3.2 + 0.001 * np.arange(n)})
    if camera:
        cam = np.full(n, np.nan)
        cam[::10] = 50.0
        df["cam_x_mm"], df["cam_y_mm"], df["cam_theta_deg"] = cam, cam, cam
    return df


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_log_round_trip(tmp_path, suffix):
    df = good_log_frame()
    path = io.write_table(df, tmp_path / f"log{suffix}")
    log = io.read_log(path)
    np.testing.assert_array_equal(log.t_s, df["t_s"])
    assert log.has_camera.sum() == 5 and log.camera.shape == (50, 3)
    io.write_log(log, tmp_path / f"again{suffix}")
    np.testing.assert_array_equal(io.read_log(tmp_path / f"again{suffix}").delta_mm, log.delta_mm)


def test_log_without_camera_columns(tmp_path):
    path = io.write_table(good_log_frame(camera=False), tmp_path / "log.csv")
    assert not io.read_log(path).has_camera.any()


def _bad_csv(tmp_path, mutate):
    path = tmp_path / "bad.csv"
    text = good_log_frame().to_csv(index=False)
    path.write_text(mutate(text))
    return path


def _replace_line(text, k, f):
    lines = text.splitlines()
    lines[k] = f(lines[k])
    return "\n".join(lines) + "\n"


BAD_LOGS = {
    "missing column": (lambda s: s.replace("fcell_n", "force"), r"missing column 'fcell_n'"),
    "time backwards": (lambda s: _replace_line(s, 5, lambda l: "0.001" + l[l.index(","):]),
                       r"row 5, column 't_s': time must increase"),
    "text in number": (lambda s: _replace_line(s, 3, lambda l: l.replace(l.split(",")[1], "abc", 1)),
                       r"row 3, column 'delta_mm': expected a number, got 'abc'"),
    "empty file": (lambda s: "", r"empty file"),
    "header only": (lambda s: s.splitlines()[0] + "\n", r"no data rows"),
    "nan in required": (lambda s: _replace_line(s, 7, lambda l: ",".join(
        [p if i != 2 else "" for i, p in enumerate(l.split(","))])),
                        r"row 7, column 'fcell_n': missing value"),
}


@pytest.mark.parametrize("case", sorted(BAD_LOGS))
def test_bad_log_one_line_from_library_and_cli(tmp_path, capsys, case):
    mutate, message = BAD_LOGS[case]
    path = _bad_csv(tmp_path, mutate)
    with pytest.raises(EndostateInputError) as info:
        io.read_log(path)
    assert re.search(message, str(info.value)), str(info.value)
    out = tmp_path / "out.csv"
    assert main(["filter", str(path), "--method", "paper", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "bad.csv" in err and re.search(message, err), err
    assert not out.exists() and not list(tmp_path.glob(".out.csv*"))


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    path = tmp_path / "t.csv"
    io.write_table(pd.DataFrame({"a": [1]}), path)
    before = path.read_bytes()

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with io.atomic_path(path) as tmp:
            tmp.write_text("half")
            raise Boom
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]


def make_campaign(root, n=3, overrides=None):
    (root / "logs").mkdir(parents=True)
    rows = []
    for i in range(n):
        io.write_table(good_log_frame(), root / "logs" / f"r{i}.csv")
        rows.append({"run_id": f"r{i}", "batch": "b1", "log": f"logs/r{i}.csv",
                     "spindle_rpm": 5000, "tool_diameter_mm": 3.0, "grind_start_s": 0.01,
                     "grind_end_s": 0.04, "mass_before_g": 75.0, "mass_after_g": 74.999})
    runs = pd.DataFrame(rows).astype(object)
    for (row, col), value in (overrides or {}).items():
        runs.loc[row, col] = value
    runs.to_csv(root / "runs.csv", index=False)
    return root


def test_campaign_reads(tmp_path):
    root = make_campaign(tmp_path / "c")
    c = io.read_campaign(root)
    assert list(c.runs["run_id"]) == ["r0", "r1", "r2"] and len(c.weighed) == 3
    assert c.log_path("r1") == root / "logs" / "r1.csv"


def test_campaign_run_to_predict_has_no_weighings(tmp_path):
    root = make_campaign(tmp_path / "c", overrides={(2, "mass_before_g"): np.nan, (2, "mass_after_g"): np.nan})
    assert len(io.read_campaign(root).weighed) == 2


BAD_CAMPAIGNS = {
    "missing log": ({(1, "log"): "logs/missing.csv"}, r"row 2, run 'r1': log file 'logs/missing.csv' not found"),
    "mass after above before": ({(0, "mass_after_g"): 75.1}, r"row 1, run 'r0': mass_after_g \(75.1\) is above"),
    "one weighing": ({(0, "mass_after_g"): np.nan}, r"row 1: give both mass_before_g and mass_after_g"),
    "text in rpm": ({(2, "spindle_rpm"): "fast"}, r"row 3, column 'spindle_rpm': expected a number"),
    "duplicate id": ({(2, "run_id"): "r0"}, r"row 3, column 'run_id': duplicate run id 'r0'"),
    "window reversed": ({(0, "grind_end_s"): 0.0}, r"row 1: grind_end_s"),
}


@pytest.mark.parametrize("case", sorted(BAD_CAMPAIGNS))
def test_bad_campaign_one_line(tmp_path, case):
    overrides, message = BAD_CAMPAIGNS[case]
    root = make_campaign(tmp_path / "c", overrides=overrides)
    with pytest.raises(EndostateInputError) as info:
        io.read_campaign(root)
    text = str(info.value)
    assert "\n" not in text and "runs.csv" in text and re.search(message, text), text


def test_campaign_missing_column_and_folder(tmp_path):
    root = make_campaign(tmp_path / "c")
    pd.read_csv(root / "runs.csv").drop(columns="batch").to_csv(root / "runs.csv", index=False)
    with pytest.raises(EndostateInputError, match=r"missing column 'batch'"):
        io.read_campaign(root)
    with pytest.raises(EndostateInputError, match="campaign folder not found"):
        io.read_campaign(tmp_path / "nowhere")
