"""Sensor-gain calibration of a scope against a reference tip force (DESIGN 3.5, 9).

The load cell reads the cable tension (DESIGN 3.5)::

    F_cell = a1 delta + a0 + G F + chatter + noise

DESIGN 6 lets a scope's a1, a0 and G be off the model file's by up to 5 %; the
filter carries the errors of a1 and G as states (eps_a1, eps_g of
:mod:`endostate.estimate.endoscope`), but no sensor of the scope sees G: its
error goes straight into the force. On a bench (the paper's Fig. 7 and its
dynamometer), a reference load cell at the tip measures F; logs with that
reference column give a1, a0 and G with their covariance.

Fit (:func:`fit_cable_tension`, pure, numpy):

* One-spindle-period window means (T_w = 60 / rpm s, the filter's load-cell
  boxcar): a window of exactly one period nulls every spindle harmonic, so
  chatter, if the spindle ran, is not taken for tension. Windows tile each
  log's time from its first sample; a window is kept when its samples (with
  finite delta, F_cell and reference) cover at least ``MIN_WINDOW_COVERAGE``
  of a period.
* Linear least squares of window-mean F_cell on (delta, 1, F_ref), each window
  weighted by its sample count (variance of a mean of white noise). With a
  flat prior this is the posterior mean; the covariance is the Newey-West
  (Bartlett kernel, ``HAC_BANDWIDTH_S`` of lags) sandwich of the window
  residuals, per log, so residuals correlated over time (chatter leaking
  through a window when the spindle is off nominal, a slow model error)
  widen the stated uncertainty instead of being counted as independent
  information. Each variance is kept at least at the white-noise one,
  s^2 (X'WX)^-1 (a congruence D cov D, so the matrix stays positive
  definite): with white residuals the sandwich only adds estimation noise and
  a small downward bias (it is built from estimated residuals).
* Errors in the regressors (LVDT noise in delta, the reference's noise in
  F_ref) bias a slope by var(noise) / var(regressor) of the window means:
  about 1e-6 for a session of presses 0.5-5 N at bends 95-150 deg, far below
  the fit's own sd, and left out.
* The joint stiffness and the pose discrepancy are not in this fit: they need
  the tip pose, whose relation to the force goes through the unknown,
  creeping slack. The camera fixes give them (below).

Pose calibration (:func:`fit_scope_prior`), where the logs carry camera
fixes: the endoscope filter (estimate/endoscope.py), with the fitted gains and
the camera on, runs through the logs one after another, each log's final
posterior of (c_1..c_N, d_x, d_y) (joint log compliances, pose discrepancy:
constants of the scope) the next log's prior. The first log starts from the
[filter] priors with a base-to-tip grade of the compliances added
(:func:`calibration_prior`, calibration_stiffness_grade_log_sd): the i.i.d.
prior alone holds a tapered scope's compliances near their mean where the
bench's poses inform them weakly, and states them far too sure (docs/decisions.md,
"The pose calibration's prior allows a graded stiffness"). The last posterior is the
scope's prior in the written file (``[scope]``, params.ScopePrior), so a run
without a camera starts from what the bench's camera saw of this scope
instead of the wide priors a scope of unknown stiffness and mechanics needs.
The bench camera's own calibration k (offset, rotation about the base, scale
error: estimate/endoscope.py, camera_frame) is in the chain's state too, prior
calibration_camera_*: without it a camera error is read as the scope's pose
discrepancy, which then biases every run without a camera. The free fixes at
the session's bends give k (the free shape is geometry), the loaded ones (c, d);
where the bench also fixed a target of known pose (``--camera-target``,
estimate/camera_target.py), that fit is k's prior instead of the
calibration_camera_* sds, and k is measured apart from the scope's shape.
k is written, and the runs then carry it as constants of their state, only
where its chi-square against an exact camera passes the
``CAMERA_CALIBRATION_LEVEL`` quantile (:func:`camera_test`); else the camera is
taken as exact and the written (c, d) is the posterior given k = 0, as the
filter without k would have found it: with an exact camera the bench's k is
off 0 by its sd (about 0.1 mm of offset and 0.2 deg of rotation on a 12-press
session), and carried into the runs it would add that to every camera-on tip
error (0.2 deg is 0.2-0.25 mm at the tip, 60-74 mm from the base; docs/decisions.md,
"The bench camera's calibration").
It is written only where the mechanics model holds on the logs: each log's
applied fixes have a mean NIS per element of at most
``MAX_POSE_NIS_PER_DOF`` and the gate refused at most
``MAX_REFUSED_FIX_SHARE`` of its fixes (a model that fails there, joint
friction say, or a camera noisier than its stated sd, would narrow the prior
on a wrong shape), and the logs hold at least ``MIN_LOADED_FIXES`` fixes
under load (reference above ``MIN_FORCE_RANGE_N``). The written prior is
that posterior as it is: the scope is taken to be what the bench saw
(calibrate again when it may have changed; docs/decisions.md says why no
drift term is added). Otherwise the file keeps
the base file's priors and the calibration says why. A ``[scope]`` of the
base file is not carried over: a new session calibrates afresh.

Misfit (:func:`misfit_rel_sd`): window residuals beyond the stated noise are
an error of the relation itself (a load cell that is not linear: the fit
takes its chord, and the force is off by the bow). Through G and relative to
the session's rms force, that misfit is added in quadrature to G's narrowed
prior, so the calibrated force is not stated closer than the calibration
fits (0 where the residuals are within the noise, as on a linear cell).

Force walk (:func:`fit_force_walk`): over the presses' holds the reference
sees the contact force wander on its own (DESIGN 6), which the filter models as
a walk of intensity force_walk_n_per_sqrt_s^2 + (force_walk_rel_per_sqrt_s
F)^2. Increments of the reference's window means over ``FORCE_WALK_LAG_S``,
less those over one window (the reference's white noise cancels), relative to
the force, give the relative walk with the absolute floor held at the base
file's. Holds are found by their increments: a pair whose relative increment
lies beyond ``HOLD_CLIP_SDS`` robust sds is a ramp, and pairs within
``HOLD_MARGIN_S`` of one are left out too. Where the bench shows a larger walk
than the base file's (a contact that wanders more than assumed), the file takes
it; a smaller one is not written, since a steady bench fixture says nothing of
the runs' contact being steadier (docs/decisions.md, "The force walk from the
bench").

Checks (each one line, :class:`~endostate.errors.EndostateInputError`): a log
without the reference column; too short a session (less than
``MIN_SESSION_S`` of usable windows); no presses (the reference spans less
than ``MIN_FORCE_RANGE_N``: G is not identifiable); a single bend (delta spans
less than ``MIN_DELTA_RANGE_MM``: a1 and a0 are not separable from G's
offset); a reference that disagrees with the load cell (a log's residual rms
more than ``MAX_RESIDUAL_RATIO`` times the noise the model file states, or a
fitted a1 or G more than ``MAX_GAIN_OFFSET`` off the model file's: DESIGN 6
allows 5 %, so the reference's units, sign or timing are wrong); a fit whose
relative sd of a1 or G exceeds ``MAX_FIT_REL_SD``. Each log that
identifies the fit alone is checked alone first (so the log named is the one
that disagrees), then the pooled fit.

:func:`calibrate_sensors` (``endostate calibrate-sensors``) reads the logs,
fits, and writes a scope-specific model file: the base model file with
``intrinsic_slope_n_per_mm``, ``intrinsic_offset_n`` and ``force_gain``
replaced by the fit and the filter's priors ``intrinsic_slope_rel_sd`` and
``force_gain_rel_sd`` narrowed to the fit's relative sds (floored at
``PRIOR_REL_SD_FLOOR``), ``force_walk_rel_per_sqrt_s`` where the bench's walk
exceeds it, and the pose calibration's ``[scope]`` where it
holds, each with its unit and a source naming the logs by sha256 and the
command. Every other key of the base file is carried over as it is.
"""

