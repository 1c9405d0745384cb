"""The streaming removal estimator: pure ``monitor_init`` / ``monitor_step`` (DESIGN 9).

State (:class:`MonitorState`: the carry, :class:`MonitorCarry`, of fixed shapes,
packed into three arrays, so that a compiled call takes and returns a handful
of buffers) and one step over a chunk of prepared samples (:class:`MonitorChunk`:
a fixed number of slots in one array, the samples from ``lead`` on, so one
compiled program serves every chunk). :func:`monitor_step` is
:func:`monitor_advance` (the scan) then :func:`monitor_status` (the
predictive); the live object (:class:`endostate.monitor.run.Monitor`) advances
chunk by chunk and takes the status's row once a report row, both in one
compiled call (:func:`monitor_step_row`). The slots come in blocks of ``stride`` that end at
a stride sample (sample 0 alone, then samples stride j + 1 .. stride (j + 1)):
a loop over the blocks up to the last that holds a sample (the padding after
it is not stepped), each an inner scan of the UKF steps (1) alone, carrying
the filter's own mean and covariance only (a padded slot is stepped with its
measurements masked and its result dropped by a select: padding is at most a
block a chunk, so this costs less than a conditional a slot; docs/decisions.md),
then the block's bookkeeping of 4 as vectors over
its slots, then, at its last slot, the per-stride-sample work (2, 3 and the
spectrum of 4); the posterior draws and the model are loop constants, outside
the carry. Per sample:

1. the UKF step (:func:`endostate.estimate.ukf.ukf_step` with the endoscope's
   model, the scan body of the batch filter);
2. at every ``stride``-th sample (the campaign stride of the run features,
   :data:`endostate.estimate.run.CAMPAIGN_STRIDE`), the force and tip angle
   with their sds, as the output transform gives them
   (:func:`endostate.estimate.endoscope.force_angle_moments`: the two outputs of
   :func:`~endostate.estimate.endoscope.output_moments` in closed form, without
   the chain solve); the trapezoids of the run features' integrands
   (mu F, |mu| sd_F, dmu/dgamma F, sd_theta) from the previous such sample are
   added, clipped to the grinding window [grind_start, now] exactly as
   :func:`endostate.physics.removal.window_integral` clips them (the
   surface speed v is a constant factor, applied when the status is taken,
   because it follows the located spindle fundamental);
3. the tip angle's time weights go to a fixed histogram (:data:`THETA_GRID_DEG`,
   :data:`THETA_BIN_DEG` bins, padded to :func:`hist_size`), from which the K
   time-weighted angle quantiles of the features are read
   (:func:`hist_quantiles`, a three-level search): exact to within one bin (0.002 deg) where the
   angle fills its range densely, as it does while grinding (a sample each
   10 ms); angles outside the grid fall in its edge bins;
4. the raw load cell goes to a ring buffer of one Welch segment plus one
   block; each segment completed (hop nperseg / 2 from the log's first sample, as
   :func:`endostate.physics.removal.welch_psd` frames it) gets its
   periodogram (:func:`endostate.physics.removal.segment_periodograms`) at the
   next stride sample, added
   to a running sum if it starts inside the window and holds no non-finite
   load-cell sample and no step off the nominal one by more than
   :data:`endostate.calibrate.features.UNIFORM_TOLERANCE` (the batch
   features resample such a log instead; the monitor skips and counts those
   segments).

The status after a step (:class:`MonitorStatus`) turns the sums into one run's
features (the same numbers :func:`endostate.calibrate.features.run_features`
computes for the window [grind_start, t], t the last stride sample) and
takes the removed mass through the one predictive
(:func:`endostate.calibrate.model.predict_draws`) with a fixed key, so a
posterior draw's mass rises smoothly with time: its draws that do not depend
on the features (latent errors, run scatter, the batch's kappa) are drawn
once a run (:func:`status_latents`, in :func:`init_state`), and each status
runs :func:`endostate.calibrate.model.predict_given_latents` on them (with
:func:`endostate.calibrate.model.softplus_forward` and
:func:`~endostate.calibrate.model.hinge_mean_forward`, the hinge's values
without the derivative, the angles' part computed once for all draws;
tests/test_monitor_status.py checks the masses against
:func:`predict_mass` to 1e-13 relative); the spectrum's chatter bands are
recomputed only when a segment joins (:func:`spectrum_bands`, kept in the
state); stop rule: the first status
with P(mass >= target) >= confidence (latched in the state). The status
uses :data:`STATUS_DRAWS` posterior draws (evenly thinned, :func:`thin_draws`;
all of them where there are fewer): its P(M >= target) has a Monte-Carlo sd
of sqrt(p (1 - p) / 1000), 0.0095 at p = 0.9, and its quantiles are those of
1000 draws (the 5 % quantile's rank within +-0.7 % at 1 sd); tested in
tests/test_monitor.py.

Grinding start: ``grind_start_s`` given, or detected (:data:`CONTACT_FORCE_N`,
:data:`CONTACT_STILL_MM`): the first stride sample where the filtered force is
at least 0.3 N while the smoothed LVDT has moved less than 0.01 mm over the last
50 ms (the operator locked the knob at its contact force, DESIGN 6 protocol).
"""

from __future__ import annotations

import functools
import json
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from endostate.calibrate.features import N_THETA_POINTS, UNIFORM_TOLERANCE
from endostate.calibrate.model import (ModelConfig, ModelData, PredictLatents, RemovalDraw,
                                       draw_from_posterior, hinge_mean_forward, predict_draws,
                                       predict_given_latents, predict_latents, reading_sd_mg,
                                       softplus_forward)
from endostate.calibrate.predict import read_posterior
from endostate.estimate import endoscope as E
from endostate.estimate import ukf as U
from endostate.estimate.run import CAMPAIGN_STRIDE
from endostate.physics import removal as rm

#: Contact rule: force at least this (N) ...
CONTACT_FORCE_N = 0.3
#: ... while the smoothed LVDT moved at most this (mm) ...
CONTACT_STILL_MM = 0.01
#: ... over this many stride samples (50 ms at 1 kHz, stride 10).
CONTACT_STILL_OUTPUTS = 5
#: Tip-angle histogram range (deg) and bin width (deg).
THETA_GRID_DEG = (60.0, 200.0)
THETA_BIN_DEG = 0.002
#: Slots per compiled chunk: 16 blocks of the stride (one report row at 1 kHz is 10).
CHUNK_SAMPLES = 16 * CAMPAIGN_STRIDE
#: Posterior draws the status takes through the predictive (thinned evenly, :func:`thin_draws`).
STATUS_DRAWS = 1000


