"""`endostate demo` in its reduced CI mode: the whole chain runs and writes its report, and its
last lines say what the run gave (recomputed here from the files it wrote)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from endostate.calibrate.features import campaign_features, compute_run_features, fleet_features
from endostate.calibrate.pointfit import fit_point_model, predict_point
from endostate.calibrate.predict import posterior_predictive, read_posterior
from endostate.demo import held_in_batch, run_demo
from endostate.io import read_campaign, read_log


def test_held_in_batch_is_every_third_run_of_the_batch():
    batch = np.array(["b1", "b2", "b1", "b1", "b2", "b1", "b1", "b1", "b1", "b1", "b1"])
    # b1 runs at 0, 2, 3, 5, 6, 7, 8, 9, 10: the 3rd, 6th and 9th of them
    assert np.flatnonzero(held_in_batch(batch, "b1")).tolist() == [3, 7, 10]
    assert np.flatnonzero(held_in_batch(batch, "b2")).tolist() == []


def _split_line(name, runs, batches, mape_model, mape_base, in90, in50):
    b = f"{batches} batch" + ("" if batches == 1 else "es")
    r = f"{runs} run" + ("" if runs == 1 else "s")
    return (f"demo: held-out {name} ({r}, {b}): MAPE of the median prediction "
            f"{100 * mape_model:.1f} % (paper's model refitted on the same calibration runs "
            f"{100 * mape_base:.1f} %); inside the 90 % interval {in90} of {runs} "
            f"({100 * in90 / runs:.0f} %), inside the 50 % interval {in50} of {runs} "
            f"({100 * in50 / runs:.0f} %)")


def test_quick_demo_runs_and_reports(tmp_path, model):
    from test_report import SECTIONS, check_images, parse_page

    s = run_demo(out=tmp_path / "demo", quick=True, seed=1, progress=False)
    out = tmp_path / "demo"
    for name in ("report.html", "summary.md", "predictions.csv", "posterior.nc",
                 "campaign/runs.csv"):
        assert (out / name).is_file(), name
    page = parse_page(out / "report.html")
    assert set(page.section_ids) == SECTIONS
    check_images(page)

    # the features were filtered once and cached: the features step finds every run
    camp = read_campaign(out / "campaign")
    fleet = fleet_features([camp], model, method="ukf")
    assert (fleet.computed, fleet.reused) == (0, 6)
    feats = fleet.tables[0]
    # ... and the demo's filter gives the features' rows bit for bit
    row0 = camp.runs.iloc[0]
    fresh = compute_run_features(read_log(camp.log_path(str(row0["run_id"]))), row0, model,
                                 "ukf")
    for k, v in fresh.items():
        got = feats[k].iloc[0]
        assert got == v or (np.isnan(got) and np.isnan(v)), k

    # the calibration: batch 1 less every third of its runs, as the posterior records
    runs = camp.runs
    batch = runs["batch"].astype(str).to_numpy()
    first = batch[0]
    in_b1 = np.flatnonzero(batch == first)
    held_seen = np.zeros(len(runs), bool)
    held_seen[in_b1[2::3]] = True
    fit_on = (batch == first) & ~held_seen
    idata, attrs = read_posterior(out / "posterior.nc", model.fingerprint,
                                  model.removal.n_harmonics)
    assert sorted(map(str, idata.constant_data["run"].values)) == \
        sorted(runs["run_id"].astype(str)[fit_on])
    # quick mode: 6 runs in 2 batches; 2 of batch 1 calibrate, 1 of it and the 3 of the
    # other batch are held out
    assert (s.runs, s.calibrated_on, s.seen.runs, s.new.runs) == (6, 2, 1, 3)

    # the numbers of the last lines, recomputed from the files the demo wrote
    weighed = ((runs["mass_before_g"] - runs["mass_after_g"]) * 1000.0).to_numpy(float)
    pred = np.asarray(posterior_predictive(feats, idata, attrs,
                                           float(model.removal.scale_resolution_g),
                                           seed=1).mass_mg)
    table = pd.read_csv(out / "predictions.csv")
    np.testing.assert_allclose(table["mass_q50_mg"], np.quantile(pred, 0.5, axis=0), rtol=1e-9)
    base = predict_point(fit_point_model(feats.loc[fit_on]), feats)
    lines = s.format().splitlines()
    assert lines[0] == f"demo: report {out / 'report.html'}"
    assert lines[1] == (f"demo: campaign {out / 'campaign'} (6 runs in 2 batches; calibrated on "
                        f"2 runs of batch {first}, 4 held out), filter 'ukf'")
    for line, name, mask in ((lines[2], "runs of calibrated batches", held_seen),
                             (lines[3], "runs of a new batch", batch != first)):
        m = weighed[mask]
        med = table["mass_q50_mg"].to_numpy()[mask]
        lo90, hi90 = table["mass_q05_mg"].to_numpy()[mask], table["mass_q95_mg"].to_numpy()[mask]
        lo50, hi50 = np.quantile(pred[:, mask], [0.25, 0.75], axis=0)
        assert line == _split_line(name, int(mask.sum()), len(set(batch[mask])),
                                   np.mean(np.abs(med - m) / m),
                                   np.mean(np.abs(base[mask] - m) / m),
                                   int(np.sum((m >= lo90) & (m <= hi90))),
                                   int(np.sum((m >= lo50) & (m <= hi50))))
    assert lines[4] == ("demo: runs of one batch share its kappa: each split stands on as many "
                        "independent draws as it has batches, not runs")
    assert lines[5].startswith("demo: seconds simulate ")
    assert "Table 3" not in s.format()
    # campaign_features reads the same cached rows
    pd.testing.assert_frame_equal(campaign_features(camp, model, method="ukf"), feats)