from __future__ import annotations

import hashlib
import json
import re
import shlex
import tomllib
from pathlib import Path
from typing import Any, NamedTuple, Optional, Sequence

import numpy as np
from scipy.stats import chi2

from endostate.errors import EndostateInputError
from endostate.estimate import endoscope as E
from endostate.estimate.camera_target import (CameraTargetFit, fit_camera_target,
                                              read_camera_target)
from endostate.io import SensorLog, atomic_path, numeric_column, read_log, read_table
from endostate.params import (SCHEMA, SCOPE_CAMERA_SCHEMA, SCOPE_SCHEMA, Model, ScopePrior,
                              default_model_path, load_model, model_from_text)

__all__ = ["MIN_WINDOW_COVERAGE", "HAC_BANDWIDTH_S", "MIN_SESSION_S", "MIN_FORCE_RANGE_N",
           "MIN_DELTA_RANGE_MM", "MAX_RESIDUAL_RATIO", "MAX_GAIN_OFFSET", "MAX_FIT_REL_SD",
           "PRIOR_REL_SD_FLOOR",
           "DEFAULT_REFERENCE_SD_N", "PARAMETERS", "WindowMeans", "TensionFit",
           "SensorCalibration", "window_means", "fit_cable_tension", "calibrate_sensors",
           "calibrated_model_text", "read_calibration_log", "MIN_LOADED_FIXES",
           "MAX_POSE_NIS_PER_DOF", "MAX_REFUSED_FIX_SHARE", "PoseCalibration",
           "fit_scope_prior", "camera_test", "CAMERA_CALIBRATION_LEVEL", "scope_model_text",
           "misfit_rel_sd", "ForceWalkFit",
           "fit_force_walk", "FORCE_WALK_LAG_S", "HOLD_CLIP_SDS", "HOLD_MARGIN_S",
           "MIN_HOLD_S"]

#: A window is kept when its finite samples cover at least this share of a period.
MIN_WINDOW_COVERAGE = 0.9
#: Newey-West bandwidth, s: residual correlations up to this lag widen the sds.
HAC_BANDWIDTH_S = 1.0
#: Least usable session time, s (a few presses of a few seconds).
MIN_SESSION_S = 10.0
#: Least span of the reference's window means, N (below: "no presses").
MIN_FORCE_RANGE_N = 0.5
#: Least span of the LVDT's window means, mm (about 10 deg of bend).
MIN_DELTA_RANGE_MM = 1.0
#: A log whose residual rms exceeds this many times the stated noise disagrees.
MAX_RESIDUAL_RATIO = 5.0
#: A fitted a1 or G this far (relative) off the model file's is refused
#: (DESIGN 6: a scope's gains are within 5 % of the model's).
MAX_GAIN_OFFSET = 0.25
#: Largest relative sd of a fitted a1 or G that counts as a calibration (the
#: uncalibrated filter prior is 0.024, DESIGN 6's +-5 %).
MAX_FIT_REL_SD = 0.01
#: Floor of the narrowed filter priors of eps_a1, eps_g (relative). Assumed: a
#: scope's gains hold to about 0.1 % between its calibration and its use.
PRIOR_REL_SD_FLOOR = 0.001
#: Reference noise per sample assumed when none is given, N (a bench
#: dynamometer; only used by the residual check).
DEFAULT_REFERENCE_SD_N = 0.01
#: Least camera fixes under load (reference above MIN_FORCE_RANGE_N) over the
#: logs for a pose calibration (a 12-press session has about 1,000).
MIN_LOADED_FIXES = 100
#: Largest mean NIS per observed element of a log's applied camera fixes for a
#: pose calibration. About 1 where the model and the camera's stated sds hold
#: (0.97-1.01 on simulated sessions of 86 s, 2,000 fixes: its sd there is
#: about 0.02); 1.2 lets the camera's stated sd be about 10 % off. Joint
#: friction reads 1.9-2.2, a camera 1.5 times noisier than stated about 2.2, a
#: camera calibration error of DESIGN-like size 1.07-1.43 (docs/decisions.md,
#: "The scope's prior from the bench camera").
MAX_POSE_NIS_PER_DOF = 1.2
#: Largest share of a log's camera fixes its gate may refuse for a pose
#: calibration (simulated sessions: 2-2.5 %, the world's 2 % gross outliers;
#: joint friction 25-40 %).
MAX_REFUSED_FIX_SHARE = 0.1
#: The bench camera's calibration k is written (and the runs carry it as states)
#: only where its chi-square against an exact camera (4 dof) passes this quantile
#: (23.5). Exact cameras' sessions read a tail heavier than the nominal (worlds
#: 110-149: mean 4.6, 3 of 40 past the 0.99 quantile 13.3; docs/decisions.md, "The
#: bench camera's calibration"); the camera_calibration world's (worlds 100-199)
#: 25.7-5560 but one, 5.9 (a camera error the bench cannot see).
CAMERA_CALIBRATION_LEVEL = 0.9999
#: The load cell's curve q is fitted (and written) only where it is this many sds off 0.
MIN_CURVE_Z = 3.0
#: Gauss-Newton steps of the curve's fit at most.
CURVE_ITERATIONS = 20
#: The force walk's fit (:func:`fit_force_walk`): increments of the reference's
#: window means over this lag, s (well inside a hold, where an OU wander of
#: seconds is a walk: 1 - exp(-lag / tau) is lag / tau within 2.5 % for tau >= 2 s).
FORCE_WALK_LAG_S = 0.1
#: A relative increment beyond this many robust sds (1.4826 MAD) is a ramp, not wander.
HOLD_CLIP_SDS = 4.0
#: Windows this close to a ramp's increment are left out too, s (a ramp's tail).
HOLD_MARGIN_S = 0.1
#: Least hold time the walk's fit needs, s (otherwise the base file's walk is kept).
MIN_HOLD_S = 5.0
#: Fitted parameters, in order: (model-file key, unit).
PARAMETERS = (("intrinsic_slope_n_per_mm", "N/mm"), ("intrinsic_offset_n", "N"),
              ("force_gain", "1"))


class WindowMeans(NamedTuple):
    """One-period window means of one log, (W,) each: delta_mm, fcell_n,
    reference_n, count (samples in the window), t_end_s (last sample time)."""

    delta_mm: np.ndarray
    fcell_n: np.ndarray
    reference_n: np.ndarray
    count: np.ndarray
    t_end_s: np.ndarray


