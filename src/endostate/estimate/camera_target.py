"""The bench camera's calibration from a target of known pose (``--camera-target``).

A bench can check its camera against geometry the scope does not share: a
target (a fiducial on a jig) held at known poses in the scope's base frame.
Each fix of it reads :func:`endostate.estimate.endoscope.camera_frame` (pose, k)
plus the camera's noise, k = (offset x, y mm, rotation about the base deg,
scale error). Without it the pose calibration has only the session's free
fixes for k, and there a rotation about the base turns the free tip as the
slack does and an offset moves it as the pose discrepancy does: a camera error
of a few tenths of a millimetre and degree can pass for the scope's own
(docs/decisions.md, "The bench camera's target").

Fit (:func:`fit_camera_target`, numpy): Gauss-Newton weighted least squares of
the fixes on k (weights: the model file's camera_pos_sd_mm and
camera_angle_sd_deg), gross outliers (DESIGN 6: about 2 %, 5-20 mm off) left
out by the camera's own gate (chi-square of the fix's 3 residuals past the
camera_gate_prob quantile), refitted until the kept set settles. Covariance
(J' W J)^-1, scaled up by the kept fixes' mean NIS per element where that
exceeds 1 (a camera noisier than stated). The pose calibration
(estimate/sensors.py) takes it as its prior of k in place of the wide
calibration_camera_* prior.

Target log (CSV or Parquet, one row a sample): ``t_s``, ``cam_x_mm``,
``cam_y_mm``, ``cam_theta_deg`` (the camera's fixes of the target, NaN where
none) and ``target_x_mm``, ``target_y_mm``, ``target_theta_deg`` (the
target's known pose at that sample, base frame; the jig taken as exact).
Checks (one line each): a missing column; a target pose outside the camera
workspace (fixes outside it are left out, as the filter leaves them); fewer
than ``MIN_TARGET_FIXES``
kept fixes; poses that do not pin k down (any of its sds past
``MAX_TARGET_SD``: hold the target at more distinct poses); fixes that a
similarity transform does not explain: the kept fixes' mean NIS per element
past ``MAX_TARGET_NIS_PER_DOF`` (a camera far noisier than stated), or their
means at each pose off the fit past the ``MISFIT_LEVEL`` quantile of their
chi-square (:func:`pose_misfit`: lens distortion, a wrong jig pose).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import chi2

from endostate.errors import EndostateInputError
from endostate.estimate.endoscope import N_CAMERA, camera_frame
from endostate.io import LOG_CAMERA, TARGET_POSE, numeric_column, read_table
from endostate.params import Model

#: Fewest fixes kept (after the gate) for a fit.
MIN_TARGET_FIXES = 30
#: Largest sds of k (offset mm, offset mm, rotation deg, scale error) a fit may
#: state: past them the poses do not pin the camera down better than the session's
#: own free fixes (about 0.1 mm, 0.2 deg and 0.0015; the default jig's 10 s give
#: 0.09 / 0.06 mm, 0.03 deg, 0.0016).
MAX_TARGET_SD = (0.15, 0.15, 0.1, 0.003)
#: Largest mean NIS per element of the kept fixes: past it the camera's error is
#: not a similarity transform (or a jig pose is wrong).
MAX_TARGET_NIS_PER_DOF = 3.0
#: Level of the misfit test on the fixes' means at each pose (:func:`pose_misfit`).
MISFIT_LEVEL = 0.9999
_ITERATIONS = 8


def pose_misfit(residuals: np.ndarray, poses: np.ndarray, w: np.ndarray,
                scale: float = 1.0) -> tuple[float, int]:
    """Chi-square of the fit's mean residual at each distinct target pose, and its
    degrees of freedom (3 a pose less the 4 of k; 0 or less: no test). residuals,
    poses: (M, 3); w: (3,) inverse variances of one fix; scale: the fixes' noise
    variance relative to w's (>= 1 where they scatter more than stated). A camera
    whose error is a similarity leaves each pose's mean residual at its noise;
    lens distortion or a wrong pose shows there, where single fixes' scatter hides
    it."""
    _, group = np.unique(poses, axis=0, return_inverse=True)
    group = group.ravel()
    n = np.bincount(group).astype(float)
    sums = np.stack([np.bincount(group, residuals[:, i], n.size) for i in range(3)], axis=1)
    stat = float(np.sum((sums / n[:, None]) ** 2 * n[:, None] * w) / scale)
    return stat, 3 * n.size - N_CAMERA


class CameraTargetFit(NamedTuple):
    """k (4,) = (offset x mm, offset y mm, rotation deg, scale error) with its
    covariance (4, 4); fixes kept and refused by the gate; the kept fixes' mean
    NIS per element (stated noise)."""

    mean: np.ndarray
    cov: np.ndarray
    kept: int
    refused: int
    nis_per_dof: float

    def format(self) -> str:
        """One line: k with its sds."""
        sd = np.sqrt(np.diag(self.cov))
        m = self.mean
        return (f"camera target: offset ({m[0]:+.3f}, {m[1]:+.3f}) +- ({sd[0]:.3f}, "
                f"{sd[1]:.3f}) mm, rotation {m[2]:+.3f} +- {sd[2]:.3f} deg, scale error "
                f"{m[3]:+.4f} +- {sd[3]:.4f} from {self.kept} fixes ({self.refused} refused; "
                f"NIS/dof {self.nis_per_dof:.2f})")


def read_camera_target(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A target log's fixes (M, 3) and known poses (M, 3) (x mm, y mm, theta deg),
    the rows with a complete fix and a complete pose only."""
    path = Path(path)
    df = read_table(path)
    missing = [c for c in LOG_CAMERA + TARGET_POSE if c not in df.columns]
    if missing:
        raise EndostateInputError(path, f"not a camera target log: no column(s) "
                                        f"{', '.join(missing)} (expected "
                                        f"{', '.join(LOG_CAMERA + TARGET_POSE)})")
    cam = np.column_stack([numeric_column(df, c, path) for c in LOG_CAMERA])
    pose = np.column_stack([numeric_column(df, c, path) for c in TARGET_POSE])
    ok = np.all(np.isfinite(cam), axis=1) & np.all(np.isfinite(pose), axis=1)
    return cam[ok], pose[ok]


