"""The coverage study's page: coverage.html, summary.md and figures/ (see :mod:`endostate.validation.coverage`).

:func:`coverage_data` gathers the study's tables and counts into a
:class:`CoverageData`; one function a section turns it into a
:class:`~endostate.report.page.Section` (figures drawn there) whose template,
``endostate/report/templates/coverage/<anchor>.html.j2``, holds the prose;
:func:`coverage_sections` lists those that apply (a section without data is
left out); :func:`write_coverage_page` writes the page, the summary
(``coverage/summary.md.j2``) and the figures.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd

from endostate.io import atomic_path, write_text
from endostate.report import figures as fg
from endostate.report.page import (Figure, MarkdownText, Section, Table, render_markdown,
                                   render_page, write_page)

class CoverageData(NamedTuple):
    """What the coverage page shows.

    levels, parameters, ranks, filter: the tables of
    :func:`endostate.validation.coverage.summarize` (possibly empty);
    diagnostics: one row of sampler diagnostics over the replications (empty
    dict: none); sbc_recs: the removal-model replications' records (ranks,
    held-out PITs); reps, filter_reps: how many of each came back;
    filter_scoped: filter replications whose calibration wrote a pose [scope]; failures:
    one line a failed replication; sbc, filter_config: the study's settings;
    levels_nominal: the nominal levels; filter_band: the 2-sd target band.
    """

    levels: pd.DataFrame
    parameters: pd.DataFrame
    ranks: pd.DataFrame
    filter: pd.DataFrame
    diagnostics: dict
    sbc_recs: list
    reps: int
    filter_reps: int
    filter_scoped: int
    failures: tuple[str, ...]
    sbc: object
    filter_config: object
    seed: int
    seconds: float
    levels_nominal: tuple[float, ...]
    filter_band: tuple[float, float]

    @property
    def tested(self) -> pd.DataFrame:
        """The levels rows that are tests (not for information)."""
        return self.levels.loc[self.levels["test"]] if len(self.levels) else self.levels

    @property
    def passed(self) -> bool:
        """Every tested level's nominal coverage inside its 95 % binomial interval."""
        t = self.tested
        return bool(len(t) and t["nominal_inside"].all())


def coverage_data(tables: dict, sbc_recs: list[dict], flt_recs: list[dict], sbc, filter_config,
                  failures: Sequence[str], seed: int, seconds: float, levels: Sequence[float],
                  filter_band: tuple[float, float]) -> CoverageData:
    """The page's data from what :func:`endostate.validation.coverage.run_coverage` found."""
    return CoverageData(levels=tables["levels"], parameters=tables["parameters"],
                        ranks=tables["ranks"], filter=tables["filter"],
                        diagnostics=dict(tables["diagnostics"] or {}), sbc_recs=list(sbc_recs),
                        reps=len(sbc_recs), filter_reps=len(flt_recs),
                        filter_scoped=sum(bool(r.get("scope")) for r in flt_recs),
                        failures=tuple(failures),
                        sbc=sbc, filter_config=filter_config, seed=seed, seconds=seconds,
                        levels_nominal=tuple(levels), filter_band=tuple(filter_band))


def verdict(d: CoverageData) -> str:
    """The study's result in one sentence."""
    if not len(d.tested):
        return "no removal-model replications: no nominal level tested"
    if d.passed:
        return "every tested level's nominal coverage lies inside its 95 % binomial interval"
    return ("NOT every tested level's nominal coverage lies inside its 95 % binomial interval "
            "(see the table)")


def overview_section(d: CoverageData) -> Section:
    """What the page checks, the study's size and settings, and the result."""
    return Section("overview", "What this page checks", "coverage/overview.html.j2", {
        "reps": d.reps, "failed": sum(f.startswith("sbc") for f in d.failures),
        "filter_reps": d.filter_reps, "seed": d.seed, "sbc": d.sbc, "verdict": verdict(d),
        "seconds": d.seconds})


def coverage_section(d: CoverageData) -> Section | None:
    """Coverage of the central intervals against their nominal levels."""
    if not len(d.levels):
        return None
    show = d.levels.copy()
    show["test"] = np.where(show["test"], "test", "info")
    return Section("coverage", "Coverage of central intervals", "coverage/coverage.html.j2", {
        "figure": Figure(fg.coverage_figure(d.levels), "coverage against nominal level"),
        "table": Table(show)})


