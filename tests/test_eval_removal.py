"""benchmarks/eval_removal.py's protocol masks and batch-level statistics (issue 14), small.

The script is imported from its path (it is not part of the package). Statistical
checks use fixed seeds; each states its nominal level and tolerance.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from endostate.validation.coverage import clopper_pearson

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "eval_removal.py"
_spec = importlib.util.spec_from_file_location("eval_removal", _PATH)
ev = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ev)

BATCH = np.array(["b1", "b2", "b1", "b3", "b2", "b1", "b3", "b2", "b3"])


def test_held_seen_takes_the_last_k_runs_of_each_calibration_batch():
    cal = BATCH != "b3"
    assert not ev.held_seen(BATCH, cal, 0).any()
    h = ev.held_seen(BATCH, cal, 1)
    assert np.flatnonzero(h).tolist() == [5, 7]  # last b1 (index 5), last b2 (index 7)
    h2 = ev.held_seen(BATCH, cal, 2)
    assert np.flatnonzero(h2).tolist() == [2, 4, 5, 7]
    with pytest.raises(ValueError, match="only 3 calibration runs"):
        ev.held_seen(BATCH, cal, 3)


def test_plans_are_the_paper_protocol_and_lobo_minus_held_runs():
    p0 = ev.plans(BATCH, lobo=True, hold_seen=0)
    assert [name for name, _ in p0] == ["paper protocol (calibrate b1, predict b2-b3)"] + \
        ["leave one batch out"] * 3
    np.testing.assert_array_equal(p0[0][1], BATCH == "b1")
    for (_, cal), b in zip(p0[1:], ["b1", "b2", "b3"]):
        np.testing.assert_array_equal(cal, BATCH != b)
    p1 = ev.plans(BATCH, lobo=False, hold_seen=1)
    assert len(p1) == 1
    np.testing.assert_array_equal(np.flatnonzero(p1[0][1]), [0, 2])  # b1 minus its last run


def test_level_coverage_is_clopper_pearson_at_n_eff():
    inside = np.array([True] * 18 + [False] * 2)
    c = ev.level_coverage(inside, n_eff=4, level=0.9)
    assert (c["n"], c["n_eff"], c["coverage"]) == (20, 4, 0.9)
    assert (c["ci_low"], c["ci_high"]) == clopper_pearson(3.6, 4)
    assert c["nominal_inside"]
    # with n_eff = n and an integer count it is the textbook exact interval
    c20 = ev.level_coverage(inside, n_eff=20, level=0.5)
    ref = stats.binomtest(18, 20).proportion_ci(0.95, method="exact")
    assert c20["ci_low"] == pytest.approx(ref.low, abs=1e-12)
    assert c20["ci_high"] == pytest.approx(ref.high, abs=1e-12)
    assert not c20["nominal_inside"]  # 0.5 is far below [0.68, 0.99]
    # fewer independent batches: a wider interval around the same coverage
    assert c["ci_high"] - c["ci_low"] > c20["ci_high"] - c20["ci_low"]


def test_pit_chi2_batch_is_the_run_statistic_over_the_design_effect():
    n_draws = 99  # ranks 0..99: 10 bins of 10 rank values
    flat = np.repeat(np.arange(0, 100, 10) + 3, 9)  # 9 runs in every bin
    t = ev.pit_chi2_batch(flat, n_draws, n_eff=30)
    assert t["stat"] == 0.0 and t["p"] == 1.0 and t["df"] == 9
    low = np.zeros(90, int)  # every run in the lowest bin
    t = ev.pit_chi2_batch(low, n_draws, n_eff=30)
    assert t["stat_run"] == pytest.approx(90 * 9)  # (90 - 9)^2/9 + 9 * 9^2/9 = 810
    assert t["stat"] == pytest.approx(810 * 30 / 90)
    assert t["p"] == pytest.approx(stats.chi2.sf(270, 9))
    assert t["expected_per_bin"] == 3.0


def test_pit_chi2_batch_holds_its_level_when_runs_of_a_batch_share_their_pit():
    # 400 studies of 50 calibrated batches of 9 runs each, every run of a batch with the
    # batch's PIT (intra-batch correlation 1: the worst case the correction is for).
    # Nominal 5 %: the rejection share lies in the binomial 99 % band of 400 tests,
    # 0.05 +- 2.58 sqrt(0.05 0.95 / 400) = [0.022, 0.078] (chi-square approximation
    # at 5 batches a bin). The uncorrected run-level test rejects far more often.
    rng = np.random.default_rng(14)
    n_draws, reps, batches, runs = 999, 400, 50, 9
    p_batch, p_run = [], []
    for _ in range(reps):
        ranks = np.repeat(rng.integers(0, n_draws + 1, batches), runs)
        t = ev.pit_chi2_batch(ranks, n_draws, n_eff=batches)
        p_batch.append(t["p"])
        p_run.append(stats.chi2.sf(t["stat_run"], t["df"]))
    reject = np.mean(np.array(p_batch) < 0.05)
    assert 0.022 <= reject <= 0.078, reject
    assert np.mean(np.array(p_run) < 0.05) > 0.5


def _rows(seen: bool, seed: int, batches, runs_per_batch: int, rng) -> pd.DataFrame:
    recs = []
    for b in batches:
        for i in range(runs_per_batch):
            truth = rng.uniform(1, 5)
            med = truth * rng.uniform(0.8, 1.2)
            rank = int(rng.integers(0, 200))
            recs.append({"seed": seed, "protocol": "paper protocol (calibrate b1, predict b2-b3)",
                         "run_id": f"{b}r{i}", "batch": b, "seen": seen, "mass_true_mg": truth,
                         "median_mg": med, "in50": rank >= 50 and rank < 150,
                         "in80": rank >= 20 and rank < 180, "in90": rank >= 10 and rank < 190,
                         "in95": rank >= 5 and rank < 195, "rank": rank, "n_draws": 199,
                         "pit": rank / 199, "paper_fit_mg": med * 1.1,
                         "paper_table3_mg": med * 3, "oracle_features_mg": truth,
                         "oracle_true_energy_mg": truth})
    return pd.DataFrame(recs)


def test_summarise_splits_unseen_and_seen_batches_with_their_batch_counts():
    rng = np.random.default_rng(3)
    unseen = pd.concat([_rows(False, s, ["b2", "b3"], 9, rng) for s in (100, 101)])
    fits = pd.DataFrame({"protocol": ["paper protocol (calibrate b1, predict b2-b3)"] * 2,
                         "seed": [100, 101], "r_hat_max": [1.001, 1.004],
                         "ess_bulk_min": [900, 800], "ess_tail_min": [700, 600],
                         "divergences": [0, 1], "seconds": [10.0, 12.0]})
    text0 = ev.summarise(unseen, fits)
    assert "2 campaigns, 36 held-out runs, 2 fits" in text0
    assert "36 runs in 4 batches (n_eff = 4" in text0
    assert "in 1 batch (n_eff = 1" in ev.summarise(unseen.loc[unseen["batch"].eq("b2") &
                                                           unseen["seed"].eq(100)], fits)
    c = ev.level_coverage(unseen["in80"].to_numpy(), 4, 0.8)
    assert (f"80 % interval: coverage {c['coverage']:.3f} ({int(unseen['in80'].sum())}/36), "
            f"95 % interval at n_eff 4: [{c['ci_low']:.3f}, {c['ci_high']:.3f}]") in text0
    assert "runs of calibrated batches" not in text0
    seen = pd.concat([_rows(True, s, ["b1"], 3, rng) for s in (100, 101)])
    text1 = ev.summarise(pd.concat([unseen, seen], ignore_index=True), fits)
    assert "36 held-out runs of unseen batches" in text1
    assert "runs of calibrated batches held out of the fit (--hold-seen): 2 campaigns, 6 runs" \
        in text1
    assert "6 runs in 2 batches (n_eff = 2" in text1
    # the unseen block is the same with or without the seen rows, header aside
    assert text0.split("\n")[2:] == text1.split("\n")[2:len(text0.split("\n"))]


def test_child_argv_forwards_every_option_but_the_per_child_ones():
    """--isolate's children must run with the parent's settings: every option of the
    parser set away from its default survives child_argv and a second parse."""
    ap = ev.parser()
    argv = ["--campaigns", "7", "--seed0", "300", "--runs", "12", "--batches", "4",
            "--method", "ukf", "--chains", "3", "--draws", "50", "--warmup", "60",
            "--workdir", "/tmp/w", "--model", "m.toml", "--no-lobo", "--hold-seen", "2",
            "--tau-prior", "0.2", "0.4", "--batches-param", "centred",
            "--chain-method", "vectorized", "--isolate", "--out", "o.csv"]
    args = ap.parse_args(argv)
    defaults = vars(ap.parse_args([]))
    changed = {k for k, v in vars(args).items() if v != defaults[k]}
    # the test itself sets every option but the hidden and timing ones
    assert changed | {"part_out", "timing", "timing_reps"} == set(defaults)
    child = vars(ap.parse_args(ev.child_argv(args, seed=305)))
    for k, v in vars(args).items():
        if k == "seed0":
            assert child[k] == 305
        elif k == "campaigns":
            assert child[k] == 1
        elif k in ev.NOT_FORWARDED:
            assert child[k] == defaults[k], k
        else:
            assert child[k] == v, k


def test_child_argv_of_default_settings_is_unchanged():
    """The parts' file names hash the child's options: a default study's must stay
    the same so its parts resume."""
    args = ev.parser().parse_args(["--workdir", "/w", "--method", "ukf", "--isolate"])
    assert ev.child_argv(args, 100) == [
        "--campaigns", "1", "--seed0", "100", "--runs", "27", "--batches", "3",
        "--method", "ukf", "--chains", "4", "--draws", "1000", "--warmup", "1000",
        "--workdir", "/w", "--hold-seen", "0", "--batches-param", "default",
        "--chain-method", "sequential"]


def test_first_run_pit_test_takes_one_run_a_batch_and_detects_a_skew():
    """Flat PITs pass and PITs skewed low fail, at the test's 5 % level (fixed seed;
    with 80 batches a skew of PIT^2 has power near 1, so the check is not marginal)."""
    rng = np.random.default_rng(3)
    seeds, batches = np.repeat(np.arange(40), 18), np.tile(np.repeat(["b2", "b3"], 9), 40)
    flat = pd.DataFrame({"seed": seeds, "batch": batches, "pit": rng.uniform(size=720)})
    f = ev.first_run_pit_test(flat)
    assert (f["batches"], f["bins"], f["counts"].sum()) == (80, 10, 80)
    # the first run of each batch, not the others
    first = flat.groupby(["seed", "batch"], sort=False)["pit"].first().to_numpy()
    np.testing.assert_array_equal(f["counts"], np.histogram(first, bins=10, range=(0, 1))[0])
    assert f["p"] >= 0.05
    skew = flat.assign(pit=flat["pit"] ** 2)
    assert ev.first_run_pit_test(skew)["p"] < 0.05