@jax.tree_util.register_static
class MonitorConfig(NamedTuple):
    """Static settings (hashable): shapes and switches of the compiled program."""

    model_config: ModelConfig
    nperseg: int
    n_state: int
    stride: int = CAMPAIGN_STRIDE
    n_points: int = N_THETA_POINTS
    chunk: int = CHUNK_SAMPLES
    measurements: tuple = ()
    n_bins: int = int(round((THETA_GRID_DEG[1] - THETA_GRID_DEG[0]) / THETA_BIN_DEG))


class MonitorParams(NamedTuple):
    """Arrays of a monitored run: the endoscope model, the posterior draws (S
    leading), the run's settings (rpm, tool diameter mm, nominal step s),
    target (mg), confidence, batch index (-1: a batch the calibration never
    saw), grind start (s; NaN: detect), the predictive's key; latents: the
    predictive's feature-free draws for this run (:func:`status_latents`; None
    until :func:`init_state` draws them)."""

    endo: E.EndoscopeModelParams
    draw: RemovalDraw
    batch_index: Array
    target_mg: Array
    confidence: Array
    spindle_rpm: Array
    tool_diameter_mm: Array
    mu_amplitude: Array
    mu_phase_rad: Array
    band_halfwidth_hz: Array
    dt_s: Array
    reading_sd_mg: Array
    grind_start_s: Array
    rng_key: Array
    latents: PredictLatents | None = None


class MonitorCarry(NamedTuple):
    """Everything the monitor carries, unpacked (fixed shapes; nothing grows with the run).

    k: samples processed; mean (n,), cov (n, n), refused (2,): the UKF's;
    grind_start_s (inf until known); knob_mm: sum of delta~ steps, knob_ring
    (CONTACT_STILL_OUTPUTS,) its values at the last stride samples; out_t_s,
    out_vals (6,), out_theta_deg: the last stride sample (t, integrands, angle;
    out_t_s = -inf before the first); integrals (4,): int mu F, |mu| sd_F,
    dmu F, sd_theta dt over the window; theta_hist (:func:`hist_size`,) s, and
    theta_coarse (its blocks' sums: :func:`hist_quantiles`' middle level); fc_ring,
    t_ring (nperseg + stride,); last_bad_fc, last_bad_dt: last sample index with a
    non-finite load cell / an uneven step; psd_sum (nperseg // 2 + 1,),
    n_segments, segments_skipped; pending_seg0 (its first sample), pending_t_s,
    pending_ok, pending: a completed segment waiting for the next stride sample; bands: the
    chatter bands of the spectrum so far (:func:`spectrum_bands`, updated as a segment
    joins); health:
    OR of the samples' health bits, flagged: samples with any bit; stop_s
    (NaN until the stop rule fires). Inside the compiled programs only; what
    is carried between them is :class:`MonitorState` (packed)."""

    k: Array
    mean: Array
    cov: Array
    refused: Array
    grind_start_s: Array
    knob_mm: Array
    knob_ring: Array
    out_t_s: Array
    out_vals: Array
    out_theta_deg: Array
    integrals: Array
    theta_hist: Array
    theta_coarse: Array
    fc_ring: Array
    t_ring: Array
    last_bad_fc: Array
    last_bad_dt: Array
    psd_sum: Array
    n_segments: Array
    segments_skipped: Array
    pending_seg0: Array
    pending_t_s: Array
    pending_ok: Array
    pending: Array
    bands: rm.ChatterBands
    health: Array
    flagged: Array
    stop_s: Array


def carry_spec(cfg: "MonitorConfig") -> MonitorCarry:
    """Shapes and dtypes of the carry (jax.ShapeDtypeStruct leaves; theta_hist None)."""
    S, f, i = jax.ShapeDtypeStruct, jnp.float64, jnp.int64
    n, R, K, H = cfg.n_state, _ring(cfg), cfg.nperseg // 2 + 1, cfg.model_config.n_harmonics
    b = S((), bool)
    return MonitorCarry(
        k=S((), i), mean=S((n,), f), cov=S((n, n), f), refused=S((2,), jnp.int32),
        grind_start_s=S((), f), knob_mm=S((), f), knob_ring=S((CONTACT_STILL_OUTPUTS,), f),
        out_t_s=S((), f), out_vals=S((6,), f), out_theta_deg=S((), f), integrals=S((4,), f),
        theta_hist=None, theta_coarse=S((_hist_base(cfg.n_bins) ** 2,), f),
        fc_ring=S((R,), f), t_ring=S((R,), f), last_bad_fc=S((), i),
        last_bad_dt=S((), i), psd_sum=S((K,), f), n_segments=S((), i),
        segments_skipped=S((), i), pending_seg0=S((), i), pending_t_s=S((), f),
        pending_ok=b, pending=b,
        bands=rm.ChatterBands(S((H,), f), S((H,), f), S((H,), f), S((), f), S((), i)),
        health=S((), jnp.int32), flagged=S((), i), stop_s=S((), f))


@functools.lru_cache(maxsize=None)
def _layout(cfg: "MonitorConfig"):
    """Where each carry leaf lies in the packed state (a pure function of the
    static config): (treedef, ((float?, offset, shape, dtype), ...), float size, int size)."""
    leaves, tree = jax.tree_util.tree_flatten(carry_spec(cfg))
    out, nf, ni = [], 0, 0
    for a in leaves:
        size = int(np.prod(a.shape, dtype=np.int64))
        is_f = jnp.issubdtype(a.dtype, jnp.floating)
        out.append((is_f, nf if is_f else ni, a.shape, a.dtype))
        nf, ni = (nf + size, ni) if is_f else (nf, ni + size)
    return tree, tuple(out), nf, ni


