"""Model files: load and validate.

A model file (TOML) holds every parameter of DESIGN sections 3-5, each as an
inline table ``{ value = ..., unit = "...", source = "..." }``. The loader
checks every key against :data:`SCHEMA`: a missing key, an unknown key, a wrong
type, a unit other than the expected one, or a value out of its plausible range
(:class:`Bounds`: a negative length, ``n_links`` above :data:`MAX_LINKS`, a
sigma-point constant that makes the unscented transform degenerate) raises
:class:`~endostate.errors.EndostateInputError` with one line naming the file,
the key and the range.

An optional ``[scope]`` section (:data:`SCOPE_SCHEMA`, written by ``endostate
calibrate-sensors`` from camera fixes) holds one scope's calibrated prior of the
filter's joint log compliances and pose discrepancy (:class:`ScopePrior`); it
replaces the ``[filter]`` priors of those states. It may hold the bench camera's
calibration too (:data:`SCOPE_CAMERA_SCHEMA`, all of its keys or none).

The parameter groups come back as ``NamedTuple`` pytrees of JAX arrays, ready
for ``jit``/``vmap``/``grad``; only shapes carry static information (the number
of links is ``stiffness_nmm_per_rad.shape[0]``).
"""

from __future__ import annotations

import hashlib
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from endostate.errors import EndostateInputError

DEFAULT_MODEL_NAME = "pentax_es3801.toml"
#: Most links a model file may have: the filter's state has n_links + 8
#: elements, its memory grows with their square per sample and its time with
#: their cube (a real bending section has about 10).
MAX_LINKS = 50
#: Elements of the filter's state besides the N joint compliances
#: (estimate/endoscope.py N_EXTRA + N_POSE; a test keeps the two equal).
FILTER_EXTRA_STATES = 8


class EndoscopeParams(NamedTuple):
    """Bending-section mechanics (DESIGN 3). Lengths mm, forces N.

    stiffness_nmm_per_rad: (N,) joint stiffness K_i.
    psi: (N, N) redistribution matrix of DESIGN 3.4 (zero diagonal, each
    column's off-diagonal summing to 1).
    """

    link_length_mm: Any
    ring_radius_mm: Any
    stiffness_nmm_per_rad: Any
    psi: Any
    intrinsic_slope_n_per_mm: Any
    intrinsic_offset_n: Any
    force_gain: Any

    @property
    def n_links(self) -> int:
        return int(self.stiffness_nmm_per_rad.shape[0])


def uniform_psi(n_links: int) -> jnp.ndarray:
    """The paper's redistribution matrix: Psi_ij = 1/(N-1) off the diagonal, 0 on it. (N, N).

    Every model file's Psi (DESIGN 3.4); the paper's estimator uses it too.
    """
    if n_links < 2:
        raise ValueError(f"uniform_psi needs n_links >= 2, got {n_links}")
    return (jnp.ones((n_links, n_links)) - jnp.eye(n_links)) / (n_links - 1)


