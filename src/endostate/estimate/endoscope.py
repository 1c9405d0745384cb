"""The endoscope state-space model on the generic UKF core (DESIGN 3, 4, 6).

State (n = N + 8 numbers, N = n_links; N + 12 with a camera calibration k),
instead of DESIGN 4's (q_1..q_N, F, b)::

    x = (scaled_force_n, slack_mm, creep_mm_per_n_s, eps_a1, eps_g,
         knob_force_n_per_mm, c_1..c_N, pose_dx_mm, pose_dy_mm[, k])

* scaled_force_n f = (1 + eps_g) F: the tip force as the load cell sees it
  through the model's gain G (the load cell reads a1 (1 + eps_a1) delta + a0
  + G f). The tip force is F = f / (1 + eps_g). f follows the knob,
  f' = f + beta (delta~' - delta~), plus a random walk of intensity^2
  force_walk^2 + (force_walk_rel f)^2; delta~ is the LVDT reading smoothed
  by a local quadratic fit over +-KNOB_WINDOW_PERIODS spindle periods (a known
  input; centred, so it looks ahead by that much). Prior N(0, initial_force_sd_n^2): a log starts
  free (DESIGN 6 protocol).
* knob_force_n_per_mm beta: force made per mm of knob travel; a slow random
  walk with a wide prior, learned by the load cell within a few spindle
  periods of a ramp. The walk runs while the knob turns: its intensity is
  scaled by r^2 / (r^2 + r_h^2) (:func:`knob_walk_share`; r delta~'s rate, r_h
  twice that rate's noise from the LVDT alone, about 0.9 mm/s). With the knob
  locked, delta~'s step is the LVDT's noise through the fit (0.46 mm/s); a
  beta free to walk there is pulled towards 0 by it (the force's own wander
  regressed on noise) and can meet the release with the wrong sign
  (docs/decisions.md, "The knob-force walk follows the knob").
* slack_mm b: cable slack, b' = b + creep * T_cable * dt + walk, with the cable
  tension of the model, T_cable = a1 (1 + eps_a1) delta + a0 + G f (the
  world's creep law, DESIGN 6) and walk ``slack_walk_mm_per_sqrt_s``; prior
  N(0, initial_slack_sd_mm^2).
* creep_mm_per_n_s: creep coefficient, constant; prior centred on DESIGN 6's
  range 2e-4..1e-3 mm per N s.
* eps_a1, eps_g: relative errors of the intrinsic slope a1 and of the force
  gain G; constants, prior sd from "off by up to 5 %". (a0's 5 % error, 1e-3 N
  of load cell or 5e-4 N of force, is left out.)
* c_i: log compliance scale of joint i, K_i = K_model_i exp(-c_i); constants,
  prior covariance s_common^2 11' + s_joint^2 I (mean off by up to 15 %,
  +-10 % per joint).
* pose_dx_mm, pose_dy_mm (d): the model discrepancy of the tip position. The
  tip (camera and outputs) is the chain's plus a(F) d, a = F+ / (F+ + F_0)
  (:func:`discrepancy_share`, F+ a smooth positive part of F);
  constants, prior N(0, pose_discrepancy_sd_mm^2) per axis.
* A calibrated scope (the model file's ``[scope]``, params.ScopePrior: the
  (c, d) posterior of a calibration session with camera fixes,
  estimate/sensors.py) replaces the two priors above by its joint Gaussian.
* camera_offset_x_mm, camera_offset_y_mm, camera_rotation_deg,
  camera_scale_error (k, ``N_CAMERA``): the camera's own calibration, only
  where the scope prior holds it (a ``[scope]`` whose bench saw a camera error,
  and the pose calibration's filter itself): constant states after d, the fix
  the camera reads being :func:`camera_frame` of the tip pose. A run cannot tell
  a constant camera error from the tip pose (the scope holds one pose for
  30 s); the bench can, from its free fixes at a dozen bends (the free shape
  is geometry: c does not move it, d by 6.5 % of its size). Carried as states,
  k's bench posterior and its correlation with d reach the tip's sd with the
  camera on; without the camera k does not matter and (c, d) keep the bench's
  marginal.

Model discrepancy: what a real scope does beyond this mechanics (joint
friction, a stiffness profile the c prior does not hold; benchmarks/
filter_mismatch.py) moves the loaded tip by millimetres. Without d the
camera's fixes are explained through c and eps_g, the tip and the force come
out biased and over-confident. With d the camera learns d instead (the
position keeps the camera's accuracy; eps_g keeps its prior, so the force sd
stays that of the gain prior), and without a camera d's prior widens the
stated position sd. It is (nearly) zero with no force (the free shape is geometry:
the cable fixes the bend) and has no angle part (the cable fixes the tip
angle whatever the shape). A constant camera calibration error is not the
run's to learn: it cannot be told from the tip pose in a run's log; the bench's
pose calibration measures it (k below; docs/decisions.md).

The joint angles are not states: q = forced_joints(theta, F, K exp(-c),
self_consistent=True), theta = (delta - b) / R_ring, the equilibrium of DESIGN
3.4. q and the tip pose (x, y, theta) are derived quantities: their means and
covariances come from the unscented transform of the state's Gaussian,
vectorised over time after the filter's scan (:func:`output_moments`), not
inside it. Why these states and not DESIGN 4's (q, F, b), why the walk is on
f and why the force follows the knob: docs/decisions.md, "The endoscope
filter's state".

The process is x plus two products of states (creep x tension, knob force x
knob step) and the load cell is linear in x, so the predict and the load
cell's update use their closed-form Gaussian moments (:func:`process_moments`,
:func:`loadcell_moments`) instead of sigma points; only the camera, through
the chain, needs the unscented transform (docs/decisions.md, "Closed-form
predict").

Sensors:

* LVDT: delta is a known input (not a measurement). Its noise (0.01 mm, 0.1
  deg of bend) is an independent noise term wherever theta is used: in the
  camera's measurement noise (lvdt_sd^2 J J', J = d h_camera / d delta at the
  mean) and in the output transform. The outputs take the bend from delta~
  (the knob's smoothed reading, above): the cable moves smoothly, so the fit
  follows the true delta with a share of one reading's noise variance,
  sum(c_k^2) over the fit's weights c_k (0.046 inside a log at 5,000 rpm and
  1 kHz, 0.17 at its first and last samples; StepInputs.smooth_var_frac),
  added to the slack's variance there. A single reading would carry all of
  it, the largest part of the tip angle's error with a camera
  (docs/decisions.md, "The outputs take the smoothed LVDT").
* Load cell: each reading first through the inverse of the cell's curve
  (:func:`linearized_fcell`, loadcell_quadratic_per_n; 0, a linear cell, in
  the shipped file), then seen through a one-spindle-period boxcar, T_w = 60 /
  rpm s (12 samples at 5,000 rpm and 1 kHz). A boxcar of exactly one period nulls every
  spindle harmonic, so chatter is not taken for force; with the spindle 1 %
  off nominal about 1 % of each chatter amplitude leaks. Windows are in time
  (so uneven dt and gaps work): each sample stands for the time around it (at
  most one nominal dt), windows tile time from the first sample on, and a
  sample straddling a window edge is split between the two. One update per
  window, at its last sample (non-overlapping windows, so the averaged errors
  are independent), with y = weighted mean of F_cell, the model's h at the
  window's weighted mean delta, and R = loadcell_sd^2 sum(w^2)/sum(w)^2 +
  (a1 lvdt_sd)^2 sum(w^2)/sum(w)^2 + chatter leakage
  0.5 (A F)^2 (tolerance^2 + min((1 - rho)/rho, 1)^2) (rho: share of the period
  covered by finite samples, A = chatter_amplitude_n_per_n) + G^2 q_f^2 T_w / 3
  (q_f^2 the walk intensity of f: a random walk's window mean differs from
  its end value with that variance). NaN F_cell samples are left out; a window with none is masked
  (no update) and flagged HEALTH_EMPTY_WINDOW; a window short of a full period
  is flagged HEALTH_PARTIAL_WINDOW. Innovation gate at ``loadcell_gate_prob``
  (chi-square, 1 dof), so a reading inside the plausible range but far from
  the belief cannot move the state; it reopens after
  ``loadcell_gate_reopen_windows`` consecutive refused windows (the core's
  ``gate_reopen``) and stays open until a window passes, so a real force
  step is followed about 0.1 s late. Windows refused / applied reopened are
  counted (windows_gated, windows_reopened).
* Camera: h = (tip_x_mm, tip_y_mm, tip_theta_deg) of the self-consistent
  chain; R = diag(camera sds^2) + the LVDT term + a latency term; innovation
  gate at ``camera_gate_prob`` (chi-square, dof = observed elements). Accepted
  and rejected fixes are counted. Latency: a fix may show the tip some time
  before its stamp (exposure, transfer), unknown, sd ``camera_latency_sd_s``.
  While the knob turns at v mm/s the tip moves by about J_k v per second
  (J_k = dh/d delta + beta dh/df: the bend and, through the knob's force, the
  load), so a late fix is off by J_k v tau: R adds (sd v)^2 J_k J_k', zero
  with the knob locked. The term is a discrepancy as uncertainty, not a delay
  model: the fixes taken during a ramp weigh less, and the slack, which
  persists, is learned from the fixes with the knob locked.

Self-consistent arms in the camera model: ``forced_joints(...,
iterations=FIXED_POINT_ITERATIONS)`` with 15 iterations, computed in the
residual form (:func:`~endostate.physics.mechanics.relaxed_joints`: the same
iterates up to rounding, 1e-10 tested, about a third of the cost); over F in [0, 7] N,
bends 80-160 deg and stiffness down to 0.7 of the model's (+-15 % alternating,
beyond the widest sigma point) the tip is then within 3e-4 mm of the
300-iteration solution (1e-7 mm at the model's stiffness), against tip sds of
0.1 mm and more (tests/test_endoscope.py checks 1e-3 mm over that range).
The chain's sines and cosines, here and in the output transform, are
:func:`endostate.physics.trig.sincos`'s: jnp's to rounding, and about eight
times faster on XLA CPU, which evaluates float64 sin and cos one element at a
time.

Output transform (:func:`output_moments`, per kept sample): the unscented
transform of z = (f, eps_g, b + e_delta, c, d), 2 n_z + 1 sigma points
(n_z = N + 5), with weights of its own (:func:`output_sigma_params`): points at
+- sqrt(3) sds, the centre's weight negative, so that a quadratic of z has its
exact variance (where that leaves the (force, tip) covariance indefinite, the
covariance about the centre point, >= 0). The slack moves the tip along a
curve, so across that motion the tip's covariance is mostly curvature; the
filter's constants (all covariance weights >= 0) state a quadratic's variance
3.1 times too large at n_z = 15 and, without a camera, that direction 2.3 times
a Monte Carlo propagation of the same Gaussian (docs/decisions.md, "The output
transform's own weights"). The chain is solved only at the 2 (n_z - 2) + 1 points that
move (F, theta, c): the square root is lower triangular with d last, so the
points along d's columns share the centre's chain. The solve
(:func:`_chain_solve`) shares work across a sample's points: CENTRE_ITERATIONS
relaxed fixed-point steps on the centre, the closed-form Jacobian J0 of the
equilibrium there (:func:`~endostate.physics.mechanics.equilibrium_jacobian`)
inverted once, then CHORD_STEPS chord steps q <- q - J0^-1 r(q) at every point
from the centre's solution (the first is the implicit-function linearisation;
each further one shrinks the error by about the points' spread). Over the
operating range (bend 80-160 deg, force 0-7 N, stiffness 0.7-1.3 of the
model's, +-15 % per joint, the prior's spread of the constants and a force sd
of 0.3 N) the means are within 5e-3 sd, the sds within 0.8 % and the tip
within 4e-3 mm of the transform with 300 fixed-point iterations at every point
(tests/test_endoscope.py checks 1e-2 sd, 1 %, 1e-2 mm: a 2-sd interval's
coverage then moves by under 1e-3; the 15 iterations of the camera model are
off by 2.6e-2 sd there); on the states of a filtered log (narrower sigma
points) within 2e-4 sd (benchmarks/bench_pipeline.py prints new - old). The
square roots of a chunk are plain Cholesky factors; only a chunk with a
non-finite one takes :func:`ukf.safe_sqrt`'s repair (a lax.cond outside the
vmap), so the repair costs nothing in the normal case.

Implausible samples (DESIGN 10; ranges in the model file's [plausibility],
:class:`~endostate.params.PlausibilityParams`), screened on the host before
the windows are built:

* LVDT outside its travel: the input is bridged, linearly interpolated in
  time from the nearest valid samples, flagged HEALTH_LVDT_BRIDGED. The
  knob smoothing then sees the bridge, not the spike. A bridged delta is
  not measured, so nothing that needs delta is measured there either: the
  sample's F_cell is left out of its window (the window becomes partial and
  its R grows) and its camera fix is dropped. The output transform at a
  bridged sample still uses the LVDT's noise only: its stated sds leave out
  the bridge's interpolation error (zero while the knob is locked, where
  delta is constant).
* F_cell outside the load-cell range, beyond its curve's turning point
  (``loadcell_quadratic_per_n`` q: 1 + 4 q F_cell <= 0), or implying a tip force
  (F_cell - a1 delta - a0) / G below ``fcell_min_tip_force_n`` (a contact
  cannot pull: a load cell reading 0 N): left out like NaN, flagged
  HEALTH_FCELL_REFUSED.
* A camera fix with an element outside the workspace: dropped, flagged
  HEALTH_CAMERA_REFUSED.
* A channel with more than ``max_refused_share`` of its present samples
  refused (and at least :data:`MIN_REFUSED_TO_STOP` of them), a
  step between samples above ``max_sample_interval_s``, more than
  :data:`~endostate.io.MAX_LOG_SAMPLES` samples, or covariance storage above
  :data:`MAX_FILTER_BYTES`: EndostateInputError before any allocation.

Not detectable from the log alone: an LVDT stuck while the knob is locked
reads what the locked knob would (the same constant), and a load-cell spike
inside the gate is indistinguishable from noise.

Time and gaps: the filter steps sample by sample with dt = t_k - t_(k-1)
(dt_0 = 0: the prior is the belief at the first sample); process noise grows
with dt. A step longer than GAP_FACTOR times the median dt is flagged
HEALTH_TIME_GAP.

Health flags per sample (int32 bits): the core's HEALTH_* (1..64, see
:mod:`endostate.estimate.ukf`) and this module's HEALTH_TIME_GAP,
HEALTH_FCELL_MISSING, HEALTH_EMPTY_WINDOW, HEALTH_PARTIAL_WINDOW,
HEALTH_LVDT_BRIDGED, HEALTH_FCELL_REFUSED, HEALTH_CAMERA_REFUSED.

Everything here is pure JAX over :class:`EndoscopeModelParams` (a NamedTuple
pytree), except the host-side log preparation (:func:`prepare_inputs`, numpy)
and the friendly wrappers :func:`filter_arrays` and :func:`filter_batch`.
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from scipy.signal import savgol_coeffs, savgol_filter

from endostate.errors import EndostateInputError, whole_number
from endostate.estimate import ukf as U
from endostate.io import MAX_LOG_SAMPLES, SensorLog
from endostate.parallel import check_threads
from endostate.params import EndoscopeParams, FilterParams, Model, PlausibilityParams, ScopePrior
from endostate.physics import trig
from endostate.physics.mechanics import (SELF_CONSISTENT_RELAXATION, equilibrium_arms_mm,
                                         equilibrium_jacobian,
                                         equilibrium_residual, relaxed_joints,
                                         total_angle_rad)

__all__ = [
    "FIXED_POINT_ITERATIONS", "GAP_FACTOR", "KNOB_WINDOW_PERIODS", "I_FORCE", "I_SLACK", "I_CREEP", "I_EPS_A1",
    "I_EPS_G", "I_BETA", "I_C", "HEALTH_TIME_GAP", "HEALTH_FCELL_MISSING", "HEALTH_EMPTY_WINDOW",
    "HEALTH_PARTIAL_WINDOW", "HEALTH_LVDT_BRIDGED", "HEALTH_FCELL_REFUSED",
    "HEALTH_CAMERA_REFUSED", "MAX_FILTER_BYTES", "EndoscopeModelParams", "StepInputs", "StateSpace",
    "PreparedLog", "EndoscopeMoments", "EndoscopeEstimate", "model_params", "filter_scope_prior",
    "state_names", "output_names", "initial_belief", "process_f", "process_Q", "process_moments", "loadcell_h", "loadcell_R", "loadcell_moments",
    "camera_h", "camera_R", "camera_frame", "N_CAMERA", "pose_discrepancy", "discrepancy_share", "DISCREPANCY_ONSET_FRAC", "N_POSE", "joints_rad", "force_n", "force_walk_rate", "state_space", "prepare_inputs", "output_moments", "output_sigma_params",
    "estimate_core", "scan_inputs", "moments_over_time", "screen_log", "linearized_fcell", "implausible_fcell", "knob_half_window", "knob_step_var_frac", "knob_rate_noise_mm_per_s", "knob_walk_share", "smoothed_delta_mm", "smoothed_delta_var_frac", "smoothed_delta_var_table", "knob_rate_mm_per_s", "filter_arrays", "filter_batch", "BATCHINGS", "check_stride",
]

#: Fixed-point iterations of the self-consistent arms (module doc: how close they come).
FIXED_POINT_ITERATIONS = 15
#: A step longer than this many median dt is flagged HEALTH_TIME_GAP.
GAP_FACTOR = 2.5
#: Smoothed LVDT delta~: local quadratic fit over +- this many spindle periods.
KNOB_WINDOW_PERIODS = 2.0
#: The knob-force walk is at half its intensity at this many sds of delta~'s
#: per-step rate noise (:func:`knob_walk_share`).
KNOB_WALK_HALF_RATE_SDS = 2.0
#: Most samples per chunk of the output transform: it bounds the transform's
#: working memory (about 27 sigma points x a few (N,) and one (N, N) array per
#: sample, a few MB a chunk) and sets the vmap width; chunks run one after
#: another, all of one size (T split evenly). Wide chunks spread XLA CPU's
#: per-kernel cost over more samples (docs/decisions.md, "Fast sine and
#: cosine, wide output chunks").
OUTPUT_CHUNK = 1024
#: The output transform's chain solve (module doc, "Output transform"):
#: relaxed fixed-point steps on the centre sigma point, then chord steps at
#: every sigma point with the centre's Jacobian.
CENTRE_ITERATIONS = 8
CHORD_STEPS = 3
#: The output transform's sigma points lie at +- sqrt(OUTPUT_SPREAD_SQ) sds along the
#: columns of z's square root: a Gaussian's fourth moment (:func:`output_sigma_params`).
OUTPUT_SPREAD_SQ = 3.0

# state layout: the N_EXTRA head, c_1..c_N, then the N_POSE pose discrepancy
I_FORCE, I_SLACK, I_CREEP, I_EPS_A1, I_EPS_G, I_BETA, I_C = 0, 1, 2, 3, 4, 5, 6
N_EXTRA = 6
N_POSE = 2
#: The camera's calibration k = (offset_x_mm, offset_y_mm, rotation_deg, scale_error):
#: constant states after d where the scope prior holds them (the pose calibration's
#: filter, estimate/sensors.py, and a [scope] with the bench camera's calibration)
N_CAMERA = 4

# this module's health bits (above the core's 1..64)
HEALTH_TIME_GAP = 1 << 8        # dt > GAP_FACTOR median dt before this sample
HEALTH_FCELL_MISSING = 1 << 9   # this sample's F_cell is NaN: left out of its window
HEALTH_EMPTY_WINDOW = 1 << 10   # a load-cell window with no finite F_cell ends here: no update
HEALTH_PARTIAL_WINDOW = 1 << 11  # a window covering less than a full period ends here
HEALTH_LVDT_BRIDGED = 1 << 12    # delta outside its travel: interpolated from valid neighbours
HEALTH_FCELL_REFUSED = 1 << 13   # F_cell outside its plausible range: left out
HEALTH_CAMERA_REFUSED = 1 << 14  # camera fix outside the workspace: left out
_FLAG_NAMES = {HEALTH_TIME_GAP: "time_gap", HEALTH_FCELL_MISSING: "fcell_missing",
               HEALTH_EMPTY_WINDOW: "empty_window", HEALTH_PARTIAL_WINDOW: "partial_window",
               HEALTH_LVDT_BRIDGED: "lvdt_bridged", HEALTH_FCELL_REFUSED: "fcell_refused",
               HEALTH_CAMERA_REFUSED: "camera_refused"}
#: Most memory a filter call may take, estimated as T x n^2 x 8 bytes x
#: COV_ARRAYS (the (T, n, n) covariances: filtered; with the smoother also
#: predicted, the predict's cross covariances and smoothed, and the output
#: transform's copies). Measured with the smoother at n = 18 and output stride
#: 1 (benchmarks/bench_memory.py, BENCHMARKS.md): 7.2 such arrays per sample
#: before the filter kept its cross covariances for the smoother (one more
#: array: 9 = 8 + 1, issue 11/12 UKF step). Since smoothing runs
#: ukf.ukf_filter_smoother (no predicted or cross covariances kept, smoothed
#: rows at the stride only) 9 is an upper bound, not remeasured. Checked
#: before any allocation.
MAX_FILTER_BYTES = 8 * 2 ** 30
COV_ARRAYS = 9
#: A channel stops the log (max_refused_share) only with at least this many
#: refused samples: one bad fix of three is a fault, not a wrong file.
MIN_REFUSED_TO_STOP = 10


class EndoscopeModelParams(NamedTuple):
    """Everything the model functions read: the scope (DESIGN 3), the filter's
    noise and priors (FilterParams), the load-cell window T_w (s), the
    plausible sensor ranges (PlausibilityParams, host side; None: no screening
    of implausible samples) and a scope's calibrated prior of the compliances
    and the pose discrepancy (ScopePrior; None: FilterParams' priors)."""

    endoscope: EndoscopeParams
    filter: FilterParams
    window_s: Any
    plausibility: Any = None
    scope: Any = None  #: params.ScopePrior of (c, d), or None: the FilterParams priors


class StepInputs(NamedTuple):
    """Per-step known inputs, each (T,) (one step: scalars).

    delta_mm: LVDT reading. knob_step_mm: delta~_k - delta~_(k-1), the step of
    the smoothed LVDT (0 at k = 0). win_delta_mm: weighted mean delta of the
    load-cell window ending at this step (delta_mm elsewhere). win_lag_mm:
    delta~ here minus its weighted mean over that window (0 elsewhere).
    win_inv_neff: sum(w^2) / sum(w)^2 of that window (1 elsewhere).
    win_coverage: share of the period covered by finite F_cell samples (1
    elsewhere). knob_rate_mm_per_s: knob_step_mm / dt (0 where dt is 0), the
    smoothed LVDT's rate (:func:`knob_rate_mm_per_s`). smooth_delta_mm: delta~,
    the bend the outputs take; smooth_var_frac: its noise variance over
    lvdt_sd^2 (:func:`smoothed_delta_var_frac`; 1 for a raw reading).
    knob_step_var_frac: knob_step_mm's noise variance over lvdt_sd^2, from the
    log's own fit window (:func:`knob_step_var_frac`; one value a log).
    """

    delta_mm: Any
    knob_step_mm: Any
    win_delta_mm: Any
    win_lag_mm: Any
    win_inv_neff: Any
    win_coverage: Any
    knob_rate_mm_per_s: Any
    smooth_delta_mm: Any
    smooth_var_frac: Any
    knob_step_var_frac: Any


class StateSpace(NamedTuple):
    """The model as the core wants it: ukf_filter(process, measurements,
    init_mean, init_cov, inputs, params, sigma_params)."""

    process: U.ProcessModel
    measurements: tuple
    init_mean: Array
    init_cov: Array
    sigma_params: U.SigmaPointParams


class PreparedLog(NamedTuple):
    """A log made ready for the filter (host side). inputs: UKFInputs with
    u = StepInputs, ys = (load cell (T, 1), camera (T, 3)); flags (T,) int32
    (this module's bits); windows (int), empty_windows (int); lvdt_bridged,
    fcell_refused, camera_refused: samples screened out (module doc)."""

    t_s: np.ndarray
    inputs: U.UKFInputs
    flags: np.ndarray
    windows: int
    empty_windows: int
    lvdt_bridged: int = 0
    fcell_refused: int = 0
    camera_refused: int = 0


class EndoscopeMoments(NamedTuple):
    """Per-sample moments. mean, sd: (T, 5 + N) in :func:`output_names` order
    (force_n, slack_mm, tip_x_mm, tip_y_mm, tip_theta_deg, q1_rad..qN_rad);
    cov: (T, 5 + N, 5 + N) or None. state_mean, state_sd: (T, n);
    state_cov: (T, n, n) or None (see :func:`state_names`)."""

    mean: Any
    sd: Any
    cov: Any
    state_mean: Any
    state_sd: Any
    state_cov: Any


class EndoscopeEstimate(NamedTuple):
    """A filtered log.

    t_s: (T,) the log's times. output_index: samples at which the moments are
    given (all, unless an output_stride was asked).
    filtered, smoothed: EndoscopeMoments (smoothed None unless asked; filtered
    None where only the smoothed outputs were asked, filtered_outputs=False).
    log_likelihood: float. health: (T,) int32 bits (core + module).
    smoother_health: (T,) int32 or None. loadcell_status, camera_status: (T,)
    int8 SENSOR_* codes. camera_nis: (T,). fixes_used / fixes_rejected: camera
    fixes applied / refused by the gate; fixes_failed: numerically failed.
    windows / windows_used / windows_empty: load-cell windows;
    windows_gated / windows_reopened: refused by the load cell's gate /
    applied outside it after it reopened. lvdt_bridged, fcell_refused,
    camera_refused: implausible samples screened out (module doc).
    camera_nis_per_dof: mean over the applied fixes of NIS / observed elements
    (about 1 when the camera's stated sds and the model hold; NaN with none).
    loadcell_nis: mean NIS of the applied load-cell windows (one element each;
    about 0.6 on the synthetic world's logs, whose windows vary less than the
    stated window noise; about twice that where the force wanders beyond its
    walk: docs/decisions.md).
    """

    t_s: np.ndarray
    output_index: np.ndarray
    filtered: EndoscopeMoments
    smoothed: Optional[EndoscopeMoments]
    log_likelihood: float
    health: np.ndarray
    smoother_health: Optional[np.ndarray]
    loadcell_status: np.ndarray
    camera_status: np.ndarray
    camera_nis: np.ndarray
    fixes_used: int
    fixes_rejected: int
    fixes_failed: int
    windows: int
    windows_used: int
    windows_empty: int
    window_s: float
    n_links: int
    windows_gated: int = 0
    windows_reopened: int = 0
    lvdt_bridged: int = 0
    fcell_refused: int = 0
    camera_refused: int = 0
    camera_nis_per_dof: float = float("nan")
    loadcell_nis: float = float("nan")

    def columns(self, smoothed: bool = False) -> tuple[dict, dict]:
        """(means, sds) dicts keyed by DESIGN 7 column name, at output_index."""
        m = self.smoothed if smoothed else self.filtered
        if m is None:
            raise ValueError("no smoothed estimate: call with smooth=True")
        names = output_names(self.n_links)
        mean, sd = np.asarray(m.mean), np.asarray(m.sd)
        return ({k: mean[:, i] for i, k in enumerate(names)},
                {k: sd[:, i] for i, k in enumerate(names)})

    def health_counts(self) -> dict:
        """Samples with each health bit set (core and module names), nonzero only."""
        return _flag_counts(self.health)


# ---------------------------------------------------------------------------
# Parameters, names, prior


def model_params(model: Model, spindle_rpm: float | None = None) -> EndoscopeModelParams:
    """Parameters of the endoscope model from a loaded Model.

    spindle_rpm: spindle speed for the load-cell boxcar (default
    model.removal.spindle_rpm); must be positive. scope: the file's [scope], or
    for a file without one the [filter] priors' block (:func:`filter_scope_prior`),
    so calibrated and uncalibrated files share one compiled filter.
    """
    rpm = float(model.removal.spindle_rpm) if spindle_rpm is None else float(spindle_rpm)
    if not np.isfinite(rpm) or rpm <= 0:
        raise EndostateInputError("--spindle-rpm", f"expected a positive speed in rpm, got {rpm}")
    scope = model.scope
    if scope is None:
        # the [filter] priors' block, so that a calibrated and an uncalibrated file
        # give one pytree and one compiled program (the same prior numbers)
        scope = filter_scope_prior(model.filter, int(model.endoscope.n_links))
    return EndoscopeModelParams(endoscope=model.endoscope, filter=model.filter,
                                window_s=jnp.asarray(60.0 / rpm),
                                plausibility=model.plausibility, scope=scope)


def state_names(n_links: int, camera: bool = False) -> tuple[str, ...]:
    """Names of the state elements, in order; camera: with the camera's calibration k."""
    return ("scaled_force_n", "slack_mm", "creep_mm_per_n_s", "eps_a1", "eps_g",
            "knob_force_n_per_mm") + tuple(
        f"c{i + 1}" for i in range(n_links)) + ("pose_dx_mm", "pose_dy_mm") + (
        ("camera_offset_x_mm", "camera_offset_y_mm", "camera_rotation_deg",
         "camera_scale_error") if camera else ())


def output_names(n_links: int) -> tuple[str, ...]:
    """Names of the output quantities (DESIGN 7), in order."""
    return ("force_n", "slack_mm", "tip_x_mm", "tip_y_mm", "tip_theta_deg") + tuple(
        f"q{i + 1}_rad" for i in range(n_links))


def _n_links(params: EndoscopeModelParams) -> int:
    return params.endoscope.stiffness_nmm_per_rad.shape[-1]


def _i_pose(n_links: int) -> int:
    """Index of the first pose-discrepancy state."""
    return N_EXTRA + n_links


def _n_state(params: EndoscopeModelParams) -> int:
    """The state's size: N_EXTRA + the scope prior's (N + N_POSE, or N + N_POSE +
    N_CAMERA where it holds the camera's calibration k)."""
    scope = params.scope
    return N_EXTRA + (_n_links(params) + N_POSE if scope is None else scope.mean.shape[-1])


def initial_belief(params: EndoscopeModelParams) -> tuple[Array, Array]:
    """Prior mean (n,) and covariance (n, n) at the first sample (module doc); n
    from the scope prior (:func:`_n_state`)."""
    f = params.filter
    n_links = _n_links(params)
    n = _n_state(params)
    mean = (jnp.zeros(n).at[I_CREEP].set(f.creep_mean_mm_per_n_s)
            .at[I_BETA].set(f.knob_force_mean_n_per_mm))
    head = jnp.stack([f.initial_force_sd_n, f.initial_slack_sd_mm, f.creep_sd_mm_per_n_s,
                      f.intrinsic_slope_rel_sd, f.force_gain_rel_sd,
                      f.knob_force_sd_n_per_mm]) ** 2
    # a calibrated scope (the model file's [scope]): its (c, d) posterior; else the
    # [filter] priors
    scope = filter_scope_prior(f, n_links) if params.scope is None else params.scope
    mean = mean.at[N_EXTRA:].set(scope.mean)
    cov = jnp.zeros((n, n)).at[:N_EXTRA, :N_EXTRA].set(jnp.diag(head))
    return mean, cov.at[N_EXTRA:, N_EXTRA:].set(scope.cov)


def filter_scope_prior(f: FilterParams, n_links: int) -> ScopePrior:
    """The [filter] priors of (c_1..c_N, d_x, d_y) as a ScopePrior (mean (N + 2,),
    cov (N + 2, N + 2)): the compliances' common and per-joint log sds, the pose
    discrepancy's sd (mm) per axis; what a scope nobody calibrated starts from."""
    cc = (f.stiffness_common_log_sd ** 2 * jnp.ones((n_links, n_links))
          + f.stiffness_joint_log_sd ** 2 * jnp.eye(n_links))
    cov = jnp.zeros((n_links + N_POSE,) * 2).at[:n_links, :n_links].set(cc)
    cov = cov.at[n_links:, n_links:].set(f.pose_discrepancy_sd_mm ** 2 * jnp.eye(N_POSE))
    return ScopePrior(mean=jnp.zeros(n_links + N_POSE), cov=cov)


def sigma_point_params(params: EndoscopeModelParams) -> U.SigmaPointParams:
    """The filter's sigma-point constants (the model file's sigma_alpha, sigma_beta,
    sigma_kappa): the camera update's unscented transform."""
    f = params.filter
    return U.SigmaPointParams(f.sigma_alpha, f.sigma_beta, f.sigma_kappa)


def output_sigma_params(nz: int) -> U.SigmaPointParams:
    """The output transform's sigma-point constants for z of nz elements (module doc,
    "Output transform"): points at +- sqrt(OUTPUT_SPREAD_SQ) sds, equal mean and
    covariance weights, 1 - nz / 3 at the centre and 1/6 at each other point (Julier's
    kappa = 3 - nz, written as Merwe's alpha^2 = 3 / nz, beta = alpha^2 - 1, kappa = 0).
    With them a quadratic of a Gaussian has its exact variance, which no choice with a
    covariance weight >= 0 at the centre gives for nz > 4."""
    a2 = OUTPUT_SPREAD_SQ / nz
    return U.SigmaPointParams(float(np.sqrt(a2)), a2 - 1.0, 0.0)


# ---------------------------------------------------------------------------
# Model functions (one state at a time; the core vmaps them)


def _tension_n(x: Array, delta_mm: Array, e: EndoscopeParams) -> Array:
    return (e.intrinsic_slope_n_per_mm * (1.0 + x[I_EPS_A1]) * delta_mm + e.intrinsic_offset_n
            + e.force_gain * x[I_FORCE])


def force_n(x: Array) -> Array:
    """Tip force F = f / (1 + eps_g) of a state, N."""
    return x[I_FORCE] / (1.0 + x[I_EPS_G])


def force_walk_rate(x: Array, params: EndoscopeModelParams) -> Array:
    """Intensity^2 of the scaled force's random walk, N^2/s (module doc)."""
    f = params.filter
    return f.force_walk_n_per_sqrt_s ** 2 + (f.force_walk_rel_per_sqrt_s * x[I_FORCE]) ** 2


def knob_rate_noise_mm_per_s(dt_s: Array, knob_step_var_frac: Array,
                             params: EndoscopeModelParams) -> Array:
    """sd of delta~'s per-step rate (knob_rate_mm_per_s) from the LVDT's noise alone,
    mm/s, at a step of dt_s (s; 0 reads as one window): lvdt_sd sqrt(v) / dt with v
    the step's noise variance over lvdt_sd^2 (:func:`knob_step_var_frac`, of the
    window the log's fit used, not one recomputed from this step's dt)."""
    dt = jnp.where(dt_s > 0, dt_s, params.window_s)
    return params.filter.lvdt_sd_mm * jnp.sqrt(knob_step_var_frac) / dt


def knob_walk_share(knob_rate_mm_per_s: Array, dt_s: Array, knob_step_var_frac: Array,
                    params: EndoscopeModelParams) -> Array:
    """Share of the knob-force walk's intensity at a step of dt_s (s), r^2 / (r^2 +
    r_h^2), with r the smoothed LVDT's rate (mm/s) and r_h = KNOB_WALK_HALF_RATE_SDS
    times its noise sd (:func:`knob_rate_noise_mm_per_s`): beta changes as the knob
    travels, not with time (module doc, "knob_force_n_per_mm")."""
    r2 = knob_rate_mm_per_s ** 2
    half = KNOB_WALK_HALF_RATE_SDS * knob_rate_noise_mm_per_s(dt_s, knob_step_var_frac, params)
    return r2 / (r2 + half ** 2)


def process_f(x: Array, u: StepInputs, dt: Array, params: EndoscopeModelParams) -> Array:
    """x' over dt s: f follows the knob, b grows by creep * T_cable * dt, the rest stay."""
    creep = x[I_CREEP] * _tension_n(x, u.delta_mm, params.endoscope) * dt
    return x.at[I_SLACK].add(creep).at[I_FORCE].add(x[I_BETA] * u.knob_step_mm)


def _slack_row(x: Array, u: StepInputs, dt: Array, e: EndoscopeParams) -> Array:
    """dt grad(c T)(x) (n,): the slack's row of d process_f / dx less its identity part
    (T linear in eps_a1 and f, so the gradient has three entries)."""
    c = x[I_CREEP]
    return (jnp.zeros(x.shape[-1], x.dtype).at[I_CREEP].set(dt * _tension_n(x, u.delta_mm, e))
            .at[I_EPS_A1].set(dt * (e.intrinsic_slope_n_per_mm * u.delta_mm) * c)
            .at[I_FORCE].set(dt * e.force_gain * c))


def process_adjoint(lam: Array, Lam: Array, x: Array, u: StepInputs, dt: Array,
                    params: EndoscopeModelParams) -> tuple[Array, Array]:
    """(A' lam, A' Lam A) for A = d process_f / dx at x (n,): lam (n,), Lam (n, n).

    A is the identity but for two rows: the slack's, e_b + dt d(c T(x))/dx (T
    linear in eps_a1 and f), and the force's, e_f + knob_step e_beta. So A = I
    + e_b r_b' + e_f r_f', and both products are rank-one corrections (no
    n x n matmul): the smoother's backward step (ukf.ProcessModel.adjoint).
    """
    r_b = _slack_row(x, u, dt, params.endoscope)
    r_f = jnp.zeros(x.shape[-1], x.dtype).at[I_BETA].set(u.knob_step_mm)
    lam_a = lam + r_b * lam[I_SLACK] + r_f * lam[I_FORCE]
    B = Lam + jnp.outer(Lam[:, I_SLACK], r_b) + jnp.outer(Lam[:, I_FORCE], r_f)   # Lam A
    return lam_a, B + jnp.outer(r_b, B[I_SLACK]) + jnp.outer(r_f, B[I_FORCE])


def process_moments(mean: Array, cov: Array, u: StepInputs, dt: Array,
                    params: EndoscopeModelParams) -> tuple[Array, Array, Array]:
    """Exact Gaussian moments of :func:`process_f` for x ~ N(mean (n,), cov (n, n)).

    f is x plus two products of states, dt creep T(x) on the slack and beta
    knob_step on the force, with T linear in (eps_a1, f), so its mean, its
    covariance and Cov(x, f(x)) have closed forms (Isserlis: third moments
    vanish, fourth are sums of products of covariances). Returns (mean' (n,),
    cov' (n, n) without Q, cross (n, n) = Cov(x, f(x))): the unscented
    transform's numbers where it is exact (mean, cross), and the exact variance
    of the creep term where it is not. Costs two matrix-vector products, no
    square root.
    """
    e = params.endoscope
    p = e.intrinsic_slope_n_per_mm * u.delta_mm          # dT / d eps_a1, N
    g_n = e.force_gain                                     # dT / d f
    c = mean[I_CREEP]
    T = _tension_n(mean, u.delta_mm, e)
    P = cov
    # E[c T(x)] = c T(m) + p P_c,eps + G P_c,f; gradient of c T(x) at the mean
    ct_mean = c * T + p * P[I_CREEP, I_EPS_A1] + g_n * P[I_CREEP, I_FORCE]
    # A = df/dx at the mean: the identity but for the slack row, e_b + dt grad(c T),
    # and the force row, e_f + knob_step e_beta; so P A' changes two columns of P
    # and A (P A') two rows (no n x n matmul)
    r_b = _slack_row(mean, u, dt, e)
    knob = u.knob_step_mm
    new_mean = (mean.at[I_SLACK].add(dt * ct_mean)
                .at[I_FORCE].add(mean[I_BETA] * knob))
    cross = (P.at[:, I_SLACK].add(P @ r_b)
             .at[:, I_FORCE].add(knob * P[:, I_BETA]))
    # variance of the quadratic part p dc deps + G dc df (Isserlis)
    pcc = P[I_CREEP, I_CREEP]
    quad = (p ** 2 * (pcc * P[I_EPS_A1, I_EPS_A1] + P[I_CREEP, I_EPS_A1] ** 2)
            + g_n ** 2 * (pcc * P[I_FORCE, I_FORCE] + P[I_CREEP, I_FORCE] ** 2)
            + 2.0 * p * g_n * (pcc * P[I_EPS_A1, I_FORCE]
                               + P[I_CREEP, I_EPS_A1] * P[I_CREEP, I_FORCE]))
    new_cov = (cross.at[I_SLACK].add(r_b @ cross)
               .at[I_FORCE].add(knob * cross[I_BETA])
               .at[I_SLACK, I_SLACK].add(dt ** 2 * quad))
    return new_mean, new_cov, cross


def process_Q(x: Array, u: StepInputs, dt: Array, params: EndoscopeModelParams) -> Array:
    """Process noise over dt: force, knob-force (while the knob moves: knob_walk_share)
    and slack walks, none on the constants."""
    f = params.filter
    beta_walk = f.knob_force_walk_n_per_mm_sqrt_s ** 2 * knob_walk_share(
        u.knob_rate_mm_per_s, dt, u.knob_step_var_frac, params)
    q = (jnp.zeros(x.shape[-1]).at[I_FORCE].set(force_walk_rate(x, params) * dt)
         .at[I_BETA].set(beta_walk * dt)
         .at[I_SLACK].set(f.slack_walk_mm_per_sqrt_s ** 2 * dt))
    return jnp.diag(q)


def loadcell_h(x: Array, u: StepInputs, params: EndoscopeModelParams) -> Array:
    """Window-mean load cell (1,), N: a1 (1 + eps_a1) mean(delta) + a0 + G mean(f)."""
    e = params.endoscope
    f_mean = x[I_FORCE] - x[I_BETA] * u.win_lag_mm
    return (e.intrinsic_slope_n_per_mm * (1.0 + x[I_EPS_A1]) * u.win_delta_mm
            + e.intrinsic_offset_n + e.force_gain * f_mean)[None]


def loadcell_moments(mean: Array, cov: Array, u: StepInputs,
                     params: EndoscopeModelParams) -> tuple[Array, Array, Array]:
    """Exact moments of :func:`loadcell_h` (linear in x) for x ~ N(mean (n,), cov (n, n)):
    (y_hat (1,), Pyy (1, 1), Pxy (n, 1)), N, N^2, N x state units."""
    e = params.endoscope
    H = (jnp.zeros(mean.shape[-1], mean.dtype)
         .at[I_EPS_A1].set(e.intrinsic_slope_n_per_mm * u.win_delta_mm)
         .at[I_FORCE].set(e.force_gain)
         .at[I_BETA].set(-e.force_gain * u.win_lag_mm))
    Pxy = cov @ H
    return loadcell_h(mean, u, params), jnp.reshape(H @ Pxy, (1, 1)), Pxy[:, None]


def loadcell_R(x: Array, u: StepInputs, params: EndoscopeModelParams) -> Array:
    """(1, 1) N^2: averaged noise, LVDT in h, chatter leakage, in-window force walk."""
    e, f = params.endoscope, params.filter
    noise = (f.loadcell_sd_n ** 2 + (e.intrinsic_slope_n_per_mm * f.lvdt_sd_mm) ** 2) * u.win_inv_neff
    rho = jnp.clip(u.win_coverage, 1e-6, 1.0)
    leak = jnp.minimum((1.0 - rho) / rho, 1.0)
    chatter = 0.5 * (f.chatter_amplitude_n_per_n * x[I_FORCE]) ** 2 * (
        f.spindle_tolerance_frac ** 2 + leak ** 2)
    walk = e.force_gain ** 2 * force_walk_rate(x, params) * params.window_s / 3.0
    return jnp.reshape(noise + chatter + walk, (1, 1))


def joints_rad(force_n: Array, slack_mm: Array, c: Array, delta_mm: Array,
               params: EndoscopeModelParams) -> Array:
    """Self-consistent joint angles (N,) rad for force, slack, log compliance c (N,), delta."""
    e = params.endoscope
    theta = total_angle_rad(delta_mm, slack_mm, e.ring_radius_mm)
    # forced_joints(theta, F, K exp(-c), self_consistent=True, iterations=15), in
    # the residual form: the same iterates up to rounding, a third of the cost
    # (docs/decisions.md, "UKF step (issue 11/12)"); one chain a sigma point, so
    # the products fused (docs/decisions.md, "The camera chain's products fused")
    load = force_n / (e.stiffness_nmm_per_rad * jnp.exp(-c))
    return relaxed_joints(theta, load, e.link_length_mm, e.psi, FIXED_POINT_ITERATIONS,
                          fuse_products=True)


def _poses(q_rad: Array, params: EndoscopeModelParams) -> Array:
    """Tip pose (..., 3): x_mm, y_mm, theta_deg of joint angles (..., N): DESIGN 3.1's
    (kinematics.tip_pose) with :func:`endostate.physics.trig.sincos`."""
    phi = jnp.cumsum(q_rad, axis=-1)
    s, c = trig.sincos(phi)
    length = params.endoscope.link_length_mm
    return jnp.stack([jnp.sum(length * s, -1), jnp.sum(length * c, -1),
                      jnp.rad2deg(phi[..., -1])], axis=-1)


#: Width of the discrepancy share's onset at zero force, as a share of F_0.
DISCREPANCY_ONSET_FRAC = 0.1


def discrepancy_share(force_n: Array, params: EndoscopeModelParams) -> Array:
    """a(F) = F+ / (F+ + F_0) (same shape as force_n), F_0 = pose_discrepancy_force_n,
    F+ = w log(1 + exp(F / w)), w = DISCREPANCY_ONSET_FRAC F_0: the contact force's
    positive part, smoothed over w. A kink at F = 0 (max(F, 0)) puts the unscented
    transform's mean off where the force's sigma points straddle 0 (every free
    instant): by far more than the stated spread of the tip's thin directions, which
    the 5-vector NEES then reads as 10-100 sds (docs/decisions.md, "The discrepancy's
    onset at zero force"). a(0) = ln 2 w / (ln 2 w + F_0), 0.065."""
    f0 = params.filter.pose_discrepancy_force_n
    w = DISCREPANCY_ONSET_FRAC * f0
    fp = w * jnp.logaddexp(0.0, force_n / w)
    return fp / (fp + f0)


def pose_discrepancy(force_n: Array, d_mm: Array, params: EndoscopeModelParams) -> Array:
    """The tip pose's model discrepancy (3,): (a dx, a dy, 0), a =
    :func:`discrepancy_share` of the force (N); d_mm (2,) the states."""
    a = discrepancy_share(force_n, params)
    return jnp.concatenate([a * d_mm, jnp.zeros(1, d_mm.dtype)])


def camera_frame(pose: Array, k: Array) -> Array:
    """A tip pose (3,) (x_mm, y_mm about the base, theta_deg) as a camera of
    calibration k (4,) = (offset_x_mm, offset_y_mm, rotation_deg, scale_error)
    reads it: (1 + k_3) R(k_2) (x, y) + (k_0, k_1), theta + k_2, R(a) the rotation
    that turns the tip's heading by a. k = 0: the pose itself."""
    a = jnp.deg2rad(k[2])
    ca, sa = jnp.cos(a), jnp.sin(a)
    s = 1.0 + k[3]
    x, y = pose[0], pose[1]
    return jnp.stack([s * (x * ca + y * sa) + k[0], s * (y * ca - x * sa) + k[1],
                      pose[2] + k[2]])


def _camera_k(x: Array, params: EndoscopeModelParams) -> Array:
    """The camera's calibration k (4,): the states after d where the state carries
    them (a [scope] with the bench camera's calibration, and the pose calibration's
    own filter; static shapes, no branch on data), else zeros (an exact camera)."""
    i = _i_pose(_n_links(params)) + N_POSE
    if x.shape[-1] >= i + N_CAMERA:
        return x[i:i + N_CAMERA]
    return jnp.zeros(N_CAMERA, x.dtype)


def _camera_h_delta(x: Array, delta_mm: Array, params: EndoscopeModelParams) -> Array:
    n_links = _n_links(params)
    ip = _i_pose(n_links)
    q = joints_rad(force_n(x), x[I_SLACK], x[I_C:ip], delta_mm, params)
    pose = _poses(q, params) + pose_discrepancy(force_n(x), x[ip:ip + N_POSE], params)
    return camera_frame(pose, _camera_k(x, params))


def camera_h(x: Array, u: StepInputs, params: EndoscopeModelParams) -> Array:
    """Camera fix (3,): tip_x_mm, tip_y_mm, tip_theta_deg of the self-consistent chain,
    plus the pose discrepancy, as the camera of the scope's calibration reads it
    (:func:`camera_frame`; module doc)."""
    return _camera_h_delta(x, u.delta_mm, params)


def camera_R(x: Array, u: StepInputs, params: EndoscopeModelParams) -> Array:
    """(3, 3): camera sds^2 on the diagonal, plus lvdt_sd^2 J J' (J = dh/d delta at x),
    plus the latency term (s v)^2 J_k J_k' (module doc, "Camera"): s =
    camera_latency_sd_s, v the knob's rate (mm/s), J_k = J + beta dh/df the tip's
    motion per mm of knob (the force follows the knob by beta, N/mm)."""
    f = params.filter

    def h(d, scaled_force):
        return _camera_h_delta(x.at[I_FORCE].set(scaled_force), d, params)

    # both directions in one forward pass: the LVDT alone, and the knob (delta and,
    # through beta, the force)
    tangents = (jnp.ones(2, x.dtype), jnp.stack([jnp.zeros((), x.dtype), x[I_BETA]]))
    _, Js = jax.vmap(lambda td, tf: jax.jvp(h, (u.delta_mm, x[I_FORCE]), (td, tf)))(*tangents)
    J, J_knob = Js[0], Js[1]
    sd = jnp.stack([f.camera_pos_sd_mm, f.camera_pos_sd_mm, f.camera_angle_sd_deg])
    lag_mm = f.camera_latency_sd_s * u.knob_rate_mm_per_s
    return (jnp.diag(sd ** 2) + f.lvdt_sd_mm ** 2 * jnp.outer(J, J)
            + lag_mm ** 2 * jnp.outer(J_knob, J_knob))


PROCESS = U.ProcessModel(process_f, process_Q, process_moments, process_adjoint)


@functools.lru_cache(maxsize=None)
def _measurements(gate_prob: float, loadcell_gate: tuple = (None, None)) -> tuple:
    # one object per gate setting, so the core's jit (static models) compiles once;
    # loadcell_gate: (gate_prob, gate_reopen) of the load cell
    return (U.MeasurementModel(loadcell_h, loadcell_R, *loadcell_gate, loadcell_moments),
            U.MeasurementModel(camera_h, camera_R, gate_prob))


def _gate(params: EndoscopeModelParams) -> float:
    return float(params.filter.camera_gate_prob)


def _loadcell_gate(params: EndoscopeModelParams) -> tuple:
    f = params.filter
    return (float(f.loadcell_gate_prob), int(round(float(f.loadcell_gate_reopen_windows))))


def state_space(params: EndoscopeModelParams) -> StateSpace:
    """The model for :func:`endostate.estimate.ukf.ukf_filter` (sensors: load cell, camera)."""
    m0, P0 = initial_belief(params)
    return StateSpace(PROCESS, _measurements(_gate(params), _loadcell_gate(params)), m0, P0,
                      sigma_point_params(params))


# ---------------------------------------------------------------------------
# Log preparation (host side, numpy)


def _check_log(log: SensorLog, where: str) -> tuple[np.ndarray, ...]:
    t = np.asarray(log.t_s, float)
    d = np.asarray(log.delta_mm, float)
    fc = np.asarray(log.fcell_n, float)
    cam = np.stack([np.asarray(log.cam_x_mm, float), np.asarray(log.cam_y_mm, float),
                    np.asarray(log.cam_theta_deg, float)], axis=-1)
    n = t.shape[0]
    if t.ndim != 1 or n < 2:
        raise EndostateInputError(where, f"expected at least 2 samples, got {n}")
    if n > MAX_LOG_SAMPLES:
        raise EndostateInputError(where, f"{n} samples, above the limit of {MAX_LOG_SAMPLES} "
                                         "(endostate.io.MAX_LOG_SAMPLES): split the log")
    for name, a in (("delta_mm", d), ("fcell_n", fc)):
        if a.shape != (n,):
            raise EndostateInputError(where, f"column '{name}' has {a.shape} values, t_s {n}")
    if cam.shape != (n, 3):
        raise EndostateInputError(where, f"camera columns have shape {cam.shape}, expected ({n}, 3)")
    if not np.all(np.isfinite(t)):
        raise EndostateInputError(where, f"row {int(np.flatnonzero(~np.isfinite(t))[0]) + 1}, "
                                         "column 't_s': expected a finite time")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise EndostateInputError(where, f"row {i + 1}, column 't_s': time must increase, got "
                                         f"{t[i]:.6g} s after {t[i - 1]:.6g} s")
    if not np.all(np.isfinite(d)):
        raise EndostateInputError(where, f"row {int(np.flatnonzero(~np.isfinite(d))[0]) + 1}, "
                                         "column 'delta_mm': expected a finite number "
                                         "(the LVDT is the filter's input)")
    return t, d, fc, cam


def _check_size(n_samples: int, n_links: int, n: int, where: str) -> None:
    """One line where a log's covariances would pass MAX_FILTER_BYTES; n: the
    state's size (:func:`_n_state`)."""
    need = float(n_samples) * n * n * 8 * COV_ARRAYS
    if need > MAX_FILTER_BYTES:
        raise EndostateInputError(
            where, f"{n_samples} samples with a state of {n} (n_links {n_links}) need about "
                   f"{need / 2 ** 30:.3g} GiB of covariances, above the limit of "
                   f"{MAX_FILTER_BYTES / 2 ** 30:g} GiB (MAX_FILTER_BYTES): split the log")


def _refuse_share(where: str, column: str, bad: np.ndarray, of: int, what: str,
                  limit: float) -> None:
    count = int(bad.sum())
    if count >= MIN_REFUSED_TO_STOP and count / of > limit:
        row = int(np.flatnonzero(bad)[0]) + 1
        raise EndostateInputError(
            where, f"column '{column}': {count} of {of} samples ({count / of:.1%}) {what} "
                   f"(first at row {row}), above the max_refused_share {limit:g}: wrong units "
                   "or columns?")


def implausible_fcell(fcell_n: np.ndarray, linear_n: np.ndarray, delta_mm: np.ndarray,
                      gains: tuple[float, float, float], curve_per_n: float,
                      p: PlausibilityParams) -> np.ndarray:
    """(T,) bool: the finite raw readings fcell_n (N) outside the load cell's range,
    beyond its curve's turning point (1 + 4 q r <= 0), or whose reading through
    the curve, linear_n (:func:`linearized_fcell`), implies a tip force below
    fcell_min_tip_force_n at the LVDT's delta_mm; gains: (a1, a0, G) floats.
    Host side; the batch screen and the monitor's stream share it."""
    a1, a0, g = gains
    implied = (linear_n - (a1 * delta_mm + a0)) / g
    with np.errstate(invalid="ignore"):
        return np.isfinite(fcell_n) & ~((fcell_n >= p.fcell_min_n) & (fcell_n <= p.fcell_max_n)
                                        & (implied >= p.fcell_min_tip_force_n)
                                        & (1.0 + 4.0 * curve_per_n * fcell_n > 0.0))


def _screen(t: np.ndarray, d: np.ndarray, fc: np.ndarray, cam: np.ndarray,
            params: EndoscopeModelParams, where: str):
    """Implausible samples (module doc): returns (delta bridged, F_cell through
    the load cell's curve (:func:`linearized_fcell`), camera, refused entries
    NaN, flags (T,) int32, (bridged, fcell refused, camera refused)). Raises for
    a step above max_sample_interval_s or a channel with more than
    max_refused_share refused."""
    n = t.shape[0]
    flags = np.zeros(n, np.int32)
    curve = float(params.filter.loadcell_quadratic_per_n)
    lin = linearized_fcell(fc, curve)
    p = params.plausibility
    if p is None:
        return d, lin, cam, flags, (0, 0, 0)
    dts = np.diff(t)
    if np.any(dts > p.max_sample_interval_s):
        i = int(np.flatnonzero(dts > p.max_sample_interval_s)[0]) + 1
        raise EndostateInputError(
            where, f"row {i + 1}, column 't_s': step of {dts[i - 1]:.6g} s after "
                   f"{t[i - 1]:.6g} s, above max_sample_interval_s {p.max_sample_interval_s:g} s "
                   "(a log is one run)")
    bad_d = ~((d >= p.lvdt_min_mm) & (d <= p.lvdt_max_mm))
    lvdt_range = f"outside the LVDT travel [{p.lvdt_min_mm:g}, {p.lvdt_max_mm:g}] mm"
    if bad_d.all():
        raise EndostateInputError(where, f"column 'delta_mm': every sample {lvdt_range}")
    _refuse_share(where, "delta_mm", bad_d, n, lvdt_range, p.max_refused_share)
    if bad_d.any():
        good = ~bad_d
        d = d.copy()
        d[bad_d] = np.interp(t[bad_d], t[good], d[good])
        flags[bad_d] |= HEALTH_LVDT_BRIDGED
    e = params.endoscope
    finite = np.isfinite(fc)
    gains = (float(e.intrinsic_slope_n_per_mm), float(e.intrinsic_offset_n),
             float(e.force_gain))
    bad_fc = implausible_fcell(fc, lin, d, gains, curve, p)
    _refuse_share(where, "fcell_n", bad_fc, int(finite.sum()),
                  f"outside the load-cell range [{p.fcell_min_n:g}, {p.fcell_max_n:g}] N"
                  f"{_turning_point_text(curve, p)} or implying a tip force below "
                  f"{p.fcell_min_tip_force_n:g} N", p.max_refused_share)
    fc = np.where(bad_fc | bad_d, np.nan, lin)
    flags[bad_fc] |= HEALTH_FCELL_REFUSED
    lo = np.array([p.camera_x_min_mm, p.camera_y_min_mm, p.camera_theta_min_deg])
    hi = np.array([p.camera_x_max_mm, p.camera_y_max_mm, p.camera_theta_max_deg])
    present = np.any(np.isfinite(cam), axis=1)
    with np.errstate(invalid="ignore"):
        bad_cam = np.any(np.isfinite(cam) & ((cam < lo) | (cam > hi)), axis=1)
    _refuse_share(where, "cam_x_mm", bad_cam, int(present.sum()),
                  "of the camera fixes outside the workspace", p.max_refused_share)
    cam = np.where((bad_cam | bad_d)[:, None], np.nan, cam)
    flags[bad_cam] |= HEALTH_CAMERA_REFUSED
    return d, fc, cam, flags, (int(bad_d.sum()), int(bad_fc.sum()), int(bad_cam.sum()))


def _turning_point_text(q_per_n: float, p: PlausibilityParams) -> str:
    """The refusal line's ", above (q < 0) or below (q > 0) the curve's turning point
    R N" where the load cell's curve r = T + q T^2 turns (R = -1 / (4 q)) inside
    the plausible range; else the empty string."""
    if q_per_n == 0.0:
        return ""
    r = -1.0 / (4.0 * q_per_n)
    if not p.fcell_min_n < r < p.fcell_max_n:
        return ""
    return f", {'above' if q_per_n < 0 else 'below'} the curve's turning point {r:.6g} N"


def linearized_fcell(fcell_n: np.ndarray, q_per_n: float) -> np.ndarray:
    """The load cell's readings r (N, (T,), NaN passed through) through the
    inverse of its curve r = T + q T^2: T = 2 r / (1 + sqrt(1 + 4 q r)), the
    root near r (host side; q = 0 returns r exactly). q_per_n: the model file's
    loadcell_quadratic_per_n, 1/N (``calibrate-sensors`` fits it). A reading
    beyond the curve's turning point (1 + 4 q r <= 0) is NaN: the cell cannot
    read it (the plausibility screen refuses and counts it first)."""
    r = np.asarray(fcell_n, float)
    if q_per_n == 0.0:
        return r
    with np.errstate(invalid="ignore"):
        return 2.0 * r / (1.0 + np.sqrt(1.0 + 4.0 * q_per_n * r))


def screen_log(log: SensorLog, params: EndoscopeModelParams, where: str = "log"):
    """A log's implausible samples screened out (module doc), host side.

    Returns (delta_mm (T,) bridged, fcell_n (T,) through the load cell's curve
    (:func:`linearized_fcell`), NaN where refused or bridged,
    flags (T,) int32, counts {"lvdt_bridged", "fcell_refused",
    "camera_refused"}). Raises EndostateInputError as :func:`prepare_inputs`.
    """
    t, d, fc, cam = _check_log(log, where)
    d, fc, _, flags, c = _screen(t, d, fc, cam, params, where)
    return d, fc, flags, dict(zip(("lvdt_bridged", "fcell_refused", "camera_refused"), c))


def knob_half_window(window_s: float, dt_s: float) -> int:
    """m of delta~'s fit over samples k-m..k+m: KNOB_WINDOW_PERIODS spindle periods
    (window_s, s) in nominal steps dt_s (s), at least 1."""
    return max(1, int(round(KNOB_WINDOW_PERIODS * window_s / dt_s)))


def knob_step_var_frac(m: int) -> float:
    """Noise variance of delta~'s step delta~_k - delta~_(k-1) over that of one
    reading, for the fit over k-m..k+m (:func:`smoothed_delta_mm`) inside a log.
    The step is linear in the readings: the fit's weights c_j = (3 (3m^2 + 3m - 1)
    - 15 j^2) / N, N = (2m + 1)(4m^2 + 4m - 3), entering and leaving at the ends
    (-c_m each) and c_(j+1) - c_j = -15 (2j + 1) / N between, so the sum of their
    squares is (18 (2m - 1)^2 (m - 1)^2 + 150 m (2m - 1)(2m + 1)) / N^2. The rate's
    sd is about 0.46 mm/s at 0.01 mm and 5,000 rpm, at 500 Hz to 2 kHz alike (m dt
    is two spindle periods). Host side: one value a log, from its nominal step."""
    m = float(m)
    n = (2 * m + 1) * (4 * m * m + 4 * m - 3)
    return (18 * (2 * m - 1) ** 2 * (m - 1) ** 2 + 150 * m * (2 * m - 1) * (2 * m + 1)) / n ** 2


def smoothed_delta_mm(delta_mm: np.ndarray, m: int) -> np.ndarray:
    """delta~: local quadratic (Savitzky-Golay) fit of delta over samples k-m..k+m,
    (T,) mm (host side). A moving average would be biased by delta'' m^2 dt^2 / 6
    where a ramp curves (0.1 mm on a 0.13 s ramp of 4 mm); the quadratic fit is
    not. Logs shorter than the window get a single quadratic fit."""
    n = delta_mm.shape[0]
    w = 2 * m + 1
    if n < w:
        k = np.arange(n, dtype=float)
        return np.polyval(np.polyfit(k, delta_mm, min(2, n - 1)), k)
    return savgol_filter(delta_mm, w, 2, mode="interp")


def smoothed_delta_var_table(m: int) -> tuple[float, np.ndarray]:
    """(interior share, edge shares (m,)) of :func:`smoothed_delta_var_frac` for a
    window of 2m + 1 samples: savgol's sum of squared weights, and the leverage of
    the edge fit at a log's first m samples (the last m mirror them)."""
    w = 2 * m + 1
    return float(np.sum(savgol_coeffs(w, 2) ** 2)), _fit_leverage(w, 2)[:m]


def smoothed_delta_var_frac(index: np.ndarray, n: Optional[int], m: int,
                            table: Optional[tuple[float, np.ndarray]] = None) -> np.ndarray:
    """Noise variance of :func:`smoothed_delta_mm` over that of one reading, (K,), for
    the samples ``index`` (K,) of a log of n samples (None: the log goes on past
    index + m). delta~_k = sum_j c_kj delta_j, so with white reading noise the
    share is sum_j c_kj^2: savgol's weights in the interior, and at the log's
    first and last m samples (and in a log shorter than 2m + 1) the leverage of
    the quadratic fit that gives them. table: :func:`smoothed_delta_var_table`'s
    (m) if already at hand (a stream calls this once a push)."""
    index = np.asarray(index, np.int64)
    w = 2 * m + 1
    if n is not None and n < w:
        return _fit_leverage(n, min(2, n - 1))[index]
    interior, edge = smoothed_delta_var_table(m) if table is None else table
    out = np.full(index.shape, interior)
    start = index < m
    out[start] = edge[index[start]]
    if n is not None:
        end = index >= n - m
        out[end] = edge[n - 1 - index[end]]
    return out


def _fit_leverage(n: int, degree: int) -> np.ndarray:
    """(n,) diagonal of the hat matrix of a polynomial fit of this degree to n
    equally spaced points (sum of the squared weights that give each fitted value)."""
    x = np.arange(n, dtype=float) - 0.5 * (n - 1)
    X = np.vander(x, degree + 1)
    Q = np.linalg.qr(X)[0]
    return np.sum(Q ** 2, axis=1)


def window_split(a: np.ndarray, b: np.ndarray, origin: float, win: float,
                 d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split each sample's interval [a, b] (s) over the spindle windows of length
    ``win`` (s) counted from ``origin``: (ja, jb) the window numbers of its ends
    (int64) and (wa, wb) the lengths (s) in each (wb = 0 unless it crosses an
    edge; slivers under 1e-9 of the nominal step ``d`` are dropped)."""
    ja = np.floor((a - origin) / win).astype(np.int64)
    jb = np.floor((b - origin) / win).astype(np.int64)
    edge = origin + jb * win
    split = jb > ja
    wa = np.where(split, edge - a, b - a)
    wb = np.where(split, b - edge, 0.0)
    sliver = 1e-9 * d
    return ja, jb, np.where(wa > sliver, wa, 0.0), np.where(wb > sliver, wb, 0.0)


def knob_rate_mm_per_s(knob_step_mm: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """The smoothed LVDT's rate per step, mm/s: knob_step_mm / dt_s, 0 where dt_s is 0
    (a log's first sample). (T,) arrays in, (T,) out (host side, numpy)."""
    moved = dt_s > 0
    return np.where(moved, knob_step_mm / np.where(moved, dt_s, 1.0), 0.0)


def prepare_inputs(log: SensorLog, params: EndoscopeModelParams,
                   where: str = "log") -> PreparedLog:
    """Time steps, load-cell windows, camera fixes and flags of one log (module doc).

    Raises EndostateInputError for a log the filter cannot take (fewer than 2
    samples or more than MAX_LOG_SAMPLES, covariances above MAX_FILTER_BYTES,
    time not increasing, non-finite delta, a spindle period shorter than two
    samples, implausible samples beyond the model's limits: module doc).
    Every array is sized by the number of samples, none by the time span.
    """
    t, delta, fcell, cam = _check_log(log, where)
    n = t.shape[0]
    _check_size(n, _n_links(params), _n_state(params), where)
    dts = np.diff(t)
    d = float(np.median(dts))
    win = float(params.window_s)
    if win < 2.0 * d:
        raise EndostateInputError(where, f"spindle period {win * 1e3:.3g} ms is shorter than two "
                                         f"samples ({d * 1e3:.3g} ms): cannot average a period")
    missing = ~np.isfinite(fcell)
    delta, fcell, cam, flags, refused = _screen(t, delta, fcell, cam, params, where)
    flags[1:][dts > GAP_FACTOR * d] |= HEALTH_TIME_GAP
    finite = np.isfinite(fcell)
    flags[missing] |= HEALTH_FCELL_MISSING

    # each sample stands for [a, b], at most one nominal dt long, centred on it
    half_prev = 0.5 * np.minimum(np.r_[d, dts], d)
    half_next = 0.5 * np.minimum(np.r_[dts, d], d)
    a, b = t - half_prev, t + half_next
    origin = a[0]
    ja, jb, wa, wb = window_split(a, b, origin, win, d)
    # window numbers -> indices of the windows that hold a sample (at most 2n,
    # whatever the time span)
    win_ids, inverse = np.unique(np.r_[ja, jb], return_inverse=True)
    ja, jb = inverse[:n], inverse[n:]
    n_win = win_ids.shape[0]
    idx = np.arange(n)

    def acc(vals_a, vals_b):
        out = np.zeros(n_win)
        np.add.at(out, ja, vals_a)
        np.add.at(out, jb, vals_b)
        return out

    fa, fb = np.where(finite, wa, 0.0), np.where(finite, wb, 0.0)
    f0 = np.where(finite, fcell, 0.0)
    sw = acc(fa, fb)
    sw2 = acc(fa ** 2, fb ** 2)
    swf = acc(fa * f0, fb * f0)
    swd = acc(fa * delta, fb * delta)
    m_knob = knob_half_window(win, d)
    smooth_d = smoothed_delta_mm(delta, m_knob)
    sws = acc(fa * smooth_d, fb * smooth_d)
    end = np.full(n_win, -1, np.int64)
    np.maximum.at(end, ja[wa > 0], idx[wa > 0])
    np.maximum.at(end, jb[wb > 0], idx[wb > 0])
    present = end >= 0                        # windows that hold any sample
    used = present & (sw > 0)
    empty = present & ~(sw > 0)
    coverage = np.minimum(sw / win, 1.0)
    partial = used & (coverage < 1.0 - 1e-6)

    y_lc = np.full((n, 1), np.nan)
    win_delta = delta.copy()
    win_lag = np.zeros(n)
    inv_neff = np.ones(n)
    cov_s = np.ones(n)
    k = end[used]
    y_lc[k, 0] = swf[used] / sw[used]
    win_delta[k] = swd[used] / sw[used]
    win_lag[k] = smooth_d[k] - sws[used] / sw[used]
    inv_neff[k] = sw2[used] / sw[used] ** 2
    cov_s[k] = coverage[used]
    flags[end[empty]] |= HEALTH_EMPTY_WINDOW
    flags[end[partial]] |= HEALTH_PARTIAL_WINDOW

    dt = np.r_[0.0, dts]
    knob_step = np.r_[0.0, np.diff(smooth_d)]
    var_frac = smoothed_delta_var_frac(idx, n, m_knob)
    u = StepInputs(jnp.asarray(delta), jnp.asarray(knob_step), jnp.asarray(win_delta),
                   jnp.asarray(win_lag), jnp.asarray(inv_neff), jnp.asarray(cov_s),
                   jnp.asarray(knob_rate_mm_per_s(knob_step, dt)), jnp.asarray(smooth_d),
                   jnp.asarray(var_frac), jnp.asarray(np.full(n, knob_step_var_frac(m_knob))))
    inputs = U.UKFInputs(jnp.asarray(dt), u, (jnp.asarray(y_lc), jnp.asarray(cam)),
                         (jnp.asarray(np.isfinite(y_lc)), jnp.asarray(np.isfinite(cam))))
    return PreparedLog(t_s=t, inputs=inputs, flags=flags, windows=int(present.sum()),
                       empty_windows=int(empty.sum()), lvdt_bridged=refused[0],
                       fcell_refused=refused[1], camera_refused=refused[2])


# ---------------------------------------------------------------------------
# Output transform (per sample; vmapped / chunked over time)


def _inverse(J: Array) -> Array:
    """J^-1 of a nonsingular J (N, N): Gauss-Jordan on the normal equations J'J X = J'
    (symmetric positive definite, so no pivoting is needed). Plain jnp in a rolled
    loop: no LAPACK call, little to compile."""
    n = J.shape[-1]
    rows = jnp.arange(n)

    def eliminate(k, aug):
        row = aug[k] / aug[k, k]
        aug = aug - jnp.outer(jnp.where(rows == k, 0.0, aug[:, k]), row)
        return aug.at[k].set(row)

    return lax.fori_loop(0, n, eliminate, jnp.concatenate([J.T @ J, J.T], axis=1))[:, n:]


def _chain_solve(theta_rad: Array, load_rad_per_mm: Array, params: EndoscopeModelParams,
                 n_bends: int | None = None) -> Array:
    """Self-consistent joint angles (P, N) rad at P sigma points, point 0 the centre.

    theta_rad (P,); load_rad_per_mm (P, N) = F / K_i. CENTRE_ITERATIONS relaxed
    fixed-point steps on the centre alone, then CHORD_STEPS chord (simplified
    Newton) steps at every point, q <- q - J0^-1 r(q), with J0 the closed-form
    Jacobian at the centre's solution (module doc, "Output transform").
    n_bends: if given, only the first n_bends points (the centre among them)
    may have a bend other than the centre's; the first chord step, taken from
    the centre's q at every point, then reuses the centre's arms for the others
    (the same numbers: the arms depend on q and theta only).
    """
    e = params.endoscope
    args = (e.link_length_mm, e.psi)
    n = load_rad_per_mm.shape[-1]
    th0, ld0 = theta_rad[0], load_rad_per_mm[0]
    q0 = jnp.full((n,), 1.0, theta_rad.dtype) * th0 / n
    q0 = lax.fori_loop(0, CENTRE_ITERATIONS, lambda _, q: q - SELF_CONSISTENT_RELAXATION
                       * equilibrium_residual(q, th0, ld0, *args), q0)
    j_inv_t = _inverse(equilibrium_jacobian(q0, th0, ld0, *args)).T
    q = jnp.broadcast_to(q0, load_rad_per_mm.shape)
    steps = CHORD_STEPS
    if n_bends is not None and steps:
        own = equilibrium_arms_mm(q[:n_bends], theta_rad[:n_bends], e.link_length_mm)
        arms = jnp.concatenate([own, jnp.broadcast_to(own[:1], (q.shape[0] - n_bends, n))])
        q = q - equilibrium_residual(q, theta_rad, load_rad_per_mm, *args, arms_mm=arms) @ j_inv_t
        steps -= 1
    return lax.fori_loop(0, steps, lambda _, q: q - equilibrium_residual(
        q, theta_rad, load_rad_per_mm, *args) @ j_inv_t, q)


def _z_index(n_links: int) -> np.ndarray:
    """State elements the outputs depend on: z = (f, eps_g, b, c_1..c_N, d_x, d_y)."""
    return np.r_[I_FORCE, I_EPS_G, I_SLACK, np.arange(I_C, _i_pose(n_links) + N_POSE)]


def _z_cov(cov: Array, params: EndoscopeModelParams, delta_var_frac: Array = 1.0) -> Array:
    """cov[z, z] (symmetrised) plus the LVDT noise on b + e_delta (module doc):
    lvdt_sd^2 delta_var_frac (1: a raw reading; delta~'s share otherwise)."""
    idx = _z_index(_n_links(params))
    Pzz = cov[np.ix_(idx, idx)].at[2, 2].add(params.filter.lvdt_sd_mm ** 2 * delta_var_frac)
    return 0.5 * (Pzz + Pzz.T)


def output_moments(mean: Array, cov: Array, delta_mm: Array, params: EndoscopeModelParams,
                   full_cov: bool = False, root: Optional[Array] = None,
                   delta_var_frac: Array = 1.0):
    """Moments of the DESIGN 7 quantities at one sample.

    mean (n,), cov (n, n): the state's belief; delta_mm: the sample's LVDT value
    (the filter's outputs take delta~, StepInputs.smooth_delta_mm), whose noise
    variance is lvdt_sd^2 delta_var_frac (1: a raw reading). slack_mm is a
    state element (exact). The force, the tip pose and q come from the
    unscented transform of z = (f, eps_g, b + e_delta, c, d), with e_delta
    that noise (the chain depends on b and delta only through theta). root: a
    lower square root of z's covariance (:func:`_z_cov`) if already known, else
    :func:`ukf.safe_sqrt`'s. Returns (mean (5 + N,), var (5 + N,), cov (5 + N,
    5 + N) or None); the slack's
    cross-covariances are by statistical linear regression on z (the
    unscented transform's own linearisation).

    The chain is solved at the 2 (n_z - N_POSE) + 1 sigma points that differ
    in (f, eps_g, b, c) (root lower triangular with d last: the points along
    d's two columns have the centre's chain) by :func:`_chain_solve`.
    """
    n_links = _n_links(params)
    idx = _z_index(n_links)
    nz = idx.shape[0]
    zm = mean[idx]
    if root is None:
        root = U.safe_sqrt(_z_cov(cov, params, delta_var_frac))[0]
    wm, wc, scale = U.merwe_weights(nz, output_sigma_params(nz))
    S = scale * root.T
    pts = jnp.concatenate([zm[None, :], zm[None, :] + S, zm[None, :] - S], axis=0)
    nc = nz - N_POSE                                           # columns that move the chain
    nb = 3                                                     # of them, those that move b
    m = nc - nb

    def own(a):
        # the points with a chain of their own: the centre, + and - along (f, eps_g, b)
        # (the bends of their own), then + and - along c
        return jnp.concatenate([a[:1 + nb], a[1 + nz:1 + nz + nb], a[1 + nb:1 + nc],
                                a[1 + nz + nb:1 + nz + nc]])

    def every(a):     # back to all 2 nz + 1 points: those along d have the centre's chain
        centre = jnp.broadcast_to(a[:1], (N_POSE,) + a.shape[1:])
        lo, hi = 1 + 2 * nb, 1 + 2 * nb + m
        return jnp.concatenate([a[:1 + nb], a[lo:hi], centre, a[1 + nb:lo], a[hi:], centre])

    e = params.endoscope
    force = pts[:, 0] / (1.0 + pts[:, 1])
    cp = own(pts)
    theta = total_angle_rad(delta_mm, cp[:, 2], e.ring_radius_mm)
    load = own(force)[:, None] / (e.stiffness_nmm_per_rad * jnp.exp(-cp[:, 3:3 + n_links]))
    qc = _chain_solve(theta, load, params, n_bends=1 + 2 * nb)
    q, pose = every(qc), every(_poses(qc, params))
    a = discrepancy_share(force, params)
    pose = jnp.concatenate([pose[:, :2] + a[:, None] * pts[:, 3 + n_links:], pose[:, 2:]], axis=1)
    G = jnp.concatenate([force[:, None], pose, q], axis=1)
    gm = wm @ G
    dG = G - gm
    # The centre's weight is negative (output_sigma_params). Where that leaves the
    # (force, tip) block indefinite, or a variance <= 0, the covariance about the
    # centre instead, P + s s' with s = gm - G_0 (every other weight is > 0, so it is
    # >= 0; a quadratic's variance 1.5 times its own there, as data, not a branch).
    shift = gm - G[0]
    if full_cov:
        Pgg = (dG.T * wc) @ dG
        ok = jnp.all(jnp.isfinite(U.cholesky_lower(Pgg[:4, :4])))
        Pgg = jnp.where(ok, Pgg, Pgg + jnp.outer(shift, shift))
        dgg = jnp.diag(Pgg)
    else:
        dgg = wc @ (dG * dG)                                  # no (G, G) product for the sds
        dgg = jnp.where(dgg > 0, dgg, dgg + shift * shift)
    out_mean = jnp.concatenate([gm[:1], mean[I_SLACK][None], gm[1:]])
    out_var = jnp.concatenate([dgg[:1], cov[I_SLACK, I_SLACK][None], dgg[1:]])
    if not full_cov:
        return out_mean, out_var, None
    Pzg = ((pts - zm).T * wc) @ dG
    cov_bg = cov[I_SLACK, idx] @ U.cho_solve_lower(root, Pzg)    # (1 + 3 + N,)
    order = np.r_[0, np.arange(1, 4 + n_links)]
    full = jnp.zeros((5 + n_links, 5 + n_links))
    gi = np.r_[0, np.arange(2, 5 + n_links)]                     # g's rows in the output
    full = full.at[np.ix_(gi, gi)].set(0.5 * (Pgg + Pgg.T)[np.ix_(order, order)])
    full = full.at[1, gi].set(cov_bg).at[gi, 1].set(cov_bg).at[1, 1].set(cov[I_SLACK, I_SLACK])
    return out_mean, out_var, full


def force_angle_moments(mean: Array, cov: Array, delta_mm: Array, params: EndoscopeModelParams,
                        delta_var_frac: Array = 1.0) -> tuple[Array, Array, Array, Array]:
    """The force's and the tip angle's moments of :func:`output_moments`, without its chain.

    mean (n,), cov (n, n), delta_mm (), delta_var_frac () as output_moments takes them;
    returns (force mean N, force variance N^2, tip angle mean deg, tip angle variance
    deg^2), the same unscented transform of z:

    * the force f / (1 + eps_g) reads z's first two elements only. With z's root lower
      triangular (a Cholesky factor, as :func:`moments_over_time` takes it), the points
      along the other n_z - 2 columns carry the centre's force, and the root's leading
      2 x 2 block is the Cholesky factor of z's leading 2 x 2 block: 4 points differ;
    * the tip angle is the joints' sum, which the chain solve keeps at the total bend
      theta = (delta - (b + e_delta)) / R_ring (:func:`~endostate.physics.mechanics.
      equilibrium_residual`), linear in z: its transform is exact, the mean at z's mean
      and the variance var(b + e_delta) / R_ring^2.

    Equal to output_moments' to rounding (tests/test_endoscope.py); where z's covariance
    has no Cholesky factor, output_moments takes :func:`ukf.safe_sqrt`'s repair and this
    the 2 x 2 block's own factor.
    """
    idx = _z_index(_n_links(params))
    nz = idx.shape[0]
    a, b_, c = cov[I_FORCE, I_FORCE], cov[I_EPS_G, I_FORCE], cov[I_EPS_G, I_EPS_G]
    l00 = jnp.sqrt(a)
    l10 = jnp.where(l00 > 0, b_ / jnp.where(l00 > 0, l00, 1.0), 0.0)
    l11 = jnp.sqrt(jnp.maximum(c - l10 * l10, 0.0))
    wm, wc, scale = U.merwe_weights(nz, output_sigma_params(nz))
    f, g = mean[I_FORCE], mean[I_EPS_G]
    df = scale * jnp.stack([l00, -l00, 0.0, 0.0])
    dg = scale * jnp.stack([l10, -l10, l11, -l11])
    force0 = f / (1.0 + g)
    force = (f + df) / (1.0 + g + dg)                  # the 4 points that move the force
    w, rest = wm[1], 2 * (nz - 2)                      # rest: points at the centre's force
    fm = (wm[0] + rest * w) * force0 + w * jnp.sum(force)
    fv = (wc[0] + rest * w) * (force0 - fm) ** 2 + w * jnp.sum((force - fm) ** 2)
    e = params.endoscope
    to_deg = 180.0 / np.pi
    th = to_deg * total_angle_rad(delta_mm, mean[I_SLACK], e.ring_radius_mm)
    thv = (to_deg / e.ring_radius_mm) ** 2 * (cov[I_SLACK, I_SLACK]
                                             + params.filter.lvdt_sd_mm ** 2 * delta_var_frac)
    return fm, fv, th, thv


def _chunk_moments(means: Array, covs: Array, delta_mm: Array, var_frac: Array,
                   params: EndoscopeModelParams, full_cov: bool):
    """:func:`output_moments` over one chunk (B samples). The square roots are
    plain Cholesky factors; only if one of them is not finite does the chunk
    take :func:`ukf.safe_sqrt`'s repair chain (a lax.cond outside the vmap, so
    the repair costs nothing in the normal case)."""
    Pzz = jax.vmap(lambda P, v: _z_cov(P, params, v))(covs, var_frac)
    roots = jax.vmap(U.cholesky_lower)(Pzz)
    roots = lax.cond(jnp.all(jnp.isfinite(roots)), lambda: roots,
                     lambda: jax.vmap(lambda P: U.safe_sqrt(P)[0])(Pzz))
    return jax.vmap(lambda m, P, d, r: output_moments(m, P, d, params, full_cov, r))(
        means, covs, delta_mm, roots)


def moments_over_time(means: Array, covs: Array, delta_mm: Array, params: EndoscopeModelParams,
                      full_cov: bool = False,
                      delta_var_frac: Optional[Array] = None) -> EndoscopeMoments:
    """:func:`output_moments` over T samples (chunked vmap in a scan).

    means (T, n), covs (T, n, n), delta_mm (T,), delta_var_frac (T,) (None: raw
    readings, 1) -> EndoscopeMoments.
    """
    if delta_var_frac is None:
        delta_var_frac = jnp.ones_like(delta_mm)
    # Equal chunks of at most OUTPUT_CHUNK samples, the last padded with copies
    # of the last sample (a scan over vmapped chunks, no remainder pass).
    T = means.shape[0]
    n_chunks = -(-T // OUTPUT_CHUNK)
    chunk = -(-T // n_chunks)
    pad = n_chunks * chunk - T

    def blocks(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((n_chunks, chunk) + a.shape[1:])

    res = lax.map(lambda b: _chunk_moments(*b, params, full_cov),
                  (blocks(means), blocks(covs), blocks(delta_mm), blocks(delta_var_frac)))
    om, ov, oc = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:])[:T], res)
    sd = jnp.sqrt(jnp.maximum(ov, 0.0))
    ssd = jnp.sqrt(jnp.maximum(jnp.diagonal(covs, axis1=-2, axis2=-1), 0.0))
    return EndoscopeMoments(mean=om, sd=sd, cov=oc, state_mean=means, state_sd=ssd,
                            state_cov=covs if full_cov else None)


def scan_inputs(u: StepInputs) -> StepInputs:
    """u without the fields only the outputs read (smooth_delta_mm, smooth_var_frac:
    None, so a scan over u does not slice them at every step)."""
    return u._replace(smooth_delta_mm=None, smooth_var_frac=None)


def estimate_core(inputs: U.UKFInputs, params: EndoscopeModelParams, smooth: bool = False,
                  full_cov: bool = False, gate_prob: float = 0.999,
                  output_stride: int = 1, loadcell_gate: tuple = (None, None),
                  filtered_outputs: bool = True) -> dict:
    """Filter (and smooth) one prepared log and derive the outputs. Pure JAX:
    jit it with smooth, full_cov, gate_prob (the camera's), output_stride,
    loadcell_gate ((gate_prob, reopen windows) of the load cell) and
    filtered_outputs static; vmap or lax.map it over logs.

    Outputs (EndoscopeMoments) are derived at samples 0, s, 2s, ... (s =
    output_stride). With smooth=True and filtered_outputs=False only the
    smoothed outputs are derived ("filtered" is None): one output transform
    instead of two. Returns a dict: filtered (or None), smoothed (or None),
    log_likelihood, health (T,), smoother_health (T,) or None, sensor_status
    (T, 2), nis (T, 2).
    """
    m0, P0 = initial_belief(params)
    sp = sigma_point_params(params)
    meas = _measurements(gate_prob, loadcell_gate)
    sel = slice(None, None, output_stride)
    # the outputs' bend: delta~ and its noise share (module doc, "LVDT"); the filter's
    # scan does not read them, so it does not carry them
    delta, frac = inputs.u.smooth_delta_mm[sel], inputs.u.smooth_var_frac[sel]
    inputs = inputs._replace(u=scan_inputs(inputs.u))
    if smooth:
        # filter and smoother in one (the MBF recursion: ukf.ukf_filter_smoother), rows
        # at the stride only; the same numbers as ukf_filter + ukf_smoother
        out, sm = U.ukf_filter_smoother(PROCESS, meas, m0, P0, inputs, params, sp,
                                        output_stride)
        fm, fc = out.filtered_means, out.filtered_covs
    else:
        out = U.ukf_filter(PROCESS, meas, m0, P0, inputs, params, sp, store_predicted=False)
        fm, fc = out.filtered_means[sel], out.filtered_covs[sel]
    res = {"smoothed": None, "smoother_health": None,
           "log_likelihood": out.log_likelihood, "health": out.health,
           "sensor_status": out.sensor_status, "nis": out.nis}
    if not smooth:
        res["filtered"] = moments_over_time(fm, fc, delta, params, full_cov, frac)
        return res
    res["smoother_health"] = sm.health
    if not filtered_outputs:
        res["filtered"] = None
        res["smoothed"] = moments_over_time(sm.means, sm.covs, delta, params, full_cov, frac)
        return res
    # one output transform over both
    T = delta.shape[0]
    both = moments_over_time(jnp.concatenate([fm, sm.means]),
                             jnp.concatenate([fc, sm.covs]),
                             jnp.concatenate([delta, delta]), params, full_cov,
                             jnp.concatenate([frac, frac]))
    res["filtered"] = jax.tree_util.tree_map(lambda a: a[:T], both)
    res["smoothed"] = jax.tree_util.tree_map(lambda a: a[T:], both)
    return res


_STATIC = ("smooth", "full_cov", "gate_prob", "output_stride", "loadcell_gate", "filtered_outputs")
_estimate_jit = jax.jit(estimate_core, static_argnames=_STATIC)


def _to_estimate(res: dict, prep: PreparedLog, params: EndoscopeModelParams,
                 output_stride: int = 1) -> EndoscopeEstimate:
    def host(m):
        if m is None:
            return None
        return EndoscopeMoments(*(None if a is None else np.asarray(a) for a in m))

    status = np.asarray(res["sensor_status"])
    lc, cam = status[:, 0], status[:, 1]
    nis_lc, nis = np.asarray(res["nis"])[:, 0], np.asarray(res["nis"])[:, 1]
    used = cam == U.SENSOR_USED
    dof = np.asarray(prep.inputs.masks[1]).sum(axis=1)
    nis_dof = float(np.mean(nis[used] / dof[used])) if used.any() else float("nan")
    used_lc = lc == U.SENSOR_USED
    lc_nis = float(np.mean(nis_lc[used_lc])) if used_lc.any() else float("nan")
    health = np.asarray(res["health"]).astype(np.int32) | prep.flags
    sh = res["smoother_health"]
    return EndoscopeEstimate(
        t_s=prep.t_s, output_index=np.arange(0, prep.t_s.shape[0], output_stride),
        filtered=host(res["filtered"]), smoothed=host(res["smoothed"]),
        log_likelihood=float(res["log_likelihood"]), health=health,
        smoother_health=None if sh is None else np.asarray(sh),
        loadcell_status=lc, camera_status=cam, camera_nis=nis, camera_nis_per_dof=nis_dof,
        fixes_used=int(np.sum(cam == U.SENSOR_USED)),
        fixes_rejected=int(np.sum(cam == U.SENSOR_GATED)),
        fixes_failed=int(np.sum(cam == U.SENSOR_FAILED)),
        windows=prep.windows, windows_used=int(np.sum(lc == U.SENSOR_USED)),
        windows_empty=prep.empty_windows, window_s=float(params.window_s),
        n_links=_n_links(params), windows_gated=int(np.sum(lc == U.SENSOR_GATED)),
        windows_reopened=int(np.sum(lc == U.SENSOR_REOPENED)), lvdt_bridged=prep.lvdt_bridged,
        fcell_refused=prep.fcell_refused, camera_refused=prep.camera_refused,
        loadcell_nis=lc_nis)


def filter_arrays(log: SensorLog, model: Model, smooth: bool = False,
                  spindle_rpm: float | None = None, full_cov: bool = False,
                  where: str = "log", output_stride: int = 1,
                  filtered_outputs: bool = True) -> EndoscopeEstimate:
    """Filter one sensor log with the endoscope UKF.

    log: a SensorLog (NaN F_cell and NaN camera entries allowed: left out).
    smooth: also run the unscented RTS smoother (``.smoothed``). spindle_rpm:
    for the load-cell boxcar (default model.removal.spindle_rpm). full_cov:
    keep the full state and output covariances (T, n, n), (T, 5+N, 5+N).
    where: name used in error messages. output_stride: derive the outputs at
    every output_stride-th sample only (the filter still uses every sample).
    filtered_outputs: with smooth=True, False derives the smoothed outputs only
    (``.filtered`` is None; half the output transform).
    """
    params = model_params(model, spindle_rpm)
    prep = prepare_inputs(log, params, where)
    stride = check_stride(output_stride)
    res = _estimate_jit(prep.inputs, params,
                        **_settings(params, smooth, full_cov, stride, filtered_outputs))
    return _to_estimate(res, prep, params, stride)


def _settings(params: EndoscopeModelParams, smooth: bool, full_cov: bool, stride: int,
              filtered_outputs: bool) -> dict:
    """The static arguments of :func:`estimate_core` for filter_arrays' options."""
    return dict(smooth=bool(smooth), full_cov=bool(full_cov), gate_prob=_gate(params),
                output_stride=stride, loadcell_gate=_loadcell_gate(params),
                filtered_outputs=bool(filtered_outputs) or not smooth)


def compile_filter(n_samples: int, model: Model, smooth: bool = False,
                   spindle_rpm: float | None = None, full_cov: bool = False,
                   output_stride: int = 1, filtered_outputs: bool = True) -> None:
    """Compile, ahead of time and without a log, the program that
    :func:`filter_arrays` runs for a log of ``n_samples`` samples with these
    options (the inputs' shapes depend on the number of samples alone): a
    later call of that length and those options runs without compiling.

    For work that knows its logs' length before it has them (the demo compiles
    while it simulates, in another thread: XLA compiles without the GIL). JAX
    compiles a program once when two threads ask for it at once, so a filter
    call that comes before this one ends only waits for it.
    """
    n = int(n_samples)
    if not 2 <= n <= MAX_LOG_SAMPLES:
        raise EndostateInputError("n_samples", f"expected 2 to {MAX_LOG_SAMPLES}, got {n}")
    params = model_params(model, spindle_rpm)
    f8, b1 = jnp.float64, jnp.bool_

    def vec(*shape, dtype=f8):
        return jax.ShapeDtypeStruct((n, *shape), dtype)

    inputs = U.UKFInputs(vec(), StepInputs(*(vec() for _ in StepInputs._fields)),
                         (vec(1), vec(3)), (vec(1, dtype=b1), vec(3, dtype=b1)))
    _estimate_jit.lower(inputs, params, **_settings(params, smooth, full_cov,
                                                    check_stride(output_stride),
                                                    filtered_outputs)).compile()


def check_stride(output_stride) -> int:
    """output_stride as an int >= 1, else EndostateInputError."""
    return whole_number(output_stride, "output_stride")


#: filter_batch's batchings; the first is the default.
BATCHINGS = ("threads", "map", "vmap", "loop")


def filter_batch(logs: Sequence[SensorLog], model: Model, smooth: bool = False,
                 spindle_rpm: float | None = None, full_cov: bool = False,
                 batching: str = "threads", output_stride: int = 1,
                 workers: int | None = None,
                 filtered_outputs: bool = True) -> list[EndoscopeEstimate]:
    """Filter many logs of equal length with one compiled program.

    batching: "threads" (single-log calls of the jitted program on a pool of
    ``workers`` threads, a whole number >= 1, default one per CPU), "map"
    (lax.map over logs in one call), "loop" (a Python loop of single-log calls)
    or "vmap" (for accelerators; on a CPU it also evaluates the camera model at
    every step, because lax.cond becomes a select under vmap, and was 7-11x
    slower). On the 2-core CPU, 27 full-length logs with outputs at every 10th
    sample: threads 6.2 s, loop 9.5 s, map 10.8 s after compile
    (benchmarks/bench_filter.py, BENCHMARKS.md).
    filtered_outputs: as in :func:`filter_arrays`. Every batching is safe from
    many threads at once: the filter and the output transform call no LAPACK
    kernel (:mod:`endostate.estimate.ukf`, "Linear algebra").
    """
    if batching not in BATCHINGS:
        raise ValueError(f"batching must be one of {', '.join(map(repr, BATCHINGS))}, "
                         f"got {batching!r}")
    n_threads = check_threads(workers, len(logs)) if batching == "threads" else 1
    params = model_params(model, spindle_rpm)
    preps = [prepare_inputs(log, params, where=f"logs[{i}]") for i, log in enumerate(logs)]
    if not preps:
        return []
    lengths = {p.t_s.shape[0] for p in preps}
    if len(lengths) != 1:
        raise EndostateInputError("logs", f"filter_batch needs logs of equal length, got "
                                          f"{sorted(lengths)} samples")
    stride = check_stride(output_stride)
    settings = _settings(params, smooth, full_cov, stride, filtered_outputs)

    def single(p):
        return _to_estimate(_estimate_jit(p.inputs, params, **settings), p, params, stride)

    if batching == "loop":
        return [single(p) for p in preps]
    if batching == "threads":
        with ThreadPoolExecutor(n_threads, thread_name_prefix="filter_batch") as pool:
            return list(pool.map(single, preps))
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[p.inputs for p in preps])
    res = _batch_jit(stacked, params, batching=batching, **settings)
    out = []
    for i, p in enumerate(preps):
        ri = jax.tree_util.tree_map(lambda a: a[i], res)
        out.append(_to_estimate(ri, p, params, stride))
    return out


@functools.partial(jax.jit, static_argnames=_STATIC + ("batching",))
def _batch_jit(stacked, params, smooth, full_cov, gate_prob, output_stride, batching,
               loadcell_gate=(None, None), filtered_outputs=True):
    def one(inp):
        return estimate_core(inp, params, smooth, full_cov, gate_prob, output_stride,
                             loadcell_gate, filtered_outputs)

    if batching == "vmap":
        return jax.vmap(one)(stacked)
    return lax.map(one, stacked)


# ---------------------------------------------------------------------------
# Flags


def _flag_counts(health: np.ndarray) -> dict:
    health = np.asarray(health)
    core = [U.HEALTH_JITTER, U.HEALTH_MODIFIED_CHOLESKY, U.HEALTH_NAN_MEASUREMENT,
            U.HEALTH_GATE_REJECTED, U.HEALTH_PREDICT_FAILED, U.HEALTH_UPDATE_FAILED,
            U.HEALTH_BAD_INPUT, U.HEALTH_GATE_REOPENED]
    bits = {**{b: U.describe_health(b)[0] for b in core}, **_FLAG_NAMES}
    out = {}
    for bit, name in bits.items():
        c = int(np.sum((health & bit) != 0))
        if c:
            out[name] = c
    return out