def pack_carry(cfg: "MonitorConfig", c: MonitorCarry) -> tuple[Array, Array, Array]:
    """(floats (nf,) float64, integers (ni,) int64, theta_hist): the carry as three
    arrays (exact: bools and int32 widen to int64 and back)."""
    tree, lay, _, _ = _layout(cfg)
    leaves = tree.flatten_up_to(c._replace(theta_hist=None))
    fl = [jnp.ravel(a).astype(jnp.float64) for a, (is_f, *_) in zip(leaves, lay) if is_f]
    il = [jnp.ravel(a).astype(jnp.int64) for a, (is_f, *_) in zip(leaves, lay) if not is_f]
    return jnp.concatenate(fl), jnp.concatenate(il), c.theta_hist


def unpack_carry(cfg: "MonitorConfig", xf: Array, xi: Array, hist: Array) -> MonitorCarry:
    """The inverse of :func:`pack_carry` (traceable; on numpy arrays, numpy leaves)."""
    tree, lay, _, _ = _layout(cfg)
    leaves = []
    for is_f, off, shape, dtype in lay:
        size = int(np.prod(shape, dtype=np.int64))
        v = (xf if is_f else xi)[off:off + size]
        leaves.append(v.reshape(shape).astype(dtype))
    return jax.tree_util.tree_unflatten(tree, leaves)._replace(theta_hist=hist)


class MonitorState(NamedTuple):
    """What the monitor carries between steps: the static config, the run's
    params, and the :class:`MonitorCarry` packed into three arrays
    (:func:`pack_carry`: floats, integers, the angle histogram), so that a
    compiled step takes and returns a handful of buffers, not ~30 (each
    output buffer of a call costs a few microseconds of dispatch). The carry's
    fields read as attributes (``state.mean``, ``state.k``, ...: unpacked on
    access, host side; ``state.carry`` all of them)."""

    config: MonitorConfig
    params: MonitorParams
    floats: Array
    ints: Array
    theta_hist: Array

    @property
    def carry(self) -> MonitorCarry:
        """The carry, unpacked on the host (no compiled program; jax arrays)."""
        c = unpack_carry(self.config, np.asarray(self.floats), np.asarray(self.ints), None)
        return jax.tree_util.tree_map(jnp.asarray, c)._replace(theta_hist=self.theta_hist)


def _carry_field(name):
    return property(lambda self: getattr(self.carry, name),
                    doc=f"The carry's ``{name}`` (:class:`MonitorCarry`).")


for _name in MonitorCarry._fields:
    if _name not in MonitorState._fields:
        setattr(MonitorState, _name, _carry_field(_name))
del _name


class MonitorChunk(NamedTuple):
    """C prepared samples (:class:`endostate.monitor.prep.PreparedSamples`) as one
    array: data (C, :data:`CHUNK_COLUMNS`) float64, slots lead .. lead + n - 1
    the samples, the others padding (:func:`pad_chunk`)."""

    data: Array
    lead: Array
    n: Array


#: Columns of a chunk's data: t, dt, the StepInputs (10), the load cell (1), the camera (3),
#: the raw load cell, the health flags (exact small integers).
CHUNK_COLUMNS = 18
#: A padded slot's values.
_PAD_ROW = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, np.nan, np.nan,
                     np.nan, np.nan, 0.0, 0.0])


class _Slots(NamedTuple):
    t_s: Array
    dt_s: Array
    u: E.StepInputs
    y_loadcell: Array   # (C, 1)
    camera: Array       # (C, 3)
    fcell_raw_n: Array
    flags: Array
    valid: Array


def _slots(chunk: MonitorChunk) -> _Slots:
    d = chunk.data
    i = jnp.arange(d.shape[0])
    valid = (i >= chunk.lead) & (i < chunk.lead + chunk.n)
    return _Slots(t_s=d[:, 0], dt_s=d[:, 1], u=E.StepInputs(*(d[:, j] for j in range(2, 12))),
                  y_loadcell=d[:, 12:13], camera=d[:, 13:16], fcell_raw_n=d[:, 16],
                  flags=d[:, 17].astype(jnp.int32), valid=valid)


class MonitorStatus(NamedTuple):
    """The removal so far at t_s (the last stride sample), mg.

    started: the window is open and holds a whole spectrum segment (else the
    masses are NaN and the probabilities 0); p_reach = P(M >= target),
    p_overshoot20 = P(M > 1.2 target); stop: the stop rule has fired (at
    stop_s); features: the run's ModelData over [grind_start_s, t_s] (R = 1);
    fundamental_hz, spindle_rpm_used; row: (8,) float64, the DESIGN 9 row's
    values (t_s, mass mean, q05, q50, q95, p_reach, p_overshoot20, stop) in one
    array, so a row is one transfer from the device."""

    t_s: Array
    grind_start_s: Array
    started: Array
    mass_mean_mg: Array
    mass_q05_mg: Array
    mass_q50_mg: Array
    mass_q95_mg: Array
    p_reach: Array
    p_overshoot20: Array
    stop: Array
    stop_s: Array
    features: ModelData
    fundamental_hz: Array
    spindle_rpm_used: Array
    n_segments: Array
    row: Array | None = None


class Posterior(NamedTuple):
    """A validated posterior: draws (S leading), the model's static config, batch names."""

    draw: RemovalDraw
    config: ModelConfig
    batch_names: list


def load_posterior(path, model) -> Posterior:
    """Read and validate a posterior NetCDF (:func:`endostate.calibrate.predict.read_posterior`)."""
    idata, attrs = read_posterior(path, model.fingerprint, model.removal.n_harmonics)
    return Posterior(draw_from_posterior(idata.posterior), ModelConfig(**json.loads(attrs["config"])),
                     list(json.loads(attrs["batch_names"])))


def batch_index(posterior: Posterior, batch: str | None) -> int:
    """Index of a seen batch, or -1 (no name, or a batch the calibration never saw)."""
    if batch is None:
        return -1
    return posterior.batch_names.index(batch) if batch in posterior.batch_names else -1


