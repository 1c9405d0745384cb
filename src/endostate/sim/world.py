"""The synthetic world (DESIGN 6): campaigns of grinding runs with known truth.

The world is harder than the estimator's model: its endoscope has per-joint
stiffness off the model's (spread about +-10 % per joint, mean off by up to
15 %), intrinsic-force line and force gain off by up to 5 %, moment arms that
follow the deflected shape (self-consistent DESIGN 3.4), a cable that creeps
with the load it has carried plus a slow random walk, an unknown initial
slack, a load cell that rings at the spindle harmonics, a contact force that
wanders around its preset, and a camera that drops fixes and now and then
takes the wrong marker. Removed mass follows DESIGN 5 with a batch-level kappa
and run-level scatter, weighed to 0.1 mg.

Protocol of one run (paper section 1.4, times scaled by
``WorldConfig.duration_scale``): the scope starts free at 90 deg; at
``ramp_start_s`` the operator turns the knob, over ``ramp_duration_s``, to the
preset bend and force (a raised-cosine ramp), locks it for the grinding window
``[grind_start_s, grind_end_s]`` (about 30 s; the spindle runs, and the load
cell rings, only inside it), then releases over ``release_duration_s`` back to
the starting knob position with no contact; the log runs 35 s at 1 kHz.

The locked cable: the operator sets the cable displacement. The knob position
that gives bend theta_cmd is ``delta = R_ring theta_cmd + b0`` (b0 the slack
at the start of the run, so the run starts exactly at 90 deg). The true bend
is ``theta = (delta - b(t)) / R_ring``: it sags slightly as the cable
stretches, ``b(t) = b0 + creep * int_0^t T_cable dt + walk(t)``, where
``T_cable = a1 delta + a0 + G F`` is the true (noise- and chatter-free) cable
tension.

Mismatch scenarios (:data:`MISMATCHES`, DESIGN 6 last bullet; all off by
default, any combination, ``endostate simulate --mismatch NAME[,NAME]``): a
graded stiffness profile, joint friction (a torque dead band), camera
calibration error, load-cell nonlinearity, a force that drifts on its own, the
force applied off the tip, camera latency. Each entry gives its magnitude and
its source (or "assumed").

Randomness: numpy ``Generator`` streams derived from the campaign seed with
fixed ``SeedSequence`` spawn keys (endoscope: (0,), removal truth: (1,), run
i: (2, i), the world's mismatch draws: (3,); a run's own mismatch draws: its
stream's key + (3,)), so a run's data do not depend on how many runs the
campaign has, and turning a mismatch on shifts no other draw.
The heavy per-sample work (self-consistent joints, tip pose, load-cell signal
with chatter) is one jitted JAX kernel over the samples; all runs of a
campaign have the same number of samples, so it compiles once.

Files (DESIGN 7): ``runs.csv``, ``logs/rNN.parquet`` (or ``.csv``), and
``truth/``: ``rNN.parquet`` (t_s, q1_rad..qN_rad, force_n, slack_mm,
tip_x_mm, tip_y_mm, tip_theta_deg), ``removal_params.json``,
``endoscope.json`` (the world's true scope, the mismatch scenarios that were
on and their draws) and ``runs_truth.csv`` (per run:
mass_true_mg, the true energies, band powers, P_cell and protocol draws).
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy.signal import lfilter

from endostate.errors import EndostateInputError, whole_number
from endostate.io import (LOG_CAMERA, TARGET_POSE, SensorLog, log_frame, staged_folder,
                          write_campaign_runs, write_log, write_table, write_text)
from endostate.parallel import check_threads, thread_map
from endostate.params import EndoscopeParams, Model, load_model
from endostate.physics import removal as rm
from endostate.physics.kinematics import tip_pose
from endostate.physics.mechanics import (SELF_CONSISTENT_RELAXATION, free_joints, moment_arms_mm,
                                         redistribute, relaxed_joints,
                                         self_consistency_residual)

LOG_FORMATS = ("parquet", "csv")
#: Fixed-point iterations of the world's self-consistent arms (mechanics'
#: relaxation). 30 reach machine precision over F in [0, 5] N, bends 85-150
#: deg, for the softest world scope (K 15 % low and 10 % spread); every run
#: reports its largest residual (``max_residual_rad``, tests check it).
WORLD_ITERATIONS = 30


# --- configuration -------------------------------------------------------------

class WorldConfig(NamedTuple):
    """Every range and level of the synthetic world (DESIGN 6), with its default.

    Pairs ``(lo, hi)`` are uniform ranges (log-uniform for kappa). Times are
    multiplied by ``duration_scale`` (tests use short runs: 0.1 gives 3.5 s
    logs with 3 s of grinding); rates and noise levels are not scaled.
    """

    # time base
    sample_rate_hz: float = 1000.0
    log_duration_s: float = 35.0
    duration_scale: float = 1.0
    # protocol (paper section 1.4)
    free_bend_deg: float = 90.0
    ramp_start_s: tuple = (0.5, 1.0)
    ramp_duration_s: tuple = (1.0, 2.0)
    grind_duration_s: tuple = (29.5, 30.5)
    release_duration_s: tuple = (0.5, 1.0)
    bend_deg: tuple = (95.0, 150.0)
    force_n: tuple = (0.5, 5.0)
    #: weight of the bend's quantile in the force's quantile (harder presses at
    #: larger bends): u_F = c u_bend + (1 - c) u, u ~ U(0, 1).
    force_bend_coupling: float = 0.6
    force_wander_frac: float = 0.03       # sd of the slow relative force wander
    force_wander_tau_s: float = 2.0       # its correlation time (OU process)
    max_force_n: float = 5.0              # forces are clipped to [0, max_force_n]
    spindle_rpm: float = 5000.0           # nominal (written to runs.csv)
    spindle_tolerance_frac: float = 0.01  # true rpm within +-1 % of nominal
    tool_diameter_mm: float = 3.0
    # endoscope mismatch against the model
    stiffness_joint_spread_frac: float = 0.10
    stiffness_mean_offset_frac: float = 0.15
    gain_offset_frac: float = 0.05        # a1, a0, G each off by up to this
    # cable
    creep_mm_per_n_s: tuple = (2e-4, 1e-3)
    slack_walk_mm_per_sqrt_s: float = 0.002
    initial_slack_sd_mm: float = 0.2      # b0 ~ N(0, sd^2)
    # sensors
    lvdt_sd_mm: float = 0.01
    loadcell_sd_n: float = 0.05
    chatter_fundamental_n_per_n: tuple = (0.1, 0.3)   # A_1 = c F
    #: A_h / A_1 for h = 2..H at the weakest press (share factor 1); the share
    #: factor falls linearly with force and bend (see :func:`chatter_share`).
    chatter_harmonic_share: tuple = ((0.6, 1.0), (0.1, 0.25))
    chatter_share_floor: float = 0.05
    camera_rate_hz: float = 30.0
    camera_pos_sd_mm: float = 0.5
    camera_angle_sd_deg: float = 0.5
    camera_missing_prob: float = 0.2
    camera_outlier_prob: float = 0.02     # of the fixes that are present
    camera_outlier_mm: tuple = (5.0, 20.0)
    camera_outlier_deg: tuple = (5.0, 20.0)
    # removal truth (DESIGN 6 ranges)
    kappa_mg_per_j: tuple = (0.05, 0.5)
    log_kappa_batch_sd: tuple = (0.02, 0.2)
    chatter_lambda_rest: tuple = ((0.5, 2.0), (5.0, 30.0))   # lambda_2..lambda_H
    transmission_alpha_1_w_per_deg: tuple = (0.005, 0.04)
    transmission_beta_1_deg: tuple = (85.0, 100.0)
    sigma_run: tuple = (0.05, 0.2)
    mass_before_g: tuple = (74.0, 76.0)
    scale_resolution_g: float = 1e-4
    # mismatch scenarios (DESIGN 6 last bullet): all off by default; see MISMATCHES
    #: base-to-tip joint stiffness ratio, drawn per world (1, 1) = off
    stiffness_grade_ratio: tuple = (1.0, 1.0)
    #: joint friction: torque dead band half-width (N mm) of every joint
    joint_deadband_nmm: float = 0.0
    #: camera calibration error, drawn per world: scale (sd, fraction),
    #: rotation about the base (sd, deg), offset (sd per axis, mm)
    camera_scale_sd_frac: float = 0.0
    camera_rotation_sd_deg: float = 0.0
    camera_offset_sd_mm: float = 0.0
    #: load-cell nonlinearity: largest deviation from the straight line through
    #: 0 and full scale, as a fraction of loadcell_full_scale_n (a parabola)
    loadcell_nonlinearity_frac: float = 0.0
    loadcell_full_scale_n: float = 20.0
    #: a slow wander of the contact force of its own (OU, relative sd, tau s)
    force_drift_frac: float = 0.0
    force_drift_tau_s: float = 8.0
    #: the force applied this far behind the tip along the tip tangent
    #: (|lever| drawn per world from the range, random sign; (0, 0) = off), mm
    force_lever_mm: tuple = (0.0, 0.0)
    #: camera latency: a fix shows the tip this long before its time stamp, s
    camera_latency_s: float = 0.0

    @property
    def n_samples(self) -> int:
        """Samples per run (the same for every run, so the kernel compiles once)."""
        return int(round(self.log_duration_s * self.duration_scale * self.sample_rate_hz))

    @property
    def n_harmonics(self) -> int:
        return 1 + len(self.chatter_harmonic_share)

    def check(self) -> "WorldConfig":
        """Raise EndostateInputError if the longest protocol does not fit in the log."""
        longest = (self.ramp_start_s[1] + self.ramp_duration_s[1] + self.grind_duration_s[1]
                   + self.release_duration_s[1])
        if longest >= self.log_duration_s:
            raise EndostateInputError("WorldConfig", f"the longest run protocol ({longest} s) "
                                                     f"does not fit in log_duration_s "
                                                     f"({self.log_duration_s} s)")
        if self.n_samples < 2 or self.duration_scale <= 0:
            raise EndostateInputError("WorldConfig", "duration_scale too small: fewer than "
                                                     "2 samples a run")
        return self


# --- mismatch scenarios --------------------------------------------------------

class Mismatch(NamedTuple):
    """A named mismatch scenario: the WorldConfig fields it sets, and why."""

    fields: dict
    doc: str


#: What a real scope does that the estimator's model does not (DESIGN 6, last
#: bullet). Each entry turns WorldConfig fields on at the magnitude given;
#: scenarios combine (:func:`with_mismatch`).
MISMATCHES: dict[str, Mismatch] = {
    "stiffness_profile": Mismatch(
        {"stiffness_grade_ratio": (1.5, 2.0)},
        "joint stiffness graded linearly from base to tip, base/tip ratio U(1.5, 2) per world "
        "(mean kept; on top of the +-10 % joint spread; the model's prior is i.i.d. per "
        "joint). Assumed: a tapered section or wear at the tip."),
    "joint_friction": Mismatch(
        {"joint_deadband_nmm": 10.0},
        "Coulomb friction in every joint: a joint moves only when its elastic torque "
        "exceeds a dead band of +-10 N mm (0.017 rad at 600 N mm/rad; about 4 % of the base "
        "joint's torque at 3 N), so the shape lags and keeps a memory of its path "
        "(hysteresis). Assumed."),
    "camera_calibration": Mismatch(
        {"camera_scale_sd_frac": 0.005, "camera_rotation_sd_deg": 0.3,
         "camera_offset_sd_mm": 0.3},
        "camera calibration error drawn per world: scale N(1, 0.5 %), rotation about the "
        "base N(0, 0.3 deg) (on position and angle), offset N(0, 0.3 mm) per axis. Assumed: "
        "a residual well inside the paper's camera error (under 1 mm and 1 deg)."),
    "loadcell_nonlinearity": Mismatch(
        {"loadcell_nonlinearity_frac": 0.01},
        "load cell reads y + 4 e y (FS - y) / FS^2, e = 1 % of FS = 20 N (0.2 N at mid "
        "range): a parabolic nonlinearity at the level of a low-cost cell. Assumed."),
    "force_drift": Mismatch(
        {"force_drift_frac": 0.075},
        "the contact force wanders on its own, not with the knob: a slow OU factor of sd "
        "7.5 % and time constant 8 s on top of the 3 % / 2 s wander (issue 9: +-5-10 %, "
        "slow). Assumed."),
    "force_lever": Mismatch(
        {"force_lever_mm": (1.0, 2.0)},
        "the force acts 1-2 mm (U per world, random sign) along the tip tangent from the "
        "tip, so every moment arm is off by that much (issue 9: a lever error of 1-2 mm; "
        "the tool's 3 mm diameter)."),
    "camera_latency": Mismatch(
        {"camera_latency_s": 0.033},
        "camera fixes show the tip one frame (33 ms at 30 Hz) before their time stamp: "
        "exposure and transfer delay not corrected in the log. Assumed."),
}


def with_mismatch(config: "WorldConfig", names) -> "WorldConfig":
    """config with the named scenarios on. names: iterable of MISMATCHES keys,
    or a comma-separated string; "all" turns every scenario on, "none" none."""
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    names = list(names)
    if "all" in names:
        names = list(MISMATCHES)
    fields: dict = {}
    for name in names:
        if name == "none":
            continue
        if name not in MISMATCHES:
            raise EndostateInputError("--mismatch", f"unknown scenario '{name}'; expected "
                                                    f"'all', 'none' or a comma-separated list "
                                                    f"of {', '.join(MISMATCHES)}")
        fields.update(MISMATCHES[name].fields)
    return config._replace(**fields)


def mismatch_names(config: "WorldConfig") -> tuple:
    """Names of the scenarios whose fields are off their default (neutral) value."""
    default = WorldConfig()
    return tuple(name for name, m in MISMATCHES.items()
                 if any(getattr(config, f) != getattr(default, f) for f in m.fields))


def draw_mismatch(seed: Any, n_links: int, config: "WorldConfig") -> MismatchTruth:
    """A world's mismatch from its own stream (seed: the campaign's child (3,)).

    The draws are made whatever is on (so turning one scenario on does not
    change another's draw); neutral values where a scenario is off."""
    rng = _rng(seed)
    u_ratio, u_lever, sign = rng.uniform(), rng.uniform(), rng.choice([-1.0, 1.0])
    z = rng.standard_normal(4)
    lo, hi = config.stiffness_grade_ratio
    ratio = lo + (hi - lo) * u_ratio
    g = (ratio - 1.0) / (ratio + 1.0)
    pos = (np.arange(n_links) + 0.5) / n_links
    lo, hi = config.force_lever_mm
    return MismatchTruth(
        names=mismatch_names(config),
        stiffness_profile=1.0 + g * (1.0 - 2.0 * pos),
        camera_scale=1.0 + config.camera_scale_sd_frac * float(z[0]),
        camera_rotation_deg=config.camera_rotation_sd_deg * float(z[1]),
        camera_offset_mm=config.camera_offset_sd_mm * z[2:4],
        force_lever_mm=float(sign * (lo + (hi - lo) * u_lever)) + 0.0)  # no -0.0


def _mismatch_rng(seed: Any) -> np.random.Generator:
    """A run's mismatch stream, apart from its main stream: the child
    (spawn key + (3,)) of the run's SeedSequence (an int seed s: SeedSequence(s))."""
    if isinstance(seed, np.random.Generator):
        seq = seed.bit_generator.seed_seq
    elif isinstance(seed, np.random.SeedSequence):
        seq = seed
    else:
        seq = np.random.SeedSequence(seed)
    return np.random.default_rng(np.random.SeedSequence(seq.entropy,
                                                        spawn_key=tuple(seq.spawn_key) + (3,)))


# --- truth -------------------------------------------------------------------

class RemovalTruth(NamedTuple):
    """True removal parameters of a world (DESIGN 5, ranges of DESIGN 6).

    kappa_batch_mg_per_j: (B,); chatter_lambda: (H,), lambda_1 = 1;
    transmission_alpha_w, transmission_beta_deg: (2,), alpha_2 = 0.
    """

    kappa_pop_mg_per_j: float
    log_kappa_batch_sd: float
    kappa_batch_mg_per_j: np.ndarray
    chatter_lambda: np.ndarray
    transmission_alpha_w: np.ndarray
    transmission_beta_deg: np.ndarray
    sigma_run: float

    def to_json_dict(self) -> dict:
        return {k: (np.asarray(v).tolist() if np.ndim(v) else float(v))
                for k, v in self._asdict().items()}


class World(NamedTuple):
    """A drawn world: the true endoscope, the true removal parameters, and the
    force-ratio law mu(gamma) (shared with the model: Table 3)."""

    endoscope: EndoscopeParams
    removal: RemovalTruth
    mu_amplitude: float
    mu_phase_rad: float
    mismatch: "MismatchTruth | None" = None


class MismatchTruth(NamedTuple):
    """A world's drawn mismatch (all neutral when no scenario is on).

    stiffness_profile: (N,) factor on the world's joint stiffness (base to
    tip); camera_scale (1 + error), camera_rotation_deg, camera_offset_mm (2,):
    the camera reports s R(rot) p + offset and theta + rot for a true tip pose
    (p, theta); force_lever_mm: the force acts this far behind the tip.
    """

    names: tuple
    stiffness_profile: np.ndarray
    camera_scale: float
    camera_rotation_deg: float
    camera_offset_mm: np.ndarray
    force_lever_mm: float

    def to_json_dict(self) -> dict:
        return {k: (list(v) if k == "names" else
                    np.asarray(v).tolist() if np.ndim(v) else float(v))
                for k, v in self._asdict().items()}


class RunProtocol(NamedTuple):
    """One run's drawn protocol and nuisance parameters (times in s on the sample grid)."""

    bend_deg: float               # preset bend
    force_n: float                # preset contact force
    ramp_start_s: float
    grind_start_s: float          # end of the ramp
    grind_end_s: float            # start of the release
    release_end_s: float
    spindle_rpm: float            # true rpm (runs.csv holds the nominal)
    creep_mm_per_n_s: float
    initial_slack_mm: float
    chatter_fundamental_n_per_n: float
    chatter_share: np.ndarray     # (H,) A_h/A_1 at share factor 1; [0] = 1
    chatter_phase_rad: np.ndarray  # (H,)
    run_scatter_z: float          # standard normal of the run-level removal scatter
    mass_before_true_g: float


class RunTruth(NamedTuple):
    """True per-sample states of one run. Shapes (T,), q_rad (T, N), tip (T, 3):
    x mm, y mm, theta rad. fcell_n is the noise-free load-cell reading
    (chatter included); chatter_n the chatter alone; amplitude_n (T, H) the
    chatter amplitudes A_h(t) (zero outside the grinding window)."""

    t_s: np.ndarray
    q_rad: np.ndarray
    force_n: np.ndarray
    slack_mm: np.ndarray
    delta_mm: np.ndarray
    theta_rad: np.ndarray
    tip: np.ndarray
    fcell_n: np.ndarray
    chatter_n: np.ndarray
    amplitude_n: np.ndarray
    camera_frame: np.ndarray     # (T,) bool: a camera frame falls on this sample
    camera_outlier: np.ndarray   # (T,) bool: the fix there is a gross outlier


class RunSimulation(NamedTuple):
    """One simulated run: the log the sensors give, the truth, and the removal.

    band_power_n2: (H,) true band powers, time-mean of A_h^2/2 over the window.
    Energies in J over the grinding window; masses in mg / g.
    """

    log: SensorLog
    truth: RunTruth
    protocol: RunProtocol
    band_power_n2: np.ndarray
    p_cell: float
    e_tot_j: float
    e_t_j: float
    e_s_j: float
    kappa_mg_per_j: float
    mass_true_mg: float
    mass_before_g: float
    mass_after_g: float
    max_residual_rad: float


class CampaignSummary(NamedTuple):
    """What :func:`simulate_campaign` wrote."""

    outdir: str
    runs: int
    batches: int
    seed: int
    camera: bool
    mass_true_mg_mean: float
    seconds: float


# --- drawing -------------------------------------------------------------------

def _rng(seed: Any) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def _child(seed: int, *key: int) -> np.random.SeedSequence:
    """A fixed child stream of the campaign seed (independent of call order)."""
    return np.random.SeedSequence(int(seed), spawn_key=tuple(key))


def _uniform(rng: np.random.Generator, lohi: tuple, size=None):
    lo, hi = lohi
    return rng.uniform(lo, hi, size)


def draw_removal_truth(rng: Any, n_batches: int, config: WorldConfig = WorldConfig()
                       ) -> RemovalTruth:
    """Draw the true removal parameters from the DESIGN 6 ranges.

    kappa_pop log-uniform on ``config.kappa_mg_per_j``; batch kappas
    kappa_pop exp(s z_b), z_b ~ N(0, 1), s uniform on ``log_kappa_batch_sd``;
    lambda_2.., alpha_1, beta_1, sigma_run uniform; lambda_1 = 1, alpha_2 = 0
    (beta_2 = 90 deg, immaterial).
    """
    rng = _rng(rng)
    lo, hi = config.kappa_mg_per_j
    kappa_pop = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    sd = float(_uniform(rng, config.log_kappa_batch_sd))
    kappa_batch = kappa_pop * np.exp(sd * rng.standard_normal(n_batches))
    lam = np.array([1.0] + [float(_uniform(rng, r)) for r in config.chatter_lambda_rest])
    alpha = np.array([float(_uniform(rng, config.transmission_alpha_1_w_per_deg)), 0.0])
    beta = np.array([float(_uniform(rng, config.transmission_beta_1_deg)), 90.0])
    sigma = float(_uniform(rng, config.sigma_run))
    return RemovalTruth(kappa_pop_mg_per_j=kappa_pop, log_kappa_batch_sd=sd,
                        kappa_batch_mg_per_j=kappa_batch, chatter_lambda=lam,
                        transmission_alpha_w=alpha, transmission_beta_deg=beta,
                        sigma_run=sigma)


def draw_endoscope(rng: Any, nominal: EndoscopeParams, config: WorldConfig = WorldConfig()
                   ) -> EndoscopeParams:
    """The world's true scope: the model's geometry and Psi, with stiffness
    K_i = mean(K_model) (1 + m)(1 + s_i), m ~ U(+-15 %), s_i ~ U(+-10 %), and
    a1, a0, G each times (1 + U(+-5 %))."""
    rng = _rng(rng)
    k_model = np.asarray(nominal.stiffness_nmm_per_rad, float)
    m = rng.uniform(-1, 1) * config.stiffness_mean_offset_frac
    s = rng.uniform(-1, 1, k_model.shape[0]) * config.stiffness_joint_spread_frac
    g = 1.0 + rng.uniform(-1, 1, 3) * config.gain_offset_frac
    return nominal._replace(
        stiffness_nmm_per_rad=jnp.asarray(k_model * (1 + m) * (1 + s)),
        intrinsic_slope_n_per_mm=jnp.asarray(float(nominal.intrinsic_slope_n_per_mm) * g[0]),
        intrinsic_offset_n=jnp.asarray(float(nominal.intrinsic_offset_n) * g[1]),
        force_gain=jnp.asarray(float(nominal.force_gain) * g[2]))


def draw_world(seed: int, model: Model, n_batches: int, config: WorldConfig = WorldConfig(),
               removal_truth: RemovalTruth | None = None) -> World:
    """The world of a campaign seed (endoscope stream (0,), removal stream (1,),
    mismatch stream (3,), drawn only when a mismatch scenario is on)."""
    endoscope = draw_endoscope(np.random.default_rng(_child(seed, 0)), model.endoscope, config)
    if removal_truth is None:
        removal_truth = draw_removal_truth(np.random.default_rng(_child(seed, 1)),
                                           n_batches, config)
    mismatch = None
    if mismatch_names(config):
        mismatch = draw_mismatch(np.random.default_rng(_child(seed, 3)),
                                 endoscope.n_links, config)
        endoscope = endoscope._replace(stiffness_nmm_per_rad=jnp.asarray(
            np.asarray(endoscope.stiffness_nmm_per_rad) * mismatch.stiffness_profile))
    return World(endoscope=endoscope, removal=removal_truth,
                 mu_amplitude=float(model.removal.mu_amplitude),
                 mu_phase_rad=float(model.removal.mu_phase_rad), mismatch=mismatch)


def draw_protocol(rng: Any, config: WorldConfig = WorldConfig()) -> RunProtocol:
    """Draw one run's protocol and nuisance parameters (DESIGN 6)."""
    rng = _rng(rng)
    sc, fs = config.duration_scale, config.sample_rate_hz

    def grid(x):
        return round(x * fs) / fs

    ramp_start = grid(_uniform(rng, config.ramp_start_s) * sc)
    grind_start = grid(ramp_start + _uniform(rng, config.ramp_duration_s) * sc)
    grind_end = grid(grind_start + _uniform(rng, config.grind_duration_s) * sc)
    release_end = grid(grind_end + _uniform(rng, config.release_duration_s) * sc)
    u_bend = rng.uniform()
    u_force = config.force_bend_coupling * u_bend + (1 - config.force_bend_coupling) * rng.uniform()
    lo, hi = config.bend_deg
    bend = lo + (hi - lo) * u_bend
    lo, hi = config.force_n
    force = lo + (hi - lo) * u_force
    rpm = config.spindle_rpm * (1 + rng.uniform(-1, 1) * config.spindle_tolerance_frac)
    share = np.array([1.0] + [float(_uniform(rng, r)) for r in config.chatter_harmonic_share])
    return RunProtocol(
        bend_deg=float(bend), force_n=float(force), ramp_start_s=ramp_start,
        grind_start_s=grind_start, grind_end_s=grind_end, release_end_s=release_end,
        spindle_rpm=float(rpm),
        creep_mm_per_n_s=float(_uniform(rng, config.creep_mm_per_n_s)),
        initial_slack_mm=float(rng.normal(0.0, config.initial_slack_sd_mm)),
        chatter_fundamental_n_per_n=float(_uniform(rng, config.chatter_fundamental_n_per_n)),
        chatter_share=share,
        chatter_phase_rad=rng.uniform(0, 2 * np.pi, share.shape[0]),
        run_scatter_z=float(rng.standard_normal()),
        mass_before_true_g=float(_uniform(rng, config.mass_before_g)))


# --- per-sample physics (JAX) ---------------------------------------------------

@jax.jit
def raised_cosine(t_s: Any, start_s: float, duration_s: float) -> Any:
    """0 before start, 1 after start + duration, a half cosine between."""
    u = jnp.clip((t_s - start_s) / duration_s, 0.0, 1.0)
    return 0.5 - 0.5 * jnp.cos(jnp.pi * u)


def chatter_share(force_n: Any, theta_rad: Any, max_force_n: float, free_bend_rad: float,
                  max_bend_rad: float, floor: float) -> Any:
    """Share factor of the higher harmonics, in [floor, 1]: 1 for a weak press
    at the free bend, falling linearly with force and with bend:
    clip(1 - F/(2 F_max) - (theta - theta_free)/(2 (theta_max - theta_free)), floor, 1)."""
    s = (1.0 - 0.5 * force_n / max_force_n
         - 0.5 * (theta_rad - free_bend_rad) / (max_bend_rad - free_bend_rad))
    return jnp.clip(s, floor, 1.0)


class _ChatterArgs(NamedTuple):
    spindle_hz: Any
    fundamental_n_per_n: Any
    share: Any        # (H,)
    phase_rad: Any    # (H,)
    max_force_n: Any
    free_bend_rad: Any
    max_bend_rad: Any
    floor: Any


def _lever_target(q, theta_rad, force_n, lever_mm, endoscope: EndoscopeParams):
    """Forced joints for the arms of q shortened by lever_mm (force behind the tip)."""
    n = endoscope.stiffness_nmm_per_rad.shape[-1]
    arms = moment_arms_mm(q, endoscope.link_length_mm) - lever_mm
    return theta_rad / n - redistribute(force_n * arms / endoscope.stiffness_nmm_per_rad,
                                        endoscope.psi)


def _lever_joints(theta_rad, force_n, lever_mm, endoscope: EndoscopeParams):
    """Self-consistent joints with the force lever_mm behind the tip, and the residual
    (the relaxed fixed point of mechanics.forced_joints with shifted arms)."""
    q0 = _lever_target(free_joints(theta_rad, endoscope.n_links), theta_rad, force_n,
                       lever_mm, endoscope)

    def body(_, q):
        return ((1.0 - SELF_CONSISTENT_RELAXATION) * q + SELF_CONSISTENT_RELAXATION
                * _lever_target(q, theta_rad, force_n, lever_mm, endoscope))

    q = jax.lax.fori_loop(0, WORLD_ITERATIONS, body, q0)
    return q, jnp.max(jnp.abs(q - _lever_target(q, theta_rad, force_n, lever_mm, endoscope)))


@jax.jit
def _deadband_joints(q_rad, theta_rad, width_rad):
    """Joint friction: each joint follows its equilibrium q_rad (T, N) only when
    it leaves a dead band of +-width_rad (N,) around it (a play operator), then
    the locked cable's sum(q) = theta_rad (T,) is restored by an equal shift."""
    def step(p, args):
        q, th = args
        p = jnp.clip(p, q - width_rad, q + width_rad)
        p = p - (jnp.sum(p) - th) / p.shape[0]
        return p, p

    _, out = jax.lax.scan(step, q_rad[0], (q_rad, theta_rad))
    return out


@functools.partial(jax.jit, static_argnames=("with_lever",))
def _run_kernel(t_s, delta_mm, theta_rad, force_n, in_window, chatter: _ChatterArgs,
                endoscope: EndoscopeParams, lever_mm=0.0, with_lever=False):
    """Self-consistent joints, tip pose, residual and load-cell signal, per sample."""
    if with_lever:
        q, residual = jax.vmap(lambda th, f: _lever_joints(th, f, lever_mm, endoscope))(
            theta_rad, force_n)
    else:
        # forced_joints' self-consistent iterate in its batched residual form (equal up to
        # rounding, a fifth of the cost); the residual through the chain points checks it
        q = relaxed_joints(theta_rad, force_n[:, None] / endoscope.stiffness_nmm_per_rad,
                           endoscope.link_length_mm, endoscope.psi, WORLD_ITERATIONS)
        residual = jax.vmap(lambda q, th, f: self_consistency_residual(q, th, f, endoscope))(
            q, theta_rad, force_n)
    tip = tip_pose(q, endoscope.link_length_mm)
    n_h = chatter.share.shape[0]
    h = jnp.arange(1, n_h + 1)
    s = chatter_share(force_n, theta_rad, chatter.max_force_n, chatter.free_bend_rad,
                      chatter.max_bend_rad, chatter.floor)
    rel = jnp.where(h == 1, 1.0, chatter.share[None, :] * s[:, None])          # (T, H)
    amp = in_window[:, None] * chatter.fundamental_n_per_n * force_n[:, None] * rel
    phase = 2 * jnp.pi * chatter.spindle_hz * t_s[:, None] * h[None, :] + chatter.phase_rad
    chatter_n = jnp.sum(amp * jnp.sin(phase), axis=-1)
    clean = (endoscope.intrinsic_slope_n_per_mm * delta_mm + endoscope.intrinsic_offset_n
             + endoscope.force_gain * force_n)
    return q, tip, jnp.max(residual), amp, chatter_n, clean


def _cumtrapz(t_s: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t_s))
    return out