class FilterParams(NamedTuple):
    """Noise levels, priors and tuning of the unscented Kalman filter (DESIGN 4, 6).

    Sensor noise: lvdt_sd_mm, loadcell_sd_n, camera_pos_sd_mm,
    camera_angle_sd_deg; loadcell_quadratic_per_n: the load cell's curve q
    (reading = T + q T^2, 1/N; 0 for a linear cell), inverted on the host
    before the filter (estimate/endoscope.py); camera_gate_prob: chi-square level of the camera's
    innovation gate; loadcell_gate_prob: that of the load cell's window
    updates, reopened after loadcell_gate_reopen_windows consecutive refused
    windows (estimate/endoscope.py). Process: the tip force follows the knob, f' = f + beta
    d(delta), beta (N/mm) with prior knob_force_mean/sd_n_per_mm and walk
    knob_force_walk_n_per_mm_sqrt_s, and wanders with intensity^2
    force_walk_n_per_sqrt_s^2 + (force_walk_rel_per_sqrt_s F)^2;
    slack_walk_mm_per_sqrt_s (cable slack, besides the modelled creep).
    Priors of the persistent mismatch states (estimate/endoscope.py):
    initial_slack_sd_mm, initial_force_sd_n, creep_mean/sd_mm_per_n_s,
    intrinsic_slope_rel_sd and force_gain_rel_sd (relative errors of a1, G),
    stiffness_common_log_sd and stiffness_joint_log_sd (log joint compliance:
    common offset and per-joint spread); calibration_stiffness_grade_log_sd (a
    base-to-tip grade of it, in the pose calibration's prior only:
    estimate/sensors.py). Load-cell boxcar: chatter_amplitude_n_per_n
    (chatter amplitude per N of force that leaks into an imperfect window),
    spindle_tolerance_frac (spindle speed off nominal). sigma_*: Merwe sigma points.
    Pose discrepancy (estimate/endoscope.py): pose_discrepancy_sd_mm (prior sd of
    the tip position's model error per axis, reached at forces well above
    pose_discrepancy_force_n). camera_latency_sd_s: sd of the camera's unknown
    delay, its fixes' error while the knob turns (estimate/endoscope.py).
    calibration_camera_offset_sd_mm, calibration_camera_rotation_sd_deg,
    calibration_camera_scale_sd: the pose calibration's prior of the camera's
    own calibration error (offset per axis, rotation about the base, scale), in
    the pose calibration only (estimate/sensors.py).
    """

    lvdt_sd_mm: Any
    loadcell_sd_n: Any
    loadcell_quadratic_per_n: Any
    camera_pos_sd_mm: Any
    camera_angle_sd_deg: Any
    camera_gate_prob: Any
    force_walk_n_per_sqrt_s: Any
    force_walk_rel_per_sqrt_s: Any
    knob_force_mean_n_per_mm: Any
    knob_force_sd_n_per_mm: Any
    knob_force_walk_n_per_mm_sqrt_s: Any
    slack_walk_mm_per_sqrt_s: Any
    initial_slack_sd_mm: Any
    initial_force_sd_n: Any
    creep_mean_mm_per_n_s: Any
    creep_sd_mm_per_n_s: Any
    intrinsic_slope_rel_sd: Any
    force_gain_rel_sd: Any
    stiffness_common_log_sd: Any
    stiffness_joint_log_sd: Any
    calibration_stiffness_grade_log_sd: Any
    chatter_amplitude_n_per_n: Any
    spindle_tolerance_frac: Any
    sigma_alpha: Any
    sigma_beta: Any
    sigma_kappa: Any
    pose_discrepancy_sd_mm: Any
    pose_discrepancy_force_n: Any
    loadcell_gate_prob: Any
    loadcell_gate_reopen_windows: Any
    camera_latency_sd_s: Any
    calibration_camera_offset_sd_mm: Any
    calibration_camera_rotation_sd_deg: Any
    calibration_camera_scale_sd: Any


class PlausibilityParams(NamedTuple):
    """Plausible range of each sensor channel and of the sample interval
    (host-side floats, DESIGN 10). A sample outside is treated as missing and
    flagged (estimate/endoscope.py); a log with more than max_refused_share
    of a channel's samples refused, or a step between samples above
    max_sample_interval_s, is refused as a whole.

    lvdt_min_mm, lvdt_max_mm: LVDT travel. fcell_min_n, fcell_max_n: load-cell
    range. fcell_min_tip_force_n: least tip force a load-cell reading may imply,
    (F_cell - a1 delta - a0) / G (a contact cannot pull). camera_x_min_mm ..
    camera_theta_max_deg: camera workspace.
    """

    lvdt_min_mm: float
    lvdt_max_mm: float
    fcell_min_n: float
    fcell_max_n: float
    fcell_min_tip_force_n: float
    camera_x_min_mm: float
    camera_x_max_mm: float
    camera_y_min_mm: float
    camera_y_max_mm: float
    camera_theta_min_deg: float
    camera_theta_max_deg: float
    max_sample_interval_s: float
    max_refused_share: float


