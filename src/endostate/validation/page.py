"""The coverage study's page: coverage.html, summary.md and figures/ (see :mod:`endostate.validation.coverage`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from endostate.io import atomic_path, write_text
from endostate.report import figures as fg
from endostate.report import page as pg


def _write_png(data: bytes, path: Path) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_coverage_page(out: Path, tables: dict, sbc_recs: list[dict], flt_recs: list[dict],
                        sbc, filter_config, failures: list[str] = (), seed: int = 0,
                        seconds: float = float("nan")) -> Path:
    """Write OUT/coverage.html (self-contained), OUT/summary.md and OUT/figures/*.png."""
    from endostate.validation.coverage import FILTER_2SD_BAND, LEVELS

    out = Path(out)
    levels, params, ranks = tables["levels"], tables["parameters"], tables["ranks"]
    filt, diag = tables["filter"], tables["diagnostics"]
    r = len(sbc_recs)
    figs: dict[str, bytes] = {}
    sections = []
    tested = levels.loc[levels["test"]] if len(levels) else levels
    passed = bool(len(tested) and tested["nominal_inside"].all())

    verdict = ("every tested level's nominal coverage lies inside its 95 % binomial interval"
               if passed else "NOT every tested level's nominal coverage lies inside its 95 % "
                              "binomial interval (see the table)")
    if not len(tested):
        verdict = "no removal-model replications: no nominal level tested"
    intro = [
        pg.paragraph(
            "This page checks whether the uncertainty endostate states is honest. For the "
            "removal model it repeats, many times over, the whole calibration on a synthetic "
            "campaign whose true parameters were drawn from the calibration's own prior "
            "(simulation-based calibration): if the method is right, the truth falls inside a "
            "90 % interval in 90 % of the repetitions, and the rank of the truth among the "
            "posterior draws is uniform. For the filter it runs short synthetic grinding "
            "logs and counts how often the truth lies within the stated 2-sd band.",
            cls="intro"),
        pg.bullets([f"removal-model replications: {r} (failed this run: "
                    f"{sum(f.startswith('sbc') for f in failures)}); filter replications: "
                    f"{len(flt_recs)}; study seed {seed}",
                    f"per replication: {sbc.n_batches} batches x {sbc.runs_per_batch} weighed "
                    f"runs + {sbc.heldout_per_batch} held-out run(s) per batch; NUTS "
                    f"{sbc.chains} chains x {sbc.draws} draws after {sbc.warmup} warm-up; ranks "
                    f"among {sbc.rank_draws} thinned draws",
                    f"result: {verdict}",
                    f"wall time of this call: {seconds:.0f} s"]),
    ]
    sections.append(pg.section("overview", "What this page checks", *intro))

    if len(levels):
        figs["coverage"] = fg.coverage_figure(levels)
        show = levels.copy()
        show["test"] = np.where(show["test"], "test", "info")
        sections.append(pg.section(
            "coverage", "Coverage of central intervals",
            pg.paragraph("Each row: how often the truth fell inside the central interval of "
                         "the stated level, with the 95 % Clopper-Pearson interval of that "
                         "fraction. A calibrated method has the nominal level inside the "
                         "interval. 'parameters (pooled)' averages over the parameters of a "
                         "replication and counts each replication once (conservative: the "
                         "parameters of one replication are correlated). 'held-out mass "
                         "(first per rep)' takes one run that the calibration never saw per "
                         "replication (independent trials); the pooled row uses all held-out "
                         "runs (correlated within a replication: for information)."),
            pg.figure(figs["coverage"], "coverage against nominal level"),
            pg.table(show)))
    if len(ranks):
        rank_arr = {n: np.array([rec["parameters"][n]["rank"] for rec in sbc_recs])
                    for n in ranks["parameter"]}
        pit = {"held-out mass (first per rep, PIT)":
               np.array([rec["heldout"][0]["pit"] for rec in sbc_recs if rec["heldout"]])}
        figs["ranks"] = fg.rank_histograms_figure(rank_arr, sbc.rank_draws, 10, pit)
        n_low = int((ranks["p_value"] < 0.05).sum())
        sections.append(pg.section(
            "ranks", "Rank uniformity (simulation-based calibration)",
            pg.paragraph("Histogram of the rank of the true value among the thinned posterior "
                         "draws, per parameter, in 10 bins; the grey band is where 99 % of bin "
                         "counts fall when ranks are uniform. A U shape means intervals too "
                         "narrow, a hump too wide, a slope a bias. The chi-square test (9 "
                         "degrees of freedom) gives a p-value per parameter; with "
                         f"{len(ranks)} parameters about {0.05 * len(ranks):.1f} p-values "
                         f"below 0.05 are expected by chance alone (here {n_low}); the "
                         "Bonferroni column corrects for the number of parameters. The last "
                         "panel is the PIT of the held-out masses (uniform if calibrated)."),
            pg.figure(figs["ranks"], "rank histograms"), pg.table(ranks)))
        sections.append(pg.section(
            "per-parameter", "Coverage per parameter",
            pg.paragraph("The same coverage check for each parameter on its own (exact "
                         "binomial: the replications are independent). With "
                         f"{len(params)} rows, a few intervals missing their nominal level "
                         "are expected by chance (about 5 %)."),
            pg.table(params.drop(columns=["test", "n_eff"]))))
    if len(filt):
        figs["filter"] = fg.filter_coverage_figure(filt, FILTER_2SD_BAND)
        sections.append(pg.section(
            "filter", "Filter: 2-sd coverage and NEES",
            pg.paragraph(f"Short synthetic runs (duration scale {filter_config.duration_scale}) "
                         f"filtered with method '{filter_config.method}'"
                         f"{' (smoothed)' if filter_config.smooth and filter_config.method != 'paper' else ''}"
                         ": fraction of samples whose truth lies within 2 sd of the estimate "
                         f"(target {FILTER_2SD_BAND[0]:.2f}-{FILTER_2SD_BAND[1]:.2f}), and the "
                         "normalised estimation error squared averaged over "
                         f"{filter_config.nees_per_run} sample(s) per run at uniformly drawn "
                         "times, with the 95 % chi-square band of that mean (1 dof a sample). "
                         "The samples of a run are correlated (the scope's mismatch is constant "
                         "over a run), so only different runs give independent NEES terms, and "
                         "the 2-sd fraction's 95 % interval (ci_low_runs, ci_high_runs) counts "
                         "runs, not samples (conservative). A method with "
                         "no uncertainty (the paper's) shows empty cells."),
            pg.figure(figs["filter"], "filter coverage"), pg.table(filt)))
    if diag:
        sections.append(pg.section(
            "diagnostics", "Sampler diagnostics over the replications",
            pg.paragraph("Short chains are used in each replication (see above); R-hat and "
                         "ESS are over all posterior variables of a replication. Divergent "
                         "transitions would bias the posterior of the replication they occur "
                         "in."),
            pg.table(pd.DataFrame([diag])),
            *([pg.paragraph("Warning: the replications were made with more than one version "
                            "of the calibration code (code_versions); remove OUT/reps and "
                            "rerun for a study of one version.", cls="warn")]
              if "," in str(diag.get("code_versions", "")) else [])))
    if failures:
        sections.append(pg.section("failures", "Failed replications",
                                   pg.bullets(list(failures))))

    for name, data in figs.items():
        _write_png(data, out / "figures" / f"{name}.png")
    html = pg.render("endostate: coverage study", f"{r} removal-model replications, "
                     f"{len(flt_recs)} filter replications; levels {', '.join(map(str, LEVELS))}",
                     sections, footer="Made by endostate.validation.coverage.run_coverage.")
    page = out / "coverage.html"
    pg.write_page(html, page)

    md = ["# endostate coverage study", "",
          f"{r} removal-model replications, {len(flt_recs)} filter replications, seed {seed}. "
          f"Result: {verdict}.", "", "Page: `coverage.html`; figures in `figures/`.", ""]
    if len(levels):
        md += ["## Coverage per level (95 % Clopper-Pearson intervals)", "",
               pg.markdown_table(levels), ""]
    if len(ranks):
        md += ["## Rank uniformity (chi-square, 10 bins)", "", pg.markdown_table(ranks), ""]
    if len(filt):
        md += ["## Filter", "", pg.markdown_table(filt), ""]
    if diag:
        md += ["## Diagnostics", "", pg.markdown_table(pd.DataFrame([diag])), ""]
    if failures:
        md += ["## Failed replications", ""] + [f"- {f}" for f in failures] + [""]
    write_text("\n".join(md), out / "summary.md")
    return page
