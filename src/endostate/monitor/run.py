"""The live monitor for Python users and ``endostate monitor`` (DESIGN 9).

:class:`Monitor` is the thin object over the kernel (:mod:`.kernel`): push raw
samples in chunks of any size, get status rows on a fixed report grid
(every :data:`REPORT_PERIOD_S` from the log's first sample). The samples are
prepared as they come (:class:`.prep.StreamPrep`, which holds back about 25 ms)
and stepped in compiled chunks of whole blocks (a block ends at a stride
sample, where the output transform runs); once a row, the blocks up to the
report time and the status's row (the predictive) in one compiled call
(:func:`.kernel.monitor_step_row`; blocks stepped between rows:
:func:`.kernel.monitor_advance`). A status reads the stride samples only, so
every row is the same whatever the chunking.

:func:`monitor_log` is the command: replay a finished log, or follow a CSV
being appended (``follow=True``), writing the DESIGN 9 rows to a CSV as they
come (flushed after each; the file is complete on every exit: stop, end of
log, idle timeout, Ctrl-C or bad input).

Bad input while streaming (each one line on stderr, the state and the rows
written so far kept): a CSV row with text in a number column or the wrong
number of fields is skipped; a row whose time does not increase is skipped;
a truncated last line (no newline at the end when the stream ends) is
ignored; NaN / empty values are missing data for the filter (a NaN LVDT
sample is bridged like one outside its travel); a step above the model's
max_sample_interval_s stops the stream.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple, TextIO

import jax
import numpy as np

from endostate.errors import EndostateInputError
from endostate.estimate import endoscope as E
from endostate.io import LOG_CAMERA, LOG_REQUIRED, check_output_file, read_log
from endostate.monitor import kernel as K
from endostate.monitor.prep import StreamPrep, concat_samples, empty_samples, slice_samples
from endostate.params import Model, load_model

#: Rows every this many seconds of log time.
REPORT_PERIOD_S = 0.1
#: Columns of the monitor output (DESIGN 9).
MONITOR_COLUMNS = ("t_s", "mass_mean_mg", "mass_q05_mg", "mass_q50_mg", "mass_q95_mg",
                   "p_reach", "p_overshoot20", "stop")
#: --follow: stop after this long without new data (s).
IDLE_TIMEOUT_S = 10.0
#: --follow: poll interval (s).
POLL_S = 0.05
#: Longest CSV line read (bytes); a longer one is skipped.
MAX_LINE_BYTES = 1 << 16
Posterior = K.Posterior
load_posterior = K.load_posterior


def status_row(st) -> dict:
    """A DESIGN 9 row (floats) from a status (its ``row``: one transfer) or a row array (8,)."""
    if isinstance(st, K.MonitorStatus):
        g = (np.asarray(st.row) if st.row is not None else
             np.asarray(jax.device_get((st.t_s, st.mass_mean_mg, st.mass_q05_mg,
                                        st.mass_q50_mg, st.mass_q95_mg, st.p_reach,
                                        st.p_overshoot20, st.stop)), float))
    else:
        g = np.asarray(st)
    row = dict(zip(MONITOR_COLUMNS, g.tolist()))
    row["stop"] = int(row["stop"])
    return row


class Monitor:
    """Streaming removal monitor of one run (module doc).

    model: a loaded Model; posterior: a :class:`Posterior` (or a path);
    target_mg > 0; batch: a batch name (seen: its kappa; unknown or None: a
    new batch); confidence in (0, 1); grind_start_s: the window's start (None:
    the contact rule of :mod:`.kernel`); spindle_rpm, tool_diameter_mm:
    default the model's; status_draws: posterior draws a status takes
    (:func:`.kernel.thin_draws`). ``push`` returns the new rows (dicts of
    :data:`MONITOR_COLUMNS`); nothing is kept: rows are returned, and the
    full status of the last row is taken again on request (``last_status``).
    """

    def __init__(self, model: Model, posterior, target_mg: float, batch: str | None = None,
                 confidence: float = 0.9, grind_start_s: float | None = None,
                 spindle_rpm: float | None = None, tool_diameter_mm: float | None = None,
                 seed: int = 0, where: str = "log", chunk: int = K.CHUNK_SAMPLES,
                 report_period_s: float = REPORT_PERIOD_S, status_draws: int = K.STATUS_DRAWS):
        for name, v, ok in (("--target-mg", target_mg, lambda x: x > 0),
                            ("--confidence", confidence, lambda x: 0 < x < 1)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and ok(v)):
                raise EndostateInputError(name, f"expected {'a mass > 0 mg' if 'mg' in name else 'a probability in (0, 1)'}, got {v!r}")
        if not isinstance(posterior, Posterior):
            posterior = load_posterior(posterior, model)
        self.model = model
        self.posterior = posterior
        self.batch = batch
        self.settings = dict(target_mg=float(target_mg), confidence=float(confidence),
                             spindle_rpm=spindle_rpm, tool_diameter_mm=tool_diameter_mm,
                             grind_start_s=grind_start_s, seed=seed, status_draws=status_draws)
        rpm = float(model.removal.spindle_rpm) if spindle_rpm is None else float(spindle_rpm)
        self.prep = StreamPrep(E.model_params(model, rpm), where)
        self.where = where
        self.chunk = int(chunk)
        self.period = float(report_period_s)
        self.state: K.MonitorState | None = None
        self.pending = empty_samples()
        self.next_report: float | None = None
        self._stop_s = math.nan
        self._row_at = -1         # samples stepped at the last row
        self.rows_out = 0
        self.samples_in = 0
        self.stepped = 0          # samples through the kernel

    # the state is built once the nominal step is known (StreamPrep, 33 samples)
    def _ensure_state(self) -> None:
        if self.state is None and self.prep.d is not None:
            self.state = K.monitor_init(self.model, self.posterior, dt_s=self.prep.d,
                                        batch=self.batch, chunk=self.chunk, **self.settings)

    def _step(self, samples, row: bool = False) -> dict | None:
        """Samples through the kernel, in chunks of whole blocks (:func:`.kernel.pad_chunk`),
        the last chunk's call also taking the status's row if ``row`` (one compiled
        call, :func:`.kernel.monitor_step_row`); returns that row."""
        lo = 0
        while True:
            lead = K.block_lead(self.stepped)
            hi = min(samples.n, lo + self.chunk - lead)
            chunk = K.pad_chunk(slice_samples(samples, lo, hi), self.chunk, lead)
            self.stepped += hi - lo
            # the old state is dropped: its buffers become the new one's
            if hi < samples.n or not row:
                self.state = K.monitor_advance(self.state, chunk, donate=True)
            else:
                self.state, r = K.monitor_step_row(self.state, chunk, donate=True)
                self._row_at = self.stepped
                out = status_row(np.asarray(r))
                if out["stop"] and math.isnan(self._stop_s):
                    self._stop_s = out["t_s"]
                return out
            lo = hi
            if lo >= samples.n:
                return None

    def _whole(self, n: int) -> int:
        """How many of the first n held samples fill whole blocks (end at a stride sample)."""
        last = self.stepped + n - 1
        g = last - last % self.state.config.stride
        return max(0, g - self.stepped + 1)

    def _advance(self, final: bool) -> list[dict]:
        rows = []
        p = self.pending
        if p.n and self.next_report is None:
            self.t_first, self.report_j = float(p.t_s[0]), 1
            self.next_report = self.t_first + self.period
        while p.n:
            # samples up to the report time; a row once a later sample shows they are all in
            cut = int(np.searchsorted(p.t_s, self.next_report, side="right"))
            if cut < p.n:
                # the status reads the stride samples only: step the whole blocks up
                # to the report time, hold the rest of the last one
                whole = self._whole(cut)
                if whole or self.stepped:
                    r = self._step(slice_samples(p, 0, whole), row=True)
                    p = slice_samples(p, whole, p.n)
                    rows.append(r)
                self.report_j += 1
                self.next_report = self.t_first + self.report_j * self.period
                continue
            if final:
                rows.append(self._step(p, row=True))
                p = empty_samples()
                break
            # hold them, but step whole blocks once a chunk is held (memory stays bounded;
            # what is stepped when does not change any status)
            whole = self._whole(p.n) if p.n >= self.chunk else 0
            if whole:
                self._step(slice_samples(p, 0, whole))
                p = slice_samples(p, whole, p.n)
            break
        self.pending = p
        self.rows_out += len(rows)
        return rows

    def push(self, t_s, delta_mm, fcell_n, cam=None) -> list[dict]:
        """Append raw samples (arrays (T,), cam (T, 3) or None); return the new rows.

        Raises EndostateInputError (state unchanged) for a chunk whose time does
        not increase or is not finite, or a step above max_sample_interval_s.
        """
        t = np.asarray(t_s, float).reshape(-1)
        cam = np.full((t.shape[0], 3), np.nan) if cam is None else cam
        new = self.prep.push(t, delta_mm, fcell_n, cam)
        self.samples_in += t.shape[0]
        self._ensure_state()
        self.pending = concat_samples([self.pending, new])
        return self._advance(final=False) if self.state is not None else []

    def finish(self) -> list[dict]:
        """Process every held sample (log-end rules); return the last rows."""
        new = self.prep.finish()
        self._ensure_state()
        self.pending = concat_samples([self.pending, new])
        return self._advance(final=True)

    @property
    def stop_s(self) -> float:
        """The stop time (s; NaN until the stop rule fires): the first row with stop 1."""
        return self._stop_s

    @property
    def last_status(self) -> K.MonitorStatus | None:
        """The full status (:class:`.kernel.MonitorStatus`) of the last row, computed
        again from the state (:func:`.kernel.monitor_status`; the same numbers: the
        row's call took it from this state); None before a row or once samples were
        stepped after it."""
        if self.state is None or self._row_at != self.stepped:
            return None
        return K.monitor_status(self.state)[1]


# --- the command ----------------------------------------------------------------

class _CsvTail:
    """Reads complete lines of a CSV log as they are appended (module doc)."""

    def __init__(self, path: Path, report: Callable[[str], None]):
        self.path = path
        self.fh = open(path, "rb")
        self.buf = b""
        self.header: list[str] | None = None
        self.cols: dict[str, int] = {}
        self.row = 1            # file rows (1 = header)
        self.last_t = -math.inf
        self.report = report
        self.skipped = 0

    def read(self) -> np.ndarray | None:
        """New complete rows as (T, 6) floats (t, delta, fcell, cam x, y, theta), or None."""
        data = self.fh.read(1 << 20)
        if not data:
            return None
        self.buf += data
        lines = self.buf.split(b"\n")
        self.buf = lines.pop()
        if len(self.buf) > MAX_LINE_BYTES:    # a line that never ends: not a log row
            self.row += 1
            self._skip(f"a line over {MAX_LINE_BYTES} bytes without a newline")
            self.buf = b""
        out = []
        for raw in lines:
            text = raw.decode("utf-8", "replace").strip("\r")
            if self.header is None:
                self._parse_header(text)
                continue
            self.row += 1
            if not text.strip():
                continue
            vals = self._parse(text)
            if vals is not None:
                out.append(vals)
        return np.asarray(out, float).reshape(-1, 6)

    def _parse_header(self, text: str) -> None:
        names = [c.strip() for c in text.split(",")]
        missing = [c for c in LOG_REQUIRED if c not in names]
        if missing:
            raise EndostateInputError(self.path, f"row 1: missing column(s) "
                                                 f"{', '.join(missing)} (expected a sensor log "
                                                 "header with t_s, delta_mm, fcell_n)")
        self.header = names
        self.cols = {c: names.index(c) for c in LOG_REQUIRED + LOG_CAMERA if c in names}

    def _parse(self, text: str):
        fields = text.split(",")
        if len(fields) != len(self.header):
            return self._skip(f"{len(fields)} fields, expected {len(self.header)}")
        vals = []
        for c in LOG_REQUIRED + LOG_CAMERA:
            if c not in self.cols:
                vals.append(math.nan)
                continue
            f = fields[self.cols[c]].strip()
            if f == "" or f.lower() == "nan":
                vals.append(math.nan)
                continue
            try:
                vals.append(float(f))
            except ValueError:
                return self._skip(f"column '{c}': expected a number, got '{f[:20]}'")
        t = vals[0]
        if not math.isfinite(t):
            return self._skip("column 't_s': expected a finite time")
        if t <= self.last_t:
            return self._skip(f"column 't_s': time must increase, got {t:.6g} s after "
                              f"{self.last_t:.6g} s")
        self.last_t = t
        return vals

    def _skip(self, why: str):
        self.skipped += 1
        self.report(f"{self.path}: row {self.row}, {why}: row skipped")
        return None

    def close(self) -> None:
        if self.buf.strip():
            self.report(f"{self.path}: row {self.row + 1}: incomplete last line (no newline) "
                        "ignored")
        self.fh.close()


class MonitorResult(NamedTuple):
    """What :func:`monitor_log` did: rows written, the stop time (NaN: none),
    the grinding start used, the last row, the reason it ended."""

    rows: int
    stop_s: float
    grind_start_s: float
    last: dict | None
    ended: str
    out: str = ""
    target_mg: float = math.nan
    confidence: float = math.nan

    def format(self) -> str:
        """The command's summary (two lines)."""
        start = ("grinding from " + (f"{self.grind_start_s:.3f} s" if math.isfinite(
            self.grind_start_s) else "? (no contact detected)"))
        if math.isfinite(self.stop_s):
            head = (f"stop at {self.stop_s:.3f} s: P(removed >= {self.target_mg:g} mg) reached "
                    f"{self.confidence:g}")
        else:
            p = self.last["p_reach"] if self.last else 0.0
            head = (f"no stop: P(removed >= {self.target_mg:g} mg) = {p:.3f} at the end, below "
                    f"{self.confidence:g}")
        return f"{head}; {start}; {self.rows} rows ({self.ended}) in {self.out}"


def _format_row(row: dict) -> str:
    def f(x):
        return "" if not math.isfinite(x) else f"{x:.6g}"
    return ",".join([f(row[c]) for c in MONITOR_COLUMNS[:-1]] + [str(row["stop"])]) + "\n"


def monitor_log(log_path: str | Path, posterior_path: str | Path, target_mg: float, *,
                batch: str | None = None, confidence: float = 0.9, follow: bool = False,
                out: str | Path | None = None, grind_start_s: float | None = None,
                spindle_rpm: float | None = None, tool_diameter_mm: float | None = None,
                model_path: str | Path | None = None, idle_timeout_s: float = IDLE_TIMEOUT_S,
                progress: TextIO | None = None, replay_chunk: int = 1000,
                on_row: Callable[[dict], None] | None = None) -> MonitorResult:
    """Monitor one log (``endostate monitor``): replay it, or follow a CSV being
    appended; write the DESIGN 9 rows to ``out`` (CSV, default LOG stem +
    ``.monitor.csv`` beside the log) as they come, flushed.

    follow: read new lines until the stop rule fires, ``idle_timeout_s`` passes
    without data, or Ctrl-C (KeyboardInterrupt is caught: the file stays
    complete and ``ended`` says "interrupted"). Replay runs to the end of the log.
    progress: a stream for a progress line a second of log time (None: quiet).
    Returns a :class:`MonitorResult`.
    """
    log_path = Path(log_path)
    out_path = Path(out) if out is not None else log_path.with_suffix(".monitor.csv")
    check_output_file(out_path, (".csv",), "monitor output")
    model = load_model(model_path)
    mon = Monitor(model, load_posterior(posterior_path, model), target_mg, batch=batch,
                  confidence=confidence, grind_start_s=grind_start_s, spindle_rpm=spindle_rpm,
                  tool_diameter_mm=tool_diameter_mm, where=str(log_path))
    report = (lambda line: print(line, file=sys.stderr, flush=True))
    last: dict | None = None
    next_progress = [1.0]
    ended = "end of log"

    with open(out_path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(MONITOR_COLUMNS) + "\n")
        fh.flush()

        def emit(rows):
            nonlocal last
            for r in rows:
                fh.write(_format_row(r))
                last = r
                if on_row is not None:
                    on_row(r)
            if rows:
                fh.flush()
                if progress is not None and last["t_s"] >= next_progress[0]:
                    next_progress[0] = math.floor(last["t_s"]) + 1.0
                    m = last["mass_mean_mg"]
                    print(f"t {last['t_s']:7.2f} s  removed {m:7.3f} mg "
                          f"[{last['mass_q05_mg']:.3f}, {last['mass_q95_mg']:.3f}]  "
                          f"P(>= target) {last['p_reach']:.3f}"
                          + ("  STOP" if last["stop"] else ""), file=progress, flush=True)

        def feed(block: np.ndarray) -> None:
            if block.shape[0]:
                emit(mon.push(block[:, 0], block[:, 1], block[:, 2], block[:, 3:6]))

        try:
            if not follow and log_path.suffix.lower() != ".csv":
                log = read_log(log_path)
                arr = np.column_stack([log.t_s, log.delta_mm, log.fcell_n, log.camera])
                for lo in range(0, arr.shape[0], replay_chunk):
                    feed(arr[lo:lo + replay_chunk])
            else:
                if not log_path.is_file():
                    raise EndostateInputError(log_path, "log file not found")
                tail = _CsvTail(log_path, report)
                idle_since = time.monotonic()
                try:
                    while True:
                        block = tail.read()
                        if block is None:
                            if not follow:
                                break
                            if mon.state is not None and not math.isnan(mon.stop_s):
                                ended = "stop"
                                break
                            if time.monotonic() - idle_since > idle_timeout_s:
                                ended = "idle timeout"
                                break
                            time.sleep(POLL_S)
                            continue
                        idle_since = time.monotonic()
                        for lo in range(0, block.shape[0], replay_chunk):
                            feed(block[lo:lo + replay_chunk])
                        if follow and mon.state is not None and not math.isnan(mon.stop_s):
                            ended = "stop"
                            break
                finally:
                    tail.close()
            emit(mon.finish())
        except KeyboardInterrupt:
            ended = "interrupted"
            try:
                emit(mon.finish())
            except EndostateInputError:
                pass
        except EndostateInputError as exc:
            # a stream the filter cannot take: keep what was written, say why
            fh.flush()
            raise exc
    start = float(mon.state.grind_start_s) if mon.state is not None else math.nan
    return MonitorResult(rows=mon.rows_out, stop_s=mon.stop_s,
                         grind_start_s=start if math.isfinite(start) else math.nan,
                         last=last, ended=ended, out=str(out_path), target_mg=float(target_mg),
                         confidence=float(confidence))