class RemovalParams(NamedTuple):
    """Material-removal model (DESIGN 5) with the paper's Table 3 defaults.

    chatter_lambda: (H,) lambda_1..lambda_H (lambda_1 = 1).
    transmission_alpha_w, transmission_beta_deg: (2,) alpha_i (W/deg^i), beta_i.
    """

    spindle_rpm: Any
    tool_diameter_mm: Any
    mu_amplitude: Any
    mu_phase_rad: Any
    band_halfwidth_hz: Any
    chatter_lambda: Any
    transmission_alpha_w: Any
    transmission_beta_deg: Any
    kappa_mg_per_j: Any
    scale_resolution_g: Any

    @property
    def n_harmonics(self) -> int:
        return int(self.chatter_lambda.shape[0])


class ScopePrior(NamedTuple):
    """One scope's calibrated prior of the filter's (c_1..c_N, d_x, d_y): the
    joint log compliances (1) and the pose discrepancy (mm) of
    estimate/endoscope.py, from a calibration session with camera fixes
    (estimate/sensors.py). mean: (N + 2,); cov: (N + 2, N + 2).

    With the bench camera's calibration (the section's camera keys), the
    camera's k = (offset_x_mm, offset_y_mm, rotation_deg, scale_error) follow d
    (estimate/endoscope.py, camera_frame): mean (N + 6,), cov (N + 6, N + 6), the
    filter carrying k as constants of its state.
    """

    mean: Any
    cov: Any


class Model(NamedTuple):
    """A loaded model file: its parameter groups and where it came from.

    fingerprint: sha256 of the file's bytes (for caches and posterior files).
    scope: the ``[scope]`` section's ScopePrior, or None (the ``[filter]``
    priors of the compliances and the pose discrepancy hold).
    """

    name: str
    path: Path
    fingerprint: str
    endoscope: EndoscopeParams
    filter: FilterParams
    removal: RemovalParams
    max_force_n: float
    plausibility: Any = None  #: PlausibilityParams
    scope: Any = None  #: ScopePrior or None


# --- schema -----------------------------------------------------------------