@jax.jit
def _residuals_and_jacobian(k, pose, cam):
    """Residuals (M, 3) cam - camera_frame(pose, k) and their Jacobian (M, 3, 4) in k."""
    h = jax.vmap(camera_frame, in_axes=(0, None))
    jac = jax.vmap(jax.jacfwd(camera_frame, argnums=1), in_axes=(0, None))
    return cam - h(pose, k), jac(pose, k)


def fit_camera_target(fixes: Sequence[np.ndarray], poses: Sequence[np.ndarray], model: Model,
                      where: str = "camera target") -> CameraTargetFit:
    """k from target fixes (module doc). fixes, poses: per log, (M_i, 3) each
    (x mm, y mm, theta deg); model: its camera sds and gate level. Raises
    EndostateInputError (one line, naming ``where``). A fix outside the model
    file's camera workspace ([plausibility]) is left out as missing; a target
    pose outside it is an error (a wrong jig pose or unit)."""
    cam = np.concatenate([np.asarray(f, float).reshape(-1, 3) for f in fixes])
    pose = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in poses])
    pl = model.plausibility
    lo = np.array([pl.camera_x_min_mm, pl.camera_y_min_mm, pl.camera_theta_min_deg], float)
    hi = np.array([pl.camera_x_max_mm, pl.camera_y_max_mm, pl.camera_theta_max_deg], float)
    if np.any((pose < lo) | (pose > hi)):
        raise EndostateInputError(where, f"a target pose outside the camera workspace "
                                         f"(x, y, theta within {lo.tolist()} .. {hi.tolist()}, "
                                         f"the model file's [plausibility])")
    inside = np.all((cam >= lo) & (cam <= hi), axis=1)   # else treated as missing
    cam, pose = cam[inside], pose[inside]
    if cam.shape[0] < MIN_TARGET_FIXES:
        raise EndostateInputError(where, f"{cam.shape[0]} target fixes (expected at least "
                                         f"{MIN_TARGET_FIXES})")
    f = model.filter
    sd = np.array([float(f.camera_pos_sd_mm)] * 2 + [float(f.camera_angle_sd_deg)])
    w = 1.0 / sd ** 2
    gate = float(chi2.ppf(float(f.camera_gate_prob), 3))
    k = np.zeros(N_CAMERA)
    for _ in range(_ITERATIONS):   # the gate at the current k, then a Gauss-Newton step
        r, J = (np.asarray(a) for a in _residuals_and_jacobian(k, pose, cam))
        keep = np.sum(r ** 2 * w, axis=1) <= gate
        if keep.sum() < MIN_TARGET_FIXES:
            break
        A = np.einsum("mik,i,mil->kl", J[keep], w, J[keep])
        step = np.linalg.lstsq(A, np.einsum("mik,i,mi->k", J[keep], w, r[keep]),
                               rcond=None)[0]   # minimum norm where the poses leave k free
        k = k + step
        if np.all(np.abs(step) < 1e-10 * (1.0 + np.abs(k))):
            break
    r, J = (np.asarray(a) for a in _residuals_and_jacobian(k, pose, cam))
    nis = np.sum(r ** 2 * w, axis=1)
    keep = nis <= gate
    kept = int(keep.sum())
    if kept < MIN_TARGET_FIXES:
        raise EndostateInputError(where, f"{kept} target fixes inside the camera's gate "
                                         f"(expected at least {MIN_TARGET_FIXES})")
    per_dof = float(np.mean(nis[keep]) / 3.0)
    if not per_dof <= MAX_TARGET_NIS_PER_DOF:
        raise EndostateInputError(where, f"the target fixes disagree with a camera offset, "
                                         f"rotation and scale (mean NIS per element "
                                         f"{per_dof:.2f}, expected at most "
                                         f"{MAX_TARGET_NIS_PER_DOF:g}: lens distortion, a "
                                         f"wrong target pose, ...)")
    misfit, dof = pose_misfit(r[keep], pose[keep], w, max(1.0, per_dof))
    if dof > 0 and misfit > chi2.ppf(MISFIT_LEVEL, dof):
        raise EndostateInputError(where, f"the target fixes disagree with a camera offset, "
                                         f"rotation and scale (their means at the "
                                         f"{(dof + N_CAMERA) // 3} poses: chi-square "
                                         f"{misfit:.1f} on {dof} dof, past its {MISFIT_LEVEL:g} "
                                         f"quantile {chi2.ppf(MISFIT_LEVEL, dof):.1f}: lens "
                                         f"distortion, a wrong target pose, ...)")
    A = np.einsum("mik,i,mil->kl", J[keep], w, J[keep])
    eig = np.linalg.eigvalsh(A)
    if eig[0] > 1e-12 * eig[-1]:
        cov = np.linalg.inv(A) * max(1.0, per_dof)
        cov = 0.5 * (cov + cov.T)
        ksd = np.sqrt(np.diag(cov))
    else:                      # one pose: three readings for four unknowns
        cov, ksd = np.full((N_CAMERA, N_CAMERA), np.inf), np.full(N_CAMERA, np.inf)
    if not np.all(ksd <= np.asarray(MAX_TARGET_SD)):
        names = ("offset x", "offset y", "rotation", "scale error")
        worst = ", ".join(f"{n} sd {s:.3g}" for n, s, m in zip(names, ksd, MAX_TARGET_SD)
                          if not s <= m)
        raise EndostateInputError(where, f"the target poses do not pin the camera down "
                                         f"({worst}; expected at most "
                                         f"{', '.join(f'{m:g}' for m in MAX_TARGET_SD)}): "
                                         f"hold the target at more distinct poses")
    return CameraTargetFit(mean=k, cov=cov, kept=kept, refused=int(cam.shape[0] - kept),
                           nis_per_dof=per_dof)
