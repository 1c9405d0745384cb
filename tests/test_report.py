"""The calibration report: every section of issue 5 item 1 is there and every figure renders.

One small synthetic campaign (4 short runs, 2 batches) is calibrated with short
chains (the report does not judge the sampler; it reports on it) and reported
once for the module.
"""

from __future__ import annotations

import base64
import io
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest

from endostate.report import build_report
from endostate.report.trust import (correlated_pairs, flags, predictive_pit, prior_ratios)

SECTIONS = {"intro", "runs", "energy", "mass", "posterior", "pairs", "diagnostics", "trust"}


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.imgs, self.section_ids, self.h2, self.external = [], [], [], []
        self._in_h2 = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag == "section":
            self.section_ids.append(a.get("id"))
        if tag == "h2":
            self._in_h2 = True
            self.h2.append("")
        if tag in ("link", "script", "iframe") or (
                tag == "img" and not a.get("src", "").startswith("data:")):
            self.external.append(tag)

    def handle_endtag(self, tag):
        if tag == "h2":
            self._in_h2 = False

    def handle_data(self, data):
        if self._in_h2:
            self.h2[-1] += data


def parse_page(path) -> _Page:
    p = _Page()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def check_images(page: _Page) -> None:
    """Every <img> is an embedded PNG whose data decode to a picture."""
    from PIL import Image

    assert page.imgs
    for src in page.imgs:
        head, _, data = src.partition(",")
        assert head == "data:image/png;base64"
        raw = base64.b64decode(data, validate=True)
        assert raw[:8] == b"\x89PNG\r\n\x1a\n"
        with Image.open(io.BytesIO(raw)) as img:
            img.load()
            assert img.size[0] > 50 and img.size[1] > 50


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    from endostate.calibrate.fit import calibrate_campaign
    from endostate.sim.world import WorldConfig, simulate_campaign

    root = tmp_path_factory.mktemp("report")
    camp = root / "camp"
    simulate_campaign(camp, n_runs=4, n_batches=2, seed=11,
                      config=WorldConfig(duration_scale=0.2), progress=False)
    post = root / "posterior.nc"
    calibrate_campaign(camp, out=post, chains=2, draws=100, warmup=100, progress=False)
    out = root / "rep"
    page = build_report(camp, posterior=post, out=out, detail_runs=1, progress=False)
    return camp, post, out, page


def test_report_has_every_section_and_figure(reported):
    _, _, out, page = reported
    assert page == out / "report.html"
    p = parse_page(page)
    assert set(p.section_ids) == SECTIONS
    assert len(p.h2) == len(SECTIONS) and all(h.strip() for h in p.h2)
    assert not p.external  # self-contained: no linked file, script or remote image
    # force grid, angle grid, one detail run, energy, mass, marginals, pairs
    assert len(p.imgs) == 7
    check_images(p)
    text = page.read_text(encoding="utf-8")
    for phrase in ("2-sd band", "90 % predictive interval", "prior", "R-hat", "What to trust"):
        assert phrase in text
    assert page.stat().st_size < 3_000_000


def test_report_predictions_match_predict(reported):
    """The report's table is the one `endostate predict` writes for the same seed."""
    from endostate.calibrate.predict import predict_campaign

    camp, post, out, _ = reported
    mine = pd.read_csv(out / "predictions.csv")
    theirs = predict_campaign(camp, post, out=out / "predict_check.csv")
    assert list(mine.columns) == list(theirs.columns)
    assert (mine["run_id"].astype(str) == theirs["run_id"].astype(str)).all()
    num = [c for c in mine.columns if c not in ("run_id", "flag")]
    assert (mine["flag"].astype("string").fillna("") == theirs["flag"]).all()
    np.testing.assert_allclose(mine[num].to_numpy(), theirs[num].to_numpy(), rtol=1e-9)
    summary = (out / "summary.md").read_text()
    assert "## What to trust" in summary and "## Predictions (mg)" in summary


def test_report_uses_campaign_posterior_by_default(reported, tmp_path):
    """posterior=None takes CAMPAIGN/posterior.nc when it exists (no recalibration)."""
    import shutil

    camp, post, _, _ = reported
    shutil.copy(post, camp / "posterior.nc")
    try:
        page = build_report(camp, out=tmp_path / "again", detail_runs=0, progress=False)
    finally:
        (camp / "posterior.nc").unlink()
    text = page.read_text(encoding="utf-8")
    assert str(camp / "posterior.nc") in text and "calibrated now" not in text
    assert len(parse_page(page).imgs) == 6


# --- "what to trust" rules ---------------------------------------------------------

def _draws(r: float, n: int = 4000, seed: int = 0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=n)
    b = r * a + np.sqrt(1 - r * r) * rng.normal(size=n)
    return a, b


def test_correlated_pairs_threshold():
    a, b = _draws(0.95)
    c, _ = _draws(0.0, seed=1)
    post = {"beta_1_deg": a, "beta_2_deg": b, "x": c}
    pairs = correlated_pairs(post, 0.8)
    assert [(p[0], p[1]) for p in pairs] == [("beta_1_deg", "beta_2_deg")]
    assert pairs[0][2] == pytest.approx(0.95, abs=0.01)  # sd of r at n = 4000: ~0.002
    # positive parameters are correlated on the log scale
    post = {"kappa_pop_mg_per_j": np.exp(a), "sigma_run": np.exp(b)}
    assert len(correlated_pairs(post, 0.8)) == 1


def test_prior_ratio_and_pit_and_flags():
    rng = np.random.default_rng(2)
    prior = {"beta_1_deg": rng.normal(92.5, 5.0, 4000), "sigma_run": np.exp(rng.normal(0, 0.5, 4000))}
    post = {"beta_1_deg": rng.normal(92.5, 4.9, 4000), "sigma_run": np.exp(rng.normal(0, 0.1, 4000))}
    ratios = prior_ratios(post, prior)
    assert ratios["beta_1_deg"] == pytest.approx(0.98, abs=0.05)
    assert ratios["sigma_run"] == pytest.approx(0.2, abs=0.02)
    draws = rng.normal(10.0, 1.0, size=(4000, 3))
    measured = np.array([10.0, 14.0, np.nan])  # 14 is 4 sd out: PIT ~ 3e-5 above 1
    pit = predictive_pit(draws, measured)
    assert pit[0] == pytest.approx(0.5, abs=0.03) and pit[1] > 0.995 and np.isnan(pit[2])
    runs = pd.DataFrame({"run_id": ["a", "b", "c"], "measured_mg": measured, "pit": pit,
                         "in_calibration": [True, False, False]})
    found = flags(post, prior, runs, ["1 divergent transition(s): ..."])
    kinds = [f.kind for f in found if f.warning]
    assert kinds.count("prior") == 1 and kinds.count("fit") == 1 and kinds.count("sampler") == 1
    assert "run b" in next(f.text for f in found if f.kind == "fit")
    clean = flags(post, post, runs.iloc[:1], [])
    assert not [f for f in clean if f.warning and f.kind != "prior"]