class Bounds(NamedTuple):
    """Plausible range of a parameter: lo..hi, each end closed unless *_open."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, v: float) -> bool:
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below

    def text(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


def _b(lo: float, hi: float, brackets: str = "[]") -> Bounds:
    return Bounds(float(lo), float(hi), brackets[0] == "(", brackets[1] == ")")


POS = "(]"  # a positive quantity with an upper bound
# key -> (kind, unit, check); kinds: int, float, floats (list of numbers),
# float_or_floats. checks: a Bounds (every value in it), or the older strings
# "pos" (> 0), "nonneg" (>= 0), "any", "prob" (0, 1), "ge2" (>= 2).
# The bounds are plausibility limits (a value outside is a typo or a unit
# slip, or makes the filter degenerate), far wider than any real scope's.
SCHEMA: dict[str, dict[str, tuple[str, str, Any]]] = {
    "endoscope": {
        "n_links": ("int", "1", _b(2, MAX_LINKS)),
        "link_length_mm": ("float", "mm", _b(0, 100, POS)),
        "ring_radius_mm": ("float", "mm", _b(0, 50, POS)),
        "joint_stiffness_nmm_per_rad": ("float_or_floats", "N*mm/rad", _b(0, 1e6, POS)),
        "intrinsic_slope_n_per_mm": ("float", "N/mm", _b(-100, 100)),
        "intrinsic_offset_n": ("float", "N", _b(-100, 100)),
        "force_gain": ("float", "1", _b(0, 100, POS)),
        "max_force_n": ("float", "N", _b(0, 100, POS)),
    },
    "filter": {
        "lvdt_sd_mm": ("float", "mm", _b(0, 1, POS)),
        "loadcell_sd_n": ("float", "N", _b(0, 10, POS)),
        "loadcell_quadratic_per_n": ("float", "1/N", _b(-0.01, 0.01)),
        "camera_pos_sd_mm": ("float", "mm", _b(0, 50, POS)),
        "camera_angle_sd_deg": ("float", "deg", _b(0, 45, POS)),
        "camera_gate_prob": ("float", "1", _b(0.9, 1, "[)")),
        "force_walk_n_per_sqrt_s": ("float", "N/s^0.5", _b(0, 10, POS)),
        "force_walk_rel_per_sqrt_s": ("float", "1/s^0.5", _b(0, 2)),
        "knob_force_mean_n_per_mm": ("float", "N/mm", _b(-20, 20)),
        "knob_force_sd_n_per_mm": ("float", "N/mm", _b(0, 20, POS)),
        "knob_force_walk_n_per_mm_sqrt_s": ("float", "N/(mm*s^0.5)", _b(0, 20)),
        "slack_walk_mm_per_sqrt_s": ("float", "mm/s^0.5", _b(0, 1, POS)),
        "initial_slack_sd_mm": ("float", "mm", _b(0, 10, POS)),
        "initial_force_sd_n": ("float", "N", _b(0, 10, POS)),
        "creep_mean_mm_per_n_s": ("float", "mm/(N*s)", _b(0, 0.1)),
        "creep_sd_mm_per_n_s": ("float", "mm/(N*s)", _b(0, 0.1, POS)),
        "intrinsic_slope_rel_sd": ("float", "1", _b(0, 0.5, POS)),
        "force_gain_rel_sd": ("float", "1", _b(0, 0.2, POS)),
        "stiffness_common_log_sd": ("float", "1", _b(0, 1, POS)),
        "stiffness_joint_log_sd": ("float", "1", _b(0, 1, POS)),
        "calibration_stiffness_grade_log_sd": ("float", "1", _b(0, 2)),
        "chatter_amplitude_n_per_n": ("float", "N/N", _b(0, 5)),
        "spindle_tolerance_frac": ("float", "1", _b(0, 0.5)),
        "sigma_alpha": ("float", "1", _b(0.1, 3)),
        "sigma_beta": ("float", "1", _b(0, 10)),
        "sigma_kappa": ("float", "1", _b(-50, 50)),
        "loadcell_gate_prob": ("float", "1", _b(0.9, 1, "[)")),
        "loadcell_gate_reopen_windows": ("int", "1", _b(1, 10000)),
        "pose_discrepancy_sd_mm": ("float", "mm", _b(0, 20, POS)),
        "pose_discrepancy_force_n": ("float", "N", _b(0, 10, POS)),
        "camera_latency_sd_s": ("float", "s", _b(0, 1)),
        "calibration_camera_offset_sd_mm": ("float", "mm", _b(0, 10, POS)),
        "calibration_camera_rotation_sd_deg": ("float", "deg", _b(0, 10, POS)),
        "calibration_camera_scale_sd": ("float", "1", _b(0, 0.2, POS)),
    },
    "removal": {
        "spindle_rpm": ("float", "rpm", _b(60, 1e6)),
        "tool_diameter_mm": ("float", "mm", _b(0, 100, POS)),
        "mu_amplitude": ("float", "1", _b(0, 10, POS)),
        "mu_phase_rad": ("float", "rad", _b(-7, 7)),
        "n_harmonics": ("int", "1", _b(1, 20)),
        "band_halfwidth_hz": ("float", "Hz", _b(0, 1000, POS)),
        "chatter_lambda": ("floats", "1", _b(0, 1e4)),
        "transmission_alpha_w": ("floats", "W/deg^i", _b(0, 1e3)),
        "transmission_beta_deg": ("floats", "deg", _b(-360, 360)),
        "kappa_mg_per_j": ("float", "mg/J", _b(0, 1e3, POS)),
        "scale_resolution_g": ("float", "g", _b(0, 1, POS)),
    },
    "plausibility": {
        "lvdt_min_mm": ("float", "mm", _b(-1e3, 1e3)),
        "lvdt_max_mm": ("float", "mm", _b(-1e3, 1e3)),
        "fcell_min_n": ("float", "N", _b(-1e4, 1e4)),
        "fcell_max_n": ("float", "N", _b(-1e4, 1e4)),
        "fcell_min_tip_force_n": ("float", "N", _b(-1e3, 0)),
        "camera_x_min_mm": ("float", "mm", _b(-1e4, 1e4)),
        "camera_x_max_mm": ("float", "mm", _b(-1e4, 1e4)),
        "camera_y_min_mm": ("float", "mm", _b(-1e4, 1e4)),
        "camera_y_max_mm": ("float", "mm", _b(-1e4, 1e4)),
        "camera_theta_min_deg": ("float", "deg", _b(-1e4, 1e4)),
        "camera_theta_max_deg": ("float", "deg", _b(-1e4, 1e4)),
        "max_sample_interval_s": ("float", "s", _b(0, 3600, POS)),
        "max_refused_share": ("float", "1", _b(0, 1)),
    },
}
#: The optional [scope] section: all of its keys or none. correlation: the
#: (N + 2)^2 correlation matrix of (c_1..c_N, d_x, d_y), row by row.
SCOPE_SCHEMA: dict[str, tuple[str, str, Any]] = {
    "stiffness_log_mean": ("floats", "1", _b(-3, 3)),
    "stiffness_log_sd": ("floats", "1", _b(0, 1, POS)),
    "pose_discrepancy_mean_mm": ("floats", "mm", _b(-20, 20)),
    "pose_discrepancy_sds_mm": ("floats", "mm", _b(0, 20, POS)),
    "correlation": ("floats", "1", _b(-1, 1)),
}
#: The [scope] section's optional camera calibration (all of these keys or none;
#: without them the camera is taken as exact): the camera's offset (x, y), rotation
#: about the base and scale error, and their sds; with them the section's
#: correlation is the (N + 6)^2 one of (c, d, k).
SCOPE_CAMERA_SCHEMA: dict[str, tuple[str, str, Any]] = {
    "camera_offset_mm": ("floats", "mm", _b(-20, 20)),
    "camera_rotation_deg": ("float", "deg", _b(-10, 10)),
    "camera_scale_error": ("float", "1", _b(-0.2, 0.2)),
    "camera_offset_sds_mm": ("floats", "mm", _b(0, 20, POS)),
    "camera_rotation_sd_deg": ("float", "deg", _b(0, 10, POS)),
    "camera_scale_error_sd": ("float", "1", _b(0, 0.2, POS)),
}
_SECTIONS_ALLOWED = {"meta", "scope"} | set(SCHEMA)


def default_model_path() -> Path:
    """Path of the model file shipped inside the package."""
    return Path(str(resources.files("endostate") / "models" / DEFAULT_MODEL_NAME))


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_value(where: str, key: str, kind: str, check: Any, value: Any) -> Any:
    def fail(what: str) -> None:
        raise EndostateInputError(where, f"key '{key}': {what}")

    if kind == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            fail(f"expected an integer, got {value!r}")
        values = [value]
    elif kind == "float":
        if not _is_number(value):
            fail(f"expected a number, got {value!r}")
        values = [float(value)]
    elif kind in ("floats", "float_or_floats"):
        if kind == "float_or_floats" and _is_number(value):
            values = [float(value)]
        elif isinstance(value, list) and value and all(_is_number(v) for v in value):
            values = [float(v) for v in value]
        else:
            fail(f"expected a {'number or a ' if kind == 'float_or_floats' else ''}"
                 f"non-empty list of numbers, got {value!r}")
    else:  # pragma: no cover - schema error
        raise AssertionError(kind)
    for v in values:
        if not np.isfinite(v):
            fail(f"expected a finite number, got {v!r}")
        if isinstance(check, Bounds):
            if not check.holds(v):
                fail(f"expected a value in {check.text()}, got {v!r}")
            continue
        if check == "pos" and not v > 0:
            fail(f"expected a positive value, got {v!r}")
        if check == "nonneg" and not v >= 0:
            fail(f"expected a non-negative value, got {v!r}")
        if check == "prob" and not 0 < v < 1:
            fail(f"expected a probability in (0, 1), got {v!r}")
        if check == "ge2" and not v >= 2:
            fail(f"expected at least 2, got {v!r}")
    return value


#: A model file is a few kB; anything above this is refused before reading.
MAX_MODEL_BYTES = 1 << 20


def _check_cross(where: str, n_links: int, f: dict, p: dict) -> None:
    """Checks that tie keys together: the sigma points of the filter's state
    (n = n_links + FILTER_EXTRA_STATES) and the plausibility ranges' order."""
    n = n_links + FILTER_EXTRA_STATES
    kappa, alpha = float(f["sigma_kappa"]), float(f["sigma_alpha"])
    if not n + kappa > 0:
        raise EndostateInputError(
            where, f"key 'filter.sigma_kappa': expected n + kappa > 0 for the filter's state "
                   f"size n = {n} (n_links + {FILTER_EXTRA_STATES}), i.e. kappa in "
                   f"({-n}, 50], got {kappa!r}")
    spread = alpha * np.sqrt(n + kappa)      # sqrt(n + lambda): sigma points at this many sd
    gain_sd = float(f["force_gain_rel_sd"])
    if not spread * gain_sd < 1.0:
        raise EndostateInputError(
            where, f"key 'filter.force_gain_rel_sd': expected below 1 / sqrt(n + lambda) = "
                   f"{1.0 / spread:.4g} (sigma_alpha {alpha:g}, sigma_kappa {kappa:g}, n = {n}: "
                   f"the gain error's sigma points must stay above -100 %), got {gain_sd!r}")
    for lo, hi in (("lvdt_min_mm", "lvdt_max_mm"), ("fcell_min_n", "fcell_max_n"),
                   ("camera_x_min_mm", "camera_x_max_mm"), ("camera_y_min_mm", "camera_y_max_mm"),
                   ("camera_theta_min_deg", "camera_theta_max_deg")):
        if not float(p[lo]) < float(p[hi]):
            raise EndostateInputError(
                where, f"key 'plausibility.{hi}': expected above plausibility.{lo} "
                       f"({p[lo]!r}), got {p[hi]!r}")


