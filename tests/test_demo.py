"""`endostate demo` in its reduced CI mode: the whole chain runs and writes its report."""

from __future__ import annotations

import numpy as np

from endostate.demo import run_demo


def test_quick_demo_runs_and_reports(tmp_path):
    from test_report import SECTIONS, check_images, parse_page

    s = run_demo(out=tmp_path / "demo", quick=True, seed=1, progress=False)
    out = tmp_path / "demo"
    for name in ("report.html", "summary.md", "predictions.csv", "posterior.nc",
                 "campaign/runs.csv"):
        assert (out / name).is_file(), name
    page = parse_page(out / "report.html")
    assert set(page.section_ids) == SECTIONS
    check_images(page)
    # quick mode: 6 runs in 2 batches, calibrated on the first, the second held out
    assert (s.runs, s.calibrated_on, s.held_out) == (6, 3, 3)
    assert np.isfinite(s.mape_held_out) and s.mape_held_out >= 0
    assert 0.0 <= s.coverage50_held_out <= s.coverage90_held_out <= 1.0
    assert "held-out runs" in s.format() and str(out / "report.html") in s.format()
