"""The coverage study at CI size: its statistics, its outputs, and that it resumes.

The tiny study runs in this process (``scheduler="synchronous"``); the Dask
path it shares with the run features (endostate.parallel.run_tasks) is
tested in test_fleet.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import binomtest

import endostate.validation.coverage as cov
from endostate.errors import EndostateInputError

TINY = cov.SBCConfig(n_batches=2, runs_per_batch=3, heldout_per_batch=1, chains=1, warmup=80,
                     draws=80, rank_draws=19, chain_method="sequential")


def test_clopper_pearson_matches_scipy():
    for k, n in [(0, 20), (7, 20), (20, 20), (93, 100)]:
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
        assert cov.clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-10)


def test_rank_uniformity_rejects_and_accepts():
    flat = np.arange(200) % 100  # exactly uniform on 0..99
    stat, p = cov.rank_uniformity(flat, 99, bins=10)
    assert stat == pytest.approx(0.0) and p == pytest.approx(1.0)
    piled = np.zeros(100, int)  # every truth below every draw: a biased posterior
    assert cov.rank_uniformity(piled, 99, bins=10)[1] < 1e-10
    # unequal bins (21 rank values into 10 bins) keep exact expected counts
    stat, _ = cov.rank_uniformity(np.arange(210) % 21, 20, bins=10)
    assert stat == pytest.approx(0.0, abs=1e-12)


def test_nees_band_and_central_inside():
    lo, hi = cov.nees_band(100)
    assert lo < 1.0 < hi and hi - lo == pytest.approx(0.56, abs=0.02)
    d = np.linspace(0.0, 1.0, 1001)
    inside = cov.central_inside(d, 0.2)  # 50 %: [0.25, 0.75]; 80 %: [0.1, 0.9]
    assert inside == {"0.5": False, "0.8": True, "0.9": True, "0.95": True}


def test_tiny_study_writes_outputs_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "coverage"
    kw = dict(out=out, scheduler="synchronous", seed=3, sbc=TINY, progress=False,
              filter_config=cov.FilterCheckConfig(duration_scale=0.1, method="paper"))
    res = cov.run_coverage(reps=1, filter_reps=2, **kw)
    assert res.reps_done == 1 and res.reps_failed == 0 and res.filter_done == 2
    for path in ["reps/rep_0000.json", "filter/rep_0000.json",
                 "filter/rep_0001.json", "coverage.html", "summary.md", "figures/ranks.png",
                 "figures/coverage.png", "figures/filter.png"]:
        assert (out / path).is_file(), path
    rec = json.loads((out / "reps/rep_0000.json").read_text())
    assert set(rec["parameters"]) >= {"kappa_pop_mg_per_j", "sigma_run", "lambda_3"}
    assert all(0 <= p["rank"] <= TINY.rank_draws for p in rec["parameters"].values())
    assert len(rec["heldout"]) == TINY.n_batches * TINY.heldout_per_batch
    assert set(res.levels["level"]) == set(cov.LEVELS)
    html = (out / "coverage.html").read_text()
    assert html.count('src="data:image/png;base64,') == 3
    before = {p.name: p.stat().st_mtime_ns for p in (out / "reps").glob("*.json")}

    calls = []
    real = cov.sbc_replication

    def counting(index, *args):
        calls.append(index)
        return real(index, *args)

    monkeypatch.setattr(cov, "sbc_replication", counting)
    res = cov.run_coverage(reps=2, filter_reps=2, **kw)
    assert calls == [1]  # 0 was on disk: only the new one ran
    assert res.reps_done == 2 and (out / "reps/rep_0001.json").is_file()
    after = {p.name: p.stat().st_mtime_ns for p in (out / "reps").glob("*.json")}
    assert all(after[k] == v for k, v in before.items())
    # a folder made with other settings is refused, not mixed
    with pytest.raises(EndostateInputError, match="other settings"):
        cov.run_coverage(reps=1, filter_reps=0, **{**kw, "sbc": TINY._replace(draws=90)})