def _read_toml(path: Path) -> tuple[dict, bytes]:
    try:
        if path.is_dir():
            raise EndostateInputError(path, "is a folder, expected a model file (TOML)")
        if path.is_file() and path.stat().st_size > MAX_MODEL_BYTES:
            raise EndostateInputError(path, f"model file of {path.stat().st_size} bytes is "
                                            f"above the cap of {MAX_MODEL_BYTES}")
        text = path.read_bytes()
    except FileNotFoundError:
        raise EndostateInputError(path, "model file not found") from None
    except OSError as exc:
        raise EndostateInputError(path, f"cannot read model file ({exc.strerror})") from None
    try:
        return tomllib.loads(text.decode("utf-8")), text
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise EndostateInputError(path, f"not valid TOML ({exc})") from None


def _section_values(where: str, doc: dict, section: str, spec: dict) -> dict[str, Any]:
    """The checked values of one section of a model file (every key of spec)."""
    table = doc.get(section)
    if not isinstance(table, dict):
        raise EndostateInputError(where, f"missing section [{section}]")
    for key in table:
        if key not in spec:
            raise EndostateInputError(where, f"unknown key '{section}.{key}'")
    values: dict[str, Any] = {}
    for key, (kind, unit, check) in spec.items():
        full = f"{section}.{key}"
        if key not in table:
            raise EndostateInputError(where, f"missing key '{full}'")
        entry = table[key]
        if not isinstance(entry, dict) or "value" not in entry:
            raise EndostateInputError(
                where, f"key '{full}': expected an inline table "
                       f"{{ value = ..., unit = \"{unit}\", source = \"...\" }}")
        extra = set(entry) - {"value", "unit", "source"}
        if extra:
            raise EndostateInputError(where, f"key '{full}': unknown field(s) {sorted(extra)}")
        if entry.get("unit") != unit:
            raise EndostateInputError(
                where, f"key '{full}': expected unit \"{unit}\", got {entry.get('unit')!r}")
        if not isinstance(entry.get("source"), str) or not entry["source"].strip():
            raise EndostateInputError(where, f"key '{full}': missing its source")
        values[key] = _check_value(where, full, kind, check, entry["value"])
    return values