def _ou(rng: np.random.Generator, n: int, dt_s: float, sd: float, tau_s: float) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck path (exact discretisation), shape (n,)."""
    a = np.exp(-dt_s / tau_s)
    z = rng.standard_normal(n) * sd * np.sqrt(1 - a * a)
    z[0] = rng.standard_normal() * sd
    return lfilter([1.0], [1.0, -a], z)


# --- one run -------------------------------------------------------------------

def true_energies(t_s: np.ndarray, theta_rad: np.ndarray, force_n: np.ndarray,
                  amplitude_n: np.ndarray, start_s: float, end_s: float, spindle_rpm: float,
                  tool_diameter_mm: float, world: World) -> tuple:
    """DESIGN 5 over [start_s, end_s] from a run's true angle (T,), force (T,) and
    chatter amplitudes (T, H): (E_tot J, E_t J, band powers (H,) N^2, P_cell, E_s J),
    with the world's force ratio and removal truth."""
    r = world.removal
    e_tot, e_t, band, p_cell, e_s = _energies(
        jnp.asarray(t_s), jnp.asarray(theta_rad), jnp.asarray(force_n), jnp.asarray(amplitude_n),
        start_s, end_s, spindle_rpm, tool_diameter_mm, world.mu_amplitude, world.mu_phase_rad,
        jnp.asarray(r.transmission_alpha_w), jnp.asarray(r.transmission_beta_deg),
        jnp.asarray(r.chatter_lambda))
    return float(e_tot), float(e_t), np.asarray(band), float(p_cell), float(e_s)