def monitor_init(model, posterior: Posterior, target_mg: float, dt_s: float, *,
                 batch: str | None = None, confidence: float = 0.9,
                 grind_start_s: float | None = None, spindle_rpm: float | None = None,
                 tool_diameter_mm: float | None = None, seed: int = 0,
                 chunk: int = CHUNK_SAMPLES, status_draws: int = STATUS_DRAWS) -> MonitorState:
    """The monitor's state before the first sample of a run (host side: builds
    the static config and the parameter arrays, then :func:`init_state`).

    model: a loaded Model; posterior: :class:`Posterior`; dt_s: the log's
    nominal step (s); batch: seen (its kappa) or new/None (the population's
    spread); grind_start_s: None detects the contact (module doc); status_draws:
    the posterior draws the status uses (:func:`thin_draws`).
    """
    cfg = make_config(model, posterior.config, dt_s, chunk)
    par = make_params(model, thin_draws(posterior.draw, status_draws), batch_index=batch_index(posterior, batch),
                      target_mg=target_mg, confidence=confidence, dt_s=dt_s,
                      spindle_rpm=spindle_rpm, tool_diameter_mm=tool_diameter_mm,
                      grind_start_s=grind_start_s, seed=seed)
    return init_state(cfg, par)


def init_state(config: MonitorConfig, params: MonitorParams) -> MonitorState:
    """The state before the first sample (the filter's prior, empty sums; the
    status's latents drawn, :func:`status_latents`, where ``params`` has none).
    Pure; one compiled program."""
    latents, floats, ints, hist = _init_jit(params, config)
    return MonitorState(config=config, params=params._replace(latents=latents), floats=floats,
                        ints=ints, theta_hist=hist)


def init_carry(config: MonitorConfig, params: MonitorParams) -> MonitorCarry:
    """The carry before the first sample (params with their latents). Traceable."""
    p = params.endo
    m0, P0 = E.initial_belief(p)
    L = config.nperseg
    K = L // 2 + 1
    R = _ring(config)
    f = jnp.float64
    m0, P0 = jnp.asarray(m0, f), jnp.asarray(P0, f)
    return MonitorCarry(
        k=jnp.zeros((), jnp.int64), mean=m0,
        cov=0.5 * (P0 + P0.T), refused=jnp.zeros(2, jnp.int32),
        grind_start_s=jnp.where(jnp.isnan(params.grind_start_s), jnp.inf,
                                params.grind_start_s).astype(f),
        knob_mm=jnp.zeros((), f), knob_ring=jnp.zeros(CONTACT_STILL_OUTPUTS, f),
        out_t_s=jnp.asarray(-jnp.inf, f), out_vals=jnp.zeros(6, f),
        out_theta_deg=jnp.zeros((), f), integrals=jnp.zeros(4, f),
        theta_hist=jnp.zeros(hist_size(config.n_bins), f),
        theta_coarse=jnp.zeros(_hist_base(config.n_bins) ** 2, f), fc_ring=jnp.zeros(R, f),
        t_ring=jnp.zeros(R, f), last_bad_fc=jnp.asarray(-1, jnp.int64),
        last_bad_dt=jnp.asarray(-1, jnp.int64), psd_sum=jnp.zeros(K, f),
        n_segments=jnp.zeros((), jnp.int64), segments_skipped=jnp.zeros((), jnp.int64),
        pending_seg0=jnp.zeros((), jnp.int64), pending_t_s=jnp.zeros((), f),
        pending_ok=jnp.zeros((), bool), pending=jnp.zeros((), bool),
        bands=spectrum_bands(jnp.zeros(K, f), jnp.zeros((), jnp.int64), params, config),
        health=jnp.zeros((), jnp.int32), flagged=jnp.zeros((), jnp.int64),
        stop_s=jnp.asarray(jnp.nan, f))


def _init_impl(params: MonitorParams, config: MonitorConfig):
    if params.latents is None:
        params = params._replace(latents=status_latents(params, config.model_config))
    return (params.latents,) + pack_carry(config, init_carry(config, params))


def _bin(theta_deg: Array, n_bins: int) -> Array:
    i = jnp.floor((theta_deg - THETA_GRID_DEG[0]) / THETA_BIN_DEG).astype(jnp.int64)
    return jnp.clip(i, 0, n_bins - 1)


#: Levels of :func:`hist_quantiles`' search (blocks of blocks of bins).
HIST_LEVELS = 3


def hist_size(n_bins: int) -> int:
    """Length of the state's angle histogram: ``n_bins`` padded with empty bins to
    b^3, b = ceil(n_bins^(1/3)) (:func:`hist_quantiles` searches it in three levels)."""
    return _hist_base(n_bins) ** HIST_LEVELS


def _hist_base(n: int) -> int:
    b = max(2, int(round(n ** (1.0 / HIST_LEVELS))))
    while b ** HIST_LEVELS < n:
        b += 1
    return b


def hist_quantiles(hist: Array, n_points: int, coarse: Array | None = None) -> Array:
    """Time-weighted quantiles (deg) at (k + 0.5) / n_points from the angle histogram,
    the mass spread evenly within each bin. hist: (n_bins,) -> (n_points,).

    The bin holding each quantile is found without a cumulative sum over all
    the bins: the histogram (padded with empty bins to b^3 where it is shorter,
    :func:`hist_size`; b = 42 at 70,000 bins) is searched in :data:`HIST_LEVELS`
    levels of b blocks; at each level the cumulative sum of the b block sums
    picks the first block whose cumulative weight reaches the target, the
    weight before it carried down. coarse: the sums of the b^2 blocks of b bins
    (the middle level), as the state keeps them (added as the bins are, so a
    status reads 1764 sums and 32 x 2 rows of 42, not the 74,088 bins); None:
    summed here. The same bin and fraction as a cumulative
    sum's ``searchsorted`` up to the order of the additions (tested), except
    where a target falls, to rounding, on the edge of a run of empty bins (the
    distribution flat there): then either end of the run, both quantiles to
    rounding (on a 5 s simulated log, 3 of 53 rows had one of 32 quantiles 1-5
    bins from the former cumulative sum's; masses moved by 8e-7 relative).
    """
    n = hist.shape[0]
    b = _hist_base(n)
    h = hist if n == b ** HIST_LEVELS else jnp.pad(hist, (0, b ** HIST_LEVELS - n))
    if coarse is None:
        coarse = h.reshape(b * b, b).sum(-1)
    top = coarse.reshape(b, b).sum(-1)                   # the first level's b block sums
    target = (jnp.arange(n_points) + 0.5) / n_points * jnp.sum(top)
    earlier = jnp.asarray(np.triu(np.ones((b, b)), 1))   # [i, j]: block i before block j
    # the first level: one row of blocks, the same for every target
    excl = top @ earlier                                 # weight before each block
    j = jnp.clip(jnp.sum((excl + top)[None, :] < target[:, None], axis=1), 0, b - 1)
    before = excl[j]
    idx = j
    for level, src in ((1, coarse), (2, h)):             # the block each target is in
        sums = jax.vmap(lambda s0: lax.dynamic_slice(src, (s0,), (b,)))(idx * b)  # (n_points, b)
        excl = sums @ earlier
        j = jnp.clip(jnp.sum(excl + sums < (target - before)[:, None], axis=1), 0, b - 1)
        before = before + jnp.take_along_axis(excl, j[:, None], 1)[:, 0]
        idx = idx * b + j
    idx = jnp.minimum(idx, n - 1)
    w = hist[idx]
    frac = jnp.where(w > 0, (target - before) / jnp.where(w > 0, w, 1.0), 0.5)
    return THETA_GRID_DEG[0] + (idx + frac) * THETA_BIN_DEG


