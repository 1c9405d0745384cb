"""The calibration report and the coverage page: every section is there, with its numbers.

One small synthetic campaign (4 short runs, 2 batches) is calibrated with short
chains (the report does not judge the sampler; it reports on it) and reported
once for the module, through the same steps as ``build_report`` (inputs, data,
page), so each section's test can compare the page with the data it was made
from. The coverage page is made from hand-written replication records (no
study is run).
"""

from __future__ import annotations

import base64
import io
import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import jinja2
import numpy as np
import pandas as pd
import pytest

from endostate.cli import main
from endostate.errors import EndostateInputError
from endostate.params import load_model
from endostate.report import Section, build_report, mape, predictive_draws, render_page
from endostate.report.build import load_inputs, write_report
from endostate.report.data import plot_method_of, report_data
from endostate.report.predictive import new_batch_draws
from endostate.report.page import fmt, pct
from endostate.report.sections import REPORT_SECTIONS, summary_markdown
from endostate.report.trust import (correlated_pairs, flags, new_batch_cost, new_batch_flag,
                                    predictive_pit, prior_ratios)

# one worker runs this module: its module-scoped fixtures are built once, not once
# a worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("report")

SECTIONS = {"intro", "runs", "energy", "mass", "posterior", "pairs", "diagnostics", "trust"}
#: The headings of the report's sections before the templates (read from the page
#: the f-string build_report wrote): the page must keep them.
HEADINGS = ["About this report", "Filtered runs: tip pose and force",
            "Where the grinding energy went", "Predicted against measured removed mass",
            "What the data taught the model: prior against posterior",
            "How the parameters depend on each other", "Sampler diagnostics", "What to trust"]
COVERAGE_HEADINGS = ["What this page checks", "Coverage of central intervals",
                     "Rank uniformity (simulation-based calibration)", "Coverage per parameter",
                     "Filter: 2-sd coverage and NEES", "Sampler diagnostics over the replications",
                     "Failed replications"]


class _Page(HTMLParser):
    """Sections of a page: per id its heading, text, images and table rows."""

    def __init__(self):
        super().__init__()
        self.imgs, self.section_ids, self.h2, self.external = [], [], [], []
        self.sections: dict[str, dict] = {}
        self._in_h2 = False
        self._cur = None
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
            if self._cur is not None:
                self._cur["imgs"] += 1
        if tag == "section":
            self.section_ids.append(a.get("id"))
            self._cur = self.sections[a.get("id")] = {"text": "", "imgs": 0, "rows": [],
                                                      "warn": 0}
        if tag == "h2":
            self._in_h2 = True
            self.h2.append("")
        if tag == "tr" and self._cur is not None:
            self._cur["rows"].append([])
        if tag in ("td", "th"):
            self._cell = ""
        if tag == "span" and a.get("class") == "warn" and self._cur is not None:
            self._cur["warn"] += 1
        if tag in ("link", "script", "iframe") or (
                tag == "img" and not a.get("src", "").startswith("data:")):
            self.external.append(tag)

    def handle_endtag(self, tag):
        if tag == "h2":
            self._in_h2 = False
        if tag == "section":
            self._cur = None
        if tag in ("td", "th") and self._cur is not None:
            self._cur["rows"][-1].append(self._cell)
            self._cell = None

    def handle_data(self, data):
        if self._in_h2:
            self.h2[-1] += data
        if self._cell is not None:
            self._cell += data
        if self._cur is not None:
            self._cur["text"] += data


def parse_page(path) -> _Page:
    p = _Page()
    p.feed(Path(path).read_text(encoding="utf-8"))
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


def _text(s: str) -> str:
    return " ".join(s.split())