class TensionFit(NamedTuple):
    """The fitted cable-tension relation.

    mean: (3,) a1 (N/mm), a0 (N), G; cov: (3, 3) their covariance
    (Newey-West, each variance at least the white one); cov_white: (3, 3) the covariance if residuals were white.
    residual_rms_n: (L,) rms window residual per log, N; expected_sd_n: (L,)
    the rms window noise the stated noise levels give, N; windows: (L,)
    windows used per log; duration_s: usable window time in all, s;
    force_range_n, delta_range_mm: spans of the window means. curve_per_n,
    curve_sd_per_n: the load cell's curve q (reading = T + q T^2, 1/N) and its
    sd, where the windows show it (|q| >= MIN_CURVE_Z sds; 0 otherwise: a
    linear fit, and mean, cov are the linear fit's).
    """

    mean: np.ndarray
    cov: np.ndarray
    cov_white: np.ndarray
    residual_rms_n: np.ndarray
    expected_sd_n: np.ndarray
    windows: np.ndarray
    duration_s: float
    force_range_n: float
    delta_range_mm: float
    curve_per_n: float = 0.0
    curve_sd_per_n: float = 0.0

    @property
    def sd(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


class ForceWalkFit(NamedTuple):
    """What :func:`fit_force_walk` found: rel_per_sqrt_s, sd_per_sqrt_s: the
    tip force's relative walk (1/s^0.5) and its sd, given the absolute floor
    abs_n_per_sqrt_s (N/s^0.5); hold_s: the hold time it used, s (NaN
    estimates where hold_s < MIN_HOLD_S)."""

    rel_per_sqrt_s: float
    sd_per_sqrt_s: float
    abs_n_per_sqrt_s: float
    hold_s: float

    @property
    def found(self) -> bool:
        return bool(self.hold_s >= MIN_HOLD_S and np.isfinite(self.rel_per_sqrt_s))


class PoseCalibration(NamedTuple):
    """What :func:`fit_scope_prior` found. prior: the scope's ScopePrior of
    (c_1..c_N, d_x, d_y), with the camera's calibration k after them where the
    bench saw one (:func:`camera_test`), or None where it is not to be written
    (reason says why); nis_per_dof, refused_share: (L,) per log with camera fixes
    (NaN where a log has none); loaded_fixes: camera fixes under load, all logs;
    camera_chi2: k's chi-square against an exact camera (4 dof); camera: whether
    prior holds k; target: the camera target's fit that was k's prior (None: the
    calibration_camera_* sds)."""

    prior: Optional[ScopePrior]
    reason: str
    nis_per_dof: tuple
    refused_share: tuple
    loaded_fixes: int
    camera_chi2: float = float("nan")
    camera: bool = False
    target: Optional[CameraTargetFit] = None

    def format(self) -> str:
        """One line: what was calibrated, or why not."""
        checks = ", ".join(f"NIS/dof {n:.2f}, {100 * r:.1f} % refused"
                           for n, r in zip(self.nis_per_dof, self.refused_share))
        if self.prior is None:
            return f"pose calibration not written: {self.reason}"
        mean, cov = np.asarray(self.prior.mean), np.asarray(self.prior.cov)
        n = mean.shape[0] - E.N_POSE - (E.N_CAMERA if self.camera else 0)
        sd = np.sqrt(np.diag(cov))
        common = float(np.sqrt(np.mean(cov[:n, :n])))      # sd of the mean log compliance
        text = (f"pose calibration: {self.loaded_fixes} camera fixes under load ({checks}); "
                f"mean log compliance {np.mean(mean[:n]):+.3f} +- {common:.3f}, pose "
                f"discrepancy ({mean[n]:+.3f}, {mean[n + 1]:+.3f}) +- ({sd[n]:.3f}, "
                f"{sd[n + 1]:.3f}) mm")
        i = n + E.N_POSE
        if not self.camera:
            return text + f"; camera taken as exact (chi-square {self.camera_chi2:.1f}, 4 dof)"
        return (text + f"; camera offset ({mean[i]:+.3f}, {mean[i + 1]:+.3f}) +- "
                f"({sd[i]:.3f}, {sd[i + 1]:.3f}) mm, rotation {mean[i + 2]:+.3f} +- "
                f"{sd[i + 2]:.3f} deg, scale error {mean[i + 3]:+.4f} +- {sd[i + 3]:.4f} "
                f"(chi-square {self.camera_chi2:.1f}, 4 dof)")


class SensorCalibration(NamedTuple):
    """What :func:`calibrate_sensors` did: the fit, the base model's a1, a0, G
    (3,), the logs and their sha256, the model file written and its text, and
    the pose calibration (None where not asked), the force walk, and the camera
    target's fit (None without camera_targets)."""

    fit: TensionFit
    base: np.ndarray
    logs: tuple
    sha256: tuple
    reference_column: str
    out: Path
    text: str
    pose: Optional[PoseCalibration] = None
    walk: Optional[ForceWalkFit] = None
    camera_target: Optional[CameraTargetFit] = None

    def format(self) -> str:
        """Fitted values with sds, a line each, the residual check, the pose
        calibration, and where the model file is and what goes with it."""
        lines = []
        for (key, unit), v, sd, b in zip(PARAMETERS, self.fit.mean, self.fit.sd, self.base):
            u = "" if unit == "1" else f" {unit}"
            lines.append(f"{key} = {v:.6g} +- {sd:.2g}{u} (1 sd; model {b:.6g}, "
                         f"{100 * (v / b - 1):+.2f} %)")
        f = self.fit
        lines.append(f"{int(f.windows.sum())} windows, {f.duration_s:.1f} s from "
                     f"{len(self.logs)} log(s); residual rms per window "
                     + ", ".join(f"{r:.3g}" for r in f.residual_rms_n)
                     + " N (stated noise " + ", ".join(f"{e:.3g}" for e in f.expected_sd_n)
                     + " N)")
        if self.walk is not None:
            w = self.walk
            lines.append(f"force walk: {w.rel_per_sqrt_s:.4g} +- {w.sd_per_sqrt_s:.2g} 1/s^0.5 "
                         f"over {w.hold_s:.1f} s of holds" if w.found else
                         f"force walk: not fitted ({w.hold_s:.1f} s of holds, expected at "
                         f"least {MIN_HOLD_S:g} s)")
        if self.camera_target is not None:
            lines.append(self.camera_target.format())
        if self.pose is not None:
            lines.append(self.pose.format())
        lines.append(f"model file: {self.out}")
        lines.append(f"use it with --model {self.out} (filter, monitor); a removal posterior "
                     f"fitted with another model file is refused with it: calibrate the "
                     f"campaign with this file too")
        return "\n".join(lines)


# ---------------------------------------------------------------------------
# Fit (pure)


def window_means(t_s: np.ndarray, delta_mm: np.ndarray, fcell_n: np.ndarray,
                 reference_n: np.ndarray, window_s: float) -> WindowMeans:
    """One-period window means of one log (module doc). Inputs (T,); samples
    with a non-finite delta, F_cell or reference are left out; windows
    covering less than MIN_WINDOW_COVERAGE of a period are dropped."""
    t = np.asarray(t_s, float)
    ok = np.isfinite(delta_mm) & np.isfinite(fcell_n) & np.isfinite(reference_n) & np.isfinite(t)
    empty = WindowMeans(*(np.zeros(0) for _ in range(5)))
    if t.shape[0] < 2 or not ok.any():
        return empty
    dt = float(np.median(np.diff(t)))
    j = np.floor((t - t[0]) / window_s + 1e-6).astype(np.int64)[ok]
    n_win = int(j.max()) + 1
    count = np.bincount(j, minlength=n_win).astype(float)

    def mean(a):
        return np.bincount(j, weights=np.asarray(a, float)[ok], minlength=n_win) / np.maximum(count, 1)

    end = np.full(n_win, -np.inf)
    np.maximum.at(end, j, t[ok])
    keep = count * dt >= MIN_WINDOW_COVERAGE * window_s - 1e-9 * window_s
    return WindowMeans(mean(delta_mm)[keep], mean(fcell_n)[keep], mean(reference_n)[keep],
                       count[keep], end[keep])


def _hac_meat(scores: np.ndarray, lags: int) -> np.ndarray:
    """Newey-West sum over lags 0..lags (Bartlett weights) of score products, (p, p)."""
    s = np.asarray(scores)
    meat = s.T @ s
    for lag in range(1, min(lags, s.shape[0] - 1) + 1):
        g = s[lag:].T @ s[:-lag]
        meat += (1.0 - lag / (lags + 1.0)) * (g + g.T)
    return meat


def fit_cable_tension(windows: Sequence[WindowMeans], window_s: float,
                      noise_sd_n: Sequence[float] | float) -> TensionFit:
    """Fit F_cell = a1 delta + a0 + G F_ref to window means of one or more logs, and
    the load cell's curve F_cell = T + q T^2 (T that line) where they show it.

    windows: per log, from :func:`window_means`; window_s: their period, s;
    noise_sd_n: per log (or one for all) the per-sample noise sd the fit's
    residual check compares with, sqrt(loadcell_sd^2 + (a1 lvdt_sd)^2 +
    (G reference_sd)^2), N. Weighted least squares (weights: window sample
    counts), covariance by the per-log Newey-West sandwich (module doc).
    Raises EndostateInputError("calibration logs", ...) when the windows do
    not identify the fit (too short, no presses, a single bend).
    """
    where = "calibration logs"
    noise = np.broadcast_to(np.asarray(noise_sd_n, float), (len(windows),))
    counts = np.array([w.count.shape[0] for w in windows], int)
    duration = float(counts.sum() * window_s)
    if duration < MIN_SESSION_S:
        raise EndostateInputError(where, f"too short a session: {duration:.3g} s of usable "
                                         f"samples (expected at least {MIN_SESSION_S:g} s of "
                                         f"presses at several bends and forces)")
    d = np.concatenate([w.delta_mm for w in windows])
    y = np.concatenate([w.fcell_n for w in windows])
    r = np.concatenate([w.reference_n for w in windows])
    c = np.concatenate([w.count for w in windows])
    f_range = float(r.max() - r.min())
    d_range = float(d.max() - d.min())
    if f_range < MIN_FORCE_RANGE_N:
        raise EndostateInputError(where, f"no presses: the reference force spans only "
                                         f"{f_range:.3g} N (expected presses spanning at least "
                                         f"{MIN_FORCE_RANGE_N:g} N), so G cannot be fitted")
    if d_range < MIN_DELTA_RANGE_MM:
        raise EndostateInputError(where, f"a single bend: delta spans only {d_range:.3g} mm "
                                         f"(expected at least {MIN_DELTA_RANGE_MM:g} mm, presses "
                                         f"at several bends), so a1 and a0 cannot be separated")
    # centre the regressors for conditioning; map back at the end
    d0, r0 = float(np.average(d, weights=c)), float(np.average(r, weights=c))
    X = np.column_stack([d - d0, np.ones_like(d), r - r0])
    beta_c = np.linalg.solve((X.T * c) @ X, (X.T * c) @ y)
    lin = _sandwich(X, c, y - X @ beta_c, counts, noise, window_s)
    q = q_sd = 0.0
    curve = _fit_curve(X, c, y, beta_c)
    if curve is not None:
        beta_q, q_fit, J, e_q = curve
        cov_q, cov_w_q, rms_q, expected_q = _sandwich(J, c, e_q, counts, noise, window_s)
        sd_q = float(np.sqrt(cov_q[3, 3]))
        if abs(q_fit) >= MIN_CURVE_Z * sd_q:
            beta_c, q, q_sd = beta_q, q_fit, sd_q
            lin = (cov_q[:3, :3], cov_w_q[:3, :3], rms_q, expected_q)
    cov_c, cov_w_c, rms, expected = lin
    # back to (a1, a0, G): a0 = intercept - a1 d0 - G r0
    M = np.array([[1.0, 0.0, 0.0], [-d0, 1.0, -r0], [0.0, 0.0, 1.0]])
    mean = M @ beta_c
    return TensionFit(mean=mean, cov=M @ cov_c @ M.T, cov_white=M @ cov_w_c @ M.T,
                      residual_rms_n=rms, expected_sd_n=expected, windows=counts,
                      duration_s=duration, force_range_n=f_range, delta_range_mm=d_range,
                      curve_per_n=q, curve_sd_per_n=q_sd)


def _sandwich(J: np.ndarray, c: np.ndarray, e: np.ndarray, counts: np.ndarray,
              noise: np.ndarray, window_s: float) -> tuple:
    """(cov (p, p) Newey-West per log, each variance at least the white one;
    cov_white (p, p); residual rms (L,) N; expected rms (L,) N) of a weighted
    least-squares fit with Jacobian J (n, p), weights c (n,) and residuals e (n,)."""
    A = (J.T * c) @ J
    Ainv = np.linalg.inv(A)
    lags = max(1, int(np.ceil(HAC_BANDWIDTH_S / window_s)))
    n, p = J.shape
    meat = np.zeros((p, p))
    rms, expected = np.zeros(len(counts)), np.zeros(len(counts))
    start = 0
    for i, n_i in enumerate(counts):
        sl = slice(start, start + n_i)
        start += n_i
        meat += _hac_meat(J[sl] * (c[sl] * e[sl])[:, None], lags)
        rms[i] = np.sqrt(np.mean(e[sl] ** 2)) if n_i else np.nan
        expected[i] = noise[i] * np.sqrt(np.mean(1.0 / c[sl])) if n_i else np.nan
    cov_hac = n / max(n - p, 1) * Ainv @ meat @ Ainv
    cov_w = float(np.sum(c * e ** 2) / max(n - p, 1)) * Ainv
    # never below the white-noise variance: D cov_hac D, D = diag(max(1, white/hac)^0.5)
    scale = np.sqrt(np.maximum(1.0, np.diag(cov_w) / np.diag(cov_hac)))
    return cov_hac * np.outer(scale, scale), cov_w, rms, expected


def _fit_curve(X: np.ndarray, c: np.ndarray, y: np.ndarray, beta: np.ndarray):
    """Gauss-Newton fit of y = T + q T^2, T = X beta, from the linear fit beta (q =
    0): (beta (3,), q 1/N, Jacobian (n, 4), residuals (n,)) at the solution, or
    None if it does not converge (CURVE_ITERATIONS steps)."""
    def linearized(beta, q):          # (Jacobian, residuals) at (beta, q)
        T = X @ beta
        return (np.column_stack([(1.0 + 2.0 * q * T)[:, None] * X, T ** 2]),
                y - T - q * T ** 2)

    q = 0.0
    for _ in range(CURVE_ITERATIONS):
        J, e = linearized(beta, q)
        step = np.linalg.solve((J.T * c) @ J, (J.T * c) @ e)
        beta, q = beta + step[:3], q + float(step[3])
        if abs(step[3]) <= 1e-12 + 1e-9 * abs(q):
            return (beta, q, *linearized(beta, q))
    return None


def _hold_pairs(rel: np.ndarray, loaded: np.ndarray, margin: int) -> np.ndarray:
    """(P,) bool: the pairs of one log's window means that lie in a hold, of
    their relative increments rel (P,) and whether their mean force is at
    least the hold's least, loaded (P,): loaded, relative increment within
    HOLD_CLIP_SDS robust sds of the kept ones, and no clipped pair within
    margin pairs (iterated to a fixed point)."""
    ok = loaded.copy()
    kernel = np.ones(2 * margin + 1)
    for _ in range(50):
        if ok.sum() < 2:
            return ok
        scale = 1.4826 * float(np.median(np.abs(rel[ok])))
        ramp = loaded & (np.abs(rel) > HOLD_CLIP_SDS * scale)
        new = loaded & ~(np.convolve(ramp.astype(float), kernel, mode="same") > 0)
        if np.array_equal(new, ok):
            break
        ok = new
    return ok


def fit_force_walk(windows: Sequence[WindowMeans], window_s: float,
                   abs_n_per_sqrt_s: float) -> ForceWalkFit:
    """The tip force's relative walk from the reference's window means (module
    doc, "Force walk"). windows: per log, from :func:`window_means`;
    window_s: their period, s; abs_n_per_sqrt_s: the filter's absolute floor
    (force_walk_n_per_sqrt_s), held fixed. The filter's walk intensity is
    abs^2 + (rel F)^2 (estimate/endoscope.py, force_walk_rate); over holds,
    var(y_{k+L} - y_k) - var(y_{k+1} - y_k) = (L - 1) window_s (abs^2 + rel^2
    F^2) for window means of a walk plus white noise, so the reference's noise
    cancels. rel^2 is the mean over hold pairs of that excess over
    (L - 1) window_s F^2, less abs^2 / F^2; its sd is Newey-West with a
    bandwidth of 3 L lags (the pairs overlap over L windows, and their squares'
    correlations reach about that far: at L the sds were about 10 % short on
    synthetic sessions of a known walk)."""
    lag = max(2, int(round(FORCE_WALK_LAG_S / window_s)))
    margin = max(1, int(round(HOLD_MARGIN_S / window_s)))
    terms, meat, count = [], 0.0, 0
    for w in windows:
        y = np.asarray(w.reference_n, float)
        if y.shape[0] <= lag + 1:
            continue
        # pairs must be consecutive windows in time (a dropped window breaks the lag)
        t = np.asarray(w.t_end_s, float)
        n = y.shape[0] - lag
        even = ((np.abs(t[lag:] - t[:-lag] - lag * window_s) < 0.5 * window_s)
                & (np.abs(t[1:n + 1] - t[:n] - window_s) < 0.5 * window_s))
        d_lag = y[lag:] - y[:-lag]
        f = 0.5 * (y[lag:] + y[:-lag])
        loaded = f >= MIN_FORCE_RANGE_N
        ok = _hold_pairs(d_lag / np.where(loaded, f, 1.0), loaded, margin) & even
        d_one = y[1:n + 1] - y[:n]
        terms.append((d_lag[ok] ** 2 - d_one[ok] ** 2) / ((lag - 1) * window_s * f[ok] ** 2)
                     - (abs_n_per_sqrt_s / f[ok]) ** 2)
        count += int(ok.sum())
    hold_s = count * window_s
    if hold_s < MIN_HOLD_S:
        return ForceWalkFit(float("nan"), float("nan"), float(abs_n_per_sqrt_s), hold_s)
    rel2 = float(np.mean(np.concatenate(terms)))
    for z in terms:
        meat += float(_hac_meat((z - rel2)[:, None], 3 * lag)[0, 0])
    sd_rel2 = np.sqrt(meat) / count
    rel = np.sqrt(max(rel2, 0.0))
    # delta method off 0; at 0 the sd of rel is that of sqrt(|rel^2|)
    sd = sd_rel2 / (2.0 * rel) if rel > np.sqrt(sd_rel2) else np.sqrt(sd_rel2)
    return ForceWalkFit(float(rel), float(sd), float(abs_n_per_sqrt_s), hold_s)


def _check_agreement(fit: TensionFit, base: np.ndarray, names: Sequence[str],
                     reference_column: str) -> None:
    ratio = fit.residual_rms_n / fit.expected_sd_n
    worst = int(np.nanargmax(ratio))
    if ratio[worst] > MAX_RESIDUAL_RATIO:
        raise EndostateInputError(
            names[worst], f"reference column '{reference_column}' disagrees with the load cell: "
                          f"residual rms {fit.residual_rms_n[worst]:.3g} N per window, "
                          f"{ratio[worst]:.3g} times the stated noise "
                          f"{fit.expected_sd_n[worst]:.3g} N (expected at most "
                          f"{MAX_RESIDUAL_RATIO:g}; is it the same press, in N, in step?)")
    where = names[0] if len(names) == 1 else "calibration logs"
    for k in (0, 2):
        rel = fit.mean[k] / base[k] - 1.0
        if not abs(rel) <= MAX_GAIN_OFFSET:
            key = PARAMETERS[k][0]
            raise EndostateInputError(
                where, f"reference column '{reference_column}' disagrees with the "
                                    f"load cell: fitted {key} = {fit.mean[k]:.4g} is "
                                    f"{100 * rel:+.0f} % off the model's {base[k]:.4g} (expected "
                                    f"within {100 * MAX_GAIN_OFFSET:.0f} %; check the reference's "
                                    f"units, sign and timing)")


# ---------------------------------------------------------------------------
# Files


def read_calibration_log(path: str | Path, reference_column: str) -> tuple[SensorLog, np.ndarray]:
    """A sensor log (DESIGN 7, validated by :func:`endostate.io.read_log`) and
    its reference column (T,) N (NaN allowed: left out)."""
    path = Path(path)
    log = read_log(path)
    df = read_table(path)
    if reference_column not in df.columns:
        raise EndostateInputError(path, f"no reference column '{reference_column}' (the tip "
                                        f"force of the reference load cell, N; columns: "
                                        f"{', '.join(map(str, df.columns))})")
    ref = numeric_column(df, reference_column, path, allow_nan=True)
    if not np.isfinite(ref).any():
        raise EndostateInputError(path, f"column '{reference_column}': no finite value")
    return log, ref


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.match(key) else json.dumps(key)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if np.isnan(v):
            return "nan"
        if np.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_dumps(doc: dict, header: str = "") -> str:
    """TOML text of a parsed model file: top-level tables as [sections], their
    entries one a line (nested tables inline); dates are not supported."""
    lines = [f"# {h}" for h in header.splitlines()]
    plain = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in plain.items()]
    for section, table in doc.items():
        if not isinstance(table, dict):
            continue
        lines += ["", f"[{_toml_key(section)}]"]
        lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def misfit_rel_sd(fit: TensionFit, windows: Sequence[WindowMeans]) -> float:
    """The tension relation's misfit as a relative force error: the window
    residuals' rms beyond the stated noise (pooled over the logs, weighted by
    their windows; 0 where the residuals are within it), through G, over the
    rms reference force of the windows. A load cell that is not linear, or any
    error of the relation that varies with the load, shows here; as the
    gain's error it goes straight into the force."""
    w = np.asarray(fit.windows, float)
    excess2 = np.maximum(np.asarray(fit.residual_rms_n) ** 2
                         - np.asarray(fit.expected_sd_n) ** 2, 0.0)
    excess = float(np.sqrt(np.sum(w * excess2) / np.sum(w)))
    rms_ref = _window_rms([m.reference_n for m in windows], windows)
    return excess / abs(float(fit.mean[2])) / rms_ref if rms_ref > 0 else 0.0