def ranks_section(d: CoverageData) -> Section | None:
    """SBC rank histograms and their chi-square tests, with the held-out PIT."""
    if not len(d.ranks):
        return None
    rank_arr = {n: np.array([rec["parameters"][n]["rank"] for rec in d.sbc_recs])
                for n in d.ranks["parameter"]}
    pit = {"held-out mass (first per rep, PIT)":
           np.array([rec["heldout"][0]["pit"] for rec in d.sbc_recs if rec["heldout"]])}
    png = fg.rank_histograms_figure(rank_arr, d.sbc.rank_draws, 10, pit)
    return Section("ranks", "Rank uniformity (simulation-based calibration)",
                   "coverage/ranks.html.j2", {
                       "figure": Figure(png, "rank histograms"), "table": Table(d.ranks),
                       "n_parameters": len(d.ranks), "expected_low": 0.05 * len(d.ranks),
                       "n_low": int((d.ranks["p_value"] < 0.05).sum())})


def per_parameter_section(d: CoverageData) -> Section | None:
    """Coverage of each parameter on its own."""
    if not len(d.ranks):
        return None
    return Section("per-parameter", "Coverage per parameter", "coverage/per_parameter.html.j2", {
        "n_rows": len(d.parameters),
        "table": Table(d.parameters.drop(columns=["test", "n_eff"]))})


def filter_section(d: CoverageData) -> Section | None:
    """The filter's 2-sd coverage and NEES on short synthetic runs."""
    if not len(d.filter):
        return None
    fc = d.filter_config
    return Section("filter", "Filter: 2-sd coverage and NEES", "coverage/filter.html.j2", {
        "figure": Figure(fg.filter_coverage_figure(d.filter, d.filter_band), "filter coverage"),
        "table": Table(d.filter), "duration_scale": fc.duration_scale, "method": fc.method,
        "smoothed": bool(fc.smooth and fc.method != "paper"), "nees_per_run": fc.nees_per_run,
        "band": d.filter_band, "calibrated": bool(fc.calibrate),
        "runs": d.filter_reps, "scoped": d.filter_scoped})


def diagnostics_section(d: CoverageData) -> Section | None:
    """Sampler diagnostics over the replications (and a warning if code versions mix)."""
    if not d.diagnostics:
        return None
    return Section("diagnostics", "Sampler diagnostics over the replications",
                   "coverage/diagnostics.html.j2", {
                       "table": Table(pd.DataFrame([d.diagnostics])),
                       "mixed_versions": "," in str(d.diagnostics.get("code_versions", ""))})


def failures_section(d: CoverageData) -> Section | None:
    """One line a failed replication."""
    if not d.failures:
        return None
    return Section("failures", "Failed replications", "coverage/failures.html.j2",
                   {"failures": list(d.failures)})


#: The page's sections in order (each: CoverageData -> Section, or None when it has no data).
COVERAGE_SECTIONS = (overview_section, coverage_section, ranks_section, per_parameter_section,
                     filter_section, diagnostics_section, failures_section)


def coverage_sections(d: CoverageData) -> list[Section]:
    """The sections that apply, in page order."""
    return [s for s in (make(d) for make in COVERAGE_SECTIONS) if s is not None]


def summary_markdown(d: CoverageData) -> str:
    """summary.md of the study."""
    return render_markdown(
        "coverage/summary.md.j2", reps=d.reps, filter_reps=d.filter_reps, seed=d.seed,
        verdict=MarkdownText(verdict(d)),  # made here: no markup
        levels=Table(d.levels) if len(d.levels) else None,
        ranks=Table(d.ranks) if len(d.ranks) else None,
        filter=Table(d.filter) if len(d.filter) else None,
        diagnostics=Table(pd.DataFrame([d.diagnostics])) if d.diagnostics else None,
        failures=list(d.failures))


def _write_png(data: bytes, path: Path) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_coverage_page(out: Path, tables: dict, sbc_recs: list[dict], flt_recs: list[dict],
                        sbc, filter_config, failures: Sequence[str] = (), seed: int = 0,
                        seconds: float = float("nan"), *, levels: Sequence[float],
                        filter_band: tuple[float, float]) -> Path:
    """Write OUT/coverage.html (self-contained), OUT/summary.md and OUT/figures/*.png.

    levels, filter_band: the study's nominal levels and the filter's 2-sd target
    band (:data:`endostate.validation.coverage.LEVELS`, ``FILTER_2SD_BAND``).
    """
    out = Path(out)
    d = coverage_data(tables, sbc_recs, flt_recs, sbc, filter_config, failures, seed, seconds,
                      levels, filter_band)
    sections = coverage_sections(d)
    for s in sections:
        f = s.data.get("figure")
        if f is not None:
            _write_png(f.png, out / "figures" / f"{s.anchor}.png")
    html = render_page("endostate: coverage study",
                       f"{d.reps} removal-model replications, {d.filter_reps} filter "
                       f"replications; levels {', '.join(map(str, d.levels_nominal))}",
                       sections, footer="Made by endostate.validation.coverage.run_coverage.")
    page = out / "coverage.html"
    write_page(html, page)
    write_text(summary_markdown(d), out / "summary.md")
    return page