def check_tables(section: Section, found: dict) -> None:
    """Every Table of the section's data is on the page, cell by cell (header first)."""
    tables = [v for v in section.data.values() if hasattr(v, "cells")]
    rows = found["rows"]
    at = 0
    for t in tables:
        want = [t.header] + t.cells()
        got = rows[at:at + len(want)]
        assert got == want, section.anchor
        at += len(want)
    assert at == len(rows), section.anchor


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
    from endostate.io import read_campaign

    c = read_campaign(camp)
    model = load_model()
    inp = load_inputs(c, model, post, progress=False)
    pred = predictive_draws(inp.features, inp.idata, inp.attrs,
                            float(model.removal.scale_resolution_g), seed=0)
    cmp = new_batch_draws(inp.features, inp.idata, inp.attrs,
                          float(model.removal.scale_resolution_g), seed=0)
    data = report_data(c, inp.idata, inp.attrs, inp.features, inp.views, pred, inp.posterior,
                       inp.plot_method, inp.notes, detail_runs=1, new_batch=cmp)
    out = root / "rep"
    page = write_report(data, out)
    sections = {s.anchor: s for s in (make(data) for make in REPORT_SECTIONS)}
    return camp, post, out, page, data, sections, parse_page(page)


def test_report_has_every_section_and_figure(reported):
    _, _, out, page, _, _, p = reported
    assert page == out / "report.html"
    assert p.section_ids == [make.__name__.removesuffix("_section") for make in REPORT_SECTIONS]
    assert set(p.section_ids) == SECTIONS
    assert [h.strip() for h in p.h2] == HEADINGS
    assert not p.external  # self-contained: no linked file, script or remote image
    # force grid, angle grid, one detail run, energy, mass, marginals, pairs
    assert len(p.imgs) == 7
    check_images(p)
    assert page.stat().st_size < 3_000_000


def test_section_intro(reported):
    camp, post, _, _, d, sec, p = reported
    text = _text(p.sections["intro"]["text"])
    s = d.stats
    assert f"campaign: {camp} ({s.runs} runs in {s.batches} batches; {s.weighed} weighed)" in text
    assert (s.runs, s.batches, s.weighed) == (4, 2, 4)
    assert f"posterior: {post}; {s.calibrated_on} runs in the calibration; 2 chains x 100 draws" \
        in text
    assert f"filter of the run figures: '{d.plot_method}'" in text
    assert f"what to trust: {sum(f.warning for f in d.flags)} warning(s)" in text
    assert "2-sd band" in text and "kappa" in text


def test_section_runs(reported):
    _, _, _, _, d, sec, p = reported
    found = p.sections["runs"]
    assert found["imgs"] == 2 + len(d.detail) == 3
    check_tables(sec["runs"], found)
    table = sec["runs"].data["table"].frame
    assert list(table["run"]) == [v.run_id for v in d.views]
    assert list(table["camera fixes"]) == [v.summary["fixes"] for v in d.views]
    v = d.views[d.detail[0]]
    assert f"Run {v.run_id} ({v.batch}) in detail." in found["text"]


def test_section_energy(reported):
    _, _, _, _, d, sec, p = reported
    found = p.sections["energy"]
    assert found["imgs"] == 1
    check_tables(sec["energy"], found)
    tab = sec["energy"].data["table"].frame
    # the parts add up to E_tot (DESIGN 5), per draw, where the transmission loss is >= 0
    parts = sum(d.energy.values())
    ok = d.predictive.e_t_j >= 0
    assert ok.mean() > 0.5
    np.testing.assert_allclose(parts[ok], np.maximum(d.predictive.e_tot_j, 0)[ok], rtol=1e-9,
                               atol=1e-9)
    np.testing.assert_allclose(tab["E_tot mean (J)"], np.maximum(d.predictive.e_tot_j, 0).mean(0))
    assert "the paper's Fig. 15" in found["text"]


def test_section_mass(reported):
    _, _, _, _, d, sec, p = reported
    found = p.sections["mass"]
    text = _text(found["text"])
    s = d.stats
    assert found["imgs"] == 1
    check_tables(sec["mass"], found)
    assert (f"calibration runs {pct(s.mape_calibrated)}, held-out runs {pct(s.mape_held_out)}; "
            f"the paper's model with Table 3's printed numbers (their units are unclear: not a "
            f"baseline) {pct(s.mape_paper)}") in text
    assert (f"calibration runs {pct(s.cover90_calibrated)}, held-out runs "
            f"{pct(s.cover90_held_out)}") in text
    r = d.runs
    cal = r["in_calibration"].to_numpy()
    assert s.mape_calibrated == pytest.approx(mape(r["measured_mg"][cal], r["mass_q50_mg"][cal]))
    assert "90 % predictive interval" in text