@jax.jit
def _energies(t_s, theta_rad, force_n, amplitude_n, start_s, end_s, spindle_rpm,
              tool_diameter_mm, mu_amplitude, mu_phase_rad, alpha_w, beta_deg, chatter_lambda):
    """:func:`true_energies` as one compiled program (arrays out)."""
    e_tot = rm.total_energy_j(t_s, theta_rad, force_n, start_s, end_s, spindle_rpm,
                              tool_diameter_mm, mu_amplitude, mu_phase_rad)
    e_t = rm.transmission_energy_j(t_s, theta_rad, start_s, end_s, alpha_w, beta_deg)
    band = rm.window_integral(t_s, 0.5 * amplitude_n.T ** 2, start_s, end_s) / (end_s - start_s)
    p_cell = rm.chatter_fraction(band, chatter_lambda)
    return e_tot, e_t, band, p_cell, rm.useful_energy_j(e_tot, e_t, p_cell)


def simulate_run(seed: Any, world: World, batch_index: int = 0,
                 config: WorldConfig = WorldConfig()) -> RunSimulation:
    """Simulate one grinding run of ``world`` (batch ``batch_index``).

    seed: int, SeedSequence or numpy Generator (all randomness of the run).
    Returns the sensor log, the per-sample truth, the protocol, the true band
    powers (time-mean of A_h^2/2 over the grinding window, N^2), P_cell, the
    true energies E_tot, E_t, E_s (J), kappa of the batch, the true removed
    mass M = kappa E_s exp(sigma_run z) (mg) and the two weighings (g, read
    to ``scale_resolution_g``).
    """
    config.check()
    rng = _rng(seed)
    endo = world.endoscope
    truth_rm = world.removal
    n_h = truth_rm.chatter_lambda.shape[0]
    if n_h != config.n_harmonics:
        raise EndostateInputError("world", f"chatter_lambda has {n_h} harmonics, the config "
                                           f"{config.n_harmonics}")
    proto = draw_protocol(rng, config)
    fs = config.sample_rate_hz
    n = config.n_samples
    t = np.arange(n) / fs
    dt = 1.0 / fs
    r_ring = float(endo.ring_radius_mm)

    # commanded bend and preset force, with the slow force wander
    up = raised_cosine(t, proto.ramp_start_s, proto.grind_start_s - proto.ramp_start_s)
    down = raised_cosine(t, proto.grind_end_s, proto.release_end_s - proto.grind_end_s)
    profile = np.asarray(up * (1.0 - down))
    theta_free = np.deg2rad(config.free_bend_deg)
    theta_cmd = theta_free + (np.deg2rad(proto.bend_deg) - theta_free) * profile
    wander = _ou(rng, n, dt, config.force_wander_frac, config.force_wander_tau_s)
    mis = world.mismatch
    if mis is not None and config.force_drift_frac > 0:
        wander = wander + _ou(_mismatch_rng(seed), n, dt, config.force_drift_frac,
                              config.force_drift_tau_s)
    force = np.clip(proto.force_n * profile * (1.0 + wander), 0.0, config.max_force_n)

    # locked cable: knob at R theta_cmd + b0; the cable creeps with its tension
    delta = r_ring * theta_cmd + proto.initial_slack_mm
    tension = np.maximum(float(endo.intrinsic_slope_n_per_mm) * delta
                         + float(endo.intrinsic_offset_n) + float(endo.force_gain) * force, 0.0)
    walk = np.concatenate([[0.0], np.cumsum(rng.standard_normal(n - 1))]) \
        * config.slack_walk_mm_per_sqrt_s * np.sqrt(dt)
    slack = proto.initial_slack_mm + proto.creep_mm_per_n_s * _cumtrapz(t, tension) + walk
    theta = (delta - slack) / r_ring

    in_window = ((t >= proto.grind_start_s) & (t <= proto.grind_end_s)).astype(float)
    chatter_args = _ChatterArgs(
        spindle_hz=proto.spindle_rpm / 60.0,
        fundamental_n_per_n=proto.chatter_fundamental_n_per_n,
        share=jnp.asarray(proto.chatter_share), phase_rad=jnp.asarray(proto.chatter_phase_rad),
        max_force_n=config.max_force_n, free_bend_rad=theta_free,
        max_bend_rad=np.deg2rad(config.bend_deg[1]), floor=config.chatter_share_floor)
    q, tip, residual, amp, chatter, fcell_true, delta_meas, fcell_meas, cam, frame, outlier = \
        _scope_and_sensors(rng, t, delta, theta, force, in_window, chatter_args, world, config)

    # removal (DESIGN 5) from the true states over the grinding window
    e_tot, e_t, band, p_cell, e_s = true_energies(t, theta, force, amp, proto.grind_start_s,
                                                  proto.grind_end_s, proto.spindle_rpm,
                                                  config.tool_diameter_mm, world)
    kappa = float(truth_rm.kappa_batch_mg_per_j[batch_index])
    mass_mg = float(rm.removed_mass_mg(kappa, e_s)) * float(np.exp(truth_rm.sigma_run
                                                                  * proto.run_scatter_z))
    res = config.scale_resolution_g
    before = _read_scale(proto.mass_before_true_g, res)
    after = _read_scale(proto.mass_before_true_g - mass_mg / 1000.0, res)

    log = SensorLog(t_s=t, delta_mm=delta_meas, fcell_n=fcell_meas, cam_x_mm=cam[:, 0],
                    cam_y_mm=cam[:, 1], cam_theta_deg=cam[:, 2])
    truth = RunTruth(t_s=t, q_rad=q, force_n=force, slack_mm=slack, delta_mm=delta,
                     theta_rad=theta, tip=tip, fcell_n=fcell_true, chatter_n=chatter,
                     amplitude_n=amp, camera_frame=frame, camera_outlier=outlier)
    return RunSimulation(log=log, truth=truth, protocol=proto, band_power_n2=band,
                         p_cell=p_cell, e_tot_j=e_tot, e_t_j=e_t, e_s_j=e_s,
                         kappa_mg_per_j=kappa, mass_true_mg=mass_mg, mass_before_g=before,
                         mass_after_g=after, max_residual_rad=float(residual))


