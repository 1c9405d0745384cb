"""What to trust: plain-language flags from a calibration (the report's last section).

Three kinds of problem, each a pure function of arrays:

- weak identifiability: pairs of parameters whose posterior correlation (log
  scale for positive parameters) exceeds ``CORRELATION_MAX`` in magnitude (the
  data pin down a combination, not each one), and parameters whose posterior
  sd is more than ``PRIOR_RATIO_MAX`` of the prior's (the data say little:
  the interval is mostly the prior);
- runs the model fits badly: a measured mass outside the central 99 % posterior
  predictive interval, i.e. a predictive PIT below ``PIT_TAIL`` or above
  1 - ``PIT_TAIL``;
- sampler diagnostics warnings (R-hat, ESS, divergences, E-BFMI), as
  :func:`endostate.calibrate.fit.diagnostic_warnings` words them;

and one statement of what a new batch costs (:func:`new_batch_cost`,
:func:`new_batch_flag`): how much wider the predictive interval of a run is when
its batch is one the calibration never saw, and how many batches informed the
batch spread behind that (a warning below ``SPREAD_BATCHES_MIN`` batches: the
spread, and so every new-batch interval, then rests mostly on its prior).
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np
import pandas as pd

from endostate.report.parameters import analysis_scale, label

CORRELATION_MAX = 0.8
PRIOR_RATIO_MAX = 0.9
PIT_TAIL = 0.005
#: Fewer calibration batches than this: the batch spread rests mostly on its prior.
SPREAD_BATCHES_MIN = 3


class Flag(NamedTuple):
    """One finding: kind ("identifiability", "prior", "fit", "sampler", "ok") and text."""

    kind: str
    text: str
    warning: bool = True


def correlated_pairs(post: Mapping[str, np.ndarray], threshold: float = CORRELATION_MAX
                     ) -> list[tuple[str, str, float]]:
    """Pairs (a, b, r) with |r| > threshold, strongest first."""
    names = list(post)
    x = np.vstack([analysis_scale(n, post[n]) for n in names])
    ok = np.std(x, axis=1) > 0
    r = np.full((len(names), len(names)), np.nan)
    if ok.sum() >= 2:
        r[np.ix_(ok, ok)] = np.corrcoef(x[ok])
    out = [(names[i], names[j], float(r[i, j])) for i in range(len(names))
           for j in range(i + 1, len(names)) if np.isfinite(r[i, j]) and abs(r[i, j]) > threshold]
    return sorted(out, key=lambda t: -abs(t[2]))


def prior_ratios(post: Mapping[str, np.ndarray], prior: Mapping[str, np.ndarray]) -> dict:
    """Posterior sd / prior sd per parameter (on the analysis scale)."""
    out = {}
    for n, d in post.items():
        if n in prior and len(prior[n]) > 1:
            sp = float(np.std(analysis_scale(n, prior[n]), ddof=1))
            out[n] = float(np.std(analysis_scale(n, d), ddof=1)) / sp if sp > 0 else np.nan
    return out


def predictive_pit(draws: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """PIT of each measured value under its predictive draws: (S, R), (R,) -> (R,)
    (NaN where nothing was measured)."""
    d = np.asarray(draws, float)
    m = np.asarray(measured, float)
    pit = np.mean(d < m[None, :], axis=0)
    return np.where(np.isfinite(m), pit, np.nan)


def flags(post: Mapping[str, np.ndarray], prior: Mapping[str, np.ndarray],
          runs: pd.DataFrame, sampler_warnings: Sequence[str],
          correlation_max: float = CORRELATION_MAX, prior_ratio_max: float = PRIOR_RATIO_MAX,
          pit_tail: float = PIT_TAIL) -> list[Flag]:
    """All findings, warnings first; one "ok" line per clean check.

    runs: run_id, measured_mg, pit, in_calibration (rows without a measurement
    are skipped).
    """
    out: list[Flag] = []
    pairs = correlated_pairs(post, correlation_max)
    if pairs:
        listed = "; ".join(f"{label(a)} and {label(b)} (r = {r:+.2f})" for a, b, r in pairs)
        text = (f"strongly correlated in the posterior (|r| > {correlation_max}): {listed}. "
                "The data fix a combination of each pair rather than each one: read "
                "their intervals together, not one by one.")
        if any(a.startswith("kappa") and b.startswith("kappa") for a, b, _ in pairs):
            text += (" Batch kappas moving with each other and with the population kappa "
                     "are expected when the batch spread is small against the common "
                     "uncertainty (they share the common level); predictions draw them "
                     "jointly, so their intervals account for it.")
        out.append(Flag("identifiability", text))
    if not pairs:
        out.append(Flag("ok", f"no pair of parameters has |posterior correlation| above "
                              f"{correlation_max}.", warning=False))
    ratios = prior_ratios(post, prior)
    weak = [(n, r) for n, r in ratios.items() if np.isfinite(r) and r > prior_ratio_max]
    for n, r in weak:
        out.append(Flag("prior", f"{label(n)}: the posterior is not much narrower than the "
                                 f"prior (sd ratio {r:.2f}); the data say little about it and "
                                 "its interval mostly restates the prior."))
    if not weak and ratios:
        out.append(Flag("ok", f"every parameter's posterior sd is below {prior_ratio_max} "
                              "of its prior's: the data inform each one.", warning=False))
    m = runs.loc[np.isfinite(runs["measured_mg"].astype(float))]
    bad = m.loc[(m["pit"] < pit_tail) | (m["pit"] > 1 - pit_tail)]
    for rec in bad.itertuples(index=False):
        where = "in the calibration" if rec.in_calibration else "not in the calibration"
        side = "more" if rec.pit > 0.5 else "less"
        out.append(Flag("fit", f"run {rec.run_id} ({where}): measured {rec.measured_mg:.2f} mg, "
                               f"{side} than the model's 99 % predictive interval allows "
                               f"(PIT {rec.pit:.4f}); check the run's log and weighing, or the "
                               "model misses something about it."))
    if len(m) and bad.empty:
        out.append(Flag("ok", f"every one of the {len(m)} weighed runs lies inside its 99 % "
                              "predictive interval.", warning=False))
    for w in sampler_warnings:
        out.append(Flag("sampler", w))
    if not sampler_warnings:
        out.append(Flag("ok", "the sampler diagnostics (R-hat, ESS, divergences, E-BFMI) "
                              "raise no warning.", warning=False))
    return sorted(out, key=lambda f: not f.warning)


class NewBatchCost(NamedTuple):
    """What predicting a run of a new batch costs, over the runs of calibrated batches.

    level: of the central predictive interval; runs: how many runs were compared;
    rel_width_seen, rel_width_new: median over runs of the interval's width over
    its median (the run in its own batch; the same run in a new batch); ratio:
    median over runs of width new / width seen; batches: calibration batches
    (they informed the batch spread); batch_sd: posterior median and central 90 %
    interval (low, high) of the batch sd of log kappa.
    """

    level: float
    runs: int
    rel_width_seen: float
    rel_width_new: float
    ratio: float
    batches: int
    batch_sd: tuple[float, float, float]


def new_batch_cost(seen_mg: np.ndarray, new_mg: np.ndarray, batches: int,
                   batch_sd: np.ndarray, level: float = 0.9) -> NewBatchCost:
    """Interval widths of the same runs in their batch and in a new one: (S, R) draws
    each, the same columns; batch_sd (S,) draws of the batch sd of log kappa."""
    q = np.round([(1 - level) / 2, 0.5, (1 + level) / 2], 12)
    lo_s, med_s, hi_s = np.quantile(np.asarray(seen_mg, float), q, axis=0)
    lo_n, med_n, hi_n = np.quantile(np.asarray(new_mg, float), q, axis=0)
    w_s, w_n = hi_s - lo_s, hi_n - lo_n
    sd = np.quantile(np.asarray(batch_sd, float), [0.5, 0.05, 0.95])
    return NewBatchCost(level=level, runs=int(w_s.shape[0]),
                        rel_width_seen=float(np.median(w_s / med_s)),
                        rel_width_new=float(np.median(w_n / med_n)),
                        ratio=float(np.median(w_n / w_s)), batches=int(batches),
                        batch_sd=(float(sd[0]), float(sd[1]), float(sd[2])))


def new_batch_flag(cost: NewBatchCost, min_batches: int = SPREAD_BATCHES_MIN) -> Flag:
    """The statement of :func:`new_batch_cost` in plain words; a warning when fewer
    than ``min_batches`` batches informed the batch spread."""
    pct = round(100 * cost.level)
    med, lo, hi = cost.batch_sd
    b = f"{cost.batches} batch" + ("" if cost.batches == 1 else "es")
    text = (f"a run of a new batch (a new wheel, a new day's setup) gets a {pct} % predictive "
            f"interval {cost.ratio:.1f} times as wide as the same run in a calibrated batch: "
            f"{100 * cost.rel_width_new:.0f} % of its median against "
            f"{100 * cost.rel_width_seen:.0f} % (medians over the {cost.runs} runs of "
            f"calibrated batches). The batch spread behind it (sd of log kappa between "
            f"batches, {med:.3f}, 90 % {lo:.3f}-{hi:.3f}) was informed by {b}")
    warn = cost.batches < min_batches
    text += (": with so few it rests mostly on its prior, and so does every new-batch "
             "interval; calibrate on more batches to narrow it." if warn else ".")
    return Flag("new batch", text, warning=warn)