def _sort_key(x: Array) -> Array:
    """float64 -> int64 with the same order (the sign bit kept, the others flipped
    for negative numbers; its own inverse)."""
    i = lax.bitcast_convert_type(x, jnp.int64)
    return i ^ ((i >> 63) & jnp.int64(0x7FFFFFFFFFFFFFFF))


def sorted_quantiles(x: Array, qs) -> Array:
    """``jnp.quantile(x, qs)`` (linear interpolation) of a 1-d array, its sort done
    on int64 keys of the same order (XLA CPU sorts those 2.4 times faster than
    float64 with its NaN-aware comparison); NaN where x holds one."""
    srt = lax.bitcast_convert_type(_sort_key(lax.sort(_sort_key(x))), jnp.float64)
    pos = jnp.asarray(qs, jnp.float64) * (x.shape[0] - 1)
    lo = jnp.floor(pos)
    hw = pos - lo
    lo_i = jnp.clip(lo.astype(jnp.int64), 0, x.shape[0] - 1)
    hi_i = jnp.clip(jnp.ceil(pos).astype(jnp.int64), 0, x.shape[0] - 1)
    q = srt[lo_i] * (1.0 - hw) + srt[hi_i] * hw
    return jnp.where(jnp.any(jnp.isnan(x)), jnp.nan, q)


def _block(c: MonitorCarry, xb, par: MonitorParams, cfg: MonitorConfig) -> MonitorCarry:
    """One block of ``stride`` slots: the UKF steps (an inner scan carrying the
    filter's own mean and covariance only; a padded slot, valid False, keeps
    them), then the block's bookkeeping as vectors over its slots: sample
    indices, the load-cell ring, the last bad samples, a completed Welch
    segment (at most one a block: stride <= hop), health. No output transform
    here (:func:`_output`)."""
    p = par.endo
    L, hop, R = cfg.nperseg, max(cfg.nperseg // 2, 1), _ring(cfg)
    if cfg.stride > hop:
        raise ValueError("the stride must not exceed the Welch hop")
    t, dt, u, y_lc, cam, fc_raw, flags, valid = xb
    meas = cfg.measurements
    sp = E.sigma_point_params(p)

    def ukf(m, x):
        # a padded slot (ok False) is stepped too and its result dropped: a select
        # costs less than a conditional a slot, and padding is at most a block a chunk
        dt_i, u_i, y_i, cam_i, ok = x
        masks = (jnp.isfinite(y_i) & ok, jnp.isfinite(cam_i) & ok)
        new, out = U.ukf_step(m, (dt_i, u_i, (y_i, cam_i), masks), E.PROCESS, meas, p, sp)
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, m)
        return new, jnp.where(ok, out[4].astype(jnp.int32), 0)

    (mean, cov, refused), h = lax.scan(ukf, (c.mean, c.cov, c.refused),
                                       (dt, E.scan_inputs(u), y_lc, cam, valid))
    vi = valid.astype(jnp.int64)
    kk = c.k + jnp.cumsum(vi) - vi                  # each slot's sample index
    health = jnp.where(valid, h | flags, 0)
    pos = jnp.where(valid, kk % R, R)               # a padded slot writes nothing
    fc_ring = c.fc_ring.at[pos].set(fc_raw, mode="drop")
    t_ring = c.t_ring.at[pos].set(t, mode="drop")
    # the last bad sample up to each slot
    bad_fc = jnp.maximum(c.last_bad_fc,
                         lax.cummax(jnp.where(valid & ~jnp.isfinite(fc_raw), kk, -1)))
    uneven = valid & (kk > 0) & (jnp.abs(dt / par.dt_s - 1.0) > UNIFORM_TOLERANCE)
    bad_dt = jnp.maximum(c.last_bad_dt, lax.cummax(jnp.where(uneven, kk, -1)))
    # a Welch segment completes at its last sample (hop nperseg / 2 from the first)
    seg0 = kk - L + 1
    complete = valid & (seg0 >= 0) & (seg0 % hop == 0)
    ok = (bad_fc < seg0) & (bad_dt <= seg0)
    done = jnp.any(complete)
    j = jnp.argmax(complete)
    knob = c.knob_mm
    for i in range(cfg.stride):                     # in slot order, as the sum of the steps
        knob = knob + jnp.where(valid[i], u.knob_step_mm[i], 0.0)
    return c._replace(
        k=c.k + jnp.sum(vi), mean=mean, cov=cov, refused=refused, knob_mm=knob,
        fc_ring=fc_ring, t_ring=t_ring, last_bad_fc=bad_fc[-1], last_bad_dt=bad_dt[-1],
        pending_seg0=jnp.where(done, seg0[j], c.pending_seg0),
        pending_t_s=jnp.where(done, t_ring[seg0[j] % R], c.pending_t_s),
        pending_ok=jnp.where(done, ok[j], c.pending_ok), pending=c.pending | done,
        health=c.health | lax.reduce(health, jnp.int32(0), lax.bitwise_or, (0,)),
        flagged=c.flagged + jnp.sum(health != 0))