def _window_rms(values: Sequence[np.ndarray], windows: Sequence[WindowMeans]) -> float:
    """rms of per-window values (one (W,) array a log), weighted by the windows'
    sample counts; non-finite values left out."""
    v = np.concatenate([np.asarray(a, float) for a in values])
    cnt = np.concatenate([np.asarray(m.count, float) for m in windows])
    ok = np.isfinite(v)
    return float(np.sqrt(np.sum(cnt[ok] * v[ok] ** 2) / np.sum(cnt[ok])))


def curve_rel_sd(fit: TensionFit, windows: Sequence[WindowMeans]) -> float:
    """The load cell's curve's uncertainty as a relative force error: sd(q) times
    the windows' rms T^2 (T = a1 delta + a0 + G F_ref), through G, over their rms
    reference force (0 where no curve is fitted)."""
    if fit.curve_sd_per_n == 0.0:
        return 0.0
    a1, a0, g = (float(v) for v in fit.mean)
    rms_t2 = _window_rms([(a1 * m.delta_mm + a0 + g * m.reference_n) ** 2 for m in windows],
                         windows)
    rms_ref = _window_rms([m.reference_n for m in windows], windows)
    return fit.curve_sd_per_n * rms_t2 / abs(g) / rms_ref if rms_ref > 0 else 0.0