def _scope_and_sensors(rng: np.random.Generator, t: np.ndarray, delta: np.ndarray,
                       theta: np.ndarray, force: np.ndarray, spinning: np.ndarray,
                       chatter_args: _ChatterArgs, world: World, config: WorldConfig):
    """The true scope's response and its sensors' readings, per sample: the
    joints and tip pose (with the world's force lever and joint dead band),
    the load-cell signal (chatter where ``spinning``, the cell's
    nonlinearity), then the LVDT, load cell and camera readings (in that
    order from ``rng``; the camera through the world's calibration error and
    latency). Returns (q, tip, max residual, chatter amplitudes, chatter,
    true F_cell, delta reading, F_cell reading, camera fixes, frame mask,
    outlier mask)."""
    endo, mis = world.endoscope, world.mismatch
    n = t.shape[0]
    lever = 0.0 if mis is None else mis.force_lever_mm
    q, tip, residual, amp, chatter, fcell_clean = (np.asarray(a) for a in _run_kernel(
        jnp.asarray(t), jnp.asarray(delta), jnp.asarray(theta), jnp.asarray(force),
        jnp.asarray(spinning), chatter_args, endo, lever, with_lever=lever != 0.0))
    if config.joint_deadband_nmm > 0:
        width = config.joint_deadband_nmm / np.asarray(endo.stiffness_nmm_per_rad)
        q = np.asarray(_deadband_joints(jnp.asarray(q), jnp.asarray(theta), jnp.asarray(width)))
        tip = np.asarray(tip_pose(jnp.asarray(q), endo.link_length_mm))
    fcell_true = fcell_clean + chatter
    if config.loadcell_nonlinearity_frac > 0:
        fs_n = config.loadcell_full_scale_n
        fcell_true = fcell_true + (4.0 * config.loadcell_nonlinearity_frac * fcell_true
                                   * (fs_n - fcell_true) / fs_n)
    delta_meas = delta + rng.normal(0.0, config.lvdt_sd_mm, n)
    fcell_meas = fcell_true + rng.normal(0.0, config.loadcell_sd_n, n)
    cam, frame, outlier = _camera(rng, t, tip, config, mis)
    return (q, tip, float(residual), amp, chatter, fcell_true, delta_meas, fcell_meas, cam,
            frame, outlier)