def spectrum_bands(psd_sum: Array, n_segments: Array, par: MonitorParams,
                   cfg: MonitorConfig) -> rm.ChatterBands:
    """The chatter bands (:func:`endostate.physics.removal.bands_from_psd`) of the
    mean of ``n_segments`` periodograms summing to ``psd_sum`` (zeros where none)."""
    L = cfg.nperseg
    freq = jnp.arange(L // 2 + 1) * (1.0 / par.dt_s) / L
    psd = psd_sum / jnp.maximum(n_segments, 1)
    return rm.bands_from_psd(freq, psd, n_segments, par.spindle_rpm, par.band_halfwidth_hz,
                             cfg.model_config.n_harmonics)


def _output(s: MonitorCarry, x, par: MonitorParams, cfg: MonitorConfig):
    """The per-stride-sample work (the last slot of a block, just stepped): the
    force's and the angle's moments, the contact rule, the features' trapezoids,
    the angle's histogram weights, a completed segment's periodogram joining the
    spectrum (and the spectrum's bands then recomputed)."""
    p = par.endo
    L, R = cfg.nperseg, _ring(cfg)
    t, u = x[0], x[2]
    k = s.k - 1                      # the stride sample's index
    knob = s.knob_mm
    # the two outputs the features take, as output_moments gives them (no chain solve)
    force, var_f, th_deg, var_th = E.force_angle_moments(s.mean, s.cov, u.smooth_delta_mm, p,
                                                         u.smooth_var_frac)
    sd_f = jnp.sqrt(jnp.maximum(var_f, 0.0))
    sd_th = jnp.sqrt(jnp.maximum(var_th, 0.0))
    # contact rule (module doc)
    still = jnp.abs(knob - s.knob_ring[0]) <= CONTACT_STILL_MM
    full = k >= cfg.stride * CONTACT_STILL_OUTPUTS
    start = jnp.where(jnp.isinf(s.grind_start_s) & (force >= CONTACT_FORCE_N) & still & full,
                      t, s.grind_start_s)
    ring = jnp.concatenate([s.knob_ring[1:], knob[None]])
    # integrands of the run features (v applied at the status)
    gamma = rm.grinding_angle_rad(jnp.deg2rad(th_deg))
    mu = rm.force_ratio(gamma, par.mu_amplitude, par.mu_phase_rad)
    dmu = -par.mu_amplitude * jnp.sin(gamma - par.mu_phase_rad)
    v1 = jnp.stack([mu * force, jnp.abs(mu) * sd_f, dmu * force, sd_th, th_deg, force])
    t0, v0 = s.out_t_s, s.out_vals
    has = jnp.isfinite(t0)
    t0c = jnp.where(has, t0, t)
    lo, hi, v_lo, v_hi = rm.clipped_segment(t0c, t, v0, v1, start, t)
    area = jnp.where(has, 0.5 * (hi - lo) * (v_lo + v_hi), 0.0)
    seg_dt = t - t0c
    safe = jnp.where(seg_dt > 0, seg_dt, 1.0)
    r_lo, r_hi = (lo - t0c) / safe, (hi - t0c) / safe
    half = jnp.where(has, 0.5 * (hi - lo), 0.0)
    w0 = half * ((1.0 - r_lo) + (1.0 - r_hi))
    w1 = half * (r_lo + r_hi)
    bins = jnp.stack([_bin(s.out_theta_deg, cfg.n_bins), _bin(th_deg, cfg.n_bins)])
    # a completed segment joins the spectrum if it starts inside the window (its
    # periodogram computed here, once a segment: the ring holds nperseg + stride samples)
    use = s.pending & s.pending_ok & (s.pending_t_s >= start)
    skip = s.pending & ~s.pending_ok & (s.pending_t_s >= start)
    n_seg = s.n_segments + use

    def join(a):
        frame = s.fc_ring[(s.pending_seg0 + jnp.arange(L)) % R]
        psd = a[0] + rm.segment_periodograms(frame, 1.0 / par.dt_s)
        return psd, spectrum_bands(psd, n_seg, par, cfg)

    psd_sum, bands = lax.cond(use, join, lambda a: a, (s.psd_sum, s.bands))
    s = s._replace(
        grind_start_s=start, knob_ring=ring, out_t_s=t, out_vals=v1, out_theta_deg=th_deg,
        integrals=s.integrals + area[:4], psd_sum=psd_sum, bands=bands, n_segments=n_seg,
        segments_skipped=s.segments_skipped + skip, pending=jnp.zeros((), bool))
    return s, (bins, jnp.stack([w0, w1]))


def _ring(cfg: MonitorConfig) -> int:
    """Length of the load-cell ring: a segment plus the block it may complete in."""
    return cfg.nperseg + cfg.stride


def _no_output(s):
    return s, (jnp.zeros(2, jnp.int64), jnp.zeros(2))


def _advance_carry(params: MonitorParams, cfg: MonitorConfig, s: MonitorCarry,
                   chunk: MonitorChunk) -> MonitorCarry:
    n = cfg.stride
    xs = tuple(_slots(chunk))
    blocks = jax.tree_util.tree_map(lambda a: a.reshape((-1, n) + a.shape[1:]), xs)
    nb = chunk.data.shape[0] // n
    # the blocks up to the last that holds a sample (the padding after it costs nothing)
    used = jnp.where(chunk.n > 0, (chunk.lead + chunk.n + n - 1) // n, 0)

    def block(b, carry):
        c, bins, weights = carry
        xb = jax.tree_util.tree_map(lambda a: lax.dynamic_index_in_dim(a, b, keepdims=False),
                                    blocks)
        c = _block(c, xb, params, cfg)
        last = jax.tree_util.tree_map(lambda a: a[-1], xb)
        c, (bi, wi) = lax.cond(last[-1], lambda c: _output(c, last, params, cfg), _no_output, c)
        return c, bins.at[b].set(bi), weights.at[b].set(wi)

    # the histogram and its block sums stay out of the loop's carry (the weights are
    # added after)
    hist, coarse = s.theta_hist, s.theta_coarse
    init = (s._replace(theta_hist=jnp.zeros(0), theta_coarse=jnp.zeros(0)),
            jnp.zeros((nb, 2), jnp.int64), jnp.zeros((nb, 2)))
    s, bins, weights = lax.fori_loop(0, used, block, init)
    bins, weights = bins.reshape(-1), weights.reshape(-1)
    b = _hist_base(cfg.n_bins)
    return s._replace(theta_hist=hist.at[bins].add(weights),
                      theta_coarse=coarse.at[bins // b].add(weights))


def _step_packed(params: MonitorParams, cfg: MonitorConfig, floats: Array, ints: Array,
                 hist: Array, data: Array, meta: Array):
    """Unpack, advance over the chunk (data; meta: lead, n), take the status's row
    if meta[2] (the stop rule applied), pack: (floats, ints, hist, row (8,); NaN
    without a row). (The chunk's counts and the switch in one array: one
    host-to-device transfer instead of three.)"""
    chunk = MonitorChunk(data, meta[0], meta[1])
    want_row = meta[2] != 0
    c = _advance_carry(params, cfg, unpack_carry(cfg, floats, ints, hist), chunk)

    def row(c):
        st = _status(c, params, cfg)
        return st.row, st.stop_s

    r, stop_s = lax.cond(want_row, row, lambda c: (jnp.full(8, jnp.nan), c.stop_s), c)
    return pack_carry(cfg, c._replace(stop_s=stop_s)) + (r,)


_step = jax.jit(_step_packed, static_argnums=1)
# the same program, the state's buffers given to the result (no copy of the
# 74,088-bin histogram a chunk): for a caller that drops the old state.
_step_donated = jax.jit(_step_packed, static_argnums=1, donate_argnums=(2, 3, 4))


def _run_step(state: MonitorState, chunk: MonitorChunk, want_row: bool, donate: bool):
    fn = _step_donated if donate else _step
    meta = np.array([chunk.lead, chunk.n, want_row], np.int64)
    floats, ints, hist, row = fn(state.params, state.config, state.floats, state.ints,
                                 state.theta_hist, chunk.data, meta)
    return state._replace(floats=floats, ints=ints, theta_hist=hist), row


def monitor_advance(state: MonitorState, chunk: MonitorChunk, *,
                    donate: bool = False) -> MonitorState:
    """Advance the monitor over one chunk (:func:`pad_chunk`: whole blocks of
    ``stride`` slots, a block's last slot its stride sample); no status.

    Padded slots leave the state as it is, so the result depends on the
    samples only, not on how they were chunked; the blocks after the last one
    holding a sample are not stepped at all. Jitted (the posterior draws and
    the model are loop constants, outside the loop's carry). donate: the old
    state's arrays become the new state's, and the old state must not be used
    again (the live :class:`endostate.monitor.run.Monitor` does this: no copy
    of the 74,088-bin histogram a chunk); the same numbers.
    """
    return _run_step(state, chunk, False, donate)[0]


def monitor_step_row(state: MonitorState, chunk: MonitorChunk, *,
                     donate: bool = False) -> tuple[MonitorState, Array]:
    """:func:`monitor_advance` then the status's ``row`` (:class:`MonitorStatus`),
    the stop rule applied, in one compiled call (what the live Monitor runs once
    a report row; the full status: :func:`monitor_status`)."""
    return _run_step(state, chunk, True, donate)


def status_latents(params: MonitorParams, model_config: ModelConfig) -> PredictLatents:
    """The predictive's draws that do not depend on the features, for this run
    (:func:`endostate.calibrate.model.predict_latents` with the status's key, the
    run's batch, one new batch): those :func:`predict_mass` takes with that key, drawn
    once a run (:func:`init_state`) instead of at every status."""
    return predict_latents(params.rng_key, params.draw, params.batch_index[None], model_config,
                           new_batch_ids=jnp.zeros(1, jnp.int64))


_init_jit = jax.jit(_init_impl, static_argnums=1)


def _status(c: MonitorCarry, par: MonitorParams, cfg: MonitorConfig) -> MonitorStatus:
    mc = cfg.model_config
    b = c.out_t_s
    start = c.grind_start_s
    n_seg = c.n_segments
    started = jnp.isfinite(start) & jnp.isfinite(b) & (b > start) & (n_seg >= 1)
    duration = jnp.where(started, b - start, 1.0)
    bands = c.bands
    rpm_used = jnp.where(bands.band_powers_n2[0] > 0, 60.0 * bands.fundamental_hz,
                         par.spindle_rpm)
    v = rm.surface_speed_m_per_s(rpm_used, par.tool_diameter_mm)
    ints = c.integrals
    data = ModelData(
        batch_index=par.batch_index[None], duration_s=duration[None],
        e_tot_j=(ints[0] * v)[None], e_tot_force_sd_j=(ints[1] * v)[None],
        e_tot_dtheta_j_per_deg=(ints[2] * v * jnp.pi / 180.0)[None],
        theta_sd_deg=(ints[3] / duration)[None],
        theta_deg=hist_quantiles(c.theta_hist, cfg.n_points, c.theta_coarse)[None],
        band_powers_n2=bands.band_powers_n2[None], band_powers_se_n2=bands.band_powers_se_n2[None],
        mass_obs_mg=jnp.full(1, jnp.nan), reading_sd_mg=par.reading_sd_mg)
    # the one predictive, its feature-free draws taken once a run (status_latents)
    latents = status_latents(par, mc) if par.latents is None else par.latents
    mass = predict_given_latents(par.draw, data, mc, latents,
                                 softplus=softplus_forward,
                                 hinge_mean=hinge_mean_forward).mass_mg[:, 0]
    nan = jnp.asarray(jnp.nan)
    q = sorted_quantiles(mass, (0.05, 0.5, 0.95))
    p_reach = jnp.where(started, jnp.mean((mass >= par.target_mg).astype(jnp.float64)), 0.0)
    p_over = jnp.where(started, jnp.mean((mass > 1.2 * par.target_mg).astype(jnp.float64)),
                       0.0)
    fire = jnp.isnan(c.stop_s) & (p_reach >= par.confidence)
    stop_s = jnp.where(fire, b, c.stop_s)
    mean = jnp.where(started, jnp.mean(mass), nan)
    q05, q50, q95 = (jnp.where(started, q[i], nan) for i in range(3))
    stop = ~jnp.isnan(stop_s)
    return MonitorStatus(
        t_s=b, grind_start_s=start, started=started, mass_mean_mg=mean, mass_q05_mg=q05,
        mass_q50_mg=q50, mass_q95_mg=q95, p_reach=p_reach, p_overshoot20=p_over,
        stop=stop, stop_s=stop_s, features=data,
        fundamental_hz=bands.fundamental_hz, spindle_rpm_used=rpm_used, n_segments=n_seg,
        row=jnp.stack([b, mean, q05, q50, q95, p_reach, p_over, stop.astype(jnp.float64)]))


def _status_packed(params: MonitorParams, cfg: MonitorConfig, floats: Array, ints: Array,
                   hist: Array):
    c = unpack_carry(cfg, floats, ints, hist)
    st = _status(c, params, cfg)
    return pack_carry(cfg, c._replace(stop_s=st.stop_s))[0], st


_status_jit = jax.jit(_status_packed, static_argnums=1)


def monitor_status(state: MonitorState) -> tuple[MonitorState, MonitorStatus]:
    """The status now (module doc) and the state with the stop rule applied
    (the first status with P(M >= target) >= confidence latches stop_s). Jitted;
    of the state only its floats are new."""
    floats, status = _status_jit(state.params, state.config, state.floats, state.ints,
                                 state.theta_hist)
    return state._replace(floats=floats), status


def predict_mass(rng_key: Array, draw: RemovalDraw, data: ModelData, config: ModelConfig):
    """The one predictive (:func:`endostate.calibrate.model.predict_draws`) for
    the runs in ``data``, every unseen-batch run of one new batch: the only
    place the monitor and the planner call it. Returns its MassDraws (S, R)."""
    return predict_draws(rng_key, draw, data, config,
                         new_batch_ids=jnp.zeros(data.e_tot_j.shape[0], jnp.int64))


def predict_mass_draws(rng_key: Array, draw: RemovalDraw, data: ModelData,
                       config: ModelConfig) -> Array:
    """Removed-mass draws through :func:`predict_mass`: (S,) for one run, else (S, R)."""
    out = predict_mass(rng_key, draw, data, config)
    return out.mass_mg[:, 0] if data.e_tot_j.shape[0] == 1 else out.mass_mg


def monitor_step(state: MonitorState, chunk: MonitorChunk) -> tuple[MonitorState, MonitorStatus]:
    """Advance the monitor over one chunk and take its status:
    :func:`monitor_advance` then :func:`monitor_status` (both jitted)."""
    return monitor_status(monitor_advance(state, chunk))


def thin_draws(draw: RemovalDraw, n: int) -> RemovalDraw:
    """n of the S posterior draws, evenly spaced along the (chain-major) sample
    axis, index floor(i S / n) (all S when S <= n): deterministic."""
    s = int(draw.sigma_run.shape[0])
    if s <= n:
        return draw
    idx = np.floor(np.arange(n) * s / n).astype(np.int64)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[idx]), draw)


def make_params(model, draw: RemovalDraw, *, batch_index: int, target_mg: float,
                confidence: float, dt_s: float, spindle_rpm: float | None = None,
                tool_diameter_mm: float | None = None, grind_start_s: float | None = None,
                seed: int = 0) -> MonitorParams:
    """MonitorParams from a loaded Model and posterior draws (host side)."""
    r = model.removal
    rpm = float(r.spindle_rpm) if spindle_rpm is None else float(spindle_rpm)
    endo = E.model_params(model, rpm)._replace(plausibility=None)
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return MonitorParams(
        endo=endo, draw=draw, batch_index=jnp.asarray(batch_index, jnp.int64),
        target_mg=f(target_mg), confidence=f(confidence), spindle_rpm=f(rpm),
        tool_diameter_mm=f(r.tool_diameter_mm if tool_diameter_mm is None else tool_diameter_mm),
        mu_amplitude=f(r.mu_amplitude), mu_phase_rad=f(r.mu_phase_rad),
        band_halfwidth_hz=f(r.band_halfwidth_hz), dt_s=f(dt_s),
        reading_sd_mg=f(reading_sd_mg(float(r.scale_resolution_g))),
        grind_start_s=f(math.nan if grind_start_s is None else grind_start_s),
        rng_key=jax.random.PRNGKey(seed))


def make_config(model, model_config: ModelConfig, dt_s: float,
                chunk: int = CHUNK_SAMPLES) -> MonitorConfig:
    """MonitorConfig for a model, a posterior's ModelConfig and a nominal step (s)."""
    p = E.model_params(model)
    nperseg = rm.welch_nperseg(1.0 / dt_s)
    if CAMPAIGN_STRIDE > nperseg // 2:
        raise ValueError("the stride must not exceed the Welch hop")
    if chunk % CAMPAIGN_STRIDE:
        raise ValueError(f"a chunk holds whole blocks of {CAMPAIGN_STRIDE} slots, got {chunk}")
    ss = E.state_space(p)
    return MonitorConfig(model_config=model_config, nperseg=nperseg,
                         n_state=int(ss.init_mean.shape[0]), chunk=chunk,
                         measurements=tuple(ss.measurements))


def block_lead(k: int, stride: int = CAMPAIGN_STRIDE) -> int:
    """Padded slots before sample k in its block (a block ends at a stride sample:
    sample 0 alone, then k = stride j + 1 .. stride (j + 1))."""
    return (k + stride - 1) % stride


def pad_chunk(samples, size: int, lead: int = 0) -> MonitorChunk:
    """A MonitorChunk of ``size`` slots: ``lead`` padded slots, up to ``size -
    lead`` PreparedSamples, padding after them (host side)."""
    n = samples.n
    if lead + n > size:
        raise ValueError(f"{n} samples after {lead} padded slots do not fit a chunk of {size}")
    data = np.empty((size, CHUNK_COLUMNS))
    data[:lead] = _PAD_ROW
    data[lead + n:] = _PAD_ROW
    body = data[lead:lead + n]
    for j, a in enumerate((samples.t_s, samples.dt_s, samples.delta_mm, samples.knob_step_mm,
                           samples.win_delta_mm, samples.win_lag_mm, samples.win_inv_neff,
                           samples.win_coverage, samples.knob_rate_mm_per_s,
                           samples.smooth_delta_mm, samples.smooth_var_frac,
                           samples.knob_step_var_frac, samples.y_loadcell)):
        body[:, j] = a
    body[:, 13:16] = samples.camera
    body[:, 16] = samples.fcell_raw_n
    body[:, 17] = samples.flags
    return MonitorChunk(data=data, lead=np.int64(lead), n=np.int64(n))