def test_section_posterior(reported):
    _, _, _, _, d, sec, p = reported
    found = p.sections["posterior"]
    assert found["imgs"] == 1
    check_tables(sec["posterior"], found)
    tab = sec["posterior"].data["table"].frame
    assert list(tab["parameter"]) == list(d.post)
    assert tab["q50"].iloc[0] == pytest.approx(np.quantile(d.post["kappa_pop_mg_per_j"], 0.5))
    assert "prior" in found["text"] and "sd_ratio" in found["text"]


def test_section_pairs(reported):
    _, _, _, _, d, sec, p = reported
    found = p.sections["pairs"]
    assert found["imgs"] == 1 and not found["rows"]
    assert "|r| > 0.8" in found["text"]


def test_section_diagnostics(reported):
    _, _, _, _, d, sec, p = reported
    found = p.sections["diagnostics"]
    check_tables(sec["diagnostics"], found)
    text = _text(found["text"])
    assert f"divergent transitions: {d.sampler.divergences}" in text
    assert "E-BFMI per chain: " + ", ".join(f"{b:.3f}" for b in d.sampler.bfmi) in text
    assert len(d.sampler.bfmi) == 2 and "R-hat" in text


def test_section_trust(reported):
    _, _, _, _, d, sec, p = reported
    found = p.sections["trust"]
    text = _text(found["text"])
    assert found["warn"] == sum(f.warning for f in d.flags)
    for f in d.flags:
        assert _text(f"{'warning' if f.warning else 'ok'} ({f.kind}): {f.text}") in text
    assert any(not f.warning for f in d.flags) or found["warn"]


def test_section_trust_states_the_new_batch_cost(reported):
    """The new-batch statement's numbers come from the posterior through the one
    predictive: recomputed here from the posterior file and the cached features."""
    from endostate.calibrate.features import campaign_features
    from endostate.calibrate.predict import read_posterior
    from endostate.io import read_campaign

    camp, post, out, _, d, _, p = reported
    model = load_model()
    idata, attrs = read_posterior(post, model.fingerprint, model.removal.n_harmonics)
    feats = campaign_features(read_campaign(camp), model, method=str(attrs["method"]))
    cmp = new_batch_draws(feats, idata, attrs, float(model.removal.scale_resolution_g), seed=0)
    # every run of the fixture's campaign is in a calibrated batch (2 batches)
    assert cmp.seen_mg.shape == cmp.new_mg.shape == (200, 4) and cmp.batches == 2
    cost = new_batch_cost(cmp.seen_mg, cmp.new_mg, cmp.batches, cmp.batch_sd)
    assert d.new_batch == cost
    assert cost.ratio > 1 and cost.rel_width_new > cost.rel_width_seen  # the batch spread adds
    flag = new_batch_flag(cost)
    assert flag in d.flags and flag.warning  # 2 < 3 batches: the spread is mostly prior
    text = _text(p.sections["trust"]["text"])
    assert _text(flag.text) in text
    assert (f"{cost.ratio:.1f} times as wide" in text and "informed by 2 batches" in text)
    summary = (out / "summary.md").read_text()  # Markdown-escaped: look for plain words
    assert "times as wide as the same run in a calibrated batch" in summary
    assert "informed by 2 batches" in summary