def calibrated_model_text(base_text: str, fit: TensionFit, source: str,
                          floor: float = PRIOR_REL_SD_FLOOR, misfit_rel: float = 0.0,
                          curve_rel: float = 0.0, walk: Optional[ForceWalkFit] = None) -> str:
    """The base model file's text with the fitted a1, a0, G, the load cell's
    curve q (0 where the logs show none) and narrowed eps_a1, eps_g priors
    (module doc); every other key carried over. source: the provenance
    appended to every replaced key's source. misfit_rel: the relation's
    misfit (:func:`misfit_rel_sd`), and curve_rel, the curve's uncertainty
    (:func:`curve_rel_sd`), added in quadrature to G's relative sd: the
    calibrated force is not stated closer than the calibration fits. walk:
    the force walk's fit (:func:`fit_force_walk`); where it found one above
    the base file's force_walk_rel_per_sqrt_s, that key takes it (module doc,
    "Force walk"; None or a smaller walk: the base file's value, its source
    noting the fit)."""
    doc = tomllib.loads(base_text)
    mean, sd = fit.mean, fit.sd
    corr = fit.cov[0, 1] / (sd[0] * sd[1])
    endo, filt = doc.setdefault("endoscope", {}), doc.setdefault("filter", {})
    for k, (key, unit) in enumerate(PARAMETERS):
        extra = f", corr(a1, a0) = {corr:.4f}" if k < 2 else ""
        endo[key] = {"value": float(mean[k]), "unit": SCHEMA["endoscope"][key][1],
                     "source": f"sensor calibration: {key} = {mean[k]:.6g} +- {sd[k]:.2g} {unit} "
                               f"(1 sd, Newey-West{extra}); {source}"}
    for key, k, what in (("intrinsic_slope_rel_sd", 0, "a1"), ("force_gain_rel_sd", 2, "G")):
        rel = float(sd[k] / abs(mean[k]))
        value, misfit = rel, ""
        if k == 2 and (misfit_rel > 0 or curve_rel > 0):
            value = float(np.sqrt(rel ** 2 + misfit_rel ** 2 + curve_rel ** 2))
            misfit = (f", with the fit's misfit {misfit_rel:.3g} (residuals beyond the stated "
                      f"noise, relative to the force) and the load-cell curve's sd "
                      f"{curve_rel:.3g} (relative to the force) in quadrature")
        filt[key] = {"value": max(value, floor), "unit": SCHEMA["filter"][key][1],
                     "source": f"sensor calibration: relative sd of the fitted {what}, {rel:.3g}"
                               f"{misfit}, floored at {floor:g} (assumed: the gains hold to that "
                               f"between calibration and use); {source}"}
    q, q_sd = fit.curve_per_n, fit.curve_sd_per_n
    shown = (f"sensor calibration: the load cell's curve, reading = T + q T^2, q = {q:.4g} +- "
             f"{q_sd:.2g} 1/N (1 sd, Newey-West)" if q_sd > 0 else
             f"sensor calibration: no curve of the load cell shown (q within {MIN_CURVE_Z:g} "
             f"sds of 0): a linear cell")
    filt["loadcell_quadratic_per_n"] = {"value": float(q),
                                        "unit": SCHEMA["filter"]["loadcell_quadratic_per_n"][1],
                                        "source": f"{shown}; {source}"}
    if walk is not None:
        key = "force_walk_rel_per_sqrt_s"
        entry = filt.get(key)
        base_walk = float(entry["value"] if isinstance(entry, dict) else entry)
        if walk.found and walk.rel_per_sqrt_s > base_walk:
            filt[key] = {"value": float(walk.rel_per_sqrt_s), "unit": SCHEMA["filter"][key][1],
                         "source": f"sensor calibration: the reference force's walk over "
                                   f"{walk.hold_s:.1f} s of holds, {walk.rel_per_sqrt_s:.4g} +- "
                                   f"{walk.sd_per_sqrt_s:.2g} 1/s^0.5 (1 sd, Newey-West; with "
                                   f"the floor force_walk_n_per_sqrt_s = "
                                   f"{walk.abs_n_per_sqrt_s:g} N/s^0.5), above the base file's "
                                   f"{base_walk:g}: the contact force wanders more than that "
                                   f"assumed; {source}"}
        elif isinstance(entry, dict):
            seen = (f"{walk.rel_per_sqrt_s:.4g} +- {walk.sd_per_sqrt_s:.2g} 1/s^0.5 over "
                    f"{walk.hold_s:.1f} s of holds, not above it: kept (a steady bench "
                    f"does not make the runs' contact steadier)" if walk.found else
                    f"not fitted: {walk.hold_s:.1f} s of holds (expected at least "
                    f"{MIN_HOLD_S:g} s)")
            entry["source"] += f" (sensor calibration: the reference force's walk {seen})"
    meta = doc.setdefault("meta", {})
    base_name = str(meta.get("name", "model"))
    if not base_name.endswith("_calibrated"):
        meta["name"] = f"{base_name}_calibrated"
    header = ("endostate model file: a scope-specific copy of the base model with its sensor\n"
              "gains (a1, a0, G) and their filter priors from `endostate calibrate-sensors`\n"
              "(DESIGN 3.5, 9). Every other parameter is the base file's.")
    return _toml_dumps(doc, header)