#: Tolerance of the [scope] correlation's symmetry and unit diagonal (the file
#: holds it to 1e-12 or so: decimal text of a float64 matrix).
_CORRELATION_TOL = 1e-9
#: Smallest eigenvalue a [scope] correlation may have: above it the prior's
#: Cholesky factor is well defined in float64 (a calibration session's
#: posterior reads about 4e-3; a singular matrix, 0 to rounding).
_CORRELATION_MIN_EIGENVALUE = 1e-10


def _correlation(where: str, key: str, values: Any, n: int) -> np.ndarray:
    """The (n, n) correlation matrix of a [scope] key's n^2 numbers (row by row):
    one line for one that is not symmetric, unit-diagonal and positive definite."""
    corr = np.asarray(values, float).reshape(n, n)
    if not (np.allclose(corr, corr.T, rtol=0, atol=_CORRELATION_TOL)
            and np.allclose(np.diag(corr), 1.0, rtol=0, atol=_CORRELATION_TOL)):
        raise EndostateInputError(where, f"key 'scope.{key}': expected a symmetric matrix "
                                         f"with ones on its diagonal")
    corr = 0.5 * (corr + corr.T)
    if not np.linalg.eigvalsh(corr)[0] > _CORRELATION_MIN_EIGENVALUE:
        raise EndostateInputError(where, f"key 'scope.{key}': expected a positive definite "
                                         f"matrix (smallest eigenvalue above "
                                         f"{_CORRELATION_MIN_EIGENVALUE:g})")
    return corr