def test_new_batch_cost_of_known_spreads():
    # log-normal predictives: run scatter 0.1 in a seen batch, plus a batch sd 0.2 in a
    # new one; the 90 % interval of exp(N(0, s^2)) is 2 sinh(1.645 s) wide at median 1.
    # 40,000 draws: the sample 5 % / 95 % quantiles are within about 0.5 % of the truth.
    rng = np.random.default_rng(5)
    z = rng.normal(size=(40_000, 3))
    seen = 2.0 * np.exp(0.1 * z)
    new = 2.0 * np.exp(np.hypot(0.1, 0.2) * rng.normal(size=(40_000, 3)))
    cost = new_batch_cost(seen, new, batches=1, batch_sd=np.full(40_000, 0.2))
    want_s = 2 * np.sinh(1.6449 * 0.1)
    want_n = 2 * np.sinh(1.6449 * np.hypot(0.1, 0.2))
    assert cost.runs == 3 and cost.level == 0.9
    assert cost.rel_width_seen == pytest.approx(want_s, rel=0.02)
    assert cost.rel_width_new == pytest.approx(want_n, rel=0.02)
    assert cost.ratio == pytest.approx(want_n / want_s, rel=0.03)
    assert cost.batch_sd == (0.2, 0.2, 0.2)
    one = new_batch_flag(cost)
    assert one.warning and one.kind == "new batch" and "informed by 1 batch:" in one.text
    many = new_batch_flag(cost._replace(batches=4))
    assert not many.warning and "informed by 4 batches." in many.text


def test_plot_method_of_refuses_an_unknown_method():
    assert plot_method_of(None, "ukf") == ("ukf", ())
    method, notes = plot_method_of("paper", "ukf")
    assert method == "paper" and "no 2-sd bands" in notes[0]
    with pytest.raises(EndostateInputError, match="--method: filter method 'ekf' is not "
                                                  "available here"):
        plot_method_of("ekf", "ukf")
    with pytest.raises(EndostateInputError, match="posterior attribute 'method'.*'ekf'.*--method"):
        plot_method_of(None, "ekf")


def test_summary_markdown(reported):
    _, _, out, _, d, _, _ = reported
    summary = (out / "summary.md").read_text()
    assert summary == summary_markdown(d, "report.html")
    assert "## What to trust" in summary and "## Predictions (mg)" in summary
    s = d.stats
    assert (f"- runs: {s.runs}, weighed: {s.weighed}, in the calibration: {s.calibrated_on}, "
            f"weighed but held out: {s.held_out_weighed}") in summary
    assert f"max R-hat {d.sampler.table['r_hat_max'].max():.4f}" in summary
    for run_id in d.runs["run_id"]:
        assert f"| {run_id} |" in summary


def test_untrusted_text_is_escaped_in_page_and_summary(reported, tmp_path):
    """Names from a campaign reach the page autoescaped and the summary Markdown-escaped."""
    _, _, _, _, d, _, _ = reported
    evil = d._replace(campaign="<img src=x onerror=alert(1)>", name="[x](javascript:y) <b>",
                      posterior="`rm` *p*")
    from endostate.report.sections import intro_section

    html = render_page("t", "s", [intro_section(evil)])
    assert "<img src=x" not in html and "&lt;img src=x onerror=alert(1)&gt;" in html
    md = summary_markdown(evil, "report.html")
    first = md.splitlines()[0]
    assert first == r"# endostate report: \[x\]\(javascript:y\) &lt;b&gt;"
    assert r"Posterior: \`rm\` \*p\*." in md


def test_templates_refuse_missing_data():
    """StrictUndefined: a key the template reads and the data lack is an error."""
    with pytest.raises(jinja2.UndefinedError):
        render_page("t", "s", [Section("pairs", "Pairs", "report/pairs.html.j2", {})])


def test_report_predictions_match_predict(reported):
    """The report's table is the one `endostate predict` writes for the same seed."""
    from endostate.calibrate.predict import predict_campaign

    camp, post, out, *_ = reported
    mine = pd.read_csv(out / "predictions.csv")
    theirs = predict_campaign(camp, post, out=out / "predict_check.csv")
    assert list(mine.columns) == list(theirs.columns)
    assert (mine["run_id"].astype(str) == theirs["run_id"].astype(str)).all()
    num = [c for c in mine.columns if c not in ("run_id", "flag")]
    assert (mine["flag"].astype("string").fillna("") == theirs["flag"]).all()
    np.testing.assert_allclose(mine[num].to_numpy(), theirs[num].to_numpy(), rtol=1e-9)