def _posterior_block(est: E.EndoscopeEstimate) -> ScopePrior:
    """The (c, d, k) block of the filter's state posterior at the log's last sample
    (:func:`calibration_prior`'s layout)."""
    mean = np.asarray(est.filtered.state_mean[-1])[E.N_EXTRA:]
    cov = np.asarray(est.filtered.state_cov[-1])[E.N_EXTRA:, E.N_EXTRA:]
    return ScopePrior(mean=mean, cov=0.5 * (cov + cov.T))


def calibration_prior(model: Model, camera: Optional[CameraTargetFit] = None) -> ScopePrior:
    """The pose calibration's starting prior of (c, d, k): the model's [filter]
    priors (its [scope] ignored) with a base-to-tip grade of the log compliances
    added, c_i += g v_i, g ~ N(0, calibration_stiffness_grade_log_sd^2), v_i = 1 -
    2 (i + 1/2) / N, and the camera's calibration k (offset x, y mm, rotation deg,
    scale error) as states with the calibration_camera_* sds, independent (module
    doc, "Pose calibration"), or, where the bench saw a target of known pose
    (camera: estimate/camera_target.py), that fit's mean and covariance.
    (N + 6,) mean, (N + 6, N + 6) covariance."""
    n = model.endoscope.n_links
    f = model.filter
    base = E.filter_scope_prior(f, n)
    m = n + E.N_POSE
    v = np.zeros(m)
    v[:n] = 1.0 - 2.0 * (np.arange(n) + 0.5) / n
    g = float(f.calibration_stiffness_grade_log_sd)
    ksd = np.array([float(f.calibration_camera_offset_sd_mm)] * 2
                   + [float(f.calibration_camera_rotation_sd_deg),
                      float(f.calibration_camera_scale_sd)])
    cov = np.zeros((m + E.N_CAMERA,) * 2)
    cov[:m, :m] = np.asarray(base.cov) + g * g * np.outer(v, v)
    mean = np.zeros(m + E.N_CAMERA)
    if camera is None:
        cov[m:, m:] = np.diag(ksd ** 2)
    else:
        mean[m:] = np.asarray(camera.mean, float)
        cov[m:, m:] = np.asarray(camera.cov, float)
    return ScopePrior(mean=mean, cov=cov)