def scope_prior(where: str, v: dict, n_links: int) -> ScopePrior:
    """The ScopePrior of a checked [scope] section (values v) for n_links joints;
    one line (EndostateInputError) for wrong lengths or a correlation that is
    not symmetric, unit-diagonal and positive definite. With the camera keys
    (:data:`SCOPE_CAMERA_SCHEMA`) the prior is of (c, d, k), else of (c, d)."""
    camera = "camera_offset_mm" in v
    n = n_links + 2 + (4 if camera else 0)
    sizes = [("stiffness_log_mean", n_links), ("stiffness_log_sd", n_links),
             ("pose_discrepancy_mean_mm", 2), ("pose_discrepancy_sds_mm", 2),
             ("correlation", n * n)]
    if camera:
        sizes += [("camera_offset_mm", 2), ("camera_offset_sds_mm", 2)]
    for key, size in sizes:
        if len(v[key]) != size:
            what = ("(n_links + 6)^2: with the camera keys" if camera else "(n_links + 2)^2"
                    ) if key == "correlation" else ("n_links" if size == n_links else "x, y")
            raise EndostateInputError(where, f"key 'scope.{key}': expected {size} numbers "
                                             f"({what}), got {len(v[key])}")
    corr = _correlation(where, "correlation", v["correlation"], n)
    sd = np.concatenate([np.asarray(v["stiffness_log_sd"], float),
                         np.asarray(v["pose_discrepancy_sds_mm"], float)])
    mean = np.concatenate([np.asarray(v["stiffness_log_mean"], float),
                           np.asarray(v["pose_discrepancy_mean_mm"], float)])
    if camera:
        mean = np.r_[mean, np.asarray(v["camera_offset_mm"], float), v["camera_rotation_deg"],
                     v["camera_scale_error"]]
        sd = np.r_[sd, np.asarray(v["camera_offset_sds_mm"], float), v["camera_rotation_sd_deg"],
                   v["camera_scale_error_sd"]]
    return ScopePrior(mean=jnp.asarray(mean), cov=jnp.asarray(sd[:, None] * corr * sd[None, :]))


def load_model(path: str | Path | None = None) -> Model:
    """Load and validate a model file (default: the shipped PENTAX ES-3801 file).

    Raises EndostateInputError (one line: file, key, what was expected).
    """
    path = Path(path) if path is not None else default_model_path()
    doc, raw = _read_toml(path)
    return _model(doc, raw, path)