def _read_scale(mass_g: float, resolution_g: float) -> float:
    """A scale reading: the mass rounded to the resolution (decimal-clean float)."""
    steps = round(mass_g / resolution_g)
    decimals = max(0, int(-np.floor(np.log10(resolution_g))))
    return round(steps * resolution_g, decimals)


def _camera(rng: np.random.Generator, t_s: np.ndarray, tip: np.ndarray, config: WorldConfig,
            mismatch: MismatchTruth | None = None):
    """Camera fixes at ``camera_rate_hz`` (random phase), each missing with
    ``camera_missing_prob``; a present fix is a gross outlier with
    ``camera_outlier_prob``: its position off by U(camera_outlier_mm) in a
    random direction and its angle by U(camera_outlier_deg) with a random
    sign (a marker taken for another). Mismatch: the fix shows the tip
    ``camera_latency_s`` earlier, through the world's calibration error.
    Returns (T, 3) fixes (NaN where none), the frame mask and the outlier mask."""
    n = t_s.shape[0]
    fs = config.sample_rate_hz
    period = 1.0 / config.camera_rate_hz
    times = rng.uniform(0, period) + np.arange(0.0, t_s[-1] + period, period)
    idx = np.unique(np.round(times * fs).astype(int))
    idx = idx[idx < n]
    k = idx.shape[0]
    present = rng.uniform(size=k) >= config.camera_missing_prob
    outlier = present & (rng.uniform(size=k) < config.camera_outlier_prob)
    noise = np.column_stack([rng.normal(0, config.camera_pos_sd_mm, (k, 2)),
                             rng.normal(0, config.camera_angle_sd_deg, k)])
    dist = rng.uniform(*config.camera_outlier_mm, k)
    direction = rng.uniform(0, 2 * np.pi, k)
    turn = rng.uniform(*config.camera_outlier_deg, k) * rng.choice([-1.0, 1.0], k)
    gross = np.column_stack([dist * np.cos(direction), dist * np.sin(direction), turn])
    if mismatch is None:
        fix = np.column_stack([tip[idx, 0], tip[idx, 1], np.rad2deg(tip[idx, 2])]) + noise
    else:
        fix = _seen_by_camera(tip[np.maximum(idx - int(round(config.camera_latency_s * fs)), 0)],
                              mismatch) + noise
    fix = fix + np.where(outlier[:, None], gross, 0.0)
    cam = np.full((n, 3), np.nan)
    cam[idx[present]] = fix[present]
    frame = np.zeros(n, bool)
    frame[idx] = True
    out_mask = np.zeros(n, bool)
    out_mask[idx[outlier]] = True
    return cam, frame, out_mask