def camera_test(prior: ScopePrior) -> tuple[ScopePrior, float, bool]:
    """The pose calibration's posterior of (c, d, k) as the scope's prior, and the
    chi-square statistic of k against an exact camera (k = 0, 4 dof), and whether
    the prior holds k. Where the statistic
    lies below the ``CAMERA_CALIBRATION_LEVEL`` quantile, the bench saw no camera
    error: (c, d) given k = 0 (the Gaussian's conditional, as if the filter had
    held the camera exact); else (c, d, k) as it is (module doc, "Pose calibration")."""
    m = prior.mean.shape[0] - E.N_CAMERA
    mean, cov = np.asarray(prior.mean, float), np.asarray(prior.cov, float)
    k, Pkk, Pck = mean[m:], cov[m:, m:], cov[:m, m:]
    stat = float(k @ np.linalg.solve(Pkk, k))
    if stat > float(chi2.ppf(CAMERA_CALIBRATION_LEVEL, E.N_CAMERA)):
        return ScopePrior(mean=mean, cov=cov), stat, True
    gain = np.linalg.solve(Pkk, Pck.T).T
    cd = cov[:m, :m] - gain @ Pck.T
    return ScopePrior(mean=mean[:m] - gain @ k, cov=0.5 * (cd + cd.T)), stat, False


def fit_scope_prior(logs: Sequence[SensorLog], references: Sequence[np.ndarray], model: Model,
                    names: Sequence[str], spindle_rpm: float | None = None,
                    camera: Optional[CameraTargetFit] = None) -> PoseCalibration:
    """The scope's prior of (c, d) from calibration logs with camera fixes
    (module doc, "Pose calibration"). logs: (L,) SensorLogs; references: (L,)
    the reference tip force (T,) N of each; model: the gains-calibrated model
    (its own [scope] is ignored: the chain starts from :func:`calibration_prior`);
    names: (L,) for messages; camera: the camera's calibration from a target of
    known pose, k's prior (else the calibration_camera_* sds). Logs without
    camera fixes are skipped."""
    prior = calibration_prior(model, camera)
    nis, refused, loaded, seen_camera = [], [], 0, False
    for log, ref, name in zip(logs, references, names):
        cam = np.isfinite(log.cam_x_mm) & np.isfinite(log.cam_y_mm)
        if not cam.any():
            nis.append(float("nan"))
            refused.append(float("nan"))
            continue
        seen_camera = True
        loaded += int(np.sum(cam & (np.nan_to_num(ref, nan=0.0) > MIN_FORCE_RANGE_N)))
        # outputs at the first and the last sample only: the last posterior is what counts
        est = E.filter_arrays(log, model._replace(scope=prior), spindle_rpm=spindle_rpm,
                              full_cov=True, where=name,
                              output_stride=max(log.n_samples - 1, 1))
        seen = est.fixes_used + est.fixes_rejected
        nis.append(float(est.camera_nis_per_dof))
        refused.append(est.fixes_rejected / seen if seen else float("nan"))
        prior = _posterior_block(est)
        if not (np.all(np.isfinite(prior.mean)) and np.all(np.isfinite(prior.cov))):
            return PoseCalibration(None, f"{name}: the filter's posterior is not finite",
                                   tuple(nis), tuple(refused), loaded)
        if not nis[-1] <= MAX_POSE_NIS_PER_DOF:
            return PoseCalibration(None, f"{name}: the camera fixes disagree with the mechanics "
                                         f"model (mean NIS per element {nis[-1]:.2f}, expected "
                                         f"at most {MAX_POSE_NIS_PER_DOF:g}: joint friction, a "
                                         f"camera noisier than the model file states, ...); "
                                         f"the stiffness and pose discrepancy keep the base "
                                         f"file's priors", tuple(nis), tuple(refused), loaded)
        if not refused[-1] <= MAX_REFUSED_FIX_SHARE:
            return PoseCalibration(None, f"{name}: the camera gate refused "
                                         f"{100 * refused[-1]:.1f} % of the fixes (expected at "
                                         f"most {100 * MAX_REFUSED_FIX_SHARE:g} %); the "
                                         f"stiffness and pose discrepancy keep the base file's "
                                         f"priors", tuple(nis), tuple(refused), loaded)
    if not seen_camera:
        return PoseCalibration(None, "no camera fixes in the logs", tuple(nis), tuple(refused),
                               loaded)
    if loaded < MIN_LOADED_FIXES:
        return PoseCalibration(None, f"{loaded} camera fixes under load (expected at least "
                                     f"{MIN_LOADED_FIXES})", tuple(nis), tuple(refused), loaded)
    scope, stat, held = camera_test(prior)
    return PoseCalibration(scope, "", tuple(nis), tuple(refused), loaded, stat, held, camera)


def scope_model_text(text: str, pose: Optional[PoseCalibration], source: str) -> str:
    """A model file's text with the pose calibration's ``[scope]`` section
    (replacing any; none where pose is None or found no prior) and, in the
    sources of the [filter] priors it supersedes, a note saying so. source:
    the provenance appended to every key's source."""
    written = pose is not None and pose.prior is not None
    doc = tomllib.loads(text)
    doc.pop("scope", None)
    if written:
        mean, cov = np.asarray(pose.prior.mean, float), np.asarray(pose.prior.cov, float)
        n = mean.shape[0] - E.N_POSE - (E.N_CAMERA if pose.camera else 0)
        i = n + E.N_POSE
        sd = np.sqrt(np.diag(cov))
        corr = np.clip(cov / np.outer(sd, sd), -1.0, 1.0)
        np.fill_diagonal(corr, 1.0)
        checks = "; ".join(f"NIS/dof {a:.3f}, {100 * b:.2f} % fixes refused"
                           for a, b in zip(pose.nis_per_dof, pose.refused_share))
        what = (f"pose calibration: the endoscope filter's posterior after the calibration "
                f"logs with the camera ({pose.loaded_fixes} fixes under load; {checks})")
        values = {"stiffness_log_mean": mean[:n], "stiffness_log_sd": sd[:n],
                  "pose_discrepancy_mean_mm": mean[n:i], "pose_discrepancy_sds_mm": sd[n:i],
                  "correlation": corr.ravel()}
        doc["scope"] = {key: {"value": [float(v) for v in values[key]],
                              "unit": SCOPE_SCHEMA[key][1], "source": f"{what}; {source}"}
                        for key in SCOPE_SCHEMA}
        if pose.camera:
            cam = {"camera_offset_mm": [float(mean[i]), float(mean[i + 1])],
                   "camera_rotation_deg": float(mean[i + 2]),
                   "camera_scale_error": float(mean[i + 3]),
                   "camera_offset_sds_mm": [float(sd[i]), float(sd[i + 1])],
                   "camera_rotation_sd_deg": float(sd[i + 2]),
                   "camera_scale_error_sd": float(sd[i + 3])}
            seen = ("" if pose.target is None else
                    f", from a prior fitted to {pose.target.kept} fixes of a target of known "
                    f"pose")
            how = (f"the bench camera's calibration (offset, rotation about the base, scale "
                   f"error; chi-square {pose.camera_chi2:.1f} against an exact camera, 4 dof), "
                   f"fitted with the compliances and the discrepancy from the same fixes{seen}, "
                   f"the correlation being that of all of them")
            doc["scope"].update({key: {"value": cam[key], "unit": SCOPE_CAMERA_SCHEMA[key][1],
                                       "source": f"{how}; {what}; {source}"}
                                 for key in SCOPE_CAMERA_SCHEMA})
        filt = doc.get("filter", {})
        for key in ("stiffness_common_log_sd", "stiffness_joint_log_sd",
                    "pose_discrepancy_sd_mm"):
            if isinstance(filt.get(key), dict) and "[scope]" not in filt[key].get("source", ""):
                filt[key]["source"] += (" (not used with this file: [scope] holds this "
                                        "scope's calibrated prior)")
    header = []
    for line in text.splitlines():           # the text's leading comment block
        if not line.startswith("#"):
            break
        header.append(line[2:] if line.startswith("# ") else line[1:])
    if written:
        header.append("[scope]: the joint compliances' and the pose discrepancy's prior from "
                      "the logs' camera fixes.")
    return _toml_dumps(doc, "\n".join(header))