def model_from_text(text: str, path: str | Path) -> Model:
    """Validate and load a model file's text (as :func:`load_model`, without
    reading a file); path: where the text belongs (messages, Model.path)."""
    path = Path(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise EndostateInputError(path, f"not valid TOML ({exc})") from None
    return _model(doc, text.encode("utf-8"), path)


def _model(doc: dict, raw: bytes, path: Path) -> Model:
    where = str(path)
    for section in doc:
        if section not in _SECTIONS_ALLOWED:
            raise EndostateInputError(where, f"unknown section [{section}] "
                                             f"(expected one of {sorted(_SECTIONS_ALLOWED)})")
    values = {section: _section_values(where, doc, section, spec)
              for section, spec in SCHEMA.items()}

    e, f, r = values["endoscope"], values["filter"], values["removal"]
    n = e["n_links"]
    k = e["joint_stiffness_nmm_per_rad"]
    k = np.full(n, float(k)) if _is_number(k) else np.asarray(k, float)
    if k.shape != (n,):
        raise EndostateInputError(
            where, f"key 'endoscope.joint_stiffness_nmm_per_rad': expected one number or "
                   f"{n} numbers (n_links), got {k.shape[0]}")
    lam = np.asarray(r["chatter_lambda"], float)
    if lam.shape != (r["n_harmonics"],):
        raise EndostateInputError(
            where, f"key 'removal.chatter_lambda': expected {r['n_harmonics']} numbers "
                   f"(n_harmonics), got {lam.shape[0]}")
    for key in ("transmission_alpha_w", "transmission_beta_deg"):
        if len(r[key]) != 2:
            raise EndostateInputError(where, f"key 'removal.{key}': expected 2 numbers (i = 1, 2)")

    _check_cross(where, n, f, values["plausibility"])
    scope = None
    if "scope" in doc:
        spec = SCOPE_SCHEMA
        if isinstance(doc["scope"], dict) and any(key in doc["scope"]
                                                  for key in SCOPE_CAMERA_SCHEMA):
            spec = SCOPE_SCHEMA | SCOPE_CAMERA_SCHEMA
        scope = scope_prior(where, _section_values(where, doc, "scope", spec), n)

    endoscope = EndoscopeParams(
        link_length_mm=jnp.asarray(float(e["link_length_mm"])),
        ring_radius_mm=jnp.asarray(float(e["ring_radius_mm"])),
        stiffness_nmm_per_rad=jnp.asarray(k),
        psi=uniform_psi(n),
        intrinsic_slope_n_per_mm=jnp.asarray(float(e["intrinsic_slope_n_per_mm"])),
        intrinsic_offset_n=jnp.asarray(float(e["intrinsic_offset_n"])),
        force_gain=jnp.asarray(float(e["force_gain"])),
    )
    filt = FilterParams(**{key: jnp.asarray(float(v)) for key, v in f.items()})
    removal = RemovalParams(
        spindle_rpm=jnp.asarray(float(r["spindle_rpm"])),
        tool_diameter_mm=jnp.asarray(float(r["tool_diameter_mm"])),
        mu_amplitude=jnp.asarray(float(r["mu_amplitude"])),
        mu_phase_rad=jnp.asarray(float(r["mu_phase_rad"])),
        band_halfwidth_hz=jnp.asarray(float(r["band_halfwidth_hz"])),
        chatter_lambda=jnp.asarray(lam),
        transmission_alpha_w=jnp.asarray(np.asarray(r["transmission_alpha_w"], float)),
        transmission_beta_deg=jnp.asarray(np.asarray(r["transmission_beta_deg"], float)),
        kappa_mg_per_j=jnp.asarray(float(r["kappa_mg_per_j"])),
        scale_resolution_g=jnp.asarray(float(r["scale_resolution_g"])),
    )
    plaus = PlausibilityParams(**{key: float(v) for key, v in values["plausibility"].items()})
    meta = doc.get("meta", {})
    name = meta.get("name", path.stem) if isinstance(meta, dict) else path.stem
    return Model(
        name=str(name),
        path=path,
        fingerprint=hashlib.sha256(raw).hexdigest(),
        endoscope=endoscope,
        filter=filt,
        removal=removal,
        max_force_n=float(e["max_force_n"]),
        plausibility=plaus,
        scope=scope,
    )
