"""The batch-level coverage study (endostate.validation.batches) at CI size.

End to end: two tiny replications (3 batches of 2 runs, one short chain) in
this process, their records, the summary, the resume. That the tests can
fail: records built from a known predictive (no MCMC, fixed seeds), once
calibrated and once with a batch spread 5x too small (what a wrong tau prior
does to a new batch), through the same summary and verdicts.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import norm

import endostate.validation.batches as bt
from endostate.errors import EndostateInputError
from endostate.validation.coverage import central_inside
from endostate.validation.levels import LEVELS

TINY = bt.BatchSBCConfig(n_batches=3, runs_per_batch=2, chains=1, warmup=60, draws=60,
                         rank_draws=19)


def test_tiny_study_end_to_end_and_resume(tmp_path, monkeypatch):
    out = tmp_path / "cov"
    kw = dict(out=out, scheduler="synchronous", seed=5, config=TINY, progress=False)
    res = bt.run_batch_coverage(reps=1, **kw)
    assert res.reps_done == 1 and res.reps_failed == 0
    rec = json.loads((out / "batches/rep_0000.json").read_text())
    one, abo = rec["protocols"]["one"], rec["protocols"]["all_but_one"]
    assert one["calibrated"] == ["b1"] and [b["batch"] for b in one["held_out"]] == ["b2", "b3"]
    assert abo["calibrated"] == ["b1", "b2"] and [b["batch"] for b in abo["held_out"]] == ["b3"]
    for b in one["held_out"] + abo["held_out"]:
        assert 0 <= b["kappa_rank"] <= TINY.rank_draws and len(b["runs"]) == 2
        assert all(0 <= m["rank"] <= TINY.rank_draws for m in b["runs"])
        # a central interval contains the narrower ones
        for m in b["runs"] + [{"inside": b["kappa_inside"]}]:
            flags = [m["inside"][f"{c:g}"] for c in LEVELS]
            assert flags == sorted(flags)
    # both protocols see the same campaign: b3's true kappa is one number
    assert one["held_out"][1]["log_kappa_true"] == abo["held_out"][0]["log_kappa_true"]
    assert set(res.levels["level"]) == set(LEVELS) and len(res.ranks) == 4
    assert list(res.diagnostics_summary["protocol"]) == list(bt.PROTOCOLS)
    assert (out / "summary_batches.md").read_text().startswith("# Batch-level coverage")

    calls = []
    real = bt.batch_sbc_replication

    def counting(index, *args):
        calls.append(index)
        return real(index, *args)

    monkeypatch.setattr(bt, "batch_sbc_replication", counting)
    res = bt.run_batch_coverage(reps=2, **kw)
    assert calls == [1] and res.reps_done == 2  # replication 0 came from disk
    # each replication its own streams: another campaign
    rec1 = json.loads((out / "batches/rep_0001.json").read_text())
    assert rec1["batch_sd_true"] != rec["batch_sd_true"]
    assert json.loads((out / "batches/rep_0000.json").read_text()) == rec  # not rewritten
    with pytest.raises(EndostateInputError, match="other settings"):
        bt.run_batch_coverage(reps=1, **{**kw, "config": TINY._replace(draws=70)})
    with pytest.raises(EndostateInputError, match="truth"):
        bt.run_batch_coverage(reps=1, **{**kw, "config": TINY._replace(truth="nope")})


def _records(reps: int, spread_ratio: float, seed: int, runs: int = 5, rank_draws: int = 99):
    """Records of a study whose new-batch predictive is known: log kappa_new ~
    N(0, tau^2) with tau from a log-normal; the truth's offset has sd
    spread_ratio x tau (1: calibrated); run masses add N(0, 0.1^2) run scatter."""
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(reps):
        protocols = {}
        for p in bt.PROTOCOLS:
            tau = 0.1 * np.exp(0.5 * rng.standard_normal())
            z = rng.standard_normal(4000)
            k_draws = tau * z
            t = spread_ratio * tau * rng.standard_normal()
            m_draws = k_draws + 0.1 * rng.standard_normal(4000)
            run_truth = t + 0.1 * rng.standard_normal(runs)
            thin = lambda d: d[np.floor(np.arange(rank_draws) * 4000 / rank_draws)  # noqa: E731
                               .astype(int)]
            held = {"batch": "bx", "log_kappa_true": t,
                    "kappa_rank": int(np.sum(thin(k_draws) < t)),
                    "kappa_inside": central_inside(k_draws, t),
                    "runs": [{"rank": int(np.sum(thin(m_draws) < m)),
                              "inside": central_inside(m_draws, m)} for m in run_truth]}
            protocols[p] = {"held_out": [held],
                            "diagnostics": {"r_hat_max": 1.0 + 0.004 * rng.uniform(),
                                            "ess_bulk_min": 800.0, "ess_tail_min": 700.0,
                                            "divergences": 0, "seconds": 1.0}}
        recs.append({"index": i, "protocols": protocols})
    return recs


def _verdicts(tables):
    lv = tables["levels"]
    return bool(lv.loc[lv["test"], "nominal_inside"].all()), bool(not tables["ranks"]
                                                                     ["rejected"].any())


def test_summary_passes_a_calibrated_predictive_and_rejects_a_narrow_one():
    # calibrated: each of the 4 rank tests is rejected with probability 0.0025 and
    # the 16 level tests family-wise < 5 % (Bonferroni); seed fixed
    ok = bt.summarize_batches(_records(200, 1.0, seed=11), 99)
    assert _verdicts(ok) == (True, True)
    # tau 5x too small: a new batch's truth lies outside most of its predictive;
    # the 50 % kappa interval then covers about 2 Phi(0.67 / 5) - 1 = 0.11
    bad = bt.summarize_batches(_records(200, 5.0, seed=11), 99)
    assert _verdicts(bad) == (False, False)
    row = bad["levels"].query("protocol == 'one' and quantity == 'new-batch kappa' "
                              "and level == 0.5").iloc[0]
    assert row["coverage"] == pytest.approx(2 * norm.cdf(0.6745 / 5) - 1, abs=0.06)
    # n_eff of the run-mass rows counts batches, not runs
    mass = ok["levels"].query("quantity == 'new-batch run mass (n_eff = batches)'")
    assert (mass["n"] == 200 * 5).all() and (mass["n_eff"] == 200).all()
    assert (ok["diagnostics_summary"]["share_r_hat_ok"] == 1.0).all()


def test_grouped_coverage_counts_groups():
    # 4 batches of 5 runs, 12 of 20 runs inside: coverage 0.6, interval of 2.4 in 4
    inside = np.r_[np.ones(12), np.zeros(8)].astype(bool)
    groups = np.repeat(["s1/b2", "s1/b3", "s2/b2", "s2/b3"], 5)
    g = bt.grouped_coverage(inside, groups)
    assert g["coverage"] == pytest.approx(0.6) and (g["runs"], g["groups"]) == (20, 4)
    assert (g["ci_low"], g["ci_high"]) == pytest.approx(bt.clopper_pearson(2.4, 4))
    # wider than the interval that takes the 20 runs as independent
    lo20, hi20 = bt.clopper_pearson(12, 20)
    assert g["ci_low"] < lo20 and g["ci_high"] > hi20
    with pytest.raises(EndostateInputError):
        bt.grouped_coverage(inside, groups[:-1])