def _seen_by_camera(tip: np.ndarray, mismatch: MismatchTruth) -> np.ndarray:
    """Pose (K, 3) x mm, y mm, theta deg that a miscalibrated camera reports for
    true tip poses (K, 3) x mm, y mm, theta rad: s R(rot) p + offset, theta + rot."""
    a = np.deg2rad(mismatch.camera_rotation_deg)
    x, y = tip[:, 0], tip[:, 1]
    s = mismatch.camera_scale
    return np.column_stack([s * (x * np.cos(a) + y * np.sin(a)) + mismatch.camera_offset_mm[0],
                            s * (y * np.cos(a) - x * np.sin(a)) + mismatch.camera_offset_mm[1],
                            np.rad2deg(tip[:, 2] + a)])


# --- tables --------------------------------------------------------------------

def truth_frame(sim: RunSimulation) -> pd.DataFrame:
    """The DESIGN 7 per-run truth table: t_s, q1_rad..qN_rad, force_n, slack_mm,
    tip_x_mm, tip_y_mm, tip_theta_deg."""
    tr = sim.truth
    cols: dict[str, np.ndarray] = {"t_s": tr.t_s}
    cols.update({f"q{i + 1}_rad": tr.q_rad[:, i] for i in range(tr.q_rad.shape[1])})
    cols.update(force_n=tr.force_n, slack_mm=tr.slack_mm, tip_x_mm=tr.tip[:, 0],
                tip_y_mm=tr.tip[:, 1], tip_theta_deg=np.rad2deg(tr.tip[:, 2]))
    return pd.DataFrame(cols)


def _truth_row(run_id: str, batch: str, sim: RunSimulation) -> dict:
    p = sim.protocol
    row = {"run_id": run_id, "batch": batch, "mass_true_mg": sim.mass_true_mg,
           "e_tot_j": sim.e_tot_j, "e_t_j": sim.e_t_j, "e_s_j": sim.e_s_j,
           "p_cell": sim.p_cell}
    row.update({f"band_power_{h + 1}_n2": float(v) for h, v in enumerate(sim.band_power_n2)})
    row.update(kappa_mg_per_j=sim.kappa_mg_per_j, run_scatter_z=p.run_scatter_z,
               spindle_rpm_true=p.spindle_rpm, bend_preset_deg=p.bend_deg,
               force_preset_n=p.force_n, creep_mm_per_n_s=p.creep_mm_per_n_s,
               initial_slack_mm=p.initial_slack_mm,
               slack_growth_mm=float(sim.truth.slack_mm[-1] - sim.truth.slack_mm[0]),
               chatter_fundamental_n_per_n=p.chatter_fundamental_n_per_n)
    row.update({f"chatter_share_{h + 1}": float(v) for h, v in enumerate(p.chatter_share)
                if h > 0})
    row.update(camera_fixes=int(np.sum(sim.log.has_camera)),
               camera_outliers=int(np.sum(sim.truth.camera_outlier)),
               max_residual_rad=sim.max_residual_rad)
    return row


def _endoscope_json(endo: EndoscopeParams) -> dict:
    return {"link_length_mm": float(endo.link_length_mm),
            "ring_radius_mm": float(endo.ring_radius_mm),
            "stiffness_nmm_per_rad": np.asarray(endo.stiffness_nmm_per_rad).tolist(),
            "intrinsic_slope_n_per_mm": float(endo.intrinsic_slope_n_per_mm),
            "intrinsic_offset_n": float(endo.intrinsic_offset_n),
            "force_gain": float(endo.force_gain)}


def batch_assignment(n_runs: int, n_batches: int) -> np.ndarray:
    """Batch index of each run: contiguous, as even as possible (r01.. in b1, ...)."""
    return np.concatenate([np.full(len(c), b) for b, c in
                           enumerate(np.array_split(np.arange(n_runs), n_batches))])


def batch_names(n_runs: int, n_batches: int) -> list[str]:
    """The batch of each run as a campaign's runs.csv names it (b1, b2, ...; the
    runs of :func:`batch_assignment`)."""
    return [f"b{b + 1}" for b in batch_assignment(n_runs, n_batches)]


# --- campaign ------------------------------------------------------------------

def _check_outdir(outdir: Path) -> None:
    if outdir.exists() and not outdir.is_dir():
        raise EndostateInputError(outdir, "exists and is not a folder")
    if outdir.is_dir() and any(outdir.iterdir()) and not (outdir / "runs.csv").is_file():
        raise EndostateInputError(outdir, "folder is not empty and is not a campaign "
                                          "(no runs.csv); give a new or empty folder")


def simulate_campaign(outdir: str | Path, n_runs: int = 27, n_batches: int = 3, seed: int = 0,
                      model_path: str | Path | Model | None = None, camera: bool = True,
                      removal_truth: RemovalTruth | None = None,
                      config: WorldConfig = WorldConfig(), log_format: str = "parquet",
                      progress: bool = True, mismatch=(),
                      threads: int | None = None) -> CampaignSummary:
    """Simulate a campaign and write it as DESIGN 7 says (``endostate simulate``).

    outdir: a new or empty folder, or an existing campaign (one with runs.csv).
    Everything is written into a staging folder beside it, which replaces it
    only when complete (:func:`endostate.io.staged_folder`): runs.csv, logs/
    and truth/ are the new campaign's, other entries of an existing campaign
    (README, cache, ...) are kept; an interrupted run leaves the old campaign
    as it was. Any other non-empty folder is refused. model_path: model file (or a loaded
    Model; default the shipped one): the world's scope is drawn around it.
    camera=False writes logs without camera columns (no fixes at all; the rest
    of the data are the same as with the camera). removal_truth: fixed true
    removal parameters (default: drawn from the seed). mismatch: scenario names
    (MISMATCHES; "all"; a comma-separated string too), turned on in config;
    truth/endoscope.json records them and their draws. threads: runs simulated
    at once on a pool of threads of this process (default one per CPU; each
    run has its own seed, so the files are the same for any number).
    Deterministic for a seed.
    """
    start = time.perf_counter()
    config = with_mismatch(config, mismatch)
    outdir = Path(outdir)
    n_runs = whole_number(n_runs, "--runs")
    whole_number(n_batches, "--batches", 1, n_runs,
                 expected=f"a whole number from 1 to the number of runs ({n_runs})")
    if log_format not in LOG_FORMATS:
        raise EndostateInputError("log_format", f"expected one of {', '.join(LOG_FORMATS)}, "
                                                f"got '{log_format}'")
    if removal_truth is not None and len(removal_truth.kappa_batch_mg_per_j) != n_batches:
        raise EndostateInputError("removal_truth", f"has {len(removal_truth.kappa_batch_mg_per_j)}"
                                                   f" batch kappas, expected {n_batches}")
    config.check()
    n_threads = check_threads(threads, n_runs)
    _check_outdir(outdir)
    model = model_path if isinstance(model_path, Model) else load_model(model_path)
    world = draw_world(seed, model, n_batches, config, removal_truth)
    batches = batch_assignment(n_runs, n_batches)
    names = batch_names(n_runs, n_batches)
    width = max(2, len(str(n_runs)))

    # into a staging folder swapped in whole at the end: never a mix of two campaigns
    with staged_folder(outdir) as stage:
        (stage / "logs").mkdir()
        (stage / "truth").mkdir()

        def one(i: int) -> tuple[dict, dict]:
            run_id, batch = f"r{i + 1:0{width}d}", names[i]
            sim = simulate_run(np.random.default_rng(_child(seed, 2, i)), world,
                               int(batches[i]), config)
            log_rel = f"logs/{run_id}.{log_format}"
            write_log(sim.log, stage / log_rel, camera=camera)
            write_table(truth_frame(sim), stage / "truth" / f"{run_id}.{log_format}")
            return ({"run_id": run_id, "batch": batch, "log": log_rel,
                     "spindle_rpm": config.spindle_rpm,
                     "tool_diameter_mm": config.tool_diameter_mm,
                     "grind_start_s": sim.protocol.grind_start_s,
                     "grind_end_s": sim.protocol.grind_end_s,
                     "mass_before_g": sim.mass_before_g, "mass_after_g": sim.mass_after_g},
                    _truth_row(run_id, batch, sim))

        rows, truth_rows = (list(c) for c in zip(*thread_map(
            one, range(n_runs), n_threads, progress=progress, desc="simulate", unit="run")))

        rem = world.removal.to_json_dict()
        rem["kappa_batch_mg_per_j"] = {f"b{b + 1}": v for b, v in
                                       enumerate(rem["kappa_batch_mg_per_j"])}
        rem.update(mu_amplitude=world.mu_amplitude, mu_phase_rad=world.mu_phase_rad)
        write_text(json.dumps(rem, indent=2) + "\n", stage / "truth" / "removal_params.json")
        endo = _endoscope_json(world.endoscope)
        endo.update(seed=int(seed), model=model.name, model_fingerprint=model.fingerprint,
                    camera=bool(camera), config=config._asdict(),
                    mismatch=list(mismatch_names(config)),
                    mismatch_truth=None if world.mismatch is None else world.mismatch.to_json_dict())
        write_text(json.dumps(endo, indent=2) + "\n", stage / "truth" / "endoscope.json")
        write_table(pd.DataFrame(truth_rows), stage / "truth" / "runs_truth.csv")
        write_campaign_runs(pd.DataFrame(rows), stage)
    masses = np.array([r["mass_true_mg"] for r in truth_rows])
    return CampaignSummary(outdir=str(outdir), runs=int(n_runs), batches=int(n_batches),
                           seed=int(seed), camera=bool(camera),
                           mass_true_mg_mean=float(masses.mean()),
                           seconds=time.perf_counter() - start)


