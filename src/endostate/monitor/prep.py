"""Streaming log preparation: :func:`endostate.estimate.endoscope.prepare_inputs`
sample by sample, with a bounded buffer (host side, numpy).

A sample's filter inputs need a little of the future: the smoothed LVDT delta~
is a local quadratic fit over +-m samples (m = KNOB_WINDOW_PERIODS spindle
periods, 24 samples at 1 kHz and 5,000 rpm), a load-cell window's values are
written at its last sample (known once the next sample arrives), and a bridged
(implausible) LVDT sample needs the next valid one. So :class:`StreamPrep`
holds back the newest m + 1 samples (plus any run of implausible LVDT samples)
and emits the others, each with exactly the inputs ``prepare_inputs`` gives
it on the whole log; :meth:`StreamPrep.finish` emits the rest with the
log-end rules (the last samples' delta~ from the fit over the last 2m + 1
samples, the last window closed at the last sample).

Departures from the batch preparation (each a consequence of not having the
whole log; tests/test_monitor.py measures the first):

* the nominal step d (half-widths of the load-cell windows, the gap flag, m)
  is the median of the first :data:`NOMINAL_STEPS` steps, not of the whole
  log: on a log sampled on a grid (t = k / f_s) the two differ in the last
  bits only (relative 1e-16), which moves the state by far less than 1e-9;
* the whole-log checks that need the full log (a channel with more than
  ``max_refused_share`` of its samples refused; every LVDT sample outside its
  travel) are not made; a step above ``max_sample_interval_s`` stops the stream
  as it does the batch.

Memory: the buffer holds at most m + 2 samples beyond a run of implausible
LVDT samples (capped at :data:`MAX_BRIDGE_SAMPLES`), and the open load-cell
windows (at most two); nothing grows with the log's length.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.signal import savgol_coeffs

from endostate.errors import EndostateInputError
from endostate.estimate import endoscope as E

#: Steps whose median is the nominal step d.
NOMINAL_STEPS = 32
#: Most consecutive implausible LVDT samples bridged while streaming.
MAX_BRIDGE_SAMPLES = 5000


class PreparedSamples(NamedTuple):
    """Filter inputs of consecutive samples (numpy, leading axis T).

    t_s, dt_s, delta_mm, knob_step_mm, win_delta_mm, win_lag_mm, win_inv_neff,
    win_coverage, knob_rate_mm_per_s, smooth_delta_mm, smooth_var_frac,
    knob_step_var_frac: (T,) (the StepInputs' fields); y_loadcell: (T,) N (NaN: no update); camera: (T, 3)
    (NaN: missing); fcell_raw_n: (T,) the raw load cell (for the spectrum, as
    the run features take it); flags: (T,) int32 (endoscope HEALTH_* bits).
    """

    t_s: np.ndarray
    dt_s: np.ndarray
    delta_mm: np.ndarray
    knob_step_mm: np.ndarray
    win_delta_mm: np.ndarray
    win_lag_mm: np.ndarray
    win_inv_neff: np.ndarray
    win_coverage: np.ndarray
    knob_rate_mm_per_s: np.ndarray
    smooth_delta_mm: np.ndarray
    smooth_var_frac: np.ndarray
    knob_step_var_frac: np.ndarray
    y_loadcell: np.ndarray
    camera: np.ndarray
    fcell_raw_n: np.ndarray
    flags: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])


def empty_samples() -> PreparedSamples:
    z = np.zeros(0)
    return PreparedSamples(z, z, z, z, z, z, z, z, z, z, z, z, z, np.zeros((0, 3)), z,
                           np.zeros(0, np.int32))


def concat_samples(parts: list[PreparedSamples]) -> PreparedSamples:
    parts = [p for p in parts if p.n]
    if not parts:
        return empty_samples()
    return PreparedSamples(*(np.concatenate(a) for a in zip(*parts)))


def slice_samples(p: PreparedSamples, lo: int, hi: int) -> PreparedSamples:
    return PreparedSamples(*(a[lo:hi] for a in p))


class StreamPrep:
    """Incremental :func:`~endostate.estimate.endoscope.prepare_inputs` (module doc).

    push(t, delta, fcell, cam) appends raw samples (arrays (T,), cam (T, 3))
    and returns the samples now final (:class:`PreparedSamples`); finish()
    returns the rest. Raises EndostateInputError for a log the filter cannot
    take (time not increasing, non-finite time or delta, a step above
    max_sample_interval_s, a spindle period shorter than two samples).
    """

    def __init__(self, params: E.EndoscopeModelParams, where: str = "log"):
        self.params = params
        self.where = where
        self.win = float(params.window_s)
        self.d: float | None = None
        self.m: int | None = None
        # raw buffer (global index of its first sample: self.base)
        self.base = 0
        self.t = np.zeros(0)
        self.delta = np.zeros(0)      # raw
        self.fcell = np.zeros(0)
        self.cam = np.zeros((0, 3))
        self.n_in = 0                 # samples received
        self.n_out = 0                # samples emitted
        self.origin: float | None = None
        # the open load-cell windows (numbers, sorted), their sums of (w, w^2, w F_cell,
        # w delta, w delta~) and last sample with weight (-1: none); the closed ones
        # not yet written (in window order): last sample and sums
        self.open_ids = np.zeros(0, np.int64)
        self.open_sums = np.zeros((0, 5))
        self.open_end = np.zeros(0, np.int64)
        self.closed_end = np.zeros(0, np.int64)
        self.closed_sums = np.zeros((0, 5))
        self.placed = 0               # samples whose window weights are accumulated
        self.low_touch: int | None = None   # lowest window of the last placed sample
        self._coeffs: np.ndarray | None = None
        self._var_table: tuple | None = None   # delta~'s noise shares (set with m)
        self.last_t: float | None = None
        e = params.endoscope
        self._gains = (float(e.intrinsic_slope_n_per_mm), float(e.intrinsic_offset_n),
                       float(e.force_gain))
        self._q = float(params.filter.loadcell_quadratic_per_n)
        p = params.plausibility
        if p is not None:   # the camera's plausible box (x, y, theta)
            self._cam_lo = np.array([p.camera_x_min_mm, p.camera_y_min_mm, p.camera_theta_min_deg])
            self._cam_hi = np.array([p.camera_x_max_mm, p.camera_y_max_mm, p.camera_theta_max_deg])

    # --- input --------------------------------------------------------------

    def push(self, t_s, delta_mm, fcell_n, cam) -> PreparedSamples:
        t = np.asarray(t_s, float).reshape(-1)
        d = np.asarray(delta_mm, float).reshape(-1)
        fc = np.asarray(fcell_n, float).reshape(-1)
        cm = np.asarray(cam, float).reshape(-1, 3)
        if not (t.shape == d.shape == fc.shape and cm.shape[0] == t.shape[0]):
            raise EndostateInputError(self.where, "a chunk's columns differ in length")
        if t.size == 0:
            return empty_samples()
        row0 = self.n_in
        if not np.all(np.isfinite(t)):
            i = int(np.flatnonzero(~np.isfinite(t))[0])
            raise EndostateInputError(self.where, f"row {row0 + i + 1}, column 't_s': expected "
                                                  "a finite time")
        prev = np.concatenate([[self.last_t if self.last_t is not None else -np.inf], t])
        steps = np.diff(prev)
        if np.any(steps <= 0):
            i = int(np.flatnonzero(steps <= 0)[0])
            raise EndostateInputError(self.where, f"row {row0 + i + 1}, column 't_s': time must "
                                                  f"increase, got {prev[i + 1]:.6g} s after "
                                                  f"{prev[i]:.6g} s")
        p = self.params.plausibility
        if p is not None:
            # steps of this chunk's samples (the log's first sample has none)
            first = 1 if self.last_t is None else 0
            big = np.flatnonzero(steps[first:] > p.max_sample_interval_s)
            if big.size:
                i = int(big[0]) + first
                raise EndostateInputError(
                    self.where, f"row {row0 + i + 1}, column 't_s': step of {steps[i]:.6g} s "
                                f"after {prev[i]:.6g} s, above max_sample_interval_s "
                                f"{p.max_sample_interval_s:g} s (a log is one run)")
        self.t = np.concatenate([self.t, t])
        self.delta = np.concatenate([self.delta, d])
        self.fcell = np.concatenate([self.fcell, fc])
        self.cam = np.concatenate([self.cam, cm])
        self.n_in += t.size
        self.last_t = float(t[-1])
        if self.d is None:
            if self.n_in < NOMINAL_STEPS + 1:
                return empty_samples()
            self._set_nominal_step(self.t[: NOMINAL_STEPS + 1])
        return self._emit(final=False)

    def _set_nominal_step(self, t: np.ndarray) -> None:
        """The nominal step d (s, the median step of ``t``), the knob window m and
        the windows' origin; one line if a spindle period is under two samples."""
        self.d = float(np.median(np.diff(t)))
        if self.win < 2.0 * self.d:
            raise EndostateInputError(
                self.where, f"spindle period {self.win * 1e3:.3g} ms is shorter than two "
                            f"samples ({self.d * 1e3:.3g} ms): cannot average a period")
        self.m = E.knob_half_window(self.win, self.d)
        self._var_table = E.smoothed_delta_var_table(self.m)
        self._step_var_frac = E.knob_step_var_frac(self.m)
        self.origin = float(self.t[0] - 0.5 * self.d)

    def finish(self) -> PreparedSamples:
        """Emit every held sample with the log-end rules (needs >= 2 samples)."""
        if self.n_in < 2 and self.n_out == 0:
            raise EndostateInputError(self.where, f"expected at least 2 samples, got "
                                                  f"{self.n_in}")
        if self.d is None:
            self._set_nominal_step(self.t)
        return self._emit(final=True)

    # --- screening (endoscope._screen, per sample) ---------------------------

    def _bad_delta(self) -> np.ndarray:
        p = self.params.plausibility
        d = self.delta
        with np.errstate(invalid="ignore"):
            return ~np.isfinite(d) if p is None else ~((d >= p.lvdt_min_mm) & (d <= p.lvdt_max_mm))

    def _screened_delta(self, final: bool) -> tuple[np.ndarray, np.ndarray, int]:
        """(delta bridged, bad mask, count of buffer samples whose delta is known)."""
        d = self.delta
        bad = self._bad_delta()
        known = d.shape[0]
        if bad.any():
            good = ~bad
            if not final:
                # a trailing run of bad samples waits for the next valid one
                last_good = np.flatnonzero(good)
                known = int(last_good[-1]) + 1 if last_good.size else 0
                if d.shape[0] - known > MAX_BRIDGE_SAMPLES:
                    raise EndostateInputError(
                        self.where, f"row {self.base + known + 1}: more than "
                                    f"{MAX_BRIDGE_SAMPLES} consecutive LVDT samples outside its "
                                    "travel")
            if good.any():
                d = d.copy()
                d[bad] = np.interp(self.t[bad], self.t[good], d[good])
            elif final:
                raise EndostateInputError(self.where, "column 'delta_mm': every sample outside "
                                                      "the LVDT travel")
            else:
                known = 0
        return d, bad, known

    # --- emission ------------------------------------------------------------

    def _smoothed(self, d: np.ndarray, final: bool) -> np.ndarray:
        """delta~ of the buffer. Away from the log's ends only the interior values
        are used: they are savgol_filter's own convolution (mode "interp" convolves
        with mode "constant", then refits the edges), computed here for the interior
        only (the first and last m values NaN: never read); at the log's start and
        end, smoothed_delta_mm itself."""
        m = self.m
        if final or self.base == 0 or d.shape[0] < 2 * m + 1:
            return E.smoothed_delta_mm(d, m)
        if self._coeffs is None:
            self._coeffs = savgol_coeffs(2 * m + 1, 2)   # symmetric: convolution = correlation
        sd = np.full(d.shape[0], np.nan)
        sd[m:d.shape[0] - m] = np.convolve(d, self._coeffs, mode="valid")
        return sd

    def _emit(self, final: bool) -> PreparedSamples:
        m = self.m
        d_br, bad_d, known = self._screened_delta(final)
        g_known = self.base + known            # global: delta known below this
        if final:
            upto = self.n_in
        else:
            # sample k needs delta~ (samples to k + m, or to 2m at the log start)
            # and the next sample's window weights (k + 1 < g_known)
            upto = max(0, g_known - m - 1)
            if g_known < 2 * m + 1:
                upto = 0
        if upto <= self.n_out:
            return empty_samples()
        # delta~ over the buffer (interior values as on the whole log)
        sd = self._smoothed(d_br if final else d_br[:known], final)
        lo, hi = self.n_out - self.base, upto - self.base
        # window weights for samples up to upto (and the one after, if any): buffer
        # samples placed .. stop - 1, all at or after lo
        stop = min(upto + (0 if final else 1), self.base + sd.shape[0])
        if not final:
            stop = min(stop, self.n_in - 1)
        stop = max(stop, self.placed)
        # the load cell screened once, over lo .. max(hi, stop)
        top = max(hi, stop - self.base)
        fc, refused = self._fcell_screened(lo, top, d_br, bad_d)
        self._place(d_br, sd, fc[self.placed - self.base - lo:stop - self.base - lo],
                    self.placed, stop, final)
        out = self._inputs(d_br, sd, bad_d, lo, hi, refused[:hi - lo], final)
        self.n_out = upto
        self._trim(bad_d)
        return out

    def _fcell_screened(self, lo: int, hi: int, d_br, bad_d) -> tuple[np.ndarray, np.ndarray]:
        """(F_cell as the filter takes it, refused as implausible) of buffer samples lo..hi-1."""
        fc = self.fcell[lo:hi]
        lin = E.linearized_fcell(fc, self._q)
        p = self.params.plausibility
        if p is None:
            refused = np.zeros(fc.shape, bool)
        else:
            refused = E.implausible_fcell(fc, lin, d_br[lo:hi], self._gains, self._q, p)
        return np.where(refused | bad_d[lo:hi], np.nan, lin), refused

    def _place(self, d_br, sd, fc, start: int, stop: int, final: bool) -> None:
        """Accumulate the window weights of samples start..stop-1 (global; fc their
        load cell as screened), then close the windows below the last placed
        sample's lowest one (all of them at the log's end)."""
        if stop > start:
            win, d = self.win, self.d
            gi = np.arange(start, stop)
            i = gi - self.base
            t = self.t
            prev = np.where(gi == 0, d, np.minimum(t[i] - t[np.maximum(i - 1, 0)], d))
            last = gi + 1 >= self.n_in
            nxt = np.where(last, d, np.minimum(t[np.minimum(i + 1, t.shape[0] - 1)] - t[i], d))
            a, b = t[i] - 0.5 * prev, t[i] + 0.5 * nxt
            ja, jb, wa, wb = E.window_split(a, b, self.origin, win, d)
            finite = np.isfinite(fc)
            fa, fb = np.where(finite, wa, 0.0), np.where(finite, wb, 0.0)
            # (w, w^2, w F, w delta, w delta~) of each sample's a and b parts
            z = np.empty((i.shape[0], 5))
            z[:, 0] = 1.0
            z[:, 2], z[:, 3], z[:, 4] = np.where(finite, fc, 0.0), d_br[i], sd[i]
            z[:, 1] = fa
            va = z * fa[:, None]
            z[:, 1] = fb
            vb = z * fb[:, None]
            # the open windows and those these samples touch, as rows: every window
            # number from the lowest to the highest, or, across a time gap, only
            # those touched (at most 2 (stop - start) + 2 rows, whatever the span)
            k, n = self.open_ids.shape[0], gi.shape[0]
            j0, j1 = int(ja.min()), int(jb.max())
            if k:
                j0, j1 = min(j0, int(self.open_ids[0])), max(j1, int(self.open_ids[-1]))
            if j1 - j0 < 2 * (n + k):
                ids = np.arange(j0, j1 + 1)
                ro, ra, rb = self.open_ids - j0, ja - j0, jb - j0
            else:
                ids, inv = np.unique(np.concatenate([self.open_ids, ja, jb]),
                                     return_inverse=True)
                ro, ra, rb = inv[:k], inv[k:k + n], inv[k + n:]
            sums = np.zeros((ids.shape[0], 5))
            end = np.full(ids.shape[0], -1, np.int64)
            sums[ro] = self.open_sums
            end[ro] = self.open_end
            np.add.at(sums, ra, va)
            np.add.at(sums, rb, vb)
            np.maximum.at(end, ra[wa > 0], gi[wa > 0])
            np.maximum.at(end, rb[wb > 0], gi[wb > 0])
            self.open_ids, self.open_sums, self.open_end = ids, sums, end
            self.low_touch = int(ja[-1]) if wa[-1] > 0 else int(jb[-1])
            self.placed = stop
        if self.low_touch is None:
            return
        # windows below the last placed sample's lowest one are complete; one that
        # holds only sliver weights (end -1) is none of the batch's
        if final and self.placed >= self.n_in:
            n_done = self.open_ids.shape[0]
        else:
            n_done = int(np.searchsorted(self.open_ids, self.low_touch))
        if n_done:
            keep = self.open_end[:n_done] >= 0
            self.closed_end = np.concatenate([self.closed_end, self.open_end[:n_done][keep]])
            self.closed_sums = np.concatenate([self.closed_sums, self.open_sums[:n_done][keep]])
            self.open_ids = self.open_ids[n_done:]
            self.open_sums = self.open_sums[n_done:]
            self.open_end = self.open_end[n_done:]

    def _inputs(self, d_br, sd, bad_d, lo, hi, refused, final: bool) -> PreparedSamples:
        """The prepared buffer samples lo..hi-1; refused: their load-cell samples
        refused as implausible; final: the log's end is known. Writes the closed
        windows that end among them."""
        n = hi - lo
        p = self.params.plausibility
        t = self.t[lo:hi]
        # steps to the previous sample (0 at the log's first sample)
        if lo > 0:
            dt = t - self.t[lo - 1:hi - 1]
            knob = sd[lo:hi] - sd[lo - 1:hi - 1]
        else:       # the buffer's first sample has no previous one in it: the log's first
            dt = np.concatenate([[0.0], t[1:] - t[:-1]])
            knob = np.concatenate([[0.0], sd[lo + 1:hi] - sd[lo:hi - 1]])
        delta = d_br[lo:hi].copy()
        fraw = self.fcell[lo:hi].copy()
        gap = dt > E.GAP_FACTOR * self.d
        if lo == 0:
            gap[0] = False
        flags = (np.where(np.isfinite(fraw), 0, E.HEALTH_FCELL_MISSING)
                 | np.where(bad_d[lo:hi], E.HEALTH_LVDT_BRIDGED, 0)
                 | np.where(refused, E.HEALTH_FCELL_REFUSED, 0)
                 | np.where(gap, E.HEALTH_TIME_GAP, 0)).astype(np.int32)
        cam = self.cam[lo:hi].copy()
        if p is not None:
            # (comparisons with NaN raise no floating-point warning)
            bad_cam = np.any(np.isfinite(cam) & ((cam < self._cam_lo) | (cam > self._cam_hi)),
                             axis=1)
            cam[bad_cam | bad_d[lo:hi]] = np.nan
            flags[bad_cam] |= E.HEALTH_CAMERA_REFUSED
        y = np.full(n, np.nan)
        win_delta = delta.copy()
        win_lag = np.zeros(n)
        inv_neff = np.ones(n)
        cov = np.ones(n)
        # the closed windows whose last sample is here, in window order (where two
        # end at one sample the later window's values stand, as in the batch)
        g0 = self.base + lo
        here = (self.closed_end >= g0) & (self.closed_end < g0 + n)
        if here.any():
            r = self.closed_end[here] - g0
            sw, sw2, swf, swd, sws = self.closed_sums[here].T
            used = sw > 0
            ru, su = r[used], sw[used]
            y[ru] = swf[used] / su
            win_delta[ru] = swd[used] / su
            win_lag[ru] = sd[lo + ru] - sws[used] / su
            inv_neff[ru] = sw2[used] / su ** 2
            c = np.minimum(su / self.win, 1.0)
            cov[ru] = c
            flags[ru[c < 1.0 - 1e-6]] |= E.HEALTH_PARTIAL_WINDOW
            flags[r[~used]] |= E.HEALTH_EMPTY_WINDOW
            self.closed_end = self.closed_end[~here]
            self.closed_sums = self.closed_sums[~here]
        return PreparedSamples(t_s=t.copy(), dt_s=dt, delta_mm=delta, knob_step_mm=knob,
                               win_delta_mm=win_delta, win_lag_mm=win_lag, win_inv_neff=inv_neff,
                               win_coverage=cov, knob_rate_mm_per_s=E.knob_rate_mm_per_s(knob, dt),
                               smooth_delta_mm=sd[lo:hi].copy(),
                               smooth_var_frac=E.smoothed_delta_var_frac(
                                   np.arange(g0, g0 + n), self.n_in if final else None, self.m,
                                   self._var_table),
                               knob_step_var_frac=np.full(n, self._step_var_frac),
                               y_loadcell=y, camera=cam, fcell_raw_n=fraw,
                               flags=flags)

    def _trim(self, bad: np.ndarray) -> None:
        """Drop buffer samples no longer needed (keep 2m + 2 before the first unemitted);
        bad: the buffer's LVDT samples outside its travel (:meth:`_bad_delta`)."""
        keep_from = max(0, self.n_out - 2 * self.m - 2)
        # never drop the last valid LVDT sample before a bridged run
        cut = keep_from - self.base
        if cut <= 0:
            return
        good = np.flatnonzero(~bad)
        before = good[good < cut]
        cut = min(cut, int(before[-1])) if before.size else 0
        if cut <= 0:
            return
        self.t = self.t[cut:]
        self.delta = self.delta[cut:]
        self.fcell = self.fcell[cut:]
        self.cam = self.cam[cut:]
        self.base += cut