def test_report_uses_campaign_posterior_by_default(reported, tmp_path):
    """posterior=None takes CAMPAIGN/posterior.nc when it exists."""
    import shutil

    camp, post, *_ = reported
    shutil.copy(post, camp / "posterior.nc")
    try:
        page = build_report(camp, out=tmp_path / "again", detail_runs=0, progress=False)
    finally:
        (camp / "posterior.nc").unlink()
    text = page.read_text(encoding="utf-8")
    assert str(camp / "posterior.nc") in text
    assert len(parse_page(page).imgs) == 6


def test_report_never_calibrates(reported, tmp_path, capsys, monkeypatch):
    """Without a posterior the report says so in one line (exit 2 from the CLI); it
    never samples one."""
    import endostate.calibrate.fit as fit

    camp, *_ = reported

    def boom(*a, **k):
        raise AssertionError("the report calibrated")
    monkeypatch.setattr(fit, "calibrate_campaign", boom)
    monkeypatch.setattr(fit, "fit_features", boom)
    with pytest.raises(EndostateInputError, match="endostate calibrate"):
        build_report(camp, out=tmp_path / "none", progress=False)
    rc = main(["report", str(camp), "--out", str(tmp_path / "none"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert str(camp / "posterior.nc") in err and "endostate calibrate" in err
    assert not (tmp_path / "none" / "report.html").exists()


def test_figures_leave_the_backend_alone(tmp_path):
    """Drawing a figure switches no matplotlib backend (the old module called
    matplotlib.use("Agg") at import: with MPLBACKEND=pdf this test failed on it)."""
    code = ("import matplotlib, numpy as np\n"
            "from endostate.report import figures as fg\n"
            "png = fg.energy_figure(['a'], {'useful E_s': np.ones(1)}, np.ones((2, 1)),"
            " np.ones((2, 1)))\n"
            "assert png[:4] == b'\\x89PNG'\n"
            "print(dict.__getitem__(matplotlib.rcParams, 'backend'))\n")
    env = dict(os.environ, MPLBACKEND="pdf",
               PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "pdf"


def test_templates_are_package_data():
    """Every file of the templates folder is matched by pyproject's package-data globs
    (so an installed copy has them; checked once with `setup.py build_py`)."""
    import fnmatch
    import tomllib

    root = Path(__file__).resolve().parents[1]
    globs = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]["endostate"]
    pkg = root / "src" / "endostate"
    files = [p.relative_to(pkg).as_posix() for p in (pkg / "report" / "templates").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    assert len(files) >= 10
    for f in files:  # setuptools' * stops at a /
        assert any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in globs), f


def test_mape():
    measured = np.array([10.0, 20.0, np.nan, 0.0])
    predicted = np.array([11.0, 18.0, 5.0, 3.0])
    assert mape(measured, predicted) == pytest.approx((0.1 + 0.1) / 2)  # NaN, 0 skipped
    assert np.isnan(mape(np.array([np.nan]), np.array([1.0])))
    assert mape([4.0], [5.0]) == pytest.approx(0.25)  # |p - m| / m, not / p


# --- the coverage page ---------------------------------------------------------------

@pytest.fixture(scope="module")
def coverage_page(tmp_path_factory):
    import endostate.validation.coverage as cov
    from endostate.validation.page import coverage_data, coverage_sections, write_coverage_page

    rng = np.random.default_rng(4)
    sbc = cov.SBCConfig(n_batches=2, runs_per_batch=3, heldout_per_batch=1, chains=2,
                        warmup=80, draws=80, rank_draws=19)
    names = ["kappa_pop_mg_per_j", "sigma_run", "lambda_3"]

    def inside():
        return {f"{c:g}": bool(rng.random() < c) for c in cov.LEVELS}
    sbc_recs = [{"parameters": {n: {"rank": int(rng.integers(0, 20)), "inside": inside()}
                                for n in names},
                 "heldout": [{"pit": float(rng.random()), "inside": inside()} for _ in range(2)],
                 "diagnostics": {"r_hat_max": 1.0 + 0.01 * rng.random(), "ess_bulk_min": 150.0,
                                 "ess_tail_min": 120.0, "divergences": int(i == 3)},
                 "seconds": {"total": 10.0 + i}, "code_version": "v1" if i else "v2"}
                for i in range(12)]
    flt_recs = [{"camera": bool(i % 2), "quantities": {
        q: {"n": 100, "inside_2sd": int(90 + rng.integers(0, 10)), "rmse": 0.1,
            "nees_n": 5, "nees_sum": float(rng.chisquare(5))} for q in cov.FILTER_QUANTITIES}}
        for i in range(4)]
    tables = cov.summarize(sbc_recs, flt_recs, sbc)
    fc = cov.FilterCheckConfig(duration_scale=0.1, method="ukf")
    failures = ["sbc 12: ValueError: <b>x</b>"]
    out = tmp_path_factory.mktemp("coverage")
    kw = dict(failures=failures, seed=3, seconds=42.0, levels=cov.LEVELS,
              filter_band=cov.FILTER_2SD_BAND)
    page = write_coverage_page(out, tables, sbc_recs, flt_recs, sbc, fc, **kw)
    d = coverage_data(tables, sbc_recs, flt_recs, sbc, fc, **kw)
    sections = {s.anchor: s for s in coverage_sections(d)}
    return out, page, d, sections, parse_page(page)


def test_coverage_page_has_every_section(coverage_page):
    out, page, d, sections, p = coverage_page
    assert [h.strip() for h in p.h2] == COVERAGE_HEADINGS
    assert p.section_ids == ["overview", "coverage", "ranks", "per-parameter", "filter",
                             "diagnostics", "failures"]
    assert not p.external and len(p.imgs) == 3
    check_images(p)
    for name in ("coverage", "ranks", "filter"):  # the embedded figures, also as files
        assert (out / "figures" / f"{name}.png").read_bytes() == sections[name].data["figure"].png


def test_coverage_section_overview(coverage_page):
    _, _, d, sections, p = coverage_page
    text = _text(p.sections["overview"]["text"])
    assert ("removal-model replications: 12 (failed this run: 1); filter replications: 4; "
            "study seed 3") in text
    assert ("2 batches x 3 weighed runs + 1 held-out run(s) per batch; NUTS 2 chains x 80 "
            "draws after 80 warm-up; ranks among 19 thinned draws") in text
    assert "wall time of this call: 42 s" in text
    verdict = ("every tested level's nominal coverage lies inside" if d.passed
               else "NOT every tested level's nominal coverage")
    assert f"result: {verdict}" in text


def test_coverage_section_coverage(coverage_page):
    _, _, d, sections, p = coverage_page
    check_tables(sections["coverage"], p.sections["coverage"])
    assert p.sections["coverage"]["imgs"] == 1
    assert set(sections["coverage"].data["table"].frame["test"]) == {"test", "info"}


def test_coverage_section_ranks(coverage_page):
    _, _, d, sections, p = coverage_page
    check_tables(sections["ranks"], p.sections["ranks"])
    n_low = int((d.ranks["p_value"] < 0.05).sum())
    assert (f"with 3 parameters about {0.05 * 3:.1f} p-values below 0.05 are expected by "
            "chance alone "
            f"(here {n_low})") in _text(p.sections["ranks"]["text"])


def test_coverage_section_per_parameter(coverage_page):
    _, _, d, sections, p = coverage_page
    check_tables(sections["per-parameter"], p.sections["per-parameter"])
    assert len(d.parameters) == 3 * 4
    assert "With 12 rows" in _text(p.sections["per-parameter"]["text"])


def test_coverage_section_filter(coverage_page):
    _, _, d, sections, p = coverage_page
    check_tables(sections["filter"], p.sections["filter"])
    text = _text(p.sections["filter"]["text"])
    assert ("(duration scale 0.1) filtered with method 'ukf' (smoothed), with the shipped "
            "model file (a scope nobody calibrated):") in text
    assert "(target 0.90-0.98)" in text
    # endostate coverage --calibrate: the page says which file each run had
    from endostate.report.page import render_section
    from endostate.validation.page import filter_section
    cal = d._replace(filter_config=d.filter_config._replace(calibrate=True), filter_scoped=3)
    text = _text(re.sub("<[^>]+>", " ", render_section(filter_section(cal))))
    assert ("each with the model file its world's calibration session gives "
            "(calibrate-sensors; 3 of 4 with a pose [scope]):") in text


def test_coverage_section_diagnostics(coverage_page):
    _, _, d, sections, p = coverage_page
    check_tables(sections["diagnostics"], p.sections["diagnostics"])
    assert d.diagnostics["divergences_total"] == 1
    assert "more than one version" in p.sections["diagnostics"]["text"]  # v1, v2


def test_coverage_section_failures(coverage_page):
    out, page, d, sections, p = coverage_page
    assert "sbc 12: ValueError: <b>x</b>" in p.sections["failures"]["text"]
    assert "<b>x</b>" not in page.read_text()  # escaped
    md = (out / "summary.md").read_text()
    assert "- sbc 12: ValueError: &lt;b&gt;x&lt;/b&gt;" in md
    assert "## Coverage per level" in md and "## Rank uniformity" in md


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


def test_fmt():
    assert [fmt(True), fmt(np.int64(3)), fmt(1.23456), fmt(np.nan), fmt(np.inf), fmt("a")] == \
        ["yes", "3", "1.235", "", "inf", "a"]


def test_figures_built_in_threads_equal_those_built_one_at_a_time():
    """rcParams are process-global: figures built by several threads at once (a
    thread pool of reports) must come out as when built alone, and leave the
    caller's rcParams as they were."""
    from concurrent.futures import ThreadPoolExecutor

    import matplotlib

    from endostate.report.figures import RunTrace, run_grid_figure

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 10.0, 400)
    traces = [[RunTrace(f"r{k}{j}", "b1", t, np.sin(t + k) + 0.1 * rng.standard_normal(400),
                        np.full(400, 0.2), (2.0, 8.0)) for j in range(3)] for k in range(6)]
    before = dict(matplotlib.rcParams)
    alone = [run_grid_figure(tr, "force (N)") for tr in traces]
    with ThreadPoolExecutor(6) as pool:
        for _ in range(3):
            assert list(pool.map(lambda tr: run_grid_figure(tr, "force (N)"), traces)) == alone
    assert dict(matplotlib.rcParams) == before


def test_figures_drawn_ahead_are_the_ones_the_sections_draw(reported):
    """draw_ahead's figures (what the demo draws while it samples) are byte for byte
    the ones the sections draw, and a section takes a figure drawn ahead instead
    of drawing it again."""
    from endostate.report.sections import AHEAD, draw_ahead, pairs_section, runs_section

    _, _, _, _, d, sec, _ = reported
    ahead = draw_ahead(views=d.views, post=d.post, prior=d.prior)
    assert sorted(ahead) == sorted(AHEAD)
    runs = sec["runs"].data
    assert ahead["force_grid"] == runs["force_grid"].png
    assert ahead["angle_grid"] == runs["angle_grid"].png
    assert ahead["marginals"] == sec["posterior"].data["figure"].png
    assert ahead["pairs"] == sec["pairs"].data["figure"].png
    marker = b"\x89PNG drawn ahead"
    again = d._replace(drawn={"force_grid": marker, "pairs": marker})
    assert runs_section(again).data["force_grid"].png == marker
    assert runs_section(again).data["angle_grid"].png == runs["angle_grid"].png
    assert pairs_section(again).data["figure"].png == marker
    assert draw_ahead() == {}