# --- sensor-calibration session ---------------------------------------------------
# (DESIGN 9 sensor calibration: the bench session whose logs
# endostate.estimate.sensors fits.)

#: Column of the reference tip force in a calibration-session log.
REFERENCE_COLUMN = "ref_force_n"


class CalibrationSessionConfig(NamedTuple):
    """Protocol of a simulated sensor-calibration session (times in s).

    The scope starts free at ``free_bend_deg`` (WorldConfig) and makes
    ``presses`` presses against a reference dynamometer at the tip. One press:
    the knob turns to the next bend (``bend_move_s``), rests there with no
    contact (``rest_s``: the load cell reads a1 delta + a0 alone), the force
    rises (``force_ramp_s``) to its preset, holds (``hold_s``, with the
    world's slow force wander), falls back to 0 (``force_ramp_s``) and rests
    again (``rest_s``). Bends and forces are stratified over their ranges
    (one press per stratum, strata shuffled independently), so bend and force
    are not correlated. After the last press the knob returns to the free
    bend (``bend_move_s``) and the log ends ``rest_s`` later. The default
    (12 presses) lasts 86.0 s.

    reference_sd_n: the dynamometer's noise per sample (white). Assumed: a
    Kistler 9272-class dynamometer (the paper's) resolves well below 0.01 N;
    its gain is taken as exact. spindle_runs: False (default) for a bench
    session with the spindle off (no chatter in the load cell); True runs the
    spindle during every press (chatter as in a grinding run).
    """

    presses: int = 12
    bend_deg: tuple = (95.0, 150.0)
    force_n: tuple = (0.5, 5.0)
    bend_move_s: float = 0.8
    rest_s: float = 1.2
    force_ramp_s: float = 0.6
    hold_s: float = 2.5
    reference_sd_n: float = 0.005
    spindle_runs: bool = False

    @property
    def duration_s(self) -> float:
        """Length of the session's log, s."""
        cycle = self.bend_move_s + 2 * self.rest_s + 2 * self.force_ramp_s + self.hold_s
        return self.rest_s + self.presses * cycle + self.bend_move_s + self.rest_s

    def check(self) -> "CalibrationSessionConfig":
        """Raise EndostateInputError for a session that cannot be run."""
        if isinstance(self.presses, bool) or int(self.presses) != self.presses or self.presses < 1:
            raise EndostateInputError("CalibrationSessionConfig", f"presses: expected a whole "
                                                                  f"number >= 1, got {self.presses}")
        times = (self.bend_move_s, self.rest_s, self.force_ramp_s, self.hold_s)
        if not all(np.isfinite(x) and x > 0 for x in times):
            raise EndostateInputError("CalibrationSessionConfig", "every phase duration must be "
                                                                  "positive")
        if not self.reference_sd_n >= 0:
            raise EndostateInputError("CalibrationSessionConfig", "reference_sd_n must be >= 0")
        return self


class CalibrationSession(NamedTuple):
    """A simulated calibration session: the log (the scope's sensors), the
    reference force (T,) N, the truth (RunTruth: ``tip``, ``force_n``, ...),
    the presses' bends (P,) deg and forces (P,) N, the true spindle rpm (used
    only if the spindle runs) and the largest self-consistency residual, rad.
    The true a1, a0, G are the world's (``world.endoscope``)."""

    log: SensorLog
    reference_force_n: np.ndarray
    truth: RunTruth
    press_bend_deg: np.ndarray
    press_force_n: np.ndarray
    spindle_rpm: float
    max_residual_rad: float


def _stratified(rng: np.random.Generator, lohi: tuple, n: int) -> np.ndarray:
    lo, hi = lohi
    return lo + (hi - lo) * (rng.permutation(n) + rng.uniform(size=n)) / n


def simulate_calibration_session(seed: Any, world: World,
                                 session: CalibrationSessionConfig = CalibrationSessionConfig(),
                                 config: WorldConfig = WorldConfig()) -> CalibrationSession:
    """Simulate a sensor-calibration session on ``world``'s true scope.

    The scope's sensors (LVDT, load cell: F_cell = a1 delta + a0 + G F
    (+ chatter) + noise with the world's a1, a0, G; camera) are as in
    :func:`simulate_run`, at ``config``'s sample rate and noise levels, and so
    is the world's mismatch (``world.mismatch``: force lever, joint dead band,
    load-cell nonlinearity, camera calibration and latency, force drift; the
    stiffness profile is in ``world.endoscope``); the cable creeps and walks
    as in a run; the tip force F is the press profile of ``session`` (see
    :class:`CalibrationSessionConfig`) with the world's force wander. The
    reference reads F + N(0, reference_sd_n^2), the true tip force.
    seed: int, SeedSequence or Generator.
    """
    session.check()
    rng = _rng(seed)
    endo = world.endoscope
    fs = config.sample_rate_hz
    n = int(round(session.duration_s * fs))
    t = np.arange(n) / fs
    dt = 1.0 / fs
    r_ring = float(endo.ring_radius_mm)
    p = session.presses
    bends = _stratified(rng, session.bend_deg, p)
    forces = _stratified(rng, session.force_n, p)

    # piecewise profiles: bend (deg) and force fraction, raised-cosine moves
    theta_free = np.deg2rad(config.free_bend_deg)
    bend = np.full(n, config.free_bend_deg)
    force = np.zeros(n)
    pressing = np.zeros(n)
    t0 = session.rest_s
    prev = config.free_bend_deg
    for b, f in zip(bends, forces):
        bend += (b - prev) * np.asarray(raised_cosine(t, t0, session.bend_move_s))
        prev = b
        up = t0 + session.bend_move_s + session.rest_s
        down = up + session.force_ramp_s + session.hold_s
        pulse = (np.asarray(raised_cosine(t, up, session.force_ramp_s))
                 * (1.0 - np.asarray(raised_cosine(t, down, session.force_ramp_s))))
        force += f * pulse
        pressing = np.maximum(pressing, ((t >= up) & (t <= down + session.force_ramp_s)))
        t0 = down + session.force_ramp_s + session.rest_s
    bend += (config.free_bend_deg - prev) * np.asarray(raised_cosine(t, t0, session.bend_move_s))
    theta_cmd = np.deg2rad(bend)
    wander = _ou(rng, n, dt, config.force_wander_frac, config.force_wander_tau_s)
    if world.mismatch is not None and config.force_drift_frac > 0:
        wander = wander + _ou(_mismatch_rng(seed), n, dt, config.force_drift_frac,
                              config.force_drift_tau_s)
    force = np.clip(force * (1.0 + wander), 0.0, config.max_force_n)

    initial_slack = float(rng.normal(0.0, config.initial_slack_sd_mm))
    creep = float(_uniform(rng, config.creep_mm_per_n_s))
    delta = r_ring * theta_cmd + initial_slack
    tension = np.maximum(float(endo.intrinsic_slope_n_per_mm) * delta
                         + float(endo.intrinsic_offset_n) + float(endo.force_gain) * force, 0.0)
    walk = np.concatenate([[0.0], np.cumsum(rng.standard_normal(n - 1))]) \
        * config.slack_walk_mm_per_sqrt_s * np.sqrt(dt)
    slack = initial_slack + creep * _cumtrapz(t, tension) + walk
    theta = (delta - slack) / r_ring

    rpm = config.spindle_rpm * (1 + rng.uniform(-1, 1) * config.spindle_tolerance_frac)
    share = np.array([1.0] + [float(_uniform(rng, r)) for r in config.chatter_harmonic_share])
    chatter_args = _ChatterArgs(
        spindle_hz=rpm / 60.0,
        fundamental_n_per_n=float(_uniform(rng, config.chatter_fundamental_n_per_n)),
        share=jnp.asarray(share), phase_rad=jnp.asarray(rng.uniform(0, 2 * np.pi, share.shape[0])),
        max_force_n=config.max_force_n, free_bend_rad=theta_free,
        max_bend_rad=np.deg2rad(config.bend_deg[1]), floor=config.chatter_share_floor)
    spinning = pressing if session.spindle_runs else np.zeros(n)
    q, tip, residual, amp, chatter, fcell_true, delta_meas, fcell_meas, cam, frame, outlier = \
        _scope_and_sensors(rng, t, delta, theta, force, spinning, chatter_args, world, config)
    reference = force + rng.normal(0.0, session.reference_sd_n, n)
    log = SensorLog(t_s=t, delta_mm=delta_meas, fcell_n=fcell_meas, cam_x_mm=cam[:, 0],
                    cam_y_mm=cam[:, 1], cam_theta_deg=cam[:, 2])
    truth = RunTruth(t_s=t, q_rad=q, force_n=force, slack_mm=slack, delta_mm=delta,
                     theta_rad=theta, tip=tip, fcell_n=fcell_true, chatter_n=chatter,
                     amplitude_n=amp, camera_frame=frame, camera_outlier=outlier)
    return CalibrationSession(log=log, reference_force_n=reference, truth=truth,
                              press_bend_deg=bends, press_force_n=forces,
                              spindle_rpm=float(rpm), max_residual_rad=float(residual))