def calibrate_sensors(log_paths: Sequence[str | Path], reference_column: str,
                      model_path: str | Path | None = None, out: str | Path | None = None,
                      spindle_rpm: float | None = None,
                      reference_sd_n: float = DEFAULT_REFERENCE_SD_N,
                      command: str | None = None, pose: bool = True,
                      camera_targets: Sequence[str | Path] = ()) -> SensorCalibration:
    """Fit a1, a0, G from calibration logs and write a scope-specific model file
    (``endostate calibrate-sensors``), with the pose calibration's ``[scope]``
    where the logs' camera fixes allow it (module doc; pose=False: gains only,
    ``--gains-only``). camera_targets: logs of the camera fixing a target of known
    pose (``--camera-target``, estimate/camera_target.py), fitted together as the
    pose calibration's prior of the camera's calibration.

    log_paths: sensor logs (DESIGN 7) with a reference tip-force column
    ``reference_column`` (N). model_path: base model file (default: the
    shipped one). out: the model file to write (default
    ``calibrated_model.toml`` beside the first log). spindle_rpm: for the
    one-period windows (default: the model's). reference_sd_n: the
    reference's noise per sample, N (residual check only). command: the
    command line to name in the sources (default: rebuilt from the
    arguments). The file is validated with :func:`endostate.params.load_model`
    before it replaces ``out``. Raises EndostateInputError (one line).
    """
    paths = [Path(p) for p in log_paths]
    if not paths:
        raise EndostateInputError("calibrate-sensors", "expected at least one calibration log")
    if not isinstance(reference_column, str) or not reference_column.strip():
        raise EndostateInputError("--reference-column", "expected a column name")
    if not (np.isfinite(reference_sd_n) and reference_sd_n >= 0):
        raise EndostateInputError("--reference-sd-n", f"expected a noise sd >= 0 N, got "
                                                      f"{reference_sd_n}")
    base_path = Path(model_path) if model_path is not None else default_model_path()
    model: Model = load_model(base_path)
    rpm = float(model.removal.spindle_rpm) if spindle_rpm is None else float(spindle_rpm)
    if not (np.isfinite(rpm) and rpm > 0):
        raise EndostateInputError("--spindle-rpm", f"expected a positive speed in rpm, got {rpm}")
    window_s = 60.0 / rpm
    e, f = model.endoscope, model.filter
    base = np.array([float(e.intrinsic_slope_n_per_mm), float(e.intrinsic_offset_n),
                     float(e.force_gain)])
    noise = float(np.sqrt(float(f.loadcell_sd_n) ** 2 + (base[0] * float(f.lvdt_sd_mm)) ** 2
                          + (base[2] * reference_sd_n) ** 2))
    wins, hashes, logs, refs = [], [], [], []
    for p in paths:
        log, ref = read_calibration_log(p, reference_column)
        wins.append(window_means(log.t_s, log.delta_mm, log.fcell_n, ref, window_s))
        hashes.append(_sha256(p))
        logs.append(log)
        refs.append(ref)
    names = [str(p) for p in paths]
    target_paths = [Path(p) for p in camera_targets]
    target = None
    if target_paths:
        read = [read_camera_target(p) for p in target_paths]
        target = fit_camera_target([r[0] for r in read], [r[1] for r in read], model,
                                   where=", ".join(map(str, target_paths)))
    for w, name in zip(wins, names):
        # a log that identifies the fit on its own is checked on its own first,
        # so the log that disagrees is the one named
        try:
            own = fit_cable_tension([w], window_s, noise)
        except EndostateInputError:
            continue
        _check_agreement(own, base, [name], reference_column)
    fit = fit_cable_tension(wins, window_s, noise)
    _check_agreement(fit, base, names, reference_column)
    for k, what in ((0, "a1"), (2, "G")):
        rel = fit.sd[k] / abs(fit.mean[k])
        if not rel <= MAX_FIT_REL_SD:
            raise EndostateInputError("calibration logs", f"the logs do not pin down {what}: "
                                                          f"relative sd {rel:.3g} (expected at "
                                                          f"most {MAX_FIT_REL_SD:g}; press "
                                                          f"longer, at more bends and forces)")
    out = Path(out) if out is not None else paths[0].with_name("calibrated_model.toml")
    if command is None:
        parts = ["endostate", "calibrate-sensors", *map(str, paths), "--reference-column",
                 reference_column]
        if model_path is not None:
            parts += ["--model", str(model_path)]
        if spindle_rpm is not None:
            parts += ["--spindle-rpm", str(spindle_rpm)]
        if reference_sd_n != DEFAULT_REFERENCE_SD_N:
            parts += ["--reference-sd-n", str(reference_sd_n)]
        if not pose:
            parts += ["--gains-only"]
        if target_paths:
            parts += ["--camera-target", *map(str, target_paths)]
        parts += ["--out", str(out)]
        command = shlex.join(parts)
    logs_desc = "; ".join(f"{p.name} sha256 {h}" for p, h in zip(paths, hashes))
    targets_desc = "".join(f"; camera target {p.name} sha256 {_sha256(p)}" for p in target_paths)
    source = (f"fitted to {len(paths)} calibration log(s) against reference column "
              f"'{reference_column}' ({logs_desc}{targets_desc}); base model {base_path.name} "
              f"sha256 {model.fingerprint}; command: {command}")
    walk = fit_force_walk(wins, window_s, float(f.force_walk_n_per_sqrt_s))
    text = calibrated_model_text(base_path.read_text(encoding="utf-8"), fit, source,
                                 misfit_rel=misfit_rel_sd(fit, wins),
                                 curve_rel=curve_rel_sd(fit, wins), walk=walk)
    found = None
    if pose:
        gains = model_from_text(text, out)
        found = fit_scope_prior(logs, refs, gains, names, spindle_rpm=rpm, camera=target)
    # a [scope] of the base is dropped either way: a new session calibrates afresh
    text = scope_model_text(text, found, source)
    with atomic_path(out) as tmp:
        tmp.write_text(text, encoding="utf-8")
        try:
            load_model(tmp)
        except EndostateInputError as exc:
            raise EndostateInputError(out, f"the calibrated model file does not validate "
                                           f"({exc.what})") from None
    return SensorCalibration(fit=fit, base=base, logs=tuple(str(p) for p in paths),
                             sha256=tuple(hashes), reference_column=reference_column, out=out,
                             text=text, pose=found, walk=walk, camera_target=target)