class CameraTargetConfig(NamedTuple):
    """A camera check on the bench: a target (a fiducial on a jig) held at known
    poses in the scope's base frame, ``hold_s`` at each, in turn, the camera
    fixing it at its rate with its noise, dropouts and gross outliers and through
    the world's camera calibration error (``world.mismatch``). poses: (x mm,
    y mm, theta deg) each; assumed: a jig of five poses, four in the working
    volume of the session's tips (free tips at 90-150 deg lie at x 56-62 mm,
    y 10-48 mm) and one nearer the base, so that scale and offset separate
    (offset sds 0.09 / 0.06 mm with it, 0.12 / 0.07 with a fifth pose at 40 mm
    from the base; worlds 100-119). The jig's poses are taken as exact. The
    default lasts 10 s."""

    poses: tuple = ((55.0, 50.0, 90.0), (60.0, 35.0, 110.0), (62.0, 20.0, 130.0),
                    (60.0, 8.0, 150.0), (25.0, 20.0, 60.0))
    hold_s: float = 2.0

    def check(self) -> "CameraTargetConfig":
        """Raise EndostateInputError for a target check that cannot be run."""
        poses = np.asarray(self.poses, float)
        if poses.ndim != 2 or poses.shape[1] != 3 or not np.all(np.isfinite(poses)):
            raise EndostateInputError("CameraTargetConfig", "poses: expected (x mm, y mm, "
                                                            "theta deg) triples")
        if not (np.isfinite(self.hold_s) and self.hold_s > 0):
            raise EndostateInputError("CameraTargetConfig", "hold_s must be positive")
        return self


def simulate_camera_target(seed: Any, world: World,
                           target: CameraTargetConfig = CameraTargetConfig(),
                           config: WorldConfig = WorldConfig()) -> pd.DataFrame:
    """The camera's fixes of a bench target at known poses (:class:`CameraTargetConfig`;
    estimate/camera_target.py reads and fits it). Columns: t_s, cam_x_mm,
    cam_y_mm, cam_theta_deg (NaN where no fix), target_x_mm, target_y_mm,
    target_theta_deg (the pose held at that sample). The camera is the
    world's: config's rate, noise, dropouts and outliers, world.mismatch's
    calibration error and latency. seed: int, SeedSequence or Generator."""
    target.check()
    rng = _rng(seed)
    poses = np.asarray(target.poses, float)
    fs = config.sample_rate_hz
    per = int(round(target.hold_s * fs))
    held = np.repeat(poses, per, axis=0)
    t = np.arange(held.shape[0]) / fs
    truth = np.column_stack([held[:, 0], held[:, 1], np.deg2rad(held[:, 2])])
    cam, _, _ = _camera(rng, t, truth, config, world.mismatch)
    cols = {"t_s": t}
    cols.update({c: cam[:, i] for i, c in enumerate(LOG_CAMERA)})
    cols.update({c: held[:, i] for i, c in enumerate(TARGET_POSE)})
    return pd.DataFrame(cols)


class CalibrationSessionSummary(NamedTuple):
    """What :func:`simulate_calibration_sessions` wrote."""

    outdir: str
    sessions: int
    seed: int
    duration_s: float
    reference_column: str
    logs: tuple
    seconds: float
    targets: tuple = ()


def simulate_calibration_sessions(outdir: str | Path, n_sessions: int = 1, seed: int = 0,
                                  model_path: str | Path | Model | None = None,
                                  camera: bool = True,
                                  session: CalibrationSessionConfig = CalibrationSessionConfig(),
                                  config: WorldConfig = WorldConfig(),
                                  log_format: str = "parquet",
                                  mismatch=(),
                                  target: CameraTargetConfig = CameraTargetConfig()
                                  ) -> CalibrationSessionSummary:
    """Write sensor-calibration sessions of the world of ``seed``
    (``endostate simulate OUTDIR --calibration-session [--mismatch NAME]``).

    The world is the one :func:`simulate_campaign` draws for the same seed,
    model and mismatch (its scope: stream (0,); its mismatch: stream (3,)), so
    a session calibrates the scope of that campaign; session i uses stream
    (3, i). mismatch: scenario names as for :func:`simulate_campaign`. Files: ``logs/calNN.parquet`` (the
    DESIGN 7 columns and ``ref_force_n``), ``truth/calNN.parquet`` (as a
    campaign's truth), ``truth/endoscope.json`` (the true scope: a1, a0, G, K)
    and ``calibration_session.json`` (seed, model, protocol, presses); with the
    camera also ``targets/calNN.parquet``, the camera's fixes of a target of
    known pose (:func:`simulate_camera_target`, ``target``; stream (5, i)).
    outdir:
    a new or empty folder, or an earlier session folder (files replaced
    atomically).
    """
    start = time.perf_counter()
    outdir = Path(outdir)
    whole_number(n_sessions, "--runs", expected="a whole number of sessions >= 1")
    if log_format not in LOG_FORMATS:
        raise EndostateInputError("log_format", f"expected one of {', '.join(LOG_FORMATS)}, "
                                                f"got '{log_format}'")
    if outdir.exists() and not outdir.is_dir():
        raise EndostateInputError(outdir, "exists and is not a folder")
    if (outdir.is_dir() and any(outdir.iterdir())
            and not (outdir / "calibration_session.json").is_file()):
        raise EndostateInputError(outdir, "folder is not empty and is not a calibration session "
                                          "(no calibration_session.json); give a new or empty "
                                          "folder")
    session.check()
    config = with_mismatch(config, mismatch)
    config.check()
    model = model_path if isinstance(model_path, Model) else load_model(model_path)
    world = draw_world(seed, model, 1, config)
    width = max(2, len(str(n_sessions)))
    target.check()
    logs, presses, targets = [], [], []
    for i in range(int(n_sessions)):
        sim = simulate_calibration_session(np.random.default_rng(_child(seed, 3, i)), world,
                                           session, config)
        name = f"cal{i + 1:0{width}d}"
        frame = log_frame(sim.log, camera=camera)
        frame[REFERENCE_COLUMN] = sim.reference_force_n
        rel = f"logs/{name}.{log_format}"
        write_table(frame, outdir / rel)
        write_table(truth_frame(sim), outdir / "truth" / f"{name}.{log_format}")
        logs.append(rel)
        if camera:
            rel_t = f"targets/{name}.{log_format}"
            write_table(simulate_camera_target(np.random.default_rng(_child(seed, 5, i)), world,
                                               target, config), outdir / rel_t)
            targets.append(rel_t)
        presses.append({"log": rel, "bend_deg": sim.press_bend_deg.tolist(),
                        "force_n": sim.press_force_n.tolist(),
                        "spindle_rpm_true": sim.spindle_rpm,
                        "max_residual_rad": sim.max_residual_rad})
    endo = _endoscope_json(world.endoscope)
    endo.update(seed=int(seed), model=model.name, model_fingerprint=model.fingerprint,
                camera=bool(camera), config=config._asdict(),
                mismatch=list(mismatch_names(config)),
                mismatch_truth=None if world.mismatch is None else world.mismatch.to_json_dict())
    write_text(json.dumps(endo, indent=2) + "\n", outdir / "truth" / "endoscope.json")
    meta = {"seed": int(seed), "model": model.name, "model_fingerprint": model.fingerprint,
            "reference_column": REFERENCE_COLUMN,
            "reference_note": "dynamometer at the tip: white noise of reference_sd_n, gain exact "
                              "(assumed)",
            "duration_s": session.duration_s, "session": session._asdict(), "logs": logs,
            "presses": presses, "targets": targets,
            "target": {"poses": [list(p) for p in target.poses], "hold_s": target.hold_s,
                       "note": "the camera fixing a target on a jig at known poses (assumed "
                               "exact), through the scope's camera"}}
    write_text(json.dumps(meta, indent=2) + "\n", outdir / "calibration_session.json")
    return CalibrationSessionSummary(outdir=str(outdir), sessions=int(n_sessions), seed=int(seed),
                                     duration_s=float(session.duration_s),
                                     reference_column=REFERENCE_COLUMN, logs=tuple(logs),
                                     seconds=time.perf_counter() - start, targets=tuple(targets))
